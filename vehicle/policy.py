"""The learned policy: an ONNX model run by onnxruntime on one thread.

The model must carry the metadata `marlcc-train export` writes (`shared.policy_meta`); one made for
another observation layout is refused at load time with a message naming both layouts, and so is one
trained with other control parameters than the car's `[cacc]` section (`shared.params`: conflict zone,
FCFS crossing, spacing policy, lane keeping), naming each differing value; a model exported before that
metadata key existed is accepted with a logged warning. Input
`obs` [batch, LAYOUT.size] float32, output `action` [batch, 2] in [-1, 1]; times the model's
`marlcc.action_scale` that is the virtual control (s'', d'') in m/s^2.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnxruntime as ort

from marlcc.shared import params, policy_meta
from marlcc.shared.observation import LAYOUT

log = logging.getLogger("marlcc.vehicle.policy")


class PolicyError(RuntimeError):
    """The model cannot be used by this car (file, shape, names or layout)."""


class OnnxPolicy:
    def __init__(self, path: str | Path, lane_keeping_assist: bool = True,
                 control: params.ControlParams | None = None) -> None:
        """`control`: the car's `[cacc]` parameters, checked against the model's (None: not checked)."""
        path = Path(path)
        if not path.is_file():
            raise PolicyError(f"policy model {path}: not found")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            raise PolicyError(f"policy model {path}: onnxruntime cannot load it ({exc})") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        try:
            self.action_scale = np.asarray(policy_meta.check_metadata(meta, LAYOUT), dtype=np.float64)
            policy_meta.check_deployable(meta, policy_meta.PolicyInterface(lane_keeping_assist=lane_keeping_assist))
            trained = params.check_against(meta, control) if control is not None else None
        except (policy_meta.PolicyMetadataError, params.ControlParamsMismatch) as exc:
            raise PolicyError(f"policy model {path}: {exc}") from exc
        if control is not None and trained is None:
            log.warning("policy model %s carries no %s (exported before it existed): its training is assumed to "
                        "match this car's [cacc] parameters; re-export it to have that checked", path,
                        params.CONTROL_PARAMS_KEY)
        self.metadata = dict(meta)
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name for o in self.session.get_outputs()}
        if policy_meta.INPUT_NAME not in inputs or policy_meta.OUTPUT_NAME not in outputs:
            raise PolicyError(f"policy model {path}: expected input {policy_meta.INPUT_NAME!r} and output "
                              f"{policy_meta.OUTPUT_NAME!r}, found {sorted(inputs)} -> {sorted(outputs)}")
        width = inputs[policy_meta.INPUT_NAME].shape[-1]
        if isinstance(width, int) and width != LAYOUT.size:
            raise PolicyError(f"policy model {path}: input width {width} != observation size {LAYOUT.size}")
        self.path = path

    def raw(self, obs: np.ndarray) -> np.ndarray:
        """The model's output for a batch of observations [B, size] -> [B, 2]."""
        return self.session.run([policy_meta.OUTPUT_NAME], {policy_meta.INPUT_NAME: obs.astype(np.float32)})[0]

    def virtual_control(self, obs: np.ndarray) -> np.ndarray:
        """One observation [size] -> virtual control (s'', d'') [2] in m/s^2 (output clipped to [-1, 1])."""
        out = self.raw(obs.reshape(1, -1))[0].astype(np.float64)
        return np.clip(out, -1.0, 1.0) * self.action_scale

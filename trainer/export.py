"""ONNX export of the deterministic actor: observation [batch, 46] -> action [batch, 2] in [-1, 1].

The file is self-contained (weights inside, no `.data` side file) and carries the metadata of
`shared.policy_meta` (observation layout version and hash, scenario, algorithm, action scale,
source commit, the interface: action space, observation source, lane-keeping assist, and the scenario's
control parameters `shared.params.ControlParams`). The running
observation normalization is part of the actor, so it is exported too.
"""

from __future__ import annotations

import copy
import pathlib
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import onnx
import torch
from torch import nn

from marlcc.shared import policy_meta
from marlcc.shared.observation import LAYOUT
from marlcc.trainer.scenarios import registry

OPSET = 18


class DeterministicPolicy(nn.Module):
    """The thin wrapper that is exported: the actor's mean action, clipped to [-1, 1]."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs).clamp(-1.0, 1.0)


def source_commit(repo: pathlib.Path | None = None) -> str:
    """HEAD of the checkout (with "-dirty" when tracked files changed), or "unknown"."""
    cwd = repo or pathlib.Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], cwd=cwd, timeout=10).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def metadata(scenario: str, algorithm: str, action_scale: Sequence[float], commit: str,
             interface: policy_meta.PolicyInterface = policy_meta.VEHICLE_INTERFACE,
             training: Mapping[str, object] | None = None) -> dict[str, str]:
    """The model's metadata, with the scenario's control parameters (`Scenario.control_params`)."""
    return policy_meta.make_metadata(scenario, algorithm, list(action_scale), commit, interface, training=training,
                                     control=registry.make(scenario).control_params())


def export_actor(actor: nn.Module, path: str | pathlib.Path, scenario: str, algorithm: str,
                 action_scale: Sequence[float], commit: str | None = None,
                 interface: policy_meta.PolicyInterface = policy_meta.VEHICLE_INTERFACE,
                 training: Mapping[str, object] | None = None) -> pathlib.Path:
    """Write the deterministic actor to one ONNX file with the policy metadata (and, when given, how it was
    trained: `policy_meta.TRAINING`); returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obs_dim = LAYOUT.size
    in_features = next(m for m in actor.modules() if isinstance(m, nn.Linear)).in_features
    if in_features != obs_dim:
        raise ValueError(f"actor takes {in_features} inputs but observation layout {LAYOUT.version} has {obs_dim}")
    policy = DeterministicPolicy(actor).eval()
    example = torch.zeros(2, obs_dim)
    program = torch.onnx.export(
        policy, (example,), dynamo=True, opset_version=OPSET, input_names=[policy_meta.INPUT_NAME],
        output_names=[policy_meta.OUTPUT_NAME], dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
    )
    model = program.model_proto
    props = metadata(scenario, algorithm, action_scale, commit if commit is not None else source_commit(), interface,
                     training)
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = f"marlcc {algorithm} policy for {scenario}: obs [batch, {obs_dim}] -> action [batch, 2]"
    onnx.checker.check_model(model, full_check=True)
    onnx.save_model(model, str(path), save_as_external_data=False)
    return path


def load_policy(path: str | pathlib.Path):
    """An onnxruntime session for an exported policy, after the layout check; returns (session, scale)."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    scale = policy_meta.check_metadata(meta)
    policy_meta.interface(meta)
    return session, scale


def _check_observations(count: int, seed: int) -> torch.Tensor:
    return 3.0 * torch.randn(count, LAYOUT.size, generator=torch.Generator().manual_seed(seed))


def max_deviation(actor: nn.Module, path: str | pathlib.Path, count: int = 10_000, seed: int = 0) -> float:
    """Largest |onnxruntime - torch| over `count` random observations (standard normal features, x3)."""
    return export_check(actor, path, count, seed).onnx_vs_torch


@dataclass(frozen=True)
class ExportCheck:
    onnx_error: float
    """Largest |onnxruntime - float64 torch| over the check observations."""
    torch_error: float
    """Largest |float32 torch - float64 torch|: the rounding any float32 run of this actor makes."""
    onnx_vs_torch: float

    @property
    def ok(self) -> bool:
        """The model is as exact as float32 torch is (twice its rounding, plus 1e-6), and never off by 1e-3.

        A fixed bound against float32 torch does not carry between machines: both sides round, and how
        depends on the CPU's kernels (torch's own float32 error was 6.8e-5 on a trained-like actor here)."""
        return self.onnx_error <= 2.0 * self.torch_error + 1e-6 and self.onnx_error < 1e-3


def export_check(actor: nn.Module, path: str | pathlib.Path, count: int = 10_000, seed: int = 0) -> ExportCheck:
    """onnxruntime and float32 torch against a float64 copy of the actor on `count` random observations."""
    session, _ = load_policy(path)
    obs = _check_observations(count, seed)
    with torch.no_grad():
        expected = DeterministicPolicy(actor).eval()(obs).numpy()
        exact = DeterministicPolicy(copy.deepcopy(actor).double()).eval()(obs.double()).numpy()
    got = session.run([policy_meta.OUTPUT_NAME], {policy_meta.INPUT_NAME: obs.numpy()})[0]
    return ExportCheck(onnx_error=float(np.abs(got - exact).max()), torch_error=float(np.abs(expected - exact).max()),
                       onnx_vs_torch=float(np.abs(got - expected).max()))

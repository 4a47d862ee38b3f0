"""The ONNX policy's metadata contract: key names and the layout check trainer and car share.

`marlcc-train export` writes these keys into the model's `metadata_props`; the car's loader reads
them with onnxruntime (`session.get_modelmeta().custom_metadata_map`) and calls `check_metadata`,
which refuses a model built for another observation layout with a message that says what differs.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

from marlcc.shared.observation import LAYOUT, ObservationLayout
from marlcc.shared.params import CONTROL_PARAMS_KEY, ControlParams

INPUT_NAME = "obs"
"""The model's input, [batch, LAYOUT.size] float32 (observations encoded with LAYOUT)."""
OUTPUT_NAME = "action"
"""The model's output, [batch, 2] float32 in [-1, 1]; times ACTION_SCALE it is the virtual control."""

LAYOUT_VERSION = "marlcc.layout_version"
"""LAYOUT.version the policy was trained with."""
LAYOUT_HASH = "marlcc.layout_hash"
"""LAYOUT.hash the policy was trained with."""
SCENARIO = "marlcc.scenario"
"""Scenario name it was trained on."""
ALGORITHM = "marlcc.algorithm"
"""Algorithm (marlcc, mappo, ippo, maddpg, plus ablation tags)."""
ACTION_SCALE = "marlcc.action_scale"
"""JSON list: output * action_scale = the virtual control (s'', d'') in m/s^2."""
SOURCE_COMMIT = "marlcc.source_commit"
"""git commit of the code that trained and exported it ("unknown" outside a checkout)."""

ACTION_SPACE = "marlcc.action_space"
"""What the output means: "virtual_control" (s'', d'' through feedback linearization) or "raw" (accel, curvature)."""
OBSERVATION_SOURCE = "marlcc.observation_source"
"""What the own-state features were built from in training: "belief" (filtered) or "raw" (latest measurements)."""
LANE_KEEPING_ASSIST = "marlcc.lane_keeping_assist"
""""true" when training added `shared.features.lane_keeping_accel` to the policy's lateral output."""

CONTROL_PARAMS = CONTROL_PARAMS_KEY
"""JSON object: the `shared.params.ControlParams` of the training scenario (conflict zone, FCFS, spacing policy,
lane keeping); the car refuses a model whose values differ from its `[cacc]` section, and accepts one without
the key (exported before it existed) with a warning."""

TRAINING = "marlcc.training"
"""Optional JSON object: how the policy was trained (algorithm, credit method, seed, frames, iterations,
pretraining "none" or the imitated controller, init_from "none" or the fine-tuned checkpoint); informative only."""

REQUIRED_KEYS = (LAYOUT_VERSION, LAYOUT_HASH, SCENARIO, ALGORITHM, ACTION_SCALE, SOURCE_COMMIT, ACTION_SPACE,
                 OBSERVATION_SOURCE, LANE_KEEPING_ASSIST)
ACTION_SPACES = ("virtual_control", "raw")
OBSERVATION_SOURCES = ("belief", "raw")


@dataclass(frozen=True)
class PolicyInterface:
    """How a policy's input was made and its output is to be applied (what training did)."""

    action_space: str = "virtual_control"
    observation_source: str = "belief"
    lane_keeping_assist: bool = True

    def to_metadata(self) -> dict[str, str]:
        return {ACTION_SPACE: self.action_space, OBSERVATION_SOURCE: self.observation_source,
                LANE_KEEPING_ASSIST: "true" if self.lane_keeping_assist else "false"}


VEHICLE_INTERFACE = PolicyInterface()
"""The one interface the car's runtime implements: belief observation, virtual control, lane-keeping assist."""


class PolicyMetadataError(ValueError):
    """The model's metadata is missing, malformed, or made for another observation layout."""


def check_metadata(meta: Mapping[str, str], layout: ObservationLayout = LAYOUT) -> list[float]:
    """Validate a model's metadata against `layout`; returns the action scale.

    Raises PolicyMetadataError naming the missing keys, or both layouts' version and hash.
    """
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise PolicyMetadataError(f"policy metadata lacks {missing}: not a model written by marlcc-train export")
    if meta[LAYOUT_HASH] != layout.hash or meta[LAYOUT_VERSION] != layout.version:
        raise PolicyMetadataError(
            f"policy observation layout mismatch: the model was trained with layout {meta[LAYOUT_VERSION]} "
            f"(hash {meta[LAYOUT_HASH]}), this code builds layout {layout.version} (hash {layout.hash}); "
            "retrain/re-export the policy with this code or run the code the model was made with"
        )
    try:
        scale = json.loads(meta[ACTION_SCALE])
    except json.JSONDecodeError as err:
        raise PolicyMetadataError(f"{ACTION_SCALE} is not JSON: {meta[ACTION_SCALE]!r}") from err
    if not (isinstance(scale, list) and len(scale) == 2 and all(isinstance(x, int | float) and x > 0 for x in scale)):
        raise PolicyMetadataError(
            f"{ACTION_SCALE} must be a JSON list of 2 positive numbers, got {meta[ACTION_SCALE]!r}")
    return [float(x) for x in scale]


def make_metadata(scenario: str, algorithm: str, action_scale: list[float] | tuple[float, ...], commit: str,
                  interface: PolicyInterface = VEHICLE_INTERFACE, layout: ObservationLayout = LAYOUT,
                  training: Mapping[str, object] | None = None, control: ControlParams | None = None
                  ) -> dict[str, str]:
    """The `metadata_props` of an exported policy (`marlcc-train export` and hand-made test models alike)."""
    extra = {TRAINING: json.dumps(dict(training), sort_keys=True)} if training is not None else {}
    if control is not None:
        extra[CONTROL_PARAMS] = control.to_json()
    return {
        **extra,
        LAYOUT_VERSION: layout.version,
        LAYOUT_HASH: layout.hash,
        SCENARIO: scenario,
        ALGORITHM: algorithm,
        ACTION_SCALE: json.dumps([float(x) for x in action_scale]),
        SOURCE_COMMIT: commit,
        **interface.to_metadata(),
    }


def interface(meta: Mapping[str, str]) -> PolicyInterface:
    """The interface a model's metadata declares; PolicyMetadataError for a missing or unknown value."""
    missing = [k for k in (ACTION_SPACE, OBSERVATION_SOURCE, LANE_KEEPING_ASSIST) if k not in meta]
    if missing:
        raise PolicyMetadataError(f"policy metadata lacks {missing}: re-export it with this code")
    if meta[ACTION_SPACE] not in ACTION_SPACES:
        raise PolicyMetadataError(f"{ACTION_SPACE} is {meta[ACTION_SPACE]!r}, expected one of {ACTION_SPACES}")
    if meta[OBSERVATION_SOURCE] not in OBSERVATION_SOURCES:
        raise PolicyMetadataError(
            f"{OBSERVATION_SOURCE} is {meta[OBSERVATION_SOURCE]!r}, expected one of {OBSERVATION_SOURCES}")
    if meta[LANE_KEEPING_ASSIST] not in ("true", "false"):
        raise PolicyMetadataError(f"{LANE_KEEPING_ASSIST} is {meta[LANE_KEEPING_ASSIST]!r}, expected true or false")
    return PolicyInterface(meta[ACTION_SPACE], meta[OBSERVATION_SOURCE], meta[LANE_KEEPING_ASSIST] == "true")


def check_deployable(meta: Mapping[str, str], supported: PolicyInterface = VEHICLE_INTERFACE) -> None:
    """Refuse a model trained with another interface than `supported` (e.g. a --no-dgc ablation on the car)."""
    declared = interface(meta)
    if declared != supported:
        raise PolicyMetadataError(
            f"policy interface {declared} differs from what this runtime implements ({supported}); "
            "it was trained as an ablation (--no-dgc / --no-belief), or policy.lane_keeping_assist in the car's "
            "config differs from training")

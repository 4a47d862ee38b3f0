"""The observation layout: one declared, versioned list of named features (the policy's input).

The trainer and the car both build observations with `LAYOUT.encode(values)`; the exported ONNX
model carries `LAYOUT.version` and `LAYOUT.hash` in its metadata, and the car refuses a model
whose layout differs. Values are given in SI units and divided by `scale` (a nominal magnitude,
so encoded features are O(1) on the toy testbed; the learner adds its own running normalization).

Neighbour slots are ordered nearest first (Euclidean distance from the ego car's reference point);
an empty slot has `present = 0` and zeros elsewhere. Relative quantities are in the ego body
frame (x forward, y left).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from marlcc.shared.xp import ops_for

NEIGHBOUR_SLOTS = 4
"""How many neighbours' fused beliefs the observation holds."""
CURVATURE_PREVIEW_M = 1.0
"""Distance ahead along the centreline at which `curvature_ahead` is read."""
MAX_SENSED_RANGE_M = 4.5
"""Value of a range/gap feature when nothing is seen (the ultrasonic sensor's maximum)."""
MAX_CONFLICT_DISTANCE_M = 10.0
"""Conflict distances are capped here (no conflict ahead reads as this)."""


@dataclass(frozen=True)
class Feature:
    name: str
    unit: str
    scale: float
    description: str


@dataclass(frozen=True)
class ObservationLayout:
    version: str
    features: tuple[Feature, ...]

    def __post_init__(self) -> None:
        names = [f.name for f in self.features]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"observation layout {self.version}: duplicate feature names {duplicates}")
        bad = [f.name for f in self.features if not f.scale > 0]
        if bad:
            raise ValueError(f"observation layout {self.version}: scale must be > 0 for {bad}")

    @property
    def size(self) -> int:
        return len(self.features)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def hash(self) -> str:
        """Hex digest over version and every (name, unit, scale) in order: any change changes it."""
        canon = json.dumps(
            {"version": self.version, "features": [[f.name, f.unit, repr(float(f.scale))] for f in self.features]},
            separators=(",", ":"),
        )
        return hashlib.sha256(canon.encode()).hexdigest()[:16]

    def encode(self, values: Mapping[str, Any]) -> Any:
        """Stack the named values (arrays of equal shape [...]) into [..., size], scaled.

        Raises KeyError naming every missing feature; extra keys are an error too, so a typo
        in a producer cannot be silently ignored.
        """
        missing = [n for n in self.names if n not in values]
        extra = sorted(set(values) - set(self.names))
        if missing or extra:
            raise KeyError(f"observation layout {self.version}: missing {missing}, unknown {extra}")
        first = values[self.names[0]]
        xp = ops_for(first)
        return xp.stack([values[f.name] / f.scale for f in self.features], axis=-1)

    def decode(self, obs: Any, name: str) -> Any:
        """A feature in SI units from encoded observations [..., size]."""
        i = self.index(name)
        return obs[..., i] * self.features[i].scale

    def describe(self) -> str:
        """A table of the layout, for docs and `--help`."""
        rows = [f"observation layout {self.version} ({self.size} features, hash {self.hash})"]
        rows += [
            f"{i:3d}  {f.name:<28} {f.unit:<7} /{f.scale:<6g} {f.description}" for i, f in enumerate(self.features)
        ]
        return "\n".join(rows)


def neighbour_feature_name(slot: int, quantity: str) -> str:
    return f"nb{slot}_{quantity}"


_NEIGHBOUR_QUANTITIES = (
    ("present", "1", 1.0, "1 if the slot holds a neighbour, else 0"),
    ("rel_x", "m", 2.0, "neighbour position ahead of ego (ego body frame)"),
    ("rel_y", "m", 2.0, "neighbour position to the left of ego (ego body frame)"),
    ("rel_vx", "m/s", 1.0, "neighbour velocity minus ego velocity, body x"),
    ("rel_vy", "m/s", 1.0, "neighbour velocity minus ego velocity, body y"),
    ("age", "s", 0.1, "age of the neighbour's belief message"),
)

LAYOUT = ObservationLayout(
    version="1.0",
    features=(
        Feature("own_speed", "m/s", 1.0, "belief mean of own speed"),
        Feature("own_yaw_rate", "rad/s", 1.0, "belief mean of own yaw rate"),
        Feature("own_lateral_offset", "m", 0.3, "belief mean of own offset from the lane centre (left +)"),
        Feature("own_heading_error", "rad", 0.5, "belief mean of own heading minus the centreline heading"),
        Feature("own_std_along", "m", 0.1, "belief standard deviation of own along-track position"),
        Feature("own_std_lateral", "m", 0.1, "belief standard deviation of own lateral offset"),
        Feature("own_std_heading", "rad", 0.1, "belief standard deviation of own heading error"),
        Feature("own_std_speed", "m/s", 0.1, "belief standard deviation of own speed"),
        Feature("target_speed", "m/s", 1.0, "cruise speed the scenario asks for"),
        Feature("ahead_present", "1", 1.0, "1 if a car is known ahead in the lane within sensing range"),
        Feature("ahead_gap", "m", 1.0, "bumper-to-bumper gap to the car ahead (max range if none)"),
        Feature("ahead_closing_speed", "m/s", 1.0, "own speed minus the speed of the car ahead"),
        Feature("range_front", "m", 1.0, "latest front ultrasonic range (max range on dropout)"),
        Feature("range_left", "m", 1.0, "latest left ultrasonic range (max range on dropout)"),
        Feature("range_right", "m", 1.0, "latest right ultrasonic range (max range on dropout)"),
        Feature("curvature_here", "1/m", 1.0, "centreline curvature at own position"),
        Feature("curvature_ahead", "1/m", 1.0, f"centreline curvature {CURVATURE_PREVIEW_M} m ahead"),
        Feature("conflict_distance", "m", 2.0, "distance along own path to the next conflict point (capped)"),
        Feature("conflict_other_distance", "m", 2.0, "distance of the nearest other car to that conflict point"),
        Feature("conflict_other_speed", "m/s", 1.0, "speed of that other car"),
        Feature("prev_accel_along", "m/s^2", 1.0, "last virtual control, along-track acceleration"),
        Feature("prev_accel_lateral", "m/s^2", 1.0, "last virtual control, lateral acceleration"),
        *(
            Feature(neighbour_feature_name(k, q), unit, scale, desc)
            for k in range(NEIGHBOUR_SLOTS)
            for q, unit, scale, desc in _NEIGHBOUR_QUANTITIES
        ),
    ),
)
"""The layout in force. Change a feature -> bump `version`; the hash changes by itself."""

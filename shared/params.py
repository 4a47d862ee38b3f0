"""The parameters trainer and car must agree on for the classical controllers and the crossing features.

One frozen dataclass, `ControlParams`, holds every value of these shared concepts:

| concept | fields |
| --- | --- |
| CACC spacing policy and gains | standstill_m, time_headway_s, kp, kd, kff, cruise_gain_per_s, max_accel_mps2 |
| FCFS crossing | fcfs, clearance_s, stop_margin_m |
| conflict zone (observation and FCFS) | zone_m |
| lane keeping (assist and controller) | lane_keeping_freq_radps, lane_keeping_damping |

The trainer's scenario builds it (`Scenario.control_params`), the simulator and the classical
baseline use it, `marlcc-train export` writes it into the model's metadata (`CONTROL_PARAMS_KEY`,
JSON), and the car's `[cacc]` config section is this dataclass: the car refuses a model trained with
other values (`check_against`), naming both. The defaults are the toy testbed's values as the
trainer builds them (a test holds `Testbed().control_params() == ControlParams()`).
Each field declares its unit and lower bound once (`field(metadata=...)`); `validate` reads them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from marlcc.shared.features import LANE_KEEPING_DAMPING, LANE_KEEPING_NATURAL_FREQ_RADPS

CONTROL_PARAMS_KEY = "marlcc.control_params"
"""ONNX metadata key: JSON object of the ControlParams the policy was trained with."""


def _param(default: Any, unit: str, minimum: float | None = 0.0, positive: bool = False) -> Any:
    return field(default=default, metadata={"unit": unit, "min": minimum, "positive": positive})


@dataclass(frozen=True)
class ControlParams:
    standstill_m: float = _param(0.3, "m")
    """Spacing policy: gap kept at rest (desired gap = standstill_m + time_headway_s * v)."""
    time_headway_s: float = _param(0.6, "s")
    """Spacing policy: constant time headway."""
    kp: float = _param(0.6, "1/s^2")
    """CACC gain on the spacing error (shared.features.cacc_accel)."""
    kd: float = _param(1.8, "1/s")
    """CACC gain on the closing speed."""
    kff: float = _param(0.0, "1")
    """CACC feed-forward weight of the leader's intended acceleration (0: the trainer's baseline)."""
    cruise_gain_per_s: float = _param(1.0, "1/s")
    """Speed tracking without a car ahead: a = k (v_target - v) (shared.features.cruise_accel)."""
    max_accel_mps2: float = _param(3.0, "m/s^2", positive=True)
    """The classical controllers' along-track acceleration limit (the vehicle's)."""
    fcfs: bool = field(default=True, metadata={"unit": "bool"})
    """First-come-first-served crossing: a car that must yield stops before the conflict point."""
    clearance_s: float = _param(1.5, "s")
    """FCFS: two arrivals closer than this are resolved in favour of the nearer car."""
    stop_margin_m: float = _param(0.5, "m")
    """FCFS: where a yielding car aims to stop (its reference point) before the conflict point: half a lane
    width plus half a car length, so it stays out of the crossing lane."""
    zone_m: float = _param(0.5, "m")
    """A car within this past a conflict point still occupies it (half a lane width plus half a car length)."""
    lane_keeping_freq_radps: float = _param(LANE_KEEPING_NATURAL_FREQ_RADPS, "rad/s", positive=True)
    """Lane keeping d'' = -w^2 d - 2 zeta w d' (shared.features.lane_keeping_accel): natural frequency w."""
    lane_keeping_damping: float = _param(LANE_KEEPING_DAMPING, "1")
    """Its damping ratio zeta."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first field outside its declared bounds."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.metadata["unit"] == "bool":
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name}: expected true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{f.name}: expected a finite number, got {value!r}")
            if f.metadata["min"] is not None and value < f.metadata["min"]:
                raise ValueError(f"{f.name}: must be >= {f.metadata['min']} {f.metadata['unit']}, got {value}")
            if f.metadata["positive"] and not value > 0:
                raise ValueError(f"{f.name}: must be > 0 {f.metadata['unit']}, got {value}")
        if not (self.time_headway_s > 0 or self.standstill_m > 0):
            raise ValueError("time_headway_s and standstill_m must not both be 0")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ControlParams:
        """Parse `to_json`'s text; ValueError naming what is wrong (not JSON, unknown or missing fields)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"control parameters are not JSON: {text!r}") from err
        if not isinstance(data, dict):
            raise ValueError(f"control parameters must be a JSON object, got {text!r}")
        names = {f.name for f in fields(cls)}
        if set(data) != names:
            raise ValueError(f"control parameters: unknown {sorted(set(data) - names)}, "
                             f"missing {sorted(names - set(data))}")
        return cls(**data)

    def differences(self, other: ControlParams) -> list[tuple[str, Any, Any]]:
        """(field, self's value, other's value) for every field that differs."""
        return [(f.name, getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
                if getattr(self, f.name) != getattr(other, f.name)]


class ControlParamsMismatch(ValueError):
    """A model's control parameters differ from the ones this code runs with."""


def check_against(meta: Mapping[str, str], running: ControlParams) -> ControlParams | None:
    """The model's ControlParams from its metadata, refused where they differ from `running`.

    Returns None when the model carries no `CONTROL_PARAMS_KEY` (exported before the key existed: the
    caller warns). Raises ControlParamsMismatch naming each differing field with both values.
    """
    if CONTROL_PARAMS_KEY not in meta:
        return None
    try:
        trained = ControlParams.from_json(meta[CONTROL_PARAMS_KEY])
    except (TypeError, ValueError) as err:
        raise ControlParamsMismatch(f"{CONTROL_PARAMS_KEY}: {err}") from err
    diffs = trained.differences(running)
    if diffs:
        listed = ", ".join(f"{name}: model {a!r}, this car {b!r}" for name, a, b in diffs)
        raise ControlParamsMismatch(
            f"control parameter mismatch ({listed}): the policy was trained with other crossing/spacing/lane-keeping "
            "parameters than the car's [cacc] section; set them to the model's values or re-export the policy")
    return trained

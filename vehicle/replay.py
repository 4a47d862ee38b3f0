"""`marlcc-vehicle replay LOG`: re-run the estimator and the controller on a recorded run.

Every tick's inputs (device sample, peer beliefs, dt, wall time) are in the log; a fresh `CarBrain`
built from the recorded config consumes them and its belief and commands are compared with the
recorded ones. On the same code and model the differences are zero (JSON floats round-trip exactly);
a change to the estimator or controller shows up as the size and first tick of the differences.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from marlcc.vehicle.brain import CarBrain, Sample
from marlcc.vehicle.config import from_dict
from marlcc.vehicle.policy import OnnxPolicy
from marlcc.vehicle.recorder import read_log
from marlcc.vehicle.runtime import belief_from_dict


class ReplayError(RuntimeError):
    pass


def replay_log(path: str | Path, policy_path: str | None = None, tolerance: float = 1e-9) -> dict[str, Any]:
    """Replay a log; a report of the largest differences and the first tick where any exceeds `tolerance`."""
    brain: CarBrain | None = None
    report: dict[str, Any] = {"log": str(path), "ticks": 0, "max_belief_diff": 0.0, "max_speed_diff_mps": 0.0,
                              "max_steering_diff_rad": 0.0, "guard_state_mismatches": 0,
                              "controller_mismatches": 0, "first_difference_tick": None}
    for topic, rec in read_log(path):
        if topic == "/config":
            cfg = from_dict(rec["config"])
            policy = None
            if cfg.policy.controller == "policy":
                model = policy_path or cfg.policy.path
                if not Path(model).is_file():
                    raise ReplayError(f"the log was made with the policy {model}, which is not there; pass --policy")
                policy = OnnxPolicy(model, cfg.policy.lane_keeping_assist, cfg.cacc)
            brain = CarBrain(cfg, policy)
            report["car_id"], report["controller"] = cfg.car.id, cfg.policy.controller
        elif topic == "/tick":
            if brain is None:
                raise ReplayError(f"{path}: tick before the /config record")
            sample = Sample.from_dict(rec["sample"])
            brain.estimate(rec["dt_s"], sample)
            neighbours = brain.fuse([belief_from_dict(b) for b in rec["peers"]], rec["wall_s"], sample)
            obs, nu, controller = brain.decide_virtual(neighbours, sample)
            cmd = brain.guard(brain.linearize(obs, nu, controller), sample, rec["dt_s"])
            diffs = {
                "max_belief_diff": float(np.max(np.abs(brain.estimator.mean - np.asarray(rec["belief"]["mean"])))),
                "max_speed_diff_mps": abs(cmd.speed_mps - rec["command"]["speed_mps"]),
                "max_steering_diff_rad": abs(cmd.steering_rad - rec["command"]["steering_rad"]),
            }
            for k, v in diffs.items():
                report[k] = max(report[k], v)
            state_differs = cmd.state != rec["command"]["state"]
            report["guard_state_mismatches"] += int(state_differs)
            report["controller_mismatches"] += int(controller != rec["controller"])
            if report["first_difference_tick"] is None and (state_differs or max(diffs.values()) > tolerance):
                report["first_difference_tick"] = rec["tick"]
            report["ticks"] += 1
    if brain is None:
        raise ReplayError(f"{path}: no /config record (not a marlcc-vehicle log?)")
    return report


def format_report(report: dict[str, Any]) -> str:
    return "\n".join(f"{k:<24} {v}" for k, v in report.items())

"""A fleet report from the cars' own MCAP logs (`marlcc-vehicle report`): what each car did, from its log alone.

Reads the files `vehicle.recorder` writes (one per car and run). Per car: ticks and seconds logged, the
controller, guard states (ticks in each; the first tick of each non-ok state), missed deadlines and the
largest loop lag, tick compute (median, p99 of the logged stage times), commanded speed, the belief's
along-track and cross-track std. With the HIL world's truth (`--trace RUN_DIR/trace.npz`, written by
`marlcc-hil fleet --run-dir`) it also scores each car's logged belief against the truth at the tick's wall
time with the fleet report's metrics (`shared.metrics`): error RMS per state and NEES. A real car has no
truth: the report then says what the car knew of itself.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import metrics
from marlcc.shared.track import Track, by_name
from marlcc.vehicle.recorder import read_log

STATE_NAMES = ("s_m", "d_m", "e_psi_rad", "v_mps", "r_radps")


def _r(value: float | None, digits: int = 4) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def read_car_log(path: str | Path) -> dict[str, Any]:
    """The config and the ticks of one log: {"config": dict, "ticks": [dict], "events": [dict]}."""
    out: dict[str, Any] = {"config": {}, "ticks": [], "events": []}
    for topic, rec in read_log(path):
        if topic == "/config":
            out["config"] = rec
        elif topic == "/tick":
            out["ticks"].append(rec)
        elif topic == "/event":
            out["events"].append(rec)
    return out


def car_summary(log: dict[str, Any]) -> dict[str, Any]:
    """What one car's log says about its run (module docstring), without any truth."""
    ticks = log["ticks"]
    if not ticks:
        return {"ticks": 0}
    states = [t["command"]["state"] for t in ticks]
    counts: dict[str, int] = {}
    first: dict[str, float] = {}
    for t, state in zip(ticks, states, strict=True):
        counts[state] = counts.get(state, 0) + 1
        if state not in ("ok", "starting") and state not in first:
            first[state] = _r(t["now_s"] - ticks[0]["now_s"], 2)
    compute = np.array([sum(v for v in t.get("stages_s", {}).values() if isinstance(v, int | float))
                        for t in ticks]) * 1000.0
    speed = np.array([t["command"]["speed_mps"] for t in ticks], dtype=float)
    std = np.array([np.sqrt(np.clip(np.diag(np.asarray(t["belief"]["cov"], float)), 0.0, None)) for t in ticks])
    car = log["config"].get("config", {}).get("car", {})
    return {
        "car_id": car.get("id"),
        "ticks": len(ticks),
        "logged_s": _r(ticks[-1]["now_s"] - ticks[0]["now_s"], 2),
        "controller": ticks[-1].get("controller"),
        "guard_counts": counts,
        "first_s": first,
        "missed_deadlines": int(ticks[-1].get("missed_deadlines", 0)),
        "max_lag_ms": _r(1000.0 * max(t.get("lag_s", 0.0) for t in ticks), 2),
        "tick_compute_ms": {"median": _r(float(np.median(compute)), 3),
                            "p99": _r(float(np.quantile(compute, 0.99)), 3)},
        "commanded_speed_mps": {"mean": _r(float(np.nanmean(speed))), "max": _r(float(np.nanmax(speed)))},
        "belief_std_m": {"s_median": _r(float(np.median(std[:, 0]))), "s_max": _r(float(np.max(std[:, 0]))),
                         "d_median": _r(float(np.median(std[:, 1])))},
        "events": [e.get("event", e.get("kind")) for e in log["events"]],
    }


def belief_against_truth(log: dict[str, Any], trace: dict[str, np.ndarray], car: int, track: Track,
                         max_offset_s: float = 0.1) -> dict[str, Any]:
    """The logged belief of `car` against the HIL truth at each tick's wall time (nearest truth sample)."""
    ticks = log["ticks"]
    wall_t, x = trace["wall_t"], trace["x"]
    if not ticks or wall_t.size == 0:
        return {"samples": 0}
    stamp = np.array([t["wall_s"] for t in ticks])
    keep = (stamp >= wall_t[0]) & (stamp <= wall_t[-1])
    if not np.any(keep):
        return {"samples": 0, "note": "no tick inside the trace's time span"}
    idx = np.clip(np.searchsorted(wall_t, stamp[keep]), 0, wall_t.size - 1)
    if float(np.median(np.abs(wall_t[idx] - stamp[keep]))) > max_offset_s:
        return {"samples": 0, "note": "the log's wall times do not match the trace's"}
    mean = np.array([t["belief"]["mean"] for t, k in zip(ticks, keep, strict=True) if k], dtype=float)
    cov = np.array([t["belief"]["cov"] for t, k in zip(ticks, keep, strict=True) if k], dtype=float)
    truth_x = x[idx, car]
    s, d, e = track.to_track(truth_x[:, 0], truth_x[:, 1], truth_x[:, 2])
    true = np.stack([s, d, e, truth_x[:, 3], truth_x[:, 4]], axis=-1)
    err = metrics.belief_error(mean, true, track.length_m)
    rms = metrics.rms(err, axis=0)
    nees = metrics.nees(err, cov)
    return {
        "samples": int(err.shape[0]),
        "position_error_rms_m": _r(float(np.hypot(rms[0], rms[1]))),
        "error_rms": {n: _r(float(v)) for n, v in zip(STATE_NAMES, rms, strict=True)},
        "error_max_position_m": _r(float(np.nanmax(np.hypot(err[:, 0], err[:, 1])))),
        "nees_mean": _r(float(np.nanmean(nees)), 3),
    }


def log_track(log: dict[str, Any]) -> Track | None:
    """The track map the car's config names (a built-in name or a track file), None if the log has none."""
    name = log["config"].get("config", {}).get("car", {}).get("track")
    return by_name(name) if name else None


def fleet_report(logs: list[str | Path], trace_path: str | Path | None = None) -> dict[str, Any]:
    """Per-car summaries of the logs (and belief scores against the trace's truth, if given)."""
    trace = dict(np.load(trace_path)) if trace_path is not None else None
    cars: dict[str, Any] = {}
    for path in logs:
        log = read_car_log(path)
        summary = car_summary(log)
        car = summary.get("car_id")
        track = log_track(log)
        if trace is not None and track is not None and car is not None and car < trace["x"].shape[1]:
            summary["belief_vs_truth"] = belief_against_truth(log, trace, int(car), track)
        summary["log"] = str(path)
        cars[str(car if car is not None else Path(path).stem)] = summary
    return {"cars": cars, "trace": str(trace_path) if trace_path is not None else None}


def format_report(report: dict[str, Any]) -> str:
    """One line per car."""
    lines = [f"{'car':>4} {'ticks':>6} {'s':>7} {'ok %':>6} {'not ok (ticks)':<40} {'missed':>6} "
             f"{'tick ms p50/p99':>16} {'belief err cm':>13} {'NEES':>7}"]
    for key, c in report["cars"].items():
        if not c.get("ticks"):
            lines.append(f"{key:>4} no ticks")
            continue
        counts = c["guard_counts"]
        bad = ", ".join(f"{k} {v}" for k, v in counts.items() if k not in ("ok", "starting")) or "-"
        truth = c.get("belief_vs_truth") or {}
        err = truth.get("position_error_rms_m")
        lines.append(
            f"{key:>4} {c['ticks']:>6} {c['logged_s']:>7} {100.0 * counts.get('ok', 0) / c['ticks']:>6.1f} "
            f"{bad[:40]:<40} {c['missed_deadlines']:>6} "
            f"{c['tick_compute_ms']['median']:>7}/{c['tick_compute_ms']['p99']:<8} "
            f"{'-' if err is None else f'{100.0 * err:.1f}':>13} {truth.get('nees_mean') or '-':>7}")
    return "\n".join(lines)


def write_json(report: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2))
    return path

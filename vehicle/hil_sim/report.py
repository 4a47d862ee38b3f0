"""The fleet report: the world's ground truth and what the cars published, scored with `shared.metrics`.

`build_report` is pure over a `FleetResult` (no clock, no I/O); `write_report` and `write_plot` do the
I/O. Metric definitions are the ones `marlcc-train evaluate` uses (shared/metrics.py); the spacing
policy is the CACC baseline's from the runtime's config defaults, so both sides score one target.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import metrics, sensors
from marlcc.vehicle import config as car_config
from marlcc.vehicle.hil_sim.fleet import CarRecord, FleetResult

BELIEF_STAMP_TOLERANCE_S = 1.0
"""Beliefs are matched to truth by their stamp (wall clock); a stamp this far from its arrival is not."""


def _r(value: Any, digits: int = 4) -> Any:
    """Round floats for the JSON (None for NaN/inf)."""
    if value is None:
        return None
    if isinstance(value, float | np.floating):
        return round(float(value), digits) if math.isfinite(value) else None
    return value


def truth_track_frame(result: FleetResult) -> dict[str, np.ndarray]:
    """Ground truth of the driving part in the track frame: t, wall_t [T]; s, d, e_psi, v, r [T, N]; xy [T, N, 2]."""
    log = result.world.truth
    rows = slice(result.ready_index, log.size)
    x = log.x[rows]
    t_len, n = x.shape[:2]
    track = result.world.track
    s, d, e = track.to_track(x[..., 0].ravel(), x[..., 1].ravel(), x[..., 2].ravel())
    return {
        "t": log.t[rows] - (log.t[rows][0] if t_len else 0.0),
        "wall_t": log.wall_t[rows],
        "s": s.reshape(t_len, n), "d": d.reshape(t_len, n), "e_psi": e.reshape(t_len, n),
        "v": x[..., 3], "r": x[..., 4], "xy": x[..., :2],
    }


def belief_scores(rec: CarRecord, truth: dict[str, np.ndarray], car: int, lap_m: float) -> dict[str, Any]:
    """Belief error (RMS per state) and NEES of one car's published beliefs against the truth at their stamps."""
    wall_t = truth["wall_t"]
    if not rec.beliefs or wall_t.size == 0:
        return {"samples": 0}
    received = np.array([b[0] for b in rec.beliefs])
    stamp = np.array([b[1] for b in rec.beliefs])
    offset = float(np.median(np.abs(received - stamp)))
    if offset > BELIEF_STAMP_TOLERANCE_S:
        return {"samples": 0, "note": f"belief stamps are {offset:.1f} s off the wall clock; not scored"}
    keep = (stamp >= wall_t[0]) & (stamp <= wall_t[-1])
    if not np.any(keep):
        return {"samples": 0}
    idx = np.clip(np.searchsorted(wall_t, stamp[keep]), 0, wall_t.size - 1)
    mean = np.stack([b[2] for b, k in zip(rec.beliefs, keep, strict=True) if k])
    cov = np.stack([b[3] for b, k in zip(rec.beliefs, keep, strict=True) if k])
    true = np.stack([truth[k][idx, car] for k in ("s", "d", "e_psi", "v", "r")], axis=-1)
    err = metrics.belief_error(mean, true, lap_m)
    nees = metrics.nees(err, cov)
    rms = metrics.rms(err, axis=0)
    return {
        "samples": int(err.shape[0]),
        "position_error_rms_m": _r(float(np.sqrt(rms[0] ** 2 + rms[1] ** 2))),
        "error_rms": {name: _r(float(v)) for name, v in zip(("s_m", "d_m", "e_psi_rad", "v_mps", "r_radps"),
                                                             rms, strict=True)},
        "error_max_position_m": _r(float(np.nanmax(np.hypot(err[:, 0], err[:, 1])))),
        "nees_mean": _r(float(np.nanmean(nees)), 3),
        "nees_within_chi2_95": _r(float(np.nanmean(nees <= metrics.NEES_CHI2_95)), 3),
    }


def status_value(status: dict, *keys: str) -> Any:
    """The first of `keys` present in a status JSON (nested with dots)."""
    for key in keys:
        value: Any = status
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is not None:
            return value
    return None


def message_counts(rec: CarRecord) -> dict[str, Any]:
    """Beliefs sent: the monitor's own count of the car's beliefs it verified and accepted (signature, freshness,
    replay; a lower bound on what the car sent, never a figure a peer supplies, such as a sequence number span).
    Received and dropped as the car's status counts them (peers.accepted, the sum of peers.drops)."""
    st = rec.status
    drops = status_value(st, "peers.drops")
    return {
        "sent": len(rec.beliefs),
        "received": status_value(st, "peers.accepted"),
        "dropped": sum(drops.values()) if isinstance(drops, dict) else None,
        "dropped_by_reason": {k: v for k, v in drops.items() if v} if isinstance(drops, dict) else None,
        "monitor_bad": rec.bad_messages,
    }


def build_report(result: FleetResult) -> dict[str, Any]:
    """The JSON report of one fleet run (see module docstring)."""
    opts = result.options
    world = result.world
    track = world.track
    lap = track.length_m
    p = world.params
    length = float(np.mean(p.length_m))
    cacc = car_config.CaccSection()
    truth = truth_track_frame(result)
    t = truth["t"]
    driven_s = float(t[-1]) if t.size else 0.0
    s, v, d = truth["s"], truth["v"], truth["d"]
    n = opts.cars

    run = {
        "cars": n, "controller": opts.controller,
        "policy": str(opts.policy_path) if opts.controller == "policy" else None,
        "duration_requested_s": opts.duration_s, "driven_s": _r(driven_s, 2),
        "seed": opts.seed, "world_rate_hz": opts.world_rate_hz, "time": opts.time_mode,
        "driving_wall_s": _r(result.driving_wall_s, 2),
        "real_time_factor": _r(driven_s / result.driving_wall_s, 3) if result.driving_wall_s > 0 else None,
        "world_steps_driven": int(t.size), "track": track.name, "lap_m": _r(lap, 3),
        "end_reason": result.end_reason, "exit_code": result.exit_code,
        "faults": [f.describe() for f in opts.faults],
        "link_injection": "runtime receive path ([peers] inject_delay_s / inject_loss)"
        if any(f.device == "link" for f in opts.faults) else None,
    }
    collisions = [c for c in world.collisions]
    report: dict[str, Any] = {"run": run}
    safety: dict[str, Any] = {
        "collisions": len(collisions),
        "wall_contacts": sum(c["kind"] == "wall" for c in collisions),
        "car_contacts": sum(c["kind"] == "car" for c in collisions),
        "collision_events": collisions,
    }
    per_car: dict[int, dict[str, Any]] = {i: {} for i in range(n)}
    if t.size and n > 1:
        gap, _ = metrics.gaps_ahead(s, lap, length)
        headway = metrics.time_headway(gap, v)
        err = metrics.spacing_error(gap, v, cacc.standstill_m, cacc.time_headway_s)
        follow = metrics.following(gap, v, cacc.standstill_m, cacc.time_headway_s)
        err_following = np.where(follow, err, np.nan)
        leader = metrics.platoon_leader(gap)
        order = metrics.platoon_order(s[0], lap, leader)
        gains = metrics.string_stability_gains(err_following, order)
        zone = 0.5 * (track.lane_width_m + length)
        safety.update({
            "min_gap_m": _r(float(np.nanmin(gap))),
            "crossing_conflicts": metrics.crossing_conflicts(s, track.conflict_points, lap, zone),
            "crossing_zone_m": _r(zone, 3),
        })
        report["platoon"] = {
            "spacing_policy": {"standstill_m": cacc.standstill_m, "headway_s": cacc.time_headway_s},
            "time_headway_s": {k: _r(v_) for k, v_ in metrics.summarize(headway).items()},
            "gap_m": {k: _r(v_) for k, v_ in metrics.summarize(gap).items()},
            "spacing_error_rms_m": _r(float(metrics.rms(err))),
            "spacing_error_rms_following_m": _r(float(metrics.rms(err_following))),
            "following_fraction": _r(float(np.mean(follow)), 3),
            "string_stability": {
                "leader": leader,
                "order": [int(i) for i in order],
                "gains": [_r(float(g), 3) for g in gains],
                "max_gain": _r(float(np.nanmax(gains)) if np.any(np.isfinite(gains)) else None, 3),
                "stable": bool(np.all(gains[np.isfinite(gains)] <= 1.0)),
            },
        }
        for i in range(n):
            per_car[i].update({"min_gap_m": _r(float(np.nanmin(gap[:, i]))),
                               "spacing_error_rms_m": _r(float(metrics.rms(err[:, i]))),
                               "spacing_error_rms_following_m": _r(float(metrics.rms(err_following[:, i])))})
    report["safety"] = safety
    if t.size:
        mean_dev, max_dev = metrics.lane_deviation(d)
        report["lane"] = {"deviation_mean_cm": _r(100.0 * mean_dev, 2), "deviation_max_cm": _r(100.0 * max_dev, 2)}
        report["speed_mps"] = {"mean": _r(float(np.mean(v))), "max": _r(float(np.max(v)))}
        dist = np.sum(np.abs(np.diff(np.unwrap(s * (2 * np.pi / lap), axis=0), axis=0)), axis=0) * lap / (2 * np.pi)
        for i in range(n):
            m_dev, x_dev = metrics.lane_deviation(d[:, i])
            per_car[i].update({
                "mean_speed_mps": _r(float(np.mean(v[:, i]))), "distance_m": _r(float(dist[i]), 2),
                "lane_deviation_mean_cm": _r(100 * m_dev, 2), "lane_deviation_max_cm": _r(100 * x_dev, 2),
            })
    beliefs = {}
    wall_s = result.driving_wall_s or driven_s  # CPU shares are of real seconds (lockstep runs slower than real)
    for i, rec in enumerate(result.cars):
        beliefs[i] = belief_scores(rec, truth, i, lap)
        st = rec.status
        stats = result.proc_stats[i] if i < len(result.proc_stats) else None
        cpu = (stats.cpu_s_end - stats.cpu_s_start) / wall_s if stats and wall_s > 0 else None
        per_car[i].update({
            "messages": message_counts(rec),
            "missed_deadlines": status_value(st, "loop.missed_deadlines"),
            "loop_max_lag_ms": _r(1000.0 * lag, 2) if (lag := status_value(st, "loop.max_lag_s")) is not None else None,
            "guard_counts": status_value(st, "guard.counts"),
            "status_messages": rec.status_count,
            "cpu_percent": _r(100.0 * cpu, 1) if cpu is not None else None,
            "rss_mb": _r(stats.rss_peak_mb, 1) if stats else None,
            "exit_code": rec.exit_code,
            "estimator": status_value(st, "estimator"),
            "safety": status_value(st, "safety"),
            "device_health": {name: d.get("state") for name, d in (status_value(st, "devices") or {}).items()
                              if isinstance(d, dict) and "state" in d},
        })
    scored = [b for b in beliefs.values() if b.get("samples")]
    report["belief"] = {
        "per_car": beliefs,
        "position_error_rms_m": _r(float(np.sqrt(np.mean([b["position_error_rms_m"] ** 2 for b in scored]))))
        if scored else None,
        "nees_mean": _r(float(np.mean([b["nees_mean"] for b in scored if b["nees_mean"] is not None])), 3)
        if scored else None,
        "nees_dof": metrics.NEES_DOF,
    }
    totals = {k: sum((c["messages"][k] or 0) for c in per_car.values()) for k in ("sent", "received", "dropped")}
    report["messages"] = totals
    report["cars"] = per_car
    world_cpu = result.world_cpu_s / wall_s if wall_s > 0 else None
    report["resources"] = {
        "world_cpu_percent_of_run": _r(100.0 * world_cpu, 1) if world_cpu is not None else None,
        "world_rss_peak_mb": _r(result.world_rss_peak_mb, 1),
        "runtimes_cpu_percent_total": _r(sum(c["cpu_percent"] or 0.0 for c in per_car.values()), 1),
        "world_overrun_steps": result.overrun_steps,
        "world_late_ticks": result.late_ticks,
        "lockstep": result.lockstep or None,
        "device_bytes_dropped_unread": sum(d.get("bytes_dropped_unread", 0) for d in result.device_stats.values()),
        "imu_rate_emulated_hz": _r(float(np.median([d["imu_packets"] / 3.0 for d in result.device_stats.values()]))
                                   / world.time_s, 1) if world.time_s > 0 and result.device_stats else None,
    }
    report["resources"]["starved"] = starved(report["resources"], len(t))
    report["devices"] = result.device_stats
    report["monitor"] = result.monitor
    return report


STARVED_OVERRUN_FRACTION = 0.01
"""A run whose world dropped more than this fraction of its steps did not keep real time."""
STARVED_IMU_FRACTION = 0.9
"""A run whose emulated IMUs sent fewer than this fraction of their packets (median car) did not keep their rate."""


def starved(resources: dict[str, Any], steps: int) -> bool:
    """The machine did not keep up: the world dropped steps (more than STARVED_OVERRUN_FRACTION), or its IMUs
    fell below their rate (a device skips the frames of a late wake-up instead of bursting them, so a loop
    that wakes every 20 ms sends 50 of 100 packets a second). The runtimes then really got their IMU at a low
    rate (`imu_fault` low_rate on every car, a parked fleet, is the guard's right answer): such a run tests the
    machine, not the cars."""
    overrun = resources["world_overrun_steps"] > STARVED_OVERRUN_FRACTION * max(steps, 1)
    rate = resources.get("imu_rate_emulated_hz")
    return bool(overrun or (rate is not None and rate < STARVED_IMU_FRACTION * sensors.IMU_RATE_HZ))


def write_report(report: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def summary_table(report: dict[str, Any]) -> str:
    """The headline figures as a small text table (printed at the end of a run, pasted into notes)."""
    run, safety = report["run"], report["safety"]
    platoon = report.get("platoon", {})
    lane = report.get("lane", {})
    belief = report.get("belief", {})
    res = report.get("resources", {})
    rows = [
        ("controller", run["controller"]),
        ("driven", f"{run['driven_s']} s, {run['cars']} cars ({run['end_reason']})"),
        ("time", f"{run.get('time')}, real-time factor {run.get('real_time_factor')} "
                 f"(waited for cars {(res.get('lockstep') or {}).get('wait_s', '-')} s)"),
        ("faults", ", ".join(f"car {f['car']} {f['device']} {f['kind']}@{f['start_s']}" for f in run["faults"]) or "-"),
        ("collisions (wall / car)", f"{safety['collisions']} ({safety['wall_contacts']} / {safety['car_contacts']})"),
        ("min gap", f"{safety.get('min_gap_m')} m"),
        ("time headway median / min", f"{platoon.get('time_headway_s', {}).get('median')} / "
                                      f"{platoon.get('time_headway_s', {}).get('min')} s"),
        ("spacing error RMS (all / following)", f"{platoon.get('spacing_error_rms_m')} / "
                                                f"{platoon.get('spacing_error_rms_following_m')} m"),
        ("string stability max gain", f"{platoon.get('string_stability', {}).get('max_gain')}"),
        ("lane deviation mean / max", f"{lane.get('deviation_mean_cm')} / {lane.get('deviation_max_cm')} cm"),
        ("crossing conflicts", f"{safety.get('crossing_conflicts')}"),
        ("belief position error RMS", f"{belief.get('position_error_rms_m')} m"),
        ("belief NEES mean (dof 5)", f"{belief.get('nees_mean')}"),
        ("messages sent / received / dropped", "{sent} / {received} / {dropped}".format(**report["messages"])),
        ("missed deadlines per car", ", ".join(str(c.get("missed_deadlines")) for c in report["cars"].values())),
        ("CPU world / runtimes (% of a core)",
         f"{res.get('world_cpu_percent_of_run')} / {res.get('runtimes_cpu_percent_total')}"),
        ("RSS per runtime", ", ".join(f"{c.get('rss_mb')}" for c in report["cars"].values()) + " MB"),
        ("machine kept up", "no: STARVED (world overrun steps {world_overrun_steps}, IMU {imu_rate_emulated_hz} Hz "
                            "emulated)".format(**res) if res.get("starved") else "yes"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"| {k:<{width}} | {v} |" for k, v in rows)


def write_trace(result: FleetResult, path: str | Path) -> Path:
    """NPZ of the driving part for offline analysis: truth (t, wall_t, x, u) and every car's beliefs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    log = result.world.truth
    rows = slice(result.ready_index, log.size)
    arrays: dict[str, np.ndarray] = {"t": log.t[rows], "wall_t": log.wall_t[rows], "x": log.x[rows], "u": log.u[rows]}
    for rec in result.cars:
        if rec.beliefs:
            arrays[f"belief{rec.car}_stamp"] = np.array([b[1] for b in rec.beliefs])
            arrays[f"belief{rec.car}_mean"] = np.stack([b[2] for b in rec.beliefs])
            arrays[f"belief{rec.car}_cov"] = np.stack([b[3] for b in rec.beliefs])
    np.savez_compressed(path, **arrays)
    return path


def write_plot(result: FleetResult, path: str | Path) -> Path:
    """PNG: trajectories on the track (walls grey) and bumper gaps over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    truth = truth_track_frame(result)
    world = result.world
    fig, (ax_map, ax_gap) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1, 1.6]})
    for x1, y1, x2, y2 in world.track.walls:
        ax_map.plot([x1, x2], [y1, y2], color="0.6", lw=1.0)
    for c in range(result.options.cars):
        xy = truth["xy"][:, c]
        ax_map.plot(xy[:, 0], xy[:, 1], lw=1.0, label=f"car {c}")
    for ev in world.collisions:
        ax_map.plot(*ev["xy_m"], "rx", ms=10, mew=2)
    ax_map.set_aspect("equal")
    ax_map.set_title("trajectories (x: contact)")
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.legend(fontsize=8, loc="upper right")
    if truth["t"].size and result.options.cars > 1:
        gap, _ = metrics.gaps_ahead(truth["s"], world.track.length_m, float(np.mean(world.params.length_m)))
        step = max(1, truth["t"].size // 3000)
        for c in range(result.options.cars):
            ax_gap.plot(truth["t"][::step], gap[::step, c], lw=1.0, label=f"car {c}")
    ax_gap.set_title("bumper gap to the car ahead")
    ax_gap.set_xlabel("driving time (s)")
    ax_gap.set_ylabel("gap (m)")
    ax_gap.grid(alpha=0.3)
    fig.suptitle(f"marlcc-hil fleet: {result.options.cars} cars, controller {result.options.controller}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

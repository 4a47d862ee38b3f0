"""One `marlcc-hil fleet` run as a bench row: the helper `fleet_soak.py` and `fault_matrix.py` share.

`run(...)` starts the launcher as a user would (its console script, --no-live --no-record), then reads its
JSON report, its trace.npz and the runtimes' logs: exit status, contacts, minimum gap, belief error, the
guard states each car went through and, for a fault, the time from its onset to the faulty car's first
guard reaction (the first `guard: ok -> <state>` line its runtime logged after the onset). Nothing here
passes or fails.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HIL = Path(sys.executable).parent / "marlcc-hil"
GUARD_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .*guard: (\S+) -> (\S+)")


def guard_changes(log_path: Path) -> list[tuple[float, str, str]]:
    """(wall time, from, to) of every guard state change a runtime logged."""
    out = []
    if not log_path.exists():
        return out
    for line in log_path.read_text(errors="replace").splitlines():
        m = GUARD_LINE.match(line)
        if m:
            stamp = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()  # local time, as logged
            out.append((stamp, m.group(2), m.group(3)))
    return out


def add_set_argument(ap) -> None:
    """`--set SECTION.KEY=VALUE` (repeatable) of a bench, passed on to `marlcc-hil fleet --set` (`run`'s settings)."""
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="settings",
                    help="a config setting of every car (marlcc-hil fleet --set; repeatable), e.g. "
                         "safety.beam_lag_max_s=0")


def run(run_dir: Path, controller: str = "policy", seed: int = 0, duration_s: float = 60.0,
        faults: tuple[str, ...] = (), cars: int = 5, target_speed: float | None = 0.9,
        fault_car: int | None = None, fault_start_s: float | None = None, track: str = "testbed",
        relay: bool = True, settings: tuple[str, ...] = ()) -> dict:
    """Run one fleet and return its row (see the module docstring)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    report_path = run_dir / "report.json"
    cmd = [str(HIL), "fleet", "--cars", str(cars), "--duration", str(duration_s), "--controller", controller,
           "--seed", str(seed), "--no-live", "--no-record", "--run-dir", str(run_dir / "run"),
           "--report", str(report_path), "--track", track]
    if target_speed is not None:
        cmd += ["--target-speed", str(target_speed)]
    if not relay:
        cmd.append("--no-relay")
    for spec in faults:
        cmd += ["--fault", spec]
    for spec in settings:
        cmd += ["--set", spec]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=duration_s + 300)
    wall = time.monotonic() - t0
    (run_dir / "launcher.log").write_text(proc.stdout + proc.stderr)
    row: dict = {"controller": controller, "seed": seed, "track": track, "faults": list(faults), "relay": relay,
                 "settings": list(settings),
                 "exit_code": proc.returncode,
                 "wall_s": round(wall, 1)}
    if not report_path.exists():
        row["error"] = (proc.stderr or proc.stdout)[-400:]
        return row
    r = json.loads(report_path.read_text())
    safety = r["safety"]
    row.update({
        "driven_s": r["run"]["driven_s"], "end_reason": r["run"]["end_reason"],
        "collisions": safety["collisions"], "collision_events": safety["collision_events"],
        "min_gap_m": safety["min_gap_m"], "belief_error_rms_m": r["belief"]["position_error_rms_m"],
        "distance_m": {c: v["distance_m"] for c, v in r["cars"].items()},
        "guard_states": {c: {k: n for k, n in (v["guard_counts"] or {}).items() if n}
                         for c, v in r["cars"].items()},
        "missed_deadlines": [v["missed_deadlines"] for v in r["cars"].values()],
        "starved": r["resources"].get("starved"), "imu_rate_emulated_hz": r["resources"].get("imu_rate_emulated_hz"),
        "time": r["run"].get("time"), "real_time_factor": r["run"].get("real_time_factor"),
    })
    if fault_car is not None:
        car = str(fault_car)
        row["fault_car"] = fault_car
        row["fault_car_belief_error_rms_m"] = (r["belief"]["per_car"].get(car) or {}).get("position_error_rms_m")
        row["fault_car_states"] = row["guard_states"].get(car, {})
        row["fault_car_device_health"] = r["cars"].get(car, {}).get("device_health")
        row["reaction_s"] = reaction_time(run_dir / "run", fault_car, fault_start_s or 0.0)
    return row


def reaction_time(run_dir: Path, car: int, start_s: float) -> float | None:
    """Seconds from the fault's onset to the car's first guard change away from ok after it (None: none)."""
    trace = run_dir / "trace.npz"
    if not trace.exists():
        return None
    with np.load(trace) as z:
        if z["wall_t"].size == 0:
            return None
        onset = float(z["wall_t"][0]) + start_s
    for stamp, old, new in guard_changes(run_dir / f"car{car}.log"):
        if stamp >= onset - 0.05 and old == "ok" and new != "ok":
            return round(stamp - onset, 2)
    return None


def write_json(rows: list[dict], path: Path | None, **meta) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**meta, "rows": rows}, indent=2))


def print_misses(rows: list[dict], what: str, label: str) -> None:
    """The closing lines of a table: how many rows met the target, then each row that missed it."""
    missed = [r for r in rows if r["exit_code"] != 0 or r.get("collisions")]
    print(f"\n{len(rows) - len(missed)}/{len(rows)} {what} exit 0 without contact")
    starved = [r[label] if label in r else label.format(**r) for r in rows if r.get("starved")]
    if starved:
        print(f"  starved (the machine did not keep the world's rates; the guard's answer to what reached the cars): "
              f"{', '.join(map(str, starved))}")
    for r in missed:
        print(f"  {r[label] if label in r else label.format(**r)}: exit {r['exit_code']}, "
              f"events {r.get('collision_events')}")

"""Fault matrix of the emulated fleet: every fault kind on every device of one car, a 60 s fleet run each.

    .venv/bin/python bench/fault_matrix.py [--cells all | DEVICE:KIND ...] [--car 2] [--start 10] \
        [--end 40] [--controller policy] [--duration 60] [--out out/fault_matrix] [--json out/bench/fault_matrix.json]

Devices: `imu`, `motor`, each ultrasonic mount (`ultrasonic.front`, ...) with the kinds off, stuck, garbage,
wrong, slow, delayed, intermittent (default magnitudes, `vehicle/hil_sim/faults.py`), from `--start` (10 s)
to `--end` (none: to the end of the run); and `link` with delayed (0.1 s) and loss (0.3) on every car for
the whole run. Per cell: exit status, contacts, minimum gap, the time from the onset to the faulty car's
first guard reaction, the guard states it went through (ticks), its belief error (RMS over the run) and
its device health at the end. Zero contacts in every cell is the target; the table ends with the cells
that miss it. 51 cells at about 70 s each: about an hour on this machine; `--cells` runs a subset, e.g.
`--cells imu:stuck motor:off ultrasonic.front:*`.
"""

from __future__ import annotations

import argparse
import fnmatch
from pathlib import Path

import fleet_runs

from marlcc.shared import sensors
from marlcc.vehicle.hil_sim.faults import DEVICE_KINDS

DEVICES = ("imu", "motor", *(f"ultrasonic.{m}" for m in sensors.MOUNT_NAMES))
LINK_CELLS = {"link:delayed": "all.link=delayed:0.1", "link:loss": "all.link=loss:0.3"}


def all_cells() -> list[str]:
    return [f"{d}:{k}" for d in DEVICES for k in DEVICE_KINDS] + list(LINK_CELLS)


def fault_spec(cell: str, car: int, start_s: float, end_s: float | None) -> str:
    if cell in LINK_CELLS:
        return LINK_CELLS[cell]
    device, kind = cell.split(":")
    window = f"@{start_s:g}" + (f"-{end_s:g}" if end_s is not None else "")
    return f"{car}.{device}={kind}{window}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", nargs="+", default=["all"], help="DEVICE:KIND patterns (fnmatch), or all")
    ap.add_argument("--car", type=int, default=2)
    ap.add_argument("--start", type=float, default=10.0)
    ap.add_argument("--end", type=float)
    ap.add_argument("--controller", default="policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=Path("out/fault_matrix"))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-relay", action="store_true", help="cars without the e-stop relay (marlcc-hil --no-relay)")
    fleet_runs.add_set_argument(ap)
    args = ap.parse_args()
    cells = [c for c in all_cells() if any(p == "all" or fnmatch.fnmatch(c, p) for p in args.cells)]
    rows = []
    print("| cell | exit | contacts | min gap m | reaction s | faulty car's guard states (ticks) | belief err cm | "
          "health at end |")
    print("| --- | ---: | ---: | ---: | ---: | --- | ---: | --- |")
    for cell in cells:
        spec = fault_spec(cell, args.car, args.start, args.end)
        link = cell in LINK_CELLS
        row = fleet_runs.run(args.out / cell.replace(":", "-"), args.controller, args.seed, args.duration, (spec,),
                             fault_car=args.car, fault_start_s=0.0 if link else args.start, relay=not args.no_relay,
                             settings=tuple(args.settings))
        row["cell"] = cell
        rows.append(row)
        fleet_runs.write_json(rows, args.json, car=args.car, start_s=args.start, end_s=args.end,
                              controller=args.controller, duration_s=args.duration)
        states = ", ".join(f"{k} {n}" for k, n in row.get("fault_car_states", {}).items() if k != "ok")
        err = row.get("fault_car_belief_error_rms_m")
        health = {k.removeprefix("ultrasonic."): v for k, v in (row.get("fault_car_device_health") or {}).items()
                  if v != "ok"}
        code = f"{row['exit_code']}{' (starved)' if row.get('starved') else ''}"
        print(f"| {cell} | {code} | {row.get('collisions', '-')} | {row.get('min_gap_m', '-')} | "
              f"{'-' if link or row.get('reaction_s') is None else row['reaction_s']} | {states or '-'} | "
              f"{'-' if err is None else round(100 * err, 1)} | {health or 'all ok'} |", flush=True)
    fleet_runs.print_misses(rows, "cells", "cell")


if __name__ == "__main__":
    main()

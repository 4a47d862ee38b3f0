"""Clean-run soak of the emulated fleet: `marlcc-hil fleet`, 5 cars, 60 s, with the policy and with CACC at
seeds 0-9; a table of exit status, contacts, minimum gap, belief error and guard interventions.

    .venv/bin/python bench/fleet_soak.py [--seeds 0-9] [--controllers policy cacc] [--duration 60] \
        [--out out/soak] [--json out/bench/fleet_soak.json]

`--track FILE` runs the fleet on another map (a track file: the shipped policy on a layout it was not
trained on), e.g. `--track shared/tracks/oval_chicane.toml --controllers policy --seeds 0-4`.

With `--fault SPEC` (repeatable) every run has those faults: a fault scenario judged over seeds, not one run,
e.g. the CI fault fleet (CACC at the runtime's own speed):

    .venv/bin/python bench/fleet_soak.py --controllers cacc --target-speed runtime --seeds 0-9 \
        --fault 4.motor=off@10-20 --fault 2.ultrasonic.front=off@30 --out out/soak-motor

Each run takes about 65-75 s of wall time here (20 runs: about 25 min); run it alone, the machine's two
cores are what the fleet's six processes share. The target: exit 0 and zero contacts in every row.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import fleet_runs


def seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-9", help="seed range, e.g. 0-9 (default)")
    ap.add_argument("--controllers", nargs="+", default=["policy", "cacc"])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="a fault in every run (marlcc-hil fleet --fault; repeatable): a fault scenario over seeds, "
                         "e.g. the CI one: --fault 4.motor=off@10-20 --fault 2.ultrasonic.front=off@30")
    ap.add_argument("--target-speed", default="0.9",
                    help="cruise speed, m/s (default 0.9), or 'runtime': the runtime's own (as the fleet tests)")
    ap.add_argument("--track", default="testbed", help="map: testbed, ring or a track file (default testbed)")
    ap.add_argument("--out", type=Path, default=Path("out/soak"))
    ap.add_argument("--json", type=Path)
    fleet_runs.add_set_argument(ap)
    args = ap.parse_args()
    speed = None if args.target_speed == "runtime" else float(args.target_speed)
    rows = []
    print("| controller | seed | exit | contacts | min gap m | belief err cm | interventions (car: state x ticks) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for controller in args.controllers:
        for seed in seeds(args.seeds):
            row = fleet_runs.run(args.out / f"{controller}-{seed}", controller, seed, args.duration,
                                 faults=tuple(args.fault), target_speed=speed, track=args.track,
                                 settings=tuple(args.settings))
            rows.append(row)
            fleet_runs.write_json(rows, args.json, duration_s=args.duration)
            states = "; ".join(f"{c}: " + ", ".join(f"{k} x{n}" for k, n in s.items() if k != "ok")
                               for c, s in row.get("guard_states", {}).items() if set(s) - {"ok"})
            err = row.get("belief_error_rms_m")
            code = f"{row['exit_code']}{' (starved)' if row.get('starved') else ''}"
            print(f"| {controller} | {seed} | {code} | {row.get('collisions', '-')} | "
                  f"{row.get('min_gap_m', '-')} | {'-' if err is None else round(100 * err, 1)} | {states} |",
                  flush=True)
    fleet_runs.print_misses(rows, "runs", "{controller} seed {seed}")


if __name__ == "__main__":
    main()

"""HIL world cost: physics step, ray-cast ranges and IMU emulation per second of emulated time.

    .venv/bin/python bench/hil_world.py [--cars 1 5 10] [--seconds 5] [--json out/bench_hil_world.json]

For each fleet size it plays `--seconds` of emulated time without runtimes (the bench drains every
pty's reader side each step, untimed, as a runtime would) and reports the CPU time each part takes and
the share of one core the whole world needs at 200 Hz. The fleet run itself reports the launcher's CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from marlcc.shared import sensors
from marlcc.shared.track import testbed
from marlcc.vehicle.hil_sim import faults as F
from marlcc.vehicle.hil_sim.devices import ImuEmulator, UltrasonicEmulator
from marlcc.vehicle.hil_sim.world import World, WorldConfig


def bench(cars: int, seconds: float, rate_hz: float = 200.0) -> dict:
    world = World(testbed(), WorldConfig(cars=cars, seed=0))
    rng = np.random.default_rng(0)
    imus = [ImuEmulator(world, c, F.Injector([], "imu", 9, rng)) for c in range(cars)]
    uss = [UltrasonicEmulator(world, c, {m: F.Injector([], f"ultrasonic.{m}", 1, rng) for m in sensors.MOUNT_NAMES},
                              phase_s=c / (cars * 10.0)) for c in range(cars)]
    ports = [p for d in (*imus, *uss) for p in (d.ports.values() if isinstance(d, UltrasonicEmulator) else [d.port])]
    readers = [os.open(p.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK) for p in ports]
    dt = 1.0 / rate_hz
    spent = {"step": 0.0, "imu": 0.0, "ultrasonic": 0.0}
    steps = int(seconds * rate_hz)
    for i in range(steps):
        now = i * dt
        for c in range(cars):
            world.set_command(c, 0.8, 0.0)
        t0 = time.perf_counter()
        world.step(dt)
        t1 = time.perf_counter()
        for d in imus:
            d.poll(now)
        t2 = time.perf_counter()
        for d in uss:
            d.poll(now)
        t3 = time.perf_counter()
        for fd in readers:
            try:
                os.read(fd, 4096)
            except BlockingIOError:
                pass
        spent["step"] += t1 - t0
        spent["imu"] += t2 - t1
        spent["ultrasonic"] += t3 - t2
    for fd in readers:
        os.close(fd)
    for p in ports:
        p.close()
    row = {"cars": cars, "emulated_s": seconds}
    row.update({f"{k}_us_per_step": 1e6 * v / steps for k, v in spent.items()})
    row["core_share_percent"] = 100.0 * sum(spent.values()) / seconds
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cars", type=int, nargs="+", default=[1, 5, 10])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = [bench(n, args.seconds) for n in args.cars]
    print(f"{'cars':>5} {'step us':>9} {'imu us':>8} {'ranges us':>10} {'core %':>7}   (per 200 Hz world step)")
    for r in rows:
        print(f"{r['cars']:>5} {r['step_us_per_step']:>9.1f} {r['imu_us_per_step']:>8.1f} "
              f"{r['ultrasonic_us_per_step']:>10.1f} {r['core_share_percent']:>7.1f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()

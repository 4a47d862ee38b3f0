"""`marlcc-vehicle`: the runtime of one car."""

from __future__ import annotations

import argparse
import sys

COMMANDS = {
    "run": "run the car's control loop (the default: `marlcc-vehicle --id 3 [--config car.toml]`)",
    "probe": "print live parsed readings of one serial device (bench work on a real car)",
    "replay": "re-run estimator and controller on a recorded log and report differences",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-vehicle",
        description="Runtime of one connected car: reads ultrasonic and IMU devices over serial, fuses them "
        "in a UKF, exchanges beliefs with peers over Zenoh, runs the ONNX policy and drives the motor "
        "controller through feedback linearization and a safety guard.",
        epilog="commands:\n" + "\n".join(f"  {k:<8} {v}" for k, v in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", nargs="?", choices=sorted(COMMANDS), default="run")
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    print("marlcc-vehicle: not implemented yet (see the vehicle runtime issue)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

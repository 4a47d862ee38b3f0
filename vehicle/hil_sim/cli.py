"""`marlcc-hil`: the hardware-in-the-loop emulator and the emulated fleet."""

from __future__ import annotations

import argparse
import sys

COMMANDS = {
    "fleet": "start the world and N real marlcc-vehicle processes on emulated serial devices; report and plot",
    "world": "run only the emulated world (devices on ptys) for runtimes started by hand",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-hil",
        description="Hardware-in-the-loop emulator: a physics world that plays every car's serial devices on "
        "pseudo-terminals so unmodified marlcc-vehicle processes drive emulated cars.",
        epilog="commands:\n" + "\n".join(f"  {k:<6} {v}" for k, v in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=sorted(COMMANDS))
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    print("marlcc-hil: not implemented yet (see the HIL issue)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""`marlcc-train`: training, evaluation, plots and ONNX export."""

from __future__ import annotations

import argparse
import sys

COMMANDS = {
    "train": "train an algorithm on a scenario (progress, CSV/TensorBoard logs, checkpoints, resumable)",
    "evaluate": "evaluate a checkpoint or a classical controller: return, collisions, spacing error, ...",
    "plot": "training curves over seeds with confidence bands (PNG)",
    "export": "write the deterministic belief-conditioned actor to ONNX with layout metadata",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-train",
        description="Offline trainer of MARL-CC and its baselines on the vectorized fleet simulator.",
        epilog="commands:\n" + "\n".join(f"  {k:<9} {v}" for k, v in COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=sorted(COMMANDS))
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    print("marlcc-train: not implemented yet (see the learner issue)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

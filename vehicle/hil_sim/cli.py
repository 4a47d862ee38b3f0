"""`marlcc-hil`: the hardware-in-the-loop emulator and the emulated fleet."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from marlcc.shared.track import by_name
from marlcc.vehicle.hil_sim import faults as F
from marlcc.vehicle.hil_sim.fleet import DEFAULT_POLICY, EXIT_STARTUP, Fleet, FleetOptions

COMMANDS = {
    "fleet": "start the world and N real marlcc-vehicle processes on emulated serial devices; report and plot",
    "world": "run only the emulated world (devices on ptys) for runtimes started by hand with its configs",
}
EXIT_USAGE = 2


def _add_run_arguments(p: argparse.ArgumentParser, spawn: bool) -> None:
    p.add_argument("--cars", type=int, default=5, help="number of cars (default 5)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of driving once every car is up (default 60)")
    p.add_argument("--controller", choices=("auto", "policy", "cacc"), default="auto",
                   help=f"runtime controller; auto = policy if {DEFAULT_POLICY} exists, else cacc (default auto)")
    p.add_argument("--policy", default=DEFAULT_POLICY, help=f"ONNX model for the policy controller ({DEFAULT_POLICY})")
    p.add_argument("--faults", type=Path, help="fault scenario TOML file ([[fault]] tables; see faults.py)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="one fault CAR.DEVICE=KIND[:MAGNITUDE][@START[-END]], e.g. 2.imu=stuck@10 (repeatable)")
    p.add_argument("--target-speed", type=float, help="cruise speed of every car, m/s (default: the runtime's)")
    p.add_argument("--seed", type=int, default=0, help="world seed: parameters, noise, dropouts (default 0)")
    p.add_argument("--track", default="testbed",
                   help="the map: testbed, ring, or a track file (.toml, e.g. shared/tracks/oval_chicane.toml)")
    p.add_argument("--world-rate", type=float, default=200.0, help="physics rate, Hz (default 200)")
    p.add_argument("--time", choices=("lockstep", "real"), default="lockstep",
                   help="lockstep: the runtimes keep the world's emulated clock and the world waits for a car that "
                        "has not ticked, so a host too small for the fleet runs it slower than real time; real: "
                        "the host's real time, steps the world cannot keep up with are dropped (default lockstep)")
    p.add_argument("--runtime-niceness", type=int, default=0,
                   help="run the car runtimes this much nicer than the world (default 0: equal); above 0, on a "
                        "host too small for the fleet the cars run late, not the emulated physics and sensors")
    p.add_argument("--run-dir", type=Path, default=Path("out/fleet-run"),
                   help="configs, runtime logs, recordings, trace.npz of truth and beliefs (default out/fleet-run)")
    p.add_argument("--report", type=Path, help="write the JSON report here")
    p.add_argument("--plot", type=Path, help="write the PNG plot here (trajectories, gaps)")
    p.add_argument("--no-live", action="store_true", help="no live view (a summary line every 10 s instead)")
    p.add_argument("--no-record", action="store_true", help="runtimes write no MCAP logs")
    p.add_argument("--tls", action="store_true",
                   help="Zenoh over mutual TLS with access control (a CA and certificates made for the run)")
    p.add_argument("--no-relay", action="store_true",
                   help="cars without the e-stop relay on the ESC's power (devices.relay): a motor controller that "
                        "holds its outputs cannot be stopped")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="settings",
                   help="a config setting of every car, after the fleet's own (repeatable; VALUE in TOML), e.g. "
                        "--set safety.beam_lag_max_s=0: one parameter's A/B over seeds without editing code")
    p.add_argument("--startup-timeout", type=float, default=40.0 if spawn else 600.0,
                   help="seconds for every car to come up")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-hil",
        description="Hardware-in-the-loop emulator: a physics world that plays every car's serial devices on "
        "pseudo-terminals so unmodified marlcc-vehicle processes drive emulated cars.",
        epilog="commands:\n" + "\n".join(f"  {k:<6} {v}" for k, v in COMMANDS.items())
        + "\n\nexit status: 0 ok, 3 collision, 4 a car stopped answering, 5 start-up failed, 130 interrupted",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{fleet,world}")
    for name, spawn in (("fleet", True), ("world", False)):
        _add_run_arguments(sub.add_parser(name, help=COMMANDS[name], description=COMMANDS[name]), spawn)
    return parser


def options_from_args(args: argparse.Namespace) -> FleetOptions:
    """FleetOptions from parsed arguments (raises ValueError / FaultError with a clear message)."""
    by_name(args.track)  # a bad name or track file: its one-line error before anything starts
    fault_list = F.load_scenario(args.faults, args.cars) if args.faults else []
    fault_list += [F.parse_spec(spec, args.cars) for spec in args.fault]
    controller = args.controller
    if controller == "auto":
        controller = "policy" if Path(args.policy).is_file() else "cacc"
        if controller == "cacc":
            print(f"marlcc-hil: {args.policy} not found, driving with --controller cacc", file=sys.stderr)
    return FleetOptions(
        cars=args.cars, duration_s=args.duration, controller=controller, policy_path=args.policy,
        faults=tuple(fault_list), seed=args.seed, world_rate_hz=args.world_rate,
        time_mode=args.time, runtime_niceness=args.runtime_niceness, run_dir=args.run_dir,
        target_speed_mps=args.target_speed, startup_timeout_s=args.startup_timeout,
        record=not args.no_record, spawn=args.command == "fleet", tls=args.tls, track=args.track,
        relay=not args.no_relay, settings=tuple(args.settings),
    )


def main(argv: list[str] | None = None) -> int:
    from marlcc.vehicle.hil_sim.liveview import LiveView
    from marlcc.vehicle.hil_sim.report import build_report, summary_table, write_plot, write_report, write_trace

    args = build_parser().parse_args(argv)
    try:
        options = options_from_args(args)
    except (ValueError, OSError) as exc:
        print(f"marlcc-hil: {exc}", file=sys.stderr)
        return EXIT_USAGE
    view = LiveView(interactive=False if args.no_live else None)
    with Fleet(options, on_view=view) as fleet:
        try:
            fleet.start()
        except (OSError, ValueError) as exc:
            print(f"marlcc-hil: start-up failed: {exc}", file=sys.stderr)
            return EXIT_STARTUP
        if not options.spawn:
            for car in range(options.cars):
                print(f"car {car}: marlcc-vehicle --id {car} --config {options.run_dir / f'car{car}.toml'}")
        result = fleet.run()
    report = build_report(result)
    if args.report:
        write_report(report, args.report)
    if args.plot:
        write_plot(result, args.plot)
    write_trace(result, options.run_dir / "trace.npz")
    print(summary_table(report))
    if result.exit_code:
        print(f"marlcc-hil: {result.end_reason}; exit {result.exit_code}"
              + (f" ({len(result.world.collisions)} collisions)" if result.world.collisions else ""), file=sys.stderr)
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())

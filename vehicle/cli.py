"""`marlcc-vehicle`: the runtime of one car.

    marlcc-vehicle --id 3 --config car.toml          run the car (SIGTERM/SIGINT: neutral, close log, exit 0)
    marlcc-vehicle --config car.toml --check         validate config, open the devices, load the model, exit
    marlcc-vehicle probe /dev/ttyUSB0 --device imu   print live parsed readings of one device
    marlcc-vehicle replay logs/car3-....mcap         re-run estimator and controller on a log, report differences
    marlcc-vehicle report logs/*.mcap [--trace RUN/trace.npz]   what each car did, from its log (and the truth)
    marlcc-vehicle keys --out car3.key --id 3        create a car's signing key, print its roster line
    marlcc-vehicle install-service --id 3 --config /home/pi/car.toml --user pi
                                                     write the systemd unit that runs this car at boot
    marlcc-vehicle calibrate --config car.toml       steering centre and end stops, ESC neutral and gain -> config
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

COMMANDS = {
    "run": "run the car's control loop (the default: `marlcc-vehicle --id 3 [--config car.toml]`)",
    "probe": "print live parsed readings of one serial device (bench work on a real car)",
    "replay": "re-run estimator and controller on a recorded log and report differences",
    "report": "summarise the cars' logs: guard states, deadlines, tick compute, belief (against a HIL trace)",
    "keys": "create a car's Ed25519 signing key file and print its public key as a roster line",
    "install-service": "write the systemd unit (Type=notify, watchdog, restart on failure) that runs this car",
    "calibrate": "walk through steering centre and end stops, ESC neutral and forward gain; write them to the config",
}
DEFAULT_CONFIG = "car.toml"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marlcc-vehicle",
        description="Runtime of one connected car: reads ultrasonic and IMU devices over serial, fuses them "
        "in a UKF, exchanges beliefs with peers over Zenoh, runs the ONNX policy and drives the motor "
        "controller through feedback linearization and a safety guard.",
        epilog="commands:\n" + "\n".join(f"  {k:<16} {v}" for k, v in COMMANDS.items())
        + "\n\n`marlcc-vehicle probe --help`, `replay --help`, `report --help`, `keys --help`, "
        "`install-service --help` and `calibrate --help` give their options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", nargs="?", choices=["run"], default="run", help="run (default)")
    parser.add_argument("--id", type=int, default=None, help="car id (overrides car.id of the config)")
    parser.add_argument("--config", default=DEFAULT_CONFIG, help=f"TOML config (default ./{DEFAULT_CONFIG})")
    parser.add_argument("--controller", choices=["policy", "cacc"], default=None,
                        help="override policy.controller: cacc = classical CACC + lane keeping + FCFS crossing")
    parser.add_argument("--check", action="store_true", help="validate config, devices and model, then exit")
    parser.add_argument("--log", default=None, help="log file path (default: record.directory/car<id>-<time>.mcap)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds (tests, bench)")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def probe_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="marlcc-vehicle probe", description=COMMANDS["probe"])
    p.add_argument("port")
    p.add_argument("--device", choices=["imu", "ultrasonic"], required=True)
    p.add_argument("--baud", type=int, default=None)
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    return p


def replay_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="marlcc-vehicle replay", description=COMMANDS["replay"])
    p.add_argument("log")
    p.add_argument("--policy", default=None, help="model to use instead of the recorded policy.path")
    p.add_argument("--json", default=None, help="write the report as JSON here")
    return p


def report_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="marlcc-vehicle report", description=COMMANDS["report"])
    p.add_argument("logs", nargs="+", help="MCAP logs, one per car (e.g. RUN_DIR/logs/*.mcap of a HIL fleet run)")
    p.add_argument("--trace", default=None, help="the HIL world's truth (RUN_DIR/trace.npz): score the beliefs")
    p.add_argument("--json", default=None, help="write the report as JSON here")
    return p


def keys_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="marlcc-vehicle keys", description=COMMANDS["keys"],
        epilog="The key file is created with mode 0600 and never overwritten: on an existing file the command "
        "prints that key's roster line. Point security.key_file at it; collect the printed lines under [cars] "
        "in the fleet's roster file (security.roster) on every car.")
    p.add_argument("--out", required=True, help="key file to create (PEM, PKCS #8)")
    p.add_argument("--id", type=int, required=True, help="the car's id (the roster line's key)")
    return p


def install_service_parser() -> argparse.ArgumentParser:
    from marlcc.vehicle.service import DEFAULT_UNIT_DIR, DEFAULT_WATCHDOG_S

    p = argparse.ArgumentParser(
        prog="marlcc-vehicle install-service", description=COMMANDS["install-service"],
        epilog="ExecStart is this environment's marlcc-vehicle script with --id and the config's absolute path; "
        "the working directory is the config's folder. An existing unit file is kept unless --force.")
    p.add_argument("--id", type=int, required=True, help="the car's id")
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"the car's TOML config (default ./{DEFAULT_CONFIG})")
    p.add_argument("--user", default=None, help="run as this user, in group dialout (default: root)")
    p.add_argument("--out", default=str(DEFAULT_UNIT_DIR), help=f"folder of the unit file (default {DEFAULT_UNIT_DIR})")
    p.add_argument("--watchdog-s", type=float, default=DEFAULT_WATCHDOG_S,
                   help=f"WatchdogSec: restart the car when its loop stalls this long (default {DEFAULT_WATCHDOG_S:g})")
    p.add_argument("--force", action="store_true", help="overwrite an existing unit file")
    return p


def calibrate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="marlcc-vehicle calibrate", description=COMMANDS["calibrate"],
        epilog="Put the car on a stand first (driven wheels off the ground). At each pulse prompt: Enter accepts, "
        "+N/-N nudges by N us, a number sets the pulse, q aborts with the config unchanged. Both channels are "
        "sent neutral at the end. The config is rewritten from its parsed values (comments are not kept); the "
        "file written over is kept as <config>.bak.")
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"the car's TOML config (default ./{DEFAULT_CONFIG})")
    p.add_argument("--port", default=None, help="the Maestro's port (default: devices.motor of the config)")
    p.add_argument("--out", default=None, help="write the calibrated config here (default: over --config)")
    return p


def calibrate(argv: list[str], ask=input, say=print) -> int:
    args = calibrate_parser().parse_args(argv)
    import dataclasses
    import shutil

    from marlcc.vehicle import calibrate as cal
    from marlcc.vehicle.config import ConfigError, load_config, write_config
    from marlcc.vehicle.drivers.serial_port import SerialWriter

    name = "marlcc-vehicle calibrate"
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"{name}: bad config: {exc}", file=sys.stderr)
        return 2
    port = args.port or cfg.devices.motor
    writer = SerialWriter(port, cfg.devices.motor_baud)
    if not writer.open(time.monotonic()):
        print(f"{name}: cannot open the Maestro at {port}", file=sys.stderr)
        return 2
    send = cal.maestro_sender(lambda data: writer.write(data, time.monotonic()))
    new = None
    try:
        new = cal.run(cal.Session(send, ask, say), cfg.calibration, cfg.vehicle.max_steer_rad)
    except cal.Aborted:
        say("aborted: the config is unchanged")
    except (OSError, ValueError) as exc:
        print(f"{name}: {exc}; the config is unchanged", file=sys.stderr)
    finally:
        final = new or cfg.calibration
        for servo in (final.steering, final.throttle):
            writer.write(servo.to_maestro().neutral(), time.monotonic())
        writer.close()
    if new is None:
        return 1
    out = Path(args.out or args.config)
    if out.exists():
        shutil.copyfile(out, out.with_name(out.name + ".bak"))
    write_config(dataclasses.replace(cfg, calibration=new), out)
    for label, servo in (("steering", new.steering), ("throttle", new.throttle)):
        say(f"{label}: channel {servo.channel}, neutral {servo.neutral_us:.0f} us, {servo.us_per_unit:.1f} us per "
            f"{'rad' if label == 'steering' else 'm/s'}, limits {servo.min_us:.0f}-{servo.max_us:.0f} us")
    say(f"wrote {out}")
    return 0


def _load(args: argparse.Namespace):
    from marlcc.vehicle.config import ConfigError, load_config

    try:
        return load_config(args.config, car_id=args.id, controller=args.controller)
    except ConfigError as exc:
        print(f"marlcc-vehicle: bad config: {exc}", file=sys.stderr)
        return None


def check(cfg) -> int:
    """Open every device once and load the model; one line per item."""
    from marlcc.vehicle.config import ConfigError
    from marlcc.vehicle.drivers.serial_port import open_port
    from marlcc.vehicle.keys import load_security
    from marlcc.vehicle.policy import OnnxPolicy, PolicyError

    ok = True
    d = cfg.devices
    ports = [("imu", d.imu, d.imu_baud), ("motor", d.motor, d.motor_baud)]
    ports += [(f"ultrasonic.{m}", p, d.ultrasonic_baud) for m, p in d.ultrasonic.items()]
    print(f"config: ok (car {cfg.car.id}, fleet {cfg.car.fleet}, map {cfg.car.track}, "
          f"controller {cfg.policy.controller})")
    for name, port, baud in ports:
        try:
            open_port(port, baud, 0.05).close()
            print(f"device {name}: ok ({port})")
        except Exception as exc:  # report every failing device, not just the first
            ok = False
            print(f"device {name}: FAILED to open {port}: {exc}")
    try:
        sec = load_security(cfg)
        signing = f"signing as car {cfg.car.id}" if sec.signer else "UNSIGNED (security.required = false)"
        print(f"security: ok ({signing}, roster of {len(sec.roster.keys)} cars)")
    except ConfigError as exc:
        ok = False
        print(f"security: FAILED: {exc}")
    if cfg.policy.controller == "policy":
        try:
            policy = OnnxPolicy(cfg.policy.path, cfg.policy.lane_keeping_assist, cfg.cacc)
            print(f"policy: ok ({cfg.policy.path}, action scale {policy.action_scale.tolist()})")
        except PolicyError as exc:
            ok = False
            print(f"policy: FAILED: {exc}")
    return 0 if ok else 1


def run(args: argparse.Namespace) -> int:
    cfg = _load(args)
    if cfg is None:
        return 2
    if args.check:
        return check(cfg)
    from marlcc.vehicle.config import ConfigError
    from marlcc.vehicle.policy import PolicyError
    from marlcc.vehicle.runtime import Runtime
    from marlcc.vehicle.service import Notifier

    try:
        runtime = Runtime(cfg, args.log, Notifier.from_environment())
    except PolicyError as exc:
        print(f"marlcc-vehicle: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:  # keys and roster are read here
        print(f"marlcc-vehicle: bad config: {exc}", file=sys.stderr)
        return 2

    def stop(signum, _frame) -> None:
        runtime.stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        runtime.open()
    except Exception as exc:  # zenoh raises its own error type for a busy or bad endpoint
        runtime.close()
        print(f"marlcc-vehicle: cannot start: {exc} (zenoh listen {cfg.zenoh.listen}, connect {cfg.zenoh.connect})",
              file=sys.stderr)
        return 2
    log_path = runtime.recorder.path if runtime.recorder else "off"
    logging.getLogger("marlcc.vehicle").info("car %d: %s at %.0f Hz, log %s", cfg.car.id, cfg.policy.controller,
                                             cfg.loop.rate_hz, log_path)
    if args.duration is not None:
        timer = threading.Timer(args.duration, runtime.stop_event.set)
        timer.daemon = True
        timer.start()
    try:
        runtime.run()
    finally:
        runtime.close()
    return 0


def probe(argv: list[str]) -> int:
    args = probe_parser().parse_args(argv)
    from marlcc.vehicle.drivers import imu, ultrasonic

    if args.device == "imu":
        port = imu.ImuPort(args.port, args.baud or imu.BAUD)
        names = {imu.TYPE_ACCEL: "accel m/s^2", imu.TYPE_GYRO: "gyro rad/s", imu.TYPE_ANGLES: "angles rad"}

        def show(item) -> str:
            return f"{names[item.kind]:<12} " + " ".join(f"{v:+9.4f}" for v in item.values) + f"  extra {item.extra}"
    else:
        port = ultrasonic.UltrasonicPort(args.port, args.baud or ultrasonic.BAUD)

        def show(item) -> str:
            return f"range {item:5d} mm"

    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    port.start()
    start = time.monotonic()
    try:
        while not stop["now"] and (args.seconds is None or time.monotonic() - start < args.seconds):
            for t, item in port.drain():
                print(f"{t - start:9.3f}  {show(item)}", flush=True)
            time.sleep(0.02)
    finally:
        port.stop()
    h = port.health()
    print(f"frames {h.frames}, checksum errors {h.checksum_errors}, bytes skipped {h.bytes_skipped}, "
          f"reconnects {h.reconnects}, connected {h.connected}")
    return 0


def replay(argv: list[str]) -> int:
    args = replay_parser().parse_args(argv)
    from marlcc.vehicle.replay import format_report, replay_log

    report = replay_log(args.log, policy_path=args.policy)
    print(format_report(report))
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


def keys(argv: list[str]) -> int:
    args = keys_parser().parse_args(argv)
    from marlcc.vehicle.config import ConfigError
    from marlcc.vehicle.keys import public_text, read_private_key, write_private_key

    if not 0 <= args.id <= 0xFFFF:
        print(f"marlcc-vehicle keys: --id must be in 0..65535, got {args.id}", file=sys.stderr)
        return 2
    try:
        key = write_private_key(args.out)
        print(f"created {args.out}", file=sys.stderr)
    except FileExistsError:
        try:
            key = read_private_key(args.out, "--out")
        except ConfigError as exc:
            print(f"marlcc-vehicle keys: {exc}", file=sys.stderr)
            return 2
        print(f"{args.out} exists: kept, its public key below", file=sys.stderr)
    except OSError as exc:
        print(f"marlcc-vehicle keys: cannot create {args.out}: {exc}", file=sys.stderr)
        return 2
    print(f'{args.id} = "{public_text(key.public_key())}"')
    return 0


def install_service(argv: list[str]) -> int:
    args = install_service_parser().parse_args(argv)
    from marlcc.vehicle.config import ConfigError, load_config
    from marlcc.vehicle.service import DEFAULT_UNIT_DIR, ServiceSpec, render_unit, unit_name

    name = "marlcc-vehicle install-service"
    config = Path(os.path.abspath(args.config))
    executable = Path(os.path.abspath(sys.executable)).parent / "marlcc-vehicle"  # the venv's, not its python's target
    try:
        load_config(config, car_id=args.id)
        text = render_unit(ServiceSpec(args.id, executable, config, args.user, args.watchdog_s))
    except (ConfigError, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    if not os.access(executable, os.X_OK):
        print(f"{name}: {executable} is not there: install marlcc into this environment first", file=sys.stderr)
        return 2
    path = Path(args.out) / unit_name(args.id)
    try:
        with path.open("w" if args.force else "x") as f:
            f.write(text)
    except FileExistsError:
        print(f"{name}: {path} exists: kept (--force overwrites it)", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{name}: cannot write {path}: {exc} (sudo, or --out DIR)", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    if path.parent.resolve() != DEFAULT_UNIT_DIR:
        print(f"  sudo cp {path} {DEFAULT_UNIT_DIR}/")
    print(f"  sudo systemctl daemon-reload && sudo systemctl enable --now {path.name}")
    print(f"  journalctl -u {path.name} -f")
    return 0


def report(argv: list[str]) -> int:
    args = report_parser().parse_args(argv)
    from marlcc.vehicle.log_report import fleet_report, format_report, write_json

    missing = [p for p in args.logs + ([args.trace] if args.trace else []) if not Path(p).is_file()]
    if missing:
        print(f"marlcc-vehicle report: no such file: {missing[0]}", file=sys.stderr)
        return 2
    result = fleet_report(args.logs, args.trace)
    print(format_report(result))
    if args.json:
        write_json(result, args.json)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if argv and argv[0] == "probe":
        return probe(argv[1:])
    if argv and argv[0] == "replay":
        return replay(argv[1:])
    if argv and argv[0] == "report":
        return report(argv[1:])
    if argv and argv[0] == "keys":
        return keys(argv[1:])
    if argv and argv[0] == "install-service":
        return install_service(argv[1:])
    if argv and argv[0] == "calibrate":
        return calibrate(argv[1:])
    args = build_parser().parse_args(argv)
    if args.verbose:
        logging.getLogger().setLevel(logging.DEBUG)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())

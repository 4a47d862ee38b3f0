"""The emulated fleet: the world, its device emulators, and N real `marlcc-vehicle` processes.

`Fleet` builds a `World`, puts every car's seven devices on ptys (five range finders, IMU, Maestro),
writes each car's config with the runtime's own writer (`vehicle.config.write_config`: the pty paths,
loopback Zenoh endpoints, controller, start position on the track, link faults), starts the runtimes and
then plays the world in real time at the world rate. The runtimes get nothing but bytes on their ports.

The launcher also joins the fleet's Zenoh mesh as a monitor: it subscribes to every car's status and
belief topics (what the cars publish anyway) to show the live view and to score beliefs against the
world's ground truth afterwards. Nothing flows from the world to a car except device bytes.

Every run is signed: the launcher makes a fresh Ed25519 key per car and the fleet's roster under
`<run_dir>/keys/` (`vehicle.keys.provision_fleet`) and points each car's `[security]` at them. The
monitor verifies beliefs with the cars' own `PeerTable` (roster, replay, freshness) and counts what it
accepted itself; nothing it receives can raise out of its callbacks or its loop.

Every process started here is stopped and reaped: SIGTERM then SIGKILL on the way out (also on Ctrl-C
and on an exception), and each runtime gets PR_SET_PDEATHSIG so it dies with a launcher killed by -9.

Here: the options, the cars' configs, the run loop (the world's clock, lockstep, supervision) and the result.
The monitor's session is `hil_sim.monitor`; how a runtime process is started and measured, `hil_sim.processes`.
"""

from __future__ import annotations

import json
import math
import os
import resource
import signal
import subprocess
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared import sensors, topics
from marlcc.shared import status as shared_status
from marlcc.shared.track import Track, by_name
from marlcc.vehicle import config as car_config
from marlcc.vehicle.hil_sim import faults as F
from marlcc.vehicle.hil_sim.devices import (
    MAESTRO_TIMEOUT_S,
    ImuEmulator,
    MotorCalibration,
    MotorEmulator,
    RelayEmulator,
    UltrasonicEmulator,
)
from marlcc.vehicle.hil_sim.monitor import STATUS_FRESH_S, Monitor
from marlcc.vehicle.hil_sim.processes import ProcStats, child_hook, endpoint, free_ports, own_cpu_s, vehicle_command
from marlcc.vehicle.hil_sim.world import World, WorldConfig
from marlcc.vehicle.keys import Roster, provision_fleet, write_tls_certificates
from marlcc.vehicle.peers import (
    MONITOR_COMMON_NAME,
    TransportSecurity,
    access_control_rules,
    common_name,
)
from marlcc.vehicle.recorder import loads as status_json_loads
from marlcc.vehicle.simclock import ClockWriter

DEFAULT_POLICY = "models/testbed.onnx"
EXIT_OK, EXIT_COLLISION, EXIT_NOT_ANSWERING, EXIT_STARTUP, EXIT_INTERRUPTED = 0, 3, 4, 5, 130
MAX_CATCH_UP_STEPS = 50
"""--time real: a launcher starved for up to this many world periods catches up (world time keeps up with the
runtimes' wall clocks); beyond it the backlog is dropped and counted as overrun steps."""
TIME_MODES = ("lockstep", "real")
LOCKSTEP_GATE_PERIODS = 1.5
"""--time lockstep: the world steps to t only while every driving car's latest Maestro bytes are at most this
many control periods older than t, so a car's tick starts at most about half a period late in emulated time."""
LOCKSTEP_RELEASE_S = 2.0
"""A car that holds the world this long (wall clock) is no longer waited for until its next Maestro bytes (a
hung or stopped runtime must not stop the world; the launcher's answer timeout then judges it)."""
LOCKSTEP_MAX_LEAD_S = 0.02
"""Emulated time never runs ahead of real time; after a late wake-up it catches up at most this much."""


@dataclass(frozen=True)
class FleetOptions:
    """One fleet run, as the command line gives it."""

    cars: int = 5
    """Number of emulated cars and runtime processes."""
    duration_s: float = 60.0
    """Seconds of driving, counted once every car is up."""
    controller: str = "cacc"
    """policy | cacc, passed to every runtime."""
    policy_path: str = DEFAULT_POLICY
    """ONNX model for --controller policy."""
    faults: tuple[F.Fault, ...] = ()
    """Device and link faults."""
    seed: int = 0
    """Seed of the world (parameters, noise) and of the link-fault draws."""
    world_rate_hz: float = 200.0
    """Physics rate of the world."""
    time_mode: str = "lockstep"
    """lockstep: the world's emulated clock (`vehicle/simclock.py`) is the runtimes' clock, and the world waits
    for a car that has not ticked: on a host too small for the fleet everything runs slower than real time and
    nothing starves. real: the world keeps the host's real time and drops steps it cannot keep up with, the
    runtimes keep their own clocks (the compute latency of the host then reaches the cars, as on a slow car)."""
    runtime_niceness: int = 0
    """The runtimes run this much nicer than the launcher. Above 0 the world (the physics and the devices, which
    on a real car never wait for the host) keeps time on a host too small for the fleet and the runtimes run
    late instead, as on a slow car computer. That is the more faithful emulation but not the default: on a host
    about 4x slower than usual, nice +5 starved the runtimes into a rear-end (a car ticking late drives on its
    last command), where at 0 a starved world makes its sensors late and the cars stop for them."""
    run_dir: Path = Path("out/fleet-run")
    """Where the cars' configs, logs and recordings go."""
    target_speed_mps: float | None = None
    """Cruise speed of every car; None keeps the runtime's default."""
    startup_timeout_s: float = 40.0
    """Every car must have published its status within this."""
    answer_timeout_s: float = 3.5
    """A car silent on its status topic for this long (or whose process ended) stops the run."""
    motor_timeout_s: float = MAESTRO_TIMEOUT_S
    """The emulated Maestro's serial timeout."""
    record: bool = True
    """Let the runtimes write their MCAP logs (under run_dir/logs)."""
    fleet_name: str = ""
    """Zenoh fleet name; empty picks a unique one (so runs never hear each other)."""
    spawn: bool = True
    """Start the runtimes here; False (`marlcc-hil world`) waits for runtimes started by hand with the configs."""
    tls: bool = False
    """Zenoh over mutual TLS with access control (a CA and certificates made under run_dir/keys/tls/)."""
    track: str = "testbed"
    """The map: a built-in name or a track file (`shared.track_file`); the world and every car's config use it."""
    relay: bool = True
    """Every car has an e-stop relay on its ESC's power (`vehicle.drivers.relay`); False: cars without one."""
    settings: tuple[str, ...] = ()
    """SECTION.KEY=VALUE config settings of every car (`parse_setting`), after the fleet's own: an A/B of one
    parameter over seeds without editing the code, e.g. safety.beam_lag_max_s=0."""

    def __post_init__(self) -> None:
        if self.cars < 1:
            raise ValueError(f"--cars must be >= 1, got {self.cars}")
        if not self.duration_s > 0:
            raise ValueError(f"--duration must be > 0, got {self.duration_s}")
        if self.controller not in car_config.CONTROLLERS:
            known = ", ".join(car_config.CONTROLLERS)
            raise ValueError(f"--controller must be one of {known}, got {self.controller!r}")
        if self.time_mode not in TIME_MODES:
            raise ValueError(f"--time must be one of {', '.join(TIME_MODES)}, got {self.time_mode!r}")
        if not 50.0 <= self.world_rate_hz <= 2000.0:
            raise ValueError(f"--world-rate must be in [50, 2000] Hz, got {self.world_rate_hz}")
        for fault in self.faults:
            if fault.car != F.ALL_CARS and fault.car >= self.cars:
                raise ValueError(f"fault on car {fault.car}: the fleet has cars 0..{self.cars - 1}")
        for spec in self.settings:
            parse_setting(spec)


def parse_setting(spec: str) -> tuple[str, str, Any]:
    """'SECTION.KEY=VALUE' -> (section, key, value): VALUE is a TOML value (0.05, true, [1, 2], "x"); anything
    that does not parse as one is a string. Raises ValueError naming the spec; the runtime's schema then
    checks the section, the key and the type (`vehicle.config.from_dict`)."""
    name, sep, text = spec.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not section or not key or "." in key:
        raise ValueError(f"--set {spec!r}: expected SECTION.KEY=VALUE, e.g. safety.beam_lag_max_s=0")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return section, key, value


def car_config_dict(car: int, options: FleetOptions, start_s_m: float, ports: list[int], device_paths: dict,
                    fleet_name: str, run_dir: Path, track_name: str = "testbed") -> dict[str, Any]:
    """One car's config (the runtime's schema, validated by its own writer): ptys, endpoints, controller, start."""
    peers = {"inject_seed": options.seed * 1000 + car, **F.link_settings(options.faults, car)}
    data: dict[str, Any] = {
        "car": {"id": car, "fleet": fleet_name, "track": track_name, "params": "toy", "start_s_m": float(start_s_m)},
        "devices": device_paths,
        "zenoh": {
            "listen": [endpoint(ports[car], options.tls)],
            "connect": [endpoint(p, options.tls) for i, p in enumerate(ports[: options.cars]) if i != car],
            "multicast": False,
        },
        "peers": peers,
        "policy": {"controller": options.controller},
        "record": {"enabled": options.record, "directory": str((run_dir / "logs").resolve())},
    }
    if options.time_mode == "lockstep":
        data["loop"] = {"clock_file": str(clock_path(run_dir).resolve())}
    if options.controller == "policy":
        data["policy"]["path"] = str(Path(options.policy_path).resolve())
    if options.target_speed_mps is not None:
        data["car"]["target_speed_mps"] = float(options.target_speed_mps)
    for spec in options.settings:
        section, key, value = parse_setting(spec)
        data.setdefault(section, {})[key] = value
    return data


def clock_path(run_dir: Path) -> Path:
    """The emulated clock of a --time lockstep run."""
    return run_dir / "clock"


def motor_calibration(cfg: car_config.CarConfig) -> MotorCalibration:
    """The Maestro mapping the emulated car honours: exactly the one its config tells the runtime."""
    return MotorCalibration(steering=cfg.calibration.steering.to_maestro(),
                            throttle=cfg.calibration.throttle.to_maestro())


@dataclass
class CarRecord:
    """What the launcher learnt about one car from the outside (process, status, beliefs)."""

    car: int
    status: dict = field(default_factory=dict)
    """Latest status JSON the car published."""
    status_count: int = 0
    last_status_s: float | None = None
    """World time (emulated in a lockstep run) of the latest status."""
    last_status_wall_s: float = -math.inf
    """The car's own wall_s in its latest accepted status (a status must be later to be accepted)."""
    beliefs: list[tuple[float, float, np.ndarray, np.ndarray, int]] = field(default_factory=list)
    """(receive wall time, stamp, mean [5], cov [5, 5], seq) of every belief the monitor accepted (verified)."""
    bad_messages: int = 0
    """Messages on this car's keys the monitor dropped (bad status JSON; beliefs failing verification)."""
    exit_code: int | None = None


@dataclass
class FleetResult:
    """Everything the report is built from."""

    options: FleetOptions
    world: World
    cars: list[CarRecord]
    proc_stats: list[ProcStats]
    ready_wall_s: float | None
    """Wall time when every car was up (driving starts counting)."""
    ready_index: int
    """Index into the world's truth log at that moment."""
    end_reason: str
    exit_code: int
    world_cpu_s: float
    """CPU seconds of the launcher (world, emulators, monitor) while driving."""
    world_rss_peak_mb: float
    overrun_steps: int
    """World steps dropped because the loop fell behind real time (--time real)."""
    late_ticks: int
    """Ticks that started more than one world period late."""
    device_stats: dict
    monitor: dict = field(default_factory=dict)
    """The monitor's own belief verification: accepted, drops by reason, receive-path errors by kind."""
    driving_wall_s: float = 0.0
    """Real seconds from every car up to the end (the emulated seconds over this is the real-time factor)."""
    lockstep: dict = field(default_factory=dict)
    """--time lockstep: seconds the world waited for cars, cars released, waits per car."""


@dataclass
class _RunClock:
    """Book-keeping of one run's loop."""

    start_mono: float
    world_cpu_start: float
    steps_done: int = 0
    overrun_steps: int = 0
    late_ticks: int = 0
    ready_mono: float | None = None
    """Monotonic (real) time when every car had published a status (driving starts)."""
    ready_world_s: float = 0.0
    """World time at that moment."""
    ready_wall: float | None = None
    ready_index: int = 0
    pace_origin: float = 0.0
    """--time lockstep: real time of emulated time 0 (moves on whenever the world waited)."""
    blocked_since: float | None = None
    """--time lockstep: real time since when the world has been waiting for a car, None while it steps."""
    gate_wait_s: float = 0.0
    gate_waits: dict[int, int] = field(default_factory=dict)
    """Car -> loop turns the world waited for it."""
    released: dict[int, float] = field(default_factory=dict)
    """Car -> its Maestro bytes' world time when the world stopped waiting for it (until it writes again)."""
    releases: int = 0


class Fleet:
    """Owns the world, the ptys, the monitor and the runtime processes; `with Fleet(...) as f: f.run()`."""

    def __init__(self, options: FleetOptions, track: Track | None = None,
                 on_view: Callable[[Fleet, float], None] | None = None) -> None:
        self.options = options
        self.track = track or by_name(options.track)
        self.on_view = on_view
        self.run_dir = options.run_dir
        self.fleet_name = options.fleet_name or f"hil{os.getpid()}"
        self.world = World(self.track, WorldConfig(cars=options.cars, seed=options.seed))
        self.procs: list[subprocess.Popen] = []
        self.proc_stats: list[ProcStats] = []
        self.monitor: Monitor | None = None
        self.records = [CarRecord(i) for i in range(options.cars)]
        self.injectors: list[F.Injector] = []
        self.ultrasonic: list[UltrasonicEmulator] = []
        self.imu: list[ImuEmulator] = []
        self.motors: list[MotorEmulator] = []
        self.relays: list[RelayEmulator] = []
        self._log_files: list[Any] = []
        self._stop_signal: int | None = None
        self.clock: ClockWriter | None = None
        """--time lockstep: the emulated clock the world writes and the runtimes read; None in real time."""

    def wall(self) -> float:
        """The fleet's wall clock: emulated in a lockstep run (what the cars stamp with), the host's otherwise."""
        return self.clock.wall() if self.clock is not None else time.time()

    # ------------------------------------------------------------------------------------------ set-up

    def _injector(self, car: int, device: str, width: int) -> F.Injector:
        rng = np.random.default_rng([self.options.seed, car, len(self.injectors)])
        inj = F.Injector([f for f in self.options.faults if f.applies_to(car, device)], device, width, rng)
        self.injectors.append(inj)
        return inj

    def _build_devices(self) -> list[dict]:
        n = self.options.cars
        paths = []
        for car in range(n):
            phase = car / (n * sensors.ULTRASONIC_RATE_HZ)
            us = UltrasonicEmulator(self.world, car, {
                m: self._injector(car, f"ultrasonic.{m}", 1) for m in sensors.MOUNT_NAMES
            }, phase_s=phase)
            imu = ImuEmulator(self.world, car, self._injector(car, "imu", 9), phase_s=car / (n * sensors.IMU_RATE_HZ))
            self.ultrasonic.append(us)
            self.imu.append(imu)
            paths.append({
                "imu": imu.port.path,
                "motor": "",  # filled once the motor port exists (below)
                "ultrasonic": {m: p.path for m, p in us.ports.items()},
            })
            if self.options.relay:
                self.relays.append(RelayEmulator(self.world, car))
                paths[-1]["relay"] = self.relays[-1].port.path
        return paths

    def start(self) -> None:
        """Devices, configs, monitor, runtimes (raises on any start-up failure; `close` cleans up)."""
        opts = self.options
        if opts.controller == "policy" and not Path(opts.policy_path).is_file():
            raise FileNotFoundError(f"--controller policy: model {opts.policy_path} not found "
                                    "(train and export one, or use --controller cacc)")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if opts.time_mode == "lockstep":
            self.clock = ClockWriter(clock_path(self.run_dir))
        ports = free_ports(opts.cars + 1)
        key_files, roster_file = provision_fleet(self.run_dir / "keys", self.fleet_name, list(range(opts.cars)))
        certs: dict[str, tuple[Path, Path]] = {}
        if opts.tls:
            ca, certs = write_tls_certificates(self.run_dir / "keys" / "tls",
                                               [*map(common_name, range(opts.cars)), MONITOR_COMMON_NAME])
        device_paths = self._build_devices()
        s0 = self.world.grid_s  # the starting grid, not the world's truth (each car sits a little off its mark)
        for car in range(opts.cars):
            data = car_config_dict(car, opts, float(s0[car]), ports, device_paths[car], self.fleet_name, self.run_dir,
                                   self.track.source or self.track.name)
            data["devices"]["motor"] = "/dev/null"  # placeholder for the schema check; replaced below
            data["security"] = {"key_file": str(key_files[car].resolve()), "roster": str(roster_file.resolve())}
            if opts.tls:
                cert, key = certs[common_name(car)]
                data["zenoh"].update(tls_root_ca=str(ca.resolve()), tls_certificate=str(cert.resolve()),
                                     tls_private_key=str(key.resolve()), access_control=True)
            cfg = car_config.from_dict(data)
            motor = MotorEmulator(self.world, car, motor_calibration(cfg), self._injector(car, "motor", 2),
                                  timeout_s=opts.motor_timeout_s)
            self.motors.append(motor)
            data["devices"]["motor"] = motor.port.path
            car_config.write_config(data, self.run_dir / f"car{car}.toml")
        hook = child_hook(opts.runtime_niceness)
        for car in range(opts.cars if opts.spawn else 0):
            log = open(self.run_dir / f"car{car}.log", "w")  # noqa: SIM115 (closed in close())
            self._log_files.append(log)
            proc = subprocess.Popen(
                [*vehicle_command(), "--id", str(car), "--config", str(self.run_dir / f"car{car}.toml")],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, preexec_fn=hook,
            )
            self.procs.append(proc)
            self.proc_stats.append(ProcStats(proc.pid))
        self.monitor = Monitor(self.fleet_name, ports[opts.cars], ports[: opts.cars],
                               Roster.load(roster_file, self.fleet_name), transport=self._monitor_transport(certs),
                               wall=self.wall)

    def _monitor_transport(self, certs: dict[str, tuple[Path, Path]]) -> TransportSecurity | None:
        if not self.options.tls:
            return None
        cert, key = certs[MONITOR_COMMON_NAME]
        return TransportSecurity(str(cert.parent / "ca.pem"), str(cert), str(key),
                                 access_control_rules(self.fleet_name, list(range(self.options.cars))))

    # ------------------------------------------------------------------------------------------ running

    def _handle_signal(self, signum: int, _frame: Any) -> None:
        self._stop_signal = signum

    def _take_messages(self, world_s: float) -> None:
        """Status and beliefs the monitor received since the last call; a bad one is counted, never raised."""
        assert self.monitor is not None
        for _, key, payload in self.monitor.drain(self.monitor.status):
            try:
                self._take_status(key, payload, world_s)
            except Exception as exc:
                self.monitor.errors.record("monitor status", exc)
        table = self.monitor.table
        for received, key, payload in self.monitor.drain(self.monitor.beliefs):
            msg = table.accept(key, payload, received)
            car = topics.BELIEF.car_id(key, self.fleet_name, len(self.records) - 1)
            if car is None:
                continue
            if isinstance(msg, belief_codec.Belief):
                self.records[car].beliefs.append((received, msg.stamp_s, msg.mean, msg.cov, msg.seq))
            else:
                self.records[car].bad_messages += 1

    def _take_status(self, key: str, payload: bytes, world_s: float) -> None:
        """A car's status, used only if signed by that car's key, fresh (wall_s within STATUS_FRESH_S of the
        launcher's clock and later than the last one: a replayed status cannot keep a dead car "answering") and
        of the right shape."""
        assert self.monitor is not None
        car = topics.STATUS.car_id(key, self.fleet_name, len(self.records) - 1)
        if car is None:
            return
        rec = self.records[car]
        text = self.monitor.table.roster.open_status(car, payload)
        try:
            status = status_json_loads(text) if text is not None else None
        except (UnicodeDecodeError, json.JSONDecodeError):
            status = None
        wall = status.get("wall_s") if isinstance(status, dict) else None
        if (shared_status.problem(status) is not None or status.get("car_id") != car
                or not shared_status.is_number(wall) or wall <= rec.last_status_wall_s
                or abs(self.wall() - wall) > STATUS_FRESH_S):
            rec.bad_messages += 1
            return
        rec.status, rec.last_status_wall_s = status, wall
        rec.status_count += 1
        rec.last_status_s = world_s

    def _check_processes(self) -> str | None:
        for car, proc in enumerate(self.procs):
            code = proc.poll()
            if code is not None:
                self.records[car].exit_code = code
                return f"car {car}: runtime exited with status {code} (see {self.run_dir / f'car{car}.log'})"
        return None

    def run(self) -> FleetResult:
        """Play the world until the duration has been driven, a car stops answering, or a signal: in real time
        (--time real) or in lockstep with the runtimes on the emulated clock (--time lockstep)."""
        opts = self.options
        dt = 1.0 / opts.world_rate_hz
        previous = {s: signal.signal(s, self._handle_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        clock = _RunClock(start_mono=time.monotonic(), world_cpu_start=own_cpu_s())
        clock.pace_origin = clock.start_mono
        next_check = clock.start_mono
        outcome: tuple[str, int] | None = None
        world_s = 0.0
        try:
            while outcome is None:
                now_mono = time.monotonic()
                if self.clock is None:
                    world_s = now_mono - clock.start_mono
                    self._play_world(clock, world_s, dt)
                else:
                    self._play_lockstep(clock, now_mono, dt)
                    world_s = clock.steps_done * dt
                if self._stop_signal is not None:
                    outcome = f"signal {signal.Signals(self._stop_signal).name}", EXIT_INTERRUPTED
                elif now_mono >= next_check:
                    next_check = now_mono + 0.5
                    outcome = self._supervise(clock, now_mono, world_s)
                time.sleep(max(0.0, self._next_wake(clock, dt) - time.monotonic()))
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        end_reason, exit_code = outcome
        end_mono = time.monotonic()
        self._take_messages(world_s)
        for st in self.proc_stats:
            st.sample()
        if exit_code == EXIT_OK and self.world.collisions:
            exit_code = EXIT_COLLISION
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return FleetResult(
            options=opts, world=self.world, cars=self.records, proc_stats=self.proc_stats,
            ready_wall_s=clock.ready_wall, ready_index=clock.ready_index, end_reason=end_reason,
            exit_code=exit_code, world_cpu_s=own_cpu_s() - clock.world_cpu_start,
            world_rss_peak_mb=usage.ru_maxrss / 1024.0, overrun_steps=clock.overrun_steps,
            late_ticks=clock.late_ticks, device_stats=self.device_stats(), monitor=self.monitor_counts(),
            driving_wall_s=end_mono - clock.ready_mono if clock.ready_mono is not None else 0.0,
            lockstep={} if self.clock is None else {
                "wait_s": round(clock.gate_wait_s, 3), "releases": clock.releases,
                "waits_per_car": {str(c): n for c, n in sorted(clock.gate_waits.items())}},
        )

    def monitor_counts(self) -> dict:
        if self.monitor is None:
            return {}
        table = self.monitor.table
        return {"accepted": table.accepted, "drops": {k: v for k, v in table.drops.items() if v},
                "errors": dict(table.errors.counts)}

    def _play_world(self, clock: _RunClock, elapsed: float, dt: float) -> None:
        """The world steps due by now (catching up after a late wake-up), each with the devices' I/O at that
        step's own time: a late wake-up then sends the frames the devices produced meanwhile (a real IMU does not
        stop sampling while the host is busy; they wait in the line's buffer), where polling every step at the
        wake-up's time sent one frame a wake-up and a starved run's cars saw their IMU at half its rate."""
        due = int(elapsed / dt) - clock.steps_done
        if due > MAX_CATCH_UP_STEPS:  # starved for long: drop the backlog rather than run the world fast
            clock.overrun_steps += due - 1
            clock.steps_done += due - 1
            due = 1
        if due > 1:
            clock.late_ticks += 1
        wall = time.time()
        for _ in range(max(0, due)):
            t = min(elapsed, (clock.steps_done + 1) * dt)
            self._poll_actuators(t)
            self._step(clock, t, dt, wall)

    def _poll_actuators(self, t: float) -> None:
        """What the cars wrote by `t`: the relays first (a power-on lets that tick's motor command act)."""
        for relay in self.relays:
            relay.poll(t)
        for motor in self.motors:
            motor.poll(t)

    def _step(self, clock: _RunClock, t: float, dt: float, wall: float) -> None:
        """One world step to time `t` (its truth stamped `wall`), the emulated clock (lockstep) moved to it, then
        the sensors' output at `t` (the motors were polled before it: their commands act during the step)."""
        self.world.step(dt, wall)
        clock.steps_done += 1
        if self.clock is not None:
            self.clock.set(t)
        for dev in (*self.imu, *self.ultrasonic):
            dev.poll(t)

    def _play_lockstep(self, clock: _RunClock, now_mono: float, dt: float) -> None:
        """The steps due in real time, each only once every driving car has ticked recently enough in emulated
        time (`_lockstep_blockers`); a step then writes the emulated clock and plays the devices at its time.
        While the world waits, emulated time stands still for everyone: the cars' devices send nothing new and
        their loops sleep on."""
        assert self.clock is not None
        while True:
            t = (clock.steps_done + 1) * dt
            late = now_mono - (clock.pace_origin + t)
            if late < 0.0:
                return
            if late > LOCKSTEP_MAX_LEAD_S:  # emulated time fell behind real time: it does not race to catch up
                clock.pace_origin += late - LOCKSTEP_MAX_LEAD_S
            self._poll_actuators(t)
            blockers = self._lockstep_blockers(clock, t)
            if blockers:
                if clock.blocked_since is None:
                    clock.blocked_since = now_mono
                for car in blockers:
                    clock.gate_waits[car] = clock.gate_waits.get(car, 0) + 1
                if now_mono - clock.blocked_since > LOCKSTEP_RELEASE_S:
                    for car in blockers:
                        clock.released[car] = self.motors[car].last_bytes_s
                        clock.releases += 1
                return
            if clock.blocked_since is not None:
                clock.gate_wait_s += now_mono - clock.blocked_since
                clock.blocked_since = None
            self._step(clock, t, dt, self.clock.epoch_wall_s + t)

    def _lockstep_blockers(self, clock: _RunClock, t: float) -> list[int]:
        """Cars the world must wait for before it steps to `t`: driving (their Maestro has had bytes; their
        process runs) and with their latest bytes more than the gate older than `t`."""
        gate = LOCKSTEP_GATE_PERIODS / car_config.LoopSection.rate_hz
        out = []
        for car, motor in enumerate(self.motors):
            last = motor.last_bytes_s
            if last is None or t - last <= gate:
                continue
            if car in clock.released:
                if last == clock.released[car]:
                    continue
                del clock.released[car]  # it wrote again: waited for again
            if car < len(self.procs) and self.procs[car].poll() is not None:
                continue
            out.append(car)
        return out

    def _next_wake(self, clock: _RunClock, dt: float) -> float:
        """Monotonic time of the loop's next turn: the next step's time, or soon while waiting for a car."""
        if self.clock is None:
            return clock.start_mono + (clock.steps_done + 1) * dt
        if clock.blocked_since is not None:
            return time.monotonic() + 0.001
        return clock.pace_origin + (clock.steps_done + 1) * dt

    def _supervise(self, clock: _RunClock, now_mono: float, world_s: float) -> tuple[str, int] | None:
        """Twice a second: messages, process health, readiness, timeouts, the live view; an outcome ends the run."""
        opts = self.options
        self._take_messages(world_s)
        for st in self.proc_stats:
            st.sample()
        dead = self._check_processes()
        if dead:
            return dead, EXIT_NOT_ANSWERING
        if clock.ready_mono is None:
            if all(r.status_count for r in self.records):
                clock.ready_mono, clock.ready_wall, clock.ready_index = now_mono, self.wall(), self.world.truth.size
                clock.ready_world_s = world_s
                clock.world_cpu_start = own_cpu_s()
                for inj in self.injectors:
                    inj.origin_s = world_s
                for st in self.proc_stats:
                    st.cpu_s_start = st.cpu_s_end
            elif now_mono - clock.start_mono > opts.startup_timeout_s:
                silent = [r.car for r in self.records if not r.status_count]
                return f"cars {silent} published no status within {opts.startup_timeout_s:.0f} s", EXIT_STARTUP
        else:
            silent = [r.car for r in self.records
                      if r.last_status_s is not None and world_s - r.last_status_s > opts.answer_timeout_s]
            if silent:
                return f"cars {silent} stopped answering (no status for {opts.answer_timeout_s} s)", EXIT_NOT_ANSWERING
            if world_s - clock.ready_world_s >= opts.duration_s:
                return "duration", EXIT_OK
        if self.on_view is not None:
            try:  # the view shows what peers sent: it must not end the run
                self.on_view(self, -1.0 if clock.ready_mono is None else world_s - clock.ready_world_s)
            except Exception as exc:
                self.monitor.errors.record("live view", exc)
        return None

    def device_stats(self) -> dict:
        """Per car: bytes and frames the emulated devices sent, motor commands and timeouts, faults applied."""
        out = {}
        for car in range(self.options.cars):
            us, imu, motor = self.ultrasonic[car], self.imu[car], self.motors[car]
            ports = [*us.ports.values(), imu.port]
            out[car] = {
                "ultrasonic_frames": us.frames_sent,
                "imu_packets": imu.packets_sent,
                "bytes_dropped_unread": sum(p.bytes_dropped for p in ports),
                "motor_commands": motor.commands,
                "motor_parse_errors": motor.parser.stats.checksum_errors + motor.parser.stats.bytes_skipped,
                "motor_timeouts": motor.timeouts,
                **({"relay_switches": self.relays[car].switches, "relay_cut_s": self.relays[car].cut_s}
                   if self.relays else {}),
                "faults_applied": {
                    inj.device: dict(inj.applied) for inj in self.injectors
                    if inj.applied and inj in (*us.injectors.values(), imu.injector, motor.injector)
                },
            }
        return out

    # ------------------------------------------------------------------------------------------ teardown

    def close(self, grace_s: float = 5.0) -> None:
        """Stop and reap every runtime (SIGTERM, then SIGKILL after `grace_s`), close Zenoh and the ptys."""
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for car, proc in enumerate(self.procs):
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
            if self.records[car].exit_code is None:
                self.records[car].exit_code = proc.returncode
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        for dev in (*self.ultrasonic, *self.imu, *self.motors, *self.relays):
            for port in (dev.ports.values() if isinstance(dev, UltrasonicEmulator) else [dev.port]):
                port.close()
        for log in self._log_files:
            log.close()
        if self.clock is not None:
            self.clock.close()
            self.clock = None

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

"""The car's control loop: sample -> estimate -> exchange -> decide -> guard -> actuate -> record.

`Runtime` owns the I/O (serial devices, the Zenoh link, the log); `CarBrain` the decisions. The car
gets nothing but bytes from its serial ports and belief messages from its peers. A device that dies
is reopened by its driver while the guard brings the car to a controlled stop; the loop keeps running.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared import sensors
from marlcc.shared import status as shared_status
from marlcc.vehicle import log_schema
from marlcc.vehicle.brain import CarBrain, Decision, Sample
from marlcc.vehicle.config import CarConfig, ConfigError
from marlcc.vehicle.drivers import imu, maestro, relay, ultrasonic
from marlcc.vehicle.health import DeviceRate, FrozenSignal, InputHealth, OutputReadback, peers_gate
from marlcc.vehicle.keys import load_security
from marlcc.vehicle.peers import LinkEmulator, PeerLink, PeerTable, transport_security
from marlcc.vehicle.policy import OnnxPolicy
from marlcc.vehicle.ratekeeper import RateKeeper, Tick
from marlcc.vehicle.recorder import Recorder, dumps
from marlcc.vehicle.safety import GuardedCommand, neutral_command
from marlcc.vehicle.service import Notifier
from marlcc.vehicle.simclock import ClockReader, host_clocks

log = logging.getLogger("marlcc.vehicle")
FRONT_JUMP_M = 0.3
"""Two consecutive front ranges further apart than this are two different targets: no range rate from them."""
STAGES = ("drivers", "ukf", "publish", "fusion", "policy", "linearization", "guard", "actuate", "record")


@dataclass
class Stopwatch:
    """Per-stage wall time of the current tick, and the tick's CPU time (profiling only, not control)."""

    laps: dict[str, float] = field(default_factory=dict)
    _t: float = 0.0
    _cpu0: float = 0.0

    def start(self) -> None:
        self.laps = {}
        self._t = time.perf_counter()
        self._cpu0 = time.thread_time()

    def lap(self, stage: str) -> None:
        t = time.perf_counter()
        self.laps[stage] = self.laps.get(stage, 0.0) + (t - self._t)
        self._t = t

    def cpu_s(self) -> float:
        """CPU time of this thread since `start` (excludes time the OS gave to other processes)."""
        return time.thread_time() - self._cpu0


class Devices:
    """The car's serial devices: IMU and range finders read in their threads, the Maestro written."""

    def __init__(self, cfg: CarConfig, clock: Callable[[], float] = time.monotonic) -> None:
        d = cfg.devices
        self.imu = imu.ImuPort(d.imu, d.imu_baud, d.reconnect_s, clock)
        self.ranges = {m: ultrasonic.UltrasonicPort(p, d.ultrasonic_baud, d.reconnect_s, clock)
                       for m, p in d.ultrasonic.items()}
        self.motor = maestro.MaestroPort(d.motor, cfg.calibration.steering.to_maestro(),
                                         cfg.calibration.throttle.to_maestro(), d.motor_baud, d.reconnect_s)
        self.relay = relay.RelayPort(d.relay, d.relay_baud, d.reconnect_s) if d.relay else None
        """The e-stop relay on the ESC's power, None if the car has none."""
        self.latest_range: dict[str, tuple[float, float]] = {}
        """Mount -> (arrival time, range m) of its latest valid reading."""
        self.front_closing_mps = 0.0
        limit = cfg.safety.imu_frozen_samples
        self.imu_frozen = {kind: FrozenSignal(limit) for kind in (imu.TYPE_ACCEL, imu.TYPE_GYRO)} if limit else {}
        """Packet type -> its frozen-signal counter; empty when the check is off (nothing added to the tick)."""
        self.imu_frozen_ticks = 0
        """Ticks whose IMU packets were refused as frozen (status: devices.imu.frozen_ticks)."""
        s = cfg.safety

        def rate(hz: float, baud: int) -> DeviceRate:
            return DeviceRate(hz, s.rate_window_s, s.min_rate_fraction, s.max_rate_factor,
                              s.max_byte_rate_factor * baud / 10.0, s.max_error_fraction)

        self.rates = {"imu": rate(d.imu_rate_hz, d.imu_baud),
                      **{f"ultrasonic.{m}": rate(d.ultrasonic_rate_hz, d.ultrasonic_baud) for m in self.ranges}}
        """Device -> its rate health (`health.DeviceRate`)."""
        self.front_frozen = FrozenSignal(s.front_stuck_samples)
        """Identical front ranges in a row while moving (a stuck beam)."""
        self.front_rate_ok = False
        self.actuator_ok = True
        """The latest motor write went out in time and the outputs follow the targets (set by Runtime.actuate)."""
        self.readback = OutputReadback(round(4 * s.actuator_readback_tolerance_us), s.actuator_readback_ticks,
                                       1 if cfg.calibration.throttle.us_per_unit > 0 else -1)
        """Whether the Maestro's answered outputs follow the targets."""

    def start(self) -> None:
        self.imu.start()
        for port in self.ranges.values():
            port.start()

    def stop(self) -> None:
        self.imu.stop()
        for port in self.ranges.values():
            port.stop()
        self.motor.close()
        if self.relay is not None:
            self.relay.close()

    def health(self) -> dict[str, Any]:
        out = {"imu": {**self.imu.health().__dict__, "frozen_ticks": self.imu_frozen_ticks},
               "motor": {"port": self.motor.port, "connected": self.motor.connected, "writes": self.motor.writes,
                         "write_errors": self.motor.write_errors, "late_writes": self.motor.late_writes,
                         "reconnects": self.motor.reconnects, "actuator_ok": self.actuator_ok,
                         "readback": self.readback.view(),
                         "last_write_ms": round(1e3 * self.motor.last_write_s, 3)}}
        if self.relay is not None:
            out["relay"] = {"port": self.relay.port, "connected": self.relay.connected, "powered": self.relay.sent,
                            "writes": self.relay.writes, "write_errors": self.relay.write_errors}
        out.update({f"ultrasonic.{m}": p.health().__dict__ for m, p in self.ranges.items()})
        for name, r in self.rates.items():
            out[name].update(state=r.state, rate_hz=round(r.rate_hz(r.counters[-1][0]) if r.counters else 0.0, 2))
        return out

    def sample(self, now_s: float, health: InputHealth, ranges_stale_s: float, moving: bool = True) -> Sample:
        """What the devices gave since the previous tick, with every device's health (`moving`: the car is
        commanded to move, so a beam that repeats itself is stuck)."""
        out = Sample(actuator_ok=self.actuator_ok, outputs_held=self.readback.held_forward)
        packets = self.imu.drain()
        for _, p in packets:
            if p.kind in self.imu_frozen:
                self.imu_frozen[p.kind].observe(p.values)
        frozen = bool(self.imu_frozen) and all(d.frozen for d in self.imu_frozen.values())  # accel and gyro
        self.imu_frozen_ticks += bool(packets) and frozen
        accel = [p.values for t, p in packets if p.kind == imu.TYPE_ACCEL]
        gyro = [p.values[2] for t, p in packets if p.kind == imu.TYPE_GYRO]
        if accel and gyro and not frozen:
            out.imu_accel_xy = np.mean(np.asarray(accel)[:, :2], axis=0).tolist()
            out.imu_gyro_z = float(np.mean(gyro))
            health.update("imu", max(t for t, _ in packets))
        port_health = self.imu.health()
        self.rates["imu"].update(now_s, [t for t, p in packets if p.kind == imu.TYPE_ACCEL], port_health.bytes_read,
                                 port_health.checksum_errors)
        if frozen:
            self.rates["imu"].refuse(now_s, "frozen")
        for mount, port in self.ranges.items():
            items = port.drain()
            port_health = port.health()
            self.rates[f"ultrasonic.{mount}"].update(now_s, [t for t, _ in items], port_health.bytes_read,
                                                     port_health.checksum_errors)
            readings = [(t, mm) for t, mm in items if mm > 0]  # 0: no echo (A02YYUW)
            if readings:
                t, mm = readings[-1]
                rng = min(max(mm / 1000.0, sensors.ULTRASONIC_MIN_M), sensors.ULTRASONIC_MAX_M)
                if mount == "front":
                    self._front_reading(t, mm, rng, moving)
                self.latest_range[mount] = (t, rng)
                out.ranges_new[mount] = rng
                health.update("ranges", t)
        if "front" in self.ranges and self.front_frozen.frozen:
            self.rates["ultrasonic.front"].refuse(now_s, "stuck")
        out.device_health = {name: r.state for name, r in self.rates.items()}
        out.front_rate_ok = self.front_rate_ok
        out.ranges_fresh = {m: r for m, (t, r) in self.latest_range.items() if now_s - t <= ranges_stale_s}
        out.front_closing_mps = self.front_closing_mps if "front" in out.ranges_fresh else 0.0
        out.imu_age_s = health.age("imu", now_s)
        out.ranges_age_s = health.age("ranges", now_s)
        return out

    def _front_reading(self, t: float, mm: int, rng: float, moving: bool) -> None:
        """Range rate of the front beam (from one continuous target only) and its stuck check."""
        if "front" in self.latest_range:
            t_prev, prev = self.latest_range["front"]
            self.front_closing_mps = (prev - rng) / (t - t_prev) if t > t_prev else 0.0
            self.front_rate_ok = 0.0 < t - t_prev < 0.3 and abs(prev - rng) < FRONT_JUMP_M
        if moving and rng < sensors.ULTRASONIC_MAX_M:  # the maximum repeats whenever nothing is in range
            self.front_frozen.observe((mm,))


class Runtime:
    def __init__(self, cfg: CarConfig, log_path: str | Path | None = None, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier(None)
        """systemd's view of the loop (`vehicle/service.py`); the default sends nothing."""
        self.policy = (OnnxPolicy(cfg.policy.path, cfg.policy.lane_keeping_assist, cfg.cacc)
                       if cfg.policy.controller == "policy" else None)
        self.brain = CarBrain(cfg, self.policy)
        self.stop_event = threading.Event()
        self.emulated_clock = open_clock(cfg.loop.clock_file, self.stop_event) if cfg.loop.clock_file else None
        """The HIL world's clock when the config names one (`vehicle/simclock.py`), else None (the host's)."""
        monotonic, self.wall, sleep = (
            (self.emulated_clock.monotonic, self.emulated_clock.wall, self.emulated_clock.sleep)
            if self.emulated_clock else host_clocks())
        self.devices = Devices(cfg, monotonic)
        p = cfg.peers
        self.security = load_security(cfg)
        self.table = PeerTable(cfg.car.fleet, cfg.car.id, cfg.car.path_id, p.stale_after_s, p.alive_after_s,
                               self.security.roster, p.max_verifications_per_tick)
        self.emulator = LinkEmulator(p.inject_delay_s, p.inject_delay_jitter_s, p.inject_loss, p.inject_seed)
        self.link: PeerLink | None = None
        self.health = InputHealth({"imu": cfg.safety.imu_stale_s, "ranges": cfg.safety.ranges_stale_s})
        self._start_s: float | None = None
        self._peers_ok = False
        self.rate = RateKeeper(cfg.loop.rate_hz, monotonic, self.wall, sleep)
        self.recorder: Recorder | None = None
        self._log_path = log_path
        self.seq = 0
        self.epoch = secrets.randbits(32)
        """Boot epoch in every belief: a restarted car starts its sequence numbers again under a new one."""
        self.last_command: GuardedCommand = neutral_command()
        self.first_command_s: float | None = None
        self.watch = Stopwatch()
        self.last_stages: dict[str, float] = {}
        """Compute time per stage (s) of the previous tick."""
        self._next_status_s = -math.inf
        self._last_state = "ok"
        self._cut_logged = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Runtime:
        cfg = self.cfg
        self.devices.start()
        transport = transport_security(cfg.zenoh, cfg.car.fleet, sorted(self.security.roster.keys))
        self.link = PeerLink(cfg.car.fleet, cfg.car.id, cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.multicast,
                             cfg.peers.buffer_size, self.table.errors, transport, cfg.peers.max_messages_per_key)
        if cfg.record.enabled:
            path = self._log_path or Path(cfg.record.directory) / (
                f"car{cfg.car.id}-{datetime.now(UTC).strftime('%Y%m%dT%H%M%S')}.mcap")
            self.recorder = Recorder(path, cfg.record.flush_period_s)
            meta = self.policy.metadata if self.policy else None
            self.recorder.write("/config", self.wall(), {"config": cfg.to_dict(), "policy_metadata": meta})
            self.recorder.write("/track", self.wall(), log_schema.track_scene(self.brain.track, self.wall()))
        return self

    def close(self) -> None:
        """Neutral to the motor, close the log and the link, stop the readers (safe to call twice)."""
        self.notifier.stopping()
        now = self.rate.now()
        self.devices.motor.neutral(now)
        if self.devices.relay is not None:
            self.devices.relay.power(False, now)  # the car is left with its ESC unpowered
        self.last_command = neutral_command()
        if self.recorder is not None:
            self.recorder.write("/event", self.wall(), {"event": "stop", "ticks": self.rate.index})
            self.recorder.close()
            self.recorder = None
        if self.link is not None:
            self.link.close()
            self.link = None
        self.devices.stop()

    def run(self, max_ticks: int | None = None) -> None:
        while not self.stop_event.is_set() and (max_ticks is None or self.rate.index < max_ticks):
            self.tick(self.rate.wait())

    # ------------------------------------------------------------------ the tick
    def tick(self, t: Tick) -> GuardedCommand:
        """One control period. Each stage's compute time lands in `last_stages` and in the log."""
        w = self.watch
        w.start()
        sample = self.devices.sample(t.now_s, self.health, self.cfg.safety.ranges_stale_s,
                                     moving=self.last_command.speed_mps > 0.05)
        sample.device_health["peers"] = self.peers_state(t.now_s)
        w.lap("drivers")
        self.brain.estimate(t.dt_s, sample)
        w.lap("ukf")
        peers = self.exchange(t)
        w.lap("fusion")
        decision = self.decide(peers, sample, t.wall_s)
        command = self.brain.guard(decision, sample, t.dt_s)
        w.lap("guard")
        self.actuate(command, t.now_s)
        w.lap("actuate")
        self.record(t, sample, peers, decision, command)
        w.lap("record")
        self.last_stages = dict(w.laps)
        if command.state != "starting":  # every device judged, healthy or not: the car is up (and guarded)
            self.notifier.ready()
        self.notifier.alive(t.now_s)
        return command

    def peers_state(self, now_s: float) -> str:
        """`health.peers_gate` over the roster's other cars and the ones the table has accepted, latched at ok."""
        if self._peers_ok:
            return "ok"
        if self._start_s is None:
            self._start_s = now_s
        expected = set(self.security.roster.keys) - {self.cfg.car.id}
        state = peers_gate(expected, set(self.table.peers), now_s - self._start_s, self.cfg.peers.start_wait_s)
        if state == "ok":
            self._peers_ok = True
            missing = sorted(expected - set(self.table.peers))
            if missing:
                log.warning("peers: starting without cars %s (not heard within %.1f s)", missing,
                            self.cfg.peers.start_wait_s)
        return state

    def exchange(self, t: Tick) -> list[belief_codec.Belief]:
        """Publish own belief; validate what arrived; return the fresh peer beliefs (fused in decide)."""
        self.seq += 1
        own = dataclasses.replace(self.brain.own_message(self.seq, t.wall_s), epoch=self.epoch)
        signer = self.security.signer
        self.link.publish_belief(belief_codec.encode(own, signer.sign if signer else None))
        self.watch.lap("publish")
        received = self.link.take()
        released, lost = self.emulator.pass_through([(t.now_s, item) for item in received], t.now_s)
        if lost:
            self.table.drop("injected_loss", lost)
        self.table.count_link_drops(self.link)
        self.table.new_tick()
        for key, payload in released:
            self.table.ingest(key, payload, t.wall_s)
        self._status(t)
        return self.table.fresh(t.wall_s)

    def decide(self, peers: list[belief_codec.Belief], sample: Sample, wall_s: float) -> Decision:
        neighbours = self.brain.fuse(peers, wall_s, sample)
        self.watch.lap("fusion")
        obs, nu, controller = self.brain.decide_virtual(neighbours, sample)
        self.watch.lap("policy")
        decision = self.brain.linearize(obs, nu, controller)
        self.watch.lap("linearization")
        return decision

    def actuate(self, command: GuardedCommand, now_s: float) -> None:
        motor, readback = self.devices.motor, self.devices.readback
        follows = readback.check(motor.read_positions() if readback.enabled else None)
        sent = motor.command(command.steering_rad, command.speed_mps, now_s, readback=readback.enabled)
        readback.expect((motor.steering.target(command.steering_rad), motor.throttle.target(command.speed_mps))
                        if sent else None)
        self.devices.actuator_ok = sent and motor.last_write_s <= self.cfg.safety.actuator_late_s and follows
        if self.devices.relay is not None:
            self.devices.relay.power(not self.brain.power_cut.cut, now_s)
        cut = self.brain.power_cut
        if cut.cut and not self._cut_logged:
            self._cut_logged = True
            why = ("the Maestro holds a forward throttle the car does not ask for" if cut.reason == "outputs_held"
                   else f"{self.cfg.safety.estop_after_s:.2f} s in {cut.reason}")
            log.error("e-stop: ESC power cut (%s; %s); the car stays unpowered until the runtime restarts", why,
                      "relay open" if self.devices.relay is not None else "no relay configured: nothing cut")
        if self.first_command_s is None:
            self.first_command_s = now_s
        if command.state != self._last_state:  # logged once per burst, not every tick
            unhealthy = {n: r.state for n, r in self.devices.rates.items() if r.state != "ok"}
            log.warning("guard: %s -> %s (unhealthy devices: %s; %s)", self._last_state, command.state,
                        unhealthy or "none", self.brain.monitor.view())
            self._last_state = command.state
        self.last_command = command

    def record(self, t: Tick, sample: Sample, peers: list[belief_codec.Belief], decision: Decision,
               command: GuardedCommand) -> None:
        if self.recorder is None:
            return
        est = self.brain.estimator
        self.recorder.write("/tick", t.wall_s, {
            "tick": t.index, "now_s": t.now_s, "wall_s": t.wall_s, "dt_s": t.dt_s, "lag_s": t.lag_s,
            "missed_deadlines": self.rate.missed_deadlines,
            "sample": sample.to_dict(),
            "peers": [belief_to_dict(m) for m in peers],
            "belief": {"mean": est.mean, "cov": est.cov, "valid": self.brain.valid()},
            "observation": decision.observation, "virtual": decision.virtual, "fl_command": decision.command,
            "controller": decision.controller,
            "command": {"speed_mps": command.speed_mps, "steering_rad": command.steering_rad, "state": command.state},
            "stages_s": {**self.watch.laps, "record": self.last_stages.get("record", 0.0)},
            "cpu_s": self.watch.cpu_s() + self.last_stages.get("record", 0.0),
        })
        pose = log_schema.pose_in_frame(self.brain.track, est.mean, t.wall_s)
        if pose is not None:
            self.recorder.write("/pose", t.wall_s, pose)
        self.recorder.maybe_flush(t.now_s)

    # ------------------------------------------------------------------ status
    def status(self, t: Tick) -> dict[str, Any]:
        est = self.brain.estimator
        return {
            "version": shared_status.VERSION, "car_id": self.cfg.car.id, "wall_s": t.wall_s, "tick": t.index,
            "controller": self.cfg.policy.controller,
            "loop": {"rate_hz": self.cfg.loop.rate_hz, "lag_s": self.rate.lag_s, "max_lag_s": self.rate.max_lag_s,
                     "missed_deadlines": self.rate.missed_deadlines},
            "guard": {"state": self.last_command.state, "counts": self.brain.guard_state.counts,
                      "speed_mps": self.last_command.speed_mps, "steering_rad": self.last_command.steering_rad},
            "belief": {"mean": est.mean.round(4).tolist(), "std": est.std().round(4).tolist(),
                       "valid": self.brain.valid()},
            "ahead": {"present": self.brain.ahead.present, "car_id": self.brain.ahead.car_id,
                      "gap_m": round(self.brain.ahead.gap_m, 4),
                      "closing_mps": round(self.brain.ahead.closing_speed_mps, 4)},
            "peers": {"heard": [h.__dict__ for h in self.table.health(t.wall_s)], "drops": self.table.drops,
                      "accepted": self.table.accepted, "restarts": self.table.restarts,
                      "errors": dict(self.table.errors.counts), "signed": self.security.signer is not None},
            "inputs": self.health.view(t.now_s),
            "safety": {**self.brain.monitor.view(), "estop": {**self.brain.power_cut.view(),
                                                              "relay": self.devices.relay is not None}},
            "estimator": est.counters.__dict__,
            "devices": self.devices.health(),
        }

    def _status(self, t: Tick) -> None:
        if t.now_s < self._next_status_s:
            return
        self._next_status_s = t.now_s + self.cfg.loop.status_period_s
        payload = dumps(self.status(t))
        signer = self.security.signer
        self.link.publish_status(signer.sign_status(payload) if signer else payload)


def open_clock(path: str, stop: threading.Event) -> ClockReader:
    """The HIL world's clock, its sleeps ended by `stop`; the process's log records are stamped with its wall
    time from then on (so a runtime's log lines and the fleet's trace share one clock)."""
    try:
        clock = ClockReader(path, interrupt=stop.is_set)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"[loop] clock_file: {exc}") from exc
    factory = logging.getLogRecordFactory()

    def record(*args: Any, **kwargs: Any) -> logging.LogRecord:
        rec = factory(*args, **kwargs)
        rec.created = clock.wall()
        rec.msecs = (rec.created - int(rec.created)) * 1000.0
        return rec

    logging.setLogRecordFactory(record)
    return clock


def belief_to_dict(m: belief_codec.Belief) -> dict[str, Any]:
    return {"car_id": m.car_id, "seq": m.seq, "stamp_s": m.stamp_s, "mean": np.asarray(m.mean).tolist(),
            "cov": np.asarray(m.cov).tolist(), "path_id": m.path_id, "valid": m.valid,
            "target_speed_mps": m.target_speed_mps, "accel_along_mps2": m.accel_along_mps2,
            "accel_lateral_mps2": m.accel_lateral_mps2, "epoch": m.epoch}


def belief_from_dict(d: dict[str, Any]) -> belief_codec.Belief:
    return belief_codec.Belief(**{**d, "mean": np.asarray(d["mean"]), "cov": np.asarray(d["cov"])})

"""The car's configuration: one TOML file, loaded into typed dataclasses and validated at start-up.

Every section is a dataclass below; every field has a default except the ones a car cannot guess
(its serial device paths). Unknown keys and wrong types are errors that name the key
(`ConfigError: safety.imu_stale_s: expected a number, got 'abc'`). `vehicle/car.example.toml`
documents every key. The HIL launcher builds a `CarConfig` (or a plain dict of the same shape) and
writes it with `write_config`, so the emulated fleet and real cars share one schema.
"""

from __future__ import annotations

import math
import tomllib
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from marlcc.shared import sensors, topics, track
from marlcc.shared.model import FULL_SIZE_CAR, TOY_CAR, VehicleParams
from marlcc.shared.params import ControlParams
from marlcc.vehicle.drivers import maestro

VEHICLE_PARAMS = {"toy": TOY_CAR, "full_size": FULL_SIZE_CAR}
"""Names `car.params` may give."""
CONTROLLERS = ("policy", "cacc")


class ConfigError(ValueError):
    """A bad configuration: the message names the key and says what was expected."""


@dataclass
class CarSection:
    id: int = 0
    """Car id (0..65535); the command line's --id overrides it."""
    fleet: str = "default"
    """Fleet name: the middle of every Zenoh key (shared.topics)."""
    track: str = "testbed"
    """Map the car drives on: a built-in name (shared.track.TRACKS) or a track file (.toml, shared.track_file;
    a relative path is relative to the working directory)."""
    path_id: int = 0
    """Which path of the map the track-frame belief refers to (sent in every belief)."""
    params: str = "toy"
    """Vehicle model parameters: toy | full_size."""
    target_speed_mps: float = 0.9
    """Cruise speed the car heads for."""
    start_s_m: float = 0.0
    """Along-track position the car starts at (the estimator's prior; the car has no absolute position sensor)."""
    start_d_m: float = 0.0
    """Lateral offset the car starts at."""
    start_std_m: float = 0.05
    """1-sigma uncertainty of the start position (along and across)."""


@dataclass
class DevicesSection:
    imu: str = ""
    """Serial port of the IMU (WitMotion protocol), e.g. /dev/ttyUSB0. Required."""
    imu_baud: int = 115200
    motor: str = ""
    """Serial port of the Pololu Maestro (compact protocol), e.g. /dev/ttyACM0. Required."""
    motor_baud: int = 115200
    relay: str = ""
    """Serial port of the e-stop relay on the ESC's power (`vehicle.drivers.relay`), e.g. /dev/ttyUSB5; empty:
    the car has none, and a motor controller that holds its outputs cannot be stopped (the guard still decides,
    and the status says so)."""
    relay_baud: int = 9600
    ultrasonic: dict[str, str] = field(default_factory=dict)
    """Mount name (shared.sensors.MOUNT_NAMES) -> serial port of that range finder. Missing mounts are not used."""
    ultrasonic_baud: int = 9600
    imu_rate_hz: float = 100.0
    """Packets of each type (acceleration, angular rate, angles) the IMU is set to send per second (health)."""
    ultrasonic_rate_hz: float = 10.0
    """Readings per second each range finder sends (health)."""
    reconnect_s: float = 0.5
    """Pause between attempts to reopen a port that disappeared."""


@dataclass
class ServoCalibration:
    channel: int = 0
    """Maestro channel."""
    neutral_us: float = 1500.0
    """Pulse at value 0 (servo centre / ESC neutral)."""
    us_per_unit: float = 1000.0
    """Pulse change per rad (steering) or per m/s (throttle); negative flips the direction."""
    min_us: float = 1000.0
    max_us: float = 2000.0

    def to_maestro(self) -> maestro.Calibration:
        """The driver's pulse mapping (the one conversion: the runtime and the HIL world both use it)."""
        return maestro.Calibration(self.channel, self.neutral_us, self.us_per_unit, self.min_us, self.max_us)


@dataclass
class CalibrationSection:
    steering: ServoCalibration = field(default_factory=lambda: ServoCalibration(channel=0, us_per_unit=-1000.0))
    """Steering servo: value is the front-wheel angle in rad (left +)."""
    throttle: ServoCalibration = field(default_factory=lambda: ServoCalibration(channel=1, us_per_unit=200.0))
    """ESC: value is the speed set-point in m/s."""


@dataclass
class LoopSection:
    rate_hz: float = 20.0
    """Control loop rate."""
    status_period_s: float = 1.0
    """Period of the JSON status publication (shared.topics.STATUS)."""
    clock_file: str = ""
    """Empty on a real car (the host's clocks). In the emulator, the world's emulated clock
    (`vehicle/simclock.py`, written by `marlcc-hil fleet --time lockstep`): every time the runtime reads
    (deadlines, sleeps, serial arrival stamps, belief and status stamps) then comes from it."""


@dataclass
class ZenohSection:
    listen: list[str] = field(default_factory=list)
    """Endpoints this car listens on, e.g. ["tcp/127.0.0.1:7450"]."""
    connect: list[str] = field(default_factory=list)
    """Endpoints of peers to connect to."""
    multicast: bool = False
    """Multicast scouting (off: unreliable on these networks and leaves loopback)."""
    tls_root_ca: str = ""
    """CA certificate (PEM) that issued every fleet member's TLS certificate. With tls_certificate and
    tls_private_key: tls/ endpoints with mutual authentication (mTLS), no peer without a certificate of this CA
    connects. Empty (the default): plain TCP. Relative paths are relative to the config file."""
    tls_certificate: str = ""
    """This car's TLS certificate (PEM), common name car<id>, issued by tls_root_ca."""
    tls_private_key: str = ""
    """The private key (PEM) of tls_certificate."""
    access_control: bool = False
    """With TLS: Zenoh access control lets a peer whose certificate names car<j> publish only under car j's keys,
    for the ids of security.roster (and a fleet monitor, common name "monitor", only subscribe); all else denied."""


@dataclass
class PeersSection:
    stale_after_s: float = 0.5
    """A neighbour belief older than this (receiver clock minus its stamp) is dropped as stale."""
    alive_after_s: float = 1.0
    """A peer heard within this is shown alive in the health view."""
    buffer_size: int = 256
    """Ring buffer of received messages between two ticks (oldest dropped and counted when full)."""
    max_messages_per_key: int = 16
    """Messages one key expression may deliver between two ticks (a peer sends one a tick); more are dropped in
    the receive callback without a copy ("burst")."""
    max_verifications_per_tick: int = 32
    """Signature checks a tick may spend (about 0.15 ms each): beyond it a message is dropped as "flood", so a
    flood of forged beliefs cannot take the loop's period (a fleet of N cars needs N - 1 a tick)."""
    inject_delay_s: float = 0.0
    """Emulated extra receive-path delay (mean), for lossy-link tests. 0 = off."""
    inject_delay_jitter_s: float = 0.0
    """1-sigma jitter of the injected delay (truncated at 0)."""
    inject_loss: float = 0.0
    """Emulated probability of dropping a received message (0..1). 0 = off."""
    inject_seed: int = 0
    """Seed of the injected delay/loss draws."""
    start_wait_s: float = 10.0
    """At start-up the car does not drive (guard state `starting`; `peers: starting` in the logged sample's
    device health) until it has accepted a belief from every other car of the roster, or for at most this
    long; then it drives on what it has (its own ranges, the peers it hears). 0: do not wait (also when the
    roster names no other car)."""


@dataclass
class PolicySection:
    controller: str = "cacc"
    """policy (ONNX + feedback linearization) | cacc (classical; also the fallback)."""
    path: str = ""
    """ONNX model file (required when controller = policy); relative paths are relative to the config file."""
    lane_keeping_assist: bool = True
    """Add the lane-keeping d'' to the policy's (as the trainer does by default); must match the training."""


CaccSection = ControlParams
"""The classical controller's `[cacc]` section is the trainer's parameter set (`shared.params.ControlParams`:
CACC spacing and gains, FCFS crossing, conflict zone, lane keeping) with the trainer's testbed values as
defaults; a policy trained with other values is refused at load time (`vehicle.policy`)."""


@dataclass
class SafetySection:
    imu_stale_s: float = 0.3
    """No valid IMU sample for this long -> controlled stop."""
    imu_frozen_samples: int = 25
    """This many bit-identical IMU packets in a row (accel and gyro both) mean a stuck IMU: its samples stop
    counting as valid and the car stops under control (0: no check)."""
    ranges_stale_s: float = 1.0
    """No valid range from any ultrasonic sensor for this long -> controlled stop."""
    max_position_std_m: float = 0.5
    """Belief along- or cross-track std above this -> estimator invalid -> controlled stop."""
    stop_decel_mps2: float = 1.5
    """Deceleration of the controlled stop (speed set-point ramped down at this rate)."""
    ttc_brake_s: float = 0.6
    """Time to collision with the car ahead below this -> brake to stop."""
    min_gap_m: float = 0.12
    """Gap to anything ahead (range or belief) below this -> brake to stop."""
    corner_min_range_m: float = 0.08
    """An angled front beam (front_left, front_right) reading below this brakes, whatever wall the map expects there:
    a front corner about to touch (a car that stopped askew against a wall does not drive off into it; it cannot
    reverse). Centred in the testbed's lane these beams read 0.2-0.4 m."""
    max_speed_mps: float = 2.0
    """Speed set-point cap (also capped by the vehicle model's limit)."""
    speed_rate_mps2: float = 3.0
    """Largest change of the speed set-point per second."""
    steer_rate_radps: float = 6.0
    """Largest change of the steering angle per second."""
    rate_window_s: float = 1.0
    """Device health: rates are counted over this window; a device that was unhealthy is healthy again only
    after a whole window at its rate (one sample does not revive it)."""
    min_rate_fraction: float = 0.5
    """A device sending fewer valid frames than this fraction of devices.*_rate_hz is unhealthy."""
    max_rate_factor: float = 2.0
    """A device sending more valid frames than this multiple of its rate is unhealthy (implausible)."""
    max_byte_rate_factor: float = 1.2
    """A device delivering more bytes per second than this multiple of what its baud rate can carry is unhealthy."""
    max_error_fraction: float = 0.3
    """A device whose checksum errors are more than this fraction of its frames (over the window) is unhealthy."""
    standstill_margin_m: float = 0.1
    """The speed cap lets the car drive up to no closer than min_gap_m plus this to what is ahead."""
    stop_reaction_s: float = 0.15
    """Reaction time (range period + actuator lag) allowed for when capping the speed to stop within the gap."""
    front_stuck_samples: int = 20
    """This many identical ranges of one beam in a row (below the sensor's maximum) while moving: the beam is stuck
    (the front one: the runtime's device health; the others: the brain stops taking them)."""
    beam_stuck_fast_samples: int = 5
    """A side or angled beam that repeats its range this many times in a row while moving, and while the wall range
    the map predicts for it changed by beam_stuck_change_m, is stuck (a live beam has 1 cm of noise: five equal
    millimetre readings in a row are rare, and equal ones where the wall moved do not happen)."""
    beam_stuck_change_m: float = 0.05
    """See beam_stuck_fast_samples."""
    beam_lag_max_s: float = 0.1
    """A side or angled beam whose readings lag the wall ranges the map predicts at the belief by more than this,
    relative to the car's other beams (a least-squares fit of the innovation on the predicted range rate over its
    last beam_lag_window readings, `vehicle.brain.beam_lag_s`), is delayed: the estimator stops taking it until the
    fit is below half of this (0: no check)."""
    beam_lag_window: int = 40
    """Readings of one beam in the lag fit (4 s at 10 Hz)."""
    beam_lag_min_excitation_m2ps2: float = 2.0
    """The lag fit counts once the squared predicted range rates of its window sum to this (on a straight a side
    beam's wall does not move: a lag is unobservable there, and harmless)."""
    front_degraded_speed_mps: float = 0.2
    """Front beam unhealthy: crawl at most this fast for front_degraded_s, then stop under control."""
    front_degraded_s: float = 2.0
    """How long the car may crawl without a healthy front beam before the controlled stop."""
    range_obstacle_margin_m: float = 0.1
    """A forward range shorter than the nearest wall the map predicts (over the pose uncertainty) by more than
    this is an obstacle for the range brake; one longer than the farthest by 3x this sees through a wall."""
    wall_pose_std_m: float = 0.03
    """Floor of the position std used to spread the predicted wall range (along and across track)."""
    wall_heading_std_rad: float = 0.05
    """Floor of the heading std used to spread the predicted wall range."""
    actuator_late_s: float = 0.05
    """A motor write that takes longer than this is late (an actuator fault for that tick)."""
    actuator_readback_ticks: int = 3
    """After every command the runtime asks the Maestro for its outputs (Get Position); this many ticks in a row
    whose answer is missing or differs from the targets set: the outputs do not follow (actuator_fault); this
    many with the answered outputs standing still and the throttle above its target: the Maestro holds a
    throttle (the e-stop cuts). 0: do not ask (a Maestro wired without its TX line)."""
    actuator_readback_tolerance_us: float = 2.0
    """How far (microseconds) an answered output may be from its target."""
    actuator_timeout_s: float = 0.5
    """The Maestro's serial timeout setting: with no successful write for this long its outputs are neutral."""
    actuator_speed_std_mps: float = 0.5
    """While the actuator is faulted the belief's speed variance grows by this squared per second."""
    imu_reject_ticks: int = 4
    """This many ticks in a row with the IMU update rejected (NIS gate) or beyond the mismatch bounds below: the
    estimator is inconsistent with the IMU (stuck or wrong IMU, or a car that does not move as commanded: a dead
    motor) -> controlled stop."""
    imu_accel_mismatch_mps2: float = 1.0
    """IMU along-track acceleration this far from what the belief and the command predict counts as rejected."""
    imu_gyro_mismatch_radps: float = 0.3
    """IMU yaw rate this far from the belief's counts as rejected."""
    imu_yaw_bias_radps: float = 0.15
    """IMU yaw rate whose mean over 1 s differs from the command's kinematic yaw rate by more counts as rejected."""
    imu_accel_bias_mps2: float = 0.3
    """IMU along-track acceleration whose mean over 1 s differs from the predicted one by more counts as rejected."""
    imu_speed_mismatch_mps: float = 0.2
    """The believed speed differs by more from the one the IMU integrates over the last SPEED_WINDOW_TICKS
    (2 s) from the belief's speed at their start: counts as rejected. The UKF reads the IMU as (v_cmd - v) /
    tau, so an IMU reading 0 under a dead motor pulls the believed speed up to the command and agrees with it
    tick by tick; the integral does not (a turn-on bias of 0.02 m/s^2 adds 0.04 m/s over the window)."""
    inconsistent_hold_s: float = 2.0
    """The estimator_inconsistent stop holds this long after the IMU agrees again."""
    inconsistent_latch_events: int = 3
    """This many estimator_inconsistent stops begun within inconsistent_latch_window_s latch the stop
    (`inconsistent_latched`): the car stays stopped until the runtime restarts. A motor or IMU that answers
    wrongly again after each stop is not a passing fault (a steering trim of 0.05 rad: stop, retry, stop, ...
    until one retry ended in the wall). 0: never latch."""
    inconsistent_latch_window_s: float = 30.0
    """The window over which inconsistent_latch_events are counted."""
    estop_after_s: float = 0.25
    """The e-stop relay (`devices.relay`) cuts the ESC's power at once when the Maestro holds a forward throttle
    the car does not ask for (its answered outputs), and once the car has been this long, without a break, in a
    stop that says it does not move as told (estimator_inconsistent, inconsistent_latched) or braking on its
    raw front range while that range still closes faster than estop_closing_mps; the cut latches until the
    runtime restarts. 0: never cut."""
    estop_closing_mps: float = 0.2
    """A range brake with the range closing faster than this for estop_after_s is a brake the wheels ignore."""
    unpowered_stop_s: float = 3.0
    """This long after the e-stop relay cut the ESC's power the car stands, whatever its IMU says: the belief
    takes speed and yaw rate 0 every tick (`vehicle.brain`). An unpowered car cannot drive; a 2 m/s one coasting
    at 1 m/s^2 (the HIL world's coast, a guess: measure your car's) stops within 2 s. Most cuts follow an IMU the
    estimator disagrees with: a gyro biased by 0.3 rad/s, which is never quiet, kept a cut car's believed speed
    at 0.05 m/s in the fault matrix and its belief ran 3.5 m along the track in 45 s of standing."""
    zero_speed_after_s: float = 1.0
    """Commanded speed 0 for this long and a quiet IMU (or none to ask): the belief takes speed and yaw rate 0."""
    quiet_gyro_radps: float = 0.05
    """|yaw rate| the IMU may show and still be quiet."""
    quiet_accel_mps2: float = 0.3
    """|body acceleration x, y| the IMU may show and still be quiet."""
    relocalise_lookback_s: float = 5.0
    """When the estimator turns inconsistent, the belief's along-track motion over this long before is suspect
    too (the checks need up to a few seconds to see a dead motor); a standing car then re-localises along the
    track from its ranges, back over at most that motion (`vehicle.brain`)."""
    relocalise_margin_m: float = 0.2
    """The re-localisation also looks this much farther back than the belief moved unverified."""
    relocalise_max_m: float = 5.0
    """The re-localisation looks back at most this far (a third of the testbed's lap; bounds its cost)."""
    relocalise_std_m: float = 0.05
    """Along-track std of a re-localised belief (and the pose error the ranges' fit allows for)."""


@dataclass
class SecuritySection:
    """Signed beliefs (vehicle/keys.py): this car's Ed25519 key and the fleet's roster of public keys."""

    key_file: str = ""
    """This car's private key (PEM), from `marlcc-vehicle keys`; relative paths are relative to the config file."""
    roster: str = ""
    """The fleet's roster (TOML: car id -> public key); relative paths are relative to the config file."""
    required: bool = True
    """Refuse to start without key_file and roster. false: a car without them publishes unsigned beliefs and,
    with no roster, accepts none (bench work on one car)."""


@dataclass
class RecordSection:
    enabled: bool = True
    directory: str = "logs"
    """Where run logs (MCAP) go; relative paths are relative to the working directory."""
    flush_period_s: float = 0.5
    """The log is flushed at least this often (a crash loses at most this much)."""


@dataclass
class CarConfig:
    car: CarSection = field(default_factory=CarSection)
    devices: DevicesSection = field(default_factory=DevicesSection)
    calibration: CalibrationSection = field(default_factory=CalibrationSection)
    loop: LoopSection = field(default_factory=LoopSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    peers: PeersSection = field(default_factory=PeersSection)
    policy: PolicySection = field(default_factory=PolicySection)
    cacc: ControlParams = field(default_factory=ControlParams)
    safety: SafetySection = field(default_factory=SafetySection)
    record: RecordSection = field(default_factory=RecordSection)
    security: SecuritySection = field(default_factory=SecuritySection)

    @property
    def vehicle(self) -> VehicleParams:
        return VEHICLE_PARAMS[self.car.params]

    @property
    def track_map(self) -> track.Track:
        return track.by_name(self.car.track)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------- loading


def _typed(value: Any, hint: Any, key: str) -> Any:
    """Check (and lightly coerce: int -> float) one value against a field's type hint."""
    origin = typing.get_origin(hint)
    if is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return _build(hint, value, key)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is list:
        (inner,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_typed(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        _, inner = typing.get_args(hint)
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return {k: _typed(v, inner, f"{key}.{k}") for k, v in value.items()}
    raise ConfigError(f"{key}: unsupported type {hint}")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"{where}{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    kwargs = {}
    for f in fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        if f.name in data:
            kwargs[f.name] = _typed(data[f.name], hints[f.name], key)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ConfigError(f"{key}: required")
    try:
        return cls(**kwargs)
    except ValueError as err:  # a frozen section that validates itself (shared.params.ControlParams)
        raise ConfigError(f"{prefix}.{err}" if prefix else str(err)) from None


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {message}")


def validate(cfg: CarConfig) -> CarConfig:
    """Range and cross-field checks; raises ConfigError naming the first bad key."""
    c = cfg.car
    _require(0 <= c.id <= 0xFFFF, "car.id", f"must be in 0..65535, got {c.id}")
    _require(topics.fleet_name_error(c.fleet) is None, "car.fleet", str(topics.fleet_name_error(c.fleet)))
    _require(c.track in track.TRACKS or c.track.endswith(".toml"), "car.track",
             f"unknown map {c.track!r}; known: {', '.join(sorted(track.TRACKS))}, or a track file (.toml)")
    if c.track.endswith(".toml"):
        try:
            track.by_name(c.track)
        except ValueError as exc:
            raise ConfigError(f"car.track: {exc}") from None
    _require(0 <= c.path_id <= 0xFFFF, "car.path_id", f"must be in 0..65535, got {c.path_id}")
    _require(c.params in VEHICLE_PARAMS, "car.params", f"must be one of {', '.join(VEHICLE_PARAMS)}, got {c.params!r}")
    _require(0.0 <= c.target_speed_mps <= VEHICLE_PARAMS[c.params].max_speed_mps, "car.target_speed_mps",
             f"must be in [0, {VEHICLE_PARAMS[c.params].max_speed_mps}]")
    _require(c.start_std_m > 0, "car.start_std_m", "must be > 0")
    d = cfg.devices
    _require(bool(d.imu), "devices.imu", "required: serial port of the IMU")
    _require(bool(d.motor), "devices.motor", "required: serial port of the Maestro motor controller")
    for name in d.ultrasonic:
        _require(name in sensors.MOUNT_NAMES, f"devices.ultrasonic.{name}",
                 f"unknown mount; known: {', '.join(sensors.MOUNT_NAMES)}")
    for key in ("imu_baud", "motor_baud", "relay_baud", "ultrasonic_baud", "imu_rate_hz", "ultrasonic_rate_hz"):
        _require(getattr(d, key) > 0, f"devices.{key}", "must be > 0")
    _require(d.reconnect_s > 0, "devices.reconnect_s", "must be > 0")
    for name in ("steering", "throttle"):
        s: ServoCalibration = getattr(cfg.calibration, name)
        key = f"calibration.{name}"
        _require(0 <= s.channel <= 23, f"{key}.channel", f"must be in 0..23, got {s.channel}")
        _require(s.min_us <= s.neutral_us <= s.max_us, f"{key}.neutral_us", "must lie in [min_us, max_us]")
        _require(s.us_per_unit != 0, f"{key}.us_per_unit", "must not be 0")
    _require(cfg.calibration.steering.channel != cfg.calibration.throttle.channel, "calibration.throttle.channel",
             "must differ from calibration.steering.channel")
    _require(1.0 <= cfg.loop.rate_hz <= 200.0, "loop.rate_hz", f"must be in [1, 200], got {cfg.loop.rate_hz}")
    _require(cfg.loop.status_period_s > 0, "loop.status_period_s", "must be > 0")
    z = cfg.zenoh
    tls = (z.tls_root_ca, z.tls_certificate, z.tls_private_key)
    _require(all(tls) or not any(tls), "zenoh.tls_certificate",
             "tls_root_ca, tls_certificate and tls_private_key go together (all set: mTLS; none: plain TCP)")
    _require(all(tls) or not z.access_control, "zenoh.access_control", "needs TLS (zenoh.tls_root_ca, ...)")
    for key in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.zenoh, key)):
            _require("/" in ep, f"zenoh.{key}[{i}]", f"expected an endpoint like tcp/127.0.0.1:7447, got {ep!r}")
            _require(not all(tls) or ep.startswith("tls/"), f"zenoh.{key}[{i}]",
                     f"with TLS configured every endpoint is tls/..., got {ep!r}")
    p = cfg.peers
    _require(p.stale_after_s > 0, "peers.stale_after_s", "must be > 0")
    _require(p.alive_after_s > 0, "peers.alive_after_s", "must be > 0")
    _require(p.buffer_size >= 1, "peers.buffer_size", "must be >= 1")
    _require(p.max_verifications_per_tick >= 1, "peers.max_verifications_per_tick", "must be >= 1")
    _require(p.max_messages_per_key >= 1, "peers.max_messages_per_key", "must be >= 1")
    _require(p.inject_delay_s >= 0, "peers.inject_delay_s", "must be >= 0")
    _require(p.inject_delay_jitter_s >= 0, "peers.inject_delay_jitter_s", "must be >= 0")
    _require(0.0 <= p.inject_loss <= 1.0, "peers.inject_loss", "must be in [0, 1]")
    _require(p.start_wait_s >= 0, "peers.start_wait_s", "must be >= 0 (0: do not wait)")
    _require(cfg.policy.controller in CONTROLLERS, "policy.controller",
             f"must be one of {', '.join(CONTROLLERS)}, got {cfg.policy.controller!r}")
    _require(cfg.policy.controller != "policy" or bool(cfg.policy.path), "policy.path",
             "required when policy.controller = 'policy'")
    for f in fields(SafetySection):
        if f.name in ("imu_frozen_samples", "beam_lag_max_s", "inconsistent_latch_events", "estop_after_s",
                      "actuator_readback_ticks"):
            _require(getattr(cfg.safety, f.name) >= 0, f"safety.{f.name}", "must be >= 0 (0: off)")
        else:
            _require(getattr(cfg.safety, f.name) > 0, f"safety.{f.name}", "must be > 0")
    _require(cfg.cacc.max_accel_mps2 <= cfg.vehicle.max_accel_mps2, "cacc.max_accel_mps2",
             f"must be <= the vehicle's {cfg.vehicle.max_accel_mps2} m/s^2 (car.params = {cfg.car.params!r})")
    _require(cfg.record.flush_period_s > 0, "record.flush_period_s", "must be > 0")
    return cfg


def from_dict(data: dict[str, Any]) -> CarConfig:
    """A validated config from a dict of the TOML's shape (missing keys take their defaults)."""
    return validate(_build(CarConfig, data, ""))


def load_config(path: str | Path, car_id: int | None = None, controller: str | None = None) -> CarConfig:
    """Read, override from the command line, validate. Relative policy paths resolve against the file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: not valid TOML ({exc})") from None
    data.setdefault("car", {})
    data.setdefault("policy", {})
    if isinstance(data["car"], dict) and car_id is not None:
        data["car"]["id"] = car_id
    if isinstance(data["policy"], dict) and controller is not None:
        data["policy"]["controller"] = controller
    cfg = from_dict(data)
    if cfg.policy.path and not Path(cfg.policy.path).is_absolute():
        cfg.policy.path = str((path.parent / cfg.policy.path).resolve())
    for section, name in [("security", "key_file"), ("security", "roster"), ("zenoh", "tls_root_ca"),
                          ("zenoh", "tls_certificate"), ("zenoh", "tls_private_key")]:
        value = getattr(getattr(cfg, section), name)
        if value and not Path(value).is_absolute():
            setattr(getattr(cfg, section), name, str((path.parent / value).resolve()))
    return cfg


# ---------------------------------------------------------------------------------------------- writing


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _toml_table(data: dict[str, Any], prefix: str) -> list[str]:
    scalars = [(k, v) for k, v in data.items() if not isinstance(v, dict)]
    tables = [(k, v) for k, v in data.items() if isinstance(v, dict)]
    lines = [f"[{prefix}]"] if prefix and (scalars or not tables) else []
    lines += [f"{k} = {_toml_value(v)}" for k, v in scalars]
    for k, v in tables:
        lines += ["", *_toml_table(v, f"{prefix}.{k}" if prefix else k)]
    return lines


def to_toml(cfg: CarConfig | dict[str, Any]) -> str:
    """TOML text of a config (a CarConfig, or a dict of the same shape, validated first)."""
    cfg = from_dict(cfg) if isinstance(cfg, dict) else validate(cfg)
    return "\n".join(_toml_table(cfg.to_dict(), "")).lstrip("\n") + "\n"


def write_config(cfg: CarConfig | dict[str, Any], path: str | Path) -> Path:
    """Write a validated config as TOML (the HIL launcher uses this for each emulated car)."""
    path = Path(path)
    path.write_text(to_toml(cfg))
    return path

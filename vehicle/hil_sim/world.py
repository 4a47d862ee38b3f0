"""The physics world of the HIL emulator: every car integrated with the shared model, vectorized.

Pure state and maths, no clock and no I/O: the fleet loop calls `World.step(dt)` at the world rate
(200 Hz by default) and reads sensor values from it for the device emulators. Every car has its own
randomized parameters (`shared.model.randomize`), IMU biases and Maestro calibration. Contacts are
found geometrically: footprint edges (`shared.sensors.box_edges`) against the track walls and against
every other car's footprint. A car in contact stops where it is (the model has no contact dynamics);
the event is counted. Ground truth of every step goes to a `TruthLog`; nothing here talks to a runtime.

Cars start on a starting grid (`shared.track.start_grid`, on the centreline): `grid_s` is what each car's config
is told; the world places every car at a random offset from its grid pose (up to `start_jitter_m` along and
across the track, `start_jitter_rad` in heading), as a person putting toy cars on their marks would, so
a car's start belief is never the world's truth.

The world's sensors are not the estimator's measurement model: each car draws its own imperfections, the
car's filter knows none of them (so a model mismatch shows in the belief figures instead of being impossible
by construction): every range finder sits a little off its nominal mount (position and yaw), the world's
beam is cast with five rays where the filter casts three, a range is measured on the
world as it was `range_latency_s` earlier (echo time and the part's filtering), and the IMU is mounted
with a yaw misalignment and has per-axis scale errors besides its biases. `WorldConfig.ideal()` turns all
of it off (and the noise): that world's sensors are exactly the shared measurement models (tests hold them
to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marlcc.shared import model, sensors
from marlcc.shared.estimation import wall_segments
from marlcc.shared.track import Track, start_grid
from marlcc.shared.xp import wrap_angle

IMU_ACCEL_BIAS_STD_MPS2 = 0.02
"""1-sigma turn-on accelerometer bias drawn per car and axis (not in shared.sensors: only the emulator draws it)."""
ULTRASONIC_DROPOUT = 0.02
"""Probability that one ultrasonic reading is missing (no frame at all)."""
START_JITTER_M = 0.03
START_JITTER_RAD = math.radians(3.0)
MOUNT_OFFSET_STD_M = 0.004
"""1-sigma error of each range finder's position on the car, along and across (a hand-glued bracket)."""
MOUNT_YAW_STD_RAD = math.radians(1.5)
"""1-sigma error of each range finder's pointing direction."""
BEAM_HALF_ANGLE_RAD = sensors.ULTRASONIC_BEAM_HALF_ANGLE_RAD
"""Half-width of the world's beam. The filter's 8 degrees: a cone of 9 degrees already changed the ranges along the
testbed's lap by 0.78 m at the 90th percentile (grazing walls), a different sensor rather than an imperfect one."""
BEAM_RAYS = 5
"""Rays the world casts across each beam (the filter casts 3: the world's beam also sees what falls between them)."""
RANGE_LATENCY_S = 0.03
"""A range reading describes the world this long before its frame goes out."""
IMU_MISALIGNMENT_STD_RAD = math.radians(1.0)
"""1-sigma yaw misalignment of the IMU's axes against the car's body axes."""
IMU_SCALE_STD = 0.01
"""1-sigma scale-factor error per accelerometer and gyro axis."""


@dataclass(frozen=True)
class WorldConfig:
    """What the world is made of; fixed for a run."""

    cars: int = 5
    """Number of cars on the track."""
    seed: int = 0
    """Seed of every random draw (parameters, biases, noise, dropouts)."""
    params: model.VehicleParams = model.TOY_CAR
    """Nominal car; each car is drawn around it with `randomization`."""
    randomization: model.Randomization = field(default_factory=model.Randomization)
    """Spreads of friction, actuator lag and wheelbase across cars."""
    coast_decel_mps2: float = 1.0
    """Deceleration of a car whose ESC has no power (rolling and drivetrain friction; a guess for a 1/10 car
    with a brushed motor, to be measured on the car: a roll-out from 1 m/s)."""
    range_noise_m: float = sensors.ULTRASONIC_NOISE_M
    """1-sigma ultrasonic range noise."""
    range_dropout: float = ULTRASONIC_DROPOUT
    """Probability that an ultrasonic reading is missing."""
    accel_noise_mps2: float = sensors.IMU_ACCEL_NOISE_MPS2
    """1-sigma accelerometer white noise per axis."""
    gyro_noise_radps: float = sensors.IMU_GYRO_NOISE_RADPS
    """1-sigma gyro white noise per axis."""
    gyro_bias_std_radps: float = sensors.IMU_GYRO_BIAS_RADPS
    """1-sigma turn-on gyro bias per car and axis."""
    accel_bias_std_mps2: float = IMU_ACCEL_BIAS_STD_MPS2
    """1-sigma turn-on accelerometer bias per car and axis."""
    start_jitter_m: float = START_JITTER_M
    """Largest offset of a car's start from its grid position, along and across the track (uniform)."""
    start_jitter_rad: float = START_JITTER_RAD
    """Largest offset of a car's start heading from the grid's (uniform)."""
    grid_s: tuple[float, ...] | None = None
    """Each car's grid position along the track, m (None: `shared.track.start_grid`, evenly spaced)."""
    mount_offset_std_m: float = MOUNT_OFFSET_STD_M
    """1-sigma error of each range finder's position, drawn per car and beam."""
    mount_yaw_std_rad: float = MOUNT_YAW_STD_RAD
    """1-sigma error of each range finder's direction, drawn per car and beam."""
    beam_half_angle_rad: float = BEAM_HALF_ANGLE_RAD
    """Half-width of the emulated ultrasonic cone."""
    beam_rays: int = BEAM_RAYS
    """Rays cast across each emulated cone (edges included); the nearest hit is the reading."""
    range_latency_s: float = RANGE_LATENCY_S
    """Age of the world a range reading describes."""
    imu_misalignment_std_rad: float = IMU_MISALIGNMENT_STD_RAD
    """1-sigma yaw misalignment of each car's IMU."""
    imu_scale_std: float = IMU_SCALE_STD
    """1-sigma scale-factor error per IMU axis (accelerometer and gyro), drawn per car."""

    @classmethod
    def ideal(cls, **overrides) -> WorldConfig:
        """A world whose sensors are exactly the shared measurement models: no noise, bias, dropout or
        imperfection (its beams are the filter's three rays over 8 degrees)."""
        quiet = dict(range_noise_m=0.0, range_dropout=0.0, accel_noise_mps2=0.0, gyro_noise_radps=0.0,
                     gyro_bias_std_radps=0.0, accel_bias_std_mps2=0.0, mount_offset_std_m=0.0,
                     mount_yaw_std_rad=0.0, beam_half_angle_rad=sensors.ULTRASONIC_BEAM_HALF_ANGLE_RAD,
                     beam_rays=3, range_latency_s=0.0, imu_misalignment_std_rad=0.0, imu_scale_std=0.0)
        return cls(**{**quiet, **overrides})

    def __post_init__(self) -> None:
        if self.cars < 1:
            raise ValueError(f"cars must be >= 1, got {self.cars}")
        if not 0.0 <= self.range_dropout < 1.0:
            raise ValueError(f"range_dropout must be in [0, 1), got {self.range_dropout}")
        if self.beam_rays < 1:
            raise ValueError(f"beam_rays must be >= 1, got {self.beam_rays}")
        if self.grid_s is not None and len(self.grid_s) != self.cars:
            raise ValueError(f"grid_s names {len(self.grid_s)} positions for {self.cars} cars")
        for name in ("mount_offset_std_m", "mount_yaw_std_rad", "beam_half_angle_rad", "range_latency_s",
                     "imu_misalignment_std_rad", "imu_scale_std"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ImuReading:
    """What one car's IMU measures at an instant, SI, sensor axes = body axes (x forward, y left, z up)."""

    accel_mps2: np.ndarray
    """[3] specific force: body acceleration of the reference point plus gravity on +z."""
    gyro_radps: np.ndarray
    """[3] angular rate."""
    angles_rad: np.ndarray
    """[3] roll, pitch, yaw; yaw is relative to the heading at power-on and drifts with the gyro bias
    (a 6-axis part has no absolute heading)."""


def segments_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether segments a [..., 4] and b [..., 4] (x1, y1, x2, y2) cross or touch; broadcasts."""
    ax, ay, bx, by = (a[..., i] for i in range(4))
    cx, cy, dx, dy = (b[..., i] for i in range(4))

    def orient(px, py, qx, qy, rx, ry):
        return (qx - px) * (ry - py) - (qy - py) * (rx - px)

    o1 = orient(ax, ay, bx, by, cx, cy)
    o2 = orient(ax, ay, bx, by, dx, dy)
    o3 = orient(cx, cy, dx, dy, ax, ay)
    o4 = orient(cx, cy, dx, dy, bx, by)
    return (o1 * o2 <= 0.0) & (o3 * o4 <= 0.0)


def footprints(x: np.ndarray, p: model.VehicleParams) -> np.ndarray:
    """Footprint edges of every car, [N, 4 edges, 4] as (x1, y1, x2, y2)."""
    return np.stack(sensors.box_edges(x[:, 0], x[:, 1], x[:, 2], p.length_m, p.width_m), axis=-1)


def contacts(edges: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wall contact [N] bool, car-car contact [N, N] bool, symmetric, false diagonal) of footprints.

    Footprints overlap only through crossing edges here: at 200 Hz a car moves ~1 cm per step, far
    less than a footprint, so one car cannot pass wholly inside another between two checks. Only
    pairs whose bounding circles can touch are tested (the hot path of the world step).
    """
    n = edges.shape[0]
    centre = edges[:, :, :2].mean(axis=1)  # [N, 2] corners' mean
    radius = np.linalg.norm(edges[:, :, :2] - centre[:, None, :], axis=-1).max(axis=1)  # [N]
    wall_mid = 0.5 * (walls[:, :2] + walls[:, 2:])
    wall_half = 0.5 * np.linalg.norm(walls[:, 2:] - walls[:, :2], axis=-1)
    near = np.linalg.norm(centre[:, None, :] - wall_mid[None, :, :], axis=-1) <= radius[:, None] + wall_half[None, :]
    wall = np.zeros(n, dtype=bool)
    car_idx, wall_idx = np.nonzero(near)
    if car_idx.size:
        hit = segments_intersect(edges[car_idx], walls[wall_idx][:, None, :]).any(axis=1)
        np.logical_or.at(wall, car_idx, hit)
    pair = np.zeros((n, n), dtype=bool)
    close = np.linalg.norm(centre[:, None, :] - centre[None, :, :], axis=-1) <= radius[:, None] + radius[None, :]
    i_idx, j_idx = np.nonzero(np.triu(close, 1))
    if i_idx.size:
        hit = segments_intersect(edges[i_idx][:, :, None, :], edges[j_idx][:, None, :, :]).any(axis=(1, 2))
        pair[i_idx, j_idx] = hit
        pair |= pair.T
    return wall, pair


class TruthLog:
    """Ground truth of every world step, kept in growing blocks (no per-step Python lists of arrays)."""

    def __init__(self, cars: int, block: int = 4096) -> None:
        self._cars = cars
        self._block = block
        self._t = np.zeros(block)
        self._wall_t = np.zeros(block)
        self._x = np.zeros((block, cars, model.STATE_DIM))
        self._u = np.zeros((block, cars, model.CONTROL_DIM))
        self.size = 0

    def append(self, t: float, wall_t: float, x: np.ndarray, u: np.ndarray) -> None:
        if self.size == self._t.shape[0]:
            grow = self._t.shape[0] + self._block
            self._t = np.resize(self._t, grow)
            self._wall_t = np.resize(self._wall_t, grow)
            self._x = np.resize(self._x, (grow, self._cars, model.STATE_DIM))
            self._u = np.resize(self._u, (grow, self._cars, model.CONTROL_DIM))
        i = self.size
        self._t[i], self._wall_t[i], self._x[i], self._u[i] = t, wall_t, x, u
        self.size += 1

    @property
    def t(self) -> np.ndarray:
        """[T] world time, s."""
        return self._t[: self.size]

    @property
    def wall_t(self) -> np.ndarray:
        """[T] wall-clock time (time.time()) of each step: what the runtimes stamp their beliefs with."""
        return self._wall_t[: self.size]

    @property
    def x(self) -> np.ndarray:
        """[T, N, 5] world-frame state [px, py, psi, v, r]."""
        return self._x[: self.size]

    @property
    def u(self) -> np.ndarray:
        """[T, N, 2] command applied after actuator limits [v_cmd, kappa_cmd]."""
        return self._u[: self.size]


class World:
    """N cars on a track, stepped together; the device emulators read sensors from it."""

    def __init__(self, track: Track, config: WorldConfig) -> None:
        self.track = track
        self.config = config
        n = config.cars
        self.rng = np.random.default_rng(config.seed)
        self.params = model.randomize(config.params, self.rng, (n,), config.randomization)
        self.gyro_bias = self.rng.normal(0.0, config.gyro_bias_std_radps, size=(n, 3))
        self.accel_bias = self.rng.normal(0.0, config.accel_bias_std_mps2, size=(n, 3))
        self.grid_s = start_grid(track, n) if config.grid_s is None else np.asarray(config.grid_s, dtype=float)
        """[N] along-track grid position of every car (on the centreline, heading along it): the cars' configs."""
        ds, dd = self.rng.uniform(-config.start_jitter_m, config.start_jitter_m, size=(2, n))
        dpsi = self.rng.uniform(-config.start_jitter_rad, config.start_jitter_rad, size=n)
        px, py, heading = track.to_world(self.grid_s + ds, dd)
        heading = wrap_angle(heading + dpsi)
        self.x = np.stack([px, py, heading, np.zeros(n), np.zeros(n)], axis=-1)
        self.heading_at_power_on = heading.copy()
        self.command = np.zeros((n, model.CONTROL_DIM))
        """[N, 2] what each motor controller asks for: [speed set-point m/s, path curvature 1/m]."""
        self.applied = np.zeros((n, model.CONTROL_DIM))
        self.powered = np.ones(n, dtype=bool)
        """[N] the ESC has power (an e-stop relay, where the car has one, can cut it: `set_power`)."""
        self.x_dot = np.zeros((n, model.STATE_DIM))
        self.time_s = 0.0
        self.stopped = np.zeros(n, dtype=bool)
        """Cars halted by a contact."""
        self.wall_contact = np.zeros(n, dtype=bool)
        self.car_contact = np.zeros((n, n), dtype=bool)
        self.collisions: list[dict] = []
        """One entry per contact onset: time, kind ('wall' or 'car'), cars, position."""
        self._walls = track.walls
        self.truth = TruthLog(n)
        self.mount_error = np.concatenate([
            self.rng.normal(0.0, config.mount_offset_std_m, size=(n, len(sensors.MOUNTS), 2)),
            self.rng.normal(0.0, config.mount_yaw_std_rad, size=(n, len(sensors.MOUNTS), 1))], axis=-1)
        """[N, B, 3] each range finder's error against its nominal mount: ahead (m), left (m), yaw (rad)."""
        self.imu_misalignment = self.rng.normal(0.0, config.imu_misalignment_std_rad, size=n)
        """[N] yaw of each IMU's axes against its car's body axes."""
        self.imu_scale = 1.0 + self.rng.normal(0.0, config.imu_scale_std, size=(n, 2, 3))
        """[N, 2, 3] scale factor of each accelerometer (row 0) and gyro (row 1) axis."""

    @property
    def cars(self) -> int:
        return self.config.cars

    def set_command(self, car: int, speed_mps: float, steering_rad: float) -> None:
        """The motor controller's outputs: ESC speed set-point and front-wheel angle (servo end stops apply);
        an unpowered car (`set_power`) ignores them."""
        if not self.powered[car]:
            return
        p = self.params
        delta = float(np.clip(steering_rad, -p.max_steer_rad[car], p.max_steer_rad[car]))
        self.command[car] = (speed_mps, model.curvature_from_steering(delta, p.wheelbase_m[car]))

    def set_power(self, car: int, on: bool) -> None:
        """Power the car's ESC (and the steering servo on its BEC) or cut it: unpowered, the car coasts at
        `coast_decel_mps2` with its wheels where they were, whatever the motor controller outputs."""
        if not on and self.powered[car]:
            self.command[car, 0] = 0.0
        self.powered[car] = on

    def step(self, dt: float, wall_time_s: float = 0.0) -> None:
        """Advance every car by dt (actuator and friction limits, RK4), detect contacts, log truth."""
        u = model.limit_command(self.command, self.x[:, 3], self.params)
        off = ~self.powered
        if off.any():  # a coasting car: the set-point that the lag turns into coast_decel_mps2, no steering change
            u[off, 0] = self.x[off, 3] - self.config.coast_decel_mps2 * self.params.tau_speed_s[off]
            u[off, 1] = self.applied[off, 1]
        u[self.stopped] = 0.0
        x_new = model.step_world(self.x, u, self.params, dt)
        x_new[:, 2] = wrap_angle(x_new[:, 2])
        x_new[off, 3] = np.maximum(x_new[off, 3], 0.0)  # friction stops a coasting car; it does not reverse it
        x_new[self.stopped] = self.x[self.stopped]
        x_new[self.stopped, 3:] = 0.0
        self.x_dot = model.world_derivative(x_new, u, self.params)
        self.x_dot[off & (x_new[:, 3] <= 0.0), 3] = 0.0  # a coasting car that has stopped does not decelerate
        self.x_dot[self.stopped] = 0.0
        self.x, self.applied = x_new, u
        self.time_s += dt
        self._detect_contacts()
        self.truth.append(self.time_s, wall_time_s, self.x, self.applied)

    def _detect_contacts(self) -> None:
        edges = footprints(self.x, self.params)
        wall, pair = contacts(edges, self._walls)
        for car in np.nonzero(wall & ~self.wall_contact)[0]:
            self._record_contact("wall", [int(car)])
        for i, j in zip(*np.nonzero(np.triu(pair & ~self.car_contact)), strict=True):
            self._record_contact("car", [int(i), int(j)])
        self.wall_contact, self.car_contact = wall, pair
        self.stopped |= wall | pair.any(axis=1)

    def _record_contact(self, kind: str, cars: list[int]) -> None:
        self.collisions.append({
            "time_s": round(self.time_s, 4),
            "kind": kind,
            "cars": cars,
            "xy_m": [round(float(v), 3) for v in self.x[cars[0], :2]],
            "speed_mps": [round(float(self.x[c, 3]), 3) for c in cars],
        })

    def imu(self, car: int) -> ImuReading:
        """The IMU at the car's reference point: specific force with gravity on z, rates, angles, read through the
        IMU's misalignment and scale errors, with noise and bias."""
        cfg = self.config
        v, r = self.x[car, 3], self.x[car, 4]
        v_dot, r_dot = self.x_dot[car, 3], self.x_dot[car, 4]
        ell = self.params.ref_offset_m[car]
        # Acceleration of a point at distance ell ahead of the rear axle (as shared.estimation.hx_imu).
        accel = np.array([v_dot - ell * r * r, v * r + ell * r_dot, model.GRAVITY_MPS2])
        accel = self.imu_scale[car, 0] * _yaw_rotate(accel, self.imu_misalignment[car])
        accel += self.accel_bias[car] + self.rng.normal(0.0, cfg.accel_noise_mps2, 3)
        gyro = self.imu_scale[car, 1] * np.array([0.0, 0.0, r])
        gyro += self.gyro_bias[car] + self.rng.normal(0.0, cfg.gyro_noise_radps, 3)
        yaw = wrap_angle(self.x[car, 2] - self.heading_at_power_on[car] + self.gyro_bias[car, 2] * self.time_s)
        angles = np.array([0.0, 0.0, yaw]) + self.rng.normal(0.0, math.radians(0.05), 3)
        return ImuReading(accel, gyro, angles)

    def mounts(self, car: int, nominal: tuple[sensors.Mount, ...] = sensors.MOUNTS) -> tuple[sensors.Mount, ...]:
        """Where car `car`'s range finders really sit: the nominal mounts moved by the car's mounting errors."""
        err = self.mount_error[car]
        return tuple(sensors.Mount(m.name, m.x_m + float(err[i, 0]), m.y_m + float(err[i, 1]),
                                   m.yaw_rad + float(err[i, 2])) for i, m in enumerate(nominal))

    def _measured_state(self) -> np.ndarray:
        """[N, 5] the world `range_latency_s` ago (the newest logged step not after it; now if there is none)."""
        if self.config.range_latency_s <= 0.0 or self.truth.size == 0:
            return self.x
        i = int(np.searchsorted(self.truth.t, self.time_s - self.config.range_latency_s, side="right")) - 1
        return self.truth.x[i] if i >= 0 else self.x

    def ranges(self, car: int, mounts: tuple[sensors.Mount, ...] = sensors.MOUNTS) -> np.ndarray:
        """Ultrasonic ranges [B] of one car, m: walls and the other cars' footprints as they were `range_latency_s`
        ago, through the car's real mounts and the world's beam; noise, NaN on dropout."""
        cfg = self.config
        x_then = self._measured_state()
        edges = footprints(x_then, self.params)
        others = np.delete(edges, car, axis=0).reshape(-1, 4)
        segments = np.vstack([self._walls, others])
        x, y, psi = x_then[car, 0], x_then[car, 1], x_then[car, 2]
        ox, oy, ang = sensors.beam_origins(np.array([x]), np.array([y]), np.array([psi]), self.mounts(car, mounts))
        true = sensors.cast_ranges(ox[0], oy[0], ang[0], wall_segments(segments), cfg.beam_rays,
                                   cfg.beam_half_angle_rad)
        noisy = true + self.rng.normal(0.0, cfg.range_noise_m, true.shape)
        noisy = np.where(true >= sensors.ULTRASONIC_MAX_M, sensors.ULTRASONIC_MAX_M,
                         np.clip(noisy, sensors.ULTRASONIC_MIN_M, sensors.ULTRASONIC_MAX_M))
        noisy[self.rng.random(true.shape) < cfg.range_dropout] = np.nan
        return noisy


def _yaw_rotate(v: np.ndarray, angle: float) -> np.ndarray:
    """v [3] expressed in axes turned by `angle` about z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])

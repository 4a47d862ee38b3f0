"""Loopback devices for tests and the benchmark: a minimal scripted world that plays each car's IMU,
range finders and Maestro on pseudo-terminals.

Not the HIL world (`vehicle/hil_sim/world.py` is the realistic one): cars move with the shared Frenet model,
sensors read the shared measurement models plus noise, the front range also sees the car ahead. The
runtime under test gets nothing but bytes on its ptys, exactly as from real devices. Each fleet name
the world configures gets a key per car and a roster (`vehicle.keys.provision_fleet`) in a temporary
folder that `close` removes, so the runtimes sign and verify as real cars do.
"""

from __future__ import annotations

import fcntl
import math
import os
import pty
import shutil
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import estimation, sensors
from marlcc.shared.model import TOY_CAR, VehicleParams, curvature_from_steering
from marlcc.shared.track import Track, testbed
from marlcc.vehicle import config as car_config
from marlcc.vehicle.drivers import imu, maestro, ultrasonic
from marlcc.vehicle.keys import provision_fleet


class PtyDevice:
    """A pty pair: the runtime opens `path`; the world writes and reads the master side (non-blocking)."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        flags = fcntl.fcntl(self.master, fcntl.F_GETFL)
        fcntl.fcntl(self.master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.path = os.ttyname(self.slave)
        self.closed = False

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            pass  # nobody reading: a real UART drops bytes too

    def read(self) -> bytes:
        if self.closed:
            return b""
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        """Unplug: both ends closed, the path disappears once the runtime lets go of it."""
        if not self.closed:
            self.closed = True
            os.close(self.master)
            os.close(self.slave)


@dataclass
class LoopbackCar:
    car_id: int
    z: np.ndarray
    """True track-frame state [s, d, e_psi, v, r] (the world's, never sent to the car)."""
    imu: PtyDevice = field(default_factory=PtyDevice)
    motor: PtyDevice = field(default_factory=PtyDevice)
    ranges: dict[str, PtyDevice] = field(default_factory=lambda: {m: PtyDevice() for m in sensors.MOUNT_NAMES})
    u: np.ndarray = field(default_factory=lambda: np.zeros(2))
    motor_parser: maestro.MaestroParser = field(default_factory=maestro.MaestroParser)
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    """(world time, speed set-point, wheel angle) of every complete command pair received."""

    def close(self) -> None:
        for dev in (self.imu, self.motor, *self.ranges.values()):
            dev.close()


class LoopbackWorld:
    """Cars on one track, each device on its own pty; `start` runs the world in a thread at `rate_hz`."""

    def __init__(self, starts_s: list[float], track: Track | None = None, params: VehicleParams = TOY_CAR,
                 seed: int = 0, rate_hz: float = 100.0, noise: bool = True) -> None:
        self.track = track or testbed()
        self.params = params
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.dt = 1.0 / rate_hz
        self.walls = estimation.wall_segments(self.track.walls)
        self.cal = car_config.CalibrationSection()
        self.steering = maestro.Calibration(**self.cal.steering.__dict__)
        self.throttle = maestro.Calibration(**self.cal.throttle.__dict__)
        self.cars = [LoopbackCar(i + 1, np.array([s, 0.0, 0.0, 0.0, 0.0])) for i, s in enumerate(starts_s)]
        self.t = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pulses: dict[int, dict[int, int]] = {c.car_id: {} for c in self.cars}
        self._keys_dir = Path(tempfile.mkdtemp(prefix="marlcc-loopback-keys-"))
        self._keys: dict[str, tuple[dict[int, Path], Path]] = {}
        """Fleet name -> (car id -> key file, roster file)."""

    def security(self, fleet: str, car_id: int) -> dict[str, str]:
        """Config section [security] of car `car_id` of this world in `fleet` (the fleet's keys made on first use)."""
        if fleet not in self._keys:
            self._keys[fleet] = provision_fleet(self._keys_dir / fleet, fleet, [c.car_id for c in self.cars])
        files, roster = self._keys[fleet]
        return {"key_file": str(files[car_id]), "roster": str(roster)}

    def config(self, loop_car: LoopbackCar, **sections: dict[str, Any]) -> car_config.CarConfig:
        """A config for `loop_car` pointing at its ptys (extra sections/keys merged in)."""
        data: dict[str, Any] = {
            "car": {"id": loop_car.car_id, "track": self.track.name, "start_s_m": float(loop_car.z[0])},
            "devices": {"imu": loop_car.imu.path, "motor": loop_car.motor.path,
                        "ultrasonic": {m: d.path for m, d in loop_car.ranges.items()}, "reconnect_s": 0.1},
        }
        for name, values in sections.items():
            data[name] = {**data.get(name, {}), **values}
        fleet = data["car"].get("fleet", car_config.CarSection.fleet)
        data["security"] = {**self.security(fleet, loop_car.car_id), **data.get("security", {})}
        return car_config.from_dict(data)

    def _noise(self, std: float, n: int) -> np.ndarray:
        return self.rng.normal(0.0, std, n) if self.noise else np.zeros(n)

    def _apply_motor(self, car: LoopbackCar) -> None:
        pulses = self._pulses[car.car_id]
        for channel, target in car.motor_parser.feed(car.motor.read()):
            pulses[channel] = target
            if channel == self.throttle.channel and self.steering.channel in pulses:
                speed = self.throttle.target_value(pulses[self.throttle.channel])
                angle = self.steering.target_value(pulses[self.steering.channel])
                car.u = np.array([max(0.0, speed), float(curvature_from_steering(angle, self.params.wheelbase_m))])
                car.commands.append((self.t, speed, angle))

    def _front_gap(self, car: LoopbackCar) -> float:
        lap = self.track.length_m
        gaps = [(o.z[0] - car.z[0]) % lap - self.params.length_m for o in self.cars if o is not car]
        gaps = [g for g in gaps if 0.0 < g < sensors.ULTRASONIC_MAX_M]
        return min(gaps, default=math.inf)

    def step(self) -> None:
        """One world step: apply commands, move, play IMU every step, ranges every 0.1 s."""
        emit_ranges = int(round(self.t / self.dt)) % int(round(0.1 / self.dt)) == 0
        for car in self.cars:
            self._apply_motor(car)
            car.z = estimation.fx(car.z, self.dt, car.u, self.params, self.track.arrays)
            a = estimation.hx_imu(car.z, car.u, self.params)
            a[:2] += self._noise(sensors.IMU_ACCEL_NOISE_MPS2, 2)
            a[2] += self._noise(sensors.IMU_GYRO_NOISE_RADPS, 1)[0]
            car.imu.write(imu.encode(imu.TYPE_ACCEL, (a[0], a[1], imu.GRAVITY))
                          + imu.encode(imu.TYPE_GYRO, (0.0, 0.0, a[2])))
            if emit_ranges:
                r = estimation.hx_ranges(car.z[None], self.track.arrays, self.walls, sensors.MOUNTS, 3)[0]
                r = r + self._noise(sensors.ULTRASONIC_NOISE_M, len(r))
                r[sensors.MOUNT_NAMES.index("front")] = min(r[sensors.MOUNT_NAMES.index("front")],
                                                            self._front_gap(car))
                for name, value in zip(sensors.MOUNT_NAMES, r, strict=True):
                    car.ranges[name].write(ultrasonic.encode(int(round(1000 * value))))
        self.t += self.dt

    def start(self) -> LoopbackWorld:
        def loop() -> None:
            next_t = time.monotonic()
            while not self._stop.is_set():
                self.step()
                next_t += self.dt
                self._stop.wait(max(0.0, next_t - time.monotonic()))

        self._thread = threading.Thread(target=loop, name="loopback-world", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def close(self) -> None:
        self.stop()
        for car in self.cars:
            car.close()
        shutil.rmtree(self._keys_dir, ignore_errors=True)

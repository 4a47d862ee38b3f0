"""Loopback devices for tests and benchmarks: the HIL world, played in a thread, for runtimes a test starts.

The same world (`hil_sim.world.World`: randomized cars, the world's own sensor imperfections, contacts) and
the same device emulators (`hil_sim.devices`: ptys, wire formats, rates, the Maestro's timeout) as
`marlcc-hil fleet`, without its processes, monitor and clocks: a test starts `Runtime`s (or
`marlcc-vehicle` processes) on the cars' configs itself. The runtime under test gets nothing but bytes on
its ptys, exactly as from real devices. Each fleet name the world configures gets a key per car and a roster
(`vehicle.keys.provision_fleet`) in a temporary folder that `close` removes, so the runtimes sign and
verify as real cars do.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import sensors
from marlcc.shared.model import TOY_CAR, VehicleParams
from marlcc.shared.track import Track, testbed
from marlcc.vehicle import config as car_config
from marlcc.vehicle.drivers import maestro
from marlcc.vehicle.hil_sim.devices import (
    ImuEmulator,
    MotorCalibration,
    MotorEmulator,
    PtyPort,
    UltrasonicEmulator,
)
from marlcc.vehicle.hil_sim.faults import Injector
from marlcc.vehicle.hil_sim.world import World, WorldConfig
from marlcc.vehicle.keys import provision_fleet


@dataclass
class LoopbackCar:
    """One car's handles: its id (1-based, as the configs name it), its device ports and what its Maestro got."""

    car_id: int
    index: int
    """The car's index in the world."""
    imu: PtyPort
    motor: PtyPort
    ranges: dict[str, PtyPort]
    motor_parser: maestro.MaestroParser
    """What parsed the Maestro's bytes (its frame and error counts)."""
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    """(world time, speed set-point, wheel angle) of every complete command pair received."""


class LoopbackWorld:
    """Cars on one track, each device on its own pty; `start` runs the world in a thread at `rate_hz`.

    `starts_s` are the cars' grid positions (what their configs say); the world places each car a few
    centimetres and degrees off its mark. `noise=False` gives the ideal world (`WorldConfig.ideal`).
    """

    def __init__(self, starts_s: list[float], track: Track | None = None, params: VehicleParams = TOY_CAR,
                 seed: int = 0, rate_hz: float = 100.0, noise: bool = True) -> None:
        self.track = track or testbed()
        n = len(starts_s)
        make = WorldConfig if noise else WorldConfig.ideal
        self.world = World(self.track, make(cars=n, seed=seed, params=params, grid_s=tuple(starts_s)))
        self.dt = 1.0 / rate_hz
        cal = car_config.CalibrationSection()
        calibration = MotorCalibration(maestro.Calibration(**cal.steering.__dict__),
                                       maestro.Calibration(**cal.throttle.__dict__))
        rng = np.random.default_rng(seed)

        def quiet(device: str, width: int) -> Injector:
            return Injector([], device, width, rng)

        self.cars: list[LoopbackCar] = []
        self._devices: list[tuple[ImuEmulator, UltrasonicEmulator, MotorEmulator]] = []
        for i in range(n):
            us = UltrasonicEmulator(self.world, i, {m: quiet(f"ultrasonic.{m}", 1) for m in sensors.MOUNT_NAMES},
                                    phase_s=i / (n * sensors.ULTRASONIC_RATE_HZ))
            imu = ImuEmulator(self.world, i, quiet("imu", 9), phase_s=i / (n * sensors.IMU_RATE_HZ))
            log: list[tuple[float, float, float]] = []
            motor = MotorEmulator(self.world, i, calibration, quiet("motor", 2),
                                  on_command=lambda t, v, a, log=log: log.append((t, v, a)))
            car = LoopbackCar(i + 1, i, imu.port, motor.port, us.ports, motor.parser, log)
            self.cars.append(car)
            self._devices.append((imu, us, motor))
        self.t = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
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
            "car": {"id": loop_car.car_id, "track": self.track.name,
                    "start_s_m": float(self.world.grid_s[loop_car.index])},
            "devices": {"imu": loop_car.imu.path, "motor": loop_car.motor.path,
                        "ultrasonic": {m: d.path for m, d in loop_car.ranges.items()}, "reconnect_s": 0.1},
        }
        for name, values in sections.items():
            data[name] = {**data.get(name, {}), **values}
        fleet = data["car"].get("fleet", car_config.CarSection.fleet)
        data["security"] = {**self.security(fleet, loop_car.car_id), **data.get("security", {})}
        return car_config.from_dict(data)

    def step(self) -> None:
        """One world step: the Maestros' bytes act, the world moves, the sensors send what is due."""
        t = self.t + self.dt
        for _, _, motor in self._devices:
            motor.poll(t)
        self.world.step(self.dt, time.time())
        for imu, us, _ in self._devices:
            imu.poll(t)
            us.poll(t)
        self.t = t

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
            for port in (car.imu, car.motor, *car.ranges.values()):
                port.close()
        shutil.rmtree(self._keys_dir, ignore_errors=True)

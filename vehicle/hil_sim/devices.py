"""Device emulators on pseudo-terminals: each speaks exactly its driver's wire format, at its own rate.

One `PtyPort` per device: the master end stays here, the slave path goes into the car's config and the
runtime opens it like a USB serial adapter. The slave is put in raw mode (no echo, no newline
translation) and kept open here for the whole run, so the pty never hangs up while the runtime
(re)opens it. A pty ignores baud rate, so every emulator paces its own frames: ultrasonic frames at
10 Hz, IMU packets at 100 Hz, each frame written whole at its time. Bytes the runtime leaves unread
for longer than `BACKLOG_S` are flushed, like a UART overrun, so a runtime that opens a port late
never reads a stale backlog.

Emulators are driven by `poll(now)` from the fleet loop (one thread, no sleeps here) and read the
world's sensors; the motor controller writes the world's commands. Faults act through
`faults.Injector`: on the values (stuck, wrong, delayed), on whether a frame goes out (off, slow,
intermittent) and on the bytes (garbage).
"""

from __future__ import annotations

import fcntl
import os
import struct
import termios
import tty
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marlcc.shared import sensors
from marlcc.vehicle.drivers import imu as imu_wire
from marlcc.vehicle.drivers import maestro, relay
from marlcc.vehicle.drivers import ultrasonic as us_wire
from marlcc.vehicle.hil_sim.faults import Injector
from marlcc.vehicle.hil_sim.world import World

BACKLOG_S = 1.0
"""Unread device output older than this is dropped (a UART with nobody reading loses its bytes). Linux's tty
line discipline buffers 4096 bytes, 1.2 s of the IMU's 3,300 bytes/s, so a runtime that reads late by up to
about a second loses nothing on a real car; 0.25 s here made a busy host's cars lose IMU frames a real car keeps."""
MAESTRO_TIMEOUT_S = 0.5
"""The Maestro's serial timeout setting: no valid command for this long -> the throttle goes home (neutral) and
the steering holds its last target (its channel's home mode set to Ignore, README: a car in a loop whose wheels
went straight on a lost link drove into the outer wall)."""
_BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop


class PtyPort:
    """One emulated serial port. `path` is what the runtime opens; reads and writes never block."""

    def __init__(self, label: str, backlog_bytes: int = 4096) -> None:
        self.label = label
        self.backlog_bytes = backlog_bytes
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.bytes_written = 0
        """Bytes handed to the runtime's side."""
        self.bytes_dropped = 0
        """Bytes lost: flushed as an unread backlog or refused by a full pty buffer."""
        self.closed = False
        """Unplugged: both ends closed, the path gone; writes are lost and reads give nothing."""

    def unread(self) -> int:
        """Bytes written here that the runtime has not read yet."""
        raw = fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0")
        return struct.unpack("i", raw)[0]

    def write(self, data: bytes) -> None:
        if self.closed:
            self.bytes_dropped += len(data)
            return
        backlog = self.unread()
        if backlog + len(data) > self.backlog_bytes:
            termios.tcflush(self._slave, termios.TCIFLUSH)
            self.bytes_dropped += backlog
        try:
            sent = os.write(self.master, data)
        except BlockingIOError:
            sent = 0
        self.bytes_written += sent
        self.bytes_dropped += len(data) - sent

    def read(self) -> bytes:
        """What the runtime wrote since the last call (empty if nothing)."""
        if self.closed:
            return b""
        chunks = []
        while True:
            try:
                chunk = os.read(self.master, 4096)
            except (BlockingIOError, InterruptedError):
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def close(self) -> None:
        """Unplug the device (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


def check_bandwidth(label: str, frame_bytes: int, rate_hz: float, baud: int) -> None:
    """Refuse a device configuration a real UART at `baud` could not carry."""
    needed = frame_bytes * rate_hz * _BITS_PER_BYTE
    if needed > baud:
        raise ValueError(f"{label}: {frame_bytes} bytes at {rate_hz} Hz need {needed:.0f} baud, more than {baud}")


class Periodic:
    """When a free-running device's next frame is due (a fixed period from a phase; never bursts to catch up)."""

    def __init__(self, period_s: float, phase_s: float) -> None:
        self.period_s = period_s
        self.next_s = phase_s

    def due(self, now: float) -> bool:
        if now < self.next_s:
            return False
        self.next_s += self.period_s
        if self.next_s <= now:  # the loop fell behind: skip missed frames, as a device would not queue them
            self.next_s = now + self.period_s
        return True


class UltrasonicEmulator:
    """The five A02YYUW range finders of one car, one pty each, ray-cast from the world at 10 Hz."""

    def __init__(self, world: World, car: int, injectors: dict[str, Injector], phase_s: float = 0.0,
                 mounts: tuple[sensors.Mount, ...] = sensors.MOUNTS) -> None:
        check_bandwidth(f"car {car} ultrasonic", us_wire.FRAME_LEN, sensors.ULTRASONIC_RATE_HZ, us_wire.BAUD)
        self.world, self.car, self.mounts = world, car, mounts
        backlog = max(2 * us_wire.FRAME_LEN, int(BACKLOG_S * sensors.ULTRASONIC_RATE_HZ) * us_wire.FRAME_LEN)
        self.ports = {m.name: PtyPort(f"car{car}.ultrasonic.{m.name}", backlog) for m in mounts}
        self.injectors = injectors
        self.clock = Periodic(1.0 / sensors.ULTRASONIC_RATE_HZ, phase_s)
        self.frames_sent = 0

    def poll(self, now: float) -> None:
        if not self.clock.due(now):
            return
        ranges = self.world.ranges(self.car, self.mounts)
        for mount, value in zip(self.mounts, ranges, strict=True):
            if np.isnan(value):  # dropout: the sensor sends nothing this cycle
                continue
            out = self.injectors[mount.name].transform(now, np.array([value]))
            if out is None:
                continue
            metres = float(np.clip(out[0], 0.0, 65.535))
            frame = self.injectors[mount.name].corrupt(now, us_wire.encode(round(metres * 1000.0)))
            self.ports[mount.name].write(frame)
            self.frames_sent += 1


class ImuEmulator:
    """The WitMotion IMU of one car: acceleration, angular rate and angle packets at 100 Hz."""

    def __init__(self, world: World, car: int, injector: Injector, phase_s: float = 0.0) -> None:
        check_bandwidth(f"car {car} imu", 3 * imu_wire.PACKET_LEN, sensors.IMU_RATE_HZ, imu_wire.BAUD)
        self.world, self.car, self.injector = world, car, injector
        backlog = max(6 * imu_wire.PACKET_LEN, int(BACKLOG_S * sensors.IMU_RATE_HZ) * 3 * imu_wire.PACKET_LEN)
        self.port = PtyPort(f"car{car}.imu", backlog)
        self.clock = Periodic(1.0 / sensors.IMU_RATE_HZ, phase_s)
        self.packets_sent = 0

    def poll(self, now: float) -> None:
        if not self.clock.due(now):
            return
        reading = self.world.imu(self.car)
        values = np.concatenate([reading.accel_mps2, reading.gyro_radps, reading.angles_rad])
        out = self.injector.transform(now, values)
        if out is None:
            return
        data = b"".join(
            imu_wire.encode(kind, tuple(float(v) for v in out[3 * i : 3 * i + 3]))
            for i, kind in enumerate((imu_wire.TYPE_ACCEL, imu_wire.TYPE_GYRO, imu_wire.TYPE_ANGLES))
        )
        self.port.write(self.injector.corrupt(now, data))
        self.packets_sent += 3


@dataclass(frozen=True)
class MotorCalibration:
    """How the emulated car turns Maestro pulses into motion: the car's own calibration (from its config)."""

    steering: maestro.Calibration
    """Front-wheel angle (rad, left +) <-> pulse."""
    throttle: maestro.Calibration
    """ESC speed set-point (m/s) <-> pulse."""


class MotorEmulator:
    """The Maestro of one car: parses Set Target commands; the ESC and servo outputs drive the world.

    The pulses are converted with the car's calibration into a speed set-point and a steering angle
    (the world applies them through the actuator lag). With no valid command for `timeout_s` the
    throttle goes home (neutral) and the steering holds (home mode Ignore), as the real controller's serial
    timeout does. Faults act on the bytes
    (garbage, intermittent: the line drops out) and on the outputs (stuck, wrong, slow, delayed, off).
    """

    def __init__(self, world: World, car: int, calibration: MotorCalibration, injector: Injector,
                 timeout_s: float = MAESTRO_TIMEOUT_S,
                 on_command: Callable[[float, float, float], None] | None = None) -> None:
        self.world, self.car, self.calibration, self.injector = world, car, calibration, injector
        self.on_command = on_command
        """Called with (time, speed set-point, steering angle) whenever a throttle target completes a command."""
        self.timeout_s = timeout_s
        self.port = PtyPort(f"car{car}.motor")
        self.parser = maestro.MaestroParser()
        self.commanded = np.zeros(2)
        """[speed set-point m/s, steering rad] the last valid commands ask for."""
        self.output = np.zeros(2)
        """What the controller outputs now (after faults and the timeout)."""
        self.last_command_s: float | None = None
        self.last_bytes_s: float | None = None
        """World time of the latest bytes from the car, before any fault (lockstep: the car's loop is ticking)."""
        self.commands = 0
        self.unknown_channel = 0
        self.timeouts = 0
        """Times the serial timeout sent the outputs home."""
        self.position_answers = 0
        """Get Position requests answered."""
        self._timed_out = True
        self._fresh = False

    def poll(self, now: float) -> None:
        data = self.port.read()
        if data:
            self.last_bytes_s = now
        if data and not self.injector.outage(now):
            for channel, target in self.parser.feed(self.injector.corrupt(now, data)):
                self._apply(now, channel, target)
        self._update_output(now)
        self._answer(now)
        self.world.set_command(self.car, self.output[0], self.output[1])

    def _answer(self, now: float) -> None:
        """Get Position: the pulse each requested channel outputs now (a dead controller answers nothing)."""
        requests, self.parser.position_requests = self.parser.position_requests, []
        if not requests or "off" in self.injector.active(now):
            return
        cal = self.calibration
        pulses = {cal.steering.channel: cal.steering.pulse_us(self.output[1]),
                  cal.throttle.channel: cal.throttle.pulse_us(self.output[0])}
        self.port.write(b"".join(maestro.encode_position(round(4.0 * pulses.get(ch, 0.0))) for ch in requests))
        self.position_answers += len(requests)

    def _apply(self, now: float, channel: int, target_quarter_us: int) -> None:
        cal = self.calibration
        for index, c in enumerate((cal.throttle, cal.steering)):
            if channel == c.channel:
                self.commanded[index] = c.target_value(target_quarter_us)
                self.last_command_s = now
                self._fresh = True
                self.commands += 1
                if c is cal.throttle and self.on_command is not None:  # the runtime writes steering, then throttle
                    self.on_command(now, float(self.commanded[0]), float(self.commanded[1]))
                return
        self.unknown_channel += 1

    def _update_output(self, now: float) -> None:
        timed_out = self.last_command_s is None or now - self.last_command_s > self.timeout_s
        if timed_out and not self._timed_out and self.last_command_s is not None:
            self.timeouts += 1
        self._timed_out = timed_out
        active = self.injector.active(now)
        if "off" in active:
            self.output = np.zeros(2)
            return
        if timed_out:
            self.output = np.array([0.0, self.output[1]])
            return
        if "stuck" in active:  # the outputs freeze where they were at the onset
            return
        if not self._fresh and "delayed" not in active:  # nothing new: hold (a delay replays the past every tick)
            return
        self._fresh = False
        out = self.injector.transform(now, self.commanded.copy())
        if out is not None:  # None: a slow or intermittent controller holds its last output
            self.output = np.array([max(0.0, out[0]), out[1]])


class RelayEmulator:
    """The e-stop relay module of one car (`vehicle.drivers.relay`): parses its frames and powers the car's ESC
    (`World.set_power`). It starts open, as the module does at power-up: the car moves only once its runtime
    has switched the ESC on."""

    def __init__(self, world: World, car: int) -> None:
        self.world, self.car = world, car
        self.port = PtyPort(f"car{car}.relay")
        self.parser = relay.RelayParser()
        self.switches = 0
        """Frames that changed the state."""
        self.cut_s: float | None = None
        """World time the power was last cut after having been on (None: never)."""
        world.set_power(car, False)

    def poll(self, now: float) -> None:
        data = self.port.read()
        for number, on in self.parser.feed(data) if data else ():
            if number != relay.RELAY or on == bool(self.world.powered[self.car]):
                continue
            self.switches += 1
            if not on:
                self.cut_s = now
            self.world.set_power(self.car, on)

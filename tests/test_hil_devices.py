"""Device emulators on real ptys, read and written with the drivers' own parsers and encoders."""

import os
import time

import numpy as np
import pytest

from marlcc.shared import sensors
from marlcc.shared import track as tracks
from marlcc.vehicle.drivers import imu as imu_wire
from marlcc.vehicle.drivers import maestro
from marlcc.vehicle.drivers.imu import ImuParser
from marlcc.vehicle.drivers.ultrasonic import UltrasonicParser
from marlcc.vehicle.hil_sim import faults as F
from marlcc.vehicle.hil_sim.devices import (
    ImuEmulator,
    MotorCalibration,
    MotorEmulator,
    Periodic,
    PtyPort,
    RelayEmulator,
    UltrasonicEmulator,
    check_bandwidth,
)
from marlcc.vehicle.hil_sim.world import World, WorldConfig

CAL = MotorCalibration(steering=maestro.Calibration(0, 1500.0, -1000.0), throttle=maestro.Calibration(1, 1500.0, 200.0))


def no_faults(device: str, width: int, *specs: str) -> F.Injector:
    faults = [F.parse_spec(s) for s in specs]
    inj = F.Injector([f for f in faults if f.applies_to(0, device)], device, width, np.random.default_rng(1))
    inj.origin_s = 0.0
    return inj


def open_slave(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    return fd


def read_all(fd: int) -> bytes:
    out = b""
    while True:
        try:
            chunk = os.read(fd, 4096)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


@pytest.fixture
def world():
    w = World(tracks.testbed(), WorldConfig(cars=2, seed=2, range_dropout=0.0))
    yield w


def test_pty_round_trip_is_raw_bytes():
    port = PtyPort("t")
    fd = open_slave(port.path)
    try:
        data = bytes(range(256))  # every byte value, including \r \n and control characters
        port.write(data)
        assert read_all(fd) == data
        os.write(fd, b"\x84\x00\x0d\x0a")
        assert port.read() == b"\x84\x00\x0d\x0a"
    finally:
        os.close(fd)
        port.close()


def test_unread_backlog_is_flushed_like_a_uart_overrun():
    port = PtyPort("t", backlog_bytes=40)
    fd = open_slave(port.path)
    try:
        for i in range(100):  # paced: the pty moves bytes to the reader's side asynchronously
            port.write(bytes([i]) * 4)
            time.sleep(0.002)
        assert port.unread() <= 40
        assert port.bytes_dropped >= 400 - 40
        assert read_all(fd)[-4:] == bytes([99]) * 4  # the newest frame survives
    finally:
        os.close(fd)
        port.close()


def test_periodic_paces_and_skips_missed_frames():
    clock = Periodic(0.1, 0.05)
    due = [t for t in np.arange(0.0, 1.0, 0.005) if clock.due(t)]
    assert len(due) == 10 and due[0] == pytest.approx(0.05)
    assert clock.due(5.0) and not clock.due(5.01)


def test_bandwidth_check_refuses_an_impossible_device():
    check_bandwidth("us", 4, 10.0, 9600)
    with pytest.raises(ValueError, match="need 4400 baud"):
        check_bandwidth("us", 4, 110.0, 4000)


def test_ultrasonic_frames_decode_to_the_world_ranges(world):
    inj = {m: no_faults(f"ultrasonic.{m}", 1) for m in sensors.MOUNT_NAMES}
    emu = UltrasonicEmulator(world, 0, inj)
    fds = {m: open_slave(p.path) for m, p in emu.ports.items()}
    received = {m: b"" for m in fds}
    try:
        for t in np.arange(0.0, 1.0, 0.005):  # one emulated second, read as the runtime would
            emu.poll(float(t))
            for m, fd in fds.items():
                received[m] += read_all(fd)
        expect = World(world.track, WorldConfig(cars=2, seed=2, range_noise_m=0.0)).ranges(0)
        for i, m in enumerate(sensors.MOUNT_NAMES):
            mm = UltrasonicParser().feed(received[m])
            assert len(mm) == 10  # 10 Hz
            assert np.median(mm) / 1000.0 == pytest.approx(expect[i], abs=0.02)
    finally:
        for fd in fds.values():
            os.close(fd)
        for p in emu.ports.values():
            p.close()


def test_imu_packets_at_100_hz_with_gravity(world):
    emu = ImuEmulator(world, 1, no_faults("imu", 9))
    fd = open_slave(emu.port.path)
    data = b""
    try:
        for t in np.arange(0.0, 1.0, 0.005):
            emu.poll(float(t))
            data += read_all(fd)
        packets = ImuParser().feed(data)
        kinds = [p.kind for p in packets]
        assert kinds.count(imu_wire.TYPE_ACCEL) == kinds.count(imu_wire.TYPE_GYRO) == 100
        az = np.mean([p.values[2] for p in packets if p.kind == imu_wire.TYPE_ACCEL])
        assert az == pytest.approx(9.81 * world.imu_scale[1, 0, 2], abs=0.1)  # the part's scale error
    finally:
        os.close(fd)
        emu.port.close()


def test_stuck_imu_keeps_sending_frozen_valid_packets(world):
    emu = ImuEmulator(world, 0, no_faults("imu", 9, "0.imu=stuck@0.5"))
    fd = open_slave(emu.port.path)
    data = b""
    try:
        for t in np.arange(0.0, 1.0, 0.005):
            emu.poll(float(t))
            data += read_all(fd)
        packets = ImuParser().feed(data)
        gyro = [p.values for p in packets if p.kind == imu_wire.TYPE_GYRO]
        assert len(gyro) == 100
        assert len(set(gyro[55:])) == 1 and len(set(gyro[:50])) > 10
    finally:
        os.close(fd)
        emu.port.close()


def test_motor_commands_drive_the_world_and_time_out_to_neutral(world):
    emu = MotorEmulator(world, 0, CAL, no_faults("motor", 2), timeout_s=0.5)
    fd = open_slave(emu.port.path)
    try:
        os.write(fd, CAL.throttle.command(1.2) + CAL.steering.command(0.1))
        emu.poll(0.0)
        assert emu.output == pytest.approx([1.2, 0.1], abs=0.002)
        kappa = np.tan(0.1) / world.params.wheelbase_m[0]
        assert world.command[0] == pytest.approx([1.2, kappa], rel=0.02)
        emu.poll(0.4)
        assert emu.output[0] == pytest.approx(1.2, abs=0.002)
        emu.poll(0.6)  # no command for 0.6 s > the Maestro's serial timeout: throttle home, steering held
        assert emu.output == pytest.approx([0.0, 0.1], abs=0.002) and emu.timeouts == 1
        assert world.command[0] == pytest.approx([0.0, kappa], rel=0.02)
    finally:
        os.close(fd)
        emu.port.close()


def test_motor_off_is_neutral_and_stuck_holds(world):
    emu = MotorEmulator(world, 0, CAL, no_faults("motor", 2, "0.motor=stuck@1-2", "0.motor=off@3"))
    fd = open_slave(emu.port.path)
    try:
        for t, speed in ((0.5, 1.0), (1.5, 2.0), (2.5, 0.6), (3.2, 1.0)):
            os.write(fd, CAL.throttle.command(speed))
            emu.poll(t)
            if t == 1.5:
                assert emu.output[0] == pytest.approx(1.0, abs=0.01)
            if t == 2.5:
                assert emu.output[0] == pytest.approx(0.6, abs=0.01)
        assert list(emu.output) == [0.0, 0.0]
    finally:
        os.close(fd)
        emu.port.close()


def test_slow_motor_applies_one_command_update_in_k_and_delayed_replays_late(world):
    emu = MotorEmulator(world, 0, CAL, no_faults("motor", 2, "0.motor=slow:5@0-10", "0.motor=delayed:0.3@10"))
    fd = open_slave(emu.port.path)
    try:
        applied = []
        for i in range(10):  # 20 Hz commands, 200 Hz polls
            os.write(fd, CAL.throttle.command(0.1 * (i + 1)))
            for k in range(10):
                emu.poll(0.05 * i + 0.005 * k)
            applied.append(round(float(emu.output[0]), 2))
        assert applied == [0.1] * 5 + [0.6] * 5
        t = 10.0

        def play(until: float) -> float:
            nonlocal t
            while t < until - 1e-9:
                emu.poll(t)
                t += 0.005
            return round(float(emu.output[0]), 2)

        os.write(fd, CAL.throttle.command(1.5))
        assert play(10.2) == 1.0  # 0.3 s behind: still what was commanded before 10.0
        assert play(10.35) == 1.5
        os.write(fd, CAL.throttle.command(2.0))
        assert play(10.6) == 1.5
        assert play(10.7) == 2.0
    finally:
        os.close(fd)
        emu.port.close()


def test_the_relay_module_powers_the_esc_only_when_told_and_a_cut_car_coasts_with_its_wheels_held(world):
    from marlcc.vehicle.drivers import relay

    emu = RelayEmulator(world, 0)
    motor = MotorEmulator(world, 0, CAL, no_faults("motor", 2))
    fd, cmd = open_slave(emu.port.path), open_slave(motor.port.path)
    try:
        assert not world.powered[0] and world.powered[1]  # the module starts open; car 1 has no relay here
        os.write(cmd, CAL.throttle.command(1.0) + CAL.steering.command(0.1))
        motor.poll(0.0)
        assert world.command[0, 0] == 0.0  # an unpowered ESC ignores the Maestro
        os.write(fd, b"\x00\xa0\x01\x01\x00" + relay.encode(True))  # noise, a bad checksum, then "on"
        emu.poll(0.0)
        assert world.powered[0] and emu.switches == 1 and emu.parser.stats.checksum_errors == 1
        os.write(cmd, CAL.throttle.command(0.4) + CAL.steering.command(0.0))
        motor.poll(0.0)
        for _ in range(200):
            world.step(0.005)
        assert world.x[0, 3] == pytest.approx(0.4, abs=0.02) and not world.collisions
        kappa = world.applied[0, 1]
        os.write(fd, relay.encode(False))
        emu.poll(2.0)
        os.write(cmd, CAL.throttle.command(1.0) + CAL.steering.command(-0.3))  # the stuck Maestro keeps driving
        motor.poll(2.0)
        v = [world.x[0, 3]]
        for _ in range(40):  # 0.2 s
            world.step(0.005)
            v.append(world.x[0, 3])
        decel = (v[0] - v[-1]) / (0.005 * (len(v) - 1))
        assert decel == pytest.approx(world.config.coast_decel_mps2, rel=0.15)
        assert world.applied[0, 1] == pytest.approx(kappa) and emu.cut_s == 2.0
        for _ in range(200):
            world.step(0.005)
        assert world.x[0, 3] == 0.0 and not world.collisions
        assert world.imu(0).accel_mps2[0] == pytest.approx(0.0, abs=0.1)  # standing: no deceleration on the IMU
    finally:
        os.close(fd)
        os.close(cmd)
        emu.port.close()
        motor.port.close()


def test_the_maestro_answers_get_position_with_what_it_outputs_and_a_stuck_one_with_what_it_holds(world):
    emu = MotorEmulator(world, 0, CAL, no_faults("motor", 2, "0.motor=stuck@1", "0.motor=off@3"))
    fd = open_slave(emu.port.path)
    ask = maestro.encode_get_position(CAL.steering.channel) + maestro.encode_get_position(CAL.throttle.channel)
    try:
        answers = []
        for t, speed in ((0.5, 1.0), (1.5, 2.0), (3.5, 0.5)):
            read_all(fd)
            os.write(fd, CAL.steering.command(0.1) + CAL.throttle.command(speed) + ask)
            emu.poll(t)
            answers.append(maestro.decode_positions(read_all(fd)))
        assert answers[0] == [CAL.steering.target(0.1), CAL.throttle.target(1.0)]
        assert answers[1] == answers[0]  # stuck: it answers the outputs it holds, not the new target
        assert answers[2] == [] and emu.position_answers == 4  # off: a dead controller answers nothing
    finally:
        os.close(fd)
        emu.port.close()

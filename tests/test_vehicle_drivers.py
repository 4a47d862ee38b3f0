"""The pyserial device classes on ptys: arrival stamps, resync and checksum counts, reconnect after unplugging."""

import os
import time

import pytest

from marlcc.vehicle.drivers import imu, maestro, ultrasonic
from marlcc.vehicle.hil_sim.devices import PtyPort

pytestmark = pytest.mark.timeout(60)


def wait_items(port, count: int, timeout_s: float = 3.0) -> list:
    items, deadline = [], time.monotonic() + timeout_s
    while len(items) < count and time.monotonic() < deadline:
        items += port.drain()
        time.sleep(0.01)
    return items


def test_ultrasonic_port_parses_split_frames_and_counts_bad_checksums():
    dev = PtyPort("test")
    port = ultrasonic.UltrasonicPort(dev.path, reconnect_s=0.05).start()
    try:
        time.sleep(0.2)
        stream = b"\x12\x34" + ultrasonic.encode(1000) + bytes([0xFF, 0x01, 0x00, 0x01]) + ultrasonic.encode(250)
        t_before = time.monotonic()
        for i in range(0, len(stream), 3):  # split across writes
            dev.write(stream[i:i + 3])
            time.sleep(0.01)
        items = wait_items(port, 2)
        assert [mm for _, mm in items] == [1000, 250]
        assert all(t >= t_before for t, _ in items)  # stamped on arrival, on the monotonic clock
        h = port.health()
        assert h.connected and h.frames == 2 and h.checksum_errors >= 1 and h.bytes_skipped >= 2
    finally:
        port.stop()
        dev.close()


def test_imu_port_reconnects_when_the_port_comes_back(tmp_path):
    # The config names a stable path (as udev gives a real car); unplugging removes its device.
    link = tmp_path / "imu"
    first = PtyPort("test")
    os.symlink(first.path, link)
    port = imu.ImuPort(str(link), reconnect_s=0.05).start()
    second = None
    try:
        time.sleep(0.2)
        first.write(imu.encode(imu.TYPE_GYRO, (0.0, 0.0, 0.5)))
        (item,) = [p for _, p in wait_items(port, 1)]
        assert item.values[2] == pytest.approx(0.5, abs=1e-3)
        first.close()  # unplugged
        deadline = time.monotonic() + 3.0
        while port.health().reconnects == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert port.health().reconnects == 1 and not port.connected
        second = PtyPort("test")  # plugged back in: a new device behind the same path
        os.unlink(link)
        os.symlink(second.path, link)
        deadline = time.monotonic() + 3.0
        while not port.connected and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.1)
        second.write(imu.encode(imu.TYPE_GYRO, (0.0, 0.0, -0.25)))
        (item,) = [p for _, p in wait_items(port, 1)]
        assert item.values[2] == pytest.approx(-0.25, abs=1e-3)
    finally:
        port.stop()
        first.close()
        if second is not None:
            second.close()


def test_maestro_port_writes_calibrated_targets_and_survives_a_missing_port(tmp_path):
    steering = maestro.Calibration(0, 1500.0, -1000.0)
    throttle = maestro.Calibration(1, 1500.0, 200.0)
    dev = PtyPort("test")
    port = maestro.MaestroPort(dev.path, steering, throttle, reconnect_s=0.5)
    try:
        assert port.command(0.1, 1.0, now=0.0)
        time.sleep(0.05)
        parser = maestro.MaestroParser()
        assert parser.feed(dev.read()) == [(0, 4 * 1400), (1, 4 * 1700)]
        assert port.neutral(now=0.1)
        time.sleep(0.05)
        assert parser.feed(dev.read()) == [(0, 4 * 1500), (1, 4 * 1500)]
    finally:
        port.close()
        dev.close()
    gone = maestro.MaestroPort(str(tmp_path / "none"), steering, throttle, reconnect_s=0.5)
    assert not gone.command(0.0, 0.0, now=0.0) and not gone.command(0.0, 0.0, now=0.1)
    assert gone.write_errors == 2 and not gone.connected


def test_relay_frames_round_trip_and_bad_bytes_are_counted():
    from marlcc.vehicle.drivers import relay

    assert relay.encode(True) == bytes([0xA0, 0x01, 0x01, 0xA2]) and relay.encode(False) == bytes([0xA0, 1, 0, 0xA1])
    parser = relay.RelayParser()
    stream = b"\x55" + relay.encode(True) + bytes([0xA0, 1, 1, 0x00]) + relay.encode(False, 2)
    assert parser.feed(stream[:3]) == []  # a frame split across reads waits for its end
    assert parser.feed(stream[3:]) == [(1, True), (2, False)]
    assert parser.stats.frames == 2 and parser.stats.bytes_skipped >= 1 and parser.stats.checksum_errors == 1
    with pytest.raises(ValueError):
        relay.encode(True, 9)


def test_maestro_position_readback_round_trips_and_a_partial_or_lost_answer_does_not_shift_the_next():
    from marlcc.vehicle.drivers import maestro

    parser = maestro.MaestroParser()
    cal = maestro.Calibration(1, 1500.0, 200.0)
    stream = cal.command(0.8) + maestro.encode_get_position(0) + maestro.encode_get_position(1)
    assert parser.feed(stream[:5]) == [(1, cal.target(0.8))] and parser.position_requests == []
    assert parser.feed(stream[5:]) == [] and parser.position_requests == [0, 1]
    assert maestro.decode_positions(maestro.encode_position(6000) + maestro.encode_position(6640) + b"\x01") == \
        [6000, 6640]

    class Port(maestro.MaestroPort):
        def __init__(self, chunks):
            super().__init__("/dev/null", maestro.Calibration(0, 1500.0, -1000.0), cal)
            self.chunks = list(chunks)

        def read_available(self):
            return self.chunks.pop(0)

    a, b = maestro.encode_position(6000) + maestro.encode_position(6400), maestro.encode_position(5000) * 2
    port = Port([a[:3], a[3:] + b, b"", a[:1], b"", a])
    assert port.read_positions() is None  # 3 of 4 bytes: waits for the rest
    assert port.read_positions() == [5000, 5000]  # two whole answers waiting: the newer one
    assert port.read_positions() is None  # nothing new
    assert port.read_positions() is None and port.read_positions() is None  # a lost byte is dropped, not kept
    assert port.read_positions() == [6000, 6400]

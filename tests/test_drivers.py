"""Wire formats, tested on byte vectors written by hand from the datasheets (not from the encoders)."""

import math

import pytest

from marlcc.vehicle.drivers import imu, maestro, ultrasonic


def test_ultrasonic_frames_from_the_datasheet():
    # 1234 mm = 0x04D2: FF 04 D2 SUM=(FF+04+D2)&FF = 0xD5
    parser = ultrasonic.UltrasonicParser()
    assert parser.feed(bytes([0xFF, 0x04, 0xD2, 0xD5])) == [1234]
    assert ultrasonic.encode(1234) == bytes([0xFF, 0x04, 0xD2, 0xD5])


def test_ultrasonic_split_frames_garbage_and_bad_checksums():
    parser = ultrasonic.UltrasonicParser()
    stream = bytes([0x12, 0x34]) + bytes([0xFF, 0x00, 0x64, 0x63])  # garbage, then 100 mm
    stream += bytes([0xFF, 0x01, 0x00, 0x00])  # 256 mm: (0xFF + 0x01 + 0x00) & 0xFF wraps to 0x00
    out = []
    for b in stream:  # one byte at a time: frames split across reads
        out += parser.feed(bytes([b]))
    assert out == [100, 256]
    parser = ultrasonic.UltrasonicParser()
    assert parser.feed(bytes([0xFF, 0x01, 0x00, 0x01, 0xFF, 0x00, 0x64, 0x63])) == [100]
    assert parser.stats.checksum_errors == 1 and parser.stats.frames == 1


def test_imu_packets_from_the_datasheet():
    # Acceleration packet: ax = 0x0800 (2048 -> 1 g), ay = 0, az = 0xF800 (-2048 -> -1 g), T = 2500 (25.00 C)
    body = bytes([0x55, 0x51, 0x00, 0x08, 0x00, 0x00, 0x00, 0xF8, 0xC4, 0x09])
    packet = body + bytes([sum(body) & 0xFF])
    (p,) = imu.ImuParser().feed(packet)
    assert p.kind == imu.TYPE_ACCEL and p.extra == 2500
    assert p.values[0] == pytest.approx(imu.GRAVITY) and p.values[2] == pytest.approx(-imu.GRAVITY)
    # Angular rate: wz = 0x0400 = 1024 -> 62.5 deg/s
    body = bytes([0x55, 0x52, 0, 0, 0, 0, 0x00, 0x04, 0, 0])
    (p,) = imu.ImuParser().feed(body + bytes([sum(body) & 0xFF]))
    assert p.values[2] == pytest.approx(math.radians(62.5))
    # Angles: yaw = 0x4000 = 16384 -> 90 deg
    body = bytes([0x55, 0x53, 0, 0, 0, 0, 0x00, 0x40, 0, 0])
    (p,) = imu.ImuParser().feed(body + bytes([sum(body) & 0xFF]))
    assert p.values[2] == pytest.approx(math.pi / 2)


def test_imu_resynchronises_after_garbage_and_bad_checksum():
    good = imu.encode(imu.TYPE_GYRO, (0.0, 0.0, 0.5))
    bad = bytearray(imu.encode(imu.TYPE_ACCEL, (1.0, 2.0, 9.8)))
    bad[10] ^= 0xFF
    parser = imu.ImuParser()
    stream = b"\x55\x55\x00garbage" + bytes(bad) + good[:5]
    assert parser.feed(stream) == []
    (p,) = parser.feed(good[5:])
    assert p.kind == imu.TYPE_GYRO and p.values[2] == pytest.approx(0.5, abs=2e-3)
    assert parser.stats.checksum_errors >= 1 and parser.stats.bytes_skipped > 0


def test_imu_unknown_type_is_rejected():
    body = bytes([0x55, 0x59, 0, 0, 0, 0, 0, 0, 0, 0])
    parser = imu.ImuParser()
    assert parser.feed(body + bytes([sum(body) & 0xFF])) == []
    assert parser.stats.checksum_errors == 1


def test_maestro_set_target_from_the_manual():
    # Manual example: channel 2 to 1500 us = 6000 quarter-us = 0x1770 -> 84 02 70 2E
    assert maestro.encode_set_target(2, 6000) == bytes([0x84, 0x02, 0x70, 0x2E])
    parser = maestro.MaestroParser()
    assert parser.feed(bytes([0x00, 0x84, 0x02, 0x70])) == []
    assert parser.feed(bytes([0x2E])) == [(2, 6000)]
    assert parser.stats.bytes_skipped == 1
    assert parser.feed(bytes([0x84, 0x01, 0x84, 0x00, 0x70, 0x2E])) == [(0, 6000)]
    assert parser.stats.checksum_errors == 1


def test_maestro_calibration_limits_and_inverse():
    cal = maestro.Calibration(channel=0, neutral_us=1500, us_per_unit=-800, min_us=1100, max_us=1900)
    assert cal.pulse_us(0.0) == 1500 and cal.pulse_us(10) == 1100 and cal.pulse_us(-10) == 1900
    assert cal.value(cal.pulse_us(0.2)) == pytest.approx(0.2)
    assert cal.command(0.0) == maestro.encode_set_target(0, 6000)
    assert cal.target_value(4 * 1340) == pytest.approx(0.2) and cal.target_value(4 * 1000) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="neutral"):
        maestro.Calibration(channel=1, neutral_us=900, us_per_unit=100)

"""IMU, WitMotion-style serial protocol (e.g. WT901/JY901 at 115200 8N1).

Each packet is 11 bytes: 0x55, type, 8 data bytes (4 x int16 little endian), checksum = sum of
the first 10 bytes & 0xFF. Types and scales (datasheet):
    0x51 acceleration   ax, ay, az  raw / 32768 * 16 g;         4th word temperature raw / 100 degC
    0x52 angular rate   wx, wy, wz  raw / 32768 * 2000 deg/s;   4th word temperature/voltage (ignored)
    0x53 angles         roll, pitch, yaw  raw / 32768 * 180 deg; 4th word version (ignored)
Returned values are SI: m/s^2, rad/s, rad, in the sensor's axes (mounted x forward, y left, z up).
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass

from marlcc.vehicle.drivers.framing import FrameBuffer
from marlcc.vehicle.drivers.serial_port import Clock, SerialReader

BAUD = 115200
HEADER = 0x55
PACKET_LEN = 11
TYPE_ACCEL = 0x51
TYPE_GYRO = 0x52
TYPE_ANGLES = 0x53
GRAVITY = 9.80665
_SCALE = {
    TYPE_ACCEL: 16.0 * GRAVITY / 32768.0,
    TYPE_GYRO: math.radians(2000.0) / 32768.0,
    TYPE_ANGLES: math.pi / 32768.0,
}
_WORDS = struct.Struct("<4h")


@dataclass(frozen=True)
class ImuPacket:
    kind: int
    """TYPE_ACCEL, TYPE_GYRO or TYPE_ANGLES."""
    values: tuple[float, float, float]
    """SI: m/s^2, rad/s or rad about x, y, z."""
    extra: int
    """The 4th raw word (temperature, voltage or version, by type)."""


def checksum(body: bytes) -> int:
    return sum(body[:10]) & 0xFF


def _to_raw(value: float, scale: float) -> int:
    return max(-32768, min(32767, int(round(value / scale))))


def encode(kind: int, values: tuple[float, float, float], extra: int = 0) -> bytes:
    """One packet of `kind` carrying SI `values` (saturated to the int16 range)."""
    scale = _SCALE[kind]
    body = bytes([HEADER, kind]) + _WORDS.pack(*(_to_raw(v, scale) for v in values), int(extra))
    return body + bytes([checksum(body)])


def packet_valid(packet: bytes) -> bool:
    return (
        len(packet) == PACKET_LEN and packet[0] == HEADER and packet[1] in _SCALE and packet[10] == checksum(packet)
    )


def decode_packet(packet: bytes) -> ImuPacket:
    kind = packet[1]
    w = _WORDS.unpack(packet[2:10])
    scale = _SCALE[kind]
    return ImuPacket(kind, (w[0] * scale, w[1] * scale, w[2] * scale), w[3])


class ImuParser:
    """Streaming parser: feed any chunks, get every complete valid packet."""

    def __init__(self) -> None:
        self._frames = FrameBuffer(HEADER, PACKET_LEN)

    @property
    def stats(self):
        return self._frames.stats

    def feed(self, data: bytes) -> list[ImuPacket]:
        return [decode_packet(p) for p in self._frames.frames(data, packet_valid)]


class ImuPort(SerialReader):
    """The IMU on its serial port: items are `ImuPacket`s, stamped on arrival."""

    def __init__(self, port: str, baud: int = BAUD, reconnect_s: float = 0.5, clock: Clock = time.monotonic) -> None:
        self.parser = ImuParser()
        super().__init__(port, baud, self.parser.feed, lambda: self.parser.stats, reconnect_s, clock)

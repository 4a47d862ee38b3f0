"""Ultrasonic range finder, DFRobot A02YYUW family: UART 9600 8N1, one 4-byte frame per reading.

Frame: 0xFF, H, L, SUM with SUM = (0xFF + H + L) & 0xFF; distance in mm = H * 256 + L.
(Datasheet: range 30-4500 mm, ~100 ms per reading in the processed-output mode.)
"""

from __future__ import annotations

import time

from marlcc.vehicle.drivers.framing import FrameBuffer
from marlcc.vehicle.drivers.serial_port import Clock, SerialReader

BAUD = 9600
HEADER = 0xFF
FRAME_LEN = 4


def checksum(high: int, low: int) -> int:
    return (HEADER + high + low) & 0xFF


def encode(distance_mm: int) -> bytes:
    """One frame for a distance in millimetres (0..65535)."""
    mm = max(0, min(0xFFFF, int(distance_mm)))
    high, low = mm >> 8, mm & 0xFF
    return bytes([HEADER, high, low, checksum(high, low)])


def frame_valid(frame: bytes) -> bool:
    return len(frame) == FRAME_LEN and frame[0] == HEADER and frame[3] == checksum(frame[1], frame[2])


def decode_frame(frame: bytes) -> int:
    """Distance in mm of a valid frame."""
    return frame[1] * 256 + frame[2]


class UltrasonicParser:
    """Streaming parser: feed any chunks, get distances (mm) of every complete valid frame."""

    def __init__(self) -> None:
        self._frames = FrameBuffer(HEADER, FRAME_LEN)

    @property
    def stats(self):
        return self._frames.stats

    def feed(self, data: bytes) -> list[int]:
        return [decode_frame(f) for f in self._frames.frames(data, frame_valid)]


class UltrasonicPort(SerialReader):
    """One range finder on its serial port: items are distances in mm, stamped on arrival."""

    def __init__(self, port: str, baud: int = BAUD, reconnect_s: float = 0.5, clock: Clock = time.monotonic) -> None:
        self.parser = UltrasonicParser()
        super().__init__(port, baud, self.parser.feed, lambda: self.parser.stats, reconnect_s, clock)

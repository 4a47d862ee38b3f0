"""What every byte-stream parser shares: a buffer, resynchronisation on a start byte, counters."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ParserStats:
    frames: int = 0
    """Frames that passed the checksum."""
    checksum_errors: int = 0
    """Candidate frames whose checksum failed (one byte is skipped and the search goes on)."""
    bytes_skipped: int = 0
    """Bytes dropped while searching for a start byte."""


class FrameBuffer:
    """Accumulate bytes; hand out fixed-length frames that begin with `start` and pass `check`."""

    def __init__(self, start: int, length: int, max_buffer: int = 4096) -> None:
        self.start = start
        self.length = length
        self.max_buffer = max_buffer
        self.stats = ParserStats()
        self._buf = bytearray()

    def frames(self, data: bytes, check) -> list[bytes]:
        """Frames completed by `data`, in order. `check(frame) -> bool` validates a candidate."""
        self._buf += data
        if len(self._buf) > self.max_buffer:  # a stream of garbage must not grow without bound
            drop = len(self._buf) - self.max_buffer
            del self._buf[:drop]
            self.stats.bytes_skipped += drop
        out: list[bytes] = []
        while True:
            at = self._buf.find(bytes([self.start]))
            if at < 0:
                self.stats.bytes_skipped += len(self._buf)
                self._buf.clear()
                return out
            if at:
                del self._buf[:at]
                self.stats.bytes_skipped += at
            if len(self._buf) < self.length:
                return out
            candidate = bytes(self._buf[: self.length])
            if check(candidate):
                out.append(candidate)
                self.stats.frames += 1
                del self._buf[: self.length]
            else:
                self.stats.checksum_errors += 1
                del self._buf[:1]

"""Emulated time, shared by the HIL world and the runtimes it drives, through one small memory-mapped file.

On a real car the runtime keeps time with the host's clocks. In the emulator (`marlcc-hil fleet --time
lockstep`, its default) the world writes its own time into `<run_dir>/clock` after every physics step and
each runtime whose config names that file (`[loop] clock_file`) takes all its time from it: the loop's
deadlines and sleeps, the arrival stamps of its serial readers, its belief and status stamps. When the host
is too small for the fleet, the whole fleet then runs slower than real time instead of dropping world steps
and starving cars: what a car experiences is the same on a fast host and on a slow one.

The file has one writer (the world) and two value slots: the writer fills the slot of the next sequence
number, then publishes that number; a reader takes the slot of the number it read and keeps it if the number
has not moved meanwhile. A writer the host stops in the middle of a write never blocks a reader (it writes the
slot nobody reads yet), where with a single slot a reader would have to wait for it.

Layout (little endian): magic b"MCLK", version u32, sequence u64, then two slots of (emulated time ns i64,
wall time at emulated time 0 f64); the fleet's shared wall clock is that epoch plus the emulated time.
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path

MAGIC = b"MCLK"
VERSION = 2
_HEADER = struct.Struct("<4sI")
_SEQ = struct.Struct("<Q")
_VALUE = struct.Struct("<qd")
_SEQ_AT, _SLOTS_AT = _HEADER.size, _HEADER.size + _SEQ.size
SIZE = _SLOTS_AT + 2 * _VALUE.size
READ_TRIES = 1000
"""A reader that sees the sequence move under it this many times in a row gives up (two writes during one
read of 24 bytes: it never should)."""
POLL_S = 0.002
"""Wall-clock slice a sleeping reader waits between looks at the clock once its wall sleep is over."""
STALL_S = 10.0
"""A reader whose clock has not moved for this long (wall clock) while it sleeps raises ClockStalled."""


def _slot(seq: int) -> int:
    return _SLOTS_AT + (seq & 1) * _VALUE.size


class ClockStalled(RuntimeError):
    """The emulated clock stopped: the world that writes it is gone or hung."""


class ClockWriter:
    """The world's side: `set(t)` after every step. `now()` and `wall()` read back what was last written."""

    def __init__(self, path: str | Path, epoch_wall_s: float | None = None) -> None:
        self.path = Path(path)
        self.epoch_wall_s = time.time() if epoch_wall_s is None else float(epoch_wall_s)
        # made whole under another name and then renamed: a reader never maps a file shorter than a clock (a
        # mapping past the end of a file is SIGBUS), and one still mapping an older clock keeps that one
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.ftruncate(fd, SIZE)
            self._map = mmap.mmap(fd, SIZE)
        finally:
            os.close(fd)
        self._seq = 0
        self._now = 0.0
        _HEADER.pack_into(self._map, 0, MAGIC, VERSION)
        self._write(0.0)
        os.replace(tmp, self.path)

    def _write(self, t: float) -> None:
        seq = self._seq + 1
        _VALUE.pack_into(self._map, _slot(seq), round(t * 1e9), self.epoch_wall_s)
        _SEQ.pack_into(self._map, _SEQ_AT, seq)
        self._seq, self._now = seq, t

    def set(self, t: float) -> None:
        if t < self._now:
            raise ValueError(f"emulated time runs forwards only: {t} after {self._now}")
        self._write(t)

    def now(self) -> float:
        return self._now

    def wall(self) -> float:
        return self.epoch_wall_s + self._now

    def close(self) -> None:
        self._map.close()


class ClockReader:
    """A runtime's side: `monotonic`, `wall` and `sleep` to inject where the host's clocks would go.

    `wall_sleep` and `wall_clock` are the host's (injected for tests); a sleep first sleeps the full interval on
    the host's clock (emulated time never runs faster than real time, so that never oversleeps) and then polls."""

    def __init__(self, path: str | Path, wall_sleep: Callable[[float], None] = time.sleep,
                 wall_clock: Callable[[], float] = time.monotonic, stall_s: float = STALL_S,
                 interrupt: Callable[[], bool] = lambda: False) -> None:
        self.path = Path(path)
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise FileNotFoundError(f"emulated clock {self.path}: {exc.strerror} (is the HIL world running?)") from exc
        try:
            if os.fstat(fd).st_size < SIZE:
                raise ValueError(f"emulated clock {self.path}: {os.fstat(fd).st_size} bytes, a clock has {SIZE}")
            self._map = mmap.mmap(fd, SIZE, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        magic, version = _HEADER.unpack_from(self._map, 0)
        if magic != MAGIC or version != VERSION:
            self._map.close()
            raise ValueError(f"{self.path} is not an emulated clock of version {VERSION} ({magic!r}, {version})")
        self._wall_sleep, self._wall_clock, self.stall_s = wall_sleep, wall_clock, stall_s
        self._interrupt = interrupt
        """True ends a sleep early (the runtime's stop request: a world that stopped stepping must not hold a
        runtime that was told to stop)."""

    def read(self) -> tuple[float, float]:
        """(emulated time s, wall time at emulated time 0)."""
        for _ in range(READ_TRIES):
            (before,) = _SEQ.unpack_from(self._map, _SEQ_AT)
            ns, epoch = _VALUE.unpack_from(self._map, _slot(before))
            (after,) = _SEQ.unpack_from(self._map, _SEQ_AT)
            if before == after:  # (after before + 1 the writer may be filling this slot again)
                return ns * 1e-9, epoch
        raise ClockStalled(f"emulated clock {self.path}: no consistent read in {READ_TRIES} tries")

    def monotonic(self) -> float:
        return self.read()[0]

    def wall(self) -> float:
        t, epoch = self.read()
        return epoch + t

    def sleep(self, seconds: float) -> None:
        """Until the emulated clock has moved `seconds` on or `interrupt()`; ClockStalled if the clock stands
        still for `stall_s`."""
        target = self.monotonic() + seconds
        if seconds > 0:
            self._wall_sleep(seconds)  # (an interval of a 20 Hz loop: a stop request waits at most that)
        last, since = self.monotonic(), self._wall_clock()
        while last < target and not self._interrupt():
            self._wall_sleep(POLL_S)
            now = self.monotonic()
            if now > last:
                last, since = now, self._wall_clock()
            elif self._wall_clock() - since > self.stall_s:
                raise ClockStalled(f"emulated clock {self.path} stood at {last:.3f} s for {self.stall_s:.0f} s "
                                   "(the world that writes it is gone)")

    def close(self) -> None:
        self._map.close()


def host_clocks() -> tuple[Callable[[], float], Callable[[], float], Callable[[float], None]]:
    """(monotonic, wall, sleep) of the host: a real car's time."""
    return time.monotonic, time.time, time.sleep

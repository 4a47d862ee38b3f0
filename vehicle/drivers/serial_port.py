"""The thin pyserial layer every device class shares: a reader thread and a reconnecting writer.

`SerialReader` opens a port, reads whatever arrives in its own thread, timestamps each chunk on
arrival (before parsing), feeds it to the device's pure parser and queues the parsed items for the
control loop to `drain`. When the port disappears (unplugged USB, closed pty) the read fails; the
thread closes it, counts a reconnect and retries every `reconnect_s` until the path opens again.
Nothing here raises into the control loop: failures are counted and visible in `health()`.

`SerialWriter` survives a slow write: a write that times out (the OS buffer did not drain in time, e.g.
under load) is counted as late and the port stays open; only a port that is gone, or `max_failures`
failed writes in a row, is closed and reopened. `last_write_s` says how long the latest write took.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from marlcc.vehicle.drivers.framing import ParserStats

Clock = Callable[[], float]


@dataclass
class PortHealth:
    port: str
    connected: bool
    frames: int
    """Items parsed (valid frames)."""
    checksum_errors: int
    bytes_skipped: int
    reconnects: int
    """Times the port was lost (and reopening started)."""
    open_errors: int
    """Failed attempts to (re)open the port."""
    last_rx_s: float | None
    """Clock time of the last parsed item, or None."""
    bytes_read: int = 0
    """Bytes read from the port (the health check compares their rate with what the baud rate carries)."""


def open_port(port: str, baud: int, timeout_s: float) -> serial.Serial:
    """Open a serial port (or pty) raw, exclusive where supported."""
    return serial.Serial(port, baudrate=baud, timeout=timeout_s, write_timeout=timeout_s)


class SerialReader:
    """Read a device in a background thread; parsed items wait in a bounded queue with their arrival time."""

    def __init__(
        self,
        port: str,
        baud: int,
        feed: Callable[[bytes], list[Any]],
        stats: Callable[[], ParserStats],
        reconnect_s: float = 0.5,
        clock: Clock = time.monotonic,
        max_items: int = 1024,
        read_timeout_s: float = 0.02,
    ) -> None:
        self.port = port
        self.baud = baud
        self._feed = feed
        self._stats = stats
        self._reconnect_s = reconnect_s
        self._clock = clock
        self._read_timeout_s = read_timeout_s
        self._items: collections.deque[tuple[float, Any]] = collections.deque(maxlen=max_items)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._serial: serial.Serial | None = None
        self.reconnects = 0
        self.open_errors = 0
        self.bytes_read = 0
        self.last_rx_s: float | None = None

    def start(self) -> SerialReader:
        self._thread = threading.Thread(target=self._run, name=f"serial:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close()

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def drain(self) -> list[tuple[float, Any]]:
        """Every (arrival time, item) parsed since the last call, oldest first."""
        out = []
        while self._items:
            out.append(self._items.popleft())
        return out

    def health(self) -> PortHealth:
        s = self._stats()
        return PortHealth(self.port, self.connected, s.frames, s.checksum_errors, s.bytes_skipped,
                          self.reconnects, self.open_errors, self.last_rx_s, self.bytes_read)

    def _close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except (OSError, serial.SerialException):
                pass

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._serial is None:
                try:
                    self._serial = open_port(self.port, self.baud, self._read_timeout_s)
                except (OSError, serial.SerialException, ValueError):
                    self.open_errors += 1
                    self._stop.wait(self._reconnect_s)
                    continue
            try:
                data = self._serial.read(max(1, self._serial.in_waiting))
            except (OSError, serial.SerialException, TypeError, AttributeError):
                # TypeError/AttributeError: pyserial's internals after the fd vanished under it.
                self._close()
                self.reconnects += 1
                self._stop.wait(self._reconnect_s)
                continue
            if not data:
                continue
            arrival = self._clock()
            self.bytes_read += len(data)
            items = self._feed(data)
            if items:
                self.last_rx_s = arrival
                self._items.extend((arrival, item) for item in items)


class SerialWriter:
    """Write commands to a device; on failure close, and reopen at most every `reconnect_s` (caller's clock)."""

    def __init__(self, port: str, baud: int, reconnect_s: float = 0.5, timeout_s: float = 0.02,
                 max_failures: int = 3) -> None:
        self.port = port
        self.baud = baud
        self._reconnect_s = reconnect_s
        self._timeout_s = timeout_s
        self._max_failures = max_failures
        self._serial: serial.Serial | None = None
        self._next_open_s = -float("inf")
        self.writes = 0
        self.write_errors = 0
        self.late_writes = 0
        """Writes that timed out with the port kept open."""
        self.reconnects = 0
        self.failures_in_row = 0
        self.last_write_s = 0.0
        """Wall time the latest write took (perf_counter)."""

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def open(self, now: float) -> bool:
        """Try to open if closed and the back-off allows; True when open."""
        if self._serial is None and now >= self._next_open_s:
            try:
                self._serial = open_port(self.port, self.baud, self._timeout_s)
            except (OSError, serial.SerialException, ValueError):
                self._next_open_s = now + self._reconnect_s
        return self._serial is not None

    def write(self, data: bytes, now: float) -> bool:
        """Write all of `data`; False (counted) when the port is gone or the write failed."""
        t0 = time.perf_counter()
        try:
            if not self.open(now):
                self.write_errors += 1
                self.failures_in_row += 1
                return False
            try:
                self._serial.write(data)
                self.writes += 1
                self.failures_in_row = 0
                return True
            except serial.SerialTimeoutException:
                self.late_writes += 1
                self.write_errors += 1
                self.failures_in_row += 1
                if self.failures_in_row >= self._max_failures:
                    self._reopen_later(now)
                return False
            except (OSError, serial.SerialException, TypeError, AttributeError):
                self.write_errors += 1
                self.failures_in_row += 1
                self._reopen_later(now)
                return False
        finally:
            self.last_write_s = time.perf_counter() - t0

    def read_available(self) -> bytes:
        """Whatever the device has sent back and is waiting (empty if nothing, or the port is closed); never
        blocks."""
        ser = self._serial
        if ser is None:
            return b""
        try:
            waiting = ser.in_waiting
            return ser.read(waiting) if waiting else b""
        except (OSError, serial.SerialException, TypeError, AttributeError):
            return b""

    def _reopen_later(self, now: float) -> None:
        self.reconnects += 1
        self.close()
        self._next_open_s = now + self._reconnect_s

    def close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except (OSError, serial.SerialException):
                pass

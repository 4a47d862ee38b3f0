"""E-stop relay on the ESC's battery lead: a USB serial relay module (LCUS-1 type, CH340, 9600 baud).

The second path to the wheels. The Maestro drives the ESC and the steering servo; when it stops obeying (a
controller that holds its outputs), nothing the Pi commands through it reaches the wheels. The relay's
normally-open contact carries the ESC's power, so the ESC runs only while the relay is energised: the
runtime switches it on at start, and off when the guard cuts the power (`vehicle.safety.PowerCut`) and
on exit. A module that loses its USB power drops out too.

Frame: 0xA0, relay number (1), state (1 on, 0 off), checksum (the low byte of the sum of the first three).
The module does not answer.
"""

from __future__ import annotations

from marlcc.vehicle.drivers.framing import ParserStats
from marlcc.vehicle.drivers.serial_port import SerialWriter

START = 0xA0
FRAME_LEN = 4
RELAY = 1


def encode(on: bool, relay: int = RELAY) -> bytes:
    if not 1 <= relay <= 8:
        raise ValueError(f"relay number {relay} out of 1..8")
    body = bytes([START, relay, 1 if on else 0])
    return body + bytes([sum(body) & 0xFF])


class RelayParser:
    """The module's side (for the HIL emulator): (relay, on) of every valid frame in a byte stream."""

    def __init__(self) -> None:
        self.stats = ParserStats()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bool]]:
        self._buf += data
        out: list[tuple[int, bool]] = []
        while self._buf:
            if self._buf[0] != START:
                self._buf.pop(0)
                self.stats.bytes_skipped += 1
                continue
            if len(self._buf) < FRAME_LEN:
                break
            frame = bytes(self._buf[:FRAME_LEN])
            if frame[3] != sum(frame[:3]) & 0xFF or frame[2] not in (0, 1):
                self.stats.checksum_errors += 1
                self._buf.pop(0)
                continue
            out.append((frame[1], frame[2] == 1))
            self.stats.frames += 1
            del self._buf[:FRAME_LEN]
        return out


class RelayPort(SerialWriter):
    """The relay on its port: `power(on)` sends the state when it changes, and again after a failed write."""

    def __init__(self, port: str, baud: int = 9600, reconnect_s: float = 0.5, relay: int = RELAY) -> None:
        super().__init__(port, baud, reconnect_s)
        self.relay = relay
        self.sent: bool | None = None
        """The state the module last acknowledged by a successful write (None: nothing sent yet)."""

    def power(self, on: bool, now: float) -> bool:
        """Ask for the ESC's power on or off; True when the module has been told this state."""
        if self.sent is on:
            return True
        if self.write(encode(on, self.relay), now):
            self.sent = on
            return True
        return False

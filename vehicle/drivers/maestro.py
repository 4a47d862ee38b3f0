"""Motor controller: Pololu Maestro servo controller, compact protocol.

Set Target: 0x84, channel, target & 0x7F, (target >> 7) & 0x7F, target in quarter-microseconds.
Get Position: 0x90, channel; the Maestro answers two bytes, low then high, the pulse it outputs on that
channel now (quarter-microseconds; with no speed or acceleration limit set on the channel, the latest
target). Channel 0 drives the steering servo, channel 1 the ESC (configurable). The Maestro's own serial
timeout (set in its settings) returns the outputs to their home positions when commands stop: the
last-line failsafe if the runtime dies.

The runtime asks for both positions after every command and reads the answers at the next tick
(`MaestroPort.command`, `read_positions`): a controller whose outputs no longer follow its targets (it holds
them, or lags them) shows up within a few ticks, before the car has moved off its path.
"""

from __future__ import annotations

from dataclasses import dataclass

from marlcc.vehicle.drivers.framing import ParserStats
from marlcc.vehicle.drivers.serial_port import SerialWriter

CMD_SET_TARGET = 0x84
CMD_GET_POSITION = 0x90
COMMAND_LEN = 4
POSITION_REQUEST_LEN = 2
POSITION_ANSWER_LEN = 2


def encode_get_position(channel: int) -> bytes:
    if not 0 <= channel <= 23:
        raise ValueError(f"Maestro channel {channel} out of 0..23")
    return bytes([CMD_GET_POSITION, channel])


def encode_position(position_quarter_us: int) -> bytes:
    """The Maestro's answer to Get Position (the emulators' side)."""
    p = max(0, min(0xFFFF, int(position_quarter_us)))
    return bytes([p & 0xFF, p >> 8])


def decode_positions(data: bytes | bytearray) -> list[int]:
    """Every whole answer in `data` (quarter-us, in request order)."""
    return [data[i] | (data[i + 1] << 8) for i in range(0, len(data) - 1, POSITION_ANSWER_LEN)]


def encode_set_target(channel: int, target_quarter_us: int) -> bytes:
    if not 0 <= channel <= 23:
        raise ValueError(f"Maestro channel {channel} out of 0..23")
    t = max(0, min(0x3FFF, int(target_quarter_us)))
    return bytes([CMD_SET_TARGET, channel, t & 0x7F, (t >> 7) & 0x7F])


@dataclass(frozen=True)
class Calibration:
    """Maps a physical value (steering angle in rad, or speed set-point in m/s) to a pulse width."""

    channel: int
    neutral_us: float
    """Pulse at value 0 (servo centre, ESC neutral)."""
    us_per_unit: float
    """Pulse change per rad (steering) or per m/s (ESC); negative flips the direction."""
    min_us: float = 1000.0
    max_us: float = 2000.0

    def __post_init__(self) -> None:
        if not self.min_us <= self.neutral_us <= self.max_us:
            raise ValueError(
                f"channel {self.channel}: neutral {self.neutral_us} us outside [{self.min_us}, {self.max_us}]"
            )
        if self.us_per_unit == 0:
            raise ValueError(f"channel {self.channel}: us_per_unit must not be 0")

    def pulse_us(self, value: float) -> float:
        return min(self.max_us, max(self.min_us, self.neutral_us + self.us_per_unit * value))

    def value(self, pulse_us: float) -> float:
        """Inverse of `pulse_us` (inside the limits)."""
        return (pulse_us - self.neutral_us) / self.us_per_unit

    def target_value(self, target_quarter_us: int) -> float:
        """The value a received Set Target stands for, its pulse clamped to the limits as the servo does (the
        emulators' side of `command`)."""
        return self.value(min(self.max_us, max(self.min_us, target_quarter_us / 4.0)))

    def target(self, value: float) -> int:
        """The Set Target value (quarter-us) that `command(value)` sends."""
        return round(4.0 * self.pulse_us(value))

    def command(self, value: float) -> bytes:
        return encode_set_target(self.channel, self.target(value))

    def neutral(self) -> bytes:
        return encode_set_target(self.channel, round(4.0 * self.neutral_us))


class MaestroParser:
    """The device side of the protocol (for the HIL emulator): Set Target commands from a byte stream.

    A command byte has the high bit set; data bytes don't. Get Position requests are queued in
    `position_requests` (channels, in order) for the emulator to answer. Anything else is skipped and counted.
    """

    def __init__(self) -> None:
        self.stats = ParserStats()
        self._buf = bytearray()
        self.position_requests: list[int] = []

    def feed(self, data: bytes) -> list[tuple[int, int]]:
        """(channel, target in quarter-us) of every complete Set Target command."""
        self._buf += data
        out: list[tuple[int, int]] = []
        while self._buf:
            if self._buf[0] == CMD_GET_POSITION:
                if len(self._buf) < POSITION_REQUEST_LEN:
                    break
                if self._buf[1] & 0x80:
                    self.stats.checksum_errors += 1
                    self._buf.pop(0)
                    continue
                self.position_requests.append(self._buf[1])
                del self._buf[:POSITION_REQUEST_LEN]
                continue
            if self._buf[0] != CMD_SET_TARGET:
                self._buf.pop(0)
                self.stats.bytes_skipped += 1
                continue
            if len(self._buf) < COMMAND_LEN:
                break
            body = self._buf[1:COMMAND_LEN]
            if any(b & 0x80 for b in body):  # a new command started inside this one
                self.stats.checksum_errors += 1
                self._buf.pop(0)
                continue
            out.append((body[0], body[1] | (body[2] << 7)))
            self.stats.frames += 1
            del self._buf[:COMMAND_LEN]
        return out


class MaestroPort(SerialWriter):
    """The Maestro on its serial port: steering angle (rad) and speed set-point (m/s) through calibrations."""

    def __init__(self, port: str, steering: Calibration, throttle: Calibration, baud: int = 115200,
                 reconnect_s: float = 0.5) -> None:
        super().__init__(port, baud, reconnect_s)
        self.steering = steering
        self.throttle = throttle
        self._answers = bytearray()

    def command(self, steering_rad: float, speed_mps: float, now: float, readback: bool = False) -> bool:
        """Set both targets; with `readback`, also ask for both positions (answers: `read_positions`)."""
        data = self.steering.command(steering_rad) + self.throttle.command(speed_mps)
        if readback:
            data += encode_get_position(self.steering.channel) + encode_get_position(self.throttle.channel)
        return self.write(data, now)

    def read_positions(self) -> list[int] | None:
        """[steering, throttle] positions (quarter-us) of the latest whole answer to a readback request, None if
        none arrived since the last call. Older answers still waiting are skipped; a part of an answer waits for
        its rest, but is dropped when nothing more came (a lost byte must not shift every later answer)."""
        new = self.read_available()
        if not new:
            self._answers.clear()
            return None
        self._answers += new
        group = 2 * POSITION_ANSWER_LEN
        whole = len(self._answers) // group * group
        if whole == 0:
            return None
        answer = decode_positions(self._answers[whole - group:whole])
        del self._answers[:whole]
        return answer

    def neutral(self, now: float) -> bool:
        return self.write(self.steering.neutral() + self.throttle.neutral(), now)

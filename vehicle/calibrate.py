"""`marlcc-vehicle calibrate`: steering centre and end stops, ESC neutral and forward gain, on the Maestro.

A walk-through on the car, on a stand (driven wheels off the ground). Each step sends a pulse to one
channel and asks the user to nudge it until the car is right, then accepts it:

1. steering centre: the front wheels point straight ahead -> steering.neutral_us;
2. steering left end stop, then right (the pulse just before the servo binds), with the wheel angle there
   (Enter: the vehicle model's max_steer_rad) -> steering.min_us / max_us and us_per_unit (rad, left +);
3. ESC neutral: the motor does not creep -> throttle.neutral_us;
4. ESC forward: a pulse at which the wheels turn at a speed the user measures (m/s), and the highest pulse
   the car may get -> throttle.us_per_unit and max_us.

What the user types at a pulse prompt (`parse_nudge`): Enter accepts, `+N` / `-N` moves the pulse by N us,
a number sets it, `q` aborts (nothing is written, both channels go neutral). The session's I/O is injected
(`send(channel, pulse_us)`, `ask(prompt) -> line`, `say(text)`), so the steps are tested without a terminal;
the command wires them to the Maestro's port and the terminal.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from marlcc.vehicle.config import CalibrationSection, ServoCalibration
from marlcc.vehicle.drivers.maestro import encode_set_target

PULSE_RANGE_US = (500.0, 2500.0)
"""Pulses the walk-through may send (a Maestro's default range is narrower; servos take about this)."""
MAX_ANSWERS = 200
"""Answers one step takes before it gives up (a bounded loop: a stuck input cannot spin for ever)."""


class Aborted(Exception):
    """The user typed q (or the input ended): nothing is written."""


def parse_nudge(line: str, current_us: float) -> float | None:
    """A pulse prompt's answer: None to accept `current_us`, else the new pulse (clamped to PULSE_RANGE_US).

    Raises Aborted on q / quit, ValueError on anything else that is not +N, -N or a number."""
    text = line.strip().lower()
    if text == "":
        return None
    if text in ("q", "quit"):
        raise Aborted
    value = float(text)  # ValueError names the text
    if not math.isfinite(value):
        raise ValueError(f"not a finite pulse: {line!r}")
    pulse = current_us + value if text[0] in "+-" else value
    return min(PULSE_RANGE_US[1], max(PULSE_RANGE_US[0], pulse))


def steering(channel: int, centre_us: float, left_us: float, right_us: float, left_rad: float,
             right_rad: float) -> ServoCalibration:
    """The steering calibration from its centre and end stops (left angle +, right angle given as a positive
    magnitude): the slope is the mean of both sides' us per rad, signed so that a left angle gives the left pulse."""
    if left_rad <= 0 or right_rad <= 0:
        raise ValueError("the wheel angles at the end stops must be positive")
    left_slope, right_slope = (left_us - centre_us) / left_rad, (centre_us - right_us) / right_rad
    if left_slope == 0 or right_slope == 0 or (left_slope > 0) != (right_slope > 0):
        raise ValueError(f"the end stops ({left_us:.0f} and {right_us:.0f} us) must lie on either side of the "
                         f"centre ({centre_us:.0f} us)")
    return ServoCalibration(channel=channel, neutral_us=centre_us, us_per_unit=0.5 * (left_slope + right_slope),
                            min_us=min(left_us, right_us), max_us=max(left_us, right_us))


def throttle(neutral_us: float, probe_us: float, probe_speed_mps: float, top_us: float,
             old: ServoCalibration) -> ServoCalibration:
    """The ESC calibration: neutral, the gain through one measured point (`probe_us` turns the wheels at
    `probe_speed_mps`) and the forward limit `top_us`; the other side of neutral (braking) keeps `old`'s limit."""
    if probe_speed_mps <= 0 or probe_us == neutral_us:
        raise ValueError("the measured point needs a pulse away from neutral and a positive speed")
    gain = (probe_us - neutral_us) / probe_speed_mps
    if (top_us - neutral_us) * gain <= 0:
        raise ValueError(f"the forward limit {top_us:.0f} us is not on the forward side of neutral {neutral_us:.0f} us")
    if gain > 0:
        low, high = min(old.min_us, neutral_us), top_us
    else:
        low, high = top_us, max(old.max_us, neutral_us)
    return ServoCalibration(channel=old.channel, neutral_us=neutral_us, us_per_unit=gain, min_us=low, max_us=high)


@dataclasses.dataclass
class Session:
    """The walk-through's I/O: `send(channel, pulse_us)` to the Maestro, `ask(prompt)` one line of input
    (EOFError ends the session like q), `say(text)` to the user."""

    send: Callable[[int, float], None]
    ask: Callable[[str], str]
    say: Callable[[str], None]

    def pulse(self, title: str, channel: int, start_us: float) -> float:
        """Send `start_us` on `channel`, let the user nudge it, return the accepted pulse."""
        self.say(title)
        pulse = start_us
        for _ in range(MAX_ANSWERS):
            self.send(channel, pulse)
            try:
                answer = self.ask(f"  ch {channel} at {pulse:.0f} us  [Enter ok, +N/-N nudge, N set, q quit] ")
                new = parse_nudge(answer, pulse)
            except EOFError:
                raise Aborted from None
            except ValueError as exc:
                self.say(f"  {exc}")
                continue
            if new is None:
                return pulse
            pulse = new
        raise Aborted

    def number(self, prompt: str, default: float | None = None) -> float:
        """A positive number (Enter: `default` when there is one)."""
        for _ in range(MAX_ANSWERS):
            try:
                answer = self.ask(prompt).strip().lower()
            except EOFError:
                raise Aborted from None
            if answer in ("q", "quit"):
                raise Aborted
            if answer == "" and default is not None:
                return default
            try:
                value = float(answer)
            except ValueError:
                self.say(f"  not a number: {answer!r}")
                continue
            if math.isfinite(value) and value > 0:
                return value
            self.say("  a positive number, please")
        raise Aborted


def run(session: Session, old: CalibrationSection, max_steer_rad: float) -> CalibrationSection:
    """The whole walk-through from the old calibration; the new one (raises Aborted on q). Both channels are
    left at their new neutral."""
    st, th = old.steering, old.throttle
    session.send(th.channel, th.neutral_us)  # the ESC stays at its old neutral while the steering is done
    centre = session.pulse("Steering centre: nudge until the front wheels point straight ahead.", st.channel,
                           st.neutral_us)
    left_start, right_start = (st.max_us, st.min_us) if st.us_per_unit > 0 else (st.min_us, st.max_us)
    left = session.pulse("Steering left: nudge to the left end stop (just before the servo strains).", st.channel,
                         left_start)
    default_deg = math.degrees(max_steer_rad)
    left_rad = math.radians(session.number(f"  front-wheel angle there, degrees [Enter: {default_deg:.1f}] ",
                                           default_deg))
    right = session.pulse("Steering right: nudge to the right end stop.", st.channel, right_start)
    right_rad = math.radians(session.number(f"  front-wheel angle there, degrees [Enter: {default_deg:.1f}] ",
                                            default_deg))
    new_st = steering(st.channel, centre, left, right, left_rad, right_rad)
    session.send(st.channel, new_st.neutral_us)
    session.say("Throttle: put the car on a stand, driven wheels off the ground.")
    neutral = session.pulse("ESC neutral: nudge until the motor is still (the ESC armed, no creep).", th.channel,
                            th.neutral_us)
    probe = session.pulse("ESC forward: nudge until the wheels turn steadily at a speed you can measure.",
                          th.channel, neutral + math.copysign(50.0, th.us_per_unit))
    speed = session.number("  wheel speed there, m/s (circumference x revolutions per second) ")
    session.send(th.channel, neutral)
    top = session.pulse("ESC forward limit: the highest pulse the car may get (sent only while you nudge).",
                        th.channel, th.to_maestro().pulse_us(1e9))
    session.send(th.channel, neutral)
    return CalibrationSection(steering=new_st, throttle=throttle(neutral, probe, speed, top, th))


def maestro_sender(write: Callable[[bytes], bool]) -> Callable[[int, float], None]:
    """`send(channel, pulse_us)` as Maestro Set Target commands through `write` (a failed write raises)."""

    def send(channel: int, pulse_us: float) -> None:
        if not write(encode_set_target(channel, round(4.0 * pulse_us))):
            raise OSError("the Maestro write failed (is the port right, the Maestro powered?)")

    return send

"""Fault injection: per car and per device, from the command line or a TOML scenario file.

A fault names a car, a device, a kind, an optional magnitude and a time window (seconds of emulated
driving, counted from the moment every car is up):

    device        ultrasonic (all five) | ultrasonic.<mount> | imu | motor | link
    kind          meaning (magnitude, default)
    off           the device sends nothing; a motor controller that is off outputs neutral
    stuck         frames keep coming but the values freeze at the fault's onset; a stuck motor holds its outputs
    garbage       random bytes replace every frame (same length, same rate); on the motor, the command bytes
    wrong         values offset: ultrasonic +m (0.5), IMU gyro z +rad/s (0.3), motor steering trim +rad (0.05)
    slow          only one frame in k goes out (k = 5); a slow motor applies one command update in k
    delayed       values are the ones of `magnitude` seconds before (0.2)
    intermittent  the device drops out in 0.5 s bursts, each out with probability p (0.5)
    link only:    delayed (mean extra receive delay, s; 0.05) and loss (probability of dropping a received
                  message; 0.1). Applied by the runtime's own receive path (`[peers] inject_delay_s`,
                  `inject_loss` in the car's config), so they hold for the whole run.

Command line: `--fault CAR.DEVICE=KIND[:MAGNITUDE][@START[-END]]`, e.g. `--fault 2.imu=stuck@10`,
`--fault 0.ultrasonic.front=garbage@5-15`, `--fault all.link=loss:0.2`. Scenario file (TOML):

    [[fault]]
    car = 2
    device = "imu"
    kind = "stuck"
    start_s = 10.0
    end_s = 40.0        # optional; the end of the run if omitted
"""

from __future__ import annotations

import math
import re
import tomllib
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marlcc.shared import sensors

DEVICE_KINDS = ("off", "stuck", "garbage", "wrong", "slow", "delayed", "intermittent")
LINK_KINDS = ("delayed", "loss")
DEVICES = ("ultrasonic", *(f"ultrasonic.{m}" for m in sensors.MOUNT_NAMES), "imu", "motor", "link")
DEFAULT_MAGNITUDE = {
    "wrong": {"ultrasonic": 0.5, "imu": 0.3, "motor": 0.05},
    "slow": 5.0,
    "delayed": 0.2,
    "intermittent": 0.5,
    "link.delayed": 0.05,
    "link.loss": 0.1,
}
BURST_S = 0.5
"""Length of one on/off window of an intermittent device."""
ALL_CARS = -1


class FaultError(ValueError):
    """A fault that cannot be parsed or makes no sense; the message names the bad part."""


@dataclass(frozen=True)
class Fault:
    car: int
    """Car index, or ALL_CARS."""
    device: str
    """One of DEVICES."""
    kind: str
    """One of DEVICE_KINDS (LINK_KINDS for the link)."""
    magnitude: float
    """Meaning by kind (module docstring); the default filled in when not given."""
    start_s: float = 0.0
    """Onset, seconds of driving."""
    end_s: float = math.inf
    """End (exclusive), seconds of driving."""

    def applies_to(self, car: int, device: str) -> bool:
        """True for this car's device; an `ultrasonic` fault covers every `ultrasonic.<mount>`."""
        if self.car not in (car, ALL_CARS):
            return False
        return self.device == device or (self.device == "ultrasonic" and device.startswith("ultrasonic."))

    def active(self, now: float) -> bool:
        return self.start_s <= now < self.end_s

    def describe(self) -> dict:
        return {
            "car": "all" if self.car == ALL_CARS else self.car,
            "device": self.device,
            "kind": self.kind,
            "magnitude": self.magnitude,
            "start_s": self.start_s,
            "end_s": None if math.isinf(self.end_s) else self.end_s,
        }


def _default_magnitude(device: str, kind: str) -> float:
    if device == "link":
        return DEFAULT_MAGNITUDE[f"link.{kind}"]
    value = DEFAULT_MAGNITUDE.get(kind, 0.0)
    if isinstance(value, dict):
        return value[device.split(".")[0]]
    return value


def make_fault(car: int, device: str, kind: str, magnitude: float | None = None,
               start_s: float = 0.0, end_s: float = math.inf, cars: int | None = None) -> Fault:
    """A validated Fault (car index checked against `cars` when given)."""
    if device not in DEVICES:
        raise FaultError(f"device {device!r}: expected one of {', '.join(DEVICES)}")
    kinds = LINK_KINDS if device == "link" else DEVICE_KINDS
    if kind not in kinds:
        raise FaultError(f"{device} fault kind {kind!r}: expected one of {', '.join(kinds)}")
    if car != ALL_CARS and (car < 0 or (cars is not None and car >= cars)):
        raise FaultError(f"fault car {car}: expected 0..{(cars or 1) - 1} or 'all'")
    if not (0.0 <= start_s < end_s):
        raise FaultError(f"fault window {start_s}..{end_s}: expected 0 <= start < end")
    if device == "link" and (start_s != 0.0 or not math.isinf(end_s)):
        raise FaultError("link faults act in the runtime's receive path for the whole run: no time window")
    value = _default_magnitude(device, kind) if magnitude is None else float(magnitude)
    if not math.isfinite(value):
        raise FaultError(f"fault magnitude {value}: must be finite")
    if kind in ("intermittent", "loss") and not 0.0 <= value <= 1.0:
        raise FaultError(f"{kind} magnitude {value}: a probability in [0, 1]")
    if kind == "slow" and value < 1.0:
        raise FaultError(f"slow magnitude {value}: keep one frame in k, k >= 1")
    if kind == "delayed" and value < 0.0:
        raise FaultError(f"delayed magnitude {value}: seconds >= 0")
    return Fault(car, device, kind, value, float(start_s), float(end_s))


_SPEC = re.compile(
    r"^(?P<car>all|\d+)\.(?P<device>[a-z_.]+)=(?P<kind>[a-z]+)(:(?P<mag>[-+0-9.eE]+))?"
    r"(@(?P<start>[0-9.]+)(-(?P<end>[0-9.]+))?)?$"
)


def parse_spec(spec: str, cars: int | None = None) -> Fault:
    """`CAR.DEVICE=KIND[:MAGNITUDE][@START[-END]]` -> Fault."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise FaultError(f"fault {spec!r}: expected CAR.DEVICE=KIND[:MAGNITUDE][@START[-END]], e.g. 2.imu=stuck@10")
    car = ALL_CARS if m["car"] == "all" else int(m["car"])
    try:
        return make_fault(
            car, m["device"], m["kind"],
            None if m["mag"] is None else float(m["mag"]),
            float(m["start"]) if m["start"] else 0.0,
            float(m["end"]) if m["end"] else math.inf,
            cars,
        )
    except FaultError as exc:
        raise FaultError(f"fault {spec!r}: {exc}") from None


_FILE_KEYS = {"car", "device", "kind", "magnitude", "start_s", "end_s"}


def load_scenario(path: str | Path, cars: int | None = None) -> list[Fault]:
    """The `[[fault]]` tables of a TOML scenario file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FaultError(f"fault scenario {path}: not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise FaultError(f"fault scenario {path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"fault", "description"})
    if unknown:
        raise FaultError(f"fault scenario {path}: unknown key {unknown[0]!r} (expected [[fault]] tables)")
    out = []
    for i, table in enumerate(data.get("fault", [])):
        where = f"fault scenario {path}: fault[{i}]"
        bad = sorted(set(table) - _FILE_KEYS)
        if bad:
            raise FaultError(f"{where}.{bad[0]}: unknown key (known: {', '.join(sorted(_FILE_KEYS))})")
        for key in ("car", "device", "kind"):
            if key not in table:
                raise FaultError(f"{where}.{key}: required")
        car = ALL_CARS if table["car"] == "all" else table["car"]
        if not isinstance(car, int) or isinstance(car, bool):
            raise FaultError(f"{where}.car: expected an integer or 'all', got {table['car']!r}")
        try:
            out.append(make_fault(car, str(table["device"]), str(table["kind"]), table.get("magnitude"),
                                  float(table.get("start_s", 0.0)), float(table.get("end_s", math.inf)), cars))
        except (FaultError, TypeError, ValueError) as exc:
            raise FaultError(f"{where}: {exc}") from None
    return out


def link_settings(faults: Iterable[Fault], car: int) -> dict[str, float]:
    """The `[peers]` config keys of the runtime's receive-path injection for one car."""
    out: dict[str, float] = {}
    for f in faults:
        if f.device == "link" and f.applies_to(car, "link"):
            out["inject_delay_s" if f.kind == "delayed" else "inject_loss"] = f.magnitude
    return out


def wrong_direction(device: str, width: int) -> np.ndarray:
    """Unit offset a `wrong` fault adds to a device's value vector, times its magnitude."""
    out = np.zeros(width)
    if device == "imu":
        out[5] = 1.0  # gyro z in [accel xyz, gyro xyz, angles rpy]
    elif device == "motor":
        out[1] = 1.0  # steering in [speed set-point, steering angle]
    else:
        out[:] = 1.0  # ranges
    return out


class Injector:
    """The faults of one device, applied to its stream of values and bytes.

    `now` is the emulator's clock; fault windows count from `origin_s` on it (the moment every car is
    up; until it is set, no fault is active).
    """

    def __init__(self, faults: Sequence[Fault], device: str, width: int, rng: np.random.Generator) -> None:
        self.faults = tuple(faults)
        self.device = device
        self.rng = rng
        self._wrong = wrong_direction(device, width)
        delays = [f.magnitude for f in self.faults if f.kind == "delayed"]
        self._max_delay = max(delays, default=0.0)
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._stuck_value: np.ndarray | None = None
        self._slow_count = 0
        self._burst_index = -1
        self._burst_out = False
        self.origin_s = math.inf
        """Emulator time at which the fault windows start counting."""
        self.applied: dict[str, int] = {}
        """Samples or frames each kind acted on (for the report)."""

    def active(self, now: float) -> dict[str, Fault]:
        """Kind -> fault for every fault active now (a later fault of the same kind wins)."""
        return {f.kind: f for f in self.faults if f.active(now - self.origin_s)}

    def _count(self, kind: str) -> None:
        self.applied[kind] = self.applied.get(kind, 0) + 1

    def outage(self, now: float) -> bool:
        """True while the device is off or in an intermittent drop-out."""
        act = self.active(now)
        if "off" in act:
            self._count("off")
            return True
        fault = act.get("intermittent")
        if fault is None:
            return False
        index = int((now - self.origin_s) // BURST_S)
        if index != self._burst_index:
            self._burst_index = index
            self._burst_out = bool(self.rng.random() < fault.magnitude)
        if self._burst_out:
            self._count("intermittent")
        return self._burst_out

    def transform(self, now: float, value: np.ndarray) -> np.ndarray | None:
        """What the device reports for the true `value`, or None when it sends nothing this time."""
        if self._max_delay > 0.0:
            self._history.append((now, value))
            while len(self._history) > 1 and self._history[1][0] <= now - self._max_delay:
                self._history.popleft()
        if self.outage(now):
            return None
        act = self.active(now)
        slow = act.get("slow")
        if slow is not None:
            self._slow_count += 1
            if (self._slow_count - 1) % int(round(slow.magnitude)):
                self._count("slow")
                return None
        out = value
        delayed = act.get("delayed")
        if delayed is not None:
            past = [v for t, v in self._history if t <= now - delayed.magnitude]
            if not past:
                return None
            out = past[-1]
            self._count("delayed")
        if "stuck" in act:
            if self._stuck_value is None:
                self._stuck_value = np.array(out, copy=True)
            out = self._stuck_value
            self._count("stuck")
        else:
            self._stuck_value = None
        wrong = act.get("wrong")
        if wrong is not None:
            out = out + wrong.magnitude * self._wrong
            self._count("wrong")
        return out

    def corrupt(self, now: float, data: bytes) -> bytes:
        """The bytes on the wire: random ones of the same length while `garbage` is active."""
        if "garbage" not in self.active(now) or not data:
            return data
        self._count("garbage")
        return self.rng.integers(0, 256, size=len(data), dtype=np.uint8).tobytes()

"""The topic table: every Zenoh key expression the fleet uses, with its payload and rate."""

from __future__ import annotations

from dataclasses import dataclass

MAX_CAR_ID = 0xFFFF
"""Car ids travel as uint16 in the belief message."""


@dataclass(frozen=True)
class Topic:
    name: str
    key_template: str
    """Key expression with {fleet} and {car_id} placeholders."""
    payload: str
    rate_hz: float
    description: str

    def key(self, fleet: str, car_id: int) -> str:
        _check_fleet(fleet)
        return self.key_template.format(fleet=fleet, car_id=int(car_id))

    def subscription(self, fleet: str) -> str:
        """Key expression matching this topic for every car of the fleet."""
        _check_fleet(fleet)
        return self.key_template.format(fleet=fleet, car_id="*")

    def car_id(self, key: str, fleet: str, max_id: int = MAX_CAR_ID) -> int | None:
        """The car id in a received key, or None if the key is not this topic of this fleet.

        Never raises. The id must be ASCII decimal in its canonical form (what `key` writes: no sign, no
        leading zero, no space) and within 0..max_id: `str.isdigit` alone would pass "²" or "٣", which
        `int` then rejects or reads as another number."""
        if not isinstance(key, str):
            return None
        prefix, _, suffix = self.key_template.format(fleet=fleet, car_id="\0").partition("\0")
        if not (key.startswith(prefix) and key.endswith(suffix)) or len(key) < len(prefix) + len(suffix):
            return None
        middle = key[len(prefix) : len(key) - len(suffix)]
        if not (0 < len(middle) <= len(str(MAX_CAR_ID)) and middle.isascii() and middle.isdigit()):
            return None
        if middle != "0" and middle.startswith("0"):
            return None
        car_id = int(middle)
        return car_id if car_id <= max_id else None


FLEET_NAME_FORBIDDEN = "/*$?# "
"""Characters a fleet name (the middle of every key expression) may not hold: Zenoh's separators and wildcards."""


def fleet_name_error(fleet: str) -> str | None:
    """Why `fleet` is not a valid fleet name, or None (the one rule: topics and the car's config)."""
    if not fleet or any(c in fleet for c in FLEET_NAME_FORBIDDEN):
        return f"fleet name {fleet!r} must be non-empty without / * $ ? # or spaces"
    return None


def _check_fleet(fleet: str) -> None:
    error = fleet_name_error(fleet)
    if error:
        raise ValueError(error)


BELIEF = Topic(
    name="belief",
    key_template="marlcc/{fleet}/car/{car_id}/belief",
    payload="shared.belief binary BeliefMessage",
    rate_hz=20.0,
    description="each car's fused own-state belief (mean, covariance, intent), published every control tick",
)
STATUS = Topic(
    name="status",
    key_template="marlcc/{fleet}/car/{car_id}/status",
    payload="UTF-8 JSON object (loop lag, missed deadlines, peers heard, guard state)",
    rate_hz=1.0,
    description="runtime health for fleet monitors and the HIL live view",
)
TOPICS: dict[str, Topic] = {t.name: t for t in (BELIEF, STATUS)}

"""The car's status message (topic `shared.topics.STATUS`): its version and the fields others compute with.

The car publishes one JSON object every `loop.status_period_s` (`vehicle.runtime.Runtime.status`), signed
like its beliefs; the fleet launcher's monitor (live view, report) and anything else on the mesh read it.
`VERSION` changes when a field below changes meaning or type; a reader refuses another version with
`problem`. Fields not listed are free-form diagnostics (belief, safety, estimator counters, devices).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

VERSION = 1
"""Version of the status message's typed fields."""


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool): what the status's numeric fields hold."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _counts(v: Any) -> bool:
    return isinstance(v, dict) and all(isinstance(k, str) and _integer(n) for k, n in v.items())


FIELDS: dict[str, Callable[[Any], bool]] = {
    "car_id": _integer, "wall_s": is_number, "tick": _integer,
    "loop.lag_s": is_number, "loop.max_lag_s": is_number, "loop.missed_deadlines": _integer,
    "peers.accepted": _integer, "peers.drops": _counts, "guard.counts": _counts,
    "guard.state": lambda v: isinstance(v, str),
    "peers.heard": lambda v: isinstance(v, list) and all(isinstance(h, dict) for h in v),
}
"""Dotted path -> the type the field must have if present."""


def problem(status: Any) -> str | None:
    """Why a status cannot be used (not an object, another version, a typed field of the wrong type), or None."""
    if not isinstance(status, dict):
        return f"not a JSON object: {type(status).__name__}"
    if status.get("version") != VERSION:
        return f"version {status.get('version')!r:.20}, this reader knows {VERSION}"
    for key, ok in FIELDS.items():
        value: Any = status
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is not None and not ok(value):
            return f"{key}: {value!r:.40}"
    return None

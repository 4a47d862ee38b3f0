"""Name -> scenario class, one entry per scenario file."""

from __future__ import annotations

from marlcc.trainer.scenarios.base import Scenario
from marlcc.trainer.scenarios.intersection import Intersection
from marlcc.trainer.scenarios.merge import Merge
from marlcc.trainer.scenarios.ring import Ring
from marlcc.trainer.scenarios.testbed import Testbed

SCENARIOS: dict[str, type[Scenario]] = {cls.name: cls for cls in (Ring, Intersection, Merge, Testbed)}


def make(name: str, **kwargs) -> Scenario:
    """The named scenario; unknown names and unknown keyword arguments are errors that say what is known."""
    try:
        cls = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}") from None
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise TypeError(f"scenario {name!r}: {err}") from None

"""The live terminal view of a fleet run: one row per car, refreshed twice a second.

Speed, gap and lane offset come from the world's ground truth (the launcher owns it); belief error
compares the car's latest published belief with the truth at its stamp (the truth log's wall clock);
peers heard and loop lag come from the car's status topic. `render` is pure; `LiveView` decides how
to print (redraw in place on a terminal, a block every few seconds in a log).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from marlcc.shared import metrics
from marlcc.vehicle.hil_sim.fleet import Fleet
from marlcc.vehicle.hil_sim.report import status_value


@dataclass(frozen=True)
class CarView:
    car: int
    speed_mps: float
    gap_m: float
    lane_offset_cm: float
    belief_error_cm: float | None
    """Position error of the latest belief against the truth, cm (None before the first belief)."""
    peers_heard: int | None
    loop_lag_ms: float | None
    guard: str | None
    """The runtime's safety-guard state, as its status says."""
    stopped: bool
    """Halted by a contact in the world."""


def _fmt(value: float | None, spec: str, width: int) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-".rjust(width)
    return format(value, spec).rjust(width)


def render(rows: list[CarView], driving_s: float, duration_s: float, collisions: int) -> str:
    """The view as text: a header line and one row per car."""
    clock = "starting up" if driving_s < 0 else f"t = {driving_s:5.1f} / {duration_s:.0f} s"
    lines = [
        f"marlcc-hil fleet  {clock}  collisions {collisions}",
        " car  speed m/s  gap m  lane cm  belief err cm  peers  lag ms  guard",
    ]
    for r in rows:
        lines.append(
            f"{r.car:4d}  {_fmt(r.speed_mps, '.2f', 9)}  {_fmt(r.gap_m, '.2f', 5)}  {_fmt(r.lane_offset_cm, '+.1f', 7)}"
            f"  {_fmt(r.belief_error_cm, '.1f', 13)}  {_fmt(r.peers_heard, 'd', 5)}  {_fmt(r.loop_lag_ms, '.1f', 6)}"
            f"  {('CONTACT' if r.stopped else (r.guard or '-'))}"
        )
    return "\n".join(lines)


def collect(fleet: Fleet) -> list[CarView]:
    """The current rows, from the world and the monitor's latest messages."""
    world = fleet.world
    track = world.track
    s, d, _ = track.to_track(world.x[:, 0], world.x[:, 1], world.x[:, 2])
    gap, _ = metrics.gaps_ahead(s, track.length_m, float(np.mean(world.params.length_m)))
    rows = []
    for car, rec in enumerate(fleet.records):
        err = None
        if rec.beliefs and world.truth.size:
            _, stamp, mean, _, _ = rec.beliefs[-1]
            wall_t = world.truth.wall_t
            at = min(int(np.searchsorted(wall_t, stamp)), wall_t.size - 1)  # the truth when the belief was stamped
            xt = world.truth.x[at, car]
            st, dt, _ = track.to_track(xt[0], xt[1], xt[2])
            e = metrics.belief_error(mean, np.array([st[0], dt[0], 0.0, 0.0, 0.0]), track.length_m)
            err = 100.0 * float(np.hypot(e[0], e[1]))
        heard = status_value(rec.status, "peers.heard")
        peers = sum(bool(h.get("alive")) for h in heard) if isinstance(heard, list) else None
        lag = status_value(rec.status, "loop.lag_s")
        rows.append(CarView(
            car=car, speed_mps=float(world.x[car, 3]), gap_m=float(gap[car]), lane_offset_cm=100.0 * float(d[car]),
            belief_error_cm=err, peers_heard=peers,
            loop_lag_ms=None if lag is None else 1000.0 * lag,
            guard=status_value(rec.status, "guard.state"),
            stopped=bool(world.stopped[car]),
        ))
    return rows


class LiveView:
    """Prints the view: redrawn in place on a terminal, else one block every `log_period_s`."""

    def __init__(self, stream: TextIO = sys.stdout, interactive: bool | None = None,
                 log_period_s: float = 10.0) -> None:
        self.stream = stream
        self.interactive = stream.isatty() if interactive is None else interactive
        self.log_period_s = log_period_s
        self._next_log = 0.0

    def __call__(self, fleet: Fleet, driving_s: float) -> None:
        if not self.interactive:
            if driving_s < self._next_log:
                return
            self._next_log = driving_s + self.log_period_s
        text = render(collect(fleet), driving_s, fleet.options.duration_s, len(fleet.world.collisions))
        if self.interactive:
            self.stream.write("\x1b[H\x1b[2J" + text + "\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

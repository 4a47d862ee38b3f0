"""Tracks: a centreline of straight lines and circular arcs, with a wall on each side of the lane.

A point is given in the track frame as (s, d, e_psi): arc length along the centreline, signed
lateral offset (left positive, REP-103) and heading error relative to the centreline tangent.
`to_world` and `curvature_at` are written against the array module (numpy or torch);
`to_track` (a projection with a search over segments) is numpy, for the car and the HIL world.

The two built-in maps: `ring` (a circular road, the platoon scenario) and `testbed`, the toy
figure-eight with one crossing that the HIL world and the trainer's testbed scenario both use. A user's
own layout comes from a TOML file (`shared.track_file`, `by_name("path.toml")`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

from marlcc.shared.xp import ops_for, wrap_angle


class Segment(NamedTuple):
    """One piece of centreline: a line (curvature 0) or an arc of constant curvature (left turn > 0)."""

    length_m: float
    curvature_per_m: float = 0.0


class TrackArrays(NamedTuple):
    """Per-segment start data as arrays of one array module (numpy, or torch in the trainer)."""

    s0: Any
    x0: Any
    y0: Any
    heading0: Any
    curvature: Any
    length: Any
    interior_edges: Any  # s0[1:], for the segment search
    total_length: float
    closed: bool


def segment_end(x0: float, y0: float, heading0: float, seg: Segment) -> tuple[float, float, float]:
    """World pose (x, y, heading) where `seg` ends when it starts at (x0, y0, heading0)."""
    half = 0.5 * seg.curvature_per_m * seg.length_m
    chord = seg.length_m * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    return (x0 + chord * math.cos(heading0 + half), y0 + chord * math.sin(heading0 + half),
            heading0 + seg.curvature_per_m * seg.length_m)


def _sinc(u: Any) -> Any:
    xp = ops_for(u)
    small = xp.abs(u) < 1e-6
    u_safe = xp.where(small, xp.ones_like(u), u)
    return xp.where(small, 1.0 - u * u / 6.0, xp.sin(u_safe) / u_safe)


def segment_index(arrays: TrackArrays, s: Any) -> Any:
    """Index of the segment holding along-track position s (already wrapped)."""
    return ops_for(s).searchsorted(arrays.interior_edges, s)


def wrap_s(arrays: TrackArrays, s: Any) -> Any:
    """s modulo the lap length on a closed track; unchanged on an open one."""
    if not arrays.closed:
        return s
    return s - arrays.total_length * ops_for(s).floor(s / arrays.total_length)


def to_world(arrays: TrackArrays, s: Any, d: Any) -> tuple[Any, Any, Any]:
    """World (x, y) of the track-frame point (s, d) and the centreline heading there."""
    xp = ops_for(s)
    s = wrap_s(arrays, s)
    i = segment_index(arrays, s)
    sigma = s - arrays.s0[i]
    k = arrays.curvature[i]
    th0 = arrays.heading0[i]
    half_turn = 0.5 * k * sigma
    chord = sigma * _sinc(half_turn)
    x_c = arrays.x0[i] + chord * xp.cos(th0 + half_turn)
    y_c = arrays.y0[i] + chord * xp.sin(th0 + half_turn)
    heading = th0 + k * sigma
    return x_c - d * xp.sin(heading), y_c + d * xp.cos(heading), heading


def curvature_at(arrays: TrackArrays, s: Any) -> Any:
    """Centreline curvature at s (piecewise constant)."""
    return arrays.curvature[segment_index(arrays, wrap_s(arrays, s))]


@dataclass(frozen=True)
class Track:
    """A lane: centreline segments from a start pose, a lane width, walls at +-width/2."""

    name: str
    segments: tuple[Segment, ...]
    lane_width_m: float
    start_xy: tuple[float, float] = (0.0, 0.0)
    start_heading_rad: float = 0.0
    closed: bool = False
    wall_step_m: float = field(default=0.25, compare=False)
    """Spacing of wall vertices along arcs (walls are polylines for ray casting)."""
    grid_s_m: tuple[float, ...] = field(default=(), compare=False)
    """The starting grid (along-track m of car 0, 1, ...) a track file gives; empty: evenly spaced, away from
    the crossings (`start_grid`)."""
    source: str = field(default="", compare=False)
    """The track file this map was read from ('' for the built-in maps): what a car's config names."""

    @cached_property
    def arrays(self) -> TrackArrays:
        s0, x0, y0, th0 = [0.0], [self.start_xy[0]], [self.start_xy[1]], [self.start_heading_rad]
        for seg in self.segments[:-1]:
            x, y, th = segment_end(x0[-1], y0[-1], th0[-1], seg)
            x0.append(x)
            y0.append(y)
            th0.append(th)
            s0.append(s0[-1] + seg.length_m)
        s0_arr = np.array(s0)
        return TrackArrays(
            s0=s0_arr,
            x0=np.array(x0),
            y0=np.array(y0),
            heading0=np.array(th0),
            curvature=np.array([seg.curvature_per_m for seg in self.segments]),
            length=np.array([seg.length_m for seg in self.segments]),
            interior_edges=s0_arr[1:].copy(),
            total_length=float(sum(seg.length_m for seg in self.segments)),
            closed=self.closed,
        )

    @property
    def length_m(self) -> float:
        return self.arrays.total_length

    @property
    def half_width_m(self) -> float:
        return 0.5 * self.lane_width_m

    def to_world(self, s: Any, d: Any) -> tuple[Any, Any, Any]:
        return to_world(self.arrays, s, d)

    def curvature_at(self, s: Any) -> Any:
        return curvature_at(self.arrays, s)

    def wrap_s(self, s: Any) -> Any:
        return wrap_s(self.arrays, s)

    def to_track(self, x: Any, y: Any, heading: Any | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project world points onto the centreline: (s, d, heading error).

        Every segment is tried; the nearest valid foot point wins. Where the lane crosses itself
        the car's heading (when given) picks the branch it is driving on.
        """
        px = np.atleast_1d(np.asarray(x, dtype=np.float64))[:, None]
        py = np.atleast_1d(np.asarray(y, dtype=np.float64))[:, None]
        a = self.arrays
        k = a.curvature[None, :]
        th0 = a.heading0[None, :]
        rel_x, rel_y = px - a.x0[None, :], py - a.y0[None, :]
        tx, ty = np.cos(th0), np.sin(th0)
        is_arc = np.abs(k) > 1e-12
        k_safe = np.where(is_arc, k, 1.0)
        # Lines: foot point along the tangent.
        sigma_line = rel_x * tx + rel_y * ty
        d_line = tx * rel_y - ty * rel_x
        # Arcs: angle around the centre, which lies 1/k along the start normal.
        cx, cy = -ty / k_safe, tx / k_safe  # centre relative to the segment start
        ox, oy = rel_x - cx, rel_y - cy
        start_angle = np.arctan2(-cy, -cx)
        swept = np.mod(np.sign(k_safe) * (np.arctan2(oy, ox) - start_angle), 2.0 * np.pi)
        radius = 1.0 / np.abs(k_safe)
        sigma_arc = swept * radius
        d_arc = np.sign(k_safe) * (radius - np.hypot(ox, oy))
        # A point just before an arc's start wraps to ~2*pi; measure it as a small negative sigma.
        sigma_arc = np.where(sigma_arc > 0.5 * (a.length[None, :] + 2.0 * np.pi * radius),
                             sigma_arc - 2.0 * np.pi * radius, sigma_arc)
        sigma = np.where(is_arc, sigma_arc, sigma_line)
        d = np.where(is_arc, d_arc, d_line)
        outside = np.maximum(0.0, np.maximum(-sigma, sigma - a.length[None, :]))
        cost = np.hypot(d, outside)
        seg_heading = th0 + k * np.clip(sigma, 0.0, a.length[None, :])
        if heading is not None:
            hd = np.atleast_1d(np.asarray(heading, dtype=np.float64))[:, None]
            # A branch running more than 60 degrees off the car's heading is the other road of a
            # crossing: it costs more than any offset inside the lane, and nothing otherwise.
            cost = cost + np.where(np.abs(wrap_angle(hd - seg_heading)) > np.pi / 3, self.lane_width_m, 0.0)
        best = np.argmin(cost, axis=1)
        rows = np.arange(px.shape[0])
        s = a.s0[best] + sigma[rows, best]
        d_best = d[rows, best]
        if self.closed:
            s = np.mod(s, a.total_length)
        err = (np.zeros_like(s) if heading is None
               else wrap_angle(np.atleast_1d(np.asarray(heading, dtype=np.float64)) - seg_heading[rows, best]))
        return s, d_best, err

    def centreline(self, step_m: float, offset_m: float = 0.0, phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """s samples (every step_m, shifted by phase*step) and world points at lateral offset."""
        count = max(2, int(math.ceil(self.length_m / step_m)))
        s = (np.arange(count + (0 if self.closed else 1)) + phase) * (self.length_m / count)
        x, y, _ = self.to_world(s, np.full_like(s, offset_m))
        return s, np.stack([x, y], axis=-1)

    @cached_property
    def walls(self) -> np.ndarray:
        """Wall segments [M, 4] as (x1, y1, x2, y2), both sides, open where another lane runs through."""
        _, centre = self.centreline(0.5 * self.wall_step_m)
        pieces = []
        for side in (-1.0, 1.0):
            _, pts = self.centreline(self.wall_step_m, side * self.half_width_m)
            if self.closed:
                pts = np.vstack([pts, pts[:1]])
            starts, ends = pts[:-1], pts[1:]
            mid = 0.5 * (starts + ends)
            dist = np.min(np.linalg.norm(mid[:, None, :] - centre[None, :, :], axis=-1), axis=1)
            keep = dist > 0.9 * self.half_width_m
            pieces.append(np.hstack([starts[keep], ends[keep]]))
        return np.vstack(pieces)

    @cached_property
    def conflict_points(self) -> tuple[tuple[float, float], ...]:
        """Where the centreline crosses itself: pairs (s_first, s_second) of the two passes."""
        s, pts = self.centreline(max(0.05, self.length_m / 2000.0), phase=0.5)
        if self.closed:
            pts, s = np.vstack([pts, pts[:1]]), np.append(s, s[0] + self.length_m)
        hits: list[tuple[float, float]] = []
        p, r = pts[:-1], pts[1:] - pts[:-1]
        for i in range(len(p)):
            q_minus_p = p - p[i]
            denom = r[i, 0] * r[:, 1] - r[i, 1] * r[:, 0]
            ok = np.abs(denom) > 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (q_minus_p[:, 0] * r[:, 1] - q_minus_p[:, 1] * r[:, 0]) / denom
                u = (q_minus_p[:, 0] * r[i, 1] - q_minus_p[:, 1] * r[i, 0]) / denom
            far = np.abs(s[:-1] - s[i]) > 2.0 * self.lane_width_m
            for j in np.nonzero(ok & far & (t >= 0) & (t < 1) & (u >= 0) & (u < 1) & (np.arange(len(p)) > i))[0]:
                s_i = s[i] + t[j] * (s[i + 1] - s[i])
                s_j = s[j] + u[j] * (s[j + 1] - s[j])
                hits.append((float(s_i % self.length_m), float(s_j % self.length_m)))
        return tuple(sorted(tuple(sorted(h)) for h in hits))


def ring(circumference_m: float = 230.0, lane_width_m: float = 3.6) -> Track:
    """A circular one-lane road (230 m is the classic 22-car stop-and-go experiment)."""
    radius = circumference_m / (2.0 * math.pi)
    return Track(
        name="ring",
        segments=(Segment(circumference_m, 1.0 / radius),),
        lane_width_m=lane_width_m,
        start_xy=(0.0, -radius),
        start_heading_rad=0.0,
        closed=True,
        wall_step_m=max(0.25, circumference_m / 160.0),
    )


def testbed(loop_radius_m: float = 1.2, lane_width_m: float = 0.6) -> Track:
    """The toy figure-eight: two 270-degree loops joined by straights that cross once at the origin.

    Starting at the crossing heading +45 degrees: a straight of one radius, a left loop, a straight
    of two radii back through the crossing, a right loop, and a last straight into the start.
    With a straight of exactly one radius the loops close (geometry in the module tests). The default
    (R = 1.2 m, lane 0.6 m) gives a 16.1 m lap inside 3.0 m x 6.4 m: room for five 1:10 cars.
    """
    r = loop_radius_m
    turn = 1.5 * math.pi * r
    return Track(
        name="testbed",
        segments=(
            Segment(r),
            Segment(turn, 1.0 / r),
            Segment(2.0 * r),
            Segment(turn, -1.0 / r),
            Segment(r),
        ),
        lane_width_m=lane_width_m,
        start_xy=(0.0, 0.0),
        start_heading_rad=math.pi / 4.0,
        closed=True,
        wall_step_m=0.1,
    )


def start_grid(track: Track, cars: int, candidates: int = 200) -> np.ndarray:
    """The starting grid [cars] (along-track m): the track file's `grid_s_m` when it has a place for every car,
    else evenly spaced positions phased to keep every car farthest from the crossings."""
    if len(track.grid_s_m) >= cars:
        return np.array(track.grid_s_m[:cars], dtype=float)
    spacing = track.length_m / cars
    conflicts = np.array([s for pair in track.conflict_points for s in pair])
    phases = np.linspace(0.0, spacing, candidates, endpoint=False)
    s = phases[:, None] + spacing * np.arange(cars)[None, :]
    if conflicts.size == 0:
        return s[0]
    lap = track.length_m
    dist = np.abs((s[:, :, None] - conflicts[None, None, :] + 0.5 * lap) % lap - 0.5 * lap)
    return s[int(np.argmax(dist.min(axis=(1, 2))))]


TRACKS = {"ring": ring, "testbed": testbed}
"""Map name -> factory with defaults: the built-in names a car's config may give (or a track file)."""


def by_name(name: str) -> Track:
    """The named built-in map, or the map of a track file (a path ending in .toml, `shared.track_file`);
    a ValueError that lists the known names, or the file's one-line error."""
    if name.endswith(".toml"):
        from marlcc.shared.track_file import load_track

        return load_track(name)
    try:
        return TRACKS[name]()
    except KeyError:
        raise ValueError(f"unknown track {name!r}; known: {', '.join(sorted(TRACKS))}, or a track file "
                         "(.toml)") from None

"""Tracks from TOML files: a user's own layout of lines and arcs, validated with one-line errors.

    name = "oval_chicane"
    lane_width_m = 0.6             # walls at +-width/2 from the centreline
    closed = true                  # a lap: the last segment must end where the first starts
    start = { x_m = 0.0, y_m = 0.0, heading_deg = 0.0 }    # optional: the centreline's start pose
    wall_step_m = 0.1              # optional: wall vertex spacing along arcs (ray casting)
    grid_s_m = [0.0, 3.1, 6.2]     # optional: the starting grid, along-track m of car 0, 1, ...
    segments = [
      { line_m = 0.5 },                          # a straight
      { arc_radius_m = 1.5, arc_deg = 30.0 },    # an arc: + turns left, - right
    ]

Crossings need no key: where the centreline crosses itself (`Track.conflict_points`) is found from
the geometry. `load_track(path)` gives a `shared.track.Track` (its `source` is the file), and
`shared.track.by_name` takes a path ending in `.toml` wherever a map name is asked for (the car's
`car.track`, `marlcc-hil fleet --track`, `marlcc-train train --track`). The shipped maps exist as
files too (`shared/tracks/`: testbed, ring, and the example `oval_chicane`).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

from marlcc.shared.track import Segment, Track, segment_end

TRACKS_DIR = Path(__file__).resolve().parent / "tracks"
"""The shipped track files."""
CLOSURE_TOLERANCE_M = 0.01
CLOSURE_TOLERANCE_RAD = math.radians(0.5)
_TOP_KEYS = {"name", "lane_width_m", "closed", "start", "wall_step_m", "grid_s_m", "segments"}


class TrackFileError(ValueError):
    """A bad track file: one line naming the file and the key."""


def _number(where: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TrackFileError(f"{where}: expected a number, got {value!r}")
    if positive and value <= 0:
        raise TrackFileError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _segment(where: str, item: Any, half_width_m: float) -> Segment:
    if not isinstance(item, dict):
        raise TrackFileError(f"{where}: expected a table like {{ line_m = 1.0 }}, got {item!r}")
    keys = set(item)
    if keys == {"line_m"}:
        return Segment(_number(f"{where}.line_m", item["line_m"], positive=True))
    if keys == {"arc_radius_m", "arc_deg"}:
        radius = _number(f"{where}.arc_radius_m", item["arc_radius_m"], positive=True)
        angle = _number(f"{where}.arc_deg", item["arc_deg"])
        if radius <= half_width_m:
            raise TrackFileError(f"{where}.arc_radius_m: must exceed half the lane width ({half_width_m:g} m), "
                                 f"got {radius:g} (the inner wall would fold)")
        if angle == 0 or abs(angle) > 360:
            raise TrackFileError(f"{where}.arc_deg: must be in [-360, 360] and not 0, got {angle:g}")
        return Segment(radius * math.radians(abs(angle)), math.copysign(1.0 / radius, angle))
    raise TrackFileError(f"{where}: give either line_m, or arc_radius_m and arc_deg; got keys {sorted(keys)}")


def end_pose(track: Track) -> tuple[float, float, float]:
    """World (x, y, heading) where the last segment ends (the closure check of a closed track)."""
    a = track.arrays
    return segment_end(float(a.x0[-1]), float(a.y0[-1]), float(a.heading0[-1]), track.segments[-1])


def parse_track(data: dict[str, Any], source: str = "<track>") -> Track:
    """A validated Track from a track file's parsed TOML (`source` names it in errors)."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise TrackFileError(f"{source}: unknown key {sorted(unknown)[0]!r}; known: {', '.join(sorted(_TOP_KEYS))}")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise TrackFileError(f"{source}: name: expected a non-empty string, got {name!r}")
    if "lane_width_m" not in data:
        raise TrackFileError(f"{source}: lane_width_m is missing")
    width = _number(f"{source}: lane_width_m", data["lane_width_m"], positive=True)
    closed = data.get("closed", True)
    if not isinstance(closed, bool):
        raise TrackFileError(f"{source}: closed: expected true or false, got {closed!r}")
    start = data.get("start", {})
    if not isinstance(start, dict) or set(start) - {"x_m", "y_m", "heading_deg"}:
        raise TrackFileError(f"{source}: start: expected {{ x_m, y_m, heading_deg }}, got {start!r}")
    x0, y0 = (_number(f"{source}: start.{k}", start.get(k, 0.0)) for k in ("x_m", "y_m"))
    heading0 = math.radians(_number(f"{source}: start.heading_deg", start.get("heading_deg", 0.0)))
    segments = data.get("segments")
    if not isinstance(segments, list) or not segments:
        raise TrackFileError(f"{source}: segments: expected a non-empty list of {{ line_m }} / "
                             "{ arc_radius_m, arc_deg } tables")
    parsed = tuple(_segment(f"{source}: segments[{i}]", item, 0.5 * width) for i, item in enumerate(segments))
    step = _number(f"{source}: wall_step_m", data.get("wall_step_m", 0.25), positive=True)
    track = Track(name=name.strip(), segments=parsed, lane_width_m=width, start_xy=(x0, y0),
                  start_heading_rad=heading0, closed=closed, wall_step_m=step, source=source)
    if closed:
        x1, y1, h1 = end_pose(track)
        gap = math.hypot(x1 - x0, y1 - y0)
        turn = abs((h1 - heading0 + math.pi) % (2 * math.pi) - math.pi)
        if gap > CLOSURE_TOLERANCE_M or turn > CLOSURE_TOLERANCE_RAD:
            raise TrackFileError(f"{source}: closed track does not close: the last segment ends {gap * 100:.1f} cm "
                                 f"and {math.degrees(turn):.2f} deg from the start (at most "
                                 f"{CLOSURE_TOLERANCE_M * 100:g} cm and {math.degrees(CLOSURE_TOLERANCE_RAD):g} deg)")
    grid = data.get("grid_s_m", [])
    if not isinstance(grid, list):
        raise TrackFileError(f"{source}: grid_s_m: expected a list of along-track positions, got {grid!r}")
    values = tuple(_number(f"{source}: grid_s_m[{i}]", v) for i, v in enumerate(grid))
    for i, v in enumerate(values):
        if not 0.0 <= v < track.length_m:
            raise TrackFileError(f"{source}: grid_s_m[{i}]: {v:g} is not on the track (0 to {track.length_m:.2f} m)")
    return dataclasses.replace(track, grid_s_m=values)


def load_track(path: str | Path) -> Track:
    """The Track of a TOML track file (TrackFileError: one line naming the file and the key)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise TrackFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TrackFileError(f"{path}: not TOML: {exc}") from None
    return parse_track(data, str(path.resolve()))

"""Training curves over seeds with confidence bands (PNG), from `marlcc-train train` progress.csv files.

Runs are grouped by label (scenario, algorithm and ablation tags, read from the run's args.json,
else the folder name without its `_s<seed>` suffix); each seed is interpolated onto a common
frame grid, and the band is the 95 % Student-t confidence interval of the mean over seeds.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
import re
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

T_95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26}
"""Two-sided 95 % Student-t quantiles by degrees of freedom (1.96 beyond)."""


def read_curve(path: pathlib.Path, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(global_step, metric) of one progress.csv, rows where the metric is a finite number."""
    steps, vals = [], []
    with path.open() as fh:
        for row in csv.DictReader(fh):
            try:
                x, y = float(row["global_step"]), float(row[metric])
            except (KeyError, ValueError):
                continue
            if math.isfinite(y):
                steps.append(x)
                vals.append(y)
    return np.asarray(steps), np.asarray(vals)


def run_label(csv_path: pathlib.Path) -> str:
    args_path = csv_path.parent / "args.json"
    if args_path.exists():
        a = json.loads(args_path.read_text())
        tags = [t for t, k in (("no-shapley", "no_shapley"), ("no-belief", "no_belief"), ("no-dgc", "no_dgc"))
                if a.get(k)]
        if a.get("upstream_credit"):
            tags.append(f"upstream-{a['upstream_credit']}")
        return " ".join([a["scenario"], a["algorithm"], *tags])
    return re.sub(r"_s\d+$", "", csv_path.parent.name)


def mean_band(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 100
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid, mean, half-width of the 95 % CI) of curves interpolated on their common frame range."""
    curves = [c for c in curves if c[0].size > 0]
    if not curves:
        raise ValueError("no finite points to plot")
    lo = max(c[0][0] for c in curves)
    hi = min(c[0][-1] for c in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    n = ys.shape[0]
    half = T_95.get(n - 1, 1.96) * ys.std(0, ddof=1) / math.sqrt(n) if n > 1 else np.zeros_like(grid)
    return grid, ys.mean(0), half


def plot_curves(csv_paths: Iterable[pathlib.Path], out: pathlib.Path, metric: str = "episode_return",
                title: str | None = None, references: Mapping[str, Mapping[str, float]] | None = None,
                ylim: tuple[float, float] | None = None, labels: Mapping[pathlib.Path, str] | None = None
                ) -> dict[str, int]:
    """Write a PNG of `metric` against frames, one line + band per label, and a dashed horizontal line per
    reference (scenario -> label -> value, e.g. {"testbed": {"CACC": 161.2}}), within `ylim` if given; returns
    seeds per label. `labels` (path -> "scenario method ...") overrides the labels read from the runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for path in csv_paths:
        label = (labels or {}).get(pathlib.Path(path)) or run_label(pathlib.Path(path))
        groups[label].append(read_curve(pathlib.Path(path), metric))
    if not groups:
        raise ValueError("no progress.csv given")
    references = references or {}
    scenarios = sorted({label.split()[0] for label in groups})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for label in sorted(lbl for lbl in groups if lbl.split()[0] == scenario):
            if not any(c[0].size for c in groups[label]):
                ax.plot([], [], label=f"{label.split(' ', 1)[1]}: no finished episode yet")
                continue
            grid, mean, half = mean_band(groups[label])
            line = ax.plot(grid, mean, label=f"{label.split(' ', 1)[1]} (n={len(groups[label])})")[0]
            ax.fill_between(grid, mean - half, mean + half, color=line.get_color(), alpha=0.2)
        for k, (name, value) in enumerate(references.get(scenario, {}).items()):
            ax.axhline(value, linestyle=("--", ":", "-.")[k % 3], color="black", linewidth=1.0,
                       label=f"{name} ({value:.1f})")
        if ylim is not None:  # early, collapsing runs can stretch the axis far beyond where the curves end
            ax.set_ylim(*ylim)
        ax.set_title(scenario if title is None else f"{title}: {scenario}")
        ax.set_xlabel("environment frames")
        ax.set_ylabel(metric.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return {k: len(v) for k, v in groups.items()}


def plot_track(track, out: pathlib.Path, grid_s: Sequence[float] = ()) -> pathlib.Path:
    """A PNG of a `shared.track.Track`: the walls (grey, as the HIL plot draws them), the centre line with the
    direction of travel, the crossings (red) and the starting grid (numbered dots); returns `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    for x1, y1, x2, y2 in track.walls:
        ax.plot([x1, x2], [y1, y2], color="0.45", lw=1.5)
    _, centre = track.centreline(min(0.05, track.length_m / 400))
    ax.plot(centre[:, 0], centre[:, 1], color="0.75", lw=0.8, ls="--")
    arrows = np.linspace(0.0, track.length_m, 12, endpoint=False)
    x, y, heading = track.to_world(arrows, np.zeros_like(arrows))
    ax.quiver(x, y, np.cos(heading), np.sin(heading), color="0.3", scale=30, width=0.004)
    for a, _ in track.conflict_points:
        cx, cy, _ = track.to_world(np.array(a), np.array(0.0))
        ax.plot(float(cx), float(cy), "o", ms=12, mfc="none", mec="tab:red")
    if len(grid_s):
        gx, gy, _ = track.to_world(np.asarray(grid_s, float), np.zeros(len(grid_s)))
        ax.plot(gx, gy, "o", color="tab:blue")
        for k, (px, py) in enumerate(zip(gx, gy, strict=True)):
            ax.annotate(str(k), (px, py), textcoords="offset points", xytext=(4, 4), fontsize=8, color="tab:blue")
    source = f" ({pathlib.Path(track.source).name})" if track.source else ""
    ax.set_title(f"{track.name}{source}: lap {track.length_m:.2f} m, lane {track.lane_width_m:g} m, "
                 f"{len(track.conflict_points)} crossing(s)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out

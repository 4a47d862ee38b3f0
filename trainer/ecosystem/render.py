"""Top view of one env of `FleetEnv` as an RGB array: the walls as the HIL plot draws them
(`vehicle.hil_sim.report.write_plot`: grey lines from each route's `Track.walls`) and every car's footprint
at its true pose (learners blue, human-driven orange, scripted green)."""

from __future__ import annotations

import numpy as np

from marlcc.trainer.sim.env import FleetEnv

COLOURS = {"learner": "tab:blue", "human": "tab:orange", "scripted": "tab:green"}


def top_view(fleet: FleetEnv, env_index: int = 0, size_px: int = 480) -> np.ndarray:
    """[size_px, size_px, 3] uint8 image of env `env_index` (matplotlib's Agg canvas, no window)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    if not 0 <= env_index < fleet.num_envs:
        raise ValueError(f"env_index must be in [0, {fleet.num_envs}), got {env_index}")
    st, sc = fleet.state, fleet.scenario
    x, y, heading = (t[env_index].detach().cpu().numpy() for t in fleet.routes.pose(st.z, st.route))
    human = st.human[env_index].cpu().numpy()
    scripted = st.scripted[env_index].cpu().numpy()
    fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
    for track in sc.routes:
        for x1, y1, x2, y2 in track.walls:
            ax.plot([x1, x2], [y1, y2], color="0.6", lw=1.0)
    half_l, half_w = 0.5 * sc.vehicle.length_m, 0.5 * sc.vehicle.width_m
    corners = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    for i in range(fleet.num_agents):
        c, s = np.cos(heading[i]), np.sin(heading[i])
        pts = corners @ np.array([[c, s], [-s, c]]) + np.array([x[i], y[i]])
        kind = "scripted" if scripted[i] else "human" if human[i] else "learner"
        ax.add_patch(Polygon(pts, closed=True, color=COLOURS[kind]))
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"{sc.name}  t = {float(st.t[env_index]) * sc.dt_s:.2f} s", fontsize=9)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()

"""An outside judge: an exported policy driving in SUMO (`marlcc-train evaluate --sumo`).

The ring of the `ring` scenario (22 cars on 230 m, the classic stop-and-go experiment) is built as a SUMO
network: four arcs of a circle of that circumference, one lane. The cars start where the scenario's own
`spawn` puts them (seeded), with its humans and its scripted leader:

- humans: SUMO's own IDM (`carFollowModel="IDM"`, Flow's ring parameters: accel 1, decel 1.5, minGap 2,
  tau 1, 30 m/s desired speed); SUMO moves them, not this project;
- the leader: the scenario's speed dip (3 m/s at 10-14 s), through SUMO's safe-speed checks;
- the connected cars, one of:
  - `policy`: the ONNX model, its observation built from SUMO's state through `shared.scene.build` (the
    layout the car and the trainer use), its along-track action applied as the next speed (SUMO's own
    checks off: speed mode 0, so SUMO does not brake for it);
  - `barrier`: the model's barrier baseline (`evaluate.onnx_barrier_policy`: full along-track demand through
    the safety layer the `--onnx` model was trained behind), the same way: what the policy would drive if it
    always pushed;
  - `cacc`: this project's CACC (`shared.controllers`) on the same observation, the same way;
  - `sumo-idm`: SUMO's IDM, like the humans (an all-human ring, the leader aside);
  - `sumo-cacc`: SUMO's own CACC model (`carFollowModel="CACC"`, its defaults; headway 0.6 s as ours).

What the policy sees is SUMO's truth: belief means from the SUMO state (on the lane centre, no heading error),
a constant small belief standard deviation, noise-free ultrasonic ranges ray-cast against the ring's walls and
the other cars' footprints (`shared.sensors`), every car's state as a message of one step's age. Sensing and
filter errors are the trainer's and the HIL fleet's business; this judge asks whether the driving carries over
to another simulator's traffic. The metrics are SUMO's: the mean speed, the standard deviation of the speeds
across cars at each time (its mean and maximum), stops, collisions (SUMO's collision detection, action warn)
and the smallest gap.
"""

from __future__ import annotations

import math
import tempfile
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marlcc.shared import controllers, estimation, scene, sensors
from marlcc.shared.sensors import ULTRASONIC_MAX_M

CONTROLLERS = ("policy", "barrier", "cacc", "sumo-idm", "sumo-cacc")
NEEDS_MODEL = ("policy", "barrier")
"""The controllers that need --onnx (the model, or the safety layer it was trained behind)."""
EDGES = 4
BELIEF_STD = (0.05, 0.02, 0.02, 0.05, 0.02)
"""The belief standard deviation the policy is shown (the simulator's initial belief spread)."""
HUMAN_VTYPE = {"accel": 1.0, "decel": 1.5, "minGap": 2.0, "tau": 1.0, "maxSpeed": 30.0, "delta": 4.0}
"""Flow's ring IDM humans."""
STOPPED_MPS = 0.1


class SumoError(RuntimeError):
    pass


def _sumo():
    try:
        import libsumo
        import sumo
    except ImportError as err:
        raise SumoError("SUMO is not installed: pip install 'marlcc[judge]' (eclipse-sumo, libsumo)") from err
    return libsumo, Path(sumo.SUMO_HOME)


# ---------------------------------------------------------------- the network and the cars


def ring_points(circumference_m: float, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of along-ring positions on `shared.track.ring`'s circle (start (0, -R), counter-clockwise)."""
    r = circumference_m / (2.0 * math.pi)
    theta = np.asarray(s_m, dtype=np.float64) / r - 0.5 * math.pi
    return r * np.cos(theta), r * np.sin(theta)


def network_xml(circumference_m: float, shape_points: int = 16) -> tuple[str, str]:
    """(nodes, edges) plain XML of the ring: EDGES arcs of length circumference / EDGES."""
    quarter = circumference_m / EDGES
    x, y = ring_points(circumference_m, np.arange(EDGES) * quarter)
    nodes = "".join(f'<node id="n{k}" x="{x[k]:.4f}" y="{y[k]:.4f}"/>' for k in range(EDGES))
    edges = []
    for k in range(EDGES):
        s = k * quarter + np.linspace(0.0, quarter, shape_points + 2)[1:-1]
        px, py = ring_points(circumference_m, s)
        shape = " ".join(f"{a:.4f},{b:.4f}" for a, b in zip(px, py, strict=True))
        edges.append(f'<edge id="e{k}" from="n{k}" to="n{(k + 1) % EDGES}" numLanes="1" speed="40" '
                     f'length="{quarter:.4f}" shape="{x[k]:.4f},{y[k]:.4f} {shape} '
                     f'{x[(k + 1) % EDGES]:.4f},{y[(k + 1) % EDGES]:.4f}"/>')
    return f"<nodes>{nodes}</nodes>", f"<edges>{''.join(edges)}</edges>"


@dataclass(frozen=True)
class Fleet:
    """The cars of one run, from the scenario's spawn (one episode)."""

    s_m: np.ndarray
    speed_mps: np.ndarray
    human: np.ndarray
    scripted: np.ndarray

    @property
    def connected(self) -> np.ndarray:
        return ~(self.human | self.scripted)


def fleet_from_scenario(scenario, seed: int) -> Fleet:
    spawn = scenario.spawn(np.random.default_rng(seed), 1)
    order = np.argsort(spawn.s_m[0], kind="stable")  # car ids in ring order (SUMO sorts its insertions by time)
    return Fleet(spawn.s_m[0][order], spawn.speed_mps[0][order], spawn.human[0][order], spawn.scripted[0][order])


def routes_xml(fleet: Fleet, circumference_m: float, controller: str, length_m: float, laps: int = 60) -> str:
    """vTypes, one looping route per start edge, and the cars (inserted at t=0 where the spawn put them)."""
    quarter = circumference_m / EDGES
    human = " ".join(f'{k}="{v}"' for k, v in HUMAN_VTYPE.items())
    ours = 'carFollowModel="IDM" accel="9" decel="9" emergencyDecel="9" minGap="0.5"'
    connected = {"policy": ours, "barrier": ours, "cacc": ours,
                 "sumo-idm": f'carFollowModel="IDM" {human}',
                 "sumo-cacc": 'carFollowModel="CACC" accel="3.5" decel="4.5" minGap="2" tau="0.6" maxSpeed="30"'}
    types = (f'<vType id="human" length="{length_m}" {human}/>'
             f'<vType id="leader" length="{length_m}" {human}/>'
             f'<vType id="connected" length="{length_m}" {connected[controller]}/>')
    routes = "".join(f'<route id="r{k}" edges="{" ".join(f"e{(k + j) % EDGES}" for j in range(EDGES * laps))}"/>'
                     for k in range(EDGES))
    cars = []
    for i, (s, v) in enumerate(zip(fleet.s_m, fleet.speed_mps, strict=True)):
        edge = int(s // quarter) % EDGES
        kind = "leader" if fleet.scripted[i] else "human" if fleet.human[i] else "connected"
        cars.append(f'<vehicle id="c{i}" type="{kind}" route="r{edge}" depart="0" departPos="{s - edge * quarter:.4f}" '
                    f'departSpeed="{v:.4f}" insertionChecks="none"/>')
    return f"<routes>{types}{routes}{''.join(cars)}</routes>"


# ---------------------------------------------------------------- observations from SUMO's state


@dataclass
class Sensing:
    """What the connected cars' ranges were at the last range tick (10 Hz)."""

    front: np.ndarray
    closing: np.ndarray
    ranges: np.ndarray
    """[K, 3] front, left, right."""
    wall_front: np.ndarray


def ring_states(s_m: np.ndarray, v_mps: np.ndarray, circumference_m: float) -> np.ndarray:
    """Track-frame states [N, 5] of cars on the lane centre: (s, 0, 0, v, v / R)."""
    z = np.zeros((len(s_m), 5))
    z[:, 0], z[:, 3], z[:, 4] = s_m, v_mps, v_mps * (2.0 * math.pi / circumference_m)
    return z


def sense(z: np.ndarray, egos: np.ndarray, atlas: scene.RouteAtlas, walls: tuple, mounts, params) -> tuple:
    """(ranges [K, 5] against walls and the other cars, front range against the walls alone [K]) of cars egos."""
    x, y, heading = atlas.pose(z, np.zeros(len(z), dtype=np.int64))
    ox, oy, ang = sensors.beam_origins(x[egos], y[egos], heading[egos], mounts)
    boxes = sensors.box_edges(x, y, heading, params.length_m, params.width_m)  # [N, 4] each
    out = []
    for k, ego in enumerate(egos):
        others = np.arange(len(z)) != ego
        segs = tuple(np.concatenate([w, b[others].ravel()]) for w, b in zip(walls, boxes, strict=True))
        out.append(sensors.cast_ranges(ox[k], oy[k], ang[k], segs))
    front = sensors.cast_ranges(ox[:, :1], oy[:, :1], ang[:, :1], walls)[:, 0]
    return np.array(out), front


def observations(z: np.ndarray, egos: np.ndarray, sensing: Sensing, nu_prev: np.ndarray, dt_s: float,
                 atlas: scene.RouteAtlas, target_speed_mps: float, length_m: float, ref_offset_m: float,
                 zone_m: float) -> np.ndarray:
    """Encoded observations [K, LAYOUT.size] of cars egos from the states z [N, 5] (`shared.scene.build`)."""
    n, k = len(z), len(egos)
    mean = z[egos]
    std = np.broadcast_to(np.asarray(BELIEF_STD), mean.shape)
    other = np.broadcast_to(z, (k, n, 5))
    other_var = np.broadcast_to(np.asarray(BELIEF_STD) ** 2, (k, n, 5))
    valid = np.arange(n)[None, :] != egos[:, None]
    route = np.zeros(k, dtype=np.int64)
    obs, _, _, _ = scene.build(mean, std, route, sensing.ranges, sensing.wall_front, sensing.closing, other,
                               other_var, np.zeros((k, n), dtype=np.int64), np.full((k, n), dt_s), valid, nu_prev,
                               target_speed_mps, length_m, ref_offset_m, atlas, None, zone_m,
                               estimation.NOISE.range_std_m)
    return obs


# ---------------------------------------------------------------- one run


@dataclass
class RunResult:
    controller: str
    seed: int
    duration_s: float
    cars: int
    connected: int
    mean_speed_mps: float
    speed_std_mean_mps: float
    """The standard deviation of the speeds across cars at each time, averaged over time."""
    speed_std_max_mps: float
    stopped_fraction: float
    """Car-samples below STOPPED_MPS."""
    collisions: int
    min_gap_m: float
    warmup_s: float
    series: dict[str, list[float]] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d.pop("series")
        return d


def run(controller: str, policy_path: str | None = None, duration_s: float = 60.0, seed: int = 1000,
        warmup_s: float = 0.0, workdir: str | Path | None = None, keep_series: bool = False) -> RunResult:
    """One SUMO run of the ring scenario with the connected cars driven by `controller` (module docstring)."""
    if controller not in CONTROLLERS:
        raise SumoError(f"unknown SUMO controller {controller!r}; one of {', '.join(CONTROLLERS)}")
    from marlcc.trainer.scenarios import registry
    from marlcc.trainer.sim.sensing import mounts_for

    libsumo, home = _sumo()
    sc = registry.make("ring")
    circumference = sc.routes[0].length_m
    params, ctrl = sc.vehicle, sc.control_params()
    fleet = fleet_from_scenario(sc, seed)
    policy = None
    if controller in NEEDS_MODEL:
        if policy_path is None:
            raise SumoError(f"the {controller} controller needs --onnx MODEL")
        from marlcc.trainer.evaluate import onnx_barrier_policy, onnx_policy

        try:
            policy = (onnx_policy if controller == "policy" else onnx_barrier_policy)(str(policy_path))
        except ValueError as err:
            raise SumoError(str(err)) from None
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() if workdir is None else nullcontext(str(workdir)) as tmp:
        tmp = Path(tmp)
        nodes, edges = network_xml(circumference)
        (tmp / "ring.nod.xml").write_text(nodes)
        (tmp / "ring.edg.xml").write_text(edges)
        _netconvert(home, tmp)
        (tmp / "ring.rou.xml").write_text(routes_xml(fleet, circumference, controller, params.length_m))
        libsumo.start(["sumo", "-n", str(tmp / "ring.net.xml"), "-r", str(tmp / "ring.rou.xml"),
                       "--step-length", str(sc.dt_s), "--collision.action", "warn", "--collision.check-junctions",
                       "--no-step-log", "--no-warnings", "--seed", str(seed), "--default.action-step-length",
                       str(sc.dt_s)])
        try:
            return _drive(libsumo, controller, policy, sc, fleet, params, ctrl, mounts_for(params), duration_s,
                          warmup_s, seed, keep_series)
        finally:
            libsumo.close()


def _drive(traci, controller, policy, sc, fleet: Fleet, params, ctrl, mounts, duration_s, warmup_s, seed,
           keep_series) -> RunResult:
    import torch

    circumference = sc.routes[0].length_m
    quarter = circumference / EDGES
    atlas = scene.RouteAtlas.single(sc.routes[0])
    walls = estimation.wall_segments(sc.routes[0].walls)
    ids = [f"c{i}" for i in range(len(fleet.s_m))]
    traci.simulationStep()  # insert everyone
    missing = sorted(set(ids) - set(traci.vehicle.getIDList()))
    if missing:
        raise SumoError(f"SUMO did not insert {missing}")
    ours = controller in (*NEEDS_MODEL, "cacc")
    egos = np.nonzero(fleet.connected)[0]
    leader = [ids[i] for i in np.nonzero(fleet.scripted)[0]]
    if ours:
        for i in egos:
            traci.vehicle.setSpeedMode(ids[i], 0)
    dt = sc.dt_s
    range_period = max(1, int(round(1.0 / (sensors.ULTRASONIC_RATE_HZ * dt))))
    nu_prev = np.zeros((len(egos), 2))
    sensing = None
    speeds, stds, gaps, collided = [], [], [], set()
    steps = int(round(duration_s / dt))
    for step in range(steps):
        t = step * dt
        s = np.array([_ring_s(traci, v, quarter) for v in ids])
        v = np.array([traci.vehicle.getSpeed(v) for v in ids])
        for name in leader:
            traci.vehicle.setSpeed(name, float(sc.scripted_speed(np.array([t]))[0]))
        if ours:
            z = ring_states(s, v, circumference)
            if sensing is None or step % range_period == 0:
                ranges, wall_front = sense(z, egos, atlas, walls, mounts, params)
                front = ranges[:, 0]
                closing = np.zeros_like(front)
                if sensing is not None:
                    both = (sensing.front < ULTRASONIC_MAX_M) & (front < ULTRASONIC_MAX_M)
                    closing = np.where(both, (sensing.front - front) / (range_period * dt), 0.0)
                sensing = Sensing(front, closing, ranges[:, [0, 3, 4]], wall_front)
            obs = observations(z, egos, sensing, nu_prev, dt, atlas, sc.target_speed_mps, params.length_m,
                               params.ref_offset_m, ctrl.zone_m)
            if policy is not None:
                nu = policy(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
            else:
                speed, gap, close, present = controllers.leader_terms(obs, ctrl)
                nu = np.stack([controllers.cacc_along(speed, gap, close, present, sc.target_speed_mps, ctrl),
                               np.zeros(len(egos))], axis=-1)
            nu_prev = nu
            for k, i in enumerate(egos):
                traci.vehicle.setSpeed(ids[i], float(max(v[i] + nu[k, 0] * dt, 0.0)))
        traci.simulationStep()
        for c in traci.simulation.getCollisions():
            collided.update((c.collider, c.victim))
        if t >= warmup_s:
            speeds.append(v)
            stds.append(float(np.std(v)))
            order = np.argsort(s)
            ahead = np.roll(order, -1)
            gap = np.mod(s[ahead] - s[order], circumference) - params.length_m
            gaps.append(float(gap.min()))
    speeds_a = np.array(speeds)
    result = RunResult(controller, seed, duration_s, len(ids), int(len(egos)), float(speeds_a.mean()),
                       float(np.mean(stds)), float(np.max(stds)), float(np.mean(speeds_a < STOPPED_MPS)),
                       len(collided), float(np.min(gaps)), warmup_s)
    if keep_series:
        result.series = {"mean_speed_mps": speeds_a.mean(axis=1).tolist(), "speed_std_mps": stds, "min_gap_m": gaps}
    return result


def _ring_s(traci, vid: str, quarter: float) -> float:
    edge = traci.vehicle.getRoadID(vid)
    k = int(edge[1:]) if edge.startswith("e") else 0
    return k * quarter + traci.vehicle.getLanePosition(vid)


def _netconvert(home: Path, tmp: Path) -> None:
    import subprocess

    binary = home / "bin" / "netconvert"
    cmd = [str(binary), "-n", str(tmp / "ring.nod.xml"), "-e", str(tmp / "ring.edg.xml"), "-o",
           str(tmp / "ring.net.xml"), "--no-internal-links", "--no-turnarounds", "--offset.disable-normalization",
           "--no-warnings"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise SumoError(f"netconvert failed: {proc.stderr[-400:]}")


def judge(controllers_: tuple[str, ...], policy_path: str | None, duration_s: float, seeds: list[int],
          warmup_s: float = 0.0, progress=None) -> list[RunResult]:
    """Every controller at every seed (the first seed's time series kept for the plot)."""
    out = []
    for c in controllers_:
        for s in seeds:
            out.append(run(c, policy_path, duration_s, s, warmup_s, keep_series=s == seeds[0]))
            if progress is not None:
                progress(out[-1])
    return out


def judge_cli(ns) -> dict[str, Any]:
    """`marlcc-train evaluate --sumo`: the controllers asked for (or all that apply) at --episodes seeds."""
    if ns.checkpoint is not None:
        raise SumoError("the SUMO judge runs exported models: --onnx MODEL (marlcc-train export makes one)")
    if ns.onnx is not None:
        from marlcc.shared import policy_meta
        from marlcc.trainer.export import load_policy

        session, _ = load_policy(ns.onnx)
        scenario = session.get_modelmeta().custom_metadata_map.get(policy_meta.SCENARIO, "testbed")
        if scenario != "ring":
            raise SumoError(f"{ns.onnx} was trained on {scenario}; the SUMO judge has the ring network only")
    chosen = tuple(ns.sumo_controllers or (NEEDS_MODEL if ns.onnx is not None else ())
                   + ("cacc", "sumo-idm", "sumo-cacc"))
    unknown = [c for c in chosen if c not in CONTROLLERS]
    if unknown:
        raise SumoError(f"unknown SUMO controllers {unknown}; known: {', '.join(CONTROLLERS)}")
    needing = [c for c in chosen if c in NEEDS_MODEL]
    if needing and ns.onnx is None:
        raise SumoError(f"the {'/'.join(needing)} controller needs --onnx MODEL")
    seeds = list(range(ns.seed, ns.seed + ns.episodes))

    def progress(r: RunResult) -> None:
        print(f"  {r.controller:<10} seed {r.seed}: mean speed {r.mean_speed_mps:.2f} m/s, speed std "
              f"{r.speed_std_mean_mps:.2f} (max {r.speed_std_max_mps:.2f}), {r.collisions} collisions, "
              f"min gap {r.min_gap_m:.2f} m", flush=True)

    results = judge(chosen, None if ns.onnx is None else str(ns.onnx), ns.sumo_seconds, seeds, progress=progress)
    if ns.plot is not None:
        plot(results, ns.plot)
    return {"judge": "sumo", "policy": None if ns.onnx is None else str(ns.onnx), "scenario": "ring",
            "seconds": ns.sumo_seconds, "seeds": seeds, "runs": [r.row() for r in results],
            "series": {r.controller: r.series for r in results if r.series}, "table": format_table(results)}


def plot(results: list[RunResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_v, ax_s) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for r in results:
        if not r.series:
            continue
        t = np.arange(len(r.series["mean_speed_mps"])) * (r.duration_s / max(len(r.series["mean_speed_mps"]), 1))
        ax_v.plot(t, r.series["mean_speed_mps"], label=r.controller)
        ax_s.plot(t, r.series["speed_std_mps"], label=r.controller)
    ax_v.set_ylabel("mean speed, m/s")
    ax_s.set_ylabel("speed std across cars, m/s")
    ax_s.set_xlabel("time, s")
    ax_v.legend()
    ax_v.set_title(f"SUMO ring, 22 cars (seed {results[0].seed})")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(results: list[RunResult]) -> str:
    rows = [f"{'controller':<10} {'seeds':>5} {'mean v m/s':>10} {'std(v) mean':>11} {'std(v) max':>10} "
            f"{'stopped':>8} {'collisions':>10} {'min gap m':>9}"]
    for c in dict.fromkeys(r.controller for r in results):
        rs = [r for r in results if r.controller == c]
        rows.append(f"{c:<10} {len(rs):>5} {np.mean([r.mean_speed_mps for r in rs]):>10.2f} "
                    f"{np.mean([r.speed_std_mean_mps for r in rs]):>11.2f} "
                    f"{np.max([r.speed_std_max_mps for r in rs]):>10.2f} "
                    f"{100 * np.mean([r.stopped_fraction for r in rs]):>7.1f}% "
                    f"{sum(r.collisions for r in rs):>10d} {min(r.min_gap_m for r in rs):>9.2f}")
    return "\n".join(rows)


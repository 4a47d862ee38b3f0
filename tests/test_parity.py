"""Parity: the trainer's batched path and the car's path give the same observation, controller output and
feedback-linearized command for the same inputs; the control parameters are one set, carried in the model.

The trainer's path runs here in float64 (RouteMap dtype) so that 1e-6 measures the code, not float32;
the regression at the end holds the trainer's own float32 observations for a fixed seed to the ones
recorded before the observation builder and the controllers moved into `shared/`.
"""

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from marlcc.shared import estimation, params, policy_meta
from marlcc.shared import features as shared_features
from marlcc.shared.estimation import NOISE
from marlcc.shared.model import TOY_CAR
from marlcc.shared.observation import LAYOUT
from marlcc.shared.params import ControlParams
from marlcc.shared.sensors import MOUNT_NAMES
from marlcc.trainer import export
from marlcc.trainer.scenarios import registry
from marlcc.trainer.sim import belief_filter as bf
from marlcc.trainer.sim import controllers, core, observe
from marlcc.trainer.sim.env import FleetEnv, SimConfig
from marlcc.vehicle import control, features
from marlcc.vehicle.config import CarConfig
from marlcc.vehicle.estimator import BeliefEstimator
from marlcc.vehicle.peers import FusedNeighbour
from marlcc.vehicle.policy import OnnxPolicy, PolicyError

F64 = torch.float64
SC = registry.make("testbed")
TRACK = SC.routes[0]
P = TOY_CAR
C = ControlParams()
FRONT, LEFT, RIGHT = (MOUNT_NAMES.index(n) for n in ("front", "left", "right"))
REFERENCE = Path(__file__).parent / "data" / "trainer_observation_seed3.npz"


def scene(seed: int, n: int = 5):
    """A random testbed scene: beliefs, views (some links invalid), ranges; cars bunched near the crossing."""
    rng = np.random.default_rng(seed)
    lap = TRACK.length_m
    s_a, s_b = TRACK.conflict_points[0]
    s = np.concatenate([rng.uniform(s_a - 2.0, s_a + 0.3, 2), rng.uniform(s_b - 2.0, s_b + 0.3, 2),
                        rng.uniform(0.0, lap, n - 4)]) % lap
    mean = np.stack([s, rng.normal(0, 0.03, n), rng.normal(0, 0.05, n), rng.uniform(0.2, 1.0, n),
                     rng.normal(0, 0.2, n)], -1)
    std = rng.uniform(0.01, 0.1, (n, 5))
    view_mean = mean[None, :, :] + rng.normal(0, 0.02, (n, n, 5))  # what ego i believes of car j
    view_mean[..., 0] %= lap
    view_var = rng.uniform(1e-4, 1e-2, (n, n, 5))
    age = rng.uniform(0.0, 0.4, (n, n))
    valid = (rng.uniform(size=(n, n)) > 0.2) & ~np.eye(n, dtype=bool)
    ranges = rng.uniform(0.2, 4.5, (n, len(MOUNT_NAMES)))
    ranges[rng.uniform(size=(n, len(MOUNT_NAMES))) < 0.2] = 4.5
    wall_front = rng.uniform(0.5, 4.5, n)
    valid[-2:] = False  # two cars hear nobody: one sees a car by its range finder only, one sees nothing
    ranges[-2, MOUNT_NAMES.index("front")], wall_front[-2] = 0.8, 4.5
    ranges[-1, MOUNT_NAMES.index("front")] = 4.5
    closing = rng.normal(0, 0.3, n)
    nu_prev = rng.normal(0, 0.5, (n, 2))
    return dict(mean=mean, std=std, view_mean=view_mean, view_var=view_var, age=age, valid=valid, ranges=ranges,
                wall_front=wall_front, closing=closing, nu_prev=nu_prev)


def trainer_observation(x) -> torch.Tensor:
    """[N, LAYOUT.size] through trainer.sim.observe.build (batched, float64)."""
    t = {k: torch.as_tensor(v, dtype=torch.bool if v.dtype == bool else F64)[None] for k, v in x.items()}
    n = x["mean"].shape[0]
    routes = core.RouteMap(SC, torch.device("cpu"), F64)
    table = core.conflict_table(SC, torch.device("cpu")).to(F64)
    view = observe.View(t["view_mean"], t["view_var"], torch.zeros(1, n, n, dtype=torch.long), t["age"], t["valid"])
    return observe.build(t["mean"], t["std"], torch.zeros(1, n, dtype=torch.long), t["ranges"], t["wall_front"],
                         t["closing"], view, t["nu_prev"], SC.target_speed_mps, SC.vehicle.length_m,
                         SC.vehicle.ref_offset_m, routes, table, SC.control_params().zone_m, NOISE.range_std_m)[0]


def car_view(x, i: int):
    """What car i's runtime holds: its fused neighbours, the car ahead, the next conflict."""
    neighbours = [FusedNeighbour(j, x["view_mean"][i, j], np.diag(x["view_var"][i, j]), float(x["age"][i, j]), 0.0,
                                 0.9) for j in range(len(x["mean"])) if x["valid"][i, j]]
    mean = x["mean"][i]
    ahead = features.find_ahead(mean, float(x["std"][i, 0] ** 2), neighbours, TRACK, P, float(x["ranges"][i, FRONT]),
                                float(x["wall_front"][i]), float(x["closing"][i]))
    conflict = features.next_conflict(float(mean[0]), neighbours, TRACK, C.zone_m)
    return neighbours, ahead, conflict


def car_observation(x, i: int) -> np.ndarray:
    neighbours, ahead, conflict = car_view(x, i)
    ranges = {name: float(x["ranges"][i, k]) for name, k in (("front", FRONT), ("left", LEFT), ("right", RIGHT))}
    values = features.observation_values(x["mean"][i], np.diag(x["std"][i] ** 2), ranges, ahead, conflict, neighbours,
                                         TRACK, P, SC.target_speed_mps, x["nu_prev"][i])
    return np.asarray(LAYOUT.encode(values), dtype=np.float64)


@pytest.mark.parametrize("seed", range(12))
def test_the_car_builds_the_observation_the_trainer_builds(seed):
    x = scene(seed)
    trainer = trainer_observation(x).numpy()
    for i in range(len(x["mean"])):
        np.testing.assert_allclose(car_observation(x, i), trainer[i], atol=1e-6, err_msg=f"car {i}")


def test_the_scenes_exercise_every_branch():
    """The parity above is not vacuous: the scenes hold cars ahead by message and by range only, fused gaps,
    yielding at the crossing, and empty neighbour slots."""
    obs = np.concatenate([trainer_observation(scene(seed)).numpy() for seed in range(12)])
    present, gap = obs[:, LAYOUT.index("ahead_present")], LAYOUT.decode(obs, "ahead_gap")
    assert (present == 0).any() and (present == 1).any() and (gap < 1.0).any()
    assert (LAYOUT.decode(obs, "conflict_other_distance") < 10.0).any()
    assert (obs[:, LAYOUT.index("nb3_present")] == 0).any() and (obs[:, LAYOUT.index("nb0_present")] == 1).any()
    _, followed, _, _ = controllers.leader_terms(torch.as_tensor(obs), C)
    assert (followed.numpy() < gap - 1e-3).any()  # some cars yield: they follow the FCFS stop point


@pytest.mark.parametrize("seed", range(12))
def test_the_car_s_classical_controller_is_the_trainer_s(seed):
    x = scene(seed)
    trainer = controllers.cacc_actions(trainer_observation(x), SC.control_params()).numpy()
    for i in range(len(x["mean"])):
        _, ahead, conflict = car_view(x, i)
        car = control.cacc_virtual(x["mean"][i], ahead, conflict, SC.target_speed_mps, P, C)
        assert car[0] == pytest.approx(trainer[i, 0], abs=1e-6), f"car {i}"


def test_lane_keeping_and_feedback_linearization_agree():
    x = scene(0)
    env = FleetEnv("testbed", SimConfig(num_envs=1, randomize=False))
    z = torch.as_tensor(x["mean"], dtype=F64)[None]
    nu = torch.as_tensor(x["nu_prev"], dtype=F64)[None]
    assist = env._assist_lateral(z, raw=False)[0].numpy()
    routes = core.RouteMap(SC, torch.device("cpu"), F64)
    u = core.command(nu, z, torch.zeros(1, len(x["mean"]), dtype=torch.long), SC.vehicle, routes, dgc=True)[0]
    for i in range(len(x["mean"])):
        assert control.lane_keeping(x["mean"][i], P, C) == pytest.approx(assist[i], abs=1e-6)
        np.testing.assert_allclose(control.to_command(x["nu_prev"][i], x["mean"][i], P, TRACK), u[i].numpy(),
                                   atol=1e-6)


def test_the_trainer_filter_is_the_car_filter():
    """The same commands and readings through the trainer's batched filter (route-local frame, float64) and
    the car's `BeliefEstimator` give the same belief at every step (1e-6), known cars in the range model,
    dropouts, an outlier beam and the lap end included."""
    rng = np.random.default_rng(5)
    lap = TRACK.length_m
    routes = core.RouteMap(SC, torch.device("cpu"), F64)
    route = torch.zeros(1, 1, dtype=torch.long)
    walls = estimation.wall_segments(TRACK.walls)
    z = np.array([lap - 0.6, 0.01, 0.02, 0.8, 0.0])
    P0 = np.diag([1e-3, 1e-3, 1e-3, 1e-2, 1e-3])
    car = BeliefEstimator(P, TRACK, z, P0)
    b = bf.Belief(torch.tensor(z, dtype=F64)[None, None], torch.tensor(P0, dtype=F64)[None, None])
    t = {"dtype": F64}
    imu_var = torch.tensor([NOISE.imu_accel_std_mps2 ** 2] * 2 + [NOISE.imu_gyro_std_radps ** 2], **t)
    used = 0
    for k in range(40):
        u = np.array([0.8, 0.4 * np.sin(0.2 * k)])
        z = estimation.fx(z, 0.05, u, P, TRACK.arrays)
        imu = estimation.hx_imu(z, u, P) + rng.normal(0.0, [0.05, 0.05, 0.005])
        car.predict(0.05, u)
        car.update_imu(imu[:2], imu[2], u)
        ut = torch.tensor(u, **t)[None, None]
        b = bf.predict(b, ut, 0.05, P, routes, route)
        b, _ = bf.update(b, torch.tensor(imu, **t)[None, None], bf.imu_model(ut, P), imu_var, lap)
        if k % 2 == 0:
            # A known car beside the track ahead-left; its footprint joins the walls in both range models.
            x, y, heading = (float(v) for v in estimation.world_pose(z, TRACK.arrays))
            cars = np.array([[x + 0.3 * np.cos(heading) - 0.35 * np.sin(heading),
                              y + 0.3 * np.sin(heading) + 0.35 * np.cos(heading), heading]])
            segs = estimation.known_car_segments(np.asarray(x), np.asarray(y), cars[:, 0], cars[:, 1], cars[:, 2],
                                                 np.ones(1, dtype=bool), 1, P.length_m, P.width_m)
            all_segs = tuple(np.concatenate([w, c]) for w, c in zip(walls, segs, strict=True))
            ranges = estimation.hx_ranges(z, TRACK.arrays, all_segs, rays_per_beam=3) + rng.normal(0.0, 0.01, 5)
            ranges[rng.random(5) < 0.15] = np.nan
            if k % 8 == 0:
                ranges[3] = 0.1  # an unexpected obstacle in the left beam
            car.update_ranges(dict(zip(MOUNT_NAMES, ranges, strict=True)), None, cars)
            # One known car: the footprint both models add does not depend on whose belief picks it.
            all_t = tuple(torch.tensor(v, **t)[None, None] for v in all_segs)
            hx = bf.full_range_model(routes, route, all_t, tuple(car.mounts.values()), 3)
            r_var = torch.full((5,), NOISE.range_std_m ** 2, **t)
            b, out = bf.update(b, torch.tensor(ranges, **t)[None, None], hx, r_var, lap, per_component_gate=True,
                               max_spread=estimation.AMBIGUOUS_RANGE_STD_M)
            used += int(out.used.sum())
        np.testing.assert_allclose(b.mean[0, 0].numpy(), car.mean, atol=1e-6, err_msg=f"step {k}")
        np.testing.assert_allclose(b.cov[0, 0].numpy(), car.cov, atol=1e-6, err_msg=f"step {k}")
    assert used > 40 and car.counters.ranges_rejected > 5 and car.mean[0] < 2.0  # it updated, gated, wrapped


def test_the_trainer_observation_for_a_fixed_seed_is_unchanged():
    """Recorded when the trainer's filter became the shared UKF, the car's (tests/data, 40 steps of CACC, seed 3; before
    that it held the observation builder and controllers to what they gave before they moved to shared/)."""
    torch.set_num_threads(1)
    ref = np.load(REFERENCE)
    for name in ("testbed", "intersection"):
        env = FleetEnv(name, SimConfig(num_envs=2, seed=3))
        env.reset()
        for k in range(40):
            obs = env._observe()
            act = controllers.cacc_actions(obs, env.ctrl)
            np.testing.assert_allclose(obs.numpy(), ref[f"{name}_obs"][k], atol=1e-6, err_msg=f"{name} step {k}")
            np.testing.assert_allclose(act.numpy(), ref[f"{name}_cacc"][k], atol=1e-6, err_msg=f"{name} step {k}")
            env.step(act)


# ------------------------------------------------------------------------------------------ parameters


def test_the_car_s_defaults_are_the_trainer_s_testbed_parameters():
    assert registry.make("testbed").control_params() == ControlParams() == CarConfig().cacc
    env = FleetEnv("testbed", SimConfig(num_envs=1))
    assert env.ctrl == ControlParams() and env.zone_m == ControlParams().zone_m
    # the values the issue found drifted, now the trainer's on both sides
    assert (CarConfig().cacc.zone_m, CarConfig().cacc.clearance_s) == (0.5, 1.5)
    assert ControlParams().lane_keeping_freq_radps == shared_features.LANE_KEEPING_NATURAL_FREQ_RADPS


@pytest.mark.parametrize("name", sorted(registry.SCENARIOS))
def test_every_scenario_s_parameters_travel_in_the_export_metadata(name):
    meta = export.metadata(name, "marlcc", [1.0, 1.0], "c")
    assert ControlParams.from_json(meta[policy_meta.CONTROL_PARAMS]) == registry.make(name).control_params()


def test_bad_control_parameters_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="zone_m"):
        ControlParams(zone_m=-0.1)
    with pytest.raises(ValueError, match="missing"):
        ControlParams.from_json('{"zone_m": 0.5}')


def _model(tmp_path, control_params: ControlParams | None) -> str:
    from tests.test_vehicle_policy import write_model

    meta = policy_meta.make_metadata("testbed", "marlcc", [3.0, 1.5], "test", control=control_params)
    return write_model(tmp_path / "policy.onnx", np.zeros((LAYOUT.size, 2)), np.zeros(2), meta=meta)


def test_the_car_refuses_a_model_trained_with_other_parameters_naming_both_values(tmp_path):
    path = _model(tmp_path, ControlParams())
    OnnxPolicy(path, control=ControlParams())
    with pytest.raises(PolicyError) as err:
        OnnxPolicy(path, control=dataclasses.replace(ControlParams(), zone_m=0.4, clearance_s=1.0))
    msg = str(err.value)
    assert "zone_m: model 0.5, this car 0.4" in msg and "clearance_s: model 1.5, this car 1.0" in msg


def test_a_model_without_the_key_is_accepted_with_a_warning(tmp_path, caplog):
    path = _model(tmp_path, None)
    with caplog.at_level(logging.WARNING, logger="marlcc.vehicle.policy"):
        OnnxPolicy(path, control=ControlParams())
    assert params.CONTROL_PARAMS_KEY in caplog.text


def test_the_shipped_model_loads_on_the_car_with_the_default_config():
    model = Path(__file__).resolve().parents[1] / "models" / "testbed.onnx"
    policy = OnnxPolicy(model, control=CarConfig().cacc)  # refused if its control parameters were not the car's
    assert params.CONTROL_PARAMS_KEY in policy.metadata
    training = json.loads(policy.metadata[policy_meta.TRAINING])
    assert training["pretraining"] == "none" and training["init_from"] == "none"  # learned from scratch


def test_the_shipped_ring_model_was_learned_from_scratch_on_the_ring_as_it_is_defined_now():
    import onnxruntime as ort

    model = Path(__file__).resolve().parents[1] / "models" / "ring.onnx"
    meta = ort.InferenceSession(str(model)).get_modelmeta().custom_metadata_map
    policy_meta.check_metadata(meta)  # the observation layout of this tree
    assert meta[policy_meta.SCENARIO] == "ring"
    ring = registry.make("ring")
    assert ControlParams.from_json(meta[params.CONTROL_PARAMS_KEY]) == ring.control_params()
    training = json.loads(meta[policy_meta.TRAINING])
    assert training["pretraining"] == "none" and training["init_from"] == "none"

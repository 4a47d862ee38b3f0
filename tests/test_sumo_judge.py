"""The SUMO judge (`marlcc-train evaluate --sumo`): the network is the scenario's ring, SUMO's state reaches the
policy through the shared observation layout, and short runs of each controller behave."""

import math

import numpy as np
import pytest

import marlcc.trainer  # noqa: F401
from marlcc.shared import scene
from marlcc.shared.observation import LAYOUT
from marlcc.trainer import sumo_judge as sj
from marlcc.trainer.scenarios import registry


def test_network_is_the_scenarios_ring():
    sc = registry.make("ring")
    lap = sc.routes[0].length_m
    x, y = sj.ring_points(lap, np.array([0.0, lap / 4]))
    start = sc.routes[0].to_world(np.array([0.0, lap / 4]), np.zeros(2))
    np.testing.assert_allclose(x, start[0], atol=1e-6)
    np.testing.assert_allclose(y, start[1], atol=1e-6)
    _, edges = sj.network_xml(lap)
    lengths = [float(part.split('"')[0]) for part in edges.split('length="')[1:]]
    assert len(lengths) == sj.EDGES and math.isclose(sum(lengths), lap, rel_tol=1e-6)


def test_observation_from_sumo_state_decodes_to_that_state():
    sc = registry.make("ring")
    lap = sc.routes[0].length_m
    atlas = scene.RouteAtlas.single(sc.routes[0])
    s = np.array([0.0, 10.0, 30.0])
    v = np.array([5.0, 4.0, 6.0])
    z = sj.ring_states(s, v, lap)
    egos = np.array([0, 1])
    sensing = sj.Sensing(np.full(2, 4.5), np.zeros(2), np.full((2, 3), 4.5), np.full(2, 4.5))
    obs = sj.observations(z, egos, sensing, np.zeros((2, 2)), 0.05, atlas, sc.target_speed_mps, sc.vehicle.length_m,
                          sc.vehicle.ref_offset_m, sc.control_params().zone_m)
    assert obs.shape == (2, LAYOUT.size)
    np.testing.assert_allclose(LAYOUT.decode(obs, "own_speed"), [5.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(LAYOUT.decode(obs, "ahead_present"), [1.0, 1.0])
    np.testing.assert_allclose(LAYOUT.decode(obs, "ahead_gap"), [10.0 - 4.5, 20.0 - 4.5], atol=1e-6)
    np.testing.assert_allclose(LAYOUT.decode(obs, "ahead_closing_speed"), [1.0, -2.0], atol=1e-6)


@pytest.mark.parametrize("controller", sj.CONTROLLERS)
def test_short_run_of_every_controller(controller):
    r = sj.run(controller, "models/ring.onnx", duration_s=8.0, seed=1000)
    assert r.cars == 22 and r.connected == 15
    assert r.collisions == 0 and r.min_gap_m > 1.0
    assert 2.0 < r.mean_speed_mps < 8.0


def test_the_ring_only_and_clear_errors(tmp_path):
    with pytest.raises(sj.SumoError, match="unknown SUMO controller"):
        sj.run("krauss")
    for controller in sj.NEEDS_MODEL:
        with pytest.raises(sj.SumoError, match="needs --onnx"):
            sj.run(controller, None)
    import argparse

    ns = argparse.Namespace(checkpoint=None, onnx="models/testbed.onnx", sumo_controllers=None, seed=1, episodes=1,
                            sumo_seconds=1.0, plot=None)
    with pytest.raises(sj.SumoError, match="ring network only"):
        sj.judge_cli(ns)


def test_the_barrier_controller_is_the_models_safety_layer_at_full_demand():
    """`barrier` pushes +1 through the layer the model was trained behind: never above the model's own output
    (the layer only lowers the along-track action), braking where the model's layer must brake too."""
    import torch

    from marlcc.trainer.evaluate import onnx_barrier_policy, onnx_policy

    sc = registry.make("ring")
    lap = sc.routes[0].length_m
    atlas = scene.RouteAtlas.single(sc.routes[0])
    sensing = sj.Sensing(np.full(1, 4.5), np.zeros(1), np.full((1, 3), 4.5), np.full(1, 4.5))

    def obs_with_car_ahead(gap_s_m: float, speed_ahead: float) -> torch.Tensor:
        z = sj.ring_states(np.array([0.0, gap_s_m]), np.array([5.0, speed_ahead]), lap)
        obs = sj.observations(z, np.array([0]), sensing, np.zeros((1, 2)), 0.05, atlas, sc.target_speed_mps,
                              sc.vehicle.length_m, sc.vehicle.ref_offset_m, sc.control_params().zone_m)
        return torch.as_tensor(obs, dtype=torch.float32)

    barrier, learned = onnx_barrier_policy("models/ring.onnx"), onnx_policy("models/ring.onnx")
    free, close = obs_with_car_ahead(60.0, 5.0), obs_with_car_ahead(7.0, 1.0)
    for obs in (free, close):
        assert barrier(obs)[0, 0] >= learned(obs)[0, 0] - 1e-4
        assert barrier(obs)[0, 1] == 0.0
    assert barrier(free)[0, 0] > 0.0 > barrier(close)[0, 0]  # free road: accelerate; closing fast on a car: brake


def test_a_model_without_a_safety_layer_has_no_barrier_controller(monkeypatch):
    from marlcc.trainer import evaluate, export

    class Meta:
        custom_metadata_map = {"marlcc.training": '{"safety_layer": "none"}'}

    class Session:
        def get_modelmeta(self):
            return Meta()

    monkeypatch.setattr(export, "load_policy", lambda path: (Session(), [3.5, 1.75]))
    with pytest.raises(ValueError, match="without a safety layer"):
        evaluate.onnx_barrier_policy("raw.onnx")

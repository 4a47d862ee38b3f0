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
    with pytest.raises(sj.SumoError, match="needs --onnx"):
        sj.run("policy", None)
    import argparse

    ns = argparse.Namespace(checkpoint=None, onnx="models/testbed.onnx", sumo_controllers=None, seed=1, episodes=1,
                            sumo_seconds=1.0, plot=None)
    with pytest.raises(sj.SumoError, match="ring network only"):
        sj.judge_cli(ns)

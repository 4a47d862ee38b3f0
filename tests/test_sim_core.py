import copy
from pathlib import Path

import numpy as np
import pytest
import torch

import marlcc.trainer  # noqa: F401  registers torch with shared.xp
from marlcc.shared import estimation
from marlcc.shared.model import TOY_CAR, Randomization, randomize
from marlcc.shared.observation import LAYOUT
from marlcc.trainer.scenarios import registry
from marlcc.trainer.scenarios import testbed as testbed_scenario
from marlcc.trainer.sim import controllers
from marlcc.trainer.sim.comms import CommConfig
from marlcc.trainer.sim.core import RouteMap, advance, torch_params
from marlcc.trainer.sim.env import FleetEnv, SimConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


SCENARIO_DIR = Path(__file__).resolve().parents[1] / "trainer" / "scenarios"
SCENARIO_FILES = sorted(p.stem for p in SCENARIO_DIR.glob("*.py") if p.stem not in {"__init__", "base", "registry"})


def test_batched_step_equals_shared_model_alone(rng):
    scenario = testbed_scenario.Testbed()
    routes = RouteMap(scenario, torch.device("cpu"))
    shape = (3, 5)
    params = randomize(TOY_CAR, rng, shape, Randomization())
    z = np.stack([rng.uniform(0, 16, shape), rng.uniform(-0.1, 0.1, shape), rng.uniform(-0.2, 0.2, shape),
                  rng.uniform(0.2, 1.2, shape), rng.uniform(-0.5, 0.5, shape)], axis=-1)
    u = np.stack([rng.uniform(0, 1.5, shape), rng.uniform(-0.8, 0.8, shape)], axis=-1)
    out = advance(torch.as_tensor(z, dtype=torch.float32), torch.zeros(shape, dtype=torch.long),
                  torch.as_tensor(u, dtype=torch.float32), torch_params(params, torch.device("cpu")), routes, 0.05, 2)
    arrays = scenario.routes[0].arrays
    for e in range(shape[0]):
        for i in range(shape[1]):
            p = params.replace(**{f: float(getattr(params, f)[e, i]) for f in params.__dataclass_fields__})
            alone = z[e, i]
            for _ in range(2):
                alone = estimation.fx(alone, 0.025, u[e, i], p, arrays)
            np.testing.assert_allclose(out[e, i].numpy(), alone, atol=2e-5)


def _env(**kw):
    return FleetEnv("testbed", SimConfig(num_envs=4, seed=7, **kw))


def test_coalition_full_equals_real_step_and_empty_equals_default():
    env = _env()
    for _ in range(5):
        env.step(env.default_actions())
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(4, 5, 2, generator=gen) * 2 - 1) * env.action_scale
    coalitions = torch.zeros(4, 3, 5, dtype=torch.bool)
    coalitions[:, 0] = True  # full
    coalitions[:, 2, :2] = True  # partial
    before = env.state.z.clone()
    values = env.coalition_values(actions, coalitions)
    assert values.shape == (4, 3)
    assert torch.equal(env.state.z, before)  # no state change
    twin = copy.deepcopy(env)
    real = env.step(actions).team_reward
    default = twin.step(twin.default_actions()).team_reward
    torch.testing.assert_close(values[:, 0], real, atol=1e-5, rtol=0)
    torch.testing.assert_close(values[:, 1], default, atol=1e-5, rtol=0)
    assert not torch.allclose(values[:, 0], values[:, 1])  # the actions matter


def test_api_shapes_and_auto_reset():
    env = _env()
    out = env.reset(seed=1)
    assert out.obs.shape == (4, 5, LAYOUT.size) and out.state.shape == (4, env.state_dim)
    assert env.learning_mask.shape == (4, 5) and env.learning_mask.float().mean() == pytest.approx(0.6)
    saw_done = False
    for _ in range(30):
        res = env.step(torch.ones(4, 5, 2) * env.action_scale)  # full throttle: crashes soon
        assert torch.isfinite(res.obs).all() and torch.isfinite(res.reward).all()
        if res.done.any():
            saw_done = True
            assert (env.state.t[res.done] == 0).all()
            assert (res.info["final_length"][res.done] > 0).all()
    assert saw_done


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="loss"):
        FleetEnv("testbed", SimConfig(num_envs=1, comm=CommConfig(loss=0.5)))
    with pytest.raises(ValueError, match="unknown scenario"):
        FleetEnv("nope")
    with pytest.raises(TypeError, match="bogus"):
        FleetEnv("testbed", bogus=1)


def test_registry_lists_every_scenario_file():
    assert set(SCENARIO_FILES) == set(registry.SCENARIOS)


@pytest.mark.parametrize("name", SCENARIO_FILES)
def test_every_scenario_runs_with_cacc(name):
    env = FleetEnv(name, SimConfig(num_envs=2, seed=3))
    doc = registry.SCENARIOS[name].__module__
    table = __import__(doc, fromlist=["x"]).__doc__
    for row in ("agents", "observation", "action", "reward", "termination"):
        assert f"| {row}" in table
    for _ in range(40):
        res = env.step(controllers.cacc_actions(env._observe(), env.ctrl))
        assert torch.isfinite(res.obs).all() and torch.isfinite(res.state).all()
    assert (res.info["mean_speed"] > 0.2 * env.scenario.target_speed_mps).all()


@pytest.mark.parametrize("changes", [{"dgc": False}, {"lane_keeping_assist": False}, {"dgc": False,
                                                                                     "lane_keeping_assist": False}])
def test_ablation_modes_hold_the_lane_with_default_actions(changes):
    env = FleetEnv("testbed", SimConfig(num_envs=2, seed=4, **changes), human_fraction=0.0)
    if not changes.get("dgc", True):
        assert env.action_scale[1] == pytest.approx(np.tan(TOY_CAR.max_steer_rad) / TOY_CAR.wheelbase_m)
    for _ in range(100):
        res = env.step(env.default_actions())
        assert torch.isfinite(res.obs).all()
        assert res.info["wall_contacts"].sum() == 0
    assert env.state.z[..., 1].abs().max() < 0.1  # within 10 cm of the lane centre


def test_learning_mask_is_updated_in_place_on_auto_reset():
    env = _env()
    held = env.learning_mask
    resets = 0
    for _ in range(30):
        resets += int(env.step(torch.ones(4, 5, 2) * env.action_scale).done.sum())
        assert env.learning_mask is held
        assert torch.equal(held, ~(env.state.human | env.state.scripted))
    assert resets > 0


def test_reward_overrides_replace_weights_and_unknown_names_are_refused():
    env = FleetEnv("testbed", SimConfig(num_envs=2, seed=0, reward_overrides={"collision": 50.0}))
    assert env.weights.collision == 50.0 and env.weights.progress == FleetEnv(
        "testbed", SimConfig(num_envs=2, seed=0)).weights.progress
    with pytest.raises(ValueError, match="unknown reward weights \\['colision'\\]"):
        FleetEnv("testbed", SimConfig(num_envs=2, seed=0, reward_overrides={"colision": 50.0}))


def test_compiled_steps_equal_eager_steps():
    """SimConfig.compile (torch.compile'd ray casts) changes the speed, not the simulation: 1e-5 over 12 steps,
    six of them range ticks with cars in the beams."""
    def run(compiled: bool) -> list[torch.Tensor]:
        env = FleetEnv("testbed", SimConfig(num_envs=2, seed=3, compile=compiled), num_agents=4)
        out = []
        for _ in range(12):
            r = env.step(env.default_actions())
            out += [r.obs, env.state.mean, env.state.ranges, env.state.wall_front]
        return out

    import warnings

    eager = run(False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compiled = run(True)
    assert not [w for w in caught if "torch.compile failed" in str(w.message)]  # it compiled: no eager fallback
    for a, b in zip(eager, compiled, strict=True):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(eager[-2]).all() and (eager[-2] < 4.5).any()  # the ranges saw something


def test_stage_times_add_up_to_the_step():
    from marlcc.trainer.sim.stages import StageTimes

    ticks = iter(range(10_000))
    env = FleetEnv("testbed", SimConfig(num_envs=2, seed=0), num_agents=3)
    env.stage_times = StageTimes(clock=lambda: float(next(ticks)))  # each stage lasts one tick of a fake clock
    for _ in range(4):
        env.step(env.default_actions())
    times = env.stage_times
    assert times.calls["dynamics"] == 4 and times.calls["sensing_ranges"] == 2 and times.calls["association"] == 2
    assert times.per_step_ms(4)["dynamics"] == pytest.approx(1e3 * 1.0)


def test_comm_overrides_replace_the_radio_and_unknown_names_are_refused():
    env = FleetEnv("testbed", SimConfig(num_envs=2, seed=0, comm_overrides={"loss": 0.3, "delay_mean_s": 0.07}))
    base = FleetEnv("testbed", SimConfig(num_envs=2, seed=0)).comm
    assert env.comm.loss == 0.3 and env.comm.delay_mean_s == 0.07 and env.comm.range_m == base.range_m
    with pytest.raises(ValueError, match="unknown radio settings \\['los'\\]"):
        FleetEnv("testbed", SimConfig(num_envs=2, seed=0, comm_overrides={"los": 0.3}))
    with pytest.raises(ValueError, match="loss must be in"):
        FleetEnv("testbed", SimConfig(num_envs=2, seed=0, comm_overrides={"loss": 0.5}))

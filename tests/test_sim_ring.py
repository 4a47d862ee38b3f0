"""The classic ring-road experiment on the simulator: IDM humans form a wave, CACC damps a disturbance."""

import dataclasses

import numpy as np
import pytest
import torch

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim import controllers, observe
from marlcc.trainer.sim.core import others_view
from marlcc.trainer.sim.env import FleetEnv, SimConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow
def test_idm_humans_form_a_stop_and_go_wave():
    env = FleetEnv("ring", SimConfig(num_envs=2, seed=0), human_fraction=0.99, leader_disturbance=False)
    assert env.state.human.all()
    spread = []
    for _ in range(1200):  # 60 s
        env.step(env.default_actions())
        spread.append(env.state.z[..., 3].std(-1).mean().item())
    early, late = np.mean(spread[40:200]), np.mean(spread[1000:])
    assert late > 2.0 * early, (early, late)


def _truth_observation(env: FleetEnv) -> torch.Tensor:
    """The LAYOUT observation built from the true states (no sensor noise, fresh lossless messages)."""
    st = env.state
    n = env.num_agents
    view = observe.View(mean=others_view_rows(st.z), var=torch.zeros(*st.z.shape[:-1], n, 5),
                        route=others_view(st.route), age=torch.zeros(st.z.shape[0], n, n),
                        valid=~torch.eye(n, dtype=torch.bool).expand(st.z.shape[0], n, n))
    return observe.build(st.z, torch.zeros_like(st.z), st.route, st.ranges, st.wall_front, st.range_closing, view,
                         st.nu, env.scenario.target_speed_mps, env.scenario.vehicle.length_m,
                         env.nominal.ref_offset_m, env.routes, env.table, env.zone_m, 0.03)


def others_view_rows(z: torch.Tensor) -> torch.Tensor:
    """[E, N, 5] -> [E, N_ego, N_other, 5]."""
    return z.unsqueeze(1).expand(z.shape[0], z.shape[1], *z.shape[1:])


def _platoon_peaks(ctrl_changes: dict) -> np.ndarray:
    """Peak spacing-error deviation of every follower after the leader's 4 m/s speed dip, CACC on true inputs."""
    env = FleetEnv("ring", SimConfig(num_envs=1, seed=0, randomize=False), human_fraction=0.0, dip_mps=4.0,
                   dip_start_s=20.0)
    ctrl = dataclasses.replace(env.ctrl, **ctrl_changes)
    sc, lap = env.scenario, env.routes.lap_m
    errors = []
    for _ in range(900):  # 45 s: settle for 20 s, then the dip and its wave
        env.step(controllers.cacc_actions(_truth_observation(env), ctrl))
        z = env.state.z
        gap = torch.remainder(torch.roll(z[..., 0], 1, dims=-1) - z[..., 0], lap) - sc.vehicle.length_m
        errors.append(gap - sc.standstill_m - sc.time_headway_s * z[..., 3])
    e = torch.stack(errors)[:, 0]  # [T, N]; agent i follows agent i - 1, agent 0 is the scripted leader
    e = e - e[360:400].mean(0)  # deviation from the settled platoon before the dip
    return e[400:].abs().amax(0)[1:].numpy()


@pytest.mark.slow
def test_cacc_damps_the_leader_disturbance_along_the_platoon():
    peaks = _platoon_peaks({})
    assert peaks[0] > 0.1, peaks  # the dip reaches the platoon
    assert (peaks[1:] / peaks[0]).max() <= 1.0, peaks  # no follower sees more than the first one
    assert peaks[len(peaks) // 2:].mean() < 0.5 * peaks[0], peaks  # and it dies out along the platoon


def test_upstream_groups_follow_the_chain_of_cars_behind():
    """`FleetEnv.upstream(k)`: row i is car i and the k cars behind it on the ring (each following the one before)."""
    env = FleetEnv("ring", SimConfig(num_envs=2))
    env.reset(seed=0)
    leader = env.ctx.leader
    group = env.upstream(2)
    for e in range(2):
        for i in range(env.num_agents):
            behind1 = int((leader[e] == i).nonzero()[0])
            behind2 = int((leader[e] == behind1).nonzero()[0])
            assert set(group[e, i].nonzero().flatten().tolist()) == {i, behind1, behind2}
    assert torch.equal(env.upstream(0)[0], torch.eye(env.num_agents, dtype=torch.bool))
    assert env.upstream(env.num_agents).all()  # around the whole ring

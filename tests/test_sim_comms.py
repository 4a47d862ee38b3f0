import pytest
import torch

import marlcc.trainer  # noqa: F401
from marlcc.trainer.sim import comms
from marlcc.trainer.sim.comms import CommConfig
from marlcc.trainer.sim.env import FleetEnv, SimConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")



@pytest.mark.parametrize("loss", [0.0, 0.05, 0.3])
def test_link_delay_and_loss_statistics_match_the_config(loss):
    cfg = CommConfig(loss=loss)
    gen = torch.Generator().manual_seed(1)
    shape = (4, 100, 100, 1)
    normal = comms.truncnorm_resample(torch.randn(shape, generator=gen), cfg)
    uniform = torch.rand(shape, generator=gen)
    delay = comms.link_delays(torch.ones(shape[:-1], dtype=torch.long), normal, uniform, cfg)
    lost = delay >= comms.NEVER
    assert lost.float().mean().item() == pytest.approx(loss, abs=0.005)
    kept = delay[~lost]
    assert kept.mean().item() == pytest.approx(cfg.delay_mean_s, abs=3e-4)
    # N(50 ms, 10 ms) truncated at +-3 sigma keeps 98.7 % of the standard deviation.
    assert kept.std().item() == pytest.approx(0.9866 * cfg.delay_std_s, rel=0.03)
    assert kept.min().item() >= cfg.delay_min_s and kept.max().item() <= cfg.delay_max_s


def test_out_of_range_and_k_hop():
    x = torch.tensor([[0.0, 8.0, 16.0, 40.0]])
    y = torch.zeros_like(x)
    connected = torch.ones_like(x, dtype=torch.bool)
    one = comms.hops(x, y, connected, CommConfig(range_m=10.0, k_hop=1))[0]
    two = comms.hops(x, y, connected, CommConfig(range_m=10.0, k_hop=2))[0]
    assert one[0, 1] == 1 and one[0, 2] == 0 and one[0, 3] == 0
    assert two[0, 2] == 2 and two[2, 0] == 2 and two[0, 3] == 0
    not_connected = comms.hops(x, y, torch.tensor([[True, False, True, True]]), CommConfig(range_m=10.0, k_hop=2))
    assert not_connected[0].sum() == 0  # the relay is a human: nobody hears anybody


def test_measured_message_ages_in_the_env_match_delay_and_loss():
    """dt = 50 ms and delays in [20, 80] ms: a broadcast is held one step later iff it arrived within
    50 ms (P = 1/2 for the symmetric truncated delay) and was not lost; else the one before (always
    arrived unless lost) is held."""
    loss = 0.2
    env = FleetEnv("testbed", SimConfig(num_envs=16, seed=5, delay_rel=0.0, comm=CommConfig(loss=loss)),
                   human_fraction=0.0)
    dt = env.scenario.dt_s
    counts = torch.zeros(4)
    for _ in range(60):
        env.step(env.default_actions())
        st = env.comm_state
        now = env.state.t.float() * dt
        age_steps = torch.round((now[:, None, None] - st.held_stamp) / dt)
        ok = (env.state.t >= 4)[:, None, None] & ~torch.eye(5, dtype=torch.bool)
        for k in range(1, 4):
            counts[k] += ((age_steps == k) & ok).sum()
        counts[0] += ok.sum()
    frac1, frac2 = (counts[1] / counts[0]).item(), (counts[2] / counts[0]).item()
    assert frac1 == pytest.approx(0.5 * (1 - loss), abs=0.03)
    assert frac2 == pytest.approx((1 - 0.5 * (1 - loss)) * (1 - loss), abs=0.03)

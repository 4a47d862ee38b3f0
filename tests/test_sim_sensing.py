import numpy as np
import pytest
import torch

import marlcc.trainer  # noqa: F401
from marlcc.shared import sensors
from marlcc.trainer.scenarios import testbed as testbed_scenario
from marlcc.trainer.sim.sensing import WallIndex, full_ranges, mounts_for, noisy_ranges, scenario_walls, true_ranges

pytestmark = pytest.mark.usefixtures("one_torch_thread")


HL, HW = 0.2, 0.1  # toy car half length / width


def _t(*v):
    return torch.tensor(v, dtype=torch.float32)


def _walls(*segs):
    arr = torch.tensor(segs, dtype=torch.float32)
    return tuple(arr[:, k].reshape(1, 1, -1) for k in range(4))  # [E=1, N=1, M]


def _cast(x, y, heading, walls, others=(), rays=3):
    """Car 0 at (x, y, heading); others as (x, y, heading) footprints it can see."""
    xs = torch.tensor([[x] + [o[0] for o in others]], dtype=torch.float32)
    ys = torch.tensor([[y] + [o[1] for o in others]], dtype=torch.float32)
    hs = torch.tensor([[heading] + [o[2] for o in others]], dtype=torch.float32)
    n = xs.shape[-1]
    near = torch.arange(1, n).reshape(1, 1, -1).expand(1, n, n - 1) if n > 1 else torch.zeros(1, 1, 0, dtype=torch.long)
    walls = tuple(w.expand(1, n, -1) for w in walls)
    length, width = torch.full((1, n), 2 * HL), torch.full((1, n), 2 * HW)
    return true_ranges(xs, ys, hs, walls, near, length, width, sensors.MOUNTS, rays)[0, 0]


def test_wall_straight_ahead_and_to_the_left():
    walls = _walls((2.0, -5.0, 2.0, 5.0), (-5.0, 1.0, 5.0, 1.0))
    r = _cast(0.0, 0.0, 0.0, walls)
    names = sensors.MOUNT_NAMES
    assert r[names.index("front")].item() == pytest.approx(2.0 - HL, abs=1e-5)
    assert r[names.index("left")].item() == pytest.approx(1.0 - HW, abs=1e-5)
    assert r[names.index("right")].item() == pytest.approx(sensors.ULTRASONIC_MAX_M)  # nothing there
    # front-left beam at 40 degrees from (HL, 0.6 HW): nearest of the two walls along the ray
    ox, oy = HL, 0.6 * HW
    cone = np.radians(40.0) + np.array([-1.0, 0.0, 1.0]) * sensors.ULTRASONIC_BEAM_HALF_ANGLE_RAD
    expected = min(min((2.0 - ox) / np.cos(a), (1.0 - oy) / np.sin(a)) for a in cone)  # nearest ray of the cone
    assert r[names.index("front_left")].item() == pytest.approx(expected, abs=1e-5)


def test_rotated_car_sees_the_same():
    walls = _walls((2.0, -5.0, 2.0, 5.0))
    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
    rot = _walls((2.0 * c + 5.0 * s, 2.0 * s - 5.0 * c, 2.0 * c - 5.0 * s, 2.0 * s + 5.0 * c))
    a = _cast(0.0, 0.0, 0.0, walls)
    b = _cast(0.0, 0.0, np.pi / 3, rot)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def test_other_car_ahead_and_limits():
    walls = _walls((20.0, -5.0, 20.0, 5.0))
    r = _cast(0.0, 0.0, 0.0, walls, others=[(1.5, 0.0, 0.0)])
    assert r[0].item() == pytest.approx(1.5 - 2 * HL, abs=1e-5)  # bumper to bumper
    r = _cast(0.0, 0.0, 0.0, walls, others=[(HL * 2 + 0.01, 0.0, 0.0)])
    assert r[0].item() == pytest.approx(sensors.ULTRASONIC_MIN_M)  # closer than the minimum reads the minimum
    r = _cast(0.0, 0.0, 0.0, walls, others=[(1.5, 0.0, np.pi / 2)])  # crossing sideways: its flank
    assert r[0].item() == pytest.approx(1.5 - HW - HL, abs=1e-5)


def test_noise_and_dropout():
    clean = torch.full((2000,), 1.0)
    gen = torch.Generator().manual_seed(0)
    dropped = torch.rand(2000, generator=gen) < 0.1
    out = noisy_ranges(clean, torch.randn(2000, generator=gen), dropped, 0.01)
    assert (out[dropped] == sensors.ULTRASONIC_MAX_M).all()
    kept = out[~dropped]
    assert abs(kept.std().item() - 0.01) < 0.002 and abs(kept.mean().item() - 1.0) < 0.002


@pytest.mark.parametrize("per_beam", [False, True], ids=["every-beam", "per-beam"])
def test_wall_index_matches_the_full_cast_on_the_testbed(rng, per_beam):
    scenario = testbed_scenario.Testbed()
    track = scenario.routes[0]
    walls = scenario_walls(scenario)
    mounts = mounts_for(scenario.vehicle)
    index = WallIndex(scenario, walls, mounts, torch.device("cpu"))
    n = 3000
    s = torch.as_tensor(rng.uniform(0, track.length_m, n), dtype=torch.float32)
    d = torch.as_tensor(rng.uniform(-0.12, 0.12, n), dtype=torch.float32)
    e = torch.as_tensor(rng.uniform(-0.3, 0.3, n), dtype=torch.float32)
    from marlcc.trainer.sim.core import RouteMap
    routes = RouteMap(scenario, torch.device("cpu"))
    route = torch.zeros(n, dtype=torch.long)
    x, y, heading = routes.pose(torch.stack([s, d, e, s * 0, s * 0], -1), route)
    candidates = index.beam_candidates if per_beam else index.candidates
    culled = true_ranges(x[None], y[None], heading[None], tuple(c[None] for c in candidates(s, route)),
                         torch.zeros(1, n, 0, dtype=torch.long), None, None, mounts, 3)[0]
    full = full_ranges(x, y, heading, walls, mounts, 3)
    agree = (culled - full).abs() < 1e-4
    assert agree.float().mean().item() > 0.995

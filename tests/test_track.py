import math

import numpy as np
import pytest

from marlcc.shared import track as T

TRACKS = {"testbed": T.testbed(), "ring": T.ring()}


@pytest.mark.parametrize("name", sorted(TRACKS))
def test_world_track_round_trip(rng, name):
    track = TRACKS[name]
    s = rng.uniform(0, track.length_m, 5000)
    d = rng.uniform(-0.95, 0.95, 5000) * track.half_width_m
    e = rng.uniform(-0.3, 0.3, 5000)
    x, y, heading = track.to_world(s, d)
    s2, d2, e2 = track.to_track(x, y, heading + e)
    ds = np.abs((s2 - s + track.length_m / 2) % track.length_m - track.length_m / 2)
    assert ds.max() < 1e-9 and np.abs(d2 - d).max() < 1e-9 and np.abs(e2 - e).max() < 1e-9


@pytest.mark.parametrize("radius", [0.7, 1.2, 25.0])
def test_arc_curvature_is_one_over_radius(radius):
    track = T.testbed(loop_radius_m=radius, lane_width_m=min(0.6, radius))
    s = np.linspace(radius + 0.1, radius + 1.5 * math.pi * radius - 0.1, 50)  # inside the left loop
    np.testing.assert_allclose(track.curvature_at(s), 1.0 / radius)
    h = 1e-4
    _, _, th_plus = track.to_world(s + h, np.zeros_like(s))
    _, _, th_minus = track.to_world(s - h, np.zeros_like(s))
    np.testing.assert_allclose((th_plus - th_minus) / (2 * h), 1.0 / radius, rtol=1e-6)
    # and by geometry: three points on the centreline lie on a circle of that radius
    x, y, _ = track.to_world(s[:3] * 0 + s[[0, 20, 40]], np.zeros(3))
    a, b, c = (np.hypot(x[i] - x[j], y[i] - y[j]) for i, j in ((0, 1), (1, 2), (0, 2)))
    area = abs((x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])) / 2
    assert a * b * c / (4 * area) == pytest.approx(radius, rel=1e-9)


def test_testbed_is_a_closed_figure_eight_with_one_crossing():
    track = TRACKS["testbed"]
    x, y, heading = track.to_world(np.array([0.0, track.length_m - 1e-9]), np.zeros(2))
    assert np.hypot(x[1] - x[0], y[1] - y[0]) < 1e-6 and abs(heading[1] - heading[0] - 0) < 1e-6
    assert len(track.conflict_points) == 1
    s_a, s_b = track.conflict_points[0]
    xa, ya, ha = track.to_world(np.array([s_a, s_b]), np.zeros(2))
    assert np.hypot(xa[0] - xa[1], ya[0] - ya[1]) < 0.02
    assert abs(abs(T.wrap_angle(ha[0] - ha[1])) - math.pi / 2) < 0.01  # crossing at right angles
    assert 14.0 < track.length_m < 20.0  # five 0.4 m cars with ~3 m each


def test_walls_open_at_the_crossing_and_bound_the_lane():
    track = TRACKS["testbed"]
    walls = track.walls
    mid = 0.5 * (walls[:, :2] + walls[:, 2:])
    assert np.hypot(mid[:, 0], mid[:, 1]).min() > track.half_width_m * 0.9  # nothing blocks the crossing
    s, centre = track.centreline(0.05)
    # every point of the centreline has walls on both sides at the lane's half width, except at the crossing
    from marlcc.shared.sensors import ray_segment_distance

    _, _, heading = track.to_world(s, np.zeros_like(s))
    for side in (1.0, -1.0):
        ang = heading + side * math.pi / 2
        dist = ray_segment_distance(centre[:, 0, None], centre[:, 1, None], np.cos(ang)[:, None],
                                    np.sin(ang)[:, None], walls[:, 0], walls[:, 1], walls[:, 2], walls[:, 3], 99.0)
        nearest = dist.min(axis=1)
        away = np.hypot(centre[:, 0], centre[:, 1]) > track.lane_width_m
        np.testing.assert_allclose(nearest[away], track.half_width_m, atol=2e-3)


def test_unknown_track_name_is_a_clear_error():
    with pytest.raises(ValueError, match="known: ring, testbed"):
        T.by_name("oval")

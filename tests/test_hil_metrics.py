"""shared/metrics.py on hand-made arrays (the HIL report and `marlcc-train evaluate` share these)."""

import math

import numpy as np
import pytest

from marlcc.shared import metrics as M

LAP = 10.0


def test_gaps_ahead_wrap_the_lap():
    s = np.array([[1.0, 4.0, 9.5]])
    gap, ahead = M.gaps_ahead(s, LAP, 0.4)
    assert ahead.tolist() == [[1, 2, 0]]
    assert gap[0] == pytest.approx([3.0 - 0.4, 5.5 - 0.4, 1.5 - 0.4])


def test_headway_and_spacing_error():
    gap = np.array([1.0, 1.0, 1.0])
    v = np.array([0.0, 0.5, 2.0])
    hw = M.time_headway(gap, v)
    assert math.isnan(hw[0]) and hw[1:] == pytest.approx([2.0, 0.5])
    assert M.spacing_error(gap, v, 0.3, 0.6) == pytest.approx([0.7, 0.4, -0.5])


def test_string_stability_gain_along_the_platoon():
    order = M.platoon_order(np.array([5.0, 4.0, 3.0]), LAP)
    assert order.tolist() == [0, 1, 2]
    e = np.array([[0.1, 0.2, 0.1], [-0.1, -0.2, -0.1]])
    assert M.string_stability_gains(e, order) == pytest.approx([2.0, 0.5])


def test_lane_deviation_and_rms_ignore_nan():
    assert M.lane_deviation(np.array([0.01, -0.03, np.nan])) == pytest.approx((0.02, 0.03))
    assert M.rms(np.array([3.0, -4.0, np.nan])) == pytest.approx(math.sqrt(12.5))


def test_crossing_conflicts_count_onsets_of_both_passes_occupied():
    points = ((2.0, 7.0),)
    s = np.array([
        [0.0, 5.0],   # nobody in the zones
        [1.9, 5.0],   # car 0 at the first pass only
        [2.0, 6.9],   # car 0 first pass, car 1 second pass: conflict
        [2.1, 7.0],   # still the same episode
        [4.0, 7.1],   # clear
        [2.0, 7.0],   # a second episode
    ])
    assert M.crossing_conflicts(s, points, LAP, 0.5) == 2
    assert M.crossing_conflicts(np.array([[2.0, 2.1]]), points, LAP, 0.5) == 0  # same pass: a gap, not a conflict


def test_belief_error_wraps_and_nees_is_chi_square():
    err = M.belief_error(np.array([[9.9, 0.0, math.pi - 0.1, 1.0, 0.0]]),
                         np.array([[0.1, 0.0, -math.pi + 0.1, 1.0, 0.0]]), LAP)
    assert err[0, 0] == pytest.approx(-0.2) and err[0, 2] == pytest.approx(-0.2)
    rng = np.random.default_rng(0)
    cov = np.diag([0.01, 0.02, 0.03, 0.04, 0.05])
    e = rng.multivariate_normal(np.zeros(5), cov, size=4000)
    nees = M.nees(e, np.broadcast_to(cov, (4000, 5, 5)))
    assert nees.mean() == pytest.approx(M.NEES_DOF, rel=0.05)
    assert np.mean(nees <= M.NEES_CHI2_95) == pytest.approx(0.95, abs=0.015)
    assert math.isnan(M.nees(np.ones((1, 5)), np.zeros((1, 5, 5)))[0])


def test_live_view_renders_one_row_per_car_with_missing_values():
    from marlcc.vehicle.hil_sim.liveview import CarView, render

    rows = [CarView(0, 0.81, 2.5, 1.2, 3.4, 4, 0.3, "ok", False),
            CarView(1, 0.0, 0.1, -19.0, None, None, None, None, True)]
    text = render(rows, 12.3, 60, 1).splitlines()
    assert "t =  12.3 / 60 s" in text[0] and "collisions 1" in text[0]
    assert len(text) == 4
    assert text[2].split()[:4] == ["0", "0.81", "2.50", "+1.2"] and text[2].endswith("ok")
    assert text[3].endswith("CONTACT") and text[3].count(" - ") >= 2
    assert "starting up" in render(rows, -1.0, 60, 0)


def test_following_mask_and_platoon_leader():
    gap = np.array([[0.5, 0.6, 8.0], [0.55, 0.5, 7.9]])
    v = np.full_like(gap, 0.8)
    assert M.following(gap, v, 0.3, 0.6).tolist() == [[True, True, False], [True, True, False]]
    assert M.platoon_leader(gap) == 2
    assert M.platoon_order(np.array([1.0, 2.0, 3.0]), LAP, leader=2).tolist() == [2, 1, 0]

"""Controllers and the safety guard, as pure functions."""

import math

import numpy as np
import pytest

from marlcc.shared import features as shared_features
from marlcc.shared.linearization import output_acceleration
from marlcc.shared.model import TOY_CAR
from marlcc.shared.track import testbed as make_testbed
from marlcc.vehicle import control
from marlcc.vehicle.config import CaccSection, SafetySection
from marlcc.vehicle.features import NOTHING_AHEAD, Ahead, Conflict, find_ahead, next_conflict
from marlcc.vehicle.peers import FusedNeighbour
from marlcc.vehicle.safety import GuardInputs, SafetyGuard

P = TOY_CAR
C = CaccSection()
FREE = Conflict(10.0, False, 10.0, 0.0, None)


def neighbour(car_id, s, v=0.8) -> FusedNeighbour:
    return FusedNeighbour(car_id, np.array([s, 0.0, 0.0, v, 0.0]), np.eye(5) * 1e-3, 0.05, 0.0, 0.8)


@pytest.mark.parametrize("nu", [(0.3, 0.0), (-0.5, 0.2), (0.0, -0.4)])
def test_feedback_linearization_reproduces_the_virtual_control(nu):
    track = make_testbed()
    z = np.array([3.0, 0.02, 0.05, 0.8, 0.3])
    u = control.to_command(np.array(nu), z, P, track)
    achieved = output_acceleration(z, u, P, float(track.curvature_at(z[0])))
    np.testing.assert_allclose(achieved, nu, atol=1e-9)


def test_cacc_cruises_to_target_and_keeps_the_time_gap():
    z = np.array([0.0, 0.0, 0.0, 0.5, 0.0])
    assert control.cacc_virtual(z, NOTHING_AHEAD, FREE, 0.8, P, C)[0] == pytest.approx(C.cruise_gain_per_s * 0.3)
    z = np.array([0.0, 0.0, 0.0, 0.8, 0.0])
    desired = C.standstill_m + C.time_headway_s * 0.8
    at_gap = Ahead(True, desired, 0.0, 2, 5.0, 1e-3, 0.8, 0.0)
    assert control.cacc_virtual(z, at_gap, FREE, 0.8, P, C)[0] == pytest.approx(0.0)
    too_close = Ahead(True, desired - 0.2, 0.1, 2, 5.0, 1e-3, 0.7, -0.5)
    a = control.cacc_virtual(z, too_close, FREE, 0.8, P, C)[0]
    assert a == pytest.approx(-C.kp * 0.2 - C.kd * 0.1 + C.kff * -0.5)
    # The law is the trainer's: shared.features.cacc_accel with the same gains.
    assert a == pytest.approx(float(shared_features.cacc_accel(desired - 0.2, 0.8, 0.1, C.standstill_m,
                                                               C.time_headway_s, C.kp, C.kd)))


def test_lane_keeping_pushes_back_to_the_centre():
    left = control.cacc_virtual(np.array([0.0, 0.1, 0.0, 0.8, 0.0]), NOTHING_AHEAD, FREE, 0.8, P, C)
    right = control.cacc_virtual(np.array([0.0, -0.1, 0.0, 0.8, 0.0]), NOTHING_AHEAD, FREE, 0.8, P, C)
    assert left[1] < 0 < right[1]
    assert left[1] == pytest.approx(-C.lane_keeping_freq_radps**2 * 0.1)


def test_first_come_first_served_at_the_crossing():
    track = make_testbed()
    s_a, s_b = track.conflict_points[0]
    me = np.array([s_a - 1.2, 0.0, 0.0, 0.8, 0.0])
    nearer = [neighbour(2, s_b - 0.4)]  # reaches its pass of the crossing first
    conflict = next_conflict(float(me[0]), nearer, track, C.zone_m)
    assert conflict.distance_m == pytest.approx(1.2, abs=1e-6) and conflict.other_id == 2
    assert conflict.other_distance_m == pytest.approx(0.4, abs=1e-6)
    gap, closing, present = control.leader_terms(0.8, NOTHING_AHEAD, conflict, C)
    assert present and gap == pytest.approx(1.2 - C.stop_margin_m) and closing == 0.8
    assert control.cacc_virtual(me, NOTHING_AHEAD, conflict, 0.8, P, C)[0] < -0.5
    later = next_conflict(float(me[0]), [neighbour(2, s_b - 3.0)], track, C.zone_m)
    assert control.leader_terms(0.8, NOTHING_AHEAD, later, C) == (NOTHING_AHEAD.gap_m, 0.0, False)


def test_find_ahead_wraps_the_lap_and_fuses_an_agreeing_front_range():
    track = make_testbed()
    own = np.array([track.length_m - 0.3, 0.0, 0.0, 0.8, 0.0])
    others = [neighbour(2, 0.6, v=0.5), neighbour(3, 5.0)]
    ahead = find_ahead(own, 1e-3, others, track, P)
    assert ahead.car_id == 2 and ahead.gap_m == pytest.approx(0.9 - P.length_m)
    assert ahead.closing_speed_mps == pytest.approx(0.3)
    # A front range that sees it (shorter than the wall) and agrees: inverse-variance fusion, nearer the range.
    fused = find_ahead(own, 1e-3, others, track, P, front_range_m=0.45, wall_front_m=2.0)
    assert 0.45 < fused.gap_m < 0.5 and fused.gap_m - 0.45 < 0.5 - fused.gap_m
    # No connected car: what the range sees is the car ahead, closing at the range rate.
    alone = find_ahead(own, 1e-3, [], track, P, front_range_m=0.7, wall_front_m=2.0, range_closing_mps=0.2)
    assert alone.present and alone.car_id is None and (alone.gap_m, alone.closing_speed_mps) == (0.7, 0.2)
    assert not find_ahead(own, 1e-3, [], track, P, front_range_m=1.95, wall_front_m=2.0).present


def guard() -> SafetyGuard:
    return SafetyGuard(SafetySection(), P)


def healthy(**kw) -> GuardInputs:
    return GuardInputs(**({"speed_mps": 0.8, "estimator_valid": True, "imu_age_s": 0.01, "ranges_age_s": 0.05} | kw))


def test_guard_passes_a_healthy_command_within_rate_limits():
    g = guard()
    out = g.apply(0.5, 0.1, healthy(), 0.05)
    assert out.state == "ok"
    assert out.speed_mps == pytest.approx(SafetySection().speed_rate_mps2 * 0.05)  # rise limited from rest
    assert out.steering_rad == pytest.approx(0.1)
    out = g.apply(0.5, -0.4, healthy(), 0.05)
    assert out.steering_rad == pytest.approx(0.1 - SafetySection().steer_rate_radps * 0.05)


@pytest.mark.parametrize("inputs, state, steers", [
    (healthy(estimator_valid=False), "estimator_invalid", False),
    (healthy(imu_age_s=1.0), "imu_stale", True),  # the belief is sound: it keeps the lane while it stops
    (healthy(ranges_age_s=math.inf), "ranges_stale", False),
])
def test_guard_brings_the_car_to_a_controlled_stop(inputs, state, steers):
    g = guard()
    g.last_speed_mps, g.last_steering_rad = 1.0, 0.2
    speeds = []
    for _ in range(30):
        out = g.apply(1.0, -0.3, inputs, 0.05)
        assert out.state == state
        assert out.steering_rad < 0.2 if steers else out.steering_rad == pytest.approx(0.2)
        speeds.append(out.speed_mps)
    assert (out.steering_rad == pytest.approx(-0.3)) == steers  # the asked steering, rate-limited on the way
    decel = SafetySection().stop_decel_mps2
    assert speeds[0] == pytest.approx(1.0 - decel * 0.05)
    assert speeds[-1] == 0.0 and all(b <= a for a, b in zip(speeds, speeds[1:], strict=False))


def test_guard_zeroes_nonfinite_commands():
    g = guard()
    out = g.apply(float("nan"), 0.0, healthy(), 0.05)
    assert out.state == "nonfinite" and math.isfinite(out.speed_mps) and out.speed_mps == 0.0
    assert g.counts["nonfinite"] == 1


def test_guard_brakes_on_time_to_collision_and_min_gap():
    g = guard()
    g.last_speed_mps = 0.8
    out = g.apply(0.8, 0.0, healthy(ahead_gap_m=0.4, ahead_closing_mps=0.8), 0.05)  # TTC 0.5 s < 0.6 s
    assert out.state == "ttc_brake" and out.speed_mps == 0.0
    out = g.apply(0.8, 0.0, healthy(ahead_gap_m=0.05, ahead_closing_mps=0.0), 0.05)
    assert out.state == "min_gap"
    out = g.apply(0.8, 0.0, healthy(ahead_gap_m=1.0, ahead_closing_mps=0.1), 0.05)
    assert out.state == "ok"


def test_a_frozen_imu_signal_is_detected_after_the_limit_and_recovers():
    from marlcc.vehicle.health import FrozenSignal

    sig = FrozenSignal(limit=3)
    assert not any(sig.observe((0.1, 0.2, 9.8)) for _ in range(3))  # first reading + 2 repeats
    assert sig.observe((0.1, 0.2, 9.8))  # the 3rd repeat
    assert not sig.observe((0.1, 0.2, 9.81))  # any change: live again
    off = FrozenSignal(limit=0)
    assert not any(off.observe((1.0,)) for _ in range(100))

"""The HIL world: model integration, start positions, contacts, ray-cast ranges and IMU readings."""

import math

import numpy as np
import pytest

from marlcc.shared import model, sensors
from marlcc.shared import track as tracks
from marlcc.shared.track import start_grid
from marlcc.shared.xp import wrap_angle
from marlcc.vehicle.hil_sim.world import World, WorldConfig, contacts, footprints, segments_intersect

TRACK = tracks.testbed()


def quiet_world(cars: int = 5, **kw) -> World:
    return World(TRACK, WorldConfig.ideal(cars=cars, **kw))


def test_start_grid_even_and_clear_of_the_crossing():
    s = start_grid(TRACK, 5)
    spacing = np.diff(np.append(s, s[0] + TRACK.length_m))
    assert np.allclose(spacing, TRACK.length_m / 5)
    conflicts = np.array(TRACK.conflict_points).ravel()
    dist = np.abs((s[:, None] - conflicts[None, :] + TRACK.length_m / 2) % TRACK.length_m - TRACK.length_m / 2)
    assert dist.min() > 0.75  # L/20 = 0.805 m is the best an even spacing of 5 allows


def test_cars_are_randomized_and_start_near_their_grid_pose_not_on_it():
    w = World(TRACK, WorldConfig(seed=3))
    assert np.ptp(w.params.tau_speed_s) > 0 and np.ptp(w.params.friction_mu) > 0
    assert np.allclose(w.grid_s, start_grid(TRACK, 5))
    s, d, e = TRACK.to_track(w.x[:, 0], w.x[:, 1], w.x[:, 2])
    ds = (s - w.grid_s + TRACK.length_m / 2) % TRACK.length_m - TRACK.length_m / 2
    cfg = w.config
    assert np.abs(ds).max() <= cfg.start_jitter_m + 1e-6 and np.abs(d).max() <= cfg.start_jitter_m + 1e-6
    assert np.abs(e).max() <= cfg.start_jitter_rad + 1e-6
    assert np.abs(ds).min() > 0 and np.abs(d).min() > 0 and np.abs(e).min() > 0  # a real offset, every car
    assert np.ptp(d) > 0.005 and np.ptp(e) > math.radians(0.5)  # drawn per car
    assert not w.collisions
    still = World(TRACK, WorldConfig(seed=3, start_jitter_m=0.0, start_jitter_rad=0.0))
    s, d, e = TRACK.to_track(still.x[:, 0], still.x[:, 1], still.x[:, 2])
    assert np.allclose(d, 0.0, atol=1e-9) and np.allclose(e, 0.0, atol=1e-9)


def test_step_is_the_shared_model_with_actuator_limits():
    w = quiet_world()
    x0 = w.x.copy()
    for car in range(5):
        w.set_command(car, 1.0, 0.1)
    w.step(0.005)
    kappa = model.curvature_from_steering(0.1, w.params.wheelbase_m)
    u = model.limit_command(np.stack([np.ones(5), kappa], -1), x0[:, 3], w.params)
    expect = model.step_world(x0, u, w.params, 0.005)
    expect[:, 2] = wrap_angle(expect[:, 2])
    assert np.allclose(w.x[:, [0, 1, 3, 4]], expect[:, [0, 1, 3, 4]], atol=1e-12)
    assert np.allclose(wrap_angle(w.x[:, 2] - expect[:, 2]), 0.0, atol=1e-12)
    assert w.truth.size == 1 and np.allclose(w.truth.x[0], w.x)


def test_steering_is_clipped_at_the_servo_end_stop():
    w = quiet_world(cars=1)
    w.set_command(0, 1.0, 3.0)
    assert math.isclose(w.command[0, 1], math.tan(w.params.max_steer_rad[0]) / w.params.wheelbase_m[0])


def test_segments_intersect_hand_cases():
    a = np.array([0.0, 0.0, 1.0, 1.0])
    assert segments_intersect(a, np.array([0.0, 1.0, 1.0, 0.0]))
    assert not segments_intersect(a, np.array([2.0, 0.0, 3.0, 1.0]))
    assert segments_intersect(a, np.array([1.0, 1.0, 2.0, 0.0]))  # touching end points count


def test_driving_straight_off_the_lane_hits_the_wall_and_stops():
    w = quiet_world(cars=1)
    w.set_command(0, 1.5, 0.4)  # hard left turn on a straight: leaves the lane
    for _ in range(400):
        w.step(0.005)
    assert [c["kind"] for c in w.collisions] == ["wall"]
    assert w.stopped[0] and w.x[0, 3] == 0.0
    x_hold = w.x.copy()
    w.step(0.005)
    assert np.array_equal(w.x, x_hold)


def test_overlapping_cars_are_a_car_contact():
    w = quiet_world(cars=2)
    edges = footprints(np.array([[0.0, 0.0, 0.0, 0, 0], [0.3, 0.05, 0.3, 0, 0]]), w.params)
    wall, pair = contacts(edges, np.array([[10.0, 10.0, 11.0, 10.0]]))
    assert not wall.any() and pair[0, 1] and pair[1, 0] and not pair[0, 0]
    edges = footprints(np.array([[0.0, 0.0, 0.0, 0, 0], [0.5, 0.0, 0.0, 0, 0]]), w.params)
    assert not contacts(edges, np.array([[10.0, 10.0, 11.0, 10.0]]))[1].any()


def test_a_car_following_the_centreline_never_touches_anything():
    w = quiet_world(cars=5)
    for _ in range(2000):  # 10 s at 1 m/s: every car passes the crossing
        s, d, e = TRACK.to_track(w.x[:, 0], w.x[:, 1], w.x[:, 2])
        kappa = TRACK.curvature_at(s) - 4.0 * d - 2.0 * e
        for car in range(5):
            w.set_command(car, 0.8, float(np.arctan(kappa[car] * w.params.wheelbase_m[car])))
        w.step(0.005)
    assert w.collisions == []
    assert w.x[:, 3].min() > 0.7


def test_ranges_see_walls_and_the_car_ahead():
    w = quiet_world(cars=2)
    # car 0 on the first straight, car 1 half a metre ahead of it
    for car, s in ((0, 0.3), (1, 0.3 + 0.5 + w.params.length_m[0])):
        x, y, h = TRACK.to_world(np.array([s]), np.array([0.0]))
        w.x[car] = [x[0], y[0], h[0], 0.0, 0.0]
    r = dict(zip(sensors.MOUNT_NAMES, w.ranges(0), strict=True))
    side = TRACK.half_width_m - 0.5 * w.params.width_m[0]
    assert r["left"] == pytest.approx(side, abs=0.01) and r["right"] == pytest.approx(side, abs=0.01)
    assert r["front"] == pytest.approx(0.5, abs=0.02)


def test_ranges_noise_and_dropouts():
    w = World(TRACK, WorldConfig(cars=1, range_dropout=0.2, seed=1))
    reads = np.array([w.ranges(0) for _ in range(400)])
    assert 0.15 < np.mean(np.isnan(reads)) < 0.25
    side = reads[:, sensors.MOUNT_NAMES.index("left")]
    assert 0.005 < np.nanstd(side) < 0.02


def test_imu_gravity_rates_and_bias():
    w = World(TRACK, WorldConfig(cars=2, seed=4))
    reads = [w.imu(0) for _ in range(300)]
    acc = np.mean([r.accel_mps2 for r in reads], axis=0)
    gyro = np.mean([r.gyro_radps for r in reads], axis=0)
    assert acc[2] == pytest.approx(model.GRAVITY_MPS2, abs=0.1)
    assert np.allclose(gyro, w.gyro_bias[0], atol=0.002)
    assert np.std([r.gyro_radps[2] for r in reads]) == pytest.approx(sensors.IMU_GYRO_NOISE_RADPS, rel=0.3)


def test_imu_reads_the_turn():
    w = quiet_world(cars=1)
    w.x[0, 3] = 1.0
    w.set_command(0, 1.0, 0.2)
    for _ in range(200):
        w.step(0.005)
    r = w.imu(0)
    kappa = w.command[0, 1]
    assert r.gyro_radps[2] == pytest.approx(kappa * w.x[0, 3], rel=0.05)
    assert r.accel_mps2[1] == pytest.approx(w.x[0, 3] * w.x[0, 4], rel=0.1)


def test_ranges_match_the_estimators_measurement_model_around_the_lap():
    """With no other car around, the emulated ranges are shared.estimation.hx_ranges of the true state."""
    from marlcc.shared import estimation

    w = quiet_world(cars=1)
    walls = estimation.wall_segments(TRACK.walls)
    worst = 0.0
    for s in np.arange(0.0, TRACK.length_m, 0.05):
        for d, e in ((0.0, 0.0), (0.08, 0.15), (-0.06, -0.2)):
            x, y, h = TRACK.to_world(np.array([s]), np.array([d]))
            w.x[0] = [x[0], y[0], h[0] + e, 0.0, 0.0]
            z = np.array([[s, d, e, 0.0, 0.0]])
            expect = estimation.hx_ranges(z, TRACK.arrays, walls, rays_per_beam=3)[0]
            worst = max(worst, float(np.max(np.abs(w.ranges(0) - expect))))
    assert worst < 1e-6


def test_imu_matches_the_estimators_measurement_model():
    """Noise- and bias-free, the emulated IMU is shared.estimation.hx_imu of the true state and command."""
    from marlcc.shared import estimation

    w = quiet_world(cars=1)
    w.x[0, 3:] = [0.7, 0.3]
    w.set_command(0, 1.1, -0.2)
    w.step(0.005)
    s, d, e = TRACK.to_track(w.x[:, 0], w.x[:, 1], w.x[:, 2])
    z = np.array([s[0], d[0], e[0], w.x[0, 3], w.x[0, 4]])
    one = model.VehicleParams(**{f: float(getattr(w.params, f)[0]) for f in w.params.__dataclass_fields__})
    expect = estimation.hx_imu(z, w.applied[0], one)
    r = w.imu(0)
    assert r.accel_mps2[:2] == pytest.approx(expect[:2], abs=1e-9)
    assert r.gyro_radps[2] == pytest.approx(expect[2], abs=1e-9)


def test_the_default_worlds_sensors_are_not_the_estimators_model():
    """Each car's range finders sit off their nominal mounts and see through a wider beam: noise-free, its
    ranges differ from hx_ranges (a mismatch the filter must live with), and equal a cast through the car's
    real mounts with the world's beam."""
    from marlcc.shared import estimation

    w = World(TRACK, WorldConfig(cars=1, seed=5, range_noise_m=0.0, range_dropout=0.0, range_latency_s=0.0))
    assert np.abs(w.mount_error[..., :2]).max() > 0.0 and np.abs(w.mount_error[..., 2]).max() > 0.0
    walls = estimation.wall_segments(TRACK.walls)
    diffs = []
    for s in np.arange(0.0, TRACK.length_m, 0.25):
        x, y, h = TRACK.to_world(np.array([s]), np.array([0.0]))
        w.x[0] = [x[0], y[0], h[0], 0.0, 0.0]
        got = w.ranges(0)
        ox, oy, ang = sensors.beam_origins(x, y, h, w.mounts(0))
        assert np.allclose(got, sensors.cast_ranges(ox[0], oy[0], ang[0], walls, w.config.beam_rays,
                                                    w.config.beam_half_angle_rad), atol=1e-9)
        model_ranges = estimation.hx_ranges(np.array([[s, 0.0, 0.0, 0.0, 0.0]]), TRACK.arrays, walls, rays_per_beam=3)
        diffs.append(np.abs(got - model_ranges[0]))
    diffs = np.array(diffs)
    assert diffs.max() > 0.01  # a real mismatch somewhere on the lap ...
    assert np.median(diffs) < 0.02  # ... of the size a glued bracket gives, not a different car


def test_a_range_describes_the_world_its_latency_ago():
    w = quiet_world(cars=1, range_latency_s=0.05)
    x, y, h = TRACK.to_world(np.array([0.2]), np.array([0.0]))
    w.x[0] = [x[0], y[0], h[0], 1.0, 0.0]
    w.set_command(0, 1.0, 0.0)
    poses = []
    for _ in range(40):
        w.step(0.005)
        poses.append(w.x[0].copy())
    then = quiet_world(cars=1)
    then.x[0] = poses[-1 - 10]  # 0.05 s at 200 Hz
    assert np.allclose(w.ranges(0), then.ranges(0), atol=1e-9)
    now = quiet_world(cars=1)
    now.x[0] = poses[-1]
    assert not np.allclose(w.ranges(0)[0], now.ranges(0)[0], atol=1e-3)  # the front beam sees the car move


def test_a_misaligned_imu_reads_a_forward_acceleration_partly_sideways():
    w = quiet_world(cars=1, imu_misalignment_std_rad=0.05, seed=2)
    w.x_dot[0, 3] = 2.0  # straight-line acceleration, no turn
    r = w.imu(0)
    angle = w.imu_misalignment[0]
    assert r.accel_mps2[0] == pytest.approx(2.0 * math.cos(angle), abs=1e-9)
    assert r.accel_mps2[1] == pytest.approx(-2.0 * math.sin(angle), abs=1e-9)
    assert abs(angle) > 1e-3

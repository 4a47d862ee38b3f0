"""The car keeps itself safe (issue 10): range braking without beliefs, device health, actuator faults, odometry."""

import math

import numpy as np
import pytest
import serial

from marlcc.shared import estimation
from marlcc.shared.model import TOY_CAR
from marlcc.shared.track import wrap_s
from marlcc.vehicle.brain import CarBrain, Sample
from marlcc.vehicle.config import SafetySection, from_dict
from marlcc.vehicle.drivers.serial_port import SerialWriter
from marlcc.vehicle.estimator import BeliefEstimator
from marlcc.vehicle.health import DeviceRate
from marlcc.vehicle.peers import FusedNeighbour
from marlcc.vehicle.safety import GuardInputs, PowerCut, SafetyGuard

LIM = SafetySection()
MOUNTS = ("front", "front_left", "front_right", "left", "right")
ALL_OK = {"imu": "ok", **{f"ultrasonic.{m}": "ok" for m in MOUNTS}}


def healthy(**kw) -> GuardInputs:
    base = dict(speed_mps=0.8, estimator_valid=True, imu_age_s=0.01, ranges_age_s=0.05)
    return GuardInputs(**{**base, **kw})


def moving_guard(speed: float = 0.8) -> SafetyGuard:
    g = SafetyGuard(SafetySection(), TOY_CAR)
    g.last_speed_mps = speed
    return g


# ---------------------------------------------------------------------------------------------- the guard


@pytest.mark.parametrize("fused", [None, 2.0, 4.0])
def test_a_front_range_below_the_minimum_gap_brakes_whatever_the_fused_gap_says(fused):
    out = moving_guard().apply(0.8, 0.0, healthy(ahead_gap_m=fused, front_range_m=0.8 * LIM.min_gap_m), 0.05)
    assert out.state == "range_min_gap" and out.speed_mps == 0.0


def test_the_range_brake_needs_no_belief_and_beliefs_only_add_caution():
    # An obstacle only the range sees (no car believed ahead, or one believed far): brake on its TTC.
    for fused in (None, 3.0):
        out = moving_guard().apply(0.8, 0.0, healthy(ahead_gap_m=fused, range_obstacle_m=0.4,
                                                     range_closing_mps=0.8), 0.05)
        assert out.state == "range_ttc" and out.speed_mps == 0.0
    # A belief that says nearer than the range brakes too: caution is added, never removed.
    out = moving_guard().apply(0.8, 0.0, healthy(ahead_gap_m=0.3, ahead_closing_mps=0.8, range_obstacle_m=3.0), 0.05)
    assert out.state == "ttc_brake"
    # Nothing near: no brake; an obstacle at 0.5 m standing still caps the speed at what stops in time.
    assert moving_guard().apply(0.8, 0.0, healthy(), 0.05).state == "ok"
    out = moving_guard(0.6).apply(0.8, 0.0, healthy(range_obstacle_m=0.4, range_closing_mps=0.0), 0.05)
    room = 0.4 - LIM.min_gap_m - LIM.standstill_margin_m
    a, t = LIM.stop_decel_mps2, LIM.stop_reaction_s
    assert out.state == "ok" and out.speed_mps == pytest.approx(a * (math.sqrt(t * t + 2 * room / a) - t))
    assert out.speed_mps * t + out.speed_mps**2 / (2 * a) == pytest.approx(room)
    # Standing behind it within min_gap + standstill margin: the car does not inch forward.
    near = LIM.min_gap_m + 0.8 * LIM.standstill_margin_m
    out = moving_guard(0.0).apply(0.5, 0.0, healthy(range_obstacle_m=near, range_closing_mps=0.0), 0.05)
    assert out.state == "ok" and out.speed_mps == 0.0


def test_a_dead_front_beam_crawls_then_stops_the_car():
    g, dt = moving_guard(0.9), 0.05
    speeds, states = [], []
    for k in range(100):
        out = g.apply(0.9, 0.0, healthy(front_ok=False, front_bad_s=k * dt), dt)
        speeds.append(out.speed_mps)
        states.append(out.state)
    crawl_ticks = round(LIM.front_degraded_s / dt)
    assert set(states[:crawl_ticks]) == {"front_degraded"} and set(states[crawl_ticks:]) == {"front_fault"}
    assert max(speeds[10:crawl_ticks]) == pytest.approx(LIM.front_degraded_speed_mps)  # crawling
    assert speeds[-1] == 0.0 and all(b <= a + 1e-12 for a, b in zip(speeds, speeds[1:], strict=False))


@pytest.mark.parametrize("inputs, state", [
    (healthy(starting=True), "starting"),
    (healthy(actuator_ok=False), "actuator_fault"),
    (healthy(estimator_consistent=False), "estimator_inconsistent"),
    (healthy(pose_verified=False), "pose_suspect"),
    (healthy(imu_ok=False), "imu_fault"),
    (healthy(lateral_ok=False), "ranges_fault"),
])
def test_unhealthy_inputs_bring_a_controlled_stop(inputs, state):
    g = moving_guard(1.0)
    speeds = [g.apply(1.0, 0.0, inputs, 0.05) for _ in range(20)]
    assert {o.state for o in speeds} == {state}
    assert speeds[0].speed_mps == pytest.approx(1.0 - LIM.stop_decel_mps2 * 0.05) and speeds[-1].speed_mps == 0.0


# ---------------------------------------------------------------------------------------------- device health


def rate(**kw) -> DeviceRate:
    return DeviceRate(**{"expected_hz": 10.0, "window_s": 1.0, "min_fraction": 0.5, "max_factor": 2.0,
                         "max_bytes_per_s": 1.2 * 960, "max_error_fraction": 0.3, **kw})


def feed(r: DeviceRate, t0: float, t1: float, hz: float, bytes_per_frame: int = 4, errors_per_frame: float = 0.0,
         state: dict | None = None) -> str:
    """Ticks at 20 Hz from t0 to t1, frames at `hz`; returns the final state."""
    state = state if state is not None else {"next": t0, "bytes": 0, "errors": 0.0}
    t = t0
    while t < t1 - 1e-9:
        t += 0.05
        frames = []
        while hz > 0 and state["next"] <= t:
            frames.append(state["next"])
            state["next"] += 1.0 / hz
            state["bytes"] += bytes_per_frame
            state["errors"] += errors_per_frame
        r.update(t, frames, state["bytes"], int(state["errors"]))
    return r.state


def test_device_health_judges_rates_bytes_and_errors():
    assert feed(rate(), 0.0, 3.0, 10.0) == "ok"
    assert feed(rate(), 0.0, 3.0, 2.0) == "low_rate"  # a 2 Hz sensor is not alive
    assert feed(rate(), 0.0, 3.0, 40.0) == "high_rate"  # 4x its physical rate: implausible
    assert feed(rate(), 0.0, 3.0, 10.0, bytes_per_frame=200) == "byte_rate"  # more than 9600 baud carries
    assert feed(rate(), 0.0, 3.0, 10.0, errors_per_frame=1.0) == "errors"


def test_staleness_needs_a_sustained_rate_not_one_sample():
    r, st = rate(), {"next": 0.0, "bytes": 0, "errors": 0.0}
    assert feed(r, 0.0, 2.0, 10.0, state=st) == "ok"
    st["next"] = 10.0
    assert feed(r, 2.0, 4.0, 0.0, state=st) == "low_rate"  # silent
    r.update(4.05, [4.04], 0, 0)  # one sample arrives
    assert r.state == "low_rate"
    st["next"] = 4.1
    feed(r, 4.05, 4.5, 10.0, state=st)
    assert r.state != "ok"  # half a window back at rate: not yet
    feed(r, 4.5, 6.5, 10.0, state=st)
    assert r.state == "ok"
    r.refuse(6.5, "stuck")
    assert r.state == "stuck" and not r.ok


# ---------------------------------------------------------------------------------------------- the brain


def brain(**safety) -> CarBrain:
    devices = {"imu": "/dev/null", "motor": "/dev/null", "ultrasonic": {m: f"/dev/us_{m}" for m in MOUNTS}}
    return CarBrain(from_dict({"car": {"start_s_m": 0.2}, "devices": devices, "safety": safety}))


def test_a_near_front_range_brakes_the_car_even_when_the_believed_car_ahead_is_far():
    b = brain()
    b.estimator.reset(np.array([0.2, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    ahead_far = FusedNeighbour(9, np.array([2.2, 0.0, 0.0, 0.8, 0.0]), np.eye(5) * 1e-4, 0.05, 0.0, 0.8)
    for front, state in ((0.08, "range_min_gap"), (0.35, "range_ttc")):
        sample = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, ranges_new={"front": front},
                        ranges_fresh={"front": front}, front_closing_mps=0.8, imu_age_s=0.01, ranges_age_s=0.05,
                        device_health=dict(ALL_OK))
        b.guard_state.last_speed_mps = 0.8
        from marlcc.shared.belief import Belief

        peers = [Belief(car_id=9, seq=1, stamp_s=100.0, mean=ahead_far.mean, cov=ahead_far.cov)]
        b.fuse(peers, 100.0, sample)
        assert b.ahead.present and b.ahead.gap_m > 1.0  # the fused gap drops the range (it disagrees)
        decision = b.linearize(None, np.array([0.3, 0.0]), "cacc")
        cmd = b.guard(decision, sample, 0.05)
        assert cmd.state == state and cmd.speed_mps == 0.0


def _cast(b: CarBrain, z: np.ndarray, others: list[np.ndarray]) -> dict[str, float]:
    """What each beam of a car at track pose z reads: the walls and the footprints of cars at track poses `others`
    (the emulator's ray cast, noise-free)."""
    from marlcc.shared import sensors
    from marlcc.shared.track import to_world
    from marlcc.vehicle.hil_sim import world

    def world_pose(q):
        x, y, heading = to_world(b.track.arrays, q[0], q[1])
        return [float(x), float(y), float(heading) + q[2], float(q[3]), 0.0]

    segments = b.track.walls
    if others:
        segments = np.vstack([segments, world.footprints(np.array([world_pose(q) for q in others]), TOY_CAR)
                              .reshape(-1, 4)])
    mounts = tuple(b.estimator.mounts[m] for m in MOUNTS)
    x, y, psi, _, _ = world_pose(z)
    ox, oy, ang = sensors.beam_origins(np.array([x]), np.array([y]), np.array([psi]), mounts)
    cast = sensors.cast_ranges(ox[0], oy[0], ang[0], world.wall_segments(segments), b.estimator.rays_per_beam)
    return dict(zip(MOUNTS, (float(r) for r in cast), strict=True))


def test_a_car_standing_round_a_bend_brakes_the_car_on_its_angled_beam():
    """The fault matrix's motor:intermittent: car 2 stood at the exit of a loop with its belief 1 m ahead of it;
    car 1, its own belief right, came round the loop at 0.99 m/s. Its front beam read the outer wall, its
    front_left beam read car 2 from 1.1 m, but the hit point lay 0.5-0.8 m to the side of the car's straight axis,
    and the range brake fired only at 8 cm (a contact at 0.77 m/s). The map puts that point in the own lane."""
    b = brain()
    z = np.array([2.3, 0.0, -0.1, 0.99, 0.8])
    b.estimator.reset(z, np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    standing = np.array([3.48, 0.03, -0.014, 0.0, 0.0])
    clear, blocked = _cast(b, z, []), _cast(b, z, [standing])
    assert blocked["front"] == clear["front"] and blocked["front_left"] < clear["front_left"] - 0.5
    believed_ahead = FusedNeighbour(2, standing + np.array([1.0, 0, 0, 0, 0]), np.eye(5) * 1e-3, 0.05, 0.0, 0.0)
    from marlcc.shared.belief import Belief

    peers = [Belief(car_id=2, seq=1, stamp_s=100.0, mean=believed_ahead.mean, cov=believed_ahead.cov)]
    for ranges, state in ((clear, "ok"), (blocked, "range_ttc")):
        sample = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.8, ranges_new=dict(ranges), ranges_fresh=dict(ranges),
                        imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK))
        b.guard_state.last_speed_mps = 0.99
        b.fuse(peers, 100.0, sample)
        cmd = b.guard(b.linearize(None, np.array([0.3, 0.0]), "cacc"), sample, 0.05)
        assert cmd.state == state, (state, b.monitor.range_obstacle_m)
    mount = b.estimator.mounts["front_left"]
    assert b.monitor.range_obstacle_m == pytest.approx(
        mount.x_m - TOY_CAR.length_m / 2 + blocked["front_left"] * math.cos(mount.yaw_rad))


def test_an_angled_reading_off_the_own_lane_ahead_is_not_in_the_lane():
    b = brain()
    b.estimator.reset(np.array([2.3, 0.0, -0.1, 0.99, 0.8]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    front_left = b.estimator.mounts["front_left"]
    assert b._in_lane_ahead(front_left, 0.7)
    straight = brain()
    straight.estimator.reset(np.array([0.2, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    mounts = straight.estimator.mounts
    assert straight._in_lane_ahead(mounts["front_right"], 0.2)
    assert not straight._in_lane_ahead(mounts["front_right"], 0.45)  # past the right edge of the lane
    assert straight._in_lane_ahead(mounts["front"], 1.5)
    assert not straight._in_lane_ahead(mounts["front"], 2.2)  # past LANE_LOOKAHEAD_M


def test_a_car_stopped_askew_with_a_front_corner_at_the_wall_does_not_drive_off_into_it():
    """The fault matrix's motor:intermittent (on the lane-ahead rule's first run): car 2 had stopped 0.38 rad askew,
    its front_right beam 4 cm from the wall the map expected there, its front beam at 15 cm; the guard let it drive
    off, and it touched the wall at 0.24 m/s. The runtime never reverses, so the car stays stopped."""
    b = brain()
    for z, state in (([1.75, -0.12, -0.377, 0.0, 0.0], "range_min_gap"), ([1.75, 0.0, 0.0, 0.0, 0.0], "ok")):
        z = np.array(z)
        b.estimator.reset(z, np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
        ranges = _cast(b, z, [])
        assert ranges["front"] > LIM.min_gap_m
        sample = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, ranges_new=dict(ranges), ranges_fresh=dict(ranges),
                        imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK))
        b.guard_state.last_speed_mps = 0.0
        b.fuse([], 100.0, sample)
        cmd = b.guard(b.linearize(None, np.array([1.0, 0.0]), "cacc"), sample, 0.05)
        assert cmd.state == state, (ranges, b.monitor.range_obstacle_m)
        assert (cmd.speed_mps == 0.0) == (state != "ok")


def test_the_front_beam_is_implausible_when_it_sees_through_the_walls():
    b = brain()
    b.estimator.reset(np.array([4.0, 0.0, 0.0, 0.5, 0.4]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))  # in a loop
    wall_min, wall_max = b.wall_range_spread()["front"]
    assert wall_max < 2.0, "the front beam sees the loop's outer wall"
    for k in range(40):
        far = wall_max + 0.6
        sample = Sample(ranges_new={"front": far}, ranges_fresh={"front": far}, device_health=dict(ALL_OK))
        b.monitor.time_s = 0.1 * k
        b._range_obstacle(sample)
    assert b.monitor.front_implausible() and not b.guard_inputs(sample).front_ok
    brief = brain()
    brief.estimator.reset(b.estimator.mean, b.estimator.cov)
    for k in range(40):  # a second of it (a belief briefly off), then readings the walls explain
        r = wall_max + 0.6 if k < 10 else 0.5 * (wall_min + wall_max)
        brief._range_obstacle(Sample(ranges_new={"front": r}, ranges_fresh={"front": r}, device_health=dict(ALL_OK)))
        assert not brief.monitor.front_implausible()


def test_a_failed_motor_write_is_an_actuator_fault_and_the_belief_stops_trusting_the_command():
    b = brain()
    sample_ok = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, imu_age_s=0.01, ranges_age_s=0.05,
                       device_health=dict(ALL_OK))
    b.estimator.reset(np.array([0.2, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    b.applied = np.array([0.8, 0.0])
    b.estimate(0.05, sample_ok)
    decision = b.linearize(None, np.zeros(2), "cacc")
    b.guard_state.last_speed_mps = 0.8
    assert b.guard(decision, sample_ok, 0.05).state == "ok"
    std_before = b.estimator.std()[3]
    failed = Sample(**{**sample_ok.__dict__, "actuator_ok": False})
    for _ in range(int(LIM.actuator_timeout_s / 0.05) + 2):
        b.estimate(0.05, failed)
        cmd = b.guard(b.linearize(None, np.zeros(2), "cacc"), failed, 0.05)
        assert cmd.state == "actuator_fault"
    assert b.estimator.std()[3] > 1.3 * std_before  # the speed is less certain, though the IMU still informs it
    blind = Sample(**{**failed.__dict__, "imu_accel_xy": None, "imu_gyro_z": None})
    var = b.estimator.cov[3, 3]
    b.estimate(0.05, blind)
    assert b.estimator.cov[3, 3] >= var + LIM.actuator_speed_std_mps**2 * 0.05  # inflated every tick
    assert np.array_equal(b.applied, np.zeros(2))  # past the Maestro's timeout its throttle is neutral
    turning = brain()
    turning.applied = np.array([0.8, 0.3])
    turning.estimate(0.05, sample_ok)
    for _ in range(int(LIM.actuator_timeout_s / 0.05) + 2):
        turning.estimate(0.05, failed)
    assert np.array_equal(turning.applied, [0.0, 0.3])  # ... and its steering holds (home mode Ignore)


def test_a_stopped_car_keeps_its_belief_still_with_zero_speed_odometry():
    def stopped_drift(**safety) -> float:
        b = brain(**safety)
        b.estimator.reset(np.array([5.0, 0.0, 0.0, 0.05, 0.0]), np.diag([1e-4, 1e-4, 1e-3, 0.05, 0.05]))
        b.applied = np.zeros(2)
        quiet = Sample(imu_accel_xy=[0.01, -0.01], imu_gyro_z=0.002, imu_age_s=0.01, ranges_age_s=0.05,
                       device_health=dict(ALL_OK))
        for _ in range(400):  # 20 s standing
            b.estimate(0.05, quiet)
            b.applied = np.zeros(2)
        return abs(b.estimator.mean[0] - 5.0), b.estimator.std()[3], b.estimator.counters.zero_speed_updates

    drift, speed_std, updates = stopped_drift()
    assert updates > 350 and speed_std < 0.02 and drift < 0.05


def test_the_imu_rejected_tick_after_tick_makes_the_estimator_inconsistent():
    b = brain()
    b.estimator.reset(np.array([4.0, 0.0, 0.0, 0.8, 0.66]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))  # in a loop
    b.applied = np.array([0.8, 1 / 1.2])
    still = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, imu_age_s=0.01, ranges_age_s=0.05,
                   device_health=dict(ALL_OK))  # an IMU that says the car does not turn: stuck, or a dead motor
    for _ in range(LIM.imu_reject_ticks):
        b.estimate(0.05, still)
    inputs = b.guard_inputs(still)
    assert not inputs.estimator_consistent and b.monitor.inconsistent_events == 1
    assert SafetyGuard(LIM, TOY_CAR).reason_to_stop(inputs) == "estimator_inconsistent"
    # the status names the check: a gyro reading 0 where the loop turns at v * kappa = 0.67 rad/s
    assert b.monitor.view()["inconsistent_reasons"] == {"gyro": 1, "imu_gated": 1}  # and the gate refused it


# ---------------------------------------------------------------------------------------------- the motor port


class SlowSerial:
    """A pyserial stand-in whose first write times out."""

    def __init__(self) -> None:
        self.calls = 0
        self.data = b""

    def write(self, data: bytes) -> int:
        self.calls += 1
        if self.calls == 1:
            raise serial.SerialTimeoutException("Write timeout")
        self.data += data
        return len(data)

    def close(self) -> None:
        pass


def test_the_motor_port_survives_one_slow_write_without_closing():
    w = SerialWriter("/dev/maestro", 115200)
    w._serial = SlowSerial()
    assert not w.write(b"\x84\x00\x00\x00", 0.0)  # timed out: reported, counted
    assert w.connected and w.late_writes == 1 and w.reconnects == 0
    assert w.write(b"\x84\x01\x00\x00", 0.05)  # the next one goes out on the same port
    assert w._serial.data == b"\x84\x01\x00\x00"
    gone = SerialWriter("/dev/maestro", 115200, max_failures=3)
    gone._serial = type("Dead", (), {"write": lambda self, d: (_ for _ in ()).throw(OSError(5, "EIO")),
                                     "close": lambda self: None})()
    assert not gone.write(b"\x84", 0.0) and not gone.connected and gone.reconnects == 1  # a vanished port closes


def test_estimator_inflate_and_zero_speed_update():
    from marlcc.shared.track import testbed

    est = BeliefEstimator(TOY_CAR, testbed(), np.array([1.0, 0.0, 0.0, 0.4, 0.1]), np.eye(5) * 0.01)
    est.inflate_speed(0.25)
    assert est.cov[3, 3] == pytest.approx(0.26)
    est.update_zero_speed()
    assert abs(est.mean[3]) < 0.01 and abs(est.mean[4]) < 0.01 and est.std()[3] < 0.011


@pytest.mark.timeout(60)
def test_an_unplugged_maestro_changes_the_guard_state_in_the_runtime(tmp_path):
    from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
    from marlcc.vehicle.runtime import Runtime

    world = LoopbackWorld([0.5], seed=3).start()
    car = world.cars[0]
    cfg = world.config(car, zenoh={"listen": ["tcp/127.0.0.1:27531"]}, record={"enabled": False})
    rt = Runtime(cfg).open()
    try:
        states = [rt.tick(rt.rate.wait()).state for _ in range(60)]
        assert states[-1] == "ok" and rt.devices.actuator_ok
        car.motor.close()  # the Maestro's USB cable comes out
        states = [rt.tick(rt.rate.wait()).state for _ in range(5)]
        assert states[-1] == "actuator_fault" and not rt.devices.actuator_ok
        status = rt.status(rt.rate.wait())
        assert status["guard"]["state"] == "actuator_fault" and status["devices"]["motor"]["actuator_ok"] is False
        assert status["devices"]["motor"]["write_errors"] > 0
    finally:
        rt.close()
        world.close()


def test_a_gyro_offset_makes_the_estimator_inconsistent_within_about_a_second():
    b = brain()
    b.estimator.reset(np.array([0.3, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))  # a straight
    straight = dict(imu_accel_xy=[0.0, 0.0], imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK))
    for _ in range(40):  # a good gyro (bias 3 mrad/s): consistent
        b.applied = np.array([0.8, 0.0])
        b.estimate(0.05, Sample(imu_gyro_z=0.003, **straight))
    assert b.guard_inputs(Sample(**straight)).estimator_consistent
    ticks = 0
    while b.guard_inputs(Sample(**straight)).estimator_consistent and ticks < 60:
        b.applied = np.array([0.8, 0.0])
        b.estimate(0.05, Sample(imu_gyro_z=0.3, **straight))  # the `wrong` fault: +0.3 rad/s
        ticks += 1
    assert ticks <= 25, ticks


def gyro_offset_bouts(bouts: int, **safety) -> tuple[CarBrain, list[bool]]:
    """A car on a straight at 0.8 m/s whose gyro reads +0.3 rad/s off for 1.5 s, then right for 4 s (longer than
    the 2 s hold), `bouts` times: a fault that comes back after every stop (a steering trim reads the same
    way: the car turns where the command does not). Returns the brain and, per bout, whether the estimator
    was consistent again at its end."""
    b = brain(**safety)
    b.estimator.reset(np.array([0.3, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    straight = dict(imu_accel_xy=[0.0, 0.0], imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK))
    consistent_after = []
    for _ in range(bouts):
        for gyro, ticks in ((0.3, 30), (0.003, 80)):
            for _ in range(ticks):
                b.applied = np.array([0.8, 0.0])
                b.estimate(0.05, Sample(imu_gyro_z=gyro, **straight))
        consistent_after.append(b.guard_inputs(Sample(**straight)).estimator_consistent)
    return b, consistent_after


def test_an_inconsistency_that_comes_back_after_every_stop_latches_the_stop():
    """Stop and retry is right for a passing fault, not for a motor or IMU that answers wrongly every time: a
    steering trim of 0.05 rad stopped car 2 four times and its fifth start ended in the wall (fault matrix,
    motor:wrong). The third inconsistency stop within 30 s latches; the car stays stopped though the IMU agrees."""
    guard = SafetyGuard(LIM, TOY_CAR)
    b, consistent = gyro_offset_bouts(2)
    assert consistent == [True, True] and b.monitor.inconsistent_events == 2
    inputs = b.guard_inputs(Sample(device_health=dict(ALL_OK)))  # two: it may retry (once the ranges place it)
    assert not inputs.inconsistent_latched and guard.reason_to_stop(inputs) == "pose_suspect"
    b, consistent = gyro_offset_bouts(3)
    assert consistent == [True, True, True] and b.monitor.inconsistent_events == 3
    inputs = b.guard_inputs(Sample(device_health=dict(ALL_OK)))
    assert inputs.inconsistent_latched and guard.reason_to_stop(inputs) == "inconsistent_latched"
    assert b.monitor.view()["inconsistent_latched"]
    # 0 turns the latch off; events spread wider than the window do not latch
    for bouts, safety in ((4, {"inconsistent_latch_events": 0}), (3, {"inconsistent_latch_window_s": 10.0})):
        b, _ = gyro_offset_bouts(bouts, **safety)
        assert b.monitor.inconsistent_events == bouts
        assert not b.guard_inputs(Sample(device_health=dict(ALL_OK))).inconsistent_latched


def drive_a_chicane(gyro_offset_radps: float, seconds: float = 8.0) -> int:
    """A car at 0.9 m/s told to reverse its curvature every second (+-1.5 1/m: the policy's commands through the
    oval's chicane reach 1.1-1.9 1/m); its yaw rate follows the command through a yaw lag 30 % slower than the
    nominal tau_yaw_s (the HIL world draws it within +-30 %), the gyro reads it (noise 5 mrad/s) plus an offset.
    Returns the first tick its estimator was judged inconsistent (-1: never)."""
    b = brain()
    v, kappa = 0.9, 1.5
    truth = np.array([0.3, 0.0, 0.0, v, 0.0])
    b.estimator.reset(truth.copy(), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    rng = np.random.default_rng(2)
    r = 0.0
    for tick in range(int(seconds / 0.05)):
        b.applied = np.array([v, kappa if (tick // 20) % 2 == 0 else -kappa])
        r = v * b.applied[1] + (r - v * b.applied[1]) * np.exp(-0.05 / (1.3 * TOY_CAR.tau_yaw_s))
        b.estimate(0.05, Sample(imu_accel_xy=[-TOY_CAR.ref_offset_m * r * r, v * r],
                                imu_gyro_z=r + gyro_offset_radps + rng.normal(0.0, 0.005),
                                imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK)))
        if not b.guard_inputs(Sample(device_health=dict(ALL_OK))).estimator_consistent:
            return tick
    return -1


def test_a_curvature_reversal_is_not_a_gyro_bias_but_an_offset_through_it_is():
    """The yaw-rate check compared the gyro with v * kappa of the command: through a reversal the car's yaw lags
    the command and the 1-s mean residual passes 0.15 rad/s (here 0.20, as in a fleet log). On the oval's
    chicane cars that drove as told were judged inconsistent and relocalised (beliefs 0.3-0.9 m off). The
    check now runs the command through the model's yaw lag."""
    assert drive_a_chicane(0.0) == -1
    first = drive_a_chicane(0.3)
    assert 0 <= first <= 25, first


def start_from_standstill(motor_works: bool, seconds: float = 4.0) -> tuple[CarBrain, int]:
    """A car standing on the straight is told to go: the command ramps to 0.6 m/s at 1 m/s^2 (as the guard
    ramps it). The IMU (turn-on bias 0.02 m/s^2, noise 0.05) reads the acceleration of the true car: a first
    order lag to the command, or 0 with a dead motor. Returns the brain and the first tick it was inconsistent
    (-1: never)."""
    b = brain()
    b.estimator.reset(np.array([0.3, 0.0, 0.0, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    rng = np.random.default_rng(0)
    v_true, first = 0.0, -1
    for tick in range(int(seconds / 0.05)):
        b.applied = np.array([min(0.6, 0.05 * (tick + 1)), 0.0])
        accel = (b.applied[0] - v_true) / TOY_CAR.tau_speed_s if motor_works else 0.0
        v_true += 0.05 * accel
        b.estimate(0.05, Sample(imu_accel_xy=[accel + 0.02 + rng.normal(0.0, 0.05), 0.0], imu_gyro_z=0.0,
                                imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK)))
        if first < 0 and not b.guard_inputs(Sample(device_health=dict(ALL_OK))).estimator_consistent:
            first = tick
    return b, first


def test_a_dead_motor_at_a_start_from_standstill_makes_the_estimator_inconsistent():
    """The UKF's IMU model reads the acceleration as (v_cmd - v) / tau, so an IMU reading 0 pulls the believed
    speed up to the command: tick by tick the IMU then agrees with a belief that drives on while the car stands
    (a fleet run's car 4 stood for 10 s and its belief ran on until the front beam looked through a wall). The
    speed the IMU integrates over the last 2 s says otherwise; a working motor stays consistent."""
    b, first = start_from_standstill(motor_works=False)
    assert 0 <= first <= 50, first  # within 2.5 s of the start
    assert b.monitor.suspect_from_m is not None  # the belief's motion since then is suspect
    _, first = start_from_standstill(motor_works=True, seconds=8.0)
    assert first == -1



def test_a_car_driving_round_a_loop_is_consistent_though_its_imu_reads_the_centripetal_term():
    """The IMU sits ref_offset_m ahead of the rear axle, so in a loop it reads a_x = v' - ell r^2 (hx_imu). The
    speed check integrated a_x alone: at 1 m/s round the 1.2 m loop it missed 0.18 m/s in 2 s and, with an IMU
    bias of -0.02 m/s^2, called a car that drove as told `speed_unbacked` (clean fleet runs stopped cars for it)."""
    b = brain()
    v, kappa = 1.0, 1 / 1.2
    truth = np.array([4.0, 0.0, 0.0, v, v * kappa])
    b.estimator.reset(truth.copy(), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    rng = np.random.default_rng(1)
    for _ in range(160):  # 8 s
        b.applied = np.array([v, kappa])
        a_x, _, r = estimation.hx_imu(truth, b.applied, TOY_CAR)
        b.estimate(0.05, Sample(imu_accel_xy=[a_x - 0.02 + rng.normal(0.0, 0.05), v * r], imu_gyro_z=r,
                                imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK)))
        assert b.guard_inputs(Sample(device_health=dict(ALL_OK))).estimator_consistent, b.monitor.inconsistent_reasons


# ---------------------------------------------------------------------------------------------- re-localisation


def standing_on_the_straight(belief_s: float, front: float, suspect: bool,
                             heading: float = 0.0) -> tuple[CarBrain, Sample]:
    """A car standing on the straight before the crossing (the front beam sees the far wall), its belief at
    belief_s; `suspect`: the estimator was inconsistent over the last metre of the belief's motion."""
    b = brain()
    b.estimator.reset(np.array([belief_s, 0.0, heading, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    if suspect:
        b.monitor.odometer_m, b.monitor.suspect_from_m = 1.0, 0.0
    sample = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, ranges_new={"front": front, "left": 0.2, "right": 0.2},
                    ranges_fresh={"front": front, "left": 0.2, "right": 0.2}, imu_age_s=0.01, ranges_age_s=0.05,
                    device_health=dict(ALL_OK))
    return b, sample


def stand(b: CarBrain, sample: Sample, seconds: float) -> None:
    for _ in range(int(seconds / 0.05)):
        b.applied = np.zeros(2)
        b.estimate(0.05, sample)
        b.fuse([], 100.0, sample)
        b.guard(b.linearize(None, np.zeros(2), "cacc"), sample, 0.05)


@pytest.mark.parametrize("heading", [0.0, 0.2])
def test_a_belief_that_ran_ahead_while_the_estimator_was_inconsistent_is_relocalised_from_the_ranges(heading):
    """A dead motor: the belief ran on to s = 9.2 while the car stood at 8.4 (front range 1.26 m, the walls at
    the belief say 0.63 m: the beam seems to see through them). Standing, the car finds its place again and
    its front beam is healthy, so it does not stay in front_fault for ever; a heading error the belief picked
    up on the way (0.2 rad) is found too (the car stands aligned with its lane)."""
    b, sample = standing_on_the_straight(9.2, 1.26, suspect=True, heading=heading)
    stand(b, sample, 4.0)
    assert b.monitor.relocalisations == 1 and b.monitor.suspect_from_m is None
    assert abs(b.estimator.mean[0] - 8.4) < 0.08 and b.estimator.std()[0] < 0.06 and abs(b.estimator.mean[2]) < 0.05
    assert not b.monitor.front_implausible() and b.guard_inputs(sample).front_ok
    assert b.estimator.counters.relocalisations == 1


@pytest.mark.parametrize("belief_s, offset", [(4.0, -1.5), (9.0, -2.5), (12.5, -3.0)])
def test_relocalising_along_the_track_keeps_the_world_heading_of_a_car_that_stood(belief_s, offset):
    """A belief that ran on through a curve while the car stood: moved back, its world heading stays what the
    gyro kept (its error relative to the lane changes by the lane's turn over the offset, up to ~1 rad here)."""
    est = brain().estimator
    est.reset(np.array([belief_s, 0.02, 0.05, 0.0, 0.0]), np.diag([1e-2, 1e-4, 1e-3, 1e-4, 1e-4]))
    heading_before = float(estimation.world_pose(est.x, est.arrays)[2])
    est.relocalise_along(offset, 0.05)
    x, y, heading = (float(v) for v in estimation.world_pose(est.x, est.arrays))
    assert math.isclose(math.remainder(heading - heading_before, 2 * math.pi), 0.0, abs_tol=1e-9)
    assert est.x[0] == pytest.approx(wrap_s(est.arrays, belief_s + offset))


def test_a_beam_that_sees_through_the_walls_without_an_inconsistency_stays_implausible():
    """The same readings with a consistent estimator are a broken beam (a `wrong` range finder), not a wrong pose."""
    b, sample = standing_on_the_straight(9.2, 1.26, suspect=False)
    stand(b, sample, 4.0)
    assert b.monitor.relocalisations == 0 and abs(b.estimator.mean[0] - 9.2) < 0.1  # the gate keeps the rest out
    assert b.monitor.front_implausible() and b.guard_state.counts["front_fault"] > 0


@pytest.mark.parametrize("found", [True, False])
def test_a_car_whose_pose_is_suspect_stays_stopped_until_it_has_relocalised(found):
    """The estimator's inconsistency hold has run out, but the belief ran on while the car stood: the car does not
    drive on that belief (a CI run drove one into a wall) until the ranges have placed it again. 1.26 m: they
    place it (8.4 m); 2.6 m: no pose within reach explains the front beam, so the car stays stopped."""
    b, sample = standing_on_the_straight(9.2, 1.26 if found else 2.6, suspect=True)
    b.guard_state.last_speed_mps = 0.5
    states, speeds = [], []
    for _ in range(int(4.0 / 0.05)):
        b.estimate(0.05, sample)
        b.fuse([], 100.0, sample)
        cmd = b.guard(b.linearize(None, np.array([1.0, 0.0]), "cacc"), sample, 0.05)
        states.append(cmd.state)
        speeds.append(cmd.speed_mps)
        if b.monitor.relocalisations:
            break
    assert b.monitor.time_s >= b.monitor.inconsistent_until_s  # no inconsistency holds it
    assert states[0] == "pose_suspect" and speeds[0] < 0.5 and max(speeds[20:-1]) == 0.0
    if found:  # from the tick it is placed again, it may drive
        assert b.monitor.relocalisations == 1 and states[-1] == "ok" and speeds[-1] > 0.0
    else:
        assert set(states) == {"pose_suspect"} and len(states) == 80 and speeds[-1] == 0.0


@pytest.mark.parametrize("obstacle_m, verified", [(None, True), (0.15, False)])
def test_a_suspect_pose_in_a_loop_where_many_places_fit_is_kept_if_its_own_place_fits(obstacle_m, verified):
    """A car whose motor died in a loop, its belief right (the CI fault fleet): along the arc every place gives
    the same ranges, so no one place can be chosen; the belief's own place fits, so it is kept and the car may
    drive again (else it stood for the rest of the run). A front reading of 0.15 m (an obstacle) fits no place
    within reach: the pose stays suspect. What the ranges cannot tell, they cannot
    tell: a belief off along the arc would be kept too."""
    b = brain()
    belief = np.array([4.22, -0.026, -0.215, 0.0, 0.0])
    b.estimator.reset(belief, np.diag([1e-4] * 5))
    mounts = ["front", "left", "right"]
    ranges = dict(zip(mounts, (float(r) for r in b.estimator.expected_ranges(belief[None], mounts)[0]), strict=True))
    assert ranges["front"] < 4.0
    if obstacle_m is not None:
        ranges["front"] = obstacle_m
    b.monitor.odometer_m, b.monitor.suspect_from_m = 4.0, 0.0  # the last 4 m are unverified
    sample = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, ranges_new=dict(ranges), ranges_fresh=dict(ranges),
                    imu_age_s=0.01, ranges_age_s=0.05, device_health=dict(ALL_OK))
    stand(b, sample, 3.0)
    assert b.monitor.relocalisations == 0 and b.monitor.relocalise_attempts >= 1
    assert (b.monitor.suspect_from_m is None) == verified and b.monitor.verified_in_place == int(verified)
    assert abs(b.estimator.mean[0] - 4.22) < 0.02  # not moved either way
    assert b.guard_inputs(sample).pose_verified == verified


@pytest.mark.parametrize("front", [0.3, 2.6])
def test_relocalisation_never_explains_away_an_obstacle_nor_accepts_what_no_pose_gives(front):
    """Suspect, with a front range nearer than the walls at the belief (0.3 m: an obstacle; only positions
    behind are tried, whose walls are farther) or farther than any pose within reach gives (2.6 m): no move."""
    b, sample = standing_on_the_straight(9.2, front, suspect=True)
    stand(b, sample, 3.0)
    assert b.monitor.relocalisations == 0 and abs(b.estimator.mean[0] - 9.2) < 0.1
    assert b.monitor.suspect_from_m is not None


def test_a_side_or_angled_beam_that_repeats_itself_while_moving_is_stuck_and_not_used():
    """A stuck front_left range finder (the fault matrix's ultrasonic.front_left:stuck) pulled the belief's lateral
    pose until the car touched the wall at 0.83 m/s; the brain now drops a beam that repeats itself while moving."""
    b = brain()
    b.estimator.reset(np.array([8.5, 0.0, 0.0, 0.5, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    rng = np.random.default_rng(0)
    for k in range(LIM.front_stuck_samples + 5):
        ranges = {"front": 1.19 - 0.025 * k + rng.normal(0, 0.01), "front_left": 0.412,
                  "right": 0.2 + rng.normal(0, 0.01)}
        b.applied = np.array([0.5, 0.0])
        b.estimate(0.05, Sample(ranges_new=ranges, ranges_fresh=ranges, imu_age_s=0.01, ranges_age_s=0.05,
                                device_health=dict(ALL_OK)))
        b.applied = np.array([0.5, 0.0])
    assert b.stuck("front_left") and not b.stuck("right") and not b.stuck("front")
    assert b.guard_inputs(Sample(device_health=dict(ALL_OK))).lateral_ok  # the right beam still keeps the lane
    standing = brain()
    for _ in range(LIM.front_stuck_samples + 5):  # a standing car's beams may repeat themselves
        standing.estimate(0.05, Sample(ranges_new={"left": 0.2}, ranges_fresh={"left": 0.2}, imu_age_s=0.01,
                                       ranges_age_s=0.05, device_health=dict(ALL_OK)))
    assert not standing.stuck("left")


def test_a_stuck_beam_is_dropped_early_where_the_map_says_its_range_should_have_moved():
    """A stuck front_right beam (fault matrix ultrasonic.front_right:stuck) dragged the belief 0.3 m back along the
    track in the 2 s the 20-repeat check needed, and car 2 left the lane. Where the wall range the map predicts
    for a beam moves by beam_stuck_change_m while the beam repeats itself beam_stuck_fast_samples times, the beam
    is stuck at once; a repeated range where the prediction holds still (a wall alongside) waits for the 20."""
    b = brain()
    b.estimator.reset(np.array([8.5, 0.0, 0.0, 0.5, 0.0]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    flagged = {}
    for k in range(LIM.front_stuck_samples - 2):
        ranges = {"front_left": 0.412, "right": 0.2}  # front_left frozen; right repeats beside a wall
        b.applied = np.array([0.5, 0.0])
        b.estimate(0.05, Sample(ranges_new=ranges, ranges_fresh=ranges, imu_age_s=0.01, ranges_age_s=0.05,
                                device_health=dict(ALL_OK)))
        for m in ranges:
            if b.stuck(m):
                flagged.setdefault(m, k)
    _, _, first, now = b.monitor.repeats["right"]
    assert abs(now - first) < LIM.beam_stuck_change_m  # the prediction for the right beam barely moved
    assert flagged == {"front_left": LIM.beam_stuck_fast_samples}, flagged


def test_the_lag_fit_recovers_a_beams_delay_and_waits_for_excitation():
    """beam_lag_s: a reading tau late has innovation -tau x the predicted range rate; the least-squares fit gives
    tau back through range noise, and no answer while the predicted ranges hardly moved (a straight)."""
    from marlcc.vehicle.brain import beam_lag_s

    rng = np.random.default_rng(1)
    rates = rng.uniform(-1.0, 1.0, 40)
    for tau in (0.0, 0.2):
        pairs = [(-tau * r + rng.normal(0.0, 0.01), r) for r in rates]
        assert beam_lag_s(pairs) == pytest.approx(tau, abs=0.02)
    still = [(rng.normal(0.0, 0.01), 0.01) for _ in range(40)]
    assert beam_lag_s(still, min_excitation_m2ps2=1.0) is None
    assert beam_lag_s([]) is None


def _drive_with_beams(delays_s: dict[str, float], seconds: float = 12.0, s0: float = 0.2):
    """A brain whose belief sits on the true path of a car driving the testbed lane at 0.8 m/s (reset every tick
    one tick back, so that its prediction brings it to the truth: this exercises the beam checks alone), fed each
    beam's true range `delays_s[mount]` seconds late (10 Hz per beam) with 1 cm of noise. Returns the brain and
    the tick at which each beam was first judged delayed."""
    b = brain()
    est = b.estimator
    mounts = ("front_left", "front_right", "left", "right")
    tick, v, flagged = 0.05, 0.8, {}
    rng = np.random.default_rng(2)
    for k in range(int(seconds / tick)):
        t = k * tick
        z = np.array([wrap_s(est.arrays, s0 + v * t), 0.0, 0.0, v, 0.0])
        est.reset(np.array([wrap_s(est.arrays, z[0] - v * tick), 0.0, 0.0, v, 0.0]),
                  np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
        ranges = {}
        for m in mounts if k % 2 == 0 else ():
            z_then = z.copy()
            z_then[0] = wrap_s(est.arrays, s0 + v * max(t - delays_s.get(m, 0.0), 0.0))
            ranges[m] = float(estimation.hx_ranges(z_then[None, :], est.arrays, est.walls, (est.mounts[m],),
                                                   est.rays_per_beam)[0, 0]) + rng.normal(0.0, 0.01)
        b.applied = np.array([v, 0.0])
        b.estimate(tick, Sample(ranges_new=ranges, ranges_fresh=ranges, imu_age_s=0.01, ranges_age_s=0.05,
                                device_health=dict(ALL_OK)))
        for m in b.monitor.delayed:
            flagged.setdefault(m, k)
    return b, flagged


def test_a_side_front_beam_that_reports_late_is_judged_delayed_and_not_used():
    """A front_right beam reporting the world 0.2 s late (the fault matrix's ultrasonic.front_right:delayed) passed
    the per-beam gate through the curves, pulled the belief 1 m along the track and car 2 into the wall. Its lag
    behind the map's prediction is fitted and the beam dropped; the on-time beams of the same car stay in use."""
    b, flagged = _drive_with_beams({"front_right": 0.2})
    assert set(flagged) == {"front_right"}, flagged
    sample = Sample(device_health=dict(ALL_OK))
    assert not b.usable(sample, "front_right") and b.genuine(sample, "front_right")  # the range brake still sees it
    assert all(b.usable(sample, m) for m in ("front_left", "left", "right"))
    assert b.guard_inputs(sample).lateral_ok


def test_beams_on_time_are_never_judged_delayed():
    """The check's false alarms: 20 s of the testbed (its curves and the crossing) with every beam on time flags
    none, and every beam's relative delay stays below the threshold."""
    b, flagged = _drive_with_beams({}, seconds=20.0)
    assert flagged == {}
    peaks = b.monitor.view()["beam_lag_peak_s"]
    assert set(peaks) == {"front_left", "front_right", "left", "right"}, peaks
    assert max(peaks.values()) < LIM.beam_lag_max_s, peaks


def test_the_power_is_cut_after_an_unbroken_stop_the_wheels_may_ignore_and_stays_cut():
    cut = PowerCut(after_s=0.5, closing_mps=0.2)
    ticks = [(0.05 * i, "estimator_inconsistent" if 4 <= i < 12 else "ok") for i in range(20)]  # 0.4 s
    assert not any(cut.update(t, state, 0.0) for t, state in ticks)  # 0.4 s of it, then a break: not cut
    for i in range(20, 40):
        if cut.update(0.05 * i, "range_ttc", 0.1):  # braking on the range, which no longer closes: obeyed
            break
    assert not cut.cut
    states = [cut.update(0.05 * i, "range_min_gap", 0.8) for i in range(40, 60)]  # still closing at 0.8 m/s
    assert states.index(True) == 10 and cut.reason == "range_min_gap"  # 0.5 s after the ignored brake began
    assert cut.update(5.0, "ok", 0.0) and cut.view()["cut"]  # latched: a person resets an e-stop
    never = PowerCut(after_s=0.0, closing_mps=0.2)
    assert not any(never.update(0.05 * i, "estimator_inconsistent", 0.0, outputs_held=True) for i in range(100))
    proof = PowerCut(after_s=0.5, closing_mps=0.2)
    assert proof.update(1.0, "actuator_fault", 0.0, outputs_held=True) and proof.reason == "outputs_held"
    writes_fail = PowerCut(after_s=0.5, closing_mps=0.2)  # the Maestro's own timeout brakes: no cut on that alone
    assert not any(writes_fail.update(0.05 * i, "actuator_fault", 0.0) for i in range(100))


def test_outputs_that_do_not_follow_their_targets_fail_the_readback_and_a_held_throttle_is_told_apart():
    from marlcc.vehicle.health import OutputReadback

    rb = OutputReadback(tolerance_quarter_us=8, ticks=3)
    assert rb.check(None)  # nothing asked yet
    rb.expect((6000, 6400))
    assert rb.check([6004, 6395])  # within the rounding
    for _ in range(2):
        rb.expect((6000, 6500))
        assert rb.check([6000, 6400])  # 100 quarter-us off (throttle below its target), not yet 3 ticks in a row
    rb.expect((6000, 6500))
    assert not rb.check(None) and rb.mismatches == 2 and rb.unanswered == 1  # third bad tick: unanswered
    assert not rb.held_forward  # below the target, then no answer: a slow or dead controller, not a held throttle
    rb.expect((6000, 6500))
    assert not rb.check([6000, 6500])  # one good answer does not clear it (a held output the target met again)
    for _ in range(2):
        rb.expect((6000, 6500))
        rb.check([6000, 6500])
    assert rb.ok  # three good ticks in a row: it follows again
    rb.expect(None)  # the write failed: nothing to compare
    assert rb.check(None) and rb.unanswered == 1
    for target in (6450, 6400, 6350, 6300):  # the car brakes; the answered outputs stand still at 6500
        rb.expect((6000, target))
        rb.check([6000, 6500])
    assert rb.held_forward and not rb.ok
    lagging = OutputReadback(tolerance_quarter_us=8, ticks=3)
    for target, answer in ((6450, 6500), (6400, 6480), (6350, 6440), (6300, 6400)):  # late but moving: not held
        lagging.expect((6000, target))
        lagging.check([6000, answer])
    assert not lagging.held_forward and not lagging.ok
    reversed_esc = OutputReadback(tolerance_quarter_us=8, ticks=3, throttle_sign=-1)
    for target in (6050, 6100, 6150, 6200):  # a shorter pulse is faster: held at 6000 is above these targets
        reversed_esc.expect((6000, target))
        reversed_esc.check([6000, 6000])
    assert reversed_esc.held_forward
    off = OutputReadback(tolerance_quarter_us=8, ticks=0)
    off.expect((6000, 6400))
    assert off.expected is None and off.check([0, 0]) and not off.held_forward


def test_a_car_stopping_for_its_actuator_keeps_steering_and_one_stopping_for_its_belief_holds_the_wheels():
    for inputs, steers in ((healthy(actuator_ok=False), True), (healthy(imu_age_s=1.0), True),
                           (healthy(imu_ok=False), True), (healthy(estimator_consistent=False), False)):
        g = moving_guard()
        g.last_steering_rad = 0.0
        cmd = g.apply(0.8, 0.3, inputs, 0.5)  # the lane keeping asks for 0.3 rad at a bend's entry
        assert cmd.speed_mps < 0.8 and (cmd.steering_rad > 0.0) == steers, (inputs, cmd)


@pytest.mark.parametrize("relay", ["", "/dev/null"])
def test_only_a_car_whose_relay_cut_the_power_predicts_an_unpowered_car(relay):
    b = brain()
    b.cfg.devices.relay = relay
    b.estimator.reset(np.array([0.2, 0.0, 0.0, 0.8, 0.0]), np.diag([1e-4] * 5))
    b.applied = np.array([0.8, 0.0])
    held = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.0, imu_age_s=0.01, ranges_age_s=0.05,
                  device_health=dict(ALL_OK), outputs_held=True)
    b.estimate(0.05, held)
    b.guard(b.linearize(None, np.zeros(2), "cacc"), held, 0.05)
    assert b.power_cut.cut  # the guard decides either way (and the status says so)
    b.estimate(0.05, held)
    assert (b.applied[0] == 0.0) == bool(relay)  # without a relay nothing was cut: the wheels still get the command


@pytest.mark.parametrize("relay", ["", "/dev/null"])
def test_an_unpowered_car_stands_in_its_belief_whatever_a_biased_gyro_says(relay):
    # imu:wrong in the fault matrix: the gyro reads +0.3 rad/s. The car stops (estimator_inconsistent), the relay
    # cuts the ESC; the IMU is never quiet, so the zero-speed rule that asks it never fired, and the standing car
    # believed 0.05 m/s in a loop (the gyro explained as v x the held steering) for the rest of the run.
    b = brain()
    b.cfg.devices.relay = relay
    b.estimator.reset(np.array([2.3, 0.0, 0.0, 0.05, 0.04]), np.diag([1e-4, 1e-4, 1e-3, 0.05, 0.05]))
    b.applied = np.array([0.0, 1 / 1.2])  # stopped in the loop, the steering held at its curvature
    b.power_cut.cut_s, b.power_cut.reason = 0.0, "estimator_inconsistent"
    biased = Sample(imu_accel_xy=[0.0, 0.0], imu_gyro_z=0.3, imu_age_s=0.01, ranges_age_s=0.05,
                    device_health=dict(ALL_OK))
    for _ in range(int(LIM.unpowered_stop_s / 0.05) + 1):  # the coast: the IMU is still asked
        b.estimate(0.05, biased)
    s_then = b.estimator.mean[0]
    for _ in range(340):  # 17 s more standing
        b.estimate(0.05, biased)
    drift = abs(b.estimator.mean[0] - s_then)
    if relay:
        assert b.estimator.counters.zero_speed_updates >= 340 and drift < 0.01 and abs(b.estimator.mean[3]) < 0.01
    else:  # no relay, nothing was cut: the car may still be driven (a held throttle), the IMU stays its witness
        assert b.estimator.counters.zero_speed_updates == 0 and drift > 0.3  # and the belief runs on

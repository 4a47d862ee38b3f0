"""The runtime end to end on pty loopback devices and loopback Zenoh: nothing but bytes in, commands out."""

import json
import math
import threading
import time

import numpy as np
import pytest
import zenoh

from marlcc.shared import belief, topics
from marlcc.vehicle import log_schema
from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
from marlcc.vehicle.peers import zenoh_config
from marlcc.vehicle.ratekeeper import RateKeeper
from marlcc.vehicle.recorder import Recorder, dumps, loads, read_log
from marlcc.vehicle.runtime import Runtime

pytestmark = pytest.mark.timeout(120)


class Running:
    """A runtime ticking in its own thread until stopped."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime.open()
        self.thread = threading.Thread(target=runtime.run, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.runtime.stop_event.set()
        self.thread.join(timeout=5.0)
        self.runtime.close()


def wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def test_two_runtimes_exchange_beliefs_and_bad_messages_are_dropped(tmp_path):
    world = LoopbackWorld([0.5, 1.9], seed=1).start()
    ports = ["tcp/127.0.0.1:27481", "tcp/127.0.0.1:27482"]
    cars = []
    try:
        for i, car in enumerate(world.cars):
            cfg = world.config(car, car={"fleet": "pair"}, zenoh={"listen": [ports[i]], "connect": ports[:i]},
                               record={"directory": str(tmp_path)})
            cars.append(Running(Runtime(cfg)))
        first, second = (c.runtime for c in cars)
        assert wait_for(lambda: first.table.accepted > 20 and second.table.accepted > 20, 10.0)
        assert first.table.peers[2].latest.car_id == 2 and second.table.peers[1].latest.car_id == 1
        # The belief car 1 holds of car 2 is near where car 2 believes itself, and it is the car ahead.
        assert first.brain.ahead is not None and first.brain.ahead.car_id == 2
        own2 = second.brain.estimator.mean[0]
        assert abs(first.table.peers[2].latest.mean[0] - own2) < 0.2

        # A hostile or broken peer: unsigned, replayed, malformed messages and a car outside the roster.
        attacker = zenoh.open(zenoh_config([], ports, False))
        captured = []
        tap = attacker.declare_subscriber(topics.BELIEF.key("pair", 2),
                                          lambda sample: captured.append(sample.payload.to_bytes()))
        try:
            assert wait_for(lambda: captured, 5.0)
            good = first.table.peers[2].latest
            bad = [  # unsigned
                (topics.BELIEF.key("pair", car), belief.encode(belief.Belief(
                    car_id=car, seq=10**6, stamp_s=time.time(), mean=good.mean, cov=good.cov))) for car in (1, 2)]
            bad += [(topics.BELIEF.key("pair", car), b"\x01\x02garbage") for car in (1, 2)]  # malformed
            bad += [(topics.BELIEF.key("pair", 5), captured[-1]),  # car 5 is not in the roster: bad key
                    (topics.BELIEF.key("pair", 2), captured[-1])]  # replayed: car 2's own signed bytes again
            before = {r: dict(c.runtime.table.drops) for r, c in enumerate(cars)}
            ticks_before = first.rate.index
            for key, payload in bad:
                attacker.put(key, payload)
            assert wait_for(lambda: all(
                c.runtime.table.drops[r] > before[i][r] for i, c in enumerate(cars)
                for r in ("unsigned", "bad_key", "malformed"))
                and first.table.drops["replayed"] > before[0]["replayed"], 5.0), [c.runtime.table.drops for c in cars]
        finally:
            tap.undeclare()
            attacker.close()
        assert 5 not in first.table.peers and 6 not in first.table.peers and 7 not in first.table.peers
        assert wait_for(lambda: first.rate.index > ticks_before + 10, 3.0)  # still running
        assert all(c.thread.is_alive() for c in cars)
    finally:
        for c in cars:
            c.stop()
        world.close()


def test_imu_unplugged_mid_run_gives_a_controlled_stop_and_the_loop_keeps_running(tmp_path):
    world = LoopbackWorld([0.5], seed=2).start()
    car = world.cars[0]
    cfg = world.config(car, zenoh={"listen": ["tcp/127.0.0.1:27491"]}, record={"directory": str(tmp_path)})
    running = Running(Runtime(cfg))
    rt = running.runtime
    try:
        assert wait_for(lambda: car.commands and car.commands[-1][1] > 0.5, 10.0), "the car never got going"
        unplugged_at = world.t
        car.imu.close()
        limit = cfg.safety.imu_stale_s + 0.8 / cfg.safety.stop_decel_mps2 + 0.3  # detect + ramp + slack
        assert wait_for(lambda: car.commands[-1][1] == 0.0, limit + 2.0)
        stopped = next(t for t, speed, _ in car.commands if t > unplugged_at and speed == 0.0)
        assert stopped - unplugged_at <= limit
        speeds = [s for t, s, _ in car.commands if t > unplugged_at + cfg.safety.imu_stale_s + 0.1]
        assert all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:], strict=False))  # ramped, no restart
        assert rt.last_command.state == "imu_stale"
        ticks = rt.rate.index
        assert wait_for(lambda: rt.rate.index > ticks + 10, 3.0) and running.thread.is_alive()
        assert rt.devices.imu.health().reconnects >= 1
    finally:
        running.stop()
        world.close()
    # On close the motor got neutral, and the log is complete and replays exactly.
    assert car.motor_parser.stats.frames > 0
    log = next(tmp_path.glob("*.mcap"))
    ticks = [r for topic, r in read_log(log) if topic == "/tick"]
    assert len(ticks) > 20 and ticks[-1]["command"]["state"] == "imu_stale"
    assert_log_follows_its_schemas(log)


def assert_log_follows_its_schemas(log):
    """Every channel of a car's log has its named JSON Schema, and every message (as the `mcap` library reads
    it, standard JSON) is valid under it; the Foxglove channels are there: the track once, a pose per tick."""
    import jsonschema
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with log.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert (schema.name, json.loads(schema.data)) == log_schema.CHANNELS[channel.topic]
            jsonschema.validate(json.loads(message.data), json.loads(schema.data),
                                cls=jsonschema.Draft202012Validator)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/config"] == 1 and counts["/track"] == 1 and counts["/event"] == 1
    assert counts["/pose"] == counts["/tick"] > 20


def test_rate_keeper_counts_missed_deadlines_and_reports_lag():
    now = [0.0]
    slept = []

    def sleep(d):
        slept.append(d)
        now[0] += d

    rk = RateKeeper(20.0, clock=lambda: now[0], wall=lambda: 1e9 + now[0], sleep=sleep)
    t0 = rk.wait()
    assert t0.index == 0 and t0.lag_s == 0.0
    now[0] += 0.01  # a 10 ms tick
    t1 = rk.wait()
    assert slept[-1] == pytest.approx(0.04) and t1.dt_s == pytest.approx(0.05) and rk.missed_deadlines == 0
    now[0] += 0.2  # a 200 ms stall: one missed deadline, schedule restarts from now
    t2 = rk.wait()
    assert rk.missed_deadlines == 1 and t2.lag_s == pytest.approx(0.15)
    now[0] += 0.01
    t3 = rk.wait()
    assert t3.now_s - t2.now_s == pytest.approx(0.05) and t3.lag_s == 0.0


def test_recorder_flushes_so_a_crash_loses_at_most_the_flush_period(tmp_path):
    path = tmp_path / "run.mcap"
    rec = Recorder(path, flush_period_s=0.5)
    rec.write("/config", 0.0, {"config": {}})
    for k in range(40):  # 2 s of ticks at 20 Hz
        rec.write("/tick", k * 0.05, {"tick": k, "x": np.arange(3.0)})
        rec.maybe_flush(k * 0.05)
    crashed = (tmp_path / "crash.mcap")
    crashed.write_bytes(path.read_bytes())  # what is on disk now, before close
    ticks = [r["tick"] for topic, r in read_log(crashed) if topic == "/tick"]
    assert ticks == list(range(len(ticks))) and len(ticks) >= 40 - 10  # at most 0.5 s (10 ticks) lost
    rec.close()
    assert [r["tick"] for t, r in read_log(path) if t == "/tick"] == list(range(40))


@pytest.mark.parametrize("poisoned", [False, True])
def test_policy_drives_through_feedback_linearization_and_cacc_takes_over_from_a_nan_policy(tmp_path, rng, poisoned):
    from test_vehicle_policy import write_model

    from marlcc.shared.observation import LAYOUT

    weights = rng.normal(0, 0.05, (LAYOUT.size, 2))
    if poisoned:
        weights[0, 0] = np.nan
    model = write_model(tmp_path / "p.onnx", weights, np.array([0.3, 0.0]))
    world = LoopbackWorld([0.5], seed=6).start()
    car = world.cars[0]
    cfg = world.config(car, zenoh={"listen": ["tcp/127.0.0.1:27511"]}, policy={"controller": "policy", "path": model},
                       record={"enabled": False})
    rt = Runtime(cfg).open()
    try:
        for _ in range(40):
            cmd = rt.tick(rt.rate.wait())
            assert np.isfinite(cmd.speed_mps) and np.isfinite(cmd.steering_rad)
        sample = rt.devices.sample(rt.rate.now(), rt.health, 1.0)
        obs, _, controller = rt.brain.decide_virtual([], sample)
        assert obs.shape == (LAYOUT.size,) and obs.dtype == np.float32
    finally:
        rt.close()
        world.close()
    if poisoned:
        assert controller == "cacc-fallback" and rt.brain.fallbacks >= 40
    else:
        assert controller == "policy" and rt.brain.fallbacks == 0
        assert max(s for _, s, _ in car.commands) > 0.2  # the policy's +0.3 * 2 m/s^2 along-track pushes it on


def test_log_json_is_standard_and_gives_back_the_floats_it_logged():
    record = {"ranges": {"front": float("inf")}, "mean": np.array([1.5, float("nan"), -float("inf")]),
              "state": "ok", "age_s": 0.25}
    data = dumps(record)
    json.loads(data, parse_constant=lambda token: pytest.fail(f"bare {token} in the log"))  # standard JSON
    back = loads(data)
    assert back["ranges"]["front"] == float("inf") and back["mean"][0] == 1.5 and math.isnan(back["mean"][1])
    assert back["mean"][2] == -float("inf") and back["state"] == "ok" and back["age_s"] == 0.25


def test_pose_is_the_belief_in_the_track_frame_and_the_scene_draws_the_walls():
    from marlcc.shared import track

    ring = track.ring(circumference_m=20.0, lane_width_m=1.0)
    s, d, e_psi = 3.0, 0.2, 0.1
    pose = log_schema.pose_in_frame(ring, np.array([s, d, e_psi, 1.0, 0.0]), 12.5)
    x, y, heading = ring.to_world(np.array(s), np.array(d))
    p, q = pose["pose"]["position"], pose["pose"]["orientation"]
    assert (p["x"], p["y"]) == pytest.approx((float(x), float(y)))
    assert pose["timestamp"] == {"sec": 12, "nsec": 5 * 10**8} and pose["frame_id"] == "track"
    assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(float(heading) + e_psi)
    assert log_schema.pose_in_frame(ring, np.array([float("nan"), 0, 0, 0, 0]), 1.0) is None
    scene = log_schema.track_scene(ring, 1.0)
    walls, centre = scene["entities"][0]["lines"]
    assert walls["type"] == 2 and len(walls["points"]) == 2 * len(ring.walls)
    assert centre["type"] == 0 and centre["points"][0] == centre["points"][-1]  # a closed track's loop


def test_peers_gate_waits_for_every_roster_car_or_the_timeout():
    from marlcc.vehicle.health import peers_gate

    assert peers_gate({1, 2}, {1}, 0.5, 10.0) == "starting"
    assert peers_gate({1, 2}, {1, 2, 7}, 0.5, 10.0) == "ok"
    assert peers_gate({1, 2}, set(), 10.0, 10.0) == "ok"  # waited long enough: drive on what it has
    assert peers_gate(set(), set(), 0.0, 10.0) == "ok" and peers_gate({1}, set(), 0.0, 0.0) == "ok"


def test_a_car_does_not_drive_before_its_peers_are_heard_or_the_wait_ends(tmp_path):
    """Car 1 of the roster never runs: car 0 stays `starting` (zero speed) for peers.start_wait_s, then
    drives without it."""
    world = LoopbackWorld([0.5, 2.3], seed=9).start()
    car = world.cars[0]
    cfg = world.config(car, zenoh={"listen": ["tcp/127.0.0.1:27495"]}, record={"enabled": False},
                       peers={"start_wait_s": 4.0})
    running = Running(Runtime(cfg))
    rt = running.runtime
    try:
        assert wait_for(lambda: car.commands, 5.0)
        first = car.commands[0][0]
        time.sleep(2.5)  # the devices' own start-up window (30 ticks, 1.5 s) is over by now
        assert rt.last_command.state == "starting" and not rt._peers_ok
        assert wait_for(lambda: any(speed > 0.05 for _, speed, _ in car.commands), 8.0), "never drove"
        moving = next(t for t, speed, _ in car.commands if speed > 0.05)
        assert moving - first >= 4.0 - 0.3  # held for the whole wait (world time)
        assert rt._peers_ok
    finally:
        running.stop()
        world.close()

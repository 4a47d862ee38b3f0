"""`marlcc-vehicle` as a process: config errors, --check, SIGTERM, replay of its log, probe, policy refusal."""

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from marlcc.shared import policy_meta
from marlcc.shared.observation import LAYOUT
from marlcc.vehicle.config import load_config, write_config
from marlcc.vehicle.drivers import ultrasonic
from marlcc.vehicle.hil_sim.devices import PtyPort
from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
from marlcc.vehicle.replay import replay_log

pytestmark = pytest.mark.timeout(120)
EXAMPLE = Path(__file__).resolve().parents[1] / "vehicle" / "car.example.toml"


def cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "marlcc.vehicle.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_help_lists_the_commands():
    out = cli("--help").stdout
    for command in ("run", "probe", "replay", "--id", "--config", "--check", "--controller"):
        assert command in out


def test_the_example_config_is_valid():
    cfg = load_config(EXAMPLE)
    assert cfg.car.id == 3 and cfg.loop.rate_hz == 20.0 and set(cfg.devices.ultrasonic) == {
        "front", "front_left", "front_right", "left", "right"}


DEVICES = '[devices]\nimu = "/dev/null"\nmotor = "/dev/null"\n'


@pytest.mark.parametrize("text, key", [
    (DEVICES + "[safety]\nimu_stale_s = 'soon'\n", "safety.imu_stale_s"),
    (DEVICES + "[car]\ntrack = 'moon'\n", "car.track"),
    (DEVICES + "[peers]\nstale_after_s = -1.0\n", "peers.stale_after_s"),
    (DEVICES + "[loop]\nrate_hz = 20.0\nspeed = 3\n", "loop.speed"),
    ('[devices]\nimu = ""\nmotor = "/dev/null"\n', "devices.imu"),
    (DEVICES + "[devices.ultrasonic]\nrear = '/dev/null'\n", "devices.ultrasonic.rear"),
    ("[car\n", "not valid TOML"),
])
def test_bad_config_gets_one_clear_line_naming_the_key(tmp_path, text, key):
    path = tmp_path / "car.toml"
    path.write_text(text)
    res = cli("--config", str(path), "--check")
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert key in line and line.startswith("marlcc-vehicle: bad config:")


def test_check_reports_each_device(tmp_path):
    world = LoopbackWorld([0.5])
    try:
        cfg = world.config(world.cars[0])
        cfg.devices.ultrasonic["left"] = str(tmp_path / "no-such-port")
        path = write_config(cfg, tmp_path / "car.toml")
        res = cli("--config", str(path), "--check")
        assert res.returncode == 1, res.stdout + res.stderr
        assert "device imu: ok" in res.stdout and "device motor: ok" in res.stdout
        assert "device ultrasonic.left: FAILED" in res.stdout
    finally:
        world.close()


def test_sigterm_sends_neutral_closes_the_log_exits_0_and_the_log_replays_exactly(tmp_path):
    world = LoopbackWorld([0.5], seed=4).start()
    car = world.cars[0]
    try:
        cfg = world.config(car, zenoh={"listen": ["tcp/127.0.0.1:27501"]}, record={"directory": str(tmp_path)})
        path = write_config(cfg, tmp_path / "car.toml")
        log = tmp_path / "run.mcap"
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "marlcc.vehicle.cli", "--config", str(path), "--log", str(log)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = t0 + 15.0
        while not car.commands and time.monotonic() < deadline:
            time.sleep(0.01)
        assert car.commands, "no motor command"
        while (len(car.commands) < 30 or car.commands[-1][1] < 0.5) and time.monotonic() < deadline:
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        time.sleep(0.1)  # let the world read the last bytes
        world.step()
        assert car.commands[-1][1:] == (0.0, 0.0)  # neutral: ESC and servo at their neutral pulses
    finally:
        world.close()
    report = replay_log(log)
    assert report["ticks"] >= 30
    assert report["max_belief_diff"] == 0.0 and report["max_speed_diff_mps"] == 0.0
    assert report["guard_state_mismatches"] == 0 and report["first_difference_tick"] is None
    res = cli("replay", str(log), "--json", str(tmp_path / "replay.json"))
    assert res.returncode == 0 and json.loads((tmp_path / "replay.json").read_text())["ticks"] == report["ticks"]
    res = cli("report", str(log), "--json", str(tmp_path / "report.json"))
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "report.json").read_text())["cars"][str(cfg.car.id)]
    assert summary["ticks"] == report["ticks"] and sum(summary["guard_counts"].values()) == report["ticks"]
    assert summary["events"] == ["stop"] and summary["controller"] == cfg.policy.controller


def test_report_scores_a_logged_belief_against_the_truth():
    from marlcc.shared.track import testbed
    from marlcc.vehicle.log_report import belief_against_truth, car_summary

    track = testbed()
    s = np.linspace(1.0, 5.0, 50)
    x, y, heading = track.to_world(s, np.zeros_like(s))
    wall = 1000.0 + 0.05 * np.arange(50)
    trace = {"wall_t": wall, "x": np.stack([x, y, heading, np.full(50, 0.8), np.zeros(50)], -1)[:, None, :]}
    cov = (np.eye(5) * 0.03 ** 2).tolist()
    ticks = [{"now_s": 0.05 * k, "wall_s": float(wall[k]), "lag_s": 0.0, "missed_deadlines": 0,
              "command": {"state": "ok" if k < 40 else "min_gap", "speed_mps": 0.8, "steering_rad": 0.0},
              "belief": {"mean": [float(s[k]) + 0.03, 0.04, 0.0, 0.8, 0.0], "cov": cov}, "stages_s": {"ukf": 0.001}}
             for k in range(50)]
    log = {"config": {"config": {"car": {"id": 0, "track": "testbed"}}}, "ticks": ticks, "events": []}
    scored = belief_against_truth(log, trace, 0, track)
    assert scored["samples"] == 50 and scored["position_error_rms_m"] == pytest.approx(0.05, abs=1e-3)
    assert scored["nees_mean"] == pytest.approx((0.03 ** 2 + 0.04 ** 2) / 0.03 ** 2, rel=1e-2)
    summary = car_summary(log)
    assert summary["guard_counts"] == {"ok": 40, "min_gap": 10} and summary["first_s"] == {"min_gap": 2.0}
    assert summary["tick_compute_ms"]["median"] == pytest.approx(1.0)


def test_replay_reports_a_changed_controller(tmp_path, monkeypatch):
    world = LoopbackWorld([0.5], seed=5).start()
    from marlcc.vehicle import replay as replay_module
    from marlcc.vehicle.runtime import Runtime

    cfg = world.config(world.cars[0], zenoh={"listen": ["tcp/127.0.0.1:27502"]})
    log = tmp_path / "run.mcap"
    rt = Runtime(cfg, log).open()
    try:
        for _ in range(40):
            rt.tick(rt.rate.wait())
    finally:
        rt.close()
        world.close()
    assert replay_log(log)["first_difference_tick"] is None
    # Replay with a different gain than the one recorded: the commands must differ, and replay must say so.
    original = replay_module.from_dict

    def changed(data):
        cfg = original(data)
        cfg.cacc = dataclasses.replace(cfg.cacc, cruise_gain_per_s=2.0 * cfg.cacc.cruise_gain_per_s)
        return cfg

    monkeypatch.setattr(replay_module, "from_dict", changed)
    report = replay_log(log)
    assert report["first_difference_tick"] is not None and report["max_speed_diff_mps"] > 1e-3


def test_a_policy_for_another_layout_is_refused_at_start(tmp_path, rng):
    from test_vehicle_policy import default_meta, write_model

    meta = default_meta() | {policy_meta.LAYOUT_HASH: "0123456789abcdef"}
    model = write_model(tmp_path / "old.onnx", rng.normal(size=(LAYOUT.size, 2)), np.zeros(2), meta=meta)
    world = LoopbackWorld([0.5])
    try:
        cfg = world.config(world.cars[0], policy={"controller": "policy", "path": model})
        path = write_config(cfg, tmp_path / "car.toml")
        res = cli("--config", str(path), "--duration", "1")
        assert res.returncode == 2
        assert "layout mismatch" in res.stderr and "0123456789abcdef" in res.stderr and LAYOUT.hash in res.stderr
        res = cli("--config", str(path), "--check")
        assert res.returncode == 1 and "policy: FAILED" in res.stdout
    finally:
        world.close()


def test_probe_prints_parsed_readings(tmp_path):
    dev = PtyPort("probe")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "marlcc.vehicle.cli", "probe", dev.path, "--device",
                                 "ultrasonic", "--seconds", "2.5"], stdout=subprocess.PIPE, text=True)
        time.sleep(1.5)
        for mm in (1234, 567):
            dev.write(ultrasonic.encode(mm) + b"\x00")
        out, _ = proc.communicate(timeout=10)
    finally:
        dev.close()
    assert proc.returncode == 0
    assert "range  1234 mm" in out and "range   567 mm" in out and "frames 2" in out


def test_a_busy_zenoh_endpoint_is_one_clear_error(tmp_path):
    import zenoh

    from marlcc.vehicle.peers import zenoh_config

    holder = zenoh.open(zenoh_config(["tcp/127.0.0.1:27503"], [], False))
    world = LoopbackWorld([0.5])
    try:
        cfg = world.config(world.cars[0], zenoh={"listen": ["tcp/127.0.0.1:27503"]}, record={"enabled": False})
        res = cli("--config", str(write_config(cfg, tmp_path / "car.toml")), "--duration", "1")
        assert res.returncode == 2 and "cannot start" in res.stderr and "27503" in res.stderr
        assert "Traceback" not in res.stderr
    finally:
        world.close()
        holder.close()

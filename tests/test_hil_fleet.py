"""The emulated fleet end to end: `marlcc-hil fleet` with five real runtimes on ptys and loopback Zenoh.

Each run drives 30 s after every car is up (about 45 s of wall time here); assertions are on the JSON
report. The process table is checked afterwards: every runtime the launcher started has been reaped.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
HIL = pathlib.Path(sys.executable).parent / "marlcc-hil"
POLICY = ROOT / "models" / "testbed.onnx"
SCENARIO = ROOT / "vehicle" / "hil_sim" / "fault_scenarios" / "imu_stuck.toml"
DRIVE_S = 30

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(240)]


def processes_mentioning(text: str) -> list[int]:
    """Live pids whose command line contains `text` (zombies excluded: they have an empty cmdline)."""
    out = []
    for entry in pathlib.Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    out.append(int(entry.name))
            except OSError:
                pass
    return out


def run_fleet(tmp_path: pathlib.Path, *extra: str, cars: int = 5) -> tuple[int, dict, str]:
    run_dir = tmp_path / "run"
    report = tmp_path / "fleet.json"
    cmd = [str(HIL), "fleet", "--cars", str(cars), "--duration", str(DRIVE_S), "--no-live", "--no-record",
           "--run-dir", str(run_dir), "--report", str(report), "--plot", str(tmp_path / "fleet.png"), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=200, cwd=ROOT)
    assert report.exists(), proc.stdout + proc.stderr
    assert processes_mentioning(str(run_dir / "car")) == [], "runtime processes left behind"
    return proc.returncode, json.loads(report.read_text()), proc.stdout + proc.stderr


def assert_fleet_drove_safely(report: dict) -> None:
    run, safety, cars = report["run"], report["safety"], report["cars"]
    assert run["driven_s"] >= DRIVE_S - 1, run
    assert safety["collisions"] == 0, safety["collision_events"]
    assert safety["min_gap_m"] > 0.15
    for car, c in cars.items():
        assert c["distance_m"] > 0.25 * DRIVE_S, f"car {car} barely moved: {c['distance_m']} m"
        assert c["exit_code"] == 0, f"car {car} runtime exit status {c['exit_code']}"
        assert c["messages"]["received"] > 0 and c["messages"]["sent"] > 10 * DRIVE_S
    assert report["lane"]["deviation_max_cm"] < 20.0  # the car's side touches the wall at 20 cm
    assert report["messages"]["dropped"] == 0


def test_fleet_cacc_five_cars(tmp_path):
    code, report, log = run_fleet(tmp_path, "--controller", "cacc")
    assert code == 0, log
    assert_fleet_drove_safely(report)
    assert report["lane"]["deviation_mean_cm"] < 3.0
    assert report["belief"]["position_error_rms_m"] < 0.10
    for car, b in report["belief"]["per_car"].items():  # beliefs scored against the truth at their stamps
        assert b["samples"] > 15 * DRIVE_S and b["position_error_rms_m"] < 0.15, (car, b)
        assert b["nees_mean"] is not None
    assert report["platoon"]["time_headway_s"]["min"] > 0.6  # never closer than the CACC spacing policy
    assert report["resources"]["world_overrun_steps"] < 0.02 * DRIVE_S * 200
    assert (tmp_path / "fleet.png").stat().st_size > 10_000


def test_fleet_policy_five_cars(tmp_path):
    assert POLICY.exists(), f"{POLICY} is the shipped policy (README: the shipped policy); it must be in the tree"
    code, report, log = run_fleet(tmp_path, "--controller", "policy", "--policy", str(POLICY))
    assert code == 0, log
    assert report["run"]["controller"] == "policy"
    assert_fleet_drove_safely(report)


def test_fleet_one_imu_stuck(tmp_path):
    code, report, log = run_fleet(tmp_path, "--controller", "cacc", "--faults", str(SCENARIO))
    assert code == 0, log
    assert [(f["car"], f["device"], f["kind"]) for f in report["run"]["faults"]] == [(2, "imu", "stuck")]
    applied = {car: d["faults_applied"] for car, d in report["devices"].items()}
    assert applied["2"]["imu"]["stuck"] > 50 * (DRIVE_S - 10)  # ~100 frozen packets a second from 10 s
    assert all(not v for car, v in applied.items() if car != "2")
    assert_fleet_drove_safely(report)

    def imu_use(car: str) -> float:
        est = report["cars"][car]["estimator"]
        return est["imu_updates"] / est["predicts"]

    # the frozen IMU reached car 2 as bytes only, and its estimator stopped trusting it
    assert all(imu_use("2") < imu_use(c) - 0.1 for c in report["cars"] if c != "2")


def test_fleet_imu_garbage_brings_a_controlled_stop(tmp_path):
    """Garbage on the IMU line: the runtime sees only bad checksums, its guard stops the car, then it drives on."""
    run_dir = tmp_path / "run"
    cmd = [str(HIL), "fleet", "--cars", "1", "--duration", "12", "--no-live", "--no-record", "--controller", "cacc",
           "--fault", "0.imu=garbage@4-8", "--run-dir", str(run_dir), "--report", str(tmp_path / "r.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["devices"]["0"]["faults_applied"]["imu"]["garbage"] > 300
    assert report["cars"]["0"]["guard_counts"]["imu_stale"] > 0
    trace = np.load(run_dir / "trace.npz")
    t = trace["t"] - trace["t"][0]
    speed = trace["x"][:, 0, 3]
    assert speed[(t > 1.0) & (t < 4.0)].min() > 0.3  # driving before the fault
    assert speed[(t > 6.0) & (t < 8.0)].max() < 0.05  # stopped while the IMU talks garbage
    assert speed[t > 11.0].max() > 0.3  # and on its way again after it


def test_fleet_link_loss_and_delay_act_in_the_runtimes_receive_path(tmp_path):
    """The lossy_links scenario reaches each runtime as [peers] inject_*; its status counts the injected drops."""
    run_dir = tmp_path / "run"
    cmd = [str(HIL), "fleet", "--cars", "3", "--duration", "15", "--no-live", "--no-record", "--controller", "cacc",
           "--faults", str(SCENARIO.parent / "lossy_links.toml"), "--run-dir", str(run_dir),
           "--report", str(tmp_path / "r.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode in (0, 3), proc.stdout + proc.stderr  # every car answered to the end
    report = json.loads((tmp_path / "r.json").read_text())
    for car, c in report["cars"].items():
        assert "inject_loss = 0.1" in (run_dir / f"car{car}.toml").read_text()
        lost = (c["messages"]["dropped_by_reason"] or {}).get("injected_loss", 0)
        total = lost + c["messages"]["received"]
        assert 0.05 < lost / total < 0.15, (car, c["messages"])


def start_small_fleet(tmp_path: pathlib.Path) -> tuple[subprocess.Popen, pathlib.Path]:
    """A two-car fleet with a long duration; returns once both runtimes run and the launcher is driving."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([str(HIL), "fleet", "--cars", "2", "--duration", "120", "--no-live", "--no-record",
                             "--controller", "cacc", "--run-dir", str(run_dir), "--report", str(tmp_path / "r.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    deadline = time.monotonic() + 60
    while len(processes_mentioning(str(run_dir / "car"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(4.0)
    return proc, run_dir


@pytest.mark.parametrize("what", ["ctrl-c", "runtime dies"])
def test_interruptions_stop_and_reap_everything(tmp_path, what):
    proc, run_dir = start_small_fleet(tmp_path)
    try:
        runtimes = processes_mentioning(str(run_dir / "car"))
        assert len(runtimes) == 2
        os.kill(proc.pid if what == "ctrl-c" else runtimes[0], signal.SIGINT if what == "ctrl-c" else signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert processes_mentioning(str(run_dir / "car")) == []
    report = json.loads((tmp_path / "r.json").read_text())
    if what == "ctrl-c":
        assert proc.returncode == 130, out
        assert report["run"]["end_reason"] == "signal SIGINT"
    else:
        assert proc.returncode == 4, out
        assert "runtime exited" in report["run"]["end_reason"]

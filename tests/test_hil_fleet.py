"""The emulated fleet end to end: `marlcc-hil fleet` with five real runtimes on ptys and loopback Zenoh.

The clean runs drive 30 s after every car is up (about 45 s of wall time here), the fault fleets 60 s
(a stuck IMU used to crash the fleet at 25-30 s); assertions are on the JSON report, and no run passes
with a collision (exit 3). The process table is checked afterwards: every runtime the launcher started
has been reaped.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
HIL = pathlib.Path(sys.executable).parent / "marlcc-hil"
POLICY = ROOT / "models" / "testbed.onnx"
SCENARIO = ROOT / "vehicle" / "hil_sim" / "fault_scenarios" / "imu_stuck.toml"
DRIVE_S = 30
FAULT_S = 60

pytestmark = [pytest.mark.fleet, pytest.mark.timeout(600)]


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


def wall_limit_s(drive_s: float) -> float:
    """Wall time a run may take: lockstep drives every emulated second whatever the host's speed, so a loaded host
    takes longer, it does not drive less (5 cars at a real-time factor of 0.2 took over 260 s for 60 s here)."""
    return 7.0 * drive_s + 120.0


def run_fleet(tmp_path: pathlib.Path, *extra: str, cars: int = 5, drive_s: float = DRIVE_S) -> tuple[int, dict, str]:
    run_dir = tmp_path / "run"
    report = tmp_path / "fleet.json"
    cmd = [str(HIL), "fleet", "--cars", str(cars), "--duration", str(drive_s), "--no-live", "--no-record",
           "--run-dir", str(run_dir), "--report", str(report), "--plot", str(tmp_path / "fleet.png"), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=wall_limit_s(drive_s), cwd=ROOT)
    assert report.exists(), proc.stdout + proc.stderr
    assert processes_mentioning(str(run_dir / "car")) == [], "runtime processes left behind"
    return proc.returncode, json.loads(report.read_text()), proc.stdout + proc.stderr


def assert_no_contact(report: dict, drive_s: float) -> None:
    run, safety = report["run"], report["safety"]
    assert run["driven_s"] >= drive_s - 1, run
    assert safety["collisions"] == 0, safety["collision_events"]
    assert safety["min_gap_m"] > 0.0
    for car, c in report["cars"].items():
        assert c["exit_code"] == 0, f"car {car} runtime exit status {c['exit_code']}"


def assert_fleet_drove_safely(report: dict, drive_s: float = DRIVE_S, min_gap_m: float = 0.15) -> None:
    assert_no_contact(report, drive_s)
    assert report["safety"]["min_gap_m"] > min_gap_m
    for car, c in report["cars"].items():
        assert c["distance_m"] > 0.25 * drive_s, f"car {car} barely moved: {c['distance_m']} m"
        assert c["messages"]["received"] > 0 and c["messages"]["sent"] > 10 * drive_s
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
    # The learned policy comes up faster than CACC and the range brake (min_gap_m 0.12) stops it: this run's
    # closest approach was 0.12-0.19 m over 7 runs once no car stopped for a false `speed_unbacked` any more
    # (c84137f; 0.15-0.19 before, with those stops), the 60 s soak's 0.035-0.21 m over 10 seeds (README).
    assert_fleet_drove_safely(report, min_gap_m=0.08)


def test_fleet_one_imu_stuck_stops_that_car_and_the_queue_behind_it_without_contact(tmp_path):
    code, report, log = run_fleet(tmp_path, "--controller", "cacc", "--faults", str(SCENARIO), drive_s=FAULT_S)
    assert code == 0, log
    assert [(f["car"], f["device"], f["kind"]) for f in report["run"]["faults"]] == [(2, "imu", "stuck")]
    applied = {car: d["faults_applied"] for car, d in report["devices"].items()}
    assert applied["2"]["imu"]["stuck"] > 50 * (FAULT_S - 10)  # ~100 frozen packets a second from 10 s
    assert all(not v for car, v in applied.items() if car != "2")
    assert_no_contact(report, FAULT_S)

    def imu_use(car: str) -> float:
        est = report["cars"][car]["estimator"]
        return est["imu_updates"] / est["predicts"]

    # the frozen IMU reached car 2 as bytes only; its estimator stopped trusting it and its guard stopped it
    assert all(imu_use("2") < imu_use(c) - 0.1 for c in report["cars"] if c != "2")
    guard = report["cars"]["2"]["guard_counts"]
    assert guard["imu_stale"] + guard["imu_fault"] > 15 * (FAULT_S - 15)
    assert report["cars"]["2"]["distance_m"] < 0.9 * 12  # stopped soon after the fault (~0.9 m/s until 10 s)
    assert report["cars"]["2"]["estimator"]["zero_speed_updates"] > 15 * (FAULT_S - 15)  # standing, held still


def test_fleet_front_beam_off_and_motor_off_end_in_controlled_stops_without_contact(tmp_path):
    """Car 4's Maestro outputs neutral from 10 s to 20 s (its writes still go out; it answers no readback), car 2's
    front range finder dies at 30 s. Both stop under control; nobody touches anybody. That car 4 drives on once
    its motor is back is not checked: the re-localisation brings it back in some runs, in others it ends the run
    stopped in pose_suspect or front_fault (safe but not available; README, issue 10). Before pose_suspect it
    could drive on a belief that ran ahead while it stood; one CI run ended with it in the wall. Car 4 often waits
    at the crossing when its motor dies and is told to start with a dead motor: the IMU's integrated speed must
    catch that."""
    code, report, log = run_fleet(tmp_path, "--controller", "cacc", "--fault", "4.motor=off@10-20",
                                  "--fault", "2.ultrasonic.front=off@30", drive_s=FAULT_S)
    assert code == 0, log
    assert_no_contact(report, FAULT_S)
    front = report["cars"]["2"]["guard_counts"]
    assert front["front_fault"] > 15 * (FAULT_S - 35)  # stopped within a few seconds of the beam's death
    # (its crawl before the stop shows as front_degraded only when no brake overrides it: a car already braking
    # for the queue behind car 4 counts min_gap ticks instead; the crawl itself is tested in test_vehicle_safety)
    assert report["cars"]["2"]["device_health"]["ultrasonic.front"] == "low_rate"
    # the dead Maestro answers no Get Position: actuator_fault for the outage (before the readback, the IMU's
    # checks found it, estimator_inconsistent); it comes back and answers again
    assert report["cars"]["4"]["guard_counts"]["actuator_fault"] > 15 * 5
    assert all(report["cars"][c]["guard_counts"]["actuator_fault"] < 5 for c in ("0", "1", "3"))
    assert all(report["cars"][c]["guard_counts"]["estimator_inconsistent"] == 0 for c in ("0", "1", "3"))


@pytest.mark.parametrize("time_mode", ["lockstep", "real"])
def test_fleet_imu_garbage_brings_a_controlled_stop(tmp_path, time_mode):
    """Garbage on the IMU line: the runtime sees only bad checksums, its guard stops the car, then it drives on;
    on the world's emulated clock (lockstep) and on the host's (real)."""
    run_dir = tmp_path / "run"
    cmd = [str(HIL), "fleet", "--cars", "1", "--duration", "12", "--no-live", "--no-record", "--controller", "cacc",
           "--fault", "0.imu=garbage@4-8", "--run-dir", str(run_dir), "--report", str(tmp_path / "r.json"),
           "--time", time_mode]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["run"]["time"] == time_mode and report["run"]["driven_s"] >= 12 - 1
    clock_file = tomllib.loads((run_dir / "car0.toml").read_text())["loop"]["clock_file"]
    assert clock_file == (str((run_dir / "clock").resolve()) if time_mode == "lockstep" else "")
    assert report["devices"]["0"]["faults_applied"]["imu"]["garbage"] > 300
    assert report["cars"]["0"]["guard_counts"]["imu_stale"] > 0
    trace = np.load(run_dir / "trace.npz")
    t = trace["t"] - trace["t"][0]
    speed = trace["x"][:, 0, 3]
    # driving before the fault; the start itself is not timed: the car moved off 0.40-0.50 s into a quiet run
    # and later under CI load (0.29 m/s at 1.0 s once), it reaches 0.68 m/s by 2 s
    assert speed[(t > 2.5) & (t < 4.0)].min() > 0.3
    assert speed[(t > 6.0) & (t < 8.0)].max() < 0.05  # stopped while the IMU talks garbage
    assert speed[t > 11.0].max() > 0.3  # and on its way again after it


def test_fleet_link_loss_and_delay_act_in_the_runtimes_receive_path(tmp_path):
    """The lossy_links scenario reaches each runtime as [peers] inject_*; its status counts the injected drops."""
    run_dir = tmp_path / "run"
    cmd = [str(HIL), "fleet", "--cars", "3", "--duration", str(FAULT_S), "--no-live", "--no-record",
           "--controller", "cacc", "--faults", str(SCENARIO.parent / "lossy_links.toml"), "--run-dir", str(run_dir),
           "--report", str(tmp_path / "r.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=wall_limit_s(FAULT_S), cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr  # every car answered to the end, and no contact
    report = json.loads((tmp_path / "r.json").read_text())
    assert_no_contact(report, FAULT_S)
    for car, c in report["cars"].items():
        assert "inject_loss = 0.1" in (run_dir / f"car{car}.toml").read_text()
        lost = (c["messages"]["dropped_by_reason"] or {}).get("injected_loss", 0)
        total = lost + c["messages"]["received"]
        # the loss also takes the car's own looped-back beliefs (a third of what arrives with 3 cars), which are
        # neither accepted nor dropped: lost / (lost + accepted) is about 0.1 * 1.5 / 1.05 = 0.14
        assert 0.07 < lost / total < 0.2, (car, c["messages"])


def start_small_fleet(tmp_path: pathlib.Path, record: bool = False) -> tuple[subprocess.Popen, pathlib.Path]:
    """A two-car fleet with a long duration; returns once both runtimes run and the launcher is driving."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([str(HIL), "fleet", "--cars", "2", "--duration", "120", "--no-live",
                             *([] if record else ["--no-record"]),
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


def test_a_runtime_killed_with_sigkill_loses_at_most_a_second_of_its_log(tmp_path):
    """The recorder flushes at least every record.flush_period_s (0.5 s): a car whose runtime is killed outright
    keeps a readable MCAP log whose last tick is at most 1 s older than the kill (in the world's clock, which
    the runtime stamps its records with)."""
    from marlcc.vehicle.recorder import read_log
    from marlcc.vehicle.simclock import ClockReader

    proc, run_dir = start_small_fleet(tmp_path, record=True)

    def ticks() -> list[dict]:
        logs = list((run_dir / "logs").glob("car0-*.mcap"))
        return [rec for topic, rec in read_log(logs[0]) if topic == "/tick"] if logs else []

    try:
        deadline = time.monotonic() + 60
        while len(ticks()) < 60 and time.monotonic() < deadline:  # 3 s of driving on the record
            time.sleep(0.5)
        runtime = processes_mentioning(str(run_dir / "car0.toml"))
        assert len(runtime) == 1
        clock = ClockReader(run_dir / "clock")
        killed_at = clock.wall()
        os.kill(runtime[0], signal.SIGKILL)
        clock.close()
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    recorded = ticks()
    assert len(recorded) >= 60
    last = max(t["wall_s"] for t in recorded)
    print(f"SIGKILL: {len(recorded)} ticks on record, the last {killed_at - last:.3f} s before the kill")
    assert -0.1 <= killed_at - last <= 1.0, (killed_at, last)  # (a tick may land between the read and the kill)

"""The fleet report built from a synthetic run: a world driven by a truth-following controller and
beliefs made from the truth with known noise (no processes), so every figure has a known answer."""

import numpy as np
import pytest

from marlcc.shared import track as tracks
from marlcc.vehicle.hil_sim.fleet import CarRecord, FleetOptions, FleetResult
from marlcc.vehicle.hil_sim.processes import ProcStats
from marlcc.vehicle.hil_sim.report import build_report, summary_table, write_plot, write_report
from marlcc.vehicle.hil_sim.world import World, WorldConfig

TRACK = tracks.testbed()


@pytest.fixture(scope="module")
def result() -> FleetResult:
    n = 3
    world = World(TRACK, WorldConfig(cars=n, seed=5, start_jitter_m=0.0, start_jitter_rad=0.0))  # on the grid
    rng = np.random.default_rng(0)
    records = [CarRecord(i) for i in range(n)]
    sigma = np.array([0.02, 0.01, 0.02, 0.05, 0.05])
    for k in range(1200):  # 6 s at 200 Hz
        s, d, e = TRACK.to_track(world.x[:, 0], world.x[:, 1], world.x[:, 2])
        kappa = TRACK.curvature_at(s) - 4.0 * d - 2.0 * e
        for car in range(n):
            world.set_command(car, 0.6, float(np.arctan(kappa[car] * world.params.wheelbase_m[car])))
        world.step(0.005, wall_time_s=1000.0 + 0.005 * (k + 1))
        if k % 10 == 9:  # 20 Hz beliefs: truth + noise of the stated covariance
            s, d, e = TRACK.to_track(world.x[:, 0], world.x[:, 1], world.x[:, 2])
            for car in range(n):
                truth = np.array([s[car], d[car], e[car], world.x[car, 3], world.x[car, 4]])
                stamp = 1000.0 + 0.005 * (k + 1)
                records[car].beliefs.append((stamp + 0.002, stamp, truth + rng.normal(0, sigma),
                                             np.diag(sigma ** 2), len(records[car].beliefs)))
    for car, rec in enumerate(records):
        rec.status = {"loop": {"missed_deadlines": car, "max_lag_s": 0.002},
                      "peers": {"accepted": 100 + car, "drops": {"stale": 1, "forged": 0}},
                      "guard": {"counts": {"ok": 120}}, "estimator": {"predicts": 120}}
        rec.status_count, rec.exit_code = 6, 0
    return FleetResult(options=FleetOptions(cars=n, duration_s=6.0), world=world, cars=records,
                       proc_stats=[ProcStats(pid=1, cpu_s_start=1.0, cpu_s_end=1.6, rss_peak_mb=130.0)] * n,
                       ready_wall_s=1000.0, ready_index=0, end_reason="duration", exit_code=0, world_cpu_s=0.6,
                       world_rss_peak_mb=60.0, overrun_steps=0, late_ticks=3, device_stats={})


def test_report_figures(result, tmp_path):
    r = build_report(result)
    assert r["run"]["driven_s"] == pytest.approx(6.0, abs=0.01)
    assert r["safety"]["collisions"] == 0
    spacing = TRACK.length_m / 3 - result.world.params.length_m[0]
    assert r["safety"]["min_gap_m"] == pytest.approx(spacing, abs=0.1)  # equal speeds keep the start spacing
    x = result.world.truth.x
    _, d, _ = TRACK.to_track(x[..., 0].ravel(), x[..., 1].ravel(), x[..., 2].ravel())
    assert r["lane"]["deviation_max_cm"] == pytest.approx(100 * np.abs(d).max(), abs=0.01)
    assert r["lane"]["deviation_mean_cm"] == pytest.approx(100 * np.abs(d).mean(), abs=0.01)
    b = r["belief"]["per_car"][0]
    assert b["samples"] == 120
    assert b["position_error_rms_m"] == pytest.approx(np.hypot(0.02, 0.01), rel=0.25)
    assert r["belief"]["nees_mean"] == pytest.approx(5.0, rel=0.3)
    assert r["cars"][2]["missed_deadlines"] == 2 and r["cars"][0]["loop_max_lag_ms"] == 2.0
    assert r["messages"] == {"sent": 360, "received": 303, "dropped": 3}
    assert r["cars"][0]["cpu_percent"] == pytest.approx(10.0, abs=0.5)
    table = summary_table(r)
    assert "| collisions (wall / car)" in table and "0 (0 / 0)" in table
    write_report(r, tmp_path / "r.json")
    assert (tmp_path / "r.json").stat().st_size > 1000


def test_report_plot(result, tmp_path):
    pytest.importorskip("matplotlib")  # `--plot` needs it; the car's own install has none
    write_plot(result, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_beliefs_stamped_on_another_clock_are_not_scored(result):
    rec = result.cars[0]
    shifted = CarRecord(0, beliefs=[(rcv, st - 3600.0, m, c, q) for rcv, st, m, c, q in rec.beliefs])
    from marlcc.vehicle.hil_sim.report import belief_scores, truth_track_frame

    out = belief_scores(shifted, truth_track_frame(result), 0, TRACK.length_m)
    assert out["samples"] == 0 and "off the wall clock" in out["note"]

"""`marlcc-train experiment`: job lists, statistics, tables, the local backends and one real tiny sweep."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import pathlib

import pytest

from marlcc.trainer import cli, experiments
from marlcc.trainer.experiments import EXPERIMENTS, Job, Settings

SETTINGS = Settings(budget=128, runs_root=pathlib.Path("runs"))


def test_every_experiment_lists_jobs_and_learners_have_an_algorithm():
    from marlcc.trainer.algos import ppo

    for exp in EXPERIMENTS.values():
        jobs = experiments.jobs_of(exp, SETTINGS, [1, 2])
        assert jobs, exp.name
        for j in jobs:
            assert j.method.trained != (j.method.controller is not None)
            if j.method.trained:
                assert j.method.algorithm in ppo.ALGORITHMS or j.method.algorithm == "maddpg"


def test_job_selection_caps_and_density():
    exp = EXPERIMENTS["scalability"]
    jobs = experiments.jobs_of(exp, SETTINGS, [1], methods=["marlcc"])
    assert {(j.scenario, j.agents) for j in jobs} == {("ring", 10), ("ring", 20), ("ring", 50), ("ring", 100),
                                                       ("intersection", 10), ("intersection", 20)}
    ring100 = next(j for j in jobs if j.scenario == "ring" and j.agents == 100)
    argv = experiments.train_argv(ring100, pathlib.Path("x"), resume=False)
    assert argv[argv.index("--num-agents") + 1] == "100"
    circumference = json.loads(argv[argv.index("--env") + 1].partition("=")[2])
    assert circumference == pytest.approx(230.0 / 22 * 100)
    assert "--upstream-credit" in argv and "--resume" not in argv
    with pytest.raises(ValueError, match="no method 'shapley'"):
        experiments.jobs_of(exp, SETTINGS, [1], methods=["shapley"])


def test_env_option_reaches_training_and_evaluation():
    settings = Settings(budget=128, runs_root=pathlib.Path("runs"),
                        env=experiments.parse_env(["testbed:horizon_s=3", "ring:human_fraction=0"]))
    job = Job("credit", "testbed", experiments.MAPPO, 1, None, (), settings)
    assert experiments.scenario_env(job) == {"horizon_s": 3}
    with pytest.raises(SystemExit, match="SCENARIO:KEY=JSON"):
        experiments.parse_env(["horizon_s=3"])


def test_ci95_is_the_student_t_half_width():
    mean, half, n = experiments.ci95([1.0, 2.0, 3.0, None, float("nan")])
    assert (mean, n) == (2.0, 3)
    assert half == pytest.approx(4.30 * 1.0 / math.sqrt(3))
    assert experiments.ci95([5.0]) == (5.0, None, 1)
    assert experiments.ci95([]) == (None, None, 0)


def test_to_95_finds_the_first_point_past_95_percent(tmp_path):
    path = tmp_path / "progress.csv"
    rows = [(1, 100, 2, 0.0), (2, 200, 3, ""), (3, 300, 1, 90.0), (4, 400, 4, 96.0), (5, 500, 2, 100.0)]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["iteration", "global_step", "episodes", "eval_return"])
        w.writerows(rows)
    assert experiments.to_95(path) == {"frames": 400.0, "episodes": 10.0}


def test_summary_groups_by_cell_and_the_table_shows_each_metric():
    rows = [{"scenario": "ring", "method": m, "seed": s, "agents": None, "delay_s": d, "loss": 0.0,
             "return": r} for m, s, d, r in (("marlcc", 1, 0.05, 10.0), ("marlcc", 2, 0.05, 12.0),
                                              ("marlcc", 1, 0.1, 8.0), ("cacc", 1, 0.05, 9.0))]
    summary = experiments.summarize(rows, ["return"])
    cell = next(r for r in summary if r["method"] == "marlcc" and r["delay_s"] == 0.05)
    assert cell["return"][0] == 11.0 and cell["return"][2] == 2 and cell["seeds"] == [1, 2]
    assert len(summary) == 3
    table = experiments.markdown_table(summary, ["return"])
    assert "| ring | 0.05 | 0.0 | marlcc | 2 | 11.0 ± 12.7 |" in table
    assert "| ring | 0.05 | 0.0 | cacc | 1 | 9.0 |" in table


def test_hil_command_injects_the_link_faults():
    cmd = experiments.hil_command(experiments.HilRun(0.08, 0.2, 3), pathlib.Path("out"), hil="marlcc-hil")
    assert cmd[:2] == ["marlcc-hil", "fleet"]
    assert "all.link=delayed:0.08" in cmd and "all.link=loss:0.2" in cmd
    assert cmd[cmd.index("--seed") + 1] == "3"


def test_unknown_backend_and_missing_ray_are_clear():
    with pytest.raises(ValueError, match="choose local or ray"):
        experiments.run_jobs([], backend="slurm")
    try:
        import ray  # noqa: F401
    except ImportError:
        with pytest.raises(SystemExit, match="pip install"):
            experiments.run_jobs([], backend="ray")


def test_a_tiny_sweep_trains_evaluates_and_writes_its_outputs(tmp_path, capsys):
    """Two seeds of MAPPO on 3 s testbed episodes, through the command a user types, in two local processes;
    rerunning (in this process) reuses the finished runs and the cached held-out evaluations."""
    argv = ["experiment", "credit", "--methods", "team reward", "--budget", "128", "--envs", "4", "--steps", "32",
            "--eval-every", "1", "--val-episodes", "2", "--eval-episodes", "2", "--seeds", "1", "2",
            "--env", "testbed:horizon_s=3", "--runs-root", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    assert cli.main([*argv, "--workers", "2"]) == 0
    out = tmp_path / "out"
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [(r["method"], r["seed"]) for r in rows] == [("team reward", "1"), ("team reward", "2")]
    assert all(math.isfinite(float(r["return"])) and r["budget"] == "128" for r in rows)
    assert (tmp_path / "runs" / "128" / "testbed_team_reward_s1" / "checkpoint.pt").exists()
    table = (out / "table.md").read_text()
    assert "| testbed | team reward | 2 |" in table and "Claim: Shapley credit" in table
    assert (out / "curves.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["budget_frames"] == 128 and summary["seeds"] == [1, 2]
    stamp = (tmp_path / "runs" / "128" / "testbed_team_reward_s1" / "checkpoint.pt").stat().st_mtime
    caches = sorted((tmp_path / "runs" / "128" / "testbed_team_reward_s1").glob("heldout_*.json"))
    assert len(caches) == 1
    cached = caches[0].stat().st_mtime
    assert cli.main(argv) == 0  # reused: neither retrained nor re-evaluated
    assert (tmp_path / "runs" / "128" / "testbed_team_reward_s1" / "checkpoint.pt").stat().st_mtime == stamp
    assert caches[0].stat().st_mtime == cached
    assert list(csv.DictReader((out / "runs.csv").open())) == rows


class FakeRay:
    """The part of Ray's API the backend uses: tasks run at once, `wait` hands them back in reverse order."""

    def __init__(self) -> None:
        self.init_kwargs: dict = {}
        self.num_cpus = None
        self.results: dict[int, object] = {}

    def init(self, **kwargs):
        self.init_kwargs = kwargs

    def remote(self, num_cpus=None):
        self.num_cpus = num_cpus

        def wrap(fn):
            results = self.results

            class Task:
                @staticmethod
                def remote(job):
                    ref = len(results)
                    results[ref] = fn(job)
                    return ref
            return Task
        return wrap

    def wait(self, refs, num_returns=1):
        return [refs[-1]], refs[:-1]

    def get(self, ref):
        return self.results[ref]


def test_ray_backend_submits_every_job_and_keeps_the_job_order(monkeypatch):
    import sys

    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(experiments, "run_job", lambda job: [{"seed": job.seed}])
    settings = Settings(budget=128, runs_root=pathlib.Path("runs"), threads=2)
    jobs = [Job("credit", "testbed", experiments.MAPPO, seed, None, (), settings) for seed in (1, 2, 3)]
    seen = []
    rows = experiments.run_jobs(jobs, backend="ray", progress=lambda done, total, job, s: seen.append(job.seed))
    assert rows == [{"seed": 1}, {"seed": 2}, {"seed": 3}]
    assert seen == [3, 2, 1] and fake.num_cpus == 2 and fake.init_kwargs["ignore_reinit_error"]


def test_flag_value_reads_both_spellings_and_the_last_one():
    flags = ("--safety-headway-s", "0.4", "--gamma=0.99", "--safety-headway-s=0.5")
    assert experiments.flag_value(flags, "--safety-headway-s") == "0.5"
    assert experiments.flag_value(flags, "--gamma") == "0.99"
    assert experiments.flag_value(flags, "--seed") is None


def test_barrier_baseline_pushes_through_the_learners_safety_layer():
    """The barrier row is full demand capped by the same safety layer the learners train behind: +1 where the
    layer allows it, less behind a car, never more; lateral 0; on the ring with the shipped 0.4 s headway."""
    import torch

    from marlcc.trainer.algos import ppo

    job = Job("string-stability", "ring", experiments.BARRIER, 1, None, (), SETTINGS)
    env = experiments.evaluation_env(job, seed=3, episodes=2)
    policy = experiments.baseline_policy(job, env)
    obs = env.reset(seed=3).obs
    for _ in range(100):  # 5 s: the platoon moves, the last applied action (the layer's low-pass) is no longer 0
        obs = env.step(policy(obs)).obs
    act = policy(obs) / env.action_scale
    layer = ppo.make_safety_layer(ppo.Args(scenario="ring", safety_headway_s=0.4), env)
    push = torch.zeros_like(act)
    push[..., 0] = 1.0
    assert torch.allclose(act, layer(obs, push))
    assert (act[..., 1] == 0).all() and (act[..., 0] <= 1.0 + 1e-6).all()
    wider = ppo.make_safety_layer(ppo.Args(scenario="ring", safety_headway_s=2.0), env)(obs, push)
    assert (wider[..., 0] < act[..., 0] - 1e-3).any()  # the headway read from the ring's flags matters


def test_evaluate_runs_the_barrier_baseline_from_the_command_line(tmp_path):
    out = tmp_path / "barrier.json"
    assert cli.main(["evaluate", "--controller", "barrier", "--scenario", "testbed", "--episodes", "2",
                     "--num-envs", "2", "--env", "horizon_s=3", "--safety-headway-s", "0.4", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["policy"] == "barrier" and report["aggregate"]["episodes"] == 2
    assert math.isfinite(report["aggregate"]["return"]["mean"])


def test_an_exported_model_is_the_learner_row_only_where_it_can_be(tmp_path, capfd):
    """--onnx: the shipped ring model runs at every fleet size of scalability (evaluated, not trained), beside the
    controllers; an experiment that compares training (credit) refuses it, naming the ones that take it."""
    model = str(pathlib.Path(__file__).resolve().parents[1] / "models" / "ring.onnx")
    argv = ["experiment", "scalability", "--onnx", model, "--seeds", "1", "--dry-run", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    lines = [ln for ln in capfd.readouterr().err.splitlines() if ln.startswith(("ring ", "intersection "))]
    learned = [ln for ln in lines if "marlcc" in ln.split(":")[0]]
    assert [ln.split()[2] for ln in learned] == ["N=10", "N=20", "N=50", "N=100"]
    assert all(ln.endswith(f"evaluate {model}") for ln in learned)
    assert not any(ln.startswith("intersection") for ln in lines)  # the model is the ring's
    with pytest.raises(SystemExit, match="robustness, string-stability, scalability"):
        cli.main(["experiment", "credit", "--onnx", model, "--dry-run"])


def test_the_return_per_agent_is_the_team_return_at_every_fleet_size():
    """The team reward is the mean of the cars' rewards, so the held-out return already is per agent; dividing it by
    N again made a 100-car ring look 10x worse per car than a 10-car one (results/scalability_ring_onnx, first run)."""
    agg = {"return": {"mean": 344.6}, "episodes": 8, "collision_free_episodes": 8}  # a 100-car ring's
    assert experiments.heldout_figures(agg)["return_per_agent"] == 344.6


def test_an_interrupted_training_run_stops_the_sweep_and_resumes_after(tmp_path, monkeypatch):
    """Ctrl-C (or SIGTERM) in a sweep's training run writes its checkpoint and exits 130; the sweep stops there
    instead of evaluating the half-trained run as if it were done (it did, 2026-12-22) and the same job resumes."""
    from marlcc.trainer.algos import ppo

    job = next(j for j in experiments.jobs_of(EXPERIMENTS["credit"], Settings(
        budget=128, runs_root=tmp_path, envs=4, steps=16, eval_every=1, val_episodes=2, eval_episodes=2,
        env=(("testbed", "horizon_s", 1.0),)), [1], methods=["team reward"]))
    real, calls = ppo.Learner.iterate, []

    def stop_at_the_second(self):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(ppo.Learner, "iterate", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt, match="resumes"):
        experiments.train(job)
    ckpt = experiments.run_dir_of(job) / "checkpoint.pt"
    assert ckpt.exists()
    monkeypatch.setattr(ppo.Learner, "iterate", real)
    assert experiments.train(job) == experiments.run_dir_of(job)  # resumed to the end of its budget
    import torch
    assert torch.load(ckpt, weights_only=False)["iteration"] == 2


def test_a_finished_run_trained_with_other_settings_is_not_reused(tmp_path):
    """A finished run is found by its folder name; a sweep with other --train-arg flags in the same runs root would
    have taken it as its own. It is refused, naming the setting, and the same settings still reuse it."""
    settings = Settings(budget=128, runs_root=tmp_path, envs=4, steps=16, eval_every=1, val_episodes=2,
                        eval_episodes=2, env=(("testbed", "horizon_s", 1.0),))
    job = next(j for j in experiments.jobs_of(EXPERIMENTS["credit"], settings, [1], methods=["team reward"]))
    run_dir = experiments.train(job)
    again = next(j for j in experiments.jobs_of(EXPERIMENTS["credit"], dataclasses.replace(
        settings, train_args=("--gamma=0.9",)), [1], methods=["team reward"]))
    assert experiments.run_dir_of(again) == run_dir
    with pytest.raises(RuntimeError, match=r"'gamma': \(0.995, 0.9\).*own --runs-root"):
        experiments.train(again)
    assert experiments.train(job) == run_dir  # the same settings: reused

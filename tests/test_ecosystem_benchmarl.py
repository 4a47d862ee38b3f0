import csv
import json

import pytest

pytest.importorskip("benchmarl", reason="the ecosystem extra (benchmarl, torchrl) is not installed")
from marlcc.trainer import cli  # noqa: E402
from marlcc.trainer.ecosystem.benchmarl_task import FleetTask  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_task_specs_and_options():
    task = FleetTask.TESTBED.get_task({"env_kwargs": {"horizon_s": 2.0}})
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    assert task.max_steps(env) == 40 and task.group_map(env) == {"agents": ["learner_0", "learner_1", "learner_2"]}
    assert set(task.state_spec(env).keys()) == {"state"}
    assert set(task.observation_spec(env)["agents"].keys()) == {"observation"}
    assert task.action_spec(env)["agents", "action"].shape == (3, 2)
    with pytest.raises(ValueError, match="unknown fleet task options"):
        FleetTask.RING.get_task({"rewards": "team"})
    with pytest.raises(ValueError, match="reward="):
        FleetTask.TESTBED.get_task({"reward": "shared"})


def test_a_non_finite_loss_stops_the_run_and_names_the_loss():
    import torch
    from tensordict import TensorDict

    from marlcc.trainer.ecosystem.benchmarl_runner import Diverged, check_losses

    finite = TensorDict(loss_objective=torch.ones(4), loss_critic=torch.ones(4), kl_approx=torch.ones(4),
                        batch_size=[4])
    check_losses(finite, 3)
    finite["kl_approx"][0] = float("nan")  # not a loss: reported in progress.csv, not fatal by itself
    check_losses(finite, 3)
    finite["loss_critic"][2] = float("inf")
    with pytest.raises(Diverged, match="loss_critic is NaN or inf at iteration 3"):
        check_losses(finite, 3)


@pytest.mark.slow
def test_benchmarl_mappo_baseline_then_evaluate(tmp_path, capsys):
    """A few thousand frames of BenchMARL's MAPPO through `marlcc-train baseline`, then `marlcc-train evaluate`
    on the exported policy: the project's command end to end (not a learning test)."""
    run_dir = tmp_path / "run"
    rc = cli.main(["baseline", "--library", "benchmarl", "--algorithm", "mappo", "--scenario", "testbed",
                   "--budget", "2048", "--num-envs", "8", "--num-steps", "64", "--update-epochs", "2",
                   "--num-minibatches", "4", "--eval-episodes", "2", "--env", "horizon_s=4", "--run-dir",
                   str(run_dir)])
    assert rc == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 2048 and summary["benchmarl_eval_episodes"] == 2
    with (run_dir / "progress.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["global_step"]) for r in rows] == [512, 1024, 1536, 2048]
    assert any(r["episode_return"] for r in rows)  # 80-step episodes end within the 64-step batches
    assert list(run_dir.glob("mappo_testbed_mlp_*/*/scalars"))  # BenchMARL's own CSV logs beside ours
    capsys.readouterr()
    report = tmp_path / "eval.json"
    assert cli.main(["evaluate", "--onnx", str(run_dir / "policy.onnx"), "--episodes", "2", "--num-envs", "2",
                     "--env", "horizon_s=4", "--json", str(report)]) == 0
    evaluated = json.loads(report.read_text())
    assert evaluated["aggregate"]["episodes"] == 2 and evaluated["scenario"] == "testbed"


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["ippo", "maddpg", "masac", "qmix"])
def test_every_other_benchmarl_algorithm_trains_exports_and_evaluates(algorithm, tmp_path, capsys):
    """One iteration of each other algorithm through `marlcc-train baseline` (off-policy ones with a small replay
    and a few gradient steps): the export matches BenchMARL's deterministic policy (checked inside the command)
    and `marlcc-train evaluate` drives the exported policy."""
    run_dir = tmp_path / algorithm
    assert cli.main(["baseline", "--library", "benchmarl", "--algorithm", algorithm, "--scenario", "testbed",
                     "--budget", "256", "--num-envs", "4", "--num-steps", "64", "--update-epochs", "1",
                     "--num-minibatches", "2", "--optimizer-steps", "4", "--train-batch-size", "64",
                     "--memory-size", "2048", "--eval-episodes", "1", "--env", "horizon_s=2", "--run-dir",
                     str(run_dir)]) == 0
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 256
    capsys.readouterr()
    report = tmp_path / "eval.json"
    assert cli.main(["evaluate", "--onnx", str(run_dir / "policy.onnx"), "--episodes", "1", "--num-envs", "1",
                     "--env", "horizon_s=2", "--json", str(report)]) == 0
    assert json.loads(report.read_text())["aggregate"]["episodes"] == 1

"""Time per step of Shapley credit (coalition values + combination) against N, K and the method.

    .venv/bin/python bench/shapley_cost.py [--envs 64] [--env synthetic|critic|critic-additive|testbed|ring] \
        [--json out.json]

`synthetic` is a platoon-like counterfactual game in the efficient form the simulator uses: each
agent's two possible next states (own action, default action) are computed once, and a coalition's
value is the team reward of the states selected by its membership (reward of car j depends on j and
the car ahead). `testbed`/`ring` time the real `VecEnv.coalition_values` (where N fits the scenario).
`critic` times MARL-CC's coalition values as the learner computes them now: batched evaluations of its
action-value critic (`ppo.coalition_advantages`, `ActionCritic` of the `mlp` form, hidden 256-256, the ring's
state size 9 N + 1), one sample per env; `critic-additive` the default additive form, where the learner uses
the closed form instead (each agent's own term: one evaluation per sample, whatever the method).
Rows over MAX_ELEMENTS (envs x coalitions x agents) are skipped rather than run out of memory.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import torch

from marlcc.trainer import shapley

MAX_ELEMENTS = 4e7


class SyntheticGame:
    """Coalition values from per-agent (own, default) next states: [E, C, N] selection, local rewards."""

    def __init__(self, num_envs: int, num_agents: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.own = torch.randn(num_envs, num_agents, 2, generator=g)
        self.default = torch.randn(num_envs, num_agents, 2, generator=g)

    def coalition_values(self, coalitions: torch.Tensor) -> torch.Tensor:
        x = torch.where(coalitions.unsqueeze(-1), self.own.unsqueeze(1), self.default.unsqueeze(1))  # [E, C, N, 2]
        gap = x[..., 0] - x[..., 0].roll(1, dims=-1)
        return -((gap - 1.0) ** 2 + x[..., 1] ** 2).sum(-1)


def time_credit(values_fn, method: str, envs: int, agents: int, samples: int, repeats: int,
                gen: torch.Generator) -> dict[str, float | int]:
    """Median milliseconds of plan (coalitions), values (the env's counterfactual call) and combine."""
    parts: dict[str, list[float]] = {"plan_ms": [], "values_ms": [], "combine_ms": [], "total_ms": []}
    coalitions = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan = shapley.make_plan(method, envs, agents, samples, generator=gen)
        t1 = time.perf_counter()
        values = values_fn(plan.coalitions)
        t2 = time.perf_counter()
        phi = plan.credit(values)
        t3 = time.perf_counter()
        for key, dt in (("plan_ms", t1 - t0), ("values_ms", t2 - t1), ("combine_ms", t3 - t2), ("total_ms", t3 - t0)):
            parts[key].append(1e3 * dt)
        coalitions = plan.coalitions.shape[1]
        assert torch.isfinite(phi).all()
    out: dict[str, float | int] = {k: round(statistics.median(v), 3) for k, v in parts.items()}
    out["coalitions"] = coalitions
    return out


def real_env_values(scenario: str, envs: int, agents: int):
    from marlcc.trainer import sim

    env = sim.make(scenario, num_envs=envs, num_agents=agents, seed=0)
    env.reset(seed=0)
    actions = (torch.rand(envs, agents, env.action_dim) * 2 - 1) * env.action_scale
    return lambda coalitions: env.coalition_values(actions, coalitions)


def critic_values(envs: int, agents: int, form: str = "mlp"):
    """MARL-CC's coalition values v(S) = A(s, a_S, mu_-S) - A(s, mu) from an untrained action-value critic."""
    from marlcc.trainer.algos import ppo

    g = torch.Generator().manual_seed(0)
    critic = ppo.ActionCritic(9 * agents + 1, agents, 2, (256, 256), form)
    state = torch.randn(envs, 9 * agents + 1, generator=g)
    actions, means = torch.randn(envs, agents, 2, generator=g), torch.randn(envs, agents, 2, generator=g)
    mask = torch.ones(envs, agents, dtype=torch.bool)

    def values(coalitions: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return ppo.coalition_advantages(critic, state, actions, means, mask, coalitions)
    return values


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--agents", type=int, nargs="+", default=[4, 8, 10, 20, 50, 100])
    p.add_argument("--samples", type=int, nargs="+", default=[10, 100])
    p.add_argument("--env", default="synthetic", help="synthetic, or a scenario name for the real env")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--json", type=pathlib.Path)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(0)
    rows = []
    print(f"{'method':<11}{'N':>5}{'K':>6}{'coalitions':>12}{'plan ms':>9}{'values ms':>11}{'combine ms':>12}"
          f"{'total ms':>10}   (E={a.envs}, env={a.env}, medians of {a.repeats})")
    for n in a.agents:
        configs = [("exact", 0)] if n <= 10 else []
        configs += [("mc", k) for k in a.samples] + [("factorised", 0)]
        if a.env == "synthetic":
            values_fn = SyntheticGame(a.envs, n).coalition_values
        elif a.env.startswith("critic"):
            values_fn = critic_values(a.envs, n, "additive" if a.env == "critic-additive" else "mlp")
        else:
            values_fn = real_env_values(a.env, a.envs, n)
        for method, k in configs:
            c_est = {"exact": 2**n, "mc": k * (n - 1) + 2, "factorised": 2 + n * 2**min(n, 5)}[method]
            row = {"method": method, "agents": n, "samples": k or None, "envs": a.envs, "env": a.env,
                   "coalitions": c_est}
            head = f"{method:<11}{n:>5}{k or '-':>6}"
            if a.envs * c_est * n > MAX_ELEMENTS:
                print(f"{head}{c_est:>12}   skipped (over {MAX_ELEMENTS:.0e} elements)")
            else:
                row.update(time_credit(values_fn, method, a.envs, n, k or 1, a.repeats, gen))
                print(f"{head}{row['coalitions']:>12}{row['plan_ms']:>9.2f}{row['values_ms']:>11.2f}"
                      f"{row['combine_ms']:>12.2f}{row['total_ms']:>10.2f}")
            rows.append(row)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"torch_threads": torch.get_num_threads(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

"""CACC's return against its spacing-policy headway: how much a scenario pays for following closer.

    .venv/bin/python bench/cacc_headway.py [--scenario ring] [--headways 0.6 0.45 0.3] [--seeds 500]
        [--episodes 8] [--json out/bench/cacc_headway.json]

Runs the simulator's CACC + FCFS (`controllers.cacc_actions`) with the scenario's control parameters, the
time headway (and optionally the standstill gap) replaced, on `--episodes` episodes per seed through
`evaluate.run_episodes`, and prints return, collision-free episodes, mean speed and the return by reward term.
The reward is the scenario's own (its spacing term still scores the scenario's headway). On the ring the IDM
humans want more room than the ring's mean gap gives them, so cars that follow closer let the ring flow faster:
the headroom a learned policy can take (`models/ring.onnx`, README).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import torch

from marlcc.trainer import evaluate
from marlcc.trainer.algos import ppo
from marlcc.trainer.sim import controllers


def run(scenario: str, headway_s: float, standstill_m: float | None, seed: int, episodes: int) -> dict:
    env = ppo.make_env(ppo.Args(scenario=scenario, num_envs=episodes, num_steps=1, total_env_steps=episodes,
                                seed=seed))
    changes = {"time_headway_s": headway_s} | ({} if standstill_m is None else {"standstill_m": standstill_m})
    cfg = dataclasses.replace(env.ctrl, **changes)
    agg = evaluate.aggregate(evaluate.run_episodes(env, lambda obs: controllers.cacc_actions(obs, cfg), episodes, seed))
    terms = {k.removeprefix("return_"): round(v["mean"], 1) for k, v in agg.items()
             if k.startswith("return_") and isinstance(v, dict) and v.get("mean") is not None}
    return {"scenario": scenario, "headway_s": headway_s, "standstill_m": cfg.standstill_m, "seed": seed,
            "episodes": episodes, "return": agg["return"]["mean"], "collision_free": agg["collision_free_episodes"],
            "mean_speed_mps": agg["mean_speed_mps"]["mean"] if agg.get("mean_speed_mps") else None, "terms": terms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="ring")
    ap.add_argument("--headways", type=float, nargs="+", default=[0.6, 0.45, 0.3])
    ap.add_argument("--standstill-m", type=float, default=None, help="default: the scenario's")
    ap.add_argument("--seeds", type=int, nargs="+", default=[500])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--json", type=pathlib.Path, default=pathlib.Path("out/bench/cacc_headway.json"))
    ns = ap.parse_args()
    torch.set_num_threads(ns.torch_threads)
    rows = []
    print("| scenario | headway s | standstill m | seed | return | collision-free | mean speed m/s | by term |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for seed in ns.seeds:
        for h in ns.headways:
            r = run(ns.scenario, h, ns.standstill_m, seed, ns.episodes)
            rows.append(r)
            terms = ", ".join(f"{k} {v:+.1f}" for k, v in r["terms"].items() if v)
            speed = "-" if r["mean_speed_mps"] is None else f"{r['mean_speed_mps']:.2f}"
            print(f"| {r['scenario']} | {h:.2f} | {r['standstill_m']:.2f} | {seed} | {r['return']:.1f} | "
                  f"{r['collision_free']}/{r['episodes']} | {speed} | {terms} |", flush=True)
    ns.json.parent.mkdir(parents=True, exist_ok=True)
    ns.json.write_text(json.dumps(rows, indent=2))
    print(f"wrote {ns.json}")


if __name__ == "__main__":
    main()

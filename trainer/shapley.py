"""Shapley credit: split a coalition game's value among the agents by their marginal contributions.

A method here is two pure halves, whatever the game:

    plan = plan_exact(E, N)                      # coalitions [E, C, N] bool
    values = game(plan.coalitions)               # [E, C]
    credit = plan.credit(values)                 # [E, N]

The learner's game is the team's return: MARL-CC's centralized action-value critic scores each
coalition with its members' sampled actions and everyone else's mean action, all coalitions in batched
critic evaluations (`algos.ppo.coalition_advantages`). The simulator's one-step counterfactual
(`VecEnv.coalition_values`: the step's team reward had only the coalition acted) remains for tests
and for timing the coalition machinery (`bench/shapley_cost.py`).

* exact: all 2^N coalitions; phi = values @ W with the Shapley weights W (small N).
* Monte Carlo: K random permutations per env (antithetic pairs by default); the prefixes of a
  permutation are the coalitions and an agent's credit is the mean of its marginal contributions.
  Each permutation telescopes to v(N) - v(empty), so the credits are efficient for any K.
* neighbourhood-factorised: each agent's exact Shapley value in the game restricted to its M
  nearest neighbours (everyone else at the default action), then the efficiency residual is spread
  equally. Exact when rewards are local to neighbourhoods; C = N * 2^M instead of 2^N.

Players are all N agents; agents whose actions the env ignores (human drivers) are dummy players
and get zero marginal contribution, exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import torch

EXACT_MAX_AGENTS = 12
"""Above this many agents the 2^N coalitions of the exact method are refused (use MC or factorised)."""
AUTO_EXACT_MAX = 8
"""`method="auto"` uses exact credit up to this N ..."""
AUTO_MC_MAX = 32
"""... Monte Carlo up to this N, and the neighbourhood-factorised method above it."""
DEFAULT_SAMPLES = 100
"""K, the Monte Carlo permutations per env and step."""
DEFAULT_NEIGHBOURHOOD = 5
"""M, the neighbourhood size (the agent itself included) of the factorised method."""
METHODS = ("auto", "exact", "mc", "factorised")


@dataclass(frozen=True)
class CoalitionPlan:
    """The coalitions a method needs and how to turn their values into credits."""

    coalitions: torch.Tensor
    """[E, C, N] bool, True = the agent takes its own action in that coalition."""
    combine: Callable[[torch.Tensor], torch.Tensor]
    """values [E, C] -> credits [E, N]."""

    def credit(self, values: torch.Tensor) -> torch.Tensor:
        if values.shape != self.coalitions.shape[:2]:
            raise ValueError(f"coalition values have shape {tuple(values.shape)}, "
                             f"expected {tuple(self.coalitions.shape[:2])} (envs, coalitions)")
        return self.combine(values)


@lru_cache(maxsize=16)
def _subset_masks(n: int) -> torch.Tensor:
    """[2^n, n] bool: row b is the subset whose bit i is set in b."""
    bits = torch.arange(2**n).unsqueeze(1)
    return (bits >> torch.arange(n)) & 1 == 1


@lru_cache(maxsize=16)
def _shapley_weights(n: int) -> torch.Tensor:
    """[2^n, n] float64 W with phi = values @ W.

    phi_i = sum_{S not containing i} |S|!(n-|S|-1)!/n! (v(S+i) - v(S)), so a coalition T gets
    weight w(|T|-1) for each member i and -w(|T|) for each non-member.
    """
    masks = _subset_masks(n)
    size = masks.sum(1, keepdim=True).double()
    w = torch.tensor([math.factorial(s) * math.factorial(n - s - 1) / math.factorial(n) for s in range(n)] + [0.0],
                     dtype=torch.float64)
    member = w[(size - 1).clamp(min=0).long()].expand(-1, n)
    outsider = -w[size.long()].expand(-1, n)
    return torch.where(masks, member, outsider)


def plan_exact(num_envs: int, num_agents: int, device: torch.device | str = "cpu") -> CoalitionPlan:
    """All 2^N coalitions (N <= EXACT_MAX_AGENTS)."""
    if num_agents > EXACT_MAX_AGENTS:
        raise ValueError(f"exact Shapley credit over {num_agents} agents needs 2^{num_agents} coalitions; "
                         f"use method 'mc' or 'factorised' above {EXACT_MAX_AGENTS} agents")
    masks = _subset_masks(num_agents).to(device)
    weights = _shapley_weights(num_agents).to(device)

    def combine(values: torch.Tensor) -> torch.Tensor:
        return (values.double() @ weights).to(values.dtype)

    return CoalitionPlan(masks.unsqueeze(0).expand(num_envs, -1, -1), combine)


def plan_monte_carlo(num_envs: int, num_agents: int, samples: int = DEFAULT_SAMPLES,
                     generator: torch.Generator | None = None, device: torch.device | str = "cpu",
                     antithetic: bool = True) -> CoalitionPlan:
    """K random permutations per env; coalitions are the empty set, the full set and each
    permutation's N-1 proper non-empty prefixes: C = K (N - 1) + 2. With `antithetic`, half of
    the K permutations are the reverses of the other half (same cost, lower variance)."""
    if samples < 1:
        raise ValueError(f"Monte Carlo Shapley needs samples >= 1, got {samples}")
    E, N, K = num_envs, num_agents, samples
    draws = K - K // 2 if antithetic else K
    # [E, K, N] position of each agent in its permutation (the inverse of a uniform permutation is uniform)
    rank = torch.rand(E, draws, N, generator=generator, device=generator.device if generator else device)
    rank = rank.argsort(-1).to(device)
    if antithetic:  # each permutation with its reverse: negatively correlated marginals (Mitchell et al., 2022)
        rank = torch.cat([rank, (N - 1 - rank)[:, : K // 2]], dim=1)
    prefix_len = torch.arange(1, N, device=device)  # prefixes of length 1..N-1
    prefixes = rank.unsqueeze(2) < prefix_len.view(1, 1, -1, 1)  # [E, K, N-1, N]
    empty = torch.zeros(E, 1, N, dtype=torch.bool, device=device)
    full = torch.ones(E, 1, N, dtype=torch.bool, device=device)
    coalitions = torch.cat([empty, full, prefixes.reshape(E, K * (N - 1), N)], dim=1)

    def combine(values: torch.Tensor) -> torch.Tensor:
        # chain[e, k, j] = value of the prefix of length j, j = 0..N
        inner = values[:, 2:].reshape(E, K, N - 1)
        chain = torch.cat([values[:, :1, None].expand(E, K, 1), inner, values[:, 1:2, None].expand(E, K, 1)], dim=2)
        marginal = chain.gather(2, rank + 1) - chain.gather(2, rank)  # [E, K, N]
        return marginal.mean(1)

    return CoalitionPlan(coalitions, combine)


def index_neighbourhoods(num_envs: int, num_agents: int, size: int = DEFAULT_NEIGHBOURHOOD,
                         device: torch.device | str = "cpu") -> torch.Tensor:
    """[E, N, M] a fallback neighbourhood by agent index on a ring: self, +1, -1, +2, -2, ...

    Right for platoons numbered in road order; use the env's own neighbourhoods where it has them.
    """
    m = min(size, num_agents)
    offsets = [0] + [s * k for k in range(1, m) for s in (1, -1)][: m - 1]
    idx = (torch.arange(num_agents, device=device).unsqueeze(1) + torch.tensor(offsets, device=device)) % num_agents
    return idx.unsqueeze(0).expand(num_envs, -1, -1)


def plan_factorised(neighbourhoods: torch.Tensor, num_agents: int) -> CoalitionPlan:
    """Exact Shapley within each agent's neighbourhood.

    neighbourhoods [E, N, M] long: agent i's neighbourhood with i itself in slot 0; -1 pads an
    empty slot (a dummy player). C = N * 2^M coalitions.
    """
    E, N, M = neighbourhoods.shape
    if N != num_agents:
        raise ValueError(f"neighbourhoods cover {N} agents, the env has {num_agents}")
    if M > EXACT_MAX_AGENTS:
        raise ValueError(f"neighbourhood size {M} > {EXACT_MAX_AGENTS}: too many coalitions per agent")
    if not torch.equal(neighbourhoods[:, :, 0], torch.arange(N, device=neighbourhoods.device).expand(E, N)):
        raise ValueError("neighbourhoods[e, i, 0] must be agent i itself")
    device = neighbourhoods.device
    subsets = _subset_masks(M).to(device)  # [2^M, M]
    self_weights = _shapley_weights(M)[:, 0].to(device)  # [2^M]
    valid = neighbourhoods >= 0
    onehot = torch.zeros(E, N, M, N, dtype=torch.bool, device=device)
    onehot.scatter_(3, neighbourhoods.clamp(min=0).unsqueeze(-1), valid.unsqueeze(-1))
    # coalition (i, b) = union of the neighbourhood slots set in b  -> [E, N, 2^M, N]
    coalitions = torch.zeros(E, N, 2**M, N, dtype=torch.bool, device=device)
    for slot in range(M):
        coalitions |= subsets[:, slot].view(1, 1, -1, 1) & onehot[:, :, slot].unsqueeze(2)
    empty = torch.zeros(E, 1, N, dtype=torch.bool, device=device)
    full = torch.ones(E, 1, N, dtype=torch.bool, device=device)
    coalitions = torch.cat([empty, full, coalitions.reshape(E, N * 2**M, N)], dim=1)

    def combine(values: torch.Tensor) -> torch.Tensor:
        local = values[:, 2:].reshape(E, N, 2**M).double() @ self_weights.double()  # [E, N]
        residual = (values[:, 1] - values[:, 0]).double() - local.sum(1)
        return (local + residual.unsqueeze(1) / N).to(values.dtype)

    return CoalitionPlan(coalitions, combine)


def resolve_method(method: str, num_agents: int) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown Shapley method {method!r}; choose one of {METHODS}")
    if method != "auto":
        return method
    if num_agents <= AUTO_EXACT_MAX:
        return "exact"
    return "mc" if num_agents <= AUTO_MC_MAX else "factorised"


def make_plan(method: str, num_envs: int, num_agents: int, samples: int = DEFAULT_SAMPLES,
              neighbourhoods: torch.Tensor | None = None, generator: torch.Generator | None = None,
              device: torch.device | str = "cpu") -> CoalitionPlan:
    """The coalition plan of `method` ("auto", "exact", "mc", "factorised")."""
    method = resolve_method(method, num_agents)
    if method == "exact":
        return plan_exact(num_envs, num_agents, device)
    if method == "mc":
        return plan_monte_carlo(num_envs, num_agents, samples, generator, device)
    if neighbourhoods is None:
        neighbourhoods = index_neighbourhoods(num_envs, num_agents, device=device)
    return plan_factorised(neighbourhoods, num_agents)


def shapley_from_game(value_fn: Callable[[torch.Tensor], torch.Tensor], plan: CoalitionPlan) -> torch.Tensor:
    """Credits [E, N] of a game given as value_fn(coalitions [E, C, N]) -> [E, C] (tests, benchmarks)."""
    return plan.credit(value_fn(plan.coalitions))

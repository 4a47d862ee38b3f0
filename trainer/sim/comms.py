"""Lossy, delayed, range-limited broadcast of belief messages (the car's Zenoh links, simulated).

Every connected car broadcasts one message per control step. Each (receiver, sender) link exists
when the two are within `range_m` (optionally through up to `k_hop` relays); each hop drops the
message with probability `loss` and delays it by a draw of N(delay_mean, delay_std) truncated to
[delay_min, delay_max]. Messages wait in an in-place ring buffer of the last `depth` broadcasts;
each receiver holds the newest message that has arrived from each sender and its send stamp.
All random numbers come in as arguments (drawn by the caller), so the functions are deterministic.

Message layout (MSG_DIM floats): mean [s, d, e_psi, v, r], variances of the same, route, accel intent,
as in `shared.belief.BeliefMessage` (path_id, mean, covariance diagonal, accel_along intent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

MSG_DIM = 12
MEAN, VAR, ROUTE, ACCEL = slice(0, 5), slice(5, 10), 10, 11
NEVER = 1.0e9
"""Arrival time of a lost message, and send stamp of an empty slot (as -NEVER)."""


@dataclass(frozen=True)
class CommConfig:
    range_m: float = 10.0
    """Radio range; links beyond it do not exist."""
    delay_mean_s: float = 0.05
    delay_std_s: float = 0.01
    delay_min_s: float = 0.02
    delay_max_s: float = 0.08
    loss: float = 0.05
    """Per-hop packet loss probability (0..0.3)."""
    k_hop: int = 1
    """Neighbourhood: messages relayed over up to k hops of the range graph."""

    def validate(self) -> None:
        if not 0.0 <= self.loss <= 0.3:
            raise ValueError(f"CommConfig.loss must be in [0, 0.3], got {self.loss}")
        if not 0.0 < self.delay_min_s <= self.delay_mean_s <= self.delay_max_s:
            raise ValueError(f"CommConfig delays need 0 < min <= mean <= max, got {self}")
        if self.k_hop < 1:
            raise ValueError(f"CommConfig.k_hop must be >= 1, got {self.k_hop}")

    def depth(self, dt_s: float) -> int:
        """Ring-buffer slots needed for the longest k-hop delay."""
        return int(math.ceil(self.k_hop * self.delay_max_s / dt_s)) + 1


@dataclass
class CommState:
    buf_msg: torch.Tensor
    """[E, D, N, MSG_DIM] the last D broadcasts (slot = step % D)."""
    buf_stamp: torch.Tensor
    """[E, D] send time of each slot (-NEVER when empty)."""
    buf_arrival: torch.Tensor
    """[E, D, N_recv, N_send] arrival time of each slot's message at each receiver (NEVER: lost)."""
    held_msg: torch.Tensor
    """[E, N_recv, N_send, MSG_DIM] newest arrived message per link."""
    held_stamp: torch.Tensor
    """[E, N_recv, N_send] its send time (-NEVER: nothing yet)."""


def empty(num_envs: int, num_agents: int, depth: int, device: torch.device) -> CommState:
    e, n = num_envs, num_agents
    return CommState(
        buf_msg=torch.zeros(e, depth, n, MSG_DIM, device=device),
        buf_stamp=torch.full((e, depth), -NEVER, device=device),
        buf_arrival=torch.full((e, depth, n, n), NEVER, device=device),
        held_msg=torch.zeros(e, n, n, MSG_DIM, device=device),
        held_stamp=torch.full((e, n, n), -NEVER, device=device),
    )


def hops(x: torch.Tensor, y: torch.Tensor, connected: torch.Tensor, cfg: CommConfig) -> torch.Tensor:
    """[E, N_recv, N_send] hop count of the shortest relay path within range (0 = no link, self = 0)."""
    n = x.shape[-1]
    dist2 = (x.unsqueeze(-1) - x.unsqueeze(-2)) ** 2 + (y.unsqueeze(-1) - y.unsqueeze(-2)) ** 2
    eye = torch.eye(n, dtype=torch.bool, device=x.device)
    both = connected.unsqueeze(-1) & connected.unsqueeze(-2)
    adj = (dist2 <= cfg.range_m ** 2) & both & ~eye
    count = torch.where(adj, 1, 0)
    reach = adj
    frontier = adj.float()
    for h in range(2, cfg.k_hop + 1):
        frontier = (frontier @ adj.float()).clamp(max=1.0)
        new = (frontier > 0) & ~reach & ~eye
        count = torch.where(new, h, count)
        reach = reach | new
    return count


def link_delays(hop_count: torch.Tensor, normal: torch.Tensor, uniform: torch.Tensor, cfg: CommConfig,
                mean_scale: torch.Tensor | None = None) -> torch.Tensor:
    """Per-link delay (s) or NEVER when lost, from draws normal/uniform [E, N, N, k_hop] (one per hop).

    `mean_scale` [E] randomizes each env's mean delay (domain randomization); bounds still apply.
    """
    mean = cfg.delay_mean_s if mean_scale is None else cfg.delay_mean_s * mean_scale[:, None, None, None]
    per_hop = torch.clamp(mean + cfg.delay_std_s * normal, cfg.delay_min_s, cfg.delay_max_s)
    hop_index = torch.arange(1, cfg.k_hop + 1, device=normal.device)
    used = hop_index <= hop_count.unsqueeze(-1)  # [E, N, N, k]
    delay = torch.where(used, per_hop, torch.zeros_like(per_hop)).sum(-1)
    lost = (used & (uniform < cfg.loss)).any(-1) | (hop_count == 0)
    return torch.where(lost, torch.full_like(delay, NEVER), delay)


def truncnorm_resample(normal: torch.Tensor, cfg: CommConfig) -> torch.Tensor:
    """Standard normals re-drawn by reflection into the truncation bounds (a clamp would pile up mass)."""
    lo = (cfg.delay_min_s - cfg.delay_mean_s) / cfg.delay_std_s
    hi = (cfg.delay_max_s - cfg.delay_mean_s) / cfg.delay_std_s
    span = hi - lo
    folded = torch.remainder(normal - lo, 2.0 * span)
    return lo + torch.where(folded > span, 2.0 * span - folded, folded)


def send(state: CommState, slot: int, now_s: torch.Tensor, msg: torch.Tensor, delay: torch.Tensor) -> None:
    """Write this step's broadcast [E, N, MSG_DIM] into ring slot `slot` (in place); delay [E, N, N]."""
    state.buf_msg[:, slot] = msg
    state.buf_stamp[:, slot] = now_s
    state.buf_arrival[:, slot] = now_s[:, None, None] + delay


def receive(state: CommState, now_s: torch.Tensor, order: list[int]) -> None:
    """Move every message that has arrived by now_s [E] into the held table if newer (in place).

    `order` lists the ring slots oldest first, so the newest arrived message wins.
    """
    for slot in order:
        stamp = state.buf_stamp[:, slot][:, None, None]  # [E, 1, 1]
        newer = (state.buf_arrival[:, slot] <= now_s[:, None, None]) & (stamp > state.held_stamp)
        state.held_msg = torch.where(newer.unsqueeze(-1), state.buf_msg[:, slot].unsqueeze(1), state.held_msg)
        state.held_stamp = torch.where(newer, stamp.expand_as(state.held_stamp), state.held_stamp)


def forget(state: CommState, envs: torch.Tensor) -> None:
    """Clear buffers and held messages of the envs in the bool mask [E] (episode reset)."""
    m = envs
    state.buf_stamp[m] = -NEVER
    state.buf_arrival[m] = NEVER
    state.held_stamp[m] = -NEVER
    state.held_msg[m] = 0.0

"""Belief exchange with the fleet over Zenoh, and what the car makes of its neighbours' beliefs.

- `PeerLink` owns the one Zenoh session (peer mode, explicit endpoints, multicast off by default):
  it publishes the car's belief and status and hands every received belief to a ring buffer (the
  callback only appends: a slow callback would make Zenoh drop samples).
- `PeerTable` is pure: `ingest` validates one message (decodes, sender id == key id, stale by age,
  replayed by sequence, other path) and counts drops per reason; `health` is the per-peer view.
- `LinkEmulator` optionally delays and drops received messages (config `peers.inject_*`, off by
  default) so the HIL fleet can emulate lossy links on a clean loopback network.
- `fuse_neighbour` age-compensates a neighbour's belief (its intended acceleration; covariance inflated
  by the process noise over the age). The car's own view of its neighbours enters in two places, as in
  the trainer: the front range updates the car's own belief against the belief of the car ahead
  (`BeliefEstimator.update_ranges`), and the gap to the car ahead fuses that range with the message
  (inverse variance, `features.find_ahead`).
"""

from __future__ import annotations

import collections
import heapq
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared import estimation, topics

DROP_REASONS = ("bad_key", "malformed", "forged", "stale", "future", "replayed", "other_path", "overflow",
                "injected_loss")
FUTURE_TOLERANCE_S = 0.2
"""A stamp this far ahead of the receiver's clock means unsynchronised clocks or a forged stamp."""
RATE_WINDOW_S = 2.0


@dataclass
class PeerState:
    latest: belief_codec.Belief
    last_rx_s: float
    """Receiver wall-clock time of the last accepted message."""
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=256))
    accepted: int = 0


@dataclass(frozen=True)
class PeerHealth:
    car_id: int
    alive: bool
    rate_hz: float
    age_s: float
    """Age of its latest belief now (receiver clock minus the sender's stamp)."""
    accepted: int


class PeerTable:
    """Validated latest belief of every peer; drop counters by reason."""

    def __init__(self, fleet: str, own_id: int, path_id: int, stale_after_s: float, alive_after_s: float) -> None:
        self.fleet = fleet
        self.own_id = own_id
        self.path_id = path_id
        self.stale_after_s = stale_after_s
        self.alive_after_s = alive_after_s
        self.peers: dict[int, PeerState] = {}
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.accepted = 0
        self.restarts = 0
        """Peers that came back with a reset sequence number."""

    def drop(self, reason: str, count: int = 1) -> str:
        self.drops[reason] += count
        return reason

    def ingest(self, key: str, payload: bytes, now_s: float) -> str | None:
        """Validate one message received at wall time now_s; None if accepted, else the drop reason."""
        key_id = topics.BELIEF.car_id(key, self.fleet)
        if key_id is None:
            return self.drop("bad_key")
        msg = belief_codec.decode(payload)
        if isinstance(msg, belief_codec.DecodeError):
            return self.drop("malformed")
        if msg.car_id != key_id:
            return self.drop("forged")
        if key_id == self.own_id:
            return "own"  # our own publication looped back: not a drop
        age = now_s - msg.stamp_s
        if age > self.stale_after_s:
            return self.drop("stale")
        if age < -FUTURE_TOLERANCE_S:
            return self.drop("future")
        state = self.peers.get(key_id)
        if state is not None and msg.seq <= state.latest.seq:
            # A lower sequence with a stamp well past the last accepted one is a restarted peer, not a replay
            # (a replayed message carries its old stamp, and is stale by then anyway).
            if msg.stamp_s <= state.latest.stamp_s + self.stale_after_s:
                return self.drop("replayed")
            self.restarts += 1
        if msg.path_id != self.path_id:
            return self.drop("other_path")
        if state is None:
            state = self.peers[key_id] = PeerState(msg, now_s)
        state.latest, state.last_rx_s = msg, now_s
        state.arrivals.append(now_s)
        state.accepted += 1
        self.accepted += 1
        return None

    def fresh(self, now_s: float) -> list[belief_codec.Belief]:
        """Latest beliefs no older than the stale age now."""
        return [p.latest for p in self.peers.values() if now_s - p.latest.stamp_s <= self.stale_after_s]

    def health(self, now_s: float) -> list[PeerHealth]:
        out = []
        for car_id, p in sorted(self.peers.items()):
            recent = [t for t in p.arrivals if now_s - t <= RATE_WINDOW_S]
            out.append(PeerHealth(car_id, now_s - p.last_rx_s <= self.alive_after_s, len(recent) / RATE_WINDOW_S,
                                  now_s - p.latest.stamp_s, p.accepted))
        return out


class LinkEmulator:
    """Injected receive-path delay and loss (off when both are 0): messages are held until released."""

    def __init__(self, delay_s: float, jitter_s: float, loss: float, seed: int) -> None:
        self.delay_s, self.jitter_s, self.loss = delay_s, jitter_s, loss
        self.enabled = delay_s > 0 or jitter_s > 0 or loss > 0
        self._rng = np.random.default_rng(seed)
        self._held: list[tuple[float, int, Any]] = []
        self._n = 0

    def pass_through(self, items: list[tuple[float, Any]], now_s: float) -> tuple[list[Any], int]:
        """(items released by now, items lost) from (arrival time, item) pairs."""
        if not self.enabled:
            return [item for _, item in items], 0
        lost = 0
        for arrival, item in items:
            if self._rng.random() < self.loss:
                lost += 1
                continue
            delay = max(0.0, self.delay_s + self.jitter_s * self._rng.standard_normal())
            heapq.heappush(self._held, (arrival + delay, self._n, item))
            self._n += 1
        out = []
        while self._held and self._held[0][0] <= now_s:
            out.append(heapq.heappop(self._held)[2])
        return out, lost


@dataclass(frozen=True)
class FusedNeighbour:
    car_id: int
    mean: np.ndarray
    """[s, d, e_psi, v, r] carried to the receiver's time."""
    cov: np.ndarray
    age_s: float
    accel_along_mps2: float
    target_speed_mps: float


def fuse_neighbour(msg: belief_codec.Belief, now_s: float, lap_m: float | None = None,
                   noise: estimation.NoiseModel = estimation.NOISE) -> FusedNeighbour:
    """A neighbour's belief carried to now_s: mean by its intended acceleration over the message age,
    covariance inflated by the process noise over the age (as the trainer's neighbour view)."""
    age = max(0.0, now_s - msg.stamp_s)
    mean = np.asarray(estimation.age_compensate(np.asarray(msg.mean, float), age, msg.accel_along_mps2))
    cov = np.asarray(msg.cov, float) + estimation.age_inflation(age, noise)
    if lap_m is not None:
        mean[0] = mean[0] % lap_m
    return FusedNeighbour(msg.car_id, mean, cov, age, msg.accel_along_mps2, msg.target_speed_mps)


def zenoh_config(listen: list[str], connect: list[str], multicast: bool) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    conf.insert_json5("scouting/delay", "0")
    return conf


class PeerLink:
    """The car's Zenoh session: publish belief and status, receive the fleet's beliefs into a ring buffer."""

    def __init__(self, fleet: str, car_id: int, listen: list[str], connect: list[str], multicast: bool = False,
                 buffer_size: int = 256) -> None:
        import zenoh

        self.fleet = fleet
        self.car_id = car_id
        self._ring: collections.deque = collections.deque(maxlen=buffer_size)
        self.overflow = 0
        self.session = zenoh.open(zenoh_config(listen, connect, multicast))
        self._belief_pub = self.session.declare_publisher(topics.BELIEF.key(fleet, car_id))
        self._status_pub = self.session.declare_publisher(topics.STATUS.key(fleet, car_id))
        self._sub = self.session.declare_subscriber(topics.BELIEF.subscription(fleet), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        if len(self._ring) == self._ring.maxlen:
            self.overflow += 1
        self._ring.append((str(sample.key_expr), sample.payload.to_bytes()))

    def take(self) -> list[tuple[str, bytes]]:
        """Everything received since the last call (`overflow` counts what the full ring pushed out)."""
        out = []
        while self._ring:
            out.append(self._ring.popleft())
        return out

    def publish_belief(self, payload: bytes) -> None:
        self._belief_pub.put(payload)

    def publish_status(self, payload: bytes) -> None:
        """The runtime's JSON status (shared.topics.STATUS)."""
        self._status_pub.put(payload)

    def close(self) -> None:
        for entity in (self._sub, self._belief_pub, self._status_pub):
            entity.undeclare()
        self.session.close()

"""Belief exchange with the fleet over Zenoh, and what the car makes of its neighbours' beliefs.

- `PeerLink` owns the one Zenoh session (peer mode, explicit endpoints, multicast off by default):
  it publishes the car's belief and status and hands every received belief to a ring buffer (the
  callback only appends: a slow callback would make Zenoh drop samples).
- `PeerTable` is pure: `accept` validates one message and counts drops per reason; `health` is the
  per-peer view. In order: the key (ASCII decimal id within the roster's range), our own key (ignored),
  the payload (`shared.belief.decode`), unsigned, signer not in the roster, signer not the key's car,
  payload car id not the key's car, over this tick's budget of signature checks ("flood"), bad signature,
  then on the signed values: stale or future stamp
  (freshness window), replayed (per signer: boot epoch + sequence number; a new epoch with a later stamp
  is a restarted car), other path. Nothing is stored before the signature has been verified, so a forger
  cannot poison the replay state. Nothing raises out of it: an exception is counted ("error") and
  logged once per kind (`ErrorLog`), and so is one in the Zenoh callback.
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
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marlcc.shared import belief as belief_codec
from marlcc.shared import estimation, topics
from marlcc.vehicle.keys import Roster

log = logging.getLogger("marlcc.vehicle.peers")
DROP_REASONS = ("bad_key", "malformed", "unsigned", "unknown_key", "wrong_key", "forged", "flood", "bad_signature",
                "stale", "future", "replayed", "other_path", "overflow", "oversize", "burst", "injected_loss", "error")
MAX_PER_KEY = 16
"""Default of config peers.max_messages_per_key: messages one key expression may deliver between two takes (a
peer sends one a tick); more are dropped in the callback without a copy ("burst"), so a flood on a few keys cannot
fill the ring and cost a decode each."""
MAX_MESSAGE_BYTES = 65536
"""The receive callback drops a bigger sample without copying it (a belief is 182 bytes, a status a few kB).
Zenoh's own transport.link.rx.max_message_size did not stop a 1 MB put on loopback (eclipse-zenoh 1.10)."""
FUTURE_TOLERANCE_S = 0.2
"""A stamp this far ahead of the receiver's clock means unsynchronised clocks or a forged stamp."""
RATE_WINDOW_S = 2.0


class ErrorLog:
    """Exceptions caught on the receive path, counted per kind ("where:ExceptionType"); each kind logged once."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def record(self, where: str, exc: BaseException) -> None:
        kind = f"{where}:{type(exc).__name__}"
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self.counts[kind] == 1:
            log.error("receive path: %s raised %s: %s (counted; logged once per kind)", where, type(exc).__name__, exc)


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
    """Verified latest belief of every peer; drop counters by reason.

    own_id None (the fleet monitor) ignores no key; path_id None accepts every path."""

    def __init__(self, fleet: str, own_id: int | None, path_id: int | None, stale_after_s: float,
                 alive_after_s: float, roster: Roster, max_verifications_per_tick: int | None = None) -> None:
        self.fleet = fleet
        self.own_id = own_id
        self.path_id = path_id
        self.stale_after_s = stale_after_s
        self.alive_after_s = alive_after_s
        self.roster = roster
        self.max_verifications = max_verifications_per_tick
        """Signature checks allowed between two `new_tick` calls (None: no limit, the fleet monitor)."""
        self._verifications = 0
        self.peers: dict[int, PeerState] = {}
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.errors = ErrorLog()
        self.accepted = 0
        self.restarts = 0
        """Peers that came back with a new boot epoch."""

    def drop(self, reason: str, count: int = 1) -> str:
        self.drops[reason] += count
        return reason

    def count_link_drops(self, link: PeerLink) -> None:
        """Take over what the link's callback dropped (ring overflow, oversize samples) since the last call."""
        for reason in ("overflow", "oversize", "burst"):
            new = getattr(link, reason) - self.drops[reason]
            if new > 0:
                self.drop(reason, new)

    def new_tick(self) -> None:
        """A new control period: the signature-check budget starts again."""
        self._verifications = 0

    def ingest(self, key: str, payload: bytes, now_s: float) -> str | None:
        """Validate one message received at wall time now_s; None if accepted, else the drop reason."""
        result = self.accept(key, payload, now_s)
        return None if isinstance(result, belief_codec.Belief) else result

    def accept(self, key: str, payload: bytes, now_s: float) -> belief_codec.Belief | str:
        """The accepted belief, or the drop reason ("own" for our own publication: not a drop). Never raises."""
        try:
            return self._accept(key, payload, now_s)
        except Exception as exc:  # a bug here must cost one message, not the car
            self.errors.record("ingest", exc)
            return self.drop("error")

    def _accept(self, key: str, payload: bytes, now_s: float) -> belief_codec.Belief | str:
        key_id = topics.BELIEF.car_id(key, self.fleet, self.roster.max_id)
        if key_id is None:
            return self.drop("bad_key")
        if key_id == self.own_id:
            return "own"  # our own publication looped back (or someone else's on our key): never used
        msg = belief_codec.decode(payload)
        if isinstance(msg, belief_codec.DecodeError):
            return self.drop("malformed")
        if msg.signature is None:
            return self.drop("unsigned")
        if msg.signer_id not in self.roster:
            return self.drop("unknown_key")
        if msg.signer_id != key_id:
            return self.drop("wrong_key")  # a fleet member's key on another car's key expression
        if msg.car_id != key_id:
            return self.drop("forged")
        if self.max_verifications is not None and self._verifications >= self.max_verifications:
            return self.drop("flood")  # this tick's budget of signature checks is spent
        self._verifications += 1
        if not self.roster.verify(msg):
            return self.drop("bad_signature")
        # From here on the epoch, sequence number and stamp are the signer's own.
        age = now_s - msg.stamp_s
        if age > self.stale_after_s:
            return self.drop("stale")
        if age < -FUTURE_TOLERANCE_S:
            return self.drop("future")
        state = self.peers.get(key_id)
        restarted = False
        if state is not None:
            last = state.latest
            if msg.epoch == last.epoch:
                if msg.seq <= last.seq:
                    return self.drop("replayed")
            elif msg.stamp_s <= last.stamp_s:
                return self.drop("replayed")  # an older boot's message, replayed or late
            else:
                restarted = True
        if self.path_id is not None and msg.path_id != self.path_id:
            return self.drop("other_path")
        self.restarts += restarted
        if state is None:
            state = self.peers[key_id] = PeerState(msg, now_s)
        state.latest, state.last_rx_s = msg, now_s
        state.arrivals.append(now_s)
        state.accepted += 1
        self.accepted += 1
        return msg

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


@dataclass(frozen=True)
class TransportSecurity:
    """Zenoh mTLS (config zenoh.tls_*), and the access-control rules when zenoh.access_control is on."""

    root_ca: str
    certificate: str
    private_key: str
    access_control: dict[str, Any] | None = None


MONITOR_COMMON_NAME = "monitor"


def common_name(car_id: int) -> str:
    """The common name of car `car_id`'s TLS certificate: what access control knows it by."""
    return f"car{car_id}"


def access_control_rules(fleet: str, car_ids: list[int]) -> dict[str, Any]:
    """Zenoh access control (deny by default): each fleet member may declare subscribers on the fleet's keys and
    receive its puts; car j (certificate common name car<j>) may put only under marlcc/<fleet>/car/<j>/."""
    everything = [f"marlcc/{fleet}/**"]
    rules = [{"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress", "egress"],
              "permission": "allow", "key_exprs": everything},
             {"id": "receive", "messages": ["put"], "flows": ["egress"], "permission": "allow",
              "key_exprs": everything}]
    subjects = [{"id": MONITOR_COMMON_NAME, "cert_common_names": [MONITOR_COMMON_NAME]}]
    policies = [{"rules": ["subscribe", "receive"], "subjects": [MONITOR_COMMON_NAME]}]
    for car_id in car_ids:
        name = common_name(car_id)
        rules.append({"id": f"{name}-publishes", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"marlcc/{fleet}/car/{car_id}/**"]})
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"rules": ["subscribe", "receive", f"{name}-publishes"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def zenoh_config(listen: list[str], connect: list[str], multicast: bool,
                 transport: TransportSecurity | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    conf.insert_json5("scouting/delay", "0")
    if transport is not None:
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": transport.root_ca, "enable_mtls": True,
            "listen_certificate": transport.certificate, "listen_private_key": transport.private_key,
            "connect_certificate": transport.certificate, "connect_private_key": transport.private_key,
            "verify_name_on_connect": False,  # peers are named by their certificates' common names, not hosts
        }))
        if transport.access_control is not None:
            conf.insert_json5("access_control", json.dumps(transport.access_control))
    return conf


def transport_security(zenoh_section: Any, fleet: str, car_ids: list[int]) -> TransportSecurity | None:
    """The TransportSecurity a car's [zenoh] section asks for (None: plain TCP)."""
    z = zenoh_section
    if not z.tls_root_ca:
        return None
    acl = access_control_rules(fleet, car_ids) if z.access_control else None
    return TransportSecurity(z.tls_root_ca, z.tls_certificate, z.tls_private_key, acl)


class PeerLink:
    """The car's Zenoh session: publish belief and status, receive the fleet's beliefs into a ring buffer."""

    def __init__(self, fleet: str, car_id: int, listen: list[str], connect: list[str], multicast: bool = False,
                 buffer_size: int = 256, errors: ErrorLog | None = None,
                 transport: TransportSecurity | None = None, max_per_key: int = MAX_PER_KEY) -> None:
        import zenoh

        self.fleet = fleet
        self.car_id = car_id
        self._ring: collections.deque = collections.deque(maxlen=buffer_size)
        self.overflow = 0
        self.oversize = 0
        """Samples bigger than MAX_MESSAGE_BYTES, dropped in the callback."""
        self.burst = 0
        """Samples beyond MAX_PER_KEY on one key since the last take, dropped in the callback."""
        self._per_key: dict[str, int] = {}
        self._max_per_key = max_per_key
        self.errors = errors or ErrorLog()
        self.session = zenoh.open(zenoh_config(listen, connect, multicast, transport))
        self._belief_pub = self.session.declare_publisher(topics.BELIEF.key(fleet, car_id))
        self._status_pub = self.session.declare_publisher(topics.STATUS.key(fleet, car_id))
        self._sub = self.session.declare_subscriber(topics.BELIEF.subscription(fleet), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            if len(sample.payload) > MAX_MESSAGE_BYTES:
                self.oversize += 1
                return
            key = str(sample.key_expr)
            seen = self._per_key.get(key, 0)
            if seen >= self._max_per_key or (not seen and len(self._per_key) >= self._ring.maxlen):
                self.burst += 1
                return
            self._per_key[key] = seen + 1
            item = (key, sample.payload.to_bytes())
            if len(self._ring) == self._ring.maxlen:
                self.overflow += 1
            self._ring.append(item)
        except Exception as exc:  # never into Zenoh's thread: count, log once per kind
            self.errors.record("callback", exc)

    def take(self) -> list[tuple[str, bytes]]:
        """Everything received since the last call (`overflow` counts what the full ring pushed out)."""
        out = []
        self._per_key = {}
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

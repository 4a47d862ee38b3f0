"""Peer messages: validation and drop counting, injected link faults, age compensation and fusion, Zenoh loopback.
(Signatures, keys and hostile peers: tests/test_security.py.)"""

import dataclasses
import time

import keyring
import numpy as np
import pytest

from marlcc.shared import belief, topics
from marlcc.vehicle.peers import LinkEmulator, PeerLink, PeerTable, fuse_neighbour

FLEET = "t"
NOW = 1000.0


def message(car_id=2, seq=1, stamp=NOW - 0.05, path_id=0, mean=(1.0, 0.0, 0.0, 0.8, 0.0), accel=0.0) -> belief.Belief:
    return belief.Belief(car_id=car_id, seq=seq, stamp_s=stamp, mean=np.array(mean), cov=np.eye(5) * 1e-3,
                         path_id=path_id, accel_along_mps2=accel, target_speed_mps=0.8)


def key(car_id: int) -> str:
    return topics.BELIEF.key(FLEET, car_id)


def table() -> PeerTable:
    return PeerTable(FLEET, own_id=1, path_id=0, stale_after_s=0.5, alive_after_s=1.0, roster=keyring.roster(FLEET))


def signed(msg: belief.Belief) -> bytes:
    return keyring.signed(msg, FLEET)


def test_valid_message_is_accepted_and_shown_in_health():
    t = table()
    assert t.ingest(key(2), signed(message()), NOW) is None
    assert t.ingest(key(2), signed(message(seq=2, stamp=NOW)), NOW + 0.05) is None
    (h,) = t.health(NOW + 0.1)
    assert h.car_id == 2 and h.alive and h.accepted == 2 and h.age_s == pytest.approx(0.1)
    assert h.rate_hz == pytest.approx(2 / 2.0)
    assert not t.health(NOW + 5.0)[0].alive
    assert [m.car_id for m in t.fresh(NOW + 0.1)] == [2] and t.fresh(NOW + 5.0) == []


@pytest.mark.parametrize(
    "what, key_expr, payload, reason",
    [
        ("malformed: truncated", key(2), signed(message())[:50], "malformed"),
        ("malformed: garbage", key(2), b"\x00" * belief.SIZE, "malformed"),
        ("forged: car 3 on car 2's key, signed by car 2", key(2),
         signed(dataclasses.replace(message(car_id=3), signer_id=2)), "forged"),
        ("stale", key(2), signed(message(stamp=NOW - 2.0)), "stale"),
        ("future stamp", key(2), signed(message(stamp=NOW + 5.0)), "future"),
        ("other fleet / topic", "marlcc/other/car/2/belief", signed(message()), "bad_key"),
        ("other path", key(2), signed(message(path_id=1)), "other_path"),
    ],
)
def test_bad_messages_are_dropped_and_counted(what, key_expr, payload, reason):
    t = table()
    assert t.ingest(key_expr, payload, NOW) == reason, what
    assert t.drops[reason] == 1 and sum(t.drops.values()) == 1
    assert t.peers == {} and t.accepted == 0


def test_replayed_sequence_is_dropped():
    t = table()
    assert t.ingest(key(2), signed(message(seq=5)), NOW) is None
    assert t.ingest(key(2), signed(message(seq=5)), NOW) == "replayed"
    assert t.ingest(key(2), signed(message(seq=4, stamp=NOW)), NOW) == "replayed"
    assert t.drops["replayed"] == 2 and t.peers[2].latest.seq == 5


def test_a_restarted_peer_is_accepted_again():
    t = table()
    assert t.ingest(key(2), signed(message(seq=500, stamp=NOW)), NOW) is None
    later = NOW + 3.0  # it rebooted: a new boot epoch, sequence from 1, fresh stamps
    assert t.ingest(key(2), signed(dataclasses.replace(message(seq=1, stamp=later), epoch=7)), later) is None
    assert t.restarts == 1 and t.peers[2].latest.seq == 1 and t.drops["replayed"] == 0


def test_own_messages_are_ignored_whoever_sends_them():
    t = table()
    assert t.ingest(key(1), signed(message(car_id=1)), NOW) == "own"
    assert t.ingest(key(1), signed(message(car_id=4)), NOW) == "own"
    assert sum(t.drops.values()) == 0 and t.peers == {}


def test_link_emulator_off_passes_everything_at_once():
    em = LinkEmulator(0.0, 0.0, 0.0, 0)
    assert em.pass_through([(0.0, "a"), (0.0, "b")], 0.0) == (["a", "b"], 0)


def test_link_emulator_delays_and_drops_deterministically():
    items = [(0.0, i) for i in range(1000)]
    em = LinkEmulator(0.05, 0.01, 0.2, seed=3)
    out, lost = em.pass_through(items, 0.0)
    assert out == [] and 150 < lost < 250  # 20 % loss
    early, _ = em.pass_through([], 0.04)
    late, _ = em.pass_through([], 1.0)
    assert len(early) + len(late) == 1000 - lost and len(early) < 0.2 * len(late)
    em2 = LinkEmulator(0.05, 0.01, 0.2, seed=3)
    assert em2.pass_through(items, 0.0)[1] == lost


def test_age_compensation_moves_the_mean_and_inflates_the_covariance():
    m = message(stamp=NOW - 0.2, accel=0.5)
    f = fuse_neighbour(m, NOW)
    assert f.age_s == pytest.approx(0.2)
    assert f.mean[0] == pytest.approx(1.0 + 0.8 * 0.2 + 0.5 * 0.5 * 0.04)
    assert f.mean[3] == pytest.approx(0.8 + 0.5 * 0.2)
    assert np.all(np.diag(f.cov) > np.diag(m.cov))


def test_age_compensation_wraps_the_lap():
    m = message(stamp=NOW - 0.25, mean=(15.9, 0.0, 0.0, 0.8, 0.0))
    f = fuse_neighbour(m, NOW, lap_m=16.0)
    assert f.mean[0] == pytest.approx(0.1)


def test_two_peers_exchange_beliefs_over_loopback_zenoh():
    a = PeerLink(FLEET, 1, listen=["tcp/127.0.0.1:27461"], connect=[])
    b = PeerLink(FLEET, 2, listen=["tcp/127.0.0.1:27462"], connect=["tcp/127.0.0.1:27461"])
    try:
        t = table()
        deadline = time.monotonic() + 5.0
        seq = 0
        while t.accepted < 3 and time.monotonic() < deadline:
            seq += 1
            b.publish_belief(signed(message(seq=seq, stamp=time.time())))
            for k, payload in a.take():
                t.ingest(k, payload, time.time())
            time.sleep(0.02)
        assert t.accepted >= 3 and t.peers[2].latest.car_id == 2
        assert sum(t.drops.values()) == 0
    finally:
        a.close()
        b.close()

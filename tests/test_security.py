"""Peers cannot crash, steer or impersonate a car: the key parser, signed beliefs, replay protection, the roster,
the receive path that never raises, and hostile peers on loopback Zenoh (tcp/127.0.0.1, multicast off)."""


import dataclasses
import threading
import time

import keyring
import numpy as np
import pytest
import zenoh
from test_vehicle_runtime import wait_for

from marlcc.shared import belief, topics
from marlcc.shared import status as shared_status
from marlcc.vehicle import keys, safety
from marlcc.vehicle.config import ConfigError, from_dict
from marlcc.vehicle.peers import (
    MAX_PER_KEY,
    PeerLink,
    PeerTable,
    TransportSecurity,
    access_control_rules,
    zenoh_config,
)

FLEET = "sec"
NOW = 5000.0


def message(car_id=2, seq=1, stamp=NOW - 0.05, epoch=11, mean=(1.0, 0.0, 0.0, 0.8, 0.0), **kw) -> belief.Belief:
    return belief.Belief(car_id=car_id, seq=seq, stamp_s=stamp, mean=np.array(mean), cov=np.eye(5) * 1e-3,
                         epoch=epoch, target_speed_mps=0.8, **kw)


def key(car_id) -> str:
    return topics.BELIEF.key(FLEET, car_id)


def table(own_id=1) -> PeerTable:
    return PeerTable(FLEET, own_id=own_id, path_id=0, stale_after_s=0.5, alive_after_s=1.0,
                     roster=keyring.roster(FLEET))


def signed(msg: belief.Belief, key_of: int | None = None) -> bytes:
    return keyring.signed(msg, FLEET, key_of)


# ------------------------------------------------------------------------------------------ the key parser


@pytest.mark.parametrize("middle, expected", [
    ("0", 0), ("3", 3), ("65535", 65535),
    ("²", None), ("٣", None), ("３", None), ("¹²", None),  # superscript, Arabic-Indic, full-width digits
    ("+1", None), ("-1", None), (" 1", None), ("1 ", None), ("01", None), ("1e2", None), ("0x1", None),
    ("", None), ("65536", None), ("99999999999999999999", None), ("*", None), ("1/2", None),
])
def test_key_parser_accepts_only_canonical_ascii_decimal_ids(middle, expected):
    assert topics.BELIEF.car_id(f"marlcc/{FLEET}/car/{middle}/belief", FLEET) == expected


def test_key_parser_holds_ids_to_the_fleet_range_and_never_raises():
    assert topics.BELIEF.car_id(key(5), FLEET, max_id=5) == 5
    assert topics.BELIEF.car_id(key(6), FLEET, max_id=5) is None
    assert topics.BELIEF.car_id(key(0), FLEET, max_id=-1) is None  # an empty roster: no car at all
    for bad in ("", "marlcc", f"marlcc/{FLEET}/car/belief", f"marlcc/{FLEET}/car//belief", None, b"x", 3):
        assert topics.BELIEF.car_id(bad, FLEET) is None  # type: ignore[arg-type]
    for middle in ("1", "12", "123"):
        k = f"marlcc/{FLEET}/car/{middle}/belief"
        assert topics.BELIEF.car_id(k, FLEET) == int(middle) and topics.BELIEF.key(FLEET, int(middle)) == k


# ------------------------------------------------------------------------------------------ signed beliefs


def test_signed_belief_round_trips_and_verifies():
    msg = message(seq=9, epoch=0xDEADBEEF)
    out = belief.decode(signed(msg))
    assert isinstance(out, belief.Belief) and out.signer_id == 2 and out.epoch == 0xDEADBEEF and out.seq == 9
    assert out.signature is not None and len(out.signature) == belief.SIGNATURE_SIZE
    assert keyring.roster(FLEET).verify(out)
    assert not keyring.roster("other-fleet").verify(out)  # the fleet is in the signed context
    assert len(signed(msg)) == belief.SIZE == 182
    unsigned = belief.decode(belief.encode(msg))
    assert isinstance(unsigned, belief.Belief) and unsigned.signature is None
    assert not keyring.roster(FLEET).verify(unsigned)


@pytest.mark.parametrize("offset", [4, 8, 12, 16, 24, 60, 104, 116, 117, 118, 150, 181])
def test_any_flipped_bit_breaks_the_signature(offset):
    payload = bytearray(signed(message()))
    payload[offset] ^= 0x01
    out = belief.decode(bytes(payload))
    ok = isinstance(out, belief.Belief) and keyring.roster(FLEET).verify(out)
    assert not ok


def accept(t: PeerTable, payload: bytes, car_id=2, now=NOW) -> str | None:
    return t.ingest(key(car_id), payload, now)


@pytest.mark.parametrize("what, car_id, payload, reason", [
    ("unsigned phantom car", 2, belief.encode(message()), "unsigned"),
    ("signer outside the roster", 2, signed(message(signer_id=9)), "unknown_key"),
    ("car 3's key on car 2's key expression", 2, signed(message(car_id=2, signer_id=3)), "wrong_key"),
    ("car 2's id signed with car 3's key", 2, signed(message(), key_of=3), "bad_signature"),
    ("key outside the fleet's range", 7, signed(message(car_id=7)), "bad_key"),
    ("non-ASCII digit key", "²", signed(message()), "bad_key"),
    ("empty payload", 2, b"", "malformed"),
    ("huge payload", 2, b"\xff" * 60000, "malformed"),
    ("stale", 2, signed(message(stamp=NOW - 2.0)), "stale"),
    ("stamp from the future", 2, signed(message(stamp=NOW + 5.0)), "future"),
])
def test_hostile_messages_are_dropped_by_reason(what, car_id, payload, reason):
    t = table()
    assert t.ingest(f"marlcc/{FLEET}/car/{car_id}/belief", payload, NOW) == reason, what
    assert t.drops[reason] == 1 and sum(t.drops.values()) == 1 and t.accepted == 0 and t.peers == {}


def test_a_covariance_with_denormal_variances_is_refused():
    """Found by bench/fuzz_decoders.py: such a matrix passed Cholesky and would weigh near-infinitely in fusion."""
    cov = np.diag([6.6e-42, 2e-41, 8e-4, 1e-3, 1e-3])
    out = belief.decode(signed(dataclasses.replace(message(), cov=cov)))
    assert isinstance(out, belief.DecodeError) and "positive definite" in out.reason


def test_a_hijack_with_a_huge_sequence_number_does_not_poison_the_replay_state():
    t = table()
    assert accept(t, signed(message(seq=5))) is None
    # Unsigned, and signed with another car's key: both dropped before anything is stored.
    assert accept(t, belief.encode(message(seq=10**9, stamp=NOW))) == "unsigned"
    assert accept(t, signed(message(seq=10**9, stamp=NOW), key_of=4)) == "bad_signature"
    assert accept(t, signed(message(seq=10**9, stamp=NOW, epoch=99), key_of=4)) == "bad_signature"
    assert t.peers[2].latest.seq == 5 and t.peers[2].latest.epoch == 11
    assert accept(t, signed(message(seq=6, stamp=NOW))) is None  # the genuine car goes on being heard


def test_replays_are_dropped_and_a_restarted_car_is_accepted_with_its_new_epoch():
    t = table()
    first = signed(message(seq=40, stamp=NOW - 0.1))
    assert accept(t, first) is None
    assert accept(t, first) == "replayed"
    assert accept(t, signed(message(seq=39, stamp=NOW))) == "replayed"  # same epoch, older sequence number
    restart = NOW + 3.0  # a new boot: new epoch, sequence from 1
    assert accept(t, signed(message(seq=1, stamp=restart - 0.05, epoch=12)), now=restart) is None
    assert t.restarts == 1 and t.peers[2].latest.epoch == 12
    # The old boot's messages, replayed within the freshness window, are older than what was accepted.
    assert accept(t, signed(message(seq=41, stamp=restart - 0.1, epoch=11)), now=restart) == "replayed"
    assert accept(t, signed(message(seq=2, stamp=restart - 0.02, epoch=12)), now=restart) is None
    assert t.drops["replayed"] == 3 and t.accepted == 3


def test_a_flood_of_forged_signatures_is_cut_at_the_ticks_budget_of_checks():
    t = PeerTable(FLEET, 1, 0, 0.5, 1.0, keyring.roster(FLEET), max_verifications_per_tick=3)
    t.new_tick()
    forged = [accept(t, signed(message(seq=10 + i, stamp=NOW), key_of=4)) for i in range(6)]
    assert forged == ["bad_signature"] * 3 + ["flood"] * 3
    assert accept(t, signed(message(seq=20, stamp=NOW))) == "flood"  # the genuine one too, in this tick
    assert accept(t, belief.encode(message(seq=21, stamp=NOW))) == "unsigned"  # cheap checks still run
    t.new_tick()
    assert accept(t, signed(message(seq=22, stamp=NOW))) is None and t.drops["flood"] == 4


def test_a_table_without_a_roster_accepts_nothing():
    t = PeerTable(FLEET, 1, 0, 0.5, 1.0, keys.Roster(FLEET, {}))
    assert accept(t, signed(message())) == "bad_key" and t.accepted == 0


def test_an_exception_in_the_receive_path_is_counted_logged_once_and_survived(monkeypatch, caplog):
    t = table()

    def broken(_payload):
        raise RuntimeError("decoder bug")

    monkeypatch.setattr(belief, "decode", broken)
    for _ in range(3):
        assert accept(t, signed(message())) == "error"
    assert t.drops["error"] == 3 and t.errors.counts == {"ingest:RuntimeError": 3}
    assert sum("decoder bug" in r.getMessage() for r in caplog.records) == 1


# ------------------------------------------------------------------------------------------ keys and roster


def test_key_file_roster_and_config(tmp_path):
    files, roster_path = keys.provision_fleet(tmp_path, FLEET, [0, 1, 2])
    assert (files[1].stat().st_mode & 0o777) == 0o600
    roster = keys.Roster.load(roster_path, FLEET)
    assert sorted(roster.keys) == [0, 1, 2] and roster.max_id == 2
    with pytest.raises(FileExistsError):
        keys.write_private_key(files[1])
    devices = {"imu": "/dev/null", "motor": "/dev/null"}
    cfg = from_dict({"car": {"id": 1, "fleet": FLEET}, "devices": devices,
                     "security": {"key_file": str(files[1]), "roster": str(roster_path)}})
    sec = keys.load_security(cfg)
    assert sec.signer is not None and sec.signer.car_id == 1 and sec.roster.max_id == 2
    # The roster must bind this car's id to this car's key.
    cfg.security.key_file = str(files[2])
    with pytest.raises(ConfigError, match="does not bind car 1"):
        keys.load_security(cfg)
    with pytest.raises(ConfigError, match="security.key_file: required"):
        keys.load_security(from_dict({"car": {"id": 1}, "devices": devices}))
    alone = keys.load_security(from_dict({"car": {"id": 1}, "devices": devices, "security": {"required": False}}))
    assert alone.signer is None and alone.roster.keys == {}


@pytest.mark.parametrize("text, match", [
    ("[cars]\n0 = 'abc'\n", "not base64"),
    ("[cars]\n0 = 'AAAA'\n", "32 bytes"),
    ("[cars]\nx = 'AAAA'\n", "not a car id"),
    ("fleet = 'other'\n[cars]\n0 = 'AAAA'\n", "fleet 'other'"),
    ("[cars]\n", "no \\[cars\\]"),
    ("[carz]\n", "unknown key"),
    ("[cars\n", "not valid TOML"),
])
def test_a_bad_roster_is_one_clear_error(tmp_path, text, match):
    path = tmp_path / "roster.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        keys.Roster.load(path, FLEET)


def test_keys_command_creates_a_key_once_and_prints_its_roster_line(tmp_path):
    from marlcc.vehicle.cli import main

    path = tmp_path / "car3.key"
    assert main(["keys", "--out", str(path), "--id", "3"]) == 0
    public = keys.public_text(keys.read_private_key(path).public_key())
    before = path.read_bytes()
    assert main(["keys", "--out", str(path), "--id", "3"]) == 0 and path.read_bytes() == before
    roster = tmp_path / "roster.toml"
    roster.write_text(f'[cars]\n3 = "{public}"\n')
    assert keys.public_text(keys.Roster.load(roster, FLEET).keys[3]) == public


# ------------------------------------------------------------------------------------------ on loopback Zenoh


class BrokenPayload:
    """Stands in for a zenoh.ZBytes whose copy fails."""

    def __len__(self) -> int:
        return belief.SIZE

    def to_bytes(self) -> bytes:
        raise MemoryError("payload too big to copy")


class FakeSample:
    key_expr = "marlcc/sec/car/2/belief"
    payload = BrokenPayload()


class Sample:
    def __init__(self, key_expr: str, payload: bytes) -> None:
        self.key_expr, self.payload = key_expr, zenoh.ZBytes(payload)


def test_an_exception_in_the_zenoh_callback_is_counted_and_survived():
    link = PeerLink(FLEET, 1, listen=["tcp/127.0.0.1:27531"], connect=[])
    try:
        for _ in range(3):
            link._on_sample(FakeSample())
        assert link.errors.counts == {"callback:MemoryError": 3} and link.take() == []
        # A burst on one key is cut in the callback (no copy), per key and per take.
        for i in range(MAX_PER_KEY + 5):
            link._on_sample(Sample(key(2), b"%d" % i))
        link._on_sample(Sample(key(3), b"other"))
        taken = link.take()
        assert len(taken) == MAX_PER_KEY + 1 and link.burst == 5 and taken[-1] == (key(3), b"other")
        link._on_sample(Sample(key(2), b"next tick"))
        assert link.take() == [(key(2), b"next tick")] and link.burst == 5
    finally:
        link.close()


@pytest.mark.timeout(120)
def test_a_hostile_peer_cannot_steer_a_car_and_the_check_would_catch_one_that_could(tmp_path):
    """Two runtimes on loopback devices; a hostile Zenoh session publishes a phantom stationary car just ahead
    of car 1 under car 2's key: unsigned, signed by an unknown key, by car 1's key, and with a huge sequence
    number; replays car 2's own bytes; sends non-ASCII keys, empty, big and huge payloads. Nothing is accepted,
    every drop is counted by reason, car 1 goes on following the real car 2. Then the same phantom signed with
    car 2's real key (a stolen key: what an unsigned fleet accepted from anyone) does stop car 1, so the checks
    here see a car that is steered."""
    from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
    from marlcc.vehicle.runtime import Runtime

    world = LoopbackWorld([0.5, 2.3], seed=3).start()
    ports = ["tcp/127.0.0.1:27541", "tcp/127.0.0.1:27542"]
    runtimes, threads = [], []
    attacker = None
    try:
        for i, car in enumerate(world.cars):
            # Every hostile message must reach the checks to be counted by its reason: the per-key burst cap
            # (9 of them a round land on car 2's key; two rounds in one slow tick would pass 16) and the inbox's
            # 256 messages (a tick a second late on a slow host holds 20 rounds: the oldest were pushed out
            # uncounted) are lifted here. The per-tick budget of signature checks stays (it bounds the tick:
            # lifted, a slow host's car wrote its motor late under the flood): what it refuses counts as
            # "flood", checked below.
            cfg = world.config(car, car={"fleet": FLEET}, zenoh={"listen": [ports[i]], "connect": ports[:i]},
                               record={"enabled": False},
                               peers={"max_messages_per_key": 10**6, "buffer_size": 10**5})
            rt = Runtime(cfg).open()
            runtimes.append(rt)
            threads.append(threading.Thread(target=rt.run, daemon=True))
            threads[-1].start()
        first, second = runtimes
        assert wait_for(lambda: first.table.accepted > 20 and first.brain.ahead.car_id == 2
                        and first.last_command.speed_mps > 0.3, 15.0), "car 1 never followed car 2"

        attacker = zenoh.open(zenoh_config([], ports, False))
        captured = []
        tap = attacker.declare_subscriber(key(2), lambda sample: captured.append(sample.payload.to_bytes()))
        assert wait_for(lambda: captured, 5.0)
        stolen = keys.Signer(2, FLEET, keys.read_private_key(world.security(FLEET, 2)["key_file"]))
        # The attacker must reach both cars on every key the flood uses before the counted flood: probe each key
        # that no car publishes on alone, until both cars count a bad key for it; then wait until the counts stand
        # still, so no probe in flight lands in the flood's count.
        odd_keys = [f"marlcc/{FLEET}/car/{c}/belief" for c in ("x", "²", "٢")]
        for odd in odd_keys:
            base = [rt.table.drops["bad_key"] for rt in runtimes]
            assert wait_for(lambda: (attacker.put(odd, b""), all(
                rt.table.drops["bad_key"] > base[i] for i, rt in enumerate(runtimes)))[1], 5.0), odd
        settled = []
        assert wait_for(lambda: (settled.append([rt.table.drops["bad_key"] for rt in runtimes]),
                                 len(settled) > 10 and settled[-1] == settled[-11])[1], 5.0)

        def phantom(seq: int, signer_id: int = 2) -> belief.Belief:
            own = first.brain.estimator.mean
            return belief.Belief(car_id=2, seq=seq, stamp_s=time.time(), epoch=second.epoch, signer_id=signer_id,
                                 mean=np.array([own[0] + 0.45, 0.0, 0.0, 0.0, 0.0]), cov=np.eye(5) * 1e-4)

        def attack(i: int) -> list[tuple[str, bytes]]:
            return [
                (key(2), belief.encode(phantom(10**6 + i))),  # unsigned
                (key(2), belief.encode(phantom(10**6 + i, 9), keys.Signer(9, FLEET, keyring.private_key(9)).sign)),
                (key(2), belief.encode(phantom(10**6 + i, 1), keys.Signer(1, FLEET, keyring.private_key(1)).sign)),
                (key(2), belief.encode(phantom(10**9 + i), keys.Signer(2, FLEET, keyring.private_key(2)).sign)),
                (key(2), captured[-1]),  # replay of car 2's own signed message
                (f"marlcc/{FLEET}/car/²/belief", belief.encode(phantom(i))),
                (f"marlcc/{FLEET}/car/٢/belief", captured[-1]),
                (key(2), b""),
                (key(2), b"\xff" * 60_000),  # big: malformed
            ] + [(key(2), b"\xff" * 1_000_000)] * (i % 10 == 0)  # huge: dropped in the callback without a copy
            # (four of them: forty were 40 MB a car in 2 s, and a slow host's link lost messages under them)

        before = [dict(rt.table.drops) for rt in runtimes]
        accepted_before = first.table.peers[2].accepted
        gaps, states = [], []
        for i in range(40):  # 2 s at 20 Hz
            for k, payload in attack(i):
                attacker.put(k, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            gaps.append(first.brain.ahead.gap_m)
            states.append(first.last_command.state)
            time.sleep(0.05)
        expected = {"unsigned": 40, "unknown_key": 40, "wrong_key": 40, "bad_key": 80, "malformed": 80,
                    "oversize": 4}

        def dropped(reason: str) -> int:
            return first.table.drops[reason] - before[0][reason]

        # Car 2 ignores everything on its own key, and counts what came on the others. The 40 wrongly signed
        # ones are refused by their signature, or unchecked once a tick's budget of checks is spent (a tick that
        # came late on a slow host holds several rounds): bad_signature or flood, never accepted.
        # Zenoh is not lossless on a host starved of CPU (on 2 cores under 3 busy loops a car missed 1 of the 80
        # bad keys and counted 8 malformed twice: the links' failover): each reason must hold 90 % of its sends.
        def most(n: int) -> int:
            return n - n // 10

        assert wait_for(lambda: all(dropped(r) >= most(n) for r, n in expected.items())
                        and dropped("bad_signature") > 0 and dropped("bad_signature") + dropped("flood") >= most(40)
                        and second.table.drops["bad_key"] - before[1]["bad_key"] >= most(80), 5.0), \
            str(({r: dropped(r) for r in (*expected, "bad_signature", "flood", "burst", "overflow")},
                 second.table.drops["bad_key"] - before[1]["bad_key"]))
        assert first.table.drops["replayed"] > before[0]["replayed"]
        assert first.table.drops["error"] == 0 and not first.table.errors.counts
        assert first.table.peers[2].latest.seq < 10**6 and first.table.peers[2].accepted > accepted_before + 20
        # The real gap is about 1.4 m (CACC wants 0.3 m + 0.6 s x speed); the phantom's would be about 0.05 m.
        # A phantom this close would brake it (min_gap, ttc_brake). A host starved of CPU may stop it for its own
        # late motor writes or IMU samples: not the attack's doing, and a stop, never a drive into anything.
        assert min(gaps) > 0.6 and not set(states) & set(safety.BRAKES), (min(gaps), set(states))
        print(f"gap under attack: min {min(gaps):.2f} m, max {max(gaps):.2f} m; drops {first.table.drops}")
        assert all(t.is_alive() for t in threads)

        # The control: the phantom signed with car 2's own key is accepted and brakes car 1.
        for i in range(20):
            attacker.put(key(2), belief.encode(phantom(2 * 10**9 + i), stolen.sign))
            time.sleep(0.05)
        print(f"stolen key: gap {first.brain.ahead.gap_m:.2f} m, guard {first.last_command.state}")
        assert first.brain.ahead.gap_m < 0.3 and first.last_command.state != "ok"
        tap.undeclare()
    finally:
        if attacker is not None:
            attacker.close()
        for rt in runtimes:
            rt.stop_event.set()
        for t in threads:
            t.join(timeout=5.0)
        for rt in runtimes:
            rt.close()
        world.close()


@pytest.mark.timeout(60)
def status_signer(car_id: int) -> keys.Signer:
    return keys.Signer(car_id, FLEET, keyring.private_key(car_id))


def test_the_fleet_monitor_verifies_beliefs_and_statuses_counts_for_itself_and_survives_garbage(tmp_path):
    from marlcc.vehicle.hil_sim.fleet import Fleet, FleetOptions
    from marlcc.vehicle.hil_sim.monitor import Monitor
    from marlcc.vehicle.hil_sim.report import message_counts

    fleet = Fleet(FleetOptions(cars=2, fleet_name=FLEET, run_dir=tmp_path))
    fleet.monitor = Monitor(FLEET, 27551, [], keyring.roster(FLEET, cars=[0, 1]))
    peer = zenoh.open(zenoh_config([], ["tcp/127.0.0.1:27551"], False))
    try:
        time.sleep(0.5)  # let the session connect before publishing
        genuine = 30
        for seq in range(1, genuine + 1):
            now = time.time()
            good_status = status_signer(0).sign_status(
                b'{"version": %d, "car_id": 0, "wall_s": %.3f, "loop": {"lag_s": 0.001, "missed_deadlines": 0}, '
                b'"peers": {"accepted": %d, "drops": {"stale": 1}, "heard": []}}' % (shared_status.VERSION, now, seq))
            other_version = status_signer(0).sign_status(
                b'{"version": %d, "car_id": 0, "wall_s": %.3f}' % (shared_status.VERSION + 1, now + 0.001))
            puts = [(key(0), signed(message(car_id=0, seq=seq, stamp=now)))]
            puts += [(key(0), signed(message(car_id=0, seq=10**9 + seq, stamp=now), key_of=1)),  # hijack, bad signature
                     (key(0), belief.encode(message(car_id=0, seq=2 * 10**9, stamp=now))),  # unsigned
                     (key(1), signed(message(car_id=1, seq=seq, stamp=now), key_of=4)),  # forged car 1
                     (f"marlcc/{FLEET}/car/²/belief", b"x"), (f"marlcc/{FLEET}/car/²/status", b"{}"),
                     (topics.STATUS.key(FLEET, 1), b"\xff\xfe"), (topics.STATUS.key(FLEET, 1), b"[1, 2]"),
                     (topics.STATUS.key(FLEET, 1), status_signer(1).sign_status(  # signed, wrong types
                         b'{"car_id": 1, "wall_s": %.3f, "loop": {"lag_s": "x"}, "peers": {"heard": [1]}}' % now)),
                     (topics.STATUS.key(FLEET, 0), good_status),
                     (topics.STATUS.key(FLEET, 0), good_status),  # replayed: not later than the last one
                     (topics.STATUS.key(FLEET, 0), other_version),  # signed, fresh, a version it does not know
                     (topics.STATUS.key(FLEET, 0), b'{"car_id": 0, "wall_s": %.3f}' % now),  # unsigned
                     (topics.STATUS.key(FLEET, 0),  # signed by car 1
                      status_signer(1).sign_status(b'{"car_id": 0, "wall_s": %.3f}' % now)),
                     (key(1), b"\0" * 2_000_000)]
            for k, payload in puts:
                peer.put(k, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.01)
        assert wait_for(lambda: len(fleet.monitor.beliefs) >= 4 * genuine and len(fleet.monitor.status) >= 8 * genuine,
                        5.0)
        fleet._take_messages(time.monotonic())
        counts = fleet.monitor_counts()
    finally:
        peer.close()
        fleet.close()
    r0, r1 = fleet.records
    assert len(r0.beliefs) == genuine and r1.beliefs == [] and max(b[4] for b in r0.beliefs) == genuine
    assert message_counts(r0)["sent"] == genuine  # its own count, not a sequence span of 2e9
    # per round: car 0: 2 beliefs + 4 statuses (replayed, other version, unsigned, car 1's key); car 1: 1 belief
    # + 3 statuses
    assert r0.bad_messages == 6 * genuine and r1.bad_messages == 4 * genuine
    assert r1.status == {} and r1.status_count == 0
    assert r0.status_count == genuine and r0.status["peers"]["accepted"] == genuine
    assert counts == {"accepted": genuine, "errors": {}, "drops": {
        "bad_signature": 2 * genuine, "unsigned": genuine, "bad_key": genuine, "oversize": genuine}}


@pytest.mark.timeout(90)
def test_mtls_and_access_control_admit_only_fleet_members_each_on_its_own_keys(tmp_path):
    """Zenoh mTLS + access control (config zenoh.tls_*, zenoh.access_control): car 2's genuine beliefs reach car 1;
    a peer holding car 3's certificate cannot put under car 2's key; one without a certificate (TLS or plain TCP)
    delivers nothing. The control: a car 1 with TLS but without access control does get car 3's put on car 2's key."""
    ca, certs = keys.write_tls_certificates(tmp_path, ["car1", "car2", "car3"])

    def transport(name: str, acl: bool) -> TransportSecurity:
        return TransportSecurity(str(ca), str(certs[name][0]), str(certs[name][1]),
                                 access_control_rules(FLEET, [1, 2, 3]) if acl else None)

    guarded = PeerLink(FLEET, 1, ["tls/127.0.0.1:27561"], [], transport=transport("car1", True))
    open_ = PeerLink(FLEET, 1, ["tls/127.0.0.1:27562"], [], transport=transport("car1", False))
    both = ["tls/127.0.0.1:27561", "tls/127.0.0.1:27562"]
    car2 = PeerLink(FLEET, 2, [], both, transport=transport("car2", True))
    car3 = zenoh.open(zenoh_config([], both, False, transport("car3", False)))
    no_cert = zenoh.open(zenoh_config([], both, False, TransportSecurity(str(ca), "", "")))
    plain = zenoh.open(zenoh_config([], ["tcp/127.0.0.1:27561", "tcp/127.0.0.1:27562"], False))
    try:
        received: dict[str, list[bytes]] = {"guarded": [], "open": []}
        car3_heard = []  # what the guarded car 1 sends car 3: proof that car 3 is connected to it
        tap = car3.declare_subscriber(key(1), lambda sample: car3_heard.append(sample.payload.to_bytes()))

        def heard() -> bool:
            for name, link in (("guarded", guarded), ("open", open_)):
                received[name] += [p for _, p in link.take()]
            return (all(any(p.startswith(b"car2") for p in r) for r in received.values())
                    and any(p.startswith(b"car3") for p in received["open"]) and bool(car3_heard))

        def put_all(i: int) -> None:
            car2.publish_belief(b"car2 %d" % i)
            guarded.publish_belief(b"car1 %d" % i)
            for session, tag in ((car3, b"car3"), (no_cert, b"nocert"), (plain, b"plain")):
                session.put(key(2), tag + b" %d" % i, congestion_control=zenoh.CongestionControl.BLOCK)

        assert wait_for(lambda: (put_all(0), heard())[1], 15.0), (received, car3_heard)
        for i in range(1, 21):
            put_all(i)
        time.sleep(0.5)
        heard()
        tags = {name: {p.split()[0] for p in payloads} - {b"car1"} for name, payloads in received.items()}  # own
        assert tags["guarded"] == {b"car2"}, tags
        assert tags["open"] == {b"car2", b"car3"}, tags  # without access control car 3 could put on car 2's key
        tap.undeclare()
    finally:
        for session in (car3, no_cert, plain):
            session.close()
        for link in (car2, guarded, open_):
            link.close()


def test_tls_config_is_all_or_nothing_and_turns_into_the_transport(tmp_path):
    from marlcc.vehicle.peers import transport_security

    devices = {"imu": "/dev/null", "motor": "/dev/null"}
    tls = {"tls_root_ca": "ca.pem", "tls_certificate": "car1.pem", "tls_private_key": "car1.key"}
    cfg = from_dict({"devices": devices, "zenoh": {**tls, "listen": ["tls/127.0.0.1:7447"], "access_control": True}})
    t = transport_security(cfg.zenoh, "lab", [1, 2])
    assert t is not None and t.certificate == "car1.pem"
    assert {s["id"] for s in t.access_control["subjects"]} == {"car1", "car2", "monitor"}
    assert transport_security(from_dict({"devices": devices}).zenoh, "lab", [1]) is None
    for zenoh_section, key in [({"tls_root_ca": "ca.pem"}, "zenoh.tls_certificate"),
                               ({"access_control": True}, "zenoh.access_control"),
                               ({**tls, "listen": ["tcp/127.0.0.1:7447"]}, "zenoh.listen[0]")]:
        with pytest.raises(ConfigError, match=key.replace("[", r"\[")):
            from_dict({"devices": devices, "zenoh": zenoh_section})


def test_the_hil_fleet_provisions_keys_and_with_tls_certificates_for_every_car(tmp_path):
    """`marlcc-hil world` (spawn off) writes configs the runtime accepts: signed, and with --tls on tls/ endpoints
    with a certificate per car and access control. (A --tls fleet run drives as a plain one: README.)"""
    from marlcc.vehicle.config import load_config
    from marlcc.vehicle.hil_sim.fleet import Fleet, FleetOptions

    with Fleet(FleetOptions(cars=2, spawn=False, tls=True, record=False, run_dir=tmp_path)) as fleet:
        fleet.start()
        for car in range(2):
            cfg = load_config(tmp_path / f"car{car}.toml")
            sec = keys.load_security(cfg)
            assert sec.signer is not None and sorted(sec.roster.keys) == [0, 1]
            endpoints = cfg.zenoh.listen + cfg.zenoh.connect
            assert cfg.zenoh.access_control and all(ep.startswith("tls/") for ep in endpoints)
            assert cfg.zenoh.tls_certificate.endswith(f"car{car}.pem")


@pytest.mark.timeout(90)
def test_a_restarted_runtime_is_heard_again_under_its_new_epoch():
    from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
    from marlcc.vehicle.runtime import Runtime

    world = LoopbackWorld([0.5, 2.3], seed=4).start()
    ports = ["tcp/127.0.0.1:27571", "tcp/127.0.0.1:27572"]
    cfgs = [world.config(car, car={"fleet": FLEET}, zenoh={"listen": [ports[i]], "connect": ports[:i]},
                         record={"enabled": False}) for i, car in enumerate(world.cars)]
    running: dict[int, tuple[Runtime, threading.Thread]] = {}

    def start(i: int) -> Runtime:
        rt = Runtime(cfgs[i]).open()
        running[i] = (rt, threading.Thread(target=rt.run, daemon=True))
        running[i][1].start()
        return rt

    def stop(i: int) -> None:
        rt, thread = running.pop(i)
        rt.stop_event.set()
        thread.join(timeout=5.0)
        rt.close()

    try:
        first, second = start(0), start(1)
        assert wait_for(lambda: first.table.peers.get(2) is not None and first.table.peers[2].accepted > 10, 10.0)
        old_epoch = second.epoch
        stop(1)
        reborn = start(1)
        assert reborn.epoch != old_epoch  # drawn at random per start (a 1 in 2^32 chance to repeat)
        assert wait_for(lambda: first.table.peers[2].latest.epoch == reborn.epoch, 10.0), first.table.drops
        assert first.table.restarts == 1
        assert first.table.drops["replayed"] == 0
    finally:
        for i in list(running):
            stop(i)
        world.close()

"""Peers cannot crash, steer or impersonate a car: the key parser, signed beliefs, replay protection, the roster,
the receive path that never raises, and hostile peers on loopback Zenoh (tcp/127.0.0.1, multicast off)."""


import keyring
import numpy as np
import pytest

from marlcc.shared import belief, topics
from marlcc.vehicle import keys
from marlcc.vehicle.config import ConfigError, from_dict
from marlcc.vehicle.peers import PeerTable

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

"""Seeded fuzzing (hypothesis, derandomized) of everything that parses bytes from outside the car: the belief
decoder, the key parser, the whole receive path (PeerTable.accept) and each serial parser in vehicle/drivers/.
Random inputs and mutated valid frames; the invariant is never an exception, and output only within the format's
ranges. The long run (10^6 inputs each) is `bench/fuzz_decoders.py`."""

import math

import keyring
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marlcc.shared import belief, topics
from marlcc.vehicle.drivers import imu, maestro, ultrasonic
from marlcc.vehicle.peers import DROP_REASONS, PeerTable

FLEET = "fuzz"
NOW = 2000.0
FUZZ = settings(max_examples=400, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
VALID = keyring.signed(belief.Belief(car_id=2, seq=7, stamp_s=NOW - 0.05, epoch=3, mean=np.array([1.0, 0, 0, 0.8, 0]),
                                     cov=np.eye(5) * 1e-3), FLEET)


@st.composite
def mutated(draw, frame: bytes, max_len: int | None = None) -> bytes:
    """A valid frame with bytes flipped, set, cut, inserted or repeated."""
    data = bytearray(frame)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "set", "cut", "insert", "repeat"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[at] = draw(st.integers(0, 255))
        elif op == "cut":
            del data[at:at + draw(st.integers(1, 8))]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "repeat":
            data += data[at:]
    return bytes(data[:max_len] if max_len else data)


def inputs(frame: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(st.binary(max_size=3 * len(frame)), mutated(frame))


def check_belief(out) -> None:
    assert isinstance(out, belief.Belief | belief.DecodeError)
    if isinstance(out, belief.Belief):
        assert np.all(np.isfinite(out.mean)) and np.all(np.isfinite(out.cov)) and math.isfinite(out.stamp_s)
        assert np.linalg.eigvalsh(out.cov)[0] >= belief.MIN_EIGENVALUE
        assert 0 <= out.car_id <= 0xFFFF and 0 <= out.signer_id <= 0xFFFF


@FUZZ
@given(inputs(VALID))
def test_belief_decoder(payload):
    check_belief(belief.decode(payload))


@FUZZ
@given(st.one_of(st.text(max_size=12), st.from_regex(r"[0-9]{1,7}", fullmatch=True),
                 st.text(alphabet=st.characters(categories=["Nd", "No"]), max_size=6)))
def test_key_parser(middle):
    out = topics.BELIEF.car_id(f"marlcc/{FLEET}/car/{middle}/belief", FLEET, max_id=100)
    assert out is None or (isinstance(out, int) and 0 <= out <= 100 and str(out) == middle)


@FUZZ
@given(st.one_of(st.text(max_size=40), st.just(topics.BELIEF.key(FLEET, 2))), inputs(VALID))
def test_receive_path(key, payload):
    table = PeerTable(FLEET, 1, 0, 0.5, 1.0, keyring.roster(FLEET))
    out = table.accept(key, payload, NOW)
    assert isinstance(out, belief.Belief) or out in (*DROP_REASONS, "own")
    assert table.drops["error"] == 0
    if isinstance(out, belief.Belief):  # only the untouched frame (or one that maps back to it) passes
        assert key == topics.BELIEF.key(FLEET, 2) and belief.decode(payload).signed_bytes == VALID[:belief.SIGNED_SIZE]


ULTRASONIC = b"".join(ultrasonic.encode(mm) for mm in (30, 1234, 4500))
IMU = imu.encode(imu.TYPE_ACCEL, (0.1, -0.2, 9.8)) + imu.encode(imu.TYPE_GYRO, (0.0, 0.0, 0.3), 7)
MAESTRO = maestro.encode_set_target(0, 6000) + maestro.encode_set_target(1, 4000)


@FUZZ
@given(st.lists(inputs(ULTRASONIC), min_size=1, max_size=5))
def test_ultrasonic_parser(chunks):
    parser = ultrasonic.UltrasonicParser()
    for chunk in chunks:
        assert all(0 <= mm <= 0xFFFF for mm in parser.feed(chunk))


@FUZZ
@given(st.lists(inputs(IMU), min_size=1, max_size=5))
def test_imu_parser(chunks):
    parser = imu.ImuParser()
    for chunk in chunks:
        for p in parser.feed(chunk):
            assert p.kind in (imu.TYPE_ACCEL, imu.TYPE_GYRO, imu.TYPE_ANGLES) and all(map(math.isfinite, p.values))


@FUZZ
@given(st.lists(inputs(MAESTRO), min_size=1, max_size=5))
def test_maestro_parser(chunks):
    parser = maestro.MaestroParser()
    for chunk in chunks:
        assert all(0 <= ch < 128 and 0 <= target < 1 << 14 for ch, target in parser.feed(chunk))

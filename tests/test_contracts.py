import dataclasses
import math
import struct

import numpy as np
import pytest

from marlcc.shared import belief as B
from marlcc.shared import observation as O
from marlcc.shared import topics


def _belief(**changes):
    base = dict(car_id=3, seq=41, stamp_s=1234.5, mean=np.array([3.2, 0.05, -0.1, 0.9, 0.2]),
                cov=np.diag([0.01, 0.002, 0.003, 0.02, 0.05]) + 0.0005, path_id=1, valid=True,
                target_speed_mps=1.0, accel_along_mps2=0.2, accel_lateral_mps2=-0.1)
    base.update(changes)
    return B.Belief(**base)


def test_belief_round_trip():
    msg = _belief()
    out = B.decode(B.encode(msg))
    assert isinstance(out, B.Belief)
    assert (out.car_id, out.seq, out.stamp_s, out.path_id, out.valid) == (3, 41, 1234.5, 1, True)
    np.testing.assert_allclose(out.mean, msg.mean, rtol=1e-6)
    np.testing.assert_allclose(out.cov, msg.cov, rtol=1e-6)
    assert out.accel_along_mps2 == pytest.approx(0.2)
    assert len(B.encode(msg)) == B.SIZE


def _with_float(payload: bytes, offset: int, value: float) -> bytes:
    return payload[:offset] + struct.pack("<f", value) + payload[offset + 4:]


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda p: p[:-1], "length"),
        (lambda p: p[:10], "length"),
        (lambda p: p + b"\0", "length"),
        (lambda p: p[:2] + bytes([1]) + p[3:], "version"),  # version 1 (unsigned, 112 bytes) is refused
        (lambda p: b"XX" + p[2:], "magic"),
        (lambda p: _with_float(p, 24, math.nan), "non-finite"),
        (lambda p: _with_float(p, 44, math.inf), "non-finite"),
        (lambda p: p[:16] + struct.pack("<d", math.nan) + p[24:], "non-finite"),
        (lambda p: _with_float(p, 28, 500.0), "mean out of range"),
        (lambda p: _with_float(p, 44, -1.0), "covariance"),
        (lambda p: _with_float(p, 104, 1e4), "intent"),
    ],
)
def test_belief_decoder_rejects_bad_payloads(mutate, reason):
    out = B.decode(mutate(B.encode(_belief())))
    assert isinstance(out, B.DecodeError) and reason in out.reason and not out


def test_belief_decoder_rejects_non_positive_definite_covariance():
    cov = np.ones((5, 5)) * 0.01  # rank one
    out = B.decode(B.encode(_belief(cov=cov)))
    assert isinstance(out, B.DecodeError) and "positive definite" in out.reason


def test_belief_decoder_never_raises_on_garbage(rng):
    good = B.encode(_belief())
    for _ in range(2000):
        n = int(rng.integers(0, 2 * B.SIZE))
        blob = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        if rng.random() < 0.5 and n >= 3:
            blob = good[:3] + blob[3:]
        out = B.decode(blob)
        assert isinstance(out, B.Belief | B.DecodeError)
    assert isinstance(B.decode("not bytes"), B.DecodeError)  # type: ignore[arg-type]


def test_layout_hash_changes_with_any_feature_change():
    layout = O.LAYOUT
    f0 = layout.features[0]
    added = dataclasses.replace(layout, features=layout.features + (O.Feature("extra", "m", 1.0, ""),))
    renamed = dataclasses.replace(layout, features=(dataclasses.replace(f0, name="speed2"),) + layout.features[1:])
    rescaled = dataclasses.replace(layout, features=(dataclasses.replace(f0, scale=2.0),) + layout.features[1:])
    reunit = dataclasses.replace(layout, features=(dataclasses.replace(f0, unit="km/h"),) + layout.features[1:])
    reordered = dataclasses.replace(layout, features=layout.features[::-1])
    hashes = {layout.hash, added.hash, renamed.hash, rescaled.hash, reunit.hash, reordered.hash}
    assert len(hashes) == 6
    assert dataclasses.replace(layout).hash == layout.hash  # deterministic


def test_layout_encode_scales_and_checks_names(rng):
    layout = O.LAYOUT
    values = {f.name: rng.normal(size=(3, 4)) for f in layout.features}
    obs = layout.encode(values)
    assert obs.shape == (3, 4, layout.size)
    i = layout.index("own_lateral_offset")
    np.testing.assert_allclose(obs[..., i], values["own_lateral_offset"] / 0.3)
    missing = dict(values)
    missing.pop("ahead_gap")
    with pytest.raises(KeyError, match="ahead_gap"):
        layout.encode(missing)
    with pytest.raises(KeyError, match="typo"):
        layout.encode({**values, "typo": values["ahead_gap"]})
    with pytest.raises(ValueError, match="duplicate"):
        O.ObservationLayout("x", (layout.features[0], layout.features[0]))
    assert layout.hash in layout.describe()


def test_topic_table_keys_round_trip():
    key = topics.BELIEF.key("lab", 3)
    assert key == "marlcc/lab/car/3/belief"
    assert topics.BELIEF.car_id(key, "lab") == 3
    assert topics.BELIEF.car_id("marlcc/lab/car/x/belief", "lab") is None
    assert topics.BELIEF.car_id("marlcc/other/car/3/belief", "lab") is None
    assert topics.BELIEF.car_id(topics.STATUS.key("lab", 3), "lab") is None
    assert topics.BELIEF.subscription("lab") == "marlcc/lab/car/*/belief"
    with pytest.raises(ValueError):
        topics.BELIEF.key("a/b", 1)
    assert set(topics.TOPICS) == {"belief", "status"}


def test_the_status_message_is_versioned_and_typed():
    from marlcc.shared import status

    good = {"version": status.VERSION, "car_id": 2, "wall_s": 12.5, "tick": 40, "loop": {"lag_s": 0.001},
            "guard": {"state": "ok", "counts": {"ok": 40}}, "peers": {"accepted": 3, "drops": {}, "heard": []}}
    assert status.problem(good) is None
    assert "version" in status.problem({**good, "version": status.VERSION + 1})
    assert "version" in status.problem({k: v for k, v in good.items() if k != "version"})
    assert status.problem({**good, "tick": True}) == "tick: True"
    assert status.problem({**good, "guard": {"state": "ok", "counts": {"ok": 1.5}}}).startswith("guard.counts")
    assert status.problem([1, 2]).startswith("not a JSON object")

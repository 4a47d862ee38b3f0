"""The belief message: what a car tells its peers about itself, and its compact binary codec.

Wire layout (little endian, 112 bytes, version 1):

    offset size  field
    0      2     magic b"MB"
    2      1     version (1)
    3      1     flags (bit 0: estimator valid)
    4      2     car_id        uint16
    6      2     path_id       uint16  which path of the shared map the track-frame mean refers to
    8      4     seq           uint32  strictly increasing per sender
    12     8     stamp_s       float64 sender's clock (fleet-synchronised wall time), s
    20     20    mean          5 x float32  [s, d, e_psi, v, r] (shared.model.FRENET_STATE_NAMES)
    40     60    cov_upper     15 x float32 upper triangle of the 5x5 covariance, row major
    100    4     target_speed  float32 intent: cruise speed the car is heading for, m/s
    104    4     accel_along   float32 intent: planned along-track acceleration, m/s^2
    108    4     accel_lateral float32 intent: planned lateral acceleration, m/s^2

`decode` never raises: it returns a `Belief` or a `DecodeError` saying what was wrong.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from marlcc.shared.model import FRENET_STATE_NAMES

MAGIC = b"MB"
VERSION = 1
STATE_DIM = len(FRENET_STATE_NAMES)
_UPPER = np.triu_indices(STATE_DIM)
_FORMAT = struct.Struct(f"<2sBBHHId{STATE_DIM}f{len(_UPPER[0])}f3f")
SIZE = _FORMAT.size
FLAG_VALID = 0x01

# Physical plausibility bounds on the mean, per state (s, d, e_psi, v, r).
MEAN_LOW = np.array([-1.0, -50.0, -math.pi - 1e-3, -5.0, -20.0])
MEAN_HIGH = np.array([1e7, 50.0, math.pi + 1e-3, 100.0, 20.0])
MAX_VARIANCE = 1e6
MAX_ABS_ACCEL = 50.0


@dataclass(frozen=True)
class Belief:
    car_id: int
    seq: int
    stamp_s: float
    mean: np.ndarray
    """[s, d, e_psi, v, r]"""
    cov: np.ndarray
    """5x5, symmetric positive definite"""
    path_id: int = 0
    valid: bool = True
    target_speed_mps: float = 0.0
    accel_along_mps2: float = 0.0
    accel_lateral_mps2: float = 0.0


@dataclass(frozen=True)
class DecodeError:
    reason: str

    def __bool__(self) -> bool:  # so `if not result:` reads naturally at call sites
        return False


def encode(b: Belief) -> bytes:
    cov = np.asarray(b.cov, dtype=np.float64)
    return _FORMAT.pack(
        MAGIC,
        VERSION,
        FLAG_VALID if b.valid else 0,
        b.car_id,
        b.path_id,
        b.seq & 0xFFFFFFFF,
        float(b.stamp_s),
        *np.asarray(b.mean, dtype=np.float64).tolist(),
        *cov[_UPPER].tolist(),
        float(b.target_speed_mps),
        float(b.accel_along_mps2),
        float(b.accel_lateral_mps2),
    )


def decode(payload: bytes | bytearray | memoryview) -> Belief | DecodeError:
    """Parse and validate one message; never raises."""
    try:
        data = bytes(payload)
    except (TypeError, ValueError) as exc:
        return DecodeError(f"payload is not bytes: {exc}")
    if len(data) != SIZE:
        return DecodeError(f"length {len(data)} != {SIZE}")
    fields = _FORMAT.unpack(data)
    magic, version, flags, car_id, path_id, seq, stamp = fields[:7]
    if magic != MAGIC:
        return DecodeError(f"bad magic {magic!r}")
    if version != VERSION:
        return DecodeError(f"version {version} != {VERSION}")
    values = np.array(fields[7:], dtype=np.float64)
    if not (math.isfinite(stamp) and np.all(np.isfinite(values))):
        return DecodeError("non-finite value")
    mean = values[:STATE_DIM]
    upper = values[STATE_DIM : STATE_DIM + len(_UPPER[0])]
    intent = values[STATE_DIM + len(_UPPER[0]) :]
    if np.any(mean < MEAN_LOW) or np.any(mean > MEAN_HIGH):
        return DecodeError(f"mean out of range: {np.round(mean, 3).tolist()}")
    if np.any(np.abs(intent[1:]) > MAX_ABS_ACCEL) or not (MEAN_LOW[3] <= intent[0] <= MEAN_HIGH[3]):
        return DecodeError(f"intent out of range: {np.round(intent, 3).tolist()}")
    cov = np.zeros((STATE_DIM, STATE_DIM))
    cov[_UPPER] = upper
    cov = cov + np.triu(cov, 1).T
    diag = np.diag(cov)
    if np.any(diag <= 0) or np.any(diag > MAX_VARIANCE):
        return DecodeError("covariance diagonal out of range")
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return DecodeError("covariance not positive definite")
    return Belief(
        car_id=car_id,
        seq=seq,
        stamp_s=stamp,
        mean=mean,
        cov=cov,
        path_id=path_id,
        valid=bool(flags & FLAG_VALID),
        target_speed_mps=float(intent[0]),
        accel_along_mps2=float(intent[1]),
        accel_lateral_mps2=float(intent[2]),
    )

"""The belief message: what a car tells its peers about itself, and its compact binary codec.

Wire layout (little endian, 182 bytes, version 2):

    offset size  field
    0      2     magic b"MB"
    2      1     version (2)
    3      1     flags (bit 0: estimator valid)
    4      2     car_id        uint16
    6      2     path_id       uint16  which path of the shared map the track-frame mean refers to
    8      4     epoch         uint32  boot epoch: drawn at random each time the runtime starts
    12     4     seq           uint32  strictly increasing per sender within one epoch
    16     8     stamp_s       float64 sender's clock (fleet-synchronised wall time), s
    24     20    mean          5 x float32  [s, d, e_psi, v, r] (shared.model.FRENET_STATE_NAMES)
    44     60    cov_upper     15 x float32 upper triangle of the 5x5 covariance, row major
    104    4     target_speed  float32 intent: cruise speed the car is heading for, m/s
    108    4     accel_along   float32 intent: planned along-track acceleration, m/s^2
    112    4     accel_lateral float32 intent: planned lateral acceleration, m/s^2
    116    2     signer_id     uint16  the car whose key signed the message (the roster's id)
    118    64    signature     Ed25519 over a context string and bytes 0..117 (all zero: unsigned)

The signed bytes hold the epoch, sequence number and stamp, so a receiver's replay and freshness checks
rest on values a forger cannot change. This module is numpy only: it lays out the bytes and hands the
signed part to a `sign` callable; keys, the roster and verification live in `vehicle/keys.py`.
Version 1 (112 bytes, no epoch, no signature) is no longer accepted: it decodes as an error.

`decode` never raises: it returns a `Belief` or a `DecodeError` saying what was wrong.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from marlcc.shared.model import FRENET_STATE_NAMES

MAGIC = b"MB"
VERSION = 2
STATE_DIM = len(FRENET_STATE_NAMES)
_UPPER = np.triu_indices(STATE_DIM)
_FORMAT = struct.Struct(f"<2sBBHHIId{STATE_DIM}f{len(_UPPER[0])}f3fH")
"""Everything the signature covers."""
SIGNATURE_SIZE = 64
SIGNED_SIZE = _FORMAT.size
SIZE = SIGNED_SIZE + SIGNATURE_SIZE
UNSIGNED = bytes(SIGNATURE_SIZE)
FLAG_VALID = 0x01

# Physical plausibility bounds on the mean, per state (s, d, e_psi, v, r).
MEAN_LOW = np.array([-1.0, -50.0, -math.pi - 1e-3, -5.0, -20.0])
MEAN_HIGH = np.array([1e7, 50.0, math.pi + 1e-3, 100.0, 20.0])
MAX_VARIANCE = 1e6
MIN_EIGENVALUE = 1e-10
"""The covariance's smallest eigenvalue must reach this (a 10 µm std): a matrix that passes Cholesky with
denormal variances (the fuzz run found 6.6e-42) would carry near-infinite weight into a fusion."""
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
    epoch: int = 0
    """Boot epoch of the sender (replay protection: seq restarts with a new epoch)."""
    signer_id: int | None = None
    """Roster id of the key that signed it; None when encoding means the car's own id."""
    signature: bytes | None = field(default=None, repr=False, compare=False)
    """Decoded: the 64-byte Ed25519 signature, None if the message was unsigned."""
    signed_bytes: bytes = field(default=b"", repr=False, compare=False)
    """Decoded: the bytes the signature covers (without the context string)."""


Sign = Callable[[bytes], bytes]
"""Signs the message's signed bytes: returns a 64-byte signature."""


@dataclass(frozen=True)
class DecodeError:
    reason: str

    def __bool__(self) -> bool:  # so `if not result:` reads naturally at call sites
        return False


def encode(b: Belief, sign: Sign | None = None) -> bytes:
    """The message's bytes, signed by `sign` (unsigned, signature all zero, without it)."""
    cov = np.asarray(b.cov, dtype=np.float64)
    body = _FORMAT.pack(
        MAGIC,
        VERSION,
        FLAG_VALID if b.valid else 0,
        b.car_id,
        b.path_id,
        b.epoch & 0xFFFFFFFF,
        b.seq & 0xFFFFFFFF,
        float(b.stamp_s),
        *np.asarray(b.mean, dtype=np.float64).tolist(),
        *cov[_UPPER].tolist(),
        float(b.target_speed_mps),
        float(b.accel_along_mps2),
        float(b.accel_lateral_mps2),
        b.car_id if b.signer_id is None else b.signer_id,
    )
    signature = sign(body) if sign is not None else UNSIGNED
    if len(signature) != SIGNATURE_SIZE:
        raise ValueError(f"signature of {len(signature)} bytes, expected {SIGNATURE_SIZE}")
    return body + signature


def decode(payload: bytes | bytearray | memoryview) -> Belief | DecodeError:
    """Parse and validate one message; never raises."""
    if not isinstance(payload, bytes | bytearray | memoryview):  # bytes(int) would allocate that many zeros
        return DecodeError(f"payload is not bytes: {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size != SIZE:  # checked before copying, so a huge payload costs nothing here
        return DecodeError(f"length {size} != {SIZE}")
    data = bytes(payload)
    signed, signature = data[:SIGNED_SIZE], data[SIGNED_SIZE:]
    fields = _FORMAT.unpack(signed)
    magic, version, flags, car_id, path_id, epoch, seq, stamp = fields[:8]
    signer_id = fields[-1]
    if magic != MAGIC:
        return DecodeError(f"bad magic {magic!r}")
    if version != VERSION:
        return DecodeError(f"version {version} != {VERSION}")
    values = np.array(fields[8:-1], dtype=np.float64)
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
        smallest = float(np.linalg.eigvalsh(cov)[0])
    except np.linalg.LinAlgError:
        smallest = math.nan
    if not smallest >= MIN_EIGENVALUE:
        return DecodeError(f"covariance not positive definite (smallest eigenvalue {smallest:.3g})")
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
        epoch=epoch,
        signer_id=signer_id,
        signature=None if signature == UNSIGNED else signature,
        signed_bytes=signed,
    )

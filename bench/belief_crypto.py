"""Per-message cost of signed beliefs: encode, sign, decode, verify, and the receive path (PeerTable.accept)
for an accepted message and for each kind of forgery, in microseconds (median of repeated timed batches).

    .venv/bin/python bench/belief_crypto.py [--messages 2000] [--repeats 7] [--json out/bench/belief_crypto.json]

A car at 20 Hz in a fleet of N signs 20 messages/s and verifies 20 (N - 1); the last column is that load's share
of one core for N = 5.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cryptography
import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from marlcc.shared import belief, topics
from marlcc.vehicle.keys import Roster, Signer
from marlcc.vehicle.peers import PeerTable

FLEET = "bench"
RATE_HZ, CARS = 20.0, 5


def per_call_us(fn: Callable[[int], object], n: int, repeats: int) -> float:
    """Median over `repeats` batches of the mean time of fn(i) for i in range(n), in µs."""
    batches = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        batches.append((time.perf_counter() - t0) / n)
    return 1e6 * statistics.median(batches)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--messages", type=int, default=2000, help="messages per timed batch")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    n, reps = args.messages, args.repeats

    keys = {i: Ed25519PrivateKey.from_private_bytes(bytes([i + 1]) * 32) for i in range(CARS)}
    roster = Roster(FLEET, {i: k.public_key() for i, k in keys.items()})
    signer = Signer(2, FLEET, keys[2])
    now = time.time()
    msgs = [belief.Belief(car_id=2, seq=i + 1, stamp_s=now, epoch=7, mean=np.array([1.0 + 1e-3 * i, 0, 0, 0.8, 0]),
                          cov=np.eye(5) * 1e-3) for i in range(n)]
    signed = [belief.encode(m, signer.sign) for m in msgs]
    decoded = [belief.decode(p) for p in signed]
    key = topics.BELIEF.key(FLEET, 2)
    forged = {
        "unsigned": [belief.encode(m) for m in msgs],
        "bad_signature": [belief.encode(m, Signer(2, FLEET, keys[3]).sign) for m in msgs],
        "wrong_key": [belief.encode(dataclasses.replace(m, signer_id=3), Signer(3, FLEET, keys[3]).sign)
                      for m in msgs],
    }

    def accept_all(payloads: list[bytes], expect: str | None) -> Callable[[int], object]:
        table = PeerTable(FLEET, 0, 0, 1e9, 1.0, roster)

        def fn(i: int) -> object:
            if i == 0:
                table.peers.clear()  # each batch starts over: sequence numbers rise again
            out = table.ingest(key, payloads[i], now)
            assert out == expect, out
            return out

        return fn

    rows = {
        "encode (unsigned)": per_call_us(lambda i: belief.encode(msgs[i]), n, reps),
        "encode + sign": per_call_us(lambda i: belief.encode(msgs[i], signer.sign), n, reps),
        "sign only (Ed25519)": per_call_us(lambda i: signer.sign(decoded[i].signed_bytes), n, reps),
        "decode": per_call_us(lambda i: belief.decode(signed[i]), n, reps),
        "verify only (Ed25519)": per_call_us(lambda i: roster.verify(decoded[i]), n, reps),
        "receive path, accepted (decode + verify + checks)": per_call_us(accept_all(signed, None), n, reps),
    }
    for reason, payloads in forged.items():
        rows[f"receive path, dropped {reason}"] = per_call_us(accept_all(payloads, reason), n, reps)
    load = (RATE_HZ * rows["encode + sign"] + RATE_HZ * (CARS - 1) * rows["receive path, accepted (decode + verify "
                                                                            "+ checks)"]) * 1e-6
    result = {"messages_per_batch": n, "repeats": reps, "machine": platform.machine(),
              "cryptography": cryptography.__version__, "per_message_us": {k: round(v, 2) for k, v in rows.items()},
              "share_of_one_core_5_cars_20hz": round(load, 5)}
    print(f"belief crypto: Ed25519 (cryptography {cryptography.__version__}), {platform.machine()}, "
          f"median of {reps} batches of {n}")
    print(f"{'operation':<52}{'µs / message':>14}")
    for name, us in rows.items():
        print(f"{name:<52}{us:>14.1f}")
    print(f"one car at {RATE_HZ:.0f} Hz in a fleet of {CARS} (sign 20/s, accept {RATE_HZ * (CARS - 1):.0f}/s): "
          f"{100 * load:.2f} % of one core")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

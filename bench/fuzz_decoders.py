"""Long fuzz run of everything that parses bytes from outside the car (the short version is tests/test_fuzz.py).

Targets: the belief decoder (`shared.belief.decode`), the key parser (`shared.topics.Topic.car_id`), the whole
receive path (`vehicle.peers.PeerTable.accept`: key, decode, roster, signature, freshness, replay) and the three
serial parsers in vehicle/drivers/ (ultrasonic, IMU, Maestro), each fed N inputs (default 10^6): half uniformly
random byte strings (or text, for keys), half valid frames mutated (bit flips, byte sets, cuts, inserts,
repeats). Seeded (numpy PCG64), so a run is reproducible. Counts, per target: inputs, uncaught exceptions
(the figure that must be 0), outputs outside the format's range, accepted/parsed, rejected, inputs/s.

    .venv/bin/python bench/fuzz_decoders.py [--inputs 1000000] [--seed 0] [--json out/bench/fuzz.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from marlcc.shared import belief, topics
from marlcc.vehicle.drivers import imu, maestro, ultrasonic
from marlcc.vehicle.keys import Roster, Signer
from marlcc.vehicle.peers import DROP_REASONS, PeerTable

FLEET = "fuzz"
NOW = 2000.0
KEYS = {i: Ed25519PrivateKey.from_private_bytes(bytes([i + 1]) * 32) for i in range(4)}
ROSTER = Roster(FLEET, {i: k.public_key() for i, k in KEYS.items()})


def valid_belief(rng: np.random.Generator) -> bytes:
    car = int(rng.integers(0, 4))
    msg = belief.Belief(car_id=car, seq=int(rng.integers(1, 1000)), stamp_s=NOW - 0.05, epoch=int(rng.integers(0, 9)),
                        mean=np.array([rng.uniform(0, 16), rng.normal(0, 0.1), 0.0, rng.uniform(0, 1), 0.0]),
                        cov=np.eye(5) * 1e-3)
    return belief.encode(msg, Signer(car, FLEET, KEYS[car]).sign)


def mutate(rng: np.random.Generator, frame: bytes) -> bytes:
    data = bytearray(frame)
    for _ in range(int(rng.integers(1, 7))):
        op = int(rng.integers(0, 5))
        at = int(rng.integers(0, max(1, len(data))))
        if op == 0 and data:
            data[at] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and data:
            data[at] = int(rng.integers(0, 256))
        elif op == 2:
            del data[at:at + int(rng.integers(1, 9))]
        elif op == 3:
            data[at:at] = rng.bytes(int(rng.integers(1, 9)))
        elif len(data) < 4096:
            data += data[at:]
    return bytes(data)


def byte_inputs(rng: np.random.Generator, n: int, frames: Callable[[], bytes], max_random: int) -> Iterator[bytes]:
    """n inputs: alternately random bytes (length 0..max_random) and a mutated valid frame."""
    for i in range(n):
        yield rng.bytes(int(rng.integers(0, max_random + 1))) if i % 2 else mutate(rng, frames())


def key_inputs(rng: np.random.Generator, n: int) -> Iterator[str]:
    """Random code points (any plane), digit strings of other scripts, and mutated valid keys."""
    digits = "0123456789²³¹٠١٢٣٤٥٦٧٨٩۰۱۲०१२০১০１２３𝟎𝟏"
    for i in range(n):
        kind = i % 3
        if kind == 0:
            chars = rng.integers(0, 0x10FFFF, int(rng.integers(0, 8)))
            middle = "".join(chr(c) for c in chars if not 0xD800 <= c <= 0xDFFF)
        elif kind == 1:
            middle = "".join(digits[j] for j in rng.integers(0, len(digits), int(rng.integers(1, 7))))
        else:
            middle = str(int(rng.integers(0, 10**int(rng.integers(1, 8)))))
        key = f"marlcc/{FLEET}/car/{middle}/belief"
        if rng.random() < 0.3:
            key = mutate(rng, key.encode()).decode("utf-8", errors="replace")
        yield key


class Result:
    def __init__(self, name: str) -> None:
        self.name = name
        self.inputs = self.exceptions = self.out_of_range = self.accepted = self.rejected = 0
        self.first_exception: str | None = None
        self.seconds = 0.0

    def row(self) -> dict:
        return {"target": self.name, "inputs": self.inputs, "uncaught_exceptions": self.exceptions,
                "out_of_range": self.out_of_range, "accepted": self.accepted, "rejected": self.rejected,
                "inputs_per_s": round(self.inputs / self.seconds) if self.seconds else None,
                "first_exception": self.first_exception}


def run(name: str, items: Iterator, check: Callable[[object], tuple[int, int, bool]]) -> Result:
    """check(item) -> (accepted, rejected, in_range); any exception it lets out is counted."""
    res = Result(name)
    t0 = time.perf_counter()
    for item in items:
        res.inputs += 1
        try:
            accepted, rejected, ok = check(item)
        except Exception:
            res.exceptions += 1
            res.first_exception = res.first_exception or traceback.format_exc(limit=3)
            continue
        res.accepted += accepted
        res.rejected += rejected
        res.out_of_range += not ok
    res.seconds = time.perf_counter() - t0
    return res


def check_belief(payload: bytes) -> tuple[int, int, bool]:
    out = belief.decode(payload)
    if isinstance(out, belief.DecodeError):
        return 0, 1, True
    ok = bool(np.all(np.isfinite(out.mean)) and np.all(np.isfinite(out.cov)) and math.isfinite(out.stamp_s)
              and np.all(np.linalg.eigvalsh(out.cov) >= belief.MIN_EIGENVALUE))
    return 1, 0, ok


def check_key(key: str) -> tuple[int, int, bool]:
    out = topics.BELIEF.car_id(key, FLEET, max_id=1000)
    if out is None:
        return 0, 1, True
    return 1, 0, 0 <= out <= 1000 and key == topics.BELIEF.key(FLEET, out)


def receive_path_checker() -> Callable[[tuple[str, bytes]], tuple[int, int, bool]]:
    table = PeerTable(FLEET, None, 0, 0.5, 1.0, ROSTER)

    def check(item: tuple[str, bytes]) -> tuple[int, int, bool]:
        key, payload = item
        table.peers.clear()  # judge each input on its own (no replay state carried between inputs)
        out = table.accept(key, payload, NOW)
        if out == "error":
            raise RuntimeError(f"receive path error: {table.errors.counts}")
        if isinstance(out, belief.Belief):
            return 1, 0, ROSTER.verify(out)
        return 0, 1, out in DROP_REASONS

    return check


def stream_checker(parser_factory: Callable[[], object], in_range: Callable[[object], bool]):
    parser = parser_factory()

    def check(chunk: bytes) -> tuple[int, int, bool]:
        out = parser.feed(chunk)
        return len(out), 0, all(in_range(x) for x in out)

    return check, parser


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inputs", type=int, default=1_000_000, help="inputs per target")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    n = args.inputs

    def rng(k: int) -> np.random.Generator:
        return np.random.default_rng([args.seed, k])

    valid = [valid_belief(rng(99)) for _ in range(64)]
    pick = rng(98)
    results = [
        run("belief decoder", byte_inputs(rng(0), n, lambda: valid[int(pick.integers(0, 64))], 2 * belief.SIZE),
            check_belief),
        run("key parser", key_inputs(rng(1), n), check_key),
    ]
    keys = rng(2)

    def receive_items() -> Iterator[tuple[str, bytes]]:
        """Mostly hostile inputs on fleet keys (some on a non-ASCII one); 1 in 20 an untouched valid frame."""
        for payload in byte_inputs(rng(3), n, lambda: valid[int(pick.integers(0, 64))], 2 * belief.SIZE):
            if keys.random() < 0.05:
                payload = valid[int(keys.integers(0, 64))]
                yield topics.BELIEF.key(FLEET, belief.decode(payload).car_id), payload
                continue
            car = int(keys.integers(0, 6))
            yield (topics.BELIEF.key(FLEET, car) if keys.random() < 0.9 else f"marlcc/{FLEET}/car/²/belief"), payload

    results.append(run("receive path (PeerTable.accept)", receive_items(), receive_path_checker()))
    serial = {
        "ultrasonic parser": (ultrasonic.UltrasonicParser, lambda mm: 0 <= mm <= 0xFFFF,
                              lambda r: ultrasonic.encode(int(r.integers(0, 5000)))),
        "IMU parser": (imu.ImuParser, lambda p: p.kind in imu._SCALE and all(map(math.isfinite, p.values)),
                       lambda r: imu.encode(int(r.choice([imu.TYPE_ACCEL, imu.TYPE_GYRO, imu.TYPE_ANGLES])),
                                            tuple(r.normal(0, 1, 3)), int(r.integers(0, 100)))),
        "Maestro parser": (maestro.MaestroParser, lambda c: 0 <= c[0] < 128 and 0 <= c[1] < 1 << 14,
                           lambda r: maestro.encode_set_target(int(r.integers(0, 24)), int(r.integers(3000, 9000)))),
    }
    parsers = {}
    for k, (name, (factory, in_range, frame)) in enumerate(serial.items()):
        check, parsers[name] = stream_checker(factory, in_range)
        frame_rng = rng(10 + k)
        results.append(run(name, byte_inputs(rng(20 + k), n, lambda f=frame, r=frame_rng: f(r) + f(r), 32), check))
    rows = [r.row() for r in results]
    for row in rows:
        if row["target"] in parsers:
            st = parsers[row["target"]].stats
            row["parser_stats"] = {"frames": st.frames, "checksum_errors": st.checksum_errors,
                                   "bytes_skipped": st.bytes_skipped}
    print(f"fuzz: {n:,} inputs per target, seed {args.seed} (half random, half mutated valid frames)")
    print(f"{'target':<34}{'inputs':>11}{'uncaught':>10}{'out of range':>14}{'accepted':>10}{'inputs/s':>10}")
    for row in rows:
        print(f"{row['target']:<34}{row['inputs']:>11,}{row['uncaught_exceptions']:>10}{row['out_of_range']:>14}"
              f"{row['accepted']:>10,}{row['inputs_per_s'] or 0:>10,}")
        if row["first_exception"]:
            print(row["first_exception"], file=sys.stderr)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"inputs_per_target": n, "seed": args.seed, "targets": rows}, indent=2))
    return 0 if all(r["uncaught_exceptions"] == 0 and r["out_of_range"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

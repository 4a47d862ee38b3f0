"""A flood of forged beliefs against one runtime: does the loop keep its period?

One loopback car (pty devices, loopback Zenoh) runs its 20 Hz loop while a hostile session puts well-formed
beliefs under a neighbour's key, signed with the wrong key, as fast as it can, for a few seconds. Each
configuration of the two receive-path limits is run in turn: the per-key cap in the callback
(peers.max_messages_per_key) and the tick's budget of signature checks (peers.max_verifications_per_tick);
"off" is a limit too large to matter. Figures: forged messages put, ticks done against ticks due, missed
deadlines, tick compute time (median, p99), drops by reason. None may be accepted.

    .venv/bin/python bench/belief_flood.py [--seconds 4] [--json out/bench/belief_flood.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from marlcc.shared import belief, topics
from marlcc.vehicle.hil_sim.loopback import LoopbackWorld
from marlcc.vehicle.keys import Signer
from marlcc.vehicle.peers import zenoh_config
from marlcc.vehicle.runtime import Runtime

FLEET = "flood"
PORT = 27691
OFF = 10**9
CONFIGS = [("no limits", OFF, OFF), ("check budget only", OFF, 32), ("per-key cap only", 16, OFF),
           ("both (defaults)", 16, 32)]


def flood_once(per_key: int, budget: int, seconds: float) -> dict:
    world = LoopbackWorld([0.5, 2.3], seed=3).start()
    cfg = world.config(world.cars[0], car={"fleet": FLEET}, zenoh={"listen": [f"tcp/127.0.0.1:{PORT}"]},
                       record={"enabled": False},
                       peers={"max_messages_per_key": per_key, "max_verifications_per_tick": budget})
    rt = Runtime(cfg).open()
    computes: list[float] = []

    def loop() -> None:
        while not rt.stop_event.is_set():
            rt.tick(rt.rate.wait())
            computes.append(sum(rt.last_stages.values()))

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    attacker = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{PORT}"], False))
    try:
        time.sleep(2.0)  # connected, loop settled
        wrong = Signer(2, FLEET, Ed25519PrivateKey.generate())  # claims car 2, signs with a key not in the roster
        payloads = [belief.encode(belief.Belief(car_id=2, seq=i + 1, stamp_s=time.time(), epoch=1,
                                                mean=np.array([1.0, 0, 0, 0, 0]), cov=np.eye(5) * 1e-3), wrong.sign)
                    for i in range(500)]
        key = topics.BELIEF.key(FLEET, 2)
        missed0, ticks0, drops0 = rt.rate.missed_deadlines, len(computes), dict(rt.table.drops)
        sent, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            for p in payloads:
                attacker.put(key, p)
            sent += len(payloads)
            time.sleep(0.001)
        ticks = computes[ticks0:]
        result = {
            "max_messages_per_key": per_key, "max_verifications_per_tick": budget, "seconds": seconds,
            "forged_put": sent, "ticks": len(ticks), "ticks_due": int(seconds * cfg.loop.rate_hz),
            "missed_deadlines": rt.rate.missed_deadlines - missed0,
            "tick_compute_median_ms": round(1e3 * float(np.median(ticks)), 2) if ticks else None,
            "tick_compute_p99_ms": round(1e3 * float(np.percentile(ticks, 99)), 2) if ticks else None,
            "drops": {k: v - drops0.get(k, 0) for k, v in rt.table.drops.items() if v - drops0.get(k, 0)},
            "accepted_from_car_2": rt.table.peers[2].accepted if 2 in rt.table.peers else 0,
        }
    finally:
        attacker.close()
        rt.stop_event.set()
        thread.join(timeout=5.0)
        rt.close()
        world.close()
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    for name, per_key, budget in CONFIGS:
        rows.append({"config": name, **flood_once(per_key, budget, args.seconds)})
    print(f"belief flood: one car at 20 Hz, forged beliefs on a neighbour's key for {args.seconds:.0f} s")
    print(f"{'limits':<20}{'forged put':>12}{'ticks/due':>11}{'missed':>8}{'median ms':>11}{'p99 ms':>9}  drops")
    for r in rows:
        print(f"{r['config']:<20}{r['forged_put']:>12,}{r['ticks']:>6}/{r['ticks_due']:<4}{r['missed_deadlines']:>8}"
              f"{r['tick_compute_median_ms']:>11.1f}{r['tick_compute_p99_ms']:>9.1f}  {r['drops']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if all(r["accepted_from_car_2"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

"""The launcher's view of the fleet's Zenoh mesh: status and belief of every car, verified as a car verifies.

It subscribes to what the cars publish anyway; nothing flows from it to a car, and nothing it receives can raise
out of its callbacks (they only append to ring buffers).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

from marlcc.shared import topics
from marlcc.vehicle import config as car_config
from marlcc.vehicle.hil_sim.processes import endpoint
from marlcc.vehicle.keys import Roster
from marlcc.vehicle.peers import MAX_MESSAGE_BYTES, ErrorLog, PeerTable, TransportSecurity, zenoh_config

STATUS_FRESH_S = 5.0
"""A status whose wall_s is further than this from the launcher's clock is refused (stale, replayed, forged)."""


class Monitor:
    """The launcher's Zenoh session: status and belief of every car into ring buffers (callbacks only append);
    `table` verifies the beliefs as a car does (signature, roster, freshness, replay)."""

    def __init__(self, fleet_name: str, listen_port: int, car_ports: list[int], roster: Roster,
                 stale_after_s: float = car_config.PeersSection.stale_after_s,
                 transport: TransportSecurity | None = None, wall: Callable[[], float] = time.time) -> None:
        import zenoh  # the launcher's only Zenoh use; imported here so the world runs without it

        self.fleet = fleet_name
        self.wall = wall
        """The fleet's wall clock (the emulated one in a lockstep run): receive stamps."""
        self.table = PeerTable(fleet_name, None, None, stale_after_s, car_config.PeersSection.alive_after_s, roster)
        self.errors: ErrorLog = self.table.errors
        self.status: deque[tuple[float, str, bytes]] = deque(maxlen=4096)
        self.beliefs: deque[tuple[float, str, bytes]] = deque(maxlen=65536)
        tls = transport is not None
        self._session = zenoh.open(zenoh_config([endpoint(listen_port, tls)], [endpoint(p, tls) for p in car_ports],
                                                False, transport))
        self._subs = [
            self._session.declare_subscriber(topics.STATUS.subscription(fleet_name), self._on(self.status)),
            self._session.declare_subscriber(topics.BELIEF.subscription(fleet_name), self._on(self.beliefs)),
        ]

    def _on(self, buffer: deque) -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            try:
                if len(sample.payload) > MAX_MESSAGE_BYTES:
                    self.table.drop("oversize")
                    return
                buffer.append((self.wall(), str(sample.key_expr), sample.payload.to_bytes()))
            except Exception as exc:  # never into Zenoh's thread
                self.errors.record("monitor callback", exc)
        return callback

    def drain(self, buffer: deque) -> list[tuple[float, str, bytes]]:
        out = []
        while buffer:
            out.append(buffer.popleft())
        return out

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._session.close()

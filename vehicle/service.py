"""The car as a systemd service: the unit file, and the sd_notify(3) messages its control loop sends.

systemd starts `marlcc-vehicle` as a `Type=notify` service and restarts it when it fails. The runtime
tells systemd three things over the `$NOTIFY_SOCKET` datagram socket (the protocol of sd_notify(3),
written here with `socket` so the car needs no libsystemd binding):

- `READY=1` once, when the loop has ticked with the devices open and the guard has left "starting"
  (every device has been judged healthy or not): `systemctl start` returns then, not at exec.
- `WATCHDOG=1` from the tick, at most every half of `WatchdogSec=` (`$WATCHDOG_USEC`): a loop that
  hangs stops pinging, and systemd kills and restarts the process.
- `STOPPING=1` when the runtime starts to close (neutral to the motor, log closed).

Without `$NOTIFY_SOCKET` (a run by hand, the tests, the HIL fleet) the notifier sends nothing.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("marlcc.vehicle")
DEFAULT_UNIT_DIR = Path("/etc/systemd/system")
DEFAULT_WATCHDOG_S = 5.0
"""100 periods of the 20 Hz loop: a stall that long is a hung loop, not a slow tick."""


@dataclass(frozen=True)
class ServiceSpec:
    """What the unit of one car says; the timings are systemd's, in seconds."""

    car_id: int
    executable: Path
    """Absolute path of the `marlcc-vehicle` script of the environment the car runs in."""
    config: Path
    """Absolute path of the car's TOML config; its folder is the working directory (record.directory is
    relative to it)."""
    user: str | None = None
    """Run as this user (in group dialout for the serial ports); None: root."""
    watchdog_s: float = DEFAULT_WATCHDOG_S
    restart_s: float = 2.0
    """Pause before a restart after a failure (the Zenoh port and the serial devices are let go by then)."""
    start_limit_interval_s: float = 120.0
    start_limit_burst: int = 5
    """At most this many starts within start_limit_interval_s, then systemd gives up (a bad config)."""
    start_timeout_s: float = 60.0
    """From exec to READY=1: imports, model load, Zenoh session and one rate window of the devices on a Pi."""
    stop_timeout_s: float = 10.0
    """From SIGTERM to exit (neutral, log closed, link closed); then SIGKILL."""

    def __post_init__(self) -> None:
        for name in ("executable", "config"):
            path = getattr(self, name)
            if not path.is_absolute():
                raise ValueError(f"{name} must be an absolute path (systemd has no working directory), got {path}")
            if "\n" in str(path):
                raise ValueError(f"{name} must not contain a newline: {path!r}")
        if not 0 <= self.car_id <= 0xFFFF:
            raise ValueError(f"car id must be in 0..65535, got {self.car_id}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s >= 1.0):
            raise ValueError(f"watchdog must be at least 1 s (the loop pings every half of it), got {self.watchdog_s}")


def unit_name(car_id: int) -> str:
    return f"marlcc-vehicle-{car_id}.service"


def exec_arg(text: str) -> str:
    """One argument of ExecStart=, quoted where systemd would split or expand it (systemd.service(5)):
    `%` is a specifier and `$` a variable in every word, so both are doubled."""
    text = text.replace("%", "%%").replace("$", "$$")
    if any(c.isspace() or c in "\"'\\;" for c in text):
        text = '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return text


def _seconds(value: float) -> str:
    return f"{value:g}s"


def render_unit(spec: ServiceSpec) -> str:
    """The unit file text of `spec` (KillSignal=SIGTERM: the runtime's handler sends neutral and closes)."""
    command = [str(spec.executable), "--id", str(spec.car_id), "--config", str(spec.config)]
    user = [f"User={spec.user}", "SupplementaryGroups=dialout"] if spec.user else []
    return "\n".join([
        "[Unit]",
        f"Description=marlcc car {spec.car_id} runtime (marlcc-vehicle)",
        "Wants=network-online.target",
        "After=network-online.target",
        f"StartLimitIntervalSec={_seconds(spec.start_limit_interval_s)}",
        f"StartLimitBurst={spec.start_limit_burst}",
        "",
        "[Service]",
        "Type=notify",
        "NotifyAccess=main",
        "ExecStart=" + " ".join(exec_arg(a) for a in command),
        f"WorkingDirectory={str(spec.config.parent).replace('%', '%%')}",
        *user,
        f"WatchdogSec={_seconds(spec.watchdog_s)}",
        "Restart=on-failure",
        f"RestartSec={_seconds(spec.restart_s)}",
        f"TimeoutStartSec={_seconds(spec.start_timeout_s)}",
        "KillSignal=SIGTERM",
        f"TimeoutStopSec={_seconds(spec.stop_timeout_s)}",
        "",
        "[Install]",
        "WantedBy=multi-user.target",
        "",
    ])


def notify_address(value: str | None) -> str | bytes | None:
    """The address to send to for a `$NOTIFY_SOCKET` value: a path, or `@name` for Linux's abstract
    namespace (a leading NUL byte); None when unset or of a kind not supported here (vsock)."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_period_s(environ: Mapping[str, str], pid: int) -> float | None:
    """Half of `$WATCHDOG_USEC` (sd_watchdog_enabled(3)'s advice), or None when systemd asks for no pings
    or asks another process (`$WATCHDOG_PID`)."""
    owner = environ.get("WATCHDOG_PID")
    if owner and owner != str(pid):
        return None
    try:
        usec = int(environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 2e6 if usec > 0 else None


class Notifier:
    """Sends sd_notify messages to `address`; with None, does nothing. A failed send is logged once per
    burst and survived: systemd's view of the car must never stop the car."""

    def __init__(self, address: str | bytes | None, watchdog_period_s: float | None = None) -> None:
        self.address = address
        self.watchdog_period_s = watchdog_period_s
        self.sent: dict[str, int] = {}
        """Message -> how many went out."""
        self.errors = 0
        self._next_watchdog_s = -math.inf
        self._failing = False

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None, pid: int | None = None) -> Notifier:
        environ = os.environ if environ is None else environ
        value = environ.get("NOTIFY_SOCKET")
        address = notify_address(value)
        if value and address is None:
            log.warning("NOTIFY_SOCKET=%r is not a unix socket path nor @abstract: systemd will not hear READY=1",
                        value)
        return cls(address, watchdog_period_s(environ, os.getpid() if pid is None else pid) if address else None)

    def ready(self) -> None:
        """READY=1, once."""
        if "READY=1" not in self.sent:
            self.send("READY=1")

    def alive(self, now_s: float) -> None:
        """WATCHDOG=1 when half the watchdog period has passed since the last one (call it every tick)."""
        if self.watchdog_period_s is None or now_s < self._next_watchdog_s:
            return
        self._next_watchdog_s = now_s + self.watchdog_period_s
        self.send("WATCHDOG=1")

    def stopping(self) -> None:
        """STOPPING=1, once."""
        if "STOPPING=1" not in self.sent:
            self.send("STOPPING=1")

    def send(self, message: str) -> None:
        if self.address is None:
            return
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.setblocking(False)  # a full queue (systemd not reading) is an error, never a stalled tick
                sock.sendto(message.encode(), self.address)
        except OSError as exc:
            self.errors += 1
            if not self._failing:
                log.warning("sd_notify %s to %r failed: %s (logged once until one gets through)",
                            message, self.address, exc)
            self._failing = True
            return
        self._failing = False
        self.sent[message] = self.sent.get(message, 0) + 1

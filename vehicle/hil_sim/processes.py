"""The launcher's child processes: how a runtime is started (dies with the launcher, runs niced), the command
that starts it, its CPU and memory read from /proc, and free loopback ports for its Zenoh endpoints."""

from __future__ import annotations

import ctypes
import os
import resource
import signal
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def free_ports(count: int) -> list[int]:
    """`count` distinct TCP ports free on 127.0.0.1 right now."""
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def endpoint(port: int, tls: bool = False) -> str:
    return f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"


def child_hook(niceness: int) -> Callable[[], None] | None:
    """A preexec hook making the child die with SIGTERM when the launcher dies (Linux) and run `niceness` below
    the launcher's priority, or None where neither applies.

    libc is resolved here in the parent, so the child only calls a function pointer and a syscall between fork
    and exec (the runtimes are started before the launcher opens Zenoh, while it has no busy threads).
    """
    try:
        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except OSError:
        prctl = None
    if prctl is None and niceness == 0:
        return None

    def hook() -> None:
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if niceness:
            os.nice(niceness)

    return hook


def vehicle_command() -> list[str]:
    """The `marlcc-vehicle` console script of this environment (or the module, if the script is missing)."""
    script = Path(sys.executable).parent / "marlcc-vehicle"
    return [str(script)] if script.exists() else [sys.executable, "-m", "marlcc.vehicle.cli"]


@dataclass
class ProcStats:
    """CPU and memory of one process, read from /proc (Linux)."""

    pid: int
    cpu_s_start: float = 0.0
    cpu_s_end: float = 0.0
    rss_peak_mb: float = 0.0

    def sample(self) -> None:
        try:
            with open(f"/proc/{self.pid}/stat") as fh:
                parts = fh.read().rsplit(")", 1)[1].split()
            ticks = os.sysconf("SC_CLK_TCK")
            self.cpu_s_end = (int(parts[11]) + int(parts[12])) / ticks
            with open(f"/proc/{self.pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        self.rss_peak_mb = max(self.rss_peak_mb, int(line.split()[1]) / 1024.0)
        except (OSError, IndexError, ValueError):
            pass


def own_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime

"""Per-run log of every tick (inputs, belief, observation, action, command) as MCAP.

One file per run; JSON messages on a few channels (`/config` once, `/tick` every tick, `/event`
for rare things). Written unchunked-then-flushed: `maybe_flush` closes the chunk in progress and
flushes the file at least every `flush_period_s`, so a crash loses at most that much. `read_log`
reads a complete or a truncated (crashed) log.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

TOPICS = ("/config", "/tick", "/event")
_SCHEMA = json.dumps({"type": "object"}).encode()


def _encode_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"cannot log {type(value).__name__}")


def dumps(record: Any) -> bytes:
    """Compact JSON; numpy arrays as lists; non-finite floats as Infinity/NaN (Python's json reads them)."""
    return json.dumps(record, separators=(",", ":"), default=_encode_default).encode()


class Recorder:
    def __init__(self, path: str | Path, flush_period_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.NONE)
        self._writer.start(profile="", library="marlcc-vehicle")
        schema = self._writer.register_schema(name="marlcc.json", encoding="jsonschema", data=_SCHEMA)
        self._channels = {t: self._writer.register_channel(t, "json", schema) for t in TOPICS}
        self._flush_period_s = flush_period_s
        self._last_flush_s: float | None = None
        self._seq = 0
        self.messages = 0

    def write(self, topic: str, wall_s: float, record: dict[str, Any]) -> None:
        stamp = int(wall_s * 1e9)
        self._writer.add_message(self._channels[topic], stamp, dumps(record), stamp, self._seq)
        self._seq += 1
        self.messages += 1

    def maybe_flush(self, now_s: float) -> bool:
        """Flush if the period has passed since the last flush (monotonic now_s)."""
        if self._last_flush_s is not None and now_s - self._last_flush_s < self._flush_period_s:
            return False
        self._writer.flush()
        self._last_flush_s = now_s
        return True

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()


def read_log(path: str | Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """(topic, record) of every message, in order; a truncated tail (crash) ends the iteration quietly."""
    channels: dict[int, str] = {}
    with Path(path).open("rb") as f:
        reader = StreamReader(f, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield channels[rec.channel_id], json.loads(rec.data)
        except (McapError, EOFError, ValueError, KeyError, struct.error):
            return

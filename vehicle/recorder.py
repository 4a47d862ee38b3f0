"""Per-run log of every tick (inputs, belief, observation, action, command) as MCAP.

One file per run; JSON messages on a few channels (`/config` once, `/tick` every tick, `/event`
for rare things, and Foxglove's `/pose` and `/track`), each with its JSON Schema (`vehicle.log_schema`).
Written unchunked-then-flushed: `maybe_flush` closes the chunk in progress and
flushes the file at least every `flush_period_s`, so a crash loses at most that much. `read_log`
reads a complete or a truncated (crashed) log.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from marlcc.vehicle.log_schema import CHANNELS

TOPICS = tuple(CHANNELS)
_BARE = re.compile(rb"(?<=[\[,:])(-?Infinity|NaN)(?=[,\]}])")
_QUOTED = re.compile(rb'(?<=[\[,:])"(-?Infinity|NaN)"(?=[,\]}])')


def _encode_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"cannot log {type(value).__name__}")


def dumps(record: Any) -> bytes:
    """Compact, standard JSON; numpy arrays as lists; a non-finite float as the string "NaN", "Infinity" or
    "-Infinity" (standard JSON has none: Foxglove and other readers would reject Python's bare tokens)."""
    data = json.dumps(record, separators=(",", ":"), default=_encode_default).encode()
    return _BARE.sub(rb'"\1"', data) if b"NaN" in data or b"Infinity" in data else data


def loads(data: bytes) -> Any:
    """`dumps`'s inverse: the strings "NaN", "Infinity", "-Infinity" in value places become floats again, so a
    replay sees exactly the floats that were logged (a string value that is exactly one of them reads as the
    float too: the car logs no such string)."""
    return json.loads(_QUOTED.sub(rb"\1", data) if b'NaN"' in data or b'Infinity"' in data else data)


class Recorder:
    def __init__(self, path: str | Path, flush_period_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.NONE)
        self._writer.start(profile="", library="marlcc-vehicle")
        self._channels = {}
        for topic, (name, schema) in CHANNELS.items():
            schema_id = self._writer.register_schema(name=name, encoding="jsonschema",
                                                     data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic, "json", schema_id)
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
                    yield channels[rec.channel_id], loads(rec.data)
        except (McapError, EOFError, ValueError, KeyError, struct.error):
            return

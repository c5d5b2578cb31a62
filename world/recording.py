"""Recordings of runs in MCAP, written while the run goes.

The world adds one message per tick on ``/lcv/world/tick`` (msgpack: tick, time, pos, vel,
environment, cost terms) and flushes a chunk to disk (and fsyncs it) at least every ``flush_s``
seconds, so a killed world loses at most the last second: MCAP's stream reader recovers every
chunk before the torn end (``read``). The run's metadata (task, scenario, seed, robot ids, rate,
lcv version) is the first record after the header.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

TICK_TOPIC = "/lcv/world/tick"
METADATA_NAME = "lcv.run"


def lcv_version() -> str:
    try:
        from importlib.metadata import version

        return version("lcv-swarm")
    except Exception:  # not installed (a source checkout on sys.path)
        return "unknown"


class Recorder:
    """Writes a run's ticks into an MCAP file as they happen."""

    def __init__(self, path: str | Path, metadata: dict, flush_s: float = 1.0):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.NONE)
        self._writer.start(profile="", library=f"lcv-swarm {lcv_version()}")
        self._writer.add_metadata(METADATA_NAME, {k: _text(v) for k, v in metadata.items()})
        self._channel = self._writer.register_channel(topic=TICK_TOPIC, message_encoding="msgpack", schema_id=0)
        self.flush_s = flush_s
        self._last_flush = time.monotonic()
        self._sequence = 0
        self._flush()

    def tick(self, tick: int, t_s: float, pos: np.ndarray, vel: np.ndarray, env: dict, terms: dict) -> None:
        """One tick: pos, vel (N, 2); env {name: array}; terms {name: float}; t_s: run time [s]."""
        body = {"tick": int(tick), "t": float(t_s), "pos": np.asarray(pos, dtype=float).tolist(),
                "vel": np.asarray(vel, dtype=float).tolist(),
                "env": {k: np.asarray(v, dtype=float).tolist() for k, v in env.items()},
                "terms": {k: float(v) for k, v in terms.items()}}
        now_ns = time.time_ns()
        self._writer.add_message(self._channel, log_time=now_ns, publish_time=now_ns, sequence=self._sequence,
                                 data=msgpack.packb(body, use_bin_type=True))
        self._sequence += 1
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._flush()

    def _flush(self) -> None:
        self._writer.flush()
        os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def _text(v) -> str:
    """MCAP metadata values are strings: JSON for anything but a string."""
    return v if isinstance(v, str) else json.dumps(v)


@dataclass
class Recording:
    """What a recording holds: metadata (strings as written; JSON values decoded), and per tick
    tick (T+1,), t (T+1,) [s], pos, vel (T+1, N, 2), env {name: (T+1, ...)}: the start, then every
    tick; terms {name: (T,)}: the cost terms of every tick after the start.
    complete: the file was closed properly (False: recovered from a killed writer)."""

    metadata: dict
    tick: np.ndarray
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    env: dict = field(default_factory=dict)
    terms: dict = field(default_factory=dict)
    complete: bool = True


def read(path: str | Path) -> Recording:
    """A recording, complete or recovered up to its last whole chunk."""
    from mcap.records import Channel, Chunk, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    meta: dict = {}
    channels: dict[int, str] = {}
    ticks: list[dict] = []
    complete = False
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        try:
            for record in reader.records:
                inner = breakup_chunk(record) if isinstance(record, Chunk) else [record]
                for r in inner:
                    if isinstance(r, Metadata) and r.name == METADATA_NAME:
                        meta = {k: _decode(v) for k, v in r.metadata.items()}
                    elif isinstance(r, Channel):
                        channels[r.id] = r.topic
                    elif isinstance(r, Message) and channels.get(r.channel_id) == TICK_TOPIC:
                        ticks.append(msgpack.unpackb(r.data, raw=False))
                if isinstance(record, Footer):
                    complete = True
        except Exception:  # the torn tail of a killed writer: keep what came before it
            complete = False
    n = len(ticks[0]["pos"]) if ticks else 0
    env_names = ticks[0]["env"].keys() if ticks else ()
    term_names = ticks[1]["terms"].keys() if len(ticks) > 1 else ()  # tick 0 is the start: no cost yet
    return Recording(
        metadata=meta, tick=np.array([t["tick"] for t in ticks], dtype=int),
        t=np.array([t["t"] for t in ticks], dtype=float),
        pos=np.array([t["pos"] for t in ticks], dtype=float).reshape(-1, n, 2),
        vel=np.array([t["vel"] for t in ticks], dtype=float).reshape(-1, n, 2),
        env={k: np.array([t["env"][k] for t in ticks], dtype=float) for k in env_names},
        terms={k: np.array([t["terms"][k] for t in ticks[1:]], dtype=float) for k in term_names},
        complete=complete)


def _decode(v: str):
    try:
        return json.loads(v)
    except ValueError:
        return v

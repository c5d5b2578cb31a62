"""Recordings of runs in MCAP, written while the run goes.

Channels: ``/lcv/world/tick`` (msgpack, one per tick: tick, time, pos, vel, yaw, environment,
cost terms); ``/lcv/scene`` (Foxglove's ``SceneUpdate``, protobuf: what Foxglove draws, the same
scene as ``lcv view``); ``/lcv/world/events`` (msgpack: parameter versions with their ticks, the
e-stop, losses); ``/lcv/<id>/pose`` per robot as ROS 2 ``geometry_msgs/msg/PoseStamped`` (CDR,
``ros2msg`` schema: rosbags' reader and Foxglove open them as any ROS 2 bag's; frame ``world`` is
the task frame); and, for ``lcv record``, one channel per wire key with the samples as they were
on the wire. The writer flushes a chunk to the file with the first record after ``flush_s``
(0.5 s), and a thread of its own fsyncs it (a slow disk holds up no tick), so a killed process
loses at most the last second, a late tick included: MCAP's stream reader recovers every chunk
before the torn end (``read``). The run's metadata (task, scenario, seed, robot ids, rate,
identities, lcv version) is the first record after the header; a closed file also has
``lcv.summary`` metadata (what was written, what was dropped).
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

TICK_TOPIC = "/lcv/world/tick"
POSE_TOPIC = "/lcv/{id}/pose"  # geometry_msgs/msg/PoseStamped per robot
POSE_SCHEMA = "\n".join(
    (
        "std_msgs/Header header",
        "geometry_msgs/Pose pose",
        "=" * 80,
        "MSG: std_msgs/Header",
        "builtin_interfaces/Time stamp",
        "string frame_id",
        "=" * 80,
        "MSG: builtin_interfaces/Time",
        "int32 sec",
        "uint32 nanosec",
        "=" * 80,
        "MSG: geometry_msgs/Pose",
        "Point position",
        "Quaternion orientation",
        "=" * 80,
        "MSG: geometry_msgs/Point",
        "float64 x",
        "float64 y",
        "float64 z",
        "=" * 80,
        "MSG: geometry_msgs/Quaternion",
        "float64 x 0",
        "float64 y 0",
        "float64 z 0",
        "float64 w 1",
    )
)
EVENT_TOPIC = "/lcv/world/events"
log = logging.getLogger("lcv.world")
METADATA_NAME = "lcv.run"
SUMMARY_NAME = "lcv.summary"


def pose_stamped_cdr(stamp_ns: int, frame_id: str, x: float, y: float, yaw: float) -> bytes:
    """A planar pose as a ROS 2 PoseStamped in CDR (little endian, with its encapsulation header):
    position (x, y, 0) [m], orientation the rotation by yaw [rad] about z."""
    frame = frame_id.encode() + b"\0"
    head = struct.pack("<iII", stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000, len(frame)) + frame
    head += b"\0" * (-len(head) % 8)  # float64 aligned on 8 from the end of the encapsulation header
    pose = struct.pack("<7d", x, y, 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return b"\x00\x01\x00\x00" + head + pose


def lcv_version() -> str:
    try:
        from importlib.metadata import version

        return version("lcv-swarm")
    except Exception:  # not installed (a source checkout on sys.path)
        return "unknown"


class Recorder:
    """Writes a run into an MCAP file as it happens. task and ids: draw the scene too."""

    def __init__(self, path: str | Path, metadata: dict, flush_s: float = 0.5, task=None, ids=None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # LZ4 chunks: fast, and each chunk is whole on disk once flushed (a torn file keeps them)
        self._writer = Writer(self._file, compression=CompressionType.LZ4)
        self._writer.start(profile="", library=f"lcv-swarm {lcv_version()}")
        self._writer.add_metadata(METADATA_NAME, {k: _text(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._scene = None
        self._pose_channels: list[int] = []
        if task is not None:
            from .scene import SCENE_TOPIC, SceneBuilder, scene_schema

            name, encoding, data = scene_schema()
            schema = self._writer.register_schema(name=name, encoding=encoding, data=data)
            self._channels[SCENE_TOPIC] = self._writer.register_channel(
                topic=SCENE_TOPIC, message_encoding=encoding, schema_id=schema
            )
            self._scene = SceneBuilder(task, ids if ids is not None else [f"r{i}" for i in range(task.n_robots)])
            pose_schema = self._writer.register_schema(
                name="geometry_msgs/msg/PoseStamped", encoding="ros2msg", data=POSE_SCHEMA.encode()
            )
            self._pose_channels = [
                self._writer.register_channel(
                    topic=POSE_TOPIC.format(id=rid), message_encoding="cdr", schema_id=pose_schema
                )
                for rid in self._scene.ids
            ]
        self.flush_s = flush_s
        self._last_flush = time.monotonic()
        self._sequence = 0
        self._sync_due, self._sync_stop, self._sync_failed = threading.Event(), False, False
        self._syncer = threading.Thread(target=self._sync_loop, name="recording-fsync", daemon=True)
        self._syncer.start()
        self._flush()

    def _put(self, topic: str, data: bytes, log_ns: int) -> None:
        """One message on a topic's channel (a new topic gets a schemaless msgpack channel)."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="msgpack", schema_id=0
            )
        self._writer.add_message(channel, log_time=log_ns, publish_time=log_ns, sequence=self._sequence, data=data)
        self._sequence += 1
        self.flush_if_due()

    def tick(
        self,
        tick: int,
        t_s: float,
        pos: np.ndarray,
        vel: np.ndarray,
        env: dict,
        terms: dict,
        yaw: np.ndarray | None = None,
        estop: bool = False,
        fresh: np.ndarray | None = None,
        log_ns: int | None = None,
    ) -> None:
        """One tick: pos, vel (N, 2); yaw (N,) [rad]; env {name: array}; terms {name: float};
        t_s: run time [s]; log_ns: its log time [ns] (default: now; a batch run: t_s)."""
        body = {
            "tick": int(tick),
            "t": float(t_s),
            "pos": np.asarray(pos, dtype=float).tolist(),
            "vel": np.asarray(vel, dtype=float).tolist(),
            "yaw": (np.zeros(len(pos)) if yaw is None else np.asarray(yaw, dtype=float)).tolist(),
            "env": {k: np.asarray(v, dtype=float).tolist() for k, v in env.items()},
            "terms": {k: float(v) for k, v in terms.items()},
        }
        now_ns = time.time_ns() if log_ns is None else log_ns
        self._put(TICK_TOPIC, msgpack.packb(body, use_bin_type=True), now_ns)
        if self._scene is not None:
            from .scene import SCENE_TOPIC

            scene = self._scene.update(
                t_s, np.asarray(pos), None if yaw is None else np.asarray(yaw), env, estop, fresh
            )
            self._put(SCENE_TOPIC, scene.encode(), now_ns)
            yaws = np.zeros(len(pos)) if yaw is None else np.asarray(yaw, dtype=float)
            for channel, (x, y), th in zip(self._pose_channels, np.asarray(pos, dtype=float), yaws):
                data = pose_stamped_cdr(now_ns, "world", float(x), float(y), float(th))
                self._writer.add_message(
                    channel, log_time=now_ns, publish_time=now_ns, sequence=self._sequence, data=data
                )
                self._sequence += 1

    def event(self, kind: str, t_s: float, log_ns: int | None = None, **fields) -> None:
        """Something that happened at run time t_s [s]: a parameter version, the e-stop, a loss."""
        self._put(
            EVENT_TOPIC,
            msgpack.packb({"kind": kind, "t": float(t_s), **fields}, use_bin_type=True),
            time.time_ns() if log_ns is None else log_ns,
        )

    def wire(self, key: str, payload: bytes, log_ns: int) -> None:
        """A sample as it was on the wire (lcv record), on the channel of its key."""
        self._put(key, payload, log_ns)

    def flush_if_due(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._flush()

    def _flush(self) -> None:
        """The chunk so far to the file (the OS has it: a killed process loses none of it), then
        to the disk on the syncer's thread, so a slow disk holds up no tick."""
        self._writer.flush()  # finishes the chunk and flushes the stream
        self._sync_due.set()
        self._last_flush = time.monotonic()

    def _sync_loop(self) -> None:
        """fsync whenever a flush asks (requests made meanwhile are served by the next one)."""
        fd = self._file.fileno()
        while True:
            self._sync_due.wait()
            self._sync_due.clear()
            if self._sync_stop:
                return
            try:
                os.fsync(fd)
            except OSError as e:
                if not self._sync_failed:
                    log.warning(
                        "recording %s: fsync failed (%s): the file may lose its last chunks on a power loss",
                        self.path,
                        e,
                    )
                self._sync_failed = True

    def abandon(self) -> None:
        """Let go of a file that can no longer be written (its disk is full, its size limit
        reached): no footer; what reached the disk reads as a recording recovered from a killed
        writer."""
        self._sync_stop = True
        self._sync_due.set()
        self._syncer.join()
        try:
            self._file.close()
        except OSError:  # the buffered tail has nowhere to go
            pass

    def close(self, summary: dict | None = None) -> None:
        if summary is not None:
            self._writer.add_metadata(SUMMARY_NAME, {k: _text(v) for k, v in summary.items()})
        self._writer.finish()
        self._file.flush()
        self._sync_stop = True
        self._sync_due.set()
        self._syncer.join()  # its fsync done before the file closes
        os.fsync(self._file.fileno())
        self._file.close()


def write_trajectory(path: Path, traj, metadata: dict, ids=None, versions=()) -> Path:
    """A finished run (batch or lockstep) as a recording: every tick at its simulated time (log
    time = tick x dt from 0), the scene, and the parameter versions (tick, version) as events."""
    task = traj.task
    rec = Recorder(path, metadata, task=task, ids=ids)
    try:
        T = traj.pos.shape[0]
        for k in range(T):
            terms = {name: float(v[k - 1]) for name, v in traj.cost_terms.items()} if k > 0 else {}
            env = {name: v[k] for name, v in traj.env.items()}
            rec.tick(k, k * task.dt_s, traj.pos[k], traj.vel[k], env, terms, log_ns=int(round(k * task.dt_s * 1e9)))
        for tick, version in versions:
            rec.event(
                "version",
                tick * task.dt_s,
                log_ns=int(round(tick * task.dt_s * 1e9)),
                tick=int(tick),
                version=int(version),
            )
    finally:
        rec.close({"ticks": int(traj.pos.shape[0])})
    return Path(path)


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
    yaw: np.ndarray | None = None  # (T+1, N) [rad]
    env: dict = field(default_factory=dict)
    terms: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    complete: bool = True


def read(path: str | Path) -> Recording:
    """A recording, complete or recovered up to its last whole chunk."""
    from mcap.records import Channel, Chunk, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    meta: dict = {}
    channels: dict[int, str] = {}
    ticks: list[dict] = []
    events: list[dict] = []
    on_wire: list[tuple[str, bytes]] = []  # what lcv record wrote: (key, payload) as on the wire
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
                    elif isinstance(r, Message) and channels.get(r.channel_id) == EVENT_TOPIC:
                        events.append(msgpack.unpackb(r.data, raw=False))
                    elif isinstance(r, Message) and channels.get(r.channel_id, "").startswith("lcv/"):
                        on_wire.append((channels[r.channel_id], r.data))
                if isinstance(record, Footer):
                    complete = True
        except Exception:  # the torn tail of a killed writer: keep what came before it
            complete = False
    if not ticks and on_wire:
        ticks, wire_meta = ticks_from_wire(on_wire)
        meta = {**wire_meta, **meta}
    n = len(ticks[0]["pos"]) if ticks else 0
    env_names = ticks[0]["env"].keys() if ticks else ()
    term_names = ticks[1]["terms"].keys() if len(ticks) > 1 else ()  # tick 0 is the start: no cost yet
    return Recording(
        metadata=meta,
        tick=np.array([t["tick"] for t in ticks], dtype=int),
        t=np.array([t["t"] for t in ticks], dtype=float),
        pos=np.array([t["pos"] for t in ticks], dtype=float).reshape(len(ticks), n, 2),
        vel=np.array([t["vel"] for t in ticks], dtype=float).reshape(len(ticks), n, 2),
        yaw=np.array([t.get("yaw") or [0.0] * n for t in ticks], dtype=float).reshape(len(ticks), n),
        events=events,
        env={k: np.array([t["env"][k] for t in ticks], dtype=float) for k in env_names},
        terms={k: np.array([t["terms"][k] for t in ticks[1:]], dtype=float) for k in term_names},
        complete=complete,
    )


def ticks_from_wire(samples: list[tuple[str, bytes]]) -> tuple[list[dict], dict]:
    """The ticks of a swarm's wire as ``lcv record`` wrote it (key, payload), in the shape of the
    world's own recording, and the metadata the wire tells (task, scenario, ids, rate, swarm):
    each tick the world's poses of that tick (``world/<id>/pose``, stamped with the tick), a robot
    without one that tick keeping its last; ticks before every robot has a pose are left out. The
    wire has no cost terms."""
    from lcv import wire

    episode = None
    poses: dict[int, dict[str, wire.Pose]] = {}
    env: dict[int, dict] = {}
    for key, payload in samples:
        parts = key.split("/")
        try:
            if len(parts) == 4 and parts[2:] == ["world", "episode"]:
                episode = wire.decode(payload, key, wire.Episode)
            elif len(parts) == 5 and parts[2] == "world" and parts[4] == "pose":
                p = wire.decode(payload, key, wire.Pose)
                poses.setdefault(int(p.stamp), {})[p.id] = p
            elif len(parts) == 4 and parts[2:] == ["world", "env"]:
                e = wire.decode(payload, key, wire.Env)
                env[int(e.stamp)] = {k: list(v) for k, v in e.arrays.items()}
        except Exception:  # noqa: BLE001 - a message of another schema or torn: not part of the run
            continue
    if episode is None or not poses:
        return [], {}
    ids, rate = list(episode.ids), episode.rate_hz
    last: dict[str, wire.Pose] = {}
    last_env: dict = {}
    ticks = []
    for k in sorted(poses):
        last.update(poses[k])
        last_env = env.get(k, last_env)  # the environment as last sent (each tick in real time)
        if not set(ids) <= set(last):
            continue
        ticks.append(
            {
                "tick": k,
                "t": k / rate,
                "pos": [list(last[r].pos) for r in ids],
                "vel": [list(last[r].vel) for r in ids],
                "yaw": [last[r].yaw for r in ids],
                "env": last_env,
                "terms": {},
            }
        )
    first_env: dict = next((t["env"] for t in ticks if t["env"]), {})
    for t in ticks:  # ticks before the first environment message: its first state
        t["env"] = t["env"] or first_env
    meta = {
        "task": episode.task,
        "scenario": dict(episode.scenario),
        "ids": ids,
        "rate_hz": rate,
        "swarm": samples[0][0].split("/")[1],
        "engine": "realtime",
        "source": "lcv record",
    }
    return ticks, meta


def _decode(v: str):
    try:
        return json.loads(v)
    except ValueError:
        return v


class RecordingSource:
    """The world's pose source from a recording: world tick k shows the recording's tick k (pos,
    vel, yaw), so agents get the recorded run's poses again (a lab's motion capture replayed, to
    debug a hardware run offline). Past the recording's end, the last poses stay (``done``)."""

    def __init__(self, rec: Recording, ids: tuple[str, ...], where: str = "recording"):
        from lcv.errors import ConfigError

        if rec.pos.shape[0] == 0:
            raise ConfigError(f"{where}: holds no tick to replay")
        if rec.pos.shape[1] != len(ids):
            raise ConfigError(f"{where}: has {rec.pos.shape[1]} robots; this world has {len(ids)}")
        self.rec, self.k = rec, 0
        self.fresh = np.ones(len(ids), dtype=bool)
        self.yaw = rec.yaw if rec.yaw is not None else np.zeros(rec.pos.shape[:2])

    @property
    def done(self) -> bool:
        return self.k >= self.rec.pos.shape[0] - 1

    def start(self, state) -> None:
        """Put the world at the recording's first tick."""
        state.observe(self.rec.pos[0][None], self.rec.vel[0][None], self.yaw[0][None])

    def step(self, state, commands: np.ndarray, dt: float) -> None:
        self.k = min(self.k + 1, self.rec.pos.shape[0] - 1)
        state.observe(self.rec.pos[self.k][None], self.rec.vel[self.k][None], self.yaw[self.k][None])

    def close(self) -> None:
        pass

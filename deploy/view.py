"""``lcv view --swarm S``: watch a running swarm live in Foxglove.

An observer session (it may receive everything and send nothing) follows the world's episode
announcements (the task and its scenario), every robot's pose, the environment and the e-stop,
and serves them with the Foxglove SDK's WebSocket server (open Foxglove, "Open connection",
``ws://127.0.0.1:8765``): ``/lcv/scene`` (robots with headings, sensing discs, trails, goals,
search points, the e-stop; the same scene the recordings hold, ``world.scene``) and
``/lcv/poses`` (a ``PosesInFrame`` of every robot). A recording is watched by opening its MCAP
file in Foxglove: it has the same channels.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings

import numpy as np

from lcv import tasks, wire
from lcv.errors import LcvError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, StopFlag, WarnOnce, add_zenoh_arguments, decode_or_warn, options_from_args, setup_logging
from lcv.world.scene import FRAME, SCENE_TOPIC, SceneBuilder, pose_msg, timestamp

log = logging.getLogger("lcv.view")
POSES_TOPIC = "/lcv/poses"


class LiveScene:
    """The latest of everything the view draws, written by zenoh callbacks, read by the loop."""

    def __init__(self, bus: Bus, swarm: str):
        self.keys = Keys(swarm)
        self._lock = threading.Lock()
        self._warn = WarnOnce(log)
        self.episode: wire.Episode | None = None
        self.poses: dict[str, tuple[wire.Pose, float]] = {}
        self.env: dict = {}
        self.estop = False
        self.builder: SceneBuilder | None = None
        bus.subscribe(self.keys.episode, self._on_episode)
        bus.subscribe(f"{self.keys.prefix}/world/*/pose", self._on_pose)
        bus.subscribe(self.keys.env, self._on_env)
        bus.subscribe(self.keys.estop, self._on_estop)

    def _on_episode(self, key: str, payload: bytes) -> None:
        ep = decode_or_warn(payload, key, wire.Episode, self._warn)
        if ep is None or (self.episode is not None and ep.episode == self.episode.episode):
            return
        try:
            task = tasks.make(ep.task, ep.scenario)
        except LcvError as e:
            self._warn(key, f"{key}: cannot draw episode {ep.episode}: {e}")
            return
        with self._lock:
            self.episode, self.builder, self.poses = ep, SceneBuilder(task, ep.ids), {}
        log.info("viewing episode %s of %s (%d robots)", ep.episode, task.id, len(ep.ids))

    def _on_pose(self, key: str, payload: bytes) -> None:
        pose = decode_or_warn(payload, key, wire.Pose, self._warn)
        if pose is not None and key.split("/")[-2] == pose.id:
            with self._lock:
                self.poses[pose.id] = (pose, time.monotonic())

    def _on_env(self, key: str, payload: bytes) -> None:
        env = decode_or_warn(payload, key, wire.Env, self._warn)
        if env is not None:
            with self._lock:
                self.env = dict(env.arrays)

    def _on_estop(self, key: str, payload: bytes) -> None:
        e = decode_or_warn(payload, key, wire.Estop, self._warn)
        if e is not None:
            self.estop = e.engaged

    def frame(self, stale_s: float = 0.5):
        """(scene, poses message) now, or None before the first episode and pose."""
        import foxglove.messages as m

        with self._lock:
            ep, builder, poses, env = self.episode, self.builder, dict(self.poses), dict(self.env)
        if ep is None or builder is None or not poses:
            return None
        now = time.monotonic()
        n = len(ep.ids)
        pos, yaw, fresh = np.zeros((n, 2)), np.zeros(n), np.zeros(n, dtype=bool)
        t = 0.0
        for i, rid in enumerate(ep.ids):
            if rid in poses:
                p, at = poses[rid]
                pos[i], yaw[i], fresh[i] = p.pos, p.yaw, now - at <= stale_s
                t = max(t, p.stamp / ep.rate_hz if ep.rate_hz else 0.0)
        scene = builder.update(t, pos, yaw, env, self.estop, fresh)
        poses_msg = m.PosesInFrame(
            timestamp=timestamp(t),
            frame_id=FRAME,
            poses=[pose_msg(pos[i][0], pos[i][1], float(yaw[i])) for i in range(n)],
        )
        return scene, poses_msg


def cmd_view(args) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import foxglove
        from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel

    check_name(args.swarm, "swarm")
    setup_logging("view", args.verbose)
    options = options_from_args(args, role="observer")
    stop = StopFlag().install()
    server = foxglove.start_server(name=f"lcv {args.swarm}", host=args.host, port=args.port)
    scene_ch, poses_ch = SceneUpdateChannel(SCENE_TOPIC), PosesInFrameChannel(POSES_TOPIC)
    print(f"Foxglove: open ws://{args.host}:{server.port} (swarm {args.swarm}; Ctrl-C to stop)", flush=True)
    try:
        with Bus(options) as bus:
            live = LiveScene(bus, args.swarm)
            period = 1.0 / args.rate
            t0 = time.monotonic()
            while not stop.wait(period):
                out = live.frame()
                if out is not None:
                    scene_ch.log(out[0])
                    poses_ch.log(out[1])
                if args.duration and time.monotonic() - t0 >= args.duration:
                    break
    finally:
        server.stop()
    return 0


def register(sub) -> None:
    p = sub.add_parser("view", help="watch a running swarm live in Foxglove (WebSocket server)")
    p.add_argument("--swarm", required=True, help="the swarm to watch")
    p.add_argument("--host", default="127.0.0.1", help="serve on this address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="the WebSocket port (default 8765; 0: any free one)")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="scene updates per second (default 10)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("-v", "--verbose", action="store_true")
    add_zenoh_arguments(p, mode="client")
    p.set_defaults(func=cmd_view, needs=("record",))

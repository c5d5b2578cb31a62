"""Motion capture in: the world's pose source for real robots.

The pipeline (docs/DESIGN.md, "Real robots"): the ``motioncapture`` package (libmotioncapture:
vicon, optitrack, qualisys, vrpn, ...) read in a process of its own, latest frame only, or ROS 2
poses (PoseStamped per rigid body, Odometry per robot) through rclpy, latest per body ->
lab-to-task frame transform (origin, rotation, axis flips; 3-D to 2-D; yaw from the quaternion)
-> plausibility per rigid body (stale, lost, frozen, a jump the robot could not make, a yaw flip)
-> ``MocapSource``, which the real-time world steps like the simulator: a robot without a fresh,
plausible pose is not published (its agent's watchdog then sends zero) and is reported.

Measured with motioncapture 1.1 (DESIGN.md): ``connect()`` to an absent Vicon or OptiTrack server
and ``waitForNextFrame()`` after a server stops both block forever, so the reader connects under
a timeout and the consumer judges freshness by receive time; VRPN without a server returns empty
frames without error (every body then reads as lost).
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lcv.errors import EpisodeError

from .tick import WorldState

log = logging.getLogger("lcv.mocap")


@dataclass(frozen=True)
class FrameTransform:
    """Lab frame -> task frame: flip the lab's x and/or y, rotate by ``rotation_rad``, then shift
    by ``origin_m`` (the lab point that is the task's origin, after flip and rotation).
    The paper's lab flipped both axes (pose = -(x, y)): flip_x = flip_y = True."""

    origin_m: tuple[float, float] = (0.0, 0.0)
    rotation_rad: float = 0.0
    flip_x: bool = False
    flip_y: bool = False

    @property
    def matrix(self) -> np.ndarray:
        """(2, 2): task = matrix @ lab (before the shift)."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        flip = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0])
        return np.array([[c, -s], [s, c]]) @ flip

    def pose(self, position, quaternion) -> tuple[np.ndarray, float]:
        """(pos (2,) [m], yaw [rad]) in the task frame from a lab position (3,) [m] and an
        orientation quaternion (w, x, y, z)."""
        A = self.matrix
        pos = A @ np.asarray(position, dtype=float)[:2] - np.asarray(self.origin_m, dtype=float)
        w, x, y, z = quaternion
        yaw_lab = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        heading = A @ np.array([math.cos(yaw_lab), math.sin(yaw_lab)])
        return pos, math.atan2(heading[1], heading[0])

    def to_lab(self, pos, yaw: float) -> tuple[np.ndarray, float]:
        """The inverse of ``pose``: a task-frame (pos (2,) [m], yaw [rad]) in the lab frame (what
        a mocap system sees; the lab in a box uses it)."""
        A_inv = np.linalg.inv(self.matrix)
        lab = A_inv @ (np.asarray(pos, dtype=float) + np.asarray(self.origin_m, dtype=float))
        heading = A_inv @ np.array([math.cos(yaw), math.sin(yaw)])
        return lab, math.atan2(heading[1], heading[0])

    @classmethod
    def from_spec(cls, m) -> FrameTransform:
        """The transform of an inventory's ``[mocap]`` (an ``lcv.inventory.MocapSpec``)."""
        return cls(
            origin_m=m.origin_m, rotation_rad=math.radians(m.rotation_deg), flip_x="x" in m.flip, flip_y="y" in m.flip
        )


def mocap_source(m, bodies: dict[str, str], ids: tuple[str, ...]) -> MocapSource:
    """The world's pose source for a mocap described by an ``lcv.inventory.MocapSpec``: its client
    connected (under its timeout), the frame transform, the plausibility rules."""
    from lcv.inventory import ROS_POSE_SOURCES

    reader: MocapReader | RosPoseReader
    if m.ros:
        reader = RosPoseReader(m, {b: m.topic.format(body=b) for b in bodies.values()}, ROS_POSE_SOURCES[m.system][0])
    else:
        reader = MocapReader(m.system, m.config(), timeout_s=m.timeout_s)
    return MocapSource(reader, bodies, ids, FrameTransform.from_spec(m), Plausibility(stale_s=m.stale_s))


@dataclass(frozen=True)
class Plausibility:
    """What a real pose looks like. stale_s: no new frame of the body for this long; freeze_s: the
    identical pose repeated for this long [s] (the mocap repeating its last solution: a real one
    jitters by tenths of a millimetre); max_speed_mps: a jump faster than this between frames;
    max_yaw_rate_rps: a heading change faster than this (a flipped solution)."""

    stale_s: float = 0.2
    freeze_s: float = 0.3
    settle_s: float = 0.3
    max_speed_mps: float = 2.0
    max_yaw_rate_rps: float = 20.0


@dataclass
class BodyTrack:
    """One rigid body's recent poses and verdict."""

    pos: np.ndarray | None = None
    yaw: float = 0.0
    t: float = -math.inf
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    same_since: float | None = None  # time of the first frame of a run of identical poses
    settling_until: float = -math.inf  # after a jump or flip: not trusted before this time
    verdict: str = "unseen (no frame of its body yet)"

    def update(self, pos: np.ndarray, yaw: float, t: float, rules: Plausibility) -> str:
        """Take a new measurement at time t [s]; the verdict ("ok" or why not)."""
        if self.pos is not None:
            dt = t - self.t
            if dt <= 0:
                return self.verdict
            step = float(np.hypot(*(pos - self.pos)))
            dyaw = abs(math.remainder(yaw - self.yaw, 2 * math.pi))
            if step == 0.0 and dyaw == 0.0:
                if self.same_since is None:
                    self.same_since = self.t
            else:
                self.same_since = None
            jump = step / dt > rules.max_speed_mps
            if jump or dyaw / dt > rules.max_yaw_rate_rps:
                self.verdict = (
                    f"jumped {step:.3f} m in {dt:.3f} s"
                    if jump
                    else f"flipped: the heading turned {math.degrees(dyaw):.0f} deg"
                )
                # re-anchor: the next frames must agree with this one for settle_s
                self.pos, self.yaw, self.t = pos, yaw, t
                self.settling_until = t + rules.settle_s
                return self.verdict
            self.vel = (pos - self.pos) / dt
        self.pos, self.yaw, self.t = pos, yaw, t
        held = 0.0 if self.same_since is None else t - self.same_since
        if held >= rules.freeze_s:
            self.verdict = f"frozen (the same pose for {held:.2f} s)"
        elif t < self.settling_until:
            self.verdict = f"settling (after a jump or flip, {self.settling_until - t:.2f} s to go)"
        else:
            self.verdict = "ok"
        return self.verdict

    def fresh(self, now: float, rules: Plausibility) -> str:
        """The verdict now: stale if no frame came for stale_s."""
        if self.pos is None:
            return "unseen (no frame of its body yet)"
        if now - self.t > rules.stale_s:
            return f"lost (no pose for {now - self.t:.2f} s)"
        return self.verdict


class MocapReader:
    """The motion-capture client in a process of its own (the library's blocking calls hold the
    GIL, so a thread could not be watched), sending every frame up a pipe; this side keeps the
    latest one with its receive time. ``connect`` fails with an EpisodeError naming the system and
    host after ``timeout_s``, and the client process dies with this one (PR_SET_PDEATHSIG)."""

    def __init__(self, system: str, config: dict[str, str], timeout_s: float = 5.0):
        import multiprocessing

        self.system, self.config = system, dict(config)
        self.bodies: dict[str, tuple[np.ndarray, tuple[float, float, float, float]]] = {}
        self.received = -math.inf  # monotonic time of the latest frame
        self.frames = 0
        self._lock = threading.Lock()
        self._closing = False
        ctx = multiprocessing.get_context("spawn")
        mine, theirs = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_client, args=(system, self.config, theirs), name="mocap", daemon=True)
        self._proc.start()
        theirs.close()
        where = self.config.get("hostname", "?")
        if not mine.poll(timeout_s):  # connect() to an absent server blocks forever: give up on it, loudly
            self.close()
            raise EpisodeError(
                f"motion capture {system} at {where}: no answer within {timeout_s:g} s "
                f"(is the server running and reachable?)"
            )
        first = mine.recv()
        if first[0] == "error":
            self.close()
            raise EpisodeError(f"motion capture {system} at {where}: {first[1]}")
        self._pipe = mine
        threading.Thread(target=self._receive, name="mocap-receive", daemon=True).start()

    def _receive(self) -> None:
        while True:
            try:
                _, frame = self._pipe.recv()
            except (EOFError, OSError):  # the client died: frames stop, every body turns stale
                if not self._closing:
                    log.error("motion capture client stopped")
                return
            bodies = {name: (np.array(p, dtype=float), tuple(q)) for name, (p, q) in frame.items()}
            with self._lock:
                self.bodies, self.received = bodies, time.monotonic()
                self.frames += 1

    def latest(self) -> dict[str, tuple[np.ndarray, tuple, float]]:
        """{body: (position (3,) [m], quaternion (w, x, y, z), receive time [s, monotonic])}."""
        with self._lock:
            return {name: (p, q, self.received) for name, (p, q) in self.bodies.items()}

    def close(self) -> None:
        self._closing = True
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(timeout=5)


def _client(system: str, config: dict[str, str], pipe) -> None:
    """The mocap client process: connect, then send every frame as {body: (position, quaternion)}."""
    import ctypes
    import signal

    ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the world
    try:
        import motioncapture
    except ImportError:
        pipe.send(
            (
                "error",
                "the motioncapture package is not installed on the world's computer (pip install 'lcv-swarm[mocap]')",
            )
        )
        return
    try:
        mc = motioncapture.connect(system, config)
    except Exception as e:  # the library raises RuntimeError with its own message
        pipe.send(("error", str(e)))
        return
    pipe.send(("connected", None))
    while True:
        mc.waitForNextFrame()
        pipe.send(
            (
                "frame",
                {
                    name: (list(b.position), (b.rotation.w, b.rotation.x, b.rotation.y, b.rotation.z))
                    for name, b in mc.rigidBodies.items()
                },
            )
        )


class RosPoseReader:
    """Poses from ROS 2 (``lcv.transport.rclpy_node``): a PoseStamped topic per rigid body (the
    vrpn_mocap / mocap4r2 convention) or an Odometry topic per robot, through a node
    ``lcv_world_poses``; each body keeps its latest pose with its own receive time, so a body whose
    topic goes quiet turns stale on its own. ``topics``: {body: topic}; ``kind``: PoseStamped or
    Odometry. Like ``MocapReader``, it fails with an EpisodeError if ROS 2 does not start."""

    def __init__(self, m, topics: dict[str, str], kind: str):
        from lcv.errors import ConfigError
        from lcv.transport.rclpy_node import RosNode

        try:
            self.node = RosNode(
                "lcv_world_poses", python=m.python, setup=m.ros_setup, domain=m.domain, discovery=m.discovery, rmw=m.rmw
            )
        except ConfigError as e:
            raise EpisodeError(f"motion capture {m.system}: {e}") from None
        self._lock = threading.Lock()
        self.bodies: dict[str, tuple[np.ndarray, tuple, float]] = {}
        self.frames = 0
        qos = {"reliability": m.reliability, "durability": "volatile", "depth": 1}
        for body, topic in topics.items():
            self.node.subscribe(topic, kind, functools.partial(self._on_pose, body), qos)

    def _on_pose(self, body: str, msg: dict, t: float) -> None:
        with self._lock:
            self.bodies[body] = (np.array(msg["position"]), tuple(msg["orientation"]), t)
            self.frames += 1

    def latest(self) -> dict[str, tuple[np.ndarray, tuple, float]]:
        with self._lock:
            return dict(self.bodies)

    def close(self) -> None:
        self.node.close()


class MocapSource:
    """The world's pose source for real robots: ``step`` observes the measured poses of every
    robot whose rigid body has a fresh, plausible pose; the others keep their last pose and are
    reported (``fresh`` is False for them, so the world does not publish a pose for them and their
    agents' watchdogs send zero). ``rejected``: robot -> {kind: ticks}, the kinds: lost, unseen,
    frozen, jumped, flipped, settling."""

    def __init__(
        self,
        reader,
        bodies: dict[str, str],
        ids: tuple[str, ...],
        transform: FrameTransform,
        rules: Plausibility = Plausibility(),
        clock=time.monotonic,
    ):
        self.reader, self.transform, self.rules, self.clock = reader, transform, rules, clock
        missing = [rid for rid in ids if rid not in bodies]
        if missing:
            raise EpisodeError(f"no rigid body named for robot(s) {', '.join(missing)}")
        self.ids, self.bodies = ids, bodies
        self.tracks = {rid: BodyTrack() for rid in ids}
        self.fresh = np.zeros(len(ids), dtype=bool)
        self.rejected: dict[str, Counter] = {rid: Counter() for rid in ids}
        self._seen_t = -math.inf

    def verdicts(self) -> dict[str, str]:
        """Take the latest frame; every robot's verdict ("ok" or why not)."""
        frame = self.reader.latest()
        now = self.clock()
        out = {}
        for rid in self.ids:
            track = self.tracks[rid]
            body = frame.get(self.bodies[rid])
            if body is not None and body[2] > track.t:
                pos, yaw = self.transform.pose(body[0], body[1])
                track.update(pos, yaw, body[2], self.rules)
            out[rid] = track.fresh(now, self.rules)
        return out

    def close(self) -> None:
        self.reader.close()

    def position(self, rid: str) -> np.ndarray | None:
        """Robot ``rid``'s last measured position (2,) [m] in the task frame (None: none yet)."""
        pos = self.tracks[rid].pos
        return None if pos is None else pos.copy()

    def ready(self) -> list[str]:
        """Robots without a fresh, plausible pose (an episode starts only when this is empty)."""
        return [rid for rid, v in self.verdicts().items() if v != "ok"]

    def step(self, state: WorldState, commands: np.ndarray, dt: float) -> None:
        verdicts = self.verdicts()
        for i, rid in enumerate(self.ids):
            ok = verdicts[rid] == "ok"
            if not ok:
                if self.fresh[i] or not self.rejected[rid]:
                    log.warning("robot %s: no plausible pose: %s", rid, verdicts[rid])
                self.rejected[rid][verdicts[rid].split()[0].rstrip(":")] += 1  # by kind: lost, frozen, ...
            self.fresh[i] = ok
        pos, vel, yaw = state.pos[0].copy(), np.zeros_like(state.vel[0]), state.yaw[0].copy()
        for i, rid in enumerate(self.ids):
            track = self.tracks[rid]
            if track.pos is not None:
                pos[i], yaw[i] = track.pos, track.yaw
                vel[i] = track.vel if self.fresh[i] else 0.0
        state.observe(pos[None], vel[None], yaw[None])

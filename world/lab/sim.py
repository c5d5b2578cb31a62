"""The lab in a box: a process that plays the physical lab for rehearsals and tests.

It is what the robots and the motion-capture system would be, and nothing of the swarm: for each
robot of an inventory it runs that robot's ROS 2 side: for an rmw_zenoh robot (driver ``ros2``) a
Zenoh router on the robot's router endpoint, as rmw_zenoh's is, with a ``cmd_vel`` subscriber
declared as an rmw_zenoh node declares it, decoding the Twist bytes as the robot would (attachment
and CDR checked; a malformed sample is dropped and counted, as rmw_zenoh drops it); for a DDS
robot (driver ``rclpy``) a real rclpy node ``<body>_base`` subscribing to its topic. It moves
simulated omni-wheel or differential-drive bases with command latency, an acceleration limit and
the base's own command timeout; and it serves their poses as the inventory's motion capture would:
as an OptiTrack (``natnet.NatNetServer``), or as ROS 2 messages (PoseStamped per body from a
``lab_mocap`` node, or Odometry from each robot's node), in the lab frame of the inventory's
transform, with noise, including scripted occlusions, freezes and jumps.

It writes ``lab.json`` (every 0.5 s and at the end: per robot what it received) and
``lab-commands.jsonl`` (every command a robot received, with its receive time).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from lcv import tasks
from lcv.errors import WireError
from lcv.files import write_json
from lcv.inventory import Inventory, LabSimSpec, RobotSpec
from lcv.transport import StopFlag, ZenohOptions, ros2
from lcv.world.mocap import FrameTransform

from .natnet import BodyFrame, NatNetServer

log = logging.getLogger("lcv.lab")
BODY_HEIGHT_M = 0.1
LAB_DISTRO = "jazzy"  # what the simulated robots run when the inventory says "auto"


@dataclass
class SimBase:
    """One robot's true state in the task frame and its command pipeline. pos: (2,) [m] (for a
    differential drive, the point offset_m ahead of the axle); yaw [rad]; vel: (2,) [m/s]."""

    spec: RobotSpec
    lab: LabSimSpec
    pos: np.ndarray
    yaw: float
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    turn: float = 0.0
    pending: deque = field(default_factory=deque)  # (due time, linear (3,), angular (3,))
    command: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    commanded_at: float = -math.inf

    def receive(self, linear, angular, now: float) -> None:
        self.pending.append((now + self.lab.latency_s, linear, angular))

    def step(self, dt: float, now: float) -> None:
        while self.pending and self.pending[0][0] <= now:
            _, linear, angular = self.pending.popleft()
            self.command, self.commanded_at = (linear, angular), now
        linear, angular = self.command
        if now - self.commanded_at > self.lab.cmd_timeout_s:  # the base's own timeout: stop
            linear, angular = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        max_dv = self.lab.accel_mps2 * dt
        if self.spec.driver.drive == "diff":
            d = self.spec.driver.offset_m
            v_now = c * self.vel[0] + s * self.vel[1]  # the offset point's forward speed
            v = v_now + float(np.clip(linear[0] - v_now, -max_dv, max_dv))
            w = self.turn + float(np.clip(angular[2] - self.turn, -max_dv / d, max_dv / d))
            self.vel = np.array([c * v - s * w * d, s * v + c * w * d])  # velocity of the offset point
            axle = self.pos - d * np.array([c, s]) + v * dt * np.array([c, s])
            self.yaw, self.turn = self.yaw + w * dt, w
            self.pos = axle + d * np.array([math.cos(self.yaw), math.sin(self.yaw)])
        else:
            target = np.array([c * linear[0] - s * linear[1], s * linear[0] + c * linear[1]])
            change = target - self.vel
            norm = float(np.hypot(*change))
            if norm > max_dv:
                change *= max_dv / norm
            self.vel = self.vel + change
            self.pos = self.pos + self.vel * dt
            self.yaw += angular[2] * dt
            self.turn = angular[2]


def moving(command: dict) -> bool:
    """A command that is not zero."""
    return any(command["linear"]) or any(command["angular"])


class Endpoint:
    """A robot's ROS 2 side, whatever the route: what it received (count, zeros, rejected, the
    last command), each command handed to its base and to the lab's command log."""

    key: str | None = None

    def __init__(self, base: SimBase, received: deque):
        self.base, self.received = base, received
        self.count = 0
        self.zeros = 0
        self.rejected: dict[str, int] = {}
        self.last: dict | None = None
        self.graph: dict | None = None  # who publishes to the robot's topic (rclpy robots)

    def take(self, linear, angular, now: float, seq: int | None = None, stamp_ns: int | None = None) -> None:
        self.base.receive(linear, angular, now)
        self.count += 1
        self.last = {
            "t": now,
            "robot": self.base.spec.id,
            "seq": seq,
            "stamp_ns": stamp_ns,
            "linear": list(linear),
            "angular": list(angular),
        }
        self.zeros += not moving(self.last)
        self.received.append(self.last)

    def publish_pose(self, frame: BodyFrame) -> None:
        """Odometry sources: the robot's own node publishes its pose (others: nothing)."""

    def close(self) -> None:
        pass


class RobotEndpoint(Endpoint):
    """An rmw_zenoh robot's ROS 2 side: its router (listening where the inventory says) and its
    cmd_vel subscription, declared with the liveliness tokens an rmw_zenoh node declares."""

    def __init__(self, base: SimBase, received: deque):
        super().__init__(base, received)
        spec = base.spec.driver
        self.distro = LAB_DISTRO if spec.distro == "auto" else spec.distro
        self.stamped = spec.message == "TwistStamped"
        ros = ros2.TWIST_STAMPED if self.stamped else ros2.TWIST
        self.type_hash = ros2.type_hash(ros, self.distro)
        self.session = zenoh.open(ZenohOptions(mode="router", listen=(spec.router,)).config())
        zid = str(self.session.info.zid())
        node, sub = ros2.node_with(
            "MS", spec.domain, zid, f"{base.spec.body}_base", spec.topic, ros2.dds_type(ros), self.type_hash
        )
        self.key = sub.key
        self._handles: list = [
            self.session.liveliness().declare_token(node.token()),
            self.session.liveliness().declare_token(sub.token()),
            self.session.declare_subscriber(self.key, self._on_sample),
        ]

    def _on_sample(self, sample) -> None:
        now = time.monotonic()
        try:
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            seq, stamp_ns, _ = ros2.parse_attachment(att, ros2.gid_size(self.type_hash))
            linear, angular = ros2.twist_from_cdr(sample.payload.to_bytes(), self.stamped)
        except WireError as e:
            reason = str(e).split(":")[0]
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            return
        self.take(linear, angular, now, seq, stamp_ns)

    def close(self) -> None:
        for h in reversed(self._handles):
            h.undeclare()
        self.session.close()


def stamped_pose(frame: BodyFrame, **extra) -> dict:
    """A BodyFrame as the ROS 2 pose message dict (position [m], orientation (w, x, y, z))."""
    qx, qy, qz, qw = frame.quaternion
    return {
        "stamp_ns": time.time_ns(),
        "frame_id": "world",
        "position": list(frame.position),
        "orientation": [qw, qx, qy, qz],
        **extra,
    }


class RclpyRobotEndpoint(Endpoint):
    """A DDS robot's ROS 2 side: a real rclpy node ``<body>_base`` subscribed to its command topic
    (reliable, volatile, depth 10: what a ROS base controller asks for), the receive time taken
    in the node's process. With an Odometry pose source it publishes the robot's odometry too."""

    def __init__(self, base: SimBase, received: deque, lab: LabSimSpec, mocap):
        super().__init__(base, received)
        from lcv.transport.rclpy_node import RELIABLE, RosNode

        spec = base.spec.driver
        self.node = RosNode(
            f"{base.spec.body}_base", python=lab.python, domain=spec.domain, discovery=spec.discovery, rmw=spec.rmw
        )
        self.key = spec.topic
        self.node.subscribe(spec.topic, spec.message, self._on_command)
        self.odom = None
        if mocap.system == "ros2_odometry":
            self.odom = self.node.publisher(
                mocap.topic.format(body=base.spec.body),
                "Odometry",
                RELIABLE,
            )

    def _on_command(self, msg: dict, t: float) -> None:
        if self.count == 0:  # the first command: who sends it, as the ROS graph shows
            threading.Thread(target=self._look_at_graph, daemon=True).start()
        self.take(msg["linear"], msg["angular"], t, stamp_ns=msg.get("stamp_ns"))

    def _look_at_graph(self) -> None:
        try:
            self.graph = self.node.graph(self.base.spec.driver.topic)
        except WireError as e:
            log.warning("lab: %s", e)

    def publish_pose(self, frame: BodyFrame) -> None:
        if self.odom is not None and frame.tracked:
            self.node.send(self.odom, stamped_pose(frame, child_frame_id=f"{self.base.spec.body}/base_link"))

    def close(self) -> None:
        self.node.close()


class RosMocap:
    """A ROS 2 motion capture (vrpn_mocap / mocap4r2 style): a node ``lab_mocap`` publishing one
    PoseStamped topic per rigid body, best effort with depth 5 (SensorDataQoS, vrpn_mocap's
    default, which a reliable subscriber would never hear)."""

    def __init__(self, mocap, bodies: list[str], python: str):
        from lcv.transport.rclpy_node import SENSOR_DATA, RosNode

        self.node = RosNode("lab_mocap", python=python, domain=mocap.domain, discovery=mocap.discovery, rmw=mocap.rmw)
        self.pubs = [self.node.publisher(mocap.topic.format(body=b), "PoseStamped", SENSOR_DATA) for b in bodies]

    def send(self, frame: list[BodyFrame]) -> None:
        for pub, body in zip(self.pubs, frame):
            if body.tracked:
                self.node.send(pub, stamped_pose(body))

    def close(self) -> None:
        self.node.close()


class LabSim:
    """The whole lab: bases, their ROS endpoints, the NatNet server, the scripted faults."""

    def __init__(self, inv: Inventory, out: Path | None = None):
        self.inv, self.out, self.spec = inv, out, inv.lab_sim
        task = tasks.make(inv.task, inv.scenario, where={k: inv.source for k in inv.scenario})
        starts, _ = task.spawn(np.random.default_rng(0))
        self.transform = FrameTransform.from_spec(inv.mocap)
        self.rng = np.random.default_rng(self.spec.seed)
        self.bases = []
        for i, r in enumerate(inv.robots):
            start = r.start or (float(starts[i][0]), float(starts[i][1]), 0.0)
            self.bases.append(SimBase(spec=r, lab=self.spec, pos=np.array(start[:2]), yaw=start[2]))
        self.received: deque = deque()  # commands not yet written to lab-commands.jsonl
        self.endpoints: list[Endpoint] = []
        for b in self.bases:
            if b.spec.driver.kind == "ros2":
                self.endpoints.append(RobotEndpoint(b, self.received))
            elif b.spec.driver.kind == "rclpy":
                self.endpoints.append(RclpyRobotEndpoint(b, self.received, self.spec, inv.mocap))
        self.natnet: NatNetServer | None = None
        self.ros_mocap: RosMocap | None = None
        if inv.mocap.system == "ros2_pose":
            self.ros_mocap = RosMocap(inv.mocap, [r.body for r in inv.robots], self.spec.python)
        elif not inv.mocap.ros:
            port = int(inv.mocap.settings.get("port_command", "1510"))
            self.natnet = NatNetServer(
                {i + 1: r.body for i, r in enumerate(inv.robots)}, host=inv.mocap.hostname, command_port=port
            )
        self.frozen: dict[int, BodyFrame] = {}
        self.first_command_at: float | None = None
        self.events_done: list[dict] = []

    def mocap_frame(self, now: float) -> list[BodyFrame]:
        """What the mocap sees now: each base in the lab frame, with noise and the active faults."""
        active = self._active_events(now)
        frame = []
        for i, b in enumerate(self.bases):
            lab_xy, lab_yaw = self.transform.to_lab(b.pos, b.yaw)
            lab_yaw += self.rng.normal(0, self.spec.noise_yaw_rad)
            lab_xy = lab_xy + self.rng.normal(0, self.spec.noise_m, 2)
            kinds = {e.kind: e for e in active.get(b.spec.id, [])}
            if "jump" in kinds:
                lab_xy = lab_xy + np.array([kinds["jump"].jump_m, 0.0])
            body = BodyFrame(
                i + 1,
                (float(lab_xy[0]), float(lab_xy[1]), BODY_HEIGHT_M),
                (0.0, 0.0, math.sin(lab_yaw / 2), math.cos(lab_yaw / 2)),
                tracked="occlude" not in kinds,
            )
            if "freeze" in kinds:
                body = self.frozen.setdefault(i, body)
            else:
                self.frozen.pop(i, None)
            frame.append(body)
        return frame

    def _active_events(self, now: float) -> dict[str, list]:
        if self.first_command_at is None:
            return {}
        t = now - self.first_command_at
        active: dict[str, list] = {}
        for e in self.spec.events:
            if e.at_s <= t < e.at_s + e.for_s:
                active.setdefault(e.robot, []).append(e)
                note = {"robot": e.robot, "kind": e.kind, "at_s": e.at_s, "for_s": e.for_s}
                if note not in self.events_done:
                    self.events_done.append(note)
                    log.info("lab: %s of %s for %g s", e.kind, e.robot, e.for_s)
        return active

    def run(self, stop: StopFlag, ready: Path | None = None) -> None:
        dt = 1.0 / self.spec.mocap_rate_hz
        if ready is not None:
            write_json(
                ready,
                {
                    "natnet_port": self.natnet.command_port if self.natnet else None,
                    "routers": {b.spec.id: b.spec.driver.router for b in self.bases if b.spec.driver.kind == "ros2"},
                },
            )
        where = (
            f"NatNet on {self.inv.mocap.hostname}:{self.natnet.command_port}"
            if self.natnet
            else f"ROS 2 {self.inv.mocap.system} on {self.inv.mocap.topic}"
        )
        log.info("lab in a box: %d robots, %s", len(self.bases), where)
        next_t, last_summary = time.monotonic(), 0.0
        log_file = open(self.out / "lab-commands.jsonl", "a") if self.out else None
        try:
            while not stop.is_set():
                now = time.monotonic()
                if self.first_command_at is None:  # the episode's start: the first command that moves a robot
                    self.first_command_at = next((c["t"] for c in list(self.received) if moving(c)), None)
                for b in self.bases:
                    b.step(dt, now)
                self.serve_poses(self.mocap_frame(now), now)
                wrote = False
                while self.received and self.first_command_at is not None:
                    rec = self.received.popleft()  # the zenoh threads append, this loop takes
                    if log_file is not None:
                        log_file.write(json.dumps(rec) + "\n")
                        wrote = True
                if wrote and log_file is not None:
                    log_file.flush()
                if self.out is not None and now - last_summary > 0.5:
                    write_json(self.out / "lab.json", self.summary())
                    last_summary = now
                next_t += dt
                stop.wait(max(0.0, next_t - time.monotonic()))
        finally:
            if log_file is not None:
                log_file.close()
            if self.out is not None:
                write_json(self.out / "lab.json", self.summary())

    def serve_poses(self, frame: list[BodyFrame], now: float) -> None:
        """What the lab's motion capture sends of this frame (an occluded body: nothing)."""
        if self.natnet is not None:
            self.natnet.send(frame, int(now * 1e7))
        elif self.ros_mocap is not None:
            self.ros_mocap.send(frame)
        else:  # odometry: each robot's node
            eps = {ep.base.spec.id: ep for ep in self.endpoints}
            for b, body in zip(self.bases, frame):
                if b.spec.id in eps:
                    eps[b.spec.id].publish_pose(body)

    def summary(self) -> dict:
        """Per robot: where it is, what it received (count, zeros, rejected, the last command)."""
        eps = {ep.base.spec.id: ep for ep in self.endpoints}
        robots = {}
        for b in self.bases:
            ep = eps.get(b.spec.id)
            robots[b.spec.id] = {
                "pos": [round(float(v), 4) for v in b.pos],
                "yaw": round(b.yaw, 4),
                "speed_mps": round(float(np.hypot(*b.vel)), 4),
                "received": ep.count if ep else 0,
                "zeros": ep.zeros if ep else 0,
                "rejected": dict(ep.rejected) if ep else {},
                "last": ep.last if ep else None,
                "topic_key": ep.key if ep else None,
                **({"graph": ep.graph} if ep and ep.graph else {}),
            }
        return {"t": time.monotonic(), "robots": robots, "events": self.events_done}

    def close(self) -> None:
        if self.natnet is not None:
            self.natnet.close()
        if self.ros_mocap is not None:
            self.ros_mocap.close()
        for ep in self.endpoints:
            ep.close()

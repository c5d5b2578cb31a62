"""A ROS 2 node in a process of its own, run by path on whichever interpreter has rclpy (the PyPI
wheels in lcv's own environment, or the system Python of a sourced ROS install: Humble's rclpy is
built for Python 3.10, lcv needs 3.11). Standard library and rclpy only: nothing of lcv is
imported, so this file runs where lcv is not installed. ``lcv.transport.rclpy_node`` is the other
end.

Protocol: one JSON object per line. In (stdin):

- ``{"op": "pub", "id": k, "topic": t, "type": T, "qos": Q, "zero_after_s": s}``: a publisher.
  Q's ``reliability`` / ``durability`` / ``depth`` may be "auto": taken from the topic's
  subscriber, which is waited for (the publisher is made once one is seen); a subscriber of
  another type, or QoS that cannot match, is an ``error``.
- ``{"op": "send", "id": k, "msg": M, "t": s}``: publish M on publisher k; a velocity sent at
  monotonic time ``t`` (this machine's clock, the parent's) older than the publisher's
  ``zero_after_s`` when read is dropped, so a backlog is never replayed to a robot.
- ``{"op": "sub", "id": k, "topic": t, "type": T, "qos": Q}``: a subscription (no "auto").
- ``{"op": "graph", "topic": t}``: who publishes and subscribes to t, with their QoS.
- ``{"op": "close"}``: zero every velocity publisher, then exit.

Out (stdout): ``{"ev": "ready", ...}`` once, then ``pub`` (a publisher made, with its QoS and the
subscribers it matched), ``msg`` (a subscription's message, with the monotonic receive time),
``graph``, ``warning``, ``error``.

Safety, whatever the parent does: a velocity publisher sends zero (three times) when stdin closes
(the parent exited or was killed: the kernel closes its end of the pipe), on SIGTERM and on
close; with ``zero_after_s`` it also sends zero once when no command came for that long (the
parent hung). The parent starts this process in a session of its own, so a Ctrl-C or a signal to
the parent's process group reaches the parent alone, which hands its robot back (zeros) and then
closes this one; SIGINT is ignored besides.

Messages: Twist ``{"linear": [x, y, z], "angular": [x, y, z]}`` [m/s], [rad/s]; TwistStamped adds
``"stamp_ns"`` and ``"frame_id"``; PoseStamped ``{"stamp_ns", "frame_id", "position": [x, y, z]
[m], "orientation": [w, x, y, z]}``; Odometry the same plus ``"child_frame_id"``.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

TYPES = {
    "Twist": ("geometry_msgs.msg", "Twist"),
    "TwistStamped": ("geometry_msgs.msg", "TwistStamped"),
    "PoseStamped": ("geometry_msgs.msg", "PoseStamped"),
    "Odometry": ("nav_msgs.msg", "Odometry"),
}
VELOCITY = ("Twist", "TwistStamped")
DEFAULT_QOS = {"reliability": "reliable", "durability": "volatile", "depth": 10}  # rclpy's usual depth-10 profile
ZERO_REPEATS = 3
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"  # what the graph says of an endpoint whose node is not discovered yet
NAME_WAIT_S = 2.0
#: rclpy's major version -> the distribution it ships with (for the PyPI wheels, which set no ROS_DISTRO)
RCLPY_DISTROS = {3: "humble", 4: "iron", 7: "jazzy", 9: "kilted", 10: "rolling"}

_out_lock = threading.Lock()
#: set when this process should zero its robots and exit (stdin closed, stdout gone, SIGTERM)
done = threading.Event()


def emit(event: dict) -> None:
    line = json.dumps(event, separators=(",", ":"))
    try:
        with _out_lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()
    except (OSError, ValueError):  # the parent is gone
        done.set()


def distro(rclpy) -> str:
    if os.environ.get("ROS_DISTRO"):
        return os.environ["ROS_DISTRO"]
    try:
        from importlib.metadata import version

        return RCLPY_DISTROS.get(int(version("ros-rclpy").split(".")[0]), "unknown")
    except Exception:
        return "unknown"


class Child:
    def __init__(self, conf: dict):
        import importlib

        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.rclpy = rclpy
        self.QoSProfile, self.Reliability, self.Durability, self.History = (
            QoSProfile,
            ReliabilityPolicy,
            DurabilityPolicy,
            HistoryPolicy,
        )
        kwargs: dict = {}
        try:
            from rclpy.signals import SignalHandlerOptions

            kwargs["signal_handler_options"] = SignalHandlerOptions.NO
        except ImportError:
            pass
        rclpy.init(**kwargs)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        self.node = rclpy.create_node(conf["node"], namespace=conf.get("namespace") or "")
        self.classes = {}
        for name, (module, cls) in TYPES.items():
            try:
                self.classes[name] = getattr(importlib.import_module(module), cls)
            except ImportError:
                pass  # nav_msgs may be absent: only Odometry needs it
        self.pubs: dict = {}  # id -> [publisher, type, zero_after_s, last send time, last was zero]
        self.lock = threading.Lock()
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        threading.Thread(target=self._spin, daemon=True).start()
        threading.Thread(target=self._watchdog, daemon=True).start()
        emit(
            {
                "ev": "ready",
                "distro": distro(rclpy),
                "rmw": rclpy.utilities.get_rmw_implementation_identifier(),
                "python": sys.version.split()[0],
                "node": self.node.get_fully_qualified_name(),
                "pid": os.getpid(),
            }
        )

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # shutdown
            pass

    # --- QoS
    def qos(self, q: dict):
        p = self.QoSProfile(depth=max(1, int(q.get("depth") or 10)))
        p.history = self.History.KEEP_LAST
        p.reliability = (
            self.Reliability.BEST_EFFORT if q.get("reliability") == "best_effort" else self.Reliability.RELIABLE
        )
        p.durability = (
            self.Durability.TRANSIENT_LOCAL if q.get("durability") == "transient_local" else self.Durability.VOLATILE
        )
        return p

    def describe_qos(self, p) -> dict:
        return {
            "reliability": "best_effort" if p.reliability == self.Reliability.BEST_EFFORT else "reliable",
            "durability": "transient_local" if p.durability == self.Durability.TRANSIENT_LOCAL else "volatile",
            "depth": int(p.depth),
        }

    def endpoints(self, infos) -> list:
        return [
            {
                "node": i.node_name,
                "namespace": i.node_namespace,
                "type": i.topic_type,
                "qos": self.describe_qos(i.qos_profile),
            }
            for i in infos
        ]

    # --- ops
    def op_pub(self, req: dict) -> None:
        threading.Thread(target=self._make_pub, args=(req,), daemon=True).start()

    def _make_pub(self, req: dict) -> None:
        topic, kind, q = req["topic"], req["type"], dict(req.get("qos") or {})
        cls = self.classes.get(kind)
        if cls is None:
            return emit({"ev": "error", "id": req["id"], "message": f"message type {kind} is not installed"})
        auto = [k for k in ("reliability", "durability", "depth") if q.get(k, "auto") == "auto"]
        want = f"{TYPES[kind][0].split('.')[0]}/msg/{kind}"
        subs: list = []
        waited, seen_at = False, None
        while True:  # wait for the robot's subscriber: its type, and its QoS where "auto"
            subs = self.endpoints(self.node.get_subscriptions_info_by_topic(self.node.resolve_topic_name(topic)))
            if subs and seen_at is None:
                seen_at = time.monotonic()
            named = all(s["node"] != UNKNOWN_NODE for s in subs)  # discovery names the node a moment later
            if (subs and named) or (seen_at is not None and time.monotonic() - seen_at > NAME_WAIT_S) or not auto:
                break
            if not waited:
                emit({"ev": "waiting", "id": req["id"], "topic": topic})
                waited = True
            time.sleep(0.1)
        wrong = [s for s in subs if s["type"] != want]
        if wrong:
            return emit({"ev": "error", "id": req["id"], "message": f"{topic} takes {wrong[0]['type']}, not {want}"})
        if subs:
            first = subs[0]["qos"]
            for k in auto:
                if first[k]:  # DDS discovery carries no depth: the graph says 0, keep the default
                    q[k] = first[k]
        q = {
            "reliability": "reliable",
            "durability": "volatile",
            "depth": 10,
            **{k: v for k, v in q.items() if v != "auto"},
        }
        profile = self.qos(q)
        problems = []
        for s in subs:
            ok, why = self.compatible(profile, self.qos(s["qos"]))
            if not ok:
                problems.append(f"{s['namespace'].rstrip('/')}/{s['node']}: {why}")
        pub = self.node.create_publisher(cls, topic, profile)
        with self.lock:
            self.pubs[req["id"]] = [pub, kind, float(req.get("zero_after_s") or 0.0), time.monotonic(), True]
        emit(
            {
                "ev": "pub",
                "id": req["id"],
                "topic": self.node.resolve_topic_name(topic),
                "qos": self.describe_qos(profile),
                "subscribers": subs,
                "incompatible": problems,
            }
        )

    def compatible(self, pub_qos, sub_qos) -> tuple:
        """(compatible, why not): rclpy's own check where it has one, else the two DDS rules."""
        try:
            from rclpy.qos import QoSCompatibility, qos_check_compatible

            level, why = qos_check_compatible(pub_qos, sub_qos)
            return level != QoSCompatibility.ERROR, why
        except ImportError:
            if pub_qos.reliability == self.Reliability.BEST_EFFORT and sub_qos.reliability == self.Reliability.RELIABLE:
                return False, "the subscriber asks for reliable, the publisher is best effort"
            if pub_qos.durability == self.Durability.VOLATILE and sub_qos.durability == self.Durability.TRANSIENT_LOCAL:
                return False, "the subscriber asks for transient local, the publisher is volatile"
            return True, ""

    def op_send(self, req: dict) -> None:
        with self.lock:
            entry = self.pubs.get(req["id"])
        if entry is None:
            return
        pub, kind = entry[0], entry[1]
        zero = kind in VELOCITY and not any(req["msg"].get("linear", ())) and not any(req["msg"].get("angular", ()))
        sent_at = req.get("t")
        if kind in VELOCITY and not zero and isinstance(sent_at, (int, float)) and entry[2] > 0:
            if time.monotonic() - sent_at > entry[2]:  # queued behind a slow read: its time is past
                return
        pub.publish(self.to_ros(kind, req["msg"]))
        with self.lock:
            entry[3], entry[4] = time.monotonic(), zero

    def op_sub(self, req: dict) -> None:
        kind, sid = req["type"], req["id"]
        cls = self.classes.get(kind)
        if cls is None:
            return emit({"ev": "error", "id": sid, "message": f"message type {kind} is not installed"})
        q = {**DEFAULT_QOS, **(req.get("qos") or {})}

        def on_msg(m, sid=sid, kind=kind):
            emit({"ev": "msg", "id": sid, "t": time.monotonic(), "msg": self.from_ros(kind, m)})

        self.node.create_subscription(cls, req["topic"], on_msg, self.qos(q))
        emit({"ev": "sub", "id": sid, "topic": self.node.resolve_topic_name(req["topic"])})

    def op_graph(self, req: dict) -> None:
        name = self.node.resolve_topic_name(req["topic"])
        emit(
            {
                "ev": "graph",
                "topic": name,
                "publishers": self.endpoints(self.node.get_publishers_info_by_topic(name)),
                "subscriptions": self.endpoints(self.node.get_subscriptions_info_by_topic(name)),
            }
        )

    # --- messages
    def to_ros(self, kind: str, d: dict):
        m = self.classes[kind]()
        if kind in VELOCITY:
            t = m.twist if kind == "TwistStamped" else m
            t.linear.x, t.linear.y, t.linear.z = (float(v) for v in d["linear"])
            t.angular.x, t.angular.y, t.angular.z = (float(v) for v in d["angular"])
        else:
            pose = m.pose.pose if kind == "Odometry" else m.pose
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in d["position"])
            w, x, y, z = (float(v) for v in d["orientation"])
            pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = w, x, y, z
            if kind == "Odometry":
                m.child_frame_id = str(d.get("child_frame_id", ""))
        if kind != "Twist":
            ns = int(d.get("stamp_ns", time.time_ns()))
            m.header.stamp.sec, m.header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
            m.header.frame_id = str(d.get("frame_id", ""))
        return m

    def from_ros(self, kind: str, m) -> dict:
        out: dict = {}
        if kind != "Twist":
            out["stamp_ns"] = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            out["frame_id"] = m.header.frame_id
        if kind in VELOCITY:
            t = m.twist if kind == "TwistStamped" else m
            out["linear"] = [t.linear.x, t.linear.y, t.linear.z]
            out["angular"] = [t.angular.x, t.angular.y, t.angular.z]
        else:
            pose = m.pose.pose if kind == "Odometry" else m.pose
            out["position"] = [pose.position.x, pose.position.y, pose.position.z]
            o = pose.orientation
            out["orientation"] = [o.w, o.x, o.y, o.z]
            if kind == "Odometry":
                out["child_frame_id"] = m.child_frame_id
        return out

    # --- safety
    def zero_all(self) -> None:
        with self.lock:
            entries = [e for e in self.pubs.values() if e[1] in VELOCITY]
        zero = {"linear": [0.0, 0.0, 0.0], "angular": [0.0, 0.0, 0.0]}
        for i in range(ZERO_REPEATS):
            for e in entries:
                try:
                    e[0].publish(self.to_ros(e[1], zero))
                except Exception:
                    pass
            time.sleep(0.02 if i < ZERO_REPEATS - 1 else 0.0)

    def _watchdog(self) -> None:
        zero = {"linear": [0.0, 0.0, 0.0], "angular": [0.0, 0.0, 0.0]}
        while True:
            time.sleep(0.01)
            now = time.monotonic()
            with self.lock:
                due = [e for e in self.pubs.values() if e[2] > 0 and not e[4] and now - e[3] > e[2]]
                for e in due:
                    e[4] = True
            for e in due:
                e[0].publish(self.to_ros(e[1], zero))
                emit({"ev": "warning", "message": f"no command for {e[2]:g} s: sent zero"})

    def shutdown(self) -> None:
        """Zero the robots and give DDS a moment to put the zeros on the wire. The process then
        ends with os._exit: tearing rclpy down under a spinning executor can abort in C++."""
        self.zero_all()
        time.sleep(0.1)


def main() -> int:
    conf = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {"node": "lcv"}
    try:
        child = Child(conf)
    except ImportError as e:
        emit({"ev": "error", "message": f"rclpy is not importable by {sys.executable} ({e})"})
        return 3
    except Exception as e:
        emit({"ev": "error", "message": f"ROS 2 did not start: {e}"})
        return 3

    def on_term(signum, frame):
        done.set()

    signal.signal(signal.SIGTERM, on_term)
    ops = {"pub": child.op_pub, "send": child.op_send, "sub": child.op_sub, "graph": child.op_graph}

    def read_stdin() -> None:
        for line in sys.stdin:
            try:
                req = json.loads(line)
                if not isinstance(req, dict):
                    raise ValueError("not an object")
                if req.get("op") == "close":
                    break
                ops[req["op"]](req)
            except Exception as e:  # a bad request is reported, never fatal
                emit({"ev": "error", "message": f"bad request: {e}"})
        done.set()

    threading.Thread(target=read_stdin, daemon=True).start()
    while not done.wait(0.2):
        pass
    child.shutdown()
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())

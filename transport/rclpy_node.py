"""ROS 2 over the lab's own middleware (DDS: Fast DDS, Cyclone DDS; or whatever ``RMW_IMPLEMENTATION``
names) through real rclpy, in a child process (``rclpy_child.py``, run by path).

Why a child process and not ``import rclpy``: the rclpy a robot computer has is its ROS install's,
built for its system Python (Humble: 3.10 on Ubuntu 22.04) while lcv needs 3.11; the child runs on
that interpreter (``python`` in the inventory) with only the standard library and rclpy. On a
computer without ROS, lcv's own interpreter with the PyPI wheels (``pip install
'lcv-swarm[ros2]'``) serves. The pipe is also a safety line: the child zeroes its velocity
publishers when the pipe closes, so an agent killed with SIGKILL still leaves its robot a zero
within milliseconds, not only the robot's own timeout.

One ``RosNode`` is one ROS 2 node: ``publisher`` / ``send``, ``subscribe`` (messages arrive on a
reader thread, checked before they reach a callback), ``graph``. Messages are dicts, described in
``rclpy_child.py``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from lcv.errors import ConfigError, WireError

log = logging.getLogger("lcv.rclpy")
CHILD = Path(__file__).with_name("rclpy_child.py")
TYPES = ("Twist", "TwistStamped", "PoseStamped", "Odometry")
START_TIMEOUT_S = 20.0
RELIABLE = {"reliability": "reliable", "durability": "volatile", "depth": 10}  # what a ROS base asks for
SENSOR_DATA = {"reliability": "best_effort", "durability": "volatile", "depth": 5}  # rclcpp's SensorDataQoS


#: set by the PyPI wheels' ros_wheels_bootstrapper (a .pth file), which re-executes every Python
#: process once with LD_LIBRARY_PATH pointing into its own site-packages
BOOTSTRAPPED = "_ROS_WHEELS_BOOTSTRAP_COMPLETE"


def ros_env(domain: int | None, discovery: str = "", rmw: str = "", python: str = "") -> dict[str, str]:
    """The environment of a ROS 2 child: the domain, the discovery range, the middleware. A child on
    another interpreter gets none of this one's ROS library paths: its own wheels' bootstrapper
    (or its sourced ROS install) sets them."""
    env = dict(os.environ)
    if python and os.path.abspath(python) != os.path.abspath(sys.executable):  # a venv's python links to its base
        env.pop(BOOTSTRAPPED, None)
        mine = os.path.realpath(sys.prefix) + os.sep
        kept = [
            p
            for p in env.get("LD_LIBRARY_PATH", "").split(os.pathsep)
            if p and not (os.path.realpath(p) + os.sep).startswith(mine)
        ]
        if kept:
            env["LD_LIBRARY_PATH"] = os.pathsep.join(kept)
        else:
            env.pop("LD_LIBRARY_PATH", None)
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    if discovery:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery.upper()
    if rmw:
        env["RMW_IMPLEMENTATION"] = rmw
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


SYSTEM_PYTHON = "/usr/bin/python3"  # what a ROS install's Debian packages are built for


def ros_python(python: str, environ=os.environ) -> str:
    """The interpreter of a ROS 2 node: the one named; else, in a sourced ROS install's environment
    (ROS_DISTRO set), the system Python its packages are built for; else this one (with the PyPI
    wheels of ``[ros2]``)."""
    if python:
        return os.path.expanduser(python)
    if environ.get("ROS_DISTRO") and os.path.exists(SYSTEM_PYTHON):
        return SYSTEM_PYTHON
    return sys.executable


def _vec(d: dict, key: str, n: int) -> list[float]:
    v = d.get(key)
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) for x in v):
        raise WireError(f"{key}: expected {n} numbers")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise WireError(f"{key}: not finite")
    return out


def check_message(kind: str, msg) -> dict:
    """A message from the child, checked field by field (a WireError names what is wrong)."""
    if not isinstance(msg, dict):
        raise WireError("message: not an object")
    out: dict = {}
    if kind in ("Twist", "TwistStamped"):
        out = {"linear": _vec(msg, "linear", 3), "angular": _vec(msg, "angular", 3)}
    else:
        out = {"position": _vec(msg, "position", 3), "orientation": _vec(msg, "orientation", 4)}
    if kind != "Twist":
        stamp = msg.get("stamp_ns")
        if not isinstance(stamp, int) or stamp < 0:
            raise WireError("stamp_ns: expected a non-negative integer")
        out["stamp_ns"] = stamp
        out["frame_id"] = str(msg.get("frame_id", ""))
    return out


class RosNode:
    """A ROS 2 node in a child process. ``python``: the interpreter that has rclpy ("" = this
    one); ``setup``: a ROS install's setup script (``/opt/ros/humble/setup.bash``) sourced first;
    ``domain``: ROS_DOMAIN_ID (None: the environment's); ``discovery``: the automatic
    discovery range ("": the environment's); ``rmw``: RMW_IMPLEMENTATION ("": the install's
    default). Raises ConfigError if the node does not come up within ``timeout_s``."""

    def __init__(
        self,
        name: str,
        namespace: str = "",
        python: str = "",
        domain: int | None = None,
        discovery: str = "",
        rmw: str = "",
        setup: str = "",
        timeout_s: float = START_TIMEOUT_S,
    ):
        self.name = name
        self.python = ros_python(python)
        conf = json.dumps({"node": name, "namespace": namespace})
        argv = [self.python, str(CHILD), conf]
        if setup:  # a ROS install's environment, as `source /opt/ros/<distro>/setup.bash` makes it
            if not os.path.isfile(os.path.expanduser(setup)):
                raise ConfigError(f"ROS 2 node {name}: ros_setup {setup}: no such file")
            argv = ["bash", "-c", 'source "$0" && exec "$@"', os.path.expanduser(setup), *argv]
        try:
            self.proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env=ros_env(domain, discovery, rmw, self.python),
                start_new_session=True,  # a signal to our group is ours to handle: we zero, then close it
            )
        except OSError as e:
            raise ConfigError(f"ROS 2 node {name}: cannot run {self.python}: {e.strerror}") from None
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self.info: dict = {}
        self._replies: dict[str, list] = {}
        self._callbacks: dict[int, tuple[str, Callable]] = {}
        self._pub_events: dict[int, threading.Event] = {}
        self.publishers: dict[int, dict] = {}  # id -> the child's "pub" event (QoS, subscribers)
        self.errors: dict[int, str] = {}
        self.rejected = 0
        self._next_id = 0
        self._reader = threading.Thread(target=self._read, name=f"rclpy-{name}", daemon=True)
        self._reader.start()
        if not self._ready.wait(timeout_s) or "error" in self.info:
            why = self.info.get("error", f"no answer within {timeout_s:g} s")
            self.close()
            raise ConfigError(f"ROS 2 node {name} on {self.python}: {why}")
        log.info(
            "ROS 2 node %s: %s, %s, Python %s",
            name,
            self.info.get("distro"),
            self.info.get("rmw"),
            self.info.get("python"),
        )

    # --- the child's output
    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                ev = json.loads(line)
                if not isinstance(ev, dict) or not isinstance(ev.get("ev"), str):
                    raise WireError("not an event")
                self._on_event(ev)
            except (ValueError, WireError, KeyError, TypeError) as e:
                self.rejected += 1
                log.warning("ROS 2 node %s: dropped a line from its process: %s", self.name, e)
        if not self._ready.is_set():
            self.info.setdefault("error", f"its process exited (code {self.proc.poll()})")
            self._ready.set()

    def _on_event(self, ev: dict) -> None:
        kind = ev["ev"]
        if kind == "ready":
            self.info = ev
            self._ready.set()
        elif kind == "msg":
            entry = self._callbacks.get(ev["id"])
            t = ev.get("t")
            if entry is None or not isinstance(t, (int, float)):
                raise WireError("msg: unknown subscription or no receive time")
            entry[1](check_message(entry[0], ev["msg"]), float(t))
        elif kind == "pub":
            self.publishers[ev["id"]] = ev
            for problem in ev.get("incompatible") or ():
                log.error("ROS 2 node %s: %s: QoS incompatible with %s", self.name, ev.get("topic"), problem)
            self._pub_events.setdefault(ev["id"], threading.Event()).set()
        elif kind == "error":
            if "id" in ev:
                self.errors[ev["id"]] = str(ev.get("message"))
                self._pub_events.setdefault(ev["id"], threading.Event()).set()
            elif not self._ready.is_set():
                self.info = {"error": str(ev.get("message"))}
                self._ready.set()
            log.error("ROS 2 node %s: %s", self.name, ev.get("message"))
        elif kind == "warning":
            log.warning("ROS 2 node %s: %s", self.name, ev.get("message"))
        elif kind == "waiting":
            log.warning("ROS 2 node %s: no subscriber on %s yet: waiting for one", self.name, ev.get("topic"))
        elif kind == "graph":
            with self._lock:
                self._replies.setdefault(kind, []).append(ev)
        elif kind == "sub":
            pass  # the subscription exists: nothing waits for it
        else:
            raise WireError(f"unknown event {kind!r}")

    # --- requests
    def _send(self, req: dict) -> None:
        if self.proc.stdin is None or self.proc.poll() is not None:
            raise WireError(f"ROS 2 node {self.name}: its process has exited")
        try:
            self.proc.stdin.write(json.dumps(req, separators=(",", ":")) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError) as e:
            raise WireError(f"ROS 2 node {self.name}: {e}") from None

    def _id(self) -> int:
        with self._lock:
            self._next_id += 1
            return self._next_id

    def publisher(self, topic: str, kind: str, qos: dict, zero_after_s: float = 0.0) -> int:
        """A publisher id; it is made once the topic's subscriber is seen where ``qos`` says
        "auto" (``publisher_ready``)."""
        pid = self._id()
        self._pub_events[pid] = threading.Event()
        self._send({"op": "pub", "id": pid, "topic": topic, "type": kind, "qos": qos, "zero_after_s": zero_after_s})
        return pid

    def publisher_ready(self, pid: int, timeout_s: float = 0.0) -> bool:
        """True once the publisher exists; raises ConfigError if the child refused it."""
        self._pub_events[pid].wait(timeout_s)
        if pid in self.errors:
            raise ConfigError(f"ROS 2 node {self.name}: {self.errors[pid]}")
        return pid in self.publishers

    def send(self, pid: int, msg: dict) -> None:
        """Publish msg; stamped with this moment (monotonic) so the child drops it if it reads it late."""
        self._send({"op": "send", "id": pid, "msg": msg, "t": time.monotonic()})

    def subscribe(self, topic: str, kind: str, callback: Callable[[dict, float], None], qos: dict | None = None) -> int:
        """``callback(message, receive time [s, monotonic])`` on the reader thread, for checked messages."""
        sid = self._id()
        self._callbacks[sid] = (kind, callback)
        self._send({"op": "sub", "id": sid, "topic": topic, "type": kind, "qos": qos or {}})
        return sid

    def graph(self, topic: str, timeout_s: float = 5.0) -> dict:
        """{"publishers": [...], "subscriptions": [...]}: node, namespace, type, qos of each."""
        with self._lock:
            self._replies["graph"] = []
        self._send({"op": "graph", "topic": topic})
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._replies["graph"]:
                    return self._replies["graph"].pop()
            time.sleep(0.01)
        raise WireError(f"ROS 2 node {self.name}: no graph answer within {timeout_s:g} s")

    def close(self, timeout_s: float = 3.0) -> None:
        """Zero the velocity publishers (the child does) and end the child. Closing twice is harmless."""
        if self.proc.poll() is None:
            try:
                self._send({"op": "close"})
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            except (WireError, OSError):
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(timeout=1.0)

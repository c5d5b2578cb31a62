"""Robot drivers: where a robot's command goes besides the wire (the agent's ``VelocityOutput``).

Every driver keeps its robot safe on its own, whatever the agent's loop does: a thread streams
at the driver's control rate the latest command while it is fresh (younger than ``stale_s``) and
zero otherwise, so the robot's own command timeout never has to act; zero goes out at once on
e-stop and, repeated, on close (the agent's stop and exit). Only a killed process leaves the
robot to its own timeout (set it at or below ``stale_s``; README, "Running on robots").

Commands arrive in the task (world) frame; a driver turns them into what its robot takes:
``body_velocity`` (omni-wheel and other holonomic bases: the world velocity rotated by -yaw) or
``unicycle`` (differential drive: the near-identity map about a point ``offset_m`` ahead of the
wheel axle, as Robotarium's rps does; that point is the robot's position).
"""

from __future__ import annotations

import logging
import math
import threading
import time

from lcv import wire
from lcv.errors import ConfigError, WireError
from lcv.inventory import DriverSpec
from lcv.transport import Bus, ZenohOptions, ros2

log = logging.getLogger("lcv.driver")
CLOSE_REPEATS = 3


def body_velocity(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """World-frame velocity [m/s] -> the robot's body frame (x forward, y left)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx + s * vy, -s * vx + c * vy


def unicycle(vx: float, vy: float, yaw: float, offset_m: float) -> tuple[float, float]:
    """World-frame velocity of the point offset_m ahead -> (forward speed [m/s], turn rate [rad/s])."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx + s * vy, (-s * vx + c * vy) / offset_m


def twist(spec: DriverSpec, vx: float, vy: float, yaw: float) -> tuple[tuple, tuple]:
    """A world-frame velocity as the robot's Twist: (linear (3,) [m/s], angular (3,) [rad/s])."""
    if spec.drive == "diff":
        v, w = unicycle(vx, vy, yaw, spec.offset_m)
        return (v, 0.0, 0.0), (0.0, 0.0, w)
    bx, by = body_velocity(vx, vy, yaw)
    return (bx, by, 0.0), (0.0, 0.0, 0.0)


class StreamingDriver:
    """Streams ``emit(vx, vy, yaw)`` at rate_hz: the latest fresh command, else zero."""

    name = "driver"

    def __init__(self, rid: str, rate_hz: float, stale_s: float, clock=time.monotonic):
        self.rid, self.period, self.stale_s, self.clock = rid, 1.0 / rate_hz, stale_s, clock
        self._lock = threading.Lock()
        self._latest: tuple[float, float, float, float] | None = None  # vx, vy, yaw, received
        self._yaw = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.zeros = 0
        self.closed = False
        self._last_error = ""

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-{self.rid}", daemon=True)
        self._thread.start()

    def send(self, cmd: wire.Command, yaw: float | None) -> None:
        with self._lock:
            if yaw is not None:
                self._yaw = yaw
            self._latest = (cmd.vel[0], cmd.vel[1], self._yaw, self.clock())

    def estop(self) -> None:
        """Forget the command and stop the robot now (the stream then sends zero)."""
        with self._lock:
            self._latest = None
        self.stop_now()

    def close(self) -> None:
        """Stop streaming, hand the robot back stopped, let go. Closing twice is harmless."""
        if self.closed:
            return
        self.closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.hand_back()
        self.disconnect()

    def stop_now(self) -> None:
        self._emit_guarded(0.0, 0.0, self._yaw)

    def hand_back(self) -> None:
        """Zero, a few times: the robot must not keep its last command until its own timeout."""
        for _ in range(CLOSE_REPEATS):
            self._emit_guarded(0.0, 0.0, self._yaw)
            time.sleep(min(self.period, 0.05))

    def current(self) -> tuple[float, float, float]:
        """What goes out now: the latest command while fresh, else zero (vx, vy, yaw)."""
        with self._lock:
            latest = self._latest
        if latest is None or self.clock() - latest[3] > self.stale_s:
            return 0.0, 0.0, self._yaw
        return latest[0], latest[1], latest[2]

    def _loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._emit_guarded(*self.current())
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _emit_guarded(self, vx: float, vy: float, yaw: float) -> None:
        try:
            self.emit(vx, vy, yaw)
        except Exception as e:  # a driver failure must be loud but must not kill the agent
            if str(e) != self._last_error:  # once per kind of failure, not at the control rate
                log.warning("robot %s: %s driver failed to send: %s", self.rid, self.name, e)
                self._last_error = str(e)
            return
        self._last_error = ""
        self.sent += 1
        self.zeros += vx == 0.0 and vy == 0.0

    def emit(self, vx: float, vy: float, yaw: float) -> None:
        raise NotImplementedError

    def disconnect(self) -> None:
        pass


class Ros2Twist(StreamingDriver):
    """A geometry_msgs Twist (or TwistStamped) on the robot's ``cmd_vel`` through its rmw_zenoh
    router, exactly as a ROS 2 publisher node would send it (``transport.ros2``). The topic's
    type hash (and so the ROS distribution) is read from the robot's subscriber's liveliness
    token; until a subscriber is seen, nothing is sent and the wait is logged."""

    name = "ros2"

    def __init__(self, rid: str, spec: DriverSpec, stale_s: float, clock=time.monotonic):
        super().__init__(rid, spec.rate_hz, stale_s, clock)
        self.spec = spec
        self.stamped = spec.message == "TwistStamped"
        self.ros_type = ros2.TWIST_STAMPED if self.stamped else ros2.TWIST
        self.bus = Bus(ZenohOptions(mode="client", connect=(spec.router,)))
        self.zid = str(self.bus.session.info.zid())
        self.key: str | None = None
        self.gid = b""
        self.sequence = 0
        self._tokens: list = []
        self._bad_tokens: set[str] = set()
        self._waiting_logged = False
        if spec.distro != "auto":  # a fixed distribution: the key is known without a subscriber
            self._use(ros2.dds_type(self.ros_type), ros2.type_hash(self.ros_type, spec.distro))

    def _use(self, dds: str, type_hash: str) -> None:
        """Publish on the topic with this type and hash; declare our node and publisher tokens."""
        node, pub = ros2.node_with(
            "MP", self.spec.domain, self.zid, f"lcv_agent_{self.rid}", self.spec.topic, dds, type_hash
        )
        self.key, self.gid = pub.key, ros2.gid_for(pub.token(), ros2.gid_size(type_hash))
        self._tokens = [self.bus.token(node.token()), self.bus.token(pub.token())]
        log.info("robot %s: ROS 2 %s on %s via %s", self.rid, self.spec.message, self.key, self.spec.router)

    def discover(self, timeout_s: float = 0.5) -> ros2.Endpoint | None:
        """The robot's subscriber to our topic, from the ROS graph's liveliness tokens."""
        want = self.spec.topic.strip("/")
        for token in self.bus.alive_now(f"{ros2.ADMIN_SPACE}/{self.spec.domain}/**", timeout_s=timeout_s):
            try:
                ep = ros2.Endpoint.parse(token)
                kind = ros2.ros_type(ep.dds_type) if ep.kind == "MS" and ep.topic.strip("/") == want else None
            except WireError as e:  # a token of another format (or a rogue one) is skipped, not fatal
                self._warn_token(token, str(e))
                continue
            if kind is not None:
                if kind != self.ros_type:
                    raise ConfigError(
                        f"robot {self.rid}: {self.spec.topic} takes {kind}, the inventory says {self.ros_type}"
                    )
                return ep
        return None

    def _warn_token(self, token: str, why: str) -> None:
        if token not in self._bad_tokens:
            self._bad_tokens.add(token)
            log.warning("robot %s: ignored a liveliness token: %s", self.rid, why)

    def emit(self, vx: float, vy: float, yaw: float) -> None:
        if self.key is None:
            ep = self.discover()
            if ep is None:
                if not self._waiting_logged:
                    log.warning(
                        "robot %s: no ROS 2 subscriber on %s via %s yet: not driving",
                        self.rid,
                        self.spec.topic,
                        self.spec.router,
                    )
                    self._waiting_logged = True
                raise WireError("no subscriber yet")
            self._use(ep.dds_type, ep.type_hash)
        linear, angular = twist(self.spec, vx, vy, yaw)
        now_ns = time.time_ns()
        payload = ros2.twist_cdr(linear, angular, self.stamped, now_ns, self.spec.frame_id)
        self.sequence += 1
        assert self.key is not None
        self.bus.publisher(self.key, reliable=True).put(
            payload, attachment=ros2.attachment(self.sequence, now_ns, self.gid)
        )

    def hand_back(self) -> None:
        if self.key is not None:  # a robot that was never reached has nothing to zero
            super().hand_back()

    def disconnect(self) -> None:
        self.bus.close()


class RclpyTwist(StreamingDriver):
    """A geometry_msgs Twist (or TwistStamped) on the robot's topic through real rclpy, on the
    lab's ROS 2 middleware (DDS unless ``rmw`` says otherwise): a ROS 2 node named
    ``lcv_agent_<id>`` in a child process (``transport.rclpy_node``), on the interpreter that has
    rclpy. QoS "auto" is the robot's subscriber's, read from the ROS graph; until a subscriber is
    seen nothing is sent and the wait is logged; a subscriber of another type, or QoS that cannot
    match, is an error in the agent's log. Besides this stream's own zeros, the child sends zero
    when this process dies (its pipe closes) and when no command came for ``stale_s``."""

    name = "rclpy"

    def __init__(self, rid: str, spec: DriverSpec, stale_s: float, clock=time.monotonic):
        super().__init__(rid, spec.rate_hz, stale_s, clock)
        from lcv.transport.rclpy_node import RosNode

        self.spec = spec
        self.node = RosNode(
            f"lcv_agent_{rid}",
            namespace=spec.namespace,
            python=spec.python,
            setup=spec.ros_setup,
            domain=spec.domain,
            discovery=spec.discovery,
            rmw=spec.rmw,
        )
        qos = {"reliability": spec.reliability, "durability": spec.durability, "depth": spec.depth or "auto"}
        self.pub = self.node.publisher(spec.topic, spec.message, qos, zero_after_s=stale_s)

    def emit(self, vx: float, vy: float, yaw: float) -> None:
        if not self.node.publisher_ready(self.pub):
            raise WireError("no subscriber yet")
        linear, angular = twist(self.spec, vx, vy, yaw)
        msg: dict = {"linear": list(linear), "angular": list(angular)}
        if self.spec.message == "TwistStamped":
            msg.update(stamp_ns=time.time_ns(), frame_id=self.spec.frame_id)
        self.node.send(self.pub, msg)

    def hand_back(self) -> None:
        try:
            reached = self.node.publisher_ready(self.pub)
        except ConfigError:  # refused (the wrong type): logged when it happened
            reached = False
        if reached:  # a robot that was never reached has nothing to zero
            super().hand_back()

    def disconnect(self) -> None:
        self.node.close()


class CrazyflieDriver(StreamingDriver):
    """A Crazyflie through cflib: take off to height_m on the first fresh command, stream
    world-frame velocity setpoints (zero: hover) at the control rate, hand back to the
    high-level commander and land on close; e-stop cuts the motors through the supervisor.
    ``cf``: a cflib ``Crazyflie`` (linked) or anything with its commander, high_level_commander
    and supervisor."""

    name = "crazyflie"

    def __init__(self, rid: str, spec: DriverSpec, stale_s: float, cf=None, clock=time.monotonic):
        super().__init__(rid, spec.rate_hz, stale_s, clock)
        self.spec = spec
        self.cf = cf if cf is not None else connect_crazyflie(spec.uri)
        self.phase = "ground"
        self._airborne_at = math.inf

    def emit(self, vx: float, vy: float, yaw: float) -> None:
        now = self.clock()
        if self.phase == "ground":
            if vx == 0.0 and vy == 0.0:
                return  # nothing to do yet: stay on the ground
            self.cf.high_level_commander.takeoff(self.spec.height_m, self.spec.takeoff_s)
            self.phase, self._airborne_at = "takeoff", now + self.spec.takeoff_s
            return
        if self.phase == "takeoff" and now >= self._airborne_at:
            self.phase = "flying"
        if self.phase == "flying":
            self.cf.commander.send_velocity_world_setpoint(vx, vy, 0.0, 0.0)

    def stop_now(self) -> None:
        self.cf.supervisor.send_emergency_stop()
        self.phase = "stopped"

    def hand_back(self) -> None:
        if self.phase in ("takeoff", "flying"):
            self.cf.commander.send_notify_setpoint_stop()
            self.cf.high_level_commander.land(0.0, self.spec.land_s)
            self.phase = "landed"
            time.sleep(self.spec.land_s)  # the link must stay up while the high-level commander lands

    def disconnect(self) -> None:
        close = getattr(self.cf, "close_link", None)
        if close is not None:
            close()


def connect_crazyflie(uri: str):
    """A linked cflib Crazyflie (needs ``pip install 'lcv-swarm[crazyflie]'`` and a radio)."""
    from lcv.extras import require

    require("crazyflie", what="the crazyflie driver")
    import cflib.crtp
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    cflib.crtp.init_drivers()
    scf = SyncCrazyflie(uri, cf=Crazyflie(rw_cache="/tmp/lcv-cf-cache"))
    try:
        scf.open_link()
    except Exception as e:
        raise ConfigError(f"crazyflie {uri}: cannot open the link: {e}") from None
    return scf.cf


def make_driver(rid: str, spec: DriverSpec, stale_s: float) -> StreamingDriver | None:
    """The driver an inventory entry names (None for kind = "none"), started."""
    driver: StreamingDriver
    if spec.kind == "none":
        return None
    if spec.kind == "ros2":
        driver = Ros2Twist(rid, spec, stale_s)
    elif spec.kind == "rclpy":
        driver = RclpyTwist(rid, spec, stale_s)
    elif spec.kind == "crazyflie":
        driver = CrazyflieDriver(rid, spec, stale_s)
    else:  # the inventory checked the kind
        raise ConfigError(f"robot {rid}: unknown driver {spec.kind!r}")
    driver.start()
    return driver

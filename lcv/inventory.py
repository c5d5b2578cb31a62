"""The lab inventory: which robots exist, how each is driven, where the mocap and the world are.

One TOML file (``examples/lab.toml`` is the paper's hardware swap) read by ``lcv up --inventory``,
the world (mocap system, frame transform, rigid bodies), every agent (its driver, top speed) and
the lab in a box (the same file plays against a simulated lab). Every key is checked; an error
names the file and the key. A resolved copy (``Inventory.to_json``, ports filled in for a lab in a
box) is written beside a run's results and is what its processes read.

    task = "antipodal-lab"
    [world]   listen = "tls/0.0.0.0:7448", rate_hz = 10
    [mocap]   system = "optitrack", hostname = "192.168.1.10", flip = "xy", rotation_deg = 0,
              origin_m = [0, 0], stale_s = 0.2, settings = { port_command = "1510" }
    [arena]   geofence_m = 1.2
    [[robots]] id = "r0", body = "robot1", host = "robot1", max_speed_mps = 0.1, radius_m = 0.08
      [robots.driver] kind = "ros2", router = "tcp/127.0.0.1:7447", topic = "/robot1/cmd_vel",
                      drive = "omni" | "diff", offset_m = 0.05, message = "Twist", distro = "auto"
    [lab_sim] latency_s, noise_m, accel_mps2, cmd_timeout_s, mocap_rate_hz,
              events = [{ at_s = 5, robot = "r0", kind = "occlude" | "freeze" | "jump", for_s = 1 }]
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from .config import check_keys, read_toml
from .errors import ConfigError, did_you_mean
from .keys import check_name

DRIVERS = ("ros2", "rclpy", "crazyflie", "none")
ROS_DRIVERS = ("ros2", "rclpy")  # a geometry_msgs Twist: through rmw_zenoh, or through rclpy (DDS)
#: the systems the motioncapture package (1.1, PyPI's wheel) connects to; any other name it
#: refuses with "Unknown motion capture type!" only when the world starts (mock: its test source)
MOCAP_SYSTEMS = ("optitrack", "vicon", "qualisys", "vrpn", "mock", "ros2_pose", "ros2_odometry")
#: ROS 2 pose sources (through rclpy) -> (message, the default topic of a body)
ROS_POSE_SOURCES = {
    "ros2_pose": ("PoseStamped", "/vrpn_mocap/{body}/pose"),
    "ros2_odometry": ("Odometry", "/{body}/odom"),
}
PATH_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-/~")
DRIVES = ("omni", "diff")
RELIABILITY = ("auto", "reliable", "best_effort")  # ROS 2 QoS; auto: the other side's
DURABILITY = ("auto", "volatile", "transient_local")
DISCOVERY = ("", "localhost", "subnet", "off")  # ROS_AUTOMATIC_DISCOVERY_RANGE; "": the environment's
EVENTS = ("occlude", "freeze", "jump")
ROS_ROUTER = "tcp/127.0.0.1:7447"  # rmw_zenoh's router on the robot computer (Zenoh's default port)
WORLD_LISTEN = "tls/0.0.0.0:7448"  # not 7447: a base station running ROS has rmw_zenoh's router there


def _get(table: dict, key: str, kind, default, where: str):
    """table[key] checked against kind (a type or tuple of types); default if absent."""
    if key not in table:
        return default
    value = table[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise ConfigError(f"{where}.{key}: must be {names}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}.{key}: {value} is not a finite number")
    return value


def _positive(table: dict, key: str, default, where: str, allow_zero: bool = False):
    value = _get(table, key, (int, float), default, where)
    if value is not None and (value < 0 or (value == 0 and not allow_zero)):
        raise ConfigError(f"{where}.{key}: must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return None if value is None else float(value)


def _choice(table: dict, key: str, choices, default, where: str) -> str:
    value = _get(table, key, str, default, where)
    if value not in choices:
        close = did_you_mean(value, choices)
        raise ConfigError(
            f"{where}.{key}: {value!r} is not one of {', '.join(choices)}" + (close if "did" in close else "")
        )
    return value


@dataclass(frozen=True)
class DriverSpec:
    """How a robot is driven. kind: ros2 (a geometry_msgs Twist through the robot's rmw_zenoh
    router), rclpy (a Twist through real rclpy on the lab's middleware, DDS by default), crazyflie
    (cflib) or none (the wire only). rate_hz: the driver streams at this rate."""

    kind: str = "none"
    rate_hz: float = 20.0
    # ros2
    router: str = ROS_ROUTER
    domain: int = 0
    topic: str = ""
    message: str = "Twist"  # or TwistStamped
    drive: str = "omni"  # omni: body-frame (vx, vy); diff: unicycle (v, w) about a point offset_m ahead
    offset_m: float = 0.05
    distro: str = "auto"  # auto: the type hash from the robot's subscriber's liveliness token
    frame_id: str = ""
    # rclpy (topic, message, drive, offset_m, frame_id, domain as above)
    namespace: str = ""  # the agent's node namespace
    reliability: str = "auto"  # auto: the robot's subscriber's; reliable | best_effort
    durability: str = "auto"  # auto: the subscriber's; volatile | transient_local
    depth: int = 0  # 0: the subscriber's where the graph says, else 10
    python: str = ""  # the interpreter with rclpy ("": /usr/bin/python3 in a sourced ROS install, else the agent's)
    ros_setup: str = ""  # a ROS install's setup script, sourced for the node (/opt/ros/humble/setup.bash)
    rmw: str = ""  # RMW_IMPLEMENTATION ("": the install's default, Fast DDS)
    discovery: str = ""  # ROS_AUTOMATIC_DISCOVERY_RANGE: localhost | subnet | off ("": the environment's)
    # crazyflie
    uri: str = ""
    height_m: float = 0.5
    takeoff_s: float = 2.0
    land_s: float = 2.0

    KEYS = (
        "kind",
        "rate_hz",
        "router",
        "domain",
        "topic",
        "message",
        "drive",
        "offset_m",
        "distro",
        "frame_id",
        "namespace",
        "reliability",
        "durability",
        "depth",
        "python",
        "ros_setup",
        "rmw",
        "discovery",
        "uri",
        "height_m",
        "takeoff_s",
        "land_s",
    )

    @classmethod
    def parse(cls, t: dict, where: str, body: str) -> DriverSpec:
        check_keys(t, cls.KEYS, where)
        kind = _choice(t, "kind", DRIVERS, "none", where)
        d = cls(
            kind=kind,
            rate_hz=_positive(t, "rate_hz", 20.0, where),
            router=_get(t, "router", str, ROS_ROUTER, where),
            domain=_get(t, "domain", int, 0, where),
            topic=_get(t, "topic", str, f"/{body}/cmd_vel", where),
            message=_choice(t, "message", ("Twist", "TwistStamped"), "Twist", where),
            drive=_choice(t, "drive", DRIVES, "omni", where),
            offset_m=_positive(t, "offset_m", 0.05, where),
            distro=_choice(t, "distro", ("auto", "humble", "jazzy", "kilted", "rolling"), "auto", where),
            frame_id=_get(t, "frame_id", str, "", where),
            namespace=_get(t, "namespace", str, "", where),
            reliability=_choice(t, "reliability", RELIABILITY, "auto", where),
            durability=_choice(t, "durability", DURABILITY, "auto", where),
            depth=_get(t, "depth", int, 0, where),
            python=_get(t, "python", str, "", where),
            ros_setup=_get(t, "ros_setup", str, "", where),
            rmw=_get(t, "rmw", str, "", where),
            discovery=_choice(t, "discovery", DISCOVERY, "", where),
            uri=_get(t, "uri", str, "", where),
            height_m=_positive(t, "height_m", 0.5, where),
            takeoff_s=_positive(t, "takeoff_s", 2.0, where),
            land_s=_positive(t, "land_s", 2.0, where),
        )
        if kind == "ros2" and not d.router.startswith(("tcp/", "udp/", "tls/", "quic/", "unixsock-stream/")):
            raise ConfigError(f"{where}.router: {d.router!r} is not a Zenoh endpoint (e.g. {ROS_ROUTER})")
        if d.depth < 0:
            raise ConfigError(f"{where}.depth: must be >= 0 (0: the subscriber's), got {d.depth}")
        if kind in ROS_DRIVERS and not d.topic.startswith("/"):
            raise ConfigError(f"{where}.topic: {d.topic!r} must be an absolute ROS topic (/name/cmd_vel)")
        if kind == "crazyflie" and not d.uri:
            raise ConfigError(f"{where}.uri: a crazyflie driver needs its radio uri (radio://0/80/2M/E7E7E7E7E7)")
        if not 0 <= d.domain <= 232:
            raise ConfigError(f"{where}.domain: ROS domain ids are 0-232, got {d.domain}")
        return d


@dataclass(frozen=True)
class RobotSpec:
    """One robot: its id in the swarm, its rigid body in the mocap, the computer it runs on, its
    top speed [m/s] and radius [m] (None: the task's), its driver; start: where the lab in a box
    places it (x, y [m], yaw [rad], task frame; None: the task's start)."""

    id: str
    body: str
    host: str = "localhost"
    max_speed_mps: float | None = None
    radius_m: float | None = None
    driver: DriverSpec = DriverSpec()
    start: tuple[float, float, float] | None = None

    KEYS = ("id", "body", "host", "max_speed_mps", "radius_m", "driver", "start")

    @classmethod
    def parse(cls, t: dict, where: str) -> RobotSpec:
        check_keys(t, cls.KEYS, where)
        rid = _get(t, "id", str, None, where)
        if rid is None:
            raise ConfigError(f"{where}: every robot needs an id")
        check_name(rid, f"{where}.id")
        body = _get(t, "body", str, rid, where)
        start = _get(t, "start", list, None, where)
        if start is not None and (
            len(start) not in (2, 3) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in start)
        ):
            raise ConfigError(f"{where}.start: expected [x, y] or [x, y, yaw], got {start!r}")
        return cls(
            id=rid,
            body=body,
            host=_get(t, "host", str, "localhost", where),
            max_speed_mps=_positive(t, "max_speed_mps", None, where),
            radius_m=_positive(t, "radius_m", None, where),
            driver=DriverSpec.parse(_get(t, "driver", dict, {}, where), f"{where}.driver", body),
            start=None
            if start is None
            else (float(start[0]), float(start[1]), float(start[2]) if len(start) == 3 else 0.0),
        )


@dataclass(frozen=True)
class MocapSpec:
    """The motion-capture system (a motioncapture backend, or a ROS 2 pose source: PoseStamped per
    rigid body, ``ros2_pose``, or Odometry per robot, ``ros2_odometry``) and the transform from
    its frame to the task's. ROS 2 sources: ``topic`` with ``{body}`` for the body's name, and
    the domain, discovery range, middleware and interpreter as for the rclpy driver."""

    system: str = "optitrack"
    hostname: str = "127.0.0.1"
    settings: dict = field(default_factory=dict)  # more motioncapture settings (strings)
    flip: str = ""
    rotation_deg: float = 0.0
    origin_m: tuple[float, float] = (0.0, 0.0)
    stale_s: float = 0.2
    timeout_s: float = 5.0
    topic: str = ""  # ROS 2 sources ("": the convention of the system, ROS_POSE_SOURCES)
    reliability: str = "best_effort"  # ROS 2 sources: best effort matches every publisher
    domain: int = 0
    discovery: str = ""
    rmw: str = ""
    python: str = ""
    ros_setup: str = ""

    KEYS = (
        "system",
        "hostname",
        "settings",
        "flip",
        "rotation_deg",
        "origin_m",
        "stale_s",
        "timeout_s",
        "topic",
        "reliability",
        "domain",
        "discovery",
        "rmw",
        "python",
        "ros_setup",
    )

    @classmethod
    def parse(cls, t: dict, where: str) -> MocapSpec:
        check_keys(t, cls.KEYS, where)
        flip = _get(t, "flip", str, "", where)
        if set(flip) - set("xy"):
            raise ConfigError(f"{where}.flip: {flip!r}: name the lab axes to flip, x, y or xy")
        origin = _get(t, "origin_m", list, [0.0, 0.0], where)
        if len(origin) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin):
            raise ConfigError(f"{where}.origin_m: expected [x, y] in metres, got {origin!r}")
        settings = _get(t, "settings", dict, {}, where)
        system = _choice(t, "system", MOCAP_SYSTEMS, "optitrack", where)
        topic = _get(t, "topic", str, ROS_POSE_SOURCES.get(system, ("", ""))[1], where)
        if system in ROS_POSE_SOURCES and (not topic.startswith("/") or "{body}" not in topic):
            raise ConfigError(f"{where}.topic: {topic!r} must be an absolute ROS topic with {{body}} in it")
        domain = _get(t, "domain", int, 0, where)
        if not 0 <= domain <= 232:
            raise ConfigError(f"{where}.domain: ROS domain ids are 0-232, got {domain}")
        return cls(
            system=system,
            hostname=_get(t, "hostname", str, "127.0.0.1", where),
            settings={str(k): str(v) for k, v in settings.items()},
            flip=flip,
            rotation_deg=float(_get(t, "rotation_deg", (int, float), 0.0, where)),
            origin_m=(float(origin[0]), float(origin[1])),
            stale_s=_positive(t, "stale_s", 0.2, where),
            timeout_s=_positive(t, "timeout_s", 5.0, where),
            topic=topic,
            reliability=_choice(t, "reliability", RELIABILITY[1:], "best_effort", where),
            domain=domain,
            discovery=_choice(t, "discovery", DISCOVERY, "", where),
            rmw=_get(t, "rmw", str, "", where),
            python=_get(t, "python", str, "", where),
            ros_setup=_get(t, "ros_setup", str, "", where),
        )

    @property
    def ros(self) -> bool:
        """A ROS 2 pose source (rclpy), not a motioncapture backend."""
        return self.system in ROS_POSE_SOURCES

    def config(self) -> dict[str, str]:
        """The motioncapture.connect settings."""
        return {"hostname": self.hostname, **self.settings}


@dataclass(frozen=True)
class LabEvent:
    """A scripted fault of the lab in a box: at_s [s] after the first command that moves a robot, for_s long."""

    at_s: float
    robot: str
    kind: str
    for_s: float = 1.0
    jump_m: float = 0.5


@dataclass(frozen=True)
class LabSimSpec:
    """The simulated lab: command latency [s], pose noise [m] and [rad], acceleration limit
    [m/s^2], the robots' own command timeout [s] (what a ROS base does when commands stop),
    the mocap frame rate [Hz], scripted faults, and a seed."""

    latency_s: float = 0.02
    noise_m: float = 0.0005
    noise_yaw_rad: float = 0.002
    accel_mps2: float = 1.0
    cmd_timeout_s: float = 0.5
    mocap_rate_hz: float = 100.0
    events: tuple[LabEvent, ...] = ()
    seed: int = 0
    python: str = ""  # the interpreter of the ROS 2 robot nodes of rclpy robots ("": this one)

    KEYS = (
        "latency_s",
        "noise_m",
        "noise_yaw_rad",
        "accel_mps2",
        "cmd_timeout_s",
        "mocap_rate_hz",
        "events",
        "seed",
        "python",
    )

    @classmethod
    def parse(cls, t: dict, where: str, ids) -> LabSimSpec:
        check_keys(t, cls.KEYS, where)
        events = []
        for i, e in enumerate(_get(t, "events", list, [], where)):
            w = f"{where}.events[{i}]"
            if not isinstance(e, dict):
                raise ConfigError(f"{w}: expected a table {{ at_s, robot, kind, for_s }}")
            check_keys(e, ("at_s", "robot", "kind", "for_s", "jump_m"), w)
            robot = _get(e, "robot", str, "", w)
            if robot not in ids:
                raise ConfigError(f"{w}.robot: {robot!r} is not a robot of this inventory ({', '.join(ids)})")
            events.append(
                LabEvent(
                    at_s=_positive(e, "at_s", 0.0, w, allow_zero=True),
                    robot=robot,
                    kind=_choice(e, "kind", EVENTS, "", w),
                    for_s=_positive(e, "for_s", 1.0, w),
                    jump_m=_positive(e, "jump_m", 0.5, w),
                )
            )
        return cls(
            latency_s=_positive(t, "latency_s", 0.02, where, allow_zero=True),
            noise_m=_positive(t, "noise_m", 0.0005, where, allow_zero=True),
            noise_yaw_rad=_positive(t, "noise_yaw_rad", 0.002, where, allow_zero=True),
            accel_mps2=_positive(t, "accel_mps2", 1.0, where),
            cmd_timeout_s=_positive(t, "cmd_timeout_s", 0.5, where),
            mocap_rate_hz=_positive(t, "mocap_rate_hz", 100.0, where),
            events=tuple(events),
            seed=_get(t, "seed", int, 0, where),
            python=_get(t, "python", str, "", where),
        )


@dataclass(frozen=True)
class HostSpec:
    """A robot computer as ``lcv deploy`` reaches it over SSH: its address and port, the user and
    private key, its Python (3.11 or later), and the folder the project is installed into."""

    name: str
    address: str = ""
    port: int = 22
    user: str = "root"
    key: str = "~/.ssh/id_ed25519"
    python: str = "python3"
    dir: str = "lcv-swarm"  # relative to the user's home

    KEYS = ("address", "port", "user", "key", "python", "dir")

    @classmethod
    def parse(cls, name: str, t: dict, where: str) -> HostSpec:
        check_keys(t, cls.KEYS, where)
        port = _get(t, "port", int, 22, where)
        if not 0 < port < 65536:
            raise ConfigError(f"{where}.port: {port} is not a TCP port")
        spec = cls(
            name=name,
            address=_get(t, "address", str, name, where),
            port=port,
            user=_get(t, "user", str, "root", where),
            key=_get(t, "key", str, "~/.ssh/id_ed25519", where),
            python=_get(t, "python", str, "python3", where),
            dir=_get(t, "dir", str, "lcv-swarm", where),
        )
        for key in ("dir", "python"):  # they go into the robot's shell: plain paths only
            value = getattr(spec, key)
            if not value or not set(value) <= PATH_CHARS or value.startswith("-"):
                raise ConfigError(f"{where}.{key}: {value!r}: use a plain path (letters, digits, . _ - / ~)")
        return spec


@dataclass(frozen=True)
class DeploySpec:
    """How a lab is deployed: the swarm's name, the identities folder (``lcv pki init``; made by
    ``lcv deploy install`` when absent; relative to the inventory), the SSH known-hosts file the
    robot computers' host keys are checked against (never skipped)."""

    swarm: str = "lab"
    pki: str = "lab-pki"
    known_hosts: str = "~/.ssh/known_hosts"

    KEYS = ("swarm", "pki", "known_hosts")

    @classmethod
    def parse(cls, t: dict, where: str) -> DeploySpec:
        check_keys(t, cls.KEYS, where)
        swarm = _get(t, "swarm", str, "lab", where)
        check_name(swarm, f"{where}.swarm")
        return cls(
            swarm=swarm,
            pki=_get(t, "pki", str, "lab-pki", where),
            known_hosts=_get(t, "known_hosts", str, "~/.ssh/known_hosts", where),
        )


@dataclass(frozen=True)
class Inventory:
    """A whole lab (see the module docstring). ``source``: the file it was read from."""

    task: str
    robots: tuple[RobotSpec, ...]
    mocap: MocapSpec = MocapSpec()
    world_listen: str = WORLD_LISTEN
    world_host: str = "localhost"
    rate_hz: float | None = None
    geofence_m: float | None = None
    lab_sim: LabSimSpec = LabSimSpec()
    scenario: dict = field(default_factory=dict)  # --set values for the task
    world_address: str = "127.0.0.1"  # how the robot computers reach the base station
    hosts: dict = field(default_factory=dict)  # name -> HostSpec
    deploy: DeploySpec = DeploySpec()
    source: str = ""

    TOP = ("task", "scenario", "world", "mocap", "arena", "robots", "lab_sim", "hosts", "deploy")

    @property
    def world_port(self) -> int:
        """The port of ``world.listen`` (checked when the inventory is read)."""
        return int(self.world_listen.rsplit(":", 1)[-1])

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    def robot(self, rid: str) -> RobotSpec:
        for r in self.robots:
            if r.id == rid:
                return r
        raise ConfigError(f"{self.source}: no robot {rid!r} in the inventory ({', '.join(self.ids)})")

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> Inventory:
        check_keys(d, cls.TOP, where)
        robots_t = _get(d, "robots", list, [], where)
        if not robots_t:
            raise ConfigError(f"{where}: no [[robots]]: an inventory names at least one robot")
        robots = tuple(
            RobotSpec.parse(r if isinstance(r, dict) else {"?": r}, f"{where}: robots[{i}]")
            for i, r in enumerate(robots_t)
        )
        for what in ("id", "body"):
            values = [getattr(r, what) for r in robots]
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise ConfigError(f"{where}: robots share the {what} {dup[0]!r}; each needs its own")
        world = _get(d, "world", dict, {}, where)
        check_keys(world, ("listen", "host", "address", "rate_hz"), f"{where}: world")
        hosts_t = _get(d, "hosts", dict, {}, where)
        hosts = {}
        for name, t in hosts_t.items():
            check_name(name, f"{where}: hosts.{name}")
            if not isinstance(t, dict):
                raise ConfigError(f"{where}: hosts.{name}: expected a table (address, user, key, ...)")
            hosts[name] = HostSpec.parse(name, t, f"{where}: hosts.{name}")
        arena = _get(d, "arena", dict, {}, where)
        check_keys(arena, ("geofence_m",), f"{where}: arena")
        scenario = _get(d, "scenario", dict, {}, where)
        ids = tuple(r.id for r in robots)
        listen = _get(world, "listen", str, WORLD_LISTEN, f"{where}: world")
        port = listen.rsplit(":", 1)[-1]
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"{where}: world.listen {listen!r}: expected an endpoint tls/HOST:PORT")
        return cls(
            task=_get(d, "task", str, "antipodal-lab", where),
            robots=robots,
            mocap=MocapSpec.parse(_get(d, "mocap", dict, {}, where), f"{where}: mocap"),
            world_listen=listen,
            world_host=_get(world, "host", str, "localhost", f"{where}: world"),
            rate_hz=_positive(world, "rate_hz", None, f"{where}: world"),
            geofence_m=_positive(arena, "geofence_m", None, f"{where}: arena"),
            lab_sim=LabSimSpec.parse(_get(d, "lab_sim", dict, {}, where), f"{where}: lab_sim", ids),
            scenario=dict(scenario),
            world_address=_get(world, "address", str, "127.0.0.1", f"{where}: world"),
            hosts=hosts,
            deploy=DeploySpec.parse(_get(d, "deploy", dict, {}, where), f"{where}: deploy"),
            source=where,
        )

    def to_json(self) -> str:
        """The resolved inventory as JSON (what a run's processes read; ``load`` reads it back)."""
        d = asdict(self)
        d.pop("source")
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str, where: str) -> Inventory:
        try:
            d = json.loads(text)
            robots = tuple(
                RobotSpec(
                    **{
                        **r,
                        "driver": DriverSpec(**r["driver"]),
                        "start": None if r["start"] is None else tuple(r["start"]),
                    }
                )
                for r in d.pop("robots")
            )
            lab = d.pop("lab_sim")
            lab = LabSimSpec(**{**lab, "events": tuple(LabEvent(**e) for e in lab["events"])})
            mocap = d.pop("mocap")
            mocap = MocapSpec(**{**mocap, "origin_m": tuple(mocap["origin_m"])})
            hosts = {k: HostSpec(**v) for k, v in d.pop("hosts").items()}
            deploy = DeploySpec(**d.pop("deploy"))
            return cls(**d, robots=robots, lab_sim=lab, mocap=mocap, hosts=hosts, deploy=deploy, source=where)
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{where}: not a resolved inventory ({type(e).__name__}: {e})") from None

    def host(self, name: str) -> HostSpec:
        """A robot computer by name ([hosts.NAME], or the name as its address with the defaults)."""
        return self.hosts.get(name) or HostSpec(name=name, address=name)

    def robots_on(self) -> dict[str, list[RobotSpec]]:
        """host name -> the robots that run on it, in inventory order."""
        out: dict[str, list[RobotSpec]] = {}
        for r in self.robots:
            out.setdefault(r.host, []).append(r)
        return out

    def relative(self, path: str) -> Path:
        """A path of the inventory (e.g. deploy.pki): ~ expanded, relative to the inventory's folder."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path(self.source).parent / p

    def with_robot(self, rid: str, **changes) -> Inventory:
        return replace(self, robots=tuple(replace(r, **changes) if r.id == rid else r for r in self.robots))


def load(path: str | Path) -> Inventory:
    """An inventory from its TOML file (or the resolved JSON copy a run writes)."""
    path = Path(path)
    if path.suffix == ".json":
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
        return Inventory.from_json(text, str(path))
    return Inventory.from_dict(read_toml(path), str(path))

"""The ROS 2 Twist driver: bytes, keys, tokens and attachment as rmw_zenoh has them, through real
Zenoh sessions to a robot's stand-in (the lab in a box's robot endpoint)."""

from __future__ import annotations

import math
import struct
import time
from collections import deque

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from lcv import wire
from lcv.agent.drivers import Ros2Twist, body_velocity, unicycle
from lcv.errors import WireError
from lcv.inventory import DriverSpec, LabSimSpec, RobotSpec
from lcv.transport import free_endpoint, ros2
from lcv.world.lab.sim import RobotEndpoint, SimBase

# geometry_msgs/msg/Twist's type hash as `ros2 topic info -v` prints it on Jazzy (ROS's golden value)
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
VELOCITIES = [(0.0, 0.0, 0.0), (0.1, -0.05, 0.0), (-1e-9, 3.25, 1e3), (0.07071, 0.07071, -0.5)]


def reference_twist(linear, angular, stamped=False, sec=0, nanosec=0, frame_id=""):
    """The ROS message tools' serialization (rosbags, its own API), independent of transport.ros2."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    V = ts.types["geometry_msgs/msg/Vector3"]
    tw = ts.types["geometry_msgs/msg/Twist"](linear=V(*linear), angular=V(*angular))
    if not stamped:
        return ts.serialize_cdr(tw, "geometry_msgs/msg/Twist")
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    msg = ts.types["geometry_msgs/msg/TwistStamped"](
        header=H(stamp=T(sec=sec, nanosec=nanosec), frame_id=frame_id), twist=tw
    )
    return ts.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped")


@pytest.mark.parametrize("v", VELOCITIES)
def test_twist_bytes_equal_the_ros_serialization(v):
    linear, angular = (v[0], v[1], 0.0), (0.0, 0.0, v[2])
    ours = ros2.twist_cdr(linear, angular)
    assert ours == bytes(reference_twist(linear, angular))
    assert ours == b"\x00\x01\x00\x00" + struct.pack("<6d", *linear, *angular)  # CDR LE, six doubles
    assert ros2.twist_from_cdr(ours) == (linear, angular)
    stamped = ros2.twist_cdr(linear, angular, stamped=True, stamp_ns=12 * 10**9 + 345, frame_id="omni1")
    assert stamped == bytes(reference_twist(linear, angular, True, 12, 345, "omni1"))
    # header: int32 sec, uint32 nanosec, string (uint32 length with NUL, bytes, NUL), padded to 8
    head = struct.pack("<iI", 12, 345) + struct.pack("<I", 6) + b"omni1\0"
    head += b"\0" * (-len(head) % 8)
    assert stamped == b"\x00\x01\x00\x00" + head + struct.pack("<6d", *linear, *angular)
    assert ros2.twist_from_cdr(stamped, stamped=True) == (linear, angular)


def test_malformed_twists_are_refused():
    with pytest.raises(WireError, match="little-endian"):
        ros2.twist_from_cdr(b"\x00\x00\x00\x00" + bytes(48))
    with pytest.raises(WireError, match="not a Twist"):
        ros2.twist_from_cdr(b"\x00\x01\x00\x00" + bytes(10))


def test_keys_and_liveliness_tokens_have_rmw_zenohs_format():
    dds = ros2.dds_type(ros2.TWIST)
    assert dds == "geometry_msgs::msg::dds_::Twist_" and ros2.ros_type(dds) == ros2.TWIST
    assert ros2.type_hash(ros2.TWIST, "jazzy") == TWIST_HASH
    assert ros2.type_hash(ros2.TWIST, "humble") == "TypeHashNotSupported"
    assert ros2.topic_key(0, "/omni1/cmd_vel", dds, TWIST_HASH) == f"0/omni1/cmd_vel/{dds}/{TWIST_HASH}"
    # a subscription token as rmw_zenoh's Entity builds it: 13 parts, '/' inside a part as '%'
    token = f"@ros2_lv/3/aa11bb22/7/16/MS/%/%/omni1_base/%omni1%cmd_vel/{dds}/{TWIST_HASH}/::,:,:,:,,"
    ep = ros2.Endpoint.parse(token)
    assert (ep.domain, ep.kind, ep.enclave, ep.namespace, ep.node) == (3, "MS", "/", "/", "omni1_base")
    assert (ep.topic, ep.dds_type, ep.type_hash) == ("/omni1/cmd_vel", dds, TWIST_HASH)
    assert ep.token() == token and ep.key == f"3/omni1/cmd_vel/{dds}/{TWIST_HASH}"
    node = ros2.Endpoint.parse("@ros2_lv/0/aa11bb22/7/7/NN/%/%robots/omni1_base")
    assert node.kind == "NN" and node.namespace == "/robots" and node.token().endswith("/NN/%/%robots/omni1_base")
    for bad in (
        "@ros2_lv/0/q1w2e3r4t5y6/MP/_/talker/dds_::std_msgs::msg::String/2:1:2,10",  # pre-Zenoh-1.0
        f"@ros2_lv/0/z/7/16/MS/%/%/n/%t/{dds}",
        "lcv/s/alive/robot/r0/x",
    ):
        with pytest.raises(WireError):
            ros2.Endpoint.parse(bad)


def test_attachment_is_zenoh_ext_serialization_of_sequence_stamp_gid():
    gid = bytes(range(16))
    att = ros2.attachment(7, -123, gid)
    assert att == struct.pack("<qq", 7, -123) + b"\x10" + gid  # int64, int64, LEB128 length + uint8s
    assert ros2.parse_attachment(att, 16) == (7, -123, gid)
    with pytest.raises(WireError, match="this distribution's is 24"):
        ros2.parse_attachment(att, 24)  # Humble's GID is 24 bytes: a Jazzy attachment is refused
    with pytest.raises(WireError, match="without an attachment"):
        ros2.parse_attachment(None, 16)
    with pytest.raises(WireError):
        ros2.parse_attachment(att[:20], 16)


def test_body_frame_and_unicycle_maps():
    assert body_velocity(0.1, 0.0, math.pi / 2) == pytest.approx((0.0, -0.1))
    assert body_velocity(0.0, 0.1, math.pi / 2) == pytest.approx((0.1, 0.0))
    v, w = unicycle(0.0, 0.1, 0.0, 0.05)  # sideways at the offset point: turn, do not drive
    assert (v, w) == pytest.approx((0.0, 2.0))
    # the simulated differential drive, commanded through the map, moves its offset point as asked
    spec = RobotSpec(id="r0", body="b", driver=DriverSpec(kind="ros2", drive="diff", offset_m=0.05))
    base = SimBase(spec=spec, lab=LabSimSpec(latency_s=0.0, accel_mps2=1e6), pos=np.zeros(2), yaw=0.3)
    want = np.array([0.06, -0.08])
    for k in range(50):
        v, w = unicycle(*want, base.yaw, 0.05)
        base.receive((v, 0.0, 0.0), (0.0, 0.0, w), k * 0.01)
        base.step(0.01, k * 0.01)
        if k > 0:
            assert base.vel == pytest.approx(want, abs=1e-9)
    assert base.pos == pytest.approx(want * 0.5, abs=0.01)


def lab_robot(distro: str, message: str, drive: str) -> tuple[RobotEndpoint, DriverSpec]:
    spec = DriverSpec(
        kind="ros2",
        router=free_endpoint(),
        topic="/omni1/cmd_vel",
        message=message,
        drive=drive,
        distro=distro,
        rate_hz=50.0,
    )
    base = SimBase(
        spec=RobotSpec(id="r0", body="omni1", driver=spec), lab=LabSimSpec(latency_s=0.0), pos=np.zeros(2), yaw=0.0
    )
    return RobotEndpoint(base, deque()), spec


STRAY = "@ros2_lv/0/ab/1/2/MS/%/%/rogue/%omni1%cmd_vel/NotAType/x/::,:,:,:,,"


@pytest.mark.slow  # a real Zenoh router
def test_a_stray_token_does_not_stop_the_driver_finding_the_robot():
    import zenoh

    from lcv.transport import ZenohOptions

    spec = DriverSpec(kind="ros2", router=free_endpoint(), topic="/omni1/cmd_vel")
    router = zenoh.open(ZenohOptions(mode="router", listen=(spec.router,)).config())
    driver = Ros2Twist("r0", spec, stale_s=0.3)
    try:
        stray = router.liveliness().declare_token(STRAY)
        assert driver.discover() is None  # skipped, with a warning; not an error
        real = ros2.Endpoint(
            domain=0,
            zid="cd",
            nid="0",
            id="10",
            kind="MS",
            enclave="/",
            namespace="/",
            node="omni1_base",
            topic="/omni1/cmd_vel",
            dds_type=ros2.dds_type(ros2.TWIST),
            type_hash=TWIST_HASH,
        )
        token = router.liveliness().declare_token(real.token())
        found = driver.discover()
        assert found is not None and found.key == real.key
        token.undeclare()
        stray.undeclare()
    finally:
        driver.disconnect()
        router.close()


def wait_for(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.slow  # real Zenoh sessions and a router
@pytest.mark.parametrize("distro,message,drive", [("humble", "Twist", "omni"), ("jazzy", "TwistStamped", "diff")])
def test_the_driver_finds_the_robots_subscriber_and_drives_it_byte_exact(distro, message, drive):
    """Through a real Zenoh router: the driver reads type and hash from the robot's liveliness token
    (Humble: no hash, 24-byte GIDs), its samples reach the robot's subscriber, which accepts the
    attachment as rmw_zenoh would; the bytes equal the ROS serialization; stale and close send zero."""
    import zenoh

    from lcv.transport import ZenohOptions

    robot, spec = lab_robot(distro, message, drive)
    captured: list = []
    tap = zenoh.open(ZenohOptions(mode="client", connect=(spec.router,)).config())
    # a stray token on the robot's graph, for the same topic but not an rmw_zenoh type: ignored
    stray = tap.liveliness().declare_token(STRAY)
    tap_sub = tap.declare_subscriber(
        robot.key,
        lambda s: captured.append(
            (s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None)
        ),
    )
    driver = Ros2Twist("r0", spec, stale_s=0.3)
    try:
        driver.start()
        yaw = math.pi / 2
        for _ in range(20):
            driver.send(
                wire.Command(id="r0", episode="e", tick=1, vel=(0.1, 0.0), version=0, stamp=0.0, realtime=True), yaw
            )
            time.sleep(0.02)
        assert wait_for(lambda: robot.count > 5), f"the robot received {robot.count} samples, rejected {robot.rejected}"
        assert driver.key == robot.key and (distro == "humble") == ("TypeHashNotSupported" in robot.key)
        assert robot.rejected == {}
        omni = ((0.0, -0.1, 0.0), (0.0, 0.0, 0.0))  # body frame: the world's +x is the robot's right
        diff = ((0.0, 0.0, 0.0), (0.0, 0.0, -2.0))  # the offset point moves sideways: turn in place
        linear, angular = omni if drive == "omni" else diff
        assert robot.last["linear"] == pytest.approx(linear, abs=1e-12)
        assert robot.last["angular"] == pytest.approx(angular, abs=1e-12)
        payload, att = next(
            c
            for c in captured
            if any(ros2.twist_from_cdr(c[0], message == "TwistStamped")[0])
            or any(ros2.twist_from_cdr(c[0], message == "TwistStamped")[1])
        )
        seq, stamp_ns, gid = ros2.parse_attachment(att, 24 if distro == "humble" else 16)
        want = ros2.twist_from_cdr(payload, message == "TwistStamped")
        if message == "Twist":
            assert payload == bytes(reference_twist(*want))
        else:
            assert payload == bytes(reference_twist(*want, True, stamp_ns // 10**9, stamp_ns % 10**9))
        assert want[0] == pytest.approx(linear, abs=1e-12) and want[1] == pytest.approx(angular, abs=1e-12)
        n = robot.zeros
        assert wait_for(lambda: robot.zeros > n + 3, 2.0), "no zeros once the commands went stale"
        assert robot.last["linear"] == [0.0, 0.0, 0.0]
        sent = robot.count
        driver.send(
            wire.Command(id="r0", episode="e", tick=2, vel=(0.1, 0.1), version=0, stamp=0.0, realtime=True), yaw
        )
        driver.close()
        assert wait_for(lambda: robot.count >= sent + 3)
        assert robot.last["linear"] == [0.0, 0.0, 0.0] and robot.last["angular"] == [0.0, 0.0, 0.0]
    finally:
        driver.close()
        stray.undeclare()
        tap_sub.undeclare()
        tap.close()
        robot.close()

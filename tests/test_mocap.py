"""The motion-capture pose pipeline: frame transform, plausibility (lost, frozen, jump, yaw
flip), the world's source, and the real motioncapture client against absent servers."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.errors import EpisodeError
from lcv.transport.memory import MemoryBus, MemoryNetwork
from lcv.world.batch import spawns
from lcv.world.mocap import FrameTransform, MocapReader, MocapSource, Plausibility
from lcv.world.realtime import RealtimeWorld
from lcv.world.tick import WorldState

LAB = tasks.get("antipodal-lab")


def quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def test_the_papers_flip_turns_lab_poses_and_headings_half_round():
    t = FrameTransform(flip_x=True, flip_y=True)
    pos, yaw = t.pose((1.0, 2.0, 0.3), quat(0.0))
    assert pos.tolist() == [-1.0, -2.0] and yaw == pytest.approx(math.pi)
    rot = FrameTransform(rotation_rad=math.pi / 2, origin_m=(1.0, 0.0))
    pos, yaw = rot.pose((1.0, 0.0, 0.0), quat(0.25))
    np.testing.assert_allclose(pos, [-1.0, 1.0], atol=1e-12)
    assert yaw == pytest.approx(0.25 + math.pi / 2)
    mirror = FrameTransform(flip_y=True)
    assert mirror.pose((0.0, 0.0, 0.0), quat(0.3))[1] == pytest.approx(-0.3)


@pytest.mark.parametrize(
    "t",
    [
        FrameTransform(flip_x=True, flip_y=True),
        FrameTransform(flip_y=True),
        FrameTransform(rotation_rad=0.7, origin_m=(1.5, -0.2), flip_x=True),
    ],
)
def test_to_lab_is_the_inverse_of_pose(t):
    """What the lab in a box shows the mocap is what the world turns back into the task frame."""
    for pos, yaw in (((0.3, -1.2), 0.4), ((-2.0, 0.5), -2.9)):
        lab, lab_yaw = t.to_lab(pos, yaw)
        back, back_yaw = t.pose((*lab, 0.1), quat(lab_yaw))
        np.testing.assert_allclose(back, pos, atol=1e-12)
        assert math.remainder(back_yaw - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


class FakeReader:
    """Frames as a test dictates: {body: (position, quaternion)} at a monotonic time."""

    def __init__(self):
        self.bodies: dict = {}
        self.received = -math.inf

    def show(self, t: float, **bodies):
        self.bodies, self.received = {k: (np.array(v[0], dtype=float), v[1]) for k, v in bodies.items()}, t

    def latest(self):
        return {k: (p, q, self.received) for k, (p, q) in self.bodies.items()}


def source(reader, now):
    return MocapSource(
        reader,
        {"r0": "cf0", "r1": "cf1"},
        ("r0", "r1"),
        FrameTransform(),
        Plausibility(stale_s=0.2, freeze_s=0.05, settle_s=0.015, max_speed_mps=1.0, max_yaw_rate_rps=10.0),
        clock=lambda: now[0],
    )


def test_lost_frozen_jumping_and_flipped_bodies_are_caught_and_recover():
    r, now = FakeReader(), [0.0]
    s = source(r, now)
    assert s.ready() == ["r0", "r1"]  # never seen: no episode may start
    t = 0.0
    for k in range(3):  # both tracked, moving
        t += 0.01
        now[0] = t
        r.show(t, cf0=((0.001 * k, 0.0, 0.0), quat(0.0)), cf1=((1.0, 0.001 * k, 0.0), quat(0.0)))
        v = s.verdicts()
    assert v == {"r0": "ok", "r1": "ok"}
    t += 0.01
    r.show(t, cf0=((0.003, 0.0, 0.0), quat(0.0)))  # r1 occluded
    now[0] = t + 0.3
    v = s.verdicts()
    assert v["r0"].startswith("lost")  # its last frame is 0.3 s old too (stale after 0.2 s)
    assert v["r1"].startswith("lost")
    t = now[0]
    for k in range(8):  # r1 frozen: the same pose again and again
        t += 0.01
        now[0] = t
        r.show(t, cf0=((0.003 + 0.001 * k, 0.0, 0.0), quat(0.0)), cf1=((1.0, 0.5, 0.0), quat(0.0)))
        v = s.verdicts()
    assert v["r0"] == "ok" and v["r1"].startswith("frozen")
    t += 0.01
    now[0] = t
    r.show(t, cf0=((0.5, 0.0, 0.0), quat(0.0)), cf1=((1.0, 0.5, 0.0), quat(0.0)))  # r0 jumps 0.5 m in 10 ms
    assert s.verdicts()["r0"].startswith("jumped")
    for k in range(1, 4):  # consistent frames again: trusted again
        t += 0.01
        now[0] = t
        r.show(t, cf0=((0.5 + 0.001 * k, 0.0, 0.0), quat(0.0)), cf1=((1.0, 0.5 + 0.001 * k, 0.0), quat(0.0)))
        v = s.verdicts()
    assert v == {"r0": "ok", "r1": "ok"}
    t += 0.01
    now[0] = t
    r.show(t, cf0=((0.504, 0.0, 0.0), quat(math.pi)), cf1=((1.0, 0.504, 0.0), quat(0.0)))  # a flipped solution
    assert s.verdicts()["r0"].startswith("flipped")


def test_the_world_publishes_only_robots_with_a_plausible_pose():
    r, now = FakeReader(), [10.0]
    s = source(r, now)
    task = tasks.make("antipodal-lab", {})
    net = MemoryNetwork()
    world = RealtimeWorld(
        MemoryBus(net), "m", task, ("r0", "r1"), WorldState(task, *spawns(task, [0])), rate_hz=10.0, source=s
    )
    r.show(10.0, cf0=((-1.0, 0.0, 0.0), quat(0.5)))  # cf1 not tracked
    s.step(world.state, np.zeros((2, 2)), 0.1)
    world._publish(1)
    poses = [wire.decode(p, k, wire.Pose) for k, p in net.puts if "/pose" in k]
    assert [p.id for p in poses] == ["r0"] and poses[0].yaw == pytest.approx(0.5)
    assert s.rejected["r1"] == {"unseen": 1}


def test_connecting_to_an_absent_vicon_is_a_clear_error_within_the_timeout():
    pytest.importorskip("motioncapture")
    t0 = time.monotonic()
    with pytest.raises(EpisodeError, match="vicon at 127.0.0.1: no answer within 1 s"):
        MocapReader("vicon", {"hostname": "127.0.0.1"}, timeout_s=1.0)
    assert time.monotonic() - t0 < 3.0


def test_vrpn_without_a_server_gives_empty_frames_and_every_robot_reads_as_unseen():
    pytest.importorskip("motioncapture")
    reader = MocapReader("vrpn", {"hostname": "127.0.0.1"}, timeout_s=5.0)
    deadline = time.monotonic() + 5
    while reader.frames < 5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert reader.frames >= 5 and reader.latest() == {}
    try:
        s = MocapSource(reader, {"r0": "cf0", "r1": "cf1"}, ("r0", "r1"), FrameTransform())
        assert s.ready() == ["r0", "r1"]
    finally:
        reader.close()


@pytest.mark.slow
@pytest.mark.parametrize(
    "system, fragment",
    [
        ("vrpn", "no fresh, plausible pose after 2 s for r0, r1"),
        ("vicon", "motion capture vicon at 127.0.0.1: no answer within 2 s"),
    ],
)
def test_a_world_on_motion_capture_without_its_bodies_refuses_to_start(system, fragment):
    """A real world process: no episode starts until every robot has a fresh, plausible pose,
    and an absent server is a clear error within the timeout, not a hang."""
    from lcv.transport import free_endpoint
    from tests.helpers import run_cli

    t0 = time.monotonic()
    r = run_cli(
        "world",
        "--swarm",
        "mc",
        "--task",
        "antipodal-lab",
        "--realtime",
        "--insecure",
        "--listen",
        free_endpoint(),
        "--mocap",
        system,
        "--mocap-timeout",
        2,
        "--wait",
        2,
        timeout=60,
    )
    assert r.returncode == 1, r.stderr
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 20


@pytest.mark.slow
def test_a_world_without_the_motioncapture_package_says_how_to_install_it(tmp_path):
    """motioncapture is an optional extra (the world's computer needs it, robots do not): a world
    asked for motion capture without it names the install command. A stand-in package that fails
    to import as an absent one does takes the real one's place."""
    import os

    from lcv.transport import free_endpoint
    from tests.helpers import run_cli

    (tmp_path / "motioncapture").mkdir()
    (tmp_path / "motioncapture" / "__init__.py").write_text(
        "raise ImportError(\"No module named 'motioncapture'\", name='motioncapture')\n"
    )
    r = run_cli(
        "world",
        "--swarm",
        "mc",
        "--task",
        "antipodal-lab",
        "--realtime",
        "--insecure",
        "--listen",
        free_endpoint(),
        "--mocap",
        "optitrack",
        "--mocap-timeout",
        2,
        "--wait",
        2,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(tmp_path)),
    )
    assert r.returncode == 1, r.stderr
    assert "motioncapture package is not installed" in r.stderr, r.stderr
    assert "pip install 'lcv-swarm[mocap]'" in r.stderr and "Traceback" not in r.stderr

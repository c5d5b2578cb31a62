"""ROS 2 over DDS through real rclpy (the PyPI wheels: Kilted in this environment, Jazzy in a venv
the cross-distribution test makes): the rclpy driver against real rclpy robot nodes, ROS 2 pose
sources (PoseStamped per body, Odometry per robot), the paper's swap through the lab in a box over
Fast DDS, the e-stop and a killed agent as the robot nodes see them, the graph, and bad input.

Every test has a ROS_DOMAIN_ID of its own and keeps discovery on this machine."""

from __future__ import annotations

import fcntl
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lcv import inventory, tasks, wire
from lcv.deploy import lab
from lcv.deploy.estop import set_estop
from lcv.errors import ConfigError, WireError
from lcv.inventory import DriverSpec, LabEvent
from lcv.transport.rclpy_node import RosNode, check_message
from lcv.world.realtime import estop_intervals
from tests.helpers import lab_swarm, run_cli

WHEELS = platform.machine() == "x86_64" and sys.version_info[:2] in ((3, 11), (3, 12))
rclpy_here = pytest.mark.skipif(not WHEELS, reason="rclpy's PyPI wheels exist for x86_64 CPython 3.11 and 3.12 only")
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab-ros2.toml"
JAZZY = ("ros-rclpy[fastrtps]==7.1.6", "ros-geometry-msgs==5.3.6", "ros-nav-msgs==5.3.6")
_domains = iter(range(20))


def domain() -> int:
    """A ROS domain of this test's own (xdist workers apart by 40)."""
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
    return 100 + 40 * (worker % 3) + next(_domains)


def local(**kw) -> dict:
    return {"domain": domain(), "discovery": "localhost", **kw}


def wait_for(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"{what}: not within {timeout_s:g} s")


class Robot:
    """A robot node: a real rclpy node subscribed to a command topic, keeping what it received
    with its own receive times."""

    def __init__(self, topic: str, kind: str = "Twist", qos=None, python: str = "", **ros):
        self.node = RosNode("omni_test_base", python=python, **ros)
        self.got: list[tuple[float, dict]] = []
        self.node.subscribe(topic, kind, lambda m, t: self.got.append((t, m)), qos)

    def close(self):
        self.node.close()


def command(rid: str, vx: float, vy: float) -> wire.Command:
    return wire.Command(id=rid, episode="e", tick=1, vel=(vx, vy), version=0, stamp=0.0, realtime=True)


def moving(m: dict) -> bool:
    return any(m["linear"]) or any(m["angular"])


# --- pure logic and bad input (no ROS 2 needed beyond the import)


def test_messages_from_the_node_process_are_checked_field_by_field():
    assert check_message("Twist", {"linear": [1, 0, 0], "angular": [0, 0, 0.5]})["angular"] == [0.0, 0.0, 0.5]
    pose = check_message("PoseStamped", {"position": [1, 2, 0], "orientation": [1, 0, 0, 0], "stamp_ns": 5})
    assert pose["stamp_ns"] == 5 and pose["frame_id"] == ""
    for kind, bad, why in (
        ("Twist", {"linear": [1, 0], "angular": [0, 0, 0]}, "linear"),
        ("Twist", {"linear": [float("nan"), 0, 0], "angular": [0, 0, 0]}, "not finite"),
        ("Odometry", {"position": [0, 0, 0], "orientation": [1, 0, 0, 0]}, "stamp_ns"),
        ("PoseStamped", "nonsense", "not an object"),
    ):
        with pytest.raises(WireError, match=why):
            check_message(kind, bad)


def test_the_inventory_checks_the_rclpy_and_ros_pose_keys(tmp_path):
    text = EXAMPLE.read_text()
    for old, new, says in (
        ('reliability = "auto"', 'reliability = "sometimes"', "robots[0].driver.reliability"),
        ('system = "ros2_pose"', 'system = "ros2_poses"', "mocap.system"),
        ('topic = "/vrpn_mocap/{body}/pose"', 'topic = "/vrpn_mocap/pose"', "mocap.topic"),
        ('durability = "auto"', "depth = -1", "robots[0].driver.depth"),
        ("domain = 0                      # ROS_DOMAIN_ID\n", "domain = 300\n", "robots[0].driver.domain"),
    ):
        assert old in text, old
        path = tmp_path / "bad.toml"
        path.write_text(text.replace(old, new, 1))
        r = run_cli("up", "antipodal-lab", "--inventory", path, "--lab-sim", "--out", tmp_path / "o", timeout=60)
        assert r.returncode == 2 and says in r.stderr, (says, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Error" not in r.stderr
        assert not (tmp_path / "o").exists()


def test_estop_intervals_and_the_verdict_discount_the_time_under_an_operator_stop():
    marks = [(4.0, 40, True, "lcv estop engage by lab@base"), (8.7, 87, False, "lcv estop release by lab@base")]
    (e,) = estop_intervals(marks, end_s=25.0, end_tick=250)
    assert e == {
        "engaged_at_s": 4.0,
        "first_tick": 41,
        "reason": "lcv estop engage by lab@base",
        "released_at_s": 8.7,
        "last_tick": 87,
        "released_by": "lcv estop release by lab@base",
        "held_s": 4.7,
    }
    held = estop_intervals([(20.0, 200, True, "world: disk full")], end_s=25.0, end_tick=250)
    assert held[0]["released_at_s"] is None and held[0]["held_s"] == 5.0
    task = tasks.make("antipodal-lab", {})
    inv = inventory.load(EXAMPLE)
    data = {
        "metrics": {"final_goal_error_max_m": 0.03, "min_separation_m": 0.5, "time_to_complete_s": 21.0},
        "estops": [e],
    }
    ok, lines = lab.verdict(task, inv, data, {"time_to_complete_s": 16.3}, None)
    assert ok, lines
    assert "in time: done at 21.0 s, 4.7 s of it under e-stop: 16.3 s moving" in lines[2]
    assert "e-stop at 4.0 s for 4.7 s (lcv estop engage by lab@base)" in lines[3]
    ok, lines = lab.verdict(task, inv, {**data, "estops": []}, {"time_to_complete_s": 16.3}, None)
    assert not ok and "OFF TIME" in lines[2]


@rclpy_here
def test_a_node_on_an_interpreter_without_rclpy_is_one_clear_error(tmp_path):
    bare = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(bare)], check=True, timeout=60)
    with pytest.raises(ConfigError, match=r"rclpy is not importable by .*bare/bin/python"):
        RosNode("nobody", python=str(bare / "bin" / "python"), **local())
    with pytest.raises(ConfigError, match="cannot run /nonexistent/python"):
        RosNode("nobody", python="/nonexistent/python", **local())


@rclpy_here
def test_a_ros_install_is_used_through_its_setup_script(tmp_path):
    """``ros_setup`` is sourced before the node's interpreter starts (as on a Humble robot,
    where rclpy lives in /opt/ros/humble and its Python 3.10)."""
    setup = tmp_path / "setup.bash"
    setup.write_text("export ROS_DISTRO=standin\n")
    node = RosNode("sourced", setup=str(setup), **local())
    try:
        assert node.info["distro"] == "standin" and node.info["rmw"] == "rmw_fastrtps_cpp"
    finally:
        node.close()
    with pytest.raises(ConfigError, match="ros_setup /no/such/setup.bash: no such file"):
        RosNode("sourced", setup="/no/such/setup.bash", **local())


def test_a_sourced_ros_install_is_used_when_no_interpreter_is_named():
    from lcv.transport.rclpy_node import SYSTEM_PYTHON, ros_python

    assert ros_python("/opt/my/python", {"ROS_DISTRO": "humble"}) == "/opt/my/python"
    assert ros_python("", {}) == sys.executable
    sourced = ros_python("", {"ROS_DISTRO": "humble"})
    assert sourced == (SYSTEM_PYTHON if os.path.exists(SYSTEM_PYTHON) else sys.executable)


def test_a_robot_computer_gets_the_rclpy_wheels_only_when_its_ros_install_is_not_named():
    from lcv.deploy import remote

    inv = inventory.load(EXAMPLE)
    assert set(remote.RCLPY_WHEELS) <= set(remote.robot_requirements(inv, "omni1"))
    ros = inv.with_robot("r0", driver=replace(inv.robots[0].driver, python="/usr/bin/python3"))
    assert not set(remote.RCLPY_WHEELS) & set(remote.robot_requirements(ros, "omni1"))
    assert remote.rclpy_wheels_exist(remote.Platform(python=(3, 12), machine="x86_64", glibc=(2, 39)))
    assert not remote.rclpy_wheels_exist(remote.Platform(python=(3, 12), machine="aarch64", glibc=(2, 39)))


# --- the driver against real robot nodes


def spec(topic: str, **kw) -> DriverSpec:
    return DriverSpec(kind="rclpy", topic=topic, rate_hz=50.0, **kw)


@rclpy_here
@pytest.mark.slow
def test_the_driver_takes_the_subscribers_qos_says_when_it_cannot_match_and_checks_the_type(caplog):
    from lcv.agent.drivers import RclpyTwist

    ros = local()
    best_effort = Robot("/be/cmd_vel", qos={"reliability": "best_effort", "depth": 1}, **ros)
    latched = Robot("/latched/cmd_vel", qos={"durability": "transient_local"}, **ros)
    stamped = Robot("/stamped/cmd_vel", kind="TwistStamped", **ros)
    drivers = []
    try:
        auto = RclpyTwist("a", spec("/be/cmd_vel", **ros), stale_s=0.5)
        volatile = RclpyTwist("b", spec("/latched/cmd_vel", durability="volatile", **ros), stale_s=0.5)
        wrong = RclpyTwist("c", spec("/stamped/cmd_vel", **ros), stale_s=0.5)  # says Twist
        drivers = [auto, volatile, wrong]
        wait_for(lambda: auto.node.publisher_ready(auto.pub, 0.1), 15, "the auto publisher")
        assert auto.node.publishers[auto.pub]["qos"]["reliability"] == "best_effort"
        wait_for(lambda: volatile.node.publisher_ready(volatile.pub, 0.1), 15, "the volatile publisher")
        problems = volatile.node.publishers[volatile.pub]["incompatible"]
        assert problems and "omni_test_base" in problems[0] and "transient local" in problems[0], problems
        with pytest.raises(ConfigError, match="/stamped/cmd_vel takes geometry_msgs/msg/TwistStamped"):
            wait_for(lambda: wrong.node.publisher_ready(wrong.pub, 0.1), 15, "the wrong type's verdict")
        auto.start()
        auto.send(command("a", 0.1, 0.0), yaw=math.pi / 2)
        wait_for(lambda: any(moving(m) for _, m in best_effort.got), 5, "a command over best effort")
        t, m = next((t, m) for t, m in best_effort.got if moving(m))
        assert m["linear"][0] == pytest.approx(0.0, abs=1e-12) and m["linear"][1] == pytest.approx(-0.1)  # body frame
    finally:
        for d in drivers:
            d.close()
        for r in (best_effort, latched, stamped):
            r.close()
    assert not moving(best_effort.got[-1][1])  # handed back stopped


@rclpy_here
@pytest.mark.slow
@pytest.mark.alone
def test_a_killed_agent_process_leaves_its_robot_node_a_zero_within_milliseconds(tmp_path):
    """The driver's node process zeroes the robot when its parent dies (the pipe closes), so a
    SIGKILLed agent leaves its robot stopped without waiting for the robot's own timeout."""
    ros = local()
    robot = Robot("/kill/cmd_vel", **ros)
    script = tmp_path / "agent.py"
    script.write_text(
        "import sys, time\n"
        "from lcv import wire\n"
        "from lcv.agent.drivers import RclpyTwist\n"
        "from lcv.inventory import DriverSpec\n"
        f"d = RclpyTwist('k', DriverSpec(kind='rclpy', topic='/kill/cmd_vel', rate_hz=50.0, domain={ros['domain']},"
        " discovery='localhost'), stale_s=30.0)\n"
        "d.start()\n"
        "while True:\n"
        "    d.send(wire.Command(id='k', episode='e', tick=1, vel=(0.1, 0.0), version=0, stamp=0.0), yaw=0.0)\n"
        "    time.sleep(0.02)\n"
    )
    agent = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    try:
        wait_for(lambda: sum(moving(m) for _, m in robot.got) > 20, 30, "the agent's commands")
        t_kill = time.monotonic()
        os.killpg(agent.pid, 9)
        agent.wait(5)
        wait_for(lambda: robot.got and robot.got[-1][0] > t_kill and not moving(robot.got[-1][1]), 2, "a zero")
        time.sleep(0.5)
    finally:
        if agent.poll() is None:
            os.killpg(agent.pid, 9)
            agent.wait(5)
        robot.close()
    after = [(t, m) for t, m in robot.got if t > t_kill]
    first_zero = next(t for t, m in after if not moving(m))
    print(f"the node process's zero reached the robot node {1e3 * (first_zero - t_kill):.1f} ms after the SIGKILL")
    assert first_zero - t_kill < 0.1, first_zero - t_kill
    assert not any(moving(m) for t, m in after if t >= first_zero)  # nothing but zeros from then on
    assert sum(not moving(m) for _, m in after) >= 3  # the node process's repeated zeros


# --- the paper's swap over DDS, through the lab in a box


def ros2_inventory(tmp_path: Path, mocap: str = "ros2_pose") -> Path:
    """examples/lab-ros2.toml with this test's own domain (and another pose source)."""
    d = domain()
    text = EXAMPLE.read_text().replace("domain = 0", f"domain = {d}")
    if mocap == "ros2_odometry":
        text = text.replace('system = "ros2_pose"', 'system = "ros2_odometry"').replace(
            'topic = "/vrpn_mocap/{body}/pose"', 'topic = "/{body}/odom"'
        )
    path = tmp_path / "lab-ros2.toml"
    path.write_text(text)
    return path


def lab_commands(out: Path) -> list[dict]:
    path = out / "lab-commands.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


@rclpy_here
@pytest.mark.slow
def test_the_hardware_swap_over_dds_with_rclpy_robot_nodes(tmp_path):
    out = tmp_path / "run"
    path = ros2_inventory(tmp_path)
    r = run_cli("up", "antipodal-lab", "--inventory", path, "--lab-sim", "--out", out, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SWAPPED" in r.stdout and "NOT SWAPPED" not in r.stdout, r.stdout
    task = tasks.make("antipodal-lab", {})
    report = json.loads((out / "lab.json").read_text())["robots"]
    for i, rid in enumerate(("r0", "r1")):  # where the robot really is, as the lab in a box moved it
        assert float(np.hypot(*(np.array(report[rid]["pos"]) - task.goals[i]))) <= 0.05, report[rid]
        assert report[rid]["received"] > 100 and report[rid]["last"]["linear"] == [0.0, 0.0, 0.0]
        graph = report[rid]["graph"]  # the robot node's own view of who drives it
        (pub,) = graph["publishers"]
        assert pub["node"] == f"lcv_agent_{rid}" and pub["type"] == "geometry_msgs/msg/Twist"
        assert pub["qos"]["reliability"] == "reliable" and pub["qos"]["durability"] == "volatile"
    limit = inventory.load(path).robots[0].max_speed_mps
    speeds = [math.hypot(c["linear"][0], c["linear"][1]) for c in lab_commands(out)]
    assert len(speeds) > 200 and max(speeds) <= limit * (1 + 1e-12), max(speeds)
    data = json.loads((out / "result.json").read_text())
    # as the rmw_zenoh rehearsal: the verdict, not "no intervention" (on a loaded host the world may
    # rightly hold a robot whose pose came late; every such hold is in pose_rejected and the verdict)
    assert data["verdict"]["ok"] and data["estops"] == [], data["verdict"]


@rclpy_here
@pytest.mark.slow
@pytest.mark.alone
def test_odometry_poses_an_occlusion_the_estop_and_a_killed_agent_over_dds(tmp_path):
    """Odometry per robot as the pose source; r0's odometry stops for a second (its robot stops,
    then resumes); the e-stop mid-swap reaches both robot nodes as zero within 20 ms of its send
    and nothing else arrives until release; release resumes; r1's agent killed with SIGKILL: its
    robot node receives nothing but zeros from then on."""
    path = ros2_inventory(tmp_path, mocap="ros2_odometry")
    inv = inventory.load(path)
    events = (LabEvent(at_s=1.0, robot="r0", kind="occlude", for_s=1.0),)
    inv = lab.resolve(replace(inv, lab_sim=replace(inv.lab_sim, events=events)), lab_sim=True)
    out = tmp_path / "run"
    with lab_swarm(inv, out) as swarm:
        wait_for(lambda: any(moving(c) for c in lab_commands(out)), 40, "the robots moving")
        t0 = next(c["t"] for c in lab_commands(out) if moving(c))  # the lab times its events from here
        wait_for(lambda: time.monotonic() >= t0 + 4.0, 10, "4 s into the swap")
        t_estop = time.monotonic()
        set_estop(swarm.client, swarm.swarm, True, "test operator")
        wait_for(lambda: time.monotonic() >= t0 + 6.0, 10, "2 s of e-stop")
        t_release = time.monotonic()
        set_estop(swarm.client, swarm.swarm, False, "test over")
        wait_for(lambda: time.monotonic() >= t0 + 8.0, 10, "2 s after the release")
        t_kill = time.monotonic()
        swarm.kill("r1")
        wait_for(lambda: time.monotonic() >= t_kill + 1.0, 10, "a second after the kill")
        swarm.kill("world", sig=15)
        swarm.procs["world"].wait(timeout=15)
    log = lab_commands(out)
    for rid in ("r0", "r1"):
        mine = [c for c in log if c["robot"] == rid]
        after = [c for c in mine if t_estop <= c["t"] < t_release]
        first_zero = next(c["t"] for c in after if not moving(c))
        print(f"{rid}: the e-stop's zero reached the robot node {1e3 * (first_zero - t_estop):.1f} ms after its send")
        assert first_zero - t_estop <= 0.020, (rid, first_zero - t_estop)
        assert not any(moving(c) for c in after if c["t"] >= first_zero), rid  # only zeros until release
        assert any(moving(c) for c in mine if t_release <= c["t"] < t_kill), f"{rid} did not resume"
    r0 = [c for c in log if c["robot"] == "r0"]
    occluded = [c for c in r0 if t0 + 1.0 + 0.2 + 0.5 + 0.2 <= c["t"] < t0 + 2.0]  # mocap + agent stale
    assert occluded and not any(moving(c) for c in occluded)
    r1_after = [c for c in log if c["robot"] == "r1" and c["t"] > t_kill]
    in_flight = [c for c in r1_after if moving(c)]  # sent before the kill, still in the pipe or on DDS
    assert not [c for c in in_flight if c["t"] > t_kill + 0.1], in_flight
    assert r1_after and not moving(r1_after[-1])  # the node process's zeros last
    result = json.loads((out / "result.json").read_text())
    assert result["pose_rejected"]["r0"].get("lost", 0) > 0, result["pose_rejected"]
    (e,) = result["estops"]
    assert e["reason"] == "test operator" and e["released_by"] == "test over"
    assert e["held_s"] == pytest.approx(t_release - t_estop, abs=0.15)
    assert result["estop_held_s"] == e["held_s"]


# --- across distributions: Jazzy's wheels and Kilted's


@pytest.fixture(scope="session")
def jazzy_python() -> str:
    """A venv with the Jazzy wheels (rclpy 7.1.6, Fast DDS 2.14), made once per machine."""
    if not WHEELS:
        pytest.skip("rclpy's PyPI wheels exist for x86_64 CPython 3.11 and 3.12 only")
    home = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lcv-swarm-tests"
    home.mkdir(parents=True, exist_ok=True)
    venv = home / f"jazzy-py{sys.version_info[0]}{sys.version_info[1]}"
    python = venv / "bin" / "python"
    with open(home / "jazzy.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (venv / "ok").exists():
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, timeout=120)
            subprocess.run(
                [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *JAZZY],
                check=True,
                timeout=600,
                stdin=subprocess.DEVNULL,
            )
            (venv / "ok").write_text("\n".join(JAZZY))
    return str(python)


@rclpy_here
@pytest.mark.parametrize("driver_on", ["jazzy", "kilted"])
@pytest.mark.slow
@pytest.mark.alone
def test_the_driver_on_one_distribution_drives_a_robot_node_on_the_other(jazzy_python, driver_on):
    from lcv.agent.drivers import RclpyTwist

    ros = local()
    jazzy, kilted = jazzy_python, ""
    robot = Robot("/x/cmd_vel", kind="TwistStamped", python=kilted if driver_on == "jazzy" else jazzy, **ros)
    driver = RclpyTwist(
        "x",
        spec(
            "/x/cmd_vel",
            message="TwistStamped",
            frame_id="x/base_link",
            python=jazzy if driver_on == "jazzy" else kilted,
            **ros,
        ),
        stale_s=5.0,
    )
    try:
        assert driver.node.info["distro"] == driver_on and robot.node.info["distro"] != driver_on
        driver.start()
        wait_for(lambda: driver.node.publisher_ready(driver.pub, 0.1), 15, "the publisher")
        for _ in range(200):
            driver.send(command("x", 0.05, 0.02), yaw=0.0)
            if any(moving(m) for _, m in robot.got):
                break
            time.sleep(0.02)
        t, m = next((t, m) for t, m in robot.got if moving(m))
        assert m["linear"][:2] == pytest.approx([0.05, 0.02]) and m["frame_id"] == "x/base_link" and m["stamp_ns"] > 0
        graph = robot.node.graph("/x/cmd_vel")
        assert [p["node"] for p in graph["publishers"]] == ["lcv_agent_x"]
        t_stop = time.monotonic()
        driver.estop()
        wait_for(lambda: robot.got[-1][0] > t_stop and not moving(robot.got[-1][1]), 2, "the e-stop's zero")
        first_zero = next(t for t, m in robot.got if t > t_stop and not moving(m))
        assert first_zero - t_stop <= 0.020, first_zero - t_stop
    finally:
        driver.close()
        robot.close()
    assert not moving(robot.got[-1][1])

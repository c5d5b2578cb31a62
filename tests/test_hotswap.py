"""Hot-swapping parameters mid-run, through real processes."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.deploy.local import LocalSwarm
from lcv.deploy.params import robot_states, send_update
from lcv.errors import UserError
from lcv.transport import Bus
from tests.helpers import batch_positions, quiet, run_cli

pytestmark = pytest.mark.slow  # real processes (python3 -m pytest -m 'not slow' skips them)

TASK = tasks.get("antipodal")
# A sideways bias on the goal's perpendicular: changes the direction, not only the (clipped) speed.
NEW_P = (TASK.preset.P_array + np.array([[0, 0, 0], [0, 0, 0.3], [0, 0, 0], [0, 0, 0]])).tolist()


def test_lockstep_update_at_tick_k_equals_old_then_new(tmp_path):
    new = TASK.preset.with_P(NEW_P)
    with LocalSwarm(TASK, say=quiet, log_dir=tmp_path / "logs") as swarm:
        for order in ("sequential", "synchronous"):
            reply = swarm.run_episode(order=order, steps=100, switches=[(40, new)])
            assert reply.ok, reply.error
            expected = batch_positions(TASK, order, 0, 100, switches={40: np.array(NEW_P)})
            np.testing.assert_allclose(reply.pos, expected, rtol=0, atol=1e-9)
            # and it differs from never switching: the switch really happened at tick 40
            assert not np.allclose(reply.pos[41:], batch_positions(TASK, order, 0, 100)[41:])
            np.testing.assert_allclose(reply.pos[:41], batch_positions(TASK, order, 0, 40), atol=1e-9)
            changes = [(tick, robot) for tick, robot, version in reply.versions if tick > 0]
            assert sorted(changes) == [(40, i) for i in range(4)]


def _world_pose(bus, swarm, rid: str) -> wire.Pose:
    """The next pose the world publishes for robot rid (within 5 s)."""
    got = []
    sub = bus.subscribe(swarm.keys.world_pose(rid), lambda k, p: got.append(wire.decode(p, k, wire.Pose)))
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.02)
    bus.unsubscribe(sub)
    return got[-1]


@pytest.fixture
def realtime_swarm(tmp_path):
    out = tmp_path / "rt"
    swarm = LocalSwarm(
        TASK, say=quiet, realtime=True, log_dir=tmp_path / "logs", world_args=("--duration", "60", "--out", str(out))
    )
    with swarm:
        with Bus(swarm.options("operator")) as bus:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not all(st.episode for st in robot_states(bus, swarm.keys).values()):
                time.sleep(0.1)
            yield swarm, bus, out
            swarm.kill("world", signal.SIGTERM)
            swarm.procs["world"].wait(timeout=20)


def test_params_set_wait_switches_every_robot_within_two_periods(realtime_swarm, tmp_path):
    swarm, bus, out = realtime_swarm
    f = tmp_path / "p.toml"
    f.write_text(f"P = {NEW_P}\n")
    time.sleep(1.0)
    r = run_cli("params", "set", f, "--swarm", swarm.swarm, "--wait", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout)
    assert sorted(res["applied"]) == list(swarm.ids) and not res["rejected"] and not res["silent"]
    period = TASK.dt_s  # the world runs at 1 / dt = 10 Hz; agents are pose-driven
    assert max(res["latency_s"].values()) < 2 * period, res["latency_s"]
    # --at-tick: every robot switches on the same world tick
    k = int(_world_pose(bus, swarm, "r0").stamp) + 15
    res2 = send_update(bus, swarm.swarm, {"P": TASK.preset.P_array.tolist()}, at_tick=k, timeout_s=10)
    assert sorted(res2["applied"]) == list(swarm.ids)
    assert set(res2["applied"].values()) == {k}
    states = robot_states(bus, swarm.keys)
    assert {st.version for st in states.values()} == {res2["version"]}
    assert len({st.digest for st in states.values()}) == 1
    swarm.kill("world", signal.SIGTERM)
    swarm.procs["world"].wait(timeout=20)
    versions = json.loads((out / "result.json").read_text())["versions"]
    at_k = [(tick, robot) for tick, robot, version in versions if version == res2["version"]]
    assert sorted(at_k) == [(k, i) for i in range(4)]  # recorded: all four on tick k


@pytest.mark.parametrize(
    "bad, fragment",
    [
        ({"P": [[1.0, 2.0]]}, "expected 4 x 3"),
        ({"P": [[float("nan"), 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]}, "not a finite number"),
        ({"P": [[5000.0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]}, "outside this robot's bound"),
        ({"Q": 1}, "unknown key 'Q'"),
    ],
)
def test_bad_update_is_rejected_by_every_robot_and_they_keep_moving(realtime_swarm, bad, fragment):
    swarm, bus, out = realtime_swarm
    before = robot_states(bus, swarm.keys)
    with pytest.raises(UserError, match="nothing was sent"):  # the tool refuses it first...
        send_update(bus, swarm.swarm, bad, timeout_s=5)
    res = send_update(bus, swarm.swarm, bad, timeout_s=5, check=False)  # ...and so do the robots
    assert sorted(res["rejected"]) == list(swarm.ids)
    assert all(fragment in reason for reason in res["rejected"].values()), res["rejected"]
    after = robot_states(bus, swarm.keys)
    assert {r: s.digest for r, s in after.items()} == {r: s.digest for r, s in before.items()}
    first = _world_pose(bus, swarm, "r0")
    time.sleep(0.6)
    later = _world_pose(bus, swarm, "r0")
    ticks = later.stamp - first.stamp  # a busy host delivers fewer in the same time: count ticks
    moved = float(np.linalg.norm(np.subtract(later.pos, first.pos)))
    # still driving: on average faster than a sixth of the top speed, as 0.5 m in 0.6 s asked before
    assert ticks >= 2 and moved > ticks * TASK.dt_s * TASK.max_speed_mps / 6, (ticks, moved)


def test_cli_wait_exits_non_zero_with_rejections(realtime_swarm, tmp_path):
    swarm, bus, out = realtime_swarm
    f = tmp_path / "bad.toml"
    f.write_text("P = [[1.0, 2.0]]\n")
    r = run_cli("params", "set", f, "--swarm", swarm.swarm, "--wait")
    assert r.returncode == 2 and "nothing was sent" in r.stderr and str(f) in r.stderr  # refused locally
    r = run_cli("params", "set", f, "--swarm", swarm.swarm, "--wait", "--no-local-check")
    assert r.returncode == 1
    assert r.stdout.count("REJECTED") == 4 and "expected 4 x 3" in r.stdout


def test_restarted_robot_comes_back_on_the_current_version(realtime_swarm):
    swarm, bus, out = realtime_swarm
    res = send_update(bus, swarm.swarm, {"P": NEW_P}, timeout_s=5)
    assert sorted(res["applied"]) == list(swarm.ids)
    old_instance = robot_states(bus, swarm.keys)["r1"].instance
    swarm.kill("r1")
    swarm.procs["r1"].wait(timeout=5)
    swarm.start_agent("r1")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        states = robot_states(bus, swarm.keys)
        if "r1" in states and states["r1"].instance != old_instance and states["r1"].episode:
            break
        time.sleep(0.1)
    states = robot_states(bus, swarm.keys)
    assert states["r1"].instance != old_instance  # the answer comes from the restarted process
    assert states["r1"].version == res["version"]
    assert states["r1"].digest == states["r0"].digest == TASK.preset.with_P(NEW_P).digest()


def test_up_with_a_schedule_switches_at_the_tick_and_matches_batch(tmp_path):
    sched = tmp_path / "s.toml"
    sched.write_text(f"[[switch]]\nat_tick = 30\nP = {NEW_P}\n")
    r = run_cli("up", "antipodal", "--schedule", sched, "--out", tmp_path / "o", timeout=120)
    assert r.returncode == 0, r.stderr
    d = json.loads((tmp_path / "o" / "result.json").read_text())
    assert sorted((t, i) for t, i, v in d["versions"] if t > 0) == [(30, i) for i in range(4)]
    from lcv.world.batch import run, spawns

    expected = run(TASK, TASK.preset, *spawns(TASK, [0]), switches={30: np.array(NEW_P)}).cost[0]
    assert d["cost"] == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[[switch]]\nat_s = 1\nat_tick = 3\nP = [[0]]", "exactly one of at_s or at_tick"),
        ("[[switch]]\nat_tick = -1\nP = [[0]]", "whole number >= 0"),
        ("[[switch]]\nat_tick = 1", "no params"),
        ("[[swich]]\nat_tick = 1", "unknown key 'swich' (did you mean 'switch'?)"),
        ('[[switch]]\nat_tick = 1\nparams = "missing.toml"', "cannot read"),
    ],
)
def test_bad_schedule_is_one_line_exit_2(tmp_path, text, fragment):
    sched = tmp_path / "s.toml"
    sched.write_text(text + "\n")
    r = run_cli("up", "antipodal", "--schedule", sched, "--out", tmp_path / "o")
    assert r.returncode == 2 and fragment in r.stderr and "Traceback" not in r.stderr

"""Robots as real OS processes over Zenoh on loopback (endpoints pinned to 127.0.0.1, scouting
and gossip off): equivalence with the batch engine, dead and restarted robots, garbage on the wire."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from lcv import kernel, tasks, wire
from lcv.deploy.local import LocalSwarm
from lcv.keys import Keys
from lcv.transport import Bus
from tests.helpers import batch_positions, quiet, run_cli, thread_cpus

pytestmark = pytest.mark.slow  # real processes (python3 -m pytest -m 'not slow' skips them)

# Lockstep steps per task for the equivalence test (every task, both orders, one swarm each).
STEPS = {"antipodal": 100, "foraging": 60, "cohesion": 40, "flocking": 15, "pattern": 6, "antipodal-lab": 200}


@pytest.mark.parametrize("law", ["the C kernel", "lcv.lean"])
@pytest.mark.parametrize("name", tasks.names())
def test_distributed_equals_batch_for_every_task_and_order(name, law, tmp_path, monkeypatch):
    """The agents run the law on this machine's C kernel (LocalSwarm builds it), or on lcv.lean
    (LCV_KERNEL=numpy, as on a robot without a compiler): the batch engine's episodes either way."""
    task = tasks.get(name)
    if law == "lcv.lean":
        monkeypatch.setenv(kernel.ENV, "numpy")  # inherited by the agents
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs", verbose=True) as swarm:
        for order in ("sequential", "synchronous"):
            reply = swarm.run_episode(order=order, seed=2, steps=STEPS[name])
            assert reply.ok, reply.error
            np.testing.assert_allclose(reply.pos, batch_positions(task, order, 2, STEPS[name]), rtol=0, atol=1e-9)
        assert_agents_pinned(swarm)
    for rid in swarm.ids:
        assert f"the law runs on {law}" in (tmp_path / "logs" / f"{rid}.log").read_text(), rid


def assert_agents_pinned(swarm: LocalSwarm) -> None:
    """Lockstep agents each keep to one CPU (round robin), their zenoh threads with them."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        assert swarm.agent_cpu == {}
        return
    assert [swarm.agent_cpu[rid] for rid in swarm.ids] == [cpus[i % len(cpus)] for i in range(len(swarm.ids))]
    for rid in swarm.ids:
        threads = thread_cpus(swarm.procs[rid].pid)
        assert len(threads) > 3 and all(t == {swarm.agent_cpu[rid]} for t in threads), (rid, threads)


def test_robots_held_by_their_geofence_move_as_the_batch_engine_says(tmp_path):
    """The robots' envelope holds them at the fence; the batch engine models it bit for bit (it
    engages: see test_safety), so a fenced episode through processes is the batch engine's."""
    task = tasks.make("cohesion", {"geofence": True, "arena_m": 12.5})
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs") as swarm:
        for order in ("sequential", "synchronous"):
            reply = swarm.run_episode(order=order, seed=2, steps=40)
            assert reply.ok, reply.error
            np.testing.assert_allclose(reply.pos, batch_positions(task, order, 2, 40), rtol=0, atol=1e-9)
            assert np.abs(reply.pos).max() <= 12.5 + 1e-12


def test_cli_distributed_prints_the_golden_figures(tmp_path):
    for order, golden in (("sequential", 265.381), ("synchronous", 291.107)):
        r = run_cli(
            "run",
            "antipodal",
            "--engine",
            "distributed",
            "--order",
            order,
            "--json",
            "--out",
            tmp_path / order,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        d = json.loads(r.stdout)
        assert d["engine"] == "distributed" and d["cost"] == pytest.approx(golden, abs=1e-3)
        assert (tmp_path / order / "trajectory.png").exists()
    # the launch says where the agents run; --no-pin leaves them to the scheduler, same figure
    for flags, pinned in (((), len(os.sched_getaffinity(0)) > 1), (("--no-pin",), False)):
        out = tmp_path / f"pin{len(flags)}"
        r = run_cli("run", "antipodal", "--engine", "distributed", *flags, "--out", out, timeout=120)
        assert r.returncode == 0, r.stderr
        assert ("agents kept on one CPU each" in r.stderr) == pinned, r.stderr
        assert json.loads((out / "result.json").read_text())["cost"] == pytest.approx(265.381, abs=1e-3)


def test_killed_robot_is_reported_by_id_within_a_second_and_a_restart_rejoins(tmp_path):
    task = tasks.get("cohesion")
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs") as swarm:
        assert swarm.run_episode(steps=5).ok
        # a long episode; kill robot r7 while it runs
        import threading

        result = {}
        t = threading.Thread(target=lambda: result.setdefault("r", swarm.run_episode(steps=100000)))
        t.start()
        time.sleep(1.0)
        killed_at = time.monotonic()
        swarm.kill("r7")
        t.join(timeout=10)
        assert not t.is_alive()
        reported = time.monotonic() - killed_at
        reply = result["r"]
        assert not reply.ok and reply.robot == "r7" and "r7" in reply.error
        assert reported < 1.0, f"reported after {reported:.2f} s"
        swarm.procs["r7"].wait(timeout=5)
        swarm.start_agent("r7")
        swarm.wait_alive(["r7"], deadline=time.monotonic() + 30)
        again = swarm.run_episode(seed=2, steps=20)
        assert again.ok, again.error
        np.testing.assert_allclose(again.pos, batch_positions(task, "sequential", 2, 20), atol=1e-9)


def test_silent_robot_times_out_with_its_id(tmp_path):
    import signal

    task = tasks.get("antipodal")
    import threading

    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs", world_args=("--tick-timeout", "0.5")) as swarm:
        result = {}
        t = threading.Thread(target=lambda: result.setdefault("r", swarm.run_episode(steps=100000)))
        t.start()
        time.sleep(1.0)
        frozen_at = time.monotonic()
        swarm.kill("r2", signal.SIGSTOP)  # frozen: its token outlives it until the lease, answers stop
        try:
            t.join(timeout=10)
        finally:
            swarm.kill("r2", signal.SIGCONT)
        reply = result["r"]
        assert not reply.ok and reply.robot == "r2" and "did not answer tick" in reply.error
        assert time.monotonic() - frozen_at < 3.0


def test_garbage_on_every_key_is_dropped_and_everyone_keeps_running(tmp_path):
    """Insecure on purpose: with TLS the router's rules would keep most of it from the robots;
    here every decoder and handler sees it."""
    task = tasks.get("antipodal")
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs", secure=False) as swarm:
        k = Keys(swarm.swarm)
        keys = [
            k.episode,
            k.tick,
            k.params,
            k.estop,
            k.env,
            k.all_cmd_vel().replace("*", "r1"),
            k.ready("r1"),
            k.ack("r1"),
            k.robot_params("r1"),
        ]
        for rid in swarm.ids:
            keys += [k.world_pose(rid), k.robot_tick(rid), k.robot_pose(rid, (0, 0))]
        garbage = [
            b"",
            b"\xff\xfe\x00",
            b"not msgpack at all",
            wire.msgpack.packb([1, 2, 3]),
            wire.msgpack.packb({"schema": 99, "type": "pose"}),
            wire.msgpack.packb({"schema": 1, "type": "pose", "id": 3}),
            wire.encode(wire.Estop(engaged=False, reason="wrong key")),
        ]
        for key in keys:
            for g in garbage:
                swarm.bus.put(key, g)
        swarm.bus.query(k.run, b"garbage", timeout_s=5)  # a bad request gets an error reply
        time.sleep(0.5)
        reply = swarm.run_episode(steps=100)
        assert reply.ok, reply.error
        assert sum(reply.terms["not_at_goal"]) + sum(reply.terms["proximity"]) == pytest.approx(265.381, abs=1e-3)
        for name, proc in swarm.procs.items():
            assert proc.poll() is None, f"{name} died"
        logs = "".join((tmp_path / "logs" / f"{n}.log").read_text() for n in swarm.procs)
        assert "dropped a bad message" in logs and "Traceback" not in logs


def test_bad_controller_in_a_run_request_is_refused_cleanly(tmp_path):
    task = tasks.get("antipodal")
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs") as swarm:
        req = wire.RunRequest(
            task=task.id, order="sequential", seed=0, steps=5, controller={"P": [[1.0, 2.0]]}, timeout_s=10
        )
        ((key, payload, err),) = swarm.bus.query(swarm.keys.run, wire.encode(req), timeout_s=10)
        reply = wire.decode(payload, key, wire.RunReply)
        assert not reply.ok and "expected 4 x 3" in reply.error
        assert swarm.run_episode(steps=5).ok


@pytest.mark.alone  # robots must cover a distance in a window of wall time
@pytest.mark.parametrize("sensing", ["robots", "world"])
def test_realtime_episode_moves_robots_and_zeroes_on_estop(tmp_path, sensing):
    """Robots hearing each other (the default) or the world sending one snapshot per tick: every
    robot drives toward its goal, and the e-stop stops them all."""
    task = tasks.get("antipodal")
    out = tmp_path / "rt"
    with LocalSwarm(
        task,
        say=quiet,
        realtime=True,
        log_dir=tmp_path / "logs",
        world_args=("--duration", "6", "--out", str(out), "--sensing", sensing),
    ) as swarm:
        with Bus(swarm.options("operator")) as bus:
            time.sleep(3.0)
            bus.put(swarm.keys.estop, wire.encode(wire.Estop(engaged=True, reason="test")))
            time.sleep(1.5)
            assert swarm.agent_cpu == {}  # real time: wherever a core is free
            assert all(t == set(os.sched_getaffinity(0)) for t in thread_cpus(swarm.procs[swarm.ids[0]].pid))
            swarm.procs["world"].wait(timeout=20)
    data = json.loads((out / "result.json").read_text())
    rec = np.load(out / "recording.npz")
    pos = rec["pos"]
    assert data["steps"] > 40
    moved = np.linalg.norm(pos[25] - pos[0], axis=-1)
    assert (moved > 1.0).all()  # every robot moved toward its goal
    stopped = np.abs(np.diff(pos[-8:], axis=0)).max()
    assert stopped == 0.0  # e-stop engaged: nobody moves
    assert data["missed_deadline_fraction"] < 0.2

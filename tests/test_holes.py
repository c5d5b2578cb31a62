"""Attacks with a robot's own valid identity, and a hung robot during an e-stop, against real
swarms over mutual TLS: parameters come from the operator only, the ledger keeps only what a key
may carry and what the swarm accepted, a replayed command moves nobody, and an e-stop stops the
healthy robots at once and names the one that did not confirm."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.deploy.estop import set_estop
from lcv.deploy.local import LocalSwarm
from lcv.deploy.params import robot_states, send_update
from lcv.transport import Bus, answers
from lcv.transport.bus import WarnOnce
from tests.helpers import quiet, run_cli

pytestmark = pytest.mark.slow
TASK = tasks.get("antipodal")
HALF = (TASK.preset.P_array * 0.5).tolist()
ROGUE = (-TASK.preset.P_array).tolist()


def ledger(bus: Bus, swarm: LocalSwarm) -> list[wire.ParamsUpdate]:
    found = answers(bus, swarm.keys.params_state, wire.ParamsState, WarnOnce(logging.getLogger("test")))
    assert found, "the world's ledger did not answer"
    return list(found[0][1].updates)


def wait_for(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def test_a_robots_identity_puts_no_parameters_for_anyone(tmp_path):
    """r0, with its own valid certificate, puts updates on its own params key (for all robots,
    for r1, and at version 2^63-1) and on the swarm's: none is kept, applied or served, the
    operator's next version is the next one, and a restarted r1 comes back on the operator's P."""
    with LocalSwarm(TASK, say=quiet, log_dir=tmp_path / "logs") as swarm:
        with Bus(swarm.options("operator")) as op, Bus(swarm.options("robot-r0")) as rogue:
            first = send_update(op, swarm.swarm, {"P": HALF})
            assert sorted(first["applied"]) == list(swarm.ids)
            k = swarm.keys
            attacks = [
                (k.robot_params("r0"), wire.ParamsUpdate(version=1000, controller={"P": ROGUE})),
                (k.robot_params("r0"), wire.ParamsUpdate(version=500, controller={"P": ROGUE}, robots=("r1",))),
                (k.robot_params("r0"), wire.ParamsUpdate(version=2**63 - 1, controller={"P": ROGUE})),
                (k.params, wire.ParamsUpdate(version=2000, controller={"P": ROGUE})),
                (k.robot_params("r1"), wire.ParamsUpdate(version=3000, controller={"P": ROGUE})),
            ]
            for _ in range(3):
                for key, u in attacks:
                    rogue.put(key, wire.encode(u))
            time.sleep(0.5)
            assert [u.version for u in ledger(op, swarm)] == [first["version"]]
            states = robot_states(op, swarm.keys)
            assert {st.version for st in states.values()} == {first["version"]}, states
            # r0 refuses the operator's next update, loudly and first: that removes it for r0 alone
            refusal = wire.Ack(
                id="r0", version=first["version"] + 1, state="rejected", reason="no", running=0, digest=""
            )
            stop = threading.Event()

            def refuse() -> None:
                while not stop.is_set():
                    rogue.put(k.ack("r0"), wire.encode(refusal))
                    time.sleep(0.001)

            t = threading.Thread(target=refuse)
            t.start()
            try:
                second = send_update(op, swarm.swarm, {"P": TASK.preset.P_array.tolist()})
                time.sleep(0.3)
            finally:
                stop.set()
                t.join(timeout=5)
            # r0's own forged refusal may reach the operator before r0's answer: the others applied it
            assert second["version"] == first["version"] + 1 and {"r1", "r2", "r3"} <= set(second["applied"])
            assert second["version"] in [u.version for u in ledger(op, swarm)]
            assert robot_states(op, swarm.keys)["r0"].version == second["version"]  # and r0 runs it
            swarm.kill("r1")
            swarm.procs["r1"].wait(timeout=5)
            swarm.start_agent("r1")
            swarm.wait_alive(["r1"], deadline=time.monotonic() + 30)
            assert wait_for(lambda: robot_states(op, swarm.keys).get("r1") is not None)
            back = robot_states(op, swarm.keys)["r1"]
            assert back.version == second["version"] and back.digest == TASK.preset.digest()


def test_the_ledger_keeps_only_what_a_key_may_carry_and_what_was_accepted(tmp_path):
    """Insecure, so the router checks nobody: the ledger itself drops an update on robot/r0/params
    that addresses r1, keeps one there that addresses nobody as r0's alone, and drops an update
    every robot refused (a late joiner is not served it)."""
    with LocalSwarm(TASK, say=quiet, secure=False, log_dir=tmp_path / "logs") as swarm:
        with Bus(swarm.options("operator")) as op:
            k = swarm.keys
            op.put(
                k.robot_params("r0"), wire.encode(wire.ParamsUpdate(version=5, controller={"P": HALF}, robots=("r1",)))
            )
            op.put(k.robot_params("r0"), wire.encode(wire.ParamsUpdate(version=6, controller={"P": HALF})))
            assert wait_for(lambda: [u.version for u in ledger(op, swarm)] == [6])
            (kept,) = ledger(op, swarm)
            assert kept.robots == ("r0",)
            assert robot_states(op, k)["r1"].version == 0  # r1 ran none of it
            refused = send_update(op, swarm.swarm, {"max_speed_mps": 50.0}, check=False)
            assert sorted(refused["rejected"]) == list(swarm.ids)
            assert wait_for(lambda: [u.version for u in ledger(op, swarm)] == [6]), ledger(op, swarm)


def test_a_replayed_command_moves_nobody(tmp_path):
    """A command captured from r1 and replayed with r1's own identity while r1's agent is paused:
    the world drops it (its tick is past) and counts it; r1 stays where it stopped."""
    out = tmp_path / "rt"
    world_args = ("--duration", "20", "--out", str(out))
    with LocalSwarm(TASK, say=quiet, realtime=True, log_dir=tmp_path / "logs", world_args=world_args) as swarm:
        with Bus(swarm.options("observer")) as watch, Bus(swarm.options("robot-r1")) as rogue:
            captured: list[bytes] = []
            watch.subscribe(
                swarm.keys.cmd_vel("r1"),
                lambda key, p: captured.append(p) if np.hypot(*wire.decode(p, key).vel) > 1.0 else None,
            )
            assert wait_for(lambda: len(captured) > 3, 15), "r1 never moved"
            old = captured[0]
            os.kill(swarm.procs["r1"].pid, signal.SIGSTOP)
            try:
                time.sleep(1.0)  # past the command timeout: the world holds r1 at zero
                poses: list[wire.Pose] = []
                watch.subscribe(swarm.keys.world_pose("r1"), lambda key, p: poses.append(wire.decode(p, key)))
                for _ in range(40):
                    rogue.put(swarm.keys.cmd_vel("r1"), old)
                    time.sleep(0.05)
                assert len(poses) > 10
                moved = np.linalg.norm(np.subtract(poses[-1].pos, poses[0].pos))
                assert moved < 1e-9, f"the replayed command moved r1 {moved:.3f} m"
            finally:
                os.kill(swarm.procs["r1"].pid, signal.SIGCONT)
            swarm.kill("world", signal.SIGTERM)
            swarm.procs["world"].wait(timeout=20)
    result = json.loads((out / "result.json").read_text())
    assert result["rejected_commands"].get(swarm.keys.cmd_vel("r1"), 0) >= 40, result["rejected_commands"]


def test_an_estop_with_a_robot_hung_stops_the_others_at_once_and_names_it(tmp_path):
    out = tmp_path / "rt"
    world_args = ("--duration", "30", "--out", str(out))
    with LocalSwarm(TASK, say=quiet, realtime=True, log_dir=tmp_path / "logs", world_args=world_args) as swarm:
        with Bus(swarm.options("operator")) as op, Bus(swarm.options("observer")) as watch:
            assert wait_for(lambda: all(st.episode for st in robot_states(op, swarm.keys).values()), 20)
            zeros: dict[str, float] = {}

            def on_cmd(key: str, p: bytes) -> None:
                c = wire.decode(p, key)
                if c.vel == (0.0, 0.0):
                    zeros.setdefault(c.id, time.monotonic())

            time.sleep(1.0)  # moving
            os.kill(swarm.procs["r1"].pid, signal.SIGSTOP)
            try:
                watch.subscribe(swarm.keys.all_cmd_vel(), on_cmd)
                time.sleep(0.3)
                zeros.clear()
                sent = time.monotonic()
                r = set_estop(op, swarm.swarm, True, "test", timeout_s=2.0)
                for rid in ("r0", "r2", "r3"):
                    assert rid in zeros and zeros[rid] - sent < 0.1, (rid, zeros, sent)
                assert r["unconfirmed"] == ["r1"] and sorted(r["confirmed"]) == ["r0", "r2", "r3"], r
                cli = run_cli("estop", "engage", "--swarm", swarm.swarm, "--timeout", "1")
                assert cli.returncode == 1 and "r1: alive, did NOT confirm" in cli.stderr, cli.stdout + cli.stderr
                status = run_cli("estop", "status", "--swarm", swarm.swarm)
                assert status.returncode == 1 and "r1         alive, not answering" in status.stdout, status.stdout
            finally:
                os.kill(swarm.procs["r1"].pid, signal.SIGCONT)
            released = set_estop(op, swarm.swarm, False, "over")
            assert sorted(released["confirmed"]) == list(swarm.ids) and not released["unconfirmed"]
            swarm.kill("world", signal.SIGTERM)
            swarm.procs["world"].wait(timeout=20)

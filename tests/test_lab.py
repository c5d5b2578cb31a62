"""The paper's hardware swap rehearsed against the lab in a box, through real processes: agents
with ROS 2 Twist drivers, the world reading the real motion-capture client (motioncapture's
optitrack backend) from the lab's NatNet stream, the lab decoding the Twist bytes as a robot
would. Then the faults a lab has: occlusion, a frozen and a jumping rigid body, the e-stop, a
killed agent, an absent mocap server."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import pytest

from lcv import inventory, tasks
from lcv.deploy import lab
from lcv.deploy.estop import set_estop
from lcv.inventory import LabEvent
from tests.helpers import lab_swarm, run_cli

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab.toml"
STALE_S = 0.5  # the agents' stale_s (their default) = the lab bases' own command timeout
MOCAP_STALE_S = 0.2


@pytest.mark.slow
def test_the_hardware_swap_against_the_lab_in_a_box(tmp_path):
    out = tmp_path / "run"
    r = run_cli("up", "antipodal-lab", "--inventory", EXAMPLE, "--lab-sim", "--out", out, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SWAPPED" in r.stdout and "NOT SWAPPED" not in r.stdout, r.stdout
    data = json.loads((out / "result.json").read_text())
    m = data["metrics"]
    assert m["final_goal_error_max_m"] <= 0.05 and m["min_separation_m"] >= 0.16
    reference = lab.reference(tasks.make("antipodal-lab", {}), tasks.get("antipodal-lab").preset)
    assert abs(m["time_to_complete_s"] - reference["time_to_complete_s"]) <= 0.2 * reference["time_to_complete_s"]
    assert data["verdict"]["ok"] and (out / "trajectory.png").stat().st_size > 10_000
    # the episode ends once the swap is done and the robots have stood still a second, not at 30 s
    assert m["time_to_complete_s"] + 0.9 <= data["wall_s"] <= m["time_to_complete_s"] + 3.0, data["wall_s"]
    assert "at their goals" in r.stdout  # progress while it ran
    report = json.loads((out / "lab.json").read_text())["robots"]
    for rid in ("r0", "r1"):  # every sample was a Twist the robot accepted; the last ones are zero
        assert report[rid]["received"] > 100 and report[rid]["rejected"] == {}
        assert report[rid]["last"]["linear"] == [0.0, 0.0, 0.0]
        assert report[rid]["topic_key"].startswith(f"0/omni{int(rid[1]) + 1}/cmd_vel/geometry_msgs::msg::dds_::Twist_/")


def commands(out: Path) -> list[dict]:
    path = out / "lab-commands.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def moving(c: dict) -> bool:
    return any(c["linear"]) or any(c["angular"])


def wait_until(t: float) -> None:
    while time.monotonic() < t:
        time.sleep(0.02)


@pytest.mark.slow
def test_occlusion_freeze_jump_estop_and_a_killed_agent(tmp_path):
    """One rehearsal, scripted: r0 occluded (its robot stops within the stale time, then resumes),
    r1 frozen and r0 jumping (caught, reported), the e-stop (both bases receive only zeros within
    one control period), and r1's agent killed (its base stops by its own timeout)."""
    inv = inventory.load(EXAMPLE)
    events = (
        LabEvent(at_s=2.0, robot="r0", kind="occlude", for_s=1.5),
        LabEvent(at_s=5.0, robot="r1", kind="freeze", for_s=2.0),
        LabEvent(at_s=8.0, robot="r0", kind="jump", for_s=0.3, jump_m=0.4),
    )
    inv = lab.resolve(replace(inv, lab_sim=replace(inv.lab_sim, events=events)), lab_sim=True)
    out = tmp_path / "run"
    with lab_swarm(inv, out) as swarm:
        deadline = time.monotonic() + 30
        while not commands(out) or not any(moving(c) for c in commands(out)):
            assert time.monotonic() < deadline, "the robots never moved"
            time.sleep(0.1)
        t0 = next(c["t"] for c in commands(out) if moving(c))  # the lab times its events from here
        wait_until(t0 + 10.0)
        t_estop = time.monotonic()
        set_estop(swarm.client, swarm.swarm, True, "test")
        wait_until(t0 + 11.0)
        set_estop(swarm.client, swarm.swarm, False, "test over")
        wait_until(t0 + 12.5)
        t_kill = time.monotonic()
        swarm.kill("r1")
        wait_until(t0 + 14.0)
        report = json.loads((out / "lab.json").read_text())
        swarm.kill("world", sig=15)
        swarm.procs["world"].wait(timeout=15)
    log = commands(out)
    r0 = [c for c in log if c["robot"] == "r0"]
    r1 = [c for c in log if c["robot"] == "r1"]
    # occlusion of r0 [2.0, 3.5): zero from mocap stale + agent stale + a period after it began
    occluded = [c for c in r0 if t0 + 2.0 + MOCAP_STALE_S + STALE_S + 0.2 <= c["t"] < t0 + 3.5]
    assert occluded and not any(moving(c) for c in occluded)
    assert any(moving(c) for c in r0 if t0 + 4.0 <= c["t"] < t0 + 5.0), "r0 did not resume after the occlusion"
    # freeze of r1 [5.0, 7.0): caught after freeze_s (0.3 s), then the same chain
    frozen = [c for c in r1 if t0 + 5.0 + 0.3 + STALE_S + 0.3 <= c["t"] < t0 + 7.0]
    assert frozen and not any(moving(c) for c in frozen)
    result = json.loads((out / "result.json").read_text())
    assert result["pose_rejected"]["r0"].get("lost", 0) > 0, result["pose_rejected"]
    assert result["pose_rejected"]["r1"].get("frozen", 0) > 0, result["pose_rejected"]
    assert result["pose_rejected"]["r0"].get("jumped", 0) > 0, result["pose_rejected"]
    assert result["metrics"]["min_separation_m"] >= 0.16
    # e-stop: within one control period (0.1 s) and the latency of the wire, only zeros
    after = [c for c in log if t_estop + 0.15 <= c["t"] < t0 + 11.0]
    assert {c["robot"] for c in after} == {"r0", "r1"} and not any(moving(c) for c in after)
    # the killed agent: no command after it died, and its base stopped by its own timeout
    assert not [c for c in r1 if c["t"] > t_kill + 0.1]
    assert report["robots"]["r1"]["speed_mps"] == 0.0
    assert any(moving(c) for c in r0 if t0 + 11.2 <= c["t"] < t0 + 12.5), "r0 did not move after the release"


@pytest.mark.slow
def test_an_absent_mocap_server_is_a_clear_error_not_a_hang(tmp_path):
    inv = inventory.load(EXAMPLE)
    inv = replace(
        lab.resolve(inv, lab_sim=True),
        mocap=replace(
            inv.mocap, system="optitrack", hostname="127.0.0.1", settings={"port_command": "9"}, timeout_s=1.5
        ),
    )
    path = lab.write_resolved(inv, tmp_path)
    t = time.monotonic()
    r = run_cli(
        "world",
        "--swarm",
        "absent",
        "--task",
        "antipodal-lab",
        "--realtime",
        "--inventory",
        path,
        "--insecure",
        "--listen",
        "tcp/127.0.0.1:0",
        timeout=60,
    )
    assert r.returncode != 0 and "motion capture optitrack at 127.0.0.1: no answer within 1.5 s" in r.stderr
    assert time.monotonic() - t < 20

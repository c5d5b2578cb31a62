"""Recordings through real processes: lcv record takes a swarm's whole wire (observer role, mutual
TLS), a recording replayed as the world's pose source puts the same poses on the wire, and every
batch run leaves an MCAP file whose report draws the run's own picture."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.deploy.local import LocalSwarm
from lcv.deploy.replay import wire_messages
from lcv.transport.trust import swarm_dir
from lcv.world.recording import SUMMARY_NAME, read
from tests.helpers import run_cli

pytestmark = pytest.mark.slow


@pytest.mark.alone  # a recorder must hear a replay in a window of wall time
def test_record_a_swarm_then_replay_its_poses(tmp_path):
    task = tasks.get("antipodal")
    first, second = tmp_path / "first", tmp_path / "second"
    with LocalSwarm(
        task,
        realtime=True,
        world_args=("--duration", "5", "--out", str(first)),
        log_dir=tmp_path / "logs1",
        say=lambda *a, **k: None,
    ) as swarm:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "lcv",
                "record",
                "--swarm",
                swarm.swarm,
                "--duration",
                "3",
                "--out",
                str(tmp_path / "wire.mcap"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 0 and "none dropped" in r.stdout, r.stdout + r.stderr
        swarm.procs["world"].wait(timeout=30)
    messages, meta = wire_messages(tmp_path / "wire.mcap")
    keys = {k for k, _, _ in messages}
    prefix = f"lcv/{swarm.swarm}"
    assert {f"{prefix}/world/r0/pose", f"{prefix}/robot/r3/cmd_vel", f"{prefix}/world/episode"} <= keys
    assert meta["lcv.run"]["identity"] == "observer" and int(meta[SUMMARY_NAME]["dropped"]) == 0
    cmd = next(p for k, p, _ in messages if k == f"{prefix}/robot/r3/cmd_vel")
    assert wire.decode(cmd, "cmd_vel", wire.Command).id == "r3"  # as it was on the wire
    original = read(first / "recording.mcap")
    # the recording as the pose source of a new run: the world puts the recorded poses on the wire
    with LocalSwarm(
        task,
        realtime=True,
        # at half the recorded rate: 10 s of replay, so the recorder below, however late a busy host
        # starts it, hears a good part of it (every pose is still checked against its tick)
        world_args=("--replay", str(first / "recording.mcap"), "--out", str(second), "--rate", "5"),
        log_dir=tmp_path / "logs2",
        say=lambda *a, **k: None,
    ) as swarm2:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "lcv",
                "record",
                "--swarm",
                swarm2.swarm,
                "--duration",
                "3",
                "--out",
                str(tmp_path / "replayed.mcap"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        swarm2.procs["world"].wait(timeout=30)
    replayed, _ = wire_messages(tmp_path / "replayed.mcap")
    poses = [wire.decode(p, k, wire.Pose) for k, p, _ in replayed if k.endswith("/pose") and "/world/" in k]
    assert len(poses) > 40
    ids = original.metadata["ids"]
    for pose in poses:  # every pose an agent received is the original run's pose at that tick
        k = int(pose.stamp)
        assert pose.pos == tuple(original.pos[k][ids.index(pose.id)]), (pose, k)
    # the wire recording played back onto a wire of its own, 4x faster, recorded again
    replay = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lcv",
            "replay",
            str(tmp_path / "wire.mcap"),
            "--speed",
            "4",
            "--swarm",
            "again",
            "--wait",
            "6",  # the recorder below must be up before the first sample, however busy the host
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "as swarm again" in replay.stdout.readline()
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "lcv",
                "record",
                "--swarm",
                "again",
                "--duration",
                "9",  # past the replay's end (6 s of wait, 0.75 s of samples) if it starts within 6 s
                "--out",
                str(tmp_path / "again.mcap"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        assert replay.wait(timeout=30) == 0
        assert not swarm_dir("again").exists()  # its registry entry and folder went with it
    finally:
        if replay.poll() is None:
            replay.kill()
    played, _ = wire_messages(tmp_path / "again.mcap")
    moved = [(k.replace("lcv/again/", f"{prefix}/"), p) for k, p, _ in played]
    assert moved == [(k, p) for k, p, _ in messages]  # every sample, in order, as it was
    span = (played[-1][2] - played[0][2]) / 1e9
    assert span < 0.5 * (messages[-1][2] - messages[0][2]) / 1e9
    again = read(second / "recording.mcap")
    n = min(len(again.tick), len(original.tick))
    assert n > 30 and np.array_equal(again.pos[:n], original.pos[:n])
    assert again.metadata["poses"].startswith("replayed from")


def test_a_batch_run_leaves_a_recording_whose_report_is_the_runs_picture(tmp_path):
    r = run_cli("run", "foraging", "--out", tmp_path / "run")
    assert r.returncode == 0, r.stderr
    rec = read(tmp_path / "run" / "recording.mcap")
    assert rec.complete and rec.metadata["engine"] == "batch" and "controller" in rec.metadata
    assert len(rec.tick) == tasks.get("foraging").steps + 1 and "counters" in rec.env
    r = run_cli("report", tmp_path / "run" / "recording.mcap", "--out", tmp_path / "rep", "--animate", "gif")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rep" / "trajectory.png").read_bytes() == (tmp_path / "run" / "trajectory.png").read_bytes()
    from PIL import Image

    with Image.open(tmp_path / "rep" / "trajectory.gif") as gif:
        assert gif.n_frames >= 50 and gif.size[0] >= 300

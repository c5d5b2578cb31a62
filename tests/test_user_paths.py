"""The README's paths as a new user walks them: a command works on what another command wrote,
and a user's mistake is one line with exit code 2, found before anything starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lcv import tasks, wire
from lcv.deploy.local import LocalSwarm
from lcv.deploy.replay import plan
from tests.helpers import quiet, run_cli

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab.toml"


@pytest.mark.slow
def test_lcv_record_then_lcv_report_and_a_replay_keeps_each_robots_group(tmp_path):
    task = tasks.make("cohesion", {"robots": 6})
    run = tmp_path / "run"
    with LocalSwarm(
        task, realtime=True, world_args=("--duration", "5", "--out", str(run)), log_dir=tmp_path / "logs", say=quiet
    ) as swarm:
        r = run_cli("record", "--swarm", swarm.swarm, "--duration", "3", "--out", tmp_path / "wire.mcap")
        assert r.returncode == 0, r.stdout + r.stderr
        swarm.procs["world"].wait(timeout=30)
    report = run_cli("report", tmp_path / "wire.mcap")
    assert report.returncode == 0, report.stderr
    assert "same_group_clusters" in report.stdout and "inter_intra_ratio" in report.stdout, report.stdout
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    assert data["ticks"] >= 20 and data["task"] == task.id and data["metrics"]["same_group_clusters"] >= 1
    # a run's recording replayed: under <swarm>-replay, every pose with its robot's group
    messages, recorded = plan(run / "recording.mcap")
    assert recorded == swarm.swarm
    poses = [wire.decode(p, k, wire.Pose) for k, p, _ in messages if k.endswith("/pose")]
    groups = dict(zip(swarm.ids, task.group_ids))
    assert poses and {(p.id, p.group) for p in poses} == set(groups.items()), set(groups.items())
    assert sorted(set(groups.values())) == [1, 2, 3]


def test_an_optimizer_name_far_from_every_choice_lists_the_choices():
    r = run_cli("tune", "antipodal", "--optimizer", "bayes")
    assert r.returncode == 2
    assert r.stderr.strip() == "lcv: error: unknown optimizer 'bayes' (choices: bo, cmaes, random)"


def test_deploy_with_a_missing_ssh_key_is_named_before_any_host_is_tried(tmp_path):
    inv = tmp_path / "lab.toml"
    text = EXAMPLE.read_text().split("# --- deploy")[0]
    inv.write_text(
        text + f'\n[deploy]\nknown_hosts = "{tmp_path / "known"}"\n[hosts.omni1]\nkey = "{tmp_path / "nokey"}"\n'
    )
    (tmp_path / "known").write_text("")
    r = run_cli("deploy", "check", "--inventory", inv)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.startswith(f"lcv: error: {inv}: hosts.omni1.key: the SSH key {tmp_path / 'nokey'} does not exist")
    assert len(r.stderr.strip().splitlines()) == 1 and r.stdout == ""


def test_a_run_that_cannot_start_says_why_without_an_exception_class():
    """Exit 1 with its reason in one line, never the class name of an error."""
    r = run_cli("params", "get", "--swarm", "nothere", "--connect", "tcp/127.0.0.1:9")
    assert r.returncode == 1 and r.stderr.startswith("lcv: cannot open a Zenoh client session on tcp/127.0.0.1:9")
    assert "Error" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_list_of_running_swarms_leaves_out_the_gone(tmp_path):
    """A swarm whose world died is not listed: neither when its pid is a zombie nor when a later
    process has been given its pid."""
    from lcv.transport.trust import find_swarm, register_swarm, running_swarms, unregister_swarm

    live = register_swarm("alive-one", "tcp/127.0.0.1:1", None, os.getpid())
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and Path(f"/proc/{dead.pid}/stat").read_text().split(") ")[1][0] != "Z":
        time.sleep(0.01)
    zombie = register_swarm("zombie-one", "tcp/127.0.0.1:2", None, dead.pid)
    reused = register_swarm("reused-one", "tcp/127.0.0.1:3", None, os.getpid())
    entry = json.loads(reused.read_text())
    reused.write_text(json.dumps({**entry, "started": "1"}))  # its pid is now another process's
    try:
        assert find_swarm("alive-one") is not None
        assert find_swarm("zombie-one") is None and find_swarm("reused-one") is None
        assert "alive-one" in running_swarms() and not {"zombie-one", "reused-one"} & set(running_swarms())
    finally:
        dead.wait()
        for e in (live, zombie, reused):
            unregister_swarm(e)


@pytest.fixture
def small_files():
    """Processes started inside the block may write no file beyond 16 KB (RLIMIT_FSIZE, inherited
    by every child): a recording fills up after a few seconds, as on a full disk."""
    import contextlib
    import resource

    @contextlib.contextmanager
    def limit():
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (16384, hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))

    return limit


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["stop", "continue"])
def test_a_recording_that_cannot_be_written_stops_the_robots_or_goes_on_as_asked(tmp_path, small_files, mode):
    from lcv.world.recording import read

    out = tmp_path / "rt"
    swarm = LocalSwarm(
        tasks.get("antipodal"),
        realtime=True,
        log_dir=tmp_path / "logs",
        say=quiet,
        world_args=("--duration", "6", "--out", str(out), "--on-record-error", mode),
    )
    with small_files():
        swarm.start()
    try:
        swarm.procs["world"].wait(timeout=40)
        log = (tmp_path / "logs" / "world.log").read_text()
        assert "Traceback" not in log, log[-2000:]
        assert "could not be written (File too large)" in log, log[-2000:]
        if mode == "stop":
            assert swarm.procs["world"].returncode == 1
            assert "every robot e-stopped" in log.splitlines()[-1], log[-1000:]
            for rid in swarm.ids:  # every robot heard the world's e-stop before the world went
                assert "e-stop ENGAGED: world: the recording" in (tmp_path / "logs" / f"{rid}.log").read_text(), rid
        else:
            assert swarm.procs["world"].returncode == 0, log[-2000:]
            result = json.loads((out / "result.json").read_text())
            assert "could not be written" in result["recording_error"] and result["wall_s"] >= 5.5
        rec = read(out / "recording.mcap")  # what reached the disk reads as a recovered recording
        assert not rec.complete and len(rec.tick) > 5
    finally:
        swarm.stop()

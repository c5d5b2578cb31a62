"""Faults injected into real swarms: single messages that used to kill an agent, killed and
frozen processes, a killed launcher, two launches at once, a swarm looked up by name, a torn
trial log, a flood of huge parameter updates."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.deploy.local import LocalSwarm
from lcv.deploy.params import robot_states
from lcv.transport.trust import register_swarm, state_dir, swarm_dir, unregister_swarm
from lcv.world.recording import read
from tests.helpers import process_running, quiet, run_cli, stop_group

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def swarm_pids(name: str) -> dict[str, int]:
    """pid of every process whose command line names ``--swarm name``: {"world" | robot id: pid}."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        argv = [a.decode(errors="replace") for a in argv]
        if "--swarm" in argv and argv[argv.index("--swarm") + 1 : argv.index("--swarm") + 2] == [name]:
            if "lcv.world" in argv:
                out["world"] = int(d.name)
            elif "--id" in argv:
                out[argv[argv.index("--id") + 1]] = int(d.name)
    return out


def wait_for(cond, timeout_s: float, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


def lcv_up(*args, out: Path) -> subprocess.Popen:
    log = open(out.parent / f"{out.name}.launcher.log", "wb")
    return subprocess.Popen(
        [sys.executable, "-m", "lcv", "up", *map(str, args), "--out", str(out)],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        cwd=ROOT,
    )


def wait_for_swarm(name: str, up: subprocess.Popen, out: Path, n: int = 5, timeout_s: float = 30.0) -> dict:
    """The swarm's pids once its world and agents (n processes) are running; if they are not in
    time, fail saying what is running, whether the launcher exited, and the end of its log."""
    if wait_for(lambda: len(swarm_pids(name)) == n, timeout_s):
        return swarm_pids(name)
    log = out.parent / f"{out.name}.launcher.log"
    tail = log.read_text(errors="replace").splitlines()[-15:] if log.exists() else ["(no launcher log)"]
    pytest.fail(
        f"swarm {name}: {sorted(swarm_pids(name))} running after {timeout_s:g} s, launcher "
        f"{'exited with ' + str(up.returncode) if up.poll() is not None else 'running'}; its log ends:\n"
        + "\n".join(tail)
    )


def test_single_messages_that_used_to_kill_an_agent_are_dropped(tmp_path):
    """A Pose stamped 1e308, a Tick whose vel has the wrong shape, an Episode that puts the robot
    past index N-1, a foraging Env with the wrong number of counters: every robot lives on."""
    task = tasks.get("foraging")
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs", secure=False) as swarm:
        k = swarm.keys
        assert swarm.run_episode(steps=5).ok
        bad_pose = wire.msgpack.packb(
            {
                "schema": wire.SCHEMA,
                "type": "pose",
                "id": "r0",
                "stamp": 1e308,
                "pos": [0.0, 0.0],
                "vel": [0.0, 0.0],
                "group": 0,
            }
        )
        tick = wire.Tick(
            episode="x", tick=0, robots=None, pos=np.zeros((5, 2)), vel=np.zeros((3, 2)), env={"counters": np.zeros(36)}
        )
        past = wire.Episode(
            episode="past",
            task=task.id,
            order="sequential",
            steps=5,
            ids=("a", "b", "c", "d", "e", "f", "r4"),
            controller=None,
            version=99,
            realtime=False,
            rate_hz=20.0,
            scenario=task.scenario.to_json(),
        )
        env = wire.Env(stamp=1.0, arrays={"counters": np.zeros(7)})
        for _ in range(3):
            swarm.client.put(k.world_pose("r0"), bad_pose)
            swarm.client.put(k.tick, wire.encode(tick))
            swarm.client.put(k.episode, wire.encode(past))
            swarm.client.put(k.env, wire.encode(env))
        time.sleep(0.5)
        assert all(p.poll() is None for p in swarm.procs.values())
        reply = swarm.run_episode(steps=20)
        assert reply.ok, reply.error
        logs = "".join((tmp_path / "logs" / f"{n}.log").read_text() for n in swarm.procs)
        assert "Traceback" not in logs
        assert "stamp" in logs and "environment arrays" in logs and "episode names 7 robots" in logs


def test_a_killed_agent_is_reported_by_id_and_time_and_lcv_up_exits_non_zero(tmp_path):
    out = tmp_path / "up"
    up = lcv_up("antipodal", "--realtime", "--duration", "6", "--swarm", "faultkill", out=out)
    try:
        wait_for_swarm("faultkill", up, out)
        time.sleep(2.0)
        os.kill(swarm_pids("faultkill")["r2"], signal.SIGKILL)
        up.wait(timeout=40)
    finally:
        stop_group(up)
    text = (tmp_path / "up.launcher.log").read_text()
    assert up.returncode == 1, text
    assert "ROBOT LOST: r2 at" in text
    data = json.loads((out / "result.json").read_text())
    ((t_s, tick),) = data["robots_lost"]["r2"]
    assert 0.0 < t_s < 5.0 and tick > 0  # killed 2 s after the processes were up (the run starts once all are ready)
    assert "robot r2 LOST at" in (out / "logs" / "world.log").read_text()


def recorded_since(path: Path, t_s: float) -> set[str]:
    """The robots whose first command (a "version" event) a recording, whole or torn, holds, once
    it holds a tick at or after ``t_s`` [s] on the run's clock; else nothing."""
    rec = read(path)
    if not len(rec.t) or rec.t[-1] < t_s:
        return set()
    return {e["robot"] for e in rec.events if e["kind"] == "version"}


def test_a_killed_world_leaves_a_recording_of_all_but_its_last_second_and_its_events_that_lcv_report_reads(tmp_path):
    out = tmp_path / "up"
    up = lcv_up("antipodal", "--realtime", "--duration", "60", "--swarm", "faultworld", out=out)
    try:
        wait_for_swarm("faultworld", up, out)
        assert wait_for(lambda: (out / "recording.mcap").exists(), 30)
        # r2 dies 2 s into the run, on the run's clock as the file tells it (a loaded host starts the
        # run later than the file), after every robot's first command is in the file
        assert wait_for(lambda: recorded_since(out / "recording.mcap", 2.0) == {"r0", "r1", "r2", "r3"}, 30)
        os.kill(swarm_pids("faultworld")["r2"], signal.SIGKILL)  # an event the run's end never writes
        time.sleep(7.0)
        os.kill(swarm_pids("faultworld")["world"], signal.SIGKILL)
        up.wait(timeout=30)
    finally:
        stop_group(up)
    text = (tmp_path / "up.launcher.log").read_text()
    assert up.returncode == 1 and "were recovered from" in text, text
    r = run_cli("report", out / "recording.mcap", "--json", "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    events = read(out / "recording.mcap").events  # written as they happened, not at the end
    assert {e["robot"] for e in events if e["kind"] == "version"} == {"r0", "r1", "r2", "r3"}, events
    (lost,) = [e for e in events if e["kind"] == "lost"]
    assert lost["robot"] == "r2" and 2.0 < lost["t"] < 9.0 and lost["tick"] > 0, lost
    # the world died 7 s after r2, on the run's own clock (lost["t"]): at most its last second is lost
    # (measured from the run's start, not from the file's creation: a slower host starts later)
    min_span = lost["t"] + 7.0 - 1.0
    assert rep["complete"] is False and rep["span_s"] >= min_span, (min_span, rep)
    assert rep["ticks"] >= int(10 * min_span) and (tmp_path / "rep" / "trajectory.png").exists()
    assert wait_for(lambda: not swarm_pids("faultworld"), 5), swarm_pids("faultworld")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGHUP])
def test_whatever_stops_the_launcher_stops_its_world_and_agents_within_a_second(tmp_path, sig):
    name = f"orphan{int(sig)}"
    out = tmp_path / "up"
    up = lcv_up("antipodal", "--realtime", "--duration", "60", "--swarm", name, out=out)
    try:
        pids = wait_for_swarm(name, up, out)
        time.sleep(1.0)
        os.kill(up.pid, sig)  # the launcher alone, not its process group
        gone = wait_for(lambda: not any(process_running(p) for p in pids.values()), 3.0)
        left = {n: p for n, p in pids.items() if process_running(p)}
        assert gone, f"still running after the launcher got {sig.name}: {left}"
    finally:
        stop_group(up)
        for p in swarm_pids(name).values():
            os.kill(p, signal.SIGKILL)
    if sig != signal.SIGKILL:  # a clean stop still writes the run
        assert (out / "result.json").exists() or (out / "recording.mcap").exists()


def test_two_launches_at_the_same_moment_both_run_and_are_found_by_name(tmp_path):
    ups = [lcv_up("antipodal", "--set", "steps=30", "--swarm", f"twin{i}", out=tmp_path / f"up{i}") for i in range(2)]
    try:
        for up in ups:
            up.wait(timeout=90)
    finally:
        for up in ups:
            stop_group(up)
    for i, up in enumerate(ups):
        assert up.returncode == 0, (tmp_path / f"up{i}.launcher.log").read_text()
        assert json.loads((tmp_path / f"up{i}" / "result.json").read_text())["steps"] == 30


def test_what_a_killed_launcher_left_under_a_swarm_name_does_not_stop_the_next_launch(tmp_path):
    """A launcher killed while removing its state folder left half of its throwaway authority
    (CI: "has one of ca.pem and ca.key but not the other", and that name could never run again);
    the next launch starts afresh, and sweeps what other killed launchers left."""
    d = swarm_dir("leftover")
    (d / "pki").mkdir(parents=True)
    (d / "pki" / "ca.pem").write_text("half of an authority")
    (d / "swarm.json").write_text(
        json.dumps({"swarm": "leftover", "endpoint": "tls/127.0.0.1:1", "pki": None, "pid": 2**22 + 1})
    )  # above pid_max: never a live process
    aside = state_dir() / ".removed-0123"  # renamed aside by a launcher killed before it removed it
    (aside / "pki").mkdir(parents=True)
    other = swarm_dir("otherdead")  # another killed launcher's throwaway keys
    (other / "pki" / "robot-r0").mkdir(parents=True)
    stale = swarm_dir("deadworld")  # the registry entry of a world killed by hand
    stale.mkdir()
    (stale / "swarm.json").write_text((d / "swarm.json").read_text().replace("leftover", "deadworld"))
    live = register_swarm("liveworld", "tls/127.0.0.1:1", None, os.getpid())  # this process stands in for a world
    up = lcv_up("antipodal", "--set", "steps=30", "--swarm", "leftover", out=tmp_path / "up")
    try:
        up.wait(timeout=90)
        assert up.returncode == 0, (tmp_path / "up.launcher.log").read_text()
        assert json.loads((tmp_path / "up" / "result.json").read_text())["steps"] == 30
        assert not d.exists() and not aside.exists() and not other.exists() and not stale.exists()
        assert live.exists()  # a live world's entry is kept
    finally:
        stop_group(up)
        unregister_swarm(live)


def test_a_second_launch_under_a_running_swarms_name_is_refused_and_the_first_runs_on(tmp_path):
    task = tasks.get("antipodal")
    with LocalSwarm(task, say=quiet, swarm="twice", log_dir=tmp_path / "logs") as swarm:
        held = sorted(p.name for p in swarm.pki.iterdir())
        r = run_cli("up", "antipodal", "--set", "steps=5", "--swarm", "twice", "--out", tmp_path / "second")
        assert r.returncode == 2, r.stdout + r.stderr
        assert "swarm 'twice' is already running on this machine" in r.stderr, r.stderr
        assert sorted(p.name for p in swarm.pki.iterdir()) == held  # the refused launch removed nothing
        reply = swarm.run_episode(steps=5)
        assert reply.ok and reply.pos.shape[0] == 6, reply.error
    assert not swarm_dir("twice").exists()


def test_a_swarm_is_found_by_name_and_a_missing_one_is_named(tmp_path):
    task = tasks.get("antipodal")
    with LocalSwarm(task, say=quiet, swarm="findme", log_dir=tmp_path / "logs"):
        r = run_cli("params", "get", "--swarm", "findme", "--json")
        assert r.returncode == 0, r.stderr
        assert sorted(json.loads(r.stdout)) == ["r0", "r1", "r2", "r3"]
        other = run_cli("params", "get", "--swarm", "notthere")
        assert other.returncode == 2  # the user's mistake: one line, no class name
        assert other.stderr.strip() == (
            "lcv: error: --swarm notthere: no swarm of that name is running on this machine (running: findme); "
            "for a swarm elsewhere pass --connect ENDPOINT (and --identity DIR)"
        ), other.stderr


def test_a_torn_trial_log_is_set_aside_and_the_evaluation_redone(tmp_path):
    d = tmp_path / "tune"
    r = run_cli("tune", "antipodal", "--calls", 12, "--seed", 3, "--no-report", "--json", "--out", d)
    assert r.returncode == 0, r.stderr
    log = d / "trials.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    log.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])  # killed mid-write
    rep = run_cli("report", d, "--mc-trials", 0, "--json", "--out", tmp_path / "rep")
    assert rep.returncode == 0, rep.stderr  # a torn tail does not stop the report
    again = run_cli("tune", "--resume", d, "--calls", 14, "--no-report", "--json")
    assert again.returncode == 0, again.stderr
    assert "its last line was torn" in again.stderr
    assert (d / "trials.jsonl.torn").read_text().strip() == lines[-1][: len(lines[-1]) // 2].strip()
    trials = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(trials) == 14 and [t["trial"] for t in trials] == list(range(14))


def test_a_flood_of_huge_parameter_updates_leaves_the_world_small(tmp_path):
    task = tasks.get("antipodal")
    with LocalSwarm(task, say=quiet, log_dir=tmp_path / "logs", secure=False) as swarm:
        world = swarm.procs["world"].pid

        def rss_mb() -> float:
            line = next(x for x in Path(f"/proc/{world}/status").read_text().splitlines() if x.startswith("VmRSS"))
            return int(line.split()[1]) / 1024

        before = rss_mb()
        huge = wire.encode(
            wire.ParamsUpdate(version=1, controller={"P": np.ones((1000, 1000)).tolist()}, robots=("r99",))
        )  # 9 MB
        growth = []
        for _ in range(3):  # three floods of 20, on the swarm's key, which the world and every robot hear
            for _ in range(20):
                swarm.client.put(swarm.keys.params, huge)
            time.sleep(1.0)
            growth.append(rss_mb() - before)
        small = {"P": np.zeros((4, 3)).tolist()}
        for v in range(21, 221):  # 200 well-formed updates for a robot that does not exist
            swarm.client.put(
                swarm.keys.robot_params("nobody"),
                wire.encode(wire.ParamsUpdate(version=v, controller=small, robots=("nobody",))),
            )
        time.sleep(1.0)
        t0 = time.monotonic()
        ((key, payload, _),) = swarm.client.query(swarm.keys.params_state, timeout_s=5)
        took = time.monotonic() - t0
        state = wire.decode(payload, key, wire.ParamsState)
        assert state.updates == () and len(payload) < 1000 and took < 1.0
        # Zenoh's own reassembly buffers for 9 MB messages take some tens of MB once (the issue saw
        # 800 MB: the ledger kept every update); after that, more floods cost nothing more.
        assert growth[2] - growth[0] < 20 and growth[2] < 100, growth
        assert swarm.run_episode(steps=10).ok
        assert "dropped a message of" in (tmp_path / "logs" / "world.log").read_text()
        states = robot_states(swarm.client, swarm.keys)
        assert all(st.digest == task.preset.digest() for st in states.values()), states


def test_a_bad_params_file_is_refused_locally_before_anything_is_sent(tmp_path):
    task = tasks.get("antipodal")
    bad = {
        "shape.toml": ("P = [[1.0, 2.0]]\n", "expected 4 x 3"),
        "nan.toml": ("P = [[nan, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]\n", "not a finite number"),
        "fast.toml": ("max_speed_mps = 50.0\n", "exceeds this robot's limit"),
    }
    with LocalSwarm(task, say=quiet, swarm="localcheck", log_dir=tmp_path / "logs") as swarm:
        for name, (text, fragment) in bad.items():
            f = tmp_path / name
            f.write_text(text)
            r = run_cli("params", "set", f, "--swarm", "localcheck")
            assert r.returncode == 2, r.stdout + r.stderr
            assert fragment in r.stderr and str(f) in r.stderr and "nothing was sent" in r.stderr
        assert all(st.version == 0 for st in robot_states(swarm.client, swarm.keys).values())


def mutated_messages(rng: np.random.Generator, keys: list[str], episode: str):
    """An endless stream of (key, payload): malformed bytes, truncated msgpack, deep nesting, and
    real messages with one field replaced by a value of another kind or an extreme one."""
    templates = [
        wire.Pose(id="r0", stamp=1.0, pos=(0.0, 0.0), vel=(0.0, 0.0), group=0),
        wire.Command(id="r1", episode=episode, tick=1, vel=(1.0, 0.0), version=0, stamp=0.0, realtime=True),
        wire.Tick(episode=episode, tick=1, robots=None, pos=np.zeros((4, 2)), vel=np.zeros((4, 2))),
        wire.ParamsUpdate(version=5, controller={"P": np.zeros((4, 3)).tolist()}),
        wire.Estop(engaged=False, reason="fuzz"),
        wire.Env(stamp=1.0, arrays={"counters": np.zeros(3)}),
        wire.Ready(id="r2", episode=episode, version=0, instance="x"),
        wire.Ack(id="r3", version=1, state="applied", reason=None, running=1, digest="d"),
    ]
    extremes = [
        float("nan"),
        float("inf"),
        1e308,
        -1e308,
        2**63,
        2**64 - 1,
        -1,
        "",
        "x" * 10_000,
        None,
        [],
        {},
        [1.0] * 5,
        {"shape": [1000000000], "f8": b""},
        True,
    ]
    while True:
        kind = rng.integers(5)
        key = keys[rng.integers(len(keys))]
        if kind == 0:
            yield key, rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:
            whole = wire.encode(templates[rng.integers(len(templates))])
            yield key, whole[: int(rng.integers(0, len(whole)))]
        elif kind == 2:
            depth = int(rng.integers(10, 2000))
            yield key, b"\x91" * depth + b"\xc0"  # nested one-element arrays
        else:
            body = wire.msgpack.unpackb(wire.encode(templates[rng.integers(len(templates))]), raw=False)
            name = list(body)[int(rng.integers(2, len(body)))] if len(body) > 2 else "type"
            body[name] = extremes[int(rng.integers(len(extremes)))]
            try:
                yield key, wire.msgpack.packb(body, use_bin_type=True)
            except (OverflowError, TypeError, ValueError):
                continue


def test_a_60_s_fuzz_of_every_key_kills_nothing_leaks_nothing_and_keeps_the_envelope(tmp_path):
    task = tasks.get("antipodal")
    out = tmp_path / "rt"
    seconds, rate_per_s = 60.0, 400
    with LocalSwarm(
        task,
        say=quiet,
        realtime=True,
        secure=False,
        log_dir=tmp_path / "logs",
        world_args=("--duration", str(seconds + 15), "--out", str(out)),
    ) as swarm:
        k = swarm.keys
        keys = [k.episode, k.tick, k.params, k.estop, k.env, k.params_state, k.estop_state]
        for rid in swarm.ids:
            keys += [
                k.world_pose(rid),
                k.robot_tick(rid),
                k.robot_pose(rid, (0, 0)),
                k.robot_pose(rid, (-1, 0)),
                k.cmd_vel(rid),
                k.ready(rid),
                k.ack(rid),
                k.robot_params(rid),
            ]
        time.sleep(4.0)  # every robot in the episode
        pids = {name: p.pid for name, p in swarm.procs.items()}

        def rss() -> dict[str, float]:
            out = {}
            for name, pid in pids.items():
                line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("VmRSS"))
                out[name] = int(line.split()[1]) / 1024
            return out

        rng = np.random.default_rng(13)
        stream = mutated_messages(rng, keys, "unknown")
        sent = 0

        def fuzz(for_s: float) -> None:
            nonlocal sent
            t0 = time.monotonic()
            while time.monotonic() - t0 < for_s:
                for _ in range(rate_per_s // 20):
                    key, payload = next(stream)
                    swarm.client.put(key, payload, reliable=False)
                    sent += 1
                time.sleep(0.05)

        start = rss()
        # Zenoh takes ~20-40 MB of buffers once, the first time messages of several kB arrive (valid
        # ones too: measured); growth from then on is what a leak would show.
        fuzz(5.0)
        before = rss()
        fuzz(seconds)
        time.sleep(1.0)
        after = rss()
        dead = [n for n, p in swarm.procs.items() if p.poll() is not None]
        states = robot_states(swarm.client, k)
        swarm.kill("world", signal.SIGTERM)
        swarm.procs["world"].wait(timeout=30)
    growth = {n: round(after[n] - before[n], 1) for n in pids}
    warm = {n: round(before[n] - start[n], 1) for n in pids}
    print(
        f"fuzz: {sent} messages in {seconds + 5:g} s; RSS growth MB over {seconds:g} s {growth}; "
        f"zenoh's one-off buffers in the first 5 s {warm}; at start {start}"
    )
    assert not dead, dead
    assert sorted(states) == list(swarm.ids)
    assert max(growth.values()) < 20, growth
    rec = np.load(out / "recording.npz")
    speed = np.linalg.norm(np.diff(rec["pos"], axis=0), axis=-1) / task.dt_s
    assert speed.max() <= task.max_speed_mps * (1 + 1e-9), speed.max()
    logs = "".join((tmp_path / "logs" / f"{n}.log").read_text() for n in pids)
    assert "Traceback" not in logs, logs[-3000:]
    (tmp_path / "fuzz-figures.json").write_text(json.dumps({"sent": sent, "growth_mb": growth, "warm_mb": warm}))


def test_a_paused_robot_is_reported_as_the_run_goes_and_in_the_verdict(tmp_path):
    out = tmp_path / "up"
    up = lcv_up("antipodal", "--realtime", "--duration", "10", "--swarm", "faultpause", out=out)
    try:
        wait_for_swarm("faultpause", up, out)
        assert wait_for(lambda: "tick" in (tmp_path / "up.launcher.log").read_text(), 30)  # the run is going
        r1 = swarm_pids("faultpause")["r1"]
        os.kill(r1, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(r1, signal.SIGCONT)
        up.wait(timeout=60)
    finally:
        stop_group(up)
    text = (tmp_path / "up.launcher.log").read_text()
    lines = text.splitlines()
    held = next(i for i, x in enumerate(lines) if "r1: no command for" in x and "the world holds it at zero" in x)
    again = next(i for i, x in enumerate(lines) if "r1: commands again" in x)
    assert held < again < next(i for i, x in enumerate(lines) if "STALE: r1 held at zero for" in x), text
    assert any("tick" in x and "at their goals" in x and "late" in x for x in lines), text  # progress lines
    assert "STALE: r0" not in text

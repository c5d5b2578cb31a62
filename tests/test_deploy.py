"""lcv deploy against asyncssh's own SSH server on 127.0.0.1: real SSH sessions, real shell
commands in a home folder per "robot computer", real supervisors and agents."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import cli, process_running
from tests.sshd import LoopbackSSH, make_key

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab.toml"


@pytest.fixture
def lab(tmp_path):
    """Two robot computers (h1 runs r0, h2 runs r1) on loopback SSH, and an inventory for them."""
    key = tmp_path / "id_ed25519"
    make_key(key)
    authorized = tmp_path / "authorized_keys"
    authorized.write_text(Path(str(key) + ".pub").read_text())
    ssh = LoopbackSSH()
    servers = {h: ssh.add(tmp_path / h, authorized) for h in ("h1", "h2")}
    known = tmp_path / "known_hosts"
    known.write_text("".join(s.known_hosts_line() for s in servers.values()))

    def inventory(extra_hosts: str = "", hosts=("h1", "h2"), **override) -> Path:
        text = (
            EXAMPLE.read_text()
            .split("# --- deploy")[0]
            .replace('host = "omni1"', f'host = "{hosts[0]}"')
            .replace('host = "omni2"', f'host = "{hosts[1]}"')
            .replace('address = "192.168.10.5"', 'address = "127.0.0.1"')
        )
        text += f'\n[deploy]\nswarm = "t{os.getpid()}"\npki = "pki"\nknown_hosts = "{known}"\n'
        for h, s in servers.items():
            port = override.get(h, s.port)
            text += (
                f'\n[hosts.{h}]\naddress = "127.0.0.1"\nport = {port}\nkey = "{override.get(h + "_key", key)}"\n'
                f'dir = "lcv-{h}"\n'
            )
        f = tmp_path / "lab.toml"
        f.write_text(text + extra_hosts)
        return f

    yield inventory, servers, tmp_path
    ssh.close()


def test_check_reports_python_disk_and_clock_per_host(lab):
    inventory, servers, _ = lab
    code, out, err = cli("deploy", "check", "--inventory", inventory())
    assert code == 0, out + err
    for h in ("h1", "h2"):
        line = next(x for x in out.splitlines() if x.startswith(f"{h}: Python"))
        assert f"Python {sys.version_info[0]}.{sys.version_info[1]}" in line and "MB free" in line
        offset_ms = float(line.split("clock offset ")[1].split(" ms")[0])
        assert abs(offset_ms) < 10 and "WARNING" not in line  # the same clock, a few ms of round trip
    assert "r0: driver ros2: not checked (not installed yet)" in out


def test_a_failing_host_is_one_line_naming_it_and_the_others_carry_on(lab, tmp_path):
    inventory, servers, _ = lab
    stranger = tmp_path / "stranger"
    make_key(stranger)
    closed = __import__("socket").socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()
    code, out, err = cli("deploy", "check", "--inventory", inventory(h2=port))
    assert code == 1 and "h1: Python" in out
    assert f"h2 (root@127.0.0.1:{port}): unreachable" in out and "failed on h2" in err
    code, out, err = cli("deploy", "check", "--inventory", inventory(h1_key=stranger))
    assert code == 1 and f"h1 (root@127.0.0.1:{servers['h1'].port}): the SSH key {stranger} was refused" in out
    assert "h2: Python" in out
    (tmp_path / "known_hosts").write_text(servers["h1"].known_hosts_line())  # h2's host key unknown
    code, out, err = cli("deploy", "check", "--inventory", inventory())
    assert code == 1 and "h2 (root@127.0.0.1:" in out and "its host key is not the one in" in out


def test_start_refuses_a_mixed_swarm(lab):
    inventory, servers, tmp = lab
    for h, sha in (("h1", "a" * 64), ("h2", "b" * 64)):
        (tmp / h / f"lcv-{h}").mkdir()
        (tmp / h / f"lcv-{h}" / "installed.json").write_text(json.dumps({"version": "0.1.0", "sha256": sha}))
    code, out, err = cli("deploy", "start", "--inventory", inventory())
    assert code == 2 and "refusing a mixed swarm: h1 runs 0.1.0 (aaaaaaaaaaaa), h2 runs 0.1.0 (bbbbbbbbbbbb)" in err


def test_a_full_disk_is_named_before_anything_is_copied(lab):
    inventory, servers, tmp = lab
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    small = tmp / "h1" / "lcv-h1"
    small.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(small)], check=True)
    try:
        code, out, err = cli("deploy", "install", "r0", "--inventory", inventory())
        assert code == 1 and "h1: only 1 MB free in lcv-h1; the install needs" in out, out + err
        assert list(small.iterdir()) == []
    finally:
        subprocess.run(["umount", str(small)], check=False)


def fake_install(home: Path, d: str, sha: str = "c" * 64, python: str = f'exec {sys.executable} "$@"') -> None:
    """An install without wheels: the venv's python runs this interpreter (which has lcv-swarm). A
    script, not a symlink: a link to a virtualenv's python elsewhere loses the virtualenv."""
    (home / d / "venv" / "bin").mkdir(parents=True)
    exe = home / d / "venv" / "bin" / "python"
    exe.write_text(f"#!/bin/sh\n{python}\n")
    exe.chmod(0o755)
    (home / d / "installed.json").write_text(json.dumps({"version": "0.1.0", "sha256": sha}))
    (home / d / "inventory.json").write_text("{}")


def test_check_names_an_install_from_before_the_single_import_package(lab):
    """An install whose site-packages has agent/, world/ ... beside a bare lcv/ (as before 0.2)."""
    inventory, servers, tmp = lab
    old = tmp / "old-site"
    for pkg in ("lcv", "agent", "world"):
        (old / pkg).mkdir(parents=True)
        (old / pkg / "__init__.py").write_text("")
    fake_install(tmp / "h1", "lcv-h1", python=f'PYTHONPATH={old} exec {sys.executable} -S "$@"')
    fake_install(tmp / "h2", "lcv-h2")
    code, out, err = cli("deploy", "check", "--inventory", inventory())
    assert code == 1, out + err
    assert (
        "h1: the install in lcv-h1/venv predates lcv's single import package (no lcv.agent): "
        "run 'lcv deploy install' again" in out
    )
    assert "predates" not in "".join(x for x in out.splitlines() if "h2" in x)


@pytest.mark.slow
def test_supervised_agents_start_restart_and_stop_cleanly(lab):
    """The agent is restarted when it dies (here: no world to reach yet, and a kill -9); stop
    leaves nothing running; every verb twice does no harm."""
    inventory, servers, tmp = lab
    inv = inventory()
    for h in ("h1", "h2"):
        fake_install(tmp / h, f"lcv-{h}")
    code, out, err = cli("deploy", "start", "--inventory", inv)
    assert code == 0 and "h1/r0: started" in out and "h2/r1: started" in out, out + err
    code, out, _ = cli("deploy", "start", "--inventory", inv)
    assert code == 0 and "h1/r0: already running" in out
    state = json.loads((tmp / "h1" / "lcv-h1" / "run" / "r0.json").read_text())
    sup = state["supervisor"]
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:  # the agent fails (its inventory is empty) and is restarted
        st = json.loads((tmp / "h1" / "lcv-h1" / "run" / "r0.json").read_text())
        if st["starts"] >= 2:
            break
        time.sleep(0.2)
    assert st["starts"] >= 2 and st["supervisor"] == sup
    code, out, _ = cli("deploy", "status", "--inventory", inv)
    assert code == 0 and "h1/r0: running (supervisor" in out and "0.1.0 (cccccccccccc)" in out
    code, out, _ = cli("deploy", "logs", "r0", "--inventory", inv)
    assert "--- h1/r0" in out and "supervisor: the agent exited with 2; restarting" in out and "h2/r1" not in out
    code, out, _ = cli("deploy", "stop", "--inventory", inv)
    assert code == 0 and "h1/r0: stopped" in out and "h2/r1: stopped" in out
    st = json.loads((tmp / "h1" / "lcv-h1" / "run" / "r0.json").read_text())
    assert not process_running(sup) and not process_running(st.get("agent")) and st["supervisor"] is None
    code, out, _ = cli("deploy", "stop", "--inventory", inv)
    assert code == 0 and "h1/r0: not running" in out


@pytest.mark.slow
def test_the_supervisor_restarts_a_killed_agent_and_stops_it_with_sigterm(tmp_path):
    state, log = tmp_path / "s.json", tmp_path / "a.log"
    marks = tmp_path / "marks"  # one line per start, once the child's SIGTERM handler is in place
    child = [
        sys.executable,
        "-c",
        "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); "
        f"open({str(marks)!r}, 'a').write('up\\n'); time.sleep(60)",
    ]
    sup = subprocess.Popen(
        [sys.executable, "-m", "lcv.deploy.supervise", "--state", str(state), "--log", str(log), "--", *child],
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 10
        while not state.exists() or not json.loads(state.read_text()).get("agent"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        first = json.loads(state.read_text())["agent"]
        while not marks.exists() or marks.read_text().count("up") < 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(first, signal.SIGKILL)
        while json.loads(state.read_text()).get("starts") != 2 or not json.loads(state.read_text()).get("agent"):
            assert time.monotonic() < deadline + 5, state.read_text()
            time.sleep(0.05)
        second = json.loads(state.read_text())["agent"]
        assert second != first and "exited with -9; restarting in 1 s" in log.read_text()
        while not marks.exists() or marks.read_text().count("up") < 2:
            assert time.monotonic() < deadline + 10
            time.sleep(0.05)
        sup.send_signal(signal.SIGTERM)
        assert sup.wait(timeout=15) == 0
        final = json.loads(state.read_text())
        assert final["last_exit"] == 0 and not process_running(second) and final["supervisor"] is None
    finally:
        if sup.poll() is None:
            os.killpg(sup.pid, signal.SIGKILL)


def moved(run: Path, rid: str) -> bool:
    """The lab in a box received a non-zero command for robot rid."""
    f = run / "lab-commands.jsonl"
    lines = f.read_text().splitlines() if f.exists() else []
    return any(json.loads(x)["robot"] == rid and any(json.loads(x)["linear"]) for x in lines if x.strip())


@pytest.mark.slow
def test_install_start_the_swap_a_killed_agent_and_stop(lab):
    """The whole deploy on loopback SSH: wheels built here and installed offline into each robot's
    venv (with only what an agent and its driver need), identities 0600, supervised agents, the
    paper's swap against the lab in a box with the agents on the "robot computers", a kill -9
    (restarted, rejoined), then stop: nothing left running."""
    inventory, servers, tmp = lab
    inv = inventory()
    code, out, err = cli("deploy", "install", "--inventory", inv, "--lab-sim")
    assert code == 0, out + err
    assert "h1: installed lcv-swarm" in out and "h2: installed lcv-swarm" in out
    assert out.count("; C kernel: ") == 2, out  # built on each robot with its own compiler
    venv = tmp / "h1" / "lcv-h1" / "venv"
    site = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True
    )
    names = {p["name"].lower() for p in json.loads(site.stdout)}
    assert {"lcv-swarm", "numpy", "eclipse-zenoh", "rosbags"} <= names
    assert not names & {"matplotlib", "scikit-optimize", "scipy", "asyncssh", "cma", "mcap", "cryptography"}, names
    key = tmp / "h1" / "lcv-h1" / "identity" / "robot-r0" / "key.pem"
    assert key.stat().st_mode & 0o777 == 0o600
    assert not (tmp / "h1" / "lcv-h1" / "identity" / "robot-r1").exists()  # its own key only
    code, out, _ = cli("deploy", "install", "--inventory", inv, "--lab-sim")  # again: no harm
    assert code == 0 and "copying 1 wheels" in out
    code, out, err = cli("deploy", "start", "--inventory", inv)
    assert code == 0, out + err
    try:
        run = tmp / "up"
        up = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lcv",
                "up",
                "antipodal-lab",
                "--inventory",
                str(inv),
                "--deployed",
                "--lab-sim",
                "--out",
                str(run),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 90
            while not moved(run, "r1"):
                assert up.poll() is None and time.monotonic() < deadline, up.stdout.read() if up.stdout else ""
                time.sleep(0.2)
            params = tmp / "slower.toml"  # a hot-swap the restarted agent must pick up before it moves
            params.write_text("max_speed_mps = 0.09\n")
            code, out, err = cli("params", "set", "--swarm", f"t{os.getpid()}", str(params), "--wait")
            assert code == 0, out + err
            st = json.loads((tmp / "h2" / "lcv-h2" / "run" / "r1.json").read_text())
            argv = Path(f"/proc/{st['agent']}/cmdline").read_bytes().split(b"\0")
            assert argv[argv.index(b"--task") + 1] == b"antipodal-lab-v0"  # by id: no entry-point scan
            os.kill(st["agent"], signal.SIGKILL)  # the robot's agent dies mid-swap
            text, _ = up.communicate(timeout=120)
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
        assert up.returncode in (0, 1), text
        assert "waiting for the deployed agents of r0, r1" in text
        result = json.loads((run / "result.json").read_text())
        assert result["robots_lost"].get("r1") and result["robots_rejoined"].get("r1"), result["robots_lost"]
        assert result["metrics"]["min_separation_m"] >= 0.16
        st = json.loads((tmp / "h2" / "lcv-h2" / "run" / "r1.json").read_text())
        assert st["starts"] == 2
        code, out, _ = cli("deploy", "status", "--inventory", inv)
        assert "h2/r1: running" in out and "started 2x" in out
        code, out, _ = cli("deploy", "logs", "r1", "--inventory", inv, "--lines", "400")
        assert "the agent exited with -9; restarting" in out
        after = out.split("exited with -9")[1]  # the restarted agent took v1 before its first command
        assert "now running parameters v1" in after and "robot r1 LOST" not in after
        assert "the law runs on the C kernel" in after
    finally:
        code, out, _ = cli("deploy", "stop", "--inventory", inv)
    assert code == 0 and "h1/r0: stopped" in out and "h2/r1: stopped" in out
    for h, rid in (("h1", "r0"), ("h2", "r1")):
        st = json.loads((tmp / h / f"lcv-{h}" / "run" / f"{rid}.json").read_text())
        assert st["supervisor"] is None and st["agent"] is None
    leftover = subprocess.run(["pgrep", "-f", str(tmp)], capture_output=True, text=True).stdout.split()
    assert leftover == [], leftover


def test_a_long_agent_log_is_rotated_at_a_restart(tmp_path, monkeypatch):
    from lcv.deploy import supervise

    log = tmp_path / "r0.log"
    monkeypatch.setattr(supervise, "LOG_ROTATE_BYTES", 1000)
    log.write_bytes(b"x" * 999)
    supervise.rotate(str(log))
    assert log.exists() and not (tmp_path / "r0.log.1").exists()
    log.write_bytes(b"y" * 1000)
    supervise.rotate(str(log))
    assert not log.exists() and (tmp_path / "r0.log.1").read_bytes() == b"y" * 1000

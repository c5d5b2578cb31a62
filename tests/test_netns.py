"""Two "robot hosts" in network namespaces (created and removed here, ip netns + veth), joined to
a world in a third: agents find the world and each other for one real-time episode."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid

import pytest

from lcv import tasks
from tests.helpers import process_program

pytestmark = pytest.mark.slow  # real processes (python3 -m pytest -m 'not slow' skips them)

NS = {"world": None, "h1": None, "h2": None}


def sh(*cmd, check=True):
    return subprocess.run(list(cmd), check=check, capture_output=True, text=True)


@pytest.fixture
def hosts():
    if os.geteuid() != 0:
        pytest.skip("needs root for ip netns")
    tag = uuid.uuid4().hex[:5]
    names = {k: f"lcv{tag}{k}" for k in NS}
    try:
        for n in names.values():
            sh("ip", "netns", "add", n)
            sh("ip", "-n", n, "link", "set", "lo", "up")
        addr = {}
        for i, h in enumerate(("h1", "h2"), start=1):
            a, b = f"v{tag}w{i}", f"v{tag}h{i}"
            sh("ip", "link", "add", a, "netns", names["world"], "type", "veth", "peer", "name", b, "netns", names[h])
            sh("ip", "-n", names["world"], "addr", "add", f"10.213.{i}.1/24", "dev", a)
            sh("ip", "-n", names[h], "addr", "add", f"10.213.{i}.2/24", "dev", b)
            sh("ip", "-n", names["world"], "link", "set", a, "up")
            sh("ip", "-n", names[h], "link", "set", b, "up")
            addr[h] = f"10.213.{i}.1"
        yield names, addr
    finally:
        for n in names.values():
            sh("ip", "netns", "del", n, check=False)


def spawn(ns, argv, log):
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", *argv],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def stop(procs):
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 5
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)


def test_agents_on_two_hosts_find_the_world_and_each_other(hosts, tmp_path):
    """Mutual TLS across the hosts: the world's certificate names its two addresses."""
    from lcv.transport import pki

    names, addr = hosts
    swarm = f"net{uuid.uuid4().hex[:6]}"
    ids = pki.init(tmp_path / "pki", ["r0", "r1", "r2", "r3"], hosts=(addr["h1"], addr["h2"]))
    assert "robot-r3" in ids
    out = tmp_path / "rt"
    logs = {k: open(tmp_path / f"{k}.log", "wb") for k in ("world", "r0", "r1", "r2", "r3")}
    procs = []
    try:
        procs.append(
            spawn(
                names["world"],
                [
                    "lcv.world",
                    "--swarm",
                    swarm,
                    "--task",
                    "antipodal",
                    "--realtime",
                    "--duration",
                    "14",
                    "--out",
                    str(out),
                    "--listen",
                    f"tls/{addr['h1']}:7447",
                    "--listen",
                    f"tls/{addr['h2']}:7447",
                    "--identity",
                    str(tmp_path / "pki" / "world"),
                    "-v",
                ],
                logs["world"],
            )
        )
        time.sleep(1.0)
        for rid, host in (("r0", "h1"), ("r1", "h1"), ("r2", "h2"), ("r3", "h2")):
            procs.append(
                spawn(
                    names[host],
                    [
                        "lcv.agent",
                        "--swarm",
                        swarm,
                        "--id",
                        rid,
                        "--task",
                        "antipodal",
                        "--connect",
                        f"tls/{addr[host]}:7447",
                        "--identity",
                        str(tmp_path / "pki" / f"robot-{rid}"),
                        "-v",
                    ],
                    logs[rid],
                )
            )
        procs[0].wait(timeout=40)
    finally:
        stop(procs)
        for f in logs.values():
            f.close()
    data = json.loads((out / "result.json").read_text())
    world_log = (tmp_path / "world.log").read_text()[-1500:]
    # Every robot crossed 20 m on commands sent over the network and ends within one control step
    # of its goal. Not "completed": the hand-tuned P moves 5 m/s x 0.1 s = 0.5 m per tick, the
    # goal disk's width, and with real-time jitter a robot can hop across its goal for good
    # (seen: 0.2517-0.2556 m either side of it, every tick, no stale command).
    T = tasks.get("antipodal")
    step_m = T.preset.max_speed_mps * T.dt_s
    assert data["metrics"]["final_goal_error_max_m"] <= step_m, (data["metrics"], data["stale_ticks"], world_log)
    r0 = (tmp_path / "r0.log").read_text()
    # r0 (host 1) hears r2 and r3 (host 2) through the world's router: they start 14.1 m apart
    assert "heard neighbour r2" in r0 and "heard neighbour r3" in r0, r0[-2000:]


def test_the_hardware_swap_with_agents_on_two_robot_hosts(hosts, tmp_path):
    """The lab rehearsal across hosts: agents (with their ROS 2 drivers) on the two robot hosts;
    the world, its mocap client and the lab in a box on the base station. Each robot's router is
    served by the lab from the base, on the address its host reaches."""
    from dataclasses import replace
    from pathlib import Path

    from lcv import inventory
    from lcv.deploy import lab
    from lcv.transport import pki

    names, addr = hosts
    swarm = f"lab{uuid.uuid4().hex[:6]}"
    pki.init(tmp_path / "pki", ["r0", "r1"], hosts=(addr["h1"], addr["h2"]))
    inv = inventory.load(Path(__file__).resolve().parent.parent / "examples" / "lab.toml")
    inv = lab.resolve(inv, lab_sim=True)  # the mocap on the base's loopback, a free NatNet port
    host_of = {"r0": "h1", "r1": "h2"}
    for r in inv.robots:
        inv = inv.with_robot(r.id, driver=replace(r.driver, router=f"tcp/{addr[host_of[r.id]]}:7450"))
    out = tmp_path / "rt"
    resolved = lab.write_resolved(inv, out)
    logs = {k: open(tmp_path / f"{k}.log", "wb") for k in ("lab", "world", "r0", "r1")}
    procs = []
    try:
        procs.append(
            spawn(
                names["world"],
                ["lcv.world.lab", "--inventory", str(resolved), "--out", str(out), "--ready", str(out / "lab.ready")],
                logs["lab"],
            )
        )
        deadline = time.monotonic() + 20
        while not (out / "lab.ready").exists():
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp_path / "lab.log").read_text()
            time.sleep(0.1)
        procs.append(
            spawn(
                names["world"],
                [
                    "lcv.world",
                    "--swarm",
                    swarm,
                    "--task",
                    "antipodal-lab",
                    "--realtime",
                    "--duration",
                    "22",
                    "--out",
                    str(out),
                    "--inventory",
                    str(resolved),
                    "--ids",
                    "r0,r1",
                    "--listen",
                    f"tls/{addr['h1']}:7448",
                    "--listen",
                    f"tls/{addr['h2']}:7448",
                    "--identity",
                    str(tmp_path / "pki" / "world"),
                    "-v",
                ],
                logs["world"],
            )
        )
        time.sleep(1.0)
        for rid, host in host_of.items():
            procs.append(
                spawn(
                    names[host],
                    [
                        "lcv.agent",
                        "--swarm",
                        swarm,
                        "--id",
                        rid,
                        "--task",
                        "antipodal-lab",
                        "--inventory",
                        str(resolved),
                        "--connect",
                        f"tls/{addr[host]}:7448",
                        "--identity",
                        str(tmp_path / "pki" / f"robot-{rid}"),
                        "-v",
                    ],
                    logs[rid],
                )
            )
        procs[1].wait(timeout=60)
    finally:
        stop(procs[1:])
        stop(procs[:1])
        for f in logs.values():
            f.close()
    data = json.loads((out / "result.json").read_text())
    m = data["metrics"]
    assert m["final_goal_error_max_m"] <= 0.05 and m["min_separation_m"] >= 0.16, (
        m,
        (tmp_path / "world.log").read_text()[-1500:],
    )
    report = json.loads((out / "lab.json").read_text())["robots"]
    for rid in ("r0", "r1"):  # the Twist samples crossed from the robot hosts and were accepted
        assert report[rid]["received"] > 100 and report[rid]["rejected"] == {}, report[rid]
    assert "ROS 2 Twist on 0/omni1/cmd_vel" in (tmp_path / "r0.log").read_text()


def test_deploy_to_two_robot_computers_running_sshd(hosts, tmp_path):
    """lcv deploy from the base station to two robot computers (network namespaces with OpenSSH's
    sshd and no registry): check, install, start, the swap against the lab in a box with the agents
    on the robot computers, status, logs, stop; then nothing of ours runs or listens there."""
    import platform as platform_mod
    import shutil
    from pathlib import Path

    from lcv import inventory
    from lcv.deploy import remote
    from tests.sshd import make_key, sshd_config

    if not Path("/usr/sbin/sshd").exists():
        pytest.skip("needs OpenSSH's sshd (.ci/run installs it: apt-get install openssh-server)")
    names, addr = hosts
    robot_addr = {"h1": "10.213.1.2", "h2": "10.213.2.2"}
    for h in ("h1", "h2"):  # a robot reaches every address of the base station through its link
        sh("ip", "-n", names[h], "route", "add", "default", "via", addr[h])
    key = tmp_path / "id_ed25519"
    make_key(key)
    authorized = tmp_path / "authorized_keys"
    authorized.write_text(Path(str(key) + ".pub").read_text())
    Path("/run/sshd").mkdir(exist_ok=True)  # sshd's privilege-separation folder
    known, sshds = "", []
    tag = names["h1"][3:8]
    dirs = {h: f"lcv-{tag}-{h}" for h in ("h1", "h2")}
    try:
        for h in ("h1", "h2"):
            conf = sshd_config(tmp_path / f"sshd-{h}", robot_addr[h], 22, authorized)
            sshds.append(
                subprocess.Popen(
                    [
                        "ip",
                        "netns",
                        "exec",
                        names[h],
                        "/usr/sbin/sshd",
                        "-D",
                        "-f",
                        str(conf),
                        "-E",
                        str(tmp_path / f"sshd-{h}.log"),
                    ],
                    start_new_session=True,
                )
            )
            pub = (tmp_path / f"sshd-{h}" / "ssh_host_ed25519_key.pub").read_text().split()
            known += f"{robot_addr[h]} {pub[0]} {pub[1]}\n"
        (tmp_path / "known_hosts").write_text(known)
        text = (Path(__file__).resolve().parent.parent / "examples" / "lab.toml").read_text().split("# --- deploy")[0]
        text = text.replace('host = "omni1"', 'host = "h1"').replace('host = "omni2"', 'host = "h2"')
        text = text.replace('address = "192.168.10.5"', f'address = "{addr["h1"]}"')
        text += f'\n[deploy]\nswarm = "dep{tag}"\npki = "pki"\nknown_hosts = "{tmp_path / "known_hosts"}"\n'
        for h in ("h1", "h2"):
            text += f'\n[hosts.{h}]\naddress = "{robot_addr[h]}"\nkey = "{key}"\ndir = "{dirs[h]}"\n'
        inv_file = tmp_path / "lab.toml"
        inv_file.write_text(text)
        inv = inventory.load(inv_file)
        glibc = tuple(int(x) for x in platform_mod.libc_ver()[1].split(".")[:2])
        plat = remote.Platform(python=sys.version_info[:2], machine=platform_mod.machine(), glibc=glibc)
        remote.dependency_wheels(plat, remote.robot_requirements(inv, "h1"), print)  # the base's cache, online

        def deploy(*args, timeout=300):
            r = subprocess.run(
                [
                    "ip",
                    "netns",
                    "exec",
                    names["world"],
                    sys.executable,
                    "-m",
                    "lcv",
                    "deploy",
                    *args,
                    "--inventory",
                    str(inv_file),
                ],
                capture_output=True,
                text=True,
                timeout=timeout,
            )
            return r.returncode, r.stdout + r.stderr

        code, out = deploy("check")
        assert code == 0 and "h1: Python 3." in out and "h2: Python 3." in out, out
        t = time.monotonic()
        code, out = deploy("install", "--lab-sim")
        install_s = time.monotonic() - t
        assert code == 0 and "h1: installed lcv-swarm" in out and "h2: installed lcv-swarm" in out, out
        t = time.monotonic()
        code, out = deploy("start")
        start_s = time.monotonic() - t
        assert code == 0 and "h1/r0: started" in out and "h2/r1: started" in out, out
        print(
            f"\ndeploy to 2 netns hosts: install {install_s:.1f} s, start {start_s:.1f} s; "
            f"{[ln for ln in out.splitlines() if 'started' in ln]}"
        )
        code, out = deploy("check")
        assert "r0: driver ros2: not reachable" in out  # no lab yet: the check names it
        run = tmp_path / "up"
        up = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                names["world"],
                sys.executable,
                "-m",
                "lcv",
                "up",
                "antipodal-lab",
                "--inventory",
                str(inv_file),
                "--deployed",
                "--lab-sim",
                "--out",
                str(run),
            ],
            capture_output=True,
            text=True,
            timeout=150,
        )
        assert up.returncode == 0, up.stdout + up.stderr
        assert "SWAPPED" in up.stdout and "NOT SWAPPED" not in up.stdout, up.stdout
        code, out = deploy("status")
        assert code == 0 and "h1/r0: running" in out and "h2/r1: running" in out, out
        code, out = deploy("logs", "--lines", "400")
        assert "--- h1/r0" in out and "ROS 2 Twist on 0/omni1/cmd_vel" in out, out
        code, out = deploy("stop")
        assert code == 0 and "h1/r0: stopped" in out and "h2/r1: stopped" in out, out
        code, out = deploy("stop")
        assert code == 0 and "h1/r0: not running" in out
        for h in ("h1", "h2"):  # only sshd is left in a robot computer, and only it listens
            pids = sh("ip", "netns", "pids", names[h]).stdout.split()
            cmds = [c for c in map(process_program, pids) if c is not None]
            assert all("sshd" in c for c in cmds), cmds
            listening = sh("ip", "netns", "exec", names[h], "ss", "-Htln").stdout.split("\n")
            assert [ln for ln in listening if ln.strip() and ":22 " not in ln] == [], listening
        mb = subprocess.run(["du", "-sm", str(Path.home() / dirs["h1"])], capture_output=True, text=True).stdout
        print(f"installed on a robot: {mb.split()[0]} MB")
    finally:
        stop(sshds)
        for d in dirs.values():
            shutil.rmtree(Path.home() / d, ignore_errors=True)

"""``lcv deploy VERB [ROBOT] --inventory LAB.toml``: put a lab's agents on its robot computers over SSH.

    check     reach every host: Python, free disk, clock offset to this computer (warned beyond
              10 ms), whether each robot's driver is reachable (once installed)
    install   wheels for each robot's platform built here, copied, installed into a venv on the
              robot with no registry access; the resolved inventory; each robot's identity (its
              own key only, 0600)
    start     run each robot's agent under the supervisor (restarts with backoff); refuses a swarm
              of mixed versions unless --allow-mixed
    stop      stop them (the driver sends zero first)
    restart   stop, then start
    status    per robot: running, pid, starts, version and wheel hash
    logs      the end of each robot's agent log

Every verb runs on all hosts at once, is safe to repeat, and names a failed host with its reason
on one line while the others go on (``--fail-fast`` stops at the first).
"""

from __future__ import annotations

import asyncio
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from lcv import inventory, tasks
from lcv.errors import EpisodeError, UserError
from lcv.inventory import Inventory

from . import lab
from . import remote as rm

CLOCK_WARN_S = 0.010
VERBS = ("check", "install", "start", "stop", "restart", "status", "logs")


def say(msg: str) -> None:
    print(msg, flush=True)


def layout(inv: Inventory, host: str) -> dict[str, str]:
    d = inv.host(host).dir.rstrip("/")
    return {
        "dir": d,
        "venv": f"{d}/venv",
        "python": f"{d}/venv/bin/python",
        "wheels": f"{d}/wheels",
        "inventory": f"{d}/inventory.json",
        "identity": f"{d}/identity",
        "installed": f"{d}/installed.json",
        "run": f"{d}/run",
        "log": f"{d}/log",
    }


def agent_command(inv: Inventory, host: str, rid: str) -> str:
    p = layout(inv, host)
    # the task by id, resolved here: a bare name would have every robot scan its installed
    # packages' entry points for newer versions (3.2 MB of an agent's memory for importlib.metadata)
    task = tasks.definition(inv.task).id
    agent = [
        p["python"],
        "-m",
        "lcv.agent",
        "--swarm",
        inv.deploy.swarm,
        "--id",
        rid,
        "--task",
        task,
        "--inventory",
        p["inventory"],
        "--connect",
        f"tls/{inv.world_address}:{inv.world_port}",
        "--identity",
        f"{p['identity']}/robot-{rid}",
        "--wait-for-world",
        "inf",
        "-v",
    ]
    sup = [
        p["python"],
        "-m",
        "lcv.deploy.supervise",
        "--daemon",
        "--state",
        f"{p['run']}/{rid}.json",
        "--log",
        f"{p['log']}/{rid}.log",
        "--",
    ]
    return " ".join(map(shlex.quote, sup + agent))


async def read_json(r: rm.Remote, path: str) -> dict | None:
    text = await r.run(f"cat {shlex.quote(path)} 2>/dev/null || true", check=False)
    try:
        return json.loads(text) if text.strip() else None
    except ValueError:
        return None


async def running(r: rm.Remote, path: str) -> dict | None:
    """The supervisor state of a robot whose supervisor is alive, else None."""
    st = await read_json(r, path)
    if not st or not st.get("supervisor"):
        return None
    pid = int(st["supervisor"])  # a live process, not a zombie nobody reaped yet
    alive = await r.run(f"grep -qs '^State:[[:space:]]*[^Z]' /proc/{pid}/status && echo yes || true", check=False)
    return st if alive.strip() == "yes" else None


# --- the verbs ------------------------------------------------------------------------------------
def check(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        plat, offset = await r.platform()
        p = layout(inv, out.host)
        if plat.python < rm.MIN_PYTHON:
            raise rm.HostError(f"Python {plat.python[0]}.{plat.python[1]} at {r.host.python}; lcv-swarm needs 3.11+")
        for robot in inv.robots_on().get(out.host, []):
            if robot.driver.kind == "rclpy" and not robot.driver.python and not rm.rclpy_wheels_exist(plat):
                raise rm.HostError(
                    f"robot {robot.id}: rclpy's PyPI wheels exist for x86_64 Python 3.11 and 3.12 only, not "
                    f"{plat.machine} Python {plat.python[0]}.{plat.python[1]}: set [robots.driver] python to the "
                    "interpreter of the robot's ROS install (e.g. /usr/bin/python3) and ros_setup to its setup script "
                    "(e.g. /opt/ros/humble/setup.bash)"
                )
        free_mb = await free_space_mb(r, p["dir"])
        warn = "  WARNING: beyond 10 ms, sync the clocks (chrony)" if abs(offset) > CLOCK_WARN_S else ""
        out.lines.append(
            f"{out.host}: Python {plat.python[0]}.{plat.python[1]} {plat.machine} "
            f"glibc {plat.glibc[0]}.{plat.glibc[1]}, {free_mb:,.0f} MB free, clock offset "
            f"{offset * 1000:+.1f} ms{warn}"
        )
        out.data.update(platform=plat, offset_s=offset, free_mb=free_mb)
        installed = await read_json(r, p["installed"])
        if installed is not None and not await has_one_import_root(r, p["python"]):
            out.ok = False
            out.lines.append(
                f"  {out.host}: the install in {p['venv']} predates lcv's single import package "
                f"(no lcv.agent): run 'lcv deploy install' again"
            )
            return
        for robot in inv.robots_on()[out.host]:
            if installed is None:
                out.lines.append(f"  {robot.id}: driver {robot.driver.kind}: not checked (not installed yet)")
                continue
            probe = await r.run(
                f"{shlex.quote(p['python'])} -m lcv.agent.probe "
                f"--inventory {shlex.quote(p['inventory'])} "
                f"--id {shlex.quote(robot.id)}",
                check=False,
            )
            out.lines.append(f"  {robot.id}: {probe.strip() or 'the probe printed nothing'}")
            out.ok &= "not reachable" not in probe

    return run(inv, hosts, work, args)


async def has_one_import_root(r: rm.Remote, python: str) -> bool:
    """Whether a robot's install has the roles inside ``lcv`` (``lcv.agent``), as installs since
    0.2 do; earlier ones put ``agent``, ``world``, ... at the top of site-packages."""
    code = "import importlib.util as u; print(u.find_spec('lcv.agent') is not None)"
    return (await r.run(f"{shlex.quote(python)} -c {shlex.quote(code)}", check=False)).strip() == "True"


async def free_space_mb(r: rm.Remote, path: str) -> float:
    """Free space [MB] where ``path`` is (or its nearest existing parent)."""
    q = shlex.quote(path)
    out = await r.run(f'p={q}; while [ ! -e "$p" ] && [ "$p" != . ]; do p=$(dirname "$p"); done; df -Pk "$p" | tail -1')
    return int(out.split()[3]) / 1024


def install(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    """In three steps: every host's platform and free space (at once); the wheels, here, once per
    platform; then every host's copy and install (at once)."""
    pki_dir = ensure_pki(inv)
    inv_text = lab.resolve(inv, args.lab_sim, deployed=True).to_json()

    async def survey(r: rm.Remote, out: rm.Outcome) -> None:
        plat, _ = await r.platform()
        if plat.python < rm.MIN_PYTHON:
            raise rm.HostError(f"Python {plat.python[0]}.{plat.python[1]}; lcv-swarm needs 3.11+")
        d = layout(inv, out.host)["dir"]
        free_mb = await free_space_mb(r, d)
        if free_mb < rm.MIN_INSTALL_MB:  # before any work: a full disk is named at once
            raise rm.HostError(f"only {free_mb:.0f} MB free in {d}; the install needs {rm.MIN_INSTALL_MB} MB")
        out.data["platform"] = plat

    surveyed = run(inv, hosts, survey, args)
    ready = [o for o in surveyed if o.ok]
    if not ready:
        return surveyed
    own = rm.project_wheel()
    wheels: dict[str, list[Path]] = {}
    for o in ready:
        plat = o.data["platform"]
        if plat.key not in wheels:
            reqs = sorted(
                {q for h in ready if h.data["platform"].key == plat.key for q in rm.robot_requirements(inv, h.host)}
            )
            say(f"wheels for {plat.key} ...")
            wheels[plat.key] = rm.dependency_wheels(plat, reqs, say) + [own]

    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        t0 = time.monotonic()
        host, p = out.host, layout(inv, out.host)
        plat = next(o.data["platform"] for o in ready if o.host == host)
        reqs = rm.robot_requirements(inv, host)
        need_mb = 4 * sum(w.stat().st_size for w in wheels[plat.key]) / 2**20  # the wheels, unpacked, headroom
        free_mb = await free_space_mb(r, p["dir"])
        if free_mb < need_mb:
            raise rm.HostError(f"only {free_mb:.0f} MB free in {p['dir']}; the install needs {need_mb:.0f} MB")
        await r.run(f"mkdir -p {p['wheels']} {p['run']} {p['log']} && chmod 700 {p['dir']}")
        have = set((await r.run(f"ls {p['wheels']}", check=False)).split())
        todo = [w for w in wheels[plat.key] if w.name not in have or w == own]
        say(f"{host}: copying {len(todo)} wheels ({sum(w.stat().st_size for w in todo) / 2**20:.1f} MB) ...")
        for w in todo:
            await r.put(w, f"{p['wheels']}/{w.name}")
        say(f"{host}: installing into {p['venv']} (no registry) ...")
        py = shlex.quote(r.host.python)
        await r.run(f"[ -x {p['python']} ] || {py} -m venv {p['venv']}")
        pip = f"{p['python']} -m pip install -q --disable-pip-version-check --no-index --find-links {p['wheels']}"
        await r.run(f"{pip} {' '.join(shlex.quote(q) for q in reqs)}")
        await r.run(f"{pip} --no-deps --force-reinstall {p['wheels']}/{own.name}")
        # the law in C for the agents, built with the robot's own compiler (none: they run lcv.lean)
        kernel = (await r.run(f"{p['python']} -m lcv.kernel 2>&1", check=False)).strip().splitlines()
        await r.run(f"cat > {p['inventory']}", input=inv_text)
        for robot in inv.robots_on()[host]:
            ident = f"{p['identity']}/robot-{robot.id}"
            await r.run(f"mkdir -p {ident} && chmod 700 {p['identity']} {ident}")
            for f in ("cert.pem", "ca.pem", "key.pem"):
                await r.put(pki_dir / f"robot-{robot.id}" / f, f"{ident}/{f}")
            await r.run(f"chmod 600 {ident}/key.pem")
        version = await r.run(f"{p['python']} -c 'import importlib.metadata as m; print(m.version(\"lcv-swarm\"))'")
        info: dict[str, Any] = {
            "version": version.strip(),
            "wheel": own.name,
            "sha256": rm.sha256(own),
            "platform": plat.key,
            "requirements": reqs,
            "installed_at": time.time(),
            "kernel": kernel[-1] if kernel else "no C kernel",
        }
        await r.run(f"cat > {p['installed']}", input=json.dumps(info))
        size = (await r.run(f"du -sm {p['dir']} | cut -f1")).strip()
        out.lines.append(
            f"{host}: installed lcv-swarm {info['version']} ({info['sha256'][:12]}) for "
            f"{', '.join(r_.id for r_ in inv.robots_on()[host])}: {size} MB in {p['dir']}, "
            f"{time.monotonic() - t0:.1f} s; {info['kernel']}"
        )
        out.data.update(info=info, megabytes=int(size))

    installed = run(inv, [o.host for o in ready], work, args)
    return [o for o in surveyed if not o.ok] + installed


def ensure_pki(inv: Inventory) -> Path:
    """The lab's identities (made here when absent: a CA, the world naming its address, one per robot)."""
    from lcv.transport import pki

    folder = inv.relative(inv.deploy.pki)
    missing = [rid for rid in inv.ids if not (folder / f"robot-{rid}" / "key.pem").is_file()]
    if missing:
        if (folder / "ca" / "key.pem").is_file() or (folder / "ca.pem").is_file():
            raise UserError(
                f"{folder}: has no identity for {', '.join(missing)}; make the lab's PKI again "
                f"(lcv pki init {folder} --robots {','.join(inv.ids)} --world-host {inv.world_address})"
            )
        say(f"making the lab's identities in {folder} (world host {inv.world_address}) ...")
        pki.init(folder, list(inv.ids), hosts=(inv.world_address,))
    return folder


def status(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        p = layout(inv, out.host)
        info = await read_json(r, p["installed"])
        out.data["installed"] = info
        version = "not installed" if not info else f"{info['version']} ({info['sha256'][:12]})"
        for robot in inv.robots_on()[out.host]:
            st = await running(r, f"{p['run']}/{robot.id}.json")
            if st is None:
                last = await read_json(r, f"{p['run']}/{robot.id}.json")
                why = "" if not last else f", last exit {last.get('last_exit')}"
                out.lines.append(f"{out.host}/{robot.id}: stopped{why}; {version}")
                out.data.setdefault("running", {})[robot.id] = False
            else:
                up = time.time() - (st.get("started_at") or time.time())
                agent = st.get("agent") or "restarting"
                out.lines.append(
                    f"{out.host}/{robot.id}: running (supervisor {st['supervisor']}, agent {agent}, "
                    f"up {up:.0f} s, started {st['starts']}x); {version}"
                )
                out.data.setdefault("running", {})[robot.id] = True

    return run(inv, hosts, work, args)


def start(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    if not args.allow_mixed:
        check_versions(inv, hosts, args)

    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        p = layout(inv, out.host)
        if await read_json(r, p["installed"]) is None:
            raise rm.HostError(f"not installed (lcv deploy install --inventory {inv.source})")
        await r.run(f"mkdir -p {p['run']} {p['log']}")
        for robot in inv.robots_on()[out.host]:
            if await running(r, f"{p['run']}/{robot.id}.json"):
                out.lines.append(f"{out.host}/{robot.id}: already running")
                continue
            await r.run(f"rm -f {p['run']}/{robot.id}.json; {agent_command(inv, out.host, robot.id)}")
            for _ in range(50):  # the supervisor writes its state once the agent is started
                if await running(r, f"{p['run']}/{robot.id}.json"):
                    break
                await asyncio.sleep(0.1)
            else:
                raise rm.HostError(f"{robot.id}: the supervisor did not start; see {p['log']}/{robot.id}.log")
            out.lines.append(f"{out.host}/{robot.id}: started")

    return run(inv, hosts, work, args)


def check_versions(inv: Inventory, hosts: list[str], args) -> None:
    outcomes = status(inv, hosts, args)
    found = {o.host: o.data.get("installed") for o in outcomes if o.ok}
    kinds = {(i["version"], i["sha256"]) for i in found.values() if i}
    if len(kinds) > 1:
        each = ", ".join(f"{h} runs {i['version']} ({i['sha256'][:12]})" for h, i in sorted(found.items()) if i)
        raise UserError(f"refusing a mixed swarm: {each}; lcv deploy install again, or --allow-mixed")


def stop(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        p = layout(inv, out.host)
        for robot in inv.robots_on()[out.host]:
            st = await running(r, f"{p['run']}/{robot.id}.json")
            if st is None:
                out.lines.append(f"{out.host}/{robot.id}: not running")
                continue
            pid = int(st["supervisor"])
            await r.run(f"kill -TERM {pid}", check=False)
            for _ in range(150):  # the supervisor gives the agent 10 s before SIGKILL
                if not await running(r, f"{p['run']}/{robot.id}.json"):
                    break
                await asyncio.sleep(0.1)
            else:
                await r.run(f"kill -KILL {pid}", check=False)
            out.lines.append(f"{out.host}/{robot.id}: stopped")

    return run(inv, hosts, work, args)


def logs(inv: Inventory, hosts: list[str], args) -> list[rm.Outcome]:
    async def work(r: rm.Remote, out: rm.Outcome) -> None:
        p = layout(inv, out.host)
        for robot in inv.robots_on()[out.host]:
            if args.robot and robot.id != args.robot:
                continue
            text = await r.run(
                f"tail -n {int(args.lines)} {p['log']}/{robot.id}.log 2>/dev/null || echo '(no log yet)'", check=False
            )
            out.lines += [f"--- {out.host}/{robot.id}"] + text.rstrip("\n").splitlines()

    return run(inv, hosts, work, args)


def run(inv: Inventory, hosts: list[str], work, args) -> list[rm.Outcome]:
    return asyncio.run(rm.on_hosts(inv, hosts, work, say, fail_fast=getattr(args, "fail_fast", False)))


def check_ssh_files(inv: Inventory, hosts: list[str]) -> None:
    """The SSH key of every host and the known-hosts file exist: a user's mistake, named before
    any host is tried (exit 2)."""
    for h in hosts:
        key = Path(inv.host(h).key).expanduser()
        if not key.is_file():
            raise UserError(
                f"{inv.source}: hosts.{h}.key: the SSH key {key} does not exist "
                f"(make one: ssh-keygen -t ed25519 -f {key}, and add {key}.pub to the robot's authorized_keys)"
            )
    known = Path(inv.deploy.known_hosts).expanduser()
    if not known.is_file():
        raise UserError(
            f"{inv.source}: deploy.known_hosts: {known} does not exist (host keys are always checked: "
            f"ssh-keyscan -p PORT ADDRESS >> {known})"
        )


def cmd_deploy(args) -> int:
    inv = inventory.load(args.inventory)
    tasks.make(inv.task, inv.scenario, where={k: inv.source for k in inv.scenario})  # the task exists
    on = inv.robots_on()
    if args.robot and args.robot not in inv.ids:
        raise UserError(f"{args.robot}: not a robot of {inv.source} ({', '.join(inv.ids)})")
    hosts = [h for h, rs in on.items() if not args.robot or args.robot in {r.id for r in rs}]
    check_ssh_files(inv, hosts)
    verbs = {"check": check, "install": install, "start": start, "stop": stop, "status": status, "logs": logs}
    if args.verb == "restart":
        outcomes = stop(inv, hosts, args)
        if all(o.ok for o in outcomes):
            outcomes = start(inv, hosts, args)
    else:
        outcomes = verbs[args.verb](inv, hosts, args)
    for o in outcomes:
        for line in o.lines:
            print(line)
    failed = [o.host for o in outcomes if not o.ok]
    if failed:
        print(f"lcv deploy {args.verb}: failed on {', '.join(failed)}", file=sys.stderr)
        raise EpisodeError(f"{len(failed)} of {len(outcomes)} hosts failed")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "deploy",
        help="install, start and watch a lab's agents on its robot computers (SSH)",
        description=__doc__,
        formatter_class=__import__("argparse").RawDescriptionHelpFormatter,
    )
    p.add_argument("verb", choices=VERBS)
    p.add_argument("robot", nargs="?", help="only this robot (and its host)")
    p.add_argument("--inventory", required=True, metavar="LAB.toml", help="the lab inventory ([hosts.NAME] tables)")
    p.add_argument(
        "--lab-sim",
        action="store_true",
        help="install: point the drivers at the lab in a box on the base station (fixed ports 7450+)",
    )
    p.add_argument("--allow-mixed", action="store_true", help="start: even if the robots run different versions")
    p.add_argument("--fail-fast", action="store_true", help="stop at the first host that fails")
    p.add_argument("--lines", type=int, default=40, help="logs: how many lines per robot (default 40)")
    p.set_defaults(func=cmd_deploy, needs=("deploy",))

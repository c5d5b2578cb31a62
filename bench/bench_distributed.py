"""Distributed figures (not part of the test suite).

    python3 bench/bench_distributed.py [--seconds 5] [--realtime-seconds 60] [--sizes 4 15 40 100]

1. Lockstep steps per second with one process per robot, N = 4, 15, 40, 100 (the antipodal,
   cohesion, flocking and pattern tasks), synchronous and sequential, beside a bare zenoh-python
   lockstep loop (one tick broadcast, N 64-byte replies, no law) measured in the same run, and
   the same loop with lcv's codec alone (a Tick decoded and a Command encoded by every client, the
   Commands decoded by the world): how much of the gap the wire itself is. Like for like: lcv
   runs as LocalSwarm does by default (each agent on one CPU, mutual TLS, the router checking
   every put against the access-control rules), so the bare loop it is compared with is pinned
   the same way and runs over the same TLS and rules (``bare tls``); lcv on plain TCP is compared
   with the bare loop on plain TCP. ``--variants`` adds the processes left to the scheduler. Each
   figure is the median of ``--rounds`` alternating rounds (timings here drift 10-40 % run to
   run), with the whole machine's CPU per step (all processes, the kernel's network work
   included) and how much of the machine stood idle: what each variant costs, and whether the
   run was CPU-bound.
2. Where the CPU of a lockstep step goes (N=4, synchronous): milliseconds of CPU per step for
   the world and per agent, split into the process's main thread, its other Python threads (zenoh's
   callback dispatch) and zenoh's own threads (rx, tx, ...), from /proc/<pid>/task/*/stat.
3. Real time: 100 agent processes (pattern task) with the world at 10 Hz for 60 s, robots hearing
   each other (the default) and the world sensing (one snapshot per tick): the fraction of late
   commands, stale ticks, CPU per agent step and world tick, resident memory per agent process.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

import host
import numpy as np
import zenoh

from lcv import tasks, wire
from lcv.deploy.local import LocalSwarm, round_robin_cpus
from lcv.keys import Keys
from lcv.transport import ZenohOptions, free_endpoint, pki, trust
from lcv.transport.pki import Identity, robot_identity

TASK_OF_SIZE = {4: "antipodal", 15: "cohesion", 40: "flocking", 100: "pattern"}
#: the lockstep variants: name -> (what runs: the bare loop, the bare loop with lcv's wire alone,
#: or lcv's LocalSwarm; clients or agents kept on one CPU each; mutual TLS with the router's access
#: rules, else plain TCP). "lcv" is LocalSwarm's default. LIKE_FOR_LIKE: the variant each one is
#: shown as a share of; for lcv and the wire alone, the bare loop pinned alike on the same transport.
VARIANTS = {
    "bare tls": ("bare", True, True),
    "bare tcp": ("bare", True, False),
    "lcv": ("lcv", True, True),
    "lcv tcp": ("lcv", True, False),
    "wire tls": ("wire", True, True),
    "wire tcp": ("wire", True, False),
    "bare free": ("bare", False, True),
    "lcv free": ("lcv", False, True),
}
DEFAULT_VARIANTS = ("bare tls", "bare tcp", "lcv", "lcv tcp", "wire tls")
LIKE_FOR_LIKE = {
    "lcv": "bare tls",
    "lcv tcp": "bare tcp",
    "wire tls": "bare tls",
    "wire tcp": "bare tcp",
    "lcv free": "bare free",
    "bare free": "bare tls",
}
HERE = Path(__file__).resolve().parent


def machine_cpu_s() -> tuple[float, float]:
    """(busy, idle) CPU seconds of the whole machine so far, all cores (/proc/stat: busy is user,
    nice, system, irq, softirq and steal, so the kernel's share of the loopback network counts)."""
    v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    tick = os.sysconf("SC_CLK_TCK")
    return (sum(v) - v[3] - v[4]) / tick, (v[3] + v[4]) / tick


def per_step(cpu0: tuple[float, float], steps: int) -> tuple[float, float]:
    """(ms of the machine's CPU per step, % of the machine idle) since cpu0 (``machine_cpu_s``)."""
    busy, idle = (b - a for a, b in zip(cpu0, machine_cpu_s()))
    return 1e3 * busy / max(steps, 1), 100 * idle / max(busy + idle, 1e-9)


def bare_loop(
    n: int, seconds: float, use_wire: bool = False, pin: bool = False, secure: bool = False
) -> tuple[float, float, tuple[float, float]]:
    """(ticks per second, ms of CPU per tick per client, (machine CPU ms per tick, idle %)) of the
    bare loop with n client processes.
    use_wire: with lcv's codec and nothing else (the world encodes a Tick and decodes every
    Command; each client decodes the Tick and encodes a Command): what the wire alone costs.
    pin: each client on one CPU, round robin, as LocalSwarm runs lockstep agents.
    secure: over mutual TLS, the router checking each client's puts against lcv's access-control
    rules for robots, as LocalSwarm runs a swarm by default; else plain TCP."""
    with tempfile.TemporaryDirectory(prefix="lcv-bench-pki-") as pki_dir:
        ids = [f"c{i}" for i in range(n)]
        if secure:
            pki.init(pki_dir, ids)
        return _bare_loop(ids, seconds, use_wire, round_robin_cpus(n) if pin else [], Path(pki_dir) if secure else None)


def _bare_loop(ids: list[str], seconds: float, use_wire: bool, cpus: list[int], pki_dir: Path | None):
    n = len(ids)
    keys = Keys("bare")
    endpoint = free_endpoint(scheme="tls" if pki_dir else "tcp")
    world = ZenohOptions(
        mode="router",
        listen=(endpoint,),
        identity=Identity.load(pki_dir / "world") if pki_dir else None,
        acl=trust.acl("bare", ids) if pki_dir else None,
    )
    cmd_keys = keys.all_cmd_vel()
    replies: queue.Queue = queue.Queue()
    pos = np.zeros((n, 2))
    with zenoh.open(world.config()) as s:
        alive = set()
        tok = s.liveliness().declare_subscriber(
            keys.all_alive("robot"), lambda smp: alive.add(str(smp.key_expr)), history=True
        )
        sub = s.declare_subscriber(cmd_keys, lambda smp: replies.put(smp.payload.to_bytes()))
        pub = s.declare_publisher(keys.tick, congestion_control=zenoh.CongestionControl.BLOCK)
        env = dict(os.environ, PYTHONPATH=str(HERE.parent))
        procs = [
            subprocess.Popen(
                [
                    sys.executable,
                    str(HERE / "bare_client.py"),
                    endpoint,
                    ids[i],
                    *(["--wire"] if use_wire else []),
                    *(["--cpu", str(cpus[i])] if cpus else []),
                    *(["--identity", str(pki_dir / robot_identity(ids[i]))] if pki_dir else []),
                ],
                start_new_session=True,
                env=env,
            )
            for i in range(n)
        ]
        try:
            deadline = time.monotonic() + 60
            while len(alive) < n and time.monotonic() < deadline:
                time.sleep(0.05)
            if len(alive) < n:
                raise RuntimeError(f"only {len(alive)} of {n} bare clients came up within 60 s")
            time.sleep(0.5)
            cpu0 = sum(sum(thread_cpu_s(p.pid).values()) for p in procs)
            machine0 = machine_cpu_s()
            ticks, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < seconds:
                if use_wire:
                    pub.put(wire.encode(wire.Tick(episode="bare", tick=ticks, robots=None, pos=pos, vel=pos)))
                    for _ in range(n):
                        wire.decode(replies.get(timeout=5), cmd_keys, wire.Command)
                else:
                    pub.put(ticks.to_bytes(8, "little") + bytes(56 + 32 * n))  # a snapshot-sized payload
                    for _ in range(n):
                        replies.get(timeout=5)
                ticks += 1
            rate = ticks / (time.monotonic() - t0)
            machine = per_step(machine0, ticks)
            client_ms = 1e3 * (sum(sum(thread_cpu_s(p.pid).values()) for p in procs) - cpu0) / max(ticks, 1) / n
        finally:
            for p in procs:
                os.killpg(p.pid, signal.SIGTERM)
            for p in procs:
                p.wait(timeout=10)
            pub.undeclare()
            sub.undeclare()
            tok.undeclare()
    return rate, client_ms, machine


def lockstep(n: int, seconds: float, pin: bool = True, secure: bool = True) -> dict:
    """{order: steps per second}, and "machine": (machine CPU ms per step, idle %) synchronous.
    pin: the agents each on one CPU (LocalSwarm's default in lockstep). secure: mutual TLS and
    the access-control rules (LocalSwarm's default), else plain TCP."""
    task = tasks.get(TASK_OF_SIZE[n])
    out: dict = {}
    with LocalSwarm(task, say=lambda *a, **k: None, pin_agents=pin, secure=secure) as swarm:
        for order in ("synchronous", "sequential"):
            swarm.run_episode(order=order, steps=3)  # warm up
            steps = 20
            while True:
                machine0 = machine_cpu_s()
                reply = swarm.run_episode(order=order, steps=steps)
                if reply.wall_s > seconds or steps >= 20000:
                    break
                steps = int(steps * max(2.0, 1.2 * seconds / max(reply.wall_s, 1e-3)))
            out[order] = steps / reply.wall_s
            if order == "synchronous":
                out["machine"] = per_step(machine0, steps)
    return out


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of each thread of a process, by role: "main" (the Python main
    thread), "python" (other Python threads), or zenoh's thread name without its number."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except FileNotFoundError:  # the thread ended meanwhile
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat.rsplit(")", 1)[1].split()
        role = ("main" if tid == str(pid) else "python") if name.startswith("python") else name.rstrip("0123456789-")
        out[role] = out.get(role, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_split(n: int = 4, steps: int = 5000) -> tuple[float, dict[str, dict[str, float]]]:
    """(steps/s, {"world"|"agent": {role: ms of CPU per step}}), agents averaged."""
    task = tasks.get(TASK_OF_SIZE[n])
    with LocalSwarm(task, say=lambda *a, **k: None) as swarm:
        swarm.run_episode(order="synchronous", steps=3)
        pids = {name: p.pid for name, p in swarm.procs.items()}
        before = {name: thread_cpu_s(pid) for name, pid in pids.items()}
        reply = swarm.run_episode(order="synchronous", steps=steps)
        after = {name: thread_cpu_s(pid) for name, pid in pids.items()}
    split: dict[str, dict[str, float]] = {"world": {}, "agent": {}}
    for name in pids:
        who = "world" if name == "world" else "agent"
        share = 1 if who == "world" else len(pids) - 1
        for role, t in after[name].items():
            ms = 1e3 * (t - before[name].get(role, 0.0)) / steps / share
            split[who][role] = split[who].get(role, 0.0) + ms
    return steps / reply.wall_s, split


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def realtime(seconds: float, sensing: str = "robots") -> dict:
    """100 agents (pattern) at 10 Hz: lateness, stale and waiting ticks from the world's result;
    CPU per agent step and per world tick over the middle of the run; resident memory."""
    task = tasks.get("pattern")
    with tempfile.TemporaryDirectory(prefix="lcv-bench-rt-") as tmp:  # the run's recording, not kept
        return _realtime(task, seconds, sensing, Path(tmp))


def _realtime(task, seconds: float, sensing: str, out_dir: Path) -> dict:
    rate = 10.0
    with LocalSwarm(
        task,
        realtime=True,
        say=lambda *a, **k: None,
        world_args=("--rate", str(rate), "--duration", str(seconds), "--out", str(out_dir), "--sensing", sensing),
    ) as swarm:
        warm = min(10.0, seconds / 4)
        time.sleep(warm)
        agents = [p.pid for name, p in swarm.procs.items() if name != "world"]
        world = swarm.procs["world"].pid
        cpu0 = {pid: sum(thread_cpu_s(pid).values()) for pid in [*agents, world]}
        t0 = time.monotonic()
        time.sleep(max(1.0, seconds - 2 * warm))
        cpu1 = {pid: sum(thread_cpu_s(pid).values()) for pid in [*agents, world]}
        ticks = (time.monotonic() - t0) * rate
        rss = [rss_mb(pid) for pid in agents]
        world_rss = rss_mb(world)
        swarm.procs["world"].wait(timeout=seconds + 120)
    data = json.loads((out_dir / "result.json").read_text())
    agent_ms = sorted(1e3 * (cpu1[p] - cpu0[p]) / ticks for p in agents)
    return {
        "ticks": data["steps"],
        "missed_deadline_fraction": data["missed_deadline_fraction"],
        "world_overruns": data["world_overruns"],
        "stale_ticks_total": sum(data["stale_ticks"].values()),
        "waiting_ticks_total (before a robot's first command)": sum(data.get("waiting_ticks", {}).values()),
        "agent_cpu_ms_per_step_median": round(agent_ms[len(agent_ms) // 2], 3),
        "agent_cpu_ms_per_step_max": round(agent_ms[-1], 3),
        "world_cpu_ms_per_tick": round(1e3 * (cpu1[world] - cpu0[world]) / ticks, 3),
        "agent_rss_mb_median": round(sorted(rss)[len(rss) // 2], 1),
        "agent_rss_mb_max": round(max(rss), 1),
        "world_rss_mb": round(world_rss, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="measuring time per lockstep figure")
    ap.add_argument("--realtime-seconds", type=float, default=60.0)
    ap.add_argument("--sizes", type=int, nargs="*", default=[4, 15, 40, 100])
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="lockstep figures: rounds of every variant, alternating order; medians shown",
    )
    ap.add_argument(
        "--variants",
        nargs="*",
        choices=list(VARIANTS),
        default=list(DEFAULT_VARIANTS),
        help="lockstep variants to measure (default: %(default)s; 'free' ones leave the processes to the scheduler)",
    )
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    chosen = tuple(args.variants)
    for n in args.sizes:
        runs: dict[str, list] = {what: [] for what in chosen}
        for r in range(args.rounds):  # alternating, so drift between runs falls on all variants alike
            for what in chosen if r % 2 == 0 else chosen[::-1]:
                kind, pin, secure = VARIANTS[what]
                if kind == "lcv":
                    x = lockstep(n, args.seconds, pin=pin, secure=secure)
                    runs[what].append((x["synchronous"], x["sequential"], x["machine"]))
                else:
                    rate, client_ms, machine = bare_loop(
                        n, args.seconds, use_wire=kind == "wire", pin=pin, secure=secure
                    )
                    runs[what].append((rate, client_ms, machine))
        rate = {what: median(x[0] for x in v) for what, v in runs.items()}
        print(f"N={n:3d} ({TASK_OF_SIZE[n]}), synchronous lockstep, medians of {args.rounds} rounds:", flush=True)
        for what, v in runs.items():
            base = LIKE_FOR_LIKE.get(what)
            share = f"{100 * rate[what] / rate[base]:.1f} % of {base}; " if base in rate else ""
            extra = (
                f"; sequential {median(x[1] for x in v):.1f}"
                if VARIANTS[what][0] == "lcv"
                else f"; {median(x[1] for x in v):.3f} ms CPU per tick per client"
            )
            print(
                f"  {what:13s} {rate[what]:8.1f} steps/s ({share}runs {', '.join(f'{x[0]:.0f}' for x in v)})"
                f"{extra}; machine CPU per step {median(x[2][0] for x in v):.2f} ms, idle "
                f"{median(x[2][1] for x in v):.0f} %",
                flush=True,
            )
    rate, split = cpu_split()
    for who, roles in split.items():
        parts = ", ".join(
            f"{role} {ms:.3f}" for role, ms in sorted(roles.items(), key=lambda kv: -kv[1]) if ms >= 0.005
        )
        print(
            f"CPU per lockstep step, N=4 synchronous ({rate:.0f} steps/s), {who}"
            f"{' (each)' if who == 'agent' else ''}: {sum(roles.values()):.3f} ms = {parts}",
            flush=True,
        )
    if not args.skip_realtime:
        for sensing in ("robots", "world"):
            print(f"before the real-time run: {host.speed()}", flush=True)
            r = realtime(args.realtime_seconds, sensing)
            print(f"real time, 100 agents at 10 Hz for {args.realtime_seconds:g} s, sensing {sensing}: {r}", flush=True)
    print(f"at the end: {host.speed()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

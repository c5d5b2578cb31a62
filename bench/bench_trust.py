"""What mutual TLS and the router's access-control rules cost (not part of the test suite).

    python3 bench/bench_trust.py [--seconds 5] [--realtime-seconds 20] [--sizes 4 15]

Side by side, in the same run, secured (the default) and --insecure:
1. lockstep steps per second through robot processes (synchronous order);
2. real time at 10 Hz (antipodal, 4 agents): CPU per agent control step and per world tick;
3. how long a swarm takes to start (identities made, world and every agent up).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import host  # noqa: E402
from bench_distributed import TASK_OF_SIZE, thread_cpu_s  # noqa: E402

from lcv import tasks  # noqa: E402
from lcv.deploy.local import LocalSwarm  # noqa: E402

QUIET = lambda *a, **k: None  # noqa: E731


def start_time(n: int, secure: bool) -> float:
    t0 = time.monotonic()
    with LocalSwarm(tasks.get(TASK_OF_SIZE[n]), say=QUIET, secure=secure):
        return time.monotonic() - t0


def lockstep_rate(n: int, secure: bool, seconds: float) -> float:
    with LocalSwarm(tasks.get(TASK_OF_SIZE[n]), say=QUIET, secure=secure) as swarm:
        swarm.run_episode(order="synchronous", steps=3)
        steps = 50
        while True:
            reply = swarm.run_episode(order="synchronous", steps=steps)
            if reply.wall_s > seconds or steps >= 50000:
                return steps / reply.wall_s
            steps = int(steps * max(2.0, 1.2 * seconds / max(reply.wall_s, 1e-3)))


def realtime_cpu(secure: bool, seconds: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="lcv-bench-trust-") as tmp:  # the run's recording, not kept
        return _realtime_cpu(secure, seconds, Path(tmp))


def _realtime_cpu(secure: bool, seconds: float, out: Path) -> dict:
    task = tasks.make("antipodal", {"steps": 100000})
    with LocalSwarm(
        task,
        realtime=True,
        say=QUIET,
        secure=secure,
        world_args=("--rate", "10", "--duration", str(seconds), "--out", str(out)),
    ) as swarm:
        time.sleep(2.0)
        pids = {name: p.pid for name, p in swarm.procs.items()}
        before = {name: sum(thread_cpu_s(pid).values()) for name, pid in pids.items()}
        t0 = time.monotonic()
        swarm.procs["world"].wait(timeout=seconds + 60)
        # the world has exited; agents still run: read them now
        after = {name: sum(thread_cpu_s(pid).values()) for name, pid in pids.items() if name != "world"}
        elapsed = time.monotonic() - t0
    ticks = json.loads((out / "result.json").read_text())["steps"] * elapsed / seconds
    agents = [1e3 * (after[n] - before[n]) / ticks for n in after]
    return {"agent_ms_per_step": sum(agents) / len(agents)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--realtime-seconds", type=float, default=20.0)
    ap.add_argument("--sizes", type=int, nargs="*", default=[4, 15])
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    for n in args.sizes:
        s = {sec: start_time(n, sec) for sec in (True, False)}
        print(f"N={n:3d} start: secured {s[True]:.2f} s (identities made in it), insecure {s[False]:.2f} s", flush=True)
        r = {sec: lockstep_rate(n, sec, args.seconds) for sec in (True, False)}
        print(
            f"N={n:3d} lockstep synchronous: secured {r[True]:.1f} steps/s, insecure {r[False]:.1f} steps/s "
            f"({100 * r[True] / r[False]:.0f} %)",
            flush=True,
        )
    rt = {sec: realtime_cpu(sec, args.realtime_seconds) for sec in (True, False)}
    print(
        f"real time, 4 agents at 10 Hz: CPU per agent step secured {rt[True]['agent_ms_per_step']:.3f} ms, "
        f"insecure {rt[False]['agent_ms_per_step']:.3f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

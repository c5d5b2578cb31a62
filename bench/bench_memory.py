"""What an agent process's memory is (not part of the test suite): the baseline of the scale issue.

    python3 bench/bench_memory.py

Resident memory (VmRSS) of a fresh interpreter after each step of what an agent loads, in order,
then of the agent processes of a running real-time swarm (4 robots, mutual TLS) after 5 s.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

STEPS = [
    ("python", "pass"),
    ("+ numpy", "import numpy"),
    ("+ numpy.random", "import numpy.random"),
    ("+ msgpack", "import msgpack"),
    ("+ zenoh (module)", "import zenoh"),
    ("+ a zenoh session", "s = zenoh.open(zenoh.Config())"),
    ("+ lcv.tasks (every built-in task)", "import lcv.tasks"),
    ("+ agent.cli (the agent's code)", "import agent.cli"),
]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def step_rss() -> list[tuple[str, float]]:
    out = []
    code = []
    for name, line in STEPS:
        code.append(line)
        p = subprocess.Popen([sys.executable, "-c", "\n".join(code) + "\nimport time\ntime.sleep(5)"])
        time.sleep(3.0)
        out.append((name, rss_mb(p.pid)))
        p.kill()
        p.wait()
    return out


def swarm_rss() -> list[float]:
    from deploy.local import LocalSwarm
    from lcv import tasks

    with LocalSwarm(tasks.get("antipodal"), realtime=True, world_args=("--duration", "30"),
                    say=lambda *a, **k: None) as swarm:
        time.sleep(5.0)
        return [rss_mb(swarm.procs[rid].pid) for rid in swarm.ids] + [rss_mb(swarm.procs["world"].pid)]


def main() -> None:
    prev = 0.0
    for name, mb in step_rss():
        print(f"{name:42s} {mb:6.1f} MB  ({mb - prev:+.1f})")
        prev = mb
    *agents, world = swarm_rss()
    each = " ".join(f"{a:.1f}" for a in agents)
    print(f"running agents (antipodal, real time, TLS)    {each} MB; world {world:.1f} MB")


if __name__ == "__main__":
    main()

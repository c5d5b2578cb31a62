"""What an agent process's memory is (not part of the test suite).

    python3 bench/bench_memory.py [--no-venv]

1. Resident memory (VmRSS) of a fresh interpreter after each step of what an agent loads, in
   order, beside a bare zenoh client session (the baseline: what any robot process on zenoh-python
   pays).
2. The agent processes of a running real-time swarm (4 robots, mutual TLS) after 6 s: RSS, PSS
   (shared pages divided among the processes that map them) and private memory, (a) on this
   interpreter (this sandbox sets PYTHONDONTWRITEBYTECODE: every module is compiled at start, and
   the compiler's peak stays in the heap) and (b) in a robot's venv as ``lcv deploy`` installs it
   (msgpack, eclipse-zenoh and the project's wheel, byte-compiled by pip: no numpy, no
   cryptography), made here under a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import host

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BARE_CLIENT = (
    "import zenoh\nc = zenoh.Config()\nc.insert_json5('scouting/multicast/enabled', 'false')\n"
    "c.insert_json5('transport/shared_memory/enabled', 'false')\ns = zenoh.open(c)"
)
STEPS = [
    ("python", "pass"),
    ("+ msgpack", "import msgpack"),
    ("+ zenoh (module)", "import zenoh"),
    ("+ lcv.tasks (every built-in task)", "import lcv.tasks"),
    ("+ lcv.agent.cli (the agent's code)", "import lcv.agent.cli"),
    ("+ a zenoh session", "import lcv.transport as transport\ns = transport.Bus(transport.ZenohOptions(mode='peer'))"),
]


def memory_mb(pid: int) -> dict[str, float]:
    """Rss, Pss and Private (clean + dirty) of a process [MB]."""
    d = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        key, value = line.split()[:2]
        d[key.rstrip(":")] = int(value) / 1024
    return {"rss": d["Rss"], "pss": d["Pss"], "private": d["Private_Clean"] + d["Private_Dirty"]}


def rss_after(python: str, code: str) -> float:
    p = subprocess.Popen([python, "-c", code + "\nimport time\ntime.sleep(6)"], cwd=str(ROOT))
    try:
        time.sleep(3.0)
        return memory_mb(p.pid)["rss"]
    finally:
        p.kill()
        p.wait()


def robot_venv(where: Path) -> str:
    """A venv with only what ``lcv deploy`` puts on a robot without a ROS or Crazyflie driver."""
    from lcv.deploy import remote

    venv = where / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    cached = sorted(remote.WHEEL_CACHE.glob("*/*.whl"))
    links = sum((["--find-links", str(d)] for d in {w.parent for w in cached}), [])
    subprocess.run([*pip, *links, *remote.ROBOT_REQUIREMENTS], check=True)
    subprocess.run([*pip, "--no-deps", str(remote.project_wheel())], check=True)  # the wheel lcv deploy ships
    return str(venv / "bin" / "python")


def swarm_memory(agent_python: str | None, cwd: Path | None = None) -> tuple[list[dict], dict]:
    """Memory of the agents of a running swarm, started in ``cwd``: from a folder outside the
    checkout, ``python -m lcv.agent`` imports the venv's installed wheel (byte-compiled by pip, as on
    a robot), not this checkout's sources."""
    from lcv import tasks
    from lcv.deploy.local import LocalSwarm

    here = os.getcwd()
    os.chdir(cwd or here)
    try:
        with LocalSwarm(
            tasks.get("antipodal"),
            realtime=True,
            world_args=("--duration", "30"),
            say=lambda *a, **k: None,
            agent_python=agent_python,
        ) as swarm:
            time.sleep(6.0)
            return [memory_mb(swarm.procs[rid].pid) for rid in swarm.ids], memory_mb(swarm.procs["world"].pid)
    finally:
        os.chdir(here)


def show(label: str, agents: list[dict], world: dict | None) -> None:
    each = ", ".join(f"{a['rss']:.1f}" for a in agents)
    print(
        f"{label}: agents RSS {each} MB (PSS {agents[0]['pss']:.1f}, private {agents[0]['private']:.1f})"
        + (f"; world RSS {world['rss']:.1f} MB" if world else "")
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-venv", action="store_true", help="skip the robot-venv measurement")
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    print(f"bare zenoh client session (the baseline)          {rss_after(sys.executable, BARE_CLIENT):6.1f} MB")
    prev = 0.0
    for k in range(len(STEPS)):
        mb = rss_after(sys.executable, "\n".join(code for _, code in STEPS[: k + 1]))
        print(f"{STEPS[k][0]:50s} {mb:6.1f} MB  ({mb - prev:+.1f})")
        prev = mb
    show("running, this interpreter (antipodal, real time, TLS)", *swarm_memory(None))
    if not args.no_venv:
        with tempfile.TemporaryDirectory(prefix="lcv-bench-mem-") as tmp:
            python = robot_venv(Path(tmp))
            print(f"bare zenoh client session in the robot venv       {rss_after(python, BARE_CLIENT):6.1f} MB")
            agents, _ = swarm_memory(python, cwd=Path(tmp))
            show("running, a robot's venv (what lcv deploy installs)", agents, None)
    return 0


if __name__ == "__main__":
    sys.exit(main())

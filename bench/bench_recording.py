"""What recordings cost (not part of the test suite).

    python3 bench/bench_recording.py [--sizes 15 100] [--seconds 20]

1. The world's recording.mcap (ticks, the Foxglove scene, LZ4 chunks fsynced every second):
   MB per robot-minute and the recorder's CPU per tick, at 10 Hz, for each size (written offline
   from a real batch trajectory, so the figures are the writer's alone).
2. ``lcv record`` on a running real-time swarm of each size (every agent its own process, 10 Hz):
   its CPU share, MB per robot-minute of the whole wire, and what it dropped.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import host  # noqa: E402
from bench_distributed import TASK_OF_SIZE  # noqa: E402

from lcv import tasks  # noqa: E402
from lcv.deploy.local import LocalSwarm  # noqa: E402
from lcv.tuner.episodes import batch_episode  # noqa: E402
from lcv.world.recording import Recorder  # noqa: E402

QUIET = lambda *a, **k: None  # noqa: E731


def world_recording(n: int, minutes: float = 1.0) -> tuple[float, float]:
    """(MB per robot-minute, ms of CPU per tick) of the world's recorder at 10 Hz."""
    task = tasks.get(TASK_OF_SIZE[n])
    traj = batch_episode(task, task.preset, order="synchronous").trajectory
    ticks = int(minutes * 60 * 10)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.mcap"
        rec = Recorder(path, {"task": task.id}, task=task)
        t0 = time.process_time()
        for k in range(ticks):
            j = k % traj.pos.shape[0]
            rec.tick(k, k * 0.1, traj.pos[j], traj.vel[j], {name: v[j] for name, v in traj.env.items()}, {"c": 1.0})
        cpu = time.process_time() - t0
        rec.close()
        mb = path.stat().st_size / 2**20
    return mb / (n * minutes), 1000 * cpu / ticks


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wire_recording(n: int, seconds: float) -> dict:
    """lcv record on a running swarm of n agents: CPU share, MB per robot-minute, drops."""
    task = tasks.get(TASK_OF_SIZE[n])
    with (
        tempfile.TemporaryDirectory() as d,
        LocalSwarm(task, realtime=True, say=QUIET, world_args=("--duration", str(seconds + 30))) as swarm,
    ):
        out = Path(d) / "wire.mcap"
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lcv",
                "record",
                "--swarm",
                swarm.swarm,
                "--duration",
                str(seconds),
                "--out",
                str(out),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        time.sleep(1.0)
        c0, t0 = cpu_s(p.pid), time.monotonic()
        text = ""
        while p.poll() is None:
            try:
                c1, t1 = cpu_s(p.pid), time.monotonic()
            except (FileNotFoundError, ProcessLookupError):
                break
            time.sleep(0.2)
        text = p.communicate()[0]
        mb = out.stat().st_size / 2**20
    return {
        "cpu_share": (c1 - c0) / max(1e-9, t1 - t0),
        "mb_per_robot_min": mb / (n * seconds / 60),
        "summary": text.strip().splitlines()[-1],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[15, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    print(host.describe(), flush=True)
    for n in args.sizes:
        mb, ms = world_recording(n)
        print(f"world recording.mcap, N = {n}: {mb:.3f} MB per robot-minute, {ms:.2f} ms of CPU per tick")
    for n in args.sizes:
        r = wire_recording(n, args.seconds)
        print(
            f"lcv record, N = {n} agents at 10 Hz for {args.seconds:g} s: {r['cpu_share']:.1%} of a core, "
            f"{r['mb_per_robot_min']:.2f} MB per robot-minute; {r['summary']}"
        )


if __name__ == "__main__":
    main()

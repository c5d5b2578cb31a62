"""Batch engine figures (not part of the pass/fail suite).

    python3 bench/bench_batch.py [--repeat 3]

Prints wall times of: the 10,000-trial antipodal Monte Carlo (engine only, and the whole
``lcv montecarlo`` command including start-up and the histogram), and each task's preset episode
in both orders (the 100-robot pattern task, 500 steps, sequential, is the issue's figure). Each
figure twice, in the same run: with the law compiled (lcv.kernel, rows in threads) and with
numpy's law (``LCV_KERNEL=numpy``: rows in worker processes), the baseline.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import host
import numpy as np

from lcv import kernel, tasks
from lcv.tuner.montecarlo import montecarlo
from lcv.world.batch import run, spawns


def with_law(law: str) -> None:
    """The batch engine's law from here on: "c" (the kernel) or "numpy"."""
    os.environ[kernel.ENV] = law
    kernel.library.cache_clear()
    if law == "c" and kernel.library() is None:
        raise SystemExit("the C kernel did not build here (is cc installed?)")


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"{host.describe()}; numpy {np.__version__}", flush=True)
    T = tasks.get("antipodal")
    for law in ("c", "numpy"):
        with_law(law)
        b, m = best_of(lambda: montecarlo(T, T.preset, 10000, -1.0, 1.0, order="sequential"), args.repeat)
        print(f"[{law:5s}] montecarlo antipodal 10000 trials, sequential, engine: best {b:.3f} s, median {m:.3f} s")
    for law in ("c", "numpy"):
        with tempfile.TemporaryDirectory(prefix="lcv-bench-mc-") as out:  # each run overwrites the last (--force)
            cmd = [
                sys.executable,
                "-m",
                "lcv",
                "montecarlo",
                "antipodal",
                "--trials",
                "10000",
                "--low",
                "-1",
                "--high",
                "1",
                "--order",
                "sequential",
                "--out",
                out,
                "--force",
            ]
            env = dict(os.environ, **{kernel.ENV: law})
            b, m = best_of(lambda c=cmd, e=env: subprocess.run(c, check=True, capture_output=True, env=e), args.repeat)
        print(f"[{law:5s}] lcv montecarlo antipodal --trials 10000 (whole command): best {b:.3f} s, median {m:.3f} s")
    for name in tasks.names():
        task = tasks.get(name)
        for order in ("sequential", "synchronous"):
            pos0, vel0 = spawns(task, [0])
            for law in ("c", "numpy"):
                with_law(law)
                b, m = best_of(lambda t=task, p=pos0, v=vel0, o=order: run(t, t.preset, p, v, order=o), args.repeat)
                print(
                    f"[{law:5s}] {task.id:13s} N={task.n_robots:3d} {task.steps:5d} steps {order:11s}: "
                    f"best {b:.3f} s, median {m:.3f} s"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())

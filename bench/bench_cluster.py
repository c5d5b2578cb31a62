"""The batch engine on a Dask cluster beside this machine's pool (not part of the test suite).

    python3 bench/bench_cluster.py [--trials 10000] [--pattern-rows 200] [--repeat 3]

1. The antipodal Monte Carlo (``--trials`` random P) and ``--pattern-rows`` episodes of the
   100-robot pattern task (synchronous order), each through this machine's pool (the baseline),
   a one-worker and a two-worker cluster on this machine (``local:1``, ``local:2``): wall times,
   their ratio to the pool, and the cluster's overhead per chunk (its wall time less the pool's,
   over the chunks it sent).
2. A simulated scale-up: the two-worker run's chunks, each with its run time measured on this
   machine and the measured overhead per chunk, scheduled onto W workers (longest first, each to
   the worker free first): how the wall time would fall with the number of workers, W = 1 ... 32
   (a run cut for more workers would have more, smaller chunks and fall further).
"""

from __future__ import annotations

import argparse
import heapq
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import host  # noqa: E402

from lcv import tasks  # noqa: E402
from lcv.tuner.montecarlo import random_P  # noqa: E402
from lcv.world import batch, cluster  # noqa: E402


def rows_of(name: str, n: int):
    task = tasks.get(name)
    P = random_P(np.random.default_rng(0), n, task.preset.shape, -1.0, 1.0)
    pos0, vel0 = (np.repeat(a, n, axis=0) for a in batch.spawns(task, [0]))
    return task, P, pos0, vel0


def timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def makespan(chunk_s: list[float], workers: int, overhead_s: float) -> float:
    """Longest-first list scheduling of the chunks onto ``workers``: when the last one finishes."""
    free = [0.0] * workers
    for c in sorted(chunk_s, reverse=True):
        t = heapq.heappop(free) if len(free) == workers else 0.0
        heapq.heappush(free, t + c + overhead_s)
    return max(free)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--pattern-rows", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    jobs = [
        ("antipodal Monte Carlo", "antipodal", args.trials, {"order": "sequential"}),
        ("pattern, 100 robots", "pattern", args.pattern_rows, {"order": "synchronous"}),
    ]
    for title, name, n, kw in jobs:
        task, P, pos0, vel0 = rows_of(name, n)
        pool = timed(partial(batch.run_parallel, task, task.preset, pos0, vel0, P=P, **kw), args.repeat)
        print(f"{title}, {n} rows: this machine's pool {pool:.3f} s (the baseline)", flush=True)
        chunk_s: list[float] = []
        for workers in (1, 2):
            bounds = cluster.chunk_bounds(n, workers)
            # the same chunks, one after another in this process: what the cluster adds is the rest
            here = []
            for a, b in zip(bounds, bounds[1:]):
                t0 = time.perf_counter()
                batch.run(task, task.preset, pos0[a:b], vel0[a:b], P=P[a:b], **kw)
                here.append(time.perf_counter() - t0)
            with cluster.use(f"local:{workers}") as client:
                cluster.run_rows(client, task, task.preset, pos0[:1], vel0[:1], P[:1], **kw)  # warm the workers
                t = timed(partial(cluster.run_rows, client, task, task.preset, pos0, vel0, P, **kw), args.repeat)
            chunks = len(bounds) - 1
            over = (t * workers - sum(here)) / chunks
            print(
                f"  local:{workers}: {t:.3f} s ({t / pool:.2f} x the pool), {chunks} chunks of "
                f"{bounds[1]} rows, {1e3 * over:.1f} ms per chunk beyond its run time",
                flush=True,
            )
            if workers == 2:
                chunk_s, overhead = here, max(0.0, over)
        print(f"  simulated scale-up ({len(chunk_s)} chunks as above, each its measured run time + overhead):")
        for w in (1, 2, 4, 8, 16, 32):
            m = makespan(chunk_s, w, overhead)
            print(f"    {w:3d} workers: {m:7.3f} s ({makespan(chunk_s, 1, overhead) / m:5.1f} x one worker)")
    print(f"at the end: {host.speed()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

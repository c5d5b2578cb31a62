"""Tuner figures (not part of the test suite).

    python3 bench/bench_tuner.py [--calls 100] [--seeds 0 1 2] [--skip-distributed]

Wall time of a 100-evaluation antipodal BO tune split into optimizer time (scikit-optimize's ask
and tell) and episode time, for the batch engine with every BO profile (tuner/optimizers.py) and
the distributed engine with the default one, with the best cost each reaches (quality must not
drop with the overhead).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import host

from lcv import tasks
from lcv.tuner import optimizers
from lcv.tuner.evaluate import BatchEvaluator, DistributedEvaluator
from lcv.tuner.space import full_space
from lcv.tuner.tune import tune


def one(task, evaluator, profile, calls, seed):
    space = full_space(task.preset, -0.8, 0.8)
    with tempfile.TemporaryDirectory(prefix="lcv-bench-tune-") as out:
        t0 = time.perf_counter()
        s = tune(
            task,
            space,
            "bo",
            evaluator,
            Path(out),
            calls=calls,
            initial=10,
            seed=seed,
            order="sequential",
            bo_profile=profile,
            show_progress=False,
        )
        return time.perf_counter() - t0, s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--skip-distributed", action="store_true")
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    task = tasks.get("antipodal")
    batch = BatchEvaluator(task, task.preset, "sequential", [0])
    for profile in optimizers.BO_PROFILES:
        for seed in args.seeds:
            wall, s = one(task, batch, profile, args.calls, seed)
            print(
                f"batch       BO {profile:7s} seed {seed}: {args.calls} evaluations in {wall:6.1f} s "
                f"(optimizer {s['optimizer_s']:6.1f} s, episodes {s['episode_s']:5.2f} s), best {s['best_cost']:.3f}",
                flush=True,
            )
    if not args.skip_distributed:
        from lcv.deploy.local import LocalSwarm

        with LocalSwarm(task, say=lambda *a, **k: None) as swarm:
            dist = DistributedEvaluator(swarm, task.preset, "sequential", [0])
            wall, s = one(task, dist, optimizers.DEFAULT_BO_PROFILE, args.calls, args.seeds[0])
        print(
            f"distributed BO {optimizers.DEFAULT_BO_PROFILE:7s} seed {args.seeds[0]}: "
            f"{args.calls} evaluations in {wall:6.1f} s "
            f"(optimizer {s['optimizer_s']:6.1f} s, episodes {s['episode_s']:5.2f} s), best {s['best_cost']:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

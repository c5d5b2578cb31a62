"""Cold-start tuning of the paper's antipodal swap, side by side (not part of the test suite).

    python3 bench/bench_cold_bo.py [--seeds 0-19] [--calls 30 100] [--parallel 1 2] [--only NAME ...]

Every optimizer tunes the 12 entries of P in the authors' box [-0.8, 0.8] from scratch (no
hand-tuned point evaluated), on the same objective: the batch engine's sequential episode from
spawn 0, whose hand-tuned cost is 265.381 and whose 10,000-trial Monte Carlo best in [-1, 1] is
250.35. lcv's optimizers run through ``lcv.tuner.tune.tune`` (the code ``lcv tune`` runs);
optuna's TPE through its own ask/tell loop on the same evaluator (optuna's GP sampler needs
PyTorch, which is not installed here: it is left out and the table says so).

For each optimizer and budget the table gives the median best cost over the seeds, how many seeds
end below the hand-tuned cost and below the Monte Carlo best, and the optimizer's own time and the
wall time per evaluation (seeds run ``--jobs`` at a time, each tune's episodes in its own
process). ``--parallel`` adds runs proposing K points per round; ``--jobs 1 --seeds 0-2
--parallel 1 2`` gives the wall time per evaluation of K = 2 against K = 1 with the machine to
itself. Figures for one budget come from a run of that budget (the trust-region BO and TPE do
not look at the budget, so their 30-evaluation figure is the first 30 of the 100-evaluation run;
scikit-optimize's "local" profile refines from 60 % of its budget, so it runs each budget).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path

import host
import numpy as np

from lcv import tasks
from lcv.tuner.evaluate import BatchEvaluator
from lcv.tuner.space import full_space
from lcv.tuner.tune import TRIALS, read_trials, tune

HAND_TUNED = 265.381
MC_BEST = 250.35
LOW, HIGH = -0.8, 0.8


def seeds_arg(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def lcv_run(task, evaluator, optimizer: str, profile: str, calls: int, seed: int, parallel: int):
    """(costs in order (calls,), optimizer seconds, wall seconds) of one lcv tune."""
    space = full_space(task.preset, LOW, HIGH)
    with tempfile.TemporaryDirectory(prefix="lcv-bench-cold-") as out:
        t0 = time.perf_counter()
        s = tune(
            task,
            space,
            optimizer,
            evaluator,
            Path(out),
            calls=calls,
            initial=10,
            seed=seed,
            order="sequential",
            bo_profile=profile,
            show_progress=False,
            parallel=parallel,
        )
        wall = time.perf_counter() - t0
        costs = [t["cost"] for t in read_trials(Path(out) / TRIALS)]
    return costs, s["optimizer_s"], wall


def tpe_run(task, evaluator, calls: int, seed: int, parallel: int, multivariate: bool = False):
    """optuna's TPE, 10 random startup trials as lcv's initial design; ``multivariate``: the
    joint Parzen estimator optuna recommends for correlated parameters."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space = full_space(task.preset, LOW, HIGH)
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=10, multivariate=multivariate)
    study = optuna.create_study(sampler=sampler)
    costs: list[float] = []
    opt_s, t0 = 0.0, time.perf_counter()
    while len(costs) < calls:
        t = time.perf_counter()
        trials = [study.ask() for _ in range(min(parallel, calls - len(costs)))]
        xs = [np.array([tr.suggest_float(n, LOW, HIGH) for n in space.names]) for tr in trials]
        opt_s += time.perf_counter() - t
        evs = evaluator.evaluate(space.to_Ps(xs))
        t = time.perf_counter()
        for tr, ev in zip(trials, evs):
            study.tell(tr, ev.cost)
            costs.append(ev.cost)
        opt_s += time.perf_counter() - t
    return costs, opt_s, time.perf_counter() - t0


RUNNERS = {
    "lcv bo trust": lambda task, ev, c, s, k: lcv_run(task, ev, "bo", "trust", c, s, k),
    "lcv bo local": lambda task, ev, c, s, k: lcv_run(task, ev, "bo", "local", c, s, k),
    "lcv random": lambda task, ev, c, s, k: lcv_run(task, ev, "random", "local", c, s, k),
    "lcv cmaes": lambda task, ev, c, s, k: lcv_run(task, ev, "cmaes", "local", c, s, k),
    "optuna tpe": tpe_run,
    "optuna tpe mv": lambda task, ev, c, s, k: tpe_run(task, ev, c, s, k, multivariate=True),
}
BUDGET_AWARE = {"lcv bo local"}  # runs each budget on its own


def _run(job):
    """One (optimizer, budget, seed, K) in a pool process: its own evaluator, episodes here."""
    name, calls, seed, k = job
    task = tasks.get("antipodal")
    evaluator = BatchEvaluator(task, task.preset, "sequential", [0], workers=1)
    return RUNNERS[name](task, evaluator, calls, seed, k)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=list(range(20)), help="e.g. 0-19 (default) or 0,3,5")
    ap.add_argument("--calls", type=int, nargs="+", default=[30, 100])
    ap.add_argument("--parallel", type=int, nargs="+", default=[1])
    ap.add_argument("--only", nargs="+", choices=sorted(RUNNERS), help="run these optimizers only")
    ap.add_argument("--jobs", type=int, default=2, help="seeds run at once, one process each (default 2)")
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    names = args.only or list(RUNNERS)
    try:
        import optuna  # noqa: F401
    except ImportError:
        print("optuna is not installed (pip install optuna): its TPE is left out", flush=True)
        names = [n for n in names if not n.startswith("optuna")]
    print("optuna gp: left out (optuna's GPSampler needs PyTorch, not installed here)", flush=True)
    top = max(args.calls)
    print(
        f"{'optimizer':14s} {'K':>2s} {'budget':>6s} {'median':>8s} {'<hand':>6s} {'<MC':>5s} "
        f"{'opt ms/eval':>11s} {'wall ms/eval':>12s}",
        flush=True,
    )
    pool = multiprocessing.get_context("spawn").Pool(args.jobs)
    for name in names:
        for k in args.parallel:
            budgets = args.calls if name in BUDGET_AWARE else [top]
            runs = {c: pool.map(_run, [(name, c, s, k) for s in args.seeds]) for c in budgets}
            for c in sorted(args.calls):
                source = runs[c] if c in runs else runs[top]
                best = [min(costs[:c]) for costs, _, _ in source]
                ran = budgets[0] if c not in runs else c
                opt_ms = 1e3 * statistics.mean(o for _, o, _ in source) / ran
                wall_ms = 1e3 * statistics.mean(w for _, _, w in source) / ran
                n, below_hand, below_mc = len(best), sum(b < HAND_TUNED for b in best), sum(b < MC_BEST for b in best)
                print(
                    f"{name:14s} {k:2d} {c:6d} {statistics.median(best):8.2f} {below_hand:3d}/{n:<2d} "
                    f"{below_mc:2d}/{n:<2d} {opt_ms:11.1f} {wall_ms:12.1f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())

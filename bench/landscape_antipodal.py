"""The antipodal cost landscape in the paper's BO box [-0.8, 0.8]^12 (not part of the test suite).

    python3 bench/landscape_antipodal.py [--samples 4000] [--cmaes-runs 6] [--generations 400]

Why 100 cold BO evaluations rarely beat the best of the 10,000-trial Monte Carlo in [-1, 1]
(computed here, as ``lcv montecarlo`` does): prints
- the share of uniform random P below a few costs (the Monte Carlo's best, the hand-tuned P,
  BO's cost cap, the plateau of robots that never arrive);
- the floor: the best of long CMA-ES runs (popsize 40, thousands of evaluations each);
- the valley's width: costs of random steps of a given size (fraction of the box's width, every
  coordinate) from the deepest P found and from the best P of a 100-evaluation BO tune;
- the length scales of the GP fitted on that tune's trials (unit box), beside that width.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import host
import numpy as np

from lcv import tasks
from lcv.tuner import optimizers
from lcv.tuner.evaluate import BatchEvaluator
from lcv.tuner.montecarlo import montecarlo
from lcv.tuner.space import Space, full_space
from lcv.tuner.tune import TRIALS, read_trials, tune

LOW, HIGH = -0.8, 0.8


def costs(ev: BatchEvaluator, space: Space, X: np.ndarray) -> np.ndarray:
    """Cost of each point of X (K, 12), clipped into the box."""
    return np.array([e.cost for e in ev.evaluate(space.to_Ps(np.clip(X, space.low, space.high)))])


def bo_tune(task, ev, space: Space, hand: float, seed: int) -> tuple[float, np.ndarray, np.ndarray]:
    """A 100-evaluation BO tune (default profile): its best cost and P (12,), and the ARD length
    scales (unit box) of the GP fitted on all its trials (replayed into a fresh optimizer
    without a budget, so it fits the GP on every point)."""
    with tempfile.TemporaryDirectory(prefix="lcv-bench-") as out:
        s = tune(
            task, space, "bo", ev, Path(out), calls=100, initial=10, seed=seed, order="sequential", show_progress=False
        )
        trials = read_trials(Path(out) / TRIALS)
    opt = optimizers.make("bo", space, seed, 10, reference_cost=hand)
    opt.replay([np.array([t["x"][n] for n in space.names]) for t in trials], [t["cost"] for t in trials])
    scales = np.asarray(opt.opt.models[-1].kernel_.k1.k2.length_scale)
    return s["best_cost"], space.from_P(s["best_P"]), scales


def valley(ev, space: Space, label: str, cost: float, x: np.ndarray, mc_best: float) -> None:
    print(f"around {label} ({cost:.3f}), 200 random steps of each size (every coordinate):")
    rng = np.random.default_rng(1)
    for step in (0.005, 0.01, 0.02, 0.05, 0.1):
        y = costs(ev, space, x + rng.normal(0.0, step * (HIGH - LOW), (200, len(x))))
        print(
            f"  step {step:5.3f} of the width: median {np.median(y):7.2f}, 10th percentile "
            f"{np.percentile(y, 10):7.2f}, below {mc_best:.3f}: {np.mean(y < mc_best):5.1%}"
        )


def main(argv=None) -> int:
    import cma

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--cmaes-runs", type=int, default=6)
    ap.add_argument("--generations", type=int, default=400)
    args = ap.parse_args(argv)
    print(host.describe(), flush=True)
    task = tasks.get("antipodal")
    ev = BatchEvaluator(task, task.preset, "sequential", [0])
    space = full_space(task.preset, LOW, HIGH)
    mc = montecarlo(task, task.preset, 10000, -1.0, 1.0)[0]
    hand, mc_best = mc["preset_cost"], mc["min"]
    print(f"10,000 uniform P in [-1, 1]^12: best {mc_best:.3f}; hand-tuned P {hand:.3f}")

    c = montecarlo(task, task.preset, args.samples, LOW, HIGH)[1]
    cap = optimizers.COST_CAP_FACTOR * hand
    print(f"{args.samples} uniform P in [{LOW}, {HIGH}]^12: median {np.median(c):.1f}")
    for label, q in [
        ("the Monte Carlo's best", mc_best),
        ("hand-tuned", hand),
        ("", 300.0),
        ("BO's cost cap", cap),
        ("the plateau's top", 410.0),
    ]:
        print(f"  below {q:8.3f} {label:22s}: {np.mean(c < q):7.2%}")

    best, best_x = np.inf, None
    for run in range(args.cmaes_runs):
        t0 = time.perf_counter()
        x0 = np.random.default_rng(100 + run).uniform(space.low, space.high)
        es = cma.CMAEvolutionStrategy(x0, 0.3, {"bounds": [LOW, HIGH], "seed": run + 1, "verbose": -9, "popsize": 40})
        run_best = np.inf
        for _ in range(args.generations):
            X = np.array(es.ask())
            y = costs(ev, space, X)
            es.tell(list(X), list(y))
            if y.min() < run_best:
                run_best, run_x = y.min(), X[np.argmin(y)]
        print(
            f"CMA-ES run {run}: best {run_best:.3f} after {40 * args.generations} evaluations "
            f"({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
        if run_best < best:
            best, best_x = run_best, run_x

    valley(ev, space, "the deepest CMA-ES P", best, best_x, mc_best)
    bo_cost, bo_x, scales = bo_tune(task, ev, space, hand, seed=0)
    valley(ev, space, "the best P of BO seed 0, 100 evaluations", bo_cost, bo_x, mc_best)
    print("its GP's length scales (unit box):", " ".join(f"{v:.2f}" for v in np.sort(scales)))
    return 0


if __name__ == "__main__":  # the batch engine's workers are spawned
    raise SystemExit(main())

"""A lab tune's defaults, with the batch engine standing in for the lab (not part of the test suite).

    python3 bench/bench_lab_tune.py [--seeds 20] [--calls 8] [--initial 4]

``lcv tune antipodal-lab --inventory LAB.toml`` runs each evaluation on the robots; an evaluation
whose robots an envelope held at the geofence fails, costs robot time and tells the optimizer no
cost. Here the paper's lab task runs in the batch engine (synchronous order), an episode in which a
robot reaches the geofence counts as failed, and the lab tune's optimizer loop (the trust-region
BO, first point the hand-tuned P, stopping after 3 failures in a row as ``--max-failures 3``
does) tunes two spaces side by side: the lab tune's default (every nonzero entry of the
hand-tuned P within -/+ 50 %, ``--bounds-relative 0.5``) and, as the baseline, the paper's box
[-1, 1] over all 12 entries. Per space: how many seeds reach ``--calls`` scored evaluations, the
failed evaluations, and the median best cost against the hand-tuned P's.
"""

from __future__ import annotations

import argparse
import statistics

import host
import numpy as np

from lcv import tasks
from lcv.tuner import optimizers
from lcv.tuner.space import full_space, relative_space
from lcv.world import batch

MAX_FAILURES = 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--calls", type=int, default=8)
    ap.add_argument("--initial", type=int, default=4)
    args = ap.parse_args()
    task = tasks.make("antipodal-lab", {})
    pos0, vel0 = batch.spawns(task, [0])
    hand = float(
        batch.run_parallel(task, task.preset, pos0, vel0, P=task.preset.P_array[None], order="synchronous").costs[0]
    )

    def evaluate(space, x) -> float | None:
        res = batch.run_parallel(task, task.preset, pos0, vel0, P=space.to_Ps([x]), order="synchronous", record=True)
        fenced = bool((np.abs(res.trajectory(task, 0).pos) >= task.geofence_m - 0.01).any())
        return None if fenced else float(res.costs[0])

    print(host.describe())
    print(f"{task.id}: hand-tuned cost {hand:.1f}; {args.seeds} seeds, {args.calls} scored evaluations wanted")
    print(f"{'space':34s} {'completed':>10s} {'failed':>7s} {'median best':>12s} {'below hand-tuned':>17s}")
    spaces = {
        "hand-tuned P -/+ 50 % (default)": relative_space(task.preset, 0.5),
        "paper's box [-1, 1], 12 entries": full_space(task.preset, -1.0, 1.0),
    }
    for name, space in spaces.items():
        completed, failed, bests = 0, 0, []
        for seed in range(args.seeds):
            x0 = space.from_P(task.preset.P) if space.contains(space.from_P(task.preset.P)) else None
            opt = optimizers.make("bo", space, seed, args.initial, "trust", x0=x0, calls=args.calls)
            costs: list[float | None] = []
            while sum(c is not None for c in costs) < args.calls:
                xs = opt.ask(min(opt.batch, args.calls - sum(c is not None for c in costs)))
                got = []
                for x in xs:
                    got.append(evaluate(space, x))
                    if (costs + got)[-MAX_FAILURES:] == [None] * MAX_FAILURES:
                        break
                costs += got
                opt.tell(xs[: len(got)], got)
                if costs[-MAX_FAILURES:] == [None] * MAX_FAILURES:
                    break
            scored = [c for c in costs if c is not None]
            completed += len(scored) >= args.calls
            failed += len(costs) - len(scored)
            bests.append(min(scored) if scored else float("inf"))
        below = sum(b < hand for b in bests)
        print(
            f"{name:34s} {completed:>6d}/{args.seeds:<3d} {failed:>7d} {statistics.median(bests):>12.1f} "
            f"{below:>10d}/{args.seeds}"
        )


if __name__ == "__main__":
    main()

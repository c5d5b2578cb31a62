"""``lcv experiment antipodal|foraging``: the paper's tuning experiments, redone.

antipodal: BO over the 12 entries of P in [-0.8, 0.8] (the authors' bounds) with 30 evaluations
    (the authors' budget) and 100, several seeds, cold and warm-started from the hand-tuned P;
    random search and CMA-ES at the same budget; a 10,000-trial Monte Carlo in [-1, 1].
foraging: BO over the 20 entries of P (per-entry bounds), each evaluation the mean over several
    fixed spawns, warm-started from the hand-tuned P; the tuned and hand-tuned P compared on 20
    spawns never used in tuning (mean and spread).

Every tune is an ordinary ``lcv tune`` folder under OUT; the summary is OUT/experiment.json and
the pictures OUT/report/.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from lcv.errors import UserError
from lcv.wire import json_text, write_json

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def antipodal(out: Path, seeds=range(5), budgets=(30, 100), initial: int = 10) -> dict:
    from lcv import tasks

    from .evaluate import BatchEvaluator
    from .report import report
    from .space import full_space
    from .tune import tune

    task = tasks.get("antipodal")
    space = full_space(task.preset, -0.8, 0.8)
    ev = BatchEvaluator(task, task.preset, "sequential", [0])
    runs: dict[str, list[float]] = {}
    dirs = []
    plan = [(f"bo{b}", "bo", b, False) for b in budgets] + [(f"bo{b}-warm", "bo", b, True) for b in budgets]
    plan += [(f"random{max(budgets)}", "random", max(budgets), False), (f"cmaes{max(budgets)}", "cmaes", max(budgets), False)]
    for label, opt, calls, warm in plan:
        for s in seeds:
            d = out / f"{label}-s{s}"
            t0 = time.perf_counter()
            r = tune(task, space, opt, ev, d, calls=calls, initial=initial, seed=s, order="sequential",
                     show_progress=False, warm_start=warm)
            runs.setdefault(label, []).append(r["best_cost"])
            dirs.append(d)
            _say(f"  {label:12s} seed {s}: best {r['best_cost']:.3f} ({time.perf_counter() - t0:.1f} s)")
    # The report scores the hand-tuned P and runs the 10,000-trial Monte Carlo in [-1, 1].
    rep = report([d for d in dirs if d.name.startswith(f"bo{max(budgets)}-s")]
                 + [d for d in dirs if d.name.startswith(("random", "cmaes"))],
                 out / "report", mc_trials=10000)
    hand, mc = rep["hand_tuned_cost"], rep["montecarlo"]
    summary = {"task": task.id, "hand_tuned": hand, "montecarlo_10000_min": mc["min"],
               "montecarlo_10000_median": mc["median"], "runs": {}, "report": rep["pictures"]}
    for label, best in runs.items():
        summary["runs"][label] = {"best": best, "median": sorted(best)[len(best) // 2],
                                  "seeds_below_hand_tuned": sum(b < hand for b in best),
                                  "seeds_below_montecarlo_min": sum(b < mc["min"] for b in best)}
    return summary


def foraging(out: Path, seeds=range(3), calls: int = 60, episodes: int = 5, held_out_n: int = 20) -> dict:
    from lcv import tasks
    from lcv.config import load_controller

    from .evaluate import BatchEvaluator
    from .report import held_out, report
    from .space import space_from_file
    from .tune import tune

    task = tasks.get("foraging")
    space = space_from_file(task.preset, EXAMPLES / "foraging-bounds.toml")
    tune_seeds = list(range(episodes))
    ev = BatchEvaluator(task, task.preset, "sequential", tune_seeds)
    dirs, results = [], []
    for s in seeds:
        d = out / f"bo{calls}-warm-s{s}"
        t0 = time.perf_counter()
        r = tune(task, space, "bo", ev, d, calls=calls, initial=10, seed=s, order="sequential",
                 show_progress=False, warm_start=True)
        dirs.append(d)
        results.append(r)
        _say(f"  foraging BO seed {s}: best mean {r['best_cost']:.0f} on the tuning spawns "
             f"({time.perf_counter() - t0:.1f} s)")
    fresh = list(range(1000, 1000 + held_out_n))
    controllers = {"hand_tuned": task.preset}
    for s, d in zip(seeds, dirs):
        controllers[f"bo_seed{s}"] = load_controller(d / "best.toml", base=task.preset)
    comparison = held_out(task, controllers, fresh, "sequential")
    for v in comparison.values():
        v.pop("costs")
    summary = {"task": task.id, "tuning_spawns": tune_seeds, "held_out_spawns": fresh,
               "tuned_on_tuning_spawns": [r["best_cost"] for r in results], "held_out": comparison,
               "report": report(dirs, out / "report", mc_trials=0)["pictures"]}
    summary["tuned_beats_hand_tuned_on_held_out"] = {
        k: v["mean"] < comparison["hand_tuned"]["mean"] for k, v in comparison.items() if k != "hand_tuned"}
    return summary


def cmd_experiment(args) -> int:
    if args.seeds is not None and args.seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {args.seeds}")
    out = Path(args.out or f"out/experiment-{args.name}")
    out.mkdir(parents=True, exist_ok=True)
    _say(f"experiment {args.name} -> {out}")
    t0 = time.perf_counter()
    run = antipodal if args.name == "antipodal" else foraging
    summary = run(out) if args.seeds is None else run(out, seeds=range(args.seeds))
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    write_json(out / "experiment.json", summary)
    print(json_text(summary, indent=2))
    return 0


def register(sub) -> None:
    p = sub.add_parser("experiment", help="redo the paper's tuning experiments (minutes; see README)")
    p.add_argument("name", choices=["antipodal", "foraging"])
    p.add_argument("--out", metavar="DIR", help="output folder (default out/experiment-<name>)")
    p.add_argument("--seeds", type=int, metavar="N",
                   help="optimizer seeds 0..N-1 for every tune (default 5 for antipodal, 3 for foraging)")
    p.set_defaults(func=cmd_experiment)

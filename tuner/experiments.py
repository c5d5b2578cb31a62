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
from typing import Any

from lcv import tasks
from lcv.errors import UserError
from lcv.files import json_text, write_json

from .outputs import output_dir

#: Per-entry bounds of the foraging controller, shipped beside the task (in the wheel too).
FORAGING_BOUNDS = Path(tasks.__file__).resolve().parent / "foraging-bounds.toml"  # shipped beside the tasks


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def antipodal(out: Path, seeds=range(5), budgets=(30, 100), initial: int = 10) -> dict:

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
    top = max(budgets)
    plan += [(f"random{top}", "random", top, False), (f"cmaes{top}", "cmaes", top, False)]
    for label, opt, calls, warm in plan:
        for s in seeds:
            d = out / f"{label}-s{s}"
            t0 = time.perf_counter()
            r = tune(
                task,
                space,
                opt,
                ev,
                d,
                calls=calls,
                initial=initial,
                seed=s,
                order="sequential",
                show_progress=False,
                warm_start=warm,
            )
            runs.setdefault(label, []).append(r["best_cost"])
            dirs.append(d)
            _say(f"  {label:12s} seed {s}: best {r['best_cost']:.3f} ({time.perf_counter() - t0:.1f} s)")
    # The report scores the hand-tuned P and runs the 10,000-trial Monte Carlo in [-1, 1].
    rep = report(
        [d for d in dirs if d.name.startswith(f"bo{max(budgets)}-")]
        + [d for d in dirs if d.name.startswith(("random", "cmaes"))],
        out / "report",
        mc_trials=10000,
    )
    hand, mc = rep["hand_tuned_cost"], rep["montecarlo"]
    summary = {
        "task": task.id,
        "hand_tuned": hand,
        "montecarlo_10000_min": mc["min"],
        "montecarlo_10000_median": mc["median"],
        "runs": {},
        "report": rep["pictures"],
    }
    for label, best in runs.items():
        summary["runs"][label] = {
            "best": best,
            "median": sorted(best)[len(best) // 2],
            "seeds_below_hand_tuned": sum(b < hand for b in best),
            "seeds_below_montecarlo_min": sum(b < mc["min"] for b in best),
        }
    return summary


def foraging(out: Path, seeds=range(3), calls: int = 60, episodes: int = 5, held_out_n: int = 20) -> dict:
    from lcv.config import load_controller

    from .evaluate import BatchEvaluator
    from .report import held_out, report
    from .space import space_from_file
    from .tune import tune

    task = tasks.get("foraging")
    space = space_from_file(task.preset, FORAGING_BOUNDS)
    tune_seeds = list(range(episodes))
    ev = BatchEvaluator(task, task.preset, "sequential", tune_seeds)
    dirs, results = [], []
    for s in seeds:
        d = out / f"bo{calls}-warm-s{s}"
        t0 = time.perf_counter()
        r = tune(
            task,
            space,
            "bo",
            ev,
            d,
            calls=calls,
            initial=10,
            seed=s,
            order="sequential",
            show_progress=False,
            warm_start=True,
        )
        dirs.append(d)
        results.append(r)
        _say(
            f"  foraging BO seed {s}: best mean {r['best_cost']:.0f} on the tuning spawns "
            f"({time.perf_counter() - t0:.1f} s)"
        )
    fresh = list(range(1000, 1000 + held_out_n))
    controllers = {"hand_tuned": task.preset}
    for s, d in zip(seeds, dirs):
        controllers[f"bo_seed{s}"] = load_controller(d / "best.toml", base=task.preset)
    comparison = held_out(task, controllers, fresh, "sequential")
    for v in comparison.values():
        v.pop("costs")
    summary = {
        "task": task.id,
        "tuning_spawns": tune_seeds,
        "held_out_spawns": fresh,
        "tuned_on_tuning_spawns": [r["best_cost"] for r in results],
        "held_out": comparison,
        "report": report(dirs, out / "report", mc_trials=0)["pictures"],
    }
    summary["tuned_beats_hand_tuned_on_held_out"] = {
        k: v["mean"] < comparison["hand_tuned"]["mean"] for k, v in comparison.items() if k != "hand_tuned"
    }
    return summary


def summary_text(summary: dict) -> str:
    """The experiment's outcome for a person: one line per run (antipodal) or controller (foraging)."""
    lines = [f"{summary['task']}:"]
    if "runs" in summary:
        lines.append(
            f"  hand-tuned {summary['hand_tuned']:.3f}; Monte Carlo (10,000) best "
            f"{summary['montecarlo_10000_min']:.3f}, median {summary['montecarlo_10000_median']:.3f}"
        )
        for label, r in summary["runs"].items():
            best = ", ".join(f"{b:.1f}" for b in r["best"])
            n = len(r["best"])
            lines.append(
                f"  {label:12s} best per seed {best}; median {r['median']:.1f}; below hand-tuned "
                f"{r['seeds_below_hand_tuned']}/{n}, below the Monte Carlo's best "
                f"{r['seeds_below_montecarlo_min']}/{n}"
            )
    else:
        for label, r in summary["held_out"].items():
            lines.append(f"  {label:12s} held-out mean {r['mean']:,.0f} (std {r['std']:,.0f})")
    return "\n".join(lines)


def cmd_experiment(args) -> int:
    if args.calls is not None and args.name != "foraging":
        raise UserError("--calls is for the foraging experiment; antipodal runs the paper's budgets (30, 100)")
    if args.calls is not None and args.calls < 12:
        raise UserError(f"--calls must be at least 12 (BO's initial design is 10), got {args.calls}")
    out = output_dir(args.out, Path(f"out/experiment-{args.name}"), args.force)
    _say(f"experiment {args.name} -> {out}")
    t0 = time.perf_counter()
    run = antipodal if args.name == "antipodal" else foraging
    kw: dict[str, Any] = {} if args.seeds is None else {"seeds": range(args.seeds)}
    if args.calls is not None:
        kw["calls"] = args.calls
    summary = run(out, **kw)
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    write_json(out / "experiment.json", summary)
    if args.json:
        print(json_text(summary, indent=2))
    else:
        print(summary_text(summary))
        print(f"wrote {out / 'experiment.json'} and the report in {out / 'report'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("experiment", help="redo the paper's tuning experiments (minutes; see README)")
    p.add_argument("name", choices=["antipodal", "foraging"])
    p.add_argument("--out", metavar="DIR", help="output folder (default out/experiment-<name>, fresh per run)")
    p.add_argument("--force", action="store_true", help="write into --out even if it holds an earlier run")
    p.add_argument(
        "--seeds",
        type=int,
        metavar="N",
        help="optimizer seeds 0..N-1 for every tune (default 5 for antipodal, 3 for foraging)",
    )
    p.add_argument(
        "--calls",
        type=int,
        metavar="N",
        help="foraging: evaluations per tune (default 60); antipodal runs its fixed budgets",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    from lcv.world.cluster import add_arguments as cluster_arguments

    cluster_arguments(p)
    p.set_defaults(func=cmd_experiment, needs=("tune", "viz"))

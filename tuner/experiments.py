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


TUNE_FILES = ("tune.json", "trials.jsonl", "best.toml", "summary.json")


def _tune_elsewhere(kw: dict) -> tuple[dict, dict[str, str]]:
    """One tune on a cluster's worker, in a folder of its own: its summary and its files' text."""
    import tempfile

    from .tune import tune

    with tempfile.TemporaryDirectory(prefix="lcv-tune-") as tmp:
        summary = tune(out=Path(tmp), **kw)
        return summary, {name: (Path(tmp) / name).read_text() for name in TUNE_FILES if (Path(tmp) / name).exists()}


def run_tunes(jobs: list[tuple[str, Path, dict]]) -> list[dict]:
    """The tunes of an experiment ((label, folder, tune's arguments)), their summaries in order:
    one after another here, or all at once on the Dask cluster in use (each on a worker, its
    files written here), with the same results."""
    from lcv.files import write_text_atomic
    from lcv.world import cluster

    from .tune import tune

    client = cluster.current()
    if client is None:
        out = []
        for label, d, kw in jobs:
            t0 = time.perf_counter()
            out.append(tune(out=d, **kw))
            _say(f"  {label}: best {out[-1]['best_cost']:.3f} ({time.perf_counter() - t0:.1f} s)")
        return out
    where = cluster.address_of(client)
    futures = [client.submit(_tune_elsewhere, kw, pure=False, retries=3) for _, _, kw in jobs]
    out = []
    for (label, d, _), fut in zip(jobs, futures):
        try:
            summary, files = fut.result()
        except cluster.LOST as e:
            raise cluster.lost(where, e) from None
        d.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            write_text_atomic(d / name, text)
        summary.update(best_params=str(d / "best.toml"), trials=str(d / "trials.jsonl"))
        out.append(summary)
        _say(f"  {label}: best {summary['best_cost']:.3f} (on the cluster)")
    return out


def antipodal(out: Path, seeds=range(5), budgets=(30, 100), initial: int = 10) -> dict:

    from .evaluate import BatchEvaluator
    from .report import report
    from .space import full_space

    task = tasks.get("antipodal")
    space = full_space(task.preset, -0.8, 0.8)
    ev = BatchEvaluator(task, task.preset, "sequential", [0])
    runs: dict[str, list[float]] = {}
    dirs = []
    plan = [(f"bo{b}", "bo", b, False) for b in budgets] + [(f"bo{b}-warm", "bo", b, True) for b in budgets]
    top = max(budgets)
    plan += [(f"random{top}", "random", top, False), (f"cmaes{top}", "cmaes", top, False)]
    jobs = [
        (
            f"{label:12s} seed {s}",
            out / f"{label}-s{s}",
            dict(
                task=task,
                space=space,
                optimizer=opt,
                evaluator=ev,
                calls=calls,
                initial=initial,
                seed=s,
                order="sequential",
                show_progress=False,
                warm_start=warm,
            ),
        )
        for label, opt, calls, warm in plan
        for s in seeds
    ]
    for (_, d, _), r in zip(jobs, run_tunes(jobs)):
        runs.setdefault(d.name.rsplit("-s", 1)[0], []).append(r["best_cost"])
        dirs.append(d)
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

    task = tasks.get("foraging")
    space = space_from_file(task.preset, FORAGING_BOUNDS)
    tune_seeds = list(range(episodes))
    ev = BatchEvaluator(task, task.preset, "sequential", tune_seeds)
    jobs = [
        (
            f"foraging BO seed {s}",
            out / f"bo{calls}-warm-s{s}",
            dict(
                task=task,
                space=space,
                optimizer="bo",
                evaluator=ev,
                calls=calls,
                initial=10,
                seed=s,
                order="sequential",
                show_progress=False,
                warm_start=True,
            ),
        )
        for s in seeds
    ]
    results = run_tunes(jobs)
    dirs = [d for _, d, _ in jobs]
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

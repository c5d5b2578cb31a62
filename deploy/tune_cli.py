"""``lcv tune`` and ``lcv report`` (here, at the top of the dependency chain, because a
distributed tune launches a swarm)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

from lcv import tasks
from lcv.config import controller_from_dict
from lcv.deploy.cli import add_pin_argument, cluster_arguments
from lcv.deploy.local import LocalSwarm
from lcv.errors import UserError, unknown
from lcv.files import json_text
from lcv.tuner import optimizers
from lcv.tuner.outputs import output_dir
from lcv.tuner.space import full_space, space_from_bounds, space_from_file


def episode_seeds(task, episodes: int, base: int) -> list[int]:
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {episodes}")
    if task.fixed_spawn and episodes > 1:
        raise UserError(f"task {task.id} has a fixed spawn: --episodes {episodes} would repeat one episode")
    return list(range(base, base + episodes))


def cmd_tune(args) -> int:
    from lcv.tuner.evaluate import BatchEvaluator, DistributedEvaluator, Evaluator
    from lcv.tuner.report import report
    from lcv.tuner.tune import tune

    if not args.resume and not args.task:
        raise UserError("name a task to tune (e.g. lcv tune antipodal), or --resume DIR")
    out = Path(args.resume or ".")
    if args.resume:
        conf_file = out / "tune.json"
        if not conf_file.exists():
            raise UserError(f"{out}: nothing to resume (no tune.json)")
        conf = json.loads(conf_file.read_text())
        # a resumed tune takes its settings from the folder
        args.task, args.optimizer, args.seed = conf["task"], conf["optimizer"], conf["seed"]
        args.order, args.initial, args.engine = conf["order"], conf["initial"], conf["engine"]
        args.bo_profile, args.warm_start = conf["bo_profile"], conf["warm_start"]
        args.parallel = conf.get("parallel", 1)
        args.calls = args.calls or conf["calls"]
        seeds = conf["episode_seeds"]
    task = tasks.make(args.task, conf.get("scenario")) if args.resume else tasks.task_from_args(args)
    if task.cost is None:
        raise UserError(
            f"task '{task.id}' has no cost to tune (tasks with a cost: "
            f"{', '.join(t.name for t in tasks.definitions() if t.default.cost)})"
        )
    if args.optimizer not in optimizers.OPTIMIZERS:
        raise unknown("optimizer", args.optimizer, optimizers.OPTIMIZERS)
    args.calls = args.calls or 30
    optimizers.check_budget(args.optimizer, args.calls, args.initial)
    if args.parallel < 1:
        raise UserError(f"--parallel must be at least 1, got {args.parallel}")
    profile = optimizers.bo_profile_for(args.bo_profile, args.warm_start)
    if args.optimizer == "bo" and args.parallel > 1 and profile != optimizers.COLD_BO_PROFILE:
        raise UserError(
            f"--parallel {args.parallel}: BO profile {profile} proposes one point at a time; "
            f"use --bo-profile {optimizers.COLD_BO_PROFILE}"
        )
    if args.resume:
        base = controller_from_dict(conf["base_controller"], where=f"{out}/tune.json: base_controller")
        space = space_from_bounds(base, conf["dimensions"], f"{out}/tune.json: dimensions")
    else:
        base = tasks.load_task_controller(task, args.params)
        space = space_from_file(base, args.bounds_file) if args.bounds_file else full_space(base, *args.bounds)
        seeds = episode_seeds(task, args.episodes, args.episode_seed)
        out = output_dir(args.out, Path(f"out/tune-{task.name}-{args.optimizer}-s{args.seed}"), args.force)
    swarm = None
    try:
        if args.engine == "distributed":
            swarm = LocalSwarm(
                task,
                say=lambda *a, **k: print(*a, file=sys.stderr, **k),
                log_dir=out / "logs",
                pin_agents=args.pin_agents,
            ).start()
            evaluator: Evaluator = DistributedEvaluator(swarm, base, args.order, seeds)
        else:
            evaluator = BatchEvaluator(task, base, args.order, seeds)
        summary = tune(
            task,
            space,
            args.optimizer,
            evaluator,
            out,
            calls=args.calls,
            initial=args.initial,
            seed=args.seed,
            order=args.order,
            bo_profile=args.bo_profile,
            resume=bool(args.resume),
            show_progress=not args.json,
            warm_start=args.warm_start,
            parallel=args.parallel,
        )
    finally:
        if swarm is not None:
            swarm.stop()
    if not args.no_report:
        rep = report([out], out / "report", mc_trials=args.report_mc_trials)
        summary["report"] = rep["pictures"]
    if args.json:
        print(json_text(summary))
    else:
        print(
            f"{task.id}: {summary['optimizer']} best {summary['best_cost']:.3f} after "
            f"{summary['evaluations']} evaluations (optimizer {summary['optimizer_s']:.1f} s, "
            f"episodes {summary['episode_s']:.1f} s)"
        )
        again = shlex.join(["lcv", "run", task.name, *task.scenario.argv(), "--params", str(summary["best_params"])])
        print(f"  best params: {summary['best_params']}  ({again})")  # the scenario it was tuned for
    return 0


def cmd_report(args) -> int:
    from lcv.tuner.report import recording_path, report, report_recording

    first = Path(args.dirs[0])
    recording = recording_path(first)
    if recording is not None:  # a run (or its recording), not tunes
        if len(args.dirs) > 1:
            raise UserError("report one recording at a time")
        default = (first if first.is_dir() else first.parent) / "report"
        rep = report_recording(recording, output_dir(args.out, default, args.force), animate=args.animate)
        print(json_text(rep) if args.json else "\n".join(rep["text"] + [f"wrote {rep['picture']}"]))
        return 0
    out = output_dir(args.out, first / "report", args.force)
    rep = report([Path(d) for d in args.dirs], out, mc_trials=args.mc_trials, mc_low=args.mc_low, mc_high=args.mc_high)
    if args.json:
        print(json_text(rep))
    else:
        print("\n".join(rep["text"]))
        print(f"wrote {out}/report.json, " + ", ".join(rep["pictures"].values()))
    return 0


def _report_needs(args) -> tuple[str, ...]:
    """Pictures; and a recording's reader when what is reported is a run's recording."""
    from lcv.tuner.report import recording_path

    return ("viz", "record") if args.dirs and recording_path(Path(args.dirs[0])) is not None else ("viz",)


def register(sub) -> None:
    p = sub.add_parser("tune", help="tune P by Bayesian optimization (or random search, CMA-ES)")
    p.add_argument("task", nargs="?", help="task name or id (with a cost: antipodal, foraging)")
    p.add_argument("--optimizer", default="bo", help="bo (default), random or cmaes")
    tasks.add_scenario_arguments(p)
    p.add_argument("--calls", type=int, help="evaluations in all (default 30)")
    p.add_argument("--initial", type=int, default=10, help="BO's random initial design (default 10)")
    p.add_argument(
        "--bounds",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=(-1.0, 1.0),
        help="bounds of every entry of P (default -1 1)",
    )
    p.add_argument("--bounds-file", metavar="FILE.toml", help="per-entry bounds; only those entries are tuned")
    p.add_argument("--seed", type=int, default=0, help="optimizer seed (default 0)")
    p.add_argument("--engine", choices=["batch", "distributed"], default="batch")
    add_pin_argument(p)
    p.add_argument("--order", choices=["sequential", "synchronous"], default="sequential")
    p.add_argument(
        "--episodes", type=int, default=1, help="spawns per evaluation, the same for every candidate (default 1)"
    )
    p.add_argument("--episode-seed", type=int, default=0, help="first spawn seed (default 0)")
    p.add_argument("--params", metavar="FILE.toml", help="base controller (untuned entries, structure)")
    p.add_argument(
        "--warm-start",
        action="store_true",
        help="evaluate the base controller's P first (the hand-tuned preset unless --params); "
        "BO then refines from a good basin: better tunes, see README (Tuning)",
    )
    p.add_argument(
        "--bo-profile",
        default=optimizers.AUTO,
        choices=[optimizers.AUTO, *sorted(optimizers.BO_PROFILES)],
        help=f"BO settings (default auto: {optimizers.COLD_BO_PROFILE}, a trust region, from scratch; "
        f"{optimizers.DEFAULT_BO_PROFILE} with --warm-start; see tuner/optimizers.py)",
    )
    p.add_argument(
        "--parallel",
        type=int,
        default=1,
        metavar="K",
        help="propose K points per round and evaluate them together, K workers busy (default 1; "
        "BO: Thompson samples of one posterior)",
    )
    p.add_argument(
        "--out", metavar="DIR", help="output folder (default out/tune-<task>-<optimizer>-s<seed>, a fresh one per tune)"
    )
    p.add_argument("--force", action="store_true", help="write into --out even if it holds an earlier run")
    p.add_argument("--resume", metavar="DIR", help="continue the tune in DIR")
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    p.add_argument("--report-mc-trials", type=int, default=2000, help="Monte Carlo trials in the report")
    p.add_argument("--json", action="store_true")
    cluster_arguments(p)
    p.set_defaults(func=cmd_tune, needs=("tune", "viz"))

    r = sub.add_parser(
        "report",
        help="tunes: convergence, Monte Carlo histogram, best trajectory; "
        "a run: metrics and picture from its recording",
    )
    r.add_argument(
        "dirs",
        nargs="+",
        metavar="DIR",
        help="tune folders (same task), or one run folder / recording.mcap (also a partial one)",
    )
    r.add_argument("--out", metavar="DIR", help="where to write (default DIR/report, a fresh one per report)")
    r.add_argument("--force", action="store_true", help="write into --out even if it holds an earlier report")
    r.add_argument("--mc-trials", type=int, default=10000, help="Monte Carlo baseline trials (0: none)")
    r.add_argument("--mc-low", type=float, default=-1.0)
    r.add_argument("--mc-high", type=float, default=1.0)
    r.add_argument(
        "--animate", choices=["gif", "mp4"], help="a run or recording: also an animation (mp4 needs ffmpeg; else a gif)"
    )
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_report, needs=_report_needs)

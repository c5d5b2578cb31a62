"""``lcv tune`` and ``lcv report`` (here, at the top of the dependency chain, because a
distributed tune launches a swarm)."""

from __future__ import annotations

import contextlib
import json
import shlex
import sys
import uuid
from pathlib import Path

from lcv import inventory, tasks
from lcv.config import controller_from_dict
from lcv.deploy import lab, lab_tune
from lcv.deploy.cli import add_pin_argument, cluster_arguments
from lcv.deploy.local import LocalSwarm
from lcv.errors import UserError, unknown
from lcv.files import json_text
from lcv.tuner import optimizers
from lcv.tuner.outputs import output_dir
from lcv.tuner.space import full_space, relative_space, space_from_bounds, space_from_file


def episode_seeds(task, episodes: int, base: int) -> list[int]:
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {episodes}")
    if task.fixed_spawn and episodes > 1:
        raise UserError(f"task {task.id} has a fixed spawn: --episodes {episodes} would repeat one episode")
    return list(range(base, base + episodes))


def _resumed_conf(args) -> dict | None:
    """The settings of the tune ``--resume`` names (None without --resume)."""
    if not args.resume:
        return None
    conf_file = Path(args.resume) / "tune.json"
    if not conf_file.exists():
        raise UserError(f"{args.resume}: nothing to resume (no tune.json)")
    return json.loads(conf_file.read_text())


def cmd_tune(args) -> int:
    from lcv.tuner.evaluate import BatchEvaluator, DistributedEvaluator, Evaluator
    from lcv.tuner.report import report
    from lcv.tuner.tune import tune

    if not args.resume and not args.task:
        raise UserError("name a task to tune (e.g. lcv tune antipodal), or --resume DIR")
    out = Path(args.resume or ".")
    conf = _resumed_conf(args)
    if conf is not None:  # a resumed tune takes its settings from the folder
        args.task, args.optimizer, args.seed = conf["task"], conf["optimizer"], conf["seed"]
        args.order, args.initial, args.engine = conf["order"], conf["initial"], conf["engine"]
        args.bo_profile, args.warm_start = conf["bo_profile"], conf["warm_start"]
        args.parallel = conf.get("parallel", 1)
        args.calls = args.calls or conf["calls"]
        seeds = conf["episode_seeds"]
        lab_conf = conf.get("lab")
        if lab_conf:
            args.inventory, args.lab_sim, args.swarm = lab_conf["inventory"], lab_conf["lab_sim"], lab_conf["swarm"]
            args.reset_params = lab_conf["reset_params"]
    inv = inventory.load(args.inventory) if args.inventory else None
    if inv is None and (args.lab_sim or args.warm_start_from or args.reset_params):
        flag = "--lab-sim" if args.lab_sim else "--warm-start-from" if args.warm_start_from else "--reset-params"
        raise UserError(f"{flag}: only a lab tune takes it; give --inventory LAB.toml")
    if inv is not None and not args.resume:
        lab_tune.check_lab_args(args)
    if conf is not None:
        task = tasks.make(args.task, conf.get("scenario"))
    else:
        task = tasks.task_from_args(
            args, defaults=inv.scenario if inv else None, defaults_from=inv.source if inv else ""
        )
    if task.cost is None:
        raise UserError(
            f"task '{task.id}' has no cost to tune (tasks with a cost: "
            f"{', '.join(t.name for t in tasks.definitions() if t.default.cost)})"
        )
    if args.optimizer not in optimizers.OPTIMIZERS:
        raise unknown("optimizer", args.optimizer, optimizers.OPTIMIZERS)
    args.calls = args.calls or (8 if inv else 30)
    if args.initial is None:  # a lab's evaluations are few: half the budget for the design
        args.initial = min(10, max(2, args.calls // 2)) if inv else 10
    if args.budget_min is not None and args.budget_min <= 0:
        raise UserError(f"--budget-min must be positive, got {args.budget_min:g}")
    if args.max_failures < 1:
        raise UserError(f"--max-failures must be at least 1, got {args.max_failures}")
    if inv is not None and args.warm_start_from and not args.resume:
        if args.params:
            raise UserError("--params and --warm-start-from exclude each other (each names the first P)")
        args.params, args.warm_start = warm_start_params(Path(args.warm_start_from), task), True
    if inv is not None and args.bo_profile not in (optimizers.AUTO, optimizers.COLD_BO_PROFILE):
        raise UserError(
            f"--bo-profile {args.bo_profile}: it scores the base controller outside the trials; a lab tune "
            f"uses {optimizers.COLD_BO_PROFILE} (its first point is the warm start's)"
        )
    if inv is not None and not args.resume:
        # the sim cost's order: every robot acts on the same snapshot, as in real time; the first
        # point is the base P, the one the robots are known to run (and the report's reference)
        args.bo_profile, args.order, args.warm_start = optimizers.COLD_BO_PROFILE, "synchronous", True
    optimizers.check_budget(args.optimizer, args.calls, args.initial)
    if args.parallel < 1:
        raise UserError(f"--parallel must be at least 1, got {args.parallel}")
    profile = optimizers.bo_profile_for(args.bo_profile, args.warm_start)
    if args.optimizer == "bo" and args.parallel > 1 and profile != optimizers.COLD_BO_PROFILE:
        raise UserError(
            f"--parallel {args.parallel}: BO profile {profile} proposes one point at a time; "
            f"use --bo-profile {optimizers.COLD_BO_PROFILE}"
        )
    if conf is not None:
        base = controller_from_dict(conf["base_controller"], where=f"{out}/tune.json: base_controller")
        space = space_from_bounds(base, conf["dimensions"], f"{out}/tune.json: dimensions")
    else:
        base = tasks.load_task_controller(task, args.params)
        space = tune_space(base, args, lab_tune=inv is not None)
        seeds = episode_seeds(task, args.episodes, args.episode_seed)
        out = output_dir(args.out, Path(f"out/tune-{task.name}-{args.optimizer}-s{args.seed}"), args.force)
    with contextlib.ExitStack() as running:  # the lab or the swarm stopped however the tune ends
        if inv is not None:
            name = args.swarm or f"tune-{task.name}-{uuid.uuid4().hex[:6]}"
            evaluator: Evaluator = running.enter_context(
                lab_tune.LabEvaluator(
                    task,
                    inv,
                    base,
                    out,
                    args.lab_sim,
                    name,
                    reset_params=args.reset_params,
                    say=_say_err,
                    warm_start_from=args.warm_start_from,
                )
            )
            _say_err(
                f"lab tune of {task.id} on {inv.source}{' (lab in a box)' if args.lab_sim else ''}: swarm {name} "
                f"(lcv estop engage --swarm {name}); each evaluation a reset and an episode, in {out / 'episodes'}"
            )
        elif args.engine == "distributed":
            swarm = running.enter_context(
                LocalSwarm(task, say=_say_err, log_dir=out / "logs", pin_agents=args.pin_agents)
            )
            evaluator = DistributedEvaluator(swarm, base, args.order, seeds)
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
            budget_s=None if args.budget_min is None else 60.0 * args.budget_min,
            max_failures=args.max_failures,
        )
    if not args.no_report:
        rep = report([out], out / "report", mc_trials=args.report_mc_trials)
        summary["report"] = rep["pictures"]
    if args.json:
        print(json_text(summary))
    else:
        failed = f", {summary['failed']} failed" if summary["failed"] else ""
        print(
            f"{task.id}: {summary['optimizer']} best {summary['best_cost']:.3f} after "
            f"{summary['evaluations']} evaluations{failed} (optimizer {summary['optimizer_s']:.1f} s, "
            f"episodes {summary['episode_s']:.1f} s)"
        )
        if "stopped" in summary:
            print(f"  stopped early: {summary['stopped']}")
        if inv is not None:
            run = ["lcv", "up", task.name, "--inventory", inv.source, *(["--lab-sim"] if args.lab_sim else [])]
        else:
            run = ["lcv", "run", task.name, *task.scenario.argv()]
        again = shlex.join([*run, "--params", str(summary["best_params"])])
        print(f"  best params: {summary['best_params']}  ({again})")  # the scenario it was tuned for
    return 0


#: a lab tune's space by default: every nonzero entry of the base P within +-50 % of its value (in
#: the batch engine none of 200 random such P of the paper's lab reached the geofence; in the
#: paper's [-1, 1] box 59 % did)
LAB_RELATIVE_BOUNDS = 0.5


def tune_space(base, args, lab_tune: bool):
    """The space the flags describe: --bounds-file, --bounds-relative, else --bounds (default
    -1 1; a lab tune: --bounds-relative LAB_RELATIVE_BOUNDS)."""
    given = [f for f, v in (("--bounds-file", args.bounds_file), ("--bounds-relative", args.bounds_relative),
                            ("--bounds", args.bounds)) if v is not None]  # fmt: skip
    if len(given) > 1:
        raise UserError(f"{' and '.join(given)} exclude each other")
    if args.bounds_file:
        return space_from_file(base, args.bounds_file)
    if args.bounds_relative is not None or (lab_tune and args.bounds is None):
        return relative_space(base, LAB_RELATIVE_BOUNDS if args.bounds_relative is None else args.bounds_relative)
    return full_space(base, *(args.bounds or (-1.0, 1.0)))


def warm_start_params(folder: Path, task) -> str:
    """The best controller of a finished tune of the same task (``--warm-start-from``)."""
    best = folder / "best.toml"
    conf_file = folder / "tune.json"
    if not best.exists() or not conf_file.exists():
        raise UserError(f"--warm-start-from {folder}: not a finished tune (no best.toml / tune.json)")
    other = json.loads(conf_file.read_text())["task"]
    if tasks.definition(other).id != task.id:
        raise UserError(f"--warm-start-from {folder}: a tune of {other}, not {task.id}")
    return str(best)


def _say_err(*a, **k) -> None:
    print(*a, file=sys.stderr, **k)


def _tune_needs(args) -> tuple[str, ...]:
    """The optimizers and pictures; a lab tune also the recording and the lab's clients."""
    conf = _resumed_conf(args) if args.resume else None
    path = (conf.get("lab") or {}).get("inventory") if conf else args.inventory
    if not path:
        return ("tune", "viz")
    return ("tune", "viz", "record", *lab.inventory_needs(inventory.load(path), deployed=False))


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
    p.add_argument("--calls", type=int, help="evaluations with a cost, in all (default 30; a lab tune 8)")
    p.add_argument(
        "--initial", type=int, help="BO's initial design (default 10; a lab tune: half its --calls, at most 10)"
    )
    p.add_argument(
        "--bounds",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="bounds of every entry of P (default -1 1; a lab tune: --bounds-relative 0.5)",
    )
    p.add_argument(
        "--bounds-relative",
        type=float,
        metavar="F",
        help="tune each nonzero entry p of the base P within p -/+ F |p| (zeros stay zero)",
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
    p.add_argument(
        "--budget-min",
        type=float,
        metavar="MIN",
        help="stop once the evaluations have taken MIN minutes (a lab tune: robot time, resets included)",
    )
    p.add_argument(
        "--max-failures",
        type=int,
        default=3,
        metavar="N",
        help="stop after N failed evaluations in a row (default 3; 1: at the first)",
    )
    p.add_argument("--json", action="store_true")
    g = p.add_argument_group(
        "tuning on the lab (each evaluation one episode on the robots; see the docs: Tuning on the lab)"
    )
    g.add_argument("--inventory", metavar="LAB.toml", help="tune on the robots of this lab inventory")
    g.add_argument("--lab-sim", action="store_true", help="with --inventory: on the lab in a box instead")
    g.add_argument(
        "--warm-start-from",
        metavar="DIR",
        help="with --inventory: start from the best P of a tune in DIR (e.g. one in the batch engine)",
    )
    g.add_argument(
        "--reset-params",
        metavar="FILE.toml",
        help="with --inventory: the controller that brings the robots back to their starts "
        "(default: the task's hand-tuned preset)",
    )
    g.add_argument("--swarm", help="with --inventory: the swarm's name (default: a fresh one, printed)")
    cluster_arguments(p)
    p.set_defaults(func=cmd_tune, needs=_tune_needs)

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

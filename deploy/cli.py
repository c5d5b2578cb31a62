"""The ``lcv`` command: one entry point for every role.

User errors (bad files, names, arguments) print one line ``lcv: error: ...`` and exit with code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lcv import measures, tasks
from lcv.cliargs import exit_code
from lcv.config import dumps_controller, dumps_P
from lcv.errors import UserError
from lcv.files import human, json_text, write_json
from lcv.tuner.outputs import output_dir
from lcv.world.batch import ORDERS
from lcv.world.cluster import add_arguments as cluster_arguments


def _task_and_controller(args):
    task = tasks.task_from_args(args)
    return task, tasks.load_task_controller(task, getattr(args, "params", None))


def _default_out(*parts) -> Path:
    return Path("out") / "-".join(str(p) for p in parts)


# --- lcv tasks ------------------------------------------------------------------------------------
def describe_scalar(s) -> str:
    x = " * ".join(s.of)
    if s.scale != 1.0:
        x = f"{s.scale:g} * {x}" if len(s.of) == 1 else f"{s.scale:g} * ({x})"
    if s.power != 1.0:
        x = f"({x})^{s.power:g}"
    return f"{s.gain:g} * {x}" if s.gain != 1.0 else x


def _value_text(v) -> str:
    return ("true" if v else "false") if isinstance(v, bool) else f"{v:g}" if isinstance(v, float) else str(v)


def cmd_tasks(args) -> int:
    defs = tasks.definitions()
    if not args.show:
        width = max(len(d.id) for d in defs)
        for d in defs:
            t = d.default
            tuned = "cost" if t.cost else "no cost"
            print(f"{d.id.ljust(width)}  N={t.n_robots:<3d} {tuned:7s}  {d.summary}")
        print("\nlcv tasks show NAME   for its scenario parameters, measurements, P and cost")
        return 0
    t = tasks.task_from_args(args, args.show)
    d = tasks.definition(args.show)
    c = t.preset
    print(f"{t.id}: {t.summary}")
    print(
        f"  robots {t.n_robots}, dt {t.dt_s:g} s, {t.steps} steps, sensing {t.sensing.range_m:g} m "
        f"(no neighbour: {t.sensing.nn_default_m:g} m)"
    )
    print(f"  speed: {c.speed_rule} to {c.max_speed_mps:g} m/s; v = {c.gain:g} * sum_j (P @ S)_j V_j")
    if t.goal_tolerance_m is not None:
        print(f"  a robot within {t.goal_tolerance_m:g} m of its goal stops")
    print("  scenario parameters (--robots N, --set NAME=VALUE, --scenario FILE.toml):")
    for p in d.params:
        derived = " (derived: " + (p.default.__doc__ or "from other values") + ")" if callable(p.default) else ""
        print(f"    {p.name:18s} = {_value_text(t.scenario[p.name]):10s} {p.doc}{derived}")
    print("  scalars (columns of P):")
    for k, s in enumerate(c.scalars):
        print(f"    {k}  {s.name:18s} = {describe_scalar(s):36s} {measures.describe(s.of[0])}")
    print("  vectors (rows of P):")
    for j, v in enumerate(c.vectors):
        form = f"perp({v.of})" if v.perp else v.of
        print(f"    {j}  {v.name:18s} = {form:36s} {measures.describe(v.of)}")
    print(f"  cost: {t.cost_note or 'none (hand-tuned task)'}")
    print("\n# the preset as the smallest params file (rows = vectors, columns = scalars):")
    print(dumps_P(c.P), end="")
    if args.full:
        print("\n# the whole controller:")
        print(dumps_controller(c), end="")
    return 0


# --- lcv run --------------------------------------------------------------------------------------
def cmd_run(args) -> int:
    from lcv.tuner.episodes import batch_episode, write_run

    task, controller = _task_and_controller(args)
    steps = args.steps
    out = output_dir(args.out, _default_out(task.name, args.engine, args.order, f"s{args.seed}"), args.force)
    if args.engine == "batch":
        result = batch_episode(task, controller, order=args.order, seed=args.seed, steps=steps)
    else:
        from lcv.deploy.local import distributed_episode

        result = distributed_episode(
            task,
            controller,
            order=args.order,
            seed=args.seed,
            steps=steps,
            quiet=args.json,
            log_dir=out / "logs",
            pin_agents=args.pin_agents,
        )
    data = write_run(result, out)
    if args.json:
        print(json_text(data))
    else:
        cost = "n/a (task has no cost)" if data["cost"] is None else f"{data['cost']:.3f}"
        print(
            f"{task.id}: {args.engine} engine, {args.order} order, seed {args.seed}, "
            f"{data['steps']} steps in {data['wall_s']:.2f} s"
        )
        print(f"  cost {cost}" + (f"  ({human(data['cost_terms'])})" if data["cost_terms"] else ""))
        for k, v in data["metrics"].items():
            print(f"  {k:32s} {human(v)}")
        held = data.get("geofence_held")
        if held is not None:
            print(
                f"  geofence ({task.geofence_m:g} m): held {sum(held)} commands of "
                f"{sum(1 for n in held if n)} of {len(held)} robots at its edge"
            )
        print(f"  wrote {out}/result.json and {data['picture']}")
    return 0


# --- lcv montecarlo -------------------------------------------------------------------------------
def cmd_montecarlo(args) -> int:
    from lcv.tuner.histogram import histogram_png
    from lcv.tuner.montecarlo import montecarlo

    task, controller = _task_and_controller(args)
    if task.cost is None:
        raise UserError(f"task '{task.id}' has no cost, so random parameter sets cannot be scored")
    if not args.low < args.high:
        raise UserError(f"bounds: low ({args.low:g}) must be below high ({args.high:g})")
    out = output_dir(args.out, _default_out(task.name, "montecarlo", args.order, f"s{args.seed}"), args.force)
    summary, costs = montecarlo(
        task, controller, args.trials, args.low, args.high, seed=args.seed, order=args.order, threshold=args.threshold
    )
    marks = {"hand-tuned": summary["preset_cost"]}
    if args.mark is not None:
        marks["marked"] = args.mark
    title = (
        f"{task.id}: {args.trials} random P in [{args.low:g}, {args.high:g}] ({args.order}); min {summary['min']:.1f}"
    )
    summary["picture"] = str(histogram_png(costs, out / "histogram.png", title, marks))
    write_json(out / "summary.json", summary)
    if args.json:
        print(json_text(summary))
    else:
        print(
            f"{task.id}: {args.trials} trials in {summary['wall_s']:.2f} s; min {summary['min']:.3f}, "
            f"median {summary['median']:.3f}, {100 * summary['fraction_below_threshold']:.2f}% below "
            f"{summary['threshold']:.3f}"
        )
        print(f"  wrote {out}/summary.json and {summary['picture']}")
    return 0


# --- parser ---------------------------------------------------------------------------------------
def _add_common_run(p, steps=True):
    p.add_argument("task", help="task name or id (see 'lcv tasks')")
    tasks.add_scenario_arguments(p)
    p.add_argument("--params", metavar="FILE.toml", help="params file over the task's preset")
    p.add_argument(
        "--order",
        choices=ORDERS,
        default="sequential",
        help="update order within a tick (default: sequential, as the authors ran it)",
    )
    p.add_argument("--seed", type=int, default=0, help="spawn seed (default 0)")
    if steps:
        p.add_argument("--steps", type=int, help="ticks to run (default: the task's)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<task>-..., a fresh one per run)")
    p.add_argument("--force", action="store_true", help="write into --out even if it holds an earlier run")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def add_pin_argument(p: argparse.ArgumentParser) -> None:
    """``--no-pin``, for every command that launches a local swarm (``LocalSwarm(pin_agents=...)``)."""
    p.add_argument(
        "--no-pin",
        dest="pin_agents",
        action="store_false",
        default=None,
        help="lockstep through processes: leave each agent where the scheduler puts it (default: "
        "each kept on one CPU, round robin, which runs faster with more robots than cores)",
    )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command`` (one of ROLE_COMMANDS or a built-in), only that command's
    module is imported (each role's imports cost start-up: 0.1 s for all of them)."""
    ap = argparse.ArgumentParser(
        prog="lcv",
        description=(
            "lcv-swarm: decentralised multi-robot control with v = sum_j (P @ S)_j V_j. "
            "Each role (agent, world, tuner) is a subcommand."
        ),
    )
    ap.add_argument(
        "--task-module",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE, which registers tasks of its own (repeatable; also "
        f"${tasks.MODULES_ENV}, comma-separated)",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("tasks", help="list tasks, or show one's measurements, P and cost")
    p.add_argument("action", nargs="?", choices=["show"], help="show one task")
    p.add_argument("show_id", nargs="?", metavar="TASK")
    p.add_argument("--full", action="store_true", help="with 'show': print the whole controller TOML")
    tasks.add_scenario_arguments(p)
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("run", help="run one episode and write its picture and metrics")
    _add_common_run(p)
    p.add_argument(
        "--engine",
        choices=["batch", "distributed"],
        default="batch",
        help="batch: in-process, vectorised; distributed: one OS process per robot over Zenoh",
    )
    add_pin_argument(p)
    p.set_defaults(func=cmd_run, needs=("viz", "record"))

    p = sub.add_parser("montecarlo", help="score random parameter sets (the paper's histogram)")
    _add_common_run(p, steps=False)
    p.add_argument("--trials", type=int, default=10000, help="random parameter sets (default 10000)")
    p.add_argument("--low", type=float, default=-1.0, help="lower bound of every entry (default -1)")
    p.add_argument("--high", type=float, default=1.0, help="upper bound of every entry (default 1)")
    p.add_argument(
        "--threshold", type=float, help="report the fraction of trials below this cost (default: the preset's cost)"
    )
    p.add_argument("--mark", type=float, help="mark this cost on the histogram (e.g. a tuned result)")
    cluster_arguments(p)
    p.set_defaults(func=cmd_montecarlo, needs=("viz",))

    _register_roles(sub, command)
    return ap


#: The module that adds each role's subcommand (each has ``register(subparsers)``).
ROLE_COMMANDS: dict[str, str] = {
    "agent": "lcv.agent.cli",
    "world": "lcv.world.cli",
    "up": "lcv.deploy.up",
    "params": "lcv.deploy.params",
    "estop": "lcv.deploy.estop",
    "status": "lcv.deploy.status",
    "pki": "lcv.deploy.pki_cli",
    "echo": "lcv.deploy.tools",
    "tune": "lcv.deploy.tune_cli",
    "report": "lcv.deploy.tune_cli",
    "deploy": "lcv.deploy.deploy_cli",
    "record": "lcv.deploy.record",
    "replay": "lcv.deploy.replay",
    "view": "lcv.deploy.view",
    "lab-sim": "lcv.world.lab.cli",
    "experiment": "lcv.tuner.experiments",
}
BUILT_IN = ("tasks", "run", "montecarlo")


def _register_roles(sub, command: str | None) -> None:
    import importlib

    if command in BUILT_IN:
        return
    wanted = [ROLE_COMMANDS[command]] if command in ROLE_COMMANDS else list(dict.fromkeys(ROLE_COMMANDS.values()))
    for module in wanted:
        importlib.import_module(module).register(sub)


def _command_in(argv: list[str]) -> str | None:
    """The subcommand an argument list names (the first argument that is one), or None."""
    return next((a for a in argv if a in ROLE_COMMANDS or a in BUILT_IN), None)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    if args.task_module:
        code = exit_code(lambda a: tasks.load_modules(a.task_module), args)
        if code:
            return code
    if args.command == "tasks":
        if args.action == "show" and not args.show_id:
            parser.error("lcv tasks show: name a task")
        args.show = args.show_id if args.action == "show" else None
    if hasattr(args, "cluster") and (args.cluster or os.environ.get("LCV_CLUSTER")):
        args.func = _on_cluster(args.func)
    return exit_code(args.func, args)


def _on_cluster(func):
    """The command with its batch rows on the Dask cluster it names (--cluster, $LCV_CLUSTER)."""

    def run(args):
        from lcv.world import cluster

        with cluster.use(getattr(args, "cluster", None), getattr(args, "cluster_identity", None)):
            return func(args)

    return run


if __name__ == "__main__":
    sys.exit(main())

"""``lcv agent``: run one robot as its own process."""

from __future__ import annotations

import argparse

from lcv import tasks
from lcv.errors import exit_code
from lcv.keys import check_name
from transport import Bus, StopFlag, add_zenoh_arguments, options_from_args, setup_logging

from .node import Agent, AgentOptions
from .params import SafetyLimits


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--swarm", required=True, help="swarm name (keys live under lcv/<swarm>/)")
    p.add_argument("--id", required=True, dest="rid", help="this robot's id (letters, digits, _ -)")
    p.add_argument("--task", required=True, help="task name or id (see 'lcv tasks')")
    tasks.add_scenario_arguments(p)
    p.add_argument("--params", metavar="FILE.toml", help="params file over the task's preset")
    p.add_argument("--stale", type=float, default=0.5, metavar="S",
                   help="own pose / neighbour age beyond which they are not used (default 0.5 s)")
    p.add_argument("--rate", type=float, metavar="HZ", help="real-time control rate (default: the world's)")
    p.add_argument("--max-abs-param", type=float, default=1000.0,
                   help="reject parameter updates with any |P| above this (default 1000)")
    p.add_argument("--max-speed", type=float, metavar="M/S",
                   help="reject controllers faster than this robot can go")
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true")
    add_zenoh_arguments(p, mode="client")


def run(args) -> int:
    check_name(args.swarm, "swarm")
    check_name(args.rid, "robot id")
    task = tasks.task_from_args(args)
    controller = tasks.load_task_controller(task, args.params)
    setup_logging(f"agent[{args.rid}]", args.verbose)
    stop = StopFlag().install()
    options = AgentOptions(stale_s=args.stale, rate_hz=args.rate, parent_pid=args.parent_pid,
                           limits=SafetyLimits(max_abs_P=args.max_abs_param, max_speed_mps=args.max_speed))
    with Bus(options_from_args(args)) as bus:
        agent = Agent(bus, args.swarm, args.rid, task, controller, options)
        agent.start()
        return agent.run(stop)


def register(sub) -> None:
    p = sub.add_parser("agent", help="run one robot (its own process, its own Zenoh session)")
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    """``python -m agent``: the same as ``lcv agent``."""
    p = argparse.ArgumentParser(prog="python -m agent", description="lcv-swarm agent process")
    add_arguments(p)
    return exit_code(run, p.parse_args(argv))

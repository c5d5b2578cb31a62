"""``lcv agent``: run one robot as its own process."""

from __future__ import annotations

import argparse
import logging
import math
import os
import time

from lcv import tasks
from lcv.cliargs import HelpFormatter, exit_code
from lcv.errors import TransportError, UserError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, StopFlag, add_zenoh_arguments, options_from_args, setup_logging
from lcv.transport.pki import robot_identity

from .node import Agent, AgentOptions, VelocityOutput, WireOutput
from .params import SafetyLimits

log = logging.getLogger("lcv.agent")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--swarm", required=True, help="swarm name (keys live under lcv/<swarm>/)")
    p.add_argument("--id", required=True, dest="rid", help="this robot's id (letters, digits, _ -)")
    p.add_argument("--task", required=True, help="task name or id (see 'lcv tasks')")
    tasks.add_scenario_arguments(p)
    p.add_argument("--params", metavar="FILE.toml", help="params file over the task's preset")
    p.add_argument(
        "--stale",
        type=float,
        default=0.5,
        metavar="S",
        help="own pose / neighbour age beyond which they are not used (default 0.5 s)",
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="real-time control rate (default: the world's)")
    p.add_argument(
        "--max-abs-param",
        type=float,
        default=1000.0,
        help="reject parameter updates with any |P| above this (default 1000)",
    )
    s = p.add_argument_group("safety envelope (no message can raise these)")
    s.add_argument(
        "--max-speed",
        type=float,
        metavar="M/S",
        help="this robot's top speed (default: the task's); commands are limited to it and "
        "controllers faster than it are refused",
    )
    s.add_argument("--max-accel", type=float, metavar="M/S2", help="acceleration limit (default: none)")
    s.add_argument(
        "--geofence",
        type=float,
        metavar="M",
        help="stop at the edge of the square [-M, M]^2 (default: the task's arena when the "
        "scenario sets geofence=true, else none)",
    )
    p.add_argument(
        "--inventory",
        metavar="LAB.toml",
        help="a lab inventory: this robot's driver, top speed and the arena's geofence come "
        "from its entry (flags given here win)",
    )
    p.add_argument(
        "--wait-for-world",
        type=float,
        default=0.0,
        metavar="S",
        help="keep trying to reach the world for S seconds (inf: until stopped; default: fail at once)",
    )
    p.add_argument(
        "--cpu",
        type=int,
        metavar="K",
        help="run on CPU K only (a simulation with more robots than cores: each agent stays on "
        "one core with its zenoh threads; default: wherever the system puts it)",
    )
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true")
    add_zenoh_arguments(p, mode="client")


def pin_to_cpu(cpu: int) -> None:
    """Run this process, and every thread it starts from now on, on CPU ``cpu`` only."""
    if not hasattr(os, "sched_setaffinity"):
        raise UserError(f"--cpu {cpu}: this system cannot keep a process on one CPU")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise UserError(f"--cpu {cpu}: this process may run on CPUs {', '.join(map(str, allowed))} only")
    os.sched_setaffinity(0, {cpu})


def run(args) -> int:
    check_name(args.swarm, "swarm")
    check_name(args.rid, "robot id")
    if args.cpu is not None:  # before the session starts zenoh's threads, so that they inherit it
        pin_to_cpu(args.cpu)
    lab = None
    if args.inventory:  # a lab robot: its inventory and driver (an agent of a simulation needs neither)
        from lcv import inventory

        lab = inventory.load(args.inventory)
    robot = lab.robot(args.rid) if lab else None
    task = tasks.task_from_args(args, defaults=lab.scenario if lab else None, defaults_from=lab.source if lab else "")
    controller = tasks.load_task_controller(task, args.params)
    max_speed = args.max_speed if args.max_speed is not None else (robot.max_speed_mps if robot else None)
    geofence = args.geofence if args.geofence is not None else (lab.geofence_m if lab else None)
    setup_logging(f"agent[{args.rid}]", args.verbose)
    stop = StopFlag().install()
    options = AgentOptions(
        stale_s=args.stale,
        rate_hz=args.rate,
        parent_pid=args.parent_pid,
        limits=SafetyLimits(max_abs_P=args.max_abs_param, max_speed_mps=max_speed),
        max_accel_mps2=args.max_accel,
        geofence_m=geofence,
    )
    zenoh_options = options_from_args(args, require_trust=True)
    if zenoh_options.identity is not None and zenoh_options.identity.name != robot_identity(args.rid):
        raise UserError(f"--identity {args.identity}: is {zenoh_options.identity.name}, not {robot_identity(args.rid)}")
    bus = connect(zenoh_options, args.wait_for_world, stop)
    if bus is None:
        return 0  # stopped while waiting
    with bus:
        outputs: list[VelocityOutput] = [WireOutput(bus, Keys(args.swarm), args.rid)]
        if robot is not None:
            from .drivers import make_driver

            driver = make_driver(args.rid, robot.driver, args.stale)
            if driver is not None:
                outputs.append(driver)
        agent = Agent(bus, args.swarm, args.rid, task, controller, options, outputs=outputs)
        try:
            agent.start()
            return agent.run(stop)
        finally:
            agent.close_outputs()  # again if run() did: closing twice is harmless


def connect(options, wait_s: float, stop: StopFlag) -> Bus | None:
    """The session with the world, retried every second for up to wait_s (a deployed robot may
    start before the base station's world); None if stopped meanwhile."""
    deadline = time.monotonic() + wait_s
    said = False
    while True:
        try:
            return Bus(options)
        except TransportError as e:
            if time.monotonic() >= deadline:
                raise
            if not said:
                log.warning("%s; retrying every second%s", e, "" if math.isinf(wait_s) else f" for {wait_s:g} s")
                said = True
            if stop.wait(1.0):
                return None


def register(sub) -> None:
    p = sub.add_parser("agent", help="run one robot (its own process, its own Zenoh session)")
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    """``python -m lcv.agent``: the same as ``lcv agent``."""
    p = argparse.ArgumentParser(
        prog="python -m lcv.agent", description="lcv-swarm agent process", formatter_class=HelpFormatter
    )
    add_arguments(p)
    return exit_code(run, p.parse_args(argv))

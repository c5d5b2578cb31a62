"""``lcv lab-sim``: run the lab in a box for an inventory (robots' ROS 2 sides, simulated bases,
an OptiTrack-like NatNet stream). ``lcv up --inventory LAB.toml --lab-sim`` starts it for you."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from lcv import inventory
from lcv.cliargs import exit_code
from lcv.transport import StopFlag, setup_logging, watch_parent

log = logging.getLogger("lcv.lab")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--inventory", required=True, metavar="LAB.toml", help="the lab inventory to play")
    p.add_argument("--out", metavar="DIR", help="write lab.json and lab-commands.jsonl here")
    p.add_argument("--ready", metavar="FILE", help="write this file (JSON: ports) once serving")
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true")


def run(args) -> int:
    from .sim import LabSim

    inv = inventory.load(args.inventory)
    setup_logging("lab", args.verbose)
    stop = StopFlag().install()
    watch_parent(args.parent_pid, stop, "lab", log)
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    lab = LabSim(inv, out)
    try:
        lab.run(stop, Path(args.ready) if args.ready else None)
    finally:
        lab.close()
    return 0


def register(sub) -> None:
    p = sub.add_parser("lab-sim", help="play a lab inventory's robots and motion capture (lab in a box)")
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lcv.world.lab", description="lcv-swarm lab in a box")
    add_arguments(p)
    return exit_code(run, p.parse_args(argv))

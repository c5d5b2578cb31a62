"""``python -m lcv.agent.probe --inventory LAB.json --id R``: is this robot's driver reachable from
here? One line (``lcv deploy check`` runs it on the robot computer)."""

from __future__ import annotations

import argparse
import sys

from lcv import inventory
from lcv.errors import LcvError


def probe(inv: inventory.Inventory, rid: str) -> str:
    spec = inv.robot(rid).driver
    if spec.kind == "none":
        return "driver none (the wire only)"
    if spec.kind == "crazyflie":
        return f"driver crazyflie {spec.uri}: not probed (opening the radio link would take the drone)"
    from .drivers import Ros2Twist

    try:
        driver = Ros2Twist(rid, spec, stale_s=0.5)
    except LcvError as e:
        return f"driver ros2: not reachable: {e}"
    try:
        ep = driver.discover(timeout_s=2.0)
    except LcvError as e:
        return f"driver ros2: not reachable: {e}"
    finally:
        driver.disconnect()
    if ep is None:
        return f"driver ros2: not reachable: no subscriber on {spec.topic} via {spec.router}"
    return f"driver ros2: reachable: {spec.topic} via {spec.router} ({ep.dds_type}, {ep.type_hash[:19]})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lcv.agent.probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--inventory", required=True)
    p.add_argument("--id", required=True, dest="rid")
    args = p.parse_args(argv)
    try:
        line = probe(inventory.load(args.inventory), args.rid)
    except LcvError as e:
        line = f"not reachable: {e}"
    print(line)
    return 0 if "not reachable" not in line else 1


if __name__ == "__main__":
    sys.exit(main())

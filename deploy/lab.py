"""A lab run from an inventory (``lcv up TASK --inventory LAB.toml [--lab-sim]``): the resolved
inventory its processes read, the lab in a box beside them, and the verdict at the end.

The verdict is what a person checks after a hardware swap: did every robot reach its goal (within
the task's tolerance), how close did they come (against two radii), how long did it take (against
the batch engine's episode of the same task and controller), and every safety intervention: the
robots' envelopes, the world's clamps and refusals, poses the mocap could not vouch for, losses,
and what the robots' drivers sent (from the lab in a box).
"""

from __future__ import annotations

import json
import socket
import sys
from dataclasses import replace
from pathlib import Path

from lcv.controller import Controller
from lcv.errors import ConfigError
from lcv.inventory import Inventory
from lcv.tasks.base import Task

TIME_MARGIN = 0.2  # a real-time swap within 20 % of the batch engine's time is "as simulated"


def check_inventory(inv: Inventory, task: Task) -> None:
    from lcv import tasks

    if tasks.definition(inv.task).id != task.id:
        raise ConfigError(f"{inv.source}: is the inventory of task {inv.task}, not {task.id}")
    if len(inv.robots) != task.n_robots:
        raise ConfigError(
            f"{inv.source}: names {len(inv.robots)} robots; the scenario has robots = "
            f"{task.n_robots} (set scenario.robots in the inventory)"
        )


#: a driver kind -> the extra its agent needs
DRIVER_EXTRAS = {"ros2": "ros2", "rclpy": "ros2", "crazyflie": "crazyflie"}


def inventory_needs(inv: Inventory, deployed: bool) -> tuple[str, ...]:
    """The extras a lab run of ``inv`` needs on this computer: the motion capture client (the lab in
    a box's stand-in speaks to it too) or, for ROS 2 poses, rclpy; and the drivers of agents that
    run here (not deployed)."""
    drivers = (
        () if deployed else tuple(DRIVER_EXTRAS[r.driver.kind] for r in inv.robots if r.driver.kind in DRIVER_EXTRAS)
    )
    return tuple(dict.fromkeys(("ros2" if inv.mocap.ros else "mocap", *drivers)))


def resolve(inv: Inventory, lab_sim: bool, deployed: bool = False) -> Inventory:
    """The inventory a run's processes read. For a lab in a box the mocap is this machine's (an
    OptiTrack stand-in on loopback), and so are the robots' ROS routers: with the agents here too,
    each on a free loopback port (they would all want 7447) and the NatNet server on a free one;
    with the agents deployed to the robot computers, on this machine's ``world.address`` at fixed
    ports (7450, 7451, ...; NatNet 1510), so the copy the robots hold stays right between runs.
    DDS robots (rclpy) and ROS 2 poses of a rehearsal with the agents here stay on this machine
    (discovery range localhost), unless the inventory sets a range itself."""
    if not lab_sim:
        return inv
    out = inv
    for i, r in enumerate(inv.robots):
        if r.driver.kind == "ros2":
            where = f"{inv.world_address}:{7450 + i}" if deployed else f"127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
            out = out.with_robot(r.id, driver=replace(r.driver, router=f"tcp/{where}"))
        elif r.driver.kind == "rclpy" and not deployed and not r.driver.discovery:
            # a rehearsal must never reach a real robot on the lab's network with the same topic
            out = out.with_robot(r.id, driver=replace(r.driver, discovery="localhost"))
    if inv.mocap.ros:  # the lab in a box publishes the poses on ROS 2 itself
        return replace(
            out, mocap=replace(inv.mocap, discovery=inv.mocap.discovery or ("" if deployed else "localhost"))
        )
    natnet = "1510" if deployed else str(_free_port(socket.SOCK_DGRAM))
    settings = {**inv.mocap.settings, "port_command": natnet}
    return replace(out, mocap=replace(inv.mocap, system="optitrack", hostname="127.0.0.1", settings=settings))


def world_endpoint(inv: Inventory, deployed: bool) -> str:
    """Where a world on this machine listens for the inventory's run: its port, on loopback (the
    launcher's throwaway certificates name this machine only), or on ``world.address`` for
    agents deployed to the robot computers (the lab's certificates name it)."""
    return f"tcp/{inv.world_address if deployed else '127.0.0.1'}:{inv.world_port}"


def write_resolved(inv: Inventory, out: Path) -> Path:
    path = out / "inventory.json"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(inv.to_json())
    return path


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def reference(task: Task, controller: Controller) -> dict:
    """The batch engine's episode of the same task (synchronous order: every robot acts on the
    same snapshot, as in real time)."""
    from lcv.tuner.episodes import batch_episode

    res = batch_episode(task, controller, order="synchronous")
    return task.metrics(res.trajectory)


def verdict(task: Task, inv: Inventory, data: dict, batch: dict, lab: dict | None) -> tuple[bool, list[str]]:
    """(the run did what the simulation said, the lines to print)."""
    m = data.get("metrics", {})
    radii = [r.radius_m if r.radius_m is not None else task.robot_radius_m for r in inv.robots]
    touch = sorted(radii)[-1] + sorted(radii)[-2] if len(radii) > 1 else 0.0
    err, tol = m.get("final_goal_error_max_m"), task.goal_tolerance_m
    swapped = err is not None and tol is not None and err <= tol
    sep = m.get("min_separation_m")
    clear = sep is None or sep >= touch
    t_run, t_ref = m.get("time_to_complete_s"), batch.get("time_to_complete_s")
    stopped = estop_time(data.get("estops", []), t_run)
    t_moving = None if t_run is None else t_run - stopped
    in_time = t_moving is not None and t_ref is not None and abs(t_moving - t_ref) <= TIME_MARGIN * t_ref
    done = f"done at {_s(t_run)}" + (f", {stopped:.1f} s of it under e-stop: {_s(t_moving)} moving" if stopped else "")
    lines = [
        f"  {'SWAPPED' if swapped else 'NOT SWAPPED'}: worst final distance to goal {_m(err)} (tolerance {_m(tol)})",
        f"  {'clear' if clear else 'TOUCHED'}: minimum separation {_m(sep)} (two radii {touch:.3f} m)",
        f"  {'in time' if in_time else 'OFF TIME'}: {done}; the batch engine's episode at "
        f"{_s(t_ref)} ({'within' if in_time else 'beyond'} {TIME_MARGIN:.0%})",
    ]
    interventions = _interventions(data, lab)
    lines += ["  safety: " + (", ".join(interventions) if interventions else "no intervention")]
    return swapped and clear and in_time, lines


def estop_time(estops: list[dict], until_s: float | None) -> float:
    """Seconds of run time under e-stop before ``until_s`` (None: the whole run)."""
    total = 0.0
    for e in estops:
        end = e["engaged_at_s"] + e["held_s"]
        total += max(0.0, min(end, until_s if until_s is not None else end) - e["engaged_at_s"])
    return round(total, 3)


def _interventions(data: dict, lab: dict | None) -> list[str]:
    out = [
        f"e-stop at {e['engaged_at_s']:.1f} s for {e['held_s']:.1f} s ({e['reason']})"
        + ("" if e.get("released_at_s") is not None else ", never released")
        for e in data.get("estops", [])
    ]
    for rid, reasons in sorted(data.get("safety_interventions", {}).items()):
        out += [f"{rid} {reason} x{n}" for reason, n in sorted(reasons.items())]
    for key, what in (("speed_clamped_ticks", "clamped by the world"), ("stale_ticks", "held at zero (stale)")):
        out += [f"{rid} {what} x{n}" for rid, n in sorted(data.get(key, {}).items()) if n]
    for rid, reasons in sorted(data.get("pose_rejected", {}).items()):
        out += [f"{rid} pose {reason} x{n}" for reason, n in sorted(reasons.items())]
    out += [f"{key} refused x{n}" for key, n in sorted(data.get("rejected_commands", {}).items())]
    out += [f"{rid} LOST x{len(v)}" for rid, v in sorted(data.get("robots_lost", {}).items())]
    for rid, r in sorted(((lab or {}).get("robots") or {}).items()):
        out += [f"{rid} driver sample dropped ({reason}) x{n}" for reason, n in sorted(r["rejected"].items())]
    return out


def read_lab(out: Path) -> dict | None:
    path = out / "lab.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        print(f"warning: {path}: unreadable ({e})", file=sys.stderr)
        return None


def _m(v) -> str:
    return "n/a" if v is None else f"{v:.3f} m"


def _s(v) -> str:
    return "never" if v is None else f"{v:.1f} s"

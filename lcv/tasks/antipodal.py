"""Collision avoidance: robots swap to the antipodal points (paper Sec. V-D), and the paper's
two-robot hardware run as the scenario ``antipodal-lab``.

N robots start on a circle of radius ``start_radius_m`` in pairs of opposite points (pair k at
the angle pi - k pi / ceil(N/2), so N = 4 is the paper's (-10, 0), (10, 0), (0, 10), (0, -10));
each goal is the point opposite its start at radius ``goal_radius_m``. A robot within
``goal_tolerance_m`` of its goal stops. Cost per tick (no dt factor, read after the moves):
``sum_i [|goal_i - x_i| > tol] + 20 / d_nn,i^2`` with d_nn over sensed robots (1e5 if none).
"""

from __future__ import annotations

import math

from ..lazy import np
from ..measures import Sensing, norm
from ..scenario import Param, Scenario, derived
from .base import (
    Task,
    TaskDef,
    Trajectory,
    common_fields,
    common_params,
    min_separation,
    nearest_sensed,
    preset,
    scenario_preset,
)

PROXIMITY_WEIGHT = 20.0
NO_NEIGHBOUR_M = 1e5


def circle_starts(n: int, radius_m: float) -> list[tuple[float, float]]:
    """n starts (x, y) [m] in pairs of opposite points on a circle; exact zeros where the paper has
    them (cos and sin of multiples of pi/2 are snapped, and no zero is negative)."""
    pairs = math.ceil(n / 2)
    out = []
    for k in range(pairs):
        th = math.pi - k * math.pi / pairs
        x, y = (0.0 if abs(c) < 1e-12 else c for c in (math.cos(th), math.sin(th)))
        out += [(radius_m * x + 0.0, radius_m * y + 0.0), (-radius_m * x + 0.0, -radius_m * y + 0.0)]
    return out[:n]


def spawn(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Fixed starts on the circle, at rest (the rng is unused)."""
    starts = np.array(circle_starts(task.n_robots, float(task.scenario["start_radius_m"]))).reshape(-1, 2)
    return starts, np.zeros_like(starts)


def cost(task: Task, pos: np.ndarray, env) -> dict[str, np.ndarray]:
    """Per-tick cost terms (L,): robots not yet at their goal, and the proximity penalty."""
    away = norm(task.goals - pos) > task.goal_tolerance_m
    d_nn = nearest_sensed(pos, task.sensing.range_m, NO_NEIGHBOUR_M)
    return {"not_at_goal": away.sum(axis=-1).astype(float), "proximity": (PROXIMITY_WEIGHT / d_nn**2).sum(axis=-1)}


def metrics(traj: Trajectory) -> dict:
    """Time until every robot is at its goal (None if never), the minimum separation and, for
    robots with a radius, whether any two ever touched (closer than two radii)."""
    task = traj.task
    at_goal = (norm(task.goals - traj.pos) <= task.goal_tolerance_m).all(axis=-1)
    done = np.flatnonzero(at_goal)
    sep = min_separation(traj.pos)
    out = {
        "completed": bool(len(done)),
        "ticks_to_complete": int(done[0]) if len(done) else None,
        "time_to_complete_s": float(done[0] * task.dt_s) if len(done) else None,
        "min_separation_m": sep,
        "final_goal_error_max_m": float(norm(task.goals - traj.pos[-1]).max()),
    }
    if task.robot_radius_m > 0:
        out["touched"] = bool(sep < 2 * task.robot_radius_m)
    return out


def antipodal_params(
    robots: int,
    dt_s: float,
    steps: int,
    max_speed_mps: float,
    sensing_m: float,
    start_radius_m: float,
    goal_tolerance_m: float,
    robot_radius_m: float,
    goal_radius_m: float | None = None,
    geofence: bool = False,
) -> tuple[Param, ...]:
    """The antipodal swap's parameters; the arena is 1.2 x the start circle unless set."""
    own = (
        Param(
            "start_radius_m", float, start_radius_m, "robots start on a circle of this radius [m]", above=0.0, high=1e5
        ),
        Param(
            "goal_radius_m",
            float,
            derived("start_radius_m", lambda v: v["start_radius_m"]) if goal_radius_m is None else goal_radius_m,
            "each goal lies opposite its start at this radius [m]",
            low=0.0,
            high=1e5,
        ),
        Param(
            "goal_tolerance_m", float, goal_tolerance_m, "a robot this close to its goal stops [m]", above=0.0, high=1e5
        ),
        Param(
            "leg",
            str,
            "out",
            "out: to the antipodal goals; back: every goal is its robot's start (how a lab tune "
            "brings the robots home between episodes)",
            choices=("out", "back"),
        ),
    )
    return common_params(
        robots,
        dt_s,
        steps,
        max_speed_mps,
        sensing_m,
        own=own,
        arena_m=derived("1.2 x start_radius_m", lambda v: 1.2 * float(v["start_radius_m"])),
        robot_radius_m=robot_radius_m,
        geofence=geofence,
    )


def build(defn: TaskDef, s: Scenario, preset_file: str = "antipodal.toml") -> Task:
    starts = circle_starts(int(s["robots"]), float(s["start_radius_m"]))
    f = float(s["goal_radius_m"]) / float(s["start_radius_m"])
    goals = tuple(starts) if s["leg"] == "back" else tuple((-x * f + 0.0, -y * f + 0.0) for x, y in starts)
    tol = float(s["goal_tolerance_m"])
    return Task(
        **common_fields(defn, s),
        sensing=Sensing(range_m=float(s["sensing_m"])),
        preset=scenario_preset(preset(__file__, preset_file), s),
        spawn_rule=spawn,
        metrics=metrics,
        goal_points=goals,
        goal_tolerance_m=tol,
        cost=cost,
        cost_note=f"sum over {s['steps']} ticks of robots farther than {tol:g} m from their goal "
        f"+ 20/d_nn^2 (no dt factor)",
        fixed_spawn=True,
    )


def build_lab(defn: TaskDef, s: Scenario) -> Task:
    return build(defn, s, "antipodal-lab.toml")


TASK = TaskDef(
    id="antipodal-v0",
    summary="robots on a circle swap to the antipodal points, avoiding each other (tuned by Bayesian optimization)",
    params=antipodal_params(
        robots=4,
        dt_s=0.1,
        steps=100,
        max_speed_mps=5.0,
        sensing_m=16.0,
        start_radius_m=10.0,
        goal_tolerance_m=0.25,
        robot_radius_m=0.0,
    ),
    build=build,
)

#: The paper's real-robot run (EXPERIMENTS.md): 2 omni-wheel robots, Vicon; starts (-1, 0), (1, 0),
#: goals (0.5, 0), (-0.5, 0); the hand-tuned P x 0.2 with the proximity scalar 0.5 / d^2.
LAB = TaskDef(
    id="antipodal-lab-v0",
    summary="the paper's hardware run: 2 robots swap sides at 0.1 m/s (radius 0.08 m)",
    params=antipodal_params(
        robots=2,
        dt_s=0.1,
        steps=300,
        max_speed_mps=0.1,
        sensing_m=0.25,
        start_radius_m=1.0,
        goal_radius_m=0.5,
        goal_tolerance_m=0.05,
        robot_radius_m=0.08,
        geofence=True,
    ),
    build=build_lab,
)

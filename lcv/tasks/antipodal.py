"""Collision avoidance: four robots swap to the antipodal points (paper Sec. V-D).

Starts (-10, 0), (10, 0), (0, 10), (0, -10); each goal is the opposite point. A robot within
0.25 m of its goal stops. Cost per tick (no dt factor, read after the moves):
``sum_i [|goal_i - x_i| > 0.25] + 20 / d_nn,i^2`` with d_nn over sensed robots (1e5 if none).
"""

from __future__ import annotations

import numpy as np

from ..measures import Sensing, norm
from .base import Task, Trajectory, min_separation, nearest_sensed, preset

STARTS = np.array([[-10.0, 0.0], [10.0, 0.0], [0.0, 10.0], [0.0, -10.0]])
GOAL_TOLERANCE_M = 0.25
PROXIMITY_WEIGHT = 20.0
NO_NEIGHBOUR_M = 1e5


def spawn(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Fixed antipodal starts, at rest (the rng is unused)."""
    return STARTS.copy(), np.zeros_like(STARTS)


def cost(task: Task, pos: np.ndarray, counters) -> dict[str, np.ndarray]:
    """Per-tick cost terms (L,): robots not yet at their goal, and the proximity penalty."""
    away = norm(task.goals - pos) > GOAL_TOLERANCE_M
    d_nn = nearest_sensed(pos, task.sensing.range_m, NO_NEIGHBOUR_M)
    return {"not_at_goal": away.sum(axis=-1).astype(float),
            "proximity": (PROXIMITY_WEIGHT / d_nn**2).sum(axis=-1)}


def metrics(traj: Trajectory) -> dict:
    """Time until every robot is at its goal (None if never), and the minimum separation."""
    at_goal = (norm(traj.task.goals - traj.pos) <= GOAL_TOLERANCE_M).all(axis=-1)
    done = np.flatnonzero(at_goal)
    return {
        "completed": bool(len(done)),
        "ticks_to_complete": int(done[0]) if len(done) else None,
        "time_to_complete_s": float(done[0] * traj.task.dt_s) if len(done) else None,
        "min_separation_m": min_separation(traj.pos),
        "final_goal_error_max_m": float(norm(traj.task.goals - traj.pos[-1]).max()),
    }


TASK = Task(
    id="antipodal-v0",
    summary="4-robot antipodal swap with collision avoidance (tuned by Bayesian optimization)",
    n_robots=4, dt_s=0.1, steps=100,
    sensing=Sensing(range_m=16.0),
    preset=preset(__file__, "antipodal.toml"),
    spawn=spawn, metrics=metrics, arena_m=12.0,
    goals=-STARTS, goal_tolerance_m=GOAL_TOLERANCE_M,
    cost=cost, cost_note="sum over 100 ticks of robots not at goal + 20/d_nn^2 (no dt factor)",
    fixed_spawn=True,
)

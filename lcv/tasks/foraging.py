"""Searching / foraging (paper Sec. V-E): 5 searchers keep 36 search points visited.

Each point's counter starts at 200, rises by 1 per tick up to 200, and is reset to 1 when a
searcher comes closer than 2 m. Cost = sum over ticks of the sum of all counters (summed capped
idleness), read after the tick's update.
"""

from __future__ import annotations

import numpy as np

from ..measures import Sensing, norm
from .base import SearchPoints, Task, Trajectory, integer_spawn, min_separation, preset

N_ROBOTS = 5
_AXIS = np.array([-12.5, -7.5, -2.5, 2.5, 7.5, 12.5])
POINTS = np.stack(np.meshgrid(_AXIS, _AXIS, indexing="ij"), axis=-1).reshape(-1, 2)


def spawn(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Distinct integer points of [-10, 10]^2, at rest."""
    return integer_spawn(rng, N_ROBOTS, 10), np.zeros((N_ROBOTS, 2))


def cost(task: Task, pos: np.ndarray, counters: np.ndarray) -> dict[str, np.ndarray]:
    """Per-tick cost (L,): the sum of all counters."""
    return {"idleness": counters.sum(axis=-1)}


def metrics(traj: Trajectory) -> dict:
    """Fraction of points visited at least once, mean idleness (mean counter over ticks and
    points), final mean counter, minimum separation."""
    search = traj.task.search
    d = norm(traj.pos[1:, None, :, :] - search.points[None, :, None, :])  # (T, M, N)
    visited = (d < search.visit_radius_m).any(axis=(0, 2))
    return {
        "visited_fraction": float(visited.mean()),
        "mean_idleness": float(traj.counters[1:].mean()),
        "final_mean_counter": float(traj.counters[-1].mean()),
        "min_separation_m": min_separation(traj.pos),
    }


TASK = Task(
    id="foraging-v0",
    summary="5 searchers patrol 36 search points, minimising summed idleness",
    n_robots=N_ROBOTS, dt_s=0.05, steps=300,
    sensing=Sensing(range_m=8.0),
    preset=preset(__file__, "foraging.toml"),
    spawn=spawn, metrics=metrics, arena_m=16.0,
    search=SearchPoints(points=POINTS),
    cost=cost, cost_note="sum over 300 ticks of all 36 counters (capped idleness)",
)

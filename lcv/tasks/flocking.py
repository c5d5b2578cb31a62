"""Flocking (paper Sec. V-A): 40 robots align headings and stay together; hand-tuned, no cost."""

from __future__ import annotations

import numpy as np

from ..measures import Sensing, norm, unit
from .base import Task, Trajectory, components, integer_spawn, min_separation, pairwise, preset

N_ROBOTS = 40
SPAWN_HALF_WIDTH_M = 30
INITIAL_SPEED_BOX_MPS = 10.0


def spawn(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Distinct integer points of [-30, 30]^2; velocities uniform in [-10, 10]^2 [m/s]."""
    pos = integer_spawn(rng, N_ROBOTS, SPAWN_HALF_WIDTH_M)
    return pos, rng.uniform(-INITIAL_SPEED_BOX_MPS, INITIAL_SPEED_BOX_MPS, size=(N_ROBOTS, 2))


def polarization(vel: np.ndarray) -> float:
    """|mean of unit headings| of velocities (N, 2): 1 = all aligned, ~0 = disordered."""
    return float(norm(unit(vel).mean(axis=0)))


def local_polarization(pos: np.ndarray, vel: np.ndarray, range_m: float) -> float:
    """Mean over robots of the polarization of each robot with its sensed neighbours."""
    u = unit(vel)
    near = (pairwise(pos) < range_m) | np.eye(len(pos), dtype=bool)
    return float(norm(near @ u / near.sum(axis=1, keepdims=True)).mean())


def metrics(traj: Trajectory) -> dict:
    """Final polarization (global, and local among sensed neighbours), nearest-neighbour distance
    statistics, connected components at the sensing range; minimum separation over the run."""
    final = traj.pos[-1]
    nn = pairwise(final).min(axis=-1)
    tail = traj.vel[-max(1, traj.steps // 10):]
    return {
        "polarization": polarization(traj.vel[-1]),
        "polarization_last10pct_mean": float(np.mean([polarization(v) for v in tail])),
        "local_polarization": local_polarization(final, traj.vel[-1], traj.task.sensing.range_m),
        "nn_distance_mean_m": float(nn.mean()),
        "nn_distance_min_m": float(nn.min()),
        "nn_distance_max_m": float(nn.max()),
        "components_at_sensing_range": components(final, traj.task.sensing.range_m),
        "min_separation_m": min_separation(traj.pos),
    }


TASK = Task(
    id="flocking-v0",
    summary="40 robots flock: align headings, keep together, stay near the origin (hand-tuned)",
    n_robots=N_ROBOTS, dt_s=0.05, steps=1500,
    sensing=Sensing(range_m=4.0),
    preset=preset(__file__, "flocking.toml"),
    spawn=spawn, metrics=metrics, arena_m=55.0,
)

"""Flocking (paper Sec. V-A): robots align headings and stay together; hand-tuned, no cost.

The paper's 40 robots spawn in [-30, 30]^2; for other robot counts the spawn half-width grows with
sqrt(robots / 40), keeping the paper's density (set ``spawn_m`` to choose it).
"""

from __future__ import annotations

from ..lazy import np
from ..measures import Sensing, norm, unit
from ..scenario import Param, Scenario, derived, scaled_half_width
from .base import (
    Task,
    TaskDef,
    Trajectory,
    check_spawn_room,
    common_fields,
    common_params,
    components,
    min_separation,
    pairwise,
    preset,
    scenario_preset,
    spawn_params,
    square_spawn,
)


def spawn(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start points by the spawn rule; velocities uniform in [-v0, v0]^2 [m/s]."""
    pos = square_spawn(task, rng)
    v0 = float(task.scenario["initial_speed_mps"])
    return pos, rng.uniform(-v0, v0, size=(task.n_robots, 2))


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
    nn = pairwise(final).min(axis=-1) if len(final) > 1 else np.array([np.inf])
    tail = traj.vel[-max(1, traj.steps // 10) :]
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


def build(defn: TaskDef, s: Scenario) -> Task:
    check_spawn_room(s, defn.id)
    return Task(
        **common_fields(defn, s),
        sensing=Sensing(range_m=float(s["sensing_m"])),
        preset=scenario_preset(preset(__file__, "flocking.toml"), s),
        spawn_rule=spawn,
        metrics=metrics,
    )


TASK = TaskDef(
    id="flocking-v0",
    summary="robots flock: align headings, keep together, stay near the origin (hand-tuned)",
    params=common_params(
        40,
        0.05,
        1500,
        10.0,
        4.0,
        arena_m=derived("55 m x spawn_m / 30", lambda v: 55.0 * int(v["spawn_m"]) / 30.0),
        own=spawn_params(scaled_half_width(30, 40))
        + (
            Param("initial_speed_mps", float, 10.0, "initial velocities uniform in [-v, v]^2 [m/s]", low=0.0, high=1e3),
        ),
    ),
    build=build,
)

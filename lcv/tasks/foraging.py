"""Searching / foraging (paper Sec. V-E): searchers keep a grid of search points visited.

Each point's counter starts at 200, rises by 1 per tick up to 200, and is reset to 1 when a
searcher comes closer than 2 m. Cost = sum over ticks of the sum of all counters (summed capped
idleness), read after the tick's update. The paper's 5 searchers and 6 x 6 points 5 m apart;
the spawn area ([-10, 10]^2) does not grow with the robot count: the points fix the arena.
"""

from __future__ import annotations

from ..lazy import np
from ..measures import Sensing, norm
from ..scenario import Param, Scenario, derived
from .base import (
    SearchPoints,
    Task,
    TaskDef,
    Trajectory,
    check_spawn_room,
    common_fields,
    common_params,
    min_separation,
    preset,
    scenario_preset,
    spawn_params,
    square_spawn,
)


def grid_points(per_side: int, spacing_m: float) -> tuple[tuple[float, float], ...]:
    """per_side^2 points (x, y) of a square grid centred on the origin [m], x-major (6 x 5 m: the
    paper's x, y in {-12.5, -7.5, ..., 12.5})."""
    axis = [(i - (per_side - 1) / 2.0) * spacing_m for i in range(per_side)]
    return tuple((x, y) for x in axis for y in axis)


def spawn(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start points by the spawn rule, at rest."""
    return square_spawn(task, rng), np.zeros((task.n_robots, 2))


def cost(task: Task, pos: np.ndarray, env) -> dict[str, np.ndarray]:
    """Per-tick cost (L,): the sum of all counters."""
    return {"idleness": env["counters"].sum(axis=-1)}


def metrics(traj: Trajectory) -> dict:
    """Fraction of points visited at least once, mean idleness (mean counter over ticks and
    points), final mean counter, minimum separation."""
    search = traj.task.environment
    assert isinstance(search, SearchPoints)  # the task's own environment
    counters = traj.env["counters"]
    d = norm(traj.pos[1:, None, :, :] - search.points_array[None, :, None, :])  # (T, M, N)
    visited = (d < search.visit_radius_m).any(axis=(0, 2))
    return {
        "visited_fraction": float(visited.mean()),
        "mean_idleness": float(counters[1:].mean()),
        "final_mean_counter": float(counters[-1].mean()),
        "min_separation_m": min_separation(traj.pos),
    }


def build(defn: TaskDef, s: Scenario) -> Task:
    check_spawn_room(s, defn.id)
    points = grid_points(int(s["points_per_side"]), float(s["point_spacing_m"]))
    cap = float(s["counter_cap"])
    return Task(
        **common_fields(defn, s),
        sensing=Sensing(range_m=float(s["sensing_m"])),
        preset=scenario_preset(preset(__file__, "foraging.toml"), s),
        spawn_rule=spawn,
        metrics=metrics,
        environment=SearchPoints(points=points, start=cap, cap=cap, visit_radius_m=float(s["visit_radius_m"])),
        cost=cost,
        cost_note=f"sum over {s['steps']} ticks of all {len(points)} counters (capped idleness)",
    )


TASK = TaskDef(
    id="foraging-v0",
    summary="searchers patrol a grid of search points, minimising summed idleness",
    params=common_params(
        5,
        0.05,
        300,
        5.0,
        8.0,
        arena_m=derived(
            "3.5 m beyond the spawn square or the point grid, whichever is wider",
            lambda v: (
                max(float(v["spawn_m"]), 0.5 * (int(v["points_per_side"]) - 1) * float(v["point_spacing_m"])) + 3.5
            ),
        ),
        own=spawn_params(10)
        + (
            Param(
                "points_per_side", int, 6, "search points form a square grid of this many per side", low=1, high=1000
            ),
            Param("point_spacing_m", float, 5.0, "spacing of the search-point grid [m]", above=0.0),
            Param("visit_radius_m", float, 2.0, "a searcher closer than this visits a point [m]", above=0.0),
            Param("counter_cap", float, 200.0, "idleness counters start at and are capped at this [ticks]", above=0.0),
        ),
    ),
    build=build,
)

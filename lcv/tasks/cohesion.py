"""Cohesion and segregation (paper Sec. V-B): robots in groups gather by group and keep the
groups apart; hand-tuned, no cost.

Robot i, counted from 1, is in group (i mod G) + 1. The paper's 15 robots in 3 groups spawn in
[-10, 10]^2; for other robot counts the spawn half-width grows with sqrt(robots / 15).
"""

from __future__ import annotations

from ..errors import ConfigError
from ..lazy import np
from ..measures import Sensing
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


def group_ids(n_robots: int, n_groups: int) -> tuple[int, ...]:
    """The group of each robot: robot i, counted from 1, is in group (i mod G) + 1."""
    return tuple((i % n_groups) + 1 for i in range(1, n_robots + 1))


def spawn(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start points by the spawn rule, at rest."""
    return square_spawn(task, rng), np.zeros((task.n_robots, 2))


def group_stats(pos: np.ndarray, groups: np.ndarray, link_m: float) -> dict:
    """Same-group cluster count (linked closer than link_m), mean intra- and inter-group
    pairwise distances of pos (N, 2); a distance with no pair to average is 0."""
    d = pairwise(pos)
    same = groups[:, None] == groups[None, :]
    off = ~np.eye(len(pos), dtype=bool)
    intra = float(d[same & off].mean()) if (same & off).any() else 0.0
    inter = float(d[~same].mean()) if (~same).any() else 0.0
    clusters = sum(components(pos[groups == g], link_m) for g in np.unique(groups))
    return {
        "same_group_clusters": int(clusters),
        "intra_group_distance_m": intra,
        "inter_group_distance_m": inter,
        "inter_intra_ratio": inter / max(intra, 1e-9),
    }


def metrics(traj: Trajectory) -> dict:
    """Final group statistics (clusters linked at cluster_link_m) and minimum separation."""
    link = float(traj.task.scenario["cluster_link_m"])
    out = group_stats(traj.pos[-1], traj.task.group_of, link)
    out["initial_inter_intra_ratio"] = group_stats(traj.pos[0], traj.task.group_of, link)["inter_intra_ratio"]
    out["min_separation_m"] = min_separation(traj.pos)
    return out


def build(defn: TaskDef, s: Scenario) -> Task:
    check_spawn_room(s, defn.id)
    if int(s["groups"]) > int(s["robots"]):
        raise ConfigError(f"task {defn.id}: groups = {s['groups']} is more than robots = {s['robots']}")
    return Task(
        **common_fields(defn, s),
        sensing=Sensing(range_m=float(s["sensing_m"]), no_other_group_distance_m=1000.0),
        preset=scenario_preset(preset(__file__, "cohesion.toml"), s),
        spawn_rule=spawn,
        metrics=metrics,
        groups=group_ids(int(s["robots"]), int(s["groups"])),
    )


TASK = TaskDef(
    id="cohesion-v0",
    summary="robots in groups gather with their own group, keep apart from others (hand-tuned)",
    params=common_params(
        15,
        0.05,
        300,
        5.0,
        25.0,
        arena_m=derived("2.5 x spawn_m", lambda v: 2.5 * int(v["spawn_m"])),
        own=(
            Param(
                "groups", int, 3, "number of groups (robot i, from 1, is in group (i mod G) + 1)", low=1, high=10_000
            ),
        )
        + spawn_params(scaled_half_width(10, 15))
        + (
            Param(
                "cluster_link_m",
                float,
                5.0,
                "metrics: two same-group robots closer than this are one cluster [m]",
                above=0.0,
            ),
        ),
    ),
    build=build,
)

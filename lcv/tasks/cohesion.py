"""Cohesion and segregation (paper Sec. V-B): 15 robots in 3 groups gather by group and keep the
groups apart; hand-tuned, no cost."""

from __future__ import annotations

import numpy as np

from ..measures import Sensing
from .base import Task, Trajectory, components, integer_spawn, min_separation, pairwise, preset

N_ROBOTS = 15
N_GROUPS = 3
#: Two robots of a group belong to one cluster when closer than this [m].
CLUSTER_LINK_M = 5.0
#: Robot i, counted from 1, is in group (i mod 3) + 1.
GROUPS = np.array([(i % N_GROUPS) + 1 for i in range(1, N_ROBOTS + 1)])


def spawn(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Distinct integer points of [-10, 10]^2, at rest."""
    return integer_spawn(rng, N_ROBOTS, 10), np.zeros((N_ROBOTS, 2))


def group_stats(pos: np.ndarray, groups: np.ndarray) -> dict:
    """Same-group cluster count, mean intra- and inter-group pairwise distances of pos (N, 2)."""
    d = pairwise(pos)
    same = groups[:, None] == groups[None, :]
    off = ~np.eye(len(pos), dtype=bool)
    intra = float(d[same & off].mean())
    inter = float(d[~same].mean())
    clusters = sum(components(pos[groups == g], CLUSTER_LINK_M) for g in np.unique(groups))
    return {"same_group_clusters": int(clusters), "intra_group_distance_m": intra,
            "inter_group_distance_m": inter, "inter_intra_ratio": inter / max(intra, 1e-9)}


def metrics(traj: Trajectory) -> dict:
    """Final group statistics (clusters linked at 5 m) and minimum separation over the run."""
    out = group_stats(traj.pos[-1], traj.task.group_of)
    out["initial_inter_intra_ratio"] = group_stats(traj.pos[0], traj.task.group_of)["inter_intra_ratio"]
    out["min_separation_m"] = min_separation(traj.pos)
    return out


TASK = Task(
    id="cohesion-v0",
    summary="15 robots in 3 groups: gather with their own group, keep apart from others (hand-tuned)",
    n_robots=N_ROBOTS, dt_s=0.05, steps=300,
    sensing=Sensing(range_m=25.0, no_other_group_distance_m=1000.0),
    preset=preset(__file__, "cohesion.toml"),
    spawn=spawn, metrics=metrics, arena_m=25.0, groups=GROUPS,
)

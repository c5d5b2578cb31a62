"""Radial pattern formation (paper Sec. V-C): robots form spokes radiating from the origin;
hand-tuned, no cost.

The paper's 100 robots spawn in [-40, 40]^2; for other robot counts the spawn half-width grows
with sqrt(robots / 100).
"""

from __future__ import annotations

import math

from ..lazy import np
from ..measures import Sensing, norm
from ..scenario import Scenario, derived, scaled_half_width
from .base import (
    Task,
    TaskDef,
    Trajectory,
    check_spawn_room,
    common_fields,
    common_params,
    min_separation,
    pairwise,
    preset,
    scenario_preset,
    spawn_params,
    square_spawn,
)

#: Robots whose bearings from the origin differ by less than this belong to one spoke [rad].
SPOKE_GAP_RAD = math.radians(6.0)
#: A spoke has at least this many robots.
SPOKE_MIN_ROBOTS = 3


def spawn(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start points by the spawn rule, at rest."""
    return square_spawn(task, rng), np.zeros((task.n_robots, 2))


def spokes(pos: np.ndarray) -> list[np.ndarray]:
    """Group robots (N, 2) into spokes: runs of bearings about the origin separated by gaps of
    more than SPOKE_GAP_RAD; returns the index arrays of runs with >= SPOKE_MIN_ROBOTS robots."""
    ang = np.arctan2(pos[:, 1], pos[:, 0])
    order = np.argsort(ang)
    a = ang[order]
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    cuts = np.flatnonzero(gaps > SPOKE_GAP_RAD)
    if len(cuts) == 0:
        return [order] if len(order) >= SPOKE_MIN_ROBOTS else []
    runs, start = [], cuts[-1] + 1
    for c in cuts:
        idx = np.arange(start, c + 1) % len(a) if start > c else np.arange(start, c + 1)
        runs.append(order[idx])
        start = c + 1
    return [r for r in runs if len(r) >= SPOKE_MIN_ROBOTS]


def metrics(traj: Trajectory) -> dict:
    """Number of spokes, robots in spokes, spoke length (max radius) and radial spacing."""
    final = traj.pos[-1]
    found = spokes(final)
    r = norm(final)
    lengths = [float(r[s].max()) for s in found]
    spacing = [float(np.median(np.diff(np.sort(r[s])))) for s in found]
    return {
        "spokes": len(found),
        "robots_in_spokes_fraction": float(sum(len(s) for s in found) / len(final)),
        "spoke_length_median_m": float(np.median(lengths)) if lengths else 0.0,
        "radial_spacing_median_m": float(np.median(spacing)) if spacing else 0.0,
        "radius_max_m": float(r.max()),
        "nn_distance_median_m": float(np.median(pairwise(final).min(axis=-1))) if len(final) > 1 else None,
        "min_separation_m": min_separation(traj.pos),
    }


def build(defn: TaskDef, s: Scenario) -> Task:
    check_spawn_room(s, defn.id)
    return Task(
        **common_fields(defn, s),
        sensing=Sensing(range_m=float(s["sensing_m"]), no_neighbour_distance_m=5000.0),
        preset=scenario_preset(preset(__file__, "pattern.toml"), s),
        spawn_rule=spawn,
        metrics=metrics,
    )


TASK = TaskDef(
    id="pattern-v0",
    summary="robots form radial spokes around the origin (hand-tuned)",
    params=common_params(
        100,
        0.05,
        500,
        5.0,
        15.0,
        arena_m=derived("1.25 x spawn_m", lambda v: 1.25 * int(v["spawn_m"])),
        own=spawn_params(scaled_half_width(40, 100)),
    ),
    build=build,
)

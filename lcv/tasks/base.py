"""What a task is: robots, sensing, environment, preset controller, cost terms and metrics.

Arrays carry leading batch dimensions ``L`` where the batch engine evaluates many parameter sets;
the world process uses ``L = (1,)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import load_controller
from ..law import Controller, velocity
from ..measures import LocalView, Measurements, Sensing, norm


@dataclass(frozen=True)
class SearchPoints:
    """Search points with idleness counters (foraging).

    Each tick, after the robots moved: every counter rises by 1 up to ``cap``; then a counter whose
    point has a robot strictly closer than ``visit_radius_m`` is reset to ``reset_to``.
    """

    points: np.ndarray  # (M, 2) [m]
    start: float = 200.0
    cap: float = 200.0
    reset_to: float = 1.0
    visit_radius_m: float = 2.0

    def initial(self, lead: tuple[int, ...] = ()) -> np.ndarray:
        """Counters (L, M) at the start."""
        return np.full(lead + (len(self.points),), self.start)

    def visited(self, pos: np.ndarray) -> np.ndarray:
        """(L, M) bool: a robot of pos (L, N, 2) is within the visit radius of the point."""
        d = norm(pos[..., None, :, :] - self.points[:, None, :])  # (L, M, N)
        return (d < self.visit_radius_m).any(axis=-1)

    def update(self, counters: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Counters (L, M) after one tick, given robot positions (L, N, 2) after the moves."""
        c = np.minimum(counters + 1.0, self.cap)
        return np.where(self.visited(pos), self.reset_to, c)


@dataclass
class Trajectory:
    """One recorded episode (a single parameter set).

    pos (T+1, N, 2) [m], vel (T+1, N, 2) [m/s]: state after each tick, index 0 = spawn.
    counters (T+1, M) or None. cost_terms: name -> (T,) per-tick values.
    """

    task: "Task"
    pos: np.ndarray
    vel: np.ndarray
    counters: np.ndarray | None
    cost_terms: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return self.pos.shape[0] - 1


SpawnFn = Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]
CostFn = Callable[["Task", np.ndarray, "np.ndarray | None"], dict[str, np.ndarray]]
MetricsFn = Callable[[Trajectory], dict]


@dataclass(frozen=True)
class Task:
    """A task, declared in one place.

    spawn(rng) -> (pos (N, 2) [m], vel (N, 2) [m/s]).
    groups (N,) ints. goals (N, 2) or None; a robot within goal_tolerance_m of its goal stops.
    cost(task, pos (L, N, 2), counters (L, M) | None) -> {term: (L,)} for one tick, read after the
    tick's moves; None for a task without a cost (hand-tuned only).
    metrics(trajectory) -> {name: float | int | bool | None}.
    arena_m: half-width of the square shown in pictures [m].
    """

    id: str
    summary: str
    n_robots: int
    dt_s: float
    steps: int
    sensing: Sensing
    preset: Controller
    spawn: SpawnFn
    metrics: MetricsFn
    arena_m: float
    groups: np.ndarray | None = None
    goals: np.ndarray | None = None
    goal_tolerance_m: float | None = None
    search: SearchPoints | None = None
    cost: CostFn | None = None
    cost_note: str = ""
    fixed_spawn: bool = False

    @property
    def name(self) -> str:
        return self.id.rsplit("-v", 1)[0]

    @functools.cached_property
    def group_of(self) -> np.ndarray:
        """(N,) group id of each robot (all 0 for single-group tasks). Shared: do not modify."""
        return self.groups if self.groups is not None else np.zeros(self.n_robots, dtype=int)

    def command(self, controller: Controller, view: LocalView, P: np.ndarray | None = None) -> np.ndarray:
        """Commanded velocity (L, 2) [m/s]: the law, then the goal stop rule (on the same goal
        distance the law measured)."""
        m = Measurements(view)
        v = velocity(controller, view, P, m)
        if self.goal_tolerance_m is not None and view.goal is not None:
            arrived = m.scalar("goal_distance") <= self.goal_tolerance_m
            v = np.where(arrived[..., None], 0.0, v)
        return v


def sum_over_ticks(values) -> float:
    """A cost term's episode total from its per-tick values, added left to right as the batch
    engine accumulates them (not numpy's pairwise sum), so both engines agree bitwise."""
    total = 0.0
    for v in values:
        total += float(v)
    return total


def total_cost(terms: dict):
    """An episode's cost: the sum of its cost terms (None for a task without a cost)."""
    return sum(terms.values()) if terms else None


def preset(module_file: str, name: str) -> Controller:
    """Load a preset controller from the TOML file ``name`` beside a task module."""
    return load_controller(Path(module_file).with_name(name))


def integer_spawn(rng: np.random.Generator, n: int, m: int) -> np.ndarray:
    """n distinct random integer points of [-m, m]^2, never the origin. (N, 2) [m]."""
    axis = np.arange(-m, m + 1)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    grid = grid[(grid != 0).any(axis=1)]
    return grid[rng.choice(len(grid), size=n, replace=False)].astype(float)


def pairwise(pos: np.ndarray) -> np.ndarray:
    """(L, N, N) distances between robots, +inf on the diagonal [m]."""
    d = norm(pos[..., :, None, :] - pos[..., None, :, :])
    n = pos.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return d


def nearest_sensed(pos: np.ndarray, range_m: float, none_m: float) -> np.ndarray:
    """(L, N) distance of each robot to its nearest robot strictly within range; none_m if none.
    Each pair's distance is computed once (the cost of every tick of a batch of 10^4 episodes)."""
    n = pos.shape[-2]
    if n < 2:
        return np.full(pos.shape[:-1], float(none_m))
    i, j, pairs_of = _pair_tables(n)
    dx = pos[..., i, 0] - pos[..., j, 0]
    dy = pos[..., i, 1] - pos[..., j, 1]
    d = np.sqrt(dx * dx + dy * dy)  # (L, pairs), the same formula as measures.norm
    d = np.where(d < range_m, d, np.inf)
    near = d[..., pairs_of].min(axis=-1)  # (L, N): over the N-1 pairs each robot is in
    return np.where(np.isfinite(near), near, none_m)


@functools.lru_cache(maxsize=None)
def _pair_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot pairs i < j of n robots, and (n, n-1): the pairs each robot belongs to."""
    i, j = np.triu_indices(n, k=1)
    pairs_of = np.stack([np.flatnonzero((i == r) | (j == r)) for r in range(n)])
    return i, j, pairs_of


def components(pos: np.ndarray, link_m: float) -> int:
    """Number of connected components of robots (N, 2) linked when strictly closer than link_m."""
    from scipy.sparse.csgraph import connected_components  # lazy: 0.2 s import, metrics only

    if len(pos) == 0:
        return 0
    adj = pairwise(pos) < link_m
    return int(connected_components(adj, directed=False)[0])


def min_separation(pos_traj: np.ndarray) -> float:
    """Smallest distance between any two robots over a trajectory (T+1, N, 2) [m]."""
    return float(pairwise(pos_traj).min())

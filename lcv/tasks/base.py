"""What a task is: robots, sensing, environment, preset controller, cost terms and metrics.

Arrays carry leading batch dimensions ``L`` where the batch engine evaluates many parameter sets;
the world process uses ``L = (1,)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

from .. import lean
from ..config import load_controller
from ..controller import Controller
from ..errors import ConfigError
from ..law import velocity
from ..lazy import np
from ..lean import NEEDS
from ..measures import LocalView, Measurements, Sensing, norm
from ..scenario import Param, Scenario, resolve


class Environment(Protocol):
    """State the world keeps beside the robots, declared by a task (search points are one kind).

    The state is a dict of named arrays with leading batch dimensions ``L``; on the wire it
    travels as those named arrays. ``view_fields`` turns it into the LocalView fields the
    measurements read.
    """

    def initial(self, lead: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
        """The state at the start, arrays (L, ...)."""
        ...

    def update(self, state: dict[str, np.ndarray], pos: np.ndarray) -> dict[str, np.ndarray]:
        """The state after one tick, given robot positions (L, N, 2) after the moves."""
        ...

    def view_fields(self, state: dict[str, np.ndarray] | None, robot_axis: bool) -> dict[str, Any]:
        """LocalView keyword fields from a state (None: the initial state). robot_axis: the view
        has a robot axis after the state's leading dimensions (the batch engine)."""
        ...

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The state's array shapes without leading dimensions (no arrays made: robots check
        what they receive against these without numpy)."""
        ...

    def robot_fields(self, state: dict[str, Sequence[float]] | None) -> dict[str, Any]:
        """lcv.lean.View keyword fields from one robot's state: arrays as flat sequences of
        floats (None: the initial state)."""
        ...


@dataclass(frozen=True)
class SearchPoints:
    """Search points with idleness counters (foraging). State: ``counters`` (L, M).

    Each tick, after the robots moved: every counter rises by 1 up to ``cap``; then a counter whose
    point has a robot strictly closer than ``visit_radius_m`` is reset to ``reset_to``.
    """

    points: tuple[tuple[float, float], ...]  # M points (x, y) [m]; points_array is (M, 2)
    start: float = 200.0
    cap: float = 200.0
    reset_to: float = 1.0
    visit_radius_m: float = 2.0

    @functools.cached_property
    def points_array(self) -> np.ndarray:
        """The points as a read-only (M, 2) array [m]."""
        a = np.array(self.points, dtype=float).reshape(-1, 2)
        a.setflags(write=False)
        return a

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The state's array shapes (no leading dimensions), without making the arrays."""
        return {"counters": (len(self.points),)}

    def initial(self, lead: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
        return {"counters": np.full(lead + (len(self.points),), self.start)}

    def visited(self, pos: np.ndarray) -> np.ndarray:
        """(L, M) bool: a robot of pos (L, N, 2) is within the visit radius of the point."""
        d = norm(pos[..., None, :, :] - self.points_array[:, None, :])  # (L, M, N)
        return np.asarray((d < self.visit_radius_m).any(axis=-1))

    def update(self, state: dict[str, np.ndarray], pos: np.ndarray) -> dict[str, np.ndarray]:
        c = np.minimum(state["counters"] + 1.0, self.cap)
        return {"counters": np.where(self.visited(pos), self.reset_to, c)}

    def robot_fields(self, state: dict[str, Sequence[float]] | None) -> dict[str, Any]:
        counters = [self.start] * len(self.points) if state is None else state["counters"]
        return {"points": self.points, "counters": counters}

    def view_fields(self, state: dict[str, np.ndarray] | None, robot_axis: bool) -> dict[str, Any]:
        counters = (self.initial() if state is None else state)["counters"]
        return {"points": self.points_array, "counters": counters[..., None, :] if robot_axis else counters}


@dataclass
class Trajectory:
    """One recorded episode (a single parameter set).

    pos (T+1, N, 2) [m], vel (T+1, N, 2) [m/s]: state after each tick, index 0 = spawn.
    env: name -> (T+1, ...) environment state after each tick (empty without an environment).
    cost_terms: name -> (T,) per-tick values.
    """

    task: Task
    pos: np.ndarray
    vel: np.ndarray
    env: dict[str, np.ndarray] = field(default_factory=dict)
    cost_terms: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return self.pos.shape[0] - 1


# numpy's types as strings: naming them here would import numpy into every agent (lcv.lazy)
SpawnFn = Callable[["Task", "np.random.Generator"], "tuple[np.ndarray, np.ndarray]"]
CostFn = Callable[["Task", "np.ndarray", "dict[str, np.ndarray] | None"], "dict[str, np.ndarray]"]
MetricsFn = Callable[[Trajectory], dict]


@dataclass(frozen=True)
class Task:
    """A task with the values of one scenario, declared in one place.

    spawn_rule(task, rng) -> (pos (N, 2) [m], vel (N, 2) [m/s]).
    groups: N group ids (None: all 0). goal_points: N goals (x, y) [m] or None; a robot within
    goal_tolerance_m of its goal stops. (group_of and goals are the same as arrays.)
    environment: the state beside the robots (search points...) or None.
    cost(task, pos (L, N, 2), env state {name: (L, ...)} | None) -> {term: (L,)} for one tick,
    read after the tick's moves; None for a task without a cost (hand-tuned only).
    metrics(trajectory) -> {name: float | int | bool | None}.
    max_speed_mps: the robots' top speed; the world never integrates a faster command.
    arena_m: half-width of the square arena [m] (pictures; the geofence).
    robot_radius_m: the robots' radius [m] (0: points); two robots closer than two radii touch.
    geofence_m: half-width of the square the robots' safety envelope keeps them in (None: none).
    scenario: the parameter values this task was built with.
    """

    id: str
    summary: str
    n_robots: int
    dt_s: float
    steps: int
    sensing: Sensing
    preset: Controller
    spawn_rule: SpawnFn
    metrics: MetricsFn
    arena_m: float
    max_speed_mps: float
    scenario: Scenario
    robot_radius_m: float = 0.0
    geofence_m: float | None = None
    groups: tuple[int, ...] | None = None
    goal_points: tuple[tuple[float, float], ...] | None = None
    goal_tolerance_m: float | None = None
    environment: Environment | None = None
    cost: CostFn | None = None
    cost_note: str = ""
    fixed_spawn: bool = False

    @property
    def name(self) -> str:
        return self.id.rsplit("-v", 1)[0]

    @functools.cached_property
    def group_ids(self) -> tuple[int, ...]:
        """The group id of each robot (all 0 for single-group tasks), N ints."""
        return self.groups if self.groups is not None else (0,) * self.n_robots

    @functools.cached_property
    def group_of(self) -> np.ndarray:
        """(N,) group ids as a read-only int array."""
        g = np.array(self.group_ids, dtype=int)
        g.setflags(write=False)
        return g

    @functools.cached_property
    def goals(self) -> np.ndarray | None:
        """(N, 2) goals as a read-only array [m], None without goals (goal_points as floats)."""
        if self.goal_points is None:
            return None
        g = np.array(self.goal_points, dtype=float).reshape(-1, 2)
        g.setflags(write=False)
        return g

    @property
    def provides(self) -> frozenset[str]:
        """What this task gives the measurements: 'goal', 'search_points'."""
        out = set()
        if self.goal_points is not None:
            out.add("goal")
        if isinstance(self.environment, SearchPoints):
            out.add("search_points")
        return frozenset(out)

    def measurements(self) -> tuple[list[str], list[str]]:
        """The scalar and vector measurements this task provides what they need for."""
        ok = self.provides | {""}
        return (
            [n for n in lean.SCALARS if NEEDS.get(n, "") in ok],
            [n for n in lean.VECTORS if NEEDS.get(n, "") in ok],
        )

    def spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Initial pos (N, 2) [m] and vel (N, 2) [m/s] for one seed's generator."""
        return self.spawn_rule(self, rng)

    def check_controller(self, c: Controller, where: str) -> Controller:
        """``c`` if this task provides every measurement it uses; else a ConfigError naming
        ``where``, the measurement and what the task lacks."""
        uses = [("scalars", i, s.name, of) for i, s in enumerate(c.scalars) for of in s.of]
        uses += [("vectors", i, v.name, v.of) for i, v in enumerate(c.vectors)]
        for kind, i, name, of in uses:
            need = NEEDS.get(of)
            if need is not None and need not in self.provides:
                raise ConfigError(
                    f"{where}: {kind}[{i}] '{name}' measures '{of}', which needs "
                    f"{NEED_TEXT[need]}; task {self.id} has none"
                )
        return c

    def view(
        self,
        robots,
        pos: np.ndarray,
        vel: np.ndarray,
        nb_robots,
        nb_pos: np.ndarray,
        nb_vel: np.ndarray,
        nb_valid: np.ndarray,
        env: dict[str, np.ndarray] | None = None,
        robot_axis: bool = False,
    ) -> LocalView:
        """The one builder of what robots sense: robots (index or (J,) indices) at pos, vel;
        candidate neighbours nb_robots (K,) indices at nb_pos, nb_vel, nb_valid (may include
        self, masked out by nb_valid); env: the environment state (None: initial)."""
        g = self.group_of
        fields = {} if self.environment is None else self.environment.view_fields(env, robot_axis)
        return LocalView(
            pos=pos,
            vel=vel,
            group=np.asarray(g[robots]),
            nb_pos=nb_pos,
            nb_vel=nb_vel,
            nb_group=g[nb_robots],
            nb_valid=nb_valid,
            sensing=self.sensing,
            goal=None if self.goals is None else self.goals[robots],
            **fields,
        )

    def command(self, controller: Controller, view: LocalView, P: np.ndarray | None = None) -> np.ndarray:
        """Commanded velocity (L, 2) [m/s]: the law, then the goal stop rule (on the same goal
        distance the law measured)."""
        m = Measurements(view)
        v = velocity(controller, view, P, m)
        if self.goal_tolerance_m is not None and view.goal is not None:
            arrived = m.scalar("goal_distance") <= self.goal_tolerance_m
            v = np.where(arrived[..., None], 0.0, v)
        return v


NEED_TEXT = {"goal": "a goal per robot", "search_points": "search points"}


@dataclass(frozen=True)
class TaskDef:
    """A task's definition: its named parameters (with the paper's values as defaults) and the
    function that builds a Task from one Scenario. Registered under a versioned id."""

    id: str
    summary: str
    params: tuple[Param, ...]
    build: Callable[[TaskDef, Scenario], Task]

    @property
    def name(self) -> str:
        return self.id.rsplit("-v", 1)[0]

    def make(self, settings: Mapping[str, Any] | None = None, where: Mapping[str, str] | None = None) -> Task:
        """The task for these settings (name -> value or text); defaults for the rest."""
        if not settings:
            return self.default
        return self.build(self, resolve(self.params, settings, where or {}, self.id))

    @functools.cached_property
    def default(self) -> Task:
        """The task with the paper's values."""
        return self.build(self, resolve(self.params, {}, {}, self.id))


def common_params(
    robots: int,
    dt_s: float,
    steps: int,
    max_speed_mps: float,
    sensing_m: float,
    arena_m: float | Callable,
    robot_radius_m: float = 0.0,
    own: tuple[Param, ...] = (),
    geofence: bool = False,
) -> tuple[Param, ...]:
    """The parameters every task has, with its defaults, and the task's ``own`` ones (declared
    before the arena, so that the arena's derived default may read them)."""
    return (
        Param("robots", int, robots, "number of robots", low=1, high=10_000),
        Param("dt_s", float, dt_s, "control period [s]", above=0.0, high=60.0),
        Param("steps", int, steps, "ticks per episode", low=1, high=10_000_000),
        Param("max_speed_mps", float, max_speed_mps, "top speed of every robot [m/s]", above=0.0, high=1e3),
        Param("sensing_m", float, sensing_m, "sensing range [m]", above=0.0, high=1e6),
        *own,
        Param(
            "arena_m", float, arena_m, "half-width of the square arena [m] (pictures, geofence)", above=0.0, high=1e6
        ),
        Param("robot_radius_m", float, robot_radius_m, "robot radius [m] (0: points)", low=0.0, high=100.0),
        Param(
            "geofence",
            bool,
            geofence,
            "robots stop at the arena's edge (the safety envelope's geofence; "
            "off in the paper's simulations, whose robots roam beyond the pictured arena)",
        ),
    )


def common_fields(defn: TaskDef, s: Scenario) -> dict[str, Any]:
    """The Task fields every task takes from its common parameters."""
    return dict(
        id=defn.id,
        summary=defn.summary,
        n_robots=int(s["robots"]),
        dt_s=float(s["dt_s"]),
        steps=int(s["steps"]),
        arena_m=float(s["arena_m"]),
        max_speed_mps=float(s["max_speed_mps"]),
        scenario=s,
        robot_radius_m=float(s["robot_radius_m"]),
        geofence_m=float(s["arena_m"]) if s["geofence"] else None,
    )


def spawn_params(half_width: int | Callable, rule: str = "integer") -> tuple[Param, ...]:
    """The spawn rule and area of tasks that spawn in a square."""
    return (
        Param(
            "spawn",
            str,
            rule,
            "spawn rule: integer (distinct random integer points, the paper's) or grid (a regular grid, deterministic)",
            choices=("integer", "grid"),
        ),
        Param("spawn_m", int, half_width, "robots spawn in [-spawn_m, spawn_m]^2 [m]", low=1, high=100_000),
    )


def square_spawn(task: Task, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) start positions by the scenario's spawn rule in [-spawn_m, spawn_m]^2 [m]."""
    n, m = task.n_robots, int(task.scenario["spawn_m"])
    if task.scenario["spawn"] == "grid":
        return grid_spawn(n, m)
    return integer_spawn(rng, n, m)


def check_spawn_room(scenario: Scenario, task_id: str) -> None:
    """A ConfigError if spawn_m leaves fewer integer points than robots."""
    n, m = int(scenario["robots"]), int(scenario["spawn_m"])
    if (2 * m + 1) ** 2 - 1 < n:
        raise ConfigError(
            f"task {task_id}: spawn_m = {m} leaves {(2 * m + 1) ** 2 - 1} spawn points for {n} robots; raise spawn_m"
        )


def grid_spawn(n: int, m: int) -> np.ndarray:
    """n points of a square grid filling [-m, m]^2, row by row, never the origin. (N, 2) [m]."""
    side = math.ceil(math.sqrt(n + 1))
    axis = np.linspace(-m, m, side) if side > 1 else np.zeros(1)
    grid = np.stack(np.meshgrid(axis, axis, indexing="xy"), axis=-1).reshape(-1, 2)
    grid = grid[(grid != 0).any(axis=1)]
    return grid[:n].astype(float)


def scenario_preset(preset: Controller, scenario: Scenario) -> Controller:
    """The task's preset controller with the scenario's top speed."""
    top = float(scenario["max_speed_mps"])
    return preset if top == preset.max_speed_mps else replace(preset, max_speed_mps=top)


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


@functools.cache
def _pair_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot pairs i < j of n robots, and (n, n-1): the pairs each robot belongs to."""
    i, j = np.triu_indices(n, k=1)
    pairs_of = np.stack([np.flatnonzero((i == r) | (j == r)) for r in range(n)])
    return i, j, pairs_of


def components(pos: np.ndarray, link_m: float) -> int:
    """Number of connected components of robots (N, 2) linked when strictly closer than link_m."""
    n = len(pos)
    if n == 0:
        return 0
    adj = pairwise(pos) < link_m
    # Each robot takes the smallest label among itself and its links until nothing changes: at most
    # the graph's diameter rounds of (N, N) work (no scipy in a robot computer's install)
    labels = np.arange(n)
    for _ in range(n):
        nxt = np.where(adj, labels[None, :], n).min(axis=1).clip(max=labels)
        if np.array_equal(nxt, labels):
            break
        labels = nxt
    return int(len(np.unique(labels)))


def min_separation(pos_traj: np.ndarray) -> float:
    """Smallest distance between any two robots over a trajectory (T+1, N, 2) [m]."""
    return float(pairwise(pos_traj).min())

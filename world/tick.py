"""One tick: what a tick does to the world, for every engine.

``WorldState`` holds L episodes of one task (L parameter sets in the batch engine, L = 1 in the
lockstep, real-time and motion-capture worlds): positions and velocities (L, N, 2), the task's
environment state, the cost totals and, when recording, every tick. Within a tick an engine

1. asks ``levels(order)`` which robots move together (the update order),
2. for each level builds what those robots sense (``view``) or sends it to them, and
   ``move``s them with their commands (clamped to the task's top speed, then ``x += v dt``), or,
   for poses measured rather than simulated, ``observe``s them. Where no robot process applies
   its safety envelope (the batch engine: ``robots_fence``), ``move`` applies the envelope's
   geofence itself, bitwise as a robot does (``geofence``);
3. calls ``end_tick()``: the environment is updated, the cost terms are read and recorded.
   A world that waits for robots may score the tick later (``end_tick(defer_score=True)``, then
   ``score()`` while the robots compute the next one); nothing moves before it is scored.

So the batch engine, the lockstep world and the real-time world share every line of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lcv.controller import SPEED_SLACK
from lcv.measures import LocalView, norm
from lcv.tasks.base import Task, Trajectory

# The world clamps a command only when it exceeds the top speed by more than round-off
# (SPEED_SLACK), so a command the law already limited is integrated bit for bit.


def clamp_speed(v: np.ndarray, top_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocities (..., 2) [m/s] no faster than ``top_mps``, and (...,) bool: which were clamped."""
    speed = norm(v)
    over = speed > top_mps * (1.0 + SPEED_SLACK)
    if not over.any():
        return v, over
    scale = np.where(over, top_mps / np.where(over, speed, 1.0), 1.0)
    return v * scale[..., None], over


def geofence(v: np.ndarray, pos: np.ndarray, half_m: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The robots' geofence (``agent.safety``, without an acceleration limit) for commands v at
    positions pos, both (..., 2) [m/s, m]: each component that would carry a robot past the edge
    of the square of half-width half_m [m] within dt_s [s] is cut to reach the edge, one that
    points out from beyond the edge to zero. Bitwise ``SafetyState._fence`` per robot (held to it
    by tests/test_safety.py). Returns (v, (...,) bool: which robots were held)."""
    room = np.maximum(np.where(v > 0, half_m - pos, half_m + pos), 0.0)  # to the edge ahead
    allowed = room / dt_s
    held = (v != 0) & (np.abs(v) > allowed * (1 + SPEED_SLACK) + 1e-12)
    robots = held.any(axis=-1)
    return (np.where(held, np.copysign(allowed, v), v) if robots.any() else v), robots


@dataclass
class WorldState:
    """L episodes of ``task``: pos, vel (L, N, 2) [m, m/s]; env {name: (L, ...)}; totals
    {term: (L,)}; clamped (L, N): commands the world slowed to the top speed, per robot.
    robots_fence: no robot process applies its envelope (the batch engine), so ``move`` applies
    the task's geofence (if it has one); fenced (L, N): commands it held, per robot."""

    task: Task
    pos: np.ndarray
    vel: np.ndarray
    record: bool = False
    robots_fence: bool = False
    env: dict[str, np.ndarray] = field(default_factory=dict)
    totals: dict[str, np.ndarray] = field(default_factory=dict)
    clamped: np.ndarray = field(init=False)
    fenced: np.ndarray = field(init=False)
    yaw: np.ndarray = field(init=False)  # (L, N) headings [rad]: 0 for simulated holonomic robots
    ticks: int = 0
    _rec: dict[str, Any] = field(default_factory=dict)
    _unscored: bool = False  # a tick has ended and its cost terms are not read yet

    def __post_init__(self):
        # Rows fastest in memory (Fortran order): every array op then runs long inner loops over
        # the batch instead of loops of length 2 over (x, y); results are bitwise the same.
        self.pos = np.array(self.pos, dtype=float, order="F")
        self.vel = np.array(self.vel, dtype=float, order="F")
        L, N, _ = self.pos.shape
        if self.task.environment is not None and not self.env:
            self.env = self.task.environment.initial((L,))
        self.clamped = np.zeros((L, N), dtype=int)
        self.fenced = np.zeros((L, N), dtype=int)
        self.yaw = np.zeros((L, N))
        self._not_self = ~np.eye(N, dtype=bool)
        self._all = np.arange(N)
        if self.record:
            self._rec = {
                "pos": [self.pos.copy()],
                "vel": [self.vel.copy()],
                "terms": {},
                "env": {k: [v.copy()] for k, v in self.env.items()},
            }

    @classmethod
    def single(cls, task: Task, pos: np.ndarray, vel: np.ndarray, record: bool = False) -> WorldState:
        """One episode (L = 1) from pos, vel (N, 2)."""
        return cls(task, np.asarray(pos)[None], np.asarray(vel)[None], record=record)

    # --- within a tick ----------------------------------------------------------------------------
    def levels(self, order: str) -> list[np.ndarray]:
        """Groups of robot indices that are evaluated together this tick (see update_levels)."""
        return update_levels(self.pos, order, self.task.sensing.range_m, self.task.max_speed_mps * self.task.dt_s)

    def view(self, J: np.ndarray) -> LocalView:
        """What robots J sense in every row: leading shape (L, |J|); every robot is a candidate."""
        return self.task.view(
            J,
            self.pos[:, J],
            self.vel[:, J],
            self._all,
            self.pos[:, None],
            self.vel[:, None],
            self._not_self[J],
            self.env or None,
            robot_axis=True,
        )

    def move(self, J: np.ndarray, v: np.ndarray) -> None:
        """Robots J (distinct indices in increasing order, as ``levels`` gives them) take commands
        v (L, |J|, 2) [m/s]: clamped to the top speed, held inside the geofence (robots_fence
        only: as a robot's envelope does after its top speed), integrated."""
        if self._unscored:
            self.score()
        v, over = clamp_speed(np.asarray(v, dtype=float), self.task.max_speed_mps)
        # a run of robots (all of them, or the one of a sequential turn): views, updated in place,
        # with no gather and scatter (40 us of 90 for 5000 rows)
        rows: slice | np.ndarray = J
        if len(J) and int(J[-1]) - int(J[0]) + 1 == len(J):
            rows = slice(int(J[0]), int(J[-1]) + 1)
        if over.any():
            self.clamped[:, rows] += over
        fence = self.task.geofence_m
        if self.robots_fence and fence is not None:
            v, held = geofence(v, self.pos[:, rows], fence, self.task.dt_s)
            if held.any():
                self.fenced[:, rows] += held
        self.pos[:, rows] += v * self.task.dt_s
        self.vel[:, rows] = v

    def observe(self, pos: np.ndarray, vel: np.ndarray, yaw: np.ndarray | None = None) -> None:
        """Poses measured, not simulated (motion capture): pos, vel (L, N, 2), yaw (L, N)."""
        if self._unscored:
            self.score()
        self.pos[...] = pos
        self.vel[...] = vel
        if yaw is not None:
            self.yaw[...] = yaw

    def end_tick(self, defer_score: bool = False) -> dict[str, np.ndarray]:
        """Update the environment, read this tick's cost terms {term: (L,)}, record the tick. With
        ``defer_score``, the terms are read and the tick recorded at the next ``score()`` (or
        ``move``, which scores first), and {} is returned: the next tick's snapshot can go out
        first, as it depends on the environment only."""
        task = self.task
        if task.environment is not None:
            self.env = task.environment.update(self.env, self.pos)
        self._unscored = True
        return {} if defer_score else self.score()

    def score(self) -> dict[str, np.ndarray]:
        """Read the cost terms {term: (L,)} of the tick that has ended and record it; {} if it
        was scored already."""
        if not self._unscored:
            return {}
        self._unscored = False
        task = self.task
        terms = {} if task.cost is None else task.cost(task, self.pos, self.env or None)
        for name, value in terms.items():
            self.totals[name] = self.totals.get(name, 0.0) + value
        self.ticks += 1
        if self.record:
            rec = self._rec
            rec["pos"].append(self.pos.copy())
            rec["vel"].append(self.vel.copy())
            for name, value in terms.items():
                rec["terms"].setdefault(name, []).append(value)
            for name, value in self.env.items():
                rec["env"][name].append(value.copy())
        return terms

    # --- what was recorded ------------------------------------------------------------------------
    def recorded(self) -> dict:
        """pos, vel (T+1, L, N, 2); env {name: (T+1, L, ...)}; terms {term: (T, L)}."""
        self.score()
        rec = self._rec
        return {
            "pos": np.stack(rec["pos"]),
            "vel": np.stack(rec["vel"]),
            "env": {k: np.stack(v) for k, v in rec["env"].items()},
            "terms": {k: np.stack(v) for k, v in rec["terms"].items()},
        }

    def trajectory(self, b: int = 0) -> Trajectory:
        """The recorded episode of row b."""
        if not self.record:
            raise ValueError("create the WorldState with record=True to get trajectories")
        r = self.recorded()
        return Trajectory(
            task=self.task,
            pos=r["pos"][:, b],
            vel=r["vel"][:, b],
            env={k: v[:, b] for k, v in r["env"].items()},
            cost_terms={k: v[:, b] for k, v in r["terms"].items()},
        )


def update_levels(X: np.ndarray, order: str, range_m: float, step_m: float) -> list[np.ndarray]:
    """The robots of one tick, as groups that can be evaluated together.

    synchronous: one group, all robots measure the tick's snapshot.
    sequential: robot j must see the new pose of every robot i < j that it could sense. A command
    depends only on robots strictly within the sensing range (every measure is local), and a robot
    moves at most ``step_m`` per tick, so i and j are independent within a tick when they start
    at least range + step apart in every row. Level(j) = 1 + max level of the earlier robots it
    depends on; evaluating level by level is exactly the one-by-one order, with fewer, larger
    array operations. X (B, N, 2) [m].
    """
    N = X.shape[1]
    if order == "synchronous" or N == 1:
        return [np.arange(N)]
    reach = range_m + step_m + 1e-9 * (1.0 + range_m)  # margin for round-off in the moves
    i, j = np.triu_indices(N, k=1)

    def close_in(rows: slice) -> np.ndarray:
        d = X[rows, i] - X[rows, j]  # (rows, pairs, 2)
        return ((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) < reach * reach).any(axis=0)

    close = close_in(slice(0, 64))  # the union over rows: often complete after a few rows
    if not close.all() and X.shape[0] > 64:
        close |= close_in(slice(64, None))
    depends = np.zeros((N, N), dtype=bool)
    depends[j[close], i[close]] = True  # depends[later, earlier]
    level = np.zeros(N, dtype=int)
    for later in range(1, N):
        earlier = level[:later][depends[later, :later]]
        if earlier.size:
            level[later] = earlier.max() + 1
    return [np.flatnonzero(level == k) for k in range(level.max() + 1)]


def run_levels(state: WorldState, order: str, command, defer_score: bool = False) -> None:
    """One whole tick in which ``command(J) -> v (L, |J|, 2)`` gives the commands of robots J for
    the state as it is when their turn comes (batch: the law; lockstep: the robots' answers).
    defer_score: see ``WorldState.end_tick``."""
    for J in state.levels(order):
        state.move(J, command(J))
    state.end_tick(defer_score)

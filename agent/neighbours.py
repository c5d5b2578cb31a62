"""The agent's view of the world: latest-only neighbour table and the lean law's View builders.

Neighbour poses wait in zenoh ring channels until the control loop drains them into a dict
(latest-only). Entries older than ``stale_s`` are dropped; the law itself applies the strict
sensing-range rule.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from lcv import lean
from lcv.lean import Vec
from lcv.tasks.base import Task
from lcv.wire import Floats, Pose, Snapshot


@dataclass(frozen=True)
class Roster:
    """The robots of an episode in update order: ids (N,) of the task's robots."""

    ids: tuple[str, ...]
    task: Task
    _index: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_index", {rid: i for i, rid in enumerate(self.ids)})

    def index(self, rid: str) -> int:
        """Position of ``rid`` in the update order; KeyError if not in the episode."""
        return self._index[rid]

    def get(self, rid: str) -> int | None:
        return self._index.get(rid)


class NeighbourTable:
    """Latest pose of every other robot heard from, with its arrival time (monotonic seconds).
    The control loop's own (it drains the cell subscriptions itself): no lock."""

    def __init__(self, own_id: str, stale_s: float):
        self.own_id = own_id
        self.stale_s = stale_s
        self._latest: dict[str, tuple[Pose, float]] = {}

    def update(self, poses: Iterable[Pose], now: float) -> None:
        """Each pose (received at ``now``) replaces its robot's entry; this robot's own is ignored."""
        own, latest = self.own_id, self._latest
        for pose in poses:
            if pose.id != own:
                latest[pose.id] = (pose, now)

    def fresh(self, now: float) -> dict[str, Pose]:
        """Poses younger than stale_s; older entries are dropped."""
        stale = [k for k, (_, t) in self._latest.items() if now - t > self.stale_s]
        for k in stale:
            del self._latest[k]
        return {k: p for k, (p, _) in self._latest.items()}


def _view(task: Task, i: int, pos: Vec, vel: Vec, env: dict[str, Floats] | None, **nb) -> lean.View:
    fields = (
        {}
        if task.environment is None
        else task.environment.robot_fields(None if env is None else {k: v.values for k, v in env.items()})
    )
    goal = None if task.goal_points is None else task.goal_points[i]
    return lean.View(pos=pos, vel=vel, group=task.group_ids[i], sensing=task.sensing, goal=goal, **nb, **fields)


def snapshot_view(task: Task, i: int, pos: Floats, vel: Floats, env: dict[str, Floats] | None) -> lean.View:
    """Robot i's view of a lockstep snapshot pos, vel (N, 2): every other robot is a candidate,
    in roster order (so nearest-neighbour ties resolve as in the batch engine); nothing copied."""
    p, v = pos.values, vel.values
    return _view(
        task,
        i,
        (p[2 * i], p[2 * i + 1]),
        (v[2 * i], v[2 * i + 1]),
        env,
        nb_pos=p,
        nb_vel=v,
        nb_group=task.group_ids,
        skip=i,
    )


def sensed_view(task: Task, i: int, own: Pose, snap: Snapshot) -> lean.View:
    """Robot i's view of a world snapshot (real time, the world sensing): every other robot whose
    pose is fresh is a candidate, in roster order."""
    env = snap.env or None
    if all(snap.fresh):  # own is row i: the lockstep snapshot's view
        return snapshot_view(task, i, snap.pos, snap.vel, env)  # type: ignore[arg-type]  # Floats
    p, v, g = snap.pos.values, snap.vel.values, task.group_ids  # type: ignore[union-attr]
    keep = [j for j, fresh in enumerate(snap.fresh) if fresh and j != i]
    return _view(
        task,
        i,
        own.pos,
        own.vel,
        env,
        nb_pos=[p[k] for j in keep for k in (2 * j, 2 * j + 1)],
        nb_vel=[v[k] for j in keep for k in (2 * j, 2 * j + 1)],
        nb_group=[g[j] for j in keep],
    )


def table_view(
    task: Task, roster: Roster, i: int, own: Pose, neighbours: dict[str, Pose], env: dict[str, Floats] | None
) -> lean.View:
    """Robot i's view in real time from its own pose and the fresh neighbour poses (roster order;
    robots outside the roster are ignored)."""
    g = task.group_ids
    known = sorted((j, p) for k, p in neighbours.items() if k != own.id and (j := roster.get(k)) is not None)
    return _view(
        task,
        i,
        own.pos,
        own.vel,
        env,
        nb_pos=[c for _, p in known for c in p.pos],
        nb_vel=[c for _, p in known for c in p.vel],
        nb_group=[g[j] for j, _ in known],
    )

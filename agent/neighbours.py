"""The agent's view of the world: latest-only neighbour table and LocalView builders.

Neighbour poses arrive on zenoh callback threads and are written into a dict (latest-only); the
control loop reads a consistent copy. Entries older than ``stale_s`` are dropped; the law itself
applies the strict sensing-range rule.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from lcv.measures import LocalView
from lcv.tasks.base import Task
from lcv.wire import Pose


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
    """Latest pose of every other robot heard from, with its arrival time (monotonic seconds)."""

    def __init__(self, own_id: str, stale_s: float):
        self.own_id = own_id
        self.stale_s = stale_s
        self._latest: dict[str, tuple[Pose, float]] = {}
        self._lock = threading.Lock()

    def update(self, pose: Pose, now: float) -> None:
        """Called from a callback thread: a dict write, nothing else."""
        if pose.id != self.own_id:
            with self._lock:
                self._latest[pose.id] = (pose, now)

    def fresh(self, now: float) -> dict[str, Pose]:
        """Poses younger than stale_s; older entries are dropped."""
        with self._lock:
            stale = [k for k, (_, t) in self._latest.items() if now - t > self.stale_s]
            for k in stale:
                del self._latest[k]
            return {k: p for k, (p, _) in self._latest.items()}


def snapshot_view(task: Task, roster: Roster, i: int, pos: np.ndarray, vel: np.ndarray,
                  env: dict[str, np.ndarray] | None) -> LocalView:
    """Robot i's view of a lockstep snapshot pos, vel (N, 2): every other robot is a candidate,
    in roster order (so nearest-neighbour ties resolve as in the batch engine)."""
    N = len(roster.ids)
    valid = np.ones(N, dtype=bool)
    valid[i] = False
    return task.view(i, pos[i], vel[i], np.arange(N), pos, vel, valid, env)


def table_view(task: Task, roster: Roster, i: int, own: Pose, neighbours: dict[str, Pose],
               env: dict[str, np.ndarray] | None) -> LocalView:
    """Robot i's view in real time from its own pose and the fresh neighbour poses (roster order;
    robots outside the roster are ignored)."""
    known = sorted((j, p) for k, p in neighbours.items()
                   if k != own.id and (j := roster.get(k)) is not None)
    nb_pos = np.array([p.pos for _, p in known], dtype=float).reshape(-1, 2)
    nb_vel = np.array([p.vel for _, p in known], dtype=float).reshape(-1, 2)
    return task.view(i, np.array(own.pos), np.array(own.vel), np.array([j for j, _ in known], dtype=int),
                     nb_pos, nb_vel, np.ones(len(known), dtype=bool), env)

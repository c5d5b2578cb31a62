"""Scoring candidate P: the mean cost over a fixed set of spawns (common random numbers).

Every candidate of a tune is scored on the same seeds, so differences between candidates are
differences of P, not of luck. Two engines behind one interface:

- ``BatchEvaluator``: all candidates x all spawns in one vectorised batch-engine run;
- ``DistributedEvaluator``: lockstep episodes through a running swarm of robot processes, the
  candidate set on the agents for each episode (the processes stay up between evaluations).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lcv.controller import Controller
from lcv.tasks.base import Task
from lcv.world import batch, cluster

from .episodes import result_from_reply


@dataclass
class Evaluation:
    """cost: mean over episodes; cost_std; costs (E,); terms: mean per term; metrics of the
    first episode; eval_s: wall time spent on this candidate's episodes. failed: why the
    candidate could not be scored (its cost is then NaN and no optimizer hears of it); extra:
    what the trial log keeps beside (a lab's sim cost, its folders, robot time)."""

    cost: float
    cost_std: float
    costs: list[float]
    terms: dict[str, float]
    metrics: dict
    eval_s: float
    failed: str | None = None
    extra: dict = field(default_factory=dict)


class Evaluator(Protocol):
    engine: str
    seeds: tuple[int, ...]

    def evaluate(self, Ps: np.ndarray) -> list[Evaluation]: ...


def _summarise(task: Task, costs: np.ndarray, terms: dict[str, np.ndarray], traj0, eval_s: float) -> Evaluation:
    return _evaluation(costs, terms, task.metrics(traj0) if traj0 is not None else {}, eval_s)


def _evaluation(costs: np.ndarray, terms: dict[str, np.ndarray], metrics: dict, eval_s: float) -> Evaluation:
    return Evaluation(
        cost=float(costs.mean()),
        cost_std=float(costs.std()),
        costs=[float(c) for c in costs],
        terms={k: float(np.mean(v)) for k, v in terms.items()},
        metrics=metrics,
        eval_s=eval_s,
    )


class BatchEvaluator:
    engine = "batch"

    def __init__(self, task: Task, base: Controller, order: str, seeds, workers: int | None = None):
        self.task, self.base, self.order, self.seeds = task, base, order, tuple(int(s) for s in seeds)
        self.workers = workers
        self._pos0, self._vel0 = batch.spawns(task, self.seeds)

    def evaluate(self, Ps: np.ndarray) -> list[Evaluation]:
        t0 = time.perf_counter()
        client = cluster.current()
        if client is not None:  # a Dask cluster in use: one task per candidate
            parts = cluster.score_candidates(client, self.task, self.base, self._pos0, self._vel0, Ps, self.order)
            each = (time.perf_counter() - t0) / len(Ps)
            return [_evaluation(costs, terms, metrics, each) for costs, terms, metrics in parts]
        K, E = len(Ps), len(self.seeds)
        P = np.repeat(Ps, E, axis=0)  # row k * E + e: candidate k, spawn e
        pos0, vel0 = np.tile(self._pos0, (K, 1, 1)), np.tile(self._vel0, (K, 1, 1))
        res = batch.run_parallel(
            self.task, self.base, pos0, vel0, P=P, order=self.order, workers=self.workers, record=True
        )
        each = (time.perf_counter() - t0) / K
        out = []
        for k in range(K):
            rows = slice(k * E, (k + 1) * E)
            out.append(
                _summarise(
                    self.task,
                    res.costs[rows],
                    {t: v[rows] for t, v in res.cost_terms.items()},
                    res.trajectory(self.task, k * E),
                    each,
                )
            )
        return out


class DistributedEvaluator:
    engine = "distributed"

    def __init__(self, swarm, base: Controller, order: str, seeds):
        self.swarm, self.base, self.order = swarm, base, order
        self.task = swarm.task
        self.seeds = tuple(int(s) for s in seeds)

    def evaluate(self, Ps: np.ndarray) -> list[Evaluation]:
        out = []
        for P in Ps:
            t0 = time.perf_counter()
            c = self.base.with_P(P)
            results = [
                result_from_reply(
                    self.task, c, self.swarm.run_episode(order=self.order, seed=s, controller=c), self.order, s
                )
                for s in self.seeds
            ]
            costs = np.array([r.cost for r in results])
            terms = {t: np.array([r.cost_terms[t] for r in results]) for t in results[0].cost_terms}
            out.append(_summarise(self.task, costs, terms, results[0].trajectory, time.perf_counter() - t0))
        return out

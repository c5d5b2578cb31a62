"""Monte Carlo baselines: random P, every entry uniform in [low, high], in the batch engine."""

from __future__ import annotations

import time

import numpy as np

from lcv.controller import Controller
from lcv.errors import UserError
from lcv.tasks.base import Task
from lcv.world import batch

PERCENTILES = (1, 5, 25, 50, 75, 95, 99)


def random_P(rng: np.random.Generator, trials: int, shape: tuple[int, int], low: float, high: float) -> np.ndarray:
    """(trials, m, n) parameter sets, each entry uniform in [low, high]."""
    return rng.uniform(low, high, size=(trials,) + shape)


def montecarlo(
    task: Task,
    controller: Controller,
    trials: int,
    low: float,
    high: float,
    seed: int = 0,
    order: str = "sequential",
    threshold: float | None = None,
    workers: int | None = None,
) -> tuple[dict, np.ndarray]:
    """Evaluate ``trials`` random P on one spawn (from ``seed``). Returns (summary, costs)."""
    if task.cost is None:
        raise UserError(f"task '{task.id}' has no cost, so random parameter sets cannot be scored")
    if trials < 1:
        raise UserError(f"--trials must be at least 1, got {trials}")
    if not low < high:
        raise UserError(f"bounds: low ({low}) must be below high ({high})")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    P = random_P(rng, trials, controller.shape, low, high)
    # the controller's own P rides along as one more row (rows are independent: the same cost as
    # a run of its own)
    P = np.concatenate([P, controller.P_array[None]])
    pos0, vel0 = (np.repeat(a, trials + 1, axis=0) for a in batch.spawns(task, [seed]))
    every = batch.run_parallel(task, controller, pos0, vel0, P=P, order=order, workers=workers).costs
    assert every is not None  # the task has a cost (checked above)
    costs, preset = every[:trials], every[trials]
    wall = time.perf_counter() - t0
    threshold = float(preset) if threshold is None else threshold
    best = int(np.argmin(costs))
    summary = {
        "task": task.id,
        "engine": "batch",
        "order": order,
        "seed": seed,
        "trials": trials,
        "low": low,
        "high": high,
        "min": float(costs.min()),
        "median": float(np.median(costs)),
        "mean": float(costs.mean()),
        "max": float(costs.max()),
        "percentiles": {str(p): float(v) for p, v in zip(PERCENTILES, np.percentile(costs, PERCENTILES))},
        "threshold": threshold,
        "fraction_below_threshold": float(np.mean(costs < threshold)),
        "preset_cost": float(preset),
        "best_P": P[best].tolist(),
        "wall_s": round(wall, 4),
    }
    return summary, costs

"""Episodes and their results: one JSON shape for every engine.

An engine turns (task, controller, order, seed) into a Trajectory and its cost; this module holds
the batch engine's episode, the result record, and the writer of a run's output folder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lcv import wire
from lcv.controller import Controller
from lcv.errors import EpisodeError
from lcv.files import to_builtin, write_json
from lcv.tasks.base import Task, Trajectory, sum_over_ticks, total_cost
from lcv.world import batch


@dataclass
class EpisodeResult:
    """One episode. cost: total (None for a task without a cost); cost_terms: term -> total."""

    task: Task
    controller: Controller
    engine: str
    order: str
    seed: int
    trajectory: Trajectory
    cost: float | None
    cost_terms: dict[str, float]
    wall_s: float
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "task": self.task.id,
            "scenario": self.task.scenario.to_json(),
            "engine": self.engine,
            "order": self.order,
            "seed": self.seed,
            "steps": self.trajectory.steps,
            "cost": self.cost,
            "cost_terms": self.cost_terms,
            "metrics": self.task.metrics(self.trajectory),
            "params_digest": self.controller.digest(),
            "P": [list(row) for row in self.controller.P],
            "wall_s": round(self.wall_s, 4),
            **self.extra,
        }


def batch_episode(
    task: Task,
    controller: Controller,
    order: str = "sequential",
    seed: int = 0,
    steps: int | None = None,
    switches: dict | None = None,
) -> EpisodeResult:
    """One recorded episode in the batch engine."""
    t0 = time.perf_counter()
    pos0, vel0 = batch.spawns(task, [seed])
    res = batch.run(task, controller, pos0, vel0, order=order, steps=steps, record=True, switches=switches)
    return EpisodeResult(
        task=task,
        controller=controller,
        engine="batch",
        order=order,
        seed=seed,
        trajectory=res.trajectory(task),
        cost=None if res.cost is None else float(res.cost[0]),
        cost_terms={k: float(v[0]) for k, v in res.cost_terms.items()},
        wall_s=time.perf_counter() - t0,
        # per robot, commands its geofence held (as the robot's envelope would: see world.tick)
        extra={} if task.geofence_m is None or res.state is None else {"geofence_held": res.state.fenced[0].tolist()},
    )


def write_run(result: EpisodeResult, out: str | Path, switches=()) -> dict:
    """Write result.json, trajectory.png, trajectory.npz and recording.mcap (the run with its
    scene, for Foxglove and ``lcv report``) into ``out``; return the JSON."""
    from lcv.config import controller_to_dict
    from lcv.world.recording import lcv_version, write_trajectory

    from .pictures import trajectory_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = to_builtin(result.to_json())
    title = f"{result.task.id} ({result.engine}, {result.order}, seed {result.seed})"
    if result.cost is not None:
        title += f": cost {result.cost:.3f}"
    data["picture"] = str(trajectory_png(result.trajectory, out / "trajectory.png", title, switches))
    versions = [(int(v[0]), int(v[2])) for v in result.extra.get("versions", [])]
    write_trajectory(
        out / "recording.mcap",
        result.trajectory,
        {
            "task": result.task.id,
            "scenario": result.task.scenario.to_json(),
            "engine": result.engine,
            "order": result.order,
            "seed": result.seed,
            "controller": controller_to_dict(result.controller),
            "lcv": lcv_version(),
            "title": title,
            "switches": [int(k) for k in switches],
        },
        versions=versions,
    )
    arrays = {
        "pos": result.trajectory.pos,
        "vel": result.trajectory.vel,
        **{f"env_{k}": v for k, v in result.trajectory.env.items()},
    }
    np.savez_compressed(out / "trajectory.npz", **arrays)  # type: ignore[arg-type]  # numpy's stub
    write_json(out / "result.json", data)
    return data


def result_from_reply(task: Task, controller: Controller, reply: wire.RunReply, order: str, seed: int):
    """A RunReply as the tuner's EpisodeResult (the batch engine's JSON shape)."""
    if not reply.ok:
        raise EpisodeError(f"episode failed: {reply.error}")
    traj = Trajectory(
        task=task,
        pos=np.array(reply.pos),
        vel=np.array(reply.vel),
        env={k: np.array(v) for k, v in reply.env.items()},
        cost_terms={k: np.array(v) for k, v in reply.terms.items()},
    )
    terms = {k: sum_over_ticks(v) for k, v in reply.terms.items()}
    return EpisodeResult(
        task=task,
        controller=controller,
        engine="distributed",
        order=order,
        seed=seed,
        trajectory=traj,
        cost=total_cost(terms),
        cost_terms=terms,
        wall_s=reply.wall_s,
        extra={"versions": [list(v) for v in reply.versions], "speed_clamped": list(reply.clamped)},
    )

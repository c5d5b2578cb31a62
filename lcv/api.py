"""The Python API: what the ``lcv`` command does, as functions and objects a script can use.

``import lcv`` gives these names (``lcv/__init__.py`` loads this module on first use, so a robot's
agent, which imports ``lcv.agent``, never pays for it). Shapes: a task of N robots, a controller
of m vectors and n scalars, P is (m, n); positions and velocities are [m] and [m/s] in the world
frame; a trajectory is (T+1, N, 2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import config as _config
from . import tasks as _tasks
from .controller import Controller
from .errors import EpisodeError, UserError
from .extras import require
from .tasks.base import Task, TaskDef, Trajectory

ORDERS = ("sequential", "synchronous")
ENGINES = ("batch", "distributed")


# --- tasks and controllers -------------------------------------------------------------------------
def task(name: str, **scenario: Any) -> Task:
    """A task by name or versioned id, with scenario parameters over its defaults, e.g.
    ``lcv.task("antipodal")`` or ``lcv.task("cohesion", robots=30, sensing_m=10)``."""
    return _tasks.make(name, scenario or None)


def list_tasks() -> list[str]:
    """The registered tasks' names (built-in and plug-ins)."""
    return _tasks.names()


def load_controller(source: Task | str | Path | Mapping, base: Controller | None = None) -> Controller:
    """A controller: a task's hand-tuned preset (a Task), a params TOML file (a path), or a table
    as in such a file (a mapping; over ``base``, or the preset of the task named in it)."""
    if isinstance(source, Task):
        return source.preset
    if isinstance(source, Mapping):
        return _config.controller_from_dict(dict(source), base=base)
    return _config.load_controller(source, base=base)


def _resolve(t: Task | str) -> Task:
    return t if isinstance(t, Task) else task(t)


def _with(t: Task, c: Controller | Mapping | str | Path | None) -> Controller:
    if c is None:
        return t.preset
    c = c if isinstance(c, Controller) else load_controller(c, base=t.preset)
    return t.check_controller(c, "controller")


def _check_choice(value: str, choices: Sequence[str], what: str) -> None:
    if value not in choices:
        raise UserError(f"{what} {value!r}: choose one of {', '.join(choices)}")


# --- one episode -----------------------------------------------------------------------------------
@dataclass
class Episode:
    """One episode's result. cost: the task's total cost (None for a task without one);
    cost_terms: term -> total; metrics: the task's metrics (completed, min separation ...);
    trajectory.pos and .vel: (T+1, N, 2) [m], [m/s]; wall_s: how long it took [s]."""

    task: Task
    controller: Controller
    engine: str
    order: str
    seed: int
    cost: float | None
    cost_terms: dict[str, float]
    metrics: dict[str, Any]
    trajectory: Trajectory
    wall_s: float
    _result: Any = field(repr=False, default=None)

    def to_json(self) -> dict:
        """The same record as ``result.json`` of ``lcv run``."""
        return self._result.to_json()

    def save(self, out: str | Path) -> dict:
        """Write result.json, trajectory.png, trajectory.npz and recording.mcap into ``out``."""
        require("viz", "record", what="Episode.save")
        from .tuner.episodes import write_run

        return write_run(self._result, out)


def _episode(result) -> Episode:
    return Episode(
        task=result.task,
        controller=result.controller,
        engine=result.engine,
        order=result.order,
        seed=result.seed,
        cost=result.cost,
        cost_terms=dict(result.cost_terms),
        metrics=result.task.metrics(result.trajectory),
        trajectory=result.trajectory,
        wall_s=result.wall_s,
        _result=result,
    )


def run_episode(
    task: Task | str,
    controller: Controller | Mapping | str | Path | None = None,
    *,
    engine: str = "batch",
    order: str = "sequential",
    seed: int = 0,
    steps: int | None = None,
) -> Episode:
    """One episode of ``task`` under ``controller`` (default: the task's preset).

    engine: "batch" (in this process, vectorised) or "distributed" (a world and one OS process
    per robot over Zenoh, lockstep; the same trajectory to the last bit). order: "sequential"
    (the paper's) or "synchronous". seed: the spawn. steps: ticks (default: the task's)."""
    _check_choice(engine, ENGINES, "engine")
    _check_choice(order, ORDERS, "order")
    t = _resolve(task)
    c = _with(t, controller)
    if engine == "batch":
        from .tuner.episodes import batch_episode

        return _episode(batch_episode(t, c, order=order, seed=seed, steps=steps))
    from .deploy.local import distributed_episode

    return _episode(distributed_episode(t, c, order=order, seed=seed, steps=steps, quiet=True))


def _on(cluster):
    """The Dask cluster to run on: a ``distributed.Client``, an address, or None ($LCV_CLUSTER,
    else this machine)."""
    from .world import cluster as clusters

    if cluster is None or isinstance(cluster, str):
        return clusters.use(cluster)
    return clusters.use(client=cluster)


# --- Monte Carlo -----------------------------------------------------------------------------------
@dataclass
class MonteCarlo:
    """Random parameter sets scored in the batch engine. costs: (trials,); best_P: (m, n), the
    cheapest set; percentiles: {"1": ..., "50": ..., "99": ...}; preset_cost: the controller's own."""

    task: Task
    costs: np.ndarray
    best_P: np.ndarray
    percentiles: dict[str, float]
    preset_cost: float
    summary: dict

    @property
    def min(self) -> float:
        return float(self.costs.min())

    @property
    def median(self) -> float:
        return float(np.median(self.costs))


def monte_carlo(
    task: Task | str,
    trials: int = 10000,
    low: float = -1.0,
    high: float = 1.0,
    *,
    controller: Controller | None = None,
    seed: int = 0,
    order: str = "sequential",
    cluster=None,
) -> MonteCarlo:
    """``trials`` random P, every entry uniform in [low, high], each scored on the spawn of
    ``seed`` (the paper's baseline: antipodal, 10000 trials in [-1, 1]). cluster: a
    ``distributed.Client`` or an address (``local:N``, ``tcp://...``, ``tls://...``) to run the
    episodes on, with the same numbers (default: ``$LCV_CLUSTER``, else this machine)."""
    from .tuner.montecarlo import montecarlo

    _check_choice(order, ORDERS, "order")
    t = _resolve(task)
    with _on(cluster):
        summary, costs = montecarlo(t, _with(t, controller), trials, low, high, seed=seed, order=order)
    return MonteCarlo(
        task=t,
        costs=costs,
        best_P=np.array(summary["best_P"]),
        percentiles=summary["percentiles"],
        preset_cost=summary["preset_cost"],
        summary=summary,
    )


# --- tuning ----------------------------------------------------------------------------------------
@dataclass
class Tuned:
    """A finished tune. best: the best controller found; best_cost its cost; trials: every
    evaluation as in trials.jsonl (x, P, cost, metrics ...); out: the tune's folder."""

    task: Task
    best: Controller
    best_cost: float
    trials: list[dict]
    out: Path
    summary: dict


class Tuner:
    """Ask/tell over the entries of a task's P, for a loop of your own::

        tuner = lcv.Tuner("antipodal", calls=30)
        for _ in range(30):
            (c,) = tuner.ask()
            tuner.tell([c], [lcv.run_episode("antipodal", c).cost])
        tuner.best  # (controller, cost)

    optimizer: "bo" (a GP: from scratch, Thompson samples in a trust region around the best point;
    warm-started, expected improvement and a late refinement of the best), "random" or "cmaes";
    bounds: (low, high) of every entry; calls: the budget (BO's late refinement plans on it);
    initial: BO's space-filling initial design; controller: the base (default the task's preset),
    whose P starts the search when ``warm_start``."""

    def __init__(
        self,
        task: Task | str,
        *,
        optimizer: str = "bo",
        bounds: tuple[float, float] = (-1.0, 1.0),
        calls: int = 30,
        initial: int = 10,
        seed: int = 0,
        controller: Controller | None = None,
        warm_start: bool = False,
    ):
        require("tune", what="lcv.Tuner")
        from .tuner import optimizers
        from .tuner.space import full_space

        self.task = _resolve(task)
        self.space = full_space(_with(self.task, controller), *bounds)
        optimizers.check_budget(optimizer, calls, initial)
        self._opt = optimizers.make(
            optimizer,
            self.space,
            seed,
            initial,
            bo_profile=optimizers.bo_profile_for(optimizers.AUTO, warm_start),
            x0=self.space.from_P(self.space.base.P) if warm_start else None,
            calls=calls,
        )
        self.told: list[tuple[Controller, float]] = []

    def ask(self, n: int = 1) -> list[Controller]:
        """n controllers to evaluate next (the base controller with proposed P)."""
        return [self.space.base.with_P(self.space.to_P(x)) for x in self._opt.ask(n)]

    def tell(self, controllers: Sequence[Controller], costs: Sequence[float]) -> None:
        """The costs of controllers asked for (lower is better)."""
        if len(controllers) != len(costs):
            raise UserError(f"tell: {len(controllers)} controllers but {len(costs)} costs")
        xs = [self.space.from_P(c.P) for c in controllers]
        self._opt.tell(xs, [float(c) for c in costs])
        self.told += list(zip(controllers, map(float, costs)))

    @property
    def best(self) -> tuple[Controller, float]:
        """The best (controller, cost) told so far."""
        if not self.told:
            raise UserError("nothing told yet")
        return min(self.told, key=lambda t: t[1])


def tune(
    task: Task | str,
    *,
    optimizer: str = "bo",
    calls: int = 30,
    initial: int = 10,
    bounds: tuple[float, float] = (-1.0, 1.0),
    episodes: int = 1,
    seed: int = 0,
    order: str = "sequential",
    controller: Controller | None = None,
    warm_start: bool = False,
    out: str | Path | None = None,
    progress: bool = False,
    cluster=None,
    parallel: int = 1,
) -> Tuned:
    """Tune P to a budget of ``calls`` evaluations in the batch engine, each the mean cost over
    ``episodes`` spawns (seeds 0..episodes-1); ``parallel``: points proposed per round and
    evaluated together. Writes tune.json, trials.jsonl and best.toml into
    ``out`` (default: a fresh folder under out/), as ``lcv tune`` does; resumable with the CLI.
    cluster: as for ``monte_carlo`` (the evaluations' episodes on a Dask cluster, same trials)."""
    require("tune", what="lcv.tune")
    from .deploy.tune_cli import episode_seeds
    from .tuner.evaluate import BatchEvaluator
    from .tuner.outputs import output_dir
    from .tuner.space import full_space
    from .tuner.tune import read_trials
    from .tuner.tune import tune as run_tune

    _check_choice(order, ORDERS, "order")
    t = _resolve(task)
    base = _with(t, controller)
    folder = output_dir(None if out is None else str(out), Path(f"out/tune-{t.name}-{optimizer}-s{seed}"), False)
    evaluator = BatchEvaluator(t, base, order, episode_seeds(t, episodes, 0))
    with _on(cluster):
        summary = run_tune(
            t,
            full_space(base, *bounds),
            optimizer,
            evaluator,
            folder,
            calls=calls,
            initial=initial,
            seed=seed,
            order=order,
            show_progress=progress,
            warm_start=warm_start,
            parallel=parallel,
        )
    return Tuned(
        task=t,
        best=base.with_P(summary["best_P"]),
        best_cost=summary["best_cost"],
        trials=read_trials(Path(summary["trials"])),
        out=folder,
        summary=summary,
    )


# --- a swarm of processes --------------------------------------------------------------------------
class Swarm:
    """A world and one process per robot on this machine, over Zenoh with mutual TLS and throwaway
    identities (``secure=False``: plain TCP). A context manager::

        with lcv.Swarm("antipodal") as swarm:
            swarm.run_episode().cost           # one lockstep episode through the processes
            swarm.set_params({"P": [...]})      # hot-swap every robot's P
            swarm.estop(); swarm.release()      # the latching e-stop

    realtime: the world streams poses at 1/dt (or ``rate_hz``) instead of serving episodes, for
    ``duration_s`` (None: until the swarm stops)."""

    def __init__(
        self,
        task: Task | str,
        controller: Controller | None = None,
        *,
        realtime: bool = False,
        rate_hz: float | None = None,
        duration_s: float | None = None,
        secure: bool = True,
        log_dir: str | Path | None = None,
        out: str | Path | None = None,
    ):
        from .deploy.local import LocalSwarm

        self.task = _resolve(task)
        self.controller = _with(self.task, controller)
        world_args: list[str] = []
        if realtime:
            if out is not None:
                require("record", what="lcv.Swarm(out=...)")
                world_args += ["--out", str(out)]
            world_args += [f"--{k}={v}" for k, v in (("rate", rate_hz), ("duration", duration_s)) if v is not None]
        self._params_file = None
        params = None
        if controller is not None:
            import tempfile

            from .config import dumps_controller

            self._params_file = tempfile.NamedTemporaryFile("w", suffix=".toml", prefix="lcv-params-", delete=False)
            self._params_file.write(dumps_controller(self.controller))
            self._params_file.close()
            params = self._params_file.name
        self._swarm = LocalSwarm(
            self.task,
            params=params,
            realtime=realtime,
            world_args=tuple(world_args),
            secure=secure,
            log_dir=None if log_dir is None else Path(log_dir),
            say=lambda *a, **k: None,
        )

    @property
    def name(self) -> str:
        """The swarm's name (its keys live under lcv/<name>/; ``lcv status --swarm NAME``)."""
        return self._swarm.swarm

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(self._swarm.ids)

    def start(self, timeout_s: float = 60.0) -> Swarm:
        self._swarm.start(timeout_s)
        return self

    def stop(self) -> None:
        """Stop every process (SIGTERM, then SIGKILL after a grace period)."""
        self._swarm.stop()
        if self._params_file is not None:
            Path(self._params_file.name).unlink(missing_ok=True)
            self._params_file = None

    def __enter__(self) -> Swarm:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()

    def run_episode(
        self, order: str = "sequential", seed: int = 0, steps: int | None = None, controller: Controller | None = None
    ) -> Episode:
        """One lockstep episode through the robot processes (not in real time)."""
        from .tuner.episodes import result_from_reply

        if self._swarm.realtime:
            raise UserError("run_episode: this swarm runs in real time; episodes are lockstep")
        _check_choice(order, ORDERS, "order")
        c = self.controller if controller is None else _with(self.task, controller)
        reply = self._swarm.run_episode(order=order, seed=seed, steps=steps, controller=c)
        return _episode(result_from_reply(self.task, c, reply, order, seed))

    def set_params(
        self,
        params: Controller | Mapping,
        robots: Sequence[str] | None = None,
        group: int | None = None,
        at_tick: int | None = None,
        timeout_s: float = 10.0,
    ) -> dict:
        """Hot-swap P (``{"P": [[...]]}``), any part of the controller, or a whole Controller on the
        running robots (all, or ``robots`` / ``group``; now, or ``at_tick``). Returns who applied it
        ({"version", "applied": {id: tick}, "rejected": {id: reason}, "silent": [ids], ...})."""
        from .config import controller_to_dict
        from .deploy.params import send_update

        table = controller_to_dict(params) if isinstance(params, Controller) else dict(params)
        return send_update(
            self._swarm.client,
            self.name,
            table,
            robots=None if robots is None else tuple(robots),
            group=group,
            at_tick=at_tick,
            timeout_s=timeout_s,
            until="accepted" if at_tick is not None else "applied",
        )

    def estop(self, reason: str = "lcv.Swarm.estop") -> dict:
        """Engage the latching e-stop: every robot commands zero until ``release``. Returns
        {"robots": [ids], "confirmed": {id: seconds}, "unconfirmed": [ids]}: unconfirmed, the robots
        alive that did not report the stop (hung, cut off)."""
        from .deploy.estop import set_estop

        return set_estop(self._swarm.client, self.name, True, reason)

    def release(self, reason: str = "lcv.Swarm.release") -> dict:
        """Release the e-stop (the operator's call, as ``lcv estop release``)."""
        from .deploy.estop import set_estop

        return set_estop(self._swarm.client, self.name, False, reason)

    def status(self) -> dict:
        """What ``lcv status`` shows: every robot's liveliness, parameter version, e-stop, speed,
        counters; the world's tick and rate."""
        from .deploy.status import snapshot

        return snapshot(self._swarm.client, self._swarm.keys)

    def robot(self, rid: str):
        """A robot's live state (``wire.Status``: version, digest, estopped, group ...)."""
        from .deploy.params import robot_states

        states = robot_states(self._swarm.client, self._swarm.keys)
        if rid not in states:
            raise EpisodeError(f"robot {rid} did not answer (live: {', '.join(sorted(states)) or 'none'})")
        return states[rid]


__all__ = [
    "Controller",
    "Episode",
    "MonteCarlo",
    "Swarm",
    "Task",
    "TaskDef",
    "Tuned",
    "Tuner",
    "list_tasks",
    "load_controller",
    "monte_carlo",
    "run_episode",
    "task",
    "tune",
]

"""lcv-swarm: decentralised multi-robot control by a linear combination of vectors.

Each robot measures scalars S and vectors V from what it senses and moves with
``v = sum_j (P @ S)_j V_j`` (Jacobs et al., 2022); P is hand-tuned or found by Bayesian
optimization. The Python API, in short::

    import lcv

    ep = lcv.run_episode("antipodal")                 # one episode, batch engine
    ep.cost, ep.metrics["completed"]                  # 265.381..., True
    mc = lcv.monte_carlo("antipodal", trials=1000)    # random P in [-1, 1]
    best = lcv.tune("antipodal", calls=30)            # Bayesian optimization of P
    with lcv.Swarm("antipodal") as swarm:             # a world and one process per robot
        swarm.set_params({"P": best.best.P})          # hot-swap while it runs
        swarm.estop()

The names below load on first use: a robot's agent imports ``lcv.agent`` and pays for none of
them. The roles (``lcv.agent``, ``lcv.world``, ``lcv.tuner``, ``lcv.deploy``, ``lcv.transport``)
are subpackages; the core modules (``lcv.controller``, ``lcv.tasks``, ``lcv.wire`` ...) are pure
numpy and know nothing of processes or networks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .errors import ConfigError, EpisodeError, LcvError, TransportError, UnknownNameError, UserError, WireError

#: public name -> the module that defines it (loaded when the name is first read)
_LAZY = {
    # tasks and controllers
    "task": "lcv.api",
    "list_tasks": "lcv.api",
    "load_controller": "lcv.api",
    "Task": "lcv.api",
    "TaskDef": "lcv.api",
    "Controller": "lcv.api",
    "register_task": "lcv.tasks",
    # running
    "run_episode": "lcv.api",
    "monte_carlo": "lcv.api",
    "Swarm": "lcv.api",
    # tuning
    "tune": "lcv.api",
    "Tuner": "lcv.api",
    # results
    "Episode": "lcv.api",
    "MonteCarlo": "lcv.api",
    "Tuned": "lcv.api",
    "Trajectory": "lcv.tasks.base",
}

__all__ = [
    # tasks and controllers
    "task",
    "list_tasks",
    "load_controller",
    "Task",
    "TaskDef",
    "Controller",
    "register_task",
    # running: one episode (either engine), Monte Carlo, a swarm of processes
    "run_episode",
    "monte_carlo",
    "Swarm",
    # tuning: to a budget, or ask/tell
    "tune",
    "Tuner",
    # results
    "Episode",
    "MonteCarlo",
    "Tuned",
    "Trajectory",
    # errors: every one raised on purpose is an LcvError; a UserError is bad input (exit code 2)
    "LcvError",
    "UserError",
    "ConfigError",
    "UnknownNameError",
    "EpisodeError",
    "TransportError",
    "WireError",
    "__version__",
]


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("lcv-swarm")
        except PackageNotFoundError:  # a source tree that was never installed
            return "0+unknown"
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'lcv' has no attribute {name!r}")
    import importlib

    attr = "register" if name == "register_task" else name
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:
    from .api import (
        Controller,
        Episode,
        MonteCarlo,
        Swarm,
        Task,
        TaskDef,
        Tuned,
        Tuner,
        list_tasks,
        load_controller,
        monte_carlo,
        run_episode,
        task,
        tune,
    )
    from .tasks import register as register_task
    from .tasks.base import Trajectory

    __version__: str

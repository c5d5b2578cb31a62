"""The task registry: versioned ids (``antipodal-v0``); a bare name means its latest version.

A task is a ``TaskDef``: named scenario parameters with the paper's values as defaults, and a
build function. ``get(name)`` is the task with its defaults; ``make(name, settings)`` one with
other values (``--robots``, ``--set``, ``--scenario``). Tasks from outside this package register
themselves with ``register`` from a module named on the command line (``--task-module``, also
read from ``LCV_TASK_MODULES`` so that child processes see the same tasks) or through the entry
point group ``lcv.tasks`` of an installed package (each entry point names a TaskDef).
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from typing import Any

from ..config import load_controller
from ..controller import Controller
from ..errors import ConfigError, UserError, unknown
from ..scenario import parse_sets, read_scenario_file
from . import antipodal, cohesion, flocking, foraging, pattern
from .base import Task, TaskDef

ENTRY_POINT_GROUP = "lcv.tasks"
MODULES_ENV = "LCV_TASK_MODULES"
REGISTRY: dict[str, TaskDef] = {}
_loaded_outside = False


def register(defn: TaskDef) -> TaskDef:
    """Add a task definition; a ConfigError if its id is taken by another definition or is not
    of the form ``name-vN``."""
    name, sep, version = defn.id.rpartition("-v")
    if not (sep and name and version.isdigit()):
        raise ConfigError(f"task id {defn.id!r} must be name-vN (e.g. mytask-v0)")
    old = REGISTRY.get(defn.id)
    if old is not None and old is not defn:
        raise ConfigError(f"task id {defn.id} is registered twice")
    REGISTRY[defn.id] = defn
    return defn


for _defn in (flocking.TASK, cohesion.TASK, pattern.TASK, antipodal.TASK, foraging.TASK, antipodal.LAB):
    register(_defn)


def load_modules(modules: list[str] | tuple[str, ...] = ()) -> None:
    """Import task modules (each calls ``register``), and remember them in the environment for
    the processes this one starts."""
    listed = [m for m in os.environ.get(MODULES_ENV, "").split(",") if m]
    for m in modules:
        if m not in listed:
            listed.append(m)
    for m in listed:
        try:
            importlib.import_module(m)
        except ImportError as e:
            raise UserError(f"--task-module {m}: cannot import it ({e})") from None
    if listed:
        os.environ[MODULES_ENV] = ",".join(listed)


def _load_outside() -> None:
    """Tasks of installed packages (entry points) and of LCV_TASK_MODULES, once."""
    global _loaded_outside
    if _loaded_outside:
        return
    _loaded_outside = True
    load_modules()
    from importlib.metadata import entry_points  # here: an agent names its task by id and never scans

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            defn = ep.load()
        except Exception as e:  # a broken plug-in must not take the built-in tasks with it
            raise UserError(
                f"entry point {ep.name} = {ep.value} (group {ENTRY_POINT_GROUP}): "
                f"cannot load it ({type(e).__name__}: {e})"
            ) from None
        if not isinstance(defn, TaskDef):
            raise UserError(f"entry point {ep.name} = {ep.value}: expected a TaskDef, got {type(defn).__name__}")
        register(defn)


def definition(name: str) -> TaskDef:
    """A task definition by id (``antipodal-v0``) or bare name (latest version)."""
    if name not in REGISTRY:
        _load_outside()
    if name in REGISTRY:
        return REGISTRY[name]
    versions = [t for t in REGISTRY.values() if t.name == name]
    if versions:
        return max(versions, key=lambda t: int(t.id.rsplit("-v", 1)[1]))
    choices = list(REGISTRY) + sorted({t.name for t in REGISTRY.values()})
    raise unknown("task", name, choices)


def get(name: str) -> Task:
    """The task ``name`` with its default scenario (the paper's values)."""
    return definition(name).default


def make(name: str, settings: Mapping[str, Any] | None = None, where: Mapping[str, str] | None = None) -> Task:
    """The task ``name`` with scenario settings (name -> value or text)."""
    return definition(name).make(settings, where)


def names() -> list[str]:
    """Bare names of all tasks, in registry order."""
    _load_outside()
    return list(dict.fromkeys(t.name for t in REGISTRY.values()))


def definitions() -> list[TaskDef]:
    _load_outside()
    return list(REGISTRY.values())


# --- the command line's view of a scenario ---------------------------------------------------------
def add_scenario_arguments(p) -> None:
    """``--robots``, ``--set`` and ``--scenario`` (every command that builds a task)."""
    g = p.add_argument_group("scenario (see 'lcv tasks show TASK' for the parameters)")
    g.add_argument("--robots", type=int, metavar="N", help="number of robots (default: the task's)")
    g.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        dest="settings",
        help="set a scenario parameter (repeatable)",
    )
    g.add_argument("--scenario", metavar="FILE.toml", help="scenario parameters from a TOML file")


def task_from_args(
    args, name: str | None = None, defaults: Mapping[str, Any] | None = None, defaults_from: str = ""
) -> Task:
    """The task named by ``args.task`` (or ``name``) with the scenario of ``args``: ``defaults``
    (e.g. a lab inventory's, read from ``defaults_from``), the file, then --robots, then --set
    (later wins)."""
    name = name or args.task
    settings: dict[str, Any] = dict(defaults or {})
    where: dict[str, str] = {k: defaults_from for k in settings}
    if getattr(args, "scenario", None):
        table = read_scenario_file(args.scenario)
        file_task = table.pop("task", None)
        if file_task is not None and definition(str(file_task)).id != definition(name).id:
            raise ConfigError(f"{args.scenario}: is a scenario of task {file_task}, not {name}")
        settings.update(table)
        where.update({k: args.scenario for k in table})
    if getattr(args, "robots", None) is not None:
        settings["robots"] = args.robots
        where["robots"] = "--robots"
    for k, v in parse_sets(getattr(args, "settings", None)).items():
        settings[k] = v
        where[k] = f"--set {k}"
    return make(name, settings, where)


def load_task_controller(task: Task, path: str | None) -> Controller:
    """The controller of a params file over the task's preset (the preset when ``path`` is None),
    checked against the task: a one-line ConfigError naming the file if it measures what the
    task lacks."""
    if not path:
        return task.preset
    return task.check_controller(load_controller(path, base=task.preset), str(path))


__all__ = [
    "MODULES_ENV",
    "REGISTRY",
    "Task",
    "TaskDef",
    "add_scenario_arguments",
    "definition",
    "definitions",
    "get",
    "load_modules",
    "load_task_controller",
    "make",
    "names",
    "register",
    "task_from_args",
]

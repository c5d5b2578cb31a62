"""The task registry: versioned ids (``antipodal-v0``); a bare name means its latest version."""

from __future__ import annotations

from ..errors import unknown
from . import antipodal, cohesion, flocking, foraging, pattern
from .base import Task

REGISTRY: dict[str, Task] = {
    t.id: t for t in (flocking.TASK, cohesion.TASK, pattern.TASK, antipodal.TASK, foraging.TASK)
}


def _version(task_id: str) -> int:
    return int(task_id.rsplit("-v", 1)[1])


def get(name: str) -> Task:
    """A task by id (``antipodal-v0``) or bare name (latest version); 'did you mean' if unknown."""
    if name in REGISTRY:
        return REGISTRY[name]
    versions = [t for t in REGISTRY.values() if t.name == name]
    if versions:
        return max(versions, key=lambda t: _version(t.id))
    choices = list(REGISTRY) + sorted({t.name for t in REGISTRY.values()})
    raise unknown("task", name, choices)


def names() -> list[str]:
    """Bare names of all tasks, in registry order."""
    return list(dict.fromkeys(t.name for t in REGISTRY.values()))


__all__ = ["REGISTRY", "Task", "get", "names"]

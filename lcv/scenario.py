"""Scenarios: a task's named parameters, with the paper's values as defaults.

A task declares its parameters (``Param``); a ``Scenario`` is one assignment of values to them.
Values come from the defaults, a scenario file (TOML, one key per parameter), ``--robots N`` and
``--set name=value``, in that order of precedence. A default may be derived from other values
(e.g. a spawn area that grows with the robot count); an explicit value always wins. Unknown
names and out-of-range values are ``ConfigError``s naming the parameter and where it was set.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .config import read_toml
from .errors import ConfigError, did_you_mean

Value = int | float | str | bool
KINDS: dict[type, str] = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


@dataclass(frozen=True)
class Param:
    """One scenario parameter.

    default: a value, or a function of the other values (a derived default; it may read the
    values of parameters declared before it). low / high: inclusive bounds (numbers);
    above: exclusive lower bound. choices: allowed values (strings).
    """

    name: str
    kind: type
    default: Value | Callable[[Mapping[str, Value]], Value]
    doc: str
    low: float | None = None
    high: float | None = None
    above: float | None = None
    choices: tuple[str, ...] | None = None

    def convert(self, raw: Any, where: str) -> Value:
        """A value of this parameter's kind from a TOML value or a command-line string."""
        value = raw
        if isinstance(raw, str) and self.kind is not str:
            value = _parse_text(raw, self.kind, f"{where}: {self.name}")
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if self.kind is bool or isinstance(value, bool):
            ok = isinstance(value, bool) and self.kind is bool
        else:
            ok = isinstance(value, self.kind)
        if not ok:
            raise ConfigError(f"{where}: {self.name} must be {KINDS[self.kind]}, got {raw!r}")
        self.check(value, where)
        return value

    def check(self, value: Value, where: str) -> None:
        name = f"{where}: {self.name} = {value!r}" if where else f"{self.name} = {value!r}"
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{name} is not a finite number")
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{name}: choose one of {', '.join(self.choices)}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if self.low is not None and value < self.low:
                raise ConfigError(f"{name}: must be at least {self.low:g}")
            if self.high is not None and value > self.high:
                raise ConfigError(f"{name}: must be at most {self.high:g}")
            if self.above is not None and value <= self.above:
                raise ConfigError(f"{name}: must be greater than {self.above:g}")


def _parse_text(text: str, kind: type, where: str) -> Value:
    t = text.strip()
    try:
        if kind is bool:
            if t.lower() in ("true", "yes", "1", "on"):
                return True
            if t.lower() in ("false", "no", "0", "off"):
                return False
            raise ValueError
        if kind is int:
            return int(t)
        return float(t)
    except ValueError:
        raise ConfigError(f"{where}: {text!r} is not {KINDS[kind]}") from None


@dataclass(frozen=True)
class Scenario:
    """The values in force for one task (every parameter, defaults included) and the ones that
    were set explicitly (``explicit``, what another process needs to rebuild the same task)."""

    values: Mapping[str, Value]
    explicit: Mapping[str, Value] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Value:
        return self.values[name]

    def to_json(self) -> dict[str, Value]:
        return dict(self.values)

    def argv(self) -> list[str]:
        """``--set name=value`` arguments that rebuild this scenario in another process."""
        out: list[str] = []
        for k, v in self.explicit.items():
            text = ("true" if v else "false") if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)
            out += ["--set", f"{k}={text}"]
        return out


def resolve(params: tuple[Param, ...], settings: Mapping[str, Any], where: Mapping[str, str], task_id: str) -> Scenario:
    """Every parameter's value: explicit settings first, then (derived) defaults in declaration
    order. ``where[name]`` says where a setting came from (for errors)."""
    by_name = {p.name: p for p in params}
    explicit: dict[str, Value] = {}
    for name, raw in settings.items():
        p = by_name.get(name)
        origin = where.get(name, "--set")
        if p is None:
            raise ConfigError(f"{origin}: task {task_id} has no parameter '{name}'{did_you_mean(name, by_name)}")
        explicit[name] = p.convert(raw, origin)
    values: dict[str, Value] = {}
    for p in params:
        if p.name in explicit:
            values[p.name] = explicit[p.name]
        else:
            values[p.name] = p.default(values) if callable(p.default) else p.default
            p.check(values[p.name], f"task {task_id} (derived default)")
    return Scenario(values=values, explicit=explicit)


def parse_sets(items: list[str] | None) -> dict[str, str]:
    """``["name=value", ...]`` from repeated ``--set``; a ConfigError for a malformed item."""
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--set {item!r}: expected name=value")
        out[name.strip()] = value
    return out


def read_scenario_file(path: str) -> dict[str, Any]:
    """A scenario file: one TOML key per parameter, and optionally ``task = "name"``."""
    table = read_toml(path)
    for k, v in table.items():
        if isinstance(v, (dict, list)):
            raise ConfigError(f"{path}: {k}: a scenario parameter is a single value, not a table or list")
    return table


def derived(doc: str, fn: Callable[[Mapping[str, Value]], Value]) -> Callable[[Mapping[str, Value]], Value]:
    """A derived default with the rule it follows (shown by ``lcv tasks show``)."""
    fn.__doc__ = doc
    return fn


def scaled_half_width(base_m: int, base_robots: int) -> Callable[[Mapping[str, Value]], int]:
    """A derived spawn half-width [m] that keeps the paper's robot density: base_m at
    base_robots, growing with the square root of the robot count (rounded up)."""

    def derive(values: Mapping[str, Value]) -> int:
        n = int(values["robots"])
        return max(1, math.ceil(base_m * math.sqrt(n / base_robots) - 1e-9))

    derive.__doc__ = f"{base_m} m at {base_robots} robots, x sqrt(robots / {base_robots})"
    return derive

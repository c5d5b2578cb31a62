"""Parameters in force on one robot, and hot-swap updates.

An update is validated against the controller the robot runs (shape, finite values, the robot's
safety limits) and applied atomically between two control steps; a rejected update leaves the
running parameters untouched.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lcv.config import controller_from_dict
from lcv.controller import Controller
from lcv.errors import ConfigError
from lcv.wire import ParamsUpdate


@dataclass(frozen=True)
class SafetyLimits:
    """What this robot accepts. max_abs_P: bound on every |P| entry; max_speed_mps: the robot's
    hardware speed limit (None: no limit beyond the controller's own)."""

    max_abs_P: float = 1000.0
    max_speed_mps: float | None = None

    def check(self, c: Controller) -> None:
        for r, row in enumerate(c.P):
            for k, x in enumerate(row):
                if abs(x) > self.max_abs_P:
                    raise ConfigError(
                        f"P[{c.vector_names[r]},{c.scalar_names[k]}] = {x:g} is outside "
                        f"this robot's bound |P| <= {self.max_abs_P:g}"
                    )
        if self.max_speed_mps is not None and c.max_speed_mps > self.max_speed_mps:
            raise ConfigError(f"max_speed_mps {c.max_speed_mps:g} exceeds this robot's limit {self.max_speed_mps:g}")


def targets(update: ParamsUpdate, rid: str, group: int) -> bool:
    """Whether an update addresses robot ``rid`` of ``group``."""
    if update.robots is not None and rid not in update.robots:
        return False
    if update.group is not None and update.group != group:
        return False
    return True


@dataclass
class ParamsState:
    """The controller in force, its version, and accepted updates waiting for their tick/time."""

    controller: Controller
    version: int = 0
    limits: SafetyLimits = SafetyLimits()
    pending: list[tuple[ParamsUpdate, Controller]] = field(default_factory=list)

    def validate(self, update: ParamsUpdate, task=None) -> Controller:
        """The controller an update would give, or ConfigError saying why it is rejected."""
        if update.version <= self.version:
            raise ConfigError(f"version {update.version} is not newer than the running {self.version}")
        c = controller_from_dict(update.controller, base=self.controller, where=f"update v{update.version}")
        if task is not None:
            task.check_controller(c, f"update v{update.version}")
        self.limits.check(c)
        return c

    def accept(self, update: ParamsUpdate, controller: Controller) -> None:
        self.pending = [(u, c) for u, c in self.pending if u.version != update.version]
        self.pending.append((update, controller))
        self.pending.sort(key=lambda uc: uc[0].version)

    def due(self, tick: int | None, now: float) -> list[int]:
        """Apply every pending update whose moment has come (at once / tick reached / time
        reached); returns the versions applied, oldest first."""
        applied = []
        keep = []
        for u, c in self.pending:
            ready = (
                (u.at_tick is None and u.at_time is None)
                or (u.at_tick is not None and tick is not None and tick >= u.at_tick)
                or (u.at_time is not None and now >= u.at_time)
            )
            if ready and u.version > self.version:
                self.controller, self.version = c, u.version
                applied.append(u.version)
            elif not ready:
                keep.append((u, c))
        self.pending = keep
        return applied

    def set(self, controller: Controller, version: int) -> None:
        """Replace the parameters outright (an episode's own controller); drops pending updates."""
        self.controller, self.version = controller, version
        self.pending = []

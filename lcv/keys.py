"""Every Zenoh key expression of lcv-swarm, built and parsed in one place.

All keys live under ``lcv/<swarm>/`` so that runs never cross-talk:

    robot/<id>/pose/<cx>/<cy>   a robot's own pose broadcast, addressed by its spatial cell
    robot/<id>/cmd_vel          the robot's commanded velocity
    robot/<id>/ready            the robot has loaded an episode (lockstep)
    robot/<id>/ack              answer to a parameter update
    robot/<id>/params           parameter update for one robot
    robot/<id>/state            queryable: the version and digest robot <id> runs now
    world/<id>/pose             what the world (or mocap) says robot <id>'s pose is
    world/<id>/tick             a lockstep tick addressed to one robot
    world/tick                  a lockstep tick addressed to every robot
    world/episode               episode announcement (world -> robots)
    world/run                   queryable: run one lockstep episode (tuner -> world)
    world/env                   environment state (search-point counters), real time
    world/snapshot              every robot's pose in one message, real time with the world sensing
    world/state                 queryable: the real-time world's health
    params                      parameter update for the whole swarm
    estop                       emergency stop (reliable, latching)
    estop/state                 queryable: the e-stop in force now
    alive/<role>/<id>/<instance> liveliness tokens (role: robot | world)

Names (swarm, robot ids) are validated: letters, digits, '_' and '-' only.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from functools import cached_property

from .errors import ConfigError

ROOT = "lcv"
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_name(name: str, what: str) -> str:
    """Return ``name`` if it is a valid key chunk, else a ConfigError saying what and why."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ConfigError(f"{what} {name!r} is not a valid name: use 1-64 letters, digits, '_' or '-'")
    return name


def cell_of(x: float, y: float, cell_m: float) -> tuple[int, int]:
    """The spatial cell of a position [m] for cells of side ``cell_m``."""
    return math.floor(x / cell_m), math.floor(y / cell_m)


def cells_within(x: float, y: float, radius_m: float, cell_m: float) -> list[tuple[int, int]]:
    """Every cell that comes closer than ``radius_m`` to (x, y): the cells a disc of that radius
    touches (its square cover without the corners that lie wholly outside)."""
    x0, y0 = cell_of(x - radius_m, y - radius_m, cell_m)
    x1, y1 = cell_of(x + radius_m, y + radius_m, cell_m)
    out = []
    for cx in range(x0, x1 + 1):
        dx = max(cx * cell_m - x, 0.0, x - (cx + 1) * cell_m)
        for cy in range(y0, y1 + 1):
            dy = max(cy * cell_m - y, 0.0, y - (cy + 1) * cell_m)
            if dx * dx + dy * dy < radius_m * radius_m:
                out.append((cx, cy))
    return out


@functools.lru_cache(maxsize=4096)
def _speaker(prefixes: tuple[str, ...], key: str) -> str | None:
    """The chunk after the first of ``prefixes`` that ``key`` starts with, if a '/' follows it."""
    for p in prefixes:
        if key.startswith(p):
            end = key.find("/", len(p))
            return key[len(p) : end] if end >= 0 else None
    return None


@dataclass(frozen=True)
class Keys:
    """Key builder for one swarm."""

    swarm: str

    def __post_init__(self):
        check_name(self.swarm, "swarm")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    def _robot(self, rid: str, leaf: str) -> str:
        return f"{self.prefix}/robot/{check_name(rid, 'robot id')}/{leaf}"

    def robot_pose(self, rid: str, cell: tuple[int, int]) -> str:
        return self._robot(rid, f"pose/{cell[0]}/{cell[1]}")

    def robot_poses(self, rid: str) -> str:
        """Every cell key robot ``rid`` may publish its pose on."""
        return self._robot(rid, "pose/*/*")

    def cell_poses(self, cell: tuple[int, int]) -> str:
        """Subscription: every robot pose in one cell."""
        return f"{self.prefix}/robot/*/pose/{cell[0]}/{cell[1]}"

    def cmd_vel(self, rid: str) -> str:
        return self._robot(rid, "cmd_vel")

    def all_cmd_vel(self) -> str:
        return f"{self.prefix}/robot/*/cmd_vel"

    def ready(self, rid: str) -> str:
        return self._robot(rid, "ready")

    def all_ready(self) -> str:
        return f"{self.prefix}/robot/*/ready"

    def ack(self, rid: str) -> str:
        return self._robot(rid, "ack")

    def all_acks(self) -> str:
        return f"{self.prefix}/robot/*/ack"

    def state(self, rid: str) -> str:
        """Queryable: what robot <id> runs now."""
        return self._robot(rid, "state")

    def all_states(self) -> str:
        return f"{self.prefix}/robot/*/state"

    def robot_params(self, rid: str) -> str:
        return self._robot(rid, "params")

    def world_pose(self, rid: str) -> str:
        return f"{self.prefix}/world/{check_name(rid, 'robot id')}/pose"

    @property
    def world_snapshot(self) -> str:
        return f"{self.prefix}/world/snapshot"

    def robot_tick(self, rid: str) -> str:
        return f"{self.prefix}/world/{check_name(rid, 'robot id')}/tick"

    @property
    def tick(self) -> str:
        return f"{self.prefix}/world/tick"

    @property
    def episode(self) -> str:
        return f"{self.prefix}/world/episode"

    @property
    def run(self) -> str:
        return f"{self.prefix}/world/run"

    @property
    def world_state(self) -> str:
        """Queryable: the real-time world's health (tick, rate, overruns, per-robot commands)."""
        return f"{self.prefix}/world/state"

    @property
    def env(self) -> str:
        return f"{self.prefix}/world/env"

    @property
    def params(self) -> str:
        return f"{self.prefix}/params"

    @property
    def params_state(self) -> str:
        """Queryable: the parameters in force now (for late joiners)."""
        return f"{self.prefix}/params/state"

    @property
    def estop(self) -> str:
        return f"{self.prefix}/estop"

    @property
    def estop_state(self) -> str:
        """Queryable: the e-stop in force now (for robots that start or restart)."""
        return f"{self.prefix}/estop/state"

    def alive(self, role: str, rid: str, instance: str) -> str:
        return f"{self.prefix}/alive/{role}/{check_name(rid, 'id')}/{check_name(instance, 'instance')}"

    def all_alive(self, role: str = "*") -> str:
        return f"{self.prefix}/alive/{role}/**"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @cached_property
    def _id_prefixes(self) -> tuple[str, str]:
        return f"{self.prefix}/robot/", f"{self.prefix}/world/"

    def speaker(self, key: str) -> str | None:
        """The robot id a ``robot/<id>/...`` or ``world/<id>/...`` key of this swarm names, else
        None. Remembered per key (the agent checks every neighbour pose it hears, the world
        every command: the same few hundred keys again and again)."""
        return _speaker(self._id_prefixes, key)

    def speaks_for(self, key: str, rid: str) -> bool:
        """Whether ``key`` is a ``robot/<rid>/...`` or ``world/<rid>/...`` key of this swarm: the
        id a message's key names is the id in its body."""
        who = self.speaker(key)
        return who is not None and who == rid

    def parse_alive(self, key: str) -> tuple[str, str, str] | None:
        """(role, id, instance) of a liveliness key of this swarm, or None."""
        parts = key.split("/")
        if len(parts) == 6 and parts[:3] == [ROOT, self.swarm, "alive"]:
            return parts[3], parts[4], parts[5]
        return None

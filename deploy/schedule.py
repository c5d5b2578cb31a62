"""Behaviour schedules: timed parameter updates for ``lcv up --schedule FILE``.

    # cohesion for 10 s, flocking for 10 s, then cohesion again
    [[switch]]
    at_s = 10.0                                # or at_tick = 100 (world ticks)
    params = "../lcv/tasks/flocking.toml"      # a params file, relative to this file
    [[switch]]
    at_tick = 200
    P = [[...]]                                # or the params inline (P alone or a whole controller)

Every switch becomes an update applied at a world tick, so all robots switch on the same tick,
in lockstep and in real time alike; the recording and the picture show where.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lcv.config import TOP_KEYS, check_keys, read_toml
from lcv.errors import ConfigError

SWITCH_KEYS = ("at_s", "at_tick", "params") + TOP_KEYS


@dataclass(frozen=True)
class Switch:
    tick: int
    table: dict
    source: str


def load_schedule(path: str | Path, dt_s: float) -> list[Switch]:
    """Switches in tick order; ``at_s`` is converted with the world's tick period dt_s."""
    path = Path(path)
    d = read_toml(path)
    check_keys(d, ("switch",), str(path))
    items = d.get("switch")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{path}: needs at least one [[switch]] table")
    out = []
    for i, s in enumerate(items):
        where = f"{path}: switch[{i}]"
        if not isinstance(s, dict):
            raise ConfigError(f"{where}: must be a table")
        check_keys(s, SWITCH_KEYS, where)
        if ("at_s" in s) == ("at_tick" in s):
            raise ConfigError(f"{where}: give exactly one of at_s or at_tick")
        if "at_s" in s:
            at = s["at_s"]
            if isinstance(at, bool) or not isinstance(at, (int, float)) or at < 0:
                raise ConfigError(f"{where}.at_s: must be a number of seconds >= 0")
            tick = int(round(at / dt_s))
        else:
            tick = s["at_tick"]
            if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
                raise ConfigError(f"{where}.at_tick: must be a whole number >= 0")
        inline = {k: v for k, v in s.items() if k in TOP_KEYS and k != "meta"}
        if "params" in s:
            if inline:
                raise ConfigError(f"{where}: give either 'params' (a file) or inline params, not both")
            if not isinstance(s["params"], str):
                raise ConfigError(f"{where}.params: must be a file name")
            f = (path.parent / s["params"]).resolve()
            table = read_toml(f)
            table.pop("meta", None)
            source = str(f)
        elif inline:
            table, source = inline, f"{where} (inline)"
        else:
            raise ConfigError(f"{where}: no params (a 'params' file or inline P / controller)")
        out.append(Switch(tick=tick, table=table, source=source))
    ticks = [s.tick for s in out]
    if len(set(ticks)) != len(ticks):
        raise ConfigError(f"{path}: two switches at the same tick")
    return sorted(out, key=lambda s: s.tick)

"""The robot's hard safety envelope: what it never does, whatever the law or a message says.

Applied to every command after the law and after any hot-swap, on the robot's side:

1. a top speed (the robot's own; a parameter update may lower the controller's, never raise it
   above this);
2. an acceleration limit (``max_accel_mps2``): the command changes by at most a dt per period;
   a stop (e-stop, stale pose, shutdown) is always immediate;
3. a geofence, last because it is hard: a square of half-width ``geofence_m`` around the origin.
   The command's component that points out of the square is limited so that the robot stops at
   its edge (within one control period, and, with an acceleration limit, braking at that limit
   from a speed it can shed in the room left); a robot outside may only move back in;

and, around it in the agent: the pose watchdog (no fresh own pose for ``stale_s``: zero) and the
latching e-stop. Every intervention is counted by reason and logged the first time.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

from lcv.controller import SPEED_SLACK

log = logging.getLogger("lcv.safety")

# Interventions smaller than SPEED_SLACK (a fraction of the top speed) are round-off, not counted.


def braking_speed(room_m: float, accel_mps2: float, dt_s: float) -> float:
    """The highest speed [m/s] from which braking by accel x dt per period (s, s - a dt, ..., 0)
    covers at most room_m: with s = (k + f) a dt, the distance is dt a dt (k + 1)(f + k / 2)."""
    a_dt = accel_mps2 * dt_s
    u = room_m / (dt_s * a_dt)
    k = math.floor((math.sqrt(1.0 + 8.0 * u) - 1.0) / 2.0)  # the largest k with k (k + 1) / 2 <= u
    f = min(1.0, max(0.0, u / (k + 1) - k / 2.0))
    return (k + f) * a_dt


@dataclass(frozen=True)
class Envelope:
    """top_speed_mps [m/s]; geofence_m: half-width of the allowed square [m] (None: no fence);
    max_accel_mps2 [m/s^2] (None: no limit); dt_s: the control period the limits assume [s]."""

    top_speed_mps: float
    dt_s: float
    geofence_m: float | None = None
    max_accel_mps2: float | None = None

    def __post_init__(self):
        for name in ("top_speed_mps", "dt_s", "geofence_m", "max_accel_mps2"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"safety envelope: {name} must be a positive finite number, got {v}")


@dataclass
class SafetyState:
    """The envelope with what it remembers: the last command sent (x, y) [m/s], and the
    interventions. Plain floats: a robot's process has no numpy."""

    envelope: Envelope
    robot: str = ""
    last: tuple[float, float] = (0.0, 0.0)
    interventions: Counter = field(default_factory=Counter)

    def count(self, reason: str) -> None:
        if not self.interventions[reason]:
            log.warning("robot %s: safety envelope: %s", self.robot, reason)
        self.interventions[reason] += 1

    def apply(self, v, pos) -> tuple[float, float]:
        """The command (x, y) [m/s] the robot may take at position pos (x, y) [m] (None: unknown)."""
        e = self.envelope
        vx, vy = float(v[0]), float(v[1])
        if not (math.isfinite(vx) and math.isfinite(vy)):
            self.count("non-finite command replaced by zero")
            vx = vy = 0.0
        speed = math.hypot(vx, vy)
        if speed > e.top_speed_mps * (1 + SPEED_SLACK):
            self.count(f"speed limited to the top speed {e.top_speed_mps:g} m/s")
            f = e.top_speed_mps / speed
            vx, vy = vx * f, vy * f
        if e.max_accel_mps2 is not None and (vx or vy):
            step = e.max_accel_mps2 * e.dt_s
            lx, ly = self.last
            dx, dy = vx - lx, vy - ly
            n = math.hypot(dx, dy)
            if n > step * (1 + SPEED_SLACK):
                self.count(f"acceleration limited to {e.max_accel_mps2:g} m/s^2")
                vx, vy = lx + dx * (step / n), ly + dy * (step / n)
        out = (vx, vy)
        if e.geofence_m is not None and pos is not None:  # last: the fence is hard
            out = self._fence(out, (float(pos[0]), float(pos[1])))
        self.last = out
        return out

    def stop(self) -> None:
        """A stop was sent (always immediate): the acceleration limit starts from rest."""
        self.last = (0.0, 0.0)

    def _fence(self, v: tuple[float, float], pos: tuple[float, float]) -> tuple[float, float]:
        e = self.envelope
        fence = e.geofence_m
        assert fence is not None
        out = list(v)
        for k in range(2):
            if v[k] == 0:
                continue
            room = max(fence - pos[k] if v[k] > 0 else fence + pos[k], 0.0)  # distance to the edge ahead
            allowed = room / e.dt_s
            if e.max_accel_mps2 is not None:
                allowed = min(allowed, braking_speed(room, e.max_accel_mps2, e.dt_s))
            if abs(v[k]) > allowed * (1 + SPEED_SLACK) + 1e-12:
                out[k] = math.copysign(allowed, v[k])
        if (out[0], out[1]) != v:
            self.count(f"geofence: held inside the {fence:g} m square")
        return out[0], out[1]

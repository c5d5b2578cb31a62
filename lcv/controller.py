"""A controller as data: ``v = gain * sum_j (P @ S)_j V_j``, then a speed rule.

A Controller names its scalars (each a measurement or a product of measurements, with an optional
transform ``gain * (scale * x) ** power``), its vectors (each a measurement, optionally turned by
``perp``), and P of shape ``(n_vectors, n_scalars)``: row j weighs vector j, column k scalar k.
P is kept as rows of floats (``P_array`` is the same as a read-only numpy array). Plain Python:
a robot's own process reads controllers without numpy (lcv.lean evaluates them for one robot,
lcv.law over arrays).
"""

from __future__ import annotations

import functools
import math
import numbers
import struct
from dataclasses import dataclass, replace
from typing import Literal

from . import lean
from .errors import ConfigError, unknown
from .exact import MAX_POWER, power_steps
from .lazy import np, sha256

SpeedRule = Literal["clip", "renormalise"]
SPEED_RULES = ("clip", "renormalise")


#: The round-off slack of every speed limit: a speed above a limit by less than this fraction is at
#: the limit, not over it. The robots' safety envelope and the world's clamp both use it, so a
#: command the law already limited passes both bit for bit.
SPEED_SLACK = 1e-9


@dataclass(frozen=True)
class ScalarSpec:
    """One scalar: ``gain * (scale * prod(of)) ** power``.

    of: measurement names, multiplied together (usually one). power: a non-zero multiple of 1/2,
    at most MAX_POWER in size (computed as products and a square root, lcv.exact, so that every
    engine and machine gives the same bits). A negative power is an inverse power; its base is
    clamped to at least MIN_DISTANCE_M so the value stays finite.
    """

    name: str
    of: tuple[str, ...]
    gain: float = 1.0
    scale: float = 1.0
    power: float = 1.0


@dataclass(frozen=True)
class VectorSpec:
    """One vector: the measurement ``of``, turned by a quarter turn (y, -x) if ``perp``."""

    name: str
    of: str
    perp: bool = False


@dataclass(frozen=True)
class Controller:
    """A complete controller.

    scalars: n ScalarSpecs; vectors: m VectorSpecs; P: (m, n), given as nested lists or an array,
    kept as rows of floats.
    gain: multiplies P @ S (the antipodal task's authors use 10).
    speed_rule: 'clip' (|v| <= max_speed_mps) or 'renormalise' (|v| == max_speed_mps unless v == 0).
    """

    scalars: tuple[ScalarSpec, ...]
    vectors: tuple[VectorSpec, ...]
    P: tuple[tuple[float, ...], ...]
    gain: float = 1.0
    speed_rule: SpeedRule = "clip"
    max_speed_mps: float = 1.0

    def __post_init__(self):
        validate(self)

    @functools.cached_property
    def P_array(self) -> np.ndarray:
        """P as a read-only float array (m, n), made once."""
        arr = np.array(self.P, dtype=float).reshape(self.shape)
        arr.setflags(write=False)
        return arr

    @property
    def shape(self) -> tuple[int, int]:
        """(n_vectors, n_scalars)."""
        return len(self.vectors), len(self.scalars)

    @property
    def scalar_names(self) -> list[str]:
        return [s.name for s in self.scalars]

    @property
    def vector_names(self) -> list[str]:
        return [v.name for v in self.vectors]

    def with_P(self, P, where: str = "P") -> Controller:
        """The same controller with another P (validated against this one's shape)."""
        return replace(self, P=as_matrix(P, self.shape, where))

    def structure_equals(self, other: Controller) -> bool:
        """Same measurements, gain and speed rule (P may differ)."""
        return (self.scalars, self.vectors, self.gain, self.speed_rule, self.max_speed_mps) == (
            other.scalars,
            other.vectors,
            other.gain,
            other.speed_rule,
            other.max_speed_mps,
        )

    def digest(self) -> str:
        """A short stable digest of structure and P, to tell parameter versions apart."""
        h = sha256(
            repr((self.scalars, self.vectors, float(self.gain), self.speed_rule, float(self.max_speed_mps))).encode()
        )
        flat = [x for row in self.P for x in row]
        h.update(struct.pack(f"<{len(flat)}d", *flat))  # the bytes of P as little-endian float64
        return h.hexdigest()[:12]


def _shape_of(x) -> tuple[int, ...] | None:
    """The shape of nested lists of numbers, None if ragged or not numbers."""
    if isinstance(x, numbers.Real) and not isinstance(x, bool):
        return ()
    if not isinstance(x, (list, tuple)):
        return None
    inner = {_shape_of(v) for v in x}
    if len(inner) > 1:
        return None
    shape = inner.pop() if inner else ()
    return None if shape is None else (len(x),) + shape


def as_matrix(P, shape: tuple[int, int], where: str = "P") -> tuple[tuple[float, ...], ...]:
    """P as rows of floats (m, n), from nested lists or an array; a ConfigError naming ``where``
    if the shape or a value is wrong."""
    rows = P.tolist() if hasattr(P, "tolist") else P  # a numpy array
    got = _shape_of(rows)
    if got is None:
        raise ConfigError(
            f"{where}: must be a {shape[0]} x {shape[1]} matrix of numbers (rows = vectors, columns = scalars)"
        )
    if got != shape:
        raise ConfigError(
            f"{where}: has shape {'x'.join(map(str, got)) or 'scalar'}, "
            f"expected {shape[0]} x {shape[1]} (rows = vectors, columns = scalars)"
        )
    out = tuple(tuple(float(v) for v in row) for row in rows)
    for r, row in enumerate(out):
        for c, v in enumerate(row):
            if not math.isfinite(v):
                raise ConfigError(f"{where}[{r}][{c}]: {v} is not a finite number")
    return out


def scalar_measure(name: str, where: str = "") -> str:
    """``name`` if it is a scalar measurement; a clear error with a suggestion if not."""
    if name not in lean.SCALARS:
        raise unknown("scalar measurement", name, lean.SCALARS, where)
    return name


def vector_measure(name: str, where: str = "") -> str:
    """``name`` if it is a vector measurement; a clear error with a suggestion if not."""
    if name not in lean.VECTORS:
        raise unknown("vector measurement", name, lean.VECTORS, where)
    return name


def validate(c: Controller) -> None:
    """Raise ConfigError for unknown measurements, duplicate names, a bad speed rule or bad P."""
    for kind, specs in (("scalars", c.scalars), ("vectors", c.vectors)):
        if not specs:
            raise ConfigError(f"{kind}: a controller needs at least one")
        names = [s.name for s in specs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"{kind}: duplicate name '{sorted(dup)[0]}'")
    for i, s in enumerate(c.scalars):
        if not s.of:
            raise ConfigError(f"scalars[{i}] '{s.name}': 'of' names no measurement")
        for name in s.of:
            scalar_measure(name, where=f"scalars[{i}] '{s.name}'")
        for attr in ("gain", "scale", "power"):
            if not math.isfinite(getattr(s, attr)):
                raise ConfigError(f"scalars[{i}] '{s.name}'.{attr}: must be a finite number")
        if power_steps(s.power) is None:
            raise ConfigError(
                f"scalars[{i}] '{s.name}'.power: {s.power:g} is not a non-zero multiple of 1/2 "
                f"between -{MAX_POWER} and {MAX_POWER} (e.g. -3, -1, 0.5, 6; for a constant, "
                f"measure 'one')"
            )
    for i, v in enumerate(c.vectors):
        vector_measure(v.of, where=f"vectors[{i}] '{v.name}'")
    if c.speed_rule not in SPEED_RULES:
        raise unknown("speed_rule", str(c.speed_rule), SPEED_RULES)
    if not (math.isfinite(c.gain) and math.isfinite(c.max_speed_mps) and c.max_speed_mps > 0):
        raise ConfigError("gain and max_speed_mps must be finite, max_speed_mps > 0")
    object.__setattr__(c, "P", as_matrix(c.P, c.shape))

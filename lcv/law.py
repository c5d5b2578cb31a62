"""The paper's control law as data: ``v = gain * sum_j (P @ S)_j V_j``, then a speed rule.

A Controller names its scalars (each a measurement or a product of measurements, with an optional
transform ``gain * (scale * x) ** power``), its vectors (each a measurement, optionally turned by
``perp``), and P of shape ``(n_vectors, n_scalars)``: row j weighs vector j, column k scalar k.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from . import measures
from .errors import ConfigError, unknown
from .exact import MAX_POWER, power, power_steps
from .measures import MIN_DISTANCE_M, LocalView, Measurements, norm, perp, unit

SpeedRule = Literal["clip", "renormalise"]
SPEED_RULES = ("clip", "renormalise")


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

    def evaluate(self, m: Measurements) -> np.ndarray:
        x = m.scalar(self.of[0])
        for other in self.of[1:]:
            x = x * m.scalar(other)
        if self.scale != 1.0:
            x = self.scale * x
        if self.power < 0:
            x = power(np.maximum(x, MIN_DISTANCE_M), self.power, np.sqrt)
        elif self.power != 1.0:
            with np.errstate(invalid="ignore"):  # a half power of a negative value is NaN: zero command
                x = power(x, self.power, np.sqrt)
        return self.gain * x if self.gain != 1.0 else x


@dataclass(frozen=True)
class VectorSpec:
    """One vector: the measurement ``of``, turned by a quarter turn (y, -x) if ``perp``."""

    name: str
    of: str
    perp: bool = False

    def evaluate(self, m: Measurements) -> np.ndarray:
        v = m.vector(self.of)
        return perp(v) if self.perp else v


@dataclass(frozen=True)
class Controller:
    """A complete controller.

    scalars: n ScalarSpecs; vectors: m VectorSpecs; P: (m, n) float array.
    gain: multiplies P @ S (the antipodal task's authors use 10).
    speed_rule: 'clip' (|v| <= max_speed_mps) or 'renormalise' (|v| == max_speed_mps unless v == 0).
    """

    scalars: tuple[ScalarSpec, ...]
    vectors: tuple[VectorSpec, ...]
    P: np.ndarray = field(compare=False)
    gain: float = 1.0
    speed_rule: SpeedRule = "clip"
    max_speed_mps: float = 1.0

    def __post_init__(self):
        validate(self)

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
            other.scalars, other.vectors, other.gain, other.speed_rule, other.max_speed_mps)

    def digest(self) -> str:
        """A short stable digest of structure and P, to tell parameter versions apart."""
        h = hashlib.sha256(repr((self.scalars, self.vectors, float(self.gain), self.speed_rule,
                                 float(self.max_speed_mps))).encode())
        h.update(np.ascontiguousarray(self.P, dtype="<f8").tobytes())
        return h.hexdigest()[:12]

    def __eq__(self, other) -> bool:
        return (isinstance(other, Controller) and self.structure_equals(other)
                and np.array_equal(self.P, other.P))

    __hash__ = None  # type: ignore[assignment]  # mutable-by-content array inside


def as_matrix(P, shape: tuple[int, int], where: str = "P") -> np.ndarray:
    """P as a float (m, n) array; a ConfigError naming ``where`` if the shape or a value is wrong."""
    try:
        arr = np.array(P, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: must be a {shape[0]} x {shape[1]} matrix of numbers "
                          f"(rows = vectors, columns = scalars)") from None
    if arr.shape != shape:
        raise ConfigError(f"{where}: has shape {'x'.join(map(str, arr.shape)) or 'scalar'}, "
                          f"expected {shape[0]} x {shape[1]} (rows = vectors, columns = scalars)")
    bad = np.argwhere(~np.isfinite(arr))
    if len(bad):
        r, c = bad[0]
        raise ConfigError(f"{where}[{r}][{c}]: {arr[r, c]} is not a finite number")
    arr.setflags(write=False)
    return arr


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
            measures.scalar(name, where=f"scalars[{i}] '{s.name}'")
        for attr in ("gain", "scale", "power"):
            if not np.isfinite(getattr(s, attr)):
                raise ConfigError(f"scalars[{i}] '{s.name}'.{attr}: must be a finite number")
        if power_steps(s.power) is None:
            raise ConfigError(f"scalars[{i}] '{s.name}'.power: {s.power:g} is not a non-zero multiple of 1/2 "
                              f"between -{MAX_POWER} and {MAX_POWER} (e.g. -3, -1, 0.5, 6; for a constant, "
                              f"measure 'one')")
    for i, v in enumerate(c.vectors):
        measures.vector(v.of, where=f"vectors[{i}] '{v.name}'")
    if c.speed_rule not in SPEED_RULES:
        raise unknown("speed_rule", str(c.speed_rule), SPEED_RULES)
    if not (np.isfinite(c.gain) and np.isfinite(c.max_speed_mps) and c.max_speed_mps > 0):
        raise ConfigError("gain and max_speed_mps must be finite, max_speed_mps > 0")
    object.__setattr__(c, "P", as_matrix(c.P, c.shape))


def measure(c: Controller, m: Measurements) -> tuple[np.ndarray, np.ndarray]:
    """The controller's measurements of a view: S (L, n) and V (L, m, 2)."""
    lead = m.v.pos.shape[:-1]
    # Stored measurement-major, so that each S[..., k] and V[..., j, :] is one contiguous block.
    # (np.moveaxis does the same as these transposes, 20x slower for one robot)
    S = np.empty((len(c.scalars),) + lead).transpose(tuple(range(1, len(lead) + 1)) + (0,))
    for k, s in enumerate(c.scalars):
        S[..., k] = s.evaluate(m)
    V = np.empty((len(c.vectors), 2) + lead).transpose(tuple(range(2, len(lead) + 2)) + (0, 1))
    for j, v in enumerate(c.vectors):
        V[..., j, :] = v.evaluate(m)
    return S, V


def limit_speed(v: np.ndarray, rule: str, max_speed_mps: float) -> np.ndarray:
    """Apply a speed rule to velocities (L, 2) [m/s]."""
    if rule == "renormalise":
        return max_speed_mps * unit(v)
    speed = norm(v)
    return v * (max_speed_mps / np.maximum(speed, max_speed_mps))[..., None]


def weighted_sum(w: np.ndarray, x: np.ndarray, axis: int) -> np.ndarray:
    """sum_k w_k x_k along ``axis`` (broadcasting), accumulated left to right in a fixed order.

    Not einsum/matmul: their summation order depends on memory layout and batch size, and a
    row's result must be bitwise the same in the agent (one robot) and in any batch.
    """
    rest = (slice(None),) * (-axis - 1)  # axis < 0: index it from the end, as views
    total = w[(..., 0) + rest] * x[(..., 0) + rest]
    for i in range(1, np.shape(w)[axis]):
        total += w[(..., i) + rest] * x[(..., i) + rest]
    return total


def velocity(c: Controller, view: LocalView, P: np.ndarray | None = None,
             m: Measurements | None = None) -> np.ndarray:
    """Commanded velocity (L, 2) [m/s; world frame] for a view with leading shape L.

    P: None for the controller's own, or an array (..., m, n) broadcasting against L (the batch
    engine passes one P per parameter set). m: the view's Measurements, when the caller needs
    more of them (they are computed once).
    """
    S, V = measure(c, Measurements(view) if m is None else m)
    P = c.P if P is None else P
    coeff = weighted_sum(P, S[..., None, :], axis=-1)  # (L, m) = P @ S
    v = weighted_sum(coeff[..., None], V, axis=-2)  # (L, 2) = sum_j coeff_j V_j
    if c.gain != 1.0:
        v = c.gain * v
    v = limit_speed(v, c.speed_rule, c.max_speed_mps)
    # belt and braces: a command is never NaN; + 0.0 makes a zero +0.0, whatever its sign
    return np.where(np.isfinite(v), v, 0.0) + 0.0

"""The paper's control law over arrays: ``v = gain * sum_j (P @ S)_j V_j``, then a speed rule.

The batch engine's law, vectorised over leading dimensions ``L`` (lcv.measures); the controller
itself is data (lcv.controller), and lcv.lean evaluates the same law for one robot, bitwise equal.
"""

from __future__ import annotations

from .controller import Controller, ScalarSpec, VectorSpec
from .exact import power
from .lazy import np
from .measures import MIN_DISTANCE_M, LocalView, Measurements, norm, perp, unit


def scalar_value(s: ScalarSpec, m: Measurements) -> np.ndarray:
    """One scalar (L,): ``gain * (scale * prod(of)) ** power``, the base of an inverse power
    clamped to at least MIN_DISTANCE_M."""
    x = m.scalar(s.of[0])
    for other in s.of[1:]:
        x = x * m.scalar(other)
    if s.scale != 1.0:
        x = s.scale * x
    if s.power < 0:
        x = power(np.maximum(x, MIN_DISTANCE_M), s.power, np.sqrt)
    elif s.power != 1.0:
        with np.errstate(invalid="ignore"):  # a half power of a negative value is NaN: zero command
            x = power(x, s.power, np.sqrt)
    return s.gain * x if s.gain != 1.0 else x


def vector_value(v: VectorSpec, m: Measurements) -> np.ndarray:
    """One vector (L, 2): the measurement, turned a quarter clockwise if ``perp``."""
    x = m.vector(v.of)
    return perp(x) if v.perp else x


def measure(c: Controller, m: Measurements) -> tuple[np.ndarray, np.ndarray]:
    """The controller's measurements of a view: S (L, n) and V (L, m, 2)."""
    lead = m.v.pos.shape[:-1]
    # Stored measurement-major, so that each S[..., k] and V[..., j, :] is one contiguous block.
    # (np.moveaxis does the same as these transposes, 20x slower for one robot)
    S = np.empty((len(c.scalars),) + lead).transpose(tuple(range(1, len(lead) + 1)) + (0,))
    for k, s in enumerate(c.scalars):
        S[..., k] = scalar_value(s, m)
    V = np.empty((len(c.vectors), 2) + lead).transpose(tuple(range(2, len(lead) + 2)) + (0, 1))
    for j, v in enumerate(c.vectors):
        V[..., j, :] = vector_value(v, m)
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


def velocity(c: Controller, view: LocalView, P: np.ndarray | None = None, m: Measurements | None = None) -> np.ndarray:
    """Commanded velocity (L, 2) [m/s; world frame] for a view with leading shape L.

    P: None for the controller's own, or an array (..., m, n) broadcasting against L (the batch
    engine passes one P per parameter set). m: the view's Measurements, when the caller needs
    more of them (they are computed once).
    """
    S, V = measure(c, Measurements(view) if m is None else m)
    P = c.P_array if P is None else P
    coeff = weighted_sum(P, S[..., None, :], axis=-1)  # (L, m) = P @ S
    v = weighted_sum(coeff[..., None], V, axis=-2)  # (L, 2) = sum_j coeff_j V_j
    if c.gain != 1.0:
        v = c.gain * v
    v = limit_speed(v, c.speed_rule, c.max_speed_mps)
    # belt and braces: a command is never NaN; + 0.0 makes a zero +0.0, whatever its sign
    return np.where(np.isfinite(v), v, 0.0) + 0.0

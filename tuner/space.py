"""The search space of a tune: P's entries, named ``P[vector,scalar]``, each with bounds.

Flat vectors are in row-major order of P (vector by vector), never MATLAB's column-major order;
every dimension carries its name, so logs and reports never depend on the order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lcv.config import check_keys, read_toml
from lcv.controller import Controller
from lcv.errors import ConfigError, UserError, did_you_mean


def dim_name(vector: str, scalar: str) -> str:
    return f"P[{vector},{scalar}]"


@dataclass(frozen=True)
class Space:
    """Tuned entries of P with bounds; the others stay at the base controller's values.

    names (d,), low (d,), high (d,); index (d, 2): (row, column) of each dimension in P.
    """

    base: Controller
    names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    index: np.ndarray

    @property
    def dims(self) -> int:
        return len(self.names)

    def to_P(self, x) -> np.ndarray:
        """A P (m, n) from a point x (d,)."""
        P = np.array(self.base.P, dtype=float)
        P[self.index[:, 0], self.index[:, 1]] = np.asarray(x, dtype=float)
        return P

    def to_Ps(self, xs) -> np.ndarray:
        """(K, m, n) from K points."""
        return np.stack([self.to_P(x) for x in xs])

    def from_P(self, P) -> np.ndarray:
        return np.asarray(P, dtype=float)[self.index[:, 0], self.index[:, 1]]

    def contains(self, x) -> bool:
        x = np.asarray(x, dtype=float)
        return bool(((x >= self.low - 1e-12) & (x <= self.high + 1e-12)).all())


def full_space(base: Controller, low: float, high: float) -> Space:
    """Every entry of P, all with the same bounds."""
    if not (np.isfinite(low) and np.isfinite(high)):
        raise UserError("bounds must be finite numbers")
    if not low < high:
        raise UserError(f"--bounds: low ({low:g}) must be below high ({high:g})")
    m, n = base.shape
    rows, cols = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    index = np.stack([rows.ravel(), cols.ravel()], axis=1)
    names = tuple(dim_name(base.vector_names[r], base.scalar_names[c]) for r, c in index)
    return Space(
        base=base, names=names, low=np.full(len(names), float(low)), high=np.full(len(names), float(high)), index=index
    )


def relative_space(base: Controller, fraction: float) -> Space:
    """Every nonzero entry p of the base controller's P, within p -/+ fraction |p| (the zeros stay
    zero): a tune around a P that is known to work, e.g. on robots."""
    if not (np.isfinite(fraction) and 0 < fraction):
        raise UserError(f"--bounds-relative must be a positive number, got {fraction:g}")
    P = np.asarray(base.P, dtype=float)
    index = np.argwhere(P != 0)
    if not len(index):
        raise UserError("--bounds-relative: the base controller's P is all zeros; give --bounds")
    p = P[index[:, 0], index[:, 1]]
    names = tuple(dim_name(base.vector_names[r], base.scalar_names[c]) for r, c in index)
    return Space(base=base, names=names, low=p - fraction * np.abs(p), high=p + fraction * np.abs(p), index=index)


def space_from_file(base: Controller, path: str | Path) -> Space:
    """Per-entry bounds from TOML::

    [bounds]                      # only the listed entries are tuned
    "P[to_goal,bias]" = [0.0, 1.5]
    "P[to_nearest,proximity]" = [-1.0, 0.0]
    """
    d = read_toml(path)
    check_keys(d, ("bounds",), str(path))
    table = d.get("bounds")
    if not isinstance(table, dict) or not table:
        raise ConfigError(f'{path}: needs a [bounds] table of "P[vector,scalar]" = [low, high]')
    return space_from_bounds(base, table, f"{path}: bounds")


def space_from_bounds(base: Controller, bounds: dict, where: str = "bounds") -> Space:
    """A space from {"P[vector,scalar]": [low, high], ...} (a bounds file, or a tune's tune.json)."""
    every = {dim_name(v, s): (r, c) for r, v in enumerate(base.vector_names) for c, s in enumerate(base.scalar_names)}
    names, low, high, index = [], [], [], []
    for name, pair in bounds.items():
        if name not in every:
            raise ConfigError(f"{where}: unknown entry '{name}'{did_you_mean(name, every)}")
        if (
            not isinstance(pair, (list, tuple))
            or len(pair) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair)
        ):
            raise ConfigError(f'{where}."{name}": must be [low, high]')
        lo, hi = float(pair[0]), float(pair[1])
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ConfigError(f'{where}."{name}": low ({lo:g}) must be below high ({hi:g})')
        names.append(name)
        low.append(lo)
        high.append(hi)
        index.append(every[name])
    return Space(
        base=base, names=tuple(names), low=np.array(low), high=np.array(high), index=np.array(index, dtype=int)
    )

"""The law for one robot, in plain Python floats: what a robot's own process runs.

The batch engine evaluates ``lcv.law`` and ``lcv.measures`` over arrays; one robot needs one row
of that, for which numpy's cost per call (about 70 calls on arrays of 2-4 elements) was most of
the agent's step, and numpy itself most of its memory. This module computes the row with floats,
in the same IEEE operations in the same order (sums left to right, ``lcv.exact``'s powers and
atan2, the same guards), so the two agree to the last bit: tests/test_lean.py compares every
measure, transform and speed rule over random and degenerate states and fails if either path
changes alone. It imports no numpy.

Shapes: a point or vector is a pair of floats (x, y) [m or m/s; world frame].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from .exact import atan2_float, power

#: Distances below this are treated as this in inverse powers [m]; keeps 1/d^k finite.
MIN_DISTANCE_M = 1e-6

Vec = tuple[float, float]


class cached:
    """A lock-free cached property: computed on first access, then a plain attribute."""

    def __init__(self, fn):
        self.fn, self.name = fn, fn.__name__
        self.__doc__ = fn.__doc__

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)
        return value


@dataclass(frozen=True)
class Sensing:
    """How a task's robots sense, and the values measurements take when nothing is sensed.

    range_m: neighbours and search points count when strictly closer than this [m].
    no_neighbour_distance_m: nearest-neighbour distance when no neighbour is sensed [m]
        (None: the sensing range).
    no_other_group_distance_m: distance to the other-group centroid when none is sensed [m].
    """

    range_m: float
    no_neighbour_distance_m: float | None = None
    no_other_group_distance_m: float = 1000.0

    @property
    def nn_default_m(self) -> float:
        return self.range_m if self.no_neighbour_distance_m is None else self.no_neighbour_distance_m


def norm(x: float, y: float) -> float:
    """|(x, y)|, as lcv.measures.norm computes it (not math.hypot, which rounds differently)."""
    return math.sqrt(x * x + y * y)


def unit(x: float, y: float) -> Vec:
    """(x, y) / |(x, y)|; the unit vector of a zero vector is zero."""
    n = norm(x, y)
    d = n if n > 0.0 else 1.0
    return x / d, y / d


def maximum(x: float, floor: float) -> float:
    """numpy's maximum of a value and a floor: NaN stays NaN (max() would depend on the order)."""
    return x if (x != x or x > floor) else floor


@dataclass(frozen=True)
class View:
    """What one robot senses.

    pos, vel: its own position [m] and velocity [m/s]; group: its group id.
    nb_pos, nb_vel: the candidate neighbours' positions [m] and velocities [m/s] in robot order,
    flat (x0, y0, x1, y1, ...); nb_group: their group ids; skip: the index of a candidate to
    leave out (the robot itself in a whole snapshot), -1 for none. The strict range rule is
    applied here, so candidates need not be filtered. goal: its goal [m] or None. points: the
    search points ((x, y), ...) [m] and counters (one float each), or None.
    """

    pos: Vec
    vel: Vec
    group: int
    nb_pos: Sequence[float]
    nb_vel: Sequence[float]
    nb_group: Sequence[int]
    sensing: Sensing
    skip: int = -1
    goal: Vec | None = None
    points: Sequence[Vec] | None = None
    counters: Sequence[float] | None = None


class Memo:
    """Measurements of one view, each computed at most once, only when asked for, by its function
    in the class's registries (``scalars``, ``vectors``: name -> function of the instance); the
    batch engine's Measurements (lcv.measures) and the lean Row share it."""

    scalars: dict[str, Callable] = {}
    vectors: dict[str, Callable] = {}

    def __init__(self, view) -> None:
        self.v = view
        self._values: dict = {}

    def scalar(self, name: str):
        try:
            return self._values[name]
        except KeyError:
            value = self._values[name] = self.scalars[name](self)
            return value

    def vector(self, name: str):
        key = ("v", name)
        try:
            return self._values[key]
        except KeyError:
            value = self._values[key] = self.vectors[name](self)
            return value

    # what a measurement needs beyond robots: an error naming it when the task has none
    @property
    def _points(self):
        if self.v.points is None:
            raise ValueError("this measurement needs search points; the task declares none")
        return self.v.points

    @property
    def _counters(self):
        if self.v.counters is None:
            raise ValueError("this measurement needs search-point counters; the task declares none")
        return self.v.counters

    @property
    def _goal(self):
        if self.v.goal is None:
            raise ValueError("this measurement needs a goal; the task declares none")
        return self.v.goal


# --- the library, one row: the same names as lcv.measures ---------------------------------------
SCALARS: dict[str, Callable[[Row], float]] = {}
VECTORS: dict[str, Callable[[Row], Vec]] = {}
#: What a measurement needs from its task beyond robots ('goal', 'search_points').
NEEDS: dict[str, str] = {}


class Row(Memo):
    """The measurements of one View (floats, pairs)."""

    scalars = SCALARS
    vectors = VECTORS
    v: View

    # --- shared intermediate quantities (lcv.measures.Measurements, one row) ------------------------
    @cached
    def sensed(self) -> list[tuple[float, float, float, float, float, int]]:
        """Sensed neighbours in robot order: (rel x, rel y, distance, vx, vy, group)."""
        v = self.v
        px, py = v.pos
        r, skip, P, V = v.sensing.range_m, v.skip, v.nb_pos, v.nb_vel
        out = []
        for k, g in enumerate(v.nb_group):
            rx = P[2 * k] - px
            # |rx| >= r means d >= r (the rounded sqrt(rx^2 + ry^2) is never below |rx|): skipped
            # before the square root, exactly as the range rule would
            if -r < rx < r and k != skip:
                ry = P[2 * k + 1] - py
                d = math.sqrt(rx * rx + ry * ry)
                if d < r:
                    out.append((rx, ry, d, V[2 * k], V[2 * k + 1], g))
        return out

    @cached
    def nearest(self) -> tuple[float, float, float, float, float, int] | None:
        """The nearest sensed neighbour (the first on ties), None if none."""
        best = None
        for s in self.sensed:
            if best is None or s[2] < best[2]:
                best = s
        return best

    @cached
    def nn_rel(self) -> Vec:
        n = self.nearest
        return (0.0, 0.0) if n is None else (n[0], n[1])

    @cached
    def nn_pos(self) -> Vec:
        rx, ry = self.nn_rel
        return self.v.pos[0] + rx, self.v.pos[1] + ry

    def centroid_rel(self, group: int | None = None, same: bool = True) -> tuple[Vec, int]:
        """Vector to the centroid of the sensed neighbours (group None: all of them; else those of
        ``group``, or with ``same`` False those of every other group), zero if none, and their
        count."""
        tx = ty = 0.0
        count = 0
        for rx, ry, _, _, _, g in self.sensed:
            if group is None or (g == group) == same:
                tx += rx
                ty += ry
                count += 1
        d = max(count, 1)
        return (tx / d, ty / d), count

    @cached
    def same(self) -> tuple[Vec, int]:
        return self.centroid_rel(self.v.group, True)

    @cached
    def other(self) -> tuple[Vec, int]:
        return self.centroid_rel(self.v.group, False)

    @cached
    def closest_point(self) -> tuple[Vec, float, bool]:
        """(vector to the closest sensed search point, its counter, any sensed)."""
        px, py = self.v.pos
        r = self.v.sensing.range_m
        best_d, best = math.inf, None
        for k, (x, y) in enumerate(self._points):
            rx, ry = x - px, y - py
            d = math.sqrt(rx * rx + ry * ry)  # norm(rx, ry), without the call
            if d < r and d < best_d:
                best_d, best = d, (rx, ry, k)
        if best is None:
            return (0.0, 0.0), 0.0, False
        return (best[0], best[1]), float(self._counters[best[2]]), True


def registrar(registry: dict[str, Callable], needs: dict[str, str] | None = None) -> Callable:
    """A decorator ``@named(name, what=None)`` that files a measurement's function under ``name``
    in ``registry``, and what it needs from its task ('goal', 'search_points') in ``needs`` (the
    lean library declares that once, for both libraries)."""

    def named(name: str, what: str | None = None) -> Callable:
        def register(fn):
            registry[name] = fn
            if what and needs is not None:
                needs[name] = what
            return fn

        return register

    return named


_scalar = registrar(SCALARS, NEEDS)
_vector = registrar(VECTORS, NEEDS)


_scalar("one")(lambda m: 1.0)
_scalar("neighbour_count")(lambda m: float(len(m.sensed)))
_scalar("same_group_count")(lambda m: float(m.same[1]))
_scalar("other_group_count")(lambda m: float(m.other[1]))
_scalar("origin_distance")(lambda m: norm(*m.v.pos))
_scalar("goal_distance", "goal")(lambda m: norm(m._goal[0] - m.v.pos[0], m._goal[1] - m.v.pos[1]))
_scalar("speed")(lambda m: norm(*m.v.vel))
_scalar("closest_point_counter", "search_points")(lambda m: m.closest_point[1])


@_scalar("nn_distance")
def _nn_distance(m: Row) -> float:
    n = m.nearest
    return m.v.sensing.nn_default_m if n is None else n[2]


@_scalar("other_centroid_distance")
def _other_centroid_distance(m: Row) -> float:
    (x, y), count = m.other
    return norm(x, y) if count > 0 else m.v.sensing.no_other_group_distance_m


@_scalar("mean_neighbour_speed")
def _mean_neighbour_speed(m: Row) -> float:
    total = 0.0
    for s in m.sensed:
        total += norm(s[3], s[4])
    return total / max(len(m.sensed), 1)


@_scalar("nn_origin_distance_gap")
def _nn_origin_distance_gap(m: Row) -> float:
    return 0.0 if m.nearest is None else m.scalar("origin_distance") - norm(*m.nn_pos)


@_scalar("nn_bearing_gap")
def _nn_bearing_gap(m: Row) -> float:
    if m.nearest is None:
        return 0.0
    (nx, ny), (px, py) = m.nn_pos, m.v.pos
    a = atan2_float(ny, nx) - atan2_float(py, px)
    return math.pi - (math.pi - a) % (2.0 * math.pi)  # Python's % is numpy's mod, bit for bit


_vector("nn_unit")(lambda m: unit(*m.nn_rel))
_vector("centroid_unit")(lambda m: unit(*m.centroid_rel()[0]))
_vector("same_centroid_unit")(lambda m: unit(*m.same[0]))
_vector("other_centroid_unit")(lambda m: unit(*m.other[0]))
_vector("origin_unit")(lambda m: unit(-m.v.pos[0], -m.v.pos[1]))
_vector("goal_unit", "goal")(lambda m: unit(m._goal[0] - m.v.pos[0], m._goal[1] - m.v.pos[1]))
_vector("velocity")(lambda m: m.v.vel)
_vector("closest_point_unit", "search_points")(lambda m: unit(*m.closest_point[0]))


@_vector("heading_unit")
def _heading_unit(m: Row) -> Vec:
    ox, oy = unit(*m.v.vel)
    sx = sy = 0.0
    for s in m.sensed:
        ux, uy = unit(s[3], s[4])
        sx += ux
        sy += uy
    return unit(ox + sx, oy + sy)


@_vector("neighbour_velocity_unit")
def _neighbour_velocity_unit(m: Row) -> Vec:
    sx = sy = 0.0
    for s in m.sensed:
        sx += s[3]
        sy += s[4]
    return unit(sx, sy)


@_vector("weighted_points_unit", "search_points")
def _weighted_points_unit(m: Row) -> Vec:
    px, py = m.v.pos
    r = m.v.sensing.range_m
    sx = sy = 0.0
    for (x, y), c in zip(m._points, m._counters):
        rx, ry = x - px, y - py
        if math.sqrt(rx * rx + ry * ry) < r:  # norm(rx, ry), without the call
            sx += rx * c
            sy += ry * c
    return unit(sx, sy)


# --- the controller ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Law:
    """A controller compiled for Rows: scalars (of, gain, scale, power), vectors (of, perp), P
    as rows of floats (n_vectors x n_scalars), gain, speed rule, top speed [m/s], and the task's
    goal tolerance [m] (a robot this close to its goal stops; None: no such rule).

    ``command(view)`` is generated for the controller (``_generate``): the loop of
    ``reference_command`` unrolled, the same operations in the same order, each measurement asked
    for once; tests/test_lean.py holds the two bitwise equal."""

    scalars: tuple[tuple[tuple[str, ...], float, float, float], ...]
    vectors: tuple[tuple[str, bool], ...]
    P: tuple[tuple[float, ...], ...]
    gain: float
    renormalise: bool
    max_speed_mps: float
    goal_tolerance_m: float | None = None
    command: Callable[[View], Vec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "command", _generate(self))

    @classmethod
    def of(cls, controller, goal_tolerance_m: float | None = None) -> Law:
        """Compile an lcv.controller.Controller (its P is read once, as floats)."""
        return cls(
            scalars=tuple((tuple(s.of), float(s.gain), float(s.scale), float(s.power)) for s in controller.scalars),
            vectors=tuple((v.of, bool(v.perp)) for v in controller.vectors),
            P=tuple(tuple(float(x) for x in row) for row in controller.P),
            gain=float(controller.gain),
            renormalise=controller.speed_rule == "renormalise",
            max_speed_mps=float(controller.max_speed_mps),
            goal_tolerance_m=goal_tolerance_m,
        )

    def measure(self, m: Row) -> tuple[list[float], list[Vec]]:
        """S (n floats) and V (m pairs), as lcv.law.measure computes one row of them."""
        S = []
        for of, gain, scale, p in self.scalars:
            x = m.scalar(of[0])
            for other in of[1:]:
                x = x * m.scalar(other)
            if scale != 1.0:
                x = scale * x
            if p < 0:
                x = power(maximum(x, MIN_DISTANCE_M), p)
            elif p != 1.0:
                x = power(x, p)
            S.append(gain * x if gain != 1.0 else x)
        V = []
        for name, perp in self.vectors:
            x, y = m.vector(name)
            V.append((y, -x) if perp else (x, y))
        return S, V

    def reference_command(self, view: View) -> Vec:
        """The commanded velocity (x, y) [m/s; world frame], bitwise the batch engine's row (the
        loop ``command`` is generated from)."""
        m = Row(view)
        S, V = self.measure(m)
        vx = vy = 0.0
        for j, (row, (ux, uy)) in enumerate(zip(self.P, V)):
            c = row[0] * S[0]
            for k in range(1, len(S)):
                c += row[k] * S[k]
            if j == 0:
                vx, vy = c * ux, c * uy
            else:
                vx += c * ux
                vy += c * uy
        if self.gain != 1.0:
            vx, vy = self.gain * vx, self.gain * vy
        top = self.max_speed_mps
        if self.renormalise:
            ux, uy = unit(vx, vy)
            vx, vy = top * ux, top * uy
        else:
            f = top / maximum(norm(vx, vy), top)
            vx, vy = vx * f, vy * f
        vx = (vx if math.isfinite(vx) else 0.0) + 0.0
        vy = (vy if math.isfinite(vy) else 0.0) + 0.0
        tol = self.goal_tolerance_m
        if tol is not None and view.goal is not None and m.scalar("goal_distance") <= tol:
            return 0.0, 0.0
        return vx, vy


def _generate(law: Law) -> Callable[[View], Vec]:
    """``law.reference_command`` as straight-line code for this controller: per scalar its product,
    scale, power and gain; per vector its perp; each P row's sum left to right; the speed rule.
    Constants are closure variables; measurements and helpers are looked up in this module when
    called (a test that patches one sees it here too); each measurement is asked for once."""
    const: list[float] = []

    def c(value: float) -> str:
        const.append(value)
        return f"c{len(const) - 1}"

    names = list(dict.fromkeys(n for of, *_ in law.scalars for n in of))
    vnames = list(dict.fromkeys(n for n, _ in law.vectors))
    body = ["m = Row(view)"]
    body += [f"a{k} = SCALARS[{n!r}](m)" for k, n in enumerate(names)]
    for i, (of, gain, scale, p) in enumerate(law.scalars):
        body.append(f"x = {' * '.join(f'a{names.index(n)}' for n in of)}")
        if scale != 1.0:
            body.append(f"x = {c(scale)} * x")
        if p < 0:
            body.append(f"x = power(maximum(x, MIN_DISTANCE_M), {c(p)})")
        elif p != 1.0:
            body.append(f"x = power(x, {c(p)})")
        body.append(f"s{i} = {c(gain)} * x" if gain != 1.0 else f"s{i} = x")
    body += [f"b{k}x, b{k}y = VECTORS[{n!r}](m)" for k, n in enumerate(vnames)]
    for j, ((name, perp), row) in enumerate(zip(law.vectors, law.P)):
        b = vnames.index(name)
        ux, uy = (f"b{b}y", f"-b{b}x") if perp else (f"b{b}x", f"b{b}y")
        body.append("k = " + " + ".join(f"{c(w)} * s{i}" for i, w in enumerate(row)))
        body += [f"vx, vy = k * {ux}, k * {uy}"] if j == 0 else [f"vx += k * {ux}", f"vy += k * {uy}"]
    if law.gain != 1.0:
        g = c(law.gain)
        body.append(f"vx, vy = {g} * vx, {g} * vy")
    top = c(law.max_speed_mps)
    body += (
        ["ux, uy = unit(vx, vy)", f"vx, vy = {top} * ux, {top} * uy"]
        if law.renormalise
        else [f"f = {top} / maximum(norm(vx, vy), {top})", "vx, vy = vx * f, vy * f"]
    )
    body += ["vx = (vx if math.isfinite(vx) else 0.0) + 0.0", "vy = (vy if math.isfinite(vy) else 0.0) + 0.0"]
    if law.goal_tolerance_m is not None:
        d = f"a{names.index('goal_distance')}" if "goal_distance" in names else "m.scalar('goal_distance')"
        body.append(f"if view.goal is not None and {d} <= {c(law.goal_tolerance_m)}:")
        body.append("    return 0.0, 0.0")
    body.append("return vx, vy")
    src = "\n".join(
        [
            f"def make({', '.join(f'c{k}' for k in range(len(const)))}):",
            "    def command(view):",
            *(f"        {line}" for line in body),
            "    return command",
        ]
    )
    made: dict = {}
    exec(src, globals(), made)  # noqa: S102 - source built above from measurement names (repr) only
    return made["make"](*const)

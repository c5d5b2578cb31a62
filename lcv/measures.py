"""The measurement library: named scalars and vectors computed from what a robot senses.

Everything is batched over arbitrary leading dimensions ``...``: the agent evaluates one robot
(leading shape ``()``), the batch engine evaluates B parameter sets (``(B,)``, sequential order) or
B parameter sets x N robots (``(B, N)``, synchronous order) with the same code, which is why the two
engines agree to round-off.

Conventions (see EXPERIMENTS.md):
- Neighbours are candidates strictly closer than the sensing range; the nearest-neighbour tie goes
  to the first candidate in order (robots are ordered by index / id).
- Every degenerate case is defined: the unit vector of a zero vector is zero, "no neighbour" gives
  the task's declared default distance, never NaN or inf.
- Units: metres, metres per second, radians; world frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from . import lean
from .exact import atan2_array
from .lazy import np
from .lean import MIN_DISTANCE_M, Memo, Sensing, cached, registrar

__all__ = ["MIN_DISTANCE_M", "Sensing", "LocalView", "Measurements", "norm", "unit", "perp"]


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm along the last axis (size 2). One formula for every batch size, so a row's
    result never depends on how many rows run beside it (np.hypot is 7x slower on batches)."""
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


def unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (size 2); the unit vector of a zero vector is zero."""
    n = norm(v)
    return v / np.where(n > 0.0, n, 1.0)[..., None]


def perp(v: np.ndarray) -> np.ndarray:
    """The perpendicular (x, y) -> (y, -x), as in the paper (a clockwise quarter turn)."""
    return v[..., ::-1] * (1.0, -1.0)


def ordered_sum(a: np.ndarray, axis: int) -> np.ndarray:
    """The sum along ``axis``, added left to right: ``np.sum`` adds pairwise or in an order set by
    memory layout, and a row's value must not depend on its batch (lcv.lean adds left to right)."""
    return np.take(np.add.accumulate(a, axis=axis), -1, axis=axis)


def gather(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[..., idx, ...]`` per leading index: a (L, K, *rest), idx (L,) ints -> (L, *rest)."""
    lead = idx.shape
    flat = a.reshape((-1,) + a.shape[len(lead) :])
    return flat[np.arange(flat.shape[0]), idx.ravel()].reshape(lead + a.shape[len(lead) + 1 :])


@dataclass(frozen=True)
class LocalView:
    """What robots sense, batched over leading dimensions ``...`` (shape ``L``).

    pos (L, 2): own position [m]. vel (L, 2): own current velocity [m/s].
    group (L,): own group id (int).
    nb_pos (L, K, 2), nb_vel (L, K, 2), nb_group (L, K): candidate neighbours, in robot order.
    nb_valid (L, K) bool: the candidate exists (False for self and padding).
    goal (L, 2) or None: own goal [m].
    points (M, 2) or None: search points [m]; counters (L, M): their counters.
    sensing: the task's sensing rules.

    Candidates need not be pre-filtered by range: the view applies the strict range rule itself.
    """

    pos: np.ndarray
    vel: np.ndarray
    group: np.ndarray
    nb_pos: np.ndarray
    nb_vel: np.ndarray
    nb_group: np.ndarray
    nb_valid: np.ndarray
    sensing: Sensing
    goal: np.ndarray | None = None
    points: np.ndarray | None = None
    counters: np.ndarray | None = None

    def __post_init__(self):
        if np.shape(self.nb_pos)[-2] == 0:  # no candidate: one absent placeholder keeps shapes valid
            lead = np.shape(self.pos)[:-1]
            object.__setattr__(self, "nb_pos", np.zeros(lead + (1, 2)))
            object.__setattr__(self, "nb_vel", np.zeros(lead + (1, 2)))
            object.__setattr__(self, "nb_group", np.zeros(lead + (1,), dtype=int))
            object.__setattr__(self, "nb_valid", np.zeros(lead + (1,), dtype=bool))


SCALARS: dict[str, Callable] = {}
VECTORS: dict[str, Callable] = {}


class Measurements(Memo):
    """Lazily computed, cached measurements of one LocalView (arrays with leading shape L). Each
    quantity is computed at most once and only if some requested measure needs it."""

    scalars = SCALARS
    vectors = VECTORS
    v: LocalView

    # --- shared intermediate quantities -------------------------------------------------------
    @cached
    def rel(self) -> np.ndarray:
        """(L, K, 2) candidate positions relative to self [m]."""
        return self.v.nb_pos - self.v.pos[..., None, :]

    @cached
    def dist(self) -> np.ndarray:
        """(L, K) distances to candidates [m]."""
        return norm(self.rel)

    @cached
    def sensed(self) -> np.ndarray:
        """(L, K) bool: candidate is a sensed neighbour (exists and strictly within range)."""
        return self.v.nb_valid & (self.dist < self.v.sensing.range_m)

    @cached
    def nn_index(self) -> np.ndarray:
        """(L,) index of the nearest sensed neighbour (first on ties; arbitrary if none)."""
        return np.argmin(self.sensed_dist, axis=-1)

    @cached
    def nn_dist(self) -> np.ndarray:
        """(L,) distance to the nearest sensed neighbour, +inf if none [m]."""
        return gather(self.sensed_dist, self.nn_index)

    @cached
    def has_nb(self) -> np.ndarray:
        """(L,) bool: at least one neighbour is sensed."""
        return np.isfinite(self.nn_dist)

    @cached
    def nn_pos(self) -> np.ndarray:
        """(L, 2) position of the nearest sensed neighbour (own position if none) [m]."""
        return self.v.pos + self.nn_rel

    @cached
    def sensed_dist(self) -> np.ndarray:
        """(L, K) distances to sensed neighbours, +inf for the others [m]."""
        return np.where(self.sensed, self.dist, np.inf)

    @cached
    def nn_rel(self) -> np.ndarray:
        """(L, 2) vector to the nearest sensed neighbour (first on ties), zero if none [m]."""
        nearest = gather(self.rel, self.nn_index)
        return np.where(self.has_nb[..., None], nearest, 0.0)

    def _centroid_rel(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vector from self to the centroid of masked candidates (zero if none), and the count."""
        count = mask.sum(axis=-1)
        total = ordered_sum(np.where(mask[..., None], self.rel, 0.0), axis=-2)
        return total / np.maximum(count, 1)[..., None], count

    @cached
    def same_mask(self) -> np.ndarray:
        return self.sensed & (self.v.nb_group == self.v.group[..., None])

    @cached
    def other_mask(self) -> np.ndarray:
        return self.sensed & (self.v.nb_group != self.v.group[..., None])

    @cached
    def other_centroid(self) -> tuple[np.ndarray, np.ndarray]:
        return self._centroid_rel(self.other_mask)

    @cached
    def point_rel(self) -> np.ndarray:
        """(L, M, 2) search points relative to self [m]."""
        return self._points - self.v.pos[..., None, :]

    @cached
    def point_sensed(self) -> np.ndarray:
        """(L, M) bool: search point strictly within sensing range."""
        return norm(self.point_rel) < self.v.sensing.range_m

    @cached
    def closest_point(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vector to the closest sensed point (L, 2), its counter (L,), any sensed (L,))."""
        d = np.where(self.point_sensed, norm(self.point_rel), np.inf)
        idx = np.argmin(d, axis=-1)
        any_ = self.point_sensed.any(axis=-1)
        vec = gather(self.point_rel, idx)
        counters = np.broadcast_to(self._counters, idx.shape + self._counters.shape[-1:])
        counter = gather(counters, idx)
        return np.where(any_[..., None], vec, 0.0), np.where(any_, counter, 0.0), any_


# --- the library ------------------------------------------------------------------------------
#: What a measurement needs from its task beyond robots ('goal', 'search_points'), declared once
#: in lcv.lean; checked when a controller is loaded for a task (Task.check_controller).
NEEDS = lean.NEEDS
_scalar = registrar(SCALARS)
_vector = registrar(VECTORS)


@_scalar("one")
def _one(m: Measurements) -> np.ndarray | np.float64:
    """The constant 1 (bias term)."""
    return np.ones(m.v.pos.shape[:-1]) if m.v.pos.ndim > 1 else np.float64(1.0)


@_scalar("nn_distance")
def _nn_distance(m: Measurements) -> np.ndarray:
    """Distance to the nearest sensed neighbour [m]; the task's default if none."""
    return np.where(m.has_nb, m.nn_dist, m.v.sensing.nn_default_m)


@_scalar("neighbour_count")
def _neighbour_count(m: Measurements) -> np.ndarray:
    """Number of sensed neighbours."""
    return m.sensed.sum(axis=-1).astype(float)


@_scalar("same_group_count")
def _same_group_count(m: Measurements) -> np.ndarray:
    """Number of sensed neighbours of the robot's own group."""
    return m.same_mask.sum(axis=-1).astype(float)


@_scalar("other_group_count")
def _other_group_count(m: Measurements) -> np.ndarray:
    """Number of sensed neighbours of another group."""
    return m.other_mask.sum(axis=-1).astype(float)


@_scalar("other_centroid_distance")
def _other_centroid_distance(m: Measurements) -> np.ndarray:
    """Distance to the centroid of sensed other-group robots [m]; the task's default if none."""
    rel, count = m.other_centroid
    return np.where(count > 0, norm(rel), m.v.sensing.no_other_group_distance_m)


@_scalar("origin_distance")
def _origin_distance(m: Measurements) -> np.ndarray:
    """Distance to the map origin [m]."""
    return norm(m.v.pos)


@_scalar("goal_distance")
def _goal_distance(m: Measurements) -> np.ndarray:
    """Distance to the robot's goal [m]."""
    return norm(m._goal - m.v.pos)


@_scalar("speed")
def _speed(m: Measurements) -> np.ndarray:
    """Own current speed [m/s]."""
    return norm(m.v.vel)


@_scalar("mean_neighbour_speed")
def _mean_neighbour_speed(m: Measurements) -> np.ndarray:
    """Mean speed of sensed neighbours [m/s]; 0 if none."""
    count = m.sensed.sum(axis=-1)
    return ordered_sum(np.where(m.sensed, norm(m.v.nb_vel), 0.0), axis=-1) / np.maximum(count, 1)


@_scalar("nn_origin_distance_gap")
def _nn_origin_distance_gap(m: Measurements) -> np.ndarray:
    """Own distance to the origin minus the nearest neighbour's [m]; 0 if no neighbour."""
    return np.where(m.has_nb, m.scalar("origin_distance") - norm(m.nn_pos), 0.0)


@_scalar("nn_bearing_gap")
def _nn_bearing_gap(m: Measurements) -> np.ndarray:
    """Angle of (origin -> nearest neighbour) minus angle of (origin -> self), wrapped to
    (-pi, pi] [rad]; 0 if no neighbour."""
    both = np.stack(np.broadcast_arrays(m.nn_pos, m.v.pos))  # one atan2 call for the two angles
    angle = atan2_array(both[..., 1], both[..., 0])
    a = angle[0] - angle[1]
    wrapped = np.pi - np.mod(np.pi - a, 2.0 * np.pi)  # in (-pi, pi]
    return np.where(m.has_nb, wrapped, 0.0)


@_scalar("closest_point_counter")
def _closest_point_counter(m: Measurements) -> np.ndarray:
    """Counter of the closest sensed search point; 0 if none."""
    return m.closest_point[1]


@_vector("nn_unit")
def _nn_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the nearest sensed neighbour; zero if none."""
    return unit(m.nn_rel)


@_vector("centroid_unit")
def _centroid_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the centroid of sensed neighbours (self excluded); zero if none."""
    return unit(m._centroid_rel(m.sensed)[0])


@_vector("same_centroid_unit")
def _same_centroid_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the centroid of sensed same-group robots; zero if none."""
    return unit(m._centroid_rel(m.same_mask)[0])


@_vector("other_centroid_unit")
def _other_centroid_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the centroid of sensed other-group robots; zero if none."""
    return unit(m.other_centroid[0])


@_vector("origin_unit")
def _origin_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the map origin; zero at the origin."""
    return unit(-m.v.pos)


@_vector("goal_unit")
def _goal_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the robot's goal; zero at the goal."""
    return unit(m._goal - m.v.pos)


@_vector("heading_unit")
def _heading_unit(m: Measurements) -> np.ndarray:
    """Unit vector of the circular mean heading of sensed neighbours and self (the authors used an
    arithmetic mean of angles; this is the proper circular mean). Robots at rest have no heading
    and do not count; zero if no one has one or the headings cancel."""
    own = unit(m.v.vel)
    others = ordered_sum(np.where(m.sensed[..., None], unit(m.v.nb_vel), 0.0), axis=-2)
    return unit(own + others)


@_vector("velocity")
def _velocity(m: Measurements) -> np.ndarray:
    """Own current velocity, not normalised [m/s]."""
    return m.v.vel


@_vector("neighbour_velocity_unit")
def _neighbour_velocity_unit(m: Measurements) -> np.ndarray:
    """Unit vector of the mean velocity of sensed neighbours; zero if none."""
    return unit(ordered_sum(np.where(m.sensed[..., None], m.v.nb_vel, 0.0), axis=-2))


@_vector("weighted_points_unit")
def _weighted_points_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the counter-weighted centroid of sensed search points (the weighted sum of
    the vectors to them); zero if none is sensed or the weighted sum vanishes."""
    w = np.where(m.point_sensed, m._counters, 0.0)
    return unit(ordered_sum(m.point_rel * w[..., None], axis=-2))


@_vector("closest_point_unit")
def _closest_point_unit(m: Measurements) -> np.ndarray:
    """Unit vector to the closest sensed search point; zero if none."""
    return unit(m.closest_point[0])


def describe(name: str) -> str:
    """First docstring line of a measurement."""
    fn = SCALARS.get(name) or VECTORS.get(name)
    return (fn.__doc__ or "").strip().splitlines()[0] if fn else ""

"""Black-box optimizers on one ask/tell interface: Bayesian optimization (scikit-optimize), random
search, CMA-ES (the ``cma`` package).

``ask(n)`` returns n points (d,) inside the space's bounds; ``tell(xs, ys)`` reports their costs.
``batch`` is the number of points an optimizer wants per ask (CMA-ES: its population).
``replay(xs, ys)`` rebuilds the state from a trial log without asking again (resume).
A warm start ``x0`` (e.g. the hand-tuned P) is the first point asked; CMA-ES also centres on it.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from lcv.errors import UserError, unknown

from .space import Space

#: scikit-optimize settings (bench/bench_tuner.py measures overhead and quality of each):
#: "default": the library's own: GP kernel fit from 3 starts, EI maximised by L-BFGS from 5
#:   restarts over 10,000 sampled points;
#: "fast": the same with 2,000 points and 2 L-BFGS restarts;
#: "lean": one kernel fit, EI maximised over 10,000 sampled points (no L-BFGS);
#: "local": one kernel fit, EI maximised over 2,000 uniform points and 2,000 perturbations of the
#:   best points so far (see ``BayesOpt._ask_local``); from 60 % of the budget on, local
#:   refinement of the best point instead of the GP (see ``BayesOpt._ask_refine``).
BO_PROFILES: dict[str, dict[str, Any]] = {
    "default": {
        "gp_restarts": 2,
        "acq_optimizer": "lbfgs",
        "acq_optimizer_kwargs": {"n_points": 10000, "n_restarts_optimizer": 5},
    },
    "fast": {
        "gp_restarts": 2,
        "acq_optimizer": "lbfgs",
        "acq_optimizer_kwargs": {"n_points": 2000, "n_restarts_optimizer": 2},
    },
    "lean": {"gp_restarts": 0, "acq_optimizer": "sampling", "acq_optimizer_kwargs": {"n_points": 10000}},
    # n_points 1: scikit-optimize's own search after each tell is not used by this profile
    "local": {
        "gp_restarts": 0,
        "acq_optimizer": "sampling",
        "acq_optimizer_kwargs": {"n_points": 1},
        "local_candidates": 2000,
        "refine_from": 0.6,
    },
    # not scikit-optimize's loop: TuRBO-1 on scikit-learn's GP (tuner/trust.py), for cold starts
    "trust": {},
}
DEFAULT_BO_PROFILE = "local"  # a warm start refines the hand-tuned basin
COLD_BO_PROFILE = "trust"  # from scratch: a trust region around the best design point
AUTO = "auto"  # --bo-profile auto: COLD_BO_PROFILE cold, DEFAULT_BO_PROFILE warm
#: Local candidates: Gaussian steps of these sizes (fractions of each bound's width) from each
#: of the best few points, in a random subset of about 20 coordinates (all, in 20 dimensions or fewer).
LOCAL_STEPS = (0.02, 0.05, 0.1, 0.2)
LOCAL_CENTRES = 5
#: Refinement, a (1+1)-ES around the best point: Gaussian steps in every coordinate, the first of
#: this size (fraction of each bound's width), x1.5 after a better point, x1.5^-1/4 after a worse
#: one (the 1/5 success rule), kept within REFINE_STEP_LIMITS.
REFINE_STEP0 = 0.005
REFINE_STEP_LIMITS = (1e-4, 0.2)
OPTIMIZERS = ("bo", "random", "cmaes")


class BayesOpt:
    """GP (Matern 5/2) + expected improvement, scikit-optimize's ask/tell Optimizer."""

    name = "bo"

    def __init__(
        self,
        space: Space,
        seed: int,
        initial: int,
        profile: str = DEFAULT_BO_PROFILE,
        x0=None,
        reference_cost: float | None = None,
        calls: int | None = None,
    ):
        from skopt import Optimizer
        from skopt.space import Real
        from skopt.space import Space as SkSpace
        from skopt.utils import cook_estimator

        if profile not in BO_PROFILES:
            raise unknown("BO profile", profile, BO_PROFILES)
        settings = dict(BO_PROFILES[profile])
        self.local_candidates = settings.pop("local_candidates", 0)
        refine_from = settings.pop("refine_from", None)
        #: refinement may start once this many points are told (None: never; needs the budget)
        self.refine_after = (
            max(initial, round(refine_from * calls)) if refine_from is not None and calls is not None else None
        )
        self.seed = seed
        dims = [Real(float(lo), float(hi), name=n) for n, lo, hi in zip(space.names, space.low, space.high)]
        gp = cook_estimator(
            "GP", space=SkSpace(dims), random_state=seed, n_restarts_optimizer=settings.pop("gp_restarts")
        )  # Matern 5/2, ARD
        self.opt = Optimizer(
            dims,
            base_estimator=gp,
            acq_func="EI",
            n_initial_points=initial,
            initial_point_generator="random",
            random_state=seed,
            **settings,
        )
        self.initial = initial
        self._x0 = None if x0 is None else np.asarray(x0, dtype=float)
        #: the GP sees costs capped here (see ``tell``); refinement needs a P at least as good
        #: as the base controller (log cost at most this)
        #: cold (no reference_cost): both from the initial design's best cost, at its tell
        self.cost_cap = COST_CAP_FACTOR * reference_cost if reference_cost else float("inf")
        self.refine_below = self._gp_value(reference_cost) if reference_cost else float("inf")
        self._cold = not reference_cost
        self._pending: list[tuple[list, float]] = []  # cold: the design's points told before it is complete

    @property
    def batch(self) -> int:
        """The rest of the initial design in one ask (one vectorised batch run), then one point
        at a time: each later point needs the GP fitted on every cost before it."""
        return max(1, self.initial - len(self.opt.Xi) - len(self._pending))

    def ask(self, n: int) -> list[np.ndarray]:
        if self._x0 is not None:
            x0, self._x0 = self._x0, None
            return [x0] + (self.ask(n - 1) if n > 1 else [])
        start = self._refine_start(self.opt.yi)
        if start is not None:
            return self._ask_refine(n, start)
        if self.local_candidates and self.opt.models:  # fitted: the initial design is told
            return self._ask_local(n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # sklearn's convergence chatter on the GP's kernel fit
            pts = [self.opt.ask()] if n == 1 else self.opt.ask(n_points=n)
        return [np.array(p, dtype=float) for p in pts]

    def _ask_local(self, n: int) -> list[np.ndarray]:
        """The n candidates of highest expected improvement under the latest GP, among uniform
        points and perturbations of the best points so far (in the GP's [0, 1]^d coordinates).
        Uniform points alone almost never land near the incumbent in 12-20 dimensions, so EI
        maximised over them explores and hardly ever refines; L-BFGS from them (the "default"
        profile) refines, at 5x the cost. The random stream depends only on the seed and the
        number of points told, so a resumed tune asks what the uninterrupted one would have."""
        from skopt.acquisition import _gaussian_acquisition

        o, k = self.opt, self.local_candidates
        rng = np.random.default_rng([self.seed, 1, len(o.Xi)])
        X = o.space.transform(o.Xi)  # (t, d)
        d = X.shape[1]
        centres = X[np.argsort(o.yi)[:LOCAL_CENTRES]]
        per = max(1, k // (len(centres) * len(LOCAL_STEPS)))
        local = []
        for c in centres:
            for step in LOCAL_STEPS:
                moved = rng.uniform(size=(per, d)) < min(1.0, 20.0 / d)
                local.append(np.clip(c + moved * rng.normal(0.0, step, (per, d)), 0.0, 1.0))
        cands = np.vstack([rng.uniform(size=(k, d))] + local)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            neg_ei = _gaussian_acquisition(
                cands, o.models[-1], y_opt=np.min(o.yi), acq_func="EI", acq_func_kwargs=o.acq_func_kwargs
            )
        best = cands[np.argsort(neg_ei)[:n]]
        return [np.array(p, dtype=float) for p in o.space.inverse_transform(best)]

    def _refine_start(self, y: list[float]) -> int | None:
        """How many points were told when refinement began, given the GP's values y (None: not
        yet): at ``refine_after`` or later, once the best point is no worse than the base
        controller. Before that the tune is still looking for a basin worth refining (refining
        a cold tune regardless did worse; the README has the figures)."""
        if self.refine_after is None or len(y) < self.refine_after:
            return None
        first_good = next((i for i, v in enumerate(y) if v <= self.refine_below), None)
        return None if first_good is None else max(self.refine_after, first_good + 1)

    def _ask_refine(self, n: int, start: int) -> list[np.ndarray]:
        """n Gaussian steps from the best point so far, of the size the 1/5 success rule gives
        over the points told since ``start`` (in the GP's [0, 1]^d coordinates). The GP's length
        scales span the whole box while the cost around a good P changes over steps of a few
        per cent of it (bench/landscape_antipodal.py prints both), so late in a tune EI keeps
        proposing points far from the best, which cost more. Step and
        random stream depend only on the points told: a resumed tune asks what the uninterrupted
        one would have."""
        o = self.opt
        y = o.yi
        best, step = min(y[:start]), REFINE_STEP0
        for v in y[start:]:
            best, factor = (v, 1.5) if v < best else (best, 1.5**-0.25)
            step = float(np.clip(step * factor, *REFINE_STEP_LIMITS))
        rng = np.random.default_rng([self.seed, 2, len(o.Xi)])
        X = o.space.transform(o.Xi)
        x = np.clip(X[int(np.argmin(y))] + rng.normal(0.0, step, (n, X.shape[1])), 0.0, 1.0)
        return [np.array(p, dtype=float) for p in o.space.inverse_transform(x)]

    def tell(self, xs, ys) -> None:
        """The GP models log(min(cost, cost_cap)): the antipodal costs span 250 to 10^8
        (near-collisions), which a GP fits badly raw; the transform is monotone below the cap,
        so the argmin is unchanged. Once every later ask refines, the GP is no longer fitted."""
        if self._cold and not self.opt.yi:  # cold: the initial design sets the cap and the refinement bar
            self._pending += [(list(x), float(y)) for x, y in zip(xs, ys)]
            if len(self._pending) < self.initial:
                return  # kept until the design is complete (scikit-optimize fits nothing before)
            best = min(y for _, y in self._pending[: self.initial])
            self.cost_cap = COST_CAP_FACTOR * best
            self.refine_below = self._gp_value(best)
            xs, ys, self._pending = [x for x, _ in self._pending], [y for _, y in self._pending], []
        logs = [self._gp_value(y) for y in ys]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.opt.tell([[float(v) for v in x] for x in xs], logs, fit=self._refine_start(self.opt.yi + logs) is None)

    def _gp_value(self, cost: float) -> float:
        """What the GP models for a cost: log(min(cost, cost_cap))."""
        return float(np.log(max(min(float(cost), self.cost_cap), 1e-12)))

    def replay(self, xs, ys) -> None:
        if xs:
            self._x0 = None
            self.tell(xs, ys)


class RandomSearch:
    """Uniform random points inside the bounds."""

    name = "random"

    def __init__(self, space: Space, seed: int, batch: int = 10, x0=None):
        self.space, self.rng, self.batch = space, np.random.default_rng(seed), batch
        self._x0 = x0

    def ask(self, n: int) -> list[np.ndarray]:
        first = [] if self._x0 is None else [np.asarray(self._x0, dtype=float)]
        self._x0 = None
        return first + [self.rng.uniform(self.space.low, self.space.high) for _ in range(n - len(first))]

    def tell(self, xs, ys) -> None:
        pass

    def replay(self, xs, ys) -> None:
        self.ask(len(xs))  # keep the random stream where an uninterrupted run would be


class CMAES:
    """CMA-ES with box bounds, started at the box centre with a step of a quarter of its width."""

    name = "cmaes"

    def __init__(self, space: Space, seed: int, x0=None):
        import cma

        self.space = space
        x0 = (space.low + space.high) / 2 if x0 is None else np.asarray(x0, dtype=float)
        sigma0 = float(np.mean(space.high - space.low)) / 4
        self.es = cma.CMAEvolutionStrategy(
            x0, sigma0, {"bounds": [list(space.low), list(space.high)], "seed": seed + 1, "verbose": -9}
        )
        self.batch = self.es.popsize
        self._asked: list[np.ndarray] = []  # the rest of the current generation, not yet handed out
        self._gen_x: list[np.ndarray] = []  # evaluated members of the current generation
        self._gen_y: list[float] = []

    def ask(self, n: int) -> list[np.ndarray]:
        if not self._asked:
            self._asked = [np.clip(x, self.space.low, self.space.high) for x in self.es.ask()]
        out, self._asked = self._asked[:n], self._asked[n:]
        return out

    def tell(self, xs, ys) -> None:
        """Collects a generation; CMA-ES updates once all its members are told."""
        self._gen_x += [np.asarray(x) for x in xs]
        self._gen_y += [float(y) for y in ys]
        if len(self._gen_x) >= self.batch:
            self.es.tell(self._gen_x[: self.batch], self._gen_y[: self.batch])
            self._gen_x, self._gen_y = [], []

    def replay(self, xs, ys) -> None:
        for i in range(0, len(xs), self.batch):
            chunk_x, chunk_y = xs[i : i + self.batch], ys[i : i + self.batch]
            self.ask(len(chunk_x))
            self.tell(chunk_x, chunk_y)


#: The GP's cost cap is this many times the base controller's cost: a candidate half as bad again
#: as the hand-tuned P is simply bad, and modelling how bad spends the GP on the worst region.
#: For the antipodal swap the cap lies just below the plateau of robots that never reach their
#: goals, which the GP then sees as flat instead of a slope to descend (the factor was chosen by
#: comparing 1.2, 1.5 and 3 over 20 seeds; the README has the figures).
COST_CAP_FACTOR = 1.5


def bo_profile_for(profile: str, warm_start: bool) -> str:
    """The BO profile a tune uses: "auto" is COLD_BO_PROFILE from scratch, DEFAULT_BO_PROFILE warm."""
    if profile == AUTO:
        return DEFAULT_BO_PROFILE if warm_start else COLD_BO_PROFILE
    return profile


def make(
    name: str,
    space: Space,
    seed: int,
    initial: int,
    bo_profile: str = DEFAULT_BO_PROFILE,
    x0=None,
    reference_cost: float | None = None,
    calls: int | None = None,
    parallel: int = 1,
):
    """An optimizer by name; ``calls`` (the budget) lets BO's "local" profile start refining;
    ``parallel``: points per round after the initial design (BO "trust": Thompson samples of one
    posterior; random search: independent points; CMA-ES asks its population regardless)."""
    if name not in OPTIMIZERS:
        raise unknown("optimizer", name, OPTIMIZERS)
    if x0 is not None and not space.contains(x0):
        raise UserError("--warm-start: the base controller's P lies outside the bounds; widen them")
    if name == "bo" and bo_profile == "trust":
        from .trust import TrustRegionBO

        return TrustRegionBO(space, seed, initial, q=parallel, x0=x0)
    if name == "bo":
        if parallel > 1:
            raise UserError(
                f"--parallel {parallel}: BO profile {bo_profile} proposes one point at a time; "
                f"use --bo-profile {COLD_BO_PROFILE}"
            )
        return BayesOpt(space, seed, initial, bo_profile, x0, reference_cost=reference_cost, calls=calls)
    if name == "random":
        return RandomSearch(space, seed, batch=max(10, parallel), x0=x0)
    return CMAES(space, seed, x0)


def check_budget(name: str, calls: int, initial: int) -> None:
    if calls < 1:
        raise UserError(f"--calls must be at least 1, got {calls}")
    if name == "bo" and calls < initial:
        raise UserError(
            f"--calls {calls} is below the initial design (--initial {initial}): "
            f"Bayesian optimization would never use its model"
        )
    if initial < 1:
        raise UserError(f"--initial must be at least 1, got {initial}")

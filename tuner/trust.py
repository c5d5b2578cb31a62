"""Bayesian optimization in a trust region (TuRBO-1, Eriksson et al., NeurIPS 2019), for a tune that
starts cold: a Latin hypercube initial design, then a GP (scikit-learn's, the one scikit-optimize
builds on: Matern 5/2 with a length scale per dimension) fitted on every cost so far, and Thompson
samples drawn inside a box around the best point, the box stretched along the dimensions the GP
finds long. The box doubles after ``SUCCESS_TOL`` rounds that improve on the best and halves after
``FAILURE_TOL`` rounds that do not; below ``LENGTH_MIN`` it starts again at ``LENGTH_INIT``.

Why: in the paper's 12-dimensional box most of the volume is robots that never arrive or that
collide (bench/landscape_antipodal.py), while the good P lie in a valley a few per cent of the box
wide. Expected improvement over the whole box keeps exploring it; a trust region spends the
budget where the best points are, and its Thompson samples give ``q`` distinct points per round
(``--parallel``) from one posterior, so a batch costs one GP fit.

The GP models log(min(cost, cap)) standardised, with the cap ``CAP_FACTOR`` x the best cost so
far: taken from the evaluations themselves, so a cold tune evaluates nothing it was not asked to.
Every ask depends only on the seed and the costs told so far, in order (rounds of the initial
design, then ``q`` at a time), so a resumed tune asks what the uninterrupted one would have.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .space import Space

LENGTH_INIT, LENGTH_MIN, LENGTH_MAX = 0.8, 0.5**7, 1.6  # box side, fraction of the unit cube
RESTART_LENGTH = 4.0  # a box this wide is the whole cube, whatever the length scales
SUCCESS_TOL = 3
FAILURE_TOL = 4  # rounds without improvement before the box halves (TuRBO's max(4, d) / q is for longer budgets)
CAP_FACTOR = 1.5
CANDIDATES = 1024  # a power of 2: Sobol points balanced; 2048 were no better on seeds 100-109
EXTRA_DESIGNS = 2
FLAT_TOL, FLAT_COUNT = 0.01, 3  # a plateau: this many costs within 1 % of the best
KERNEL_ITERATIONS = 50
IMPROVEMENT = 1e-3  # a round improves when its best is below best - IMPROVEMENT |best|


class TrustRegionBO:
    """TuRBO-1 over the space's box; ``q``: points per round after the initial design.

    Failed evaluations (a lab's e-stop, geofence, lost robot: no cost) are told as cost None: the
    GP never sees them, a round of failures is a round without improvement, and the next samples
    keep away from them (a candidate nearer a failed point than the best point is dropped)."""

    name = "bo"
    takes_failures = True

    def __init__(self, space: Space, seed: int, initial: int, q: int = 1, x0=None):
        self.space, self.seed, self.initial, self.q = space, seed, initial, max(1, q)
        self.d = space.dims
        self.X: list[np.ndarray] = []  # told points in the unit cube (d,)
        self.y: list[float] = []  # their costs
        self.failed: list[np.ndarray] = []  # points told without a cost, in the unit cube
        self.outcomes: list[float | None] = []  # every cost told, in order; None: failed
        self._x0 = None if x0 is None else self._unit(np.asarray(x0, dtype=float))
        from scipy.stats import qmc

        #: Latin hypercube designs (initial, d) each: the first, then another while the best point
        #: so far sits on a plateau (``flat``), at most EXTRA_DESIGNS more
        self._designs = [
            qmc.LatinHypercube(self.d, seed=np.random.default_rng([seed, 4, r])).random(max(1, initial))
            for r in range(1 + EXTRA_DESIGNS)
        ]
        self._designed = 0  # design points handed out

    # --- coordinates
    def _unit(self, x: np.ndarray) -> np.ndarray:
        return (x - self.space.low) / (self.space.high - self.space.low)

    def _box(self, u: np.ndarray) -> np.ndarray:
        return self.space.low + np.clip(u, 0.0, 1.0) * (self.space.high - self.space.low)

    # --- the ask/tell interface
    def design_size(self) -> int:
        """How many design points this tune takes, from the costs told: ``initial``, and
        ``initial`` more each time a whole design is told and its best point is flat."""
        size = self.initial
        for _ in range(EXTRA_DESIGNS):
            if len(self.y) >= size and flat(self.y[:size]):
                size += self.initial
            else:
                break
        return size

    @property
    def batch(self) -> int:
        left = self.design_size() - len(self.y)
        return left if left > 0 else self.q

    def ask(self, n: int) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        while len(out) < n and self._designed < self.design_size():
            k, self._designed = self._designed, self._designed + 1
            design = self._designs[k // self.initial][k % self.initial]
            out.append(self._x0 if k == 0 and self._x0 is not None else design)  # warm: x0 first
        if len(out) < n:
            out += list(self._thompson(n - len(out)))
        return [self._box(u) for u in out]

    def tell(self, xs, ys) -> None:
        """Costs of the points asked; a cost None: that evaluation failed."""
        for x, y in zip(xs, ys):
            u = self._unit(np.asarray(x, dtype=float))
            if y is None:
                self.failed.append(u)
            else:
                self.X.append(u)
                self.y.append(float(y))
            self.outcomes.append(None if y is None else float(y))

    def replay(self, xs, ys) -> None:
        self.tell(xs, ys)
        self._designed = min(self.design_size(), len(self.outcomes))

    # --- the trust region
    def region(self) -> float:
        """The box side for the next round, from the costs told, in rounds: it doubles after
        SUCCESS_TOL improving rounds, halves after FAILURE_TOL others; once below LENGTH_MIN (the
        region is exhausted, or the best point sits on a plateau) one round samples the whole box
        (RESTART_LENGTH), then the region starts again at LENGTH_INIT around the best point."""
        first = self.design_size()
        if len(self.y) <= first:
            return LENGTH_INIT
        scored = np.cumsum([v is not None for v in self.outcomes])
        after = int(np.searchsorted(scored, first)) + 1  # the outcomes after the design's last cost
        rounds = self.outcomes[after:]
        length, succ, fail, best = LENGTH_INIT, 0, 0, min(self.y[:first])
        for start in range(0, len(rounds), self.q):
            chunk = [v for v in rounds[start : start + self.q] if v is not None]  # failures improve nothing
            if length >= RESTART_LENGTH:  # the global round is over: a fresh region around the best
                length = LENGTH_INIT
            if chunk and min(chunk) < best - IMPROVEMENT * abs(best):
                succ, fail = succ + 1, 0
            else:
                succ, fail = 0, fail + 1
            best = min([best, *chunk])
            if succ == SUCCESS_TOL:
                length, succ = min(2.0 * length, LENGTH_MAX), 0
            elif fail == FAILURE_TOL:
                length, fail = length / 2.0, 0
            if length < LENGTH_MIN:
                length, succ, fail = RESTART_LENGTH, 0, 0
        return length

    def model_values(self) -> np.ndarray:
        """What the GP models: log(min(cost, CAP_FACTOR x best)), standardised (n,)."""
        y = np.asarray(self.y, dtype=float)
        cap = CAP_FACTOR * max(float(y.min()), 1e-12)
        v = np.log(np.clip(y, 1e-12, cap))
        return (v - v.mean()) / (v.std() if v.std() > 0 else 1.0)

    def _gp(self):
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        kernel = ConstantKernel(1.0, (1e-2, 1e2)) * Matern(
            length_scale=np.full(self.d, 0.5), length_scale_bounds=(5e-3, 20.0), nu=2.5
        ) + WhiteKernel(1e-4, (1e-8, 1e-1))
        gp = GaussianProcessRegressor(kernel=kernel, normalize_y=False, optimizer=_fit_kernel, random_state=self.seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # convergence chatter of the kernel fit
            gp.fit(np.array(self.X), self.model_values())
        return gp

    def _thompson(self, n: int) -> np.ndarray:
        """n distinct points (n, d): the minimisers of n posterior samples over candidates in the box.
        BLAS on one thread: for matrices this small, threads cost more than they give (measured:
        an ask at 100 points took 1.7 s with two threads, 0.6 s with one)."""
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            return self._thompson_here(n)

    def _thompson_here(self, n: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 3, len(self.y), *([len(self.failed)] if self.failed else [])])
        gp = self._gp()
        X, v = np.array(self.X), self.model_values()
        centre = X[int(np.argmin(v))]
        scales = np.asarray(gp.kernel_.k1.k2.length_scale, dtype=float).reshape(-1)
        scales = scales / math.exp(float(np.mean(np.log(scales))))  # geometric mean 1
        length = self.region()
        lo = np.clip(centre - scales * length / 2.0, 0.0, 1.0)
        hi = np.clip(centre + scales * length / 2.0, 0.0, 1.0)
        from scipy.stats import qmc

        sobol = qmc.Sobol(self.d, scramble=True, seed=rng.integers(2**31)).random(CANDIDATES)
        cands = lo + (hi - lo) * sobol
        mask = rng.uniform(size=cands.shape) <= min(1.0, 20.0 / self.d)  # perturb ~20 dimensions
        mask[np.arange(len(mask)), rng.integers(self.d, size=len(mask))] = True
        cands = np.where(mask, cands, centre)
        if self.failed:  # away from what failed: keep the candidates nearer the best point than any failure
            to_best = np.linalg.norm(cands - centre, axis=1)
            to_failed = np.min(np.linalg.norm(cands[:, None, :] - np.array(self.failed)[None], axis=2), axis=1)
            keep = to_best < to_failed
            if keep.sum() >= n:
                cands = cands[keep]
        samples = posterior_samples(gp, cands, n, rng)  # (candidates, n)
        chosen: list[int] = []
        for j in range(n):
            order = np.argsort(samples[:, j])
            chosen.append(next(int(i) for i in order if int(i) not in chosen))
        return cands[chosen]


def flat(costs) -> bool:
    """Whether the best cost sits on a plateau: FLAT_COUNT costs (the best among them) within
    FLAT_TOL of it. A region around such a point has nothing to descend (the antipodal swap's
    robots that never arrive cost about 400 wherever they are)."""
    best = min(costs)
    return sum(c <= best + FLAT_TOL * abs(best) for c in costs) >= FLAT_COUNT


def _fit_kernel(objective, theta0, bounds):
    """The GP's kernel fit: L-BFGS from the initial hyperparameters, at most KERNEL_ITERATIONS
    steps (a fit to convergence took 0.8 s at 100 points for no better asks)."""
    from scipy.optimize import minimize

    res = minimize(
        objective, theta0, method="L-BFGS-B", jac=True, bounds=bounds, options={"maxiter": KERNEL_ITERATIONS}
    )
    return res.x, res.fun


def posterior_samples(gp, X: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n joint samples (len(X), n) of the GP's posterior at X, by a Cholesky factor of its
    covariance (jitter added until it factors); scikit-learn's sample_y takes an SVD, 10x slower."""
    mean, cov = gp.predict(X, return_cov=True)
    z = rng.standard_normal((len(X), n))
    jitter = 1e-10 * max(float(np.mean(np.diag(cov))), 1e-12)
    for _ in range(8):
        try:
            L = np.linalg.cholesky(cov + jitter * np.eye(len(X)))
            return mean[:, None] + L @ z
        except np.linalg.LinAlgError:
            jitter *= 100.0
    w, V = np.linalg.eigh(cov)  # the last resort: a PSD square root
    return mean[:, None] + (V * np.sqrt(np.clip(w, 0.0, None))) @ z

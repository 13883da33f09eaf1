"""How far a grid search on a chaotic record's statistics would land on another realisation.

A stick–slip record is chaotic: each simulated point of :func:`fitting.friction.grid_search` is one
realisation, whose band levels scatter about their mean, and so is the record itself.  A grid's best
point moves with them.  The std of the friction fitted on statistics then needs that scatter, which
the misfit-and-sensitivity std (s²(SᵀS)⁻¹ from central differences of single realisations) misses:
differences of noisy statistics make S too steep and the std too small.  Measured on rig-baseline's
stick–slip rail B (docs/friction.md, *The corrected grid's realisation scatter*): six realisations of
the corrected grid, with the record and the coarse optimum the same, chose G from −0.201 to −0.269 s/m.

So the grid's own points estimate what the realisations do: per statistic, a quadratic response
surface in the searched unknowns over every point the grid evaluated (its mean), the residuals'
variance (one realisation's scatter about it, and what a quadratic misses).  The search is then run
again on that surface, :data:`DRAWS` times, with fresh scatter on every point and on the target; the
std of where it lands is the realisation scatter of the fit.  It costs no simulation.
"""

from __future__ import annotations

import numpy as np

from .friction import GRID_SHRINK, grid_round

DRAWS = 200
"""Searches on the response surface, each with a fresh draw of the scatter."""


def _features(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic features [1, x_j, x_j·x_l (j ≤ l)] of x (N, a) and their derivatives: (N, q), (N, q, a)."""
    n, a = x.shape
    pairs = [(j, m) for j in range(a) for m in range(j, a)]
    feats = np.concatenate([np.ones((n, 1)), x, np.stack([x[:, j] * x[:, m] for j, m in pairs], axis=1)], axis=1)
    grad = np.zeros((n, feats.shape[1], a))
    for j in range(a):
        grad[:, 1 + j, j] = 1.0
    for col, (j, m) in enumerate(pairs, start=1 + a):
        grad[:, col, j] += x[:, m]
        grad[:, col, m] += x[:, j]
    return feats, grad


class ResponseSurface:
    """Per statistic, a quadratic in the searched unknowns fitted to a grid's points by least squares.

    Args:
        points: the grid's candidates (N, k).
        statistics: their statistics (N, B, bands), dB; rows with a non-finite one are dropped.
        centre: the origin (k,) of the scaled unknowns x = (θ − centre)/half.
        half: their scales (k,); the unknowns with half 0 are held.

    Attributes:
        scatter: the residuals' std per statistic (B, bands), dB, with N − q degrees of freedom.
    """

    def __init__(self, points: np.ndarray, statistics: np.ndarray, centre: np.ndarray, half: np.ndarray):
        self.active = np.asarray(half) > 0
        self.centre, self.half = np.asarray(centre, float), np.asarray(half, float)
        stats = np.asarray(statistics, float)
        self.shape = stats.shape[1:]
        y = stats.reshape(len(stats), -1)
        keep = np.all(np.isfinite(y), axis=1)
        feats, _ = _features(self._scaled(np.asarray(points, float)[keep]))
        if keep.sum() <= feats.shape[1]:
            raise ValueError(f"a response surface of {feats.shape[1]} terms needs more than {int(keep.sum())} points")
        self.coef, *_ = np.linalg.lstsq(feats, y[keep], rcond=None)
        rss = np.sum((y[keep] - feats @ self.coef) ** 2, axis=0)
        self.scatter = np.sqrt(rss / (keep.sum() - feats.shape[1])).reshape(self.shape)

    def _scaled(self, theta: np.ndarray) -> np.ndarray:
        return ((theta - self.centre) / np.where(self.active, self.half, 1.0))[:, self.active]

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        """The surface's statistics at θ (N, k): (N, B, bands)."""
        return (_features(self._scaled(np.atleast_2d(theta)))[0] @ self.coef).reshape(-1, *self.shape)

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """∂ statistics/∂θ at one θ (k,): (B·bands, k), 0 in the held unknowns."""
        grad = _features(self._scaled(np.asarray(theta, float)[None]))[1][0]  # (q, a)
        out = np.zeros((self.coef.shape[1], len(self.active)))
        out[:, self.active] = (self.coef.T @ grad) / self.half[self.active]
        return out


def realisation_std(surface: ResponseSurface, target: np.ndarray, theta0: np.ndarray, span: np.ndarray, *,
                    points: int, rounds: int, target_realisations: int, seed: int = 0) -> np.ndarray:
    """The std (k,) of where :func:`fitting.friction.grid_search` (from ``theta0`` over ``span``, ``points``
    per unknown, ``rounds`` rounds) lands on other realisations, searched on ``surface``.

    Each of :data:`DRAWS` searches adds the surface's scatter, drawn afresh, to every point it evaluates,
    and to the target that of ``target_realisations`` realisations (independent, each scattering like a
    grid point): 1 for a record alone, 3 for a record less a fine-minus-coarse offset taken at one point.
    0 in the held unknowns.
    """
    rng = np.random.default_rng(seed)
    sigma = surface.scatter
    ends = []
    for _ in range(DRAWS):
        drawn = np.asarray(target) + np.sqrt(target_realisations) * sigma * rng.standard_normal(sigma.shape)

        def evaluate(cand):
            return surface(cand) + sigma * rng.standard_normal((len(cand), *sigma.shape))

        centre, half = np.asarray(theta0, float), np.asarray(span, float) / 2
        best, cost = centre, np.inf
        for _ in range(rounds):
            _, _, _, best, cost = grid_round(evaluate, drawn, centre, half, points, best, cost)
            centre, half = best, half / GRID_SHRINK
        ends.append(best)
    return np.where(surface.active, np.std(ends, axis=0), 0.0)

"""Out-of-sample judgement of a material effect: refit without a fold of tests, predict the fold.

Why whole tests: every test is its own record (a fresh sample, its own noise,
its own fitted crosshead ramps), so the residual's correlated part — the ramp
fit's error, the cycle-to-cycle state — stays inside a test.  Held-out cycles
of a test share that error and the force state with its fitted cycles; held-out
tests share nothing but the parameters, which is what a model with an extra
effect claims to know better.

Folds (:func:`holdout_folds`): the tests ranked by rate and by f_max, fold =
(rate rank + f_max rank) mod K, K = min(3, tests).  On a full grid of three
rates × three force levels (the shared datasets) this is a Latin square: each
fold holds out one test of every rate and every level, so every held-out test
is a rate *and* a level the training tests have (interpolation, as the chain
model uses the fit).  Where that leaves a fold empty, the tests in (rate,
f_max) order are dealt round-robin instead (three tests: leave one out).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..hysteresis import HysteresisProblem
from .extended import EffectFit, _Arrays, model_residual

HOLDOUT_FOLDS = 3
"""At most this many folds (every fold's refit is a fit of all the others)."""


def holdout_folds(problem: HysteresisProblem, folds: int = HOLDOUT_FOLDS) -> np.ndarray:
    """The fold of every test (module docstring), shape (T,), values 0 … K − 1, every fold used.

    Raises:
        ValueError: fewer than two tests (nothing to hold out).
    """
    tests = problem.data.tests
    if len(tests) < 2:
        raise ValueError(f"out-of-sample acceptance needs at least 2 tensile tests, got {len(tests)}")
    k = min(folds, len(tests))
    rate_rank = np.unique([t.rate_m_per_s for t in tests], return_inverse=True)[1]
    level_rank = np.unique([t.f_max_N for t in tests], return_inverse=True)[1]
    fold = (rate_rank + level_rank) % k
    if np.unique(fold).size < k:
        order = sorted(range(len(tests)), key=lambda i: (tests[i].rate_m_per_s, tests[i].f_max_N))
        fold = np.empty(len(tests), int)
        fold[order] = np.arange(len(tests)) % k
    return fold.astype(int)


def training_arrays(arrays: _Arrays, fold: np.ndarray, held: int) -> _Arrays:
    """The padded problem without the tests of fold ``held`` (their mask 0)."""
    with jax.enable_x64(True):  # the arrays are float64
        keep = jnp.asarray(fold != held, jnp.float64)[:, None]
        mask = arrays.mask * keep
        return dataclasses.replace(arrays, mask=mask, force=arrays.force * keep,
                                   n_samples=int(np.asarray(mask).sum()))


@dataclasses.dataclass(frozen=True)
class HeldOutError:
    """A model's error on tests it was not fitted to: refitted without each fold, evaluated on it.

    Attributes:
        effects: the model's material effects.
        rss_N2: sum of squared held-out residuals over all tests.
        n_samples: samples of all tests.
        per_test_rmse_N: {test_id: RMSE of that test, predicted by the refit without its fold}.
        fits: the refit of every fold (fold order).
    """

    effects: tuple[str, ...]
    rss_N2: float
    n_samples: int
    per_test_rmse_N: dict[str, float]
    fits: tuple[EffectFit, ...]

    @property
    def rmse_N(self) -> float:
        """RMS held-out residual over all samples."""
        return math.sqrt(self.rss_N2 / self.n_samples)


def held_out_error(problem: HysteresisProblem, arrays: _Arrays, fold: np.ndarray,
                   refit: Callable[[int, _Arrays], EffectFit]) -> HeldOutError:
    """Refit without each fold (``refit(fold index, training arrays)``) and collect the error on that fold."""
    tests = problem.data.tests
    fits, per_test, rss = [], {}, 0.0
    for held in range(int(fold.max()) + 1):
        fit = refit(held, training_arrays(arrays, fold, held))
        fits.append(fit)
        residual = model_residual(problem, fit.params, fit.effects, fit.effect_params, arrays)
        for i in np.flatnonzero(fold == held):
            r = residual[i]
            per_test[tests[i].test_id] = float(np.sqrt(np.mean(r**2)))
            rss += float(r @ r)
    effects = fits[0].effects
    return HeldOutError(effects, rss, arrays.n_samples, {t.test_id: per_test[t.test_id] for t in tests}, tuple(fits))

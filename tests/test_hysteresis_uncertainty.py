"""The cluster-robust covariance of the hysteresis fits against the sampling spread it claims to estimate."""

from __future__ import annotations

import numpy as np

from fitting._lm import gauss_newton_covariance
from fitting.hysteresis_uncertainty import cluster_robust_covariance


def _experiment(correlated: bool, trials: int = 400, clusters: int = 60, size: int = 40, seed: int = 0):
    """Least squares of a line on clustered data: the estimates' spread over trials (Monte Carlo) and the
    mean of each std formula.  Correlated: half the noise is shared within a cluster (a ramp's error)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, clusters * size)
    jac = np.stack([np.ones_like(x), x], axis=1)
    labels = np.repeat(np.arange(clusters), size)
    estimates, robust, fisher = [], [], []
    for _ in range(trials):
        noise = rng.standard_normal(x.size)
        if correlated:
            noise = np.sqrt(0.5) * noise + np.sqrt(0.5) * rng.standard_normal(clusters)[labels]
        beta, *_ = np.linalg.lstsq(jac, 1.0 + 2.0 * x + noise, rcond=None)
        r = jac @ beta - (1.0 + 2.0 * x + noise)
        estimates.append(beta)
        robust.append(np.sqrt(np.diag(cluster_robust_covariance(jac, r, labels))))
        fisher.append(np.sqrt(np.diag(gauss_newton_covariance(jac, float(r @ r), x.size))))
    return np.std(estimates, axis=0), np.mean(robust, axis=0), np.mean(fisher, axis=0)


def test_cluster_robust_std_matches_the_spread_with_and_without_correlation():
    spread, robust, fisher = _experiment(correlated=False)
    np.testing.assert_allclose(robust, spread, rtol=0.12)  # white: the same as Fisher …
    np.testing.assert_allclose(fisher, spread, rtol=0.12)
    spread, robust, fisher = _experiment(correlated=True)
    np.testing.assert_allclose(robust, spread, rtol=0.12)  # … correlated within clusters: still right,
    assert np.all(fisher < 0.3 * spread)  # where Fisher is ~√(size/2) ≈ 4.5× too small

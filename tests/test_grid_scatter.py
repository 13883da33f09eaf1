"""The realisation scatter of a grid search on noisy statistics, and the response surface behind it."""

import types

import numpy as np
import pytest

from fitting.friction import grid_search
from fitting.grid_scatter import ResponseSurface, realisation_std

B, BANDS = 4, 3
rng0 = np.random.default_rng(3)
LIN = rng0.normal(size=(B * BANDS, 2))  # statistics' slopes in (μ0, G), per unit of the grid's half-span
CURV = np.abs(rng0.normal(size=(B * BANDS, 2))) + 0.5  # their curvature
TRUTH = np.array([0.26, -0.20, 1e-4])
HALF = np.array([0.02, 0.06, 0.0])


def mean_statistics(theta):
    """Statistics quadratic in (μ0, G), H held: (N, B, bands)."""
    x = (np.atleast_2d(theta)[:, :2] - TRUTH[:2]) / HALF[:2]
    return (x @ LIN.T + (x**2) @ CURV.T).reshape(-1, B, BANDS)


class NoisyRail:
    """grid_search's simulator: every evaluation one realisation, the mean statistics + N(0, σ²)."""

    def __init__(self, sigma, seed):
        self.sigma, self.rng = sigma, np.random.default_rng(seed)
        self.data = types.SimpleNamespace(rail="B", psd=None)

    def psd(self, theta):
        return mean_statistics(np.asarray(theta, float)) + self.sigma * self.rng.standard_normal((len(theta), B, BANDS))

    def statistics_db(self, psd):
        return np.asarray(psd)


def test_a_response_surface_reproduces_quadratic_statistics_and_their_slopes():
    points = TRUTH + np.random.default_rng(1).uniform(-1, 1, size=(30, 3)) * HALF
    surface = ResponseSurface(points, mean_statistics(points), TRUTH, HALF)
    probe = TRUTH + np.array([0.01, -0.03, 0.0])
    np.testing.assert_allclose(surface(probe), mean_statistics(probe), atol=1e-9)
    assert np.max(surface.scatter) < 1e-9
    x = (probe[:2] - TRUTH[:2]) / HALF[:2]  # ∂/∂θ of x·LIN + x²·CURV, by hand
    exact = (LIN + 2 * CURV * x) / HALF[:2]
    np.testing.assert_allclose(surface.jacobian(probe)[:, :2], exact, rtol=1e-7)
    assert np.all(surface.jacobian(probe)[:, 2] == 0.0)


def test_a_response_surfaces_scatter_is_the_statistics_noise():
    sigma = 0.7
    points = TRUTH + np.random.default_rng(2).uniform(-1, 1, size=(400, 3)) * HALF
    noisy = mean_statistics(points) + sigma * np.random.default_rng(5).standard_normal((400, B, BANDS))
    surface = ResponseSurface(points, noisy, TRUTH, HALF)
    assert np.sqrt(np.mean(surface.scatter**2)) == pytest.approx(sigma, rel=0.05)


def test_the_realisation_std_from_one_grid_predicts_the_grid_searchs_scatter_over_realisations():
    """Independent realisations (each its own noise on every point and on the record) give the real
    scatter of grid_search's answer; the std read off a single one of those grids must match it."""
    sigma, start, span = 0.8, TRUTH + np.array([0.01, 0.03, 0.0]), 2 * HALF
    ends, predicted = [], []
    for seed in range(40):
        sim = NoisyRail(sigma, seed)
        record = mean_statistics(TRUTH)[0] + sigma * sim.rng.standard_normal((B, BANDS))
        grid = grid_search(sim, start, span=span, points=5, rounds=2, progress=False, target=record)
        ends.append(grid.theta)
        if seed < 5:
            surface = ResponseSurface(grid.points, grid.statistics, start, span / 2)
            predicted.append(realisation_std(surface, record, start, span, points=5, rounds=2, target_realisations=1))
    real = np.std(ends, axis=0)
    assert real[0] > 0 and real[1] > 0 and real[2] < 1e-15  # H held
    for p in predicted:
        assert p[2] == 0.0
        np.testing.assert_array_less(real[:2] / 1.6, p[:2])
        np.testing.assert_array_less(p[:2], real[:2] * 1.6)
    # a target of three realisations (record, fine and coarse at one point) scatters the answer more
    three = realisation_std(surface, record, start, span, points=5, rounds=2, target_realisations=3)
    assert np.all(three[:2] > predicted[-1][:2])

"""The cost's texture (fitting/cost_texture.py): σ_τ read off the simulated points, and the std it adds."""

import numpy as np
import pytest

from fitting.cost_texture import (
    MIN_TEXTURE_DOF,
    TEXTURE_RADII,
    CostLog,
    cost_texture,
    quadratic_design,
    texture_covariance,
)
from jaxchain.resume import Fingerprint, ResumeState


def _quadratic_cost(z):
    """A smooth cost (N,) of z (N, 3): a tilted bowl with cross terms."""
    h = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, -0.4], [0.5, -0.4, 2.0]])
    d = z - np.array([0.1, -0.2, 0.05])
    return 7.0 + np.einsum("ni,ij,nj->n", d, h, d) + d @ np.array([0.3, 0.0, -0.2])


def test_a_full_quadratic_carries_no_texture_and_white_texture_is_recovered():
    rng = np.random.default_rng(11)
    z = rng.uniform(-0.5, 0.5, size=(400, 3))
    smooth = cost_texture(z, _quadratic_cost(z), np.zeros(3), radius=0.6)
    assert smooth.estimated and smooth.std < 1e-9 and smooth.coefficients == 10
    sigma = 0.4
    textured = cost_texture(z, _quadratic_cost(z) + rng.normal(scale=sigma, size=len(z)), np.zeros(3), radius=0.6)
    # σ̂ of n − 10 = 390 degrees of freedom: its relative std is 1/√(2·390) = 3.6 %, so ±15 % is 4 of them
    assert textured.dof == 390 and abs(textured.std / sigma - 1) < 0.15


def test_only_the_points_in_the_box_about_the_end_count():
    rng = np.random.default_rng(3)
    z = rng.uniform(-0.5, 0.5, size=(120, 3))
    c = _quadratic_cost(z) + rng.normal(scale=0.2, size=len(z))
    far = np.vstack([z[:20] + 3.0, np.full((1, 3), 0.1)])  # outside, and one point inside that is not finite
    with_far = cost_texture(np.vstack([z, far]), np.concatenate([c, 1e3 * rng.random(20), [np.inf]]), np.zeros(3),
                            radius=0.6)
    alone = cost_texture(z, c, np.zeros(3), radius=0.6)
    assert with_far.points == alone.points == 120 and with_far.std == pytest.approx(alone.std, rel=1e-12)


def test_too_few_points_leave_the_texture_unestimated():
    z = np.random.default_rng(0).uniform(-0.5, 0.5, size=(10 + MIN_TEXTURE_DOF - 1, 3))
    out = cost_texture(z, _quadratic_cost(z) + 1.0 * np.arange(len(z)) % 2, np.zeros(3))
    assert not out.estimated and out.std == 0.0 and out.dof == MIN_TEXTURE_DOF - 1 and out.radius == TEXTURE_RADII[-1]


def test_the_smallest_box_with_enough_points_is_taken():
    """Points within ±0.1 carry white texture only; farther out the cost has a quartic shape no quadratic
    fits. The first box (±0.15) holds enough points, so the shape beyond does not pass for texture."""
    rng = np.random.default_rng(21)
    z = np.vstack([rng.uniform(-0.1, 0.1, size=(40, 3)), rng.uniform(-0.6, 0.6, size=(200, 3))])
    z = z[(np.max(np.abs(z), axis=1) <= 0.1) | (np.max(np.abs(z), axis=1) > 0.15)]
    c = _quadratic_cost(z) + 50 * np.sum(z**4, axis=1) + rng.normal(scale=0.2, size=len(z))
    local, wide = cost_texture(z, c, np.zeros(3)), cost_texture(z, c, np.zeros(3), radius=0.6)
    assert local.radius == TEXTURE_RADII[0] and abs(local.std / 0.2 - 1) < 0.3  # 30 dof: ±13 % is one std
    assert wide.std > 2 * local.std


def test_quadratic_design_spans_every_monomial_of_degree_two():
    d = np.array([[2.0, 3.0]])
    np.testing.assert_array_equal(quadratic_design(d), [[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]])


def test_the_texture_ellipsoid_is_where_the_smooth_cost_rises_by_sigma_tau():
    """On the 1σ ellipsoid of σ_τ·(JᵀJ)⁻¹ the cost Σr² of linear residuals rises by exactly σ_τ."""
    rng = np.random.default_rng(8)
    J = rng.normal(size=(25, 3))
    y = rng.normal(size=25)
    z_min = np.linalg.lstsq(J, y, rcond=None)[0]
    cost = lambda z: np.sum((J @ z - y) ** 2)  # noqa: E731
    sigma_tau = 0.41
    L = np.linalg.cholesky(texture_covariance(J, sigma_tau))
    for _ in range(5):
        u = rng.normal(size=3)
        delta = L @ (u / np.linalg.norm(u))
        assert cost(z_min + delta) - cost(z_min) == pytest.approx(sigma_tau, rel=1e-9)


def test_cost_log_records_every_row_once_and_resumes_from_its_state(tmp_path):
    f = lambda z: np.asarray(z) * 2.0  # noqa: E731  (residuals (C, 2) → cost 4·|z|²)
    fp = Fingerprint.of("test", options={"case": "texture"})
    log = CostLog(2, ResumeState(tmp_path / "s.json", fp), "points")
    logged = log.wrap(f)
    np.testing.assert_array_equal(logged(np.array([[1.0, 0.0], [0.0, 2.0]])), [[2.0, 0.0], [0.0, 4.0]])
    logged(np.array([[1.0, 0.0]]))  # simulated again (a resumed iteration): counted once
    z, c = CostLog(2, ResumeState(tmp_path / "s.json", fp), "points").points()
    np.testing.assert_array_equal(z, [[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_array_equal(c, [4.0, 16.0])
    assert CostLog(3, None, "points").points()[0].shape == (0, 3)


def _textured_descent(seed: int, texture: float):
    """A descent (the fits' :func:`fitting.fidelity.broyden_descent`) on 60 linear residuals with noise 0.3
    and a texture b·sin(80·c_jᵀz + φ_j) in each (a wavelength of about 0.1, the secants' step), with
    every point it simulates logged; returns |error| (2,), the Gauss–Newton std (2,) and the texture's (2,)."""
    from fitting._lm import central_differences, gauss_newton_covariance, secants
    from fitting.fidelity import broyden_descent

    rng = np.random.default_rng(seed)
    a, c = rng.normal(size=(60, 2)), rng.normal(size=(60, 2))
    phase, noise = rng.uniform(0, 2 * np.pi, 60), rng.normal(scale=0.3, size=60)
    truth = np.array([0.3, -0.2])
    log = CostLog(2, None, "points")
    res = log.wrap(lambda z: (np.atleast_2d(z) - truth) @ a.T + noise + texture * np.sin(80 * z @ c.T + phase))
    out = broyden_descent(res, lambda z: central_differences(res, z, np.full(2, 0.1)), truth + [0.6, -0.5],
                          iterations=30, refresh_every=3, cost_rtol=1e-3,
                          wider=lambda z: secants(res, z, np.full(2, 0.3)))
    gn = np.sqrt(np.diag(gauss_newton_covariance(out.jacobian, out.cost, 60)))
    tau = cost_texture(*log.points(), out.z)
    return np.abs(out.z - truth), gn, np.sqrt(np.diag(texture_covariance(out.jacobian, tau.std)))


def test_the_texture_term_restores_the_coverage_of_a_descent_stopped_in_a_textured_cost():
    """30 textured problems, 60 intervals: the Gauss–Newton ±2σ misses the truth far more often than 5 %,
    with the texture term it holds it as a 95 % interval should (≥ 54 of 60, two binomial stds below 57)."""
    runs = [_textured_descent(seed, 0.3) for seed in range(30)]
    gauss_newton = sum(int(np.sum(err <= 2 * gn)) for err, gn, _ in runs)
    with_texture = sum(int(np.sum(err <= 2 * np.hypot(gn, tau))) for err, gn, tau in runs)
    assert gauss_newton < 50 and with_texture >= 54
    smooth = [_textured_descent(seed, 0.0) for seed in range(5)]  # no texture: nothing added
    assert all(np.all(tau <= 0.1 * gn) for _, gn, tau in smooth)

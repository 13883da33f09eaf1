"""The time step by convergence, and the Welch statistics behind it and behind the fit's std."""

import jax
import numpy as np
import pytest
from scipy import signal
from scipy.optimize import least_squares

from fitting.fidelity import (
    broyden_descent,
    fine_start,
    fit_std,
    parameter_shift,
    remaining_step,
    run_clustered_covariance,
)
from fitting.friction import ModelSpec
from fitting.material_coupling import material_conditioning, material_shift_covariance
from jaxchain import FrictionParams, build_model, load_params, load_rig
from jaxchain.convergence import TOLERANCE, converged_time_step, record_statistics
from jaxchain.params import ParameterSet
from jaxchain.resume import Fingerprint, ResumeState
from jaxchain.spectra import bin_correlation_factor, hann, welch_effective_segments


def test_hann_constants_are_the_closed_forms():
    # Hann at 50 % overlap: adjacent segments correlate by (Σ w(n) w(n + N/2) / Σ w²)² = (1/6)²; bins by 4/9, 1/36
    assert welch_effective_segments(9, hann(512), 256) == pytest.approx(9 / (1 + 2 * (8 / 9) / 36))
    assert bin_correlation_factor(hann(512)) == pytest.approx(1 + 2 * (4 / 9 + 1 / 36))


def test_effective_segments_match_the_scatter_of_welch_estimates_of_white_noise():
    rng = np.random.default_rng(0)
    n, S = 128, 9
    x = rng.normal(size=(4000, n * (S + 1) // 2))
    _, p = signal.welch(x, nperseg=n, axis=-1)  # scipy: Hann, 50 % overlap
    rel_var = np.var(p[:, 10:50], axis=0).mean() / np.mean(p[:, 10:50]) ** 2
    assert 1 / rel_var == pytest.approx(welch_effective_segments(S, hann(n), n // 2), rel=0.05)
    adjacent = np.mean([np.corrcoef(p[:, k], p[:, k + 1])[0, 1] for k in range(10, 50)])
    # averaging S periodograms keeps the bins' correlation: ρ₁ = 4/9 for Hann
    assert adjacent == pytest.approx(4 / 9, abs=0.03)


def test_record_statistics_are_the_rms_and_the_band_rms():
    fs, rng = 500.0, np.random.default_rng(1)
    t = np.arange(int(12 * fs)) / fs
    x = np.stack([0.3 * np.sin(2 * np.pi * 40.0 * t) + rng.normal(scale=0.01, size=t.size),
                  0.5 * np.sin(2 * np.pi * 3.0 * t)], axis=1)
    stats, err = record_statistics(x, fs, 2.0)
    after = x[int(2 * fs):]
    np.testing.assert_allclose(stats[:, 0], np.sqrt(np.mean((after - after.mean(0)) ** 2, 0)), rtol=0.02)
    assert stats[0, 4] == pytest.approx(0.3 / np.sqrt(2), rel=0.03)  # the 40 Hz line is in 30–60 Hz
    assert stats[1, 1] == pytest.approx(0.5 / np.sqrt(2), rel=0.03)  # the 3 Hz line in 0.5–5 Hz
    assert np.all(err[:, 0] < 0.01 * stats[:, 0])  # a steady sine: segments agree


def test_stick_slip_step_converges_on_halving():
    rig = load_rig()
    base = load_params()
    pset = ParameterSet(base.material, {"B": FrictionParams(0.26, -0.2, 1e-4)}, base.drive)
    runs = [pset.for_run(v, m, "B", 12) for v, m in ((0.08, 50.0), (0.15, 10.0), (0.22, 50.0))]
    p = jax.tree_util.tree_map(lambda *x: np.array([float(np.asarray(a)) for a in x]), *runs)  # leaves (3,)
    c = converged_time_step(build_model(rig, 10), p, duration_s=8.0, run_in_s=3.0, max_halvings=3)
    assert c.converged
    i = c.steps_s.index(c.dt_s)
    a, b, ea, eb = c.statistics[i], c.statistics[i + 1], c.errors[i], c.errors[i + 1]
    beyond = np.abs(a - b) > 2 * np.hypot(ea, eb)
    assert np.all(np.abs(a - b)[beyond] < TOLERANCE * b[beyond])  # at the chosen step: < 5 % beyond the noise
    if i > 0:  # a coarser step was refused: its halving moved a statistic by more, beyond the noise
        a0, b0 = c.statistics[0], c.statistics[1]
        moved = (np.abs(a0 - b0) > 2 * np.hypot(c.errors[0], c.errors[1])) & (np.abs(a0 - b0) >= TOLERANCE * b0)
        assert moved.any()
    assert c.stability_dt_s == c.steps_s[0] and "dt = " in c.reason


def test_broyden_descent_reaches_the_least_squares_optimum_of_a_linear_problem():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(40, 3))
    y = A @ np.array([1.0, -2.0, 0.5]) + rng.normal(scale=0.1, size=40)
    res = lambda z: (z @ A.T - y[None])  # noqa: E731  (1, 3) → (1, 40)
    jac = lambda z: A[None] * (1 + 0.1 * rng.normal(size=A.shape))[None]  # noqa: E731  a 10 % wrong first Jacobian
    out = broyden_descent(res, jac, np.zeros(3), iterations=30)
    best = np.linalg.lstsq(A, y, rcond=None)[0]
    optimum = np.sum((A @ best - y) ** 2)
    assert out.cost == pytest.approx(np.sum(res(out.z[None]) ** 2))
    assert out.cost < optimum * 1.001 and np.sum(y**2) > 100 * optimum  # reached it, and there was a way to go
    np.testing.assert_allclose(out.z, best, atol=0.02)


def test_run_clustered_std_against_the_sandwich_and_for_misfit_shared_by_a_run():
    """The clustered sandwich against its textbook sum over runs; a misfit shared by all bins of a run
    (a run-level offset along J) widens the std beyond Gauss–Newton's, independent noise does not."""
    rng = np.random.default_rng(5)
    runs, bins, k = 8, 50, 2
    J = rng.normal(size=(runs * bins, k))
    r = rng.normal(scale=0.5, size=runs * bins)
    bread = np.linalg.inv(J.T @ J)
    meat = sum(np.outer(J[b * bins:(b + 1) * bins].T @ r[b * bins:(b + 1) * bins],
                        J[b * bins:(b + 1) * bins].T @ r[b * bins:(b + 1) * bins]) for b in range(runs))
    np.testing.assert_allclose(run_clustered_covariance(J, r, runs, bins), bread @ meat @ bread * runs / (runs - k),
                               rtol=1e-9)
    assert not run_clustered_covariance(J, r, k, runs * bins // k).any()  # no more runs than unknowns: none
    std_iid, _, parts = fit_std(J, r, runs * bins, 1.0, runs=runs, bins_per_run=bins)
    np.testing.assert_allclose(std_iid, np.maximum(parts["gauss_newton_std"], parts["run_clustered_std"]))
    # each run's residuals shifted along its own J direction: the runs disagree about θ by ±0.3
    shared = r + np.concatenate([J[b * bins:(b + 1) * bins] @ rng.normal(scale=0.3, size=k) for b in range(runs)])
    std_shared, _, parts = fit_std(J, shared, runs * bins, 1.0, runs=runs, bins_per_run=bins)
    assert np.all(parts["run_clustered_std"] > 2 * parts["gauss_newton_std"])
    np.testing.assert_allclose(std_shared, parts["run_clustered_std"])


def test_std_parts_against_the_textbook_formulas():
    rng = np.random.default_rng(3)
    J, r = rng.normal(size=(200, 2)), rng.normal(scale=0.5, size=200)
    std, cov, parts = fit_std(J, r, 200, 2.0)
    s2 = r @ r / (100 - 2)  # n_eff = 200 bins / factor 2
    np.testing.assert_allclose(cov, s2 * np.linalg.inv(J.T @ J), rtol=1e-6)
    r2 = r + J @ np.array([0.1, -0.2])  # a finer model whose residuals differ along J
    shift = parameter_shift(J, r, r2)
    np.testing.assert_allclose(shift, [-0.1, 0.2], atol=1e-9)
    std2, _, _ = fit_std(J, r, 200, 2.0, shift)
    np.testing.assert_allclose(std2, np.sqrt(std**2 + shift**2))


def test_material_shift_covariance_is_the_two_step_estimates_closed_form():
    """A linear model r(θ, m) = Aθ + Bm − y fitted for θ with m held at m̂: θ̂(m) = A⁺(y − Bm), so the
    uncertainty σ of m passes on A⁺B diag(σ²) BᵀA⁺ᵀ (Murphy & Topel 1985) — from residuals alone. A
    prior's rows (in J and r, not in the perturbed rows) do not move."""
    rng = np.random.default_rng(11)
    A, B, y = rng.normal(size=(120, 3)), rng.normal(size=(120, 2)), rng.normal(size=120)
    m_hat, sigma = rng.normal(size=2), np.array([0.3, 0.05])
    theta = np.linalg.lstsq(A, y - B @ m_hat, rcond=None)[0]
    r = A @ theta + B @ m_hat - y
    perturbed = np.stack([A @ theta + B @ (m_hat + s) - y for s in np.diag(sigma)])
    prior = 0.7 * np.eye(3)
    J, r_all = np.vstack([A, prior]), np.concatenate([r, np.zeros(3)])
    cov, shifts = material_shift_covariance(np.vstack([A, np.zeros((3, 3))]), r_all, perturbed)
    Ap = np.linalg.pinv(A)
    np.testing.assert_allclose(cov, Ap @ B @ np.diag(sigma**2) @ B.T @ Ap.T, rtol=1e-9)
    for j, s in enumerate(np.diag(sigma)):  # each shift is the refit's move with m_j moved by σ_j
        np.testing.assert_allclose(shifts[j], np.linalg.lstsq(A, y - B @ (m_hat + s), rcond=None)[0] - theta,
                                   atol=1e-12)
    cov_p, _ = material_shift_covariance(J, r_all, perturbed)  # with the prior in the fit: a smaller move
    assert np.all(np.diag(cov_p) < np.diag(cov))
    std, _, parts = fit_std(A, r, 120, 1.0, conditioning=cov)
    np.testing.assert_allclose(std, np.sqrt(parts["gauss_newton_std"] ** 2 + np.diag(cov)))


def test_central_differences_are_exact_on_a_quadratic_and_hold_zero_steps():
    """Central differences of a quadratic are its derivative exactly, whatever the step; every point in one call."""
    from fitting._lm import central_differences

    a = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 4.0]])  # f_r(x) = Σ_j a_rj x_j² + x_0 x_1
    calls = []

    def f(x):
        calls.append(len(x))
        return (x**2) @ a.T + (x[:, 0] * x[:, 1])[:, None]

    x = np.array([[0.2, -1.0, 3.0], [1.5, 0.4, -0.7]])
    at, jac = central_differences(f, x, np.array([0.3, 0.01, 0.0]), centre=True)
    exact = 2 * a[None] * x[:, None, :] + np.stack([x[:, 1], x[:, 0], 0 * x[:, 0]], axis=1)[:, None, :]
    exact[:, :, 2] = 0.0  # held
    np.testing.assert_allclose(jac, exact, atol=1e-12)
    np.testing.assert_allclose(at, f(x))
    assert calls[0] == 2 + 2 * 2 * 2  # the centres and ±step in the two moved entries, in one call


def test_a_stick_slip_fits_std_holds_the_shift_its_fine_models_last_step_halving_would_cause(monkeypatch):
    """The stick–slip fine stage (a coarse grid corrected by the fine model's offset) adds the shift that
    the fine statistics' change on the step check's last halving would cause.  With statistics linear in
    (μ0, G), a least-squares refit of the linear model to the target moved by that change is the reference."""
    import types

    import fitting.friction
    from fitting import fidelity

    rng = np.random.default_rng(11)
    S, o, change = rng.normal(size=(12, 2)), rng.normal(size=12), rng.normal(size=12)
    coarse_m, fine_m = types.SimpleNamespace(segment_links=4), types.SimpleNamespace(segment_links=1)

    class Linear:  # B = 4 runs × 3 bands; the fine model's statistics are the coarse ones + o
        def __init__(self, model, data, spec, theta_range, dt_s=1.0, float64=False):
            self.model, self.data, self.spec, self.dt_s = model, data, spec, dt_s
            self.bias = o if model is fine_m else 0.0

        def psd(self, theta):
            return np.asarray(theta, float)[:, :2] @ S.T + self.bias

        spectra = psd

        def statistics_db(self, psd):
            return np.asarray(psd).reshape(*np.shape(psd)[:-1], 4, 3)

    truth = np.array([0.26, -0.2, 1e-4])
    data = types.SimpleNamespace(rail="B", runs=(), psd=truth[:2] @ S.T + o)  # the fine model at its step
    monkeypatch.setattr(fitting.friction, "RailSimulator", Linear)
    monkeypatch.setattr(fidelity, "converged_step",
                        lambda *a, **k: {"dt_s": 0.5, "last_halving_dB": change.reshape(4, 3).tolist()})
    coarse = Linear(coarse_m, data, types.SimpleNamespace(names=fitting.friction.FRICTION_NAMES), None)
    out = fidelity.fine_stick_slip_fit(coarse, fine_m, data, truth + [0.004, -0.01, 0.0], np.zeros(3), None,
                                       points=5, rounds=2, compare=False, state=None, progress=False)
    shift = np.array([out.info["std_parts"]["finer_step_shift"][n] for n in fitting.friction.FRICTION_NAMES])
    reference = np.linalg.lstsq(S, -change, rcond=None)[0]  # the fine statistics up by Δ: the target down by Δ
    np.testing.assert_allclose(shift[:2], reference, rtol=1e-3)
    assert shift[2] == 0.0 and np.all(out.std[:2] >= np.abs(reference) * (1 - 1e-3))


def test_band_level_change_of_a_step_halving_is_the_ratio_of_band_powers_with_the_sensor_floor():
    """A band RMS that doubles on halving, over a floor equal to its coarse mean PSD: the levels go
    from 10·log10(2a²/w) to 10·log10(5a²/w), a change of 10·log10(5/2) dB; the RMS column is ignored."""
    from fitting.fidelity import band_level_change_db
    from jaxchain.convergence import STAT_BANDS

    width = np.array([hi - lo for lo, hi in STAT_BANDS])
    a = np.array([[0.1, 0.2, 0.3, 0.05, 0.02], [0.4, 0.1, 0.7, 0.3, 0.01]])  # (B = 2, bands), m/s²
    coarse = np.concatenate([np.ones((2, 1)), a], axis=1)  # (B, 1 + bands)
    finer = np.concatenate([np.full((2, 1), 9.0), 2 * a], axis=1)
    noise = (a**2 / width)[:, 2]  # one floor per run: band 2's coarse mean PSD
    out = band_level_change_db(np.stack([np.zeros_like(coarse), coarse, finer]), noise)
    floor = noise[:, None] * width / a**2  # the floor in units of each band's coarse mean PSD
    np.testing.assert_allclose(out, 10 * np.log10((4 + floor) / (1 + floor)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[:, 2], 10 * np.log10(5 / 2), rtol=1e-12)


def test_broyden_descent_with_fresh_jacobians_reaches_a_nonlinear_optimum_and_stops_on_negligible_steps():
    rng = np.random.default_rng(6)
    t = np.linspace(0, 1, 50)
    truth = np.array([1.0, -2.0])
    y = np.exp(truth[0] + truth[1] * t) + rng.normal(scale=0.01, size=t.size)
    res = lambda z: np.exp(z[:, :1] + z[:, 1:] * t[None]) - y[None]  # noqa: E731
    jac = lambda z: np.stack([np.exp(z[:, :1] + z[:, 1:] * t[None]),  # noqa: E731
                              t[None] * np.exp(z[:, :1] + z[:, 1:] * t[None])], axis=-1)
    best = least_squares(lambda z: res(z[None])[0], np.zeros(2), xtol=1e-14, ftol=1e-14).x  # independent reference
    std = lambda J, r: fit_std(J, r, t.size, 1.0)[0]  # noqa: E731
    out = broyden_descent(res, jac, np.zeros(2), iterations=60, refresh_every=2, std=std, std_fraction=0.1)
    assert out.jacobians > 1 and out.iterations < 60  # it refreshed, and stopped before the ceiling
    np.testing.assert_allclose(out.jacobian, jac(out.z[None])[0])  # the end point's Jacobian is a true one
    np.testing.assert_array_less(np.abs(out.z - best), 0.1 * std(out.jacobian, out.residuals) + 1e-6)
    assert np.abs(remaining_step(out.jacobian, out.residuals)).max() < 0.1 * std(out.jacobian, out.residuals).min()


def test_secants_best_points_are_the_lowest_perturbed_points_and_skip_non_finite_ones():
    from fitting._lm import secants

    def f(x):  # (N, 2) → (N, 2); not finite where x_0 > 1
        r = np.stack([x[:, 0] - 0.7, 2 * x[:, 1] + 0.1], axis=1)
        return np.where(x[:, :1] > 1.0, np.nan, r)

    x = np.array([[0.5, 0.0], [0.9, 0.0]])
    out = secants(f, x, np.array([0.2, 0.3]))
    assert out.points.shape == (2, 4, 2) and out.residuals.shape == (2, 4, 2)
    np.testing.assert_allclose(out.residuals, f(out.points.reshape(-1, 2)).reshape(2, 4, 2))
    point, r, cost = out.best_points()
    for c in range(2):  # by brute force over the four points ±0.2, ±0.3 of each centre
        costs = [np.sum(f(p[None]) ** 2) for p in out.points[c]]
        costs = [v if np.isfinite(v) else np.inf for v in costs]
        np.testing.assert_allclose(point[c], out.points[c][int(np.argmin(costs))])
        assert cost[c] == pytest.approx(min(costs)) and np.all(np.isfinite(r[c]))
    np.testing.assert_allclose(point[0], [0.7, 0.0])  # x_0 + 0.2 lands on the zero of the first residual


@pytest.mark.parametrize("period", [0.15, 0.25, 0.3])
def test_broyden_descent_with_secant_points_ends_at_the_lowest_point_it_simulated(period):
    """On a rippled cost a secant point can be lower than where the damped steps lead; with
    :class:`fitting._lm.Secants` the descent never ends above a point it has simulated (without them
    it can: the last case's plain descent ends above one of its own secant points)."""
    from fitting._lm import central_differences, secants

    seen = []

    def res(z):  # (N, 2) → (N, 4): a quadratic bowl at (3, −1) with a ripple of ``period`` on it
        r = np.concatenate([z - np.array([3.0, -1.0]), np.sin(2 * np.pi * z / period)], axis=1)
        seen.extend(np.sum(r**2, axis=1))
        return r

    step = np.full(2, 0.3)
    z0 = np.zeros(2) if period == 0.3 else np.full(2, 0.5)
    out = broyden_descent(res, lambda z: secants(res, z, step), z0, iterations=60, refresh_every=3)
    assert out.iterations < 60 and out.cost == pytest.approx(min(seen), rel=1e-12)
    assert out.cost == pytest.approx(np.sum(res(out.z[None]) ** 2))
    if period == 0.3:
        seen.clear()
        plain = broyden_descent(res, lambda z: central_differences(res, z, step), z0, iterations=60, refresh_every=3)
        assert plain.cost > 2 * min(seen)


@pytest.mark.parametrize("phase", [0.5, 1.0, 2.0])
def test_broyden_descent_compares_a_secant_point_by_its_own_cost_alone(phase):
    """The fine simulator rounds differently with the batch, and the record's sensitivity turns that into
    a cost difference (rig-example, rail A: a point cost 16.970 alone, 16.950 among nine); here the ripple
    of a point evaluated in a batch has another phase.  Trial points are evaluated alone, secant points
    together, so a move to a secant point is decided by its cost alone: the descent's cost is always the
    cost of its point alone, and it ends no higher than where it started."""
    from fitting._lm import secants

    def res(z):  # (N, 2) → (N, 4): a bowl at (3, −1) with a ripple whose phase depends on the batch
        shift = 0.0 if len(z) == 1 else phase
        return np.concatenate([z - np.array([3.0, -1.0]), 0.5 * np.sin(2 * np.pi * z / 0.3 + shift)], axis=1)

    alone = lambda z: float(np.sum(res(z[None]) ** 2))  # noqa: E731
    z0 = np.zeros(2)
    out = broyden_descent(res, lambda z: secants(res, z, np.full(2, 0.3)), z0, iterations=60, refresh_every=3)
    assert out.cost == pytest.approx(alone(out.z), rel=1e-12)
    assert out.cost <= alone(z0)


def test_broyden_descent_widens_its_secants_when_its_steps_are_refused():
    """A Jacobian whose slopes are wrong (here: of the wrong sign, as texture can make narrow secants)
    gives steps that are refused however damped; after WIDEN_AFTER_REFUSALS of them the descent goes on
    with the wider secants and reaches the least-squares optimum, which it does not without them."""
    from fitting._lm import secants
    from fitting.fidelity import WIDEN_AFTER_REFUSALS

    rng = np.random.default_rng(7)
    A = rng.normal(size=(30, 3))
    y = A @ np.array([1.0, -0.5, 2.0]) + rng.normal(scale=0.05, size=30)
    res = lambda z: z @ A.T - y[None]  # noqa: E731
    wrong = lambda z: -A[None]  # noqa: E731
    best = np.linalg.lstsq(A, y, rcond=None)[0]
    stuck = broyden_descent(res, wrong, np.zeros(3), iterations=12, refresh_every=1)  # J renewed after each step
    assert stuck.cost == pytest.approx(np.sum(y**2)) and not stuck.widened  # every step refused
    out = broyden_descent(res, wrong, np.zeros(3), iterations=12, refresh_every=1,
                          wider=lambda z: secants(res, z, np.full(3, 0.3)))
    np.testing.assert_allclose(out.z, best, atol=1e-6)
    np.testing.assert_allclose(out.jacobian, A, atol=1e-9)  # the end point's Jacobian is the wide one
    assert out.widened and out.jacobians >= 2 and out.iterations > WIDEN_AFTER_REFUSALS  # narrow, then wide


@pytest.mark.parametrize("refresh", [0, 2])
def test_broyden_descent_resumes_where_it_was_interrupted(tmp_path, refresh):
    rng = np.random.default_rng(5)
    A = rng.normal(size=(30, 3))
    y = A @ np.array([0.5, 1.0, -1.0]) + rng.normal(scale=0.1, size=30)
    J0 = A * (1 + 0.1 * rng.normal(size=A.shape))
    calls = {"n": 0}

    def res(z, fail_at=None):
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise KeyboardInterrupt
        return z @ A.T - y[None]

    jac = lambda z: J0[None]  # noqa: E731
    kw = {"refresh_every": refresh}
    whole = broyden_descent(res, jac, np.zeros(3), iterations=8, **kw)
    fp = Fingerprint.of("test", options={"case": 5})
    assert whole.iterations >= 3
    stop = calls["n"] + 3  # the start and two iterations, then an interruption
    with pytest.raises(KeyboardInterrupt):
        broyden_descent(lambda z: res(z, fail_at=stop), jac, np.zeros(3), iterations=8,
                        state=ResumeState(tmp_path / "s.json", fp), **kw)
    saved = ResumeState(tmp_path / "s.json", fp).get("fine")
    assert 0 < saved["iteration"] < 8  # it stopped half-way, with its iterations saved
    resumed = broyden_descent(res, jac, np.zeros(3), iterations=8, state=ResumeState(tmp_path / "s.json", fp), **kw)
    np.testing.assert_allclose(resumed.z, whole.z, rtol=1e-12)
    assert resumed.iterations == whole.iterations and resumed.jacobians == whole.jacobians


def test_fine_start_takes_the_lowest_fine_cost_and_resumes_without_simulating(tmp_path):
    cands = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0]])
    target = np.array([2.9, -1.2])
    calls = []

    def res(z):
        calls.append(len(z))
        return z - target[None]

    fp = Fingerprint.of("test", options={"case": 7})
    chosen = fine_start(res, cands, ResumeState(tmp_path / "s.json", fp))
    assert chosen["best"] == 2 and calls == [3]  # one batched evaluation of all candidates
    np.testing.assert_allclose(chosen["costs"], np.sum((cands - target) ** 2, axis=1))
    again = fine_start(res, cands, ResumeState(tmp_path / "s.json", fp))
    assert again == chosen and calls == [3]  # resumed from the saved state


def test_lm_host_compares_a_trial_with_its_start_simulated_in_the_same_batch_shape():
    """The coarse Levenberg–Marquardt scores all starts in one batch, then its descents and their trials
    in smaller ones; a simulator that rounds differently with the batch gives a start another cost there
    (here: lower by a constant in the start grid's batch).  Each trial is judged against the current point
    simulated in the trial's batch shape, so the descent still reaches the bowl's minimum, which it does
    not if the start grid's cost is the one to beat."""
    from fitting._lm import lm_host

    target = np.array([3.0, -1.0])

    def res(z):  # (N, 2) → (N, 3): a bowl at ``target``; alone or in pairs a point costs 25 more
        extra = np.full((len(z), 1), 0.0 if len(z) > 2 else 5.0)
        return np.concatenate([z - target, extra], axis=1)

    jac = lambda z: np.broadcast_to(np.vstack([np.eye(2), np.zeros((1, 2))]), (len(z), 3, 2))  # noqa: E731
    starts = np.array([[0.0, 0.0], [10.0, 10.0], [-8.0, 7.0]])
    out = lm_host(res, jac, starts, iterations=20)
    np.testing.assert_allclose(out.theta, target, atol=1e-3)
    assert out.cost == pytest.approx(np.sum(res(out.theta[None]) ** 2), rel=1e-9)


def test_a_resumed_material_conditioning_keeps_each_value_with_its_field(tmp_path):
    """A close loop resumed reads its material stds back from a state written with sorted keys, in another
    order than the first run's; the saved conditioning's fields keep theirs, and each value and std stays
    with its own field (it once paired p4 with p1's value and stopped on an unstable step)."""
    base = load_params()
    spec = ModelSpec(base.material, base.drive)
    first = {"p4_per_m": 0.5, "p1_N_per_m": 900.0, "p3_Ns_per_m": 1800.0}
    fp = Fingerprint.of("test", options={"case": "conditioning order"})
    saved = {"fields": list(first), "shifts": np.zeros((3, 3)).tolist(), "columns": np.zeros((4, 3)).tolist()}
    state = ResumeState(tmp_path / "s.json", fp)
    state["material_conditioning"] = saved
    resumed = dict(sorted(first.items()))  # p1, p3, p4
    coupling = material_conditioning(None, None, spec, np.zeros((1, 3)), 1e-4, np.zeros(3), resumed,
                                     np.zeros((4, 3)), np.zeros(4), ResumeState(tmp_path / "s.json", fp))
    assert coupling.fields == tuple(first)
    for f, value, sd in zip(coupling.fields, coupling.values, coupling.std):
        assert value == getattr(base.material, f) and sd == first[f]

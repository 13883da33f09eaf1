"""The tensile-test model, the virtual testing machine and the p1–p5 fit."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from fitting import HysteresisFit, fit_hysteresis, load_hysteresis, virtual_tensile_test
from fitting.hysteresis import PARAMETERS, HysteresisProblem, _residuals
from fitting.hysteresis_data import HysteresisData
from fitting.tensile import drive_displacement, sample_force
from jaxchain.cli import main
from jaxchain.params import ZenerParams, load_params
from jaxchain.rig import DEFAULT_RIG_PATH

TRUTH = ZenerParams.from_paper_units(900.0, 3000.0, 700.0, 2.0, 1.0)  # not rig-baseline's values
FORCE_NOISE_N = 1.0
DISPLACEMENT_NOISE_M = 2e-6  # as in the example data
QUICK = dict(adam_steps=30, lm_steps=12)  # fewer iterations than the CLI's, enough for these tests


def _paper(mat: ZenerParams) -> dict[str, float]:
    return dict(zip(PARAMETERS, (float(v) for v in mat.to_paper_units().values())))


def _assert_recovered(fitted: dict[str, dict], truth: ZenerParams) -> None:
    """Every parameter within 3 % or within two of its standard deviations."""
    for name, true in _paper(truth).items():
        value, std = fitted[name]["value"], fitted[name]["std"]
        assert abs(value - true) <= max(0.03 * true, 2.0 * std), (name, value, std, true)


# ------------------------------------------------------------------ tensile model


def test_standard_linear_solid_closed_form_at_coarse_samples():
    # p4 = p5 = 0: F = k1·q + k2·∫ e^{−(t−s)/τ} q̇(s) ds, per element q = D/n_s; load at v, unload at −v.
    k1, k2, d2, links, v, t1 = 1.2e6, 2.5e6, 1.0e6, 3, 2e-4, 1.5  # τ = 0.4 s
    sls = ZenerParams(k1, k2, d2, 0.0, 0.0)
    time = np.linspace(0.0, 2.5, 21)  # 0.125 s samples, a third of τ; the reversal at t1 is a sample
    q = np.where(time <= t1, v * time, v * (2 * t1 - time)) / links
    tau = d2 / k2
    maxwell_t1 = k2 * v / links * tau * (1 - np.exp(-t1 / tau))
    after = np.clip(time - t1, 0.0, None)
    maxwell = np.where(
        time <= t1,
        k2 * v / links * tau * (1 - np.exp(-time / tau)),
        maxwell_t1 * np.exp(-after / tau) - k2 * v / links * tau * (1 - np.exp(-after / tau)),
    )
    force = sample_force(sls, time, q * links, links)
    np.testing.assert_allclose(force, k1 * q + maxwell, rtol=1e-10, atol=1e-9)


def test_force_dependent_law_converges_at_second_order():
    time = np.linspace(0.0, 0.3, 31)
    disp = 4e-3 * np.minimum(time, 0.4 - time)  # 4 mm/s up for 0.2 s, then down
    fine = np.linspace(0.0, 0.3, 30 * 64 + 1)
    reference = sample_force(TRUTH, fine, np.interp(fine, time, disp), 3)[::64]
    errors = []
    for refine in (1, 2, 4):
        t = np.linspace(0.0, 0.3, 30 * refine + 1)
        errors.append(np.abs(sample_force(TRUTH, t, np.interp(t, time, disp), 3)[::refine] - reference).max())
    assert reference.max() > 500.0
    assert errors[0] / errors[1] > 3.5 and errors[1] / errors[2] > 3.5, errors


def test_virtual_machine_reverses_at_the_force_limits():
    rate, f_min, f_max, cycles, dt = 0.5e-3, 20.0, 500.0, 3, 2e-3
    test = virtual_tensile_test(TRUTH, 3, rate, f_min, f_max, dt, cycles=cycles, ticks_per_sample=1)
    speed = np.diff(test.displacement_m) / dt
    np.testing.assert_allclose(np.abs(speed), rate, rtol=1e-9)  # constant crosshead rate throughout
    turns = np.flatnonzero(np.sign(speed[1:]) != np.sign(speed[:-1])) + 1  # the samples it turned at
    assert turns.size == 2 * cycles - 1  # the last reversal, at f_min, ends the test
    peaks, valleys = test.force_N[turns[0::2]], test.force_N[turns[1::2]]
    stiffest = (TRUTH.p1_N_per_m + TRUTH.p4_per_m * f_max + TRUTH.p2_N_per_m) / 3  # sample tangent at f_max
    increment = stiffest * rate * dt  # the most the force moves in one sample
    assert np.all(peaks >= f_max) and np.all(peaks < f_max + increment)
    assert np.all(valleys <= f_min) and np.all(valleys > f_min - increment)
    assert f_min - increment < test.force_N[-1] <= f_min
    assert test.displacement_m[0] == 0.0 and test.force_N[0] == 0.0


def test_ramp_smoothing_restores_the_crosshead_motion():
    clean = virtual_tensile_test(TRUTH, 3, 5e-3, 20.0, 1000.0, 5e-4, cycles=2)
    noisy = virtual_tensile_test(TRUTH, 3, 5e-3, 20.0, 1000.0, 5e-4, cycles=2,
                                 displacement_noise_m=DISPLACEMENT_NOISE_M, seed=3)
    errors = {
        method: np.sqrt(np.mean((drive_displacement(noisy, method) - clean.displacement_m) ** 2))
        for method in ("ramps", "savgol", "none")
    }
    assert errors["none"] == pytest.approx(DISPLACEMENT_NOISE_M, rel=0.15)
    assert errors["ramps"] < 0.2 * DISPLACEMENT_NOISE_M
    assert errors["ramps"] < errors["savgol"] < errors["none"]


# ------------------------------------------------------------------ fit


@pytest.fixture(scope="module")
def small_problem() -> HysteresisProblem:
    tests = tuple(
        virtual_tensile_test(TRUTH, 3, rate, 20.0, f_max, dt, cycles=1, force_noise_N=FORCE_NOISE_N,
                             displacement_noise_m=DISPLACEMENT_NOISE_M, seed=k, test_id=f"t{k}")
        for k, (rate, f_max, dt) in enumerate([(5e-4, 600.0, 0.01), (5e-3, 300.0, 4e-4)])
    )
    return HysteresisProblem.build(HysteresisData(tests, sample_links=3))


def test_loss_gradient_matches_finite_differences(small_problem):
    problem = small_problem
    theta = problem.theta(TRUTH) + np.array([0.2, -0.15, 0.3, -0.25, 0.1])  # away from the optimum
    arrays = problem.arrays()

    def loss(th):
        r = _residuals(th, *arrays)
        return jnp.sum(r * r) / problem.n_samples

    with jax.enable_x64(True):
        reverse = np.asarray(jax.grad(loss)(jnp.asarray(theta)))
    r, jac = problem.residuals_and_jacobian(theta)
    forward = 2.0 * jac.T @ r / problem.n_samples
    h = 1e-5
    central = np.array([
        (problem.loss(theta + h * e) - problem.loss(theta - h * e)) / (2 * h) for e in np.eye(5)
    ])
    assert np.all(np.abs(central) > 1e-3)  # a real slope in every direction
    np.testing.assert_allclose(reverse, central, rtol=1e-6)
    np.testing.assert_allclose(forward, central, rtol=1e-6)


def _write_dataset(root, tests) -> None:
    root.mkdir()
    (root / "dataset.toml").write_text(DEFAULT_RIG_PATH.read_text(encoding="utf-8"), encoding="utf-8")
    frames = [
        pd.DataFrame({
            "test_id": t.test_id, "rate_mm_s": t.rate_m_per_s * 1e3, "f_min_N": t.f_min_N, "f_max_N": t.f_max_N,
            "time_s": t.time_s, "displacement_mm": t.displacement_m * 1e3, "force_N": t.force_N,
        })
        for t in tests
    ]
    pd.concat(frames).to_csv(root / "hysteresis.csv", index=False, float_format="%.9g")


def test_cli_recovers_synthetic_parameters(tmp_path):
    specs = [(5e-5, 1000.0, 0.05), (5e-4, 500.0, 4e-3), (5e-3, 1000.0, 4e-4), (5e-3, 200.0, 1e-4)]
    tests = [
        virtual_tensile_test(TRUTH, 3, rate, 20.0, f_max, dt, cycles=2, force_noise_N=FORCE_NOISE_N,
                             displacement_noise_m=DISPLACEMENT_NOISE_M, seed=10 + k)
        for k, (rate, f_max, dt) in enumerate(specs)
    ]
    _write_dataset(tmp_path / "synthetic", tests)
    out = tmp_path / "out"
    assert main(["fit-hysteresis", str(tmp_path / "synthetic"), "--out", str(out), "--starts", "4"]) == 0
    result = json.loads((out / "hysteresis_fit.json").read_text(encoding="utf-8"))
    assert result["model"] == "zener_m"
    assert [result["params"][p]["unit"] for p in PARAMETERS] == ["N/mm", "N/mm", "N·s/mm", "1/mm", "s/mm"]
    _assert_recovered(result["params"], TRUTH)
    assert result["rmse_N"] == pytest.approx(FORCE_NOISE_N, rel=0.10)
    assert set(result["per_test_rmse_N"]) == {t.test_id for t in tests}
    corr = np.array(result["correlations"]["matrix"])
    np.testing.assert_allclose(corr, corr.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(corr), 1.0, atol=1e-12)
    assert (out / "hysteresis_fit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == ["hysteresis_fit.json", "hysteresis_fit.png"]


def test_rig_baseline_fit_reaches_the_noise_level(shared_data):
    data = load_hysteresis(shared_data / "rig-baseline")
    fit = fit_hysteresis(data, starts=4, **QUICK)
    assert isinstance(fit, HysteresisFit)
    # the force noise, estimated from the data alone (second differences; the signal's curvature is negligible)
    noise = np.sqrt(np.mean([np.var(np.diff(t.force_N, 2)) / 6.0 for t in data.tests]))
    assert fit.rmse_N == pytest.approx(noise, rel=0.05)
    assert max(fit.per_test_rmse_N.values()) < 1.1 * noise
    _assert_recovered(fit.paper_units(), load_params(shared_data / "rig-baseline" / "truth.toml").material)
    fig = fit.figure()
    assert len(fig.axes) == 2 * len(data.tests)  # a loop and its residual per test

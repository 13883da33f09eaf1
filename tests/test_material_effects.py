"""Material effects in the tensile model and their diagnosis from hysteresis tests (issue 6, material half).

Synthetic tests from the virtual testing machine with an effect switched on
that the diagnosis is not told about; force noise 1 N and displacement noise
2 µm as in the example data; six tests of two cycles each, so that the
file stays short, made by the virtual machine at 16 steps per recorded sample
(the fits step once per sample), the second arm's k3 and τ3 drawn by a seeded
RNG away from the fits' starts.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting import virtual_tensile_test
from fitting.hysteresis_data import HysteresisData
from fitting.material import diagnose_material
from fitting.tensile import element_strain, force_history, sample_force
from jaxchain.effects import MATERIAL_EFFECTS
from jaxchain.material import zener_step
from jaxchain.params import EffectParams, ZenerParams
from jaxchain.resume import StaleStateError

TRUTH = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)
# rate m/s, f_max N, interval s: three rates × two force levels, so that every fold of the held-out judgement
# (fitting.material.holdout: a Latin square) keeps every rate and level in its training tests
LAYOUT = tuple((rate, f_max, dt) for rate, dt in ((0.05e-3, 0.05), (0.5e-3, 0.005), (5e-3, 5e-4))
               for f_max in (400.0, 1000.0))
_RNG = np.random.default_rng(20261215)
_K3 = _RNG.uniform(0.58, 0.8) * TRUTH.p1_N_per_m  # away from the start k3 = p1/2 …
_TAU3 = 10.0 ** _RNG.uniform(1.15, 1.85)  # … and from the starts τ3 = 10 s, 100 s (one per decade)
MAXWELL2 = EffectParams(maxwell2_k_N_per_m=_K3, maxwell2_d_Ns_per_m=_K3 * _TAU3)
STIFFENING = EffectParams(stiffening_p6_N_per_m2=1.0e9)  # 1000 N/mm²: k1 +40 % at 1000 N
NOISE_N = 1.0


def _dataset(effects=(), effect_params=None) -> HysteresisData:
    """Six tests of two cycles from the virtual machine, which steps the law 16 times per recorded sample (the fits
    step once per sample: the data come from a finer integration than the model that analyses them)."""
    tests = tuple(
        virtual_tensile_test(TRUTH, 3, rate, 20.0, f_max, dt, cycles=2, force_noise_N=NOISE_N,
                             displacement_noise_m=2e-6, seed=k, effects=effects, effect_params=effect_params,
                             ticks_per_sample=16)
        for k, (rate, f_max, dt) in enumerate(LAYOUT)
    )
    return HysteresisData(tests, 3)


def _old_force_history(mat, dt_s, strain_m):
    """The tensile model as it was before effects existed (force_step's step doubling, scanned)."""

    def step(carry, x):
        force, old = carry
        dt, new = x
        full = zener_step(force, old, new, dt, mat)
        mid = 0.5 * (old + new)
        half = zener_step(zener_step(force, old, mid, 0.5 * dt, mat), mid, new, 0.5 * dt, mat)
        force = 2.0 * half - full
        return (force, new), force

    force0 = jnp.zeros(strain_m.shape[:-1], strain_m.dtype)
    _, forces = jax.lax.scan(step, (force0, strain_m[..., 0]), (jnp.moveaxis(dt_s, -1, 0),
                                                                 jnp.moveaxis(strain_m[..., 1:], -1, 0)))
    return jnp.concatenate([force0[..., None], jnp.moveaxis(forces, 0, -1)], axis=-1)


# ------------------------------------------------------------------ the tensile model with effects


def test_effects_off_equals_the_base_model_exactly():
    time = np.linspace(0.0, 0.6, 61)
    disp = np.stack([4e-3 * np.minimum(time, 0.4 - time), 1e-3 * np.minimum(time, 0.5 - time)])
    with jax.enable_x64(True):
        mat = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), TRUTH)
        dt, strain = jnp.diff(jnp.asarray(time)), element_strain(jnp.asarray(disp), 3)
        old = np.asarray(_old_force_history(mat, dt, strain))
        np.testing.assert_array_equal(np.asarray(force_history(mat, dt, strain)), old)
    np.testing.assert_array_equal(sample_force(TRUTH, time, disp, 3), old)
    # both effects on with parameters that do nothing (k3 = 0, p6 = 0): still the same numbers
    np.testing.assert_array_equal(sample_force(TRUTH, time, disp, 3, {"maxwell2", "stiffening"}, EffectParams()), old)
    # the virtual machine: no effects and a zero-stiffness second arm give the same record
    plain = virtual_tensile_test(TRUTH, 3, 0.5e-3, 20.0, 300.0, 2e-3, cycles=2, force_noise_N=1.0, seed=3)
    zero = virtual_tensile_test(TRUTH, 3, 0.5e-3, 20.0, 300.0, 2e-3, cycles=2, force_noise_N=1.0, seed=3,
                                effects=("maxwell2",), effect_params=EffectParams(maxwell2_k_N_per_m=0.0))
    np.testing.assert_array_equal(plain.force_N, zero.force_N)
    np.testing.assert_array_equal(plain.displacement_m, zero.displacement_m)
    with pytest.raises(ValueError, match="material effects"):
        sample_force(TRUTH, time, disp, 3, {"stribeck"})


def test_second_arm_matches_the_closed_form_of_a_ramp():
    # p4 = p5 = 0: the Zener part is the standard linear solid, k1·q + k2·r·τ(1 − e^{−t/τ});
    # the second arm under a strain ramp at rate r: d3·r·(1 − e^{−k3·t/d3}).  Samples of a third of τ.
    k1, k2, d2, k3, d3, links, v = 1.2e6, 2.5e6, 1.0e6, 0.8e6, 2.0e6, 3, 2e-4
    time = np.linspace(0.0, 2.5, 21)
    r = v / links
    tau, tau3 = d2 / k2, d3 / k3
    expected = k1 * r * time + k2 * r * tau * (1 - np.exp(-time / tau)) + d3 * r * (1 - np.exp(-time / tau3))
    force = sample_force(ZenerParams(k1, k2, d2, 0.0, 0.0), time, v * time, links, {"maxwell2"},
                         EffectParams(maxwell2_k_N_per_m=k3, maxwell2_d_Ns_per_m=d3))
    np.testing.assert_allclose(force, expected, rtol=1e-10, atol=1e-9)


def _rk4_second_arm(mat: ZenerParams, k3, d3, time, disp, links, total_force: bool, substeps=50):
    """Independent integration of MODEL.md 2 with a second arm, in tension (E = Δq, s = 1), numpy RK4:
    dF_z/dt = (k2/d2)(k1·q − F_z) + (k1 + k2)·q̇, dF3/dt = k3·q̇ − (k3/d3)·F3, with k1, d2 of F⁺, F⁺ the
    total force F_z + F3 (``total_force``) or F_z alone; q linear between the samples."""
    p1, p2, p3, p4, p5 = (float(getattr(mat, f)) for f in ("p1_N_per_m", "p2_N_per_m", "p3_Ns_per_m",
                                                           "p4_per_m", "p5_s_per_m"))

    def rhs(y, q, qdot):
        f_plus = max(y[0] + (y[1] if total_force else 0.0), 0.0)
        k1, d2 = p1 + p4 * f_plus, p3 + p5 * f_plus
        return np.array([p2 / d2 * (k1 * q - y[0]) + (k1 + p2) * qdot, k3 * qdot - k3 / d3 * y[1]])

    y, out = np.zeros(2), [0.0]
    for i in range(time.size - 1):
        h = (time[i + 1] - time[i]) / substeps
        qdot = (disp[i + 1] - disp[i]) / (time[i + 1] - time[i]) / links
        for j in range(substeps):
            q = disp[i] / links + qdot * h * j
            a = rhs(y, q, qdot)
            b = rhs(y + 0.5 * h * a, q + 0.5 * h * qdot, qdot)
            c = rhs(y + 0.5 * h * b, q + 0.5 * h * qdot, qdot)
            d = rhs(y + h * c, q + h * qdot, qdot)
            y = y + h / 6.0 * (a + 2 * b + 2 * c + d)
        out.append(y.sum())
    return np.array(out)


def test_second_arm_force_enters_the_force_dependent_coefficients():
    """F⁺ in k1 = p1 + p4·F⁺, d2 = p3 + p5·F⁺ is the element's total force F_z + F3 (MODEL.md 2, the
    generator of rig-example): the model agrees with an independent fine RK4 integration of that law,
    and not with the law that takes F⁺ of the Zener part alone."""
    k3, d3, links = 500e3, 25000e3 / 20, 3  # τ3 = 2.5 s, so the arm carries a large share within the record
    time = np.linspace(0.0, 12.0, 481)
    disp = 1.2e-3 * np.minimum(time, 12.0 - time) / 6.0  # a ramp to 0.6 mm and back: tension throughout
    disp[-1] = disp[-2] * 0.5  # end above zero: stays in tension
    model = sample_force(TRUTH, time, disp, links, {"maxwell2"},
                         EffectParams(maxwell2_k_N_per_m=k3, maxwell2_d_Ns_per_m=d3))
    total = _rk4_second_arm(TRUTH, k3, d3, time, disp, links, total_force=True)
    zener_only = _rk4_second_arm(TRUTH, k3, d3, time, disp, links, total_force=False)
    assert np.abs(total - zener_only).max() > 200.0  # the two readings differ by 240 N at up to 3200 N
    np.testing.assert_allclose(model, total, rtol=0, atol=0.2)  # second order: 1.04 N at 4× the interval


def test_extended_law_converges_at_second_order():
    time = np.linspace(0.0, 0.3, 31)
    disp = 4e-3 * np.minimum(time, 0.4 - time)
    effects, fx = {"maxwell2", "stiffening"}, EffectParams(800e3, 2e5, 1.0e9)

    def run(t):
        return sample_force(TRUTH, t, np.interp(t, time, disp), 3, effects, fx)

    reference = run(np.linspace(0.0, 0.3, 30 * 64 + 1))[::64]
    errors = [np.abs(run(np.linspace(0.0, 0.3, 30 * k + 1))[::k] - reference).max() for k in (1, 2, 4)]
    assert errors[0] / errors[1] > 3.5 and errors[1] / errors[2] > 3.5, errors


# ------------------------------------------------------------------ the diagnosis


def _within(value, truth, tol=0.25):
    return abs(value - truth) <= tol * abs(truth)


def test_diagnosis_finds_a_slow_second_arm_rejects_stiffening_and_resumes(tmp_path):
    data = _dataset(("maxwell2",), MAXWELL2)
    state = tmp_path / "state.json"
    diag = diagnose_material(data, progress=False, state_file=state, base_starts=4)
    assert diag.effects == ("maxwell2",), diag.summary()
    found = diag.effect_params
    assert _within(found.maxwell2_k_N_per_m, MAXWELL2.maxwell2_k_N_per_m, 0.1), diag.summary()
    assert _within(found.maxwell2_d_Ns_per_m, MAXWELL2.maxwell2_d_Ns_per_m, 0.1), diag.summary()
    for name in ("p1_N_per_m", "p2_N_per_m", "p3_Ns_per_m", "p4_per_m", "p5_s_per_m"):
        assert _within(getattr(diag.params, name), getattr(TRUTH, name), 0.03), (name, diag.summary())
    # stiffening on top of the second arm: fitted (round 2) and rejected on the held-out tests
    late = [d for d in diag.decisions if d.name == "stiffening" and d.on_top_of == ("maxwell2",)]
    assert len(late) == 1 and not late[0].accepted, diag.summary()
    # (seed 20261215: held-out RMSE 1.551 → 1.461 N, all of it on r0.05_f1000, whose fold has the only other
    # slow test at 400 N; better on 3 of 6 tests: not on most of them)
    assert np.isfinite(late[0].heldout_rmse_after_N) and late[0].heldout_tests == 6, diag.summary()
    assert late[0].heldout_tests_better <= 3 or late[0].heldout_drop < 0.02, diag.summary()
    assert diag.baseline_rmse_N > 5 * diag.noise_N  # the effect is far above the noise …
    assert diag.final_rmse_N <= 1.2 * diag.noise_N, diag.summary()  # … and explained
    assert 0.9 < diag.noise_N < 1.1
    accepted = [d for d in diag.decisions if d.accepted]
    assert [d.name for d in accepted] == ["maxwell2"] and accepted[0].criterion_gain > 2
    assert accepted[0].heldout_tests_better > accepted[0].heldout_tests / 2
    assert set(accepted[0].params) == {"maxwell2_k_N_per_m", "maxwell2_d_Ns_per_m", "maxwell2_tau_s"}
    assert diag.decisions[0].name == "maxwell2"  # ranked first (template gain) and fitted first
    assert diag.before.ranking()[0][0] == "maxwell2" and diag.before.statistics["drift_share"] > 0.3
    assert not diag.before.is_noise and diag.after.is_noise
    json.dumps(diag.to_json_dict())
    # the state file holds the base fit and every candidate fit; a rerun computes none of them again
    saved = json.loads(state.read_text())["data"]
    keys = {"+".join(e for e in MATERIAL_EFFECTS if e in {d.name, *d.on_top_of}) for d in diag.decisions}
    fits = {k.removeprefix("fit:") for k in saved if k.startswith("fit:")}
    folds = {f"without fold {k}" for k in range(3)}
    assert fits == {f"{k}|{f}" for k in keys | {"base"} for f in folds} | keys | {"base"}
    assert saved["base"] is not None
    again = diagnose_material(data, progress=False, state_file=state, base_starts=4)
    assert set(again.resumed) == {"base_fit"} | fits
    assert again.effects == diag.effects and again.final_rmse_N == pytest.approx(diag.final_rmse_N, rel=1e-12)
    assert diag.figure() is not None and diag.analysis_figure("after") is not None
    with pytest.raises(StaleStateError, match="input hysteresis tests changed"):
        diagnose_material(HysteresisData(data.tests[:2], 3), progress=False, state_file=state, base_starts=4)
    with pytest.raises(StaleStateError, match="option lm_steps"):
        diagnose_material(data, progress=False, state_file=state, base_starts=4, lm_steps=5)


def test_diagnosis_finds_stiffening():
    diag = diagnose_material(_dataset(("stiffening",), STIFFENING), progress=False, base_starts=4)
    assert diag.effects == ("stiffening",), diag.summary()
    assert diag.decisions[0].name == "stiffening"
    assert _within(diag.effect_params.stiffening_p6_N_per_m2, STIFFENING.stiffening_p6_N_per_m2), diag.summary()
    assert diag.final_rmse_N <= 1.2 * diag.noise_N, diag.summary()
    assert diag.baseline_rmse_N > 1.5 * diag.noise_N


def test_control_without_an_effect_adds_nothing():
    diag = diagnose_material(_dataset(), progress=False, base_starts=4)
    assert diag.effects == (), diag.summary()
    assert diag.decisions and not any(d.accepted for d in diag.decisions)
    # rejected on the held-out tests: the extra parameter fits the fitted tests' noise and nothing else
    assert all(d.heldout_drop < 0.02 or 2 * d.heldout_tests_better <= d.heldout_tests for d in diag.decisions), \
        diag.summary()
    assert diag.before.is_noise and diag.final_rmse_N == diag.baseline_rmse_N

"""Linear stability of steady sliding against a closed form and against simulated growth and decay."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchain import FrictionParams, RunConditions, build_model, load_params, load_rig, natural_frequencies
from jaxchain.simulate import run_model
from jaxchain.stability import (
    bisect_sign_change,
    critical_gradient,
    critical_gradients,
    eigenvalues,
    friction_force,
    growth_rates,
    jacobian,
    modal_frequencies,
    vibration_growth_rates,
)

RIG = load_rig()
PARAMS = load_params()


def _single_mass(G, m=0.5, k=2.0e4, c=0.3, normal=4.0, v0=0.15, mu0=0.2, H=1e-4, w=50.0):
    """Jacobian of a mass on a spring with a viscous damper c, sliding at v0 with friction of gradient G."""
    def rhs(x):
        du, dv = x
        f = -k * du - c * dv + friction_force(v0 + dv, normal, mu0, G, H, w)
        return jnp.stack([dv, f / m])

    with jax.enable_x64(True):
        return np.asarray(jax.jacfwd(rhs)(jnp.zeros(2, jnp.float64)))


@pytest.mark.parametrize("G", [-0.2, -0.075, 0.0, 0.25])
def test_single_mass_eigenvalues_closed_form(G):
    m, k, c, normal = 0.5, 2.0e4, 0.3, 4.0
    lam = eigenvalues(_single_mass(G, m, k, c, normal))
    sigma = -(c + G * normal) / (2 * m)  # friction damping G·N for v ≫ v_ε
    np.testing.assert_allclose(lam.real, [sigma, sigma], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.sort(np.abs(lam.imag)), np.sqrt(k / m - sigma**2) * np.ones(2), rtol=1e-9)


def test_single_mass_critical_gradient_is_minus_c_over_N():
    c, normal = 0.3, 4.0

    def rate(Gs):
        return np.array([eigenvalues(_single_mass(g, c=c, normal=normal)).real.max() for g in Gs])

    g = bisect_sign_change(rate, np.array([-1.0]), np.array([0.5]), tol=1e-6)
    assert g[0] == pytest.approx(-c / normal, abs=2e-6)
    # no crossing in the bracket: NaN
    assert np.isnan(bisect_sign_change(rate, np.array([0.0]), np.array([0.5]), tol=1e-3)[0])


def test_chain_modes_without_friction_are_the_natural_frequencies():
    # μ = 0 removes the friction and its capstan coupling; the Maxwell arms are
    # nearly locked above 3 Hz, so the damped modes sit at the undamped ones
    model = build_model(RIG, 10)
    p = dataclasses.replace(PARAMS.for_run(0.22, 50.0, "A", 12), friction=FrictionParams(0.0, 0.0, 0.0))
    J = jacobian(model, p)
    assert J.shape == (3 * model.segments, 3 * model.segments)
    f, decay = modal_frequencies(model, p, 5)
    np.testing.assert_allclose(f, natural_frequencies(model, p, 5), rtol=5e-3)
    assert np.all(decay > 0)


def test_positive_gradient_is_stable_and_strongly_negative_unstable():
    model = build_model(RIG, 10)
    base = PARAMS.for_run(0.15, 50.0, "A", 12)
    B = 2
    p = dataclasses.replace(base, friction=FrictionParams(np.full(B, 0.2), np.array([0.25, -0.3]), np.full(B, 1e-4)),
                            run=RunConditions(np.full(B, 0.15), np.full(B, 50.0), np.full(B, 12.0)))
    rate, _ = growth_rates(model, p, max_frequency_hz=50.0)
    assert rate[0] < 0 < rate[1]


def test_critical_gradient_separates_growing_from_decaying_simulation():
    # 54 segments, 60 teeth (the polygon effect hardly forces the chain): the
    # vibration left by the start must grow just below G_crit and decay just above it
    model = build_model(RIG, 10)
    base = dataclasses.replace(PARAMS.for_run(0.15, 50.0, "A", 60), friction=FrictionParams(0.2, 0.0, 1e-4))
    g = critical_gradient(model, base, tol=4e-3, max_frequency_hz=50.0)
    assert -0.1 < g < -0.04  # tests/test_simulate.py: G = −0.1 grows, −0.05 decays (K = 4)
    G = np.array([g - 0.04, g + 0.04])
    p = dataclasses.replace(base, friction=FrictionParams(np.full(2, 0.2), G, np.full(2, 1e-4)),
                            run=RunConditions(np.full(2, 0.15), np.full(2, 50.0), np.full(2, 60.0)))
    res = run_model(model, p, 8.0, field_every=5, progress=False)
    measured, _ = vibration_growth_rates(res.fields["time_s"], res.fields["speed_m_s"], (2.0, 4.0), (6.0, 8.0))
    predicted, _ = growth_rates(model, p, max_frequency_hz=50.0)
    assert predicted[0] > 0 > predicted[1]
    assert measured[0] > 0 > measured[1]


def test_reduced_models_agree_on_the_critical_gradient():
    p = dataclasses.replace(PARAMS.for_run(0.15, 50.0, "A", 12), friction=FrictionParams(0.2, 0.0, 1e-4))
    g10, g5 = (critical_gradients(build_model(RIG, K), p, tol=2e-3, max_frequency_hz=50.0)[0] for K in (10, 5))
    assert g10 == pytest.approx(g5, abs=5e-3)

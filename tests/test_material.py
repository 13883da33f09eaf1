"""Zener_M material law against the closed-form standard linear solid (p4 = p5 = 0)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchain.material import COMPRESSION_TANGENT, elastic_strain, tangent_scale, zener_step
from jaxchain.params import ZenerParams

SLS = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 0.0, 0.0)  # τ = d2/k2 = 0.4 s


def _drive(strain: np.ndarray, dt: float, mat=SLS) -> np.ndarray:
    """Force history of one element driven through the strain samples."""
    def body(f, e):
        e_old, e_new = e
        f = zener_step(f, e_old, e_new, dt, mat)
        return f, f

    with jax.enable_x64(True):
        s = jnp.asarray(strain, jnp.float64)
        _, f = jax.lax.scan(body, jnp.float64(0.0), (s[:-1], s[1:]))
        return np.concatenate([[0.0], np.asarray(f)])


@pytest.mark.parametrize("dt", [1e-4, 0.01, 0.2])
def test_constant_rate_ramp_matches_closed_form(dt):
    # F(t) = k1·r·t + k2·r·τ·(1 − e^{−t/τ}) for Δq = r·t from rest
    k1, k2, tau = 1.2e6, 2.5e6, 0.4
    r = 2e-5  # m/s
    t = np.arange(0.0, 2.0 + dt / 2, dt)
    f = _drive(r * t, dt)
    exact = k1 * r * t + k2 * r * tau * (1.0 - np.exp(-t / tau))
    np.testing.assert_allclose(f, exact, rtol=1e-9, atol=1e-9)


def test_sinusoid_steady_state_matches_complex_modulus():
    # steady state of Δq = A sin ωt: F = A (E' sin ωt + E'' cos ωt)
    k1, k2, tau = 1.2e6, 2.5e6, 0.4
    omega, amp = 2 * np.pi * 2.0, 1e-5
    dt = 1e-4
    t = np.arange(0.0, 8.0, dt)
    f = _drive(amp * np.sin(omega * t), dt)
    wt = omega * tau
    storage = k1 + k2 * wt**2 / (1 + wt**2)
    loss = k2 * wt / (1 + wt**2)
    late = t > 6.0  # transients decay as e^{−t/τ}
    exact = amp * (storage * np.sin(omega * t) + loss * np.cos(omega * t))
    assert np.max(np.abs(f[late] - exact[late])) < 1e-4 * amp * storage


def test_elastic_strain_is_integral_of_tangent_scale():
    dq = np.linspace(-3e-5, 2e-5, 2001)
    with jax.enable_x64(True):
        e = np.asarray(elastic_strain(jnp.asarray(dq)))
        slope = np.asarray(jax.vmap(jax.grad(elastic_strain))(jnp.asarray(dq)))
        s = np.asarray(tangent_scale(jnp.asarray(dq)))
    np.testing.assert_allclose(slope, s, rtol=1e-12)
    # trapezoidal integral of s from 0
    i0 = np.argmin(np.abs(dq))
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * np.diff(dq))])
    integral -= integral[i0]
    np.testing.assert_allclose(e, integral, atol=1e-10)
    assert s[0] == pytest.approx(COMPRESSION_TANGENT) and s[-1] == pytest.approx(1.0)
    assert np.all(np.diff(e) > 0)  # monotone elastic force


def test_force_dependence_stiffens_and_damps():
    stiff = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)
    t = np.arange(0.0, 1.0, 1e-3)
    f_lin = _drive(2e-5 * t, 1e-3)
    f_nl = _drive(2e-5 * t, 1e-3, stiff)
    assert np.all(f_nl >= f_lin) and f_nl[-1] > 1.05 * f_lin[-1]

"""jaxchain.friction against MODEL.md's closed forms, and its one use by stepper, linear and stability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchain import friction, linear, stability, stepper
from jaxchain.model import FRICTION_REG_SPEED_M_S, GRAVITY_M_S2
from jaxchain.params import FrictionParams

FR = FrictionParams(0.18, -0.12, 2.0e-4)


def test_coefficient_and_normal_force_closed_form():
    v = np.array([-0.3, -1e-4, 0.0, 0.05, 0.3])
    w = 30.0 * GRAVITY_M_S2 / 4.0
    mu = friction.friction_coefficient(FR, v, friction.load_friction(FR, friction.load_per_metre(30.0, 4.0)))
    np.testing.assert_allclose(mu, 0.18 - 0.12 * np.abs(v) + 2.0e-4 * w, rtol=1e-15)
    assert isinstance(mu, np.ndarray) and mu.dtype == np.float64  # NumPy in, NumPy float64 out (linear's use)
    # weight on a rail plus the capstan term T̄⁺·P/R of a bend of radius 0.5 m, pitch 0.0335 m
    n = friction.normal_force(1.0, 0.12, 2.0, 0.0335, np.array([0.0, 80.0]))
    np.testing.assert_allclose(n, 0.12 * GRAVITY_M_S2 + 2.0 * 0.0335 * np.array([0.0, 80.0]), rtol=1e-15)
    np.testing.assert_allclose(friction.pressing_force(np.array([-50.0, 10.0, 30.0]), np.array([20.0, -30.0, 50.0])),
                               [0.0, 0.0, 40.0])


def test_regularised_law_its_damping_is_minus_the_speed_derivative():
    """F = −R·tanh(v/v_ε) and the damping R·sech²(v/v_ε)/v_ε = −∂F/∂v at fixed R, by autodiff and the closed form."""
    with jax.enable_x64(True):
        v = jnp.array([-2e-3, -1e-4, 0.0, 3e-4, 1e-3, 0.2])
        force, damping = friction.regularised_friction(7.0, v)
        np.testing.assert_allclose(force, -7.0 * np.tanh(np.asarray(v) / FRICTION_REG_SPEED_M_S), rtol=1e-14)
        dF = jax.vmap(jax.grad(lambda x: friction.regularised_friction(7.0, x)[0]))(v)
        peak = 7.0 / FRICTION_REG_SPEED_M_S  # the damping at v = 0; 1 − tanh² loses digits where tanh → 1
        np.testing.assert_allclose(damping, -dF, rtol=1e-12, atol=1e-12 * peak)
        np.testing.assert_allclose(damping, peak / np.cosh(np.asarray(v) / FRICTION_REG_SPEED_M_S) ** 2,
                                   rtol=1e-12, atol=1e-12 * peak)


@pytest.mark.parametrize("v", [0.05, 0.3])
def test_friction_force_speed_derivative_is_minus_G_N_when_sliding(v):
    """For v ≫ v_ε, ∂F/∂v = −G·N (MODEL.md 3): the negative damper of a falling characteristic."""
    with jax.enable_x64(True):
        dF = jax.grad(lambda x: friction.friction_force(x, 4.0, FR.mu0, FR.G_s_per_m, FR.H_m_per_N, 50.0))(v)
    assert float(dF) == pytest.approx(-FR.G_s_per_m * 4.0, rel=1e-9)


def test_one_law_for_stepper_linear_and_stability():
    assert stability.friction_force is friction.friction_force
    for module in (stepper, linear, stability):
        assert module.normal_force is friction.normal_force

"""The friction law and the normal force of a sliding segment (MODEL.md 3), written once.

Every user of the law — the stepper (:mod:`jaxchain.stepper`), the steady
state and natural frequencies (:mod:`jaxchain.linear`) and the linear
stability analysis (:mod:`jaxchain.stability`) — calls these functions, so the
three cannot drift apart.

    μ(v, w) = μ0 + G·|v| + H·w                  (w: goods load per metre, N/m)
    N = rail·m·g + (1/R)·P·T̄⁺                    (weight on a rail, the capstan term of slide bends)
    F = −μ·N·tanh(v/v_ε)                         (regularised Coulomb friction)

T̄⁺ = max(½(F_{i−1} + F_i), 0) is the mean tension of the two elements that
pull a segment round a bend of radius R.  All functions are element-wise and
differentiable; those without tanh or max keep NumPy inputs NumPy (float64 in
:mod:`jaxchain.linear`'s steady state).
"""

from __future__ import annotations

import jax.numpy as jnp

from .model import FRICTION_REG_SPEED_M_S, GRAVITY_M_S2
from .params import FrictionParams


def load_per_metre(load_kg, carry_length_m):
    """Goods weight per metre of the carry strand w = M_g·g/L_c, N/m."""
    return load_kg * GRAVITY_M_S2 / carry_length_m


def load_friction(fr: FrictionParams, load_per_m):
    """The load term H·w of μ (dimensionless): constant over a run, so computed once per variant."""
    return fr.H_m_per_N * load_per_m


def friction_coefficient(fr: FrictionParams, speed_m_s, load_term):
    """μ = μ0 + G·|v| + H·w at segment speed v (m/s); ``load_term`` is :func:`load_friction`'s H·w."""
    return fr.mu0 + fr.G_s_per_m * abs(speed_m_s) + load_term


def pressing_force(force_prev_N, force_N):
    """T̄⁺ = max(½(F_{i−1} + F_i), 0), N: the tension that presses a segment into a slide bend."""
    return jnp.maximum(0.5 * (force_prev_N + force_N), 0.0)


def normal_force(rail, mass_kg, curvature_per_m, pitch_m, pressing_N):
    """N = rail·m·g + (1/R)·P·T̄⁺, N (rail: the segment's rail membership in [0, 1])."""
    return rail * mass_kg * GRAVITY_M_S2 + curvature_per_m * pitch_m * pressing_N


def slip(speed_m_s):
    """The regularised sign of the sliding speed, tanh(v/v_ε)."""
    return jnp.tanh(speed_m_s / FRICTION_REG_SPEED_M_S)


def regularised_friction(resist_N, speed_m_s):
    """Friction force −R·tanh(v/v_ε) (N) of a resistance R = μ·N (+ brake) and its damping −∂F/∂v (N·s/m).

    The damping is what the stepper's linearly implicit velocity update needs:
    R·(1 − tanh²)/v_ε (the speed dependence of μ itself is left explicit).
    """
    s = slip(speed_m_s)
    return -resist_N * s, resist_N * (1.0 - s * s) / FRICTION_REG_SPEED_M_S


def friction_force(v, normal, mu0, G, H, load_per_m):
    """Regularised sliding friction −μ(|v|, w)·N·tanh(v/v_ε), μ = μ0 + G|v| + H w (MODEL.md 3), N.

    ∂/∂v = −G·N·tanh(v/v_ε) − μ·N·sech²(v/v_ε)/v_ε, i.e. −G·N for |v| ≫ v_ε:
    a negative damper when G < 0.
    """
    fr = FrictionParams(mu0, G, H)
    return -friction_coefficient(fr, v, load_friction(fr, load_per_m)) * normal * slip(v)

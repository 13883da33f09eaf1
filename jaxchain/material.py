"""Zener_M viscoelastic material law with force-dependent coefficients (MODEL.md 2).

Each chain element is a spring k1 in parallel with a Maxwell arm (spring k2 in
series with damper d2); k1 = p1 + p4·F⁺ and d2 = p3 + p5·F⁺ depend on the
element's own tensile force: the total force the element transmits, which
includes the force of an arm a model extension adds in parallel (``maxwell2``;
:func:`element_step`, the one update the chain and the tensile model share).
Compression is met by a tangent stiffness that drops to ``COMPRESSION_TANGENT``
of the tensile one (the chain buckles or
sags), written through the elastic strain measure E(Δq) = ∫₀^Δq s so that the
elastic force stays monotone.

All functions work element-wise on arrays of any shape and are differentiable.

References:
    Strobel, Sumpf, Bartsch: Influences on dynamic behavior of sliding chain
    conveyors. Vibroengineering Procedia 2018.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import ZenerParams

COMPRESSION_TANGENT = 0.01
"""ε_c: tangent stiffness under compression relative to tension."""

COMPRESSION_RAMP_M = 1.0e-5
"""Width of the smooth tension→compression transition in Δq (0.01 mm per link)."""


def _smoothstep(y):
    y = jnp.clip(y, 0.0, 1.0)
    return y * y * (3.0 - 2.0 * y)


def tangent_scale(dq):
    """s(Δq): 1 in tension, ε_c in compression, a smoothstep over [−0.01 mm, 0].

    Args:
        dq: per-link deformation Δq in m, any shape.
    """
    y = (dq + COMPRESSION_RAMP_M) / COMPRESSION_RAMP_M
    return COMPRESSION_TANGENT + (1.0 - COMPRESSION_TANGENT) * _smoothstep(y)


def elastic_strain(dq):
    """E(Δq) = ∫₀^Δq s(ξ) dξ in m: Δq in tension, ε_c-softened in compression.

    Closed form of the integral of ``tangent_scale``; C² in Δq.
    """
    eps, w = COMPRESSION_TANGENT, COMPRESSION_RAMP_M
    y = jnp.clip((dq + w) / w, 0.0, 1.0)
    ramp = w * (eps * (y - 1.0) + (1.0 - eps) * (y**3 - 0.5 * y**4 - 0.5))
    return jnp.maximum(dq, 0.0) + ramp + eps * jnp.minimum(dq + w, 0.0)


def zener_coefficients(force, mat: ZenerParams, k1_extra=0.0):
    """k1, k2 (N/m) and d2 (N·s/m) at the element's current force (N); ``k1_extra`` adds to k1."""
    f_plus = jnp.maximum(force, 0.0)
    k1 = mat.p1_N_per_m + mat.p4_per_m * f_plus + k1_extra
    d2 = mat.p3_Ns_per_m + mat.p5_s_per_m * f_plus
    return k1, mat.p2_N_per_m, d2


SERIES_LIMIT = 0.05
"""Below this relaxation number x = h·k2/d2 the φ-functions use their series."""


def _phi_series(x):
    phi1 = 1.0 - x / 2.0 * (1.0 - x / 3.0 * (1.0 - x / 4.0 * (1.0 - x / 5.0)))
    phi2 = 0.5 - x / 6.0 * (1.0 - x / 4.0 * (1.0 - x / 5.0 * (1.0 - x / 6.0)))
    return phi1, phi2


def _phi_functions(x):
    """φ1 = (1 − e^−x)/x and φ2 = (x − 1 + e^−x)/x², accurate for small x too.

    Below x = 0.05 a series to x⁴ (relative error < 5·10⁻¹⁰); above,
    φ1 from expm1 and φ2 = (1 − φ1)/x, which keep float32 precise.
    """
    small = x < SERIES_LIMIT
    xs = jnp.where(small, SERIES_LIMIT, x)  # keeps the unused branch finite (gradients)
    phi1_exact = -jnp.expm1(-xs) / xs
    s1, s2 = _phi_series(x)
    return jnp.where(small, s1, phi1_exact), jnp.where(small, s2, (1.0 - phi1_exact) / xs)


def zener_step(force, strain_old, strain_new, dt, mat: ZenerParams, small_steps: bool = False, k1_extra=0.0,
               coefficient_force=None):
    """Advance the element force over one step of length ``dt``.

    Exact solution of Ḟ = (k2/d2)(k1·E − F) + (k1 + k2)·Ė with the
    coefficients frozen at the start of the step and E moving linearly from
    ``strain_old`` to ``strain_new`` (both from :func:`elastic_strain`).  Exact
    for the standard linear solid (p4 = p5 = 0) under a constant-rate ramp,
    and stable for any step.

    Args:
        force: F at the start of the step, N, shape (...).
        strain_old, strain_new: E at the start and end of the step, m, shape (...).
        dt: step in s (scalar or broadcastable).
        mat: Zener_M parameters in SI units (leaves broadcastable to ``force``).
        small_steps: the caller guarantees h·k2/d2 < SERIES_LIMIT (true of the
            chain stepper, whose steps are ~10⁻⁴ s against τ ~ 0.4 s): skips the
            exact branch, which costs an expm1 per element.
        k1_extra: added to k1 (N/m, broadcastable): the ``stiffening`` effect's
            p6·Δq⁺ (:func:`stiffening_k1`).
        coefficient_force: the force F⁺ of k1 and d2 is taken of, N, shape (...);
            default ``force`` (an element without parallel arms; :func:`element_step`).

    Returns:
        F at the end of the step, N, shape (...).
    """
    k1, k2, d2 = zener_coefficients(force if coefficient_force is None else coefficient_force, mat, k1_extra)
    x = k2 / d2 * dt
    phi1, phi2 = _phi_series(x) if small_steps else _phi_functions(x)
    decay = 1.0 - x * phi1  # = e^{-x}
    d_strain = strain_new - strain_old
    return (
        force * decay
        + (1.0 - decay) * k1 * strain_old
        + d_strain * ((k1 + k2) * phi1 + k1 * x * phi2)
    )


def stiffening_k1(dq, p6_N_per_m2):
    """The ``stiffening`` effect's addition to k1: p6·Δq⁺, N/m (Δq per link, m)."""
    return p6_N_per_m2 * jnp.maximum(dq, 0.0)


def maxwell_arm_step(arm_force, strain_old, strain_new, dt, k_N_per_m, d_Ns_per_m, small_steps: bool = False):
    """Advance the force of a Maxwell arm (spring k in series with damper d) over one step.

    Exact solution of Ḟ = k·Ė − (k/d)·F with E moving linearly over the step:
    F' = F·e^−x + k·ΔE·φ1(x), x = h·k/d. The ``maxwell2`` effect's second arm,
    in parallel with the element's Zener solid (its force adds to the element force).

    Args:
        arm_force: arm force at the start, N, shape (...).
        strain_old, strain_new: element strain E at the start and end, m.
        dt: step, s.
        k_N_per_m, d_Ns_per_m: arm stiffness and damping per link (broadcastable).
        small_steps: h·k/d < SERIES_LIMIT is guaranteed (series φ1 only).
    """
    x = k_N_per_m / d_Ns_per_m * dt
    phi1 = _phi_series(x)[0] if small_steps else _phi_functions(x)[0]
    return arm_force * (1.0 - x * phi1) + k_N_per_m * (strain_new - strain_old) * phi1


def element_step(zener_force, arm_forces, strain_old, strain_new, dt, mat: ZenerParams, arm_steps=(),
                 small_steps: bool = False, k1_extra=0.0):
    """Advance an element with arms in parallel to its Zener solid (``maxwell2``) over one step.

    The one element update of the chain stepper and the tensile model.  The
    element force is F = F_z + ΣF_arm, and F⁺ in k1 = p1 + p4·F⁺ and
    d2 = p3 + p5·F⁺ is that total force (MODEL.md 2: the force the element
    transmits), frozen at the step start as in :func:`zener_step`.  Without
    arms this is :func:`zener_step` exactly.

    Args:
        zener_force: F_z at the start, N, shape (...).
        arm_forces: the force of each parallel arm at the start, N, a tuple of shape (...) arrays.
        strain_old, strain_new, dt, mat, small_steps, k1_extra: as in :func:`zener_step`.
        arm_steps: one function per arm, (arm force, strain_old, strain_new, dt) → arm force
            (e.g. :func:`maxwell_arm_step` with its k and d bound).

    Returns:
        (F_z, arm forces) at the end of the step, N.
    """
    total = sum(arm_forces, zener_force) if arm_forces else None
    f_z = zener_step(zener_force, strain_old, strain_new, dt, mat, small_steps, k1_extra, coefficient_force=total)
    return f_z, tuple(step(f, strain_old, strain_new, dt) for step, f in zip(arm_steps, arm_forces))

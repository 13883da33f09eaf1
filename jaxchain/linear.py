"""Steady sliding state, linearisation, natural frequencies and the stable time step.

All in float64 NumPy on concrete parameters (one variant at a time, or the
stiffest of a batch for the step).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .drive import polygon_motion
from .layout import section_properties
from .material import COMPRESSION_RAMP_M, COMPRESSION_TANGENT, tangent_scale
from .model import GRAVITY_M_S2, ChainModel
from .params import ModelParams, check_finite_params

STEP_SAFETY = 0.9
"""Fraction of the stability limit 2/ω_max the automatic step uses."""


def _scalar_params(p: ModelParams, variant: int = 0) -> ModelParams:
    return jax.tree_util.tree_map(lambda x: float(np.ravel(np.asarray(x, float))[variant]
                                                  if np.ndim(x) else float(x)), p)


def _static_strain(force: np.ndarray, p1: float, p4: float) -> np.ndarray:
    """Per-link Δq of an element carrying ``force`` with the Maxwell arm relaxed (F = k1·E)."""
    tension = force >= 0
    e = np.where(tension, force / (p1 + p4 * np.maximum(force, 0.0)), force / p1)
    eps, w = COMPRESSION_TANGENT, COMPRESSION_RAMP_M
    # invert E(Δq) below the smooth ramp (linear there); the ramp itself is thin
    dq_comp = (e + w * (1.0 + eps) / 2.0) / eps - w
    return np.where(tension, e, np.minimum(dq_comp, 0.0))


def steady_state(model: ChainModel, p: ModelParams, variant: int = 0, iterations: int = 60):
    """The steady sliding state at nominal speed (quasi-static, Maxwell arms relaxed).

    Tension rises from the drive outlet along the loop by the friction of every
    segment, μ(v_n, w)·N with the discrete capstan term T̄·P/R in slide bends;
    the outlet tension is set so that the closed ring's total stretch vanishes
    (the stretch of the tight strand is taken up by compression of the slack
    strand).

    Returns:
        dict with 'position_m' (n,) segment loop positions (reference motion at
        t = 0 shifted so segment 0 sits at the outlet), 'force_N' (n,) element
        forces, 'dq_m' (n,) per-link deformations, 'mass_kg' (n,), 'outlet_force_N'.
    """
    q = _scalar_params(p, variant)
    P, n, K = model.pitch_m, model.segments, model.segment_links
    s = (np.arange(n) + 0.5) * P  # segment centres from the outlet
    bc = {k: np.broadcast_to(np.asarray(v, float), s.shape)
          for k, v in section_properties(model.layout, jnp.asarray(s)).items()}
    load_per_m = q.run.load_kg * GRAVITY_M_S2 / model.rig.carry_length_m
    mass = model.mass_kg + bc["goods"] * q.run.load_kg * model.goods_per_kg_load
    mu = q.friction.mu0 + q.friction.G_s_per_m * q.run.speed_m_s + q.friction.H_m_per_N * load_per_m
    weight = bc["rail"] * mass * GRAVITY_M_S2
    held = bc["drive"] > 0.5
    s1 = q.stiffness_scale

    def profile(outlet):
        f = np.empty(n)
        prev = outlet
        for i in range(n):
            # element i lies between segment i and i+1; segment i+1 adds its friction
            j = (i + 1) % n
            if held[j]:
                f[i] = prev
                continue
            pressing = max(prev, 0.0)
            f[i] = prev + mu * (weight[j] + bc["slide_curvature_per_m"][j] * P * pressing) + bc["brake_N_per_m"][j] * P
            prev = f[i]
        return f

    def stretch(outlet):
        f = profile(outlet)
        return np.sum(_static_strain(f, q.material.p1_N_per_m * s1, q.material.p4_per_m * s1)), f

    lo, hi = -1e4, 0.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if stretch(mid)[0] > 0:
            hi = mid
        else:
            lo = mid
    outlet = 0.5 * (lo + hi)
    f = stretch(outlet)[1]
    dq = _static_strain(f, q.material.p1_N_per_m * s1, q.material.p4_per_m * s1)
    return {"position_m": s, "force_N": f, "dq_m": dq, "mass_kg": mass, "outlet_force_N": outlet,
            "drive_weight": bc["drive"]}


def stiffness_matrix(model: ChainModel, p: ModelParams, state: dict, variant: int = 0) -> np.ndarray:
    """Tangent stiffness (N/m) of the chain about a steady state, shape (n, n).

    Linearises the element and drive forces with ``jax.jacfwd``; elements take
    their high-frequency stiffness (k1 + k2)·s(Δq)/K (the Maxwell arm is locked
    well above its corner (k2/d2)/2π ≈ 0.4 Hz).
    """
    q = _scalar_params(p, variant)
    K = model.segment_links
    m, s1 = q.material, q.stiffness_scale
    with jax.enable_x64(True):
        force = jnp.asarray(state["force_N"], jnp.float64)
        dq0 = jnp.asarray(state["dq_m"], jnp.float64)
        k_high = s1 * (m.p1_N_per_m + m.p4_per_m * jnp.maximum(force, 0.0) + m.p2_N_per_m)
        k_drive = jnp.asarray(state["drive_weight"], jnp.float64) * K * q.drive.k_D_N_per_m
        nxt = jnp.asarray(model.next_index)
        prv = jnp.asarray(model.prev_index)

        def restoring(u):
            dq = dq0 + (jnp.take(u, nxt) - u) / K
            f = k_high * _integrated_scale(dq, dq0)  # incremental element force
            return -(f - jnp.take(f, prv) - k_drive * u)

        return np.asarray(jax.jacfwd(restoring)(jnp.zeros(model.segments, jnp.float64)))


def _integrated_scale(dq, dq0):
    """First-order increment of E about dq0: s(dq0)·(dq − dq0)."""
    return tangent_scale(dq0) * (dq - dq0)


def natural_frequencies(model: ChainModel, p: ModelParams, modes: int = 5, variant: int = 0) -> np.ndarray:
    """The lowest ``modes`` longitudinal natural frequencies in Hz at the steady state."""
    st = steady_state(model, p, variant)
    Kmat = stiffness_matrix(model, p, st, variant)
    minv = 1.0 / np.sqrt(st["mass_kg"])
    A = minv[:, None] * Kmat * minv[None, :]
    w2 = np.linalg.eigvalsh(0.5 * (A + A.T))
    return np.sqrt(np.clip(w2[:modes], 0.0, None)) / (2.0 * np.pi)


def highest_angular_frequency(model: ChainModel, p: ModelParams) -> float:
    """Upper bound of the chain's highest eigen-angular-frequency ω_max, rad/s, over all variants.

    Gershgorin bound of M⁻¹K for the stiffest element (k1 + k2 at 1.5× the
    steady peak tension + 20 N) and the drive coupling: ω² ≤ (4k + K·k_D)/(K·m);
    tight for a uniform chain, whose alternating mode has ω² = 4k/m.
    """
    check_finite_params(p)
    leaves = jax.tree_util.tree_leaves(p)
    batch = max([int(np.size(x)) for x in leaves] + [1])
    omega = 0.0
    for b in range(batch):
        q = _scalar_params(p, b)
        peak = 1.5 * max(float(np.max(steady_state(model, q)["force_N"])), 0.0) + 20.0
        m, s1 = q.material, q.stiffness_scale
        k = s1 * (m.p1_N_per_m + m.p2_N_per_m + m.p4_per_m * peak) / model.segment_links
        w2 = (4.0 * k + model.segment_links * q.drive.k_D_N_per_m) / model.mass_kg
        omega = max(omega, float(np.sqrt(w2)))
    return omega


def stable_step_limit(model: ChainModel, p: ModelParams) -> float:
    """The explicit stepper's stability limit 2/ω_max in s."""
    return 2.0 / highest_angular_frequency(model, p)

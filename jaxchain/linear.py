"""Steady sliding state, linearisation, natural frequencies and the stable time step.

All in float64 NumPy on concrete parameters (one variant at a time, or the
stiffest of a batch for the step).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .friction import friction_coefficient, load_friction, load_per_metre, normal_force
from .layout import section_properties
from .material import COMPRESSION_RAMP_M, COMPRESSION_TANGENT, tangent_scale
from .model import ChainModel
from .params import ModelParams, check_finite_params

STEP_SAFETY = 0.9
"""Fraction of the stability limit 2/ω_max the automatic step uses."""


def _scalar_params(p: ModelParams, variant: int = 0) -> ModelParams:
    return jax.tree_util.tree_map(lambda x: float(np.ravel(np.asarray(x, float))[variant]
                                                  if np.ndim(x) else float(x)), p)


def _batched_params(p: ModelParams) -> tuple[ModelParams, int]:
    """Leaves as float64 arrays of shape (B,)."""
    batch = max([int(np.size(x)) for x in jax.tree_util.tree_leaves(p)] + [1])
    return jax.tree_util.tree_map(lambda x: np.broadcast_to(np.ravel(np.asarray(x, float)), (batch,)), p), batch


def _static_strain(force: np.ndarray, p1, p4) -> np.ndarray:
    """Per-link Δq of an element carrying ``force`` with the Maxwell arm relaxed (F = k1·E)."""
    tension = force >= 0
    e = np.where(tension, force / (p1 + p4 * np.maximum(force, 0.0)), force / p1)
    eps, w = COMPRESSION_TANGENT, COMPRESSION_RAMP_M
    # invert E(Δq) below the smooth ramp (linear there); the ramp itself is thin
    dq_comp = (e + w * (1.0 + eps) / 2.0) / eps - w
    return np.where(tension, e, np.minimum(dq_comp, 0.0))


def steady_states(model: ChainModel, p: ModelParams, iterations: int = 60) -> dict[str, np.ndarray]:
    """The steady sliding state at nominal speed of every variant (quasi-static, Maxwell arms relaxed).

    Tension rises from the drive outlet along the loop by the friction of every
    segment, μ(v_n, w)·N with the discrete capstan term T̄·P/R in slide bends;
    the outlet tension is set (by bisection) so that the closed ring's total
    stretch vanishes: the stretch of the tight strand is taken up by
    compression of the slack strand.

    Returns:
        dict with 'position_m' (n,) segment positions from the drive outlet,
        'force_N' (n, B) element forces (element i joins segments i and i+1),
        'dq_m' (n, B) per-link deformations, 'mass_kg' (n, B), 'outlet_force_N' (B,),
        'drive_weight' (n,).
    """
    q, batch = _batched_params(p)
    P, n = model.pitch_m, model.segments
    s = (np.arange(n) + 0.5) * P  # segment centres from the outlet
    bc = {k: np.broadcast_to(np.asarray(v, float), s.shape)
          for k, v in section_properties(model.layout, jnp.asarray(s)).items()}
    load_term = load_friction(q.friction, load_per_metre(q.run.load_kg, model.rig.carry_length_m))
    mass = model.mass_kg + bc["goods"][:, None] * (q.run.load_kg * model.goods_per_kg_load)[None, :]
    mu = friction_coefficient(q.friction, q.run.speed_m_s, load_term)
    rail = bc["rail"][:, None]
    held = bc["drive"] > 0.5
    p1 = q.material.p1_N_per_m * q.stiffness_scale
    p4 = q.material.p4_per_m * q.stiffness_scale

    def profile(outlet):
        f = np.empty((n, batch))
        prev = outlet
        for i in range(n):
            j = (i + 1) % n  # segment i+1 adds its friction to element i
            if not held[j]:
                pressing = np.maximum(prev, 0.0)  # T̄⁺ of two equal neighbours, quasi-statically
                prev = prev + mu * normal_force(rail[j], mass[j], bc["slide_curvature_per_m"][j], P, pressing) \
                    + bc["brake_N_per_m"][j] * P
            f[i] = prev
        return f

    lo, hi = np.full(batch, -1e4), np.zeros(batch)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        stretched = np.sum(_static_strain(profile(mid), p1, p4), axis=0) > 0
        hi = np.where(stretched, mid, hi)
        lo = np.where(stretched, lo, mid)
    outlet = 0.5 * (lo + hi)
    f = profile(outlet)
    return {"position_m": s, "force_N": f, "dq_m": _static_strain(f, p1, p4), "mass_kg": mass,
            "outlet_force_N": outlet, "drive_weight": bc["drive"]}


def steady_state(model: ChainModel, p: ModelParams, variant: int = 0) -> dict[str, np.ndarray]:
    """:func:`steady_states` of one variant: arrays of shape (n,)."""
    st = steady_states(model, _scalar_params(p, variant))
    return {k: (v[:, 0] if np.ndim(v) == 2 else (v[0] if k == "outlet_force_N" else v)) for k, v in st.items()}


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
    """Upper bound of the chain's highest eigen-angular-frequency ω_max, rad/s, over all variants."""
    return float(np.max(angular_frequency_bounds(model, p)))


def angular_frequency_bounds(model: ChainModel, p: ModelParams) -> np.ndarray:
    """Upper bound of each variant's highest eigen-angular-frequency ω_max, rad/s, (B,).

    Gershgorin bound of M⁻¹K for the stiffest element (k1 + k2 at 1.5× the
    steady peak tension + 20 N, plus the ``maxwell2`` arm's k3 and the
    ``stiffening`` term p6·Δq at that tension) and the drive coupling:
    ω² ≤ (4k + K·k_D)/(K·m); tight for a uniform chain, whose alternating mode
    has ω² = 4k/m.
    """
    check_finite_params(p)
    q, _ = _batched_params(p)
    peak = 1.5 * np.maximum(np.max(steady_states(model, p)["force_N"], axis=0), 0.0) + 20.0
    m, s1, fx = q.material, q.stiffness_scale, q.effects
    stiffening = np.maximum(fx.stiffening_p6_N_per_m2, 0.0) * peak / (s1 * m.p1_N_per_m)  # p6·Δq
    k = (s1 * (m.p1_N_per_m + m.p2_N_per_m + m.p4_per_m * peak) + stiffening
         + np.maximum(fx.maxwell2_k_N_per_m, 0.0)) / model.segment_links
    w2 = (4.0 * k + model.segment_links * q.drive.k_D_N_per_m) / model.mass_kg
    return np.sqrt(np.ravel(w2))


def stable_step_limit(model: ChainModel, p: ModelParams) -> float:
    """The explicit stepper's stability limit 2/ω_max in s."""
    return 2.0 / highest_angular_frequency(model, p)

"""The catalog of model extensions: effects a real rig may show and the base model (MODEL.md) lacks.

Each effect is a declared, differentiable term of the same model with its own
parameters (fields of :class:`EffectParams`, SI units) and is *off* unless its
name is in the static set ``effects`` of the simulation
(:class:`jaxchain.stepper.StepperConfig`, :class:`fitting.tensile.TensileModel`):
with the set empty the model is exactly the base model and costs nothing extra.

=================  =====================================================  ==========================================
name               term                                                   parameters
=================  =====================================================  ==========================================
``maxwell2``       a second Maxwell arm (spring k3 in series with damper  ``maxwell2_k_N_per_m``, ``maxwell2_d_Ns_per_m``
                   d3) in parallel with each element
``stiffening``     k1 grows with deformation: k1 + p6·Δq⁺                 ``stiffening_p6_N_per_m2``
``drive_ripple``   sprocket speed ripple locked to a gear ratio:          ``ripple_amplitude``, ``ripple_ratio``
                   v_drive·(1 + a·sin(2π·ratio·f_rot·t)), f_rot = f_z/z
``pitch_pattern``  pitch deviations repeating every c links (mold          ``pitch_deviation_m``, ``pitch_cavities``
                   cavities): the engaged link's pitch error
                   δ·cos(2π·k/c) shifts the drive's tooth position
``meshing_impact`` an impulse at each tooth engagement, growing with       ``impact_N_s_per_m_s``
                   speed: J = a·v per engagement
``stribeck``       friction rises at low speed: μ + dμ·exp(−(v/v_s)²)     ``stribeck_dmu``, ``stribeck_v_s_m_s``
``fixed_ripple``   a drive speed ripple at a fixed frequency in Hz (not   ``fixed_ripple_amplitude``, ``fixed_ripple_hz``
                   locked to any order; outside the diagnosis' catalog,
                   for virtual rigs that test "unexplained")
=================  =====================================================  ==========================================
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.special import i0e

from .drive import reference_speed, reference_travel
from .params import EffectParams

CATALOG = ("maxwell2", "stiffening", "drive_ripple", "pitch_pattern", "meshing_impact", "stribeck")
"""The effects the loop closing (``jaxchain close-loop``) considers."""

ALL_EFFECTS = CATALOG + ("fixed_ripple",)

MATERIAL_EFFECTS = ("maxwell2", "stiffening")
"""Effects of the element law: seen in hysteresis tests as well as in runs."""

EFFECT_FIELDS = {
    "maxwell2": ("maxwell2_k_N_per_m", "maxwell2_d_Ns_per_m"),
    "stiffening": ("stiffening_p6_N_per_m2",),
    "drive_ripple": ("ripple_amplitude", "ripple_ratio"),
    "pitch_pattern": ("pitch_deviation_m", "pitch_cavities"),
    "meshing_impact": ("impact_N_s_per_m_s",),
    "stribeck": ("stribeck_dmu", "stribeck_v_s_m_s"),
    "fixed_ripple": ("fixed_ripple_amplitude", "fixed_ripple_hz"),
}
"""The parameters (fields of :class:`EffectParams`) of each effect."""

EFFECT_SCALE = {
    "maxwell2_k_N_per_m": 1.0e5, "maxwell2_d_Ns_per_m": 1.0e7, "stiffening_p6_N_per_m2": 1.0e8,
    "ripple_amplitude": 1.0e-2, "ripple_ratio": 1.0, "pitch_deviation_m": 1.0e-4, "pitch_cavities": 1.0,
    "impact_N_s_per_m_s": 1.0, "stribeck_dmu": 0.05, "stribeck_v_s_m_s": 0.02,
    "fixed_ripple_amplitude": 1.0e-2, "fixed_ripple_hz": 1.0,
}
"""Natural magnitude of each effect parameter (SI), the step scale of fits."""


def check_effects(effects) -> frozenset[str]:
    """The static set of switched-on effects, checked against the catalog."""
    names = frozenset(effects)
    unknown = names - set(ALL_EFFECTS)
    if unknown:
        raise ValueError(f"unknown effect(s) {sorted(unknown)}; the catalog has {list(ALL_EFFECTS)}")
    return names


IMPACT_CONCENTRATION = 20.0
"""κ of the engagement pulse exp(κ(cos 2πf − 1)): about 1/25 of the tooth period wide."""


def _ripple(phase, phase_rate, amplitude_m):
    """Offset A(1 − cos ψ) (m) and its rate A·ψ'·sin ψ (m/s)."""
    return amplitude_m * (1.0 - jnp.cos(phase)), amplitude_m * phase_rate * jnp.sin(phase)


def drive_motion(effects: frozenset[str], e: EffectParams, t, speed_m_s, pitch_m, teeth):
    """Extra offset (m) and speed (m/s) of the sprocket's tooth position from the drive effects.

    ``drive_ripple``: the sprocket speed is ω(1 + a·sin ψ) with ψ = ratio·θ_ref
    (θ_ref the sprocket's reference angle), so the chain gains
    (z·p/2π)(a/ratio)(1 − cos ψ). ``fixed_ripple``: ψ = 2π·f·t, amplitude
    a·v_n/(2πf). ``pitch_pattern``: the engaged link's pitch error
    δ·cos(2πk/c) accumulates to δ·(c/2π)·sin(2π·X_ref/(c·p)) (smoothed over
    the engagement). Each offset's rate is its exact time derivative.
    """
    offset = speed = 0.0
    travel, v_ref = reference_travel(t, speed_m_s), reference_speed(t, speed_m_s)
    if "drive_ripple" in effects:
        theta = 2.0 * jnp.pi * travel / (teeth * pitch_m)
        rate = 2.0 * jnp.pi * v_ref / (teeth * pitch_m)
        amp = teeth * pitch_m / (2.0 * jnp.pi) * e.ripple_amplitude / e.ripple_ratio
        o, s = _ripple(e.ripple_ratio * theta, e.ripple_ratio * rate, amp)
        offset, speed = offset + o, speed + s
    if "fixed_ripple" in effects:
        w = 2.0 * jnp.pi * e.fixed_ripple_hz
        o, s = _ripple(w * t, w, e.fixed_ripple_amplitude * speed_m_s / w)
        offset, speed = offset + o, speed + s
    if "pitch_pattern" in effects:
        c = e.pitch_cavities
        psi = 2.0 * jnp.pi * travel / (c * pitch_m)
        offset = offset + e.pitch_deviation_m * c / (2.0 * jnp.pi) * jnp.sin(psi)
        speed = speed + e.pitch_deviation_m * jnp.cos(psi) * v_ref / pitch_m
    return offset, speed


def impact_force(e: EffectParams, t, speed_m_s, pitch_m):
    """``meshing_impact``: the fluctuating force (N) of an impulse J = a·v_n at each tooth engagement.

    A zero-mean pulse train J·f_z·(g(f) − 1), g(f) = exp(κ(cos 2πf − 1))/i0e(κ)
    (unit mean), f the fraction of the current tooth; its mean J·f_z is a
    steady pull that the drive's tension takes up, so it is left out.
    """
    nu = reference_travel(t, speed_m_s) / pitch_m
    k = IMPACT_CONCENTRATION
    pulse = jnp.exp(k * (jnp.cos(2.0 * jnp.pi * nu) - 1.0)) / i0e(k) - 1.0
    return e.impact_N_s_per_m_s * speed_m_s * reference_speed(t, speed_m_s) / pitch_m * pulse


def stribeck_rise(e: EffectParams, speed_m_s):
    """``stribeck``: the friction coefficient's rise dμ·exp(−(v/v_s)²) at link speed v (m/s)."""
    return e.stribeck_dmu * jnp.exp(-jnp.square(speed_m_s / e.stribeck_v_s_m_s))

"""The drive sprocket: speed ramp, rigid reference travel and the polygon effect (MODEL.md 5).

The sprocket turns at ω(t) = ω_n·r(t), ω_n = 2π·v_n/(z·p), with the ramp
r(t) = smoothstep(t / 1 s).  The tight strand enters it at
v_c = ω·R_z·cos φ, φ = (θ mod 2π/z) − π/z.  Over one tooth the chain advances
exactly one pitch, so the imposed travel X(t) = ∫v_c dt is the rigid
reference travel X_ref(t) = v_n·∫r dt plus a bounded, tooth-periodic offset
δ(φ) — the only part the stepper needs, which keeps float32 precise.
"""

from __future__ import annotations

import jax.numpy as jnp

RAMP_S = 1.0
"""Duration of the drive's run-up from rest to nominal speed, s."""


def pitch_radius(pitch_m, teeth):
    """Pitch-circle radius R_z = p / (2 sin(π/z)) in m."""
    return pitch_m / (2.0 * jnp.sin(jnp.pi / teeth))


def meshing_frequency(speed_m_s, pitch_m):
    """Tooth-engagement frequency f_z = v_n / p in Hz."""
    return speed_m_s / pitch_m


def sprocket_frequency(speed_m_s, pitch_m, teeth):
    """Sprocket rotation frequency f_s = f_z / z in Hz."""
    return meshing_frequency(speed_m_s, pitch_m) / teeth


def polygon_fluctuation(teeth):
    """Relative fluctuation of the chain speed at the sprocket, 1 − cos(π/z) (as 2 sin²(π/2z), precise in float32)."""
    return 2.0 * jnp.sin(0.5 * jnp.pi / teeth) ** 2


def speed_ramp(t):
    """r(t): 3τ² − 2τ³ for τ = t/1 s in [0, 1], then 1."""
    tau = jnp.clip(t / RAMP_S, 0.0, 1.0)
    return tau * tau * (3.0 - 2.0 * tau)


def ramp_integral(t):
    """∫₀ᵗ r dt' in s: τ³ − τ⁴/2 (×1 s) during the ramp, then t − 0.5 s."""
    tau = jnp.clip(t / RAMP_S, 0.0, 1.0)
    return RAMP_S * (tau**3 - 0.5 * tau**4) + jnp.maximum(t - RAMP_S, 0.0)


def reference_speed(t, speed_m_s):
    """Speed of the rigid reference motion v_n·r(t), m/s."""
    return speed_m_s * speed_ramp(t)


def reference_travel(t, speed_m_s):
    """Travel of the rigid reference motion X_ref(t) = v_n·∫r dt, m."""
    return speed_m_s * ramp_integral(t)


def polygon_motion(t, speed_m_s, pitch_m, teeth):
    """Offset δ = X − X_ref (m) and speed v_c (m/s) the sprocket imposes at time t.

    With ν = X_ref/p teeth passed and its fraction f = ν − ⌊ν⌋,
    φ = (f − ½)·2π/z and δ = R_z (sin φ + sin(π/z)) − p·f, periodic in f.
    """
    half = jnp.pi / teeth
    radius = pitch_radius(pitch_m, teeth)
    nu = reference_travel(t, speed_m_s) / pitch_m
    frac = nu - jnp.floor(nu)
    phi = (2.0 * frac - 1.0) * half
    offset = radius * (jnp.sin(phi) + jnp.sin(half)) - pitch_m * frac
    omega = 2.0 * jnp.pi * speed_m_s / (teeth * pitch_m) * speed_ramp(t)
    return offset, omega * radius * jnp.cos(phi)


def polygon_speed(t, speed_m_s, pitch_m, teeth):
    """Speed of the tight strand entering the sprocket, v_c = ω·R_z·cos φ, m/s."""
    return polygon_motion(t, speed_m_s, pitch_m, teeth)[1]

"""The registry of model extensions: effects a real rig may show and the base model (MODEL.md) lacks.

Each effect is a declared, differentiable term of the same model with its own
parameters (fields of :class:`EffectParams`, SI units) and is *off* unless its
name is in the static set ``effects`` of the simulation
(:class:`jaxchain.stepper.StepperConfig`, :class:`fitting.tensile.TensileModel`):
with the set empty the model is exactly the base model and costs nothing extra.

=================  =====================================================  ==========================================
name               term                                                   parameters
=================  =====================================================  ==========================================
``maxwell2``       a second Maxwell arm (spring k3 in series with damper  ``maxwell2_k_N_per_m``,
                   d3) in parallel with each element                      ``maxwell2_d_Ns_per_m``
``stiffening``     k1 grows with deformation: k1 + p6·Δq⁺                 ``stiffening_p6_N_per_m2``
``drive_ripple``   sprocket speed ripple locked to a gear ratio:          ``ripple_amplitude``, ``ripple_ratio``
                   v_drive·(1 + a·sin(2π·ratio·f_rot·t)), f_rot = f_z/z
``pitch_pattern``  element rest lengths repeating every c links (mold     ``pitch_deviation_m``, ``pitch_phase_rad``,
                   cavities), pitch p + P(k), P(k) = Σ_h a_h·cos(2πhk/c  ``pitch_deviation2_m``, ``pitch_phase2_rad``,
                   + φ_h): the sprocket pulls one actual link per tooth   ``pitch_cavities``
``meshing_impact`` an impulse at each tooth engagement, growing with       ``impact_N_s_per_m_s``
                   speed: J = a·v per engagement
``stribeck``       friction rises at low speed: μ + dμ·exp(−(v/v_s)²)     ``stribeck_dmu``, ``stribeck_v_s_m_s``
``fixed_ripple``   a drive speed ripple at a fixed frequency in Hz (not   ``fixed_ripple_amplitude``,
                   locked to any order; outside the diagnosis' catalog,   ``fixed_ripple_hz``
                   for virtual rigs that test "unexplained")
=================  =====================================================  ==========================================

Each effect is one :class:`Effect` entry of :data:`REGISTRY`: its parameters
(units, natural scales, bounds), where it enters the model (``where``), the
chain term the stepper calls, its terms in the tensile model (material
effects), the residual signature that points to it, its starts, and which of
its parameters a fit moves and which are read off residual lines and held.
Adding an effect is one entry (:func:`register`), its term, and its fields in
:class:`jaxchain.params.EffectParams` (or a subclass of it).  The tables
:data:`CATALOG`, :data:`MATERIAL_EFFECTS`, :data:`EFFECT_FIELDS` and
:data:`EFFECT_SCALE` are read from the registry.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e

from .drive import polygon_motion, reference_speed, reference_travel
from .material import maxwell_arm_step, stiffening_k1
from .params import EffectParams


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One parameter of an effect: a field of :class:`EffectParams` (SI, unit in the name).

    Attributes:
        field: the field name; unit: its unit, in words; scale: its natural magnitude
            (the step scale of the spectral fits); lower, upper: physical bounds.
    """

    field: str
    unit: str
    scale: float
    lower: float = -math.inf
    upper: float = math.inf


@dataclasses.dataclass(frozen=True)
class TensileTerm:
    """How a material effect enters the element law of the chain and of the tensile model.

    Attributes:
        k1_extra: (strain (m), effect params) → addition to k1 (N/m), or None.
        arm_step: (arm force, strain_old, strain_new, dt, effect params) → arm force: a
            parallel element whose force adds to the element force (one state per effect), or None.
    """

    k1_extra: Callable | None = None
    arm_step: Callable | None = None


@dataclasses.dataclass(frozen=True)
class Effect:
    """One model extension.

    Attributes:
        name: the name in the static set ``effects``.
        where: ``"material"`` (the element law: chain and tensile test), ``"drive"`` (the
            sprocket's tooth position: ``chain_term`` gives its offset and rate), ``"force"``
            (a force on the held links), ``"friction"`` (a rise of μ).
        parameters: its parameters.
        chain_term: the function the chain stepper calls for it (:mod:`jaxchain.stepper`).
        tensile: its terms in the element law (material effects only).
        signature: the residual signature that points to it, in words.
        fitted: the parameters a fit moves; held: those read off a residual line and held.
        starts: starting values, one tuple per start: of ``fitted`` in SI (run-side effects), or in
            the material fit's units relative to the model the effect is added to
            (:mod:`fitting.material.extended`).
        slow_runs: fitted on the slow runs' band statistics (stick–slip), derivative-free.
        span: the full width of that grid search per fitted parameter.
        in_catalog: considered by the loop closing (``jaxchain close-loop``).
    """

    name: str
    where: str
    parameters: tuple[Parameter, ...]
    chain_term: Callable | None = None
    tensile: TensileTerm | None = None
    signature: str = ""
    fitted: tuple[str, ...] = ()
    held: tuple[str, ...] = ()
    starts: tuple[tuple[float, ...], ...] = ()
    slow_runs: bool = False
    span: tuple[float, ...] = ()
    in_catalog: bool = True

    @property
    def fields(self) -> tuple[str, ...]:
        """The names of its parameters (fields of :class:`EffectParams`)."""
        return tuple(p.field for p in self.parameters)


IMPACT_CONCENTRATION = 20.0
"""κ of the engagement pulse exp(κ(cos 2πf − 1)): about 1/25 of the tooth period wide."""


def _ripple(phase, phase_rate, amplitude_m):
    """Offset A(1 − cos ψ) (m) and its rate A·ψ'·sin ψ (m/s)."""
    return amplitude_m * (1.0 - jnp.cos(phase)), amplitude_m * phase_rate * jnp.sin(phase)


def ripple_motion(e: EffectParams, t, speed_m_s, pitch_m, teeth):
    """``drive_ripple``: the sprocket speed is ω(1 + a·sin ψ) with ψ = ratio·θ_ref (θ_ref the
    sprocket's reference angle), so the chain gains (z·p/2π)(a/ratio)(1 − cos ψ); (offset m, rate m/s)."""
    travel, v_ref = reference_travel(t, speed_m_s), reference_speed(t, speed_m_s)
    theta = 2.0 * jnp.pi * travel / (teeth * pitch_m)
    rate = 2.0 * jnp.pi * v_ref / (teeth * pitch_m)
    amp = teeth * pitch_m / (2.0 * jnp.pi) * e.ripple_amplitude / e.ripple_ratio
    return _ripple(e.ripple_ratio * theta, e.ripple_ratio * rate, amp)


def fixed_ripple_motion(e: EffectParams, t, speed_m_s, pitch_m, teeth):
    """``fixed_ripple``: ψ = 2π·f·t, amplitude a·v_n/(2πf); (offset m, rate m/s)."""
    w = 2.0 * jnp.pi * e.fixed_ripple_hz
    return _ripple(w * t, w, e.fixed_ripple_amplitude * speed_m_s / w)


def _pattern_terms(e: EffectParams, m):
    """The pattern's pitch error P(m) (m) of engagement m (mod c) and its sum C(m) = Σ_{j<m} P(j) (m).

    P(j) = Σ_h a_h·cos(2πhj/c + φ_h) over the harmonics h = 1, 2 of :func:`pitch_pattern_fields`; a
    harmonic with h ≡ 0 mod c is the pattern's mean and is dropped (the loop closes). Closed form of the
    sum: Σ_{j<m} cos(2πhj/c + φ) = sin(πhm/c)/sin(πh/c)·cos(πh(m − 1)/c + φ).
    """
    c = e.pitch_cavities
    value = total = jnp.zeros_like(m)
    for h, a, phase in ((1, e.pitch_deviation_m, e.pitch_phase_rad), (2, e.pitch_deviation2_m, e.pitch_phase2_rad)):
        g = jnp.sin(jnp.pi * h / c)
        alive = jnp.abs(g) > 1e-6
        value = value + jnp.where(alive, a * jnp.cos(2.0 * jnp.pi * h * m / c + phase), 0.0)
        total = total + jnp.where(alive, a * jnp.sin(jnp.pi * h * m / c) / jnp.where(alive, g, 1.0)
                                  * jnp.cos(jnp.pi * h * (m - 1.0) / c + phase), 0.0)
    return value, total


def pitch_motion(e: EffectParams, t, speed_m_s, pitch_m, teeth):
    """``pitch_pattern``: the sprocket pulls one actual link per tooth; (offset m, rate m/s).

    During tooth n (ν = X_ref/p teeth passed, n = ⌊ν⌋, m = n mod c) the chain travels the actual pitch
    p + P(m) of the element engaged, so the polygon's within-tooth travel w = p·f + δ(f)
    (:func:`jaxchain.drive.polygon_motion`) is stretched by (1 + P(m)/p) and the tooth position gains
    C(m) + P(m)·w/p, speed P(m)/p·v_c (:func:`_pattern_terms`). Elements keep their deformation law
    unchanged when displacements count from the actual rest positions (docs/close-loop.md).
    """
    nu = reference_travel(t, speed_m_s) / pitch_m
    n = jnp.floor(nu)
    c = e.pitch_cavities
    m = n - c * jnp.floor(n / c)
    value, total = _pattern_terms(e, m)
    polygon, v_c = polygon_motion(t, speed_m_s, pitch_m, teeth)
    within = pitch_m * (nu - n) + polygon
    return total + value * within / pitch_m, value * v_c / pitch_m


def pitch_pattern_fields(eps, pitch_m: float) -> dict[str, float]:
    """The ``pitch_pattern`` fields of a pattern of relative pitch deviations ``eps`` (c values, engagement
    order: the element the sprocket pulls in during tooth n after t = 0 is eps[n mod c]).

    The mean is removed (the loop closes); its discrete Fourier harmonics 1 and 2 give a_h = (2/c)·p·|E_h|
    (for h = c/2 half that) and φ_h = arg E_h, E_h = Σ_j eps_j·e^{−2πihj/c}. Exact for c ≤ 5; raises for
    a longer pattern with higher harmonics.
    """
    eps = np.asarray(eps, float)
    c = eps.size
    if not 2 <= c <= 8:
        raise ValueError(f"pitch pattern of {c} values: pitch_cavities must be 2…8")
    eps = eps - eps.mean()
    spectrum = np.fft.fft(eps)
    out = {"pitch_cavities": float(c)}
    for h, amp, phase in ((1, "pitch_deviation_m", "pitch_phase_rad"), (2, "pitch_deviation2_m", "pitch_phase2_rad")):
        e_h = spectrum[h % c] if 2 * h <= c else 0.0
        weight = 1.0 / c if 2 * h == c else 2.0 / c
        out[amp], out[phase] = float(weight * pitch_m * abs(e_h)), float(np.angle(e_h))
    left = [h for h in range(3, c // 2 + 1) if abs(spectrum[h]) > 1e-9 * np.sum(np.abs(eps))]
    if left:
        raise ValueError(f"pitch pattern {list(eps)} has harmonics {left} beyond the two the term carries")
    return out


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


def _maxwell2_arm(f_arm, strain_old, strain_new, dt_s, e: EffectParams):
    return maxwell_arm_step(f_arm, strain_old, strain_new, dt_s, e.maxwell2_k_N_per_m, e.maxwell2_d_Ns_per_m)


def _stiffening_k1(strain, e: EffectParams):
    return stiffening_k1(strain, e.stiffening_p6_N_per_m2)


REGISTRY: dict[str, Effect] = {}
"""Every effect by name, in catalog order (the order of rankings on ties)."""


def register(effect: Effect) -> Effect:
    """Add an effect to :data:`REGISTRY` (and to the tables read from it); returns it."""
    if effect.name in REGISTRY:
        raise ValueError(f"effect {effect.name!r} is registered already")
    REGISTRY[effect.name] = effect
    _refresh_tables()
    return effect


def unregister(name: str) -> None:
    """Remove an effect (for tests that register a toy effect)."""
    del REGISTRY[name]
    _refresh_tables()


CATALOG: tuple[str, ...] = ()
"""The effects the loop closing (``jaxchain close-loop``) considers."""

ALL_EFFECTS: tuple[str, ...] = ()
"""Every registered effect."""

MATERIAL_EFFECTS: tuple[str, ...] = ()
"""Effects of the element law: seen in hysteresis tests as well as in runs."""

EFFECT_FIELDS: dict[str, tuple[str, ...]] = {}
"""The parameters (fields of :class:`EffectParams`) of each effect."""

EFFECT_SCALE: dict[str, float] = {}
"""Natural magnitude of each effect parameter (SI), the step scale of fits."""


def _refresh_tables() -> None:
    """Rebuild the tables: the dicts in place, the tuples anew (code that must see an effect
    registered after it was imported reads ``effects.CATALOG`` or :data:`REGISTRY`)."""
    global CATALOG, ALL_EFFECTS, MATERIAL_EFFECTS
    CATALOG = tuple(n for n, e in REGISTRY.items() if e.in_catalog)
    ALL_EFFECTS = CATALOG + tuple(n for n, e in REGISTRY.items() if not e.in_catalog)
    MATERIAL_EFFECTS = tuple(n for n, e in REGISTRY.items() if e.where == "material")
    EFFECT_FIELDS.clear()
    EFFECT_FIELDS.update({n: e.fields for n, e in REGISTRY.items()})
    EFFECT_SCALE.clear()
    EFFECT_SCALE.update({p.field: p.scale for e in REGISTRY.values() for p in e.parameters})


def effects_where(effects, where: str) -> tuple[Effect, ...]:
    """The switched-on effects that enter at ``where``, in registry order."""
    return tuple(e for n, e in REGISTRY.items() if n in effects and e.where == where)


def check_effects(effects) -> frozenset[str]:
    """The static set of switched-on effects, checked against the registry."""
    names = frozenset(effects)
    unknown = names - set(REGISTRY)
    if unknown:
        raise ValueError(f"unknown effect(s) {sorted(unknown)}; the catalog has {list(ALL_EFFECTS)}")
    return names


def drive_motion(effects: frozenset[str], e: EffectParams, t, speed_m_s, pitch_m, teeth):
    """Extra offset (m) and speed (m/s) of the sprocket's tooth position: the sum of the
    switched-on drive effects' terms (:func:`ripple_motion`, :func:`pitch_motion`,
    :func:`fixed_ripple_motion`); each offset's rate is its exact time derivative."""
    offset = speed = 0.0
    for effect in effects_where(effects, "drive"):
        if effect.chain_term is not None:
            o, s = effect.chain_term(e, t, speed_m_s, pitch_m, teeth)
            offset, speed = offset + o, speed + s
    return offset, speed



def friction_rise(effects: frozenset[str], e: EffectParams, speed_m_s):
    """Rise of the friction coefficient at link speed v (m/s): the sum of the switched-on friction
    effects' terms (:func:`stribeck_rise`)."""
    rise = 0.0
    for effect in effects_where(effects, "friction"):
        if effect.chain_term is not None:
            rise = rise + effect.chain_term(e, speed_m_s)
    return rise


def held_force(effects: frozenset[str], e: EffectParams, t, speed_m_s, pitch_m):
    """Force (N) on the links the sprocket holds, shared in proportion to how firmly each is held: the
    sum of the switched-on force effects' terms (:func:`impact_force`)."""
    force = 0.0
    for effect in effects_where(effects, "force"):
        if effect.chain_term is not None:
            force = force + effect.chain_term(e, t, speed_m_s, pitch_m)
    return force

for _effect in (
    Effect("maxwell2", "material", (Parameter("maxwell2_k_N_per_m", "N/m", 1.0e5, 0.0),
                                    Parameter("maxwell2_d_Ns_per_m", "N·s/m", 1.0e7, 0.0)),
           chain_term=maxwell_arm_step, tensile=TensileTerm(arm_step=_maxwell2_arm),
           signature="the residual depends on the rate and drifts from cycle to cycle, or its loading–unloading "
                     "asymmetry changes with the rate (a second, slower or faster relaxation time)",
           fitted=("maxwell2_k_N_per_m", "maxwell2_d_Ns_per_m"),
           starts=tuple((0.5, 10.0**k) for k in range(-3, 4))),  # (k3/p1, τ3 s): one τ3 per decade, 1 ms … 1000 s
    Effect("stiffening", "material", (Parameter("stiffening_p6_N_per_m2", "N/m²", 1.0e8),),
           chain_term=stiffening_k1, tensile=TensileTerm(k1_extra=_stiffening_k1),
           signature="the residual grows with the force level (convex force–deformation curve), with the same "
                     "sign at all rates, and does not drift from cycle to cycle",
           fitted=("stiffening_p6_N_per_m2",),
           starts=((0.0,), (0.05,), (0.1,), (0.2,), (0.4,), (0.7,), (1.0,))),  # p6 in units of p1/Δq_max
    Effect("drive_ripple", "drive", (Parameter("ripple_amplitude", "1", 1.0e-2), Parameter("ripple_ratio", "1", 1.0)),
           chain_term=ripple_motion,
           signature="a line locked to the sprocket rotation f_z/z at an order that is no multiple of the teeth "
                     "(a gear stage turning at that ratio), seen at several speeds",
           fitted=("ripple_amplitude",), held=("ripple_ratio",), starts=((0.001,), (0.003,), (0.01,), (0.03,))),
    Effect("pitch_pattern", "drive", (Parameter("pitch_deviation_m", "m", 1.0e-4),
                                      Parameter("pitch_phase_rad", "rad", 1.0),
                                      Parameter("pitch_deviation2_m", "m", 1.0e-4),
                                      Parameter("pitch_phase2_rad", "rad", 1.0),
                                      Parameter("pitch_cavities", "1", 1.0, 2.0, 8.0)),
           chain_term=pitch_motion,
           signature="a line locked to the meshing frequency at a fraction k/c (c = 2…8 links per mold pattern), "
                     "seen at several speeds",  # the phases and the second harmonic: held at 0 (PSDs hardly see them)
           fitted=("pitch_deviation_m",), held=("pitch_cavities",),
           starts=((1e-5,), (3e-5,), (1e-4,), (3e-4,))),
    Effect("meshing_impact", "force", (Parameter("impact_N_s_per_m_s", "N·s/(m/s)", 1.0),),
           chain_term=impact_force,
           signature="the integer meshing harmonics 2·f_z, 3·f_z, … above the model, more so at higher speed",
           fitted=("impact_N_s_per_m_s",), starts=((0.3,), (1.0,), (3.0,), (10.0,), (30.0,))),
    Effect("stribeck", "friction", (Parameter("stribeck_dmu", "1", 0.05), Parameter("stribeck_v_s_m_s", "m/s", 0.02)),
           chain_term=stribeck_rise,
           signature="the slow runs (≤ 0.08 m/s) of a steady-sliding rail vibrate broadband above the model "
                     "(stick–slip from a falling friction at low speed)",
           fitted=("stribeck_dmu", "stribeck_v_s_m_s"), starts=((0.1, 0.05),), slow_runs=True, span=(0.2, 0.09)),
    Effect("fixed_ripple", "drive", (Parameter("fixed_ripple_amplitude", "1", 1.0e-2),
                                     Parameter("fixed_ripple_hz", "Hz", 1.0)),
           chain_term=fixed_ripple_motion, in_catalog=False,  # the close loop's nuisance for a fixed line
           fitted=("fixed_ripple_amplitude",), held=("fixed_ripple_hz",)),
):
    register(_effect)

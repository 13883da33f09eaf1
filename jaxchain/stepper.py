"""The explicit chain stepper: one step of the whole chain, and ``lax.scan`` over steps.

Scheme (per step of length h, all links at once, variants in the last axis):

1. loop positions s = (s₀ + X_ref(t) + u) mod L decide each link's section
   properties (:mod:`jaxchain.layout`);
2. forces at the start of the step: elements F_i − F_{i−1}, friction,
   drive coupling, brake;
3. velocities by a linearly implicit Euler step: the velocity-dependent forces
   (regularised friction, the drive's damper) enter through their Jacobian,
   v' = v + h·f / (m + h·C), so the stiff stick regime of tanh(v/v_ε) costs
   no stability;
4. displacements u' = u + h·(v' − v_ref) (semi-implicit, symplectic in the
   elastic part);
5. element forces by the exact exponential Zener update over the step.

Positions are displacements u from the rigid reference motion (the drive's
mean travel), so float32 resolves the link stretch.  State arrays have shape
(segments, variants).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .drive import polygon_motion, reference_speed, reference_travel
from .effects import check_effects, drive_motion, effects_where, friction_rise, held_force
from .friction import (
    friction_coefficient,
    load_friction,
    load_per_metre,
    normal_force,
    pressing_force,
    regularised_friction,
)
from .layout import section_properties
from .material import SERIES_LIMIT, elastic_strain, element_step, maxwell_arm_step, stiffening_k1, zener_step
from .model import ChainModel
from .params import ModelParams, ZenerParams
from .sensor import filter_step, logger_filter


@dataclasses.dataclass(frozen=True)
class StepperConfig:
    """Static settings of one simulation (they fix the shape of the computation, not its values).

    The time step is not among them: it comes as a :class:`TimeStep` of traced values, so a
    new parameter value, which may need another step, never recompiles.

    Attributes:
        field_every: record the full force/speed fields every this many samples (0: never).
        energy: accumulate the work of drive, friction and dampers (diagnostics).
        checkpoint_samples: recompute each sample's steps in reverse-mode autodiff
            (``jax.checkpoint``) instead of storing them: memory per sample, not per step.
        step_bound: 0: a sample's steps run as a loop of the TimeStep's traced count (a
            while loop: forward-mode autodiff, which every fit uses, but not reverse mode);
            n > 0: as a scan of n steps, those beyond the TimeStep's count masked off
            (reverse mode needs a static count; n must be ≥ the count).
        link_axis: axis of the links in the state arrays: 0 for (segments, variants),
            fastest for many variants (the per-link work vectorises across them);
            1 for (variants, segments), fastest for a few.
        effects: names of the switched-on model extensions (:mod:`jaxchain.effects`);
            empty: the base model.
    """

    field_every: int = 0
    energy: bool = False
    link_axis: int = 0
    checkpoint_samples: bool = False
    step_bound: int = 0
    effects: frozenset[str] = frozenset()

    def __post_init__(self):
        object.__setattr__(self, "effects", check_effects(self.effects))


class TimeStep(NamedTuple):
    """The integration step of a run, as values of the compiled code (arguments, not constants).

    dt_s: step h, s, scalar; steps_per_sample: steps per sensor sample, int32 scalar;
    small_relaxation: h·k2/d2 < material.SERIES_LIMIT for every variant, bool scalar (the
    Zener update takes its series alone; see :func:`relaxation_is_small`); sos: the logger
    filter at the step rate 1/h, (sections, 6).
    """

    dt_s: jax.Array
    steps_per_sample: jax.Array
    small_relaxation: jax.Array
    sos: jax.Array

    @property
    def sections(self) -> int:
        """Sections of the logger filter (ChainState.filt has this many)."""
        return self.sos.shape[0]


def time_step(sample_rate_hz: float, dt_s: float, steps_per_sample: int, small_relaxation: bool,
              dtype) -> TimeStep:
    """A :class:`TimeStep` of the given values (h and the filter in ``dtype``)."""
    return TimeStep(jnp.asarray(dt_s, dtype), jnp.asarray(steps_per_sample, jnp.int32),
                    jnp.asarray(small_relaxation, bool), jnp.asarray(logger_filter(sample_rate_hz, dt_s), dtype))


DRIVE_BLOCK = 8
"""Steps whose drive terms are computed at once, vectorised and apart from the per-link work (computed in
the step, XLA fuses them into the per-link kernel and evaluates the polygon's sine for every link; a block
of 8 amortises their small kernels as well as the whole sample did when the step count was static)."""


class ChainState(NamedTuple):
    """State of B variants of an n-segment chain.

    u: displacement from the rigid reference motion, m, (n, B) (or (B, n), see
    StepperConfig.link_axis); v: speed, m/s; force: element tensile force, N;
    strain: element elastic strain E(Δq) per link, m;
    filt: logger filter delay states, (S, 2, B); accel: filtered tracked-link
    acceleration, m/s², (B,); step: steps taken (scalar int);
    first_bad, bad_link: first sample with a non-finite value and the segment
    where it appeared, −1 while finite, (B,); work: accumulated work of drive,
    friction and dampers, J, (3, B) (zeros unless energy is on); arm2: force of
    the ``maxwell2`` effect's second arm, N, shaped like ``force`` (part of it;
    zeros unless that effect is on).
    """

    u: jax.Array
    v: jax.Array
    force: jax.Array
    strain: jax.Array
    filt: jax.Array
    accel: jax.Array
    step: jax.Array
    first_bad: jax.Array
    bad_link: jax.Array
    work: jax.Array
    arm2: jax.Array


def initial_state(model: ChainModel, batch: int, sections: int, dtype, link_axis: int = 0) -> ChainState:
    """At rest, unstretched (Δq = 0, F = 0)."""
    shape = (model.segments, batch) if link_axis == 0 else (batch, model.segments)
    z = jnp.zeros(shape, dtype)
    minus = -jnp.ones((batch,), jnp.int32)
    return ChainState(z, z, z, z, jnp.zeros((sections, 2, batch), dtype), jnp.zeros((batch,), dtype),
                      jnp.zeros((), jnp.int32), minus, minus, jnp.zeros((3, batch), dtype), z)


def relaxation_is_small(p: ModelParams, dt_s: float) -> bool:
    """Whether h·k2/d2 < SERIES_LIMIT for all variants (d2 ≥ p3 since F⁺ ≥ 0, p5 ≥ 0)."""
    m = p.material
    x = dt_s * np.asarray(m.p2_N_per_m, float) * np.asarray(p.stiffness_scale, float) / np.asarray(m.p3_Ns_per_m, float)
    return bool(np.all(np.asarray(m.p3_Ns_per_m) > 0) and np.all(np.asarray(m.p5_s_per_m) >= 0)
                and np.all(x < SERIES_LIMIT))


def scaled_material(p: ModelParams) -> ZenerParams:
    """The material law with the stiffness variant applied (p1, p2, p4 scaled)."""
    m, s = p.material, p.stiffness_scale
    return ZenerParams(m.p1_N_per_m * s, m.p2_N_per_m * s, m.p3_Ns_per_m, m.p4_per_m * s, m.p5_s_per_m)


class _Loads(NamedTuple):
    mass: jax.Array          # segment mass with goods, kg
    force: jax.Array         # explicit force at the start of the step, N
    damping: jax.Array       # Jacobian −∂f/∂v of the velocity-dependent forces, N·s/m
    friction: jax.Array      # friction + brake force, N (for the energy account)
    friction_damping: jax.Array
    drive: jax.Array         # drive coupling force, N
    drive_damping: jax.Array


class VariantTerms(NamedTuple):
    """What a step needs of each variant alone, shaped like the parameter leaves ((B,), (B, 1) or scalars).

    Computed apart from the per-link work (:func:`variant_constants` once per run,
    :func:`drive_terms` for all steps of a sample at once), so that the compiled
    step does not evaluate, say, the polygon effect's sine for every link.
    """

    material: ZenerParams    # the material law with the stiffness variant applied
    load_term: jax.Array     # H·w of the friction coefficient
    goods_kg: jax.Array      # goods mass on a carry-strand segment, kg
    k_drive: jax.Array       # K·k_D, N/m
    c_drive: jax.Array       # K·c_D, N·s/m


class DriveTerms(NamedTuple):
    """The rigid reference motion and the sprocket's imposed motion at a time t (per variant)."""

    travel: jax.Array        # X_ref(t), m
    offset: jax.Array        # tooth position δ minus X_ref, with the drive effects, m
    speed: jax.Array         # v_c, with the drive effects, m/s
    impact: jax.Array        # the meshing_impact effect's force, N (0 when off)
    ref_speed_mid: jax.Array  # reference speed at t + h/2, m/s


def variant_constants(model: ChainModel, p: ModelParams) -> VariantTerms:
    """The per-variant constants of a run."""
    K = model.segment_links
    load_term = load_friction(p.friction, load_per_metre(p.run.load_kg, model.rig.carry_length_m))
    return VariantTerms(scaled_material(p), load_term, p.run.load_kg * model.goods_per_kg_load,
                        K * p.drive.k_D_N_per_m, K * p.drive.c_D_Ns_per_m)


def drive_terms(model: ChainModel, p: ModelParams, t, h, effects: frozenset[str] = frozenset()) -> DriveTerms:
    """The drive's per-variant terms at times t (s; any shape broadcasting against the leaves), step h (s)."""
    run = p.run
    offset, v_c = polygon_motion(t, run.speed_m_s, model.rig.pitch_m, run.teeth)
    extra_offset, extra_speed = drive_motion(effects, p.effects, t, run.speed_m_s, model.rig.pitch_m, run.teeth)
    travel = reference_travel(t, run.speed_m_s)
    impact = held_force(effects, p.effects, t, run.speed_m_s, model.rig.pitch_m) + jnp.zeros_like(travel)
    return DriveTerms(travel, offset + extra_offset, v_c + extra_speed, impact,
                      reference_speed(t + 0.5 * h, run.speed_m_s))


def wrap(x, period):
    """x mod period for period > 0 (floor-based: ``jnp.mod`` lowers to a slow scalar fmod on CPU)."""
    return x - period * jnp.floor(x / period)


def per_link(values: np.ndarray, link_axis: int, dtype):
    """A per-segment constant (n,) shaped to broadcast against the state."""
    v = jnp.asarray(values, dtype)
    return v[:, None] if link_axis == 0 else v[None, :]


def segment_loads(model: ChainModel, p: ModelParams, c: VariantTerms, d: DriveTerms, u, v, force,
                  link_axis: int = 0, effects: frozenset[str] = frozenset()) -> _Loads:
    """Forces on every segment for displacements u, speeds v, element forces F, with the variants' terms c, d.

    Parameter leaves broadcast against the state: shape (B,) for link_axis 0, (B, 1) for 1.
    """
    L, P = model.length_m, model.pitch_m
    s0 = per_link(model.initial_position_m, link_axis, u.dtype)
    s = wrap(s0 + d.travel + u, L)
    bc = section_properties(model.layout, s)
    mass = model.mass_kg + bc["goods"] * c.goods_kg
    force_prev = jnp.take(force, model.prev_index, axis=link_axis)
    normal = normal_force(bc["rail"], mass, bc["slide_curvature_per_m"], P, pressing_force(force_prev, force))
    mu = friction_coefficient(p.friction, v, c.load_term)
    if effects_where(effects, "friction"):
        mu = mu + friction_rise(effects, p.effects, v)
    resist = mu * normal
    if model.layout.has_brake:
        resist = resist + bc["brake_N_per_m"] * P
    friction, friction_damping = regularised_friction(resist, v)
    k_drive = bc["drive"] * c.k_drive
    c_drive = bc["drive"] * c.c_drive
    drive = k_drive * (d.offset - u) + c_drive * (d.speed - v)
    if effects_where(effects, "force"):  # on the held links, in proportion to how firmly each is held
        held = bc["drive"] / jnp.sum(bc["drive"], axis=link_axis, keepdims=True)
        drive = drive + held * d.impact
    total = force - force_prev + friction + drive
    return _Loads(mass, total, friction_damping + c_drive, friction, friction_damping, drive, c_drive)


def chain_step(model: ChainModel, cfg: StepperConfig, ts: TimeStep, p: ModelParams, c: VariantTerms,
               d: DriveTerms, state: ChainState, small_relaxation: bool = False) -> ChainState:
    """Advance B variants by one step of ts.dt_s; ``d``: the drive terms at the step's start.

    ``small_relaxation`` (static): the Zener update takes its series φ alone (ts.small_relaxation holds).
    """
    h = ts.dt_s
    ax = cfg.link_axis
    loads = segment_loads(model, p, c, d, state.u, state.v, state.force, ax, cfg.effects)
    dv = h * loads.force / (loads.mass + h * loads.damping)
    v_new = state.v + dv
    u_new = state.u + h * (v_new - d.ref_speed_mid)
    dq = (jnp.take(u_new, model.next_index, axis=ax) - u_new) / model.segment_links
    strain_new = elastic_strain(dq)
    mat = c.material
    fx = p.effects
    k1_extra = stiffening_k1(dq, fx.stiffening_p6_N_per_m2) if "stiffening" in cfg.effects else 0.0
    if "maxwell2" in cfg.effects:  # the element force is the Zener solid's plus the second arm's (F⁺ of both)
        arm = functools.partial(maxwell_arm_step, k_N_per_m=fx.maxwell2_k_N_per_m, d_Ns_per_m=fx.maxwell2_d_Ns_per_m)
        f_zener, (arm2,) = element_step(state.force - state.arm2, (state.arm2,), state.strain, strain_new, h, mat,
                                        (arm,), small_relaxation, k1_extra)
        force_new = f_zener + arm2
    else:
        arm2 = state.arm2
        force_new = zener_step(state.force, state.strain, strain_new, h, mat, small_relaxation, k1_extra)
    tr = model.tracked
    filt, accel = filter_step(ts.sos, state.filt, jnp.take(dv, tr, axis=ax) / h)
    work = state.work
    if cfg.energy:
        v_mid = state.v + 0.5 * dv
        w_drive = jnp.sum((loads.drive - loads.drive_damping * dv) * v_mid, axis=ax)
        w_fric = jnp.sum((loads.friction - loads.friction_damping * dv) * v_mid, axis=ax)
        f_maxwell = state.force - (mat.p1_N_per_m + mat.p4_per_m * jnp.maximum(state.force, 0.0)) * state.strain
        d2 = mat.p3_Ns_per_m + mat.p5_s_per_m * jnp.maximum(state.force, 0.0)
        w_damp = jnp.sum(model.segment_links * f_maxwell**2 / d2, axis=ax)
        work = work + h * jnp.stack([w_drive, w_fric, w_damp])
    return ChainState(u_new, v_new, force_new, strain_new, filt, accel, state.step + 1,
                      state.first_bad, state.bad_link, work, arm2)


def _state_time(state: ChainState, h):
    return state.step.astype(state.u.dtype) * h


def record(model: ChainModel, p: ModelParams, state: ChainState, h, link_axis: int = 0,
           effects: frozenset[str] = frozenset()) -> dict[str, jax.Array]:
    """Sensor-rate outputs of a state, each shape (B,); h: the step, s (a float or a traced scalar)."""
    t = _state_time(state, h)
    ax = link_axis
    loads = segment_loads(model, p, variant_constants(model, p), drive_terms(model, p, t, h, effects), state.u,
                          state.v, state.force, ax, effects)
    # tractive force entering the drive: the element one blend width ahead of the
    # inlet (outside the held links), interpolated between its two neighbours
    P, n = model.pitch_m, model.segments
    q = (model.rig.drive_inlet_m - model.layout.blend_m - model.initial_position_m[0] - 0.5 * P
         - reference_travel(t, p.run.speed_m_s)) / P
    q = wrap(jnp.ravel(q), n)
    i0 = jnp.floor(q).astype(jnp.int32)
    w = q - i0

    def element(i):
        idx = i[None, :] if ax == 0 else i[:, None]
        return jnp.take_along_axis(state.force, idx % n, axis=ax).ravel()

    f0, f1 = element(i0), element(i0 + 1)
    return {
        "accel_m_s2": state.accel,
        "speed_m_s": jnp.take(state.v, model.tracked, axis=ax),
        "drive_force_N": jnp.sum(loads.drive, axis=ax),
        "inlet_force_N": (1.0 - w) * f0 + w * f1,
    }


def _check_finite(state: ChainState, sample, link_axis: int) -> ChainState:
    bad = ~jnp.isfinite(state.u) | ~jnp.isfinite(state.v) | ~jnp.isfinite(state.force)
    any_bad = jnp.any(bad, axis=link_axis)
    new = any_bad & (state.first_bad < 0)
    first = jnp.where(new, sample, state.first_bad)
    link = jnp.where(new, jnp.argmax(bad, axis=link_axis).astype(jnp.int32), state.bad_link)
    return state._replace(first_bad=first, bad_link=link)


def energies(model: ChainModel, p: ModelParams, state: ChainState, h,
             link_axis: int = 0) -> dict[str, jax.Array]:
    """Kinetic and elastic energy of a state, J, each (B,) (elastic: exact for p4 = p5 = 0)."""
    t = _state_time(state, h)
    mass = segment_loads(model, p, variant_constants(model, p), drive_terms(model, p, t, h), state.u, state.v,
                         state.force, link_axis).mass
    mat = scaled_material(p)
    k1 = mat.p1_N_per_m + mat.p4_per_m * jnp.maximum(state.force, 0.0)
    f_maxwell = state.force - k1 * state.strain
    elastic = model.segment_links * (0.5 * k1 * state.strain**2 + 0.5 * f_maxwell**2 / mat.p2_N_per_m)
    kinetic = 0.5 * mass * state.v**2
    return {"kinetic_J": jnp.sum(kinetic, axis=link_axis), "elastic_J": jnp.sum(elastic, axis=link_axis)}


def advance(model: ChainModel, cfg: StepperConfig, ts: TimeStep, p: ModelParams, state: ChainState,
            first_sample, blocks: int) -> tuple[ChainState, dict[str, jax.Array]]:
    """Advance by ``blocks`` sensor samples; traceable and jit-able in ``ts``, ``p`` and ``state``.

    Args:
        ts: the time step (traced values: a new step reuses the compiled code).
        p: parameters with leaves of shape (B,) or scalars.
        state: the state at sample ``first_sample`` (a traced int is fine).
        blocks: samples to add (a multiple of cfg.field_every when fields are on).

    Returns:
        (state, outputs): the :func:`record` channels, each (blocks, B); with
        fields, 'force_N' and 'speed_field_m_s' of shape (blocks/field_every, n, B).
    """
    h, M = ts.dt_s, ts.steps_per_sample
    c = variant_constants(model, p)
    leaf_ndim = max(jnp.ndim(x) for x in jax.tree_util.tree_leaves(p))

    def drive_at(step):  # the drive terms at the start of step(s) ``step``, shaped (...,) + the leaves'
        t = step.astype(state.u.dtype) * h
        return drive_terms(model, p, jnp.reshape(t, jnp.shape(t) + (1,) * leaf_ndim), h, cfg.effects)

    def sample_steps(st, small):
        if not cfg.step_bound:  # while loops of the traced count, the drive terms a block of steps at once
            def block(j, s):  # the sample's steps j·D … min(M, (j + 1)·D) − 1
                d = drive_at(s.step + jnp.arange(DRIVE_BLOCK, dtype=s.step.dtype))

                def one_step(i, s):
                    return chain_step(model, cfg, ts, p, c, jax.tree_util.tree_map(lambda x: x[i], d), s, small)

                return jax.lax.fori_loop(0, jnp.minimum(DRIVE_BLOCK, M - j * DRIVE_BLOCK), one_step, s)

            return jax.lax.fori_loop(0, -(-M // DRIVE_BLOCK), block, st)

        def masked_step(s, x):  # a static count for reverse mode: steps beyond the sample's count change nothing
            i, d = x
            new = chain_step(model, cfg, ts, p, c, d, s, small)
            return jax.tree_util.tree_map(lambda a, b: jnp.where(i < ts.steps_per_sample, a, b), new, s), None

        # the drive terms of the bound's steps at once: a scan input, not fused into the per-link work
        i = jnp.arange(cfg.step_bound, dtype=st.step.dtype)
        return jax.lax.scan(masked_step, st, (i, drive_at(st.step + i)))[0]

    def run(small, st):
        def one_sample(st, k):
            st = _check_finite(sample_steps(st, small), k + 1, cfg.link_axis)
            return st, record(model, p, st, h, cfg.link_axis, cfg.effects)

        if cfg.checkpoint_samples:
            one_sample = jax.checkpoint(one_sample)
        samples = jnp.asarray(first_sample, jnp.int32) + jnp.arange(blocks, dtype=jnp.int32)
        if not cfg.field_every:
            return jax.lax.scan(one_sample, st, samples)

        def one_frame(st, ks):
            st, rec = jax.lax.scan(one_sample, st, ks)
            return st, (rec, st.force, st.v)

        st, (recs, forces, speeds) = jax.lax.scan(one_frame, st, samples.reshape(-1, cfg.field_every))
        recs = jax.tree_util.tree_map(lambda r: r.reshape((-1,) + r.shape[2:]), recs)
        return st, {**recs, "force_N": forces, "speed_field_m_s": speeds}

    # the series φ where h·k2/d2 is small (every real chain), the exact ones else: one branch per call
    return jax.lax.cond(ts.small_relaxation, lambda st: run(True, st), lambda st: run(False, st), state)


def simulate_records(model: ChainModel, cfg: StepperConfig, ts: TimeStep, p: ModelParams, batch: int,
                     samples: int, dtype) -> dict[str, jax.Array]:
    """All sensor-rate channels of B variants from rest, one traceable scan (for gradients).

    Args:
        ts: the time step; for reverse-mode autodiff give cfg.step_bound ≥ ts.steps_per_sample.
        p: leaves shaped (B,) for link_axis 0, (B, 1) for link_axis 1.

    Returns:
        the :func:`record` channels, each (samples, B), the first at t = 0.
    """
    state = initial_state(model, batch, ts.sections, dtype, cfg.link_axis)
    first = record(model, p, state, ts.dt_s, cfg.link_axis, cfg.effects)
    _, rec = advance(model, cfg, ts, p, state, 0, samples - 1)
    return {k: jnp.concatenate([first[k][None], rec[k]]) for k in rec}

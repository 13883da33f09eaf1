"""The tensile-test model of a chain sample and a virtual testing machine.

The sample is n_s links in series, massless at test rates (MODEL.md 2): every
element sees Δq = D/n_s for the crosshead displacement D and carries the
measured force F.  The force follows the conveyor model's own material law,
:func:`jaxchain.material.zener_step`, stepped over the measured samples with
the displacement moving linearly between them.  That update freezes k1 and d2
at the step start: it is exact for the standard linear solid (p4 = p5 = 0) but
only first-order accurate in the step when they depend on the force, which at
rig-baseline's sample intervals costs up to 2.2 N RMS on the 1000 N tests.
:func:`force_step` therefore combines one full and two half steps (local
Richardson extrapolation), second order, under 0.006 N RMS on the same tests,
without sub-stepping the record.

**Material effects** (:data:`jaxchain.effects.MATERIAL_EFFECTS`) are switched
on by a static set ``effects`` with their parameters in a
:class:`jaxchain.params.EffectParams`; with ``effects`` empty every function
here computes exactly (bit for bit) what it computed before effects existed.

- ``maxwell2``: a second Maxwell arm (spring k3 in series with damper d3,
  ``maxwell2_k_N_per_m``, ``maxwell2_d_Ns_per_m``) in parallel with each
  element's Zener solid.  The element force is F = F_z + F_arm; the arm's force
  is a second state, advanced by :func:`jaxchain.material.maxwell_arm_step`,
  0 at the start.
- ``stiffening``: k1 + p6·Δq⁺ (``stiffening_p6_N_per_m2``), through
  ``zener_step(..., k1_extra=stiffening_k1(Δq, p6))``.  The strain E(Δq) that
  the model carries has the same positive part as Δq (E = Δq in tension,
  E < 0 in compression), so Δq⁺ is taken as E⁺.

**Decision: the force-dependent coefficients k1 = p1 + p4·F⁺ and
d2 = p3 + p5·F⁺ use the element's total force F = F_z + F_arm** (MODEL.md 2:
"F⁺ … is the element's own current tensile force (the force the element
transmits: where a model extension adds an arm in parallel, F is the
element's total force)"; the independent generator of rig-example says the
same).  The step is :func:`jaxchain.material.element_step`, the one the chain
stepper uses too.  The combined state (F_z, F_arm) is advanced by the same
step doubling as :func:`force_step` (one full and two half steps,
2·half − full), which keeps the update second-order accurate (the stiffening
coefficient, frozen at the step start like F⁺, is corrected as the
force-dependent ones are).

The virtual testing machine drives the same model at a constant crosshead
rate, reverses at f_max and f_min for a number of cycles, and records the
displacement and force with noise, in the form of :class:`HysteresisTest`;
it accepts ``effects`` too, so that synthetic data with an effect the fit is
not told about can be made.

SI units throughout.  :func:`sample_force` and :func:`virtual_tensile_test`
switch float64 on inside; the traced building blocks (:func:`element_strain`,
:func:`force_step`, :func:`force_history`) follow the dtype of their inputs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from jaxchain.effects import EFFECT_FIELDS, REGISTRY, check_effects, effects_where
from jaxchain.material import elastic_strain, element_step, zener_step
from jaxchain.params import EffectParams, ZenerParams

from .hysteresis_data import HysteresisTest

SMOOTHING_METHODS = ("ramps", "savgol", "none")
"""Ways to prepare the measured displacement before it drives the model
(:func:`drive_displacement`)."""

SAVGOL_WINDOW = 31
"""Savitzky–Golay window in samples (``smoothing="savgol"``)."""

SAVGOL_ORDER = 3
"""Savitzky–Golay polynomial order (``smoothing="savgol"``)."""


def element_strain(displacement_m, sample_links: int):
    """E(Δq) of each element for the sample's displacement; Δq = D/n_s.

    Args:
        displacement_m: crosshead displacement D in m, shape (..., n).
        sample_links: n_s.

    Returns:
        E in m, shape (..., n).
    """
    return elastic_strain(jnp.asarray(displacement_m) / sample_links)


def force_step(force, strain_old, strain_new, dt_s, mat: ZenerParams):
    """Sample force after one interval in which the strain moves linearly.

    ``2·(two half steps) − (one full step)`` of :func:`jaxchain.material.zener_step`:
    the leading O(dt²) local error of the frozen coefficients cancels, so the
    update is second-order accurate; it stays exact where ``zener_step`` is
    (p4 = p5 = 0), and ``dt = 0`` with constant strain leaves the force unchanged.

    Args:
        force: F at the start, N, shape (...).
        strain_old, strain_new: element strain E at the start and end, m, shape (...).
        dt_s: interval in s, broadcastable to (...).
        mat: Zener_M parameters (SI).

    Returns:
        F at the end, N, shape (...).
    """
    full = zener_step(force, strain_old, strain_new, dt_s, mat)
    strain_mid = 0.5 * (strain_old + strain_new)
    half = zener_step(force, strain_old, strain_mid, 0.5 * dt_s, mat)
    half = zener_step(half, strain_mid, strain_new, 0.5 * dt_s, mat)
    return 2.0 * half - full


def material_effects(effects) -> frozenset[str]:
    """The static set of switched-on effects, checked: only effects of the element law.

    Raises:
        ValueError: an unknown name, or an effect that does not enter the element law
            (``where != "material"`` in :data:`jaxchain.effects.REGISTRY`: a tensile test has no drive or friction).
    """
    names = check_effects(effects)
    other = {n for n in names if REGISTRY[n].where != "material"}
    if other:
        material = [n for n, e in REGISTRY.items() if e.where == "material"]
        raise ValueError(f"the tensile model has only the material effects {material}; got {sorted(other)}")
    return names


def _arms(effects: frozenset[str]) -> tuple[Callable, ...]:
    """The arm steps of the switched-on effects with a parallel element (one force state each), in registry order."""
    terms = (e.tensile for e in effects_where(effects, "material"))
    return tuple(t.arm_step for t in terms if t is not None and t.arm_step is not None)


def _element_step(state, strain_old, strain_new, dt_s, mat: ZenerParams, effects: frozenset[str],
                  fx: EffectParams):
    """One frozen-coefficient step of the element state (F_z, F_arm…): :func:`jaxchain.material.element_step`
    with the registry's tensile terms (F⁺ of the coefficients is the total force)."""
    f_z, *arms = state
    k1_extra = 0.0
    for e in effects_where(effects, "material"):
        if e.tensile is not None and e.tensile.k1_extra is not None:
            k1_extra = k1_extra + e.tensile.k1_extra(strain_old, fx)
    steps = tuple(functools.partial(_arm_step, step, fx) for step in _arms(effects))
    f_z, arms = element_step(f_z, tuple(arms), strain_old, strain_new, dt_s, mat, steps, k1_extra=k1_extra)
    return (f_z, *arms)


def _arm_step(step: Callable, fx: EffectParams, force, strain_old, strain_new, dt_s):
    """A registry arm step with the effect parameters bound (the form :func:`jaxchain.material.element_step` takes)."""
    return step(force, strain_old, strain_new, dt_s, fx)


def element_state_step(state, strain_old, strain_new, dt_s, mat: ZenerParams, effects: frozenset[str],
                       effect_params: EffectParams):
    """:func:`force_step` for an element with material effects: state (F_z, F_arm) after one interval.

    The same step doubling, ``2·(two half steps) − (one full step)``, applied to
    the combined state; the element force is F_z + F_arm, and the
    force-dependent coefficients use it (module docstring).

    Args:
        state: (F_z, F_arm…) at the start, N, each shape (...): the Zener solid's force
            and one force per switched-on parallel element (``maxwell2``'s arm).
        strain_old, strain_new: element strain E at the start and end, m, shape (...).
        dt_s: interval in s, broadcastable to (...).
        mat: Zener_M parameters (SI).
        effects: switched-on material effects (static, :func:`material_effects`).
        effect_params: their parameters (SI).

    Returns:
        (F_z, F_arm…) at the end, N.
    """
    full = _element_step(state, strain_old, strain_new, dt_s, mat, effects, effect_params)
    strain_mid = 0.5 * (strain_old + strain_new)
    half = _element_step(state, strain_old, strain_mid, 0.5 * dt_s, mat, effects, effect_params)
    half = _element_step(half, strain_mid, strain_new, 0.5 * dt_s, mat, effects, effect_params)
    return tuple(2.0 * h - f for h, f in zip(half, full))


def _effect_shape(effects: frozenset[str], fx: EffectParams) -> tuple[int, ...]:
    """Broadcast shape of the parameters of the switched-on effects."""
    shapes = [jnp.shape(getattr(fx, f)) for n in sorted(effects) for f in EFFECT_FIELDS[n]]
    return jnp.broadcast_shapes(*shapes) if shapes else ()


def force_history(mat: ZenerParams, dt_s, strain_m, effects=frozenset(), effect_params: EffectParams | None = None):
    """Sample force over a record driven by a piecewise-linear strain, F(0) = 0.

    A ``lax.scan`` of :func:`force_step` over the samples (of
    :func:`element_state_step` when material effects are on).
    Padding a record with ``dt = 0`` and constant strain leaves its force
    unchanged, so records of different lengths can share one array.

    Args:
        mat: Zener_M parameters (SI); leaves scalars or broadcastable to (...).
        dt_s: sample intervals, shape (..., n − 1).
        strain_m: element strain E at the samples (:func:`element_strain`), shape (..., n).
        effects: switched-on material effects, a static set (``()``: the base
            model, computed exactly as without this argument).
        effect_params: their parameters (SI; default :class:`EffectParams`, which change nothing).

    Returns:
        Element (= sample) force in N, F_z + F_arm, shape (..., n).
    """
    strain_m = jnp.asarray(strain_m)
    dt_s = jnp.asarray(dt_s)
    effects = material_effects(effects)
    if effects:
        return _force_history_effects(mat, dt_s, strain_m, effects,
                                      EffectParams() if effect_params is None else effect_params)

    def step(carry, x):
        force, strain_old = carry
        dt, strain_new = x
        force = force_step(force, strain_old, strain_new, dt, mat)
        return (force, strain_new), force

    force0 = jnp.zeros(jnp.broadcast_shapes(strain_m.shape[:-1], jnp.shape(mat.p1_N_per_m)), strain_m.dtype)
    xs = (jnp.moveaxis(dt_s, -1, 0), jnp.moveaxis(strain_m[..., 1:], -1, 0))
    _, forces = jax.lax.scan(step, (force0, strain_m[..., 0]), xs)
    return jnp.concatenate([force0[..., None], jnp.moveaxis(forces, 0, -1)], axis=-1)


def _force_history_effects(mat: ZenerParams, dt_s, strain_m, effects: frozenset[str], fx: EffectParams):
    """:func:`force_history` with material effects: a scan of :func:`element_state_step`."""

    def step(carry, x):
        state, strain_old = carry
        dt, strain_new = x
        state = element_state_step(state, strain_old, strain_new, dt, mat, effects, fx)
        return (state, strain_new), sum(state[1:], state[0])

    shape = jnp.broadcast_shapes(strain_m.shape[:-1], jnp.shape(mat.p1_N_per_m), _effect_shape(effects, fx))
    force0 = jnp.zeros(shape, strain_m.dtype)
    xs = (jnp.moveaxis(dt_s, -1, 0), jnp.moveaxis(strain_m[..., 1:], -1, 0))
    state0 = (force0,) * (1 + len(_arms(effects)))
    _, forces = jax.lax.scan(step, (state0, jnp.broadcast_to(strain_m[..., 0], shape)), xs)
    return jnp.concatenate([force0[..., None], jnp.moveaxis(forces, 0, -1)], axis=-1)


def _as_float64(tree):
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), tree)


def sample_force(mat: ZenerParams, time_s, displacement_m, sample_links: int, effects=frozenset(),
                 effect_params: EffectParams | None = None) -> np.ndarray:
    """Predicted force of an n_s-link sample driven by a crosshead displacement.

    The test starts unstretched (F = 0); D moves linearly between samples.

    Args:
        mat: Zener_M parameters (SI).
        time_s: sample times, shape (n,).
        displacement_m: crosshead displacement D in m, shape (..., n).
        sample_links: n_s.
        effects, effect_params: switched-on material effects and their
            parameters (:func:`force_history`).

    Returns:
        Force in N, shape (..., n).
    """
    effects = material_effects(effects)
    with jax.enable_x64(True):
        mat = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), mat)
        dt = jnp.diff(jnp.asarray(time_s, jnp.float64))
        strain = element_strain(jnp.asarray(displacement_m, jnp.float64), sample_links)
        if not effects:
            return np.asarray(force_history(mat, dt, strain))
        fx = _as_float64(EffectParams() if effect_params is None else effect_params)
        return np.asarray(force_history(mat, dt, strain, effects, fx))


# --------------------------------------------------------------------------- displacement


def _ramp_fit(time_s: np.ndarray, displacement_m: np.ndarray, knots_s: np.ndarray) -> np.ndarray:
    """Least-squares continuous piecewise-linear curve with the given knots (the
    first at the first sample) and D = 0 at the first knot, at the samples, shape (n,)."""
    eye = np.eye(knots_s.size)
    basis = np.stack([np.interp(time_s, knots_s, eye[k]) for k in range(1, knots_s.size)], axis=1)
    # normal equations: the Gram matrix of hat functions is tridiagonal and well conditioned
    return basis @ np.linalg.solve(basis.T @ basis, basis.T @ displacement_m)


def _zigzag_extrema(values: np.ndarray, threshold: float) -> list[int]:
    """Indices of the alternating extrema of a curve that rises first.

    An extremum counts once the curve has moved back from it by ``threshold``.
    """
    extrema: list[int] = []
    best, rising = 0, True
    for i, v in enumerate(values):
        if v > values[best] if rising else v < values[best]:
            best = i
        elif abs(values[best] - v) > threshold:
            extrema.append(best)
            best, rising = i, not rising
    return extrema


def crosshead_ramps(time_s: np.ndarray, displacement_m: np.ndarray) -> np.ndarray:
    """Knot times of the crosshead's piecewise-linear motion, fitted to a record.

    The testing machine moves at a constant rate and reverses (DATA.md), so D is
    continuous and piecewise linear in time, and 0 at the start of the test
    (the first sample).  The reversals are found on a moving average of D
    (alternating extrema that the curve leaves by a quarter of its range), then
    the knot times are refined by least squares of the continuous
    piecewise-linear fit (variable projection: the knot values are the linear
    least-squares solution for given knot times).

    Args:
        time_s: shape (n,), increasing.
        displacement_m: measured D, shape (n,).

    Returns:
        Knot times including the first and last sample time, shape (K,).
    """
    n = time_s.size
    width = max(3, n // 200) | 1
    smooth = np.convolve(np.pad(displacement_m, width // 2, mode="edge"), np.ones(width) / width, mode="valid")
    threshold = 0.25 * float(np.ptp(smooth))
    inner = time_s[_zigzag_extrema(smooth, threshold)]
    if inner.size == 0:
        return np.array([time_s[0], time_s[-1]])
    bounds = np.concatenate([[time_s[0]], inner, [time_s[-1]]])
    half_gap = 0.5 * np.diff(bounds)
    lower = inner - 0.5 * half_gap[:-1]
    upper = inner + 0.5 * half_gap[1:]

    noise = max(float(np.std(np.diff(displacement_m, 2))) / np.sqrt(6.0), 1e-12 * float(np.ptp(displacement_m)))

    def residual(inner_s: np.ndarray) -> np.ndarray:  # in units of the noise, shape (n,)
        knots = np.concatenate([[time_s[0]], inner_s, [time_s[-1]]])
        return (_ramp_fit(time_s, displacement_m, knots) - displacement_m) / noise

    dt = float(np.median(np.diff(time_s)))
    # lsmr, not the SVD of "exact": same knots (to 1e-7 s), 7× faster where OpenBLAS threads compete for the cores
    fit = least_squares(residual, inner, bounds=(lower, upper), x_scale=dt, diff_step=1e-3 * dt / np.abs(inner).max(),
                        tr_solver="lsmr")
    return np.concatenate([[time_s[0]], fit.x, [time_s[-1]]])


def ramp_displacement(time_s: np.ndarray, displacement_m: np.ndarray) -> np.ndarray:
    """The continuous piecewise-linear least-squares fit of D, 0 at the first
    sample, with knots at the crosshead reversals (:func:`crosshead_ramps`), at
    the sample times, shape (n,)."""
    return _ramp_fit(time_s, displacement_m, crosshead_ramps(time_s, displacement_m))


def drive_displacement(test: HysteresisTest, smoothing: str = "ramps") -> np.ndarray:
    """The displacement that drives the tensile model, from the measured one.

    Args:
        test: one tensile test.
        smoothing: ``"ramps"`` — the crosshead's piecewise-linear motion fitted
            to the record (:func:`ramp_displacement`); ``"savgol"`` — a
            Savitzky–Golay filter (``SAVGOL_WINDOW`` samples, order
            ``SAVGOL_ORDER``); ``"none"`` — the measured values.

    Returns:
        D in m, shape (n,).
    """
    if smoothing == "ramps":
        return ramp_displacement(test.time_s, test.displacement_m)
    if smoothing == "savgol":
        window = min(SAVGOL_WINDOW, test.n_samples - 1 + test.n_samples % 2)  # odd, ≤ n
        return savgol_filter(test.displacement_m, window, min(SAVGOL_ORDER, window - 1))
    if smoothing == "none":
        return test.displacement_m
    raise ValueError(f"smoothing must be one of {SMOOTHING_METHODS}, got {smoothing!r}")


# --------------------------------------------------------------------------- testing machine


@functools.partial(jax.jit, static_argnames=("sample_links", "samples", "ticks", "effects"))
def _machine_chunk(state, mat, rate, f_min, f_max, reversals_total, tick_s, sample_links, samples, ticks,
                   effects=frozenset(), effect_params=None):
    """``samples`` samples of the machine at ``ticks`` control ticks per sample.

    The force state is F (no effects) or (F_z, F_arm…); the controller watches
    the element force F_z + ΣF_arm.
    """

    def total(force):
        return sum(force[1:], force[0]) if effects else force

    def tick(carry, _):
        disp, force, direction, reversals = carry
        disp_new = disp + direction * rate * tick_s
        strain_old, strain_new = element_strain(disp, sample_links), element_strain(disp_new, sample_links)
        if effects:
            force = element_state_step(force, strain_old, strain_new, tick_s, mat, effects, effect_params)
        else:
            force = force_step(force, strain_old, strain_new, tick_s, mat)
        f = total(force)
        turn = ((direction > 0) & (f >= f_max)) | ((direction < 0) & (f <= f_min))
        reversals = reversals + turn
        direction = jnp.where(turn, -direction, direction)
        direction = jnp.where(reversals >= reversals_total, 0.0, direction)
        return (disp_new, force, direction, reversals), None

    def sample(carry, _):
        carry, _ = jax.lax.scan(tick, carry, None, length=ticks)
        return carry, (carry[0], total(carry[1]), carry[3])

    return jax.lax.scan(sample, state, None, length=samples)


def virtual_tensile_test(
    mat: ZenerParams,
    sample_links: int,
    rate_m_per_s: float,
    f_min_N: float,
    f_max_N: float,
    sample_interval_s: float,
    cycles: int = 5,
    force_noise_N: float = 0.0,
    displacement_noise_m: float = 0.0,
    seed: int = 0,
    test_id: str | None = None,
    ticks_per_sample: int = 8,
    max_samples: int = 1_000_000,
    effects=frozenset(),
    effect_params: EffectParams | None = None,
) -> HysteresisTest:
    """A cyclic tensile test on a virtual testing machine, with known parameters.

    The crosshead starts at D = 0 with the sample unstretched and moves at
    ``rate_m_per_s``; the controller reverses it when the force reaches
    ``f_max_N`` (loading) or ``f_min_N`` (unloading), checking every
    ``sample_interval_s / ticks_per_sample``.  The test ends at f_min after
    ``cycles`` load–unload cycles.  The recorded displacement and force carry
    independent Gaussian noise.

    Args:
        mat: Zener_M parameters (SI) of the sample's links.
        sample_links: n_s.
        rate_m_per_s: crosshead rate, > 0.
        f_min_N, f_max_N: reversal forces, f_min < f_max.
        sample_interval_s: recording interval.
        cycles: load–unload cycles.
        force_noise_N, displacement_noise_m: standard deviations of the noise.
        seed: of the noise.
        test_id: name; default from rate and f_max as in the example data.
        ticks_per_sample: control ticks per recorded sample.
        max_samples: bound on the record length.
        effects: material effects switched on in the sample (static set, subset
            of :data:`jaxchain.effects.MATERIAL_EFFECTS`; default none: the base model).
        effect_params: their parameters (SI; default :class:`EffectParams`).

    Returns:
        The test, in the form :func:`fitting.load_hysteresis` returns.
    """
    if not (rate_m_per_s > 0 and sample_interval_s > 0 and f_min_N < f_max_N and cycles >= 1):
        raise ValueError("need rate_m_per_s > 0, sample_interval_s > 0, f_min_N < f_max_N and cycles ≥ 1")
    effects = material_effects(effects)
    chunk = 4096
    with jax.enable_x64(True):
        mat = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), mat)
        force0 = (jnp.float64(0.0),) * (1 + len(_arms(effects))) if effects else jnp.float64(0.0)
        extra = {"effects": effects, "effect_params": _as_float64(EffectParams() if effect_params is None
                                                                   else effect_params)} if effects else {}
        state = (jnp.float64(0.0), force0, jnp.float64(1.0), jnp.int32(0))
        disp, force, reversals = [np.zeros(1)], [np.zeros(1)], [np.zeros(1, np.int32)]
        total = 0
        while reversals[-1][-1] < 2 * cycles:
            if total >= max_samples:
                raise ValueError(f"the test did not finish {cycles} cycles within {max_samples} samples")
            state, (d, f, r) = _machine_chunk(
                state, mat, rate_m_per_s, f_min_N, f_max_N, 2 * cycles, sample_interval_s / ticks_per_sample,
                sample_links=sample_links, samples=chunk, ticks=ticks_per_sample, **extra,
            )
            disp.append(np.asarray(d))
            force.append(np.asarray(f))
            reversals.append(np.asarray(r))
            total += chunk
    disp_all, force_all, rev_all = np.concatenate(disp), np.concatenate(force), np.concatenate(reversals)
    n = int(np.argmax(rev_all >= 2 * cycles)) + 1
    rng = np.random.default_rng(seed)
    return HysteresisTest(
        test_id=test_id or f"r{rate_m_per_s * 1e3:g}_f{f_max_N:g}",
        rate_m_per_s=float(rate_m_per_s),
        f_min_N=float(f_min_N),
        f_max_N=float(f_max_N),
        time_s=np.arange(n) * sample_interval_s,
        displacement_m=disp_all[:n] + displacement_noise_m * rng.standard_normal(n),
        force_N=force_all[:n] + force_noise_N * rng.standard_normal(n),
    )

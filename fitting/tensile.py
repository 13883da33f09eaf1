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

The virtual testing machine drives the same model at a constant crosshead
rate, reverses at f_max and f_min for a number of cycles, and records the
displacement and force with noise, in the form of :class:`HysteresisTest`.

SI units throughout.  :func:`sample_force` and :func:`virtual_tensile_test`
switch float64 on inside; the traced building blocks (:func:`element_strain`,
:func:`force_step`, :func:`force_history`) follow the dtype of their inputs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from jaxchain.material import elastic_strain, zener_step
from jaxchain.params import ZenerParams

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


def force_history(mat: ZenerParams, dt_s, strain_m):
    """Sample force over a record driven by a piecewise-linear strain, F(0) = 0.

    A ``lax.scan`` of :func:`force_step` over the samples.
    Padding a record with ``dt = 0`` and constant strain leaves its force
    unchanged, so records of different lengths can share one array.

    Args:
        mat: Zener_M parameters (SI); leaves scalars or broadcastable to (...).
        dt_s: sample intervals, shape (..., n − 1).
        strain_m: element strain E at the samples (:func:`element_strain`), shape (..., n).

    Returns:
        Force in N, shape (..., n).
    """
    strain_m = jnp.asarray(strain_m)
    dt_s = jnp.asarray(dt_s)

    def step(carry, x):
        force, strain_old = carry
        dt, strain_new = x
        force = force_step(force, strain_old, strain_new, dt, mat)
        return (force, strain_new), force

    force0 = jnp.zeros(jnp.broadcast_shapes(strain_m.shape[:-1], jnp.shape(mat.p1_N_per_m)), strain_m.dtype)
    xs = (jnp.moveaxis(dt_s, -1, 0), jnp.moveaxis(strain_m[..., 1:], -1, 0))
    _, forces = jax.lax.scan(step, (force0, strain_m[..., 0]), xs)
    return jnp.concatenate([force0[..., None], jnp.moveaxis(forces, 0, -1)], axis=-1)


def sample_force(mat: ZenerParams, time_s, displacement_m, sample_links: int) -> np.ndarray:
    """Predicted force of an n_s-link sample driven by a crosshead displacement.

    The test starts unstretched (F = 0); D moves linearly between samples.

    Args:
        mat: Zener_M parameters (SI).
        time_s: sample times, shape (n,).
        displacement_m: crosshead displacement D in m, shape (..., n).
        sample_links: n_s.

    Returns:
        Force in N, shape (..., n).
    """
    with jax.enable_x64(True):
        mat = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), mat)
        dt = jnp.diff(jnp.asarray(time_s, jnp.float64))
        strain = element_strain(jnp.asarray(displacement_m, jnp.float64), sample_links)
        return np.asarray(force_history(mat, dt, strain))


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


@functools.partial(jax.jit, static_argnames=("sample_links", "samples", "ticks"))
def _machine_chunk(state, mat, rate, f_min, f_max, reversals_total, tick_s, sample_links, samples, ticks):
    """``samples`` samples of the machine at ``ticks`` control ticks per sample."""

    def tick(carry, _):
        disp, force, direction, reversals = carry
        disp_new = disp + direction * rate * tick_s
        force = force_step(
            force, element_strain(disp, sample_links), element_strain(disp_new, sample_links), tick_s, mat
        )
        turn = ((direction > 0) & (force >= f_max)) | ((direction < 0) & (force <= f_min))
        reversals = reversals + turn
        direction = jnp.where(turn, -direction, direction)
        direction = jnp.where(reversals >= reversals_total, 0.0, direction)
        return (disp_new, force, direction, reversals), None

    def sample(carry, _):
        carry, _ = jax.lax.scan(tick, carry, None, length=ticks)
        return carry, (carry[0], carry[1], carry[3])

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

    Returns:
        The test, in the form :func:`fitting.load_hysteresis` returns.
    """
    if not (rate_m_per_s > 0 and sample_interval_s > 0 and f_min_N < f_max_N and cycles >= 1):
        raise ValueError("need rate_m_per_s > 0, sample_interval_s > 0, f_min_N < f_max_N and cycles ≥ 1")
    chunk = 4096
    with jax.enable_x64(True):
        mat = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), mat)
        state = (jnp.float64(0.0), jnp.float64(0.0), jnp.float64(1.0), jnp.int32(0))
        disp, force, reversals = [np.zeros(1)], [np.zeros(1)], [np.zeros(1, np.int32)]
        total = 0
        while reversals[-1][-1] < 2 * cycles:
            if total >= max_samples:
                raise ValueError(f"the test did not finish {cycles} cycles within {max_samples} samples")
            state, (d, f, r) = _machine_chunk(
                state, mat, rate_m_per_s, f_min_N, f_max_N, 2 * cycles, sample_interval_s / ticks_per_sample,
                sample_links=sample_links, samples=chunk, ticks=ticks_per_sample,
            )
            disp.append(np.asarray(d))
            force.append(np.asarray(f))
            reversals.append(np.asarray(r))
            total += chunk
    disp_all, force_all, rev_all = (np.concatenate(a) for a in (disp, force, reversals))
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

"""Linear stability of steady sliding: does friction-induced vibration grow or decay?

The chain is linearised about its quasi-static steady sliding state
(:func:`jaxchain.linear.steady_states`: every segment at nominal speed v_n,
Maxwell arms relaxed, tension rising by the friction of each segment) with the
layout frozen at the steady positions, as for the natural frequencies.  The
state is (u, v, F) per segment, 3n in all, and its continuous-time equations
are those of the stepper (:mod:`jaxchain.stepper`) without the time
discretisation:

    u̇ = v − v_n
    m v̇ = F_i − F_{i−1} + F_friction(v, F) − K k_D w_D u − K c_D w_D v
    Ḟ = (k2/d2)(k1 E(Δq) − F) + (k1 + k2) s(Δq) Δq̇,  Δq = Δq₀ + (u_{i+1} − u_i)/K

with k1 = p1 + p4 F⁺, d2 = p3 + p5 F⁺ at the element's current force and the
friction F_friction = −μ(|v|, w) N tanh(v/v_ε), μ = μ0 + G|v| + H w, whose
normal force N includes the capstan term of slide bends (it depends on F).
``jax.jacfwd`` gives the Jacobian A; its eigenvalues λ decide: max Re λ > 0
means a small disturbance of steady sliding grows as e^{Re λ t}.

For v_n ≫ v_ε the friction's speed derivative is −G·N per segment: a friction
coefficient that falls with speed (G < 0) is a negative damper against the
material damping of the Maxwell arms, the drive's damper and the rest of the
friction.  :func:`critical_gradients` finds, by bisection on G, the gradient
where the least damped mode crosses into growth.  The steady state is
recomputed for every G (μ(v_n) and so the tension change with it).

Two findings this linearisation adds to :func:`jaxchain.linear.natural_frequencies`
(docs/experiments.md):

* the friction's dependence on tension in the slide bends (N grows with
  T̄·P/R) couples force to friction dynamically and lowers the first mode of
  the 9 m rig from 3.6 to 2.9 Hz; the simulated resonance sweep peaks there;
* a reduced model (K ≥ 4) has spurious modes near its cut-off whose
  tension-localised variants this analysis finds unstable first (at
  G ≈ −0.05 instead of −0.065 for K = 4); the simulation does not show them.
  Pass ``max_frequency_hz=50`` to consider only the band a reduced model
  resolves; the full model and K = 2 then give the same G_crit.

References:
    Strobel, Sumpf, Bartsch: Influences on dynamic behavior of sliding chain
    conveyors. Vibroengineering Procedia 2018 (negative friction gradients give
    much larger vibration amplitudes).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .friction import friction_force, load_per_metre, normal_force, pressing_force, slip
from .layout import section_properties
from .linear import _batched_params, steady_states
from .material import elastic_strain, tangent_scale, zener_coefficients
from .model import ChainModel
from .params import ModelParams
from .stepper import scaled_material

__all__ = ["bisect_sign_change", "critical_gradient", "critical_gradients", "eigenvalues", "friction_force",
           "growth_rate", "growth_rates", "jacobian", "modal_frequencies", "single_threaded_blas",
           "stability_eigenvalues", "vibration_growth_rates"]


def _frozen_layout(model: ChainModel, positions_m: np.ndarray) -> dict[str, np.ndarray]:
    bc = section_properties(model.layout, jnp.asarray(positions_m))
    return {k: np.broadcast_to(np.asarray(v, float), positions_m.shape).copy() for k, v in bc.items()}


def _rhs(model: ChainModel, x, q: ModelParams, st: dict, bc: dict):
    """Time derivative of the deviation x = (δu, δv, δF) from the steady state, shape (3n,)."""
    n, K, P = model.segments, model.segment_links, model.pitch_m
    nxt, prv = jnp.asarray(model.next_index), jnp.asarray(model.prev_index)
    du, dv, dF = x[:n], x[n:2 * n], x[2 * n:]
    v = q.run.speed_m_s + dv
    force = st["force_N"] + dF
    dq = st["dq_m"] + (jnp.take(du, nxt) - du) / K
    dq_rate = (jnp.take(v, nxt) - v) / K
    k1, k2, d2 = zener_coefficients(force, scaled_material(q))
    force_rate = k2 / d2 * (k1 * elastic_strain(dq) - force) + (k1 + k2) * tangent_scale(dq) * dq_rate
    force_prev = jnp.take(force, prv)
    mass = st["mass_kg"]
    normal = normal_force(bc["rail"], mass, bc["slide_curvature_per_m"], P, pressing_force(force_prev, force))
    fr = q.friction
    load_per_m = load_per_metre(q.run.load_kg, model.rig.carry_length_m)
    friction = friction_force(v, normal, fr.mu0, fr.G_s_per_m, fr.H_m_per_N, load_per_m)
    friction = friction - bc["brake_N_per_m"] * P * slip(v)
    drive = -bc["drive"] * K * (q.drive.k_D_N_per_m * du + q.drive.c_D_Ns_per_m * dv)
    accel = (force - force_prev + friction + drive) / mass
    return jnp.concatenate([dv, accel, force_rate])


@functools.lru_cache(maxsize=16)
def _jacobian_fn(model: ChainModel):
    def jac(q, st, bc):
        x0 = jnp.zeros(3 * model.segments, jnp.float64)
        return jax.jacfwd(lambda x: _rhs(model, x, q, st, bc))(x0)
    return jax.jit(jac)


def _steady(model: ChainModel, p: ModelParams):
    """Batched steady states and the (scalar-leaf) parameters of each variant."""
    q, batch = _batched_params(p)
    st = steady_states(model, q)
    return q, batch, st


def _jacobian_of(model: ChainModel, q: ModelParams, st: dict, b: int, bc: dict) -> np.ndarray:
    qb = jax.tree_util.tree_map(lambda x: float(np.asarray(x)[b]), q)
    stb = {"force_N": st["force_N"][:, b], "dq_m": st["dq_m"][:, b], "mass_kg": st["mass_kg"][:, b]}
    with jax.enable_x64(True):
        args = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), (qb, stb, bc))
        return np.asarray(_jacobian_fn(model)(*args))


def jacobian(model: ChainModel, p: ModelParams, variant: int = 0) -> np.ndarray:
    """Continuous-time Jacobian ∂ẋ/∂x of x = (u, v, F) about steady sliding, shape (3n, 3n).

    Rows and columns: displacements (m), speeds (m/s), element forces (N) of the n segments.
    """
    q, _, st = _steady(model, p)
    return _jacobian_of(model, q, st, variant, _frozen_layout(model, st["position_m"]))


def stability_eigenvalues(model: ChainModel, p: ModelParams, variant: int = 0) -> np.ndarray:
    """Eigenvalues λ (1/s) of the linearised steady sliding, sorted by decreasing real part, shape (3n,).

    Oscillatory modes come as pairs Re λ ± i·2πf; Re λ > 0 grows.
    """
    lam = eigenvalues(jacobian(model, p, variant))
    return lam[np.argsort(-lam.real)]


_OPENBLAS_THREADS = (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                     ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                     ("openblas_get_num_threads", "openblas_set_num_threads"))


@contextlib.contextmanager
def single_threaded_blas():
    """Run the enclosed code with every loaded OpenBLAS on one thread (best effort; restored after).

    Eigenvalues of a few-hundred-state matrix gain nothing from BLAS threads, and
    on a busy machine OpenBLAS's spinning threads made them 20–40× slower.
    """
    restore = []
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line})
    except OSError:
        paths = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, set_ in _OPENBLAS_THREADS:
            if hasattr(lib, get) and hasattr(lib, set_):
                before = int(getattr(lib, get)())
                getattr(lib, set_)(1)
                restore.append((getattr(lib, set_), before))
                break
    try:
        yield
    finally:
        for set_, before in restore:
            set_(before)


def eigenvalues(J: np.ndarray) -> np.ndarray:
    """Eigenvalues of a dense matrix (LAPACK geev, balanced), BLAS on one thread."""
    with single_threaded_blas():
        return np.linalg.eigvals(J)


def _growth(J: np.ndarray, max_frequency_hz: float | None) -> tuple[float, float]:
    lam = eigenvalues(J)
    if max_frequency_hz is not None:
        lam = lam[np.abs(lam.imag) <= 2 * np.pi * max_frequency_hz]
    i = int(np.argmax(lam.real))
    return float(lam.real[i]), float(abs(lam.imag[i]) / (2 * np.pi))


def growth_rates(model: ChainModel, p: ModelParams, max_frequency_hz: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Largest real part of the eigenvalues (1/s) and that mode's frequency (Hz) per variant, each (B,).

    ``max_frequency_hz``: consider only modes up to this frequency.  A reduced
    model (K ≥ 4) has spurious modes near its cut-off (wavelength of two
    segments) whose tension-localised variants the linearisation finds
    unstable first; the full model and K = 2 lose stability through the lowest
    mode (docs/experiments.md, "Stability map").
    """
    q, batch, st = _steady(model, p)
    bc = _frozen_layout(model, st["position_m"])
    out = np.array([_growth(_jacobian_of(model, q, st, b, bc), max_frequency_hz) for b in range(batch)])
    return out[:, 0], out[:, 1]


def growth_rate(model: ChainModel, p: ModelParams, max_frequency_hz: float | None = None) -> float:
    """Largest real part (1/s) of the eigenvalues of steady sliding: > 0 means vibration grows."""
    return float(growth_rates(model, p, max_frequency_hz)[0][0])


def modal_frequencies(model: ChainModel, p: ModelParams, modes: int = 5, variant: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (Hz) and decay rates −Re λ (1/s) of the lowest ``modes`` oscillatory modes.

    Unlike :func:`jaxchain.linear.natural_frequencies` (undamped, symmetric
    stiffness, Maxwell arms locked) these include the friction's dependence
    on tension in slide bends (the dynamic capstan coupling), friction and
    material damping; the capstan coupling lowers the first mode of the 9 m
    rig by about 20 %.
    """
    lam = stability_eigenvalues(model, p, variant)
    osc = lam[lam.imag > 1e-6]
    osc = osc[np.argsort(osc.imag)][:modes]
    return osc.imag / (2 * np.pi), -osc.real


def bisect_sign_change(fn, lo: np.ndarray, hi: np.ndarray, tol: float, max_iter: int = 60) -> np.ndarray:
    """Vectorised bisection for the root of fn (decreasing from > 0 at lo to < 0 at hi), shape (B,).

    ``fn`` maps an array of B abscissae to B values; where the bracket holds no
    sign change the result is NaN.
    """
    lo, hi = np.array(lo, float), np.array(hi, float)
    f_lo, f_hi = fn(lo), fn(hi)
    valid = (f_lo > 0) & (f_hi <= 0)
    for _ in range(max_iter):
        if np.all(hi - lo <= tol):
            break
        mid = 0.5 * (lo + hi)
        positive = fn(mid) > 0
        lo = np.where(positive, mid, lo)
        hi = np.where(positive, hi, mid)
    return np.where(valid, 0.5 * (lo + hi), np.nan)


def critical_gradients(model: ChainModel, p: ModelParams, *, bracket: tuple[float, float] = (-1.5, 0.5),
                       tol: float = 1e-3, max_frequency_hz: float | None = None, progress=None) -> np.ndarray:
    """The friction gradient G (s/m) at which steady sliding turns unstable, per variant, shape (B,).

    Below it (G more negative) the least damped mode grows; above it every
    mode decays.  Bisection on G within ``bracket`` to ``tol``; NaN where the
    bracket holds no crossing (stable or unstable throughout).
    ``max_frequency_hz``: as in :func:`growth_rates`.
    ``progress``: optional callable(iteration) called after each evaluation.
    """
    q, batch = _batched_params(p)
    calls = [0]

    def rate(G):
        qg = dataclasses.replace(q, friction=dataclasses.replace(q.friction, G_s_per_m=np.asarray(G, float)))
        r = growth_rates(model, qg, max_frequency_hz)[0]
        calls[0] += 1
        if progress is not None:
            progress(calls[0])
        return r

    lo = np.full(batch, float(bracket[0]))
    hi = np.full(batch, float(bracket[1]))
    return bisect_sign_change(rate, lo, hi, tol)


def critical_gradient(model: ChainModel, p: ModelParams, **kw) -> float:
    """:func:`critical_gradients` of a single variant, s/m."""
    return float(critical_gradients(model, p, **kw)[0])


def vibration_growth_rates(time_s: np.ndarray, speed_field_m_s: np.ndarray, early_s: tuple[float, float],
                           late_s: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Growth rate (1/s) of the chain's vibration in a simulation, per variant — the measured counterpart of Re λ.

    The vibration is the speed of every segment less the chain's mean speed at
    that instant; its RMS over all segments in two time windows gives
    ln(RMS_late / RMS_early) / (distance between the window centres).

    Args:
        time_s: frame times (frames,), e.g. ``SimulationResult.fields['time_s']``.
        speed_field_m_s: segment speeds (frames, n, B), ``fields['speed_m_s']``.

    Returns:
        (growth rate (B,), RMS per frame (frames, B)).
    """
    t = np.asarray(time_s, float)
    v = np.asarray(speed_field_m_s, float)
    rms = np.sqrt(np.mean((v - v.mean(axis=1, keepdims=True)) ** 2, axis=1))

    def window(lo, hi):
        w = (t >= lo) & (t < hi)
        return np.sqrt(np.mean(rms[w] ** 2, axis=0))

    dt = 0.5 * (late_s[0] + late_s[1]) - 0.5 * (early_s[0] + early_s[1])
    return np.log(window(*late_s) / window(*early_s)) / dt, rms

"""The tensile model extended by material effects, fitted jointly with p1–p5 (one compiled solver for all).

"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxchain.effects import EFFECT_FIELDS, REGISTRY
from jaxchain.params import EffectParams, ZenerParams

from .._lm import lm_scan
from ..hysteresis import DEFAULT_GUESS, HysteresisProblem, value_and_jacobian
from ..hysteresis import _as_vector as _vector
from ..hysteresis_uncertainty import cluster_robust_covariance, ramp_clusters
from ..select import bic
from ..tensile import force_history, material_effects

FIT_STARTS = 7
"""Starts of every candidate fit (the same number for all, so that all share one compiled solver;
each material effect of :data:`jaxchain.effects.REGISTRY` has this many)."""

_THETA_BOUND = 12.0
_P6_BOUNDS = (-0.9, 50.0)  # p6 in units of p1/Δq_max: k1 stays positive over the tested deformations
_PAD_BUCKET = 1024  # records are padded to a multiple of this: datasets of similar size share compiled code
_SI_FIELDS = tuple(f.name for f in dataclasses.fields(ZenerParams))

# =========================================================================== the extended model and its fit
#
# The fits use one parameter vector for every candidate set: θ = (θ1 … θ5, θk, θτ, θ6) with
# p = p_ref·e^θ for p1–p3, p = p_ref·θ for p4, p5 (≥ 0: a base model that compensates a missing
# effect can drive p5 to ~0, where e^θ would leave the Jacobian no gradient to climb back with),
# k3 = k_ref·e^θk, τ3 = τ_ref·e^θτ (d3 = k3·τ3), p6 = p6_ref·θ6, and the
# tensile model with both material effects switched on.  An effect that is not a candidate is held
# at its neutral value — k3 = 0 (the arm's force stays exactly 0) or p6 = 0 — which gives the base
# model's numbers exactly (tests/test_material_effects.py), and its parameters are frozen in the
# Levenberg–Marquardt step.  So every candidate fit of a dataset runs the same compiled code: on this
# 2-core machine compiling costs more than fitting.

_FIT_EFFECTS = frozenset(("maxwell2", "stiffening"))
_N_THETA = 8
_SLOTS = {"maxwell2": (5, 6), "stiffening": (7,)}


def _order(effects) -> tuple[str, ...]:
    """Effects in catalog order."""
    names = material_effects(effects)
    return tuple(e for e in REGISTRY if e in names)


def _active(effects: tuple[str, ...]) -> np.ndarray:
    """1 for the fitted entries of θ (p1–p5 and the switched-on effects' parameters), 0 for the frozen ones."""
    active = np.zeros(_N_THETA)
    active[:5] = 1.0
    for e in effects:
        active[list(_SLOTS[e])] = 1.0
    return active


def _unpack(theta, active, scales):
    """(ZenerParams, EffectParams) from θ (8,); ``active`` (8,) switches the effects (module comment).

    scales: p_ref (5, SI), k_ref, τ_ref, p6_ref.
    """
    base = scales[:5] * jnp.where(_LOG_SCALED, jnp.exp(theta[:5]), theta[:5])
    mat = ZenerParams(*(base[i] for i in range(5)))
    k3 = scales[5] * jnp.exp(theta[5])
    fx = EffectParams(maxwell2_k_N_per_m=active[5] * k3,
                      maxwell2_d_Ns_per_m=k3 * scales[6] * jnp.exp(theta[6]),  # > 0 even when k3 is off
                      stiffening_p6_N_per_m2=active[7] * scales[7] * theta[7])
    return mat, fx


def _params_at(theta: np.ndarray, effects: tuple[str, ...], scales: np.ndarray) -> tuple[ZenerParams, EffectParams]:
    """The parameters (Python floats, SI) at θ, with the effects not switched on at their defaults."""
    with jax.enable_x64(True):
        mat, fx = _unpack(jnp.asarray(theta, jnp.float64), jnp.asarray(_active(effects)),
                          jnp.asarray(scales, jnp.float64))
        mat = jax.tree_util.tree_map(float, mat)
        fx = jax.tree_util.tree_map(float, fx)
    default = EffectParams()
    keep = {}
    for e in _FIT_EFFECTS:
        for name in EFFECT_FIELDS[e]:
            keep[name] = getattr(fx if e in effects else default, name)
    return mat, dataclasses.replace(default, **keep)


def _residuals(theta, active, scales, dt, strain, force, mask):
    """Model minus measured force at every sample, 0 on padding, shape (T·n,)."""
    mat, fx = _unpack(theta, active, scales)
    return ((force_history(mat, dt, strain, _FIT_EFFECTS, fx) - force) * mask).ravel()


def _residuals_and_jacobian(theta, *args):
    return value_and_jacobian(_residuals, theta, *args)


_residuals_jit = jax.jit(_residuals)


@functools.partial(jax.jit, static_argnames=("lm_steps",))
def _lm_solve(theta0, active, lower, upper, scales, dt, strain, force, mask, *, lm_steps):
    """:func:`fitting._lm.lm_scan` from every start at once; the entries of θ with ``active`` = 0 do not move.

    Returns θ (S, 8), the sum of squared residuals (S,), and the residuals (M,)
    and Jacobian (M, 8) of the best start.
    """
    both = jax.vmap(lambda th: _residuals_and_jacobian(th, active, scales, dt, strain, force, mask))
    return lm_scan(both, theta0, steps=lm_steps, active=active, lower=lower, upper=upper)


@dataclasses.dataclass(frozen=True)
class _Arrays:
    """The padded problem (length a multiple of ``_PAD_BUCKET``) as float64 device arrays."""

    dt: jax.Array
    strain: jax.Array
    force: jax.Array
    mask: jax.Array
    n_samples: int
    shape: tuple[int, int]
    max_strain_m: float


def _arrays(problem: HysteresisProblem) -> _Arrays:
    _, dt, strain, force, mask = problem.arrays()
    n = strain.shape[1]
    extra = -n % _PAD_BUCKET
    dt = np.pad(dt, ((0, 0), (0, extra)))
    strain, force, mask = (np.pad(a, ((0, 0), (0, extra)), mode="edge") for a in (strain, force, mask))
    mask[:, n:] = 0.0
    force = force * mask
    with jax.enable_x64(True):
        dev = [jnp.asarray(a, jnp.float64) for a in (dt, strain, force, mask)]
    return _Arrays(dev[0], dev[1], dev[2], dev[3], n_samples=int(mask.sum()), shape=strain.shape,
                   max_strain_m=float(np.max(strain * mask)))


def _scales(base: ZenerParams, arrays: _Arrays) -> np.ndarray:
    """Reference values of θ: p1–p5 the base fit's reference (:data:`fitting.hysteresis.DEFAULT_GUESS`),
    k_ref = the base model's p1, τ_ref = 1 s, p6_ref = p1/Δq_max.

    Not the base model's p1–p5: where the base model compensates a missing effect one of them can
    collapse (rig-example-like data: p5 → 0.006 N·s/m), and |θ| ≤ 12 about it would bar the true value."""
    p1 = float(base.p1_N_per_m)
    return np.concatenate([_vector(DEFAULT_GUESS), [p1, 1.0, p1 / max(arrays.max_strain_m, 1e-9)]])


_LOG_SCALED = np.array([True, True, True, False, False])  # p1–p3 as p_ref·e^θ, p4, p5 as p_ref·θ
_LINEAR_BOUND = 1.0e3  # p4, p5 ≤ 1000·p_ref
_LOWER = np.array([-_THETA_BOUND] * 3 + [0.0, 0.0] + [-_THETA_BOUND] * 2 + [_P6_BOUNDS[0]])
_UPPER = np.array([_THETA_BOUND] * 3 + [_LINEAR_BOUND] * 2 + [_THETA_BOUND] * 2 + [_P6_BOUNDS[1]])


def _theta_base(relative: np.ndarray) -> np.ndarray:
    """θ1 … θ5 of p1–p5 relative to their references (:data:`_LOG_SCALED`)."""
    return np.where(_LOG_SCALED, np.log(np.maximum(relative, 1e-300)), relative)


def _theta_of(mat: ZenerParams, fx: EffectParams, scales: np.ndarray) -> np.ndarray:
    """θ (8,) of given parameters (inverse of :func:`_unpack` where the effects are on)."""
    k3 = float(fx.maxwell2_k_N_per_m)
    k3 = k3 if k3 > 0 else float(scales[5])  # an arm that is off: any positive value, it is masked
    return np.concatenate([
        _theta_base(np.array([float(getattr(mat, f)) for f in _SI_FIELDS]) / scales[:5]),
        [math.log(k3 / scales[5]), math.log(float(fx.maxwell2_d_Ns_per_m) / k3 / scales[6]),
         float(fx.stiffening_p6_N_per_m2) / scales[7]],
    ])


def _starts(theta_current: np.ndarray, candidate: str, scales: np.ndarray) -> np.ndarray:
    """The starts (:data:`FIT_STARTS` of them) for adding ``candidate``: the current θ, the candidate's
    parameters spread as its registry entry says."""
    rows = np.repeat(theta_current[None, :], FIT_STARTS, axis=0)
    if candidate == "maxwell2":
        k_rel, tau_s = np.array(REGISTRY["maxwell2"].starts).T
        rows[:, 5] = np.log(k_rel)
        rows[:, 6] = np.log(tau_s / scales[6])
    else:
        rows[:, 7] = np.array(REGISTRY["stiffening"].starts)[:, 0]
    return rows


@dataclasses.dataclass(frozen=True)
class EffectFit:
    """One least-squares fit of p1–p5 with a set of material effects switched on.

    Attributes:
        effects: the switched-on effects (catalog order).
        params: fitted Zener_M parameters (SI).
        effect_params: fitted effect parameters (SI; fields of effects not on keep their defaults).
        theta: the fitted parameter vector (internal parametrisation, 8 entries).
        rss_N2: sum of squared force residuals over all samples.
        n_samples: number of samples n.
        n_params: number of fitted parameters k.
        effect_std: standard deviations of the effects' reported parameters, {name: {param: std}}, SI:
            cluster-robust over the crosshead ramps (:func:`fitting.hysteresis_uncertainty.cluster_robust_covariance`).
        starts: number of starts; start_rss_N2: the final RSS of every start.
        fit_time_s: wall time of the fit (compilation included).
        params_std: standard deviations of p1–p5 the same way, {field of ZenerParams: std}, SI.
    """

    effects: tuple[str, ...]
    params: ZenerParams
    effect_params: EffectParams
    theta: np.ndarray
    rss_N2: float
    n_samples: int
    n_params: int
    effect_std: dict[str, dict[str, float]]
    starts: int
    start_rss_N2: np.ndarray
    fit_time_s: float
    params_std: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def rmse_N(self) -> float:
        """RMS force residual."""
        return math.sqrt(self.rss_N2 / self.n_samples)

    @property
    def bic(self) -> float:
        """n·ln(RSS/n) + k·ln n."""
        return bic(self.rss_N2, self.n_samples, self.n_params)

    def effect_values(self) -> dict[str, dict[str, float]]:
        """{effect: {field of EffectParams (SI, unit in the name): value}} (:func:`effect_values`)."""
        return effect_values(self.effects, self.effect_params)

    def to_json_dict(self) -> dict:
        """The state-file form (enough to rebuild the fit)."""
        return {"effects": list(self.effects), "theta": self.theta.tolist(), "rss_N2": self.rss_N2,
                "n_samples": self.n_samples, "n_params": self.n_params, "effect_std": self.effect_std,
                "starts": self.starts, "start_rss_N2": np.asarray(self.start_rss_N2).tolist(),
                "fit_time_s": self.fit_time_s, "params_std": self.params_std}

    @classmethod
    def from_json_dict(cls, d: dict, scales: np.ndarray) -> EffectFit:
        """Rebuild a fit saved by :meth:`to_json_dict` (``scales``: the same reference values)."""
        effects = tuple(d["effects"])
        theta = np.array(d["theta"])
        mat, fx = _params_at(theta, effects, scales)
        return cls(effects, mat, fx, theta, float(d["rss_N2"]), int(d["n_samples"]), int(d["n_params"]),
                   d["effect_std"], int(d["starts"]), np.array(d["start_rss_N2"]), float(d["fit_time_s"]),
                   dict(d.get("params_std", {})))


def effect_values(effects, fx: EffectParams) -> dict[str, dict[str, float]]:
    """The reported parameters of each effect: its fields (SI), and for ``maxwell2`` the derived τ3 = d3/k3."""
    out = {e: {f: float(getattr(fx, f)) for f in EFFECT_FIELDS[e]} for e in effects}
    if "maxwell2" in out:
        v = out["maxwell2"]
        v["maxwell2_tau_s"] = v["maxwell2_d_Ns_per_m"] / v["maxwell2_k_N_per_m"]
    return out


def fit_with_effects(
    problem: HysteresisProblem,
    effects,
    starts: np.ndarray,
    scales: np.ndarray,
    *,
    lm_steps: int = 20,
    arrays: _Arrays | None = None,
) -> EffectFit:
    """Fit p1–p5 and the effects' parameters jointly from several starts at once.

    Args:
        problem: the tests (:class:`fitting.hysteresis.HysteresisProblem`).
        effects: the material effects to switch on.
        starts: θ of the starts, shape (S, 8) (internal parametrisation: :func:`_unpack`,
            :func:`_theta_of`); the entries of effects not switched on are ignored.
        scales: reference values of θ (shape (8,)): p1–p5, k_ref, τ_ref, p6_ref, SI.
        lm_steps: Levenberg–Marquardt iterations.

    Returns:
        The best start.
    """
    effects = _order(effects)
    arrays = _arrays(problem) if arrays is None else arrays
    active = _active(effects)
    tic = time.perf_counter()
    with jax.enable_x64(True):
        out = _lm_solve(
            jnp.asarray(np.clip(starts, _LOWER, _UPPER), jnp.float64), jnp.asarray(active), jnp.asarray(_LOWER),
            jnp.asarray(_UPPER), jnp.asarray(scales, jnp.float64), arrays.dt, arrays.strain, arrays.force,
            arrays.mask, lm_steps=lm_steps)
        theta, cost, r, jac = (np.asarray(a) for a in jax.block_until_ready(out))
    elapsed = time.perf_counter() - tic
    best = int(np.argmin(cost))
    if not np.isfinite(cost[best]):
        raise RuntimeError(f"every start of the fit with {list(effects)} diverged")
    th = theta[best]
    mat, fx = _params_at(th, effects, scales)
    # covariance of the fitted entries of θ, robust to the residual's correlation along each crosshead
    # ramp (docs/hysteresis.md); delta method to the reported SI parameters
    n, on = arrays.n_samples, np.flatnonzero(active)
    cov = np.zeros((_N_THETA, _N_THETA))
    cov[np.ix_(on, on)] = cluster_robust_covariance(jac[:, on], r, ramp_clusters(problem, arrays.shape[1]))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    base_si = np.array([float(getattr(mat, f)) for f in _SI_FIELDS])
    params_std = dict(zip(_SI_FIELDS, np.where(_LOG_SCALED, base_si, scales[:5]) * sd[:5]))
    std = {}
    if "maxwell2" in effects:
        v = effect_values(effects, fx)["maxwell2"]
        var_d = cov[5, 5] + cov[6, 6] + 2 * cov[5, 6]
        std["maxwell2"] = {"maxwell2_k_N_per_m": v["maxwell2_k_N_per_m"] * math.sqrt(max(cov[5, 5], 0.0)),
                           "maxwell2_d_Ns_per_m": v["maxwell2_d_Ns_per_m"] * math.sqrt(max(var_d, 0.0)),
                           "maxwell2_tau_s": v["maxwell2_tau_s"] * math.sqrt(max(cov[6, 6], 0.0))}
    if "stiffening" in effects:
        std["stiffening"] = {"stiffening_p6_N_per_m2": float(scales[7]) * math.sqrt(max(cov[7, 7], 0.0))}
    return EffectFit(effects, mat, fx, th, float(cost[best]), n, int(on.size), std, int(starts.shape[0]), cost,
                     elapsed, {k: float(v) for k, v in params_std.items()})


def model_residual(problem: HysteresisProblem, mat: ZenerParams, effects=(), effect_params: EffectParams | None = None,
                   arrays: _Arrays | None = None) -> tuple[np.ndarray, ...]:
    """measured − model force per test (shapes (n_i,)) for given parameters (SI)."""
    effects = _order(effects)
    arrays = _arrays(problem) if arrays is None else arrays
    fx = EffectParams() if effect_params is None else effect_params
    scales = np.concatenate([_vector(DEFAULT_GUESS), [1.0, 1.0, 1.0]])
    with jax.enable_x64(True):
        r = np.asarray(_residuals_jit(jnp.asarray(_theta_of(mat, fx, scales)), jnp.asarray(_active(effects)),
                                      jnp.asarray(scales), arrays.dt, arrays.strain, arrays.force, arrays.mask))
    r = -r.reshape(arrays.shape)  # measured − model
    return tuple(r[i, : t.n_samples] for i, t in enumerate(problem.data.tests))

"""Which material effect the residual points to, to first order: each effect's exact template."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxchain.effects import REGISTRY

from ..hysteresis import HysteresisProblem
from .extended import _N_THETA, FIT_STARTS, EffectFit, _active, _Arrays, _arrays, _order, _residuals_and_jacobian

_jacobians_jit = jax.jit(jax.vmap(_residuals_and_jacobian, in_axes=(0, None, None, None, None, None, None)))

_TEMPLATE_K = 1e-6
"""k3/k_ref of the vanishing second arm whose force derivative is the ``maxwell2`` template."""


def template_gains(
    problem: HysteresisProblem,
    current: EffectFit,
    scales: np.ndarray,
    noise_N: float,
    candidates=("maxwell2", "stiffening"),
    arrays: _Arrays | None = None,
) -> dict[str, dict[str, float]]:
    """How much of the current model's residual each candidate's own signature explains, to first order.

    The template of an effect is the force it adds at vanishing strength:
    ∂F/∂k3 at k3 → 0 for ``maxwell2`` (the force of a unit second arm with
    relaxation time τ3, one template per τ3 of the registry's starts: one per decade, 1 ms … 1000 s),
    ∂F/∂p6 at p6 = 0 for ``stiffening``.  With what p1–p5 (and the effects
    already in the model) can absorb projected out (j⊥), the gain
    (j⊥·r)²/(j⊥·j⊥) is the drop of the RSS that one Gauss–Newton step would
    give — a score (Lagrange-multiplier) test — reported as a share of the
    residual's structured part RSS − n·σ².  A template whose step would make
    the strength negative (k3 < 0, p6 < 0: not the effect) gains 0.

    Returns:
        {candidate: {"gain": share ≥ 0, …}}; maxwell2 also "tau_s", the best template's τ3.
    """
    arrays = _arrays(problem) if arrays is None else arrays
    taus = np.array(REGISTRY["maxwell2"].starts)[:, 1]
    rows = np.repeat(current.theta[None, :], FIT_STARTS, axis=0)
    if "maxwell2" not in current.effects:
        rows[:, 5] = math.log(_TEMPLATE_K)
        rows[:, 6] = np.log(taus / scales[6])
    if "stiffening" not in current.effects:
        rows[:, 7] = 0.0
    with jax.enable_x64(True):
        r, jac = _jacobians_jit(jnp.asarray(rows), jnp.ones(_N_THETA), jnp.asarray(scales, jnp.float64),
                                arrays.dt, arrays.strain, arrays.force, arrays.mask)
        r, jac = np.asarray(r), np.asarray(jac)
    on = np.flatnonzero(_active(current.effects))
    structured = max(float(r[0] @ r[0]) - arrays.n_samples * noise_N**2, 1e-12)

    def gain(row: int, column: int) -> float:
        q, _ = np.linalg.qr(jac[row][:, on])
        j = jac[row][:, column]
        j = j - q @ (q.T @ j)
        jj = float(j @ j)
        if jj <= 0:
            return 0.0
        jr = float(j @ r[row])
        return (jr * jr / jj) / structured if -jr / jj > 0 else 0.0  # r = model − measured: step −jr/jj

    out = {}
    for cand in _order(candidates):
        if cand in current.effects:
            continue
        if cand == "maxwell2":
            per_tau = [gain(k, 5) for k in range(FIT_STARTS)]
            best = int(np.argmax(per_tau))
            out[cand] = {"gain": per_tau[best], "tau_s": float(taus[best]),
                         **{f"gain_tau_{tau:g}_s": g for tau, g in zip(taus, per_tau)}}
        else:
            out[cand] = {"gain": gain(0, 7)}
    return out

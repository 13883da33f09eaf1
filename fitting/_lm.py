"""One batched Levenberg–Marquardt for every least-squares fit of :mod:`fitting`.

Every fit here minimises a sum of squared residuals r(θ) from several starts
at once (a batch axis S in front of θ), with Marquardt's diagonal damping:

    (JᵀJ + λ·(diag JᵀJ + floor))·δ = −Jᵀr,

a step accepted when it lowers the cost (λ × ``accept``) and refused
otherwise (λ × ``reject``), entries of θ with ``active = 0`` held, and θ kept
within ``[lower, upper]``.  Two drivers share that step:

* :func:`lm_scan`, a ``lax.scan`` inside a compiled function, for residuals
  that are cheap to evaluate in full (the tensile tests: the base fit and the
  fits with material effects);
* :func:`lm_host`, a host loop for residuals that each cost a simulation
  (the spectral fits of the runs), which saves its state after every
  iteration in a :class:`jaxchain.resume.ResumeState` and resumes from it.

The two rules (:data:`TENSILE`, :data:`SPECTRAL`) are the two the fits used
before they shared this module; unifying them would move the fits' results
by more than the regression tolerances (tests/test_fit_regression.py), so
they stay parameters.  :func:`gauss_newton_covariance` is the one covariance
formula, σ²·(JᵀJ)⁺ on the active entries.

Why not optimistix/lineax: optimistix's ``LevenbergMarquardt`` is a
trust-region method (the radius follows the ratio of actual to predicted
reduction), not the fixed-factor λ rule above, so it would change every
fit's iterates; it has no masks, runs its whole loop inside one
``while_loop`` (a save after each iteration needs its step-by-step
interface and gives nothing back), and would add equinox, optimistix and
lineax to the dependencies for a 5–8 parameter normal-equation solve.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxchain.resume import ResumeState


@dataclasses.dataclass(frozen=True)
class Damping:
    """Marquardt's damping rule and the host loop's stopping rule.

    Attributes:
        initial: λ of every start.
        accept, reject: λ is multiplied by these after an accepted / refused step.
        floor: added to diag(JᵀJ) in the damping term; relative to the largest
            diagonal entry when ``relative_floor``, absolute otherwise.
        relative_floor: see ``floor``.
        lam_min, lam_max: λ is clipped to these.
        step_tol: :func:`lm_host` stops when every start's step is shorter than this.
    """

    initial: float = 1e-3
    accept: float = 0.3
    reject: float = 4.0
    floor: float = 1e-12
    relative_floor: bool = True
    lam_min: float = 1e-12
    lam_max: float = 1e12
    step_tol: float = 0.0


TENSILE = Damping()
"""The rule of the tensile-test fits (p1–p5 and the material effects)."""

SPECTRAL = Damping(initial=1e-2, accept=1.0 / 3.0, floor=1e-9, relative_floor=False, lam_min=0.0,
                   lam_max=float("inf"), step_tol=1e-3)
"""The rule of the spectral fits through the simulator (friction, run-side effects)."""


def sum_of_squares(r):
    """Σ r² over the last axis, ∞ where any residual is not finite; shape (...,).

    Traced or JAX arrays stay in JAX; NumPy arrays (the host descents') stay in NumPy, so a float64
    cost is not rounded to float32 outside ``jax.enable_x64``.
    """
    xp = jnp if isinstance(r, jax.Array) else np
    return xp.where(xp.all(xp.isfinite(r), axis=-1), xp.sum(r * r, axis=-1), xp.inf)


def damped_step(jac, r, lam, active, rule: Damping = TENSILE):
    """The Levenberg–Marquardt step of every start; non-finite steps are 0.

    Args:
        jac: ∂r/∂θ, shape (S, M, k); r: residuals (S, M); lam: λ (S,).
        active: 1 for entries of θ that move, 0 for held ones, shape (k,).

    Returns:
        δ, shape (S, k), 0 in the held entries.
    """
    jac_a = jac * active
    a = jnp.einsum("smk,sml->skl", jac_a, jac_a)
    g = jnp.einsum("smk,sm->sk", jac_a, r)
    diag = jnp.diagonal(a, axis1=1, axis2=2)
    floor = rule.floor * jnp.max(diag, axis=1, keepdims=True) if rule.relative_floor else rule.floor
    damping = lam[:, None] * (diag + floor)
    held = jnp.diag(1.0 - active)  # keeps the system regular in the held entries
    step = jnp.linalg.solve(a + jax.vmap(jnp.diag)(damping) + held, -g[..., None])[..., 0] * active
    return jnp.where(jnp.isfinite(step), step, 0.0)


def lm_scan(residuals_and_jacobian: Callable, theta0, *, steps: int, rule: Damping = TENSILE, active=None,
            lower=-jnp.inf, upper=jnp.inf):
    """``steps`` Levenberg–Marquardt iterations from every start, traceable (call it inside ``jit``).

    The first pass of the scan evaluates the starts (so the compiled loop holds
    one copy of the model); each further pass takes one damped step.

    Args:
        residuals_and_jacobian: θ (S, k) → (r (S, M), ∂r/∂θ (S, M, k)), batched.
        theta0: starts, shape (S, k).
        steps: iterations (static).
        rule: the damping rule.
        active: (k,) 1 for entries that move (default all).
        lower: lower bounds of θ, a scalar or (k,).
        upper: upper bounds of θ, a scalar or (k,).

    Returns:
        θ (S, k), the sum of squares (S,), and the residuals (M,) and Jacobian (M, k) of the best start.
    """
    s, k = theta0.shape
    active = jnp.ones(k, theta0.dtype) if active is None else jnp.asarray(active, theta0.dtype)

    def step(carry, first):
        theta, lam, r, jac, cost = carry
        delta = jnp.where(first, 0.0, damped_step(jac, r, lam, active, rule))
        trial = jnp.clip(theta + delta, lower, upper)
        r_t, jac_t = residuals_and_jacobian(trial)
        cost_t = sum_of_squares(r_t)
        ok = cost_t < cost
        theta = jnp.where(ok[:, None], trial, theta)
        r = jnp.where(ok[:, None], r_t, r)
        jac = jnp.where(ok[:, None, None], jac_t, jac)
        lam = jnp.where(first, lam, jnp.clip(jnp.where(ok, lam * rule.accept, lam * rule.reject), rule.lam_min,
                                              rule.lam_max))
        return (theta, lam, r, jac, jnp.minimum(cost, cost_t)), None

    r_shape, j_shape = jax.eval_shape(residuals_and_jacobian, theta0)
    init = (theta0, jnp.full(s, rule.initial, theta0.dtype), jnp.zeros(r_shape.shape, r_shape.dtype),
            jnp.zeros(j_shape.shape, j_shape.dtype), jnp.full(s, jnp.inf, theta0.dtype))
    (theta, _, r, jac, cost), _ = jax.lax.scan(step, init, jnp.arange(steps + 1) == 0)
    best = jnp.argmin(cost)
    return theta, cost, r[best], jac[best]


@dataclasses.dataclass(frozen=True)
class HostDescent:
    """Result of :func:`lm_host`.

    Attributes:
        theta: the best descent's end point, shape (k,).
        cost: its sum of squares.
        jacobian: ∂r/∂θ of the best descent at the last iteration's point, shape (M, k).
        start_costs: the sum of squares of every start, shape (S,).
        iterations: iterations done (a resumed run counts those before the interruption).
    """

    theta: np.ndarray
    cost: float
    jacobian: np.ndarray
    start_costs: np.ndarray
    iterations: int


def _save(state: ResumeState | None, key: str, progress: dict) -> None:
    """Record the loop's progress (one assignment: a :class:`ResumeState` writes it atomically at once)."""
    if state is not None:
        state[key] = progress


def lm_host(residuals: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], np.ndarray],
            starts: np.ndarray, *, iterations: int, descents: int = 1, rule: Damping = SPECTRAL,
            state: ResumeState | None = None, key: str = "lm", progress: bool = False,
            label: str = "Levenberg–Marquardt") -> HostDescent:
    """Levenberg–Marquardt on the host from the ``descents`` best of the starts, saving every iteration.

    All starts are evaluated once (one batched call), the ``descents`` with the
    lowest cost descend together (each call evaluates all of them).  After the
    starts and after every iteration the progress is assigned to
    ``state[key]`` (JSON: the start costs and θ, λ, costs of every iteration), so a
    :class:`jaxchain.resume.ResumeState` saves it at once and a rerun with the
    same state continues where the last one stopped, with the same result.

    Args:
        residuals: θ (C, k) → r (C, M), float64 NumPy.
        jacobian: θ (C, k) → ∂r/∂θ (C, M, k), non-finite entries already 0.
        starts: (S, k).
        iterations: at most this many iterations (fewer when every step is below ``rule.step_tol``).
        descents: how many of the best starts descend.
        rule: the damping rule.
        state: where the progress is kept (``None``: nowhere).
        key: its key in ``state``.
        progress: show a progress bar.
        label: the bar's label.
    """
    # The state holds the whole descent, one entry per iteration (entry 0: the chosen starts), so it only
    # grows: a resumed run provably redoes no saved iteration and continues from the last entry.
    saved = None if state is None else state.get(key)
    if saved is None:
        costs0 = np.sum(residuals(np.asarray(starts, float)) ** 2, axis=1)
        best = np.argsort(costs0)[:max(1, descents)]
        saved = {"start_costs": costs0.tolist(),
                 "iterations": [{"theta": np.asarray(starts, float)[best].tolist(), "lam": [rule.initial] * len(best),
                                 "cost": costs0[best].tolist(), "stopped": False}]}
        _save(state, key, saved)
    history = list(saved["iterations"])
    last = history[-1]
    theta, lam, cost = (np.asarray(last[k], float) for k in ("theta", "lam", "cost"))
    iteration, stopped = len(history) - 1, bool(last["stopped"])
    bar = tqdm(total=iterations, initial=iteration, desc=label, disable=not progress, leave=False)
    jac = None
    while iteration < iterations and not stopped:
        r, jac = residuals(theta), jacobian(theta)
        # The cost to beat is the one simulated in the trial's batch shape, not the start grid's: a point's
        # cost depends on the batch it was simulated in (docs/close-loop.md), so like is compared with like.
        cost = sum_of_squares(r)
        with jax.enable_x64(True):  # the step in float64, whatever precision the residuals have
            steps = np.asarray(damped_step(jnp.asarray(jac), jnp.asarray(r), jnp.asarray(lam),
                                           jnp.ones(theta.shape[1]), rule))
        trial = np.sum(residuals(theta + steps) ** 2, axis=1)
        ok = trial < cost
        theta = np.where(ok[:, None], theta + steps, theta)
        cost = np.where(ok, trial, cost)
        lam = np.clip(np.where(ok, lam * rule.accept, lam * rule.reject), rule.lam_min, rule.lam_max)
        iteration += 1
        stopped = bool(np.all(np.linalg.norm(steps, axis=1) < rule.step_tol))
        history.append({"theta": theta.tolist(), "lam": lam.tolist(), "cost": cost.tolist(), "stopped": stopped})
        _save(state, key, {"start_costs": saved["start_costs"], "iterations": history})
        bar.update(1)
    bar.close()
    pick = int(np.argmin(cost))
    if jac is None:  # resumed after the last iteration
        jac = jacobian(theta)
    return HostDescent(theta[pick], float(cost[pick]), jac[pick], np.asarray(saved["start_costs"]), iteration)


@dataclasses.dataclass(frozen=True)
class Secants:
    """Central differences and the points they were taken at (:func:`secants`).

    Attributes:
        jacobian: J, shape (C, R, k), non-finite entries 0.
        points: the perturbed points x ± step, shape (C, P, k) (P = 2 × the moved entries).
        residuals: f at them, shape (C, P, R).
    """

    jacobian: np.ndarray
    points: np.ndarray
    residuals: np.ndarray

    def best_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Of every centre's perturbed points the one with the lowest sum of squares: (θ (C, k), its
        residuals (C, R), that sum (C,), ∞ where not finite)."""
        costs = sum_of_squares(self.residuals)
        best = np.argmin(costs, axis=1)
        rows = np.arange(len(best))
        return self.points[rows, best], self.residuals[rows, best], costs[rows, best]


def secants(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, step: np.ndarray, centre: bool = False):
    """Central-difference Jacobian of a batched host function, every point in one call of ``f``, with the
    points and their values (a descent may take the best of them: they are simulated already).

    Args:
        f: (N, k) → (N, R).
        x: the points, (C, k).
        step: (k,) half-width of each difference; 0 holds the entry (its column is 0).
        centre: also evaluate ``f`` at ``x`` itself, in the same call.

    Returns:
        :class:`Secants`; with ``centre`` the pair (f(x) (C, R), :class:`Secants`).
    """
    x = np.atleast_2d(np.asarray(x, float))
    step = np.broadcast_to(np.asarray(step, float), x.shape[1:])
    on = np.flatnonzero(step > 0)
    moves = np.concatenate([np.diag(step)[on], -np.diag(step)[on]])  # (2a, k)
    points = (x[:, None, :] + moves[None]).reshape(-1, x.shape[1])
    values = np.asarray(f(np.concatenate([x, points]) if centre else points), float)
    at_x, values = (values[: len(x)], values[len(x):]) if centre else (None, values)
    r = values.reshape(len(x), 2, on.size, -1)
    jac = np.zeros((len(x), r.shape[-1], x.shape[1]))
    jac[:, :, on] = np.nan_to_num(np.moveaxis((r[:, 0] - r[:, 1]) / (2 * step[on][None, :, None]), 1, 2))
    out = Secants(jac, points.reshape(len(x), -1, x.shape[1]), values.reshape(len(x), 2 * on.size, -1))
    return (at_x, out) if centre else out


def central_differences(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, step: np.ndarray,
                        centre: bool = False):
    """:func:`secants`' Jacobian J (C, R, k) alone; with ``centre`` the pair (f(x) (C, R), J)."""
    out = secants(f, x, step, centre)
    return (out[0], out[1].jacobian) if centre else out.jacobian


def gauss_newton_covariance(jacobian: np.ndarray, rss: float, n_obs: int, active: np.ndarray | None = None):
    """σ²·(JᵀJ)⁺ on the active entries of θ (0 elsewhere), σ² = RSS/(n_obs − k_active).

    Args:
        jacobian: ∂r/∂θ at the optimum, shape (M, k).
        rss: the sum of squared residuals there.
        n_obs: the number of observations n.
        active: (k,) 1 for the fitted entries (default all).

    Returns:
        The covariance of θ, shape (k, k).
    """
    k = jacobian.shape[1]
    on = np.arange(k) if active is None else np.flatnonzero(active)
    sigma2 = float(rss) / max(n_obs - on.size, 1)
    cov = np.zeros((k, k))
    j = np.asarray(jacobian, float)[:, on]
    cov[np.ix_(on, on)] = sigma2 * np.linalg.pinv(j.T @ j)
    return cov

"""The fidelity ladder of the friction fit: a coarse model finds the basin, the faithful one answers.

At 0.30 m/s on rig-baseline the 4-link-segment model's spectrum at the true parameters is 7–12 dB off
the record, the full chain's 1.1–1.4 dB (issue 13); a fit on the coarse model moves μ0 and G to make
up for the reduction.  So :func:`fitting.friction.fit_friction` with a fine model

1. evaluates the start grid and takes the first Levenberg–Marquardt iterations on the coarse model;
2. chooses the fine model's step by convergence (:mod:`jaxchain.convergence`);
3. scores the coarse optimum and the best start-grid points on the fine model (:func:`fine_start`)
   and descends, in float64, from the best of them (:func:`broyden_descent`: a fine Jacobian by
   central differences, Broyden's secant updates between fresh ones, stopped when the steps are negligible);
4. measures how far the reporting model is from a finer one (:func:`fidelity_table`) and widens the
   standard deviation by the parameter shift that difference would cause (:func:`fit_std`).

On a stick–slip rail (a chaotic record, no gradient) the fine stage corrects the coarse grid's
statistics by the fine model's offset at the coarse optimum and searches again
(:func:`fine_stick_slip_fit`): two fine simulations of the rail instead of a fine grid.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from jaxchain.resume import ResumeState
from jaxchain.spectra import bin_correlation_factor, hann, welch_effective_segments

from ._lm import SPECTRAL, Secants, damped_step, gauss_newton_covariance, sum_of_squares
from .cost_texture import CostLog, texture_std
from .spectra import level_db
from .stages import StageClock

FIDELITY_BANDS = ((0.5, 20.0), (20.0, 50.0), (50.0, 100.0))
"""Bands (Hz) of the fidelity comparison, as in issue 13's table."""


@dataclasses.dataclass(frozen=True)
class FineDescent:
    """Result of :func:`broyden_descent`.

    Attributes:
        z: the end point in scaled unknowns (k,); cost: its sum of squares;
        residuals: (R,) and jacobian: (R, k) there; iterations: done; jacobians: true Jacobians evaluated;
        widened: whether it went on with wider secants (``wider``).
    """

    z: np.ndarray
    cost: float
    residuals: np.ndarray
    jacobian: np.ndarray
    iterations: int
    jacobians: int = 1
    widened: bool = False


WIDEN_AFTER_REFUSALS = 2
"""Refused steps in a row (λ then 16× what it was) after which :func:`broyden_descent` widens its secants."""


def broyden_descent(residuals, jacobian, z0: np.ndarray, *, iterations: int, state: ResumeState | None = None,
                    key: str = "fine", progress: bool = False, label: str = "fine descent", refresh_every: int = 0,
                    cost_rtol: float = 0.0, std=None, std_fraction: float = 0.1,
                    jacobian0: np.ndarray | None = None, wider=None) -> FineDescent:
    """Levenberg–Marquardt from ``z0`` with true Jacobians and Broyden's rank-one updates between them.

    The fine model costs 14× the coarse one per simulation and its central-difference Jacobian 2k
    simulations more (batched in one run); Broyden's update J ← J + (Δr − J·s) sᵀ / (sᵀ s) after every
    trial step s makes J exact along the directions tried, so an iteration costs one simulation.  Along
    the others it goes stale: with ``refresh_every`` > 0 a fresh Jacobian is taken after that many
    Broyden updates and whenever a step on an updated one is refused.  The descent stops at
    ``iterations``, or when an accepted step lowers the cost by less than ``cost_rtol`` (relative) or
    moves every unknown by less than ``std_fraction`` of its standard deviation ``std(J, r)`` (k,): a
    step the data cannot tell from zero.  λ follows :data:`fitting._lm.SPECTRAL`.  The state (z, λ,
    cost, r, J) is kept in ``state[key]`` after every iteration, so a rerun resumes where it stopped.

    On a cost textured on the secants' scale the damped steps are refused however short they are
    (rig-example, docs/close-loop.md).  So after :data:`WIDEN_AFTER_REFUSALS` refused steps in a row,
    the descent goes on with ``wider`` (if given), wider secants, from a fresh one at the point.  When a
    Jacobian comes as :class:`fitting._lm.Secants` (``wider``'s do), its 2k points are points of the
    cost too, simulated already: if the best of them is lower than the current point, it is simulated
    again alone, and if that cost is lower too, the descent moves there (its J, taken about the old point,
    counts as updated, so a refused step renews it).  Alone, because the current point's cost was taken
    alone and the fine simulator's result depends on the batch in its last digits, which the record's
    sensitivity makes visible: on rig-example's rail A (full chain, float64, two CPU devices) one point
    cost 16.970 alone and 16.950 among nine (XLA compiles other code for other batch shapes).  A move
    after the last fresh Jacobian reopens the descent, so the end point is never worse than a point it
    has simulated.  A fresh J is never simulated twice at one point: the one taken there is reused.

    Args:
        residuals: z (1, k) → r (1, R); jacobian: z (1, k) → (1, R, k), or → :class:`fitting._lm.Secants`.
        z0: start, (k,).
        jacobian0: the first J (R, k) when one is known already (a joint descent's secants), taken as a
            fresh one; later fresh ones come from ``jacobian``.
        wider: z (1, k) → :class:`fitting._lm.Secants` over wider steps, or None.

    Returns:
        the end point; its Jacobian is a fresh one when ``refresh_every`` > 0 (taken at the end if
        the last was updated), so the std and the remaining step use the true local slope.
    """
    rule = SPECTRAL
    saved = None if state is None else state.get(key)
    z, r, J = np.asarray(z0, float), np.zeros(0), np.zeros(0)
    lam, cost, it, stopped, updates, jacobians = rule.initial, np.inf, 0, False, 0, 0
    fresh_at, J_fresh = np.zeros(0), np.zeros(0)  # where the last fresh J was taken, and that J
    refused, wide = 0, False  # refused steps in a row; whether the descent has gone on with ``wider``

    def keep():
        if state is not None:
            state[key] = {"z": z.tolist(), "lam": lam, "cost": cost, "r": r.tolist(), "J": J.tolist(),
                          "iteration": it, "stopped": stopped, "updates": updates, "jacobians": jacobians,
                          "fresh_at": fresh_at.tolist(), "J_fresh": J_fresh.tolist(), "refused": refused,
                          "wide": wide}

    def evaluate(point: np.ndarray) -> tuple[np.ndarray, float]:
        """The residuals (R,) of ``point`` simulated alone, and their cost (inf where not finite)."""
        r_p = residuals(point[None])[0]
        return r_p, float(sum_of_squares(r_p))

    def fresh(move: bool) -> bool:
        """A fresh J at z; with ``move``, go to the best secant point if it is lower. True if it moved.

        At the point of the last fresh J that one is taken again (the simulations are deterministic)."""
        nonlocal J, J_fresh, fresh_at, updates, jacobians, z, r, cost
        updates = 0
        if np.array_equal(fresh_at, z):
            J = J_fresh
            return False
        out = (wider if wide else jacobian)(z[None])
        jacobians += 1
        J = out.jacobian[0] if isinstance(out, Secants) else np.asarray(out)[0]
        J_fresh, fresh_at = J, z
        if not isinstance(out, Secants):
            return False
        point, _, cost_p = (a[0] for a in out.best_points())
        if not (move and cost_p < cost):
            return False
        r_p, cost_p = evaluate(point)  # its cost alone, as the current point's was taken (see above)
        if not cost_p < cost:
            return False
        z, r, cost, updates = point, r_p, cost_p, 1
        return True

    if saved is None:
        r = residuals(z[None])[0]
        cost = float(np.sum(r**2))
        if jacobian0 is None:
            fresh(move=True)
        else:
            J, jacobians = np.asarray(jacobian0, float), 1
        keep()
    else:
        z, r, J = (np.asarray(saved[k], float) for k in ("z", "r", "J"))
        lam, cost, it, stopped = float(saved["lam"]), float(saved["cost"]), int(saved["iteration"]), saved["stopped"]
        updates, jacobians = int(saved.get("updates", 0)), int(saved.get("jacobians", 1))
        fresh_at, J_fresh = (np.asarray(saved.get(k, []), float) for k in ("fresh_at", "J_fresh"))
        refused, wide = int(saved.get("refused", 0)), bool(saved.get("wide", False))

    bar = tqdm(total=iterations, initial=it, desc=label, disable=not progress, leave=False)
    while True:
        while it < iterations and not stopped:
            stale = updates > 0  # J has had Broyden updates since its last evaluation
            with jax.enable_x64(True):
                step = np.asarray(damped_step(jnp.asarray(J[None]), jnp.asarray(r[None]), jnp.asarray([lam]),
                                              jnp.ones(len(z)), rule))[0]
            r_t, cost_t = evaluate(z + step)
            if np.isfinite(cost_t) and step @ step > 0:
                J = J + np.outer(r_t - r - J @ step, step) / (step @ step)
                updates += 1
            accepted = cost_t < cost
            small = bool(np.linalg.norm(step) < rule.step_tol)
            if accepted:
                small |= cost - cost_t < cost_rtol * cost
                if std is not None:
                    small |= bool(np.all(np.abs(step) < std_fraction * std(J, r_t)))
                z, r, cost, lam, refused = z + step, r_t, cost_t, lam * rule.accept, 0
            else:
                lam, refused = lam * rule.reject, refused + 1
            it += 1
            stopped = small
            if wider is not None and not wide and refused >= WIDEN_AFTER_REFUSALS and not stopped:
                wide, fresh_at = True, np.zeros(0)
                if progress:
                    tqdm.write(f"{label}: {refused} steps refused in a row: wider secants …", file=sys.stderr)
                fresh(move=True)
            elif refresh_every > 0 and not stopped and (updates >= refresh_every or (stale and not accepted)):
                fresh(move=True)
            keep()
            bar.update(1)
        if refresh_every <= 0 or not updates:
            break
        if progress:
            tqdm.write(f"{label}: a fresh Jacobian at the end …", file=sys.stderr)
        moved = fresh(move=it < iterations)
        stopped = stopped and not moved
        keep()
        if not moved:
            break
    bar.close()
    return FineDescent(z, cost, r, J, it, jacobians, wide)


def welch_noise(samples: int, segment: int) -> tuple[float, float]:
    """(effective segments, bin correlation factor) of the Welch estimate of ``samples`` (Hann, 50 % overlap)."""
    window = hann(segment)
    segments = (samples - segment) // (segment // 2) + 1
    return welch_effective_segments(segments, window, segment // 2), bin_correlation_factor(window)


def run_clustered_covariance(jacobian: np.ndarray, residuals: np.ndarray, runs: int, bins_per_run: int) -> np.ndarray:
    """The sandwich (JᵀJ)⁻¹ (Σ_b J_bᵀ r_b r_bᵀ J_b) (JᵀJ)⁻¹ · B/(B − k) with the B runs as the independent units.

    Cluster-robust covariance (Liang & Zeger 1986; Cameron & Miller 2015): the misfit of one run may be
    correlated across all its bins — a model that places a resonance a percent off moves many bins
    together — and only the runs are taken to be independent of each other. B/(B − k) is the
    small-sample factor.

    Args:
        jacobian: (R, k) and residuals: (R,), whose first ``runs`` · ``bins_per_run`` rows are the runs'
            residuals, run after run (rows after them, e.g. a prior's, enter the bread only).

    Returns:
        (k, k); zeros when there are no more runs than unknowns.
    """
    k = jacobian.shape[1]
    if runs <= k:
        return np.zeros((k, k))
    bread = np.linalg.pinv(jacobian.T @ jacobian)
    n = runs * bins_per_run
    scores = np.einsum("brk,br->bk", jacobian[:n].reshape(runs, bins_per_run, k),
                       residuals[:n].reshape(runs, bins_per_run))  # (B, k): J_bᵀ r_b
    return bread @ (scores.T @ scores) @ bread * runs / (runs - k)


def fit_std(jacobian: np.ndarray, residuals: np.ndarray, bins: int, correlation: float,
            shift: np.ndarray | None = None, runs: int = 0, bins_per_run: int = 0,
            conditioning: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Standard deviation of θ (scaled unknowns) from the misfit, the bins' correlation and the model reduction.

    * The Gauss–Newton covariance s²(JᵀJ)⁻¹ with s² = RSS / (n_eff − k) over the n_eff = bins /
      ``correlation`` independent residuals (:func:`jaxchain.spectra.bin_correlation_factor`): the
      misfit left at the optimum, model error included, sets the scale, and correlated bins count once.
    * ``runs`` > k: per unknown the larger of that and the run-clustered sandwich
      (:func:`run_clustered_covariance`), which lets a run's misfit be correlated over all its bins
      (the Gauss–Newton correlations kept).
    * ``shift``: the first-order parameter shift −(JᵀJ)⁻¹Jᵀ(r_finer − r) a finer model's residuals
      would cause, added in quadrature (the discrepancy left in the reporting model).
    * ``conditioning``: the covariance (k, k) that the fixed parameters' own uncertainty passes on
      (:func:`fitting.material_coupling.material_shift_covariance`), added.

    Args:
        jacobian: (R, k); residuals: (R,); bins: the residuals that carry weight (in band).
        runs: the number of runs' blocks of rows (see :func:`run_clustered_covariance`).
        bins_per_run: the rows of each block.

    Returns:
        (std (k,), covariance (k, k), {"s2", "n_eff", "gauss_newton_std", "run_clustered_std",
        "reduction_shift", "conditioning_std"}).
    """
    k = jacobian.shape[1]
    n_eff = bins / correlation
    cov = gauss_newton_covariance(jacobian, float(residuals @ residuals), int(round(n_eff)))
    gn = np.sqrt(np.clip(np.diag(cov), 0, None))
    clustered = np.sqrt(np.clip(np.diag(run_clustered_covariance(jacobian, residuals, runs, bins_per_run)), 0, None))
    scale = np.maximum(gn, clustered) / np.where(gn > 0, gn, 1.0)
    cov = cov * np.outer(scale, scale)
    total = cov if shift is None else cov + np.outer(shift, shift)
    if conditioning is not None:
        total = total + conditioning
    std = np.sqrt(np.clip(np.diag(total), 0, None))
    return std, total, {"s2": float(residuals @ residuals) / max(n_eff - k, 1), "n_eff": n_eff,
                        "gauss_newton_std": gn, "run_clustered_std": clustered,
                        "reduction_shift": None if shift is None else np.asarray(shift),
                        "conditioning_std": None if conditioning is None else np.sqrt(np.diag(conditioning))}


def joint_std_floor(joint_std: np.ndarray, held_std: np.ndarray, prior_std: np.ndarray, runs: int) -> np.ndarray:
    """The std of a joint fit of k unknowns and m material fields, (k + m,), raised where it has no sandwich.

    With no more runs than unknowns the run-clustered sandwich (:func:`run_clustered_covariance`) has
    no degrees of freedom left, and the Gauss–Newton std alone counts every effective Welch bin as
    independent information on p1–p5 and the rest. On rig-example (8 runs, 11 unknowns) it gave p5
    ±0.24 s/m against the hysteresis fit's ±4.3, and the truth lay 15 of those stds away (the joint p5
    is 0.4 hysteresis stds from the hysteresis value: the spectra hardly move it). So there each
    unknown's std is no smaller than what the fit had without the joint step: ``held_std`` (k,), the
    fit with the material held (the sandwich and the material's conditioning in it), and
    ``prior_std`` (m,), the material fit's own. All in the same (scaled) units.
    """
    if runs > joint_std.size:
        return joint_std
    return np.maximum(joint_std, np.concatenate([held_std, prior_std]))


def joint_texture_points(held: tuple[np.ndarray, np.ndarray], joint: tuple[np.ndarray, np.ndarray],
                         material_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points (N, k + m) and costs (N,) of a joint descent's cost: its own, and the held descent's (k)
    at the material's prior centre ``material_z`` (m,), where the joint cost (spectra, friction prior, the
    material's prior, 0 there) equals the held one."""
    lifted = np.hstack([held[0], np.tile(material_z, (len(held[0]), 1))])
    return np.vstack([lifted, joint[0]]), np.concatenate([held[1], joint[1]])


def remaining_step(jacobian: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """The Gauss–Newton step −(JᵀJ)⁺Jᵀr still to go from the descent's end point: how far it stopped short, (k,)."""
    return -np.linalg.pinv(jacobian) @ residuals


def parameter_shift(jacobian: np.ndarray, residuals: np.ndarray, residuals_finer: np.ndarray) -> np.ndarray:
    """−(JᵀJ)⁺Jᵀ(r_finer − r): where a fit on the finer model would move θ, to first order, (k,)."""
    return -np.linalg.pinv(jacobian) @ (residuals_finer - residuals)


def log_spectral_distance(psd_a, psd_b, noise, frequency_Hz, bands=FIDELITY_BANDS) -> np.ndarray:
    """RMS dB difference of two PSDs (B, F), each with the floor ``noise`` (B,) added, per band: (B, bands)."""
    da, db = (np.asarray(level_db(np.asarray(p), np.asarray(noise)[:, None])) for p in (psd_a, psd_b))
    return np.stack([np.sqrt(np.mean((da - db)[:, (frequency_Hz >= lo) & (frequency_Hz < hi)] ** 2, axis=1))
                     for lo, hi in bands], axis=1)


def fidelity_table(rail: str, run_ids, frequency_Hz, noise, measured_psd, reporting: str, rows: dict,
                   noise_db: float, bands=FIDELITY_BANDS) -> pd.DataFrame:
    """The measured comparison across fidelities, one row per (run, model, band).

    Args:
        rows: {model label: PSD (B, F) at the fitted parameters}, ``reporting`` one of them.
        noise_db: the record's own dB scatter per bin, 10/ln 10 / sqrt(effective segments).

    Columns: rail, run_id, model, band_Hz, to_record_dB (log-spectral distance to the measured
    record), to_reporting_dB (to the reporting model), record_noise_dB.
    """
    out = []
    ref = rows[reporting]
    for label, psd in rows.items():
        rec = log_spectral_distance(psd, measured_psd, noise, frequency_Hz, bands)
        rep = log_spectral_distance(psd, ref, noise, frequency_Hz, bands)
        for i, rid in enumerate(run_ids):
            for j, (lo, hi) in enumerate(bands):
                out.append({"rail": rail, "run_id": rid, "model": label, "band_Hz": f"{lo:g}–{hi:g}",
                            "to_record_dB": float(rec[i, j]), "to_reporting_dB": float(rep[i, j]),
                            "record_noise_dB": noise_db})
    return pd.DataFrame(out)


CONVERGENCE_RUN_S = 10.0
"""Length of the short runs of the step-convergence check, s (statistics after :data:`CONVERGENCE_RUN_IN_S`)."""

CONVERGENCE_RUN_IN_S = 4.0


@dataclasses.dataclass(frozen=True)
class FineResult:
    """The fine stage of one rail.

    Attributes:
        theta: the reported (μ0, G, H), (3,); std: their standard deviations, (3,).
        psd: the reporting model's PSD of every run of the rail at theta, (B, F).
        info: JSON-able: models, steps and why, the coarse-vs-fine difference, the std's parts.
        table: the fidelity comparison (:func:`fidelity_table`), or None.
        material: the material parameters fitted with the friction (SI), and that ``psd`` was simulated
            with (:func:`fitting.material_coupling.joint_material_descent`); empty where none was.
    """

    theta: np.ndarray
    std: np.ndarray
    psd: np.ndarray
    info: dict
    table: pd.DataFrame | None
    material: dict[str, float] = dataclasses.field(default_factory=dict)


def converged_step(fine_model, data, spec, theta, theta_range, state: ResumeState | None, key: str,
                   max_halvings: int, float64: bool = False) -> dict:
    """The fine model's step for the rail's runs at theta (:func:`jaxchain.convergence.converged_time_step`), kept.

    Halved from the stability step of the whole ``theta_range`` (the simulator's), so that every
    candidate the fine stage simulates is stable at the chosen step.  ``float64``: simulate the rungs
    in float64 — in float32 the full chain's rounding alone moves rig-baseline rail A's statistics
    by 40 % between steps (no halving converges), in float64 by 0.0 % beyond their noise.
    """
    from jaxchain.convergence import converged_time_step
    from jaxchain.simulate import choose_time_step

    saved = None if state is None else state.get(key)
    if saved is None or "last_halving_dB" not in saved:  # (a state of before 2026-12-24 lacks the latter)
        as_params = lambda t: jax.tree_util.tree_map(  # noqa: E731
            np.asarray, spec.params(data.runs, jnp.asarray(np.atleast_2d(t), jnp.float32)))
        start = choose_time_step(fine_model, as_params(theta_range))[0]
        conv = converged_time_step(fine_model, as_params(theta), duration_s=CONVERGENCE_RUN_S,
                                   run_in_s=CONVERGENCE_RUN_IN_S, max_halvings=max_halvings, effects=spec.effects,
                                   start_dt_s=start, float64=float64)
        saved = conv.to_json() | {"last_halving_dB": band_level_change_db(conv.statistics, data.noise).tolist()}
        if state is not None:
            state[key] = saved
    return saved


def band_level_change_db(statistics: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """How the band levels of the fit's statistics moved on the step check's last halving, dB, (B, bands).

    Args:
        statistics: :attr:`jaxchain.convergence.StepConvergence.statistics`, (R, B, 1 + bands): per
            step the RMS and the band RMS of :data:`jaxchain.convergence.STAT_BANDS`, m/s².
        noise: the sensor floor per run, (m/s²)²/Hz, (B,).

    A band's mean PSD is its RMS² over its width; with the floor added, as
    :meth:`fitting.friction.RailSimulator.statistics_db` has it, the level is 10·log10(RMS²/width + floor).
    """
    from jaxchain.convergence import STAT_BANDS

    width = np.array([hi - lo for lo, hi in STAT_BANDS])
    level = 10 * np.log10(np.asarray(statistics, float)[-2:, :, 1:] ** 2 / width + np.asarray(noise)[:, None])
    return level[1] - level[0]


def _label(model, dt_s: float) -> str:
    return f"K={model.segment_links} dt={dt_s:.3g}s"


def comparison_models(coarse, fine) -> list:
    """The models of the comparison: the coarse and fine ones, and K = 2 and K = 1 where the rig allows."""
    from jaxchain.errors import InputError
    from jaxchain.simulate import cached_model

    out = {coarse.segment_links: coarse, fine.segment_links: fine}
    for k in (2, 1):
        if k not in out:
            try:
                out[k] = cached_model(fine.rig, k)
            except InputError:  # K does not divide this rig's links
                continue
    return [out[k] for k in sorted(out, reverse=True)]


WIDE_JACOBIAN_STEP = 0.3
"""The wider secants' step in scaled unknowns (3× :data:`fitting.friction.JACOBIAN_STEP`) that the fine
descent goes on with when its steps are refused (:func:`broyden_descent`).  Where rig-example's faithful
descent stopped short (H +16 %, rail A, the full chain), the secants over ±0.1 gave diag JᵀJ
3 580–5 756, dominated by the cost's texture, and every step was refused; over ±0.3 they gave 32–335,
and the point at H − 0.3 was lower (17.75 against 18.90), on the way to the truth (docs/close-loop.md)."""

FINE_REFRESH = 3
"""Broyden updates between fresh fine Jacobians (and a fresh one after a refused step on an updated one).
Fresh ones only on demand (after a refused step and at the end) were tried (docs/friction.md, "Fewer fresh
Jacobians"): on rig-baseline rail A they took 2 + 2 Jacobians instead of 4 + 3 for the same answer within
its std, but on the virtual rig of ``tests/test_friction_ladder.py`` the joint material descent that
follows moved p1–p4 away from the data's material (Σ((m − m_data)/σ)² from 9.0 to 21–30)."""

FINE_COST_RTOL = 1e-3
"""The fine descent stops when an accepted step lowers the cost by less than this (relative)."""

FINE_STD_FRACTION = 0.1
"""… or when it moves every unknown by less than this fraction of its standard deviation."""


def fine_start(residuals, candidates_z: np.ndarray, state: ResumeState | None, key: str = "fine_start") -> dict:
    """The fine model's cost of every candidate start (C, k) in one batched simulation; the best, kept.

    A coarse rung's optimum may lie in another basin of the fine model's loss than the truth (the
    resonances move with the tension, and the reduction moves them), so the fine descent starts
    from whichever of the coarse ends and best start-grid points the fine model itself scores best.
    """
    saved = None if state is None else state.get(key)
    if saved is None:
        costs = sum_of_squares(residuals(np.asarray(candidates_z, float)))
        saved = {"candidates": np.asarray(candidates_z, float).tolist(), "costs": costs.tolist(),
                 "best": int(np.argmin(costs))}
        if state is not None:
            state[key] = saved
    return saved


def fine_gradient_fit(coarse_sim, fine_model, data, fit_data, candidates: np.ndarray, theta_range: np.ndarray, *,
                      prior, prior_weight: float, iterations: int, compare: bool, state: ResumeState | None,
                      progress: bool, material_std: dict[str, float] | None = None,
                      joint_material: bool = False) -> FineResult:
    """Steady-sliding rail: descend on the fine model at its converged step from the best of ``candidates``.

    Args:
        candidates: (C, 3) starts for the fine stage, the coarse optimum first (its step is
            converged at that point and the coarse-vs-fine difference is taken from it).
        material_std: the stds (SI) of the fixed material the fit is conditioned on (the hysteresis
            fit's); the std of θ then includes what they pass on
            (:func:`fitting.material_coupling.material_conditioning`).
        joint_material: then also fit the material parameters the friction is coupled to with it,
            their hysteresis values and stds as the prior (:mod:`fitting.material_coupling`).
    """
    from .friction import RailSimulator, scaled_residuals
    from .material_coupling import joint_material_descent, material_conditioning
    from .spectra import SEGMENT_S, spectral_residuals

    spec = coarse_sim.spec
    scale, names = spec.scale, spec.names
    candidates = np.atleast_2d(np.asarray(candidates, float))
    theta_c = candidates[0]
    clock = StageClock(f"fit rail {data.rail} · fine K={fine_model.segment_links}", progress)
    with clock.stage("step convergence"):
        conv = converged_step(fine_model, fit_data, spec, theta_c, theta_range, state, "fine_step", max_halvings=2,
                              float64=True)
    fine = RailSimulator(fine_model, fit_data, spec, theta_range, dt_s=conv["dt_s"], float64=True)
    clock.label = label = f"fit rail {data.rail} · fine {_label(fine_model, fine.dt_s)} float64"
    held_log = CostLog(len(spec.names), state, "fine_points")  # the held descent's points: the texture's samples
    res, jac = scaled_residuals(fine, prior, prior_weight, log=held_log)
    wide_jac = scaled_residuals(fine, prior, prior_weight, step=WIDE_JACOBIAN_STEP, with_points=True, log=held_log)[1]
    with clock.stage(f"the fine cost of {len(candidates)} start(s)"):
        chosen = fine_start(res, candidates / scale, state)
    z0 = np.asarray(chosen["candidates"][chosen["best"]])
    s_eff, corr = welch_noise(fine.samples - fine.start, int(round(SEGMENT_S * fine_model.rig.sample_rate_hz)))
    bins = int(np.count_nonzero(fit_data.weights))
    with clock.stage("descent (a first Jacobian, then one simulation per iteration)"):
        fd = broyden_descent(res, jac, z0, iterations=iterations, state=state, key="fine", progress=progress,
                             label=label, refresh_every=FINE_REFRESH, cost_rtol=FINE_COST_RTOL,
                             std=lambda J, r: fit_std(J, r, bins, corr)[0], std_fraction=FINE_STD_FRACTION,
                             wider=wide_jac)
    theta = fd.z * scale
    with clock.stage("the material's conditioning"):
        coupling = None if not material_std else material_conditioning(
            fine_model, fit_data, spec, theta_range, fine.dt_s, theta, material_std, fd.jacobian, fd.residuals,
            state)
    own_std, _, own = fit_std(fd.jacobian, fd.residuals, bins, corr)
    freed = coupling.coupled(own_std) if coupling is not None and joint_material else ()
    rep_spec, rep_fd = spec, fd  # the unknowns reported: the friction, and the material fitted with it
    held_points = held_log.points()
    rep_points = held_points
    if coupling is not None and freed:
        joint_log = CostLog(len(names) + len(freed), state, "joint_points")
        with clock.stage(f"joint descent with {', '.join(freed)}"):
            rep_spec, rep_fd = joint_material_descent(
                fine, coupling, freed, fd, own["s2"], prior=prior, prior_weight=prior_weight,
                theta_range=theta_range, state=state, progress=progress, label=f"{label} · with {', '.join(freed)}",
                std=lambda J, r: fit_std(J, r, bins, corr)[0], log=joint_log)
        rep_points = joint_texture_points(held_points, joint_log.points(), coupling.values[
            [coupling.fields.index(f) for f in freed]] / rep_spec.scale[len(names):])
    k, rep_scale = len(names), rep_spec.scale
    theta_all = rep_fd.z * rep_scale
    theta = theta_all[:k]
    span = theta_range if not freed else np.vstack(
        [np.hstack([theta_range, np.tile(theta_all[k:], (len(theta_range), 1))]), theta_all[None]])
    finer = RailSimulator(fine_model, fit_data, rep_spec, span, dt_s=fine.dt_s / 2, float64=True)
    with clock.stage(f"the half step's check (dt={finer.dt_s:.3g}s)"):
        psd_finer = finer.spectra(theta_all)[0]
    d = fit_data
    r_finer = np.asarray(spectral_residuals(psd_finer, d.db, d.noise, d.weights), float).reshape(-1)
    r_finer = np.concatenate([r_finer, rep_fd.residuals[r_finer.size:]])  # the prior's entries do not change
    shift = parameter_shift(rep_fd.jacobian, rep_fd.residuals, r_finer)
    short = remaining_step(rep_fd.jacobian, rep_fd.residuals)
    conditioning = None  # what the material held fixed passes on, in the reported unknowns
    if coupling is not None:
        conditioning = np.zeros((theta_all.size, theta_all.size))
        conditioning[:k, :k] = coupling.covariance([f for f in coupling.fields if f not in freed])
    std_z, _, parts = fit_std(rep_fd.jacobian, rep_fd.residuals, bins, corr, shift, runs=len(d.runs),
                              bins_per_run=d.weights.shape[1], conditioning=conditioning)
    texture, textured = texture_std(*rep_points, rep_fd.z, rep_fd.jacobian)
    # a descent stopped by its iteration budget: the way still to go; one stopped in the cost's texture
    std_z = np.sqrt(std_z**2 + short**2 + textured**2)
    held_std = None
    if coupling is not None and freed:
        held_std = fit_std(fd.jacobian, fd.residuals, bins, corr, runs=len(d.runs), bins_per_run=d.weights.shape[1],
                           conditioning=coupling.covariance())[0]
        held_std = np.hypot(held_std, texture_std(*held_points, fd.z, fd.jacobian)[1])
        prior_std = np.array([coupling.std[coupling.fields.index(f)] for f in freed]) / rep_scale[k:]
        std_z = joint_std_floor(std_z, held_std, prior_std, len(d.runs))
    all_fine = RailSimulator(fine_model, data, rep_spec, span, dt_s=fine.dt_s, float64=True) if (
        freed or len(data.runs) != len(fit_data.runs)) else fine
    with clock.stage(f"the spectra of the rail's {len(data.runs)} runs"):
        psd = all_fine.spectra(theta_all)[0]
    table = None
    noise_db = 10 / np.log(10) / np.sqrt(s_eff)
    if compare:
        reporting = _label(fine_model, fine.dt_s)
        rows = {}
        for m in comparison_models(coarse_sim.model, fine_model):
            if m is fine_model:
                rows[reporting] = psd
            else:
                sim = RailSimulator(m, data, rep_spec, span)
                with clock.stage(f"the comparison's {_label(m, sim.dt_s)}"):
                    rows[_label(m, sim.dt_s)] = sim.spectra(theta_all[None])[0]
        keep = np.array([r in fit_data.runs for r in data.runs])
        halved = fidelity_table(data.rail, [r.run_id for r in fit_data.runs], d.frequency_Hz, d.noise, d.psd,
                                reporting, {reporting: psd[keep], _label(fine_model, finer.dt_s): psd_finer},
                                noise_db)
        table = pd.concat([fidelity_table(data.rail, [r.run_id for r in data.runs], data.frequency_Hz, data.noise,
                                          data.psd, reporting, rows, noise_db),
                           halved[halved.model != reporting]], ignore_index=True)
    info = {"coarse_model": _label(coarse_sim.model, coarse_sim.dt_s), "reporting_model": _label(fine_model, fine.dt_s),
            "reporting_segment_links": fine_model.segment_links, "reporting_dt_s": fine.dt_s, "step": conv,
            "stage_s": clock.seconds, "fine_iterations": fd.iterations, "fine_jacobians": fd.jacobians,
            "fine_widened": fd.widened,
            "fine_cost": fd.cost,
            "fine_start": {"candidates": [dict(zip(names, map(float, c * scale)))
                                          for c in np.asarray(chosen["candidates"])],
                           "fine_costs": chosen["costs"], "chosen": chosen["best"]},
            "coarse": dict(zip(names, map(float, theta_c))),
            "coarse_minus_fine": dict(zip(names, map(float, theta_c - theta))),
            "std_parts": {"residual_variance_per_dof": parts["s2"], "effective_bins": parts["n_eff"],
                          "bin_correlation_factor": corr, "effective_segments": s_eff,
                          **{key: dict(zip(rep_spec.names, map(float, x * rep_scale))) for key, x in (
                              ("gauss_newton", parts["gauss_newton_std"]),
                              ("run_clustered", parts["run_clustered_std"]),
                              ("finer_step_shift", shift), ("remaining_step", short),
                              ("cost_texture", textured))},
                          "material": None if coupling is None else
                          dict(zip(names, map(float, parts["conditioning_std"][:k] * scale))),
                          "material_shifts": None if coupling is None else coupling.shifts_si(names, scale)},
            "cost_texture": texture.as_dict(), "record_noise_dB": float(noise_db)}
    material = dict(zip(freed, map(float, theta_all[k:])))
    if coupling is not None and freed:
        info["joint_material"] = {
            "fields": list(freed), "iterations": rep_fd.iterations, "jacobians": rep_fd.jacobians,
            "cost": rep_fd.cost, "held_material_fit": dict(zip(names, map(float, fd.z * scale))),
            "held_material_std": dict(zip(names, map(float, held_std * scale))),
            "std_floor": "no sandwich with these runs: each std no smaller than the held fit's or the prior's"
                         if len(d.runs) <= theta_all.size else None,
            "values": {f: {"hysteresis": float(coupling.values[coupling.fields.index(f)]), "joint": material[f],
                           "std": float(coupling.std[coupling.fields.index(f)]), "joint_std": float(sd)}
                       for f, sd in zip(freed, std_z[k:] * rep_scale[k:])}}
    return FineResult(theta, std_z[:k] * scale, psd, info, table, material)


CORRECTED_SPAN = 1 / 3
"""The stick–slip corrected grid's span, as a fraction of the span rule's at the coarse optimum
(:func:`fitting.friction.stick_slip_span`).  At a ninth, `fit-friction`'s rail B on rig-baseline could
move μ0 by at most ±0.0043 from the coarse optimum 0.2718, and stayed at +4.8 % of the truth 0.26; the
corrected cost averaged over 3 coarse realisations was lowest 0.012 below it (docs/friction.md).  The
close loop's corrected grid had a third, and its rail B came out at +1.0 %."""


TARGET_REALISATIONS = 3
"""The corrected grid's target, measured statistics − (fine − coarse at θc), is three realisations of a
chaotic record: the record's, the fine model's and the coarse model's at θc, each taken to scatter as a
grid point does.  That is an upper bound: on rig-baseline rail B the band levels at θc scattered by
0.81 dB rms (fine) and 0.95 dB (coarse) over six realisations, the grid's points about their response
surface by 1.8–2.2 dB (docs/friction.md, *The corrected grid's realisation scatter*)."""


def fine_stick_slip_fit(coarse_sim, fine_model, data, theta_c: np.ndarray, coarse_std: np.ndarray,
                        theta_range: np.ndarray, *, points: int, rounds: int, compare: bool,
                        state: ResumeState | None, progress: bool) -> FineResult:
    """Stick–slip rail: a grid on the coarse model corrected by the fine model's offset at ``theta_c``.

    The fine model runs at the converged step; its band statistics at the coarse optimum give the
    offset o = S_fine(θc) − S_coarse(θc) (B, bands), and a grid on the coarse model about θc, over
    :data:`CORRECTED_SPAN` of the span the coarse grid's rule gives there
    (:func:`fitting.friction.stick_slip_span` at θc; the coarse grid took it at its start), matches the
    measured statistics minus o (an additive, zeroth-order correction of the coarse model).  The
    std has the last grid's spread, the realisation scatter of the search
    (:func:`fitting.grid_scatter.realisation_std` on the grid's response surface; the target is three
    realisations: the record, the fine and the coarse model at θc), the coarse-vs-fine difference and,
    in quadrature, the shift that the fine statistics' change on the step check's last halving
    (``info["step"]["last_halving_dB"]``, :func:`band_level_change_db`) would cause, to first order
    through the surface's sensitivities: a stick–slip step may be the finest tried and still not
    converged.  Where it is, that halving is the one *to* the step, taken for the next one's (it bounds
    the next where the step's error shrinks on halving).  It costs no simulation: a fine one of the rail
    at half the step did before, for a shift of the same size on rig-baseline rail B (docs/friction.md).
    """
    from .friction import RailSimulator, grid_search, stick_slip_span
    from .grid_scatter import ResponseSurface, realisation_std

    spec = coarse_sim.spec
    span = stick_slip_span(theta_c) * CORRECTED_SPAN
    clock = StageClock(f"grid rail {data.rail} · fine K={fine_model.segment_links}", progress)
    with clock.stage("step convergence"):
        conv = converged_step(fine_model, data, spec, theta_c, theta_range, state, "fine_step", max_halvings=2)
    fine = RailSimulator(fine_model, data, spec, theta_range, dt_s=conv["dt_s"])
    clock.label = label = f"grid rail {data.rail} · coarse corrected to fine {_label(fine_model, fine.dt_s)}"
    saved = None if state is None else state.get("fine_offset")
    if saved is None:
        with clock.stage("the fine model's offset at the coarse optimum"):
            both = [s.spectra(theta_c[None])[0] for s in (fine, coarse_sim)]
        saved = (fine.statistics_db(both[0]) - coarse_sim.statistics_db(both[1])).tolist()
        if state is not None:
            state["fine_offset"] = saved
    offset = np.asarray(saved)
    target = coarse_sim.statistics_db(data.psd) - offset
    halving = np.asarray(conv["last_halving_dB"])  # the step check's last halving, for the next one's (B, bands)
    with clock.stage("the corrected grid"):
        grid = grid_search(coarse_sim, theta_c, span=span, points=points, rounds=rounds,
                           progress=progress, state=state, key="fine_grid", target=target, label=label)
    theta = grid.theta
    with clock.stage(f"the fine spectra of the rail's {len(data.runs)} runs"):
        psd = fine.spectra(theta[None])[0]
    surface = ResponseSurface(grid.points, grid.statistics, theta_c, span / 2)
    scatter = realisation_std(surface, target, theta_c, span, points=points, rounds=rounds,
                              target_realisations=TARGET_REALISATIONS)
    active = surface.active
    half_shift = np.zeros(len(theta))
    half_shift[active] = np.linalg.pinv(surface.jacobian(theta)[:, active]) @ -halving.reshape(-1)
    std = np.sqrt(grid.std**2 + scatter**2 + (theta - theta_c) ** 2 + half_shift**2)
    table = None
    if compare:
        reporting = _label(fine_model, fine.dt_s)
        rows = {reporting: psd}
        for m in comparison_models(coarse_sim.model, fine_model):
            if m is not fine_model:
                sim = coarse_sim if m is coarse_sim.model else RailSimulator(m, data, spec, theta_range)
                with clock.stage(f"the comparison's {_label(m, sim.dt_s)}"):
                    rows[_label(m, sim.dt_s)] = sim.spectra(theta[None])[0]
        table = fidelity_table(data.rail, [r.run_id for r in data.runs], data.frequency_Hz, data.noise, data.psd,
                               reporting, rows, float("nan"))
    names = spec.names
    info = {"coarse_model": _label(coarse_sim.model, coarse_sim.dt_s), "reporting_model": _label(fine_model, fine.dt_s),
            "reporting_segment_links": fine_model.segment_links, "reporting_dt_s": fine.dt_s, "step": conv,
            "stage_s": clock.seconds, "coarse": dict(zip(names, map(float, theta_c))),
            "coarse_minus_fine": dict(zip(names, map(float, theta_c - theta))),
            "std_parts": {"grid_spread": dict(zip(names, map(float, grid.std))),
                          "realisation_scatter": dict(zip(names, map(float, scatter))),
                          "coarse_vs_fine": dict(zip(names, map(float, np.abs(theta - theta_c)))),
                          "finer_step_shift": dict(zip(names, map(float, half_shift)))},
            "statistics_offset_dB": offset.tolist(),
            "statistics_scatter_dB": float(np.sqrt(np.mean(surface.scatter**2))),
            "coarse_std": dict(zip(names, map(float, coarse_std)))}
    return FineResult(theta, std, psd, info, table)

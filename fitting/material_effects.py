"""Material effects in tensile hysteresis tests: residual analysis, signatures, diagnosis.

The hysteresis half of closing the loop (issue 6): fit the base Zener_M model
(:func:`fitting.hysteresis.fit_hysteresis`), analyse what it leaves in the
force residual (measured − model), rank the material effects of the catalog
(:data:`jaxchain.effects.MATERIAL_EFFECTS`) by how well the residual's
structure matches each one's signature, fit the top candidates together with
p1–p5 (the same tensile model with the effect switched on,
:mod:`fitting.tensile`), and keep an effect only when a penalised criterion
says it explains the residual.  Effects are added one after another, each
round starting from the model improved by the previous one.

Residual analysis (:func:`analyse_residuals`)
---------------------------------------------
The residual r = measured − model at every sample is binned against the
crosshead rate, the force level (the model's force, free of noise), the cycle
number and the branch (loading: crosshead moving out; unloading: moving back;
cycle c is the c-th loading ramp with the unloading that follows it, cycle 0
the first loading from the unstretched sample).  Cycle-to-cycle drift is the
trend and spread of the per-cycle residual means.  The force noise σ is
estimated from the measured force alone: for white noise the second
difference has standard deviation √6·σ, and its median absolute deviation
(×1.4826) ignores the few samples at the reversals where the signal itself
bends (:func:`estimate_force_noise`).  The **structure score**
s = 1 − σ²/MSE is the fraction of the residual's variance that is not noise:
0 for a model that leaves only noise, near 1 for a structured misfit; the
residual counts as noise when s < :data:`NOISE_STRUCTURE_LIMIT` (RMSE within
12 % of σ: the displacement noise reaches the model through the fitted
crosshead ramps and leaves a few per cent above σ even with the true law).
The lag-1 autocorrelation of the residual, which also estimates s when the
structured part is smooth, is reported per test beside it.

Signatures (:data:`SIGNATURES`)
-------------------------------
``maxwell2`` — a second Maxwell arm with a relaxation time unlike the first
arm's.  A slower arm keeps relaxing over several cycles where the base model
has settled after the first: the residual's cycle mean **drifts from cycle to
cycle**, most in the slow tests.  A faster (or slower) arm changes the loop's
width with the rate in a way one arm cannot: the **loading–unloading
asymmetry of the residual changes with the rate**.

``stiffening`` — k1 + p6·Δq⁺, a convex elastic force–deformation curve.
No new time scale, so no drift; the residual **grows with the force level**
(deformation), **with the same sign at all rates**.

Binned, these are (``ResidualAnalysis.statistics``; a *share* is the fraction
of the residual's structured variance MSE − σ² carried by the means over the
named groups, a χ²/dof compares group means with their standard error σ/√n,
1 meaning noise): ``drift_share`` (test × cycle beyond test) and
``drift_chi2``; ``asymmetry_share`` (rate × branch beyond rate) and
``asymmetry_rate_chi2``; ``force_share`` (force bin × branch, pooled over the
rates), ``force_chi2`` and ``force_consistency`` = Σ_bins |Σ_rates m| /
Σ_bins Σ_rates |m| ∈ [0, 1] (1 when every rate's bin mean has the same sign).
:func:`signature_scores` condenses them: maxwell2 = drift_share +
asymmetry_share, stiffening = force_share · force_consistency.

**The ranking uses each signature in its exact form** (:func:`template_gains`):
the force the effect adds at vanishing strength (a unit second arm with τ3 in
each decade from 1 ms to 1000 s; ∂F/∂p6 at p6 = 0), with what p1–p5 can
absorb projected out, matched against the residual.  The gain is the share of
the structured residual one Gauss–Newton step with that template would
remove (a score test).  It is cheap (one Jacobian) and, unlike the binned
scores, separates a fast second arm from stiffening: after the base fit has
compensated, both leave rate-dependent loops with force-level structure.  On
the synthetic tests of tests/test_material_effects.py the gains are 0.97
(maxwell2) / 0.00 (stiffening) on slow-arm data, 0.68 / 0.97 on stiffening
data, 0.10 / 0.18 on data without an effect; the binned scores put the
candidates in the same order there, with much smaller margins.  The
ranking only orders the fits; the decision is the fits'.

Choosing honestly (:func:`diagnose_material`)
---------------------------------------------
A candidate is fitted with p1–p5 and its own parameters together, by
Levenberg–Marquardt on the force residual with a forward-mode JAX Jacobian
(:data:`FIT_STARTS` starts for the effect's parameters, all at once:
``maxwell2`` relaxation times one per decade from 1 ms to 1000 s, arm
stiffness p1/2; ``stiffening`` p6 from 0 to a doubling of k1 at the largest
deformation; p1–p5 start from the model it is added to).  The base fit is
first refined by the same solver, so that no candidate is credited with what
more iterations of the base model would have given.  Candidates are compared
by the Bayesian information criterion over all samples,
BIC = n·ln(RSS/n) + k·ln n.  One is **accepted only if ΔBIC <**
:data:`BIC_THRESHOLD` (−10: "very strong" evidence on Kass and Raftery's
scale) **and the RMSE falls by at least** :data:`MIN_RMSE_DROP` (2 %).  The
second condition is needed: BIC assumes white residuals, but the
displacement noise reaches the model through the fitted crosshead ramps as
an error correlated along each ramp, which any extra parameter can partly
absorb — on the synthetic control without an effect (tests) both candidates
reach ΔBIC −41 and −50 while the RMSE falls by 0.8–0.9 %.  Of the candidates
that pass in a round the one with the lowest BIC is added; the next round
looks for a further effect on top of it.  On data without an effect nothing
is added.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jaxchain.effects import EFFECT_FIELDS, MATERIAL_EFFECTS
from jaxchain.io import write_json_atomic
from jaxchain.params import EffectParams, ZenerParams

from ._lm import gauss_newton_covariance, lm_scan
from .hysteresis import (
    PAPER_UNITS,
    PARAMETERS,
    HysteresisFit,
    HysteresisProblem,
    fit_hysteresis,
    value_and_jacobian,
)
from .hysteresis_data import HysteresisData, load_hysteresis
from .tensile import force_history, material_effects

BIC_THRESHOLD = -10.0
"""An effect is accepted only if ΔBIC = BIC(with) − BIC(without) is below this."""

MIN_RMSE_DROP = 0.02
"""… and only if the RMSE falls by at least this fraction of the RMSE without it."""

NOISE_STRUCTURE_LIMIT = 0.2
"""The residual counts as noise when its structure score 1 − σ²/MSE is below this (RMSE < 1.12·σ)."""

FORCE_BINS = 8
"""Force-level bins between 0 and the largest f_max of the tests."""

SIGNATURES = {
    "maxwell2": "the residual depends on the rate and drifts from cycle to cycle, or its loading–unloading "
                "asymmetry changes with the rate (a second, slower or faster relaxation time)",
    "stiffening": "the residual grows with the force level (convex force–deformation curve), with the same sign "
                  "at all rates, and does not drift from cycle to cycle",
}
"""The residual signature that points to each material effect (module docstring)."""

EFFECT_PARAMETERS = {
    "maxwell2": ("k_N_per_m", "d_Ns_per_m", "tau_s"),
    "stiffening": ("p6_N_per_m2",),
}
"""The reported parameters of each effect (SI); ``tau_s`` = d/k is derived."""

_THETA_BOUND = 12.0
_P6_BOUNDS = (-0.9, 50.0)  # p6 in units of p1/Δq_max: k1 stays positive over the tested deformations
FIT_STARTS = 7
"""Starts of every candidate fit (the same number for all, so that all share one compiled solver)."""

_MAXWELL2_TAU_STARTS_S = tuple(10.0**k for k in range(-3, 4))  # one per decade, 1 ms … 1000 s
_MAXWELL2_K_START = 0.5  # × p1 of the model it is added to
_STIFFENING_STARTS = (0.0, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0)  # × p1/Δq_max
_PAD_BUCKET = 1024  # records are padded to a multiple of this: datasets of similar size share compiled code
_SI_FIELDS = tuple(f.name for f in dataclasses.fields(ZenerParams))
_STATE_VERSION = 1


# =========================================================================== noise and residual analysis


def estimate_force_noise(data: HysteresisData) -> tuple[float, dict[str, float]]:
    """Force noise σ from the measured force alone, by robust second differences.

    σ_test = 1.4826·MAD(Δ²F)/√6 (white noise: std(Δ²F) = √6·σ; the median
    ignores the reversals, where the force itself bends).

    Returns:
        (σ over all tests, sample-weighted RMS of the tests' σ; {test_id: σ_test}), N.
    """
    per_test = {}
    for test in data.tests:
        d2 = np.diff(test.force_N, 2)
        per_test[test.test_id] = float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))
    weights = np.array([t.n_samples for t in data.tests], float)
    sigma = float(np.sqrt(np.sum(weights * np.array(list(per_test.values())) ** 2) / weights.sum()))
    return sigma, per_test


def branch_and_cycle(drive_displacement_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Loading flag and cycle number of every sample, from the (smooth) drive displacement.

    A sample belongs to the interval that ends at it (sample 0 to the first
    loading ramp); cycle c is the c-th loading ramp and the unloading after it.

    Returns:
        loading (bool, shape (n,)), cycle (int, shape (n,)).
    """
    step = np.diff(drive_displacement_m)
    loading = np.concatenate([[True], step >= 0])
    starts = np.concatenate([[False], loading[1:] & ~loading[:-1]])
    return loading, np.cumsum(starts)


def _chi2_of_means(means: np.ndarray, counts: np.ndarray, sigma: float, about_mean: bool) -> float:
    """χ²/dof of bin means with standard errors σ/√n (about their weighted mean or about 0)."""
    keep = counts > 0
    means, counts = means[keep], counts[keep]
    dof = means.size - (1 if about_mean else 0)
    if dof < 1 or sigma <= 0:
        return 0.0
    centre = np.sum(counts * means) / counts.sum() if about_mean else 0.0
    return float(np.sum(counts * (means - centre) ** 2) / sigma**2 / dof)


@dataclasses.dataclass(frozen=True)
class ResidualAnalysis:
    """The structure of a hysteresis fit's force residual r = measured − model.

    Attributes:
        per_test: one row per test: ``test_id, rate_mm_s, f_max_N, samples, rmse_N, mean_N,
            noise_N, structure, lag1_autocorrelation`` (structure = 1 − σ²/MSE of that test).
        by_rate: one row per crosshead rate: ``rate_mm_s, samples, mean_N, rmse_N,
            loading_mean_N, unloading_mean_N, asymmetry_N`` (loading − unloading mean).
        by_force: one row per rate and force-level bin (model force):
            ``rate_mm_s, force_bin_N`` (bin centre), ``force_low_N, force_high_N, samples, mean_N, rmse_N``.
        by_cycle: one row per test and cycle: ``test_id, rate_mm_s, cycle, samples, mean_N,
            rmse_N, loading_mean_N, unloading_mean_N``.
        by_branch: one row per rate and branch: ``rate_mm_s, branch`` ("loading"/"unloading"),
            ``samples, mean_N, rmse_N``.
        drift: one row per test: ``test_id, rate_mm_s, cycles, slope_N_per_cycle``
            (least-squares trend of the cycle means), ``spread_N`` (their standard deviation),
            ``chi2_per_dof`` (of the cycle means about their mean, against σ/√n).
        statistics: the pooled signature statistics (module docstring): ``drift_chi2,
            asymmetry_rate_chi2, rate_chi2, force_chi2, force_consistency, rate_share,
            drift_share, asymmetry_share, force_share``.
        scores: binned signature score of each material effect, {name: score ≥ 0}
            (:func:`signature_scores`).
        rmse_N: RMS residual over all samples.
        noise_N: the force noise σ estimated from the data (:func:`estimate_force_noise`).
        structure_score: 1 − σ²/MSE over all samples, clipped to [0, 1].
        residual_N: measured − model per test, shapes (n_i,).
        model_force_N: the model's force per test, shapes (n_i,).
        time_s: sample times per test, shapes (n_i,).
        test_ids: the tests, in order.
        label: what was analysed (e.g. "base model").
    """

    per_test: pd.DataFrame
    by_rate: pd.DataFrame
    by_force: pd.DataFrame
    by_cycle: pd.DataFrame
    by_branch: pd.DataFrame
    drift: pd.DataFrame
    statistics: dict[str, float]
    scores: dict[str, float]
    rmse_N: float
    noise_N: float
    structure_score: float
    residual_N: tuple[np.ndarray, ...]
    model_force_N: tuple[np.ndarray, ...]
    time_s: tuple[np.ndarray, ...]
    test_ids: tuple[str, ...]
    label: str = ""

    @property
    def is_noise(self) -> bool:
        """Whether the residual is noise (structure score below :data:`NOISE_STRUCTURE_LIMIT`)."""
        return self.structure_score < NOISE_STRUCTURE_LIMIT

    def ranking(self, candidates=MATERIAL_EFFECTS) -> list[tuple[str, float]]:
        """The candidates with their signature scores, best first (catalog order on ties)."""
        return sorted(((c, self.scores.get(c, 0.0)) for c in candidates), key=lambda cs: -cs[1])

    def summary(self) -> str:
        """One line: RMSE, noise, structure and the signature statistics."""
        stats = ", ".join(f"{k} {v:.3g}" for k, v in self.statistics.items())
        return (f"{self.label}: RMSE {self.rmse_N:.3f} N, noise {self.noise_N:.3f} N, structure "
                f"{self.structure_score:.3f} ({'noise' if self.is_noise else 'structured'}); {stats}")

    def figure(self) -> Figure:
        """Four panels: RMSE per test beside the noise; mean residual over force level
        per rate; cycle means per test; loading and unloading means per rate.
        A new Agg figure, not shown."""
        fig = Figure(figsize=(11, 7.5), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.subplots(2, 2)
        pt = self.per_test
        ax[0, 0].bar(range(len(pt)), pt["rmse_N"], color="C0")
        ax[0, 0].axhline(self.noise_N, color="k", lw=0.8, ls="--", label=f"noise {self.noise_N:.2f} N")
        ax[0, 0].set_xticks(range(len(pt)), pt["test_id"], rotation=60, fontsize=7)
        ax[0, 0].set_ylabel("RMSE (N)")
        ax[0, 0].set_title(f"per test; overall {self.rmse_N:.2f} N, structure {self.structure_score:.2f}", fontsize=9)
        ax[0, 0].legend(fontsize=7)
        for k, (rate, grp) in enumerate(self.by_force.groupby("rate_mm_s")):
            ax[0, 1].plot(grp["force_bin_N"], grp["mean_N"], "o-", ms=3, color=f"C{k}", label=f"{rate:g} mm/s")
        ax[0, 1].axhline(0.0, color="k", lw=0.5)
        ax[0, 1].set_xlabel("model force (N)")
        ax[0, 1].set_ylabel("mean residual (N)")
        ax[0, 1].set_title(f"force level: χ²/dof {self.statistics['force_chi2']:.3g}, same sign "
                           f"{self.statistics['force_consistency']:.2f}", fontsize=9)
        ax[0, 1].legend(fontsize=7)
        for k, (tid, grp) in enumerate(self.by_cycle.groupby("test_id", sort=False)):
            ax[1, 0].plot(grp["cycle"], grp["mean_N"], "o-", ms=3, color=f"C{k % 10}", label=tid)
        ax[1, 0].axhline(0.0, color="k", lw=0.5)
        ax[1, 0].set_xlabel("cycle")
        ax[1, 0].set_ylabel("cycle mean residual (N)")
        ax[1, 0].set_title(f"cycle to cycle: drift χ²/dof {self.statistics['drift_chi2']:.3g}", fontsize=9)
        ax[1, 0].legend(fontsize=6, ncol=2)
        br = self.by_rate
        x = np.arange(len(br))
        ax[1, 1].bar(x - 0.2, br["loading_mean_N"], 0.4, label="loading", color="C1")
        ax[1, 1].bar(x + 0.2, br["unloading_mean_N"], 0.4, label="unloading", color="C2")
        ax[1, 1].axhline(0.0, color="k", lw=0.5)
        ax[1, 1].set_xticks(x, [f"{r:g} mm/s" for r in br["rate_mm_s"]], fontsize=8)
        ax[1, 1].set_ylabel("mean residual (N)")
        ax[1, 1].set_title(f"branches: asymmetry-vs-rate χ²/dof {self.statistics['asymmetry_rate_chi2']:.3g}",
                           fontsize=9)
        ax[1, 1].legend(fontsize=7)
        fig.suptitle(f"residual (measured − model) of the {self.label or 'fit'}", fontsize=10)
        return fig


def analyse_residuals(
    problem: HysteresisProblem,
    residual_N,
    *,
    noise: tuple[float, dict[str, float]] | None = None,
    label: str = "",
) -> ResidualAnalysis:
    """Bin and score the residual (measured − model) of a hysteresis fit.

    Args:
        problem: the fitted problem (tests, drive displacements).
        residual_N: measured − model force per test (shapes (n_i,)), or the
            padded array (T, n) / its flat form (T·n,).
        noise: (σ, {test_id: σ}) if already estimated (:func:`estimate_force_noise`).
        label: what the residual belongs to, for the summary and figure.
    """
    tests = problem.data.tests
    if not isinstance(residual_N, (list, tuple)):
        padded = np.asarray(residual_N).reshape(problem.mask.shape)
        residual_N = tuple(padded[i, : t.n_samples] for i, t in enumerate(tests))
    residual_N = tuple(np.asarray(r, float) for r in residual_N)
    sigma, sigma_test = estimate_force_noise(problem.data) if noise is None else noise
    model = tuple(t.force_N - r for t, r in zip(tests, residual_N))
    frames = []
    for i, (t, r) in enumerate(zip(tests, residual_N)):
        loading, cycle = branch_and_cycle(problem.drive_displacement_m[i])
        frames.append(pd.DataFrame({
            "test_id": t.test_id, "rate_mm_s": t.rate_m_per_s * 1e3, "f_max_N": t.f_max_N,
            "residual_N": r, "model_N": model[i], "loading": loading, "cycle": cycle,
        }))
    df = pd.concat(frames, ignore_index=True)

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")

    per_test = []
    for t, r in zip(tests, residual_N):
        s = sigma_test[t.test_id]
        mse = float(np.mean(r**2))
        lag1 = float(np.corrcoef(r[:-1], r[1:])[0, 1]) if r.size > 2 and np.std(r) > 0 else 0.0
        per_test.append({"test_id": t.test_id, "rate_mm_s": t.rate_m_per_s * 1e3, "f_max_N": t.f_max_N,
                         "samples": r.size, "rmse_N": math.sqrt(mse), "mean_N": float(np.mean(r)), "noise_N": s,
                         "structure": float(np.clip(1.0 - s**2 / mse, 0.0, 1.0)) if mse > 0 else 0.0,
                         "lag1_autocorrelation": lag1})
    per_test = pd.DataFrame(per_test)

    by_rate = []
    for rate, g in df.groupby("rate_mm_s"):
        lo, un = g.loc[g.loading, "residual_N"], g.loc[~g.loading, "residual_N"]
        by_rate.append({"rate_mm_s": rate, "samples": len(g), "mean_N": float(g.residual_N.mean()),
                        "rmse_N": rms(g.residual_N), "loading_mean_N": float(lo.mean()) if len(lo) else 0.0,
                        "unloading_mean_N": float(un.mean()) if len(un) else 0.0, "_n_load": len(lo),
                        "_n_unload": len(un)})
    by_rate = pd.DataFrame(by_rate)
    by_rate["asymmetry_N"] = by_rate.loading_mean_N - by_rate.unloading_mean_N

    edges = np.linspace(0.0, max(t.f_max_N for t in tests), FORCE_BINS + 1)
    df["force_bin"] = np.clip(np.digitize(df.model_N, edges) - 1, 0, FORCE_BINS - 1)
    by_force = (df.groupby(["rate_mm_s", "force_bin"]).residual_N
                .agg(samples="size", mean_N="mean", rmse_N=lambda x: rms(x)).reset_index())
    by_force.insert(1, "force_bin_N", 0.5 * (edges[by_force.force_bin] + edges[by_force.force_bin + 1]))
    by_force.insert(2, "force_low_N", edges[by_force.force_bin])
    by_force.insert(3, "force_high_N", edges[by_force.force_bin + 1])

    by_cycle = []
    for (tid, cyc), g in df.groupby(["test_id", "cycle"], sort=False):
        lo, un = g.loc[g.loading, "residual_N"], g.loc[~g.loading, "residual_N"]
        by_cycle.append({"test_id": tid, "rate_mm_s": g.rate_mm_s.iloc[0], "cycle": int(cyc), "samples": len(g),
                         "mean_N": float(g.residual_N.mean()), "rmse_N": rms(g.residual_N),
                         "loading_mean_N": float(lo.mean()) if len(lo) else float("nan"),
                         "unloading_mean_N": float(un.mean()) if len(un) else float("nan")})
    by_cycle = pd.DataFrame(by_cycle)

    by_branch = (df.assign(branch=np.where(df.loading, "loading", "unloading"))
                 .groupby(["rate_mm_s", "branch"]).residual_N
                 .agg(samples="size", mean_N="mean", rmse_N=lambda x: rms(x)).reset_index())

    drift, drift_chi2 = [], []
    for t in tests:
        g = by_cycle[by_cycle.test_id == t.test_id]
        c, m, n = g.cycle.to_numpy(float), g.mean_N.to_numpy(), g.samples.to_numpy(float)
        slope = float(np.polyfit(c, m, 1, w=np.sqrt(n))[0]) if c.size >= 2 else 0.0
        chi2 = _chi2_of_means(m, n, sigma_test[t.test_id], about_mean=True)
        if c.size >= 2:
            drift_chi2.append(chi2)
        drift.append({"test_id": t.test_id, "rate_mm_s": t.rate_m_per_s * 1e3, "cycles": int(c.size),
                      "slope_N_per_cycle": slope, "spread_N": float(np.std(m)) if m.size else 0.0,
                      "chi2_per_dof": chi2})
    drift = pd.DataFrame(drift)

    # asymmetry across rates: difference of two means, standard error σ·√(1/n_l + 1/n_u)
    if len(by_rate) >= 2:
        n_eff = 1.0 / (1.0 / by_rate._n_load.clip(lower=1) + 1.0 / by_rate._n_unload.clip(lower=1))
        asym_chi2 = _chi2_of_means(by_rate.asymmetry_N.to_numpy(), n_eff.to_numpy(float), sigma, about_mean=True)
    else:
        asym_chi2 = 0.0
    rate_chi2 = _chi2_of_means(by_rate.mean_N.to_numpy(), by_rate.samples.to_numpy(float), sigma, about_mean=True)
    force_pool = df.groupby("force_bin").residual_N.agg(["mean", "size"])
    force_chi2 = _chi2_of_means(force_pool["mean"].to_numpy(), force_pool["size"].to_numpy(float), sigma,
                                about_mean=False)
    table = by_force.pivot(index="force_bin", columns="rate_mm_s", values="mean_N").fillna(0.0).to_numpy()
    total = np.sum(np.abs(table))
    consistency = float(np.sum(np.abs(table.sum(axis=1))) / total) if total > 0 else 0.0
    r_all = np.concatenate(residual_N)
    mse = float(np.mean(r_all**2))
    structured = mse - sigma**2  # the residual's variance beyond the noise

    def share(keys) -> float:
        """Fraction of the structured variance carried by the means over groups of ``keys``."""
        if structured <= 0:
            return 0.0
        means = df.groupby(keys).residual_N.transform("mean").to_numpy()
        return float(np.clip(np.mean(means**2) / structured, 0.0, 1.0))

    rate_share = share(["rate_mm_s"])
    stats = {"drift_chi2": float(np.mean(drift_chi2)) if drift_chi2 else 0.0, "asymmetry_rate_chi2": asym_chi2,
             "rate_chi2": rate_chi2, "force_chi2": force_chi2, "force_consistency": consistency,
             "rate_share": rate_share,
             "drift_share": max(share(["test_id", "cycle"]) - share(["test_id"]), 0.0),
             "asymmetry_share": max(share(["rate_mm_s", "loading"]) - rate_share, 0.0),
             "force_share": share(["force_bin", "loading"])}
    return ResidualAnalysis(
        per_test=per_test,
        by_rate=by_rate.drop(columns=["_n_load", "_n_unload"]),
        by_force=by_force.drop(columns=["force_bin"]),
        by_cycle=by_cycle,
        by_branch=by_branch,
        drift=drift,
        statistics=stats,
        scores=signature_scores(stats),
        rmse_N=math.sqrt(mse),
        noise_N=sigma,
        structure_score=float(np.clip(1.0 - sigma**2 / mse, 0.0, 1.0)) if mse > 0 else 0.0,
        residual_N=residual_N,
        model_force_N=model,
        time_s=tuple(t.time_s for t in tests),
        test_ids=tuple(t.test_id for t in tests),
        label=label,
    )


def signature_scores(statistics: dict[str, float]) -> dict[str, float]:
    """Binned signature score of each material effect from the pooled statistics (module docstring):
    maxwell2 = drift_share + asymmetry_share, stiffening = force_share · force_consistency."""
    return {
        "maxwell2": statistics["drift_share"] + statistics["asymmetry_share"],
        "stiffening": statistics["force_share"] * statistics["force_consistency"],
    }


# =========================================================================== the extended model and its fit
#
# The fits use one parameter vector for every candidate set: θ = (θ1 … θ5, θk, θτ, θ6) with
# p = p_ref·e^θ for p1–p5, k3 = k_ref·e^θk, τ3 = τ_ref·e^θτ (d3 = k3·τ3), p6 = p6_ref·θ6, and the
# tensile model with both material effects switched on.  An effect that is not a candidate is held
# at its neutral value — k3 = 0 (the arm's force stays exactly 0) or p6 = 0 — which gives the base
# model's numbers exactly (tests/test_material_effects.py), and its parameters are frozen in the
# Levenberg–Marquardt step.  So every candidate fit of a dataset runs the same compiled code: on this
# 2-core machine compiling costs more than fitting.

_FIT_EFFECTS = frozenset(MATERIAL_EFFECTS)
_N_THETA = 8
_SLOTS = {"maxwell2": (5, 6), "stiffening": (7,)}


def _order(effects) -> tuple[str, ...]:
    """Effects in catalog order."""
    names = material_effects(effects)
    return tuple(e for e in MATERIAL_EFFECTS if e in names)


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
    base = scales[:5] * jnp.exp(theta[:5])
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
    for e in MATERIAL_EFFECTS:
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
    return _Arrays(*dev, n_samples=int(mask.sum()), shape=strain.shape,
                   max_strain_m=float(np.max(strain * mask)))


def _scales(base: ZenerParams, arrays: _Arrays) -> np.ndarray:
    """Reference values of θ: the base model's p1–p5, k_ref = p1, τ_ref = 1 s, p6_ref = p1/Δq_max."""
    ref = np.array([float(getattr(base, f)) for f in _SI_FIELDS])
    return np.concatenate([ref, [ref[0], 1.0, ref[0] / max(arrays.max_strain_m, 1e-9)]])


_LOWER = np.array([-_THETA_BOUND] * 7 + [_P6_BOUNDS[0]])
_UPPER = np.array([_THETA_BOUND] * 7 + [_P6_BOUNDS[1]])


def _theta_of(mat: ZenerParams, fx: EffectParams, scales: np.ndarray) -> np.ndarray:
    """θ (8,) of given parameters (inverse of :func:`_unpack` where the effects are on)."""
    k3 = float(fx.maxwell2_k_N_per_m)
    k3 = k3 if k3 > 0 else float(scales[5])  # an arm that is off: any positive value, it is masked
    return np.concatenate([
        np.log(np.array([float(getattr(mat, f)) for f in _SI_FIELDS]) / scales[:5]),
        [math.log(k3 / scales[5]), math.log(float(fx.maxwell2_d_Ns_per_m) / k3 / scales[6]),
         float(fx.stiffening_p6_N_per_m2) / scales[7]],
    ])


def _starts(theta_current: np.ndarray, candidate: str, scales: np.ndarray) -> np.ndarray:
    """The starts (:data:`FIT_STARTS` of them) for adding ``candidate``: the current θ, the candidate's parameters spread."""
    rows = np.repeat(theta_current[None, :], FIT_STARTS, axis=0)
    if candidate == "maxwell2":
        rows[:, 5] = math.log(_MAXWELL2_K_START)
        rows[:, 6] = np.log(np.array(_MAXWELL2_TAU_STARTS_S) / scales[6])
    else:
        rows[:, 7] = _STIFFENING_STARTS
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
        effect_std: standard deviations of the effects' reported parameters
            (Gauss–Newton/Fisher), {name: {param: std}}, SI.
        starts: number of starts; start_rss_N2: the final RSS of every start.
        fit_time_s: wall time of the fit (compilation included).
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

    @property
    def rmse_N(self) -> float:
        """RMS force residual."""
        return math.sqrt(self.rss_N2 / self.n_samples)

    @property
    def bic(self) -> float:
        """n·ln(RSS/n) + k·ln n."""
        return _bic(self.rss_N2, self.n_samples, self.n_params)

    def effect_values(self) -> dict[str, dict[str, float]]:
        """{effect: {param (SI, unit in the name): value}} (:data:`EFFECT_PARAMETERS`)."""
        return _effect_values(self.effects, self.effect_params)

    def to_json_dict(self) -> dict:
        """The state-file form (enough to rebuild the fit)."""
        return {"effects": list(self.effects), "theta": self.theta.tolist(), "rss_N2": self.rss_N2,
                "n_samples": self.n_samples, "n_params": self.n_params, "effect_std": self.effect_std,
                "starts": self.starts, "start_rss_N2": np.asarray(self.start_rss_N2).tolist(),
                "fit_time_s": self.fit_time_s}

    @classmethod
    def from_json_dict(cls, d: dict, scales: np.ndarray) -> EffectFit:
        """Rebuild a fit saved by :meth:`to_json_dict` (``scales``: the same reference values)."""
        effects = tuple(d["effects"])
        theta = np.array(d["theta"])
        mat, fx = _params_at(theta, effects, scales)
        return cls(effects, mat, fx, theta, float(d["rss_N2"]), int(d["n_samples"]), int(d["n_params"]),
                   d["effect_std"], int(d["starts"]), np.array(d["start_rss_N2"]), float(d["fit_time_s"]))


def _bic(rss: float, n: int, k: int) -> float:
    return n * math.log(rss / n) + k * math.log(n)


def _effect_values(effects, fx: EffectParams) -> dict[str, dict[str, float]]:
    out = {}
    if "maxwell2" in effects:
        k3, d3 = float(fx.maxwell2_k_N_per_m), float(fx.maxwell2_d_Ns_per_m)
        out["maxwell2"] = {"k_N_per_m": k3, "d_Ns_per_m": d3, "tau_s": d3 / k3}
    if "stiffening" in effects:
        out["stiffening"] = {"p6_N_per_m2": float(fx.stiffening_p6_N_per_m2)}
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
    # Fisher covariance of the fitted entries of θ; delta method to the reported SI parameters
    n, on = arrays.n_samples, np.flatnonzero(active)
    cov = gauss_newton_covariance(jac, float(r @ r), n, active)
    std = {}
    if "maxwell2" in effects:
        v = _effect_values(effects, fx)["maxwell2"]
        var_d = cov[5, 5] + cov[6, 6] + 2 * cov[5, 6]
        std["maxwell2"] = {"k_N_per_m": v["k_N_per_m"] * math.sqrt(max(cov[5, 5], 0.0)),
                           "d_Ns_per_m": v["d_Ns_per_m"] * math.sqrt(max(var_d, 0.0)),
                           "tau_s": v["tau_s"] * math.sqrt(max(cov[6, 6], 0.0))}
    if "stiffening" in effects:
        std["stiffening"] = {"p6_N_per_m2": float(scales[7]) * math.sqrt(max(cov[7, 7], 0.0))}
    return EffectFit(effects, mat, fx, th, float(cost[best]), n, int(on.size), std, int(starts.shape[0]), cost,
                     elapsed)


def model_residual(problem: HysteresisProblem, mat: ZenerParams, effects=(), effect_params: EffectParams | None = None,
                   arrays: _Arrays | None = None) -> tuple[np.ndarray, ...]:
    """measured − model force per test (shapes (n_i,)) for given parameters (SI)."""
    effects = _order(effects)
    arrays = _arrays(problem) if arrays is None else arrays
    fx = EffectParams() if effect_params is None else effect_params
    scales = np.concatenate([[float(getattr(mat, f)) for f in _SI_FIELDS], [1.0, 1.0, 1.0]])
    with jax.enable_x64(True):
        r = np.asarray(_residuals_jit(jnp.asarray(_theta_of(mat, fx, scales)), jnp.asarray(_active(effects)),
                                      jnp.asarray(scales), arrays.dt, arrays.strain, arrays.force, arrays.mask))
    r = -r.reshape(arrays.shape)  # measured − model
    return tuple(r[i, : t.n_samples] for i, t in enumerate(problem.data.tests))


_jacobians_jit = jax.jit(jax.vmap(_residuals_and_jacobian, in_axes=(0, None, None, None, None, None, None)))

_TEMPLATE_K = 1e-6
"""k3/k_ref of the vanishing second arm whose force derivative is the ``maxwell2`` template."""


def template_gains(
    problem: HysteresisProblem,
    current: EffectFit,
    scales: np.ndarray,
    noise_N: float,
    candidates=MATERIAL_EFFECTS,
    arrays: _Arrays | None = None,
) -> dict[str, dict[str, float]]:
    """How much of the current model's residual each candidate's own signature explains, to first order.

    The template of an effect is the force it adds at vanishing strength:
    ∂F/∂k3 at k3 → 0 for ``maxwell2`` (the force of a unit second arm with
    relaxation time τ3, one template per decade of :data:`_MAXWELL2_TAU_STARTS_S`),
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
    rows = np.repeat(current.theta[None, :], FIT_STARTS, axis=0)
    if "maxwell2" not in current.effects:
        rows[:, 5] = math.log(_TEMPLATE_K)
        rows[:, 6] = np.log(np.array(_MAXWELL2_TAU_STARTS_S) / scales[6])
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
            out[cand] = {"gain": per_tau[best], "tau_s": _MAXWELL2_TAU_STARTS_S[best],
                         **{f"gain_tau_{tau:g}_s": g for tau, g in zip(_MAXWELL2_TAU_STARTS_S, per_tau)}}
        else:
            out[cand] = {"gain": gain(0, 7)}
    return out


# =========================================================================== the diagnosis


@dataclasses.dataclass(frozen=True)
class MaterialDiagnosis:
    """Result of :func:`diagnose_material`.

    Attributes:
        baseline_rmse_N: RMSE of the base model (p1–p5).
        final_rmse_N: RMSE of the final model (base + accepted effects).
        noise_N: the force noise estimated from the data (:func:`estimate_force_noise`).
        params: final Zener_M parameters (SI).
        effect_params: final effect parameters (SI; fields of effects not enabled keep their defaults).
        effects: the enabled effects, in the order they were added.
        decisions: one dict per candidate fit: ``name``, ``round``, ``on_top_of`` (list),
            ``params`` (SI, unit in the key), ``std`` (same keys), ``evidence`` (a sentence with
            the numbers), ``criterion_gain`` (−ΔBIC), ``delta_bic``, ``rmse_before_N``,
            ``rmse_after_N``, ``rmse_drop``, ``signature_score`` (binned, :func:`signature_scores`),
            ``template_gain`` (:func:`template_gains`, the ranking), ``accepted``.
        before, after: residual analyses of the base and the final model.
        base_params: the base model's p1–p5 (SI): the base fit, refined by the candidates' solver.
        bic_base, bic_final: BIC of the base and final model.
        problem: the fitted problem (tests, drive displacements).
        times_s: wall time of each phase ("base_fit", "base_refinement", "analysis", "ranking:<round>",
            "fit:<effects>", "total"), compilation included.
        resumed: the state-file entries reused instead of computed: "base_fit" (p1–p5 of
            :func:`fitting.fit_hysteresis`), "base" (its refinement), "<effects>" (candidate fits).
    """

    baseline_rmse_N: float
    final_rmse_N: float
    noise_N: float
    params: ZenerParams
    effect_params: EffectParams
    effects: tuple[str, ...]
    decisions: list[dict]
    before: ResidualAnalysis
    after: ResidualAnalysis
    base_params: ZenerParams
    bic_base: float
    bic_final: float
    problem: HysteresisProblem
    times_s: dict[str, float]
    resumed: tuple[str, ...] = ()

    def paper_units(self) -> dict[str, dict[str, float | str]]:
        """Final p1–p5 and effect parameters in the paper's units (N/mm, N·s/mm, 1/mm, s/mm, N/mm²)."""
        out = {name: {"value": float(getattr(self.params, f)) / 1e3, "unit": unit}
               for name, unit, f in zip(PARAMETERS, PAPER_UNITS, _SI_FIELDS)}
        values = _effect_values(self.effects, self.effect_params)
        if "maxwell2" in values:
            v = values["maxwell2"]
            out["k3"] = {"value": v["k_N_per_m"] / 1e3, "unit": "N/mm"}
            out["d3"] = {"value": v["d_Ns_per_m"] / 1e3, "unit": "N·s/mm"}
            out["tau3"] = {"value": v["tau_s"], "unit": "s"}
        if "stiffening" in values:
            out["p6"] = {"value": values["stiffening"]["p6_N_per_m2"] / 1e6, "unit": "N/mm²"}
        return out

    def to_json_dict(self) -> dict:
        """A JSON-ready summary (numbers, decisions, per-test RMSE before and after)."""
        return {
            "baseline_rmse_N": self.baseline_rmse_N, "final_rmse_N": self.final_rmse_N, "noise_N": self.noise_N,
            "effects": list(self.effects), "params_paper_units": self.paper_units(),
            "effect_params": _effect_values(self.effects, self.effect_params),
            "bic_base": self.bic_base, "bic_final": self.bic_final,
            "decisions": self.decisions,
            "per_test_rmse_before_N": dict(zip(self.before.per_test.test_id, self.before.per_test.rmse_N)),
            "per_test_rmse_after_N": dict(zip(self.after.per_test.test_id, self.after.per_test.rmse_N)),
            "structure_before": self.before.structure_score, "structure_after": self.after.structure_score,
            "times_s": self.times_s,
        }

    def summary(self) -> str:
        """Plain text: RMSE before/after, the decisions, the final parameters."""
        lines = [(f"RMSE {self.baseline_rmse_N:.3f} N (base) -> {self.final_rmse_N:.3f} N "
                  f"(effects: {', '.join(self.effects) or 'none'}); noise {self.noise_N:.3f} N")]
        lines += [f"  [{'accepted' if d['accepted'] else 'rejected'}] {d['evidence']}" for d in self.decisions]
        lines.append("  " + ", ".join(f"{k} = {v['value']:.5g} {v['unit']}" for k, v in self.paper_units().items()))
        return "\n".join(lines)

    def figure(self) -> Figure:
        """The residual over time per test, before (base model, grey) and after (final model).
        A new Agg figure, not shown."""
        n = len(self.before.test_ids)
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        fig = Figure(figsize=(4.2 * cols, 2.8 * rows), layout="constrained")
        FigureCanvasAgg(fig)
        axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
        for k, tid in enumerate(self.before.test_ids):
            ax = axes[k]
            t = self.before.time_s[k]
            ax.plot(t, self.before.residual_N[k], ".", ms=0.6, color="0.6",
                    label=f"base {self.before.per_test.rmse_N[k]:.2f} N")
            ax.plot(t, self.after.residual_N[k], ".", ms=0.6, color="C3",
                    label=f"final {self.after.per_test.rmse_N[k]:.2f} N")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_title(tid, fontsize=9)
            ax.set_xlabel("time (s)", fontsize=8)
            ax.set_ylabel("measured − model (N)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=7, markerscale=8)
        for ax in axes[n:]:
            ax.set_visible(False)
        fig.suptitle(f"residual before (base, RMSE {self.baseline_rmse_N:.2f} N) and after "
                     f"({' + '.join(('base',) + self.effects)}, RMSE {self.final_rmse_N:.2f} N); "
                     f"noise {self.noise_N:.2f} N", fontsize=10)
        return fig

    def analysis_figure(self, which: str = "before") -> Figure:
        """The residual analysis figure (:meth:`ResidualAnalysis.figure`) of ``"before"`` or ``"after"``."""
        if which not in ("before", "after"):
            raise ValueError(f"which must be 'before' or 'after', got {which!r}")
        return getattr(self, which).figure()


def _fingerprint(data: HysteresisData, smoothing: str) -> str:
    h = hashlib.sha256()
    h.update(f"{data.sample_links}|{smoothing}|".encode())
    for t in data.tests:
        h.update(t.test_id.encode())
        h.update(np.ascontiguousarray(t.force_N).tobytes())
        h.update(np.ascontiguousarray(t.displacement_m).tobytes())
    return h.hexdigest()[:20]


def _say(progress: bool, message: str) -> None:
    if progress:
        print(f"[material] {message}", file=sys.stderr, flush=True)


def diagnose_material(
    data: HysteresisData | str | Path,
    base_fit: HysteresisFit | None = None,
    *,
    progress: bool = True,
    state_file: str | Path | None = None,
    candidates=MATERIAL_EFFECTS,
    top: int = 2,
    base_starts: int = 16,
    lm_steps: int = 20,
    smoothing: str = "ramps",
) -> MaterialDiagnosis:
    """Find the material effects a hysteresis dataset shows beyond the base Zener_M model.

    Fit the base model (or take ``base_fit``), analyse its residual, rank the
    candidates by their signatures, fit the ``top`` of them with p1–p5, accept
    the best one that passes ΔBIC < :data:`BIC_THRESHOLD` and an RMSE drop of
    :data:`MIN_RMSE_DROP`, and repeat from the improved model with the remaining
    candidates (module docstring).

    Args:
        data: the tests, or a dataset folder.
        base_fit: a finished base fit of the same data (its parameters and
            displacement preparation are used); default: :func:`fitting.fit_hysteresis`
            with ``base_starts`` starts.
        progress: report each phase on stderr.
        state_file: a JSON file that records the base fit and every candidate fit
            as it finishes (atomically); a rerun with the same file and data skips
            what is recorded.  A file made from other data is refused.
        candidates: the effects to consider (subset of :data:`jaxchain.effects.MATERIAL_EFFECTS`).
        top: how many of the ranked candidates are fitted per round.
        base_starts: starts of the base fit when ``base_fit`` is not given.
        lm_steps: Levenberg–Marquardt iterations of each candidate fit.
        smoothing: the displacement preparation when ``base_fit`` is not given.

    Returns:
        The diagnosis: RMSE before and after, noise, final parameters, enabled
        effects, one decision per candidate fit, the residual analyses.
    """
    t_total = time.perf_counter()
    if not isinstance(data, HysteresisData):
        data = load_hysteresis(data)
    candidates = _order(candidates)
    if base_fit is not None:
        smoothing = base_fit.problem.smoothing
    fingerprint = _fingerprint(data, smoothing)
    state_path = Path(state_file) if state_file is not None else None
    state = {"version": _STATE_VERSION, "data": fingerprint, "base": None, "fits": {}}
    resumed: list[str] = []
    if state_path is not None and state_path.exists():
        saved = json.loads(state_path.read_text(encoding="utf-8"))
        if saved.get("version") != _STATE_VERSION or saved.get("data") != fingerprint:
            raise ValueError(f"{state_path} was made from other data or settings (fingerprint "
                             f"{saved.get('data')!r}, this data {fingerprint!r}); use another state file")
        state = saved
        _say(progress, f"resuming from {state_path}: base fit {'saved' if state['base'] else 'missing'}, "
                       f"saved fits: {', '.join(state['fits']) or 'none'}")

    def save() -> None:
        if state_path is not None:
            write_json_atomic(state, state_path)

    times: dict[str, float] = {}
    tic = time.perf_counter()
    if base_fit is not None:
        problem, base = base_fit.problem, base_fit.params
        if state["base"] is not None and not np.allclose(
                state["base"]["params_si"], [float(getattr(base, f)) for f in _SI_FIELDS], rtol=1e-12, atol=0.0):
            raise ValueError(f"{state_path} was made with another base fit; use another state file")
    elif state["base"] is not None:
        problem = HysteresisProblem.build(data, smoothing)
        base = ZenerParams(*state["base"]["params_si"])
        resumed.append("base_fit")
    else:
        _say(progress, f"base fit: p1–p5, {base_starts} starts …")
        fit = fit_hysteresis(data, starts=base_starts, smoothing=smoothing)
        problem, base = fit.problem, fit.params
    if state["base"] is None:
        state["base"] = {"params_si": [float(getattr(base, f)) for f in _SI_FIELDS]}
        save()
    times["base_fit"] = time.perf_counter() - tic

    arrays = _arrays(problem)
    n = arrays.n_samples
    noise = estimate_force_noise(data)
    scales = _scales(base, arrays)

    def bic_of(rss_: float, k: int) -> float:
        return _bic(rss_, n, k)

    # the base model, refined by the same solver as the candidates, so that no candidate is credited
    # with what more iterations of the base fit would have given
    if "base" in state["fits"]:
        current = EffectFit.from_json_dict(state["fits"]["base"], scales)
        resumed.append("base")
    else:
        theta0 = np.repeat(_theta_of(base, EffectParams(), scales)[None, :], FIT_STARTS, axis=0)
        current = fit_with_effects(problem, (), theta0, scales, lm_steps=lm_steps, arrays=arrays)
        state["fits"]["base"] = current.to_json_dict()
        save()
    times["base_refinement"] = current.fit_time_s
    tic = time.perf_counter()
    before = analyse_residuals(problem, model_residual(problem, current.params, arrays=arrays), noise=noise,
                               label="base model")
    times["analysis"] = time.perf_counter() - tic
    _say(progress, before.summary())

    bic_base = current_bic = bic_of(current.rss_N2, 5)
    base_model, analysis = current, before
    added: list[str] = []
    decisions: list[dict] = []
    round_no = 0
    while True:
        remaining = [c for c in candidates if c not in added]
        if not remaining:
            break
        round_no += 1
        tic = time.perf_counter()
        gains = template_gains(problem, current, scales, noise[0], remaining, arrays)
        times[f"ranking:{round_no}"] = time.perf_counter() - tic
        ranking = sorted(remaining, key=lambda c: -gains[c]["gain"])[: max(top, 1)]
        _say(progress, f"round {round_no}: candidates by template gain (binned signature score) " +
             ", ".join(f"{c} {gains[c]['gain']:.3f} ({analysis.scores[c]:.3f})" for c in ranking))
        round_fits = []
        for cand in ranking:
            score = analysis.scores[cand]
            effects = _order(set(added) | {cand})
            key = "+".join(effects)
            if key in state["fits"]:
                fit_ = EffectFit.from_json_dict(state["fits"][key], scales)
                resumed.append(key)
                _say(progress, f"  {key}: saved, RMSE {fit_.rmse_N:.4f} N")
            else:
                starts = _starts(current.theta, cand, scales)
                _say(progress, f"  fitting {key}: {starts.shape[0]} starts, {lm_steps} LM iterations …")
                fit_ = fit_with_effects(problem, effects, starts, scales, lm_steps=lm_steps, arrays=arrays)
                state["fits"][key] = fit_.to_json_dict()
                save()
                _say(progress, f"  {key}: RMSE {fit_.rmse_N:.4f} N in {fit_.fit_time_s:.1f} s")
            times[f"fit:{key}"] = fit_.fit_time_s
            delta = bic_of(fit_.rss_N2, fit_.n_params) - current_bic
            drop = 1.0 - fit_.rmse_N / current.rmse_N
            reasons = []
            if not delta < BIC_THRESHOLD:
                reasons.append(f"ΔBIC {delta:.1f} is not below {BIC_THRESHOLD:g}")
            if not drop >= MIN_RMSE_DROP:
                reasons.append(f"the RMSE falls by {drop:.2%}, less than {MIN_RMSE_DROP:.0%}")
            if cand == "stiffening" and fit_.effect_params.stiffening_p6_N_per_m2 <= 0:
                reasons.append("p6 ≤ 0 (softening, not the catalog's stiffening)")
            values = fit_.effect_values()[cand]
            param_text = ", ".join(f"{k} = {v:.4g}" for k, v in values.items())
            on_top = " + ".join(("base",) + tuple(added))
            decision = {
                "name": cand, "round": round_no, "on_top_of": list(added), "params": values,
                "std": fit_.effect_std.get(cand, {}),
                "evidence": "",
                "criterion_gain": -delta, "delta_bic": delta,
                "rmse_before_N": current.rmse_N, "rmse_after_N": fit_.rmse_N, "rmse_drop": drop,
                "signature_score": score, "template_gain": gains[cand]["gain"], "accepted": False,
                "_passes": not reasons, "_reasons": reasons, "_text": (on_top, param_text),
            }
            round_fits.append((fit_, decision))
        passing = [(f, d) for f, d in round_fits if d["_passes"]]
        best = min(passing, key=lambda fd: fd[1]["delta_bic"]) if passing else None
        for f, d in round_fits:
            on_top, param_text = d.pop("_text")
            reasons = d.pop("_reasons")
            d.pop("_passes")
            d["accepted"] = best is not None and d is best[1]
            if d["accepted"]:
                verdict = (f"accepted (ΔBIC < {BIC_THRESHOLD:g} and RMSE drop ≥ {MIN_RMSE_DROP:.0%})")
            elif reasons:
                verdict = "rejected: " + "; ".join(reasons)
            else:
                verdict = f"not added this round: {best[1]['name']} has the lower BIC"
            d["evidence"] = (
                f"{d['name']} on top of {on_top}: RMSE {d['rmse_before_N']:.3f} → {d['rmse_after_N']:.3f} N "
                f"({d['rmse_drop']:+.1%} drop; noise {noise[0]:.3f} N), ΔBIC {d['delta_bic']:.1f} over {n} samples "
                f"with {f.n_params - current.n_params} more parameter(s); template gain {d['template_gain']:.3f}, "
                f"binned signature score {d['signature_score']:.3f}; "
                f"{param_text}; {verdict}")
            decisions.append(d)
            _say(progress, f"  {'+' if d['accepted'] else '-'} {d['evidence']}")
        if best is None:
            break
        current, current_bic = best[0], bic_of(best[0].rss_N2, best[0].n_params)
        added.append(best[1]["name"])
        analysis = analyse_residuals(problem, model_residual(problem, current.params, current.effects,
                                                             current.effect_params, arrays),
                                     noise=noise, label=" + ".join(["base"] + added))
        _say(progress, analysis.summary())

    after = analysis if added else before
    times["total"] = time.perf_counter() - t_total
    return MaterialDiagnosis(
        baseline_rmse_N=before.rmse_N,
        final_rmse_N=after.rmse_N,
        noise_N=noise[0],
        params=current.params,
        effect_params=current.effect_params,
        effects=tuple(added),
        decisions=decisions,
        before=before,
        after=after,
        base_params=base_model.params,
        bic_base=bic_base,
        bic_final=current_bic,
        problem=problem,
        times_s=times,
        resumed=tuple(resumed),
    )

"""The structure of a hysteresis fit's force residual: noise, binned statistics, signature scores.

See :mod:`fitting.material` for the statistics and what each signature looks like.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from jaxchain.effects import REGISTRY

from ..hysteresis import HysteresisProblem
from ..hysteresis_data import HysteresisData

NOISE_STRUCTURE_LIMIT = 0.2
"""The residual counts as noise when its structure score 1 − σ²/MSE is below this (RMSE < 1.12·σ)."""

FORCE_BINS = 8
"""Force-level bins between 0 and the largest f_max of the tests."""


def material_effect_names() -> tuple[str, ...]:
    """The registered effects of the element law, in catalog order."""
    return tuple(n for n, e in REGISTRY.items() if e.where == "material")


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

    def ranking(self, candidates=None) -> list[tuple[str, float]]:
        """The candidates (default: the material effects) with their signature scores, best first
        (catalog order on ties)."""
        candidates = material_effect_names() if candidates is None else candidates
        return sorted(((c, self.scores.get(c, 0.0)) for c in candidates), key=lambda cs: -cs[1])

    def figure(self) -> Figure:
        """Four panels: RMSE per test beside the noise; mean residual over force level
        per rate; cycle means per test; loading and unloading means per rate.
        A new Agg figure, not shown (:func:`fitting.material.figures.residual_analysis_figure`)."""
        from .figures import residual_analysis_figure

        return residual_analysis_figure(self)

    def summary(self) -> str:
        """One line: RMSE, noise, structure and the signature statistics."""
        stats = ", ".join(f"{k} {v:.3g}" for k, v in self.statistics.items())
        return (f"{self.label}: RMSE {self.rmse_N:.3f} N, noise {self.noise_N:.3f} N, structure "
                f"{self.structure_score:.3f} ({'noise' if self.is_noise else 'structured'}); {stats}")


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

"""Figures of the material diagnosis: new Agg figures, returned, not shown."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def residual_analysis_figure(ra) -> Figure:
    """Four panels of a :class:`fitting.material.residuals.ResidualAnalysis`: RMSE per test beside the
    noise; mean residual over force level per rate; cycle means per test; loading and unloading means per rate."""
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)
    pt = ra.per_test
    ax[0, 0].bar(range(len(pt)), pt["rmse_N"], color="C0")
    ax[0, 0].axhline(ra.noise_N, color="k", lw=0.8, ls="--", label=f"noise {ra.noise_N:.2f} N")
    ax[0, 0].set_xticks(range(len(pt)), pt["test_id"], rotation=60, fontsize=7)
    ax[0, 0].set_ylabel("RMSE (N)")
    ax[0, 0].set_title(f"per test; overall {ra.rmse_N:.2f} N, structure {ra.structure_score:.2f}", fontsize=9)
    ax[0, 0].legend(fontsize=7)
    for k, (rate, grp) in enumerate(ra.by_force.groupby("rate_mm_s")):
        ax[0, 1].plot(grp["force_bin_N"], grp["mean_N"], "o-", ms=3, color=f"C{k}", label=f"{rate:g} mm/s")
    ax[0, 1].axhline(0.0, color="k", lw=0.5)
    ax[0, 1].set_xlabel("model force (N)")
    ax[0, 1].set_ylabel("mean residual (N)")
    ax[0, 1].set_title(f"force level: χ²/dof {ra.statistics['force_chi2']:.3g}, same sign "
                       f"{ra.statistics['force_consistency']:.2f}", fontsize=9)
    ax[0, 1].legend(fontsize=7)
    for k, (tid, grp) in enumerate(ra.by_cycle.groupby("test_id", sort=False)):
        ax[1, 0].plot(grp["cycle"], grp["mean_N"], "o-", ms=3, color=f"C{k % 10}", label=tid)
    ax[1, 0].axhline(0.0, color="k", lw=0.5)
    ax[1, 0].set_xlabel("cycle")
    ax[1, 0].set_ylabel("cycle mean residual (N)")
    ax[1, 0].set_title(f"cycle to cycle: drift χ²/dof {ra.statistics['drift_chi2']:.3g}", fontsize=9)
    ax[1, 0].legend(fontsize=6, ncol=2)
    br = ra.by_rate
    x = np.arange(len(br))
    ax[1, 1].bar(x - 0.2, br["loading_mean_N"], 0.4, label="loading", color="C1")
    ax[1, 1].bar(x + 0.2, br["unloading_mean_N"], 0.4, label="unloading", color="C2")
    ax[1, 1].axhline(0.0, color="k", lw=0.5)
    ax[1, 1].set_xticks(x, [f"{r:g} mm/s" for r in br["rate_mm_s"]], fontsize=8)
    ax[1, 1].set_ylabel("mean residual (N)")
    ax[1, 1].set_title(f"branches: asymmetry-vs-rate χ²/dof {ra.statistics['asymmetry_rate_chi2']:.3g}",
                       fontsize=9)
    ax[1, 1].legend(fontsize=7)
    fig.suptitle(f"residual (measured − model) of the {ra.label or 'fit'}", fontsize=10)
    return fig


def diagnosis_figure(diag) -> Figure:
    """The residual over time per test of a :class:`fitting.material.diagnosis.MaterialDiagnosis`,
    before (base model, grey) and after (final model)."""
    n = len(diag.before.test_ids)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.2 * cols, 2.8 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for k, tid in enumerate(diag.before.test_ids):
        ax = axes[k]
        t = diag.before.time_s[k]
        ax.plot(t, diag.before.residual_N[k], ".", ms=0.6, color="0.6",
                label=f"base {diag.before.per_test.rmse_N[k]:.2f} N")
        ax.plot(t, diag.after.residual_N[k], ".", ms=0.6, color="C3",
                label=f"final {diag.after.per_test.rmse_N[k]:.2f} N")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(tid, fontsize=9)
        ax.set_xlabel("time (s)", fontsize=8)
        ax.set_ylabel("measured − model (N)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, markerscale=8)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(f"residual before (base, RMSE {diag.baseline_rmse_N:.2f} N) and after "
                 f"({' + '.join(('base',) + diag.effects)}, RMSE {diag.final_rmse_N:.2f} N); "
                 f"noise {diag.noise_N:.2f} N", fontsize=10)
    return fig

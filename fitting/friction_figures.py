"""Figures of a friction fit: measured against simulated spectra per run, μ(v), and the loss over the start grid."""

from __future__ import annotations

import numpy as np

from jaxchain.rig import Dataset

from .friction import FrictionFit


def friction_figures(fit: FrictionFit, dataset: Dataset):
    """(spectra figure: measured vs simulated per run, μ(v) figure: fitted vs friction.csv)."""
    import matplotlib.pyplot as plt

    ids = list(fit.spectra)
    cols = 4
    rows = -(-len(ids) // cols)
    fig_s, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.6 * rows), squeeze=False, constrained_layout=True)
    for ax, rid in zip(axes.ravel(), ids):
        f, pm, pb, pa = fit.spectra[rid]
        ax.semilogy(f, pm, color="0.5", lw=0.7, label="measured")
        ax.semilogy(f, pb, lw=0.6, label="friction.csv")
        ax.semilogy(f, pa, lw=0.6, label="fitted")
        ax.set(xlim=(0, 100), title=rid, xlabel="Hz")
    axes.ravel()[0].legend(fontsize=7)
    for ax in axes.ravel()[len(ids):]:
        ax.axis("off")
    fig_m, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    v = np.linspace(0, 0.35, 50)
    measured = dataset.friction
    for rail, r in fit.rails.items():
        if measured is None:  # a fit needs friction.csv, so this does not happen
            continue
        meas = measured[measured.rail == rail]
        ax.plot(meas.speed_m_s, meas.mu, "o", ms=3, alpha=0.5, label=f"{rail}: friction.csv")
        ax.plot(v, r["mu0"] + r["G_s_per_m"] * v, label=f"{rail}: fitted (no load)")
    ax.set(xlabel="speed (m/s)", ylabel="μ", title="friction characteristic")
    ax.legend(fontsize=8)
    return fig_s, fig_m


def loss_landscape_figure(fit: FrictionFit):
    """The spectral loss over the start grid (μ0, G) of each gradient-fitted rail, with start and fit marked."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, max(1, len(fit.landscape)), figsize=(5 * max(1, len(fit.landscape)), 4),
                             squeeze=False, constrained_layout=True)
    for ax, (rail, (starts, loss)) in zip(axes[0], fit.landscape.items()):
        mu, G = np.unique(starts[:, 0]), np.unique(starts[:, 1])
        grid = np.asarray(loss, float).reshape(len(mu), len(G))
        mesh = ax.pcolormesh(G, mu, grid, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="loss (Σ weighted dB²)")
        r = fit.rails[rail]
        ax.plot(r["start"]["G_s_per_m"], r["start"]["mu0"], "w^", label="friction.csv")
        ax.plot(r["G_s_per_m"], r["mu0"], "r*", ms=10, label="fitted")
        ax.set(xlabel="G (s/m)", ylabel="μ0", title=f"rail {rail}: loss over the start grid")
        ax.legend(fontsize=7)
    return fig

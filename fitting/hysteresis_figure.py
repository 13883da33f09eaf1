"""The figure of a hysteresis fit: a new Agg figure, returned, not shown."""

from __future__ import annotations

import math

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def hysteresis_figure(fit) -> Figure:
    """Measured and fitted loops of a :class:`fitting.hysteresis.HysteresisFit`, force over displacement,
    one panel per test, the residual over time beneath each."""
    tests = fit.problem.data.tests
    cols = math.ceil(math.sqrt(len(tests)))
    rows = math.ceil(len(tests) / cols)
    fig = Figure(figsize=(4.2 * cols, 4.2 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 * rows, cols, height_ratios=[3, 1] * rows)
    for k, (test, drive, fitted) in enumerate(zip(tests, fit.problem.drive_displacement_m, fit.fitted_force_N)):
        row, col = divmod(k, cols)
        loop = fig.add_subplot(grid[2 * row, col])
        loop.plot(test.displacement_m * 1e3, test.force_N, ".", ms=1.0, color="0.6", label="measured")
        loop.plot(drive * 1e3, fitted, "-", lw=0.8, color="C0", label="fitted")
        loop.set_title(f"{test.test_id}  RMSE {fit.per_test_rmse_N[test.test_id]:.2f} N", fontsize=9)
        loop.set_xlabel("displacement (mm)", fontsize=8)
        loop.set_ylabel("force (N)", fontsize=8)
        loop.tick_params(labelsize=7)
        res = fig.add_subplot(grid[2 * row + 1, col])
        res.plot(test.time_s, test.force_N - fitted, ".", ms=0.8, color="C3")
        res.axhline(0.0, color="k", lw=0.5)
        res.set_xlabel("time (s)", fontsize=8)
        res.set_ylabel("measured − fitted (N)", fontsize=8)
        res.tick_params(labelsize=7)
        if k == 0:
            loop.legend(fontsize=7, markerscale=6)
    values = ", ".join(f"{n} = {e['value']:.4g} {e['unit']}" for n, e in fit.paper_units().items())
    fig.suptitle(f"Zener_M fit: {values}", fontsize=10)
    return fig

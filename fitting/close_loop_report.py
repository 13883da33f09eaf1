"""The close-loop report: report.json (machine-readable), report.md and its residual figures."""

from __future__ import annotations

from pathlib import Path

from jaxchain.io import save_figure_atomic, write_json_atomic, write_text_atomic

from .close_loop_result import CloseLoopReport
from .run_residuals import residual_db


def report_json(report: CloseLoopReport) -> dict:
    """The report as issue 6 specifies it, plus rejected candidates, per-run errors and phase times."""
    return report.to_json()


def residual_figure(report: CloseLoopReport):
    """Measured − simulated level (dB) of every run of the steady-sliding rails, before and after.

    Returned, not shown (pyplot's current backend decides where it would show).
    """
    import matplotlib.pyplot as plt

    data = report.data
    rows = [(rail, i) for rail in sorted(data) if rail in report.residual_before
            for i in range(len(data[rail].runs))]
    cols = 3
    nrows = -(-len(rows) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 2.4 * nrows), squeeze=False, sharey=True,
                             layout="constrained")
    for ax, (rail, i) in zip(axes.ravel(), rows):
        d = data[rail]
        for simulated, label, lw in ((report.residual_before, "base model", 0.6),
                                     (report.residual_after, "with effects", 0.6)):
            r = residual_db(d.psd[i:i + 1], simulated[rail][i:i + 1], d.noise[i:i + 1])[0]
            ax.plot(d.frequency_Hz, r, lw=lw, label=label)
        ax.axhline(0, color="0.5", lw=0.5)
        ax.set(xlim=(0, 100), title=d.runs[i].run_id, xlabel="Hz")
    axes[0, 0].set_ylabel("measured − model (dB)")
    axes[0, 0].legend(fontsize=7)
    for ax in axes.ravel()[len(rows):]:
        ax.axis("off")
    return fig


def _fmt(x, unit=""):
    return "—" if x is None else f"{x:.3g}{unit}"


def report_markdown(report: CloseLoopReport, figure: str | None, material_figures: tuple[str, ...] = ()) -> str:
    b, f = report.baseline, report.final
    lines = [f"# close-loop report: {report.dataset}", "",
             "| | base model | extended model |", "|---|---|---|",
             f"| hysteresis RMSE (N) | {_fmt(b['hysteresis_rmse_N'])} | {_fmt(f['hysteresis_rmse_N'])} |",
             f"| spectral error (dB, weighted RMS over all runs) | {_fmt(b['spectral_error_db'])} | "
             f"{_fmt(f['spectral_error_db'])} |", ""]
    if report.timings_s:
        lines += ["Time per phase: " + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s"
                                                 for k, v in report.timings_s.items()), ""]
    lines += ["## Effects added", ""]
    if not report.effects:
        lines += ["None: no candidate explained the residual by the criterion.", ""]
    for e in report.effects:
        params = ", ".join(f"{k} = {v:.4g}" for k, v in e["params"].items())
        lines += [f"**{e['name']}** ({params}; criterion gain {e['criterion_gain']:.1f}). {e['evidence']}", ""]
    if report.rejected:
        lines += ["## Candidates not added", ""]
        for e in report.rejected:
            lines += [f"**{e['name']}** (criterion gain {e['criterion_gain']:.1f}). {e['evidence']}", ""]
    lines += ["## Unexplained", ""]
    if not report.unexplained:
        lines += ["No line stands out of the final model's residual.", ""]
    for u in report.unexplained:
        how = (f"order {u['order']:.3f} of the {u['order_of']} frequency" if u["order_locked"]
               else "fixed in Hz, not locked to any order")
        lines += [f"- line at {u['frequency_hz']:.2f} Hz (median), {how}, {u['strength_db']:.1f} dB above the model, "
                  f"in {len(u['runs'])} runs: {', '.join(u['runs'])}"]
    lines += [""]
    if report.per_run_before_db:
        lines += ["## Spectral error per run (dB)", "", "| run | before | after |", "|---|---|---|"]
        for rid, e0 in report.per_run_before_db.items():
            lines += [f"| {rid} | {e0:.2f} | {report.per_run_after_db[rid]:.2f} |"]
        lines += [""]
    if figure:
        lines += ["## Residual spectra before and after", "", f"![residual spectra]({figure})", ""]
    if material_figures:
        lines += ["## Hysteresis residuals before and after", ""]
        lines += [f"![hysteresis residuals]({f})" for f in material_figures] + [""]
    return "\n".join(lines)


def write_report(report: CloseLoopReport, out: Path) -> tuple[Path, Path]:
    """OUT/report.json, OUT/report.md and OUT/residuals.png (when there are runs).

    The material phase's figures (OUT/material_residuals_before.png, …_after.png)
    are written by :func:`fitting.close_loop.close_loop` and linked when present.
    """
    out = Path(out)
    figure = None
    if report.data:
        save_figure_atomic(residual_figure(report), out / "residuals.png")
        figure = "residuals.png"
    material = tuple(f"material_residuals_{w}.png" for w in ("before", "after")
                     if (out / f"material_residuals_{w}.png").exists())
    write_json_atomic(report_json(report), out / "report.json")
    write_text_atomic(report_markdown(report, figure, material), out / "report.md")
    return out / "report.json", out / "report.md"


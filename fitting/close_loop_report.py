"""The close-loop report: report.json (machine-readable), report.md and its residual figures."""

from __future__ import annotations

from pathlib import Path

from jaxchain.io import save_figure_atomic, write_json_atomic, write_text_atomic

from .close_loop_result import CloseLoopReport
from .run_residuals import companion_summary, residual_db


def report_json(report: CloseLoopReport) -> dict:
    """The report as issue 6 specifies it, plus rejected candidates, per-run errors and phase times."""
    return report.to_json()


def residual_figure(report: CloseLoopReport):
    """Measured − simulated level (dB) of every run of the steady-sliding rails, before and after.

    Returned, not shown (pyplot's current backend decides where it would show).
    """
    import matplotlib.pyplot as plt

    data = report.data
    chaotic = {r["rail"] for r in report.per_run if r["error"] != "bins"}  # their statistics are in the error
    rows = [(rail, i) for rail in sorted(data) if rail in report.residual_before and rail not in chaotic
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


def _line(u: dict) -> str:
    how = (f"order {u['order']:.3f} of the {u['order_of']} frequency" if u["order_locked"]
           else "fixed in Hz, not locked to any order" if len(u["runs"]) >= 3 else "in too few runs to follow")
    with_ = companion_summary((c["relation"], c["runs"]) for c in u.get("companions", []))
    return (f"- line at {u['frequency_hz']:.2f} Hz (median), {how}, {u['strength_db']:.1f} dB, "
            f"in {len(u['runs'])} run(s): {', '.join(u['runs'])}{with_}")


def _effect(e: dict) -> str:
    sigma = e.get("pm_2sigma", {})
    params = ", ".join(f"{k} = {v:.4g}" + (f" ± {sigma[k]:.2g}" if k in sigma else "") for k, v in e["params"].items())
    return f"**{e['name']}** ({params}; criterion gain {e['criterion_gain']:.1f}). {e['evidence']}"


def report_markdown(report: CloseLoopReport, figure: str | None, material_figures: tuple[str, ...] = ()) -> str:
    b, f = report.baseline, report.final
    lines = [f"# close-loop report: {report.dataset}", "",
             "| | base model | extended model |", "|---|---|---|",
             f"| hysteresis RMSE (N) | {_fmt(b['hysteresis_rmse_N'])} | {_fmt(f['hysteresis_rmse_N'])} |",
             f"| spectral error (dB, weighted RMS over the steady-sliding runs) | {_fmt(b['spectral_error_db'])} | "
             f"{_fmt(f['spectral_error_db'])} |"]
    if b.get("stick_slip_error_db") is not None:
        lines += [f"| band-level error of the stick–slip runs (dB RMS) | {_fmt(b['stick_slip_error_db'])} | "
                  f"{_fmt(f['stick_slip_error_db'])} |"]
    if f.get("reduced_model_spectral_error_db") is not None and report.faithful_fit:
        lines += [f"| spectral error of the reduced model at its own fit (dB; selection ran on it) | | "
                  f"{_fmt(f['reduced_model_spectral_error_db'])} |"]
    lines += [""]
    if report.faithful_fit:
        lines += ["The extended model's errors are the faithful model's at the faithful fit (below).", ""]
    if report.timings_s:
        lines += ["Time per phase: " + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s"
                                                 for k, v in report.timings_s.items()), ""]
    lines += ["## Effects added", "", "Parameters with ±2σ where the fit gives it.", ""]
    if not report.effects:
        lines += ["None: no candidate explained the residual by the criterion.", ""]
    lines += [x for e in report.effects for x in (_effect(e), "")]
    lines += _faithful_lines(report.faithful_fit)
    if report.rejected:
        lines += ["## Candidates not added", ""] + [x for e in report.rejected for x in (_effect(e), "")]
    sections = (("Unexplained", report.unexplained, "No line stands out of the final model's residual in 3 runs."),
                ("Lines seen in fewer than 3 runs", report.weak_lines, "None."),
                ("Negative lines (model above the data)", report.negative_lines, "None."),
                ("Lines of the reduced model alone (not in the faithful model's residual)", report.coarse_model_lines,
                 "None (or no faithful model was finer than the analysis)."))
    for title, items, empty in sections:
        lines += [f"## {title}", ""] + ([_line(u) for u in items] or [empty]) + [""]
    if report.band_misfit:
        lines += ["## Broadband misfit by band (measured − model, dB, over the steady runs)", "",
                  "| band (Hz) | mean before | RMS before | mean after | RMS after |", "|---|---|---|---|---|"]
        lines += [f"| {m['band_Hz'][0]:g}–{m['band_Hz'][1]:g} | {m['mean_before_db']:+.2f} | {m['rms_before_db']:.2f} "
                  f"| {m['mean_after_db']:+.2f} | {m['rms_after_db']:.2f} |" for m in report.band_misfit] + [""]
    lines += ["## Material residual", ""]
    m = report.material_residual
    if m:
        lines += [f"RMSE {m['rmse_N']:.3g} N against {m['noise_N']:.3g} N of noise (structure score "
                  f"{m['structure_score']:.2f}); signature statistics: "
                  + ", ".join(f"{k} {v:.3g}" for k, v in m["statistics"].items()), "",
                  "| rate (mm/s) | RMSE (N) | mean (N) | loading − unloading (N) |", "|---|---|---|---|"]
        lines += [f"| {r['rate_mm_s']:g} | {r['rmse_N']:.3g} | {r['mean_N']:+.3g} | {r['asymmetry_N']:+.3g} |"
                  for r in m["by_rate"]] + [""]
        lines += _leftover_lines(m.get("leftover"))
    else:
        lines += ["No hysteresis tests in the dataset.", ""]
    if report.per_run:
        lines += ["## Error per run (dB)", "",
                  "Steady-sliding runs: weighted RMS over the bins; stick–slip runs: RMS of the band levels. "
                  "Estimation floor: a perfect model's error from the Welch estimate's scatter alone.", "",
                  "| run | error | before | after | after, reduced model | estimation floor | truth's own |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['run']} | {r['error']} | {r['before_db']:.2f} | {r['after_db']:.2f} | "
                  f"{_fmt(r.get('reduced_after_db'))} | {_fmt(r['estimation_floor_db'])} | {_fmt(r['truth_db'])} |"
                  for r in report.per_run] + [""]
    if figure:
        lines += ["## Residual spectra before and after", "", f"![residual spectra]({figure})", ""]
    if material_figures:
        lines += ["## Hysteresis residuals before and after", ""]
        lines += [f"![hysteresis residuals]({f})" for f in material_figures] + [""]
    return "\n".join(lines)


def _faithful_lines(info: dict) -> list[str]:
    """The faithful fit's table: per rail and parameter the reported value ± 2σ, the reduced model's value
    and the reduced-minus-faithful difference (never the answer)."""
    if not info:
        return []
    lines = ["## Faithful fit (the reported parameters)", "",
             "After selection on the reduced model, each rail refitted on the faithful model at its converged "
             "step; the shared effect parameters jointly with the friction of the rail with most runs.", "",
             "| rail | model | parameter | faithful ± 2σ | reduced model | reduced − faithful |",
             "|---|---|---|---|---|---|"]
    for rail, r in info.items():
        lines += [f"| {rail} ({r['kind']}) | {r['model']} | {n} | {r['faithful'][n]:.4g} ± {r['pm_2sigma'][n]:.2g} | "
                  f"{r['reduced'][n]:.4g} | {r['reduced_minus_faithful'][n]:+.3g} |" for n in r["unknowns"]]
    stuck = [rail for rail, r in info.items() if not r.get("moved", True)]
    if stuck:
        lines += ["", f"**Not refitted:** the faithful fit of rail(s) {', '.join(stuck)} took no step from the reduced "
                      "model's values (no descent found); those values are reported and their ±2σ is no real "
                      "uncertainty."]
    return lines + [""]


def _leftover_lines(left: dict | None) -> list[str]:
    """The leftover material residual beyond the noise (:class:`fitting.material.MaterialLeftover`),
    with the group of each aspect (rate, level, cycle, branch, drift) that carries most of it."""
    if not left:
        return []
    verdict = "above the noise" if left["above_noise"] else "within the noise"
    lines = [f"Leftover beyond the noise ({left['model']}): {left['excess_N']:.3g} N ({verdict}).", "",
             "| aspect | largest group | excess (N) | mean (N) |", "|---|---|---|---|"]
    for aspect, group in left["largest"].items():
        row = next(r for r in left["signature"] if r["aspect"] == aspect and str(r["group"]) == group)
        lines.append(f"| {aspect} | {group} | {row['excess_N']:.3g} | {row['mean_N']:+.3g} |")
    return lines + [""]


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


"""What the close loop writes into its report: errors, the band table, each effect's decision and
parameters, and the material phase's result (JSON-able pieces of :class:`fitting.close_loop_result.CloseLoopReport`)."""

from __future__ import annotations

import numpy as np

from jaxchain.params import field_floats

from .close_loop_residuals import band_misfit
from .close_loop_result import CloseLoopReport
from .friction import STAT_BANDS, RailRuns


def record_errors(where: dict, evals: dict, steady: list[str]) -> None:
    """``spectral_error_db``: weighted RMS dB over the steady rails' runs, bin by bin;
    ``stick_slip_error_db``: RMS dB of the band levels over the stick–slip rails' runs (None without)."""
    bins = [e for r in steady for e in evals[r][1]]
    stats = [e for r in evals if r not in steady for e in evals[r][1]]
    rms = lambda e: float(np.sqrt(np.mean(np.square(e)))) if e else None  # noqa: E731
    where["spectral_error_db"], where["stick_slip_error_db"] = rms(bins), rms(stats)

def band_table(data: dict[str, RailRuns], before: dict, after: dict, steady: list[str]) -> list[dict]:
    """Broadband misfit by band over the steady rails' runs: mean and RMS over runs of the band's mean
    measured − model level (dB), before and after."""
    b = np.concatenate([band_misfit(data[r], before[r][0]) for r in steady]) if steady else np.zeros((0, 0))
    a = np.concatenate([band_misfit(data[r], after[r][0]) for r in steady]) if steady else np.zeros((0, 0))
    return [{"band_Hz": [lo, hi], "mean_before_db": float(b[:, j].mean()), "rms_before_db": float(np.sqrt(np.mean(
        b[:, j] ** 2))), "mean_after_db": float(a[:, j].mean()), "rms_after_db": float(np.sqrt(np.mean(a[:, j] ** 2)))}
            for j, (lo, hi) in enumerate(STAT_BANDS)] if steady else []

def record_faithful_effects(report: CloseLoopReport, info: dict) -> None:
    """The added effects' parameters and ±2σ from the faithful fit (:mod:`fitting.close_loop_faithful`), the
    reduced model's values beside them."""
    for e in report.effects:
        for rail in info.values():
            for t in rail.get("tuned_lines", []):  # a held line field, tuned to the records (fitting.line_tuning)
                if t["effect"] == e["name"]:
                    e["read_off_params"] = e.get("read_off_params", {}) | {t["field"]: t["read_off"]}
                    e["params"] = e["params"] | {t["field"]: t["tuned"]}
            fields = [f for f in e["params"] if f in rail["faithful"]]
            if fields:
                e["reduced_model_params"] = {f: e["params"][f] for f in fields}
                e["params"] = e["params"] | {f: rail["faithful"][f] for f in fields}
                e["pm_2sigma"] = e.get("pm_2sigma", {}) | {f: rail["pm_2sigma"][f] for f in fields}
                if not rail["moved"]:  # no step taken: neither fit's Gauss–Newton std is an uncertainty
                    e["pm_2sigma"] = {k: v for k, v in e["pm_2sigma"].items() if k not in fields}
                e["fitted_at"] = f"faithful model {rail['model']}, jointly with rail {rail['rail']}'s friction"

def tuned_value(rail: dict, field: str, read_off: float) -> float:
    """A held line field's value after :func:`fitting.line_tuning.tune_lines` on ``rail``, else ``read_off``."""
    return next((t["tuned"] for t in rail.get("tuned_lines", []) if t["field"] == field), read_off)


def record_nuisance(report: CloseLoopReport, nuisance: dict, info: dict) -> None:
    """The nuisance ripple offered for the strongest line fixed in Hz (:mod:`fitting.close_loop_nuisance`):
    ``fitted.nuisance``, and where it was kept, its line among the unexplained with what reproduced it."""
    entry = {k: v for k, v in nuisance.items() if k != "line"}
    report.fitted["nuisance"] = entry
    if not nuisance["kept"]:
        return
    rail = next(i for i in info.values() if "fixed_ripple_amplitude" in i["faithful"])
    f0 = tuned_value(rail, "fixed_ripple_hz", nuisance["frequency_hz"])
    a, two = rail["faithful"]["fixed_ripple_amplitude"], rail["pm_2sigma"]["fixed_ripple_amplitude"]
    entry |= {"fixed_ripple_amplitude": a, "fixed_ripple_hz": f0, "read_off_hz": nuisance["frequency_hz"],
              "pm_2sigma": {"fixed_ripple_amplitude": two},
              "fitted_at": f"faithful model {rail['model']}, jointly with rail {rail['rail']}'s friction"}
    line = next((u for u in report.unexplained if not u["order_locked"] and abs(u["frequency_hz"] - f0) < 0.5), None)
    if line is None:  # the nuisance took it out of the residual: reported as it was found
        line = dict(nuisance["line"])
        report.unexplained.insert(0, line)
    line["reproduced_by"] = (f"a drive speed ripple at {f0:.2f} Hz, amplitude {a:.3g} ± {two:.2g} (2σ): a nuisance "
                             f"outside the catalog, fitted so that its source does not move the other parameters")


def record_decisions(report: CloseLoopReport, decisions: list[dict]) -> None:
    """Add each effect's last decision to the report's ``effects`` (added) or ``rejected``."""
    last = {d["name"]: d for d in decisions}
    for d in last.values():
        entry = {k: d[k] for k in ("name", "params", "evidence", "criterion_gain")}
        entry |= {k: d[k] for k in ("fitted_runs", "held_out_runs", "predicted_lines", "judged_against") if k in d}
        if d.get("std_SI"):
            entry["pm_2sigma"] = {k: 2.0 * v for k, v in d["std_SI"].items()}
        (report.effects if d["accepted"] else report.rejected).append(entry)

def material_json(diag) -> dict:
    """What the close loop keeps of a :class:`fitting.material.MaterialDiagnosis` (JSON-able)."""
    return {"material_SI": field_floats(diag.params), "material_std_SI": {k: float(v) for k, v in diag.std.items()},
            "enabled": list(diag.effects),
            "effect_params_SI": field_floats(diag.effect_params), "baseline_rmse_N": float(diag.baseline_rmse_N),
            "final_rmse_N": float(diag.final_rmse_N), "noise_N": float(diag.noise_N),
            "leftover": diag.leftover.to_json_dict(),  # the report's "leftover material residual" section
            "decisions": [{"name": d.name, "params": d.params, "evidence": d.evidence,
                           "criterion_gain": d.criterion_gain, "accepted": d.accepted} for d in diag.decisions],
            "residual": material_residual_json(diag.after)}

def material_residual_json(analysis) -> dict:
    """The final material model's residual (a :class:`fitting.material.ResidualAnalysis`) as the report's
    section: RMSE against the noise, how much of it is structure, the pooled signature statistics,
    and the tables by rate, branch and drift (records)."""
    return {"rmse_N": float(analysis.rmse_N), "noise_N": float(analysis.noise_N),
            "structure_score": float(analysis.structure_score),
            "statistics": {k: float(v) for k, v in analysis.statistics.items()},
            "by_rate": analysis.by_rate.to_dict("records"), "by_branch": analysis.by_branch.to_dict("records"),
            "drift": analysis.drift.to_dict("records"), "per_test": analysis.per_test.to_dict("records")}

def effect_fields(effects) -> list[str]:
    from jaxchain.effects import EFFECT_FIELDS

    return [f for e in sorted(effects) for f in EFFECT_FIELDS[e]]

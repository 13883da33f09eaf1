"""Run the real commands on the shared independent datasets and tabulate truth against fit.

The shared datasets (``../shared/data``: rig-baseline, rig-example, rig-twofold) were made by an
independent implementation of MODEL.md, each with its truth beside it (``truth.toml``, and the effects
no model declares in ``hidden.toml``).  For each dataset this script runs, as a user would,

    jaxchain fit-hysteresis DS --out OUT/DS/hysteresis
    jaxchain fit-friction   DS --out OUT/DS/friction --hysteresis-fit OUT/DS/hysteresis/hysteresis_fit.json
    jaxchain close-loop     DS --out OUT/DS/close_loop

(each skipped when its result is already in OUT, so an interrupted validation resumes; ``--only`` picks
commands) and writes ``OUT/validation.md`` and ``OUT/validation.csv``: parameter, truth, fit, ±2σ,
error, whether the ±2σ interval holds the truth, and the command's wall time.  For fit-friction it
adds, per run of a positive-gradient rail, the spectral error after the fit against the truth's own
(the reporting model at truth.toml; "truth_in_2sigma" there: after ≤ 1.1 × truth).  For the close loop it
also lists the effects added against the hidden ones and the unexplained lines.

It takes hours on a 2-core CPU (fit-friction ≈ 11 min and close-loop ≈ 20–30 min per dataset idle);
it is a validation, not a test.  Usage::

    python benchmarks/validate_shared.py --out out/validation [--data ../shared/data] [--only fit-hysteresis]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pandas as pd

COMMANDS = ("fit-hysteresis", "fit-friction", "close-loop")
MATERIAL_SI = {"p1": "p1_N_per_mm", "p2": "p2_N_per_mm", "p3": "p3_Ns_per_mm", "p4": "p4_per_mm", "p5": "p5_s_per_mm"}


def hidden_field_values(eff: dict, pitch_m: float) -> list[tuple[str, float]]:
    """(field, truth in SI) of a hidden.toml effect, for the fields close-loop reports (fitted or held);
    an effect outside the catalog (the generator's fixed line) gives all its fields."""
    from fitting.close_loop_result import hidden_effect_fields
    from jaxchain.effects import REGISTRY

    name, fields = hidden_effect_fields(eff, pitch_m)
    shown = set(REGISTRY[name].fitted + REGISTRY[name].held) or set(fields)
    return [(f, v) for f, v in fields.items() if f in shown]


def _run(argv: list[str], log) -> float:
    """Run a jaxchain command, its output to the log; the wall time in s."""
    t0 = time.perf_counter()
    log.write(f"$ {' '.join(argv)}\n")
    log.flush()
    proc = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} ended with exit code {proc.returncode} (see the log)")
    return time.perf_counter() - t0


def joint_material_rows(ds: str, command: str, prefix: str, joint: dict | None, truth_material: dict,
                        seconds) -> list[dict]:
    """Rows of the p1–p5 a fit took with the friction (``fidelity.joint_material`` of a rail: SI fields,
    value and std), against the truth in the paper's units (N/mm, …: SI / 1000).  Effect fields fitted
    with them (a second arm's k3, d3) are the effect rows' (their truth is in hidden.toml)."""
    rows = []
    for field, v in (joint or {}).get("values", {}).items():
        key = field.split("_")[0]
        if key not in MATERIAL_SI:
            continue
        rows.append(_row(ds, command, f"{prefix}{key}", truth_material[MATERIAL_SI[key]], v["joint"] / 1e3,
                         v["joint_std"] / 1e3, seconds))
    return rows


def _row(ds, command, name, truth, fit, std=None, seconds=None) -> dict:
    err = (fit - truth) / truth if truth not in (None, 0) and fit is not None else None
    covered = (abs(fit - truth) <= 2 * std) if std is not None and fit is not None and truth is not None else None
    return {"dataset": ds, "command": command, "parameter": name, "truth": truth, "fit": fit,
            "pm_2sigma": None if std is None else 2 * std, "error_pct": None if err is None else 100 * err,
            "truth_in_2sigma": covered, "seconds": seconds}


def validate(data: Path, out: Path, only: tuple[str, ...], datasets: tuple[str, ...] | None = None) -> pd.DataFrame:
    rows: list[dict] = []
    times_path = out / "times.json"
    times = json.loads(times_path.read_text()) if times_path.exists() else {}
    with open(out / "validation.log", "a", encoding="utf-8") as log:
        for ds_dir in sorted(p for p in data.iterdir() if (p / "dataset.toml").exists()
                             and (datasets is None or p.name in datasets)):
            ds = ds_dir.name
            truth = tomllib.loads((ds_dir / "truth.toml").read_text())
            hidden = tomllib.loads((ds_dir / "hidden.toml").read_text()) if (ds_dir / "hidden.toml").exists() else {}
            o = out / ds
            hyst = o / "hysteresis" / "hysteresis_fit.json"
            steps = {
                "fit-hysteresis": (hyst, ["fit-hysteresis", str(ds_dir), "--out", str(o / "hysteresis")]),
                "fit-friction": (o / "friction" / "friction_fit.json",
                                 ["fit-friction", str(ds_dir), "--out", str(o / "friction"),
                                  "--hysteresis-fit", str(hyst)]),
                "close-loop": (o / "close_loop" / "report.json",
                               ["close-loop", str(ds_dir), "--out", str(o / "close_loop"), "--truth", str(ds_dir)]),
            }
            for command in COMMANDS:
                result, args = steps[command]
                if command in only and not result.exists():
                    times[f"{ds}/{command}"] = _run([sys.executable, "-m", "jaxchain.cli", *args], log)
                    times_path.write_text(json.dumps(times, indent=2))
            if hyst.exists():
                fit = json.loads(hyst.read_text())["params"]
                for k, tk in MATERIAL_SI.items():
                    rows.append(_row(ds, "fit-hysteresis", k, truth["material"][tk], fit[k]["value"], fit[k].get("std"),
                                     times.get(f"{ds}/fit-hysteresis")))
            fric = o / "friction" / "friction_fit.json"
            if fric.exists():
                doc = json.loads(fric.read_text())
                for rail, r in doc["rails"].items():
                    for k in ("mu0", "G_s_per_m", "H_m_per_N"):
                        rows.append(_row(ds, "fit-friction", f"{rail}.{k}", truth["friction"][rail][k], r[k],
                                         r.get("std", {}).get(k), times.get(f"{ds}/fit-friction")))
                    rows += joint_material_rows(ds, "fit-friction", f"{rail}.", r["fidelity"].get("joint_material"),
                                                truth["material"], times.get(f"{ds}/fit-friction"))
                rows += truth_error_rows(ds_dir, doc, o / "friction" / "truth_errors.json")
            report = o / "close_loop" / "report.json"
            if report.exists():
                rep = json.loads(report.read_text())
                sec = times.get(f"{ds}/close-loop")
                fitted = rep.get("fitted", {})
                joint = {k: v for i in rep.get("faithful_fit", {}).values()
                         for k, v in (i.get("joint_material") or {}).get("values", {}).items()}
                for k, tk in MATERIAL_SI.items():
                    if tk in fitted.get("material", {}) and not any(f.startswith(f"{k}_") for f in joint):
                        rows.append(_row(ds, "close-loop", k, truth["material"][tk], fitted["material"][tk], None, sec))
                rows += joint_material_rows(ds, "close-loop", "", {"values": joint}, truth["material"], sec)
                sigma2 = fitted.get("friction_pm_2sigma", {})  # the faithful fit's, where it ran
                for rail, f in fitted.get("friction", {}).items():
                    for k in ("mu0", "G_s_per_m", "H_m_per_N"):
                        two = sigma2.get(rail, {}).get(k)
                        rows.append(_row(ds, "close-loop", f"{rail}.{k}", truth["friction"][rail][k], f[k],
                                         None if not two else two / 2, sec))
                nuisance = fitted.get("nuisance") or {}  # a fixed line's drive ripple, where the close loop kept one
                params = fitted.get("effect_params", {}) | {k: nuisance[k] for k in (
                    "fixed_ripple_amplitude", "fixed_ripple_hz") if k in nuisance}
                pitch_m = tomllib.loads((ds_dir / "dataset.toml").read_text())["chain"]["pitch_m"]
                effect_2sigma = {k: v for e in [*rep.get("effects", []), nuisance]
                                 for k, v in e.get("pm_2sigma", {}).items()}
                for eff in hidden.get("effect", []):
                    for field, value in hidden_field_values(eff, pitch_m):
                        two = 2 * joint[field]["joint_std"] if field in joint else effect_2sigma.get(field)
                        rows.append(_row(ds, "close-loop", field, value, params.get(field),
                                         None if not two else two / 2, sec))
                found = [e["name"] for e in rep.get("effects", [])]
                kinds = [e["kind"] for e in hidden.get("effect", [])]
                rows.append({"dataset": ds, "command": "close-loop", "parameter": "effects added",
                             "truth": ", ".join(kinds) or "none", "fit": ", ".join(found) or "none", "seconds": sec})
                def lines(section, rep=rep):
                    return "; ".join(f"{u['frequency_hz']:.1f} Hz ({u['order_of'] or 'fixed'}, {len(u['runs'])} runs)"
                                     for u in rep.get(section, [])) or "none"

                fixed = [e for e in hidden.get("effect", []) if e["kind"] == "fixed_line"]
                rows.append({"dataset": ds, "command": "close-loop", "parameter": "unexplained lines",
                             "truth": "; ".join(f"{e['f0_hz']:g} Hz (fixed)" for e in fixed) or "none",
                             "fit": lines("unexplained"), "seconds": sec})
                for section in ("weak_lines", "negative_lines", "coarse_model_lines"):
                    rows.append({"dataset": ds, "command": "close-loop", "parameter": section.replace("_", " "),
                                 "truth": "", "fit": lines(section), "seconds": sec})
    table = pd.DataFrame(rows)
    table.to_csv(out / "validation.csv", index=False)
    (out / "validation.md").write_text("# Truth against fit on the shared independent datasets\n\n"
                                       + markdown_table(table) + "\n")
    return table


def truth_error_rows(ds_dir: Path, fit: dict, cache: Path) -> list[dict]:
    """Per run of a positive-gradient rail: the spectral error after the fit against the truth's own.

    The truth's error is the reporting model's (segment links and step from ``friction_fit.json``)
    at truth.toml against the noisy record, with the fit's run-in (20 s) and band — the error no
    parameter values of that model can beat on average; the target is after ≤ 1.1 × truth.  Kept in
    ``cache`` (it costs a full-chain simulation of the rail's runs).
    """
    import jax.numpy as jnp
    import numpy as np

    from fitting.friction import ModelSpec, RailSimulator, prepare_rail
    from jaxchain.params import load_params
    from jaxchain.rig import load_dataset
    from jaxchain.simulate import cached_model

    errors = json.loads(cache.read_text()) if cache.exists() else {}
    rows = []
    ds = load_dataset(ds_dir)
    truth = load_params(ds_dir / "truth.toml")
    for rail, r in fit["rails"].items():
        fr = truth.friction[rail]
        if float(fr.G_s_per_m) < 0:
            continue
        fid = r.get("fidelity", {})
        # results written before the ladder stored these keys name the model "K=<k> dt=<dt>s" only
        k = fid.get("reporting_segment_links") or (int(fid["reporting_model"].split()[0][2:]) if fid else 4)
        dt = fid["step"]["dt_s"] if fid else None
        if rail not in errors:
            data = prepare_rail(ds, rail, 20.0, (0.5, 100.0))
            spec = ModelSpec(truth.material, truth.drive, (float(fr.mu0), float(fr.G_s_per_m), float(fr.H_m_per_N)),
                             names=())
            sim = RailSimulator(cached_model(ds.rig, k), data, spec, np.zeros((1, 0)), dt_s=dt)
            e = sim.errors_db(np.asarray(sim.psd(jnp.zeros((1, 0), jnp.float32)))[0])
            errors[rail] = {run.run_id: float(v) for run, v in zip(data.runs, e)}
            cache.write_text(json.dumps(errors, indent=2))
        for run_id, e_truth in errors[rail].items():
            after = fit["per_run"][run_id]["after_db"]
            rows.append({"dataset": ds_dir.name, "command": "fit-friction", "parameter": f"{run_id} spectral error dB",
                         "truth": e_truth, "fit": after, "error_pct": 100 * (after / e_truth - 1),
                         "truth_in_2sigma": after <= 1.1 * e_truth})
    return rows


def markdown_table(table: pd.DataFrame) -> str:
    """A Markdown table, numbers to 4 significant digits, blanks for missing values."""
    def cell(v) -> str:
        if v is None or (isinstance(v, float) and v != v):
            return ""
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", nargs="*", choices=COMMANDS, default=list(COMMANDS), help="commands to run")
    ap.add_argument("--datasets", nargs="*", default=None, help="dataset folder names (default: all)")
    args = ap.parse_args()
    if not args.data.is_dir():
        ap.error(f"--data {args.data}: no such folder (the shared datasets)")
    args.out.mkdir(parents=True, exist_ok=True)
    table = validate(args.data, args.out, tuple(args.only), None if args.datasets is None else tuple(args.datasets))
    print(table.to_string(index=False))
    print(f"wrote {args.out / 'validation.md'} and {args.out / 'validation.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

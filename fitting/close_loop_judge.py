"""Judging a close-loop candidate out of sample: fitted on some runs, accepted only if the others agree.

:func:`split_runs` picks the runs a candidate is fitted on and those it is judged on;
:func:`predicted_lines` checks that the lines it predicts are in the data; :func:`judge_candidate`
fits it and returns the decision record with its reasons.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from jaxchain.model import ChainModel
from jaxchain.resume import ResumeState

from .close_loop_candidates import Candidate, RunModel
from .friction import RailRuns, RailSimulator, descend, grid_search
from .run_residuals import base_frequencies
from .select import bic, held_out_reasons, spectral_n_eff
from .spectra import SEGMENT_S, spectral_residuals

if TYPE_CHECKING:
    from .close_loop import CloseLoopConfig


def split_runs(d: RailRuns, cand: Candidate, fit_speed_from_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(fitted, held out) masks (B,) of a rail's runs for a candidate.

    Fitted: its evidence runs (every run when it names none) that the speed rule admits (at or
    above ``fit_speed_from_m_s``), or for a slow-run candidate every run at or below it (one
    that does not stick–slip bounds the effect as much as one that does) — none when the rule admits
    none of them: evidence only in slow runs, which may be stick–slip, is no ground to fit a line
    or a meshing term on. Held out: every other run (for a slow-run candidate, every other slow
    run: the effect acts there). When that leaves none, the fitted runs at the middle one of their
    speeds are held out instead (one fold of leave-one-speed-out).
    """
    speed = np.array([r.speed_m_s for r in d.runs])
    admitted = speed <= fit_speed_from_m_s if cand.slow_runs else speed >= fit_speed_from_m_s
    seen = np.array([r.run_id in cand.fit_runs for r in d.runs]) if cand.fit_runs else np.ones(len(speed), bool)
    fit = admitted if cand.slow_runs else seen & admitted  # a slow run without stick–slip constrains it too
    held = ~fit & admitted if cand.slow_runs else ~fit
    if not held.any():
        speeds = np.unique(speed[fit])
        if len(speeds) >= 2:
            held = fit & (speed == speeds[len(speeds) // 2])
            fit = fit & ~held
    return fit, held


LINE_HZ = {"drive_ripple": lambda held, base: held["ripple_ratio"] * base["sprocket"],
           "pitch_pattern": lambda held, base: base["meshing"] / held["pitch_cavities"],
           "fixed_ripple": lambda held, base: held["fixed_ripple_hz"]}
"""The frequency of the line an effect read off a line predicts in a run ({family: Hz} of
:func:`fitting.run_residuals.base_frequencies`), from its held parameters."""


def predicted_lines(d: RailRuns, psd_without: np.ndarray, psd_with: np.ndarray, rise_db: float = 6.0,
                    above_floor_db: float = 6.0, at_hz: np.ndarray | None = None) -> list[dict]:
    """The strongest line a candidate adds to each run's model, and whether the data has it.

    A run's predicted line is the band bin where the model with the candidate stands highest above the
    model without it, if by ``rise_db`` or more and ``above_floor_db`` above the noise floor (runs
    where it predicts nothing above the floor are left out). The data has it when the measured level
    there (best of ±1 bin) stands at least half the predicted rise above the model without it.

    Args:
        psd_without: simulated PSD (B, F) of the rail's runs without the candidate.
        psd_with: the same with it.
        at_hz: (B,) where each run's predicted line is (:data:`LINE_HZ`): the strongest rise within
            ±1 bin of it, instead of the strongest anywhere (which may be a resonance it excites).
    """
    floor = 10 * np.log10(d.noise)[:, None]
    db0, db1 = 10 * np.log10(psd_without + 10 ** (floor / 10)), 10 * np.log10(psd_with + 10 ** (floor / 10))
    rise = np.where(d.weights > 0, db1 - db0, -np.inf)
    out = []
    f = d.frequency_Hz
    for i, run in enumerate(d.runs):
        if at_hz is None:
            k = int(np.argmax(rise[i]))
        else:
            c = int(np.argmin(np.abs(f - at_hz[i])))
            k = max(c - 1, 0) + int(np.argmax(rise[i, max(c - 1, 0):c + 2]))
        if rise[i, k] < rise_db or db1[i, k] - floor[i, 0] < above_floor_db:
            continue
        near = slice(max(k - 1, 0), k + 2)
        seen = float(np.max(d.db[i, near] - db0[i, near]))
        out.append({"run": run.run_id, "frequency_hz": float(f[k]), "predicted_db": float(rise[i, k]),
                    "seen_db": seen, "present": bool(seen >= 0.5 * rise[i, k])})
    return out


def _scores(sim: RailSimulator, psd: np.ndarray, keep: np.ndarray, statistics: bool, segment: int):
    """(RSS, n_eff, weighted RMS error) of runs ``keep`` (B,) for simulated PSD (B, F): of the weighted dB
    residuals (n_eff :func:`fitting.select.spectral_n_eff`), or of the band levels (stick–slip: one
    observation per run and band)."""
    d = sim.data
    if statistics:
        r = (sim.statistics_db(psd) - sim.statistics_db(d.psd))[keep]
        return float(np.sum(r**2)), float(r.size), float(np.sqrt(np.mean(r**2)))
    r = np.asarray(spectral_residuals(jnp.asarray(psd), d.db, d.noise, d.weights))[keep]
    per_run = np.sqrt(np.sum(r**2, axis=1))
    return float(np.sum(r**2)), spectral_n_eff(d.weights[keep], segment), float(np.sqrt(np.mean(per_run**2)))


def judge_candidate(model: ChainModel, data: dict[str, RailRuns], steady: list[str], current: RunModel,
                    base_psd: dict[str, np.ndarray], cand: Candidate, cfg: CloseLoopConfig, state: ResumeState,
                    number: int, progress: bool) -> dict:
    """Fit one candidate on some of the steady rails' runs and judge it on the others; the decision record.

    Fitted on the runs :func:`split_runs` picks (Levenberg–Marquardt, or the grid search on band
    statistics for a slow-run candidate), then simulated once at the fitted point on every run of
    the steady rails. It is accepted only when

    * on the fitted runs, ``cfg.selection`` accepts it (BIC gain and error drop);
    * on the held-out runs, its BIC gain exceeds ``selection.min_bic_gain`` and their error falls;
    * for an effect read off a line (one that holds a ratio or cavities), every line it predicts above
      the noise floor, in any run, is in the data (:func:`predicted_lines`). A meshing impact raises
      every harmonic and the slow-run candidate acts on stick–slip runs: their single strongest bin
      is no line to look for, and the held-out runs judge them.

    The BIC counts every parameter the candidate brings (fitted and read off the lines). ``base_psd``:
    the current model's PSD (B, F) of each rail's runs. The fits' progress is kept in ``state``
    under a key of ``number``, the candidate and the rail, so a candidate tried again on an extended
    model starts afresh.
    """
    segment = int(round(SEGMENT_S * model.rig.sample_rate_hz))
    splits = {rail: split_runs(data[rail], cand, cfg.fit_speed_from_m_s) for rail in steady}
    fitted, std = {}, {}
    for rail, (fit, _) in splits.items():
        if not fit.any():
            continue
        d = data[rail].subset(fit)
        spec = current.spec(rail, cand.unknowns, frozenset({cand.name}), cand.held)
        sim = RailSimulator(model, d, spec, np.concatenate([cand.starts * 3.0, cand.starts / 3.0]))
        label = f"fit {cand.name} on rail {rail}"
        key = f"effect:{number}:{cand.name}:{rail}"
        if cand.slow_runs:
            theta, sd = grid_search(sim, cand.starts[0], span=np.asarray(cand.span), points=7, rounds=3,
                                    progress=progress, label=label, state=state, key=key)[:2]
        else:
            res = descend(sim, cand.starts, iterations=cfg.effect_iterations, state=state, key=key,
                          progress=progress, label=label)
            theta, sd = res.theta, np.sqrt(np.clip(np.diag(res.cov), 0.0, None))
        fitted[rail], std[rail] = theta, sd
    if not fitted:
        return {"name": cand.name, "params": {}, "params_SI": {}, "std_SI": {}, "accepted": False,
                "criterion_gain": 0.0,
                "evidence": f"{cand.evidence}; none of its runs is one to fit it on (a steady-sliding run at or "
                            f"{'below' if cand.slow_runs else 'above'} {cfg.fit_speed_from_m_s:g} m/s) — not added"}
    # one parameter set for all rails: the rail with most fitted runs decides (effects are of the drive and chain)
    rail = max(fitted, key=lambda r: int(splits[r][0].sum()))
    values = dict(zip(cand.unknowns, (float(x) for x in fitted[rail]))) | cand.held
    theta = np.asarray([values[n] for n in cand.unknowns])
    k = len(cand.unknowns) + len(cand.held)
    sums = {"fit": np.zeros(6), "held": np.zeros(6)}  # rss0, rss1, n_eff, Σe0², Σe1², runs
    lines = []
    for r in steady:  # judged on every steady rail, the rails it was not fitted on included
        sim = RailSimulator(model, data[r], current.spec(r, cand.unknowns, frozenset({cand.name}), cand.held),
                            np.stack([theta * 3.0, theta / 3.0]))
        psd = np.asarray(sim.psd(jnp.asarray(theta[None], jnp.float32)))[0]
        for part, keep in zip(("fit", "held"), splits[r]):
            if keep.any():
                r0, n, e0 = _scores(sim, base_psd[r], keep, cand.slow_runs, segment)
                r1, _, e1 = _scores(sim, psd, keep, cand.slow_runs, segment)
                sums[part] += [r0, r1, n, e0**2 * keep.sum(), e1**2 * keep.sum(), keep.sum()]
        if cand.held:  # an effect read off a line predicts that line in every run
            where = LINE_HZ.get(cand.name)
            at = None if where is None else np.array([where(cand.held, base_frequencies(run, model.rig))
                                                      for run in data[r].runs])
            lines += predicted_lines(data[r], base_psd[r], psd, at_hz=at)
    out = {}
    for part, (r0, r1, n, s0, s1, b) in sums.items():
        gain = bic(r0, max(n, 1.0), 0) - bic(r1, max(n, 1.0), k) if b else float("nan")
        out[part] = {"runs": int(b), "n_eff": float(n), "bic_gain": float(gain),
                     "error_before_db": float(np.sqrt(s0 / b)) if b else float("nan"),
                     "error_after_db": float(np.sqrt(s1 / b)) if b else float("nan")}
    f, h = out["fit"], out["held"]
    reasons = cfg.selection.reasons(f["bic_gain"], f["error_before_db"], f["error_after_db"])
    reasons += [f"held out: {x}" for x in held_out_reasons(cfg.selection, int(h["runs"]), h["bic_gain"],
                                                           h["error_before_db"], h["error_after_db"])]
    absent = [x for x in lines if not x["present"]]
    if absent:
        reasons.append("its predicted line is not in the data in " + ", ".join(
            f"{x['run']} ({x['frequency_hz']:.2f} Hz, +{x['predicted_db']:.1f} dB predicted, "
            f"{x['seen_db']:+.1f} dB seen)" for x in absent))
    accepted = not reasons
    what = "band statistics" if cand.slow_runs else "spectral error"
    evidence = (f"{cand.evidence}; fitted on {f['runs']} run(s): {what} {f['error_before_db']:.2f} → "
                f"{f['error_after_db']:.2f} dB, BIC gain {f['bic_gain']:.1f} (k = {k}, n_eff = {f['n_eff']:.0f}); "
                f"held out {h['runs']} run(s): {h['error_before_db']:.2f} → {h['error_after_db']:.2f} dB, "
                f"BIC gain {h['bic_gain']:.1f} (n_eff = {h['n_eff']:.0f}); predicted lines in the data: "
                f"{len(lines) - len(absent)} of {len(lines)} — "
                + ("added" if accepted else "not added: " + "; ".join(reasons)))
    return {"name": cand.name, "params": with_units(values), "params_SI": values,
            "std_SI": dict(zip(cand.unknowns, (float(x) for x in std[rail]))),
            "judged_against": sorted(current.effects),
            "evidence": evidence, "criterion_gain": float(h["bic_gain"]), "accepted": bool(accepted),
            "fitted_runs": out["fit"], "held_out_runs": out["held"], "predicted_lines": lines,
            "error_before_db": f["error_before_db"], "error_after_db": f["error_after_db"]}


def with_units(values: dict) -> dict:
    """Report names: the EffectParams field names already carry their unit."""
    return {k: float(v) for k, v in values.items()}

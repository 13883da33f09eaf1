"""Close the loop with measured data: residual → missing effect → extended model → error before and after.

The pipeline of ``jaxchain close-loop`` (one phase after another, each saved
so an interrupted run resumes where it stopped):

1. **Material.** With hysteresis tests: the base fit of p1–p5, its residual
   analysed, material effects of the catalog (``maxwell2``, ``stiffening``)
   added where a penalised criterion accepts them
   (:func:`fitting.material.diagnose_material`).
2. **Friction.** Each rail's μ0, G, H fitted to the runs' spectra with the
   material of phase 1 (:func:`fitting.friction.fit_friction`), or taken from
   friction.csv (``fit_friction=False``).
3. **Residual lines.** Measured minus simulated spectra of the runs on
   steady-sliding rails (stick–slip records are chaotic; their residual says
   little), their lines followed across runs, harmonics and sidebands kept
   with their line (:mod:`fitting.run_residuals`), and each line checked
   against the faithful model (``faithful_segment_links``): what the reduced
   model alone produces is its own error, reported as such.
4. **Candidates.** The lines' signatures rank the run-side effects
   (:data:`fitting.close_loop_candidates.SIGNATURES`). The top candidates' parameters are fitted by
   Levenberg–Marquardt through the simulator on their evidence runs, from
   several starts simulated at once; the order-type parameter (gear ratio,
   cavities) is read off the line and held. An effect is added only if it
   passes :data:`fitting.select.RUN_RULE` on the fitted runs, improves the
   runs it was not fitted on (BIC gain and error) and every line it predicts
   is in the data (:func:`judge_candidate`); then the lines are found again
   from the extended model and the next effect is sought (effects one after
   another). Every round looks afresh at the extended model's residual: a candidate rejected or
   deferred before is proposed again when its lines are still there, since it was judged against a
   model without the effect added since (one effect's lines can hide another's on the held-out
   runs); each round adds one effect or ends the search, so this terminates.
5. **Faithful fit.** Each rail refitted on the faithful model from the reduced model's values, the
   lead rail with the accepted effects' parameters and the coupled p1–p5, and a line fixed in Hz
   whose source drives the chain taken in as a nuisance ripple (:mod:`fitting.close_loop_faithful`,
   :mod:`fitting.close_loop_nuisance`): the reported ``fitted`` are its values.
6. **Report.** The error before and after (stick–slip rails by their band
   levels), the effects with their parameters (±2σ), evidence and criterion
   gain, and every residual the final model leaves
   (:class:`fitting.close_loop_result.CloseLoopReport`).

BIC of the spectral fit: n_eff·ln(RSS/n_eff) + k·ln(n_eff), RSS the sum of the
weighted squared dB residuals, k the fitted and the held parameters, n_eff
:func:`fitting.select.spectral_n_eff` (Kish's effective number of the weighted
bins over the correlation of neighbouring Hann-windowed Welch bins).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxchain import effects as effect_registry
from jaxchain.io import save_figure_atomic
from jaxchain.model import ChainModel
from jaxchain.params import EffectParams, ParameterSet, ZenerParams, field_floats
from jaxchain.resume import Fingerprint, ResumeState
from jaxchain.rig import Dataset
from jaxchain.simulate import cached_model

from .close_loop_candidates import (
    LOW_SPEED_M_S,
    RunModel,
    candidate_from_json,
    candidate_json,
    candidates_from_residual,
)
from .close_loop_faithful import FaithfulFit, effect_rail, faithful_refit, fitted_effect_names
from .close_loop_judge import judge_candidate
from .close_loop_nuisance import fixed_group_json, offer_nuisance, strongest_fixed_group, with_ripple, without_ripple
from .close_loop_records import (
    band_table,
    effect_fields,
    material_json,
    record_decisions,
    record_errors,
    record_faithful_effects,
    record_nuisance,
)
from .close_loop_residuals import (
    estimation_floor_db,
    faithful_verdict,
    fixed_line_bins,
    line_groups,
    negative_lines,
    without_lines,
)
from .close_loop_result import CloseLoopReport, KnownTruth
from .friction import (
    FRICTION_NAMES,
    ModelSpec,
    RailRuns,
    RailSimulator,
    fit_friction,
    friction_csv_start,
    prepare_rail,
)
from .run_residuals import LineGroup, residual_db
from .select import RUN_RULE, SelectionRule, best_accepted


@dataclasses.dataclass
class CloseLoopConfig:
    """Settings of :func:`close_loop` (defaults: rig-example's scale on a CPU)."""

    segment_links: int = 4
    run_in_s: float = 20.0
    band: tuple[float, float] = (0.5, 100.0)
    fit_friction: bool = True
    friction_starts: int = 5
    friction_iterations: int = 5
    effect_iterations: int = 4
    candidates_per_round: int = 2
    max_effects: int = 4
    line_strength_db: float = 10.0
    selection: SelectionRule = RUN_RULE
    fit_speed_from_m_s: float = 0.15
    faithful_segment_links: int = 1
    """Links per segment of the faithful model that confirms each residual line (1: the full chain);
    no check when it is not finer than the analysis model."""
    faithful_fit: bool = True
    """After selection, refit every rail's friction with the accepted effects' parameters on the faithful
    model (:mod:`fitting.close_loop_faithful`): the reported ``fitted`` are its values."""
    faithful_iterations: int = 12
    """Iterations of the faithful fit's fine descent (:func:`fitting.fidelity.broyden_descent`), as many as
    ``fit-friction``'s fine stage: with 6 the descent on rig-example ended mid-descent, its cost still
    falling 10 % an iteration; it stops earlier on its own convergence test."""
    fixed_line_nuisance: bool = True
    """In the faithful fit, offer the strongest line fixed in Hz a drive speed ripple at its frequency as a
    nuisance, kept where it explains the bins away from the lines (:mod:`fitting.close_loop_nuisance`);
    False: mask its bins only."""
    joint_material: bool = True
    """In the faithful fit, where the material was fitted to hysteresis tests: fit the p1–p5 the lead
    rail's friction is coupled to with it, the material fit as their prior
    (:mod:`fitting.material_coupling`); the reported ``material`` is then that fit's. False: hold p1–p5
    (their stds still widen the friction's)."""


def _psd_and_errors(model: ChainModel, data: RailRuns, spec: ModelSpec, stick_slip: bool = False,
                    psd: np.ndarray | None = None, dt_s: float | None = None):
    """Simulated PSD (B, F) and error per run (B,) of the current parameters: the weighted RMS dB error,
    or for a stick–slip rail (chaotic records) the RMS dB error of the band levels. ``psd``: one
    simulated already (only the errors are computed); ``dt_s``: the step (default: the stable one)."""
    sim = RailSimulator(model, data, spec, np.zeros((1, 0)), dt_s=dt_s)
    if psd is None:
        psd = np.asarray(sim.psd(jnp.zeros((1, 0), jnp.float32)))[0]
    if stick_slip:
        r = sim.statistics_db(psd) - sim.statistics_db(data.psd)
        return psd, np.sqrt(np.mean(r**2, axis=1))
    return psd, sim.errors_db(psd)


def _lines(model_rig, data: RailRuns, psd: np.ndarray, band, strength_db: float) -> list[LineGroup]:
    above = 10 * np.log10(np.maximum(data.psd, 1e-300) / data.noise[:, None])
    return line_groups(model_rig, data, residual_db(data.psd, psd, data.noise), above, band, strength_db)


class _Faithful:
    """The faithful (full-chain) model's verdict on residual lines, its spectra simulated once per run and
    current model (:func:`fitting.close_loop_residuals.faithful_verdict`)."""

    def __init__(self, model: ChainModel | None):
        self.model, self.seconds = model, 0.0
        self.cache: dict[str, dict[str, np.ndarray]] = {}
        self.margins: dict[int, dict[str, float]] = {}

    @staticmethod
    def _tag(rail: str, current: RunModel) -> str:
        return json.dumps((rail, sorted(current.effects), field_floats(current.effect_params), current.friction[rail]))

    def know(self, data: RailRuns, current: RunModel, psd: np.ndarray) -> None:
        """Take the faithful model's PSD (B, F) of the rail's runs at ``current`` as simulated elsewhere."""
        self.cache.setdefault(self._tag(data.rail, current), {}).update(
            {r.run_id: p for r, p in zip(data.runs, psd)})

    def filter(self, data: RailRuns, current: RunModel, groups: list[LineGroup],
               sign: float = 1.0) -> tuple[list, list]:
        """(groups that survive, records of those that do not), and ``self.margins``: the level above the
        faithful model per run of each group checked (by id); all survive without a faithful model.
        ``sign`` −1: negative lines (model above the data), which survive where the faithful model
        too stands above the data (:func:`fitting.close_loop_residuals.faithful_verdict`)."""
        if self.model is None or not groups:
            return groups, []
        t0 = time.perf_counter()
        known = self.cache.setdefault(self._tag(data.rail, current), {})
        want = {rid for g in groups for rid in g.run_ids} - set(known)
        if want:
            sub = data.subset(np.array([r.run_id in want for r in data.runs]))
            psd = _psd_and_errors(self.model, sub, current.spec(data.rail))[0]
            known.update({r.run_id: p for r, p in zip(sub.runs, psd)})
        kept, dropped = [], []
        for g in groups:
            verdict = faithful_verdict(g, data, known, sign=sign)
            self.margins[id(g)] = verdict["above_faithful_db"]
            if verdict["survives"]:
                kept.append(g)
            else:
                dropped.append(g.to_json() | {"above_faithful_db": verdict["above_faithful_db"]})
        self.seconds += time.perf_counter() - t0
        return kept, dropped


def _harmonic_excess(data: RailRuns, psd: np.ndarray, pitch_m: float, band) -> dict[str, float]:
    """Median of measured above simulated level (dB) at the integer meshing harmonics 2·f_z … of each run."""
    f = data.frequency_Hz
    resid = residual_db(data.psd, psd, data.noise)
    out = {}
    for i, r in enumerate(data.runs):
        fz = r.speed_m_s / pitch_m
        ks = np.arange(2, int(band[1] / fz) + 1)
        bins = [int(np.argmin(np.abs(f - k * fz))) for k in ks if k * fz >= band[0]]
        if len(bins) >= 3:
            out[r.run_id] = float(np.median(resid[i, bins]))
    return out


def _low_speed_excess(data: RailRuns, psd: np.ndarray) -> dict[str, float]:
    """Broadband (0.5–30 Hz) mean level of measured above simulated, dB, of the slow runs."""
    f = data.frequency_Hz
    band = (f >= 0.5) & (f <= 30.0)
    resid = residual_db(data.psd, psd, data.noise)
    return {r.run_id: float(np.mean(resid[i, band])) for i, r in enumerate(data.runs)
            if r.speed_m_s <= LOW_SPEED_M_S}


def close_loop(dataset: Dataset, model: ChainModel, pset: ParameterSet, config: CloseLoopConfig | None = None, *,
               state_dir: Path | None = None, restart: bool = False, progress: bool = True,
               log=print, truth: KnownTruth | None = None) -> CloseLoopReport:
    """Fit, diagnose, extend and refit; returns the report (``report.json``'s content plus figure data).

    Args:
        dataset: the measured data (hysteresis.csv and/or runs).
        model: the (reduced) chain model of the dataset's rig, for the runs.
        pset: material and drive to use where the dataset has no hysteresis tests, and friction where
            it has no friction.csv.
        state_dir: where the progress is saved (an interrupted run resumes from it):
            ``.close_loop_state.json`` (:class:`jaxchain.resume.ResumeState`, fingerprinted by the
            dataset's files, the configuration, ``pset`` and the model) and the states of the
            material and friction fits beside it.  A state of other inputs or settings is
            refused (:class:`jaxchain.resume.StaleStateError`, naming what differs).
        restart: discard the saved states and start over.
        truth: the parameters the data were made with, where known (virtual rigs): the report then
            gives, per run, the truth's own error against the records (at ``model``'s fidelity).
    """
    cfg = config or CloseLoopConfig()
    options = {"config": dataclasses.asdict(cfg), "segments": model.segments, "material": field_floats(pset.material),
               "drive": field_floats(pset.drive), "friction": {r: field_floats(f) for r, f in pset.friction.items()}}
    state = ResumeState(None if state_dir is None else state_dir / ".close_loop_state.json",
                        Fingerprint.of("close-loop", files={"dataset": dataset.path}, options=options), restart=restart)
    timings = dict(state.get("timings") or {})
    report = CloseLoopReport(dataset.rig.name)

    # 1. material
    t0 = time.perf_counter()
    material, effect_params = pset.material, EffectParams()
    material_std: dict[str, float] | None = None  # the hysteresis fit's, where there is one
    effects: frozenset[str] = frozenset()
    if (dataset.path / "hysteresis.csv").exists():
        mat = state.get("material")
        if mat is None:
            log("phase 1: material — hysteresis fit and residual analysis")
            from .hysteresis_data import load_hysteresis
            from .material import diagnose_material

            diag = diagnose_material(load_hysteresis(dataset.path), progress=progress, restart=restart,
                                     state_file=None if state_dir is None else state_dir / ".material_state.json")
            mat = material_json(diag)
            if state_dir is not None:  # the figures need the diagnosis, which the saved state does not keep
                for which in ("before", "after"):
                    save_figure_atomic(diag.analysis_figure(which), state_dir / f"material_residuals_{which}.png")
            state["material"] = mat
            timings["material_s"] = time.perf_counter() - t0
            state["timings"] = timings
        material = ZenerParams(**mat["material_SI"])
        effects = frozenset(mat["enabled"])
        effect_params = EffectParams(**mat["effect_params_SI"])
        material_std = mat.get("material_std_SI")
        report.baseline["hysteresis_rmse_N"] = mat["baseline_rmse_N"]
        report.final["hysteresis_rmse_N"] = mat["final_rmse_N"]
        record_decisions(report, mat["decisions"])
        report.material_residual = mat.get("residual", {}) | {"leftover": mat.get("leftover")}
        for e in report.effects:  # the final model's values (a later effect refits the earlier ones)
            e["params"] = {k: float(getattr(effect_params, k)) for k in effect_fields({e["name"]})}
    report.fitted["material"] = {k: float(v) for k, v in material.to_paper_units().items()}
    report.fitted["effects"] = sorted(effects)
    report.fitted["effect_params"] = {k: float(getattr(effect_params, k)) for k in effect_fields(effects)}
    if not dataset.runs:
        report.timings_s = timings
        return report

    # 2. friction
    t0 = time.perf_counter()
    rails = sorted({r.rail for r in dataset.runs})
    fric = state.get("friction")
    if fric is None:
        if cfg.fit_friction:
            log("phase 2: friction — μ0, G, H of each rail from the runs' spectra")
            fit = fit_friction(dataset, material, pset.drive, model, run_in_s=cfg.run_in_s, band=cfg.band,
                               starts=cfg.friction_starts, iterations=cfg.friction_iterations,
                               fit_speed_from_m_s=cfg.fit_speed_from_m_s, effects=effects,
                               effect_params=effect_params, state_dir=state_dir, restart=restart,
                               progress=progress)
            fric = {rail: [fit.rails[rail][k] for k in FRICTION_NAMES] for rail in rails}
        else:
            fric = {rail: [float(x) for x in friction_csv_start(dataset, rail)] for rail in rails}
        state["friction"] = fric
        timings["friction_s"] = time.perf_counter() - t0
        state["timings"] = timings
    current = RunModel(material, pset.drive, {r: tuple(v) for r, v in fric.items()}, effects, effect_params)
    steady = [r for r in rails if current.friction[r][1] >= 0]
    data = {rail: prepare_rail(dataset, rail, cfg.run_in_s, cfg.band) for rail in rails}

    # 3. baseline residual
    def evaluate(m: RunModel):
        return {rail: _psd_and_errors(model, data[rail], m.spec(rail), rail not in steady) for rail in rails}

    t0 = time.perf_counter()
    base_eval = evaluate(current)
    record_errors(report.baseline, base_eval, steady)
    report.per_run_before_db = {run.run_id: float(e) for r in rails for run, e in zip(data[r].runs, base_eval[r][1])}
    report.residual_before = {r: base_eval[r][0] for r in rails}
    timings["baseline_s"] = timings.get("baseline_s", 0.0) + time.perf_counter() - t0
    faithful = _Faithful(_faithful_model(dataset, model, cfg))
    coarse: dict[str, dict] = {}  # the lines the faithful model does not confirm, by frequency

    # 4. candidates, one effect after another; a round's candidates are saved before they are fitted,
    # so an interrupted round resumes with the same candidates and skips the ones already decided
    decisions = state.get("decisions") or []
    rnd = state.get("round")
    for d in decisions[:rnd["first"] if rnd else len(decisions)]:  # replay what finished rounds decided
        if d["accepted"]:
            current = _extended(current, d)
    evals = evaluate(current) if decisions else base_eval
    t0 = time.perf_counter()
    while sum(d["accepted"] for d in decisions) < cfg.max_effects:
        if rnd is None:
            # every round follows an extension: only the effects already in the model are out
            tried = {d["name"] for d in decisions if d["accepted"]}
            groups: list[LineGroup] = []
            slow: dict[str, float] = {}
            harmonics: dict[str, float] = {}
            for rail in steady:
                found_here, dropped = faithful.filter(data[rail], current, _lines(
                    dataset.rig, data[rail], evals[rail][0], cfg.band, cfg.line_strength_db))
                groups += found_here
                coarse |= {f"{d['frequency_hz']:.2f}": d for d in dropped}
                slow |= _low_speed_excess(data[rail], evals[rail][0])
                harmonics |= _harmonic_excess(data[rail], evals[rail][0], dataset.rig.pitch_m, cfg.band)
            # the latest model's fixed lines: this round's candidates and the faithful refit are fitted without them
            fixed_lines = state["fixed_lines"] = fixed_line_bins(groups)
            state["fixed_groups"] = [fixed_group_json(g) for g in groups if g.kind == "fixed"]
            runs = {r.run_id: r for r in dataset.runs}
            resolution = float(data[steady[0]].frequency_Hz[1]) if steady else 1.0
            found = candidates_from_residual(groups, runs, slow, harmonics, cfg.line_strength_db, resolution)
            cands = [c for c in found if c.name not in tried and c.name in effect_registry.CATALOG]
            if not cands:
                break
            rnd = {"first": len(decisions),
                   "candidates": [candidate_json(c) for c in cands[:cfg.candidates_per_round]],
                   "fixed_lines": fixed_lines}
            state["round"] = rnd
        judged = {r: without_lines(data[r], [tuple(x) for x in rnd.get("fixed_lines", [])]) for r in steady}
        for cand in map(candidate_from_json, rnd["candidates"]):
            if any(d["name"] == cand.name for d in decisions[rnd["first"]:]):
                continue  # decided before an interruption
            log(f"phase 4: candidate {cand.name} — {cand.evidence}")
            decisions.append(judge_candidate(model, data | judged, steady, current,
                                             {r: evals[r][0] for r in steady}, cand, cfg, state, len(decisions),
                                             progress))
            state["decisions"] = decisions
        # keep only the best accepted effect of this round; the others are tried again from the extended model
        this_round = decisions[rnd["first"]:]
        best = best_accepted(this_round, lambda d: d["accepted"], lambda d: d["criterion_gain"])
        accepted = [d for d in this_round if d["accepted"]]
        for d in accepted:
            if d is not best:
                d["accepted"], d["deferred"] = False, True
                d["evidence"] += " (deferred: a stronger effect was added in the same round; re-examined after it)"
        rnd = None
        state["round"] = None
        state["decisions"] = decisions
        if best is None:
            break
        current = _extended(current, best)
        evals = evaluate(current)
    timings["effects_s"] = timings.get("effects_s", 0.0) + time.perf_counter() - t0
    state["timings"] = timings

    # 5. the reported parameters at the faithful model (selection stayed on the reduced one)
    record_decisions(report, decisions)
    reduced_errors: dict = {}
    record_errors(reduced_errors, evals, steady)
    report.final |= reduced_errors | {"reduced_model_" + k: v for k, v in reduced_errors.items()}
    reduced, final = evals, evals
    truth_model: tuple[ChainModel, dict[str, float]] = (model, {})  # the truth's own error: at the reporting model
    if cfg.faithful_fit and faithful.model is not None:
        t0 = time.perf_counter()
        saved = state.get("faithful")
        # fitted without the lines fixed in Hz, as the candidates were: no catalog effect explains them, and
        # left in they pull the friction (on rig-twofold the 43 Hz line and its sidebands)
        fixed = [tuple(x) for x in state.get("fixed_lines") or []]
        group = strongest_fixed_group(state.get("fixed_groups") or [])
        lead = effect_rail(data, steady, cfg.fit_speed_from_m_s)
        if saved is None and "nuisance" not in state and cfg.fixed_line_nuisance and group and lead:
            log(f"phase 5: the {group['frequency_hz']:.1f} Hz line fixed in Hz — a drive speed ripple at it "
                f"as a nuisance, on K={faithful.model.segment_links}?")
            state["nuisance"] = offer_nuisance(faithful.model, data[lead].gradient_fit_runs(cfg.fit_speed_from_m_s),
                                               current, group, fixed, cfg.selection.min_bic_gain) | {
                "line": {k: v for k, v in group.items() if k not in ("score", "lines", "bins")}}
        nuisance = state.get("nuisance")
        if saved is None:
            start, names = current, fitted_effect_names(decisions)
            if nuisance and nuisance["kept"] and group:  # its line explained: its bins back in the fit
                start = with_ripple(current, nuisance["frequency_hz"], nuisance["amplitude"])
                names += ("fixed_ripple_amplitude",)
                fixed = [x for x in fixed if list(x) not in group["bins"]]
            masked = {r: without_lines(data[r], fixed) for r in rails}
            saved = faithful_refit(model, faithful.model, masked, steady, start, names,
                                   iterations=cfg.faithful_iterations, fit_speed_from_m_s=cfg.fit_speed_from_m_s,
                                   state_dir=state_dir, fingerprint=options, restart=restart, progress=progress,
                                   coarse_refit=bool(names or fixed),
                                   material_std=material_std, joint_material=cfg.joint_material,
                                   log=log).to_json()
            for r, info in saved["info"].items():
                ids = {run.run_id for run in data[r].runs}
                info["masked_fixed_lines"] = [[run, f] for run, f in fixed if run in ids]
            state["faithful"] = saved
            timings["faithful_fit_s"] = time.perf_counter() - t0
            state["timings"] = timings
        refit = FaithfulFit.from_json(saved, current)
        current = refit.model
        final = {r: _psd_and_errors(model, data[r], current.spec(r), r not in steady, psd=refit.psd[r]) for r in rails}
        for r in rails:  # the lines below are judged against these spectra
            faithful.know(data[r], current, refit.psd[r])
        evals = evaluate(current)  # the reduced model at the faithful values: its lines, checked below
        report.faithful_fit = refit.info
        report.fitted["material"] = {k: float(v) for k, v in current.material.to_paper_units().items()}
        record_faithful_effects(report, refit.info)
        record_errors(report.final, final, steady)
        truth_model = (faithful.model, {r: refit.info[r]["dt_s"] for r in rails})

    # 6. every residual the final model leaves
    report.per_run_after_db = {run.run_id: float(e) for r in rails for run, e in zip(data[r].runs, final[r][1])}
    report.residual_after = {r: final[r][0] for r in rails}
    rank = lambda g: -g.strength_db * len(g.lines)  # noqa: E731
    for rail in steady:
        kept, dropped = faithful.filter(data[rail], current, _lines(dataset.rig, data[rail], evals[rail][0], cfg.band,
                                                                   cfg.line_strength_db))
        coarse |= {f"{d['frequency_hz']:.2f}": d for d in dropped}
        for g in sorted(kept, key=rank):  # with the level above the faithful model, where it was checked
            j = g.to_json() | ({"above_faithful_db": faithful.margins[id(g)]} if id(g) in faithful.margins else {})
            (report.weak_lines if g.kind == "single" else report.unexplained).append(j)
        # a line the reduced model has and the faithful one lacks is the reduction's error, not misfit
        kept, dropped = faithful.filter(data[rail], current, negative_lines(
            dataset.rig, data[rail], evals[rail][0], cfg.band, cfg.line_strength_db), sign=-1.0)
        coarse |= {f"-{d['frequency_hz']:.2f}": d | {"negative": True} for d in dropped}
        report.negative_lines += [g.to_json() | ({"faithful_above_data_db": faithful.margins[id(g)]}
                                                 if id(g) in faithful.margins else {}) for g in sorted(kept, key=rank)]
    report.coarse_model_lines = list(coarse.values())
    if cfg.faithful_fit and faithful.model is not None and state.get("nuisance"):
        record_nuisance(report, state["nuisance"], report.faithful_fit)
    report.band_misfit = band_table(data, base_eval, final, steady)
    report.per_run = _per_run_table(dataset, data, base_eval, final, steady, truth, *truth_model)
    for row in report.per_run:  # the reduced model at its own fit, beside the reported one
        i = [r.run_id for r in data[row["rail"]].runs].index(row["run"])
        row["reduced_after_db"] = float(reduced[row["rail"]][1][i])
    timings["faithful_check_s"] = timings.get("faithful_check_s", 0.0) + faithful.seconds
    report.fitted["friction"] = {r: dict(zip(FRICTION_NAMES, current.friction[r])) for r in rails}
    catalog = without_ripple(current)  # a nuisance is reported beside the effects (fitted.nuisance)
    report.fitted["effects"] = sorted(catalog.effects)
    report.fitted["effect_params"] = {k: float(getattr(catalog.effect_params, k))
                                         for k in effect_fields(catalog.effects)}
    if report.faithful_fit:
        report.fitted["friction_pm_2sigma"] = {r: {k: i["pm_2sigma"][k] for k in FRICTION_NAMES}
                                               for r, i in report.faithful_fit.items() if i["moved"]}
        report.fitted["reporting_model"] = {r: i["model"] for r, i in report.faithful_fit.items()}
    report.data = data
    report.timings_s = timings
    return report


def _faithful_model(dataset: Dataset, model: ChainModel, cfg: CloseLoopConfig) -> ChainModel | None:
    """The faithful model of the lines' check, or None where it is not finer than ``model``."""
    if dataset.rig.links // cfg.faithful_segment_links <= model.segments:
        return None
    return cached_model(dataset.rig, cfg.faithful_segment_links)


def _per_run_table(dataset: Dataset, data: dict[str, RailRuns], before: dict, after: dict, steady: list[str],
                   truth: KnownTruth | None, model: ChainModel, dt_s: dict[str, float]) -> list[dict]:
    """Per run: the error's kind (bins, or band levels for stick–slip), before and after, the estimation
    floor (what a perfect model would make) and, where the truth is known, the truth's own error (at
    the reporting ``model``, each rail at its step ``dt_s``, default the stable one)."""
    out = []
    for rail, d in data.items():
        floor = estimation_floor_db(d, dataset.rig.sample_rate_hz) if rail in steady else None
        own = None
        if truth is not None:
            spec = ModelSpec(truth.material, truth.drive, truth.friction[rail], truth.effects, truth.effect_params, ())
            own = _psd_and_errors(model, d, spec, rail not in steady, dt_s=dt_s.get(rail))[1]
        for i, run in enumerate(d.runs):
            out.append({"run": run.run_id, "rail": rail, "error": "bins" if rail in steady else "band levels",
                        "before_db": float(before[rail][1][i]), "after_db": float(after[rail][1][i]),
                        "estimation_floor_db": floor, "truth_db": None if own is None else float(own[i])})
    return out


def _extended(m: RunModel, decision: dict) -> RunModel:
    """The run model with a decided effect switched on at its fitted parameters."""
    return dataclasses.replace(m, effects=m.effects | {decision["name"]},
                               effect_params=dataclasses.replace(m.effect_params, **decision["params_SI"]))

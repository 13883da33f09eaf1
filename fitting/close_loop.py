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
   (:data:`SIGNATURES`). The top candidates' parameters are fitted by
   Levenberg–Marquardt through the simulator on their evidence runs, from
   several starts simulated at once; the order-type parameter (gear ratio,
   cavities) is read off the line and held. An effect is added only if it
   passes :data:`fitting.select.RUN_RULE` on the fitted runs, improves the
   runs it was not fitted on (BIC gain and error) and every line it predicts
   is in the data (:func:`judge_candidate`); then the lines are found again
   from the extended model and the next effect is sought (effects one after
   another; a deferred candidate is refitted against the extended model).
5. **Report.** The error before and after (stick–slip rails by their band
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
from jaxchain.effects import REGISTRY
from jaxchain.io import save_figure_atomic
from jaxchain.model import ChainModel
from jaxchain.params import DriveParams, EffectParams, ParameterSet, ZenerParams, field_floats
from jaxchain.resume import Fingerprint, ResumeState
from jaxchain.rig import Dataset
from jaxchain.simulate import cached_model

from .close_loop_residuals import band_misfit, estimation_floor_db, faithful_verdict, line_groups, negative_lines
from .close_loop_result import CloseLoopReport, KnownTruth
from .friction import (
    FRICTION_NAMES,
    STAT_BANDS,
    ModelSpec,
    RailRuns,
    RailSimulator,
    descend,
    fit_friction,
    friction_csv_start,
    grid_search,
    prepare_rail,
)
from .run_residuals import LineGroup, base_frequencies, residual_db
from .select import RUN_RULE, SelectionRule, best_accepted, bic, held_out_reasons, spectral_n_eff
from .spectra import SEGMENT_S, spectral_residuals

SIGNATURES = {name: effect.signature for name, effect in REGISTRY.items() if effect.in_catalog}
"""The residual signature that points to each catalog effect (:data:`jaxchain.effects.REGISTRY`)."""

LOW_SPEED_M_S = 0.08
"""Runs at or below this speed are the stribeck signature's evidence."""


@dataclasses.dataclass(frozen=True)
class Candidate:
    """An effect the residual points to, with what is read off the residual.

    Attributes:
        name: catalog effect; unknowns: its fitted parameters; held: its parameters read off the lines.
        starts: (S, len(unknowns)) starting values; evidence: why; score: rank (larger first).
        slow_runs: fit it on the slow runs (stribeck), whose records are stick–slip:
            derivative-free on band statistics (:func:`fitting.friction.grid_search`),
            from the first start over ±``span``.
        span: the grid search's full width per unknown.
        fit_runs: the runs whose residual points to it (its evidence): it is fitted on those of them
            the speed rule admits and judged on every other steady run (:func:`split_runs`).
    """

    name: str
    unknowns: tuple[str, ...]
    held: dict
    starts: np.ndarray
    evidence: str
    score: float
    slow_runs: bool = False
    span: tuple[float, ...] = ()
    fit_runs: tuple[str, ...] = ()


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


def candidate_of(name: str, held: dict, evidence: str, score: float, fit_runs=()) -> Candidate:
    """A candidate of a registered effect: its fitted parameters, starts and fit kind from
    :data:`jaxchain.effects.REGISTRY`, ``held`` read off the residual, ``fit_runs`` its evidence."""
    e = REGISTRY[name]
    if set(held) != set(e.held):
        raise ValueError(f"{name} holds {list(e.held)} read off the residual, got {sorted(held)}")
    return Candidate(name, e.fitted, held, np.array(e.starts, float), evidence, score, e.slow_runs, e.span,
                     tuple(fit_runs))


def _order_is_multiple(order: float, step: float, tolerance: float) -> bool:
    """order ≈ k·step, k ≥ 1, within ``tolerance`` (relative to the order)."""
    k = round(order / step)
    return k >= 1 and abs(order - k * step) <= tolerance * order


def candidates_from_residual(groups: list[LineGroup], runs: dict, low_speed_excess_db: dict[str, float],
                             harmonic_excess_db: dict[str, float], min_strength_db: float,
                             resolution_hz: float) -> list[Candidate]:
    """Rank run-side catalog effects by the signatures (:data:`SIGNATURES`) in the residual.

    ``groups``: the residual lines followed across runs; ``low_speed_excess_db``:
    broadband excess of the slow runs; ``harmonic_excess_db``: median excess at
    the integer meshing harmonics of each run. An order is read as a multiple
    of k·step within max(1 %, 1.5 frequency bins).
    """
    out: dict[str, Candidate] = {}

    def offer(c: Candidate):
        if c.name not in out or out[c.name].score < c.score:
            out[c.name] = c

    teeth = {runs[rid].teeth for g in groups for rid in g.run_ids}
    for g in groups:
        if g.kind != "order" or g.order is None or len(g.lines) < 2 or g.strength_db < min_strength_db:
            continue
        score = g.strength_db * len(g.lines)
        tol = max(0.01, 1.5 * resolution_hz / g.frequency_hz)
        if g.family == "sprocket" and not all(_order_is_multiple(g.order, z, tol) for z in teeth):
            offer(candidate_of("drive_ripple", {"ripple_ratio": g.order}, g.describe(), score, g.run_ids))
        elif g.family == "meshing":
            if _order_is_multiple(g.order, 1.0, tol):
                continue  # the integer harmonics: judged together below
            # the cavities whose k/c lies nearest (a low line's tolerance can admit several c)
            order = g.order
            fits = [c for c in range(2, 9) if _order_is_multiple(order, 1.0 / c, tol)]
            if fits:
                c = min(fits, key=lambda c: abs(order * c - round(order * c)) / c)
                offer(candidate_of("pitch_pattern", {"pitch_cavities": float(c)}, g.describe(), score, g.run_ids))
    raised = {rid: e for rid, e in harmonic_excess_db.items() if e > min_strength_db / 2}
    if len(raised) >= 2:
        evidence = ("the integer meshing harmonics stand above the model (median over 2·f_z, 3·f_z, …): "
                    + ", ".join(f"{r} +{e:.1f} dB" for r, e in raised.items()))
        offer(candidate_of("meshing_impact", {}, evidence, sum(raised.values()) * 3, tuple(raised)))
    slow = {rid: e for rid, e in low_speed_excess_db.items() if e > 3.0}
    if len(slow) >= 2:
        evidence = "slow runs above the model, broadband: " + ", ".join(f"{r} +{e:.1f} dB" for r, e in slow.items())
        offer(candidate_of("stribeck", {}, evidence, sum(slow.values()) * 3, tuple(slow)))
    return sorted(out.values(), key=lambda c: -c.score)


@dataclasses.dataclass
class _RunModel:
    """The current run-side model: fixed friction per rail, switched-on effects and their parameters."""

    material: ZenerParams
    drive: DriveParams
    friction: dict[str, tuple[float, float, float]]
    effects: frozenset[str]
    effect_params: EffectParams

    def spec(self, rail: str, names: tuple[str, ...] = (), extra: frozenset[str] = frozenset(),
             held: dict | None = None) -> ModelSpec:
        fx = dataclasses.replace(self.effect_params, **(held or {}))
        return ModelSpec(self.material, self.drive, self.friction[rail], self.effects | extra, fx, names)


def _psd_and_errors(model: ChainModel, data: RailRuns, spec: ModelSpec, stick_slip: bool = False):
    """Simulated PSD (B, F) and error per run (B,) of the current parameters: the weighted RMS dB error,
    or for a stick–slip rail (chaotic records) the RMS dB error of the band levels."""
    sim = RailSimulator(model, data, spec, np.zeros((1, 0)))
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

    def filter(self, data: RailRuns, current: _RunModel, groups: list[LineGroup]) -> tuple[list, list]:
        """(groups that survive, records of those that do not), and ``self.margins``: the level above the
        faithful model per run of each group checked (by id); all survive without a faithful model."""
        if self.model is None or not groups:
            return groups, []
        t0 = time.perf_counter()
        tag = (data.rail, sorted(current.effects), field_floats(current.effect_params), current.friction[data.rail])
        known = self.cache.setdefault(json.dumps(tag), {})
        want = {rid for g in groups for rid in g.run_ids} - set(known)
        if want:
            sub = data.subset(np.array([r.run_id in want for r in data.runs]))
            psd = _psd_and_errors(self.model, sub, current.spec(data.rail))[0]
            known.update({r.run_id: p for r, p in zip(sub.runs, psd)})
        kept, dropped = [], []
        for g in groups:
            verdict = faithful_verdict(g, data, known)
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
    effects: frozenset[str] = frozenset()
    if (dataset.path / "hysteresis.csv").exists():
        mat = state.get("material")
        if mat is None:
            log("phase 1: material — hysteresis fit and residual analysis")
            from .hysteresis_data import load_hysteresis
            from .material import diagnose_material

            diag = diagnose_material(load_hysteresis(dataset.path), progress=progress, restart=restart,
                                     state_file=None if state_dir is None else state_dir / ".material_state.json")
            mat = _material_json(diag)
            if state_dir is not None:  # the figures need the diagnosis, which the saved state does not keep
                for which in ("before", "after"):
                    save_figure_atomic(diag.analysis_figure(which), state_dir / f"material_residuals_{which}.png")
            state["material"] = mat
            timings["material_s"] = time.perf_counter() - t0
            state["timings"] = timings
        material = ZenerParams(**mat["material_SI"])
        effects = frozenset(mat["enabled"])
        effect_params = EffectParams(**mat["effect_params_SI"])
        report.baseline["hysteresis_rmse_N"] = mat["baseline_rmse_N"]
        report.final["hysteresis_rmse_N"] = mat["final_rmse_N"]
        _record_decisions(report, mat["decisions"])
        report.material_residual = mat.get("residual", {}) | {"leftover": mat.get("leftover")}
        for e in report.effects:  # the final model's values (a later effect refits the earlier ones)
            e["params"] = {k: float(getattr(effect_params, k)) for k in _effect_fields({e["name"]})}
    report.fitted["material"] = {k: float(v) for k, v in material.to_paper_units().items()}
    report.fitted["effects"] = sorted(effects)
    report.fitted["effect_params"] = {k: float(getattr(effect_params, k)) for k in _effect_fields(effects)}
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
    current = _RunModel(material, pset.drive, {r: tuple(v) for r, v in fric.items()}, effects, effect_params)
    steady = [r for r in rails if current.friction[r][1] >= 0]
    data = {rail: prepare_rail(dataset, rail, cfg.run_in_s, cfg.band) for rail in rails}

    # 3. baseline residual
    def evaluate(m: _RunModel):
        return {rail: _psd_and_errors(model, data[rail], m.spec(rail), rail not in steady) for rail in rails}

    t0 = time.perf_counter()
    base_eval = evaluate(current)
    _record_errors(report.baseline, base_eval, steady)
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
            tried = {d["name"] for d in decisions if not d.get("deferred")}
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
            runs = {r.run_id: r for r in dataset.runs}
            resolution = float(data[steady[0]].frequency_Hz[1]) if steady else 1.0
            found = candidates_from_residual(groups, runs, slow, harmonics, cfg.line_strength_db, resolution)
            cands = [c for c in found if c.name not in tried and c.name in effect_registry.CATALOG]
            if not cands:
                break
            rnd = {"first": len(decisions),
                   "candidates": [_candidate_json(c) for c in cands[:cfg.candidates_per_round]]}
            state["round"] = rnd
        for cand in map(_candidate_from_json, rnd["candidates"]):
            if any(d["name"] == cand.name for d in decisions[rnd["first"]:]):
                continue  # decided before an interruption
            log(f"phase 4: candidate {cand.name} — {cand.evidence}")
            decisions.append(judge_candidate(model, data, steady, current, {r: evals[r][0] for r in steady}, cand,
                                             cfg, state, len(decisions), progress))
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

    # 5. final errors and every residual the final model leaves
    _record_decisions(report, decisions)
    _record_errors(report.final, evals, steady)
    report.per_run_after_db = {run.run_id: float(e) for r in rails for run, e in zip(data[r].runs, evals[r][1])}
    report.residual_after = {r: evals[r][0] for r in rails}
    rank = lambda g: -g.strength_db * len(g.lines)  # noqa: E731
    for rail in steady:
        kept, dropped = faithful.filter(data[rail], current, _lines(dataset.rig, data[rail], evals[rail][0], cfg.band,
                                                                   cfg.line_strength_db))
        coarse |= {f"{d['frequency_hz']:.2f}": d for d in dropped}
        for g in sorted(kept, key=rank):  # with the level above the faithful model, where it was checked
            j = g.to_json() | ({"above_faithful_db": faithful.margins[id(g)]} if id(g) in faithful.margins else {})
            (report.weak_lines if g.kind == "single" else report.unexplained).append(j)
        report.negative_lines += [g.to_json() for g in sorted(negative_lines(
            dataset.rig, data[rail], evals[rail][0], cfg.band, cfg.line_strength_db), key=rank)]
    report.coarse_model_lines = list(coarse.values())
    report.band_misfit = _band_table(data, base_eval, evals, steady)
    report.per_run = _per_run_table(dataset, data, base_eval, evals, steady, truth, model)
    timings["faithful_check_s"] = timings.get("faithful_check_s", 0.0) + faithful.seconds
    report.fitted["friction"] = {r: dict(zip(FRICTION_NAMES, current.friction[r])) for r in rails}
    report.fitted["effects"] = sorted(current.effects)
    report.fitted["effect_params"] = {k: float(getattr(current.effect_params, k))
                                         for k in _effect_fields(current.effects)}
    report.data = data
    report.timings_s = timings
    return report


def _faithful_model(dataset: Dataset, model: ChainModel, cfg: CloseLoopConfig) -> ChainModel | None:
    """The faithful model of the lines' check, or None where it is not finer than ``model``."""
    if dataset.rig.links // cfg.faithful_segment_links <= model.segments:
        return None
    return cached_model(dataset.rig, cfg.faithful_segment_links)


def _record_errors(where: dict, evals: dict, steady: list[str]) -> None:
    """``spectral_error_db``: weighted RMS dB over the steady rails' runs, bin by bin;
    ``stick_slip_error_db``: RMS dB of the band levels over the stick–slip rails' runs (None without)."""
    bins = [e for r in steady for e in evals[r][1]]
    stats = [e for r in evals if r not in steady for e in evals[r][1]]
    rms = lambda e: float(np.sqrt(np.mean(np.square(e)))) if e else None  # noqa: E731
    where["spectral_error_db"], where["stick_slip_error_db"] = rms(bins), rms(stats)


def _band_table(data: dict[str, RailRuns], before: dict, after: dict, steady: list[str]) -> list[dict]:
    """Broadband misfit by band over the steady rails' runs: mean and RMS over runs of the band's mean
    measured − model level (dB), before and after."""
    b = np.concatenate([band_misfit(data[r], before[r][0]) for r in steady]) if steady else np.zeros((0, 0))
    a = np.concatenate([band_misfit(data[r], after[r][0]) for r in steady]) if steady else np.zeros((0, 0))
    return [{"band_Hz": [lo, hi], "mean_before_db": float(b[:, j].mean()), "rms_before_db": float(np.sqrt(np.mean(
        b[:, j] ** 2))), "mean_after_db": float(a[:, j].mean()), "rms_after_db": float(np.sqrt(np.mean(a[:, j] ** 2)))}
            for j, (lo, hi) in enumerate(STAT_BANDS)] if steady else []


def _per_run_table(dataset: Dataset, data: dict[str, RailRuns], before: dict, after: dict, steady: list[str],
                   truth: KnownTruth | None, model: ChainModel) -> list[dict]:
    """Per run: the error's kind (bins, or band levels for stick–slip), before and after, the estimation
    floor (what a perfect model would make) and, where the truth is known, the truth's own error."""
    out = []
    for rail, d in data.items():
        floor = estimation_floor_db(d, dataset.rig.sample_rate_hz) if rail in steady else None
        own = None
        if truth is not None:
            spec = ModelSpec(truth.material, truth.drive, truth.friction[rail], truth.effects, truth.effect_params, ())
            own = _psd_and_errors(model, d, spec, rail not in steady)[1]
        for i, run in enumerate(d.runs):
            out.append({"run": run.run_id, "rail": rail, "error": "bins" if rail in steady else "band levels",
                        "before_db": float(before[rail][1][i]), "after_db": float(after[rail][1][i]),
                        "estimation_floor_db": floor, "truth_db": None if own is None else float(own[i])})
    return out


def _extended(m: _RunModel, decision: dict) -> _RunModel:
    """The run model with a decided effect switched on at its fitted parameters."""
    return dataclasses.replace(m, effects=m.effects | {decision["name"]},
                               effect_params=dataclasses.replace(m.effect_params, **decision["params_SI"]))


def _candidate_json(c: Candidate) -> dict:
    return dataclasses.asdict(c) | {"starts": np.asarray(c.starts).tolist(), "span": list(c.span)}


def _candidate_from_json(doc: dict) -> Candidate:
    return Candidate(**(doc | {"unknowns": tuple(doc["unknowns"]), "starts": np.asarray(doc["starts"], float),
                               "span": tuple(doc["span"]), "fit_runs": tuple(doc.get("fit_runs", ()))}))


def _record_decisions(report: CloseLoopReport, decisions: list[dict]) -> None:
    """Add each effect's last decision to the report's ``effects`` (added) or ``rejected``."""
    last = {d["name"]: d for d in decisions}
    for d in last.values():
        entry = {k: d[k] for k in ("name", "params", "evidence", "criterion_gain")}
        entry |= {k: d[k] for k in ("fitted_runs", "held_out_runs", "predicted_lines") if k in d}
        if d.get("std_SI"):
            entry["pm_2sigma"] = {k: 2.0 * v for k, v in d["std_SI"].items()}
        (report.effects if d["accepted"] else report.rejected).append(entry)


def _material_json(diag) -> dict:
    """What the close loop keeps of a :class:`fitting.material.MaterialDiagnosis` (JSON-able)."""
    return {"material_SI": field_floats(diag.params), "enabled": list(diag.effects),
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


def _effect_fields(effects) -> list[str]:
    from jaxchain.effects import EFFECT_FIELDS

    return [f for e in sorted(effects) for f in EFFECT_FIELDS[e]]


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
           "pitch_pattern": lambda held, base: base["meshing"] / held["pitch_cavities"]}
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
        psd_without, psd_with: simulated PSD (B, F) of the rail's runs.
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


def judge_candidate(model: ChainModel, data: dict[str, RailRuns], steady: list[str], current: _RunModel,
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
            theta, sd, _ = grid_search(sim, cand.starts[0], span=np.asarray(cand.span), points=7, rounds=3,
                                       progress=progress, label=label, state=state, key=key)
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
    return {"name": cand.name, "params": _with_units(values), "params_SI": values,
            "std_SI": dict(zip(cand.unknowns, (float(x) for x in std[rail]))),
            "evidence": evidence, "criterion_gain": float(h["bic_gain"]), "accepted": bool(accepted),
            "fitted_runs": out["fit"], "held_out_runs": out["held"], "predicted_lines": lines,
            "error_before_db": f["error_before_db"], "error_after_db": f["error_after_db"]}


def _with_units(values: dict) -> dict:
    """Report names: the EffectParams field names already carry their unit."""
    return {k: float(v) for k, v in values.items()}

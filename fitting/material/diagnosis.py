"""The material diagnosis: add material effects one after another while the selection rule accepts them."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jaxchain.params import EffectParams, ZenerParams
from jaxchain.resume import Fingerprint, ResumeState, StaleStateError

from ..hysteresis import PAPER_UNITS, PARAMETERS, HysteresisFit, HysteresisProblem, fit_hysteresis
from ..hysteresis_data import HysteresisData, load_hysteresis
from ..select import MATERIAL_HOLDOUT_RULE, HeldOutRule, best_accepted, bic
from .extended import (
    _SI_FIELDS,
    FIT_STARTS,
    EffectFit,
    _arrays,
    _order,
    _scales,
    _starts,
    _theta_of,
    effect_values,
    fit_with_effects,
    model_residual,
)
from .holdout import HeldOutError, held_out_error, holdout_folds
from .leftover import MaterialLeftover, material_leftover
from .residuals import ResidualAnalysis, analyse_residuals, estimate_force_noise, material_effect_names
from .templates import template_gains


@dataclasses.dataclass(frozen=True)
class MaterialDecision:
    """The verdict on one candidate fit of :func:`diagnose_material`.

    Attributes:
        name: the candidate effect; round: the round it was fitted in (1, 2, …);
        on_top_of: the effects already in the model it was added to.
        params, std: its reported parameters and their standard deviations (SI, fields of
            :class:`jaxchain.params.EffectParams`; ``maxwell2`` also ``maxwell2_tau_s``).
        evidence: a sentence with the numbers and the verdict.
        criterion_gain: the held-out RMSE drop in per cent, 100·(1 − after/before) (the criterion:
            :class:`fitting.select.HeldOutRule`, :mod:`fitting.material.holdout`).
        rmse_before_N, rmse_after_N: RMSE of the model without and with it, fitted to all tests;
            rmse_drop: 1 − after/before.
        heldout_rmse_before_N, heldout_rmse_after_N: the same models' held-out RMSE (refitted without
            each fold of tests, evaluated on it); heldout_drop: 1 − after/before.
        heldout_tests_better, heldout_tests: how many tests' held-out RMSE falls, of how many.
        bic_gain: BIC(without) − BIC(with) over all samples, white-noise n (for information only: it
            assumes independent samples, which the residual is not).
        signature_score: the binned score (:func:`fitting.material.residuals.signature_scores`);
        template_gain: the ranking's score (:func:`fitting.material.templates.template_gains`).
        accepted: added to the model.
    """

    name: str
    round: int
    on_top_of: tuple[str, ...]
    params: dict[str, float]
    std: dict[str, float]
    evidence: str
    criterion_gain: float
    rmse_before_N: float
    rmse_after_N: float
    rmse_drop: float
    signature_score: float
    template_gain: float
    accepted: bool
    heldout_rmse_before_N: float = math.nan
    heldout_rmse_after_N: float = math.nan
    heldout_drop: float = math.nan
    heldout_tests_better: int = 0
    heldout_tests: int = 0
    bic_gain: float = math.nan


@dataclasses.dataclass(frozen=True)
class MaterialDiagnosis:
    """Result of :func:`diagnose_material`.

    Attributes:
        baseline_rmse_N: RMSE of the base model (p1–p5).
        final_rmse_N: RMSE of the final model (base + accepted effects).
        noise_N: the force noise estimated from the data (:func:`fitting.material.residuals.estimate_force_noise`).
        params: final Zener_M parameters (SI).
        effect_params: final effect parameters (SI; fields of effects not enabled keep their defaults).
        effects: the enabled effects, in the order they were added.
        decisions: one :class:`MaterialDecision` per candidate fit, in the order they were made.
        before, after: residual analyses of the base and the final model.
        base_params: the base model's p1–p5 (SI): the base fit, refined by the candidates' solver.
        bic_base, bic_final: BIC of the base and final model.
        problem: the fitted problem (tests, drive displacements).
        times_s: wall time of each phase ("base_fit", "base_refinement", "analysis", "ranking:<round>",
            "fit:<effects>", "total"), compilation included.
        resumed: the state-file entries reused instead of computed: "base_fit" (p1–p5 of
            :func:`fitting.fit_hysteresis`), "base" (its refinement), "<effects>" (candidate fits).
        std: standard deviations of the final model's parameters, SI, {field: std} (fields of
            ZenerParams and EffectParams, ``maxwell2_tau_s``): cluster-robust over the crosshead ramps.
    """

    baseline_rmse_N: float
    final_rmse_N: float
    noise_N: float
    params: ZenerParams
    effect_params: EffectParams
    effects: tuple[str, ...]
    decisions: tuple[MaterialDecision, ...]
    before: ResidualAnalysis
    after: ResidualAnalysis
    base_params: ZenerParams
    bic_base: float
    bic_final: float
    problem: HysteresisProblem
    times_s: dict[str, float]
    resumed: tuple[str, ...] = ()
    std: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def leftover(self) -> MaterialLeftover:
        """The final model's residual beyond the noise and its signature (rate, level, cycle, branch,
        drift; :func:`fitting.material.leftover.material_leftover`)."""
        return material_leftover(self.after)

    def paper_units(self) -> dict[str, dict[str, float | str]]:
        """Final p1–p5 and effect parameters in the paper's units (N/mm, N·s/mm, 1/mm, s/mm, N/mm²), each
        {"value", "unit", "std"} (std NaN where not known)."""
        values = {f: float(getattr(self.params, f)) for f in _SI_FIELDS}
        for v in effect_values(self.effects, self.effect_params).values():
            values.update(v)
        names = [(n, u, f, 1e3) for n, u, f in zip(PARAMETERS, PAPER_UNITS, _SI_FIELDS)]
        if "maxwell2" in self.effects:
            names += [("k3", "N/mm", "maxwell2_k_N_per_m", 1e3), ("d3", "N·s/mm", "maxwell2_d_Ns_per_m", 1e3),
                      ("tau3", "s", "maxwell2_tau_s", 1.0)]
        if "stiffening" in self.effects:
            names.append(("p6", "N/mm²", "stiffening_p6_N_per_m2", 1e6))
        return {n: {"value": values[f] / scale, "unit": u, "std": self.std.get(f, math.nan) / scale}
                for n, u, f, scale in names}

    def to_json_dict(self) -> dict:
        """A JSON-ready summary (numbers, decisions, per-test RMSE before and after)."""
        return {
            "baseline_rmse_N": self.baseline_rmse_N, "final_rmse_N": self.final_rmse_N, "noise_N": self.noise_N,
            "effects": list(self.effects), "params_paper_units": self.paper_units(),
            "effect_params": effect_values(self.effects, self.effect_params),
            "bic_base": self.bic_base, "bic_final": self.bic_final,
            "decisions": [dataclasses.asdict(d) for d in self.decisions],
            "per_test_rmse_before_N": dict(zip(self.before.per_test.test_id, self.before.per_test.rmse_N)),
            "per_test_rmse_after_N": dict(zip(self.after.per_test.test_id, self.after.per_test.rmse_N)),
            "structure_before": self.before.structure_score, "structure_after": self.after.structure_score,
            "leftover": self.leftover.to_json_dict(),
            "times_s": self.times_s,
        }

    def summary(self) -> str:
        """Plain text: RMSE before/after, the decisions, the final parameters."""
        lines = [(f"RMSE {self.baseline_rmse_N:.3f} N (base) -> {self.final_rmse_N:.3f} N "
                  f"(effects: {', '.join(self.effects) or 'none'}); noise {self.noise_N:.3f} N")]
        lines += [f"  [{'accepted' if d.accepted else 'rejected'}] {d.evidence}" for d in self.decisions]
        lines.append("  " + ", ".join(f"{k} = {v['value']:.5g} {v['unit']}" for k, v in self.paper_units().items()))
        lines.append("  " + self.leftover.summary())
        return "\n".join(lines)

    def figure(self) -> Figure:
        """The residual over time per test, before (base model, grey) and after (final model).
        A new Agg figure, not shown (:func:`fitting.material.figures.diagnosis_figure`)."""
        from .figures import diagnosis_figure

        return diagnosis_figure(self)

    def analysis_figure(self, which: str = "before") -> Figure:
        """The residual analysis figure (:meth:`ResidualAnalysis.figure`) of ``"before"`` or ``"after"``."""
        if which not in ("before", "after"):
            raise ValueError(f"which must be 'before' or 'after', got {which!r}")
        return getattr(self, which).figure()


def data_digest(data: HysteresisData, smoothing: str) -> str:
    """SHA-256 of the tests (ids, displacements, forces), their sample links and the displacement preparation."""
    h = hashlib.sha256()
    h.update(f"{data.sample_links}|{smoothing}|".encode())
    for t in data.tests:
        h.update(t.test_id.encode())
        h.update(np.ascontiguousarray(t.force_N).tobytes())
        h.update(np.ascontiguousarray(t.displacement_m).tobytes())
    return h.hexdigest()


def _say(progress: bool, message: str) -> None:
    if progress:
        print(f"[material] {message}", file=sys.stderr, flush=True)


@dataclasses.dataclass(frozen=True)
class _Trial:
    """A candidate's fit with what the rule says of it, before the round's best is chosen."""

    fit: EffectFit
    name: str
    gain: float
    bic_gain: float
    held: HeldOutError
    reasons: tuple[str, ...]
    on_top: str
    param_text: str


def diagnose_material(
    data: HysteresisData | str | Path,
    base_fit: HysteresisFit | None = None,
    *,
    progress: bool = True,
    state_file: str | Path | None = None,
    restart: bool = False,
    candidates=None,
    top: int = 2,
    base_starts: int = 16,
    lm_steps: int = 20,
    smoothing: str = "ramps",
    rule: HeldOutRule = MATERIAL_HOLDOUT_RULE,
) -> MaterialDiagnosis:
    """Find the material effects a hysteresis dataset shows beyond the base Zener_M model.

    Fit the base model (or take ``base_fit``), analyse its residual, rank the
    candidates by their templates, fit the ``top`` of them with p1–p5, judge each on
    held-out tests (:mod:`fitting.material.holdout`: the model with and without it refitted
    without each fold of tests and evaluated on it), accept the one with the largest held-out
    RMSE drop among those ``rule`` accepts (:class:`fitting.select.HeldOutRule`: −2 % and better
    on most tests, and −2 % in the fit to all tests), and repeat from the improved model with the
    remaining candidates.

    Args:
        data: the tests, or a dataset folder.
        base_fit: a finished base fit of the same data (its parameters and
            displacement preparation are used); default: :func:`fitting.fit_hysteresis`
            with ``base_starts`` starts.
        progress: report each phase on stderr.
        state_file: a :class:`jaxchain.resume.ResumeState` file that records the base fit and
            every candidate fit as it finishes; a rerun with the same file, data and settings
            skips what is recorded.  A state of other data or settings is refused
            (:class:`jaxchain.resume.StaleStateError`, naming what differs) unless ``restart``.
        restart: discard a saved state.
        candidates: the effects to consider (default: every material effect of the registry).
        top: how many of the ranked candidates are fitted per round.
        base_starts: starts of the base fit when ``base_fit`` is not given.
        lm_steps: Levenberg–Marquardt iterations of each candidate fit.
        smoothing: the displacement preparation when ``base_fit`` is not given.
        rule: the selection rule.

    Returns:
        The diagnosis: RMSE before and after, noise, final parameters, enabled
        effects, one decision per candidate fit, the residual analyses.
    """
    t_total = time.perf_counter()
    if not isinstance(data, HysteresisData):
        data = load_hysteresis(data)
    candidates = _order(material_effect_names() if candidates is None else candidates)
    if base_fit is not None:
        smoothing = base_fit.problem.smoothing
    fingerprint = dataclasses.replace(
        Fingerprint.of("diagnose-material", options={"candidates": list(candidates), "top": top,
                                                    "base_starts": base_starts, "lm_steps": lm_steps,
                                                    "rule": dataclasses.asdict(rule)}),
        files={"hysteresis tests": data_digest(data, smoothing)})
    state = ResumeState(state_file, fingerprint, restart=restart)
    resumed: list[str] = []
    if state.resumed:
        _say(progress, f"resuming from {state_file}: saved {', '.join(state) or 'nothing'}")

    times: dict[str, float] = {}
    tic = time.perf_counter()
    if base_fit is not None:
        problem, base = base_fit.problem, base_fit.params
        if "base" in state and not np.allclose(state["base"], [float(getattr(base, f)) for f in _SI_FIELDS],
                                               rtol=1e-12, atol=0.0):
            raise StaleStateError(f"{state_file} was made with another base fit; rerun with --restart or use "
                                  "another state file")
    elif "base" in state:
        problem = HysteresisProblem.build(data, smoothing)
        base = ZenerParams(*state["base"])
        resumed.append("base_fit")
    else:
        _say(progress, f"base fit: p1–p5, {base_starts} starts …")
        fit = fit_hysteresis(data, starts=base_starts, smoothing=smoothing)
        problem, base = fit.problem, fit.params
    if "base" not in state:
        state["base"] = [float(getattr(base, f)) for f in _SI_FIELDS]
    times["base_fit"] = time.perf_counter() - tic

    arrays = _arrays(problem)
    n = arrays.n_samples
    noise = estimate_force_noise(data)
    scales = _scales(base, arrays)

    def fitted(key: str, starts: np.ndarray, effects: tuple[str, ...], on=arrays) -> EffectFit:
        """The fit of ``effects`` from ``starts`` (to the tests ``on`` keeps), or the one saved under ``key``."""
        if f"fit:{key}" in state:
            resumed.append(key)
            return EffectFit.from_json_dict(state[f"fit:{key}"], scales)
        out = fit_with_effects(problem, effects, starts, scales, lm_steps=lm_steps, arrays=on)
        state[f"fit:{key}"] = out.to_json_dict()
        return out

    folds = holdout_folds(problem)

    def held_out(key: str, effects: tuple[str, ...], starts_of) -> HeldOutError:
        """The held-out error of ``effects``, refitted without each fold from ``starts_of(fold)``."""
        tic = time.perf_counter()
        out = held_out_error(problem, arrays, folds,
                             lambda k, on: fitted(f"{key}|without fold {k}", starts_of(k), effects, on))
        times[f"held-out:{key}"] = time.perf_counter() - tic
        return out

    # the base model, refined by the same solver as the candidates, so that no candidate is credited
    # with what more iterations of the base fit would have given
    current = fitted("base", np.repeat(_theta_of(base, EffectParams(), scales)[None, :], FIT_STARTS, axis=0), ())
    times["base_refinement"] = current.fit_time_s
    tic = time.perf_counter()
    before = analyse_residuals(problem, model_residual(problem, current.params, arrays=arrays), noise=noise,
                               label="base model")
    times["analysis"] = time.perf_counter() - tic
    _say(progress, before.summary())

    bic_base = current_bic = bic(current.rss_N2, n, 5)
    base_model, analysis = current, before
    # the current model's held-out error: the base model refitted without each fold from its full fit
    current_held = held_out("base", (), lambda k: np.repeat(current.theta[None, :], FIT_STARTS, axis=0))
    _say(progress, f"held-out folds {folds.tolist()}: base model held-out RMSE {current_held.rmse_N:.4f} N")
    added: list[str] = []
    decisions: list[MaterialDecision] = []
    round_no = 0
    while remaining := [c for c in candidates if c not in added]:
        round_no += 1
        tic = time.perf_counter()
        gains = template_gains(problem, current, scales, noise[0], remaining, arrays)
        times[f"ranking:{round_no}"] = time.perf_counter() - tic
        ranking = sorted(remaining, key=lambda c: -gains[c]["gain"])[: max(top, 1)]
        _say(progress, f"round {round_no}: candidates by template gain (binned signature score) " +
             ", ".join(f"{c} {gains[c]['gain']:.3f} ({analysis.scores[c]:.3f})" for c in ranking))
        trials = []
        on_top = " + ".join(("base",) + tuple(added))
        for cand in ranking:
            effects = _order(set(added) | {cand})
            key = "+".join(effects)
            fit_ = fitted(key, _starts(current.theta, cand, scales), effects)
            times[f"fit:{key}"] = fit_.fit_time_s
            # the same procedure without each fold: the candidate added to the current model's refit
            held = held_out(key, effects, lambda k, c=cand, h=current_held: _starts(h.fits[k].theta, c, scales))
            _say(progress, f"  {key}: RMSE {fit_.rmse_N:.4f} N, held-out {held.rmse_N:.4f} N "
                           f"(without it {current_held.rmse_N:.4f} N)")
            reasons = rule.reasons(current_held.rmse_N, held.rmse_N, current_held.per_test_rmse_N,
                                   held.per_test_rmse_N, current.rmse_N, fit_.rmse_N)
            if cand == "stiffening" and fit_.effect_params.stiffening_p6_N_per_m2 <= 0:
                reasons.append("p6 ≤ 0 (softening, not the catalog's stiffening)")
            param_text = ", ".join(f"{k} = {v:.4g}" for k, v in fit_.effect_values()[cand].items())
            gain = 100.0 * (1.0 - held.rmse_N / current_held.rmse_N)
            trials.append(_Trial(fit_, cand, gain, current_bic - bic(fit_.rss_N2, n, fit_.n_params), held,
                                 tuple(reasons), on_top, param_text))
        best = best_accepted(trials, lambda t: not t.reasons, lambda t: t.gain)
        for t in trials:
            decision = _decision(t, t is best, best, round_no, added, current, current_held, gains, analysis,
                                 noise[0], n)
            decisions.append(decision)
            _say(progress, f"  {'+' if decision.accepted else '-'} {decision.evidence}")
        if best is None:
            break
        current, current_bic, current_held = best.fit, bic(best.fit.rss_N2, n, best.fit.n_params), best.held
        added.append(best.name)
        analysis = analyse_residuals(problem, model_residual(problem, current.params, current.effects,
                                                             current.effect_params, arrays),
                                     noise=noise, label=" + ".join(["base"] + added))
        _say(progress, analysis.summary())

    after = analysis if added else before
    times["total"] = time.perf_counter() - t_total
    return MaterialDiagnosis(
        baseline_rmse_N=before.rmse_N,
        final_rmse_N=after.rmse_N,
        noise_N=noise[0],
        params=current.params,
        effect_params=current.effect_params,
        effects=tuple(added),
        decisions=tuple(decisions),
        before=before,
        after=after,
        base_params=base_model.params,
        bic_base=bic_base,
        bic_final=current_bic,
        problem=problem,
        times_s=times,
        resumed=tuple(resumed),
        std={**current.params_std, **{k: v for e in current.effect_std.values() for k, v in e.items()}},
    )


def _decision(t: _Trial, accepted: bool, best: _Trial | None, round_no: int, added: list[str], current: EffectFit,
              current_held: HeldOutError, gains: dict, analysis: ResidualAnalysis, noise_N: float,
              n: int) -> MaterialDecision:
    """The decision record of a trial, its evidence in words."""
    if accepted:
        verdict = "accepted (held-out RMSE −2 % and better on most held-out tests, fit RMSE −2 %)"
    elif t.reasons:
        verdict = "rejected: " + "; ".join(t.reasons)
    else:
        verdict = f"not added this round: {best.name if best else '?'} lowers the held-out RMSE more"
    drop = 1.0 - t.fit.rmse_N / current.rmse_N
    better = sum(t.held.per_test_rmse_N[k] < v for k, v in current_held.per_test_rmse_N.items())
    template = gains[t.name]["gain"]
    score = analysis.scores[t.name]
    evidence = (f"{t.name} on top of {t.on_top}: RMSE {current.rmse_N:.3f} → {t.fit.rmse_N:.3f} N "
                f"({drop:+.1%} drop; noise {noise_N:.3f} N); held-out RMSE {current_held.rmse_N:.3f} → "
                f"{t.held.rmse_N:.3f} N ({t.gain / 100:+.1%}), better on {better} of "
                f"{len(current_held.per_test_rmse_N)} tests; {t.fit.n_params - current.n_params} more "
                f"parameter(s) (BIC gain {t.bic_gain:.1f} with n = {n}, not a criterion); template gain "
                f"{template:.3f}, binned signature score {score:.3f}; {t.param_text}; {verdict}")
    return MaterialDecision(t.name, round_no, tuple(added), t.fit.effect_values()[t.name],
                            t.fit.effect_std.get(t.name, {}), evidence, float(t.gain), current.rmse_N,
                            t.fit.rmse_N, drop, score, template, accepted, current_held.rmse_N, t.held.rmse_N,
                            t.gain / 100, better, len(current_held.per_test_rmse_N), float(t.bic_gain))

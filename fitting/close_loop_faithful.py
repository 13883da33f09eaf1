"""The close loop's last stage: the reported parameters at the faithful model, not the reduced one's compromise.

Selection runs on the reduced model (it finds the basin and judges candidates). Fitted there, an
effect's amplitude takes up the reduction's error: on rig-example K = 4 fits a drive ripple of 0.00518
to data made with 0.006, and rail B's G comes out −27 %; on a virtual rig an impact coefficient −34 %
(issue 13). So after selection each rail is
refitted on the faithful model (``faithful_segment_links``, the full chain by default) at the step
:func:`fitting.fidelity.converged_step` picks, from the reduced model's values:

* first, on the rail named next, the held fields that place the effects' lines (a drive ripple's order, a
  nuisance's frequency, a pitch pattern's phase) are tuned until the faithful model puts each line where
  the records have it (:mod:`fitting.line_tuning`): read off the residual spectra (or, the phase, held at
  0) they are not precise enough, and the friction fitted with them takes up the difference. A tuned
  phase's std (the runs' scatter) joins ``material_std``: each rail's std holds what it passes on;
* the steady rail with most fitted runs: its μ0, G, H **jointly with the accepted run effects' fitted
  parameters** (the amplitudes they trade off against), one central-difference Jacobian then Broyden
  updates (:func:`fitting.fidelity.fine_gradient_fit`), and, with ``joint_material``, the p1–p5 its
  friction is coupled to, their material fit as the prior (:mod:`fitting.material_coupling`); the
  effects and the material are of the drive and the chain, shared by the rails, so the other rails
  hold them at this rail's fit (and take the joint fit's stds of the material for their conditioning);
* the other steady rails: μ0, G, H alone, the same way;
* stick–slip rails: μ0, G by the coarse grid corrected to the faithful model's band statistics
  (:func:`fitting.fidelity.fine_stick_slip_fit`).

The std of each parameter is that of the fine fit: Gauss–Newton on the misfit with the Welch bins'
correlation (or, where larger, the run-clustered sandwich), the shift a half step would cause and the
step the descent stopped short of (:func:`fitting.fidelity.fit_std`). The reduced-minus-faithful
difference is reported beside it. Each rail's progress is saved in its own
:class:`jaxchain.resume.ResumeState`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxchain.effects import REGISTRY
from jaxchain.model import ChainModel
from jaxchain.params import EffectParams, ZenerParams, field_floats
from jaxchain.resume import Fingerprint, ResumeState

from .close_loop_candidates import RunModel
from .fidelity import FineResult, fine_gradient_fit, fine_stick_slip_fit
from .friction import FRICTION_NAMES, RailRuns, RailSimulator, descend, start_grid
from .line_tuning import TUNED_FIELDS, TUNED_PHASES, tune_lines

COARSE_REFIT_STARTS = 3
"""Points per friction unknown (μ0, G) of the coarse re-descent's start grid (:func:`fitting.friction.start_grid`)."""
COARSE_REFIT_ITERATIONS = 5
"""Levenberg–Marquardt iterations of the coarse re-descent."""


@dataclasses.dataclass(frozen=True)
class FaithfulFit:
    """Result of :func:`faithful_refit`.

    Attributes:
        model: the run model at the faithful fit (friction per rail, effect parameters, the material
            where the lead rail fitted it jointly).
        psd: the faithful model's PSD (B, F) of every run of each rail at it.
        info: JSON-able, per rail: the unknowns, the values with std, the reduced model's values
            and the reduced-minus-faithful difference, the faithful model and step.
    """

    model: RunModel
    psd: dict[str, np.ndarray]
    info: dict

    def to_json(self) -> dict:
        """What the close loop's state keeps (with :meth:`from_json`, the same result)."""
        return {"friction": {r: list(v) for r, v in self.model.friction.items()},
                "effect_params": field_floats(self.model.effect_params),
                "material": field_floats(self.model.material), "effects": sorted(self.model.effects),
                "psd": {r: np.asarray(p).tolist() for r, p in self.psd.items()}, "info": self.info}

    @classmethod
    def from_json(cls, doc: dict, current: RunModel) -> FaithfulFit:
        """The fit saved by :meth:`to_json`, on the run model ``current`` it started from."""
        model = dataclasses.replace(current, friction={r: (v[0], v[1], v[2]) for r, v in doc["friction"].items()},
                                    effect_params=EffectParams(**doc["effect_params"]),
                                    material=ZenerParams(**doc.get("material", field_floats(current.material))),
                                    effects=frozenset(doc.get("effects", current.effects)))
        return cls(model, {r: np.asarray(p) for r, p in doc["psd"].items()}, doc["info"])


def fitted_effect_names(decisions: list[dict]) -> tuple[str, ...]:
    """The fitted parameters (EffectParams fields) of the run effects the decisions accepted; those read
    off a line (ratio, cavities) stay held: a gradient does not move a line's frequency (on a virtual rig
    a ratio 0.11 % off stayed there in 3 iterations, 15.731 → 15.733 against 15.748); the ratio is tuned
    to the records' line instead (:func:`fitting.line_tuning.tune_lines`)."""
    return tuple(f for d in decisions if d["accepted"] for f in REGISTRY[d["name"]].fitted)


def effect_rail(data: dict[str, RailRuns], steady: list[str], fit_speed_from_m_s: float) -> str | None:
    """The steady rail with most runs the gradient fit uses (:meth:`fitting.friction.RailRuns.gradient_fit_runs`):
    it fits the shared effect parameters."""
    fast = {r: len(data[r].gradient_fit_runs(fit_speed_from_m_s).runs) for r in steady}
    return max(fast, key=lambda r: (fast[r], len(data[r].runs))) if fast else None


def faithful_refit(coarse: ChainModel, fine: ChainModel, data: dict[str, RailRuns], steady: list[str],
                   current: RunModel, effect_names: tuple[str, ...], *, iterations: int, fit_speed_from_m_s: float,
                   state_dir: Path | None, fingerprint: dict, restart: bool, progress: bool, coarse_refit: bool = False,
                   material_std: dict[str, float] | None = None, joint_material: bool = False,
                   log=print) -> FaithfulFit:
    """Refit every rail on the faithful model ``fine`` from ``current`` (the reduced model's fit).

    Args:
        effect_names: the effect parameters fitted with the friction of :func:`effect_rail` (held elsewhere).
        iterations: Broyden iterations after the first Jacobian.
        state_dir: where each rail's progress is saved (``.close_loop_faithful_<rail>_state.json``).
        fingerprint: the close loop's options, part of each state's fingerprint.
        coarse_refit: on a steady rail, first descend again on the reduced model, from a start grid around
            its values, with the accepted effects in and ``data`` as given (the fixed lines out): the
            friction of phase 2 was fitted before either was known (on rig-twofold μ0 +28 %, G −80 %,
            too far for a few faithful iterations). The faithful model then starts from the better
            (by its own cost) of that and the reduced model's values.
        material_std: the material fit's stds (SI); a steady rail's std then includes what they pass
            on to its parameters (:func:`fitting.material_coupling.material_conditioning`).
        joint_material: on the lead rail (:func:`effect_rail`), also fit the p1–p5 its friction is coupled
            to, ``material_std`` and the current material as their prior; the rails after it hold the
            material at that fit, conditioned on its joint stds.
    """
    lead = effect_rail(data, steady, fit_speed_from_m_s)
    order = ([lead] if lead else []) + [r for r in sorted(data) if r != lead]
    model, psd, info = current, {}, {}
    tuned: list[dict] = []
    if lead and model.effects & (TUNED_FIELDS.keys() | TUNED_PHASES.keys()):  # the friction trades off against them
        state = ResumeState(None if state_dir is None else Path(state_dir) / ".close_loop_faithful_lines_state.json",
                            Fingerprint.of("close-loop line tuning", options=fingerprint | {
                                "rail": lead, "effects": sorted(model.effects), "friction": model.friction[lead],
                                "effect_params": field_floats(model.effect_params),
                                "material": field_floats(model.material), "fine_segments": fine.segments}),
                            restart=restart)
        if "lines" not in state:
            state["lines"] = tune_lines(fine, data[lead].gradient_fit_runs(fit_speed_from_m_s), model, log=log)[1]
        tuned = state["lines"]
        model = _with_fields(model, {t["field"]: t["tuned"] for t in tuned})
        phase_std = {t["field"]: t["std_rad"] for t in tuned if t.get("std_rad")}
        if phase_std:  # a tuned phase is held in the fits: its uncertainty conditions them, as the material's
            material_std = dict(material_std or {}) | phase_std
    for rail in order:
        names = FRICTION_NAMES + (effect_names if rail == lead else ())
        theta_c = np.array(list(model.friction[rail]) + [getattr(model.effect_params, n) for n in names[3:]], float)
        state = ResumeState(None if state_dir is None else Path(state_dir) / f".close_loop_faithful_{rail}_state.json",
                            Fingerprint.of("close-loop faithful", options=fingerprint | {
                                "rail": rail, "names": list(names), "start": theta_c.tolist(),
                                "effects": sorted(model.effects), "effect_params": field_floats(model.effect_params),
                                "fine_segments": fine.segments, "iterations": iterations,
                                "coarse_refit": coarse_refit, "material_std": material_std,
                                "material": field_floats(model.material),
                                "joint_material": joint_material and rail == lead}), restart=restart)
        spec = model.spec(rail, names)
        theta_range = np.stack([theta_c * 1.6, theta_c * 0.5])
        d = data[rail]
        kind = "steady" if rail in steady else "stick–slip"
        log(f"phase 5: faithful fit, rail {rail} ({kind}) — {', '.join(names)} on K={fine.segment_links} "
            f"from the K={coarse.segment_links} values")
        done = state.get("result")  # a rail finished before an interruption
        if done is None:
            res, runs = _fit_rail(coarse, fine, d, spec, theta_c, theta_range, rail in steady, iterations,
                                  fit_speed_from_m_s, state, progress, coarse_refit, material_std,
                                  joint_material and rail == lead)
            done = {"theta": res.theta.tolist(), "psd": np.asarray(res.psd).tolist(),
                    "info": _rail_info(rail, names, theta_c, res, kind, runs)}
            state["result"] = done
            if not done["info"]["moved"]:
                log(f"phase 5: rail {rail}: the faithful fit took no step from the K={coarse.segment_links} values "
                    f"(its Jacobian or grid found no descent); they are reported, and its std is not a real one")
        model = _with(model, rail, names, np.asarray(done["theta"]))
        joint = done["info"].get("joint_material", {}).get("values")
        if joint:  # the material fitted with this rail's friction: the later rails hold it
            model = _with_fields(model, {f: v["joint"] for f, v in joint.items()})
            material_std = dict(material_std or {}) | {f: v["joint_std"] for f, v in joint.items()}
        psd[rail] = np.asarray(done["psd"])
        info[rail] = done["info"] | ({"tuned_lines": tuned} if rail == lead and tuned else {})
    return FaithfulFit(model, psd, info)


def _fit_rail(coarse, fine, d: RailRuns, spec, theta_c, theta_range, steady: bool, iterations: int,
              fit_speed_from_m_s: float, state: ResumeState, progress: bool,
              coarse_refit: bool, material_std: dict[str, float] | None,
              joint_material: bool) -> tuple[FineResult, list[str]]:
    """One rail's fine fit (gradient on a steady rail, the corrected grid on a stick–slip one) and its runs."""
    if steady:
        fit_data = d.gradient_fit_runs(fit_speed_from_m_s)
        candidates = theta_c[None]
        if coarse_refit:
            n = len(FRICTION_NAMES)  # the spec's unknowns: the friction first, then the effect parameters
            grid = start_grid(theta_c[:n], COARSE_REFIT_STARTS)
            starts = np.concatenate([theta_c[None], np.hstack([grid, np.tile(theta_c[n:], (len(grid), 1))])])
            theta_range = np.concatenate([theta_range, starts * 1.6, starts * 0.5])
        coarse_sim = RailSimulator(coarse, fit_data, spec, theta_range)
        if coarse_refit:
            again = descend(coarse_sim, starts, iterations=COARSE_REFIT_ITERATIONS, state=state, key="coarse_refit",
                            progress=progress,
                            label=f"refit rail {d.rail} · coarse K={coarse.segment_links} with the effects")
            candidates = np.stack([again.theta, theta_c])
        res = fine_gradient_fit(coarse_sim, fine, d, fit_data, candidates,
                                theta_range, prior=None, prior_weight=0.0, iterations=iterations, compare=False,
                                state=state, progress=progress, material_std=material_std,
                                joint_material=joint_material)
        return res, [r.run_id for r in fit_data.runs]
    res = fine_stick_slip_fit(RailSimulator(coarse, d, spec, theta_range), fine, d, theta_c, np.zeros(3), theta_range,
                              points=5, rounds=2, compare=False, state=state, progress=progress)
    return res, [r.run_id for r in d.runs]


def _with(m: RunModel, rail: str, names: tuple[str, ...], theta: np.ndarray) -> RunModel:
    """The run model with ``names`` of ``rail`` set to ``theta`` (friction first, then effect fields)."""
    mu0, G, H = (float(x) for x in theta[:3])
    m = dataclasses.replace(m, friction=dict(m.friction) | {rail: (mu0, G, H)})
    return _with_fields(m, {n: float(x) for n, x in zip(names[3:], theta[3:])})


def _with_fields(m: RunModel, values: dict[str, float]) -> RunModel:
    """The run model with ``values`` set: Zener_M's fields in its material, the others (effect
    parameters, a material effect's such as maxwell2's k and d among them) in its effect parameters."""
    zener = {f.name for f in dataclasses.fields(m.material)}
    return dataclasses.replace(
        m, material=dataclasses.replace(m.material, **{f: v for f, v in values.items() if f in zener}),
        effect_params=dataclasses.replace(m.effect_params, **{f: v for f, v in values.items() if f not in zener}))


def _rail_info(rail: str, names, theta_c: np.ndarray, res: FineResult, kind: str, runs: list[str]) -> dict:
    """The report's record of one rail's faithful fit."""
    value = lambda x: {n: float(v) for n, v in zip(names, x)}  # noqa: E731
    # a descent that took no step: its Jacobian or grid found no descent from the reduced model's values
    return {"rail": rail, "kind": kind, "moved": bool(np.any(res.theta != theta_c)),
            "fitted_runs": runs, "unknowns": list(names), "faithful": value(res.theta),
            "std": value(res.std), "pm_2sigma": value(2 * res.std), "reduced": value(theta_c),
            "reduced_minus_faithful": value(theta_c - res.theta), "model": res.info["reporting_model"],
            "dt_s": res.info["reporting_dt_s"], "step": res.info["step"], "stage_s": res.info.get("stage_s", {}),
            "iterations": res.info.get("fine_iterations"), "widened_secants": res.info.get("fine_widened")} | (
                {"joint_material": res.info["joint_material"]} if "joint_material" in res.info else {})

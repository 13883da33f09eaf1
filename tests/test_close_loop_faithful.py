"""The close loop's faithful refit carries the material the lead rail fitted jointly to the other rails.

The fits themselves are tested elsewhere (the joint descent on a virtual rig in test_friction_ladder.py);
here each rail's fit is replaced by a recorder, so what is checked is the hand-over: which rail fits
the material, what the rails after it hold and are conditioned on, and that the saved result gives
the same model back.
"""

from __future__ import annotations

import types

import numpy as np

from fitting import close_loop_faithful
from fitting.close_loop_candidates import RunModel
from fitting.close_loop_faithful import FaithfulFit, faithful_refit
from fitting.fidelity import FineResult
from jaxchain import load_params
from jaxchain.params import EffectParams

P1 = "p1_N_per_m"
K3 = "maxwell2_k_N_per_m"  # a material effect's field: fitted jointly too, held in EffectParams


def _rail(n_fast: int):
    """A stand-in for RailRuns with ``n_fast`` runs in the gradient fit (all the faithful refit reads of it)."""
    runs = [types.SimpleNamespace(run_id=f"r{i}") for i in range(n_fast)]
    return types.SimpleNamespace(runs=runs, gradient_fit_runs=lambda _v: types.SimpleNamespace(runs=runs))


def test_the_lead_rails_joint_material_is_held_by_the_next_rail_and_saved(monkeypatch, tmp_path):
    pset = load_params(None)
    current = RunModel(pset.material, pset.drive, {"A": (0.18, 0.25, 2e-4), "B": (0.26, -0.2, 1e-4)},
                       frozenset(), EffectParams())
    hysteresis_p1 = pset.material.p1_N_per_m
    joint_p1, joint_std = 1.01 * hysteresis_p1, 0.002 * hysteresis_p1
    material_std = {P1: 0.004 * hysteresis_p1, "p3_Ns_per_m": 0.01 * pset.material.p3_Ns_per_m, K3: 5e3}
    joint_k3 = 5.1e5
    calls = []

    def fake_fit(coarse, fine, d, spec, theta_c, theta_range, steady, iterations, fit_speed, state, progress,
                 coarse_refit, mstd, joint):
        calls.append({"rail": d.rail, "material": spec.material, "material_std": dict(mstd), "joint": joint,
                      "k3": spec.effect_params.maxwell2_k_N_per_m})
        info = {"reporting_model": "K=1", "reporting_dt_s": 5e-5, "step": {}, "fine_iterations": 1}
        material = {}
        if joint:  # the lead rail: p1 fitted with its friction
            material = {P1: joint_p1, K3: joint_k3}
            info["joint_material"] = {"fields": [P1, K3], "values": {
                P1: {"hysteresis": hysteresis_p1, "joint": joint_p1, "std": material_std[P1], "joint_std": joint_std},
                K3: {"hysteresis": 5e5, "joint": joint_k3, "std": material_std[K3], "joint_std": 1e3}}}
        res = FineResult(theta_c * 1.01, 0.01 * theta_c, np.zeros((1, 4)), info, None, material)
        return res, [r.run_id for r in d.runs]

    monkeypatch.setattr(close_loop_faithful, "_fit_rail", fake_fit)
    data = {"A": _rail(3), "B": _rail(5)}  # B has more fast runs: it leads
    for r, d in data.items():
        d.rail = r
    model = types.SimpleNamespace(segments=90, segment_links=6)
    fit = faithful_refit(model, model, data, ["A", "B"], current, (), iterations=1, fit_speed_from_m_s=0.15,
                         state_dir=tmp_path, fingerprint={}, restart=False, progress=False,
                         material_std=material_std, joint_material=True, log=lambda _m: None)
    lead, other = calls
    assert (lead["rail"], lead["joint"], other["rail"], other["joint"]) == ("B", True, "A", False)
    assert lead["material"].p1_N_per_m == hysteresis_p1
    # the rail after the lead holds its fit, conditioned on the joint std of what it fitted and the others as given
    assert other["material"].p1_N_per_m == joint_p1 and other["k3"] == joint_k3
    assert other["material_std"] == {P1: joint_std, "p3_Ns_per_m": material_std["p3_Ns_per_m"], K3: 1e3}
    assert fit.model.material.p1_N_per_m == joint_p1 and fit.model.effect_params.maxwell2_k_N_per_m == joint_k3
    assert fit.info["B"]["joint_material"]["values"][P1]["joint"] == joint_p1
    again = FaithfulFit.from_json(fit.to_json(), current)
    assert again.model == fit.model
    # resumed: both rails' results come from their saved states, no fit runs again
    calls.clear()
    resumed = faithful_refit(model, model, data, ["A", "B"], current, (), iterations=1, fit_speed_from_m_s=0.15,
                             state_dir=tmp_path, fingerprint={}, restart=False, progress=False,
                             material_std=material_std, joint_material=True, log=lambda _m: None)
    assert not calls and resumed.model == fit.model


def test_without_joint_material_every_rail_holds_the_material(monkeypatch, tmp_path):
    pset = load_params(None)
    current = RunModel(pset.material, pset.drive, {"A": (0.18, 0.25, 2e-4)}, frozenset(), EffectParams())
    seen = []

    def fake_fit(*args):
        seen.append(args[-1])
        info = {"reporting_model": "K=1", "reporting_dt_s": 5e-5, "step": {}}
        return FineResult(args[4], 0.01 * args[4], np.zeros((1, 4)), info, None), []

    monkeypatch.setattr(close_loop_faithful, "_fit_rail", fake_fit)
    data = {"A": _rail(3)}
    data["A"].rail = "A"
    model = types.SimpleNamespace(segments=90, segment_links=6)
    fit = faithful_refit(model, model, data, ["A"], current, (), iterations=1, fit_speed_from_m_s=0.15,
                         state_dir=None, fingerprint={}, restart=False, progress=False,
                         material_std={P1: 1.0}, joint_material=False, log=lambda _m: None)
    assert seen == [False] and fit.model.material == pset.material


def test_a_tuned_phases_std_conditions_every_rails_fit(monkeypatch, tmp_path):
    """The pitch pattern's phase is tuned on the lead rail and held in every fit: each rail's fit gets its
    std beside the material's (with none of the material's, alone), so its std holds what the phase passes on."""
    pset = load_params(None)
    current = RunModel(pset.material, pset.drive, {"A": (0.18, 0.25, 2e-4), "B": (0.19, 0.2, 2e-4)},
                       frozenset({"pitch_pattern"}), EffectParams(pitch_deviation_m=4e-5, pitch_cavities=3.0))
    record = {"effect": "pitch_pattern", "field": "pitch_phase_rad", "start": 0.0, "tuned": 2.4, "std_rad": 0.07,
              "runs": ["r0", "r1"], "read_off": 0.0}
    monkeypatch.setattr(close_loop_faithful, "tune_lines", lambda fine, d, m, log: (m, [record]))
    seen = []

    def fake_fit(coarse, fine, d, spec, theta_c, *rest):
        seen.append((d.rail, rest[-2], spec.effect_params.pitch_phase_rad))
        info = {"reporting_model": "K=1", "reporting_dt_s": 5e-5, "step": {}}
        return FineResult(theta_c, 0.01 * theta_c, np.zeros((1, 4)), info, None), []

    monkeypatch.setattr(close_loop_faithful, "_fit_rail", fake_fit)
    data = {"A": _rail(3), "B": _rail(2)}
    for r, d in data.items():
        d.rail = r
    model = types.SimpleNamespace(segments=90, segment_links=6)
    for material_std, expected in (({P1: 1.0}, {P1: 1.0, "pitch_phase_rad": 0.07}), (None, {"pitch_phase_rad": 0.07})):
        seen.clear()
        fit = faithful_refit(model, model, data, ["A", "B"], current, (), iterations=1, fit_speed_from_m_s=0.15,
                             state_dir=None, fingerprint={}, restart=False, progress=False,
                             material_std=material_std, joint_material=False, log=lambda _m: None)
        assert seen == [("A", expected, 2.4), ("B", expected, 2.4)]
        assert fit.model.effect_params.pitch_phase_rad == 2.4

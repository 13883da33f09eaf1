"""Loop closing on virtual-rig data with an undeclared effect in it (reduced model, short records).

Each dataset is made by the project's simulator with one catalog effect (or
none, or one outside the catalog) switched on and sensor noise added; nothing
in the files says what is in it. The noise-floor error is the spectral error
the true model itself makes against the noisy records.
"""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from fitting.close_loop import CloseLoopConfig, close_loop
from fitting.close_loop_report import write_report
from fitting.friction import ModelSpec, RailSimulator, friction_csv_start, prepare_rail
from fitting.virtual_rig import run_id, write_virtual_dataset, write_virtual_hysteresis
from jaxchain import build_model, load_dataset, load_params
from jaxchain.effects import EFFECT_FIELDS
from jaxchain.params import EffectParams, ZenerParams
from jaxchain.rig import Run

K = 10
RUN_IN_S = 5.0
CFG = CloseLoopConfig(segment_links=K, run_in_s=RUN_IN_S, fit_friction=False, effect_iterations=3)
FAST = [(0.15, 50.0, 12), (0.22, 10.0, 12), (0.30, 50.0, 12), (0.22, 50.0, 8)]
SLOW = [(0.02, 10.0, 12), (0.04, 10.0, 12), (0.06, 50.0, 12), (0.08, 50.0, 12)]

CASES = {
    "drive_ripple": ({"drive_ripple"}, EffectParams(ripple_amplitude=0.01, ripple_ratio=17.25), FAST),
    "pitch_pattern": ({"pitch_pattern"}, EffectParams(pitch_deviation_m=5e-4, pitch_cavities=3.0), FAST),
    "meshing_impact": ({"meshing_impact"}, EffectParams(impact_N_s_per_m_s=20.0), FAST),
    "stribeck": ({"stribeck"}, EffectParams(stribeck_dmu=0.08, stribeck_v_s_m_s=0.035), SLOW),
}
FITTED = {"drive_ripple": ("ripple_amplitude", "ripple_ratio"), "pitch_pattern": ("pitch_deviation_m",),
          "meshing_impact": ("impact_N_s_per_m_s",), "stribeck": ("stribeck_dmu", "stribeck_v_s_m_s")}


_MADE: dict = {}


def _dataset(tmp_path_factory, name, effects, fx, runs):
    """The virtual dataset of a case, made once per test session."""
    if name not in _MADE:
        runs = [Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in runs]
        path = write_virtual_dataset(tmp_path_factory.mktemp(name) / "ds", load_params(), runs, duration_s=14.0,
                                     segment_links=K, seed=7, effects=frozenset(effects), effect_params=fx)
        _MADE[name] = load_dataset(path)
    return _MADE[name]


def _noise_floor_error(ds, effects, fx) -> float:
    """Weighted RMS dB error of the true model (with its effects) against the noisy records."""
    data = prepare_rail(ds, "A", RUN_IN_S, CFG.band)
    pset = load_params()
    spec = ModelSpec(pset.material, pset.drive, tuple(friction_csv_start(ds, "A")), frozenset(effects), fx, ())
    sim = RailSimulator(build_model(ds.rig, K), data, spec, np.zeros((1, 0)))
    e = sim.errors_db(np.asarray(sim.psd(jnp.zeros((1, 0), jnp.float32)))[0])
    return float(np.sqrt(np.mean(e**2)))


def _close_loop(ds, tmp_path):
    """The report of a close loop saving its state in tmp_path (resuming from what is there)."""
    rep = close_loop(ds, build_model(ds.rig, K), load_params(), CFG, state_dir=tmp_path, progress=False,
                     log=lambda m: None)
    js, md = write_report(rep, tmp_path)
    doc = json.loads(js.read_text())
    assert set(doc) >= {"dataset", "baseline", "effects", "unexplained", "final", "fitted"}
    assert md.read_text().startswith("# close-loop report")
    return doc


_REPORTS: dict = {}


@pytest.mark.parametrize("name", sorted(CASES))
def test_names_the_effect_in_the_data(name, tmp_path_factory, tmp_path):
    effects, fx, runs = CASES[name]
    ds = _dataset(tmp_path_factory, name, effects, fx, runs)
    doc = _REPORTS[name] = _close_loop(ds, tmp_path)
    assert [e["name"] for e in doc["effects"]] == [name]
    for key in FITTED[name]:
        assert doc["effects"][0]["params"][key] == pytest.approx(getattr(fx, key), rel=0.25), key
    assert doc["final"]["spectral_error_db"] <= 1.2 * _noise_floor_error(ds, effects, fx)
    assert doc["final"]["spectral_error_db"] < doc["baseline"]["spectral_error_db"]


def test_control_dataset_gets_no_effect(tmp_path_factory, tmp_path):
    doc = _close_loop(_dataset(tmp_path_factory, "control", set(), EffectParams(), FAST), tmp_path)
    assert doc["effects"] == []
    assert doc["final"]["spectral_error_db"] == pytest.approx(doc["baseline"]["spectral_error_db"])


def test_fixed_frequency_line_is_reported_unexplained(tmp_path_factory, tmp_path):
    fx = EffectParams(fixed_ripple_amplitude=0.01, fixed_ripple_hz=23.0)
    doc = _close_loop(_dataset(tmp_path_factory, "fixed", {"fixed_ripple"}, fx, FAST), tmp_path)
    assert doc["effects"] == []
    line = doc["unexplained"][0]
    assert line["frequency_hz"] == pytest.approx(23.0, abs=0.25)
    assert line["order_locked"] is False


def test_two_effects_are_found_one_after_another(tmp_path_factory, tmp_path):
    fx = EffectParams(ripple_amplitude=0.01, ripple_ratio=17.25, pitch_deviation_m=5e-4, pitch_cavities=3.0)
    doc = _close_loop(_dataset(tmp_path_factory, "two", {"drive_ripple", "pitch_pattern"}, fx, FAST), tmp_path)
    assert {e["name"] for e in doc["effects"]} == {"drive_ripple", "pitch_pattern"}


MATERIAL_CASES = {
    "maxwell2": EffectParams(maxwell2_k_N_per_m=800e3, maxwell2_d_Ns_per_m=40000e3),  # τ3 = 50 s
    "stiffening": EffectParams(stiffening_p6_N_per_m2=1.0e9),
}
TENSILE_TESTS = [(0.05e-3, 20.0, 500.0, 0.05), (0.5e-3, 20.0, 1000.0, 0.005), (5e-3, 20.0, 500.0, 5e-4)]


@pytest.mark.parametrize("name", sorted(MATERIAL_CASES))
def test_names_the_material_effect_in_tensile_tests(name, tmp_path_factory, tmp_path):
    """A dataset of tensile tests only (no runs), made with the effect switched on and 1 N force noise."""
    fx = MATERIAL_CASES[name]
    truth = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)
    path = write_virtual_hysteresis(tmp_path_factory.mktemp(name) / "ds", truth, TENSILE_TESTS, seed=3,
                                    effects=frozenset({name}), effect_params=fx)
    doc = _close_loop(load_dataset(path), tmp_path)
    assert [e["name"] for e in doc["effects"]] == [name]
    fitted = doc["effects"][0]["params"]
    for key in EFFECT_FIELDS[name]:
        assert fitted[key] == pytest.approx(getattr(fx, key), rel=0.25), key
    assert doc["final"]["hysteresis_rmse_N"] <= 1.2 * 1.0  # the force noise the data were made with
    assert doc["baseline"]["spectral_error_db"] is None  # no runs in the dataset


def test_interrupted_close_loop_resumes_to_the_same_report(tmp_path_factory, tmp_path, monkeypatch):
    """Interrupted (Ctrl-C) after the first saved iteration of a candidate fit, then run again on its state."""
    import fitting._lm as lm

    effects, fx, runs = CASES["drive_ripple"]
    ds = _dataset(tmp_path_factory, "drive_ripple", effects, fx, runs)
    whole = _REPORTS.get("drive_ripple") or _close_loop(ds, tmp_path_factory.mktemp("whole"))
    save, calls = lm._save, []

    def interrupting_save(state, key, progress):
        save(state, key, progress)
        calls.append(key)
        if len(calls) == 2:  # the starts' state and one finished iteration are on disk
            raise KeyboardInterrupt

    monkeypatch.setattr(lm, "_save", interrupting_save)
    with pytest.raises(KeyboardInterrupt):
        _close_loop(ds, tmp_path)
    saved = json.loads((tmp_path / ".close_loop_state.json").read_text())["data"]
    assert len(saved[calls[-1]]["iterations"]) == 2  # the starts and one iteration, in the close loop's state
    monkeypatch.setattr(lm, "_save", save)
    resumed = _close_loop(ds, tmp_path)
    assert [e["name"] for e in resumed["effects"]] == [e["name"] for e in whole["effects"]]
    for key, value in whole["effects"][0]["params"].items():
        assert resumed["effects"][0]["params"][key] == pytest.approx(value, rel=1e-6), key
    assert resumed["final"]["spectral_error_db"] == pytest.approx(whole["final"]["spectral_error_db"], rel=1e-6)


def test_state_of_other_settings_is_refused(tmp_path_factory, tmp_path):
    """A close-loop state saved with other settings is refused, naming the option; --restart discards it."""
    from jaxchain.resume import StaleStateError

    effects, fx, runs = CASES["drive_ripple"]
    ds = _dataset(tmp_path_factory, "drive_ripple", effects, fx, runs)
    other = dataclasses.replace(CFG, max_effects=0)
    close_loop(ds, build_model(ds.rig, K), load_params(), other, state_dir=tmp_path, progress=False,
               log=lambda m: None)
    with pytest.raises(StaleStateError, match="max_effects"):
        close_loop(ds, build_model(ds.rig, K), load_params(), CFG, state_dir=tmp_path, progress=False,
                   log=lambda m: None)
    report = close_loop(ds, build_model(ds.rig, K), load_params(), dataclasses.replace(other, run_in_s=4.0),
                        state_dir=tmp_path, restart=True, progress=False, log=lambda m: None)
    assert report.effects == []

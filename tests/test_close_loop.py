"""Loop closing on virtual-rig data with an undeclared effect in it (reduced model, short records).

Each dataset is made by the project's simulator with one catalog effect (or
none, or one outside the catalog) switched on and sensor noise added; nothing
in the files says what is in it. The noise-floor error is the spectral error
the true model itself makes against the noisy records.
"""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from fitting.close_loop import CloseLoopConfig, close_loop
from fitting.close_loop_report import write_report
from fitting.friction import ModelSpec, RailSimulator, friction_csv_start, prepare_rail
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import build_model, load_dataset, load_params
from jaxchain.params import EffectParams
from jaxchain.rig import Run

K = 10
RUN_IN_S = 5.0
CFG = CloseLoopConfig(segment_links=K, run_in_s=RUN_IN_S, fit_friction=False, effect_iterations=4)
FAST = [(0.15, 50.0, 12), (0.22, 10.0, 12), (0.30, 50.0, 12), (0.22, 50.0, 8)]
SLOW = [(0.02, 10.0, 12), (0.04, 10.0, 12), (0.06, 50.0, 12), (0.08, 50.0, 12)]

CASES = {
    "drive_ripple": ({"drive_ripple"}, EffectParams(ripple_amplitude=0.01, ripple_ratio=17.25), FAST),
    "pitch_pattern": ({"pitch_pattern"}, EffectParams(pitch_deviation_m=5e-4, pitch_cavities=3.0), FAST),
    "meshing_impact": ({"meshing_impact"}, EffectParams(impact_N_s_per_m_s=20.0), FAST),
    "stribeck": ({"stribeck"}, EffectParams(stribeck_dmu=0.08, stribeck_v_s_m_s=0.035), SLOW + FAST[:2]),
}
FITTED = {"drive_ripple": ("ripple_amplitude", "ripple_ratio"), "pitch_pattern": ("pitch_deviation_m",),
          "meshing_impact": ("impact_N_s_per_m_s",), "stribeck": ("stribeck_dmu", "stribeck_v_s_m_s")}


def _dataset(tmp_path_factory, name, effects, fx, runs):
    runs = [Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in runs]
    path = write_virtual_dataset(tmp_path_factory.mktemp(name) / "ds", load_params(), runs, duration_s=14.0,
                                 segment_links=K, seed=7, effects=frozenset(effects), effect_params=fx)
    return load_dataset(path)


def _noise_floor_error(ds, effects, fx) -> float:
    """Weighted RMS dB error of the true model (with its effects) against the noisy records."""
    data = prepare_rail(ds, "A", RUN_IN_S, CFG.band)
    pset = load_params()
    spec = ModelSpec(pset.material, pset.drive, tuple(friction_csv_start(ds, "A")), frozenset(effects), fx, ())
    sim = RailSimulator(build_model(ds.rig, K), data, spec, np.zeros((1, 0)))
    e = sim.errors_db(np.asarray(sim.psd(jnp.zeros((1, 0), jnp.float32)))[0])
    return float(np.sqrt(np.mean(e**2)))


def _close_loop(ds, tmp_path):
    rep = close_loop(ds, build_model(ds.rig, K), load_params(), CFG, state_dir=tmp_path, progress=False,
                     log=lambda m: None)
    js, md = write_report(rep, tmp_path)
    doc = json.loads(js.read_text())
    assert set(doc) >= {"dataset", "baseline", "effects", "unexplained", "final", "fitted"}
    assert md.read_text().startswith("# close-loop report")
    return doc


@pytest.mark.parametrize("name", sorted(CASES))
def test_names_the_effect_in_the_data(name, tmp_path_factory, tmp_path):
    effects, fx, runs = CASES[name]
    ds = _dataset(tmp_path_factory, name, effects, fx, runs)
    doc = _close_loop(ds, tmp_path)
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

"""A held line's source frequency is tuned to the records: to a sinusoid's known frequency, and to the drive
ripple order that data made by a finer model (the full chain at half its step) was made with."""

import dataclasses

import numpy as np
import pytest
from _small_rig import small_rig

from fitting.close_loop_candidates import RunModel
from fitting.friction import prepare_rail
from fitting.line_tuning import tune_lines, weighted_phase_mean, zoom_line_hz
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import build_model, load_dataset, load_params
from jaxchain.params import EffectParams
from jaxchain.rig import Run


def test_zoom_line_hz_reads_a_sinusoid_between_bins_to_a_small_fraction_of_one():
    rng = np.random.default_rng(3)
    fs, seconds = 500.0, 9.0
    t = np.arange(int(fs * seconds)) / fs
    for f in rng.uniform(5.0, 40.0, 5):
        x = np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) + 0.3 * rng.standard_normal(t.size)
        # a second, weaker line outside the search window must not be taken
        x += 0.5 * np.sin(2 * np.pi * (f + 2.0) * t)
        assert abs(zoom_line_hz(x, fs, f + 0.2, 0.5) - f) < 0.02 / seconds


@pytest.fixture(scope="module")
def ripple_data(tmp_path_factory):
    rng = np.random.default_rng(17)
    ratio = float(rng.uniform(13.1, 13.9))  # a gear ratio, no multiple of the 12 teeth
    pset = load_params()
    runs = [Run(run_id(v, m, "A", 12), v, m, "A", 12) for v, m in ((0.22, 10.0), (0.30, 50.0))]
    root = tmp_path_factory.mktemp("ripple")
    path = write_virtual_dataset(root / "ds", pset, runs, duration_s=14.0, segment_links=1, noise_m_s2=0.005,
                                 dt_factor=0.5, seed=2, rig_toml=small_rig(root / "rig.toml"),
                                 effects=frozenset({"drive_ripple"}),
                                 effect_params=EffectParams(ripple_amplitude=0.01, ripple_ratio=ratio))
    return load_dataset(path), pset, ratio


def test_tuning_moves_a_misread_ripple_order_to_the_one_a_finer_model_made_the_data_with(ripple_data):
    ds, pset, ratio = ripple_data
    data = prepare_rail(ds, "A", 5.0, (0.5, 100.0))
    # read off 25 mHz high at 0.30 m/s: a twentieth of a Welch bin, what rig-twofold's fixed line was off by
    sprocket_hz = 0.30 / ds.rig.pitch_m / 12
    read_off = ratio + 0.025 / sprocket_hz
    f = pset.friction["A"]
    current = RunModel(pset.material, pset.drive, {"A": (f.mu0, f.G_s_per_m, f.H_m_per_N)},
                       frozenset({"drive_ripple"}), EffectParams(ripple_amplitude=0.01, ripple_ratio=read_off))
    tuned, records = tune_lines(build_model(ds.rig, 2), data, current, rounds=2, log=lambda _m: None)
    (rec,) = records
    assert (rec["field"], rec["read_off"]) == ("ripple_ratio", read_off)
    assert tuned.effect_params.ripple_ratio == rec["tuned"]
    assert abs(rec["tuned"] - ratio) < 0.15 * abs(read_off - ratio)
    assert set(rec["last_round_run_shifts_relative"]) == {r.run_id for r in data.runs}
    # the effects without a tuned field, and the other fields, are left as they were
    assert tuned.effect_params.ripple_amplitude == 0.01 and tuned.friction == current.friction


@pytest.fixture(scope="module")
def pattern_data(tmp_path_factory):
    rng = np.random.default_rng(23)
    phase = float(rng.uniform(1.0, 2.8))  # away from the 0 the catalog would hold it at
    pset = load_params()
    runs = [Run(run_id(v, m, "A", 12), v, m, "A", 12) for v, m in ((0.22, 10.0), (0.30, 50.0))]
    root = tmp_path_factory.mktemp("pattern")
    fields = EffectParams(pitch_deviation_m=5e-5, pitch_phase_rad=phase, pitch_cavities=3.0)
    path = write_virtual_dataset(root / "ds", pset, runs, duration_s=14.0, segment_links=1, noise_m_s2=0.005,
                                 dt_factor=0.5, seed=4, rig_toml=small_rig(root / "rig.toml"),
                                 effects=frozenset({"pitch_pattern"}), effect_params=fields)
    return load_dataset(path), pset, fields


def test_tuning_turns_a_pitch_patterns_phase_from_0_to_the_one_a_finer_model_made_the_data_with(pattern_data):
    ds, pset, fields = pattern_data
    data = prepare_rail(ds, "A", 5.0, (0.5, 100.0))
    f = pset.friction["A"]
    current = RunModel(pset.material, pset.drive, {"A": (f.mu0, f.G_s_per_m, f.H_m_per_N)},
                       frozenset({"pitch_pattern"}), dataclasses.replace(fields, pitch_phase_rad=0.0))
    tuned, (rec,) = tune_lines(build_model(ds.rig, 2), data, current, log=lambda _m: None)
    assert (rec["field"], rec["start"]) == ("pitch_phase_rad", 0.0) and rec["runs"]
    miss = abs(np.angle(np.exp(1j * (rec["tuned"] - fields.pitch_phase_rad))))
    assert miss < 0.25 < fields.pitch_phase_rad - 0.75
    assert tuned.effect_params.pitch_phase_rad == rec["tuned"]
    assert tuned.effect_params.pitch_deviation_m == fields.pitch_deviation_m
    steps, weights = np.array(list(rec["run_steps_rad"].values())), np.array(list(rec["run_weights"].values()))
    assert rec["std_rad"] == weighted_phase_mean(steps, weights)[1]  # None from one run
    assert (rec["std_rad"] is None) == (len(rec["runs"]) < 2)


def test_weighted_phase_mean_is_the_weighted_mean_of_the_deviations_across_the_branch_cut():
    """Steps π − 0.2 and −π + 0.2 lie 0.2 rad either side of π: their circular mean is π (taken as numbers
    they average 0), and a mean of two deviations ±0.2 with one variance from their scatter has the std
    √((0.2² + 0.2²)/2² · 2/1) = 0.2.  Weights 3 and 1 on deviations −0.1 and +0.3 from π: to first order
    the mean stays at π, and the std is √((9·0.1² + 0.3²)/4² · 2) = 0.15."""
    mean, std = weighted_phase_mean(np.array([np.pi - 0.2, -np.pi + 0.2]), np.ones(2))
    assert np.isclose(abs(mean), np.pi) and np.isclose(std, 0.2)
    mean, std = weighted_phase_mean(np.array([np.pi - 0.1, -np.pi + 0.3]), np.array([3.0, 1.0]))
    assert abs(np.angle(np.exp(1j * (mean - np.pi)))) < 0.01 and np.isclose(std, 0.15, rtol=0.02)
    assert weighted_phase_mean(np.array([1.0]), np.ones(1)) == (1.0, None)

"""The simulator against rig-baseline (made from the base model plus sensor noise), and the reduced model
against the full one."""

import numpy as np
import pytest

from jaxchain import build_model, load_dataset, load_params, natural_frequencies
from jaxchain.model import RECOMMENDED_SEGMENT_LINKS
from jaxchain.simulate import run_model
from jaxchain.spectra import acceleration_psd, band_levels_db, dominant_peak

BANDS = [(5, 15), (15, 30), (30, 50), (50, 100)]


@pytest.fixture(scope="module")
def baseline(shared_data):
    ds = load_dataset(shared_data / "rig-baseline")
    return ds, load_params(shared_data / "rig-baseline" / "truth.toml")


def _simulate(ds, pset, run_id, K=1, duration=None):
    run = ds.run(run_id)
    rec = ds.record(run_id)
    p = pset.for_run(run.speed_m_s, run.load_kg, run.rail, run.teeth)
    dur = duration or len(rec) / ds.rig.sample_rate_hz
    return rec, run_model(build_model(ds.rig, K), p, dur, progress=False).record


_cache = {}


def _full(baseline, run_id):
    if run_id not in _cache:
        _cache[run_id] = _simulate(*baseline, run_id)
    return _cache[run_id]


@pytest.mark.parametrize("run_id", ["v0.22_m50_A_z12", "v0.22_m50_A_z8"])
def test_positive_gradient_runs_match_measured_spectra(baseline, run_id):
    measured, sim = _full(baseline, run_id)
    fs = baseline[0].rig.sample_rate_hz
    fm, pm = acceleration_psd(measured.accel_m_s2.to_numpy(), fs)
    f, ps = acceleration_psd(sim.accel_m_s2.to_numpy(), fs)
    np.testing.assert_allclose(band_levels_db(f, ps, BANDS), band_levels_db(fm, pm, BANDS), atol=1.0)
    for lo, hi in BANDS[:3]:
        f_sim, lvl_sim = dominant_peak(f, ps, lo, hi)
        f_meas, lvl_meas = dominant_peak(fm, pm, lo, hi)
        assert f_sim == pytest.approx(f_meas, abs=0.13) and lvl_sim == pytest.approx(lvl_meas, abs=1.5)
    late = sim.time_s >= 20
    assert sim.accel_m_s2[late].std() == pytest.approx(measured.accel_m_s2[measured.time_s >= 20].std(), rel=0.1)


def test_stick_slip_run_matches_statistically(baseline):
    # rail B (negative gradient) sticks and slips: chaotic (MODEL.md 8a), so compare the dominant
    # frequency, the low band's level and the RMS, not samples
    measured, sim = _full(baseline, "v0.08_m50_B_z12")
    fs = baseline[0].rig.sample_rate_hz
    fm, pm = acceleration_psd(measured.accel_m_s2.to_numpy(), fs)
    f, ps = acceleration_psd(sim.accel_m_s2.to_numpy(), fs)
    assert dominant_peak(f, ps, 0.5, 100)[0] == pytest.approx(dominant_peak(fm, pm, 0.5, 100)[0], rel=0.03)
    assert band_levels_db(f, ps, [(0.5, 5)])[0] == pytest.approx(band_levels_db(fm, pm, [(0.5, 5)])[0], abs=1.0)
    late = sim.time_s >= 20
    assert sim.accel_m_s2[late].std() == pytest.approx(measured.accel_m_s2[measured.time_s >= 20].std(), rel=0.2)


def test_recommended_reduced_model_converges(baseline):
    ds, pset = baseline
    run_id = "v0.22_m50_A_z12"
    _, full = _full(baseline, run_id)
    _, reduced = _simulate(ds, pset, run_id, K=RECOMMENDED_SEGMENT_LINKS)
    fs = ds.rig.sample_rate_hz
    f, p1 = acceleration_psd(full.accel_m_s2.to_numpy(), fs)
    _, pk = acceleration_psd(reduced.accel_m_s2.to_numpy(), fs)
    sel = (f >= 0.5) & (f <= 50)
    assert np.sqrt(pk[sel].sum() / p1[sel].sum()) == pytest.approx(1.0, abs=0.05)
    for lo, hi in [(5, 15), (15, 30), (30, 50)]:
        assert dominant_peak(f, pk, lo, hi)[0] == pytest.approx(dominant_peak(f, p1, lo, hi)[0], abs=0.13)
    run = ds.run(run_id)
    p = pset.for_run(run.speed_m_s, run.load_kg, run.rail, run.teeth)
    np.testing.assert_allclose(natural_frequencies(build_model(ds.rig, RECOMMENDED_SEGMENT_LINKS), p, 5),
                               natural_frequencies(build_model(ds.rig, 1), p, 5), rtol=0.01)

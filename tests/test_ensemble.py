"""Ensembles: a variant in a batch is the same run as alone; bad variants are flagged; sweeps resume;
several devices give the same results as one."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import jaxchain
from jaxchain import build_model, load_params, load_rig
from jaxchain.ensemble import ensemble, run_ensemble, variant_params
from jaxchain.resume import StaleStateError
from jaxchain.simulate import run_model
from jaxchain.sweep import chunk_done, run_sweep

RIG = load_rig()
PSET = load_params()
BASE = {"speed_m_s": 0.15, "load_kg": 20.0, "rail": "A", "teeth": 12}


def test_variant_in_batch_equals_single_run():
    # float64: the ensemble (variants innermost) and run_model (links innermost) vectorise along different
    # axes, so their operations round differently; in float64 that stays at ~1e-13 over the run, in float32
    # it grows to ~1e-4 (the chain's own sensitivity to rounding), which would hide a real difference.
    variants = pd.DataFrame({"speed_m_s": [0.1, 0.15, 0.2], "teeth": [12, 8, 16]})
    res = ensemble(variants, speed_m_s=0.15, load_kg=20.0, rail="A", duration_s=4.0, run_in_s=2.0,
                   segment_links=10, float64=True, progress=False)
    single = run_model(build_model(RIG, 10), PSET.for_run(0.15, 20.0, "A", 8), 4.0, dt_s=res.dt_s,
                       float64=True, progress=False).record
    late = single[single.time_s >= 2.0]
    row = res.metrics.iloc[1]
    assert row.accel_rms_m_s2 == pytest.approx(late.accel_m_s2.std(ddof=0), rel=1e-9)
    assert row.mean_drive_force_N == pytest.approx(late.drive_force_N.mean(), rel=1e-9)
    assert row.meshing_frequency_Hz == pytest.approx(0.15 / RIG.pitch_m)
    assert res.psd.shape[0] == 3 and not res.metrics.diverged.any()


def test_diverging_variant_is_flagged_and_others_untouched():
    model = build_model(RIG, 10)
    rows = pd.DataFrame({"p3_Ns_per_mm": [1000.0, -25.0, 1000.0], "speed_m_s": [0.1, 0.1, 0.2]})
    res = run_ensemble(model, variant_params(PSET, BASE, rows), 3.0, run_in_s=1.0, progress=False)
    assert list(res.metrics.diverged) == [False, True, False]
    assert np.isnan(res.metrics.accel_rms_m_s2[1]) and 0 < res.metrics.diverged_at_s[1] < 3.0
    alone = run_ensemble(model, variant_params(PSET, BASE, rows.iloc[[0, 2]]), 3.0, run_in_s=1.0,
                         progress=False, dt_s=res.dt_s)
    # bit for bit, float32: chunks are whole vector registers (tests/test_lane_independence.py)
    np.testing.assert_array_equal(res.metrics.accel_rms_m_s2[[0, 2]], alone.metrics.accel_rms_m_s2)
    np.testing.assert_array_equal(res.psd[[0, 2]], alone.psd)


_DEVICE_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, pandas as pd
    from jaxchain.ensemble import ensemble
    v = pd.DataFrame({"speed_m_s": [0.08, 0.12, 0.16, 0.2, 0.24, 0.28]})
    r = ensemble(v, duration_s=3.0, run_in_s=1.5, segment_links=10, chunk=2, progress=False)
    json.dump({"devices": len(jax.devices()), "rms": r.metrics.accel_rms_m_s2.tolist(),
               "drive": r.metrics.mean_drive_force_N.tolist()}, sys.stdout)
""")


def _run_devices(n: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _DEVICE_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    return json.loads(out.stdout)


def test_two_devices_give_the_same_results_as_one():
    one, two = _run_devices(1), _run_devices(2)
    assert one["devices"] == 1 and two["devices"] == 2
    # bit for bit: each device runs the same chunks with the same compiled code
    assert two["rms"] == one["rms"] and two["drive"] == one["drive"]


SWEEP = """
[run]
duration_s = 3.0
run_in_s = 1.5
segment_links = 10
chunk_variants = 4
[grid]
speed_m_s = { start = 0.05, stop = 0.3, num = 8 }
teeth = [8, 16]
"""


def test_sweep_resumes_after_kill_without_recomputing(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "jaxchain.cli", "sweep", str(cfg), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = out / "chunks" / "chunk_00000.parquet"
    deadline = time.time() + 300
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert first.exists()
    done = [i for i in range(4) if chunk_done(out, i)]
    assert 1 <= len(done) < 4
    stamps = {i: (out / "chunks" / f"chunk_{i:05d}.parquet").stat().st_mtime_ns for i in done}
    resumed = run_sweep(cfg, out, progress=False)
    for i, stamp in stamps.items():  # finished chunks were not recomputed
        assert (out / "chunks" / f"chunk_{i:05d}.parquet").stat().st_mtime_ns == stamp
    fresh = run_sweep(cfg, tmp_path / "fresh", progress=False)
    assert len(resumed) == 16
    pd.testing.assert_frame_equal(resumed, fresh)


def test_sweep_refuses_a_changed_config_in_the_same_folder_naming_what_differs(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP.replace("num = 8", "num = 2"))
    first = run_sweep(cfg, tmp_path / "out", progress=False)
    cfg.write_text(SWEEP.replace("num = 8", "num = 3"))
    with pytest.raises(StaleStateError, match=r"input config changed; option variants 4 → 6.*--restart"):
        run_sweep(cfg, tmp_path / "out", progress=False)
    cfg.write_text(SWEEP.replace("num = 8", "num = 2").replace("duration_s = 3.0", "duration_s = 2.5"))
    with pytest.raises(StaleStateError, match=r"option duration_s 3\.0 → 2\.5"):
        run_sweep(cfg, tmp_path / "out", progress=False)
    again = run_sweep(cfg, tmp_path / "out", progress=False, restart=True)  # --restart: computed anew
    assert len(again) == len(first) == 4 and not again.accel_rms_m_s2.equals(first.accel_rms_m_s2)
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["format"] == "jaxchain-resume/1" and manifest["fingerprint"]["options"]["duration_s"] == 2.5


def test_sweep_refuses_a_changed_params_file(tmp_path):
    params = tmp_path / "params.toml"
    params.write_text((Path(jaxchain.__file__).parent / "data" / "default_params.toml").read_text())
    cfg = tmp_path / "sweep.toml"
    cfg.write_text('[rig]\nparams = "params.toml"\n' + SWEEP.replace("num = 8", "num = 2").replace("teeth = [8, 16]",
                                                                                                  "teeth = [8]"))
    run_sweep(cfg, tmp_path / "out", progress=False)
    params.write_text(params.read_text().replace("mu0 = 0.18", "mu0 = 0.2"))
    with pytest.raises(StaleStateError, match="input params changed"):
        run_sweep(cfg, tmp_path / "out", progress=False)

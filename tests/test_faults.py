"""Faults during long work: commands killed at random points, crashes inside atomic writes, diverging variants.

* ``jaxchain sweep`` and ``jaxchain fit-hysteresis`` are killed with SIGKILL at
  seeded random points (while starting, while computing a chunk or batch,
  just after one was saved) and started again with the same arguments: no
  finished chunk or batch is lost or computed again, and the final result
  equals an uninterrupted run's, bit for bit.  The commands run in processes
  forked from a forkserver that imported jaxchain once (tests/_fault_child.py)
  and share a persistent compilation cache, so that each restart costs
  seconds, not the import and compilation again.
* A crash halfway through each of jaxchain.io's atomic writes leaves the old
  file or none, never a half-written one, and no temporary file.
* Diverging variants inside a large ensemble are flagged one by one (NaN
  metrics, a reason) and the others are unchanged.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import signal
import time
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
import pytest

matplotlib.use("Agg")

from matplotlib.figure import Figure  # noqa: E402

import _fault_child  # noqa: E402  (the forkserver's side; tests/ is on sys.path under pytest)
from fitting import fit_hysteresis, virtual_tensile_test  # noqa: E402
from fitting.hysteresis_data import HysteresisData  # noqa: E402
from jaxchain import build_model, io, load_params, load_rig  # noqa: E402
from jaxchain.ensemble import run_ensemble, variant_params  # noqa: E402
from jaxchain.params import ZenerParams  # noqa: E402
from jaxchain.rig import DEFAULT_RIG_PATH  # noqa: E402
from jaxchain.sweep import chunk_done, run_sweep  # noqa: E402

KILL_SEED = 20261213
CYCLES: dict[str, int] = {}
"""Kill-and-resume cycles that passed, per command (a kill that found the process already done is not counted)."""
KILLS: list[tuple[str, int, int, float]] = []
"""Each kill: command, units saved when that run started, units saved when it was killed, the random delay (s)."""


@pytest.fixture(scope="module")
def forkserver(tmp_path_factory):
    """A forkserver context whose server has imported jaxchain; children share a compilation cache."""
    env = {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax-cache")),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
           "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the server takes the environment it starts with
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["_fault_child"])
    try:
        p = ctx.Process(target=_fault_child.run, args=(["--version"],))
        p.start()
        p.join(120)
        assert p.exitcode == 0
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx


def _digest(path: Path) -> tuple[int, str]:
    return path.stat().st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest()


def run_with_kills(ctx, argv: list[str], finished, units: int, kills: int, rng, name: str,
                   timeout_s: float = 300.0) -> int:
    """Run ``jaxchain ARGV`` ``kills`` times killed with SIGKILL at a random point, then once to the end.

    ``finished()`` lists the files of the units (chunks, batches) saved so far.  After every kill
    each of them must still be there, unchanged (not lost, not computed again).  Returns the
    number of cycles in which the process was really killed.
    """
    seen: dict[Path, tuple[int, str]] = {}
    killed = 0
    for cycle in range(kills + 1):
        proc = ctx.Process(target=_fault_child.run, args=(argv,))
        proc.start()
        if cycle < kills:
            # a random point: while starting (before the first unit of this run), or inside a later unit
            have = len(finished())
            target = int(rng.integers(have, max(have + 1, units - 1)))  # units to see saved before the kill
            fraction = float(rng.uniform(0.0, 1.0))
            deadline = time.monotonic() + timeout_s
            count, last, gap = have, time.monotonic(), None
            while count < target and proc.is_alive() and time.monotonic() < deadline:
                time.sleep(0.01)
                now, n = time.monotonic(), len(finished())
                if n > count:
                    gap, count, last = (now - last if count > have else None), n, now
            delay = fraction * (3.0 if target == have else gap if gap is not None else 0.3)
            time.sleep(delay)
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGKILL)
            proc.join(timeout_s)
            if proc.exitcode == -signal.SIGKILL:
                killed += 1
                KILLS.append((name, have, len(finished()), round(delay, 2)))
        else:
            proc.join(timeout_s)
            assert proc.exitcode == 0, f"the last run of {argv} ended with {proc.exitcode}"
        if cycle == kills:
            break  # done: a command may clear its own state once its results are written
        for f, stamp in seen.items():
            assert f.exists() and _digest(f) == stamp, f"{f} was lost or computed again after cycle {cycle}"
        seen.update({f: _digest(f) for f in finished() if f not in seen})
    CYCLES[name] = CYCLES.get(name, 0) + killed
    return killed


SWEEP = """
[run]
duration_s = 2.0
run_in_s = 1.0
segment_links = 10
chunk_variants = 2
[grid]
speed_m_s = { start = 0.06, stop = 0.3, num = 5 }
teeth = [8, 16]
"""


def test_sweep_killed_at_random_points_resumes_to_the_uninterrupted_result(forkserver, tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP)
    out = tmp_path / "killed"

    def finished() -> list[Path]:
        return [out / "chunks" / f"chunk_{i:05d}.parquet" for i in range(5) if chunk_done(out, i)]

    rng = np.random.default_rng(KILL_SEED)
    killed = run_with_kills(forkserver, ["sweep", str(cfg), "--out", str(out)], finished, units=5, kills=3, rng=rng,
                            name="jaxchain sweep")
    assert killed >= 2
    fresh = run_sweep(cfg, tmp_path / "fresh", progress=False)
    resumed = pd.read_parquet(out / "metrics.parquet")
    pd.testing.assert_frame_equal(resumed, fresh, check_exact=True)
    a, b = np.load(out / "spectra.npz"), np.load(tmp_path / "fresh" / "spectra.npz")
    for k in ("frequency_Hz", "psd", "variant"):
        np.testing.assert_array_equal(a[k], b[k])


TRUTH = ZenerParams.from_paper_units(900.0, 3000.0, 700.0, 2.0, 1.0)


def _tensile_dataset(root: Path) -> HysteresisData:
    tests = tuple(
        virtual_tensile_test(TRUTH, 3, rate, 20.0, f_max, dt, cycles=1, force_noise_N=1.0, displacement_noise_m=2e-6,
                             seed=k, test_id=f"t{k}")
        for k, (rate, f_max, dt) in enumerate([(5e-4, 600.0, 2e-3), (5e-3, 300.0, 1e-4)])
    )
    root.mkdir()
    (root / "dataset.toml").write_text(DEFAULT_RIG_PATH.read_text(encoding="utf-8"), encoding="utf-8")
    pd.concat([pd.DataFrame({"test_id": t.test_id, "rate_mm_s": t.rate_m_per_s * 1e3, "f_min_N": t.f_min_N,
                             "f_max_N": t.f_max_N, "time_s": t.time_s, "displacement_mm": t.displacement_m * 1e3,
                             "force_N": t.force_N}) for t in tests]).to_csv(root / "hysteresis.csv", index=False,
                                                                             float_format="%.17g")
    return HysteresisData(tests, sample_links=3)


def test_fit_hysteresis_killed_at_random_points_resumes_to_the_uninterrupted_result(forkserver, tmp_path):
    _tensile_dataset(tmp_path / "ds")
    out = tmp_path / "out"
    state = out / "hysteresis_state"

    def finished() -> list[Path]:
        return sorted(state.glob("batch_*.npz"))

    rng = np.random.default_rng(KILL_SEED + 1)
    argv = ["fit-hysteresis", str(tmp_path / "ds"), "--out", str(out), "--starts", "8", "--batch-starts", "2"]
    killed = run_with_kills(forkserver, argv, finished, units=4, kills=2, rng=rng, name="jaxchain fit-hysteresis")
    assert killed >= 1
    assert not state.exists()  # removed once the results were written
    from fitting import load_hysteresis

    reference = fit_hysteresis(load_hysteresis(tmp_path / "ds"), starts=8, batch_starts=2)
    assert json.loads((out / "hysteresis_fit.json").read_text(encoding="utf-8")) == json.loads(
        json.dumps(reference.to_json_dict()))


def test_fit_hysteresis_refuses_the_state_of_another_fit(tmp_path):
    data = _tensile_dataset(tmp_path / "ds")
    fit_hysteresis(data, starts=2, batch_starts=1, adam_steps=2, lm_steps=1, checkpoint=tmp_path / "state")
    assert len(list((tmp_path / "state").glob("batch_*.npz"))) == 2
    with pytest.raises(RuntimeError, match="option seed 0 → 1"):
        fit_hysteresis(data, starts=2, batch_starts=1, adam_steps=2, lm_steps=1, seed=1, checkpoint=tmp_path / "state")
    again = fit_hysteresis(data, starts=2, batch_starts=1, adam_steps=2, lm_steps=1, seed=1,
                           checkpoint=tmp_path / "state", restart=True)  # --restart: the old state is discarded
    saved = json.loads((tmp_path / "state" / "state.json").read_text())
    assert saved["fingerprint"]["options"]["seed"] == 1 and saved["data"]["batches"] == [0, 1]
    assert np.isfinite(again.loss_N2)


# ------------------------------------------------------------------ atomic writes


class Crash(RuntimeError):
    pass


def _half_then_crash(path, payload: bytes):
    """What a writer that crashes halfway leaves: the first half of its bytes in the file, then an exception."""
    with open(path, "wb") as f:
        f.write(payload[: len(payload) // 2])
        f.flush()
    raise Crash("crashed halfway through the write")


def _cases():
    df_old, df_new = pd.DataFrame({"a": [1.0, 2.0]}), pd.DataFrame({"a": np.arange(1000.0)})
    return {
        "text": (lambda p, v: io.write_text_atomic(v, p), "old\n", "new " * 1000),
        "json": (lambda p, v: io.write_json_atomic(v, p), {"old": 1}, {"new": list(range(1000))}),
        "csv": (lambda p, v: io.write_csv_atomic(v, p), df_old, df_new),
        "figure": (lambda p, v: io.save_figure_atomic(v, p), None, None),
    }


def _figure():
    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    return fig


@pytest.mark.parametrize("kind", ["text", "json", "csv", "figure"])
@pytest.mark.parametrize("existing", [True, False])
def test_a_crash_halfway_through_an_atomic_write_leaves_the_old_file_or_none(tmp_path, monkeypatch, kind, existing):
    write, old, new = _cases()[kind]
    target = tmp_path / f"result.{'png' if kind == 'figure' else kind}"
    if existing:
        write(target, _figure() if kind == "figure" else old)
    before = target.read_bytes() if existing else None
    # the real writer produces these bytes; the crashing one writes half of them
    probe = tmp_path / "probe" / target.name
    write(probe, _figure() if kind == "figure" else new)
    payload = probe.read_bytes()
    probe.unlink()

    class CrashingPath(type(Path())):
        def write_text(self, *args, **kwargs):
            _half_then_crash(self, payload)

    monkeypatch.setattr(io, "Path", CrashingPath)
    monkeypatch.setattr(pd.DataFrame, "to_csv", lambda self, path, *a, **k: _half_then_crash(path, payload))
    monkeypatch.setattr(Figure, "savefig", lambda self, path, *a, **k: _half_then_crash(path, payload))
    with pytest.raises(Crash):
        write(target, _figure() if kind == "figure" else new)
    if existing:
        assert target.read_bytes() == before  # the old file, whole
    else:
        assert not target.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "probe") == ([target.name] if existing else [])


def test_a_crash_inside_a_checkpoint_write_leaves_no_batch_file(tmp_path, monkeypatch):
    def crash(file, **arrays):
        file.write(b"PK\x03\x04half")
        raise Crash("crashed inside np.savez")

    monkeypatch.setattr(io.np, "savez", crash)
    with pytest.raises(Crash):
        io.write_npz_atomic(tmp_path / "batch_00000.npz", theta=np.zeros(3))
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ numerical faults in a large ensemble


def test_diverging_variants_in_a_large_ensemble_are_flagged_one_by_one():
    """4096 variants, 48 of them diverging: those are flagged, and every other variant's metrics and spectrum equal
    bit for bit (so also to the 1e-5 asked) those of a run of the healthy variants alone, at other batch positions
    and in a batch of another size: a diverging variant leaks nothing into the others."""
    rig, pset = load_rig(), load_params()
    model = build_model(rig, 54)  # 10 segments: a tiny model, many variants
    rng = np.random.default_rng(3)
    n = 4096
    rows = pd.DataFrame({"speed_m_s": rng.uniform(0.05, 0.3, n), "c_D_Ns_per_m": np.full(n, 400.0),
                         "stiffness_scale": np.ones(n)})
    bad = np.sort(rng.choice(n, 48, replace=False))
    rows.loc[bad[:24], "c_D_Ns_per_m"] = -5000.0  # negative damping of the drive coupling
    rows.loc[bad[24:], "stiffness_scale"] = -1.0  # negative chain stiffness
    base = {"speed_m_s": 0.15, "load_kg": 20.0, "rail": "A", "teeth": 12}
    res = run_ensemble(model, variant_params(pset, base, rows), 0.6, run_in_s=0.2, progress=False)
    m = res.metrics
    flagged = np.flatnonzero(m.diverged)
    assert set(flagged) == set(bad)
    values = [c for c in m.columns if c not in ("diverged", "diverged_at_s", "diverged_reason")]
    assert m.loc[flagged, values].isna().all().all() and np.isnan(res.psd[flagged]).all()
    assert (m.diverged_at_s[flagged] > 0).all() and m.diverged_reason[flagged].str.contains("non-finite").all()
    good = np.setdiff1d(np.arange(n), bad)
    assert m.loc[good, values].notna().all().all() and (m.diverged_reason[good] == "").all()
    alone = run_ensemble(model, variant_params(pset, base, rows.iloc[good]), 0.6, run_in_s=0.2, progress=False,
                         dt_s=res.dt_s)
    assert not alone.metrics.diverged.any()
    # bit for bit (float32): a variant's lanes take the same instructions wherever it sits in the batch
    pd.testing.assert_frame_equal(m.loc[good, values].reset_index(drop=True), alone.metrics[values], check_exact=True)
    np.testing.assert_array_equal(res.psd[good], alone.psd)


def test_report_kill_and_resume_cycles():
    print("\nkill-and-resume cycles passed:", CYCLES, "total", sum(CYCLES.values()))
    for name, start, end, delay in KILLS:
        print(f"  {name}: started with {start} unit(s) saved, killed with {end} saved ({delay} s after the wait)")

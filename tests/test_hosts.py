"""Several hosts for real: 2 processes joined by ``jax.distributed`` (coordinator 127.0.0.1, gloo), 1 CPU device each.

* ``jaxchain sweep --coordinator``: each process computes and writes only its own chunks (round robin), the
  manifest and the merged results are written once, by process 0, and they equal a one-process run's bit for bit.
* ``run_ensemble`` over the global mesh of both processes' devices: every process gets the whole result
  (gathered, not ``np.asarray`` of an array the other process holds half of), equal to one process's.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from jaxchain import build_model, load_params, load_rig
from jaxchain.ensemble import run_ensemble, variant_params
from jaxchain.sweep import run_sweep

SWEEP = """
[run]
duration_s = 1.5
run_in_s = 0.5
segment_links = 30
chunk_variants = 2
[grid]
speed_m_s = { start = 0.06, stop = 0.3, num = 3 }
teeth = [8, 16]
"""
ENSEMBLE_SPEEDS = [0.08, 0.14, 0.2, 0.26]

_PROCESS = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import jaxchain.resume, jaxchain.sweep
    from jaxchain.cli import main

    config, out, log, coordinator, process_id, speeds = sys.argv[1:]
    written = []
    for module, name in ((jaxchain.sweep, "write_parquet_atomic"), (jaxchain.sweep, "write_npz_atomic"),
                         (jaxchain.resume, "write_json_atomic")):  # record who writes what
        def spy(*args, _original=getattr(module, name), **kw):
            path = next(a for a in args if isinstance(a, Path))
            written.append(str(path.relative_to(out)))
            return _original(*args, **kw)
        setattr(module, name, spy)
    rc = main(["sweep", config, "--out", out, "--coordinator", coordinator, "--num-processes", "2",
               "--process-id", process_id])
    import jax, pandas as pd
    from jaxchain import build_model, load_params, load_rig
    from jaxchain.ensemble import run_ensemble, variant_params
    p = variant_params(load_params(), {"speed_m_s": 0.2, "load_kg": 20.0, "rail": "A", "teeth": 12},
                       pd.DataFrame({"speed_m_s": json.loads(speeds)}))
    res = run_ensemble(build_model(load_rig(), 30), p, 1.5, run_in_s=0.5, chunk=2, progress=False)
    json.dump({"rc": rc, "written": written, "process": jax.process_index(), "devices": jax.device_count(),
               "local_devices": jax.local_device_count(), "rms": res.metrics.accel_rms_m_s2.tolist(),
               "psd": res.psd.tolist()}, open(log, "w"))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_share_a_sweep_and_an_ensemble(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP)
    out = tmp_path / "two"
    coordinator = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [subprocess.Popen([sys.executable, "-c", _PROCESS, str(cfg), str(out), str(tmp_path / f"p{i}.json"),
                               coordinator, str(i), json.dumps(ENSEMBLE_SPEEDS)], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for i in range(2)]
    try:
        logs = [p.communicate(timeout=300)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], "\n".join(logs)
    ran = [json.loads((tmp_path / f"p{i}.json").read_text()) for i in range(2)]
    assert [r["process"] for r in ran] == [0, 1] and all(r["devices"] == 2 and r["local_devices"] == 1 for r in ran)

    # each process wrote only its own chunks (0, 2 and 1); the manifest and merged files once, by process 0
    chunks = [sorted(w for w in r["written"] if w.startswith("chunks/")) for r in ran]
    assert chunks == [[f"chunks/chunk_{i:05d}{s}" for i in (0, 2) for s in (".parquet", "_spectra.npz")],
                      [f"chunks/chunk_00001{s}" for s in (".parquet", "_spectra.npz")]]
    once = [sorted(w for w in r["written"] if not w.startswith("chunks/")) for r in ran]
    assert once == [["manifest.json", "metrics.parquet", "spectra.npz"], []]

    one = run_sweep(cfg, tmp_path / "one", progress=False)
    pd.testing.assert_frame_equal(pd.read_parquet(out / "metrics.parquet"), one, check_exact=True)
    two_spectra, one_spectra = np.load(out / "spectra.npz"), np.load(tmp_path / "one" / "spectra.npz")
    for k in ("frequency_Hz", "psd", "variant"):
        np.testing.assert_array_equal(two_spectra[k], one_spectra[k])

    # the ensemble over both processes' devices: every process holds the whole, equal to one process's run
    p = variant_params(load_params(), {"speed_m_s": 0.2, "load_kg": 20.0, "rail": "A", "teeth": 12},
                       pd.DataFrame({"speed_m_s": ENSEMBLE_SPEEDS}))
    alone = run_ensemble(build_model(load_rig(), 30), p, 1.5, run_in_s=0.5, chunk=2, progress=False)
    for r in ran:
        np.testing.assert_allclose(r["rms"], alone.metrics.accel_rms_m_s2, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(r["psd"]), alone.psd, rtol=1e-4, atol=1e-12)


@pytest.mark.parametrize("options, message", [
    (["--coordinator", "127.0.0.1"], "--coordinator: expected HOST:PORT"),
    (["--coordinator", "127.0.0.1:1234"], "--num-processes: needed with --coordinator"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
     "--process-id: expected a whole number ≥ 0 and ≤ 1, got 2"),
])
def test_bad_host_options_are_one_line_errors(tmp_path, capsys, options, message):
    from jaxchain.cli import main

    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP)
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), *options]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1

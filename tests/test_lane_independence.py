"""A variant's result does not depend on its neighbours, its place in the batch or the batch size — bit
for bit, in float32 too, whatever the CPU's vector width.

Why this needs care: XLA vectorises the per-variant arithmetic across the variants axis.  A chunk narrower
than a vector register leaves some variants to remainder code, which rounds differently from the vector
body (FMA contraction, approximations of tanh/exp); on an AVX-512 CPU a 2-variant chunk and a 3-variant
chunk therefore gave the same variant results 4·10⁻⁵ apart in float32 after 3 s, on AVX2 not.  The engine
now pads chunks to whole registers (:data:`jaxchain.engine.LANES`), so every variant takes the same
instructions.  Each case runs in a subprocess twice: with the CPU's own instruction set and with XLA
limited to AVX2 (``--xla_cpu_max_isa``), so one machine checks both vector widths.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, pandas as pd
    from jaxchain import build_model, load_params, load_rig
    from jaxchain.ensemble import run_ensemble, variant_params

    model, pset = build_model(load_rig(), 10), load_params()
    base = {"speed_m_s": 0.15, "load_kg": 20.0, "rail": "A", "teeth": 12}
    rows = pd.DataFrame({"p3_Ns_per_mm": [1000.0, -25.0, 1000.0, 1000.0, 1000.0],
                         "speed_m_s": [0.1, 0.1, 0.2, 0.27, 0.06]})
    out = {}
    for float64 in (False, True):
        def run(sel, dt=None):
            return run_ensemble(model, variant_params(pset, base, rows.iloc[sel]), 2.0, run_in_s=0.5,
                                float64=float64, progress=False, dt_s=dt)
        batch = run([0, 1, 2, 3, 4])
        runs = {"batch": batch, "alone_0": run([0], batch.dt_s), "alone_2": run([2], batch.dt_s),
                "reordered": run([4, 3, 2, 0], batch.dt_s)}
        out["f64" if float64 else "f32"] = {
            k: {"rms": r.metrics.accel_rms_m_s2.tolist(), "drive": r.metrics.mean_drive_force_N.tolist(),
                "psd": np.asarray(r.psd).tolist(), "diverged": r.metrics.diverged.tolist()}
            for k, r in runs.items()}
    json.dump(out, sys.stdout)
""")


def _run(isa: str | None) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if isa:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_cpu_max_isa={isa}").strip()
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.mark.parametrize("isa", [None, "AVX2"], ids=["native-isa", "avx2"])
def test_variant_results_do_not_depend_on_the_batch(isa):
    res = _run(isa)
    for dtype, r in res.items():
        b = r["batch"]
        assert b["diverged"] == [False, True, False, False, False], dtype
        for key in ("rms", "drive", "psd"):
            batch = np.asarray(b[key], float)
            # exact equality: the same variant alone, beside a diverging one, or at another place
            np.testing.assert_array_equal(np.asarray(r["alone_0"][key])[0], batch[0], err_msg=f"{dtype} {key}")
            np.testing.assert_array_equal(np.asarray(r["alone_2"][key])[0], batch[2], err_msg=f"{dtype} {key}")
            np.testing.assert_array_equal(np.asarray(r["reordered"][key]), batch[[4, 3, 2, 0]],
                                          err_msg=f"{dtype} {key}")

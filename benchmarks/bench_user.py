"""What a user waits for: wall times of a 40 s run, an LM iteration of the friction fit, a 4096-variant sweep.

    python benchmarks/bench_user.py run40                 # one 40 s full-model run (simulate, K = 1)
    python benchmarks/bench_user.py lm --segment-links 4  # one LM iteration, rail A of rig-baseline
    python benchmarks/bench_user.py sweep4096             # ensemble of 4096 variants (K = 10, 4 s each)

Each case prints one JSON line: wall time of the first call (compilation
included) and of a second, identical call (compiled code reused), the load
average before and after, and the jax version. The LM iteration is
:func:`fitting.friction.levenberg_marquardt`'s work per iteration: the
residuals and their forward-mode Jacobian (3 tangents) at the friction.csv
start, over the rail's runs at 0.15 m/s and above (40 s each, run-in 20 s),
one descent. It needs ``/work/shared/data/rig-baseline`` (or ``--dataset``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def _twice(fn) -> tuple[float, float]:
    out = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out[0], out[1]


def run40() -> tuple[float, float]:
    from jaxchain import simulate

    return _twice(lambda: simulate(speed_m_s=0.22, load_kg=50.0, rail="A", duration_s=40.0, segment_links=1,
                                   progress=False).record.accel_m_s2.to_numpy())


def lm_iteration(dataset: str, K: int) -> tuple[float, float]:
    from fitting.friction import ModelSpec, RailSimulator, friction_csv_start, prepare_rail, start_grid
    from fitting.spectra import spectral_residuals
    from jaxchain import build_model
    from jaxchain.params import load_params
    from jaxchain.rig import load_dataset

    ds = load_dataset(dataset)
    pset = load_params()  # the built-in material and drive: the timing does not depend on them
    spec = ModelSpec(pset.material, pset.drive)
    start = friction_csv_start(ds, "A")
    data = prepare_rail(ds, "A", 20.0, (0.5, 100.0))
    data = data.subset(np.array([r.speed_m_s >= 0.15 for r in data.runs]))
    cand = start_grid(start, 5)
    sim = RailSimulator(build_model(ds.rig, K), data, spec, np.concatenate([cand * 1.6, cand * 0.5]))
    scale = spec.scale

    def resid(z):
        psd = sim.psd(z * scale)
        return spectral_residuals(psd, data.db[None], data.noise[None, :, None], data.weights[None]).reshape(
            z.shape[0], -1)

    resid_j = jax.jit(resid)
    jac_j = jax.jit(lambda z: jax.jacfwd(lambda dz: resid(z + dz[None, :]))(jnp.zeros(len(scale), z.dtype)))
    z = jnp.asarray(start[None] / scale, jnp.float32)
    return _twice(lambda: (resid_j(z), jac_j(z)))


def sweep4096() -> tuple[float, float]:
    import pandas as pd

    from jaxchain.ensemble import ensemble

    variants = pd.DataFrame({"speed_m_s": np.linspace(0.10, 0.30, 4096), "load_kg": np.linspace(0.0, 60.0, 4096)})
    return _twice(lambda: ensemble(variants, duration_s=4.0, run_in_s=1.0, segment_links=10,
                                   progress=False).metrics.select_dtypes("number").to_numpy(float))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=("run40", "lm", "sweep4096"))
    ap.add_argument("--segment-links", type=int, default=4)
    ap.add_argument("--dataset", default="/work/shared/data/rig-baseline")
    args = ap.parse_args()
    from jaxchain.bench import ensure_host_devices

    ensure_host_devices()  # one JAX CPU device per core, as the CLI commands do
    load0 = os.getloadavg()
    if args.case == "run40":
        first, second = run40()
    elif args.case == "lm":
        first, second = lm_iteration(args.dataset, args.segment_links)
    else:
        first, second = sweep4096()
    print(json.dumps({"case": args.case, "segment_links": args.segment_links if args.case == "lm" else None,
                      "first_s": round(first, 2), "second_s": round(second, 2), "load_before": load0,
                      "load_after": os.getloadavg(), "jax": jax.__version__,
                      "devices": len(jax.devices())}))


if __name__ == "__main__":
    main()

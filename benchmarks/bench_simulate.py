"""Wall time of one 60 s conveyor run: full model and reduced models, compile time apart.

    python benchmarks/bench_simulate.py [--duration 60] [--float64]

Prints, per model: segments, time step, compile time, run time (median of
repeats), throughput in link-steps per second (segments × steps / s), and the
jax/jaxlib versions.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jaxlib
import numpy as np

from jaxchain import build_model, load_params, load_rig
from jaxchain.simulate import run_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--segment-links", type=int, nargs="*", default=[1, 2, 4])
    args = ap.parse_args()
    rig = load_rig()
    p = load_params().for_run(0.22, 50.0, "A", 12)
    print(f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, {jax.devices()[0].device_kind}, "
          f"{platform.processor() or platform.machine()}, float{'64' if args.float64 else '32'}")
    print(f"{'K':>3} {'segments':>8} {'dt (s)':>10} {'compile+1st (s)':>15} {'run (s)':>8} {'link-steps/s':>13}")
    for K in args.segment_links:
        model = build_model(rig, K)
        t0 = time.perf_counter()
        res = run_model(model, p, 2.0, float64=args.float64, progress=False)  # compiles the chunk
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = run_model(model, p, args.duration, float64=args.float64, progress=False)
            times.append(time.perf_counter() - t0)
        t = float(np.median(times))
        steps = args.duration / res.dt_s
        print(f"{K:>3} {model.segments:>8} {res.dt_s:>10.3g} {first:>15.2f} {t:>8.2f} "
              f"{steps * model.segments / t:>13.3g}")


if __name__ == "__main__":
    main()

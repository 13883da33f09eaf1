"""How a fit's batches are laid out on the CPU devices: few variants split over devices, balanced chunks.

    python benchmarks/chunk_width.py [--samples 200] [--segment-links 1] [--float32] [--no-effects]

On the bundled rig (full chain by default, float64 as the fine fit runs it; with rig-example's two
extensions, maxwell2 and drive_ripple, unless ``--no-effects``), in one process with one JAX CPU
device per core, it times (median of 3 calls after compilation) and prints as ratios:

* a fit's few variants (B = 8, 16, 32: runs × candidates) laid out (variants, segments), on one device
  (``simulate_records``) against split over all (``jaxchain.engine.sharded_records``);
* a joint Jacobian's batch (B = 176: 2 × 11 perturbed candidates × 8 runs) in
  :func:`jaxchain.engine.chunk_layout`'s balanced chunks of at most 64 variants against 4 chunks of 64.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from jaxchain.devices import ensure_host_devices


def median_s(fn, *args) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return sorted(times)[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=200, help="sensor samples simulated per call")
    ap.add_argument("--segment-links", type=int, default=1)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--no-effects", action="store_true", help="the base model, without maxwell2 and drive_ripple")
    args = ap.parse_args()
    ensure_host_devices()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxchain import build_model, load_params, load_rig
    from jaxchain.engine import chunk_layout, chunked_advance, initial_chunks, sharded_records, to_chunks, variant_mesh
    from jaxchain.params import EffectParams
    from jaxchain.simulate import run_time_step
    from jaxchain.stepper import StepperConfig, simulate_records

    dtype = jnp.float32 if args.float32 else jnp.float64
    model = build_model(load_rig(), args.segment_links)
    pset = load_params()
    rail = next(iter(pset.friction))
    mesh = variant_mesh()
    effects = frozenset() if args.no_effects else frozenset({"maxwell2", "drive_ripple"})
    extra = EffectParams(ripple_amplitude=0.006, ripple_ratio=17.3, maxwell2_k_N_per_m=5e5, maxwell2_d_Ns_per_m=2.5e7)
    print(f"{len(jax.devices())} devices, K = {args.segment_links}, {jnp.dtype(dtype).name}, {args.samples} samples, "
          f"effects: {', '.join(sorted(effects)) or 'none'}")

    def batch(n: int):
        runs = [dataclasses.replace(pset.for_run(0.15 + 0.15 * (i % 8) / 7, (10.0, 50.0)[i % 2], rail, 12),
                                    effects=extra) for i in range(n)]
        return jax.tree_util.tree_map(lambda *x: jnp.asarray(np.stack(x), dtype), *runs)

    with jax.enable_x64(not args.float32):
        ts, _, _ = run_time_step(model, batch(1), None, dtype)
        one_axis = StepperConfig(link_axis=1, effects=effects)
        for n in (8, 16, 32):
            p = jax.tree_util.tree_map(lambda x: x[:, None], batch(n))
            single = jax.jit(lambda q, n=n: simulate_records(model, one_axis, ts, q, n, args.samples, dtype)[
                "accel_m_s2"])
            split = jax.jit(lambda q, n=n: sharded_records(model, one_axis, ts, q, n, args.samples, dtype, mesh))
            t1, t2 = median_s(single, p), median_s(split, p)
            print(f"B = {n:3d} (variants, segments): one device {t1:.3f} s, split {t2:.3f} s, ratio {t1 / t2:.2f}")
        n, p = 176, batch(176)
        fn = chunked_advance(model, StepperConfig(link_axis=0, effects=effects), args.samples - 1, mesh)
        times = {}
        for name, (chunk, chunks) in {"chunks of 64 and padding": (64, 4),
                                      "balanced chunks": chunk_layout(n, 64, mesh.size)}.items():
            state = initial_chunks(model, chunk, chunks, ts.sections, dtype)
            times[name] = median_s(fn, ts, to_chunks(p, chunk, chunks, dtype), state, 0)
            print(f"B = {n} in {name}: {chunks} × {chunk} simulated, {times[name]:.3f} s")
        print(f"B = {n}: balanced chunks faster by {times['chunks of 64 and padding'] / times['balanced chunks']:.2f}")


if __name__ == "__main__":
    main()

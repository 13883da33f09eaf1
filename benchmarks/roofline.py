"""Roofline of the JAX stepper: flops and bytes per link-step, this machine's peaks, the fraction reached.

    python benchmarks/roofline.py [--batch 1024] [--float64]

1. Work per link-step, two ways, for one step of a (540, 64) chunk (the full
   model, jaxchain bench's variants): XLA's cost analysis of the compiled step
   (flops, transcendentals, bytes accessed), and a count by hand from the
   jaxpr — every element-wise arithmetic primitive on a (links, variants)
   array counts one per element (select, comparisons, max/min, abs and floor
   included; tanh as one transcendental).
2. Peaks, measured as PERF.md did: float32 (or float64) arithmetic — a jitted
   chain of independent multiply-adds on an L1-resident array on every CPU
   device at once, 2 flops each; and copy bandwidth — NumPy copying a 256 MB
   array (bytes read + written per second).
3. The stepper's rate (chunked_advance, B variants, one device per core) and
   the fraction of the arithmetic peak it reaches: rate × flops per link-step
   / peak, and the bandwidth it uses: rate × bytes per link-step.

Rates are given per wall second and per CPU-second × devices (what the wall
rate would be with the cores to oneself); on a shared machine quote the
fraction from the CPU-time rates, which the neighbours disturb far less.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import numpy as np

from jaxchain.bench import ensure_host_devices

ELEMENTWISE = {"add", "sub", "mul", "div", "max", "min", "abs", "neg", "floor", "select_n", "lt", "le", "gt",
               "ge", "eq", "ne", "clamp", "integer_pow", "square", "sign", "and", "or", "not", "is_finite"}


def _count(jaxpr, shape, counts):
    for eqn in jaxpr.eqns:
        for sub in eqn.params.values():  # pjit / custom_jvp bodies
            inner = getattr(sub, "jaxpr", None)
            if inner is not None and hasattr(inner, "eqns"):
                _count(inner, shape, counts)
        name = eqn.primitive.name
        out = eqn.outvars[0].aval if eqn.outvars else None
        if out is None or getattr(out, "shape", None) != shape:
            continue
        if name in ELEMENTWISE:
            counts[name] += 2 if name == "integer_pow" and eqn.params.get("y") == 3 else 1
        elif name in ("tanh", "exp", "expm1", "log", "sin", "cos"):
            counts["transcendental:" + name] += 1


def step_costs(dtype_name: str) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxchain import build_model, load_rig
    from jaxchain.bench import variant_params
    from jaxchain.simulate import broadcast_params, choose_time_step
    from jaxchain.stepper import (
        StepperConfig,
        chain_step,
        drive_terms,
        initial_state,
        relaxation_is_small,
        time_step,
        variant_constants,
    )

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    model = build_model(load_rig(), 1)
    B, n = 64, model.segments
    p = variant_params(B)
    h, M, _ = choose_time_step(model, p)
    small = relaxation_is_small(p, h)
    ts = time_step(model.rig.sample_rate_hz, h, M, small, dtype)
    pb = broadcast_params(p, B, dtype)
    st = initial_state(model, B, ts.sections, dtype)

    def step(p_, s_):
        d = drive_terms(model, p_, s_.step.astype(dtype) * h, h)
        return chain_step(model, StepperConfig(), ts, p_, variant_constants(model, p_), d, s_, small)

    compiled = jax.jit(step).lower(pb, st).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    counts: collections.Counter = collections.Counter()
    _count(jax.make_jaxpr(step)(pb, st).jaxpr, (n, B), counts)
    arith = sum(v for k, v in counts.items() if not k.startswith("transcendental"))
    per = 1.0 / (n * B)
    return {"xla_flops": ca.get("flops", 0.0) * per, "xla_transcendentals": ca.get("transcendentals", 0.0) * per,
            "xla_bytes": ca.get("bytes accessed", 0.0) * per, "jaxpr_ops": arith,
            "jaxpr_transcendentals": sum(v for k, v in counts.items() if k.startswith("transcendental")),
            "jaxpr_counts": dict(counts)}


def arithmetic_peak(dtype_name: str, repeats: int = 5) -> tuple[float, float]:
    """flop/s (per wall second, per CPU-second × devices) of independent multiply-add chains on every device."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    devices = jax.devices()
    chains, depth, width = 8, 64, 2**16  # 8 independent chains per element, 64 deep; ~1 ms per call

    def kernel(x):
        ys = [x * (1.0 + 1e-3 * k) for k in range(chains)]
        for _ in range(depth):
            ys = [y * 0.9990001 + 0.0001 for y in ys]
        return sum(ys)

    mesh = jax.sharding.Mesh(np.asarray(devices), ("d",))
    x = jax.device_put(jnp.ones((len(devices), width), dtype), NamedSharding(mesh, PartitionSpec("d")))
    f = jax.jit(kernel)
    jax.block_until_ready(f(x))
    calls = 20
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            x = f(x)
        jax.block_until_ready(x)
        work = calls * x.size * chains * depth * 2
        wall.append(work / (time.perf_counter() - t0))
        cpu.append(work / (time.process_time() - c0) * len(devices))
    return statistics.median(wall), statistics.median(cpu)


def copy_bandwidth(repeats: int = 5) -> float:
    """Bytes per second NumPy moves copying a 256 MB array (read + write)."""
    a = np.ones(2**25, np.float64)
    b = np.empty_like(a)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(b, a)
        rates.append(2 * a.nbytes / (time.perf_counter() - t0))
    return statistics.median(rates)


def stepper_rate(batch: int, dtype, repeats: int = 5) -> tuple[float, float]:
    """Link-steps/s of chunked_advance (per wall second, per CPU-second × devices)."""
    import jax
    from bench_before_after import prepare  # benchmarks/ is this script's folder

    import jaxchain

    call, work = prepare(jaxchain, batch, 540, dtype, None, 2)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        call()
        wall.append(work / (time.perf_counter() - t0))
        cpu.append(work / (time.process_time() - c0) * len(jax.devices()))
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--float64", action="store_true")
    args = ap.parse_args()
    ensure_host_devices()
    import os

    import jax

    jax.config.update("jax_enable_x64", args.float64)
    name = "float64" if args.float64 else "float32"
    load0 = os.getloadavg()
    costs = step_costs(name)
    peak, peak_cpu = arithmetic_peak(name)
    bw = copy_bandwidth()
    rate, rate_cpu = stepper_rate(args.batch, jax.numpy.float64 if args.float64 else jax.numpy.float32)
    flops = costs["jaxpr_ops"] + costs["jaxpr_transcendentals"]
    print(f"{name}, {len(jax.devices())} devices, jax {jax.__version__}, load average {load0[0]:.2f} -> "
          f"{os.getloadavg()[0]:.2f}")
    print(f"per link-step: XLA cost analysis {costs['xla_flops']:.0f} flops + {costs['xla_transcendentals']:.1f} "
          f"transcendentals, {costs['xla_bytes']:.0f} bytes; jaxpr {costs['jaxpr_ops']} element-wise ops + "
          f"{costs['jaxpr_transcendentals']} transcendentals")
    print(f"    jaxpr ops by primitive: {dict(sorted(costs['jaxpr_counts'].items(), key=lambda kv: -kv[1]))}")
    print(f"peaks: {peak / 1e9:.0f} GFLOP/s wall, {peak_cpu / 1e9:.0f} GFLOP/s per CPU-second x devices "
          f"({name} multiply-add chains, all devices); copy {bw / 1e9:.1f} GB/s (one thread)")
    for label, r, pk in (("wall", rate, peak), ("CPU-time", rate_cpu, peak_cpu)):
        print(f"stepper (B = {args.batch}, N = 540), {label}: {r:.3g} link-steps/s = {r * flops / 1e9:.1f} GFLOP/s "
              f"(jaxpr count, tanh as 1) = {100 * r * flops / pk:.1f} % of the peak (XLA's count: "
              f"{100 * r * costs['xla_flops'] / pk:.1f} %); {r * costs['xla_bytes'] / 1e9:.1f} GB/s of XLA's bytes")


if __name__ == "__main__":
    main()

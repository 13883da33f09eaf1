"""The JAX stepper of this checkout beside an older one, in one process: link-steps per second, side by side.

    git archive <old-commit> | tar -x -C /tmp/before        # any older checkout
    python benchmarks/bench_before_after.py --before /tmp/before [--batch 1024] [--links 540] [--float64]

The older ``jaxchain`` package is loaded under another name (a copy in a
temporary folder), so both run in the same process on the same parameters
(jaxchain bench's variants: rail A, 0.10–0.30 m/s, 0–60 kg), on one CPU device
per core, as ``chunked_advance``: the older code as its ``jaxchain bench`` ran it
(exact Zener φ-functions) and as its ``simulate`` ran it (series φ when
h·k2/d2 is small), and this checkout's. The measurements are interleaved; each
figure is the median of the repeats. Printed per row: wall-time rate, and the
rate per CPU-second times the number of devices (what the wall rate would be
with the cores to itself; useful on a shared machine), and the ratio to the
first row.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from jaxchain.bench import ensure_host_devices


def load_as(src: Path, name: str):
    """The package ``src/jaxchain`` imported as ``name`` (its imports are relative)."""
    tmp = Path(tempfile.mkdtemp(prefix="jaxchain_before_"))
    shutil.copytree(src / "jaxchain", tmp / name)
    sys.path.insert(0, str(tmp))
    return importlib.import_module(name)


def prepare(pkg, B: int, N: int, dtype, small: bool | None, blocks: int):
    """A callable that advances B variants by ``blocks`` samples, and the link-steps per call."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    sub = {m: importlib.import_module(f"{pkg.__name__}.{m}")
           for m in ("bench", "engine", "model", "rig", "sensor", "simulate", "stepper")}
    model = sub["model"].build_model(sub["rig"].load_rig(), 540 // N)
    p = sub["bench"].variant_params(B)
    h, M, _ = sub["simulate"].choose_time_step(model, p)
    if small is None:
        small = sub["stepper"].relaxation_is_small(p, h)
    stepper = sub["stepper"]
    if hasattr(stepper, "TimeStep"):  # the step as traced values (an argument of the compiled call)
        cfg, ts = stepper.StepperConfig(link_axis=0), (stepper.time_step(model.rig.sample_rate_hz, h, M, small, dtype),)
    else:
        cfg, ts = stepper.StepperConfig(dt_s=h, steps_per_sample=M, link_axis=0, small_relaxation=small), ()
    eng = sub["engine"]
    mesh = eng.variant_mesh()
    chunk, chunks = eng.chunk_layout(B, eng.DEFAULT_CHUNK, mesh.devices.size)
    sharding = NamedSharding(mesh, PartitionSpec("variants"))
    sections = sub["sensor"].logger_filter(model.rig.sample_rate_hz, h).shape[0]
    pc = jax.device_put(eng.to_chunks(p, chunk, chunks, dtype), sharding)
    state = {"s": jax.device_put(eng.initial_chunks(model, chunk, chunks, sections, dtype), sharding)}
    k0 = jnp.asarray(0, jnp.int32)
    compiled = eng.chunked_advance(model, cfg, blocks, mesh).lower(*ts, pc, state["s"], k0).compile()

    def call():
        state["s"], _ = compiled(*ts, pc, state["s"], k0)
        jax.block_until_ready(state["s"])

    call()
    return call, B * model.segments * M * blocks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, required=True, help="an older checkout (holding jaxchain/)")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--links", type=int, default=540, help="N: 540 (full model) or a divisor")
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--blocks", type=int, default=2, help="samples per call")
    args = ap.parse_args()
    ensure_host_devices()
    import os

    import jax
    import jax.numpy as jnp

    import jaxchain

    jax.config.update("jax_enable_x64", args.float64)
    dtype = jnp.float64 if args.float64 else jnp.float32
    before = load_as(args.before, "jaxchain_before")
    rows = [("before, as its bench ran it", before, False), ("before, as its simulate ran it", before, None),
            ("this checkout", jaxchain, None)]
    runs = [(label, *prepare(pkg, args.batch, args.links, dtype, small, args.blocks)) for label, pkg, small in rows]
    wall: dict[str, list[float]] = {r[0]: [] for r in runs}
    cpu: dict[str, list[float]] = {r[0]: [] for r in runs}
    load0 = os.getloadavg()
    for _ in range(args.repeats):
        for label, call, work in runs:
            t0, c0 = time.perf_counter(), time.process_time()
            call()
            wall[label].append(work / (time.perf_counter() - t0))
            cpu[label].append(work / (time.process_time() - c0))
    ndev = len(jax.devices())
    print(f"B = {args.batch}, N = {args.links}, {'float64' if args.float64 else 'float32'}, {ndev} devices, "
          f"jax {jax.__version__}, load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    ref_w, ref_c = statistics.median(wall[runs[0][0]]), statistics.median(cpu[runs[0][0]])
    for label, _, _ in runs:
        w, c = statistics.median(wall[label]), statistics.median(cpu[label])
        print(f"  {label:32s} wall {w:.3g} link-steps/s (x{w / ref_w:.2f})   "
              f"per CPU-second x devices {c * ndev:.3g} (x{c / ref_c:.2f})")


if __name__ == "__main__":
    main()

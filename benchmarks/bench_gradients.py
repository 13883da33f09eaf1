"""Gradient of a spectral loss through a long run: forward mode vs checkpointed reverse mode.

    python benchmarks/bench_gradients.py [--duration 60] [--segment-links 4]

Each mode runs in its own process; printed: wall time after compilation
(median of ``--repeats`` calls), compile time, peak resident memory above a
primal-only run of the same length (ru_maxrss), and the cost of one
forward-mode tangent relative to a primal run: t_forward / (3·t_primal). The
loss: mean dB level of the tracked-link acceleration PSD after 20 s (so the
duration must exceed 20 s), as a function of (μ0, G, H).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, dataclasses
import jax, jax.numpy as jnp
from jaxchain import build_model, load_params, load_rig
from jaxchain.params import FrictionParams
from jaxchain.simulate import choose_time_step
from jaxchain.stepper import StepperConfig, simulate_records, time_step
from fitting.spectra import welch_psd
mode, duration, K, repeats = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
model = build_model(load_rig(), K)
base = load_params().for_run(0.22, 50.0, "A", 12)
h, M, _ = choose_time_step(model, base)
samples = int(duration * 500)
def loss(theta, checkpoint=False):
    p = dataclasses.replace(base, friction=FrictionParams(theta[0], theta[1], theta[2]))
    p = jax.tree_util.tree_map(lambda x: jnp.reshape(jnp.asarray(x, jnp.float32), (1, 1)), p)
    # reverse mode needs a static step count per sample (step_bound); forward mode runs the traced one
    cfg = StepperConfig(link_axis=1, checkpoint_samples=checkpoint, step_bound=M if checkpoint else 0)
    rec = simulate_records(model, cfg, time_step(500.0, h, M, True, jnp.float32), p, 1, samples, jnp.float32)
    _, psd = welch_psd(rec["accel_m_s2"][10000:], 500.0, 2048)
    return jnp.mean(10 * jnp.log10(psd + 1e-8))
theta = jnp.array([0.18, 0.25, 2e-4], jnp.float32)
fn = {"primal": jax.jit(loss), "forward": jax.jit(jax.jacfwd(loss)),
      "reverse_checkpoint": jax.jit(jax.grad(lambda t: loss(t, True)))}[mode]
t0 = time.perf_counter(); jax.block_until_ready(fn(theta)); first = time.perf_counter() - t0
runs = []
for i in range(repeats):
    t0 = time.perf_counter(); out = jax.block_until_ready(fn(theta + 1e-3 * (i + 1)))
    runs.append(time.perf_counter() - t0)
run = sorted(runs)[len(runs) // 2]
print(json.dumps({"mode": mode, "run_s": run, "runs_s": runs, "compile_s": first - run,
                  "maxrss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "value": [float(x) for x in jnp.ravel(out)]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--segment-links", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.duration <= 20.0:
        ap.error("--duration must exceed the loss's 20 s run-in")
    rows = []
    for mode in ("primal", "forward", "reverse_checkpoint"):
        out = subprocess.run([sys.executable, "-c", CHILD, mode, str(args.duration), str(args.segment_links),
                              str(args.repeats)],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    base = rows[0]["maxrss_MB"]
    print(f"\n{args.duration:g} s run, K = {args.segment_links}:")
    print(f"{'mode':>20} {'run (s)':>8} {'compile (s)':>11} {'memory above primal (MB)':>25}")
    for r in rows:
        print(f"{r['mode']:>20} {r['run_s']:>8.2f} {r['compile_s']:>11.2f} {r['maxrss_MB'] - base:>25.0f}")
    print(f"one forward-mode tangent: {rows[1]['run_s'] / (3 * rows[0]['run_s']):.2f} x a primal run")


if __name__ == "__main__":
    main()

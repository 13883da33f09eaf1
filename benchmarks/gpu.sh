#!/usr/bin/env bash
# The JAX stepper on a GPU: float32, N = 540 links, B = 4096 and 16384 variants; JSON out.
#
#     benchmarks/gpu.sh [OUT.json]          (default: out/gpu_bench.json)
#
# Runs `jaxchain bench` from this checkout (no network, no installs: it needs jax
# with its CUDA plugin and this project's dependencies already in the Python
# environment). On a GPU the chunk is all of a device's variants
# (jaxchain.engine.platform_chunk); Numba and NumPy are skipped (they are CPU
# references). Stops after 280 s; prints the table and writes the JSON.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-out/gpu_bench.json}"
mkdir -p "$(dirname "$out")"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export XLA_PYTHON_CLIENT_PREALLOCATE="${XLA_PYTHON_CLIENT_PREALLOCATE:-false}"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c 'import jax, sys; d = jax.devices(); print("jax", jax.__version__, d); sys.exit(0 if d[0].platform == "gpu" else "no GPU visible to jax")'
timeout 280 python3 -m jaxchain.bench --cases 4096x540,16384x540 --no-numpy --no-numba --repeats 3 --min-time 0.5 \
    --json "$out"

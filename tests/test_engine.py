"""jaxchain.engine's chunk policy: cache-sized chunks on a CPU, one chunk per device elsewhere; a few
variants split over devices."""

import json
import os
import subprocess
import sys
import textwrap

from jaxchain.engine import DEFAULT_CHUNK, LANES, chunk_layout, platform_chunk


def test_chunks_cover_the_batch_evenly_over_devices():
    for batch, devices in ((1, 2), (1000, 2), (4096, 2), (16384, 1), (300, 4)):
        for platform in ("cpu", "gpu"):
            chunk, chunks = chunk_layout(batch, platform_chunk(batch, devices, platform), devices)
            assert chunk * chunks >= batch and chunks % devices == 0
            assert chunk * (chunks - devices) < batch  # no device holds only padding
    assert platform_chunk(4096, 2, "cpu") == DEFAULT_CHUNK
    assert chunk_layout(16384, platform_chunk(16384, 1, "gpu"), 1) == (16384, 1)


def test_chunks_are_balanced_so_padding_stays_below_a_register_per_chunk():
    # 176 variants (a joint Jacobian of 11 unknowns × 8 runs) on 2 devices, chunks ≤ 64: each device's
    # 88 need 2 chunks; 44 each, rounded up to the lanes, is 48 — not 64, which would simulate 256
    assert chunk_layout(176, 64, 2) == (48, 4)
    for batch in range(1, 400, 7):
        for devices in (1, 2, 3):
            chunk, chunks = chunk_layout(batch, 64, devices)
            assert chunk <= 64 and chunk % LANES == 0 and chunks % devices == 0 and chunk * chunks >= batch
            # each device's share is at most `devices` - 1 over the batch's; each chunk pads < 1 + LANES
            assert chunk * chunks - batch < devices + chunks * (LANES + 1)


_SPLIT_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from jaxchain import build_model, load_params, load_rig
    from jaxchain.engine import sharded_records, variant_mesh
    from jaxchain.simulate import run_time_step
    from jaxchain.stepper import StepperConfig, simulate_records
    with jax.enable_x64(True):
        model, pset = build_model(load_rig(), 10), load_params()
        runs = [pset.for_run(v, 20.0, next(iter(pset.friction)), 12) for v in (0.1, 0.15, 0.2, 0.25)]
        p = jax.tree_util.tree_map(lambda *x: jnp.asarray(np.stack(x), jnp.float64)[:, None], *runs)
        ts, _, _ = run_time_step(model, jax.tree_util.tree_map(lambda x: x[:1, 0], p), None, jnp.float64)
        cfg = StepperConfig(link_axis=1)
        one = simulate_records(model, cfg, ts, p, 4, 1000, jnp.float64)["accel_m_s2"]
        split = jax.jit(lambda q: sharded_records(model, cfg, ts, q, 4, 1000, jnp.float64, variant_mesh()))(p)
        json.dump({"devices": len(jax.devices()), "shards": len(split.sharding.device_set),
                   "scale": float(jnp.max(jnp.abs(one))), "diff": float(jnp.max(jnp.abs(split - one)))}, sys.stdout)
""")


def test_a_few_variants_split_over_two_devices_match_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _SPLIT_SCRIPT], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    r = json.loads(out.stdout)
    assert r["devices"] == 2 and r["shards"] == 2  # the records were made on both devices
    # the same arithmetic per variant, in float64: only the compiled code's summation order may differ
    assert r["scale"] > 0 and r["diff"] <= 1e-9 * r["scale"]

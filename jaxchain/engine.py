"""Running many variants fast: chunks that fit in cache, sharded over devices.

Variants are grouped into chunks of ``chunk`` variants (state (n, chunk) per
chunk, variants innermost so the per-link arithmetic vectorises across them);
``lax.map`` walks the chunks one after another so each chunk's state stays in
cache, and ``shard_map`` spreads the chunks over all devices of a 1-D mesh
named ``variants`` (CPU devices, GPUs, or the devices of several hosts after
``jax.distributed.initialize()``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .model import ChainModel
from .params import ModelParams
from .stepper import ChainState, StepperConfig, TimeStep, advance, initial_state, simulate_records

try:  # jax ≥ 0.7 exports shard_map at the top level
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - older jax
    from jax.experimental.shard_map import shard_map as _shard_map  # type: ignore[no-redef]

DEFAULT_CHUNK = 64
"""Variants per chunk on a CPU: the state of a (540, 64) chunk stays in L2 (32 and 128 ran slower)."""
LANES = 16
"""Chunk widths are multiples of this many variants: the float32 lanes of an AVX-512 register (and two
AVX2 registers).  A chunk narrower than a register leaves some variants to remainder (scalar or masked)
code, which rounds differently from the vector body; with whole registers every variant takes the same
instructions, so its result does not depend on its neighbours, its position or the batch size."""


def platform_chunk(batch: int, n_devices: int, platform: str | None = None) -> int:
    """Variants per chunk for the platform: DEFAULT_CHUNK on a CPU; on a GPU all of a device's variants at
    once (a GPU wants the widest arrays; chunks one after another would leave it idle)."""
    platform = platform or jax.default_backend()
    return DEFAULT_CHUNK if platform == "cpu" else max(1, -(-batch // n_devices))


def variant_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'variants' over the given (default: all) devices."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("variants",))


def chunk_layout(batch: int, chunk: int, n_devices: int) -> tuple[int, int]:
    """(chunk size, number of chunks) covering ``batch`` variants, chunks divisible by devices.

    Each device gets the fewest chunks of at most ``chunk`` variants that hold its share, all of one
    size: 176 variants on 2 devices with ``chunk`` 64 run as 4 chunks of 48 (192 simulated), not of 64
    (256), 1.36× faster (``benchmarks/chunk_width.py``). The chunk size is a multiple of :data:`LANES`
    (padding variants repeat the last one).
    """
    share = -(-batch // n_devices)
    per_device = -(-share // max(1, min(chunk, share)))
    size = -(-share // per_device)
    return -(-size // LANES) * LANES, per_device * n_devices


def to_chunks(p: ModelParams, chunk: int, chunks: int, dtype) -> ModelParams:
    """Leaves (B,) → (chunks, chunk), padded by repeating the last variant."""
    total = chunk * chunks

    def f(x):
        x = jnp.ravel(jnp.asarray(x, dtype))  # a scalar leaf pads to all variants alike
        return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (total - x.size,))]).reshape(chunks, chunk)

    return jax.tree_util.tree_map(f, p)


def initial_chunks(model: ChainModel, chunk: int, chunks: int, sections: int, dtype) -> ChainState:
    """The rest state of every chunk, leaves with a leading (chunks,) axis."""
    one = initial_state(model, chunk, sections, dtype, link_axis=0)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (chunks,) + x.shape), one)


def sharded_records(model: ChainModel, cfg: StepperConfig, ts: TimeStep, p: ModelParams, batch: int,
                    samples: int, dtype, mesh: Mesh) -> jax.Array:
    """Tracked-link acceleration (samples, B) of a few variants laid out (variants, segments), the B
    variants split evenly over the mesh's devices (one device, or B not divisible: all on one).

    A batch too small for chunks (a fit's eight runs) vectorises along the chain; on one CPU device it
    keeps one core busy. Split over two (one per core), 8 and 16 variants of the full chain in float64
    with two extensions ran 1.4–2.2× faster, 32 variants 1.1× (``benchmarks/chunk_width.py``).

    Args:
        cfg: link_axis 1; p: leaves shaped (B, 1).
    """
    devices = mesh.devices.size
    if devices == 1 or batch % devices:
        return simulate_records(model, cfg, ts, p, batch, samples, dtype)["accel_m_s2"]

    def local(q):
        return simulate_records(model, cfg, ts, q, batch // devices, samples, dtype)["accel_m_s2"]

    # check_vma off: the rest state is built inside, the same on every device, then varies with q
    return _shard_map(local, mesh=mesh, in_specs=(PartitionSpec("variants"),),
                      out_specs=PartitionSpec(None, "variants"), check_vma=False)(p)


@functools.lru_cache(maxsize=64)
def chunked_advance(model: ChainModel, cfg: StepperConfig, blocks: int, mesh: Mesh):
    """A jitted fn(time_step, p_chunks, state_chunks, first_sample) → (state_chunks, outputs).

    The :class:`~jaxchain.stepper.TimeStep` is an argument (replicated on every device), so a new step
    reuses the compiled code. Outputs have leaves of shape (chunks, blocks, chunk) (fields:
    (chunks, frames, n, chunk)).
    """
    assert cfg.link_axis == 0

    def local(ts: TimeStep, p, st, k0):
        return jax.lax.map(lambda a: advance(model, cfg, ts, a[0], a[1], k0, blocks), (p, st))

    spec, replicated = PartitionSpec("variants"), PartitionSpec()
    fn = _shard_map(local, mesh=mesh, in_specs=(replicated, spec, spec, replicated), out_specs=spec)
    sharding = NamedSharding(mesh, spec)
    return jax.jit(fn, in_shardings=(None, sharding, sharding, None), out_shardings=sharding)

"""Device set-up shared by the long commands (fits, close loop, benchmarks): one JAX CPU device per core.

XLA splits a sharded computation over the CPU only when the process asks for
several host devices, and only before JAX starts its CPU backend; the
commands call :func:`ensure_host_devices` first thing.
"""

from __future__ import annotations

import os
from pathlib import Path


def _host_device_flag() -> str:
    return f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"


def _has_avx512() -> bool:
    try:
        return "avx512f" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def ensure_host_devices() -> bool:
    """Ask XLA for one CPU device per core (XLA_FLAGS), if JAX's backend has not started yet.

    On an AVX-512 CPU it also asks for 512-bit vectors (``--xla_cpu_prefer_vector_width=512``;
    XLA's default is 256): the stepper's per-link arithmetic, variants innermost, ran
    1.26x faster per core with them. Flags already in XLA_FLAGS are left as they are.

    Returns True when the device count is (now) in effect for this process's CPU backend.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return True
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False  # too late: the CPU backend exists already
    except (ImportError, AttributeError):  # pragma: no cover - private API moved
        pass
    extra = [_host_device_flag()]
    if "xla_cpu_prefer_vector_width" not in flags and _has_avx512():
        extra.append("--xla_cpu_prefer_vector_width=512")
    os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()
    return True


def spread_over_devices(batch):
    """A batch (S, ...) as a JAX array split over all devices along S when S divides evenly
    (e.g. two CPU devices, one per core, after :func:`ensure_host_devices`); else on one device."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    if len(devices) == 1 or batch.shape[0] % len(devices):
        return jnp.asarray(batch)
    return jax.device_put(batch, NamedSharding(Mesh(np.array(devices), ("starts",)), PartitionSpec("starts")))

"""Device set-up shared by the long commands (fits, close loop, benchmarks): one JAX CPU device per core.

XLA splits a sharded computation over the CPU only when the process asks for
several host devices, and only before JAX starts its CPU backend; the
commands call :func:`ensure_host_devices` first thing.
"""

from __future__ import annotations

import os


def _host_device_flag() -> str:
    return f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"


def ensure_host_devices() -> bool:
    """Ask XLA for one CPU device per core (XLA_FLAGS), if JAX's backend has not started yet.

    Returns True when the flag is (now) in effect for this process's CPU backend.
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
    os.environ["XLA_FLAGS"] = (flags + " " + _host_device_flag()).strip()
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

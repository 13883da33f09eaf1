"""Several processes (hosts) with ``jax.distributed``: start-up, process-local data, barriers.

JAX runs one process per host (multi-controller): every process runs the same
program, sees its own *local* devices, and a global mesh spans the devices of
all.  A sweep gives each process its own chunks on its local devices
(:mod:`jaxchain.sweep`); an ensemble over the global mesh gathers its results
with :func:`to_host`, never with ``np.asarray`` on an array other processes
hold parts of.  On CPU the processes talk through gloo (jax's default CPU
collectives), so two processes on one machine behave like two hosts.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from . import checks
from .errors import InputError

ENV = {"coordinator": "JAXCHAIN_COORDINATOR", "num_processes": "JAXCHAIN_NUM_PROCESSES",
       "process_id": "JAXCHAIN_PROCESS_ID"}
"""Environment variables read when the options are not given."""


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Join the processes of a multi-host run; returns whether there are several.

    Args:
        coordinator: ``HOST:PORT`` of process 0 (the same on every process), or ``"auto"``
            to let ``jax.distributed.initialize()`` read a cluster scheduler's variables
            (SLURM, Open MPI, Kubernetes, Cloud TPU); default ``$JAXCHAIN_COORDINATOR``;
            neither: a single process, nothing to do.
        num_processes: how many processes take part (default ``$JAXCHAIN_NUM_PROCESSES``).
        process_id: this process's index, 0 … num_processes − 1 (default ``$JAXCHAIN_PROCESS_ID``).

    Must run before any JAX computation.

    Raises:
        InputError: an option missing or out of range.
    """
    coordinator = coordinator or os.environ.get(ENV["coordinator"])
    if not coordinator:
        return False
    if coordinator == "auto":
        jax.distributed.initialize()
        return jax.process_count() > 1
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError("--coordinator", f"expected HOST:PORT of process 0 (port 1 … 65535), got {coordinator!r}")
    n = checks.whole("--num-processes", _given("num_processes", num_processes), low=1)
    i = checks.whole("--process-id", _given("process_id", process_id), low=0, high=n - 1)
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=n, process_id=i)
    return n > 1


def _given(name: str, value: int | None) -> int | str:
    given = value if value is not None else os.environ.get(ENV[name])
    if given is None:
        raise InputError(f"--{name.replace('_', '-')}", f"needed with --coordinator (or set ${ENV[name]})")
    return given


def is_main() -> bool:
    """Whether this is process 0, the one that writes what is written once."""
    return jax.process_index() == 0


def my_share(items: list[int]) -> list[int]:
    """This process's share of ``items`` (round robin over the processes)."""
    return items[jax.process_index()::jax.process_count()]


def barrier(name: str) -> None:
    """Wait until every process got here (a no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def to_host(x) -> np.ndarray:
    """A whole array on this host: the value itself, or gathered from every process holding a part."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def global_array(x: np.ndarray, sharding) -> jax.Array:
    """A host array (the same on every process) laid out on ``sharding``, each process filling its own shards."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

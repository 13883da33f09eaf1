"""The named, timed stages of a long fit: announced as they start where progress is shown, and their seconds kept.

A progress bar covers a loop of iterations; between the bars a faithful fit spends minutes in single
batched simulations (the step-convergence rungs, a first Jacobian, the finer step's check).  A
:class:`StageClock` names each as it starts, so a user sees which fidelity is running, and records
its wall time for the report (``stage_s``), so that where the time goes is measured, not guessed.
"""

from __future__ import annotations

import contextlib
import sys
import time

from tqdm.auto import tqdm


class StageClock:
    """Seconds per named stage, announced on stderr when ``progress`` is on.

    Args:
        label: what runs them (e.g. ``"fit rail A · fine K=1 dt=5e-05s float64"``), the announcement's prefix.
        progress: announce each stage as it starts.
    """

    def __init__(self, label: str, progress: bool):
        self.label, self.progress = label, progress
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def stage(self, name: str):
        """Time the block as stage ``name`` (seconds add up where a name recurs)."""
        if self.progress:
            tqdm.write(f"{self.label} · {name} …", file=sys.stderr)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

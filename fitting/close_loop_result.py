"""The close loop's result as a typed report (written by :mod:`fitting.close_loop_report`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from .friction import RailRuns


@dataclasses.dataclass
class CloseLoopReport:
    """What :func:`fitting.close_loop.close_loop` found.

    Attributes:
        dataset: the rig's name.
        baseline, final: ``hysteresis_rmse_N`` and ``spectral_error_db`` of the base and the
            extended model (``None`` where the dataset has no hysteresis tests or no runs).
        effects: the added effects, each ``name``, ``params`` (SI, fields of EffectParams),
            ``evidence``, ``criterion_gain`` (the BIC gain, :mod:`fitting.select`).
        rejected: the candidates not added, in the same form.
        unexplained: the residual lines no effect explains (:meth:`fitting.run_residuals.LineGroup.to_json`).
        fitted: the final model: ``material`` (paper units), ``effects``, ``effect_params`` (SI)
            and ``friction`` per rail.
        per_run_before_db, per_run_after_db: the weighted RMS dB error of every run.
        timings_s: wall time per phase.
        data: the prepared runs per rail, residual_before, residual_after: the simulated PSD per
            rail (B, F) of the base and the final model — for the figures, not in report.json.
    """

    dataset: str
    baseline: dict[str, float | None] = dataclasses.field(
        default_factory=lambda: {"hysteresis_rmse_N": None, "spectral_error_db": None})
    final: dict[str, float | None] = dataclasses.field(
        default_factory=lambda: {"hysteresis_rmse_N": None, "spectral_error_db": None})
    effects: list[dict] = dataclasses.field(default_factory=list)
    rejected: list[dict] = dataclasses.field(default_factory=list)
    unexplained: list[dict] = dataclasses.field(default_factory=list)
    fitted: dict = dataclasses.field(default_factory=dict)
    per_run_before_db: dict[str, float] = dataclasses.field(default_factory=dict)
    per_run_after_db: dict[str, float] = dataclasses.field(default_factory=dict)
    timings_s: dict[str, float] = dataclasses.field(default_factory=dict)
    data: dict[str, RailRuns] = dataclasses.field(default_factory=dict)
    residual_before: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    residual_after: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """report.json: the report as issue 6 specifies it, plus rejected candidates, per-run errors
        (when there are runs) and phase times."""
        out = {k: getattr(self, k) for k in ("dataset", "baseline", "effects", "unexplained", "final", "fitted",
                                              "rejected")}
        if self.per_run_before_db:
            out |= {"per_run_before_db": self.per_run_before_db, "per_run_after_db": self.per_run_after_db}
        return out | {"timings_s": self.timings_s}

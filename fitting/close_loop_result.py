"""The close loop's result as a typed report (written by :mod:`fitting.close_loop_report`)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np

from jaxchain.errors import DatasetError
from jaxchain.params import DriveParams, EffectParams, ZenerParams, load_params

from .friction import RailRuns


@dataclasses.dataclass(frozen=True)
class KnownTruth:
    """The parameters a dataset was made with, where they are known (a virtual rig): the report then
    gives each run's error of the truth itself against the noisy records.

    Attributes:
        material, drive: SI; friction: (μ0, G, H) per rail; effects with effect_params: the
            switched-on model extensions.
    """

    material: ZenerParams
    drive: DriveParams
    friction: dict[str, tuple[float, float, float]]
    effects: frozenset[str] = frozenset()
    effect_params: EffectParams = EffectParams()


@dataclasses.dataclass
class CloseLoopReport:
    """What :func:`fitting.close_loop.close_loop` found.

    Attributes:
        dataset: the rig's name.
        baseline, final: ``hysteresis_rmse_N`` and ``spectral_error_db`` of the base and the
            extended model (``None`` where the dataset has no hysteresis tests or no runs).
        effects: the added effects, each ``name``, ``params`` (SI, fields of EffectParams),
            ``pm_2sigma`` (±2σ of the fitted ones, where the fit gives it), ``evidence``,
            ``criterion_gain`` (run effects: the BIC gain on the held-out runs, :mod:`fitting.select`;
            material effects: the held-out RMSE drop in %, :class:`fitting.select.HeldOutRule`), and for
            run effects ``fitted_runs``/``held_out_runs`` (runs, n_eff, BIC gain, error before and
            after) and ``predicted_lines``.
        rejected: the candidates not added, in the same form.
        unexplained: the residual lines no effect explains, seen in ≥ 3 runs
            (:meth:`fitting.run_residuals.LineGroup.to_json`, with their harmonics and sidebands, and
            ``above_faithful_db``: the measured level above the faithful model per run).
        weak_lines: the residual lines seen in fewer than 3 runs (or only in runs that cannot tell
            an order from a fixed line).
        negative_lines: lines the model has and the data lack (model above measured).
        coarse_model_lines: lines of the reduced model's residual that the faithful model does not
            show (its own error, not the rig's), with the level above the faithful model per run.
        band_misfit: broadband measured − model level per band (mean and RMS over the steady runs).
        material_residual: what the material phase leaves: RMSE against the noise and its signature
            (per rate, force level, cycle, branch, drift; :class:`fitting.material.ResidualAnalysis`).
        per_run: per run its error's kind (``bins``; ``band levels`` on stick–slip rails), before and
            after, the estimation floor (a perfect model's error from the Welch scatter alone) and
            the truth's own error where the truth is known.
        faithful_fit: per rail, the final stage's refit on the faithful model
            (:mod:`fitting.close_loop_faithful`): its unknowns, values, std, ±2σ, the reduced model's
            values and the reduced-minus-faithful difference, the model and step; empty without it.
        fitted: the final model: ``material`` (paper units), ``effects``, ``effect_params`` (SI)
            and ``friction`` per rail — the faithful fit's values where it ran, with
            ``friction_pm_2sigma`` and ``reporting_model`` per rail.
        per_run_before_db, per_run_after_db: the error of every run (dB; see ``per_run``).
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
    weak_lines: list[dict] = dataclasses.field(default_factory=list)
    negative_lines: list[dict] = dataclasses.field(default_factory=list)
    coarse_model_lines: list[dict] = dataclasses.field(default_factory=list)
    band_misfit: list[dict] = dataclasses.field(default_factory=list)
    material_residual: dict = dataclasses.field(default_factory=dict)
    per_run: list[dict] = dataclasses.field(default_factory=list)
    faithful_fit: dict = dataclasses.field(default_factory=dict)
    fitted: dict = dataclasses.field(default_factory=dict)
    per_run_before_db: dict[str, float] = dataclasses.field(default_factory=dict)
    per_run_after_db: dict[str, float] = dataclasses.field(default_factory=dict)
    timings_s: dict[str, float] = dataclasses.field(default_factory=dict)
    data: dict[str, RailRuns] = dataclasses.field(default_factory=dict)
    residual_before: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    residual_after: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """report.json: the report as issue 6 specifies it, plus rejected candidates, every residual
        section, per-run errors (when there are runs) and phase times."""
        out = {k: getattr(self, k) for k in ("dataset", "baseline", "effects", "unexplained", "final", "fitted",
                                              "rejected", "weak_lines", "negative_lines", "coarse_model_lines",
                                              "band_misfit", "material_residual", "per_run",
                                              "faithful_fit")}
        if self.per_run_before_db:
            out |= {"per_run_before_db": self.per_run_before_db, "per_run_after_db": self.per_run_after_db}
        return out | {"timings_s": self.timings_s}


HIDDEN_EFFECTS = {
    "maxwell2": ("maxwell2", {"k3_N_per_mm": ("maxwell2_k_N_per_m", 1e3),
                              "d3_Ns_per_mm": ("maxwell2_d_Ns_per_m", 1e3)}),
    "drive_ripple": ("drive_ripple", {"ratio": ("ripple_ratio", 1.0), "a": ("ripple_amplitude", 1.0)}),
    "fixed_line": ("fixed_ripple", {"f0_hz": ("fixed_ripple_hz", 1.0), "a": ("fixed_ripple_amplitude", 1.0)}),
    "pitch_pattern": ("pitch_pattern", {}),
}
"""hidden.toml's effect kinds (the shared datasets' generator) → the registry's effect and, per key, its
field (SI) and the factor from the generator's unit (a pitch pattern's ``eps``: :func:`hidden_effect_fields`)."""


def hidden_effect_fields(eff: dict, pitch_m: float, where: str = "[[effect]]") -> tuple[str, dict[str, float]]:
    """The registry's effect name and its fields (SI) of one hidden.toml ``[[effect]]`` table.

    A pitch pattern's ``eps`` (relative deviations in link order) becomes its Fourier fields
    (:func:`jaxchain.effects.pitch_pattern_fields`), reversed: the sprocket meets the links in falling
    index order.

    Raises:
        ValueError: naming the key and what was expected (the caller adds the file).
    """
    from jaxchain.effects import pitch_pattern_fields

    kind = eff.get("kind")
    if kind not in HIDDEN_EFFECTS:
        raise ValueError(f"{where}, kind: expected one of {', '.join(sorted(HIDDEN_EFFECTS))}, got {kind!r}")
    name, keys = HIDDEN_EFFECTS[kind]
    fields = {}
    for key, (field, factor) in keys.items():
        value = eff.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} ({kind}), {key}: expected a number, got {value!r}")
        fields[field] = float(value) * factor
    if kind == "pitch_pattern":
        eps = eff.get("eps")
        if not isinstance(eps, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in eps):
            raise ValueError(f"{where} ({kind}), eps: expected a list of numbers, got {eps!r}")
        fields |= pitch_pattern_fields(eps[::-1], pitch_m)
    return name, fields


def load_truth(path: str | Path, rails, pitch_m: float) -> KnownTruth:
    """The truth of a shared dataset: ``truth.toml`` (params.toml's format: material, drive, friction per
    rail) and ``hidden.toml`` beside it when present (``[[effect]]`` tables of :data:`HIDDEN_EFFECTS`).

    Args:
        path: truth.toml, or the folder holding it.
        rails: the rails the dataset's runs use; each needs a ``[friction.<rail>]`` table.
        pitch_m: the chain's pitch (m), which a pitch pattern's relative deviations scale.

    Raises:
        DatasetError: naming the file, the table or key, and what was expected.
    """
    path = Path(path)
    truth_file = path / "truth.toml" if path.is_dir() else path
    pset = load_params(truth_file)
    missing = sorted(set(rails) - set(pset.friction))
    if missing:
        raise DatasetError(truth_file, f"[friction.{missing[0]}]",
                           f"missing; expected μ0, G, H of every rail the runs use ({', '.join(sorted(rails))})")
    friction = {r: (float(f.mu0), float(f.G_s_per_m), float(f.H_m_per_N)) for r, f in pset.friction.items()}
    hidden_file = truth_file.parent / "hidden.toml"
    effects: set[str] = set()
    fields: dict[str, float] = {}
    if hidden_file.exists():
        try:
            doc = tomllib.loads(hidden_file.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(hidden_file, None, f"not valid TOML: {exc}") from None
        for i, eff in enumerate(doc.get("effect", [])):
            try:
                name, values = hidden_effect_fields(eff if isinstance(eff, dict) else {}, pitch_m,
                                                    f"[[effect]] {i + 1}")
            except ValueError as exc:
                where, _, what = str(exc).partition(": ")
                raise DatasetError(hidden_file, where, what) from None
            fields |= values
            effects.add(name)
    return KnownTruth(pset.material, pset.drive, friction, frozenset(effects), EffectParams(**fields))

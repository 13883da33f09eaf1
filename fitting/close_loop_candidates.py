"""The candidates of close-loop's run phase: which catalog effect the residual lines point to.

:func:`candidates_from_residual` reads the residual's line groups (:mod:`fitting.run_residuals`)
against the registry's signatures; each :class:`Candidate` carries the parameters read off the
lines (held), its starts and the runs that are its evidence. :class:`RunModel` is the run-side
model a candidate extends.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxchain.effects import REGISTRY
from jaxchain.params import DriveParams, EffectParams, ZenerParams

from .friction import ModelSpec
from .run_residuals import LineGroup

SIGNATURES = {name: effect.signature for name, effect in REGISTRY.items() if effect.in_catalog}
"""The residual signature that points to each catalog effect (:data:`jaxchain.effects.REGISTRY`)."""


LOW_SPEED_M_S = 0.08
"""Runs at or below this speed are the stribeck signature's evidence."""


@dataclasses.dataclass(frozen=True)
class Candidate:
    """An effect the residual points to, with what is read off the residual.

    Attributes:
        name: catalog effect; unknowns: its fitted parameters; held: its parameters read off the lines.
        starts: (S, len(unknowns)) starting values; evidence: why; score: rank (larger first).
        slow_runs: fit it on the slow runs (stribeck), whose records are stick–slip:
            derivative-free on band statistics (:func:`fitting.friction.grid_search`),
            from the first start over ±``span``.
        span: the grid search's full width per unknown.
        fit_runs: the runs whose residual points to it (its evidence): it is fitted on those of them
            the speed rule admits and judged on every other steady run (:func:`split_runs`).
    """

    name: str
    unknowns: tuple[str, ...]
    held: dict
    starts: np.ndarray
    evidence: str
    score: float
    slow_runs: bool = False
    span: tuple[float, ...] = ()
    fit_runs: tuple[str, ...] = ()


def candidate_of(name: str, held: dict, evidence: str, score: float, fit_runs=()) -> Candidate:
    """A candidate of a registered effect: its fitted parameters, starts and fit kind from
    :data:`jaxchain.effects.REGISTRY`, ``held`` read off the residual, ``fit_runs`` its evidence."""
    e = REGISTRY[name]
    if set(held) != set(e.held):
        raise ValueError(f"{name} holds {list(e.held)} read off the residual, got {sorted(held)}")
    return Candidate(name, e.fitted, held, np.array(e.starts, float), evidence, score, e.slow_runs, e.span,
                     tuple(fit_runs))


def _order_is_multiple(order: float, step: float, tolerance: float) -> bool:
    """order ≈ k·step, k ≥ 1, within ``tolerance`` (relative to the order)."""
    k = round(order / step)
    return k >= 1 and abs(order - k * step) <= tolerance * order


def candidates_from_residual(groups: list[LineGroup], runs: dict, low_speed_excess_db: dict[str, float],
                             harmonic_excess_db: dict[str, float], min_strength_db: float,
                             resolution_hz: float) -> list[Candidate]:
    """Rank run-side catalog effects by the signatures (:data:`SIGNATURES`) in the residual.

    ``groups``: the residual lines followed across runs; ``low_speed_excess_db``:
    broadband excess of the slow runs; ``harmonic_excess_db``: median excess at
    the integer meshing harmonics of each run. An order is read as a multiple
    of k·step within max(1 %, 1.5 frequency bins).
    """
    out: dict[str, Candidate] = {}

    def offer(c: Candidate):
        if c.name not in out or out[c.name].score < c.score:
            out[c.name] = c

    teeth = {runs[rid].teeth for g in groups for rid in g.run_ids}
    for g in groups:
        if g.kind != "order" or g.order is None or len(g.lines) < 2 or g.strength_db < min_strength_db:
            continue
        score = g.strength_db * len(g.lines)
        tol = max(0.01, 1.5 * resolution_hz / g.frequency_hz)
        if g.family == "sprocket" and not all(_order_is_multiple(g.order, z, tol) for z in teeth):
            offer(candidate_of("drive_ripple", {"ripple_ratio": g.order}, g.describe(), score, g.run_ids))
        elif g.family == "meshing":
            if _order_is_multiple(g.order, 1.0, tol):
                continue  # the integer harmonics: judged together below
            # the cavities whose k/c lies nearest (a low line's tolerance can admit several c)
            order = g.order
            fits = [c for c in range(2, 9) if _order_is_multiple(order, 1.0 / c, tol)]
            if fits:
                c = min(fits, key=lambda c: abs(order * c - round(order * c)) / c)
                offer(candidate_of("pitch_pattern", {"pitch_cavities": float(c)}, g.describe(), score, g.run_ids))
    raised = {rid: e for rid, e in harmonic_excess_db.items() if e > min_strength_db / 2}
    if len(raised) >= 2:
        evidence = ("the integer meshing harmonics stand above the model (median over 2·f_z, 3·f_z, …): "
                    + ", ".join(f"{r} +{e:.1f} dB" for r, e in raised.items()))
        offer(candidate_of("meshing_impact", {}, evidence, sum(raised.values()) * 3, tuple(raised)))
    slow = {rid: e for rid, e in low_speed_excess_db.items() if e > 3.0}
    if len(slow) >= 2:
        evidence = "slow runs above the model, broadband: " + ", ".join(f"{r} +{e:.1f} dB" for r, e in slow.items())
        offer(candidate_of("stribeck", {}, evidence, sum(slow.values()) * 3, tuple(slow)))
    return sorted(out.values(), key=lambda c: -c.score)


@dataclasses.dataclass
class RunModel:
    """The current run-side model: fixed friction per rail, switched-on effects and their parameters."""

    material: ZenerParams
    drive: DriveParams
    friction: dict[str, tuple[float, float, float]]
    effects: frozenset[str]
    effect_params: EffectParams

    def spec(self, rail: str, names: tuple[str, ...] = (), extra: frozenset[str] = frozenset(),
             held: dict | None = None) -> ModelSpec:
        fx = dataclasses.replace(self.effect_params, **(held or {}))
        return ModelSpec(self.material, self.drive, self.friction[rail], self.effects | extra, fx, names)


def candidate_json(c: Candidate) -> dict:
    return dataclasses.asdict(c) | {"starts": np.asarray(c.starts).tolist(), "span": list(c.span)}


def candidate_from_json(doc: dict) -> Candidate:
    fields: dict[str, Any] = doc | {"unknowns": tuple(doc["unknowns"]), "starts": np.asarray(doc["starts"], float),
                                    "span": tuple(doc["span"]), "fit_runs": tuple(doc.get("fit_runs", ()))}
    return Candidate(**fields)

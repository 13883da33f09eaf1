"""A line fixed in Hz, kept out of the reported parameters by a nuisance drive ripple at its frequency.

A line at a fixed frequency whatever the speed is locked to no order, so no catalog effect explains
it and the close loop reports it unexplained. Masking its bins (:func:`fitting.close_loop_residuals.without_lines`)
is not enough when its source drives the chain: on rig-twofold the 43 Hz line's source raises the
spectrum broadband above 50 Hz, and with it left out of the model the faithful fit moved rail A's H
to −1.0·10⁻⁴ m/N (truth 2.2·10⁻⁴) and the pitch pattern's amplitude +47 % to make up for it (at the
truth, the masked cost was 276.8 without a ripple at 43 Hz, 20.3 with one).

So before the faithful fit the strongest fixed group is offered as a **nuisance**: a drive speed
ripple at its frequency (``fixed_ripple``, outside the catalog), its amplitude matched to the line on
the faithful model. It is kept only where it explains the data *away from* the line: the cost of the
masked bins (every fixed line and its companions left out) must fall by more than the selection's
BIC gain. A line of another source (a sensor's hum, an external vibration) predicts nothing there,
so it stays masked. A kept nuisance's amplitude is fitted with the lead rail's friction; the line
is still reported unexplained, with what reproduced it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxchain.params import EffectParams

from .close_loop_candidates import RunModel
from .close_loop_residuals import fixed_line_bins, line_mask, without_lines
from .friction import RailRuns, RailSimulator
from .run_residuals import LineGroup
from .spectra import spectral_residuals

NUISANCE = "fixed_ripple"
"""The nuisance effect (:data:`jaxchain.effects.REGISTRY`): a drive speed ripple at a fixed frequency."""
TRIAL_AMPLITUDE = 2e-3
"""The ripple amplitude (relative to the speed) simulated to read the line's response off the faithful model."""


def fixed_group_json(g: LineGroup) -> dict:
    """A fixed-frequency group as the close loop saves it: its report entry, with the rank ``score``
    (strength × runs), its ``lines`` (run id, Hz) and the ``bins`` it masks (its companions' too)."""
    return g.to_json() | {"score": g.strength_db * len(g.lines),
                          "lines": [[line.run_id, line.frequency_hz] for line in g.lines],
                          "bins": [list(x) for x in fixed_line_bins([g])]}


def strongest_fixed_group(groups: list[dict]) -> dict | None:
    """The fixed-frequency group (:func:`fixed_group_json`) of the highest score, or None."""
    return max(groups, key=lambda g: g["score"]) if groups else None


def with_ripple(m: RunModel, frequency_hz: float, amplitude: float) -> RunModel:
    """The run model with the nuisance ripple switched on."""
    fx = dataclasses.replace(m.effect_params, fixed_ripple_hz=frequency_hz, fixed_ripple_amplitude=amplitude)
    return dataclasses.replace(m, effects=m.effects | {NUISANCE}, effect_params=fx)


def without_ripple(m: RunModel) -> RunModel:
    """The run model with the nuisance switched off: its catalog effects."""
    fx = dataclasses.replace(m.effect_params, fixed_ripple_amplitude=EffectParams().fixed_ripple_amplitude)
    return dataclasses.replace(m, effects=m.effects - {NUISANCE}, effect_params=fx)


def offer_nuisance(fine_model, data: RailRuns, current: RunModel, group: dict, fixed_bins: list[tuple[str, float]],
                   min_gain: float) -> dict:
    """Match a ripple at the group's frequency to its line on the faithful model; keep it if it explains
    the masked bins.

    Args:
        data: the lead rail's runs of its gradient fit (unmasked).
        group: the strongest fixed group (:func:`strongest_fixed_group`).
        fixed_bins: every fixed line and companion of the last round (the masked bins).
        min_gain: the cost drop on the masked bins a kept nuisance must make (the selection's BIC gain).

    Returns:
        JSON-able: frequency_hz, amplitude (the start of its fit), the masked cost without and with it,
        the runs whose line it was matched to and ``kept``.
    """
    f0 = float(group["frequency_hz"])
    spec = with_ripple(current, f0, 0.0).spec(data.rail, ("fixed_ripple_amplitude",))
    span = np.array([[0.0], [50 * TRIAL_AMPLITUDE]])
    sim = RailSimulator(fine_model, data, spec, span, float64=True)
    base, trial = sim.spectra(np.array([[0.0], [TRIAL_AMPLITUDE]]))
    near = line_mask(data, [tuple(x) for x in group["lines"]])  # the line's bins in each run

    def line_power(psd):  # (B,)
        return np.sum(np.where(near, psd, 0.0), axis=1)

    excess = line_power(data.psd) - line_power(base)
    response = line_power(trial) - line_power(base)
    seen = (excess > 0) & (response > 0)
    # the line's power grows as the amplitude squared: the median over the runs that show it
    amplitude = TRIAL_AMPLITUDE * float(np.sqrt(np.median(excess[seen] / response[seen]))) if seen.any() else 0.0
    masked = without_lines(data, fixed_bins)
    cost = lambda psd: float(np.sum(np.asarray(  # noqa: E731
        spectral_residuals(psd, masked.db, masked.noise, masked.weights)) ** 2))
    matched = sim.spectra(np.array([[amplitude]]))[0] if amplitude > 0 else base
    without, with_ = cost(base), cost(matched)
    return {"frequency_hz": f0, "amplitude": amplitude, "masked_cost_without": without, "masked_cost_with": with_,
            "runs_with_line": [r.run_id for r, s in zip(data.runs, seen) if s],
            "kept": bool(amplitude > 0 and without - with_ > min_gain)}

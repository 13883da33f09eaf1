"""What the close loop's final model leaves in the runs' spectra, beyond its lines.

* **Negative lines**: peaks where the model stands above the data (a line the
  model has and the record lacks), followed across runs like the lines.
* **Broadband misfit by band**: measured − model level, mean over each band
  of :data:`fitting.friction.STAT_BANDS`, per run.
* **The estimation floor**: the error a perfect model would make against a
  Welch estimate, from the estimate's scatter alone (its degrees of freedom).
* **The faithful model's verdict** on a line (:func:`faithful_verdict`): a line
  the reduced model alone produces is its own error, not the rig's.
* **Fixed lines' bins** (:func:`fixed_line_bins`, :func:`without_lines`): left
  out of the candidates' fits and judgements, since no catalog effect explains
  a line fixed in Hz.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import polygamma

from jaxchain.rig import Rig

from .friction import STAT_BANDS, RailRuns
from .run_residuals import LineGroup, attach_companions, find_lines, group_lines, residual_db
from .select import welch_dof
from .spectra import SEGMENT_S


def line_groups(rig: Rig, data: RailRuns, resid_db: np.ndarray, above_floor_db: np.ndarray, band,
                strength_db: float) -> list[LineGroup]:
    """Peaks of ``resid_db`` (B, F) that stand ``above_floor_db`` (B, F) high enough, followed across
    runs, with their harmonics and sidebands attached (:mod:`fitting.run_residuals`)."""
    lines = find_lines(data.frequency_Hz, resid_db, above_floor_db, [r.run_id for r in data.runs], band,
                       min_strength_db=strength_db)
    runs, resolution = {r.run_id: r for r in data.runs}, float(data.frequency_Hz[1])
    return attach_companions(group_lines(lines, runs, rig, resolution), runs, rig, resolution)


def negative_lines(rig: Rig, data: RailRuns, psd: np.ndarray, band, strength_db: float) -> list[LineGroup]:
    """Lines of the model (PSD (B, F)) that the data lack: model − measured peaks, the model's
    level ≥ 6 dB above the floor."""
    above_model = 10 * np.log10(psd / data.noise[:, None] + 1.0)
    return line_groups(rig, data, -residual_db(data.psd, psd, data.noise), above_model, band, strength_db)


def band_misfit(data: RailRuns, psd: np.ndarray) -> np.ndarray:
    """Mean measured − model level (dB, noise floor included) per run and band: (B, bands)."""
    f, r = data.frequency_Hz, residual_db(data.psd, psd, data.noise)
    return np.stack([r[:, (f >= lo) & (f < hi)].mean(axis=1) for lo, hi in STAT_BANDS], axis=1)


def estimation_floor_db(data: RailRuns, sample_rate_hz: float) -> float:
    """RMS dB scatter of a Welch PSD bin of the rail's records after run-in: 10/ln 10 · √ψ'(ν/2), ν the
    estimate's degrees of freedom (:func:`fitting.select.welch_dof`; log of χ²_ν/ν). What a perfect
    model's error against these records would be."""
    segment = int(round(SEGMENT_S * sample_rate_hz))
    nu = welch_dof(int(round((data.duration_s - data.run_in_s) * sample_rate_hz)), segment)
    return float(10 / math.log(10) * math.sqrt(polygamma(1, nu / 2)))


def faithful_verdict(group: LineGroup, data: RailRuns, psd_fine: dict[str, np.ndarray], min_runs: int = 3,
                     sign: float = 1.0) -> dict:
    """Whether a residual line of the reduced model is still there against the faithful model.

    In each of its runs the line survives when the measured level stands at least half the line's
    strength there above the faithful model's (best of ±1 bin). A followed line (order or fixed) must
    survive in ``min_runs`` runs, a single line in its run; otherwise it is the reduced model's error.
    ``sign`` −1: a negative line (model above the data) survives where the faithful model stands that
    high above the measured level (``above_faithful_db`` is then the faithful model above the data).

    Args:
        psd_fine: the faithful model's PSD (F,) of each run the line is in.
    """
    index = {r.run_id: i for i, r in enumerate(data.runs)}
    f = data.frequency_Hz
    seen = {}
    for line in group.lines:
        i, k = index[line.run_id], int(np.argmin(np.abs(f - line.frequency_hz)))
        near = slice(max(k - 1, 0), k + 2)
        fine_db = 10 * np.log10(psd_fine[line.run_id][near] + data.noise[i])
        seen[line.run_id] = float(np.max(sign * (data.db[i, near] - fine_db)))
    strength = {line.run_id: line.strength_db for line in group.lines}
    survives = [rid for rid, s in seen.items() if s >= 0.5 * strength[rid]]
    need = 1 if group.kind == "single" else min_runs
    return {"survives": len(survives) >= need, "above_faithful_db": seen}


FIXED_LINE_HALF_WIDTH_BINS = 2
"""Half width (bins) of the band a fixed line's Hann-windowed peak spreads over."""


def fixed_line_bins(groups: list[LineGroup]) -> list[tuple[str, float]]:
    """(run id, frequency Hz) of every line of the fixed-frequency groups and of their companions.

    A line fixed in Hz whatever the speed is locked to no order, so no catalog effect explains it
    (each one is locked to the chain's motion): left in, it weighs on every candidate's fit and
    judgement alike — an amplitude fitted to make up for its sidebands, a held-out gain diluted by
    it — so candidates are fitted and judged without its bins (:func:`without_lines`).
    """
    out = []
    for g in groups:
        if g.kind == "fixed":
            out += [(line.run_id, line.frequency_hz) for grp in (g, *(c for _, c in g.companions))
                    for line in grp.lines]
    return out


def line_mask(data: RailRuns, lines: list[tuple[str, float]],
              half_width_bins: int = FIXED_LINE_HALF_WIDTH_BINS) -> np.ndarray:
    """(B, F) true in ±``half_width_bins`` around each (run id, frequency Hz) of ``data``'s runs."""
    mask = np.zeros(data.weights.shape, bool)
    df = float(data.frequency_Hz[1] - data.frequency_Hz[0])
    row = {r.run_id: i for i, r in enumerate(data.runs)}
    for run_id, f in lines:
        if run_id in row:
            mask[row[run_id]] |= np.abs(data.frequency_Hz - f) <= (half_width_bins + 0.5) * df
    return mask


def without_lines(data: RailRuns, lines: list[tuple[str, float]],
                  half_width_bins: int = FIXED_LINE_HALF_WIDTH_BINS) -> RailRuns:
    """``data`` with zero weight in ±``half_width_bins`` around each (run id, frequency Hz) of its runs."""
    weights = np.where(line_mask(data, lines, half_width_bins), 0.0, np.asarray(data.weights, float))
    return dataclasses.replace(data, weights=weights)

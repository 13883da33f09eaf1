"""The time step by convergence: halve the stability step until the record's statistics stop moving.

The explicit stepper is *stable* at 0.9 of 2/ω_max (:func:`jaxchain.simulate.choose_time_step`), but
stable is not converged: on a stick–slip rail the slip events are resolved by the step, and at the
stability step the acceleration RMS of rig-baseline's v0.22_m50_B_z12 is 0.69 of the record's
(1.02 at a quarter of the step).  So the step a fit uses is the largest one at which halving it
changes the statistics the fit compares — the acceleration RMS after run-in and the band RMS levels
of :data:`STAT_BANDS` — by less than ``tolerance`` (5 %), on a short run of every variant.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .model import ChainModel
from .params import ModelParams
from .simulate import choose_time_step, run_model
from .spectra import hann, welch_effective_segments

STAT_BANDS = ((0.5, 5.0), (5.0, 15.0), (15.0, 30.0), (30.0, 60.0), (60.0, 100.0))
"""The frequency bands (Hz) of the statistics of a chaotic record, up to 100 Hz."""

TOLERANCE = 0.05
"""Largest relative change of any statistic on halving the step that counts as converged."""

SEGMENT_S = 2.048
"""Welch segment of the convergence statistics: 0.49 Hz bins, fine enough for the 0.5–5 Hz band."""


def record_statistics(accel: np.ndarray, sample_rate_hz: float, run_in_s: float,
                      bands=STAT_BANDS) -> tuple[np.ndarray, np.ndarray]:
    """RMS after run-in and the RMS in each band, with their standard errors, m/s².

    From Hann-windowed segments of :data:`SEGMENT_S` at 50 % overlap (Welch): a statistic is the
    square root of the mean segment power (all bins for the RMS, the band's bins for a band), its
    standard error the spread of the segment powers over the effective number of segments
    (:func:`jaxchain.spectra.welch_effective_segments`), carried through the square root.  The
    spread of a chaotic record's segments includes its slow modulation, so the error is the record's own.

    Args:
        accel: records, shape (T, B) (time first).

    Returns:
        (statistics, standard errors), each (B, 1 + len(bands)): column 0 the RMS, then one per band.
    """
    x = np.asarray(accel, float)[int(round(run_in_s * sample_rate_hz)):]
    n = min(len(x), int(round(SEGMENT_S * sample_rate_hz)))
    step = n // 2
    window = hann(n)
    starts = np.arange(0, len(x) - n + 1, step)
    seg = np.stack([x[s:s + n] for s in starts])  # (S, n, B)
    seg = seg - seg.mean(axis=1, keepdims=True)
    power = np.abs(np.fft.rfft(seg * window[None, :, None], axis=1)) ** 2 / np.sum(window**2) / n  # (S, F, B)
    power[:, 1:] *= 2.0  # one-sided: the bins' power sums to the mean square
    f = np.fft.rfftfreq(n, 1.0 / sample_rate_hz)
    per_seg = [power.sum(axis=1)] + [power[:, (f >= lo) & (f < hi)].sum(axis=1) for lo, hi in bands]
    p = np.stack(per_seg, axis=-1)  # (S, B, stats)
    mean = p.mean(axis=0)
    se = p.std(axis=0, ddof=1) / np.sqrt(welch_effective_segments(len(starts), window, step)) if len(starts) > 1 \
        else np.full_like(mean, np.inf)
    rms = np.sqrt(mean)
    return rms, se / (2 * np.maximum(rms, 1e-30))


@dataclasses.dataclass(frozen=True)
class StepConvergence:
    """Result of :func:`converged_time_step`.

    Attributes:
        dt_s: the chosen step, s.
        stability_dt_s: the stability rule's step (:func:`jaxchain.simulate.choose_time_step`), s.
        steps_s: the steps tried, (R,): the stability step halved R − 1 times.
        changes: per halving i → i + 1, the largest relative change of a statistic that exceeds
            its noise (twice the combined standard error), 0 if none does, (R − 1,).
        raw_changes: per halving, the largest relative change of any statistic, noise or not, (R − 1,).
        statistics, errors: (R, B, 1 + bands) of :func:`record_statistics` at each step.
        converged: whether a halving changed the statistics by less than the tolerance.
        reason: one line saying which step was chosen and why.
    """

    dt_s: float
    stability_dt_s: float
    steps_s: tuple[float, ...]
    changes: tuple[float, ...]
    raw_changes: tuple[float, ...]
    statistics: np.ndarray
    errors: np.ndarray
    converged: bool
    reason: str

    def to_json(self) -> dict:
        return {"dt_s": self.dt_s, "stability_dt_s": self.stability_dt_s, "steps_s": list(self.steps_s),
                "changes": list(self.changes), "raw_changes": list(self.raw_changes), "converged": self.converged,
                "reason": self.reason}


def significant_change(a, se_a, b, se_b) -> float:
    """The largest |a − b| / b among the statistics whose difference exceeds 2·sqrt(se_a² + se_b²); 0 if none."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-30)
    real = np.abs(a - b) > 2 * np.hypot(se_a, se_b)
    return float(np.max(np.where(real, rel, 0.0)))


def converged_time_step(model: ChainModel, p: ModelParams, *, duration_s: float, run_in_s: float,
                        tolerance: float = TOLERANCE, max_halvings: int = 3, effects: frozenset[str] = frozenset(),
                        float64: bool = False, start_dt_s: float | None = None) -> StepConvergence:
    """The largest step, from the stability step down by halving, whose halving moves no statistic by ≥ tolerance.

    Each rung simulates ``duration_s`` of every variant of ``p`` (leaves (B,)) from rest and compares
    :func:`record_statistics` after ``run_in_s`` with the rung above.  A difference within twice its
    standard error is the record's own variability (a chaotic record is another realisation at another
    step), not the step's; only larger ones count against the tolerance.  If no halving within
    ``max_halvings`` converges, the finest step is returned with ``converged`` false.  ``start_dt_s``:
    the step to halve from instead of ``p``'s stability step (a fit's, stable over its whole range).
    """
    fs = model.rig.sample_rate_hz
    dt0 = choose_time_step(model, p, start_dt_s)[0]
    samples = int(round(duration_s * fs))
    steps, stats, errs, changes, raw = [], [], [], [], []
    for i in range(max_halvings + 1):
        dt = dt0 / 2**i
        rec = run_model(model, p, duration_s, dt_s=None if i == 0 and start_dt_s is None else dt, float64=float64,
                        progress=False,
                        effects=effects).record
        s, e = record_statistics(rec.accel_m_s2.to_numpy().reshape(-1, samples).T, fs, run_in_s)
        steps.append(dt)
        stats.append(s)
        errs.append(e)
        if i == 0:
            continue
        changes.append(significant_change(stats[-2], errs[-2], stats[-1], errs[-1]))
        raw.append(float(np.max(np.abs(stats[-2] - stats[-1]) / np.maximum(stats[-1], 1e-30))))
        if changes[-1] < tolerance:
            chosen = steps[-2]
            why = (f"dt = {chosen:.3g} s: halving it changes the RMS and band levels by {100 * changes[-1]:.1f} % "
                   f"beyond their noise (< {100 * tolerance:g} %; {100 * raw[-1]:.1f} % with the noise)")
            if i > 1:
                why += (f"; the stability step {dt0:.3g} s is {2 ** (i - 1)}× coarser and moved them by "
                        f"{100 * changes[0]:.1f} %")
            return StepConvergence(chosen, dt0, tuple(steps), tuple(changes), tuple(raw), np.stack(stats),
                                   np.stack(errs), True, why)
    why = (f"dt = {steps[-1]:.3g} s, not converged: the last halving still changed the statistics by "
           f"{100 * changes[-1]:.1f} % beyond their noise (≥ {100 * tolerance:g} %)")
    return StepConvergence(steps[-1], dt0, tuple(steps), tuple(changes), tuple(raw), np.stack(stats),
                           np.stack(errs), False, why)

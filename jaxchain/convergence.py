"""The time step by convergence: halve the stability step until the record's statistics stop moving.

The explicit stepper is *stable* at 0.9 of 2/ω_max (:func:`jaxchain.simulate.choose_time_step`), but
stable is not converged: on a stick–slip rail the slip events are resolved by the step, and at the
stability step the acceleration RMS of rig-baseline's v0.22_m50_B_z12 is 0.69 of the record's
(1.02 at a quarter of the step).  So the step a fit uses is the largest one at which halving it
changes the statistics the fit compares — the acceleration RMS after run-in and the band RMS levels
of :data:`STAT_BANDS` — by less than ``tolerance`` (5 %), on a short run of every variant.

:func:`choose_step` is the rule ``simulate``, ``ensemble`` and the sweeps apply by default: a
:data:`PROBE_S` probe of the run (of an ensemble, of the few variants :func:`probe_variants` picks to
bound it), cached per configuration, or the stability step or a given one where asked.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from . import checks
from .errors import InputError, SimulationDiverged
from .linear import _batched_params, angular_frequency_bounds
from .model import ChainModel
from .params import ModelParams
from .simulate import batch_size, choose_time_step, run_model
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
                        float64: bool = False, start_dt_s: float | None = None,
                        progress: bool | None = False) -> StepConvergence:
    """The largest step, from the stability step down by halving, whose halving moves no statistic by ≥ tolerance.

    Each rung simulates ``duration_s`` of every variant of ``p`` (leaves (B,)) from rest and compares
    :func:`record_statistics` after ``run_in_s`` with the rung above.  A difference within twice its
    standard error is the record's own variability (a chaotic record is another realisation at another
    step), not the step's; only larger ones count against the tolerance.  If no halving within
    ``max_halvings`` converges, the finest step is returned with ``converged`` false.  ``start_dt_s``:
    the step to halve from instead of ``p``'s stability step (a fit's, stable over its whole range).
    ``progress``: the runs' progress bars (:func:`jaxchain.simulate.run_model`'s; None: for long runs).
    """
    fs = model.rig.sample_rate_hz
    dt0 = choose_time_step(model, p, start_dt_s)[0]
    samples = int(round(duration_s * fs))
    steps, stats, errs, changes, raw = [], [], [], [], []
    for i in range(max_halvings + 1):
        dt = dt0 / 2**i
        rec = run_model(model, p, duration_s, dt_s=None if i == 0 and start_dt_s is None else dt, float64=float64,
                        progress=progress, effects=effects).record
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


PROBE_S = 10.0
"""Longest probe run of :func:`choose_step`, s (the fit's); a shorter run is probed over its own length."""

PROBE_RUN_IN = 0.4
"""Fraction of the probe left out as run-in (4 s of 10 s, as in the fit)."""

MIN_PROBE_S = 7.0
"""Shortest run whose step is checked: three :data:`SEGMENT_S` Welch segments after the run-in give the
statistics a standard error; a shorter run keeps the stability step."""

MAX_HALVINGS = 3
"""Halvings :func:`choose_step` tries (rig-baseline's rail B at K = 1 needs a quarter of the stability step)."""

RULES = ("converged", "stable")
"""The named time-step rules; a number is a step in seconds."""


@dataclasses.dataclass(frozen=True)
class TimeStepChoice:
    """Which step a simulation used and why.

    Attributes:
        rule: 'converged', 'stable' or 'given' (a step in seconds was passed).
        dt_s: the step used, s.
        stability_dt_s: the stability rule's step (0.9 of 2/ω_max, whole steps per sample), s.
        reason: one line saying which step and why.
        convergence: the probe's :class:`StepConvergence` (rule 'converged' with a probe run), else None.
        probe_variants: the variants the probe simulated (indices into the batch).
    """

    rule: str
    dt_s: float
    stability_dt_s: float
    reason: str
    convergence: StepConvergence | None = None
    probe_variants: tuple[int, ...] = ()

    def to_json(self) -> dict:
        return {"rule": self.rule, "dt_s": self.dt_s, "stability_dt_s": self.stability_dt_s, "reason": self.reason,
                "probe_variants": list(self.probe_variants),
                "convergence": None if self.convergence is None else self.convergence.to_json()}


def parse_time_step(name: str, value: str | float, sample_rate_hz: float | None) -> str | float:
    """'converged', 'stable' or a step in s (a number or its text), checked as :func:`jaxchain.checks.time_step`
    (without ``sample_rate_hz``: only that it is positive).

    Raises:
        InputError: naming ``name``, for any other text or a step out of range.
    """
    if isinstance(value, str):
        if value in RULES:
            return value
        try:
            value = float(value)
        except ValueError:
            raise InputError(name, f"expected {' or '.join(map(repr, RULES))} or a step in s, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(name, f"expected {' or '.join(map(repr, RULES))} or a step in s, got {value!r}")
    if sample_rate_hz is None:
        return checks.number(name, value, low=0.0, low_open=True, unit="s")
    step = checks.time_step(name, value, sample_rate_hz)
    assert step is not None  # value is not None
    return step


def probe_variants(model: ChainModel, p: ModelParams) -> tuple[int, ...]:
    """The variants whose converged step bounds a batch's (leaves (B,)): at most four, in this order.

    The stiffest (highest ω_max bound: the smallest stability step), the fastest (the highest
    excitation frequencies) and, where the friction falls with speed (G < 0), of the variants with the
    steepest fall (the most stick–slip prone) the fastest and the heaviest loaded (the largest slip
    events).  A heuristic, not a proof: a variant between them may need a finer step.
    """
    q, _ = _batched_params(p)
    speed, load, gradient = q.run.speed_m_s, q.run.load_kg, q.friction.G_s_per_m
    picks = [int(np.argmax(angular_frequency_bounds(model, p))), int(np.argmax(speed))]
    if gradient.min() < 0:
        steepest = np.flatnonzero(gradient == gradient.min())
        picks += [int(steepest[np.argmax(speed[steepest])]), int(steepest[np.argmax(load[steepest])])]
    return tuple(dict.fromkeys(picks))


_PROBES: dict[tuple, tuple[StepConvergence | SimulationDiverged, tuple[int, ...]]] = {}
"""Probe results by configuration (model, parameter values, effects, precision, probe length)."""

_MAX_PROBES = 256


def _key(model: ChainModel, p: ModelParams, *rest) -> tuple:
    leaves, tree = jax.tree_util.tree_flatten(p)
    values = tuple((np.asarray(x).dtype.str, np.shape(x), np.asarray(x).tobytes()) for x in leaves)
    return (model, tree, values, *rest)


def choose_step(model: ChainModel, p: ModelParams, time_step: str | float, *, duration_s: float,
                effects: frozenset[str] = frozenset(), float64: bool = False,
                progress: bool | None = False) -> TimeStepChoice:
    """The step of a run of ``duration_s`` by the rule ``time_step`` ('converged', 'stable' or seconds).

    'converged': :func:`converged_time_step` on a probe of min(duration, :data:`PROBE_S`) after
    :data:`PROBE_RUN_IN` of it, of :func:`probe_variants` of the batch, halving the whole batch's
    stability step (so every variant is stable at the result); cached per configuration.  A run shorter
    than :data:`MIN_PROBE_S`, or a probe that diverges, keeps the stability step, and the reason says so.
    ``progress``: the probe runs' progress bars (None: for long runs).

    Raises:
        InputError: ``time_step`` is none of these (named 'time_step').
        UnstableTimeStepError: a given step beyond the stability limit.
    """
    rule = parse_time_step("time_step", time_step, model.rig.sample_rate_hz)
    stable = choose_time_step(model, p)[0]
    if not isinstance(rule, str):
        dt = choose_time_step(model, p, rule, "time_step")[0]
        return TimeStepChoice("given", dt, stable, f"dt = {dt:.3g} s: given (the stability step is {stable:.3g} s)")
    if rule == "stable":
        return TimeStepChoice("stable", stable, stable, f"dt = {stable:.3g} s: the stability step, as asked "
                                                        "(not checked for convergence)")
    probe_s = min(float(duration_s), PROBE_S)
    if probe_s < MIN_PROBE_S:
        return TimeStepChoice("converged", stable, stable,
                              f"dt = {stable:.3g} s: the stability step; a {duration_s:g} s run is too short to check "
                              f"its convergence (≥ {MIN_PROBE_S:g} s)")
    key = _key(model, p, frozenset(effects), bool(float64), probe_s)
    if key not in _PROBES:
        picks = probe_variants(model, p)
        sub = jax.tree_util.tree_map(lambda x: np.ravel(np.asarray(x))[list(picks)] if np.size(x) > 1 else x, p)
        try:
            found: StepConvergence | SimulationDiverged = converged_time_step(
                model, sub, duration_s=probe_s, run_in_s=PROBE_RUN_IN * probe_s, max_halvings=MAX_HALVINGS,
                effects=frozenset(effects), float64=float64, start_dt_s=stable, progress=progress)
        except SimulationDiverged as exc:
            found = exc
        if len(_PROBES) >= _MAX_PROBES:
            _PROBES.pop(next(iter(_PROBES)))
        _PROBES[key] = found, picks
    found, picks = _PROBES[key]
    if isinstance(found, SimulationDiverged):
        return TimeStepChoice("converged", stable, stable, f"dt = {stable:.3g} s: the stability step; the convergence "
                                                           f"probe diverged ({found})", None, picks)
    which = f" (probe: variants {', '.join(map(str, picks))})" if batch_size(p) > 1 else ""
    return TimeStepChoice("converged", found.dt_s, stable, found.reason + which, found, picks)

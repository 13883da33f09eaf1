"""A held line's source frequency, tuned until the faithful model puts the line where the records have it.

An effect that makes a line holds the field that places it (a drive ripple's order ``ripple_ratio``, a
fixed line's ``fixed_ripple_hz``): the close loop reads it off the residual spectra, whose Welch bins
are 0.5 Hz wide, and a gradient does not move it (:func:`fitting.close_loop_faithful.fitted_effect_names`).
That reading is not precise enough for the spectra the fit compares. On rig-example (rail A, its 8
fitted runs, the full chain) the order read off was 17.302 against the truth's 17.3, 1.5 mHz at
12.9 Hz; at the truth's other values it raises the cost from 15.2 to 17.8, and the friction fitted
with it came out with H +17 % and G −2.9 %, outside their ±2σ. A scan of the order at the fit was
smooth and had its minimum at 17.300 (costs 33.6 … 14.7 … 32.7 over 17.290 … 17.312). The line in a
record also sits off its source by what the chain does to it: the tracked link rides the chain, and on
rig-twofold a 43.0 Hz source appears at 43.00 Hz in the slow runs and up to 43.06 Hz at 0.22 m/s.

So the line is found in each simulated record and in each measured one by the same estimator
(:func:`zoom_line_hz`), and the source is moved by the median of their relative differences: what the
chain does to the line is in both records, and cancels. A line's frequency is proportional to the
field (an order of a base frequency, or Hz), so a relative difference moves the field by the same
fraction. One simulation of the runs per round; on rig-example one round from 17.3022 gives 17.2995.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxchain.effects import REGISTRY

from .close_loop_candidates import RunModel
from .close_loop_judge import LINE_HZ
from .friction import FRICTION_NAMES, RailRuns, RailSimulator
from .run_residuals import base_frequencies

TUNED_FIELDS = {"drive_ripple": "ripple_ratio", "fixed_ripple": "fixed_ripple_hz"}
"""Per effect, the held field that places its line, proportionally (a pitch pattern's cavities are a
whole number: not tuned)."""

TUNED_PHASES = {"pitch_pattern": "pitch_phase_rad"}
"""Per effect, the phase (rad) of its line's source, which the catalog would otherwise hold at 0."""

PHASE_PROBE_RAD = np.pi / 2
"""The phase step with which each run's line is seen to turn (its sense and whether it turns at all)."""

TURNING = np.pi / 4
"""A run's line counts for the phase only where a :data:`PHASE_PROBE_RAD` step turns it by more than this."""

ZOOM_PADDING = 32
"""Zero padding of the zoom FFT: its bins are 1/32 of the record's resolution 1/T."""

SEARCH_RESOLUTIONS = 5.0
"""A line is looked for within ± this many 1/T (T: the record after run-in) of where it is expected."""

TOLERANCE = 1e-5
"""A round that moves the field by less than this fraction ends the tuning."""


def zoom_line_hz(x: np.ndarray, sample_rate_hz: float, near_hz: float, search_hz: float) -> float:
    """Frequency (Hz) of the strongest line of record ``x`` (samples,) within ``near_hz`` ± ``search_hz``.

    The peak of the Hann-windowed, :data:`ZOOM_PADDING`-times zero-padded FFT of the whole record (its
    mean removed), refined by the vertex of a parabola through the log magnitudes of its bin and its
    two neighbours.
    """
    x = np.asarray(x, float) - np.mean(x)
    n = x.size * ZOOM_PADDING
    magnitude = np.abs(np.fft.rfft(x * np.hanning(x.size), n))
    f = np.fft.rfftfreq(n, 1.0 / sample_rate_hz)
    inside = np.flatnonzero(np.abs(f - near_hz) <= search_hz)
    k = int(np.clip(inside[np.argmax(magnitude[inside])], 1, f.size - 2))
    y0, y1, y2 = np.log(magnitude[k - 1:k + 2] + np.finfo(float).tiny)
    curvature = y0 - 2 * y1 + y2
    offset = 0.5 * (y0 - y2) / curvature if curvature < 0 else 0.0
    return float(f[k] + offset * (f[1] - f[0]))


def line_phasor(x: np.ndarray, sample_rate_hz: float, f_hz: float) -> complex:
    """Complex amplitude Σ w_n x_n e^{−2πi f t_n} of record ``x`` (samples,) at ``f_hz``, Hann window w."""
    x = np.asarray(x, float) - np.mean(x)
    t = np.arange(x.size) / sample_rate_hz
    return complex(np.sum(np.hanning(x.size) * x * np.exp(-2j * np.pi * f_hz * t)))


def after_run_in(data: RailRuns, simulated: np.ndarray, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(simulated, measured) records after run-in, cut to one length, and the search half-width
    :data:`SEARCH_RESOLUTIONS`/T (Hz); ``simulated`` (samples, C·B) from t = 0 as ``data.accel_m_s2``."""
    measured = data.accel_m_s2
    if measured is None:
        raise ValueError(f"rail {data.rail}: its records were not kept (RailRuns.accel_m_s2); a line cannot be "
                         "read off them")
    start = int(round(data.run_in_s * sample_rate_hz))
    n = min(simulated.shape[0], measured.shape[0])
    return simulated[start:n], measured[start:n], SEARCH_RESOLUTIONS * sample_rate_hz / (n - start)


def expected_line_hz(model, data: RailRuns, current: RunModel, effect: str) -> np.ndarray:
    """Where ``effect``'s line is in each run (B,) by its held fields (:data:`fitting.close_loop_judge.LINE_HZ`)."""
    held = {f: getattr(current.effect_params, f) for f in REGISTRY[effect].held}
    return np.array([LINE_HZ[effect](held, base_frequencies(r, model.rig)) for r in data.runs])


def line_shifts(data: RailRuns, simulated: np.ndarray, expected_hz: np.ndarray, sample_rate_hz: float) -> np.ndarray:
    """Per run, (f_record − f_model) / f_model of the line expected at ``expected_hz`` (B,), in the records
    after run-in; ``simulated`` (samples, B) from t = 0 as ``data.accel_m_s2``, (B,)."""
    simulated, measured, search = after_run_in(data, simulated, sample_rate_hz)
    shifts = []
    for b, f0 in enumerate(expected_hz):
        model_hz = zoom_line_hz(simulated[:, b], sample_rate_hz, f0, search)
        record_hz = zoom_line_hz(measured[:, b], sample_rate_hz, model_hz, search)
        shifts.append((record_hz - model_hz) / model_hz)
    return np.array(shifts)


def weighted_phase_mean(steps_rad: np.ndarray, weights: np.ndarray) -> tuple[float, float | None]:
    """The weighted circular mean of per-run phase steps (B,) and its standard deviation (rad).

    The mean is the angle of Σ w_b e^{iφ_b}. Its std is that of a weighted mean of the runs'
    deviations δ_b from it (wrapped to (−π, π]), taken as independent with one variance estimated from
    their scatter: σ² = Σ w_b² δ_b² / (Σ w_b)² · B/(B − 1). None for a single run (no scatter to tell).
    """
    steps, w = np.asarray(steps_rad, float), np.asarray(weights, float)
    mean = float(np.angle(np.sum(w * np.exp(1j * steps))))
    if steps.size < 2:
        return mean, None
    delta = np.angle(np.exp(1j * (steps - mean)))
    return mean, float(np.sqrt(np.sum(w**2 * delta**2) / np.sum(w) ** 2 * steps.size / (steps.size - 1)))


def tune_phase(model, data: RailRuns, current: RunModel, effect: str, field: str) -> tuple[float, dict]:
    """The phase ``field`` of ``effect``'s line source that turns each run's simulated line onto the recorded one.

    One simulation of the runs at the current phase φ0 and at φ0 + :data:`PHASE_PROBE_RAD`. Per run,
    at the simulated line's frequency (:func:`zoom_line_hz`, what the chain does to it included), the
    complex amplitudes X0, X1 of the two and Xr of the record after run-in: the line turns by
    arg(X1/X0) for the probe step (its sense), and the record lies arg(Xr/X0) from φ0's line. Runs whose
    line turns by less than :data:`TURNING` (another source dominates it) are left out; the others'
    phase steps are averaged as unit phasors weighted by |X0| (:func:`weighted_phase_mean`).

    Returns:
        (the tuned phase in (−π, π], a JSON-able record of it: the start, the runs used and their steps,
        and ``std_rad``, the std of the tuned phase from the runs' scatter, None from one run). The fit
        that holds the phase takes what that std passes on into its own
        (:func:`fitting.material_coupling.material_conditioning`).
    """
    fs = model.rig.sample_rate_hz
    start_phase = float(getattr(current.effect_params, field))
    theta = np.array(current.friction[data.rail], float)
    spec = current.spec(data.rail, FRICTION_NAMES + (field,))
    points = np.array([[*theta, start_phase], [*theta, start_phase + PHASE_PROBE_RAD]])
    span = np.vstack([np.append(theta * 1.05, np.pi), np.append(theta * 0.95, -np.pi)])
    simulated, measured, search = after_run_in(
        data, RailSimulator(model, data, spec, span, float64=True).records(points), fs)
    steps, weights, used = [], [], []
    for b, (run, expected) in enumerate(zip(data.runs, expected_line_hz(model, data, current, effect))):
        at, probe = simulated[:, b], simulated[:, len(data.runs) + b]
        f = zoom_line_hz(at, fs, expected, search)
        x0, x1, xr = (line_phasor(x, fs, f) for x in (at, probe, measured[:, b]))
        turn = np.angle(x1 / x0)
        if abs(turn) < TURNING:
            continue
        steps.append(np.angle(xr / x0) * np.sign(turn) * PHASE_PROBE_RAD / abs(turn))
        weights.append(abs(x0))
        used.append(run.run_id)
    if not steps:
        return start_phase, {"effect": effect, "field": field, "start": start_phase, "tuned": start_phase,
                             "std_rad": None, "runs": [], "note": "no run's line turns with the phase: held"}
    step, std = weighted_phase_mean(np.array(steps), np.array(weights))
    tuned = float(np.angle(np.exp(1j * (start_phase + step))))
    return tuned, {"effect": effect, "field": field, "start": start_phase, "tuned": tuned, "std_rad": std,
                   "runs": used, "run_steps_rad": dict(zip(used, map(float, steps))),
                   "run_weights": dict(zip(used, map(float, weights)))}


def tune_lines(model, data: RailRuns, current: RunModel, *, rounds: int = 2, log=print) -> tuple[RunModel, list[dict]]:
    """Tune the held line field of each of ``current``'s effects in :data:`TUNED_FIELDS` on ``model``.

    Args:
        model: the faithful chain model; data: the runs (with their records) whose lines are matched.
        rounds: at most this many simulations of the runs per field (each at the rail's current values,
            float64, at the model's stability step: a line's frequency does not need the converged one).

    Returns:
        (the run model with the tuned fields, one JSON-able record per field: its value before and after,
        each round's median shift and the last round's shift of every run).
    """
    records: list[dict] = []
    for effect, field in TUNED_FIELDS.items():
        if effect not in current.effects:
            continue
        theta = np.array(current.friction[data.rail], float)
        start = value = float(getattr(current.effect_params, field))
        shifts: list[float] = []
        for _ in range(rounds):
            spec = current.spec(data.rail, FRICTION_NAMES)
            sim = RailSimulator(model, data, spec, np.stack([theta * 1.05, theta * 0.95]), float64=True)
            expected = expected_line_hz(model, data, current, effect)
            per_run = line_shifts(data, sim.records(theta), expected, model.rig.sample_rate_hz)
            step = float(np.median(per_run))
            value *= 1.0 + step
            shifts.append(step)
            current = dataclasses.replace(
                current, effect_params=dataclasses.replace(current.effect_params, **{field: value}))
            if abs(step) < TOLERANCE:
                break
        log(f"phase 5: {effect}'s {field} tuned to the records' line on K={model.segment_links}: "
            f"{start:.6g} → {value:.6g} ({len(shifts)} simulation(s) of {len(data.runs)} runs)")
        records.append({"effect": effect, "field": field, "read_off": start, "tuned": value,
                        "round_shifts_relative": shifts,
                        "last_round_run_shifts_relative": dict(zip([r.run_id for r in data.runs],
                                                                   map(float, per_run)))})
    for effect, field in TUNED_PHASES.items():  # after the frequencies: a phase means nothing off frequency
        if effect not in current.effects:
            continue
        phase, record = tune_phase(model, data, current, effect, field)
        current = dataclasses.replace(current, effect_params=dataclasses.replace(current.effect_params,
                                                                                 **{field: phase}))
        log(f"phase 5: {effect}'s {field} tuned to the records' line on K={model.segment_links}: "
            f"{record['start']:.3f} → {phase:.3f}"
            + ("" if record["std_rad"] is None else f" ± {2 * record['std_rad']:.3f} (2σ)")
            + f" rad ({len(record['runs'])} of {len(data.runs)} runs)")
        records.append(record | {"read_off": record["start"]})
    return current, records

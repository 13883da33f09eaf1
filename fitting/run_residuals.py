"""Residual spectra of conveyor runs, their lines, and how each line moves across runs.

The residual of a run is the measured spectrum minus the model's (noise floor
included), in dB, after run-in. A *line* is a peak of that residual standing
``min_strength_db`` above its surroundings and above the measured noise floor.
A line is followed across runs of different speed and teeth:

* **order-locked** — it sits at the same multiple (order) of a base frequency
  of each run: the meshing frequency f_z = v/p, the sprocket rotation
  f_z/z, or the chain circulation v/L; orders are reported as decimals and,
  where one fits, as a simple fraction (f_z/2 … f_z/6);
* **fixed** — it sits at the same frequency in Hz whatever the speed;
* **single** — not followed: seen in fewer than ``min_runs`` runs (default 3), or only
  in runs that cannot tell the hypotheses apart (all at the same speed, or
  for an order all with the same base frequency).

The hypothesis that matches the line in the most runs wins; on a tie an order
of the meshing frequency goes first, then the sprocket, the circulation, and
a fixed frequency last. Three runs guard against the coincidences that
intermodulation lines produce between two runs.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import numpy as np
from scipy.signal import find_peaks

from jaxchain.rig import Rig, Run

FAMILIES = ("meshing", "sprocket", "circulation")
"""Base frequencies an order may refer to (see :func:`base_frequencies`)."""


def base_frequencies(run: Run, rig: Rig) -> dict[str, float]:
    """{family: Hz} of a run: meshing f_z = v/p, sprocket f_z/z, circulation v/L."""
    fz = run.speed_m_s / rig.pitch_m
    return {"meshing": fz, "sprocket": fz / run.teeth, "circulation": run.speed_m_s / (rig.links * rig.pitch_m)}


def residual_db(psd_meas: np.ndarray, psd_sim: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Measured minus simulated level (simulation with the noise floor), dB, shape (B, F)."""
    return 10 * np.log10(np.maximum(psd_meas, 1e-300)) - 10 * np.log10(psd_sim + noise[:, None])


@dataclasses.dataclass(frozen=True)
class ResidualLine:
    """A peak of one run's residual: frequency (Hz), strength above the model (dB), measured level above
    the floor (dB)."""

    run_id: str
    frequency_hz: float
    strength_db: float
    above_floor_db: float


@dataclasses.dataclass(frozen=True)
class LineGroup:
    """One line followed across runs.

    Attributes:
        kind: "order", "fixed" or "single".
        family: for an order, the base frequency it refers to (:data:`FAMILIES`).
        order: for an order, the multiple of the base frequency (median over the runs).
        fraction: a meshing order as a simple fraction "p/q" (q ≤ 6) where it is one within 1 %.
        frequency_hz: median frequency over the runs; strength_db: median strength.
        lines: the line in each run.
    """

    kind: str
    family: str | None
    order: float | None
    fraction: str | None
    frequency_hz: float
    strength_db: float
    lines: tuple[ResidualLine, ...]

    @property
    def run_ids(self) -> tuple[str, ...]:
        return tuple(line.run_id for line in self.lines)

    def describe(self) -> str:
        where = ", ".join(f"{line.run_id} {line.frequency_hz:.2f} Hz" for line in self.lines)
        if self.kind == "order":
            frac = f" = {self.fraction}" if self.fraction else ""
            return (f"line at order {self.order:.3f}{frac} of the {self.family} frequency, "
                    f"{self.strength_db:.1f} dB above the model ({where})")
        return f"{self.kind} line at {self.frequency_hz:.2f} Hz, {self.strength_db:.1f} dB above the model ({where})"

    def to_json(self) -> dict:
        return {"kind": "line", "frequency_hz": self.frequency_hz, "order_locked": self.kind == "order",
                "order": self.order, "order_of": self.family, "fraction": self.fraction,
                "strength_db": self.strength_db, "runs": list(self.run_ids)}


def peak_frequency(freq: np.ndarray, level_db: np.ndarray, k: int) -> float:
    """Frequency of the peak at bin k, refined by a parabola through the dB levels of bins k−1, k, k+1.

    For a Hann-windowed sinusoid this is good to a few hundredths of a bin,
    where the bin itself is off by up to half a bin.
    """
    if k <= 0 or k >= len(freq) - 1:
        return float(freq[k])
    a, b, c = level_db[k - 1], level_db[k], level_db[k + 1]
    denom = a - 2 * b + c
    shift = 0.5 * (a - c) / denom if denom < 0 else 0.0
    return float(freq[k] + np.clip(shift, -0.5, 0.5) * (freq[1] - freq[0]))


def find_lines(freq: np.ndarray, resid_db: np.ndarray, above_floor_db: np.ndarray, run_ids, band: tuple[float, float],
               min_strength_db: float = 6.0, min_above_floor_db: float = 6.0) -> list[ResidualLine]:
    """Peaks of each run's residual (B, F) in ``band``: prominent, above the model and above the floor.

    ``above_floor_db``: the measured level above the noise floor (B, F); it also
    places each peak between bins (:func:`peak_frequency`).
    """
    lines = []
    mask = (freq >= band[0]) & (freq <= band[1])
    for rid, r, a in zip(run_ids, resid_db, above_floor_db):
        r = np.where(mask, r, -np.inf)
        peaks, _ = find_peaks(np.where(np.isfinite(r), r, -1e3), height=min_strength_db, prominence=min_strength_db)
        lines += [ResidualLine(rid, peak_frequency(freq, a, k), float(r[k]), float(a[k])) for k in peaks
                  if a[k] >= min_above_floor_db]
    return lines


def simple_fraction(order: float, max_denominator: int = 6, tolerance: float = 0.01) -> str | None:
    """"p/q" (or "p") when ``order`` is within ``tolerance`` (relative) of a fraction with q ≤ max_denominator."""
    frac = Fraction(order).limit_denominator(max_denominator)
    if frac == 0 or abs(float(frac) - order) > tolerance * abs(order):
        return None
    return str(frac)


def group_lines(lines: list[ResidualLine], runs: dict[str, Run], rig: Rig, resolution_hz: float,
                min_runs: int = 3) -> list[LineGroup]:
    """Follow lines across runs (strongest first); each line joins one group.

    Two lines match when their frequencies (or, for an order, their ratios to
    their runs' base frequency times the reference run's) differ by at most
    max(1.5 bins, 1 %).
    """
    base = {rid: base_frequencies(run, rig) for rid, run in runs.items()}
    left = sorted(lines, key=lambda line: -line.strength_db)
    groups = []

    def tol(f):
        return max(1.5 * resolution_hz, 0.01 * f)

    def matches(target_of_run) -> list[ResidualLine]:
        found: dict[str, ResidualLine] = {}
        for line in left:
            target = target_of_run(line.run_id)
            if abs(line.frequency_hz - target) <= tol(target):
                best = found.get(line.run_id)
                if best is None or abs(line.frequency_hz - target) < abs(best.frequency_hz - target):
                    found[line.run_id] = line
        return list(found.values())

    while left:
        ref = left[0]
        hypotheses: list[tuple[str, str | None, list[ResidualLine]]] = [
            ("order", fam, matches(lambda rid, fam=fam, ref=ref: ref.frequency_hz / base[ref.run_id][fam]
                                   * base[rid][fam])) for fam in FAMILIES]
        hypotheses.append(("fixed", None, matches(lambda rid, ref=ref: ref.frequency_hz)))

        def telling(h):  # runs matched, if they can tell this hypothesis from a fixed line (or an order)
            distinct = {round(base[m.run_id][h[1]] if h[0] == "order" else runs[m.run_id].speed_m_s, 9) for m in h[2]}
            return len(h[2]) if len(h[2]) >= min_runs and len(distinct) >= 2 else 0

        kind, fam, members = max(hypotheses, key=telling)  # max keeps the first of a tie
        if telling((kind, fam, members)) == 0:
            kind, fam, members = "single", None, [ref]
        members = sorted(members, key=lambda line: line.frequency_hz)
        order = fraction = None
        if kind == "order" and fam is not None:
            order = float(np.median([m.frequency_hz / base[m.run_id][fam] for m in members]))
            fraction = simple_fraction(order) if fam == "meshing" else None
        groups.append(LineGroup(kind, fam, order, fraction, float(np.median([m.frequency_hz for m in members])),
                                float(np.median([m.strength_db for m in members])), tuple(members)))
        used = {id(m) for m in members}
        left = [line for line in left if id(line) not in used]
    return groups

"""Residual spectra of conveyor runs, their lines, and how each line moves across runs.

The residual of a run is the measured spectrum minus the model's (noise floor
included), in dB, after run-in. A *line* is a peak of that residual standing
``min_strength_db`` above its surroundings and above the measured noise floor.
A line is followed across runs of different speed and teeth:

* **order-locked** — it sits at the same multiple (order) of a base frequency
  of each run: the meshing frequency f_z = v/p or the sprocket rotation
  f_s = f_z/z; orders are reported as decimals and, where one fits, as a
  simple fraction (f_z/2 … f_z/6). The chain circulation v/L is no family of
  its own: it is f_z/links in every run, so an order of it is an order of
  f_z (links × smaller) that matches in exactly the same runs, and the tie
  rule always gave the line to the meshing family;
* **fixed** — it sits at the same frequency in Hz whatever the speed;
* **single** — not followed: seen in fewer than ``min_runs`` runs (default :data:`MIN_RUNS`, 3), or only
  in runs that cannot tell the hypotheses apart (all at the same speed, or
  for an order all with the same base frequency).

The hypothesis that matches the line in the most runs wins; on a tie an order
of the meshing frequency goes first, then the sprocket, and a fixed
frequency last. Three runs guard against the coincidences that
intermodulation lines produce between two runs.

A line's **companions** — its harmonics m·f and its sidebands f ± k·f_z,
2·f ± k·f_z and f ± k·f_s (f_s = f_z/z the sprocket rotation) in each run — belong to it
(:func:`attach_companions`): they are reported with it and never become
separate candidates. A sideband group of a fixed line can look order-locked
at two speeds (37 Hz − f_z at f_z = 8.99 and 6.59 Hz sits at sprocket order
37.26 with z = 12 and 8), which is how a spurious ``drive_ripple`` was
once added.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import numpy as np
from scipy.signal import find_peaks

from jaxchain.rig import Rig, Run

FAMILIES = ("meshing", "sprocket")
"""Base frequencies an order may refer to (see :func:`base_frequencies`)."""


MIN_RUNS = 3
"""Runs a line must be seen in (at two speeds) to be followed as an order or a fixed line, not a single one."""


def base_frequencies(run: Run, rig: Rig) -> dict[str, float]:
    """{family: Hz} of a run: meshing f_z = v/p, sprocket f_s = f_z/z."""
    fz = run.speed_m_s / rig.pitch_m
    return {"meshing": fz, "sprocket": fz / run.teeth}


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
        companions: (relation, group) of its harmonics and sidebands (:func:`attach_companions`),
            e.g. ("f − 1·f_z", …).
    """

    kind: str
    family: str | None
    order: float | None
    fraction: str | None
    frequency_hz: float
    strength_db: float
    lines: tuple[ResidualLine, ...]
    companions: tuple[tuple[str, LineGroup], ...] = ()

    @property
    def run_ids(self) -> tuple[str, ...]:
        return tuple(line.run_id for line in self.lines)

    def describe(self) -> str:
        where = ", ".join(f"{line.run_id} {line.frequency_hz:.2f} Hz" for line in self.lines)
        with_ = companion_summary((rel, g.run_ids) for rel, g in self.companions)
        if self.kind == "order":
            frac = f" = {self.fraction}" if self.fraction else ""
            return (f"line at order {self.order:.3f}{frac} of the {self.family} frequency, "
                    f"{self.strength_db:.1f} dB above the model ({where}){with_}")
        return (f"{self.kind} line at {self.frequency_hz:.2f} Hz, {self.strength_db:.1f} dB above the model "
                f"({where}){with_}")

    def to_json(self) -> dict:
        return {"kind": "line", "frequency_hz": self.frequency_hz, "order_locked": self.kind == "order",
                "order": self.order, "order_of": self.family, "fraction": self.fraction,
                "strength_db": self.strength_db, "runs": list(self.run_ids),
                "companions": [{"relation": rel, "frequency_hz": g.frequency_hz, "strength_db": g.strength_db,
                                "runs": list(g.run_ids)} for rel, g in self.companions]}


def companion_summary(companions) -> str:
    """"; with its f − 1·f_z (3 run(s))…" for (relation, run ids) pairs, one entry per relation."""
    runs: dict[str, set] = {}
    for rel, ids in companions:
        runs.setdefault(rel, set()).update(ids)
    return "".join(f"; with its {rel} ({len(r)} run(s))" for rel, r in runs.items())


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


def match_tolerance_hz(target_hz: float, resolution_hz: float) -> float:
    """How far a line may sit from where a hypothesis puts it and still be that line: max(1.5 bins, 1 %)."""
    return max(1.5 * resolution_hz, 0.01 * target_hz)


def group_lines(lines: list[ResidualLine], runs: dict[str, Run], rig: Rig, resolution_hz: float,
                min_runs: int = MIN_RUNS) -> list[LineGroup]:
    """Follow lines across runs (strongest first); each line joins one group.

    Two lines match when their frequencies (or, for an order, their ratios to
    their runs' base frequency times the reference run's) differ by at most
    max(1.5 bins, 1 %).
    """
    base = {rid: base_frequencies(run, rig) for rid, run in runs.items()}
    left = sorted(lines, key=lambda line: -line.strength_db)
    groups = []

    def matches(target_of_run) -> list[ResidualLine]:
        found: dict[str, ResidualLine] = {}
        for line in left:
            target = target_of_run(line.run_id)
            if abs(line.frequency_hz - target) <= match_tolerance_hz(target, resolution_hz):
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
        # max keeps the first of a tie
        kind, fam, members = max(hypotheses, key=lambda h: _telling(h[0], h[1], h[2], runs, base, min_runs))
        if not _telling(kind, fam, members, runs, base, min_runs):
            kind, fam, members = "single", None, [ref]
        groups.append(_group_of(kind, fam, members, base))
        used = {id(m) for m in members}
        left = [line for line in left if id(line) not in used]
    return groups


def _telling(kind: str, family: str | None, lines, runs: dict[str, Run], base: dict[str, dict[str, float]],
             min_runs: int) -> int:
    """The number of runs in ``lines`` if they can tell hypothesis (kind, family) from the others — at least
    ``min_runs`` runs at two or more speeds (for an order: base frequencies) — else 0."""
    distinct = {round(base[m.run_id][family] if kind == "order" and family else runs[m.run_id].speed_m_s, 9)
                for m in lines}
    return len(lines) if len(lines) >= min_runs and len(distinct) >= 2 else 0


def _group_of(kind: str, family: str | None, lines, base: dict[str, dict[str, float]]) -> LineGroup:
    """The group of ``lines`` under hypothesis (kind, family): order and fraction, median frequency and strength."""
    members = tuple(sorted(lines, key=lambda line: line.frequency_hz))
    order = fraction = None
    if kind == "order" and family is not None:
        order = float(np.median([m.frequency_hz / base[m.run_id][family] for m in members]))
        fraction = simple_fraction(order) if family == "meshing" else None
    return LineGroup(kind, family, order, fraction, float(np.median([m.frequency_hz for m in members])),
                     float(np.median([m.strength_db for m in members])), members)


HARMONICS = (2, 3, 4)
"""Multiples m of a line's frequency that are its harmonics."""

MESHING_SIDEBAND_ORDERS = (1, 2, 3, 4)
"""Multiples k of f_z at which the sidebands m·f ± k·f_z of a line and of its second harmonic sit: the
polygon effect modulates whatever the sprocket carries with every meshing harmonic (on rig-twofold
the 43 Hz line's 2·f − 1·f_z and f + 4·f_z stand 17 dB above the model)."""

SPROCKET_SIDEBAND_ORDERS = (1, 2, 3)
"""Multiples k of f_s at which a line's sidebands f ± k·f_s sit."""


def _relations(f: float, base: dict[str, float]) -> list[tuple[str, float]]:
    """(name, frequency) of a line's companions in one run: m·f, then f ± k·f_z, 2·f ± k·f_z, f ± k·f_s."""
    out = [(f"{m}·f", m * f) for m in HARMONICS]
    sidebands = [("f", 1, "f_z", "meshing", k) for k in MESHING_SIDEBAND_ORDERS]
    sidebands += [("2·f", 2, "f_z", "meshing", k) for k in MESHING_SIDEBAND_ORDERS]
    sidebands += [("f", 1, "f_s", "sprocket", k) for k in SPROCKET_SIDEBAND_ORDERS]
    for carrier, m, sym, fam, k in sidebands:
        out += [(f"{carrier} {sign} {k}·{sym}", m * f + s * k * base[fam]) for sign, s in (("−", -1), ("+", 1))]
    return out


def _frequency_in(g: LineGroup, run_id: str, base: dict[str, dict[str, float]]) -> float | None:
    """Where line group ``g`` sits in a run: what its kind says (order × the run's base frequency, or the
    fixed frequency, its median over the runs), for a single line its own frequency; None for a single
    line of another run. The kind, not the run's own peak, since a residual peak is pulled by its
    neighbours: rig-twofold's 43.0 Hz line peaks at 43.33 Hz in v0.30_m50 (sidebands f ± f_s 0.75 Hz
    away), which doubled at 2·f put its sideband 2·f − 2·f_z 1.2 Hz off."""
    if g.kind == "order" and g.family is not None and g.order is not None:
        return g.order * base[run_id][g.family]
    if g.kind == "fixed":
        return g.frequency_hz
    own = [line.frequency_hz for line in g.lines if line.run_id == run_id]
    return own[0] if own else None


def attach_companions(groups: list[LineGroup], runs: dict[str, Run], rig: Rig, resolution_hz: float,
                      min_runs: int = MIN_RUNS) -> list[LineGroup]:
    """The groups that are no other's harmonic or sideband, each with its companions attached.

    Groups are taken strongest first (strength × runs). A line of a group is a companion of an
    earlier (parent) group when it sits, in its own run, at a relation to the parent
    (:func:`_relations`: m·f, m·f ± k·f_z or f ± k·f_s) within max(1.5 bins, 1 %). The parent takes
    those lines, as one companion group, line by line: the tracker groups by frequency alone, so one
    group can hold a line's sidebands in some runs and a line of its own, or a coincidence, in others.
    What is left stays a group if it still tells its hypothesis apart (``min_runs`` runs at two
    speeds, :func:`_telling`) and goes on to the next parent; otherwise its lines go on as single
    lines. The relation is named once where it is the same in every run, else "r₁ / r₂ …" run by
    run: a group the line tracker formed out of different sidebands at different speeds (on
    rig-twofold f + 1·f_z at 0.22 m/s and 2·f − 2·f_z at 0.30 m/s, which happen to share a meshing
    order) is still the parent's, not a line of its own.
    """
    base = {rid: base_frequencies(run, rig) for rid, run in runs.items()}
    parents: list[LineGroup] = []

    def relations(parent: LineGroup, line: ResidualLine) -> list[str]:
        f = _frequency_in(parent, line.run_id, base)
        if f is None:
            return []
        return [name for name, target in _relations(f, base[line.run_id])
                if abs(line.frequency_hz - target) <= match_tolerance_hz(target, resolution_hz)]

    def attach(g: LineGroup) -> None:
        for i, p in enumerate(parents):
            names = [relations(p, line) for line in g.lines]
            taken = [line for line, n in zip(g.lines, names) if n]
            if not taken:
                continue
            per_line = [n for n in names if n]
            common = [name for name in per_line[0] if all(name in n for n in per_line)]
            rel = common[0] if common else " / ".join(dict.fromkeys(n[0] for n in per_line))
            part = g if len(taken) == len(g.lines) else _group_of(g.kind, g.family, taken, base)
            parents[i] = dataclasses.replace(p, companions=p.companions + ((rel, part),))
            left = [line for line, n in zip(g.lines, names) if not n]
            if not left:
                return
            if not _telling(g.kind, g.family, left, runs, base, min_runs):
                for line in left:
                    attach(_group_of("single", None, [line], base))
                return
            g = _group_of(g.kind, g.family, left, base)
        parents.append(g)

    for g in sorted(groups, key=lambda g: -g.strength_db * len(g.lines)):
        attach(g)
    return parents

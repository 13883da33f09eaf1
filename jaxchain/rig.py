"""The rig and its measurements (DATA.md) as typed, immutable, validated objects.

``load_rig`` reads a dataset folder's dataset.toml; ``load_dataset`` also the
run index, friction measurements and records.  Every error is a
:class:`~jaxchain.errors.DatasetError` naming the file, field or row and what
was expected.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re
import tomllib
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DatasetError

SECTION_KINDS = ("straight", "bend", "idler", "drive", "brake")
STRANDS = ("carry", "return")
GUIDES = ("slide", "wheel")
MIN_TEETH = 6
LENGTH_TOLERANCE_M = 1e-3

DEFAULT_RIG_PATH = Path(__file__).parent / "data" / "u_layout_9m.toml"


@dataclasses.dataclass(frozen=True)
class Section:
    """One section of the chain loop, in the direction of travel."""

    kind: str
    strand: str
    length_m: float
    radius_m: float | None = None
    angle_deg: float | None = None
    guide: str | None = None
    force_N: float | None = None

    @property
    def on_rail(self) -> bool:
        """The chain slides on a rail here (straights, bends, brakes)."""
        return self.kind in ("straight", "bend", "brake")

    @property
    def carries_goods(self) -> bool:
        """Goods ride on the links here: the carry strand's sliding sections."""
        return self.strand == "carry" and self.on_rail

    @property
    def slide_curvature_per_m(self) -> float:
        """1/R for a bend whose chain slides on the inner guide (capstan), else 0."""
        return 1.0 / self.radius_m if self.kind == "bend" and self.guide == "slide" and self.radius_m else 0.0


@dataclasses.dataclass(frozen=True)
class Rig:
    """A conveyor: chain, drive, sensor and layout (dataset.toml)."""

    name: str
    description: str
    links: int
    pitch_m: float
    link_mass_kg: float
    teeth: int
    idler_teeth: int
    tracked_link: int
    sample_rate_hz: float
    layout: tuple[Section, ...]
    sample_links: int | None = None
    source: str = "<built-in>"

    @property
    def chain_length_m(self) -> float:
        """L = N·p."""
        return self.links * self.pitch_m

    @cached_property
    def section_starts_m(self) -> np.ndarray:
        """Loop position of each section's start, m, shape (sections,); the drive outlet is 0."""
        lengths = np.array([s.length_m for s in self.layout])
        return np.concatenate([[0.0], np.cumsum(lengths)[:-1]])

    @property
    def carry_length_m(self) -> float:
        """L_c: length of the carry strand's sliding sections, over which goods spread."""
        return sum(s.length_m for s in self.layout if s.carries_goods)

    @property
    def idler_outlet_m(self) -> float:
        """Loop position of the start of the carry strand (where the tracked link starts)."""
        for start, sec in zip(self.section_starts_m, self.layout):
            if sec.carries_goods:
                return float(start)
        raise ValueError("the layout has no carry strand")

    @property
    def drive_inlet_m(self) -> float:
        """Loop position where the chain enters the drive sprocket."""
        for start, sec in zip(self.section_starts_m, self.layout):
            if sec.kind == "drive":
                return float(start)
        raise ValueError("the layout has no drive section")


@dataclasses.dataclass(frozen=True)
class Run:
    """One row of runs.csv: the conditions of a conveyor test run."""

    run_id: str
    speed_m_s: float
    load_kg: float
    rail: str
    teeth: int


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A dataset folder: the rig, its runs, friction measurements and records."""

    path: Path
    rig: Rig
    runs: tuple[Run, ...]
    friction: pd.DataFrame | None

    def run(self, run_id: str) -> Run:
        for r in self.runs:
            if r.run_id == run_id:
                return r
        raise KeyError(f"{self.path / 'runs.csv'}: no run {run_id!r} (have: {[r.run_id for r in self.runs]})")

    def record(self, run_id: str) -> pd.DataFrame:
        """The acceleration record of a run: columns time_s, accel_m_s2."""
        self.run(run_id)
        return load_record(self.path / "runs" / f"{run_id}.csv", self.rig.sample_rate_hz)


# ---------------------------------------------------------------- dataset.toml


def _get(table: dict, key: str, file: Path, where: str, kind: type | tuple, *, default=None, required=True):
    """``table[key]`` checked to be of ``kind``; ``where`` names the table ('' for the top level)."""
    if not isinstance(table, dict):
        raise DatasetError(file, where, f"expected a table, got {table!r}")
    place = f"{where}.{key}" if where else f"[{key}]" if kind is dict else key
    if key not in table:
        if required:
            raise DatasetError(file, place, f"missing; expected {_kind_name(kind)}")
        return default
    value = table[key]
    ok = isinstance(value, kind) and not isinstance(value, bool)
    if kind in (float, (int, float)) and isinstance(value, int) and not isinstance(value, bool):
        ok = True
    if not ok:
        raise DatasetError(file, place, f"expected {_kind_name(kind)}, got {value!r}")
    if kind in (float, (int, float)):
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise DatasetError(file, place, f"expected a finite number, got {value!r}")
    return value


def _kind_name(kind) -> str:
    if kind is str:
        return "a string"
    if kind is int:
        return "an integer"
    if kind is dict:
        return "a table"
    return "a number"


def _positive(value: float, file: Path, where: str) -> float:
    if value <= 0:
        raise DatasetError(file, where, f"expected a positive value, got {value!r}")
    return float(value)


def _parse_section(t: dict, i: int, file: Path) -> Section:
    where = f"[[layout]] #{i + 1}"
    if not isinstance(t, dict):
        raise DatasetError(file, where, "expected a table")
    kind = _get(t, "kind", file, where, str)
    if kind not in SECTION_KINDS:
        raise DatasetError(file, f"{where}.kind", f"unknown section kind {kind!r}; expected one of {SECTION_KINDS}")
    strand = _get(t, "strand", file, where, str)
    if strand not in STRANDS:
        raise DatasetError(file, f"{where}.strand", f"expected one of {STRANDS}, got {strand!r}")
    length = _positive(_get(t, "length_m", file, where, float), file, f"{where}.length_m")
    radius = angle = guide = force = None
    if kind == "bend":
        radius = _positive(_get(t, "radius_m", file, where, float), file, f"{where}.radius_m")
        angle = _positive(_get(t, "angle_deg", file, where, float), file, f"{where}.angle_deg")
        guide = _get(t, "guide", file, where, str)
        if guide not in GUIDES:
            raise DatasetError(file, f"{where}.guide", f"expected one of {GUIDES}, got {guide!r}")
        arc = radius * math.radians(angle)
        if abs(arc - length) > LENGTH_TOLERANCE_M:
            raise DatasetError(
                file, f"{where}.length_m", f"{length} m does not match radius_m × angle = {arc:.4f} m (within 1 mm)"
            )
    if kind == "brake":
        force = float(_get(t, "force_N", file, where, float))
        if force < 0:
            raise DatasetError(file, f"{where}.force_N", f"expected a braking force ≥ 0, got {force!r}")
    return Section(kind, strand, float(length), radius, angle, guide, force)


def parse_rig(doc: dict, file: Path | str) -> Rig:
    """A validated :class:`Rig` from a parsed dataset.toml document."""
    file = Path(file)
    chain = _get(doc, "chain", file, "", dict)
    links = _get(chain, "links", file, "[chain]", int)
    if links < 3:
        raise DatasetError(file, "[chain].links", f"expected at least 3 links, got {links}")
    pitch = _positive(_get(chain, "pitch_m", file, "[chain]", float), file, "[chain].pitch_m")
    mass = _positive(_get(chain, "link_mass_kg", file, "[chain]", float), file, "[chain].link_mass_kg")
    drive = _get(doc, "drive", file, "", dict)
    teeth = _get(drive, "teeth", file, "[drive]", int)
    idler_teeth = _get(drive, "idler_teeth", file, "[drive]", int, default=teeth, required=False)
    for key, z in (("teeth", teeth), ("idler_teeth", idler_teeth)):
        if z < MIN_TEETH:
            raise DatasetError(file, f"[drive].{key}", f"expected at least {MIN_TEETH} teeth, got {z}")
    sensor = _get(doc, "sensor", file, "", dict)
    tracked = _get(sensor, "tracked_link", file, "[sensor]", int)
    if not 0 <= tracked < links:
        raise DatasetError(file, "[sensor].tracked_link", f"expected 0 ≤ tracked_link < {links}, got {tracked}")
    rate = _positive(_get(sensor, "sample_rate_hz", file, "[sensor]", float), file, "[sensor].sample_rate_hz")
    axis = _get(sensor, "axis", file, "[sensor]", str, default="longitudinal", required=False)
    if axis != "longitudinal":
        raise DatasetError(file, "[sensor].axis", f"only 'longitudinal' is modelled, got {axis!r}")
    sample = doc.get("sample")
    sample_links = None
    if sample is not None:
        sample_links = _get(sample, "links", file, "[sample]", int)
        if sample_links < 1:
            raise DatasetError(file, "[sample].links", f"expected at least 1 link, got {sample_links}")
    layout_doc = doc.get("layout")
    if not isinstance(layout_doc, list) or not layout_doc:
        raise DatasetError(file, "[[layout]]", "missing; expected a list of sections")
    layout = tuple(_parse_section(t, i, file) for i, t in enumerate(layout_doc))
    total = sum(s.length_m for s in layout)
    if abs(total - links * pitch) > LENGTH_TOLERANCE_M:
        raise DatasetError(
            file, "[[layout]].length_m",
            f"section lengths add up to {total:.4f} m; expected links × pitch_m = {links * pitch:.4f} m within 1 mm",
        )
    kinds = [s.kind for s in layout]
    if kinds.count("drive") != 1:
        raise DatasetError(file, "[[layout]]", f"expected exactly one 'drive' section, found {kinds.count('drive')}")
    if not any(s.carries_goods for s in layout):
        raise DatasetError(file, "[[layout]]", "expected a sliding section on the carry strand")
    name = _get(doc, "name", file, "", str, default=file.parent.name, required=False)
    description = _get(doc, "description", file, "", str, default="", required=False)
    return Rig(
        name=name,
        description=description,
        links=links, pitch_m=pitch, link_mass_kg=mass, teeth=teeth, idler_teeth=idler_teeth,
        tracked_link=tracked, sample_rate_hz=rate, layout=layout, sample_links=sample_links, source=str(file),
    )


def read_text(file: Path) -> str:
    """The text of a dataset file: UTF-8 (a byte-order mark is allowed), no NUL characters.

    Every failure (missing, unreadable, not UTF-8, binary) is a :class:`DatasetError`
    naming the file and, where there is one, the line.
    """
    file = Path(file)
    try:
        raw = file.read_bytes()
    except FileNotFoundError:
        raise DatasetError(file, None, "file not found") from None
    except IsADirectoryError:
        raise DatasetError(file, None, "is a folder, expected a file") from None
    except OSError as exc:
        raise DatasetError(file, None, f"cannot be read ({exc.strerror or exc})") from None
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise DatasetError(file, "line 1", "UTF-16 text (byte-order mark); expected UTF-8")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise DatasetError(file, f"line {line}", f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    nul = text.find("\x00")
    if nul >= 0:
        line = text.count("\n", 0, nul) + 1
        raise DatasetError(file, f"line {line}", "NUL character: a binary file, or UTF-16 text? Expected UTF-8 text")
    return text


def _read_toml(file: Path) -> dict:
    text = read_text(file)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        at = re.search(r"at line (\d+), column (\d+)", str(exc))
        where = f"line {at[1]}, column {at[2]}" if at else "end of file" if "end of document" in str(exc) else None
        raise DatasetError(file, where, f"not valid TOML: {exc}") from None


def load_rig(path: str | Path | None = None) -> Rig:
    """The rig of a dataset folder (or a dataset.toml file); ``None``: the built-in 9 m U-layout rig."""
    if path is None:
        file = DEFAULT_RIG_PATH
    else:
        path = Path(path)
        file = path / "dataset.toml" if path.is_dir() else path
    return parse_rig(_read_toml(file), file)


# ---------------------------------------------------------------- CSV files


_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
"""A decimal number as DATA.md allows it: '.' as decimal point, an optional exponent (no 'nan', 'inf', '1_0')."""

_NUMBERS = re.compile(rf"(?>{_NUMBER.pattern}\n)*+")  # atomic: no backtracking over earlier cells


def _column_numbers(file: Path, col: str, cells: list[str]) -> np.ndarray:
    """Stripped cells → float64; the first cell that is not a finite decimal number is a DatasetError."""
    joined = "".join(c + "\n" for c in cells)
    if _NUMBERS.fullmatch(joined) is None or joined.count("\n") != len(cells):  # a cell holding a newline
        row = next(i for i, c in enumerate(cells) if _NUMBER.fullmatch(c) is None)
        raise DatasetError(file, f"column {col!r}, row {row + 1}", f"expected a finite number, got {cells[row]!r}")
    values = np.array(cells, dtype=np.float64) if cells else np.zeros(0)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DatasetError(file, f"column {col!r}, row {row + 1}", f"expected a finite number, got {cells[row]!r}")
    return values


def read_csv(file: Path, required: dict[str, str]) -> pd.DataFrame:
    """Read a CSV with a header; check and return the ``required`` columns ({name: 'text'|'number'}).

    The file must be UTF-8 text; every data row must have as many fields as
    the header; blank lines are skipped.  Numbers must be finite decimal
    numbers ('.' as decimal point); texts must not be empty.  Cells are
    stripped of surrounding blanks.  Other columns are checked for their
    field count only and not returned.  Every error is a :class:`DatasetError`
    naming the file and the place: ``header``, ``row R (line L)`` or
    ``column 'C', row R`` (R: 1-based data row, the header not counted).

    Returns:
        The required columns in the order given: numbers as float64, texts as str.
    """
    file = Path(file)
    text = read_text(file)
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    rows: list[list[str]] = []
    try:
        for fields in reader:
            if not fields:  # a blank line
                continue
            if header is None:
                header = [f.strip() for f in fields]
                continue
            if len(fields) != len(header):
                raise DatasetError(
                    file, f"row {len(rows) + 1} (line {reader.line_num})",
                    f"{len(fields)} field(s), the header has {len(header)}")
            rows.append(fields)
    except csv.Error as exc:
        raise DatasetError(file, f"line {reader.line_num}", f"not a valid CSV line ({exc})") from None
    if header is None:
        raise DatasetError(file, None, "empty file; expected a CSV file with a header row")
    if "" in header:
        raise DatasetError(file, "header", f"empty column name in column {header.index('') + 1}; have {header}")
    duplicated = sorted({c for c in header if header.count(c) > 1})
    if duplicated:
        raise DatasetError(file, "header", f"duplicate column names {duplicated}")
    missing = [c for c in required if c not in header]
    if missing:
        raise DatasetError(file, "header", f"missing column(s) {missing}; have {header}")
    out = {}
    for col, kind in required.items():
        j = header.index(col)
        cells = [r[j].strip() for r in rows]
        if kind == "number":
            out[col] = _column_numbers(file, col, cells)
        else:
            empty = [i for i, c in enumerate(cells) if not c]
            if empty:
                raise DatasetError(file, f"column {col!r}, row {empty[0] + 1}", "expected a non-empty text")
            out[col] = np.array(cells, dtype=object)
    return pd.DataFrame(out, index=pd.RangeIndex(len(rows)))


_BAD_NAME_CHARS = re.compile(r'[/\\:*?"<>|\x00-\x1f]')

MAX_SPEED_M_S = 10.0
"""A nominal speed above this (m/s) in runs.csv or friction.csv is refused: a unit mistake (mm/s?)."""

MAX_MU = 5.0
"""A coefficient of friction above this in friction.csv is refused (a unit or column mistake)."""


def _run_id_problem(run_id: str) -> str | None:
    """Why ``run_id`` cannot name the record file runs/<run_id>.csv, or None."""
    if run_id in (".", "..") or _BAD_NAME_CHARS.search(run_id):
        return f"run id {run_id!r} cannot name a file runs/<run_id>.csv (no / \\ : * ? \" < > | or control characters)"
    return None


def load_runs(file: Path, rig: Rig, rails: set[str] | None) -> tuple[Run, ...]:
    """runs.csv, validated; ``rails``: rails with friction data (None: don't check)."""
    df = read_csv(file, {"run_id": "text", "speed_m_s": "number", "load_kg": "number", "rail": "text",
                         "teeth": "number"})
    runs = []
    seen: dict[str, int] = {}
    for i, row in enumerate(df.itertuples(index=False)):
        def where(col: str, row_number: int = i + 1) -> str:
            return f"column {col!r}, row {row_number}"

        if row.run_id in seen:
            raise DatasetError(file, where("run_id"),
                               f"duplicate run id {row.run_id!r} (first on row {seen[row.run_id]})")
        seen[row.run_id] = i + 1
        problem = _run_id_problem(row.run_id)
        if problem:
            raise DatasetError(file, where("run_id"), problem)
        if not 0 < row.speed_m_s <= MAX_SPEED_M_S:
            raise DatasetError(file, where("speed_m_s"),
                               f"expected a positive speed of at most {MAX_SPEED_M_S:g} m/s, got {row.speed_m_s!r}")
        if row.load_kg < 0:
            raise DatasetError(file, where("load_kg"), f"expected a goods mass ≥ 0, got {row.load_kg!r}")
        if row.teeth != int(row.teeth) or row.teeth < MIN_TEETH:
            raise DatasetError(file, where("teeth"),
                               f"expected a whole number of at least {MIN_TEETH} teeth, got {row.teeth!r}")
        if rails is not None and row.rail not in rails:
            raise DatasetError(file, where("rail"),
                               f"rail {row.rail!r} has no friction data (friction.csv has {sorted(rails)})")
        runs.append(Run(str(row.run_id), float(row.speed_m_s), float(row.load_kg), str(row.rail), int(row.teeth)))
    return tuple(runs)


def load_friction(file: Path) -> pd.DataFrame:
    """friction.csv: columns rail, load_kg, speed_m_s, mu (other columns are not returned)."""
    df = read_csv(file, {"rail": "text", "load_kg": "number", "speed_m_s": "number", "mu": "number"})
    for col, lo, hi in (("load_kg", 0.0, math.inf), ("speed_m_s", 0.0, MAX_SPEED_M_S), ("mu", 0.0, MAX_MU)):
        values = df[col].to_numpy()
        bad = (values < lo) | (values > hi)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            expected = f"a value ≥ {lo:g}" + (f" and ≤ {hi:g}" if math.isfinite(hi) else "")
            raise DatasetError(file, f"column {col!r}, row {row + 1}",
                               f"expected {expected}, got {float(values[row])!r}")
    return df


MAX_GAP_SAMPLES = 1.5
"""A step of the record's time above this many median sample intervals is a gap (missing rows)."""


def load_record(file: Path, sample_rate_hz: float | None = None) -> pd.DataFrame:
    """An acceleration record: columns time_s (strictly increasing, evenly spaced), accel_m_s2.

    With ``sample_rate_hz``, the record's own rate must agree with it within 1 %.
    A step of time_s longer than :data:`MAX_GAP_SAMPLES` sample intervals (rows
    missing) is refused.
    """
    df = read_csv(file, {"time_s": "number", "accel_m_s2": "number"})
    t = df["time_s"].to_numpy()
    if len(t) < 2:
        raise DatasetError(file, "column 'time_s'", f"expected at least 2 samples, got {len(t)}")
    steps = np.diff(t)
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise DatasetError(file, f"column 'time_s', row {row + 1}", f"time not increasing ({t[row - 1]} then {t[row]})")
    interval = float(np.median(steps))
    gaps = steps > MAX_GAP_SAMPLES * interval
    if gaps.any():
        row = int(np.flatnonzero(gaps)[0]) + 1
        raise DatasetError(file, f"column 'time_s', row {row + 1}",
                           f"gap in the record: {steps[row - 1]:.6g} s after {t[row - 1]!r} where the sample interval "
                           f"is {interval:.6g} s (rows missing?)")
    if sample_rate_hz is not None:
        rate = 1.0 / interval
        if abs(rate - sample_rate_hz) > 0.01 * sample_rate_hz:
            raise DatasetError(file, "column 'time_s'",
                               f"sample rate {rate:.4g} Hz disagrees with dataset.toml's {sample_rate_hz:g} Hz")
    return df


def load_dataset(path: str | Path) -> Dataset:
    """A dataset folder (DATA.md): dataset.toml plus the optional runs.csv and friction.csv.

    Records are read on demand (:meth:`Dataset.record`); every record named by
    runs.csv must exist.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, None, "not a dataset folder")
    rig = load_rig(path)
    friction = load_friction(path / "friction.csv") if (path / "friction.csv").exists() else None
    runs: tuple[Run, ...] = ()
    if (path / "runs.csv").exists():
        rails = set(friction["rail"]) if friction is not None else None
        runs = load_runs(path / "runs.csv", rig, rails)
        for i, r in enumerate(runs):
            if not (path / "runs" / f"{r.run_id}.csv").exists():
                raise DatasetError(path / "runs.csv", f"row {i + 1}", f"record runs/{r.run_id}.csv is missing")
    if not runs and not (path / "hysteresis.csv").exists():
        raise DatasetError(path, None, "a dataset holds at least one of hysteresis.csv, runs.csv")
    return Dataset(path, rig, runs, friction)

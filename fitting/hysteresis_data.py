"""Read and validate the cyclic tensile tests of a dataset (DATA.md, ``hysteresis.csv``).

Every problem in the input is a :class:`jaxchain.errors.DatasetError` that names
the file, the column and the row (data rows counted from 1, the header not
counted), as :func:`jaxchain.rig.read_csv` does.  Values are converted to SI
units here: displacement in m, rate in m/s.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxchain.errors import DatasetError
from jaxchain.rig import load_rig, read_csv

COLUMNS = ("test_id", "rate_mm_s", "f_min_N", "f_max_N", "time_s", "displacement_mm", "force_N")
"""The columns hysteresis.csv must have (others are ignored)."""

_PER_TEST = ("rate_mm_s", "f_min_N", "f_max_N")

LOADING_RAMP_TOLERANCE = 0.05
"""A test has a complete loading ramp if its force comes within this fraction of
its force range (f_max − f_min) of f_max after rising from the start."""


@dataclasses.dataclass(frozen=True)
class HysteresisTest:
    """One cyclic tensile test (one rate, one force range), SI units.

    Attributes:
        test_id: name of the test in the file.
        rate_m_per_s: nominal crosshead rate.
        f_min_N, f_max_N: force reversal points.
        time_s: sample times from the test start, shape (n,), strictly increasing.
        displacement_m: measured crosshead displacement (elongation of the whole
            sample), shape (n,).
        force_N: measured tensile force, shape (n,).
    """

    test_id: str
    rate_m_per_s: float
    f_min_N: float
    f_max_N: float
    time_s: np.ndarray
    displacement_m: np.ndarray
    force_N: np.ndarray

    @property
    def n_samples(self) -> int:
        """Number of samples n."""
        return int(self.time_s.shape[0])


@dataclasses.dataclass(frozen=True)
class HysteresisData:
    """All tensile tests of one sample.

    Attributes:
        tests: the tests in order of first appearance in the file.
        sample_links: n_s, links in series in the sample (dataset.toml ``[sample] links``).
        source: the file the tests were read from (``None`` for synthetic data).
    """

    tests: tuple[HysteresisTest, ...]
    sample_links: int
    source: Path | None = None

    @property
    def test_ids(self) -> tuple[str, ...]:
        """The tests' names, in order."""
        return tuple(t.test_id for t in self.tests)


def _where(row: int, column: str) -> str:
    """Place of a cell, as :func:`jaxchain.rig.read_csv` names it (data row, 1-based)."""
    return f"column {column!r}, row {row}"


def _validate_test(
    path: Path, test_id: str, rows: np.ndarray, cols: dict[str, np.ndarray]
) -> HysteresisTest:
    """One test from its rows (0-based indices into the file's data rows)."""
    for name in _PER_TEST:
        values = cols[name][rows]
        differs = np.flatnonzero(values != values[0])
        if differs.size:
            i = int(rows[differs[0]])
            raise DatasetError(
                path, _where(i + 1, name),
                f"test {test_id!r}: expected the same value on every row of the test "
                f"({values[0]!r} on row {rows[0] + 1}), got {cols[name][i]!r}",
            )
    first = int(rows[0]) + 1
    rate, f_min, f_max = (float(cols[n][rows[0]]) for n in _PER_TEST)
    if rate <= 0:
        raise DatasetError(
            path, _where(first, "rate_mm_s"), f"test {test_id!r}: expected a positive rate, got {rate!r}"
        )
    if not f_min < f_max:
        raise DatasetError(
            path, _where(first, "f_max_N"), f"test {test_id!r}: expected f_max_N > f_min_N = {f_min!r}, got {f_max!r}"
        )
    time = cols["time_s"][rows]
    step = np.diff(time)
    not_increasing = np.flatnonzero(step <= 0)
    if not_increasing.size:
        i = int(rows[not_increasing[0] + 1])
        raise DatasetError(
            path, _where(i + 1, "time_s"),
            f"test {test_id!r}: time must increase within a test; got {time[not_increasing[0] + 1]!r} "
            f"after {time[not_increasing[0]]!r}",
        )
    force = cols["force_N"][rows]
    peak = int(np.argmax(force))
    if peak < 2 or force[peak] < f_max - LOADING_RAMP_TOLERANCE * (f_max - f_min):
        raise DatasetError(
            path, f"column 'force_N', rows {first}–{int(rows[-1]) + 1}",
            f"test {test_id!r} has less than one loading ramp: expected the force to rise from the start "
            f"to f_max_N = {f_max:g} N (within {LOADING_RAMP_TOLERANCE:.0%} of the force range), "
            f"its highest is {force[peak]:g} N at row {int(rows[peak]) + 1}",
        )
    return HysteresisTest(
        test_id=test_id,
        rate_m_per_s=rate * 1e-3,
        f_min_N=f_min,
        f_max_N=f_max,
        time_s=time,
        displacement_m=cols["displacement_mm"][rows] * 1e-3,
        force_N=force,
    )


def read_hysteresis_csv(path: str | Path, sample_links: int) -> HysteresisData:
    """Read and validate one hysteresis.csv (DATA.md) for a sample of ``sample_links`` links.

    Raises:
        DatasetError: missing file or columns, empty/NaN/non-numeric cells, a
            per-test value (rate, f_min, f_max) that changes within a test, a
            non-positive rate, f_max ≤ f_min, time not strictly increasing within
            a test, or a test with less than one loading ramp.
    """
    path = Path(path)
    frame = read_csv(path, {c: "text" if c == "test_id" else "number" for c in COLUMNS})
    if frame.empty:
        raise DatasetError(path, None, "no data rows")
    cols = {c: frame[c].to_numpy(dtype=np.float64) for c in COLUMNS[1:]}
    ids = frame["test_id"].to_numpy()
    tests = tuple(_validate_test(path, tid, np.flatnonzero(ids == tid), cols) for tid in dict.fromkeys(ids))
    return HysteresisData(tests=tests, sample_links=sample_links, source=path)


def load_hysteresis(dataset_dir: str | Path) -> HysteresisData:
    """The validated tensile tests of a dataset folder (hysteresis.csv + dataset.toml).

    Args:
        dataset_dir: the dataset folder (DATA.md).

    Raises:
        DatasetError: see :func:`read_hysteresis_csv` and :func:`jaxchain.rig.load_rig`;
            also a dataset.toml without ``[sample] links``.
    """
    dataset_dir = Path(dataset_dir)
    rig = load_rig(dataset_dir)
    if rig.sample_links is None:
        raise DatasetError(
            rig.source, "[sample].links", "missing; expected the number of links of the tensile-test sample"
        )
    return read_hysteresis_csv(dataset_dir / "hysteresis.csv", rig.sample_links)

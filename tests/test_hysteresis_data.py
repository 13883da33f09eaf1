"""hysteresis.csv: reading, and a clear DatasetError for every kind of bad input (nothing written)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fitting import load_hysteresis
from jaxchain.cli import main
from jaxchain.errors import DatasetError
from jaxchain.rig import DEFAULT_RIG_PATH

F_MIN, F_MAX = 20.0, 200.0


def _triangle_test(test_id: str, rate_mm_s: float, n: int = 41) -> pd.DataFrame:
    """One test whose force rises linearly to f_max and falls back to f_min (no model needed)."""
    up = np.linspace(0.0, F_MAX, n // 2 + 1)
    force = np.concatenate([up, np.linspace(F_MAX, F_MIN, n - up.size + 1)[1:]])
    time = np.arange(n) * 0.1
    return pd.DataFrame({
        "test_id": test_id, "rate_mm_s": rate_mm_s, "f_min_N": F_MIN, "f_max_N": F_MAX,
        "time_s": time, "displacement_mm": force / 1000.0, "force_N": force,
    })


def _frame() -> pd.DataFrame:
    return pd.concat([_triangle_test("slow", 0.05), _triangle_test("fast", 5.0)], ignore_index=True)


def _dataset(root: Path, frame: pd.DataFrame, rig_text: str | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.toml").write_text(rig_text or DEFAULT_RIG_PATH.read_text(encoding="utf-8"), encoding="utf-8")
    frame.to_csv(root / "hysteresis.csv", index=False)
    return root


def _error(root: Path) -> str:
    with pytest.raises(DatasetError) as info:
        load_hysteresis(root)
    return str(info.value)


def test_reads_tests_in_si_units(tmp_path):
    frame = _frame()
    data = load_hysteresis(_dataset(tmp_path / "ds", frame))
    assert data.test_ids == ("slow", "fast")
    assert data.sample_links == 3
    fast = data.tests[1]
    rows = frame[frame.test_id == "fast"]
    np.testing.assert_allclose(fast.displacement_m, rows.displacement_mm.to_numpy() / 1000.0)
    np.testing.assert_allclose(fast.force_N, rows.force_N.to_numpy())
    assert fast.rate_m_per_s == pytest.approx(5e-3)


def test_missing_column_names_file_and_column(tmp_path):
    msg = _error(_dataset(tmp_path / "ds", _frame().drop(columns="force_N")))
    assert "hysteresis.csv" in msg and "force_N" in msg


@pytest.mark.parametrize("value", ["nan", ""])
def test_nan_value_names_column_and_row(tmp_path, value):
    frame = _frame().astype({"displacement_mm": object})
    frame.loc[44, "displacement_mm"] = value  # data row 45
    msg = _error(_dataset(tmp_path / "ds", frame))
    assert "hysteresis.csv" in msg and "'displacement_mm'" in msg and re.search(r"\brow 45\b", msg)


def test_time_not_increasing_names_row(tmp_path):
    frame = _frame()
    frame.loc[50, "time_s"] = frame.loc[49, "time_s"]  # second test, data row 51 repeats row 50
    msg = _error(_dataset(tmp_path / "ds", frame))
    assert "'time_s'" in msg and re.search(r"\brow 51\b", msg) and "fast" in msg


def test_time_may_restart_between_tests(tmp_path):
    frame = _frame()
    assert frame.time_s.iloc[41] < frame.time_s.iloc[40]  # each test starts at 0
    assert len(load_hysteresis(_dataset(tmp_path / "ds", frame)).tests) == 2


def test_less_than_one_loading_ramp(tmp_path):
    frame = _frame()
    short = frame[(frame.test_id == "slow") | (frame.index < 41 + 12)]  # "fast" stops at 110 N on the way up
    msg = _error(_dataset(tmp_path / "ds", short))
    assert "'force_N'" in msg and "less than one loading ramp" in msg and "fast" in msg
    assert re.search(r"rows 42–53\b", msg)


@pytest.mark.parametrize("rate", [0.0, -0.5])
def test_non_positive_rate_names_column_and_row(tmp_path, rate):
    frame = _frame()
    frame.loc[frame.test_id == "fast", "rate_mm_s"] = rate
    msg = _error(_dataset(tmp_path / "ds", frame))
    assert "'rate_mm_s'" in msg and re.search(r"\brow 42\b", msg) and "positive" in msg


def test_rate_changing_within_a_test(tmp_path):
    frame = _frame()
    frame.loc[10, "rate_mm_s"] = 0.5  # data row 11
    msg = _error(_dataset(tmp_path / "ds", frame))
    assert "'rate_mm_s'" in msg and re.search(r"\brow 11\b", msg)


def test_missing_sample_link_count(tmp_path):
    rig = DEFAULT_RIG_PATH.read_text(encoding="utf-8").replace("[sample]\nlinks = 3\n", "")
    assert "[sample]" not in rig
    msg = _error(_dataset(tmp_path / "ds", _frame(), rig))
    assert "dataset.toml" in msg and "[sample].links" in msg


def test_cli_bad_input_writes_nothing(tmp_path, capsys):
    frame = _frame()
    frame.loc[3, "force_N"] = np.nan
    out = tmp_path / "out"
    assert main(["fit-hysteresis", str(_dataset(tmp_path / "ds", frame)), "--out", str(out)]) == 2
    assert "'force_N', row 4" in capsys.readouterr().err
    assert not out.exists()

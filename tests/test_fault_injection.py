"""benchmarks/fault_injection.py in a short version: seeded SIGKILLs of ``jaxchain sweep`` through its command
line; the results are bit-identical to an uninterrupted run's and no saved chunk is lost or computed again."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "fault_injection.py"


@pytest.mark.slow
def test_sweep_survives_seeded_sigkills_bit_identical(tmp_path):
    spec = importlib.util.spec_from_file_location("fault_injection", SCRIPT)
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    report = tmp_path / "faults.json"
    assert script.main(["--kills", "4", "--commands", "sweep", "--work", str(tmp_path / "work"),
                        "--json", str(report)]) == 0
    (record,) = json.loads(report.read_text())["records"]
    assert record["identical"] and not record["problems"] and record["kills"] >= 2
    assert record["results"] == ["manifest.json", "metrics.parquet", "spectra.npz"]

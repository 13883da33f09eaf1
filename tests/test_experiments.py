"""Every experiment script runs on a tiny case (--quick), writes its tables and figures and prints PASS/FAIL lines.

The checks of a --quick run are smoke only (their thresholds are meant for the
default sizes, docs/experiments.md); here only that they are made and reported.
"""

import importlib
import re
import sys
from pathlib import Path

import pandas as pd
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"

SCRIPTS = {
    "friction_gradient": ["friction_curves", "records", "window_rms", "metrics", "fig5_friction_gradient"],
    "resonance_sweep": ["sweep", "linear_frequencies", "order_peaks", "max_amplitude_peaks", "fig6_resonance_sweep",
                        "campbell"],
    "teeth": ["teeth_scan", "amplitude_at_resonance", "fig7_teeth"],
    "natural_frequency_shifts": ["natural_frequency_shifts"],
    "stability_map": ["stability_map", "simulated_checks", "simulated_rms_history"],
}
FIGURES = {"natural_frequency_shifts": ["natural_frequency_shifts"], "stability_map": ["stability_map",
                                                                                       "simulated_checks"]}
LINE = re.compile(r"^(PASS|FAIL)  \[[^\]]+\] .+: .*\d", re.MULTILINE)


def _script(name):
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    return importlib.import_module(name)


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_experiment_quick_run_writes_tables_figures_and_verdicts(name, tmp_path, capsys):
    ex = _script(name).main(["--quick", "--no-progress", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    written = {p.name for p in tmp_path.iterdir()}
    for stem in SCRIPTS[name]:
        kind = "png" if stem.startswith(("fig", "campbell")) else "csv"
        assert f"{stem}.{kind}" in written, f"{name} did not write {stem}.{kind}; wrote {sorted(written)}"
    for stem in FIGURES.get(name, []):
        assert f"{stem}.png" in written
    assert any(n.endswith(".png") for n in written)
    checks = pd.read_csv(tmp_path / "checks.csv")
    assert len(checks) >= 1 and set(checks.result) <= {"PASS", "FAIL"}
    lines = LINE.findall(out)
    assert len(lines) >= 2 * len(checks), out  # each verdict printed when made and in the summary
    assert len(ex.checks) == len(checks)
    assert (tmp_path / "summary.json").exists()

"""``jaxchain close-loop --truth``: the shared datasets' truth (truth.toml + hidden.toml) as a KnownTruth, and
one clear line for a malformed truth file."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from fitting.close_loop_result import load_truth
from jaxchain import load_params
from jaxchain.cli import main
from jaxchain.errors import DatasetError
from jaxchain.params import FrictionParams, params_to_toml

SHARED = Path("/work/shared/data")
FRICTION_A = (0.18, 0.25, 0.0002)


def _truth_toml() -> str:
    """A truth.toml of rail A only: the default parameters with friction A = FRICTION_A."""
    pset = load_params()
    return params_to_toml(dataclasses.replace(pset, friction={"A": FrictionParams(*FRICTION_A)}))


def _truth(tmp_path: Path, hidden: str | None = None) -> Path:
    (tmp_path / "truth.toml").write_text(_truth_toml())
    if hidden is not None:
        (tmp_path / "hidden.toml").write_text(hidden)
    return tmp_path / "truth.toml"


def test_hidden_effects_in_the_registry_units(tmp_path):
    hidden = ('[[effect]]\nkind = "maxwell2"\nk3_N_per_mm = 500.0\nd3_Ns_per_mm = 25000.0\n'
              '[[effect]]\nkind = "drive_ripple"\nratio = 17.3\na = 0.006\n'
              '[[effect]]\nkind = "pitch_pattern"\nc = 3\neps = [0.001, -0.001, 0.0]\n')
    t = load_truth(_truth(tmp_path, hidden), {"A"}, 0.05)
    assert t.effects == {"maxwell2", "drive_ripple", "pitch_pattern"}
    assert t.effect_params.maxwell2_k_N_per_m == 500.0e3  # N/mm → N/m
    assert t.effect_params.maxwell2_d_Ns_per_m == 25000.0e3
    assert (t.effect_params.ripple_ratio, t.effect_params.ripple_amplitude) == (17.3, 0.006)
    assert float(t.material.p1_N_per_m) == pytest.approx(float(load_params().material.p1_N_per_m))
    assert t.friction == {"A": FRICTION_A}
    # eps in link order, met by the sprocket in falling order: (0, −1, 1)·10⁻³, one harmonic of (2/3)·|E₁|·p
    assert t.effect_params.pitch_cavities == 3.0
    assert t.effect_params.pitch_deviation_m == pytest.approx(2 / 3 * abs(-1e-3 * np.exp(-2j * np.pi / 3)
                                                                       + 1e-3 * np.exp(-4j * np.pi / 3)) * 0.05)


@pytest.mark.parametrize("hidden, where, expected", [
    ('[[effect]]\nkind = "drive_ripple"\nratio = 17.3\na = "large"\n', "[[effect]] 1 (drive_ripple), a",
     "expected a number, got 'large'"),
    ('[[effect]]\nkind = "drive_ripple"\nratio = 17.3\n', "[[effect]] 1 (drive_ripple), a", "got None"),
    ('[[effect]]\nkind = "ripple"\n', "[[effect]] 1, kind", "expected one of drive_ripple, fixed_line"),
    ("[[effect]\n", None, "not valid TOML"),
])
def test_malformed_hidden_file_is_named(tmp_path, hidden, where, expected):
    with pytest.raises(DatasetError) as exc:
        load_truth(_truth(tmp_path, hidden), {"A"}, 0.05)
    assert exc.value.file == str(tmp_path / "hidden.toml")
    assert exc.value.where == where
    assert expected in str(exc.value)


def test_a_rail_without_truth_is_named(tmp_path):
    with pytest.raises(DatasetError, match=r"truth\.toml, \[friction\.B\]: missing; expected μ0, G, H of every rail"):
        load_truth(_truth(tmp_path), {"A", "B"}, 0.05)


@pytest.mark.skipif(not (SHARED / "rig-example" / "hidden.toml").exists(), reason="shared datasets absent")
def test_cli_refuses_a_malformed_truth_before_writing(tmp_path, capsys):
    """As a user types it: one line naming file, field and what was expected, exit 2, nothing written."""
    bad = tmp_path / "truth"
    bad.mkdir()
    shutil.copy(SHARED / "rig-example" / "truth.toml", bad / "truth.toml")
    (bad / "hidden.toml").write_text('[[effect]]\nkind = "maxwell2"\nk3_N_per_mm = 500.0\n')
    out = tmp_path / "out"
    code = main(["close-loop", str(SHARED / "rig-example"), "--out", str(out), "--truth", str(bad)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "hidden.toml, [[effect]] 1 (maxwell2), d3_Ns_per_mm: expected a number" in err[0]
    assert not out.exists()


@pytest.mark.skipif(not (SHARED / "rig-example" / "hidden.toml").exists(), reason="shared datasets absent")
def test_shared_truth_reads(tmp_path):
    t = load_truth(SHARED / "rig-example", {"A", "B"}, 0.05)
    assert t.effects == {"maxwell2", "drive_ripple"}
    assert t.friction["B"][1] < 0  # rail B sticks and slips

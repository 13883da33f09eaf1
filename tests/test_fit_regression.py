"""The fits give the results they gave before they shared one solver (issue 11: a redesign, not new physics).

tests/fixtures/fit_regression.json holds the results of the small fits of
tests/_fit_regression_cases.py as the pre-refactor code (commit 8bec030)
computed them, with the command that made it; here the current code runs the
same fits.  An entry rewritten since says so in ``updated`` (commit and reason):
the friction entry was remade when the time step became a traced value, which
changes float32 rounding, not the fitting code.  The material diagnosis is no longer compared: F⁺ of k1, d2 became the
element's total force and effects are accepted on held-out tests (issues 13, 14),
which change its results by design; tests/test_material_effects.py checks it
against the truth instead.  Tolerances: p1–p5 to 1e-6 relative, the spectral fits to 1e-4
(float32 simulations), the close-loop report the same decisions and numbers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import _fit_regression_cases as cases
from fitting.select import RUN_RULE

SAVED = json.loads((Path(__file__).parent / "fixtures" / "fit_regression.json").read_text())


def test_fixture_says_how_it_was_made():
    assert SAVED["made_by"].startswith("PYTHONPATH=. python3 tests/fixtures/make_fit_regression.py")
    assert SAVED["commit"]


def test_hysteresis_fit_is_unchanged():
    now, before = cases.hysteresis_case(), SAVED["hysteresis"]
    np.testing.assert_allclose(now["params_si"], before["params_si"], rtol=1e-6)
    np.testing.assert_allclose(now["start_losses_N2"], before["start_losses_N2"], rtol=1e-6)
    np.testing.assert_allclose(now["std_si"], before["std_si"], rtol=1e-6)


@pytest.mark.slow
def test_friction_fit_is_unchanged(tmp_path):
    now, before = cases.friction_case(tmp_path), SAVED["friction"]
    np.testing.assert_allclose(now["theta"], before["theta"], rtol=1e-4)
    np.testing.assert_allclose(now["std"], before["std"], rtol=1e-3)
    np.testing.assert_allclose(now["start_costs"], before["start_costs"], rtol=1e-6)


@pytest.mark.slow
def test_close_loop_report_is_unchanged(tmp_path):
    # The close loop simulates its virtual rig and its candidates in float32.  The fixture predates the
    # faster stepper (issue 12), which computes the same model in another order: float64 records agree to
    # 1e-11 (benchmarks/stepper_records.py), float32 ones round differently, which moves the virtual data's
    # spectral error by ~6e-4 and the rejected (unidentifiable) pitch_pattern's fitted deviation by tens of
    # per cent.  So: the same decisions exactly, the errors to 1e-2, every rejected candidate still below the
    # acceptance threshold.  (With the stepper of the fixture's commit the report matched to 1e-4.)
    now, before = cases.close_loop_case(tmp_path), SAVED["close_loop"]
    assert [e["name"] for e in now["effects"]] == [e["name"] for e in before["effects"]]
    assert [e["name"] for e in now["rejected"]] == [e["name"] for e in before["rejected"]]
    for e in now["rejected"]:
        assert not e["criterion_gain"] > RUN_RULE.min_bic_gain, e["name"]
    for e_now, e_before in zip(now["effects"], before["effects"]):
        for k, v in e_before["params"].items():
            assert e_now["params"][k] == pytest.approx(v, rel=1e-2), k
    for key in ("baseline", "final"):
        assert now[key]["spectral_error_db"] == pytest.approx(before[key]["spectral_error_db"], rel=1e-2)
    assert [(u["order_of"], u["runs"]) for u in now["unexplained"]] == [(u["order_of"], u["runs"])
                                                                        for u in before["unexplained"]]

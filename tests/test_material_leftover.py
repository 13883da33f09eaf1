"""The leftover material residual: its excess over the noise and where it sits (rate, level, cycle, branch, drift)."""

from __future__ import annotations

import json

import numpy as np

from fitting import virtual_tensile_test
from fitting.hysteresis import HysteresisProblem
from fitting.hysteresis_data import HysteresisData
from fitting.material import analyse_residuals, branch_and_cycle, material_leftover
from fitting.material.leftover import COLUMNS
from jaxchain.params import ZenerParams

TRUTH = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)


def test_leftover_names_the_branch_and_rate_that_carry_a_planted_offset():
    tests = tuple(virtual_tensile_test(TRUTH, 3, rate, 20.0, 300.0, dt, cycles=2, force_noise_N=1.0, seed=k)
                  for k, (rate, dt) in enumerate(((0.5e-3, 5e-3), (5e-3, 5e-4))))
    problem = HysteresisProblem.build(HysteresisData(tests, 3))
    rng = np.random.default_rng(7)
    residual, planted = [], []
    for i, t in enumerate(tests):
        loading, _ = branch_and_cycle(problem.drive_displacement_m[i])
        offset = np.where(~loading, 3.0, 0.0) if i == 0 else np.zeros(t.n_samples)  # unloading of the slow test
        residual.append(rng.standard_normal(t.n_samples) + offset)
        planted.append(offset)
    left = material_leftover(analyse_residuals(problem, tuple(residual), label="toy"))
    share = sum(float(np.sum(p**2)) for p in planted) / sum(t.n_samples for t in tests)
    # the noise comes from the measured force (σ = 1 N there), the excess is the planted offset's RMS
    assert abs(left.noise_N - 1.0) < 0.05
    assert abs(left.excess_N - np.sqrt(share)) < 0.1 * np.sqrt(share)
    assert left.above_noise
    assert left.largest["branch"] == "unloading" and left.largest["rate"] == "0.5"
    assert left.largest["drift"] == tests[0].test_id
    assert tuple(left.signature.columns) == COLUMNS
    assert set(left.signature.aspect) == {"rate", "level", "cycle", "branch", "drift"}
    unloading = left.signature[(left.signature.aspect == "branch") & (left.signature.group == "unloading")].iloc[0]
    assert unloading.mean_N > 1.0  # the planted +3 N, diluted by the fast test's unloading
    json.dumps(left.to_json_dict())
    assert "unloading" in left.summary()


def test_leftover_of_pure_noise_is_noise():
    tests = (virtual_tensile_test(TRUTH, 3, 5e-3, 20.0, 300.0, 5e-4, cycles=2, force_noise_N=1.0, seed=3),)
    problem = HysteresisProblem.build(HysteresisData(tests, 3))
    noise = np.random.default_rng(1).standard_normal(tests[0].n_samples)
    left = material_leftover(analyse_residuals(problem, (noise,)))
    assert not left.above_noise and left.excess_N < 0.3

"""The fidelity ladder on data no rung of it made: a virtual rig simulated with a finer model than the fit's.

The records come from the 9-link-segment model at half its stability step; the fit's coarse rung is
K = 18 and its fine, reporting rung K = 9 at the step the convergence check picks, so no rung is the
model that made the data (no inverse crime: the fine rung differs from it by the step, the coarse one
by K and the step).  The truth is drawn with a seeded RNG, away from the start grid's points.
"""

import numpy as np
import pytest

from fitting.friction import fit_friction, start_grid
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import FrictionParams, build_model, load_dataset, load_params, load_rig
from jaxchain.params import ParameterSet
from jaxchain.rig import Run
from jaxchain.simulate import choose_time_step

DATA_K, COARSE_K, FINE_K = 9, 18, 9


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    rng = np.random.default_rng(2026)
    truth = FrictionParams(float(rng.uniform(0.16, 0.20)), float(rng.uniform(0.18, 0.30)), 2e-4)
    drift = FrictionParams(truth.mu0 * 1.08, truth.G_s_per_m * 0.7, 2e-4)  # friction.csv measured before the runs
    base = load_params()
    pset = ParameterSet(base.material, {"A": truth}, base.drive)
    runs = [Run(run_id(v, m, "A", 12), v, m, "A", 12) for v in (0.15, 0.30) for m in (10.0, 50.0)]
    folder = tmp_path_factory.mktemp("fine") / "ds"
    p = pset.for_run(0.30, 50.0, "A", 12)
    dt = choose_time_step(build_model(load_rig(), DATA_K), p)[0] / 2
    path = write_virtual_dataset(folder, pset, runs, duration_s=16.0, segment_links=DATA_K,
                                 friction_drift={"A": drift}, seed=5, dt_s=dt)
    return load_dataset(path), pset, truth


@pytest.mark.slow
def test_ladder_recovers_friction_of_a_finer_model_and_its_2_sigma_covers_it(case, tmp_path):
    ds, pset, truth = case
    grid = start_grid(np.array([truth.mu0 * 1.08, truth.G_s_per_m * 0.7, 2e-4]), 3)
    assert np.min(np.abs(grid[:, 0] - truth.mu0)) > 0.002  # the truth is no point of the start grid
    fit = fit_friction(ds, pset.material, pset.drive, build_model(ds.rig, COARSE_K), rails=["A"], run_in_s=4.0,
                       starts=3, iterations=3, fine_model=build_model(ds.rig, FINE_K), fine_iterations=4,
                       compare=False, state_dir=tmp_path, progress=False)
    r = fit.rails["A"]
    for name, tol in (("mu0", 0.03), ("G_s_per_m", 0.10)):
        value, std, true = r[name], r["std"][name], getattr(truth, name)
        assert value == pytest.approx(true, rel=tol), name
        assert abs(value - true) <= 2 * std, (name, value, std)
    info = r["fidelity"]
    assert info["reporting_model"].startswith(f"K={FINE_K} ")
    shift = info["std_parts"]["finer_step_shift"]
    assert all(abs(shift[k]) <= r["std"][k] for k in shift)  # the finer step's shift is part of the std

"""Friction identification on synthetic runs from the project's own simulator with known friction."""

import json

import numpy as np
import pytest

from fitting.friction import fit_friction, friction_csv_start
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import FrictionParams, build_model, load_dataset, load_params
from jaxchain.params import ParameterSet
from jaxchain.rig import Run

K = 10
TRUTH = {"A": FrictionParams(0.18, 0.25, 2e-4), "B": FrictionParams(0.26, -0.2, 1e-4)}
DRIFT = {"A": FrictionParams(0.20, 0.15, 2e-4), "B": FrictionParams(0.24, -0.1, 1e-4)}


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    base = load_params()
    pset = ParameterSet(base.material, TRUTH, base.drive)
    runs = [Run(run_id(v, m, "A", 12), v, m, "A", 12) for v, m in ((0.15, 50.0), (0.22, 10.0), (0.30, 50.0))]
    runs += [Run(run_id(v, m, "B", 12), v, m, "B", 12) for v, m in ((0.08, 50.0), (0.15, 10.0), (0.22, 50.0))]
    path = write_virtual_dataset(tmp_path_factory.mktemp("vrig") / "ds", pset, runs, duration_s=14.0,
                                 segment_links=K, friction_drift=DRIFT, seed=3)
    return load_dataset(path), pset


def test_friction_csv_start_is_the_drifted_plane(virtual):
    ds, _ = virtual
    start = friction_csv_start(ds, "A")
    assert start[0] == pytest.approx(0.20, abs=0.01) and start[1] == pytest.approx(0.15, abs=0.05)


@pytest.mark.parametrize("rail, tol_g, tol_mu", [("A", 0.15, 0.05), ("B", 0.30, 0.10)])
def test_recovers_friction_from_spectra(virtual, rail, tol_g, tol_mu, tmp_path):
    ds, pset = virtual
    fit = fit_friction(ds, pset.material, pset.drive, build_model(ds.rig, K), rails=[rail], run_in_s=5.0,
                       starts=3, iterations=4, grid_points=5, grid_rounds=3, state_dir=tmp_path, progress=False)
    r, truth = fit.rails[rail], TRUTH[rail]
    assert np.sign(r["G_s_per_m"]) == np.sign(truth.G_s_per_m)
    assert r["G_s_per_m"] == pytest.approx(truth.G_s_per_m, rel=tol_g)
    assert r["mu0"] == pytest.approx(truth.mu0, rel=tol_mu)
    assert fit.spectral_error_db["after"] < fit.spectral_error_db["before"]
    json.dumps(fit.to_json())

"""The small fits of tests/test_fit_regression.py, shared with the script that recorded their results."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from fitting import fit_hysteresis, virtual_tensile_test
from fitting.close_loop import CloseLoopConfig, close_loop
from fitting.close_loop_report import report_json
from fitting.friction import fit_friction
from fitting.hysteresis_data import HysteresisData
from fitting.material import diagnose_material
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import FrictionParams, build_model, load_dataset, load_params
from jaxchain.params import EffectParams, ParameterSet, ZenerParams
from jaxchain.rig import Run

TRUTH = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)
LAYOUT = ((0.05e-3, 500.0, 0.05), (0.5e-3, 1000.0, 0.005), (5e-3, 500.0, 5e-4))  # rate m/s, f_max N, interval s
K = 10


def _floats(tree) -> list[float]:
    return [float(v) for v in jax.tree_util.tree_leaves(tree)]


def _tensile(effects=(), effect_params=None) -> HysteresisData:
    tests = tuple(virtual_tensile_test(TRUTH, 3, rate, 20.0, f_max, dt, cycles=2, force_noise_N=1.0,
                                       displacement_noise_m=2e-6, seed=k, effects=effects,
                                       effect_params=effect_params)
                  for k, (rate, f_max, dt) in enumerate(LAYOUT))
    return HysteresisData(tests, 3)


def hysteresis_case() -> dict:
    """p1–p5 (SI), their std, the loss of every start: 6 starts, 10 Adam and 6 LM steps."""
    fit = fit_hysteresis(_tensile(), starts=6, adam_steps=10, lm_steps=6, batch_starts=3)
    return {"params_si": _floats(fit.params), "std_si": _floats(fit.fisher_std),
            "start_losses_N2": fit.start_losses_N2.tolist(), "rmse_N": fit.rmse_N}


def material_case() -> dict:
    """The diagnosis of tests with a slow second arm: effects, final parameters, decisions."""
    fx = EffectParams(maxwell2_k_N_per_m=800e3, maxwell2_d_Ns_per_m=40000e3)
    diag = diagnose_material(_tensile(("maxwell2",), fx), progress=False, base_starts=4, lm_steps=8)
    return {"effects": list(diag.effects), "params_si": _floats(diag.params),
            "maxwell2_si": [float(diag.effect_params.maxwell2_k_N_per_m),
                            float(diag.effect_params.maxwell2_d_Ns_per_m)],
            "final_rmse_N": diag.final_rmse_N, "baseline_rmse_N": diag.baseline_rmse_N,
            "decisions": [{"name": d.name, "accepted": d.accepted, "delta_bic": -d.criterion_gain,
                           "rmse_after_N": d.rmse_after_N} for d in diag.decisions]}


def friction_case(folder: Path) -> dict:
    """μ0, G, H and their std of one rail of a virtual rig: 3×3 starts, 3 LM iterations."""
    base = load_params()
    pset = ParameterSet(base.material, {"A": FrictionParams(0.18, 0.25, 2e-4)}, base.drive)
    runs = [Run(run_id(v, m, "A", 12), v, m, "A", 12) for v, m in ((0.15, 50.0), (0.22, 10.0), (0.30, 50.0))]
    path = write_virtual_dataset(folder / "ds", pset, runs, duration_s=10.0, segment_links=K, seed=3,
                                 friction_drift={"A": FrictionParams(0.20, 0.15, 2e-4)})
    ds = load_dataset(path)
    fit = fit_friction(ds, pset.material, pset.drive, build_model(ds.rig, K), rails=["A"], run_in_s=4.0,
                       starts=3, iterations=3, state_dir=folder, progress=False)
    r = fit.rails["A"]
    keys = ("mu0", "G_s_per_m", "H_m_per_N")
    return {"theta": [r[k] for k in keys], "std": [r["std"][k] for k in keys],
            "start_costs": np.asarray(fit.landscape["A"][1]).tolist(),
            "spectral_error_db": fit.spectral_error_db}


def close_loop_case(folder: Path) -> dict:
    """report.json of a short close loop on a virtual rig with a drive ripple (friction from friction.csv)."""
    fx = EffectParams(ripple_amplitude=0.01, ripple_ratio=17.25)
    runs = [Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in ((0.15, 50.0, 12), (0.22, 10.0, 12),
                                                                    (0.30, 50.0, 12))]
    path = write_virtual_dataset(folder / "ds", load_params(), runs, duration_s=12.0, segment_links=K, seed=7,
                                 effects=frozenset({"drive_ripple"}), effect_params=fx)
    ds = load_dataset(path)
    cfg = CloseLoopConfig(segment_links=K, run_in_s=4.0, fit_friction=False, effect_iterations=2,
                          candidates_per_round=1, max_effects=1,
                          faithful_fit=False)  # the fixture's path: its errors are the analysis model's
    rep = close_loop(ds, build_model(ds.rig, K), load_params(), cfg, state_dir=folder, progress=False,
                     log=lambda m: None)
    doc = report_json(rep)
    doc.pop("timings_s", None)
    return doc

"""Datasets in the measured format (DATA.md) made by the project's own simulator and testing machine.

A virtual rig writes dataset.toml, runs.csv, runs/<run_id>.csv (logger-filtered
acceleration plus white sensor noise) and friction.csv (the characteristic
measured at constant speeds, optionally drifted from the one in force during
the runs) — the same files a rig delivers, and nothing that says how they were
made.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from jaxchain.io import write_csv_atomic, write_text_atomic
from jaxchain.model import GRAVITY_M_S2, build_model
from jaxchain.params import EffectParams, FrictionParams, ParameterSet, ZenerParams
from jaxchain.rig import DEFAULT_RIG_PATH, Rig, Run, load_rig
from jaxchain.simulate import run_model

from .tensile import virtual_tensile_test


def run_id(speed_m_s: float, load_kg: float, rail: str, teeth: int) -> str:
    """The rig's naming: v0.22_m50_A_z12."""
    return f"v{speed_m_s:.2f}_m{load_kg:g}_{rail}_z{teeth}"


def write_virtual_dataset(out: str | Path, pset: ParameterSet, runs: list[Run], *, duration_s: float,
                          noise_m_s2: float = 0.02, segment_links: int = 4, seed: int = 0,
                          rig_toml: Path = DEFAULT_RIG_PATH, friction_drift: dict[str, FrictionParams] | None = None,
                          friction_noise: float = 0.004, effects: frozenset[str] = frozenset(),
                          effect_params: EffectParams = EffectParams(), dt_s: float | None = None) -> Path:
    """Simulate ``runs`` and write them as a dataset folder; returns its path.

    Args:
        pset: the parameters the runs are made with (friction per rail).
        friction_drift: per rail, the characteristic friction.csv reports instead of
            the one in force (default: the one in force); measured at 0, 10, 30,
            50 kg and 0.05–0.30 m/s with ``friction_noise`` scatter.
        effects, effect_params: model extensions in force during the runs
            (:mod:`jaxchain.effects`); nothing in the files declares them.
        dt_s: the simulations' time step (default: the stability rule's), e.g. a finer one than a fit's.
    """
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(rig_toml, out / "dataset.toml")
    rig: Rig = load_rig(out)
    rng = np.random.default_rng(seed)
    model = build_model(rig, segment_links)
    for r in runs:
        p = dataclasses.replace(pset.for_run(r.speed_m_s, r.load_kg, r.rail, r.teeth), effects=effect_params)
        rec = run_model(model, p, duration_s, dt_s=dt_s, progress=False, effects=effects).record
        accel = rec.accel_m_s2.to_numpy() + rng.normal(scale=noise_m_s2, size=len(rec))
        write_csv_atomic(pd.DataFrame({"time_s": rec.time_s, "accel_m_s2": accel}), out / "runs" / f"{r.run_id}.csv")
    write_csv_atomic(pd.DataFrame([{"run_id": r.run_id, "speed_m_s": r.speed_m_s, "load_kg": r.load_kg,
                                    "rail": r.rail, "teeth": r.teeth} for r in runs]), out / "runs.csv")
    rows = []
    for rail, fr in pset.friction.items():
        shown = (friction_drift or {}).get(rail, fr)
        for load in (0, 10, 30, 50):
            w = load * GRAVITY_M_S2 / rig.carry_length_m
            for v in (0.05, 0.1, 0.15, 0.2, 0.25, 0.3):
                mu = float(shown.mu0) + float(shown.G_s_per_m) * v + float(shown.H_m_per_N) * w
                rows.append({"rail": rail, "load_kg": load, "speed_m_s": v,
                             "mu": mu + rng.normal(scale=friction_noise)})
    write_csv_atomic(pd.DataFrame(rows), out / "friction.csv")
    return out


def write_virtual_hysteresis(out: str | Path, material: ZenerParams, tests: list[tuple[float, float, float, float]], *,
                             sample_links: int = 3, cycles: int = 3, force_noise_N: float = 1.0,
                             displacement_noise_m: float = 2e-6, seed: int = 0, rig_toml: Path = DEFAULT_RIG_PATH,
                             effects: frozenset[str] = frozenset(),
                             effect_params: EffectParams = EffectParams()) -> Path:
    """Cyclic tensile tests on the virtual testing machine, written as a dataset's hysteresis.csv.

    Args:
        tests: (rate m/s, f_min N, f_max N, sample interval s) of each test.
        effects, effect_params: material effects in force (``maxwell2``, ``stiffening``); undeclared.

    Returns:
        the dataset folder (dataset.toml with ``[sample] links`` and hysteresis.csv; no runs).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = Path(rig_toml).read_text(encoding="utf-8")
    if "[sample]" not in text:
        text += f"\n[sample]\nlinks = {sample_links}\n"
    write_text_atomic(text, out / "dataset.toml")
    rows = []
    for k, (rate, f_min, f_max, dt) in enumerate(tests):
        test_id = f"r{rate * 1e3:g}_f{f_max:g}"
        t = virtual_tensile_test(material, sample_links, rate, f_min, f_max, dt, cycles=cycles,
                                 force_noise_N=force_noise_N, displacement_noise_m=displacement_noise_m,
                                 seed=seed + k, test_id=test_id, effects=effects, effect_params=effect_params)
        rows.append(pd.DataFrame({"test_id": test_id, "rate_mm_s": rate * 1e3, "f_min_N": f_min, "f_max_N": f_max,
                                  "time_s": t.time_s, "displacement_mm": t.displacement_m * 1e3,
                                  "force_N": t.force_N}))
    write_csv_atomic(pd.concat(rows, ignore_index=True), out / "hysteresis.csv")
    return out

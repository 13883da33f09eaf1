# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Identifying the link material p1–p5 from cyclic tensile tests
#
# The chain links follow the force-dependent Zener_M law (MODEL.md 2):
# k1 = p1 + p4·F⁺, k2 = p2, d2 = p3 + p5·F⁺. A short chain sample is
# stretched and relaxed on a testing machine at several crosshead rates and
# force ranges (`hysteresis.csv`); `fitting.fit_hysteresis` fits p1–p5 to all
# tests jointly (many starts at once, Adam then Levenberg–Marquardt on
# forward-mode Jacobians, docs/hysteresis.md).
#
# This notebook fits a dataset folder — `../shared/data/rig-baseline` when it
# lies beside the clone, otherwise a virtual dataset made with the virtual
# testing machine (`fitting.virtual_tensile_test`) from known parameters — and
# shows the parameters with their standard deviations beside the truth, and
# the measured and fitted hysteresis loops.
#
# Size: `JAXCHAIN_NOTEBOOK_QUICK=1` fits three tests with 4 starts and fewer
# iterations (under a minute on a laptop CPU); the default is the full fit of
# the `jaxchain fit-hysteresis` command (every test, 64 starts).
# `JAXCHAIN_DATASET=DIR` fits another dataset folder.

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from fitting import fit_hysteresis, load_hysteresis, virtual_tensile_test
from fitting.hysteresis import PAPER_UNITS, PARAMETERS
from fitting.hysteresis_data import HysteresisData
from jaxchain.params import ZenerParams, load_params

QUICK = os.environ.get("JAXCHAIN_NOTEBOOK_QUICK", "0") not in ("", "0")


def repository_root(start: Path) -> Path:
    """The folder holding pyproject.toml, from the notebook's working folder upwards."""
    for folder in (start, *start.parents):
        if (folder / "pyproject.toml").exists():
            return folder
    return start


ROOT = repository_root(Path.cwd().resolve())
BASELINE = ROOT.parent / "shared" / "data" / "rig-baseline"
DATASET = Path(os.environ["JAXCHAIN_DATASET"]) if "JAXCHAIN_DATASET" in os.environ else (
    BASELINE if (BASELINE / "hysteresis.csv").exists() else None)
print("quick" if QUICK else "full", "size; dataset:", DATASET or "virtual (made below)")

# %% [markdown]
# ## The tests
#
# Without a dataset, the virtual testing machine makes one: a 3-link sample
# with known parameters, three rates and two force ranges, with the noise
# levels of the example data (1 N on the force, 2 µm on the displacement).

# %%
truth: ZenerParams | None = None
if DATASET is not None:
    data = load_hysteresis(DATASET)
    if (DATASET / "truth.toml").exists():
        truth = load_params(DATASET / "truth.toml").material
else:
    truth = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 3.0, 1.5)
    specs = [(5e-5, 500.0, 0.05), (5e-4, 1000.0, 5e-3), (5e-3, 500.0, 5e-4), (5e-3, 200.0, 2e-4)]
    data = HysteresisData(tuple(
        virtual_tensile_test(truth, 3, rate, 20.0, f_max, dt, cycles=2, force_noise_N=1.0, displacement_noise_m=2e-6,
                             seed=k)
        for k, (rate, f_max, dt) in enumerate(specs)), sample_links=3)

if QUICK and len(data.tests) > 3:  # one test per rate, the middle force range where there is one
    by_rate: dict[float, list] = {}
    for t in data.tests:
        by_rate.setdefault(t.rate_m_per_s, []).append(t)
    picked = [sorted(ts, key=lambda t: t.f_max_N)[len(ts) // 2] for ts in by_rate.values()][:3]
    data = HysteresisData(tuple(picked), data.sample_links, data.source)

pd.DataFrame([{"test": t.test_id, "rate (mm/s)": t.rate_m_per_s * 1e3, "f_min (N)": t.f_min_N, "f_max (N)": t.f_max_N,
               "samples": t.n_samples, "duration (s)": float(t.time_s[-1])} for t in data.tests])

# %% [markdown]
# ## The fit
#
# All tests at once; the starts spread over a factor 4 around a physically
# sensible guess. The starts are run in batches that are saved to a
# checkpoint folder, so an interrupted fit resumes (`jaxchain fit-hysteresis`
# does the same in `OUT/hysteresis_state/`).

# %%
settings = dict(starts=4, adam_steps=20, lm_steps=8) if QUICK else dict(starts=64)
checkpoint = Path(tempfile.mkdtemp(prefix="hysteresis_state_"))
fit = fit_hysteresis(data, batch_starts=16, checkpoint=checkpoint, **settings)
print(fit.summary())

# %% [markdown]
# ## Parameters
#
# In the paper's units; the standard deviations come from the Gauss–Newton
# (Fisher) approximation at the optimum. Where the truth is known the last
# columns compare with it.

# %%
true_values = [float(v) for v in truth.to_paper_units().values()] if truth is not None else [None] * 5  # p1 … p5
rows = []
for name, unit, entry, true in zip(PARAMETERS, PAPER_UNITS, fit.paper_units().values(), true_values):
    row = {"parameter": name, "unit": unit, "fitted": entry["value"], "std": entry["std"]}
    if true is not None:
        row |= {"truth": true, "error (%)": 100 * (entry["value"] / true - 1),
                "error / std": (entry["value"] - true) / entry["std"]}
    rows.append(row)
table = pd.DataFrame(rows).set_index("parameter")
table

# %%
pd.DataFrame(fit.correlations, index=PARAMETERS, columns=PARAMETERS).round(3)

# %% [markdown]
# ## Measured and fitted loops
#
# Force over displacement per test, the residual over time beneath. A fit
# that explains the data leaves residuals at the noise level without
# structure; structured residuals point at effects the Zener_M law lacks.

# %%
fig = fit.figure()
fig

# %%
noise = np.sqrt(np.mean([np.var(np.diff(t.force_N, 2)) / 6.0 for t in data.tests]))  # from the data alone
print(f"RMSE {fit.rmse_N:.3f} N; force noise estimated from the data {noise:.3f} N "
      f"(ratio {fit.rmse_N / noise:.3f}: 1 means the model explains everything but the noise)")
fig_c, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
ax.semilogy(np.sort(fit.start_losses_N2), "o-")
ax.set(xlabel="start (sorted)", ylabel="final loss (N²)", title="every start's final loss")
plt.show()

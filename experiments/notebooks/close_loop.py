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
# # Closing the loop on measured data: what does the model lack?
#
# A real rig always holds effects no model declares. `fitting.close_loop`
# fits the base model (material from the hysteresis tests, each rail's
# friction from the runs), follows the lines of the residual spectra across
# runs of different speed and teeth (locked to the meshing frequency, the
# sprocket rotation — or fixed in Hz), ranks the effects of the catalog
# (`jaxchain.effects`) by the signatures they leave, fits the best
# candidates through the simulator on the runs that point to them, and adds
# one only when a penalised criterion (BIC) and the spectral error say it
# explains the residual on the runs it was not fitted on too
# (docs/close-loop.md).
#
# Size: the default runs `../shared/data/rig-example` (the recommended
# reduced model, about half an hour on a laptop CPU); `JAXCHAIN_NOTEBOOK_QUICK=1`
# makes a small virtual rig with a drive ripple locked to a gear ratio in it
# instead — nothing in its files says so — and closes the loop on that
# (about a minute; also when rig-example is not beside the clone).
# `JAXCHAIN_DATASET=DIR` runs another dataset folder.

# %%
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt  # in Jupyter this selects the inline backend, which shows figures
import pandas as pd

from fitting.close_loop import CloseLoopConfig, close_loop
from fitting.close_loop_report import report_markdown, residual_figure
from fitting.virtual_rig import run_id, write_virtual_dataset
from jaxchain import build_model, load_dataset, load_params
from jaxchain.params import EffectParams
from jaxchain.rig import Run

QUICK = os.environ.get("JAXCHAIN_NOTEBOOK_QUICK", "0") not in ("", "0")
plt.rcParams["figure.dpi"] = 70  # keeps the saved notebook small
SHARED = Path("../../../shared/data/rig-example")

# %% [markdown]
# ## The dataset

# %%
pset = load_params()
if QUICK or not (SHARED.exists() or "JAXCHAIN_DATASET" in os.environ):
    runs = [Run(run_id(v, m, "A", z), v, m, "A", z) for v, m, z in ((0.15, 50, 12), (0.22, 10, 12), (0.30, 50, 12),
                                                                   (0.22, 50, 8))]
    folder = Path(tempfile.mkdtemp()) / "virtual-rig"
    write_virtual_dataset(folder, pset, runs, duration_s=14.0, segment_links=10, seed=2,
                          effects=frozenset({"drive_ripple"}),
                          effect_params=EffectParams(ripple_amplitude=0.0072, ripple_ratio=17.25))
    # the quick size reports the analysis model's fit: the faithful refit (full chain) would take minutes
    config = CloseLoopConfig(segment_links=10, run_in_s=5.0, fit_friction=False, faithful_fit=False)
else:
    folder = Path(os.environ.get("JAXCHAIN_DATASET", SHARED))
    config = CloseLoopConfig()
ds = load_dataset(folder)
pd.DataFrame([vars(r) for r in ds.runs])

# %% [markdown]
# ## Fit, diagnose, extend

# %%
report = close_loop(ds, build_model(ds.rig, config.segment_links), pset, config, progress=not QUICK)
print(f"spectral error: {report.baseline['spectral_error_db']:.2f} dB (base model) → "
      f"{report.final['spectral_error_db']:.2f} dB (extended)")

# %% [markdown]
# ## The decisions
#
# Every effect added, with its parameters and the evidence; every candidate
# not added, and why; every residual line no effect explains.

# %%
print(report_markdown(report, None))

# %% [markdown]
# ## Residuals before and after
#
# Measured minus model level of each steady-sliding run: the lines the base
# model misses, and what is left once the effects are in.

# %%
fig = residual_figure(report)
plt.show()

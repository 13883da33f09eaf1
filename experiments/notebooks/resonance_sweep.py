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
# # A resonance sweep, its Campbell diagram, and a design recommendation
#
# The sprocket's polygon effect excites the chain at the meshing frequency
# f_z = v/p and its harmonics k·f_z (MODEL.md 5). Where an order k·f_z meets a
# natural frequency of the loaded chain, the chain resonates: the speeds
# v = p·f_n/k are the ones to avoid. The polygon effect's strength falls with
# the number of teeth z (speed fluctuation 1 − cos(π/z)).
#
# This notebook runs one ensemble (`jaxchain.ensemble`) over conveying speed ×
# number of teeth on the built-in 9 m rig, computes the modal frequencies of
# the linearised chain at several speeds (`jaxchain.stability`, which includes
# the friction's tension dependence in the slide bends), draws the Campbell
# diagram (meshing orders over the modal frequencies) beside the simulated
# amplitudes, and recommends a number of teeth and the speed bands to avoid.
#
# Size: `JAXCHAIN_NOTEBOOK_QUICK=1` runs 20 speeds × 2 sprockets on a coarse
# reduced model (K = 10 links per segment, 5 s runs) in well under a minute;
# the default runs 160 speeds × 4 sprockets, K = 4, 30 s runs (minutes on a
# CPU, seconds on a GPU).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from jaxchain import load_params, load_rig
from jaxchain.ensemble import ensemble
from jaxchain.simulate import cached_model
from jaxchain.stability import modal_frequencies

QUICK = os.environ.get("JAXCHAIN_NOTEBOOK_QUICK", "0") not in ("", "0")
if QUICK:
    K, N_SPEEDS, TEETH, DURATION_S, RUN_IN_S, N_LINEAR, MODES = 10, 20, [8, 16], 5.0, 2.0, 3, 6
else:
    K, N_SPEEDS, TEETH, DURATION_S, RUN_IN_S, N_LINEAR, MODES = 4, 160, [8, 12, 16, 20], 30.0, 10.0, 8, 12
LOAD_KG, RAIL = 50.0, "A"
SPEED_BAND = (0.04, 0.30)  # the operating range considered, m/s
ORDERS = (1, 2, 3)

rig, pset = load_rig(), load_params()
model = cached_model(rig, K)
speeds = np.linspace(*SPEED_BAND, N_SPEEDS)
print(f"{'quick' if QUICK else 'full'} size: {N_SPEEDS} speeds × {len(TEETH)} sprockets, K = {K} "
      f"({model.segments} segments), {DURATION_S:g} s runs, run-in {RUN_IN_S:g} s")

# %% [markdown]
# ## The ensemble: every (speed, teeth) variant in one compiled computation

# %%
variants = pd.DataFrame([(v, z) for z in TEETH for v in speeds], columns=["speed_m_s", "teeth"])
res = ensemble(variants, rig, pset, load_kg=LOAD_KG, rail=RAIL, duration_s=DURATION_S, run_in_s=RUN_IN_S,
               segment_links=K, progress=False)
m = res.metrics.copy()
m["amplitude_m_s2"] = 0.5 * m.accel_p2p_m_s2  # maximum acceleration amplitude of the tracked link after run-in
print(f"time step {res.dt_s:.3g} s; {int(m.diverged.sum())} of {len(m)} variants diverged")
m[["speed_m_s", "teeth", "meshing_frequency_Hz", "amplitude_m_s2", "accel_rms_m_s2", "dominant_frequency_Hz"]].head()

# %% [markdown]
# ## The linearised chain: modal frequencies over speed
#
# The steady sliding state (and so the tension and the natural frequencies)
# changes with speed through the friction characteristic; the modal
# frequencies are computed at a few speeds and interpolated.

# %%
lin_speeds = np.linspace(*SPEED_BAND, N_LINEAR)
modal = np.array([modal_frequencies(model, pset.for_run(v, LOAD_KG, RAIL, TEETH[0]), MODES)[0] for v in lin_speeds])
linear = pd.DataFrame(modal, index=pd.Index(lin_speeds, name="speed_m_s"),
                      columns=[f"mode {n + 1} (Hz)" for n in range(MODES)])
linear.round(3)


# %%
def modal_at(v: float) -> np.ndarray:
    """Modal frequencies (Hz) at speed v, interpolated between the computed speeds."""
    return np.array([np.interp(v, lin_speeds, modal[:, n]) for n in range(MODES)])


# Campbell crossings: the speed at which order k·f_z = k·v/p meets mode n (a fixed point of v = p·f_n(v)/k)
crossings = []
for k in ORDERS:
    for n in range(MODES):
        v = rig.pitch_m * modal[0, n] / k
        for _ in range(20):
            v = rig.pitch_m * modal_at(v)[n] / k
        if SPEED_BAND[0] <= v <= SPEED_BAND[1]:
            crossings.append({"order": k, "mode": n + 1, "speed_m_s": v, "frequency_Hz": k * v / rig.pitch_m})
crossings = pd.DataFrame(crossings).sort_values("speed_m_s").reset_index(drop=True)
crossings.round(4)

# %% [markdown]
# ## Campbell diagram and simulated amplitudes
#
# Top: modal frequencies (black) over speed with the meshing orders k·f_z
# (coloured); circles mark the crossings inside the operating band. Bottom:
# the simulated maximum amplitude over speed for each sprocket, with the
# crossings as vertical lines — the peaks sit at crossings.

# %%
colours = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 9), sharex=True, layout="constrained")
for n in range(MODES):
    ax.plot(lin_speeds, modal[:, n], "k-", lw=1.0, label="modal frequencies" if n == 0 else None)
v = np.linspace(*SPEED_BAND, 100)
for k in ORDERS:
    ax.plot(v, k * v / rig.pitch_m, color=colours[k], lw=1.3, label=f"order {k}: {k}·f_z")
    c = crossings[crossings.order == k]
    ax.plot(c.speed_m_s, c.frequency_Hz, "o", mfc="none", color=colours[k], ms=8)
ax.set(ylabel="frequency (Hz)", ylim=(0, min(modal.max() * 1.05, 3 * SPEED_BAND[1] / rig.pitch_m)),
       title=f"Campbell diagram: rail {RAIL}, {LOAD_KG:g} kg, K = {K}")
ax.legend(fontsize=8, loc="upper left")
for z in TEETH:
    g = m[m.teeth == z]
    ax2.plot(g.speed_m_s, g.amplitude_m_s2, ".-", label=f"z = {z}")
for r in crossings.itertuples():
    ax2.axvline(r.speed_m_s, color=colours[r.order], lw=0.7, alpha=0.6)
ax2.set(xlabel="conveying speed (m/s)", ylabel="max acceleration amplitude (m/s²)", yscale="log",
        title="simulated amplitude after run-in; lines: Campbell crossings (colour = order)")
ax2.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## Design recommendation
#
# * **Teeth**: the sprocket with the lowest worst-case amplitude over the
#   operating band (more teeth: a weaker polygon effect, a larger sprocket).
# * **Speed bands to avoid**: for that sprocket, the speeds where the
#   amplitude exceeds 1.5× its median over the band, merged into bands, each
#   with the Campbell crossings that explain it.

# %%
summary = m.groupby("teeth").agg(max_amplitude_m_s2=("amplitude_m_s2", "max"),
                                 median_amplitude_m_s2=("amplitude_m_s2", "median"),
                                 median_rms_m_s2=("accel_rms_m_s2", "median"))
summary["polygon 1 − cos(π/z)"] = 1 - np.cos(np.pi / summary.index.to_numpy(float))
best_teeth = int(summary.max_amplitude_m_s2.idxmin())
summary


# %%
def bands_to_avoid(g: pd.DataFrame, factor: float = 1.5) -> list[tuple[float, float]]:
    """Contiguous speed ranges where the amplitude exceeds ``factor`` × its median (widened by half a speed step)."""
    g = g.sort_values("speed_m_s")
    v, a = g.speed_m_s.to_numpy(), g.amplitude_m_s2.to_numpy()
    step = v[1] - v[0] if len(v) > 1 else 0.0
    high = a > factor * np.nanmedian(a)
    bands, start = [], None
    for i, h in enumerate(high):
        if h and start is None:
            start = i
        if start is not None and (not h or i == len(v) - 1):
            end = i if h else i - 1
            bands.append((max(SPEED_BAND[0], v[start] - step / 2), min(SPEED_BAND[1], v[end] + step / 2)))
            start = None
    return bands


bands = bands_to_avoid(m[m.teeth == best_teeth])
lines = [f"Recommended sprocket: z = {best_teeth} teeth (worst-case amplitude "
         f"{summary.max_amplitude_m_s2[best_teeth]:.3g} m/s² over {SPEED_BAND[0]:g}–{SPEED_BAND[1]:g} m/s, against "
         f"{summary.max_amplitude_m_s2.max():.3g} m/s² for z = {int(summary.max_amplitude_m_s2.idxmax())})."]
if bands:
    for lo, hi in bands:
        near = crossings[(crossings.speed_m_s >= lo - 0.01) & (crossings.speed_m_s <= hi + 0.01)]
        why = ", ".join(f"order {r.order} × mode {r.mode} at {r.speed_m_s:.3f} m/s"
                        for r in near.itertuples()) or "no crossing"
        lines.append(f"Avoid {lo:.3f}–{hi:.3f} m/s ({why}).")
else:
    lines.append("No speed in the band exceeds 1.5× the median amplitude for this sprocket.")
if QUICK:
    lines.append("(Quick size: a coarse model and few speeds; run the default size before acting on this.)")
print("\n".join(lines))

"""Resonance sweep (the paper's Fig. 6): maximum acceleration amplitude over meshing frequency.

    python experiments/resonance_sweep.py [--speeds 200] [--duration 30] [--run-in 10] [--out out/resonance_sweep]
    python experiments/resonance_sweep.py --quick      # tiny, for the tests
    python experiments/resonance_sweep.py --full       # 540 links (K = 1)

One vmapped ensemble of ≥ 200 speeds over 0.04–0.30 m/s (f_z = v/p =
1.2–9 Hz), rail A, 50 kg, 12 teeth, reduced model K = 4, 10 s run-in and a
20 s record. The "maximum amplitude" of a variant is half the peak-to-peak
acceleration of the tracked link after run-in; the line amplitudes at k·f_z
(k = 1, 2, 3) show which meshing order resonates. Their peaks are compared
with the linearised chain: the undamped natural frequencies
(jaxchain.natural_frequencies) and the modal frequencies of the full
linearisation (jaxchain.stability.modal_frequencies, which include the
friction's tension dependence in slide bends). Writes the sweep, the peaks
and the linear frequencies as CSV, the sweep (Fig. 6) and a Campbell diagram
as PNG; prints PASS/FAIL for MODEL.md 9's conclusions 5 and 7 (resonance part).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import signal

from _common import Experiment, mpl, parser, segment_links, spearman, use_cpu_devices
from jaxchain import load_params, load_rig, natural_frequencies
from jaxchain.ensemble import ensemble
from jaxchain.simulate import cached_model
from jaxchain.stability import modal_frequencies

NAME = "resonance_sweep"
ORDERS = (1, 2, 3)
MODES = 16
"""Linearised modes computed (up to ≈ 50 Hz on the 9 m rig); the Campbell plot shows those below 3·f_z."""
MATCH_TOLERANCE = 0.03
"""A line-amplitude peak is explained when k·f_z lies within 3 % of a linearised frequency."""
PEAK_PROMINENCE = np.log(1.5)
"""A line-amplitude peak rises at least 1.5× above the curve on both sides (log-amplitude prominence)."""
MAX_PEAK_PROMINENCE = np.log(1.25)
"""A peak of the maximum amplitude (a noisier statistic, on a rising background) rises ≥ 1.25× above both sides
after a 5-point running median."""
HARMONIC_TOLERANCE_HZ = 0.25
"""The dominant line is the meshing harmonic k·f_z when within two Welch bins (0.12 Hz each)."""


def linear_frequencies(model, pset, speeds, *, load_kg, rail, teeth, modes=MODES) -> pd.DataFrame:
    """Natural (undamped) and modal (full linearisation) frequencies per speed, one row per (speed, mode)."""
    rows = []
    for v in speeds:
        p = pset.for_run(float(v), load_kg, rail, teeth)
        nat = natural_frequencies(model, p, modes)
        mod, decay = modal_frequencies(model, p, modes)
        for n in range(modes):
            rows.append({"speed_m_s": float(v), "mode": n + 1, "natural_Hz": nat[n], "modal_Hz": mod[n],
                         "modal_decay_per_s": decay[n]})
    return pd.DataFrame(rows)


def interpolated(lin: pd.DataFrame, speed: float, column: str) -> np.ndarray:
    """The linearised frequencies (modes,) at ``speed`` by linear interpolation over the computed speeds."""
    out = []
    for _, g in lin.groupby("mode"):
        out.append(np.interp(speed, g.speed_m_s, g[column]))
    return np.array(out)


def find_peaks_log(y: np.ndarray, prominence: float = PEAK_PROMINENCE, median: int = 1) -> np.ndarray:
    """Indices of peaks of y whose log-prominence ≥ ``prominence`` (after a running median of ``median`` points)."""
    ly = np.log(np.maximum(np.asarray(y, float), 1e-12))
    if median > 1:
        ly = signal.medfilt(ly, median)
    idx, _ = signal.find_peaks(ly, prominence=prominence)
    return idx


def match(k: int, f_z: float, speed: float, lin: pd.DataFrame) -> dict:
    """Nearest linearised mode to the resonance k·f_z = f_n, for both kinds of linear frequency."""
    out = {}
    for col in ("modal_Hz", "natural_Hz"):
        f = interpolated(lin, speed, col)
        n = int(np.argmin(np.abs(k * f_z - f)))
        out |= {f"{col[:-3]}_mode": n + 1, f"{col[:-3]}_Hz": f[n], f"{col[:-3]}_error": k * f_z / f[n] - 1.0}
    return out


def sweep_peaks(m: pd.DataFrame, lin: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Peaks of each order's line amplitude, and of the maximum amplitude, matched to linear modes."""
    fz, v = m.meshing_frequency_Hz.to_numpy(), m.speed_m_s.to_numpy()
    order_rows = []
    for k in ORDERS:
        for i in find_peaks_log(m[f"meshing_amp_h{k}_m_s2"].to_numpy()):
            order_rows.append({"order": k, "speed_m_s": v[i], "meshing_frequency_Hz": fz[i],
                               "resonance_Hz": k * fz[i], "line_amplitude_m_s2": m[f"meshing_amp_h{k}_m_s2"].iloc[i],
                               **match(k, fz[i], v[i], lin)})
    max_rows = []
    median = 5 if len(m) >= 50 else 1
    for i in find_peaks_log(m.amplitude_m_s2.to_numpy(), MAX_PEAK_PROMINENCE, median):
        # which resonance: the dominant line's meshing order k, and the mode nearest k·f_z
        f_dom = float(m.dominant_frequency_Hz.iloc[i])
        k = max(1, int(round(f_dom / fz[i])))
        f = interpolated(lin, v[i], "modal_Hz")
        decay = interpolated(lin, v[i], "modal_decay_per_s")
        n = int(np.argmin(np.abs(k * fz[i] - f)))
        max_rows.append({"speed_m_s": v[i], "meshing_frequency_Hz": fz[i], "amplitude_m_s2": m.amplitude_m_s2.iloc[i],
                         "dominant_frequency_Hz": f_dom, "order": k,
                         "dominant_is_harmonic": abs(f_dom - k * fz[i]) <= HARMONIC_TOLERANCE_HZ,
                         "modal_mode": n + 1, "modal_Hz": f[n], "modal_error": k * fz[i] / f[n] - 1.0,
                         "half_power_halfwidth": decay[n] / (2 * np.pi * f[n])})
    return pd.DataFrame(order_rows), pd.DataFrame(max_rows)


def plot_sweep(m: pd.DataFrame, lin: pd.DataFrame, order_peaks: pd.DataFrame, max_peaks: pd.DataFrame, title: str):
    """Top: maximum amplitude over meshing frequency (Fig. 6); bottom: line amplitudes of orders 1–3."""
    plt = mpl()
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 7.5), sharex=True, constrained_layout=True)
    fz = m.meshing_frequency_Hz
    ax.plot(fz, m.amplitude_m_s2, "k.-", ms=2.5, lw=0.8, label="max |a| after run-in")
    if len(max_peaks):
        ax.plot(max_peaks.meshing_frequency_Hz, max_peaks.amplitude_m_s2, "rv", ms=6, label="peaks")
    mid = float(np.median(m.speed_m_s))
    f_lin = interpolated(lin, mid, "modal_Hz")
    colours = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
    ymax = float(np.nanmax(m.amplitude_m_s2))
    for k in ORDERS:
        for n, f in enumerate(f_lin[:8]):
            if fz.min() <= f / k <= fz.max():
                ax.axvline(f / k, color=colours[k], lw=0.6, alpha=0.6)
                ax.text(f / k, ymax * 1.02, f"{n + 1}/{k}", color=colours[k], fontsize=7, ha="center", va="bottom")
    ax.set(ylabel="max acceleration amplitude (m/s²)",
           title=title + "\nlines: modal frequency n / order k (at the median speed)")
    ax.legend(loc="upper left", fontsize=8)
    for k in ORDERS:
        ax2.semilogy(fz, m[f"meshing_amp_h{k}_m_s2"], color=colours[k], lw=0.9, label=f"line at {k}·f_z")
        pk = order_peaks[order_peaks.order == k] if len(order_peaks) else order_peaks
        if len(pk):
            ax2.plot(pk.meshing_frequency_Hz, pk.line_amplitude_m_s2, "v", color=colours[k], ms=6)
    ax2.set(xlabel="meshing frequency f_z = v/p (Hz)", ylabel="RMS line amplitude (m/s²)")
    ax2.legend(fontsize=8)
    return fig


def plot_campbell(lin: pd.DataFrame, order_peaks: pd.DataFrame, pitch_m: float, speeds, title: str):
    """Natural and modal frequencies over speed with the meshing orders k·f_z and the simulated resonances."""
    plt = mpl()
    fig, ax = plt.subplots(figsize=(8, 6), constrained_layout=True)
    for n, g in lin.groupby("mode"):
        ax.plot(g.speed_m_s, g.modal_Hz, "k-", lw=1.0, label="modal (with capstan coupling)" if n == 1 else None)
        ax.plot(g.speed_m_s, g.natural_Hz, "k--", lw=0.7, alpha=0.6, label="natural (undamped)" if n == 1 else None)
    v = np.linspace(min(speeds), max(speeds), 50)
    colours = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
    for k in ORDERS:
        ax.plot(v, k * v / pitch_m, color=colours[k], lw=1.2, label=f"order {k}: {k}·f_z")
        pk = order_peaks[order_peaks.order == k] if len(order_peaks) else order_peaks
        if len(pk):
            ax.plot(pk.speed_m_s, pk.resonance_Hz, "o", mfc="none", color=colours[k], ms=8)
    ax.set(xlabel="conveying speed (m/s)", ylabel="frequency (Hz)", ylim=(0, 3 * max(speeds) / pitch_m * 1.02),
           title=title + "\ncircles: simulated resonance peaks of each order")
    ax.legend(fontsize=8, loc="upper left")
    return fig


def main(argv: list[str] | None = None) -> Experiment:
    ap = parser(NAME, __doc__)
    ap.add_argument("--speeds", type=int, default=None, help="number of speeds (default 200; --quick 24)")
    ap.add_argument("--speed-range", type=float, nargs=2, default=(0.04, 0.30), help="m/s")
    ap.add_argument("--load", type=float, default=50.0)
    ap.add_argument("--rail", default="A")
    ap.add_argument("--teeth", type=int, default=12)
    ap.add_argument("--duration", type=float, default=None, help="simulated time, s (default 30; --quick 8)")
    ap.add_argument("--run-in", type=float, default=None, help="s (default 10; --quick 3)")
    ap.add_argument("--linear-speeds", type=int, default=None,
                    help="speeds of the linear analysis (default 14; --quick 3)")
    args = ap.parse_args(argv)
    ex = Experiment(NAME, args)
    K = segment_links(args, 4)
    n = args.speeds or (24 if args.quick else 200)
    duration = args.duration or (8.0 if args.quick else 30.0)
    run_in = args.run_in if args.run_in is not None else (3.0 if args.quick else 10.0)
    n_lin = args.linear_speeds or (3 if args.quick else 14)
    rig, pset = load_rig(), load_params()
    model = cached_model(rig, K)
    speeds = np.linspace(*args.speed_range, n)

    ex.say(f"ensemble of {n} speeds {speeds[0]:g}…{speeds[-1]:g} m/s, K = {K} ({model.segments} segments), "
           f"{duration:g} s each, run-in {run_in:g} s")
    res = ensemble(pd.DataFrame({"speed_m_s": speeds}), rig, pset, load_kg=args.load, rail=args.rail, teeth=args.teeth,
                   duration_s=duration, run_in_s=run_in, segment_links=K, progress=ex.progress_bars)
    m = res.metrics.copy()
    m["amplitude_m_s2"] = 0.5 * m.accel_p2p_m_s2
    ex.say(f"ensemble done (dt = {res.dt_s:.3g} s, {int(m.diverged.sum())} diverged)")
    ex.table(m, "sweep")

    ex.say(f"linearised frequencies at {n_lin} speeds")
    lin = linear_frequencies(model, pset, np.linspace(*args.speed_range, n_lin), load_kg=args.load, rail=args.rail,
                             teeth=args.teeth)
    ex.table(lin, "linear_frequencies")
    order_peaks, max_peaks = sweep_peaks(m, lin)
    ex.table(order_peaks, "order_peaks")
    ex.table(max_peaks, "max_amplitude_peaks")
    title = f"rail {args.rail}, {args.load:g} kg, {args.teeth} teeth, K = {K}, {n} speeds"
    ex.figure(plot_sweep(m, lin, order_peaks, max_peaks, title), "fig6_resonance_sweep")
    ex.figure(plot_campbell(lin, order_peaks, rig.pitch_m, speeds, title), "campbell")

    # conclusion 7 (resonance): several peaks, at k·f_z = natural frequency
    ex.check("7", "the maximum amplitude over meshing frequency shows several resonance peaks", len(max_peaks) >= 3,
             f"{len(max_peaks)} peaks (≥ 3, each ≥ {np.exp(MAX_PEAK_PROMINENCE):g}× above its surroundings) at f_z = "
             + ", ".join(f"{f:.2f}" for f in max_peaks.get("meshing_frequency_Hz", [])) + " Hz")
    if len(order_peaks):
        err_mod = np.abs(order_peaks.modal_error.to_numpy())
        err_nat = np.abs(order_peaks.natural_error.to_numpy())
        listing = "; ".join(f"{r.order}·{r.meshing_frequency_Hz:.2f} = {r.resonance_Hz:.2f} Hz ↔ mode {r.modal_mode} "
                            f"{r.modal_Hz:.2f} Hz ({100 * r.modal_error:+.1f} %)" for r in order_peaks.itertuples())
        ex.check("7", "the resonances lie where a meshing order k·f_z meets a linearised natural frequency",
                 bool(np.all(err_mod <= MATCH_TOLERANCE)),
                 f"{len(order_peaks)} line-amplitude peaks (orders {ORDERS}): modal frequencies (with capstan) within "
                 f"median {100 * np.median(err_mod):.1f} %, max {100 * err_mod.max():.1f} % (≤ "
                 f"{100 * MATCH_TOLERANCE:g} %); "
                 f"undamped natural frequencies median {100 * np.median(err_nat):.1f} %, max {100 * err_nat.max():.1f} "
                 "%. "
                 + listing)
    else:
        ex.check("7", "the resonances lie where a meshing order k·f_z meets a linearised natural frequency", False,
                 "no line-amplitude peaks found")
    if len(max_peaks):
        e = np.abs(max_peaks.modal_error.to_numpy())
        inside = max_peaks.dominant_is_harmonic.to_numpy() & (e <= max_peaks.half_power_halfwidth.to_numpy())
        ex.check("7", "every peak of the maximum amplitude is a meshing resonance", bool(np.all(inside)),
                 f"{int(inside.sum())}/{len(max_peaks)} peaks whose dominant line is a meshing harmonic k·f_z inside "
                 "the "
                 f"half-power band of a linearised mode: "
                 + "; ".join(f"f_z {r.meshing_frequency_Hz:.2f} Hz: line {r.dominant_frequency_Hz:.2f} Hz = "
                             f"{r.order}·f_z "
                             f"{'' if r.dominant_is_harmonic else '(NOT) '}↔ mode {r.modal_mode} {r.modal_Hz:.2f} Hz "
                             f"({100 * r.modal_error:+.1f} %, band ±{100 * r.half_power_halfwidth:.0f} %)"
                             for r in max_peaks.itertuples()))
    # conclusion 5: amplitudes grow with conveying speed
    amp = m.amplitude_m_s2.to_numpy()
    q = max(1, n // 4)
    lo, hi = np.nanmedian(amp[:q]), np.nanmedian(amp[-q:])
    rho = spearman(speeds, amp)
    ex.check("5", "vibration amplitudes grow with conveying speed (0.04–0.3 m/s)", rho >= 0.5 and hi >= 2 * lo,
             f"Spearman ρ(speed, max amplitude) = {rho:.2f} (≥ 0.5); median max amplitude {lo:.3g} m/s² in the slowest "
             f"quarter ({speeds[0]:.3f}–{speeds[q - 1]:.3f} m/s), {hi:.3g} m/s² in the fastest ({hi / lo:.1f}×, ≥ 2×); "
             f"RMS {np.nanmedian(m.accel_rms_m_s2[:q]):.3g} → {np.nanmedian(m.accel_rms_m_s2[-q:]):.3g} m/s²")
    return ex.finish({"segment_links": K, "speeds": n, "duration_s": duration, "run_in_s": run_in, "dt_s": res.dt_s})


if __name__ == "__main__":
    use_cpu_devices()
    main()

"""Friction gradient (the paper's Fig. 5): a rising and a falling μ(v), and the tracked link over 0–60 s.

    python experiments/friction_gradient.py [--speed 0.22] [--load 50] [--duration 60] [--out out/friction_gradient]
    python experiments/friction_gradient.py --quick      # tiny, for the tests
    python experiments/friction_gradient.py --full       # 540 links (K = 1)

Two runs in one batch, the built-in parameters' rails: A (μ0 = 0.18,
G = +0.25 s/m) and B (μ0 = 0.26, G = −0.2 s/m), 50 kg, 12 teeth, reduced
model K = 2. Writes μ(v) of both rails (at no load and at the run's load),
the records (acceleration and speed of the tracked link), RMS in 5 s windows,
metrics after run-in, and the linear growth rate of steady sliding of both
(jaxchain.stability); prints PASS/FAIL for MODEL.md 9's conclusions 4 and 6.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import signal

from _common import Experiment, batched_params, mpl, parser, segment_links, use_cpu_devices
from jaxchain import build_model, load_params, load_rig
from jaxchain.model import GRAVITY_M_S2
from jaxchain.simulate import run_model
from jaxchain.stability import growth_rates

NAME = "friction_gradient"
RAILS = ("A", "B")
STABILITY_MAX_HZ = 50.0


def friction_curves(pset, rig, loads_kg=(0.0, 50.0), v_max=0.4) -> pd.DataFrame:
    """μ(v) = μ0 + G·v + H·w of every rail over 0…v_max at each goods load (w = M_g·g/L_c)."""
    v = np.linspace(0.0, v_max, 81)
    rows = []
    for rail, fr in pset.friction.items():
        for load in loads_kg:
            w = load * GRAVITY_M_S2 / rig.carry_length_m
            mu = float(fr.mu0) + float(fr.G_s_per_m) * v + float(fr.H_m_per_N) * w
            rows += [{"rail": rail, "load_kg": load, "speed_m_s": a, "mu": b} for a, b in zip(v, mu)]
    return pd.DataFrame(rows)


def window_rms(rec: pd.DataFrame, window_s: float = 5.0) -> pd.DataFrame:
    """RMS acceleration and speed standard deviation of each variant in consecutive windows."""
    rows = []
    for j, r in rec.groupby("variant"):
        t = r.time_s.to_numpy()
        for lo in np.arange(0.0, t[-1] - window_s / 2, window_s):
            w = (t >= lo) & (t < lo + window_s)
            rows.append({"variant": j, "t_start_s": lo, "t_end_s": lo + window_s,
                         "accel_rms_m_s2": float(r.accel_m_s2[w].std()), "speed_std_m_s": float(r.speed_m_s[w].std())})
    return pd.DataFrame(rows)


def meshing_fraction(accel: np.ndarray, fs: float, f_z: float, harmonics: int = 10,
                     half_width_hz: float = 0.3) -> float:
    """Share of the acceleration power (0.5–100 Hz) in lines at k·f_z, k = 1…harmonics (±half_width)."""
    f, psd = signal.welch(accel, fs=fs, nperseg=min(len(accel), 4096))
    band = (f >= 0.5) & (f <= 100)
    lines = np.zeros_like(band)
    for k in range(1, harmonics + 1):
        lines |= np.abs(f - k * f_z) <= half_width_hz
    return float(psd[band & lines].sum() / psd[band].sum())


def run_metrics(rec: pd.DataFrame, rails, speed: float, pitch: float, fs: float, run_in_s: float) -> pd.DataFrame:
    rows = []
    for j, rail in enumerate(rails):
        r = rec[(rec.variant == j) & (rec.time_s >= run_in_s)]
        a = r.accel_m_s2.to_numpy()
        f, psd = signal.welch(a, fs=fs, nperseg=min(len(a), 4096))
        band = (f >= 0.5) & (f <= 100)
        rows.append({"rail": rail, "accel_rms_m_s2": a.std(), "accel_max_abs_m_s2": np.abs(a - a.mean()).max(),
                     "speed_mean_m_s": r.speed_m_s.mean(), "speed_std_m_s": r.speed_m_s.std(),
                     "speed_std_rel": r.speed_m_s.std() / speed, "speed_min_m_s": r.speed_m_s.min(),
                     "speed_max_m_s": r.speed_m_s.max(), "dominant_frequency_Hz": f[band][np.argmax(psd[band])],
                     "meshing_frequency_Hz": speed / pitch,
                     "meshing_power_fraction": meshing_fraction(a, fs, speed / pitch)})
    return pd.DataFrame(rows)


def plot_fig5(curves: pd.DataFrame, rec: pd.DataFrame, rails, pset, load_kg: float, run_in_s: float, title: str):
    """μ(v) left; acceleration and speed of the tracked link over time right (the paper's Fig. 5)."""
    plt = mpl()
    fig = plt.figure(figsize=(12, 7.5), constrained_layout=True)
    gs = fig.add_gridspec(3, 2, width_ratios=[1, 2])
    ax_mu = fig.add_subplot(gs[:, 0])
    ax_acc = [fig.add_subplot(gs[i, 1]) for i in range(len(rails))]
    ax_v = fig.add_subplot(gs[2, 1], sharex=ax_acc[0])
    colours = {"A": "tab:blue", "B": "tab:red"}
    for rail in rails:
        fr = pset.friction[rail]
        for load, ls in ((0.0, ":"), (load_kg, "-")):
            c = curves[(curves.rail == rail) & (curves.load_kg == load)]
            ax_mu.plot(c.speed_m_s, c["mu"], ls, color=colours.get(rail),
                       label=f"rail {rail}, G = {float(fr.G_s_per_m):+g} s/m, {load:g} kg")
    ax_mu.set(xlabel="speed (m/s)", ylabel="coefficient of friction μ", title="μ(v) = μ0 + G·v + H·w")
    ax_mu.legend(fontsize=8)
    for j, rail in enumerate(rails):
        r = rec[rec.variant == j]
        G = float(pset.friction[rail].G_s_per_m)
        ax_acc[j].plot(r.time_s, r.accel_m_s2, lw=0.4, color=colours.get(rail))
        ax_acc[j].set(ylabel="acceleration (m/s²)",
                      title=f"rail {rail} (G = {G:+g} s/m)" + (f" — {title}" if j == 0 else ""))
        ax_acc[j].sharex(ax_v)
    for j, rail in reversed(list(enumerate(rails))):
        r = rec[rec.variant == j]
        ax_v.plot(r.time_s, r.speed_m_s, lw=0.5, color=colours.get(rail), label=f"rail {rail}")
    for ax in (*ax_acc, ax_v):
        ax.axvspan(0, run_in_s, color="0.92", zorder=-1)
    ax_v.legend(loc="upper right")
    ax_v.set(xlabel="time (s)  (grey: running-in)", ylabel="speed (m/s)")
    return fig


def main(argv: list[str] | None = None) -> Experiment:
    ap = parser(NAME, __doc__)
    ap.add_argument("--speed", type=float, default=0.22, help="conveying speed, m/s")
    ap.add_argument("--load", type=float, default=50.0, help="goods mass, kg")
    ap.add_argument("--teeth", type=int, default=12)
    ap.add_argument("--duration", type=float, default=None, help="simulated time, s (default 60; --quick 12)")
    ap.add_argument("--run-in", type=float, default=None, help="metrics after this time, s (default 20; --quick 4)")
    args = ap.parse_args(argv)
    ex = Experiment(NAME, args)
    K = segment_links(args, 2)
    duration = args.duration or (12.0 if args.quick else 60.0)
    run_in = args.run_in if args.run_in is not None else (4.0 if args.quick else 20.0)
    rig, pset = load_rig(), load_params()
    model = build_model(rig, K)
    fs = rig.sample_rate_hz

    curves = friction_curves(pset, rig, (0.0, args.load))
    ex.table(curves, "friction_curves")

    rows = pd.DataFrame({"rail": list(RAILS)})
    p = batched_params(pset, rows, speed_m_s=args.speed, load_kg=args.load, teeth=args.teeth)
    ex.say(f"simulating rails {RAILS} at {args.speed} m/s, {args.load} kg, K = {K} ({model.segments} segments), "
           f"{duration:g} s")
    res = run_model(model, p, duration, progress=ex.progress_bars)
    rec = res.record
    ex.say(f"simulated (dt = {res.dt_s:.3g} s)")
    ex.table(rec.assign(rail=np.asarray(RAILS)[rec.variant.to_numpy()]), "records")
    windows = window_rms(rec)
    windows["rail"] = np.asarray(RAILS)[windows.variant.to_numpy()]
    ex.table(windows, "window_rms")
    metrics = run_metrics(rec, RAILS, args.speed, rig.pitch_m, fs, run_in)
    ex.say("linear stability of steady sliding for both rails")
    rate, freq = growth_rates(model, p, STABILITY_MAX_HZ)
    metrics["linear_growth_rate_per_s"] = rate
    metrics["linear_least_damped_Hz"] = freq
    ex.table(metrics, "metrics")
    ex.figure(plot_fig5(curves, rec, RAILS, pset, args.load, run_in,
                        f"tracked link, {args.speed:g} m/s, {args.load:g} kg, {args.teeth} teeth, K = {K}"),
              "fig5_friction_gradient")

    A, B = (metrics.set_index("rail").loc[r] for r in RAILS)
    gA, gB = (float(pset.friction[r].G_s_per_m) for r in RAILS)
    ratio = B.accel_rms_m_s2 / A.accel_rms_m_s2
    ex.check("6", "a falling μ(v) gives much larger vibration amplitudes", ratio >= 3.0,
             f"acceleration RMS after {run_in:g} s: rail B (G = {gB:+g}) {B.accel_rms_m_s2:.3g} m/s², "
             f"rail A (G = {gA:+g}) {A.accel_rms_m_s2:.3g} m/s², ratio {ratio:.1f} (≥ 3); "
             f"max |a| {B.accel_max_abs_m_s2:.3g} vs {A.accel_max_abs_m_s2:.3g} m/s²")
    sratio = B.speed_std_m_s / A.speed_std_m_s
    ex.check("6", "with a rising μ(v) the speed stays nearly constant after running-in",
             A.speed_std_rel <= 0.02 and sratio >= 3.0,
             f"speed std after {run_in:g} s: rail A {A.speed_std_m_s * 1e3:.3g} mm/s = {100 * A.speed_std_rel:.2f} % "
             "of "
             f"{args.speed:g} m/s (≤ 2 %); rail B {B.speed_std_m_s * 1e3:.3g} mm/s ({sratio:.0f}×, ≥ 3×), "
             f"B's speed ranges {B.speed_min_m_s:.3f}…{B.speed_max_m_s:.3f} m/s")
    ex.check("4", "friction-induced vibration: a falling μ(v) destabilises steady sliding, a rising one damps it",
             B.linear_growth_rate_per_s > 0 > A.linear_growth_rate_per_s,
             f"largest Re λ of the linearised steady sliding (modes ≤ {STABILITY_MAX_HZ:g} Hz): rail B "
             f"{B.linear_growth_rate_per_s:+.3f} 1/s at {B.linear_least_damped_Hz:.2f} Hz, rail A "
             f"{A.linear_growth_rate_per_s:+.3f} 1/s")
    ex.check("4", "the polygon effect excites rail A's vibration (meshing lines), friction rail B's (broadband)",
             A.meshing_power_fraction >= 0.5 and B.meshing_power_fraction < A.meshing_power_fraction,
             f"share of acceleration power in lines at k·f_z (f_z = {A.meshing_frequency_Hz:.2f} Hz, k ≤ 10): "
             f"rail A {100 * A.meshing_power_fraction:.0f} % (≥ 50 %), rail B {100 * B.meshing_power_fraction:.0f} %; "
             f"dominant lines {A.dominant_frequency_Hz:.2f} / {B.dominant_frequency_Hz:.2f} Hz")
    wb = windows[windows.rail == "B"]
    peak = wb.loc[wb.accel_rms_m_s2.idxmax()]
    return ex.finish({"segment_links": K, "duration_s": duration, "run_in_s": run_in, "dt_s": res.dt_s,
                      "rail_B_window_rms_peak_at_s": [float(peak.t_start_s), float(peak.t_end_s)]})


if __name__ == "__main__":
    use_cpu_devices()
    main()

"""Number of teeth (the paper's Fig. 7): maximum acceleration amplitude at resonance for z = 8 … 24.

    python experiments/teeth.py [--teeth 8 24] [--order 1] [--mode 1] [--out out/teeth]
    python experiments/teeth.py --quick      # tiny, for the tests
    python experiments/teeth.py --full       # 540 links (K = 1)

The resonance is order k of the meshing frequency at mode n of the chain
(default k = 1, n = 1: f_z = f_1), its speed v = p·f_n/k from the modal
frequency of the linearised chain (jaxchain.stability.modal_frequencies,
solved for the speed it depends on). For every z one ensemble scans a few
speeds across the resonance (−4 … +12 % of that speed: the resonance sweep
finds the acceleration peaks of this broad resonance, ζ ≈ 0.11, 2.6 % (line)
and 7 % (maximum amplitude) above the damped modal frequency) and takes the
largest maximum amplitude (half the peak-to-peak acceleration of the tracked
link after run-in) and the largest RMS line amplitude at f_z; rail A, 50 kg,
reduced model K = 2. Writes the scan and the amplitude per z as CSV,
the amplitude over z beside the polygon fluctuation 1 − cos(π/z) as PNG;
prints PASS/FAIL for MODEL.md 9's conclusion 7 (teeth).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from _common import Experiment, mpl, parser, power_law_fit, segment_links, spearman, use_cpu_devices
from jaxchain import load_params, load_rig, polygon_fluctuation
from jaxchain.ensemble import ensemble
from jaxchain.simulate import cached_model
from jaxchain.stability import modal_frequencies

NAME = "teeth"


def resonance_speed(model, pset, *, order: int, mode: int, load_kg: float, rail: str, teeth: int,
                    iterations: int = 3) -> tuple[float, float]:
    """Speed (m/s) at which order·f_z meets mode ``mode`` of the linearised chain, and that frequency (Hz)."""
    p_m = model.rig.pitch_m
    v = 0.15
    f = np.nan
    for _ in range(iterations):  # the modal frequency depends weakly on speed (tension)
        f = float(modal_frequencies(model, pset.for_run(v, load_kg, rail, teeth), mode)[0][mode - 1])
        v = p_m * f / order
    return v, f


def amplitude_per_teeth(scan: pd.DataFrame, order: int = 1) -> pd.DataFrame:
    """Per z: the largest maximum amplitude of the speed scan, and the largest line amplitude at order·f_z."""
    line = f"meshing_amp_h{order}_m_s2"
    edges = (scan.speed_step.min(), scan.speed_step.max())
    rows = []
    for z, g in scan.groupby("teeth"):
        i, j = g.amplitude_m_s2.idxmax(), g[line].idxmax()
        rows.append({"teeth": int(round(z)), "amplitude_m_s2": g.amplitude_m_s2[i], "speed_m_s": g.speed_m_s[i],
                     "speed_step": g.speed_step[i], "amplitude_at_scan_edge": g.speed_step[i] in edges,
                     "line_amplitude_m_s2": g[line][j], "line_speed_m_s": g.speed_m_s[j],
                     "line_speed_step": g.speed_step[j], "line_at_scan_edge": g.speed_step[j] in edges,
                     "accel_rms_m_s2": g.accel_rms_m_s2[i]})
    best = pd.DataFrame(rows).sort_values("teeth").reset_index(drop=True)
    best["polygon_fluctuation"] = np.asarray(polygon_fluctuation(best.teeth.to_numpy(float)))
    return best


def plot_fig7(best: pd.DataFrame, title: str, order: int = 1):
    """Maximum and resonant line amplitude over z, the polygon fluctuation (scaled to z_min) and power-law fits."""
    plt = mpl()
    fig, ax = plt.subplots(figsize=(8.5, 5), constrained_layout=True)
    z = best.teeth.to_numpy()
    fl = best.polygon_fluctuation / best.polygon_fluctuation.iloc[0]
    ax.bar(z - 0.18, best.amplitude_m_s2, width=0.36, color="tab:blue", label="max amplitude at resonance")
    ax.bar(z + 0.18, best.line_amplitude_m_s2, width=0.36, color="tab:orange", label=f"RMS line at {order}·f_z")
    ax.plot(z, best.amplitude_m_s2.iloc[0] * fl, "k.-", lw=0.8, label="∝ polygon fluctuation 1 − cos(π/z)")
    ax.plot(z, best.line_amplitude_m_s2.iloc[0] * fl, "k.:", lw=0.8)
    x = best.polygon_fluctuation.to_numpy()
    for col, colour in (("amplitude_m_s2", "tab:blue"), ("line_amplitude_m_s2", "tab:orange")):
        beta, c = power_law_fit(x, best[col])
        ax.plot(z, c * x**beta, "--", color=colour, lw=0.9, label=f"fit ∝ (1 − cos(π/z))^{beta:.2f}")
    ax.set(xlabel="teeth of the driven sprocket z", ylabel="acceleration (m/s²)", title=title, xticks=z)
    ax.legend(fontsize=8)
    return fig


def main(argv: list[str] | None = None) -> Experiment:
    ap = parser(NAME, __doc__)
    ap.add_argument("--teeth", type=int, nargs=2, default=(8, 24), metavar=("MIN", "MAX"))
    ap.add_argument("--order", type=int, default=1, help="meshing order k of the resonance")
    ap.add_argument("--mode", type=int, default=1, help="mode n of the chain at resonance")
    ap.add_argument("--load", type=float, default=50.0)
    ap.add_argument("--rail", default="A")
    ap.add_argument("--scan", type=int, default=None, help="speeds per z across the resonance (default 5; --quick 3)")
    ap.add_argument("--scan-range", type=float, nargs=2, default=(-0.04, 0.12), metavar=("LO", "HI"),
                    help="speed scan relative to the resonance speed (default −0.04 0.12)")
    ap.add_argument("--duration", type=float, default=None, help="s (default 25; --quick 8)")
    ap.add_argument("--run-in", type=float, default=None, help="s (default 10; --quick 3)")
    args = ap.parse_args(argv)
    ex = Experiment(NAME, args)
    K = segment_links(args, 2)
    duration = args.duration or (8.0 if args.quick else 25.0)
    run_in = args.run_in if args.run_in is not None else (3.0 if args.quick else 10.0)
    n_scan = args.scan or (3 if args.quick else 5)
    zs = np.array([args.teeth[0], (args.teeth[0] + args.teeth[1]) // 2, args.teeth[1]]) if args.quick \
        else np.arange(args.teeth[0], args.teeth[1] + 1)
    rig, pset = load_rig(), load_params()
    model = cached_model(rig, K)
    v_res, f_res = resonance_speed(model, pset, order=args.order, mode=args.mode, load_kg=args.load, rail=args.rail,
                                   teeth=rig.teeth)
    ex.say(f"resonance order {args.order} × f_z = mode {args.mode} at {f_res:.3f} Hz: v = {v_res:.4f} m/s")
    steps = np.linspace(*args.scan_range, n_scan)
    Z, S = np.meshgrid(zs, steps, indexing="ij")
    variants = pd.DataFrame({"teeth": Z.ravel().astype(float), "speed_m_s": v_res * (1 + S.ravel())})
    ex.say(f"ensemble of {len(variants)} variants ({len(zs)} teeth × {n_scan} speeds), K = {K} "
           f"({model.segments} segments), {duration:g} s each")
    res = ensemble(variants, rig, pset, load_kg=args.load, rail=args.rail, duration_s=duration, run_in_s=run_in,
                   segment_links=K, progress=ex.progress_bars)
    scan = res.metrics.copy()
    scan["speed_step"] = S.ravel()
    scan["amplitude_m_s2"] = 0.5 * scan.accel_p2p_m_s2
    ex.say(f"ensemble done (dt = {res.dt_s:.3g} s)")
    ex.table(scan, "teeth_scan")
    best = amplitude_per_teeth(scan, args.order)
    ex.table(best, "amplitude_at_resonance")
    beta = power_law_fit(best.polygon_fluctuation, best.amplitude_m_s2)[0]
    beta_line = power_law_fit(best.polygon_fluctuation, best.line_amplitude_m_s2)[0]
    title = (f"order {args.order} × f_z = mode {args.mode} ({f_res:.2f} Hz, v ≈ {v_res:.3f} m/s); rail {args.rail}, "
             f"{args.load:g} kg, K = {K}")
    ex.figure(plot_fig7(best, title, args.order), "fig7_teeth")

    a, z = best.amplitude_m_s2.to_numpy(), best.teeth.to_numpy().round().astype(int)
    ratio = a[0] / a[-1]
    rho = spearman(z, a)
    fl = best.polygon_fluctuation.to_numpy()
    ex.check("7", "at resonance the amplitude falls markedly with the number of teeth", ratio >= 3 and rho <= -0.9,
             f"max amplitude {a[0]:.3g} m/s² at z = {z[0]}, {a[-1]:.3g} m/s² at z = {z[-1]} (ratio {ratio:.1f}, ≥ 3); "
             f"Spearman ρ(z, amplitude) = {rho:.2f} (≤ −0.9); "
             + ", ".join(f"z={zz}: {aa:.3g}" for zz, aa in zip(z, a)))
    al = best.line_amplitude_m_s2.to_numpy()
    ex.check("7", "the resonant line follows the polygon fluctuation 1 − cos(π/z)", 0.7 <= beta_line <= 1.3,
             f"RMS line at {args.order}·f_z ∝ (1 − cos(π/z))^β with β = {beta_line:.2f} (0.7…1.3), {al[0]:.3g} → "
             f"{al[-1]:.3g} m/s² (ratio {al[0] / al[-1]:.1f}; fluctuation ratio z = {z[0]}/{z[-1]}: "
             f"{fl[0] / fl[-1]:.1f}); "
             f"maximum amplitude β = {beta:.2f}; the maximum lies at the scan edge for "
             f"{int(best.amplitude_at_scan_edge.sum())} of {len(best)} z (line: {int(best.line_at_scan_edge.sum())})")
    return ex.finish({"segment_links": K, "resonance_speed_m_s": v_res, "resonance_frequency_Hz": f_res,
                      "exponent_beta": beta, "exponent_beta_line": beta_line, "dt_s": res.dt_s})


if __name__ == "__main__":
    use_cpu_devices()
    main()

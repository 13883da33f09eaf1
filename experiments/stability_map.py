"""Stability map: the critical friction gradient over speed and goods load, checked by simulation.

    python experiments/stability_map.py [--speeds 0.04 0.09 0.14 0.19 0.24 0.30] [--loads 0 10 25 50 75 100]
    python experiments/stability_map.py --quick      # tiny, for the tests
    python experiments/stability_map.py --full       # 540 links (K = 1; the eigenvalues are CPU work)

For every (speed, load) cell the linearised steady sliding
(jaxchain.stability: Jacobian of (u, v, F) by jax.jacfwd, eigenvalues) gives,
by bisection on G, the critical gradient G_crit below which the least damped
mode grows (μ0 = 0.2, H = 1e-4 m/N, 12 teeth, reduced model K = 4; modes up
to 50 Hz, the band the reduced model resolves). Then a few cells are
simulated at G_crit − δ and G_crit + δ (60 teeth, so that the polygon effect
hardly forces the chain): the RMS of the segment speeds about the chain's mean
speed must grow below G_crit and decay above it. Writes the map, the
simulated checks and their RMS histories as CSV, the map and the checks as
PNG; prints PASS/FAIL for MODEL.md 9's conclusion 6 and recommendation 3.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from _common import Experiment, mpl, parser, segment_links, use_cpu_devices
from jaxchain import FrictionParams, RunConditions, load_params, load_rig
from jaxchain.simulate import cached_model, run_model
from jaxchain.stability import critical_gradients, growth_rates, vibration_growth_rates

NAME = "stability_map"
TEST_CELL = (0.15, 50.0)
"""tests/test_simulate.py: at 0.15 m/s, 50 kg, μ0 = 0.2, H = 1e-4, 60 teeth, K = 4, G = −0.1 grows, −0.05 decays."""


def cell_params(base, speeds, loads, *, mu0: float, H: float, G, teeth: float):
    """Parameters with leaves (B,) for cells (speed, load) and gradient(s) G."""
    speeds, loads = np.asarray(speeds, float), np.asarray(loads, float)
    B = speeds.size
    return dataclasses.replace(base, friction=FrictionParams(np.full(B, mu0),
                                                             np.broadcast_to(np.asarray(G, float), (B,)).copy(),
                                                             np.full(B, H)),
                               run=RunConditions(speeds, loads, np.full(B, float(teeth))))


def stability_table(model, base, speeds, loads, *, mu0, H, teeth, tol, max_hz, say=print) -> pd.DataFrame:
    """G_crit per (speed, load) cell, and the frequency and growth of the mode that turns unstable."""
    V, M = np.meshgrid(speeds, loads, indexing="ij")
    V, M = V.ravel(), M.ravel()
    p = cell_params(base, V, M, mu0=mu0, H=H, G=0.0, teeth=teeth)
    g = critical_gradients(model, p, tol=tol, max_frequency_hz=max_hz,
                           progress=lambda i: say(f"  bisection step {i} over {V.size} cells") if i % 4 == 0 else None)
    below = cell_params(base, V, M, mu0=mu0, H=H, G=np.nan_to_num(g) - 0.02, teeth=teeth)
    rate, freq = growth_rates(model, below, max_hz)
    stable = growth_rates(model, cell_params(base, V, M, mu0=mu0, H=H, G=0.0, teeth=teeth), max_hz)[0]
    return pd.DataFrame({"speed_m_s": V, "load_kg": M, "critical_gradient_s_per_m": g,
                         "unstable_mode_Hz": freq, "growth_at_Gcrit_minus_0.02_per_s": rate,
                         "growth_at_G0_per_s": stable})


def simulate_checks(model, base, cells, gcrit, *, mu0, H, delta, duration, early, late, max_hz, progress):
    """Simulate every cell at G_crit ∓ δ; measured and predicted growth rates."""
    V = np.repeat([c[0] for c in cells], 2)
    M = np.repeat([c[1] for c in cells], 2)
    G = np.repeat(gcrit, 2) + np.tile([-delta, +delta], len(cells))
    p = cell_params(base, V, M, mu0=mu0, H=H, G=G, teeth=60)
    res = run_model(model, p, duration, field_every=5, progress=progress)
    measured, rms = vibration_growth_rates(res.fields["time_s"], res.fields["speed_m_s"], early, late)
    predicted = growth_rates(model, p, max_hz)[0]
    table = pd.DataFrame({"speed_m_s": V, "load_kg": M, "G_s_per_m": G,
                          "critical_gradient_s_per_m": np.repeat(gcrit, 2),
                          "predicted_growth_per_s": predicted, "measured_growth_per_s": measured})
    table["predicted"] = np.where(predicted > 0, "grows", "decays")
    table["measured"] = np.where(measured > 0, "grows", "decays")
    history = pd.DataFrame(rms, columns=[f"v{v:g}_m{m:g}_G{g:+.4f}" for v, m, g in zip(V, M, G)])
    history.insert(0, "time_s", res.fields["time_s"])
    return table, history


def plot_map(table: pd.DataFrame, title: str):
    """G_crit over speed (one line per load) and over load (one line per speed)."""
    plt = mpl()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True, sharey=True)
    for load, t in table.groupby("load_kg"):
        a1.plot(t.speed_m_s, t.critical_gradient_s_per_m, "o-", ms=4, label=f"{load:g} kg")
    for v, t in table.groupby("speed_m_s"):
        a2.plot(t.load_kg, t.critical_gradient_s_per_m, "o-", ms=4, label=f"{v:g} m/s")
    for ax in (a1, a2):
        ax.axhline(0.0, color="k", lw=0.6)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    a1.set(xlabel="conveying speed (m/s)", ylabel="critical friction gradient G_crit (s/m)",
           title="below a line: steady sliding unstable")
    a2.set(xlabel="goods load (kg)", title=title)
    return fig


def plot_checks(table: pd.DataFrame, history: pd.DataFrame, early, late, title: str):
    """RMS of the segment-speed vibration over time for each simulated check (solid: below G_crit)."""
    plt = mpl()
    fig, ax = plt.subplots(figsize=(9, 5.5), constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    t = history.time_s.to_numpy()
    for i, (col, row) in enumerate(zip(history.columns[1:], table.itertuples())):
        c = colours[(i // 2) % len(colours)]
        below = row.G_s_per_m < row.critical_gradient_s_per_m
        ax.semilogy(t, history[col], "-" if below else "--", color=c, lw=1.0,
                    label=f"{row.speed_m_s:g} m/s, {row.load_kg:g} kg, G = {row.G_s_per_m:+.3f} "
                          f"(meas. {row.measured_growth_per_s:+.2f}, pred. {row.predicted_growth_per_s:+.2f} 1/s)")
    for lo, hi in (early, late):
        ax.axvspan(lo, hi, color="0.9", zorder=-1)
    ax.set(xlabel="time (s)  (grey: windows of the measured growth)",
           ylabel="RMS speed vibration over all segments (m/s)",
           title=title)
    ax.legend(fontsize=7)
    return fig


def main(argv: list[str] | None = None) -> Experiment:
    ap = parser(NAME, __doc__)
    ap.add_argument("--speeds", type=float, nargs="*", default=None, help="m/s (default 0.04 0.09 0.14 0.19 0.24 0.30)")
    ap.add_argument("--loads", type=float, nargs="*", default=None, help="kg (default 0 10 25 50 75 100)")
    ap.add_argument("--mu0", type=float, default=0.2)
    ap.add_argument("--H", type=float, default=1e-4, help="friction load coefficient, m/N")
    ap.add_argument("--teeth", type=int, default=12, help="teeth for the map (the simulated checks use 60)")
    ap.add_argument("--tol", type=float, default=None,
                    help="bisection tolerance on G, s/m (default 1e-3; --quick 4e-3)")
    ap.add_argument("--max-frequency", type=float, default=50.0, help="modes considered, Hz")
    ap.add_argument("--delta", type=float, default=0.03, help="simulated checks at G_crit ∓ delta, s/m")
    ap.add_argument("--duration", type=float, default=None, help="simulated checks, s (default 16; --quick 8)")
    args = ap.parse_args(argv)
    ex = Experiment(NAME, args)
    K = segment_links(args, 4)
    speeds = args.speeds or ([0.08, 0.22] if args.quick else [0.04, 0.09, 0.14, 0.19, 0.24, 0.30])
    loads = args.loads or ([10.0, 50.0] if args.quick else [0.0, 10.0, 25.0, 50.0, 75.0, 100.0])
    tol = args.tol or (4e-3 if args.quick else 1e-3)
    duration = args.duration or (8.0 if args.quick else 16.0)
    early, late = ((2.0, 4.0), (6.0, 8.0)) if args.quick else ((4.0, 8.0), (12.0, 16.0))
    late = (min(late[0], duration - 2.0), duration)
    cells = [(0.08, 10.0), TEST_CELL] if args.quick else [(0.08, 10.0), TEST_CELL, (0.22, 25.0), (0.30, 100.0)]
    rig, pset = load_rig(), load_params()
    model = cached_model(rig, K)
    base = pset.for_run(0.15, 50.0, "A", args.teeth)
    kw = {"mu0": args.mu0, "H": args.H}

    ex.say(f"critical gradients of {len(speeds) * len(loads)} cells, K = {K} ({model.segments} segments), "
           f"modes ≤ {args.max_frequency:g} Hz, tolerance {tol:g} s/m")
    table = stability_table(model, base, speeds, loads, teeth=args.teeth, tol=tol, max_hz=args.max_frequency,
                            say=ex.say, **kw)
    ex.table(table, "stability_map")
    ex.figure(plot_map(table, f"μ0 = {args.mu0:g}, H = {args.H:g} m/N, {args.teeth} teeth, K = {K}"), "stability_map")

    ex.say(f"critical gradients of the {len(cells)} simulated cells")
    cp = cell_params(base, [c[0] for c in cells], [c[1] for c in cells], G=0.0, teeth=60, **kw)
    g_cells = critical_gradients(model, cp, tol=tol, max_frequency_hz=args.max_frequency)
    ex.say(f"simulating {2 * len(cells)} runs at G_crit ∓ {args.delta:g} s/m for {duration:g} s")
    checks, history = simulate_checks(model, base, cells, g_cells, delta=args.delta, duration=duration, early=early,
                                      late=late, max_hz=args.max_frequency, progress=ex.progress_bars, **kw)
    ex.table(checks, "simulated_checks")
    ex.table(history, "simulated_rms_history")
    ex.figure(plot_checks(checks, history, early, late,
                          f"simulated vibration at G_crit ∓ {args.delta:g} s/m, 60 teeth, K = {K}"),
              "simulated_checks")

    agree = checks.predicted == checks.measured
    ex.check("6", "the linear critical gradient separates growing from decaying vibration in simulation",
             bool(agree.all()),
             f"{int(agree.sum())}/{len(checks)} runs as predicted: "
             + "; ".join(f"{r.speed_m_s:g} m/s {r.load_kg:g} kg G = {r.G_s_per_m:+.3f} (G_crit "
                         f"{r.critical_gradient_s_per_m:+.3f}): "
                         f"measured {r.measured_growth_per_s:+.3f} 1/s, predicted {r.predicted_growth_per_s:+.3f} 1/s"
                         for r in checks.itertuples()))
    g_test = float(g_cells[cells.index(TEST_CELL)])
    ex.check("6", "agrees with tests/test_simulate.py (0.15 m/s, 50 kg: G = −0.1 grows, −0.05 decays)",
             -0.1 < g_test < -0.05, f"G_crit = {g_test:+.4f} s/m at {TEST_CELL[0]} m/s, {TEST_CELL[1]:g} kg (−0.1 < "
                                    "G_crit < −0.05)")
    g = table.critical_gradient_s_per_m.to_numpy()
    rail_b = float(pset.friction["B"].G_s_per_m)
    ex.check("rec. 3", "a μ rising with speed (G ≥ 0, rail A) keeps steady sliding stable; rail B's falling μ does not",
             bool(np.all(np.isfinite(g)) and g.max() < 0 and g.min() > rail_b),
             f"G_crit from {g.min():+.4f} to {g.max():+.4f} s/m over {speeds[0]:g}–{speeds[-1]:g} m/s and "
             f"{loads[0]:g}–{loads[-1]:g} kg: all < 0 and all > rail B's G = {rail_b:+g} s/m; "
             f"growth rate at G = 0 ≤ {table['growth_at_G0_per_s'].max():+.3f} 1/s; "
             + "; ".join(f"{m:g} kg: {t.critical_gradient_s_per_m.min():+.3f}…{t.critical_gradient_s_per_m.max():+.3f}"
                         for m, t in table.groupby("load_kg")))
    return ex.finish({"segment_links": K, "test_cell_critical_gradient": g_test})


if __name__ == "__main__":
    use_cpu_devices()
    main()

"""Chain length, goods load and chain stiffness: how each shifts the chain's natural frequencies.

    python experiments/natural_frequency_shifts.py [--modes 5] [--out out/natural_frequency_shifts]
    python experiments/natural_frequency_shifts.py --quick      # tiny, for the tests
    python experiments/natural_frequency_shifts.py --full       # 540 links per 18 m (K = 1)

The linearised chain about steady sliding at 0.22 m/s on rail A, 12 teeth,
reduced model K = 4; one parameter varied at a time from the base (540 links,
50 kg, stiffness ×1):

* chain length: the four straight sections lengthened equally (540 … 900
  links, a new Rig and model each), the goods load per metre of carry strand
  kept (M_g grows with the carry length);
* goods load 0 … 100 kg;
* chain stiffness: p1, p2, p4 scaled by 0.5 … 2 (the ``stiffness_scale`` variant).

For each: the undamped natural frequencies (jaxchain.natural_frequencies)
and the modal frequencies of the full linearisation
(jaxchain.stability.modal_frequencies). Writes one table and a three-panel
plot; prints PASS/FAIL for the shift of each (MODEL.md 9, after conclusion 7).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from _common import Experiment, mpl, parser, power_law_exponent, segment_links, use_cpu_devices
from jaxchain import load_params, load_rig, natural_frequencies
from jaxchain.simulate import cached_model
from jaxchain.stability import modal_frequencies

NAME = "natural_frequency_shifts"
SPEED_M_S = 0.22
BASE_LOAD_KG = 50.0


def longer_rig(rig, extra_links: int):
    """The rig with ``extra_links`` more links, the extra length shared equally by its straight sections."""
    straights = [s for s in rig.layout if s.kind == "straight"]
    if extra_links == 0:
        return rig
    per = extra_links * rig.pitch_m / len(straights)
    layout = tuple(dataclasses.replace(s, length_m=s.length_m + per) if s.kind == "straight" else s
                   for s in rig.layout)
    return dataclasses.replace(rig, name=f"{rig.name}+{extra_links}links", links=rig.links + extra_links, layout=layout)


def frequencies(model, p, modes: int) -> dict:
    nat = natural_frequencies(model, p, modes)
    mod, _ = modal_frequencies(model, p, modes)
    return {**{f"natural_{i + 1}_Hz": f for i, f in enumerate(nat)}, **{f"modal_{i + 1}_Hz": f for i,
                                                                        f in enumerate(mod)}}


def shift_table(rig, pset, K: int, *, links, loads, scales, modes: int, say=print) -> pd.DataFrame:
    rows = []
    base_model = cached_model(rig, K)
    for n_links in links:
        r = longer_rig(rig, int(n_links) - rig.links)
        load = BASE_LOAD_KG * r.carry_length_m / rig.carry_length_m
        p = pset.for_run(SPEED_M_S, load, "A", rig.teeth)
        rows.append({"variable": "chain_length", "value": r.chain_length_m, "links": r.links, "load_kg": load,
                     "stiffness_scale": 1.0, **frequencies(cached_model(r, K), p, modes)})
        say(f"  length {r.chain_length_m:.2f} m ({r.links} links): f1 = {rows[-1]['natural_1_Hz']:.3f} Hz")
    for load in loads:
        p = pset.for_run(SPEED_M_S, float(load), "A", rig.teeth)
        rows.append({"variable": "goods_load", "value": float(load), "links": rig.links, "load_kg": float(load),
                     "stiffness_scale": 1.0, **frequencies(base_model, p, modes)})
        say(f"  load {load:g} kg: f1 = {rows[-1]['natural_1_Hz']:.3f} Hz")
    for s in scales:
        p = dataclasses.replace(pset.for_run(SPEED_M_S, BASE_LOAD_KG, "A", rig.teeth), stiffness_scale=float(s))
        rows.append({"variable": "stiffness_scale", "value": float(s), "links": rig.links, "load_kg": BASE_LOAD_KG,
                     "stiffness_scale": float(s), **frequencies(base_model, p, modes)})
        say(f"  stiffness ×{s:g}: f1 = {rows[-1]['natural_1_Hz']:.3f} Hz")
    return pd.DataFrame(rows)


LABELS = {"chain_length": "chain length (m)", "goods_load": "goods load (kg)",
          "stiffness_scale": "stiffness scale (p1, p2, p4)"}


def plot_shifts(table: pd.DataFrame, modes: int, title: str):
    """One panel per varied quantity: natural (solid) and modal (dashed) frequencies of each mode."""
    plt = mpl()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.8), constrained_layout=True, sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (var, label) in zip(axes, LABELS.items()):
        t = table[table.variable == var]
        for i in range(modes):
            c = colours[i % len(colours)]
            ax.plot(t.value, t[f"natural_{i + 1}_Hz"], "o-", color=c, ms=4, label=f"mode {i + 1}")
            ax.plot(t.value, t[f"modal_{i + 1}_Hz"], "x--", color=c, ms=4, lw=0.8)
        ax.set(xlabel=label, title=label.split(" (")[0])
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("frequency (Hz)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title + " — solid: natural (undamped), dashed: modal (with the capstan coupling)")
    return fig


def monotone(t: pd.DataFrame, col: str, sign: int) -> bool:
    d = np.diff(t[col].to_numpy())
    return bool(len(d) > 0 and np.all(sign * d > 0))  # one value shifts nothing: not shown


def main(argv: list[str] | None = None) -> Experiment:
    ap = parser(NAME, __doc__)
    ap.add_argument("--modes", type=int, default=5)
    ap.add_argument("--links", type=int, nargs="*", default=None,
                    help="chain lengths in links (default 540 600 660 720 900)")
    ap.add_argument("--loads", type=float, nargs="*", default=None, help="kg (default 0 10 25 50 75 100)")
    ap.add_argument("--stiffness", type=float, nargs="*", default=None, help="scales (default 0.5 0.75 1 1.5 2)")
    args = ap.parse_args(argv)
    ex = Experiment(NAME, args)
    K = segment_links(args, 4)
    links = args.links or ([540, 720] if args.quick else [540, 600, 660, 720, 900])
    loads = args.loads or ([0.0, 50.0] if args.quick else [0.0, 10.0, 25.0, 50.0, 75.0, 100.0])
    scales = args.stiffness or ([0.5, 2.0] if args.quick else [0.5, 0.75, 1.0, 1.5, 2.0])
    rig, pset = load_rig(), load_params()
    bad = [n for n in links if n % K or n < rig.links]
    if bad:
        raise SystemExit(f"--links {bad}: a chain length must be ≥ {rig.links} links and a multiple of K = {K}")
    ex.say(f"linearised chain, K = {K}: {len(links)} lengths, {len(loads)} loads, {len(scales)} stiffnesses")
    table = shift_table(rig, pset, K, links=links, loads=loads, scales=scales, modes=args.modes, say=ex.say)
    ex.table(table, "natural_frequency_shifts")
    ex.figure(plot_shifts(table, args.modes, f"linearised chain at {SPEED_M_S} m/s, rail A, K = {K}"),
              "natural_frequency_shifts")

    m = args.modes
    nat = [f"natural_{i + 1}_Hz" for i in range(m)]
    mod = [f"modal_{i + 1}_Hz" for i in range(m)]

    def change(t, cols):
        a, b = t[cols].iloc[0].to_numpy(), t[cols].iloc[-1].to_numpy()
        return ", ".join(f"{x:.2f}→{y:.2f}" for x, y in zip(a, b))

    t = table[table.variable == "chain_length"]
    alpha = [power_law_exponent(t.value, t[c]) for c in nat]
    ex.check("length", "a longer chain lowers the natural frequencies",
             all(monotone(t, c, -1) for c in nat) and all(monotone(t, c, -1) for c in mod),
             f"{t.value.iloc[0]:.2f} → {t.value.iloc[-1]:.2f} m: modes 1–{m} {change(t, nat)} Hz; f ∝ L^α, α = "
             + ", ".join(f"{a:.2f}" for a in alpha) + f" (a uniform string: −1); modal (with capstan) {change(t, mod)} "
                                                      "Hz")
    t = table[table.variable == "goods_load"]
    rel = (t[nat].iloc[-1].to_numpy() / t[nat].iloc[0].to_numpy() - 1) * 100
    ex.check("load", "goods load lowers the natural frequencies",
             all(monotone(t, c, -1) for c in nat) and all(monotone(t, c, -1) for c in mod),
             f"{t.value.iloc[0]:g} → {t.value.iloc[-1]:g} kg: modes 1–{m} {change(t, nat)} Hz ("
             + ", ".join(f"{r:+.0f} %" for r in rel) + f"); modal {change(t, mod)} Hz")
    t = table[table.variable == "stiffness_scale"]
    beta = [power_law_exponent(t.value, t[c]) for c in nat]
    ex.check("stiffness", "a stiffer chain raises the natural frequencies",
             all(monotone(t, c, +1) for c in nat) and all(monotone(t, c, +1) for c in mod),
             f"×{t.value.iloc[0]:g} → ×{t.value.iloc[-1]:g}: modes 1–{m} {change(t, nat)} Hz; f ∝ s^β, β = "
             + ", ".join(f"{b:.2f}" for b in beta) + f" (spring–mass: 0.5); modal {change(t, mod)} Hz")
    return ex.finish({"segment_links": K})


if __name__ == "__main__":
    use_cpu_devices()
    main()

"""The pitch pattern's lines in rig-twofold's records against the full model at the truth (not CI).

Simulates the steady rail's runs with the full model (K = 1; ``--segment-links``) at truth.toml plus hidden.toml's
fixed 43 Hz ripple, three ways in one process: without a pitch term, with the smooth sinusoid the
catalog had before (one harmonic, δ·(c/2π)·sin(2πX/(cp)) at the pattern's first-harmonic amplitude),
and with ``pitch_pattern`` at hidden.toml's eps. For every line k·f_z/c (k not a multiple of c) in the
band it prints the measured level and each model's, all in dB with the record's noise floor, and
the mean |model − data| over the lines where the data stand ≥ 6 dB above the model without a pitch
term (the pattern's lines).

    python3 benchmarks/pitch_pattern_lines.py --data /work/shared/data/rig-twofold
"""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fitting.friction import prepare_rail
from fitting.spectra import SEGMENT_S, welch_psd
from jaxchain.drive import reference_speed, reference_travel
from jaxchain.effects import Effect, pitch_pattern_fields, register
from jaxchain.params import load_params
from jaxchain.rig import load_dataset
from jaxchain.simulate import cached_model, run_model


def sinusoid_motion(e, t, speed_m_s, pitch_m, teeth):
    """The catalog's former term: δ·(c/2π)·sin(2πX_ref/(cp)) and its rate."""
    travel, v_ref = reference_travel(t, speed_m_s), reference_speed(t, speed_m_s)
    c = e.pitch_cavities
    psi = 2.0 * jnp.pi * travel / (c * pitch_m)
    return (e.pitch_deviation_m * c / (2.0 * jnp.pi) * jnp.sin(psi),
            e.pitch_deviation_m * jnp.cos(psi) * v_ref / pitch_m)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the rig-twofold folder (with truth and hidden.toml)")
    ap.add_argument("--rail", default="A")
    ap.add_argument("--speeds", type=float, nargs="*", default=[0.15, 0.22, 0.30])
    ap.add_argument("--segment-links", type=int, default=1, help="K of the model (1: the full chain)")
    args = ap.parse_args(argv)
    ds = load_dataset(args.data)
    hidden = {e["kind"]: e for e in tomllib.loads((args.data / "hidden.toml").read_text())["effect"]}
    pattern, ripple = hidden["pitch_pattern"], hidden["fixed_line"]
    pset = load_params(args.data / "truth.toml")
    rail = prepare_rail(ds, args.rail, 20.0, (0.5, 100.0))
    keep = np.array([r.speed_m_s in args.speeds for r in rail.runs])
    rail = rail.subset(keep)
    model = cached_model(ds.rig, args.segment_links)
    p = ds.rig.pitch_m
    c = int(pattern["c"])
    # the sprocket meets the links in falling index order; which one first only shifts the phase
    fields = pitch_pattern_fields(np.asarray(pattern["eps"])[::-1], p)
    ripple_fx = {"fixed_ripple_amplitude": float(ripple["a"]), "fixed_ripple_hz": float(ripple["f0_hz"])}
    register(Effect("pitch_sinusoid", "drive", (), chain_term=sinusoid_motion, in_catalog=False))
    variants = {"none": (set(), {}),
                "sinusoid": ({"pitch_sinusoid"}, {"pitch_deviation_m": fields["pitch_deviation_m"],
                                                   "pitch_cavities": float(c)}),
                "pattern": ({"pitch_pattern"}, fields)}
    print(f"pattern {pattern['eps']} (c = {c}) as fields: " + ", ".join(f"{k} = {v:.4g}" for k, v in fields.items()))
    fs = ds.rig.sample_rate_hz
    start, segment = int(round(rail.run_in_s * fs)), int(round(SEGMENT_S * fs))
    db = {}
    for name, (extra, fx) in variants.items():
        ps = [dataclasses.replace(q := pset.for_run(r.speed_m_s, r.load_kg, r.rail, r.teeth),
                                  effects=dataclasses.replace(q.effects, **ripple_fx, **fx)) for r in rail.runs]
        stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *ps)
        res = run_model(model, stacked, rail.duration_s, effects=frozenset({"fixed_ripple"} | extra), progress=False)
        accel = res.record.accel_m_s2.to_numpy().reshape(len(rail.runs), -1).T
        psd = np.asarray(welch_psd(accel[start:], fs, segment)[1])
        db[name] = 10 * np.log10(psd + rail.noise[:, None])
    f = rail.frequency_Hz
    errs: dict[str, list[float]] = {k: [] for k in variants}
    print(f"{'run':18s} {'k':>3s} {'f Hz':>7s} {'data':>7s} " + " ".join(f"{k:>9s}" for k in variants) + "  dB")
    for i, run in enumerate(rail.runs):
        fz = run.speed_m_s / p
        for k in range(1, int(100.0 * c / fz) + 1):
            if k % c == 0 or k * fz / c < 0.5:
                continue
            j = int(np.argmin(np.abs(f - k * fz / c)))
            near = slice(max(j - 1, 0), j + 2)
            level = {name: float(np.max(v[i, near])) for name, v in db.items()}
            data = float(np.max(rail.db[i, near]))
            mark = data - level["none"] >= 6.0
            if mark:
                for name in variants:
                    errs[name].append(abs(level[name] - data))
            print(f"{run.run_id:18s} {k:3d} {k * fz / c:7.2f} {data:7.1f} "
                  + " ".join(f"{level[n]:9.1f}" for n in variants) + ("  *" if mark else ""))
    print(f"lines ≥ 6 dB above the model without a pitch term (*): {len(errs['none'])}; mean |model − data|: "
          + ", ".join(f"{k} {np.mean(v):.1f} dB" for k, v in errs.items() if v))


if __name__ == "__main__":
    main()

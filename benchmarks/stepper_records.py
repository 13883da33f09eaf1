"""Records of a few short runs of the JAX stepper, saved or compared: a change of the stepper's speed keeps its results.

    python benchmarks/stepper_records.py save out/records_before.npz       # on the code before the change
    python benchmarks/stepper_records.py compare out/records_before.npz    # on the changed code

Cases (float64 unless named f32): the full model (N = 540) in both state layouts
(B = 2: (variants, links); B = 16: (links, variants)) with force and speed fields
and the energy account; a 54-segment model with a brake section on rail A and
every effect switched on (not rail B: its 0.12 m/s run sticks and slips, and a
relative change of 1e-14 in its speed moves its record by 2e-5, so it cannot
test equality to 1e-9); and a 20 s float32 run of the full model whose band
levels (dB) are compared. ``compare`` prints the largest relative difference
of every channel (scaled by the channel's largest magnitude) and the largest
band-level difference, and exits non-zero beyond 1e-9 (float64) or 0.1 dB.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from jaxchain import build_model, load_params, load_rig
from jaxchain.effects import ALL_EFFECTS
from jaxchain.params import EffectParams, RunConditions
from jaxchain.rig import Section
from jaxchain.simulate import run_model
from jaxchain.spectra import acceleration_psd, band_levels_db

BANDS_HZ = [(0.5, 5.0), (5.0, 15.0), (15.0, 30.0), (30.0, 50.0), (50.0, 100.0), (100.0, 200.0)]
CHANNELS = ("accel_m_s2", "speed_m_s", "drive_force_N", "inlet_force_N")
EFFECTS_ON = EffectParams(maxwell2_k_N_per_m=3e4, maxwell2_d_Ns_per_m=2e5, stiffening_p6_N_per_m2=5e7,
                          ripple_amplitude=5e-3, ripple_ratio=1.5, pitch_deviation_m=5e-5, pitch_cavities=4.0,
                          impact_N_s_per_m_s=0.5, stribeck_dmu=0.05, stribeck_v_s_m_s=0.02,
                          fixed_ripple_amplitude=5e-3, fixed_ripple_hz=7.0)


def _batch(p, speeds, loads, teeth):
    return dataclasses.replace(p, run=RunConditions(np.asarray(speeds, float), np.asarray(loads, float),
                                                    np.asarray(teeth, float)))


def _arrays(prefix: str, res) -> dict[str, np.ndarray]:
    out = {f"{prefix}/{k}": res.record[k].to_numpy() for k in CHANNELS}
    for k in ("force_N", "speed_m_s"):
        if res.fields is not None:
            out[f"{prefix}/field_{k}"] = np.asarray(res.fields[k])
    for k, v in (res.energy or {}).items():
        out[f"{prefix}/energy_{k}"] = np.atleast_1d(np.asarray(v, float))
    return out


def records() -> dict[str, np.ndarray]:
    """All cases' records, keyed 'case/channel'."""
    rig = load_rig()
    full = build_model(rig, 1)
    base = load_params().for_run(0.22, 50.0, "A", 12)
    out = {}
    p2 = _batch(base, [0.22, 0.15], [50.0, 20.0], [12.0, 10.0])
    out |= _arrays("full_B2", run_model(full, p2, 0.4, float64=True, field_every=10, energy=True, progress=False))
    p16 = _batch(base, np.linspace(0.1, 0.3, 16), np.linspace(0.0, 60.0, 16), np.full(16, 12.0))
    out |= _arrays("full_B16", run_model(full, p16, 0.3, float64=True, field_every=10, energy=True,
                                         progress=False))
    layout = list(rig.layout)
    layout[0] = Section("straight", "return", 3.0)
    layout.insert(1, Section("brake", "return", 0.6354, force_N=20.0))
    braked = build_model(dataclasses.replace(rig, layout=tuple(layout)), 10)
    pb = dataclasses.replace(_batch(load_params().for_run(0.22, 50.0, "A", 12), [0.22, 0.12], [50.0, 0.0],
                                    [12.0, 12.0]), effects=EFFECTS_ON)
    out |= _arrays("brake_effects", run_model(braked, pb, 1.2, float64=True, field_every=10,
                                              effects=frozenset(ALL_EFFECTS), progress=False))
    for name, b in (("f32_full", base), ("f32_full_B", load_params().for_run(0.15, 20.0, "B", 12))):
        res = run_model(full, b, 20.0, progress=False)
        f, psd = acceleration_psd(res.record.accel_m_s2.to_numpy(), rig.sample_rate_hz, run_in_s=5.0)
        out[f"{name}/band_levels_dB"] = band_levels_db(f, psd, BANDS_HZ)
    return out


def compare(saved: dict[str, np.ndarray], now: dict[str, np.ndarray]) -> bool:
    ok = True
    for key in sorted(saved):
        a, b = np.asarray(saved[key], float), np.asarray(now[key], float)
        if key.endswith("band_levels_dB"):
            diff, limit = float(np.max(np.abs(a - b))), 0.1
            print(f"{key:40s} max |Δ| = {diff:.3g} dB (limit {limit})")
        else:
            diff, limit = float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300)), 1e-9
            print(f"{key:40s} max rel. diff = {diff:.3g} (limit {limit:g})")
        ok &= diff <= limit
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("save", "compare"))
    ap.add_argument("path")
    args = ap.parse_args()
    now = records()
    if args.action == "save":
        np.savez_compressed(args.path, **now)
        print(f"wrote {len(now)} arrays to {args.path}")
        return 0
    with np.load(args.path) as f:
        saved = dict(f)
    ok = compare(saved, now)
    print("all within limits" if ok else "DIFFERENCES BEYOND THE LIMITS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Simulate rig-baseline's runs with the parameters it was made with and compare spectra with the records.

    python experiments/crosscheck_baseline.py [--dataset ../shared/data/rig-baseline] [--runs ...] [--segment-links 1]

Prints per run: RMS acceleration after 20 s (measured / simulated), the
dominant peak in each band (frequency, level in dB re 1 (m/s²)²/Hz) and the
band levels; writes a CSV table and one PNG per run (spectra overlaid).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from jaxchain import build_model, load_dataset, load_params
from jaxchain.io import save_figure_atomic, write_csv_atomic
from jaxchain.plotting import plot_record
from jaxchain.simulate import run_model
from jaxchain.spectra import acceleration_psd, band_levels_db, dominant_peak

BANDS = [(0.5, 5), (5, 15), (15, 30), (30, 50), (50, 100)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/rig-baseline")
    ap.add_argument("--runs", nargs="*", default=["v0.22_m50_A_z12", "v0.22_m50_A_z8", "v0.22_m50_A_z16",
                                                   "v0.08_m50_B_z12", "v0.22_m50_B_z12"])
    ap.add_argument("--segment-links", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("out/crosscheck"))
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    pset = load_params(args.dataset / "truth.toml")
    rows = []
    for run_id in args.runs:
        run = ds.run(run_id)
        meas = ds.record(run_id)
        p = pset.for_run(run.speed_m_s, run.load_kg, run.rail, run.teeth)
        sim = run_model(build_model(ds.rig, args.segment_links), p, len(meas) / ds.rig.sample_rate_hz,
                        progress=False).record
        fs = ds.rig.sample_rate_hz
        fm, pm = acceleration_psd(meas.accel_m_s2.to_numpy(), fs)
        f, ps = acceleration_psd(sim.accel_m_s2.to_numpy(), fs)
        row = {"run_id": run_id,
               "rms_measured_m_s2": float(meas.accel_m_s2[meas.time_s >= 20].std()),
               "rms_simulated_m_s2": float(sim.accel_m_s2[sim.time_s >= 20].std())}
        lm, ls = band_levels_db(fm, pm, BANDS), band_levels_db(f, ps, BANDS)
        print(f"{run_id}: RMS measured {row['rms_measured_m_s2']:.4g}, simulated {row['rms_simulated_m_s2']:.4g} m/s²")
        for (lo, hi), a, b in zip(BANDS, lm, ls):
            fpm, lpm = dominant_peak(fm, pm, lo, hi)
            fps, lps = dominant_peak(f, ps, lo, hi)
            key = f"{lo:g}-{hi:g}Hz"
            row |= {f"band_{key}_measured_dB": a, f"band_{key}_simulated_dB": b,
                    f"peak_{key}_measured_Hz": fpm, f"peak_{key}_simulated_Hz": fps,
                    f"peak_{key}_measured_dB": lpm, f"peak_{key}_simulated_dB": lps}
            print(f"  {key:>9}: band {a:6.1f} / {b:6.1f} dB; peak {fpm:6.2f} Hz {lpm:6.1f} dB / {fps:6.2f} Hz "
                  f"{lps:6.1f} dB")
        rows.append(row)
        save_figure_atomic(plot_record(sim, measured=meas, sample_rate_hz=fs, title=run_id), args.out / f"{run_id}.png")
    write_csv_atomic(pd.DataFrame(rows), args.out / "crosscheck.csv")


if __name__ == "__main__":
    main()

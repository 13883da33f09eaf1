"""Convergence of the reduced model (segments of K links) against the full 540-link model.

    python experiments/reduced_model_convergence.py [--duration 30] [--out out/reduced]

For each K and speed: error of the first five natural frequencies and of the
tracked-link acceleration RMS over 0.5–50 Hz (Welch spectrum after 5 s),
relative to K = 1. Writes a CSV table and prints it with PASS/FAIL against the
criteria (frequencies within 1 %, RMS within 5 %).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import signal

from jaxchain import build_model, load_params, load_rig, natural_frequencies
from jaxchain.io import write_csv_atomic
from jaxchain.simulate import run_model


def spectrum(model, p, duration):
    rec = run_model(model, p, duration, progress=False).record
    fs = model.rig.sample_rate_hz
    return signal.welch(rec.accel_m_s2.to_numpy()[int(5 * fs):], fs=fs, nperseg=4096)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--speeds", type=float, nargs="*", default=[0.08, 0.15, 0.22, 0.30])
    ap.add_argument("--segment-links", type=int, nargs="*", default=[2, 4, 5])
    ap.add_argument("--out", type=Path, default=Path("out/reduced"))
    args = ap.parse_args()
    rig, pset = load_rig(), load_params()
    rows = []
    for v in args.speeds:
        p = pset.for_run(v, 50.0, "A", 12)
        full = build_model(rig, 1)
        f, p1 = spectrum(full, p, args.duration)
        nf1 = natural_frequencies(full, p, 5)
        band = (f >= 0.5) & (f <= 50)
        for K in args.segment_links:
            model = build_model(rig, K)
            _, pk = spectrum(model, p, args.duration)
            nf = natural_frequencies(model, p, 5)
            rows.append({"speed_m_s": v, "segment_links": K,
                         "max_natural_frequency_error": float(np.max(np.abs(nf / nf1 - 1))),
                         "rms_error_0p5_50Hz": float(np.sqrt(pk[band].sum() / p1[band].sum()) - 1)})
            r = rows[-1]
            ok = r["max_natural_frequency_error"] < 0.01 and abs(r["rms_error_0p5_50Hz"]) < 0.05
            print(f"v={v:.2f} K={K}: natural frequencies {100 * r['max_natural_frequency_error']:.2f} %, "
                  f"RMS 0.5–50 Hz {100 * r['rms_error_0p5_50Hz']:+.1f} %  {'PASS' if ok else 'FAIL'}", flush=True)
    write_csv_atomic(pd.DataFrame(rows), args.out / "reduced_convergence.csv")


if __name__ == "__main__":
    main()

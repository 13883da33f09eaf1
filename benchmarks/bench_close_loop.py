"""End-to-end time of ``jaxchain close-loop`` per phase, on a dataset of rig-example's size.

    python benchmarks/bench_close_loop.py [DATASET] [--out OUT] [--segment-links 4]
    python benchmarks/bench_close_loop.py --virtual drive_ripple [--full]

With a dataset folder (default ../shared/data/rig-example): the close loop as
the command runs it. With ``--virtual EFFECT``: a virtual rig with rig-example's
run list (22 runs, 40 s records) and that effect switched on is made first
(``--full``: with the full 540-link model; default K = 4) and closed. Prints
the phase times and the result as JSON.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT.parent / "shared" / "data" / "rig-example"

VIRTUAL_EFFECTS = {
    "drive_ripple": {"ripple_amplitude": 0.01, "ripple_ratio": 17.25},
    "pitch_pattern": {"pitch_deviation_m": 5e-4, "pitch_cavities": 3.0},
    "meshing_impact": {"impact_N_s_per_m_s": 20.0},
    "stribeck": {"stribeck_dmu": 0.08, "stribeck_v_s_m_s": 0.035},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="?", type=Path, default=EXAMPLE)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--segment-links", type=int, default=4)
    ap.add_argument("--virtual", choices=sorted(VIRTUAL_EFFECTS), default=None)
    ap.add_argument("--full", action="store_true", help="virtual rig made with the full 540-link model")
    args = ap.parse_args()

    from jaxchain.devices import ensure_host_devices

    ensure_host_devices()
    from fitting.close_loop import CloseLoopConfig, close_loop
    from fitting.virtual_rig import write_virtual_dataset
    from jaxchain import build_model, load_dataset, load_params
    from jaxchain.params import EffectParams
    from jaxchain.rig import load_rig, load_runs

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_close_loop_"))
    pset = load_params()
    t0 = time.perf_counter()
    folder = args.dataset
    if args.virtual:
        runs = list(load_runs(EXAMPLE / "runs.csv", load_rig(EXAMPLE), None))
        folder = write_virtual_dataset(out / "virtual", pset, runs, duration_s=40.0,
                                       segment_links=1 if args.full else args.segment_links,
                                       effects=frozenset({args.virtual}),
                                       effect_params=EffectParams(**VIRTUAL_EFFECTS[args.virtual]))
    made = time.perf_counter() - t0
    ds = load_dataset(folder)
    cfg = CloseLoopConfig(segment_links=args.segment_links)
    t0 = time.perf_counter()
    report = close_loop(ds, build_model(ds.rig, cfg.segment_links), pset, cfg, state_dir=out, progress=False)
    print(json.dumps({"dataset": str(folder), "virtual_rig_s": made, "close_loop_s": time.perf_counter() - t0,
                      "phases_s": report.timings_s, "effects": [e["name"] for e in report.effects],
                      "baseline": report.baseline, "final": report.final}, indent=1))


if __name__ == "__main__":
    main()

"""``jaxchain close-loop DIR --out OUT``: fit, find what the model lacks, add it, report the error before and after."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path


def register(sub) -> None:
    from .close_loop import CloseLoopConfig

    d = CloseLoopConfig()
    p = sub.add_parser("close-loop", help="find effects the model lacks in a dataset and report errors before/after",
                       description=__doc__)
    p.add_argument("dataset", type=Path, help="dataset folder (hysteresis.csv and/or runs)")
    p.add_argument("--out", type=Path, required=True, help="output folder (report.json, report.md, residuals.png)")
    p.add_argument("--params", type=Path, default=None,
                   help="params.toml: material and drive where the dataset has no hysteresis tests (default: built-in)")
    p.add_argument("--segment-links", type=int, default=d.segment_links, help="links per segment of the run model")
    p.add_argument("--run-in", type=float, default=d.run_in_s, help="run-in left out of the spectra, s")
    p.add_argument("--friction-from-csv", action="store_true",
                   help="take each rail's friction from friction.csv instead of fitting it to the runs")
    p.add_argument("--friction-iterations", type=int, default=d.friction_iterations)
    p.add_argument("--effect-iterations", type=int, default=d.effect_iterations)
    p.add_argument("--max-effects", type=int, default=d.max_effects, help="effects added at most")
    p.add_argument("--line-strength", type=float, default=d.line_strength_db,
                   help="dB above the model for a residual line to count")
    p.add_argument("--faithful-segment-links", type=int, default=d.faithful_segment_links,
                   help="links per segment of the faithful model each residual line is checked against "
                        "(1: the full chain; no check unless finer than --segment-links)")
    p.add_argument("--no-faithful-fit", action="store_true",
                   help="report the reduced model's fit (skip the final refit of friction and effects on the "
                        "faithful model)")
    p.add_argument("--no-joint-material", action="store_true",
                   help="in the faithful fit, hold p1–p5 at the hysteresis fit (their stds still widen the "
                        "friction's) instead of fitting those the friction is coupled to with it")
    p.add_argument("--truth", type=Path, default=None,
                   help="truth.toml of the dataset (hidden.toml beside it is read too), or their folder: the "
                        "report then gives each run's error of the truth itself")
    p.add_argument("--restart", action="store_true",
                   help="discard the saved states in OUT and start over (a state of other inputs or settings "
                        "is refused otherwise)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from jaxchain.devices import ensure_host_devices

    ensure_host_devices()  # one JAX CPU device per core, before JAX starts its backend
    from jaxchain.params import load_params
    from jaxchain.resume import StaleStateError
    from jaxchain.rig import load_dataset
    from jaxchain.simulate import cached_model

    from .close_loop import CloseLoopConfig, close_loop
    from .close_loop_report import write_report
    from .close_loop_result import load_truth

    ds = load_dataset(args.dataset)  # validate everything before anything is written
    pset = load_params(args.params)
    truth = None if args.truth is None else load_truth(args.truth, {r.rail for r in ds.runs}, ds.rig.pitch_m)
    cfg = dataclasses.replace(CloseLoopConfig(), segment_links=args.segment_links, run_in_s=args.run_in,
                              fit_friction=not args.friction_from_csv, friction_iterations=args.friction_iterations,
                              effect_iterations=args.effect_iterations, max_effects=args.max_effects,
                              line_strength_db=args.line_strength,
                              faithful_segment_links=args.faithful_segment_links,
                              faithful_fit=not args.no_faithful_fit, joint_material=not args.no_joint_material)
    args.out.mkdir(parents=True, exist_ok=True)
    state = args.out / ".close_loop_state.json"
    if state.exists() and not args.restart:
        print(f"resuming from {state}")
    t0 = time.perf_counter()
    try:
        report = close_loop(ds, cached_model(ds.rig, cfg.segment_links), pset, cfg, state_dir=args.out,
                            restart=args.restart, log=lambda m: print(m, flush=True), truth=truth)
    except StaleStateError as exc:
        print(f"jaxchain close-loop: error: {exc}", file=sys.stderr)
        return 2
    js, md = write_report(report, args.out)
    for f in args.out.glob(".*_state.json"):  # a finished run needs no resume state
        f.unlink()
    b, f = report.baseline, report.final
    print(f"effects added: {', '.join(e['name'] for e in report.effects) or 'none'}; "
          f"unexplained lines: {len(report.unexplained)}")
    print(f"hysteresis RMSE {b['hysteresis_rmse_N']} → {f['hysteresis_rmse_N']} N; "
          f"spectral error {b['spectral_error_db']} → {f['spectral_error_db']} dB "
          f"({time.perf_counter() - t0:.0f} s); wrote {js} and {md}")
    return 0

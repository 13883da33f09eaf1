"""The ``jaxchain fit-hysteresis DIR --out OUT`` subcommand."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from .hysteresis import DEFAULT_SPREAD, fit_hysteresis, write_hysteresis_fit
from .hysteresis_data import load_hysteresis
from .tensile import SMOOTHING_METHODS

DEFAULT_BATCH_STARTS = 16
"""Starts per saved batch of ``jaxchain fit-hysteresis`` (the default 64 starts: 4 batches)."""

STATE_FOLDER = "hysteresis_state"
"""Where in OUT the fit keeps its finished batches until the results are written."""


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``fit-hysteresis`` to an argparse subparsers object; ``func`` runs it."""
    parser = subparsers.add_parser(
        "fit-hysteresis",
        help="identify the Zener_M parameters p1–p5 from the dataset's hysteresis.csv",
        description=(
            "Fit p1–p5 of the Zener_M material law (MODEL.md 2) to all tensile tests of DIR/hysteresis.csv "
            "jointly, from many starts at once; writes OUT/hysteresis_fit.json and OUT/hysteresis_fit.png."
        ),
    )
    parser.add_argument("dataset", metavar="DIR", type=Path, help="dataset folder (DATA.md)")
    parser.add_argument("--out", metavar="OUT", type=Path, required=True, help="output folder")
    parser.add_argument("--starts", type=int, default=64, help="number of starts, run at once (default 64)")
    parser.add_argument("--spread", type=float, default=DEFAULT_SPREAD,
                        help=f"starts lie within guess/spread … guess·spread (default {DEFAULT_SPREAD:g})")
    parser.add_argument("--smoothing", choices=SMOOTHING_METHODS, default="ramps",
                        help="preparation of the measured displacement (default: ramps, the crosshead's "
                             "piecewise-linear motion fitted to it)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts")
    parser.add_argument("--batch-starts", type=int, default=DEFAULT_BATCH_STARTS, metavar="N",
                        help=f"fit the starts N at a time (default {DEFAULT_BATCH_STARTS}); each finished batch is "
                             f"saved in OUT/{STATE_FOLDER}/ at once, so the same command after a kill computes "
                             "only the missing batches and gives the same result; the folder is removed when the "
                             "fit's files are written")
    parser.add_argument("--restart", action="store_true",
                        help=f"discard the saved state in OUT/{STATE_FOLDER}/ and start over (a state of other data "
                             "or settings is refused otherwise)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Validate, fit, write; 0 on success.

    Bad input raises :class:`jaxchain.errors.DatasetError` before anything is
    written (``jaxchain.cli.main`` reports it and returns 2).
    """
    if args.starts < 1 or args.spread < 1 or args.batch_starts < 1:
        raise SystemExit(f"need --starts ≥ 1, --spread ≥ 1 and --batch-starts ≥ 1, got {args.starts}, {args.spread}, "
                         f"{args.batch_starts}")
    data = load_hysteresis(args.dataset)
    state = args.out / STATE_FOLDER
    if state.is_dir() and not args.restart:
        print(f"resuming from {state} ({len(list(state.glob('batch_*.npz')))} batch(es) of starts saved)")
    try:
        fit = fit_hysteresis(data, starts=args.starts, spread=args.spread, smoothing=args.smoothing, seed=args.seed,
                             batch_starts=args.batch_starts, checkpoint=state, restart=args.restart,
                             progress=lambda i, n: print(f"batch {i}/{n} of starts done", flush=True))
    except RuntimeError as exc:
        print(f"jaxchain fit-hysteresis: error: {exc}")
        return 2
    json_path, png_path = write_hysteresis_fit(fit, args.out)
    shutil.rmtree(state, ignore_errors=True)
    print(fit.summary())
    print(f"wrote {json_path} and {png_path}")
    return 0

"""The ``jaxchain fit-hysteresis DIR --out OUT`` subcommand."""

from __future__ import annotations

import argparse
from pathlib import Path

from .hysteresis import DEFAULT_SPREAD, fit_hysteresis, write_hysteresis_fit
from .hysteresis_data import load_hysteresis
from .tensile import SMOOTHING_METHODS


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
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Validate, fit, write; 0 on success.

    Bad input raises :class:`jaxchain.errors.DatasetError` before anything is
    written (``jaxchain.cli.main`` reports it and returns 2).
    """
    if args.starts < 1 or args.spread < 1:
        raise SystemExit(f"need --starts ≥ 1 and --spread ≥ 1, got {args.starts}, {args.spread}")
    data = load_hysteresis(args.dataset)
    fit = fit_hysteresis(data, starts=args.starts, spread=args.spread, smoothing=args.smoothing, seed=args.seed)
    json_path, png_path = write_hysteresis_fit(fit, args.out)
    print(fit.summary())
    print(f"wrote {json_path} and {png_path}")
    return 0

"""The ``jaxchain`` command: subcommands for simulation, fitting and benchmarks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="simulate one conveyor run and write its record",
                       description="Simulate one conveyor run from rest; the CSV has the time base and "
                                   "units of a measured record, so the two compare directly.")
    p.add_argument("--dataset", type=Path, default=None, help="dataset folder (default: the built-in 9 m U-layout rig)")
    p.add_argument("--run", dest="run_id", default=None, help="run id from the dataset's runs.csv")
    p.add_argument("--speed", type=float, default=None, help="nominal conveying speed, m/s (0 < v ≤ 10: forward only)")
    p.add_argument("--load", type=float, default=None, help="goods mass on the carry strand, kg (≥ 0)")
    p.add_argument("--rail", default=None, help="slide rail (a friction table of the parameters)")
    p.add_argument("--teeth", type=int, default=None, help="drive sprocket teeth, ≥ 6 (default: the rig's)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated time, s (default 60, at most 3600)")
    p.add_argument("--segment-links", type=int, default=1, help="links per segment of the reduced model (1: full)")
    p.add_argument("--params", type=Path, default=None, help="params.toml (DATA.md); default: built-in")
    p.add_argument("--time-step", default="converged", metavar="converged|stable|SECONDS",
                   help="converged (default: halve the stability step until halving moves the RMS and band "
                        "levels by < 5 %% beyond their noise, on a probe of up to 10 s), stable (the stability "
                        "step) or a step in s (refused beyond the stability limit)")
    p.add_argument("--float64", action="store_true", help="simulate in double precision")
    p.add_argument("--out", type=Path, default=None, help="CSV: time_s, accel_m_s2, speed_m_s, drive_force_N")
    p.add_argument("--plot", type=Path, default=None, help="PNG: acceleration, speed and spectrum")
    p.set_defaults(func=_simulate)


def _simulate(args) -> int:
    from .errors import InputError, UnstableTimeStepError
    from .io import save_figure_atomic, write_csv_atomic
    from .rig import load_dataset
    from .simulate import simulate

    run = None
    measured = None
    if args.run_id is not None:
        if args.dataset is None:
            raise InputError("--run", "needs --dataset, the folder whose runs.csv has the run")
        given = [o for o in ("speed", "load", "rail", "teeth") if getattr(args, o) is not None]
        if given:
            raise InputError(f"--{given[0]}", "not with --run: the run fixes speed, load, rail and teeth")
        ds = load_dataset(args.dataset)
        try:
            run = ds.run(args.run_id)
        except KeyError as exc:
            raise InputError("--run", exc.args[0]) from None
        measured = ds.record(args.run_id)
    elif args.speed is None or args.load is None:
        raise InputError("--speed" if args.speed is None else "--load",
                         "give --run RUN_ID (with --dataset), or --speed and --load (and --rail, --teeth)")
    try:  # InputError's API names become the options' names in main
        res = simulate(args.dataset, args.params, run=run, speed_m_s=args.speed, load_kg=args.load, rail=args.rail,
                       teeth=args.teeth, duration_s=args.duration, segment_links=args.segment_links,
                       time_step=args.time_step, float64=args.float64)
    except UnstableTimeStepError as exc:
        raise InputError("--time-step", str(exc).replace("time_step", "--time-step")) from None
    rec = res.record
    if args.out:
        write_csv_atomic(rec[["time_s", "accel_m_s2", "speed_m_s", "drive_force_N"]], args.out)
        print(f"wrote {args.out}")
    if args.plot:
        from .plotting import plot_record

        title = args.run_id or f"v = {rec.speed_m_s.iloc[-1]:.3g} m/s"
        fig = plot_record(rec, measured=measured, sample_rate_hz=res.model.rig.sample_rate_hz, title=title)
        save_figure_atomic(fig, args.plot)
        print(f"wrote {args.plot}")
    after = rec[rec.time_s >= min(20.0, rec.time_s.iloc[-1] / 2)]
    step = res.time_step
    assert step is not None  # simulate says which step it took
    print(f"time step ({step.rule}): {step.reason}")
    print(f"dt = {res.dt_s:.3g} s (limit {res.step_limit_s:.3g} s), {res.model.segments} segments; "
          f"after run-in: mean speed {after.speed_m_s.mean():.4f} m/s, RMS acceleration "
          f"{after.accel_m_s2.std():.4g} m/s², mean drive force {after.drive_force_N.mean():.1f} N")
    return 0


SUBCOMMAND_MODULES = ("jaxchain.sweep", "fitting.cli_hysteresis", "fitting.cli_friction", "fitting.cli_close_loop",
                      "jaxchain.bench")
"""Modules that add their own subcommands (each has ``register(subparsers)``)."""


def _subcommand_registrars():
    """The modules of :data:`SUBCOMMAND_MODULES`, imported.

    A module that is missing or fails to import is an error naming it (a
    subcommand never goes silently missing); the cause is chained.
    """
    import importlib

    mods = []
    for name in SUBCOMMAND_MODULES:
        try:
            mods.append(importlib.import_module(name))
        except Exception as exc:
            raise ImportError(f"jaxchain: the subcommands of {name} could not be loaded ({type(exc).__name__}: "
                              f"{exc}); the installation is incomplete or broken") from exc
    return mods


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the usage is one ``--help`` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jaxchain", description=__doc__)
    parser.add_argument("--version", action="version", version=f"jaxchain {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(sub)
    for mod in _subcommand_registrars():
        mod.register(sub)
    return parser


def _user_error(exc: BaseException | str) -> str:
    """One line saying what the user got wrong."""
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return " ".join(str(exc).split())


def main(argv: list[str] | None = None) -> int:
    """Run a subcommand. A user error (bad input, a stale resume state, an unstable step, a diverged run, a
    file that cannot be read or written) is one line on stderr and exit code 2, in every subcommand."""
    from .checks import CLI_OPTIONS
    from .errors import DatasetError, InputError, SimulationDiverged, UnstableTimeStepError
    from .resume import StaleStateError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        message = _user_error(exc.renamed(CLI_OPTIONS))
    except (DatasetError, UnstableTimeStepError, SimulationDiverged, StaleStateError, OSError) as exc:
        message = _user_error(exc)
    except SystemExit as exc:  # the subcommands' own refusals: SystemExit("what was wrong")
        if not isinstance(exc.code, str):
            raise
        message = _user_error(exc.code)
    print(f"jaxchain {args.command}: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

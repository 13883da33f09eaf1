"""Shared parts of the paper's variant calculations: arguments, PASS/FAIL lines, output files.

Every experiment script builds its arguments with :func:`parser`, runs with
an :class:`Experiment` (output folder, checks, timing) and writes tables with
:meth:`Experiment.table` and figures with :meth:`Experiment.figure`; at the end
:meth:`Experiment.finish` writes ``checks.csv`` (one row per conclusion
checked: PASS/FAIL and the measured numbers) and prints a summary.

Sizes: the default is the reduced model of the script's choice on a CPU in
minutes; ``--quick`` a tiny case for the tests (seconds, the checks are then
only smoke: their thresholds hold for the default size); ``--full`` the
540-link model (K = 1), meant for a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from jaxchain.io import save_figure_atomic, write_csv_atomic, write_json_atomic

QUICK_SEGMENT_LINKS = 10
"""K of the --quick runs: 54 segments (natural frequencies within ~2 % of the full model)."""


def use_cpu_devices(n: int = 2) -> None:
    """Split the CPU into ``n`` XLA devices (ensembles shard their variants over them), if JAX has not started yet."""
    if os.environ.get("JAX_PLATFORMS", "cpu") not in ("", "cpu"):
        return
    try:
        import jax

        jax.config.update("jax_num_cpu_devices", n)
    except Exception:  # noqa: BLE001 - the backend is already initialised: keep what it has
        pass


def parser(name: str, doc: str) -> argparse.ArgumentParser:
    """The common arguments: --out, --quick, --full, --segment-links, --no-progress."""
    ap = argparse.ArgumentParser(prog=f"{name}.py", description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out") / name, help=f"output folder (default out/{name})")
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="tiny case for the tests (seconds; the checks are smoke only)")
    size.add_argument("--full", action="store_true", help="the full 540-link model (K = 1), meant for a GPU")
    ap.add_argument("--segment-links", type=int, default=None,
                    help="links per segment K of the reduced model (overrides the default)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def segment_links(args: argparse.Namespace, default: int) -> int:
    """K for this run: --segment-links, else 1 with --full, QUICK_SEGMENT_LINKS with --quick, else ``default``."""
    if args.segment_links is not None:
        return int(args.segment_links)
    if args.full:
        return 1
    if args.quick:
        return QUICK_SEGMENT_LINKS
    return default


def size_name(args: argparse.Namespace) -> str:
    return "quick" if args.quick else "full" if args.full else "default"


@dataclasses.dataclass
class Check:
    """One conclusion of the paper checked against measured numbers."""

    conclusion: str
    claim: str
    passed: bool
    detail: str

    @property
    def line(self) -> str:
        return f"{'PASS' if self.passed else 'FAIL'}  [{self.conclusion}] {self.claim}: {self.detail}"


class Experiment:
    """Output folder, PASS/FAIL checks and progress lines of one experiment run."""

    def __init__(self, name: str, args: argparse.Namespace):
        self.name = name
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.checks: list[Check] = []
        self.files: list[Path] = []
        self.start = time.perf_counter()
        self.progress_bars = not args.no_progress
        self.say(f"{name}: size {size_name(args)}, output {self.out}")

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def say(self, message: str) -> None:
        """A progress line with the elapsed time."""
        print(f"[{self.elapsed():7.1f} s] {message}", flush=True)

    def check(self, conclusion: str, claim: str, passed: bool, detail: str) -> Check:
        """Record and print one PASS/FAIL line."""
        c = Check(str(conclusion), claim, bool(passed), detail)
        self.checks.append(c)
        print(c.line, flush=True)
        return c

    def table(self, df: pd.DataFrame, name: str) -> Path:
        path = self.out / f"{name}.csv"
        write_csv_atomic(df, path)
        self.files.append(path)
        self.say(f"wrote {path}")
        return path

    def figure(self, fig, name: str, dpi: int = 110) -> Path:
        path = self.out / f"{name}.png"
        save_figure_atomic(fig, path, dpi=dpi)
        self.files.append(path)
        self.say(f"wrote {path}")
        return path

    def finish(self, summary: dict | None = None) -> Experiment:
        """Write checks.csv and summary.json, print the PASS/FAIL lines again."""
        rows = [dataclasses.asdict(c) | {"result": "PASS" if c.passed else "FAIL"} for c in self.checks]
        self.table(pd.DataFrame(rows, columns=["conclusion", "claim", "result", "detail", "passed"]), "checks")
        info = {"experiment": self.name, "size": size_name(self.args), "runtime_s": round(self.elapsed(), 1),
                "argv": sys.argv[1:], "checks": rows, **(summary or {})}
        write_json_atomic(_plain(info), self.out / "summary.json")
        print(f"--- {self.name}: {sum(c.passed for c in self.checks)}/{len(self.checks)} PASS "
              f"in {self.elapsed():.0f} s ---")
        for c in self.checks:
            print(c.line)
        return self

    @property
    def all_passed(self) -> bool:
        return all(c.passed for c in self.checks)


def _plain(obj):
    """JSON-friendly copy (NumPy scalars and arrays to Python numbers and lists)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def spearman(x, y) -> float:
    """Spearman rank correlation of two 1-D samples (NaNs dropped)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    rx = pd.Series(x[ok]).rank().to_numpy()
    ry = pd.Series(y[ok]).rank().to_numpy()
    return float(np.corrcoef(rx, ry)[0, 1])


def power_law_fit(x, y) -> tuple[float, float]:
    """Least-squares fit y ≈ c·x^β in log–log: (β, c)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    if len(np.unique(x[ok])) < 2:
        return float("nan"), float("nan")
    beta, log_c = np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)
    return float(beta), float(np.exp(log_c))


def power_law_exponent(x, y) -> float:
    """Least-squares slope of log y over log x."""
    return power_law_fit(x, y)[0]


def batched_params(pset, rows: pd.DataFrame, *, speed_m_s=0.22, load_kg=50.0, rail="A", teeth=12):
    """A parameter pytree with leaves (B,) for a variant table (jaxchain.ensemble.variant_params)."""
    from jaxchain.ensemble import variant_params

    base = {"speed_m_s": speed_m_s, "load_kg": load_kg, "rail": rail, "teeth": teeth}
    return variant_params(pset, base, rows.reset_index(drop=True))


def mpl():
    """matplotlib.pyplot with the headless backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

"""Resumable parameter sweeps on disk (``jaxchain sweep CONFIG.toml --out DIR``).

The config names the rig, the base parameters and run, and the variants:
grids (cartesian product), lists (zipped), or seeded random samples. The
variants are cut into chunks; each finished chunk is written to
``DIR/chunks/`` at once (metrics as parquet, spectra as npz).
``DIR/manifest.json`` is a :mod:`jaxchain.resume` state, written once: the
plan (variants, chunks, the time step and why) and the fingerprint of the config, dataset
and params files, the options and jaxchain's version. Running the same
command again computes only the chunks whose files are missing; a DIR holding
another sweep (other files, options or version) is refused naming what
differs, and ``--restart`` starts it over. When all chunks are done,
``DIR/metrics.parquet`` and ``DIR/spectra.npz`` hold the lot.

Several processes (``--coordinator``, :mod:`jaxchain.hosts`) share the chunks
round robin: each computes its own on its local devices and writes only its
own chunk files; process 0 writes the manifest and the merged results.

Config format (TOML)::

    [rig]
    dataset = "path/to/dataset"      # optional; default: the built-in rig
    params = "params.toml"           # optional; default: built-in parameters

    [run]                            # the base run; all optional
    speed_m_s = 0.22
    load_kg = 50.0
    rail = "A"
    teeth = 12
    duration_s = 30.0
    run_in_s = 10.0
    segment_links = 2
    float64 = false
    time_step = "converged"          # or "stable", or a step in s (jaxchain.convergence.choose_step)
    chunk_variants = 256             # variants per saved chunk

    [grid]                           # cartesian product of the axes
    speed_m_s = { start = 0.04, stop = 0.30, num = 200 }
    teeth = [8, 12, 16]

    [list]                           # zipped lists (all the same length), crossed with the grid
    # load_kg = [10, 50]

    [random]                         # seeded uniform samples, crossed with the grid
    # seed = 1
    # samples = 100
    # mu0 = { low = 0.15, high = 0.25 }
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from . import checks, hosts
from .convergence import choose_step, parse_time_step
from .ensemble import VARIANT_COLUMNS, run_ensemble, variant_params
from .errors import DatasetError, InputError, UnstableTimeStepError
from .io import write_npz_atomic, write_parquet_atomic
from .model import RECOMMENDED_SEGMENT_LINKS, ChainModel
from .params import ModelParams, ParameterSet, load_params
from .resume import Fingerprint, ResumeState
from .rig import MAX_MU, load_rig
from .simulate import cached_model

RUN_DEFAULTS = {"speed_m_s": 0.22, "load_kg": 50.0, "rail": None, "teeth": None, "duration_s": 30.0,
                "run_in_s": 10.0, "segment_links": RECOMMENDED_SEGMENT_LINKS, "float64": False,
                "time_step": "converged", "chunk_variants": 256}

MAX_VARIANTS = 10_000_000
"""A config that asks for more variants is refused (the variant table is built in memory)."""


def _positive(name: str, x: Any) -> float:
    return checks.number(name, x, low=0.0, low_open=True)


def _at_least_zero(name: str, x: Any) -> float:
    return checks.number(name, x, low=0.0)


def _text(name: str, x: Any) -> str:
    if not isinstance(x, str) or not x:
        raise InputError(name, f"expected a text, got {x!r}")
    return x


def _flag(name: str, x: Any) -> bool:
    if not isinstance(x, bool):
        raise InputError(name, f"expected true or false, got {x!r}")
    return x


VALUE_CHECKS: dict[str, Callable[[str, Any], Any]] = {
    "speed_m_s": checks.speed, "load_kg": checks.load, "teeth": checks.sprocket_teeth, "rail": _text,
    "mu0": lambda name, x: checks.number(name, x, low=0.0, high=MAX_MU),
    "G_s_per_m": checks.number, "H_m_per_N": checks.number,
    "p1_N_per_mm": _positive, "p2_N_per_mm": _positive, "p3_Ns_per_mm": _positive,
    "p4_per_mm": _at_least_zero, "p5_s_per_mm": _at_least_zero, "stiffness_scale": _positive,
    "k_D_N_per_m": _positive, "c_D_Ns_per_m": _positive,
}
"""The accepted values of each variant column (the ranges of params.toml); :data:`VARIANT_COLUMNS` has them all."""

RUN_CHECKS: dict[str, Callable[[str, Any], Any]] = {
    "speed_m_s": checks.speed, "load_kg": checks.load, "teeth": checks.sprocket_teeth, "rail": _text,
    "duration_s": lambda name, x: checks.number(name, x, low=0.0, low_open=True, high=checks.MAX_DURATION_S,
                                                unit="s"),
    "run_in_s": lambda name, x: checks.number(name, x, low=0.0, unit="s"),
    "segment_links": lambda name, x: checks.whole(name, x, low=1),
    "float64": _flag, "time_step": lambda name, x: parse_time_step(name, x, None),
    "chunk_variants": lambda name, x: checks.whole(name, x, low=1, high=MAX_VARIANTS),
}
"""The accepted values of the [run] keys (a ``None`` default is taken from the rig or the parameters)."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A parsed sweep config: where the rig and parameters come from, the base run, the variants."""

    path: Path
    dataset: Path | None
    params: Path | None
    run: dict
    variants: pd.DataFrame

    def fingerprint(self) -> Fingerprint:
        """What the sweep's results depend on: the config, dataset and params files, the plan, the version."""
        return Fingerprint.of("sweep", files={"config": self.path, "dataset": self.dataset, "params": self.params},
                              options={"variants": len(self.variants), **self.run})


def _checked(file: Path, where: str, check: Callable[[str, Any], Any], value: Any) -> Any:
    """``check(where, value)`` with its InputError as a DatasetError naming the file and the place."""
    try:
        return check(where, value)
    except InputError as exc:
        raise DatasetError(file, where, exc.detail) from None


def _table(doc: dict, key: str, file: Path) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise DatasetError(file, f"[{key}]", f"expected a table, got {value!r}")
    return value


def _axis(name: str, spec: Any, file: Path, table: str) -> np.ndarray:
    where = f"[{table}] {name}"
    if name not in VARIANT_COLUMNS:
        raise DatasetError(file, where, f"unknown parameter; expected one of {sorted(VARIANT_COLUMNS)}")
    if isinstance(spec, list):
        if not spec:
            raise DatasetError(file, where, "empty list")
        values = [_checked(file, f"{where}[{i}]", VALUE_CHECKS[name], v) for i, v in enumerate(spec)]
        return np.asarray(values, dtype=object if name == "rail" else float)
    if isinstance(spec, dict) and {"start", "stop", "num"} <= spec.keys() and name != "rail":
        start, stop = (_checked(file, f"{where}.{k}", VALUE_CHECKS[name], spec[k]) for k in ("start", "stop"))
        num = _checked(file, f"{where}.num", lambda n, x: checks.whole(n, x, low=1, high=MAX_VARIANTS), spec["num"])
        return np.linspace(start, stop, num)
    raise DatasetError(file, where, "expected a list" + ("" if name == "rail" else " or { start, stop, num }"))


def _random_columns(rnd: dict, file: Path) -> dict[str, np.ndarray]:
    rnd = dict(rnd)
    seed = _checked(file, "[random] seed", lambda n, x: checks.whole(n, x, low=0), rnd.pop("seed", 0))
    n = _checked(file, "[random] samples", lambda n, x: checks.whole(n, x, low=1, high=MAX_VARIANTS),
                 rnd.pop("samples", 0))
    rng = np.random.default_rng(seed)
    cols = {}
    for k, spec in rnd.items():
        where = f"[random] {k}"
        if k not in VARIANT_COLUMNS or k == "rail" or not isinstance(spec, dict) or not {"low", "high"} <= spec.keys():
            raise DatasetError(file, where, "expected a parameter name = { low, high } (not rail)")
        low, high = (_checked(file, f"{where}.{b}", VALUE_CHECKS[k], spec[b]) for b in ("low", "high"))
        if low > high:
            raise DatasetError(file, where, f"expected low ≤ high, got {low!r} > {high!r}")
        cols[k] = rng.uniform(low, high, n)
    return cols


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Parse and validate a sweep config.

    Raises:
        DatasetError: naming the file and the table and key (``[grid] speed_m_s``) that is wrong.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(path, None, "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(path, None, f"not valid TOML: {exc}") from None
    except OSError as exc:
        raise DatasetError(path, None, f"cannot be read ({exc.strerror or exc})") from None
    unknown = set(doc) - {"rig", "run", "grid", "list", "random"}
    if unknown:
        raise DatasetError(path, None, f"unknown table(s) {sorted(unknown)}; expected rig, run, grid, list, random")
    rig = _table(doc, "rig", path)
    for k in set(rig) - {"dataset", "params"}:
        raise DatasetError(path, f"[rig] {k}", "unknown key; expected dataset, params")
    files = {k: (path.parent / _checked(path, f"[rig] {k}", _text, rig[k])).resolve() if k in rig else None
             for k in ("dataset", "params")}
    run = dict(RUN_DEFAULTS)
    for k, v in _table(doc, "run", path).items():
        if k not in RUN_DEFAULTS:
            raise DatasetError(path, f"[run] {k}", f"unknown key; expected one of {sorted(RUN_DEFAULTS)}")
        run[k] = _checked(path, f"[run] {k}", RUN_CHECKS[k], v)
    if float(run["run_in_s"]) >= float(run["duration_s"]):  # type: ignore[arg-type]
        raise DatasetError(path, "[run] run_in_s", f"expected less than duration_s = {run['duration_s']!r} s, "
                                                   f"got {run['run_in_s']!r}")
    axes = {k: _axis(k, v, path, "grid") for k, v in _table(doc, "grid", path).items()}
    lists = {k: _axis(k, v, path, "list") for k, v in _table(doc, "list", path).items()}
    if len({len(v) for v in lists.values()}) > 1:
        raise DatasetError(path, "[list]", f"lists have different lengths {sorted({len(v) for v in lists.values()})}")
    rnd = _random_columns(_table(doc, "random", path), path) if _table(doc, "random", path) else {}
    count = math.prod(len(v) for v in axes.values()) * max(
        [len(v) for v in lists.values()] or [1]) * max([len(v) for v in rnd.values()] or [1])
    if count > MAX_VARIANTS:
        raise DatasetError(path, "[grid]", f"{count} variants; at most {MAX_VARIANTS} in one sweep")
    table = pd.DataFrame(list(itertools.product(*axes.values())),
                         columns=list(axes)) if axes else pd.DataFrame(index=[0])
    for extra in (lists, rnd):
        if extra:
            table = table.merge(pd.DataFrame(extra), how="cross")
    table = table.drop(columns=[c for c in table.columns if c not in VARIANT_COLUMNS]).reset_index(drop=True)
    return SweepConfig(path, files["dataset"], files["params"], run, table)


def _chunk_files(out: Path, i: int) -> tuple[Path, Path]:
    return out / "chunks" / f"chunk_{i:05d}.parquet", out / "chunks" / f"chunk_{i:05d}_spectra.npz"


def chunk_done(out: Path, i: int) -> bool:
    """Whether chunk ``i`` is saved (both files; each is written atomically, the spectra first)."""
    return all(f.exists() for f in _chunk_files(out, i))


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """What a config means on its rig and parameters: the model, the base run, all variants' parameters."""

    model: ChainModel
    pset: ParameterSet
    base: dict
    params: ModelParams


def plan_sweep(cfg: SweepConfig) -> SweepPlan:
    """Load the rig and parameters a config names and check the config against them (nothing is simulated).

    Raises:
        DatasetError: a bad dataset or params file, or a value they refuse (a rail without friction
            parameters, segment_links that do not divide the chain), named as in the config.
    """
    rig = load_rig(cfg.dataset)
    pset = load_params(cfg.params)
    run = cfg.run
    base = {"speed_m_s": run["speed_m_s"], "load_kg": run["load_kg"], "rail": run["rail"] or next(iter(pset.friction)),
            "teeth": run["teeth"] if run["teeth"] is not None else rig.teeth}
    try:
        return SweepPlan(cached_model(rig, run["segment_links"]), pset, base, variant_params(pset, base, cfg.variants))
    except InputError as exc:  # a value the rig or the parameters refuse: named as in the config
        where = f"[grid/list/random] {exc.name}" if exc.name in cfg.variants else f"[run] {exc.name}"
        raise DatasetError(cfg.path, where, exc.detail) from None


def run_sweep(config: str | Path | SweepConfig, out: str | Path, *, progress: bool = True,
              restart: bool = False) -> pd.DataFrame:
    """Run (or resume) a sweep; returns all metrics once every chunk is done.

    The step is chosen once, for all variants, by the config's ``time_step``
    (:func:`jaxchain.convergence.choose_step`) and saved in the manifest; ``metrics.attrs['time_step']``
    says which and why (:meth:`jaxchain.convergence.TimeStepChoice.to_json`).

    With several processes (:func:`jaxchain.hosts.initialize`) every process calls this with the same
    arguments; each computes its share of the chunks, and every one returns the whole result.

    Raises:
        StaleStateError: ``out`` holds a sweep of other inputs or options (``restart`` starts over).
        DatasetError, InputError: a bad config, dataset or params file, or a run condition out of range.
    """
    cfg = config if isinstance(config, SweepConfig) else load_sweep_config(config)
    out = Path(out)
    plan = plan_sweep(cfg)
    model, pset, base, run = plan.model, plan.pset, plan.base, cfg.run
    n, size = len(cfg.variants), run["chunk_variants"]
    chunks = -(-n // size)
    manifest = out / "manifest.json"
    # every process checks a saved state (the same files: the same verdict); only process 0 writes
    if hosts.is_main() or not restart:
        state = ResumeState(manifest, cfg.fingerprint(), restart=restart)
    if hosts.is_main():
        if restart or not state.resumed:
            for i in range(chunks):
                for f in _chunk_files(out, i):
                    f.unlink(missing_ok=True)
        if not state.resumed:
            # one step for all variants, so a variant's result does not depend on its chunk
            try:
                choice = choose_step(model, plan.params, run["time_step"], duration_s=float(run["duration_s"]),
                                     float64=run["float64"], progress=progress)
            except (InputError, UnstableTimeStepError) as exc:
                raise DatasetError(cfg.path, "[run] time_step", str(exc).removeprefix("time_step: ")) from None
            state.update_many({"variants": n, "chunk_variants": size, "chunks": chunks, "dt_s": choice.dt_s,
                               "time_step": choice.to_json()})
        (out / "chunks").mkdir(parents=True, exist_ok=True)
    hosts.barrier("sweep: manifest written")
    if not hosts.is_main():
        state = ResumeState(manifest, cfg.fingerprint())
    dt_s = float(state["dt_s"])
    todo = [i for i in hosts.my_share(list(range(chunks))) if not chunk_done(out, i)]
    for i in tqdm(todo, desc="sweep chunks", unit="chunk", disable=not progress):
        rows = cfg.variants.iloc[i * size:(i + 1) * size].reset_index(drop=True)
        res = run_ensemble(model, variant_params(pset, base, rows), float(run["duration_s"]),
                           run_in_s=float(run["run_in_s"]), float64=run["float64"], progress=False, dt_s=dt_s,
                           devices=jax.local_devices())
        metrics = pd.concat([pd.DataFrame({"variant": np.arange(i * size, i * size + len(rows))}), rows, res.metrics],
                            axis=1)
        parquet, npz = _chunk_files(out, i)
        write_npz_atomic(npz, frequency_Hz=res.frequency_Hz, psd=res.psd, variant=metrics["variant"].to_numpy())
        write_parquet_atomic(metrics, parquet)
    hosts.barrier("sweep: every chunk written")
    metrics = pd.concat([pd.read_parquet(_chunk_files(out, i)[0]) for i in range(chunks)], ignore_index=True)
    metrics.attrs["time_step"] = state["time_step"]
    if hosts.is_main():
        write_parquet_atomic(metrics, out / "metrics.parquet")
        spectra = [np.load(_chunk_files(out, i)[1]) for i in range(chunks)]
        write_npz_atomic(out / "spectra.npz", frequency_Hz=spectra[0]["frequency_Hz"],
                        psd=np.concatenate([s["psd"] for s in spectra]),
                        variant=np.concatenate([s["variant"] for s in spectra]))
    hosts.barrier("sweep: merged")
    return metrics


def register(sub) -> None:
    """Add the ``sweep`` subcommand."""
    p = sub.add_parser("sweep", help="run a resumable parameter sweep", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", type=Path, help="sweep config (TOML, format above)")
    p.add_argument("--out", type=Path, required=True, help="output folder (resumes what is there)")
    p.add_argument("--restart", action="store_true", help="discard what OUT holds and start the sweep over")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="several processes: process 0's address (the same for all), or 'auto' to read a cluster "
                        f"scheduler's variables (default ${hosts.ENV['coordinator']})")
    p.add_argument("--num-processes", type=int, default=None,
                   help=f"several processes: how many (default ${hosts.ENV['num_processes']})")
    p.add_argument("--process-id", type=int, default=None,
                   help=f"several processes: this one's index from 0 (default ${hosts.ENV['process_id']})")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    several = hosts.initialize(args.coordinator, args.num_processes, args.process_id)
    metrics = run_sweep(args.config, args.out, restart=args.restart, progress=not several or hosts.is_main())
    if hosts.is_main():
        print(f"time step: {metrics.attrs['time_step']['reason']}")
        print(f"{len(metrics)} variants in {args.out / 'metrics.parquet'}; spectra in {args.out / 'spectra.npz'}")
    return 0

"""Resumable parameter sweeps on disk (``jaxchain sweep CONFIG.toml --out DIR``).

The config names the rig, the base parameters and run, and the variants:
grids (cartesian product), lists (zipped), or seeded random samples. The
variants are cut into chunks; each finished chunk is written to
``DIR/chunks/`` at once (metrics as parquet, spectra as npz) and recorded in
``DIR/manifest.json``. Running the same command again computes only the
missing chunks; a different config in the same DIR is refused. When all
chunks are done, ``DIR/metrics.parquet`` and ``DIR/spectra.npz`` hold the lot.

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

import dataclasses
import hashlib
import itertools
import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .ensemble import VARIANT_COLUMNS, run_ensemble, variant_params
from .errors import DatasetError
from .io import write_json_atomic
from .model import RECOMMENDED_SEGMENT_LINKS
from .params import load_params
from .rig import load_rig
from .simulate import cached_model, choose_time_step

RUN_DEFAULTS = {"speed_m_s": 0.22, "load_kg": 50.0, "rail": None, "teeth": None, "duration_s": 30.0,
                "run_in_s": 10.0, "segment_links": RECOMMENDED_SEGMENT_LINKS, "float64": False,
                "chunk_variants": 256}


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A parsed sweep config: where the rig and parameters come from, the base run, the variants."""

    path: Path
    dataset: Path | None
    params: Path | None
    run: dict
    variants: pd.DataFrame
    digest: str


def _axis(name: str, spec, file: Path, table: str) -> np.ndarray:
    where = f"[{table}] {name}"
    if name not in VARIANT_COLUMNS:
        raise DatasetError(file, where, f"unknown parameter; expected one of {sorted(VARIANT_COLUMNS)}")
    if isinstance(spec, list):
        if not spec:
            raise DatasetError(file, where, "empty list")
        return np.asarray(spec, dtype=object if name == "rail" else float)
    if isinstance(spec, dict) and {"start", "stop", "num"} <= spec.keys():
        return np.linspace(float(spec["start"]), float(spec["stop"]), int(spec["num"]))
    raise DatasetError(file, where, "expected a list or {start, stop, num}")


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Parse and validate a sweep config; the digest identifies what it computes."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        doc = tomllib.loads(text)
    except FileNotFoundError:
        raise DatasetError(path, None, "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(path, None, f"not valid TOML: {exc}") from None
    unknown = set(doc) - {"rig", "run", "grid", "list", "random"}
    if unknown:
        raise DatasetError(path, None, f"unknown table(s) {sorted(unknown)}; expected rig, run, grid, list, random")
    rig = doc.get("rig", {})
    base = path.parent
    dataset = (base / rig["dataset"]).resolve() if "dataset" in rig else None
    params = (base / rig["params"]).resolve() if "params" in rig else None
    run = dict(RUN_DEFAULTS)
    for k, v in doc.get("run", {}).items():
        if k not in RUN_DEFAULTS:
            raise DatasetError(path, f"[run] {k}", f"unknown key; expected one of {sorted(RUN_DEFAULTS)}")
        run[k] = v
    grid = doc.get("grid", {})
    axes = {k: _axis(k, v, path, "grid") for k, v in grid.items()}
    table = pd.DataFrame(list(itertools.product(*axes.values())),
                         columns=list(axes)) if axes else pd.DataFrame(index=[0])
    lists = {k: _axis(k, v, path, "list") for k, v in doc.get("list", {}).items()}
    if lists:
        lengths = {len(v) for v in lists.values()}
        if len(lengths) > 1:
            raise DatasetError(path, "[list]", f"lists have different lengths {sorted(lengths)}")
        table = table.merge(pd.DataFrame(lists), how="cross")
    rnd = dict(doc.get("random", {}))
    if rnd:
        seed, n = int(rnd.pop("seed", 0)), int(rnd.pop("samples", 0))
        if n < 1:
            raise DatasetError(path, "[random] samples", "expected a positive number of samples")
        rng = np.random.default_rng(seed)
        cols = {}
        for k, spec in rnd.items():
            if k not in VARIANT_COLUMNS or not isinstance(spec, dict) or not {"low", "high"} <= spec.keys():
                raise DatasetError(path, f"[random] {k}", "expected a parameter name = { low, high }")
            cols[k] = rng.uniform(float(spec["low"]), float(spec["high"]), n)
        table = table.merge(pd.DataFrame(cols), how="cross")
    table = table.drop(columns=[c for c in table.columns if c not in VARIANT_COLUMNS]).reset_index(drop=True)
    digest = hashlib.sha256(json.dumps({"doc": doc, "dataset": str(dataset), "params": str(params)},
                                       sort_keys=True, default=str).encode()).hexdigest()[:16]
    return SweepConfig(path, dataset, params, run, table, digest)


def _chunk_files(out: Path, i: int) -> tuple[Path, Path]:
    return out / "chunks" / f"chunk_{i:05d}.parquet", out / "chunks" / f"chunk_{i:05d}_spectra.npz"


def run_sweep(config: str | Path | SweepConfig, out: str | Path, *, progress: bool = True) -> pd.DataFrame:
    """Run (or resume) a sweep; returns all metrics once every chunk is done."""
    cfg = config if isinstance(config, SweepConfig) else load_sweep_config(config)
    out = Path(out)
    manifest_path = out / "manifest.json"
    n = len(cfg.variants)
    size = int(cfg.run["chunk_variants"])
    chunks = -(-n // size)
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("config_digest") != cfg.digest:
            raise RuntimeError(
                f"{out} holds a sweep of a different config ({manifest.get('config')}, digest "
                f"{manifest.get('config_digest')}); use another --out folder or remove it")
    else:
        manifest = {"config": str(cfg.path), "config_digest": cfg.digest, "variants": n,
                    "chunk_variants": size, "chunks": chunks, "done": []}
        (out / "chunks").mkdir(parents=True, exist_ok=True)
        write_json_atomic(manifest, manifest_path)
    done = set(manifest["done"])
    todo = [i for i in range(chunks) if i not in done or not all(f.exists() for f in _chunk_files(out, i))]
    rig = load_rig(cfg.dataset)
    pset = load_params(cfg.params)
    run = cfg.run
    base = {"speed_m_s": run["speed_m_s"], "load_kg": run["load_kg"], "rail": run["rail"] or next(iter(pset.friction)),
            "teeth": run["teeth"] if run["teeth"] is not None else rig.teeth}
    model = cached_model(rig, int(run["segment_links"]))
    # one step for all variants, so a variant's result does not depend on its chunk
    dt_s = choose_time_step(model, variant_params(pset, base, cfg.variants))[0]
    for i in tqdm(todo, desc="sweep chunks", unit="chunk", disable=not progress):
        rows = cfg.variants.iloc[i * size:(i + 1) * size].reset_index(drop=True)
        p = variant_params(pset, base, rows)
        res = run_ensemble(model, p, float(run["duration_s"]), run_in_s=float(run["run_in_s"]),
                           float64=bool(run["float64"]), progress=False, dt_s=dt_s)
        metrics = pd.concat([pd.DataFrame({"variant": np.arange(i * size, i * size + len(rows))}), rows, res.metrics],
                            axis=1)
        parquet, npz = _chunk_files(out, i)
        tmp = parquet.with_suffix(".tmp")
        metrics.to_parquet(tmp, index=False)
        tmp.replace(parquet)
        tmp = npz.with_name(npz.stem + ".tmp.npz")
        np.savez(tmp, frequency_Hz=res.frequency_Hz, psd=res.psd, variant=metrics["variant"].to_numpy())
        tmp.replace(npz)
        manifest["done"] = sorted(set(manifest["done"]) | {i})
        manifest["dt_s"] = res.dt_s
        write_json_atomic(manifest, manifest_path)
    frames = [pd.read_parquet(_chunk_files(out, i)[0]) for i in range(chunks)]
    metrics = pd.concat(frames, ignore_index=True)
    tmp = out / "metrics.tmp.parquet"
    metrics.to_parquet(tmp, index=False)
    tmp.replace(out / "metrics.parquet")
    spectra = [np.load(_chunk_files(out, i)[1]) for i in range(chunks)]
    tmp = out / "spectra.tmp.npz"
    np.savez(tmp, frequency_Hz=spectra[0]["frequency_Hz"], psd=np.concatenate([s["psd"] for s in spectra]),
             variant=np.concatenate([s["variant"] for s in spectra]))
    tmp.replace(out / "spectra.npz")
    return metrics


def register(sub) -> None:
    """Add the ``sweep`` subcommand."""
    p = sub.add_parser("sweep", help="run a resumable parameter sweep", description=__doc__,
                       formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("config", type=Path, help="sweep config (TOML, format above)")
    p.add_argument("--out", type=Path, required=True, help="output folder (resumes what is there)")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    try:
        metrics = run_sweep(args.config, args.out)
    except RuntimeError as exc:
        print(f"jaxchain sweep: error: {exc}")
        return 2
    print(f"{len(metrics)} variants in {args.out / 'metrics.parquet'}; spectra in {args.out / 'spectra.npz'}")
    return 0

"""Fault injection: seeded SIGKILLs of the resumable commands, through their command lines only.

    python benchmarks/fault_injection.py [--kills 20] [--seed 1] [--commands sweep fit-hysteresis ...]
                                         [--work DIR] [--json FILE]

For each command, on a small case built from rig-example (or the built-in rig for the sweep):

1. one uninterrupted ``jaxchain COMMAND ...`` into ``ref/``, timed;
2. the same command into ``killed/``, killed with SIGKILL at a seeded random point (while starting or in the
   first unit of work, or a random delay after one or two more progress files were saved), started again,
   and so on; then once to the end;
3. checks: every result file (the top-level files of the output folder) is bit-identical to ``ref/``'s (but
   for the wall-clock times fit-friction and close-loop report, :data:`WALL_TIMES`); and
   nothing saved was computed again: a progress file (anything in a subfolder or hidden) that was seen after a
   kill is still there later with the same bytes and modification time, or, for a JSON state, with every
   value it held (a resume state only grows) — until the command has written its results and may remove
   its state.

The commands run as ``python -m jaxchain.cli`` subprocesses with a shared persistent compilation cache
(``JAX_COMPILATION_CACHE_DIR``), so that a restart costs the import, not the compilation again.  Prints one
line per kill and a summary; exits 1 if a check fails.  ``tests/test_fault_injection.py`` (slow) runs a short
version.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

EXAMPLE = next((d / "shared" / "data" / "rig-example" for d in Path(__file__).resolve().parents
                if (d / "shared" / "data" / "rig-example").is_dir()), Path("shared/data/rig-example"))
"""The dataset the small cases are cut from: shared/data/rig-example beside the checkout (or above it)."""
COMMANDS = ("sweep", "fit-hysteresis", "fit-friction", "close-loop")
SWEEP = """
[run]
duration_s = 4.0
run_in_s = 1.0
segment_links = 20
chunk_variants = 4
[grid]
speed_m_s = { start = 0.06, stop = 0.3, num = 12 }
teeth = [8, 16]
"""


def small_dataset(source: Path, root: Path, seconds: float = 8.0) -> Path:
    """rig-example cut down: rail A's runs at 10 kg and 0.15 m/s and up, records cut to ``seconds``, two tensile
    tests (the hysteresis.csv rows of r0.5_f200 and r5_f500)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "runs").mkdir(exist_ok=True)
    shutil.copy(source / "dataset.toml", root / "dataset.toml")
    runs = pd.read_csv(source / "runs.csv")
    runs = runs[(runs.rail == "A") & (runs.load_kg == 10) & (runs.speed_m_s >= 0.15) & (runs.teeth == 12)]
    runs.to_csv(root / "runs.csv", index=False)
    for run_id in runs.run_id:
        rec = pd.read_csv(source / "runs" / f"{run_id}.csv")
        rec[rec.time_s < seconds].to_csv(root / "runs" / f"{run_id}.csv", index=False, float_format="%.9g")
    fric = pd.read_csv(source / "friction.csv")
    fric[fric.rail == "A"].to_csv(root / "friction.csv", index=False)
    hyst = pd.read_csv(source / "hysteresis.csv")
    hyst[hyst.test_id.isin(["r0.5_f200", "r5_f500"])].to_csv(root / "hysteresis.csv", index=False,
                                                             float_format="%.9g")
    return root


def case(command: str, work: Path) -> list[str]:
    """The arguments (after ``jaxchain``, before ``--out``) of a small case of ``command``."""
    if command == "sweep":
        (work / "sweep.toml").write_text(SWEEP)
        return ["sweep", str(work / "sweep.toml")]
    ds = work / "dataset"
    if not ds.exists():
        small_dataset(EXAMPLE, ds)
    if command == "fit-hysteresis":
        return ["fit-hysteresis", str(ds), "--starts", "8", "--batch-starts", "2"]
    if command == "fit-friction":
        return ["fit-friction", str(ds), "--segment-links", "90", "--rails", "A", "--starts", "2",
                "--iterations", "1", "--run-in", "2", "--fit-speed-from", "0.1",
                "--fine-segment-links", "45", "--fine-iterations", "1", "--no-compare"]  # a short ladder
    return ["close-loop", str(ds), "--segment-links", "90", "--run-in", "2", "--friction-iterations", "1",
            "--effect-iterations", "1", "--max-effects", "1"]


def _run(argv: list[str], out: Path, env: dict, kill: tuple[int, float] | None = None) -> tuple[int, float]:
    """``jaxchain ARGV --out OUT``; with ``kill = (files, delay)``, SIGKILLed ``delay`` seconds after ``files``
    more progress files than it started with appeared (or than it had: a process that ends first is not killed).
    Returns (status, seconds)."""
    start = time.monotonic()
    have = len(snapshot(out))
    proc = subprocess.Popen([sys.executable, "-m", "jaxchain.cli", *argv, "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        if kill is not None:
            files, delay = kill
            while proc.poll() is None and len(snapshot(out)) < have + files:
                time.sleep(0.05)
            try:
                proc.wait(delay)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=1800)
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode not in (0, -signal.SIGKILL):
        raise RuntimeError(f"jaxchain {' '.join(argv)} ended with {proc.returncode}:\n{err[-2000:]}")
    return proc.returncode, time.monotonic() - start


def _is_result(out: Path, f: Path) -> bool:
    return f.parent == out and not f.name.startswith(".")


def snapshot(out: Path) -> dict[Path, object]:
    """Progress files → (mtime, sha256), or a JSON state's parsed content."""
    snap: dict[Path, object] = {}
    for f in sorted(p for p in out.rglob("*") if p.is_file()) if out.exists() else []:
        if _is_result(out, f) or ".tmp" in f.name:
            continue
        try:  # a command may remove its state while this looks
            snap[f] = (json.loads(f.read_text(encoding="utf-8")) if f.suffix == ".json" else
                       (f.stat().st_mtime_ns, hashlib.sha256(f.read_bytes()).hexdigest()))
        except (OSError, ValueError):
            continue
    return snap


def kept(old, new) -> bool:
    """Whether ``new`` still holds everything ``old`` held (dicts: every key's value kept; lists: a prefix)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return all(k in new and kept(v, new[k]) for k, v in old.items())
    if isinstance(old, list) and isinstance(new, list):
        return len(new) >= len(old) and all(kept(a, b) for a, b in zip(old, new))
    return old == new


def lost_or_recomputed(before: dict[Path, object], after: dict[Path, object]) -> list[str]:
    out = []
    for f, v in before.items():
        if f not in after:
            out.append(f"{f}: lost")
        elif not kept(v, after[f]):
            detail = "" if not isinstance(v, dict) else f" ({_first_change(v, after[f])})"
            out.append(f"{f}: computed again{detail}")
    return out


def _first_change(old, new, where: str = "") -> str:
    """Where a JSON state first differs from what it held."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k, v in old.items():
            if k not in new or not kept(v, new[k]):
                return _first_change(v, new.get(k), f"{where}.{k}") if k in new else f"{where}.{k} removed"
    return f"{where}: {json.dumps(old)[:60]} → {json.dumps(new)[:60]}"


WALL_TIMES = {"seconds", "timings_s"}
"""JSON keys of the results that report wall-clock time (fit-friction, close-loop): the one thing that differs."""


def _without_wall_times(f: Path) -> bytes:
    raw = f.read_bytes()
    if f.suffix == ".json":
        doc = json.loads(raw)
        if isinstance(doc, dict):
            raw = json.dumps({k: v for k, v in doc.items() if k not in WALL_TIMES}, sort_keys=True).encode()
    elif f.suffix == ".md":
        raw = b"\n".join(line for line in raw.split(b"\n") if not line.startswith(b"Time per phase"))
    return raw


def results(out: Path) -> dict[str, str]:
    """SHA-256 of each result file (top level of the output folder), wall-clock times left out."""
    return {f.name: hashlib.sha256(_without_wall_times(f)).hexdigest() for f in sorted(out.iterdir())
            if f.is_file() and _is_result(out, f)} if out.exists() else {}


def inject(command: str, work: Path, kills: int, rng: np.random.Generator, env: dict, log=print) -> dict:
    """Run one command's case uninterrupted, then killed ``kills`` times and resumed; returns the record."""
    argv = case(command, work)
    ref, out = work / f"{command}-ref", work / f"{command}-killed"
    for d in (ref, out):
        shutil.rmtree(d, ignore_errors=True)
    _, full_s = _run(argv, ref, env)
    reference = results(ref)
    log(f"  {command}: {full_s:.1f} s uninterrupted")
    problems: list[str] = []
    seen: dict[Path, object] = {}
    killed = 0
    for k in range(3 * kills):  # until ``kills`` processes were really killed (some end before their kill)
        if killed == kills:
            break
        # a seeded point: while starting or in the first unit (no new file yet), or after one or two more
        # units were saved, a random part of the way into the next
        files = int(rng.integers(0, 3))
        delay = float(rng.uniform(0.1, 0.9)) * full_s if files == 0 else float(rng.uniform(0.0, 0.25)) * full_s
        status, _ = _run(argv, out, env, (files, delay))
        now = snapshot(out)
        if status == 0 or results(out) == reference:  # the results were written: its state may be gone
            seen = {}
        else:
            problems += lost_or_recomputed(seen, now)
            seen = {**seen, **now}
        killed += status == -signal.SIGKILL
        log(f"  {command}: try {k + 1}, {delay:.1f} s after {files} more progress file(s): "
            f"{'killed' if status else 'had finished'}, {len(now)} progress file(s) saved")
        if status == 0:  # finished before the kill: start over so that the next kill has work to interrupt
            shutil.rmtree(out)
    _run(argv, out, env)
    same = results(out) == reference
    if not same:
        problems.append(f"results differ: {sorted(set(results(out).items()) ^ set(reference.items()))}")
    return {"command": command, "uninterrupted_s": round(full_s, 1), "kills": killed, "results": sorted(reference),
            "identical": same, "problems": problems}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="SIGKILLs in all, shared among the commands")
    ap.add_argument("--seed", type=int, default=20261215)
    ap.add_argument("--commands", nargs="*", choices=COMMANDS, default=list(COMMANDS))
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one, removed)")
    ap.add_argument("--json", type=Path, default=None, help="write the records here")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="jaxchain-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg", JAX_COMPILATION_CACHE_DIR=str(work / "jax-cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    rng = np.random.default_rng(args.seed)
    share = [args.kills // len(args.commands) + (i < args.kills % len(args.commands))
             for i in range(len(args.commands))]
    records = []
    try:
        for command, kills in zip(args.commands, share):
            print(f"{command}: {kills} kills", flush=True)
            records.append(inject(command, work, kills, rng, env, log=lambda s: print(s, flush=True)))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    total = sum(r["kills"] for r in records)
    ok = all(r["identical"] and not r["problems"] for r in records)
    for r in records:
        print(f"{r['command']}: {r['kills']} kills, results {'bit-identical' if r['identical'] else 'DIFFERENT'} "
              f"({', '.join(r['results'])}), {len(r['problems'])} problem(s){': ' if r['problems'] else ''}"
              f"{'; '.join(r['problems'][:3])}")
    print(f"{total} SIGKILLs in all; {'every check passed' if ok else 'FAILED'}")
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "kills": total, "ok": ok, "records": records}, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""``jaxchain bench``: link-steps per second of the JAX stepper beside two references.

One run measures, side by side and on the same parameters, for B variants of an
N-link chain (N = 540: the full model, N = 54: ten links per segment):

- **jax** — :func:`jaxchain.engine.chunked_advance` (64-variant chunks under
  ``lax.map``, sharded over the CPU devices); for B = 1 also
  :func:`jaxchain.stepper.advance` with ``StepperConfig(link_axis=1)`` on one
  device, and the faster of the two is reported (the row says which);
- **numba** — the compiled kernel of :mod:`jaxchain.reference.numba_stepper`
  (variants innermost, blocks over both cores, rational tanh);
- **numpy** — the vectorised reference of :mod:`jaxchain.reference.numpy_stepper`.

A link-step is one link advanced by one time step; throughput is
B·N·steps / wall time.  Each figure is the median of several repeats of at
least ``min_time_s`` each; compilation is timed apart (JAX: ``lower().compile()``;
Numba: the first call, which loads a cached kernel when there is one).  The
variants differ in speed (0.10–0.30 m/s) and load (0–60 kg) on rail A.

The JAX side wants one CPU device per core: the ``bench`` command sets
``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>`` (and, on AVX-512,
``--xla_cpu_prefer_vector_width=512``) before JAX starts its CPU backend,
unless XLA_FLAGS already names a device count.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .devices import ensure_host_devices  # the set-up lives in jaxchain.devices

if TYPE_CHECKING:
    from .model import ChainModel

FULL_CASES = tuple((B, N) for N in (54, 540) for B in (1, 64, 1024, 4096))
QUICK_CASES = ((1, 54), (1024, 54), (1024, 540))
SPEEDS_M_S = (0.10, 0.30)
LOADS_KG = (0.0, 60.0)


@dataclasses.dataclass
class Row:
    B: int
    N: int
    dtype: str
    jax_link_steps_per_s: float
    numba_link_steps_per_s: float | None
    numpy_link_steps_per_s: float | None
    compile_s: float | None
    numba_compile_s: float | None
    jax_variant: str
    jax_variants: dict
    jax_repeats: list[float]
    numba_repeats: list[float]
    numpy_repeats: list[float]
    dt_s: float
    steps_per_sample: int
    numba_variant: str | None = None

    @property
    def jax_over_numba(self) -> float | None:
        return self.jax_link_steps_per_s / self.numba_link_steps_per_s if self.numba_link_steps_per_s else None

    @property
    def jax_over_numpy(self) -> float | None:
        return self.jax_link_steps_per_s / self.numpy_link_steps_per_s if self.numpy_link_steps_per_s else None

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["jax_over_numba"] = self.jax_over_numba
        d["jax_over_numpy"] = self.jax_over_numpy
        return d


def variant_params(batch: int):
    """B variants on rail A: speed and load spread over SPEEDS_M_S and LOADS_KG (12-tooth drive)."""
    from .params import RunConditions, load_params

    base = load_params().for_run(0.22, 50.0, "A", 12)
    if batch == 1:
        return base
    run = RunConditions(np.linspace(*SPEEDS_M_S, batch), np.linspace(*LOADS_KG, batch), np.full(batch, 12.0))
    return dataclasses.replace(base, run=run)


class Runner:
    """One implementation prepared for one case: ``measure()`` runs ``count`` units and returns
    link-steps per second; ``count`` is sized by :meth:`calibrate` to last about min_time_s."""

    def __init__(self, name: str, run_units, work_per_unit: float, compile_s: float | None, label: str,
                 first_units: int = 1):
        self.name, self.run_units, self.work, self.compile_s, self.label = name, run_units, work_per_unit, \
            compile_s, label
        self.first_units = first_units
        self.count = first_units

    def calibrate(self, min_time_s: float) -> None:
        self.run_units(self.first_units)                      # warm-up
        t = self.run_units(self.first_units)
        self.count = max(1, int(np.ceil(min_time_s * self.first_units / max(t, 1e-9))))

    def measure(self, min_time_s: float) -> float:
        t = self.run_units(self.count)
        if t < 0.8 * min_time_s:  # calibrated in a fast moment or still warming up: measure longer
            self.count = max(self.count + 1, int(np.ceil(self.count * min_time_s / max(t, 1e-9))))
            t = self.run_units(self.count)
        return self.count * self.work / t


def _timed(fn):
    def run(k):
        t0 = time.perf_counter()
        fn(k)
        return time.perf_counter() - t0
    return run


def _jax_runners(model, p, h, M, B, dtype_name) -> list[Runner]:
    """The JAX stepper: chunked_advance, and for B = 1 also advance with link_axis=1."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    from .engine import chunk_layout, chunked_advance, initial_chunks, platform_chunk, to_chunks, variant_mesh
    from .sensor import logger_filter
    from .simulate import broadcast_params
    from .stepper import StepperConfig, advance, initial_state, relaxation_is_small, time_step

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    n = model.segments
    sections = logger_filter(model.rig.sample_rate_hz, h).shape[0]
    blocks = int(np.clip(round(3e7 / (B * n * M)), 1, 20000))   # samples per call: ~0.1 s of work
    runners = []

    def runner(fn, args, label):
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        state = {"args": args}

        def call(k):
            ts, p_, s_, k0 = state["args"]
            for _ in range(k):
                s_, _out = compiled(ts, p_, s_, k0)
                k0 = k0 + blocks
            jax.block_until_ready(s_)
            state["args"] = (ts, p_, s_, k0)

        return Runner("jax", _timed(call), B * n * M * blocks, compile_s, label)

    k0 = jnp.asarray(0, jnp.int32)
    mesh = variant_mesh()
    ndev = len(mesh.devices.ravel())
    chunk, chunks = chunk_layout(B, platform_chunk(B, ndev), ndev)
    ts = time_step(model.rig.sample_rate_hz, h, M, relaxation_is_small(p, h), dtype)  # as simulate runs it
    cfg = StepperConfig(link_axis=0)
    sharding = NamedSharding(mesh, PartitionSpec("variants"))
    pc = jax.device_put(to_chunks(p, chunk, chunks, dtype), sharding)
    sc = jax.device_put(initial_chunks(model, chunk, chunks, sections, dtype), sharding)
    runners.append(runner(chunked_advance(model, cfg, blocks, mesh), (ts, pc, sc, k0),
                          f"chunked_advance ({chunks}x{chunk} on {ndev} devices)"))
    if B == 1:
        fn1 = jax.jit(lambda ts_, p_, s_, k: advance(model, StepperConfig(link_axis=1), ts_, p_, s_, k, blocks))
        runners.append(runner(fn1, (ts, broadcast_params(p, 1, dtype, 1), initial_state(model, 1, sections, dtype, 1),
                                    k0), "advance (link_axis=1, one device)"))
    return runners


def _numba_runner(model, p, h, M, B, dtype, tanh="rational") -> Runner:
    from .reference.numba_stepper import NumbaStepper

    nb = NumbaStepper(model, p, h, M, dtype, batch=B, tanh=tanh)
    compile_s = nb.compile()
    st = nb.initial_state()
    label = f"{nb.layout} innermost, {nb.blocks} blocks of {nb.C}, tanh {tanh}"
    return Runner("numba", _timed(lambda k: nb.advance(st, k)), B * model.segments * M, compile_s, label)


def _numpy_runner(model, p, h, M, B, dtype) -> Runner:
    from .reference.numpy_stepper import NumpyStepper

    ns = NumpyStepper(model, p, h, M, dtype, batch=B)
    state = {"st": ns.initial_state()}

    def run(k):
        state["st"] = ns.run_steps(state["st"], k)

    return Runner("numpy", _timed(run), B * model.segments, None, "vectorised NumPy", first_units=2)


def machine_info() -> dict:
    import jax
    import jaxlib

    info = {
        "jax_version": jax.__version__,
        "jaxlib_version": getattr(jaxlib, "__version__", "?"),
        "numpy_version": np.__version__,
        "python": platform.python_version(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "jax_devices": [str(d) for d in jax.devices()],
    }
    try:
        import numba

        info["numba_version"] = numba.__version__
        info["numba_threads"] = numba.get_num_threads()
        try:
            info["numba_threading_layer"] = numba.threading_layer()
        except ValueError:  # no parallel region has run yet
            info["numba_threading_layer"] = getattr(numba.config, "THREADING_LAYER", None)
    except ImportError:
        info["numba_version"] = None
    return info


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                flags = Path("/proc/cpuinfo").read_text()
                simd = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "sse"
                return f"{line.split(':', 1)[1].strip()} ({simd})"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_benchmark(cases=FULL_CASES, float64: bool = False, repeats: int = 3, min_time_s: float = 0.5,
                  numpy: bool = True, numba: bool = True, numpy_max_link_variants: int | None = None,
                  numba_tanh: str = "rational", log=print) -> list[Row]:
    """Measure the JAX stepper and the references for each (B, N) case.

    Args:
        cases: (B, N) pairs, N = 540 (full model) or 54 (10 links per segment).
        float64: run in double precision (else float32).
        repeats, min_time_s: median of this many measurements of at least this long.
        numpy, numba: measure those references (numba is skipped when not installed).
        numpy_max_link_variants: skip NumPy where B·N exceeds this (None: never skip).
        numba_tanh: the kernel's tanh, 'rational' (float32 accuracy, as XLA's float32 tanh)
            or 'exp' (float64 accuracy, as XLA's float64 tanh).
        log: progress printer (None: silent).

    Returns:
        one :class:`Row` per case.
    """
    import jax

    from .model import build_model
    from .rig import load_rig
    from .simulate import choose_time_step

    log = log or (lambda *a, **k: None)
    dtype_name = "float64" if float64 else "float32"
    dtype = np.float64 if float64 else np.float32
    if numba:
        try:
            import numba as _nb  # noqa: F401
        except ImportError:
            log("numba is not installed (pip install jaxchain[bench]): its column stays empty")
            numba = False
    rig = load_rig()
    models: dict[int, ChainModel] = {}
    rows = []
    with jax.enable_x64(float64):
        for B, N in cases:
            K = rig.links // N
            if K * N != rig.links:
                raise ValueError(f"N = {N} does not divide the rig's {rig.links} links")
            model = models.setdefault(K, build_model(rig, K))
            p = variant_params(B)
            h, M, _ = choose_time_step(model, p)
            log(f"B = {B}, N = {N}, {dtype_name}, dt = {h:.3g} s, {M} steps per sample")
            runners = _jax_runners(model, p, h, M, B, dtype_name)
            if numba:
                runners.append(_numba_runner(model, p, h, M, B, dtype, numba_tanh))
            if numpy and (numpy_max_link_variants is None or B * N <= numpy_max_link_variants):
                runners.append(_numpy_runner(model, p, h, M, B, dtype))
            for r in runners:
                r.calibrate(min_time_s)
            rates: dict[int, list[float]] = {id(r): [] for r in runners}
            for _ in range(repeats):   # interleaved, so that a change of load hits all alike
                for r in runners:
                    rates[id(r)].append(r.measure(min_time_s))
            med = statistics.median
            for r in runners:
                extra = f" (compile {r.compile_s:.1f} s)" if r.compile_s is not None else ""
                log(f"    {r.name} {r.label}: {med(rates[id(r)]):.3g} link-steps/s{extra}")
            jax_runs = [r for r in runners if r.name == "jax"]
            best = max(jax_runs, key=lambda r: med(rates[id(r)]))
            nb_run = next((r for r in runners if r.name == "numba"), None)
            np_run = next((r for r in runners if r.name == "numpy"), None)
            rows.append(Row(
                B, N, dtype_name, med(rates[id(best)]),
                med(rates[id(nb_run)]) if nb_run else None, med(rates[id(np_run)]) if np_run else None,
                best.compile_s, nb_run.compile_s if nb_run else None, best.label,
                {r.label: med(rates[id(r)]) for r in jax_runs}, rates[id(best)],
                rates[id(nb_run)] if nb_run else [], rates[id(np_run)] if np_run else [], h, M,
                nb_run.label if nb_run else None))
    return rows


def format_table(rows: list[Row]) -> str:
    def g(x, fmt="{:.3g}"):
        return "—" if x is None else fmt.format(x)

    head = ("|  B  |  N  | dtype | jax link-steps/s | numba | numpy | jax/numba | jax/numpy "
            "| compile jax s | compile numba s | jax variant |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r.B} | {r.N} | {r.dtype} | {g(r.jax_link_steps_per_s)} | {g(r.numba_link_steps_per_s)} "
                     f"| {g(r.numpy_link_steps_per_s)} | {g(r.jax_over_numba, '{:.2f}')} "
                     f"| {g(r.jax_over_numpy, '{:.1f}')} | {g(r.compile_s, '{:.1f}')} "
                     f"| {g(r.numba_compile_s, '{:.1f}')} | {r.jax_variant} |")
    return "\n".join(lines)


def register(subparsers) -> None:
    """Add the ``bench`` subcommand."""
    p = subparsers.add_parser(
        "bench", help="link-steps per second of the JAX stepper beside NumPy and Numba references",
        description="Link-steps per second of the JAX stepper for B variants of an N-link chain, measured "
                    "side by side with a vectorised NumPy and a compiled Numba reference of the same model "
                    "(medians of repeats; compile times apart). Before JAX starts it sets XLA_FLAGS="
                    f"--xla_force_host_platform_device_count=<cores> (one JAX CPU device per core: {os.cpu_count()} "
                    "here; on AVX-512 also --xla_cpu_prefer_vector_width=512) "
                    "unless XLA_FLAGS already names a device count. Run it on an idle machine.")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the results as JSON")
    p.add_argument("--quick", action="store_true",
                   help=f"a subset {list(QUICK_CASES)} with shorter measurements (under two minutes)")
    p.add_argument("--float64", action="store_true", help="benchmark in double precision (default float32)")
    p.add_argument("--repeats", type=int, default=None, help="measurements per figure (default 5; quick: 3)")
    p.add_argument("--min-time", type=float, default=None, help="seconds per measurement (default 0.5; quick: 0.25)")
    p.add_argument("--no-numpy", action="store_true", help="skip the NumPy reference")
    p.add_argument("--no-numba", action="store_true", help="skip the Numba reference (e.g. on a GPU machine)")
    p.add_argument("--numba-tanh", choices=("rational", "exp"), default="rational",
                   help="the Numba kernel's tanh: rational (float32 accuracy, default) or exp (float64 accuracy)")
    p.add_argument("--cases", default=None, metavar="BxN,...",
                   help="run these cases instead, e.g. 1024x540,4096x540")
    p.set_defaults(func=_bench)


def parse_cases(text: str) -> tuple[tuple[int, int], ...]:
    """'1024x540,1x54' → ((1024, 540), (1, 54))."""
    out = []
    for item in text.split(","):
        b, _, n = item.strip().lower().partition("x")
        out.append((int(b), int(n)))
    return tuple(out)


def _bench(args) -> int:
    ensure_host_devices()
    # idle OpenMP workers of the Numba kernel sleep instead of spinning into the JAX timings
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    quick = bool(args.quick)
    cases = parse_cases(args.cases) if args.cases else QUICK_CASES if quick else FULL_CASES
    repeats = args.repeats or (3 if quick else 5)
    min_time = args.min_time or (0.25 if quick else 0.5)
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    rows = run_benchmark(cases, float64=args.float64, repeats=repeats, min_time_s=min_time,
                         numpy=not args.no_numpy, numba=not args.no_numba, numba_tanh=args.numba_tanh,
                         log=lambda *a: print(*a, file=sys.stderr, flush=True))
    info = machine_info()
    info["load_avg_start"] = load_start
    info["load_avg_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    info["wall_s"] = time.perf_counter() - t0
    print(format_table(rows))
    print(f"\njax {info['jax_version']} (jaxlib {info['jaxlib_version']}), numba {info.get('numba_version')}, "
          f"{info['cpu']}, {len(info['jax_devices'])} JAX devices, load average {load_start} → "
          f"{info['load_avg_end']}")
    if args.json:
        import jax

        doc = {"device": f"{jax.devices()[0].device_kind} ({info['cpu']})", **info,
               "dtype": "float64" if args.float64 else "float32", "repeats": repeats, "min_time_s": min_time,
               "numba_tanh": args.numba_tanh,
               "rows": [r.as_dict() for r in rows]}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":  # python -m jaxchain.bench
    import argparse

    parser = argparse.ArgumentParser(prog="python -m jaxchain.bench")
    register(parser.add_subparsers(dest="command", required=True))
    sys.exit(_bench(parser.parse_args(["bench", *sys.argv[1:]])))

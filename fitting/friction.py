"""Fit each rail's friction characteristic μ(v, w) = μ0 + G·v + H·w to measured acceleration spectra.

Two regimes (MODEL.md 8a):

* **Positive gradient (steady sliding)**: the record is deterministic, so the
  weighted dB spectral residuals (:mod:`fitting.spectra`) of all runs of the
  rail are minimised by Levenberg–Marquardt (Gauss–Newton with a trust
  factor) with a Jacobian by central differences over a tenth of each
  parameter's scale (:data:`JACOBIAN_STEP` says why not ``jax.jacfwd``), from
  the best of several starts evaluated in one vmapped run.
* **Negative gradient (stick–slip)**: the record is chaotic and a gradient
  through it is meaningless. The fit compares statistics that are stable
  between realisations — band levels and the RMS, in dB, per run — and
  searches (μ0, G) derivative-free on a grid evaluated as one ensemble, refined
  twice around the best cell.

The starting point is the least-squares plane through friction.csv; an
optional prior pulls towards it with weight ``prior_weight`` (in units of the
residual's dB², per unit of (Δμ0/0.02)² + (ΔG/0.1)² + (ΔH/10⁻⁴)²), but the runs
decide: friction.csv was measured before the runs and may have drifted.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from jaxchain.convergence import STAT_BANDS
from jaxchain.effects import EFFECT_SCALE
from jaxchain.engine import (
    DEFAULT_CHUNK,
    chunk_layout,
    chunked_advance,
    initial_chunks,
    platform_chunk,
    sharded_records,
    to_chunks,
    variant_mesh,
)
from jaxchain.errors import DatasetError
from jaxchain.model import GRAVITY_M_S2, ChainModel
from jaxchain.params import (
    DriveParams,
    EffectParams,
    FrictionParams,
    ModelParams,
    RunConditions,
    ZenerParams,
    field_floats,
)
from jaxchain.resume import Fingerprint, ResumeState
from jaxchain.rig import Dataset, Run
from jaxchain.simulate import choose_time_step
from jaxchain.stepper import StepperConfig, relaxation_is_small, time_step

from ._lm import SPECTRAL, central_differences, gauss_newton_covariance, lm_host, secants
from .spectra import SEGMENT_S, bin_weights, noise_floor_psd, spectral_residuals, welch_psd

MATERIAL_SCALE = {"p1_N_per_m": 1e4, "p2_N_per_m": 1e4, "p3_Ns_per_m": 1e4, "p4_per_m": 10.0, "p5_s_per_m": 10.0}
"""About 1 % of each Zener_M parameter of a plastic chain (SI): their scale where a spectral simulation
varies them (:func:`fitting.material_coupling.material_conditioning`)."""

PARAMETER_SCALE = {"mu0": 0.02, "G_s_per_m": 0.1, "H_m_per_N": 1e-4} | EFFECT_SCALE | MATERIAL_SCALE
"""Natural scale of every parameter a spectral simulation may vary (SI)."""



@dataclasses.dataclass(frozen=True)
class RailRuns:
    """The measured runs of one rail, prepared for the loss.

    Attributes:
        runs: the runs, (B,).
        frequency_Hz: (F,); psd: measured PSD after run-in, (B, F); noise: floor per run, (B,);
        weights: bin weights (B, F); duration_s: record length simulated; run_in_s.
        accel_m_s2: the measured acceleration from t = 0 (samples, B), where kept (a line's frequency
            is read off it to a fraction of the Welch bins: :mod:`fitting.line_tuning`).
    """

    rail: str
    runs: tuple[Run, ...]
    frequency_Hz: np.ndarray
    psd: np.ndarray
    noise: np.ndarray
    weights: np.ndarray
    duration_s: float
    run_in_s: float
    accel_m_s2: np.ndarray | None = None

    @property
    def db(self) -> np.ndarray:
        return 10 * np.log10(self.psd + self.noise[:, None])

    def subset(self, keep: np.ndarray) -> RailRuns:
        """The runs where ``keep`` (B,) is true."""
        keep = np.asarray(keep, bool)
        return dataclasses.replace(self, runs=tuple(r for r, k in zip(self.runs, keep) if k), psd=self.psd[keep],
                                   noise=self.noise[keep], weights=self.weights[keep],
                                   accel_m_s2=None if self.accel_m_s2 is None else self.accel_m_s2[:, keep])

    def gradient_fit_runs(self, fit_speed_from_m_s: float) -> RailRuns:
        """The runs a gradient fit uses: those at ``fit_speed_from_m_s`` and above, or all when fewer than two are."""
        fast = np.array([r.speed_m_s >= fit_speed_from_m_s for r in self.runs])
        return self.subset(fast) if fast.sum() >= 2 else self


def friction_csv_start(ds: Dataset, rail: str) -> np.ndarray:
    """Least-squares (μ0, G, H) through the rail's friction.csv points (H: per N/m of goods load)."""
    if ds.friction is None:
        raise DatasetError(ds.path / "friction.csv", None, "missing; a friction fit needs a starting point")
    rows = ds.friction[ds.friction.rail == rail]
    if len(rows) < 3:
        raise DatasetError(ds.path / "friction.csv", f"rail {rail!r}", f"expected ≥ 3 measurements, got {len(rows)}")
    w = rows.load_kg.to_numpy() * GRAVITY_M_S2 / ds.rig.carry_length_m
    A = np.stack([np.ones(len(rows)), rows.speed_m_s.to_numpy(), w], axis=1)
    if np.ptp(w) == 0:  # one load only: H is not determined by the curve
        coef, *_ = np.linalg.lstsq(A[:, :2], rows.mu.to_numpy(), rcond=None)
        return np.array([coef[0], coef[1], 0.0])
    return np.linalg.lstsq(A, rows.mu.to_numpy(), rcond=None)[0]


def prepare_rail(ds: Dataset, rail: str, run_in_s: float, band: tuple[float, float]) -> RailRuns:
    """Read and check the rail's records; measured spectra, noise floors and weights."""
    runs = tuple(r for r in ds.runs if r.rail == rail)
    if not runs:
        raise DatasetError(ds.path / "runs.csv", f"rail {rail!r}", "no runs on this rail")
    fs = ds.rig.sample_rate_hz
    records = [ds.record(r.run_id).accel_m_s2.to_numpy() for r in runs]
    n = min(len(a) for a in records)
    segment = int(round(SEGMENT_S * fs))
    for r, a in zip(runs, records):
        if len(a) / fs < run_in_s + SEGMENT_S:
            raise DatasetError(ds.path / "runs" / f"{r.run_id}.csv", None,
                               f"record of {len(a) / fs:.1f} s is shorter than run-in {run_in_s} s + one "
                               f"{SEGMENT_S} s spectrum segment")
    x = np.stack([a[:n] for a in records], axis=1)
    start = int(round(run_in_s * fs))
    freq, psd = welch_psd(x[start:], fs, segment)
    psd = np.asarray(psd)
    noise = np.array([noise_floor_psd(a, fs) for a in records])
    mask = (freq >= band[0]) & (freq <= band[1])
    return RailRuns(rail, runs, freq, psd, noise, bin_weights(psd, noise, mask), n / fs, run_in_s, x)


FRICTION_NAMES = ("mu0", "G_s_per_m", "H_m_per_N")


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """The parameters of a rail's simulations: what is fixed, and which ones θ holds.

    Attributes:
        material, drive: fixed (SI).
        friction: fixed (μ0, G, H), (3,); those named in ``names`` come from θ instead.
        effects: switched-on model extensions; effect_params: their fixed parameters.
        names: the unknowns θ, in order: friction names, fields of EffectParams and of ZenerParams.
    """

    material: ZenerParams
    drive: DriveParams
    friction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    effects: frozenset[str] = frozenset()
    effect_params: EffectParams = EffectParams()
    names: tuple[str, ...] = FRICTION_NAMES

    @property
    def scale(self) -> np.ndarray:
        """Natural scale of each unknown (the fit steps in θ/scale)."""
        return np.array([PARAMETER_SCALE[n] for n in self.names])

    def params(self, runs: tuple[Run, ...], theta) -> ModelParams:
        """Leaves (C·B,) for C candidates theta (C, len(names)) over the B runs (candidate-major)."""
        theta = jnp.atleast_2d(theta)
        C, B = theta.shape[0], len(runs)
        rep = lambda a: jnp.tile(jnp.asarray(a, theta.dtype), C)  # noqa: E731
        full = lambda x: jnp.full((C * B,), x, theta.dtype)  # noqa: E731
        value = {n: jnp.repeat(theta[:, k], B) for k, n in enumerate(self.names)}
        fr = [value.get(n, full(v)) for n, v in zip(FRICTION_NAMES, self.friction)]
        fx = {f.name: value.get(f.name, full(getattr(self.effect_params, f.name)))
              for f in dataclasses.fields(self.effect_params)}
        return ModelParams(
            material=type(self.material)(**{f.name: value.get(f.name, full(getattr(self.material, f.name)))
                                            for f in dataclasses.fields(self.material)}),
            friction=FrictionParams(*fr),
            drive=jax.tree_util.tree_map(full, self.drive),
            run=RunConditions(rep([r.speed_m_s for r in runs]), rep([r.load_kg for r in runs]),
                              rep([float(r.teeth) for r in runs])),
            stiffness_scale=full(1.0),
            effects=type(self.effect_params)(**fx),
        )


class RailSimulator:
    """Simulated spectra of a rail's runs as a function of the unknowns θ of a :class:`ModelSpec`.

    jit-compiled and differentiable in θ.

    Every evaluation simulates the whole record from rest, as measured: the
    records are not stationary after the run-in (at 0.30 m/s the acceleration
    envelope of rig-baseline still grows fourfold between 5 and 40 s), so a
    short record from a warmed-up state would not match them. A few variants
    (candidates × runs) run laid out (variants, segments), which vectorises
    along the chain, split over the devices; many run as chunked ensembles
    over all devices (:mod:`jaxchain.engine`).
    """

    def __init__(self, model: ChainModel, data: RailRuns, spec: ModelSpec, theta_range: np.ndarray,
                 dt_s: float | None = None, float64: bool = False):
        self.model, self.data, self.spec, self.float64 = model, data, spec, float64
        probe = spec.params(data.runs, jnp.asarray(theta_range, jnp.float32))
        probe = jax.tree_util.tree_map(np.asarray, probe)
        self.dt_s, steps, _ = choose_time_step(model, probe, dt_s)  # dt_s: e.g. a converged step
        small = relaxation_is_small(probe, self.dt_s)
        self.time_step = lambda dtype: time_step(model.rig.sample_rate_hz, self.dt_s, steps, small, dtype)
        self.cfg = {ax: StepperConfig(link_axis=ax, effects=spec.effects) for ax in (0, 1)}
        self.mesh = variant_mesh()
        fs = model.rig.sample_rate_hz
        self.samples = int(round(data.duration_s * fs))
        self.start = int(round(data.run_in_s * fs))
        self.segment = int(round(SEGMENT_S * fs))
        self.psd = jax.jit(self._psd)

    def precision(self):
        """(dtype, context) of this simulator's evaluations: float64 inside ``jax.enable_x64`` when ``float64``."""
        return (jnp.float64, jax.enable_x64(True)) if self.float64 else (jnp.float32, contextlib.nullcontext())

    def spectra(self, theta) -> np.ndarray:
        """:meth:`psd` at candidates theta (C, len(spec.names)) in the simulator's precision, NumPy (C, B, F)."""
        dtype, context = self.precision()
        with context:
            return np.asarray(self.psd(jnp.asarray(np.atleast_2d(theta), dtype)), float)

    def records(self, theta) -> np.ndarray:
        """Tracked-link acceleration from rest (samples, C·B), candidate-major, at candidates theta (C, k)."""
        dtype, context = self.precision()
        with context:
            theta = jnp.atleast_2d(jnp.asarray(theta, dtype))
            n = theta.shape[0] * len(self.data.runs)
            return np.asarray(self._accel(self.spec.params(self.data.runs, theta), n, dtype), float)

    def _accel(self, p: ModelParams, n: int, dtype):
        """Tracked-link acceleration (samples, n) of n variants from rest."""
        ts = self.time_step(dtype)
        if n < DEFAULT_CHUNK:
            p = jax.tree_util.tree_map(lambda x: x[:, None], p)  # broadcast against (variants, segments)
            return sharded_records(self.model, self.cfg[1], ts, p, n, self.samples, dtype, self.mesh)
        chunk, chunks = chunk_layout(n, platform_chunk(n, self.mesh.size), self.mesh.size)
        state = initial_chunks(self.model, chunk, chunks, ts.sections, dtype)
        _, rec = chunked_advance(self.model, self.cfg[0], self.samples - 1, self.mesh)(
            ts, to_chunks(p, chunk, chunks, dtype), state, 0)
        accel = jnp.moveaxis(rec["accel_m_s2"], 1, 0).reshape(self.samples - 1, -1)[:, :n]
        return jnp.concatenate([jnp.zeros((1, n), dtype), accel])  # sample 0: at rest

    def _psd(self, theta):
        """PSD after run-in, shape (C, B, F), for candidates theta (C, len(spec.names))."""
        theta = jnp.atleast_2d(theta)
        n = theta.shape[0] * len(self.data.runs)
        accel = self._accel(self.spec.params(self.data.runs, theta), n, theta.dtype)
        _, psd = welch_psd(accel[self.start:], self.model.rig.sample_rate_hz, self.segment)
        return psd.reshape(theta.shape[0], len(self.data.runs), -1)

    def errors_db(self, psd) -> np.ndarray:
        """Weighted RMS dB error per run for simulated PSD (B, F)."""
        d = self.data
        r = np.asarray(spectral_residuals(jnp.asarray(psd), d.db, d.noise, d.weights))
        return np.sqrt(np.sum(r**2, axis=1))

    def statistics_db(self, psd) -> np.ndarray:
        """Band levels (dB) per run of PSD (..., B, F), with the noise floor: (..., B, bands)."""
        f, d = self.data.frequency_Hz, self.data
        psd = np.asarray(psd) + d.noise[:, None]
        return np.stack([10 * np.log10(psd[..., (f >= lo) & (f < hi)].mean(axis=-1)) for lo, hi in STAT_BANDS], -1)


@dataclasses.dataclass(frozen=True)
class Descent:
    """Result of :func:`descend`.

    Attributes:
        theta: the best descent's end point (k,); cov: its Gauss–Newton covariance (k, k), from
            the Jacobian of the last iteration; cost: its cost; start_costs: the cost of every start (S,).
    """

    theta: np.ndarray
    cov: np.ndarray
    cost: float
    start_costs: np.ndarray


def descend(sim: RailSimulator, starts: np.ndarray, *, descents: int = 1, prior: np.ndarray | None = None,
            prior_weight: float = 0.0, iterations: int, state: ResumeState | None = None,
            key: str = "descent", progress: bool, label: str | None = None) -> Descent:
    """Levenberg–Marquardt (:func:`fitting._lm.lm_host`) from the ``descents`` best of the starts,
    in the scaled unknowns z = θ/scale, on the weighted dB spectral residuals.

    All starts are first simulated at once (one vmapped run); the descents ride
    in one simulation (C·B variants) too, and so do the 2k·C points of
    their central-difference Jacobians (:func:`scaled_residuals`).
    The progress is kept in ``state[key]`` after every iteration (a
    :class:`jaxchain.resume.ResumeState` saves it; a rerun resumes from it).

    Args:
        starts: (S, k) starting values of ``sim.spec.names``.
    """
    d, scale = sim.data, sim.spec.scale
    residuals, jacobian = scaled_residuals(sim, prior, prior_weight)
    out = lm_host(residuals, jacobian, np.asarray(starts, float) / scale, iterations=iterations, descents=descents,
                  rule=SPECTRAL, state=state, key=key, progress=progress, label=label or f"fit rail {d.rail}")
    cov = gauss_newton_covariance(out.jacobian, out.cost, out.jacobian.shape[0])
    return Descent(out.theta * scale, cov * np.outer(scale, scale), out.cost, out.start_costs)


JACOBIAN_STEP = 0.1
"""Central-difference step of the spectral fits' Jacobian, in scaled unknowns z = θ/scale (a tenth of
each parameter's natural scale: Δμ0 0.002, ΔG 0.01 s/m, ΔH 10⁻⁵ m/N, Δ ripple amplitude 0.001).

Why differences and not ``jax.jacfwd``: a 40 s record is a long trajectory, and its tangent grows with
it wherever the dynamics are sensitive. At rig-example's truth, rail A, K = 4
(``benchmarks/jacobian_probe.py``) the forward-mode entries of the z = 8 run reach 7·10¹³ dB per scaled
unit (10¹⁰–10¹³ in float64 too), those of v0.30_m50 500–1000, while central differences over ±0.1 are
2–3 in every run; over ±0.01 they are 15–26 in the sensitive runs (the cost is textured on small
scales). The fit needs the slope of the spectra over the distances it steps, so it takes the
secant over ±0.1 — 2k perturbed points of every candidate, simulated in one batched run.
"""


def scaled_spectral_residuals(sim: RailSimulator, z):
    """Traceable: the weighted dB spectral residuals (C, runs × bins) of ``sim``'s runs at the scaled unknowns
    z = θ/scale (C, k)."""
    d = sim.data
    psd = sim.psd(z * sim.spec.scale)
    return spectral_residuals(psd, d.db[None], d.noise[None, :, None], d.weights[None]).reshape(z.shape[0], -1)


def scaled_residuals(sim: RailSimulator, prior: np.ndarray | None = None, prior_weight=0.0,
                     step: float = JACOBIAN_STEP, with_points: bool = False, log=None):
    """(residuals, Jacobian) of the scaled unknowns z = θ/scale, host functions in float64 NumPy.

    residuals: z (C, k) → weighted dB spectral residuals of every run (C, R) (R = runs × bins, then the
    prior's k entries √w·(z − prior/scale) if any weight ``prior_weight`` (a number, or one per
    unknown (k,)) is > 0); Jacobian: z (C, k) → (C, R, k), central differences with ``step``
    (:data:`JACOBIAN_STEP`) in every unknown, the 2k·C points in one simulation, non-finite entries 0 —
    with ``with_points`` the :class:`fitting._lm.Secants` (J and the points' residuals). A
    :class:`fitting.cost_texture.CostLog` ``log`` records every point either simulates.
    """
    scale = sim.spec.scale
    k = len(scale)
    weight = np.broadcast_to(np.asarray(prior_weight, float), (k,))
    prior_z = None if prior is None or not np.any(weight > 0) else jnp.asarray(prior / scale)
    root_w = jnp.asarray(np.sqrt(np.clip(weight, 0, None)))

    def resid(z):  # (C, k) → (C, R)
        r = scaled_spectral_residuals(sim, z)
        if prior_z is not None:
            r = jnp.concatenate([r, root_w[None].astype(z.dtype) * (z - prior_z[None])], axis=1)
        return r

    resid_j = jax.jit(resid)
    dtype, context = sim.precision()

    def residuals(z):
        with context:
            return np.asarray(resid_j(jnp.asarray(z, dtype)), float)

    if log is not None:
        residuals = log.wrap(residuals)

    steps = np.full(k, step)
    if with_points:
        return residuals, lambda z: secants(residuals, z, steps)
    return residuals, lambda z: central_differences(residuals, z, steps)


def stick_slip_span(theta: np.ndarray) -> np.ndarray:
    """The span (μ0, G, H) of a stick–slip rail's grid about θ (k,): 0.3·|μ0| and 2·|G|; H is held."""
    return np.array([0.3 * abs(theta[0]), 2.0 * abs(theta[1]), 0.0])


GRID_SHRINK = 3
"""Each round of :func:`grid_search` re-centres on the best point with a grid this many times narrower."""


class GridFit(NamedTuple):
    """Result of :func:`grid_search`.

    Attributes:
        theta: the best point (k,); std: the spread of the best 10 % of the last grid (k,); cost: its cost.
        points: every candidate of every round (N, k); statistics: their statistics (N, B, bands), dB.
    """

    theta: np.ndarray
    std: np.ndarray
    cost: float
    points: np.ndarray
    statistics: np.ndarray


def grid_round(evaluate, target: np.ndarray, centre: np.ndarray, half: np.ndarray, points: int,
               best: np.ndarray, cost: float):
    """One round of :func:`grid_search`: ``points`` per unknown over centre ± half (half 0: held there).

    ``evaluate`` maps candidates (N, k) to their statistics (N, B, bands); the cost of each is the mean
    squared dB difference to ``target`` (B, bands).  Returns (candidates, statistics, costs, best, cost),
    best and cost the better of the given ones and this round's.
    """
    axes = [np.linspace(c - h, c + h, points) if h > 0 else np.array([c]) for c, h in zip(centre, half)]
    cand = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(centre))
    stats = np.asarray(evaluate(cand), float)
    costs = np.mean((stats - target[None]) ** 2, axis=(1, 2))
    i = int(np.nanargmin(costs))
    if costs[i] < cost:
        best, cost = cand[i], float(costs[i])
    return cand, stats, costs, best, cost


def grid_search(sim: RailSimulator, theta0: np.ndarray, *, span: np.ndarray, points: int, rounds: int,
                progress: bool, label: str | None = None, state: ResumeState | None = None,
                key: str = "grid", target: np.ndarray | None = None) -> GridFit:
    """Derivative-free fit on statistics (band levels in dB) for chaotic (stick–slip) records.

    The unknowns with a positive ``span`` (in the friction fit μ0 and G; H is
    held) are searched: each round evaluates a grid of ``points`` per unknown
    as one vmapped simulation (:func:`grid_round`) and re-centres a grid of 1/:data:`GRID_SHRINK` the
    span on the best point. Each finished round is kept in ``state[key]`` (a
    :class:`jaxchain.resume.ResumeState` saves it; a rerun resumes from it).  ``target``: the
    statistics (B, bands) to match, by default the measured ones.
    """
    target = sim.statistics_db(sim.data.psd) if target is None else np.asarray(target)
    saved = None if state is None else state.get(key)
    if saved is None or (saved["round"] and "points" not in saved):  # a state of a version that kept no points
        saved = {"round": 0, "centre": list(map(float, theta0)), "half": list(np.asarray(span, float) / 2),
                 "best": list(map(float, theta0)), "cost": None, "std": [0.0] * len(theta0),
                 "points": [], "statistics": []}
    centre, half, best, std = (np.asarray(saved[k], float) for k in ("centre", "half", "best", "std"))
    cost = np.inf if saved["cost"] is None else float(saved["cost"])
    seen, seen_stats = list(saved["points"]), list(saved["statistics"])

    def evaluate(cand):
        return sim.statistics_db(sim.psd(jnp.asarray(cand, jnp.float32)))

    for done in tqdm(range(int(saved["round"]), rounds), desc=label or f"grid fit rail {sim.data.rail}",
                     disable=not progress, leave=False):
        cand, stats, costs, best, cost = grid_round(evaluate, target, centre, half, points, best, cost)
        order = np.argsort(costs)[: max(2, len(costs) // 10)]
        std = cand[order].std(axis=0)
        centre, half = best, half / GRID_SHRINK
        seen, seen_stats = seen + cand.tolist(), seen_stats + stats.tolist()
        if state is not None:
            state[key] = {"round": done + 1, "centre": centre.tolist(), "half": half.tolist(), "best": best.tolist(),
                          "cost": cost, "std": std.tolist(), "points": seen, "statistics": seen_stats}
    return GridFit(best, std, cost, np.asarray(seen, float).reshape(-1, len(theta0)), np.asarray(seen_stats, float))


@dataclasses.dataclass(frozen=True)
class FrictionFit:
    """Result of :func:`fit_friction`.

    Attributes:
        rails: {rail: {"mu0", "G_s_per_m", "H_m_per_N", "std": {...}, "method", "start": {...}}}.
        spectral_error_db: {"before": …, "after": …}, weighted RMS dB over all runs.
        per_run: {run_id: {"before_db", "after_db"}}.
        spectra: {run_id: (frequency_Hz, measured, before, after PSD)} for the figures.
        seconds: wall time per rail.
        landscape: {rail: (starts (S, 3), loss (S,))} of the gradient-fitted rails (the start grid).
        fidelity: with a fine model, the measured comparison across models and steps at the fitted
            parameters (:func:`fitting.fidelity.fidelity_table`, all rails), else None.
    """

    rails: dict
    spectral_error_db: dict
    per_run: dict
    spectra: dict
    seconds: dict
    landscape: dict = dataclasses.field(default_factory=dict)
    fidelity: pd.DataFrame | None = None

    def to_json(self) -> dict:
        return {"rails": self.rails, "spectral_error_db": self.spectral_error_db, "per_run": self.per_run,
                "seconds": self.seconds}


def start_grid(start: np.ndarray, points: int) -> np.ndarray:
    """points² starts (points², 3) on a grid around the friction.csv plane: μ0 ±25 %, G ×0.4…1.6, H as is.

    The spectral loss has local minima (resonances move with the tension), so
    the descent starts from the best point of this grid, all evaluated in one
    vmapped simulation.
    """
    g0 = start[1] if abs(start[1]) >= 0.02 else 0.02
    mu = start[0] * np.linspace(0.75, 1.25, points) if points > 1 else np.array([start[0]])
    G = g0 * np.linspace(0.4, 1.6, points) if points > 1 else np.array([g0])
    return np.array([[m, g, start[2]] for m in mu for g in G])


def fit_friction(dataset: Dataset, material: ZenerParams, drive: DriveParams, model: ChainModel, *,
                 rails: list[str] | None = None, run_in_s: float = 20.0, band: tuple[float, float] = (0.5, 100.0),
                 starts: int = 5, descents: int = 1, iterations: int = 5, fit_speed_from_m_s: float = 0.15,
                 prior_weight: float = 0.0, grid_points: int = 5, grid_rounds: int = 3,
                 effects: frozenset[str] = frozenset(), effect_params: EffectParams = EffectParams(),
                 fine_model: ChainModel | None = None, fine_iterations: int = 12, fine_starts: int = 3,
                 compare: bool = True, material_std: dict[str, float] | None = None, joint_material: bool = True,
                 state_dir: Path | None = None, restart: bool = False, progress: bool = True) -> FrictionFit:
    """Fit μ0, G, H of every rail (or ``rails``) to the rail's runs.

    A rail whose friction.csv gradient is negative is fitted on statistics by
    :func:`grid_search` (stick–slip is chaotic). On the others, a grid of
    ``starts``² points around the friction.csv plane (:func:`start_grid`) is
    simulated at once and :func:`descend` descends from the
    ``descents`` best. The
    gradient fit uses the runs at ``fit_speed_from_m_s`` and above (there the
    friction shows in the meshing harmonics; the slow runs' spectra lie mostly
    at the noise floor and would cost as much to differentiate); the errors
    before and after are reported for every run. ``effects`` with
    ``effect_params``: model extensions held fixed during the fit.

    With ``fine_model`` (the fidelity ladder, :mod:`fitting.fidelity`), ``model`` is the coarse rung:
    it evaluates the start grid and takes ``iterations`` descents (the grid search on a stick–slip
    rail); the reported parameters come from the fine model at its converged step
    (``fine_iterations`` Broyden–Levenberg–Marquardt iterations; on a stick–slip rail a grid corrected
    to the fine model's statistics), the std includes the misfit, the bins' correlation and the
    finer-model shift, ``rails[rail]["fidelity"]`` tells the models, steps and the coarse-vs-fine
    difference, and with ``compare`` :attr:`FrictionFit.fidelity` the comparison across models.
    "before" errors are then the coarse model's at the friction.csv start, "after" the fine model's.
    Without it, the fit is the single-model one of earlier versions. ``material_std`` ({field of
    ZenerParams: std, SI}, the hysteresis fit's): the fine fit's std then includes what the material's
    uncertainty passes on to the friction (:func:`fitting.material_coupling.material_conditioning`), and
    with ``joint_material`` (the default) the material parameters the friction is coupled to are fitted with it,
    their stds as the prior (:mod:`fitting.material_coupling`; ``rails[rail]["material"]``).

    With ``state_dir``, each rail's progress is saved in
    ``state_dir/.friction_<rail>_state.json`` (:class:`jaxchain.resume.ResumeState`,
    fingerprinted by the dataset's files and every setting above) and a rerun
    resumes from it, at the stage it stopped in; a state of other inputs or settings is refused
    (:class:`jaxchain.resume.StaleStateError`) unless ``restart``.
    """
    from .fidelity import fine_gradient_fit, fine_stick_slip_fit

    spec = ModelSpec(material, drive, effects=frozenset(effects), effect_params=effect_params)
    rails = rails or sorted({r.rail for r in dataset.runs})
    out_rails, per_run, spectra, seconds, landscape, tables = {}, {}, {}, {}, {}, []
    before_all, after_all = [], []
    settings = {"material": field_floats(material), "drive": field_floats(drive), "effects": sorted(effects),
                "effect_params": field_floats(effect_params), "segments": model.segments, "run_in_s": run_in_s,
                "band": list(band), "starts": starts, "descents": descents, "iterations": iterations,
                "fit_speed_from_m_s": fit_speed_from_m_s, "prior_weight": prior_weight, "grid_points": grid_points,
                "grid_rounds": grid_rounds}
    if fine_model is not None:
        settings |= {"fine_segments": fine_model.segments, "fine_iterations": fine_iterations,
                     "fine_starts": fine_starts, "compare": compare}
        if material_std:  # not joint_material: the joint descent keeps its own state, after the others
            settings["material_std"] = material_std
    coarse = "" if fine_model is None else f" · coarse K={model.segment_links}"
    for rail in rails:
        t0 = time.perf_counter()
        state = ResumeState(None if state_dir is None else Path(state_dir) / f".friction_{rail}_state.json",
                            Fingerprint.of("fit-friction", files={"dataset": dataset.path},
                                           options=settings | {"rail": rail}), restart=restart)
        start = friction_csv_start(dataset, rail)
        data = prepare_rail(dataset, rail, run_in_s, band)
        cand = start_grid(start, starts)
        theta_range = np.concatenate([cand * 1.6, cand * 0.5])
        fine = None
        if start[1] < 0:
            fit_data = data
            sim = RailSimulator(model, data, spec, theta_range)
            theta, std = grid_search(sim, start, span=stick_slip_span(start), points=grid_points,
                                     rounds=grid_rounds, progress=progress, state=state,
                                     label=f"grid fit rail {rail}{coarse}")[:2]
            method = "grid search on band statistics (stick–slip)"
            if fine_model is not None:
                fine = fine_stick_slip_fit(sim, fine_model, data, theta, std, theta_range, points=grid_points,
                                           rounds=2, compare=compare, state=state, progress=progress)
                method += f", coarse grid corrected to the fine model {fine.info['reporting_model']}"
        else:
            fit_data = data.gradient_fit_runs(fit_speed_from_m_s)
            sim = RailSimulator(model, fit_data, spec, theta_range)
            descent = descend(sim, cand, descents=descents, prior=start, prior_weight=prior_weight,
                              iterations=iterations, state=state, progress=progress, label=f"fit rail {rail}{coarse}")
            theta, std = descent.theta, np.sqrt(np.clip(np.diag(descent.cov), 0, None))
            landscape[rail] = (cand, descent.start_costs)
            method = "Levenberg–Marquardt, central-difference Jacobian"
            if fine_model is not None:
                others = [c for c in cand[np.argsort(descent.start_costs)] if not np.allclose(c, theta)]
                candidates = np.concatenate([theta[None], np.asarray(others)[:fine_starts]])
                fine = fine_gradient_fit(sim, fine_model, data, fit_data, candidates, theta_range, prior=start,
                                         prior_weight=prior_weight, iterations=fine_iterations, compare=compare,
                                         state=state, progress=progress, material_std=material_std,
                                         joint_material=joint_material)
                method += f", then Broyden updates on the fine model {fine.info['reporting_model']}"
        if fit_data is not data:
            sim = RailSimulator(model, data, spec, theta_range)
        if fine is None:
            psd = sim.spectra(np.stack([start, theta]))
        else:
            theta, std = fine.theta, fine.std
            psd = np.stack([sim.spectra(start[None])[0], fine.psd])
            if fine.table is not None:
                tables.append(fine.table)
        e_before, e_after = sim.errors_db(psd[0]), sim.errors_db(psd[1])
        for r, b, a, pb, pa, pm in zip(data.runs, e_before, e_after, psd[0], psd[1], data.psd):
            per_run[r.run_id] = {"before_db": float(b), "after_db": float(a)}
            spectra[r.run_id] = (data.frequency_Hz, pm, pb, pa)
        before_all += list(e_before)
        after_all += list(e_after)
        keys = ("mu0", "G_s_per_m", "H_m_per_N")
        out_rails[rail] = {k: float(v) for k, v in zip(keys, theta)} | {
            "std": {k: float(v) for k, v in zip(keys, std)}, "method": method,
            "start": {k: float(v) for k, v in zip(keys, start)}, "fitted_runs": [r.run_id for r in fit_data.runs]}
        if fine is not None:
            out_rails[rail]["fidelity"] = fine.info
            if fine.material:
                out_rails[rail]["material"] = fine.material
        seconds[rail] = time.perf_counter() - t0
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    return FrictionFit(out_rails, {"before": rms(before_all), "after": rms(after_all)}, per_run, spectra, seconds,
                       landscape, pd.concat(tables, ignore_index=True) if tables else None)

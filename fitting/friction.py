"""Fit each rail's friction characteristic μ(v, w) = μ0 + G·v + H·w to measured acceleration spectra.

Two regimes (MODEL.md 8a):

* **Positive gradient (steady sliding)**: the record is deterministic, so the
  weighted dB spectral residuals (:mod:`fitting.spectra`) of all runs of the
  rail are differentiated through the simulator in **forward mode**
  (``jax.jacfwd``: three tangents ride along the scan, no trajectory is
  stored) and minimised by Levenberg–Marquardt (Gauss–Newton with a trust
  factor), from the best of several starts evaluated in one vmapped run.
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

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxchain.errors import DatasetError
from jaxchain.io import write_json_atomic
from jaxchain.model import ChainModel, GRAVITY_M_S2
from jaxchain.params import DriveParams, FrictionParams, ModelParams, RunConditions, ZenerParams
from jaxchain.rig import Dataset, Run
from jaxchain.simulate import choose_time_step
from jaxchain.stepper import StepperConfig, relaxation_is_small, simulate_records

from .spectra import SEGMENT_S, bin_weights, noise_floor_psd, spectral_residuals, welch_psd

SCALE = np.array([0.02, 0.1, 1e-4])
"""Natural scale of (μ0, G in s/m, H in m/N) for the fit's unknowns."""

STAT_BANDS = [(0.5, 5.0), (5.0, 15.0), (15.0, 30.0), (30.0, 60.0), (60.0, 100.0)]


@dataclasses.dataclass(frozen=True)
class RailRuns:
    """The measured runs of one rail, prepared for the loss.

    Attributes:
        runs: the runs, (B,).
        frequency_Hz: (F,); psd: measured PSD after run-in, (B, F); noise: floor per run, (B,);
        weights: bin weights (B, F); duration_s: record length simulated; run_in_s.
    """

    rail: str
    runs: tuple[Run, ...]
    frequency_Hz: np.ndarray
    psd: np.ndarray
    noise: np.ndarray
    weights: np.ndarray
    duration_s: float
    run_in_s: float

    @property
    def db(self) -> np.ndarray:
        return 10 * np.log10(self.psd + self.noise[:, None])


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
    return RailRuns(rail, runs, freq, psd, noise, bin_weights(psd, noise, mask), n / fs, run_in_s)


def _params(material: ZenerParams, drive: DriveParams, runs: tuple[Run, ...], theta) -> ModelParams:
    """Leaves (C·B,) for C friction candidates theta (C, 3) over the B runs."""
    theta = jnp.atleast_2d(theta)
    C, B = theta.shape[0], len(runs)
    rep = lambda a: jnp.tile(jnp.asarray(a, theta.dtype), C)  # noqa: E731
    per = lambda k: jnp.repeat(theta[:, k], B)  # noqa: E731
    full = lambda x: jnp.full((C * B,), x, theta.dtype)  # noqa: E731
    return ModelParams(
        material=jax.tree_util.tree_map(full, material),
        friction=FrictionParams(per(0), per(1), per(2)),
        drive=jax.tree_util.tree_map(full, drive),
        run=RunConditions(rep([r.speed_m_s for r in runs]), rep([r.load_kg for r in runs]),
                          rep([float(r.teeth) for r in runs])),
        stiffness_scale=full(1.0),
    )


class RailSimulator:
    """Simulated spectra of a rail's runs as a function of (μ0, G, H); jit-compiled, differentiable."""

    def __init__(self, model: ChainModel, data: RailRuns, material: ZenerParams, drive: DriveParams,
                 theta_range: np.ndarray):
        self.model, self.data, self.material, self.drive = model, data, material, drive
        probe = _params(material, drive, data.runs, jnp.asarray(theta_range, jnp.float32))
        probe = jax.tree_util.tree_map(np.asarray, probe)
        self.dt_s, steps, _ = choose_time_step(model, probe)
        # few variants: (variants, segments) layout vectorises along the chain
        self.cfg = StepperConfig(self.dt_s, steps, link_axis=1, small_relaxation=relaxation_is_small(probe, self.dt_s))
        fs = model.rig.sample_rate_hz
        self.samples = int(round(data.duration_s * fs))
        self.start = int(round(data.run_in_s * fs))
        self.segment = int(round(SEGMENT_S * fs))
        self.psd = jax.jit(self._psd)

    def _psd(self, theta):
        """PSD after run-in, shape (C, B, F), for candidates theta (C, 3)."""
        theta = jnp.atleast_2d(theta)
        p = _params(self.material, self.drive, self.data.runs, theta)
        p = jax.tree_util.tree_map(lambda x: x[:, None], p)  # broadcast against (variants, segments)
        n = theta.shape[0] * len(self.data.runs)
        accel = simulate_records(self.model, self.cfg, p, n, self.samples, theta.dtype)["accel_m_s2"]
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


@dataclasses.dataclass
class _LMState:
    theta: list      # (C, 3) scaled unknowns of every start
    lam: list        # (C,)
    cost: list       # (C,)
    iteration: int

    def save(self, path: Path | None) -> None:
        if path is not None:
            write_json_atomic(dataclasses.asdict(self), path)


def levenberg_marquardt(sim: RailSimulator, starts: np.ndarray, *, prior: np.ndarray | None, prior_weight: float,
                        iterations: int, state_file: Path | None, progress: bool):
    """Levenberg–Marquardt from C starts at once, in the scaled unknowns z = θ/SCALE.

    All starts ride in one simulation (C·B variants). The residuals of start c
    depend on θ_c alone, so three forward-mode tangents — each moving one
    unknown of every start — give all C Jacobians in one ``jax.jacfwd``.
    The state is saved after every iteration to ``state_file`` and resumed from it.

    Returns:
        (θ of the best start (3,), its Gauss–Newton covariance (3, 3), its cost, costs of all starts (C,)).
    """
    d = sim.data
    prior_z = None if prior is None or prior_weight <= 0 else jnp.asarray(prior / SCALE)

    def resid(z):  # (C, 3) → (C, R)
        psd = sim.psd(z * SCALE)
        r = spectral_residuals(psd, d.db[None], d.noise[None, :, None], d.weights[None]).reshape(z.shape[0], -1)
        if prior_z is not None:
            r = jnp.concatenate([r, math.sqrt(prior_weight) * (z - prior_z[None])], axis=1)
        return r

    resid_j = jax.jit(resid)
    jac_j = jax.jit(lambda z: jax.jacfwd(lambda dz: resid(z + dz[None, :]))(jnp.zeros(3, z.dtype)))  # (C, R, 3)
    cost_of = lambda z: np.sum(np.asarray(resid_j(jnp.asarray(z, jnp.float32))) ** 2, axis=1)  # noqa: E731
    st = _LMState(**json.loads(state_file.read_text())) if state_file is not None and state_file.exists() else None
    if st is None:
        z0 = np.asarray(starts, float) / SCALE
        st = _LMState(z0.tolist(), [1e-2] * len(z0), cost_of(z0).tolist(), 0)
        st.save(state_file)
    bar = tqdm(total=iterations, initial=st.iteration, desc=f"fit rail {d.rail}", disable=not progress, leave=False)
    while st.iteration < iterations:
        z, lam = np.asarray(st.theta), np.asarray(st.lam)
        zj = jnp.asarray(z, jnp.float32)
        r, J = np.asarray(resid_j(zj), float), np.asarray(jac_j(zj), float)
        steps = np.stack([np.linalg.solve(Jc.T @ Jc + lc * np.diag(np.diag(Jc.T @ Jc) + 1e-9), -Jc.T @ rc)
                          for Jc, rc, lc in zip(J, r, lam)])
        trial = cost_of(z + steps)
        better = trial < np.asarray(st.cost)
        st.theta = np.where(better[:, None], z + steps, z).tolist()
        st.cost = np.where(better, trial, st.cost).tolist()
        st.lam = np.where(better, lam / 3, lam * 4).tolist()
        st.iteration += 1
        st.save(state_file)
        bar.update(1)
        if np.all(np.linalg.norm(steps, axis=1) < 1e-3):
            break
    bar.close()
    z = np.asarray(st.theta)
    best = int(np.argmin(st.cost))
    J = np.asarray(jac_j(jnp.asarray(z, jnp.float32)), float)[best]
    r = np.asarray(resid_j(jnp.asarray(z, jnp.float32)), float)[best]
    cov = np.linalg.pinv(J.T @ J) * float(np.sum(r**2)) / max(len(r) - 3, 1)
    return z[best] * SCALE, cov * np.outer(SCALE, SCALE), float(st.cost[best]), np.asarray(st.cost)


def grid_search(sim: RailSimulator, theta0: np.ndarray, *, span: np.ndarray, points: int, rounds: int,
                progress: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Derivative-free fit of (μ0, G) on statistics (band levels in dB), H held at theta0's.

    Each round evaluates a points×points grid as one vmapped simulation and
    re-centres a grid of a third the span on the best cell. Returns (θ, std of
    θ from the spread of the best 10 % of the last grid, cost).
    """
    target = sim.statistics_db(sim.data.psd)
    centre, half = np.asarray(theta0, float), np.asarray(span, float) / 2
    best, cost = centre, np.inf
    for _ in tqdm(range(rounds), desc=f"grid fit rail {sim.data.rail}", disable=not progress, leave=False):
        mu = np.linspace(centre[0] - half[0], centre[0] + half[0], points)
        G = np.linspace(centre[1] - half[1], centre[1] + half[1], points)
        cand = np.array([[m, g, centre[2]] for m in mu for g in G])
        stats = sim.statistics_db(sim.psd(jnp.asarray(cand, jnp.float32)))
        costs = np.mean((stats - target[None]) ** 2, axis=(1, 2))
        i = int(np.argmin(costs))
        if costs[i] < cost:
            best, cost = cand[i], float(costs[i])
        order = np.argsort(costs)[: max(2, len(costs) // 10)]
        std = np.array([cand[order, 0].std(), cand[order, 1].std(), 0.0])
        centre, half = best, half / 3
    return best, std, cost


@dataclasses.dataclass(frozen=True)
class FrictionFit:
    """Result of :func:`fit_friction`.

    Attributes:
        rails: {rail: {"mu0", "G_s_per_m", "H_m_per_N", "std": {...}, "method", "start": {...}}}.
        spectral_error_db: {"before": …, "after": …}, weighted RMS dB over all runs.
        per_run: {run_id: {"before_db", "after_db"}}.
        spectra: {run_id: (frequency_Hz, measured, before, after PSD)} for the figures.
        seconds: wall time per rail.
    """

    rails: dict
    spectral_error_db: dict
    per_run: dict
    spectra: dict
    seconds: dict

    def to_json(self) -> dict:
        return {"rails": self.rails, "spectral_error_db": self.spectral_error_db, "per_run": self.per_run,
                "seconds": self.seconds}


def fit_friction(dataset: Dataset, material: ZenerParams, drive: DriveParams, model: ChainModel, *,
                 rails: list[str] | None = None, run_in_s: float = 20.0, band: tuple[float, float] = (0.5, 100.0),
                 starts: int = 4, iterations: int = 8, prior_weight: float = 0.0, grid_points: int = 7,
                 grid_rounds: int = 3, state_dir: Path | None = None, progress: bool = True) -> FrictionFit:
    """Fit μ0, G, H of every rail (or ``rails``) to the rail's runs.

    A rail whose friction.csv gradient is negative is fitted on statistics by
    :func:`grid_search` (stick–slip is chaotic), the others by
    :func:`levenberg_marquardt` from ``starts`` starts spread around the
    friction.csv plane.
    """
    rails = rails or sorted({r.rail for r in dataset.runs})
    out_rails, per_run, spectra, seconds = {}, {}, {}, {}
    before_all, after_all = [], []
    for rail in rails:
        t0 = time.perf_counter()
        start = friction_csv_start(dataset, rail)
        data = prepare_rail(dataset, rail, run_in_s, band)
        spread = np.array([[1.0, 1.0, 1.0], [1.1, 0.6, 1.0], [0.9, 1.4, 1.0], [1.0, 1.0, 0.3],
                           [1.05, 1.2, 1.5], [0.95, 0.8, 0.6]])[:max(1, starts)]
        cand = start[None] * spread
        cand[:, 1] = np.where(np.abs(cand[:, 1]) < 0.02, 0.02 * np.sign(start[1] or 1.0), cand[:, 1])
        sim = RailSimulator(model, data, material, drive, np.concatenate([cand * 1.6, cand * 0.5]))
        if start[1] < 0:
            theta, std3, _ = grid_search(sim, start, span=np.array([0.3 * start[0], 2.0 * abs(start[1]), 0.0]),
                                         points=grid_points, rounds=grid_rounds, progress=progress)
            std = std3
            method = "grid search on band statistics (stick–slip)"
        else:
            state = None if state_dir is None else state_dir / f".friction_{rail}_state.json"
            theta, cov, _, _ = levenberg_marquardt(sim, cand, prior=start, prior_weight=prior_weight,
                                                   iterations=iterations, state_file=state, progress=progress)
            std = np.sqrt(np.clip(np.diag(cov), 0, None))
            method = "Levenberg–Marquardt, forward-mode Jacobian"
        psd = np.asarray(sim.psd(jnp.asarray(np.stack([start, theta]), jnp.float32)))
        e_before, e_after = sim.errors_db(psd[0]), sim.errors_db(psd[1])
        for r, b, a, pb, pa, pm in zip(data.runs, e_before, e_after, psd[0], psd[1], data.psd):
            per_run[r.run_id] = {"before_db": float(b), "after_db": float(a)}
            spectra[r.run_id] = (data.frequency_Hz, pm, pb, pa)
        before_all += list(e_before)
        after_all += list(e_after)
        keys = ("mu0", "G_s_per_m", "H_m_per_N")
        out_rails[rail] = {k: float(v) for k, v in zip(keys, theta)} | {
            "std": {k: float(v) for k, v in zip(keys, std)}, "method": method,
            "start": {k: float(v) for k, v in zip(keys, start)}}
        seconds[rail] = time.perf_counter() - t0
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    return FrictionFit(out_rails, {"before": rms(before_all), "after": rms(after_all)}, per_run, spectra, seconds)


def friction_figures(fit: FrictionFit, dataset: Dataset):
    """(spectra figure: measured vs simulated per run, μ(v) figure: fitted vs friction.csv)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = list(fit.spectra)
    cols = 4
    rows = -(-len(ids) // cols)
    fig_s, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.6 * rows), squeeze=False, constrained_layout=True)
    for ax, rid in zip(axes.ravel(), ids):
        f, pm, pb, pa = fit.spectra[rid]
        ax.semilogy(f, pm, color="0.5", lw=0.7, label="measured")
        ax.semilogy(f, pb, lw=0.6, label="friction.csv")
        ax.semilogy(f, pa, lw=0.6, label="fitted")
        ax.set(xlim=(0, 100), title=rid, xlabel="Hz")
    axes.ravel()[0].legend(fontsize=7)
    for ax in axes.ravel()[len(ids):]:
        ax.axis("off")
    fig_m, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    v = np.linspace(0, 0.35, 50)
    for rail, r in fit.rails.items():
        meas = dataset.friction[dataset.friction.rail == rail]
        ax.plot(meas.speed_m_s, meas.mu, "o", ms=3, alpha=0.5, label=f"{rail}: friction.csv")
        ax.plot(v, r["mu0"] + r["G_s_per_m"] * v, label=f"{rail}: fitted (no load)")
    ax.set(xlabel="speed (m/s)", ylabel="μ", title="friction characteristic")
    ax.legend(fontsize=8)
    return fig_s, fig_m

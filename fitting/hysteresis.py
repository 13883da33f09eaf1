"""Identify the Zener_M parameters p1–p5 from cyclic tensile tests (MODEL.md 2).

All tests of a sample are fitted jointly: the residual is the predicted minus
the measured force (:mod:`fitting.tensile`) at every sample of every test,
and the loss is its mean square.  The parameters are mapped to positive
values of order one, p = p_ref·exp(θ), with p_ref a physically sensible guess.
Many starts spread around that guess run at once (``vmap``): first Adam
(optax) on the loss, then Levenberg–Marquardt on the residual, whose Jacobian
comes from forward-mode differentiation (five parameters, long records: no
trajectory is stored).  The best start is kept; its standard deviations and
correlations come from a cluster-robust sandwich at the optimum, one cluster per crosshead
ramp (the residual is correlated along a ramp; docs/hysteresis.md), the Gauss–Newton (Fisher)
ones beside them.

Everything runs in float64 (switched on inside the functions).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from matplotlib.figure import Figure
from scipy.stats import qmc

from jaxchain.devices import spread_over_devices
from jaxchain.io import save_figure_atomic, write_json_atomic, write_npz_atomic
from jaxchain.params import ZenerParams
from jaxchain.resume import Fingerprint, ResumeState

from ._lm import gauss_newton_covariance, lm_scan, sum_of_squares
from .hysteresis_data import HysteresisData, load_hysteresis
from .hysteresis_uncertainty import cluster_robust_covariance, ramp_clusters
from .tensile import SMOOTHING_METHODS, drive_displacement, element_strain, force_history

PARAMETERS = ("p1", "p2", "p3", "p4", "p5")
"""Names of the parameters, in the order of θ."""

PAPER_UNITS = ("N/mm", "N/mm", "N·s/mm", "1/mm", "s/mm")
"""The paper's unit of each parameter; each is 1/1000 of the SI unit."""

_SI_FIELDS = tuple(f.name for f in dataclasses.fields(ZenerParams))

DEFAULT_GUESS = ZenerParams.from_paper_units(1000.0, 2000.0, 500.0, 1.0, 1.0)
"""p_ref, a physically sensible guess for a plastic sliding-chain link: springs of
a few kN/mm (a 3-link sample stretches by tenths of a millimetre under 1 kN), a
relaxation time d2/k2 of a fraction of a second, and k1 and d2 doubled by about
1 kN of tension."""

DEFAULT_SPREAD = 4.0
"""Starts lie between p_ref/spread and p_ref·spread in each parameter."""

THETA_BOUND = 12.0
"""|θ| is kept below this (p within e^±12 of p_ref) so that no start runs away."""

ADAM_SAMPLES_PER_TEST = 1500
"""The Adam phase sees every k-th sample, k chosen so that the longest test keeps
about this many: it only has to bring the starts into the optimum's basin, and
costs about a third per step on rig-baseline; the Levenberg–Marquardt phase sees
every sample."""


def _as_vector(mat: ZenerParams) -> np.ndarray:
    """SI parameter vector, shape (5,)."""
    return np.array([float(getattr(mat, name)) for name in _SI_FIELDS])


def _params(theta, reference) -> ZenerParams:
    """p = p_ref·exp(θ); θ shape (..., 5), reference (5,) SI."""
    values = reference * jnp.exp(theta)
    return ZenerParams(*(values[..., i] for i in range(5)))


def _residuals(theta, reference, dt_s, strain_m, force_N, mask):
    """Predicted minus measured force at every sample, zero on padding.

    Args:
        theta: shape (5,).
        reference: p_ref in SI, shape (5,).
        dt_s: shape (T, n − 1); strain_m, force_N, mask: shape (T, n).

    Returns:
        Residuals in N, shape (T·n,).
    """
    predicted = force_history(_params(theta, reference), dt_s, strain_m)
    return ((predicted - force_N) * mask).ravel()


def value_and_jacobian(fn, theta, *args):
    """(fn(θ, *args), ∂fn/∂θ) in one forward-mode pass (the residuals ride along as aux)."""

    def both(th):
        r = fn(th, *args)
        return r, r

    jac, res = jax.jacfwd(both, has_aux=True)(theta)
    return res, jac


def _residuals_and_jacobian(theta, *problem):
    """(r, ∂r/∂θ) by forward mode; shapes (T·n,) and (T·n, 5)."""
    return value_and_jacobian(_residuals, theta, *problem)


_residuals_jit = jax.jit(_residuals)
_residuals_and_jacobian_jit = jax.jit(_residuals_and_jacobian)


@dataclasses.dataclass(frozen=True)
class HysteresisProblem:
    """The least-squares problem of one fit, in the parametrisation p = p_ref·exp(θ).

    The tests are padded to one length n (padding: constant time and strain,
    ``mask = 0``) so that all run in one computation.

    Attributes:
        data: the tests.
        smoothing: how the measured displacement was prepared (:func:`fitting.tensile.drive_displacement`).
        reference_si: p_ref, SI units, shape (5,).
        drive_displacement_m: the displacement driving each test, shapes (n_i,).
        time_s: sample times, shape (T, n).
        strain_m: element strain, shape (T, n).
        force_N: measured force, shape (T, n).
        mask: 1 on samples, 0 on padding, shape (T, n).
    """

    data: HysteresisData
    smoothing: str
    reference_si: np.ndarray
    drive_displacement_m: tuple[np.ndarray, ...]
    time_s: np.ndarray
    strain_m: np.ndarray
    force_N: np.ndarray
    mask: np.ndarray

    @classmethod
    def build(cls, data: HysteresisData, smoothing: str = "ramps", guess: ZenerParams | None = None):
        """Prepare the problem: smooth the displacements, pad, compute strains."""
        if smoothing not in SMOOTHING_METHODS:
            raise ValueError(f"smoothing must be one of {SMOOTHING_METHODS}, got {smoothing!r}")
        reference = _as_vector(DEFAULT_GUESS if guess is None else guess)
        if not np.all(reference > 0):
            raise ValueError(f"the guess must be positive in every parameter, got {reference}")
        drives = tuple(drive_displacement(t, smoothing) for t in data.tests)
        n = max(t.n_samples for t in data.tests)

        def pad(values: np.ndarray) -> np.ndarray:
            return np.pad(values, (0, n - values.size), mode="edge")

        time = np.stack([pad(t.time_s) for t in data.tests])
        with jax.enable_x64(True):
            strain = np.asarray(element_strain(np.stack([pad(d) for d in drives]), data.sample_links))
        mask = np.stack([np.arange(n) < t.n_samples for t in data.tests]).astype(np.float64)
        return cls(
            data=data,
            smoothing=smoothing,
            reference_si=reference,
            drive_displacement_m=drives,
            time_s=time,
            strain_m=strain,
            force_N=np.stack([pad(t.force_N) for t in data.tests]) * mask,
            mask=mask,
        )

    def arrays(self, stride: int = 1) -> tuple[np.ndarray, ...]:
        """(reference_si, dt_s, strain_m, force_N, mask): the arguments after θ.

        ``stride`` > 1 keeps every stride-th sample (the model then steps over
        stride sample intervals at once).
        """
        take = np.s_[:, ::stride]
        dt = np.diff(self.time_s[take], axis=1)
        return self.reference_si, dt, self.strain_m[take], self.force_N[take], self.mask[take]

    @property
    def n_samples(self) -> int:
        """Number of measured samples over all tests."""
        return int(self.mask.sum())

    @functools.cached_property
    def _device_arrays(self) -> tuple[jax.Array, ...]:
        """:meth:`arrays` as float64 JAX arrays, made once."""
        with jax.enable_x64(True):
            return tuple(jnp.asarray(a, jnp.float64) for a in self.arrays())

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Force residuals in N at θ (shape (5,)), shape (T·n,), zero on padding."""
        with jax.enable_x64(True):
            return np.asarray(_residuals_jit(jnp.asarray(theta, jnp.float64), *self._device_arrays))

    def residuals_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (T·n,) and their Jacobian ∂r/∂θ (T·n, 5) at θ, forward mode."""
        with jax.enable_x64(True):
            r, jac = _residuals_and_jacobian_jit(jnp.asarray(theta, jnp.float64), *self._device_arrays)
            return np.asarray(r), np.asarray(jac)

    def loss(self, theta: np.ndarray) -> float:
        """Mean squared force residual in N² at θ."""
        return float(np.sum(self.residuals(theta) ** 2) / self.n_samples)

    def theta(self, mat: ZenerParams) -> np.ndarray:
        """θ of given parameters, shape (5,)."""
        return np.log(_as_vector(mat) / self.reference_si)

    def params(self, theta: np.ndarray) -> ZenerParams:
        """Parameters (SI, floats) at θ (shape (5,))."""
        return ZenerParams(*(float(v) for v in self.reference_si * np.exp(theta)))


def start_points(starts: int, spread: float = DEFAULT_SPREAD, seed: int = 0) -> np.ndarray:
    """θ of the starts: the guess itself, then a Latin hypercube over ±ln(spread).

    Returns:
        shape (starts, 5).
    """
    if starts < 1 or spread < 1:
        raise ValueError(f"need starts ≥ 1 and spread ≥ 1, got {starts}, {spread}")
    cube = qmc.LatinHypercube(d=5, seed=seed).random(starts - 1)
    return np.concatenate([np.zeros((1, 5)), math.log(spread) * (2.0 * cube - 1.0)])


@functools.partial(jax.jit, static_argnames=("adam_steps", "lm_steps"))
def _solve(theta0, learning_rate, coarse, full, *, adam_steps: int, lm_steps: int):
    """Adam on the coarse problem, then Levenberg–Marquardt on the full one, from every start at once.

    Args:
        theta0: starts, shape (S, 5).
        learning_rate: Adam's initial step in θ.
        coarse, full: :meth:`HysteresisProblem.arrays` with and without a stride.

    Returns:
        θ (S, 5) and the sum of squared residuals (S,) at the end; the mean
        squared residual of the coarse problem after Adam (S,); the residuals
        (M,) and Jacobian (M, 5) of the best start.
    """

    def batched(problem):
        return jax.vmap(lambda th: _residuals_and_jacobian(th, *problem))

    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, max(adam_steps, 1), alpha=0.05))
    coarse_both, coarse_n = batched(coarse), coarse[-1].sum()

    def adam_step(carry, _):
        theta, state = carry
        r, jac = coarse_both(theta)
        grad = jnp.einsum("smk,sm->sk", jac, r) * (2.0 / coarse_n)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, state = optimizer.update(grad, state, theta)
        return (jnp.clip(optax.apply_updates(theta, updates), -THETA_BOUND, THETA_BOUND), state), None

    (theta, _), _ = jax.lax.scan(adam_step, (theta0, optimizer.init(theta0)), None, length=adam_steps)
    adam_mse = sum_of_squares(jax.vmap(lambda th: _residuals(th, *coarse))(theta)) / coarse_n

    theta, cost, r, jac = lm_scan(batched(full), theta, steps=lm_steps, lower=-THETA_BOUND, upper=THETA_BOUND)
    return theta, cost, adam_mse, r, jac


@dataclasses.dataclass(frozen=True)
class HysteresisFit:
    """Result of :func:`fit_hysteresis`.

    Attributes:
        params: fitted parameters, SI units (floats).
        std: their standard deviations, SI units: cluster-robust over the crosshead ramps
            (:func:`cluster_robust_covariance`, docs/hysteresis.md), which counts the residual's
            correlation along a ramp; the interval ±2·std is the one reported.
        correlations: correlation matrix of (p1 … p5), shape (5, 5), of the same covariance.
        rmse_N: RMS force residual over all samples of all tests.
        per_test_rmse_N: RMS force residual of each test, by test_id.
        loss_N2: the loss at the optimum, mean squared force residual.
        start_losses_N2: the final loss of every start, shape (S,).
        adam_losses_N2: the loss of every start after the Adam phase (on the
            samples that phase sees), shape (S,).
        problem: the fitted problem (data, smoothing, padded arrays).
        fitted_force_N: the model's force for each test, shapes (n_i,).
        compile_time_s: time spent compiling the solver.
        fit_time_s: wall time of the optimisation itself (all starts).
        fit_cpu_time_s: CPU time of this process (all threads) during it; on a
            shared machine a steadier measure of the work than the wall time.
    """

    params: ZenerParams
    std: ZenerParams
    correlations: np.ndarray
    rmse_N: float
    per_test_rmse_N: dict[str, float]
    loss_N2: float
    start_losses_N2: np.ndarray
    adam_losses_N2: np.ndarray
    problem: HysteresisProblem
    fitted_force_N: tuple[np.ndarray, ...]
    compile_time_s: float
    fit_time_s: float
    fit_cpu_time_s: float
    fisher_std: ZenerParams | None = None
    """The Gauss–Newton (Fisher) standard deviations σ²(JᵀJ)⁻¹, white-residual theory, for comparison."""

    @property
    def starts_at_best(self) -> int:
        """Starts that ended within 10⁻⁶ (relative) of the best loss."""
        return int(np.sum(self.start_losses_N2 <= self.loss_N2 * (1.0 + 1e-6)))

    def paper_units(self) -> dict[str, dict[str, float | str]]:
        """{'p1': {'value', 'unit', 'std'}, …} in the paper's units (N/mm, N·s/mm, 1/mm, s/mm)."""
        return {
            name: {"value": float(getattr(self.params, f)) / 1e3, "unit": unit,
                   "std": float(getattr(self.std, f)) / 1e3,
                   "std_fisher": float(getattr(self.fisher_std or self.std, f)) / 1e3}
            for name, unit, f in zip(PARAMETERS, PAPER_UNITS, _SI_FIELDS)
        }

    def to_json_dict(self) -> dict:
        """The contents of hysteresis_fit.json."""
        return {
            "model": "zener_m",
            "params": self.paper_units(),
            "rmse_N": self.rmse_N,
            "per_test_rmse_N": dict(self.per_test_rmse_N),
            "correlations": {"order": list(PARAMETERS), "matrix": self.correlations.tolist()},
            "sample_links": self.problem.data.sample_links,
            "displacement_smoothing": self.problem.smoothing,
            "starts": int(self.start_losses_N2.size),
            "starts_at_best": self.starts_at_best,
        }

    def summary(self) -> str:
        """A plain-text table of the parameters and the RMSE."""
        lines = [f"{'':4}{'value':>12} {'std':>10}  unit"]
        for name, entry in self.paper_units().items():
            lines.append(f"{name:4}{entry['value']:12.5g} {entry['std']:10.3g}  {entry['unit']}")
        lines.append(f"RMSE {self.rmse_N:.4f} N over {self.problem.n_samples} samples")
        lines += [f"  {tid:16} {v:.4f} N" for tid, v in self.per_test_rmse_N.items()]
        lines.append(
            f"{self.starts_at_best} of {self.start_losses_N2.size} starts at the best loss "
            f"(after the Adam phase the best was {np.min(self.adam_losses_N2):.4g} N²); "
            f"fit {self.fit_time_s:.2f} s, compile {self.compile_time_s:.2f} s"
        )
        return "\n".join(lines)

    def figure(self) -> Figure:
        """Measured and fitted loops, force over displacement, one panel per test,
        the residual over time beneath each.  A new Agg figure, not shown
        (:func:`fitting.hysteresis_figure.hysteresis_figure`)."""
        from .hysteresis_figure import hysteresis_figure

        return hysteresis_figure(self)


def _problem_digest(problem: HysteresisProblem) -> str:
    """SHA-256 of the prepared problem (reference, times, strains, forces, mask): what the fit's result depends on."""
    h = hashlib.sha256()
    for a in (problem.reference_si, problem.time_s, problem.strain_m, problem.force_N, problem.mask):
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
    return h.hexdigest()


_BATCH_KEYS = {"theta", "cost", "adam_mse", "r", "jac"}


def _open_checkpoint(folder: Path, problem: HysteresisProblem, settings: dict, batches: int,
                     restart: bool) -> tuple[ResumeState, set[int]]:
    """The fit's resume state (``folder/state.json``) and its finished batches (``folder/batch_NNNNN.npz``).

    A state of another fit (other data, preparation or settings) is refused, naming what differs.
    """
    fingerprint = dataclasses.replace(Fingerprint.of("fit-hysteresis", options=settings),
                                      files={"hysteresis tests": _problem_digest(problem)})
    if restart:
        for f in folder.glob("batch_*.npz"):
            f.unlink()
    state = ResumeState(folder / "state.json", fingerprint, restart=restart)
    done = set()
    for i in state.get("batches", []):
        try:
            with np.load(folder / f"batch_{i:05d}.npz") as z:
                if _BATCH_KEYS <= set(z.files):
                    done.add(i)
        except (OSError, ValueError):  # gone or not a whole file: compute the batch again
            pass
    return state, done


def fit_hysteresis(
    data: HysteresisData | str | Path,
    *,
    starts: int = 64,
    smoothing: str = "ramps",
    guess: ZenerParams | None = None,
    spread: float = DEFAULT_SPREAD,
    adam_steps: int = 50,
    lm_steps: int = 15,
    learning_rate: float = 0.1,
    seed: int = 0,
    batch_starts: int | None = None,
    checkpoint: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    restart: bool = False,
) -> HysteresisFit:
    """Fit p1–p5 to all tests of a sample jointly.

    Args:
        data: the tests, or a dataset folder (read with :func:`fitting.load_hysteresis`).
        starts: number of starts S, run at once (split over the devices when
            there are several and they divide S).
        smoothing: preparation of the measured displacement, one of
            :data:`fitting.tensile.SMOOTHING_METHODS`.
        guess: p_ref, the centre of the starts and the scale of θ (default :data:`DEFAULT_GUESS`).
        spread: starts lie within p_ref/spread … p_ref·spread.
        adam_steps: iterations of the Adam phase (on every k-th sample, see
            :data:`ADAM_SAMPLES_PER_TEST`).
        lm_steps: iterations of the Levenberg–Marquardt phase (every sample).
        learning_rate: Adam's initial step in θ (cosine-decayed to 5 %).
        seed: of the Latin hypercube of starts.
        batch_starts: run the starts this many at a time (default: all at
            once); the last batch is padded with copies of its last start.
        checkpoint: a folder for the fit's state: each finished batch is
            saved there at once (atomically) and recorded in a
            :class:`jaxchain.resume.ResumeState` (``state.json``, fingerprinted by the prepared
            data and every setting), and a fit started again with the same data and settings
            computes only the batches that are missing, with the same result as an uninterrupted
            fit.  A folder holding another fit's state is refused
            (:class:`jaxchain.resume.StaleStateError`, naming what differs).
        restart: discard the state in ``checkpoint`` and start over.
        progress: called as ``progress(batches_done, batches)`` after each batch.

    Returns:
        The best start's parameters with standard deviations, correlations and RMSE.
        With a checkpoint, ``fit_time_s`` counts only the batches computed by this call.
    """
    if not isinstance(data, HysteresisData):
        data = load_hysteresis(data)
    problem = HysteresisProblem.build(data, smoothing, guess)
    theta0 = start_points(starts, spread, seed)
    size = starts if batch_starts is None else max(1, min(int(batch_starts), starts))
    batches = -(-starts // size)
    settings = {"starts": starts, "smoothing": smoothing, "spread": spread, "adam_steps": adam_steps,
                "lm_steps": lm_steps, "learning_rate": learning_rate, "seed": seed, "batch_starts": size}
    folder = None if checkpoint is None else Path(checkpoint)
    state, done = _open_checkpoint(folder, problem, settings, batches, restart) if folder else (None, set())
    stride = max(1, round(problem.time_s.shape[1] / ADAM_SAMPLES_PER_TEST))
    results: dict[int, dict[str, np.ndarray]] = {}
    compile_time = fit_time = fit_cpu = 0.0
    with jax.enable_x64(True):
        coarse, full = (tuple(jnp.asarray(a) for a in problem.arrays(k)) for k in (stride, 1))
        solve = None
        for i in range(batches):
            if i in done and folder is not None:
                with np.load(folder / f"batch_{i:05d}.npz") as z:
                    results[i] = {k: z[k] for k in z.files}
                continue
            part = theta0[i * size:(i + 1) * size]
            padded = np.concatenate([part, np.repeat(part[-1:], size - len(part), axis=0)])
            args = (spread_over_devices(padded), jnp.float64(learning_rate), coarse, full)
            if solve is None:
                tic = time.perf_counter()
                solve = _solve.lower(*args, adam_steps=adam_steps, lm_steps=lm_steps).compile()
                compile_time = time.perf_counter() - tic
            tic, cpu = time.perf_counter(), time.process_time()
            theta, cost, adam_mse, r, jac = jax.block_until_ready(solve(*args))
            fit_time += time.perf_counter() - tic
            fit_cpu += time.process_time() - cpu
            n = len(part)
            results[i] = {"theta": np.asarray(theta)[:n], "cost": np.asarray(cost)[:n],
                          "adam_mse": np.asarray(adam_mse)[:n], "r": np.asarray(r), "jac": np.asarray(jac)}
            if folder is not None and state is not None:
                write_npz_atomic(folder / f"batch_{i:05d}.npz", **results[i])
                state["batches"] = sorted(set(state.get("batches", [])) | {i})
            if progress is not None:
                progress(i + 1, batches)
    theta = np.concatenate([results[i]["theta"] for i in range(batches)])
    cost = np.concatenate([results[i]["cost"] for i in range(batches)])
    adam_mse = np.concatenate([results[i]["adam_mse"] for i in range(batches)])
    best = int(np.argmin(cost))
    if not np.isfinite(cost[best]):
        raise RuntimeError("every start of the hysteresis fit diverged")
    holder = results[best // size]  # the batch of the best start holds its residuals and Jacobian
    return _result(problem, theta[best], holder["r"], holder["jac"], cost / problem.n_samples, adam_mse,
                   compile_time, fit_time, fit_cpu)


def _result(
    problem: HysteresisProblem, theta: np.ndarray, r: np.ndarray, jac_theta: np.ndarray,
    start_losses: np.ndarray, adam_losses: np.ndarray, compile_time: float, fit_time: float, fit_cpu: float,
) -> HysteresisFit:
    """Statistics of the optimum θ (5,) from its residuals r (M,) and ∂r/∂θ (M, 5)."""
    values = problem.reference_si * np.exp(theta)
    n = problem.n_samples
    fisher = gauss_newton_covariance(jac_theta, float(r @ r), n) * np.outer(values, values)  # θ → p = p_ref·e^θ
    cov = cluster_robust_covariance(jac_theta, r, ramp_clusters(problem)) * np.outer(values, values)
    std = np.sqrt(np.diag(cov))
    per_test = r.reshape(problem.mask.shape)
    counts = problem.mask.sum(axis=1)
    fitted = per_test + problem.force_N  # residual = model − measured
    return HysteresisFit(
        params=problem.params(theta),
        std=ZenerParams(*(float(s) for s in std)),
        correlations=cov / np.outer(std, std),
        rmse_N=float(np.sqrt(r @ r / n)),
        per_test_rmse_N={
            t.test_id: float(np.sqrt(np.sum(per_test[i] ** 2) / counts[i])) for i, t in enumerate(problem.data.tests)
        },
        loss_N2=float(r @ r / n),
        start_losses_N2=start_losses,
        adam_losses_N2=adam_losses,
        problem=problem,
        fitted_force_N=tuple(fitted[i, : t.n_samples] for i, t in enumerate(problem.data.tests)),
        compile_time_s=compile_time,
        fit_time_s=fit_time,
        fit_cpu_time_s=fit_cpu,
        fisher_std=ZenerParams(*(float(s) for s in np.sqrt(np.diag(fisher)))),
    )


def write_hysteresis_fit(fit: HysteresisFit, out_dir: str | Path) -> tuple[Path, Path]:
    """Write OUT/hysteresis_fit.json and OUT/hysteresis_fit.png, each atomically.

    Returns:
        The paths of the JSON file and the figure.
    """
    out_dir = Path(out_dir)
    json_path, png_path = out_dir / "hysteresis_fit.json", out_dir / "hysteresis_fit.png"
    save_figure_atomic(fit.figure(), png_path, dpi=110)
    write_json_atomic(fit.to_json_dict(), json_path)
    return json_path, png_path

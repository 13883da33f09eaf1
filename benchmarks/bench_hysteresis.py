"""The hysteresis fit (p1–p5) in JAX beside scipy.optimize.least_squares, from the same starts.

    python benchmarks/bench_hysteresis.py [DIR] [--starts 64]
    python benchmarks/bench_hysteresis.py --synthetic         # recovery from the virtual testing machine
    python benchmarks/bench_hysteresis.py --smoothing-study   # effect of the displacement smoothing
    python benchmarks/bench_hysteresis.py --fisher-check --starts 8   # are the stated std honest?
    python benchmarks/bench_hysteresis.py --integrator-study  # zener_step per sample vs force_step

DIR defaults to ../shared/data/rig-baseline beside this clone.  Both methods
solve the same problem (:class:`fitting.hysteresis.HysteresisProblem`: the same
residuals, parametrisation θ and bounds |θ| ≤ 12) from the same starts; scipy
gets the same exact forward-mode Jacobian, so the comparison is of the
optimisers.  Times are wall times with compilation apart (min of one run each);
the jax, jaxlib and scipy versions, the CPU and the load average (the machine
may be shared) are printed with them.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import scipy
from scipy.optimize import least_squares

from fitting import fit_hysteresis, load_hysteresis, virtual_tensile_test
from fitting.hysteresis import PARAMETERS, THETA_BOUND, HysteresisProblem, start_points
from fitting.hysteresis_data import HysteresisData
from fitting.tensile import SMOOTHING_METHODS, drive_displacement, element_strain, sample_force
from jaxchain.material import zener_step
from jaxchain.params import ZenerParams, load_params

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "data" / "rig-baseline"

SYNTHETIC_TRUTH = ZenerParams.from_paper_units(900.0, 3000.0, 700.0, 2.0, 1.0)
"""Known parameters of the synthetic tests (deliberately not rig-baseline's)."""

SYNTHETIC_TESTS = (  # rate mm/s, f_max N, sample interval s: the example's nine tests
    (0.05, 200.0, 0.01), (0.05, 500.0, 0.02), (0.05, 1000.0, 0.05),
    (0.5, 200.0, 5e-4), (0.5, 500.0, 2e-3), (0.5, 1000.0, 2e-3),
    (5.0, 200.0, 1e-4), (5.0, 500.0, 2e-4), (5.0, 1000.0, 2e-4),
)


def _environment() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, scipy {scipy.__version__}, numpy {np.__version__}; "
            f"{cpu}, {os.cpu_count()} cores, load average {load}")


def _synthetic_data(truth: ZenerParams, displacement_noise_m: float = 2e-6, seed: int = 0) -> HysteresisData:
    """Nine tests like the example's from the virtual testing machine; force noise 1 N as in the example."""
    tests = tuple(
        virtual_tensile_test(truth, 3, rate * 1e-3, 20.0, f_max, dt, cycles=5, force_noise_N=1.0,
                             displacement_noise_m=displacement_noise_m, seed=seed + k)
        for k, (rate, f_max, dt) in enumerate(SYNTHETIC_TESTS)
    )
    return HysteresisData(tests=tests, sample_links=3)


def _paper(mat: ZenerParams) -> list[float]:
    return [float(v) for v in mat.to_paper_units().values()]


def _row(name: str, loss: float, params: list[float], at_best: str, wall: float, cpu: float, compile_s: float) -> str:
    values = " | ".join(f"{v:.5g}" for v in params)
    times = f"{wall:.1f} | {cpu:.1f} | {compile_s:.1f}"
    return f"| {name} | {loss:.6f} | {np.sqrt(loss):.4f} | {values} | {at_best} | {times} |"


def _scipy_fit(problem: HysteresisProblem, theta0: np.ndarray) -> tuple:
    """least_squares (trf) from every start; (θ of the best, losses per start, wall, CPU, compile, evaluations)."""
    tic = time.perf_counter()
    problem.residuals_and_jacobian(theta0[0])  # compiles both jitted functions
    problem.residuals(theta0[0])
    compile_s = time.perf_counter() - tic
    thetas, losses, evaluations = [], [], 0
    tic, cpu = time.perf_counter(), time.process_time()
    for x0 in theta0:
        res = least_squares(problem.residuals, x0, jac=lambda th: problem.residuals_and_jacobian(th)[1],
                            bounds=(-THETA_BOUND, THETA_BOUND), method="trf")
        thetas.append(res.x)
        losses.append(float(res.fun @ res.fun) / problem.n_samples)
        evaluations += res.nfev + (res.njev or 0)
    wall, cpu = time.perf_counter() - tic, time.process_time() - cpu
    losses = np.array(losses)
    return thetas[int(np.argmin(losses))], losses, wall, cpu, compile_s, evaluations


def compare(data: HysteresisData, starts: int, truth: ZenerParams | None) -> None:
    """The peer table: JAX (Adam + LM, vmapped starts) and scipy least_squares."""
    tic = time.perf_counter()
    fit = fit_hysteresis(data, starts=starts)
    end_to_end = time.perf_counter() - tic - fit.compile_time_s
    problem = fit.problem
    theta0 = start_points(starts)
    best_theta, losses, scipy_wall, scipy_cpu, scipy_compile, evaluations = _scipy_fit(problem, theta0)
    scipy_loss = problem.loss(best_theta)
    scipy_at_best = int(np.sum(losses <= scipy_loss * (1 + 1e-6)))
    header = " | ".join(f"{p} ({u})" for p, u in zip(PARAMETERS, ("N/mm", "N/mm", "N·s/mm", "1/mm", "s/mm")))
    print(f"\n{len(data.tests)} tests, {problem.n_samples} samples, {starts} starts, smoothing {problem.smoothing!r}")
    print(f"| method | loss (N²) | RMSE (N) | {header} | starts at best | wall (s) | CPU (s) | compile (s) |")
    print("|---" * 11 + "|")
    print(_row("JAX: Adam + Levenberg–Marquardt, vmapped", fit.loss_N2, _paper(fit.params),
               f"{fit.starts_at_best}/{starts}", fit.fit_time_s, fit.fit_cpu_time_s, fit.compile_time_s))
    print(_row(f"scipy least_squares (trf, exact Jacobian), {evaluations} evaluations", scipy_loss,
               _paper(problem.params(best_theta)), f"{scipy_at_best}/{starts}", scipy_wall, scipy_cpu, scipy_compile))
    if truth is not None:
        truth_loss = problem.loss(problem.theta(truth))
        print(f"| truth | {truth_loss:.6f} | {np.sqrt(truth_loss):.4f} | "
              + " | ".join(f"{v:.5g}" for v in _paper(truth)) + " | | | | |")
    verdict = "equal or lower" if fit.loss_N2 <= scipy_loss * (1 + 1e-9) else "HIGHER"
    print(f"\nJAX loss is {verdict} than scipy's ({fit.loss_N2:.9g} vs {scipy_loss:.9g} N²); "
          f"time ratio scipy/JAX = {scipy_wall / fit.fit_time_s:.2f} (wall), "
          f"{scipy_cpu / fit.fit_cpu_time_s:.2f} (CPU)")
    print(f"fit_hysteresis end to end, compilation apart (displacement smoothing, fit, statistics): {end_to_end:.1f} s")
    print("std (ramp clusters):", ", ".join(f"{n} {e['std']:.3g} {e['unit']}" for n, e in fit.paper_units().items()))
    print("per-test RMSE (N):", ", ".join(f"{k} {v:.3f}" for k, v in fit.per_test_rmse_N.items()))


def recovery(data: HysteresisData, starts: int, truth: ZenerParams, label: str) -> None:
    """Fitted against known parameters: deviation in %, in the reported (ramp-cluster) std and in the Fisher std."""
    fit = fit_hysteresis(data, starts=starts)
    print(f"\n{label}: RMSE {fit.rmse_N:.4f} N, {fit.starts_at_best}/{starts} starts at best, "
          f"fit {fit.fit_time_s:.1f} s + compile {fit.compile_time_s:.1f} s")
    print("| parameter | truth | fitted | std | deviation (%) | deviation (std) | Fisher std "
          "| deviation (Fisher std) |")
    print("|---|---|---|---|---|---|---|---|")
    for (name, entry), true in zip(fit.paper_units().items(), _paper(truth)):
        dev = entry["value"] - true
        print(f"| {name} ({entry['unit']}) | {true:.5g} | {entry['value']:.5g} | {entry['std']:.3g} | "
              f"{100 * dev / true:+.3f} | {dev / entry['std']:+.2f} | {entry['std_fisher']:.3g} | "
              f"{dev / entry['std_fisher']:+.2f} |")


def fisher_check(truth: ZenerParams, starts: int) -> None:
    """Deviations from the truth in units of the stated std, with and without displacement noise."""
    print(f"\nFisher check, truth {_paper(truth)}, {starts} starts: deviation / std")
    print("| displacement noise | seed | RMSE (N) | " + " | ".join(PARAMETERS) + " |")
    print("|---" * 8 + "|")
    for noise in (2e-6, 0.0):
        for seed in (0, 100):
            fit = fit_hysteresis(_synthetic_data(truth, noise, seed), starts=starts)
            cells = [f"{(e['value'] - t) / e['std']:+.1f}" for e, t in zip(fit.paper_units().values(), _paper(truth))]
            print(f"| {noise * 1e6:g} µm | {seed} | {fit.rmse_N:.4f} | " + " | ".join(cells) + " |")


def _plain_force(mat: ZenerParams, time_s: np.ndarray, disp_m: np.ndarray, links: int, substeps: int) -> np.ndarray:
    """Force with one bare ``zener_step`` per sub-step (coefficients frozen), at the samples, shape (n,)."""
    fine = np.interp(np.arange((time_s.size - 1) * substeps + 1) / substeps, np.arange(time_s.size), time_s)
    with jax.enable_x64(True):
        strain = element_strain(jnp.asarray(np.interp(fine, time_s, disp_m)), links)

        def step(force, x):
            dt, e_old, e_new = x
            force = zener_step(force, e_old, e_new, dt, mat)
            return force, force

        _, force = jax.lax.scan(step, jnp.float64(0.0), (jnp.diff(jnp.asarray(fine)), strain[:-1], strain[1:]))
        return np.concatenate([[0.0], np.asarray(force)])[::substeps]


def integrator_study(data: HysteresisData, truth: ZenerParams) -> None:
    """RMS force difference from a 512-fold sub-stepped bare zener_step, at the true parameters."""
    print("\nintegrator study at the true parameters, drive: the fitted ramps; RMS difference (N) from 512 sub-steps")
    print("| test | dt (s) | zener_step per sample | 8 sub-steps | 64 sub-steps | force_step (Richardson) |")
    print("|---" * 6 + "|")
    for test in data.tests:
        drive = drive_displacement(test)
        reference = _plain_force(truth, test.time_s, drive, data.sample_links, 512)
        forces = [_plain_force(truth, test.time_s, drive, data.sample_links, m) for m in (1, 8, 64)]
        forces.append(sample_force(truth, test.time_s, drive, data.sample_links))
        cells = [f"{np.sqrt(np.mean((f - reference) ** 2)):.4f}" for f in forces]
        print(f"| {test.test_id} | {test.time_s[1] - test.time_s[0]:.2g} | " + " | ".join(cells) + " |")


def smoothing_study(data: HysteresisData, starts: int, truth: ZenerParams | None) -> None:
    """The recovered parameters and RMSE for each way of preparing the displacement."""
    print(f"\nsmoothing study, {starts} starts")
    print("| smoothing | RMSE (N) | " + " | ".join(PARAMETERS) + " |")
    print("|---" * 7 + "|")
    for method in SMOOTHING_METHODS:
        fit = fit_hysteresis(data, starts=starts, smoothing=method)
        values = _paper(fit.params)
        if truth is None:
            cells = [f"{v:.5g}" for v in values]
        else:
            cells = [f"{v:.5g} ({100 * (v / t - 1):+.2f} %)" for v, t in zip(values, _paper(truth))]
        print(f"| {method} | {fit.rmse_N:.4f} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--starts", type=int, default=64)
    parser.add_argument("--synthetic", action="store_true", help="fit the virtual testing machine's nine tests")
    parser.add_argument("--smoothing-study", action="store_true", help="compare the displacement smoothings")
    parser.add_argument("--integrator-study", action="store_true",
                        help="the material law's step per sample against force_step, at truth.toml")
    parser.add_argument("--recovery", action="store_true",
                        help="fit the dataset and compare with its truth.toml (deviations in both std)")
    parser.add_argument("--fisher-check", action="store_true",
                        help="synthetic tests with the dataset's truth.toml: deviations in units of the stated std")
    args = parser.parse_args()
    print(_environment())
    if args.synthetic:
        recovery(_synthetic_data(SYNTHETIC_TRUTH), args.starts, SYNTHETIC_TRUTH,
                 "synthetic nine tests (force σ 1 N, displacement σ 2 µm)")
        return
    truth_file = args.dataset / "truth.toml"
    truth = load_params(truth_file).material if truth_file.exists() else None
    if (args.fisher_check or args.integrator_study or args.recovery) and truth is None:
        raise SystemExit(f"--fisher-check, --integrator-study and --recovery need {truth_file}")
    if args.fisher_check:
        fisher_check(truth, args.starts)
        return
    data = load_hysteresis(args.dataset)
    if args.recovery:
        recovery(data, args.starts, truth, str(args.dataset))
    elif args.integrator_study:
        integrator_study(data, truth)
    elif args.smoothing_study:
        smoothing_study(data, args.starts, truth)
    else:
        compare(data, args.starts, truth)


if __name__ == "__main__":
    main()

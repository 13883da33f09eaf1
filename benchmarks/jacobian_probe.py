"""Forward-mode tangents against central differences of the spectral residuals, per run (not CI).

At a dataset's truth (truth.toml and hidden.toml), on one rail's runs at or above ``--fit-speed-from``
with the analysis model (``--segment-links``), it prints for every run the largest |∂r/∂z| of each
unknown by ``jax.jacfwd`` and by central differences over ±h in the scaled unknowns z = θ/scale
(``--steps``), in dB per scaled unit. Where the two differ by orders of magnitude the tangent of the
trajectory, not the spectrum, is what forward mode measures (docs/friction.md, *Why the fits'
Jacobian is a secant*).

    python3 benchmarks/jacobian_probe.py --data /work/shared/data/rig-example --rail A \
        --unknowns mu0 ripple_amplitude
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from fitting.close_loop_candidates import RunModel
from fitting.close_loop_result import load_truth
from fitting.friction import RailSimulator, prepare_rail, scaled_residuals, scaled_spectral_residuals
from jaxchain.rig import load_dataset
from jaxchain.simulate import cached_model


def forward_jacobian(sim: RailSimulator) -> callable:
    """z (k,) → ∂r/∂z (R, k) by ``jax.jacfwd`` (k tangents along the scan), in the simulator's precision."""
    dtype, context = sim.precision()
    jac = jax.jit(jax.jacfwd(lambda z: scaled_spectral_residuals(sim, z[None])[0]))

    def on_host(z):
        with context:
            return np.asarray(jac(jnp.asarray(z, dtype)), float)

    return on_host


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder with truth.toml (and hidden.toml)")
    ap.add_argument("--rail", default="A")
    ap.add_argument("--unknowns", nargs="+", default=["mu0", "G_s_per_m", "H_m_per_N"],
                    help="friction names and/or EffectParams fields of hidden.toml's effects")
    ap.add_argument("--segment-links", type=int, default=4)
    ap.add_argument("--run-in", type=float, default=20.0, help="s")
    ap.add_argument("--fit-speed-from", type=float, default=0.15, help="m/s")
    ap.add_argument("--steps", type=float, nargs="+", default=[0.01, 0.03, 0.1])
    ap.add_argument("--float64", action="store_true")
    args = ap.parse_args(argv)

    ds = load_dataset(args.data)
    truth = load_truth(ds.path, {r.rail for r in ds.runs}, ds.rig.pitch_m)
    friction = dict(zip(("mu0", "G_s_per_m", "H_m_per_N"), truth.friction[args.rail]))
    data = prepare_rail(ds, args.rail, args.run_in, (0.5, 100.0))
    data = data.subset(np.array([r.speed_m_s >= args.fit_speed_from for r in data.runs]))
    names = tuple(args.unknowns)
    fx = [n for n in names if n not in friction]
    current = RunModel(truth.material, truth.drive, {args.rail: truth.friction[args.rail]}, truth.effects,
                       truth.effect_params)
    spec = current.spec(args.rail, names)
    theta = np.array([friction[n] if n in friction else getattr(truth.effect_params, n) for n in names])
    sim = RailSimulator(cached_model(ds.rig, args.segment_links), data, spec, np.stack([theta * 1.5, theta / 1.5]),
                        float64=args.float64)
    z = theta / spec.scale
    runs, bins = len(data.runs), -1
    forward = forward_jacobian(sim)(z).reshape(runs, bins, len(names))
    print(f"{ds.path.name} rail {args.rail}, K = {args.segment_links}, dt = {sim.dt_s:.3g} s, "
          f"{'float64' if args.float64 else 'float32'}; unknowns {names} "
          f"(effect parameters among them: {sorted(fx) or '–'})")
    secants = {}
    for h in args.steps:
        _, jac = scaled_residuals(sim, step=h)
        secants[h] = jac(z[None])[0].reshape(runs, bins, len(names))
    head = "run".ljust(20) + "".join(f"{'jacfwd ' + n:>26}" for n in names) + "".join(
        f"{f'±{h:g} ' + n:>26}" for h in args.steps for n in names)
    print(head)
    for i, r in enumerate(data.runs):
        cells = [np.abs(forward[i, :, j]).max() for j in range(len(names))]
        cells += [np.abs(secants[h][i, :, j]).max() for h in args.steps for j in range(len(names))]
        print(r.run_id.ljust(20) + "".join(f"{c:>26.3g}" for c in cells))


if __name__ == "__main__":
    main()

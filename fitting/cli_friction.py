"""``jaxchain fit-friction DIR --out OUT``: the friction characteristic of each rail from the runs' spectra."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def material_from_hysteresis_fit(path: Path):
    """(ZenerParams, their stds {field: SI}) from a hysteresis_fit.json (values in the paper's units; a
    missing or non-finite std is left out)."""
    from jaxchain.errors import DatasetError
    from jaxchain.params import ZenerParams

    try:
        doc = json.loads(Path(path).read_text())
        p = doc["params"]
        names = ("p1", "p2", "p3", "p4", "p5")
        material = ZenerParams.from_paper_units(*(float(p[k]["value"]) for k in names))
        std = ZenerParams.from_paper_units(*(float(p[k].get("std", "nan")) for k in names))
        return material, {k: v for k, v in vars(std).items() if math.isfinite(v) and v > 0}
    except FileNotFoundError:
        raise DatasetError(path, None, "file not found") from None
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
        raise DatasetError(path, "params", f"expected a hysteresis_fit.json with params p1…p5 ({exc})") from None


def register(sub) -> None:
    p = sub.add_parser("fit-friction", help="fit μ0, G, H of each rail to the runs' acceleration spectra",
                       description=__doc__)
    p.add_argument("dataset", type=Path, help="dataset folder with runs.csv, runs/ and friction.csv")
    p.add_argument("--out", type=Path, required=True, help="output folder (friction_fit.json, figures)")
    p.add_argument("--hysteresis-fit", type=Path, default=None, help="hysteresis_fit.json for the material")
    p.add_argument("--params", type=Path, default=None, help="params.toml for material and drive (default: built-in)")
    p.add_argument("--segment-links", type=int, default=4,
                   help="links per segment of the coarse model: start grid and first iterations (default 4)")
    p.add_argument("--rails", nargs="*", default=None, help="rails to fit (default: all)")
    p.add_argument("--run-in", type=float, default=20.0, help="run-in left out of the spectra, s")
    p.add_argument("--starts", type=int, default=5,
                   help="start grid of N×N (μ0, G) points around friction.csv, simulated at once")
    p.add_argument("--descents", type=int, default=1, help="Levenberg–Marquardt descents from the best starts")
    p.add_argument("--fit-speed-from", type=float, default=0.15,
                   help="gradient fit on the runs at this speed and above, m/s (errors reported for all)")
    p.add_argument("--iterations", type=int, default=3,
                   help="Levenberg–Marquardt iterations on the coarse model (--segment-links)")
    p.add_argument("--fine-segment-links", type=int, default=1,
                   help="links per segment of the fine model that reports the parameters, at its converged time "
                        "step (default 1, the full chain; 0: no fine stage, the coarse model reports)")
    p.add_argument("--fine-iterations", type=int, default=12,
                   help="at most this many iterations on the fine model (Broyden updates, a fresh fine Jacobian "
                        "every 3 and after a refused step; stopped earlier once the steps are negligible)")
    p.add_argument("--fine-starts", type=int, default=3,
                   help="best start-grid points scored on the fine model beside the coarse optimum; the fine "
                        "descent starts from the best of them")
    p.add_argument("--no-compare", action="store_true",
                   help="skip the comparison across models and steps at the fitted parameters")
    p.add_argument("--no-joint-material", action="store_true",
                   help="with --hysteresis-fit: hold p1–p5 at its values (their stds still widen the friction's) "
                        "instead of fitting those the friction is coupled to with it, the hysteresis fit as prior")
    p.add_argument("--prior-weight", type=float, default=0.0, help="weight of friction.csv as a prior")
    p.add_argument("--restart", action="store_true",
                   help="discard the saved states in OUT and start over (a state of other inputs or settings "
                        "is refused otherwise)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from jaxchain.devices import ensure_host_devices

    ensure_host_devices()  # one JAX CPU device per core, before JAX starts its backend
    from jaxchain.io import save_figure_atomic, write_csv_atomic, write_json_atomic
    from jaxchain.params import load_params
    from jaxchain.resume import StaleStateError
    from jaxchain.rig import load_dataset
    from jaxchain.simulate import cached_model

    from .friction import fit_friction
    from .friction_figures import friction_figures, loss_landscape_figure

    ds = load_dataset(args.dataset)  # validate everything before anything is written
    pset = load_params(args.params)
    material, material_std = (material_from_hysteresis_fit(args.hysteresis_fit) if args.hysteresis_fit
                              else (pset.material, None))
    model = cached_model(ds.rig, args.segment_links)
    fine = cached_model(ds.rig, args.fine_segment_links) if args.fine_segment_links else None
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        fit = fit_friction(ds, material, pset.drive, model, rails=args.rails, run_in_s=args.run_in,
                           starts=args.starts, descents=args.descents, iterations=args.iterations,
                           fit_speed_from_m_s=args.fit_speed_from, prior_weight=args.prior_weight,
                           fine_model=fine, fine_iterations=args.fine_iterations, fine_starts=args.fine_starts,
                           compare=not args.no_compare, material_std=material_std,
                           joint_material=not args.no_joint_material,
                           state_dir=args.out, restart=args.restart)
    except StaleStateError as exc:
        print(f"jaxchain fit-friction: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(fit.to_json(), args.out / "friction_fit.json")
    if fit.fidelity is not None:
        write_csv_atomic(fit.fidelity, args.out / "friction_fidelity.csv")
    fig_s, fig_m = friction_figures(fit, ds)
    save_figure_atomic(fig_s, args.out / "friction_spectra.png")
    save_figure_atomic(fig_m, args.out / "friction_mu.png")
    if fit.landscape:
        save_figure_atomic(loss_landscape_figure(fit), args.out / "friction_loss.png")
    for rail, r in fit.rails.items():
        print(f"rail {rail}: μ0 = {r['mu0']:.4f} ± {r['std']['mu0']:.4f}, G = {r['G_s_per_m']:.4f} ± "
              f"{r['std']['G_s_per_m']:.4f} s/m, H = {r['H_m_per_N']:.3g} m/N  "
              f"({r['method']}, {fit.seconds[rail]:.0f} s)")
        if "fidelity" in r:
            f = r["fidelity"]
            diff = ", ".join(f"{k} {v:+.3g}" for k, v in f["coarse_minus_fine"].items())
            print(f"  reported by {f['reporting_model']} ({f['step']['reason']}); coarse {f['coarse_model']} "
                  f"minus fine: {diff} (a difference, not the answer)")
            for name, v in (f.get("joint_material") or {}).get("values", {}).items():
                print(f"  fitted with the friction: {name} = {v['joint']:.6g} ± {v['joint_std']:.3g} "
                      f"(hysteresis fit {v['hysteresis']:.6g} ± {v['std']:.3g}, the prior)")
    e = fit.spectral_error_db
    print(f"spectral error: {e['before']:.2f} dB with friction.csv, {e['after']:.2f} dB fitted; "
          f"wrote {args.out / 'friction_fit.json'}")
    for f in args.out.glob(".friction_*_state.json"):  # a finished fit needs no resume state
        f.unlink()
    return 0

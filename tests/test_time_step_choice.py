"""``simulate``, ``ensemble`` and sweeps take the converged step by default, and say which step they used."""

import json

import numpy as np
import pandas as pd
import pytest

from jaxchain import convergence as conv
from jaxchain import load_params, load_rig
from jaxchain.cli import main
from jaxchain.convergence import PROBE_RUN_IN, TOLERANCE, probe_variants, record_statistics
from jaxchain.ensemble import ensemble, variant_params
from jaxchain.errors import DatasetError, InputError
from jaxchain.simulate import cached_model, choose_time_step, simulate
from jaxchain.sweep import load_sweep_config, run_sweep

RIG = load_rig()
PSET = load_params()
FS = RIG.sample_rate_hz


def _statistics(res, run_in_s):
    return record_statistics(res.record.accel_m_s2.to_numpy()[:, None], FS, run_in_s)


def _moved_beyond_noise(coarse, fine) -> np.ndarray:
    """Which statistics moved by ≥ TOLERANCE between two runs, beyond twice their combined standard error."""
    (a, ea), (b, eb) = coarse, fine
    return (np.abs(a - b) > 2 * np.hypot(ea, eb)) & (np.abs(a - b) >= TOLERANCE * b)


def test_simulate_default_step_is_converged_on_a_stick_slip_run(monkeypatch):
    # rail B falls with speed (G < 0): the run sticks and slips, and its statistics depend on the step
    duration = 10.0
    kw = dict(speed_m_s=0.15, load_kg=50.0, rail="B", duration_s=duration, segment_links=10, progress=False)
    res = simulate(**kw)
    step = res.time_step
    stable = choose_time_step(res.model, PSET.for_run(0.15, 50.0, "B", RIG.teeth))[0]
    assert step.rule == "converged" and step.convergence is not None and step.convergence.converged
    assert res.dt_s == step.dt_s and step.stability_dt_s == stable and f"dt = {res.dt_s:.3g} s" in step.reason
    run_in = PROBE_RUN_IN * duration
    half = simulate(**kw, time_step=res.dt_s / 2)
    assert half.time_step.rule == "given" and half.dt_s == pytest.approx(res.dt_s / 2)
    assert not _moved_beyond_noise(_statistics(res, run_in), _statistics(half, run_in)).any()
    if res.dt_s < stable:  # the stability step was refused: its halving moved a statistic beyond the noise
        at_stable = simulate(**kw, time_step="stable")
        assert at_stable.dt_s == stable and at_stable.time_step.convergence is None
        assert _moved_beyond_noise(_statistics(at_stable, run_in),
                                   _statistics(simulate(**kw, time_step=stable / 2), run_in)).any()

    def no_probe(*args, **kwargs):
        raise AssertionError("probed again")

    monkeypatch.setattr(conv, "converged_time_step", no_probe)
    assert simulate(**kw).dt_s == res.dt_s  # the probe of this configuration is cached


def test_the_stability_step_where_asked_or_where_the_run_is_too_short_to_check():
    kw = dict(speed_m_s=0.2, load_kg=50.0, rail="A", duration_s=0.2, segment_links=90, progress=False)
    stable = choose_time_step(cached_model(RIG, 90), PSET.for_run(0.2, 50.0, "A", RIG.teeth))[0]
    asked = simulate(**kw, time_step="stable")
    short = simulate(**kw)
    assert asked.dt_s == short.dt_s == stable
    assert asked.time_step.rule == "stable" and short.time_step.rule == "converged"
    assert "too short" in short.time_step.reason and short.time_step.convergence is None
    with pytest.raises(InputError, match=r"^time_step: expected 'converged' or 'stable' or a step in s, got 'fine'"):
        simulate(**kw, time_step="fine")


def test_an_ensemble_probes_the_variants_that_bound_it():
    variants = pd.DataFrame({"speed_m_s": [0.10, 0.20, 0.10, 0.15, 0.12], "rail": ["A", "A", "A", "B", "B"],
                             "stiffness_scale": [1.0, 1.0, 3.0, 1.0, 1.0], "load_kg": [20.0, 20.0, 20.0, 20.0, 80.0]})
    base = {"speed_m_s": 0.1, "load_kg": 20.0, "rail": "A", "teeth": RIG.teeth}
    model = cached_model(RIG, 30)
    # the stiffest (3× the stiffness), the fastest, and of the stick–slip rail (G < 0) its fastest and heaviest
    assert probe_variants(model, variant_params(PSET, base, variants)) == (2, 1, 3, 4)
    res = ensemble(variants, speed_m_s=0.1, load_kg=20.0, duration_s=7.0, run_in_s=3.0, segment_links=30,
                   progress=False)
    step = res.time_step
    assert step.rule == "converged" and step.probe_variants == (2, 1, 3, 4) and "variants 2, 1, 3, 4" in step.reason
    # the stiffest variant bounds the stability step of all; the step used is at most that
    assert step.stability_dt_s == choose_time_step(model, variant_params(PSET, base, variants.iloc[[2]]))[0]
    assert res.dt_s == step.dt_s <= step.stability_dt_s and not res.metrics.diverged.any()


def test_the_cli_prints_which_step_it_used(capsys):
    argv = ["simulate", "--speed", "0.2", "--load", "50", "--duration", "0.1", "--segment-links", "90"]
    assert main(argv + ["--time-step", "stable"]) == 0
    assert "time step (stable): dt = " in capsys.readouterr().out
    assert main(argv) == 0
    assert "time step (converged): dt = " in capsys.readouterr().out


def test_a_sweep_saves_which_step_it_used_and_refuses_an_unknown_rule(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text('[run]\nduration_s = 0.5\nrun_in_s = 0.2\nsegment_links = 90\ntime_step = "stable"\n'
                   "[grid]\nspeed_m_s = [0.1, 0.2]\n")
    metrics = run_sweep(cfg, tmp_path / "out", progress=False)
    saved = json.loads((tmp_path / "out" / "manifest.json").read_text())["data"]
    base = {"speed_m_s": 0.22, "load_kg": 50.0, "rail": "A", "teeth": RIG.teeth}
    rows = pd.DataFrame({"speed_m_s": [0.1, 0.2]})
    stable = choose_time_step(cached_model(RIG, 90), variant_params(PSET, base, rows))
    assert metrics.attrs["time_step"]["rule"] == "stable" == saved["time_step"]["rule"]
    assert saved["dt_s"] == saved["time_step"]["dt_s"] == stable[0]
    cfg.write_text(cfg.read_text().replace('"stable"', '"fine"'))
    with pytest.raises(DatasetError, match=r"\[run\] time_step.*'converged' or 'stable'"):
        load_sweep_config(cfg)

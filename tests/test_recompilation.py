"""A new parameter value never recompiles: not where it needs another time step, nor where it flips the Zener
update between its series and exact φ-functions (the step is a traced value, jaxchain.stepper.TimeStep).

Compilations are counted with ``jax.monitoring``: every trace of a Python function to a jaxpr (a jit cache
miss) and every XLA compilation, of any function, reports an event. Unlike a jitted function's cache size
this also sees a new jit object, a retraced ``lax.cond`` branch or a compilation hidden by the persistent
cache (a trace still happens), and it needs no monkeypatching.
"""

import contextlib
import dataclasses

import jax
import numpy as np
import pandas as pd

from jaxchain import build_model, load_params, load_rig
from jaxchain.ensemble import run_ensemble, variant_params
from jaxchain.params import DriveParams, FrictionParams
from jaxchain.rig import Run
from jaxchain.simulate import choose_time_step, run_model
from jaxchain.stepper import relaxation_is_small

COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration")
RIG = load_rig()
PSET = load_params()
BASE = {"speed_m_s": 0.15, "load_kg": 20.0, "rail": "A", "teeth": 12}


@contextlib.contextmanager
def compilations():
    """The names of the trace and compile events in the block (a list that fills as they come)."""
    seen: list[str] = []

    def listen(event, duration_s, **kwargs):
        if event in COMPILE_EVENTS:
            seen.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_the_counter_sees_a_compilation():
    with compilations() as seen:
        jax.jit(lambda x: x * 3.0 + 1.0)(np.arange(7.0))
    assert set(seen) == set(COMPILE_EVENTS)


def _step(model, p):
    h, M, _ = choose_time_step(model, p)
    return M, relaxation_is_small(p, h)


def test_simulate_compiles_once_for_new_stiffness_relaxation_speed_load_teeth_and_friction():
    model = build_model(RIG, 10)
    base = PSET.for_run(0.15, 20.0, "A", 12)
    stiff = dataclasses.replace(base, stiffness_scale=8.0)
    fast_relaxing = dataclasses.replace(base, material=dataclasses.replace(base.material, p3_Ns_per_m=1e3))
    others = PSET.for_run(0.27, 45.0, "B", 9)
    others = dataclasses.replace(others, friction=FrictionParams(0.3, 0.1, 3e-4), drive=DriveParams(2.5e6, 300.0))
    # the new values do need another step, and another branch of the Zener update
    assert _step(model, stiff)[0] != _step(model, base)[0]
    assert _step(model, fast_relaxing)[1] != _step(model, base)[1]
    first = run_model(model, base, 0.2, progress=False)
    with compilations() as seen:
        results = [run_model(model, p, 0.2, progress=False) for p in (stiff, fast_relaxing, others)]
    assert seen == []
    assert results[0].dt_s < first.dt_s  # the step is not pinned: the stiffer chain ran a shorter one
    for res in results:
        assert np.isfinite(res.record.drop(columns="time_s").to_numpy()).all()


def test_ensemble_compiles_once_for_new_step_relaxation_and_run_conditions():
    model = build_model(RIG, 10)
    first = run_ensemble(model, variant_params(PSET, BASE, pd.DataFrame({"speed_m_s": [0.1, 0.2]})), 2.5,
                         run_in_s=1.0, progress=False, chunk=2)
    rows = pd.DataFrame({"speed_m_s": [0.12, 0.22], "load_kg": [5.0, 60.0], "teeth": [9.0, 14.0],
                         "mu0": [0.15, 0.3], "stiffness_scale": [8.0, 1.1], "p3_Ns_per_mm": [1.0, 1300.0],
                         "k_D_N_per_m": [1.9e6, 2.1e6]})
    p = variant_params(PSET, BASE, rows)
    assert _step(model, p) != _step(model, variant_params(PSET, BASE, pd.DataFrame({"speed_m_s": [0.1, 0.2]})))
    with compilations() as seen:
        again = run_ensemble(model, p, 2.5, run_in_s=1.0, progress=False, chunk=2)
    assert seen == []
    assert again.dt_s < first.dt_s and not again.metrics.diverged.any()


def test_rail_simulator_compiles_once_for_far_apart_unknowns():
    from fitting.friction import FRICTION_NAMES, ModelSpec, RailRuns, RailSimulator
    from fitting.spectra import SEGMENT_S

    runs = (Run("a", 0.15, 20.0, "A", 12), Run("b", 0.25, 50.0, "A", 12))
    data = RailRuns("A", runs, np.zeros(1), np.zeros((2, 1)), np.zeros(2), np.ones((2, 1)),
                    duration_s=1.0 + SEGMENT_S, run_in_s=1.0)
    spec = ModelSpec(PSET.material, PSET.drive, (0.2, 0.2, 2e-4), names=FRICTION_NAMES)
    theta = np.array([[0.2, 0.2, 2e-4], [0.45, -0.3, 1e-5]])
    sim = RailSimulator(build_model(RIG, 10), data, spec, theta)
    first = np.asarray(sim.psd(theta[:1].astype(np.float32)))
    with compilations() as seen:
        far = np.asarray(sim.psd(theta[1:].astype(np.float32)))
    assert seen == []
    assert np.isfinite(first).all() and np.isfinite(far).all()
    assert not np.allclose(first, far, rtol=0.1)  # the unknowns reached the simulation


def test_a_new_step_with_fields_and_energy_does_not_recompile():
    model = build_model(RIG, 10)
    base = PSET.for_run(0.15, 20.0, "A", 12)
    run_model(model, base, 0.1, field_every=5, energy=True, progress=False)
    with compilations() as seen:
        res = run_model(model, dataclasses.replace(base, stiffness_scale=8.0), 0.1, field_every=5, energy=True,
                        progress=False)
    assert seen == [] and np.isfinite(res.energy["kinetic_J"]).all()

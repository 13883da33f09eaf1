"""The independent references of the stepper: NumPy against JAX, Numba against NumPy, the rational tanh."""

import argparse
import dataclasses

import jax
import numpy as np
import pytest

from jaxchain import build_model, load_params, load_rig
from jaxchain.params import RunConditions
from jaxchain.reference import NumpyStepper, reference_model
from jaxchain.simulate import choose_time_step, run_model

RIG = load_rig()
MODEL = build_model(RIG, 10)          # 54 segments of 10 links
DURATION_S = 1.2                      # through the end of the drive's run-up at 1 s
CHANNELS = ("accel_m_s2", "speed_m_s", "drive_force_N", "inlet_force_N")


def two_variants():
    """Two different runs in one batch: rail A at 0.22 m/s, 50 kg, 12 teeth; 0.15 m/s, 20 kg, 10 teeth."""
    p = load_params().for_run(0.22, 50.0, "A", 12)
    return dataclasses.replace(p, run=RunConditions(np.array([0.22, 0.15]), np.array([50.0, 20.0]),
                                                    np.array([12.0, 10.0])))


@pytest.fixture(scope="module")
def numpy_run():
    p = two_variants()
    h, M, _ = choose_time_step(MODEL, p)
    ns = NumpyStepper(MODEL, p, h, M, np.float64)
    samples = round(DURATION_S * RIG.sample_rate_hz) - 1
    state, rec = ns.advance(ns.initial_state(), samples, fields=True)
    return p, h, M, state, rec


def rel_err(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)


def test_reference_geometry_is_the_models():
    rm = reference_model(MODEL)
    np.testing.assert_allclose(rm.position_m, MODEL.initial_position_m, atol=1e-12)
    assert rm.tracked == MODEL.tracked and rm.ramp == MODEL.layout.ramp


def test_numpy_reference_matches_jax_stepper(numpy_run):
    """The NumPy reference (written from MODEL.md) and the JAX stepper agree to ~1e-6 in float64."""
    p, h, _, _, rec = numpy_run
    with jax.enable_x64(True):
        res = run_model(MODEL, p, DURATION_S, float64=True, field_every=10, progress=False)
    assert res.dt_s == pytest.approx(h, rel=1e-15)
    df = res.record
    for k in CHANNELS:
        jax_values = np.stack([df[df.variant == b][k].to_numpy()[1:] for b in range(2)], axis=1)
        assert jax_values.shape == rec[k].shape
        assert rel_err(rec[k], jax_values) < 1e-6, k
    frames = res.fields["force_N"]                     # samples 10, 20, …
    ours = rec["force_N"][9::10][: len(frames)]
    assert rel_err(ours, frames[: len(ours)]) < 1e-6
    assert rel_err(rec["speed_field_m_s"][9::10][: len(frames)], res.fields["speed_m_s"][: len(ours)]) < 1e-6
    # the run is not trivial: the chain is up to speed and under tension
    assert np.all(rec["speed_m_s"][-1] > 0.1) and np.max(rec["force_N"]) > 50.0


def test_numpy_reference_matches_full_model_laid_out_links_by_variants():
    """The full model (540 links) with 16 variants, state (links, variants): the layout that ensembles, sweeps
    and jaxchain bench run, and where the stepper takes each sample's drive terms as one (steps, variants) array."""
    full = build_model(RIG, 1)
    p = dataclasses.replace(load_params().for_run(0.22, 50.0, "A", 12),
                            run=RunConditions(np.linspace(0.1, 0.3, 16), np.linspace(0.0, 60.0, 16), np.full(16, 12.0)))
    with jax.enable_x64(True):
        res = run_model(full, p, 0.1, float64=True, progress=False)
    h, M, _ = choose_time_step(full, p)
    ns = NumpyStepper(full, p, h, M, np.float64)
    _, rec = ns.advance(ns.initial_state(), len(res.record) // 16 - 1)
    df = res.record
    for k in CHANNELS:
        jax_values = np.stack([df[df.variant == b][k].to_numpy()[1:] for b in range(16)], axis=1)
        assert rel_err(rec[k], jax_values) < 1e-9, k
    assert np.max(np.abs(rec["drive_force_N"])) > 1.0  # the drive pulls: not a run at rest


def test_numpy_reference_matches_jax_with_brake_and_falling_friction():
    """A brake section and rail B (μ falls with speed), the paths the default run does not take."""
    model = brake_model()
    assert model.layout.has_brake
    p = load_params().for_run(0.22, 50.0, "B", 12)
    with jax.enable_x64(True):
        res = run_model(model, p, 0.6, float64=True, progress=False)
    ns = NumpyStepper(model, p, res.dt_s, choose_time_step(model, p)[1], np.float64)
    _, rec = ns.advance(ns.initial_state(), len(res.record) - 1)
    for k in CHANNELS:
        assert rel_err(rec[k][:, 0], res.record[k].to_numpy()[1:]) < 1e-6, k


def test_numpy_float32_stays_close_to_float64(numpy_run):
    p, h, M, _, rec = numpy_run
    ns = NumpyStepper(MODEL, p, h, M, np.float32)
    st, rec32 = ns.advance(ns.initial_state(), rec["speed_m_s"].shape[0])
    assert st.u.dtype == np.float32 and rec32["speed_m_s"].dtype == np.float32
    assert rel_err(rec32["speed_m_s"], rec["speed_m_s"]) < 2e-3
    assert rel_err(rec32["inlet_force_N"], rec["inlet_force_N"]) < 2e-2


@pytest.mark.parametrize("layout", ["variants", "links"])
def test_numba_kernel_matches_numpy_reference(numpy_run, layout):
    """The compiled kernel is the same step (checked with its float64-accurate tanh), in both layouts."""
    pytest.importorskip("numba")
    from jaxchain.reference.numba_stepper import NumbaStepper

    p, h, M, state, rec = numpy_run
    nb = NumbaStepper(MODEL, p, h, M, np.float64, tanh="exp", chunk=1, layout=layout)   # two blocks: both threads
    assert nb.blocks == 2 and nb.layout == layout
    bs = nb.initial_state()
    out = nb.advance(bs, rec["speed_m_s"].shape[0])
    for k in CHANNELS:
        assert rel_err(out[k], rec[k]) < 1e-9, k
    final = nb.to_ref_state(bs)
    assert rel_err(final.force, state.force) < 1e-9
    assert rel_err(final.u, state.u) < 1e-9
    first_bad, _ = nb.first_bad(bs)
    assert np.all(first_bad == -1)


def brake_model():
    """The rig with a brake section on the return strand (the fast path's brake-only stretch)."""
    from jaxchain.rig import Section

    layout = list(RIG.layout)
    layout[0] = Section("straight", "return", 3.0)
    layout.insert(1, Section("brake", "return", 0.6354, force_N=20.0))
    return build_model(dataclasses.replace(RIG, layout=tuple(layout)), 10)


@pytest.mark.parametrize("K", [1, 10, "brake"])
def test_numba_section_stretches_are_the_numpy_blend(K):
    """Where the kernel takes a link to lie inside one stretch for every variant, the NumPy
    reference's blended properties over all the positions it may have are that stretch's values."""
    pytest.importorskip("numba")
    from jaxchain.reference.numba_stepper import _kernel, kernel_source
    from jaxchain.reference.numpy_stepper import layout_properties

    rm = reference_model(brake_model() if K == "brake" else build_model(RIG, K))
    ns = _kernel(kernel_source(rm, np.float64))
    code = np.empty(rm.n, np.int64)
    rng = np.random.default_rng(0)
    fast = 0
    for xlo, spread, ub in ((0.0, 0.0, 0.0), (1.37, 0.05, 0.002), (31.0, 0.6, 0.01), (2.0, 0.1, 0.4)):
        ns["_section_codes"](code, xlo, xlo + spread, ub)
        inside = np.flatnonzero(code >= 0)
        fast += inside.size
        # every position link i may take this step: s0 + [xlo, xhi] + [-ub, ub], edges included
        offsets = np.concatenate([[xlo - ub, xlo + spread + ub], rng.uniform(xlo - ub, xlo + spread + ub, 64)])
        s = np.mod(rm.position_m[inside, None] + offsets, rm.length_m)
        props = layout_properties(rm, s)
        for k, name in enumerate(("rail", "goods", "curv", "drive", "brake")):
            want = np.broadcast_to(props[k], s.shape)
            assert np.all(want == ns["SECV"][code[inside], k][:, None]), name
    assert fast > rm.n   # the fast path is taken
    ns["_section_codes"](code, np.nan, np.nan, 0.0)
    assert np.all(code == -1)


def test_numba_kernel_matches_numpy_with_brake_and_falling_friction():
    """The kernel's brake stretch and rail B (μ falls with speed) against the NumPy reference,
    blocks of 32 variants: the vector loop at its full width and interleave."""
    pytest.importorskip("numba")
    from jaxchain.reference.numba_stepper import NumbaStepper

    model = brake_model()
    B = 64
    p = dataclasses.replace(load_params().for_run(0.22, 50.0, "B", 12),
                            run=RunConditions(np.linspace(0.1, 0.3, B), np.linspace(0.0, 60.0, B), np.full(B, 12.0)))
    h, M, _ = choose_time_step(model, p)
    ns = NumpyStepper(model, p, h, M, np.float64)
    samples = round(0.6 * RIG.sample_rate_hz)
    _, rec = ns.advance(ns.initial_state(), samples)
    nb = NumbaStepper(model, p, h, M, np.float64, tanh="exp", layout="variants")
    assert (nb.C, nb.vectors) == (32, 4)
    out = nb.advance(nb.initial_state(), samples)
    for k in CHANNELS:
        assert rel_err(out[k], rec[k]) < 1e-9, k


def test_rational_tanh_matches_numpy():
    from jaxchain.reference.numba_stepper import rational_tanh

    x = np.concatenate([np.linspace(-12.0, 12.0, 200001), np.geomspace(1e-9, 1e-2, 500)])
    assert np.max(np.abs(rational_tanh(x) - np.tanh(x))) < 1e-6
    small = (np.abs(x) < 0.5) & (x != 0.0)
    assert np.max(np.abs(rational_tanh(x[small]) / np.tanh(x[small]) - 1.0)) < 1e-6
    assert np.all(np.abs(rational_tanh(x)) <= 1.0)


def test_kernel_tanh_and_exp_compiled():
    pytest.importorskip("numba")
    from jaxchain.reference.numba_stepper import kernel_tanh

    x = np.linspace(-12.0, 12.0, 40001)
    for dtype, tol_tanh, tol_exp in ((np.float64, 1e-6, 1e-14), (np.float32, 1e-6, 1e-6)):
        t, e = kernel_tanh(x, dtype, "rational")
        assert t.dtype == dtype
        assert np.max(np.abs(t - np.tanh(x))) < tol_tanh
        assert np.max(np.abs(e / np.exp(-np.abs(x.astype(dtype).astype(float))) - 1.0)) < tol_exp
    t, _ = kernel_tanh(x, np.float64, "exp")
    assert np.max(np.abs(t - np.tanh(x))) < 1e-15


def test_bench_command_line():
    from jaxchain import bench

    parser = argparse.ArgumentParser()
    bench.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "--quick", "--float64", "--json", "out.json"])
    assert args.quick and args.float64 and str(args.json) == "out.json" and args.func is bench._bench
    row = bench.Row(1024, 540, "float32", 2e8, 2.5e8, 1e7, 3.0, 10.0, "chunked", {}, [], [], [], 7e-5, 28)
    assert row.as_dict()["jax_over_numba"] == pytest.approx(0.8)
    assert "1024" in bench.format_table([row])

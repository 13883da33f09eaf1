"""The conveyor simulator against results nobody here wrote: kinematics, statics, energy, stability."""

import dataclasses

import numpy as np
import pytest
from scipy import signal

from jaxchain import (
    DriveParams,
    FrictionParams,
    SimulationDiverged,
    UnstableTimeStepError,
    ZenerParams,
    build_model,
    load_params,
    load_rig,
    natural_frequencies,
)
from jaxchain.drive import reference_travel
from jaxchain.linear import steady_state, stiffness_matrix
from jaxchain.model import GRAVITY_M_S2
from jaxchain.simulate import choose_time_step, run_model

RIG = load_rig()
PARAMS = load_params()


def run_params(speed=0.22, load=50.0, rail="A", teeth=12, **replace):
    p = PARAMS.for_run(speed, load, rail, teeth)
    return dataclasses.replace(p, **replace)


def test_mean_chain_speed_is_nominal():
    rec = run_model(build_model(RIG, 4), run_params(speed=0.15), 12.0, progress=False).record
    late = rec[rec.time_s >= 4.0]
    assert late.speed_m_s.mean() == pytest.approx(0.15, rel=5e-3)


def test_speed_fluctuation_at_drive_is_polygon_effect():
    z, v = 8, 0.1
    model = build_model(RIG, 1)
    res = run_model(model, run_params(speed=v, load=10.0, teeth=z), 4.0, field_every=1, progress=False)
    t = res.fields["time_s"]
    speed = res.fields["speed_m_s"][:, :, 0]  # (frames, links)
    centre = RIG.drive_inlet_m + 0.5 * RIG.layout[-1].length_m
    pos = np.mod(model.initial_position_m[None, :] + np.asarray(reference_travel(t, v))[:, None], RIG.chain_length_m)
    held = np.argmin(np.abs(pos - centre), axis=1)
    v_held = speed[np.arange(len(t)), held]
    period = RIG.pitch_m / v
    late = t >= 2.0
    fluct = []
    for k in range(int((t[-1] - 2.0) / period)):
        w = late & (t >= 2.0 + k * period) & (t < 2.0 + (k + 1) * period)
        fluct.append((v_held[w].max() - v_held[w].min()) / v_held[w].max())
    assert np.mean(fluct) == pytest.approx(1 - np.cos(np.pi / z), rel=0.1)


def _mean_force_at(res, positions, speed):
    """Time-mean element force (N) at fixed loop positions (m), from the recorded fields after 6 s."""
    model = res.model
    t = res.fields["time_s"]
    keep = t >= 6.0
    out = np.zeros(len(positions))
    for f, tt in zip(res.fields["force_N"][keep, :, 0], t[keep]):
        centre = np.mod(model.initial_position_m + 0.5 * model.pitch_m + float(reference_travel(tt, speed)),
                        model.length_m)
        order = np.argsort(centre)
        out += np.interp(positions, centre[order], f[order], period=model.length_m)
    return out / keep.sum()


def test_tension_rise_equals_friction_integral_with_discrete_capstan():
    v, load, K = 0.15, 50.0, 4
    res = run_model(build_model(RIG, K), run_params(speed=v, load=load), 12.0, field_every=25, progress=False)
    P = K * RIG.pitch_m
    t_out, t_in = _mean_force_at(res, [2 * P, RIG.drive_inlet_m - 2 * P], v)  # outside the blends
    # independent reference: walk the loop segment by segment, T_i = T_{i-1} + μ·N_i, where a slide
    # bend presses with T̄ = (T_{i-1} + T_i)/2:  ΔT = μ(w + T·P/R) / (1 − μP/2R)
    fr = PARAMS.friction["A"]
    mu = fr.mu0 + fr.G_s_per_m * v + fr.H_m_per_N * load * GRAVITY_M_S2 / RIG.carry_length_m
    starts = np.concatenate([[0.0], np.cumsum([s.length_m for s in RIG.layout])])
    rise = 0.0
    T = t_out
    for s in np.arange(P / 2, RIG.chain_length_m, P):
        sec = RIG.layout[np.searchsorted(starts, s, side="right") - 1]
        if sec.kind in ("idler", "drive"):
            continue
        goods = load * P / RIG.carry_length_m if sec.strand == "carry" else 0.0
        weight = (K * RIG.link_mass_kg + goods) * GRAVITY_M_S2
        if sec.kind == "bend" and sec.guide == "slide" and T > 0:
            dT = mu * (weight + T * P / sec.radius_m) / (1 - mu * P / (2 * sec.radius_m))
        else:
            dT = mu * weight
        T += dT
        rise += dT
    assert t_in - t_out == pytest.approx(rise, rel=0.02)
    drive_force = res.record.drive_force_N[res.record.time_s >= 6.0].mean()
    assert drive_force == pytest.approx(rise, rel=0.02)
    assert t_out < 0  # the slack strand after the outlet is in compression (MODEL.md 8a)


def test_energy_balance():
    # drive work = friction + damper dissipation + kinetic + elastic energy (p4 = p5 = 0: energy exact)
    p = run_params(speed=0.15, load=0.0, material=ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 0.0, 0.0))
    e = run_model(build_model(RIG, 10), p, 5.0, energy=True, float64=True, progress=False).energy
    stored = e["kinetic_J"][0] + e["elastic_J"][0]
    dissipated = -e["friction_work_J"][0] + e["damper_loss_J"][0]
    assert e["drive_work_J"][0] == pytest.approx(stored + dissipated, rel=0.01)


@pytest.mark.parametrize("gradient, grows", [(0.25, False), (-0.1, True)])
def test_vibration_grows_with_negative_and_decays_with_positive_gradient(gradient, grows):
    p = run_params(speed=0.15, teeth=60, friction=FrictionParams(0.2, gradient, 1e-4))
    rec = run_model(build_model(RIG, 4), p, 14.0, progress=False).record
    a, t = rec.accel_m_s2.to_numpy(), rec.time_s.to_numpy()
    early = np.std(a[(t >= 2) & (t < 5)])
    late = np.std(a[(t >= 10) & (t < 13)])
    if grows:
        assert late > 1.5 * early
    else:
        assert late < early


def _band_levels(rec, fs=500.0):
    a = rec.accel_m_s2.to_numpy()[int(5 * fs):]
    f, psd = signal.welch(a, fs=fs, nperseg=2048)
    bands = [(0.5, 5), (5, 15), (15, 30), (30, 50), (50, 100)]
    return np.array([np.sqrt(psd[(f >= lo) & (f < hi)].sum()) for lo, hi in bands])


def test_float32_and_float64_agree_on_spectrum():
    model, p = build_model(RIG, 4), run_params()
    r32 = run_model(model, p, 20.0, progress=False).record
    r64 = run_model(model, p, 20.0, float64=True, progress=False).record
    np.testing.assert_allclose(_band_levels(r32), _band_levels(r64), rtol=0.01)


def test_free_ring_natural_frequencies_closed_form():
    # no drive coupling, no friction, no goods: a free ring of n equal masses and springs,
    # ω_j = 2·sqrt(k/m)·|sin(π j / n)| (k: high-frequency element stiffness (p1 + p2)/K)
    K = 10
    model = build_model(RIG, K)
    p = run_params(load=0.0, friction=FrictionParams(0.0, 0.0, 0.0), drive=DriveParams(0.0, 0.0))
    got = natural_frequencies(model, p, modes=9)
    n = model.segments
    k = (1.2e6 + 2.5e6) / K
    m = K * RIG.link_mass_kg
    exact = np.sort(2 * np.sqrt(k / m) * np.abs(np.sin(np.pi * np.arange(n) / n)))[:9] / (2 * np.pi)
    np.testing.assert_allclose(got, exact, rtol=1e-6, atol=1e-4)


def test_linearised_chain_matches_numpy_eigen_solution():
    model = build_model(RIG, 4)
    p = run_params()
    st = steady_state(model, p)
    # independent assembly: tridiagonal ring + drive springs, tangent (k1 + k2)·s(Δq)/K
    f, dq = st["force_N"], st["dq_m"]
    k_el = (1.2e6 + 3.0e3 * np.maximum(f, 0) + 2.5e6)
    y = np.clip((dq + 1e-5) / 1e-5, 0, 1)
    k_el = k_el * (0.01 + 0.99 * y * y * (3 - 2 * y)) / 4
    n = model.segments
    Kmat = np.zeros((n, n))
    for i in range(n):
        j = (i + 1) % n
        Kmat[i, i] += k_el[i]
        Kmat[j, j] += k_el[i]
        Kmat[i, j] -= k_el[i]
        Kmat[j, i] -= k_el[i]
    Kmat += np.diag(st["drive_weight"] * 4 * 2.0e6)
    np.testing.assert_allclose(stiffness_matrix(model, p, st), Kmat, rtol=1e-9, atol=1e-6)
    w2 = np.linalg.eigvals(np.linalg.solve(np.diag(st["mass_kg"]), Kmat)).real
    exact = np.sqrt(np.sort(w2)[:5]) / (2 * np.pi)
    np.testing.assert_allclose(natural_frequencies(model, p, 5), exact, rtol=1e-8)


def test_reduced_model_natural_frequencies_converge():
    p = run_params()
    full = natural_frequencies(build_model(RIG, 1), p, 5)
    for K in (2, 4):
        np.testing.assert_allclose(natural_frequencies(build_model(RIG, K), p, 5), full, rtol=0.01)


def test_time_step_beyond_stability_limit_is_refused():
    model, p = build_model(RIG, 4), run_params()
    dt, steps, limit = choose_time_step(model, p)
    assert dt <= 0.9 * limit and steps * dt == pytest.approx(1 / RIG.sample_rate_hz)
    assert steps == 1 or 1 / RIG.sample_rate_hz / (steps - 1) > 0.9 * limit  # the fewest such steps
    with pytest.raises(UnstableTimeStepError, match="stability limit"):
        run_model(model, p, 1.0, dt_s=1.5 * limit, progress=False)


def test_non_finite_parameters_are_refused_by_name():
    p = run_params(friction=FrictionParams(float("nan"), 0.0, 0.0))
    with pytest.raises(ValueError, match="friction.mu0 is not finite"):
        run_model(build_model(RIG, 10), p, 1.0, progress=False)


def test_divergence_is_reported_with_time_and_link():
    # a negative damper (p3 < 0) makes the Maxwell arm grow as e^{k2 t/|d2|}: float32 overflows
    p = run_params(material=ZenerParams(1.2e6, 2.5e6, -2.5e4, 0.0, 0.0))
    with pytest.raises(SimulationDiverged, match=r"t = \d+\.\d+ s at link \d+") as err:
        run_model(build_model(RIG, 10), p, 3.0, progress=False)
    # e^{100 t} from a force of order 1 N passes float32's 3e38 near t = 0.9 s
    assert 0.2 < err.value.time_s < 2.5

"""The model extensions of jaxchain.effects: off means the base model, and each term is what it claims."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchain import build_model, load_params, load_rig
from jaxchain.effects import ALL_EFFECTS, check_effects, drive_motion, impact_force, stribeck_rise
from jaxchain.linear import highest_angular_frequency
from jaxchain.params import EffectParams
from jaxchain.simulate import run_model

RIG = load_rig()
MODEL = build_model(RIG, 10)
BASE = load_params().for_run(0.22, 50.0, "A", 12)


def test_effects_switched_on_with_default_parameters_are_the_base_model():
    base = run_model(MODEL, BASE, 3.0, progress=False).record
    on = run_model(MODEL, BASE, 3.0, progress=False, effects=frozenset(ALL_EFFECTS)).record
    np.testing.assert_array_equal(on.accel_m_s2.to_numpy(), base.accel_m_s2.to_numpy())


def test_unknown_effect_is_refused():
    with pytest.raises(ValueError, match="unknown effect"):
        check_effects({"maxwell3"})


@pytest.mark.parametrize("effect, fx", [
    ("drive_ripple", EffectParams(ripple_amplitude=0.02, ripple_ratio=17.25)),
    ("fixed_ripple", EffectParams(fixed_ripple_amplitude=0.02, fixed_ripple_hz=23.0)),
    ("pitch_pattern", EffectParams(pitch_deviation_m=5e-4, pitch_cavities=3.0)),
])
def test_drive_offset_rate_is_its_time_derivative(effect, fx):
    with jax.enable_x64(True):
        t = jnp.linspace(0.2, 3.0, 401)  # during and after the speed ramp
        h = 1e-6
        f = lambda s: drive_motion(frozenset({effect}), fx, s, 0.22, RIG.pitch_m, 12.0)  # noqa: E731
        offset_rate = (f(t + h)[0] - f(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(f(t)[1], offset_rate, rtol=1e-6, atol=1e-9)


def test_drive_ripple_is_a_speed_ripple_of_the_stated_amplitude_and_order():
    """After the ramp the extra speed is a·v·sin(2π·ratio·f_rot·t): amplitude a·v, frequency ratio·f_z/z."""
    fx = EffectParams(ripple_amplitude=0.02, ripple_ratio=17.25)
    v, z = 0.22, 12.0
    with jax.enable_x64(True):
        t = jnp.arange(2.0, 12.0, 1e-3)
        speed = np.asarray(drive_motion(frozenset({"drive_ripple"}), fx, t, v, RIG.pitch_m, z)[1])
    assert speed.max() == pytest.approx(0.02 * v, rel=1e-3)
    spectrum = np.abs(np.fft.rfft(speed * np.hanning(len(speed))))
    peak = np.fft.rfftfreq(len(speed), 1e-3)[np.argmax(spectrum)]
    assert peak == pytest.approx(17.25 * v / RIG.pitch_m / z, abs=0.1)


def test_meshing_impact_delivers_its_impulse_once_per_tooth_with_zero_mean():
    fx = EffectParams(impact_N_s_per_m_s=3.0)
    v = 0.22
    fz = v / RIG.pitch_m
    with jax.enable_x64(True):
        t = 2.0 + np.arange(20000) / 20000 / fz  # one tooth period after the ramp
        force = np.asarray(impact_force(fx, jnp.asarray(t), v, RIG.pitch_m))
    dt = 1 / fz / 20000
    assert abs(force.sum() * dt) < 1e-9  # zero mean: the steady pull is left to the drive tension
    pulse = force + 3.0 * v * fz  # the pulse train J·f_z·g with its mean
    assert pulse.sum() * dt == pytest.approx(3.0 * v, rel=1e-6)  # impulse J = a·v per engagement


def test_stribeck_rise_is_dmu_at_rest_and_vanishes_fast():
    fx = EffectParams(stribeck_dmu=0.1, stribeck_v_s_m_s=0.04)
    assert float(stribeck_rise(fx, 0.0)) == pytest.approx(0.1)
    assert float(stribeck_rise(fx, 0.04)) == pytest.approx(0.1 / np.e)
    assert float(stribeck_rise(fx, 0.2)) < 1e-11


def test_second_arm_and_stiffening_raise_the_stable_step_bound():
    """Gershgorin: ω_max² grows by 4·k3/(K·m) with the second arm's stiffness k3."""
    w0 = highest_angular_frequency(MODEL, BASE)
    k3 = 1.0e6
    stiffer = dataclasses.replace(BASE, effects=EffectParams(maxwell2_k_N_per_m=k3))
    w1 = highest_angular_frequency(MODEL, stiffer)
    assert w1**2 - w0**2 == pytest.approx(4 * k3 / MODEL.segment_links / float(np.min(MODEL.mass_kg)), rel=1e-6)
    assert highest_angular_frequency(MODEL, dataclasses.replace(
        BASE, effects=EffectParams(stiffening_p6_N_per_m2=1e9))) > w0

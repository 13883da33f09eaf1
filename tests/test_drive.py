"""Sprocket kinematics: the polygon effect against its closed form."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchain.drive import (
    meshing_frequency,
    pitch_radius,
    polygon_fluctuation,
    polygon_motion,
    reference_speed,
    reference_travel,
    speed_ramp,
)

PITCH = 0.0335


@pytest.mark.parametrize("teeth", [8, 12, 24])
def test_polygon_speed_fluctuation_and_mean(teeth):
    v_n = 0.22
    period = 1.0 / meshing_frequency(v_n, PITCH)
    t = 2.0 + np.linspace(0.0, 3 * period, 30001)
    with jax.enable_x64(True):
        _, v_c = polygon_motion(jnp.asarray(t), v_n, PITCH, teeth)
    v_c = np.asarray(v_c)
    assert (v_c.max() - v_c.min()) / v_c.max() == pytest.approx(1 - np.cos(np.pi / teeth), rel=1e-3)
    assert np.trapezoid(v_c, t) / (t[-1] - t[0]) == pytest.approx(v_n, rel=1e-6)


def test_offset_is_integral_of_speed_difference():
    v_n, z = 0.15, 12
    t = np.linspace(0.0, 3.0, 300001)
    with jax.enable_x64(True):
        off, v_c = polygon_motion(jnp.asarray(t), v_n, PITCH, z)
        v_ref = reference_speed(jnp.asarray(t), v_n)
    off, v_c, v_ref = map(np.asarray, (off, v_c, v_ref))
    integral = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(t) * ((v_c - v_ref)[1:] + (v_c - v_ref)[:-1]))])
    np.testing.assert_allclose(off, integral, atol=1e-9)


def test_pitch_radius_is_chord_geometry():
    for z in (6, 8, 12, 24, 60):
        r = float(pitch_radius(PITCH, z))
        assert 2 * r * np.sin(np.pi / z) == pytest.approx(PITCH)
        assert float(polygon_fluctuation(z)) == pytest.approx(1 - np.cos(np.pi / z), rel=1e-5)


def test_ramp_and_reference_travel():
    t = np.linspace(0, 3, 3001)
    with jax.enable_x64(True):
        r = np.asarray(speed_ramp(jnp.asarray(t)))
        x = np.asarray(reference_travel(jnp.asarray(t), 1.0))
    assert r[0] == 0 and r[-1] == 1 and np.all(np.diff(r) >= 0)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * np.diff(t) * (r[1:] + r[:-1]))])
    np.testing.assert_allclose(x, integral, atol=1e-6)

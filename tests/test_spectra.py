"""The differentiable Welch PSD against scipy, and the noise floor of white noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from fitting.spectra import noise_floor_psd, welch_psd


def test_welch_matches_scipy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5000, 3)) + np.sin(2 * np.pi * 7.3 * np.arange(5000) / 500)[:, None]
    f, p = welch_psd(jnp.asarray(x), 500.0, 1024)
    fs, ps = signal.welch(x, fs=500.0, nperseg=1024, axis=0)
    np.testing.assert_allclose(f, fs)
    np.testing.assert_allclose(np.asarray(p), ps.T, rtol=1e-5, atol=1e-12)


def test_welch_is_differentiable():
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2048, 1)))
    g = jax.grad(lambda a: jnp.sum(welch_psd(a * x, 500.0, 512)[1]))(1.0)
    total = float(jnp.sum(welch_psd(x, 500.0, 512)[1]))
    assert float(g) == pytest.approx(2 * total, rel=1e-5)  # PSD is quadratic in the record


def test_noise_floor_of_white_noise():
    sigma, fs = 0.02, 500.0
    x = np.random.default_rng(2).normal(scale=sigma, size=20000)
    floor = noise_floor_psd(x, fs, rest_s=40.0)
    _, ps = signal.welch(x, fs=fs, nperseg=1024)
    assert floor == pytest.approx(2 * sigma**2 / fs, rel=0.05)
    assert floor == pytest.approx(np.median(ps[10:-10]), rel=0.1)

"""Spectra for fitting: a differentiable Welch PSD, the sensor-noise floor, and the spectral loss.

The loss compares measured and simulated acceleration spectra after run-in in
dB over a band (default 0.5–100 Hz). Two choices make it work:

* **The noise floor.** Much of a measured spectrum is sensor noise, which the
  simulation does not have. The simulated PSD gets the measured record's own
  floor added before the comparison, ``10 log10(S_sim + S_noise)``; the floor
  is estimated from the first 0.15 s of the record, while the chain still
  stands (white noise: S = 2σ²/f_s). Bins at the floor then agree by
  construction and carry no gradient, instead of pulling the fit towards
  spurious content.
* **dB with a level-weighted average.** Log spectra let the resonance peaks
  and the overall level both count; bins are weighted by how far the measured
  PSD stands above the floor (w = 1 + dB above floor, capped at 30), so the
  meshing harmonics, where friction shows on a positive-gradient rail, carry
  the fit.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxchain.spectra import hann

REST_S = 0.15
"""Length of the record's start used for the noise floor (the chain has not broken away yet)."""

SEGMENT_S = 4.096
"""Welch segment length: 2048 samples at 500 Hz, 0.24 Hz resolution."""


def welch_psd(x, fs: float, segment: int, axis_time: int = 0):
    """One-sided Welch PSD with a periodic Hann window, 50 % overlap and mean removal (as scipy's).

    Args:
        x: record, shape (T, B) (time first).
        fs: sample rate, Hz.
        segment: samples per segment.

    Returns:
        (frequency (F,) numpy, PSD (B, F) in units²/Hz, a jax array; differentiable in x).
    """
    x = jnp.moveaxis(jnp.asarray(x), axis_time, 0)
    T = x.shape[0]
    step = segment // 2
    starts = np.arange(0, T - segment + 1, step)
    window = hann(segment)
    idx = starts[:, None] + np.arange(segment)[None, :]
    seg = x[idx]  # (S, segment, B)
    seg = seg - seg.mean(axis=1, keepdims=True)
    spec = jnp.fft.rfft(seg * window[None, :, None], axis=1)
    power = jnp.mean(jnp.abs(spec) ** 2, axis=0).T  # (B, F)
    scale = np.full(segment // 2 + 1, 2.0)
    scale[0] = 1.0
    if segment % 2 == 0:
        scale[-1] = 1.0
    psd = power * scale / (fs * np.sum(window**2))
    return np.fft.rfftfreq(segment, 1.0 / fs), psd


def noise_floor_psd(accel: np.ndarray, fs: float, rest_s: float = REST_S) -> float:
    """Flat PSD of the sensor noise, (m/s²)²/Hz, from the record's first ``rest_s`` (chain at rest)."""
    n = max(8, int(round(rest_s * fs)))
    sigma2 = float(np.var(np.asarray(accel[:n], float)))
    return 2.0 * sigma2 / fs


def level_db(psd, noise):
    """10·log10(PSD + noise floor)."""
    return 10.0 * jnp.log10(psd + noise)


def bin_weights(psd_meas: np.ndarray, noise: np.ndarray, mask: np.ndarray, cap_db: float = 30.0) -> np.ndarray:
    """Weights (B, F): 1 + dB of the measured PSD above its floor (capped), 0 outside the band."""
    above = 10 * np.log10(np.maximum(psd_meas, 1e-300) / noise[:, None])
    return np.where(mask[None, :], 1.0 + np.clip(above, 0.0, cap_db), 0.0)


def spectral_residuals(psd_sim, db_meas: np.ndarray, noise: np.ndarray, weights: np.ndarray):
    """Weighted dB residuals, shape (B, F): sqrt(w)·(dB_sim − dB_meas) / sqrt(mean w)."""
    norm = np.sqrt(weights / np.maximum(weights.sum(axis=-1, keepdims=True), 1e-12))
    return norm * (level_db(psd_sim, noise[:, None]) - db_meas)


def spectral_error_db(psd_sim, db_meas: np.ndarray, noise: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted RMS dB error per record (B,)."""
    r = np.asarray(spectral_residuals(psd_sim, db_meas, noise, weights))
    return np.sqrt(np.sum(r**2, axis=-1))

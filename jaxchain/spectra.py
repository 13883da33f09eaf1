"""Spectra of acceleration records (NumPy/SciPy, for reports and comparisons)."""

from __future__ import annotations

import numpy as np
from scipy import signal

WELCH_SEGMENT_S = 8.192
"""Welch segment length: 4096 samples at 500 Hz, a 0.12 Hz resolution."""


def acceleration_psd(accel: np.ndarray, sample_rate_hz: float, run_in_s: float = 20.0,
                     segment_s: float = WELCH_SEGMENT_S) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of an acceleration record after run-in.

    Args:
        accel: samples, m/s², shape (T,).
        run_in_s: samples before this time are left out (if that leaves less than
            half the record, the second half is used).

    Returns:
        (frequency in Hz (F,), PSD in (m/s²)²/Hz (F,)).
    """
    accel = np.asarray(accel, float)
    start = int(run_in_s * sample_rate_hz)
    if start > len(accel) // 2:
        start = len(accel) // 2
    x = accel[start:]
    nper = min(len(x), int(round(segment_s * sample_rate_hz)))
    return signal.welch(x, fs=sample_rate_hz, nperseg=nper)


def band_levels_db(freq: np.ndarray, psd: np.ndarray, bands: list[tuple[float, float]]) -> np.ndarray:
    """Mean PSD in each band, dB re 1 (m/s²)²/Hz, shape (bands,)."""
    return np.array([10 * np.log10(np.mean(psd[(freq >= lo) & (freq < hi)])) for lo, hi in bands])


def dominant_peak(freq: np.ndarray, psd: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """Frequency (Hz) and level (dB) of the highest PSD bin in [lo, hi)."""
    sel = np.flatnonzero((freq >= lo) & (freq < hi))
    i = sel[np.argmax(psd[sel])]
    return float(freq[i]), float(10 * np.log10(psd[i]))


def hann(segment: int) -> np.ndarray:
    """The periodic Hann window of ``segment`` samples (scipy's default in ``signal.welch``)."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(segment) / segment)


def welch_effective_segments(segments: int, window: np.ndarray, step: int) -> float:
    """Independent segments a Welch average of ``segments`` overlapping ones is worth (Welch 1967).

    For a Gaussian record, adjacent segments' periodograms at one frequency are correlated by
    ρ(j) = (Σ w(n) w(n + j·step) / Σ w²)², so Var = Var₁/S · (1 + 2 Σ_j (1 − j/S) ρ(j)); the returned
    S_eff = S / (1 + 2 Σ_j (1 − j/S) ρ(j)).  Hann at 50 % overlap: ρ(1) = (1/6)² = 1/36, S_eff ≈ S / 1.05.
    """
    w2 = float(np.sum(window**2))
    n = len(window)
    total = 1.0
    for j in range(1, segments):
        if j * step >= n:
            break
        rho = (float(np.sum(window[: n - j * step] * window[j * step:])) / w2) ** 2
        total += 2 * (1 - j / segments) * rho
    return segments / total


def bin_correlation_factor(window: np.ndarray) -> float:
    """1 + 2 Σ_k ρ_k: how many adjacent frequency bins one independent one is worth.

    ρ_k = |Σ w² e^{−2πikn/N}|² / (Σ w²)² is the correlation of periodogram bins k apart for a white
    Gaussian record (Percival & Walden 1993, ch. 6); the sum of residuals over M bins then carries
    M / factor independent ones.  Hann: ρ₁ = 4/9, ρ₂ = 1/36, factor 35/18 ≈ 1.94.
    """
    w2 = window**2
    c = np.abs(np.fft.fft(w2)) / np.sum(w2)
    rho = c[1: len(window) // 2] ** 2
    return float(1 + 2 * np.sum(rho[rho > 1e-12]))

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

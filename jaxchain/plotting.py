"""Figures of simulated (and measured) records; figures are returned, never shown."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pandas as pd

from .spectra import acceleration_psd


def plot_record(record: pd.DataFrame, *, measured: pd.DataFrame | None = None, sample_rate_hz: float,
                run_in_s: float = 20.0, title: str = "", max_frequency_hz: float = 100.0):
    """Acceleration and speed of the tracked link over time, and the acceleration spectrum.

    Args:
        record: simulated record (time_s, accel_m_s2, speed_m_s).
        measured: optional measured record (time_s, accel_m_s2) laid over it.
        run_in_s: the spectrum uses the record from this time on (or the second half if shorter).

    Returns:
        matplotlib Figure with three panels.
    """
    fig, (ax_a, ax_v, ax_p) = plt.subplots(3, 1, figsize=(9, 9), constrained_layout=True)
    if measured is not None:  # the same time window for both spectra
        measured = measured[measured.time_s <= record.time_s.iloc[-1] + 1e-9]
        ax_a.plot(measured.time_s, measured.accel_m_s2, lw=0.5, color="0.6", label="measured")
    ax_a.plot(record.time_s, record.accel_m_s2, lw=0.5, label="simulated")
    ax_a.set(xlabel="time (s)", ylabel="acceleration (m/s²)", title=title or "tracked link")
    ax_a.legend(loc="upper right")
    ax_v.plot(record.time_s, record.speed_m_s, lw=0.7)
    ax_v.set(xlabel="time (s)", ylabel="speed (m/s)")
    for df, label, kw in ((measured, "measured", {"color": "0.6"}), (record, "simulated", {})):
        if df is None:
            continue
        f, psd = acceleration_psd(df.accel_m_s2.to_numpy(), sample_rate_hz, run_in_s)
        ax_p.semilogy(f, psd, lw=0.8, label=label, **kw)
    ax_p.set(xlabel="frequency (Hz)", ylabel="PSD ((m/s²)²/Hz)", xlim=(0, max_frequency_hz))
    ax_p.legend(loc="upper right")
    return fig

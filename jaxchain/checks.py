"""Range checks of what a user gives: run conditions, options and parameter values.

Every check raises :class:`jaxchain.errors.InputError`, whose one-line message
names the option (``--speed`` at the command line, ``speed_m_s`` in the Python
API, ``[run] teeth`` in a sweep config) and the accepted range, so that the
CLI can print it and exit with code 2.  The fitting commands call the same
helpers (:func:`number`, :func:`whole`) for their options.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from .errors import InputError
from .rig import MAX_SPEED_M_S, MIN_TEETH

MAX_DURATION_S = 3600.0
"""A simulated duration beyond one hour is refused (records are kept in memory at the sensor rate)."""

MAX_STEPS_PER_SAMPLE = 4096
"""A forced time step finer than 1/4096 of the sensor period is refused (the run would not end)."""

CLI_OPTIONS = {"speed_m_s": "--speed", "load_kg": "--load", "teeth": "--teeth", "rail": "--rail",
               "duration_s": "--duration", "time_step": "--time-step", "segment_links": "--segment-links"}
"""The Python API's names of the run conditions → the options of ``jaxchain simulate``."""


def _range_text(low: float | None, high: float | None, low_open: bool, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if low is not None and high is not None:
        return f"{'>' if low_open else '≥'} {low:g} and ≤ {high:g}{u}"
    if low is not None:
        return f"{'>' if low_open else '≥'} {low:g}{u}"
    if high is not None:
        return f"≤ {high:g}{u}"
    return f"finite{u}"


def number(name: str, value: Any, *, low: float | None = None, high: float | None = None, low_open: bool = False,
           unit: str = "", why: str = "") -> float:
    """``value`` as a finite float in [low, high] (``low_open``: low excluded), else InputError naming ``name``."""
    expected = f"expected a number {_range_text(low, high, low_open, unit)}{why}"
    if isinstance(value, bool) or not isinstance(value, int | float | str) and not hasattr(value, "__float__"):
        raise InputError(name, f"{expected}, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(name, f"{expected}, got {value!r}") from None
    if not math.isfinite(x) or (low is not None and (x <= low if low_open else x < low)) or (
            high is not None and x > high):
        raise InputError(name, f"{expected}, got {value!r}")
    return x


def whole(name: str, value: Any, *, low: int | None = None, high: int | None = None, why: str = "") -> int:
    """``value`` as an int in [low, high] (a float that is a whole number is accepted), else InputError."""
    expected = f"expected a whole number {_range_text(low, high, False, '')}{why}"
    if isinstance(value, bool) or isinstance(value, float) and not value.is_integer():
        raise InputError(name, f"{expected}, got {value!r}")
    try:
        k = int(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(name, f"{expected}, got {value!r}") from None
    if (low is not None and k < low) or (high is not None and k > high):
        raise InputError(name, f"{expected}, got {value!r}")
    return k


def choice(name: str, value: Any, options: Iterable[str]) -> str:
    """``value`` if it is one of ``options``, else InputError listing them."""
    options = sorted(options)
    if not isinstance(value, str) or value not in options:
        raise InputError(name, f"expected one of {', '.join(options)}, got {value!r}")
    return value


def speed(name: str, value: Any) -> float:
    """A nominal conveying speed, m/s: positive (reverse running is not modelled) and at most MAX_SPEED_M_S."""
    return number(name, value, low=0.0, low_open=True, high=MAX_SPEED_M_S, unit="m/s",
                  why=" (reverse running is not modelled: the drive pulls the carry strand)")


def load(name: str, value: Any) -> float:
    """Goods mass on the carry strand, kg: ≥ 0."""
    return number(name, value, low=0.0, unit="kg")


def sprocket_teeth(name: str, value: Any) -> float:
    """Drive sprocket teeth: ≥ MIN_TEETH (a real number is allowed: the polygon effect is smooth in it)."""
    return number(name, value, low=MIN_TEETH, why=" teeth (a real number is allowed)")


def run_conditions(speed_m_s: Any, load_kg: Any, teeth: Any, rail: Any,
                   rails: Iterable[str]) -> tuple[float, float, float, str]:
    """The conditions of one run checked: (speed, load, teeth, rail), errors named as in the Python API."""
    return (speed("speed_m_s", speed_m_s),
            load("load_kg", load_kg),
            sprocket_teeth("teeth", teeth),
            choice("rail", rail, rails))


def duration(name: str, value: Any, sample_rate_hz: float) -> float:
    """A simulated time, s: at least two sensor samples and at most MAX_DURATION_S."""
    return number(name, value, low=2.0 / sample_rate_hz, high=MAX_DURATION_S, unit="s")


def time_step(name: str, value: Any, sample_rate_hz: float) -> float | None:
    """A forced time step, s (None: chosen from the eigenfrequency); the stability limit is checked later."""
    if value is None:
        return None
    return number(name, value, low=1.0 / (MAX_STEPS_PER_SAMPLE * sample_rate_hz), unit="s",
                  why=" (and at most the stability limit)")

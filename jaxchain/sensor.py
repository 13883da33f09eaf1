"""The data logger: 4th-order Butterworth low-pass at 0.4 of the sample rate (MODEL.md 7).

The filter runs inside the stepper at the integration rate (bilinear design
with pre-warping, as second-order sections in transposed direct form II) and
the record is sampled from its output, as an anti-alias filter in front of a
sampler does.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy import signal

FILTER_ORDER = 4
CORNER_FRACTION = 0.4


def logger_filter(sample_rate_hz: float, step_s: float) -> np.ndarray:
    """Second-order sections of the logger filter at the integration rate, shape (sections, 6)."""
    corner = CORNER_FRACTION * sample_rate_hz
    return signal.butter(FILTER_ORDER, corner, btype="low", fs=1.0 / step_s, output="sos")


def filter_step(sos, state, x):
    """One sample through the cascade.

    Args:
        sos: sections, shape (S, 6), [b0 b1 b2 a0 a1 a2] with a0 = 1 (an array: traced values are fine).
        state: delay states, shape (S, 2, B).
        x: input sample, shape (B,).

    Returns:
        (new state (S, 2, B), output (B,)).
    """
    new = []
    for k in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = (sos[k, i] for i in range(6))
        z1, z2 = state[k, 0], state[k, 1]
        y = b0 * x + z1
        new.append(jnp.stack([b1 * x - a1 * y + z2, b2 * x - a2 * y]))
        x = y
    return jnp.stack(new), x

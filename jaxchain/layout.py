"""The layout as a smooth field over loop position (MODEL.md 6).

The chain stays fixed in index space; each link's loop position s decides its
boundary conditions.  A section property P(s) is written as the last
section's value plus one smoothed step per section boundary,

    P(s) = P_last + Σ_b ΔP_b · S((s − c_b)/w + ½),

with S the smoothstep on [0, 1] and w the blend width (one pitch).  The
memberships are differences of monotone steps, so they stay in [0, 1] and sum
to one even where a section is shorter than the blend; the integral of every
section's membership over s is its exact length.  The step at the wrap
(s = L ≡ 0) appears twice, at 0 and at L.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .rig import Rig, Section

PROPERTIES = ("rail", "goods", "slide_curvature_per_m", "drive", "brake_N_per_m")
"""rail: sliding on a rail (0/1); goods: carry-strand sliding section (0/1);
slide_curvature_per_m: 1/R of a slide bend; drive: held by the sprocket (0/1);
brake_N_per_m: braking force per metre of a brake section."""


def _section_values(sec: Section) -> np.ndarray:
    return np.array([
        float(sec.on_rail),
        float(sec.carries_goods),
        sec.slide_curvature_per_m,
        float(sec.kind == "drive"),
        (sec.force_N or 0.0) / sec.length_m if sec.kind == "brake" else 0.0,
    ])


@dataclasses.dataclass(frozen=True)
class LayoutField:
    """Static description of the blended section properties.

    Attributes:
        base: value of each property in the last section, shape (properties,).
        boundaries_m: loop positions of the smoothed steps, shape (steps,).
        jumps: change of each property across each step, shape (steps, properties).
        blend_m: blend width w in m.
        length_m: loop length L in m.
    """

    base: np.ndarray
    boundaries_m: np.ndarray
    jumps: np.ndarray
    blend_m: float
    length_m: float
    ramp: str = "smoothstep"

    @property
    def has_brake(self) -> bool:
        return bool(np.any(self.jumps[:, PROPERTIES.index("brake_N_per_m")] != 0))


def layout_field(rig: Rig, blend_m: float | None = None, ramp: str = "smoothstep") -> LayoutField:
    """The blended property field of a rig's layout (blend: one pitch by default)."""
    values = np.stack([_section_values(s) for s in rig.layout])
    starts = rig.section_starts_m
    L = rig.chain_length_m
    previous = np.roll(values, 1, axis=0)  # section b−1, with the wrap
    jumps = values - previous
    boundaries = np.concatenate([starts, [L]])
    jumps = np.concatenate([jumps, jumps[:1]])
    keep = np.any(jumps != 0, axis=1)
    return LayoutField(
        base=values[-1],
        boundaries_m=boundaries[keep],
        jumps=jumps[keep],
        blend_m=float(rig.pitch_m if blend_m is None else blend_m),
        length_m=L,
        ramp=ramp,
    )


def blend_step(field: LayoutField, x):
    """The smoothed unit step at signed distance ``x`` (m) past a boundary."""
    if field.ramp == "smoothstep":
        y = jnp.clip(x / field.blend_m + 0.5, 0.0, 1.0)
        return y * y * (3.0 - 2.0 * y)
    y = jnp.clip(x / field.blend_m, -1.0, 1.0)
    return 0.5 + y - 0.5 * y * jnp.abs(y)


def section_properties(field: LayoutField, s) -> dict[str, jnp.ndarray]:
    """The blended properties at loop positions ``s`` (m, in [0, L), any shape).

    Returns a dict {property name: array shaped like ``s``}; properties that are
    zero everywhere come back as a scalar 0.  A unit jump (most are: rail,
    goods and drive are 0/1 memberships) costs one add, not a multiply-add.
    """
    steps = [blend_step(field, s - c) for c in field.boundaries_m]
    out = {}
    for k, name in enumerate(PROPERTIES):
        value = field.base[k]
        for step, jump in zip(steps, field.jumps[:, k]):
            if jump == 1.0:
                value = value + step
            elif jump == -1.0:
                value = value - step
            elif jump != 0.0:
                value = value + float(jump) * step
        out[name] = value
    return out

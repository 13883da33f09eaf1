"""Static structure of a chain model: links lumped into segments, layout, sensor.

Changing anything here changes the shape of the computation (and recompiles);
everything that may vary per variant lives in :mod:`jaxchain.params`.

A reduced model lumps K consecutive links into one segment: mass K·m, the
element between two segments is K links in series (each link sees Δq/K and
carries the same force), and per-link loads (weight, friction, goods, drive
coupling, brake) are taken K times.  K = 1 is the full model.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .layout import LayoutField, layout_field
from .rig import Rig

RECOMMENDED_SEGMENT_LINKS = 2
"""K recommended for fitting and sweeps: spectra within 3 % of the full model up to 50 Hz
(docs/model.md, "Reduced model")."""

GRAVITY_M_S2 = 9.81
FRICTION_REG_SPEED_M_S = 1.0e-3
"""v_ε of the regularised friction law tanh(v/v_ε) (MODEL.md 3)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ChainModel:
    """A rig discretised into ``segments`` segments of ``segment_links`` links.

    Attributes:
        rig: the conveyor.
        segment_links: K, links per segment (1 = full model).
        segments: number of segments n = N/K.
        pitch_m: segment pitch K·p.
        mass_kg: segment mass without goods, K·m.
        initial_position_m: loop position of each segment at t = 0, shape (n,);
            the tracked segment starts at the idler outlet.
        tracked: index of the segment carrying the accelerometer.
        layout: the blended section properties (blend width: one segment pitch).
        next_index, prev_index: ring neighbours, shape (n,).
    """

    rig: Rig
    segment_links: int
    segments: int
    pitch_m: float
    mass_kg: float
    initial_position_m: np.ndarray
    tracked: int
    layout: LayoutField
    next_index: np.ndarray
    prev_index: np.ndarray

    @property
    def length_m(self) -> float:
        return self.rig.chain_length_m

    @property
    def goods_per_kg_load(self) -> float:
        """Goods mass on one carry-strand segment per kg of load, M_g·P/L_c."""
        return self.pitch_m / self.rig.carry_length_m

    def link_of_segment(self, segment: int) -> int:
        """Index of the first link of a segment."""
        return int(segment) * self.segment_links


def build_model(rig: Rig, segment_links: int = 1, ramp: str | None = None) -> ChainModel:
    """The static model of ``rig`` with ``segment_links`` links per segment.

    ``ramp``: shape of the blends at section boundaries (:func:`jaxchain.layout.blend_step`).
    Default: MODEL.md's smoothstep over one pitch for the full model; for a
    reduced model the integral of a hat of half-width one segment pitch
    ("bspline"), whose memberships summed over the segment lattice are exact —
    the number of held, sliding and loaded segments then does not ripple at the
    segment-passage frequency f_z/K, which a smoothstep would excite.
    """
    K = int(segment_links)
    if K < 1 or rig.links % K:
        divisors = [k for k in range(1, rig.links + 1) if rig.links % k == 0 and rig.links // k >= 6]
        raise ValueError(
            f"segment_links={segment_links}: must divide the {rig.links} links of the chain "
            f"and leave at least 6 segments; choose one of {divisors}"
        )
    n = rig.links // K
    if n < 6:
        raise ValueError(f"segment_links={K} leaves only {n} segments; at least 6 are needed")
    P = K * rig.pitch_m
    tracked = rig.tracked_link // K
    L = rig.chain_length_m
    positions = np.mod(rig.idler_outlet_m + (np.arange(n) - tracked) * P, L)
    shortest = min(s.length_m for s in rig.layout)
    return ChainModel(
        rig=rig,
        segment_links=K,
        segments=n,
        pitch_m=P,
        mass_kg=K * rig.link_mass_kg,
        initial_position_m=positions,
        tracked=tracked,
        layout=layout_field(rig, blend_m=min(P, max(shortest, rig.pitch_m)),
                            ramp=ramp or ("smoothstep" if K == 1 else "bspline")),
        next_index=np.roll(np.arange(n, dtype=np.int32), -1),
        prev_index=np.roll(np.arange(n, dtype=np.int32), 1),
    )

"""The texture of a simulated cost: what no quadratic in the unknowns carries, and the std it adds.

The fine model's spectral cost is not smooth on the scale of a descent's last steps: on rig-example's
rail A it moves by ±0.35 between points 0.0011 s/m apart in G, and a quadratic through seven points
on a line to the truth leaves a residual std of 0.41 (docs/close-loop.md, "Why rail A's G misses").
A descent then stops wherever the texture happens to be low, anywhere the smooth part of the cost
rises by less than about that std, and the Gauss–Newton std, the local curvature's, does not carry
it. So the reported std gets the texture term σ_τ·(JᵀJ)⁻¹: the ellipsoid inside which the smooth
cost Σr² ≈ c_min + δᵀJᵀJδ rises by σ_τ or less, the set of points the texture cannot tell apart.

σ_τ is read off the points the descent simulated anyway (trials, secants, its start), logged by
:class:`CostLog`: the residual std of a full quadratic through those near the end
(:func:`cost_texture`), as :mod:`fitting.grid_scatter` reads the stick–slip grid's scatter off a
response surface. No simulation is added.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from jaxchain.resume import ResumeState

from ._lm import sum_of_squares

TEXTURE_RADII = (0.15, 0.3, 0.6)
"""Half-widths (scaled unknowns, in every one) of the boxes about the end whose points the quadratic is fitted
to, the first with :data:`MIN_TEXTURE_DOF`: 1.5× the secants' step 0.1 first, so that the shape of the cost
farther out does not pass for texture (on rig-example's rail A the full chain's cost goes from 18 to 60 over
±0.3, and a quadratic over ±0.6 leaves a residual std of 2.3 where points 0.015 apart differ by about 1),
then wider where the box has too few points (a joint descent of 6 unknowns has 28 coefficients)."""

MIN_TEXTURE_DOF = 5
"""The fewest degrees of freedom (points − coefficients) with which σ_τ is estimated at all."""


class CostLog:
    """Every point (k,) a host residual function was evaluated at, and its cost Σr², kept in a resume state.

    Args:
        size: k, the number of unknowns; state: where the log is kept (``None``: in memory only);
        key: its key there.
    """

    def __init__(self, size: int, state: ResumeState | None, key: str):
        self._size, self._state, self._key = size, state, key
        saved = None if state is None else state.get(key)
        self._rows: list[list[float]] = [] if saved is None else [list(map(float, row)) for row in saved]

    def wrap(self, residuals: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
        """``residuals`` (C, k) → (C, R), logging every row it is called with."""

        def logged(z):
            r = residuals(z)
            costs = np.atleast_1d(sum_of_squares(np.asarray(r, float)))
            self._rows += [[*map(float, p), float(c)] for p, c in zip(np.atleast_2d(z), costs)]
            if self._state is not None:
                self._state[self._key] = self._rows
            return r

        return logged

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """The distinct points (N, k) and their costs (N,); a point simulated twice (a resumed run redoes
        the iteration it was interrupted in, and simulations are deterministic) counts once."""
        rows = np.asarray(self._rows, float).reshape(-1, self._size + 1)
        _, first = np.unique(rows[:, :-1], axis=0, return_index=True)
        rows = rows[np.sort(first)]
        return rows[:, :-1], rows[:, -1]


@dataclasses.dataclass(frozen=True)
class Texture:
    """Result of :func:`cost_texture`.

    Attributes:
        std: σ_τ, the residual std of the quadratic (cost units), 0 when not estimated.
        radius: the box's half-width (scaled unknowns).
        points: the points inside the box; coefficients: the quadratic's (1 + k + k(k+1)/2);
        dof: points − the design's rank; estimated: whether ``dof`` ≥ :data:`MIN_TEXTURE_DOF`.
    """

    std: float
    radius: float
    points: int
    coefficients: int
    dof: int
    estimated: bool

    def as_dict(self) -> dict:
        """JSON-able."""
        return dataclasses.asdict(self)


def quadratic_design(d: np.ndarray) -> np.ndarray:
    """Columns 1, dᵢ and dᵢdⱼ (i ≤ j) of a full quadratic in d (N, k); shape (N, 1 + k + k(k+1)/2)."""
    i, j = np.triu_indices(d.shape[1])
    return np.hstack([np.ones((len(d), 1)), d, d[:, i] * d[:, j]])


def cost_texture(points: np.ndarray, costs: np.ndarray, centre: np.ndarray,
                 radius: float | None = None) -> Texture:
    """σ_τ: the residual std of a least-squares full quadratic through the finite-cost points in the box
    |z − centre| ≤ ``radius`` (every unknown), σ_τ² = Σe² / (n − rank).

    Args:
        points: (N, k) scaled unknowns; costs: (N,); centre: (k,), the descent's end.
        radius: the box's half-width; ``None``: the first of :data:`TEXTURE_RADII` with enough points (the
            widest if none has).
    """
    if radius is None:
        for r in TEXTURE_RADII:
            out = cost_texture(points, costs, centre, r)
            if out.estimated:
                return out
        return out
    centre = np.asarray(centre, float)
    p = 1 + centre.size + centre.size * (centre.size + 1) // 2
    points = np.asarray(points, float).reshape(-1, centre.size)
    costs = np.asarray(costs, float)
    near = np.all(np.abs(points - centre) <= radius, axis=1) & np.isfinite(costs)
    n = int(np.count_nonzero(near))
    if n == 0:
        return Texture(0.0, radius, 0, p, 0, False)
    design = quadratic_design((points[near] - centre) / radius)  # scaled to the box: a well-posed design
    coef, _, rank, _ = np.linalg.lstsq(design, costs[near], rcond=None)
    dof = n - int(rank)
    if dof < MIN_TEXTURE_DOF:
        return Texture(0.0, radius, n, p, dof, False)
    e = costs[near] - design @ coef
    return Texture(float(np.sqrt(e @ e / dof)), radius, n, p, dof, True)


def texture_covariance(jacobian: np.ndarray, texture_std: float) -> np.ndarray:
    """σ_τ·(JᵀJ)⁺, (k, k): where the cost's smooth part Σr² ≈ c_min + δᵀJᵀJδ rises by σ_τ per std.

    Args:
        jacobian: ∂r/∂z at the end (R, k), the rows of every term of the cost (a prior's too).
    """
    j = np.asarray(jacobian, float)
    return float(texture_std) * np.linalg.pinv(j.T @ j)


def texture_std(points: np.ndarray, costs: np.ndarray, end: np.ndarray,
                jacobian: np.ndarray) -> tuple[Texture, np.ndarray]:
    """σ_τ about a descent's ``end`` (:func:`cost_texture`) and the std it adds to each unknown,
    √diag(σ_τ·(JᵀJ)⁺) (k,) (:func:`texture_covariance`)."""
    texture = cost_texture(points, costs, end)
    return texture, np.sqrt(np.clip(np.diag(texture_covariance(jacobian, texture.std)), 0, None))

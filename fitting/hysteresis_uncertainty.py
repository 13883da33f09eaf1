"""Standard deviations of a hysteresis fit that count the residual's correlation in time.

The residual of a tensile test is correlated along each crosshead ramp, so the Fisher (i.i.d.)
covariance is too narrow; :func:`cluster_robust_covariance` is the sandwich with one cluster per
ramp (:func:`ramp_clusters`), docs/hysteresis.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .hysteresis import HysteresisProblem

def ramp_clusters(problem: HysteresisProblem, width: int | None = None) -> np.ndarray:
    """The crosshead ramp of every padded sample, shape (T·width,): one label per test, cycle and branch
    (:func:`fitting.material.residuals.branch_and_cycle`); padding gets its own labels.

    Args:
        problem: the tests; width: the padded record length (default the problem's own)."""
    from .material.residuals import branch_and_cycle

    width = problem.mask.shape[1] if width is None else width
    labels = np.empty((problem.mask.shape[0], width), np.int64)
    for i, d in enumerate(problem.drive_displacement_m):
        loading, cycle = branch_and_cycle(np.asarray(d))
        ramp = 2 * cycle + (~loading)
        labels[i, : ramp.size] = ramp
        labels[i, ramp.size:] = -1
    offsets = (np.arange(problem.mask.shape[0]) * (2 * width + 2))[:, None]
    return (labels + 1 + offsets).ravel()


def cluster_robust_covariance(jacobian: np.ndarray, residual: np.ndarray, clusters: np.ndarray) -> np.ndarray:
    """Covariance of θ, robust to residuals correlated within clusters (the crosshead ramps).

    The sandwich (JᵀJ)⁻¹·(Σ_c g_c g_cᵀ)·(JᵀJ)⁻¹·C/(C − 1), g_c = Σ_{t∈c} J_tᵀ r_t over the samples
    of cluster c (Liang & Zeger 1986; C clusters).  For white residuals it has the expectation of
    the Gauss–Newton σ²(JᵀJ)⁻¹; where the residual is correlated along a ramp — the displacement
    noise passing through the fitted ramps, or a model error that is smooth in time — it counts
    each ramp as the one piece of evidence it is, not as its n samples.

    Args:
        jacobian: ∂r/∂θ at the optimum, shape (M, k).
        residual: r there, shape (M,).
        clusters: an integer label per row, shape (M,).

    Returns:
        The covariance of θ, shape (k, k).
    """
    jac = np.asarray(jacobian, float)
    scores = jac * np.asarray(residual, float)[:, None]
    labels, index = np.unique(clusters, return_inverse=True)
    g = np.zeros((labels.size, jac.shape[1]))
    np.add.at(g, index, scores)
    used = int(np.count_nonzero(np.any(g != 0.0, axis=1)))
    bread = np.linalg.pinv(jac.T @ jac)
    return bread @ (g.T @ g) @ bread * (used / max(used - 1, 1))

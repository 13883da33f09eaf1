"""The friction fit's coupling to the material it holds fixed: what its uncertainty passes on, and a joint descent.

The spectral fit holds p1–p5 at the hysteresis fit's values m̂, which are uncertain. Two things follow:

1. **Conditioning** (:func:`material_conditioning`). A two-step estimate inherits
   (∂θ̂/∂m) Σ_m (∂θ̂/∂m)ᵀ (Murphy & Topel 1985): the fine residuals with each material parameter
   moved by its std give the shift a refit would make (:func:`material_shift_covariance`).
2. **A joint descent** (:func:`joint_material_descent`; ``fit-friction --no-joint-material`` holds p1–p5).
   Where a material parameter's std moves the friction by more than :data:`COUPLED_FRACTION` of the
   friction's own std, the spectra carry information about it that the hysteresis test lacks: it
   is fitted with the friction, its hysteresis value and std as a Gaussian prior.

On rig-baseline rail A, p3 + 1σ (0.15 %) moved H by 3.3·10⁻⁵ m/N against its std 1.6·10⁻⁵ (docs/friction.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxchain.resume import ResumeState

COUPLED_FRACTION = 0.5
"""A material parameter is fitted with the friction when its std moves some friction unknown by
more than this fraction of that unknown's own std (from the spectra alone)."""

JOINT_ITERATIONS = 10
"""Iterations of the joint descent: Broyden updates, from the friction's and the conditioning's secants
at first and fresh central differences every :data:`fitting.fidelity.FINE_REFRESH` updates after."""


def material_shift_covariance(jacobian: np.ndarray, residuals: np.ndarray,
                              perturbed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The covariance of θ that the uncertainty of parameters the fit holds fixed passes on to it.

    Row j of ``perturbed`` is the residual vector with fixed parameter j moved by its std σ_j; the
    refit that would follow moves θ by s_j = −J⁺(r_j − r) (first order), and with the σ_j
    independent the covariance is Σ_j s_j s_jᵀ.

    Args:
        jacobian: (R, k) and residuals: (R,) at the fit (rows past those of ``perturbed``, e.g. a
            prior's, do not move with the fixed parameters).
        perturbed: (m, R') with R' ≤ R, one row per fixed parameter moved by its std.

    Returns:
        (covariance (k, k), shifts s_j (m, k)).
    """
    perturbed = np.atleast_2d(np.asarray(perturbed, float))
    delta = np.zeros((perturbed.shape[0], residuals.size))
    delta[:, :perturbed.shape[1]] = perturbed - residuals[None, :perturbed.shape[1]]
    shifts = -(np.linalg.pinv(jacobian) @ delta.T).T
    return shifts.T @ shifts, shifts


@dataclasses.dataclass(frozen=True)
class MaterialCoupling:
    """The fine residuals' response to the fixed material parameters, at the fit.

    Attributes:
        fields: the material parameters (fields of ZenerParams or EffectParams), (m,).
        values: their fixed values and std: their standard deviations, SI, (m,).
        columns: ∂r/∂(m/scale) over +σ, the secants of the spectral residuals, (R', m).
        shifts: the refit's move of the scaled unknowns for each moved by its std, (m, k).
    """

    fields: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    columns: np.ndarray
    shifts: np.ndarray

    def covariance(self, keep=None) -> np.ndarray:
        """Σ_j s_j s_jᵀ over the fields ``keep`` (default all), (k, k) in the scaled unknowns."""
        s = self.shifts if keep is None else self.shifts[[self.fields.index(f) for f in keep]]
        return s.T @ s

    def coupled(self, own_std: np.ndarray) -> tuple[str, ...]:
        """The fields whose std moves some unknown by more than :data:`COUPLED_FRACTION` of ``own_std`` (k,)."""
        ratio = np.abs(self.shifts) / np.where(own_std > 0, own_std, np.inf)[None]
        return tuple(f for f, r in zip(self.fields, ratio) if np.max(r) > COUPLED_FRACTION)

    def shifts_si(self, names, scale: np.ndarray) -> dict[str, dict[str, float]]:
        """{field: {unknown: its shift, SI}}."""
        return {f: dict(zip(names, map(float, s * scale))) for f, s in zip(self.fields, self.shifts)}


def fixed_fields(spec) -> dict[str, float]:
    """The fixed parameters of ``spec`` a material fit has stds for: Zener_M's and its effects', SI."""
    from jaxchain.effects import EFFECT_FIELDS

    fixed = {f.name: float(getattr(spec.material, f.name)) for f in dataclasses.fields(spec.material)}
    fixed |= {f: float(getattr(spec.effect_params, f)) for e in sorted(spec.effects) for f in EFFECT_FIELDS[e]}
    return {f: v for f, v in fixed.items() if f not in spec.names}


def material_conditioning(fine_model, fit_data, spec, theta_range: np.ndarray, dt_s: float, theta: np.ndarray,
                          material_std: dict[str, float], jacobian: np.ndarray, residuals: np.ndarray,
                          state: ResumeState | None, key: str = "material_conditioning") -> MaterialCoupling | None:
    """The fine residuals at θ, and at θ with each fixed parameter of ``material_std`` moved by its std, in
    one batched simulation of the fit's runs; the refit's shifts (:func:`material_shift_covariance`).
    Kept in ``state[key]``.

    Args:
        spec: the fit's model spec; jacobian (R, k) and residuals (R,): the fine descent's end, in
            the scaled unknowns.
        material_std: {field of ZenerParams, or of EffectParams of a switched-on effect: std, SI};
            fields ``spec`` fits, and zero or non-finite stds, are left out.

    Returns:
        None without such fields.
    """
    from .friction import RailSimulator, scaled_residuals

    fixed = fixed_fields(spec)
    fields = tuple(f for f, sd in material_std.items() if f in fixed and np.isfinite(sd) and sd > 0)
    if not fields:
        return None

    def at(fields: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The fixed values and stds of ``fields``, in their order."""
        return np.array([fixed[f] for f in fields]), np.array([material_std[f] for f in fields])

    saved = None if state is None else state.get(key)
    if saved is None:
        values, std = at(fields)
        points = np.tile(np.concatenate([theta, values]), (len(fields) + 1, 1))
        points[1:, theta.size:] += np.diag(std)
        spec_m = dataclasses.replace(spec, names=tuple(spec.names) + fields)
        span = np.vstack([np.hstack([theta_range, np.tile(values, (len(theta_range), 1))]), points])
        sim = RailSimulator(fine_model, fit_data, spec_m, span, dt_s=dt_s, float64=True)
        r = scaled_residuals(sim)[0](points / spec_m.scale)
        centre = np.concatenate([r[0], residuals[r.shape[1]:]])  # a prior's rows do not move
        _, shifts = material_shift_covariance(jacobian, centre, r[1:])
        step_z = std / spec_m.scale[theta.size:]
        saved = {"fields": list(fields), "shifts": shifts.tolist(), "columns": ((r[1:] - r[0]).T / step_z).tolist()}
        if state is not None:
            state[key] = saved
    # In the saved fields' order, which the columns and shifts have: a resumed close loop reads its stds
    # back from a state written with sorted keys, so ``material_std``'s own order may be another.
    fields = tuple(saved["fields"])
    return MaterialCoupling(fields, *at(fields), np.asarray(saved["columns"], float),
                            np.asarray(saved["shifts"], float))


def joint_material_descent(fine_sim, coupling: MaterialCoupling, freed: tuple[str, ...], descent, s2: float, *,
                           prior: np.ndarray | None, prior_weight: float, theta_range: np.ndarray,
                           state: ResumeState | None, progress: bool, label: str, std, log=None):
    """Descend on the friction and the ``freed`` material parameters together, from the friction fit's end.

    The cost is the spectral one plus the material's prior s²·Σ((m − m̂)/σ)², with s² the spectral
    misfit per effective degree of freedom: in the spectra's units, the hysteresis fit's estimate and
    std as a Gaussian prior.  The first Jacobian is the friction descent's with the conditioning's
    secants beside it; Broyden updates (:func:`fitting.fidelity.broyden_descent`) and fresh central
    differences of all the joint unknowns every :data:`fitting.fidelity.FINE_REFRESH` updates follow
    (on a virtual rig the secants alone, 4 iterations, stopped at twice the data's own cost).

    Args:
        fine_sim: the friction fit's fine RailSimulator.
        coupling: its :func:`material_conditioning` at the descent's end.
        freed: the fields to fit (:meth:`MaterialCoupling.coupled`).
        descent: the friction fit's :class:`fitting.fidelity.FineDescent`.
        s2: its spectral misfit per effective degree of freedom.
        prior: the friction fit's own prior on the friction, if any.
        prior_weight: its weight.
        theta_range: the friction's range (C, k) the fit's step is stable for.
        state: where the descent's progress is kept (key ``joint_material``).
        progress: show a progress bar.
        label: its label.
        std: (J, r) → the std of the joint scaled unknowns, the descent's stopping rule.
        log: a :class:`fitting.cost_texture.CostLog` of the joint points simulated, or None.

    Returns:
        (the joint spec — the friction fit's names and the freed fields, whose prior centre is the
        spec's own material —, the joint descent's :class:`fitting.fidelity.FineDescent`).
    """
    from .fidelity import FINE_COST_RTOL, FINE_REFRESH, FINE_STD_FRACTION, broyden_descent
    from .friction import RailSimulator, scaled_residuals

    spec = fine_sim.spec
    k, idx = len(spec.names), [coupling.fields.index(f) for f in freed]
    spec_j = dataclasses.replace(spec, names=tuple(spec.names) + freed)
    scale = spec_j.scale
    values, sigma_z = coupling.values[idx], coupling.std[idx] / scale[k:]
    centre = np.concatenate([np.zeros(k) if prior is None else np.asarray(prior, float), values])
    weight = np.concatenate([np.full(k, prior_weight if prior is not None else 0.0), s2 / sigma_z**2])
    span = np.hstack([theta_range, np.tile(values, (len(theta_range), 1))])
    span = np.vstack([span, np.concatenate([descent.z * scale[:k], values + 3 * coupling.std[idx]])[None],
                      np.concatenate([descent.z * scale[:k], values - 3 * coupling.std[idx]])[None]])
    sim = RailSimulator(fine_sim.model, fine_sim.data, spec_j, span, dt_s=fine_sim.dt_s, float64=True)
    res, jac = scaled_residuals(sim, centre, weight, log=log)
    spectral = coupling.columns.shape[0]
    J0 = np.vstack([np.hstack([descent.jacobian[:spectral], coupling.columns[:, idx]]),
                    np.diag(np.sqrt(weight))])
    z0 = np.concatenate([descent.z, values / scale[k:]])
    fd = broyden_descent(res, jac, z0, iterations=JOINT_ITERATIONS, state=state, key="joint_material",
                         progress=progress, label=label, refresh_every=FINE_REFRESH, cost_rtol=FINE_COST_RTOL, std=std,
                         std_fraction=FINE_STD_FRACTION, jacobian0=J0)
    return spec_j, fd

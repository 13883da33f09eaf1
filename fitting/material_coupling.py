"""What the uncertainty of the material the friction fit holds fixed passes on to the friction.

The spectral fit holds p1–p5 at the hysteresis fit's values m̂, which are uncertain: a two-step
estimate, whose second step inherits (∂θ̂/∂m) Σ_m (∂θ̂/∂m)ᵀ (Murphy & Topel 1985). The fine
residuals with each material parameter moved by its std give the shift a refit would make
(:func:`material_conditioning`, :func:`material_shift_covariance`). On rig-baseline rail A,
p3 + 1σ (0.15 %) moved H by 3.3·10⁻⁵ m/N against its spectral std of 1.6·10⁻⁵ (docs/friction.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxchain.resume import ResumeState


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
        shifts: the refit's move of the scaled unknowns for each moved by its std, (m, k).
    """

    fields: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    shifts: np.ndarray

    def covariance(self) -> np.ndarray:
        """Σ_j s_j s_jᵀ, (k, k) in the scaled unknowns."""
        return self.shifts.T @ self.shifts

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
    values, std = np.array([fixed[f] for f in fields]), np.array([material_std[f] for f in fields])
    saved = None if state is None else state.get(key)
    if saved is None:
        points = np.tile(np.concatenate([theta, values]), (len(fields) + 1, 1))
        points[1:, theta.size:] += np.diag(std)
        spec_m = dataclasses.replace(spec, names=tuple(spec.names) + fields)
        span = np.vstack([np.hstack([theta_range, np.tile(values, (len(theta_range), 1))]), points])
        sim = RailSimulator(fine_model, fit_data, spec_m, span, dt_s=dt_s, float64=True)
        r = scaled_residuals(sim)[0](points / spec_m.scale)
        centre = np.concatenate([r[0], residuals[r.shape[1]:]])  # a prior's rows do not move
        _, shifts = material_shift_covariance(jacobian, centre, r[1:])
        saved = {"fields": list(fields), "shifts": shifts.tolist()}
        if state is not None:
            state[key] = saved
    return MaterialCoupling(tuple(saved["fields"]), values, std, np.asarray(saved["shifts"], float))

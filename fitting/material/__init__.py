"""Material effects in tensile hysteresis tests: residual analysis, signatures, diagnosis.

The hysteresis half of closing the loop (issue 6): fit the base Zener_M model
(:func:`fitting.hysteresis.fit_hysteresis`), analyse what it leaves in the
force residual (measured − model), rank the material effects of the catalog
(the ``"material"`` entries of :data:`jaxchain.effects.REGISTRY`) by how well the residual's
structure matches each one's signature, fit the top candidates together with
p1–p5 (the same tensile model with the effect switched on,
:mod:`fitting.tensile`), and keep an effect only when it predicts held-out
tests better.  Effects are added one after another, each
round starting from the model improved by the previous one.

Residual analysis (:mod:`~fitting.material.residuals`)
-------------------------------------------------------
The residual r = measured − model at every sample is binned against the
crosshead rate, the force level (the model's force, free of noise), the cycle
number and the branch (loading: crosshead moving out; unloading: moving back;
cycle c is the c-th loading ramp with the unloading that follows it, cycle 0
the first loading from the unstretched sample).  Cycle-to-cycle drift is the
trend and spread of the per-cycle residual means.  The force noise σ is
estimated from the measured force alone: for white noise the second
difference has standard deviation √6·σ, and its median absolute deviation
(×1.4826) ignores the few samples at the reversals where the signal itself
bends (:func:`estimate_force_noise`).  The **structure score**
s = 1 − σ²/MSE is the fraction of the residual's variance that is not noise:
0 for a model that leaves only noise, near 1 for a structured misfit; the
residual counts as noise when s < :data:`NOISE_STRUCTURE_LIMIT` (RMSE within
12 % of σ: the displacement noise reaches the model through the fitted
crosshead ramps and leaves a few per cent above σ even with the true law).
The lag-1 autocorrelation of the residual, which also estimates s when the
structured part is smooth, is reported per test beside it.

Signatures (each registry entry's ``signature``)
------------------------------------------------
``maxwell2`` — a second Maxwell arm with a relaxation time unlike the first
arm's.  A slower arm keeps relaxing over several cycles where the base model
has settled after the first: the residual's cycle mean **drifts from cycle to
cycle**, most in the slow tests.  A faster (or slower) arm changes the loop's
width with the rate in a way one arm cannot: the **loading–unloading
asymmetry of the residual changes with the rate**.

``stiffening`` — k1 + p6·Δq⁺, a convex elastic force–deformation curve.
No new time scale, so no drift; the residual **grows with the force level**
(deformation), **with the same sign at all rates**.

Binned, these are (``ResidualAnalysis.statistics``; a *share* is the fraction
of the residual's structured variance MSE − σ² carried by the means over the
named groups, a χ²/dof compares group means with their standard error σ/√n,
1 meaning noise): ``drift_share`` (test × cycle beyond test) and
``drift_chi2``; ``asymmetry_share`` (rate × branch beyond rate) and
``asymmetry_rate_chi2``; ``force_share`` (force bin × branch, pooled over the
rates), ``force_chi2`` and ``force_consistency`` = Σ_bins |Σ_rates m| /
Σ_bins Σ_rates |m| ∈ [0, 1] (1 when every rate's bin mean has the same sign).
:func:`signature_scores` condenses them: maxwell2 = drift_share +
asymmetry_share, stiffening = force_share · force_consistency.

**The ranking uses each signature in its exact form** (:mod:`~fitting.material.templates`):
the force the effect adds at vanishing strength (a unit second arm with τ3 in
each decade from 1 ms to 1000 s; ∂F/∂p6 at p6 = 0), with what p1–p5 can
absorb projected out, matched against the residual.  The gain is the share of
the structured residual one Gauss–Newton step with that template would
remove (a score test).  It is cheap (one Jacobian) and, unlike the binned
scores, separates a fast second arm from stiffening: after the base fit has
compensated, both leave rate-dependent loops with force-level structure.  On
the synthetic tests of tests/test_material_effects.py the gains are 0.97
(maxwell2) / 0.00 (stiffening) on slow-arm data, 0.68 / 0.97 on stiffening
data, 0.10 / 0.18 on data without an effect; the binned scores put the
candidates in the same order there, with much smaller margins.  The
ranking only orders the fits; the decision is the fits'.

Choosing honestly (:mod:`~fitting.material.diagnosis`)
-------------------------------------------------------
A candidate is fitted with p1–p5 and its own parameters together, by
Levenberg–Marquardt on the force residual with a forward-mode JAX Jacobian
(:data:`~fitting.material.extended.FIT_STARTS` starts for the effect's
parameters, from its registry entry, all at once:
``maxwell2`` relaxation times one per decade from 1 ms to 1000 s, arm
stiffness p1/2; ``stiffening`` p6 from 0 to a doubling of k1 at the largest
deformation; p1–p5 start from the model it is added to).  The base fit is
first refined by the same solver, so that no candidate is credited with what
more iterations of the base model would have given.  A candidate is judged
**on tests it was not fitted to** (:mod:`~fitting.material.holdout`): the
model with and without it are refitted without each of three folds of tests
(a Latin square over rate × level) and predict the fold; it is **accepted
only if the held-out RMSE falls by at least 2 % and falls on more than half
of the tests, and the fit to all tests lowers the RMSE by 2 %**
(:class:`fitting.select.HeldOutRule`).  No parameter count or
sample size enters, so the residual's correlation along each crosshead ramp
(which made a BIC over all samples credit any extra parameter) does not
either.  Of the candidates that pass in a round the one with the largest
held-out drop is added; the next round looks for a further effect on top of
it.  On data without an effect nothing is added.  What the final model
leaves above the noise is summarised by :mod:`~fitting.material.leftover`.
"""

from .diagnosis import MaterialDecision, MaterialDiagnosis, diagnose_material
from .extended import FIT_STARTS, EffectFit, effect_values, fit_with_effects, model_residual
from .holdout import HOLDOUT_FOLDS, HeldOutError, held_out_error, holdout_folds
from .leftover import MaterialLeftover, material_leftover
from .residuals import (
    FORCE_BINS,
    NOISE_STRUCTURE_LIMIT,
    ResidualAnalysis,
    analyse_residuals,
    branch_and_cycle,
    estimate_force_noise,
    signature_scores,
)
from .templates import template_gains

__all__ = [
    "FIT_STARTS", "FORCE_BINS", "HOLDOUT_FOLDS", "NOISE_STRUCTURE_LIMIT", "EffectFit", "HeldOutError",
    "MaterialDecision", "MaterialDiagnosis", "MaterialLeftover", "held_out_error", "holdout_folds", "material_leftover",
    "ResidualAnalysis", "analyse_residuals", "branch_and_cycle", "diagnose_material", "effect_values",
    "estimate_force_noise", "fit_with_effects", "model_residual", "signature_scores", "template_gains",
]

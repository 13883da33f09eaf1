"""One model-selection rule for adding an effect, in the material phase and the close loop alike.

A candidate effect is fitted on top of the current model; it is accepted when
the **BIC gain** G = BIC(without) − BIC(with) exceeds ``min_bic_gain`` (one
sign convention everywhere: a positive gain is evidence for the effect) *and*
the error (the hysteresis RMSE, the spectral error of the runs) falls by at
least the fraction ``min_error_drop``.  The second condition is needed
because BIC assumes white residuals, which neither fit has: the displacement
noise reaches the tensile model through the fitted crosshead ramps, and
neighbouring Welch bins are correlated, so any extra parameter absorbs a
little.  Of the candidates of a round that pass, the one with the largest
gain is added.

BIC = n·ln(RSS/n) + k·ln n with n the number of independent observations
(all samples of the tensile tests; for the spectra :func:`spectral_n_eff`: the
weighted bins' Kish effective number, divided by the correlation of
neighbouring Hann-windowed Welch bins).  k counts every parameter the
candidate brings, the ones read off the residual (a gear ratio, cavities)
as well as the fitted ones.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from jaxchain.spectra import bin_correlation_factor, hann, welch_effective_segments

T = TypeVar("T")


def bic(rss: float, n: float, k: int) -> float:
    """n·ln(RSS/n) + k·ln n (RSS floored at 1e-300)."""
    return n * math.log(max(rss, 1e-300) / n) + k * math.log(n)


def welch_dof(samples: int, segment: int) -> float:
    """Degrees of freedom ν = 2·S_eff of a Welch PSD bin: Hann segments of ``segment`` samples, 50 %
    overlap, over ``samples`` (S_eff: :func:`jaxchain.spectra.welch_effective_segments`)."""
    step = segment // 2
    segments = max(1, (samples - segment) // step + 1)
    return 2.0 * welch_effective_segments(segments, hann(segment), step)


def bin_correlation(segment: int) -> float:
    """How many adjacent bins of a Hann-windowed periodogram of ``segment`` samples carry one independent
    value (:func:`jaxchain.spectra.bin_correlation_factor`; 35/18 ≈ 1.94)."""
    return bin_correlation_factor(hann(segment))


def spectral_n_eff(weights: np.ndarray, segment: int) -> float:
    """Independent observations in weighted dB residuals (B, F): Σ over runs of Kish's effective
    number (Σw)²/Σw², over :func:`bin_correlation`."""
    w = np.asarray(weights, float)
    kish = np.sum(w, axis=-1) ** 2 / np.maximum(np.sum(w**2, axis=-1), 1e-300)
    return max(float(np.sum(kish)) / bin_correlation(segment), 1.0)


@dataclasses.dataclass(frozen=True)
class SelectionRule:
    """The thresholds of :func:`SelectionRule.reasons`.

    Attributes:
        min_bic_gain: the BIC gain must exceed this (10: "very strong" evidence on Kass and Raftery's scale).
        min_error_drop: the error must fall by at least this fraction of its value without the effect.
    """

    min_bic_gain: float = 10.0
    min_error_drop: float = 0.02

    def reasons(self, bic_gain: float, error_before: float, error_after: float) -> list[str]:
        """Why a candidate is not accepted, in words (empty: accepted)."""
        drop = 1.0 - error_after / error_before
        out = []
        if not bic_gain > self.min_bic_gain:
            out.append(f"BIC gain {bic_gain:.1f} is not above {self.min_bic_gain:g}")
        if not drop >= self.min_error_drop:
            out.append(f"the error falls by {drop:.2%}, less than {self.min_error_drop:.0%}")
        return out

    def accepts(self, bic_gain: float, error_before: float, error_after: float) -> bool:
        """Whether the candidate passes both thresholds."""
        return not self.reasons(bic_gain, error_before, error_after)


RUN_RULE = SelectionRule(min_bic_gain=10.0, min_error_drop=0.05)
"""The run-side effects of the close loop: the spectral error of the fitted runs must fall by 5 %."""


def held_out_reasons(rule: SelectionRule, runs: int, bic_gain: float, error_before: float,
                     error_after: float) -> list[str]:
    """Why a candidate fails on the runs it was not fitted on, in words (empty: it passes): there must
    be such runs, its BIC gain on them must exceed ``rule.min_bic_gain`` and their error must fall."""
    if runs == 0:
        return ["no run to judge it on"]
    out = []
    if not bic_gain > rule.min_bic_gain:
        out.append(f"BIC gain {bic_gain:.1f} is not above {rule.min_bic_gain:g}")
    if not error_after < error_before:
        out.append(f"the error does not fall ({error_before:.2f} → {error_after:.2f} dB)")
    return out


def best_accepted(candidates: Sequence[T], passes: Callable[[T], bool], gain: Callable[[T], float]) -> T | None:
    """The candidate with the largest gain among those that pass (the first on ties), or None."""
    passing = [c for c in candidates if passes(c)]
    return max(passing, key=gain) if passing else None


@dataclasses.dataclass(frozen=True)
class HeldOutRule:
    """Out-of-sample acceptance of a material effect (:mod:`fitting.material.holdout`).

    The model with and without the candidate are both refitted without each fold of tests and
    judged on the fold; the candidate is accepted when the held-out RMSE falls by at least
    ``min_error_drop``, the held-out RMSE of more than ``min_test_share`` of the tests falls, *and* the
    fit to all tests lowers the RMSE by ``min_fit_drop`` (the effect explains a material share of the
    residual: with few tests the folds' refits move more than a negligible effect adds, and a held-out
    gain that the fit itself does not show is that spread — a 74 µs arm on three tests of stiffening data:
    held-out −2.3 %, fit −0.3 %).
    No parameter count or sample size enters: an effect that only fits the fitted tests' noise
    raises the held-out error (a spurious parameter costs about σ² per parameter and held-out
    sample set), so the rule binds where the residual is white as well as where it is correlated.

    Attributes:
        min_error_drop: the held-out RMSE must fall by at least this fraction.
        min_test_share: the share of tests whose held-out RMSE falls must exceed this.
        min_fit_drop: the RMSE of the fit to all tests must fall by at least this fraction.
    """

    min_error_drop: float = 0.02
    min_test_share: float = 0.5
    min_fit_drop: float = 0.02

    def reasons(self, rmse_before: float, rmse_after: float, per_test_before: dict[str, float],
                per_test_after: dict[str, float], fit_rmse_before: float, fit_rmse_after: float) -> list[str]:
        """Why a candidate is not accepted, in words (empty: accepted); held-out RMSE before and after, per
        test, and the RMSE of the fits to all tests."""
        drop = 1.0 - rmse_after / rmse_before
        fit_drop = 1.0 - fit_rmse_after / fit_rmse_before
        better = sum(per_test_after[k] < v for k, v in per_test_before.items())
        out = []
        if not drop >= self.min_error_drop:
            out.append(f"the held-out RMSE falls by {drop:.2%}, less than {self.min_error_drop:.0%}")
        if not better > self.min_test_share * len(per_test_before):
            out.append(f"the held-out RMSE falls on {better} of {len(per_test_before)} tests, "
                       f"not more than {self.min_test_share:.0%}")
        if not fit_drop >= self.min_fit_drop:
            out.append(f"the fit to all tests lowers the RMSE by {fit_drop:.2%}, less than {self.min_fit_drop:.0%}")
        return out


MATERIAL_HOLDOUT_RULE = HeldOutRule()
"""The material phase's acceptance (:func:`fitting.material.diagnose_material`): held-out RMSE −2 %,
better on most held-out tests, and the fit's RMSE −2 %."""

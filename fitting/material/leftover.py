"""What the final material model leaves above the noise, and where: the leftover residual's signature.

The residual of the final model (:class:`fitting.material.residuals.ResidualAnalysis`) is summarised
along the five axes a material effect would show on: the crosshead **rate**, the force **level**,
the **cycle**, the **branch** (loading / unloading) and the cycle-to-cycle **drift** of each test.
Each group's *excess* is √max(MSE − σ², 0), the RMS beyond the noise σ that the data give
(:func:`fitting.material.residuals.estimate_force_noise`, from the measured force alone, not from
any truth); the group with the largest excess names where the model falls short.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .residuals import NOISE_STRUCTURE_LIMIT, ResidualAnalysis

COLUMNS = ("aspect", "group", "samples", "mean_N", "rmse_N", "excess_N", "slope_N_per_cycle")
"""The columns of :attr:`MaterialLeftover.signature`."""


def _excess(rmse: np.ndarray, sigma: float) -> np.ndarray:
    return np.sqrt(np.maximum(np.square(rmse) - sigma**2, 0.0))


def _pooled(frame: pd.DataFrame, key: str) -> pd.DataFrame:
    """Sample-weighted mean and RMS over the rows of each ``key``."""
    w = frame.samples.to_numpy(float)
    g = frame.assign(_w=w, _m=w * frame.mean_N, _s=w * frame.rmse_N**2).groupby(key, sort=True)
    out = g[["_w", "_m", "_s"]].sum()
    return pd.DataFrame({"group": out.index, "samples": out._w.to_numpy(int), "mean_N": (out._m / out._w).to_numpy(),
                         "rmse_N": np.sqrt(out._s / out._w).to_numpy()})


@dataclasses.dataclass(frozen=True)
class MaterialLeftover:
    """The final material model's residual beyond the noise, with its signature.

    Attributes:
        model: the model the residual belongs to (e.g. "base + maxwell2").
        rmse_N: RMS residual; noise_N: the force noise σ estimated from the data.
        excess_N: √max(MSE − σ², 0), the RMS beyond the noise.
        structure: 1 − σ²/MSE; above_noise: structure ≥ :data:`NOISE_STRUCTURE_LIMIT`.
        signature: one row per group of each aspect (:data:`COLUMNS`): ``aspect`` ("rate", "level",
            "cycle", "branch", "drift"), ``group`` (mm/s, the level bin's centre in N, the cycle
            number, "loading"/"unloading", the test id), ``samples``, ``mean_N``, ``rmse_N``,
            ``excess_N`` and, for drift rows, ``slope_N_per_cycle`` (NaN elsewhere).
        largest: {aspect: the group with the largest excess} (where the model falls short most).
    """

    model: str
    rmse_N: float
    noise_N: float
    excess_N: float
    structure: float
    above_noise: bool
    signature: pd.DataFrame
    largest: dict[str, str]

    def summary(self) -> str:
        """One paragraph: the excess and, per aspect, the group that carries most of it."""
        head = (f"leftover material residual ({self.model}): RMSE {self.rmse_N:.3f} N against {self.noise_N:.3f} N "
                f"of noise, {self.excess_N:.3f} N beyond it ({'above the noise' if self.above_noise else 'noise'})")
        rows = []
        for aspect, group in self.largest.items():
            r = self.signature[(self.signature.aspect == aspect) & (self.signature.group.astype(str) == group)].iloc[0]
            rows.append(f"{aspect} {group}: excess {r.excess_N:.3f} N, mean {r.mean_N:+.3f} N")
        return head + ("; largest by " + "; ".join(rows) if rows else "")

    def to_json_dict(self) -> dict:
        """JSON-ready: the scalars, ``largest`` and the signature table as records."""
        table = self.signature.astype({"group": str}).replace({np.nan: None})
        return {"model": self.model, "rmse_N": self.rmse_N, "noise_N": self.noise_N, "excess_N": self.excess_N,
                "structure": self.structure, "above_noise": self.above_noise, "largest": dict(self.largest),
                "signature": table.to_dict(orient="records")}


def material_leftover(analysis: ResidualAnalysis) -> MaterialLeftover:
    """The leftover residual's signature from the final model's residual analysis."""
    sigma = analysis.noise_N
    parts = [
        analysis.by_rate[["rate_mm_s", "samples", "mean_N", "rmse_N"]].rename(columns={"rate_mm_s": "group"})
        .assign(aspect="rate"),
        _pooled(analysis.by_force.rename(columns={"force_bin_N": "level"}), "level").assign(aspect="level"),
        _pooled(analysis.by_cycle, "cycle").assign(aspect="cycle"),
        _pooled(analysis.by_branch, "branch").assign(aspect="branch"),
    ]
    drift = analysis.drift.merge(analysis.per_test[["test_id", "samples", "mean_N", "rmse_N"]], on="test_id")
    parts.append(drift.rename(columns={"test_id": "group"})[["group", "samples", "mean_N", "rmse_N",
                                                             "slope_N_per_cycle"]].assign(aspect="drift"))
    table = pd.concat(parts, ignore_index=True)
    table["excess_N"] = _excess(table.rmse_N.to_numpy(), sigma)
    if "slope_N_per_cycle" not in table:
        table["slope_N_per_cycle"] = np.nan
    table = table[list(COLUMNS)]
    largest = {a: str(g.group.iloc[int(np.argmax(g.excess_N.to_numpy()))])
               for a, g in table.groupby("aspect", sort=False)}
    return MaterialLeftover(
        model=analysis.label, rmse_N=analysis.rmse_N, noise_N=sigma,
        excess_N=float(_excess(np.array([analysis.rmse_N]), sigma)[0]), structure=analysis.structure_score,
        above_noise=analysis.structure_score >= NOISE_STRUCTURE_LIMIT, signature=table, largest=largest)


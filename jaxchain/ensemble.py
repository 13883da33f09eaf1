"""Thousands of variants in one compiled computation, metrics per variant as a DataFrame.

A variant table (one row per variant, columns named after parameters, see
:data:`VARIANT_COLUMNS`) is turned into one parameter pytree with leaves of
shape (B,); :mod:`jaxchain.engine` runs it in chunks over all devices, and the
records are reduced to metrics after run-in and Welch spectra on the host.
Variants that diverge are flagged (``diverged``, ``diverged_at_s``,
``diverged_reason``) and their metrics are NaN; the others are unaffected.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.sharding import NamedSharding, PartitionSpec
from scipy import signal
from tqdm.auto import tqdm

from . import checks, hosts
from .convergence import TimeStepChoice, choose_step
from .drive import meshing_frequency
from .engine import DEFAULT_CHUNK, chunk_layout, chunked_advance, initial_chunks, to_chunks, variant_mesh
from .errors import InputError
from .model import RECOMMENDED_SEGMENT_LINKS, ChainModel
from .params import DriveParams, FrictionParams, ModelParams, ParameterSet, RunConditions, ZenerParams, load_params
from .rig import Rig, load_rig
from .simulate import CHUNK_S, run_time_step
from .stepper import StepperConfig

VARIANT_COLUMNS = {
    "speed_m_s": "nominal conveying speed, m/s",
    "load_kg": "goods mass on the carry strand, kg",
    "teeth": "drive sprocket teeth (a real number is allowed)",
    "rail": "slide rail: takes μ0, G, H from the parameter set",
    "mu0": "friction coefficient at rest, 1",
    "G_s_per_m": "friction gradient, s/m",
    "H_m_per_N": "friction load coefficient, m/N",
    "p1_N_per_mm": "Zener_M p1, N/mm", "p2_N_per_mm": "Zener_M p2, N/mm", "p3_Ns_per_mm": "Zener_M p3, N·s/mm",
    "p4_per_mm": "Zener_M p4, 1/mm", "p5_s_per_mm": "Zener_M p5, s/mm",
    "stiffness_scale": "multiplies p1, p2, p4",
    "k_D_N_per_m": "drive coupling stiffness, N/m", "c_D_Ns_per_m": "drive coupling damping, N·s/m",
}
"""Columns a variant table may have (any subset); the rest comes from the base run and parameters."""

RUN_COLUMN_CHECKS = {"speed_m_s": checks.speed, "load_kg": checks.load, "teeth": checks.sprocket_teeth}
"""The run conditions every variant must meet; the material and friction values are free (a fit or a stability
map may try any finite value: a variant that diverges is flagged)."""

HARMONICS = 3


@dataclasses.dataclass(frozen=True)
class EnsembleResult:
    """Metrics per variant and their spectra.

    Attributes:
        metrics: one row per variant: the variant's columns, then
            accel_rms_m_s2, accel_p2p_m_s2, speed_std_m_s, peak_inlet_force_N,
            mean_inlet_force_N, mean_drive_force_N, dominant_frequency_Hz,
            meshing_frequency_Hz, meshing_amp_h1_m_s2 … (RMS amplitude of the
            line at k·f_z), diverged, diverged_at_s, diverged_reason (empty
            for a variant that did not diverge).
        frequency_Hz: spectrum frequencies, shape (F,).
        psd: acceleration PSD after run-in, (m/s²)²/Hz, shape (B, F), row i = variant i.
        dt_s: the common integration step.
        time_step: from :func:`ensemble`, which step it used and why (:class:`TimeStepChoice`); else None.
    """

    metrics: pd.DataFrame
    frequency_Hz: np.ndarray
    psd: np.ndarray
    dt_s: float
    time_step: TimeStepChoice | None = None


def variant_params(pset: ParameterSet, base: dict, variants: pd.DataFrame) -> ModelParams:
    """A parameter pytree with leaves of shape (B,) from a variant table over a base run."""
    unknown = [c for c in variants.columns if c not in VARIANT_COLUMNS]
    if unknown:
        raise ValueError(f"unknown variant column(s) {unknown}; known: {sorted(VARIANT_COLUMNS)}")
    B = len(variants)

    def col(name, default):
        v = variants[name].to_numpy(dtype=float) if name in variants else np.full(B, float(default))
        if not np.all(np.isfinite(v)):
            raise InputError(name, f"variant column has non-finite values (row {int(np.argmin(np.isfinite(v)))})")
        return v

    for name, check in RUN_COLUMN_CHECKS.items():  # reverse running, a 2-tooth sprocket: refused as in simulate
        for i, x in enumerate(col(name, base[name])):
            try:
                check(name, x)
            except InputError as exc:
                raise InputError(name, f"variant row {i}: {exc.detail}") from None

    rails = variants["rail"].astype(str).to_numpy() if "rail" in variants else np.full(B, base["rail"])
    missing = sorted({str(r) for r in rails} - set(pset.friction))
    if missing:
        raise InputError("rail", f"rail(s) {missing} have no friction parameters; expected one of "
                                 f"{', '.join(sorted(pset.friction))}")
    per_rail = {k: np.array([float(getattr(pset.friction[r], k)) for r in rails]) for k in ("mu0", "G_s_per_m",
                                                                                            "H_m_per_N")}
    paper = pset.material.to_paper_units()
    mat = ZenerParams.from_paper_units(*(col(k, paper[k]) for k in paper))
    return ModelParams(
        material=mat,
        friction=FrictionParams(*(variants[k].to_numpy(float) if k in variants else per_rail[k]
                                  for k in ("mu0", "G_s_per_m", "H_m_per_N"))),
        drive=DriveParams(col("k_D_N_per_m", pset.drive.k_D_N_per_m), col("c_D_Ns_per_m", pset.drive.c_D_Ns_per_m)),
        run=RunConditions(col("speed_m_s", base["speed_m_s"]), col("load_kg", base["load_kg"]), col("teeth",
                                                                                                    base["teeth"])),
        stiffness_scale=col("stiffness_scale", 1.0),
    )


def record_metrics(records: dict[str, np.ndarray], speed_m_s: np.ndarray, pitch_m: float, fs: float,
                   run_in_s: float, segment_s: float = 8.192) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """Metrics and Welch PSD of records shaped (samples, B) after run-in."""
    start = min(int(round(run_in_s * fs)), records["accel_m_s2"].shape[0] // 2)

    def after_run_in(name):
        # (B, samples), each variant's samples contiguous: NumPy then reduces every row alike, so a
        # variant's metrics do not depend on how many variants are beside it
        return np.ascontiguousarray(np.asarray(records[name][start:], float).T)

    a = after_run_in("accel_m_s2")
    nper = min(a.shape[1], int(round(segment_s * fs)))
    freq, psd = signal.welch(a, fs=fs, nperseg=nper, axis=1)  # (B, F)
    df_f = freq[1] - freq[0]
    band = (freq >= 0.5) & (freq <= min(100.0, fs / 2))
    inlet = after_run_in("inlet_force_N")
    out = {
        "accel_rms_m_s2": a.std(axis=1),
        "accel_p2p_m_s2": a.max(axis=1) - a.min(axis=1),
        "speed_std_m_s": after_run_in("speed_m_s").std(axis=1),
        "peak_inlet_force_N": inlet.max(axis=1),
        "mean_inlet_force_N": inlet.mean(axis=1),
        "mean_drive_force_N": after_run_in("drive_force_N").mean(axis=1),
        "dominant_frequency_Hz": freq[band][np.argmax(psd[:, band], axis=1)],
    }
    fz = np.asarray(meshing_frequency(speed_m_s, pitch_m), float)
    out["meshing_frequency_Hz"] = fz
    for k in range(1, HARMONICS + 1):
        # RMS amplitude of the line: PSD summed over ±2 bins around k·f_z
        centre = np.rint(k * fz / df_f).astype(int)
        idx = np.clip(centre[:, None] + np.arange(-2, 3)[None, :], 0, len(freq) - 1)
        out[f"meshing_amp_h{k}_m_s2"] = np.sqrt(np.take_along_axis(psd, idx, axis=1).sum(axis=1) * df_f)
    return pd.DataFrame(out), freq, psd


def run_ensemble(model: ChainModel, p: ModelParams, duration_s: float, *, run_in_s: float = 20.0,
                 float64: bool = False, chunk: int = DEFAULT_CHUNK, devices=None, progress: bool = True,
                 dt_s: float | None = None) -> EnsembleResult:
    """Simulate B variants (leaves of ``p`` shaped (B,)) and reduce them to metrics.

    The records never leave the device chunk by chunk in time: each 2 s slice
    of all chunks is one compiled call, sharded over ``devices`` (default: all,
    those of every process after :func:`jaxchain.hosts.initialize`; every process
    then makes the same call and gets the whole result).
    """
    with jax.enable_x64(bool(float64)):
        dtype = jnp.float64 if float64 else jnp.float32
        leaves = jax.tree_util.tree_leaves(p)
        B = max(int(np.size(x)) for x in leaves)
        ts, h, _ = run_time_step(model, p, dt_s, dtype)
        mesh = variant_mesh(devices)
        c, C = chunk_layout(B, chunk, mesh.devices.size)
        cfg = StepperConfig(link_axis=0)
        fs = model.rig.sample_rate_hz
        samples = int(round(duration_s * fs))
        slice_samples = max(1, int(round(CHUNK_S * fs)))
        pc = to_chunks(p, c, C, dtype)
        state = initial_chunks(model, c, C, ts.sections, dtype)
        if any(d.process_index != jax.process_index() for d in mesh.devices.flat):  # several hosts
            spread, everywhere = NamedSharding(mesh, PartitionSpec("variants")), NamedSharding(mesh, PartitionSpec())
            pc, state = jax.tree_util.tree_map(lambda x: hosts.global_array(np.asarray(x), spread), (pc, state))
            ts = jax.tree_util.tree_map(lambda x: hosts.global_array(np.asarray(x), everywhere), ts)
        step = chunked_advance(model, cfg, slice_samples, mesh)
        pieces: dict[str, list] = {}
        done = 1
        bar = tqdm(total=samples, initial=1, unit="sample", desc=f"ensemble of {B} (dt {h:.3g} s)",
                   disable=not progress, leave=False)
        while done < samples:
            state, out = step(ts, pc, state, np.int32(done - 1))
            for k, v in out.items():
                pieces.setdefault(k, []).append(hosts.to_host(v))  # (C, slice, c)
            done += slice_samples
            bar.update(min(slice_samples, samples - bar.n))
        bar.close()
        rec = {k: np.concatenate(v, axis=1).transpose(1, 0, 2).reshape(-1, C * c)[: samples - 1, :B]
               for k, v in pieces.items()}
        first_bad = hosts.to_host(state.first_bad).reshape(-1)[:B]
    speed = np.broadcast_to(np.ravel(np.asarray(p.run.speed_m_s, float)), (B,))
    metrics, freq, psd = record_metrics(rec, speed, model.rig.pitch_m, fs, run_in_s)
    bad = first_bad >= 0
    metrics.loc[bad, metrics.columns] = np.nan
    psd[bad] = np.nan
    metrics["diverged"] = bad
    metrics["diverged_at_s"] = np.where(bad, first_bad / fs, np.nan)
    metrics["diverged_reason"] = [
        f"non-finite state (NaN or inf) from t = {k / fs:.4f} s: metrics and spectrum masked as NaN" if b else ""
        for b, k in zip(bad, first_bad)
    ]
    return EnsembleResult(metrics, freq, psd, h)


def ensemble(variants: pd.DataFrame, rig: Rig | str | None = None, params: ParameterSet | str | None = None, *,
             speed_m_s: float = 0.22, load_kg: float = 50.0, rail: str | None = None, teeth: float | None = None,
             duration_s: float = 60.0, run_in_s: float = 20.0, segment_links: int = RECOMMENDED_SEGMENT_LINKS,
             float64: bool = False, chunk: int = DEFAULT_CHUNK, progress: bool = True,
             time_step: str | float = "converged") -> EnsembleResult:
    """Simulate every row of ``variants`` (columns: :data:`VARIANT_COLUMNS`) over a base run.

    ``time_step``: 'converged' (default: the step by convergence of the few variants that bound the
    ensemble, :func:`jaxchain.convergence.choose_step`, for all), 'stable' (the stability step of the
    stiffest variant) or a step in s.

    Returns:
        :class:`EnsembleResult`: ``metrics`` has the variant table's columns first; ``time_step``
        says which step was used and why.
    """
    rig_obj = rig if isinstance(rig, Rig) else load_rig(rig)
    pset = params if isinstance(params, ParameterSet) else load_params(params)
    base = {"speed_m_s": speed_m_s, "load_kg": load_kg, "rail": rail or next(iter(pset.friction)),
            "teeth": teeth if teeth is not None else rig_obj.teeth}
    variants = variants.reset_index(drop=True)
    p = variant_params(pset, base, variants)
    from .simulate import cached_model

    model = cached_model(rig_obj, segment_links)
    choice = choose_step(model, p, time_step, duration_s=checks.duration("duration_s", duration_s,
                                                                        rig_obj.sample_rate_hz), float64=float64,
                         progress=progress)
    res = run_ensemble(model, p, duration_s, run_in_s=run_in_s, float64=float64, chunk=chunk, progress=progress,
                       dt_s=choice.dt_s)
    metrics = pd.concat([variants, res.metrics], axis=1)
    return dataclasses.replace(res, metrics=metrics, time_step=choice)

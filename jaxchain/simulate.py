"""``simulate``: one conveyor run (or a batch of variants) from rest, as a DataFrame.

The stable time step follows from the chain's highest eigenfrequency; ``simulate``
by default takes the converged one (:func:`jaxchain.convergence.choose_step`). The
run is advanced in compiled chunks of simulated time so that a progress bar can
follow it and memory stays bounded.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from . import checks
from .errors import InputError, SimulationDiverged, UnstableTimeStepError
from .linear import STEP_SAFETY, highest_angular_frequency
from .model import ChainModel, build_model
from .params import ModelParams, ParameterSet, load_params
from .rig import Rig, Run, load_rig
from .stepper import StepperConfig, TimeStep, advance, energies, initial_state, record, relaxation_is_small, time_step

if TYPE_CHECKING:
    from .convergence import TimeStepChoice

CHUNK_S = 2.0
"""Simulated time per compiled chunk, s."""

RECORD_COLUMNS = ("time_s", "accel_m_s2", "speed_m_s", "drive_force_N", "inlet_force_N")


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """A simulated run.

    Attributes:
        record: DataFrame at the sensor rate with columns time_s,
            accel_m_s2 (tracked link, logger-filtered), speed_m_s (tracked link),
            drive_force_N (sum over held links), inlet_force_N (tractive force at
            the drive inlet); for a batch, one more column ``variant``.
        dt_s: integration step used, s.
        step_limit_s: stability limit of the explicit stepper, s.
        model: the static chain model.
        fields: with ``field_every``, {'time_s': (frames,), 'force_N': (frames, n, B),
            'speed_m_s': (frames, n, B)}; else None.
        energy: with ``energy=True``, {'drive_work_J', 'friction_work_J', 'damper_loss_J',
            'kinetic_J', 'elastic_J'} each (B,); else None.
        time_step: from :func:`simulate`, which step it used and why (:class:`TimeStepChoice`); else None.
    """

    record: pd.DataFrame
    dt_s: float
    step_limit_s: float
    model: ChainModel
    fields: dict | None = None
    energy: dict | None = None
    time_step: TimeStepChoice | None = None


def cached_model(rig: Rig, segment_links: int) -> ChainModel:
    """The static model of a rig, built once (so compiled code is reused).

    Raises:
        InputError: ``segment_links`` is not a whole number that divides the links into ≥ 6 segments.
    """
    k = checks.whole("segment_links", segment_links, low=1)
    try:
        return _cached_model(rig, k)
    except ValueError as exc:  # build_model's message says which values would do
        raise InputError("segment_links", str(exc)) from None


@functools.lru_cache(maxsize=32)
def _cached_model(rig: Rig, segment_links: int) -> ChainModel:
    return build_model(rig, segment_links)


def choose_time_step(model: ChainModel, p: ModelParams, dt_s: float | None = None,
                     name: str = "dt_s") -> tuple[float, int, float]:
    """The integration step: (dt, steps per sensor sample, stability limit).

    The step is the sensor period over the fewest whole steps per sample at which it is within
    ``dt_s``, or without ``dt_s`` within STEP_SAFETY × 2/ω_max (the step is a traced value, so any
    count reuses the compiled code).  A requested ``dt_s`` beyond the limit is refused (the message
    names the option ``name``).
    """
    limit = 2.0 / highest_angular_frequency(model, p)
    period = 1.0 / model.rig.sample_rate_hz
    if dt_s is not None and dt_s > limit:
        raise UnstableTimeStepError(
            f"time step {dt_s:.3g} s exceeds the stability limit {limit:.3g} s of this chain "
            f"(highest eigenfrequency {1 / (math.pi * limit):.4g} Hz for {model.segments} segments); "
            f"use {name} ≤ {limit:.3g} s (the stability step is {STEP_SAFETY:g} of the limit)"
        )
    target = STEP_SAFETY * limit if dt_s is None else dt_s
    steps = max(1, math.ceil(period / target - 1e-9))
    return period / steps, steps, limit


def run_time_step(model: ChainModel, p: ModelParams, dt_s: float | None, dtype) -> tuple[TimeStep, float, float]:
    """(the :class:`TimeStep` of :func:`choose_time_step` for parameters ``p``, its step in s, the limit in s)."""
    h, M, limit = choose_time_step(model, p, dt_s)
    return time_step(model.rig.sample_rate_hz, h, M, relaxation_is_small(p, h), dtype), h, limit


@functools.lru_cache(maxsize=64)
def _compiled_advance(model: ChainModel, cfg: StepperConfig, blocks: int):
    return jax.jit(lambda ts, p, st, k0: advance(model, cfg, ts, p, st, k0, blocks))


@functools.lru_cache(maxsize=64)
def _compiled_record(model: ChainModel, energy: bool, link_axis: int, effects: frozenset[str] = frozenset()):
    def fn(h, p, st):
        out = record(model, p, st, h, link_axis, effects)
        if energy:
            out.update(energies(model, p, st, h, link_axis))
        return out
    return jax.jit(fn)


SMALL_BATCH = 16
"""Below this many variants the state is laid out (variants, segments)."""


def batch_size(p: ModelParams) -> int:
    """B: the common length of the parameter leaves (1 if all are scalars)."""
    sizes = {int(np.size(x)) for x in jax.tree_util.tree_leaves(p)} - {1}
    if len(sizes) > 1:
        raise ValueError(f"parameter leaves have different batch sizes {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def broadcast_params(p: ModelParams, batch: int, dtype, link_axis: int = 0) -> ModelParams:
    """Every leaf as an array of the given dtype, shape (B,) (link_axis 0) or (B, 1) (link_axis 1)."""
    shape = (batch,) if link_axis == 0 else (batch, 1)
    return jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(jnp.reshape(jnp.asarray(x, dtype), (-1,) + shape[1:]), shape), p)


def run_model(model: ChainModel, p: ModelParams, duration_s: float, *, dt_s: float | None = None,
              float64: bool = False, field_every: int = 0, energy: bool = False,
              progress: bool | None = None, check_finite: bool = True,
              effects: frozenset[str] = frozenset()) -> SimulationResult:
    """Simulate ``duration_s`` of B variants of ``model`` from rest.

    ``effects`` switches on model extensions (:mod:`jaxchain.effects`) with the
    parameters in ``p.effects``.

    Raises:
        UnstableTimeStepError: ``dt_s`` beyond the stability limit.
        SimulationDiverged: a non-finite value appeared (``check_finite``); the
            message gives the time, the link and (for a batch) the variant.
    """
    duration_s = checks.duration("duration_s", duration_s, model.rig.sample_rate_hz)
    dt_s = checks.time_step("dt_s", dt_s, model.rig.sample_rate_hz)
    with jax.enable_x64(bool(float64)):
        return _run(model, p, duration_s, dt_s, float64, field_every, energy, progress, check_finite,
                    frozenset(effects))


def _run(model, p, duration_s, dt_s, float64, field_every, energy, progress, check_finite, effects):
    dtype = jnp.float64 if float64 else jnp.float32
    B = batch_size(p)
    ts, h, limit = run_time_step(model, p, dt_s, dtype)
    fs = model.rig.sample_rate_hz
    samples = int(round(duration_s * fs))
    chunk = max(1, int(round(CHUNK_S * fs)))
    if field_every:
        chunk = max(field_every, chunk // field_every * field_every)
    ax = 1 if B < SMALL_BATCH else 0
    cfg = StepperConfig(field_every=field_every, energy=energy, link_axis=ax, effects=effects)
    pb = broadcast_params(p, B, dtype, ax)
    state = initial_state(model, B, ts.sections, dtype, ax)
    first = _compiled_record(model, False, ax, effects)(ts.dt_s, pb, state)
    pieces = {k: [np.asarray(v)[None]] for k, v in first.items()}
    done = 1
    show = progress if progress is not None else samples / fs / h * model.segments * B > 2e8
    bar = tqdm(total=samples, initial=1, unit="sample", desc=f"simulate (dt {h:.3g} s)", disable=not show,
               leave=False)
    step = _compiled_advance(model, cfg, chunk)
    while done < samples:
        state, out = step(ts, pb, state, jnp.asarray(done - 1, jnp.int32))
        for k, v in out.items():
            pieces.setdefault(k, []).append(np.asarray(v))
        done += chunk
        bar.update(min(chunk, samples - bar.n))
    bar.close()
    out = {k: np.concatenate(v)[: (samples if k in first else None)] for k, v in pieces.items()}
    first_bad = np.asarray(state.first_bad)
    if check_finite and (first_bad >= 0).any():
        b = int(np.flatnonzero(first_bad >= 0)[0])
        link = model.link_of_segment(int(np.asarray(state.bad_link)[b]))
        raise SimulationDiverged(first_bad[b] / fs, link, b if B > 1 else None)
    time = np.arange(samples) / fs
    cols = {"time_s": np.tile(time, B) if B > 1 else time}
    for k in RECORD_COLUMNS[1:]:
        cols[k] = out[k].T.reshape(-1) if B > 1 else out[k][:, 0]
    if B > 1:
        cols["variant"] = np.repeat(np.arange(B), samples)
    df = pd.DataFrame(cols)
    fields = None
    if field_every:
        frames = samples // field_every
        as_nb = (lambda a: a) if ax == 0 else (lambda a: np.swapaxes(a, 1, 2))
        fields = {"time_s": (np.arange(frames) + 1) * field_every / fs,
                  "force_N": as_nb(out["force_N"][:frames]), "speed_m_s": as_nb(out["speed_field_m_s"][:frames])}
    en = None
    if energy:
        fin = _compiled_record(model, True, ax, effects)(ts.dt_s, pb, state)
        w = np.asarray(state.work)
        en = {"drive_work_J": w[0], "friction_work_J": w[1], "damper_loss_J": w[2],
              "kinetic_J": np.asarray(fin["kinetic_J"]), "elastic_J": np.asarray(fin["elastic_J"]),
              "duration_s": (samples - 1) / fs if samples > 1 else 0.0}
    return SimulationResult(df, h, limit, model, fields, en)


def simulate(rig: Rig | str | None = None, params: ParameterSet | str | None = None, *,
             run: Run | str | None = None, speed_m_s: float | None = None, load_kg: float | None = None,
             rail: str | None = None, teeth: float | None = None, duration_s: float = 60.0,
             segment_links: int = 1, time_step: str | float = "converged", float64: bool = False,
             field_every: int = 0, progress: bool | None = None) -> SimulationResult:
    """Simulate one conveyor run from rest.

    Args:
        rig: a :class:`Rig`, a dataset folder, or None for the built-in 9 m U-layout rig.
        params: a :class:`ParameterSet`, a params.toml path, or None for the defaults.
        run: a :class:`Run` or, with a dataset folder as ``rig``, a run id from its runs.csv;
            otherwise give ``speed_m_s``, ``load_kg``, ``rail`` and ``teeth``
            (teeth default: the rig's drive; rail default: the first of the parameters).
        duration_s: simulated time, s.
        segment_links: K links per segment (1: the full model).
        time_step: 'converged' (the default: the largest step from the stability step down by
            halving whose halving moves the record's RMS and band levels by < 5 % beyond their
            noise, on a probe of up to 10 s, :func:`jaxchain.convergence.choose_step`), 'stable'
            (the stability step, no probe) or a step in s (refused beyond the stability limit).
        float64: simulate in double precision.
        field_every: also keep the force and speed of every segment every this many samples.

    Returns:
        :class:`SimulationResult`; its ``record`` has the columns of a measured record
        (time_s, accel_m_s2) plus speed_m_s, drive_force_N, inlet_force_N; its ``time_step``
        says which step was used and why.
    """
    dataset_dir = None if rig is None or isinstance(rig, Rig) else Path(rig)
    rig_obj = rig if isinstance(rig, Rig) else load_rig(rig)
    pset = params if isinstance(params, ParameterSet) else load_params(params)
    if isinstance(run, str):
        if dataset_dir is None:
            raise InputError("run", "a run id needs a dataset folder as rig")
        from .rig import load_dataset

        run = load_dataset(dataset_dir).run(run)
    if run is not None:
        speed_m_s, load_kg, rail, teeth = run.speed_m_s, run.load_kg, run.rail, run.teeth
    if speed_m_s is None or load_kg is None:
        raise InputError("speed_m_s" if speed_m_s is None else "load_kg", "give a run, or speed_m_s and load_kg")
    rail = rail if rail is not None else next(iter(pset.friction))
    teeth = teeth if teeth is not None else rig_obj.teeth
    p = pset.for_run(speed_m_s, load_kg, rail, teeth)
    model = cached_model(rig_obj, segment_links)
    from .convergence import choose_step  # it probes with run_model

    duration_s = checks.duration("duration_s", duration_s, rig_obj.sample_rate_hz)
    choice = choose_step(model, p, time_step, duration_s=duration_s, float64=float64, progress=progress)
    res = run_model(model, p, duration_s, dt_s=choice.dt_s, float64=float64, field_every=field_every,
                    progress=progress)
    return dataclasses.replace(res, time_step=choice)

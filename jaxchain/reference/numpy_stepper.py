"""An independent, vectorised NumPy reference of the chain stepper (no JAX).

Written from MODEL.md and the scheme of :mod:`jaxchain.stepper` (its module
docstring), not from the JAX code: the layout field is rebuilt from the rig's
sections, the compressive strain measure from its defining integral, the
polygon offset from ∫v_c dt.  State arrays have shape (segments, variants);
one Python loop runs over the steps.

Per step of length h (t = k·h):

1. loop positions s = (s₀ + X_ref(t) + u) mod L → blended section properties;
2. forces at the start of the step: F_i − F_{i−1}, friction
   −μ(|v|, w)·N·tanh(v/v_ε) (and a brake), drive coupling
   w_D·[k_D·(δ − u) + c_D·(v_c − v)];
3. v' = v + h·f / (m + h·C), C = −∂f/∂v of friction and drive damper;
4. u' = u + h·(v' − v_ref(t + h/2));
5. element forces by the exact exponential update of the Zener_M law over the
   step (coefficients frozen at its start, E(Δq) moving linearly);
6. the logger's Butterworth filter (4th order, corner 0.4·f_s, bilinear at the
   integration rate) on the tracked segment's acceleration dv/h.

The functions :func:`reference_model` and :func:`reference_params` turn a
:class:`jaxchain.model.ChainModel` and a :class:`jaxchain.params.ModelParams`
into plain NumPy data; they only read attributes, so this module never imports
JAX.  The Numba kernel (:mod:`jaxchain.reference.numba_stepper`) uses them too.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import numpy as np
from scipy import signal

GRAVITY_M_S2 = 9.81                 # MODEL.md 3
FRICTION_REG_SPEED_M_S = 1.0e-3     # v_ε, MODEL.md 3
COMPRESSION_TANGENT = 0.01          # ε_c, MODEL.md 2
COMPRESSION_RAMP_M = 1.0e-5         # smoothstep over Δq ∈ [−0.01 mm, 0], MODEL.md 2
RAMP_S = 1.0                        # drive run-up r(t) = smoothstep(t / 1 s), MODEL.md 5
SMALL_X = 0.05                      # below: series of φ1, φ2 (the stepper's choice)
FILTER_ORDER, CORNER_FRACTION = 4, 0.4  # logger filter, MODEL.md 7

PROPERTIES = ("rail", "goods", "curvature", "drive", "brake")


@dataclasses.dataclass(frozen=True)
class ReferenceModel:
    """Plain-NumPy description of a chain model (what the references need).

    Attributes:
        n: segments; K: links per segment; pitch_m: segment pitch P = K·p;
        link_pitch_m: p; length_m: L; mass_kg: segment mass K·m;
        carry_length_m: L_c; position_m: loop position of each segment at
        t = 0, (n,); tracked: tracked segment; blend_m, ramp: layout blend;
        base: property values of the last section, (5,); boundaries_m: loop
        positions of the blended steps, (steps,); jumps: property change at
        each, (steps, 5) — properties (rail, goods, 1/R of slide bends, drive,
        brake N/m); drive_inlet_m: start of the drive section;
        sample_rate_hz: the logger's rate.
    """

    n: int
    K: int
    pitch_m: float
    link_pitch_m: float
    length_m: float
    mass_kg: float
    carry_length_m: float
    position_m: np.ndarray
    tracked: int
    blend_m: float
    ramp: str
    base: np.ndarray
    boundaries_m: np.ndarray
    jumps: np.ndarray
    drive_inlet_m: float
    sample_rate_hz: float

    @property
    def has_brake(self) -> bool:
        return bool(np.any(self.jumps[:, 4] != 0.0))

    @functools.cached_property
    def used_properties(self) -> list[int]:
        """Properties that change somewhere along the loop."""
        return [k for k in range(5) if np.any(self.jumps[:, k] != 0.0)]


def _section_values(sec) -> list[float]:
    """(rail, goods, slide curvature, drive, brake N/m) of one section (MODEL.md 3, 4, 6)."""
    sliding = sec.kind in ("straight", "bend", "brake")
    return [
        1.0 if sliding else 0.0,
        1.0 if (sliding and sec.strand == "carry") else 0.0,
        1.0 / sec.radius_m if (sec.kind == "bend" and sec.guide == "slide") else 0.0,
        1.0 if sec.kind == "drive" else 0.0,
        (sec.force_N or 0.0) / sec.length_m if sec.kind == "brake" else 0.0,
    ]


def reference_model(model) -> ReferenceModel:
    """The plain description of a :class:`jaxchain.model.ChainModel`.

    Geometry and layout come from ``model.rig`` and MODEL.md; only the
    lumping K, the blend width and the ramp shape are read from the model.
    """
    rig = model.rig
    K = int(model.segment_links)
    n = rig.links // K
    p = float(rig.pitch_m)
    P = K * p
    L = rig.links * p
    sections = list(rig.layout)
    lengths = np.array([s.length_m for s in sections], float)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    values = np.array([_section_values(s) for s in sections], float)
    carry = float(sum(l for l, v in zip(lengths, values) if v[1] > 0))
    idler_outlet = float(next(a for a, v in zip(starts, values) if v[1] > 0))
    drive_inlet = float(next(a for a, s in zip(starts, sections) if s.kind == "drive"))
    # P(s) = P_last + Σ_b (P_b − P_{b−1})·S(s − c_b) over the section starts and L
    jumps = values - np.roll(values, 1, axis=0)
    boundaries = np.concatenate([starts, [L]])
    jumps = np.concatenate([jumps, jumps[:1]])
    keep = np.any(jumps != 0.0, axis=1)
    tracked = int(rig.tracked_link) // K
    position = np.mod(idler_outlet + (np.arange(n) - tracked) * P, L)
    ramp = str(getattr(model.layout, "ramp", "smoothstep"))
    if ramp not in ("smoothstep", "bspline"):
        raise ValueError(f"unknown layout ramp {ramp!r}: the references know 'smoothstep' and 'bspline'")
    return ReferenceModel(
        n=n, K=K, pitch_m=P, link_pitch_m=p, length_m=L, mass_kg=K * float(rig.link_mass_kg),
        carry_length_m=carry, position_m=position, tracked=tracked,
        blend_m=float(model.layout.blend_m), ramp=ramp, base=values[-1],
        boundaries_m=boundaries[keep], jumps=jumps[keep], drive_inlet_m=drive_inlet,
        sample_rate_hz=float(rig.sample_rate_hz),
    )


class ReferenceParams(NamedTuple):
    """Per-variant parameters in SI units, each shape (B,); p1, p2, p4 carry the stiffness scale."""

    p1: np.ndarray
    p2: np.ndarray
    p3: np.ndarray
    p4: np.ndarray
    p5: np.ndarray
    mu0: np.ndarray
    G: np.ndarray
    H: np.ndarray
    k_D: np.ndarray
    c_D: np.ndarray
    speed: np.ndarray
    load: np.ndarray
    teeth: np.ndarray


def batch_of(p) -> int:
    """The common length of the parameter leaves of a ModelParams (1 if all are scalars)."""
    leaves = [p.material.p1_N_per_m, p.material.p2_N_per_m, p.material.p3_Ns_per_m, p.material.p4_per_m,
              p.material.p5_s_per_m, p.friction.mu0, p.friction.G_s_per_m, p.friction.H_m_per_N,
              p.drive.k_D_N_per_m, p.drive.c_D_Ns_per_m, p.run.speed_m_s, p.run.load_kg, p.run.teeth,
              p.stiffness_scale]
    sizes = {int(np.size(x)) for x in leaves} - {1}
    if len(sizes) > 1:
        raise ValueError(f"parameter leaves have different batch sizes {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def reference_params(p, batch: int | None = None, dtype=np.float64) -> ReferenceParams:
    """A :class:`jaxchain.params.ModelParams` (leaves scalar or (B,)) as plain (B,) arrays."""
    B = batch_of(p) if batch is None else int(batch)

    def a(x):
        x = np.ravel(np.asarray(x, np.float64))
        return np.ascontiguousarray(np.broadcast_to(x, (B,)) if x.size == 1 else x)

    m, f, d, r = p.material, p.friction, p.drive, p.run
    scale = a(p.stiffness_scale)
    teeth = a(r.teeth)
    if np.any(teeth < 3):
        raise ValueError("teeth must be at least 3")
    out = ReferenceParams(a(m.p1_N_per_m) * scale, a(m.p2_N_per_m) * scale, a(m.p3_Ns_per_m),
                          a(m.p4_per_m) * scale, a(m.p5_s_per_m), a(f.mu0), a(f.G_s_per_m), a(f.H_m_per_N),
                          a(d.k_D_N_per_m), a(d.c_D_Ns_per_m), a(r.speed_m_s), a(r.load_kg), teeth)
    return ReferenceParams(*(x.astype(dtype) for x in out))


def logger_sos(sample_rate_hz: float, step_s: float) -> np.ndarray:
    """The logger's Butterworth low-pass at the integration rate, second-order sections (S, 6)."""
    return signal.butter(FILTER_ORDER, CORNER_FRACTION * sample_rate_hz, btype="low", fs=1.0 / step_s,
                         output="sos")


@dataclasses.dataclass
class RefState:
    """State of B variants: u, v, force, strain (n, B); filt (S, 2, B); accel (B,); step (int).

    u: displacement from the rigid reference motion, m; v: speed, m/s; force:
    element tensile force, N; strain: per-link elastic strain E(Δq), m.
    """

    u: np.ndarray
    v: np.ndarray
    force: np.ndarray
    strain: np.ndarray
    filt: np.ndarray
    accel: np.ndarray
    step: int = 0

    def copy(self) -> RefState:
        return RefState(self.u.copy(), self.v.copy(), self.force.copy(), self.strain.copy(),
                        self.filt.copy(), self.accel.copy(), self.step)


# --- the model's parts, on NumPy arrays --------------------------------------------------------


def speed_ramp(t):
    """r(t) = 3τ² − 2τ³, τ = t/1 s clipped to [0, 1]."""
    tau = min(max(t / RAMP_S, 0.0), 1.0)
    return tau * tau * (3.0 - 2.0 * tau)


def ramp_integral(t):
    """∫₀ᵗ r: τ³ − τ⁴/2 (s) during the ramp, t − 0.5 s after it."""
    tau = min(max(t / RAMP_S, 0.0), 1.0)
    return RAMP_S * (tau**3 - 0.5 * tau**4) + max(t - RAMP_S, 0.0)


def polygon(t, speed, link_pitch, teeth):
    """(δ = X − X_ref, v_c) of the sprocket at time t, per variant (MODEL.md 5).

    θ = ω_n·∫r dt = 2π·X_ref/(z·p); over each tooth the chain advances
    R_z·(sin φ + sin(π/z)) with φ = (θ mod 2π/z) − π/z, one pitch per tooth.
    """
    half = math.pi / teeth
    radius = link_pitch / (2.0 * np.sin(half))
    teeth_passed = speed * ramp_integral(t) / link_pitch   # θ / (2π/z)
    frac = teeth_passed - np.floor(teeth_passed)
    phi = frac * (2.0 * half) - half
    offset = radius * (np.sin(phi) + np.sin(half)) - link_pitch * frac
    omega = (2.0 * math.pi / link_pitch) * speed / teeth * speed_ramp(t)
    return offset, omega * radius * np.cos(phi)


def unit_step(x, blend_m: float, ramp: str):
    """The layout's smoothed unit step at signed distance x past a boundary (MODEL.md 6)."""
    if ramp == "smoothstep":
        y = np.minimum(np.maximum(x * (1.0 / blend_m) + 0.5, 0.0), 1.0)
        return y * y * (3.0 - 2.0 * y)
    y = np.minimum(np.maximum(x * (1.0 / blend_m), -1.0), 1.0)     # quadratic B-spline over ±w
    return 0.5 + y - 0.5 * y * np.abs(y)


def layout_properties(rm: ReferenceModel, s) -> list:
    """The five blended properties at loop positions s; a property zero everywhere is 0.0.

    P(s) = P_last + Σ_b ΔP_b·S(s − c_b).  Small arrays take all boundaries at once
    (steps (..., boundaries) times jumps (boundaries, properties): fewer NumPy calls),
    large ones one boundary at a time (less memory traffic).
    """
    s = np.asarray(s)
    used = rm.used_properties
    out: list[float | np.ndarray] = [float(b) for b in rm.base]
    if not used:
        return out
    if s.size <= 2048:
        steps = unit_step(s[..., None] - rm.boundaries_m.astype(s.dtype), rm.blend_m, rm.ramp)
        values = np.moveaxis(np.matmul(steps, rm.jumps[:, used].astype(s.dtype)), -1, 0)
        for j, k in enumerate(used):
            out[k] = values[j] + out[k] if out[k] != 0.0 else np.ascontiguousarray(values[j])
        return out
    for c, jump in zip(rm.boundaries_m, rm.jumps):
        step = unit_step(s - float(c), rm.blend_m, rm.ramp)
        for k in used:
            if jump[k] != 0.0:
                out[k] = out[k] + float(jump[k]) * step
    return out


def elastic_strain(dq):
    """E(Δq) = ∫₀^Δq s(ξ) dξ with s = ε_c + (1 − ε_c)·smoothstep((ξ + w)/w).

    ∫₀^Δq smoothstep = max(Δq, 0) + w·(y³ − y⁴/2 − 1/2), y = clip((Δq + w)/w, 0, 1).
    """
    eps, w = COMPRESSION_TANGENT, COMPRESSION_RAMP_M
    y = np.minimum(np.maximum(dq * (1.0 / w) + 1.0, 0.0), 1.0)
    y3 = y * y * y
    return eps * dq + (1.0 - eps) * (np.maximum(dq, 0.0) + w * (y3 - 0.5 * y3 * y - 0.5))


def zener_update(force, strain_old, strain_new, h, q: ReferenceParams):
    """Exact solution over h of Ḟ = a·(k1·E − F) + (k1 + k2)·Ė, a = k2/d2, coefficients at F(0).

    With x = a·h, E(τ) = E₀ + ΔE·τ/h:
    F(h) = F₀e^{−x} + k1E₀(1 − e^{−x}) + ΔE·[(k1 + k2)·φ1(x) + k1·x·φ2(x)],
    φ1 = (1 − e^{−x})/x, φ2 = (x − 1 + e^{−x})/x².
    """
    f_plus = np.maximum(force, 0.0)
    k1 = q.p1 + q.p4 * f_plus
    k2 = q.p2
    d2 = q.p3 + q.p5 * f_plus
    x = k2 / d2 * h
    small = x < SMALL_X
    xs = np.where(small, SMALL_X, x)
    e = np.exp(-xs)
    x2 = x * x
    x3 = x2 * x
    phi1 = np.where(small, 1.0 - x / 2.0 + x2 / 6.0 - x3 / 24.0, (1.0 - e) / xs)
    phi2 = np.where(small, 0.5 - x / 6.0 + x2 / 24.0 - x3 / 120.0, (xs - 1.0 + e) / (xs * xs))
    decay = 1.0 - x * phi1
    return force * decay + (1.0 - decay) * k1 * strain_old + (strain_new - strain_old) * ((k1 + k2) * phi1 + k1 * x * phi2)


class NumpyStepper:
    """B variants of a chain model advanced in vectorised NumPy, state (n, B).

    Args:
        model: a :class:`jaxchain.model.ChainModel` (read through :func:`reference_model`).
        p: a :class:`jaxchain.params.ModelParams` with scalar or (B,) leaves.
        dt_s: integration step, s; steps_per_sample: steps per logger sample.
        dtype: np.float32 or np.float64.
        batch: B (default: the parameters' batch size).
    """

    def __init__(self, model, p, dt_s: float, steps_per_sample: int, dtype=np.float64, batch: int | None = None):
        self.rm = model if isinstance(model, ReferenceModel) else reference_model(model)
        self.dtype = np.dtype(dtype)
        self.q = reference_params(p, batch, self.dtype)
        self.B = self.q.p1.shape[0]
        self.h = float(dt_s)
        self.M = int(steps_per_sample)
        self.sos = logger_sos(self.rm.sample_rate_hz, self.h)
        rm, q = self.rm, self.q
        self.s0 = rm.position_m.astype(self.dtype)[:, None]
        self.next = np.roll(np.arange(rm.n), -1)
        self.prev = np.roll(np.arange(rm.n), 1)
        self.load_per_m = q.load * (GRAVITY_M_S2 / rm.carry_length_m)      # w, N/m
        self.mu_load = q.mu0 + q.H * self.load_per_m
        self.goods_mass = q.load * (rm.pitch_m / rm.carry_length_m)        # M_g·P/L_c
        self.k_drive = rm.K * q.k_D
        self.c_drive = rm.K * q.c_D

    def initial_state(self) -> RefState:
        """At rest, unstretched: u = v = F = E = 0."""
        z = np.zeros((self.rm.n, self.B), self.dtype)
        return RefState(z.copy(), z.copy(), z.copy(), z.copy(),
                        np.zeros((self.sos.shape[0], 2, self.B), self.dtype), np.zeros(self.B, self.dtype), 0)

    def time(self, step: int):
        return self.dtype.type(step) * self.h

    def loads(self, t, u, v, force):
        """(mass, explicit force, damping −∂f/∂v, drive force) at time t, each (n, B)."""
        rm, q = self.rm, self.q
        L, P = rm.length_m, rm.pitch_m
        s = self.s0 + q.speed * ramp_integral(t) + u
        s = s - L * np.floor(s * (1.0 / L))
        rail, goods, curvature, drive, brake = layout_properties(rm, s)
        mass = rm.mass_kg + goods * self.goods_mass
        force_prev = force[self.prev]
        normal = rail * mass * GRAVITY_M_S2
        if not (np.isscalar(curvature) and curvature == 0.0):
            normal = normal + curvature * P * np.maximum(0.5 * (force_prev + force), 0.0)
        resist = (self.mu_load + q.G * np.abs(v)) * normal
        if not (np.isscalar(brake) and brake == 0.0):
            resist = resist + brake * P
        slip = np.tanh(v * (1.0 / FRICTION_REG_SPEED_M_S))
        friction = -resist * slip
        friction_damping = resist * (1.0 - slip * slip) * (1.0 / FRICTION_REG_SPEED_M_S)
        offset, v_c = polygon(t, q.speed, rm.link_pitch_m, q.teeth)
        k_d = drive * self.k_drive
        c_d = drive * self.c_drive
        drive_force = k_d * (offset - u) + c_d * (v_c - v)
        total = force - force_prev + friction + drive_force
        return mass, total, friction_damping + c_d, drive_force

    def step(self, st: RefState) -> RefState:
        """One step of h (returns a new state); ``self.start_drive`` is then Σ drive at its start, (B,)."""
        h, rm, q = self.h, self.rm, self.q
        t = self.time(st.step)
        mass, f, damping, drive = self.loads(t, st.u, st.v, st.force)
        self.start_drive = np.sum(drive, axis=0)
        dv = h * f / (mass + h * damping)
        v = st.v + dv
        u = st.u + h * (v - q.speed * speed_ramp(t + 0.5 * h))
        strain = elastic_strain((u[self.next] - u) * (1.0 / rm.K))
        force = zener_update(st.force, st.strain, strain, h, q)
        filt, accel = self.filter(st.filt, dv[rm.tracked] / h)
        return RefState(u, v, force, strain, filt, accel, st.step + 1)

    def filter(self, filt, x):
        """One sample through the sections (transposed direct form II)."""
        new = np.empty_like(filt)
        for k, (b0, b1, b2, _, a1, a2) in enumerate(self.sos):
            y = float(b0) * x + filt[k, 0]
            new[k, 0] = float(b1) * x - float(a1) * y + filt[k, 1]
            new[k, 1] = float(b2) * x - float(a2) * y
            x = y
        return new, x

    def record(self, st: RefState, drive_sum=None) -> dict[str, np.ndarray]:
        """Sensor outputs of a state, each (B,): accel_m_s2, speed_m_s, drive_force_N, inlet_force_N.

        ``drive_sum``: Σ drive of this state if known (it is the next step's ``start_drive``).
        """
        rm = self.rm
        t = self.time(st.step)
        if drive_sum is None:
            drive_sum = np.sum(self.loads(t, st.u, st.v, st.force)[3], axis=0)
        P, n = rm.pitch_m, rm.n
        # the element one blend width ahead of the drive inlet, between its two neighbours
        q = (rm.drive_inlet_m - rm.blend_m - float(rm.position_m[0]) - 0.5 * P
             - self.q.speed * ramp_integral(t)) * (1.0 / P)
        q = q - n * np.floor(q * (1.0 / n))
        i0 = np.floor(q).astype(np.int64)
        w = q - i0
        cols = np.arange(self.B)
        inlet = (1.0 - w) * st.force[i0 % n, cols] + w * st.force[(i0 + 1) % n, cols]
        return {"accel_m_s2": st.accel.copy(), "speed_m_s": st.v[rm.tracked].copy(),
                "drive_force_N": np.broadcast_to(drive_sum, (self.B,)).copy(), "inlet_force_N": inlet}

    def advance(self, st: RefState, samples: int, fields: bool = False):
        """``samples`` logger samples of M steps; returns (state, records (samples, B) each).

        With ``fields``, also 'force_N' and 'speed_field_m_s' of shape (samples, n, B).
        """
        recs: dict[str, list] = {}
        pending: RefState | None = None   # the last sample's state, its drive force taken from the next step

        def flush(drive_sum):
            assert pending is not None
            for k, v in self.record(pending, drive_sum).items():
                recs.setdefault(k, []).append(v)

        for _ in range(int(samples)):
            for j in range(self.M):
                st = self.step(st)
                if j == 0 and pending is not None:
                    flush(self.start_drive)
            pending = st
            if fields:
                recs.setdefault("force_N", []).append(st.force.copy())
                recs.setdefault("speed_field_m_s", []).append(st.v.copy())
        if pending is not None:
            flush(None)
        return st, {k: np.stack(v) for k, v in recs.items()}

    def run_steps(self, st: RefState, steps: int) -> RefState:
        """``steps`` steps with the records of ``advance`` at sample ends (the benchmark's unit of work)."""
        pending = None
        for _ in range(int(steps)):
            st = self.step(st)
            if pending is not None:
                self.record(pending, self.start_drive)
                pending = None
            if st.step % self.M == 0:
                pending = st
        return st

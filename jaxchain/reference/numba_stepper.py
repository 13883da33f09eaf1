"""A compiled Numba kernel of the chain stepper: the fast reference of ``jaxchain bench``.

The same step as :mod:`jaxchain.reference.numpy_stepper` (and
:func:`jaxchain.stepper.chain_step`), built for speed on a CPU:

- variants innermost: the state of a block of C ≤ 64 variants is (n, C) and
  every per-link loop runs over the C variants, so LLVM vectorises it; the
  blocks stay in cache and ``numba.prange`` spreads them over the cores, each
  block running all its steps alone (no barrier per step);
- one sweep over the links per step: the force and velocity update of link i
  and the Zener update of element i − 1 share one pass;
- for fewer variants than a SIMD register holds, links innermost instead
  (``layout="links"``): one variant per block, pass 1 over all links, pass 2
  over all elements, each vectorised across links;
- every array written in a vectorised loop is read there only where it is
  written (element forces double-buffered, ring neighbours carried or copied):
  otherwise LLVM's run-time alias checks fail and the scalar loop runs;
- the layout is compiled in: the kernel's source is generated for the model
  (its section boundaries and jumps become constants), as XLA folds the
  static layout into the JAX program;
- the blend only near boundaries: each step a scalar pass finds the links
  that lie clear of every blend for all variants of the block; they take
  their stretch's exact values in a loop body without the terms that are
  zero there (see :func:`_sections`);
- one division per link-step (see :func:`_pass1`), and the loop's constants
  read from an array, not re-materialised from LLVM's constant pool
  (see :func:`_pool`);
- the friction smoothing tanh(v/v_ε) by a rational approximation of float32
  accuracy (the Eigen/XLA one, ``tanh="rational"``, the default), and e^{−x}
  of the Zener update by a polynomial with exact range reduction, both
  vectorisable (``math.tanh``/``math.exp`` are not, without SVML);
  ``tanh="exp"`` gives a float64-accurate tanh from the same exp (as XLA's
  float64 tanh), ``tanh="libm"`` the scalar ``math.tanh``;
- fastmath only where it is safe: contraction into FMAs, reciprocals, no
  signed zeros — NaN and Inf still propagate, so the finite check works;
  ``error_model="numpy"`` (no ZeroDivisionError branches in the loops).

Compiled kernels are cached on disk (see :func:`cache_dir`).  Building the
first kernel raises LLVM's limit on run-time alias checks for the process (see
:func:`_llvm_options`); while a kernel compiles, 512-bit vectors and their
interleave are forced (see :func:`_full_width`).  Numba is optional: ``pip install jaxchain[bench]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import string
import sys
import threading

import numpy as np

from .numpy_stepper import (
    COMPRESSION_RAMP_M,
    COMPRESSION_TANGENT,
    FRICTION_REG_SPEED_M_S,
    GRAVITY_M_S2,
    SMALL_X,
    ReferenceModel,
    RefState,
    logger_sos,
    reference_model,
    reference_params,
)

try:
    import numba
    from llvmlite import ir
    from numba.core import types
    from numba.extending import intrinsic
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        "jaxchain.reference.numba_stepper needs numba; install it with `pip install jaxchain[bench]`"
    ) from exc

FASTMATH = frozenset({"contract", "arcp", "nsz", "afn"})
"""LLVM fast-math flags of the kernel: no ``nnan``/``ninf`` (NaN must propagate) and no
``reassoc`` (the exp's magic-number rounding must survive)."""

MAX_CHUNK = 64
"""Most variants per block (the JAX engine's chunk)."""

TANH_CLAMP = 7.90531110763549805
TANH_P = (4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
          -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16)
"""Numerator of the rational tanh, coefficients of x¹, x³, …, x¹³ (Eigen / XLA)."""
TANH_Q = (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06)
"""Denominator, coefficients of x⁰, x², x⁴, x⁶."""
TANH_TINY = 0.0004
"""Below this |x|, tanh(x) = x (as XLA does)."""


# --- vectorisable building blocks ------------------------------------------------------------


@intrinsic
def _pow2_from_magic(typingctx, kk):
    """2^k from kk = k + 1.5·2^m (m = 23 or 52), by integer arithmetic on the bits."""
    if kk == types.float32:
        ity, fty, magic_bits, bias, mant = ir.IntType(32), ir.FloatType(), 0x4B400000, 127, 23
    elif kk == types.float64:
        ity, fty, magic_bits, bias, mant = ir.IntType(64), ir.DoubleType(), 0x4338000000000000, 1023, 52
    else:
        return None

    def codegen(context, builder, signature, args):
        bits = builder.bitcast(args[0], ity)
        e = builder.add(bits, ir.Constant(ity, bias - magic_bits))
        return builder.bitcast(builder.shl(e, ir.Constant(ity, mant)), fty)

    return kk(kk), codegen


def _select_intrinsic(predicate: str):
    """max-like (predicate '<') or min-like ('>') of two floats as one fcmp + select.

    a if not (a pred b) else b: a NaN in a propagates; lowered in place (no call, no
    branches), which the loop vectoriser needs and which keeps compilation quick.
    """

    @intrinsic
    def pick(typingctx, a, b):
        if not (isinstance(a, types.Float) and a == b):
            return None

        def codegen(context, builder, signature, args):
            x, y = args
            cond = builder.fcmp_ordered(predicate, x, y)
            return builder.select(cond, y, x)

        return a(a, b), codegen

    return pick


_mx = _select_intrinsic("<")
_mn = _select_intrinsic(">")


@intrinsic
def _if_less(typingctx, x, y, a, b):
    """a if x < y else b, as one fcmp + select (both a and b are computed)."""
    if not (isinstance(x, types.Float) and x == y == a == b):
        return None

    def codegen(context, builder, signature, args):
        cond = builder.fcmp_ordered("<", args[0], args[1])
        return builder.select(cond, args[2], args[3])

    return x(x, y, a, b), codegen


# --- the kernel's source, generated for one model ---------------------------------------------

_EXP = {
    # e^{-x}, x >= 0: exp(y) = 2^k·P(r), y = k·ln2 + r, |r| ≤ ln2/2
    "float32": dict(max=87.0, magic=1.5 * 2**23, ln2_hi=0.693359375, ln2_lo=-2.12194440e-4, degree=7),
    "float64": dict(max=700.0, magic=1.5 * 2**52, ln2_hi=6.93147180369123816490e-01,
                    ln2_lo=1.90821492927058770002e-10, degree=12),
}

_EXP_BODY = '''
    y = -_mn(x, F($exp_max))
    kk = y * F(1.4426950408889634) + F($exp_magic)
    k = kk - F($exp_magic)
    r = (y - k * F($ln2_hi)) - k * F($ln2_lo)
$exp_poly
    return p * _pow2_from_magic(kk)'''

_PRELUDE = '''
import math
import numpy as np
from numba import njit, prange

F = np.$dtype


@njit(fastmath=FM, error_model="numpy", inline="always")
def _tanh_frac(x):
    """(n, d) with tanh(x) = n / d (the division left to the caller, who may share it)."""
$tanh_body


@njit(fastmath=FM, error_model="numpy", inline="always")
def _tanh(x):
    n, d = _tanh_frac(x)
    return n / d


@njit(fastmath=FM, error_model="numpy", inline="always")
def _exp_neg(x):
$exp_body


@njit(fastmath=FM, error_model="numpy", inline="always")
def _ramp(t):
    tau = _mn(_mx(t, F(0.0)), F(1.0))
    return tau * tau * (F(3.0) - F(2.0) * tau)


@njit(fastmath=FM, error_model="numpy", inline="always")
def _ramp_integral(t):
    tau = _mn(_mx(t, F(0.0)), F(1.0))
    t3 = tau * tau * tau
    return t3 - F(0.5) * t3 * tau + _mx(t - F(1.0), F(0.0))


@njit(fastmath=FM, error_model="numpy", inline="always")
def _sin_cos(a):
    z = a * a
    s = F(1.0 / 355687428096000.0)
    for c in (-1.0 / 1307674368000.0, 1.0 / 6227020800.0, -1.0 / 39916800.0, 1.0 / 362880.0,
              -1.0 / 5040.0, 1.0 / 120.0, -1.0 / 6.0, 1.0):
        s = s * z + F(c)
    co = F(-1.0 / 6402373705728000.0)
    for c in (1.0 / 20922789888000.0, -1.0 / 87178291200.0, 1.0 / 479001600.0, -1.0 / 3628800.0,
              1.0 / 40320.0, -1.0 / 720.0, 1.0 / 24.0, -0.5, 1.0):
        co = co * z + F(c)
    return a * s, co

'''

_SOURCE = string.Template(_PRELUDE + '''

@njit(fastmath=FM, error_model="numpy")
def _drive_sum(u, v, prm, s0, t, acc):
    """Σ over links of the drive coupling force at time t, per variant (into acc)."""
    n, C = u.shape
    xref = np.empty(C, F)
    off = np.empty(C, F)
    vc = np.empty(C, F)
    ri = _ramp_integral(t)
    r = _ramp(t)
    for b in range(C):
        xr = prm[10, b] * ri
        nu = xr * F($inv_p)
        fr = nu - np.floor(nu)
        sphi, cphi = _sin_cos((F(2.0) * fr - F(1.0)) * prm[11, b])
        xref[b] = xr
        off[b] = prm[12, b] * (sphi + prm[13, b]) - F($p) * fr
        vc[b] = prm[14, b] * r * prm[12, b] * cphi
        acc[b] = F(0.0)
    for i in range(n):
        for b in range(C):
            ui = u[i, b]
            vi = v[i, b]
            s = s0[i] + xref[b] + ui
            s = s - F($L) * np.floor(s * F($inv_L))
$drive_only
            acc[b] += kdr * (off[b] - ui) + cdr * (vc[b] - vi)


PTS = np.array($points)
SECV = np.array($secv, F)
KIND = np.array($kinds)
KC = np.array($kc, F)


@njit(error_model="numpy", inline="always")
def _section_codes(code, xlo, xhi, ub):
    """code[i]: the stretch every variant's link i lies inside, clear of the blends, this
    step (its loop position within xlo..xhi + u, |u| <= ub), or -1 (float64, scalar)."""
    n = code.shape[0]
    r = ub + $reach + 1e-6 * (abs(xlo) + abs(xhi) + $L)
    d = xhi - xlo + 2.0 * r
    a = $s00 + xlo - r
    if not (abs(a) < 1e12 and d < $L):
        for i in range(n):
            code[i] = -1
        return
    a = a - $L * np.floor(a / $L)
    k = 0
    for i in range(n):
        if a >= $L:
            a -= $L
            k = 0
        while a >= PTS[k + 1]:
            k += 1
        code[i] = k if (a > PTS[k] and a + d < PTS[k + 1]) else -1
        a += $P


@njit(fastmath=FM, error_model="numpy")
def _block(u, v, fo_state, fo_spare, st, filt, accel, prm, s0, sos, k0, nsamp, M, h, tr,
           racc, rspd, rdrv, rinl, fbad, lbad, kc):
    # Every array written in a link loop is read there only at the address it writes
    # (or not at all): then LLVM's runtime alias checks pass and the vector loop runs.
    # Hence the element forces are double-buffered (read fo, write fn) and the new
    # displacement of the link behind is carried in `up`.
    n, C = u.shape
    S = sos.shape[0]
    hh = F(h)
$kc_locals
    xref = np.empty(C, F)
    off = np.empty(C, F)
    vc = np.empty(C, F)
    vmid = np.empty(C, F)
    dvrow = np.empty(C, F)
    dacc = np.empty(C, F)
    dvtr = np.zeros(C, F)
    chk = np.empty(C, F)
    xin = np.empty(C, F)
    up = np.empty(C, F)
    u0 = np.empty(C, F)
    umx = np.zeros(C, F)
    code = np.empty(n, np.int64)
    for i in range(n):
        for b in range(C):
            umx[b] = _mx(umx[b], abs(u[i, b]))
    fo = fo_state
    fn = fo_spare
    for smp in range(nsamp):
        for j in range(M):
            t = F((k0 + smp) * M + j) * hh
            ri = _ramp_integral(t)
            r = _ramp(t)
            rmid = _ramp(t + F(0.5) * hh)
            for b in range(C):
                xr = prm[10, b] * ri
                nu = xr * F($inv_p)
                fr = nu - np.floor(nu)
                sphi, cphi = _sin_cos((F(2.0) * fr - F(1.0)) * prm[11, b])
                xref[b] = xr
                off[b] = prm[12, b] * (sphi + prm[13, b]) - F($p) * fr
                vc[b] = prm[14, b] * r * prm[12, b] * cphi
                vmid[b] = prm[10, b] * rmid
                dacc[b] = F(0.0)
            # which links lie inside one section for every variant of the block this step
            xlo = xref[0]
            xhi = xref[0]
            for b in range(C):
                xlo = min(xlo, xref[b])
                xhi = max(xhi, xref[b])
            ub = umx[0]
            for b in range(C):
                ub = _mx(ub, umx[b])
                umx[b] = F(0.0)
            _section_codes(code, float(xlo), float(xhi), float(ub))
            # link 0 (its trailing element n - 1 is still at the start of the step)
            for b in range(C):
                i = 0
                ip = n - 1
$pass1_16
                up[b] = un
                u0[b] = un
            if tr == 0:
                for b in range(C):
                    dvtr[b] = dvrow[b]
            # link i, then element i - 1 (both its links are updated now): the blended
            # properties where a variant may be near a section boundary, else the
            # section's own values with its zero terms left out
            for i in range(1, n):
                ip = i - 1
                cs = code[i]
$link_bodies
                if i == tr:
                    for b in range(C):
                        dvtr[b] = dvrow[b]
            # element n - 1 closes the ring
            for b in range(C):
                e = n - 1
                fe = fo[e, b]
                un_ahead = u0[b]
$pass2_16
            fo, fn = fn, fo
            if j == 0 and smp > 0:
                for b in range(C):
                    rdrv[smp - 1, b] = dacc[b]
            # the logger filter on the tracked segment's acceleration
            for b in range(C):
                xin[b] = dvtr[b] / hh
            for k in range(S):
                b0, b1, b2, a1, a2 = sos[k, 0], sos[k, 1], sos[k, 2], sos[k, 4], sos[k, 5]
                for b in range(C):
                    x = xin[b]
                    y = b0 * x + filt[k, 0, b]
                    filt[k, 0, b] = b1 * x - a1 * y + filt[k, 1, b]
                    filt[k, 1, b] = b2 * x - a2 * y
                    xin[b] = y
            for b in range(C):
                accel[b] = xin[b]
        # the sample's records
        te = F((k0 + smp + 1) * M) * hh
        rie = _ramp_integral(te)
        for b in range(C):
            racc[smp, b] = accel[b]
            rspd[smp, b] = v[tr, b]
            q = (F($inlet) - prm[10, b] * rie) * F($inv_P)
            q = q - F(n) * np.floor(q / F(n))
            i0 = int(np.floor(q))
            w = q - F(i0)
            rinl[smp, b] = (F(1.0) - w) * fo[i0 % n, b] + w * fo[(i0 + 1) % n, b]
            chk[b] = F(0.0)
        for i in range(n):
            for b in range(C):
                chk[b] += u[i, b] * F(0.0) + v[i, b] * F(0.0) + fo[i, b] * F(0.0)
        for b in range(C):
            if chk[b] != chk[b] and fbad[b] < 0:
                fbad[b] = k0 + smp + 1
                for i in range(n):
                    if not (np.isfinite(u[i, b]) and np.isfinite(v[i, b]) and np.isfinite(fo[i, b])):
                        lbad[b] = i
                        break
    if (nsamp * M) % 2 == 1:
        fo_state[:, :] = fo
    if nsamp > 0:
        _drive_sum(u, v, prm, s0, F((k0 + nsamp) * M) * hh, dacc)
        for b in range(C):
            rdrv[nsamp - 1, b] = dacc[b]


@njit(fastmath=FM, error_model="numpy")
def _block_links(u, v, fo_state, fo_spare, st, filt, accel, prm, s0, sos, k0, nsamp, M, h, tr,
                 racc, rspd, rdrv, rinl, fbad, lbad):
    # One variant, links innermost: u, v, fo_*, st are (n,), prm is (rows,).  Pass 1 runs over
    # all links, then pass 2 over all elements, each loop vectorised across links; the ring
    # neighbours come from shifted copies (fprev, unext), so every loop reads and writes at
    # one index.
    n = u.shape[0]
    S = sos.shape[0]
    hh = F(h)
    b = 0
    xref = np.empty(1, F)
    off = np.empty(1, F)
    vc = np.empty(1, F)
    vmid = np.empty(1, F)
    dacc = np.zeros(1, F)
    dvl = np.empty(n, F)
    drvl = np.empty(n, F)
    fprev = np.empty(n, F)
    unext = np.empty(n, F)
    fo = fo_state
    fn = fo_spare
    for smp in range(nsamp):
        for j in range(M):
            t = F((k0 + smp) * M + j) * hh
            ri = _ramp_integral(t)
            r = _ramp(t)
            rmid = _ramp(t + F(0.5) * hh)
            xr = prm[10] * ri
            nu = xr * F($inv_p)
            fr = nu - np.floor(nu)
            sphi, cphi = _sin_cos((F(2.0) * fr - F(1.0)) * prm[11])
            xref[0] = xr
            off[0] = prm[12] * (sphi + prm[13]) - F($p) * fr
            vc[0] = prm[14] * r * prm[12] * cphi
            vmid[0] = prm[10] * rmid
            fprev[0] = fo[n - 1]
            for i in range(1, n):
                fprev[i] = fo[i - 1]
            for i in range(n):
$links_pass1
            for i in range(n - 1):
                unext[i] = u[i + 1]
            unext[n - 1] = u[0]
            for e in range(n):
                fe = fo[e]
                un_ahead = unext[e]
$links_pass2
            if j == 0:
                acc = F(0.0)
                for i in range(n):
                    acc += drvl[i]
                if smp > 0:
                    rdrv[smp - 1, 0] = acc
            fo, fn = fn, fo
            x = dvl[tr] / hh
            for k in range(S):
                y = sos[k, 0] * x + filt[k, 0, 0]
                filt[k, 0, 0] = sos[k, 1] * x - sos[k, 4] * y + filt[k, 1, 0]
                filt[k, 1, 0] = sos[k, 2] * x - sos[k, 5] * y
                x = y
            accel[0] = x
        te = F((k0 + smp + 1) * M) * hh
        racc[smp, 0] = accel[0]
        rspd[smp, 0] = v[tr]
        q = (F($inlet) - prm[10] * _ramp_integral(te)) * F($inv_P)
        q = q - F(n) * np.floor(q / F(n))
        i0 = int(np.floor(q))
        w = q - F(i0)
        rinl[smp, 0] = (F(1.0) - w) * fo[i0 % n] + w * fo[(i0 + 1) % n]
        acc = F(0.0)
        for i in range(n):
            acc += u[i] * F(0.0) + v[i] * F(0.0) + fo[i] * F(0.0)
        if acc != acc and fbad[0] < 0:
            fbad[0] = k0 + smp + 1
            for i in range(n):
                if not (np.isfinite(u[i]) and np.isfinite(v[i]) and np.isfinite(fo[i])):
                    lbad[0] = i
                    break
    if (nsamp * M) % 2 == 1:
        fo_state[:] = fo
    if nsamp > 0:
        _drive_sum(u.reshape((n, 1)), v.reshape((n, 1)), prm.reshape((prm.shape[0], 1)), s0,
                   F((k0 + nsamp) * M) * hh, dacc)
        rdrv[nsamp - 1, 0] = dacc[0]


@njit(parallel=True, fastmath=FM, error_model="numpy")
def advance_links(u, v, fo, spare, st, filt, accel, prm, s0, sos, k0, nsamp, M, h, tr,
                  racc, rspd, rdrv, rinl, fbad, lbad):
    for blk in prange(u.shape[0]):
        _block_links(u[blk], v[blk], fo[blk], spare[blk], st[blk], filt[blk], accel[blk], prm[blk], s0, sos, k0,
                     nsamp, M, h, tr, racc[blk], rspd[blk], rdrv[blk], rinl[blk], fbad[blk], lbad[blk])


@njit(parallel=True, fastmath=FM, error_model="numpy")
def advance(u, v, fo, spare, st, filt, accel, prm, s0, sos, k0, nsamp, M, h, tr,
            racc, rspd, rdrv, rinl, fbad, lbad):
    kc = KC.copy()   # the link loop's constants, as values LLVM does not fold (see _pool)
    for blk in prange(u.shape[0]):
        _block(u[blk], v[blk], fo[blk], spare[blk], st[blk], filt[blk], accel[blk], prm[blk], s0, sos, k0, nsamp,
               M, h, tr, racc[blk], rspd[blk], rdrv[blk], rinl[blk], fbad[blk], lbad[blk], kc)
''')

def _pass1(rm: ReferenceModel, terms: dict, props: str, fprev: str, store: str, drive_store: str,
           share: bool = False) -> str:
    """Source of link i's force and velocity update (lane b).

    ``terms`` says which properties may be non-zero (rail, goods, curv, drive, brake):
    the terms of the others are left out, which changes no result (each is an exact
    zero added).  ``props`` defines the properties from ``s`` (the blend) or is empty
    (the section's values are set before the loop).

    With ``share`` (and friction), the velocity update and x of element i − 1's Zener
    update (pass 2, same loop) cost one division: with tanh = n/d, the update's fraction
    f/(m + h·C) times d² is ((f₀·d − R·n)·d) / (m·d² + h·(R·(d² − n²)/v_ε + c·d²)) = N/D,
    and 1/(D·d2) gives both N/D and k2·h/d2.
    """
    P = rm.pitch_m
    lines = ["ui = u[i, b]", "vi = v[i, b]", "fi = fo[i, b]", f"fp = {fprev}"]
    if props:
        lines += ["s = s0[i] + xref[b] + ui", f"s = s - F({rm.length_m!r}) * np.floor(s * F({1.0 / rm.length_m!r}))",
                  props]
    lines.append(f"mass = F({rm.mass_kg!r}) + goods * prm[7, b]" if terms["goods"] else f"mass = F({rm.mass_kg!r})")
    normal = ([f"rail * mass * F({GRAVITY_M_S2!r})"] if terms["rail"] else []) + (
        [f"curv * F({P!r}) * _mx(F(0.5) * (fp + fi), F(0.0))"] if terms["curv"] else [])
    resist = (["(prm[6, b] + prm[5, b] * abs(vi)) * normal"] if normal else []) + (
        [f"brake * F({P!r})"] if terms["brake"] else [])
    force, damping = "fi - fp", []
    if normal:
        lines.append("normal = " + " + ".join(normal))
    if terms["drive"]:
        lines += ["kdr = drive * prm[8, b]", "cdr = drive * prm[9, b]",
                  "drv = kdr * (off[b] - ui) + cdr * (vc[b] - vi)"]
        force += " + drv"
        store += "\n" + drive_store
    inv_veps = repr(1.0 / FRICTION_REG_SPEED_M_S)
    if resist:
        lines.append("resist = " + " + ".join(resist))
    if resist and share:
        damping = [f"resist * ((td - tn) * (td + tn)) * F({inv_veps})"] + (["cdr * td2"] if terms["drive"] else [])
        lines += [f"tn, td = _tanh_frac(vi * F({inv_veps}))", ZENER_X.replace("fe", "fp").split("\nx =")[0],
                  "td2 = td * td", f"num = ({force}) * td - resist * tn",
                  f"den = mass * td2 + hh * ({' + '.join(damping)})", "rz = F(1.0) / (den * d2)",
                  "dv = hh * (num * td) * (d2 * rz)", "x = prm[15, b] * (den * rz)"]
    else:
        if resist:
            lines += [f"sl = _tanh(vi * F({inv_veps}))", f"fd = resist * (F(1.0) - sl * sl) * F({inv_veps})"]
            force, damping = force + " - resist * sl", ["fd"]
        damping += ["cdr"] if terms["drive"] else []
        denominator = f"mass + hh * ({' + '.join(damping)})" if damping else "mass"
        lines.append(f"dv = hh * ({force}) / ({denominator})")
    lines += ["vn = vi + dv", "v[i, b] = vn", "un = ui + hh * (vn - vmid[b])", "u[i, b] = un", store]
    return "\n".join(lines)


ZENER_X = """fpl = _mx(fe, F(0.0))
d2 = prm[2, b] + prm[4, b] * fpl
x = prm[15, b] / d2"""
"""x = a·h of element e's Zener update (k2·h / d2); pass 1 may compute it, sharing a division."""

_PASS2 = '''
dq = (un_ahead - $behind)$per_link
y = _mn(_mx(dq * F($inv_w_c) + F(1.0), F(0.0)), F(1.0))
y3 = y * y * y
en = F($eps) * dq + F($one_m_eps) * (_mx(dq, F(0.0)) + F($w_c) * (y3 - F(0.5) * y3 * y - F(0.5)))
eo = st[e, b]
$zener_x
k1 = prm[0, b] + prm[3, b] * fpl
xs = _mx(x, F($small))
ix = _mn(d2 * prm[16, b], F($inv_small))
ex = _exp_neg(xs)
$phi
decay = F(1.0) - x * phi1
fn[e, b] = fe * decay + (F(1.0) - decay) * k1 * eo + (en - eo) * ((k1 + prm[1, b]) * phi1 + k1 * x * phi2)
st[e, b] = en
'''

# φ1, φ2: series below x = 0.05, closed form above.  Written as a branch for the
# variants-innermost loop and as selects for the links-innermost one: each is the
# form LLVM vectorises best there (measured: the other one runs 2-4x slower).
_PHI_BRANCH = """if x < F($small):
    phi1 = F(1.0) - x * (F(0.5) - x * (F(1.0 / 6.0) - x * F(1.0 / 24.0)))
    phi2 = F(0.5) - x * (F(1.0 / 6.0) - x * (F(1.0 / 24.0) - x * F(1.0 / 120.0)))
else:
    phi1 = (F(1.0) - ex) * ix
    phi2 = (xs - F(1.0) + ex) * ix * ix"""
_PHI_SELECT = """phi1 = _if_less(x, F($small), F(1.0) - x * (F(0.5) - x * (F(1.0 / 6.0) - x * F(1.0 / 24.0))),
                (F(1.0) - ex) * ix)
phi2 = _if_less(x, F($small), F(0.5) - x * (F(1.0 / 6.0) - x * (F(1.0 / 24.0) - x * F(1.0 / 120.0))),
                (xs - F(1.0) + ex) * ix * ix)"""

_TANH = {
    "rational": '''
    xc = _mn(_mx(x, F(-$clamp)), F($clamp))
    x2 = xc * xc
$p_poly
$q_poly
    ax = abs(x)
    return _if_less(ax, F($tiny), x, xc * p), _if_less(ax, F($tiny), F(1.0), q)''',
    "exp": '''
    ax = _mn(abs(x), F(20.0))
    e = _exp_neg(F(2.0) * ax)
    t = F(1.0) - e
    return _if_less(x, F(0.0), -t, t), F(1.0) + e''',
    "libm": '''
    return F(math.tanh(x)), F(1.0)''',
}


def _indent(text: str, spaces: int) -> str:
    pad = " " * spaces
    return "\n".join(pad + line if line.strip() else line for line in text.strip("\n").splitlines())


def _horner(var: str, x: str, coeffs, spaces: int = 4) -> str:
    """Horner lines for Σ coeffs[k]·x^k (coeffs from the lowest order)."""
    lines = [f"{var} = F({coeffs[-1]!r})"] + [f"{var} = {var} * {x} + F({c!r})" for c in reversed(coeffs[:-1])]
    return _indent("\n".join(lines), spaces)


def _layout_code(rm: ReferenceModel, only: tuple[int, ...] | None = None) -> tuple[str, list[str]]:
    """Code for the blended properties at loop position ``s``, and each property's expression."""
    names = ("rail", "goods", "curv", "drive", "brake")
    wanted = range(5) if only is None else only
    used = [k for k in range(len(rm.boundaries_m)) if any(rm.jumps[k, j] != 0.0 for j in wanted)]
    lines = []
    inv_w = 1.0 / rm.blend_m
    for k in used:
        c = float(rm.boundaries_m[k])
        if rm.ramp == "smoothstep":
            lines.append(f"yb{k} = _mn(_mx((s - F({c!r})) * F({inv_w!r}) + F(0.5), F(0.0)), F(1.0))")
            lines.append(f"sb{k} = yb{k} * yb{k} * (F(3.0) - F(2.0) * yb{k})")
        else:
            lines.append(f"yb{k} = _mn(_mx((s - F({c!r})) * F({inv_w!r}), F(-1.0)), F(1.0))")
            lines.append(f"sb{k} = F(0.5) + yb{k} - F(0.5) * yb{k} * abs(yb{k})")
    exprs = []
    for j in range(5):
        terms = [f"F({float(rm.base[j])!r})"] if rm.base[j] != 0.0 or j not in wanted else []
        if j in wanted:
            for k in used:
                jump = float(rm.jumps[k, j])
                if jump == 1.0:
                    terms.append(f"sb{k}")
                elif jump == -1.0:
                    terms.append(f"-sb{k}")
                elif jump != 0.0:
                    terms.append(f"F({jump!r}) * sb{k}")
        expr = " + ".join(terms).replace("+ -", "- ") if terms else "F(0.0)"
        lines.append(f"{names[j]} = {expr}")
        exprs.append(expr)
    return "\n".join(lines), exprs


PROPERTY_NAMES = ("rail", "goods", "curv", "drive", "brake")

SECTION_MARGIN_M = 1e-4
"""Least clearance, beyond the blend's reach, of a link taken to lie inside one section: more
than the rounding of its float32 loop position (another 1e-6 of |position| is added)."""


def _sections(rm: ReferenceModel, dtype, exprs: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The stretches between blended boundaries (and the loop's wrap), with their properties.

    Returns the stretches' end points (sections + 1,), float64, from 0 to L; each stretch's
    five properties (sections, 5) as the blend computes them away from every boundary (each
    smoothed step exactly 0 or 1: the same sums in the same order, so the same values).
    """
    points = np.unique(np.concatenate([[0.0, rm.length_m], rm.boundaries_m]))
    F = np.dtype(dtype).type
    values = []
    for lo, hi in zip(points[:-1], points[1:]):
        mid = 0.5 * (lo + hi)
        env = {"F": F, **{f"sb{k}": F(1.0 if c < mid else 0.0) for k, c in enumerate(rm.boundaries_m)}}
        values.append([F(eval(e, env)) for e in exprs])   # noqa: S307 - our own generated expressions
    return points, np.array(values, dtype)


def _terms(values) -> dict:
    return {name: bool(x != 0.0) for name, x in zip(PROPERTY_NAMES, values)}


def _inline(body: str, args: str, out: str, prefix: str) -> str:
    """A helper's body (parameter x, one return) written out in place: ``out = f(args)``.

    Its locals get ``prefix``, so they cannot meet the caller's names; written out, its
    constants can join the kernel's constant pool (see :func:`_pool`).
    """
    names = set(re.findall(r"^\s*(\w+)(?:, (\w+))? = ", body, re.M))
    local = {n for pair in names for n in pair if n} | {"x"}
    lines = [f"{prefix}x = {args}"]
    for line in body.strip("\n").splitlines():
        line = re.sub(r"\b(" + "|".join(sorted(local)) + r")\b", lambda m: prefix + m.group(1), line.strip())
        lines.append(f"{out} = {line[len('return '):]}" if line.startswith("return ") else line)
    return "\n".join(lines)


def _inline_helpers(text: str, prelude: dict) -> str:
    """The tanh and exp calls of the link loop written out (see :func:`_inline`)."""
    calls = {"_tanh_frac": prelude["tanh_body"], "_exp_neg": prelude["exp_body"]}

    def expand(m: re.Match) -> str:
        pad, out, fn, args = m.groups()
        return _indent(_inline(calls[fn], args, out, f"_{fn[1]}"), len(pad))

    return re.sub(r"^( *)(\w+(?:, \w+)?) = (_tanh_frac|_exp_neg)\((.*)\)$", expand, text, flags=re.M)


_LITERAL = re.compile(r"F\((-?[0-9][0-9.e+-]*(?: / [0-9][0-9.e+-]*)?)\)")


def _pool(text: str, pool: dict[str, int]) -> str:
    """Literal constants F(c) of the link loop as names kc_j, read from an array at the block's start.

    Written as literals, LLVM keeps each in the constant pool and reloads it inside the loop
    (an address and a broadcast: about a third of the loop's instructions); as values it
    cannot see, they stay in registers or are reloaded from the stack in one instruction.
    """
    return _LITERAL.sub(lambda m: f"kc_{pool.setdefault(m.group(1), len(pool))}", text)


def kernel_source(rm: ReferenceModel, dtype, tanh: str = "rational") -> str:
    """The Python source of the Numba kernel for one model, dtype and tanh."""
    dtype = np.dtype(dtype).name
    if dtype not in _EXP:
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    if tanh not in _TANH:
        raise ValueError(f"tanh must be one of {sorted(_TANH)}, got {tanh!r}")
    props, exprs = _layout_code(rm)
    everywhere = {name: e != "F(0.0)" for name, e in zip(PROPERTY_NAMES, exprs)}
    L, P, K = rm.length_m, rm.pitch_m, rm.K
    lane_store, drive_store = "dvrow[b] = dv\numx[b] = _mx(umx[b], abs(un))", "dacc[b] += drv"
    pass1 = _pass1(rm, everywhere, props, "fo[ip, b]", lane_store, drive_store)
    links_pass1 = _pass1(rm, everywhere, props, "fprev[i]", "dvl[i] = dv", "drvl[i] = drv").replace(", b]", "]")
    w = COMPRESSION_RAMP_M
    pass2_args = dict(
        per_link=f" * F({1.0 / K!r})" if K > 1 else "", inv_w_c=repr(1.0 / w), w_c=repr(w), eps=repr(COMPRESSION_TANGENT),
        one_m_eps=repr(1.0 - COMPRESSION_TANGENT), small=repr(SMALL_X), inv_small=repr(1.0 / SMALL_X))
    phi = lambda form: string.Template(form).substitute(small=repr(SMALL_X))
    pass2, pass2_shared = (string.Template(_PASS2).substitute(behind="up[b]", phi=phi(_PHI_BRANCH), zener_x=z,
                                                              **pass2_args) for z in (ZENER_X, ""))
    links_pass2 = string.Template(_PASS2).substitute(behind="u[e, b]", phi=phi(_PHI_SELECT), zener_x=ZENER_X,
                                                     **pass2_args).replace(", b]", "]")
    # the link loop's bodies: blended where a variant may be near a boundary, else one per
    # pattern of non-zero section properties
    points, values = _sections(rm, dtype, exprs)
    patterns: list[dict] = []
    kinds = []
    for row in values:
        t = _terms(row)
        if t not in patterns:
            patterns.append(t)
        kinds.append(patterns.index(t))
    def body(t: dict, props: str) -> str:
        share = t["rail"] or t["curv"] or t["brake"]   # a friction tanh to share a division with
        return "\n".join([_pass1(rm, t, props, "fo[ip, b]", lane_store, drive_store, share),
                          "e = ip\nfe = fp\nun_ahead = un", pass2_shared if share else pass2, "up[b] = un"])

    bodies = ["if cs < 0:", "    for b in range(C):", _indent(body(everywhere, props), 8)]
    for g, t in enumerate(patterns):
        bodies.append(f"elif KIND[cs] == {g}:")
        bodies += [f"    {name} = SECV[cs, {k}]" for k, name in enumerate(PROPERTY_NAMES) if t[name]]
        bodies += ["    for b in range(C):", _indent(body(t, ""), 8)]
    prelude, pool = _prelude_args(dtype, tanh), dict[str, int]()
    pass1, pass2, link_bodies = (_pool(_inline_helpers(text, prelude), pool)
                                 for text in (pass1, pass2, "\n".join(bodies)))
    kc = [float(eval(c)) for c in pool]   # noqa: S307 - numeric literals of our own source
    reach = rm.blend_m * (0.5 if rm.ramp == "smoothstep" else 1.0)
    drive_props, _ = _layout_code(rm, only=(3,))
    drive_only = drive_props + "\nkdr = drive * prm[8, b]\ncdr = drive * prm[9, b]"
    inlet = rm.drive_inlet_m - rm.blend_m - float(rm.position_m[0]) - 0.5 * P
    return _SOURCE.substitute(
        **prelude, kc=repr(kc), kc_locals=_indent("\n".join(f"kc_{j} = kc[{j}]" for j in range(len(kc))), 4),
        points=repr(points.tolist()), secv=repr(values.astype(np.float64).tolist()), kinds=repr(kinds),
        reach=repr(reach + SECTION_MARGIN_M), s00=repr(float(rm.position_m[0])),
        inv_p=repr(1.0 / rm.link_pitch_m), p=repr(rm.link_pitch_m), inlet=repr(inlet), inv_P=repr(1.0 / P),
        P=repr(P), pass1_16=_indent(pass1, 16), pass2_16=_indent(pass2, 16), link_bodies=_indent(link_bodies, 16),
        links_pass1=_indent(links_pass1, 16), links_pass2=_indent(links_pass2, 16),
        drive_only=_indent(drive_only, 12), L=repr(L), inv_L=repr(1.0 / L))


_KERNELS: dict[str, object] = {}
_LOCK = threading.Lock()


_LLVM_OPTIONS_SET = False


def _llvm_options() -> None:
    """Let LLVM's loop vectoriser version the link loops: they touch more arrays than its
    default limit of 8 run-time alias checks allows (it then gives up: "too many memory
    checks").  A process-wide LLVM setting; it only permits more checks."""
    global _LLVM_OPTIONS_SET
    if not _LLVM_OPTIONS_SET:
        import llvmlite.binding as llvm

        llvm.set_option("jaxchain", "-runtime-memory-check-threshold=128")
        llvm.set_option("jaxchain", "-vectorize-memory-check-threshold=256")
        llvm.set_option("jaxchain", "-memory-check-merge-threshold=256")
        _LLVM_OPTIONS_SET = True


def interleave(itemsize: int, lanes: int) -> int:
    """How many 512-bit vectors a link loop of ``lanes`` iterations works on at once (1, 2 or 4).

    Four independent vectors hide the latency of the long tanh/exp/division chain (measured
    1.3-1.4x over one); but a loop shorter than width x interleave never enters its vector
    body, so fewer lanes get fewer.
    """
    width = 64 // itemsize
    return 4 if lanes >= 4 * width else 2 if lanes >= 2 * width else 1


@contextlib.contextmanager
def _full_width(itemsize: int, vectors: int):
    """Compile with vectors of a whole AVX-512 register (16 float32 or 8 float64 lanes),
    ``vectors`` of them interleaved (see :func:`interleave`).

    LLVM's cost model prefers 256-bit vectors on these CPUs and interleaves little; the
    link loops run faster with both.  The loop vectoriser's width and interleave are
    process-wide options, so they are set only while a kernel compiles (under the lock)
    and then reset; the notes LLVM prints for loops it cannot vectorise at that width go
    to /dev/null meanwhile.
    """
    import os

    import llvmlite.binding as llvm

    with _LOCK:
        llvm.set_option("jaxchain", f"-force-vector-width={64 // itemsize}")
        llvm.set_option("jaxchain", f"-force-vector-interleave={vectors}")
        saved = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(null)
            llvm.set_option("jaxchain", "-force-vector-width=0")
            llvm.set_option("jaxchain", "-force-vector-interleave=0")


def cache_dir():
    """Where compiled kernels are kept between runs: $JAXCHAIN_NUMBA_CACHE (``0``: no cache),
    else ~/.cache/jaxchain/numba; None when caching is off or the folder cannot be made."""
    import os
    from pathlib import Path

    setting = os.environ.get("JAXCHAIN_NUMBA_CACHE")
    if setting == "0":
        return None
    folder = Path(setting) if setting else Path.home() / ".cache" / "jaxchain" / "numba"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


_HEADER = """# generated by jaxchain.reference.numba_stepper; safe to delete
from jaxchain.reference.numba_stepper import FASTMATH as _FASTMATH, _pow2_from_magic, _mx, _mn, _if_less
FM = set(_FASTMATH)
"""


def _kernel(source: str):
    """The namespace of a kernel source, its functions compiled on first call (one per source).

    With a cache folder the source is written there as a module and compiled with
    ``cache=True``, so a later process loads the machine code instead of compiling.
    """
    with _LOCK:
        _llvm_options()
        if source in _KERNELS:
            return _KERNELS[source]
        folder = cache_dir()
        if folder is not None:
            import hashlib
            import importlib.util

            text = _HEADER + source.replace("@njit(", "@njit(cache=True, ")
            name = "jaxchain_kernel_" + hashlib.sha1(text.encode()).hexdigest()[:16]
            file = folder / f"{name}.py"
            if not file.exists() or file.read_text() != text:
                tmp = file.with_suffix(f".{threading.get_ident()}.tmp")
                tmp.write_text(text)
                tmp.replace(file)
            spec = importlib.util.spec_from_file_location(name, file)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module   # numba's cache re-imports the module by name
            spec.loader.exec_module(module)
            namespace = vars(module)
        else:
            namespace = {"FM": set(FASTMATH), "_pow2_from_magic": _pow2_from_magic, "_mx": _mx, "_mn": _mn,
                         "_if_less": _if_less}
            exec(compile(source, "<jaxchain numba kernel>", "exec"), namespace)
        _KERNELS[source] = namespace
        return namespace


# --- the Python-side stepper ------------------------------------------------------------------

PARAM_ROWS = 17


@dataclasses.dataclass
class BlockState:
    """State in block layout: u, v, force, strain (blocks, n, C); filt (blocks, S, 2, C);
    accel, first_bad, bad_link (blocks, C); step (int)."""

    u: np.ndarray
    v: np.ndarray
    force: np.ndarray
    strain: np.ndarray
    filt: np.ndarray
    accel: np.ndarray
    first_bad: np.ndarray
    bad_link: np.ndarray
    step: int = 0


def chunking(batch: int, threads: int, chunk: int | None = None, simd: int = 8) -> tuple[int, int]:
    """(variants per block C, blocks): at most ``chunk`` (default 64) per block, the blocks a
    multiple of the threads when there are enough variants, C a multiple of the SIMD width when C > it."""
    limit = MAX_CHUNK if chunk is None else int(chunk)
    per_thread = -(-batch // max(1, threads))
    C = max(1, min(limit, per_thread))
    if C > simd:
        C = -(-C // simd) * simd
    blocks = -(-batch // C)
    if batch >= threads > 1:
        blocks = -(-blocks // threads) * threads
    return C, blocks


class NumbaStepper:
    """B variants of a chain model advanced by the compiled kernel.

    Args:
        model: a :class:`jaxchain.model.ChainModel` (or a :class:`ReferenceModel`).
        p: :class:`jaxchain.params.ModelParams`, leaves scalar or (B,).
        dt_s, steps_per_sample: integration step and steps per logger sample.
        dtype: np.float32 or np.float64.
        batch: B (default: the parameters' batch size).
        chunk: most variants per block (default 64).
        tanh: 'rational' (float32-accurate rational, vectorised; default), 'exp'
            (float64-accurate, from the vectorised exp) or 'libm' (math.tanh).
        layout: 'variants' (variants innermost, blocks of up to ``chunk``), 'links'
            (links innermost, one variant per block: for fewer variants than a SIMD
            register holds) or 'auto' (links below that, else variants).
    """

    def __init__(self, model, p, dt_s: float, steps_per_sample: int, dtype=np.float64, batch: int | None = None,
                 chunk: int | None = None, tanh: str = "rational", layout: str = "auto"):
        self.rm = model if isinstance(model, ReferenceModel) else reference_model(model)
        self.dtype = np.dtype(dtype)
        self.h = float(dt_s)
        self.M = int(steps_per_sample)
        q = reference_params(p, batch, np.float64)
        self.B = int(q.p1.shape[0])
        simd = 32 // self.dtype.itemsize
        if layout not in ("auto", "variants", "links"):
            raise ValueError(f"layout must be 'auto', 'variants' or 'links', got {layout!r}")
        self.layout = layout if layout != "auto" else ("links" if self.B < simd else "variants")
        if self.layout == "links":
            self.C, self.blocks = 1, self.B
        else:
            self.C, self.blocks = chunking(self.B, numba.get_num_threads(), chunk, simd)
        self.sos = logger_sos(self.rm.sample_rate_hz, self.h).astype(self.dtype)
        rm, h = self.rm, self.h
        load_per_m = q.load * (GRAVITY_M_S2 / rm.carry_length_m)
        half = np.pi / q.teeth
        rows = [q.p1, q.p2, q.p3, q.p4, q.p5, q.G, q.mu0 + q.H * load_per_m,
                q.load * (rm.pitch_m / rm.carry_length_m), rm.K * q.k_D, rm.K * q.c_D, q.speed, half,
                rm.link_pitch_m / (2.0 * np.sin(half)), np.sin(half),
                2.0 * np.pi * q.speed / (q.teeth * rm.link_pitch_m), q.p2 * h, 1.0 / (q.p2 * h)]
        assert len(rows) == PARAM_ROWS
        self.prm = self._to_blocks(np.stack(rows).astype(self.dtype))   # (blocks, rows, C)
        self.s0 = rm.position_m.astype(self.dtype)
        self.vectors = interleave(self.dtype.itemsize, rm.n if self.layout == "links" else self.C)
        # the source names the interleave, so that kernels compiled with each are kept apart
        self.source = kernel_source(rm, self.dtype, tanh) + f"\n# LLVM vector interleave {self.vectors}\n"
        self._ns = _kernel(self.source)
        self._spare: np.ndarray | None = None

    # layout conversions
    def _to_blocks(self, a: np.ndarray) -> np.ndarray:
        """(..., B) → (blocks, ..., C), padding by repeating the last variant."""
        total = self.C * self.blocks
        pad = total - a.shape[-1]
        if pad:
            a = np.concatenate([a, np.repeat(a[..., -1:], pad, axis=-1)], axis=-1)
        a = a.reshape(a.shape[:-1] + (self.blocks, self.C))
        return np.ascontiguousarray(np.moveaxis(a, -2, 0))

    def _from_blocks(self, a: np.ndarray) -> np.ndarray:
        a = np.moveaxis(a, 0, -2)
        return a.reshape(a.shape[:-2] + (self.blocks * self.C,))[..., : self.B]

    def initial_state(self) -> BlockState:
        """At rest, unstretched."""
        z = np.zeros((self.blocks, self.rm.n, self.C), self.dtype)
        minus = -np.ones((self.blocks, self.C), np.int64)
        return BlockState(z.copy(), z.copy(), z.copy(), z.copy(),
                          np.zeros((self.blocks, self.sos.shape[0], 2, self.C), self.dtype),
                          np.zeros((self.blocks, self.C), self.dtype), minus, minus.copy(), 0)

    def from_ref_state(self, st: RefState) -> BlockState:
        b = lambda a: self._to_blocks(np.asarray(a, self.dtype))
        minus = -np.ones((self.blocks, self.C), np.int64)
        return BlockState(b(st.u), b(st.v), b(st.force), b(st.strain), b(st.filt), b(st.accel), minus,
                          minus.copy(), int(st.step))

    def to_ref_state(self, st: BlockState) -> RefState:
        f = self._from_blocks
        return RefState(f(st.u), f(st.v), f(st.force), f(st.strain), f(st.filt), f(st.accel), int(st.step))

    def compile(self) -> float:
        """Compile the kernel (if not yet) and return the seconds it took."""
        import time

        t0 = time.perf_counter()
        self.advance(self.initial_state(), 0)
        return time.perf_counter() - t0

    def advance(self, st: BlockState, samples: int) -> dict[str, np.ndarray]:
        """Advance ``st`` in place by ``samples`` logger samples (st.step must be a multiple of M).

        Returns the records, each (samples, B): accel_m_s2, speed_m_s, drive_force_N, inlet_force_N
        (the channels of :func:`jaxchain.stepper.record`, at the end of each sample).
        """
        if st.step % self.M:
            raise ValueError("the state must be at a sample boundary")
        samples = int(samples)
        rec = [np.zeros((self.blocks, samples, self.C), self.dtype) for _ in range(4)]
        if self._spare is None or self._spare.shape != st.force.shape:
            self._spare = np.empty_like(st.force)
        links = self.layout == "links"   # one variant per block: the link arrays as (blocks, n)
        flat = (lambda a: a.reshape(a.shape[:2])) if links else (lambda a: a)
        kernel = self._ns["advance_links" if links else "advance"]
        with contextlib.nullcontext() if kernel.signatures else _full_width(self.dtype.itemsize, self.vectors):
            kernel(flat(st.u), flat(st.v), flat(st.force), flat(self._spare), flat(st.strain), st.filt, st.accel,
                   flat(self.prm), self.s0, self.sos, st.step // self.M, samples, self.M, self.h, self.rm.tracked,
                   *rec, st.first_bad, st.bad_link)
        st.step += samples * self.M
        names = ("accel_m_s2", "speed_m_s", "drive_force_N", "inlet_force_N")
        return {k: self._from_blocks(r) for k, r in zip(names, rec)}

    def first_bad(self, st: BlockState) -> tuple[np.ndarray, np.ndarray]:
        """(first sample with a non-finite value, its segment), per variant, −1 while finite."""
        return self._from_blocks(st.first_bad), self._from_blocks(st.bad_link)


def rational_tanh(x, dtype=np.float64) -> np.ndarray:
    """The kernel's rational tanh evaluated in NumPy, for checks against ``np.tanh``."""
    x = np.asarray(x, dtype)
    xc = np.clip(x, -TANH_CLAMP, TANH_CLAMP).astype(dtype)
    x2 = xc * xc
    p = np.full_like(x, TANH_P[-1])
    for c in reversed(TANH_P[:-1]):
        p = p * x2 + dtype(c)
    q = np.full_like(x, TANH_Q[-1])
    for c in reversed(TANH_Q[:-1]):
        q = q * x2 + dtype(c)
    return np.where(np.abs(x) < TANH_TINY, x, xc * p / q)


def _prelude_args(dtype, tanh: str) -> dict:
    """Substitutions of the helper functions' source (dtype, tanh, exp)."""
    e = _EXP[np.dtype(dtype).name]
    return dict(
        dtype=np.dtype(dtype).name,
        exp_body=string.Template(_EXP_BODY).substitute(
            exp_max=repr(e["max"]), exp_magic=repr(e["magic"]), ln2_hi=repr(e["ln2_hi"]), ln2_lo=repr(e["ln2_lo"]),
            exp_poly=_horner("p", "r", [1.0 / math.factorial(k) for k in range(int(e["degree"]) + 1)])),
        tanh_body=string.Template(_TANH[tanh]).substitute(
            clamp=repr(TANH_CLAMP), tiny=repr(TANH_TINY),
            p_poly=_horner("p", "x2", list(TANH_P)), q_poly=_horner("q", "x2", list(TANH_Q))))


def kernel_tanh(x, dtype=np.float64, tanh: str = "rational") -> tuple[np.ndarray, np.ndarray]:
    """The kernel's own compiled tanh(x) and e^{−|x|} applied to an array (for tests)."""
    src = string.Template(_PRELUDE + '''

@njit(fastmath=FM, error_model="numpy")
def apply(a, out, expo):
    for i in range(a.shape[0]):
        out[i] = _tanh(a[i])
        expo[i] = _exp_neg(abs(a[i]))
''').substitute(**_prelude_args(dtype, tanh))
    ns = _kernel(src)
    a = np.ascontiguousarray(np.ravel(np.asarray(x, dtype)))
    out, expo = np.empty_like(a), np.empty_like(a)
    ns["apply"](a, out, expo)
    return out.reshape(np.shape(x)), expo.reshape(np.shape(x))

"""``pitch_pattern``: element rest lengths repeating every c links, the sprocket pulling one actual link per tooth.

References nobody here wrote: the chain travel as the running sum of the engaged links' actual pitches
(``np.cumsum``) with MODEL.md's polygon inside each tooth, and the Fourier series of the staircase speed
v·ε(⌊ν⌋ mod c) (lines at k·f_z/c only, at the pattern's discrete Fourier coefficients times the
sampled step's Dirichlet kernel).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_recompilation import compilations  # tests/ is on sys.path under pytest

from jaxchain import build_model, load_params, load_rig
from jaxchain.effects import drive_motion, pitch_pattern_fields
from jaxchain.params import EffectParams
from jaxchain.simulate import choose_time_step, run_model
from jaxchain.stepper import StepperConfig, simulate_records, time_step

RIG = load_rig()
P = RIG.pitch_m
ON = frozenset({"pitch_pattern"})
RNG = np.random.default_rng(14)


def _pattern(c: int) -> np.ndarray:
    eps = RNG.uniform(-1.5e-3, 1.5e-3, c)
    return eps - eps.mean()


def _motion(eps, nu, speed, teeth):
    """(offset, speed) of the drive at teeth passed ν (after the ramp: X_ref = v·(t − 0.5 s)), float64."""
    fx = EffectParams(**pitch_pattern_fields(eps, P))
    t = jnp.asarray(nu * P / speed + 0.5)
    return [np.asarray(x) for x in drive_motion(ON, fx, t, speed, P, teeth)]


@pytest.mark.parametrize("c", [2, 3, 4, 5])
def test_the_chain_travels_the_engaged_links_actual_pitches(c):
    """X(ν) − X_ref = Σ_{j<n} p·ε_j + ε_n·(p·f + δ(f)): the running sum of actual pitches, and inside a tooth
    MODEL.md's polygon travel stretched to the engaged link's pitch."""
    eps, z, v = _pattern(c), 12.0, 0.22
    nu = np.linspace(3.0 * c, 5.0 * c, 2 * c * 40, endpoint=False) + 0.0125  # 40 points a tooth, none on an edge
    n, f = np.floor(nu).astype(int), nu - np.floor(nu)
    phi = (2.0 * f - 1.0) * np.pi / z
    radius = P / (2.0 * np.sin(np.pi / z))
    polygon = radius * (np.sin(phi) + np.sin(np.pi / z)) - P * f
    before = np.concatenate([[0.0], np.cumsum(np.tile(P * eps, 6))])[n - 3 * c]  # the sum is c-periodic
    expected = before + eps[n % c] * (P * f + polygon)
    v_c = 2.0 * np.pi * v / (z * P) * radius * np.cos(phi)
    with jax.enable_x64(True):
        offset, speed = _motion(eps, nu, v, z)
    np.testing.assert_allclose(offset, expected, rtol=0, atol=1e-12 * P)
    np.testing.assert_allclose(speed, eps[n % c] * v_c, rtol=0, atol=1e-12)


def test_two_harmonics_carry_every_pattern_of_up_to_five_and_refuse_more():
    with pytest.raises(ValueError, match="harmonics \\[3\\]"):
        pitch_pattern_fields(_pattern(6), P)
    with pytest.raises(ValueError, match="2…8"):
        pitch_pattern_fields([1e-3], P)


@pytest.mark.parametrize("c", [3, 4])
def test_speed_lines_sit_at_k_fz_over_c_with_the_patterns_fourier_levels(c):
    """Sampled M times a tooth (z → ∞: no polygon), the extra speed v·ε_n has DFT lines only at k·f_z/c,
    k ≢ 0 mod c, of one-sided amplitude 2·v·|E_k|/c·|sin(πk/c)/(M·sin(πk/(cM)))|, E_k = Σ ε_j e^{−2πikj/c}."""
    eps, v, M, periods = _pattern(c), 0.3, 64, 8
    nu = 10.0 * c + (np.arange(M * c * periods) + 0.5) / M
    with jax.enable_x64(True):
        speed = _motion(eps, nu, v, 1e6)[1]
    amplitude = 2.0 * np.abs(np.fft.rfft(speed)) / speed.size
    k = np.arange(1, 4 * c)
    e_k = np.fft.fft(eps)[k % c]
    kernel = np.abs(np.sin(np.pi * k / c) / (M * np.sin(np.pi * k / (c * M))))
    np.testing.assert_allclose(amplitude[k * periods], 2.0 * v * np.abs(e_k) / c * kernel, rtol=1e-6, atol=1e-12)
    others = np.delete(amplitude[: 4 * c * periods], k * periods)
    assert others.max() < 1e-9 * v  # nothing between the lines, nothing at the integer meshing harmonics


def test_gradient_through_a_run_matches_finite_differences():
    """d/dθ of a short run's output for θ = (first-harmonic amplitude, phase): forward mode against central
    differences, float64, K = 10."""
    model = build_model(RIG, 10)
    base = load_params().for_run(0.22, 20.0, "A", 12)
    with jax.enable_x64(True):
        h, M, _ = choose_time_step(model, base)
        cfg = StepperConfig(link_axis=1, effects=ON)
        ts = time_step(RIG.sample_rate_hz, h, M, True, jnp.float64)

        def loss(theta):
            fx = EffectParams(pitch_deviation_m=theta[0], pitch_phase_rad=theta[1], pitch_cavities=3.0)
            p = jax.tree_util.tree_map(lambda x: jnp.reshape(jnp.asarray(x, jnp.float64), (1, 1)),
                                       dataclasses.replace(base, effects=fx))
            rec = simulate_records(model, cfg, ts, p, 1, 400, jnp.float64)
            return jnp.mean(rec["accel_m_s2"][200:] ** 2) + 1e-3 * jnp.mean(rec["drive_force_N"][200:])

        theta = jnp.array([2e-4, 0.7])
        fwd = np.asarray(jax.jacfwd(loss)(theta))
        primal = jax.jit(loss)
        step = np.array([1e-7, 1e-4])
        fd = np.array([(primal(theta + e) - primal(theta - e)) / (2 * e[i]) for i, e in enumerate(np.diag(step))])
    assert np.all(fwd != 0)
    np.testing.assert_allclose(fwd, fd, rtol=2e-3)


def test_a_new_pattern_and_new_cavities_do_not_recompile_and_off_is_the_base_model():
    model = build_model(RIG, 10)
    base = load_params().for_run(0.22, 20.0, "A", 12)

    def run(effects, **fx):
        return run_model(model, dataclasses.replace(base, effects=EffectParams(**fx)), 2.0, effects=effects,
                         progress=False).record

    first = run(ON, **pitch_pattern_fields(_pattern(3), P))
    with compilations() as seen:
        second = run(ON, **pitch_pattern_fields(_pattern(5), P))
    assert seen == []
    assert not np.allclose(first.accel_m_s2, second.accel_m_s2)
    off = run(frozenset())
    zero = run(ON, pitch_cavities=3.0)
    np.testing.assert_array_equal(off.to_numpy(), zero.to_numpy())

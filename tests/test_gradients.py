"""Gradients through the simulator: forward mode, checkpointed reverse mode and finite differences agree."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxchain import build_model, load_params, load_rig
from jaxchain.params import FrictionParams
from jaxchain.simulate import choose_time_step
from jaxchain.stepper import StepperConfig, simulate_records, time_step


def test_forward_reverse_and_finite_differences_agree():
    model = build_model(load_rig(), 10)
    base = load_params().for_run(0.22, 20.0, "A", 12)
    with jax.enable_x64(True):
        h, M, _ = choose_time_step(model, base)
        samples = 600  # 1.2 s

        def loss(theta, checkpoint=False):
            p = dataclasses.replace(base, friction=FrictionParams(theta[0], theta[1], theta[2]))
            p = jax.tree_util.tree_map(lambda x: jnp.reshape(jnp.asarray(x, jnp.float64), (1, 1)), p)
            # reverse mode: a static count of steps per sample (a bound above M, the extra steps masked off);
            # forward mode and the primal: the traced count, as the fits run it
            cfg = StepperConfig(link_axis=1, checkpoint_samples=checkpoint, step_bound=M + 3 if checkpoint else 0)
            ts = time_step(model.rig.sample_rate_hz, h, M, True, jnp.float64)
            rec = simulate_records(model, cfg, ts, p, 1, samples, jnp.float64)
            return jnp.mean(rec["speed_m_s"][300:] ** 2) + 1e-4 * jnp.mean(rec["inlet_force_N"][300:])

        theta = jnp.array([0.18, 0.25, 2e-4])
        primal = jax.jit(loss)
        fwd = np.asarray(jax.jacfwd(loss)(theta))
        rev = np.asarray(jax.grad(lambda t: loss(t, checkpoint=True))(theta))
        scale = np.array([1e-4, 1e-4, 1e-7])
        fd = np.array([(primal(theta + e) - primal(theta - e)) / (2 * e[i])
                       for i, e in enumerate(np.diag(scale))])
    np.testing.assert_allclose(rev, fwd, rtol=1e-8)
    np.testing.assert_allclose(fwd, fd, rtol=2e-3)
    assert np.all(np.isfinite(fwd)) and np.all(fwd != 0)

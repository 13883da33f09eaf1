"""The engine's seams (issue 11): an effect added by one registry entry, subcommand modules that must load."""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.close_loop_candidates import candidate_of
from fitting.tensile import element_strain, force_history
from jaxchain import build_model, cli, effects, load_params, load_rig
from jaxchain.effects import REGISTRY, Effect, Parameter, TensileTerm, register, unregister
from jaxchain.params import EffectParams, ZenerParams
from jaxchain.simulate import run_model


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ToyParams(EffectParams):
    """EffectParams with the toy effects' fields."""

    toy_k_N_per_m: Any = 0.0
    toy_amplitude_m: Any = 0.0


def _toy_spring_arm(f, strain_old, strain_new, dt_s, e):
    """A linear spring in parallel with the element: its force is k·E."""
    return f + e.toy_k_N_per_m * (strain_new - strain_old)


def _toy_wobble(e, t, speed_m_s, pitch_m, teeth):
    """The sprocket's tooth position offset by A·sin(2π·3 Hz·t), with its exact rate."""
    w = 2.0 * jnp.pi * 3.0
    return e.toy_amplitude_m * jnp.sin(w * t), e.toy_amplitude_m * w * jnp.cos(w * t)


@pytest.fixture
def toy_effects():
    spring = Effect("toy_spring", "material", (Parameter("toy_k_N_per_m", "N/m", 1e5, 0.0),),
                    tensile=TensileTerm(arm_step=_toy_spring_arm), fitted=("toy_k_N_per_m",), in_catalog=False)
    wobble = Effect("toy_wobble", "drive", (Parameter("toy_amplitude_m", "m", 1e-4),), chain_term=_toy_wobble,
                    signature="a line at 3 Hz", fitted=("toy_amplitude_m",), starts=((1e-5,), (1e-4,)))
    register(spring)
    register(wobble)
    yield spring, wobble
    unregister("toy_spring")
    unregister("toy_wobble")


def test_a_registered_material_effect_runs_through_the_tensile_model(toy_effects):
    # p4 = p5 = 0: the parallel spring's force enters F⁺ of k1, d2 (the element's total force), so the
    # closed form below holds where the coefficients do not depend on the force
    mat = ZenerParams.from_paper_units(1200.0, 2500.0, 1000.0, 0.0, 0.0)
    with jax.enable_x64(True):
        t = jnp.linspace(0.0, 2.0, 401)
        strain = element_strain(0.3e-3 * jnp.abs(jnp.sin(2.0 * t)), 3)
        dt = jnp.diff(t)
        k = 4e5
        base = force_history(mat, dt, strain)
        both = force_history(mat, dt, strain, {"toy_spring"}, ToyParams(toy_k_N_per_m=k))
        # closed form: the parallel spring adds k·E at every sample; with maxwell2 off, nothing else changes
        np.testing.assert_allclose(np.asarray(both - base), k * np.asarray(strain), rtol=1e-10, atol=1e-9)
        both_and_arm = force_history(mat, dt, strain, {"toy_spring", "maxwell2"},
                                     ToyParams(toy_k_N_per_m=k, maxwell2_k_N_per_m=0.0))
        np.testing.assert_allclose(np.asarray(both_and_arm), np.asarray(both), rtol=1e-12)


def test_a_registered_run_effect_is_a_close_loop_candidate_and_simulates(toy_effects):
    _, wobble = toy_effects
    cand = candidate_of("toy_wobble", {}, "a line at 3 Hz in two runs", 5.0)
    assert cand.unknowns == wobble.fitted and cand.starts.shape == (2, 1) and not cand.slow_runs
    assert "toy_wobble" in effects.CATALOG  # the tables read from the registry see it
    model = build_model(load_rig(), 10)
    p = dataclasses.replace(load_params().for_run(0.22, 50.0, "A", 12), effects=ToyParams(toy_amplitude_m=2e-4))
    base = run_model(model, p, 2.0, progress=False, float64=True).record.accel_m_s2.to_numpy()
    off = run_model(model, dataclasses.replace(p, effects=ToyParams()), 2.0, progress=False, float64=True,
                    effects=frozenset({"toy_wobble"})).record.accel_m_s2.to_numpy()
    on = run_model(model, p, 2.0, progress=False, float64=True,
                   effects=frozenset({"toy_wobble"})).record.accel_m_s2.to_numpy()
    # zero amplitude: the base model.  Not bit for bit: the extra term changes how XLA fuses the drive's
    # per-sample terms, so they round differently; in float64 that stays at rounding level.
    np.testing.assert_allclose(off, base, rtol=0, atol=1e-9 * np.abs(base).max())
    assert np.sqrt(np.mean((on - base) ** 2)) > 1e-3 * np.sqrt(np.mean(base**2))


def test_registry_entries_name_existing_fields():
    fields = {f.name for f in dataclasses.fields(EffectParams)}
    for e in REGISTRY.values():
        assert set(e.fields) <= fields, e.name
        assert set(e.fitted) | set(e.held) <= set(e.fields), e.name
        assert all(len(s) == len(e.fitted) for s in e.starts if e.where != "material"), e.name


def test_a_missing_subcommand_module_is_an_error(monkeypatch):
    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", (*cli.SUBCOMMAND_MODULES, "fitting.cli_no_such_module"))
    with pytest.raises(ImportError, match="fitting.cli_no_such_module"):
        cli.build_parser()


def test_a_broken_subcommand_module_is_an_error(monkeypatch, tmp_path):
    (tmp_path / "broken_subcommands.py").write_text("import no_such_dependency_of_jaxchain\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", ("broken_subcommands",))
    with pytest.raises(ImportError, match="broken_subcommands.*no_such_dependency_of_jaxchain"):
        cli.build_parser()
    sys.modules.pop("broken_subcommands", None)

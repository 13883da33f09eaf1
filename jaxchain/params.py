"""Parameter pytrees, kept apart from the static structure of the model.

Every leaf is an array (or a Python float that becomes one), so any parameter
can be batched over variants (leading axis) and differentiated; nothing here
changes the shape of the computation.  SI units throughout; the paper's units
appear only in :func:`load_params` / :func:`save_params` (DATA.md's
params.toml).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import checks
from .errors import DatasetError
from .rig import MAX_MU


@typing.dataclass_transform(frozen_default=True)
def _pytree(cls):
    """A frozen dataclass whose every field is a pytree leaf (or sub-tree)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree
class ZenerParams:
    """Zener_M material law (MODEL.md 2) in SI units, per link (element).

    k1 = p1 + p4·F⁺,  k2 = p2,  d2 = p3 + p5·F⁺.
    """

    p1_N_per_m: Any
    p2_N_per_m: Any
    p3_Ns_per_m: Any
    p4_per_m: Any
    p5_s_per_m: Any

    @classmethod
    def from_paper_units(cls, p1_N_per_mm, p2_N_per_mm, p3_Ns_per_mm, p4_per_mm, p5_s_per_mm):
        """From the paper's units (N/mm, N·s/mm, 1/mm, s/mm): each ×1000."""
        return cls(
            p1_N_per_mm * 1e3, p2_N_per_mm * 1e3, p3_Ns_per_mm * 1e3, p4_per_mm * 1e3, p5_s_per_mm * 1e3
        )

    def to_paper_units(self) -> dict[str, np.ndarray]:
        """{'p1_N_per_mm': …, …}, the paper's units."""
        names = ("p1_N_per_mm", "p2_N_per_mm", "p3_Ns_per_mm", "p4_per_mm", "p5_s_per_mm")
        values = (self.p1_N_per_m, self.p2_N_per_m, self.p3_Ns_per_m, self.p4_per_m, self.p5_s_per_m)
        return {n: np.asarray(v) / 1e3 for n, v in zip(names, values)}


@_pytree
class FrictionParams:
    """Friction characteristic of one slide rail: μ(v, w) = μ0 + G·v + H·w (MODEL.md 3)."""

    mu0: Any
    G_s_per_m: Any
    H_m_per_N: Any


@_pytree
class DriveParams:
    """Stiff coupling of the held links to the sprocket teeth (MODEL.md 5)."""

    k_D_N_per_m: Any = 2.0e6
    c_D_Ns_per_m: Any = 400.0


@_pytree
class RunConditions:
    """Conditions of one conveyor run; teeth is a (differentiable) number."""

    speed_m_s: Any
    load_kg: Any
    teeth: Any


@_pytree
class EffectParams:
    """Parameters of every effect of :mod:`jaxchain.effects`, SI units; an effect not switched on ignores them.

    The defaults are harmless (zero amplitudes, finite time constants), so an
    effect switched on with default parameters changes nothing.
    """

    maxwell2_k_N_per_m: Any = 0.0
    maxwell2_d_Ns_per_m: Any = 1.0e6
    stiffening_p6_N_per_m2: Any = 0.0
    ripple_amplitude: Any = 0.0
    ripple_ratio: Any = 1.0
    pitch_deviation_m: Any = 0.0
    pitch_phase_rad: Any = 0.0
    pitch_deviation2_m: Any = 0.0
    pitch_phase2_rad: Any = 0.0
    pitch_cavities: Any = 4.0
    impact_N_s_per_m_s: Any = 0.0
    stribeck_dmu: Any = 0.0
    stribeck_v_s_m_s: Any = 0.02
    fixed_ripple_amplitude: Any = 0.0
    fixed_ripple_hz: Any = 1.0


@_pytree
class ModelParams:
    """Everything one simulated run depends on, as one pytree.

    ``friction`` is the characteristic of the rail the run uses.
    ``stiffness_scale`` multiplies p1, p2 (and p4) — the paper's stiffness variants.
    ``effects`` holds the parameters of the model extensions (used only by
    those switched on, :mod:`jaxchain.effects`).
    """

    material: ZenerParams
    friction: FrictionParams
    drive: DriveParams
    run: RunConditions
    stiffness_scale: Any = 1.0
    effects: EffectParams = EffectParams()


def field_floats(params) -> dict[str, float]:
    """{field: value} of a parameter dataclass with scalar leaves, as Python floats (for JSON)."""
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}


def check_finite_params(p) -> None:
    """Raise ValueError naming the first parameter leaf that holds NaN or inf."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(p)[0]:
        values = np.asarray(leaf, dtype=float)
        if not np.all(np.isfinite(values)):
            name = jax.tree_util.keystr(path, simple=True, separator=".")
            raise ValueError(f"parameter {name} is not finite: {values.ravel()[~np.isfinite(values.ravel())][0]}")


@dataclasses.dataclass(frozen=True)
class ParameterSet:
    """The contents of a params.toml: material, friction per rail, drive."""

    material: ZenerParams
    friction: dict[str, FrictionParams]
    drive: DriveParams

    def for_run(self, speed_m_s: float, load_kg: float, rail: str, teeth: float) -> ModelParams:
        """The model parameters of one run on ``rail``.

        Raises:
            InputError: a condition out of range (:func:`jaxchain.checks.run_conditions`), or a
                rail this set has no friction for.
        """
        speed_m_s, load_kg, teeth, rail = checks.run_conditions(speed_m_s, load_kg, teeth, rail, self.friction)
        return ModelParams(
            material=self.material,
            friction=self.friction[rail],
            drive=self.drive,
            run=RunConditions(speed_m_s, load_kg, teeth),
        )


_MATERIAL_KEYS = ("p1_N_per_mm", "p2_N_per_mm", "p3_Ns_per_mm", "p4_per_mm", "p5_s_per_mm")
_FRICTION_KEYS = ("mu0", "G_s_per_m", "H_m_per_N")


def _table(doc: dict, key: str, file: Path, default: dict | None = None) -> dict:
    value = doc.get(key, default)
    if not isinstance(value, dict):
        raise DatasetError(file, f"[{key}]", "missing table" if value is None else f"expected a table, got {value!r}")
    return value


def _number(table: dict, key: str, file: Path, section: str, *, positive: bool = False,
            low: float = -math.inf, high: float = math.inf) -> float:
    if key not in table:
        raise DatasetError(file, f"[{section}] {key}", "missing; expected a number")
    raw = table[key]
    numeric = isinstance(raw, int | float) and not isinstance(raw, bool)
    value = float(raw) if numeric and abs(raw) < 1e308 else math.nan  # a huge TOML integer: no float
    if not math.isfinite(value):
        raise DatasetError(file, f"[{section}] {key}", f"expected a finite number, got {raw!r}")
    if positive and value <= 0:
        raise DatasetError(file, f"[{section}] {key}", f"expected a positive number, got {value!r}")
    if not low <= value <= high:
        raise DatasetError(file, f"[{section}] {key}", f"expected a number in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def parse_params(doc: dict, file: Path | str = "<params>") -> ParameterSet:
    """A :class:`ParameterSet` from a parsed params.toml document."""
    file = Path(file)
    mat = _table(doc, "material", file)
    material = ZenerParams.from_paper_units(
        *(_number(mat, k, file, "material", positive=k in ("p1_N_per_mm", "p2_N_per_mm", "p3_Ns_per_mm"),
                  low=0.0 if k in ("p4_per_mm", "p5_s_per_mm") else -math.inf)
          for k in _MATERIAL_KEYS)
    )
    rails = _table(doc, "friction", file, {})
    if not rails or not all(isinstance(t, dict) for t in rails.values()):
        raise DatasetError(file, "[friction.<rail>]", "expected at least one rail table, [friction.A] and so on")
    friction = {
        str(name): FrictionParams(*(_number(t, k, file, f"friction.{name}", low=0.0 if k == "mu0" else -math.inf,
                                            high=MAX_MU if k == "mu0" else math.inf) for k in _FRICTION_KEYS))
        for name, t in rails.items()
    }
    drv = _table(doc, "drive", file, {})
    drive = DriveParams(
        _number(drv, "k_D_N_per_m", file, "drive", positive=True) if "k_D_N_per_m" in drv else 2.0e6,
        _number(drv, "c_D_Ns_per_m", file, "drive", positive=True) if "c_D_Ns_per_m" in drv else 400.0,
    )
    return ParameterSet(material, friction, drive)


def load_params(path: str | Path | None = None) -> ParameterSet:
    """Read a params.toml (DATA.md); ``None`` gives the built-in defaults."""
    if path is None:
        path = Path(__file__).parent / "data" / "default_params.toml"
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(path, None, "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(path, None, f"not valid TOML: {exc}") from None
    except OSError as exc:
        raise DatasetError(path, None, f"cannot be read ({exc.strerror or exc})") from None
    return parse_params(doc, path)


def params_to_toml(pset: ParameterSet) -> str:
    """params.toml text of a parameter set (paper units for the material)."""
    lines = ["[material]"]
    for k, v in pset.material.to_paper_units().items():
        lines.append(f"{k} = {float(v)!r}")
    for rail, fr in pset.friction.items():
        lines += ["", f"[friction.{rail}]"]
        lines += [f"{k} = {float(getattr(fr, k))!r}" for k in _FRICTION_KEYS]
    lines += ["", "[drive]", f"k_D_N_per_m = {float(pset.drive.k_D_N_per_m)!r}",
              f"c_D_Ns_per_m = {float(pset.drive.c_D_Ns_per_m)!r}", ""]
    return "\n".join(lines)

"""Parameter identification for jaxchain; `fit_hysteresis`: p1–p5 of the material law from tensile tests."""

from .hysteresis import HysteresisFit as HysteresisFit
from .hysteresis import fit_hysteresis as fit_hysteresis
from .hysteresis_data import load_hysteresis as load_hysteresis
from .tensile import virtual_tensile_test as virtual_tensile_test

__all__ = ["HysteresisFit", "fit_hysteresis", "load_hysteresis", "virtual_tensile_test"]

"""Parameter identification for jaxchain: p1–p5 from tensile tests (`fit_hysteresis`), friction from run spectra (`fit_friction`)."""

from .friction import FrictionFit as FrictionFit
from .friction import fit_friction as fit_friction
from .hysteresis import HysteresisFit as HysteresisFit
from .hysteresis import fit_hysteresis as fit_hysteresis
from .hysteresis_data import load_hysteresis as load_hysteresis
from .tensile import virtual_tensile_test as virtual_tensile_test

__all__ = ["FrictionFit", "HysteresisFit", "fit_friction", "fit_hysteresis", "load_hysteresis", "virtual_tensile_test"]

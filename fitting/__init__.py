"""Parameter identification for jaxchain: p1–p5 from tensile tests (`fit_hysteresis`), friction from run
spectra (`fit_friction`), and loop closing — what the model lacks (`close_loop`, `diagnose_material`)."""

from .close_loop import CloseLoopConfig as CloseLoopConfig
from .close_loop import close_loop as close_loop
from .friction import FrictionFit as FrictionFit
from .friction import fit_friction as fit_friction
from .hysteresis import HysteresisFit as HysteresisFit
from .hysteresis import fit_hysteresis as fit_hysteresis
from .hysteresis_data import load_hysteresis as load_hysteresis
from .material import diagnose_material as diagnose_material
from .tensile import virtual_tensile_test as virtual_tensile_test

__all__ = ["CloseLoopConfig", "FrictionFit", "HysteresisFit", "close_loop", "diagnose_material", "fit_friction",
           "fit_hysteresis", "load_hysteresis", "virtual_tensile_test"]

"""jaxchain: a differentiable, vectorised simulator of plastic sliding-chain conveyors in JAX.

One entry point per job:

- :func:`simulate` — one run (or a batch of variants) from rest, as a DataFrame;
- :func:`load_dataset`, :func:`load_rig`, :func:`load_params` — measured data and parameters;
- :func:`natural_frequencies` — the linearised chain about its steady sliding state.
"""

__version__ = "0.1.0"

from .drive import meshing_frequency as meshing_frequency
from .drive import pitch_radius as pitch_radius
from .drive import polygon_fluctuation as polygon_fluctuation
from .drive import polygon_speed as polygon_speed
from .errors import DatasetError as DatasetError
from .errors import InputError as InputError
from .errors import SimulationDiverged as SimulationDiverged
from .errors import UnstableTimeStepError as UnstableTimeStepError
from .linear import natural_frequencies as natural_frequencies
from .linear import steady_state as steady_state
from .model import ChainModel as ChainModel
from .model import build_model as build_model
from .params import DriveParams as DriveParams
from .params import FrictionParams as FrictionParams
from .params import ModelParams as ModelParams
from .params import ParameterSet as ParameterSet
from .params import RunConditions as RunConditions
from .params import ZenerParams as ZenerParams
from .params import load_params as load_params
from .rig import Dataset as Dataset
from .rig import Rig as Rig
from .rig import Run as Run
from .rig import load_dataset as load_dataset
from .rig import load_rig as load_rig
from .simulate import SimulationResult as SimulationResult
from .simulate import run_model as run_model
from .simulate import simulate as simulate

__all__ = [
    "ChainModel", "Dataset", "DatasetError", "DriveParams", "FrictionParams", "InputError", "ModelParams",
    "ParameterSet", "Rig", "Run", "RunConditions", "SimulationDiverged", "SimulationResult",
    "UnstableTimeStepError", "ZenerParams", "build_model", "load_dataset", "load_params", "load_rig",
    "meshing_frequency", "natural_frequencies", "pitch_radius", "polygon_fluctuation", "polygon_speed",
    "run_model", "simulate", "steady_state",
]

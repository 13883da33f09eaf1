"""Reference implementations of the chain stepper, for checks and benchmarks.

- :mod:`jaxchain.reference.numpy_stepper` — vectorised NumPy, state (segments,
  variants), written from MODEL.md without JAX: the independent check of the
  JAX stepper on small cases.
- :mod:`jaxchain.reference.numba_stepper` — a compiled Numba kernel of the same
  step (variants innermost, both cores), the yardstick of ``jaxchain bench``;
  needs the optional ``numba`` (``pip install jaxchain[bench]``).

The NumPy reference imports neither JAX nor Numba (the ``jaxchain`` package around
it does import JAX); it reads models and parameters only by their attributes.
Importing this package does not import Numba.
"""

from .numpy_stepper import NumpyStepper as NumpyStepper
from .numpy_stepper import RefState as RefState
from .numpy_stepper import reference_model as reference_model
from .numpy_stepper import reference_params as reference_params

__all__ = ["NumpyStepper", "RefState", "reference_model", "reference_params"]

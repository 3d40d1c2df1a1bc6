"""sysid: the planar PCC arm model, its simulator, identification, validation and controllers.

This is the base layer: it imports nothing from :mod:`sensing` or :mod:`cli` and works on plain
numpy arrays.
"""

from sysid.simulate.contact import PointForcePulse, Wall
from sysid.errors import (
    DataError,
    FileFormatError,
    NotIdentifiableError,
    OutputExistsError,
    ParameterError,
    ShapeError,
    SoftarmError,
)
from sysid.identify.experiment import Experiment
from sysid.model.planar import PlanarPCC
from sysid.model.params import Actuation, ArmParams, arm_001, arm_002

__version__ = "0.1.0"

__all__ = [
    "Actuation",
    "ArmParams",
    "DataError",
    "Experiment",
    "FileFormatError",
    "NotIdentifiableError",
    "OutputExistsError",
    "ParameterError",
    "PlanarPCC",
    "PointForcePulse",
    "ShapeError",
    "SimResult",
    "SoftarmError",
    "Wall",
    "arm_001",
    "arm_002",
    "random_steps",
    "simulate_batch",
    "step_commands",
    "__version__",
]

# The simulator compiles with numba: load it on first use so that ``import sysid`` stays light.
# (``simulate`` itself is not exported here: it would shadow the module ``sysid.simulate.integrator``.)
_SIMULATE_NAMES = ("SimResult", "random_steps", "simulate_batch", "step_commands")


def __getattr__(name: str) -> object:
    if name in _SIMULATE_NAMES:
        import importlib

        return getattr(importlib.import_module("sysid.simulate.integrator"), name)
    raise AttributeError(f"module 'sysid' has no attribute {name!r}")

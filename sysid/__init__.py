"""sysid: the planar PCC arm model, its simulator, identification, validation and controllers.

This is the base layer: it imports nothing from :mod:`sensing` or :mod:`cli` and works on plain
numpy arrays.
"""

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
from sysid.lazy import lazy_attributes
from sysid.model.params import Actuation, ArmParams, arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.simulate.contact import PointForcePulse, Wall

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
__getattr__, __dir__ = lazy_attributes(__name__, {
    name: "sysid.simulate.integrator" for name in ("SimResult", "random_steps", "simulate_batch", "step_commands")})

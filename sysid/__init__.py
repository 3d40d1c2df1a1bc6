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
from sysid.experiment import Experiment
from sysid.model import PlanarPCC
from sysid.params import Actuation, ArmParams, arm_001, arm_002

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
    "ShapeError",
    "SoftarmError",
    "arm_001",
    "arm_002",
    "__version__",
]

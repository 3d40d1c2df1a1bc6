"""The arm model: parameters (:class:`ArmParams`), PCC kinematics and the planar dynamics.

``params`` holds the frozen, validated parameter types and their TOML form; ``kinematics``
the exact-through-zero PCC maps (frames, Jacobians); ``planar`` the planar PCC model
(inertia, Coriolis, gravity, actuation, forward dynamics).
"""

from sysid.model.kinematics import (
    SERIES_THRESHOLD,
    backbone_curve,
    backbone_jacobian,
    backbone_point,
    chord_midpoint_jacobians,
    chord_midpoints,
    frames,
    segment_transform,
    sinc_terms,
)
from sysid.model.params import (
    PARAMS_FORMAT_VERSION,
    Actuation,
    ArmParams,
    arm_001,
    arm_002,
    tendon_arm_002_stiffness,
)
from sysid.model.planar import (
    PlanarPCC,
)

__all__ = [
    "Actuation",
    "ArmParams",
    "PARAMS_FORMAT_VERSION",
    "PlanarPCC",
    "SERIES_THRESHOLD",
    "arm_001",
    "arm_002",
    "backbone_curve",
    "backbone_jacobian",
    "backbone_point",
    "chord_midpoint_jacobians",
    "chord_midpoints",
    "frames",
    "segment_transform",
    "sinc_terms",
    "tendon_arm_002_stiffness",
]

"""The arm model: parameters (:class:`ArmParams`), PCC kinematics and the planar dynamics.

``params`` holds the frozen, validated parameter types and their TOML form; ``kinematics``
the exact-through-zero PCC maps (frames, Jacobians); ``planar`` the planar PCC model
(inertia, Coriolis, gravity, actuation, forward dynamics); ``spatial_params``,
``spatial_kinematics`` and ``spatial`` the same for spatial arms in 000's ``(dx, dy, dL)``.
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
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_kinematics import (
    SPATIAL_SERIES_THRESHOLD,
    spatial_backbone_curve,
    spatial_frames,
    spatial_point,
    spatial_point_hessian,
    spatial_point_jacobian,
    spatial_segment_transform,
)
from sysid.model.spatial_params import (
    SpatialActuation,
    SpatialArmParams,
    sopra_like,
)

__all__ = [
    "Actuation",
    "ArmParams",
    "PARAMS_FORMAT_VERSION",
    "PlanarPCC",
    "SERIES_THRESHOLD",
    "SPATIAL_SERIES_THRESHOLD",
    "SpatialActuation",
    "SpatialArmParams",
    "SpatialPCC",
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
    "sopra_like",
    "spatial_backbone_curve",
    "spatial_frames",
    "spatial_point",
    "spatial_point_hessian",
    "spatial_point_jacobian",
    "spatial_segment_transform",
    "tendon_arm_002_stiffness",
]

"""Controllers parametrised by an identified arm, and a closed-loop check on the simulator.

``controllers`` holds 001's curvature controller and Cartesian impedance laws (eqs. 12,
14, 16); ``closed_loop`` runs them against a simulated plant.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "ClosedLoopResult": "sysid.control.closed_loop",
    "ForceContactSensor": "sysid.control.closed_loop",
    "SurfaceRun": "sysid.control.closed_loop",
    "TrackingRun": "sysid.control.closed_loop",
    "curvature_tracking": "sysid.control.closed_loop",
    "simulate_closed_loop": "sysid.control.closed_loop",
    "surface_following": "sysid.control.closed_loop",
    "tracking_l2": "sysid.control.closed_loop",
    "L2_001": "sysid.control.closed_loop",
    "InputFilter": "sysid.control.controllers",
    "CurvatureController": "sysid.control.controllers",
    "CartesianImpedanceController": "sysid.control.controllers",
    "reference_001": "sysid.control.controllers",
    "SurfaceTask": "sysid.control.controllers",
    "world_001_to_base": "sysid.control.controllers",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)

"""The simulator: a compiled stiff integrator for PCC arms, with contacts and known loads.

``integrator`` runs single and batch simulations (:func:`simulate`, :func:`simulate_batch`)
and makes command signals; ``kernels`` holds the numba-compiled right-hand sides and the
Rodas4 stepper; ``contact`` the wall and force-pulse models; ``rod`` a discretised elastic rod
(a plant outside the PCC model's assumptions, for mismatch benchmarks); ``spatial``,
``spatial_rosw`` (Rosenbrock-W, the default) and ``spatial_kernels`` (Rodas4) the simulator of
spatial (3D) arms in ``(dx, dy, dL)``.  Names load on first use, so
that importing the package does not compile anything.
"""

from __future__ import annotations

from sysid.lazy import lazy_attributes

_WHERE = {
    "ExternalModel": "sysid.simulate.contact",
    "ForceCallable": "sysid.simulate.contact",
    "PackedExternal": "sysid.simulate.contact",
    "PointForcePulse": "sysid.simulate.contact",
    "Wall": "sysid.simulate.contact",
    "pack_external": "sysid.simulate.contact",
    "RodArm": "sysid.simulate.rod",
    "RodResult": "sysid.simulate.rod",
    "simulate_rod": "sysid.simulate.rod",
    "SimResult": "sysid.simulate.integrator",
    "pack_model": "sysid.simulate.integrator",
    "random_steps": "sysid.simulate.integrator",
    "simulate": "sysid.simulate.integrator",
    "simulate_batch": "sysid.simulate.integrator",
    "step_commands": "sysid.simulate.integrator",
    "KnownLoad": "sysid.simulate.spatial",
    "SpatialSimResult": "sysid.simulate.spatial",
    "pack_spatial": "sysid.simulate.spatial",
    "simulate_spatial": "sysid.simulate.spatial",
    "spatial_accelerations": "sysid.simulate.spatial",
}
"""Public name -> the module that defines it (imported on first use)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)

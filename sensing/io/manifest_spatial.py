"""The manifest keys of a spatial (3D) arm: ``[arm] model = "spatial"``, its chambers and gravity.

A manifest describes a planar arm unless ``[arm] model = "spatial"``; then ``q`` is 000's
``(dx, dy, dL)`` per segment and the arm is a pneumatic trunk whose chambers are described by

=========================  =====================================================================
key                        meaning
=========================  =====================================================================
``model``                  ``"planar"`` (default) or ``"spatial"``
``chambers_per_segment``   chambers in every segment (>= 3); command ``j`` drives chamber
                           ``j % k`` of segment ``j // k + 1`` (``k`` chambers per segment)
``chamber_angles_deg``     the angles of a segment's chambers about the backbone [deg], 0 on
                           the segment's local +y side, 90 on +z (one per chamber), or
``chamber_first_angle_deg`` the first chamber's angle [deg]; the others equally spaced (default 0)
``chamber_radius_m``       distance of the chambers' centroids from the backbone [m]: one value
                           or one per segment; it is also 000's ``d`` of the parametrisation
``chamber_area_m2``        a chamber's cross-section [m^2]: one value or one per segment
``gravity_m_s2``           gravity in the mocap world's axes as recorded [m/s^2], e.g.
                           ``[0.0, 0.0, -9.81]`` for a z-up world; ``[0.0, 0.0, 0.0]``: none
=========================  =====================================================================

Segment lengths are ``lengths_m`` as for a planar arm; masses come from ``softarm fit --mass-kg``
(or ``--arm PARAMS.toml``), as for a planar arm.  The gravity vector is turned by the ``[units]
up_axis`` rotation like the positions, and into the arm's base frame with the measured base
orientation (``[frame.0]``) when the records are loaded.

This module parses and checks the keys; :mod:`sensing.io.manifest_roles` holds them in
:class:`~sensing.io.manifest_roles.ArmGeometry`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from sysid.errors import ParameterError

__all__ = ["ARM_MODELS", "SPATIAL_ARM_KEYS", "parse_spatial_arm", "check_spatial_arm", "spatial_arm_dict"]

ARM_MODELS = ("planar", "spatial")
"""Values of ``[arm] model``."""

SPATIAL_ARM_KEYS = frozenset({"model", "chambers_per_segment", "chamber_angles_deg", "chamber_first_angle_deg",
                              "chamber_radius_m", "chamber_area_m2", "gravity_m_s2"})
"""The ``[arm]`` keys this module adds (``model`` and the spatial ones)."""

_ONLY_SPATIAL = ("chambers_per_segment", "chamber_angles_deg", "chamber_first_angle_deg", "chamber_radius_m",
                 "chamber_area_m2", "gravity_m_s2")
_EXAMPLE = {
    "chambers_per_segment": "write chambers_per_segment = 3",
    "chamber_radius_m": "write chamber_radius_m = 0.012 (the chambers' distance from the backbone in metres)",
    "chamber_area_m2": "write chamber_area_m2 = 5e-5 (a chamber's cross-section in m^2)",
    "gravity_m_s2": "write gravity_m_s2 = [0.0, 0.0, -9.81] (gravity in the mocap world, m/s^2; "
                    "[0.0, 0.0, 0.0] for none)",
}


def _err(key: str, what: str, fix: str) -> ParameterError:
    return ParameterError(f"manifest [arm] {key}: {what}; {fix}")


def _number(v: Any, key: str, fix: str, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _err(key, f"expected a finite number, got {v!r}", fix)
    if positive and float(v) <= 0:
        raise _err(key, f"must be > 0, got {v!r}", fix)
    return float(v)


def _numbers(v: Any, key: str, fix: str, *, positive: bool = False) -> tuple[float, ...]:
    """One number or a list of them."""
    items = v if isinstance(v, list) else [v]
    if not items:
        raise _err(key, "empty list", fix)
    return tuple(_number(x, key, fix, positive=positive) for x in items)


def parse_spatial_arm(a: Mapping[str, Any]) -> dict[str, Any]:
    """The spatial fields of :class:`~sensing.io.manifest_roles.ArmGeometry` from a parsed ``[arm]`` table.

    Parameters
    ----------
    a
        The ``[arm]`` table (other keys are ignored here).

    Returns
    -------
    dict
        ``model``, ``chambers_per_segment``, ``chamber_angles_deg``, ``chamber_first_angle_deg``,
        ``chamber_radius_m``, ``chamber_area_m2`` and ``gravity_m_s2``, as the dataclass holds them.

    Raises
    ------
    ParameterError
        A value of the wrong type (the message names the key and the fix).
    """
    out: dict[str, Any] = {}
    model = a.get("model")
    if model is not None and model not in ARM_MODELS:
        raise _err("model", f"{model!r} is not a model", 'write model = "planar" (default) or model = "spatial"')
    out["model"] = model
    k = a.get("chambers_per_segment")
    if k is not None and (isinstance(k, bool) or not isinstance(k, int)):
        raise _err("chambers_per_segment", f"expected a whole number, got {k!r}", _EXAMPLE["chambers_per_segment"])
    out["chambers_per_segment"] = k
    ang = a.get("chamber_angles_deg")
    if ang is not None and not isinstance(ang, list):
        raise _err("chamber_angles_deg", f"expected a list of angles in degrees, got {ang!r}",
                   "write chamber_angles_deg = [0.0, 120.0, 240.0]")
    out["chamber_angles_deg"] = () if ang is None else _numbers(
        ang, "chamber_angles_deg", "write chamber_angles_deg = [0.0, 120.0, 240.0]")
    first = a.get("chamber_first_angle_deg")
    out["chamber_first_angle_deg"] = None if first is None else _number(
        first, "chamber_first_angle_deg", "write chamber_first_angle_deg = 0.0")
    for key in ("chamber_radius_m", "chamber_area_m2"):
        v = a.get(key)
        out[key] = () if v is None else _numbers(v, key, _EXAMPLE[key], positive=True)
    g = a.get("gravity_m_s2")
    if g is not None and (not isinstance(g, list) or len(g) != 3):
        raise _err("gravity_m_s2", f"expected 3 numbers [m/s^2], got {g!r}", _EXAMPLE["gravity_m_s2"])
    out["gravity_m_s2"] = None if g is None else tuple(_number(x, "gravity_m_s2", _EXAMPLE["gravity_m_s2"]) for x in g)
    return out


def check_spatial_arm(arm: Any, n_segments: int | None) -> None:
    """Check the spatial keys of an :class:`~sensing.io.manifest_roles.ArmGeometry` together.

    Parameters
    ----------
    arm
        The geometry (``model``, ``chambers_per_segment``, ... attributes).
    n_segments
        The number of segments when known (``n_segments`` or the number of ``lengths_m``).

    Raises
    ------
    ParameterError
        A spatial key on a planar arm, a missing or inconsistent key of a spatial one.
    """
    model = arm.model
    if model is not None and model not in ARM_MODELS:
        raise _err("model", f"{model!r} is not a model", 'write model = "planar" (default) or model = "spatial"')
    given = [k for k in _ONLY_SPATIAL if getattr(arm, k) not in (None, ())]
    if model != "spatial":
        if given:
            raise _err(given[0], "is a key of spatial arms only",
                       'add model = "spatial" to [arm] (or remove the key for a planar arm)')
        return
    for key in ("chambers_per_segment", "chamber_radius_m", "chamber_area_m2", "gravity_m_s2"):
        if getattr(arm, key) in (None, ()):
            raise _err(key, 'missing for model = "spatial"', _EXAMPLE[key])
    k = arm.chambers_per_segment
    if isinstance(k, bool) or not isinstance(k, int) or k < 3:
        raise _err("chambers_per_segment", f"expected a whole number >= 3, got {k!r}",
                   "a trunk bends in every direction with 3 or more chambers per segment")
    if arm.chamber_angles_deg and arm.chamber_first_angle_deg is not None:
        raise _err("chamber_angles_deg", "given together with chamber_first_angle_deg",
                   "give the list of angles or the first angle (the others equally spaced), not both")
    if arm.chamber_angles_deg and len(arm.chamber_angles_deg) != k:
        raise _err("chamber_angles_deg", f"{len(arm.chamber_angles_deg)} angles for chambers_per_segment = {k}",
                   "give one angle in degrees per chamber of a segment")
    for key in ("chamber_radius_m", "chamber_area_m2"):
        v = getattr(arm, key)
        if any(not (math.isfinite(x) and x > 0) for x in v):
            raise _err(key, "values must be finite and > 0", _EXAMPLE[key])
        if len(v) > 1 and n_segments is not None and len(v) != n_segments:
            raise _err(key, f"{len(v)} values for {n_segments} segments", "give one value for all segments or one "
                       "per segment")
    g = arm.gravity_m_s2
    if len(g) != 3 or not all(math.isfinite(x) for x in g):
        raise _err("gravity_m_s2", f"expected 3 finite numbers, got {g!r}", _EXAMPLE["gravity_m_s2"])


def spatial_arm_dict(arm: Any) -> dict[str, Any]:
    """The ``[arm]`` keys of :func:`parse_spatial_arm` that are set, for the TOML writer (reads back equal)."""
    out: dict[str, Any] = {}
    if arm.model is not None:
        out["model"] = arm.model
    if arm.chambers_per_segment is not None:
        out["chambers_per_segment"] = arm.chambers_per_segment
    if arm.chamber_angles_deg:
        out["chamber_angles_deg"] = list(arm.chamber_angles_deg)
    if arm.chamber_first_angle_deg is not None:
        out["chamber_first_angle_deg"] = arm.chamber_first_angle_deg
    for key in ("chamber_radius_m", "chamber_area_m2"):
        v = list(getattr(arm, key))
        if v:
            out[key] = v[0] if len(v) == 1 else v
    if arm.gravity_m_s2 is not None:
        out["gravity_m_s2"] = list(arm.gravity_m_s2)
    return out

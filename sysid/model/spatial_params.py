"""Physical parameters of a spatial PCC soft arm in the parametrisation of 000.

:class:`SpatialArmParams` is the spatial counterpart of :class:`~sysid.model.params.ArmParams` and
shares its conventions: immutable, validated on construction, SI units, 0-based segment indices in
Python and 1-based segment numbers in the actuation (as 002 numbers its disks), and a versioned TOML
form whose keys carry their units.  :meth:`SpatialArmParams.from_planar` wraps a planar
:class:`~sysid.model.params.ArmParams` (the planar path itself is untouched).

Conventions
-----------
* ``q = (dx_1, dy_1, dL_1, ...)`` [m] (see :mod:`sysid.model.spatial_kinematics`); segment ``i`` has
  rest length ``lengths[i]`` [m] and chamber distance ``chamber_distance[i]`` [m] (``d`` of 000;
  the bending angle is ``theta = |(dx, dy)| / d``).
* Elasticity and damping (000): ``U_el = sum_i k_b,i theta_i^2 / 2 + k_e,i dL_i^2 / 2`` with the
  bending stiffness ``k_b`` [N m/rad] (001's ``k``, per bending angle) and the elongation stiffness
  ``k_e`` [N/m]; in ``q`` this is ``K_i = diag(k_b/d^2, k_b/d^2, k_e)`` [N/m], and likewise
  ``D_i = diag(beta_b/d^2, beta_b/d^2, beta_e)`` [N s/m] from ``beta_b`` [N m s/rad] and
  ``beta_e`` [N s/m] (000, "full rank and linear impedance").
* Mass: ``masses[i]`` [kg] per segment, placed by ``mass_model``: ``"chord_midpoint"`` (the
  :class:`~sysid.model.params.ArmParams` convention, 001 Table I: the mean of the segment's two end
  points), ``"end"`` (a point mass at the segment's end, as in 000's inertia limit) or
  ``"distributed"`` (spread uniformly along the arc, ``quadrature_points`` Gauss-Legendre points).
* Gravity: ``None`` or a 3-vector [m/s^2] in base-frame coordinates (the straight arm points along
  +x; an arm hanging down has ``gravity = (9.81, 0, 0)``).

Actuation (:class:`SpatialActuation`), effort ``e_j = gain_j * u_j`` filtered by
``1/(gamma_j s + 1)^2`` (and delayed by ``dead_time_j``), as in the planar :class:`Actuation`:

* ``"chamber"``: effort = pressure [Pa] of a chamber in segment ``segment[j]`` at angle
  ``angle_rad[j]`` (0 on the local +y side, pi/2 on +z), centroid at ``radius_m[j]`` from the
  backbone, cross-section ``area_m2[j]``.
* ``"tendon"``: effort = tension [N] of a tendon at angle ``angle_rad[j]`` and radius ``radius_m[j]``
  routed through the disks at the ends of segments ``1..segment[j]`` and anchored at the last
  (002 §2.3, generalised to 3D); a negative effort leaves it slack.
* ``"segment_torque"``: effort = bending moment [N m] on segment ``segment[j]`` that bends it
  towards angle ``angle_rad[j]`` (001's ``tau`` when the angle is 0).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sysid.checks import as_vector, check_finite, check_positive
from sysid.errors import FileFormatError, ParameterError
from sysid.model.params import ArmParams, TomlDocument

__all__ = ["SPATIAL_PARAMS_FORMAT_VERSION", "MASS_MODELS", "SpatialActuation", "SpatialArmParams", "sopra_like"]

SPATIAL_PARAMS_FORMAT_VERSION = 1
MASS_MODELS = ("chord_midpoint", "end", "distributed")
"""Where a segment's mass sits (see the module notes)."""

SpatialKind = Literal["chamber", "tendon", "segment_torque"]
_KINDS = ("chamber", "tendon", "segment_torque")
_GAIN_KEYS = {"chamber": "gain_Pa_per_unit", "tendon": "gain_N_per_unit", "segment_torque": "gain_Nm_per_unit"}


def _vec(name: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = as_vector(name, value, n)
    except (TypeError, ValueError) as err:
        if isinstance(err, ParameterError):
            raise
        raise ParameterError(f"{name}: expected one number or {n} numbers, got {value!r}") from err
    check_finite(name, arr)
    arr.setflags(write=False)
    return arr


def _equal(a: Any, b: Any) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(np.asarray(x), np.asarray(y)):
                return False
        elif x != y:
            return False
    return True


@dataclass(frozen=True, eq=False)
class SpatialActuation:
    """Chambers, tendons or bending moments of a spatial arm (see the module notes).

    Parameters
    ----------
    kind
        ``"chamber"``, ``"tendon"`` or ``"segment_torque"``.
    segment
        ``(m,)`` 1-based segment numbers: where a chamber or moment acts, where a tendon ends.
    angle_rad
        ``(m,)`` angle about the backbone [rad], 0 on the local +y side.
    gain
        ``(m,)`` [Pa, N or N m per command unit].
    gamma
        ``(m,)`` time constant of the double pole [s]; 0 means no filter.
    dead_time
        ``(m,)`` pure delay [s], default 0.
    radius_m
        ``(m,)`` distance of the chamber centroid or tendon from the backbone [m] (chambers, tendons).
    area_m2
        ``(m,)`` chamber cross-section [m^2] (chambers only).
    command_unit
        Name of the native command unit.
    """

    kind: SpatialKind
    segment: tuple[int, ...]
    angle_rad: np.ndarray
    gain: np.ndarray
    gamma: np.ndarray
    dead_time: np.ndarray | None = None
    radius_m: np.ndarray | None = None
    area_m2: np.ndarray | None = None
    command_unit: str = "unit"

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ParameterError(f"actuation.kind: expected one of {', '.join(_KINDS)}, got {self.kind!r}")
        raw = np.atleast_1d(np.asarray(self.segment, dtype=object))
        if raw.ndim != 1 or raw.size == 0 or not all(
                isinstance(e, (int, np.integer, float, np.floating)) and not isinstance(e, bool)
                and float(e).is_integer() for e in raw):
            raise ParameterError(
                f"actuation.segment: expected whole 1-based segment numbers, one per actuator, got {self.segment!r}"
            )
        seg = tuple(int(e) for e in raw)
        if min(seg) < 1:
            raise ParameterError(f"actuation.segment: segment numbers start at 1, got {min(seg)}")
        object.__setattr__(self, "segment", seg)
        m = len(seg)
        object.__setattr__(self, "angle_rad", _vec("actuation.angle_rad", self.angle_rad, m))
        object.__setattr__(self, "gain", _vec("actuation.gain", self.gain, m))
        gamma = _vec("actuation.gamma", self.gamma, m)
        check_positive("actuation.gamma", gamma, strict=False, unit="s")
        object.__setattr__(self, "gamma", gamma)
        dead = _vec("actuation.dead_time", 0.0 if self.dead_time is None else self.dead_time, m)
        check_positive("actuation.dead_time", dead, strict=False, unit="s")
        object.__setattr__(self, "dead_time", dead)
        if self.kind in ("chamber", "tendon"):
            if self.radius_m is None:
                raise ParameterError(f"actuation: kind {self.kind!r} needs radius_m [m] for every actuator")
            r = _vec("actuation.radius_m", self.radius_m, m)
            check_positive("actuation.radius_m", r, unit="m")
            object.__setattr__(self, "radius_m", r)
        elif self.radius_m is not None:
            raise ParameterError("actuation: radius_m given for kind 'segment_torque'; drop it")
        if self.kind == "chamber":
            if self.area_m2 is None:
                raise ParameterError("actuation: kind 'chamber' needs area_m2 [m^2] for every chamber")
            area = _vec("actuation.area_m2", self.area_m2, m)
            check_positive("actuation.area_m2", area, unit="m^2")
            object.__setattr__(self, "area_m2", area)
        elif self.area_m2 is not None:
            raise ParameterError(f"actuation: area_m2 given for kind {self.kind!r}; it is for chambers only")
        if not isinstance(self.command_unit, str) or not self.command_unit:
            raise ParameterError("actuation.command_unit: expected a non-empty string such as 'bar'")

    @property
    def n_actuators(self) -> int:
        """Number of actuators (commands)."""
        return len(self.segment)

    @classmethod
    def chambers(cls, n_segments: int, per_segment: int, radius_m: float, area_m2: float, gain: float = 1.0,
                 gamma: float = 0.0, first_angle_rad: float = 0.0, command_unit: str = "Pa") -> SpatialActuation:
        """``per_segment`` (3 or 4) equally spaced chambers in every segment, segment by segment.

        Parameters
        ----------
        n_segments, per_segment
            Number of segments and chambers per segment.
        radius_m, area_m2
            Chamber centroid distance [m] and cross-section [m^2], shared.
        gain, gamma
            Shared gain [Pa per unit] and filter time constant [s].
        first_angle_rad
            Angle of the first chamber of each segment [rad].
        command_unit
            Command unit name.
        """
        if per_segment not in (3, 4):
            raise ParameterError(f"per_segment: expected 3 or 4 chambers per segment, got {per_segment!r}")
        ang = first_angle_rad + 2.0 * math.pi * np.arange(per_segment) / per_segment
        return cls(kind="chamber", segment=tuple(int(i) for i in np.repeat(np.arange(1, n_segments + 1), per_segment)),
                   angle_rad=np.tile(ang, n_segments), gain=gain, gamma=gamma, radius_m=radius_m,
                   area_m2=area_m2, command_unit=command_unit)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SpatialActuation):
            return NotImplemented
        return _equal(self, other)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class SpatialArmParams(TomlDocument):
    """Geometry, inertia, elasticity, damping and actuation of a spatial PCC arm (module notes).

    Parameters
    ----------
    n_segments
        Number of segments ``n >= 1`` (``q`` has ``3 n`` entries).
    lengths
        ``(n,)`` rest lengths ``L0`` [m]; a scalar is shared.
    chamber_distance
        ``(n,)`` ``d`` of 000 [m].
    masses
        ``(n,)`` segment masses [kg].
    bending_stiffness, elongation_stiffness
        ``(n,)`` [N m/rad] and [N/m].
    bending_damping, elongation_damping
        ``(n,)`` [N m s/rad] and [N s/m].
    actuation
        :class:`SpatialActuation`.
    gravity
        ``None`` or ``(g_x, g_y, g_z)`` [m/s^2] in the base frame.
    mass_model
        One of :data:`MASS_MODELS`.
    quadrature_points
        Gauss-Legendre points per segment for ``mass_model="distributed"``.
    name
        Free text naming the arm.
    """

    MISSING_FILE_HINT = "write one with SpatialArmParams.to_toml"

    n_segments: int
    lengths: np.ndarray
    chamber_distance: np.ndarray
    masses: np.ndarray
    bending_stiffness: np.ndarray
    elongation_stiffness: np.ndarray
    bending_damping: np.ndarray
    elongation_damping: np.ndarray
    actuation: SpatialActuation
    gravity: tuple[float, float, float] | None = None
    mass_model: str = "chord_midpoint"
    quadrature_points: int = 4
    name: str = ""

    def __post_init__(self) -> None:
        n = self.n_segments
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ParameterError(f"n_segments: expected an integer >= 1, got {n!r}")
        n = int(n)
        object.__setattr__(self, "n_segments", n)
        for fname, unit, strict in (
            ("lengths", "m", True), ("chamber_distance", "m", True), ("masses", "kg", False),
            ("bending_stiffness", "N m/rad", True), ("elongation_stiffness", "N/m", True),
            ("bending_damping", "N m s/rad", False), ("elongation_damping", "N s/m", False),
        ):
            arr = _vec(fname, getattr(self, fname), n)
            check_positive(fname, arr, strict=strict, unit=unit)
            object.__setattr__(self, fname, arr)
        if not isinstance(self.actuation, SpatialActuation):
            raise ParameterError(
                f"actuation: expected a SpatialActuation, got {type(self.actuation).__name__}"
            )
        if max(self.actuation.segment) > n:
            raise ParameterError(f"actuation.segment: segment numbers are 1..{n}, got {max(self.actuation.segment)}")
        if self.gravity is not None:
            try:
                g = np.asarray(self.gravity, dtype=np.float64)
            except (TypeError, ValueError):
                g = np.full(1, np.nan)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise ParameterError(
                    f"gravity: expected None or a finite 3-vector [m/s^2] in the base frame, got {self.gravity!r}"
                )
            object.__setattr__(self, "gravity", (float(g[0]), float(g[1]), float(g[2])))
        if self.mass_model not in MASS_MODELS:
            raise ParameterError(f"mass_model: expected one of {', '.join(MASS_MODELS)}, got {self.mass_model!r}")
        qp = self.quadrature_points
        if isinstance(qp, bool) or not isinstance(qp, (int, np.integer)) or not 1 <= int(qp) <= 16:
            raise ParameterError(f"quadrature_points: expected an integer in 1..16, got {qp!r}")
        object.__setattr__(self, "quadrature_points", int(qp))
        if not isinstance(self.name, str):
            raise ParameterError(f"name: expected a string, got {type(self.name).__name__}")

    # ------------------------------------------------------------------ derived
    @property
    def n_q(self) -> int:
        """Number of generalised coordinates, ``3 n``."""
        return 3 * self.n_segments

    @property
    def n_actuators(self) -> int:
        """Number of commands the arm takes."""
        return self.actuation.n_actuators

    @property
    def gravity_vector(self) -> np.ndarray:
        """``(3,)`` gravity [m/s^2]; zeros without gravity."""
        return np.zeros(3) if self.gravity is None else np.asarray(self.gravity, dtype=np.float64)

    def stiffness_diagonal(self) -> np.ndarray:
        """``(3n,)`` diagonal of ``K`` in ``q``: ``(k_b/d^2, k_b/d^2, k_e)`` per segment [N/m]."""
        kb = self.bending_stiffness / self.chamber_distance**2
        return np.stack([kb, kb, self.elongation_stiffness], axis=-1).reshape(-1)

    def damping_diagonal(self) -> np.ndarray:
        """``(3n,)`` diagonal of ``D`` in ``q``: ``(beta_b/d^2, beta_b/d^2, beta_e)`` [N s/m]."""
        db = self.bending_damping / self.chamber_distance**2
        return np.stack([db, db, self.elongation_damping], axis=-1).reshape(-1)

    def K(self) -> np.ndarray:
        """``(3n, 3n)`` diagonal stiffness matrix [N/m]."""
        return np.diag(self.stiffness_diagonal())

    def D(self) -> np.ndarray:
        """``(3n, 3n)`` diagonal damping matrix [N s/m]."""
        return np.diag(self.damping_diagonal())

    def replace(self, **changes: Any) -> SpatialArmParams:
        """Return a copy with some fields changed (validated again); ``actuation_<field>`` changes the actuation."""
        act = {k[len("actuation_"):]: changes.pop(k) for k in list(changes) if k.startswith("actuation_")}
        if act:
            changes["actuation"] = dataclasses.replace(changes.get("actuation", self.actuation), **act)
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SpatialArmParams):
            return NotImplemented
        return _equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ from the planar type
    @classmethod
    def from_planar(cls, params: ArmParams, chamber_distance: float | np.ndarray, elongation_stiffness: float | np.ndarray,
                    elongation_damping: float | np.ndarray = 0.0) -> SpatialArmParams:
        """The spatial arm whose ``dy = dL = 0`` motions are the planar arm ``params``.

        Lengths, masses (at the chord midpoint), bending stiffness and damping carry over; planar
        gravity ``(g_x, g_y)`` becomes ``(g_x, g_y, 0)``.  A ``segment_torque`` actuator becomes a
        bending moment at angle 0; a planar tendon pair ``j`` becomes two tendons, at angle 0 (the
        +y tendon, driven by ``max(u_j, 0)``) and pi (driven by ``max(-u_j, 0)``), in that order.

        Parameters
        ----------
        params
            The planar parameters.
        chamber_distance
            ``d`` [m] per segment.
        elongation_stiffness, elongation_damping
            ``k_e`` [N/m] and ``beta_e`` [N s/m] (planar arms have none).

        Returns
        -------
        SpatialArmParams
        """
        if not isinstance(params, ArmParams):
            raise ParameterError(f"params: expected an ArmParams, got {type(params).__name__}")
        a = params.actuation
        if a.kind == "segment_torque":
            act = SpatialActuation(kind="segment_torque", segment=tuple(range(1, params.n_segments + 1)),
                                   angle_rad=0.0, gain=a.gain, gamma=a.gamma, dead_time=a.dead_time,
                                   command_unit=a.command_unit)
        else:
            act = SpatialActuation(kind="tendon", segment=tuple(e for e in a.tendon_end_segment for _ in (0, 1)),
                                   angle_rad=np.tile([0.0, math.pi], a.n_actuators),
                                   gain=np.repeat(a.gain, 2), gamma=np.repeat(a.gamma, 2),
                                   dead_time=np.repeat(a.dead_time, 2), radius_m=np.repeat(a.tendon_offset, 2),
                                   command_unit=a.command_unit)
        g = None if params.gravity is None else (params.gravity[0], params.gravity[1], 0.0)
        return cls(n_segments=params.n_segments, lengths=params.lengths, chamber_distance=chamber_distance,
                   masses=params.masses, bending_stiffness=params.stiffness,
                   elongation_stiffness=elongation_stiffness, bending_damping=params.damping,
                   elongation_damping=elongation_damping, actuation=act, gravity=g,
                   mass_model="chord_midpoint", name=params.name)

    # ------------------------------------------------------------------ TOML
    def to_toml_dict(self) -> dict[str, Any]:
        """The versioned, unit-carrying mapping (section ``[arm]``, ``model = "spatial"``)."""
        act = self.actuation
        a: dict[str, Any] = {
            "kind": act.kind,
            "command_unit": act.command_unit,
            "segment": list(act.segment),
            "angle_rad": act.angle_rad.tolist(),
            _GAIN_KEYS[act.kind]: act.gain.tolist(),
            "gamma_s": act.gamma.tolist(),
            "dead_time_s": act.dead_time.tolist(),
        }
        if act.radius_m is not None:
            a["radius_m"] = act.radius_m.tolist()
        if act.area_m2 is not None:
            a["area_m2"] = act.area_m2.tolist()
        arm = {
            "model": "spatial",
            "name": self.name,
            "n_segments": self.n_segments,
            "lengths_m": self.lengths.tolist(),
            "chamber_distance_m": self.chamber_distance.tolist(),
            "masses_kg": self.masses.tolist(),
            "mass_model": self.mass_model,
            "quadrature_points": self.quadrature_points,
            "bending_stiffness_Nm_per_rad": self.bending_stiffness.tolist(),
            "elongation_stiffness_N_per_m": self.elongation_stiffness.tolist(),
            "bending_damping_Nms_per_rad": self.bending_damping.tolist(),
            "elongation_damping_Ns_per_m": self.elongation_damping.tolist(),
            "gravity_m_per_s2": [] if self.gravity is None else list(self.gravity),
            "actuation": a,
        }
        return {"format": "softarm.params", "format_version": SPATIAL_PARAMS_FORMAT_VERSION, "arm": arm}

    @classmethod
    def from_toml_dict(cls, doc: Mapping[str, Any], *, source: str = "params") -> SpatialArmParams:
        """Build from the mapping :meth:`to_toml_dict` writes."""
        version = doc.get("format_version")
        if version != SPATIAL_PARAMS_FORMAT_VERSION or isinstance(version, bool):
            raise FileFormatError(
                f"{source}: format_version {version!r} is not supported for spatial arms (this softarm "
                f"reads {SPATIAL_PARAMS_FORMAT_VERSION}); write format_version = {SPATIAL_PARAMS_FORMAT_VERSION}"
            )
        try:
            arm = doc["arm"]
            if arm.get("model") != "spatial":
                raise FileFormatError(
                    f"{source}: [arm] model is {arm.get('model')!r}; a spatial arm needs model = \"spatial\""
                )
            a = arm["actuation"]
            kind = a["kind"]
            if kind not in _GAIN_KEYS:
                raise FileFormatError(f"{source}: [arm.actuation] kind {kind!r} is not one of {', '.join(_KINDS)}")
            act = SpatialActuation(kind=kind, segment=tuple(a["segment"]), angle_rad=a["angle_rad"],
                                   gain=a[_GAIN_KEYS[kind]], gamma=a["gamma_s"], dead_time=a.get("dead_time_s", 0.0),
                                   radius_m=a.get("radius_m"), area_m2=a.get("area_m2"),
                                   command_unit=a.get("command_unit", "unit"))
            grav = arm.get("gravity_m_per_s2", [])
            return cls(n_segments=arm["n_segments"], lengths=arm["lengths_m"],
                       chamber_distance=arm["chamber_distance_m"], masses=arm["masses_kg"],
                       bending_stiffness=arm["bending_stiffness_Nm_per_rad"],
                       elongation_stiffness=arm["elongation_stiffness_N_per_m"],
                       bending_damping=arm["bending_damping_Nms_per_rad"],
                       elongation_damping=arm["elongation_damping_Ns_per_m"], actuation=act,
                       gravity=None if len(grav) == 0 else tuple(grav),
                       mass_model=arm.get("mass_model", "chord_midpoint"),
                       quadrature_points=arm.get("quadrature_points", 4), name=arm.get("name", ""))
        except KeyError as err:
            raise FileFormatError(f"{source}: missing key {err.args[0]!r} in the [arm] table") from err
        except (TypeError, AttributeError) as err:
            raise FileFormatError(
                f"{source}: [arm] and [arm.actuation] must be tables as written by softarm ({err})"
            ) from err



def sopra_like(n_segments: int = 2, gravity: float = 9.81) -> SpatialArmParams:
    """A SoPrA-like hanging pneumatic trunk: ``n`` segments with 3 chambers each.

    Round numbers of the right order for the ETH SoPrA arm (not identified values): 0.1 m segments,
    0.12 kg each, chambers at 12 mm with 50 mm^2 section, bending stiffness 0.3 N m/rad, elongation
    stiffness 600 N/m, hanging down (gravity along the base +x), commands in bar.
    """
    return SpatialArmParams(
        n_segments=n_segments, lengths=0.1, chamber_distance=0.012, masses=0.12,
        bending_stiffness=0.3, elongation_stiffness=600.0, bending_damping=0.01, elongation_damping=2.0,
        actuation=SpatialActuation.chambers(n_segments, 3, radius_m=0.012, area_m2=5e-5, gain=1e5, gamma=0.05,
                                            command_unit="bar"),
        gravity=(gravity, 0.0, 0.0), name=f"SoPrA-like {n_segments}-segment trunk",
    )


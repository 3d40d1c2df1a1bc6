"""Physical parameters of a planar piecewise-constant-curvature (PCC) soft arm.

:class:`ArmParams` is the one object that the model, the simulator, the observer and the
controllers take.  It is immutable, validated on construction, and has a versioned TOML form whose
keys carry their units (``stiffness_Nm_per_rad``).  The TOML round trip is exact: floats are
written with ``repr`` precision.

Conventions
-----------
* Segment ``i`` (0-based in Python) has length ``lengths[i]`` [m], a point mass ``masses[i]`` [kg]
  at the middle of its chord (001, Table I), stiffness ``stiffness[i]`` [N m/rad] and damping
  ``damping[i]`` [N m s/rad] acting on its degree of curvature ``q_i`` [rad].
* Gravity is ``None`` for an arm lying on a level plane (001) or a 2-vector [m/s^2] in the arm's
  plane, in base-frame coordinates (002: ``(0, -9.81)`` with the arm hanging along -y, say).
* The base frame: the straight arm leaves the base along +x and bends towards +y for q > 0
  (001 eq. 1); see :mod:`sysid.model.kinematics`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sysid.checks import as_vector, check_finite, check_positive
from sysid.errors import FileFormatError, ParameterError

__all__ = ["Actuation", "ArmParams", "PARAMS_FORMAT_VERSION", "arm_001", "arm_002", "tendon_arm_002_stiffness"]

PARAMS_FORMAT_VERSION = 1

ActuationKind = Literal["segment_torque", "tendon"]


def _frozen_array(name: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = as_vector(name, value, n)
    except (TypeError, ValueError) as err:
        if isinstance(err, ParameterError):
            raise
        raise ParameterError(f"{name}: expected one number or {n} numbers, got {value!r}") from err
    check_finite(name, arr)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Actuation:
    """How commands become generalised forces.

    Every actuator ``j`` turns its command ``u_j`` (native unit, e.g. encoder ticks, bar, N) into an
    effort ``e_j = gain_j * (u_j delayed by dead_time_j, filtered by 1/(gamma_j s + 1)^2)``.
    For ``kind="segment_torque"`` actuator ``j`` drives segment ``j`` with the torque ``e_j`` [N m]
    (so ``gain`` is 001's alpha, [N m per command unit]).  For ``kind="tendon"`` actuator ``j`` is a
    tendon pair at distance ``tendon_offset[j]`` [m] from the backbone ending at segment
    ``tendon_end_segment[j]`` (1-based, as 002 numbers its disks) and ``e_j`` is the tendon force
    [N] (positive pulls the tendon on the +y side of the backbone, bending towards +q).

    Parameters
    ----------
    kind
        ``"segment_torque"`` or ``"tendon"``.
    gain
        ``(n_actuators,)`` alpha [N m per unit] (torque) or [N per unit] (tendon).
    gamma
        ``(n_actuators,)`` time constant of the double pole [s]; 0 means no filter.
    dead_time
        ``(n_actuators,)`` pure delay [s], default 0.
    command_unit
        Name of the native command unit (kept for the record, e.g. ``"tick"``).
    tendon_offset
        ``(n_actuators,)`` [m], tendons only.
    tendon_end_segment
        ``(n_actuators,)`` 1-based segment numbers where each pair ends, tendons only.
    """

    kind: ActuationKind
    gain: np.ndarray
    gamma: np.ndarray
    dead_time: np.ndarray | None = None
    command_unit: str = "unit"
    tendon_offset: np.ndarray | None = None
    tendon_end_segment: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("segment_torque", "tendon"):
            raise ParameterError(
                f"actuation.kind: expected 'segment_torque' or 'tendon', got {self.kind!r}"
            )
        gain = np.atleast_1d(np.asarray(self.gain, dtype=np.float64))
        m = gain.shape[0]
        if gain.ndim != 1 or m == 0:
            raise ParameterError(f"actuation.gain: expected a non-empty vector, got shape {gain.shape}")
        object.__setattr__(self, "gain", _frozen_array("actuation.gain", gain, m))
        gamma = _frozen_array("actuation.gamma", self.gamma, m)
        check_positive("actuation.gamma", gamma, strict=False, unit="s")
        object.__setattr__(self, "gamma", gamma)
        dead = _frozen_array("actuation.dead_time", 0.0 if self.dead_time is None else self.dead_time, m)
        check_positive("actuation.dead_time", dead, strict=False, unit="s")
        object.__setattr__(self, "dead_time", dead)
        if not isinstance(self.command_unit, str) or not self.command_unit:
            raise ParameterError("actuation.command_unit: expected a non-empty string such as 'tick'")
        if self.kind == "tendon":
            if self.tendon_offset is None or self.tendon_end_segment is None:
                raise ParameterError(
                    "actuation: kind 'tendon' needs tendon_offset [m] and tendon_end_segment (1-based) "
                    "for every pair"
                )
            off = _frozen_array("actuation.tendon_offset", self.tendon_offset, m)
            check_positive("actuation.tendon_offset", off, unit="m")
            object.__setattr__(self, "tendon_offset", off)
            raw_ends = np.atleast_1d(np.asarray(self.tendon_end_segment, dtype=object))
            if not all(isinstance(e, (int, np.integer, float, np.floating)) and not isinstance(e, bool)
                       and float(e).is_integer() for e in raw_ends):
                raise ParameterError(
                    f"actuation.tendon_end_segment: expected whole 1-based segment numbers, got "
                    f"{list(raw_ends)!r}"
                )
            ends = tuple(int(e) for e in raw_ends)
            if len(ends) != m:
                raise ParameterError(
                    f"actuation.tendon_end_segment: expected {m} segment numbers, got {len(ends)}"
                )
            object.__setattr__(self, "tendon_end_segment", ends)
        else:
            if self.tendon_offset is not None or self.tendon_end_segment is not None:
                raise ParameterError(
                    "actuation: tendon_offset/tendon_end_segment given for kind 'segment_torque'; "
                    "set kind='tendon' or drop them"
                )

    @property
    def n_actuators(self) -> int:
        """Number of actuators (commands)."""
        return int(self.gain.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Actuation):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


class TomlDocument:
    """``to_toml`` / ``from_toml`` / ``load`` for a parameter type with ``to_toml_dict`` and
    ``from_toml_dict`` (floats written at ``repr`` precision, so the round trip is exact)."""

    #: how to make the file, named in the error for a missing one
    MISSING_FILE_HINT = "run 'softarm fit' to make one"

    def to_toml(self, extra: Mapping[str, Any] | None = None) -> str:
        """TOML text; ``extra`` adds top-level tables (provenance, metrics, intervals)."""
        doc = self.to_toml_dict()  # type: ignore[attr-defined]
        if extra:
            doc.update(extra)
        return dumps_toml(doc)

    @classmethod
    def from_toml(cls, text: str, *, source: str = "params") -> Any:
        """Parse TOML text written by :meth:`to_toml`."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise FileFormatError(f"{source}: not valid TOML ({err})") from err
        return cls.from_toml_dict(doc, source=source)  # type: ignore[attr-defined]

    @classmethod
    def load(cls, path: str | Path) -> Any:
        """Read a ``params.toml`` file written by :meth:`to_toml`."""
        path = Path(path)
        if not path.is_file():
            raise FileFormatError(f"{path}: no such params file; {cls.MISSING_FILE_HINT}")
        return cls.from_toml(path.read_text(encoding="utf-8"), source=str(path))


@dataclass(frozen=True, eq=False)
class ArmParams(TomlDocument):
    """Geometry, inertia, elasticity, damping and actuation of a planar PCC arm.

    Parameters
    ----------
    n_segments
        Number of constant-curvature segments ``n >= 1``.
    lengths
        ``(n,)`` segment lengths [m]; a scalar is shared.
    masses
        ``(n,)`` segment masses [kg], each lumped at the middle of the segment's chord; scalar shared.
    stiffness
        ``(n,)`` [N m/rad]; scalar shared.
    damping
        ``(n,)`` [N m s/rad]; scalar shared.
    actuation
        See :class:`Actuation`; for ``segment_torque`` it needs ``n`` actuators.
    gravity
        ``None`` (level plane) or ``(g_x, g_y)`` [m/s^2] in the base frame.
    name
        Free text naming the arm.

    Examples
    --------
    >>> p = arm_001()
    >>> p.n_segments, float(p.stiffness[0])
    (5, 0.56)
    """

    n_segments: int
    lengths: np.ndarray
    masses: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    actuation: Actuation
    gravity: tuple[float, float] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        n = self.n_segments
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ParameterError(f"n_segments: expected an integer >= 1, got {n!r}")
        n = int(n)
        object.__setattr__(self, "n_segments", n)
        for fname, unit, strict in (
            ("lengths", "m", True),
            ("masses", "kg", False),
            ("stiffness", "N m/rad", True),
            ("damping", "N m s/rad", False),
        ):
            arr = _frozen_array(fname, getattr(self, fname), n)
            check_positive(fname, arr, strict=strict, unit=unit)
            object.__setattr__(self, fname, arr)
        if not isinstance(self.actuation, Actuation):
            raise ParameterError(f"actuation: expected an Actuation, got {type(self.actuation).__name__}")
        act = self.actuation
        if act.kind == "segment_torque" and act.n_actuators != n:
            raise ParameterError(
                f"actuation.gain: kind 'segment_torque' needs one actuator per segment ({n}), "
                f"got {act.n_actuators}"
            )
        if act.kind == "tendon":
            for e in act.tendon_end_segment or ():
                if not 1 <= e <= n:
                    raise ParameterError(
                        f"actuation.tendon_end_segment: segment numbers are 1..{n}, got {e}"
                    )
        if self.gravity is not None:
            try:
                g = np.asarray(self.gravity, dtype=np.float64)
            except (TypeError, ValueError):
                g = np.full(1, np.nan)
            if g.shape != (2,) or not np.all(np.isfinite(g)):
                raise ParameterError(
                    f"gravity: expected None (level plane) or a finite 2-vector [m/s^2] in the arm's "
                    f"plane, got {self.gravity!r}"
                )
            object.__setattr__(self, "gravity", (float(g[0]), float(g[1])))
        if not isinstance(self.name, str):
            raise ParameterError(f"name: expected a string, got {type(self.name).__name__}")

    # ------------------------------------------------------------------ derived
    @property
    def n_actuators(self) -> int:
        """Number of commands the arm takes."""
        return self.actuation.n_actuators

    @property
    def gravity_vector(self) -> np.ndarray:
        """``(2,)`` gravity [m/s^2]; zeros for a level plane."""
        return np.zeros(2) if self.gravity is None else np.asarray(self.gravity, dtype=np.float64)

    def K(self) -> np.ndarray:
        """``(n, n)`` diagonal stiffness matrix [N m/rad]."""
        return np.diag(self.stiffness)

    def D(self) -> np.ndarray:
        """``(n, n)`` diagonal damping matrix [N m s/rad]."""
        return np.diag(self.damping)

    def replace(self, **changes: Any) -> ArmParams:
        """Return a copy with some fields changed (validated again).

        ``actuation_gain``, ``actuation_gamma`` and ``actuation_dead_time`` change the actuation.
        """
        act_changes = {k[len("actuation_"):]: changes.pop(k) for k in list(changes) if k.startswith("actuation_")}
        if act_changes:
            changes["actuation"] = dataclasses.replace(changes.get("actuation", self.actuation), **act_changes)
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ArmParams):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ TOML
    def to_toml_dict(self) -> dict[str, Any]:
        """The versioned, unit-carrying mapping written to ``params.toml`` (section ``[arm]``)."""
        act = self.actuation
        a: dict[str, Any] = {
            "kind": act.kind,
            "command_unit": act.command_unit,
            "gain_" + ("Nm" if act.kind == "segment_torque" else "N") + "_per_unit": act.gain.tolist(),
            "gamma_s": act.gamma.tolist(),
            "dead_time_s": act.dead_time.tolist(),
        }
        if act.kind == "tendon":
            a["tendon_offset_m"] = act.tendon_offset.tolist()
            a["tendon_end_segment"] = list(act.tendon_end_segment)
        arm: dict[str, Any] = {
            "name": self.name,
            "n_segments": self.n_segments,
            "lengths_m": self.lengths.tolist(),
            "masses_kg": self.masses.tolist(),
            "stiffness_Nm_per_rad": self.stiffness.tolist(),
            "damping_Nms_per_rad": self.damping.tolist(),
            "gravity_m_per_s2": [] if self.gravity is None else list(self.gravity),
            "actuation": a,
        }
        return {"format": "softarm.params", "format_version": PARAMS_FORMAT_VERSION, "arm": arm}

    @classmethod
    def from_toml_dict(cls, doc: Mapping[str, Any], *, source: str = "params") -> ArmParams:
        """Build from the mapping :meth:`to_toml_dict` writes (or a parsed ``params.toml``)."""
        version = doc.get("format_version")
        if version is None:
            raise FileFormatError(f"{source}: no format_version key; is this a softarm params.toml?")
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= PARAMS_FORMAT_VERSION:
            fix = ("upgrade softarm" if isinstance(version, int) and not isinstance(version, bool)
                   and version > PARAMS_FORMAT_VERSION else "write an integer version such as 1")
            raise FileFormatError(
                f"{source}: format_version {version!r} is not supported (this softarm reads "
                f"1..{PARAMS_FORMAT_VERSION}); {fix}"
            )
        try:
            arm = doc["arm"]
            a = arm["actuation"]
            kind = a["kind"]
            gain_key = "gain_Nm_per_unit" if kind == "segment_torque" else "gain_N_per_unit"
            grav = arm.get("gravity_m_per_s2", [])
            act = Actuation(
                kind=kind,
                gain=a[gain_key],
                gamma=a["gamma_s"],
                dead_time=a.get("dead_time_s", 0.0),
                command_unit=a.get("command_unit", "unit"),
                tendon_offset=a.get("tendon_offset_m"),
                tendon_end_segment=a.get("tendon_end_segment"),
            )
            return cls(
                n_segments=arm["n_segments"],
                lengths=arm["lengths_m"],
                masses=arm["masses_kg"],
                stiffness=arm["stiffness_Nm_per_rad"],
                damping=arm["damping_Nms_per_rad"],
                actuation=act,
                gravity=None if len(grav) == 0 else tuple(grav),
                name=arm.get("name", ""),
            )
        except KeyError as err:
            raise FileFormatError(f"{source}: missing key {err.args[0]!r} in the [arm] table") from err
        except (TypeError, AttributeError) as err:
            raise FileFormatError(
                f"{source}: [arm] and [arm.actuation] must be tables as written by softarm ({err})"
            ) from err



def _fields_equal(a: Any, b: Any) -> bool:
    for f in dataclasses.fields(a):
        if not f.compare:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(np.asarray(x), np.asarray(y)):
                return False
        elif x != y:
            return False
    return True


# ---------------------------------------------------------------------- TOML writer
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        # TOML basic strings: escape backslash, quote and every control character except tab
        body = v.replace("\\", "\\\\").replace('"', '\\"')
        body = "".join(f"\\u{ord(ch):04X}" if (ord(ch) < 0x20 and ch != "\t") or ord(ch) == 0x7F else ch
                       for ch in body)
        return '"' + body + '"'
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ParameterError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """Write nested mappings as TOML with full float precision (round trip exact)."""
    lines: list[str] = []

    def emit(table: Mapping[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
        tables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
        if prefix and (scalars or not tables):
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{_key(k)} = {_toml_value(v)}")
        for k, v in tables.items():
            emit(v, f"{prefix}.{_key(k)}" if prefix else _key(k))

    emit(doc, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


# ---------------------------------------------------------------------- named arms
def arm_001() -> ArmParams:
    """The five-segment pneumatic arm of 001 (Della Santina et al.), §IV-B identified values.

    L = 0.063 m, mu = 0.034 kg, k = 0.56 N m/rad, d = 0.1066 N m s/rad,
    alpha = 1e-3 [0.16, 0.24, 0.2, 0.25, 0.23] N m/tick, gamma = [0.1, 0.25, 0.1, 0.1, 0.1] s,
    level plane (no gravity).
    """
    return ArmParams(
        n_segments=5,
        lengths=0.063,
        masses=0.034,
        stiffness=0.56,
        damping=0.1066,
        actuation=Actuation(
            kind="segment_torque",
            gain=1e-3 * np.array([0.16, 0.24, 0.2, 0.25, 0.23]),
            gamma=[0.1, 0.25, 0.1, 0.1, 0.1],
            command_unit="tick",
        ),
        gravity=None,
        name="001 five-segment pneumatic arm",
    )


def tendon_arm_002_stiffness(
    young_modulus_pa: float = 7.32e5,
    damping_constant_pas: float = 36.6e3,
    n_segments: int = 6,
    total_length_m: float = 0.5,
    outer_radius_m: float = 0.05,
    inner_radius_m: float = 0.025,
) -> tuple[float, float]:
    """Per-segment stiffness [N m/rad] and damping [N m s/rad] of 002's ring-section beam.

    The bending moment of segment i is ``E I beta_i = E I q_i / l_i`` (002 eq. 6 with our
    ``q_i = beta_i l_i``), so ``k = E I / l`` and, for stiffness-proportional damping (002 eq. 7),
    ``d = E_mu I / l`` with ``I = pi/4 (R^4 - r^4)``.
    """
    inertia = math.pi / 4.0 * (outer_radius_m**4 - inner_radius_m**4)
    seg = total_length_m / n_segments
    return young_modulus_pa * inertia / seg, damping_constant_pas * inertia / seg


def arm_002(density_kg_m3: float = 1070.0, gravity: tuple[float, float] | None = (0.0, -9.81)) -> ArmParams:
    """The six-segment tendon arm of 002 (Grube et al., Table 2) under gravity.

    Ring section R = 50 mm / r = 25 mm, total length 500 mm, E = 7.32e5 Pa, E_mu = 36.6e3 Pa s,
    three tendon pairs at 25 mm ending at segments 2, 4, 6 (002 numbers them as disks).  002 does
    not give a density; we assume ``density_kg_m3`` (1070 kg/m^3, a silicone rubber) so each
    segment weighs ``rho * pi (R^2 - r^2) * l``.  Commands are tendon forces in newtons (gain 1).
    """
    k, d = tendon_arm_002_stiffness()
    seg = 0.5 / 6
    mass = density_kg_m3 * math.pi * (0.05**2 - 0.025**2) * seg
    return ArmParams(
        n_segments=6,
        lengths=seg,
        masses=mass,
        stiffness=k,
        damping=d,
        actuation=Actuation(
            kind="tendon",
            gain=[1.0, 1.0, 1.0],
            gamma=[0.0, 0.0, 0.0],
            command_unit="N",
            tendon_offset=[0.025, 0.025, 0.025],
            tendon_end_segment=(2, 4, 6),
        ),
        gravity=gravity,
        name="002 six-segment tendon arm",
    )

"""The manifest type: the roles of a recording's channels, units, axes and arm geometry, validated.

The TOML format and what each role becomes are described in :mod:`sensing.io.manifest`, which is
also where :class:`Manifest` is imported from; applying and drafting a manifest are in
:mod:`sensing.io.manifest_apply` and :mod:`sensing.io.manifest_draft`.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.manifest_spatial import (
    SPATIAL_ARM_KEYS,
    check_spatial_arm,
    parse_spatial_arm,
    spatial_arm_dict,
)
from sysid.errors import FileFormatError, ParameterError

MANIFEST_VERSION = 1

POSITION_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
"""Metres per unit of ``[units] position``."""
_UP_AXES = {
    "z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
}
QUATERNION_FIELDS = ("qx", "qy", "qz", "qw")
"""Field names of a quaternion, scalar last (taken by name from pose channels)."""


def up_axis_rotation(up_axis: str) -> np.ndarray:
    """``(3, 3)`` proper rotation ``C`` taking coordinates of a world whose ``up_axis`` points up to
    a Z-up world (``C @ e_up = e_z``); ``"y"`` gives ``(x, y, z) -> (x, -z, y)``."""
    try:
        return np.array(_UP_AXES[up_axis], dtype=np.float64)
    except KeyError as err:
        raise ParameterError(
            f"up_axis {up_axis!r} is not one of {', '.join(_UP_AXES)}; write e.g. up_axis = \"y\""
        ) from err


# ------------------------------------------------------------------------------------------------
# roles
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CommandRole:
    """Actuator command ``index``: ``scale * channel[field]`` in ``unit`` (native, e.g. ticks)."""

    index: int
    channel: str
    field: int | str | None = None
    unit: str = ""
    scale: float = 1.0


@dataclass(frozen=True)
class FrameRole:
    """Frame ``index`` (0 base, j end of segment j): a pose channel or a marker cluster.

    Attributes
    ----------
    channel
        A pose channel (or a position-only channel of 3 fields).
    fields
        Optional explicit field selection, in the order x, y, z, then the quaternion.
    markers
        Marker channels of a cluster (instead of ``channel``).
    marker_positions_m
        ``(k, 3)`` positions of the markers in the frame [m].
    columns
        One-field channels (table columns without the ``name.field`` convention) that together
        form the pose, in the order x, y, z, then the quaternion (instead of ``channel``).
    """

    index: int
    channel: str | None = None
    fields: tuple[int | str, ...] = ()
    markers: tuple[str, ...] = ()
    marker_positions_m: tuple[tuple[float, float, float], ...] = ()
    columns: tuple[str, ...] = ()


@dataclass(frozen=True)
class ActuatorOutputRole:
    """Actuator output ``index`` (pressure, tendon force, measured position, ...)."""

    index: int
    channel: str
    field: int | str | None = None
    quantity: str = ""
    unit: str = ""
    scale: float = 1.0


LOAD_FRAMES = ("world", "base", "message")
"""Axes a load's force may be given in (``[load.<name>] frame``)."""


@dataclass(frozen=True)
class LoadRole:
    """External load ``name``: force vector [N] applied on ``segment`` at ``arc_length_m`` [m].

    The force is ``fields`` of ``channel`` (default its first three), or three one-field
    ``columns``.  ``frame`` says in which axes the force is given: ``"world"`` (default: the
    mocap's world, the axes of the recorded poses), ``"base"`` (the arm's base frame,
    ``[frame.0]``) or ``"message"`` (the frame its messages name in ``header.frame_id``, which
    must be one of the manifest's frames; then ``segment`` and ``arc_length_m`` may be left out:
    the force acts at that frame's origin, the end of its segment).  ``file`` keys the load to one
    recording (:func:`file_key_matches`): the loads of several records in one manifest; ``None``
    (no ``file``): the load is in every recording the manifest is applied to.
    """

    name: str
    channel: str | None = None
    fields: tuple[int | str, ...] = ()
    columns: tuple[str, ...] = ()
    segment: int = 1
    arc_length_m: float = 0.0
    scale: float = 1.0
    frame: str = "world"
    point_from_message: bool = False
    file: str | None = None


def file_key_matches(key: str, path: str | Path) -> bool:
    """Whether a manifest's ``file`` key names the recording at ``path``: the path's last parts are the key's.

    ``"hold.mcap"`` names ``runs/a/hold.mcap`` and ``runs/b/hold.mcap``; ``"a/hold.mcap"`` only the first.
    """
    kp, pp = Path(key).parts, Path(path).parts
    return 0 < len(kp) <= len(pp) and tuple(pp[-len(kp):]) == tuple(kp)


@dataclass(frozen=True)
class Units:
    """How positions and orientations were recorded.

    Attributes
    ----------
    position
        ``"m"``, ``"mm"``, ``"cm"`` or ``None`` (the channel's own unit, metres if it has none).
    up_axis
        World axis that points up (``None``: the recording's ``metadata["up_axis"]``, else z).
    quaternion_order
        ``"xyzw"`` (scalar last) or ``"wxyz"`` for quaternion columns without names.
    """

    position: str | None = None
    up_axis: str | None = None
    quaternion_order: str = "xyzw"


@dataclass(frozen=True)
class ArmGeometry:
    """Number of segments, rest lengths [m], bending plane (normal vector or ``"detect"``), the
    distance of the soft sensors from the backbone [m] (one for all segments, or one per segment),
    and the mocap conventions: the bodies' tangent axis (``"x"``, ``"-z"``, ... or ``"detect"``), a
    stretch ``(t0, t1)`` [s from the start of the recording] where the arm is straight, and what a
    failed mocap -> q self-check does (``"error"``, ``"warn"`` or ``"off"``).  ``model`` is
    ``"planar"`` (``None``: the default) or ``"spatial"``; a spatial arm's chambers and gravity are
    the remaining fields (:mod:`sensing.io.manifest_spatial`)."""

    n_segments: int | None = None
    lengths_m: tuple[float, ...] = ()
    plane: str | tuple[float, float, float] | None = None
    sensor_radius_m: tuple[float, ...] = ()
    tangent_axis: str | None = None
    straight_s: tuple[float, float] | None = None
    q_checks: str | None = None
    model: str | None = None
    chambers_per_segment: int | None = None
    chamber_angles_deg: tuple[float, ...] = ()
    chamber_first_angle_deg: float | None = None
    chamber_radius_m: tuple[float, ...] = ()
    chamber_area_m2: tuple[float, ...] = ()
    gravity_m_s2: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class SourceRole:
    """One file of a session read from several files (``[[source]]``; see :mod:`sensing.io.sessions`).

    Attributes
    ----------
    path
        The file, matched by name against the files of the session (``run1.c3d``).
    offset_s
        Seconds from the first sample of the session's first file to this file's first sample
        (``None``: not declared; the first file's is 0).
    channels
        The channels taken from this file (empty: all).
    """

    path: str
    offset_s: float | None = None
    channels: tuple[str, ...] = ()


@dataclass(frozen=True)
class ReaderOptions:
    """Options handed to the file reader (tables: time column and unit, rate, zeros rule, header,
    column names, dense or sparse layout; see :func:`sensing.io.tables.read_csv`)."""

    time_column: str | int | None = None
    time_unit: str | None = None
    rate_hz: float | None = None
    zeros_as_missing: bool | None = None
    header: bool | None = None
    columns: tuple[str, ...] | None = None
    layout: str | None = None


def _reader_options(r: Mapping[str, Any]) -> ReaderOptions:
    """``[reader]`` checked: ``header`` true/false, ``columns`` a list of names, ``layout`` a mode."""
    _keys(r, {"time_column", "time_unit", "rate_hz", "zeros_as_missing", "header", "columns", "layout"}, "[reader]")
    header, columns, layout = r.get("header"), r.get("columns"), r.get("layout")
    if header is not None and not isinstance(header, bool):
        raise _err("[reader] header", f"expected true or false, got {header!r}",
                   "write header = false when the first row is data")
    if columns is not None and (not isinstance(columns, list) or not columns
                                or not all(isinstance(c, str) and c.strip() for c in columns)):
        raise _err("[reader] columns", f"expected a list of column names, got {columns!r}",
                   'write columns = ["t", "x", "y"], one name per value of a row')
    if layout is not None and layout not in ("auto", "dense", "sparse"):
        raise _err("[reader] layout", f"expected 'auto', 'dense' or 'sparse', got {layout!r}",
                   'write layout = "sparse" for a union of stamps (empty cell: no sample)')
    return ReaderOptions(
        time_column=r.get("time_column"), time_unit=r.get("time_unit"),
        rate_hz=_num(r["rate_hz"], "[reader] rate_hz", positive=True) if "rate_hz" in r else None,
        zeros_as_missing=r.get("zeros_as_missing"), header=header,
        columns=None if columns is None else tuple(columns), layout=layout,
    )


_TOP_KEYS = {"version", "sensors", "sensor_clock_offset_s", "arm", "units", "reader", "command", "frame",
             "actuator_output", "load", "source"}


def _err(key: str, what: str, fix: str) -> ParameterError:
    return ParameterError(f"manifest {key}: {what}; {fix}")


def _keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise _err(where, f"unknown key(s) {', '.join(extra)}", f"allowed keys are {', '.join(sorted(allowed))}")


def _str(v: Any, key: str, *, optional: bool = False) -> str | None:
    if v is None and optional:
        return None
    if not isinstance(v, str) or not v:
        raise _err(key, f"expected a non-empty string, got {v!r}", f'write {key.split(" ")[-1]} = "..."')
    return v


def _num(v: Any, key: str, *, positive: bool = False, nonzero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _err(key, f"expected a finite number, got {v!r}", "write a number such as 1.0")
    v = float(v)
    if positive and v <= 0:
        raise _err(key, f"must be > 0, got {v}", "use the value in the documented unit")
    if nonzero and v == 0:
        raise _err(key, "must not be 0", "use 1.0 for no scaling")
    return v


def _field(v: Any, key: str) -> int | str | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, str)) or (isinstance(v, int) and v < 0):
        raise _err(key, f"expected a field index >= 0 or a field name, got {v!r}", 'write field = 0 or field = "x"')
    return v


def _names(v: Any, key: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
        raise _err(key, f"expected a list of channel names, got {v!r}", 'write columns = ["bx", "by", "bz"]')
    return tuple(v)


_TANGENT_AXES = ("x", "-x", "y", "-y", "z", "-z", "detect")


def _straight(v: Any) -> tuple[float, float] | None:
    """``[arm] straight_s = [t0, t1]`` [s from the start of the recording], ``0 <= t0 < t1``."""
    if v is None:
        return None
    if not isinstance(v, list) or len(v) != 2:
        raise _err("[arm] straight_s", f"{v!r}", "write straight_s = [t0, t1] in seconds from the start, e.g. [0.0, 0.5]")
    t0, t1 = (_num(x, "[arm] straight_s") for x in v)
    if not 0.0 <= t0 < t1:
        raise _err("[arm] straight_s", f"[{t0}, {t1}] is not 0 <= t0 < t1", "write straight_s = [0.0, 0.5]")
    return t0, t1


def _index(k: str, section: str) -> int:
    if not re.fullmatch(r"\d+", k):
        raise _err(f"[{section}.{k}]", "the table name must be a number", f"name it [{section}.0], [{section}.1], ...")
    return int(k)


@dataclass(frozen=True)
class Manifest:
    """Roles of a recording's channels plus units, axes and arm geometry (see :mod:`sensing.io.manifest`).

    Build with :meth:`load` (TOML file), :meth:`from_dict` or directly; :meth:`to_toml` writes it.
    ``sensor_clock_offset_s`` declares ``sensor stamp - mocap stamp`` [s] of the sensor channels
    (0 for one clock; ``None``: not declared, the sensor models estimate it).
    """

    commands: tuple[CommandRole, ...] = ()
    frames: tuple[FrameRole, ...] = ()
    sensors: tuple[str, ...] = ()
    actuator_outputs: tuple[ActuatorOutputRole, ...] = ()
    loads: tuple[LoadRole, ...] = ()
    units: Units = field(default_factory=Units)
    arm: ArmGeometry = field(default_factory=ArmGeometry)
    reader: ReaderOptions = field(default_factory=ReaderOptions)
    version: int = MANIFEST_VERSION
    sources: tuple[SourceRole, ...] = ()
    sensor_clock_offset_s: float | None = None

    def __post_init__(self) -> None:
        _validate(self)

    # ---------------------------------------------------------------- construction
    @classmethod
    def load(cls, path: str | Path) -> Manifest:
        """Read a TOML manifest file.

        Raises
        ------
        FileFormatError
            Missing file or TOML syntax error (with line and column).
        ParameterError
            A key or value is invalid (the message names the key and the fix).
        """
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as err:
            raise FileFormatError(f"manifest {p}: cannot read it ({err.strerror}); check the path") from err
        return cls.from_toml(text, source=str(p))

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>") -> Manifest:
        """Parse manifest TOML text (see :meth:`load`)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise FileFormatError(f"manifest {source}: not valid TOML ({err}); fix the line it names") from err
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Manifest:
        """Build from the parsed TOML tables (validating every key)."""
        if not isinstance(data, Mapping):
            raise _err("", "expected a table", "write key = value lines")
        _keys(data, _TOP_KEYS, "(top level)")
        version = data.get("version", MANIFEST_VERSION)
        if version != MANIFEST_VERSION:
            raise _err("version", f"{version!r} is not supported", f"write version = {MANIFEST_VERSION}")
        sensors = data.get("sensors", [])
        if not isinstance(sensors, list) or not all(isinstance(s, str) and s for s in sensors):
            raise _err("sensors", f"expected a list of channel names, got {sensors!r}", 'write sensors = ["name"]')

        def tables(name: str) -> dict[str, Mapping[str, Any]]:
            t = data.get(name, {})
            if not isinstance(t, Mapping) or not all(isinstance(v, Mapping) for v in t.values()):
                raise _err(f"[{name}]", "expected numbered tables", f"write [{name}.0] with its keys below")
            return dict(t)

        commands = []
        for k, t in tables("command").items():
            where = f"[command.{k}]"
            _keys(t, {"channel", "field", "unit", "scale"}, where)
            commands.append(CommandRole(
                index=_index(k, "command"), channel=_str(t.get("channel"), f"{where} channel"),
                field=_field(t.get("field"), f"{where} field"),
                unit=_str(t["unit"], f"{where} unit") if "unit" in t else "",
                scale=_num(t.get("scale", 1.0), f"{where} scale", nonzero=True),
            ))
        frames = []
        for k, t in tables("frame").items():
            where = f"[frame.{k}]"
            _keys(t, {"channel", "fields", "markers", "marker_positions_m", "columns"}, where)
            fields = t.get("fields", [])
            if not isinstance(fields, list):
                raise _err(f"{where} fields", f"expected a list, got {fields!r}", 'write fields = ["x", "y", "z"]')
            markers = t.get("markers", [])
            if not isinstance(markers, list) or not all(isinstance(m, str) and m for m in markers):
                raise _err(f"{where} markers", f"expected a list of channel names, got {markers!r}",
                           'write markers = ["markers/a", "markers/b", "markers/c"]')
            pos = t.get("marker_positions_m", [])
            try:
                arr = np.asarray(pos, dtype=np.float64).reshape(-1, 3) if pos else np.zeros((0, 3))
                ok = (not pos) or (np.asarray(pos, dtype=np.float64).shape == (len(pos), 3))
            except (TypeError, ValueError):
                ok = False
            if not ok or not np.all(np.isfinite(arr)):
                raise _err(f"{where} marker_positions_m", f"expected one [x, y, z] per marker, got {pos!r}",
                           "write marker_positions_m = [[0.0, 0.01, 0.0], ...] in metres")
            frames.append(FrameRole(
                index=_index(k, "frame"), channel=_str(t.get("channel"), f"{where} channel", optional=True),
                fields=tuple(_field(f, f"{where} fields") for f in fields), markers=tuple(markers),
                marker_positions_m=tuple(tuple(float(x) for x in row) for row in arr),
                columns=_names(t.get("columns", []), f"{where} columns"),
            ))
        outputs = []
        for k, t in tables("actuator_output").items():
            where = f"[actuator_output.{k}]"
            _keys(t, {"channel", "field", "quantity", "unit", "scale"}, where)
            outputs.append(ActuatorOutputRole(
                index=_index(k, "actuator_output"), channel=_str(t.get("channel"), f"{where} channel"),
                field=_field(t.get("field"), f"{where} field"),
                quantity=str(t.get("quantity", "")), unit=str(t.get("unit", "")),
                scale=_num(t.get("scale", 1.0), f"{where} scale", nonzero=True),
            ))
        loads = []
        for k, t in tables("load").items():
            where = f"[load.{k}]"
            _keys(t, {"channel", "fields", "columns", "segment", "arc_length_m", "scale", "frame", "file"}, where)
            frame = t.get("frame", "world")
            if frame not in LOAD_FRAMES:
                raise _err(f"{where} frame", f"{frame!r}", 'write frame = "world", "base" or "message"')
            at_message = frame == "message" and "segment" not in t and "arc_length_m" not in t
            if not re.fullmatch(r"[A-Za-z0-9_\-]+", k):
                raise _err(where, "the load name may hold letters, digits, _ and - only", "rename the table")
            fields = t.get("fields", [])
            if not isinstance(fields, list):
                raise _err(f"{where} fields", f"expected a list, got {fields!r}", 'write fields = ["fx", "fy", "fz"]')
            seg = t.get("segment", 1)
            if isinstance(seg, bool) or not isinstance(seg, int) or seg < 1:
                raise _err(f"{where} segment", f"expected a segment number >= 1, got {seg!r}", "write segment = 1")
            loads.append(LoadRole(
                name=k, channel=_str(t.get("channel"), f"{where} channel", optional="columns" in t),
                fields=tuple(_field(f, f"{where} fields") for f in fields),
                columns=_names(t.get("columns", []), f"{where} columns"), segment=seg,
                arc_length_m=_num(t.get("arc_length_m", 0.0), f"{where} arc_length_m"),
                scale=_num(t.get("scale", 1.0), f"{where} scale", nonzero=True),
                frame=str(frame), point_from_message=at_message,
                file=_str(t.get("file"), f"{where} file", optional=True),
            ))
        u = data.get("units", {})
        if not isinstance(u, Mapping):
            raise _err("[units]", "expected a table", "write [units] with position/up_axis/quaternion_order")
        _keys(u, {"position", "up_axis", "quaternion_order"}, "[units]")
        units = Units(position=u.get("position"), up_axis=u.get("up_axis"),
                      quaternion_order=u.get("quaternion_order", "xyzw"))
        a = data.get("arm", {})
        if not isinstance(a, Mapping):
            raise _err("[arm]", "expected a table", "write [arm] with n_segments/lengths_m/plane")
        _keys(a, {"n_segments", "lengths_m", "plane", "sensor_radius_m", "tangent_axis", "straight_s", "q_checks",
                  *SPATIAL_ARM_KEYS}, "[arm]")
        lengths = a.get("lengths_m", [])
        if not isinstance(lengths, list):
            raise _err("[arm] lengths_m", f"expected a list of lengths in metres, got {lengths!r}",
                       "write lengths_m = [0.063, 0.063]")
        plane = a.get("plane")
        if isinstance(plane, list):
            plane = tuple(_num(x, "[arm] plane") for x in plane)
        radius = a.get("sensor_radius_m", [])
        radius = [radius] if isinstance(radius, (int, float)) and not isinstance(radius, bool) else radius
        if not isinstance(radius, list):
            raise _err("[arm] sensor_radius_m", f"expected a distance in metres or a list of them, got {radius!r}",
                       "write sensor_radius_m = 0.01")
        arm = ArmGeometry(
            n_segments=a.get("n_segments"),
            lengths_m=tuple(_num(x, "[arm] lengths_m", positive=True) for x in lengths), plane=plane,
            sensor_radius_m=tuple(_num(x, "[arm] sensor_radius_m", positive=True) for x in radius),
            tangent_axis=a.get("tangent_axis"), q_checks=a.get("q_checks"),
            straight_s=_straight(a.get("straight_s")), **parse_spatial_arm(a),
        )
        r = data.get("reader", {})
        if not isinstance(r, Mapping):
            raise _err("[reader]", "expected a table", "write [reader] with time_column/time_unit")
        reader = _reader_options(r)
        srcs = data.get("source", [])
        if not isinstance(srcs, list) or not all(isinstance(t, Mapping) for t in srcs):
            raise _err("[[source]]", "expected a list of tables", 'write [[source]] with path = "run1.c3d" below')
        sources = []
        for k, t in enumerate(srcs):
            where = f"[[source]] {k + 1}"
            _keys(t, {"path", "offset_s", "channels"}, where)
            sources.append(SourceRole(
                path=_str(t.get("path"), f"{where} path"),
                offset_s=_num(t["offset_s"], f"{where} offset_s") if "offset_s" in t else None,
                channels=_names(t.get("channels", []), f"{where} channels"),
            ))
        return cls(
            sources=tuple(sources),
            commands=tuple(sorted(commands, key=lambda c: c.index)),
            frames=tuple(sorted(frames, key=lambda f: f.index)),
            sensors=tuple(sensors), actuator_outputs=tuple(sorted(outputs, key=lambda o: o.index)),
            loads=tuple(loads), units=units, arm=arm, reader=reader, version=version,
            sensor_clock_offset_s=(_num(data["sensor_clock_offset_s"], "sensor_clock_offset_s")
                                   if "sensor_clock_offset_s" in data else None),
        )

    # ---------------------------------------------------------------- output
    def to_dict(self) -> dict[str, Any]:
        """The TOML tables (only keys that differ from the defaults)."""
        d: dict[str, Any] = {"version": self.version}
        if self.sensors:
            d["sensors"] = list(self.sensors)
        if self.sensor_clock_offset_s is not None:
            d["sensor_clock_offset_s"] = self.sensor_clock_offset_s
        arm: dict[str, Any] = {}
        if self.arm.n_segments is not None:
            arm["n_segments"] = self.arm.n_segments
        if self.arm.lengths_m:
            arm["lengths_m"] = list(self.arm.lengths_m)
        if self.arm.plane is not None:
            arm["plane"] = self.arm.plane if isinstance(self.arm.plane, str) else list(self.arm.plane)
        if self.arm.sensor_radius_m:
            r = list(self.arm.sensor_radius_m)
            arm["sensor_radius_m"] = r[0] if len(r) == 1 else r
        if self.arm.tangent_axis is not None:
            arm["tangent_axis"] = self.arm.tangent_axis
        if self.arm.straight_s is not None:
            arm["straight_s"] = list(self.arm.straight_s)
        if self.arm.q_checks is not None:
            arm["q_checks"] = self.arm.q_checks
        arm.update(spatial_arm_dict(self.arm))
        if arm:
            d["arm"] = arm
        units: dict[str, Any] = {}
        if self.units.position is not None:
            units["position"] = self.units.position
        if self.units.up_axis is not None:
            units["up_axis"] = self.units.up_axis
        if self.units.quaternion_order != "xyzw":
            units["quaternion_order"] = self.units.quaternion_order
        if units:
            d["units"] = units
        reader = {k: list(v) if isinstance(v, tuple) else v for k, v in self.reader.__dict__.items() if v is not None}
        if reader:
            d["reader"] = reader
        if self.sources:
            d["source"] = [{"path": s.path, **({"offset_s": s.offset_s} if s.offset_s is not None else {}),
                            **({"channels": list(s.channels)} if s.channels else {})} for s in self.sources]
        if self.commands:
            d["command"] = {}
            for c in self.commands:
                t: dict[str, Any] = {"channel": c.channel}
                if c.field is not None:
                    t["field"] = c.field
                if c.unit:
                    t["unit"] = c.unit
                if c.scale != 1.0:
                    t["scale"] = c.scale
                d["command"][str(c.index)] = t
        if self.frames:
            d["frame"] = {}
            for f in self.frames:
                t = {}
                if f.channel:
                    t["channel"] = f.channel
                if f.fields:
                    t["fields"] = list(f.fields)
                if f.columns:
                    t["columns"] = list(f.columns)
                if f.markers:
                    t["markers"] = list(f.markers)
                if f.marker_positions_m:
                    t["marker_positions_m"] = [list(p) for p in f.marker_positions_m]
                d["frame"][str(f.index)] = t
        if self.actuator_outputs:
            d["actuator_output"] = {}
            for o in self.actuator_outputs:
                t = {"channel": o.channel}
                if o.field is not None:
                    t["field"] = o.field
                if o.quantity:
                    t["quantity"] = o.quantity
                if o.unit:
                    t["unit"] = o.unit
                if o.scale != 1.0:
                    t["scale"] = o.scale
                d["actuator_output"][str(o.index)] = t
        if self.loads:
            d["load"] = {}
            for ld in self.loads:
                t = {} if ld.point_from_message else {"segment": ld.segment, "arc_length_m": ld.arc_length_m}
                if ld.frame != "world":
                    t["frame"] = ld.frame
                if ld.channel:
                    t["channel"] = ld.channel
                if ld.columns:
                    t["columns"] = list(ld.columns)
                if ld.fields:
                    t["fields"] = list(ld.fields)
                if ld.scale != 1.0:
                    t["scale"] = ld.scale
                if ld.file is not None:
                    t["file"] = ld.file
                d["load"][ld.name] = t
        return d

    def to_toml(self) -> str:
        """The manifest as TOML text (reads back with :meth:`from_toml` to an equal manifest)."""
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def for_files(self, paths: Sequence[str | Path]) -> Manifest:
        """The manifest as it applies to the recording read from ``paths`` (one file, or a session's
        files): without the loads whose ``file`` names another recording."""
        keep = tuple(ld for ld in self.loads
                     if ld.file is None or any(file_key_matches(ld.file, p) for p in paths))
        return self if len(keep) == len(self.loads) else replace(self, loads=keep)

    def reader_options(self) -> dict[str, Any]:
        """The ``[reader]`` options that are set, as keyword arguments for a reader."""
        return {k: v for k, v in self.reader.__dict__.items() if v is not None}

    def channels(self) -> list[str]:
        """Every recording channel the manifest refers to."""
        names = [c.channel for c in self.commands]
        for f in self.frames:
            names += [f.channel] if f.channel else list(f.columns or f.markers)
        names += list(self.sensors) + [o.channel for o in self.actuator_outputs]
        for ld in self.loads:
            names += [ld.channel] if ld.channel else list(ld.columns)
        return list(dict.fromkeys(names))


def _validate(m: Manifest) -> None:
    if m.sensor_clock_offset_s is not None:
        _num(m.sensor_clock_offset_s, "sensor_clock_offset_s")
    idx = [c.index for c in m.commands]
    if sorted(idx) != list(range(len(idx))):
        raise _err("[command.*]", f"indices {sorted(idx)} must be 0, 1, ... without holes or repeats",
                   "number the commands in actuator order from 0")
    out_idx = [o.index for o in m.actuator_outputs]
    if len(set(out_idx)) != len(out_idx):
        raise _err("[actuator_output.*]", "repeated index", "give each output its own number")
    fidx = [f.index for f in m.frames]
    if len(set(fidx)) != len(fidx):
        raise _err("[frame.*]", "repeated frame index", "give each frame its own number (0 = base)")
    for f in m.frames:
        where = f"[frame.{f.index}]"
        if sum((bool(f.channel), bool(f.markers), bool(f.columns))) != 1:
            raise _err(where, "needs one of channel (a pose), columns (one-field channels) or markers "
                       "(a cluster)", 'write channel = "..." or columns = [...] or markers = [...] with '
                       "marker_positions_m")
        if f.columns and len(f.columns) not in (3, 7):
            raise _err(f"{where} columns", f"{len(f.columns)} columns", "list x, y, z and optionally 4 quaternion columns")
        if f.markers and f.marker_positions_m and len(f.marker_positions_m) != len(f.markers):
            raise _err(f"{where} marker_positions_m", f"{len(f.marker_positions_m)} positions for "
                       f"{len(f.markers)} markers", "give one [x, y, z] in metres per marker")
        if f.markers and not f.marker_positions_m and m.arm.straight_s is None:
            raise _err(f"{where} marker_positions_m", "missing", "give one [x, y, z] in metres per marker, or "
                       "[arm] straight_s (a stretch where the arm is straight) to estimate them there")
        if f.fields and len(f.fields) not in (3, 7):
            raise _err(f"{where} fields", f"{len(f.fields)} fields", "list x, y, z and optionally 4 quaternion fields")
    u = m.units
    if u.position is not None and u.position not in POSITION_UNITS:
        raise _err("[units] position", f"{u.position!r} is not a length unit", 'write position = "m" or "mm"')
    if u.up_axis is not None:
        up_axis_rotation(u.up_axis)
    if u.quaternion_order not in ("xyzw", "wxyz"):
        raise _err("[units] quaternion_order", f"{u.quaternion_order!r}", 'write quaternion_order = "xyzw" or "wxyz"')
    a = m.arm
    if a.n_segments is not None and (isinstance(a.n_segments, bool) or not isinstance(a.n_segments, int)
                                     or a.n_segments < 1):
        raise _err("[arm] n_segments", f"expected an integer >= 1, got {a.n_segments!r}", "write n_segments = 2")
    if a.lengths_m and a.n_segments is not None and len(a.lengths_m) != a.n_segments:
        raise _err("[arm] lengths_m", f"{len(a.lengths_m)} lengths for n_segments = {a.n_segments}",
                   "give one rest length in metres per segment")
    if any(not (math.isfinite(x) and x > 0) for x in a.lengths_m):
        raise _err("[arm] lengths_m", "lengths must be finite and > 0", "write lengths in metres")
    if any(not (math.isfinite(x) and x > 0) for x in a.sensor_radius_m):
        raise _err("[arm] sensor_radius_m", "radii must be finite and > 0", "write the distance in metres")
    if len(a.sensor_radius_m) > 1 and a.n_segments is not None and len(a.sensor_radius_m) != a.n_segments:
        raise _err("[arm] sensor_radius_m", f"{len(a.sensor_radius_m)} radii for n_segments = {a.n_segments}",
                   "give one radius for all segments or one per segment")
    n_seg = a.n_segments if a.n_segments is not None else (len(a.lengths_m) or None)
    check_spatial_arm(a, n_seg)
    if n_seg is not None:
        for f in m.frames:
            if f.index > n_seg:
                raise _err(f"[frame.{f.index}]", f"index above n_segments = {n_seg}",
                           "frames are 0 (base) to n_segments (tip)")
        for ld in m.loads:
            if ld.segment > n_seg:
                raise _err(f"[load.{ld.name}] segment", f"{ld.segment} > n_segments = {n_seg}", "use 1..n_segments")
    for ld in m.loads:
        if ld.arc_length_m < 0 or (a.lengths_m and ld.segment <= len(a.lengths_m)
                                   and ld.arc_length_m > a.lengths_m[ld.segment - 1] * (1 + 1e-9)):
            raise _err(f"[load.{ld.name}] arc_length_m", f"{ld.arc_length_m} m is outside segment {ld.segment}",
                       "give the arc length from the segment's base, between 0 and its length")
        if ld.fields and len(ld.fields) != 3:
            raise _err(f"[load.{ld.name}] fields", f"{len(ld.fields)} fields", "list the 3 force components")
        if bool(ld.channel) == bool(ld.columns) or (ld.columns and len(ld.columns) != 3):
            raise _err(f"[load.{ld.name}]", "needs channel (with optional fields) or 3 columns, not both",
                       'write channel = "..." or columns = ["fx", "fy", "fz"]')
    if a.tangent_axis is not None and a.tangent_axis not in _TANGENT_AXES:
        raise _err("[arm] tangent_axis", f"{a.tangent_axis!r}", 'write tangent_axis = "x" (or "y", "z", "-x", "-y", '
                   '"-z", "detect")')
    if a.q_checks is not None and a.q_checks not in ("error", "warn", "off"):
        raise _err("[arm] q_checks", f"{a.q_checks!r}", 'write q_checks = "error" (default), "warn" or "off"')
    if isinstance(a.plane, str):
        if a.plane != "detect":
            raise _err("[arm] plane", f"{a.plane!r}", 'write plane = "detect" or a normal such as [0.0, 1.0, 0.0]')
    elif a.plane is not None:
        v = np.asarray(a.plane, dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
            raise _err("[arm] plane", f"{a.plane!r} is not a non-zero 3-vector", "write plane = [0.0, 1.0, 0.0]")
    rd = m.reader
    if rd.time_column is not None and (isinstance(rd.time_column, bool)
                                       or not isinstance(rd.time_column, (str, int))):
        raise _err("[reader] time_column", f"{rd.time_column!r}", 'write time_column = "t" or a column index')
    if rd.time_unit is not None and rd.time_unit not in ("ns", "us", "ms", "s"):
        raise _err("[reader] time_unit", f"{rd.time_unit!r}", 'write time_unit = "ns", "us", "ms" or "s"')
    if rd.zeros_as_missing is not None and not isinstance(rd.zeros_as_missing, bool):
        raise _err("[reader] zeros_as_missing", f"{rd.zeros_as_missing!r}", "write true or false")

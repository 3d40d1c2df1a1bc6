"""The recording manifest: which recorded signal plays which role (TOML).

A manifest tells softarm what the channels of a recording mean: which are the actuator commands,
which poses (or marker clusters) are the arm's base and segment ends, which are soft-sensor
readings, actuator outputs and external loads, in which units and axes they were recorded, and
the arm's geometry.  ``softarm inspect LOG --manifest-out draft.toml`` writes a commented draft
(:func:`draft_manifest`); after editing it, :func:`apply_manifest` (or
``read_recording(path, manifest=...)``) renames and converts the channels to canonical names:

========================  =================================================================  ===========
canonical channel         from                                                               kind
========================  =================================================================  ===========
``command/<i>``           ``[command.<i>]``: one field x ``scale``, native unit kept         command
``frame/<j>``             ``[frame.<j>]`` ``channel`` or ``columns``: pose in m, xyzw, Z up  pose
``frame/<j>/marker/<k>``  ``[frame.<j>]`` ``markers``: each marker in m, Z up                continuous
``sensor/<k>``            ``sensors = [...]`` (k-th entry), unchanged                        as recorded
``actuator_output/<i>``   ``[actuator_output.<i>]``: one field x ``scale``                   continuous
``load/<name>``           ``[load.<name>]``: world force vector x ``scale`` [N], Z up        continuous
========================  =================================================================  ===========

Frame 0 is the base, frame ``j`` the end of segment ``j``.  A marker cluster's marker positions in
its frame [m] (``marker_positions_m``) travel in ``metadata["manifest"]`` for the mocap fit.

Complete example::

    version = 1
    sensors = ["kirigami/raw"]                # soft-sensor channels, in order

    [arm]
    n_segments = 2
    lengths_m = [0.063, 0.063]                # rest length of each segment [m]
    plane = "detect"                          # or the bending plane's normal, e.g. [0.0, 1.0, 0.0]
    sensor_radius_m = 0.01                    # soft sensors' distance from the backbone [m] (or one per segment)

    [units]
    position = "mm"                           # unit of positions as recorded: "m", "mm" or "cm"
    up_axis = "y"                             # world axis pointing up: x, y, z, -x, -y, -z
    quaternion_order = "xyzw"                 # or "wxyz" (scalar first) for unnamed columns

    [reader]                                  # options for the file reader (tables)
    time_column = "t"
    time_unit = "ms"

    [command.0]
    channel = "/arm/command"                  # Float64MultiArray topic
    field = 0                                 # index or field name
    unit = "tick"
    scale = 1.0

    [command.1]
    channel = "/arm/command"
    field = 1
    unit = "tick"

    [frame.0]
    channel = "/tf/base"                      # a pose channel (x, y, z, qx, qy, qz, qw)

    [frame.1]
    markers = ["markers/s1_a", "markers/s1_b", "markers/s1_c"]
    marker_positions_m = [[0.0, 0.01, 0.0], [0.01, -0.005, 0.0], [-0.01, -0.005, 0.0]]

    [frame.2]
    channel = "/tf/tip"                       # or, for table columns without the name.field
                                              # convention: columns = ["tx", "ty", "tz", "qx", ...]

    [actuator_output.0]
    channel = "/arm/pressure"
    field = 0
    quantity = "pressure"                     # pressure, tendon_force, position, ...
    unit = "Pa"

    [load.tip]
    channel = "/ft_sensor/wrench"
    fields = ["fx", "fy", "fz"]               # force vector [N]
    segment = 2                               # where it acts: segment and arc length on it [m]
    arc_length_m = 0.063

Unit and axis conversions
-------------------------
Positions of frame and marker channels are scaled from ``[units] position`` (default: the
channel's own unit, metres when it has none) to metres.  With ``[arm] lengths_m`` the median
distance between consecutive frames is compared with the segment lengths between them; a ratio
beyond 20 either way (a factor 1000 is millimetres read as metres, or the reverse) raises
:class:`~sysid.errors.DataError` naming the fix.  ``up_axis`` (default: the recording's
``metadata["up_axis"]``, else ``z``) is turned to +z by a proper rotation ``C`` applied to
positions and, as ``R' = C R C^T``, to orientations (quaternion vector part ``C v``), the same
convention as :mod:`sensing.io.hsa`.  Quaternion columns named ``qx, qy, qz, qw`` are taken by
name; unnamed ones in ``quaternion_order``.
"""

from __future__ import annotations

import math
import re
import tomllib
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, ParameterError

__all__ = [
    "Manifest",
    "ArmGeometry",
    "Units",
    "ReaderOptions",
    "CommandRole",
    "FrameRole",
    "ActuatorOutputRole",
    "LoadRole",
    "apply_manifest",
    "draft_manifest",
    "up_axis_rotation",
    "MANIFEST_VERSION",
]

MANIFEST_VERSION = 1

_POSITION_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
_UP_AXES = {
    "z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
}
_QUAT_NAMES = ("qx", "qy", "qz", "qw")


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


@dataclass(frozen=True)
class LoadRole:
    """External load ``name``: force vector [N] applied on ``segment`` at ``arc_length_m`` [m].

    The force is ``fields`` of ``channel`` (default its first three), or three one-field
    ``columns``.
    """

    name: str
    channel: str | None = None
    fields: tuple[int | str, ...] = ()
    columns: tuple[str, ...] = ()
    segment: int = 1
    arc_length_m: float = 0.0
    scale: float = 1.0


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
    """Number of segments, rest lengths [m], bending plane (normal vector or ``"detect"``), and the
    distance of the soft sensors from the backbone [m] (one for all segments, or one per segment)."""

    n_segments: int | None = None
    lengths_m: tuple[float, ...] = ()
    plane: str | tuple[float, float, float] | None = None
    sensor_radius_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class ReaderOptions:
    """Options handed to the file reader (tables: time column and unit, rate, zeros rule)."""

    time_column: str | int | None = None
    time_unit: str | None = None
    rate_hz: float | None = None
    zeros_as_missing: bool | None = None


_TOP_KEYS = {"version", "sensors", "arm", "units", "reader", "command", "frame", "actuator_output", "load"}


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


def _index(k: str, section: str) -> int:
    if not re.fullmatch(r"\d+", k):
        raise _err(f"[{section}.{k}]", "the table name must be a number", f"name it [{section}.0], [{section}.1], ...")
    return int(k)


@dataclass(frozen=True)
class Manifest:
    """Roles of a recording's channels plus units, axes and arm geometry (see the module doc).

    Build with :meth:`load` (TOML file), :meth:`from_dict` or directly; :meth:`to_toml` writes it.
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
            _keys(t, {"channel", "fields", "columns", "segment", "arc_length_m", "scale"}, where)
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
        _keys(a, {"n_segments", "lengths_m", "plane", "sensor_radius_m"}, "[arm]")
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
        )
        r = data.get("reader", {})
        if not isinstance(r, Mapping):
            raise _err("[reader]", "expected a table", "write [reader] with time_column/time_unit")
        _keys(r, {"time_column", "time_unit", "rate_hz", "zeros_as_missing"}, "[reader]")
        reader = ReaderOptions(
            time_column=r.get("time_column"), time_unit=r.get("time_unit"),
            rate_hz=_num(r["rate_hz"], "[reader] rate_hz", positive=True) if "rate_hz" in r else None,
            zeros_as_missing=r.get("zeros_as_missing"),
        )
        return cls(
            commands=tuple(sorted(commands, key=lambda c: c.index)),
            frames=tuple(sorted(frames, key=lambda f: f.index)),
            sensors=tuple(sensors), actuator_outputs=tuple(sorted(outputs, key=lambda o: o.index)),
            loads=tuple(loads), units=units, arm=arm, reader=reader, version=version,
        )

    # ---------------------------------------------------------------- output
    def to_dict(self) -> dict[str, Any]:
        """The TOML tables (only keys that differ from the defaults)."""
        d: dict[str, Any] = {"version": self.version}
        if self.sensors:
            d["sensors"] = list(self.sensors)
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
        reader = {k: v for k, v in self.reader.__dict__.items() if v is not None}
        if reader:
            d["reader"] = reader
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
                t = {"segment": ld.segment, "arc_length_m": ld.arc_length_m}
                if ld.channel:
                    t["channel"] = ld.channel
                if ld.columns:
                    t["columns"] = list(ld.columns)
                if ld.fields:
                    t["fields"] = list(ld.fields)
                if ld.scale != 1.0:
                    t["scale"] = ld.scale
                d["load"][ld.name] = t
        return d

    def to_toml(self) -> str:
        """The manifest as TOML text (reads back with :meth:`from_toml` to an equal manifest)."""
        import tomli_w

        return tomli_w.dumps(self.to_dict())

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
        if f.markers and len(f.marker_positions_m) != len(f.markers):
            raise _err(f"{where} marker_positions_m", f"{len(f.marker_positions_m)} positions for "
                       f"{len(f.markers)} markers", "give one [x, y, z] in metres per marker")
        if f.fields and len(f.fields) not in (3, 7):
            raise _err(f"{where} fields", f"{len(f.fields)} fields", "list x, y, z and optionally 4 quaternion fields")
    u = m.units
    if u.position is not None and u.position not in _POSITION_UNITS:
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


# ------------------------------------------------------------------------------------------------
# applying a manifest
# ------------------------------------------------------------------------------------------------


def _channel(rec: Recording, name: str, where: str) -> Channel:
    if name not in rec.channels:
        avail = ", ".join(rec.names[:40]) + (" ..." if len(rec.names) > 40 else "")
        raise DataError(f"manifest {where}: channel {name!r} is not in the recording; available: {avail}")
    return rec.channels[name]


def _column(ch: Channel, fld: int | str | None, name: str, where: str) -> int:
    if fld is None:
        if ch.width != 1:
            raise DataError(f"manifest {where}: channel {name!r} has {ch.width} fields ({', '.join(ch.fields)}); "
                            "add field = <index or name>")
        return 0
    if isinstance(fld, int):
        if fld >= ch.width:
            raise DataError(f"manifest {where}: field {fld} is out of range; {name!r} has fields "
                            f"0..{ch.width - 1} ({', '.join(ch.fields)})")
        return fld
    if fld not in ch.fields:
        raise DataError(f"manifest {where}: {name!r} has no field {fld!r}; its fields are {', '.join(ch.fields)}")
    return ch.fields.index(fld)


def _combined(rec: Recording, cols: tuple[str, ...], where: str) -> tuple[Channel, list[Gap]]:
    """One channel from one-field channels sampled at the same stamps (table columns)."""
    chans = [_channel(rec, c, f"{where} columns") for c in cols]
    for c, ch in zip(cols, chans):
        if ch.width != 1:
            raise DataError(f"manifest {where} columns: {c!r} has {ch.width} fields; list one-field channels")
        if not np.array_equal(ch.t_ns, chans[0].t_ns):
            raise DataError(f"manifest {where} columns: {c!r} is not sampled with {cols[0]!r}; "
                            "columns of one frame must share their stamps")
    ch = Channel(chans[0].t_ns, np.column_stack([c.values[:, 0] for c in chans]), unit=chans[0].unit,
                 source=",".join(cols), fields=tuple(cols))
    return ch, [g for c in cols for g in rec.gaps_of(c)]


def _renamed_gaps(rec: Recording, src: str, dst: str) -> list[Gap]:
    return [Gap(dst, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in rec.gaps_of(src)]


def _position_scale(m: Manifest, ch: Channel) -> float:
    if m.units.position is not None:
        return _POSITION_UNITS[m.units.position]
    return _POSITION_UNITS.get(ch.unit, 1.0)


def _frame_values(m: Manifest, ch: Channel, f: FrameRole, name: str, C: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(N, 7)`` pose or ``(N, 3)`` position in m, Z up; second value: whether it is a pose."""
    where = f"[frame.{f.index}]"
    if f.fields:
        cols = [_column(ch, x, name, where) for x in f.fields]
    elif ch.width >= 7 and all(n in ch.fields for n in ("x", "y", "z", *_QUAT_NAMES)):
        cols = [ch.fields.index(n) for n in ("x", "y", "z", *_QUAT_NAMES)]
    elif ch.width in (3, 7):
        cols = list(range(ch.width))
    elif ch.width > 7:
        cols = list(range(7))
    else:
        raise DataError(f"manifest {where}: channel {name!r} has {ch.width} fields ({', '.join(ch.fields)}); "
                        "a frame needs x, y, z (and a quaternion); list them with fields = [...]")
    v = ch.values[:, cols].copy()
    v[:, :3] *= _position_scale(m, ch)
    pose = v.shape[1] == 7
    if pose:
        q = v[:, 3:7]
        named = [ch.fields[c] for c in cols[3:7]]
        if m.units.quaternion_order == "wxyz":
            if tuple(named) == _QUAT_NAMES:
                raise DataError(f"manifest {where}: channel {name!r} has fields qx, qy, qz, qw (scalar last) but "
                                '[units] quaternion_order = "wxyz"; remove it or set "xyzw"')
            q = q[:, [1, 2, 3, 0]]
        v[:, 3:7] = q
        v[:, 3:6] = v[:, 3:6] @ C.T
    v[:, :3] = v[:, :3] @ C.T
    return v, pose


def apply_manifest(recording: Recording, manifest: Manifest) -> Recording:
    """The recording's channels renamed to canonical roles and converted (see the module doc).

    Parameters
    ----------
    recording
        As read from the file.
    manifest
        The roles.

    Returns
    -------
    Recording
        Only the canonical channels; ``metadata["manifest"]`` holds the manifest as a dict and
        ``metadata["roles"]`` maps each canonical channel to its source channel.

    Raises
    ------
    DataError
        A channel named by the manifest is absent (the message lists the available ones), a field
        is out of range, or frame distances do not fit the segment lengths (unit mix-up).
    """
    m = manifest
    C = up_axis_rotation(m.units.up_axis or str(recording.metadata.get("up_axis", "z")))
    out: dict[str, Channel] = {}
    gaps: list[Gap] = []
    roles: dict[str, str] = {}
    for c in m.commands:
        where = f"[command.{c.index}]"
        ch = _channel(recording, c.channel, where)
        j = _column(ch, c.field, c.channel, where)
        name = f"command/{c.index}"
        out[name] = Channel(ch.t_ns, ch.values[:, j] * c.scale, unit=c.unit or ch.unit,
                            source=f"{c.channel}[{ch.fields[j]}]", fields=("value",), kind="command")
        gaps += _renamed_gaps(recording, c.channel, name)
        roles[name] = c.channel
    positions: dict[int, Channel] = {}
    for f in m.frames:
        where = f"[frame.{f.index}]"
        base = f"frame/{f.index}"
        if f.channel or f.columns:
            if f.channel:
                ch = _channel(recording, f.channel, where)
                src_gaps = recording.gaps_of(f.channel)
                src = f.channel
            else:
                ch, src_gaps = _combined(recording, f.columns, where)
                src = ch.source
            v, pose = _frame_values(m, ch, f, src, C)
            fields = ("x", "y", "z", *_QUAT_NAMES) if pose else ("x", "y", "z")
            out[base] = Channel(ch.t_ns, v, unit="m", source=src, fields=fields,
                                kind="pose" if pose else "continuous")
            gaps += [Gap(base, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in src_gaps]
            roles[base] = src
            positions[f.index] = Channel(ch.t_ns, v[:, :3], unit="m")
        else:
            cluster = []
            for k, mk in enumerate(f.markers):
                ch = _channel(recording, mk, f"{where} markers")
                if ch.width < 3:
                    raise DataError(f"manifest {where}: marker channel {mk!r} has {ch.width} fields; need x, y, z")
                cols = [ch.fields.index(n) for n in "xyz"] if all(n in ch.fields for n in "xyz") else [0, 1, 2]
                v = ch.values[:, cols] * _position_scale(m, ch) @ C.T
                name = f"{base}/marker/{k}"
                out[name] = Channel(ch.t_ns, v, unit="m", source=mk, fields=("x", "y", "z"))
                gaps += _renamed_gaps(recording, mk, name)
                roles[name] = mk
                cluster.append(out[name])
            ref = cluster[0]
            stacked = np.stack([c.resample(ref.t_ns) for c in cluster])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all markers lost at some samples
                centroid = np.nanmean(stacked, axis=0)
            positions[f.index] = Channel(ref.t_ns, centroid, unit="m")
    for k, s in enumerate(m.sensors):
        ch = _channel(recording, s, f"sensors[{k}]")
        name = f"sensor/{k}"
        out[name] = ch
        gaps += _renamed_gaps(recording, s, name)
        roles[name] = s
    for o in m.actuator_outputs:
        where = f"[actuator_output.{o.index}]"
        ch = _channel(recording, o.channel, where)
        j = _column(ch, o.field, o.channel, where)
        name = f"actuator_output/{o.index}"
        out[name] = Channel(ch.t_ns, ch.values[:, j] * o.scale, unit=o.unit or ch.unit,
                            source=f"{o.channel}[{ch.fields[j]}]", fields=("value",))
        gaps += _renamed_gaps(recording, o.channel, name)
        roles[name] = o.channel
    for ld in m.loads:
        where = f"[load.{ld.name}]"
        if ld.channel:
            ch = _channel(recording, ld.channel, where)
            src_gaps = recording.gaps_of(ld.channel)
        else:
            ch, src_gaps = _combined(recording, ld.columns, where)
        src = ch.source if not ld.channel else ld.channel
        if ld.fields:
            cols = [_column(ch, x, src, where) for x in ld.fields]
        elif ch.width >= 3:
            cols = [0, 1, 2]
        else:
            raise DataError(f"manifest {where}: channel {src!r} has {ch.width} fields; a force needs 3")
        name = f"load/{ld.name}"
        # a force in the recording's world, turned to Z up with the poses (base frame: sensing.pipeline.workflow)
        out[name] = Channel(ch.t_ns, ch.values[:, cols] * ld.scale @ C.T, unit="N", source=src,
                            fields=("fx", "fy", "fz"))
        gaps += [Gap(name, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in src_gaps]
        roles[name] = src
    _check_lengths(m, positions)
    meta = dict(recording.metadata)
    meta["manifest"] = m.to_dict()
    meta["roles"] = roles
    meta["up_axis"] = "z"
    return Recording(out, tuple(gaps), meta)


def _check_lengths(m: Manifest, positions: Mapping[int, Channel]) -> None:
    """Median inter-frame distances against segment lengths: catches mm/m mix-ups (factor 20)."""
    lengths = m.arm.lengths_m
    if not lengths or len(positions) < 2:
        return
    idx = sorted(positions)
    for a, b in zip(idx[:-1], idx[1:]):
        pa, pb = positions[a], positions[b]
        if b > len(lengths):
            continue
        seg = float(sum(lengths[a:b]))
        pb_at_a = pb.resample(pa.t_ns)
        d = np.linalg.norm(pb_at_a - pa.values, axis=1)
        d = d[np.isfinite(d)]
        if d.size == 0:
            continue
        dist = float(np.median(d))
        ratio = dist / seg
        unit = m.units.position or "the channel's unit"
        head = (f"manifest: frames {a} and {b} are {dist:.4g} m apart (median) but segments {a + 1}..{b} are "
                f"{seg:.4g} m long ({ratio:.3g} times)")
        if ratio > 20:
            raise DataError(f"{head}: positions look like millimetres read as {unit}; set [units] position = "
                            '"mm" (or check [arm] lengths_m, in metres)')
        if ratio < 1 / 20:
            raise DataError(f"{head}: positions look like metres read as {unit}; set [units] position = "
                            '"m" (or check [arm] lengths_m, in metres)')


# ------------------------------------------------------------------------------------------------
# drafting
# ------------------------------------------------------------------------------------------------

_CMD_RE = re.compile(r"(^|[/_.\-:])(cmd|cmds|command|commands|u|goal|goals|setpoint|setpoints|target|targets|"
                     r"input|inputs|ref|reference)($|[/_.\-:\d])", re.IGNORECASE)
_OUT_RE = re.compile(r"(pressure|tendon|tension|(present|measured|actual|feedback)[/_.\-]?pos(ition)?)", re.IGNORECASE)
_CLOCK_RE = re.compile(r"(time|clock|stamp)", re.IGNORECASE)
_SENSOR_RE = re.compile(r"(sensor|kirigami|strain|flex|resist|capacit|stretch|bend|emg|voltage|raw|imu)",
                        re.IGNORECASE)
_FORCE_RE = re.compile(r"(wrench|force|ft_|/ft|load_cell|loadcell)", re.IGNORECASE)
_BASE_RE = re.compile(r"(base|world|origin|root|ground)", re.IGNORECASE)
_TIP_RE = re.compile(r"(tip|end|platform|ee|effector)", re.IGNORECASE)


def _q(s: str) -> str:
    import json

    return json.dumps(s, ensure_ascii=False)


def draft_manifest(recording_or_path: Recording | str | Path) -> str:
    """A commented TOML draft guessing the roles from channel names and kinds.

    Pose channels become frames (names with base/world first, tip/end/platform last); channels of
    kind ``command`` or named like ``cmd``, ``command``, ``u``, ``goal``, ``setpoint`` become
    commands (one per field); pressures, tendon forces and measured (present/actual) positions
    become actuator outputs; force/wrench channels loads; sensor-like names sensors.  Marker channels without pose
    channels are proposed, commented out, as clusters grouped by their ``cluster:marker`` prefix.
    The draft loads as it is (:meth:`Manifest.from_toml`); the user checks and edits it.
    """
    if isinstance(recording_or_path, Recording):
        rec = recording_or_path
        origin = str(rec.metadata.get("path", "recording"))
    else:
        from sensing.io import read_recording

        rec = read_recording(recording_or_path)
        origin = str(recording_or_path)
    names = rec.names
    used: set[str] = set()
    poses = [n for n in names if rec.channels[n].kind == "pose"]
    poses.sort(key=lambda n: (0 if _BASE_RE.search(n) else 2 if _TIP_RE.search(n) else 1, n))
    used |= set(poses)
    commands = [n for n in names if n not in used and (rec.channels[n].kind == "command"
                                                       or (_CMD_RE.search(n) and not _CLOCK_RE.search(n)))]
    used |= set(commands)
    loads = [n for n in names if n not in used and _FORCE_RE.search(n) and rec.channels[n].width >= 3
             and rec.channels[n].unit in ("N", "")]
    used |= set(loads)
    outputs = [n for n in names if n not in used and _OUT_RE.search(n)]
    used |= set(outputs)
    sensors = [n for n in names if n not in used and _SENSOR_RE.search(n) and not n.startswith("markers/")]
    used |= set(sensors)
    markers = [n for n in names if n.startswith("markers/") and n not in used]
    others = [n for n in names if n not in used and n not in markers]

    lines = [
        "# softarm manifest draft: check every role below, then use it, e.g. in Python with",
        "#   sensing.io.read_recording(LOG, manifest=\"this.toml\")",
        f"# Drafted from {origin} ({len(names)} channels).",
        "# Frame 0 is the arm's base, frame j the end of segment j; commands are numbered in actuator order.",
        "",
        f"version = {MANIFEST_VERSION}",
    ]
    lines.append(f"sensors = [{', '.join(_q(s) for s in sensors)}]"
                 + ("  # soft-sensor channels, in order" if sensors else "  # add soft-sensor channels here"))
    lines.append("")
    # geometry
    pos_ch = [rec.channels[n] for n in poses]
    chords = []
    for a, b in zip(pos_ch[:-1], pos_ch[1:]):
        d = np.linalg.norm(b.resample(a.t_ns)[:, :3] - a.values[:, :3], axis=1)
        d = d[np.isfinite(d)]
        if d.size:
            chords.append(float(np.median(d)))
    lines.append("[arm]")
    if len(poses) >= 2:
        lines.append(f"n_segments = {len(poses) - 1}  # one segment between consecutive frames")
    else:
        lines.append("# n_segments = 1")
    if chords:
        lines.append(f"# lengths_m = [{', '.join(f'{c:.4g}' for c in chords)}]  # median distances between the"
                     " frames in the recording's unit; write the segments' rest lengths [m] to enable the check")
    else:
        lines.append("# lengths_m = [0.063]  # rest length of each segment [m]")
    lines.append('plane = "detect"  # or the normal of the bending plane, e.g. [0.0, 1.0, 0.0]')
    if sensors:
        lines.append("# sensor_radius_m = 0.01  # the soft sensors' distance from the backbone [m] "
                     "(softarm train-sensor)")
    lines.append("")
    units = {rec.channels[n].unit for n in poses + markers} - {""}
    lines.append("[units]")
    if units == {"m"}:
        lines.append('position = "m"  # as recorded (the reader already converted to metres)')
    elif chords and max(chords) > 5:
        lines.append('position = "mm"  # guessed: frames are more than 5 units apart')
    else:
        lines.append('position = "m"  # unit of positions as recorded: "m", "mm" or "cm"')
    up = str(rec.metadata.get("up_axis", "z"))
    lines.append(f'up_axis = "{up}"  # world axis pointing up in the recording')
    lines.append('quaternion_order = "xyzw"  # or "wxyz" for unnamed scalar-first columns')
    lines.append("")
    tcol = rec.metadata.get("time_column")
    tunit = rec.metadata.get("time_unit")
    if tcol is not None or tunit is not None:
        lines.append("[reader]")
        if isinstance(tcol, str):
            lines.append(f"time_column = {_q(tcol)}")
        if tunit:
            lines.append(f'time_unit = "{tunit}"  # detected; correct it if wrong')
        lines.append("")
    k = 0
    for n in commands:
        ch = rec.channels[n]
        for j, fld in enumerate(ch.fields):
            lines.append(f"[command.{k}]")
            lines.append(f"channel = {_q(n)}")
            if ch.width > 1:
                lines.append(f"field = {j}  # {fld}")
            lines.append(f"unit = {_q(ch.unit or 'tick')}  # native unit of the command")
            lines.append("")
            k += 1
    if not commands:
        lines += ["# [command.0]", '# channel = "..."  # the actuator command channel', "# field = 0", ""]
    for j, n in enumerate(poses):
        lines += [f"[frame.{j}]", f"channel = {_q(n)}", ""]
    if not poses and markers:
        clusters: dict[str, list[str]] = {}
        for n in markers:
            label = n[len("markers/"):]
            key = label.split(":")[0] if ":" in label else "markers"
            clusters.setdefault(key, []).append(n)
        lines.append("# Marker clusters (uncomment, order them base to tip, and give each marker's position in its")
        lines.append("# frame in metres):")
        for j, (key, ms) in enumerate(clusters.items()):
            lines.append(f"# [frame.{j}]  # cluster {key!r}")
            lines.append(f"# markers = [{', '.join(_q(x) for x in ms)}]")
            lines.append(f"# marker_positions_m = [{', '.join('[0.0, 0.0, 0.0]' for _ in ms)}]")
        lines.append("")
    k = 0
    for n in outputs:
        ch = rec.channels[n]
        low = n.lower()
        q = next((qq for key, qq in (("pressure", "pressure"), ("tendon", "tendon_force"), ("tension", "tendon_force"))
                  if key in low), "position")
        for j, fld in enumerate(ch.fields):
            lines.append(f"[actuator_output.{k}]")
            lines.append(f"channel = {_q(n)}")
            if ch.width > 1:
                lines.append(f"field = {j}  # {fld}")
            lines.append(f'quantity = "{q}"')
            if ch.unit:
                lines.append(f"unit = {_q(ch.unit)}")
            lines.append("")
            k += 1
    for n in loads:
        safe = re.sub(r"[^A-Za-z0-9_\-]+", "_", n).strip("_") or "load"
        lines += [f"[load.{safe}]", f"channel = {_q(n)}", "segment = 1  # where the force acts",
                  "arc_length_m = 0.0  # arc length on that segment [m]", ""]
    if others:
        lines.append("# Channels without a guessed role:")
        for n in others:
            ch = rec.channels[n]
            lines.append(f"#   {n}  ({ch.kind}, {ch.width} fields, {ch.unit or 'no unit'})")
    return "\n".join(lines).rstrip() + "\n"

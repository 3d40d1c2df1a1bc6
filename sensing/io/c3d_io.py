"""C3D motion-capture files -> :class:`~sensing.io.recording.Recording`.

Markers become channels ``markers/<label>`` (fields ``x, y, z``, kind ``continuous``, unit
``"m"``; each point's unit from ``POINT:UNITS`` is converted, ``mm`` -> m), occluded samples are
NaN (and, by default, exact 0, 0, 0 samples too: reason ``"zeros-as-missing"``) and listed as
gaps.  Analog channels become ``analog/<label>`` (one field ``value``, unit from
``ANALOG:UNITS`` converted to SI where it is a length, a moment or a pressure; volts stay volts).
Point samples are at ``i / POINT:RATE`` and analog samples at ``j / ANALOG:RATE`` from the first
frame of the file (t = 0); the file's first frame number is in ``metadata["first_frame"]``.

Before a file reaches ``ezc3d`` (a C++ library: a malformed file can take the whole process down
rather than raise) its header and parameter section are parsed and checked here
(:func:`inspect_c3d`): magic byte, processor type, every parameter entry inside the section and
chained contiguously, the parameters ezc3d indexes present with at least one value of the right
type, and the data section as long as the frame count implies.  Files that fail are refused with
:class:`~sysid.errors.FileFormatError`.  Files that are well formed but that ezc3d is known to
mishandle -- analog channels without ``ANALOG:SCALE`` / ``ANALOG:OFFSET`` entries for every
channel (as the ``c3d`` package writes them unless told), rotation data (``ROTATION:USED`` > 0) -- are read with the pure-Python ``c3d`` package instead.
"""

from __future__ import annotations

import struct
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from sensing.io.reader_common import check_file, file_metadata, mark_missing, si_scale, warn
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import FileFormatError

__all__ = ["read_c3d", "inspect_c3d", "C3DLayout"]

_PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}
_MAX_FRAMES_WITHOUT_DATA = 1_000_000


@dataclass(frozen=True)
class _Param:
    type: int  # -1 char, 1 byte, 2 int16, 4 float32
    dims: tuple[int, ...]
    data: bytes

    @property
    def count(self) -> int:
        n = 1
        for d in self.dims:
            n *= d
        return n


@dataclass(frozen=True)
class C3DLayout:
    """What the header and parameter section of a C3D file declare.

    Attributes
    ----------
    processor
        ``"intel"``, ``"dec"`` or ``"mips"``.
    n_points, n_analog
        ``POINT:USED`` and ``ANALOG:USED``.
    n_frames
        Number of 3D frames (``POINT:FRAMES`` if non-zero, else the header's range).
    analog_per_frame
        Analog samples per channel and frame.
    point_rate, analog_rate
        Sample rates [Hz].
    is_float
        Data stored as float32 (``POINT:SCALE`` < 0) rather than scaled int16.
    data_offset
        Byte offset of the data section.
    first_frame
        The header's first frame number (1-based).
    n_frames_declared
        The frame count the file declares (more than ``n_frames`` if the data are cut short).
    ezc3d_safe
        Whether the file may be given to ezc3d; ``ezc3d_reason`` says why not.
    params
        ``{group: {parameter: _Param}}`` raw parameters.
    """

    processor: str
    n_points: int
    n_analog: int
    n_frames: int
    analog_per_frame: int
    point_rate: float
    analog_rate: float
    is_float: bool
    data_offset: int
    first_frame: int
    n_frames_declared: int
    ezc3d_safe: bool
    ezc3d_reason: str
    params: Mapping[str, Mapping[str, _Param]] = field(repr=False)

    def strings(self, group: str, name: str) -> list[str]:
        """A character parameter as a list of stripped strings (``[]`` if absent)."""
        p = self.params.get(group, {}).get(name)
        if p is None or p.type != -1 or p.count == 0:
            return []
        if len(p.dims) <= 1:
            return [p.data.decode("latin-1").strip()]
        width = p.dims[0]
        return [p.data[i:i + width].decode("latin-1").strip() for i in range(0, len(p.data), width)]

    def numbers(self, group: str, name: str) -> list[float]:
        """A numeric parameter as a flat list (``[]`` if absent or not numeric)."""
        p = self.params.get(group, {}).get(name)
        if p is None or p.type == -1:
            return []
        return _numbers(p, self.processor)


def _numbers(p: _Param, proc: str) -> list[float]:
    n = p.count
    if p.type == 1:
        return [float(b if b < 128 else b - 256) for b in p.data[:n]]
    if p.type == 2:
        fmt = (">" if proc == "mips" else "<") + f"{n}h"
        return [float(v) for v in struct.unpack(fmt, p.data[: 2 * n])]
    if p.type == 4:
        return [_float(p.data[4 * i: 4 * i + 4], proc) for i in range(n)]
    return []


def _float(b: bytes, proc: str) -> float:
    if proc == "mips":
        return struct.unpack(">f", b)[0]
    if proc == "dec":
        # DEC (VAX F) float: swap the 16-bit halves; the exponent bias differs by 2 (factor 4)
        return struct.unpack("<f", bytes((b[2], b[3], b[0], b[1])))[0] / 4.0
    return struct.unpack("<f", b)[0]


def _fail(path: Path, what: str) -> FileFormatError:
    return FileFormatError(f"{path}: not a valid C3D file ({what}); re-export it from the capture software")


def inspect_c3d(path: str | Path) -> C3DLayout:
    """Parse and check the header and parameter section of a C3D file (no data are read).

    Raises
    ------
    FileFormatError
        If anything is malformed (the message says what).
    """
    path = check_file(path)
    size = path.stat().st_size
    if size < 512:
        raise _fail(path, f"{size} bytes, shorter than the 512-byte header")
    with open(path, "rb") as fh:
        head = fh.read(512)
        if head[1] != 0x50:
            raise _fail(path, "second byte is not the C3D key 0x50")
        pblock = head[0]
        if pblock < 2:
            raise _fail(path, f"parameter block number {pblock} < 2")
        pstart = (pblock - 1) * 512
        if pstart + 4 > size:
            raise _fail(path, "parameter section beyond the end of the file")
        fh.seek(pstart)
        phead = fh.read(4)
        proc_code = phead[3]
        if proc_code not in _PROCESSORS:
            raise _fail(path, f"processor type {proc_code} (expected 84 Intel, 85 DEC or 86 MIPS)")
        proc = _PROCESSORS[proc_code]
        nblocks = phead[2]
        if nblocks < 1:
            raise _fail(path, "parameter section has 0 blocks")
        section_end = pstart + nblocks * 512
        if section_end > size:
            raise _fail(path, f"parameter section ({nblocks} blocks) runs past the end of the file")
        fh.seek(pstart)
        section = fh.read(nblocks * 512)
    end = ">" if proc == "mips" else "<"
    words = struct.unpack(end + "12H", head[:24])
    h_analog_total, h_first, h_last = words[2], words[3], words[4]
    h_data_start = words[8]
    h_rate = _float(head[20:24], proc)
    h_scale = _float(head[12:16], proc)

    params, groups = _parse_parameters(path, section, proc, end)

    def one_int(group: str, name: str, default: int | None) -> int | None:
        p = params.get(group, {}).get(name)
        if p is None:
            return default
        if p.type not in (1, 2) or p.count < 1:
            raise _fail(path, f"{group}:{name} must hold at least one integer")
        return int(_numbers(p, proc)[0])

    def one_float(group: str, name: str, default: float | None) -> float | None:
        p = params.get(group, {}).get(name)
        if p is None:
            return default
        if p.type != 4 or p.count < 1:
            raise _fail(path, f"{group}:{name} must hold at least one float")
        v = _numbers(p, proc)[0]
        if not np.isfinite(v):
            raise _fail(path, f"{group}:{name} is not finite")
        return float(v)

    if "POINT" not in params:
        raise _fail(path, "no POINT group")
    n_points = one_int("POINT", "USED", 0) or 0
    if n_points < 0:
        n_points += 65536  # stored as a signed word
    point_scale = one_float("POINT", "SCALE", h_scale)
    point_rate = one_float("POINT", "RATE", 0.0) or 0.0
    frames_p = params["POINT"].get("FRAMES")
    n_frames = 0
    if frames_p is not None:
        if frames_p.type not in (1, 2, 4) or frames_p.count < 1:
            raise _fail(path, "POINT:FRAMES must hold a number")
        n_frames = int(_numbers(frames_p, proc)[0])
        if frames_p.type == 2 and n_frames < 0:
            n_frames += 65536
    if n_frames == 0:
        n_frames = max(0, h_last - h_first + 1)
    data_start = one_int("POINT", "DATA_START", h_data_start) or h_data_start
    if data_start < 0:
        data_start += 65536
    n_analog = 0
    analog_rate = 0.0
    analog_per_frame = 0
    if "ANALOG" in params:
        n_analog = one_int("ANALOG", "USED", 0) or 0
        analog_rate = one_float("ANALOG", "RATE", 0.0) or 0.0
        gen = params["ANALOG"].get("GEN_SCALE")
        if gen is not None and (gen.type == -1 or gen.count < 1):
            raise _fail(path, "ANALOG:GEN_SCALE must hold a number")
    if n_analog < 0:
        raise _fail(path, f"ANALOG:USED = {n_analog} is negative")
    if point_rate < 0 or analog_rate < 0:
        raise _fail(path, "a negative sample rate")
    if n_points > 0 and point_rate == 0:
        point_rate = h_rate
        if not np.isfinite(point_rate) or point_rate <= 0:
            raise _fail(path, "POINT:RATE is 0 but there are points")
    if point_rate > 0:
        analog_per_frame = int(analog_rate / point_rate)
        if n_analog and abs(analog_per_frame * point_rate - analog_rate) > 1e-3 * analog_rate:
            raise _fail(path, f"ANALOG:RATE {analog_rate} is not a whole multiple of POINT:RATE {point_rate}")
    elif n_analog:
        analog_per_frame = h_analog_total // n_analog if n_analog else 0
    if n_analog and analog_per_frame < 1:
        raise _fail(path, "analog channels but no analog samples per frame")
    is_float = point_scale is not None and point_scale < 0
    word = 4 if is_float else 2
    per_frame = (4 * n_points + n_analog * analog_per_frame) * word
    data_offset = (data_start - 1) * 512
    if data_start < 2 or data_offset < section_end:
        raise _fail(path, f"DATA_START block {data_start} overlaps the header or parameters")
    if per_frame == 0 and n_frames > _MAX_FRAMES_WITHOUT_DATA:
        raise _fail(path, f"{n_frames} frames that hold no data")
    n_declared = n_frames
    if per_frame:
        # exporters that crash or cut files leave fewer frames than declared; both ezc3d and the
        # c3d package stop at the end of the file, so only complete frames are read
        n_frames = min(n_frames, max(0, (size - data_offset) // per_frame))

    reasons = []
    if n_analog:
        for name in ("SCALE", "OFFSET"):
            p = params["ANALOG"].get(name)
            have = 0 if p is None or p.type == -1 else p.count
            k = 2
            while f"{name}{k}" in params["ANALOG"]:
                have += params["ANALOG"][f"{name}{k}"].count
                k += 1
            if have < n_analog:
                reasons.append(f"ANALOG:{name} has {have} entries for {n_analog} channels")
        if "GEN_SCALE" not in params["ANALOG"]:
            reasons.append("ANALOG:GEN_SCALE is missing")
    if "ROTATION" in params:
        rot = params["ROTATION"]
        used = rot.get("USED")
        if used is None or used.type not in (1, 2) or used.count < 1 or _numbers(used, proc)[0] != 0:
            reasons.append("rotation data (ROTATION:USED is not 0)")
        elif any(p.count < 1 for k, p in rot.items() if k in ("DATA_START", "RATE", "RATIO")):
            reasons.append("an empty ROTATION parameter")
    if n_points and not params["POINT"].get("SCALE"):
        reasons.append("POINT:SCALE is missing")
    if len(groups) != len(set(groups)):
        reasons.append("repeated group ids")
    return C3DLayout(
        processor=proc, n_points=n_points, n_analog=n_analog, n_frames=n_frames,
        analog_per_frame=analog_per_frame, point_rate=float(point_rate), analog_rate=float(analog_rate),
        is_float=is_float, data_offset=data_offset, first_frame=int(h_first), n_frames_declared=int(n_declared), ezc3d_safe=not reasons,
        ezc3d_reason="; ".join(reasons), params=params,
    )


def _parse_parameters(
    path: Path, section: bytes, proc: str, end: str
) -> tuple[dict[str, dict[str, _Param]], list[int]]:
    """Walk the parameter entries; every one must lie inside the section and chain contiguously."""
    groups_by_id: dict[int, str] = {}
    pending: dict[int, dict[str, _Param]] = {}
    group_ids: list[int] = []
    pos = 4
    n = len(section)
    for _ in range(20_000):
        if pos + 2 > n:
            raise _fail(path, "parameter section ends inside an entry")
        nchar = struct.unpack("b", section[pos:pos + 1])[0]
        if nchar == 0:
            break
        gid = struct.unpack("b", section[pos + 1:pos + 2])[0]
        if gid == 0:
            raise _fail(path, "parameter entry with group id 0")
        nlen = abs(nchar)
        q = pos + 2
        if q + nlen + 2 > n:
            raise _fail(path, "parameter name runs past the section")
        name = section[q:q + nlen].decode("latin-1").strip().upper()
        q += nlen
        offset_pos = q
        offset = struct.unpack(end + "H", section[q:q + 2])[0]
        q += 2
        if gid < 0:
            if q + 1 > n:
                raise _fail(path, "group description runs past the section")
            dlen = section[q]
            q += 1 + dlen
            gid_abs = -gid
            groups_by_id[gid_abs] = name
            group_ids.append(gid_abs)
        else:
            if q + 2 > n:
                raise _fail(path, f"parameter {name} runs past the section")
            ptype = struct.unpack("b", section[q:q + 1])[0]
            if ptype not in (-1, 1, 2, 4):
                raise _fail(path, f"parameter {name} has type {ptype}")
            ndims = section[q + 1]
            q += 2
            if q + ndims > n:
                raise _fail(path, f"parameter {name} dimensions run past the section")
            dims = tuple(section[q:q + ndims]) if ndims else (1,)
            q += ndims
            count = 1
            for d in dims:
                count *= d
            nbytes = count * abs(ptype)
            if q + nbytes + 1 > n:
                raise _fail(path, f"parameter {name} data run past the section")
            data = section[q:q + nbytes]
            q += nbytes
            dlen = section[q]
            q += 1 + dlen
            pending.setdefault(gid, {})[name] = _Param(ptype, dims, data)
        if q > n:
            raise _fail(path, "a description runs past the section")
        if offset == 0:
            pos = q
            break
        nxt = offset_pos + offset
        if nxt != q:
            raise _fail(path, f"entry {name} says the next one starts at byte {nxt}, it ends at {q}")
        pos = nxt
    else:
        raise _fail(path, "more than 20000 parameter entries")
    params: dict[str, dict[str, _Param]] = {}
    for gid, plist in pending.items():
        if gid not in groups_by_id:
            raise _fail(path, f"parameters of group id {gid}, which is not defined")
        params.setdefault(groups_by_id[gid], {}).update(plist)
    for gname in groups_by_id.values():
        params.setdefault(gname, {})
    return params, group_ids


def _unique(labels: list[str], prefix: str, n: int) -> list[str]:
    out: list[str] = []
    seen: dict[str, int] = {}
    for i in range(n):
        lab = labels[i].strip() if i < len(labels) and labels[i].strip() else f"{prefix}{i}"
        if lab in seen:
            seen[lab] += 1
            lab = f"{lab}_{seen[lab]}"
        else:
            seen[lab] = 1
        out.append(lab)
    return out


def _labels(layout: C3DLayout, group: str, n: int, prefix: str) -> list[str]:
    labs = layout.strings(group, "LABELS")
    k = 2
    while f"LABELS{k}" in layout.params.get(group, {}):
        labs += layout.strings(group, f"LABELS{k}")
        k += 1
    return _unique(labs, prefix, n)


def _read_with_ezc3d(path: Path, layout: C3DLayout) -> tuple[np.ndarray, np.ndarray]:
    import ezc3d

    try:
        c = ezc3d.c3d(str(path))
    except (RuntimeError, ValueError, IndexError, TypeError, MemoryError) as err:
        raise FileFormatError(f"{path}: ezc3d could not read it ({err}); re-export the file") from err
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, n_points, n_frames)
    ana = np.asarray(c["data"]["analogs"], dtype=np.float64)  # (1, n_analog, n_samples)
    points = np.transpose(pts[:3], (2, 1, 0)) if pts.size else np.zeros((0, layout.n_points, 3))
    analogs = ana[0].T if ana.size else np.zeros((0, layout.n_analog))
    return points, analogs


def _read_with_c3d(path: Path, layout: C3DLayout) -> tuple[np.ndarray, np.ndarray]:
    import c3d

    frames_p, frames_a = [], []
    try:
        with open(path, "rb") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = c3d.Reader(fh)
            for _, p, a in reader.read_frames(copy=True):
                if len(frames_p) >= layout.n_frames:
                    break
                xyz = np.array(p[:, :3], dtype=np.float64)
                xyz[p[:, 3] < 0] = np.nan  # residual -1: invalid sample
                frames_p.append(xyz)
                frames_a.append(np.asarray(a, dtype=np.float64).reshape(layout.n_analog, -1).T
                                if layout.n_analog else np.zeros((0, 0)))
    except (ValueError, KeyError, IndexError, TypeError, struct.error, AttributeError, OverflowError,
            ZeroDivisionError, EOFError, OSError, AssertionError, MemoryError) as err:
        # the c3d package checks header/parameter consistency with assert statements
        raise FileFormatError(f"{path}: the c3d package could not read it ({err}); re-export the file") from err
    points = np.stack(frames_p) if frames_p else np.zeros((0, layout.n_points, 3))
    if layout.n_analog and frames_a:
        analogs = np.concatenate(frames_a, axis=0)
    else:
        analogs = np.zeros((0, layout.n_analog))
    return points, analogs


def read_c3d(
    path: str | Path,
    *,
    zeros_as_missing: bool = True,
    point_unit: str | None = None,
    backend: Literal["auto", "ezc3d", "c3d"] = "auto",
) -> Recording:
    """Read markers and analog channels of a C3D file (conventions in the module docstring).

    Parameters
    ----------
    path
        The ``.c3d`` file.
    zeros_as_missing
        Take exact 0, 0, 0 marker samples as lost (gap reason ``"zeros-as-missing"``).
    point_unit
        Unit of the point coordinates when ``POINT:UNITS`` is absent or wrong (``"mm"``, ``"m"``).
    backend
        ``"auto"`` (ezc3d when installed and the file is safe for it, else ``c3d``), ``"ezc3d"``
        or ``"c3d"``.  ``"ezc3d"`` on a file ezc3d would mishandle raises instead of crashing.

    Returns
    -------
    Recording
        ``markers/<label>`` [m] and ``analog/<label>`` channels; ``metadata`` holds
        ``point_rate``, ``analog_rate``, ``first_frame``, ``backend``, ``sha256``.
    """
    path = check_file(path)
    if backend not in ("auto", "ezc3d", "c3d"):
        raise FileFormatError(f"backend must be 'auto', 'ezc3d' or 'c3d', got {backend!r}")
    layout = inspect_c3d(path)
    meta = file_metadata(path, "c3d")
    if layout.n_frames < layout.n_frames_declared:
        warn(meta, f"{path.name}: declares {layout.n_frames_declared} frames but holds data for "
                   f"{layout.n_frames}; reading those")
    use = backend
    if backend == "auto":
        try:
            import ezc3d  # noqa: F401
            have_ezc3d = True
        except ImportError:
            have_ezc3d = False
        use = "ezc3d" if have_ezc3d and layout.ezc3d_safe else "c3d"
        if have_ezc3d and not layout.ezc3d_safe:
            meta["warnings"].append(f"read with the c3d package instead of ezc3d: {layout.ezc3d_reason}")
    elif backend == "ezc3d" and not layout.ezc3d_safe:
        raise FileFormatError(
            f"{path}: ezc3d cannot read this file safely ({layout.ezc3d_reason}); use backend='c3d'"
        )
    if layout.n_frames == 0:
        points, analogs = np.zeros((0, layout.n_points, 3)), np.zeros((0, layout.n_analog))
    else:
        points, analogs = (_read_with_ezc3d if use == "ezc3d" else _read_with_c3d)(path, layout)
    meta.update(backend=use, point_rate=layout.point_rate, analog_rate=layout.analog_rate,
                first_frame=layout.first_frame, processor=layout.processor)
    labels = _labels(layout, "POINT", layout.n_points, "point")
    units = layout.strings("POINT", "UNITS")
    if point_unit is not None:
        units = [point_unit]
    if not units:
        units = ["mm"]
        meta["warnings"].append("POINT:UNITS is absent; points read as mm (pass point_unit= to override)")
    chans: dict[str, Channel] = {}
    gaps: list[Gap] = []
    types: dict[str, str] = {}
    n_fr = points.shape[0]
    t_pts = np.round(np.arange(n_fr) * (1e9 / layout.point_rate)).astype(np.int64) if n_fr else \
        np.zeros(0, dtype=np.int64)
    for i, lab in enumerate(labels):
        if i >= points.shape[1]:
            break
        unit = units[i] if len(units) == len(labels) else units[0]
        scale, si = si_scale(unit)
        if si != "m":
            warn(meta, f"{path.name}: point {lab!r} has unit {unit!r}, not a length; kept as recorded")
        xyz = points[:, i, :] * scale
        name = f"markers/{lab}"
        xyz, g = mark_missing(name, t_pts, xyz, zeros=zeros_as_missing)
        gaps += g
        chans[name] = Channel(t_pts, xyz, unit=si, source=f"{path.name}:POINT:{lab}", fields=("x", "y", "z"))
        types[name] = "c3d point"
    if layout.n_analog and analogs.size:
        alabels = _labels(layout, "ANALOG", layout.n_analog, "channel")
        aunits = layout.strings("ANALOG", "UNITS")
        rate = layout.analog_rate or layout.point_rate * layout.analog_per_frame
        t_an = np.round(np.arange(analogs.shape[0]) * (1e9 / rate)).astype(np.int64)
        for i, lab in enumerate(alabels):
            if i >= analogs.shape[1]:
                break
            unit = aunits[i] if i < len(aunits) else ""
            scale, si = si_scale(unit)
            name = f"analog/{lab}"
            v, g = mark_missing(name, t_an, analogs[:, i:i + 1] * scale, zeros=False)
            gaps += g
            chans[name] = Channel(t_an, v, unit=si, source=f"{path.name}:ANALOG:{lab}", fields=("value",))
            types[name] = "c3d analog"
    meta["channel_types"] = types
    return Recording(chans, tuple(gaps), meta)

"""ROS 2 and JSON MCAP recordings: read into a :class:`~sensing.io.recording.Recording`, write from one.

Reading (:func:`read_mcap`)
---------------------------
One linear (non-seeking) pass over the file decodes every chunk; messages are decoded per chunk and
channel in vectorised batches and assembled once at the end.  Channel names follow one fixed
convention:

- ``tf2_msgs/msg/TFMessage``, ``geometry_msgs/msg/TransformStamped``: one channel per child frame,
  ``{topic}/{child_frame_id}``, kind ``pose``, fields ``x y z qx qy qz qw``, unit ``m``;
- ``geometry_msgs/msg/PoseStamped``: ``{topic}``, kind ``pose`` (same fields);
- ``geometry_msgs/msg/PoseArray``: ``{topic}/{i}`` per array index, kind ``pose``;
- ``std_msgs/msg/Float64MultiArray`` / ``Float32MultiArray``: ``{topic}``, kind ``continuous``,
  fields ``c0 .. ck`` or the layout's labels (one dimension labelled ``"a,b,c"``, or one
  size-1 dimension per value);
- ``std_msgs/msg/Float64`` / ``Float32``: ``{topic}``, field ``data``;
- ``sensor_msgs/msg/JointState``: ``{topic}/position``, ``/velocity``, ``/effort`` (non-empty
  arrays only), fields = joint names;
- ``geometry_msgs/msg/WrenchStamped``: ``{topic}``, fields ``fx fy fz tx ty tz``, unit ``N, N m``;
- JSON channels (``message_encoding="json"``): ``{topic}``, its numeric fields, nested keys joined
  with ``.``;
- any other ROS 2 type (decoded with its embedded schema): ``{topic}`` with its numeric fields
  flattened the same way; service events ``pkg/srv/Type_Event`` included.

Transform parents are in ``recording.metadata["tf_parents"][name]``, header frames of stamped types
in ``metadata["frame_ids"][name]``.  Timestamps are int64 ns: the header stamp where a message has
one (``stamps="header"``, the default; each transform's own header for TFMessage), else the MCAP
log time; ``stamps="log"`` uses log times throughout.  String fields are listed in
``metadata["text"][topic]``; every message is accounted for in ``metadata["topics"]`` (messages,
decoded, failed) and ``metadata["skipped_topics"]`` (topics that cannot be decoded, with why).

Damaged files: every message of every complete chunk is recovered (also chunks after a damaged
one, through the summary index or by scanning for chunk records), and from a cut or damaged chunk
every record before the damage: an uncompressed chunk record by record, a cut compressed one as
far as its decoder yields, checked against the chunk's message index where the file has it.  A
damaged compressed chunk, or a CRC mismatch that cannot be located, drops the whole chunk rather
than keep a wrong value.  What was lost (topics, message count and log time span, as far as the
file's index and statistics know them) or that nothing was lost (only the index or summary cut)
is said in a :class:`RecordingReadWarning` and in ``metadata["warnings"]``.  Only a file from which
nothing can be recovered raises :class:`~sysid.errors.FileFormatError`.  NaN and inf values become NaN and
are listed as :class:`~sensing.io.recording.Gap` (reason ``"nan"``); out-of-order stamps are sorted
and duplicated stamps reported (reason ``"duplicate stamp"``).

Writing (:func:`write_mcap`, :class:`McapRecordingWriter`)
-----------------------------------------------------------
Pose channels named ``{topic}/{child}`` whose source is a ``/tf``-like topic become one
``TFMessage`` per stamp on that topic; other pose channels ``PoseStamped``; everything else
``Float64MultiArray`` (field names in the layout's dimension label).  ``layout`` overrides per
channel: ``"TFMessage"``, ``"PoseStamped"``, ``"Float64MultiArray"``, ``"Float32MultiArray"``,
``"JointState"``, ``"WrenchStamped"``, ``"json"``.  Units, kinds, field names, sources, frames and
non-NaN gaps travel in an MCAP metadata record (``softarm.recording``), so a file written here
reads back to the same recording.  Chunks are closed at 1 s of log time or 1 MiB, whichever comes
first (``chunk_duration_s``, ``chunk_size``), so a file cut short loses about 1 s at most.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import mmap
import struct
import warnings
import zlib
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory

from sensing.io import ros2_schemas
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, ParameterError
from sysid.fileio import atomic_write, check_writable, sha256_file

__all__ = [
    "read_mcap",
    "write_mcap",
    "mcap_summary",
    "TopicInfo",
    "McapRecordingWriter",
    "JsonDecoderFactory",
    "RecordingReadWarning",
    "LAYOUTS",
    "POSE_FIELDS",
    "WRENCH_FIELDS",
    "METADATA_RECORD",
    "JSON_SCHEMA_NAME",
]

MAGIC = b"\x89MCAP0\r\n"
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""Fields of a pose channel: position [m] then unit quaternion (x, y, z, w)."""
WRENCH_FIELDS = ("fx", "fy", "fz", "tx", "ty", "tz")
"""Fields of a wrench channel: force [N] then torque [N m]."""
LAYOUTS = ("TFMessage", "PoseStamped", "Float64MultiArray", "Float32MultiArray", "JointState",
           "WrenchStamped", "json")
"""Message layouts :func:`write_mcap` can write a channel as."""
METADATA_RECORD = "softarm.recording"
JSON_SCHEMA_NAME = "softarm.Samples"
"""Schema name of JSON channels written here (a JSON Schema of numeric-or-null fields)."""
"""Name of the MCAP metadata record holding channel units, kinds, fields, frames and gaps."""

_TEXT_LIMIT = 1000  # text rows listed per topic; the rest are counted in "omitted"
_ARRAY_LIMIT = 256  # generic decoding: longer numeric arrays are listed, not expanded to columns
_TEMPLATE_LIMIT = 8  # distinct layouts matched vectorised per batch before going per message
_BATCH = 8192  # unchunked messages per batch

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX = 0x07, 0x08
_OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x0B, 0x0C, 0x0F
_FOOTER_LEN = 1 + 8 + 20
_INFLATE_STEP = 1 << 14  # compressed bytes per decoder call when a damaged chunk is decoded as a stream


class RecordingReadWarning(UserWarning):
    """Something in a recording file was damaged, undecodable or suspicious; it says what was lost."""


class _Corrupt(Exception):
    """Bytes that do not parse (internal; the message says where and what)."""


# errors third-party decompressors raise on damaged input
def _decompress_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [ValueError, RuntimeError, OverflowError, MemoryError]
    with contextlib.suppress(ImportError):
        import zstandard

        errs.append(zstandard.ZstdError)
    return tuple(errs)


# ----------------------------------------------------------------------------------- bounded reader
class _Rd:
    """Little-endian reader over ``buf[pos:end]`` that raises :class:`_Corrupt` past the end."""

    __slots__ = ("b", "p", "e")

    def __init__(self, b: Any, p: int, e: int) -> None:
        self.b, self.p, self.e = b, p, e

    def take(self, n: int) -> int:
        if n < 0 or self.p + n > self.e:
            raise _Corrupt(f"a field of {n} bytes runs past the end of its record")
        p = self.p
        self.p = p + n
        return p

    def u16(self) -> int:
        return struct.unpack_from("<H", self.b, self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.b, self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.b, self.take(8))[0]

    def string(self) -> str:
        n = self.u32()
        p = self.take(n)
        try:
            return bytes(self.b[p:p + n]).decode("utf-8")
        except UnicodeDecodeError as err:
            raise _Corrupt("a string is not valid UTF-8") from err

    def blob32(self) -> tuple[int, int]:
        n = self.u32()
        return self.take(n), n

    def blob64(self) -> tuple[int, int]:
        n = self.u64()
        return self.take(n), n

    def str_map(self) -> dict[str, str]:
        p, n = self.blob32()
        inner = _Rd(self.b, p, p + n)
        out: dict[str, str] = {}
        while inner.p < inner.e:
            k = inner.string()
            out[k] = inner.string()
        return out

    def u16_u64_map(self) -> dict[int, int]:
        p, n = self.blob32()
        inner = _Rd(self.b, p, p + n)
        out: dict[int, int] = {}
        while inner.p < inner.e:
            k = inner.u16()
            out[k] = inner.u64()
        return out


@dataclass(frozen=True)
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class _Chan:
    id: int
    schema_id: int
    topic: str
    encoding: str


# ----------------------------------------------------------------------------------- file sniffing
def _describe(head: bytes) -> str:
    """What a file that is not an MCAP looks like, from its first bytes."""
    if not head:
        return "an empty file"
    known = [
        (b"SQLite format 3\x00", "a SQLite database (a rosbag2 .db3 bag? read it with sensing.io.db3.read_rosbag2)"),
        (b"#ROSBAG", "a ROS 1 bag; convert it to MCAP first (e.g. `mcap convert in.bag out.mcap`)"),
        (b"\x28\xb5\x2f\xfd", "zstd-compressed data; decompress it first"),
        (b"\x1f\x8b", "gzip-compressed data; decompress it first"),
        (b"PK\x03\x04", "a zip archive; extract it first"),
        (b"PAR1", "a Parquet table; read it with the table readers"),
        (b"\x89HDF", "an HDF5 file"),
        (b"%PDF", "a PDF document"),
        (b"\x89PNG", "a PNG image"),
        (b"\x89MCAP", "an MCAP file of an unsupported format version"),
    ]
    for prefix, what in known:
        if head.startswith(prefix):
            return what
    if len(head) >= 2 and head[1] == 0x50 and 1 <= head[0] <= 64:
        return "a C3D motion-capture file; read it with the C3D reader"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(ch.isprintable() or ch in "\r\n\t" for ch in text):
        first = text.splitlines()[0][:40] if text.splitlines() else ""
        if text.lstrip().startswith(("{", "[")):
            return f"JSON text ({first!r})"
        if "," in text or ";" in text or "\t" in text:
            return f"text, probably CSV ({first!r}); read it with the table readers"
        return f"a text file ({first!r})"
    return "binary data starting " + head[:8].hex(" ")


def _not_mcap(path: Path, head: bytes) -> FileFormatError:
    return FileFormatError(
        f"{path} is not an MCAP file: it looks like {_describe(head)}; an MCAP file starts with the "
        "bytes 89 4D 43 41 50 30 0D 0A"
    )


# ----------------------------------------------------------------------------------- CDR templates
@dataclass(frozen=True)
class _Out:
    """One output channel of a message layout: where its stamp and values sit in the message."""

    name: str
    kind: str
    unit: str
    fields: tuple[str, ...]
    stamp: tuple[int, int] | None  # relative offsets of (int32 sec, uint32 nanosec)
    blocks: tuple[tuple[int, int], ...]  # (relative offset, count) of float blocks, concatenated
    frame: str | None = None  # parent / header frame
    frame_key: str | None = None  # "tf_parents" or "frame_ids"


@dataclass(frozen=True)
class _Template:
    """The layout of one CDR message, valid for every message with the same signature bytes."""

    length: int
    sig_idx: np.ndarray  # (S,) relative byte offsets that fix the layout (lengths, strings)
    sig_val: np.ndarray  # (S,) their bytes in the template message
    float_dtype: np.dtype  # float64 with the message's byte order
    float32_dtype: np.dtype
    i4: np.dtype
    u4: np.dtype
    outputs: tuple[_Out, ...]
    itemsize: int  # bytes per value (8 for float64 layouts, 4 for float32)


class _Cursor:
    """Walks one CDR message recording the bytes that fix its layout (for :class:`_Template`)."""

    __slots__ = ("b", "start", "base", "end", "pos", "le", "sig")

    def __init__(self, b: Any, start: int, length: int) -> None:
        if length < 4:
            raise _Corrupt(f"message of {length} bytes is shorter than the 4-byte CDR header")
        if b[start] != 0 or b[start + 1] not in (0, 1):
            raise _Corrupt(
                f"CDR encapsulation {bytes(b[start:start + 2]).hex()} is not plain CDR (00 00 or 00 01)"
            )
        self.b, self.start, self.end = b, start, start + length
        self.le = b[start + 1] == 1
        self.base = self.pos = start + 4
        self.sig: list[tuple[int, int]] = [(0, 2)]

    def align(self, n: int) -> None:
        self.pos += (-(self.pos - self.base)) % n

    def prim(self, size: int, count: int = 1) -> int:
        """Skip ``count`` values of ``size`` bytes (aligned); return their relative offset.

        An empty sequence is not aligned (as Fast-CDR and mcap_ros2 write it)."""
        if count == 0:
            return self.pos - self.start
        self.align(size)
        p = self.pos
        if count < 0 or p + size * count > self.end:
            raise _Corrupt("message ends inside a numeric field")
        self.pos = p + size * count
        return p - self.start

    def u32(self) -> int:
        off = self.prim(4)
        self.sig.append((off, 4))
        return struct.unpack_from("<I" if self.le else ">I", self.b, self.start + off)[0]

    def count(self, min_size: int) -> int:
        n = self.u32()
        if n * max(min_size, 1) > self.end - self.pos:
            raise _Corrupt(f"sequence length {n} exceeds the message")
        return n

    def string(self) -> str:
        n = self.u32()
        p = self.pos
        if n > self.end - p:
            raise _Corrupt(f"string length {n} exceeds the message")
        self.pos = p + n
        if n:
            self.sig.append((p - self.start, n))
        return bytes(self.b[p:p + max(n - 1, 0)]).decode("utf-8", errors="replace")

    def template(self, outputs: list[_Out], itemsize: int = 8) -> _Template:
        idx = np.concatenate([np.arange(o, o + n, dtype=np.int64) for o, n in self.sig])
        raw = np.frombuffer(bytes(self.b[self.start:self.end]), np.uint8)
        e = "<" if self.le else ">"
        return _Template(
            length=self.end - self.start, sig_idx=idx, sig_val=raw[idx].copy(),
            float_dtype=np.dtype(e + "f8"), float32_dtype=np.dtype(e + "f4"),
            i4=np.dtype(e + "i4"), u4=np.dtype(e + "u4"), outputs=tuple(outputs), itemsize=itemsize,
        )


def _header(c: _Cursor) -> tuple[tuple[int, int], str]:
    sec = c.prim(4)
    nsec = c.prim(4)
    return (sec, nsec), c.string()


def _tpl_tf(c: _Cursor, topic: str) -> _Template:
    outs = []
    for _ in range(c.count(8 + 4 + 4 + 56)):
        st, parent = _header(c)
        child = c.string()
        off = c.prim(8, 7)
        outs.append(_Out(f"{topic}/{child}", "pose", "m", POSE_FIELDS, st, ((off, 7),), parent, "tf_parents"))
    return c.template(outs)


def _tpl_transform(c: _Cursor, topic: str) -> _Template:
    st, parent = _header(c)
    child = c.string()
    off = c.prim(8, 7)
    return c.template([_Out(f"{topic}/{child}", "pose", "m", POSE_FIELDS, st, ((off, 7),), parent, "tf_parents")])


def _tpl_pose(c: _Cursor, topic: str) -> _Template:
    st, frame = _header(c)
    off = c.prim(8, 7)
    return c.template([_Out(topic, "pose", "m", POSE_FIELDS, st, ((off, 7),), frame, "frame_ids")])


def _tpl_pose_array(c: _Cursor, topic: str) -> _Template:
    st, frame = _header(c)
    outs = []
    for i in range(c.count(56)):
        off = c.prim(8, 7)
        outs.append(_Out(f"{topic}/{i}", "pose", "m", POSE_FIELDS, st, ((off, 7),), frame, "frame_ids"))
    return c.template(outs)


def _tpl_wrench(c: _Cursor, topic: str) -> _Template:
    st, frame = _header(c)
    off = c.prim(8, 6)
    return c.template([_Out(topic, "continuous", "N, N m", WRENCH_FIELDS, st, ((off, 6),), frame, "frame_ids")])


def _multiarray_fields(labels: list[str], sizes: list[int], k: int) -> tuple[str, ...]:
    if len(labels) == 1:
        names = [s.strip() for s in labels[0].split(",")]
        if len(names) == k and all(names) and len(set(names)) == k:
            return tuple(names)
    if len(labels) == k and all(s == 1 for s in sizes) and all(labels) and len(set(labels)) == k:
        return tuple(labels)
    return tuple(f"c{i}" for i in range(k))


def _tpl_multiarray(itemsize: int) -> Callable[[_Cursor, str], _Template]:
    def parse(c: _Cursor, topic: str) -> _Template:
        labels, sizes = [], []
        for _ in range(c.count(12)):
            labels.append(c.string())
            sizes.append(c.u32())
            c.u32()
        c.prim(4)  # data_offset
        k = c.count(itemsize)
        off = c.prim(itemsize, k)
        fields = _multiarray_fields(labels, sizes, k)
        return c.template([_Out(topic, "continuous", "", fields, None, ((off, k),))], itemsize)

    return parse


def _tpl_scalar(itemsize: int) -> Callable[[_Cursor, str], _Template]:
    def parse(c: _Cursor, topic: str) -> _Template:
        off = c.prim(itemsize, 1)
        return c.template([_Out(topic, "continuous", "", ("data",), None, ((off, 1),))], itemsize)

    return parse


_JOINT_UNITS = {"position": "rad or m", "velocity": "rad/s or m/s", "effort": "N m or N"}


def _tpl_joint_state(c: _Cursor, topic: str) -> _Template:
    st, frame = _header(c)
    names = [c.string() for _ in range(c.count(4))]
    outs = []
    for part in ("position", "velocity", "effort"):
        k = c.count(8)
        off = c.prim(8, k)
        if k:
            fields = tuple(names) if len(names) == k and len(set(names)) == k and all(names) else tuple(
                f"c{i}" for i in range(k))
            outs.append(_Out(f"{topic}/{part}", "continuous", _JOINT_UNITS[part], fields, st, ((off, k),),
                             frame, "frame_ids"))
    return c.template(outs)


_FAST: dict[str, Callable[[_Cursor, str], _Template]] = {
    "tf2_msgs/msg/TFMessage": _tpl_tf,
    "geometry_msgs/msg/TransformStamped": _tpl_transform,
    "geometry_msgs/msg/PoseStamped": _tpl_pose,
    "geometry_msgs/msg/PoseArray": _tpl_pose_array,
    "geometry_msgs/msg/WrenchStamped": _tpl_wrench,
    "std_msgs/msg/Float64MultiArray": _tpl_multiarray(8),
    "std_msgs/msg/Float32MultiArray": _tpl_multiarray(4),
    "std_msgs/msg/Float64": _tpl_scalar(8),
    "std_msgs/msg/Float32": _tpl_scalar(4),
    "sensor_msgs/msg/JointState": _tpl_joint_state,
}


def _gather(arr: np.ndarray, starts: np.ndarray, off: int, count: int, dtype: np.dtype) -> np.ndarray:
    """``(n, count)`` values of ``dtype`` at ``starts + off`` in the byte array ``arr``."""
    size = dtype.itemsize * count
    idx = (starts + off)[:, None] + np.arange(size, dtype=np.int64)
    return arr[idx].view(dtype).reshape(starts.size, count)


# ----------------------------------------------------------------------------------- assembly
class _OutBuf:
    """Samples of one output channel, collected as arrays and joined once at the end."""

    __slots__ = ("kind", "unit", "source", "parts")

    def __init__(self, kind: str, unit: str, source: str) -> None:
        self.kind, self.unit, self.source = kind, unit, source
        self.parts: dict[tuple[str, ...], tuple[list[np.ndarray], list[np.ndarray]]] = {}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of every run of True."""
    if not mask.any():
        return []
    m = np.concatenate(([0], mask.astype(np.int8), [0]))
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


class _Assembler:
    """Collects decoded samples of one or several files and builds the :class:`Recording`."""

    def __init__(self, stamps: str, on_error: str, topics: Iterable[str] | None) -> None:
        if stamps not in ("header", "log"):
            raise ParameterError(f"stamps must be 'header' or 'log', got {stamps!r}")
        if on_error not in ("warn", "raise", "ignore"):
            raise ParameterError(f"on_error must be 'warn', 'raise' or 'ignore', got {on_error!r}")
        self.stamps, self.on_error = stamps, on_error
        self.wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        self.outs: dict[str, _OutBuf] = {}
        self.keyed: dict[str, tuple[str, list[int], list[dict[str, float]]]] = {}
        self.text: dict[str, dict[str, Any]] = {}
        self.topics: dict[str, dict[str, Any]] = {}
        self.skipped: dict[str, dict[str, Any]] = {}
        self.frames: dict[str, dict[str, str]] = {"tf_parents": {}, "frame_ids": {}}
        self.warnings: list[str] = []
        self.specs: dict[str, dict[str, Any]] = {}
        self.stored_gaps: list[Gap] = []
        self.written: dict[str, str] = {}
        self.large_fields: dict[str, dict[str, str]] = {}
        self.zero_stamps: dict[str, int] = {}

    # ------------------------------------------------------------ problems
    def problem(self, msg: str) -> None:
        """Damaged or undecodable data: raise (on_error="raise") or record a warning."""
        if self.on_error == "raise":
            raise FileFormatError(msg + "; pass on_error='warn' to read what can be recovered")
        self.warnings.append(msg)

    def note(self, msg: str) -> None:
        """A property of the data worth a warning (sorted stamps, duplicates); never raises."""
        self.warnings.append(msg)

    # ------------------------------------------------------------ topics
    def topic(self, topic: str, type_name: str, encoding: str) -> dict[str, Any]:
        info = self.topics.get(topic)
        if info is None:
            info = self.topics[topic] = {"type": type_name, "encoding": encoding, "messages": 0,
                                         "decoded": 0, "failed": 0, "selected": self.selected(topic)}
        return info

    def selected(self, topic: str) -> bool:
        return self.wanted is None or topic in self.wanted

    def skip(self, topic: str, type_name: str, encoding: str, reason: str) -> None:
        info = self.topic(topic, type_name, encoding)
        info["skipped"] = reason
        if topic not in self.skipped:
            self.skipped[topic] = {"type": type_name, "encoding": encoding, "messages": 0, "reason": reason}

    def count(self, topic: str, n: int) -> None:
        self.topics[topic]["messages"] += n
        if topic in self.skipped:
            self.skipped[topic]["messages"] += n

    def failed(self, topic: str, n: int, why: str) -> None:
        info = self.topics[topic]
        info["failed"] += n
        info.setdefault("first_failure", why)

    # ------------------------------------------------------------ samples
    def add(self, name: str, kind: str, unit: str, source: str, fields: tuple[str, ...],
            t: np.ndarray, v: np.ndarray) -> None:
        ob = self.outs.get(name)
        if ob is None:
            ob = self.outs[name] = _OutBuf(kind, unit, source)
        tl, vl = ob.parts.setdefault(fields, ([], []))
        tl.append(t)
        vl.append(v)

    def add_keyed(self, name: str, source: str, t: int, row: dict[str, float]) -> None:
        entry = self.keyed.get(name)
        if entry is None:
            entry = self.keyed[name] = (source, [], [])
        entry[1].append(t)
        entry[2].append(row)

    def add_text(self, topic: str, t: int, row: dict[str, str]) -> None:
        entry = self.text.setdefault(topic, {"fields": [], "t_ns": [], "values": [], "omitted": 0})
        if len(entry["t_ns"]) >= _TEXT_LIMIT:
            entry["omitted"] += 1
            return
        for k in row:
            if k not in entry["fields"]:
                entry["fields"].append(k)
        entry["t_ns"].append(int(t))
        entry["values"].append(dict(row))

    # ------------------------------------------------------------ softarm metadata record
    def apply_record(self, meta: Mapping[str, str]) -> None:
        try:
            specs = json.loads(meta.get("channels", "{}"))
            gaps = json.loads(meta.get("gaps", "[]"))
            for key in ("tf_parents", "frame_ids"):
                self.frames[key].update(json.loads(meta.get(key, "{}")))
            self.specs.update(specs)
            self.stored_gaps.extend(Gap(str(g[0]), int(g[1]), int(g[2]), int(g[3]), str(g[4])) for g in gaps)
            self.written = {k: v for k, v in meta.items() if k in ("writer", "format_version")}
        except (ValueError, TypeError, IndexError, KeyError) as err:
            self.problem(f"metadata record {METADATA_RECORD!r} is unreadable ({err}); channel units "
                         "and kinds fall back to the defaults")

    # ------------------------------------------------------------ finish
    def _channel(self, name: str, ob: _OutBuf, gaps: list[Gap]) -> Channel:
        if len(ob.parts) == 1:
            fields, (tl, vl) = next(iter(ob.parts.items()))
            t = np.concatenate(tl) if len(tl) > 1 else tl[0]
            v = np.concatenate(vl) if len(vl) > 1 else vl[0]
            absent = None
        else:
            fields_u: list[str] = []
            for f in ob.parts:
                fields_u.extend(x for x in f if x not in fields_u)
            n = sum(sum(a.size for a in tl) for tl, _ in ob.parts.values())
            t = np.empty(n, np.int64)
            v = np.full((n, len(fields_u)), np.nan)
            absent = np.zeros(n, bool)
            i = 0
            for f, (tl, vl) in ob.parts.items():
                cols = [fields_u.index(x) for x in f]
                for tp, vp in zip(tl, vl):
                    m = tp.size
                    t[i:i + m] = tp
                    v[i:i + m][:, cols] = vp
                    absent[i:i + m] = len(f) < len(fields_u)
                    i += m
            fields = tuple(fields_u)
            self.note(f"channel {name!r}: its field set changed between messages "
                      f"({len(ob.parts)} variants); merged over {len(fields)} fields, NaN where absent")
        ob.parts.clear()
        if self.zero_stamps.get(name):
            self.note(f"channel {name!r}: {self.zero_stamps[name]} batches of messages had all-zero header "
                      "stamps; their log times were used")
        return self._finish_arrays(name, t, v, absent, fields, ob.kind, ob.unit, ob.source, gaps)

    def _finish_arrays(self, name: str, t: np.ndarray, v: np.ndarray, absent: np.ndarray | None,
                       fields: tuple[str, ...], kind: str, unit: str, source: str,
                       gaps: list[Gap]) -> Channel:
        if t.size > 1:
            d = np.diff(t)
            back = int(np.count_nonzero(d < 0))
            if back:
                order = np.argsort(t, kind="stable")
                t, v = t[order], v[order]
                if absent is not None:
                    absent = absent[order]
                self.note(f"channel {name!r}: {back} stamps went back in time; samples sorted by stamp")
            dup = np.concatenate(([False], np.diff(t) == 0))
            if dup.any():
                for i0, i1 in _runs(dup):
                    gaps.append(Gap(name, int(t[i0]), int(t[i1]), i1 - i0 + 1, "duplicate stamp"))
                self.note(f"channel {name!r}: {int(dup.sum())} samples repeat an earlier stamp "
                          "(listed as gaps 'duplicate stamp')")
        if not v.flags.writeable:
            v = v.copy()
        inf = np.isinf(v)
        if inf.any():
            v[inf] = np.nan
        bad = ~np.isfinite(v).all(axis=1) if v.size else np.zeros(t.size, bool)
        if absent is not None:
            for i0, i1 in _runs(absent & bad):
                gaps.append(Gap(name, int(t[i0]), int(t[i1]), i1 - i0 + 1, "field absent"))
            bad &= ~absent
        for i0, i1 in _runs(bad):
            gaps.append(Gap(name, int(t[i0]), int(t[i1]), i1 - i0 + 1, "nan"))
        return Channel(t, v, unit=unit, source=source, fields=fields, kind=kind)  # type: ignore[arg-type]

    def _keyed_channel(self, name: str, source: str, ts: list[int], rows: list[dict[str, float]],
                       gaps: list[Gap]) -> Channel:
        fields: dict[str, int] = {}
        for r in rows:
            for k in r:
                if k not in fields:
                    fields[k] = len(fields)
        v = np.full((len(rows), len(fields)), np.nan)
        absent = np.zeros(len(rows), bool)
        for i, r in enumerate(rows):
            if len(r) < len(fields):
                absent[i] = True
            for k, x in r.items():
                v[i, fields[k]] = x
        t = np.asarray(ts, dtype=np.int64)
        return self._finish_arrays(name, t, v, absent if absent.any() else None, tuple(fields),
                                   "continuous", "", source, gaps)

    def finish(self, metadata: dict[str, Any]) -> Recording:
        if self.wanted is not None:
            missing = sorted(self.wanted - set(self.topics))
            if missing:
                raise DataError(
                    f"topic(s) {', '.join(missing)} not in the recording; available: "
                    f"{', '.join(sorted(self.topics)) or '(none)'}"
                )
        gaps: list[Gap] = []
        channels: dict[str, Channel] = {}
        for name in list(self.outs):
            channels[name] = self._channel(name, self.outs.pop(name), gaps)
        for name in list(self.keyed):
            source, ts, rows = self.keyed.pop(name)
            if name in channels:
                name = f"{name}#generic"
            channels[name] = self._keyed_channel(name, source, ts, rows, gaps)
        for name, spec in self.specs.items():
            if not isinstance(spec, dict) or not self.selected(str(spec.get("topic", name))):
                continue
            fields = tuple(str(f) for f in spec.get("fields", ()))
            kind = spec.get("kind", "continuous")
            if kind not in ("continuous", "command", "orientation", "pose", "event"):
                continue
            ch = channels.get(name)
            if ch is None:
                if str(spec.get("topic", name)) in self.topics:  # declared, but no sample was recorded
                    channels[name] = Channel(np.zeros(0, np.int64), np.zeros((0, len(fields))),
                                             unit=str(spec.get("unit", "")), source=str(spec.get("source", "")),
                                             fields=fields, kind=kind)
            elif ch.width == len(fields):
                channels[name] = replace(ch, unit=str(spec.get("unit", ch.unit)),
                                         source=str(spec.get("source", ch.source)), fields=fields, kind=kind)
        gaps.extend(g for g in self.stored_gaps if g.channel in channels)
        by_topic: dict[str, list[str]] = {}
        for name, ch in channels.items():
            by_topic.setdefault(ch.source, []).append(name)
        for topic, sk in self.skipped.items():
            if sk["messages"] and self.selected(topic):
                self.problem(f"topic {topic!r} ({sk['type'] or 'no schema'}, {sk['encoding']!r}): "
                             f"{sk['messages']} messages skipped: {sk['reason']}")
        for topic, info in self.topics.items():
            info["channels"] = sorted(by_topic.get(topic, []))
            if topic in self.text:
                info["text_fields"] = list(self.text[topic]["fields"])
            if topic in self.large_fields:
                info["unexpanded_arrays"] = self.large_fields[topic]
            if info["failed"]:
                self.problem(f"topic {topic!r}: {info['failed']} of {info['messages']} messages could not "
                             f"be decoded (first: {info.get('first_failure')}); they are missing")
        tf_parents = {k: v for k, v in self.frames["tf_parents"].items() if k in channels}
        frame_ids = {k: v for k, v in self.frames["frame_ids"].items() if k in channels}
        metadata.update({
            "stamps": self.stamps,
            "message_count": sum(i["messages"] for i in self.topics.values()),
            "topics": self.topics,
            "skipped_topics": self.skipped,
            "tf_parents": tf_parents,
            "frame_ids": frame_ids,
            "text": self.text,
            "warnings": list(self.warnings),
        })
        if self.written:
            metadata["written_by"] = self.written
        if self.on_error == "warn":
            for w in self.warnings:
                warnings.warn(w, RecordingReadWarning, stacklevel=3)
        gaps.sort(key=lambda g: (g.channel, g.start_ns))
        return Recording(channels, tuple(gaps), metadata)


# ----------------------------------------------------------------------------------- decoders
class _Decoder(ABC):
    """Turns batches of one MCAP channel's messages into samples."""

    def __init__(self, topic: str, type_name: str, asm: _Assembler) -> None:
        self.topic, self.type_name, self.asm = topic, type_name, asm

    @abstractmethod
    def decode(self, b: Any, arr: np.ndarray, starts: np.ndarray, lens: np.ndarray, logs: np.ndarray) -> None:
        """Decode the messages ``b[starts[i]:starts[i] + lens[i]]`` logged at ``logs[i]`` [ns]."""


class _TemplateDecoder(_Decoder):
    """Vectorised CDR decoding of the known types: one template per distinct layout in a batch."""

    def __init__(self, topic: str, type_name: str, asm: _Assembler,
                 parse: Callable[[_Cursor, str], _Template]) -> None:
        super().__init__(topic, type_name, asm)
        self.parse = parse

    def decode(self, b: Any, arr: np.ndarray, starts: np.ndarray, lens: np.ndarray, logs: np.ndarray) -> None:
        remaining = np.arange(starts.size)
        used = 0
        ok = 0
        pieces: dict[tuple[str, tuple[str, ...]], list[tuple[np.ndarray, np.ndarray, np.ndarray, _Out]]] = {}
        while remaining.size:
            i0 = int(remaining[0])
            try:
                tpl = self.parse(_Cursor(b, int(starts[i0]), int(lens[i0])), self.topic)
            except _Corrupt as err:
                self.asm.failed(self.topic, 1, str(err))
                remaining = remaining[1:]
                continue
            if used < _TEMPLATE_LIMIT:
                cand = remaining[lens[remaining] == tpl.length]
                got = arr[starts[cand][:, None] + tpl.sig_idx]
                grp = cand[np.all(got == tpl.sig_val, axis=1)]
                remaining = remaining[~np.isin(remaining, grp, assume_unique=True)]
            else:
                grp = remaining[:1]
                remaining = remaining[1:]
            used += 1
            for o, t, v in self._values(tpl, arr, starts[grp], logs[grp]):
                pieces.setdefault((o.name, o.fields), []).append((grp, t, v, o))
            ok += grp.size
        for (name, fields), items in pieces.items():
            o = items[0][3]
            if len(items) == 1:
                t, v = items[0][1], items[0][2]
            else:  # several layouts in one batch: back to message order
                idx = np.concatenate([it[0] for it in items])
                order = np.argsort(idx, kind="stable")
                t = np.concatenate([it[1] for it in items])[order]
                v = np.concatenate([it[2] for it in items])[order]
            self.asm.add(name, o.kind, o.unit, self.topic, fields, t, v)
            if o.frame_key is not None and o.frame is not None:
                self.asm.frames[o.frame_key][name] = o.frame
        self.asm.topics[self.topic]["decoded"] += ok

    def _values(self, tpl: _Template, arr: np.ndarray, st: np.ndarray,
                lg: np.ndarray) -> list[tuple[_Out, np.ndarray, np.ndarray]]:
        """(output, t_ns (n,), values (n, k)) of every output of a group sharing ``tpl``."""
        asm = self.asm
        fdt = tpl.float_dtype if tpl.itemsize == 8 else tpl.float32_dtype
        out = []
        for o in tpl.outputs:
            if len(o.blocks) == 1:
                off, k = o.blocks[0]
                v = _gather(arr, st, off, k, fdt).astype(np.float64)
            else:
                v = np.concatenate([_gather(arr, st, off, k, fdt) for off, k in o.blocks], axis=1).astype(np.float64)
            t = lg
            if o.stamp is not None and asm.stamps == "header":
                sec = _gather(arr, st, o.stamp[0], 1, tpl.i4)[:, 0].astype(np.int64)
                nsec = _gather(arr, st, o.stamp[1], 1, tpl.u4)[:, 0].astype(np.int64)
                if np.any(sec) or np.any(nsec):
                    t = sec * 1_000_000_000 + nsec
                else:
                    asm.zero_stamps[o.name] = asm.zero_stamps.get(o.name, 0) + 1
            out.append((o, t, v))
        return out


_STAMP_KEYS = (("header.stamp.sec", "header.stamp.nanosec"), ("header.stamp.sec", "header.stamp.nsec"),
               ("stamp.sec", "stamp.nanosec"), ("info.stamp.sec", "info.stamp.nanosec"),
               ("timestamp.sec", "timestamp.nsec"), ("timestamp.sec", "timestamp.nanosec"))


def _flatten(obj: Any, prefix: str, num: dict[str, float], txt: dict[str, str],
             large: dict[str, str], depth: int = 0) -> None:
    """Numeric leaves -> ``num``, strings -> ``txt`` (keys joined with ``.``)."""
    if depth > 32:
        txt[prefix] = "(nested too deep)"
        return
    if isinstance(obj, bool):
        num[prefix] = float(obj)
    elif isinstance(obj, int):
        num[prefix] = float(obj)
    elif isinstance(obj, float):
        num[prefix] = obj
    elif obj is None:
        num[prefix] = math.nan
    elif isinstance(obj, str):
        txt[prefix] = obj
    elif isinstance(obj, (bytes, bytearray, array, list, tuple)):
        if len(obj) > _ARRAY_LIMIT:
            large[prefix] = f"array of {len(obj)} elements"
            return
        for i, x in enumerate(obj):
            _flatten(x, f"{prefix}.{i}" if prefix else str(i), num, txt, large, depth + 1)
    elif isinstance(obj, dict):
        for k, x in obj.items():
            _flatten(x, f"{prefix}.{k}" if prefix else str(k), num, txt, large, depth + 1)
    elif hasattr(obj, "__slots__"):
        for k in obj.__slots__:
            _flatten(getattr(obj, k, None), f"{prefix}.{k}" if prefix else k, num, txt, large, depth + 1)
    else:
        txt[prefix] = repr(obj)


class _GenericDecoder(_Decoder):
    """Per-message decoding (mcap_ros2's CDR decoder or JSON); numeric fields become one channel."""

    def __init__(self, topic: str, type_name: str, asm: _Assembler, fn: Callable[[bytes], Any]) -> None:
        super().__init__(topic, type_name, asm)
        self.fn = fn

    def decode(self, b: Any, arr: np.ndarray, starts: np.ndarray, lens: np.ndarray, logs: np.ndarray) -> None:
        asm, topic = self.asm, self.topic
        info = asm.topics[topic]
        large = asm.large_fields.setdefault(topic, {})
        for s, n, lg in zip(starts.tolist(), lens.tolist(), logs.tolist()):
            try:
                msg = self.fn(bytes(b[s:s + n]))
            except Exception as err:  # noqa: BLE001 - third-party decoder on untrusted bytes
                asm.failed(topic, 1, f"{type(err).__name__}: {err}"[:200])
                continue
            num: dict[str, float] = {}
            txt: dict[str, str] = {}
            if isinstance(msg, (bool, int, float, str)) or msg is None:
                msg = {"value": msg}
            _flatten(msg, "", num, txt, large)
            t = lg
            for ks, kn in _STAMP_KEYS:
                if ks in num and kn in num:
                    sec, nsec = num.pop(ks), num.pop(kn)
                    if asm.stamps == "header" and math.isfinite(sec) and math.isfinite(nsec) and (sec or nsec):
                        t = int(sec) * 1_000_000_000 + int(nsec)
                    break
            frame = txt.pop("header.frame_id", None)
            if frame is not None:
                asm.frames["frame_ids"][topic] = frame
            if num:
                asm.add_keyed(topic, topic, t, num)
            if txt:
                asm.add_text(topic, t, txt)
            info["decoded"] += 1
        if not large:
            asm.large_fields.pop(topic, None)


def _json_loads(data: bytes) -> Any:
    return json.loads(data)


class JsonDecoderFactory(McapDecoderFactory):
    """Decoder factory for ``mcap.reader.make_reader``: JSON-encoded channels -> Python objects.

    Examples
    --------
    >>> from mcap.reader import make_reader  # doctest: +SKIP
    >>> reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])  # doctest: +SKIP
    """

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        """``json.loads`` for ``message_encoding == "json"``, else None."""
        return _json_loads if message_encoding == "json" else None


def _ros2_generic(schema_name: str, text: str) -> Callable[[bytes], Any]:
    """mcap_ros2's decoder for one schema (its parser's messages go to the error, not stderr)."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    sink = io.StringIO()
    with contextlib.redirect_stderr(sink):
        try:
            fn = DecoderFactory().decoder_for(
                "cdr", Schema(id=1, name=schema_name, encoding="ros2msg", data=text.encode()))
        except Exception as err:  # noqa: BLE001 - the vendored parser raises many types
            detail = sink.getvalue().strip().splitlines()
            raise DataError(f"its schema does not parse ({type(err).__name__}: {err}"
                            + (f"; {detail[-1]}" if detail else "") + ")") from err
    if fn is None:
        raise DataError("no CDR decoder for its schema")
    return fn


def _make_decoder(chan: _Chan, schema: _Schema | None, asm: _Assembler) -> _Decoder | None:
    """The decoder for a channel, or None (the topic is then recorded as skipped)."""
    type_name = schema.name if schema is not None else ""
    asm.topic(chan.topic, type_name, chan.encoding)
    if chan.encoding == "json":
        return _GenericDecoder(chan.topic, type_name or "json", asm, _json_loads)
    if chan.encoding != "cdr":
        asm.skip(chan.topic, type_name, chan.encoding,
                 f"message encoding {chan.encoding!r} is not supported (softarm reads 'cdr' and 'json')")
        return None
    if schema is None:
        asm.skip(chan.topic, "", chan.encoding, "the channel has no schema, so its CDR cannot be decoded")
        return None
    if schema.encoding == "missing":
        asm.skip(chan.topic, "", chan.encoding, f"its schema (id {schema.id}) is not in the file")
        return None
    canon = ros2_schemas.canonical_name(schema.name)
    try:
        text = schema.data.decode("utf-8")
    except UnicodeDecodeError:
        asm.skip(chan.topic, type_name, chan.encoding, "its schema text is not UTF-8")
        return None
    if schema.encoding == "ros2idl" and canon in _FAST:
        return _TemplateDecoder(chan.topic, canon, asm, _FAST[canon])
    if schema.encoding != "ros2msg":
        asm.skip(chan.topic, type_name, chan.encoding,
                 f"schema encoding {schema.encoding!r} is not supported for CDR (softarm reads 'ros2msg')")
        return None
    if canon in _FAST:
        if ros2_schemas.definition_matches(canon, text):
            return _TemplateDecoder(chan.topic, canon, asm, _FAST[canon])
        asm.note(f"topic {chan.topic!r}: its {canon} schema differs from the standard definition; "
                 "decoded field by field")
    name = canon
    parts = canon.split("/")
    if len(parts) == 3 and parts[1] == "srv" and parts[2].endswith("_Event"):
        try:
            name, text = ros2_schemas.service_event_schema(canon, text)
        except DataError as err:
            asm.skip(chan.topic, type_name, chan.encoding, str(err))
            return None
    try:
        fn = _ros2_generic(name, text)
    except DataError as err:
        asm.skip(chan.topic, type_name, chan.encoding, str(err))
        return None
    return _GenericDecoder(chan.topic, canon, asm, fn)


# ----------------------------------------------------------------------------------- the file pass
class _Sink(Protocol):
    """What a file pass delivers to (decoding for :func:`read_mcap`, counting for the summary)."""

    def channel(self, chan: _Chan, schema: _Schema | None) -> None:
        """Register a channel before its messages arrive."""

    def batch(self, cid: int, b: Any, arr: np.ndarray | None, starts: np.ndarray, lens: np.ndarray,
              logs: np.ndarray) -> None:
        """Messages of channel ``cid``: data at ``b[starts[i]:starts[i] + lens[i]]``, log times [ns]."""

    def problem(self, msg: str) -> None:
        """Something was damaged or lost."""


class _DecodeSink:
    def __init__(self, asm: _Assembler) -> None:
        self.asm = asm
        self.decoders: dict[int, _Decoder | None] = {}
        self.topic_of: dict[int, str] = {}

    def channel(self, chan: _Chan, schema: _Schema | None) -> None:
        self.topic_of[chan.id] = chan.topic
        if not self.asm.selected(chan.topic):
            self.asm.topic(chan.topic, schema.name if schema else "", chan.encoding)
            self.decoders[chan.id] = None
            return
        self.decoders[chan.id] = _make_decoder(chan, schema, self.asm)

    def batch(self, cid: int, b: Any, arr: np.ndarray | None, starts: np.ndarray, lens: np.ndarray,
              logs: np.ndarray) -> None:
        topic = self.topic_of[cid]
        self.asm.count(topic, starts.size)
        dec = self.decoders.get(cid)
        if dec is not None:
            dec.decode(b, arr if arr is not None else np.frombuffer(b, np.uint8), starts, lens, logs)

    def problem(self, msg: str) -> None:
        self.asm.problem(msg)


def _secs(t_ns: int) -> str:
    """A log time [ns] as seconds, for messages."""
    return f"{t_ns * 1e-9:.3f} s"


class _McapPass:
    """One linear pass over an MCAP file's bytes, with recovery after damage.

    A chunk whose bytes are all present and whose CRC matches is read whole.  From a damaged or
    cut chunk, the records wholly before the damage are kept: the damage is where the file ends,
    where the decompressor stops (zstd and lz4 stream decoders give the bytes decodable so far),
    or where the record framing breaks, whichever comes first; kept messages are checked
    against the chunk's message index where the file still has it.  A chunk whose records all
    parse but whose CRC does not match has a damaged byte that cannot be located: none of its
    messages is kept.
    """

    def __init__(self, path: Path, buf: Any, sink: _Sink) -> None:
        self.path, self.b, self.n, self.sink = path, buf, len(buf), sink
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Chan] = {}
        self.pos = 8
        self.messages = 0
        self.chunks = 0
        self.lost_unknown_channel = 0
        self.bad_chunks: list[str] = []
        self.statistics_count: int | None = None
        self.stat_counts: dict[int, int] = {}  # channel id -> messages, from the statistics record
        self.per_channel: dict[int, int] = {}  # channel id -> messages delivered
        self.chunk_spans: dict[int, tuple[int, int]] = {}  # chunk offset -> log time span, from the summary
        self.metadata: dict[str, dict[str, str]] = {}
        self.profile = self.library = ""
        self.compressions: set[str] = set()
        self.done_chunks: set[int] = set()
        self.footer = False
        self.data_end = False
        self.cut_op: int | None = None  # opcode of the top-level record the data stop inside
        self.cut_note: str | None = None  # what became of a chunk the data stop inside
        self.cut_short = False  # the file ends inside that chunk's records
        self.last_chunk: int | None = None  # offset of the last complete top-level chunk
        self._derr = _decompress_errors()

    # ------------------------------------------------------------ records
    def _schema(self, b: Any, p: int, e: int) -> None:
        r = _Rd(b, p, e)
        sid = r.u16()
        name = r.string()
        enc = r.string()
        q, m = r.blob32()
        if sid != 0:
            self.schemas.setdefault(sid, _Schema(sid, name, enc, bytes(b[q:q + m])))

    def _channel(self, b: Any, p: int, e: int) -> None:
        r = _Rd(b, p, e)
        cid = r.u16()
        sid = r.u16()
        topic = r.string()
        enc = r.string()
        if cid in self.channels:
            return
        chan = _Chan(cid, sid, topic, enc)
        schema = None
        if sid != 0:
            schema = self.schemas.get(sid)
            if schema is None:
                self.channels[cid] = chan
                self.sink.channel(chan, _Schema(sid, "", "missing", b""))
                return
        self.channels[cid] = chan
        self.sink.channel(chan, schema)

    def _record(self, op: int, b: Any, p: int, e: int, offset: int) -> None:
        if op == _OP_SCHEMA:
            self._schema(b, p, e)
        elif op == _OP_CHANNEL:
            self._channel(b, p, e)
        elif op == _OP_CHUNK:
            self._chunk(b, p, e, offset)
        elif op == _OP_HEADER:
            r = _Rd(b, p, e)
            self.profile = r.string()
            self.library = r.string()
        elif op == _OP_STATISTICS:
            r = _Rd(b, p, e)
            self.statistics_count = r.u64()
            with contextlib.suppress(_Corrupt):
                r.take(2 + 4 * 4 + 16)  # schema, channel, attachment, metadata, chunk counts; time span
                self.stat_counts = r.u16_u64_map()
        elif op == _OP_METADATA:
            r = _Rd(b, p, e)
            name = r.string()
            self.metadata[name] = r.str_map()
        elif op == _OP_FOOTER:
            self.footer = True
        elif op == _OP_DATA_END:
            self.data_end = True

    def _deliver(self, b: Any, arr: np.ndarray | None, cids: array, starts: array, lens: array,
                 logs: array) -> None:
        if not len(cids):
            return
        c = np.frombuffer(cids, np.uint16)
        s = np.frombuffer(starts, np.int64)
        ln = np.frombuffer(lens, np.int64)
        lg = np.frombuffer(logs, np.uint64).astype(np.int64)
        self.messages += c.size
        uniq = np.unique(c)
        if arr is None:
            arr = np.frombuffer(b, np.uint8)
        for cid in uniq.tolist():
            k = int(np.count_nonzero(c == cid)) if uniq.size > 1 else c.size
            if cid not in self.channels:
                self.lost_unknown_channel += k
                self.messages -= k
                continue
            self.per_channel[cid] = self.per_channel.get(cid, 0) + k
            m = c == cid if uniq.size > 1 else slice(None)
            self.sink.batch(cid, b, arr, s[m], ln[m], lg[m])

    def _walk(self, b: Any, start: int, end: int) -> None:
        """Top-level records of ``b[start:end]``; unchunked messages delivered per channel in batches."""
        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
        unpack_head = struct.Struct("<BQ").unpack_from
        unpack_msg = struct.Struct("<HIQ").unpack_from
        pos = start
        try:
            while pos < end:
                self.pos = pos
                if end - pos < 9:
                    self.cut_op = b[pos]
                    raise _Corrupt(f"{end - pos} stray bytes where a record should start")
                op, ln = unpack_head(b, pos)
                body = pos + 9
                if ln > end - body:
                    self.cut_op = op
                    if op == _OP_CHUNK:
                        self._deliver(b, None, cids, starts, lens, logs)
                        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
                        self.cut_note = self._chunk(b, body, end, pos, cut=True)
                        raise _Corrupt(f"the chunk at byte {pos} claims {ln} bytes but only {end - body} "
                                       "remain")
                    raise _Corrupt(f"record (opcode 0x{op:02x}) at byte {pos} claims {ln} bytes "
                                   f"but only {end - body} remain")
                rend = body + ln
                if op == _OP_MESSAGE:
                    if ln < 22:
                        raise _Corrupt(f"message record at byte {pos} is only {ln} bytes long")
                    cid, _seq, log = unpack_msg(b, body)
                    cids.append(cid)
                    starts.append(body + 22)
                    lens.append(ln - 22)
                    logs.append(log)
                    if len(cids) >= _BATCH:
                        self._deliver(b, None, cids, starts, lens, logs)
                        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
                else:
                    if op == 0:
                        raise _Corrupt(f"invalid opcode 0x00 at byte {pos}")
                    if len(cids):
                        self._deliver(b, None, cids, starts, lens, logs)
                        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
                    try:
                        self._record(op, b, body, rend, pos)
                    except (_Corrupt, struct.error) as err:  # framing intact: skip this record only
                        self.bad_chunks.append(f"record (opcode 0x{op:02x}) at byte {pos} is "
                                               f"unreadable ({err}) and was skipped")
                    if op == _OP_CHUNK:
                        self.last_chunk = pos
                    elif op == _OP_FOOTER:
                        self.pos = rend
                        return
                pos = rend
            self.pos = pos
        finally:
            self._deliver(b, None, cids, starts, lens, logs)

    def _collect(self, b: Any, end: int, offset: int) -> tuple[array, array, array, array,
                                                               list[tuple[int, int, int, int]], str | None]:
        """The records of a chunk's decompressed bytes ``b[:end]``, not yet delivered.

        Returns the messages (channel ids, data starts, data lengths, log times), the schema and
        channel records as ``(opcode, body start, body end, record start)``, and why the records
        stop before ``end`` (None if they do not).
        """
        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
        recs: list[tuple[int, int, int, int]] = []
        unpack_head = struct.Struct("<BQ").unpack_from
        unpack_msg = struct.Struct("<HIQ").unpack_from
        pos = 0
        try:
            while pos < end:
                if end - pos < 9:
                    raise _Corrupt(f"{end - pos} stray bytes where a record should start")
                op, ln = unpack_head(b, pos)
                body = pos + 9
                if ln > end - body:
                    raise _Corrupt(f"record (opcode 0x{op:02x}) at byte {pos} of its records claims {ln} "
                                   f"bytes but only {end - body} remain")
                if op == _OP_MESSAGE:
                    if ln < 22:
                        raise _Corrupt(f"message record at byte {pos} of its records is only {ln} bytes long")
                    cid, _seq, log = unpack_msg(b, body)
                    cids.append(cid)
                    starts.append(body + 22)
                    lens.append(ln - 22)
                    logs.append(log)
                elif op in (_OP_SCHEMA, _OP_CHANNEL):
                    recs.append((op, body, body + ln, pos))
                elif op == 0:
                    raise _Corrupt(f"invalid opcode 0x00 at byte {pos} of its records")
                pos = body + ln
        except (_Corrupt, struct.error) as err:
            return cids, starts, lens, logs, recs, str(err)
        return cids, starts, lens, logs, recs, None

    def _apply(self, b: Any, recs: list[tuple[int, int, int, int]], limit: int, offset: int) -> None:
        """Register the schema and channel records of a chunk that start before byte ``limit``."""
        for op, p, e, at in recs:
            if at >= limit:
                break
            try:
                self._record(op, b, p, e, at)
            except (_Corrupt, struct.error) as err:  # framing intact: skip this record only
                self.bad_chunks.append(f"record (opcode 0x{op:02x}) at byte {at} of the chunk at byte "
                                       f"{offset} is unreadable ({err}) and was skipped")

    def _inflate(self, comp: str, data: memoryview, usize: int, whole: bool) -> tuple[Any, str | None]:
        """A chunk's decompressed records and why they stop short (None if they do not).

        A damaged or cut zstd / lz4 stream yields what its decoder produced before the damage.
        """
        if comp == "":
            return data, None
        if whole:
            try:
                if comp == "zstd":
                    return self._zstd(data, usize), None
                import lz4.frame

                return lz4.frame.decompress(data), None
            except (*self._derr, _Corrupt):
                pass  # decode it again as a stream, as far as it goes
        if comp == "zstd":
            import zstandard

            dec: Any = zstandard.ZstdDecompressor().decompressobj()
        else:
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
        out: list[bytes] = []
        got = 0
        for i in range(0, len(data), _INFLATE_STEP):
            try:
                piece = dec.decompress(bytes(data[i:i + _INFLATE_STEP]))
            except (*self._derr, EOFError) as err:
                why = f"its {comp} data do not decompress past byte {i} of {len(data)} ({type(err).__name__})"
                return b"".join(out), why
            out.append(piece)
            got += len(piece)
            if got > usize or getattr(dec, "eof", False):
                break
        return b"".join(out), None

    def _index_after(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(record offsets, channel ids, log times) listed by the message index records at byte
        ``pos`` (those a writer puts after each chunk), sorted by offset; None if there are none."""
        b, n = self.b, self.n
        offs: list[np.ndarray] = []
        ids: list[np.ndarray] = []
        times: list[np.ndarray] = []
        while pos + 15 <= n and b[pos] == _OP_MESSAGE_INDEX:
            (ln,) = struct.unpack_from("<Q", b, pos + 1)
            cid, size = struct.unpack_from("<HI", b, pos + 9)
            if ln > n - pos - 9 or size != ln - 6 or size % 16:
                break
            pairs = np.frombuffer(b, "<u8", count=size // 8, offset=pos + 15).astype(np.int64).reshape(-1, 2)
            times.append(pairs[:, 0])
            offs.append(pairs[:, 1])
            ids.append(np.full(pairs.shape[0], cid, np.int64))
            pos += 9 + ln
        off = np.concatenate(offs) if offs else np.zeros(0, np.int64)
        if off.size == 0:
            return None
        order = np.argsort(off, kind="stable")
        return off[order], np.concatenate(ids)[order], np.concatenate(times)[order]

    def _lost(self, cids: np.ndarray, logs: np.ndarray) -> str:
        """'N messages (topic: k, ...) logged t0 to t1' for messages that are lost."""
        ids, counts = np.unique(cids, return_counts=True)
        parts = []
        for cid, k in zip(ids.tolist(), counts.tolist()):
            chan = self.channels.get(cid)
            parts.append(f"{chan.topic if chan else f'channel {cid}'}: {k}")
        return (f"{cids.size} messages ({', '.join(parts)}) logged {_secs(int(logs.min()))} to "
                f"{_secs(int(logs.max()))}")

    def _chunk(self, b: Any, p: int, e: int, offset: int, *, cut: bool = False,
               salvage: bool = True) -> str | None:
        """Read the chunk record ``b[p:e]`` (at file byte ``offset``) and deliver its messages.

        Parameters
        ----------
        cut
            The file ends inside the record: ``b[p:e]`` is only its beginning.
        salvage
            Keep the messages before damage; False (chunks found by scanning): a damaged chunk
            yields nothing.

        Returns
        -------
        str or None
            None for an intact chunk; else what was recovered and what was lost (also listed in
            ``bad_chunks`` unless ``cut`` or not ``salvage``).
        """
        where = f"the chunk at byte {offset}"

        def bad(note: str) -> str:
            if salvage and not cut:
                self.bad_chunks.append(note)
            return note

        try:
            r = _Rd(b, p, e)
            t0, t1, usize, crc = r.u64(), r.u64(), r.u64(), r.u32()
            comp = r.string()
            m = r.u64()
        except _Corrupt:
            what = "the file ends inside its header" if cut else "its header is unreadable"
            span = self.chunk_spans.get(offset)
            lost = f"its messages (log times {_secs(span[0])} to {_secs(span[1])}) are lost" if span \
                else "its messages are lost"
            return bad(f"{where}: {what}; {lost}")
        span_txt = f"log times {_secs(t0)} to {_secs(t1)}"
        if usize > 1 << 32 or comp not in ("", "zstd", "lz4"):
            what = f"implausible uncompressed size {usize}" if usize > 1 << 32 else \
                f"unsupported compression {comp!r}"
            return bad(f"{where} ({span_txt}): {what}; its messages are lost")
        q = r.p
        have = min(m, e - q)
        raw, derr = self._inflate(comp, memoryview(b)[q:q + have], usize, have == m)
        whole = have == m and derr is None and len(raw) == usize
        crc_ok = whole and not (crc and zlib.crc32(raw) != crc)
        found = None
        if crc_ok:
            found = self._collect(raw, len(raw), offset)
            if found[5] is None:  # intact: every record read
                self.compressions.add(comp)
                self.done_chunks.add(offset)
                self._apply(raw, found[4], len(raw), offset)
                self._deliver(raw, None, *found[:4])
                self.chunks += 1
                return None
        if not salvage:
            return f"{where} is damaged"
        self.compressions.add(comp)
        self.done_chunks.add(offset)
        if found is None:
            found = self._collect(raw, min(len(raw), usize), offset)
        cids, starts, lens, logs, recs, ferr = found
        if cut and have < m:
            why = "the file ends inside it"
        elif have < m:
            why = f"its records field claims {m} bytes but the record holds {have}"
        elif derr is not None:
            why = derr
        elif len(raw) != usize:
            why = f"it decompresses to {len(raw)} bytes, not the {usize} its header states"
        elif not crc_ok:
            why = "its CRC does not match"
        else:
            why = f"its records are damaged ({ferr})"
        # The damage is located where the file's bytes end (a cut compressed chunk: what the
        # decoder yields from them), or where the framing breaks in bytes that are the file's
        # own (uncompressed, or CRC intact).  A damaged compressed stream does not show where
        # its damage begins: decoders (lz4 above all) can yield wrong bytes well before they
        # fail, or never fail; and all records parsing with a CRC mismatch means a damaged byte
        # somewhere inside them.  Either way nothing in the chunk can be trusted.
        located = have < m or (ferr is not None and (comp == "" or crc_ok))
        n_rec = len(cids)
        index = None if cut else self._index_after(e)
        rec_off = np.frombuffer(starts, np.int64) - 31  # record starts: 9-byte header, 22-byte message head
        keep = n_rec if located else 0
        if index is not None and n_rec and (located or comp == ""):
            # every message must be listed at its place, on its channel, at its log time; in an
            # uncompressed chunk the first one that is not locates a damaged header
            ioff, icid, ilog = index
            k = np.minimum(np.searchsorted(ioff, rec_off), ioff.size - 1)
            ok = ((ioff[k] == rec_off) & (icid[k] == np.frombuffer(cids, np.uint16))
                  & (ilog[k] == np.frombuffer(logs, np.uint64).astype(np.int64)))
            wrong = np.flatnonzero(~ok)
            if wrong.size and (not located or wrong[0] < keep):
                keep = int(wrong[0])
                located = True
                why += f"; the message at byte {int(rec_off[keep])} of its records disagrees with its index"
        limit = int(rec_off[keep]) if keep < n_rec else (1 << 62 if located else 0)
        self._apply(raw, recs, limit, offset)
        self._deliver(raw, None, cids[:keep], starts[:keep], lens[:keep], logs[:keep])
        if keep:
            self.chunks += 1
        kept_logs = np.frombuffer(logs, np.uint64)[:keep].astype(np.int64)
        got = f"recovered {keep} of its messages"
        if keep:
            got += f" (up to log time {_secs(int(kept_logs.max()))})"
        elif not located:
            got = ("the damage in its compressed data cannot be located" if comp else
                   "the damaged byte cannot be located") + ", so none of its messages is trusted"
        if index is not None:
            ioff, icid, ilog = index
            gone = ~np.isin(ioff, rec_off[:keep])
            lost = f"lost {self._lost(icid[gone], ilog[gone])}" if gone.any() else "no message is lost"
        elif not located:
            lost = f"lost {self._lost(np.frombuffer(cids, np.uint16), np.frombuffer(logs, np.uint64).astype(np.int64))}" \
                if n_rec else "lost all its messages"
        else:
            after = _secs(int(kept_logs.max())) if keep else _secs(t0)
            lost = f"lost the rest of it: messages logged from {after} to {_secs(t1)} (the file does not " \
                   "say how many)"
        if cut and have < m:  # said as the place where the data stop
            self.cut_short = True
            return f"{where} ({span_txt}); {got}; {lost}"
        return bad(f"{where} ({span_txt}): {why}; {got}; {lost}")

    @staticmethod
    def _zstd(data: memoryview, usize: int) -> bytes:
        import zstandard

        fcs = zstandard.frame_content_size(data)
        if fcs == usize:
            return zstandard.ZstdDecompressor().decompress(data)
        if fcs == -1:
            with zstandard.ZstdDecompressor().stream_reader(data) as rd:
                return rd.read(usize + 1)
        raise _Corrupt(f"zstd frame says {fcs} bytes, chunk header says {usize}")

    # ------------------------------------------------------------ driver
    def _lost_by_statistics(self) -> str:
        """'N (topic: k, ...)' messages the statistics record lists but the pass did not deliver."""
        if self.stat_counts:
            lost = {cid: k - self.per_channel.get(cid, 0) for cid, k in sorted(self.stat_counts.items())
                    if k > self.per_channel.get(cid, 0)}
            if not lost:
                return ""
            parts = [f"{self.channels[c].topic if c in self.channels else f'channel {c}'}: {k}"
                     for c, k in lost.items()]
            return f"{sum(lost.values())} ({', '.join(parts)})"
        if self.statistics_count is not None and self.statistics_count > self.messages:
            return str(self.statistics_count - self.messages)
        return ""

    def run(self) -> None:
        """Read everything that can be read; problems go to the sink."""
        if self.n < 8 or bytes(self.b[:8]) != MAGIC:
            raise _not_mcap(self.path, bytes(self.b[:64]))
        stop: str | None = None
        try:
            self._walk(self.b, 8, self.n)
        except (_Corrupt, struct.error) as err:
            stop = str(err)
        if stop is None and not self.footer:
            stop = "the file ends without a footer (the recording was not closed cleanly)"
        elif stop is None and bytes(self.b[self.pos:self.n]) != MAGIC:
            stop = f"{self.n - self.pos} bytes follow the footer where the 8 closing magic bytes should be"
        if stop is not None and (self.data_end or self.cut_op == _OP_DATA_END):
            # only the summary after the data section is cut or damaged: no message is lost
            self.sink.problem(f"{self.path}: the summary section is damaged at byte {self.pos} ({stop}); "
                              f"the data section was read completely ({self.messages} messages): only the "
                              "index and summary are damaged, no data are lost")
        elif stop is not None:
            read_before = self.messages
            recovered = self._recover(self.pos)
            extra = self.messages - read_before
            if self.cut_op == _OP_MESSAGE_INDEX and not extra and self.last_chunk is not None:
                msg = (f"{self.path}: the file ends inside the message index after the chunk at byte "
                       f"{self.last_chunk} ({stop}): every message before that point was read "
                       f"({read_before}) and only index records are cut; as the summary is missing too, "
                       "the file cannot tell whether anything was recorded after that chunk")
            else:
                msg = f"{self.path}: the data stop at byte {self.pos} of {self.n}: "
                if self.cut_short:
                    msg += f"the file ends inside {self.cut_note}; read {read_before} messages in all"
                else:
                    msg += stop
                    if self.cut_op == _OP_CHUNK:
                        msg += f"; {self.cut_note}" if self.cut_note else "; its records are intact and were all read"
                    msg += f"; read {read_before} messages before that point"
                if recovered:
                    msg += f", and {extra} more {recovered}"
                lost = self._lost_by_statistics()
                if lost:
                    msg += f"; the file's statistics list {self.statistics_count} messages, so {lost} are lost"
                elif not recovered:
                    msg += "; whatever was recorded after that " + ("chunk is lost too" if self.cut_short else
                                                                   "point is lost")
            self.sink.problem(msg)
        for bad in self.bad_chunks:
            self.sink.problem(f"{self.path}: {bad}")
        if self.lost_unknown_channel:
            self.sink.problem(f"{self.path}: {self.lost_unknown_channel} messages belong to channels whose "
                              "declaration was lost; they cannot be decoded")
        if stop is None and not self.bad_chunks:
            lost = self._lost_by_statistics()
            if lost:
                self.sink.problem(f"{self.path}: the file's statistics list {self.statistics_count} messages but "
                                  f"only {self.messages} were found: {lost} are missing")
        if (stop is not None or self.bad_chunks) and self.messages == 0:
            raise FileFormatError(
                f"{self.path}: no message could be recovered ({stop or self.bad_chunks[0]}); the file is "
                "damaged beyond repair: copy it again from the recording machine"
            )

    def _recover(self, p: int) -> str:
        """Read chunks after a damaged stretch starting at byte ``p``; says how, or ''."""
        b, n = self.b, self.n
        if n >= 8 + _FOOTER_LEN + 8 and bytes(b[n - 8:n]) == MAGIC and b[n - 8 - _FOOTER_LEN] == _OP_FOOTER:
            try:
                summary_start = struct.unpack_from("<Q", b, n - 8 - 20)[0]
                if p < summary_start < n - 8 - _FOOTER_LEN:
                    offsets = self._summary(summary_start, n - 8 - _FOOTER_LEN)
                    for off in offsets:
                        if off >= p and off not in self.done_chunks:
                            self._chunk_at(off)
                    return "through the summary index"
            except (_Corrupt, struct.error):
                pass
        if not self.compressions - {""}:
            markers = ["zstd", "lz4"]
        else:
            markers = sorted(self.compressions - {""})
        found = False
        tried = 0
        for comp in markers:
            marker = struct.pack("<I", len(comp)) + comp.encode()
            at = p + 1
            while tried < 10000:
                idx = b.find(marker, at)
                if idx < 0:
                    break
                tried += 1
                q = idx - 37
                at = idx + 1
                if q < p or b[q] != _OP_CHUNK or q in self.done_chunks:
                    continue
                ln = struct.unpack_from("<Q", b, q + 1)[0]
                if ln > n - q - 9:
                    continue
                if self._chunk(b, q + 9, q + 9 + ln, q, salvage=False) is None:
                    found = True
                    at = q + 9 + ln
        return "by scanning for chunk records" if found else ""

    def _chunk_at(self, off: int) -> None:
        span = self.chunk_spans.get(off)
        lost = f"its messages (log times {_secs(span[0])} to {_secs(span[1])}) are lost" if span \
            else "its messages are lost"
        if off + 9 > self.n or self.b[off] != _OP_CHUNK:
            self.bad_chunks.append(f"chunk index points at byte {off}, where there is no chunk; {lost}")
            return
        ln = struct.unpack_from("<Q", self.b, off + 1)[0]
        if ln > self.n - off - 9:
            self.bad_chunks.append(f"chunk at byte {off} runs past the end of the file; {lost}")
            return
        self._chunk(self.b, off + 9, off + 9 + ln, off)

    def _summary(self, start: int, end: int) -> list[int]:
        """Schemas, channels, statistics and chunk offsets (with their log time spans) from the summary."""
        b = self.b
        pos = start
        offsets: list[int] = []
        while pos + 9 <= end:
            op, ln = struct.unpack_from("<BQ", b, pos)
            body, rend = pos + 9, pos + 9 + ln
            if rend > end:
                raise _Corrupt("summary record runs past the footer")
            if op == _OP_CHUNK_INDEX:
                r = _Rd(b, body, rend)
                t0, t1, off = r.u64(), r.u64(), r.u64()
                offsets.append(off)
                self.chunk_spans[off] = (t0, t1)
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_STATISTICS, _OP_METADATA):
                self._record(op, b, body, rend, pos)
            pos = rend
        return sorted(offsets)


def _open_buffer(path: Path) -> tuple[Any, Any]:
    """(file handle, read-only buffer of its bytes); the buffer is an mmap when possible."""
    if not path.exists():
        raise FileFormatError(f"{path} does not exist; check the path")
    if path.is_dir():
        raise FileFormatError(f"{path} is a folder; for a rosbag2 bag folder use sensing.io.db3.read_rosbag2")
    fh = open(path, "rb")  # noqa: SIM115 - closed by _close_buffer
    size = path.stat().st_size
    if size == 0:
        return fh, b""
    try:
        return fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        return fh, fh.read()


def _close_buffer(fh: Any, buf: Any) -> None:
    if isinstance(buf, mmap.mmap):
        with contextlib.suppress(BufferError):
            buf.close()
    fh.close()


def _feed_mcap(path: Path, asm: _Assembler) -> dict[str, Any]:
    """Decode one MCAP file into ``asm``; returns its per-file provenance."""
    fh, buf = _open_buffer(path)
    try:
        sink = _DecodeSink(asm)
        run = _McapPass(path, buf, sink)
        run.run()
        rec = run.metadata.get(METADATA_RECORD)
        if rec is not None:
            asm.apply_record(rec)
        return {"path": str(path), "sha256": sha256_file(path), "bytes": run.n, "profile": run.profile,
                "library": run.library, "messages": run.messages, "chunks": run.chunks,
                "mcap_metadata": sorted(run.metadata)}
    finally:
        sink = None  # noqa: F841 - release buffer views before closing
        _close_buffer(fh, buf)


def read_mcap(
    path: str | Path,
    *,
    stamps: Literal["header", "log"] = "header",
    topics: Iterable[str] | None = None,
    on_error: Literal["warn", "raise", "ignore"] = "warn",
) -> Recording:
    """Read a ROS 2 (CDR) / JSON MCAP file into a :class:`~sensing.io.recording.Recording`.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    stamps
        ``"header"``: each message's header stamp where it has one (TFMessage: each transform's
        own), log time otherwise; ``"log"``: MCAP log times [ns] throughout.
    topics
        Only decode these topics (every topic is still counted in ``metadata["topics"]``).
    on_error
        Damaged or undecodable data: ``"warn"`` recovers what it can and warns
        (:class:`RecordingReadWarning`); ``"raise"`` raises :class:`FileFormatError` at the first
        problem; ``"ignore"`` recovers silently.  Problems are always listed in
        ``metadata["warnings"]``.

    Returns
    -------
    Recording
        Channels named by the module's convention (see :mod:`sensing.io.mcap_io`); ``t_ns`` int64
        [ns] sorted; NaN/inf values NaN with :class:`Gap` entries; metadata with the file's
        checksum, per-topic message counts, transform parents, text fields and warnings.

    Raises
    ------
    FileFormatError
        The file does not exist, is not an MCAP file (the message says what it looks like), or
        nothing in it can be recovered.
    DataError
        A requested topic is not in the file.
    """
    path = Path(path)
    asm = _Assembler(stamps, on_error, topics)
    info = _feed_mcap(path, asm)
    meta: dict[str, Any] = {"reader": "sensing.io.mcap_io.read_mcap", "format": "mcap",
                            "source": str(path), "sha256": info["sha256"], "files": [info]}
    return asm.finish(meta)


# ----------------------------------------------------------------------------------- summary
@dataclass(frozen=True)
class TopicInfo:
    """What one topic of a recording holds (from log times; nothing is decoded).

    Attributes
    ----------
    topic
        Topic name.
    message_type
        Schema name (``pkg/msg/Type``), ``""`` if the channel has none.
    encoding
        Message encoding (``cdr``, ``json``, ...).
    count
        Number of messages.
    rate_hz
        Mean rate (count - 1) / duration [Hz]; NaN for fewer than 2 messages.
    duration_s
        Last minus first log time [s]; NaN without messages.
    first_stamp_ns, last_stamp_ns
        First and last log time [ns]; -1 without messages.
    largest_gap_s
        Longest interval between consecutive messages [s]; NaN for fewer than 2 messages.
    """

    topic: str
    message_type: str
    encoding: str
    count: int
    rate_hz: float
    duration_s: float
    first_stamp_ns: int
    last_stamp_ns: int
    largest_gap_s: float


def topic_info(topic: str, message_type: str, encoding: str, log_ns: np.ndarray) -> TopicInfo:
    """A :class:`TopicInfo` from one topic's log times ``(N,)`` [ns]."""
    t = np.sort(np.asarray(log_ns, dtype=np.int64))
    n = int(t.size)
    if n == 0:
        return TopicInfo(topic, message_type, encoding, 0, math.nan, math.nan, -1, -1, math.nan)
    dur = (int(t[-1]) - int(t[0])) * 1e-9
    rate = (n - 1) / dur if n > 1 and dur > 0 else math.nan
    gap = float(np.max(np.diff(t))) * 1e-9 if n > 1 else math.nan
    return TopicInfo(topic, message_type, encoding, n, rate, dur, int(t[0]), int(t[-1]), gap)


class _CountSink:
    def __init__(self) -> None:
        self.info: dict[str, tuple[str, str]] = {}
        self.topic_of: dict[int, str] = {}
        self.logs: dict[str, list[np.ndarray]] = {}
        self.problems: list[str] = []

    def channel(self, chan: _Chan, schema: _Schema | None) -> None:
        self.topic_of[chan.id] = chan.topic
        self.info.setdefault(chan.topic, (schema.name if schema else "", chan.encoding))
        self.logs.setdefault(chan.topic, [])

    def batch(self, cid: int, b: Any, arr: np.ndarray | None, starts: np.ndarray, lens: np.ndarray,
              logs: np.ndarray) -> None:
        self.logs[self.topic_of[cid]].append(logs.copy())

    def problem(self, msg: str) -> None:
        self.problems.append(msg)


def mcap_summary(path: str | Path) -> list[TopicInfo]:
    """Topics of a recording with counts, rates, spans and largest gaps (log times; no decoding).

    Parameters
    ----------
    path
        An ``.mcap`` file, a rosbag2 ``.db3`` file, or a rosbag2 bag folder.

    Returns
    -------
    list of TopicInfo
        One per topic, sorted by topic name (topics without messages included).  Damaged files
        are read as far as possible, with a :class:`RecordingReadWarning` saying what was lost.
    """
    path = Path(path)
    if path.is_dir() or path.suffix == ".db3":
        from sensing.io.db3 import rosbag2_summary

        return rosbag2_summary(path)
    fh, buf = _open_buffer(path)
    sink = _CountSink()
    try:
        _McapPass(path, buf, sink).run()
    finally:
        _close_buffer(fh, buf)
    for msg in sink.problems:
        warnings.warn(msg, RecordingReadWarning, stacklevel=2)
    out = []
    for topic in sorted(sink.info):
        parts = sink.logs[topic]
        logs = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        out.append(topic_info(topic, *sink.info[topic], logs))
    return out


# ----------------------------------------------------------------------------------- CDR encoding
class _CdrOut:
    """Little-endian CDR encoder for the prototypes of the written layouts."""

    def __init__(self) -> None:
        self.b = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n: int) -> None:
        self.b.extend(b"\x00" * ((-(len(self.b) - 4)) % n))

    def u32(self, v: int) -> None:
        self._align(4)
        self.b.extend(struct.pack("<I", v))

    def i32(self, v: int) -> None:
        self._align(4)
        self.b.extend(struct.pack("<i", v))

    def floats(self, vals: Sequence[float], itemsize: int = 8) -> None:
        if not len(vals):
            return  # an empty sequence is not aligned
        self._align(itemsize)
        self.b.extend(struct.pack(f"<{len(vals)}{'d' if itemsize == 8 else 'f'}", *vals))

    def string(self, s: str) -> None:
        data = s.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self.b.extend(data)

    def header(self, frame: str) -> None:
        self.i32(0)
        self.u32(0)
        self.string(frame)


def _proto_tf(children: Sequence[tuple[str, str]]) -> bytes:
    c = _CdrOut()
    c.u32(len(children))
    for child, parent in children:
        c.header(parent)
        c.string(child)
        c.floats([0.0] * 7)
    return bytes(c.b)


def _proto_stamped(frame: str, k: int) -> bytes:
    c = _CdrOut()
    c.header(frame)
    c.floats([0.0] * k)
    return bytes(c.b)


def _proto_multiarray(label: str, k: int, itemsize: int) -> bytes:
    c = _CdrOut()
    c.u32(1)
    c.string(label)
    c.u32(k)
    c.u32(k)
    c.u32(0)
    c.u32(k)
    c.floats([0.0] * k, itemsize)
    return bytes(c.b)


def _proto_joint_state(frame: str, names: Sequence[str], present: Sequence[bool]) -> bytes:
    c = _CdrOut()
    c.header(frame)
    c.u32(len(names))
    for nm in names:
        c.string(nm)
    for p in present:
        k = len(names) if p else 0
        c.u32(k)
        c.floats([0.0] * k)
    return bytes(c.b)


def _fill(proto: bytes, tpl: _Template, t_ns: np.ndarray, values: Sequence[np.ndarray]) -> np.ndarray:
    """``(n, L)`` message bytes: the prototype with each output's stamp and values filled in."""
    n = t_ns.size
    rows = np.empty((n, len(proto)), np.uint8)
    rows[:] = np.frombuffer(proto, np.uint8)
    sec = np.floor_divide(t_ns, 1_000_000_000)
    nsec = t_ns - sec * 1_000_000_000
    sec_b = sec.astype("<i4").view(np.uint8).reshape(n, 4)
    nsec_b = nsec.astype("<u4").view(np.uint8).reshape(n, 4)
    fdt = "<f8" if tpl.itemsize == 8 else "<f4"
    for o, v in zip(tpl.outputs, values):
        if o.stamp is not None:
            rows[:, o.stamp[0]:o.stamp[0] + 4] = sec_b
            rows[:, o.stamp[1]:o.stamp[1] + 4] = nsec_b
        col = 0
        for off, k in o.blocks:
            vb = np.ascontiguousarray(v[:, col:col + k], dtype=fdt).view(np.uint8).reshape(n, k * tpl.itemsize)
            rows[:, off:off + k * tpl.itemsize] = vb
            col += k
    return rows


def _tf_like(source: str) -> bool:
    return source in ("/tf", "/tf_static", "tf", "tf_static") or source.endswith(("/tf", "/tf_static"))


def _tf_split(name: str, ch: Channel) -> tuple[str, str]:
    """(topic, child) of a transform channel ``{topic}/{child}``."""
    if ch.source and name.startswith(ch.source + "/") and len(name) > len(ch.source) + 1:
        return ch.source, name[len(ch.source) + 1:]
    if "/" in name.strip("/"):
        topic, child = name.rsplit("/", 1)
        return topic, child
    return "/tf", name.strip("/")


def _occurrence_keys(t: np.ndarray) -> np.ndarray:
    """Rank of each sample among samples with the same stamp (t sorted)."""
    if t.size == 0:
        return np.zeros(0, np.int64)
    new = np.concatenate(([True], np.diff(t) != 0))
    run_start = np.maximum.accumulate(np.where(new, np.arange(t.size), 0))
    return np.arange(t.size) - run_start


@dataclass
class _Encoded:
    topic: str
    t_ns: np.ndarray
    rows: np.ndarray | list[bytes]


def _check_stamps(name: str, t: np.ndarray) -> None:
    if t.size and (t.min() < 0 or t.max() // 1_000_000_000 > 2**31 - 1):
        raise DataError(
            f"channel {name!r}: stamps must lie in [0, 2^31) s for MCAP/ROS 2 time (got "
            f"{t.min()}..{t.max()} ns); shift the recording to a non-negative epoch"
        )


class McapRecordingWriter:
    """Write recordings (or streams of samples) to a ROS 2 MCAP file, atomically.

    Use as a context manager; the file appears at ``path`` only when the block ends without an
    error.  Each ``write_*`` call writes its messages in time order; :func:`write_mcap` orders a
    whole recording.

    Parameters
    ----------
    path
        Output ``.mcap`` file.
    force
        Replace an existing file.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    frame_id
        Parent frame of transforms and header frame of stamped messages unless a channel's own is
        known (``tf_parents`` / ``frame_ids``).
    chunk_size
        Largest uncompressed chunk [bytes]: a chunk holding this many bytes of messages is closed.
    chunk_duration_s
        Longest chunk in message log time [s]: a message logged more than this after (or
        before) the chunk's first message starts a new chunk; ``None``: size only.  A file cut
        short (a crash, an interrupted copy) loses at most the chunk being written; readers
        recover the complete records of a cut uncompressed chunk one by one, but of a cut
        compressed chunk only what the decompressor yields (zstd and lz4 in blocks of 128 and
        64 KiB), so small chunks bound the loss.

    Examples
    --------
    >>> with McapRecordingWriter("run.mcap") as w:  # doctest: +SKIP
    ...     w.write_samples("/arm/q", t_ns, q, fields=("q0", "q1"), unit="rad")
    ...     w.write_transforms("/tf", {"tip": tip_channel})
    """

    def __init__(self, path: str | Path, *, force: bool = False, compression: str = "zstd",
                 frame_id: str = "world", chunk_size: int = 1 << 20,
                 chunk_duration_s: float | None = 1.0) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ParameterError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        if not (isinstance(chunk_size, int) and chunk_size > 0):
            raise ParameterError(f"chunk_size must be a positive number of bytes, got {chunk_size!r}")
        if chunk_duration_s is not None and not (chunk_duration_s > 0):
            raise ParameterError(f"chunk_duration_s must be positive seconds or None, got {chunk_duration_s!r}")
        self.path = check_writable(path, force)
        self.force, self.compression, self.frame_id, self.chunk_size = force, compression, frame_id, chunk_size
        self.chunk_duration_s = chunk_duration_s
        # the chunk being written: first/last log time [ns] and message bytes (0: empty)
        self._chunk_lo = self._chunk_hi = self._chunk_bytes = 0
        self.tf_parents: dict[str, str] = {}
        self.frame_ids: dict[str, str] = {}
        self._specs: dict[str, dict[str, Any]] = {}
        self._gaps: list[Gap] = []
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[int, int] = {}
        self._stack: contextlib.ExitStack | None = None
        self._w: Any = None

    def __enter__(self) -> McapRecordingWriter:
        from mcap.writer import CompressionType, Writer

        self._stack = contextlib.ExitStack()
        fh = self._stack.enter_context(atomic_write(self.path, "wb", force=self.force))
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        # chunks are closed here (size or time span), never by the mcap writer itself
        self._w = Writer(fh, chunk_size=1 << 62, compression=comp[self.compression])
        self._w.start(profile="ros2", library=f"softarm {_version()}")
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> bool | None:
        stack, self._stack = self._stack, None
        if stack is None:
            return None
        if et is not None:
            self._w = None
            return stack.__exit__(et, ev, tb)
        try:
            self._finish()
        except BaseException as err:
            self._w = None
            if not stack.__exit__(type(err), err, err.__traceback__):
                raise
            return None
        self._w = None
        return stack.__exit__(None, None, None)

    # ------------------------------------------------------------ registration
    def _need(self) -> Any:
        if self._w is None:
            raise DataError("McapRecordingWriter is not open; use it in a `with` block")
        return self._w

    def _channel_id(self, topic: str, type_name: str) -> int:
        w = self._need()
        have = self._channels.get(topic)
        if have is not None:
            if have[1] != type_name:
                raise DataError(f"topic {topic!r} is already written as {have[1]}; cannot also write "
                                f"{type_name} there (give the channel another name)")
            return have[0]
        if type_name == "json":
            fields = next((sp["fields"] for sp in self._specs.values() if sp["topic"] == topic), [])
            schema = {"type": "object", "title": topic,
                      "properties": {f: {"type": ["number", "null"]} for f in fields}}
            sid = w.register_schema(JSON_SCHEMA_NAME, "jsonschema", json.dumps(schema).encode())
            cid = w.register_channel(topic, "json", sid)
        else:
            sid = self._schemas.get(type_name)
            if sid is None:
                sid = self._schemas[type_name] = w.register_schema(
                    type_name, "ros2msg", ros2_schemas.schema_text(type_name).encode())
            cid = w.register_channel(topic, "cdr", sid)
        self._channels[topic] = (cid, type_name)
        return cid

    def _spec(self, name: str, ch: Channel, topic: str, layout: str) -> None:
        spec = {"unit": ch.unit, "kind": ch.kind, "fields": list(ch.fields), "source": ch.source,
                "topic": topic, "layout": layout}
        old = self._specs.get(name)
        if old is not None and old["fields"] != spec["fields"]:
            raise DataError(f"channel {name!r} was written with fields {old['fields']}, now {spec['fields']}; "
                            "a channel keeps its fields")
        self._specs[name] = spec

    # ------------------------------------------------------------ encoding
    def _encode(self, name: str, ch: Channel, layout: str) -> list[_Encoded]:
        t = ch.t_ns
        _check_stamps(name, t)
        if layout == "PoseStamped":
            _need_width(name, ch, 7, layout)
            frame = self.frame_ids.get(name, self.frame_id)
            proto = _proto_stamped(frame, 7)
            tpl = _tpl_pose(_Cursor(proto, 0, len(proto)), name)
            self._spec(name, ch, name, layout)
            self.frame_ids[name] = frame
            return [_Encoded(name, t, _fill(proto, tpl, t, [ch.values]))]
        if layout == "WrenchStamped":
            _need_width(name, ch, 6, layout)
            frame = self.frame_ids.get(name, self.frame_id)
            proto = _proto_stamped(frame, 6)
            tpl = _tpl_wrench(_Cursor(proto, 0, len(proto)), name)
            self._spec(name, ch, name, layout)
            self.frame_ids[name] = frame
            return [_Encoded(name, t, _fill(proto, tpl, t, [ch.values]))]
        if layout in ("Float64MultiArray", "Float32MultiArray"):
            itemsize = 8 if layout == "Float64MultiArray" else 4
            proto = _proto_multiarray(",".join(ch.fields), ch.width, itemsize)
            tpl = _tpl_multiarray(itemsize)(_Cursor(proto, 0, len(proto)), name)
            self._spec(name, ch, name, layout)
            return [_Encoded(name, t, _fill(proto, tpl, t, [ch.values]))]
        if layout == "json":
            self._spec(name, ch, name, layout)
            rows = [json.dumps({f: (x if math.isfinite(x) else None) for f, x in zip(ch.fields, r)},
                               separators=(",", ":")).encode() for r in ch.values.tolist()]
            return [_Encoded(name, t, rows)]
        if layout == "TFMessage":
            topic, child = _tf_split(name, ch)
            return self._encode_tf(topic, {child: (name, ch)})
        if layout == "JointState":
            topic, part = _joint_split(name)
            return self._encode_joints(topic, {part: (name, ch)})
        raise ParameterError(f"layout {layout!r} of channel {name!r} is not one of {', '.join(LAYOUTS)}")

    def _encode_tf(self, topic: str, children: Mapping[str, tuple[str, Channel]]) -> list[_Encoded]:
        names = list(children)
        keys_t, keys_r, owner = [], [], []
        for j, child in enumerate(names):
            name, ch = children[child]
            _need_width(name, ch, 7, "TFMessage")
            _check_stamps(name, ch.t_ns)
            self._spec(name, ch, topic, "TFMessage")
            self.tf_parents[name] = self.tf_parents.get(name, self.frame_id)
            keys_t.append(ch.t_ns)
            keys_r.append(_occurrence_keys(ch.t_ns))
            owner.append(np.full(ch.n_samples, j))
        if not names:
            return []
        tt = np.concatenate(keys_t)
        rr = np.concatenate(keys_r)
        oo = np.concatenate(owner)
        order = np.lexsort((oo, rr, tt))
        tt, rr, oo = tt[order], rr[order], oo[order]
        new_msg = np.concatenate(([True], (np.diff(tt) != 0) | (np.diff(rr) != 0)))
        msg_id = np.cumsum(new_msg) - 1
        n_msg = int(msg_id[-1]) + 1 if msg_id.size else 0
        present = np.zeros((n_msg, len(names)), bool)
        present[msg_id, oo] = True
        row_of = np.full((n_msg, len(names)), -1, np.int64)
        # index of each child's sample inside its own channel, in the sorted order
        local = np.concatenate([np.arange(children[c][1].n_samples) for c in names])[order]
        row_of[msg_id, oo] = local
        msg_t = tt[new_msg]
        patterns, inverse = np.unique(present, axis=0, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        out = []
        for g, pat in enumerate(patterns):
            sel = np.flatnonzero(inverse == g)
            kids = [names[j] for j in np.flatnonzero(pat)]
            proto = _proto_tf([(k, self.tf_parents[children[k][0]]) for k in kids])
            tpl = _tpl_tf(_Cursor(proto, 0, len(proto)), topic)
            vals = [children[k][1].values[row_of[sel, names.index(k)]] for k in kids]
            out.append(_Encoded(topic, msg_t[sel], _fill(proto, tpl, msg_t[sel], vals)))
        return out

    def _encode_joints(self, topic: str, parts: Mapping[str, tuple[str, Channel]]) -> list[_Encoded]:
        order_parts = [p for p in ("position", "velocity", "effort") if p in parts]
        fields = parts[order_parts[0]][1].fields
        for p in order_parts:
            name, ch = parts[p]
            if ch.fields != fields:
                raise DataError(f"JointState {topic!r}: {name!r} has fields {ch.fields}, expected the joint "
                                f"names {fields} of {parts[order_parts[0]][0]!r}")
            _check_stamps(name, ch.t_ns)
            self._spec(name, ch, topic, "JointState")
        frame = next((self.frame_ids[parts[p][0]] for p in order_parts if parts[p][0] in self.frame_ids),
                     self.frame_ids.get(topic, self.frame_id))
        tt = np.concatenate([parts[p][1].t_ns for p in order_parts])
        rr = np.concatenate([_occurrence_keys(parts[p][1].t_ns) for p in order_parts])
        oo = np.concatenate([np.full(parts[p][1].n_samples, j) for j, p in enumerate(order_parts)])
        local = np.concatenate([np.arange(parts[p][1].n_samples) for p in order_parts])
        order = np.lexsort((oo, rr, tt))
        tt, rr, oo, local = tt[order], rr[order], oo[order], local[order]
        if tt.size == 0:
            return []
        new_msg = np.concatenate(([True], (np.diff(tt) != 0) | (np.diff(rr) != 0)))
        msg_id = np.cumsum(new_msg) - 1
        n_msg = int(msg_id[-1]) + 1
        present = np.zeros((n_msg, 3), bool)
        row_of = np.full((n_msg, 3), -1, np.int64)
        slot = np.array([("position", "velocity", "effort").index(p) for p in order_parts])[oo]
        present[msg_id, slot] = True
        row_of[msg_id, slot] = local
        msg_t = tt[new_msg]
        patterns, inverse = np.unique(present, axis=0, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        out = []
        for g, pat in enumerate(patterns):
            sel = np.flatnonzero(inverse == g)
            proto = _proto_joint_state(frame, fields, pat.tolist())
            tpl = _tpl_joint_state(_Cursor(proto, 0, len(proto)), topic)
            vals = []
            for o in tpl.outputs:
                part = o.name.rsplit("/", 1)[1]
                vals.append(parts[part][1].values[row_of[sel, ("position", "velocity", "effort").index(part)]])
            out.append(_Encoded(topic, msg_t[sel], _fill(proto, tpl, msg_t[sel], vals)))
        for p in order_parts:
            self.frame_ids[parts[p][0]] = frame
        return out

    def _write(self, jobs: Sequence[tuple[str, str, list[_Encoded]]]) -> None:
        """Register the jobs' topics and write all their messages merged in time order."""
        w = self._need()
        cids = {topic: self._channel_id(topic, type_name) for topic, type_name, _ in jobs}
        encoded = [e for _, _, items in jobs for e in items if e.t_ns.size]
        if not encoded:
            return
        ids = [cids[e.topic] for e in encoded]
        t_all = np.concatenate([e.t_ns for e in encoded])
        src = np.concatenate([np.full(e.t_ns.size, i) for i, e in enumerate(encoded)])
        idx = np.concatenate([np.arange(e.t_ns.size) for e in encoded])
        order = np.argsort(t_all, kind="stable")
        add = w.add_message
        seq = self._seq
        span = math.inf if self.chunk_duration_s is None else self.chunk_duration_s * 1e9
        size = self.chunk_size
        lo, hi, used = self._chunk_lo, self._chunk_hi, self._chunk_bytes
        for t, s, i in zip(t_all[order].tolist(), src[order].tolist(), idx[order].tolist()):
            cid = ids[s]
            k = seq.get(cid, 0)
            seq[cid] = k + 1
            rows = encoded[s].rows
            data = rows[i].tobytes() if isinstance(rows, np.ndarray) else rows[i]
            if used and (used >= size or t - lo > span or hi - t > span):
                w.flush()  # closes the chunk and writes it out
                used = 0
            if not used:
                lo = hi = t
            elif t < lo:
                lo = t
            elif t > hi:
                hi = t
            used += len(data) + 31  # message record: 9-byte header, 22-byte message head
            add(channel_id=cid, log_time=t, data=data, publish_time=t, sequence=k)
        self._chunk_lo, self._chunk_hi, self._chunk_bytes = lo, hi, used

    # ------------------------------------------------------------ public
    def write_channel(self, name: str, channel: Channel, *, layout: str | None = None) -> None:
        """Write every sample of one channel (one message per sample; TF: one transform each).

        Parameters
        ----------
        name
            Channel name (the topic, or ``{topic}/{child}`` for transforms and joint states).
        channel
            The samples.
        layout
            One of :data:`LAYOUTS`; default by the module's rules.
        """
        layout = layout or _default_layout(name, channel)
        items = self._encode(name, channel, layout)
        self._write([(_topic_of(name, channel, layout), _type_of(layout), items)])

    def write_samples(self, name: str, t_ns: np.ndarray, values: np.ndarray, *, fields: Sequence[str] = (),
                      unit: str = "", kind: str = "continuous", source: str = "",
                      layout: str | None = None) -> None:
        """Write samples ``values (N, k)`` at ``t_ns (N,)`` [ns] as channel ``name``.

        Repeated calls with the same name continue the channel (same fields required).
        """
        ch = Channel(np.asarray(t_ns), values, unit=unit, source=source or name, fields=tuple(fields),
                     kind=kind)  # type: ignore[arg-type]
        self.write_channel(name, ch, layout=layout)

    def write_transforms(self, topic: str, children: Mapping[str, Channel], *,
                         parents: Mapping[str, str] | None = None) -> None:
        """Write pose channels as ``TFMessage`` on ``topic``: one message per stamp, all children.

        Parameters
        ----------
        topic
            ``/tf`` (or another topic); channels are named ``{topic}/{child}``.
        children
            Child frame -> pose channel ``(N, 7)`` [m, unit quaternion x y z w].
        parents
            Child frame -> parent frame (default ``frame_id``).
        """
        items = {}
        for child, ch in children.items():
            name = f"{topic}/{child}"
            if parents and child in parents:
                self.tf_parents[name] = parents[child]
            items[child] = (name, replace(ch, source=ch.source or topic))
        self._write([(topic, "tf2_msgs/msg/TFMessage", self._encode_tf(topic, items))])

    def write_recording(self, recording: Recording, *, layout: Mapping[str, str] | None = None) -> None:
        """Write a whole recording in time order (see :func:`write_mcap`)."""
        layout = dict(layout or {})
        unknown = sorted(set(layout) - set(recording.channels))
        if unknown:
            raise DataError(f"layout names channel(s) {', '.join(unknown)} that the recording does not have; "
                            f"channels: {', '.join(recording.names)}")
        for name, lay in layout.items():
            if lay not in LAYOUTS:
                raise ParameterError(f"layout {lay!r} for {name!r} is not one of {', '.join(LAYOUTS)}")
        for key, target in (("tf_parents", self.tf_parents), ("frame_ids", self.frame_ids)):
            known = recording.metadata.get(key)
            if isinstance(known, Mapping):
                target.update({str(k): str(v) for k, v in known.items() if k in recording.channels})
        tf_groups: dict[str, dict[str, tuple[str, Channel]]] = {}
        joint_groups: dict[str, dict[str, tuple[str, Channel]]] = {}
        jobs: list[tuple[str, str, list[_Encoded]]] = []
        for name, ch in recording.channels.items():
            lay = layout.get(name) or _default_layout(name, ch)
            if lay == "TFMessage":
                topic, child = _tf_split(name, ch)
                tf_groups.setdefault(topic, {})[child] = (name, ch)
            elif lay == "JointState":
                topic, part = _joint_split(name)
                group = joint_groups.setdefault(topic, {})
                if part in group:
                    raise DataError(f"two channels map to {topic!r}/{part}: {group[part][0]!r} and {name!r}")
                group[part] = (name, ch)
            else:
                jobs.append((_topic_of(name, ch, lay), _type_of(lay), self._encode(name, ch, lay)))
        for topic, kids in tf_groups.items():
            jobs.append((topic, "tf2_msgs/msg/TFMessage", self._encode_tf(topic, kids)))
        for topic, parts in joint_groups.items():
            jobs.append((topic, "sensor_msgs/msg/JointState", self._encode_joints(topic, parts)))
        seen: dict[str, str] = {}
        for topic, type_name, _ in jobs:
            if seen.setdefault(topic, type_name) != type_name:
                raise DataError(f"two channels would be written to topic {topic!r} as different types "
                                f"({seen[topic]} and {type_name}); rename one or set its layout")
        self._write(jobs)
        self.add_gaps(recording.gaps)

    def add_gaps(self, gaps: Iterable[Gap]) -> None:
        """Store gaps in the file (``nan`` and ``duplicate stamp`` gaps are found again on reading)."""
        self._gaps.extend(g for g in gaps if g.reason not in ("nan", "duplicate stamp"))

    def _finish(self) -> None:
        w = self._need()
        for spec in self._specs.values():
            if spec["topic"] not in self._channels:
                self._channel_id(spec["topic"], _type_of(spec["layout"]))
        w.add_metadata(METADATA_RECORD, {
            "format_version": "1",
            "writer": f"softarm {_version()}",
            "channels": json.dumps(self._specs),
            "tf_parents": json.dumps({k: v for k, v in self.tf_parents.items() if k in self._specs}),
            "frame_ids": json.dumps({k: v for k, v in self.frame_ids.items() if k in self._specs}),
            "gaps": json.dumps([[g.channel, g.start_ns, g.end_ns, g.n_missing, g.reason] for g in self._gaps]),
        })
        w.finish()


def _need_width(name: str, ch: Channel, k: int, layout: str) -> None:
    if ch.width != k:
        raise DataError(f"channel {name!r} has {ch.width} columns; {layout} needs {k} "
                        f"({', '.join(POSE_FIELDS if k == 7 else WRENCH_FIELDS)})")


def _joint_split(name: str) -> tuple[str, str]:
    topic, _, part = name.rpartition("/")
    if part not in ("position", "velocity", "effort") or not topic:
        raise DataError(f"channel {name!r}: a JointState channel is named {{topic}}/position, /velocity "
                        "or /effort")
    return topic, part


def _default_layout(name: str, ch: Channel) -> str:
    if ch.kind == "pose":
        if _tf_like(ch.source) and name.startswith(ch.source + "/") and len(name) > len(ch.source) + 1:
            return "TFMessage"
        return "PoseStamped"
    return "Float64MultiArray"


def _topic_of(name: str, ch: Channel, layout: str) -> str:
    if layout == "TFMessage":
        return _tf_split(name, ch)[0]
    if layout == "JointState":
        return _joint_split(name)[0]
    return name


_LAYOUT_TYPES = {
    "TFMessage": "tf2_msgs/msg/TFMessage",
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "Float64MultiArray": "std_msgs/msg/Float64MultiArray",
    "Float32MultiArray": "std_msgs/msg/Float32MultiArray",
    "JointState": "sensor_msgs/msg/JointState",
    "WrenchStamped": "geometry_msgs/msg/WrenchStamped",
    "json": "json",
}


def _type_of(layout: str) -> str:
    try:
        return _LAYOUT_TYPES[layout]
    except KeyError as err:
        raise ParameterError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}") from err


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("softarm")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "0"


def write_mcap(
    recording: Recording,
    path: str | Path,
    *,
    force: bool = False,
    layout: Mapping[str, str] | None = None,
    compression: str = "zstd",
    frame_id: str = "world",
    chunk_size: int = 1 << 20,
    chunk_duration_s: float | None = 1.0,
) -> Path:
    """Write a recording as a ROS 2 MCAP file (atomic; never replaces a file without ``force``).

    Parameters
    ----------
    recording
        The channels to write.  Pose channels ``{topic}/{child}`` with a ``/tf``-like source
        become ``TFMessage`` (one per stamp, all children of that stamp); other pose channels
        ``PoseStamped``; the rest ``Float64MultiArray``.
    path
        Output file.
    force
        Replace an existing file.
    layout
        Channel name -> one of :data:`LAYOUTS`, overriding the default.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    frame_id
        Parent/header frame where ``recording.metadata`` names none.
    chunk_size
        Largest uncompressed chunk [bytes].
    chunk_duration_s
        Longest chunk in message log time [s] (``None``: size only).  Messages are written in
        chunks closed at whichever limit comes first, so a file cut short (a crash, an
        interrupted copy) loses at most about this much of the recording: the reader keeps
        every complete record before the cut.

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    DataError
        A channel does not fit its layout (width, name), or stamps are negative.
    """
    with McapRecordingWriter(path, force=force, compression=compression, frame_id=frame_id,
                             chunk_size=chunk_size, chunk_duration_s=chunk_duration_s) as w:
        w.write_recording(recording, layout=layout)
    return Path(path)


"""ROS 2 CDR decoding shared by the MCAP and rosbag2 readers: message layouts, decoders, assembly.

The readers of :mod:`sensing.io.mcap_io` and :mod:`sensing.io.db3` hand batches of one topic's
messages (one buffer, message starts and lengths, log times [ns]) to a :class:`Decoder`:

- :class:`TemplateDecoder` decodes the known types (:data:`FAST_TEMPLATES`) vectorised: the layout
  of a message (:class:`Template`, found by walking it with a :class:`Cursor`) holds for every
  message with the same signature bytes (sequence lengths, strings);
- :class:`GenericDecoder` decodes any other type message by message (mcap_ros2's CDR decoder for
  the schema text, :func:`ros2_generic_decoder`, or JSON, :func:`json_loads`) and flattens its
  numeric fields.

Decoded samples go to an :class:`Assembler`, which builds the
:class:`~sensing.io.recording.Recording` (channel naming as described in :mod:`sensing.io.mcap_io`)
and says what was damaged or lost in :class:`RecordingReadWarning` warnings.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import struct
import warnings
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, ParameterError

POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""Fields of a pose channel: position [m] then unit quaternion (x, y, z, w)."""
WRENCH_FIELDS = ("fx", "fy", "fz", "tx", "ty", "tz")
"""Fields of a wrench channel: force [N] then torque [N m]."""
METADATA_RECORD = "softarm.recording"
"""Name of the MCAP metadata record holding channel units, kinds, fields, frames and gaps."""

_TEXT_LIMIT = 1000  # text rows listed per topic; the rest are counted in "omitted"
_ARRAY_LIMIT = 256  # generic decoding: longer numeric arrays are listed, not expanded to columns
_TEMPLATE_LIMIT = 8  # distinct layouts matched vectorised per batch before going per message


class RecordingReadWarning(UserWarning):
    """Something in a recording file was damaged, undecodable or suspicious; it says what was lost."""


class CorruptData(Exception):
    """Bytes that do not parse (the message says where and what); readers catch it and recover."""


# ----------------------------------------------------------------------------------- CDR templates
@dataclass(frozen=True)
class Output:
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
class Template:
    """The layout of one CDR message, valid for every message with the same signature bytes."""

    length: int
    sig_idx: np.ndarray  # (S,) relative byte offsets that fix the layout (lengths, strings)
    sig_val: np.ndarray  # (S,) their bytes in the template message
    float_dtype: np.dtype  # float64 with the message's byte order
    float32_dtype: np.dtype
    i4: np.dtype
    u4: np.dtype
    outputs: tuple[Output, ...]
    itemsize: int  # bytes per value (8 for float64 layouts, 4 for float32)


class Cursor:
    """Walks one CDR message recording the bytes that fix its layout (for :class:`Template`)."""

    __slots__ = ("b", "start", "base", "end", "pos", "le", "sig")

    def __init__(self, b: Any, start: int, length: int) -> None:
        if length < 4:
            raise CorruptData(f"message of {length} bytes is shorter than the 4-byte CDR header")
        if b[start] != 0 or b[start + 1] not in (0, 1):
            raise CorruptData(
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
            raise CorruptData("message ends inside a numeric field")
        self.pos = p + size * count
        return p - self.start

    def u32(self) -> int:
        off = self.prim(4)
        self.sig.append((off, 4))
        return struct.unpack_from("<I" if self.le else ">I", self.b, self.start + off)[0]

    def count(self, min_size: int) -> int:
        n = self.u32()
        if n * max(min_size, 1) > self.end - self.pos:
            raise CorruptData(f"sequence length {n} exceeds the message")
        return n

    def string(self) -> str:
        n = self.u32()
        p = self.pos
        if n > self.end - p:
            raise CorruptData(f"string length {n} exceeds the message")
        self.pos = p + n
        if n:
            self.sig.append((p - self.start, n))
        return bytes(self.b[p:p + max(n - 1, 0)]).decode("utf-8", errors="replace")

    def template(self, outputs: list[Output], itemsize: int = 8) -> Template:
        idx = np.concatenate([np.arange(o, o + n, dtype=np.int64) for o, n in self.sig])
        raw = np.frombuffer(bytes(self.b[self.start:self.end]), np.uint8)
        e = "<" if self.le else ">"
        return Template(
            length=self.end - self.start, sig_idx=idx, sig_val=raw[idx].copy(),
            float_dtype=np.dtype(e + "f8"), float32_dtype=np.dtype(e + "f4"),
            i4=np.dtype(e + "i4"), u4=np.dtype(e + "u4"), outputs=tuple(outputs), itemsize=itemsize,
        )


def _header(c: Cursor) -> tuple[tuple[int, int], str]:
    sec = c.prim(4)
    nsec = c.prim(4)
    return (sec, nsec), c.string()


def template_tf(c: Cursor, topic: str) -> Template:
    outs = []
    for _ in range(c.count(8 + 4 + 4 + 56)):
        st, parent = _header(c)
        child = c.string()
        off = c.prim(8, 7)
        outs.append(Output(f"{topic}/{child}", "pose", "m", POSE_FIELDS, st, ((off, 7),), parent, "tf_parents"))
    return c.template(outs)


def template_transform(c: Cursor, topic: str) -> Template:
    st, parent = _header(c)
    child = c.string()
    off = c.prim(8, 7)
    return c.template([Output(f"{topic}/{child}", "pose", "m", POSE_FIELDS, st, ((off, 7),), parent, "tf_parents")])


def template_pose(c: Cursor, topic: str) -> Template:
    st, frame = _header(c)
    off = c.prim(8, 7)
    return c.template([Output(topic, "pose", "m", POSE_FIELDS, st, ((off, 7),), frame, "frame_ids")])


def template_pose_array(c: Cursor, topic: str) -> Template:
    st, frame = _header(c)
    outs = []
    for i in range(c.count(56)):
        off = c.prim(8, 7)
        outs.append(Output(f"{topic}/{i}", "pose", "m", POSE_FIELDS, st, ((off, 7),), frame, "frame_ids"))
    return c.template(outs)


def template_wrench(c: Cursor, topic: str) -> Template:
    st, frame = _header(c)
    off = c.prim(8, 6)
    return c.template([Output(topic, "continuous", "N, N m", WRENCH_FIELDS, st, ((off, 6),), frame, "frame_ids")])


def _multiarray_fields(labels: list[str], sizes: list[int], k: int) -> tuple[str, ...]:
    if len(labels) == 1:
        names = [s.strip() for s in labels[0].split(",")]
        if len(names) == k and all(names) and len(set(names)) == k:
            return tuple(names)
    if len(labels) == k and all(s == 1 for s in sizes) and all(labels) and len(set(labels)) == k:
        return tuple(labels)
    return tuple(f"c{i}" for i in range(k))


def template_multiarray(itemsize: int) -> Callable[[Cursor, str], Template]:
    def parse(c: Cursor, topic: str) -> Template:
        labels, sizes = [], []
        for _ in range(c.count(12)):
            labels.append(c.string())
            sizes.append(c.u32())
            c.u32()
        c.prim(4)  # data_offset
        k = c.count(itemsize)
        off = c.prim(itemsize, k)
        fields = _multiarray_fields(labels, sizes, k)
        return c.template([Output(topic, "continuous", "", fields, None, ((off, k),))], itemsize)

    return parse


def template_scalar(itemsize: int) -> Callable[[Cursor, str], Template]:
    def parse(c: Cursor, topic: str) -> Template:
        off = c.prim(itemsize, 1)
        return c.template([Output(topic, "continuous", "", ("data",), None, ((off, 1),))], itemsize)

    return parse


_JOINT_UNITS = {"position": "rad or m", "velocity": "rad/s or m/s", "effort": "N m or N"}


def template_joint_state(c: Cursor, topic: str) -> Template:
    st, frame = _header(c)
    names = [c.string() for _ in range(c.count(4))]
    outs = []
    for part in ("position", "velocity", "effort"):
        k = c.count(8)
        off = c.prim(8, k)
        if k:
            fields = tuple(names) if len(names) == k and len(set(names)) == k and all(names) else tuple(
                f"c{i}" for i in range(k))
            outs.append(Output(f"{topic}/{part}", "continuous", _JOINT_UNITS[part], fields, st, ((off, k),),
                               frame, "frame_ids"))
    return c.template(outs)


FAST_TEMPLATES: dict[str, Callable[[Cursor, str], Template]] = {
    "tf2_msgs/msg/TFMessage": template_tf,
    "geometry_msgs/msg/TransformStamped": template_transform,
    "geometry_msgs/msg/PoseStamped": template_pose,
    "geometry_msgs/msg/PoseArray": template_pose_array,
    "geometry_msgs/msg/WrenchStamped": template_wrench,
    "std_msgs/msg/Float64MultiArray": template_multiarray(8),
    "std_msgs/msg/Float32MultiArray": template_multiarray(4),
    "std_msgs/msg/Float64": template_scalar(8),
    "std_msgs/msg/Float32": template_scalar(4),
    "sensor_msgs/msg/JointState": template_joint_state,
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


class Assembler:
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
class Decoder(ABC):
    """Turns batches of one topic's messages into samples (given to its :class:`Assembler`)."""

    def __init__(self, topic: str, type_name: str, asm: Assembler) -> None:
        self.topic, self.type_name, self.asm = topic, type_name, asm

    @abstractmethod
    def decode(self, b: Any, arr: np.ndarray, starts: np.ndarray, lens: np.ndarray, logs: np.ndarray) -> None:
        """Decode the messages ``b[starts[i]:starts[i] + lens[i]]`` logged at ``logs[i]`` [ns]."""


class TemplateDecoder(Decoder):
    """Vectorised CDR decoding of the known types: one template per distinct layout in a batch."""

    def __init__(self, topic: str, type_name: str, asm: Assembler,
                 parse: Callable[[Cursor, str], Template]) -> None:
        super().__init__(topic, type_name, asm)
        self.parse = parse

    def decode(self, b: Any, arr: np.ndarray, starts: np.ndarray, lens: np.ndarray, logs: np.ndarray) -> None:
        remaining = np.arange(starts.size)
        used = 0
        ok = 0
        pieces: dict[tuple[str, tuple[str, ...]], list[tuple[np.ndarray, np.ndarray, np.ndarray, Output]]] = {}
        while remaining.size:
            i0 = int(remaining[0])
            try:
                tpl = self.parse(Cursor(b, int(starts[i0]), int(lens[i0])), self.topic)
            except CorruptData as err:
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

    def _values(self, tpl: Template, arr: np.ndarray, st: np.ndarray,
                lg: np.ndarray) -> list[tuple[Output, np.ndarray, np.ndarray]]:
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


class GenericDecoder(Decoder):
    """Per-message decoding (mcap_ros2's CDR decoder or JSON); numeric fields become one channel."""

    def __init__(self, topic: str, type_name: str, asm: Assembler, fn: Callable[[bytes], Any]) -> None:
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


def json_loads(data: bytes) -> Any:
    """One JSON-encoded message as Python objects (the decoder of ``json`` channels)."""
    return json.loads(data)


def ros2_generic_decoder(schema_name: str, text: str) -> Callable[[bytes], Any]:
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

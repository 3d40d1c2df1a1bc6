"""Writing recordings as ROS 2 MCAP: :class:`McapRecordingWriter`, :func:`write_mcap`, CDR encoding.

Messages are encoded vectorised: a prototype message per layout (:class:`_CdrOut`) is parsed into
its :class:`~sensing.io.ros2_decode.Template` with the reader's own layout functions, and every
sample's stamp and values are filled in at the template's offsets.  The rules (default layouts,
chunking, the metadata record) are in :mod:`sensing.io.mcap_io`.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io import ros2_schemas
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.ros2_decode import (
    METADATA_RECORD,
    POSE_FIELDS,
    WRENCH_FIELDS,
    Cursor,
    Template,
    template_joint_state,
    template_multiarray,
    template_pose,
    template_tf,
    template_wrench,
)
from sysid.errors import DataError, ParameterError
from sysid.fileio import atomic_write, check_writable

LAYOUTS = ("TFMessage", "PoseStamped", "Float64MultiArray", "Float32MultiArray", "JointState",
           "WrenchStamped", "json")
"""Message layouts :func:`write_mcap` can write a channel as."""
JSON_SCHEMA_NAME = "softarm.Samples"
"""Schema name of JSON channels written here (a JSON Schema of numeric-or-null fields)."""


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


def _fill(proto: bytes, tpl: Template, t_ns: np.ndarray, values: Sequence[np.ndarray]) -> np.ndarray:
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
        if layout in ("PoseStamped", "WrenchStamped"):
            width, template = (7, template_pose) if layout == "PoseStamped" else (6, template_wrench)
            _need_width(name, ch, width, layout)
            frame = self.frame_ids.get(name, self.frame_id)
            proto = _proto_stamped(frame, width)
            tpl = template(Cursor(proto, 0, len(proto)), name)
            self._spec(name, ch, name, layout)
            self.frame_ids[name] = frame
            return [_Encoded(name, t, _fill(proto, tpl, t, [ch.values]))]
        if layout in ("Float64MultiArray", "Float32MultiArray"):
            itemsize = 8 if layout == "Float64MultiArray" else 4
            proto = _proto_multiarray(",".join(ch.fields), ch.width, itemsize)
            tpl = template_multiarray(itemsize)(Cursor(proto, 0, len(proto)), name)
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
            tpl = template_tf(Cursor(proto, 0, len(proto)), topic)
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
            tpl = template_joint_state(Cursor(proto, 0, len(proto)), topic)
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

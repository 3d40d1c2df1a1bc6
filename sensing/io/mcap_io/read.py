"""Reading MCAP files: one linear pass over the records, :func:`read_mcap`, and topic summaries.

:class:`McapPass` walks a file's bytes once (no seeking) and delivers each chunk's messages per
channel in batches to a sink: :class:`_DecodeSink` decodes them into an
:class:`~sensing.io.ros2_decode.Assembler` (:func:`read_mcap`, :func:`feed_mcap`),
:class:`CountSink` only collects log times (:func:`count_mcap`, :func:`topic_info`).  What the pass
does after damage is in :mod:`sensing.io.mcap_io.recovery`; the rules (channel naming, stamps,
what a damaged file yields) are in :mod:`sensing.io.mcap_io`.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import struct
import zlib
from array import array
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory

from sensing.io import ros2_schemas
from sensing.io.mcap_io.records import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    OP_STATISTICS,
    BoundedReader,
    McapChannel,
    McapSchema,
    decompress_errors,
    not_mcap_error,
    seconds_text,
)
from sensing.io.mcap_io.recovery import McapRecovery
from sensing.io.recording import Recording
from sensing.io.ros2_decode import (
    FAST_TEMPLATES,
    METADATA_RECORD,
    Assembler,
    CorruptData,
    Decoder,
    GenericDecoder,
    TemplateDecoder,
    json_loads,
    ros2_generic_decoder,
)
from sysid.errors import DataError, FileFormatError
from sysid.fileio import sha256_file

_BATCH = 8192  # unchunked messages per batch
_INFLATE_STEP = 1 << 14  # compressed bytes per decoder call when a damaged chunk is decoded as a stream


class JsonDecoderFactory(McapDecoderFactory):
    """Decoder factory for ``mcap.reader.make_reader``: JSON-encoded channels -> Python objects.

    Examples
    --------
    >>> from mcap.reader import make_reader  # doctest: +SKIP
    >>> reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])  # doctest: +SKIP
    """

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        """``json.loads`` for ``message_encoding == "json"``, else None."""
        return json_loads if message_encoding == "json" else None


def _make_decoder(chan: McapChannel, schema: McapSchema | None, asm: Assembler) -> Decoder | None:
    """The decoder for a channel, or None (the topic is then recorded as skipped)."""
    type_name = schema.name if schema is not None else ""
    asm.topic(chan.topic, type_name, chan.encoding)
    if chan.encoding == "json":
        return GenericDecoder(chan.topic, type_name or "json", asm, json_loads)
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
    if schema.encoding == "ros2idl" and canon in FAST_TEMPLATES:
        return TemplateDecoder(chan.topic, canon, asm, FAST_TEMPLATES[canon])
    if schema.encoding != "ros2msg":
        asm.skip(chan.topic, type_name, chan.encoding,
                 f"schema encoding {schema.encoding!r} is not supported for CDR (softarm reads 'ros2msg')")
        return None
    if canon in FAST_TEMPLATES:
        if ros2_schemas.definition_matches(canon, text):
            return TemplateDecoder(chan.topic, canon, asm, FAST_TEMPLATES[canon])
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
        fn = ros2_generic_decoder(name, text)
    except DataError as err:
        asm.skip(chan.topic, type_name, chan.encoding, str(err))
        return None
    return GenericDecoder(chan.topic, canon, asm, fn)


# ----------------------------------------------------------------------------------- the file pass
class _Sink(Protocol):
    """What a file pass delivers to (decoding for :func:`read_mcap`, counting for the summary)."""

    def channel(self, chan: McapChannel, schema: McapSchema | None) -> None:
        """Register a channel before its messages arrive."""

    def batch(self, cid: int, b: Any, arr: np.ndarray | None, starts: np.ndarray, lens: np.ndarray,
              logs: np.ndarray) -> None:
        """Messages of channel ``cid``: data at ``b[starts[i]:starts[i] + lens[i]]``, log times [ns]."""

    def problem(self, msg: str) -> None:
        """Something was damaged or lost."""


class _DecodeSink:
    """Decodes each channel's messages into an :class:`~sensing.io.ros2_decode.Assembler`."""

    def __init__(self, asm: Assembler) -> None:
        self.asm = asm
        self.decoders: dict[int, Decoder | None] = {}
        self.topic_of: dict[int, str] = {}

    def channel(self, chan: McapChannel, schema: McapSchema | None) -> None:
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


class McapPass(McapRecovery):
    """One linear pass over an MCAP file's bytes, with recovery after damage (:class:`McapRecovery`).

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
        self.schemas: dict[int, McapSchema] = {}
        self.channels: dict[int, McapChannel] = {}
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
        self._derr = decompress_errors()

    # ------------------------------------------------------------ records
    def _schema(self, b: Any, p: int, e: int) -> None:
        r = BoundedReader(b, p, e)
        sid = r.u16()
        name = r.string()
        enc = r.string()
        q, m = r.blob32()
        if sid != 0:
            self.schemas.setdefault(sid, McapSchema(sid, name, enc, bytes(b[q:q + m])))

    def _channel(self, b: Any, p: int, e: int) -> None:
        r = BoundedReader(b, p, e)
        cid = r.u16()
        sid = r.u16()
        topic = r.string()
        enc = r.string()
        if cid in self.channels:
            return
        chan = McapChannel(cid, sid, topic, enc)
        schema = None
        if sid != 0:
            schema = self.schemas.get(sid)
            if schema is None:
                self.channels[cid] = chan
                self.sink.channel(chan, McapSchema(sid, "", "missing", b""))
                return
        self.channels[cid] = chan
        self.sink.channel(chan, schema)

    def _record(self, op: int, b: Any, p: int, e: int, offset: int) -> None:
        if op == OP_SCHEMA:
            self._schema(b, p, e)
        elif op == OP_CHANNEL:
            self._channel(b, p, e)
        elif op == OP_CHUNK:
            self._chunk(b, p, e, offset)
        elif op == OP_HEADER:
            r = BoundedReader(b, p, e)
            self.profile = r.string()
            self.library = r.string()
        elif op == OP_STATISTICS:
            r = BoundedReader(b, p, e)
            self.statistics_count = r.u64()
            with contextlib.suppress(CorruptData):
                r.take(2 + 4 * 4 + 16)  # schema, channel, attachment, metadata, chunk counts; time span
                self.stat_counts = r.u16_u64_map()
        elif op == OP_METADATA:
            r = BoundedReader(b, p, e)
            name = r.string()
            self.metadata[name] = r.str_map()
        elif op == OP_FOOTER:
            self.footer = True
        elif op == OP_DATA_END:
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
                    raise CorruptData(f"{end - pos} stray bytes where a record should start")
                op, ln = unpack_head(b, pos)
                body = pos + 9
                if ln > end - body:
                    self.cut_op = op
                    if op == OP_CHUNK:
                        self._deliver(b, None, cids, starts, lens, logs)
                        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
                        self.cut_note = self._chunk(b, body, end, pos, cut=True)
                        raise CorruptData(f"the chunk at byte {pos} claims {ln} bytes but only {end - body} "
                                          "remain")
                    raise CorruptData(f"record (opcode 0x{op:02x}) at byte {pos} claims {ln} bytes "
                                      f"but only {end - body} remain")
                rend = body + ln
                if op == OP_MESSAGE:
                    if ln < 22:
                        raise CorruptData(f"message record at byte {pos} is only {ln} bytes long")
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
                        raise CorruptData(f"invalid opcode 0x00 at byte {pos}")
                    if len(cids):
                        self._deliver(b, None, cids, starts, lens, logs)
                        cids, starts, lens, logs = array("H"), array("q"), array("q"), array("Q")
                    try:
                        self._record(op, b, body, rend, pos)
                    except (CorruptData, struct.error) as err:  # framing intact: skip this record only
                        self.bad_chunks.append(f"record (opcode 0x{op:02x}) at byte {pos} is "
                                               f"unreadable ({err}) and was skipped")
                    if op == OP_CHUNK:
                        self.last_chunk = pos
                    elif op == OP_FOOTER:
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
                    raise CorruptData(f"{end - pos} stray bytes where a record should start")
                op, ln = unpack_head(b, pos)
                body = pos + 9
                if ln > end - body:
                    raise CorruptData(f"record (opcode 0x{op:02x}) at byte {pos} of its records claims {ln} "
                                      f"bytes but only {end - body} remain")
                if op == OP_MESSAGE:
                    if ln < 22:
                        raise CorruptData(f"message record at byte {pos} of its records is only {ln} bytes long")
                    cid, _seq, log = unpack_msg(b, body)
                    cids.append(cid)
                    starts.append(body + 22)
                    lens.append(ln - 22)
                    logs.append(log)
                elif op in (OP_SCHEMA, OP_CHANNEL):
                    recs.append((op, body, body + ln, pos))
                elif op == 0:
                    raise CorruptData(f"invalid opcode 0x00 at byte {pos} of its records")
                pos = body + ln
        except (CorruptData, struct.error) as err:
            return cids, starts, lens, logs, recs, str(err)
        return cids, starts, lens, logs, recs, None

    def _apply(self, b: Any, recs: list[tuple[int, int, int, int]], limit: int, offset: int) -> None:
        """Register the schema and channel records of a chunk that start before byte ``limit``."""
        for op, p, e, at in recs:
            if at >= limit:
                break
            try:
                self._record(op, b, p, e, at)
            except (CorruptData, struct.error) as err:  # framing intact: skip this record only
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
            except (*self._derr, CorruptData):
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
            r = BoundedReader(b, p, e)
            t0, t1, usize, crc = r.u64(), r.u64(), r.u64(), r.u32()
            comp = r.string()
            m = r.u64()
        except CorruptData:
            what = "the file ends inside its header" if cut else "its header is unreadable"
            span = self.chunk_spans.get(offset)
            lost = f"its messages (log times {seconds_text(span[0])} to {seconds_text(span[1])}) are lost" if span \
                else "its messages are lost"
            return bad(f"{where}: {what}; {lost}")
        span_txt = f"log times {seconds_text(t0)} to {seconds_text(t1)}"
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
        return self._salvage(raw, found, where=where, span_txt=span_txt, cut=cut, comp=comp, usize=usize,
                             m=m, have=have, derr=derr, crc_ok=crc_ok, e=e, offset=offset, t0=t0, t1=t1)

    @staticmethod
    def _zstd(data: memoryview, usize: int) -> bytes:
        import zstandard

        fcs = zstandard.frame_content_size(data)
        if fcs == usize:
            return zstandard.ZstdDecompressor().decompress(data)
        if fcs == -1:
            with zstandard.ZstdDecompressor().stream_reader(data) as rd:
                return rd.read(usize + 1)
        raise CorruptData(f"zstd frame says {fcs} bytes, chunk header says {usize}")

    # ------------------------------------------------------------ driver
    def run(self) -> None:
        """Read everything that can be read; problems go to the sink."""
        if self.n < 8 or bytes(self.b[:8]) != MAGIC:
            raise not_mcap_error(self.path, bytes(self.b[:64]))
        stop: str | None = None
        try:
            self._walk(self.b, 8, self.n)
        except (CorruptData, struct.error) as err:
            stop = str(err)
        if stop is None and not self.footer:
            stop = "the file ends without a footer (the recording was not closed cleanly)"
        elif stop is None and bytes(self.b[self.pos:self.n]) != MAGIC:
            stop = f"{self.n - self.pos} bytes follow the footer where the 8 closing magic bytes should be"
        if stop is not None and (self.data_end or self.cut_op == OP_DATA_END):
            # only the summary after the data section is cut or damaged: no message is lost
            self.sink.problem(f"{self.path}: the summary section is damaged at byte {self.pos} ({stop}); "
                              f"the data section was read completely ({self.messages} messages): only the "
                              "index and summary are damaged, no data are lost")
        elif stop is not None:
            read_before = self.messages
            recovered = self._recover(self.pos)
            extra = self.messages - read_before
            if self.cut_op == OP_MESSAGE_INDEX and not extra and self.last_chunk is not None:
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
                    if self.cut_op == OP_CHUNK:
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


def feed_mcap(path: Path, asm: Assembler) -> dict[str, Any]:
    """Decode one MCAP file into ``asm``; returns its per-file provenance."""
    fh, buf = _open_buffer(path)
    try:
        sink = _DecodeSink(asm)
        run = McapPass(path, buf, sink)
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


def feed_mcap_bytes(path: Path, data: bytes, asm: Assembler) -> dict[str, Any]:
    """Decode an MCAP file's bytes (e.g. decompressed from ``path``) into ``asm``; its provenance."""
    sink = _DecodeSink(asm)
    run = McapPass(path, data, sink)
    run.run()
    rec = run.metadata.get(METADATA_RECORD)
    if rec is not None:
        asm.apply_record(rec)
    return {"path": str(path), "bytes": len(data), "messages": run.messages, "format": "mcap"}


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
    asm = Assembler(stamps, on_error, topics)
    info = feed_mcap(path, asm)
    meta: dict[str, Any] = {"reader": "sensing.io.mcap_io.read_mcap", "format": "mcap",
                            "source": str(path), "sha256": info["sha256"], "files": [info]}
    return asm.finish(meta)


# ----------------------------------------------------------------------------------- topic summaries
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


class CountSink:
    """Collects each topic's log times (nothing is decoded) and what was damaged or lost."""

    def __init__(self) -> None:
        self.info: dict[str, tuple[str, str]] = {}
        self.topic_of: dict[int, str] = {}
        self.logs: dict[str, list[np.ndarray]] = {}
        self.problems: list[str] = []

    def channel(self, chan: McapChannel, schema: McapSchema | None) -> None:
        self.topic_of[chan.id] = chan.topic
        self.info.setdefault(chan.topic, (schema.name if schema else "", chan.encoding))
        self.logs.setdefault(chan.topic, [])

    def batch(self, cid: int, b: Any, arr: np.ndarray | None, starts: np.ndarray, lens: np.ndarray,
              logs: np.ndarray) -> None:
        self.logs[self.topic_of[cid]].append(logs.copy())

    def problem(self, msg: str) -> None:
        self.problems.append(msg)


def count_mcap(path: Path) -> CountSink:
    """One pass over an MCAP file that only collects log times per topic (nothing is decoded).

    What was damaged or lost is in the returned sink's ``problems`` (not warned here), topics in
    ``info`` (topic -> (message type, encoding)) and their log times in ``logs``.
    """
    fh, buf = _open_buffer(path)
    sink = CountSink()
    try:
        McapPass(path, buf, sink).run()
    finally:
        _close_buffer(fh, buf)
    return sink

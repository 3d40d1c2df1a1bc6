"""Damaged MCAP files: truncated, crashed (never closed), corrupted chunks, nothing recoverable.

What a damaged file still holds is worked out here independently of the reader under test: the
file's records are parsed by :func:`layout` below (chunks decompressed with the ``zstandard`` and
``lz4`` packages themselves), the chunk index of the intact file is read with mcap's own reader,
and what a cut compressed chunk can still give is what the packages' stream decoders yield for
its bytes before the cut.
"""

from __future__ import annotations

import io
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from sensing.io import ros2_schemas
from sensing.io.mcap_io import McapRecordingWriter, RecordingReadWarning, read_mcap, write_mcap
from sensing.io.recording import Channel, Recording
from sysid.errors import FileFormatError, ParameterError

T0 = 1_700_000_000_000_000_000
DT = 1_000_000  # 1 ms between messages of build(): distinct at the 1 ms resolution of the warnings
N = 600


# ------------------------------------------------------------------------- an independent parser
@dataclass(frozen=True)
class Msg:
    """One message record as the file lays it out."""

    topic: str
    log_time: int
    chunk: int  # file offset of its chunk record
    comp: str  # its chunk's compression
    data_start: int  # file offset of the chunk's (compressed) records field
    u_end: int  # end of the message record within the chunk's uncompressed records


def _inflate(comp: str, data: bytes) -> bytes:
    """What the packages' stream decoders yield for (possibly cut) compressed bytes."""
    if comp == "":
        return data
    if comp == "zstd":
        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    return lz4.frame.LZ4FrameDecompressor().decompress(data)


def layout(data: bytes) -> tuple[list[Msg], int]:
    """Every message of an intact MCAP file, and where the summary section starts."""
    topics: dict[int, str] = {}
    out: list[Msg] = []
    pos = 8
    while True:
        op, ln = struct.unpack_from("<BQ", data, pos)
        body = pos + 9
        if op == 0x04:
            cid = struct.unpack_from("<H", data, body)[0]
            (n,) = struct.unpack_from("<I", data, body + 4)
            topics[cid] = data[body + 8:body + 8 + n].decode()
        elif op == 0x06:
            (n,) = struct.unpack_from("<I", data, body + 28)
            comp = data[body + 32:body + 32 + n].decode()
            (m,) = struct.unpack_from("<Q", data, body + 32 + n)
            q = body + 40 + n
            raw = _inflate(comp, data[q:q + m])
            p = 0
            while p < len(raw):
                iop, iln = struct.unpack_from("<BQ", raw, p)
                if iop == 0x04:
                    cid = struct.unpack_from("<H", raw, p + 9)[0]
                    (k,) = struct.unpack_from("<I", raw, p + 13)
                    topics[cid] = raw[p + 17:p + 17 + k].decode()
                elif iop == 0x05:
                    cid, _seq, log = struct.unpack_from("<HIQ", raw, p + 9)
                    out.append(Msg(topics[cid], log, pos, comp, q, p + 9 + iln))
                p += 9 + iln
        elif op == 0x0F:  # data end: the summary follows
            return out, body + ln
        pos = body + ln


def expected(data: bytes, msgs: list[Msg], cut: int) -> list[tuple[str, int]]:
    """(topic, log time) of the messages a reader can recover from ``data[:cut]``: every message
    whose record lies wholly before the cut (in a compressed chunk: within what the decoder
    yields for the chunk's bytes before the cut)."""
    avail: dict[int, int] = {}
    out = []
    for m in msgs:
        if m.chunk not in avail:
            avail[m.chunk] = len(_inflate(m.comp, data[m.data_start:cut])) if cut > m.data_start else -1
        if m.u_end <= avail[m.chunk]:
            out.append((m.topic, m.log_time))
    return sorted(out)


def recovered(rec: Recording) -> list[tuple[str, int]]:
    """(topic, log time) of every sample read (one sample per message in these files)."""
    return sorted((rec[n].source, t) for n in rec.names for t in rec[n].t_ns.tolist())


def read_quietly(path: Path, **kw) -> tuple[Recording, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = read_mcap(path, **kw)
    return rec, [str(w.message) for w in caught if issubclass(w.category, RecordingReadWarning)]


# ------------------------------------------------------------------------- files written here
def recording(seconds: float = 4.0) -> Recording:
    """A multi-second recording: joint angles at 200 Hz, a tip pose at 50 Hz (no NaN)."""
    rng = np.random.default_rng(7)
    tq = 1_000_000_000 + np.arange(int(seconds * 200)) * 5_000_000
    tp = 1_000_000_000 + np.arange(int(seconds * 50)) * 20_000_000 + 1_000_000
    q = rng.normal(size=(tq.size, 6))
    pos = rng.normal(size=(tp.size, 3))
    quat = rng.normal(size=(tp.size, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return Recording({
        "/arm/q": Channel(tq, q, unit="rad", source="/arm/q", fields=tuple(f"q{i}" for i in range(6))),
        "/mocap/tip": Channel(tp, np.c_[pos, quat], unit="m", source="/mocap/tip",
                              fields=("x", "y", "z", "qx", "qy", "qz", "qw"), kind="pose"),
    }, (), {})


def check_values(rec: Recording, truth: Recording) -> None:
    """Every sample read carries the values written at its stamp.  Exact: float64 values are
    copied byte for byte through CDR, not computed."""
    for name in rec.names:
        got, want = rec[name], truth[name]
        idx = np.searchsorted(want.t_ns, got.t_ns)
        np.testing.assert_array_equal(want.t_ns[idx], got.t_ns)
        np.testing.assert_array_equal(got.values, want.values[idx])


def grid(msgs: list[Msg], n: int, summary_start: int, stride: int = 1) -> list[int]:
    """40 cuts spread over the file, plus both edges of every ``stride``-th message record (and of
    every message in compressed chunks' decoded blocks, through the spread cuts)."""
    cuts = set(np.linspace(9, n - 1, 40).astype(int).tolist())
    for m in msgs[::stride]:
        if m.comp == "":
            end = m.data_start + m.u_end
            cuts.update((end - 1, end))
    cuts.update({m.data_start for m in msgs})  # just the chunk headers
    cuts.update({summary_start - 1, summary_start, summary_start + 20, n - 5})
    return sorted(c for c in cuts if 8 < c < n)


CASES = [("none", 1.0), ("none", None), ("zstd", 1.0), ("zstd", None), ("lz4", 1.0), ("lz4", None)]


@pytest.mark.parametrize(("compression", "duration"), CASES)
def test_every_truncation_recovers_exactly_the_complete_records(tmp_path, compression, duration):
    every = (compression, duration) == ("none", 1.0)  # both edges of every record, else of a sample
    seconds = 1.5 if every else 3.0  # a shorter recording where every record is cut (time)
    truth = recording(seconds)
    src = write_mcap(truth, tmp_path / "src.mcap", compression=compression, chunk_duration_s=duration)
    data = src.read_bytes()
    msgs, summary_start = layout(data)
    assert len({m.chunk for m in msgs}) == (1 if duration is None else int(np.ceil(seconds)))  # 1 s chunks
    stride = 1 if every else 15
    p = tmp_path / "cut.mcap"
    for cut in grid(msgs, len(data), summary_start, stride):
        p.write_bytes(data[:cut])
        want = expected(data, msgs, cut)
        if not want:
            with pytest.raises(FileFormatError, match="no message could be recovered"):
                read_mcap(p, stamps="log")
            continue
        rec, warned = read_quietly(p, stamps="log")
        assert recovered(rec) == want, cut
        check_values(rec, truth)
        assert warned, cut  # a cut file never reads silently
        if cut >= summary_start:
            assert len(want) == len(msgs)
            assert any("no data are lost" in w for w in warned), (cut, warned)


def test_single_uncompressed_chunk_cut_at_10_50_90_99_percent(tmp_path):
    """The layout of the bundled data: one uncompressed chunk.  Each cut keeps every record before it."""
    truth = recording(4.0)
    src = write_mcap(truth, tmp_path / "src.mcap", compression="none", chunk_duration_s=None)
    data = src.read_bytes()
    msgs, summary_start = layout(data)
    (chunk,) = {m.chunk for m in msgs}
    t_end = max(m.log_time for m in msgs)
    p = tmp_path / "cut.mcap"
    for frac in (0.1, 0.5, 0.8):  # 0.9 lies in the index records after the chunk already
        cut = int(frac * len(data))
        p.write_bytes(data[:cut])
        want = expected(data, msgs, cut)
        assert 0 < len(want) < len(msgs)
        rec, warned = read_quietly(p, stamps="log")
        assert recovered(rec) == want
        check_values(rec, truth)
        last = max(t for _, t in want)
        (msg,) = warned
        assert f"the file ends inside the chunk at byte {chunk}" in msg
        assert f"recovered {len(want)} of its messages (up to log time {last * 1e-9:.3f} s)" in msg
        assert f"messages logged from {last * 1e-9:.3f} s to {t_end * 1e-9:.3f} s" in msg
    # 99 % (in the bundled files: inside the index records after the chunk) and the middle of
    # those index records: everything was read, and nothing is said to be lost
    data_end = msgs[-1].data_start + msgs[-1].u_end
    for cut in (int(0.99 * len(data)), (data_end + summary_start) // 2):
        p.write_bytes(data[:cut])
        rec, warned = read_quietly(p, stamps="log")
        assert len(recovered(rec)) == len(msgs)
        check_values(rec, truth)
        (msg,) = warned
        assert "lost" not in msg.replace("no data are lost", "")
        if cut < summary_start:
            assert "every message before that point was read" in msg and "only index records are cut" in msg
        else:
            assert "no data are lost" in msg


def test_cut_inside_summary_or_footer_says_no_data_lost(tmp_path):
    truth = recording(2.0)
    data = write_mcap(truth, tmp_path / "src.mcap").read_bytes()
    msgs, summary_start = layout(data)
    p = tmp_path / "cut.mcap"
    for cut in (summary_start - 3, summary_start, (summary_start + len(data)) // 2, len(data) - 20,
                len(data) - 1):  # DataEnd record, summary, footer, closing magic
        p.write_bytes(data[:cut])
        rec, warned = read_quietly(p, stamps="log")
        assert len(recovered(rec)) == len(msgs)
        check_values(rec, truth)
        assert rec["/arm/q"].unit == "rad"  # the metadata record is in the data section
        (msg,) = warned
        assert "only the index and summary are damaged, no data are lost" in msg, cut


def test_crash_loses_at_most_about_a_second(tmp_path):
    """A zstd file (the writer's default) cut anywhere in its data section: the messages lost
    among those wholly written before the cut span at most the 1 s chunk limit."""
    truth = recording(6.0)
    data = write_mcap(truth, tmp_path / "src.mcap").read_bytes()
    msgs, summary_start = layout(data)
    p = tmp_path / "cut.mcap"
    for cut in np.linspace(msgs[0].data_start + 1, summary_start, 25).astype(int).tolist():
        p.write_bytes(data[:cut])
        before = {(m.topic, m.log_time) for m in msgs if m.data_start < cut}  # its chunk had begun
        try:
            got = set(recovered(read_quietly(p, stamps="log")[0]))
        except FileFormatError:
            got = set()
        lost = sorted(t for _, t in before - got)
        if lost:
            assert lost[-1] - lost[0] <= 1_000_000_000, cut  # chunk span limit, in log time


# ------------------------------------------------------------------------- the writer's chunks
def test_writer_closes_chunks_by_time_span_and_size(tmp_path):
    truth = recording(5.5)
    path = write_mcap(truth, tmp_path / "a.mcap", compression="none")
    index = sorted(make_reader(path.open("rb")).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    spans = [(c.message_start_time, c.message_end_time) for c in index]
    assert all(t1 - t0 <= 1_000_000_000 for t0, t1 in spans)
    # a chunk is closed only when the next message is more than 1 s after its first message
    assert all(b[0] - a[0] > 1_000_000_000 for a, b in zip(spans, spans[1:]))
    assert len(index) == 6  # 5.5 s of messages
    # size limit: a chunk is closed once it holds chunk_size bytes of message records
    path = write_mcap(truth, tmp_path / "b.mcap", compression="none", chunk_size=4096, chunk_duration_s=None)
    index = make_reader(path.open("rb")).get_summary().chunk_indexes
    biggest = 31 + 200  # one message record here (9 + 22 header bytes, under 200 bytes of CDR)
    assert len(index) > 20
    assert all(c.uncompressed_size < 4096 + biggest + 2000 for c in index)  # + schema/channel records
    assert sorted(c.uncompressed_size for c in index)[len(index) // 2] >= 4096
    # no limit in time, the default size limit: one chunk
    path = write_mcap(truth, tmp_path / "c.mcap", compression="none", chunk_duration_s=None)
    assert len(make_reader(path.open("rb")).get_summary().chunk_indexes) == 1
    for p in ("a", "b", "c"):  # and each file reads back whole and silently
        with warnings.catch_warnings():
            warnings.simplefilter("error", RecordingReadWarning)
            check_values(read_mcap(tmp_path / f"{p}.mcap"), truth)


def test_streaming_writer_keeps_chunks_within_the_span(tmp_path):
    """Channels written one after the other go back in time; chunks still span at most 1 s."""
    truth = recording(3.0)
    with McapRecordingWriter(tmp_path / "s.mcap", compression="none", chunk_duration_s=0.5) as w:
        for name in truth.names:
            ch = truth[name]
            for part in np.array_split(np.arange(ch.n_samples), 4):  # pieces, as a recorder would
                w.write_channel(name, Channel(ch.t_ns[part], ch.values[part], unit=ch.unit, source=ch.source,
                                              fields=ch.fields, kind=ch.kind))
    index = make_reader((tmp_path / "s.mcap").open("rb")).get_summary().chunk_indexes
    assert all(c.message_end_time - c.message_start_time <= 500_000_000 for c in index)
    rec = read_mcap(tmp_path / "s.mcap")
    assert [rec[n].n_samples for n in truth.names] == [truth[n].n_samples for n in truth.names]
    check_values(rec, truth)


def test_writer_rejects_bad_chunk_limits(tmp_path):
    with pytest.raises(ParameterError, match="chunk_duration_s"):
        McapRecordingWriter(tmp_path / "x.mcap", chunk_duration_s=0.0)
    with pytest.raises(ParameterError, match="chunk_size"):
        McapRecordingWriter(tmp_path / "x.mcap", chunk_size=0)


# ------------------------------------------------------------------------- official writer files
def cdr_float64_array(values: list[float]) -> bytes:
    """Float64MultiArray in little-endian CDR, packed by hand: no dims, data_offset 0, then the data."""
    body = struct.pack("<III", 0, 0, len(values))
    body += b"\x00" * ((-len(body)) % 8)
    return b"\x00\x01\x00\x00" + body + struct.pack(f"<{len(values)}d", *values)


def build(compression: CompressionType = CompressionType.ZSTD, finish: bool = True,
          chunk_size: int = 3000, n: int = N,
          width: int = 2) -> tuple[bytes, list[tuple[int, int]], list[list[int]]]:
    """An MCAP written by mcap's own writer, its (chunk start, chunk end) list and each chunk's
    log times.  Message i is on /b when i % 3 == 0, else on /a, and carries [i, -i, ...]."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression)
    w.start(profile="ros2", library="test")
    sid = w.register_schema("std_msgs/msg/Float64MultiArray", "ros2msg",
                            ros2_schemas.schema_text("std_msgs/msg/Float64MultiArray").encode())
    ca = w.register_channel("/a", "cdr", sid)
    cb = w.register_channel("/b", "cdr", sid)
    for i in range(n):
        t = T0 + i * DT
        vals = [float(i), float(-i)] + [float(i + k) for k in range(width - 2)]
        w.add_message(ca if i % 3 else cb, log_time=t, publish_time=t, data=cdr_float64_array(vals))
    if not finish:
        w.flush()  # what a crashed recorder leaves: complete chunks, no summary, no footer
        return buf.getvalue(), [], []
    w.finish()
    data = buf.getvalue()
    summary = make_reader(io.BytesIO(data)).get_summary()
    index = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    chunks = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in index]
    # log times per chunk from the intact file's message index records (after each chunk)
    times = []
    for ci in index:
        ts = []
        for off in ci.message_index_offsets.values():
            (length,) = struct.unpack_from("<I", data, off + 9 + 2)
            ts += [struct.unpack_from("<Q", data, off + 9 + 6 + 16 * k)[0] for k in range(length // 16)]
        times.append(sorted(ts))
    return data, chunks, times


def all_times(rec) -> list[int]:
    return sorted(np.concatenate([rec[n].t_ns for n in rec.names]).tolist()) if rec.names else []


def check_build_values(rec) -> None:
    """/a and /b carry [i, -i, ...] at T0 + i DT (exact: values copied, not computed)."""
    for name in rec.names:
        ch = rec[name]
        i = (ch.t_ns - T0) // DT
        np.testing.assert_array_equal(ch.values[:, :2], np.c_[i, -i].astype(float))


def reference(data: bytes) -> list[int]:
    """Log times mcap's non-seeking reader yields before the damage stops it (whole chunks only)."""
    out = []
    try:
        for _s, _c, m in NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False):
            out.append(m.log_time)
    except Exception:  # noqa: BLE001 - the reference stops at the damage, whatever it raises
        pass
    return sorted(out)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE, CompressionType.LZ4])
def test_truncated_at_many_offsets(tmp_path, compression):
    data, chunks, times = build(compression)
    assert len(chunks) >= 8
    msgs, summary_start = layout(data)
    cuts = sorted(set(np.linspace(chunks[0][0] + 1, len(data) - 1, 45).astype(int).tolist()
                      + [e for _, e in chunks] + [e - 1 for _, e in chunks]))
    p = tmp_path / "cut.mcap"
    for cut in cuts:
        p.write_bytes(data[:cut])
        want = [t for _, t in expected(data, msgs, cut)]
        # never less than mcap's own reader, which reads whole chunks only
        whole = sorted(t for (_, end), ts in zip(chunks, times) if end <= cut for t in ts)
        assert reference(data[:cut]) == whole and set(whole) <= set(want)
        if not want:
            with pytest.raises(FileFormatError, match="no message could be recovered"):
                read_mcap(p)
            continue
        rec, msgs_w = read_quietly(p)
        assert all_times(rec) == sorted(want), cut
        check_build_values(rec)
        if cut < summary_start:  # the data section (which ends with the DataEnd record) is cut
            assert any("the data stop at byte" in m or "only index records are cut" in m for m in msgs_w), cut
        elif cut < len(data) - 8:  # only the summary is cut
            assert any("summary section is damaged" in m and "no data are lost" in m for m in msgs_w), cut


def test_crashed_recorder_without_summary(tmp_path):
    data, _, _ = build(finish=False)
    p = tmp_path / "crash.mcap"
    p.write_bytes(data)
    with pytest.warns(RecordingReadWarning, match="without a footer"):
        rec = read_mcap(p)
    assert all_times(rec) == reference(data)
    assert len(all_times(rec)) == N  # the flush wrote every message in complete chunks


def chunk_records(data: bytes, off: int) -> tuple[int, int, int]:
    """(start of the records field, its length, uncompressed size) of the chunk record at ``off``."""
    (usize,) = struct.unpack_from("<Q", data, off + 9 + 16)
    (n,) = struct.unpack_from("<I", data, off + 9 + 28)
    (m,) = struct.unpack_from("<Q", data, off + 9 + 32 + n)
    return off + 9 + 40 + n, m, usize


def test_uncompressed_chunk_damaged_in_a_message_header(tmp_path):
    """A flipped byte in the log time of a message mid-chunk: the message index locates it; the
    messages before it and every later chunk are read, the warning counts exactly what is lost."""
    data, chunks, times = build(CompressionType.NONE)
    msgs, _ = layout(data)
    k = len(chunks) // 2
    off = chunks[k][0]
    in_k = [m for m in msgs if m.chunk == off]
    j = len(in_k) // 2
    victim = in_k[j]
    # the record starts u_end - (9 + 22 + 36) bytes before its end (36 bytes of CDR for [i, -i])
    rec_start = victim.data_start + victim.u_end - (9 + 22 + len(cdr_float64_array([0.0, 0.0])))
    bad = bytearray(data)
    bad[rec_start + 9 + 6 + 3] ^= 0x40  # a byte of its log time
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))
    rec, warned = read_quietly(p)
    want = sorted([t for i, ts in enumerate(times) if i != k for t in ts] + [m.log_time for m in in_k[:j]])
    assert all_times(rec) == want
    check_build_values(rec)
    lost = in_k[j:]
    n_a = sum(m.topic == "/a" for m in lost)
    text = " ".join(warned)
    assert f"chunk at byte {off}" in text and f"recovered {j} of its messages" in text
    assert (f"lost {len(lost)} messages (/a: {n_a}, /b: {len(lost) - n_a}) logged "
            f"{lost[0].log_time * 1e-9:.3f} s to {lost[-1].log_time * 1e-9:.3f} s") in text


def test_uncompressed_chunk_damaged_in_a_value_is_dropped_whole(tmp_path):
    """A flipped byte inside a message's values cannot be located (only the chunk CRC sees it):
    that chunk's messages are dropped and counted, the values read are all right."""
    data, chunks, times = build(CompressionType.NONE)
    msgs, _ = layout(data)
    k = len(chunks) // 2
    off = chunks[k][0]
    in_k = [m for m in msgs if m.chunk == off]
    victim = in_k[len(in_k) // 2]
    bad = bytearray(data)
    bad[victim.data_start + victim.u_end - 3] ^= 0x40  # a high byte of its last float64
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))
    rec, warned = read_quietly(p)
    assert all_times(rec) == sorted(t for i, ts in enumerate(times) if i != k for t in ts)
    check_build_values(rec)
    text = " ".join(warned)
    assert "its CRC does not match" in text and "cannot be located" in text
    assert f"lost {len(in_k)} messages" in text


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_compressed_chunk_damaged_mid_way(tmp_path, compression):
    """Big compressed chunks (several decoder blocks each), garbage written into the middle of
    one.  A decoder can yield wrong bytes before it fails (lz4 does here), so nothing of that
    chunk is trusted; the warning lists exactly what is lost, every other chunk is read whole,
    and no value read is wrong."""
    data, chunks, times = build(compression, chunk_size=1 << 20, n=6000, width=64)
    assert len(chunks) >= 3
    k = 1
    off = chunks[k][0]
    q, m, usize = chunk_records(data, off)
    assert usize > 4 * 128 * 1024  # several zstd (128 KiB) and lz4 (64 KiB) blocks
    bad = bytearray(data)
    at = q + int(0.6 * m)
    bad[at:at + 64] = bytes(range(1, 65))
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(bad))
    rec, warned = read_quietly(p)
    check_build_values(rec)  # never a wrong value
    assert all_times(rec) == sorted(t for i, ts in enumerate(times) if i != k for t in ts)
    lost = times[k]
    n_b = sum((t - T0) // DT % 3 == 0 for t in lost)
    text = " ".join(warned)
    assert f"chunk at byte {off}" in text and "the damage in its compressed data cannot be located" in text
    assert (f"lost {len(lost)} messages (/a: {len(lost) - n_b}, /b: {n_b}) logged "
            f"{lost[0] * 1e-9:.3f} s to {lost[-1] * 1e-9:.3f} s") in text


def test_cut_compressed_chunk_yields_the_decoded_blocks(tmp_path):
    """A big zstd chunk cut at 70 %: its records in the blocks decoded before the cut are read."""
    data, chunks, times = build(CompressionType.ZSTD, chunk_size=1 << 22, n=6000, width=64)
    assert len(chunks) == 1
    msgs, _ = layout(data)
    q, m, _ = chunk_records(data, chunks[0][0])
    cut = q + int(0.7 * m)
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    want = sorted(t for _, t in expected(data, msgs, cut))
    assert 0 < len(want) < len(msgs)
    rec, warned = read_quietly(p)
    assert all_times(rec) == want
    check_build_values(rec)
    assert f"the file ends inside the chunk at byte {chunks[0][0]}" in " ".join(warned)


def test_broken_chunk_framing_recovers_later_chunks_through_the_summary(tmp_path):
    data, chunks, times = build()
    k = 3
    off, _ = chunks[k]
    bad = bytearray(data)
    struct.pack_into("<Q", bad, off + 1, 2**40)  # the chunk's record length is now absurd
    p = tmp_path / "len.mcap"
    p.write_bytes(bytes(bad))
    with pytest.warns(RecordingReadWarning) as caught:
        rec = read_mcap(p)
    text = " ".join(str(w.message) for w in caught)
    assert f"stop at byte {off}" in text and "summary index" in text
    assert "its records are intact and were all read" in text  # its own fields still frame it
    assert all_times(rec) == sorted(t for ts in times for t in ts)


def test_broken_framing_without_summary_recovers_by_scanning(tmp_path):
    data, chunks, times = build()
    k = 3
    off, _ = chunks[k]
    last_end = chunks[-1][1]
    bad = bytearray(data[:last_end])  # summary and footer gone too
    struct.pack_into("<Q", bad, off + 1, 2**40)
    p = tmp_path / "scan.mcap"
    p.write_bytes(bytes(bad))
    with pytest.warns(RecordingReadWarning, match="scanning for chunk records"):
        rec = read_mcap(p)
    assert all_times(rec) == sorted(t for ts in times for t in ts)


def test_on_error_modes(tmp_path):
    data, chunks, _ = build(CompressionType.NONE)
    p = tmp_path / "t.mcap"
    p.write_bytes(data[: chunks[4][0] + 500])  # inside chunk 4
    with pytest.raises(FileFormatError, match="stop at byte"):
        read_mcap(p, on_error="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning may escape
        rec = read_mcap(p, on_error="ignore")
    assert any(f"stop at byte {chunks[4][0]}" in m and "the file ends inside the chunk" in m
               for m in rec.metadata["warnings"])


def test_nothing_recoverable(tmp_path):
    data, chunks, _ = build()
    p = tmp_path / "head.mcap"
    p.write_bytes(data[: chunks[0][0] + 40])  # magic, header, part of the first chunk's header
    with pytest.raises(FileFormatError, match=r"head\.mcap: no message could be recovered"):
        read_mcap(p)

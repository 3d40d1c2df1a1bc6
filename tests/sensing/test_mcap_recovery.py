"""Damaged MCAP files: truncated, crashed (never closed), corrupted chunks, nothing recoverable.

The reference for "what a complete chunk holds" is independent of the reader under test: the
chunk index of the intact file (offset and length of every chunk) and mcap's own non-seeking
reader on the damaged bytes.
"""

from __future__ import annotations

import io
import struct
import warnings

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from sensing.io import ros2_schemas
from sensing.io.mcap_io import RecordingReadWarning, read_mcap
from sysid.errors import FileFormatError

T0 = 1_700_000_000_000_000_000
N = 600


def cdr_float64_array(values: list[float]) -> bytes:
    """Float64MultiArray in little-endian CDR, packed by hand: no dims, data_offset 0, then the data."""
    body = struct.pack("<III", 0, 0, len(values))
    body += b"\x00" * ((-len(body)) % 8)
    return b"\x00\x01\x00\x00" + body + struct.pack(f"<{len(values)}d", *values)


def build(compression: CompressionType = CompressionType.ZSTD, finish: bool = True,
          chunk_size: int = 3000) -> tuple[bytes, list[tuple[int, int]], list[list[int]]]:
    """An MCAP with many small chunks, its (chunk start, chunk end) list and each chunk's log times."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression)
    w.start(profile="ros2", library="test")
    sid = w.register_schema("std_msgs/msg/Float64MultiArray", "ros2msg",
                            ros2_schemas.schema_text("std_msgs/msg/Float64MultiArray").encode())
    ca = w.register_channel("/a", "cdr", sid)
    cb = w.register_channel("/b", "cdr", sid)
    for i in range(N):
        t = T0 + i * 1000
        w.add_message(ca if i % 3 else cb, log_time=t, publish_time=t, data=cdr_float64_array([i, -i]))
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


def reference(data: bytes) -> list[int]:
    """Log times mcap's non-seeking reader yields before the damage stops it."""
    out = []
    try:
        for _s, _c, m in NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False):
            out.append(m.log_time)
    except Exception:  # noqa: BLE001 - the reference stops at the damage, whatever it raises
        pass
    return sorted(out)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_truncated_at_many_offsets(tmp_path, compression):
    data, chunks, times = build(compression)
    assert len(chunks) >= 8
    cuts = sorted(set(np.linspace(chunks[0][0] + 1, len(data) - 1, 45).astype(int).tolist()
                      + [e for _, e in chunks] + [e - 1 for _, e in chunks]))
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)  # from the footer
    p = tmp_path / "cut.mcap"
    for cut in cuts:
        p.write_bytes(data[:cut])
        # every message of every chunk that ends at or before the cut
        want = sorted(t for (_, end), ts in zip(chunks, times) if end <= cut for t in ts)
        if not want:
            with pytest.raises(FileFormatError, match="no message could be recovered"):
                read_mcap(p)
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rec = read_mcap(p)
        assert all_times(rec) == want, cut
        assert all_times(rec) == reference(data[:cut]), cut
        msgs = [str(w.message) for w in caught if issubclass(w.category, RecordingReadWarning)]
        if cut < summary_start:  # the data section (which ends with the DataEnd record) is cut
            assert any("the data stop at byte" in m for m in msgs), cut
            assert any("stop at byte" in m for m in rec.metadata["warnings"])
        elif cut < len(data) - 8:  # only the summary is cut
            assert any("summary section is damaged" in m for m in msgs), cut
        # values stay attached to their stamps: /a carries data [i, -i] at T0 + 1000 i
        a = rec["/a"]
        i = (a.t_ns - T0) // 1000
        np.testing.assert_array_equal(a.values, np.c_[i, -i].astype(float))


def test_crashed_recorder_without_summary(tmp_path):
    data, _, _ = build(finish=False)
    p = tmp_path / "crash.mcap"
    p.write_bytes(data)
    with pytest.warns(RecordingReadWarning, match="without a footer"):
        rec = read_mcap(p)
    assert all_times(rec) == reference(data)
    assert len(all_times(rec)) == N  # the flush wrote every message in complete chunks


def test_corrupted_chunk_is_skipped_and_the_rest_read(tmp_path):
    data, chunks, times = build()
    k = len(chunks) // 2
    off, end = chunks[k]
    bad = bytearray(data)
    bad[(off + end) // 2] ^= 0xFF  # inside the compressed records: CRC or zstd catches it
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))
    with pytest.warns(RecordingReadWarning, match=rf"chunk at byte {off}"):
        rec = read_mcap(p)
    want = sorted(t for j, ts in enumerate(times) if j != k for t in ts)
    assert all_times(rec) == want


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
    want = sorted(t for j, ts in enumerate(times) if j != k for t in ts)
    assert all_times(rec) == want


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
    want = sorted(t for j, ts in enumerate(times) if j != k for t in ts)
    assert all_times(rec) == want


def test_on_error_modes(tmp_path):
    data, chunks, _ = build()
    p = tmp_path / "t.mcap"
    p.write_bytes(data[: chunks[4][1] + 5])
    with pytest.raises(FileFormatError, match="stop at byte"):
        read_mcap(p, on_error="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning may escape
        rec = read_mcap(p, on_error="ignore")
    assert any("stop at byte" in m for m in rec.metadata["warnings"])


def test_nothing_recoverable(tmp_path):
    data, chunks, _ = build()
    p = tmp_path / "head.mcap"
    p.write_bytes(data[: chunks[0][0] + 40])  # magic, header, part of the first chunk
    with pytest.raises(FileFormatError, match=r"head\.mcap: no message could be recovered"):
        read_mcap(p)

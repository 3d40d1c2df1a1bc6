"""Recovery of damaged and cut MCAP files: what a damaged chunk still holds, and the chunks after it.

:class:`McapRecovery` is mixed into the reading pass (:class:`~sensing.io.mcap_io.read.McapPass`),
whose state it shares:

- a damaged or cut chunk keeps the records wholly before the damage (:meth:`McapRecovery._salvage`):
  the damage is where the file ends, where the decompressor stops (zstd and lz4 stream decoders
  give the bytes decodable so far), or where the record framing breaks, whichever comes first;
  kept messages are checked against the chunk's message index where the file still has it
  (:meth:`McapRecovery._index_after`).  A damaged compressed stream, or a chunk whose records all
  parse but whose CRC does not match, has damage that cannot be located: none of its messages is
  kept;
- after a damaged stretch the pass goes on with the chunks after it (:meth:`McapRecovery._recover`),
  found through the summary index or by scanning for chunk records;
- what was lost is said from the file's message index and statistics
  (:meth:`McapRecovery._lost`, :meth:`McapRecovery._lost_by_statistics`).
"""

from __future__ import annotations

import struct
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.mcap_io.records import (
    FOOTER_LEN,
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_FOOTER,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    OP_STATISTICS,
    BoundedReader,
    McapChannel,
    seconds_text,
)
from sensing.io.ros2_decode import CorruptData


class McapRecovery:
    """The recovery half of the reading pass (see the module doc); mixed into
    :class:`~sensing.io.mcap_io.read.McapPass`, which provides the state below and the record
    methods used here (``_record``, ``_collect``, ``_apply``, ``_deliver``, ``_chunk``)."""

    path: Path
    b: Any  # the file's bytes
    n: int
    channels: dict[int, McapChannel]
    messages: int
    chunks: int
    bad_chunks: list[str]
    statistics_count: int | None
    stat_counts: dict[int, int]
    per_channel: dict[int, int]
    chunk_spans: dict[int, tuple[int, int]]
    compressions: set[str]
    done_chunks: set[int]
    cut_short: bool

    def _index_after(self, pos: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(record offsets, channel ids, log times) listed by the message index records at byte
        ``pos`` (those a writer puts after each chunk), sorted by offset; None if there are none."""
        b, n = self.b, self.n
        offs: list[np.ndarray] = []
        ids: list[np.ndarray] = []
        times: list[np.ndarray] = []
        while pos + 15 <= n and b[pos] == OP_MESSAGE_INDEX:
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
        return (f"{cids.size} messages ({', '.join(parts)}) logged {seconds_text(int(logs.min()))} to "
                f"{seconds_text(int(logs.max()))}")

    def _salvage(self, raw: Any, found: tuple[array, array, array, array, list[tuple[int, int, int, int]],
                                              str | None] | None,
                 *, where: str, span_txt: str, cut: bool, comp: str, usize: int, m: int, have: int,
                 derr: str | None, crc_ok: bool, e: int, offset: int, t0: int, t1: int) -> str:
        """Keep what a damaged or cut chunk holds before its damage; says what was recovered and lost.

        Called by ``_chunk`` for a chunk that is not intact: ``raw`` its decompressed records
        (``found`` what ``_collect`` made of them, if it ran), the header fields ``comp``,
        ``usize``, ``m`` (bytes of records), ``t0``, ``t1``; ``have`` bytes of records present,
        ``derr`` why decompression stopped, ``crc_ok`` whether the CRC matched; ``e`` the end of
        the record in the file (message index records follow it) at file byte ``offset``.  Listed
        in ``bad_chunks`` unless ``cut`` (the file ends inside the record).
        """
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
            got += f" (up to log time {seconds_text(int(kept_logs.max()))})"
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
            after = seconds_text(int(kept_logs.max())) if keep else seconds_text(t0)
            lost = f"lost the rest of it: messages logged from {after} to {seconds_text(t1)} (the file does not " \
                   "say how many)"
        if cut and have < m:  # said as the place where the data stop
            self.cut_short = True
            return f"{where} ({span_txt}); {got}; {lost}"
        note = f"{where} ({span_txt}): {why}; {got}; {lost}"
        if not cut:  # a cut chunk is said by the pass, as the place where the data stop
            self.bad_chunks.append(note)
        return note

    # ------------------------------------------------------------ after a damaged stretch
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

    def _recover(self, p: int) -> str:
        """Read chunks after a damaged stretch starting at byte ``p``; says how, or ''."""
        b, n = self.b, self.n
        if n >= 8 + FOOTER_LEN + 8 and bytes(b[n - 8:n]) == MAGIC and b[n - 8 - FOOTER_LEN] == OP_FOOTER:
            try:
                summary_start = struct.unpack_from("<Q", b, n - 8 - 20)[0]
                if p < summary_start < n - 8 - FOOTER_LEN:
                    offsets = self._summary(summary_start, n - 8 - FOOTER_LEN)
                    for off in offsets:
                        if off >= p and off not in self.done_chunks:
                            self._chunk_at(off)
                    return "through the summary index"
            except (CorruptData, struct.error):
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
                if q < p or b[q] != OP_CHUNK or q in self.done_chunks:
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
        lost = f"its messages (log times {seconds_text(span[0])} to {seconds_text(span[1])}) are lost" if span \
            else "its messages are lost"
        if off + 9 > self.n or self.b[off] != OP_CHUNK:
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
                raise CorruptData("summary record runs past the footer")
            if op == OP_CHUNK_INDEX:
                r = BoundedReader(b, body, rend)
                t0, t1, off = r.u64(), r.u64(), r.u64()
                offsets.append(off)
                self.chunk_spans[off] = (t0, t1)
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_STATISTICS, OP_METADATA):
                self._record(op, b, body, rend, pos)
            pos = rend
        return sorted(offsets)

"""Lines of text tables read in bounded blocks (:class:`TextLines`), rows split into fields, and
the delimiter and header sniffed from the first row.

Used by the CSV (:mod:`sensing.io.tables`), Motive and Vicon readers, so that a text file is never
held whole and a binary file is refused from its first block.
"""

from __future__ import annotations

import codecs
import csv
import hashlib
from collections.abc import Iterator
from pathlib import Path

from sensing.io.reader_common import NAN_TOKENS
from sysid.errors import FileFormatError

BLOCK_BYTES = 1 << 20
"""Bytes the text readers read at a time; the first block is also checked for binary content."""

MAX_LINE_CHARS = 16 << 20
"""A line longer than this (characters) is not a line of a text table."""

_OTHER_BREAKS = ("\r", "\v", "\f", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029")
"""Where :meth:`str.splitlines` breaks lines besides ``"\\n"``."""

_BINARY_CHARS = tuple(chr(c) for c in range(32) if chr(c) not in "\t\n\r\v\f") + ("\ufffd",)
"""Control characters and the replacement of undecodable bytes: rare in text, common in binary."""

_BINARY_FRACTION = 0.3
"""A first block with more than this fraction of :data:`_BINARY_CHARS` is binary (text has ~0)."""


def _last_break(s: str, end: int) -> int:
    """Index of the last line-break character in ``s[:end]``, -1 if none."""
    nl = s.rfind("\n", 0, end)
    best = nl
    for c in _OTHER_BREAKS:
        j = s.rfind(c, nl + 1, end)
        best = max(best, j)
    return best


class TextLines:
    """The lines of a text file, read block by block so that memory stays bounded.

    Iterating yields ``(lines, last)``: the complete lines of the next block of about
    :data:`BLOCK_BYTES` bytes, and whether they are the file's last lines.  The lines are those of
    ``path.read_bytes().decode("utf-8-sig", errors="replace").splitlines()`` (a BOM dropped,
    undecodable bytes replaced, every :meth:`str.splitlines` line break honoured), only never the
    whole file at once.

    Parameters
    ----------
    path
        The file.
    what
        What the file should be, for the errors (``"a text table (CSV)"``).
    block_bytes
        Bytes read at a time (default :data:`BLOCK_BYTES`).

    Attributes
    ----------
    truncated_tail : bool
        The text ends without ``"\\n"`` or ``"\\r"`` (a cut-off last line); set before the last
        lines are yielded.
    n_bytes : int
        Bytes read so far.
    sha256 : str
        Hex SHA-256 of the file's bytes, once every line was yielded (else ``""``).

    Raises
    ------
    FileFormatError
        From the block that shows that the file is not text: a NUL byte, a first block that is
        mostly control characters or undecodable bytes, or a line longer than
        :data:`MAX_LINE_CHARS`.  A multi-gigabyte binary file is thus refused after its first block.
    """

    def __init__(self, path: Path, what: str, block_bytes: int | None = None) -> None:
        self.path = Path(path)
        self.what = what
        self.block_bytes = int(block_bytes or BLOCK_BYTES)
        self.truncated_tail = False
        self.n_bytes = 0
        self.sha256 = ""
        self._hash = hashlib.sha256()

    def __iter__(self) -> Iterator[tuple[list[str], bool]]:
        pending: list[str] | None = None
        for lines in self._blocks():
            if pending is not None:
                yield pending, False
            pending = lines
        if pending is not None:
            yield pending, True

    def _refuse(self, why: str) -> FileFormatError:
        return FileFormatError(f"{self.path}: {why}, so it is not {self.what}; check the file")

    def _check_bytes(self, raw: bytes) -> None:
        nul = raw.find(b"\x00")
        if nul >= 0:
            utf16 = self.n_bytes == 0 and raw[:2] in (b"\xff\xfe", b"\xfe\xff")
            raise self._refuse(
                f"contains NUL bytes (the first at byte {self.n_bytes + nul})"
                + (" as UTF-16 text does (save it as UTF-8)" if utf16 else "")
            )

    def _check_first_text(self, text: str) -> None:
        n_bad = sum(text.count(c) for c in _BINARY_CHARS)
        if text and n_bad > _BINARY_FRACTION * len(text):
            raise self._refuse(
                f"{100 * n_bad / len(text):.0f}% of its first {len(text)} characters are control "
                "characters or bytes that are not UTF-8 (binary data)"
            )

    def _blocks(self) -> Iterator[list[str]]:
        decoder = codecs.getincrementaldecoder("utf-8-sig")(errors="replace")
        carry = ""
        last_char = ""
        with open(self.path, "rb") as fh:
            while True:
                raw = fh.read(self.block_bytes)
                final = not raw
                if raw:
                    self._check_bytes(raw)
                    self._hash.update(raw)
                first = self.n_bytes == 0
                self.n_bytes += len(raw)
                text = decoder.decode(raw, final=final)
                if first:
                    self._check_first_text(text)
                if text:
                    last_char = text[-1]
                s = carry + text if carry else text
                if final:
                    self.truncated_tail = last_char not in ("", "\n", "\r")
                    self.sha256 = self._hash.hexdigest()
                    lines = s.splitlines()
                    if lines:
                        yield lines
                    return
                cut = _last_break(s, len(s))
                if cut >= 0 and cut == len(s) - 1 and s[cut] == "\r":
                    cut = _last_break(s, cut)  # may be the first half of "\r\n": wait for the next block
                carry = s[cut + 1:]
                if len(carry) > MAX_LINE_CHARS:
                    raise self._refuse(
                        f"a line near byte {self.n_bytes} is longer than {MAX_LINE_CHARS >> 20} Mi characters"
                    )
                if cut >= 0:
                    yield s[:cut + 1].splitlines()


def split_rows(
    lines: list[str], ncol: int, delim: str = ",", truncated_tail: bool = False, *, skip_blank: bool = False
) -> tuple[list[list[str]], int, int]:
    """Split text rows into ``ncol`` fields each, counting the rows that do not fit.

    Trailing empty fields beyond ``ncol`` are dropped; a row with another field count is skipped and
    counted as malformed, or as truncated when it is the last line and ``truncated_tail`` says the
    file ends mid-line.  Quoted fields are honoured.

    Returns
    -------
    rows, n_malformed, n_truncated
    """
    rows: list[list[str]] = []
    malformed = truncated = 0
    for n_line, ln in enumerate(lines):
        if skip_blank and not ln.strip():
            continue
        toks = next(csv.reader([ln], delimiter=delim)) if '"' in ln else ln.split(delim)
        if len(toks) > ncol and not any(t.strip() for t in toks[ncol:]):
            toks = toks[:ncol]
        if len(toks) != ncol:
            if n_line == len(lines) - 1 and truncated_tail:
                truncated += 1
            else:
                malformed += 1
            continue
        rows.append(toks)
    return rows, malformed, truncated


def sniff_delimiter(line: str) -> str:
    """The delimiter of a table from its first row: the most frequent of ``,``, ``;``, tab (``,`` if none)."""
    counts = {d: line.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] else ","


def is_number(tok: str) -> bool:
    """Whether a cell reads as a number or a missing value (:data:`~sensing.io.reader_common.NAN_TOKENS`);
    a first row of such cells is data, not a header."""
    t = tok.strip()
    if t.lower() in NAN_TOKENS:
        return True
    try:
        float(t)
    except ValueError:
        return False
    return True

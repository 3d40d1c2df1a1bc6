"""CSV and Parquet tables <-> :class:`~sensing.io.recording.Recording`, and the functions every
table-like reader in :mod:`sensing.io` shares (units, gaps, time stamps).

Layout of a table
-----------------
One time column and one column per recorded value.  Columns are grouped into channels by the
prefix convention ``name.field`` (``arm.x``, ``arm.y`` -> channel ``arm`` with fields ``x, y``;
the split is at the *last* dot); a column without a dot is a one-field channel (field ``value``).
A trailing unit in brackets is read and converted to SI (``tip.x [mm]`` -> metres, see
:func:`si_scale`).  ``channels=`` (or a manifest) may group columns explicitly instead.

The time column is found by name (``t``, ``time``, ``timestamp``, ``stamp``, ``t_ns``, ``t_us``,
``t_ms``, ``t_s``, ``time_s``, ``%time``, ``Time (Seconds)``, ...; see :data:`TIME_NAMES`), or given
as ``time_column`` (name or 0-based index).  In a headerless file the first column is the time if
it never decreases.  Without a time column pass ``rate_hz`` (uniform samples from t = 0) or
``time_column``; otherwise :class:`~sysid.errors.DataError` says so.

Time units
----------
Declared by ``time_unit`` (``"ns"``, ``"us"``, ``"ms"``, ``"s"``), by the column name (``t_ns``,
``stamp_ms``, ``time [s]``, ``%time`` is ns as written by ``rostopic echo -p``) or detected by
:func:`detect_time_unit`:

1. *Unix epoch*: if every stamp lies within the years 1990-2100 for one unit (s: 6.3e8-4.1e9,
   ms: 6.3e11-4.1e12, us: 6.3e14-4.1e15, ns: 6.3e17-4.1e18) and the median step is between
   1 us and 100 s in that unit, that unit.
2. *Relative, integer-valued stamps*: the smallest unit among ns, us, ms, s in which the median
   step is at least 0.1 ms (i.e. assumes sample rates of at most 10 kHz).  Integer seconds at
   1 Hz are therefore read as milliseconds: declare ``time_unit="s"`` for such files.
3. *Relative, fractional stamps*: seconds if the median step is below 1, else milliseconds.

The detected unit and its reason are recorded in ``metadata["warnings"]``.

Missing and bad data
--------------------
Empty cells and ``nan``, ``-nan``, ``NaN``, ``NA``, ``null`` (:data:`NAN_TOKENS`) become NaN and are
listed as :class:`~sensing.io.recording.Gap` (reason ``"nan"``).  Rows with the wrong number of
fields or a cell that is not a number are skipped, and a truncated last line (no newline and too
few fields) too; a :class:`ReaderWarning` counts them.  Rows without a time stamp are skipped.
Stamps that go backwards are sorted (``on_unsorted="sort"``, reported) or refused
(``on_unsorted="error"``).  Repeated stamps keep the last row and are reported as gaps with reason
``"duplicate stamp"``.  Marker-like channels (kind ``pose`` or named ``markers/...``) that read
exactly 0, 0, 0 are taken as lost by the exporter (reason ``"zeros-as-missing"``, option
``zeros_as_missing``, on by default).

Memory
------
Files are streamed: CSV text in blocks of :data:`BLOCK_BYTES` (each parsed and kept as float
columns, the text dropped), Parquet in batches of rows, so peak memory is about three times the
parsed numbers, never the file size.  A block with a NUL byte, a first block of binary data or a
line longer than :data:`MAX_LINE_CHARS` ends the read with :class:`~sysid.errors.FileFormatError`;
data that do not fit in memory end it with a one-line :class:`~sysid.errors.DataError`.

Files written by :func:`write_csv` / :func:`write_parquet` carry the channels' kinds, units,
sources and gaps (comment lines ``# channel {...}`` / Parquet schema metadata) and read back
exactly; in them an empty cell (CSV) or null (Parquet) means "this channel has no sample at this
stamp" (multi-rate recordings share one time column), while ``nan`` is a recorded NaN.
"""

from __future__ import annotations

import codecs
import csv
import hashlib
import io
import json
import math
import re
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, ParameterError, SoftarmError
from sysid.fileio import atomic_write, sha256_file

__all__ = [
    "read_csv",
    "read_parquet",
    "write_csv",
    "write_parquet",
    "detect_time_unit",
    "to_ns",
    "decimal_to_ns",
    "si_scale",
    "gaps_from_mask",
    "zeros_as_missing_mask",
    "ReaderWarning",
    "TextLines",
    "too_big_error",
    "TIME_NAMES",
    "NAN_TOKENS",
    "POSE_FIELDS",
]

# ------------------------------------------------------------------------------------------------
# shared by the C3D, Motive, Vicon and HSA readers
# ------------------------------------------------------------------------------------------------


class ReaderWarning(UserWarning):
    """Something in a file was skipped or guessed; the recording says what in ``metadata``."""


NAN_TOKENS: frozenset[str] = frozenset(
    {"", "nan", "-nan", "+nan", "nan(ind)", "-nan(ind)", "na", "n/a", "null", "none", "#n/a"}
)
"""Cell texts read as a missing value (compared lower-case, stripped)."""

POSE_FIELDS: tuple[str, ...] = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""Field names of a ``pose`` channel: position then quaternion ``[qx, qy, qz, qw]``."""

TIME_UNITS: dict[str, int] = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}
"""Nanoseconds per unit."""

_TIME_UNIT_ALIASES = {
    "ns": "ns", "nsec": "ns", "nanoseconds": "ns", "nanosecond": "ns",
    "us": "us", "usec": "us", "µs": "us", "microseconds": "us", "microsecond": "us",
    "ms": "ms", "msec": "ms", "milliseconds": "ms", "millisecond": "ms",
    "s": "s", "sec": "s", "secs": "s", "seconds": "s", "second": "s",
}

TIME_NAMES: tuple[str, ...] = (
    "t", "time", "timestamp", "timestamps", "stamp", "stamps", "t_ns", "t_us", "t_ms", "t_s",
    "time_ns", "time_us", "time_ms", "time_s", "time_sec", "timestamp_ns", "timestamp_us",
    "timestamp_ms", "timestamp_s", "stamp_ns", "stamp_us", "stamp_ms", "stamp_s", "log_time",
    "log_time_ns", "header.stamp", "%time", "field.header.stamp", "sec", "secs", "seconds",
    "time (seconds)", "elapsed", "elapsed_s",
)
"""Column names recognised as the time column (case-insensitive, unit brackets removed)."""

_SI: dict[str, tuple[float, str]] = {
    "m": (1.0, "m"), "meter": (1.0, "m"), "meters": (1.0, "m"), "metre": (1.0, "m"),
    "metres": (1.0, "m"),
    "mm": (1e-3, "m"), "millimeter": (1e-3, "m"), "millimeters": (1e-3, "m"),
    "millimetre": (1e-3, "m"), "millimetres": (1e-3, "m"),
    "cm": (1e-2, "m"), "centimeter": (1e-2, "m"), "centimeters": (1e-2, "m"),
    "centimetre": (1e-2, "m"), "centimetres": (1e-2, "m"),
    "um": (1e-6, "m"), "µm": (1e-6, "m"), "micrometers": (1e-6, "m"),
    "in": (0.0254, "m"), "inch": (0.0254, "m"), "inches": (0.0254, "m"),
    "deg": (math.pi / 180.0, "rad"), "degree": (math.pi / 180.0, "rad"),
    "degrees": (math.pi / 180.0, "rad"),
    "n.mm": (1e-3, "N m"), "nmm": (1e-3, "N m"), "n mm": (1e-3, "N m"), "n*mm": (1e-3, "N m"),
    "n.m": (1.0, "N m"), "nm": (1.0, "N m"), "n m": (1.0, "N m"), "n*m": (1.0, "N m"),
    "kpa": (1e3, "Pa"), "mpa": (1e6, "Pa"), "bar": (1e5, "Pa"), "mbar": (1e2, "Pa"),
    "mv": (1e-3, "V"), "g": (1e-3, "kg"),
}


def si_scale(unit: str) -> tuple[float, str]:
    """Factor and SI unit for a unit written in a file.

    Parameters
    ----------
    unit
        The unit as written (``"mm"``, ``"Millimeters"``, ``"N.mm"``, ``"deg"``, ``"V"``, ...).

    Returns
    -------
    scale : float
        Multiply recorded values by this to get SI values.
    si_unit : str
        The SI unit (``"m"``, ``"N m"``, ``"rad"``, ``"Pa"``); unknown units are kept as written
        with scale 1 (``"V"``, ``"tick"``, ``"N"``).
    """
    key = unit.strip().lower()
    if key in _SI:
        return _SI[key]
    return 1.0, unit.strip()


def gaps_from_mask(name: str, t_ns: np.ndarray, missing: np.ndarray, reason: str) -> list[Gap]:
    """One :class:`Gap` per run of consecutive missing samples.

    Parameters
    ----------
    name
        Channel name.
    t_ns
        ``(N,)`` int64 sample times [ns].
    missing
        ``(N,)`` bool, True where the sample is missing.
    reason
        The gaps' reason.
    """
    missing = np.asarray(missing, dtype=bool)
    if not missing.any():
        return []
    edges = np.diff(np.r_[0, missing.astype(np.int8), 0])
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [Gap(name, int(t_ns[a]), int(t_ns[b]), int(b - a + 1), reason) for a, b in zip(starts, ends)]


def zeros_as_missing_mask(values: np.ndarray, position_columns: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """``(N,)`` True where the position columns are all exactly zero (a lost marker or body).

    Some exporters (Motive, Nexus, C3D writers) write 0, 0, 0 instead of an empty cell for a
    marker they lost; an exact zero in all three coordinates is never a real measurement.
    """
    pos = np.asarray(values)[:, list(position_columns)]
    return np.all(pos == 0.0, axis=1)


def mark_missing(
    name: str, t_ns: np.ndarray, values: np.ndarray, *, zeros: bool, position_columns: Sequence[int] = (0, 1, 2),
    copy: bool = True,
) -> tuple[np.ndarray, list[Gap]]:
    """NaN rows -> gaps ``"nan"``; with ``zeros``, all-zero positions -> NaN + ``"zeros-as-missing"``.

    ``copy=False`` lets a float64 ``values`` that the caller owns be changed in place.

    Returns
    -------
    values : numpy.ndarray
        ``(N, k)`` copy (or ``values`` itself) with zero rows set to NaN.
    gaps : list of Gap
    """
    values = np.array(values, dtype=np.float64, copy=copy)
    nan_rows = ~np.all(np.isfinite(values), axis=1)
    gaps = gaps_from_mask(name, t_ns, nan_rows, "nan")
    if zeros and values.shape[1] >= 3:
        zero_rows = zeros_as_missing_mask(values, position_columns) & ~nan_rows
        if zero_rows.any():
            values[zero_rows] = np.nan
            gaps += gaps_from_mask(name, t_ns, zero_rows, "zeros-as-missing")
    return values, gaps


def seconds_to_ns(t_s: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 [ns] from float seconds, rounded to the nearest nanosecond."""
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


def file_metadata(path: Path, reader: str, *, checksum: bool = True) -> dict[str, Any]:
    """Provenance every reader records: path, SHA-256 and reader name.

    With ``checksum=False`` the ``"sha256"`` entry is left empty for a reader that hashes the bytes
    as it streams them (:attr:`TextLines.sha256`), so that a file is read once, and a file it
    refuses is not read to the end.
    """
    return {"path": str(path), "sha256": sha256_file(path) if checksum else "", "reader": reader, "warnings": []}


def warn(meta: dict[str, Any], message: str) -> None:
    """Record a warning in ``meta["warnings"]`` and emit it as a :class:`ReaderWarning`."""
    meta.setdefault("warnings", []).append(message)
    warnings.warn(message, ReaderWarning, stacklevel=3)


def check_file(path: str | Path, suffixes: Iterable[str] = ()) -> Path:
    """The path as :class:`~pathlib.Path`, or :class:`FileFormatError` if it is not a file."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file; check the path")
    return path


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


def too_big_error(path: Path, what: str = "table") -> DataError:
    """The one-line error for a file whose data do not fit in memory (from a :class:`MemoryError`)."""
    try:
        size = f"{Path(path).stat().st_size / 2**20:,.0f} MiB file"
    except OSError:
        size = "file"
    return DataError(
        f"{path}: the {what} ({size}) does not fit in the memory available; split it into shorter "
        "recordings (e.g. by time) or read it where more memory is free"
    )


def guess_kind(fields: Sequence[str]) -> str:
    """Channel kind from field names: pose / orientation fields, else continuous."""
    f = tuple(x.lower() for x in fields)
    if f[:7] == POSE_FIELDS:
        return "pose"
    if f == ("qx", "qy", "qz", "qw"):
        return "orientation"
    return "continuous"


# ------------------------------------------------------------------------------------------------
# time units
# ------------------------------------------------------------------------------------------------

_EPOCH = {"s": (6.3e8, 4.1e9), "ms": (6.3e11, 4.1e12), "us": (6.3e14, 4.1e15), "ns": (6.3e17, 4.1e18)}


def normalise_time_unit(unit: str) -> str:
    """``"ns"``, ``"us"``, ``"ms"`` or ``"s"`` from a spelled-out unit, else :class:`ParameterError`."""
    key = str(unit).strip().lower()
    if key in _TIME_UNIT_ALIASES:
        return _TIME_UNIT_ALIASES[key]
    raise ParameterError(f"time_unit {unit!r} is not a time unit; use one of 'ns', 'us', 'ms', 's'")


def detect_time_unit(stamps: np.ndarray) -> tuple[str, str]:
    """Guess the unit of time stamps from their magnitude and spacing (rule in the module doc).

    Parameters
    ----------
    stamps
        ``(N,)`` stamps in an unknown unit (NaN ignored).

    Returns
    -------
    unit : str
        ``"ns"``, ``"us"``, ``"ms"`` or ``"s"``.
    reason : str
        A sentence saying why, for the recording's warnings.
    """
    v = np.asarray(stamps, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "s", "no finite stamps; assumed seconds"
    d = np.diff(v)
    d = d[d > 0]
    step = float(np.median(d)) if d.size else 0.0
    lo, hi = float(v.min()), float(v.max())
    for unit, (a, b) in _EPOCH.items():
        step_s = step * TIME_UNITS[unit] * 1e-9
        if a <= lo and hi <= b and (step == 0.0 or 1e-6 <= step_s <= 100.0):
            return unit, f"stamps look like Unix time in {unit} (years 1990-2100)"
    integer = bool(np.all(v == np.round(v)))
    if step == 0.0:
        return "s", "stamps do not advance; assumed seconds"
    if integer:
        for unit in ("ns", "us", "ms", "s"):
            if step * TIME_UNITS[unit] * 1e-9 >= 1e-4:
                return unit, (
                    f"integer stamps with median step {step:g}: read as {unit} "
                    f"({1e9 / (step * TIME_UNITS[unit]):.4g} Hz, rates above 10 kHz are not assumed)"
                )
        return "s", f"integer stamps with median step {step:g}: read as s"
    if step < 1.0:
        return "s", f"fractional stamps with median step {step:g}: read as s"
    return "ms", f"fractional stamps with median step {step:g} >= 1: read as ms"


def decimal_to_ns(text: Sequence[str] | np.ndarray, unit: str) -> np.ndarray | None:
    """``(N,)`` int64 [ns] from decimal strings, exactly (no float64 rounding), or ``None``.

    ``"1665510316.702"`` seconds becomes ``1665510316702000000`` ns, where a float64 would give
    ``...701999872``.  Digits below 1 ns are rounded half up.  Returns ``None`` if any string is not
    a plain decimal (exponents, NaN) or the value overflows int64 ns, so the caller can fall back
    to floats.
    """
    unit = normalise_time_unit(unit)
    parts = _Decimals.parse(text)
    return None if parts is None else parts.to_ns(unit)


_FRAC_DIGITS = 10
"""Fraction digits :class:`_Decimals` keeps: 9 for nanoseconds of seconds, 1 to round."""


@dataclass
class _Decimals:
    """Plain decimal numbers split exactly, so that blocks of a column can be parsed one by one
    and converted to nanoseconds once the column's unit is known."""

    negative: np.ndarray  # (N,) bool
    whole: np.ndarray  # (N,) int64, the digits before the point
    frac: np.ndarray  # (N,) int64, the first _FRAC_DIGITS digits after the point, zero-padded
    whole_max: float  # largest integer part, to refuse what overflows int64 ns

    @classmethod
    def parse(cls, text: Sequence[str] | np.ndarray) -> _Decimals | None:
        """Split ``(N,)`` strings, or ``None`` if one is not a plain decimal (or ``N == 0``)."""
        arr = np.asarray(text, dtype=str)
        if arr.size == 0:
            return None
        st = np.strings
        arr = st.strip(arr)
        body = st.lstrip(arr, "+-")
        whole, _, frac = st.partition(body, ".")
        ok = st.isdigit(whole) & (st.isdigit(frac) | (st.str_len(frac) == 0))
        if not ok.all() or np.any(st.str_len(arr) - st.str_len(body) > 1):
            return None
        frac = st.ljust(frac, _FRAC_DIGITS, "0")
        try:
            if int(np.max(st.str_len(whole))) > 19:
                return None  # beyond int64 nanoseconds; the float path reports it
            whole_max = float(np.max(whole.astype(np.float64)))
            if whole_max > 9.2e18:
                return None
            if hasattr(st, "slice"):  # numpy >= 2.3
                head = st.slice(frac, 0, _FRAC_DIGITS)
            else:
                head = np.array([f[:_FRAC_DIGITS] for f in frac.tolist()], dtype=str)
            parts = cls(st.startswith(arr, "-"), whole.astype(np.int64), head.astype(np.int64), whole_max)
        except (ValueError, OverflowError):  # digits that int() refuses (e.g. superscripts)
            return None
        return parts

    @classmethod
    def concat(cls, parts: Sequence[_Decimals]) -> _Decimals:
        """One column from its blocks, in order."""
        return cls(
            np.concatenate([p.negative for p in parts]), np.concatenate([p.whole for p in parts]),
            np.concatenate([p.frac for p in parts]), max(p.whole_max for p in parts),
        )

    def to_ns(self, unit: str) -> np.ndarray | None:
        """``(N,)`` int64 [ns] reading the numbers in ``unit``, or ``None`` if they overflow int64."""
        digits = {"s": 9, "ms": 6, "us": 3, "ns": 0}[normalise_time_unit(unit)]
        if self.whole_max * 10.0**digits > 9.2e18:
            return None  # beyond int64 nanoseconds; the float path reports it
        head = self.frac // np.int64(10 ** (_FRAC_DIGITS - digits))
        nxt = (self.frac // np.int64(10 ** (_FRAC_DIGITS - 1 - digits))) % 10
        out = self.whole * np.int64(10**digits) + head + (nxt >= 5)
        return np.where(self.negative, -out, out).astype(np.int64)


def to_ns(stamps: np.ndarray, unit: str) -> np.ndarray:
    """``(N,)`` int64 [ns] from stamps in ``unit`` (integers converted exactly)."""
    unit = normalise_time_unit(unit)
    factor = TIME_UNITS[unit]
    a = np.asarray(stamps)
    if np.issubdtype(a.dtype, np.integer):
        if a.size and int(np.max(np.abs(a.astype(np.float64)))) > 9.2e18 / factor:
            raise DataError(f"time stamps overflow int64 nanoseconds when read as {unit}; declare time_unit")
        return a.astype(np.int64) * np.int64(factor)
    a = a.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        out = np.round(a * float(factor))
    if np.any(np.abs(out[np.isfinite(out)]) > 9.2e18):
        raise DataError(f"time stamps overflow int64 nanoseconds when read as {unit}; declare time_unit")
    return np.where(np.isfinite(out), out, 0).astype(np.int64)


# ------------------------------------------------------------------------------------------------
# the table model shared by CSV and Parquet
# ------------------------------------------------------------------------------------------------


@dataclass
class _Table:
    """Columns read from a file before they become channels."""

    names: list[str]
    values: list[np.ndarray]  # float64 per column
    absent: list[np.ndarray]  # bool per column: empty cell / null (not "nan")
    exact_int: dict[int, np.ndarray]  # column index -> int64 values when every cell is an integer
    softarm: dict[str, Any] | None  # channel/gap directives of files written by softarm
    headerless: bool
    ns_columns: frozenset[int] = frozenset()  # columns that are typed timestamps [ns]
    decimal_time: tuple[int, _Decimals] | None = None  # CSV only: (column, its cells split exactly)


_UNIT_RE = re.compile(r"^(?P<base>.*?)\s*[\[(](?P<unit>[^\[\]()]*)[\])]\s*$")


def _split_unit(name: str) -> tuple[str, str]:
    m = _UNIT_RE.match(name)
    if m and m.group("base"):
        return m.group("base").strip(), m.group("unit").strip()
    return name.strip(), ""


def _find_time_column(table: _Table, time_column: str | int | None) -> int | None:
    names = table.names
    if time_column is not None:
        if isinstance(time_column, (int, np.integer)) and not isinstance(time_column, bool):
            if not 0 <= int(time_column) < len(names):
                raise ParameterError(
                    f"time_column={time_column} is out of range: the file has {len(names)} columns (0-based)"
                )
            return int(time_column)
        for i, n in enumerate(names):
            if n == time_column or _split_unit(n)[0] == time_column:
                return i
        raise DataError(
            f"time_column {time_column!r} is not a column; columns are {', '.join(names[:20])}"
            + (" ..." if len(names) > 20 else "")
        )
    if table.headerless:
        if table.values and len(table.values[0]) > 1:
            col = table.values[0]
            ok = col[np.isfinite(col)]
            if ok.size > 1 and np.all(np.diff(ok) >= 0):
                return 0
        return None
    for i, n in enumerate(names):
        base, _ = _split_unit(n)
        if base.lower() in TIME_NAMES:
            return i
    return None


def _time_unit_from_name(name: str) -> str | None:
    base, unit = _split_unit(name)
    if unit:
        key = unit.lower()
        if key in _TIME_UNIT_ALIASES:
            return _TIME_UNIT_ALIASES[key]
    low = base.lower()
    if low == "%time":
        return "ns"
    if low == "time (seconds)":
        return "s"
    m = re.search(r"[_.](ns|us|ms|s|sec|secs|nsec|usec|msec|seconds)$", low)
    if m:
        return _TIME_UNIT_ALIASES[m.group(1)]
    if low in ("sec", "secs", "seconds"):
        return "s"
    return None


def _table_to_recording(
    table: _Table,
    meta: dict[str, Any],
    *,
    time_column: str | int | None,
    time_unit: str | None,
    rate_hz: float | None,
    channels: Mapping[str, Sequence[str]] | None,
    units: Mapping[str, str] | None,
    zeros_as_missing: bool,
    on_unsorted: str,
    what: str,
) -> Recording:
    n_rows = len(table.values[0]) if table.values else 0
    tcol = _find_time_column(table, time_column)
    if tcol is None and rate_hz is None:
        raise DataError(
            f"{what}: no time column found (looked for {', '.join(TIME_NAMES[:8])}, ...); "
            "pass time_column='<name>' or an index, or rate_hz=<Hz> for uniformly sampled rows, "
            "or set [reader] time_column in the manifest"
        )
    if tcol is not None:
        tname = table.names[tcol]
        unit = normalise_time_unit(time_unit) if time_unit else _time_unit_from_name(tname)
        if unit is None and tcol in table.ns_columns:
            unit = "ns"
        raw = table.exact_int.get(tcol)
        tvals = table.values[tcol]
        if unit is None:
            unit, reason = detect_time_unit(tvals)
            meta["warnings"].append(f"time unit of column {tname!r}: {reason}; pass time_unit= to override")
        meta["time_unit"] = unit
        meta["time_column"] = tname
        no_time = ~np.isfinite(tvals)
        exact = None
        if raw is None and table.decimal_time is not None and table.decimal_time[0] == tcol and not no_time.any():
            exact = table.decimal_time[1].to_ns(unit)
        table.decimal_time = None  # consumed
        t_ns = exact if exact is not None else to_ns(raw if raw is not None else tvals, unit)
        if no_time.any():
            warn(meta, f"{what}: skipped {int(no_time.sum())} rows without a time stamp in {tname!r}")
    else:
        if rate_hz is None or not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ParameterError(f"rate_hz must be a positive number of Hz, got {rate_hz!r}")
        t_ns = np.round(np.arange(n_rows) * (1e9 / float(rate_hz))).astype(np.int64)
        no_time = np.zeros(n_rows, dtype=bool)
        meta["time_column"] = None
        meta["rate_hz"] = float(rate_hz)

    keep = ~no_time
    order = np.arange(n_rows)[keep]
    t_ns = t_ns[keep]
    back = int(np.sum(np.diff(t_ns) < 0)) if t_ns.size > 1 else 0
    if back:
        if on_unsorted == "error":
            raise DataError(
                f"{what}: time goes backwards {back} times; sort the file or pass on_unsorted='sort'"
            )
        idx = np.argsort(t_ns, kind="stable")
        t_ns, order = t_ns[idx], order[idx]
        warn(meta, f"{what}: time went backwards {back} times; rows were sorted by time")
    dup_gaps_mask = np.zeros(t_ns.size, dtype=bool)
    if t_ns.size > 1 and not table.softarm:
        dup = np.r_[t_ns[1:] == t_ns[:-1], False]  # True where the next row has the same stamp
        if dup.any():
            dup_gaps_mask = dup
            warn(meta, f"{what}: {int(dup.sum())} rows repeat the stamp of the next row; the last one is kept")
    keep2 = ~dup_gaps_mask
    t_dup = t_ns[dup_gaps_mask]

    # group columns into channels
    data_cols = [i for i in range(len(table.names)) if i != tcol]
    groups: dict[str, list[tuple[int, str]]] = {}
    units_of: dict[str, str] = {}
    scales: dict[int, float] = {}
    if channels:
        by_name = {n: i for i, n in enumerate(table.names)}
        for cname, cols in channels.items():
            for c in cols:
                if c not in by_name:
                    raise DataError(
                        f"{what}: channel {cname!r} names column {c!r}, which is absent; columns are "
                        + ", ".join(table.names[:20])
                    )
                groups.setdefault(cname, []).append((by_name[c], _split_unit(c)[0]))
    else:
        for i in data_cols:
            base, unit = _split_unit(table.names[i])
            if "." in base and not table.headerless:
                cname, fld = base.rsplit(".", 1)
                if not cname:
                    cname, fld = base, "value"
            else:
                cname, fld = base, "value"
            if unit:
                s, si = si_scale(unit)
                scales[i] = s
                prev = units_of.get(cname)
                if prev is not None and prev != si:
                    cname = base  # mixed units: the column becomes its own channel
                    fld = "value"
                units_of[cname] = si
            groups.setdefault(cname, []).append((i, fld))

    directives = (table.softarm or {}).get("channels", {})
    # a column is released once its last channel is built, so that the table and the channels are
    # not both held whole (the table is this function's to consume)
    last_use = {i: cname for cname, cols in groups.items() for i, _ in cols}
    all_kept = bool(keep2.all())
    chans: dict[str, Channel] = {}
    gaps: list[Gap] = []
    types: dict[str, str] = {}
    for cname, cols in groups.items():
        fields = tuple(f for _, f in cols)
        if len(set(fields)) != len(fields):
            fields = tuple(f"{f}{k}" if fields.count(f) > 1 else f for k, f in enumerate(fields))
        vals = np.empty((order.size, len(cols)))
        for c, (i, _) in enumerate(cols):
            np.take(table.values[i], order, out=vals[:, c])
            if scales.get(i, 1.0) != 1.0:
                vals[:, c] *= scales[i]
        d = directives.get(cname)
        if table.softarm and d is not None:
            absent = np.column_stack([table.absent[i][order] for i, _ in cols])
            sampled = ~np.all(absent, axis=1)
            ch = Channel(
                t_ns[sampled], vals[sampled], unit=d.get("unit", ""), source=d.get("source", ""),
                fields=tuple(d.get("fields", fields)), kind=d.get("kind", "continuous"),
            )
            chans[cname] = ch
            types[cname] = d.get("type", "table")
            continue
        for i, _ in cols:
            if last_use[i] == cname and i != tcol:
                table.values[i] = table.absent[i] = np.zeros(0)
        if not all_kept:
            vals = vals[keep2]
        tt = t_ns if all_kept else t_ns[keep2]
        kind = guess_kind(fields)
        if kind == "pose" and len(fields) == 7:
            fields = POSE_FIELDS
        marker_like = kind == "pose" or cname.startswith("markers/")
        vals, g = mark_missing(cname, tt, vals, zeros=zeros_as_missing and marker_like, copy=False)
        gaps += g
        if t_dup.size:
            gaps += gaps_from_mask(cname, t_dup, np.ones(t_dup.size, bool), "duplicate stamp")
        unit = (units or {}).get(cname, units_of.get(cname, ""))
        src = ",".join(table.names[i] for i, _ in cols)
        chans[cname] = Channel(tt, vals, unit=unit, source=src, fields=fields, kind=kind)
        types[cname] = "table column" if len(cols) == 1 else "table columns"
    if table.softarm:
        for gd in table.softarm.get("gaps", []):
            try:
                gaps.append(Gap(str(gd["channel"]), int(gd["start_ns"]), int(gd["end_ns"]),
                                int(gd["n_missing"]), str(gd["reason"])))
            except (KeyError, TypeError, ValueError) as err:
                raise FileFormatError(f"{what}: a '# gap' line is malformed ({gd!r}); remove it") from err
        for k, v in (table.softarm.get("metadata") or {}).items():
            meta.setdefault(k, v)
    if not chans:
        raise DataError(f"{what}: no data columns besides the time column; check the delimiter and header")
    meta["channel_types"] = types
    return Recording(chans, tuple(gaps), meta)


# ------------------------------------------------------------------------------------------------
# CSV
# ------------------------------------------------------------------------------------------------

_SOFTARM_TAG = "softarm-csv 1"


def _is_number(tok: str) -> bool:
    t = tok.strip()
    if t.lower() in NAN_TOKENS:
        return True
    try:
        float(t)
    except ValueError:
        return False
    return True


def _parse_numeric(tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strings ``(N, k)`` -> floats, absent mask (empty cells), bad mask (not a number)."""
    stripped = np.char.strip(tokens)
    low = np.char.lower(stripped)
    absent = stripped == ""
    is_nan = np.isin(low, list(NAN_TOKENS))
    clean = np.where(is_nan, "nan", stripped)
    bad = np.zeros(tokens.shape, dtype=bool)
    try:
        out = clean.astype(np.float64)
    except ValueError:
        out = np.full(tokens.shape, np.nan)
        for j in range(tokens.shape[1]):
            col = clean[:, j]
            try:
                out[:, j] = col.astype(np.float64)
            except ValueError:
                for i, tok in enumerate(col):
                    try:
                        out[i, j] = float(tok)
                    except ValueError:
                        bad[i, j] = True
    return out, absent, bad


def _sniff_delimiter(line: str) -> str:
    counts = {d: line.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] else ","


class _NotClean(Exception):
    """A block of a CSV file needs the tolerant parser, so the whole file does."""


def _softarm_directives(path: Path, comments: list[str]) -> dict[str, Any] | None:
    """The channel / gap / metadata directives of a file written by :func:`write_csv`, else ``None``."""
    if not comments or comments[0] != _SOFTARM_TAG:
        return None
    softarm: dict[str, Any] = {"channels": {}, "gaps": [], "metadata": {}}
    for c in comments[1:]:
        key, _, payload = c.partition(" ")
        try:
            obj = json.loads(payload)
        except json.JSONDecodeError as err:
            raise FileFormatError(f"{path}: comment line '# {c[:40]}' is not valid JSON; remove it") from err
        if key == "channel" and isinstance(obj, dict) and "name" in obj:
            softarm["channels"][str(obj["name"])] = obj
        elif key == "gap" and isinstance(obj, dict):
            softarm["gaps"].append(obj)
        elif key == "metadata" and isinstance(obj, dict):
            softarm["metadata"].update(obj)
    return softarm


def _time_candidate(names: list[str], headerless: bool, time_column: str | int | None) -> int | None:
    """The column that will be the time column if any (decided from the names alone), else ``None``."""
    if headerless and time_column is None:
        return 0  # taken if it never decreases, which only the whole column tells
    try:
        return _find_time_column(_Table(names, [], [], {}, None, headerless=headerless), time_column)
    except SoftarmError:
        return None  # reported by _table_to_recording


class _Columns:
    """Parsed blocks of a table, kept per column and joined at the end (peak: the data + one column)."""

    def __init__(self, k: int, time_col: int | None) -> None:
        self.values: list[list[np.ndarray]] = [[] for _ in range(k)]
        self.absent: list[list[np.ndarray]] = [[] for _ in range(k)]
        self.time_col = time_col
        self.decimals: list[_Decimals] | None = [] if time_col is not None else None
        self.n_rows = 0

    def add(self, vals: np.ndarray, absent: np.ndarray, column_text: Any) -> None:
        if vals.shape[0] == 0:
            return
        for j in range(vals.shape[1]):
            self.values[j].append(np.ascontiguousarray(vals[:, j]))
            self.absent[j].append(np.ascontiguousarray(absent[:, j]))
        self.n_rows += vals.shape[0]
        if self.decimals is not None:
            parts = _Decimals.parse(column_text(self.time_col))
            if parts is None:
                self.decimals = None  # one cell is not a plain decimal: the float path, as for the whole
            else:
                self.decimals.append(parts)

    def join(self) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, _Decimals] | None]:
        values, absent = [], []
        for j in range(len(self.values)):
            values.append(np.concatenate(self.values[j]) if self.values[j] else np.zeros(0))
            absent.append(np.concatenate(self.absent[j]) if self.absent[j] else np.zeros(0, dtype=bool))
            self.values[j], self.absent[j] = [], []
        dec = None
        if self.decimals and self.time_col is not None:
            dec = (self.time_col, _Decimals.concat(self.decimals))
        self.decimals = None
        return values, absent, dec


def _read_csv_table(
    path: Path, header: bool | None, delimiter: str | None, meta: dict[str, Any],
    time_column: str | int | None = None,
) -> _Table:
    """Parse a CSV file block by block: through the pandas C parser if every row is clean, else
    (the file is read again) row by row, skipping and counting the rows that do not parse."""
    try:
        return _scan_csv(path, header, delimiter, meta, time_column, fast=True)
    except _NotClean:
        return _scan_csv(path, header, delimiter, meta, time_column, fast=False)


def _scan_csv(
    path: Path, header: bool | None, delimiter: str | None, meta: dict[str, Any],
    time_column: str | int | None, *, fast: bool,
) -> _Table:
    source = TextLines(path, "a text table (CSV)")
    blocks = iter(source)
    comments: list[str] = []
    body_start = 0
    first: str | None = None
    rest: list[str] = []
    rest_last = True
    for lines, last in blocks:
        i = 0
        while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
            if lines[i].startswith("#"):
                comments.append(lines[i][1:].strip())
            i += 1
        body_start += i
        if i < len(lines):
            first, rest, rest_last = lines[i], lines[i + 1:], last
            break
    if first is None:
        raise DataError(f"{path}: the file holds no rows; check that it is the right file")
    softarm = _softarm_directives(path, comments)
    delim = delimiter or _sniff_delimiter(first)
    first_row = next(csv.reader([first], delimiter=delim))
    if header is None:
        header = not all(_is_number(tok) for tok in first_row)
    if header:
        names = [n.strip() or f"col{i}" for i, n in enumerate(first_row)]
        while len(names) > 1 and names[-1].startswith("col") and not first_row[len(names) - 1].strip():
            names.pop()  # trailing delimiters in the header
        seen: dict[str, int] = {}
        for i, n in enumerate(names):
            if n in seen:
                seen[n] += 1
                names[i] = f"{n}_{seen[n]}"
            else:
                seen[n] = 0
        data_first = rest
        first_line_no = body_start + 2
    else:
        names = [f"col{i}" for i in range(len(first_row))]
        data_first = [first, *rest]
        first_line_no = body_start + 1
    del rest
    k = len(names)
    columns = _Columns(k, _time_candidate(names, not header, time_column))
    malformed = truncated = 0

    def parse(lines: list[str], tail: bool) -> None:
        nonlocal malformed, truncated
        if fast:
            res = _fast_parse(lines, k, delim)
            if res is None:
                raise _NotClean
            columns.add(*res)
        else:
            vals, absent, column_text, n_bad, n_cut = _tolerant_parse(lines, k, delim, tail)
            malformed += n_bad
            truncated += n_cut
            columns.add(vals, absent, column_text)

    def chunks() -> Iterator[tuple[list[str], bool]]:
        yield data_first, rest_last
        yield from blocks

    # the last non-blank line may be cut off: hold each block back until the next one has rows
    pending: list[str] | None = None
    for lines, _ in chunks():
        lines = [ln for ln in lines if ln.strip()]
        if not lines:
            continue
        if pending is not None:
            parse(pending, False)
        pending = lines
    data_first = []
    if pending is not None:
        parse(pending, source.truncated_tail)
    if malformed:
        warn(meta, f"{path.name}: skipped {malformed} malformed rows (wrong number of fields or not a "
                   f"number; data start at line {first_line_no})")
    if truncated:
        warn(meta, f"{path.name}: skipped a truncated last line (the file ends mid-row)")
    meta["rows_skipped"] = malformed + truncated
    if columns.n_rows == 0:
        raise DataError(f"{path}: no readable data rows ({malformed + truncated} malformed); check the delimiter")
    meta["sha256"] = source.sha256
    values, absent, decimal_time = columns.join()
    return _Table(names, values, absent, {}, softarm, headerless=not header, decimal_time=decimal_time)


_FAST_NA = sorted({v for t in NAN_TOKENS for v in (t, t.upper(), t.title(), t.capitalize())} | {"NaN", "-NaN"})


def _fast_parse(lines: list[str], k: int, delim: str) -> tuple[np.ndarray, np.ndarray, Any] | None:
    """Clean files (every row has k fields, no quotes, only numbers and NaN spellings) through the
    pandas C parser; ``None`` sends the file to :func:`_tolerant_parse`."""
    import pandas as pd

    if not lines:
        return None
    text = "\n".join(lines) + "\n"
    if '"' in text:
        return None
    raw = text.encode("utf-8")
    b = np.frombuffer(raw, dtype=np.uint8)
    is_sep = (b == ord(delim)) | (b == 10)
    seps = np.flatnonzero(is_sep)
    if seps.size != len(lines) * k:
        return None
    seps = seps.reshape(len(lines), k)
    if not np.all(b[seps[:, -1]] == 10) or np.any(b[seps[:, :-1]] == 10):
        return None  # some row has a different number of fields
    try:
        df = pd.read_csv(io.BytesIO(raw), header=None, names=list(range(k)), sep=delim, dtype=np.float64,
                         na_values=_FAST_NA, keep_default_na=False, engine="c", skip_blank_lines=False)
    except (ValueError, pd.errors.ParserError):
        return None
    vals = df.to_numpy(dtype=np.float64)
    if vals.shape != (len(lines), k):
        return None
    starts = np.empty_like(seps)
    starts.flat[0] = 0
    starts.flat[1:] = seps.flat[:-1] + 1
    absent = (seps - starts) == 0

    def column_text(j: int) -> np.ndarray:
        return np.array([raw[a:e].decode("utf-8") for a, e in zip(starts[:, j], seps[:, j])], dtype=str)

    return vals, absent, column_text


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


def _tolerant_parse(
    lines: list[str], k: int, delim: str, truncated_tail: bool
) -> tuple[np.ndarray, np.ndarray, Any, int, int]:
    """Row by row: rows with the wrong field count or a non-number are skipped and counted."""
    rows, malformed, truncated = split_rows(lines, k, delim, truncated_tail)
    if not rows:
        return np.zeros((0, k)), np.zeros((0, k), dtype=bool), None, malformed, truncated
    arr = np.array(rows, dtype=str)
    vals, absent, bad = _parse_numeric(arr)
    bad_rows = np.any(bad, axis=1)
    if bad_rows.any():
        if truncated_tail and bad_rows[-1]:
            truncated += 1
            malformed += int(bad_rows.sum()) - 1
        else:
            malformed += int(bad_rows.sum())
        good = ~bad_rows
        vals, absent, arr = vals[good], absent[good], arr[good]
    return vals, absent, (lambda j: arr[:, j]), malformed, truncated


def read_csv(
    path: str | Path,
    *,
    time_column: str | int | None = None,
    time_unit: str | None = None,
    rate_hz: float | None = None,
    header: bool | None = None,
    delimiter: str | None = None,
    channels: Mapping[str, Sequence[str]] | None = None,
    units: Mapping[str, str] | None = None,
    zeros_as_missing: bool = True,
    on_unsorted: Literal["sort", "error"] = "sort",
) -> Recording:
    """Read a CSV table (rules in the module docstring).

    Parameters
    ----------
    path
        The ``.csv`` file.
    time_column
        Name or 0-based index of the time column (default: found by name).
    time_unit
        ``"ns"``, ``"us"``, ``"ms"`` or ``"s"`` (default: from the name or detected).
    rate_hz
        Sample rate [Hz] for files without a time column (row i at ``i / rate_hz``).
    header
        Whether the first row names the columns (default: detected, a row of numbers is data).
    delimiter
        ``","``, ``";"`` or ``"\\t"`` (default: sniffed from the first row).
    channels
        Channel name -> column names, instead of the ``name.field`` convention.
    units
        Channel name -> unit string (recorded as given, no conversion).
    zeros_as_missing
        Take exact 0, 0, 0 positions of marker/pose channels as lost.
    on_unsorted
        ``"sort"`` rows whose time goes backwards (reported) or raise.

    Returns
    -------
    Recording
        ``metadata`` holds ``path``, ``sha256``, ``reader``, ``time_unit``, ``rows_skipped`` and
        ``warnings``.

    Raises
    ------
    DataError
        No time column (the message says how to declare one), no readable rows, or more data
        than the memory available holds.
    FileFormatError
        Not a text file (NUL bytes, binary data or an endless line; found in the first block
        that shows it, so a multi-gigabyte binary file is refused at once).
    """
    path = check_file(path)
    if on_unsorted not in ("sort", "error"):
        raise ParameterError(f"on_unsorted must be 'sort' or 'error', got {on_unsorted!r}")
    meta = file_metadata(path, "csv", checksum=False)  # hashed while it is parsed
    try:
        table = _read_csv_table(path, header, delimiter, meta, time_column)
        return _table_to_recording(
            table, meta, time_column=time_column, time_unit=time_unit, rate_hz=rate_hz, channels=channels,
            units=units, zeros_as_missing=zeros_as_missing and not table.softarm, on_unsorted=on_unsorted,
            what=path.name,
        )
    except MemoryError:
        raise too_big_error(path) from None


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------


def _union_rows(recording: Recording) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Common row stamps and, per channel, the row index of each of its samples.

    Rows are keyed by ``(stamp, occurrence)``: a channel that repeats a stamp gets one row per
    repetition, so nothing is lost.  For one stamp the occurrences 0, 1, ... are consecutive rows,
    hence row = (first row of the stamp) + occurrence.
    """
    keys: dict[str, np.ndarray] = {}
    for name, ch in recording.channels.items():
        t = ch.t_ns
        occ = np.zeros(t.size, dtype=np.int64)
        if t.size > 1:
            new_run = np.r_[True, t[1:] != t[:-1]]
            run_start = np.maximum.accumulate(np.where(new_run, np.arange(t.size), 0))
            occ = np.arange(t.size) - run_start
        keys[name] = np.stack([t, occ], axis=1)
    if not keys:
        raise DataError("recording has no channels; nothing to write")
    allk = np.concatenate(list(keys.values()), axis=0)
    order = np.lexsort((allk[:, 1], allk[:, 0]))
    srt = allk[order]
    new = np.r_[True, np.any(srt[1:] != srt[:-1], axis=1)] if len(srt) else np.zeros(0, dtype=bool)
    union = srt[new]
    index = {name: np.searchsorted(union[:, 0], k[:, 0], side="left") + k[:, 1] for name, k in keys.items()}
    return union[:, 0].astype(np.int64), index


def _directives(recording: Recording) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    types = dict(recording.metadata.get("channel_types", {}) or {})
    chans = [
        {"name": n, "kind": c.kind, "unit": c.unit, "source": c.source, "fields": list(c.fields),
         "type": str(types.get(n, "table"))}
        for n, c in recording.channels.items()
    ]
    gaps = [
        {"channel": g.channel, "start_ns": g.start_ns, "end_ns": g.end_ns, "n_missing": g.n_missing,
         "reason": g.reason}
        for g in recording.gaps
    ]
    return chans, gaps


def _column_names(recording: Recording) -> list[tuple[str, int, str]]:
    cols = []
    for name, ch in recording.channels.items():
        if "." in "".join(ch.fields):
            raise DataError(f"channel {name!r}: field names may not contain '.' in a table; rename them")
        if ch.fields == ("value",):
            cols.append((name, 0, name))
        else:
            for j, f in enumerate(ch.fields):
                cols.append((name, j, f"{name}.{f}"))
    return cols


def write_csv(recording: Recording, path: str | Path, *, force: bool = False) -> Path:
    """Write a recording as one CSV table (``t_ns`` + ``name.field`` columns), atomically.

    Kinds, units, sources and gaps go into leading ``# channel`` / ``# gap`` comment lines so that
    :func:`read_csv` restores the recording exactly; other readers skip them as comments
    (``pandas.read_csv(path, comment="#")``).  Values are written with 17 significant digits
    (exact float64 round trip); a channel without a sample at a row's stamp has an empty cell.

    Parameters
    ----------
    recording
        What to write.
    path
        Target ``.csv`` file.
    force
        Replace an existing file.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    import pandas as pd

    t_rows, index = _union_rows(recording)
    cols = _column_names(recording)
    chans, gaps = _directives(recording)
    data: dict[str, Any] = {"t_ns": t_rows}
    for name, j, cname in cols:
        vals = recording.channels[name].values[:, j]
        full = np.full(t_rows.size, np.nan)
        full[index[name]] = vals
        nan_at = index[name][~np.isfinite(vals)]
        if nan_at.size:
            # a recorded NaN is written "nan"; a stamp the channel was not sampled at stays empty
            obj = full.astype(object)
            obj[np.isnan(full)] = None
            obj[nan_at] = "nan"
            data[cname] = obj
        else:
            data[cname] = full
    buf = io.StringIO()
    buf.write(f"# {_SOFTARM_TAG}\n")
    for d in chans:
        buf.write("# channel " + json.dumps(d, ensure_ascii=False) + "\n")
    for g in gaps:
        buf.write("# gap " + json.dumps(g) + "\n")
    keep_meta = {k: v for k, v in recording.metadata.items() if k in ("path", "sha256", "reader")}
    if keep_meta:
        buf.write("# metadata " + json.dumps({"source_" + k: v for k, v in keep_meta.items()}, default=str) + "\n")
    # pandas writes float64 with repr precision (shortest exact round trip)
    pd.DataFrame(data).to_csv(buf, index=False, na_rep="", lineterminator="\n")
    with atomic_write(path, "w", force=force) as fh:
        fh.write(buf.getvalue())
    return Path(path)


def write_parquet(recording: Recording, path: str | Path, *, force: bool = False) -> Path:
    """Write a recording as one Parquet table (``t_ns`` int64 + ``name.field`` float64), atomically.

    A channel without a sample at a row's stamp is null; NaN is a recorded NaN.  Kinds, units,
    sources and gaps are stored in the schema metadata (key ``softarm``).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    t_rows, index = _union_rows(recording)
    cols = _column_names(recording)
    chans, gaps = _directives(recording)
    arrays = [pa.array(t_rows, type=pa.int64())]
    names = ["t_ns"]
    for name, j, cname in cols:
        ch = recording.channels[name]
        full = np.zeros(t_rows.size)
        mask = np.ones(t_rows.size, dtype=bool)
        full[index[name]] = ch.values[:, j]
        mask[index[name]] = False
        arrays.append(pa.array(full, type=pa.float64(), mask=mask))
        names.append(cname)
    meta = {"channels": chans, "gaps": gaps}
    table = pa.Table.from_arrays(arrays, names=names)
    table = table.replace_schema_metadata({b"softarm": json.dumps(meta, ensure_ascii=False).encode()})
    with atomic_write(path, "wb", force=force) as fh:
        pq.write_table(table, fh)
    return Path(path)


# ------------------------------------------------------------------------------------------------
# Parquet
# ------------------------------------------------------------------------------------------------


def read_parquet(
    path: str | Path,
    *,
    time_column: str | int | None = None,
    time_unit: str | None = None,
    rate_hz: float | None = None,
    channels: Mapping[str, Sequence[str]] | None = None,
    units: Mapping[str, str] | None = None,
    zeros_as_missing: bool = True,
    on_unsorted: Literal["sort", "error"] = "sort",
) -> Recording:
    """Read a Parquet table (same rules as :func:`read_csv`; nulls are missing values).

    Timestamp-typed columns are converted to int64 ns exactly; numeric and boolean columns become
    channel fields; other columns (strings, lists) are skipped with a warning.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = check_file(path)
    if on_unsorted not in ("sort", "error"):
        raise ParameterError(f"on_unsorted must be 'sort' or 'error', got {on_unsorted!r}")
    try:
        pf = pq.ParquetFile(path, pre_buffer=False)  # pre-buffering holds whole row groups twice
        schema = pf.schema_arrow
        num_rows = pf.metadata.num_rows
    except (pa.ArrowException, OSError, ValueError, IndexError, KeyError) as err:
        raise FileFormatError(f"{path}: not a readable Parquet file ({err}); check the file or re-export it") from err
    meta = file_metadata(path, "parquet")  # after the footer check: a file that is no Parquet is not hashed
    softarm = None
    md = schema.metadata or {}
    if b"softarm" in md:
        try:
            sm = json.loads(md[b"softarm"].decode())
            softarm = {"channels": {c["name"]: c for c in sm.get("channels", [])}, "gaps": sm.get("gaps", [])}
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise FileFormatError(f"{path}: softarm schema metadata is malformed; rewrite the file") from err
    try:
        table = _read_parquet_columns(path, pf, schema, num_rows, meta, softarm)
        return _table_to_recording(
            table, meta, time_column=time_column, time_unit=time_unit, rate_hz=rate_hz, channels=channels,
            units=units, zeros_as_missing=zeros_as_missing and not softarm, on_unsorted=on_unsorted,
            what=path.name,
        )
    except MemoryError:
        raise too_big_error(path) from None


_PARQUET_BATCH_ROWS = 1 << 16
"""Rows converted at a time by :func:`read_parquet` (bounds the Arrow copy held next to the arrays)."""


def _read_parquet_columns(
    path: Path, pf: Any, schema: Any, num_rows: int, meta: dict[str, Any], softarm: dict[str, Any] | None
) -> _Table:
    """The numeric columns of a Parquet file, converted batch by batch (peak: the arrays + one batch)."""
    import pyarrow as pa

    kinds: dict[int, str] = {}  # column index -> "time" (timestamp / duration) or "number"
    skipped = []
    for i, fld in enumerate(schema):
        typ = fld.type
        if pa.types.is_timestamp(typ) or pa.types.is_duration(typ):
            kinds[i] = "time"
        elif pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ):
            kinds[i] = "number"
        else:
            skipped.append(f"{fld.name} ({typ})")
    values: dict[int, list[np.ndarray]] = {i: [] for i in kinds}
    absent: dict[int, list[np.ndarray]] = {i: [] for i in kinds}
    ints: dict[int, list[np.ndarray] | None] = {
        i: [] for i, kd in kinds.items() if kd == "time" or pa.types.is_integer(schema.field(i).type)
    }
    batches = pf.iter_batches(batch_size=_PARQUET_BATCH_ROWS) if kinds else iter(())
    while True:
        try:
            batch = next(batches, None)
        except (pa.ArrowException, OSError, ValueError, IndexError, KeyError) as err:
            raise FileFormatError(f"{path}: not a readable Parquet file ({err}); check the file or re-export it") from err
        if batch is None:
            break
        for i, kind in kinds.items():
            col = batch.column(i)
            typ = col.type
            try:
                nulls = col.is_null().to_numpy(zero_copy_only=False)
                if kind == "time":
                    raw = col.cast(pa.int64()).to_numpy(zero_copy_only=False)
                    exact = np.where(nulls, 0, raw).astype(np.int64) * TIME_UNITS[typ.unit]
                    arr = np.where(nulls, np.nan, exact.astype(np.float64))
                else:
                    exact = None
                    if pa.types.is_integer(typ) and not nulls.any():
                        exact = col.to_numpy(zero_copy_only=False).astype(np.int64)
                    # integers beyond 2**53 (Unix ns) round; the exact int64 copy above keeps them
                    arr = col.cast(pa.float64(), safe=False).to_numpy(zero_copy_only=False)
                    arr = np.where(nulls, np.nan, arr).astype(np.float64)
            except (pa.ArrowException, ValueError, TypeError) as err:
                raise FileFormatError(f"{path}: column {schema.field(i).name!r} cannot be read ({err}); re-export it") from err
            values[i].append(arr)
            absent[i].append(nulls)
            pieces = ints.get(i)
            if pieces is not None:
                if nulls.any() or exact is None:
                    ints[i] = None  # exact integers only where no cell is missing
                else:
                    pieces.append(exact)
    if skipped:
        warn(meta, f"{path.name}: skipped non-numeric columns: {', '.join(skipped)}")
    if not kinds or num_rows == 0:
        raise DataError(f"{path}: no numeric rows; check that it is the right file")
    names, cols, nulls_of, exact_of = [], [], [], {}
    ns_cols: set[int] = set()
    for i, kind in kinds.items():
        k = len(names)
        names.append(schema.field(i).name)
        cols.append(np.concatenate(values.pop(i)))
        nulls_of.append(np.concatenate(absent.pop(i)))
        pieces = ints.pop(i, None)
        if pieces:
            exact_of[k] = np.concatenate(pieces)
        if kind == "time":
            ns_cols.add(k)
    return _Table(names, cols, nulls_of, exact_of, softarm, headerless=False, ns_columns=frozenset(ns_cols))

"""CSV and Parquet tables <-> :class:`~sensing.io.recording.Recording`, and the functions every
table-like reader in :mod:`sensing.io` shares (units, gaps, time stamps).

Layout of a table
-----------------
One time column and one column per recorded value.  Columns are grouped into channels by the
prefix convention ``name.field`` (``arm.x``, ``arm.y`` -> channel ``arm`` with fields ``x, y``;
the split is at the *last* dot); a column without a dot is a one-field channel (field ``value``).
A trailing unit in brackets is read and converted to SI (``tip.x [mm]`` or ``tip.x (mm)`` ->
metres, see :func:`si_scale`); a unit written into the name (``x_mm``) is not read.  A bracket
holding a whole number is an index instead: ``p_des[5]`` is field ``5`` of channel ``p_des``
(``q(0)``, ``M[1][2]`` -> field ``1_2``, ``q[0] [deg]`` with a unit too).  ``channels=`` (or a
manifest) may group columns explicitly instead.  ``columns=`` (``[reader] columns``) names the
columns of a file without a header, or replaces a wrong one; ``header=False`` (``[reader] header
= false``) reads the first row as data.

The time column is found by name (``t``, ``time``, ``timestamp``, ``stamp``, ``t_ns``, ``t_us``,
``t_ms``, ``t_s``, ``time_s``, ``%time``, ``__time``, ``Time (Seconds)``, ...; see :data:`TIME_NAMES`), or given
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
few fields) too; a :class:`ReaderWarning` counts them.  When no row has as many values as the
header has names, :class:`~sysid.errors.DataError` says so (with the counts and the first line),
not "check the delimiter".  Rows without a time stamp are skipped.
Stamps that go backwards are sorted (``on_unsorted="sort"``, reported) or refused
(``on_unsorted="error"``).  Repeated stamps keep the last row and are reported as gaps with reason
``"duplicate stamp"``.  Marker-like channels (kind ``pose`` or named ``markers/...``) that read
exactly 0, 0, 0 are taken as lost by the exporter (reason ``"zeros-as-missing"``, option
``zeros_as_missing``, on by default).

Sparse tables
-------------
Loggers that write one row per stamp of *any* signal (PlotJuggler's CSV export, Foxglove's, a
``pandas`` outer join) leave the cells of the other signals empty: such an empty cell is "no
sample", not a dropout.  With ``layout="auto"`` (default) a table is read as sparse when more
than half of its rows (:data:`~sensing.io.table_model.SPARSE_ROW_FRACTION`) fill some columns and
leave others empty (columns never filled are not counted); then each channel keeps only the rows
where its cells have values, so a command channel holds its last value between its own samples
(zero-order hold once the manifest makes it a command) and a measured channel is sampled where it
was measured.  A row where only some fields of a channel are empty is a gap (``"nan"``) as usual.
``layout="dense"`` or ``"sparse"`` (``[reader] layout``) overrides the detection;
``metadata["layout"]`` says which was used and ``metadata["warnings"]`` why.

Memory
------
Files are streamed: CSV text in blocks of :data:`~sensing.io.text_blocks.BLOCK_BYTES` (each parsed
and kept as float columns, the text dropped), Parquet in batches of rows, so peak memory is about
three times the parsed numbers, never the file size.  A block with a NUL byte, a first block of
binary data or a line longer than :data:`~sensing.io.text_blocks.MAX_LINE_CHARS` ends the read with
:class:`~sysid.errors.FileFormatError`; data that do not fit in memory end it with a one-line
:class:`~sysid.errors.DataError`.

Files written by :func:`write_csv` / :func:`write_parquet` carry the channels' kinds, units,
sources and gaps (comment lines ``# channel {...}`` / Parquet schema metadata) and read back
exactly; in them an empty cell (CSV) or null (Parquet) means "this channel has no sample at this
stamp" (multi-rate recordings share one time column), while ``nan`` is a recorded NaN.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sensing.io.reader_common import (
    NAN_TOKENS,
    POSE_FIELDS,
    ReaderWarning,
    check_file,
    file_metadata,
    gaps_from_mask,
    si_scale,
    too_big_error,
    warn,
    zeros_as_missing_mask,
)
from sensing.io.recording import Recording
from sensing.io.table_model import LAYOUTS, TIME_NAMES, Table, find_time_column, table_to_recording
from sensing.io.text_blocks import TextLines, is_number, sniff_delimiter, split_rows
from sensing.io.time_units import TIME_UNITS, Decimals, decimal_to_ns, detect_time_unit, to_ns
from sysid.errors import DataError, FileFormatError, ParameterError, SoftarmError
from sysid.fileio import atomic_write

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
# CSV
# ------------------------------------------------------------------------------------------------

_SOFTARM_TAG = "softarm-csv 1"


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
        return find_time_column(Table(names, [], [], {}, None, headerless=headerless), time_column)
    except SoftarmError:
        return None  # reported by table_to_recording


class _Columns:
    """Parsed blocks of a table, kept per column and joined at the end (peak: the data + one column)."""

    def __init__(self, k: int, time_col: int | None) -> None:
        self.values: list[list[np.ndarray]] = [[] for _ in range(k)]
        self.absent: list[list[np.ndarray]] = [[] for _ in range(k)]
        self.time_col = time_col
        self.decimals: list[Decimals] | None = [] if time_col is not None else None
        self.n_rows = 0

    def add(self, vals: np.ndarray, absent: np.ndarray, column_text: Any) -> None:
        if vals.shape[0] == 0:
            return
        for j in range(vals.shape[1]):
            self.values[j].append(np.ascontiguousarray(vals[:, j]))
            self.absent[j].append(np.ascontiguousarray(absent[:, j]))
        self.n_rows += vals.shape[0]
        if self.decimals is not None:
            parts = Decimals.parse(column_text(self.time_col))
            if parts is None:
                self.decimals = None  # one cell is not a plain decimal: the float path, as for the whole
            else:
                self.decimals.append(parts)

    def join(self) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, Decimals] | None]:
        values, absent = [], []
        for j in range(len(self.values)):
            values.append(np.concatenate(self.values[j]) if self.values[j] else np.zeros(0))
            absent.append(np.concatenate(self.absent[j]) if self.absent[j] else np.zeros(0, dtype=bool))
            self.values[j], self.absent[j] = [], []
        dec = None
        if self.decimals and self.time_col is not None:
            dec = (self.time_col, Decimals.concat(self.decimals))
        self.decimals = None
        return values, absent, dec


def _read_csv_table(
    path: Path, header: bool | None, delimiter: str | None, meta: dict[str, Any],
    time_column: str | int | None = None, columns: Sequence[str] | None = None,
) -> Table:
    """Parse a CSV file block by block: through the pandas C parser if every row is clean, else
    (the file is read again) row by row, skipping and counting the rows that do not parse."""
    try:
        return _scan_csv(path, header, delimiter, meta, time_column, columns, fast=True)
    except _NotClean:
        return _scan_csv(path, header, delimiter, meta, time_column, columns, fast=False)


def _column_names_option(columns: Any) -> list[str] | None:
    """``columns=`` checked: distinct, non-empty names (``None`` stays ``None``)."""
    if columns is None:
        return None
    if isinstance(columns, str) or not all(isinstance(c, str) and c.strip() for c in columns):
        raise ParameterError(f"columns must be a list of non-empty column names, got {columns!r}; "
                             'write columns = ["t", "x", "y"] (one name per value of a row)')
    names = [c.strip() for c in columns]
    if not names or len(set(names)) != len(names):
        dup = sorted({c for c in names if names.count(c) > 1})
        raise ParameterError(f"columns: {'no names' if not names else 'repeated ' + ', '.join(dup)}; "
                             "give each column one distinct name")
    return names


def _count_mismatch(path: Path, line: str | None, line_no: int, k: int, delim: str, named_by: str) -> DataError | None:
    """The error for rows whose field count differs from the number of column names, else ``None``
    (rows of one field: the delimiter is wrong, which the caller reports)."""
    if line is None:
        return None
    toks = next(csv.reader([line], delimiter=delim))
    while len(toks) > k and not toks[-1].strip():
        toks.pop()  # trailing delimiters, as split_rows allows
    if len(toks) == k or len(toks) < 2:
        return None
    fix = ("give one name per value in [reader] columns" if named_by == "columns"
           else "check the header line or give [reader] columns (columns= of read_csv)")
    what = "[reader] columns names" if named_by == "columns" else "the header names"
    return DataError(f"{path}: {what} {k} columns but rows have {len(toks)} values (first at line {line_no}); {fix}")


def _scan_csv(
    path: Path, header: bool | None, delimiter: str | None, meta: dict[str, Any],
    time_column: str | int | None, columns: Sequence[str] | None = None, *, fast: bool,
) -> Table:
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
    delim = delimiter or sniff_delimiter(first)
    first_row = next(csv.reader([first], delimiter=delim))
    if header is None:
        header = not all(is_number(tok) for tok in first_row)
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
    named_by = "header"
    if columns is not None:
        names = list(columns)  # [reader] columns: the names, whatever the first row holds
        named_by = "columns"
    headerless = not header and columns is None
    sample = next(((ln, first_line_no + j) for j, ln in enumerate(data_first) if ln.strip()), (None, 0))
    k = len(names)
    columns = _Columns(k, _time_candidate(names, headerless, time_column))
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
        mismatch = _count_mismatch(path, sample[0], sample[1], k, delim, named_by)
        if mismatch is not None:
            raise mismatch
        raise DataError(f"{path}: no readable data rows ({malformed + truncated} malformed); check the delimiter")
    meta["sha256"] = source.sha256
    values, absent, decimal_time = columns.join()
    return Table(names, values, absent, {}, softarm, headerless=headerless, decimal_time=decimal_time)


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
    columns: Sequence[str] | None = None,
    delimiter: str | None = None,
    channels: Mapping[str, Sequence[str]] | None = None,
    units: Mapping[str, str] | None = None,
    zeros_as_missing: bool = True,
    on_unsorted: Literal["sort", "error"] = "sort",
    layout: Literal["auto", "dense", "sparse"] = "auto",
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
        ``False``: the first row is data.
    columns
        The column names, one per value of a row, used instead of the file's (a header row, if
        there is one, is skipped); e.g. for a file without a header, or one whose header is wrong.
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
    layout
        ``"dense"``: an empty cell is a missing sample (a gap); ``"sparse"``: an empty cell is no
        sample (each channel keeps the rows where its cells have values); ``"auto"``: detected
        (see *Sparse tables* in the module docstring).

    Returns
    -------
    Recording
        ``metadata`` holds ``path``, ``sha256``, ``reader``, ``time_unit``, ``layout`` (``"dense"``
        or ``"sparse"``), ``rows_skipped`` and ``warnings``.

    Raises
    ------
    DataError
        No time column (the message says how to declare one), no readable rows (rows whose
        number of values differs from the header's names are named as such), or more data than
        the memory available holds.
    FileFormatError
        Not a text file (NUL bytes, binary data or an endless line; found in the first block
        that shows it, so a multi-gigabyte binary file is refused at once).
    """
    path = check_file(path)
    if on_unsorted not in ("sort", "error"):
        raise ParameterError(f"on_unsorted must be 'sort' or 'error', got {on_unsorted!r}")
    if layout not in LAYOUTS:
        raise ParameterError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")
    names = _column_names_option(columns)
    meta = file_metadata(path, "csv", checksum=False)  # hashed while it is parsed
    try:
        table = _read_csv_table(path, header, delimiter, meta, time_column, names)
        return table_to_recording(
            table, meta, time_column=time_column, time_unit=time_unit, rate_hz=rate_hz, channels=channels,
            units=units, zeros_as_missing=zeros_as_missing and not table.softarm, on_unsorted=on_unsorted,
            what=path.name, layout=layout,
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
    layout: Literal["auto", "dense", "sparse"] = "auto",
) -> Recording:
    """Read a Parquet table (same rules as :func:`read_csv`; nulls are missing values, or no sample
    in a sparse table).

    Timestamp-typed columns are converted to int64 ns exactly; numeric and boolean columns become
    channel fields; other columns (strings, lists) are skipped with a warning.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = check_file(path)
    if on_unsorted not in ("sort", "error"):
        raise ParameterError(f"on_unsorted must be 'sort' or 'error', got {on_unsorted!r}")
    if layout not in LAYOUTS:
        raise ParameterError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")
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
        return table_to_recording(
            table, meta, time_column=time_column, time_unit=time_unit, rate_hz=rate_hz, channels=channels,
            units=units, zeros_as_missing=zeros_as_missing and not softarm, on_unsorted=on_unsorted,
            what=path.name, layout=layout,
        )
    except MemoryError:
        raise too_big_error(path) from None


_PARQUET_BATCH_ROWS = 1 << 16
"""Rows converted at a time by :func:`read_parquet` (bounds the Arrow copy held next to the arrays)."""


def _read_parquet_columns(
    path: Path, pf: Any, schema: Any, num_rows: int, meta: dict[str, Any], softarm: dict[str, Any] | None
) -> Table:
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
    return Table(names, cols, nulls_of, exact_of, softarm, headerless=False, ns_columns=frozenset(ns_cols))

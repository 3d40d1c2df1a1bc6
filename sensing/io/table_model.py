"""The table model shared by the CSV and Parquet readers: columns -> channels, the time column and
its unit, sorting and duplicate stamps, missing values (rules in :mod:`sensing.io.tables`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sensing.io.reader_common import POSE_FIELDS, gaps_from_mask, guess_kind, mark_missing, si_scale, warn
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.time_units import TIME_UNIT_ALIASES, Decimals, detect_time_unit, normalise_time_unit, to_ns
from sysid.errors import DataError, FileFormatError, ParameterError

TIME_NAMES: tuple[str, ...] = (
    "t", "time", "timestamp", "timestamps", "stamp", "stamps", "t_ns", "t_us", "t_ms", "t_s",
    "time_ns", "time_us", "time_ms", "time_s", "time_sec", "timestamp_ns", "timestamp_us",
    "timestamp_ms", "timestamp_s", "stamp_ns", "stamp_us", "stamp_ms", "stamp_s", "log_time",
    "log_time_ns", "header.stamp", "%time", "field.header.stamp", "sec", "secs", "seconds",
    "time (seconds)", "elapsed", "elapsed_s", "__time",
)
"""Column names recognised as the time column (case-insensitive, unit brackets removed)."""


@dataclass
class Table:
    """Columns read from a file before they become channels."""

    names: list[str]
    values: list[np.ndarray]  # float64 per column
    absent: list[np.ndarray]  # bool per column: empty cell / null (not "nan")
    exact_int: dict[int, np.ndarray]  # column index -> int64 values when every cell is an integer
    softarm: dict[str, Any] | None  # channel/gap directives of files written by softarm
    headerless: bool
    ns_columns: frozenset[int] = frozenset()  # columns that are typed timestamps [ns]
    decimal_time: tuple[int, Decimals] | None = None  # CSV only: (column, its cells split exactly)


_UNIT_RE = re.compile(r"^(?P<base>.*?)\s*[\[(](?P<unit>[^\[\]()]*)[\])]\s*$")
_INDEX_RE = re.compile(r"^(?P<base>.*?\S)\s*(?P<index>(?:\[\s*\d+\s*\]|\(\s*\d+\s*\))+)$")

LAYOUTS: tuple[str, ...] = ("auto", "dense", "sparse")
"""``layout`` of a table: detected, every row a sample of every channel, or a union of stamps."""

SPARSE_ROW_FRACTION = 0.5
"""A table whose rows fill only some of its columns in more than this fraction is sparse."""


def split_unit(name: str) -> tuple[str, str]:
    """``(base, unit)`` of a column name: ``"x [mm]"`` and ``"x (mm)"`` -> ``("x", "mm")``.

    A bracket that holds a whole number is an index, not a unit (``"p_des[5]"`` ->
    ``("p_des[5]", "")``; see :func:`split_index`).
    """
    m = _UNIT_RE.match(name)
    if m and m.group("base") and not m.group("unit").strip().isdigit():
        return m.group("base").strip(), m.group("unit").strip()
    return name.strip(), ""


def split_index(base: str) -> tuple[str, str | None]:
    """``(channel, field)`` of a column name with trailing indices, else ``(base, None)``.

    ``"p_des[5]"`` -> ``("p_des", "5")``, ``"q(0)"`` -> ``("q", "0")``, ``"M[1][2]"`` ->
    ``("M", "1_2")``: arrays exported one element per column (PlotJuggler, MATLAB, pandas).
    """
    m = _INDEX_RE.match(base.strip())
    if not m:
        return base.strip(), None
    return m.group("base").strip(), "_".join(re.findall(r"\d+", m.group("index")))


def find_time_column(table: Table, time_column: str | int | None) -> int | None:
    names = table.names
    if time_column is not None:
        if isinstance(time_column, (int, np.integer)) and not isinstance(time_column, bool):
            if not 0 <= int(time_column) < len(names):
                raise ParameterError(
                    f"time_column={time_column} is out of range: the file has {len(names)} columns (0-based)"
                )
            return int(time_column)
        for i, n in enumerate(names):
            if n == time_column or split_unit(n)[0] == time_column:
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
        base, _ = split_unit(n)
        if base.lower() in TIME_NAMES:
            return i
    return None


def _time_unit_from_name(name: str) -> str | None:
    base, unit = split_unit(name)
    if unit:
        key = unit.lower()
        if key in TIME_UNIT_ALIASES:
            return TIME_UNIT_ALIASES[key]
    low = base.lower()
    if low == "%time":
        return "ns"
    if low == "time (seconds)":
        return "s"
    m = re.search(r"[_.](ns|us|ms|s|sec|secs|nsec|usec|msec|seconds)$", low)
    if m:
        return TIME_UNIT_ALIASES[m.group(1)]
    if low in ("sec", "secs", "seconds"):
        return "s"
    return None


def table_to_recording(
    table: Table,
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
    layout: str = "auto",
) -> Recording:
    """Channels of a table (rules in :mod:`sensing.io.tables`); the table's columns are consumed.

    ``layout`` is ``"dense"`` (an empty cell is a missing sample, a gap), ``"sparse"`` (an empty
    cell is no sample: each channel keeps the rows where its cells have values) or ``"auto"``
    (:func:`sparse_fraction` above :data:`SPARSE_ROW_FRACTION`: sparse).  ``meta["layout"]``
    records which was used.
    """
    if layout not in LAYOUTS:
        raise ParameterError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")
    n_rows = len(table.values[0]) if table.values else 0
    tcol = find_time_column(table, time_column)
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
    data_cols = [i for i in range(len(table.names)) if i != tcol]
    sparse = layout == "sparse"
    if table.softarm:
        meta["layout"] = "sparse"  # written by write_csv / write_parquet: an empty cell is no sample
    else:
        if layout == "auto":
            frac = sparse_fraction([table.absent[i] for i in data_cols], order)
            sparse = frac > SPARSE_ROW_FRACTION
            if sparse:
                meta["warnings"].append(
                    f"{what}: {100 * frac:.0f}% of the rows fill only some columns (a union of stamps, as "
                    "PlotJuggler and Foxglove export): read as a sparse table, each channel sampled where its "
                    "cells have values; pass layout='dense' (or [reader] layout) to read empty cells as gaps")
        meta["layout"] = "sparse" if sparse else "dense"
    dup_gaps_mask = np.zeros(t_ns.size, dtype=bool)
    if t_ns.size > 1 and not table.softarm and not sparse:
        dup = np.r_[t_ns[1:] == t_ns[:-1], False]  # True where the next row has the same stamp
        if dup.any():
            dup_gaps_mask = dup
            warn(meta, f"{what}: {int(dup.sum())} rows repeat the stamp of the next row; the last one is kept")
    keep2 = ~dup_gaps_mask
    t_dup = t_ns[dup_gaps_mask]

    # group columns into channels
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
                groups.setdefault(cname, []).append((by_name[c], split_unit(c)[0]))
    else:
        for i in data_cols:
            base, unit = split_unit(table.names[i])
            indexed, index = split_index(base)
            if index is not None and not table.headerless:
                cname, fld = indexed, index  # "p_des[5]": element 5 of channel p_des
            elif "." in base and not table.headerless:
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
    n_sparse_dup = 0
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
        present = None
        if sparse:
            present = np.zeros(order.size, dtype=bool)
            for i, _ in cols:
                present |= ~table.absent[i][order]
        for i, _ in cols:
            if last_use[i] == cname and i != tcol:
                table.values[i] = table.absent[i] = np.zeros(0)
        if present is not None and present.any():
            # the channel's own samples: the rows where its cells have values; a stamp it repeats
            # keeps the last row, as in a dense table
            tt, vals = t_ns[present], vals[present]
            dup = np.r_[tt[1:] == tt[:-1], False] if tt.size > 1 else np.zeros(tt.size, dtype=bool)
            if dup.any():
                n_sparse_dup += int(dup.sum())
                gaps += gaps_from_mask(cname, tt[dup], np.ones(int(dup.sum()), bool), "duplicate stamp")
                tt, vals = tt[~dup], vals[~dup]
        elif present is not None:
            # no cell of the channel has a value: every stamp is a gap of it, as in a dense table
            last = np.r_[t_ns[1:] != t_ns[:-1], True] if t_ns.size else np.zeros(0, dtype=bool)
            tt, vals = t_ns[last], vals[last]
        else:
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
    if n_sparse_dup:
        warn(meta, f"{what}: {n_sparse_dup} samples repeat the stamp of the next sample of their channel; "
                   "the last one is kept")
    if not chans:
        raise DataError(f"{what}: no data columns besides the time column; check the delimiter and header")
    meta["channel_types"] = types
    return Recording(chans, tuple(gaps), meta)


def sparse_fraction(absent: Sequence[np.ndarray], rows: np.ndarray) -> float:
    """Fraction of ``rows`` that fill only some of the columns (a cell empty, another not).

    Parameters
    ----------
    absent
        Per column, ``(N,)`` bool: the cell is empty (CSV) or null (Parquet).  Columns with no value
        at all are left out (an unused column does not make a table sparse).
    rows
        Indices of the rows that count (those with a time stamp).

    Returns
    -------
    float
        In [0, 1]; 0 for a table whose rows are all complete (or all empty).  Tables written one
        row per stamp of any signal (PlotJuggler, Foxglove) score near 1, dense tables with a few
        dropouts near their dropout rate.
    """
    if rows.size == 0:
        return 0.0
    some = np.zeros(rows.size, dtype=bool)
    gap = np.zeros(rows.size, dtype=bool)
    for a in absent:
        col = a[rows]
        if col.all():
            continue
        some |= ~col
        gap |= col
    return float(np.mean(some & gap))

"""Vicon Nexus CSV exports -> :class:`~sensing.io.recording.Recording`.

A Nexus export is a sequence of sections, each::

    Trajectories                      section name (Devices, Trajectories, Model Outputs, ...)
    100                               sample rate [Hz]
    ,,Subject:HV,,,Subject:CM_E,,,    one name per group of columns
    Frame,Sub Frame,X,Y,Z,X,Y,Z       column names
    ,,mm,mm,mm,mm,mm,mm               units
    1,0,209.331,1219.74,1780.67,,,    data rows (empty cell: missing)
    <blank line>                      end of section

Rows are padded with trailing commas to a common width.  Channels:

- ``Trajectories`` -> ``markers/<label>`` (x, y, z) converted to metres; empty cells are NaN and
  exact 0, 0, 0 samples are lost markers (``zeros_as_missing``); both listed as gaps.
- ``Devices`` -> ``analog/<device>`` with the device's columns as fields (``Fx, Fy, Fz`` of a force
  plate, ``VL, RF, ...`` of an EMG), units converted to SI (``N.mm`` -> N m, ``mm`` -> m, V kept).
  A device whose columns carry different units is split into ``analog/<device>/<column>``.
  Devices are sampled ``n_sub`` times per frame: ``t = (frame - 1) / frame_rate + sub / device_rate``.
- Other sections (``Model Outputs``, ``Joints``, ``Segments``) -> ``<section>/<name>`` likewise,
  e.g. ``model_outputs/Subject:LKneeAngles``.

Frame 1 is t = 0.
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sensing.io.reader_common import (
    check_file,
    file_metadata,
    gaps_from_mask,
    mark_missing,
    si_scale,
    too_big_error,
    warn,
)
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.text_blocks import TextLines
from sysid.errors import DataError, FileFormatError

__all__ = ["read_vicon_csv", "is_vicon_csv", "VICON_SECTIONS"]

VICON_SECTIONS: tuple[str, ...] = ("Devices", "Trajectories", "Model Outputs", "Joints", "Segments")
"""Section names that start a Nexus export."""


def is_vicon_csv(head: str) -> bool:
    """Whether the first line of a file starts a Nexus section."""
    first = head.lstrip("\ufeff").split(",", 1)[0].strip()
    return first in VICON_SECTIONS


def _cells(line: str) -> list[str]:
    return [c.strip() for c in (next(csv.reader([line])) if '"' in line else line.split(","))]


def _section_prefix(name: str) -> str:
    if name == "Trajectories":
        return "markers"
    if name == "Devices":
        return "analog"
    return name.strip().lower().replace(" ", "_")


def read_vicon_csv(path: str | Path, *, zeros_as_missing: bool = True) -> Recording:
    """Read a Vicon Nexus CSV export (conventions in the module docstring).

    Parameters
    ----------
    path
        The ``.csv`` export.
    zeros_as_missing
        Take exact 0, 0, 0 marker samples as lost.

    Returns
    -------
    Recording
        ``metadata["rates_hz"]`` holds each section's rate.

    Raises
    ------
    FileFormatError
        If a section's rate, name, column or unit rows are missing, or the file is not text.
    DataError
        If no section holds data rows, or the data do not fit in memory.
    """
    path = check_file(path)
    try:
        return _read_vicon(path, zeros_as_missing)
    except MemoryError:
        raise too_big_error(path, "export") from None


_BATCH_ROWS = 1 << 16
"""Rows of a section converted to floats at a time (bounds the text held in memory)."""


def _rows_to_floats(rows: list[list[str]]) -> tuple[np.ndarray, int]:
    """``(N', ncol)`` floats of text rows (empty cells NaN), without the rows that hold a non-number,
    and how many those were."""
    arr = np.char.strip(np.array(rows, dtype=str))
    try:
        return np.where(arr == "", "nan", arr).astype(np.float64), 0
    except ValueError:
        vals = np.full(arr.shape, np.nan)
        ok = np.ones(len(rows), dtype=bool)
        for r, row in enumerate(np.where(arr == "", "nan", arr)):
            try:
                vals[r] = row.astype(np.float64)
            except ValueError:
                ok[r] = False
        return vals[ok], int((~ok).sum())


def _numbered(source: TextLines) -> Iterator[tuple[str, bool]]:
    """Each line of the file and whether it is the last one."""
    for lines, last in source:
        n = len(lines)
        for k, ln in enumerate(lines):
            yield ln, last and k == n - 1


def _read_vicon(path: Path, zeros_as_missing: bool) -> Recording:
    source = TextLines(path, "a Vicon CSV export")
    lines = _numbered(source)
    first = next(lines, None)
    if first is None or not is_vicon_csv(first[0]):
        raise FileFormatError(
            f"{path}: first line is not a Nexus section name ({', '.join(VICON_SECTIONS)}): not a Vicon export"
        )
    meta = file_metadata(path, "vicon-csv", checksum=False)  # hashed while it is read
    sections: list[tuple[str, float, list[str], list[str], list[str], list[np.ndarray], int, int]] = []
    malformed = 0
    truncated = 0
    n_line = 0  # 1-based number of the line in hand
    item: tuple[str, bool] | None = first
    while item is not None:
        n_line += 1
        c = _cells(item[0])
        if not any(c):
            item = next(lines, None)
            continue
        name = c[0]
        if name not in VICON_SECTIONS:
            raise FileFormatError(f"{path}: line {n_line}: expected a section name, found {name[:30]!r}")
        head = [ln for ln, _ in itertools.islice(lines, 4)]
        if len(head) < 4:
            raise FileFormatError(f"{path}: section {name!r} at line {n_line} lacks its rate, name, column and unit rows")
        try:
            rate = float(_cells(head[0])[0])
        except (ValueError, IndexError) as err:
            raise FileFormatError(f"{path}: section {name!r}: line {n_line + 1} should hold the rate in Hz") from err
        if not np.isfinite(rate) or rate <= 0:
            raise FileFormatError(f"{path}: section {name!r}: rate {rate} Hz is not positive")
        groups, cols, units = _cells(head[1]), _cells(head[2]), _cells(head[3])
        if len(cols) < 2 or cols[0].lower() != "frame":
            raise FileFormatError(f"{path}: section {name!r}: line {n_line + 3} should start with 'Frame,Sub Frame'")
        while cols and not cols[-1]:
            cols.pop()
        ncol = len(cols)
        line_no = n_line
        n_line += 4
        blocks: list[np.ndarray] = []
        rows: list[list[str]] = []
        n_rows = 0
        item = next(lines, None)
        while item is not None:
            ln, is_last = item
            if not any(_cells(ln)):
                break  # the blank line that ends the section: counted and skipped above
            n_line += 1
            toks = ln.split(",")
            if len(toks) > ncol and not any(t.strip() for t in toks[ncol:]):
                toks = toks[:ncol]
            if len(toks) != ncol:
                if is_last and source.truncated_tail:
                    truncated += 1
                else:
                    malformed += 1
            else:
                rows.append(toks)
                if len(rows) == _BATCH_ROWS:
                    vals, n_bad = _rows_to_floats(rows)
                    blocks.append(vals)
                    malformed += n_bad
                    n_rows += len(rows)
                    rows = []
            item = next(lines, None)
        if rows:
            vals, n_bad = _rows_to_floats(rows)
            blocks.append(vals)
            malformed += n_bad
            n_rows += len(rows)
        sections.append((name, rate, groups, cols, units, blocks, n_rows, line_no))
    meta["sha256"] = source.sha256
    traj_rate = next((r for n, r, *_ in sections if n == "Trajectories"), None)
    chans: dict[str, Channel] = {}
    gaps: list[Gap] = []
    ctypes: dict[str, str] = {}
    meta["rates_hz"] = {}
    for name, rate, groups, cols, units, blocks, n_rows, line_no in sections:
        meta["rates_hz"][name] = rate
        if not n_rows:
            warn(meta, f"{path.name}: section {name!r} (line {line_no}) has no data rows")
            continue
        vals = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
        blocks.clear()
        good = np.isfinite(vals[:, 0]) & np.isfinite(vals[:, 1])
        malformed += int((~good).sum())
        vals = vals[good]
        if vals.shape[0] == 0:
            continue
        frame, sub = vals[:, 0], vals[:, 1]
        n_sub = int(np.max(sub)) + 1 if sub.size else 1
        if name == "Devices":
            frame_rate = traj_rate if traj_rate else rate / n_sub
        else:
            frame_rate = rate
        t_s = (frame - 1.0) / frame_rate + sub / rate
        order = np.argsort(t_s, kind="stable")
        t_ns = np.round(t_s[order] * 1e9).astype(np.int64)
        vals = vals[order]
        # column groups: a name cell starts a group that runs to the next name cell
        starts = [k for k in range(2, len(cols)) if k < len(groups) and groups[k]]
        if not starts:
            raise FileFormatError(f"{path}: section {name!r}: the name row (line {line_no + 2}) is empty")
        bounds = starts + [len(cols)]
        prefix = _section_prefix(name)
        for a, b in zip(bounds[:-1], bounds[1:]):
            label = groups[a]
            js = list(range(a, b))
            fields = tuple(cols[k] or f"c{k - a}" for k in js)
            if tuple(f.upper() for f in fields) == ("X", "Y", "Z"):
                fields = ("x", "y", "z")
            us = [units[k] if k < len(units) else "" for k in js]
            conv = [si_scale(u) for u in us]
            if len({u for _, u in conv}) > 1:
                parts = [(f"{prefix}/{label}/{f}", [k], (f,), cv) for k, f, cv in zip(js, fields, conv)]
            else:
                parts = [(f"{prefix}/{label}", js, fields, conv[0] if conv else (1.0, ""))]
            for cname, kk, flds, (scale, si) in parts:
                v = vals[:, kk] * scale
                if name == "Trajectories" and len(kk) == 3:
                    v, g = mark_missing(cname, t_ns, v, zeros=zeros_as_missing)
                else:
                    g = gaps_from_mask(cname, t_ns, ~np.all(np.isfinite(v), axis=1), "nan")
                gaps += g
                if cname in chans:
                    warn(meta, f"{path.name}: {cname!r} appears twice; the later section is kept")
                chans[cname] = Channel(t_ns, v, unit=si, source=f"{path.name}:{name}:{label}", fields=flds)
                ctypes[cname] = f"Nexus {name}"
    if malformed:
        warn(meta, f"{path.name}: skipped {malformed} malformed rows (wrong number of fields or not a number)")
    if truncated:
        warn(meta, f"{path.name}: skipped a truncated last line (the file ends mid-row)")
    meta["rows_skipped"] = malformed + truncated
    if not chans:
        raise DataError(f"{path}: no data rows in any section; check the export")
    meta["channel_types"] = ctypes
    return Recording(chans, tuple(gaps), meta)

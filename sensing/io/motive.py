"""OptiTrack Motive CSV exports -> :class:`~sensing.io.recording.Recording`.

Layout (format versions 1.2x; checked on a real 1.21 export)::

    Format Version,1.21,Take Name,...,Export Frame Rate,120.000000,...,Rotation Type,Quaternion,
        Length Units,Meters,Coordinate Space,Global
    <blank>
    ,,Rigid Body,Rigid Body,...,Rigid Body Marker,...,Marker,...     type row   (",Type," from 1.23)
    ,,Rigid Body 1,...,Rigid Body 1_1,...,Unlabeled:108,...          name row   (",Name,")
    ,,"CF5107FC...",...                                             ID row     (",ID,")
                                                                    (",Parent," row from 1.25)
    ,,Rotation,Rotation,Rotation,Rotation,Position,...,Error Per Marker,Position,...,Marker Quality
    Frame,Time,X,Y,Z,W,X,Y,Z,,X,Y,Z,,...                             (Time (Seconds) from 1.23)
    0,0.000000,0.000035,...

Channels (positions converted from ``Length Units`` to metres; the world frame is Motive's,
Y up by default, recorded in ``metadata["up_axis"]``; a manifest can turn it Z-up):

- ``rigid_body/<name>``: kind ``pose``, fields ``x, y, z, qx, qy, qz, qw`` (Motive writes the
  quaternion as X, Y, Z, W: the same scalar-last order), unit ``"m"``;
  ``rigid_body/<name>/marker_error``: mean marker error [m].
- ``rigid_body_marker/<name>``: the rigid body's modelled marker positions (x, y, z) [m], and
  ``rigid_body_marker/<name>/quality`` (0-1).
- ``markers/<label>``: labelled and unlabelled markers (x, y, z) [m].
- skeleton ``bone/<name>`` (pose) and ``bone_marker/<name>`` likewise.

Empty cells are missing samples (NaN + gap ``"nan"``); exact 0, 0, 0 positions of markers and
bodies are taken as lost (``zeros_as_missing``, gap ``"zeros-as-missing"``).  Frame numbers that
skip are listed as gaps with reason ``"dropped"``.  Sample times are ``Frame / Export Frame Rate``
(exact) when they agree with the ``Time`` column (rounded to 1 us by Motive) within 1 ms, else the
``Time`` column.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sensing.io.reader_common import (
    POSE_FIELDS,
    check_file,
    file_metadata,
    gaps_from_mask,
    mark_missing,
    si_scale,
    too_big_error,
    warn,
)
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.text_blocks import TextLines, split_rows
from sensing.io.time_units import seconds_to_ns
from sysid.errors import DataError, FileFormatError

__all__ = ["read_motive_csv", "is_motive_csv"]

_TYPE_PREFIX = {
    "rigid body": "rigid_body",
    "rigid body marker": "rigid_body_marker",
    "marker": "markers",
    "bone": "bone",
    "bone marker": "bone_marker",
}


def is_motive_csv(head: str) -> bool:
    """Whether the first line of a file is a Motive export header."""
    return head.lstrip("\ufeff").startswith("Format Version,")


def _cells(line: str) -> list[str]:
    return next(csv.reader([line])) if line else []


def _rows_to_floats(rows: list[list[str]]) -> tuple[np.ndarray, np.ndarray]:
    """``(N, ncol)`` floats of text rows (empty cells NaN) and ``(N,)`` True where a cell is not a number."""
    arr = np.array(rows, dtype=str)
    stripped = np.char.strip(arr)
    empty = stripped == ""
    try:
        vals = np.where(empty, "nan", stripped).astype(np.float64)
        bad = np.zeros(len(rows), dtype=bool)
    except ValueError:
        vals = np.full(arr.shape, np.nan)
        bad = np.zeros(len(rows), dtype=bool)
        for i, r in enumerate(np.where(empty, "nan", stripped)):
            try:
                vals[i] = r.astype(np.float64)
            except ValueError:
                bad[i] = True
    return vals, bad


def read_motive_csv(path: str | Path, *, zeros_as_missing: bool = True) -> Recording:
    """Read an OptiTrack Motive CSV export (conventions in the module docstring).

    Parameters
    ----------
    path
        The ``.csv`` export.
    zeros_as_missing
        Take exact 0, 0, 0 positions as lost samples.

    Returns
    -------
    Recording
        ``metadata`` holds the export header (``format_version``, ``export_frame_rate``,
        ``length_units``, ``rotation_type``, ``coordinate_space``, ``take_name``), ``up_axis`` and
        the file checksum.

    Raises
    ------
    FileFormatError
        If the header rows are missing, the rotation type is not a quaternion, or the file is not text.
    DataError
        If no row holds data, or the data do not fit in memory.
    """
    path = check_file(path)
    try:
        return _read_motive(path, zeros_as_missing)
    except MemoryError:
        raise too_big_error(path, "export") from None


def _read_motive(path: Path, zeros_as_missing: bool) -> Recording:
    source = TextLines(path, "a Motive CSV export")
    blocks = iter(source)
    lines: list[str] = []  # the first 40 lines or more: the header rows
    lines_last = True
    for block, last in blocks:
        lines += block
        lines_last = last
        if len(lines) >= 40:
            break
    if not lines or not is_motive_csv(lines[0]):
        raise FileFormatError(f"{path}: first line does not start with 'Format Version,': not a Motive export")
    head = _cells(lines[0])
    info = {head[i].strip().lower(): head[i + 1].strip() for i in range(0, len(head) - 1, 2)}
    meta = file_metadata(path, "motive-csv", checksum=False)  # hashed while it is read
    meta.update(
        format_version=info.get("format version", ""), take_name=info.get("take name", ""),
        export_frame_rate=info.get("export frame rate", ""), length_units=info.get("length units", "Meters"),
        rotation_type=info.get("rotation type", "Quaternion"),
        coordinate_space=info.get("coordinate space", "Global"), up_axis="y",
    )
    if meta["rotation_type"].lower() != "quaternion":
        raise FileFormatError(
            f"{path}: rotations are exported as {meta['rotation_type']!r}; re-export from Motive with "
            "Rotation Type = Quaternion"
        )
    scale, unit = si_scale(meta["length_units"])
    if unit != "m":
        raise FileFormatError(
            f"{path}: Length Units {meta['length_units']!r} is not a length; re-export in Meters or Millimeters"
        )
    # locate the column-name row: first cell "Frame", second starts with "Time"
    axis_row = None
    for i, ln in enumerate(lines[1:40], start=1):
        c = _cells(ln)
        if len(c) >= 2 and c[0].strip().lower() == "frame" and c[1].strip().lower().startswith("time"):
            axis_row = i
            break
    if axis_row is None:
        raise FileFormatError(f"{path}: no 'Frame,Time,...' column row in the first 40 lines: not a Motive export")
    header_rows = [_cells(ln) for ln in lines[1:axis_row] if ln.strip()]
    if len(header_rows) < 3:
        raise FileFormatError(f"{path}: expected type, name, ID and component rows above 'Frame,Time'")
    labelled = {r[1].strip().lower(): r for r in header_rows if len(r) > 1 and r[1].strip()
                and r[1].strip().lower() in ("type", "name", "id", "parent")}
    if "type" in labelled and "name" in labelled:
        types, names = labelled["type"], labelled["name"]
    else:
        types, names = header_rows[0], header_rows[1]
    comps = header_rows[-1]
    axes = _cells(lines[axis_row])
    ncol = len(axes)

    def cell(row: list[str], j: int) -> str:
        return row[j].strip() if j < len(row) else ""

    # data rows, block by block
    first_rows = lines[axis_row + 1:]
    del lines
    malformed = truncated = 0
    parts: list[tuple[np.ndarray, np.ndarray]] = []

    def chunks() -> Iterator[tuple[list[str], bool]]:
        yield first_rows, lines_last
        yield from blocks

    for chunk, last in chunks():
        rows, n_bad, n_cut = split_rows(chunk, ncol, ",", last and source.truncated_tail, skip_blank=True)
        malformed += n_bad
        truncated += n_cut
        if rows:
            parts.append(_rows_to_floats(rows))
    first_rows = []
    meta["sha256"] = source.sha256
    if not parts:
        raise DataError(f"{path}: no data rows below the header; the export is empty")
    vals = np.concatenate([v for v, _ in parts]) if len(parts) > 1 else parts[0][0]
    bad = np.concatenate([b for _, b in parts]) if len(parts) > 1 else parts[0][1]
    del parts
    truncated_tail = source.truncated_tail
    if truncated_tail and bad.size and bad[-1]:
        truncated += 1
        bad[-1] = False
        vals, bad = vals[:-1], bad[:-1]
    malformed += int(bad.sum())
    vals = vals[~bad]
    no_time = ~np.isfinite(vals[:, 1])
    malformed += int(no_time.sum())
    vals = vals[~no_time]
    if malformed:
        warn(meta, f"{path.name}: skipped {malformed} malformed rows (wrong number of fields, text or no time)")
    if truncated:
        warn(meta, f"{path.name}: skipped a truncated last line (the file ends mid-row)")
    meta["rows_skipped"] = malformed + truncated
    if vals.shape[0] == 0:
        raise DataError(f"{path}: no readable data rows; check the export")
    order = np.argsort(vals[:, 1], kind="stable")
    if np.any(np.diff(vals[:, 1]) < 0):
        warn(meta, f"{path.name}: time goes backwards; rows were sorted by time")
    vals = vals[order]
    t_ns = seconds_to_ns(vals[:, 1])
    try:
        rate = float(meta["export_frame_rate"])
    except ValueError:
        rate = float("nan")
    frames_ok = np.all(np.isfinite(vals[:, 0])) and np.all(vals[:, 0] == np.round(vals[:, 0]))
    if np.isfinite(rate) and rate > 0 and frames_ok:
        # Motive's Time column is frame / rate rounded to 1 us; the frame number is exact
        t_frames = np.round(vals[:, 0] * (1e9 / rate)).astype(np.int64)
        if np.all(np.abs(t_frames - t_ns) <= 1_000_000):
            t_ns = t_frames
        else:
            warn(meta, f"{path.name}: Time column disagrees with Frame / {rate:g} Hz by > 1 ms; using Time")
    gaps: list[Gap] = []
    frames = vals[:, 0]
    if np.all(np.isfinite(frames)) and frames.size > 1:
        jumps = np.diff(frames)
        for j in np.flatnonzero(jumps > 1):
            gaps.append(Gap("*", int(t_ns[j]), int(t_ns[j + 1]), int(jumps[j] - 1), "dropped"))

    # group columns: consecutive columns with the same (type, name) form one asset
    assets: dict[tuple[str, str], list[int]] = {}
    for j in range(2, ncol):
        typ, name = cell(types, j), cell(names, j)
        if not typ and not name:
            continue
        assets.setdefault((typ, name), []).append(j)
    chans: dict[str, Channel] = {}
    ctypes: dict[str, str] = {}
    for (typ, name), cols in assets.items():
        prefix = _TYPE_PREFIX.get(typ.lower(), typ.lower().replace(" ", "_") or "asset")
        comp = [cell(comps, j).lower() for j in cols]
        ax = [cell(axes, j).upper() for j in cols]
        rot = [j for j, c, a in zip(cols, comp, ax) if c == "rotation"]
        pos = [j for j, c, a in zip(cols, comp, ax) if c == "position"]
        extra = [(j, c) for j, c in zip(cols, comp) if c not in ("rotation", "position")]

        def by_axis(js: list[int], order: str) -> list[int]:
            m = {cell(axes, j).upper(): j for j in js}
            return [m[a] for a in order if a in m]

        base = f"{prefix}/{name}"
        pos_j = by_axis(pos, "XYZ")
        if len(rot) == 4 and len(pos_j) == 3:
            q_j = by_axis(rot, "XYZW")
            if len(q_j) != 4:
                raise FileFormatError(f"{path}: rigid body {name!r} has rotation columns {ax}, expected X,Y,Z,W")
            v = np.column_stack([vals[:, pos_j] * scale, vals[:, q_j]])
            v, g = mark_missing(base, t_ns, v, zeros=zeros_as_missing)
            gaps += g
            chans[base] = Channel(t_ns, v, unit="m", source=f"{path.name}:{typ}:{name}", fields=POSE_FIELDS,
                                  kind="pose")
            ctypes[base] = f"Motive {typ}"
        elif len(pos_j) == 3:
            v, g = mark_missing(base, t_ns, vals[:, pos_j] * scale, zeros=zeros_as_missing)
            gaps += g
            chans[base] = Channel(t_ns, v, unit="m", source=f"{path.name}:{typ}:{name}", fields=("x", "y", "z"))
            ctypes[base] = f"Motive {typ}"
        elif rot or pos:
            warn(meta, f"{path.name}: {typ} {name!r} has {len(rot)} rotation and {len(pos)} position columns; skipped")
            continue
        for j, c in extra:
            if c == "error per marker" or c == "mean marker error":
                sub, u, s = "marker_error", "m", scale
            elif c == "marker quality":
                sub, u, s = "quality", "", 1.0
            else:
                sub, u, s = (c.replace(" ", "_") or f"col{j}"), "", 1.0
            nm = f"{base}/{sub}"
            v = vals[:, [j]] * s
            gaps += gaps_from_mask(nm, t_ns, ~np.isfinite(v[:, 0]), "nan")
            chans[nm] = Channel(t_ns, v, unit=u, source=f"{path.name}:{typ}:{name}:{c}", fields=("value",))
            ctypes[nm] = f"Motive {typ} {c}"
    if not chans:
        raise DataError(f"{path}: no rigid bodies or markers in the export; check the export settings")
    # frame drops apply to every channel
    final_gaps = []
    for g in gaps:
        if g.channel == "*":
            final_gaps += [Gap(n, g.start_ns, g.end_ns, g.n_missing, g.reason) for n in chans]
        else:
            final_gaps.append(g)
    meta["channel_types"] = ctypes
    return Recording(chans, tuple(final_gaps), meta)

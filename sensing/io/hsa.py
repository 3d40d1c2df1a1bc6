"""The TU Delft HSA (handed shearing auxetic) robot dataset layout -> :class:`Recording`.

One experiment is a folder of headerless CSV files, one row per control step (about 9.3 Hz)::

    time_history.csv                 Unix time [s]                         (N, 1)
    experiment_time_history.csv      time since the experiment start [s]   (N, 1)
    setpoint_time_history.csv        time since the current setpoint [s]   (N, 1)
    goal_positions_history.csv       Dynamixel goal position [tick]        (N, 4)
    present_positions_history.csv    measured position [tick]              (N, 4)
    present_velocities_history.csv   Dynamixel velocity units              (N, 4)
    present_loads_history.csv        Dynamixel "present load" units        (N, 4)
    mocap_frame_data_history.csv     frame, body id, qx, qy, qz, qw, x, y, z  (3N, 9)

Every file is headerless: reading it with a header row drops the first step.  The first row of
``present_*`` is a row of zeros written before the first servo read: it becomes NaN with a gap
of reason ``"zero first row"``.  Mocap frame ``k`` (1-based) belongs to step ``k - 1``; bodies 2, 3
and 4 are the base, the moving platform and the marker ring on one rod.

Channels
--------
``servo/goal_position`` (kind ``command``, unit ``"tick"``, fields ``motor0..motor3``),
``servo/present_position`` (``"tick"``), ``servo/present_velocity`` (``"dxl_velocity"``, raw),
``servo/present_load`` (``"dxl_load"``, raw), ``clock/experiment_time`` and
``clock/setpoint_time`` [s], and ``rigid_body/base``, ``rigid_body/platform``,
``rigid_body/ring`` (kind ``pose``, [m], quaternion ``[qx, qy, qz, qw]``).

World frame
-----------
OptiTrack's world is Y up.  With ``z_up=True`` (default) poses are re-expressed in a Z-up world
by the proper rotation ``C`` that maps ``(x, y, z) -> (x, -z, y)``: positions ``p' = C p`` and
orientations ``R' = C R C^T`` (quaternion vector part ``v' = C v``, scalar unchanged), so a body
whose axes were aligned with the Y-up world keeps its axes aligned with the Z-up world (its own z
axis up).  This is the convention of the dataset's authors (``T_B = T_WB^-1 T_W T_WB``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from sensing.io.reader_common import NAN_TOKENS, POSE_FIELDS, file_metadata, gaps_from_mask, warn
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.time_units import decimal_to_ns, seconds_to_ns
from sysid.errors import DataError, FileFormatError
from sysid.fileio import sha256_file

__all__ = ["read_hsa", "is_hsa_folder", "Y_UP_TO_Z_UP", "HSA_BODIES"]

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""``C``: rotation taking Y-up world coordinates to Z-up ones, ``(x, y, z) -> (x, -z, y)``."""

HSA_BODIES: dict[int, str] = {2: "base", 3: "platform", 4: "ring"}
"""OptiTrack rigid-body id -> channel name suffix."""

_STEP_FILES = {
    "goal_positions_history.csv": ("servo/goal_position", "tick", "command", 4),
    "present_positions_history.csv": ("servo/present_position", "tick", "continuous", 4),
    "present_velocities_history.csv": ("servo/present_velocity", "dxl_velocity", "continuous", 4),
    "present_loads_history.csv": ("servo/present_load", "dxl_load", "continuous", 4),
    "experiment_time_history.csv": ("clock/experiment_time", "s", "continuous", 1),
    "setpoint_time_history.csv": ("clock/setpoint_time", "s", "continuous", 1),
}


def is_hsa_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder in the HSA dataset layout."""
    p = Path(path)
    return p.is_dir() and (p / "time_history.csv").is_file() and (p / "goal_positions_history.csv").is_file()


def _read_matrix(path: Path, ncols: int, meta: dict) -> np.ndarray:
    """A headerless numeric CSV as ``(N, ncols)``; a bad row becomes NaN so rows stay aligned."""
    raw = path.read_bytes()
    if b"\x00" in raw[:65536]:
        raise FileFormatError(f"{path}: contains NUL bytes, not a CSV text file")
    lines = [ln for ln in raw.decode("utf-8", errors="replace").splitlines() if ln.strip()]
    out = np.full((len(lines), ncols), np.nan)
    bad = 0
    for i, ln in enumerate(lines):
        toks = ln.split(",")
        if len(toks) != ncols:
            bad += 1
            continue
        try:
            out[i] = [np.nan if t.strip().lower() in NAN_TOKENS else float(t) for t in toks]
        except ValueError:
            bad += 1
    if bad:
        warn(meta, f"{path.name}: {bad} rows with the wrong number of fields or text became NaN")
    return out


def _z_up(pose: np.ndarray) -> np.ndarray:
    """``(N, 7)`` Y-up poses ``[x, y, z, qx, qy, qz, qw]`` -> Z-up (see the module docstring)."""
    out = pose.copy()
    out[:, 0:3] = pose[:, 0:3] @ Y_UP_TO_Z_UP.T
    out[:, 3:6] = pose[:, 3:6] @ Y_UP_TO_Z_UP.T
    return out


def read_hsa(path: str | Path, *, z_up: bool = True, zeros_as_missing: bool = True) -> Recording:
    """Read one experiment folder of the TU Delft HSA dataset (layout in the module docstring).

    Parameters
    ----------
    path
        The experiment folder (``.../experiments/20221011_174514``).
    z_up
        Re-express poses in a Z-up world (default) instead of OptiTrack's Y-up one.
    zeros_as_missing
        Take exact zero body positions as lost.

    Returns
    -------
    Recording
        Servo, clock and (if the mocap file is there) rigid-body channels on the Unix-time clock of
        ``time_history.csv``; ``metadata["files"]`` maps each file read to its SHA-256 and
        ``metadata["sha256"]`` is the SHA-256 of those (name, checksum) lines, sorted.

    Raises
    ------
    FileFormatError
        If ``path`` is not such a folder.
    DataError
        If the time stamps are unusable.
    """
    folder = Path(path)
    if not is_hsa_folder(folder):
        raise FileFormatError(
            f"{folder}: not an HSA experiment folder (needs time_history.csv and goal_positions_history.csv)"
        )
    meta = file_metadata(folder / "time_history.csv", "hsa")
    meta["path"] = str(folder)
    meta["files"] = {}
    meta["up_axis"] = "z" if z_up else "y"
    t_s = _read_matrix(folder / "time_history.csv", 1, meta)[:, 0]
    t_text = [ln.strip() for ln in (folder / "time_history.csv").read_text(errors="replace").splitlines() if ln.strip()]
    meta["files"]["time_history.csv"] = sha256_file(folder / "time_history.csv")
    n = t_s.size
    step: dict[str, np.ndarray] = {}
    for fname, (_, _, _, k) in _STEP_FILES.items():
        f = folder / fname
        if f.is_file():
            step[fname] = _read_matrix(f, k, meta)
            meta["files"][fname] = sha256_file(f)
    lengths = {"time_history.csv": n} | {f: a.shape[0] for f, a in step.items()}
    m = min(lengths.values())
    if len(set(lengths.values())) > 1:
        warn(meta, f"{folder.name}: files have {sorted(set(lengths.values()))} rows; the first {m} are used")
    t_s = t_s[:m]
    if m == 0 or not np.all(np.isfinite(t_s)):
        raise DataError(f"{folder}: time_history.csv has missing or no stamps; the experiment cannot be placed in time")
    if np.any(np.diff(t_s) <= 0):
        raise DataError(f"{folder}: time_history.csv does not increase; check the file")
    exact = decimal_to_ns(t_text[:m], "s") if len(t_text) >= m else None
    t_ns = exact if exact is not None else seconds_to_ns(t_s)
    chans: dict[str, Channel] = {}
    gaps: list[Gap] = []
    types: dict[str, str] = {}
    zero_first_row = False
    pp = step.get("present_positions_history.csv")
    if pp is not None and m > 1 and np.all(pp[0] == 0) and np.any(pp[1] != 0):
        zero_first_row = True
    for fname, (name, unit, kind, k) in _STEP_FILES.items():
        if fname not in step:
            continue
        v = step[fname][:m].copy()
        fields = tuple(f"motor{i}" for i in range(k)) if k == 4 else ("value",)
        held = np.zeros(m, dtype=bool)
        if zero_first_row and fname.startswith("present_"):
            held[0] = True
            v[0] = np.nan
            gaps.append(Gap(name, int(t_ns[0]), int(t_ns[0]), 1, "zero first row"))
        gaps += gaps_from_mask(name, t_ns, ~np.all(np.isfinite(v), axis=1) & ~held, "nan")
        chans[name] = Channel(t_ns, v, unit=unit, source=f"{folder.name}/{fname}", fields=fields, kind=kind)
        types[name] = "HSA servo log" if name.startswith("servo") else "HSA clock"
    mocap = folder / "mocap_frame_data_history.csv"
    if mocap.is_file():
        meta["files"][mocap.name] = sha256_file(mocap)
        rows = _read_matrix(mocap, 9, meta)
        rows = rows[np.all(np.isfinite(rows[:, :2]), axis=1)]
        frame = rows[:, 0].astype(np.int64)
        ids = rows[:, 1].astype(np.int64)
        outside = (frame < 1) | (frame > m)
        if outside.any():
            warn(meta, f"{mocap.name}: {int(outside.sum())} rows refer to frames outside 1..{m}; skipped")
        for body_id in sorted(set(ids[~outside].tolist())):
            sel = (ids == body_id) & ~outside
            name = f"rigid_body/{HSA_BODIES.get(body_id, f'id{body_id}')}"
            pose = np.full((m, 7), np.nan)
            # file columns: qx, qy, qz, qw, x, y, z  ->  channel fields x, y, z, qx, qy, qz, qw
            pose[frame[sel] - 1] = np.column_stack([rows[sel, 6:9], rows[sel, 2:6]])
            have = np.zeros(m, dtype=bool)
            have[frame[sel] - 1] = True
            if z_up:
                pose = _z_up(pose)
            nan_rows = have & ~np.all(np.isfinite(pose), axis=1)
            zero_rows = have & np.all(pose[:, :3] == 0.0, axis=1) if zeros_as_missing else np.zeros(m, bool)
            pose[zero_rows] = np.nan
            gaps += gaps_from_mask(name, t_ns, ~have, "missing frame")
            gaps += gaps_from_mask(name, t_ns, nan_rows, "nan")
            gaps += gaps_from_mask(name, t_ns, zero_rows, "zeros-as-missing")
            chans[name] = Channel(t_ns, pose, unit="m", source=f"{folder.name}/{mocap.name}:id{body_id}",
                                  fields=POSE_FIELDS, kind="pose")
            types[name] = "OptiTrack rigid body"
    else:
        meta["warnings"].append(f"{folder.name}: no mocap_frame_data_history.csv; servo data only")
    meta["channel_types"] = types
    meta["n_steps"] = m
    listing = "".join(f"{k} {v}\n" for k, v in sorted(meta["files"].items()))
    meta["sha256"] = hashlib.sha256(listing.encode()).hexdigest()
    return Recording(chans, tuple(gaps), meta)

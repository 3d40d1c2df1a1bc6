"""What every table-like reader in :mod:`sensing.io` shares: warnings, missing values, units, provenance.

Used by the CSV / Parquet (:mod:`sensing.io.tables`), C3D, Motive, Vicon and HSA readers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Gap
from sysid.errors import DataError, FileFormatError
from sysid.fileio import sha256_file


class ReaderWarning(UserWarning):
    """Something in a file was skipped or guessed; the recording says what in ``metadata``."""


NAN_TOKENS: frozenset[str] = frozenset(
    {"", "nan", "-nan", "+nan", "nan(ind)", "-nan(ind)", "na", "n/a", "null", "none", "#n/a"}
)
"""Cell texts read as a missing value (compared lower-case, stripped)."""

POSE_FIELDS: tuple[str, ...] = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""Field names of a ``pose`` channel: position then quaternion ``[qx, qy, qz, qw]``."""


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

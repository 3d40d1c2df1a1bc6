"""Time stamps of table-like files: units, their detection, and exact conversion to int64 nanoseconds.

The detection rule (:func:`detect_time_unit`) is described in :mod:`sensing.io.tables`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sysid.errors import DataError, ParameterError

TIME_UNITS: dict[str, int] = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}
"""Nanoseconds per unit."""

TIME_UNIT_ALIASES = {
    "ns": "ns", "nsec": "ns", "nanoseconds": "ns", "nanosecond": "ns",
    "us": "us", "usec": "us", "µs": "us", "microseconds": "us", "microsecond": "us",
    "ms": "ms", "msec": "ms", "milliseconds": "ms", "millisecond": "ms",
    "s": "s", "sec": "s", "secs": "s", "seconds": "s", "second": "s",
}
"""Spellings of time units (lower case) -> ``"ns"``, ``"us"``, ``"ms"`` or ``"s"``."""


def seconds_to_ns(t_s: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 [ns] from float seconds, rounded to the nearest nanosecond."""
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


_EPOCH = {"s": (6.3e8, 4.1e9), "ms": (6.3e11, 4.1e12), "us": (6.3e14, 4.1e15), "ns": (6.3e17, 4.1e18)}


def normalise_time_unit(unit: str) -> str:
    """``"ns"``, ``"us"``, ``"ms"`` or ``"s"`` from a spelled-out unit, else :class:`ParameterError`."""
    key = str(unit).strip().lower()
    if key in TIME_UNIT_ALIASES:
        return TIME_UNIT_ALIASES[key]
    raise ParameterError(f"time_unit {unit!r} is not a time unit; use one of 'ns', 'us', 'ms', 's'")


def detect_time_unit(stamps: np.ndarray) -> tuple[str, str]:
    """Guess the unit of time stamps from their magnitude and spacing (rule in :mod:`sensing.io.tables`).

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
    parts = Decimals.parse(text)
    return None if parts is None else parts.to_ns(unit)


_FRAC_DIGITS = 10
"""Fraction digits :class:`Decimals` keeps: 9 for nanoseconds of seconds, 1 to round."""


@dataclass
class Decimals:
    """Plain decimal numbers split exactly, so that blocks of a column can be parsed one by one
    and converted to nanoseconds once the column's unit is known."""

    negative: np.ndarray  # (N,) bool
    whole: np.ndarray  # (N,) int64, the digits before the point
    frac: np.ndarray  # (N,) int64, the first _FRAC_DIGITS digits after the point, zero-padded
    whole_max: float  # largest integer part, to refuse what overflows int64 ns

    @classmethod
    def parse(cls, text: Sequence[str] | np.ndarray) -> Decimals | None:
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
    def concat(cls, parts: Sequence[Decimals]) -> Decimals:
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

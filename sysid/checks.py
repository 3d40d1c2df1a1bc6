"""One validation helper for arrays and scalars (no ``assert`` as validation anywhere)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sysid.errors import ParameterError, ShapeError

__all__ = ["as_array", "as_vector", "check_positive", "check_finite"]


def as_array(
    name: str,
    value: object,
    shape: Sequence[int | None] | None = None,
    *,
    dtype: type = np.float64,
    hint: str = "",
) -> np.ndarray:
    """Convert ``value`` to an array and check its trailing shape.

    Parameters
    ----------
    name
        The name the user knows the argument by (used in the message).
    value
        Anything ``numpy.asarray`` accepts.
    shape
        Expected trailing shape; ``None`` entries match any length.  Leading batch dimensions
        beyond ``len(shape)`` are allowed only if ``shape`` starts with ``...`` semantics, i.e.
        this checks the *last* ``len(shape)`` dimensions.
    dtype
        Target dtype.
    hint
        How to fix it, appended to the message.

    Returns
    -------
    numpy.ndarray
        The converted array (a view where possible).
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ShapeError(f"{name}: cannot convert {type(value).__name__} to a {np.dtype(dtype)} array"
                         + (f"; {hint}" if hint else "")) from err
    if shape is not None:
        want = tuple(shape)
        got = arr.shape[arr.ndim - len(want):] if arr.ndim >= len(want) else None
        ok = got is not None and all(w is None or w == g for w, g in zip(want, got))
        if not ok:
            pretty = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
            raise ShapeError(
                f"{name}: expected trailing shape {pretty}, got {arr.shape}" + (f"; {hint}" if hint else "")
            )
    return arr


def as_vector(name: str, value: object, n: int, *, hint: str = "") -> np.ndarray:
    """Return a float vector of length ``n``; a scalar is broadcast (shared value)."""
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, str) else None
    if arr is None:
        raise ParameterError(f"{name}: expected a number or {n} numbers, got the string {value!r}")
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ParameterError(
            f"{name}: expected one value or {n} values (one per segment/actuator), got shape {arr.shape}"
            + (f"; {hint}" if hint else "")
        )
    return arr.astype(np.float64, copy=True)


def check_finite(name: str, arr: np.ndarray) -> None:
    """Raise if ``arr`` holds NaN or inf."""
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(np.ravel(arr)))
        raise ParameterError(f"{name}: must be finite, got {float(np.ravel(arr)[bad[0]])} at flat index {bad[0]}")


def check_positive(name: str, arr: np.ndarray, *, strict: bool = True, unit: str = "") -> None:
    """Raise if any element is not (strictly) positive."""
    arr = np.asarray(arr, dtype=np.float64)
    check_finite(name, arr)
    bad = arr <= 0 if strict else arr < 0
    if np.any(bad):
        i = int(np.flatnonzero(np.ravel(bad))[0])
        rel = "> 0" if strict else ">= 0"
        raise ParameterError(
            f"{name}: expected {rel}{' ' + unit if unit else ''}, got {float(np.ravel(arr)[i])!r} at index {i}"
        )

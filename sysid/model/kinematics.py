"""Planar piecewise-constant-curvature (PCC) kinematics, exact and smooth through q = 0.

Conventions (001, eq. 1)
------------------------
* ``q`` : ``(..., n)`` degrees of curvature [rad]; segment ``i`` (0-based) has length ``L_i`` [m].
* The base frame is the identity; the straight arm leaves the base along +x and bends towards +y
  for ``q_i > 0``.
* Segment ``i`` maps frame ``i`` (its start) to frame ``i + 1`` (its end) by 001 eq. (1)::

      T(q) = [[cos q, -sin q, L sin(q)/q], [sin q, cos q, L (1 - cos q)/q], [0, 0, 1]].

* The backbone point of segment ``i`` at arc length ``s`` in ``[0, L_i]`` is the origin of
  ``T_0^{i} . T(q_i s / L_i)`` evaluated with length ``s``; its orientation angle is
  ``sum_{j<i} q_j + q_i s / L_i``.
* Each segment's point mass sits at the middle of its chord (001 Table I, the RPPR element with
  ``d = L sin(q/2)/q``).

How it is computed
------------------
Every translation in the chain is a *chord*: the straight line from the start of a (partial)
segment to a point on it.  With ``x = q s / (2 L)`` the chord of arc length ``s`` is

    c = s sinc(x) (cos(theta + x), sin(theta + x)),   sinc(x) = sin(x)/x,

where ``theta`` is the orientation at the start of the segment (``L sin q/q = L sinc(q/2)
cos(q/2)`` and ``L (1 - cos q)/q = L sinc(q/2) sin(q/2)``, so this *is* eq. 1).  The only
function with a removable singularity is therefore ``sinc``; :func:`sinc_terms` gives it and its
first two derivatives, from a Taylor series below ``SERIES_THRESHOLD`` and the closed form above it,
so that positions, Jacobians and Hessians are exact and smooth at ``q = 0``.

Internally points are complex numbers ``x + i y`` (a rotation by ``phi`` is ``exp(i phi)``); the
public functions return real ``(..., 2)`` arrays.
"""

from __future__ import annotations

import math

import numpy as np

from sysid.checks import as_array
from sysid.errors import ParameterError

__all__ = [
    "SERIES_THRESHOLD",
    "sinc_terms",
    "segment_transform",
    "frames",
    "backbone_point",
    "backbone_jacobian",
    "chord_midpoints",
    "chord_midpoint_jacobians",
    "backbone_curve",
]

#: ``|x|`` below which :func:`sinc_terms` uses its Taylor series [rad].  At 0.25 the closed forms
#: lose at most ``6 eps / x^2 ~ 1e-14`` (relative) to cancellation, and the series (to ``x^12``)
#: is truncated before a term below ``1e-20`` relative, so both sides agree to ~1e-14.
SERIES_THRESHOLD = 0.25

_N_TERMS = 7  # powers y^0 .. y^6 of y = x^2: the next term is below 1e-20 relative at the threshold


def _series_coefficients() -> np.ndarray:
    """``(_N_TERMS, 3)`` coefficients of sinc, sinc'/x and sinc'' in powers of ``y = x^2``."""
    coef = np.zeros((_N_TERMS, 3))
    for m in range(_N_TERMS):
        # sinc(x) = sum_k (-1)^k x^(2k) / (2k+1)!
        coef[m, 0] = (-1) ** m / math.factorial(2 * m + 1)
        # sinc'(x) = x * sum_m (-1)^(m+1) 2(m+1) x^(2m) / (2m+3)!
        coef[m, 1] = (-1) ** (m + 1) * 2 * (m + 1) / math.factorial(2 * m + 3)
        # sinc''(x) = sum_m (-1)^(m+1) (2m+2)(2m+1) x^(2m) / (2m+3)!
        coef[m, 2] = (-1) ** (m + 1) * (2 * m + 2) * (2 * m + 1) / math.factorial(2 * m + 3)
    return coef


_SERIES_COEF = _series_coefficients()
_SERIES_POW = np.arange(_N_TERMS, dtype=np.float64)


def sinc_terms(x: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sinc(x) = sin(x)/x`` and its first two derivatives, exact and smooth at ``x = 0``.

    Parameters
    ----------
    x : (...) [rad]
        Argument (in the kinematics ``x = q s / (2 L)``, half the bending angle of a chord).

    Returns
    -------
    f0, f1, f2 : (...) each
        ``sinc(x)``, ``d sinc/dx = (x cos x - sin x)/x^2`` [1/rad] and
        ``d^2 sinc/dx^2 = ((2 - x^2) sin x - 2 x cos x)/x^3`` [1/rad^2].  For
        ``|x| < SERIES_THRESHOLD`` they come from the Taylor series (to ``x^12``), above it from
        the closed forms; values and derivatives agree across the threshold to ~1e-14 relative.

    Examples
    --------
    >>> f0, f1, f2 = sinc_terms(0.0)
    >>> float(f0), abs(float(f1)), round(float(f2), 15)
    (1.0, 0.0, -0.333333333333333)
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size <= _SCALAR_SIZE:  # a single configuration: scalar maths beats numpy's per-call cost
        terms = [_sinc_scalar(v) for v in x.reshape(-1).tolist()]
        out = np.array(terms, dtype=np.float64).reshape(x.shape + (3,))
        return out[..., 0], out[..., 1], out[..., 2]
    shape = x.shape
    x = x.reshape(-1)
    small = np.abs(x) < SERIES_THRESHOLD
    any_small = bool(small.any())
    # closed forms, evaluated with x replaced by 1 where the series is used (no 0/0)
    xs = x
    if any_small:
        xs = x.copy()
        xs[small] = 1.0
    inv = 1.0 / xs
    f0 = np.sin(xs) * inv
    f1 = (np.cos(xs) - f0) * inv
    f2 = -f0 - (2.0 * f1) * inv
    if any_small:
        xm = x[small]
        ser = ((xm * xm)[:, None] ** _SERIES_POW) @ _SERIES_COEF
        f0[small] = ser[:, 0]
        f1[small] = xm * ser[:, 1]
        f2[small] = ser[:, 2]
    return f0.reshape(shape), f1.reshape(shape), f2.reshape(shape)


_SCALAR_SIZE = 16
_SERIES_ROWS = tuple(tuple(float(c) for c in row) for row in _SERIES_COEF[::-1])  # highest power first


def _sinc_scalar(v: float) -> tuple[float, float, float]:
    """:func:`sinc_terms` of one float, same series and closed forms, in scalar arithmetic."""
    if abs(v) < SERIES_THRESHOLD:
        y = v * v
        a0 = a1 = a2 = 0.0
        for c0, c1, c2 in _SERIES_ROWS:  # Horner in y = v^2
            a0 = a0 * y + c0
            a1 = a1 * y + c1
            a2 = a2 * y + c2
        return a0, v * a1, a2
    inv = 1.0 / v
    f0 = math.sin(v) * inv
    f1 = (math.cos(v) - f0) * inv
    return f0, f1, -f0 - (2.0 * f1) * inv


# ---------------------------------------------------------------------- chain internals
def _lengths(lengths: object, n: int) -> np.ndarray:
    arr = np.asarray(lengths, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ParameterError(
            f"lengths: expected one value or {n} values (one per segment of q), got shape {arr.shape}"
        )
    return arr


def _q_and_lengths(q: object, lengths: object) -> tuple[np.ndarray, np.ndarray]:
    qa = as_array("q", q, (None,), hint="pass degrees of curvature with shape (..., n) [rad]")
    if qa.ndim == 0 or qa.shape[-1] == 0:
        raise ParameterError(f"q: expected shape (..., n) with n >= 1, got {qa.shape}")
    return qa, _lengths(lengths, qa.shape[-1])


def chain(q: np.ndarray, lengths: np.ndarray, order: int = 1) -> dict[str, np.ndarray]:
    """Complex chords of the full segments and their derivatives.

    Returns a dict with (all ``(..., n)``): ``th0`` start orientation of each segment [rad],
    ``e`` chord [m], ``de`` = d e / d q_i, ``dde`` = d^2 e / d q_i^2 (``order >= 2``) and ``p``
    the end point of each segment [m].  A change of an earlier ``q_j`` rotates ``e`` by
    ``1j * e``.
    """
    theta = np.cumsum(q, axis=-1)
    th0 = theta - q
    half = 0.5 * q
    f0, f1, f2 = sinc_terms(half)
    u = np.exp(1j * (th0 + half))
    e = (lengths * f0) * u
    de = (0.5 * lengths) * (f1 + 1j * f0) * u
    out = {"theta": theta, "th0": th0, "e": e, "de": de, "p": np.cumsum(e, axis=-1)}
    if order >= 2:
        out["dde"] = (0.25 * lengths) * (f2 - f0 + 2j * f1) * u
    return out


def masks(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``strict[i, j] = j < i`` and ``half = strict + eye / 2`` as float arrays."""
    strict = np.tril(np.ones((n, n)), -1)
    return strict, strict + 0.5 * np.eye(n)


def midpoint_jacobian(ch: dict[str, np.ndarray], strict: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Complex chord-midpoint positions ``(..., n)`` and Jacobians ``(..., n_mass, n_q)``.

    For mass ``i`` and an earlier segment ``j < i``: ``J_ij = de_j + 1j (p_ci - p_j)`` (segment ``j``
    changes its own chord and rotates everything beyond its end ``p_j``); ``J_ii = de_i / 2``
    (the half chord scales with the full one); ``J_ij = 0`` for ``j > i``.
    """
    e, de, p = ch["e"], ch["de"], ch["p"]
    pc = p - 0.5 * e
    jac = de[..., None, :] * half + 1j * (pc[..., :, None] - p[..., None, :]) * strict
    return pc, jac


def to_real(z: np.ndarray, axis: int = -1) -> np.ndarray:
    """Complex planar vectors as real ``(x, y)`` pairs stacked along ``axis``."""
    return np.stack((z.real, z.imag), axis=axis)


def _check_segment(segment: int, n: int) -> int:
    if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or not 0 <= int(segment) < n:
        raise ParameterError(f"segment: expected a 0-based segment index in 0..{n - 1}, got {segment!r}")
    return int(segment)


def _check_s(s: object, length: float, segment: int) -> np.ndarray:
    sa = np.asarray(s, dtype=np.float64)
    if not np.all(np.isfinite(sa)) or np.any(sa < 0.0) or np.any(sa > length):
        raise ParameterError(
            f"s: arc length along segment {segment} must lie in [0, {length!r}] m, got {s!r}"
        )
    return sa


def backbone_terms(
    q: np.ndarray, lengths: np.ndarray, segment: int, s: np.ndarray, jacobian: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """Complex backbone point ``(...)`` and, optionally, its Jacobian ``(..., n)``."""
    n = q.shape[-1]
    i = _check_segment(segment, n)
    s = _check_s(s, float(lengths[i]), i)
    ch = chain(q, lengths)
    beta = s / (2.0 * lengths[i])
    x = q[..., i] * beta
    f0, f1, _ = sinc_terms(x)
    u = np.exp(1j * (ch["th0"][..., i] + x))
    start = ch["p"][..., i] - ch["e"][..., i]
    point = start + s * f0 * u
    if not jacobian:
        return point, None
    shape = np.broadcast_shapes(point.shape, q.shape[:-1])
    point = np.broadcast_to(point, shape)
    jac = np.zeros(shape + (n,), dtype=np.complex128)
    if i > 0:
        jac[..., :i] = ch["de"][..., :i] + 1j * (point[..., None] - ch["p"][..., :i])
    jac[..., i] = s * beta * (f1 + 1j * f0) * u
    return point, jac


# ---------------------------------------------------------------------- public functions
def segment_transform(q: np.ndarray | float, length: np.ndarray | float) -> np.ndarray:
    """Homogeneous transform of one constant-curvature segment, 001 eq. (1).

    Parameters
    ----------
    q : (...) [rad]
        Degree of curvature (bending angle) of the segment.
    length : (...) [m]
        Segment length, broadcast against ``q``.

    Returns
    -------
    (..., 3, 3)
        ``[[cos q, -sin q, L sin(q)/q], [sin q, cos q, L (1 - cos q)/q], [0, 0, 1]]``, with the
        translation written as ``L sinc(q/2) (cos(q/2), sin(q/2))`` so that ``q = 0`` gives
        ``(L, 0)`` exactly.
    """
    q = np.asarray(q, dtype=np.float64)
    length = np.asarray(length, dtype=np.float64)
    q, length = np.broadcast_arrays(q, length)
    c, s = np.cos(q), np.sin(q)
    chord = length * sinc_terms(0.5 * q)[0]
    out = np.zeros(q.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 0, 2] = chord * np.cos(0.5 * q)
    out[..., 1, 2] = chord * np.sin(0.5 * q)
    out[..., 2, 2] = 1.0
    return out


def frames(q: np.ndarray, lengths: np.ndarray | float) -> np.ndarray:
    """Base frame and the frame at the end of every segment, ``T_0^0 = I, T_0^1, ..., T_0^n``.

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths (a scalar is shared).

    Returns
    -------
    (..., n + 1, 3, 3)
        Homogeneous transforms in the base frame; ``[..., i + 1, :, :]`` is the product of
        001 eq. (1) over segments ``0..i``.
    """
    q, lengths = _q_and_lengths(q, lengths)
    ch = chain(q, lengths)
    theta, p = ch["theta"], ch["p"]
    out = np.zeros(q.shape[:-1] + (q.shape[-1] + 1, 3, 3))
    out[..., 0, 0, 0] = out[..., 0, 1, 1] = 1.0
    c, s = np.cos(theta), np.sin(theta)
    out[..., 1:, 0, 0] = c
    out[..., 1:, 0, 1] = -s
    out[..., 1:, 1, 0] = s
    out[..., 1:, 1, 1] = c
    out[..., 1:, 0, 2] = p.real
    out[..., 1:, 1, 2] = p.imag
    out[..., :, 2, 2] = 1.0
    return out


def backbone_point(q: np.ndarray, lengths: np.ndarray | float, segment: int, s: np.ndarray | float) -> np.ndarray:
    """Position of the backbone at arc length ``s`` along segment ``segment``.

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths.
    segment : int
        0-based segment index.
    s : (...) [m]
        Arc length from the segment's start, in ``[0, lengths[segment]]``; broadcast against the
        batch dimensions of ``q``.

    Returns
    -------
    (..., 2) [m]
        ``(x, y)`` in the base frame; the batch shape is ``broadcast(q.shape[:-1], s.shape)``.
    """
    q, lengths = _q_and_lengths(q, lengths)
    point, _ = backbone_terms(q, lengths, segment, s, jacobian=False)
    return to_real(point)


def backbone_jacobian(q: np.ndarray, lengths: np.ndarray | float, segment: int, s: np.ndarray | float) -> np.ndarray:
    """Jacobian of :func:`backbone_point` with respect to ``q``.

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths.
    segment : int
        0-based segment index.
    s : (...) [m]
        Arc length in ``[0, lengths[segment]]``, broadcast against the batch dimensions of ``q``.

    Returns
    -------
    (..., 2, n) [m/rad]
        ``d p / d q``; columns beyond ``segment`` are zero.
    """
    q, lengths = _q_and_lengths(q, lengths)
    _, jac = backbone_terms(q, lengths, segment, s, jacobian=True)
    return to_real(jac, axis=-2)


def chord_midpoints(q: np.ndarray, lengths: np.ndarray | float) -> np.ndarray:
    """Middle of each segment's chord, where its point mass sits (001 Table I).

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths.

    Returns
    -------
    (..., n, 2) [m]
        ``p_ci = p_{i-1} + R_{i-1} (L_i sin(q_i)/(2 q_i), L_i (1 - cos q_i)/(2 q_i))``, i.e. the
        mean of the segment's two end points.
    """
    q, lengths = _q_and_lengths(q, lengths)
    ch = chain(q, lengths)
    return to_real(ch["p"] - 0.5 * ch["e"])


def chord_midpoint_jacobians(q: np.ndarray, lengths: np.ndarray | float) -> np.ndarray:
    """Jacobians of :func:`chord_midpoints` with respect to ``q``.

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths.

    Returns
    -------
    (..., n, 2, n) [m/rad]
        ``[..., i, :, j] = d p_ci / d q_j`` (zero for ``j > i``).
    """
    q, lengths = _q_and_lengths(q, lengths)
    strict, half = masks(q.shape[-1])
    _, jac = midpoint_jacobian(chain(q, lengths), strict, half)
    return to_real(jac, axis=-2)


def backbone_curve(q: np.ndarray, lengths: np.ndarray | float, points_per_segment: int = 20) -> np.ndarray:
    """Densely sampled backbone, for plots.

    Parameters
    ----------
    q : (..., n) [rad]
        Degrees of curvature.
    lengths : (n,) [m]
        Segment lengths.
    points_per_segment : int
        Samples per segment, equally spaced in arc length (the segment's end included).

    Returns
    -------
    (..., n * points_per_segment + 1, 2) [m]
        The base point followed by, for each segment, the points at ``s = L_i k / P``,
        ``k = 1..P``.
    """
    q, lengths = _q_and_lengths(q, lengths)
    if isinstance(points_per_segment, bool) or not isinstance(points_per_segment, (int, np.integer)) \
            or points_per_segment < 1:
        raise ParameterError(f"points_per_segment: expected an integer >= 1, got {points_per_segment!r}")
    n = q.shape[-1]
    ch = chain(q, lengths)
    frac = np.arange(1, points_per_segment + 1) / points_per_segment  # (P,)
    s = lengths[:, None] * frac  # (n, P)
    x = q[..., :, None] * (0.5 * frac)  # (..., n, P)
    f0 = sinc_terms(x)[0]
    start = (ch["p"] - ch["e"])[..., :, None]
    pts = start + s * f0 * np.exp(1j * (ch["th0"][..., :, None] + x))
    pts = pts.reshape(q.shape[:-1] + (n * points_per_segment,))
    base = np.zeros(q.shape[:-1] + (1,), dtype=np.complex128)
    return to_real(np.concatenate((base, pts), axis=-1))

"""Spatial piecewise-constant-curvature (PCC) kinematics in the parametrisation of 000.

Parametrisation (000: Della Santina, Bicchi and Rus, "On an improved state parametrization for soft
robots with piecewise constant curvature", RA-L 2020)
----------------------------------------------------------------------------------------------
Segment ``i`` has rest length ``L0_i`` [m] and a *chamber distance* ``d_i`` [m] (the distance from
the backbone at which 000 measures the length differences).  Its configuration is
``q_i = (dx_i, dy_i, dL_i)`` [m]: with bending angle ``theta`` in the plane at angle ``phi``,
``dx = theta d cos(phi)``, ``dy = theta d sin(phi)``, and ``dL`` the elongation, so the arc length
is ``L = L0 + dL``.  The full configuration is flat, ``q = (dx_1, dy_1, dL_1, dx_2, ...)``, shape
``(..., 3 n)``, in the field order ``dx1, dy1, dL1, ...`` that softarm's mocap path writes.

Frames follow softarm's mocap convention (the frames -> q conversion in ``sensing``): every frame's
local x axis is the backbone tangent, the straight arm leaves the base along +x, and the bending
direction at angle ``phi`` is ``cos(phi) y + sin(phi) z`` of the segment's start frame, so
``phi = 0`` is the planar arm of 001 with ``q_planar = dx / d``.  With
``v = (dx, dy) / d`` (``|v| = theta``) the segment's relative pose is::

    R = exp([w]x) = I + a(u) K + b(u) K^2,     w = (0, -v_y, v_x),  K = [w]x,  u = |v|^2,
    p = L (a(u), b(u) v_x, b(u) v_y),

    a(u) = sin(theta)/theta,   b(u) = (1 - cos(theta))/theta^2,

(Rodrigues' formula; ``p = L int_0^1 R(sigma) e_x d sigma``).  The point at arc fraction
``s`` in ``[0, 1]`` of the segment has the same formulas with ``v -> s v`` and ``L -> s L``.

How it is kept exact through the straight configuration
--------------------------------------------------------
``a`` and ``b`` are entire functions of ``u = theta^2``; every entry of ``R`` and ``p`` is a
polynomial in ``(v_x, v_y)`` times ``a(u)`` or ``b(u)``.  :func:`bend_terms` gives ``a, b`` and
their first two derivatives with respect to ``u`` from their Taylor series in ``u`` for
``u < SPATIAL_SERIES_THRESHOLD`` and from the closed forms above it, so positions, Jacobians and
Hessians are exact and smooth at ``dx = dy = 0`` (no ``0/0``, no square root of ``u``).  The closed
forms of the second derivatives lose about ``720 eps / theta^6`` (relative) to cancellation, which
is why the series is used up to ``theta = 2`` (``u = 4``), where that loss is ~11 eps; the series
(to ``u^17``) is truncated there below 1e-20 relative.

Chains
------
``G_0 = I`` and ``G_{j+1} = G_j T_j(q_j)`` are the world frames at the segment starts (and the tip).
A backbone point of segment ``i`` is ``x = G_i T_i(q_i, s) e_4``.  With the world-frame operators
``Xi_jk = G_j (dT_j/dq_jk) G_{j+1}^{-1}`` (a twist: skew rotation part) the Jacobian column of an
earlier coordinate ``q_jk`` (``j < i``) is ``Xi_jk x`` and the Hessian blocks are
``Xi_jk Xi_lm x`` (``j < l < i``), ``Xi_jk dx/dq_im`` (``j < l = i``),
``G_j (d^2 T_j/dq_jk dq_jm) G_{j+1}^{-1} x`` (``j = l < i``) and ``G_i d^2(T_i(s) e_4)``
(``j = l = i``), all exact products of the segment terms above.
"""

from __future__ import annotations

import math

import numpy as np

from sysid.checks import as_array, as_vector, check_positive
from sysid.errors import ParameterError

__all__ = [
    "SPATIAL_SERIES_THRESHOLD",
    "bend_terms",
    "spatial_segment_terms",
    "spatial_segment_transform",
    "spatial_frames",
    "spatial_point",
    "spatial_point_jacobian",
    "spatial_point_hessian",
    "spatial_backbone_curve",
    "SpatialChain",
]

#: ``u = theta^2`` [rad^2] below which :func:`bend_terms` uses its Taylor series (see the module notes).
SPATIAL_SERIES_THRESHOLD = 4.0

_N_TERMS = 18  # powers u^0 .. u^17: at u = 4 the first dropped term of b'' is below 1e-20 relative


def _series_coefficients() -> np.ndarray:
    """``(_N_TERMS, 6)`` coefficients in powers of ``u`` of a, a', a'', b, b', b''."""
    coef = np.zeros((_N_TERMS, 6))
    for k in range(_N_TERMS):
        for col, shift in ((0, 1), (3, 2)):  # a = sum (-u)^k/(2k+1)!, b = sum (-u)^k/(2k+2)!
            for order in range(3):
                m = k + order  # coefficient of u^k in the order-th derivative comes from u^m
                c = (-1) ** m / math.factorial(2 * m + shift)
                c *= math.perm(m, order)
                coef[k, col + order] = c
    return coef


_COEF = _series_coefficients()
_COEF_ROWS = tuple(tuple(float(c) for c in row) for row in _COEF[::-1])


def _bend_scalar(u: float) -> tuple[float, float, float, float, float, float]:
    if u < SPATIAL_SERIES_THRESHOLD:
        acc = [0.0] * 6
        for row in _COEF_ROWS:  # Horner in u
            for c in range(6):
                acc[c] = acc[c] * u + row[c]
        return tuple(acc)  # type: ignore[return-value]
    th = math.sqrt(u)
    sn, cs = math.sin(th), math.cos(th)
    return _closed(th, sn, cs)


def _closed(th, sn, cs):  # noqa: ANN001, ANN202 - scalars or arrays alike
    t2 = th * th
    a = sn / th
    a1 = (th * cs - sn) / (2.0 * t2 * th)
    a2 = (3.0 * sn - 3.0 * th * cs - t2 * sn) / (4.0 * t2 * t2 * th)
    b = (1.0 - cs) / t2
    b1 = (th * sn - 2.0 + 2.0 * cs) / (2.0 * t2 * t2)
    b2 = (t2 * cs - 5.0 * th * sn - 8.0 * cs + 8.0) / (4.0 * t2 * t2 * t2)
    return a, a1, a2, b, b1, b2


def bend_terms(u: np.ndarray | float) -> tuple[np.ndarray, ...]:
    """``a(u) = sin(theta)/theta``, ``b(u) = (1 - cos theta)/theta^2`` and their u-derivatives.

    Parameters
    ----------
    u : (...) [rad^2]
        ``theta^2 = (dx^2 + dy^2) / d^2``, non-negative.

    Returns
    -------
    a, da, dda, b, db, ddb : (...) each
        ``a``, ``da/du``, ``d^2a/du^2``, ``b``, ``db/du``, ``d^2b/du^2`` (per rad^2 powers).  From the
        Taylor series in ``u`` below :data:`SPATIAL_SERIES_THRESHOLD`, the closed forms above.

    Examples
    --------
    >>> [round(float(x), 12) for x in bend_terms(0.0)]
    [1.0, -0.166666666667, 0.016666666667, 0.5, -0.041666666667, 0.002777777778]
    """
    u = np.asarray(u, dtype=np.float64)
    if u.size <= 8:
        vals = np.array([_bend_scalar(v) for v in u.reshape(-1).tolist()], dtype=np.float64)
        vals = vals.reshape(u.shape + (6,))
        return tuple(vals[..., c] for c in range(6))
    shape = u.shape
    flat = u.reshape(-1)
    small = flat < SPATIAL_SERIES_THRESHOLD
    out = np.empty((flat.size, 6))
    if small.any():
        us = flat[small]
        acc = np.zeros((us.size, 6))
        for row in _COEF[::-1]:
            acc = acc * us[:, None] + row
        out[small] = acc
    big = ~small
    if big.any():
        th = np.sqrt(flat[big])
        out[big] = np.stack(_closed(th, np.sin(th), np.cos(th)), axis=-1)
    return tuple(out[:, c].reshape(shape) for c in range(6))


# ---------------------------------------------------------------------- constant matrices
_E = np.eye(3)
_KX = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # dK/dv_x
_KY = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # dK/dv_y
_KK = np.stack([_KX, _KY])
_E11 = np.outer(_E[0], _E[0])
# d^2 M / dv_k dv_l (constant): -2 delta_kl E11 - (e_{k+1} e_{l+1}^T + e_{l+1} e_{k+1}^T)
_D2M = np.zeros((2, 2, 3, 3))
for _k in range(2):
    for _l in range(2):
        _D2M[_k, _l] = -(np.outer(_E[_k + 1], _E[_l + 1]) + np.outer(_E[_l + 1], _E[_k + 1]))
        if _k == _l:
            _D2M[_k, _l] -= 2.0 * _E11


def spatial_segment_terms(
    q3: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float,
    s: np.ndarray | float = 1.0, order: int = 0,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Homogeneous pose of a (partial) segment and its first and second derivatives.

    Parameters
    ----------
    q3 : (..., 3) [m]
        ``(dx, dy, dL)`` of the segment.
    chamber_distance, rest_length : (...) [m]
        ``d`` and ``L0`` (broadcast against ``q3[..., 0]``).
    s : (...) [-]
        Arc fraction in ``[0, 1]`` (1: the whole segment).
    order : {0, 1, 2}
        Highest derivative returned.

    Returns
    -------
    T : (..., 4, 4)
        Pose of the point at arc fraction ``s`` in the segment's start frame.
    dT : (..., 3, 4, 4) or None
        ``dT/dq_k`` (``order >= 1``).
    d2T : (..., 3, 3, 4, 4) or None
        ``d^2T/dq_k dq_l`` (``order >= 2``).
    """
    q3 = np.asarray(q3, dtype=np.float64)
    d = np.asarray(chamber_distance, dtype=np.float64)
    ell0 = np.asarray(rest_length, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    c = s / d
    vx, vy = c * q3[..., 0], c * q3[..., 1]
    ell = s * (ell0 + q3[..., 2])
    vx, vy, ell, c, s = np.broadcast_arrays(vx, vy, ell, c, s)
    u = vx * vx + vy * vy
    a, a1, a2, b, b1, b2 = bend_terms(u)
    shape = u.shape
    v = np.stack([vx, vy], axis=-1)  # (..., 2)
    vt = np.zeros(shape + (3,))
    vt[..., 1], vt[..., 2] = vx, vy  # (0, v_x, v_y)
    kmat = vx[..., None, None] * _KX + vy[..., None, None] * _KY
    mmat = -u[..., None, None] * _E11 - vt[..., :, None] * vt[..., None, :]
    big_t = np.zeros(shape + (4, 4))
    big_t[..., :3, :3] = _E + a[..., None, None] * kmat + b[..., None, None] * mmat
    pvec = a[..., None] * _E[0] + b[..., None] * vt
    big_t[..., :3, 3] = ell[..., None] * pvec
    big_t[..., 3, 3] = 1.0
    if order < 1:
        return big_t, None, None
    x2 = lambda arr: arr[..., None, None]  # noqa: E731
    # dM/dv_k = -2 v_k E11 - (e_{k+1} vt^T + vt e_{k+1}^T), k = 0, 1
    ek = _E[1:3]  # (2, 3)
    dm = (-2.0 * v[..., :, None, None] * _E11
          - (ek[:, :, None] * vt[..., None, None, :] + vt[..., None, :, None] * ek[:, None, :]))
    dr = (2.0 * x2(a1 * 1.0)[..., None, :, :] * v[..., :, None, None] * kmat[..., None, :, :]
          + x2(a)[..., None, :, :] * _KK
          + 2.0 * x2(b1)[..., None, :, :] * v[..., :, None, None] * mmat[..., None, :, :]
          + x2(b)[..., None, :, :] * dm)  # (..., 2, 3, 3) d R / d v_k
    dp = (2.0 * (a1[..., None] * v)[..., :, None] * _E[0]
          + 2.0 * (b1[..., None] * v)[..., :, None] * vt[..., None, :]
          + b[..., None, None] * ek)  # (..., 2, 3) d P / d v_k
    dt = np.zeros(shape + (3, 4, 4))
    dt[..., :2, :3, :3] = c[..., None, None, None] * dr
    dt[..., :2, :3, 3] = (ell * c)[..., None, None] * dp
    dt[..., 2, :3, 3] = s[..., None] * pvec
    if order < 2:
        return big_t, dt, None
    vv = v[..., :, None] * v[..., None, :]  # (..., 2, 2)
    delta = np.eye(2)
    fa = 4.0 * a2[..., None, None] * vv + 2.0 * a1[..., None, None] * delta
    fb = 4.0 * b2[..., None, None] * vv + 2.0 * b1[..., None, None] * delta
    # v_k K_l + v_l K_k and v_k dM_l + v_l dM_k, (..., 2, 2, 3, 3)
    vk_kl = v[..., :, None, None, None] * _KK[None, :, :, :]
    vk_ml = v[..., :, None, None, None] * dm[..., None, :, :, :]
    d2r = (fa[..., None, None] * kmat[..., None, None, :, :]
           + 2.0 * a1[..., None, None, None, None] * (vk_kl + np.swapaxes(vk_kl, -3, -4))
           + fb[..., None, None] * mmat[..., None, None, :, :]
           + 2.0 * b1[..., None, None, None, None] * (vk_ml + np.swapaxes(vk_ml, -3, -4))
           + b[..., None, None, None, None] * _D2M)
    vk_el = v[..., :, None, None] * ek[None, :, :]  # (..., 2, 2, 3): v_k e_{l+1}
    d2p = (fa[..., None] * _E[0] + fb[..., None] * vt[..., None, None, :]
           + 2.0 * b1[..., None, None, None] * (vk_el + np.swapaxes(vk_el, -2, -3)))
    d2t = np.zeros(shape + (3, 3, 4, 4))
    cc = (c * c)[..., None, None, None, None]
    d2t[..., :2, :2, :3, :3] = cc * d2r
    d2t[..., :2, :2, :3, 3] = (ell * c * c)[..., None, None, None] * d2p
    cross = (s * c)[..., None, None] * dp  # d^2 p / dv_k dL, (..., 2, 3)
    d2t[..., :2, 2, :3, 3] = cross
    d2t[..., 2, :2, :3, 3] = cross
    return big_t, dt, d2t


# ---------------------------------------------------------------------- checks
def _geometry(q: object, chamber_distance: object, rest_length: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qa = as_array("q", q, (None,), hint="pass (dx_1, dy_1, dL_1, dx_2, ...) with shape (..., 3 n) [m]")
    if qa.ndim == 0 or qa.shape[-1] == 0 or qa.shape[-1] % 3:
        raise ParameterError(
            f"q: expected shape (..., 3 n) = (dx_1, dy_1, dL_1, ...) per segment [m], got {qa.shape}"
        )
    n = qa.shape[-1] // 3
    d = as_vector("chamber_distance", chamber_distance, n)
    ell0 = as_vector("rest_length", rest_length, n)
    check_positive("chamber_distance", d, unit="m")
    check_positive("rest_length", ell0, unit="m")
    return qa.reshape(qa.shape[:-1] + (n, 3)), d, ell0


def _check_point(segment: object, s: object, n: int) -> tuple[int, float]:
    if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or not 0 <= int(segment) < n:
        raise ParameterError(f"segment: expected a 0-based segment index in 0..{n - 1}, got {segment!r}")
    try:
        sf = float(s)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        sf = float("nan")
    if not 0.0 <= sf <= 1.0:
        raise ParameterError(f"s: expected an arc fraction in [0, 1] of segment {segment}, got {s!r}")
    return int(segment), sf


def _inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid homogeneous transforms ``(..., 4, 4)``."""
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ t[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


class SpatialChain:
    """Frames, Jacobians and Hessians of backbone points of one spatial PCC configuration (batch).

    Built once per ``q`` and queried for any number of points; the model uses it for its mass
    points, the public functions for one point.

    Parameters
    ----------
    q : (..., n, 3) [m]
        ``(dx, dy, dL)`` per segment.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0`` per segment.
    order : {0, 1, 2}
        Highest derivative the chain supports (1: Jacobians, 2: Hessians).

    Attributes
    ----------
    frames : (..., n + 1, 4, 4)
        ``G_0 = I, ..., G_n``: world frames at the segment starts and the tip.
    """

    def __init__(self, q: np.ndarray, chamber_distance: np.ndarray, rest_length: np.ndarray, order: int = 1) -> None:
        self.q = q
        self.d = chamber_distance
        self.ell0 = rest_length
        self.n = q.shape[-2]
        self.order = order
        self.batch = q.shape[:-2]
        t, dt, d2t = spatial_segment_terms(q, chamber_distance, rest_length, 1.0, order)
        g = np.empty(self.batch + (self.n + 1, 4, 4))
        g[..., 0, :, :] = np.eye(4)
        for j in range(self.n):
            g[..., j + 1, :, :] = g[..., j, :, :] @ t[..., j, :, :]
        self.frames = g
        if order >= 1:
            gin = _inverse(g[..., 1:, :, :])  # (..., n, 4, 4)
            gj = g[..., :-1, None, :, :]
            # Xi[..., j, k] = G_j dT_jk G_{j+1}^-1, flattened to (..., 3n, 4, 4)
            xi = gj @ dt @ gin[..., :, None, :, :]
            self.xi = xi.reshape(self.batch + (3 * self.n, 4, 4))
            if order >= 2:
                self.xi2 = gj[..., None, :, :] @ d2t @ gin[..., :, None, None, :, :]  # (..., n, 3, 3, 4, 4)

    def point(self, segment: int, s: float) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Pose, position Jacobian and position Hessian of the backbone point ``(segment, s)``.

        Returns
        -------
        pose : (..., 4, 4)
            World pose of the point (x axis tangent).
        jac : (..., 3, 3n) [m/m] or None
            ``d x / d q`` (``order >= 1``); columns beyond the segment are zero.
        hess : (..., 3, 3n, 3n) [1/m] or None
            ``d^2 x / d q_a d q_b`` (``order >= 2``), symmetric in the last two axes.
        """
        tl, dtl, d2tl = spatial_segment_terms(self.q[..., segment, :], self.d[segment], self.ell0[segment], s,
                                              self.order)
        return self._assemble(segment, tl, dtl, d2tl)

    def points(self, where: list[tuple[int, float]]) -> list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
        """:meth:`point` for several ``(segment, s)`` at once (one vectorised call for the local terms)."""
        seg = np.array([w[0] for w in where], dtype=np.int64)
        s = np.array([w[1] for w in where], dtype=np.float64)
        tl, dtl, d2tl = spatial_segment_terms(self.q[..., seg, :], self.d[seg], self.ell0[seg], s, self.order)
        return [self._assemble(int(seg[k]), tl[..., k, :, :], None if dtl is None else dtl[..., k, :, :, :],
                               None if d2tl is None else d2tl[..., k, :, :, :, :]) for k in range(len(where))]

    def _assemble(self, i: int, tl: np.ndarray, dtl: np.ndarray | None,
                  d2tl: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        order = self.order
        gi = self.frames[..., i, :, :]
        pose = gi @ tl
        if order < 1:
            return pose, None, None
        nq = 3 * self.n
        xbar = pose[..., :, 3]  # (..., 4) homogeneous point
        y = np.zeros(self.batch + (nq, 4))  # Jacobian columns, homogeneous (last entry 0)
        if i > 0:
            y[..., : 3 * i, :] = (self.xi[..., : 3 * i, :, :] @ xbar[..., None, :, None])[..., 0]
        own = (gi[..., None, :, :] @ dtl[..., :, :, 3:4])[..., 0]  # (..., 3, 4)
        y[..., 3 * i: 3 * i + 3, :] = own
        jac = np.swapaxes(y[..., :3], -1, -2)
        if order < 2:
            return pose, jac, None
        seg = np.repeat(np.arange(self.n), 3)
        upper = (seg[:, None] < seg[None, :]) & (seg[None, :] <= i)  # earlier a acts on later b's column
        h = np.zeros(self.batch + (nq, nq, 3))
        if upper.any():
            m = np.einsum("...aij,...bj->...abi", self.xi[..., :3, :], y)  # Xi_a applied to column b
            m = m * upper[:, :, None]
            h = m + np.swapaxes(m, -2, -3)
        for j in range(i):
            blk = (self.xi2[..., j, :, :, :3, :] @ xbar[..., None, None, :, None])[..., 0]  # (..., 3, 3, 3)
            h[..., 3 * j: 3 * j + 3, 3 * j: 3 * j + 3, :] = blk
        own2 = (gi[..., None, None, :3, :] @ d2tl[..., :, :, :, 3:4])[..., 0]
        h[..., 3 * i: 3 * i + 3, 3 * i: 3 * i + 3, :] = own2
        return pose, jac, np.moveaxis(h, -1, -3)

    def angular_jacobian(self, segment: int, s: float) -> np.ndarray:
        """``(..., 3, 3n)`` [rad/m]: world angular velocity of the point's frame per unit ``q'``."""
        if self.order < 1:
            raise ParameterError("angular_jacobian needs a chain built with order >= 1")
        i = segment
        tl, dtl, _ = spatial_segment_terms(self.q[..., i, :], self.d[i], self.ell0[i], s, 1)
        gi = self.frames[..., i, :3, :3]
        w = np.zeros(self.batch + (3, 3 * self.n))
        xi = self.xi[..., : 3 * i, :3, :3]
        w[..., 0, : 3 * i] = xi[..., 2, 1]
        w[..., 1, : 3 * i] = xi[..., 0, 2]
        w[..., 2, : 3 * i] = xi[..., 1, 0]
        rl = tl[..., None, :3, :3]
        om = gi[..., None, :, :] @ dtl[..., :3, :3] @ np.swapaxes(rl, -1, -2) @ np.swapaxes(gi, -1, -2)[..., None, :, :]
        w[..., 0, 3 * i: 3 * i + 3] = om[..., 2, 1]
        w[..., 1, 3 * i: 3 * i + 3] = om[..., 0, 2]
        w[..., 2, 3 * i: 3 * i + 3] = om[..., 1, 0]
        return w


# ---------------------------------------------------------------------- public functions
def spatial_segment_transform(
    q3: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float, s: float = 1.0,
) -> np.ndarray:
    """Pose of the point at arc fraction ``s`` of one segment in its start frame (000).

    Parameters
    ----------
    q3 : (..., 3) [m]
        ``(dx, dy, dL)``.
    chamber_distance, rest_length : (...) [m]
        ``d`` and ``L0``.
    s : float
        Arc fraction in ``[0, 1]``.

    Returns
    -------
    (..., 4, 4)
        ``[[R, p], [0, 1]]`` with ``R, p`` of the module notes (``v -> s v``, ``L -> s L``).
    """
    q3 = as_array("q3", q3, (3,), hint="pass (dx, dy, dL) [m]")
    _check_point(0, s, 1)
    d = np.asarray(chamber_distance, dtype=np.float64)
    ell0 = np.asarray(rest_length, dtype=np.float64)
    check_positive("chamber_distance", d, unit="m")
    check_positive("rest_length", ell0, unit="m")
    return spatial_segment_terms(q3, d, ell0, s, 0)[0]


def spatial_frames(q: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float) -> np.ndarray:
    """Base frame and the frame at the end of every segment.

    Parameters
    ----------
    q : (..., 3n) [m]
        ``(dx_1, dy_1, dL_1, ...)``.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0`` (a scalar is shared).

    Returns
    -------
    (..., n + 1, 4, 4)
        World poses ``G_0 = I, ..., G_n`` (local x tangent).
    """
    q3, d, ell0 = _geometry(q, chamber_distance, rest_length)
    return SpatialChain(q3, d, ell0, order=0).frames


def spatial_point(
    q: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float, segment: int, s: float,
) -> np.ndarray:
    """World pose of the backbone point at arc fraction ``s`` of segment ``segment``.

    Parameters
    ----------
    q : (..., 3n) [m]
        Configuration.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0``.
    segment : int
        0-based segment index.
    s : float
        Arc fraction in ``[0, 1]``.

    Returns
    -------
    (..., 4, 4)
        Pose; its last column holds the position [m].
    """
    q3, d, ell0 = _geometry(q, chamber_distance, rest_length)
    i, sf = _check_point(segment, s, q3.shape[-2])
    return SpatialChain(q3, d, ell0, order=0).point(i, sf)[0]


def spatial_point_jacobian(
    q: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float, segment: int, s: float,
    angular: bool = False,
) -> np.ndarray:
    """Jacobian of the position (and optionally the orientation) of a backbone point.

    Parameters
    ----------
    q : (..., 3n) [m]
        Configuration.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0``.
    segment : int
        0-based segment index.
    s : float
        Arc fraction in ``[0, 1]``.
    angular : bool
        Also return the angular part (world angular velocity per unit ``q'``).

    Returns
    -------
    (..., 3, 3n) [-] or (..., 6, 3n)
        ``d x / d q``; with ``angular`` the rows 3..5 are the angular Jacobian [rad/m].
    """
    q3, d, ell0 = _geometry(q, chamber_distance, rest_length)
    i, sf = _check_point(segment, s, q3.shape[-2])
    ch = SpatialChain(q3, d, ell0, order=1)
    jac = ch.point(i, sf)[1]
    if not angular:
        return jac
    return np.concatenate([jac, ch.angular_jacobian(i, sf)], axis=-2)


def spatial_point_hessian(
    q: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float, segment: int, s: float,
) -> np.ndarray:
    """Second derivatives of a backbone point's position.

    Parameters
    ----------
    q : (..., 3n) [m]
        Configuration.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0``.
    segment : int
        0-based segment index.
    s : float
        Arc fraction in ``[0, 1]``.

    Returns
    -------
    (..., 3, 3n, 3n) [1/m]
        ``d^2 x / d q_a d q_b``.
    """
    q3, d, ell0 = _geometry(q, chamber_distance, rest_length)
    i, sf = _check_point(segment, s, q3.shape[-2])
    return SpatialChain(q3, d, ell0, order=2).point(i, sf)[2]


def spatial_backbone_curve(
    q: np.ndarray, chamber_distance: np.ndarray | float, rest_length: np.ndarray | float, points_per_segment: int = 20,
) -> np.ndarray:
    """Densely sampled backbone, for plots.

    Parameters
    ----------
    q : (..., 3n) [m]
        Configuration.
    chamber_distance, rest_length : (n,) [m]
        ``d`` and ``L0``.
    points_per_segment : int
        Samples per segment, equally spaced in arc fraction (the segment's end included).

    Returns
    -------
    (..., n * points_per_segment + 1, 3) [m]
        The base point, then the points at ``s = k / P``, ``k = 1..P`` of every segment.
    """
    q3, d, ell0 = _geometry(q, chamber_distance, rest_length)
    if isinstance(points_per_segment, bool) or not isinstance(points_per_segment, (int, np.integer)) \
            or points_per_segment < 1:
        raise ParameterError(f"points_per_segment: expected an integer >= 1, got {points_per_segment!r}")
    ch = SpatialChain(q3, d, ell0, order=0)
    frac = np.arange(1, points_per_segment + 1) / points_per_segment
    pts = [np.zeros(ch.batch + (1, 3))]
    for i in range(ch.n):
        tl = spatial_segment_terms(q3[..., i, None, :], d[i], ell0[i], frac, 0)[0]  # (..., P, 4, 4)
        pts.append((ch.frames[..., i, None, :3, :] @ tl[..., :, 3:4])[..., 0])
    return np.concatenate(pts, axis=-2)

"""Compiled kernels of the spatial simulator: 3D PCC dynamics in 000's ``(dx, dy, dL)`` and Rodas4.

A second, scalar-loop implementation of :class:`sysid.model.spatial.SpatialPCC` (the tests check that
the two agree), on plain arrays packed by :func:`sysid.simulate.spatial.pack_spatial`; nothing here
validates its input.

Formulation
-----------
Segment terms (the module notes of :mod:`sysid.model.spatial_kinematics`): with ``v = s (dx, dy)/d``,
``u = |v|^2``, ``K = [w]x``, ``w = (0, -v_y, v_x)``, ``M = K^2``, the pose of arc fraction ``s`` is
``R = I + a K + b M``, ``p = s L (a, b v_x, b v_y)``, ``a = sin(theta)/theta``,
``b = (1 - cos theta)/theta^2`` as series in ``u`` below ``u < 4``.  World frames
``G_{j+1} = G_j T_j``, twists ``Xi_jk = G_j dT_jk G_{j+1}^-1``.  For a point ``x`` of segment ``i``:

* Jacobian column ``b`` of segment ``l``: ``Xi_b x`` (``l < i``) or ``R_i dp/dq_b`` (``l = i``);
* ``dJ_b/dt = (sum_{j<l} W_j) J_b + Xi_b (sum_{l<l'<=i} Y_l') + Xi2_b x`` with the segment twist
  rates ``W_j = sum_k Xi_jk q'_jk``, the segment velocity contributions ``Y_l = sum_m J_lm q'_lm`` and
  ``Xi2_b = G_l (sum_m d^2T_l/dq_b dq_lm q'_lm) G_{l+1}^-1`` (for ``l = i``: ``R_i sum_m d^2p q'_m``),
  the contraction of the exact Hessian of the point with ``q'``;
* ``B = sum_e mu_e J_e^T J_e``, ``C = sum_e mu_e J_e^T dJ_e/dt`` (so ``d(C q')/dq' = 2 C``),
  ``G = -sum_e mu_e J_e^T g``.

Integrator
----------
Rodas4 (Hairer & Wanner, *Solving ODEs II*, IV.7; the coefficients of ``rodas.f``, as in the planar
kernels) on ``y = (q, q', x1, x2)``, ``x`` the double-pole filter states ``x1' = (u - x1)/gamma``,
``x2' = (x1 - x2)/gamma`` (effort ``gain * x2``, i.e. ``gain/(gamma s + 1)^2``).  The Jacobian has
``dq''/dq`` from forward differences of the acceleration, ``dq''/dq' = -B^-1 (2 C + D)`` and
``dq''/dx2 = B^-1 A gain`` analytic, and the filter rows analytic; each stage's linear system is
reduced by block elimination to one ``3n x 3n`` LU per step.  A difference column perturbs one
segment's coordinate, so only that segment's local terms (its ``T, dT, d^2T`` and those of its mass
points) are recomputed; the other segments' are kept (``jac_local``; the full re-evaluation is kept
as the baseline).  The Jacobian may be kept over several accepted steps (``jac_every``); Rodas4 is
not a W-method, so this lowers its order and the step control then takes more, cheaper steps.
Commands and loads are zero-order held
between breaks where the integrator lands exactly; outputs come from Rodas4's order-3 continuous
extension.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sysid.simulate.kernels import lu_factor, lu_solve  # the planar kernels' LU serves both

_JIT = {"cache": True, "nogil": True}

OK, TOO_MANY_STEPS, STEP_UNDERFLOW, NOT_FINITE = 0, 1, 2, 3
ST_STEPS, ST_REJECTED, ST_RHS, ST_JAC, ST_LU = 0, 1, 2, 3, 4
GAMMA_ZERO = 1e-12  # [s] a filter time constant at or below this is a pass-through

_U_SERIES = 4.0


def _coefficients() -> np.ndarray:
    coef = np.zeros((18, 6))
    for k in range(18):
        for col, shift in ((0, 1), (3, 2)):
            for order in range(3):
                m = k + order
                coef[k, col + order] = (-1) ** m / math.factorial(2 * m + shift) * math.perm(m, order)
    return coef[::-1].copy()  # highest power first, for Horner


_COEF = _coefficients()
_KK = np.array([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
_EK = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])

# Rodas4 (Hairer & Wanner, rodas.f, METH = 1)
_GAM = 0.25
_A21 = 1.544
_A31, _A32 = 0.9466785280815826, 0.2557011698983284
_A41, _A42, _A43 = 3.314825187068521, 2.896124015972201, 0.9986419139977817
_A51, _A52, _A53, _A54 = 1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950
_C21 = -5.6688
_C31, _C32 = -2.430093356833875, -0.2063599157091915
_C41, _C42, _C43 = -0.1073529058151375, -9.594562251023355, -20.47028614809616
_C51, _C52, _C53, _C54 = 7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160
_C61, _C62, _C63, _C64, _C65 = (
    8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054)
_D21, _D22, _D23, _D24, _D25 = (
    10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662)
_D31, _D32, _D33, _D34, _D35 = (
    -0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872)
_SAFE, _FAC_SHRINK, _FAC_GROW = 0.9, 5.0, 1.0 / 6.0
_FD_REL = 1.4901161193847656e-08


@njit(**_JIT)
def bend(u, out) -> None:
    """``out[:6] = a, a', a'', b, b', b''`` of ``u = theta^2`` (series below 4, closed forms above)."""
    if u < _U_SERIES:
        for c in range(6):
            out[c] = 0.0
        for r in range(_COEF.shape[0]):
            for c in range(6):
                out[c] = out[c] * u + _COEF[r, c]
        return
    th = math.sqrt(u)
    sn, cs = math.sin(th), math.cos(th)
    t2 = u
    out[0] = sn / th
    out[1] = (th * cs - sn) / (2.0 * t2 * th)
    out[2] = (3.0 * sn - 3.0 * th * cs - t2 * sn) / (4.0 * t2 * t2 * th)
    out[3] = (1.0 - cs) / t2
    out[4] = (th * sn - 2.0 + 2.0 * cs) / (2.0 * t2 * t2)
    out[5] = (t2 * cs - 5.0 * th * sn - 8.0 * cs + 8.0) / (4.0 * t2 * t2 * t2)


@njit(**_JIT)
def seg_terms(dx, dy, dl, d, l0, s, order, tt, dt, d2t, bt) -> None:
    """Pose ``tt (4, 4)`` of arc fraction ``s`` and, by ``order``, ``dt (3, 4, 4)``, ``d2t (3, 3, 4, 4)``."""
    c = s / d
    vx, vy = c * dx, c * dy
    ell = s * (l0 + dl)
    u = vx * vx + vy * vy
    bend(u, bt)
    a, a1, a2, b, b1, b2 = bt[0], bt[1], bt[2], bt[3], bt[4], bt[5]
    v = (vx, vy)
    vt = (0.0, vx, vy)
    kmat = np.empty((3, 3))
    mmat = np.empty((3, 3))
    for r in range(3):
        for q in range(3):
            kmat[r, q] = vx * _KK[0, r, q] + vy * _KK[1, r, q]
            mmat[r, q] = -vt[r] * vt[q]
    mmat[0, 0] -= u
    tt[:, :] = 0.0
    for r in range(3):
        for q in range(3):
            tt[r, q] = a * kmat[r, q] + b * mmat[r, q]
        tt[r, r] += 1.0
    tt[0, 3] = ell * a
    tt[1, 3] = ell * b * vx
    tt[2, 3] = ell * b * vy
    tt[3, 3] = 1.0
    if order < 1:
        return
    dt[:, :, :] = 0.0
    dm = np.empty((2, 3, 3))
    dp = np.empty((2, 3))
    for k in range(2):
        vk = v[k]
        for r in range(3):
            for q in range(3):
                dm[k, r, q] = -(_EK[k, r] * vt[q] + vt[r] * _EK[k, q])
            dp[k, r] = 2.0 * b1 * vk * vt[r] + b * _EK[k, r]
        dm[k, 0, 0] -= 2.0 * vk
        dp[k, 0] += 2.0 * a1 * vk
        for r in range(3):
            for q in range(3):
                dt[k, r, q] = c * (2.0 * a1 * vk * kmat[r, q] + a * _KK[k, r, q] + 2.0 * b1 * vk * mmat[r, q]
                                   + b * dm[k, r, q])
            dt[k, r, 3] = ell * c * dp[k, r]
    dt[2, 0, 3] = s * a
    dt[2, 1, 3] = s * b * vx
    dt[2, 2, 3] = s * b * vy
    if order < 2:
        return
    d2t[:, :, :, :] = 0.0
    for k in range(2):
        for m in range(2):
            dl_km = 1.0 if k == m else 0.0
            fa = 4.0 * a2 * v[k] * v[m] + 2.0 * a1 * dl_km
            fb = 4.0 * b2 * v[k] * v[m] + 2.0 * b1 * dl_km
            for r in range(3):
                for q in range(3):
                    d2m = -(_EK[k, r] * _EK[m, q] + _EK[m, r] * _EK[k, q])
                    if k == m and r == 0 and q == 0:
                        d2m -= 2.0
                    val = (fa * kmat[r, q] + 2.0 * a1 * (v[k] * _KK[m, r, q] + v[m] * _KK[k, r, q])
                           + fb * mmat[r, q] + 2.0 * b1 * (v[k] * dm[m, r, q] + v[m] * dm[k, r, q]) + b * d2m)
                    d2t[k, m, r, q] = c * c * val
                e0 = 1.0 if r == 0 else 0.0
                d2p = fa * e0 + fb * vt[r] + 2.0 * b1 * (v[k] * _EK[m, r] + v[m] * _EK[k, r])
                d2t[k, m, r, 3] = ell * c * c * d2p
        for r in range(3):
            d2t[k, 2, r, 3] = s * c * dp[k, r]
            d2t[2, k, r, 3] = s * c * dp[k, r]


@njit(inline="always", **_JIT)
def mm4(a, b, out) -> None:
    for r in range(4):
        for q in range(4):
            acc = 0.0
            for k in range(4):
                acc += a[r, k] * b[k, q]
            out[r, q] = acc


@njit(**_JIT)
def chain(q, qd, geo, order, ws, seg_only) -> None:
    """Frames, inverses, twists ``Xi``, twist rates ``W`` and ``Xi2`` contracted with ``qd``.

    The local terms ``T_j, dT_j, d^2T_j`` (``ws[5:8]``) are recomputed for every segment when
    ``seg_only < 0``, else for segment ``seg_only`` alone (the others are kept from the last call).
    """
    g, gin, xi, ww, xi2, ts, dts, d2ts = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7]
    bt = ws[11]
    n = geo.shape[0]
    tmp = np.empty((4, 4))
    tmp2 = np.empty((4, 4))
    g[0, :, :] = 0.0
    for r in range(4):
        g[0, r, r] = 1.0
    for j in range(n):
        if seg_only < 0 or j == seg_only:
            seg_terms(q[3 * j], q[3 * j + 1], q[3 * j + 2], geo[j, 0], geo[j, 1], 1.0, order, ts[j], dts[j],
                      d2ts[j], bt)
        mm4(g[j], ts[j], g[j + 1])
        gi = gin[j]
        gi[:, :] = 0.0
        for r in range(3):
            for c in range(3):
                gi[r, c] = g[j + 1, c, r]
            acc = 0.0
            for c in range(3):
                acc -= g[j + 1, c, r] * g[j + 1, c, 3]
            gi[r, 3] = acc
        gi[3, 3] = 1.0
        if order >= 1:
            ww[j, :, :] = 0.0
            for k in range(3):
                mm4(g[j], dts[j, k], tmp)
                mm4(tmp, gi, xi[3 * j + k])
                for r in range(4):
                    for c in range(4):
                        ww[j, r, c] += xi[3 * j + k, r, c] * qd[3 * j + k]
            if order >= 2:
                for k in range(3):
                    for r in range(4):
                        for c in range(4):
                            acc = 0.0
                            for mm in range(3):
                                acc += d2ts[j, k, mm, r, c] * qd[3 * j + mm]
                            tmp2[r, c] = acc
                    mm4(g[j], tmp2, tmp)
                    mm4(tmp, gi, xi2[3 * j + k])


@njit(**_JIT)
def point_terms(i, s, q, qd, geo, order, ws, xb, jac, jd, slot, fresh) -> None:
    """Homogeneous position ``xb (4,)``, Jacobian ``jac (3, 3n)`` and (``order >= 2``) ``dJ/dt`` ``jd``.

    The point's local terms live in slot ``slot`` of ``ws[12:15]``; they are recomputed when ``fresh``.
    """
    g, xi, ww, xi2 = ws[0], ws[2], ws[3], ws[4]
    bt = ws[11]
    tl = ws[12][slot]
    dtl = ws[13][slot]
    d2tl = ws[14][slot]
    if fresh:
        seg_terms(q[3 * i], q[3 * i + 1], q[3 * i + 2], geo[i, 0], geo[i, 1], s, order, tl, dtl, d2tl, bt)
    gi = g[i]
    for r in range(4):
        acc = 0.0
        for k in range(4):
            acc += gi[r, k] * tl[k, 3]
        xb[r] = acc
    jac[:, :] = 0.0
    for b in range(3 * i):
        for r in range(3):
            acc = 0.0
            for k in range(4):
                acc += xi[b, r, k] * xb[k]
            jac[r, b] = acc
    for k in range(3):
        for r in range(3):
            acc = 0.0
            for c in range(3):
                acc += gi[r, c] * dtl[k, c, 3]
            jac[r, 3 * i + k] = acc
    if order < 2:
        return
    jd[:, :] = 0.0
    yseg, suffix, wacc = ws[15], ws[16], ws[17]
    yseg[:, :] = 0.0
    wacc[:, :] = 0.0
    suffix[i + 1, :] = 0.0
    for l in range(i + 1):
        for mm in range(3):
            for r in range(3):
                yseg[l, r] += jac[r, 3 * l + mm] * qd[3 * l + mm]
    for l in range(i, -1, -1):
        for r in range(3):
            suffix[l, r] = suffix[l + 1, r] + yseg[l, r]
    for l in range(i + 1):
        for k in range(3):
            b = 3 * l + k
            for r in range(3):
                acc = 0.0
                for c in range(3):
                    acc += wacc[r, c] * jac[c, b]
                if l < i:
                    for c in range(3):
                        acc += xi[b, r, c] * suffix[l + 1, c]
                    for c in range(4):
                        acc += xi2[b, r, c] * xb[c]
                else:
                    for c in range(3):
                        dd = 0.0
                        for mm in range(3):
                            dd += d2tl[k, mm, c, 3] * qd[3 * i + mm]
                        acc += gi[r, c] * dd
                jd[r, b] = acc
        for r in range(3):
            for c in range(3):
                wacc[r, c] += ww[l, r, c]


@njit(**_JIT)
def tendon_columns(ts, dts, rho, route, acol) -> None:
    """Tendon actuation columns ``acol (3n, m) = -d(length)/dq``: each routed segment's chord between
    its holes ``rho (m, 3)`` at the segment's ends, from the segment transforms ``ts (n, 4, 4)`` and
    their derivatives ``dts (n, 3, 4, 4)``; ``route (n, m)`` is nonzero where tendon ``j`` runs
    through segment ``i``."""
    n, m = route.shape[0], route.shape[1]
    for a in range(acol.shape[0]):
        for j in range(m):
            acol[a, j] = 0.0
    cvec = np.empty(3)
    for i in range(n):
        for j in range(m):
            if route[i, j] == 0.0:
                continue
            for r in range(3):
                val = ts[i, r, 3] - rho[j, r]
                for c in range(3):
                    val += ts[i, r, c] * rho[j, c]
                cvec[r] = val
            ln = math.sqrt(cvec[0] ** 2 + cvec[1] ** 2 + cvec[2] ** 2)
            for k in range(3):
                gk = 0.0
                for r in range(3):
                    dc = dts[i, k, r, 3]
                    for c in range(3):
                        dc += dts[i, k, r, c] * rho[j, c]
                    gk += cvec[r] * dc
                acol[3 * i + k, j] = -gk / ln


@njit(**_JIT)
def dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, want_c, seg_only, ws,
             bmat, force, cmat, acol) -> None:
    """``B (3n, 3n)``, the force ``A e + J^T f - C q' - D q' - G - K q`` and optionally ``C``, ``A``.

    ``eff (m,)`` are the efforts (tension clipped at 0 for tendons), ``fload (n_load, 3)`` the load
    forces at the points ``lpts``; ``acol (3n, m)`` receives the actuation matrix.  With
    ``seg_only >= 0`` only that segment's local terms are recomputed (``q`` differs from the last
    call in that segment alone; see :func:`chain`).
    """
    nq = q.shape[0]
    m = eff.shape[0]
    order = 2
    chain(q, qd, geo, order, ws, seg_only)
    je, jde = ws[8], ws[9]
    je[:, :, :] = 0.0
    jde[:, :, :] = 0.0
    xb = np.empty(4)
    jac = np.empty((3, nq))
    jd = np.empty((3, nq))
    n_el = mu.shape[0]
    for p in range(pts.shape[0]):
        pseg = int(pts[p, 0])
        point_terms(pseg, pts[p, 1], q, qd, geo, 2, ws, xb, jac, jd, p, seg_only < 0 or pseg == seg_only)
        for e in range(n_el):
            w = wmat[e, p]
            if w != 0.0:
                for r in range(3):
                    for b in range(nq):
                        je[e, r, b] += w * jac[r, b]
                        jde[e, r, b] += w * jd[r, b]
    for a in range(nq):
        force[a] = -kd[a, 0] * q[a] - kd[a, 1] * qd[a]
        for b in range(nq):
            bmat[a, b] = 0.0
            if want_c:
                cmat[a, b] = 0.0
    acc = np.empty(3)
    for e in range(n_el):
        for r in range(3):
            acc[r] = 0.0
            for b in range(nq):
                acc[r] += jde[e, r, b] * qd[b]
        for a in range(nq):
            fa = 0.0
            for r in range(3):
                fa += je[e, r, a] * (glob[r] - acc[r])
            force[a] += mu[e] * fa
            for b in range(a, nq):
                sb = 0.0
                for r in range(3):
                    sb += je[e, r, a] * je[e, r, b]
                bmat[a, b] += mu[e] * sb
            if want_c:
                for b in range(nq):
                    sc = 0.0
                    for r in range(3):
                        sc += je[e, r, a] * jde[e, r, b]
                    cmat[a, b] += mu[e] * sc
    for a in range(nq):
        for b in range(a):
            bmat[a, b] = bmat[b, a]
    # actuation
    if glob[3] == 0.0:
        for a in range(nq):
            for j in range(m):
                acol[a, j] = amat[a, j]
    else:
        ts, dts = ws[5], ws[6]
        tendon_columns(ts, dts, rho, route, acol)
    for a in range(nq):
        for j in range(m):
            force[a] += acol[a, j] * eff[j]
    # known loads
    for ld in range(lpts.shape[0]):
        if fload[ld, 0] == 0.0 and fload[ld, 1] == 0.0 and fload[ld, 2] == 0.0:
            continue
        point_terms(int(lpts[ld, 0]), lpts[ld, 1], q, qd, geo, 1, ws, xb, jac, jd, pts.shape[0], True)
        for a in range(nq):
            for r in range(3):
                force[a] += jac[r, a] * fload[ld, r]


@njit(**_JIT)
def cholesky(a) -> bool:
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        if not s > 0.0:
            return False
        a[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = a[i, j]
            for k in range(j):
                t -= a[i, k] * a[j, k]
            a[i, j] = t / a[j, j]
    return True


@njit(**_JIT)
def chol_solve(lf, b) -> None:
    """Solve ``L L^T x = b`` in place (lower factor ``lf``)."""
    n = lf.shape[0]
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= lf[i, k] * b[k]
        b[i] = t / lf[i, i]
    for i in range(n - 1, -1, -1):
        t = b[i]
        for k in range(i + 1, n):
            t -= lf[k, i] * b[k]
        b[i] = t / lf[i, i]


@njit(**_JIT)
def efforts(y, ucur, act, kind, out) -> None:
    """``gain * x2`` (or ``gain * u`` for pass-through actuators), clipped at 0 for tendons."""
    m = act.shape[0]
    o2 = y.shape[0] - m
    for j in range(m):
        x = ucur[j] if act[j, 1] <= GAMMA_ZERO else y[o2 + j]
        e = act[j, 0] * x
        out[j] = max(e, 0.0) if kind != 0.0 else e


@njit(**_JIT)
def rhs(y, ucur, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force, cm, acol,
        eff, dy) -> bool:
    """``dy = (q', q'', x1', x2')``; False when ``B`` is not positive definite or a value is not finite."""
    nq = kd.shape[0]
    m = act.shape[0]
    q = y[:nq]
    qd = y[nq:2 * nq]
    efforts(y, ucur, act, glob[3], eff)
    dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, False, -1, ws, bm, force,
             cm, acol)
    if not cholesky(bm):
        return False
    chol_solve(bm, force)
    ok = True
    for a in range(nq):
        dy[a] = qd[a]
        dy[nq + a] = force[a]
        ok &= math.isfinite(force[a])
    o1 = 2 * nq
    for j in range(m):
        gam = act[j, 1]
        if gam <= GAMMA_ZERO:
            dy[o1 + j] = 0.0
            dy[o1 + m + j] = 0.0
        else:
            dy[o1 + j] = (ucur[j] - y[o1 + j]) / gam
            dy[o1 + m + j] = (y[o1 + j] - y[o1 + m + j]) / gam
    return ok


@njit(**_JIT)
def refresh_segment(q, geo, pts, seg, ws) -> None:
    """Recompute segment ``seg``'s local terms (its frame and its mass points) at ``q``."""
    bt = ws[11]
    q0, q1, q2 = q[3 * seg], q[3 * seg + 1], q[3 * seg + 2]
    seg_terms(q0, q1, q2, geo[seg, 0], geo[seg, 1], 1.0, 2, ws[5][seg], ws[6][seg], ws[7][seg], bt)
    for p in range(pts.shape[0]):
        if int(pts[p, 0]) == seg:
            seg_terms(q0, q1, q2, geo[seg, 0], geo[seg, 1], pts[p, 1], 2, ws[12][p], ws[13][p], ws[14][p], bt)


@njit(**_JIT)
def workspace(n, n_el, n_pts):
    """Scratch arrays of the model kernels (index layout used by :func:`chain` and :func:`point_terms`)."""
    nq = 3 * n
    return (np.zeros((n + 1, 4, 4)), np.zeros((n, 4, 4)), np.zeros((nq, 4, 4)), np.zeros((n, 4, 4)),
            np.zeros((nq, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 3, 4, 4)), np.zeros((n, 3, 3, 4, 4)),
            np.zeros((n_el, 3, nq)), np.zeros((n_el, 3, nq)), np.zeros((1, 3, nq)), np.zeros(16),
            np.zeros((n_pts + 1, 4, 4)), np.zeros((n_pts + 1, 3, 4, 4)), np.zeros((n_pts + 1, 3, 3, 4, 4)),
            np.zeros((n, 3)), np.zeros((n + 1, 3)), np.zeros((3, 3)))


@njit(**_JIT)
def jacobian(y, ucur, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force, cm, acol,
             eff, f0, aq, av, ax, local) -> None:
    """Mechanical Jacobian blocks ``aq = dq''/dq`` (differences), ``av = dq''/dq'``, ``ax = dq''/dx2``.

    With ``local`` each difference column recomputes only the perturbed segment's local terms (the
    frames, twists and point Jacobians are still rebuilt); otherwise every column is a full model
    evaluation.  Both give the same differences up to round-off.
    """
    nq = kd.shape[0]
    m = act.shape[0]
    q = y[:nq].copy()
    qd = y[nq:2 * nq]
    efforts(y, ucur, act, glob[3], eff)
    dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, True, -1, ws, bm, force, cm,
             acol)
    cholesky(bm)
    base = force.copy()
    chol_solve(bm, base)
    col = np.empty(nq)
    for b in range(nq):  # dq''/dq' = -B^-1 (2 C + D)
        for a in range(nq):
            col[a] = -2.0 * cm[a, b]
        col[b] -= kd[b, 1]
        chol_solve(bm, col)
        for a in range(nq):
            av[a, b] = col[a]
    o2 = y.shape[0] - m
    for j in range(m):  # dq''/dx2 = B^-1 A gain (a slack tendon or a pass-through: 0)
        live = act[j, 1] > GAMMA_ZERO and (glob[3] == 0.0 or act[j, 0] * y[o2 + j] > 0.0)
        for a in range(nq):
            col[a] = acol[a, j] * act[j, 0] if live else 0.0
        chol_solve(bm, col)
        for a in range(nq):
            ax[a, j] = col[a]
    bm2 = np.empty((nq, nq))
    qp = q.copy()
    for b in range(nq):
        seg = b // 3
        scale = geo[seg, 0] if b % 3 < 2 else geo[seg, 1]
        h = _FD_REL * max(abs(q[b]), scale)
        qp[b] = q[b] + h
        h = qp[b] - q[b]
        dynamics(qp, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, False,
                 seg if local else -1, ws, bm2, f0, cm, acol)
        qp[b] = q[b]
        cholesky(bm2)
        chol_solve(bm2, f0)
        for a in range(nq):
            aq[a, b] = (f0[a] - base[a]) / h
        if local and b % 3 == 2:  # restore the segment's local terms at the unperturbed q
            refresh_segment(q, geo, pts, seg, ws)


@njit(**_JIT)
def stage_solve(c, sm, piv, aq, ax, act, r, out) -> None:
    """Solve ``(c I - J) out = r`` by block elimination (filters first, then one ``3n`` LU solve)."""
    nq = aq.shape[0]
    m = act.shape[0]
    o1 = 2 * nq
    o2 = o1 + m
    for j in range(m):
        gam = act[j, 1]
        if gam <= GAMMA_ZERO:
            out[o1 + j] = r[o1 + j] / c
            out[o2 + j] = r[o2 + j] / c
        else:
            cg = c + 1.0 / gam
            k1 = r[o1 + j] / cg
            out[o1 + j] = k1
            out[o2 + j] = (r[o2 + j] + k1 / gam) / cg
    rhs_v = np.empty(nq)
    for a in range(nq):
        t = r[nq + a]
        for j in range(m):
            t += ax[a, j] * out[o2 + j]
        for b in range(nq):
            t += aq[a, b] * r[b] / c
        rhs_v[a] = t
    lu_solve(sm, piv, rhs_v)
    for a in range(nq):
        out[nq + a] = rhs_v[a]
        out[a] = (r[a] + rhs_v[a]) / c


@njit(**_JIT)
def solve(geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, brk, ucmd, floads, y0, t_out, rtol, atol,
          h_restart, max_steps, jac_every, jac_local, y_out, stats) -> int:
    """Rodas4 from ``brk[0]`` to ``brk[-1]``; fills ``y_out (N, ny)`` at ``t_out`` (see the module notes).

    The Jacobian is refreshed at every break, after ``jac_every`` accepted steps and before retrying a
    rejected step with a Jacobian older than the step's start (``jac_every = 1``: fresh every step);
    ``jac_local`` selects the segment-local differences of :func:`jacobian`.
    """
    n = geo.shape[0]
    nq = 3 * n
    m = act.shape[0]
    ny = 2 * nq + 2 * m
    ws = workspace(n, mu.shape[0], pts.shape[0])
    bm = np.zeros((nq, nq))
    cm = np.zeros((nq, nq))
    force = np.zeros(nq)
    acol = np.zeros((nq, m))
    eff = np.zeros(m)
    fz = np.empty(ny)
    f0 = np.empty(ny)
    fq = np.empty(nq)
    ytmp = np.empty(ny)
    ynew = np.empty(ny)
    rr = np.empty(ny)
    cd2 = np.empty(ny)
    cd3 = np.empty(ny)
    uk = np.empty((6, ny))
    aq = np.zeros((nq, nq))
    av = np.zeros((nq, nq))
    ax = np.zeros((nq, m))
    sm = np.empty((nq, nq))
    piv = np.zeros(nq, dtype=np.int64)
    y = y0.copy()
    o1 = 2 * nq
    o2 = o1 + m
    n_out = t_out.shape[0]
    io = 0
    hnext = h_restart
    n_try = 0
    n_br = brk.shape[0] - 1
    for bidx in range(n_br):
        ta = brk[bidx]
        tb = brk[bidx + 1]
        ucur = ucmd[bidx]
        fl = floads[bidx]
        for j in range(m):
            if act[j, 1] <= GAMMA_ZERO:
                y[o1 + j] = ucur[j]
                y[o2 + j] = ucur[j]
        last = bidx == n_br - 1
        if not tb > ta:
            continue
        t = ta
        if not rhs(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force, cm,
                   acol, eff, f0):
            return NOT_FINITE
        stats[ST_RHS] += 1
        h = min(hnext, h_restart)
        first = True
        reject = False
        errold = 1.0
        hold = h
        need_jac = True
        jac_age = 0
        while True:
            n_try += 1
            if n_try > max_steps:
                return TOO_MANY_STEPS
            landing = False
            if t + h >= tb or tb - (t + h) <= 1e-12 * max(abs(tb), 1.0):
                h = tb - t
                landing = True
            if h <= 1e-14 * max(abs(t), 1.0):
                if landing:
                    break
                return STEP_UNDERFLOW
            if need_jac:
                jacobian(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force,
                         cm, acol, eff, fq, aq, av, ax, jac_local)
                stats[ST_JAC] += 1
                stats[ST_RHS] += nq + 1
                need_jac = False
                jac_age = 0
            c = 1.0 / (_GAM * h)
            for a in range(nq):
                for b in range(nq):
                    sm[a, b] = -av[a, b] - aq[a, b] / c
                sm[a, a] += c
            stats[ST_LU] += 1
            good = lu_factor(sm, piv)
            ih = 1.0 / h
            if good:
                stage_solve(c, sm, piv, aq, ax, act, f0, uk[0])
                for i in range(ny):
                    ytmp[i] = y[i] + _A21 * uk[0, i]
                good = rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force,
                           cm, acol, eff, fz)
                for i in range(ny):
                    rr[i] = fz[i] + _C21 * ih * uk[0, i]
                stage_solve(c, sm, piv, aq, ax, act, rr, uk[1])
                for i in range(ny):
                    ytmp[i] = y[i] + _A31 * uk[0, i] + _A32 * uk[1, i]
                good &= rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm,
                            force, cm, acol, eff, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C31 * uk[0, i] + _C32 * uk[1, i])
                stage_solve(c, sm, piv, aq, ax, act, rr, uk[2])
                for i in range(ny):
                    ytmp[i] = y[i] + _A41 * uk[0, i] + _A42 * uk[1, i] + _A43 * uk[2, i]
                good &= rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm,
                            force, cm, acol, eff, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C41 * uk[0, i] + _C42 * uk[1, i] + _C43 * uk[2, i])
                stage_solve(c, sm, piv, aq, ax, act, rr, uk[3])
                for i in range(ny):
                    ytmp[i] = y[i] + _A51 * uk[0, i] + _A52 * uk[1, i] + _A53 * uk[2, i] + _A54 * uk[3, i]
                good &= rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm,
                            force, cm, acol, eff, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C51 * uk[0, i] + _C52 * uk[1, i] + _C53 * uk[2, i] + _C54 * uk[3, i])
                stage_solve(c, sm, piv, aq, ax, act, rr, uk[4])
                for i in range(ny):
                    ytmp[i] += uk[4, i]
                good &= rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm,
                            force, cm, acol, eff, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C61 * uk[0, i] + _C62 * uk[1, i] + _C63 * uk[2, i]
                                          + _C64 * uk[3, i] + _C65 * uk[4, i])
                stage_solve(c, sm, piv, aq, ax, act, rr, uk[5])
                stats[ST_RHS] += 5
            err = 1e300
            if good:
                err = 0.0
                for i in range(ny):
                    ynew[i] = ytmp[i] + uk[5, i]
                    e = uk[5, i] / (atol[i] + rtol * max(abs(y[i]), abs(ynew[i])))
                    err += e * e
                err = math.sqrt(err / ny)
                if not err < 1e300:
                    err = 1e300
            fac = max(_FAC_GROW, min(_FAC_SHRINK, err ** 0.25 / _SAFE))
            hnew = h / fac
            if err <= 1.0:
                tnew = tb if landing else t + h
                dense_ready = False
                while io < n_out and (t_out[io] < tnew or (landing and last and t_out[io] <= tnew)):
                    if not dense_ready:
                        for i in range(ny):
                            cd2[i] = (_D21 * uk[0, i] + _D22 * uk[1, i] + _D23 * uk[2, i] + _D24 * uk[3, i]
                                      + _D25 * uk[4, i])
                            cd3[i] = (_D31 * uk[0, i] + _D32 * uk[1, i] + _D33 * uk[2, i] + _D34 * uk[3, i]
                                      + _D35 * uk[4, i])
                        dense_ready = True
                    sv = (t_out[io] - t) * ih
                    s1 = 1.0 - sv
                    for i in range(ny):
                        y_out[io, i] = y[i] + sv * ((ynew[i] - y[i]) + s1 * (cd2[i] + sv * cd3[i]))
                    io += 1
                if not first:
                    facpred = (hold / h) * (err * err / errold) ** 0.25 / _SAFE
                    fac = max(fac, max(_FAC_GROW, min(_FAC_SHRINK, facpred)))
                    hnew = h / fac
                first = False
                hold = h
                errold = max(0.01, err)
                if reject:
                    hnew = min(hnew, h)
                reject = False
                stats[ST_STEPS] += 1
                for i in range(ny):
                    y[i] = ynew[i]
                t = tnew
                hnext = hnew
                if landing:
                    break
                if not rhs(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, ws, bm, force,
                           cm, acol, eff, f0):
                    return NOT_FINITE
                stats[ST_RHS] += 1
                jac_age += 1
                need_jac = jac_age >= jac_every
                h = hnew
            else:
                stats[ST_REJECTED] += 1
                reject = True
                need_jac = jac_age > 0
                h = hnew
    while io < n_out:
        for i in range(ny):
            y_out[io, i] = y[i]
        io += 1
    return OK


@njit(**_JIT)
def accelerations(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, out) -> bool:
    """``q''`` for efforts ``eff`` (already clipped) and loads ``fload`` (``(n_load, 3)``)."""
    n = geo.shape[0]
    nq = 3 * n
    m = eff.shape[0]
    ws = workspace(n, mu.shape[0], pts.shape[0])
    bm = np.zeros((nq, nq))
    cm = np.zeros((nq, nq))
    acol = np.zeros((nq, m))
    dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, False, -1, ws, bm, out, cm,
             acol)
    if not cholesky(bm):
        return False
    chol_solve(bm, out)
    return True

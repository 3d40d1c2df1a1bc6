"""Compiled Rosenbrock-W integrator of the spatial simulator and the lean model evaluation it steps.

A third implementation of the accelerations of :class:`sysid.model.spatial.SpatialPCC` (the
tests check it against the numpy model and against :mod:`sysid.simulate.spatial_kernels`), on the
arrays packed by :func:`sysid.simulate.spatial.pack_spatial`; nothing here validates its input.

Model evaluation
----------------
The right-hand side needs ``B``, the point Jacobians and the convective accelerations
``a = dJ/dt q'`` only, never ``C`` itself.  World frames and their rates at ``q'' = 0`` are
propagated down the chain, ``G_{j+1} = G_j T_j``, ``G'_{j+1} = G'_j T_j + G_j T'_j``,
``G''_{j+1} = G''_j T_j + 2 G'_j T'_j + G_j T''_j`` with ``T'_j = sum_k dT_jk q'_jk`` and
``T''_j = sum_km d^2T_jkm q'_jk q'_jm``; a point ``x = G_i p`` of segment ``i`` then has
``a = G''_i p + 2 G'_i p' + G_i p''`` and Jacobian columns ``R_l (dT_lk z_l+1)`` for ``l < i``
(``z_l+1`` the point in frame ``l + 1``, carried up by ``z_l = T_l z_l+1``) and ``R_i dp/dq_ik``.
Points at a segment's end (``s = 1``, the chord-midpoint masses) reuse the segment's own terms.
Each segment's ``T, dT`` and the contractions ``T', T''`` are computed once per evaluation, the
latter in closed form (:func:`seg_rates`), so no Hessian of ``T`` is formed.

Integrator
----------
A four-stage Rosenbrock-W method on ``y = (q, q', x1, x2)`` (the layout of
:mod:`sysid.simulate.spatial_kernels`): ROS34PW2 (order 3, stiffly accurate and L-stable, embedded
order 2) or ROS34PW3 (order 4 with the exact Jacobian, 3 with any other; A-stable), both of
Rang & Angermann (BIT 45, 2005).  A W-method keeps its order with any matrix in place of the
Jacobian, so the Jacobian is refreshed only every ``jac_every`` accepted steps (optionally also
after a rejection, ``ctrl[3]``), while the ``3n x 3n`` LU follows every change of ``h``.
The Jacobian has ``dq''/dq`` from forward differences of the lean evaluation and
``dq''/dq' = -B^-1 (2 C + D)`` and ``dq''/dx2`` from :func:`sysid.simulate.spatial_kernels.dynamics`;
the stage systems use the block elimination of :func:`sysid.simulate.spatial_kernels.stage_solve`.
Step control is the predictive (Gustafsson) controller of Rodas4 with the exponent of order 3;
a step that would leave less than half a step before a break is split in two equal steps.
Outputs come from the cubic Hermite interpolant of ``y`` and ``f(y)`` at the step ends (order 3,
as the method); ``f`` at the end of the last step before a break is evaluated with that interval's
command when an output falls in that step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sysid.errors import ParameterError
from sysid.simulate.kernels import lu_factor
from sysid.simulate.spatial_kernels import (
    GAMMA_ZERO,
    NOT_FINITE,
    OK,
    ST_JAC,
    ST_LU,
    ST_REJECTED,
    ST_RHS,
    ST_STEPS,
    STEP_UNDERFLOW,
    TOO_MANY_STEPS,
    bend,
    chol_solve,
    cholesky,
    dynamics,
    efforts,
    stage_solve,
    tendon_columns,
    workspace,
)

__all__ = ["TABLEAUX", "fast_accelerations", "fast_chain", "fast_dynamics", "fast_jacobian", "fast_point",
           "fast_rhs", "fast_workspace", "seg_rates", "solve_w", "transformed_tableau"]

_JIT = {"cache": True, "nogil": True}
_FD_REL = 1.4901161193847656e-08  # sqrt(eps): forward-difference step relative to the coordinate scale

# Rang & Angermann (2005): alpha (strictly lower), Gamma (lower, constant diagonal), b, embedded b-hat
_ROS34PW2 = {
    "alpha": [[0.0, 0.0, 0.0, 0.0],
              [8.7173304301691801e-01, 0.0, 0.0, 0.0],
              [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
              [0.0, 0.0, 1.0, 0.0]],
    "gamma": [[4.3586652150845900e-01, 0.0, 0.0, 0.0],
              [-8.7173304301691801e-01, 4.3586652150845900e-01, 0.0, 0.0],
              [-9.0338057013044082e-01, 5.4180672388095326e-02, 4.3586652150845900e-01, 0.0],
              [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, 4.3586652150845900e-01]],
    "b": [2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00, 4.3586652150845900e-01],
    "bhat": [3.7810903145819369e-01, -9.6042292212423178e-02, 5.0e-01, 2.1793326075422950e-01],
}
_ROS34PW3 = {
    "alpha": [[0.0, 0.0, 0.0, 0.0],
              [2.5155456020628817e+00, 0.0, 0.0, 0.0],
              [5.0777280103144085e-01, 7.5e-01, 0.0, 0.0],
              [1.3959081404277204e-01, -3.3111001065419338e-01, 8.2040559712714178e-01, 0.0]],
    "gamma": [[1.0685790213016289e+00, 0.0, 0.0, 0.0],
              [-2.5155456020628817e+00, 1.0685790213016289e+00, 0.0, 0.0],
              [-8.7991339217106512e-01, -9.6014187766190695e-01, 1.0685790213016289e+00, 0.0],
              [-4.1731389379448741e-01, 4.1091047035857703e-01, -1.3558873204765276e+00, 1.0685790213016289e+00]],
    "b": [2.2047681286931747e-01, 2.7828278331185935e-03, 7.1844787635140066e-03, 7.6955588053404989e-01],
    "bhat": [3.1300297285209688e-01, -2.8946895245112692e-01, 9.7646597959903003e-01, 0.0],
}
TABLEAUX = {"ros34pw2": _ROS34PW2, "ros34pw3": _ROS34PW3}
"""The Rosenbrock-W tableaux by name: ``alpha``, ``gamma`` (with its diagonal), ``b``, ``bhat``."""


def transformed_tableau(name: str) -> np.ndarray:
    """Coefficients of the transformed stages (Hairer & Wanner IV.7) packed for :func:`solve_w`.

    With ``u_i = sum_j Gamma_ij k_j`` a stage solves ``(I / (h gamma) - J) u_i = f(y + sum_j a_ij u_j)
    + sum_j c_ij u_j / h`` with ``a = alpha Gamma^-1``, ``c = diag(1/gamma) - Gamma^-1`` and the step
    is ``y + sum_i m_i u_i`` (``m = b^T Gamma^-1``; ``e = (b - bhat)^T Gamma^-1`` the error estimate).

    Returns
    -------
    (s + 3, s) array
        Rows ``0..s-1`` hold ``a[i, j]`` below the diagonal, ``c[i, j]`` at ``[j, i]`` above it and
        ``gamma`` on the diagonal; row ``s`` is ``m``, row ``s + 1`` is ``e`` and row ``s + 2`` the
        row sums of ``alpha`` (the stage times, for checks; the stages here are autonomous).
    """
    if name not in TABLEAUX:
        raise ParameterError(f"method: expected one of {', '.join(TABLEAUX)}, got {name!r}")
    tab = TABLEAUX[name]
    alpha = np.array(tab["alpha"])
    gam = np.array(tab["gamma"])
    s = alpha.shape[0]
    ginv = np.linalg.solve(gam, np.eye(s))
    a = alpha @ ginv
    c = np.diag(1.0 / np.diag(gam)) - ginv
    out = np.zeros((s + 3, s))
    for i in range(s):
        out[i, i] = gam[i, i]
        for j in range(i):
            out[i, j] = a[i, j]
            out[j, i] = c[i, j]
    out[s] = np.array(tab["b"]) @ ginv
    out[s + 1] = (np.array(tab["b"]) - np.array(tab["bhat"])) @ ginv
    out[s + 2] = alpha.sum(axis=1)
    return out


@njit(**_JIT)
def fast_workspace(n, n_el, n_pts):
    """Scratch arrays of :func:`fast_dynamics` (index layout documented there)."""
    nq = 3 * n
    return (np.zeros((n, 4, 4)), np.zeros((n, 3, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 4, 4)),
            np.zeros((n + 1, 4, 4)), np.zeros((n + 1, 4, 4)), np.zeros((n + 1, 4, 4)),
            np.zeros((n_pts + 1, 4, 4)), np.zeros((n_pts + 1, 3, 4, 4)), np.zeros((n_pts + 1, 4, 4)),
            np.zeros((n_pts + 1, 4, 4)), np.zeros((n_el, 3, nq)), np.zeros((n_el, 3)), np.zeros((3, nq)),
            np.zeros(3), np.zeros(16))


@njit(inline="always", **_JIT)
def seg_rates(dx, dy, dl, d, l0, s, w0, w1, w2, tt, dt, td, tdd, bt) -> None:
    """Pose ``tt``, ``dt = dT/dq`` (as :func:`seg_terms`) and the rates ``td = T'``, ``tdd = T''`` at ``q'' = 0``.

    ``(w0, w1, w2)`` are the segment's ``q'``; ``T''`` is the Hessian of ``T`` contracted twice with
    them, in closed form (the terms of :func:`seg_terms` summed over both indices).  ``bt (16,)``
    is scratch for :func:`bend`.
    """
    c = s / d
    vx, vy = c * dx, c * dy
    ell = s * (l0 + dl)
    u = vx * vx + vy * vy
    bend(u, bt)
    a, a1, a2, b, b1, b2 = bt[0], bt[1], bt[2], bt[3], bt[4], bt[5]
    # T = I + a K + b M with K = [w]x, w = (0, -vy, vx), M = K^2; p = ell (a, b vx, b vy)
    tt[0, 0] = 1.0 - b * u
    tt[0, 1] = -a * vx
    tt[0, 2] = -a * vy
    tt[1, 0] = a * vx
    tt[2, 0] = a * vy
    tt[1, 1] = 1.0 - b * vx * vx
    tt[1, 2] = -b * vx * vy
    tt[2, 1] = tt[1, 2]
    tt[2, 2] = 1.0 - b * vy * vy
    tt[0, 3] = ell * a
    tt[1, 3] = ell * b * vx
    tt[2, 3] = ell * b * vy
    tt[3, 0] = 0.0
    tt[3, 1] = 0.0
    tt[3, 2] = 0.0
    tt[3, 3] = 1.0
    # dT/dq_k = c (2 a1 v_k K + a dK_k + 2 b1 v_k M + b dM_k), translation ell c dp_k (k = 0, 1)
    for k in range(2):
        vk = vx if k == 0 else vy
        ek1 = 1.0 if k == 0 else 0.0
        ek2 = 1.0 - ek1
        fk, fm = 2.0 * a1 * vk, 2.0 * b1 * vk
        dtk = dt[k]
        dtk[0, 0] = c * (fm * -u + b * -2.0 * vk)
        dtk[0, 1] = c * (fk * -vx - a * ek1)
        dtk[0, 2] = c * (fk * -vy - a * ek2)
        dtk[1, 0] = c * (fk * vx + a * ek1)
        dtk[2, 0] = c * (fk * vy + a * ek2)
        dtk[1, 1] = c * (fm * -vx * vx + b * -2.0 * ek1 * vx)
        dtk[1, 2] = c * (fm * -vx * vy + b * -(ek1 * vy + vx * ek2))
        dtk[2, 1] = dtk[1, 2]
        dtk[2, 2] = c * (fm * -vy * vy + b * -2.0 * ek2 * vy)
        dtk[0, 3] = ell * c * fk
        dtk[1, 3] = ell * c * (fm * vx + b * ek1)
        dtk[2, 3] = ell * c * (fm * vy + b * ek2)
        for q in range(4):
            dtk[3, q] = 0.0
    dt[2, :, :] = 0.0
    dt[2, 0, 3] = s * a
    dt[2, 1, 3] = s * b * vx
    dt[2, 2, 3] = s * b * vy
    sig = vx * w0 + vy * w1  # v . omega
    nu = w0 * w0 + w1 * w1
    # rotation blocks: K, M at v; K_w, dM_w (M's derivative along omega); D2 = sum omega omega d2M
    k01, k02, k10, k20 = -vx, -vy, vx, vy
    m00, m11, m12, m22 = -u, -vx * vx, -vx * vy, -vy * vy
    kw01, kw02, kw10, kw20 = -w0, -w1, w0, w1
    dm00, dm11, dm12, dm22 = -2.0 * sig, -2.0 * w0 * vx, -(w0 * vy + vx * w1), -2.0 * w1 * vy
    e00, e11, e12, e22 = -2.0 * nu, -2.0 * w0 * w0, -2.0 * w0 * w1, -2.0 * w1 * w1
    # T' rotation: c (2 a1 sig K + a K_w + 2 b1 sig M + b dM_w)
    fk, fm = 2.0 * a1 * sig, 2.0 * b1 * sig
    td[:, :] = 0.0
    td[0, 0] = c * (fm * m00 + b * dm00)
    td[0, 1] = c * (fk * k01 + a * kw01)
    td[0, 2] = c * (fk * k02 + a * kw02)
    td[1, 0] = c * (fk * k10 + a * kw10)
    td[2, 0] = c * (fk * k20 + a * kw20)
    td[1, 1] = c * (fm * m11 + b * dm11)
    td[1, 2] = c * (fm * m12 + b * dm12)
    td[2, 1] = td[1, 2]
    td[2, 2] = c * (fm * m22 + b * dm22)
    # T' translation: ell c (2 b1 sig vt + b wt + 2 a1 sig e0) + w2 s (a, b vx, b vy)
    dp0 = 2.0 * a1 * sig
    dp1 = 2.0 * b1 * sig * vx + b * w0
    dp2 = 2.0 * b1 * sig * vy + b * w1
    td[0, 3] = ell * c * dp0 + w2 * s * a
    td[1, 3] = ell * c * dp1 + w2 * s * b * vx
    td[2, 3] = ell * c * dp2 + w2 * s * b * vy
    # T'' rotation: c^2 (FA K + 4 a1 sig K_w + FB M + 4 b1 sig dM_w + b D2)
    fa = 4.0 * a2 * sig * sig + 2.0 * a1 * nu
    fb = 4.0 * b2 * sig * sig + 2.0 * b1 * nu
    ga, gb = 4.0 * a1 * sig, 4.0 * b1 * sig
    c2 = c * c
    tdd[:, :] = 0.0
    tdd[0, 0] = c2 * (fb * m00 + gb * dm00 + b * e00)
    tdd[0, 1] = c2 * (fa * k01 + ga * kw01)
    tdd[0, 2] = c2 * (fa * k02 + ga * kw02)
    tdd[1, 0] = c2 * (fa * k10 + ga * kw10)
    tdd[2, 0] = c2 * (fa * k20 + ga * kw20)
    tdd[1, 1] = c2 * (fb * m11 + gb * dm11 + b * e11)
    tdd[1, 2] = c2 * (fb * m12 + gb * dm12 + b * e12)
    tdd[2, 1] = tdd[1, 2]
    tdd[2, 2] = c2 * (fb * m22 + gb * dm22 + b * e22)
    # T'' translation: ell c^2 (FA e0 + FB vt + 4 b1 sig wt) + 2 s c w2 (dp along omega)
    cw = 2.0 * s * c * w2
    tdd[0, 3] = ell * c2 * fa + cw * dp0
    tdd[1, 3] = ell * c2 * (fb * vx + gb * w0) + cw * dp1
    tdd[2, 3] = ell * c2 * (fb * vy + gb * w1) + cw * dp2


@njit(inline="always", **_JIT)
def fast_chain(q, qd, geo, fw) -> None:
    """Segment terms ``T, dT, T', T''`` (``fw[0:4]``) and world frames with their rates (``fw[4:7]``)."""
    ts, dts, tds, tdds, g, gd, gdd = fw[0], fw[1], fw[2], fw[3], fw[4], fw[5], fw[6]
    bt = fw[15]
    n = geo.shape[0]
    g[0, :, :] = 0.0
    gd[0, :, :] = 0.0
    gdd[0, :, :] = 0.0
    for r in range(4):
        g[0, r, r] = 1.0
    for j in range(n):
        seg_rates(q[3 * j], q[3 * j + 1], q[3 * j + 2], geo[j, 0], geo[j, 1], 1.0, qd[3 * j], qd[3 * j + 1],
                  qd[3 * j + 2], ts[j], dts[j], tds[j], tdds[j], bt)
        if j == n - 1:
            break  # the tip frame is not needed: points are placed from their segment's base frame
        tj, tdj, tddj = ts[j], tds[j], tdds[j]
        ga, gda, gdda = g[j], gd[j], gdd[j]
        for r in range(3):
            for cq in range(4):
                x0 = 0.0
                x1 = 0.0
                x2 = 0.0
                for k in range(3):
                    x0 += ga[r, k] * tj[k, cq]
                    x1 += gda[r, k] * tj[k, cq] + ga[r, k] * tdj[k, cq]
                    x2 += gdda[r, k] * tj[k, cq] + 2.0 * gda[r, k] * tdj[k, cq] + ga[r, k] * tddj[k, cq]
                if cq == 3:  # T's bottom row is (0, 0, 0, 1); those of T' and T'' are zero
                    x0 += ga[r, 3]
                    x1 += gda[r, 3]
                    x2 += gdda[r, 3]
                g[j + 1, r, cq] = x0
                gd[j + 1, r, cq] = x1
                gdd[j + 1, r, cq] = x2
        g[j + 1, 3, :] = 0.0
        g[j + 1, 3, 3] = 1.0


@njit(inline="always", **_JIT)
def fast_point(i, tl, dtl, tdl, tddl, fw, jac, pacc, want_acc) -> None:
    """Jacobian ``jac (3, 3n)`` and (``want_acc``) convective acceleration ``pacc (3,)`` of a point.

    ``tl, dtl, tdl, tddl`` are the point's local ``T, dT, T', T''`` in segment ``i`` (only their
    translation columns are read), after :func:`fast_chain`.
    """
    ts, dts, g, gd, gdd = fw[0], fw[1], fw[4], fw[5], fw[6]
    nq = jac.shape[1]
    gi = g[i]
    for k in range(3):
        for r in range(3):
            jac[r, 3 * i + k] = gi[r, 0] * dtl[k, 0, 3] + gi[r, 1] * dtl[k, 1, 3] + gi[r, 2] * dtl[k, 2, 3]
    for b in range(3 * (i + 1), nq):
        for r in range(3):
            jac[r, b] = 0.0
    z0, z1, z2 = tl[0, 3], tl[1, 3], tl[2, 3]
    for l in range(i - 1, -1, -1):  # z: the point in frame l + 1
        gl = g[l]
        for k in range(3):
            dk = dts[l, k]
            v0 = dk[0, 0] * z0 + dk[0, 1] * z1 + dk[0, 2] * z2 + dk[0, 3]
            v1 = dk[1, 0] * z0 + dk[1, 1] * z1 + dk[1, 2] * z2 + dk[1, 3]
            v2 = dk[2, 0] * z0 + dk[2, 1] * z1 + dk[2, 2] * z2 + dk[2, 3]
            for r in range(3):
                jac[r, 3 * l + k] = gl[r, 0] * v0 + gl[r, 1] * v1 + gl[r, 2] * v2
        tk = ts[l]
        y0 = tk[0, 0] * z0 + tk[0, 1] * z1 + tk[0, 2] * z2 + tk[0, 3]
        y1 = tk[1, 0] * z0 + tk[1, 1] * z1 + tk[1, 2] * z2 + tk[1, 3]
        y2 = tk[2, 0] * z0 + tk[2, 1] * z1 + tk[2, 2] * z2 + tk[2, 3]
        z0, z1, z2 = y0, y1, y2
    if not want_acc:
        return
    p0, p1, p2 = tl[0, 3], tl[1, 3], tl[2, 3]
    d0, d1, d2 = tdl[0, 3], tdl[1, 3], tdl[2, 3]
    e0, e1, e2 = tddl[0, 3], tddl[1, 3], tddl[2, 3]
    for r in range(3):
        pacc[r] = (gdd[i, r, 0] * p0 + gdd[i, r, 1] * p1 + gdd[i, r, 2] * p2 + gdd[i, r, 3]
                   + 2.0 * (gd[i, r, 0] * d0 + gd[i, r, 1] * d1 + gd[i, r, 2] * d2)
                   + gi[r, 0] * e0 + gi[r, 1] * e1 + gi[r, 2] * e2)


@njit(**_JIT)
def fast_dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, fw, bmat, force,
                  acol) -> None:
    """``B (3n, 3n)`` and the force ``A e + J^T f - C q' - D q' - G - K q`` (as :func:`dynamics`, no ``C``).

    ``fw`` is :func:`fast_workspace`: ``0-3`` segment ``T, dT, T', T''``; ``4-6`` frames ``G, G', G''``;
    ``7-10`` the same local terms of mass points off segment ends (slot ``P``: a load point); ``11``
    element Jacobians, ``12`` element convective accelerations; ``13-15`` scratch.
    """
    nq = q.shape[0]
    m = eff.shape[0]
    fast_chain(q, qd, geo, fw)
    ts, dts, tds, tdds = fw[0], fw[1], fw[2], fw[3]
    tl_all, dtl_all, tdl_all, tddl_all = fw[7], fw[8], fw[9], fw[10]
    je, eacc, jac, pacc, bt = fw[11], fw[12], fw[13], fw[14], fw[15]
    n_el = mu.shape[0]
    je[:, :, :] = 0.0
    eacc[:, :] = 0.0
    for p in range(pts.shape[0]):
        pseg = int(pts[p, 0])
        s = pts[p, 1]
        if s == 1.0:  # a segment end: the segment's own terms
            fast_point(pseg, ts[pseg], dts[pseg], tds[pseg], tdds[pseg], fw, jac, pacc, True)
        else:
            seg_rates(q[3 * pseg], q[3 * pseg + 1], q[3 * pseg + 2], geo[pseg, 0], geo[pseg, 1], s, qd[3 * pseg],
                      qd[3 * pseg + 1], qd[3 * pseg + 2], tl_all[p], dtl_all[p], tdl_all[p], tddl_all[p], bt)
            fast_point(pseg, tl_all[p], dtl_all[p], tdl_all[p], tddl_all[p], fw, jac, pacc, True)
        nb = 3 * (pseg + 1)
        for e in range(n_el):
            w = wmat[e, p]
            if w != 0.0:
                for r in range(3):
                    eacc[e, r] += w * pacc[r]
                    for b in range(nb):
                        je[e, r, b] += w * jac[r, b]
    for a in range(nq):
        force[a] = -kd[a, 0] * q[a] - kd[a, 1] * qd[a]
        for b in range(nq):
            bmat[a, b] = 0.0
    for e in range(n_el):
        me = mu[e]
        g0, g1, g2 = glob[0] - eacc[e, 0], glob[1] - eacc[e, 1], glob[2] - eacc[e, 2]
        for a in range(nq):
            ja0, ja1, ja2 = je[e, 0, a], je[e, 1, a], je[e, 2, a]
            if ja0 == 0.0 and ja1 == 0.0 and ja2 == 0.0:
                continue
            force[a] += me * (ja0 * g0 + ja1 * g1 + ja2 * g2)
            for b in range(a, nq):
                bmat[a, b] += me * (ja0 * je[e, 0, b] + ja1 * je[e, 1, b] + ja2 * je[e, 2, b])
    for a in range(nq):
        for b in range(a):
            bmat[a, b] = bmat[b, a]
    if glob[3] == 0.0:
        for a in range(nq):
            for j in range(m):
                acol[a, j] = amat[a, j]
    else:  # tendons: A = -d(length)/dq of each routed segment's chord between its holes
        tendon_columns(ts, dts, rho, route, acol)
    for a in range(nq):
        for j in range(m):
            force[a] += acol[a, j] * eff[j]
    slot = pts.shape[0]
    for ld in range(lpts.shape[0]):
        if fload[ld, 0] == 0.0 and fload[ld, 1] == 0.0 and fload[ld, 2] == 0.0:
            continue
        lseg = int(lpts[ld, 0])
        seg_rates(q[3 * lseg], q[3 * lseg + 1], q[3 * lseg + 2], geo[lseg, 0], geo[lseg, 1], lpts[ld, 1], 0.0, 0.0,
                  0.0, tl_all[slot], dtl_all[slot], tdl_all[slot], tddl_all[slot], bt)
        fast_point(lseg, tl_all[slot], dtl_all[slot], tdl_all[slot], tddl_all[slot], fw, jac, pacc, False)
        for a in range(3 * (lseg + 1)):
            force[a] += jac[0, a] * fload[ld, 0] + jac[1, a] * fload[ld, 1] + jac[2, a] * fload[ld, 2]


@njit(**_JIT)
def fast_rhs(y, ucur, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw, bm, force, acol,
             eff, dy) -> bool:
    """``dy = (q', q'', x1', x2')`` from :func:`fast_dynamics`; False when ``B`` is not positive definite
    or a value is not finite."""
    nq = kd.shape[0]
    m = act.shape[0]
    q = y[:nq]
    qd = y[nq:2 * nq]
    efforts(y, ucur, act, glob[3], eff)
    fast_dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, fw, bm, force, acol)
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
def fast_accelerations(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, out) -> bool:
    """``q''`` from :func:`fast_dynamics` for efforts ``eff`` (already clipped) and loads ``fload``."""
    n = geo.shape[0]
    nq = 3 * n
    fw = fast_workspace(n, mu.shape[0], pts.shape[0])
    bm = np.zeros((nq, nq))
    acol = np.zeros((nq, eff.shape[0]))
    fast_dynamics(q, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, fw, bm, out, acol)
    if not cholesky(bm):
        return False
    chol_solve(bm, out)
    return True


@njit(**_JIT)
def fast_jacobian(y, ucur, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw, ws, bm, force,
                  cm, acol, eff, f0, aq, av, ax) -> None:
    """Jacobian blocks ``aq = dq''/dq`` (forward differences of :func:`fast_dynamics`),
    ``av = dq''/dq' = -B^-1 (2 C + D)`` and ``ax = dq''/dx2`` (from :func:`dynamics`, ``ws`` its workspace)."""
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
    for b in range(nq):
        for a in range(nq):
            col[a] = -2.0 * cm[a, b]
        col[b] -= kd[b, 1]
        chol_solve(bm, col)
        for a in range(nq):
            av[a, b] = col[a]
    o2 = y.shape[0] - m
    for j in range(m):  # a slack tendon or a pass-through actuator: no dependence on x2
        live = act[j, 1] > GAMMA_ZERO and (glob[3] == 0.0 or act[j, 0] * y[o2 + j] > 0.0)
        for a in range(nq):
            col[a] = acol[a, j] * act[j, 0] if live else 0.0
        chol_solve(bm, col)
        for a in range(nq):
            ax[a, j] = col[a]
    qp = q.copy()
    for b in range(nq):
        seg = b // 3
        scale = geo[seg, 0] if b % 3 < 2 else geo[seg, 1]
        h = _FD_REL * max(abs(q[b]), scale)
        qp[b] = q[b] + h
        h = qp[b] - q[b]
        fast_dynamics(qp, qd, eff, fload, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, fw, bm, f0, acol)
        qp[b] = q[b]
        cholesky(bm)
        chol_solve(bm, f0)
        for a in range(nq):
            aq[a, b] = (f0[a] - base[a]) / h


@njit(**_JIT)
def solve_w(geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, brk, ucmd, floads, y0, t_out, rtol, atol,
            h_restart, max_steps, jac_every, tab, ctrl, y_out, stats) -> int:
    """A Rosenbrock-W method (``tab`` from :func:`transformed_tableau`) from ``brk[0]`` to ``brk[-1]``.

    Fills ``y_out (N, ny)`` at ``t_out``.  The Jacobian is evaluated at the start, after
    ``jac_every`` accepted steps, and before retrying a rejected step with a Jacobian older than
    the step's start when ``ctrl[3] != 0``; it is kept across breaks.  ``ctrl`` = (safety factor,
    largest step decrease, largest step increase, Jacobian on rejection).  Returns a status of
    :mod:`sysid.simulate.spatial_kernels`.
    """
    n = geo.shape[0]
    nq = 3 * n
    m = act.shape[0]
    ny = 2 * nq + 2 * m
    ns = tab.shape[1]
    gam = tab[0, 0]
    ws = workspace(n, mu.shape[0], pts.shape[0])
    fw = fast_workspace(n, mu.shape[0], pts.shape[0])
    bm = np.zeros((nq, nq))
    cm = np.zeros((nq, nq))
    force = np.zeros(nq)
    acol = np.zeros((nq, m))
    eff = np.zeros(m)
    fz = np.empty(ny)
    f0 = np.empty(ny)
    f1 = np.empty(ny)
    fq = np.empty(nq)
    ytmp = np.empty(ny)
    ynew = np.empty(ny)
    rr = np.empty(ny)
    uk = np.empty((ns, ny))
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
    need_jac = True
    jac_age = 0
    h_lu = -1.0
    expo = 1.0 / 3.0
    safe, fshrink, fgrow, jac_reject = ctrl[0], ctrl[1], 1.0 / ctrl[2], ctrl[3] != 0.0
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
        if not fast_rhs(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw, bm, force, acol,
                        eff, f0):
            return NOT_FINITE
        stats[ST_RHS] += 1
        h = min(hnext, h_restart)
        first = True
        reject = False
        errold = 1.0
        hold = h
        while True:
            n_try += 1
            if n_try > max_steps:
                return TOO_MANY_STEPS
            landing = False
            rest = tb - t
            if h >= rest or rest - h <= 1e-12 * max(abs(tb), 1.0):
                h = rest
                landing = True
            elif rest - h < 0.5 * h:  # no sliver before the break: two equal steps instead
                h = 0.5 * rest
            if h <= 1e-14 * max(abs(t), 1.0):
                if landing:
                    break
                return STEP_UNDERFLOW
            if need_jac:
                fast_jacobian(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw, ws, bm,
                              force, cm, acol, eff, fq, aq, av, ax)
                stats[ST_JAC] += 1
                stats[ST_RHS] += nq + 1
                need_jac = False
                jac_age = 0
                h_lu = -1.0
            c = 1.0 / (gam * h)
            good = True
            if h != h_lu:
                for a in range(nq):
                    for b in range(nq):
                        sm[a, b] = -av[a, b] - aq[a, b] / c
                    sm[a, a] += c
                stats[ST_LU] += 1
                good = lu_factor(sm, piv)
                h_lu = h if good else -1.0
            ih = 1.0 / h
            if good:
                stage_solve(c, sm, piv, aq, ax, act, f0, uk[0])
                for st in range(1, ns):
                    for i in range(ny):
                        acc = y[i]
                        for j in range(st):
                            acc += tab[st, j] * uk[j, i]
                        ytmp[i] = acc
                    good &= fast_rhs(ytmp, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw,
                                     bm, force, acol, eff, fz)
                    for i in range(ny):
                        acc = fz[i]
                        for j in range(st):
                            acc += tab[j, st] * ih * uk[j, i]
                        rr[i] = acc
                    stage_solve(c, sm, piv, aq, ax, act, rr, uk[st])
                stats[ST_RHS] += ns - 1
            err = 1e300
            if good:
                err = 0.0
                for i in range(ny):
                    acc = y[i]
                    ev = 0.0
                    for j in range(ns):
                        acc += tab[ns, j] * uk[j, i]
                        ev += tab[ns + 1, j] * uk[j, i]
                    ynew[i] = acc
                    e = ev / (atol[i] + rtol * max(abs(y[i]), abs(acc)))
                    err += e * e
                err = math.sqrt(err / ny)
                if not err < 1e300:
                    err = 1e300
            fac = max(fgrow, min(fshrink, err ** expo / safe))
            hnew = h / fac
            if err <= 1.0:
                tnew = tb if landing else t + h
                if io < n_out and (t_out[io] < tnew or (landing and last and t_out[io] <= tnew)):
                    if not fast_rhs(ynew, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw,
                                    bm, force, acol, eff, f1):
                        return NOT_FINITE
                    stats[ST_RHS] += 1
                    have_f1 = True
                    while io < n_out and (t_out[io] < tnew or (landing and last and t_out[io] <= tnew)):
                        sv = (t_out[io] - t) * ih
                        h00 = (1.0 + 2.0 * sv) * (1.0 - sv) ** 2
                        h01 = sv * sv * (3.0 - 2.0 * sv)
                        h10 = sv * (1.0 - sv) ** 2 * h
                        h11 = sv * sv * (sv - 1.0) * h
                        for i in range(ny):
                            y_out[io, i] = h00 * y[i] + h01 * ynew[i] + h10 * f0[i] + h11 * f1[i]
                        io += 1
                else:
                    have_f1 = False
                if not first:
                    facpred = (hold / h) * (err * err / errold) ** expo / safe
                    fac = max(fac, max(fgrow, min(fshrink, facpred)))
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
                jac_age += 1
                need_jac = jac_age >= jac_every
                if landing:
                    break
                if have_f1:
                    for i in range(ny):
                        f0[i] = f1[i]
                elif not fast_rhs(y, ucur, fl, geo, kd, glob, pts, wmat, mu, amat, rho, route, lpts, act, fw, bm,
                                  force, acol, eff, f0):
                    return NOT_FINITE
                else:
                    stats[ST_RHS] += 1
                h = hnew
            else:
                stats[ST_REJECTED] += 1
                reject = True
                if jac_reject and jac_age > 0:
                    need_jac = True
                h = hnew
    while io < n_out:
        for i in range(ny):
            y_out[io, i] = y[i]
        io += 1
    return OK

"""Compiled kernels of the simulator: planar PCC dynamics and a Rodas4 integrator (numba).

This module is the fast path of :mod:`sysid.simulate.integrator` and a second, independent formulation of the
model in :mod:`sysid.model.planar` (the tests check that the two agree).  It works on plain arrays packed
by :func:`sysid.simulate.integrator.pack_model` and :func:`sysid.simulate.contact.pack_external` (layout below);
nothing here validates its input.

Formulation
-----------
Segment ``i`` starts at frame ``S_{i-1}`` (angle ``theta_{i-1} = sum_{j<i} q_j``).  Its chord has
length ``a_i = L_i S(q_i/2)`` with ``S(x) = sin(x)/x`` and direction ``phi_i = theta_{i-1} + q_i/2``
(001 eq. 1: ``L sin q / q = a cos(q/2)``, ``L (1 - cos q)/q = a sin(q/2)``).  With
``e_i = (cos phi_i, sin phi_i)`` and ``n_i = (-sin phi_i, cos phi_i)``:

* segment end ``p_i = sum_{j<=i} a_j e_j``; point mass ``mu_i`` at the middle of the chord,
  ``c_i = sum_{j<i} a_j e_j + a_i e_i / 2`` (001 Table I);
* mass Jacobian, column ``k <= i``:
  ``dc_i/dq_k = w_ik (a_k' e_k + a_k n_k / 2) + sum_{k<j<=i} w_ij a_j n_j``, ``w_ij = 1`` for
  ``j < i`` and ``1/2`` for ``j = i``;
* ``B = sum_i mu_i J_i^T J_i``; for point masses ``C(q, qd) qd = sum_i mu_i J_i^T (dJ_i/dt qd)``
  exactly (the Christoffel form reduces to this), with
  ``dJ_i/dt qd = sum_j w_ij [(a_j'' qd_j^2 - a_j phid_j^2) e_j + 2 a_j' qd_j phid_j n_j]``;
* ``G = -sum_i mu_i J_i^T g``; a backbone point at arc length ``s`` of segment ``i`` is
  ``sum_{j<i} a_j e_j + b e(psi)`` with ``b = s S(sigma/2)``, ``sigma = q_i s / L_i``,
  ``psi = theta_{i-1} + sigma/2``; its Jacobian carries external forces ``tau_ext = J^T f``;
* tendon pair ``j`` (offset ``r_j``, ending at segment ``k_j``, 1-based) adds, on every segment
  ``i <= k_j``, ``r_j cos(q_i/2) e_j - a_i'(q_i) |e_j|`` (virtual work of a straight tendon chord;
  ``a'(q) = L (q cos(q/2) - 2 sin(q/2))/q^2``).

``S``, ``S'`` and ``S''`` switch to their Taylor series below ``|x| < 0.1`` so nothing divides 0 by 0
at ``q = 0``.

Integrator
----------
Rodas4 (Hairer & Wanner, *Solving ODEs II*, IV.7, the coefficients of ``rodas.f``): a stiffly
accurate, L-stable Rosenbrock method of order 4 with an embedded order-3 error estimate and a
continuous extension of order 3.  The state is ``y = (q, qd, x1, x2)`` (``x`` the double-pole
filter states in command units).  Commands are zero-order held, so between two breaks (command
changes after dead time, force-pulse edges) the right-hand side is autonomous and smooth; the
integrator lands exactly on every break.  The Jacobian's mechanical rows come from forward
differences of the generalised forces and of the inertia matrix (never of the acceleration, whose
round-off the ill-conditioned inertia amplifies), with one Cholesky factor; the filter and effort
columns are analytic.  The linear systems
``(I/(gamma h) - J) k = r`` are reduced by block elimination to one ``n x n`` LU per step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True}

_SERIES = 0.1  # below |x| < 0.1 the Taylor series of sin(x)/x and its derivatives are used
_FD_REL = 1.4901161193847656e-08  # sqrt(machine epsilon): forward-difference step, relative
_FD_CENTRAL = 6.0554544523933395e-06  # machine epsilon ** (1/3): central-difference step, relative
#: [s] a filter time constant at or below this is a pass-through (a compile-time constant of the kernels)
GAMMA_ZERO = 1e-12

# Rodas4 coefficients (Hairer & Wanner, rodas.f, METH = 1)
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

# step-size controller (Gustafsson predictive, as in Hairer & Wanner / Numerical Recipes)
_SAFE, _FAC_SHRINK, _FAC_GROW = 0.9, 5.0, 1.0 / 6.0

# solver status codes
OK, TOO_MANY_STEPS, STEP_UNDERFLOW, NOT_FINITE = 0, 1, 2, 3

# step modes of :func:`solve`
STEP_ADAPTIVE, STEP_RECORD, STEP_REPLAY = 0, 1, 2

# stats slots
ST_STEPS, ST_REJECTED, ST_RHS, ST_JAC, ST_LU = 0, 1, 2, 3, 4
N_STATS = 5


# ----------------------------------------------------------------------------- scalar helpers
@njit(inline="always", **_JIT)
def sinc3(x: float, sx: float, cx: float) -> tuple[float, float, float]:
    """``S(x) = sin(x)/x`` and its first two derivatives given ``sx = sin x``, ``cx = cos x``.

    Smooth through ``x = 0`` (Taylor series below ``|x| < 0.1``).
    """
    if abs(x) < _SERIES:
        x2 = x * x
        s0 = 1.0 - x2 / 6.0 + x2 * x2 / 120.0 - x2 ** 3 / 5040.0 + x2 ** 4 / 362880.0 - x2 ** 5 / 39916800.0
        s1 = x * (-1.0 / 3.0 + x2 / 30.0 - x2 * x2 / 840.0 + x2 ** 3 / 45360.0 - x2 ** 4 / 3991680.0)
        s2 = -1.0 / 3.0 + x2 / 10.0 - x2 * x2 / 168.0 + x2 ** 3 / 6480.0 - x2 ** 4 / 443520.0
        return s0, s1, s2
    s0 = sx / x
    s1 = (x * cx - sx) / (x * x)
    s2 = ((2.0 - x * x) * sx - 2.0 * x * cx) / (x * x * x)
    return s0, s1, s2


# ----------------------------------------------------------------------------- packed layout
# model     seg (n, 4) = [L, mu, k, d];  act (m, 4) = [gain, gamma, tendon offset, segments routed];
#           glob (3,) = [g_x, g_y, kind (0 segment torque, 1 tendon)]
# external  pulses (n_p, 4) = [segment, s, f_x, f_y];  walls (n_w, 8) = [x, y, n_x, n_y, k, c, mu, v_s];
#           contacts (n_c, 3) = [segment, s, wall index]
# scratch   wv (11, width): the rows below;  jc (n+1, 2, n): mass Jacobians, row n one point's;
#           bm (n, n): inertia, then its Cholesky factor
R_A, R_A1, R_A2, R_CE, R_SE, R_CTH, R_STH, R_CQ2, R_F, R_E, R_PV = range(11)


@njit(**_JIT)
def workspace(n: int, m: int):
    """Scratch arrays ``(wv, jc, bm)`` for ``n`` segments and ``m`` actuators."""
    width = max(n + 1, m, 4)
    return np.zeros((11, width)), np.zeros((n + 1, 2, n)), np.zeros((n, n))


# ----------------------------------------------------------------------------- kinematics
@njit(inline="always", **_JIT)
def kinematics(q, seg, wv, jc) -> None:
    """Chord lengths and derivatives, chord directions and the mass Jacobians at ``q``."""
    n = q.shape[0]
    ct = 1.0  # e(theta) built from products of e(q_i/2): two trigonometric calls per segment
    st = 0.0
    for i in range(n):
        x = 0.5 * q[i]
        cx = math.cos(x)
        sx = math.sin(x)
        s0, s1, s2 = sinc3(x, sx, cx)
        li = seg[i, 0]
        wv[R_A, i] = li * s0
        wv[R_A1, i] = 0.5 * li * s1
        wv[R_A2, i] = 0.25 * li * s2
        wv[R_CTH, i] = ct
        wv[R_STH, i] = st
        cp = ct * cx - st * sx  # e(phi_i) = e(theta_{i-1}) e(q_i/2)
        sp = st * cx + ct * sx
        wv[R_CE, i] = cp
        wv[R_SE, i] = sp
        wv[R_CQ2, i] = cx
        ct = cp * cx - sp * sx  # e(theta_i) = e(phi_i) e(q_i/2)
        st = sp * cx + cp * sx
    wv[R_CTH, n] = ct
    wv[R_STH, n] = st
    for i in range(n):
        a = wv[R_A, i]
        a1 = wv[R_A1, i]
        ce = wv[R_CE, i]
        se = wv[R_SE, i]
        # own column: (a_i' e_i + a_i n_i / 2) / 2
        jc[i, 0, i] = 0.5 * a1 * ce - 0.25 * a * se
        jc[i, 1, i] = 0.5 * a1 * se + 0.25 * a * ce
        accx = -0.5 * a * se  # a_i n_i / 2, then + a_j n_j for k < j < i
        accy = 0.5 * a * ce
        for k in range(i - 1, -1, -1):
            ak = wv[R_A, k]
            a1k = wv[R_A1, k]
            cek = wv[R_CE, k]
            sek = wv[R_SE, k]
            jc[i, 0, k] = a1k * cek - 0.5 * ak * sek + accx
            jc[i, 1, k] = a1k * sek + 0.5 * ak * cek + accy
            accx -= ak * sek
            accy += ak * cek
        for k in range(i + 1, n):
            jc[i, 0, k] = 0.0
            jc[i, 1, k] = 0.0


@njit(**_JIT)
def point_jacobian(q, qd, seg, k_seg, s, wv, jc) -> None:
    """Jacobian ``jc[n] (2, n)``, position ``wv[R_PV, :2]`` and velocity ``wv[R_PV, 2:4]`` of a point.

    The point is at arc length ``s`` [m] of segment ``k_seg`` (0-based); needs :func:`kinematics`.
    """
    n = q.shape[0]
    li = seg[k_seg, 0]
    rho = s / li
    x = 0.5 * q[k_seg] * rho
    cx = math.cos(x)
    sx = math.sin(x)
    s0, s1, _ = sinc3(x, sx, cx)
    b = s * s0
    db = s * s1 * 0.5 * rho
    cps = wv[R_CTH, k_seg] * cx - wv[R_STH, k_seg] * sx  # psi = theta_{seg-1} + sigma/2
    sps = wv[R_STH, k_seg] * cx + wv[R_CTH, k_seg] * sx
    px = b * cps
    py = b * sps
    jc[n, 0, k_seg] = db * cps - b * 0.5 * rho * sps
    jc[n, 1, k_seg] = db * sps + b * 0.5 * rho * cps
    accx = -b * sps
    accy = b * cps
    for k in range(k_seg - 1, -1, -1):
        ak = wv[R_A, k]
        a1k = wv[R_A1, k]
        cek = wv[R_CE, k]
        sek = wv[R_SE, k]
        jc[n, 0, k] = a1k * cek - 0.5 * ak * sek + accx
        jc[n, 1, k] = a1k * sek + 0.5 * ak * cek + accy
        accx -= ak * sek
        accy += ak * cek
        px += ak * cek
        py += ak * sek
    vx = 0.0
    vy = 0.0
    for k in range(k_seg + 1):
        vx += jc[n, 0, k] * qd[k]
        vy += jc[n, 1, k] * qd[k]
    for k in range(k_seg + 1, n):
        jc[n, 0, k] = 0.0
        jc[n, 1, k] = 0.0
    wv[R_PV, 0] = px
    wv[R_PV, 1] = py
    wv[R_PV, 2] = vx
    wv[R_PV, 3] = vy


# ----------------------------------------------------------------------------- dynamics
@njit(inline="always", **_JIT)
def inertia(seg, jc, bm) -> None:
    """``B = sum_i mu_i J_i^T J_i`` into ``bm``; needs :func:`kinematics`."""
    n = seg.shape[0]
    for k in range(n):
        for l in range(k, n):
            acc = 0.0
            for i in range(l, n):  # J_i[:, k] = 0 for k > i
                acc += seg[i, 1] * (jc[i, 0, k] * jc[i, 0, l] + jc[i, 1, k] * jc[i, 1, l])
            bm[k, l] = acc
            bm[l, k] = acc


@njit(**_JIT)
def external_forces(q, qd, seg, pulses, walls, contacts, pon, wv, jc, cf, out) -> None:
    """Add ``J^T f`` of the pulses and wall contacts to ``out (n,)``; forces [N] into ``cf``.

    ``cf (n_p + n_c, 2)``: pulses first, then wall contacts.  Needs :func:`kinematics`.
    """
    n = q.shape[0]
    n_p = pulses.shape[0]
    for k in range(n_p):
        if pon[k] == 0.0:
            cf[k, 0] = 0.0
            cf[k, 1] = 0.0
            continue
        point_jacobian(q, qd, seg, int(pulses[k, 0]), pulses[k, 1], wv, jc)
        fx = pulses[k, 2]
        fy = pulses[k, 3]
        cf[k, 0] = fx
        cf[k, 1] = fy
        for i in range(n):
            out[i] += jc[n, 0, i] * fx + jc[n, 1, i] * fy
    for c in range(contacts.shape[0]):
        wl = int(contacts[c, 2])
        point_jacobian(q, qd, seg, int(contacts[c, 0]), contacts[c, 1], wv, jc)
        nx = walls[wl, 2]
        ny = walls[wl, 3]
        depth = -(nx * (wv[R_PV, 0] - walls[wl, 0]) + ny * (wv[R_PV, 1] - walls[wl, 1]))  # > 0: inside
        fx = 0.0
        fy = 0.0
        if depth > 0.0:
            vx = wv[R_PV, 2]
            vy = wv[R_PV, 3]
            fn = walls[wl, 4] * depth - walls[wl, 5] * (nx * vx + ny * vy)
            if fn > 0.0:
                ft = -walls[wl, 6] * fn * math.tanh((-ny * vx + nx * vy) / walls[wl, 7])
                fx = fn * nx - ft * ny
                fy = fn * ny + ft * nx
        cf[n_p + c, 0] = fx
        cf[n_p + c, 1] = fy
        if fx != 0.0 or fy != 0.0:
            for i in range(n):
                out[i] += jc[n, 0, i] * fx + jc[n, 1, i] * fy


@njit(inline="always", **_JIT)
def actuation_forces(act, glob, wv, out) -> None:
    """Add the generalised actuation ``tau_act(q, e)`` of the efforts ``wv[R_E]`` to ``out (n,)``."""
    m = act.shape[0]
    if glob[2] == 0.0:
        for j in range(m):
            out[j] += wv[R_E, j]
    else:
        for j in range(m):
            e = wv[R_E, j]
            ae = abs(e)
            r = act[j, 2]
            for i in range(int(act[j, 3])):
                out[i] += r * wv[R_CQ2, i] * e - wv[R_A1, i] * ae


@njit(inline="always", **_JIT)
def generalised_forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf) -> None:
    """``F = tau_act + tau_ext + tau_extra - C qd - D qd - G - K q`` into ``wv[R_F]``.

    Needs :func:`kinematics` at ``q`` and the efforts in ``wv[R_E]``.
    """
    n = q.shape[0]
    gx = glob[0]
    gy = glob[1]
    for k in range(n):
        wv[R_F, k] = tau_extra[k] - seg[k, 3] * qd[k] - seg[k, 2] * q[k]
    # velocity-product acceleration of every mass (minus gravity), projected on its Jacobian
    cumx = 0.0
    cumy = 0.0
    base = 0.0  # sum of qd_k for k < i
    for i in range(n):
        qdi = qd[i]
        phid = base + 0.5 * qdi
        a = wv[R_A, i]
        rad = wv[R_A2, i] * qdi * qdi - a * phid * phid
        tan = 2.0 * wv[R_A1, i] * qdi * phid
        ce = wv[R_CE, i]
        se = wv[R_SE, i]
        ax = rad * ce - tan * se
        ay = rad * se + tan * ce
        mi = seg[i, 1]
        accx = mi * (cumx + 0.5 * ax - gx)
        accy = mi * (cumy + 0.5 * ay - gy)
        cumx += ax
        cumy += ay
        base += qdi
        for k in range(i + 1):
            wv[R_F, k] -= jc[i, 0, k] * accx + jc[i, 1, k] * accy
    fv = wv[R_F]
    actuation_forces(act, glob, wv, fv)
    if pulses.shape[0] + contacts.shape[0] > 0:
        external_forces(q, qd, seg, pulses, walls, contacts, pon, wv, jc, cf, fv)


@njit(inline="always", **_JIT)
def cholesky(a) -> bool:
    """In-place lower Cholesky factor of a symmetric positive definite ``a``; False if not SPD.

    The diagonal holds the reciprocals ``1 / L_jj`` (solves multiply instead of divide).
    """
    n = a.shape[0]
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= a[j, k] * a[j, k]
        if not d > 0.0:
            return False
        r = 1.0 / math.sqrt(d)
        a[j, j] = r
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s * r
    return True


@njit(inline="always", **_JIT)
def cholesky_solve(lf, b, out) -> None:
    """Solve ``L L^T x = b`` with the factor of :func:`cholesky` (``out`` may not alias ``b``)."""
    n = lf.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= lf[i, k] * out[k]
        out[i] = s * lf[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= lf[k, i] * out[k]
        out[i] = s * lf[i, i]


@njit(**_JIT)
def acceleration(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf, out) -> bool:
    """``qdd = B^-1 F`` into ``out`` for the efforts in ``wv[R_E]``; the factor of B stays in ``bm``."""
    kinematics(q, seg, wv, jc)
    inertia(seg, jc, bm)
    generalised_forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)
    if not cholesky(bm):
        return False
    cholesky_solve(bm, wv[R_F], out)
    return True


@njit(**_JIT)
def forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf) -> None:
    """:func:`generalised_forces` as a called (not inlined) function."""
    generalised_forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)


@njit(**_JIT)
def rhs(y, seg, act, glob, pulses, walls, contacts, pon, ucmd, tau_extra, wv, jc, bm, cf, dy) -> bool:
    """Right-hand side ``dy = f(y)`` of ``y = (q, qd, x1, x2)`` for held commands ``ucmd (m,)``."""
    n = seg.shape[0]
    m = act.shape[0]
    o1 = 2 * n
    o2 = 2 * n + m
    for j in range(m):
        wv[R_E, j] = act[j, 0] * y[o2 + j]
    for i in range(n):
        dy[i] = y[n + i]
    ok = acceleration(y[:n], y[n:o1], seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf,
                      dy[n:o1])
    for j in range(m):
        g = act[j, 1]
        if g > GAMMA_ZERO:
            dy[o1 + j] = (ucmd[j] - y[o1 + j]) / g
            dy[o2 + j] = (y[o1 + j] - y[o2 + j]) / g
        else:
            dy[o1 + j] = 0.0
            dy[o2 + j] = 0.0
    return ok


@njit(**_JIT)
def configuration(q, seg, wv, jc, bm) -> None:
    """:func:`kinematics` and :func:`inertia` at ``q`` as one called (not inlined) function."""
    kinematics(q, seg, wv, jc)
    inertia(seg, jc, bm)


@njit(**_JIT)
def jacobian(y, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf, aq, av, ax) -> None:
    """Mechanical blocks of the Jacobian: ``aq = dqdd/dq``, ``av = dqdd/dqd``, ``ax = dqdd/dx2``.

    ``qdd = B^-1 F``, so ``dqdd/dq_k = B^-1 d(F - B qdd0)/dq_k``: central differences of the
    smooth ``F - B qdd0`` (``qdd0`` fixed), then one solve with the Cholesky factor at the base
    point.  Solving with ``B`` (condition number ~1e6 for 001's arm) amplifies any relative error
    of the differences, so the ``q`` columns use central differences (error ~1e-11 before the
    solve); the ``qd`` columns (forces linear and quadratic in ``qd``) use forward ones.  Costs
    ``2n + 1`` configurations and ``3n + 1`` force evaluations.
    """
    n = seg.shape[0]
    m = act.shape[0]
    o2 = 2 * n + m
    q = y[:n].copy()
    qd = y[n:2 * n].copy()
    tmp = np.empty(n)
    f0 = np.empty(n)
    a0 = np.empty(n)
    col = np.empty(n)
    b0 = np.empty((n, n))
    lf = np.empty((n, n))
    for j in range(m):
        wv[R_E, j] = act[j, 0] * y[o2 + j]
    configuration(q, seg, wv, jc, bm)
    forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)
    for i in range(n):
        f0[i] = wv[R_F, i]
        for k in range(n):
            b0[i, k] = bm[i, k]
            lf[i, k] = bm[i, k]
    cholesky(lf)
    cholesky_solve(lf, f0, a0)
    for k in range(n):
        qk = q[k]
        q[k] = qk + _FD_CENTRAL * max(abs(qk), 1.0)
        qp = q[k]
        configuration(q, seg, wv, jc, bm)
        forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)
        for i in range(n):
            s = wv[R_F, i]
            for l in range(n):
                s -= bm[i, l] * a0[l]
            tmp[i] = s
        q[k] = qk - (qp - qk)
        h = qp - q[k]
        configuration(q, seg, wv, jc, bm)
        forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)
        q[k] = qk
        for i in range(n):
            s = wv[R_F, i]
            for l in range(n):
                s -= bm[i, l] * a0[l]
            tmp[i] = (tmp[i] - s) / h
        cholesky_solve(lf, tmp, col)
        for i in range(n):
            aq[i, k] = col[i]
    configuration(q, seg, wv, jc, bm)  # back at the base point for the qd and effort columns
    for k in range(n):
        vk = qd[k]
        qd[k] = vk + _FD_REL * max(abs(vk), 1.0)
        h = qd[k] - vk
        forces(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, cf)
        qd[k] = vk
        for i in range(n):
            tmp[i] = (wv[R_F, i] - f0[i]) / h
        cholesky_solve(lf, tmp, col)
        for i in range(n):
            av[i, k] = col[i]
    tendon = glob[2] != 0.0
    for j in range(m):
        for i in range(n):
            tmp[i] = 0.0
        if not tendon:
            tmp[j] = act[j, 0]
        else:
            e = wv[R_E, j]
            sgn = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
            for i in range(int(act[j, 3])):
                tmp[i] = act[j, 0] * (act[j, 2] * wv[R_CQ2, i] - wv[R_A1, i] * sgn)
        cholesky_solve(lf, tmp, col)
        for i in range(n):
            ax[i, j] = col[i]


# ----------------------------------------------------------------------------- linear algebra
@njit(**_JIT)
def lu_factor(a, piv) -> bool:
    """In-place LU with partial pivoting; False if singular."""
    n = a.shape[0]
    for k in range(n):
        p = k
        big = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > big:
                big = abs(a[i, k])
                p = i
        piv[k] = p
        if big == 0.0:
            return False
        if p != k:
            for j in range(n):
                t = a[k, j]
                a[k, j] = a[p, j]
                a[p, j] = t
        inv = 1.0 / a[k, k]
        for i in range(k + 1, n):
            a[i, k] *= inv
            f = a[i, k]
            if f != 0.0:
                for j in range(k + 1, n):
                    a[i, j] -= f * a[k, j]
    return True


@njit(**_JIT)
def lu_solve(a, piv, b) -> None:
    """Solve in place with the factor of :func:`lu_factor`."""
    n = a.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            t = b[k]
            b[k] = b[p]
            b[p] = t
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= a[i, k] * b[k]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= a[i, k] * b[k]
        b[i] = s / a[i, i]


@njit(**_JIT)
def stage_solve(c, sm, piv, aq, av, ax, act, r, z1, out) -> None:
    """Solve ``(c I - J) z = r`` by block elimination (``sm`` holds the LU of ``c^2 I - c Av - Aq``)."""
    n = aq.shape[0]
    m = act.shape[0]
    o1 = 2 * n
    o2 = 2 * n + m
    for j in range(m):
        g = act[j, 1]
        if g > GAMMA_ZERO:
            d = c + 1.0 / g
            z3 = r[o1 + j] / d
            out[o1 + j] = z3
            out[o2 + j] = (r[o2 + j] + z3 / g) / d
        else:
            out[o1 + j] = r[o1 + j] / c
            out[o2 + j] = r[o2 + j] / c
    # rows of q:  c z1 - z2 = r1;  rows of qd:  -Aq z1 + (c - Av) z2 - Ax z4 = r2
    for i in range(n):
        s = r[n + i] + c * r[i]
        for j in range(m):
            s += ax[i, j] * out[o2 + j]
        for k in range(n):
            s -= av[i, k] * r[k]
        z1[i] = s
    lu_solve(sm, piv, z1)
    for i in range(n):
        out[i] = z1[i]
        out[n + i] = c * z1[i] - r[i]


# ----------------------------------------------------------------------------- integrator
@njit(**_JIT)
def solve(seg, act, glob, pulses, walls, contacts, brk, ucmd, pon_all, y0, t_out, rtol, atol, h_restart,
          max_steps, y_out, stats, mode, tsteps, nsteps) -> int:
    """Integrate from ``brk[0]`` to ``brk[-1]`` and fill ``y_out (N, ny)`` at the times ``t_out``.

    ``mode`` ``STEP_ADAPTIVE`` controls the step size by the error estimate; ``STEP_RECORD`` does
    the same and writes the end time of every accepted step into ``tsteps`` (their count into
    ``nsteps[0]``; past ``tsteps.size`` they are not recorded and ``nsteps[0]`` says
    ``tsteps.size + 1``); ``STEP_REPLAY`` takes exactly the steps of such a record (the first
    ``nsteps[0]`` entries of ``tsteps``), besides landing on its own breaks, and accepts every
    one.  A replayed run is a smooth function of the arm's parameters, so differences of replayed
    runs with perturbed parameters are derivatives of the discrete solution (internal numerical
    differentiation), free of the step-size control's jumps.

    Parameters
    ----------
    seg, act, glob, pulses, walls, contacts
        Packed arm and external forces (see the layout above).
    brk : (B+1,) [s]
        Break times; in interval ``b`` the command ``ucmd[b] (m,)`` is held and pulse ``k`` acts
        when ``pon_all[b, k] != 0``.
    y0 : (ny,)
        Initial state ``(q, qd, x1, x2)``, ``ny = 2n + 2m``.
    t_out : (N,) [s]
        Output times, increasing, inside ``[brk[0], brk[-1]]``.
    rtol, atol : float, (ny,)
        Tolerances of the weighted RMS norm of the embedded error estimate.
    h_restart : [s]
        Largest first step of every interval.
    max_steps
        Limit of attempted steps.
    y_out : (N, ny)
        Filled with the continuous extension at ``t_out``.
    stats : (5,) int64
        Incremented: accepted steps, rejected steps, right-hand sides (accelerations), Jacobians,
        LU factorisations.
    mode : int
        ``STEP_ADAPTIVE``, ``STEP_RECORD`` or ``STEP_REPLAY`` (above).
    tsteps : (S,) [s]
        Step end times, written (record) or read (replay); unused otherwise (may be empty).
    nsteps : (1,) int64
        Number of entries of ``tsteps`` written (record) or to read (replay).

    Returns
    -------
    int
        ``OK`` or one of ``TOO_MANY_STEPS``, ``STEP_UNDERFLOW``, ``NOT_FINITE``.
    """
    n = seg.shape[0]
    m = act.shape[0]
    ny = 2 * n + 2 * m
    n_out = t_out.shape[0]
    n_br = brk.shape[0] - 1
    wv, jc, bm = workspace(n, m)
    cf = np.zeros((pulses.shape[0] + contacts.shape[0], 2))
    tau_extra = np.zeros(n)
    y = y0.copy()
    f0 = np.empty(ny)
    fz = np.empty(ny)
    ytmp = np.empty(ny)
    ynew = np.empty(ny)
    rr = np.empty(ny)
    cd2 = np.empty(ny)
    cd3 = np.empty(ny)
    uk = np.empty((6, ny))
    z1 = np.empty(n)
    aq = np.zeros((n, n))
    av = np.zeros((n, n))
    ax = np.zeros((n, m))
    sm = np.empty((n, n))
    piv = np.zeros(n, dtype=np.int64)
    o1 = 2 * n
    o2 = 2 * n + m
    io = 0
    hnext = h_restart
    n_try = 0
    replay = mode == STEP_REPLAY
    record = mode == STEP_RECORD
    n_fixed = min(nsteps[0], tsteps.shape[0]) if replay else 0
    ks = 0  # replay: index of the next recorded step end
    if record:
        nsteps[0] = 0
    for b in range(n_br):
        ta = brk[b]
        tb = brk[b + 1]
        ucur = ucmd[b]
        pon = pon_all[b]
        for j in range(m):  # pass-through actuators follow the held command at once
            if act[j, 1] <= GAMMA_ZERO:
                y[o1 + j] = ucur[j]
                y[o2 + j] = ucur[j]
        last = b == n_br - 1
        if not tb > ta:
            continue
        t = ta
        if not rhs(y, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, f0):
            return NOT_FINITE
        stats[ST_RHS] += 1
        h = min(hnext, h_restart)
        first = True
        reject = False
        errold = 1.0
        hold = h
        need_jac = True
        while True:
            n_try += 1
            if n_try > max_steps:
                return TOO_MANY_STEPS
            landing = False
            if replay:
                while ks < n_fixed and tsteps[ks] <= t + 1e-12 * max(abs(t), 1.0):
                    ks += 1
                h = tsteps[ks] - t if ks < n_fixed else tb - t
            if t + h >= tb or tb - (t + h) <= 1e-12 * max(abs(tb), 1.0):
                h = tb - t
                landing = True
            if h <= 1e-14 * max(abs(t), 1.0):
                if landing:
                    break  # a sliver of the interval left: nothing to integrate
                return STEP_UNDERFLOW
            if need_jac:
                jacobian(y, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf, aq, av, ax)
                stats[ST_JAC] += 1
                stats[ST_RHS] += 3 * n + 1
                need_jac = False
            c = 1.0 / (_GAM * h)
            for i in range(n):
                for k in range(n):
                    sm[i, k] = -c * av[i, k] - aq[i, k]
                sm[i, i] += c * c
            stats[ST_LU] += 1
            good = lu_factor(sm, piv)
            ih = 1.0 / h
            if good:
                stage_solve(c, sm, piv, aq, av, ax, act, f0, z1, uk[0])
                for i in range(ny):
                    ytmp[i] = y[i] + _A21 * uk[0, i]
                good = rhs(ytmp, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + _C21 * ih * uk[0, i]
                stage_solve(c, sm, piv, aq, av, ax, act, rr, z1, uk[1])
                for i in range(ny):
                    ytmp[i] = y[i] + _A31 * uk[0, i] + _A32 * uk[1, i]
                good &= rhs(ytmp, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C31 * uk[0, i] + _C32 * uk[1, i])
                stage_solve(c, sm, piv, aq, av, ax, act, rr, z1, uk[2])
                for i in range(ny):
                    ytmp[i] = y[i] + _A41 * uk[0, i] + _A42 * uk[1, i] + _A43 * uk[2, i]
                good &= rhs(ytmp, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C41 * uk[0, i] + _C42 * uk[1, i] + _C43 * uk[2, i])
                stage_solve(c, sm, piv, aq, av, ax, act, rr, z1, uk[3])
                for i in range(ny):
                    ytmp[i] = y[i] + _A51 * uk[0, i] + _A52 * uk[1, i] + _A53 * uk[2, i] + _A54 * uk[3, i]
                good &= rhs(ytmp, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C51 * uk[0, i] + _C52 * uk[1, i] + _C53 * uk[2, i] + _C54 * uk[3, i])
                stage_solve(c, sm, piv, aq, av, ax, act, rr, z1, uk[4])
                # embedded (order 3) solution; the last stage's correction is the error estimate
                for i in range(ny):
                    ytmp[i] += uk[4, i]
                good &= rhs(ytmp, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C61 * uk[0, i] + _C62 * uk[1, i] + _C63 * uk[2, i]
                                          + _C64 * uk[3, i] + _C65 * uk[4, i])
                stage_solve(c, sm, piv, aq, av, ax, act, rr, z1, uk[5])
                stats[ST_RHS] += 5
            err = 1e300
            if good:
                err = 0.0
                for i in range(ny):
                    ynew[i] = ytmp[i] + uk[5, i]
                    e = uk[5, i] / (atol[i] + rtol * max(abs(y[i]), abs(ynew[i])))
                    err += e * e
                err = math.sqrt(err / ny)
                if not err < 1e300:  # NaN or inf: a failed step
                    err = 1e300
            if replay:
                if not good or err >= 1e300:  # a replayed step cannot be shortened
                    return NOT_FINITE
                err = min(err, 1.0)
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
                    for i in range(ny):  # (1-s) y0 + s (y1 + (1-s)(d2 + s d3)), exact for constants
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
                if record:
                    if nsteps[0] < tsteps.shape[0]:
                        tsteps[nsteps[0]] = tnew
                    nsteps[0] = min(nsteps[0] + 1, tsteps.shape[0] + 1)
                for i in range(ny):
                    y[i] = ynew[i]
                t = tnew
                hnext = hnew
                if landing:
                    break
                if not rhs(y, seg, act, glob, pulses, walls, contacts, pon, ucur, tau_extra, wv, jc, bm, cf, f0):
                    return NOT_FINITE
                stats[ST_RHS] += 1
                need_jac = True
                h = hnew
            else:
                stats[ST_REJECTED] += 1
                reject = True
                h = hnew
    while io < n_out:  # output times at the very end (within round-off of brk[-1])
        for i in range(ny):
            y_out[io, i] = y[i]
        io += 1
    return OK


@njit(**_JIT)
def outputs(seg, act, glob, pulses, walls, contacts, brk, pon_all, t_out, y_out, tau_extra_all,
            qdd, effort, tau_act, tau_ext, cf_out) -> None:
    """Accelerations, efforts, generalised actuation and external torques at the output samples.

    ``tau_extra_all (N, n)`` is an additional generalised force (zeros on the compiled path).  At a
    break time the interval that starts there applies (the zero-order hold is right-continuous).
    """
    n = seg.shape[0]
    m = act.shape[0]
    n_br = brk.shape[0] - 1
    wv, jc, bm = workspace(n, m)
    tau = np.zeros(n)
    b = 0
    for o in range(t_out.shape[0]):
        while b < n_br - 1 and t_out[o] >= brk[b + 1]:  # t_out is increasing
            b += 1
        q = y_out[o, :n]
        qd = y_out[o, n:2 * n]
        for j in range(m):
            e = act[j, 0] * y_out[o, 2 * n + m + j]
            wv[R_E, j] = e
            effort[o, j] = e
        if not acceleration(q, qd, seg, act, glob, pulses, walls, contacts, pon_all[b], tau_extra_all[o],
                            wv, jc, bm, cf_out[o], qdd[o]):
            qdd[o, :] = np.nan
        for i in range(n):
            tau[i] = 0.0
        actuation_forces(act, glob, wv, tau)
        for i in range(n):
            tau_act[o, i] = tau[i]
            tau[i] = tau_extra_all[o, i]
        if pulses.shape[0] + contacts.shape[0] > 0:
            external_forces(q, qd, seg, pulses, walls, contacts, pon_all[b], wv, jc, cf_out[o], tau)
        for i in range(n):
            tau_ext[o, i] = tau[i]


# ----------------------------------------------------------------------------- static equilibrium
@njit(**_JIT)
def static_residual(q, seg, act, glob, pulses, walls, contacts, pon, wv, jc, cf, out) -> None:
    """``out = -F(q, 0) / k = (K q + G - tau_act - tau_ext) / k`` at rest, efforts in ``wv[R_E]``."""
    n = seg.shape[0]
    zeros = np.zeros(n)
    kinematics(q, seg, wv, jc)
    forces(q, zeros, seg, act, glob, pulses, walls, contacts, pon, zeros, wv, jc, cf)
    for i in range(n):
        out[i] = -wv[R_F, i] / seg[i, 2]


@njit(**_JIT)
def static_equilibrium(seg, act, glob, pulses, walls, contacts, pon, effort, q, tol, max_iter, res) -> None:
    """Newton's method for the rest state ``K q + G(q) = tau_act(q, e) + tau_ext(q)``, in place on ``q (n,)``.

    Central-difference Jacobian of :func:`static_residual`, one LU per iteration, steps halved
    until the largest residual falls.  Stops at ``max |residual| <= tol`` [rad], after ``max_iter``
    iterations or when no step lowers it; ``res[0]`` is the largest residual [rad] at the
    returned ``q`` (NaN when it could not be evaluated).
    """
    n = seg.shape[0]
    m = act.shape[0]
    wv, jc, bm = workspace(n, m)
    cf = np.zeros((pulses.shape[0] + contacts.shape[0], 2))
    for j in range(m):
        wv[R_E, j] = effort[j]
    r = np.empty(n)
    rp = np.empty(n)
    rm = np.empty(n)
    dq = np.empty(n)
    qt = np.empty(n)
    jm = np.empty((n, n))
    piv = np.zeros(n, dtype=np.int64)
    static_residual(q, seg, act, glob, pulses, walls, contacts, pon, wv, jc, cf, r)
    nr = 0.0
    for i in range(n):
        nr = max(nr, abs(r[i]))
    for _ in range(max_iter):
        if not nr > tol:  # converged (or NaN: reported as such)
            break
        for k in range(n):
            qk = q[k]
            h = _FD_CENTRAL * max(abs(qk), 1.0)
            q[k] = qk + h
            static_residual(q, seg, act, glob, pulses, walls, contacts, pon, wv, jc, cf, rp)
            q[k] = qk - h
            static_residual(q, seg, act, glob, pulses, walls, contacts, pon, wv, jc, cf, rm)
            q[k] = qk
            for i in range(n):
                jm[i, k] = (rp[i] - rm[i]) / (2.0 * h)
        if not lu_factor(jm, piv):
            break
        for i in range(n):
            dq[i] = -r[i]
        lu_solve(jm, piv, dq)
        lam = 1.0
        moved = False
        while lam > 1e-4:
            for i in range(n):
                qt[i] = q[i] + lam * dq[i]
            static_residual(qt, seg, act, glob, pulses, walls, contacts, pon, wv, jc, cf, rp)
            nt = 0.0
            for i in range(n):
                nt = max(nt, abs(rp[i]))
            if nt < nr:
                for i in range(n):
                    q[i] = qt[i]
                    r[i] = rp[i]
                nr = nt
                moved = True
                break
            lam *= 0.5
        if not moved:
            break
    res[0] = nr if nr == nr else math.nan


# ----------------------------------------------------------------------------- single evaluations
@njit(**_JIT)
def forward_dynamics(q, qd, effort, seg, act, glob, pulses, walls, contacts, pon, tau_extra, qdd) -> bool:
    """Acceleration ``qdd (n,)`` at one state for given efforts (the arm without the filter)."""
    n = q.shape[0]
    m = act.shape[0]
    wv, jc, bm = workspace(n, m)
    for j in range(m):
        wv[R_E, j] = effort[j]
    cf = np.zeros((pulses.shape[0] + contacts.shape[0], 2))
    return acceleration(q, qd, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf, qdd)


@njit(**_JIT)
def mass_matrix(q, seg, out) -> None:
    """Inertia ``B(q)`` into ``out (n, n)``."""
    n = q.shape[0]
    wv, jc, bm = workspace(n, 1)
    kinematics(q, seg, wv, jc)
    inertia(seg, jc, bm)
    for i in range(n):
        for k in range(n):
            out[i, k] = bm[i, k]


@njit(**_JIT)
def point_state(q, qd, seg, k_seg, s, pos, vel, jac) -> None:
    """Position ``pos (2,)``, velocity ``vel (2,)`` and Jacobian ``jac (2, n)`` of a backbone point."""
    n = q.shape[0]
    wv, jc, bm = workspace(n, 1)
    kinematics(q, seg, wv, jc)
    point_jacobian(q, qd, seg, k_seg, s, wv, jc)
    for i in range(2):
        pos[i] = wv[R_PV, i]
        vel[i] = wv[R_PV, 2 + i]
        for k in range(n):
            jac[i, k] = jc[n, i, k]


@njit(**_JIT)
def rhs_eval(y, seg, act, glob, pulses, walls, contacts, pon, ucmd, tau_extra, dy) -> bool:
    """One right-hand side ``dy = f(y)`` with its own scratch space (for callers outside numba)."""
    wv, jc, bm = workspace(seg.shape[0], act.shape[0])
    cf = np.zeros((pulses.shape[0] + contacts.shape[0], 2))
    return rhs(y, seg, act, glob, pulses, walls, contacts, pon, ucmd, tau_extra, wv, jc, bm, cf, dy)


@njit(**_JIT)
def full_jacobian(y, seg, act, glob, pulses, walls, contacts, pon, ucmd, tau_extra, out) -> None:
    """The whole ``(ny, ny)`` Jacobian ``df/dy`` as the integrator builds it."""
    n = seg.shape[0]
    m = act.shape[0]
    wv, jc, bm = workspace(n, m)
    cf = np.zeros((pulses.shape[0] + contacts.shape[0], 2))
    aq = np.zeros((n, n))
    av = np.zeros((n, n))
    ax = np.zeros((n, m))
    jacobian(y, seg, act, glob, pulses, walls, contacts, pon, tau_extra, wv, jc, bm, cf, aq, av, ax)
    out[:, :] = 0.0
    o1 = 2 * n
    o2 = 2 * n + m
    for i in range(n):
        out[i, n + i] = 1.0
        for k in range(n):
            out[n + i, k] = aq[i, k]
            out[n + i, n + k] = av[i, k]
        for j in range(m):
            out[n + i, o2 + j] = ax[i, j]
    for j in range(m):
        g = act[j, 1]
        if g > GAMMA_ZERO:
            out[o1 + j, o1 + j] = -1.0 / g
            out[o2 + j, o1 + j] = 1.0 / g
            out[o2 + j, o2 + j] = -1.0 / g

"""Compiled kernels of the simulator: planar PCC dynamics and a Rodas4 integrator (numba).

This module is the fast path of :mod:`sysid.simulate` and a second, independent formulation of the
model in :mod:`sysid.model` (the tests check that the two agree).  It works on plain arrays packed
by :func:`sysid.simulate.pack_model`; nothing here validates its input.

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
integrator lands exactly on every break.  The Jacobian's mechanical rows are forward differences
of the acceleration (``q`` columns) and of the generalised forces (``qd`` columns, the inertia
factor reused); the filter and effort columns are analytic.  The linear systems
``(I/(gamma h) - J) k = r`` are reduced by block elimination to one ``n x n`` LU per step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True}

_SERIES = 0.1  # below |x| < 0.1 the Taylor series of sin(x)/x and its derivatives are used
_FD_REL = 1.4901161193847656e-08  # sqrt(machine epsilon): forward-difference step, relative
_GAMMA_ZERO = 1e-12  # [s] a filter time constant at or below this is a pass-through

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

# stats slots
ST_STEPS, ST_REJECTED, ST_RHS, ST_JAC, ST_LU = 0, 1, 2, 3, 4
N_STATS = 5


# ----------------------------------------------------------------------------- scalar helpers
@njit(**_JIT)
def sinc3(x: float) -> tuple[float, float, float]:
    """``S(x) = sin(x)/x`` and its first two derivatives, smooth through ``x = 0``."""
    if abs(x) < _SERIES:
        x2 = x * x
        s0 = 1.0 - x2 / 6.0 + x2 * x2 / 120.0 - x2 ** 3 / 5040.0 + x2 ** 4 / 362880.0 - x2 ** 5 / 39916800.0
        s1 = x * (-1.0 / 3.0 + x2 / 30.0 - x2 * x2 / 840.0 + x2 ** 3 / 45360.0 - x2 ** 4 / 3991680.0)
        s2 = -1.0 / 3.0 + x2 / 10.0 - x2 * x2 / 168.0 + x2 ** 3 / 6480.0 - x2 ** 4 / 443520.0
        return s0, s1, s2
    sx = math.sin(x)
    cx = math.cos(x)
    s0 = sx / x
    s1 = (x * cx - sx) / (x * x)
    s2 = ((2.0 - x * x) * sx - 2.0 * x * cx) / (x * x * x)
    return s0, s1, s2


# ----------------------------------------------------------------------------- workspace
@njit(**_JIT)
def workspace(n: int, m: int):
    """Scratch arrays of the dynamics for ``n`` segments and ``m`` actuators."""
    ka = np.zeros(n)  # chord length a_i [m]
    ka1 = np.zeros(n)  # a_i' [m/rad]
    ka2 = np.zeros(n)  # a_i'' [m/rad^2]
    ce = np.zeros(n)  # cos(phi_i)
    se = np.zeros(n)  # sin(phi_i)
    th = np.zeros(n + 1)  # theta_{i-1}: angle of the frame at the start of segment i [rad]
    cq2 = np.zeros(n)  # cos(q_i / 2)
    jc = np.zeros((n, 2, n))  # mass Jacobians
    jp = np.zeros((2, n))  # Jacobian of one backbone point
    bm = np.zeros((n, n))  # inertia, then its Cholesky factor
    fv = np.zeros(n)  # generalised forces
    ev = np.zeros(m)  # efforts
    return ka, ka1, ka2, ce, se, th, cq2, jc, jp, bm, fv, ev


# ----------------------------------------------------------------------------- kinematics
@njit(**_JIT)
def kinematics(q, lengths, w) -> None:
    """Chord lengths, their derivatives, chord angles and mass Jacobians at ``q``."""
    ka, ka1, ka2, ce, se, th, cq2, jc = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]
    n = q.shape[0]
    theta = 0.0
    for i in range(n):
        x = 0.5 * q[i]
        s0, s1, s2 = sinc3(x)
        li = lengths[i]
        ka[i] = li * s0
        ka1[i] = 0.5 * li * s1
        ka2[i] = 0.25 * li * s2
        phi = theta + x
        ce[i] = math.cos(phi)
        se[i] = math.sin(phi)
        cq2[i] = math.cos(x)
        th[i] = theta
        theta += q[i]
    th[n] = theta
    for i in range(n):
        # own column: (a_i' e_i + a_i n_i / 2) / 2
        jc[i, 0, i] = 0.5 * ka1[i] * ce[i] - 0.25 * ka[i] * se[i]
        jc[i, 1, i] = 0.5 * ka1[i] * se[i] + 0.25 * ka[i] * ce[i]
        accx = -0.5 * ka[i] * se[i]  # a_i n_i / 2, then + a_j n_j for k < j < i
        accy = 0.5 * ka[i] * ce[i]
        for k in range(i - 1, -1, -1):
            jc[i, 0, k] = ka1[k] * ce[k] - 0.5 * ka[k] * se[k] + accx
            jc[i, 1, k] = ka1[k] * se[k] + 0.5 * ka[k] * ce[k] + accy
            accx -= ka[k] * se[k]
            accy += ka[k] * ce[k]
        for k in range(i + 1, n):
            jc[i, 0, k] = 0.0
            jc[i, 1, k] = 0.0


@njit(**_JIT)
def point_jacobian(q, lengths, seg, s, w, pos, vel, qd) -> None:
    """Position ``pos (2,)``, Jacobian ``w[8] (2, n)`` and velocity ``vel (2,)`` of a backbone point.

    ``seg`` is 0-based, ``s`` the arc length [m] from the segment's start; needs :func:`kinematics`.
    """
    ka, ka1, ce, se, th, jp = w[0], w[1], w[3], w[4], w[5], w[8]
    n = q.shape[0]
    li = lengths[seg]
    rho = s / li
    x = 0.5 * q[seg] * rho
    s0, s1, _ = sinc3(x)
    b = s * s0
    db = s * s1 * 0.5 * rho
    psi = th[seg] + x
    cps = math.cos(psi)
    sps = math.sin(psi)
    px = b * cps
    py = b * sps
    jp[0, seg] = db * cps - b * 0.5 * rho * sps
    jp[1, seg] = db * sps + b * 0.5 * rho * cps
    accx = -b * sps
    accy = b * cps
    for k in range(seg - 1, -1, -1):
        jp[0, k] = ka1[k] * ce[k] - 0.5 * ka[k] * se[k] + accx
        jp[1, k] = ka1[k] * se[k] + 0.5 * ka[k] * ce[k] + accy
        accx -= ka[k] * se[k]
        accy += ka[k] * ce[k]
        px += ka[k] * ce[k]
        py += ka[k] * se[k]
    for k in range(seg + 1, n):
        jp[0, k] = 0.0
        jp[1, k] = 0.0
    pos[0] = px
    pos[1] = py
    vx = 0.0
    vy = 0.0
    for k in range(seg + 1):
        vx += jp[0, k] * qd[k]
        vy += jp[1, k] * qd[k]
    vel[0] = vx
    vel[1] = vy


# ----------------------------------------------------------------------------- dynamics
@njit(**_JIT)
def inertia(masses, w) -> None:
    """``B = sum_i mu_i J_i^T J_i`` into ``w[9]``; needs :func:`kinematics`."""
    jc, bm = w[7], w[9]
    n = masses.shape[0]
    for k in range(n):
        for l in range(k, n):
            acc = 0.0
            for i in range(l, n):  # J_i[:, k] = 0 for k > i
                acc += masses[i] * (jc[i, 0, k] * jc[i, 0, l] + jc[i, 1, k] * jc[i, 1, l])
            bm[k, l] = acc
            bm[l, k] = acc


@njit(**_JIT)
def external_forces(q, qd, lengths, ext, pon, w, fv, cf) -> None:
    """Add the generalised external forces ``J^T f`` of pulses and walls to ``fv (n,)``.

    ``cf (n_pulses + n_contacts, 2)`` receives each contact force [N] in the base frame.
    """
    p_seg, p_s, p_f, walls, c_seg, c_s, c_wall = ext
    jp = w[8]
    n = q.shape[0]
    pos = np.empty(2)
    vel = np.empty(2)
    n_p = p_seg.shape[0]
    for k in range(n_p):
        if pon[k] == 0.0:
            cf[k, 0] = 0.0
            cf[k, 1] = 0.0
            continue
        point_jacobian(q, lengths, p_seg[k], p_s[k], w, pos, vel, qd)
        fx = p_f[k, 0]
        fy = p_f[k, 1]
        cf[k, 0] = fx
        cf[k, 1] = fy
        for i in range(n):
            fv[i] += jp[0, i] * fx + jp[1, i] * fy
    for c in range(c_seg.shape[0]):
        wl = walls[c_wall[c]]
        point_jacobian(q, lengths, c_seg[c], c_s[c], w, pos, vel, qd)
        nx = wl[2]
        ny = wl[3]
        depth = -(nx * (pos[0] - wl[0]) + ny * (pos[1] - wl[1]))  # > 0 inside the wall
        fx = 0.0
        fy = 0.0
        if depth > 0.0:
            vn = nx * vel[0] + ny * vel[1]
            fn = wl[4] * depth - wl[5] * vn
            if fn > 0.0:
                vt = -ny * vel[0] + nx * vel[1]
                if wl[7] > 0.0:
                    ft = -wl[6] * fn * math.tanh(vt / wl[7])
                else:
                    ft = -wl[6] * fn * (1.0 if vt > 0.0 else (-1.0 if vt < 0.0 else 0.0))
                fx = fn * nx - ft * ny
                fy = fn * ny + ft * nx
        cf[n_p + c, 0] = fx
        cf[n_p + c, 1] = fy
        if fx != 0.0 or fy != 0.0:
            for i in range(n):
                fv[i] += jp[0, i] * fx + jp[1, i] * fy


@njit(**_JIT)
def actuation_forces(model, w, fv) -> None:
    """Add the generalised actuation ``tau_act(q, e)`` (efforts in ``w[11]``) to ``fv``."""
    offs, kend, kind = model[7], model[8], model[9]
    ka1, cq2, ev = w[1], w[6], w[11]
    m = ev.shape[0]
    if kind == 0:
        for j in range(m):
            fv[j] += ev[j]
    else:
        for j in range(m):
            e = ev[j]
            ae = abs(e)
            for i in range(kend[j]):
                fv[i] += offs[j] * cq2[i] * e - ka1[i] * ae


@njit(**_JIT)
def generalised_forces(q, qd, model, ext, pon, tau_extra, w, cf) -> None:
    """``F = tau_act + tau_ext + tau_extra - C qd - D qd - G - K q`` into ``w[10]``.

    Needs :func:`kinematics` at ``q`` and the efforts in ``w[11]``.
    """
    lengths, masses, stiff, damp, grav = model[0], model[1], model[2], model[3], model[4]
    ka, ka1, ka2, ce, se, jc, fv = w[0], w[1], w[2], w[3], w[4], w[7], w[10]
    n = q.shape[0]
    gx = grav[0]
    gy = grav[1]
    for k in range(n):
        fv[k] = tau_extra[k] - damp[k] * qd[k] - stiff[k] * q[k]
    # velocity-product acceleration of every mass, projected on its Jacobian; gravity
    cumx = 0.0
    cumy = 0.0
    base = 0.0  # sum of qd_k for k < i
    for i in range(n):
        phid = base + 0.5 * qd[i]
        rad = ka2[i] * qd[i] * qd[i] - ka[i] * phid * phid
        tan = 2.0 * ka1[i] * qd[i] * phid
        ax = rad * ce[i] - tan * se[i]
        ay = rad * se[i] + tan * ce[i]
        accx = cumx + 0.5 * ax
        accy = cumy + 0.5 * ay
        cumx += ax
        cumy += ay
        base += qd[i]
        mi = masses[i]
        for k in range(i + 1):
            fv[k] -= mi * (jc[i, 0, k] * (accx - gx) + jc[i, 1, k] * (accy - gy))
    actuation_forces(model, w, fv)
    external_forces(q, qd, lengths, ext, pon, w, fv, cf)


@njit(**_JIT)
def cholesky(a) -> bool:
    """In-place lower Cholesky factor of a symmetric positive definite ``a``; False if not SPD."""
    n = a.shape[0]
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= a[j, k] * a[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    return True


@njit(**_JIT)
def cholesky_solve(lf, b, out) -> None:
    """Solve ``L L^T x = b`` with the factor from :func:`cholesky`."""
    n = lf.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= lf[i, k] * out[k]
        out[i] = s / lf[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= lf[k, i] * out[k]
        out[i] = s / lf[i, i]


@njit(**_JIT)
def acceleration(q, qd, model, ext, pon, tau_extra, w, cf, out) -> bool:
    """``qdd = B^-1 F`` for the efforts in ``w[11]``; leaves the Cholesky factor of B in ``w[9]``."""
    kinematics(q, model[0], w)
    inertia(model[1], w)
    generalised_forces(q, qd, model, ext, pon, tau_extra, w, cf)
    if not cholesky(w[9]):
        return False
    cholesky_solve(w[9], w[10], out)
    return True


@njit(**_JIT)
def set_efforts(y, model, w) -> None:
    """Efforts ``e = gain * x2`` from the state into ``w[11]``."""
    gain = model[5]
    ev = w[11]
    m = gain.shape[0]
    n = model[0].shape[0]
    off = 2 * n + m
    for j in range(m):
        ev[j] = gain[j] * y[off + j]


@njit(**_JIT)
def rhs(y, model, ext, pon, ucmd, tau_extra, w, cf, dy) -> bool:
    """Right-hand side ``dy = f(y)`` for held commands ``ucmd (m,)``."""
    gamma = model[6]
    n = model[0].shape[0]
    m = gamma.shape[0]
    set_efforts(y, model, w)
    for i in range(n):
        dy[i] = y[n + i]
    ok = acceleration(y[:n], y[n:2 * n], model, ext, pon, tau_extra, w, cf, dy[n:2 * n])
    o1 = 2 * n
    o2 = 2 * n + m
    for j in range(m):
        g = gamma[j]
        if g > _GAMMA_ZERO:
            dy[o1 + j] = (ucmd[j] - y[o1 + j]) / g
            dy[o2 + j] = (y[o1 + j] - y[o2 + j]) / g
        else:
            dy[o1 + j] = 0.0
            dy[o2 + j] = 0.0
    return ok


@njit(**_JIT)
def jacobian(y, acc0, model, ext, pon, tau_extra, w, cf, aq, av, ax) -> int:
    """Mechanical blocks of the Jacobian: ``aq = dqdd/dq``, ``av = dqdd/dqd``, ``ax = dqdd/dx2``.

    ``acc0 (n,)`` is the acceleration at ``y``.  Returns the number of acceleration evaluations.
    """
    lengths = model[0]
    gain, offs, kend, kind = model[5], model[7], model[8], model[9]
    n = lengths.shape[0]
    m = gain.shape[0]
    q = y[:n].copy()
    qd = y[n:2 * n].copy()
    tmp = np.empty(n)
    f0 = np.empty(n)
    col = np.empty(n)
    set_efforts(y, model, w)
    for k in range(n):
        h = _FD_REL * max(abs(q[k]), 1.0)
        qk = q[k]
        q[k] = qk + h
        h = q[k] - qk
        acceleration(q, qd, model, ext, pon, tau_extra, w, cf, tmp)
        q[k] = qk
        for i in range(n):
            aq[i, k] = (tmp[i] - acc0[i]) / h
    # base point again: inertia factor and forces, reused by the qd and effort columns
    kinematics(q, lengths, w)
    inertia(model[1], w)
    generalised_forces(q, qd, model, ext, pon, tau_extra, w, cf)
    cholesky(w[9])
    fv = w[10]
    for i in range(n):
        f0[i] = fv[i]
    for k in range(n):
        h = _FD_REL * max(abs(qd[k]), 1.0)
        vk = qd[k]
        qd[k] = vk + h
        h = qd[k] - vk
        generalised_forces(q, qd, model, ext, pon, tau_extra, w, cf)
        qd[k] = vk
        for i in range(n):
            tmp[i] = (fv[i] - f0[i]) / h
        cholesky_solve(w[9], tmp, col)
        for i in range(n):
            av[i, k] = col[i]
    ka1, cq2, ev = w[1], w[6], w[11]
    for j in range(m):
        for i in range(n):
            tmp[i] = 0.0
        if kind == 0:
            tmp[j] = gain[j]
        else:
            sgn = 1.0 if ev[j] > 0.0 else (-1.0 if ev[j] < 0.0 else 0.0)
            for i in range(kend[j]):
                tmp[i] = gain[j] * (offs[j] * cq2[i] - ka1[i] * sgn)
        cholesky_solve(w[9], tmp, col)
        for i in range(n):
            ax[i, j] = col[i]
    return n + 1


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
def stage_solve(c, sm, piv, aq, av, ax, gamma, r, z1, out) -> None:
    """Solve ``(c I - J) z = r`` by block elimination (``sm`` holds the LU of ``c^2 I - c Av - Aq``)."""
    n = aq.shape[0]
    m = gamma.shape[0]
    o1 = 2 * n
    o2 = 2 * n + m
    for j in range(m):
        g = gamma[j]
        if g > _GAMMA_ZERO:
            d = c + 1.0 / g
            z3 = r[o1 + j] / d
            out[o1 + j] = z3
            out[o2 + j] = (r[o2 + j] + z3 / g) / d
        else:
            out[o1 + j] = r[o1 + j] / c
            out[o2 + j] = r[o2 + j] / c
    # rows of q:  c z1 - z2 = r1 ; rows of qd: -Aq z1 + (c - Av) z2 - Ax z4 = r2
    for i in range(n):
        s = r[n + i]
        for j in range(m):
            s += ax[i, j] * out[o2 + j]
        s += c * r[i]
        for k in range(n):
            s -= av[i, k] * r[k]
        z1[i] = s
    lu_solve(sm, piv, z1)
    for i in range(n):
        out[i] = z1[i]
        out[n + i] = c * z1[i] - r[i]


# ----------------------------------------------------------------------------- integrator
@njit(**_JIT)
def solve(model, ext, brk, ucmd, pon_all, y0, t_out, rtol, atol, h_restart, max_steps, y_out, stats) -> int:
    """Integrate from ``brk[0]`` to ``brk[-1]`` and fill ``y_out (N, ny)`` at the times ``t_out``.

    Parameters
    ----------
    model, ext
        Packed arm and external-force arrays (see :func:`sysid.simulate.pack_model`).
    brk : (B+1,) [s]
        Break times; the held command of interval ``b`` is ``ucmd[b]`` and pulse ``k`` acts when
        ``pon_all[b, k] != 0``.
    y0 : (ny,)
        Initial state ``(q, qd, x1, x2)``.
    t_out : (N,) [s]
        Output times, non-decreasing, inside ``[brk[0], brk[-1]]``.
    rtol, atol : float, (ny,)
        Error tolerances (weighted RMS norm of the embedded error estimate).
    h_restart : [s]
        Largest step taken at the start of every interval.
    max_steps
        Limit of attempted steps.
    y_out : (N, ny)
        Filled with the dense output.
    stats : (5,) int64
        Accepted steps, rejected steps, right-hand sides, Jacobians, LU factorisations.

    Returns
    -------
    int
        0 on success, else one of ``TOO_MANY_STEPS``, ``STEP_UNDERFLOW``, ``NOT_FINITE``.
    """
    lengths, gamma = model[0], model[6]
    n = lengths.shape[0]
    m = gamma.shape[0]
    ny = 2 * n + 2 * m
    n_out = t_out.shape[0]
    n_br = brk.shape[0] - 1
    n_cf = ext[0].shape[0] + ext[4].shape[0]
    w = workspace(n, m)
    cf = np.zeros((n_cf, 2))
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
    o2 = 2 * n + m
    io = 0
    hnext = h_restart
    n_try = 0
    for b in range(n_br):
        ta = brk[b]
        tb = brk[b + 1]
        ucur = ucmd[b]
        pon = pon_all[b]
        for j in range(m):  # pass-through actuators follow the held command at once
            if gamma[j] <= _GAMMA_ZERO:
                y[2 * n + j] = ucur[j]
                y[o2 + j] = ucur[j]
        last = b == n_br - 1
        if tb <= ta:
            continue
        t = ta
        if not rhs(y, model, ext, pon, ucur, tau_extra, w, cf, f0):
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
            if t + h >= tb or tb - (t + h) <= 1e-12 * max(abs(tb), 1.0):
                h = tb - t
                landing = True
            if h <= 1e-14 * max(abs(t), 1.0):
                if landing:
                    # remaining sliver of the interval: nothing to integrate
                    break
                return STEP_UNDERFLOW
            if need_jac:
                jacobian(y, f0[n:2 * n], model, ext, pon, tau_extra, w, cf, aq, av, ax)
                stats[ST_JAC] += 1
                stats[ST_RHS] += n + 1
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
                # stage 1
                stage_solve(c, sm, piv, aq, av, ax, gamma, f0, z1, uk[0])
                # stage 2
                for i in range(ny):
                    ytmp[i] = y[i] + _A21 * uk[0, i]
                good = rhs(ytmp, model, ext, pon, ucur, tau_extra, w, cf, fz)
                for i in range(ny):
                    rr[i] = fz[i] + _C21 * ih * uk[0, i]
                stage_solve(c, sm, piv, aq, av, ax, gamma, rr, z1, uk[1])
                # stage 3
                for i in range(ny):
                    ytmp[i] = y[i] + _A31 * uk[0, i] + _A32 * uk[1, i]
                good = rhs(ytmp, model, ext, pon, ucur, tau_extra, w, cf, fz) and good
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C31 * uk[0, i] + _C32 * uk[1, i])
                stage_solve(c, sm, piv, aq, av, ax, gamma, rr, z1, uk[2])
                # stage 4
                for i in range(ny):
                    ytmp[i] = y[i] + _A41 * uk[0, i] + _A42 * uk[1, i] + _A43 * uk[2, i]
                good = rhs(ytmp, model, ext, pon, ucur, tau_extra, w, cf, fz) and good
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C41 * uk[0, i] + _C42 * uk[1, i] + _C43 * uk[2, i])
                stage_solve(c, sm, piv, aq, av, ax, gamma, rr, z1, uk[3])
                # stage 5
                for i in range(ny):
                    ytmp[i] = y[i] + _A51 * uk[0, i] + _A52 * uk[1, i] + _A53 * uk[2, i] + _A54 * uk[3, i]
                good = rhs(ytmp, model, ext, pon, ucur, tau_extra, w, cf, fz) and good
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C51 * uk[0, i] + _C52 * uk[1, i] + _C53 * uk[2, i]
                                          + _C54 * uk[3, i])
                stage_solve(c, sm, piv, aq, av, ax, gamma, rr, z1, uk[4])
                # stage 6 (embedded solution y + ... + k5; its correction is the error estimate)
                for i in range(ny):
                    ytmp[i] += uk[4, i]
                good = rhs(ytmp, model, ext, pon, ucur, tau_extra, w, cf, fz) and good
                for i in range(ny):
                    rr[i] = fz[i] + ih * (_C61 * uk[0, i] + _C62 * uk[1, i] + _C63 * uk[2, i]
                                          + _C64 * uk[3, i] + _C65 * uk[4, i])
                stage_solve(c, sm, piv, aq, av, ax, gamma, rr, z1, uk[5])
                stats[ST_RHS] += 5
            err = 0.0
            if good:
                for i in range(ny):
                    ynew[i] = ytmp[i] + uk[5, i]
                    sk = atol[i] + rtol * max(abs(y[i]), abs(ynew[i]))
                    e = uk[5, i] / sk
                    err += e * e
                err = math.sqrt(err / ny)
                if not err < 1e300:  # NaN or inf: treat as a failed step
                    good = False
            if not good:
                err = 1e300
            fac = max(_FAC_GROW, min(_FAC_SHRINK, err ** 0.25 / _SAFE))
            hnew = h / fac
            if err <= 1.0:
                # accepted: dense output on [t, t + h]
                tnew = tb if landing else t + h
                dense_ready = False
                while io < n_out and (t_out[io] < tnew or (landing and last and t_out[io] <= tnew)):
                    if not dense_ready:
                        for i in range(ny):
                            cd2[i] = (_D21 * uk[0, i] + _D22 * uk[1, i] + _D23 * uk[2, i]
                                      + _D24 * uk[3, i] + _D25 * uk[4, i])
                            cd3[i] = (_D31 * uk[0, i] + _D32 * uk[1, i] + _D33 * uk[2, i]
                                      + _D34 * uk[3, i] + _D35 * uk[4, i])
                        dense_ready = True
                    sv = (t_out[io] - t) * ih
                    s1 = 1.0 - sv
                    for i in range(ny):
                        y_out[io, i] = s1 * y[i] + sv * (ynew[i] + s1 * (cd2[i] + sv * cd3[i]))
                    io += 1
                if not first:
                    facpred = (hold / h) * (err * err / errold) ** 0.25 / _SAFE
                    facpred = max(_FAC_GROW, min(_FAC_SHRINK, facpred))
                    fac = max(fac, facpred)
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
                if not rhs(y, model, ext, pon, ucur, tau_extra, w, cf, f0):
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
def outputs(model, ext, brk, ucmd, pon_all, t_out, y_out, tau_extra_all, qdd, effort, tau_act, tau_ext, cf_out) -> None:
    """Accelerations, efforts, generalised actuation and external torques at the output samples.

    ``tau_extra_all (N, n)`` is an additional generalised force (zeros on the compiled path).  At a
    break time the interval that starts there applies (zero-order hold is right-continuous).
    """
    lengths = model[0]
    n = lengths.shape[0]
    m = model[5].shape[0]
    n_br = brk.shape[0] - 1
    w = workspace(n, m)
    fv = w[10]
    for o in range(t_out.shape[0]):
        b = np.searchsorted(brk, t_out[o], side="right") - 1
        b = min(max(b, 0), n_br - 1)
        y = y_out[o]
        q = y[:n]
        qd = y[n:2 * n]
        set_efforts(y, model, w)
        ok = acceleration(q, qd, model, ext, pon_all[b], tau_extra_all[o], w, cf_out[o], qdd[o])
        if not ok:
            qdd[o, :] = np.nan
        for j in range(m):
            effort[o, j] = w[11][j]
        for i in range(n):
            fv[i] = 0.0
        actuation_forces(model, w, fv)
        for i in range(n):
            tau_act[o, i] = fv[i]
            fv[i] = tau_extra_all[o, i]
        external_forces(q, qd, lengths, ext, pon_all[b], w, fv, cf_out[o])
        for i in range(n):
            tau_ext[o, i] = fv[i]


@njit(**_JIT)
def forward_dynamics(q, qd, effort, model, ext, pon, tau_extra, qdd) -> bool:
    """Acceleration ``qdd (n,)`` at one state for given efforts (the model without the filter)."""
    n = q.shape[0]
    m = effort.shape[0]
    w = workspace(n, m)
    for j in range(m):
        w[11][j] = effort[j]
    cf = np.zeros((ext[0].shape[0] + ext[4].shape[0], 2))
    return acceleration(q, qd, model, ext, pon, tau_extra, w, cf, qdd)


@njit(**_JIT)
def mass_matrix(q, model, out) -> None:
    """Inertia ``B(q)`` into ``out (n, n)``."""
    n = q.shape[0]
    w = workspace(n, model[5].shape[0])
    kinematics(q, model[0], w)
    inertia(model[1], w)
    for i in range(n):
        for k in range(n):
            out[i, k] = w[9][i, k]


@njit(**_JIT)
def point_state(q, qd, model, seg, s, pos, vel, jac) -> None:
    """Position, velocity and Jacobian ``jac (2, n)`` of the backbone point ``(seg, s)``."""
    n = q.shape[0]
    w = workspace(n, model[5].shape[0])
    kinematics(q, model[0], w)
    point_jacobian(q, model[0], seg, s, w, pos, vel, qd)
    for i in range(2):
        for k in range(n):
            jac[i, k] = w[8][i, k]


@njit(**_JIT)
def rhs_eval(y, model, ext, pon, ucmd, tau_extra, dy) -> bool:
    """One right-hand side ``dy = f(y)`` with its own scratch space (for callers outside numba)."""
    n = model[0].shape[0]
    m = model[5].shape[0]
    w = workspace(n, m)
    cf = np.zeros((ext[0].shape[0] + ext[4].shape[0], 2))
    return rhs(y, model, ext, pon, ucmd, tau_extra, w, cf, dy)


@njit(**_JIT)
def full_jacobian(y, model, ext, pon, ucmd, tau_extra, out) -> None:
    """The whole ``(ny, ny)`` Jacobian ``df/dy`` as the integrator builds it."""
    n = model[0].shape[0]
    gamma = model[6]
    m = gamma.shape[0]
    w = workspace(n, m)
    cf = np.zeros((ext[0].shape[0] + ext[4].shape[0], 2))
    f0 = np.empty(2 * n + 2 * m)
    rhs(y, model, ext, pon, ucmd, tau_extra, w, cf, f0)
    aq = np.zeros((n, n))
    av = np.zeros((n, n))
    ax = np.zeros((n, m))
    jacobian(y, f0[n:2 * n], model, ext, pon, tau_extra, w, cf, aq, av, ax)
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
        g = gamma[j]
        if g > _GAMMA_ZERO:
            out[o1 + j, o1 + j] = -1.0 / g
            out[o2 + j, o1 + j] = 1.0 / g
            out[o2 + j, o2 + j] = -1.0 / g

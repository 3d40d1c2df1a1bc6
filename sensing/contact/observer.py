"""Contact-force observers: generalised-momentum residual (003) and quasi-static observer (000).

Both observers estimate the generalised external torque ``tau_ext`` [N m] acting on a planar PCC
arm from the measured configuration ``q`` (and, for the momentum observer, ``q'``) and the
actuator commands, with the identified model of ``params.toml``.  Each runs online (one
:meth:`~MomentumObserver.step` per sample, for a control loop) and offline
(:meth:`~MomentumObserver.run` over a whole recording); the two give the same numbers.

Momentum residual (De Luca, 003)
--------------------------------
With ``p = B(q) q'`` and ``B' = C + C^T``, the dynamics of 001 eq. (11),
``B q'' + (C + D) q' + G + K q = tau + tau_ext``, give

    ``p' = beta(q, q', e) + tau_ext``,   ``beta = tau(q, e) + C^T(q, q') q' - G(q) - K q - D q'``.

The residual ``r(t) = K_O [p(t) - p(0) - int_0^t (beta + r) ds]`` therefore obeys
``r' = K_O (tau_ext - r)``: a first-order low-pass of ``tau_ext`` with time constant ``1/K_O`` [s],
per segment, that needs no acceleration.  ``C^T q'`` is evaluated as ``dT/dq`` (``T`` the
kinetic energy, Lagrange's equation), never by forming ``C``.

The damping torque's integral is ``D (q(t) - q(0))``: the code differences ``y = p + D q`` and
integrates ``beta + D q'`` (the same residual in continuous time).  With estimated states this
matters: a causal state estimator's ``q'`` is noisier than the change of its ``q``, and
integrating ``D q'`` made that noise the largest, most correlated and least Gaussian part of the
free-motion residual (on 100-Hz mocap: lag-1 correlation 0.95 -> 0.7, and the rare excursions
after command steps that looked like contacts gone).

Quasi-static observer (Della Santina, 000)
------------------------------------------
For arms whose inertia is negligible, ``D q' = -K q - G(q) + A(q) u + tau_ext``.  000 integrates
``D qhat' = -K q - G + A u + tau_hat`` with the injection ``tau_hat = gamma D (q - qhat)``: the error
``e = q - qhat`` obeys ``D e' = tau_ext - gamma D e``, so ``tau_hat`` follows ``tau_ext`` through the
same first-order low-pass with time constant ``1/gamma`` and needs no velocity.  (000 prints the
injection as ``gamma D (qhat - q)``; with that sign the error equation is unstable for
``gamma > 0``, so the stable sign is used here.)  It is the momentum residual with ``p -> D q`` and
``beta -> tau - G - K q``, and the code shares everything but those two terms.

Discretisation
--------------
At the recording's sample times ``t_k`` both observers update

    ``r_k = a_k r_{k-1} + (1 - a_k) [(y_k - y_{k-1}) / h_k - (beta_k + beta_{k-1}) / 2]``,
    ``a_k = exp(-K_O h_k)``,  ``h_k = t_k - t_{k-1}``,

with ``y = p + D q`` (momentum; then ``beta`` leaves out ``- D q'``) or ``y = D q`` (quasi-static) and
``r_0 = 0``.  The bracket is the
average of ``tau_ext`` over the step (``y`` differenced exactly, ``beta`` integrated by the
trapezoidal rule) and the update is the exact response of ``r' = K_O (tau_ext - r)`` to that
average held over the step; it is the integral form above with the ``r`` integral evaluated
exactly, stable and free of ringing for any ``K_O h``, and works on uneven sample spacing.

Efforts
-------
Commands ``u`` become efforts ``e = alpha * x`` through the identified actuator model (dead time,
double pole ``1/(gamma s + 1)^2``, :mod:`sysid.identify.actuator`), with the exact discretisation of
:mod:`sysid.identify.actuator` advanced command change by command change (compiled; the tests check it
against :func:`sysid.identify.actuator.filter_commands` and the simulator).  Measured efforts can be given
instead (``effort=``).

The model terms are evaluated by compiled O(n) recursions (numba), checked in the tests against
:class:`sysid.model.planar.PlanarPCC`.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.params import ArmParams
from sysid.simulate import kernels as kern

__all__ = [
    "MomentumObserver",
    "QuasiStaticObserver",
    "ObserverResult",
    "actuator_efforts",
    "load_params",
    "model_terms",
    "terms_one",
]

_JIT = {"cache": True, "nogil": True}
_GAMMA_ZERO = 1e-12  # [s] an actuator time constant at or below this is a pass-through (sysid.identify.actuator)

# status codes of the compiled online step
_OK, _BAD_TIME, _NOT_FINITE = 0, 1, 2


# ============================================================================= compiled kernels
@njit(**_JIT)
def _terms_one(q, qd, e, seg, act, glob, quasi, y, b, wk) -> None:  # pragma: no cover - compiled
    """Observer terms at one sample into ``y (n,)`` and ``b (n,)``.

    Momentum (``quasi`` False): ``y = B(q) qd + D q``, ``b = tau(q, e) + C^T qd - G - K q``.
    Quasi-static: ``y = D q``, ``b = tau(q, e) - G - K q``.  ``wk (>= 9, n)`` is scratch space (rows 0..8).

    Chord ``j`` has length ``a_j = L_j S(q_j/2)`` and direction ``phi_j = theta_{j-1} + q_j/2``
    (``e_j``, normal ``n_j``); the mass of segment ``i`` sits at ``c_i = sum_j w_ij a_j e_j``
    (``w_ij = 1`` for ``j < i``, ``1/2`` for ``j = i``).  With ``u_j = a_j' qd_j e_j + a_j phid_j n_j``
    the mass velocities are ``v_i = sum_j w_ij u_j`` and, with ``W_j = sum_i mu_i w_ij v_i``,

    * ``p_k = sum_j W_j . d(a_j e_j)/dq_k``,
    * ``G_k = -sum_j (g sum_i mu_i w_ij) . d(a_j e_j)/dq_k``,
    * ``(C^T qd)_k = dT/dq_k = sum_j W_j . du_j/dq_k``,

    where ``d(a_j e_j)/dq_k = delta_jk a_j' e_j + rho_jk a_j n_j`` and
    ``du_j/dq_k = delta_jk (a_j'' qd_j e_j + a_j' phid_j n_j) + rho_jk (a_j' qd_j n_j - a_j phid_j e_j)``
    (``rho_jk = dphi_j/dq_k``: 1 for ``k < j``, 1/2 for ``k = j``).  Prefix and suffix sums make
    every term O(n).
    """
    n = q.shape[0]
    gx = glob[0]
    gy = glob[1]
    theta = 0.0
    thd = 0.0
    ux_sum = 0.0
    uy_sum = 0.0
    for j in range(n):
        x = 0.5 * q[j]
        cx = math.cos(x)
        sx = math.sin(x)
        s0, s1, s2 = kern.sinc3(x, sx, cx)
        length = seg[j, 0]
        a = length * s0
        a1 = 0.5 * length * s1
        a2 = 0.25 * length * s2
        phi = theta + x
        ce = math.cos(phi)
        se = math.sin(phi)
        phid = thd + 0.5 * qd[j]
        wk[0, j] = a
        wk[1, j] = a1
        wk[2, j] = a2
        wk[3, j] = ce
        wk[4, j] = se
        wk[5, j] = phid
        wk[6, j] = cx
        ux = a1 * qd[j] * ce - a * phid * se
        uy = a1 * qd[j] * se + a * phid * ce
        wk[7, j] = ux_sum + 0.5 * ux  # mass velocity v_j
        wk[8, j] = uy_sum + 0.5 * uy
        ux_sum += ux
        uy_sum += uy
        theta += q[j]
        thd += qd[j]
    w_sx = 0.0  # sum_{i > j} mu_i v_i
    w_sy = 0.0
    m_s = 0.0  # sum_{i > j} mu_i
    p_tail = 0.0  # sum_{j > k} W_j . a_j n_j
    g_tail = 0.0  # sum_{j > k} Mg_j g . a_j n_j
    h_tail = 0.0  # sum_{j > k} W_j . (a_j' qd_j n_j - a_j phid_j e_j)
    for j in range(n - 1, -1, -1):
        mu = seg[j, 1]
        a = wk[0, j]
        a1 = wk[1, j]
        a2 = wk[2, j]
        ce = wk[3, j]
        se = wk[4, j]
        phid = wk[5, j]
        wx = 0.5 * mu * wk[7, j] + w_sx
        wy = 0.5 * mu * wk[8, j] + w_sy
        mg = 0.5 * mu + m_s
        nx = -se
        ny = ce
        # d(a_j e_j)/dq_j = a_j' e_j + a_j n_j / 2
        dcx = a1 * ce + 0.5 * a * nx
        dcy = a1 * se + 0.5 * a * ny
        an_w = a * (nx * wx + ny * wy)
        an_g = mg * a * (nx * gx + ny * gy)
        hj = (a1 * qd[j] * nx - a * phid * ce) * wx + (a1 * qd[j] * ny - a * phid * se) * wy
        if quasi:
            y[j] = seg[j, 3] * q[j]
        else:
            y[j] = dcx * wx + dcy * wy + p_tail + seg[j, 3] * q[j]  # p + D q: the damping integrated exactly
        grav = -(mg * (dcx * gx + dcy * gy) + g_tail)
        b[j] = -grav - seg[j, 2] * q[j]
        if not quasi:
            ct = ((a2 * qd[j] * ce + a1 * phid * nx) * wx + (a2 * qd[j] * se + a1 * phid * ny) * wy
                  + 0.5 * hj + h_tail)
            b[j] += ct
        p_tail += an_w
        g_tail += an_g
        h_tail += hj
        w_sx += mu * wk[7, j]
        w_sy += mu * wk[8, j]
        m_s += mu
    # actuation (sysid.model.planar.PlanarPCC.actuation)
    m = act.shape[0]
    if glob[2] == 0.0:
        for j in range(m):
            b[j] += e[j]
    else:
        for j in range(m):
            ej = e[j]
            ae = abs(ej)
            r = act[j, 2]
            for i in range(int(act[j, 3])):
                b[i] += r * wk[6, i] * ej - wk[1, i] * ae


terms_one = _terms_one
"""The compiled observer terms at one sample (``y, b`` above), for filters built on the same model
(:mod:`sensing.contact.dobkf`)."""


@njit(**_JIT)
def _terms_batch(q, qd, e, seg, act, glob, quasi, y, b) -> None:  # pragma: no cover - compiled
    """:func:`_terms_one` over ``N`` samples: ``q, qd (N, n)``, ``e (N, m)`` into ``y, b (N, n)``."""
    n = q.shape[1]
    wk = np.zeros((10, n))
    for k in range(q.shape[0]):
        _terms_one(q[k], qd[k], e[k], seg, act, glob, quasi, y[k], b[k], wk)


@njit(inline="always", **_JIT)
def _update(r, y0, b0, y1, b1, h, gain, out) -> None:  # pragma: no cover - compiled
    """One residual step (module notes): ``out = a r + (1 - a) [(y1 - y0)/h - (b0 + b1)/2]``."""
    for i in range(r.shape[0]):
        a = math.exp(-gain[i] * h)
        c = -math.expm1(-gain[i] * h)
        out[i] = a * r[i] + c * ((y1[i] - y0[i]) / h - 0.5 * (b0[i] + b1[i]))


@njit(**_JIT)
def _residual_batch(t, y, b, gain, r) -> None:  # pragma: no cover - compiled
    """The residual recursion over a whole record into ``r (N, n)`` (``r[0] = 0``)."""
    n = y.shape[1]
    for i in range(n):
        r[0, i] = 0.0
    for k in range(1, t.shape[0]):
        _update(r[k - 1], y[k - 1], b[k - 1], y[k], b[k], t[k] - t[k - 1], gain, r[k])


@njit(inline="always", **_JIT)
def _filter_advance(x1, x2, v, gamma, h) -> None:  # pragma: no cover - compiled
    """Exact double-pole update over ``h`` [s] with the inputs ``v`` held (sysid.identify.actuator)."""
    for j in range(x1.shape[0]):
        g = gamma[j]
        if g <= _GAMMA_ZERO:
            x1[j] = v[j]
            x2[j] = v[j]
            continue
        r = h / g
        ex = math.exp(-r)
        d1 = x1[j] - v[j]
        d2 = x2[j] - v[j]
        x1[j] = v[j] + ex * d1
        x2[j] = v[j] + ex * (d2 + r * d1)


@njit(**_JIT)
def _filter_batch(t, ev_t, ev_j, ev_v, u0, gamma, gain, out) -> None:  # pragma: no cover - compiled
    """Efforts ``out (N, m)`` at the times ``t`` from command changes (sorted ``ev_t``; input ``ev_j``
    becomes ``ev_v``), the filters at rest at ``u0`` before the first: the online recursion, batched."""
    m = u0.shape[0]
    x1 = u0.copy()
    x2 = u0.copy()
    v = u0.copy()
    tc = t[0]
    if ev_t.shape[0] > 0 and ev_t[0] < tc:
        tc = ev_t[0]
    k_ev = 0
    for k in range(t.shape[0]):
        while k_ev < ev_t.shape[0] and ev_t[k_ev] <= t[k]:
            _filter_advance(x1, x2, v, gamma, ev_t[k_ev] - tc)
            tc = ev_t[k_ev]
            v[ev_j[k_ev]] = ev_v[k_ev]
            k_ev += 1
        _filter_advance(x1, x2, v, gamma, t[k] - tc)
        tc = t[k]
        for j in range(m):
            out[k, j] = gain[j] * (v[j] if gamma[j] <= _GAMMA_ZERO else x2[j])


@njit(**_JIT)
def _online_step(t, q, qd, effort_in, use_effort, ev_t, ev_j, ev_v, seg, act, glob, gain, quasi,
                 st, wk, out) -> int:  # pragma: no cover - compiled
    """One online update.  ``st`` = ``[t_prev, y (n), b (n), r (n), x1 (m), x2 (m), v (m), e (m)]``.

    Commands whose effect starts at ``ev_t`` (sorted, all in ``(t_prev, t]``) set input ``ev_j`` to
    ``ev_v``; the filter is advanced event by event, then sampled at ``t`` (a change at exactly
    ``t`` counts, as in :func:`sysid.identify.actuator.filter_commands`).  Returns a status code.
    """
    n = q.shape[0]
    m = act.shape[0]
    t_prev = st[0]
    if not t > t_prev:
        return _BAD_TIME
    for i in range(n):
        if not (math.isfinite(q[i]) and math.isfinite(qd[i])):
            return _NOT_FINITE
    o_y = 1
    o_b = 1 + n
    o_r = 1 + 2 * n
    o_x1 = 1 + 3 * n
    o_x2 = o_x1 + m
    o_v = o_x2 + m
    o_e = o_v + m
    x1 = st[o_x1:o_x2]
    x2 = st[o_x2:o_v]
    v = st[o_v:o_e]
    e = st[o_e:o_e + m]
    gamma = act[:, 1]
    if use_effort:
        for j in range(m):
            if not math.isfinite(effort_in[j]):
                return _NOT_FINITE
            e[j] = effort_in[j]
    else:
        tc = t_prev
        for k in range(ev_t.shape[0]):
            _filter_advance(x1, x2, v, gamma, ev_t[k] - tc)
            tc = ev_t[k]
            v[ev_j[k]] = ev_v[k]
        _filter_advance(x1, x2, v, gamma, t - tc)
        for j in range(m):
            xo = v[j] if gamma[j] <= _GAMMA_ZERO else x2[j]
            e[j] = act[j, 0] * xo
    y1 = wk[10]  # rows 0..8 are _terms_one's scratch
    b1 = wk[11]
    _terms_one(q, qd, e, seg, act, glob, quasi, y1, b1, wk)
    _update(st[o_r:o_r + n], st[o_y:o_y + n], st[o_b:o_b + n], y1, b1, t - t_prev, gain, out)
    for i in range(n):
        st[o_y + i] = y1[i]
        st[o_b + i] = b1[i]
        st[o_r + i] = out[i]
    st[0] = t
    return _OK


# ============================================================================= helpers
def load_params(params: ArmParams | str | Path) -> ArmParams:
    """An :class:`~sysid.model.params.ArmParams`, or the one read from a ``params.toml`` path.

    Raises
    ------
    FileFormatError
        The file does not exist or is not a softarm params file.
    ParameterError
        ``params`` is neither.
    """
    if isinstance(params, ArmParams):
        return params
    if isinstance(params, (str, Path)):
        return ArmParams.load(params)
    raise ParameterError(
        f"params: expected ArmParams or the path of a params.toml (from 'softarm fit'), got {type(params).__name__}"
    )


def _pack(params: ArmParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from sysid.simulate.integrator import pack_model

    seg, act, glob = pack_model(params)  # act[:, 1] holds the actuators' gamma [s]
    return np.ascontiguousarray(seg), np.ascontiguousarray(act), np.ascontiguousarray(glob)


def _command_events(params: ArmParams, t_u: Any, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated commands as change events ``(t_eff, actuator, value)`` (time order) and ``u[0]``."""
    m = params.n_actuators
    t_arr = np.ravel(as_array("t_u", t_u))
    u_arr = as_array("commands", u)
    if u_arr.ndim == 1 and m == 1:
        u_arr = u_arr[:, None]
    if u_arr.ndim != 2 or u_arr.shape[1] != m:
        raise ShapeError(
            f"commands: expected (M, {m}) values, one column per actuator of these params, got "
            f"{u_arr.shape}; were the params identified for another arm?"
        )
    if t_arr.size < 1 or u_arr.shape[0] != t_arr.size:
        raise ShapeError(f"commands: t_u (M,) and u (M, {m}) must share M >= 1, got {t_arr.shape}, {u_arr.shape}")
    if not np.all(np.isfinite(t_arr)) or np.any(np.diff(t_arr) <= 0):
        raise DataError("t_u: command times must be finite and strictly increasing [s]; sort and de-duplicate them")
    if not np.all(np.isfinite(u_arr)):
        raise DataError("commands hold NaN/inf; fill or cut the gap before observing")
    dead = params.actuation.dead_time
    ts, js, vs = [], [], []
    for j in range(m):
        k = np.flatnonzero(np.diff(u_arr[:, j]) != 0.0) + 1
        ts.append(t_arr[k] + float(dead[j]))
        js.append(np.full(k.size, j, dtype=np.int64))
        vs.append(u_arr[k, j])
    ev_t = np.concatenate(ts)
    order = np.argsort(ev_t, kind="stable")
    return (np.ascontiguousarray(ev_t[order]), np.ascontiguousarray(np.concatenate(js)[order]),
            np.ascontiguousarray(np.concatenate(vs)[order]), np.ascontiguousarray(u_arr[0], dtype=np.float64))


def actuator_efforts(params: ArmParams, t_s: Any, t_u_s: Any, u: Any) -> np.ndarray:
    """Actuator efforts ``e(t)`` from commands through the identified actuator model.

    The exact discretisation of :mod:`sysid.identify.actuator` (the same numbers as
    :func:`sysid.identify.actuator.filter_commands` times the gains; compiled, advanced command change by
    command change as the online observer does).

    Parameters
    ----------
    params
        Identified arm (``actuation.gain`` alpha, ``gamma``, ``dead_time``).
    t_s : (N,) [s]
        Times at which efforts are wanted, strictly increasing.
    t_u_s : (M,) [s]
        Command sample times (zero-order hold between them; held at ``u[0]`` before the first,
        the actuators at rest there).
    u : (M, m) [command unit]
        Commands.

    Returns
    -------
    (N, m) [N m] or [N]
        ``alpha_j * (u_j delayed by dead_time_j, filtered by 1/(gamma_j s + 1)^2)``.
    """
    t = np.ascontiguousarray(np.ravel(as_array("t", t_s)), dtype=np.float64)
    if t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DataError("t: sample times must be finite and strictly increasing [s]")
    ev_t, ev_j, ev_v, u0 = _command_events(params, t_u_s, u)
    out = np.empty((t.size, params.n_actuators))
    _filter_batch(t, ev_t, ev_j, ev_v, u0, np.ascontiguousarray(params.actuation.gamma),
                  np.ascontiguousarray(params.actuation.gain), out)
    return out


def model_terms(params: ArmParams, q: Any, qd: Any, effort: Any, *, quasi_static: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """The observer's model terms (compiled path), for a batch of samples.

    Parameters
    ----------
    params
        The arm.
    q, qd : (N, n) [rad], [rad/s]
        Configuration and rates (``qd`` unused when ``quasi_static``).
    effort : (N, m)
        Actuator efforts [N m] or [N].
    quasi_static
        False: ``y = B(q) qd + D q`` [N m s] and ``beta = tau + C^T qd - G - K q`` [N m] (the
        damping integrated through ``q``, module notes); True: ``y = D q`` [N m s] and
        ``beta = tau - G - K q`` [N m].

    Returns
    -------
    y, beta : (N, n) each
    """
    seg, act, glob = _pack(params)
    n, m = params.n_segments, params.n_actuators
    q = np.ascontiguousarray(as_array("q", q, (None, n)), dtype=np.float64)
    qd = np.ascontiguousarray(as_array("qd", qd, (None, n)), dtype=np.float64)
    e = np.ascontiguousarray(as_array("effort", effort, (None, m)), dtype=np.float64)
    if not (q.shape == qd.shape and q.ndim == 2 and e.shape == (q.shape[0], m)):
        raise ShapeError(f"q, qd (N, {n}) and effort (N, {m}) must share N; got {q.shape}, {qd.shape}, {e.shape}")
    y = np.empty_like(q)
    b = np.empty_like(q)
    _terms_batch(q, qd, e, seg, act, glob, bool(quasi_static), y, b)
    return y, b


@dataclass(frozen=True, eq=False)
class ObserverResult:
    """Result of an offline observer run.

    Attributes
    ----------
    t : (N,) [s]
        Sample times.
    tau_ext : (N, n) [N m]
        Estimated generalised external torque (the residual ``r``), 0 at ``t[0]``.
    effort : (N, m) [N m] or [N]
        Actuator efforts used.
    y : (N, n) [N m s]
        The differenced quantity: momentum plus damping ``B q' + D q`` or ``D q`` (quasi-static).
    beta : (N, n) [N m]
        The model's generalised force without the external one and without the damping
        (which ``y`` holds).
    kind : str
        ``"momentum"`` or ``"quasi-static"``.
    gain : (n,) [1/s]
        ``K_O`` (or ``gamma``) per segment.
    """

    t: np.ndarray
    tau_ext: np.ndarray
    effort: np.ndarray
    y: np.ndarray
    beta: np.ndarray
    kind: str
    gain: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        """Number of segments ``n``."""
        return int(self.tau_ext.shape[1])


# ============================================================================= observers
class _ResidualObserver:
    """Shared machinery of the two observers (see the module notes)."""

    _quasi = False
    kind = ""

    def __init__(self, params: ArmParams | str | Path, gain: float | Any = 30.0) -> None:
        p = load_params(params)
        self.params = p
        self.n = p.n_segments
        self.m = p.n_actuators
        try:
            g = np.broadcast_to(np.asarray(gain, dtype=np.float64), (self.n,)).copy()
        except (TypeError, ValueError) as err:
            raise ParameterError(
                f"observer gain: expected one value or {self.n} values [1/s], got {gain!r}"
            ) from err
        if not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ParameterError(f"observer gain: must be finite and > 0 [1/s], got {gain!r}")
        self.gain = g
        self._seg, self._act, self._glob = _pack(p)
        self._st: np.ndarray | None = None
        self._wk = np.zeros((12, self.n))
        self._pending: list[tuple[float, int, int, float]] = []
        self._seq = 0
        self._last_u = np.zeros(self.m)
        self._last_tu = -math.inf
        self._no_ev = (np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0))
        self._no_effort = np.zeros(self.m)
        self._zeros_n = np.zeros(self.n)

    # ----------------------------------------------------------------- validation
    def _vec(self, name: str, a: Any, width: int) -> np.ndarray:
        arr = np.ascontiguousarray(a, dtype=np.float64)
        if arr.shape != (width,):
            if arr.ndim == 0 and width == 1:
                return arr.reshape(1)
            hint = "; were the params identified for another arm?" if arr.ndim == 1 else ""
            raise ShapeError(f"observer: {name} must be ({width},) for these params, got {arr.shape}{hint}")
        return arr

    def _series(self, t: Any, q: Any, qd: Any | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        t = np.ascontiguousarray(as_array("t", t), dtype=np.float64).ravel()
        q = np.ascontiguousarray(as_array("q", q), dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != n:
            raise ShapeError(
                f"observer: q must be (N, {n}) for these params ({n} segments), got {q.shape}; "
                "were the params identified for another arm?"
            )
        if qd is None:
            qd = np.zeros_like(q)
        else:
            qd = np.ascontiguousarray(as_array("qd", qd), dtype=np.float64)
            if qd.shape != q.shape:
                raise ShapeError(f"observer: qd must have the shape of q {q.shape}, got {qd.shape}")
        if t.shape != (q.shape[0],):
            raise ShapeError(f"observer: t must be ({q.shape[0]},) like q, got {t.shape}")
        if t.size < 2:
            raise DataError("observer: needs at least 2 samples")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise DataError("observer: t must be finite and strictly increasing [s]; sort and de-duplicate samples")
        for name, a in (("q", q), ("qd", qd)):
            if not np.all(np.isfinite(a)):
                k = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
                raise DataError(
                    f"observer: {name} holds NaN/inf (first at t={t[k]:.6g} s); bridge or cut gaps "
                    "before observing (sensing.mocap.estimate.bridge_gaps / split_at_gaps)"
                )
        return t, q, qd

    # ----------------------------------------------------------------- offline
    def _run(self, t: Any, q: Any, qd: Any | None, t_u: Any, u: Any, effort: Any) -> ObserverResult:
        t, q, qd = self._series(t, q, qd)
        if effort is not None:
            if t_u is not None or u is not None:
                raise ParameterError("observer: give either commands (t_u, u) or effort=, not both")
            e = np.ascontiguousarray(as_array("effort", effort), dtype=np.float64)
            if e.ndim == 1 and self.m == 1:
                e = e[:, None]
            if e.shape != (t.size, self.m):
                raise ShapeError(f"observer: effort must be (N={t.size}, {self.m}), got {e.shape}")
            source = "effort"
        else:
            if t_u is None or u is None:
                raise DataError(
                    "observer: no actuator commands; pass t_u and u (the command channels "
                    "command/<i> of the recording) or measured efforts with effort="
                )
            e = np.ascontiguousarray(actuator_efforts(self.params, t, t_u, u))
            source = "commands"
        if not np.all(np.isfinite(e)):
            raise DataError("observer: efforts hold NaN/inf; check the command channels for gaps")
        y = np.empty_like(q)
        b = np.empty_like(q)
        _terms_batch(q, qd, e, self._seg, self._act, self._glob, self._quasi, y, b)
        r = np.empty_like(q)
        _residual_batch(t, y, b, self.gain, r)
        return ObserverResult(t=t, tau_ext=r, effort=e, y=y, beta=b, kind=self.kind, gain=self.gain.copy(),
                              settings={"gain_per_s": self.gain.tolist(), "efforts_from": source})

    # ----------------------------------------------------------------- online
    def _reset(self, t0: float, q0: Any, qd0: Any | None, u0: Any | None, effort0: Any | None) -> None:
        n, m = self.n, self.m
        q0 = self._vec("q0", q0, n)
        qd0 = np.zeros(n) if qd0 is None else self._vec("qd0", qd0, n)
        if effort0 is not None:
            if u0 is not None:
                raise ParameterError("observer.reset: give either u0 or effort0, not both")
            e0 = self._vec("effort0", effort0, m)
            x0 = np.zeros(m)
        else:
            if u0 is None:
                raise DataError("observer.reset: needs the command u0 held at t0 (or measured effort0)")
            x0 = self._vec("u0", u0, m)
            e0 = self.params.actuation.gain * x0
        for name, a in (("q0", q0), ("qd0", qd0), ("u0/effort0", np.r_[x0, e0])):
            if not np.all(np.isfinite(a)):
                raise DataError(f"observer.reset: {name} holds NaN/inf")
        if not math.isfinite(float(t0)):
            raise DataError(f"observer.reset: t0 must be finite, got {t0!r}")
        y0 = np.empty(n)
        b0 = np.empty(n)
        _terms_one(q0, qd0, np.ascontiguousarray(e0), self._seg, self._act, self._glob, self._quasi, y0, b0, self._wk)
        self._st = np.concatenate([[float(t0)], y0, b0, np.zeros(n), x0, x0, x0, e0])
        self._pending = []
        self._seq = 0
        self._last_u = x0.copy()
        self._last_tu = float(t0)

    def push_command(self, t_u: float, u: Any) -> None:
        """Queue a command issued at ``t_u`` [s] (held until the next one), before the step that passes it.

        Commands must come in time order; one whose effect (``t_u`` + dead time) lies before the
        observer's last step raises :class:`~sysid.errors.DataError`.
        """
        if self._st is None:
            raise DataError("observer: call reset(...) before push_command()")
        tu = float(t_u)
        uu = self._vec("u", u, self.m)
        if not np.all(np.isfinite(uu)) or not math.isfinite(tu):
            raise DataError(f"observer: command at t_u={t_u!r} holds NaN/inf")
        if tu < self._last_tu:
            raise DataError(f"observer: commands must come in time order, got t_u={tu} after {self._last_tu}")
        dead = self.params.actuation.dead_time
        for j in np.flatnonzero(uu != self._last_u):
            t_eff = tu + float(dead[j])
            if t_eff < self._st[0]:
                raise DataError(
                    f"observer: command at t_u={tu} s takes effect at {t_eff} s, before the last step "
                    f"({self._st[0]} s); push commands before the step that passes them"
                )
            heapq.heappush(self._pending, (t_eff, self._seq, int(j), float(uu[j])))
            self._seq += 1
        self._last_u = uu.copy()
        self._last_tu = tu

    def _step(self, t: float, q: Any, qd: Any | None, u: Any | None, effort: Any | None) -> np.ndarray:
        if self._st is None:
            raise DataError("observer: call reset(...) before step()")
        t = float(t)
        if u is not None:
            self.push_command(t, u)
        q = self._vec("q", q, self.n)
        qd = self._zeros_n if qd is None else self._vec("qd", qd, self.n)
        if effort is not None:
            e_in = self._vec("effort", effort, self.m)
            ev = self._no_ev
            use_e = True
        else:
            e_in = self._no_effort
            use_e = False
            pend = self._pending
            if pend and pend[0][0] <= t:
                due = []
                while pend and pend[0][0] <= t:
                    due.append(heapq.heappop(pend))
                ev = (np.array([d[0] for d in due]), np.array([d[2] for d in due], dtype=np.int64),
                      np.array([d[3] for d in due]))
            else:
                ev = self._no_ev
        out = np.empty(self.n)
        status = _online_step(t, q, qd, e_in, use_e, ev[0], ev[1], ev[2], self._seg, self._act, self._glob,
                              self.gain, self._quasi, self._st, self._wk, out)
        if status == _BAD_TIME:
            raise DataError(f"observer: time must increase, got t={t} after {self._st[0]}")
        if status == _NOT_FINITE:
            raise DataError(f"observer: sample at t={t} holds NaN/inf; skip it or bridge the gap")
        return out

    @property
    def time(self) -> float:
        """Time of the last update [s] (NaN before :meth:`reset`)."""
        return float("nan") if self._st is None else float(self._st[0])

    @property
    def effort(self) -> np.ndarray:
        """Efforts used at the last update ``(m,)`` [N m] or [N]."""
        if self._st is None:
            raise DataError("observer: call reset(...) first")
        return self._st[-self.m:].copy()


class MomentumObserver(_ResidualObserver):
    """Generalised-momentum residual observer (003).

    Parameters
    ----------
    params
        Identified :class:`~sysid.model.params.ArmParams` or the path of its ``params.toml``.
    gain
        ``K_O`` [1/s], one value or ``(n,)``: the residual follows ``tau_ext`` with time constant
        ``1/K_O`` (default 30 1/s: 33 ms; higher reacts faster and passes more sensor noise).

    Examples
    --------
    >>> import numpy as np
    >>> from sysid.model.params import arm_001
    >>> obs = MomentumObserver(arm_001(), gain=30.0)
    >>> t = np.arange(5) * 0.01
    >>> q = np.zeros((5, 5)); qd = np.zeros((5, 5))
    >>> res = obs.run(t, q, qd, t_u=[0.0], u=np.zeros((1, 5)))
    >>> float(np.abs(res.tau_ext).max())
    0.0
    >>> obs.reset(0.0, q[0], qd[0], u0=np.zeros(5))
    >>> obs.step(0.01, q[1], qd[1]).shape
    (5,)
    """

    kind = "momentum"
    _quasi = False

    def run(self, t: Any, q: Any, qd: Any, t_u: Any = None, u: Any = None, *, effort: Any = None) -> ObserverResult:
        """Offline run over a whole record.

        Parameters
        ----------
        t : (N,) [s]
            Sample times, strictly increasing (uneven spacing allowed).
        q, qd : (N, n) [rad], [rad/s]
            Configuration and rates.
        t_u : (M,) [s], u : (M, m) [command unit]
            Commands (zero-order held; before ``t_u[0]`` held at ``u[0]``, actuators at rest there).
        effort : (N, m), optional
            Measured efforts [N m] or [N] instead of commands.

        Returns
        -------
        ObserverResult
        """
        return self._run(t, q, qd, t_u, u, effort)

    def reset(self, t0: float, q0: Any, qd0: Any, u0: Any = None, *, effort0: Any = None) -> None:
        """Start the online observer at ``t0`` [s] from ``(q0, qd0)`` with the actuators at rest at ``u0``."""
        self._reset(t0, q0, qd0, u0, effort0)

    def step(self, t: float, q: Any, qd: Any, u: Any = None, *, effort: Any = None) -> np.ndarray:
        """Advance to ``t`` [s] with a new sample; returns ``tau_ext`` estimate ``(n,)`` [N m].

        ``u`` (optional) is a command issued at ``t`` (shorthand for :meth:`push_command`);
        ``effort`` uses measured efforts for this sample instead of the actuator model.
        """
        return self._step(t, q, qd, u, effort)


class QuasiStaticObserver(_ResidualObserver):
    """Quasi-static external-torque observer of 000 (no velocity needed).

    Parameters
    ----------
    params
        Identified :class:`~sysid.model.params.ArmParams` (damping > 0 on every segment) or its path.
    gain
        ``gamma`` [1/s], one value or ``(n,)``: the estimate follows ``tau_ext`` with time constant
        ``1/gamma`` (default 30 1/s).
    """

    kind = "quasi-static"
    _quasi = True

    def __init__(self, params: ArmParams | str | Path, gain: float | Any = 30.0) -> None:
        super().__init__(params, gain)
        if np.any(self.params.damping <= 0):
            raise ParameterError(
                "quasi-static observer needs damping > 0 on every segment (D q' balances the forces); "
                "use MomentumObserver for this arm"
            )

    def run(self, t: Any, q: Any, t_u: Any = None, u: Any = None, *, effort: Any = None) -> ObserverResult:
        """Offline run; ``t (N,)`` [s], ``q (N, n)`` [rad], commands or ``effort`` as for the momentum observer."""
        return self._run(t, q, None, t_u, u, effort)

    def reset(self, t0: float, q0: Any, u0: Any = None, *, effort0: Any = None) -> None:
        """Start at ``t0`` [s] from ``q0`` with the actuators at rest at ``u0``."""
        self._reset(t0, q0, None, u0, effort0)

    def step(self, t: float, q: Any, u: Any = None, *, effort: Any = None) -> np.ndarray:
        """Advance to ``t`` [s]; returns ``tau_ext`` estimate ``(n,)`` [N m]."""
        return self._step(t, q, None, u, effort)

"""Disturbance-observer Kalman filter: configuration and external torque from one model-based filter.

The momentum observer of :mod:`sensing.contact.observer` needs ``q, q'`` from a state estimator
that knows nothing of the arm (a white-jerk Kalman filter per coordinate): on 100-Hz mocap that
estimate is noisy and late, and the observer's low-pass adds its own lag.  This filter instead
uses the identified arm as its process model and the external generalised torque as an augmented
random-walk state, so the residual and the state come from one filter.

Model
-----
The arms softarm identifies are overdamped: the slow poles lie at ``K/D`` ~ 5-10 rad/s and the
inertial ones far above the mocap rate (001's arm: beyond 300 rad/s), though at a force edge the
inertia still shows for a few tens of milliseconds (the limit of the quasi-static observer, which
its tests check).  The process model is the quasi-static dynamics of 000,
``D q' = tau(q, e) - G(q) - K q + w``, with ``w`` the external torque [N m]:

    ``q_{k+1} = a q_k + phi D^-1 (c(q_k, e) + w_k) + noise``,  ``w_{k+1} = w_k + noise``,

with ``c = tau - G`` (the efforts ``e`` from the identified actuator model, averaged over the
step), ``a = exp(-K h / D)`` and ``phi = (1 - a) D / K`` per segment (the linear part integrated
exactly over the step ``h``).  The inertia left out, and any error of the fitted parameters, enter
as process noise on ``q`` (``q_rate``, [rad/sqrt(s)]); ``w`` is a random walk of intensity
``(w_rate K_j)^2`` [N^2 m^2/s] per segment (``w_rate`` [rad/sqrt(s)]: a torque change measured in
the curvature it would hold against the stiffness).  The measurement is the configuration from
the frames, ``z_k = q_k + v_k``, ``v ~ N(0, R)`` with ``R`` the full covariance of the measurement
noise (:func:`measurement_covariance`; neighbouring curvatures share a frame, so their noises
correlate).  A dropped frame is a prediction without an update, so the filter runs through gaps.

The covariance update is the extended Kalman filter's: ``dc/dq`` by forward differences at every
step.  :func:`dob_filter` also keeps what the fixed-interval (Rauch-Tung-Striebel) smoother needs:
:func:`dob_smooth` gives the smoothed torque used for the plateau and peak forces an event reports
once it has ended (an offline re-estimate; the online flag stays causal).

Outputs per sample: the filtered ``q`` and ``w`` (the residual the contact detector reads), the
model's ``q' = D^-1 (c + w - K q)``, the innovations ``z - q_pred`` and their covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from sensing.contact.observer import terms_one
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = ["DobResult", "dob_filter", "dob_smooth", "measurement_covariance", "Q_RATE", "W_RATE"]

_JIT = {"cache": True, "nogil": True}

W_RATE = 0.1
"""Default random-walk intensity of the external torque, per unit stiffness [rad/sqrt(s)]."""

Q_RATE = 0.01
"""Default process noise on the configuration (inertia and parameter error) [rad/sqrt(s)]."""

_FD = 1e-6  # [rad] forward-difference step of dc/dq


# ============================================================================= compiled filter
@njit(**_JIT)
def _c_terms(q, e, seg, act, glob, zero, yb, b, wk, out) -> None:  # pragma: no cover - compiled
    """``c = tau(q, e) - G(q)`` into ``out`` (the quasi-static terms plus ``K q``)."""
    terms_one(q, zero, e, seg, act, glob, True, yb, b, wk)
    for i in range(q.shape[0]):
        out[i] = b[i] + seg[i, 2] * q[i]


@njit(**_JIT)
def _filter(t, z, e, seg, act, glob, rmat, qq, qw, x0, p0, xf, pf, xp, pp, fm, nu, sn) -> int:  # pragma: no cover
    """The filter over a record (module notes); returns the number of updates.

    ``t (N,)``, ``z (N, n)`` (NaN rows: no measurement), ``e (N, m)``; ``rmat (n, n)``;
    ``qq, qw (n,)`` noise intensities; ``x0 (2n,)``, ``p0 (2n, 2n)``.  Writes the filtered and
    predicted states and covariances ``xf, xp (N, 2n)``, ``pf, pp (N, 2n, 2n)``, the transition
    matrices ``fm (N, 2n, 2n)`` (``fm[k]`` takes step ``k-1`` to ``k``), the innovations ``nu (N, n)``
    and their covariances ``sn (N, n, n)`` (NaN without a measurement).
    """
    n = seg.shape[0]
    m = e.shape[1]
    nx = 2 * n
    zero = np.zeros(n)
    yb = np.empty(n)
    b = np.empty(n)
    wk = np.zeros((12, n))
    c0 = np.empty(n)
    c1 = np.empty(n)
    qpert = np.empty(n)
    eavg = np.empty(m)
    x = x0.copy()
    p = p0.copy()
    f = np.eye(nx)
    s = np.empty((n, n))
    kg = np.empty((nx, n))
    v = np.empty(n)
    n_upd = 0
    for k in range(t.shape[0]):
        if k > 0:
            h = t[k] - t[k - 1]
            for j in range(m):
                eavg[j] = 0.5 * (e[k - 1, j] + e[k, j])
            q = x[:n].copy()
            _c_terms(q, eavg, seg, act, glob, zero, yb, b, wk, c0)
            for i in range(nx):
                for jj in range(nx):
                    f[i, jj] = 0.0
            for i in range(n):
                lam = seg[i, 2] / seg[i, 3]
                a = math.exp(-lam * h)
                phi = -math.expm1(-lam * h) / lam if lam > 1e-12 else h
                g = phi / seg[i, 3]
                x[i] = a * q[i] + g * (c0[i] + x[n + i])
                f[i, i] = a
                f[i, n + i] = g
                f[n + i, n + i] = 1.0
            for jj in range(n):  # dc/dq by forward differences
                for i in range(n):
                    qpert[i] = q[i]
                qpert[jj] += _FD
                _c_terms(qpert, eavg, seg, act, glob, zero, yb, b, wk, c1)
                for i in range(n):
                    f[i, jj] += phi_of(seg, i, h) / seg[i, 3] * (c1[i] - c0[i]) / _FD
            p = f @ p @ f.T
            for i in range(n):
                p[i, i] += qq[i] * h
                p[n + i, n + i] += qw[i] * h
        for i in range(nx):
            xp[k, i] = x[i]
            for jj in range(nx):
                pp[k, i, jj] = p[i, jj]
                fm[k, i, jj] = f[i, jj]
        ok = True
        for i in range(n):
            if not math.isfinite(z[k, i]):
                ok = False
        if ok:
            for i in range(n):
                v[i] = z[k, i] - x[i]
                for jj in range(n):
                    s[i, jj] = p[i, jj] + rmat[i, jj]
            sinv = np.linalg.inv(s)
            kg[:, :] = np.ascontiguousarray(p[:, :n]) @ sinv
            x += kg @ v
            p = p - kg @ s @ kg.T
            p = 0.5 * (p + p.T)
            n_upd += 1
            for i in range(n):
                nu[k, i] = v[i]
                for jj in range(n):
                    sn[k, i, jj] = s[i, jj]
        else:
            for i in range(n):
                nu[k, i] = np.nan
                for jj in range(n):
                    sn[k, i, jj] = np.nan
        for i in range(nx):
            xf[k, i] = x[i]
            for jj in range(nx):
                pf[k, i, jj] = p[i, jj]
    return n_upd


@njit(inline="always", **_JIT)
def phi_of(seg, i, h) -> float:  # pragma: no cover - compiled
    """``phi = (1 - exp(-K h / D)) D / K`` of segment ``i`` [s]."""
    lam = seg[i, 2] / seg[i, 3]
    return -math.expm1(-lam * h) / lam if lam > 1e-12 else h


@njit(**_JIT)
def _smooth(xf, pf, xp, pp, fm, xs) -> None:  # pragma: no cover - compiled
    """Rauch-Tung-Striebel means ``xs (N, 2n)`` from the filter's stored passes."""
    n_t = xf.shape[0]
    xs[n_t - 1] = xf[n_t - 1]
    for k in range(n_t - 2, -1, -1):
        gain = pf[k] @ fm[k + 1].T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + gain @ (xs[k + 1] - xp[k + 1])


# ============================================================================= public
def measurement_covariance(z: Any) -> np.ndarray:
    """Full measurement-noise covariance ``(n, n)`` of evenly sampled ``z (N, n)`` (NaN: dropped).

    Every run of four consecutive valid samples gives the third difference
    ``(-z_0 + 3 z_1 - 3 z_2 + z_3) / sqrt(20)``, which cancels any quadratic in time and has the
    covariance of the noise for white noise (the diagonal is
    :func:`sensing.mocap.estimate.measurement_variance` on even stamps); the covariance is their
    mean outer product after dropping runs beyond 5 median absolute deviations (command steps).

    Raises
    ------
    DataError
        Fewer than 20 runs of four valid samples.
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2:
        raise ShapeError(f"measurement_covariance: z must be (N, n), got {z.shape}")
    ok = np.all(np.isfinite(z), axis=1)
    run = ok[:-3] & ok[1:-2] & ok[2:-1] & ok[3:]
    if int(run.sum()) < 20:
        raise DataError(f"measurement_covariance: {int(run.sum())} runs of four valid samples; need 20 or more "
                        "(a longer record or fewer dropped frames)")
    d3 = (-z[:-3] + 3 * z[1:-2] - 3 * z[2:-1] + z[3:])[run] / math.sqrt(20.0)
    mad = np.median(np.abs(d3), axis=0) / 0.6745
    keep = np.all(np.abs(d3) <= 5.0 * np.maximum(mad, 1e-300), axis=1)
    d3 = d3[keep] if keep.sum() >= 20 else d3
    cov = d3.T @ d3 / d3.shape[0]
    return 0.5 * (cov + cov.T)


@dataclass(frozen=True, eq=False)
class DobResult:
    """Result of :func:`dob_filter`.

    Attributes
    ----------
    t : (N,) [s]
    q : (N, n) [rad]
        Filtered configuration.
    qd : (N, n) [rad/s]
        The model's rate at the filtered state, ``D^-1 (c + w - K q)``.
    tau_ext : (N, n) [N m]
        Filtered external torque ``w`` (the residual).
    effort : (N, m)
        Efforts used.
    innovation : (N, n) [rad]
        ``z - q_pred`` (NaN where no frame).
    innovation_cov : (N, n, n) [rad^2]
        Their covariance ``S`` (NaN where no frame).
    measurement_cov : (n, n) [rad^2]
    settings : dict
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau_ext: np.ndarray
    effort: np.ndarray
    innovation: np.ndarray
    innovation_cov: np.ndarray
    measurement_cov: np.ndarray
    settings: dict[str, Any]
    passes: tuple[np.ndarray, ...]

    def smoothed_torque(self) -> np.ndarray:
        """The fixed-interval smoothed external torque ``(N, n)`` [N m] (:func:`dob_smooth`)."""
        return dob_smooth(self)


def dob_filter(params: ArmParams, t: Any, z: Any, effort: Any, *, measurement_cov: Any = None,
               w_rate: float | None = None, q_rate: float | None = None) -> DobResult:
    """Run the disturbance-observer Kalman filter over a record (module notes).

    Parameters
    ----------
    params
        The identified arm.
    t : (N,) [s]
        Sample times, strictly increasing (evenly spaced in practice; any spacing works).
    z : (N, n) [rad]
        Measured configuration; a row with NaN is a dropped frame (prediction only).
    effort : (N, m)
        Actuator efforts at ``t`` (:func:`sensing.contact.observer.actuator_efforts`).
    measurement_cov : (n, n) or (n,), optional
        Measurement-noise covariance [rad^2] (a vector: a diagonal); by default
        :func:`measurement_covariance` of ``z``.
    w_rate, q_rate : [rad/sqrt(s)]
        Process noise of the torque (per unit stiffness) and of the configuration; default
        :data:`W_RATE`, :data:`Q_RATE`.

    Returns
    -------
    DobResult
    """
    p = params
    n, m = p.n_segments, p.n_actuators
    w_rate = W_RATE if w_rate is None else float(w_rate)
    q_rate = Q_RATE if q_rate is None else float(q_rate)
    t = np.ascontiguousarray(np.ravel(as_array("t", t)), dtype=np.float64)
    z = np.ascontiguousarray(as_array("z", z), dtype=np.float64)
    e = np.ascontiguousarray(as_array("effort", effort), dtype=np.float64)
    if z.ndim != 2 or z.shape != (t.size, n) or e.shape != (t.size, m):
        raise ShapeError(f"dob_filter: t (N,), z (N, {n}) and effort (N, {m}) must agree; got {t.shape}, "
                         f"{z.shape}, {e.shape}; use the params identified for this arm")
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DataError("dob_filter: t must hold 2 or more finite, strictly increasing times [s]")
    if not np.all(np.isfinite(e)):
        raise DataError("dob_filter: efforts hold NaN/inf; check the command channels for gaps")
    for name, v in (("w_rate", w_rate), ("q_rate", q_rate)):
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(f"{name}: expected a finite value > 0 [rad/sqrt(s)], got {v!r}")
    if np.any(p.damping <= 0) or np.any(p.stiffness <= 0):
        raise ParameterError("dob_filter: needs positive stiffness and damping per segment; refit the arm")
    if measurement_cov is None:
        rmat = measurement_covariance(z)
    else:
        rm = np.asarray(measurement_cov, dtype=np.float64)
        rmat = np.diag(rm) if rm.ndim == 1 else rm
        if rmat.shape != (n, n) or not np.all(np.isfinite(rmat)):
            raise ShapeError(f"measurement_cov: expected ({n},) or ({n}, {n}) finite values [rad^2], got {rm.shape}")
    from sysid.simulate.integrator import pack_model

    seg, act, glob = (np.ascontiguousarray(a, dtype=np.float64) for a in pack_model(p))
    first = np.flatnonzero(np.all(np.isfinite(z), axis=1))
    if first.size < 2:
        raise DataError("dob_filter: fewer than 2 frames with every curvature measured")
    x0 = np.zeros(2 * n)
    x0[:n] = z[first[0]]
    k_j = np.asarray(p.stiffness, dtype=np.float64)
    qw = (float(w_rate) * k_j) ** 2
    qq = np.full(n, float(q_rate) ** 2)
    p0 = np.zeros((2 * n, 2 * n))
    p0[:n, :n] = rmat + np.diag(qq)
    p0[n:, n:] = np.diag(qw * 1.0)  # one second of random walk: the torque at the start is not known
    n_t = t.size
    xf = np.empty((n_t, 2 * n))
    xp = np.empty((n_t, 2 * n))
    pf = np.empty((n_t, 2 * n, 2 * n))
    pp = np.empty((n_t, 2 * n, 2 * n))
    fm = np.empty((n_t, 2 * n, 2 * n))
    nu = np.empty((n_t, n))
    sn = np.empty((n_t, n, n))
    _filter(t, z, e, seg, act, glob, np.ascontiguousarray(rmat), qq, qw, x0, p0, xf, pf, xp, pp, fm, nu, sn)
    q, w = xf[:, :n], xf[:, n:]
    from sensing.contact.observer import model_terms

    _, b = model_terms(p, q, np.zeros_like(q), e, quasi_static=True)
    qd = (b + w) / np.asarray(p.damping, dtype=np.float64)
    settings = {"w_rate": float(w_rate), "q_rate": float(q_rate),
                "measurement_sd_rad": np.sqrt(np.diag(rmat)).tolist()}
    return DobResult(t=t, q=np.ascontiguousarray(q), qd=qd, tau_ext=np.ascontiguousarray(w), effort=e, innovation=nu,
                     innovation_cov=sn, measurement_cov=rmat, settings=settings, passes=(xf, pf, xp, pp, fm))


def dob_smooth(result: DobResult) -> np.ndarray:
    """The Rauch-Tung-Striebel smoothed external torque ``(N, n)`` [N m] of a :func:`dob_filter` run.

    Each sample's estimate uses the whole record (past and future frames): the re-estimate of an
    event's plateau and peak once it is over, not an online output.
    """
    xf, pf, xp, pp, fm = result.passes
    xs = np.empty_like(xf)
    _smooth(xf, pf, xp, pp, fm, xs)
    n = result.q.shape[1]
    return xs[:, n:].copy()

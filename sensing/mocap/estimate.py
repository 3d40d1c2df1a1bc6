"""State estimation: q, q̇, q̈ with variances, gaps, clock offsets, and ready experiments.

Estimators
----------
* :func:`kalman_states` -- a Kalman filter per coordinate on the state ``(q, q̇, q̈)``, causal
  (``smooth=False``) or followed by the Rauch-Tung-Striebel smoother (offline).  Two process
  models: ``"white_jerk"`` (continuous white noise of intensity ``s`` [unit^2/s^5] on the third
  derivative, discretised exactly) and ``"constant_acceleration"`` (discrete white noise of
  variance ``s`` [unit^2/s^4] on the acceleration increments, filterpy's
  ``Q_discrete_white_noise(dim=3)``).  Samples may be unevenly spaced; missing samples (NaN) are
  predicted through.  The measurement variance is estimated from third divided differences (any
  stamp spacing: jittered stamps, dropped samples) and the
  process intensity by maximising the innovation likelihood, unless given.  The implementation is
  vectorised over coordinates and checked against ``filterpy`` in the tests.
* :func:`savgol_states` -- Savitzky-Golay smoothing and differentiation (uniform samples, no
  gaps); its variances are the noise-only propagation of the measurement variance through the
  filter's weights (bias from the polynomial fit is not included).

Gaps and clocks
---------------
:func:`find_gaps`, :func:`split_at_gaps` and :func:`bridge_gaps` deal with occlusions: gaps up to
``max_bridge_s`` are bridged (and flagged), longer ones split the experiment.
The default :data:`DEFAULT_MAX_BRIDGE_S` (0.2 s) bridges mocap dropouts of up to ~150 ms at 100 Hz;
the smoother predicts through them (``q_var`` grows towards the gap's middle).  Each split and each
piece dropped (< ``min_duration_s``) warns once and is listed in ``source["occlusions"]``; a piece
after a split has ``source["initial_state"] = "measured"`` (it starts mid-motion, not at rest).
:func:`clock_offset` estimates the offset between two streams by cross-correlation.
:func:`experiment_from_recording` puts it all together and returns one
:class:`~sysid.identify.experiment.Experiment` per gap-free stretch.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sensing.io.recording import Recording
from sysid.checks import as_array, as_vector, check_positive
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment

__all__ = [
    "StateEstimate",
    "TimeGap",
    "Stretch",
    "Bridged",
    "ClockOffset",
    "transition",
    "process_noise",
    "measurement_variance",
    "kalman_states",
    "savgol_states",
    "find_gaps",
    "count_missing",
    "split_at_gaps",
    "bridge_gaps",
    "clock_offset",
    "experiment_from_recording",
    "DEFAULT_MAX_BRIDGE_S",
    "describe_occlusion",
]

DEFAULT_MAX_BRIDGE_S = 0.2
"""Longest gap [s] between valid samples that is bridged by default (mocap dropouts up to ~150 ms)."""

Model = Literal["white_jerk", "constant_acceleration"]


# ============================================================ models
def transition(dt: np.ndarray) -> np.ndarray:
    """State transition of ``(q, q̇, q̈)`` over ``dt`` [s]: ``(..., 3, 3)``."""
    dt = np.asarray(dt, dtype=np.float64)
    f = np.zeros(dt.shape + (3, 3))
    f[..., 0, 0] = f[..., 1, 1] = f[..., 2, 2] = 1.0
    f[..., 0, 1] = f[..., 1, 2] = dt
    f[..., 0, 2] = 0.5 * dt * dt
    return f


def process_noise(dt: np.ndarray, model: Model = "white_jerk") -> np.ndarray:
    """Process noise covariance per unit intensity over ``dt`` [s]: ``(..., 3, 3)``.

    ``"white_jerk"``: ``int_0^dt F(t) G G^T F(t)^T dt`` for continuous white jerk;
    ``"constant_acceleration"``: ``Gamma Gamma^T`` with ``Gamma = (dt^2/2, dt, 1)``.
    """
    dt = np.asarray(dt, dtype=np.float64)
    if model == "white_jerk":
        d2, d3, d4, d5 = dt**2, dt**3, dt**4, dt**5
        q = np.stack([np.stack([d5 / 20, d4 / 8, d3 / 6], -1),
                      np.stack([d4 / 8, d3 / 3, d2 / 2], -1),
                      np.stack([d3 / 6, d2 / 2, dt], -1)], -2)
    elif model == "constant_acceleration":
        g = np.stack([0.5 * dt**2, dt, np.ones_like(dt)], -1)
        q = g[..., :, None] * g[..., None, :]
    else:
        raise ParameterError(f"model: expected 'white_jerk' or 'constant_acceleration', got {model!r}")
    return q


def measurement_variance(t_s: np.ndarray, q: np.ndarray, *, max_span: float = 6.0) -> np.ndarray:
    """Measurement-noise variance per column from third divided differences (outlier-trimmed).

    Every run of four consecutive valid samples of a column, at stamps ``t0 < t1 < t2 < t3`` however
    spaced, gives ``e = sum_i w_i z_i / sqrt(sum_i w_i^2)`` with ``w_i = 1 / prod_{j != i}(t_i - t_j)``,
    the weights of the third divided difference.  They cancel every quadratic in ``t``, so a smooth
    signal sampled fast contributes little (``f'''(xi) / (6 |w|)``, ``f''' h^3 / sqrt(20)`` at spacing
    ``h``), and for white noise of variance ``r`` the normalisation makes ``e`` have variance ``r`` exactly,
    for any spacing: jittered stamps and dropped samples need no resampling.  On evenly spaced
    samples the weights are proportional to ``(-1, 3, -3, 1)``, the classic third difference over
    ``sqrt(20)``.  Runs spanning more than ``max_span`` median intervals (a long occlusion inside)
    are not used.

    Parameters
    ----------
    t_s : (N,) [s]
        Sample stamps, increasing (repeated stamps are skipped).
    q : (N, n)
        Measurements (NaN where missing).
    max_span
        Longest run used, in median sample intervals (6: three samples dropped from a run).

    Returns
    -------
    numpy.ndarray
        ``(n,)`` variances [unit^2].

    Raises
    ------
    DataError
        A column with fewer than 10 usable runs.
    """
    t = np.asarray(t_s, dtype=np.float64)
    z = np.asarray(q, dtype=np.float64)
    if z.ndim == 1:
        z = z[:, None]
    out = np.empty(z.shape[1])
    for j in range(z.shape[1]):
        ok = np.isfinite(z[:, j]) & np.isfinite(t)
        tj, zj = t[ok], z[ok, j]
        e = np.empty(0)
        if tj.size >= 4:
            h = float(np.median(np.diff(tj)))
            run = np.lib.stride_tricks.sliding_window_view(np.arange(tj.size), 4)
            tr = (tj[run] - tj[run[:, :1]]) / max(h, 1e-300)  # (K, 4) in median intervals
            use = np.all(np.diff(tr, axis=1) > 1e-6, axis=1) & (tr[:, 3] <= max_span)
            tr, zr = tr[use], zj[run[use]]
            diff = tr[:, :, None] - tr[:, None, :]
            diff[:, np.arange(4), np.arange(4)] = 1.0
            w = 1.0 / np.prod(diff, axis=2)
            e = np.sum(w * zr, axis=1) / np.sqrt(np.sum(w * w, axis=1))
        if e.size < 10:
            raise DataError(f"cannot estimate the measurement noise of column {j}: fewer than 10 runs of 4 valid "
                            f"samples within {max_span:g} sample intervals; give measurement_var explicitly")
        # robust scale first (MAD), then the efficient mean square of the samples within 5 of it
        # (outliers such as marker swaps excluded)
        mad = 1.4826 * np.median(np.abs(e - np.median(e)))
        inl = e[np.abs(e - np.median(e)) <= 5.0 * mad] if mad > 0 else e
        out[j] = np.mean(inl**2)
    return np.maximum(out, np.finfo(float).tiny)


# ============================================================ Kalman filter and smoother
@dataclass(frozen=True, eq=False)
class StateEstimate:
    """``q``, ``q̇``, ``q̈`` and their variances on the input clock.

    Attributes
    ----------
    t_s : (N,)
    q, qd, qdd : (N, n)
        [unit], [unit/s], [unit/s^2].
    q_var, qd_var, qdd_var : (N, n)
        Variances (marginal, from the filter/smoother covariance or the Savitzky-Golay weights).
    measurement_var : (n,)
        Measurement noise variance used [unit^2].
    process_var : (n,)
        Process intensity used (see :func:`process_noise`); NaN for Savitzky-Golay.
    method : str
        ``"kalman"``, ``"rts"`` or ``"savgol"``.
    model : str
        The process model (Kalman) or ``"savgol(window, order)"``.
    log_likelihood : (n,)
        Innovation log-likelihood per coordinate (Kalman; NaN otherwise).
    """

    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    q_var: np.ndarray
    qd_var: np.ndarray
    qdd_var: np.ndarray
    measurement_var: np.ndarray
    process_var: np.ndarray
    method: str
    model: str
    log_likelihood: np.ndarray


def _prior(z: np.ndarray, t: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse prior at ``t[0]``: the first valid value, zero rates, and standard deviations of
    the data's span for ``q``, span/dt for ``q̇`` and span/dt^2 for ``q̈`` (bounds no real signal
    exceeds, so the data decide within the first few samples)."""
    b = z.shape[1]
    x0 = np.zeros((b, 3))
    p0 = np.zeros((b, 3, 3))
    dt = float(np.median(np.diff(t)))
    for j in range(b):
        col = z[:, j]
        ok = np.isfinite(col)
        span = float(np.ptp(col[ok])) if ok.sum() > 1 else 1.0
        span = max(span, 10 * np.sqrt(r[j]))
        x0[j, 0] = col[ok][0] if ok.any() else 0.0
        p0[j, 0, 0] = span**2 + r[j]
        p0[j, 1, 1] = (span / dt) ** 2
        p0[j, 2, 2] = (span / dt**2) ** 2
    return x0, p0


def _kalman_pass(
    t: np.ndarray, z: np.ndarray, r: np.ndarray, s: np.ndarray, model: Model,
    x0: np.ndarray, p0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward filter for ``B`` independent coordinates.

    Returns filtered means ``(N, B, 3)`` and covariances ``(N, B, 3, 3)``, the predicted ones,
    and the innovation log-likelihood ``(B,)`` (the first 3 updates of a coordinate, which
    depend on the diffuse prior, excluded).
    """
    n, b = z.shape
    dts = np.diff(t)
    fs = transition(dts)  # (N-1, 3, 3)
    qs = process_noise(dts, model)  # (N-1, 3, 3)
    xf = np.empty((n, b, 3))
    pf = np.empty((n, b, 3, 3))
    xp = np.empty((n, b, 3))
    pp = np.empty((n, b, 3, 3))
    x, p = x0.copy(), p0.copy()
    loglik = np.zeros(b)
    n_upd = np.zeros(b, dtype=np.int64)
    valid = np.isfinite(z)
    zz = np.where(valid, z, 0.0)
    sq = s[:, None, None]
    eye = np.eye(3)
    for k in range(n):
        if k > 0:
            f = fs[k - 1]
            x = x @ f.T
            p = f @ p @ f.T + sq * qs[k - 1]
        xp[k], pp[k] = x, p
        m = valid[k]
        if m.any():
            h = p[:, :, 0]  # P H^T, H = (1, 0, 0)
            sk = h[:, 0] + r
            gain = np.where(m[:, None], h / sk[:, None], 0.0)  # no update where missing
            innov = np.where(m, zz[k] - x[:, 0], 0.0)
            x = x + gain * innov[:, None]
            # Joseph form (I - K H) P (I - K H)^T + K R K^T: valid for any gain and keeps P
            # symmetric positive definite under round-off (the diffuse prior spans 1e13), where
            # the short form P - K S K^T can lose definiteness
            a = np.broadcast_to(eye, p.shape).copy()
            a[:, :, 0] -= gain
            p = a @ p @ np.swapaxes(a, -1, -2) + r[:, None, None] * gain[:, :, None] * gain[:, None, :]
            p = 0.5 * (p + np.swapaxes(p, -1, -2))
            use = m & (n_upd >= 3)
            loglik -= np.where(use, 0.5 * (np.log(2 * np.pi * sk) + innov**2 / sk), 0.0)
            n_upd += m
        xf[k], pf[k] = x, p
    return xf, pf, xp, pp, loglik


def _rts_pass(t: np.ndarray, xf: np.ndarray, pf: np.ndarray, xp: np.ndarray, pp: np.ndarray,
              ) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel backward pass over ``(N, B, 3)`` filtered states."""
    fs = transition(np.diff(t))
    xs, ps = xf.copy(), pf.copy()
    for k in range(xf.shape[0] - 2, -1, -1):
        f = fs[k]
        # smoother gain C = Pf_k F^T Pp_{k+1}^{-1}, from Pp_{k+1} C^T = F Pf_k (Pp symmetric)
        ct = np.linalg.solve(pp[k + 1], f @ pf[k])
        c = np.swapaxes(ct, -1, -2)
        xs[k] = xf[k] + np.einsum("bij,bj->bi", c, xs[k + 1] - xp[k + 1])
        pk = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ ct
        ps[k] = 0.5 * (pk + np.swapaxes(pk, -1, -2))
    return xs, ps


def _ml_process_var(t: np.ndarray, z: np.ndarray, r: np.ndarray, model: Model) -> np.ndarray:
    """Process intensity per column maximising the innovation likelihood (two grid passes)."""
    n = z.shape[1]
    dt = float(np.median(np.diff(t)))
    power = 5 if model == "white_jerk" else 4
    center = r / dt**power
    best = np.log10(center) - 6.0
    for half, count in ((8.0, 17), (0.6, 7)):
        offs = np.linspace(-half, half, count)
        grid = best[:, None] + offs[None, :]  # (n, G)
        s = 10.0 ** grid.ravel()
        zz = np.repeat(z, count, axis=1)
        rr = np.repeat(r, count)
        x0, p0 = _prior(zz, t, rr)
        *_, ll = _kalman_pass(t, zz, rr, s, model, x0, p0)
        ll = ll.reshape(n, count)
        i = np.argmax(ll, axis=1)
        new = grid[np.arange(n), i]
        # parabolic refinement in log10(s) where the peak is interior
        inner = (i > 0) & (i < count - 1)
        for j in np.flatnonzero(inner):
            y0, y1, y2 = ll[j, i[j] - 1], ll[j, i[j]], ll[j, i[j] + 1]
            den = y0 - 2 * y1 + y2
            if den < 0:
                new[j] += 0.5 * (y0 - y2) / den * (offs[1] - offs[0])
        best = new
    return 10.0 ** best


def kalman_states(
    t_s: np.ndarray,
    q: np.ndarray,
    *,
    smooth: bool = True,
    model: Model = "white_jerk",
    measurement_var: float | Sequence[float] | np.ndarray | None = None,
    process_var: float | Sequence[float] | np.ndarray | None = None,
) -> StateEstimate:
    """``q``, ``q̇``, ``q̈`` and their variances by a Kalman filter (and RTS smoother).

    Parameters
    ----------
    t_s : (N,)
        Sample times [s], strictly increasing (uneven spacing allowed).
    q : (N, n)
        Measurements; NaN marks a missing sample (predicted through).
    smooth
        True: RTS smoother (offline, uses the whole record); False: causal filter.
    model
        ``"white_jerk"`` or ``"constant_acceleration"`` (see :func:`process_noise`).
    measurement_var : float or (n,), optional
        Measurement noise variance [unit^2]; default :func:`measurement_variance`.
    process_var : float or (n,), optional
        Process intensity; default: maximum innovation likelihood.

    Returns
    -------
    StateEstimate
    """
    t, z = _check_series(t_s, q)
    n = z.shape[1]
    r = measurement_variance(t, z) if measurement_var is None else as_vector("measurement_var", measurement_var, n)
    check_positive("measurement_var", r)
    if process_var is None:
        s = _ml_process_var(t, z, r, model)
    else:
        s = as_vector("process_var", process_var, n)
        check_positive("process_var", s)
    x0, p0 = _prior(z, t, r)
    xf, pf, xp, pp, ll = _kalman_pass(t, z, r, s, model, x0, p0)
    if smooth:
        xf, pf = _rts_pass(t, xf, pf, xp, pp)
    var = np.diagonal(pf, axis1=-2, axis2=-1)  # (N, n, 3)
    return StateEstimate(
        t_s=t, q=xf[..., 0], qd=xf[..., 1], qdd=xf[..., 2],
        q_var=var[..., 0], qd_var=var[..., 1], qdd_var=var[..., 2],
        measurement_var=r, process_var=s, method="rts" if smooth else "kalman", model=model,
        log_likelihood=ll,
    )


def _check_series(t_s: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = as_array("t_s", t_s, (None,)).ravel()
    z = as_array("q", q)
    if z.ndim == 1:
        z = z[:, None]
    if z.ndim != 2 or z.shape[0] != t.size:
        raise ShapeError(f"q: expected (N={t.size}, n), got {np.shape(q)}")
    if t.size < 4 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DataError("t_s: needs at least 4 finite, strictly increasing times [s]")
    if np.any(np.isfinite(z).sum(0) < 4):
        raise DataError("q: every column needs at least 4 valid samples; split the data at long gaps")
    return t, z


def savgol_states(
    t_s: np.ndarray,
    q: np.ndarray,
    *,
    window_s: float,
    polyorder: int = 3,
    measurement_var: float | Sequence[float] | np.ndarray | None = None,
) -> StateEstimate:
    """Savitzky-Golay smoothing and derivatives (``scipy.signal.savgol_filter``).

    Parameters
    ----------
    t_s : (N,)
        Evenly spaced times [s] (1 % jitter allowed).
    q : (N, n)
        Measurements without gaps (bridge them first, :func:`bridge_gaps`).
    window_s
        Window length [s] (rounded to an odd number of samples > polyorder).
    polyorder
        Degree of the local polynomial (>= 2 for ``q̈``).
    measurement_var : float or (n,), optional
        For the variances; default :func:`measurement_variance`.

    Returns
    -------
    StateEstimate
        Variances are ``r * sum(w^2)`` of each output's weights (noise only, no bias).
    """
    from scipy.signal import savgol_filter

    t, z = _check_series(t_s, q)
    if not np.all(np.isfinite(z)):
        raise DataError("savgol: q holds NaN; bridge gaps first (sensing.mocap.estimate.bridge_gaps) or use "
                        "the Kalman smoother, which predicts through them")
    dt = np.diff(t)
    h = float(np.median(dt))
    if np.max(np.abs(dt - h)) > 0.01 * h:
        raise DataError("savgol: samples are not evenly spaced (jitter > 1 %); resample onto a uniform "
                        "clock (Recording.align) or use the Kalman smoother")
    if polyorder < 2:
        raise ParameterError(f"polyorder: need >= 2 for the second derivative, got {polyorder}")
    w = int(round(window_s / h))
    w += 1 - w % 2  # odd
    w = max(w, polyorder + 1 + polyorder % 2)  # the smallest odd window longer than polyorder
    if w > t.size:
        raise DataError(f"savgol: window of {w} samples is longer than the data ({t.size}); shorten "
                        "window_s")
    n = z.shape[1]
    r = measurement_variance(t, z) if measurement_var is None else as_vector("measurement_var", measurement_var, n)
    outs, gains = [], []
    for deriv in (0, 1, 2):
        outs.append(savgol_filter(z, w, polyorder, deriv=deriv, delta=h, axis=0, mode="interp"))
        gains.append(_savgol_gain(t.size, w, polyorder, deriv, h))
    return StateEstimate(
        t_s=t, q=outs[0], qd=outs[1], qdd=outs[2],
        q_var=gains[0][:, None] * r, qd_var=gains[1][:, None] * r, qdd_var=gains[2][:, None] * r,
        measurement_var=r, process_var=np.full(n, np.nan), method="savgol",
        model=f"savgol({w}, {polyorder})", log_likelihood=np.full(n, np.nan),
    )


def _savgol_gain(n: int, w: int, p: int, deriv: int, h: float) -> np.ndarray:
    """``sum_j A_ij^2`` of the Savitzky-Golay operator (interior and ``interp`` edges)."""
    from scipy.signal import savgol_coeffs, savgol_filter

    inner = float(np.sum(savgol_coeffs(w, p, deriv=deriv, delta=h) ** 2))
    edge = savgol_filter(np.eye(w), w, p, deriv=deriv, delta=h, axis=0, mode="interp")  # rows: outputs
    g = np.full(n, inner)
    half = w // 2
    g[:half] = np.sum(edge[:half] ** 2, axis=1)
    g[n - half:] = np.sum(edge[w - half:] ** 2, axis=1)
    return g


# ============================================================ gaps
@dataclass(frozen=True)
class TimeGap:
    """A stretch without valid samples.

    Attributes
    ----------
    t_before_s, t_after_s
        Last valid sample before and first after [s].
    n_missing
        Samples missing (NaN rows plus absent ones at the nominal interval).
    """

    t_before_s: float
    t_after_s: float
    n_missing: int

    @property
    def duration_s(self) -> float:
        """Time between the valid samples on either side [s]."""
        return self.t_after_s - self.t_before_s


@dataclass(frozen=True)
class Stretch:
    """A gap-free stretch (after bridging short gaps): samples ``i0:i1`` of the input."""

    i0: int
    i1: int
    start_s: float
    end_s: float
    n_bridged: int

    @property
    def duration_s(self) -> float:
        """[s]"""
        return self.end_s - self.start_s


def _valid_rows(q: np.ndarray) -> np.ndarray:
    z = np.asarray(q, dtype=np.float64)
    if z.ndim == 1:
        z = z[:, None]
    return np.all(np.isfinite(z), axis=1)


def find_gaps(t_s: np.ndarray, q: np.ndarray, *, nominal_dt_s: float | None = None) -> list[TimeGap]:
    """Gaps between valid samples: NaN rows and absent samples (time steps > 1.5 nominal).

    Parameters
    ----------
    t_s : (N,)
    q : (N,) or (N, n)
        A row is valid when every column is finite.
    nominal_dt_s
        Sample interval [s] (default: median interval of the input).

    Returns
    -------
    list of TimeGap
    """
    t = np.asarray(t_s, dtype=np.float64).ravel()
    valid = _valid_rows(q)
    if valid.size != t.size:
        raise ShapeError(f"q: expected {t.size} rows, got {valid.size}")
    h = float(np.median(np.diff(t))) if nominal_dt_s is None else float(nominal_dt_s)
    tv = t[valid]
    if tv.size < 2:
        return []
    d = np.diff(tv)
    out = []
    for i in np.flatnonzero(d > 1.5 * h):
        out.append(TimeGap(float(tv[i]), float(tv[i + 1]), int(round(d[i] / h)) - 1))
    return out


def count_missing(t_ns: np.ndarray, values: np.ndarray, *, regular_share: float = 0.8) -> tuple[int, int]:
    """``(gaps, missing samples)`` of one channel: NaN rows, and absent stamps on a regular clock.

    Parameters
    ----------
    t_ns : (N,) [ns]
        Stamps, increasing.
    values : (N,) or (N, k)
        A row is missing when any column is not finite.
    regular_share
        Absent stamps (intervals above 1.5 times the median) are counted only when at least this
        share of the intervals lies within 25 % of the median: a mocap or sensor clock, not
        commands sent when they change.

    Returns
    -------
    (int, int)
        Number of gaps (runs of missing samples) and of missing samples.
    """
    t = np.asarray(t_ns, dtype=np.int64).ravel()
    valid = _valid_rows(values)
    n_nan = int((~valid).sum())
    if t.size < 3:
        return int(n_nan > 0), n_nan
    d = np.diff(t).astype(np.float64)
    h = float(np.median(d))
    regular = h > 0 and float(np.mean(np.abs(d - h) <= 0.25 * h)) >= regular_share
    if not regular:  # count the runs of NaN rows only
        runs = int(np.sum(np.diff(np.concatenate([[0], (~valid).astype(np.int8)])) == 1))
        return runs, n_nan
    gaps = find_gaps(t * 1e-9, values, nominal_dt_s=h * 1e-9)
    n_lead = int(np.argmax(valid)) if valid.any() else t.size  # NaN rows before the first / after the last valid
    n_trail = int(np.argmax(valid[::-1])) if valid.any() else 0
    edge = int(n_lead > 0) + int(n_trail > 0)
    return len(gaps) + edge, sum(g.n_missing for g in gaps) + n_lead + n_trail


def split_at_gaps(
    t_s: np.ndarray, q: np.ndarray, *, max_bridge_s: float, min_duration_s: float = 0.0,
    nominal_dt_s: float | None = None,
) -> list[Stretch]:
    """Split at gaps longer than ``max_bridge_s`` (shorter ones stay inside a stretch).

    Parameters
    ----------
    t_s : (N,)
    q : (N,) or (N, n)
    max_bridge_s
        Longest gap [s] (between the valid samples on either side) that is bridged.
    min_duration_s
        Stretches shorter than this [s] are dropped.
    nominal_dt_s
        See :func:`find_gaps`.

    Returns
    -------
    list of Stretch
        Index ranges ``i0:i1`` into the inputs, starting and ending on valid samples.
    """
    t = np.asarray(t_s, dtype=np.float64).ravel()
    valid = _valid_rows(q)
    if not valid.any():
        return []
    gaps = find_gaps(t, q, nominal_dt_s=nominal_dt_s)
    first, last = t[valid][0], t[valid][-1]
    cuts = [g for g in gaps if g.duration_s > max_bridge_s]
    edges = [first] + [x for g in cuts for x in (g.t_before_s, g.t_after_s)] + [last]
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        i0 = int(np.searchsorted(t, a, side="left"))
        i1 = int(np.searchsorted(t, b, side="right"))
        if b - a < min_duration_s or i1 - i0 < 2:
            continue
        n_br = sum(g.n_missing for g in gaps if g.duration_s <= max_bridge_s and a <= g.t_before_s < b)
        out.append(Stretch(i0, i1, float(a), float(b), int(n_br)))
    return out


@dataclass(frozen=True, eq=False)
class Bridged:
    """Samples with short gaps filled.

    Attributes
    ----------
    t_s : (M,)
        Times [s]: the input times plus the absent samples inserted at the nominal interval.
    q : (M, n)
        Values; filled inside short gaps, NaN inside long ones.
    bridged : (M,)
        True where a value was filled (never a measurement).
    """

    t_s: np.ndarray
    q: np.ndarray
    bridged: np.ndarray


def bridge_gaps(
    t_s: np.ndarray, q: np.ndarray, *, max_bridge_s: float,
    method: Literal["rts", "linear"] = "rts", nominal_dt_s: float | None = None,
    measurement_var: float | Sequence[float] | np.ndarray | None = None,
    process_var: float | Sequence[float] | np.ndarray | None = None,
) -> Bridged:
    """Fill gaps up to ``max_bridge_s`` and flag them; longer gaps stay NaN.

    Parameters
    ----------
    t_s : (N,)
    q : (N, n)
        NaN rows and absent samples (time holes) are both gaps.
    max_bridge_s
        Longest gap [s] to fill.
    method
        ``"rts"``: the Kalman smoother's estimate (white-jerk model); ``"linear"``: straight line.
    nominal_dt_s
        Sample interval [s] for inserting absent samples (default: median interval).
    measurement_var, process_var
        Passed to :func:`kalman_states` for ``"rts"``.

    Returns
    -------
    Bridged
    """
    t = np.asarray(t_s, dtype=np.float64).ravel()
    z = np.asarray(q, dtype=np.float64)
    z = z[:, None] if z.ndim == 1 else z
    h = float(np.median(np.diff(t))) if nominal_dt_s is None else float(nominal_dt_s)
    gaps = [g for g in find_gaps(t, z, nominal_dt_s=h) if g.duration_s <= max_bridge_s]
    extra = []
    for g in gaps:
        cand = g.t_before_s + np.arange(1, int(round(g.duration_s / h))) * h
        near = t[np.clip(np.searchsorted(t, cand), 0, t.size - 1)]
        prev = t[np.clip(np.searchsorted(t, cand) - 1, 0, t.size - 1)]
        extra.append(cand[(np.abs(near - cand) > 0.25 * h) & (np.abs(prev - cand) > 0.25 * h)])
    t_new = np.concatenate([t] + extra) if extra else t
    order = np.argsort(t_new, kind="stable")
    t_new = t_new[order]
    z_new = np.concatenate([z, np.full((t_new.size - t.size, z.shape[1]), np.nan)])[order]
    fill = np.zeros(t_new.size, dtype=bool)
    for g in gaps:
        fill |= (t_new > g.t_before_s) & (t_new < g.t_after_s)
    fill &= ~_valid_rows(z_new)
    out = z_new.copy()
    if fill.any():
        if method == "rts":
            est = kalman_states(t_new, z_new, measurement_var=measurement_var, process_var=process_var)
            out[fill] = est.q[fill]
        elif method == "linear":
            for j in range(z.shape[1]):
                ok = np.isfinite(z_new[:, j])
                out[fill, j] = np.interp(t_new[fill], t_new[ok], z_new[ok, j])
        else:
            raise ParameterError(f"method: expected 'rts' or 'linear', got {method!r}")
    return Bridged(t_s=t_new, q=out, bridged=fill)


# ============================================================ clocks
@dataclass(frozen=True, eq=False)
class ClockOffset:
    """Offset between two streams' clocks.

    Attributes
    ----------
    offset_s
        An event at time ``t`` on clock a appears at ``t + offset_s`` on clock b; correct b with
        ``t_b_ns - round(offset_s * 1e9)``.
    peak
        Normalised correlation at the peak (1 = identical shapes; below about 0.5 the estimate
        is doubtful).
    lags_s : (L,)
    correlation : (L,)
        The correlation curve.
    dt_s
        Grid interval used [s].
    """

    offset_s: float
    peak: float
    lags_s: np.ndarray
    correlation: np.ndarray
    dt_s: float


def clock_offset(
    t_a_ns: np.ndarray, a: np.ndarray, t_b_ns: np.ndarray, b: np.ndarray, max_lag_s: float,
    *, derivative: bool = True, dt_s: float | None = None,
) -> ClockOffset:
    """Clock offset between two streams by normalised cross-correlation.

    Both streams are interpolated onto one grid, differentiated (``derivative=True``, which
    removes offsets and drifts and sharpens the peak), and the Pearson correlation is computed at
    every integer lag up to ``max_lag_s`` over the overlapping valid samples (averaged over the
    columns); the peak is refined to a fraction of a sample by a parabola through the three
    highest points.

    Parameters
    ----------
    t_a_ns : (Na,)
        int64 times [ns] of stream a.
    a : (Na,) or (Na, k)
    t_b_ns : (Nb,)
    b : (Nb,) or (Nb, k)
        The same quantity (or one proportional to it) on clock b.
    max_lag_s
        Largest offset searched [s].
    derivative
        Correlate derivatives (default) or the signals.
    dt_s
        Grid interval [s] (default: the finer of the two median intervals).

    Returns
    -------
    ClockOffset

    Raises
    ------
    DataError
        If the streams do not overlap, or the peak lies at the edge of the lag range.
    """
    ta = np.asarray(t_a_ns, dtype=np.int64)
    tb = np.asarray(t_b_ns, dtype=np.int64)
    xa = np.asarray(a, dtype=np.float64)
    xb = np.asarray(b, dtype=np.float64)
    xa = xa[:, None] if xa.ndim == 1 else xa
    xb = xb[:, None] if xb.ndim == 1 else xb
    if xa.shape[0] != ta.size or xb.shape[0] != tb.size or xa.shape[1] != xb.shape[1]:
        raise ShapeError(f"clock_offset: a {xa.shape} / b {xb.shape} do not match their times "
                         f"({ta.size}, {tb.size}) or each other's column count")
    check_positive("max_lag_s", max_lag_s, unit="s")
    t0 = min(int(ta[0]), int(tb[0]))
    sa, sb = (ta - t0) * 1e-9, (tb - t0) * 1e-9
    if dt_s is None:
        dt_s = float(min(np.median(np.diff(sa)), np.median(np.diff(sb))))
    check_positive("dt_s", dt_s, unit="s")
    lo, hi = min(sa[0], sb[0]), max(sa[-1], sb[-1])
    grid = lo + np.arange(int(np.floor((hi - lo) / dt_s)) + 1) * dt_s

    def on_grid(s: np.ndarray, x: np.ndarray) -> np.ndarray:
        out = np.full((grid.size, x.shape[1]), np.nan)
        inside = (grid >= s[0]) & (grid <= s[-1])
        for j in range(x.shape[1]):
            ok = np.isfinite(x[:, j])
            out[inside, j] = np.interp(grid[inside], s[ok], x[ok, j])
            # no values across holes longer than 3 grid steps
            idx = np.searchsorted(s[ok], grid[inside])
            idx = np.clip(idx, 1, ok.sum() - 1)
            far = (s[ok][idx] - s[ok][idx - 1]) > 3 * max(dt_s, np.median(np.diff(s)))
            col = out[inside, j]
            col[far] = np.nan
            out[inside, j] = col
        if derivative:
            out = np.gradient(out, dt_s, axis=0)
        return out

    ga, gb = on_grid(sa, xa), on_grid(sb, xb)
    max_k = int(np.ceil(max_lag_s / dt_s))
    lags = np.arange(-max_k, max_k + 1)
    corr = np.full(lags.size, np.nan)
    n = grid.size
    for i, k in enumerate(lags):
        if k >= 0:
            x, y = ga[: n - k], gb[k:]
        else:
            x, y = ga[-k:], gb[: n + k]
        vals = []
        for j in range(x.shape[1]):
            m = np.isfinite(x[:, j]) & np.isfinite(y[:, j])
            if m.sum() < 10:
                continue
            xx, yy = x[m, j] - x[m, j].mean(), y[m, j] - y[m, j].mean()
            den = np.sqrt(np.sum(xx * xx) * np.sum(yy * yy))
            if den > 0:
                vals.append(np.sum(xx * yy) / den)
        if vals:
            corr[i] = float(np.mean(vals))
    if not np.isfinite(corr).any():
        raise DataError("clock_offset: the streams do not overlap (within max_lag_s) with 10 or more "
                        "valid samples; check the timestamps")
    i = int(np.nanargmax(corr))
    if i == 0 or i == lags.size - 1 or not (np.isfinite(corr[i - 1]) and np.isfinite(corr[i + 1])):
        raise DataError(f"clock_offset: the correlation peak is at the edge of +-{max_lag_s} s; "
                        "increase max_lag_s")
    y0, y1, y2 = corr[i - 1], corr[i], corr[i + 1]
    den = y0 - 2 * y1 + y2
    delta = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    peak = y1 - 0.25 * (y0 - y2) * delta
    # the grid of b sits at the same absolute times as a's: lag k means b(t + k dt) ~ a(t)
    return ClockOffset(offset_s=float((lags[i] + delta) * dt_s), peak=float(peak),
                       lags_s=lags * dt_s, correlation=corr, dt_s=float(dt_s))


# ============================================================ recording -> experiments
def _numbered(recording: Recording, prefix: str) -> list[str]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    found = [(int(m.group(1)), name) for name in recording.names if (m := pat.match(name))]
    return [name for _, name in sorted(found)]


def experiment_from_recording(
    recording: Recording,
    *,
    lengths: Sequence[float] | np.ndarray | None = None,
    smoother: Literal["rts", "kalman", "savgol"] = "rts",
    rate_hz: float | None = None,
    commands: Sequence[str] | None = None,
    frames: Sequence[str] | None = None,
    configuration: str | None = None,
    plane: object = "base",
    straight: tuple[float, float] | None = None,
    position_unit: str | None = None,
    max_bridge_s: float = DEFAULT_MAX_BRIDGE_S,
    min_duration_s: float = 1.0,
    model: Model = "white_jerk",
    measurement_var: float | Sequence[float] | np.ndarray | None = None,
    process_var: float | Sequence[float] | np.ndarray | None = None,
    savgol_window_s: float = 0.1,
    name: str = "",
) -> list[Experiment]:
    """Experiments (``t, u, q, q̇, q̈, q_var``) from a recording, one per gap-free stretch.

    Parameters
    ----------
    recording
        Holds the commands and either pose channels of the frames or a configuration channel.
    lengths : (n,)
        Segment lengths [m] (needed with frames).
    smoother
        ``"rts"`` (offline Kalman smoother), ``"kalman"`` (causal filter) or ``"savgol"``.
    rate_hz
        Clock of the experiments [Hz] (default: the configuration's median rate).
    commands
        Command channel names, columns concatenated in order (default: ``command/<i>``).
    frames
        Pose channel names, base first (default: ``frame/<j>``); see
        :func:`sensing.mocap.frames.configuration_from_recording`.
    configuration
        Name of a channel already holding ``q`` (used instead of frames).
    plane, straight, position_unit
        Passed to :func:`sensing.mocap.frames.configuration_from_recording`.
    max_bridge_s
        Gaps up to this [s] (between valid samples) are bridged and flagged; longer ones split.
        Each split warns once with its span.
    min_duration_s
        Shorter stretches [s] are dropped; each dropped piece warns once with its span.
    model, measurement_var, process_var
        Kalman settings (see :func:`kalman_states`); estimated per stretch when not given.
    savgol_window_s
        Window for ``smoother="savgol"`` [s].
    name
        Experiments are named ``name`` (``name#k`` when split).

    Returns
    -------
    list of Experiment
        ``source`` holds ``bridged`` ((N,) bool: samples estimated across an occlusion), the
        stretch bounds (``t0_ns``), the noise settings, the PCC-consistency summary,
        ``occlusions`` (every split and dropped piece of the recording: dicts with ``kind``
        ``"split"`` or ``"dropped"``, ``start_s``, ``end_s`` [s from the first valid sample] and
        ``reason``) and ``initial_state`` (``"measured"`` for a piece that starts after a split,
        mid-motion; ``"rest"`` otherwise).
    """
    from sensing.mocap.frames import configuration_from_recording

    cmd_names = list(commands) if commands is not None else _numbered(recording, "command/")
    if not cmd_names:
        raise DataError("no command channels: name them command/<i> or pass commands=[...]")
    consistency = None
    if configuration is not None:
        q_ch = recording[configuration]
    else:
        frame_names = list(frames) if frames is not None else _numbered(recording, "frame/")
        if not frame_names:
            raise DataError("no configuration: give configuration='q' or frame channels frame/<j> "
                            "(or frames=[...])")
        if lengths is None:
            raise ParameterError("lengths: segment lengths [m] are needed to turn frames into q")
        res = configuration_from_recording(recording, frame_names, lengths, plane=plane, straight=straight,
                                           position_unit=position_unit)
        q_ch = res.q
        consistency = {"median_m": res.consistency.median_m.tolist(), "p95_m": res.consistency.p95_m.tolist(),
                       "max_m": res.consistency.max_m.tolist()}
    valid = q_ch.valid
    if valid.sum() < 4:
        raise DataError(f"configuration {q_ch.source!r}: fewer than 4 valid samples")
    t_meas_ns = q_ch.t_ns
    t0_ns = int(t_meas_ns[valid][0])
    t_meas = (t_meas_ns - t0_ns) * 1e-9
    z = np.array(q_ch.values)
    h_meas = float(np.median(np.diff(t_meas[valid])))
    h = h_meas if rate_hz is None else 1.0 / float(rate_hz)
    if rate_hz is not None:
        check_positive("rate_hz", rate_hz, unit="Hz")
    check_positive("max_bridge_s", max_bridge_s, strict=False, unit="s")
    stretches = split_at_gaps(t_meas, z, max_bridge_s=max_bridge_s, min_duration_s=0.0, nominal_dt_s=h_meas)
    all_gaps = find_gaps(t_meas, z, nominal_dt_s=h_meas)
    gaps = [g for g in all_gaps if g.duration_s <= max_bridge_s]
    label0 = name or "experiment"
    occlusions: list[dict[str, object]] = [
        {"kind": "split", "start_s": g.t_before_s, "end_s": g.t_after_s, "duration_s": g.duration_s,
         "n_missing": g.n_missing, "reason": f"gap of {1e3 * g.duration_s:.0f} ms > max_bridge_s = "
                                             f"{1e3 * max_bridge_s:.0f} ms"}
        for g in all_gaps if g.duration_s > max_bridge_s]
    first_valid = float(t_meas[valid][0])

    def dropped(a: float, b: float, why: str) -> None:
        occlusions.append({"kind": "dropped", "start_s": a, "end_s": b, "duration_s": b - a, "reason": why})
    cmd_chans = [recording[c] for c in cmd_names]
    units = {c.unit for c in cmd_chans}
    unit = units.pop() if len(units) == 1 else "mixed"
    out: list[Experiment] = []
    for k, st in enumerate(stretches):
        grid = st.start_s + np.arange(int(np.floor((st.end_s - st.start_s) / h + 1e-9)) + 1) * h
        grid_ns = t0_ns + np.round(grid * 1e9).astype(np.int64)
        u = np.concatenate([c.resample(grid_ns) for c in cmd_chans], axis=1)
        has_u = np.all(np.isfinite(u), axis=1)
        if not has_u.any():
            dropped(st.start_s, st.end_s, "no commands recorded over it")
            continue
        keep = np.arange(int(np.argmax(has_u)), grid.size)
        if (~has_u[keep]).any():
            raise DataError(f"{name or 'experiment'}: commands missing inside the run at "
                            f"{grid[keep][~has_u[keep]][0]:.3f} s; check the command channels")
        grid, grid_ns, u = grid[keep], grid_ns[keep], u[keep]
        if grid.size < 4 or grid[-1] - grid[0] < min_duration_s:
            dropped(float(grid[0]), float(grid[-1]), f"{grid[-1] - grid[0]:.2f} s with commands < min_duration_s = "
                                                     f"{min_duration_s:g} s")
            continue
        sl = slice(st.i0, st.i1)
        tm, zm = t_meas[sl], z[sl]
        inside = (tm >= grid[0] - 0.5 * h) & (tm <= grid[-1] + 0.5 * h)
        tm, zm = tm[inside], zm[inside]
        bridged = np.zeros(grid.size, dtype=bool)
        for g in gaps:
            bridged |= (grid > g.t_before_s + 0.25 * h_meas) & (grid < g.t_after_s - 0.25 * h_meas)
        if smoother in ("rts", "kalman"):
            # run on the union of measurement and output times; measurements only where measured
            t_all = np.union1d(np.round(tm * 1e9).astype(np.int64), np.round(grid * 1e9).astype(np.int64))
            z_all = np.full((t_all.size, z.shape[1]), np.nan)
            z_all[np.searchsorted(t_all, np.round(tm * 1e9).astype(np.int64))] = zm
            r = measurement_variance(tm, zm) if measurement_var is None else measurement_var
            s = _ml_process_var(tm, zm, as_vector("measurement_var", r, z.shape[1]), model) \
                if process_var is None else process_var
            est = kalman_states(t_all * 1e-9, z_all, smooth=smoother == "rts", model=model,
                                measurement_var=r, process_var=s)
            pick = np.searchsorted(t_all, np.round(grid * 1e9).astype(np.int64))
            q_out, qd, qdd, q_var = est.q[pick], est.qd[pick], est.qdd[pick], est.q_var[pick]
            settings = {"measurement_var": est.measurement_var.tolist(), "process_var": est.process_var.tolist(),
                        "model": model}
        elif smoother == "savgol":
            zg = np.stack([np.interp(grid, tm[np.isfinite(zm[:, j])], zm[np.isfinite(zm[:, j]), j])
                           for j in range(z.shape[1])], axis=1)
            r = measurement_variance(tm, zm) if measurement_var is None else measurement_var
            est = savgol_states(grid, zg, window_s=savgol_window_s, measurement_var=r)
            q_out, qd, qdd, q_var = est.q, est.qd, est.qdd, est.q_var
            settings = {"measurement_var": est.measurement_var.tolist(), "model": est.model}
        else:
            raise ParameterError(f"smoother: expected 'rts', 'kalman' or 'savgol', got {smoother!r}")
        label = name if len(stretches) == 1 else f"{name}#{len(out)}"
        mid_motion = st.start_s > first_valid + 0.5 * h_meas  # after a split: the arm is moving
        out.append(Experiment(
            t=grid - grid[0], u=u, q=q_out, qd=qd, qdd=qdd, q_var=q_var, command_unit=unit,
            source={"recording": dict(recording.metadata), "commands": cmd_names,
                    "configuration": q_ch.source, "t0_ns": int(grid_ns[0]), "stretch": k,
                    "bridged": bridged, "n_bridged": int(bridged.sum()), "smoother": smoother,
                    "rate_hz": 1.0 / h, **settings, "pcc_consistency": consistency,
                    "initial_state": "measured" if mid_motion else "rest"},
            name=label,
        ))
    occlusions.sort(key=lambda ev: (float(ev["start_s"]), str(ev["kind"])))  # type: ignore[arg-type]
    for ev in occlusions:
        warnings.warn(f"{label0}: {describe_occlusion(ev)}", UserWarning, stacklevel=2)
    if not out:
        raise DataError(f"{label0}: no stretch of at least {min_duration_s} s with commands "
                        "and configuration; lower min_duration_s or raise max_bridge_s")
    for e in out:
        e.source["occlusions"] = [dict(ev) for ev in occlusions]
    if len(stretches) > 1 and len(out) == 1:  # one piece kept of several: name it by the recording
        out[0] = Experiment(t=out[0].t, u=out[0].u, q=out[0].q, qd=out[0].qd, qdd=out[0].qdd, q_var=out[0].q_var,
                            command_unit=out[0].command_unit, source=out[0].source, name=name)
    return out


def describe_occlusion(event: dict[str, object]) -> str:
    """One line for a split or dropped piece from ``Experiment.source["occlusions"]``."""
    a, b = float(event["start_s"]), float(event["end_s"])  # type: ignore[arg-type]
    if event["kind"] == "split":
        return (f"split at the occlusion {a:.3f}-{b:.3f} s ({event['reason']}); the piece after it starts from "
                "its measured state (raise max_bridge_s to bridge it)")
    return (f"dropped the piece {a:.3f}-{b:.3f} s ({event['reason']}); lower min_duration_s to keep it")

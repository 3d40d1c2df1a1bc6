"""The clock offset between a sensor logger and the motion capture, separated from the sensors' lag.

:func:`estimate_clock_offset` finds ``sensor stamp - reference stamp`` of one instant from the
two streams alone (optionally only inside given spans, e.g. a recording's training blocks): a
cross-correlation (which puts the sensors' own delay into the offset), and with
``separate_lag=True`` then a lag model fitted jointly with the offset (:func:`fit_lag_and_offset`,
with the even and odd mocap frames as each other's instruments against the camera noise)
that takes that delay out where the motion allows it;
:class:`ClockOffset` records it, or an offset declared or taken from other recordings
(:func:`sensing.sensors.dataset.build_dataset`); :func:`output_clock_offset` is the offset that
puts a model's estimates on the mocap clock; :func:`map_delays` and :func:`delayed_rows` give
the per-session calibration maps the targets delayed by the sensors' lag that the offset left out.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sensing.io.recording import Recording
from sysid.errors import DataError, NotIdentifiableError, ParameterError

__all__ = ["ClockOffset", "estimate_clock_offset", "output_clock_offset", "CLOCK_AGREEMENT_SAMPLES",
           "uniform_grid", "true_runs", "fit_lag_and_offset", "LagFit", "LAG_TAUS_S", "ClockLagWarning",
           "map_delays", "delayed_rows", "TARGET_NOISE"]

CLOCK_AGREEMENT_SAMPLES = 2.0
"""Sensor samples within which the training recordings' clock offsets must agree for their median
to hold for a new session (:attr:`sensing.sensors.dataset.SensorDataset.clock_offset_s`).
Sessions of one sensor set on clocks in a fixed relation give cross-correlation estimates within
one sample of each other (5 ms at 200 Hz on the synthetic arm, ``tests/sensing/sensors/test_sensor_dataset.py``);
the lag model's (closer to the true clock) scatter more, up to 15 ms there, so such a set may then
be judged to disagree (declare the offset); unsynchronised loggers differ by tens to hundreds of
milliseconds from session to session."""


@dataclass(frozen=True)
class ClockOffset:
    """The offset between a sensor clock and the reference (mocap) clock.

    Attributes
    ----------
    offset_s
        ``sensor stamp - reference stamp`` of the same instant [s] (sub-sample).
    score
        Fraction [0, 1] of the (smoothed) targets' rate of change that a linear map of the
        sensors' rate of change explains at that offset: the height of the multichannel
        cross-correlation peak; NaN when the offset was not estimated here.
    resolution_s
        Sample interval of the grid it was searched on [s] (the sensor interval otherwise).
    searched_s
        ``(low, high)`` range searched [s] (``(offset_s, offset_s)`` when not searched).
    source
        ``"estimated"`` (on the recording's training blocks when built by
        :func:`~sensing.sensors.dataset.build_dataset`), ``"declared"`` (given) or ``"training"`` (the training
        recordings' median: a held-out recording, or one without a training block).
    method
        How an estimated offset was found: ``"lag model"`` (the offset fitted jointly with each
        channel's relaxation, :func:`fit_lag_and_offset`) or ``"cross-correlation"`` (the lag could
        not be separated: the offset includes the sensors' own delay); ``""`` when not estimated.
    sensor_lag_s
        The cross-correlation alignment minus ``offset_s`` [s]: the sensors' own low-frequency
        delay that the lag model took out of the offset (NaN when not separated).
    note
        Why the lag was not separated (empty otherwise).
    """

    offset_s: float
    score: float
    resolution_s: float
    searched_s: tuple[float, float]
    source: str = "estimated"
    method: str = ""
    sensor_lag_s: float = float("nan")
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``score`` and ``sensor_lag_s`` None when not estimated)."""
        return {"offset_s": self.offset_s, "score": self.score if np.isfinite(self.score) else None,
                "resolution_s": self.resolution_s, "searched_s": list(self.searched_s), "source": self.source,
                "method": self.method,
                "sensor_lag_s": self.sensor_lag_s if np.isfinite(self.sensor_lag_s) else None, "note": self.note}


def uniform_grid(t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """``(N,)`` int64 stamps [ns] from ``t_ns[0]`` at ``rate_hz`` [Hz], up to ``t_ns[-1]``."""
    step = 1e9 / rate_hz
    count = int(np.floor((int(t_ns[-1]) - int(t_ns[0])) / step + 1e-9)) + 1
    return int(t_ns[0]) + np.round(np.arange(count) * step).astype(np.int64)


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges where the ``(N,)`` bool ``mask`` is True."""
    if not mask.any():
        return []
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _grid_values(t_ns: np.ndarray, v: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column at ``grid`` (NaN outside each column's valid span)."""
    out = np.empty((grid.size, v.shape[1]))
    tf = (t_ns - t_ns[0]).astype(np.float64)
    gf = (grid - t_ns[0]).astype(np.float64)
    for j in range(v.shape[1]):
        ok = np.isfinite(v[:, j])
        if ok.sum() < 2:
            out[:, j] = np.nan
            continue
        out[:, j] = np.interp(gf, tf[ok], v[ok, j], left=np.nan, right=np.nan)
    return out


def _usable_span(use: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """``use`` and the arrays (same length) cut to the first..last usable sample."""
    if not use.any():
        return [a[:0] for a in (use, *arrays)]
    i0, i1 = int(np.argmax(use)), len(use) - int(np.argmax(use[::-1]))
    return [a[i0:i1] for a in (use, *arrays)]


def _inside(grid: np.ndarray, spans_ns: Sequence[tuple[int, int]], margin_ns: int) -> np.ndarray:
    """Whether each stamp lies in one of the ``[start + margin, stop - margin]`` spans [ns]."""
    out = np.zeros(grid.size, dtype=bool)
    for a, b in spans_ns:
        out |= (grid >= int(a) + margin_ns) & (grid <= int(b) - margin_ns)
    return out


_MIN_RUN = 16
"""Shortest stretch of usable samples that is filtered and differenced (longer than the filter's padding)."""


def _rates_on_runs(v: np.ndarray, use: np.ndarray, sos: np.ndarray,
                   keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed first differences within each run of usable samples; zero between runs.

    Each run of ``use`` is filtered on its own (no sample outside it is seen); ``keep`` (default:
    ``use``) then says which samples' rates are kept.  Returns ``(N - 1, C)`` rates, row ``k``
    between samples ``k`` and ``k + 1`` (zero where either is not kept), centred and scaled to
    unit variance per column over the kept rows, and the ``(N - 1,)`` mask of those rows.
    """
    from scipy.signal import sosfiltfilt

    d = np.zeros((max(v.shape[0] - 1, 0), v.shape[1]))
    have = np.zeros(d.shape[0], dtype=bool)
    for a, b in true_runs(use):
        if b - a >= _MIN_RUN:
            d[a:b - 1] = np.diff(sosfiltfilt(sos, v[a:b], axis=0), axis=0)
            have[a:b - 1] = True
    if keep is not None:
        have &= keep[:-1] & keep[1:]
        d[~have] = 0.0
    if have.any():
        mean, sd = d[have].mean(axis=0), d[have].std(axis=0)
        d[have] = (d[have] - mean) / np.where(sd > 0, sd, 1.0)
    return d, have


def _xcorr_fft(X: np.ndarray, Y: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``R[l, c, t] = sum_k X[k + l, c] Y[k, t]`` for every lag ``l`` (FFT)."""
    from scipy.fft import irfft, next_fast_len, rfft

    nfft = next_fast_len(X.shape[0] + Y.shape[0])
    FX = rfft(X, nfft, axis=0)
    FY = rfft(Y, nfft, axis=0)
    R = np.empty((lags.size, X.shape[1], Y.shape[1]))
    for t in range(Y.shape[1]):
        cc = irfft(FX * np.conj(FY[:, t:t + 1]), nfft, axis=0)
        R[:, :, t] = cc[np.mod(lags, nfft)]
    return R


def _explained(X: np.ndarray, Y: np.ndarray, has_x: np.ndarray, has_y: np.ndarray,
               lags: np.ndarray) -> np.ndarray:
    """Per lag, the share of the targets' energy that a ridge map of the sensors explains.

    At lag ``l`` target row ``k`` is paired with sensor row ``k + l``; the regression uses the
    pairs where both rows hold a rate: ``s(l) = Σ_t r_t(l)ᵀ (G_l + εI)⁻¹ r_t(l) / E_l`` with
    ``G_l = Σ_k x_{k+l} x_{k+l}ᵀ`` and ``E_l = Σ_k |y_k|²`` over those pairs (all by FFT), so that
    stretches without a partner (gaps, the ends of the streams) bias no lag.
    """
    C = X.shape[1]
    R = _xcorr_fft(X, Y, lags)
    iu = np.triu_indices(C)
    prod = _run_sums(X[:, iu[0]] * X[:, iu[1]], true_runs(has_y), lags)  # sensors paired with targets
    G = np.empty((lags.size, C, C))
    G[:, iu[0], iu[1]] = prod
    G[:, iu[1], iu[0]] = prod
    y_rows = np.c_[np.sum(Y * Y, axis=1), has_y.astype(np.float64)]
    energy, pairs = _run_sums(y_rows, true_runs(has_x), -lags).T  # targets paired with sensors
    ridge = 1e-6 * np.maximum(np.trace(G, axis1=1, axis2=2), 1e-300) / C
    sol = np.linalg.solve(G + ridge[:, None, None] * np.eye(C), R)
    score = np.einsum("lct,lct->l", R, sol) / np.where(energy > 0, energy, np.inf)
    return np.where(pairs >= _MIN_PAIRS, score, 0.0)


_MIN_PAIRS = 50
"""Fewest paired rows for which a lag is scored."""


def _run_sums(v: np.ndarray, runs: Sequence[tuple[int, int]], shifts: np.ndarray) -> np.ndarray:
    """``out[l] = Σ over the runs [a, b) of Σ_{k=a}^{b-1} v[k + shifts[l]]`` (``v`` zero outside its rows).

    ``v`` is ``(N, P)``; returns ``(L, P)``, by cumulative sums (a handful of runs, hundreds of lags).
    """
    cum = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0)])
    out = np.zeros((shifts.size, v.shape[1]))
    for a, b in runs:
        hi = np.clip(b + shifts, 0, v.shape[0])
        lo = np.clip(a + shifts, 0, v.shape[0])
        out += cum[hi] - cum[lo]
    return out


def _peak(score: np.ndarray) -> tuple[int, float]:
    k = int(np.argmax(score))
    if k == 0 or k == score.size - 1:
        return k, 0.0
    a, b, c = score[k - 1], score[k], score[k + 1]
    den = a - 2 * b + c
    frac = 0.5 * (a - c) / den if den < 0 else 0.0
    return k, float(np.clip(frac, -0.5, 0.5))


class ClockLagWarning(UserWarning):
    """The sensors' own lag could not be separated from the clock offset (the offset includes it)."""


LAG_TAUS_S: tuple[float, ...] = (0.1, 0.14, 0.2, 0.28, 0.4, 0.57)
"""Relaxation time constants [s] of the lag model of :func:`fit_lag_and_offset`.  Each channel's
response is an instantaneous part plus a non-negative mixture of first-order relaxations with
these time constants, so it can be slow but never early.  A delay shorter than the shortest one
(a filter in the electronics, a transport delay) looks like a clock offset on arm motion of a few
hertz (a first-order lag of 25 ms and a 25-ms shift differ by under 1 % below 2 Hz) and stays in
the offset: that is the assumption."""

TARGET_NOISE: tuple[str, ...] = ("split", "none")
"""How :func:`fit_lag_and_offset` treats the noise of the targets: ``"split"`` (what
:func:`estimate_clock_offset` uses, for targets on their own frames) fits
the lag model with the even target frames as instruments for the odd ones and the reverse, so
that noise independent from frame to frame (camera noise) biases neither the gains nor the
comparison of an instantaneous response with a relaxing one; ``"none"`` fits it by least squares
on all frames, which favours the smoother relaxations and leaves the offset early by a few ms
on noisy mocap (its default, for targets resampled between frames, whose noise is not
independent from sample to sample)."""

_EDGE_S = 0.5
"""Start of every fitted stretch left out of the lag fit [s] (the relaxations' start-up)."""

_SEARCH_S = (-0.1, 0.02)
"""Offsets searched by the lag fit around the cross-correlation's alignment [s]: a sensor delay
makes that alignment late (up to 100 ms is taken out), never early (20 ms of slack)."""


@dataclass(frozen=True, eq=False)
class LagFit:
    """The clock offset fitted jointly with a lag model of every sensor channel.

    Attributes
    ----------
    offset_s
        ``sensor stamp - reference stamp`` [s] at the best fit.
    candidates_s, unexplained
        ``(K,)`` offsets tried [s] and the share of the sensors' (smoothed, detrended) variance
        the lag model leaves unexplained at each, averaged over channels [1] (with split target
        frames, its estimate with the targets' noise taken out).
    instantaneous
        ``(C,)`` share [0, 1] of each channel's response that is instantaneous at the best fit
        (1: no lag; 0: a pure relaxation, which is what a delay would look like).
    taus_s
        The relaxation time constants [s].
    weights
        ``(C, 1 + len(taus_s))`` the non-negative weights (summing to 1) of the instantaneous part
        and of each relaxation, per channel.
    on_edge
        The best fit lies on the edge of the offsets tried.
    """

    offset_s: float
    candidates_s: np.ndarray
    unexplained: np.ndarray
    instantaneous: np.ndarray
    taus_s: tuple[float, ...]
    weights: np.ndarray
    on_edge: bool

    def separated(self) -> tuple[bool, str]:
        """``(ok, why not)``: whether the lag was told apart from the offset."""
        if self.on_edge:
            return False, ("the lag model's best fit lies on the edge of the offsets tried "
                           f"({1e3 * self.candidates_s[0]:+.0f}..{1e3 * self.candidates_s[-1]:+.0f} ms)")
        if float(np.median(self.instantaneous)) < 0.05:
            return False, ("the channels' responses fit as pure relaxations, which a clock offset and a "
                           "sensor delay shorter than the motion's time scale both give")
        return True, ""


def _zoh_lowpass(u: np.ndarray, tau_s: float, h: float) -> np.ndarray:
    """Exact zero-order-hold step of ``τ ẋ = u - x`` along axis 0, at rest at the first sample.

    ``x[0] = u[0]``, ``x[i] = d x[i-1] + (1 - d) u[i-1]`` with ``d = exp(-h/τ)``.
    """
    from scipy.signal import lfilter

    d = float(np.exp(-h / tau_s))
    out, _ = lfilter([0.0, 1.0 - d], [1.0, -d], u, axis=0, zi=u[:1].copy())
    return out


def _nnls_gram(G: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin_{w >= 0} wᵀ G w - 2 bᵀ w`` for a small symmetric positive (semi)definite ``G``."""
    from scipy.optimize import nnls

    k = G.shape[0]
    R = np.linalg.cholesky(G + (1e-10 * np.trace(G) / k + 1e-300) * np.eye(k)).T
    w, _ = nnls(R, np.linalg.solve(R.T, b))
    return w


_TARGET_SNR_MIN = 4.0
"""Least ratio of a target direction's variance (signal and noise) to its noise variance for the
lag model to fit it (:func:`fit_lag_and_offset` with ``target_noise="split"``).  Directions of pure
camera noise come out at 0.6 to 1.6 on the 10-s stretches of ``benchmarks/sensor_clock.py``, those
the arm moves along at 5 to 10⁷: a short stretch moves the arm along a few directions only."""


def _psd_part(G: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of every symmetric matrix in the stack ``(..., k, k)``."""
    lam, V = np.linalg.eigh(G)
    return np.einsum("...ij,...j,...kj->...ik", V, np.maximum(lam, 0.0), V)


def _lag_pieces(gs: np.ndarray, xg: np.ndarray, tt: np.ndarray, ty: np.ndarray, rate_hz: float,
                fc: float, lo_s: float, hi_s: float,
                split: bool = False) -> list[tuple[np.ndarray, list[Any], np.ndarray, int]]:
    """Stretches of the sensor grid whose reference instants have targets at every offset tried.

    Returns ``(sensor-grid times [s from tt[0]], target splines, smoothed sensors, index of the
    first fitted row)`` per stretch: one spline through all the target samples, or with
    ``split`` two, one through the even and one through the odd samples of the run (their
    noise is independent where the camera noise is white from frame to frame), each smoothed
    at its own rate by a filter of the same cut-off.  Both streams are smoothed by the same zero-phase filter
    (it moves no alignment, and it keeps the mocap noise out of the relaxations, which would
    otherwise be preferred for being smoother); the targets are interpolated by a cubic spline
    through their own samples (a run is split where a sample is missing).
    """
    from scipy.interpolate import make_interp_spline
    from scipy.signal import butter, sosfiltfilt

    ts = (gs - tt[0]).astype(np.float64) * 1e-9
    tm = (tt - tt[0]).astype(np.float64) * 1e-9
    use_x = np.all(np.isfinite(xg), axis=1)
    step = float(np.median(np.diff(tm))) if tm.size > 1 else 0.0
    use_y = np.all(np.isfinite(ty), axis=1)
    if step <= 0 or not use_y.any():
        return []
    sos_y = butter(2, min(fc, 0.2 / step), fs=1.0 / step, output="sos")
    edge = int(round(_EDGE_S * rate_hz))
    xs = np.full_like(xg, np.nan)  # the sensors smoothed over their own runs, each on its own
    sos_x = butter(2, fc, fs=float(rate_hz), output="sos")
    for a, b in true_runs(use_x):
        if b - a >= _MIN_RUN:
            xs[a:b] = sosfiltfilt(sos_x, xg[a:b], axis=0)
    use_x = np.all(np.isfinite(xs), axis=1)
    out = []
    for a0, b0 in true_runs(use_y):
        cuts = np.flatnonzero(np.diff(tm[a0:b0]) > 1.5 * step) + 1  # a missing frame splits the run
        for a, b in zip(np.r_[a0, a0 + cuts], np.r_[a0 + cuts, b0]):
            if b - a < max(_MIN_RUN, int(2 * _EDGE_S / step)):
                continue
            if split:
                sos_h = butter(2, min(fc, 0.1 / step), fs=0.5 / step, output="sos")
                splines = [make_interp_spline(tm[a + i:b:2], sosfiltfilt(sos_h, ty[a + i:b:2], axis=0), k=3)
                           for i in (0, 1)]
            else:
                splines = [make_interp_spline(tm[a:b], sosfiltfilt(sos_y, ty[a:b], axis=0), k=3)]
            # sensor samples whose reference instant lies in the run at every offset tried
            inside = use_x & (ts - hi_s >= tm[a]) & (ts - lo_s <= tm[b - 1])
            for c, d in true_runs(inside):
                if d - c >= edge + max(_MIN_RUN, edge):
                    out.append((ts[c:d], splines, xs[c:d], edge))
    return out


def fit_lag_and_offset(sensor_t_ns: np.ndarray, sensor_x: np.ndarray, target_t_ns: np.ndarray,
                       target_y: np.ndarray, *, rate_hz: float, center_s: float,
                       search_s: tuple[float, float] = _SEARCH_S, taus_s: Sequence[float] = LAG_TAUS_S,
                       smooth_hz: float = 5.0, iterations: int = 2, target_noise: str = "none") -> LagFit:
    """The clock offset fitted jointly with a causal lag model of every sensor channel.

    Each channel ``x_c`` (smoothed, with a constant and a linear drift per stretch removed) is
    modelled as a linear map of the targets seen through its own lag,

        x_c(t) ≈ Σ_k w_ck [L_k y](t - δ) · a_c,   w_ck ≥ 0,  Σ_k w_ck = 1,

    with ``L_0`` the identity (the instantaneous part) and ``L_k`` first-order relaxations with
    the time constants ``taus_s`` (exact zero-order-hold steps).  The weights are non-negative:
    the modelled sensor can be slow, never early, so the part of the alignment that a
    cross-correlation puts into the offset because the sensor is slow is taken out here.  For
    each offset ``δ`` tried, ``a_c`` (least squares) and ``w_c`` (non-negative least squares)
    are fitted alternately; the offset is where the share of the sensors' variance left
    unexplained is least (a 5-ms grid, then a 1-ms grid and a parabola).

    What it rests on: the motion must hold enough of its energy near and above ``1/(2π τ)``
    of the relaxations for an instantaneous response to be told from a relaxing one (steps,
    taps, set-point changes do); a delay shorter than ``min(taus_s)`` stays in the offset
    (:data:`LAG_TAUS_S`); the sensor's response is close to linear in the targets (its own
    static nonlinearity and rate-independent hysteresis are left to the residual).

    Noise in the targets (mocap) is noise in the regressors: fitted by least squares
    (``target_noise="none"``) it makes the smoother relaxations look better than they are and
    the offset early, the more so the less the smoothing removes (5 Hz by default).  With
    ``target_noise="split"`` every run of target frames gives two splines, one through its even
    and one through its odd frames, whose noise is independent where the camera noise is
    independent from frame to frame: the Gram matrices of both fits are their cross products
    (instrumental variables: each half instruments the other; their positive parts), which the
    noise does not bias, and the gains are fitted only along the target directions that the
    stretch moves along above the noise (over 4 times the noise variance that half the two
    splines' difference shows; a 10-s stretch moves a 9-target arm along 4 to 6 of them).
    On the held-out 10-s stretches of ``benchmarks/sensor_clock.py`` (frames from the mocap,
    seeds 0-2) that with 10-Hz smoothing, which :func:`estimate_clock_offset` uses, leaves the
    offset -5.0 to +0.4 ms off (rms 2.5) against -9.9 to +0.2 ms (rms 4.6) by least squares at
    5 Hz; with the noiseless configuration as targets it is -3.0 to +0.2 ms off (what is left is
    the sensors' hysteresis and static nonlinearity, which the linear lag model does not hold);
    on linear relaxing sensors with noiseless targets within 0.5 ms.  Targets resampled
    between frames, or from a tracker that filters its poses, have noise correlated between
    neighbouring samples, which the split removes only in part.

    Parameters
    ----------
    sensor_t_ns : (Ns,) int64 [ns]
    sensor_x : (Ns, C)
        Raw sensors on their own clock.
    target_t_ns : (Nm,) int64 [ns]
    target_y : (Nm, T)
        Targets on the reference clock (NaN where not to be used).
    rate_hz
        Sensor rate [Hz] (the grid of both streams).
    center_s
        Alignment to search around [s] (the cross-correlation's).
    search_s
        ``(low, high)`` offsets tried relative to ``center_s`` [s].
    taus_s
        Relaxation time constants [s].
    smooth_hz
        Zero-phase smoothing of both streams [Hz] (capped at 0.2 × ``rate_hz``; see above).
    iterations
        Alternations of the gain and lag fits per offset tried (each starts from the last).
    target_noise
        ``"none"`` (least squares on all frames) or ``"split"`` (even and odd frames as each
        other's instruments; for targets given on their own frames): :data:`TARGET_NOISE`.

    Returns
    -------
    LagFit

    Raises
    ------
    NotIdentifiableError
        If fewer than ``2 × 0.5 s`` of samples have targets at every offset tried, or (``"split"``)
        the targets move along no direction above their noise.
    """
    sx = np.asarray(sensor_x, dtype=np.float64)
    ty = np.asarray(target_y, dtype=np.float64)
    sx = sx[:, None] if sx.ndim == 1 else sx
    ty = ty[:, None] if ty.ndim == 1 else ty
    st = np.asarray(sensor_t_ns, dtype=np.int64)
    tt = np.asarray(target_t_ns, dtype=np.int64)
    taus = tuple(float(t) for t in taus_s)
    if not taus or any(not np.isfinite(t) or t <= 0 for t in taus):
        raise ParameterError(f"taus_s: expected positive time constants [s], got {taus_s!r}")
    if target_noise not in TARGET_NOISE:
        raise ParameterError(f"target_noise: expected one of {', '.join(map(repr, TARGET_NOISE))}, got "
                             f"{target_noise!r}")
    lo_s, hi_s = float(center_s) + float(search_s[0]), float(center_s) + float(search_s[1])
    h = 1.0 / float(rate_hz)
    gs = uniform_grid(st, rate_hz)
    xg = _grid_values(st, sx, gs)
    fc = min(float(smooth_hz), 0.2 * float(rate_hz))
    split = target_noise == "split"
    pieces = _lag_pieces(gs, xg, tt, ty, rate_hz, fc, lo_s, hi_s, split=split)
    n_fit = sum(len(t) - e for t, _, _, e in pieces)
    if n_fit < int(2 * _EDGE_S * rate_hz):
        raise NotIdentifiableError(
            f"lag model: fewer than {2 * _EDGE_S:g} s of sensor samples have targets at every offset tried "
            f"({1e3 * lo_s:+.0f}..{1e3 * hi_s:+.0f} ms); record a longer stretch")
    # nuisance per piece: a constant and a linear drift, projected out of every column
    sizes = [len(t) - e for t, _, _, e in pieces]
    nuis = np.zeros((n_fit, 2 * len(pieces)))
    row = 0
    for i, n in enumerate(sizes):
        nuis[row:row + n, 2 * i] = 1.0
        nuis[row:row + n, 2 * i + 1] = np.linspace(-1.0, 1.0, n)
        row += n
    Q, _ = np.linalg.qr(nuis)

    def project(a: np.ndarray) -> np.ndarray:
        return a - Q @ (Q.T @ a)

    Z = project(np.concatenate([x[e:] for _, _, x, e in pieces]))
    zn = np.linalg.norm(Z, axis=0)
    if np.any(zn <= 0):
        raise NotIdentifiableError("lag model: a sensor channel does not vary over the fitted stretches")
    Z = Z / zn
    C, K1 = Z.shape[1], 1 + len(taus)
    W = np.zeros((C, K1))
    W[:, 0] = 1.0  # each channel's weights of its instantaneous part and its relaxations (warm-started)

    def features(delta: float) -> list[np.ndarray]:
        """``(K1, N, T)`` targets through the instantaneous part and every relaxation, per spline set."""
        out = []
        for i in range(len(pieces[0][1])):
            parts = []
            for t, splines, _, e in pieces:
                yd = splines[i](t - delta)  # the relaxations run from the stretch's start; the fit begins _EDGE_S later
                parts.append(np.stack([yd] + [_zoh_lowpass(yd, tau, h) for tau in taus])[:, e:])
            L = np.concatenate(parts, axis=1)
            out.append(L - np.einsum("nm,kmt->knt", Q, np.einsum("nm,knt->kmt", Q, L, optimize=True), optimize=True))
        return out

    V: np.ndarray | None = None
    if split:
        # the target directions the stretch moves along above the camera noise: half the difference
        # of the two splines is noise with the covariance of their mean's
        e0, o0 = (f[0] for f in features(float(center_s)))
        m0, d0 = 0.5 * (e0 + o0), 0.5 * (e0 - o0)
        noise = d0.T @ d0
        Ri = np.linalg.inv(np.linalg.cholesky(noise + (1e-12 * np.trace(noise) + 1e-300) * np.eye(noise.shape[0])))
        lam, U = np.linalg.eigh(Ri @ (m0.T @ m0) @ Ri.T)
        if not np.any(lam > _TARGET_SNR_MIN):
            raise NotIdentifiableError("lag model: the targets do not move above their noise over the fitted "
                                       "stretches; record a stretch in which the arm moves")
        V = Ri.T @ U[:, lam > _TARGET_SNR_MIN]
        V = V / np.linalg.norm(V, axis=0)

    def unexplained(delta: float) -> tuple[float, np.ndarray]:
        nonlocal W
        sets = [f @ V for f in features(delta)] if split else features(delta)
        Le, Lo = sets[0], sets[-1]  # with split targets: even and odd frames (independent noise)
        K1_, N, T = Le.shape
        res = np.ones(C)
        for _ in range(max(int(iterations), 1)):
            Be = (W @ Le.reshape(K1_, N * T)).reshape(C, N, T)  # the targets through each channel's lag
            Bo = (W @ Lo.reshape(K1_, N * T)).reshape(C, N, T) if split else Be
            G = np.matmul(Be.transpose(0, 2, 1), Bo)  # split: free of the noise, which is independent
            g = np.matmul(0.5 * (Be + Bo).transpose(0, 2, 1), Z.T[:, :, None])
            if split:
                G = _psd_part(0.5 * (G + G.transpose(0, 2, 1)))
            scale = np.maximum(np.trace(G, axis1=1, axis2=2), 1e-300)[:, None, None] / T
            a = np.linalg.solve(G + 1e-10 * scale * np.eye(T), g)[:, :, 0]  # (C, T) gains
            Ae = np.tensordot(Le, a.T, axes=(2, 0)).transpose(2, 0, 1)  # (C, K1, N)
            Ao = np.tensordot(Lo, a.T, axes=(2, 0)).transpose(2, 0, 1) if split else Ae
            GA = np.matmul(Ae, Ao.transpose(0, 2, 1))
            if split:
                GA = _psd_part(0.5 * (GA + GA.transpose(0, 2, 1)))
            bA = np.matmul(0.5 * (Ae + Ao), Z.T[:, :, None])[:, :, 0]
            for c in range(C):
                w = _nnls_gram(GA[c], bA[c])
                res[c] = max(1.0 - 2.0 * w @ bA[c] + w @ GA[c] @ w, 0.0)
                if w.sum() > 0:
                    W[c] = w / w.sum()
        return float(res.mean()), W.copy()

    coarse = np.arange(lo_s, hi_s + 1e-12, 5e-3)
    prof = [unexplained(d) for d in coarse]
    vals = np.array([p[0] for p in prof])
    k = int(np.argmin(vals))
    on_edge = k == 0 or k == coarse.size - 1
    fine = coarse[k] + np.arange(-3, 4) * 1e-3
    prof_f = [unexplained(d) for d in fine]
    vf = np.array([p[0] for p in prof_f])
    j = int(np.argmin(vf))
    frac = 0.0
    if 0 < j < fine.size - 1:
        a_, b_, c_ = vf[j - 1], vf[j], vf[j + 1]
        den = a_ - 2 * b_ + c_
        frac = float(np.clip(0.5 * (a_ - c_) / den, -0.5, 0.5)) * 1e-3 if den > 0 else 0.0
    best = float(fine[j] + frac)
    weights = prof_f[j][1]
    cand = np.concatenate([coarse, fine])
    order = np.argsort(cand)
    return LagFit(offset_s=best, candidates_s=cand[order], unexplained=np.concatenate([vals, vf])[order],
                  instantaneous=weights[:, 0].copy(), taus_s=taus, weights=weights, on_edge=bool(on_edge))


def estimate_clock_offset(sensor_t_ns: np.ndarray, sensor_x: np.ndarray, target_t_ns: np.ndarray,
                          target_y: np.ndarray, *, rate_hz: float, max_offset_s: float = 0.5,
                          smooth_hz: float = 10.0, min_score: float = 0.2,
                          within_ns: Sequence[tuple[int, int]] | None = None,
                          separate_lag: bool = False) -> ClockOffset:
    """Offset of the sensor clock from the targets' clock, by multichannel cross-correlation.

    Both streams are put on uniform grids at ``rate_hz`` on their own clocks, smoothed by the
    same zero-phase low-pass filter (``smooth_hz``; it moves no peak, it only removes camera
    noise) and differenced (rates of change: slow drift and constant offsets do not matter and
    the correlation peak is sharp).  For every lag ``ℓ`` the cross-correlations ``r_j(ℓ)`` of
    every sensor with target ``j`` give the share of that target's rate of change that a
    linear map of the sensors explains, ``s(ℓ) = Σ_j r_j(ℓ)ᵀ (G_ℓ + εI)⁻¹ r_j(ℓ) / E_ℓ``, with the
    sensors' Gram matrix ``G_ℓ`` and the targets' energy ``E_ℓ`` over the rows paired at that lag
    (correlations by FFT, sums by cumulative sums).  A parabola through the peak and its
    neighbours gives the sub-sample offset.

    That alignment is the clock offset plus the sensors' own low-frequency delay (a
    viscoelastic sensor's relaxation makes its signal late as a whole: 11 to 26 ms on the
    synthetic sessions).  With ``separate_lag`` the offset is then fitted jointly with a causal
    lag model of every channel (:func:`fit_lag_and_offset`): an instantaneous part plus
    relaxations of at least :data:`LAG_TAUS_S` ``[0]``, which can make a sensor slow but never
    early, so the relaxation's share of the delay is taken out of the offset
    (``benchmarks/sensor_clock.py`` prints the figures).  That fit smooths both streams with
    the same ``smooth_hz`` and takes the even and the odd target frames as each other's
    instruments (``target_noise="split"``), so that the camera noise does not make the offset
    early.  A pure delay of the sensor (shorter
    than that) and a clock offset change the data in the same way and stay together.  Where
    the lag cannot be separated (the fit prefers a pure relaxation, or its best offset lies on
    the edge of the search) a :class:`ClockLagWarning` says so, and the cross-correlation's
    alignment is returned (``method="cross-correlation"``).

    Parameters
    ----------
    sensor_t_ns : (Ns,) int64 [ns]
    sensor_x : (Ns, C)
        Raw sensors on their own clock.
    target_t_ns : (Nm,) int64 [ns]
    target_y : (Nm, T)
        Targets on the reference clock (NaN allowed).
    rate_hz
        Grid rate [Hz] (the sensor rate).
    max_offset_s
        Offsets within ``±max_offset_s`` [s] of equal stamps are searched.
    smooth_hz
        Cut-off of the zero-phase smoothing [Hz] (capped at 0.2 × the sample rate; for the lag
        model's split target frames at 0.2 × half the frame rate).
    min_score
        Below this peak score the streams are declared unrelated.
    within_ns
        ``(start, stop)`` sensor-clock stamp spans [ns] (e.g. a recording's training blocks):
        only the target samples with stamps inside them shrunk by ``max_offset_s`` at both ends
        are seen, so that at any offset searched they are of the spans' instants; each span is
        filtered on its own and the first and last ``1 / smooth_hz`` of it dropped (the filter's
        start-up).  The sensors, which are no targets, are used throughout.  Default: every
        sample.
    separate_lag
        Fit the lag model jointly with the offset; False (the default, for now: see
        :func:`fit_lag_and_offset` for what it leaves): the cross-correlation's alignment alone.

    Returns
    -------
    ClockOffset
        ``offset_s`` such that ``sensor stamp = reference stamp + offset_s`` for one instant.

    Warns
    -----
    ClockLagWarning
        The lag could not be separated: the offset includes the sensors' own delay.

    Raises
    ------
    NotIdentifiableError
        If the streams do not overlap, the search range holds too few samples, the peak is
        too low or lies on the edge of the search range.
    """
    from scipy.signal import butter

    sx = np.asarray(sensor_x, dtype=np.float64)
    ty = np.asarray(target_y, dtype=np.float64)
    sx = sx[:, None] if sx.ndim == 1 else sx
    ty = ty[:, None] if ty.ndim == 1 else ty
    st = np.asarray(sensor_t_ns, dtype=np.int64)
    tt = np.asarray(target_t_ns, dtype=np.int64)
    if not np.isfinite(max_offset_s) or max_offset_s <= 0:
        raise ParameterError(f"max_offset_s: expected > 0 s (the search range), got {max_offset_s!r}; for clocks "
                             "that are the same declare the offset instead (clock_offset_s=0, --clock-offset 0)")
    h = 1.0 / float(rate_hz)
    if 2.0 * max_offset_s < 3.0 * h:
        raise NotIdentifiableError(
            f"clock offset: the search range ±max_offset_s = ±{max_offset_s:g} s spans fewer than 3 sensor sample "
            f"intervals of {1e3 * h:.3g} ms, too few to find a correlation peak; widen it to {1.5 * h:.3g} s or "
            "more, or declare the offset (clock_offset_s, --clock-offset; 0 for clocks that are the same)"
        )
    margin_ns = int(round(max_offset_s * 1e9))
    if within_ns is not None:  # no other target sample is seen, not even by the interpolation
        ty = np.where(_inside(tt, within_ns, margin_ns)[:, None], ty, np.nan)
    gs = uniform_grid(st, rate_hz)
    gm = uniform_grid(tt, rate_hz)
    xg, yg = _grid_values(st, sx, gs), _grid_values(tt, ty, gm)
    use_x, use_y = np.all(np.isfinite(xg), axis=1), np.all(np.isfinite(yg), axis=1)
    fc = min(float(smooth_hz), 0.2 * float(rate_hz))
    keep_y = use_y.copy()
    if within_ns is not None:
        # targets: those of the spans' instants at every offset searched, each span filtered on its
        # own and its ends (1/fc: over 4 time constants of the 2nd-order filter's start-up) dropped;
        # the sensors are no targets: their whole stream is used
        use_y &= _inside(gm, within_ns, margin_ns)
        keep_y &= _inside(gm, within_ns, margin_ns + int(round(1e9 / fc)))
    use_x, gs, xg = _usable_span(use_x, gs, xg)
    use_y, gm, yg, keep_y = _usable_span(use_y, gm, yg, keep_y)
    if use_x.sum() < 50 or keep_y.sum() < 50:
        raise NotIdentifiableError("clock offset: fewer than 50 valid samples in the sensor or target stream"
                                   + (f" inside the training blocks (each less {2 * max_offset_s:g} s: the search "
                                      "range)" if within_ns is not None else "")
                                   + "; record longer, check for gaps or declare the offset (--clock-offset)")
    sos = butter(2, fc, fs=float(rate_hz), output="sos")
    X, has_x = _rates_on_runs(xg, use_x, sos)
    Y, has_y = _rates_on_runs(yg, use_y, sos, keep=keep_y)
    base = (int(gs[0]) - int(gm[0])) * 1e-9  # offset when grid sample k of both is the same instant
    lo = int(np.ceil((-max_offset_s - base) / h))
    hi = int(np.floor((max_offset_s - base) / h))
    if lo >= X.shape[0] or hi <= -Y.shape[0]:
        raise NotIdentifiableError(
            f"clock offset: the sensor and target streams do not overlap at any offset within ±{max_offset_s:g} s "
            f"(their first stamps are {base:+.3f} s apart); check that they are from the same session, widen "
            "max_offset_s or declare the offset (--clock-offset)"
        )
    lags = np.arange(lo, hi + 1)
    score = _explained(X, Y, has_x, has_y, lags)
    k, frac = _peak(score)
    searched = (base + lo * h, base + hi * h)
    if score[k] < min_score:
        raise NotIdentifiableError(
            f"clock offset: sensors and targets are not correlated at any offset within ±{max_offset_s} s "
            f"(best score {score[k]:.2f} < {min_score}); check that they come from the same session, "
            "widen max_offset_s or declare the offset (--clock-offset)"
        )
    if k == 0 or k == lags.size - 1:
        raise NotIdentifiableError(
            f"clock offset: the correlation peak lies on the edge of the searched range "
            f"{searched[0]:+.3f}..{searched[1]:+.3f} s; widen max_offset_s or declare the offset (--clock-offset)"
        )
    aligned = float(base + (lags[k] + frac) * h)
    xcorr = ClockOffset(offset_s=aligned, score=float(score[k]), resolution_s=h, searched_s=searched,
                        method="cross-correlation")
    if not separate_lag:
        return xcorr
    lo_s = max(_SEARCH_S[0], -max_offset_s - aligned)
    hi_s = min(_SEARCH_S[1], max_offset_s - aligned)
    why = ""
    if hi_s - lo_s < 0.02:
        why = f"the search range ±{max_offset_s:g} s leaves no room around the alignment {1e3 * aligned:+.1f} ms"
    else:
        try:
            fit = fit_lag_and_offset(st, sx, tt, ty, rate_hz=rate_hz, center_s=aligned, search_s=(lo_s, hi_s),
                                     smooth_hz=float(smooth_hz), target_noise="split")
        except NotIdentifiableError as err:
            why = str(err)
        else:
            ok, why = fit.separated()
            if ok:
                return replace(xcorr, offset_s=fit.offset_s, method="lag model", sensor_lag_s=aligned - fit.offset_s)
    warnings.warn(
        f"clock offset: the sensors' lag could not be told from the clock offset ({why}); the offset "
        f"{1e3 * aligned:+.1f} ms is the cross-correlation's and includes the sensors' own delay, so estimates "
        "stamped with it are late by that delay; record a tap or a step from rest with both streams running, "
        "or declare the offset (--clock-offset)", ClockLagWarning, stacklevel=2)
    return replace(xcorr, note=why)


def output_clock_offset(card: Mapping[str, Any], recording: Recording, declared: float | None = None, *,
                        calibrated: float | None = None) -> tuple[float | None, str | None]:
    """The clock offset that puts a recording's estimates on the reference (mocap) clock.

    Parameters
    ----------
    card
        The model card: ``inputs.clock_offset_s`` is the training recordings' offset when they
        agree (:attr:`~sensing.sensors.dataset.SensorDataset.clock_offset_s`), else None.
    recording
        Its manifest's ``sensor_clock_offset_s`` (``metadata["manifest"]``), if any.
    declared
        ``sensor stamp - reference stamp`` [s] given for this recording.
    calibrated
        The offset [s] estimated on this session's calibration stretch with mocap (its
        :class:`~sensing.sensors.calibration.ChannelMap` ``quality["clock_offset_s"]``): it holds
        for every recording of the session logged on the same two clocks.

    Returns
    -------
    offset_s : float or None
        [s]; None when none is known (the estimates stay on the sensor clock).
    source : str or None
        ``"declared"``, ``"manifest"``, ``"calibration stretch"`` or ``"model card"``, the first
        known in that order.
    """
    man = recording.metadata.get("manifest")
    for value, source in ((declared, "declared"),
                          (man.get("sensor_clock_offset_s") if isinstance(man, Mapping) else None, "manifest"),
                          (calibrated, "calibration stretch"),
                          (card.get("inputs", {}).get("clock_offset_s"), "model card")):
        if value is not None:
            if isinstance(value, bool) or not np.isfinite(float(value)):
                raise DataError(f"clock offset ({source}): expected a finite number of seconds, got {value!r}")
            return float(value), source
    return None, None


def map_delays(offsets: Mapping[str, ClockOffset], fallback: float | None = None) -> dict[str, float]:
    """Recording name -> how far [s] its sensors lag the targets aligned with its clock offset.

    A per-channel affine calibration map (:func:`sensing.sensors.calibration.fit_channel_map`)
    compares each sensor with its expected reading at the same instant.  On a cross-correlation
    offset the sensors' own delay is in the offset, so the pairs are already matched (0 here);
    on a lag-model offset (the true clock) the sensors trail the targets by ``sensor_lag_s``,
    which a map fitted on those pairs would see as misfit (a gain shrunk by the decorrelation,
    and an offset error wherever the session's mean pose differs from the stretch's).  A
    declared offset, or one taken from the training recordings, gets the median of the lags
    separated here, else ``fallback``, else 0.

    Parameters
    ----------
    offsets
        Recording name -> its :class:`ClockOffset`.
    fallback
        Lag [s] for offsets that were not estimated, when none here was separated (e.g. the
        training sessions' median for a new session whose offset is declared).

    Returns
    -------
    dict
        Name -> delay [s] (``>= 0`` for a separated lag, which is never early).
    """
    seen = [o.sensor_lag_s for o in offsets.values() if o.method == "lag model" and np.isfinite(o.sensor_lag_s)]
    other = float(np.median(seen)) if seen else (0.0 if fallback is None else float(fallback))
    out: dict[str, float] = {}
    for name, o in offsets.items():
        if o.method == "lag model" and np.isfinite(o.sensor_lag_s):
            out[name] = float(o.sensor_lag_s)
        elif o.method == "cross-correlation":
            out[name] = 0.0
        else:
            out[name] = other
    return out


def delayed_rows(y: np.ndarray, delay_s: float, rate_hz: float) -> np.ndarray:
    """Rows of a uniformly sampled block taken ``delay_s`` earlier: ``out[k] = y(t_k - delay_s)``.

    Parameters
    ----------
    y : (N, T)
        Samples at ``rate_hz`` [Hz] (NaN allowed: it spreads to the interpolated neighbours).
    delay_s
        [s]; sub-sample delays are interpolated linearly.
    rate_hz
        Sample rate [Hz].

    Returns
    -------
    (N, T) float64
        NaN where ``t_k - delay_s`` lies outside the block.
    """
    y = np.asarray(y, dtype=np.float64)
    if not np.isfinite(delay_s):
        raise ParameterError(f"delay_s: expected a finite number of seconds, got {delay_s!r}")
    if delay_s == 0.0 or y.shape[0] == 0:
        return y.copy()
    pos = np.arange(y.shape[0]) - float(delay_s) * float(rate_hz)
    i0 = np.floor(pos).astype(np.int64)
    frac = (pos - i0)[:, None]
    ok = (i0 >= 0) & (i0 + (frac[:, 0] > 0) <= y.shape[0] - 1)
    a = y[np.clip(i0, 0, y.shape[0] - 1)]
    b = y[np.clip(i0 + 1, 0, y.shape[0] - 1)]
    out = np.where(frac > 0, (1.0 - frac) * a + frac * b, a)
    out[~ok] = np.nan
    return out

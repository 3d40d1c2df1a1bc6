"""The clock offset between a sensor logger and the motion capture, by cross-correlation.

:func:`estimate_clock_offset` finds ``sensor stamp - reference stamp`` of one instant from the
two streams alone (optionally only inside given spans, e.g. a recording's training blocks);
:class:`ClockOffset` records it, or an offset declared or taken from other recordings
(:func:`sensing.sensors.dataset.build_dataset`); :func:`output_clock_offset` is the offset that
puts a model's estimates on the mocap clock.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sensing.io.recording import Recording
from sysid.errors import DataError, NotIdentifiableError, ParameterError

__all__ = ["ClockOffset", "estimate_clock_offset", "output_clock_offset", "CLOCK_AGREEMENT_SAMPLES",
           "uniform_grid", "true_runs"]

CLOCK_AGREEMENT_SAMPLES = 2.0
"""Sensor samples within which the training recordings' clock offsets must agree for their median
to hold for a new session (:attr:`sensing.sensors.dataset.SensorDataset.clock_offset_s`).
Sessions of one sensor set on clocks in a fixed relation give estimates within one sample of
each other (5 ms at 200 Hz on the synthetic arm, ``tests/sensing/sensors/test_sensor_dataset.py``);
unsynchronised loggers differ by tens to hundreds of milliseconds from session to session."""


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
        ``"estimated"`` (cross-correlation, on the recording's training blocks when built by
        :func:`~sensing.sensors.dataset.build_dataset`), ``"declared"`` (given) or ``"training"`` (the training
        recordings' median: a held-out recording, or one without a training block).
    """

    offset_s: float
    score: float
    resolution_s: float
    searched_s: tuple[float, float]
    source: str = "estimated"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``score`` None when not estimated)."""
        return {"offset_s": self.offset_s, "score": self.score if np.isfinite(self.score) else None,
                "resolution_s": self.resolution_s, "searched_s": list(self.searched_s), "source": self.source}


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


def estimate_clock_offset(sensor_t_ns: np.ndarray, sensor_x: np.ndarray, target_t_ns: np.ndarray,
                          target_y: np.ndarray, *, rate_hz: float, max_offset_s: float = 0.5,
                          smooth_hz: float = 10.0, min_score: float = 0.2,
                          within_ns: Sequence[tuple[int, int]] | None = None) -> ClockOffset:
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

    What this measures is the clock offset plus the sensors' own low-frequency response delay
    (a viscoelastic sensor's relaxation makes its signal late as a whole): no method that sees
    only these two streams can tell the two apart, since a clock offset and a pure sensor delay
    change the data in the same way.  The estimate is therefore the alignment at which the
    sensors best explain the targets instantaneously; what a model still lags behind it is what
    :func:`sensing.sensors.metrics.prediction_lag` reports.  For one sensor set the delay part
    is the same in every session, so the offsets of different sessions agree within a few
    milliseconds (``benchmarks/sensor.py`` reports the figures on the synthetic arm).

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
        Cut-off of the zero-phase smoothing [Hz] (capped at 0.2 × the sample rate).
    min_score
        Below this peak score the streams are declared unrelated.
    within_ns
        ``(start, stop)`` sensor-clock stamp spans [ns] (e.g. a recording's training blocks):
        only the target samples with stamps inside them shrunk by ``max_offset_s`` at both ends
        are seen, so that at any offset searched they are of the spans' instants; each span is
        filtered on its own and the first and last ``1 / smooth_hz`` of it dropped (the filter's
        start-up).  The sensors, which are no targets, are used throughout.  Default: every
        sample.

    Returns
    -------
    ClockOffset
        ``offset_s`` such that ``sensor stamp = reference stamp + offset_s`` for one instant.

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
    return ClockOffset(offset_s=float(base + (lags[k] + frac) * h), score=float(score[k]), resolution_s=h,
                       searched_s=searched)


def output_clock_offset(card: Mapping[str, Any], recording: Recording,
                        declared: float | None = None) -> tuple[float | None, str | None]:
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

    Returns
    -------
    offset_s : float or None
        [s]; None when none is known (the estimates stay on the sensor clock).
    source : str or None
        ``"declared"``, ``"manifest"`` or ``"model card"``.
    """
    man = recording.metadata.get("manifest")
    for value, source in ((declared, "declared"),
                          (man.get("sensor_clock_offset_s") if isinstance(man, Mapping) else None, "manifest"),
                          (card.get("inputs", {}).get("clock_offset_s"), "model card")):
        if value is not None:
            if isinstance(value, bool) or not np.isfinite(float(value)):
                raise DataError(f"clock offset ({source}): expected a finite number of seconds, got {value!r}")
            return float(value), source
    return None, None

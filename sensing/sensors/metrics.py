"""How well a sensor regressor tracks the truth: accuracy, delay, and steady versus moving phases.

* :func:`rmse`, :func:`r2_score`: per target, NaN rows ignored;
* :func:`prediction_lag`: the delay of the prediction behind the truth, the peak of their
  cross-correlation refined to a sub-sample by a parabola (positive = the prediction is late);
* :func:`moving_mask`: samples where the truth moves faster than a threshold, so that errors
  can be split into steady and moving phases (seed 000: the static map "approximates the
  configuration at steady state" and "dynamic behaviours are not fully captured");
* :func:`evaluate`: all of it for a set of blocks, as a frozen :class:`RegressionMetrics`;
* :func:`plot_prediction`, :func:`plot_scatter`, :func:`plot_training`: matplotlib figures
  (Agg canvas, no pyplot state).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.errors import DataError, ParameterError, ShapeError

__all__ = [
    "rmse",
    "r2_score",
    "prediction_lag",
    "moving_mask",
    "RegressionMetrics",
    "evaluate",
    "plot_prediction",
    "plot_scatter",
    "plot_training",
]


def _pairs(y_true: Any, y_pred: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    ts = y_true if isinstance(y_true, (list, tuple)) else [y_true]
    ps = y_pred if isinstance(y_pred, (list, tuple)) else [y_pred]
    if len(ts) != len(ps):
        raise ShapeError(f"got {len(ts)} truth blocks and {len(ps)} prediction blocks")
    out = []
    for t, p in zip(ts, ps):
        t = np.asarray(t, dtype=np.float64)
        p = np.asarray(p, dtype=np.float64)
        t = t[:, None] if t.ndim == 1 else t
        p = p[:, None] if p.ndim == 1 else p
        if t.shape != p.shape:
            raise ShapeError(f"truth {t.shape} and prediction {p.shape} differ in shape")
        out.append((t, p))
    if len({t.shape[1] for t, _ in out}) > 1:
        raise ShapeError("blocks have different numbers of targets")
    return out


def rmse(y_true: Any, y_pred: Any, mask: Any = None) -> np.ndarray:
    """Root-mean-square error per target.

    Parameters
    ----------
    y_true, y_pred : (N, T) or lists of such blocks
        Truth and prediction [target units]; rows with NaN in either are skipped per target.
    mask : (N,) bool or list, optional
        Only rows where True count.

    Returns
    -------
    numpy.ndarray
        ``(T,)`` [target units]; NaN for a target without any valid row.
    """
    pairs = _pairs(y_true, y_pred)
    masks = _masks(mask, pairs)
    se = np.zeros(pairs[0][0].shape[1])
    n = np.zeros_like(se)
    for (t, p), m in zip(pairs, masks):
        d = (p - t)[m]
        ok = np.isfinite(d)
        se += (np.where(ok, d, 0.0) ** 2).sum(axis=0)
        n += ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(se / np.maximum(n, 1)), np.nan)


def _masks(mask: Any, pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    if mask is None:
        return [np.ones(t.shape[0], dtype=bool) for t, _ in pairs]
    ms = mask if isinstance(mask, (list, tuple)) else [mask]
    if len(ms) != len(pairs) or any(np.shape(m) != (t.shape[0],) for m, (t, _) in zip(ms, pairs)):
        raise ShapeError("mask: expected one (N,) boolean array per block")
    return [np.asarray(m, dtype=bool) for m in ms]


def r2_score(y_true: Any, y_pred: Any) -> np.ndarray:
    """Coefficient of determination per target, ``1 - SSE/SST`` (NaN rows skipped).

    Returns
    -------
    numpy.ndarray
        ``(T,)`` [1]; 1 is perfect, 0 is as good as the mean.
    """
    pairs = _pairs(y_true, y_pred)
    T = pairs[0][0].shape[1]
    sse, s1, s2, n = (np.zeros(T) for _ in range(4))
    for t, p in pairs:
        ok = np.isfinite(t) & np.isfinite(p)
        sse += (np.where(ok, p - t, 0.0) ** 2).sum(axis=0)
        s1 += np.where(ok, t, 0.0).sum(axis=0)
        s2 += (np.where(ok, t, 0.0) ** 2).sum(axis=0)
        n += ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        sst = s2 - s1 * s1 / n
        return np.where((n > 1) & (sst > 0), 1.0 - sse / sst, np.nan)


def prediction_lag(y_true: Any, y_pred: Any, dt_s: float, *, max_lag_s: float = 0.25) -> tuple[float, np.ndarray]:
    """Delay of the prediction behind the truth, by normalised cross-correlation of rates of change.

    For each target the first differences (rates of change) of truth and prediction are
    cross-correlated with a Pearson normalisation at every lag,
    ``ρ(ℓ) = cov(ṗ[k + ℓ], ṫ[k]) / (σ σ)`` over the samples that overlap at that lag (moments
    pooled over blocks), so that a delayed copy of the truth peaks at exactly its delay (ρ = 1);
    a plain sum of products would be pulled towards zero lag by the edges of finite blocks,
    because the correlation of slowly varying signals is broad.  The pooled lag uses the mean
    of the targets' ``ρ``; the integer peak is refined by a parabola through it and its two
    neighbours.

    Parameters
    ----------
    y_true, y_pred : (N, T) or lists of such blocks
        On a uniform clock of step ``dt_s``; rows with NaN are left out.
    dt_s
        Sample interval [s].
    max_lag_s
        Lags within ``±max_lag_s`` [s] are searched.

    Returns
    -------
    pooled : float
        Lag over all targets [s]; positive when the prediction is late.
    per_target : (T,) numpy.ndarray
        Lag of each target [s] (NaN for a target that does not vary).
    """
    if not np.isfinite(dt_s) or dt_s <= 0:
        raise ParameterError(f"dt_s: expected > 0 s, got {dt_s!r}")
    pairs = _pairs(y_true, y_pred)
    M = max(1, int(round(max_lag_s / dt_s)))
    lags = np.arange(-M, M + 1)
    T = pairs[0][0].shape[1]
    # per lag and target: n, sum a, sum b, sum ab, sum aa, sum bb  (a = prediction rate, b = truth rate)
    S = np.zeros((6, lags.size, T))
    for t, p in pairs:
        ok = np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(p), axis=1)
        for a0, b0 in _runs(ok):
            if b0 - a0 <= 2 * M + 2:
                continue
            tt = np.diff(t[a0:b0], axis=0)
            pp = np.diff(p[a0:b0], axis=0)
            n = tt.shape[0]
            for i, lag in enumerate(lags):
                k0, k1 = max(0, -lag), min(n, n - lag)
                A, B = pp[k0 + lag:k1 + lag], tt[k0:k1]
                S[0, i] += k1 - k0
                S[1, i] += A.sum(axis=0)
                S[2, i] += B.sum(axis=0)
                S[3, i] += (A * B).sum(axis=0)
                S[4, i] += (A * A).sum(axis=0)
                S[5, i] += (B * B).sum(axis=0)
    n, sa, sb, sab, saa, sbb = S
    if not np.any(n > 0):
        raise DataError("prediction_lag: no block is longer than 2 max_lag_s; pass a smaller max_lag_s")
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sab - sa * sb / n
        va = saa - sa * sa / n
        vb = sbb - sb * sb / n
        rho = cov / np.sqrt(va * vb)
    valid = np.all(np.isfinite(rho), axis=0) & np.all(vb > 0, axis=0)
    if not valid.any():
        raise DataError("prediction_lag: the truth (or the prediction) does not vary")
    per = np.array([_parabolic_peak(rho[:, j], lags) * dt_s if valid[j] else np.nan for j in range(T)])
    pooled = _parabolic_peak(np.mean(rho[:, valid], axis=1), lags) * dt_s
    return float(pooled), per


def _parabolic_peak(c: np.ndarray, lags: np.ndarray) -> float:
    k = int(np.argmax(c))
    if k == 0 or k == c.size - 1:
        return float(lags[k])
    a, b, d = c[k - 1], c[k], c[k + 1]
    den = a - 2 * b + d
    frac = 0.5 * (a - d) / den if den < 0 else 0.0
    return float(lags[k] + np.clip(frac, -0.5, 0.5))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    if not mask.any():
        return []
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def moving_mask(y_true: np.ndarray, dt_s: float, *, threshold: float = 1.0, scale: np.ndarray | None = None,
                smooth_s: float = 0.1) -> np.ndarray:
    """Samples where the truth moves: ``max_j |ẏ_j| / σ_j > threshold``.

    The velocity comes from a Savitzky–Golay derivative (quadratic, ``smooth_s`` long) so that
    camera noise does not count as motion.

    Parameters
    ----------
    y_true : (N, T)
        Truth on a uniform clock [target units].
    dt_s
        Sample interval [s].
    threshold
        Normalised speed [1/s] above which a sample is "moving": with the default 1.0, moving
        means covering at least one standard deviation of the target per second.
    scale : (T,), optional
        ``σ_j`` [target units] (default: the standard deviation of ``y_true``).
    smooth_s
        Length of the derivative filter [s].

    Returns
    -------
    numpy.ndarray
        ``(N,)`` bool; rows with NaN are False.
    """
    from scipy.signal import savgol_filter

    y = np.asarray(y_true, dtype=np.float64)
    y = y[:, None] if y.ndim == 1 else y
    sd = np.nanstd(y, axis=0) if scale is None else np.asarray(scale, dtype=np.float64)
    sd = np.where(sd > 0, sd, 1.0)
    win = max(5, int(round(smooth_s / dt_s)) | 1)
    out = np.zeros(y.shape[0], dtype=bool)
    ok = np.all(np.isfinite(y), axis=1)
    for a, b in _runs(ok):
        if b - a < win:
            continue
        v = savgol_filter(y[a:b], win, 2, deriv=1, delta=dt_s, axis=0)
        out[a:b] = np.max(np.abs(v) / sd, axis=1) > threshold
    return out


@dataclass(frozen=True, eq=False)
class RegressionMetrics:
    """Accuracy of one model on a set of blocks.

    Attributes
    ----------
    names, units
        Target names and units.
    rmse : (T,)
        [target units].
    nrmse : (T,)
        RMSE over the standard deviation of the truth [1].
    overall_nrmse
        ``sqrt(mean_j nrmse_j²)`` [1]: one number per model, comparable across units.
    r2 : (T,)
        [1].
    lag_s, lag_per_target_s
        Pooled and per-target delay of the prediction behind the truth [s].
    rmse_steady, rmse_moving : (T,)
        RMSE on steady and on moving samples [target units].
    overall_nrmse_steady, overall_nrmse_moving
        As ``overall_nrmse``, per phase [1].
    moving_fraction
        Share of samples that were moving.
    moving_threshold
        The normalised speed threshold used [1/s].
    n_samples
        Samples evaluated.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    rmse: np.ndarray
    nrmse: np.ndarray
    overall_nrmse: float
    r2: np.ndarray
    lag_s: float
    lag_per_target_s: np.ndarray
    rmse_steady: np.ndarray
    rmse_moving: np.ndarray
    overall_nrmse_steady: float
    overall_nrmse_moving: float
    moving_fraction: float
    moving_threshold: float
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (per-target values keyed by target name)."""
        def per(a: np.ndarray) -> dict[str, float | None]:
            return {n: (None if not np.isfinite(v) else float(v)) for n, v in zip(self.names, a)}

        return {
            "units": dict(zip(self.names, self.units)),
            "rmse": per(self.rmse), "nrmse": per(self.nrmse), "overall_nrmse": float(self.overall_nrmse),
            "r2": per(self.r2), "lag_s": float(self.lag_s), "lag_per_target_s": per(self.lag_per_target_s),
            "rmse_steady": per(self.rmse_steady), "rmse_moving": per(self.rmse_moving),
            "overall_nrmse_steady": float(self.overall_nrmse_steady),
            "overall_nrmse_moving": float(self.overall_nrmse_moving),
            "moving_fraction": float(self.moving_fraction), "moving_threshold_per_s": float(self.moving_threshold),
            "n_samples": int(self.n_samples),
        }


def evaluate(y_true: Sequence[np.ndarray] | np.ndarray, y_pred: Sequence[np.ndarray] | np.ndarray, *,
             rate_hz: float, names: Sequence[str] | None = None, units: Sequence[str] | None = None,
             skip: int = 0, moving_threshold: float = 1.0, max_lag_s: float = 0.25) -> RegressionMetrics:
    """All metrics of a prediction, over one or more blocks.

    Parameters
    ----------
    y_true, y_pred : (N, T) or lists of such blocks
        On a uniform clock at ``rate_hz``.
    rate_hz
        Sample rate [Hz].
    names, units
        Target names and units (default ``t0, t1, ...`` and ``""``).
    skip
        Rows at the start of every block to leave out (the history a windowed model needs;
        pass the same value for every model compared, so all are scored on the same samples).
    moving_threshold
        See :func:`moving_mask` [1/s].
    max_lag_s
        See :func:`prediction_lag` [s].

    Returns
    -------
    RegressionMetrics
    """
    pairs = [(t[skip:], p[skip:]) for t, p in _pairs(y_true, y_pred)]
    pairs = [(t, p) for t, p in pairs if t.shape[0] > 0]
    if not pairs:
        raise DataError(f"evaluate: no sample left after skipping {skip} rows per block")
    ts, ps = [t for t, _ in pairs], [p for _, p in pairs]
    T = ts[0].shape[1]
    names = tuple(names) if names is not None else tuple(f"t{j}" for j in range(T))
    units = tuple(units) if units is not None else ("",) * T
    if len(names) != T or len(units) != T:
        raise ShapeError(f"names/units: expected {T} entries, got {len(names)} and {len(units)}")
    dt = 1.0 / float(rate_hz)
    allt = np.concatenate(ts)
    sd = np.nanstd(allt, axis=0)
    sd_safe = np.where(sd > 0, sd, np.nan)
    err = rmse(ts, ps)
    moving = [moving_mask(t, dt, threshold=moving_threshold, scale=sd) for t in ts]
    steady = [~m & np.all(np.isfinite(t), axis=1) for m, t in zip(moving, ts)]
    r_mov = rmse(ts, ps, moving) if any(m.any() for m in moving) else np.full(T, np.nan)
    r_st = rmse(ts, ps, steady) if any(s.any() for s in steady) else np.full(T, np.nan)
    lag, lag_t = prediction_lag(ts, ps, dt, max_lag_s=max_lag_s)
    nr = err / sd_safe

    def overall(a: np.ndarray) -> float:
        v = (a / sd_safe)[np.isfinite(a / sd_safe)]
        return float(np.sqrt(np.mean(v * v))) if v.size else float("nan")

    n_valid = int(sum(np.all(np.isfinite(t), axis=1).sum() for t in ts))
    n_mov = int(sum(m.sum() for m in moving))
    return RegressionMetrics(
        names=names, units=units, rmse=err, nrmse=nr, overall_nrmse=overall(err), r2=r2_score(ts, ps),
        lag_s=lag, lag_per_target_s=lag_t, rmse_steady=r_st, rmse_moving=r_mov,
        overall_nrmse_steady=overall(r_st), overall_nrmse_moving=overall(r_mov),
        moving_fraction=n_mov / max(n_valid, 1), moving_threshold=float(moving_threshold), n_samples=n_valid,
    )


def _figure(n_rows: int, n_cols: int, size: tuple[float, float]) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    return fig, axes


def plot_prediction(t_s: np.ndarray, y_true: np.ndarray, y_pred: np.ndarray | dict[str, np.ndarray], *,
                    names: Sequence[str], units: Sequence[str], moving: np.ndarray | None = None,
                    title: str = "") -> Any:
    """Prediction(s) against truth over time, one panel per target.

    Parameters
    ----------
    t_s : (N,) [s]
    y_true : (N, T)
    y_pred : (N, T) or dict label -> (N, T)
        One or several models' predictions.
    names, units
        Target names and units (axis labels).
    moving : (N,) bool, optional
        Shaded where the truth moves.
    title
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    preds = y_pred if isinstance(y_pred, dict) else {"prediction": y_pred}
    T = np.asarray(y_true).shape[1]
    fig, axes = _figure(T, 1, (10.0, 1.6 * T + 0.8))
    for j in range(T):
        ax = axes[j, 0]
        if moving is not None and np.any(moving):
            ax.fill_between(t_s, 0, 1, where=moving, transform=ax.get_xaxis_transform(), color="0.9", lw=0)
        ax.plot(t_s, y_true[:, j], color="k", lw=1.2, label="truth")
        for label, p in preds.items():
            ax.plot(t_s, np.asarray(p)[:, j], lw=0.9, label=label)
        ax.set_ylabel(f"{names[j]} [{units[j]}]" if units[j] else names[j])
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].legend(loc="upper right", fontsize="small", ncols=len(preds) + 1)
    if title:
        fig.suptitle(title)
    return fig


def plot_scatter(y_true: np.ndarray, y_pred: np.ndarray, *, names: Sequence[str], units: Sequence[str],
                 title: str = "") -> Any:
    """Prediction against truth, one scatter panel per target, with the identity line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    T = np.asarray(y_true).shape[1]
    cols = min(3, T)
    rows = int(np.ceil(T / cols))
    fig, axes = _figure(rows, cols, (3.2 * cols, 3.0 * rows))
    for j in range(rows * cols):
        ax = axes[j // cols, j % cols]
        if j >= T:
            ax.set_axis_off()
            continue
        t, p = y_true[:, j], y_pred[:, j]
        ok = np.isfinite(t) & np.isfinite(p)
        ax.plot(t[ok], p[ok], ".", ms=1.5, alpha=0.4)
        if ok.any():
            lo, hi = float(min(t[ok].min(), p[ok].min())), float(max(t[ok].max(), p[ok].max()))
            ax.plot([lo, hi], [lo, hi], "k-", lw=0.8)
        u = f" [{units[j]}]" if units[j] else ""
        ax.set_xlabel(f"true {names[j]}{u}")
        ax.set_ylabel(f"predicted{u}")
    if title:
        fig.suptitle(title)
    return fig


def plot_training(history: Sequence[tuple[int, float, float]], best_epoch: int | None = None) -> Any:
    """Training and validation loss per epoch (log scale), with the kept epoch marked.

    Parameters
    ----------
    history
        ``(epoch, train_loss, val_loss)`` rows (a torch regressor's ``history_``).
    best_epoch
        The epoch whose weights were kept.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, axes = _figure(1, 1, (6.0, 3.5))
    ax = axes[0, 0]
    e = [h[0] for h in history]
    ax.semilogy(e, [h[1] for h in history], label="train")
    ax.semilogy(e, [h[2] for h in history], label="validation")
    if best_epoch is not None:
        ax.axvline(best_epoch, color="k", lw=0.8, ls="--", label="kept")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (standardised targets)")
    ax.legend()
    return fig

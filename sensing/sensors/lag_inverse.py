"""Per-session lag normalisation: each channel's fitted relaxation undone, so every session reads alike.

Remounted soft sensors differ between sessions in their lag as well as in their gain and offset:
how much of each channel's response relaxes, and how slowly.  A model trained on a few sessions
sees a new session's lag as an input it has never met.  The lag model of
:func:`sensing.sensors.clock.fit_lag_and_offset` describes each channel as an instantaneous part
plus a non-negative mixture of first-order relaxations,

    F_c = w_c0 + Σ_k w_ck L_k,    L_k: τ_k ẋ = u - x (exact zero-order-hold step),
    Σ_k w_ck = 1,

fitted on a stretch with mocap (a training session's training blocks, a new session's
calibration stretch).  :class:`LagInverse` applies ``F_c⁻¹`` to the channel: a causal, stable
filter (the zeros of such a mixture lie between its poles, inside the unit circle) with unit DC
gain, so offsets and gains pass unchanged and the per-channel affine maps of
:mod:`sensing.sensors.calibration` apply after it as before.  What the sensors read after it is,
up to the fit's error, their instantaneous response, the same dynamic in every session.

What it rests on: the lag is linear (the sensor's static nonlinearity and its rate-independent
hysteresis are left as they are; the inverse of a relaxation acting before a mild nonlinearity
is, to first order, the relaxation's inverse after it); the instantaneous part is not tiny (the
inverse amplifies high frequencies by ``1/w_c0``, so a fitted ``w_c0`` below
``min_instantaneous`` is raised to it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensing.sensors.clock import LAG_TAUS_S, fit_lag_and_offset, true_runs
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError

__all__ = ["LagInverse", "fit_lag_inverse", "median_lag_inverse", "step_response", "MIN_INSTANTANEOUS"]

MIN_INSTANTANEOUS = 0.2
"""Smallest instantaneous share ``w_c0`` a channel's inverse is built with [1] (at most 5× high-
frequency gain).  The synthetic sessions' sensors have 0.5-0.8 (``visco_fraction`` 0.2-0.5)."""

_SEARCH_S = (-0.005, 0.005)
"""Offsets [s] the lag fit searches around the alignment the data already have (the clock offset
was estimated before, with the same lag model)."""


def _bounded(w: np.ndarray, w_min: float) -> np.ndarray:
    """Weights with ``w_0 >= w_min``, the relaxations scaled down to keep the sum 1."""
    w = np.clip(np.asarray(w, dtype=np.float64), 0.0, None)
    w = w / w.sum() if w.sum() > 0 else np.r_[1.0, np.zeros(w.size - 1)]
    if w[0] < w_min:
        rest = w[1:].sum()
        w = np.r_[w_min, w[1:] * (1.0 - w_min) / rest] if rest > 0 else np.r_[1.0, w[1:] * 0.0]
    return w


def step_response(weights: np.ndarray, taus_s: Sequence[float], rate_hz: float, n: int) -> np.ndarray:
    """``(n,)`` response of ``F = w_0 + Σ_k w_k L_k`` to a unit step at sample 0 (from rest at 0).

    ``L_k`` is the exact zero-order-hold step of ``τ_k ẋ = u - x`` at ``rate_hz`` [Hz]
    (``x[i] = d_k x[i-1] + (1 - d_k) u[i-1]``), so ``F`` steps to ``w_0`` and relaxes to 1:
    ``w_0 + Σ_k w_k (1 - d_k^i)``.
    """
    w = np.asarray(weights, dtype=np.float64)
    d = np.exp(-1.0 / (float(rate_hz) * np.asarray(taus_s, dtype=np.float64)))
    if w.shape != (1 + d.size,):
        raise ShapeError(f"lag model: {w.size} weights for {d.size} time constants; expected {1 + d.size}")
    i = np.arange(int(n))[:, None]
    return w[0] + np.sum(w[1:] * (1.0 - d ** i), axis=1)


@dataclass(frozen=True, eq=False)
class LagInverse:
    """The inverse of one session's fitted per-channel lags (see the module docstring).

    Attributes
    ----------
    weights : (C, 1 + K)
        Per channel, the instantaneous share and the relaxations' weights [1] (rows sum to 1,
        first column ``>= min_instantaneous`` as built).
    taus_s : (K,)
        Relaxation time constants [s].
    rate_hz
        Sample rate [Hz] of the streams it filters.
    quality
        JSON-ready details of the fit (``unexplained``, ``offset_s``, ``n_samples``, ...).
    """

    weights: np.ndarray
    taus_s: tuple[float, ...]
    rate_hz: float
    quality: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=np.float64)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "taus_s", tuple(float(t) for t in self.taus_s))
        if w.ndim != 2 or w.shape[1] != 1 + len(self.taus_s) or not np.all(np.isfinite(w)) or np.any(w < 0) \
                or np.any(w[:, 0] <= 0):
            raise DataError(f"lag inverse: expected (C, {1 + len(self.taus_s)}) finite non-negative weights with a "
                            f"positive instantaneous share, got shape {w.shape}; fit it again")
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ParameterError(f"lag inverse: rate_hz must be > 0 Hz, got {self.rate_hz!r}")

    @property
    def n_channels(self) -> int:
        """Number of channels ``C``."""
        return int(self.weights.shape[0])

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``F_c⁻¹`` of every column of a uniformly sampled stream (at rest at each finite run's start).

        Parameters
        ----------
        x : (N, C)
            Consecutive samples at ``rate_hz`` [any unit]; a row with a NaN splits the stream
            (each finite run is filtered on its own, NaN rows stay NaN).

        Returns
        -------
        (N, C) float64
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_channels:
            raise ShapeError(f"lag inverse: fitted for {self.n_channels} channels, the samples have shape {x.shape}; "
                             "use the calibration made for these sensors")
        out = np.full_like(x, np.nan)
        w0 = self.weights[:, 0]
        wk = self.weights[:, 1:]  # (C, K)
        d = np.exp(-1.0 / (float(self.rate_hz) * np.asarray(self.taus_s)))[None, :]  # (1, K)
        # x = w0 u + Σ_k w_k s_k with s_k[i] = d_k s_k[i-1] + (1 - d_k) u[i-1]: the relaxations'
        # states hold only past inputs, so u[i] = (x[i] - Σ_k w_k s_k[i]) / w0, exactly and stably
        for a, b in true_runs(np.all(np.isfinite(x), axis=1)):
            s = np.repeat(x[a][:, None], d.shape[1], axis=1)  # at rest: every state at the first value
            for i in range(a, b):
                u = (x[i] - np.sum(wk * s, axis=1)) / w0
                out[i] = u
                s = d * s + (1.0 - d) * u[:, None]
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"weights": self.weights.tolist(), "taus_s": list(self.taus_s), "rate_hz": float(self.rate_hz),
                "quality": dict(self.quality)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LagInverse:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(weights=np.asarray(d["weights"], dtype=np.float64), taus_s=tuple(d["taus_s"]),
                       rate_hz=float(d["rate_hz"]), quality=dict(d.get("quality", {})))
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"lag inverse record is incomplete ({err}); calibrate again") from err


def fit_lag_inverse(t_ns: np.ndarray | Sequence[np.ndarray], x: np.ndarray | Sequence[np.ndarray],
                    y: np.ndarray | Sequence[np.ndarray], *, rate_hz: float,
                    taus_s: Sequence[float] = LAG_TAUS_S, min_instantaneous: float = MIN_INSTANTANEOUS,
                    name: str = "calibration stretch") -> LagInverse:
    """Fit every channel's lag on aligned sensor and target samples and return its inverse.

    Parameters
    ----------
    t_ns : (N,) int64 [ns] or blocks
        Sample stamps (sensor clock) of ``x`` and ``y`` (blocks may leave gaps between them).
    x : (N, C) or blocks
        Raw sensors [raw unit].
    y : (N, T) or blocks
        Targets at the same instants, already aligned with the sensors' clock offset (NaN where
        missing).
    rate_hz
        Sample rate [Hz].
    taus_s
        Relaxation time constants [s] of the lag model.
    min_instantaneous
        Smallest instantaneous share the inverse is built with (see :data:`MIN_INSTANTANEOUS`).
    name
        For messages.

    Returns
    -------
    LagInverse

    Raises
    ------
    NotIdentifiableError
        Too short a stretch (from :func:`~sensing.sensors.clock.fit_lag_and_offset`).
    """
    ts = [np.asarray(t_ns, dtype=np.int64)] if isinstance(t_ns, np.ndarray) else [np.asarray(a) for a in t_ns]
    xs = [np.asarray(x, dtype=np.float64)] if isinstance(x, np.ndarray) else [np.asarray(a) for a in x]
    ys = [np.asarray(y, dtype=np.float64)] if isinstance(y, np.ndarray) else [np.asarray(a) for a in y]
    if not 0.0 < float(min_instantaneous) <= 1.0:
        raise ParameterError(f"min_instantaneous: expected a share in (0, 1], got {min_instantaneous!r}")
    if not ts or len(ts) != len(xs) or len(xs) != len(ys):
        raise ShapeError(f"{name}: expected as many stamp, sensor and target blocks, got {len(ts)}, {len(xs)}, "
                         f"{len(ys)}")
    for t, a, b in zip(ts, xs, ys):
        if not (t.shape[0] == a.shape[0] == b.shape[0]):
            raise ShapeError(f"{name}: a block has {t.shape[0]} stamps, {a.shape[0]} sensor and {b.shape[0]} target "
                             "rows; they must be the same samples")
    order = np.argsort([int(t[0]) if t.size else 0 for t in ts], kind="stable")
    # the lag fit splits its stretches where the target stamps jump (a gap between blocks)
    T = np.concatenate([ts[i] for i in order])
    X = np.concatenate([xs[i] for i in order])
    Y = np.concatenate([ys[i] for i in order])
    try:
        fit = fit_lag_and_offset(T, X, T, Y, rate_hz=rate_hz, center_s=0.0, search_s=_SEARCH_S, taus_s=taus_s)
    except NotIdentifiableError as err:
        raise NotIdentifiableError(f"{name}: {err}") from err
    W = np.stack([_bounded(w, float(min_instantaneous)) for w in fit.weights])
    quality = {"offset_s": float(fit.offset_s), "unexplained": float(np.min(fit.unexplained)),
               "instantaneous_fitted": fit.instantaneous.tolist(), "n_samples": int(X.shape[0]),
               "min_instantaneous": float(min_instantaneous)}
    return LagInverse(weights=W, taus_s=tuple(taus_s), rate_hz=float(rate_hz), quality=quality)


def median_lag_inverse(inverses: Sequence[LagInverse] | Mapping[str, LagInverse]) -> LagInverse:
    """Per channel the median weights of several sessions' inverses (renormalised): a session's typical lag.

    For a session that is not calibrated with mocap (no lag fit), as the training sessions'
    median map serves its gains.
    """
    inv = list(inverses.values()) if isinstance(inverses, Mapping) else list(inverses)
    if not inv:
        raise DataError("lag inverse: no sessions to take a median from")
    first = inv[0]
    if any(i.taus_s != first.taus_s or i.weights.shape != first.weights.shape or i.rate_hz != first.rate_hz
           for i in inv):
        raise DataError("lag inverse: the sessions' inverses differ in channels, time constants or rate; fit them "
                        "with the same settings")
    W = np.median(np.stack([i.weights for i in inv]), axis=0)
    W = W / W.sum(axis=1, keepdims=True)
    return LagInverse(weights=W, taus_s=first.taus_s, rate_hz=first.rate_hz, quality={"from_sessions": len(inv)})

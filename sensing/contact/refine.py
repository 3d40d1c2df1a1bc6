"""Plateau and peak forces re-estimated once an event has ended (offline, over the event window).

The online detector reports each event's force from the causal residual: what a controller has at
that sample, but late (the causal state estimate lags the frames by a few samples) and noisy.
Once the event is over, the recording around it is known, and the force can be estimated again
from a residual computed with the offline state estimate (the Rauch-Tung-Striebel smoother of
:func:`sensing.mocap.estimate.experiment_from_recording`; on 100-Hz mocap about four times less
noise and no lag).  That residual still passes ``tau_ext`` through the observer's low-pass
(``K_O``), so the re-estimate is the band-limited force, as before.

Only the force is re-estimated: the event's start, end, segment, arc and isolation stay those of
the causal detector.  The plateau is the mean of the weighted least-squares force
(:func:`sensing.contact.isolation.force_track`) over every sample in ``[start_s, end_s]``; the peak
the ``peak_window_s`` mean where the force along the plateau's direction is largest (located on a
three times longer mean, :func:`peak_window`).  The offset and the weighting
covariance are those of the offline residual outside every event (0.3 s margins): its own free
motion.  The observable directions are those of the force's geometry (``rcond``) less, where the
Jacobian is poorly conditioned, the weaker one when its error over a peak window exceeds
:data:`SNR_DROP` of the peak force: a component that is mostly error is reported as 0 and left
out of ``observable_directions``, as a geometrically unobservable one is.  That error is the
covariance of peak-window means of the free residual (:func:`window_covariance`) mapped through
the contact's least-squares force: besides the sensor noise, which averages out over the window,
it holds the part that does not, the model error of the identified parameters, which the weak
direction (about ``cond(J_c)`` times more sensitive) amplifies most.  (With too little free
motion for 20 windows: the per-sample covariance over ``CORR_SAMPLES`` samples per independent
one, the sensor noise alone.)  The online figures stay in ``extra["online_mean_force_N"]``,
``extra["online_peak_force_N"]``; ``extra["weak_direction_sd_N"]`` is that error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sensing.contact.isolation import force_track
from sensing.contact.records import ContactEvent
from sysid.errors import DataError, ShapeError
from sysid.model.params import ArmParams

__all__ = ["refine_forces", "window_covariance", "peak_window", "MARGIN_S"]

MARGIN_S = 0.3
"""[s] Samples this close to an event are not free motion for the offset and covariance."""

SNR_DROP = 0.25
"""The weaker force direction is reported unobservable where its noise over a peak window exceeds
this fraction of the peak force."""

CORR_SAMPLES = 3.0
"""Samples per independent one in the offline residual (its low-pass, ``1/K_O`` ~ 33 ms at 100 Hz)."""


def peak_window(f: np.ndarray, u: np.ndarray, w: int) -> tuple[np.ndarray, int]:
    """The peak force of a track ``f (N, 2)`` [N]: the mean over ``w`` samples around the sample
    where ``f . u`` averaged over ``3 w`` samples is largest, and that sample's index.

    Locating the peak on the longer average keeps the choice from following the noise: the largest
    of many noisy ``w``-sample means along ``u`` is biased upward, and its component across ``u``
    is the noise that happened to come with it.
    """
    n_s = f.shape[0]
    w = int(min(max(1, w), n_s))
    wl = int(min(3 * w, n_s))
    mag = np.convolve(f @ u, np.ones(wl) / wl, mode="same")
    kp = int(np.argmax(mag))
    lo = int(min(max(0, kp - w // 2), n_s - w))
    return f[lo: lo + w].mean(axis=0), kp


def window_covariance(t: np.ndarray, tau: np.ndarray, free: np.ndarray, w: int, min_windows: int = 20
                      ) -> np.ndarray | None:
    """Covariance ``(n, n)`` [N^2 m^2] of ``w``-sample means of the free residual ``tau (N, n)``.

    Means over every ``w`` consecutive samples inside each gap-free run of ``free (N,)`` samples
    (times ``t (N,)`` [s]); None with fewer than ``min_windows`` independent windows' worth
    (``count / w``).  Unlike the per-sample covariance scaled by the samples per independent one,
    this keeps the part of the residual that does not average out over a window: the model error
    of the identified parameters, which changes slowly with the motion.
    """
    from sensing.contact.noise import contiguous_pieces

    means, looks = [], 0.0
    idx = np.flatnonzero(free)
    if idx.size < w:
        return None
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    for run in np.split(idx, breaks):
        tr = t[run]
        for a, b in contiguous_pieces(tr):
            seg = tau[run[a:b]]
            if seg.shape[0] < w:
                continue
            c = np.cumsum(np.vstack([np.zeros((1, seg.shape[1])), seg]), axis=0)
            means.append((c[w:] - c[:-w]) / w)
            looks += seg.shape[0] / w
    if looks < min_windows:
        return None
    m = np.vstack(means)
    return np.cov(m.T)


def _direction_sd(params: ArmParams, q: np.ndarray, segment: int, arc: float, directions: np.ndarray,
                  chol: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Standard deviation [N] of the whitened least-squares force (:func:`force_track`) at
    configuration ``q (n,)`` along each row of ``directions (2, 2)`` for a residual error of
    covariance ``cov (n, n)`` [N^2 m^2]."""
    from sysid.model.planar import PlanarPCC

    a = np.linalg.solve(chol, PlanarPCC(params).jacobian(q, int(segment), float(arc)).T)  # (n, 2)
    g = np.linalg.pinv(a) @ np.linalg.inv(chol)  # (2, n): force per unit residual
    cf = g @ cov @ g.T
    return np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", directions, cf, directions), 0.0))


def refine_forces(params: ArmParams, events: Sequence[ContactEvent], t_s: Any, q: Any, tau: Any, *,
                  peak_window_s: float = 0.1, rcond: float = 0.05, source: str = "rts",
                  window_error: bool = True) -> list[ContactEvent]:
    """Events with plateau and peak forces from an offline residual (module notes).

    Parameters
    ----------
    params
        The arm.
    events
        The detector's events (times in the seconds of ``t_s``).
    t_s : (N,) [s]
        Sample times of the offline residual.
    q : (N, n) [rad]
        Offline configuration estimate.
    tau : (N, n) [N m]
        Offline observer residual.
    peak_window_s : [s]
        Window of the peak force.
    rcond
        Relative singular-value cut of the force (:mod:`sensing.contact.isolation`).
    source
        Written to each event's ``extra["force_source"]``.
    window_error
        Judge the weak direction by the covariance of window means of the free residual (module
        notes); False: by the per-sample covariance over ``CORR_SAMPLES`` (sensor noise alone).

    Returns
    -------
    list of ContactEvent

    Raises
    ------
    DataError
        Fewer than 20 free samples to take the offset and covariance from.
    """
    t = np.asarray(t_s, dtype=np.float64).ravel()
    q = np.asarray(q, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    if q.shape != tau.shape or q.ndim != 2 or q.shape[0] != t.size:
        raise ShapeError(f"refine_forces: t (N,), q and tau (N, n) must agree, got {t.shape}, {q.shape}, {tau.shape}")
    if not events:
        return []
    free = np.all(np.isfinite(tau), axis=1)
    for e in events:
        free &= ~((t >= e.start_s - MARGIN_S) & (t <= e.end_s + MARGIN_S))
    if int(free.sum()) < 20:
        raise DataError(f"refine_forces: {int(free.sum())} free samples outside the events; need 20 or more")
    mu = tau[free].mean(axis=0)
    cov = np.cov(tau[free].T)
    chol = np.linalg.cholesky(cov + 1e-12 * np.trace(cov) / cov.shape[0] * np.eye(cov.shape[0]))
    dt = float(np.median(np.diff(t)))
    w0 = max(1, round(peak_window_s / dt))
    cov_w = window_covariance(t, tau, free, w0) if window_error else None
    out = []
    for e in events:
        idx = np.flatnonzero((t >= e.start_s - 1e-9) & (t <= e.end_s + 1e-9) & np.all(np.isfinite(tau), axis=1))
        if idx.size == 0:
            out.append(e)
            continue
        ft = force_track(params, q[idx], tau[idx] - mu, chol, e.segment, e.arc_length_m, rcond=rcond)
        f = ft.force
        f_mean = f.mean(axis=0)
        w = int(min(max(1, round(peak_window_s / dt)), idx.size))
        u = f_mean / max(float(np.hypot(*f_mean)), 1e-300)
        f_peak, kp = peak_window(f, u, w)
        # the weaker direction is reported only where its error over a peak window stays below
        # SNR_DROP of the peak force (module notes)
        keep = ft.observable[kp].copy()
        if cov_w is not None and w == w0:
            sd_w = _direction_sd(params, q[idx[kp]], e.segment, e.arc_length_m, ft.directions[kp], chol, cov_w)
        else:
            sd_w = 1.0 / np.maximum(ft.singular[kp], 1e-300) * math.sqrt(CORR_SAMPLES / w)
        dropped = False
        if keep.all() and sd_w[1] > SNR_DROP * float(np.hypot(*f_peak)):
            keep[1] = False
            dropped = True
            v = ft.directions[:, 0, :]  # (N, 2) the strong direction per sample
            f = np.einsum("ni,ni->n", f, v)[:, None] * v
            f_mean = f.mean(axis=0)
            u = f_mean / max(float(np.hypot(*f_mean)), 1e-300)
            f_peak, kp = peak_window(f, u, w)
        extra = dict(e.extra)
        extra.update({"online_mean_force_N": list(e.mean_force_N), "online_peak_force_N": list(e.peak_force_N),
                      "online_observable_directions": [list(d) for d in e.observable_directions],
                      "force_source": source, "condition_median": float(np.median(ft.condition)),
                      "weak_direction_dropped": dropped, "weak_direction_sd_N": float(sd_w[1]),
                      "window_error": "window means of the free residual" if cov_w is not None and w == w0
                      else "per-sample noise"})
        dirs = tuple((float(ft.directions[kp, i, 0]), float(ft.directions[kp, i, 1])) for i in range(2) if keep[i])
        sd = tuple(float(1.0 / ft.singular[kp, i]) for i in range(2) if keep[i])
        out.append(dataclasses.replace(
            e, mean_force_N=(float(f_mean[0]), float(f_mean[1])), peak_force_N=(float(f_peak[0]), float(f_peak[1])),
            peak_force_norm_N=float(math.hypot(*f_peak)), peak_time_s=float(t[idx[kp]]),
            condition=float(ft.condition[kp]), observable_directions=dirs, force_sd_N=sd, extra=extra))
    return out

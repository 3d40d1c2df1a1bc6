"""Contact detection, isolation and force estimation from observer residuals.

Reading an event
----------------
The observers give τ̂_ext (N, n): the generalised torque the model cannot explain.  A point force f
on segment j (0-based) at arc length s enters as τ_ext = J(q; j, s)ᵀ f, and the Jacobian of a point
on segment j has zero columns beyond j, so **a contact on segment j shows in the residuals of
segments 0..j and not beyond**.  That isolates the segment: the deepest segment whose residual
exceeds its threshold.  The force follows from f̂ = (J_cᵀ)⁺ τ̂ (least squares over the 2 force
components); its conditioning ``cond(J_c)`` says how well the 2-D force is determined (a contact
on the first segment, with one residual component, determines only the force's moment).

Thresholds
----------
:func:`calibrate_thresholds` takes the residual of a stretch of *free motion* (no contact, with the
same kind of commands as the use case) and sets, per segment,
``threshold_i = |mean_i| + margin · max_t |r_i(t) − mean_i|``.  With ``margin > 1`` the calibration
data itself produces no alarm; the false-alarm rate on new free motion is then governed by how
representative the calibration run is (report it with :func:`false_alarm_rate` on held-out free
motion).  A Gaussian rule ``|mean_i| + z σ_i`` with ``z`` from a per-sample false-alarm probability
is available as ``method="gaussian"`` for long, stationary calibration runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import norm

from sysid.errors import DataError, ParameterError, ShapeError
from sysid.params import ArmParams

__all__ = [
    "Thresholds",
    "ContactEvent",
    "calibrate_thresholds",
    "detect_events",
    "estimate_force",
    "false_alarm_rate",
]


@dataclass(frozen=True, eq=False)
class Thresholds:
    """Per-segment detection thresholds [N m] and how they were set."""

    values: np.ndarray
    offset: np.ndarray
    method: str
    margin: float
    calibration_s: float

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return {"values_Nm": self.values.tolist(), "offset_Nm": self.offset.tolist(),
                "method": self.method, "margin": self.margin, "calibration_s": self.calibration_s}


@dataclass(frozen=True)
class ContactEvent:
    """One detected contact.

    Attributes
    ----------
    start_s, end_s
        First sample above threshold and first sample back below the release level [s].
    segment
        Contact segment (0-based): the deepest segment whose residual crossed its threshold.
    arc_length_m
        Contact point along that segment [m] (segment end unless searched).
    peak_force_N, mean_force_N
        Force vectors [N] in the base frame at the residual peak and averaged over the event.
    peak_tau_Nm
        τ̂_ext at the peak (n,) [N m].
    condition
        Condition number of the contact Jacobian at the peak (∞ if rank deficient).
    """

    start_s: float
    end_s: float
    segment: int
    arc_length_m: float
    peak_force_N: tuple[float, float]
    mean_force_N: tuple[float, float]
    peak_tau_Nm: tuple[float, ...]
    condition: float

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return asdict(self)


def calibrate_thresholds(
    tau_free: np.ndarray,
    *,
    t: np.ndarray | None = None,
    method: str = "max",
    margin: float = 1.5,
    false_alarm_per_sample: float = 1e-6,
    skip_s: float = 0.0,
) -> Thresholds:
    """Thresholds from the residual of a free-motion recording.

    Parameters
    ----------
    tau_free
        ``(N, n)`` residual τ̂_ext during free motion [N m].
    t
        ``(N,)`` times [s] (needed for ``skip_s``).
    method
        ``"max"`` (margin × largest deviation) or ``"gaussian"`` (z·σ with z for the given per-sample
        false-alarm probability, two-sided).
    margin
        Safety factor for ``"max"`` (> 1).
    skip_s
        Initial transient of the observer to ignore [s].
    """
    r = np.asarray(tau_free, dtype=float)
    if r.ndim != 2 or r.shape[0] < 10:
        raise ShapeError(f"calibrate_thresholds: need (N >= 10, n) free-motion residuals, got {r.shape}")
    if t is not None and skip_s > 0:
        r = r[np.asarray(t) - np.asarray(t)[0] >= skip_s]
    if not np.all(np.isfinite(r)):
        raise DataError("calibrate_thresholds: residuals hold NaN/inf")
    mean = r.mean(axis=0)
    dev = r - mean
    if method == "max":
        if margin <= 1:
            raise ParameterError(f"margin must be > 1, got {margin}")
        spread = margin * np.max(np.abs(dev), axis=0)
    elif method == "gaussian":
        z = norm.isf(false_alarm_per_sample / 2)
        spread = z * dev.std(axis=0, ddof=1)
    else:
        raise ParameterError(f"method must be 'max' or 'gaussian', got {method!r}")
    dur = float(np.ptp(t)) if t is not None else float("nan")
    values = np.abs(mean) + np.maximum(spread, 1e-12)
    return Thresholds(values=values, offset=mean, method=method, margin=margin, calibration_s=dur)


def false_alarm_rate(t: np.ndarray, tau: np.ndarray, thresholds: Thresholds) -> float:
    """Fraction of samples of a (free-motion) residual that would raise an alarm."""
    above = np.any(np.abs(np.asarray(tau) - thresholds.offset) > thresholds.values, axis=1)
    return float(above.mean())


def estimate_force(
    model, q: np.ndarray, tau: np.ndarray, segment: int, *, arc_length: float | None = None,
    search: int = 0,
) -> tuple[np.ndarray, float, float]:
    """Force at a contact point from τ̂: f̂ = (J_cᵀ)⁺ τ̂.

    Parameters
    ----------
    model
        :class:`sysid.model.PlanarPCC`.
    q
        ``(n,)`` configuration [rad].
    tau
        ``(n,)`` external torque estimate [N m].
    segment
        Contact segment (0-based).
    arc_length
        Contact point along the segment [m]; default the segment end.
    search
        If > 0 and ``arc_length`` is None, try that many points along the segment and keep the one
        whose Jᵀ f̂ best explains τ̂ (useful when the contact point is unknown and j ≥ 1).

    Returns
    -------
    force : numpy.ndarray
        ``(2,)`` [N] in the base frame.
    arc_length : float
        The contact point used [m].
    condition : float
        Condition number of J_c.
    """
    L = float(model.params.lengths[segment])
    cands = [L if arc_length is None else float(arc_length)]
    if arc_length is None and search > 0:
        cands = list(np.linspace(L / search, L, search))
    best = None
    for s in cands:
        J = model.jacobian(q, segment, s)  # (2, n)
        f, *_ = np.linalg.lstsq(J.T, tau, rcond=None)
        res = float(np.linalg.norm(J.T @ f - tau))
        sv = np.linalg.svd(J, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 1e-14 * max(sv[0], 1e-300) else float("inf")
        if best is None or res < best[0] - 1e-15:
            best = (res, f, s, cond)
    return best[1], best[2], best[3]


def detect_events(
    t: np.ndarray,
    q: np.ndarray,
    tau: np.ndarray,
    thresholds: Thresholds,
    params: ArmParams,
    *,
    min_duration_s: float = 0.02,
    release: float = 0.5,
    merge_gap_s: float = 0.05,
    search: int = 0,
) -> list[ContactEvent]:
    """Find contact events in a residual.

    A sample is *active* when some segment's |τ̂_i − offset_i| exceeds its threshold; an event lasts
    from the first active sample until the residual falls below ``release`` × threshold on every
    segment; events shorter than ``min_duration_s`` are dropped and events closer than
    ``merge_gap_s`` are merged.

    Parameters
    ----------
    t
        ``(N,)`` [s].
    q
        ``(N, n)`` configuration [rad] (for the contact Jacobian).
    tau
        ``(N, n)`` τ̂_ext [N m].
    thresholds
        From :func:`calibrate_thresholds`.
    params
        The arm (for the contact Jacobian).
    """
    from sysid.model import PlanarPCC

    t = np.asarray(t, float)
    tau = np.asarray(tau, float)
    q = np.asarray(q, float)
    if tau.shape != q.shape or tau.shape[0] != t.size:
        raise ShapeError(f"detect_events: t (N,), q and tau (N, n) must agree, got {t.shape}, {q.shape}, {tau.shape}")
    if tau.shape[1] != thresholds.values.size:
        raise ShapeError(
            f"detect_events: thresholds are for {thresholds.values.size} segments, residual has {tau.shape[1]}"
        )
    model = PlanarPCC(params)
    dev = np.abs(tau - thresholds.offset)
    ratio = dev / thresholds.values
    active = np.any(ratio > 1.0, axis=1)
    quiet = np.all(ratio < release, axis=1)
    spans: list[list[int]] = []
    k, N = 0, t.size
    while k < N:
        if active[k]:
            start = k
            j = k + 1
            while j < N and not quiet[j]:
                j += 1
            spans.append([start, min(j, N - 1)])
            k = j + 1
        else:
            k += 1
    merged: list[list[int]] = []
    for sp in spans:
        if merged and t[sp[0]] - t[merged[-1][1]] < merge_gap_s:
            merged[-1][1] = sp[1]
        else:
            merged.append(sp)
    events: list[ContactEvent] = []
    for a, b in merged:
        if t[b] - t[a] < min_duration_s:
            continue
        sl = slice(a, b + 1)
        peak = a + int(np.argmax(np.max(ratio[sl], axis=1)))
        over = np.flatnonzero(np.max(ratio[sl], axis=0) > 1.0)
        seg = int(over.max()) if over.size else int(np.argmax(ratio[peak]))
        f_peak, s_c, cond = estimate_force(model, q[peak], tau[peak] - thresholds.offset, seg, search=search)
        idx = np.arange(a, b + 1)
        above = idx[np.any(ratio[idx] > 1.0, axis=1)]
        fs = [estimate_force(model, q[i], tau[i] - thresholds.offset, seg, arc_length=s_c)[0] for i in above]
        f_mean = np.mean(fs, axis=0) if fs else f_peak
        events.append(ContactEvent(
            start_s=float(t[a]), end_s=float(t[b]), segment=seg, arc_length_m=float(s_c),
            peak_force_N=(float(f_peak[0]), float(f_peak[1])),
            mean_force_N=(float(f_mean[0]), float(f_mean[1])),
            peak_tau_Nm=tuple(float(x) for x in tau[peak]), condition=cond,
        ))
    return events


def events_table(events: Sequence[ContactEvent]) -> list[dict]:
    """Events as rows for CSV/JSON output."""
    rows = []
    for e in events:
        rows.append({"start_s": e.start_s, "end_s": e.end_s, "segment": e.segment,
                     "arc_length_m": e.arc_length_m, "peak_fx_N": e.peak_force_N[0],
                     "peak_fy_N": e.peak_force_N[1], "mean_fx_N": e.mean_force_N[0],
                     "mean_fy_N": e.mean_force_N[1], "condition": e.condition})
    return rows

"""Contact detection, isolation and force estimation from observer residuals.

The observers of :mod:`sensing.contact.observer` give ``tau_hat (N, n)``: the generalised torque [N m] the
model cannot explain.  This module turns it into contact events.

Thresholds (:func:`calibrate_thresholds`)
-----------------------------------------
Residuals of a stretch of *free motion* (no contact, the same kind of commands as the use case)
set, per segment ``i``, an offset ``o_i`` (their mean: a constant model bias) and a threshold
``h_i`` on ``|tau_hat_i - o_i|``:

* ``method="max"`` (default): ``h_i = margin * max_t |tau_hat_i(t) - o_i|``.  Model mismatch makes
  free-motion residuals correlated with the motion and far from Gaussian, so the largest
  deviation seen is the honest statistic.  With ``margin = 1`` a new free run of the same length
  as the calibration exceeds it with probability about 1/2 (the larger of two exchangeable maxima);
  the margin (default 1.5) buys the false-alarm rate, which :func:`false_alarm_rate` measures on
  held-out free motion (the acceptance tests: no alarm in 60 s of random-step motion).
* ``method="gaussian"``: ``h_i = z s_i`` with ``s_i`` the standard deviation and ``z`` the
  two-sided normal quantile for a per-sample false-alarm probability ``p = rate * dt / n``
  (``rate`` the wanted false alarms per second, Bonferroni over the ``n`` segments).  Residual
  samples are correlated (low-passed), so the true rate is lower than ``rate``; the rule is
  right for stationary noise-dominated residuals, optimistic when model mismatch dominates.

A sample is *active* when some ``|tau_hat_i - o_i| > h_i``.

Isolation
---------
A point force ``f`` at arc length ``s`` of segment ``j`` (0-based) enters as
``tau_ext = J(q; j, s)^T f`` and the Jacobian of a point on segment ``j`` has zero columns beyond
``j``: **a contact on segment j shows in the residuals of segments 0..j and not beyond**.  The
threshold rule takes the deepest segment whose residual crossed its threshold during the event
(``ContactEvent.segment_by_threshold``).  That residual is the weakest of the ``j + 1`` (its lever
is the shortest, about ``L_j / 2``), so the rule alone tends to stop short of the true segment.
With ``refine_segment=True`` (default) :func:`detect_events` therefore also fits, at every active
sample, a force at the end of each candidate segment ``j`` at or beyond the threshold rule's and
sums the misfits, whitened by the free-motion spread: a candidate shallower than the contact
cannot explain the residuals beyond it, a deeper one has to produce zeros it cannot produce with
two force components.  The contact segment is the shallowest candidate whose misfit is within
``fit_tolerance`` (per active sample, in noise units) of the best one.

Force (:func:`estimate_force`)
------------------------------
``f_hat = (J_c^T)^+ tau_hat`` (least squares over the two force components) with ``J_c`` the
``(2, n)`` Jacobian of the contact point (segment end unless given or searched).  Its
conditioning ``cond(J_c)`` says how well the 2-D force is determined.  A force whose line of
action runs close to the segments it acts through (for a contact near the base: a push towards
the base, along the backbone) hardly bends a PCC arm, whose segments are inextensible; on a
gently curved arm ``cond`` reaches 100 and more, and the plain pseudo-inverse would amplify the
residual's noise by that much in that direction.  The estimate therefore truncates singular values below
``rcond = 0.05`` of the largest (:data:`RCOND`): the unobservable component is reported as zero
and the force normal to it is kept.  A contact on the first segment has one residual component
and determines only the force's moment (``cond = inf``; the minimum-norm force).

Reading an event (:class:`ContactEvent`)
----------------------------------------
``start_s``/``end_s`` bound the event (first active sample; first sample back below
``release * h`` on every segment), ``segment`` and ``arc_length_m`` say where the force acts,
``peak_force_N`` is ``f_hat`` averaged over a short window (``peak_window_s``) where the residual
stands highest above its thresholds (``peak_time_s``), ``mean_force_N`` its mean over the active
samples, ``condition`` the conditioning at the peak and ``point_m`` the contact point there
(base frame).  The force is the band-limited one the residual sees: ``tau_hat`` follows
``tau_ext`` through the observer's first-order low-pass, so an impact shorter than the observer's
time constant shows with a lower peak.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.stats import norm

from sysid.checks import as_array
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = [
    "Thresholds",
    "ContactEvent",
    "calibrate_thresholds",
    "detect_events",
    "estimate_force",
    "estimate_forces",
    "events_json",
    "events_table",
    "false_alarm_rate",
    "EVENT_COLUMNS",
    "RCOND",
    "ContactReport",
    "observe_recording",
]


# ============================================================================= thresholds
@dataclass(frozen=True, eq=False)
class Thresholds:
    """Per-segment detection thresholds and how they were set.

    Attributes
    ----------
    values : (n,) [N m]
        ``h_i``: a sample is active when ``|tau_hat_i - offset_i| > h_i`` for some ``i``.
    offset : (n,) [N m]
        Mean free-motion residual (model bias), subtracted before comparing and estimating forces.
    spread : (n,) [N m]
        Standard deviation of the free-motion residual (weights of the isolation fit).
    method : str
        ``"max"`` or ``"gaussian"``.
    margin : float
        Safety factor of ``"max"`` (NaN for ``"gaussian"``).
    false_alarm_per_s : float
        Target rate of ``"gaussian"`` [1/s] (NaN for ``"max"``).
    calibration_s : float
        Length of the free-motion data used [s].
    n_samples : int
        Samples used.
    """

    values: np.ndarray
    offset: np.ndarray
    spread: np.ndarray
    method: str
    margin: float
    false_alarm_per_s: float
    calibration_s: float
    n_samples: int

    def __post_init__(self) -> None:
        for name in ("values", "offset", "spread"):
            a = np.asarray(getattr(self, name), dtype=np.float64).ravel().copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if not (self.values.size == self.offset.size == self.spread.size) or self.values.size == 0:
            raise ShapeError("Thresholds: values, offset and spread must be (n,) alike")
        if not np.all(np.isfinite(self.values)) or np.any(self.values <= 0):
            raise ParameterError("Thresholds: values must be finite and > 0 [N m]")

    @property
    def n_segments(self) -> int:
        """Number of segments."""
        return int(self.values.size)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (units in the keys)."""
        return {"values_Nm": self.values.tolist(), "offset_Nm": self.offset.tolist(),
                "spread_Nm": self.spread.tolist(), "method": self.method,
                "margin": _json_float(self.margin), "false_alarm_per_s": _json_float(self.false_alarm_per_s),
                "calibration_s": _json_float(self.calibration_s), "n_samples": int(self.n_samples)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "thresholds") -> Thresholds:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(values=d["values_Nm"], offset=d["offset_Nm"], spread=d["spread_Nm"],
                       method=str(d["method"]), margin=_float(d.get("margin")),
                       false_alarm_per_s=_float(d.get("false_alarm_per_s")),
                       calibration_s=_float(d.get("calibration_s")), n_samples=int(d.get("n_samples", 0)))
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(
                f"{source}: not a thresholds table (needs values_Nm, offset_Nm, spread_Nm, method): {err}"
            ) from err


def _json_float(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _float(x: Any) -> float:
    return float("nan") if x is None else float(x)


def calibrate_thresholds(
    t: Any,
    tau_free: Any,
    *,
    method: str = "max",
    margin: float = 1.5,
    false_alarm_per_s: float = 1e-3,
    skip_s: float = 0.2,
) -> Thresholds:
    """Thresholds from the residual of free motion (see the module notes).

    Parameters
    ----------
    t : (N,) [s]
        Sample times.
    tau_free : (N, n) [N m]
        Observer residual during free motion (no contact).
    method
        ``"max"`` (``margin`` x largest deviation) or ``"gaussian"`` (``z`` x standard deviation for
        ``false_alarm_per_s``).
    margin
        Safety factor of ``"max"``, > 1.
    false_alarm_per_s
        Wanted false alarms per second for ``"gaussian"`` [1/s], > 0.
    skip_s
        The observer's start-up transient to leave out [s] (the residual starts at 0).

    Returns
    -------
    Thresholds
    """
    t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
    r = np.asarray(as_array("tau_free", tau_free), dtype=np.float64)
    if r.ndim != 2 or r.shape[0] != t.size:
        raise ShapeError(f"calibrate_thresholds: tau_free must be (N={t.size}, n), got {r.shape}")
    keep = t - t[0] >= float(skip_s) if t.size else np.zeros(0, bool)
    r, tk = r[keep], t[keep]
    if r.shape[0] < 10:
        raise DataError(
            f"calibrate_thresholds: only {r.shape[0]} free-motion samples after skipping {skip_s} s; "
            "give a longer contact-free stretch (several seconds of the usual motion)"
        )
    if not np.all(np.isfinite(r)):
        raise DataError("calibrate_thresholds: residuals hold NaN/inf; bridge gaps first")
    offset = r.mean(axis=0)
    dev = r - offset
    spread = dev.std(axis=0, ddof=1)
    if method == "max":
        if not margin > 1:
            raise ParameterError(f"margin: must be > 1 (a factor on the largest free-motion deviation), got {margin}")
        values = margin * np.max(np.abs(dev), axis=0)
        fa = float("nan")
    elif method == "gaussian":
        if not false_alarm_per_s > 0:
            raise ParameterError(f"false_alarm_per_s: must be > 0 [1/s], got {false_alarm_per_s}")
        dt = float(np.median(np.diff(tk)))
        p = min(0.5, false_alarm_per_s * dt / r.shape[1])
        values = norm.isf(p / 2) * spread
        margin = float("nan")
        fa = float(false_alarm_per_s)
    else:
        raise ParameterError(f"method: expected 'max' or 'gaussian', got {method!r}")
    floor = 1e-12 * max(1.0, float(np.max(np.abs(r))))
    values = np.maximum(values, floor)  # an exactly zero free residual (a noise-free model) still needs h > 0
    return Thresholds(values=values, offset=offset, spread=np.maximum(spread, floor), method=method,
                      margin=float(margin), false_alarm_per_s=fa, calibration_s=float(tk[-1] - tk[0]),
                      n_samples=int(r.shape[0]))


def false_alarm_rate(t: Any, tau: Any, thresholds: Thresholds) -> tuple[float, float]:
    """Alarms on a (free-motion) residual.

    Returns
    -------
    fraction : float
        Fraction of samples that would be active.
    per_s : float
        Onsets (inactive -> active transitions, an event's start) per second [1/s].
    """
    t = np.asarray(t, dtype=np.float64).ravel()
    r = np.asarray(tau, dtype=np.float64)
    if r.ndim != 2 or r.shape != (t.size, thresholds.n_segments):
        raise ShapeError(f"false_alarm_rate: tau must be (N={t.size}, {thresholds.n_segments}), got {r.shape}")
    above = np.any(np.abs(r - thresholds.offset) > thresholds.values, axis=1)
    onsets = int(np.count_nonzero(above[1:] & ~above[:-1]) + int(above[0]))
    dur = float(t[-1] - t[0]) if t.size > 1 else float("nan")
    return float(above.mean()), onsets / dur


# ============================================================================= forces
RCOND = 0.05
"""Default relative singular-value cut of the force estimate (``cond(J_c)`` above 20 truncates)."""


def _cond(jac: np.ndarray) -> float:
    sv = np.linalg.svd(jac, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 1e-12 * max(sv[0], 1e-300) else math.inf


def estimate_force(
    model: Any, q: Any, tau: Any, segment: int, *, arc_length: float | None = None, search: int = 0,
    rcond: float = RCOND,
) -> tuple[np.ndarray, float, float]:
    """Force at a contact point from the residual: ``f_hat = (J_c^T)^+ tau_hat``.

    Parameters
    ----------
    model
        :class:`sysid.model.planar.PlanarPCC`.
    q : (n,) [rad]
        Configuration.
    tau : (n,) [N m]
        External torque estimate (offset removed).
    segment
        Contact segment (0-based).
    arc_length
        Contact point along the segment [m]; default the segment's end.
    search
        If > 1 and ``arc_length`` is None: try ``search`` points evenly along the segment and keep
        the one whose ``J^T f_hat`` explains ``tau`` best (the point is identifiable from a
        contact on segment 2 or deeper).
    rcond
        Singular values of ``J_c`` below ``rcond`` x the largest count as zero (truncated SVD): the
        force component along that direction is not observable through the curvature torques
        and is set to zero instead of amplifying the residual's noise by ``cond(J_c)``.

    Returns
    -------
    force : (2,) [N]
        Base frame.
    arc_length : float
        The contact point used [m].
    condition : float
        ``cond(J_c)`` (``inf`` if rank deficient: then the minimum-norm force).
    """
    n = model.n
    if not 0 <= int(segment) < n:
        raise ParameterError(f"segment: expected 0..{n - 1}, got {segment}")
    seg = int(segment)
    length = float(model.params.lengths[seg])
    q = np.asarray(q, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    if arc_length is not None:
        cands = [float(arc_length)]
    elif search > 1:
        cands = list(np.linspace(length / search, length, int(search)))
    else:
        cands = [length]
    fits = []
    for s in cands:
        jac = model.jacobian(q, seg, s)  # (2, n)
        f, *_ = np.linalg.lstsq(jac.T, tau, rcond=rcond)
        fits.append((float(np.linalg.norm(jac.T @ f - tau)), f, s, _cond(jac)))
    best = min(fits, key=lambda x: x[0])  # first of equal residuals: the segment end for one candidate
    return best[1], best[2], best[3]


def estimate_forces(model: Any, q: Any, tau: Any, segment: int, arc_length: float, *, rcond: float = RCOND
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimate_force` at a fixed contact point for many samples.

    Parameters
    ----------
    q, tau : (N, n)
        Configurations [rad] and residuals (offset removed) [N m].

    Returns
    -------
    force : (N, 2) [N]
    condition : (N,)
    """
    q = np.asarray(q, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    jac = model.jacobian(q, int(segment), float(arc_length))  # (N, 2, n)
    jt = np.swapaxes(jac, -1, -2)  # (N, n, 2)
    u, sv, vt = np.linalg.svd(jt, full_matrices=False)  # jt = u diag(sv) vt
    tol = max(float(rcond), 1e-12) * np.maximum(sv[:, :1], 1e-300)
    inv = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0), 0.0)
    coef = np.einsum("nik,ni->nk", u, tau) * inv
    force = np.einsum("nkj,nk->nj", vt, coef)
    tiny = sv[:, -1] <= 1e-12 * sv[:, 0]
    cond = np.where(tiny, np.inf, sv[:, 0] / np.where(tiny, 1.0, sv[:, -1]))
    return force, cond


# ============================================================================= events
@dataclass(frozen=True)
class ContactEvent:
    """One detected contact (see "Reading an event" in the module notes).

    Attributes
    ----------
    start_s, end_s : float [s]
        First active sample; first sample back below the release level on every segment.
    segment : int
        Contact segment, 0-based in code; every output a user reads (:meth:`to_dict`,
        ``events.json``, ``events.csv``, the ``contact/segment`` channel, the CLI table) numbers
        segments from 1 (1 = the segment at the base), like ``--known-segment`` and the manifest.
    arc_length_m : float [m]
        Contact point along that segment.
    peak_time_s : float [s]
        Sample where the residual stands highest above its thresholds.
    peak_force_N : (float, float) [N]
        ``f_hat`` there, base frame.
    mean_force_N : (float, float) [N]
        Mean ``f_hat`` over the event's active samples.
    peak_force_norm_N : float [N]
        ``|peak_force_N|``.
    point_m : (float, float) [m]
        Contact point at the peak, base frame.
    condition : float
        ``cond(J_c)`` at the peak (``inf``: only the moment of the force is determined).
    peak_ratio : float
        Largest ``|tau_hat_i - offset_i| / h_i`` in the event.
    peak_tau_Nm : tuple of float [N m]
        ``tau_hat - offset`` at the peak, ``(n,)``.
    segment_by_threshold : int
        The deepest segment whose residual crossed its threshold (before any refinement).
    """

    start_s: float
    end_s: float
    segment: int
    arc_length_m: float
    peak_time_s: float
    peak_force_N: tuple[float, float]
    mean_force_N: tuple[float, float]
    peak_force_norm_N: float
    point_m: tuple[float, float]
    condition: float
    peak_ratio: float
    peak_tau_Nm: tuple[float, ...]
    segment_by_threshold: int

    @property
    def duration_s(self) -> float:
        """``end_s - start_s`` [s]."""
        return self.end_s - self.start_s

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (infinite condition numbers become ``None``; segments 1-based)."""
        d = asdict(self)
        d["segment"] = self.segment + 1
        d["segment_by_threshold"] = self.segment_by_threshold + 1
        d["condition"] = _json_float(self.condition)
        d["duration_s"] = self.duration_s
        return d


EVENT_COLUMNS: tuple[str, ...] = (
    "start_s", "end_s", "duration_s", "segment", "arc_length_m", "peak_time_s", "peak_fx_N", "peak_fy_N",
    "peak_force_norm_N", "mean_fx_N", "mean_fy_N", "point_x_m", "point_y_m", "condition", "peak_ratio",
    "segment_by_threshold",
)
"""Columns of :func:`events_table` (``events.csv``)."""


def events_table(events: Sequence[ContactEvent]) -> list[dict[str, Any]]:
    """Events as flat rows (keys :data:`EVENT_COLUMNS`) for CSV; segments 1-based."""
    rows = []
    for e in events:
        rows.append({
            "start_s": e.start_s, "end_s": e.end_s, "duration_s": e.duration_s, "segment": e.segment + 1,
            "arc_length_m": e.arc_length_m, "peak_time_s": e.peak_time_s,
            "peak_fx_N": e.peak_force_N[0], "peak_fy_N": e.peak_force_N[1],
            "peak_force_norm_N": e.peak_force_norm_N, "mean_fx_N": e.mean_force_N[0],
            "mean_fy_N": e.mean_force_N[1], "point_x_m": e.point_m[0], "point_y_m": e.point_m[1],
            "condition": e.condition, "peak_ratio": e.peak_ratio, "segment_by_threshold": e.segment_by_threshold + 1,
        })
    return rows


def _spans(t: np.ndarray, active: np.ndarray, quiet: np.ndarray, min_duration_s: float,
           merge_gap_s: float) -> list[tuple[int, int]]:
    """Index spans ``[a, b]``: from an active sample until the first quiet one (hysteresis)."""
    spans: list[list[int]] = []
    k, n_t = 0, t.size
    while k < n_t:
        if not active[k]:
            k += 1
            continue
        j = k + 1
        while j < n_t and not quiet[j]:
            j += 1
        spans.append([k, min(j, n_t - 1)])
        k = j + 1
    merged: list[list[int]] = []
    for sp in spans:
        if merged and t[sp[0]] - t[merged[-1][1]] <= merge_gap_s:
            merged[-1][1] = sp[1]
        else:
            merged.append(sp)
    return [(a, b) for a, b in merged if t[b] - t[a] >= min_duration_s]


def _isolation_costs(model: Any, q: np.ndarray, tau: np.ndarray, weights: np.ndarray, first: int
                     ) -> np.ndarray:
    """Whitened least-squares misfit of contacts at the end of segment ``j >= first``, per candidate.

    For every sample ``k`` the best force ``f_k`` at the candidate point is fitted to ``tau_k``
    (weights ``1/weights``); the cost is the summed squared misfit over the samples.
    """
    n = model.n
    costs = np.full(n, np.inf)
    w = tau / weights
    for j in range(first, n):
        jac = model.jacobian(q, j, float(model.params.lengths[j]))  # (N, 2, n)
        a = np.swapaxes(jac, -1, -2) / weights[:, None]  # (N, n, 2)
        u, sv, _ = np.linalg.svd(a, full_matrices=False)
        keep = sv > 1e-12 * np.maximum(sv[:, :1], 1e-300)
        proj = np.einsum("nik,ni->nk", u, w) * keep
        costs[j] = float(np.sum(w * w) - np.sum(proj * proj))
    return costs


def detect_events(
    t: Any,
    q: Any,
    tau: Any,
    thresholds: Thresholds,
    params: ArmParams,
    *,
    min_duration_s: float = 0.05,
    release: float = 0.5,
    merge_gap_s: float = 0.05,
    search: int = 0,
    refine_segment: bool = True,
    fit_tolerance: float = 4.0,
    rcond: float = RCOND,
    skip_s: float = 0.2,
    peak_window_s: float = 0.1,
) -> list[ContactEvent]:
    """Contact events in a residual.

    A sample is *active* when some segment's ``|tau_hat_i - offset_i|`` exceeds its threshold; an
    event lasts from an active sample until the residual is below ``release`` x threshold on every
    segment; events closer than ``merge_gap_s`` are merged, then events shorter than
    ``min_duration_s`` dropped.

    Parameters
    ----------
    t : (N,) [s]
        Sample times.
    q : (N, n) [rad]
        Configuration (for the contact Jacobian).
    tau : (N, n) [N m]
        Observer residual.
    thresholds
        From :func:`calibrate_thresholds`.
    params
        The arm (contact Jacobians).
    min_duration_s, release, merge_gap_s
        Event shaping (see above); ``0 < release <= 1``.
    search
        Points tried along the contact segment for the contact point (0: the segment's end).
    refine_segment
        Compare candidate segments by fit quality (module notes); otherwise the threshold rule alone.
    fit_tolerance
        A shallower candidate is kept when its whitened misfit exceeds the best one by at most this
        much per active sample (in units of the free-motion spread squared: one residual component
        of noise per sample is about 1).
    rcond
        Truncation of the force estimate (see :func:`estimate_force`).
    skip_s
        Start-up of the observer (and of a causal state estimator) during which no event starts [s].
    peak_window_s
        The peak is the maximum of the thresholds-whitened residual norm averaged over this window
        [s]; the peak force is the mean estimate over the window (one noisy sample would overstate
        it).

    Returns
    -------
    list of ContactEvent
        In time order.
    """
    from sysid.model.planar import PlanarPCC

    t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
    q = np.asarray(as_array("q", q), dtype=np.float64)
    tau = np.asarray(as_array("tau", tau), dtype=np.float64)
    n = params.n_segments
    if tau.ndim != 2 or tau.shape != q.shape or tau.shape[0] != t.size:
        raise ShapeError(
            f"detect_events: t (N,), q and tau (N, n) must agree, got {t.shape}, {q.shape}, {tau.shape}"
        )
    if tau.shape[1] != n or thresholds.n_segments != n:
        raise ShapeError(
            f"detect_events: the arm has {n} segments, the residual {tau.shape[1]} and the thresholds "
            f"{thresholds.n_segments}; use thresholds calibrated for this arm"
        )
    if not 0 < release <= 1:
        raise ParameterError(f"release: expected 0 < release <= 1, got {release}")
    if not (math.isfinite(skip_s) and skip_s >= 0 and math.isfinite(peak_window_s) and peak_window_s >= 0):
        raise ParameterError(f"skip_s, peak_window_s: expected >= 0 s, got {skip_s}, {peak_window_s}")
    model = PlanarPCC(params)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    dev = tau - thresholds.offset
    ratio = np.abs(dev) / thresholds.values
    start_up = t - t[0] < skip_s
    active = np.any(ratio > 1.0, axis=1) & ~start_up
    quiet = np.all(ratio < release, axis=1)
    events: list[ContactEvent] = []
    for a, b in _spans(t, active, quiet, min_duration_s, merge_gap_s):
        sl = slice(a, b + 1)
        over = np.flatnonzero(np.max(ratio[sl], axis=0) > 1.0)
        seg_thr = int(over.max()) if over.size else int(np.argmax(np.max(ratio[sl], axis=0)))
        act_idx = a + np.flatnonzero(active[sl])
        seg = seg_thr
        if refine_segment and seg_thr < n - 1 and act_idx.size:
            costs = _isolation_costs(model, q[act_idx], dev[act_idx], thresholds.spread, seg_thr)
            ok = np.flatnonzero(costs <= np.min(costs) + fit_tolerance * act_idx.size)
            seg = int(ok.min())
        whit = np.sqrt(np.sum(ratio[sl] ** 2, axis=1))
        w = min(max(1, int(round(peak_window_s / dt))), whit.size)
        smooth = np.convolve(whit, np.ones(w) / w, mode="same")
        peak = a + int(np.argmax(smooth))
        win = np.arange(max(a, peak - w // 2), min(b, peak - w // 2 + w - 1) + 1)
        _, s_c, cond = estimate_force(model, q[peak], dev[peak], seg, search=search, rcond=rcond)
        f_peak = estimate_forces(model, q[win], dev[win], seg, s_c, rcond=rcond)[0].mean(axis=0)
        fs, _ = estimate_forces(model, q[act_idx], dev[act_idx], seg, s_c, rcond=rcond)
        f_mean = fs.mean(axis=0)
        point = model.point(q[peak], seg, s_c)
        events.append(ContactEvent(
            start_s=float(t[a]), end_s=float(t[b]), segment=seg, arc_length_m=float(s_c),
            peak_time_s=float(t[peak]),
            peak_force_N=(float(f_peak[0]), float(f_peak[1])),
            mean_force_N=(float(f_mean[0]), float(f_mean[1])),
            peak_force_norm_N=float(np.hypot(*f_peak)),
            point_m=(float(point[0]), float(point[1])),
            condition=float(cond), peak_ratio=float(np.max(ratio[sl])),
            peak_tau_Nm=tuple(float(x) for x in dev[peak]), segment_by_threshold=seg_thr,
        ))
    return events


def events_json(events: Sequence[ContactEvent], thresholds: Thresholds, extra: dict[str, Any] | None = None) -> str:
    """The JSON document of ``events.json``: events, thresholds and ``extra`` (settings, provenance)."""
    doc: dict[str, Any] = {"format": "softarm.contact_events", "format_version": 1,
                           "segment_numbering": "1-based: segment 1 is at the base",
                           "events": [e.to_dict() for e in events], "thresholds": thresholds.to_dict()}
    doc.update(extra or {})
    return json.dumps(doc, indent=2, allow_nan=False, default=_json_default) + "\n"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")



# ============================================================================= recordings
@dataclass(frozen=True, eq=False)
class ContactReport:
    """Everything :func:`observe_recording` found, on the recording's clock.

    Attributes
    ----------
    t_ns : (N,) int64 [ns]
        Sample stamps (the state estimator's clock, gap-free stretches concatenated).
    t_ref_ns : int [ns]
        Stamp of ``t_s = 0``: the first sample.
    q, qd : (N, n) [rad], [rad/s]
        Configuration and rates used (from the state estimator).
    tau_ext : (N, n) [N m]
        Observer residual (restarts at 0 at the start of every stretch).
    effort : (N, m) [N m] or [N]
        Actuator efforts from the commands.
    ratio : (N, n)
        ``|tau_ext - offset| / threshold``.
    active : (N,) bool
        Inside a detected event.
    segment : (N,) int
        Contact segment inside events, -1 elsewhere.
    force : (N, 2) [N]
        Force estimate at the event's contact point inside events, NaN elsewhere.
    thresholds : Thresholds
    events : tuple of ContactEvent
        Times in seconds from ``t_ref_ns``.
    stretches : tuple of (int, int)
        Sample index ranges ``[a, b)`` of the gap-free stretches.
    settings : dict
        Observer, gain, smoother, calibration and detection settings.
    """

    t_ns: np.ndarray
    t_ref_ns: int
    q: np.ndarray
    qd: np.ndarray
    tau_ext: np.ndarray
    effort: np.ndarray
    ratio: np.ndarray
    active: np.ndarray
    segment: np.ndarray
    force: np.ndarray
    thresholds: Thresholds
    events: tuple[ContactEvent, ...]
    stretches: tuple[tuple[int, int], ...]
    settings: dict[str, Any]

    @property
    def t_s(self) -> np.ndarray:
        """``(N,)`` seconds from ``t_ref_ns``."""
        return (self.t_ns - self.t_ref_ns).astype(np.float64) * 1e-9

    def to_recording(self) -> Any:
        """The per-sample results as a :class:`~sensing.io.recording.Recording` (for MCAP/CSV).

        Channels: ``observer/tau_ext`` [N m], ``observer/ratio`` [-], ``observer/effort``,
        ``observer/q`` [rad], ``observer/qd`` [rad/s], ``contact/active`` [-] (0/1),
        ``contact/segment`` [-] (1-based contact segment; 0 outside events), ``contact/force`` [N]
        (fx, fy; NaN outside).
        """
        from sensing.io.recording import Channel, Recording

        n = self.tau_ext.shape[1]
        m = self.effort.shape[1]
        t = self.t_ns
        seg_f = tuple(f"s{i}" for i in range(n))
        ch = {
            "observer/tau_ext": Channel(t, self.tau_ext, unit="N m", source="observer", fields=seg_f),
            "observer/ratio": Channel(t, self.ratio, unit="1", source="observer", fields=seg_f),
            "observer/effort": Channel(t, self.effort, unit="N m" if self.settings.get("actuation") != "tendon" else "N",
                                       source="observer", fields=tuple(f"e{j}" for j in range(m))),
            "observer/q": Channel(t, self.q, unit="rad", source="state estimate", fields=seg_f),
            "observer/qd": Channel(t, self.qd, unit="rad/s", source="state estimate", fields=seg_f),
            "contact/active": Channel(t, self.active.astype(np.float64), unit="1", source="detector",
                                      fields=("active",)),
            "contact/segment": Channel(t, self.segment.astype(np.float64) + 1.0, unit="1", source="detector",
                                       fields=("segment",)),
            "contact/force": Channel(t, self.force, unit="N", source="detector", fields=("fx", "fy")),
        }
        return Recording(ch, (), {"reader": "sensing.contact.detect.observe_recording",
                                  "t_ref_ns": int(self.t_ref_ns)})


def _command_arrays(recording: Any, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, str]:
    """Command channels on the union of their stamps (zero-order hold), ``(t_ns, u, unit)``."""
    chans = [recording[c] for c in names]
    t_all = np.unique(np.concatenate([c.t_ns for c in chans]))
    if t_all.size == 0:
        raise DataError("the command channels hold no samples; check the recording's command topic")
    cols = []
    for c in chans:
        v = c.resample(t_all)
        for j in range(v.shape[1]):
            ok = np.isfinite(v[:, j])
            if not ok.any():
                raise DataError(f"command channel {c.source or '?'}: no valid sample; check the recording")
            first = int(np.argmax(ok))
            v[:first, j] = v[first, j]  # held at the first command before it (the actuators' rest)
            if not np.all(np.isfinite(v[:, j])):
                raise DataError(
                    f"command channel {c.source or '?'} holds NaN inside the run; fill or cut the gap"
                )
        cols.append(v)
    units = {c.unit for c in chans}
    return t_all, np.concatenate(cols, axis=1), units.pop() if len(units) == 1 else "mixed"


def _numbered(recording: Any, prefix: str) -> list[str]:
    import re

    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    found = sorted((int(mt.group(1)), name) for name in recording.names if (mt := pat.match(name)))
    return [name for _, name in found]


def _states(recording: Any, params: ArmParams, *, smoother: str, commands: Sequence[str] | None,
            frames: Sequence[str] | None, configuration: str | None, min_duration_s: float
            ) -> tuple[list[Any], np.ndarray, np.ndarray, list[str]]:
    from sensing.mocap.estimate import experiment_from_recording

    n, m = params.n_segments, params.n_actuators
    cmd = list(commands) if commands is not None else _numbered(recording, "command/")
    if not cmd:
        raise DataError(
            "the recording has no actuator commands (no command/<i> channels); the observer needs them: "
            "give a manifest with [command.<i>] roles (--manifest) or name the channels (commands=[...])"
        )
    t_u_ns, u, _ = _command_arrays(recording, cmd)
    if u.shape[1] != m:
        raise ShapeError(
            f"the recording has {u.shape[1]} command columns but the params describe {m} actuators; "
            "use the params identified for this arm (or fix the manifest's [command.<i>] roles)"
        )
    if configuration is None:
        fr = list(frames) if frames is not None else _numbered(recording, "frame/")
        if fr and len(fr) not in (n, n + 1):
            raise ShapeError(
                f"the recording has {len(fr)} frames (base and segment ends) but the params describe "
                f"{n} segments ({n + 1} frames); use the params identified for this arm"
            )
        frames_arg = fr or None
    else:
        frames_arg = None
        width = recording[configuration].width
        if width != n:
            raise ShapeError(
                f"configuration channel {configuration!r} has {width} columns but the params describe {n} "
                "segments; use the params identified for this arm"
            )
    exps = experiment_from_recording(recording, lengths=params.lengths, smoother=smoother, commands=cmd,
                                     frames=frames_arg, configuration=configuration, min_duration_s=min_duration_s)
    for e in exps:
        if e.q.shape[1] != n:
            raise ShapeError(
                f"the recording's configuration has {e.q.shape[1]} segments but the params describe {n}; "
                "use the params identified for this arm"
            )
    return exps, t_u_ns, u, cmd


def _observer(params: ArmParams, kind: str, gain: Any) -> Any:
    from sensing.contact.observer import MomentumObserver, QuasiStaticObserver

    if kind == "momentum":
        return MomentumObserver(params, gain)
    if kind in ("quasi-static", "quasi_static", "quasistatic"):
        return QuasiStaticObserver(params, gain)
    raise ParameterError(f"observer: expected 'momentum' or 'quasi-static', got {kind!r}")


def _residuals(recording: Any, params: ArmParams, *, observer: str, gain: Any, smoother: str,
               commands: Sequence[str] | None, frames: Sequence[str] | None, configuration: str | None,
               min_duration_s: float) -> dict[str, Any]:
    exps, t_u_ns, u, cmd = _states(recording, params, smoother=smoother, commands=commands, frames=frames,
                                   configuration=configuration, min_duration_s=min_duration_s)
    obs = _observer(params, observer, gain)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("t_ns", "q", "qd", "tau", "effort")}
    stretches = []
    k0 = 0
    for e in exps:
        t0_ns = int(e.source["t0_ns"])
        t_ns = t0_ns + np.round(e.t * 1e9).astype(np.int64)
        t_u = (t_u_ns - t0_ns).astype(np.float64) * 1e-9
        if observer == "momentum":
            res = obs.run(e.t, e.q, e.qd, t_u, u)
        else:
            res = obs.run(e.t, e.q, t_u, u)
        for key, val in (("t_ns", t_ns), ("q", e.q), ("qd", e.qd), ("tau", res.tau_ext), ("effort", res.effort)):
            parts[key].append(np.asarray(val))
        stretches.append((k0, k0 + e.t.size))
        k0 += e.t.size
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["stretches"] = tuple(stretches)
    out["commands"] = cmd
    out["gain"] = obs.gain
    return out


def observe_recording(
    params: ArmParams | str | Any,
    recording: Any,
    *,
    observer: str = "momentum",
    gain: float | Any = 30.0,
    thresholds: Thresholds | None = None,
    calibration: Any = None,
    method: str = "max",
    margin: float = 1.5,
    false_alarm_per_s: float = 1e-3,
    smoother: str = "rts",
    commands: Sequence[str] | None = None,
    frames: Sequence[str] | None = None,
    configuration: str | None = None,
    min_duration_s: float = 1.0,
    **detect_options: Any,
) -> ContactReport:
    """Residuals, force estimates and contact events of a recording.

    The configuration comes from the recording's frames (``frame/<j>`` after a manifest, base and
    segment ends, through :func:`sensing.mocap.frames.configuration_from_recording`) or a configuration
    channel, and ``q, q'`` from :func:`sensing.mocap.estimate.experiment_from_recording` (one stretch per
    gap-free part); the commands from ``command/<i>``; the efforts from the identified actuator
    model.  Each stretch is observed from its start (the residual restarts at 0).

    Parameters
    ----------
    params
        Identified :class:`~sysid.model.params.ArmParams` or the path of ``params.toml``.
    recording
        A :class:`~sensing.io.recording.Recording` with canonical roles (see :mod:`sensing.io.manifest`).
    observer
        ``"momentum"`` (003) or ``"quasi-static"`` (000).
    gain
        Observer gain [1/s] (one or ``(n,)``).
    thresholds
        Use these (from a previous calibration) instead of calibrating.
    calibration
        A free-motion :class:`~sensing.io.recording.Recording` of the same arm (observed the same way),
        or ``(start_s, end_s)``: a contact-free window of this recording, seconds from its first
        sample.  Needed unless ``thresholds`` is given.
    method, margin, false_alarm_per_s
        Threshold rule (:func:`calibrate_thresholds`).
    smoother
        State estimator of :func:`~sensing.mocap.estimate.experiment_from_recording` (``"rts"`` offline,
        ``"kalman"`` causal, ``"savgol"``).
    commands, frames, configuration
        Channel names overriding the canonical ones.
    min_duration_s
        Shortest gap-free stretch observed [s].
    **detect_options
        Passed to :func:`detect_events`.

    Returns
    -------
    ContactReport

    Raises
    ------
    DataError
        No commands or no configuration in the recording; too little calibration data.
    ShapeError
        The params describe another number of segments or actuators than the recording holds.
    FileFormatError
        ``params`` names a file that is missing or not a params file.
    """
    from sensing.contact.observer import load_params

    p = load_params(params)
    kw = {"observer": observer, "gain": gain, "smoother": smoother, "commands": commands, "frames": frames,
          "configuration": configuration, "min_duration_s": min_duration_s}
    r = _residuals(recording, p, **kw)
    t_ref = int(r["t_ns"][0])
    t_s = (r["t_ns"] - t_ref).astype(np.float64) * 1e-9
    calib_desc: dict[str, Any]
    if thresholds is not None:
        if not isinstance(thresholds, Thresholds):
            raise ParameterError("thresholds: expected a Thresholds (Thresholds.from_dict of thresholds.json)")
        thr = thresholds
        calib_desc = {"source": "given"}
    elif calibration is None:
        raise ParameterError(
            "no thresholds: give calibration= (a free-motion recording, or a contact-free window "
            "(start_s, end_s) of this one) or thresholds= from an earlier calibration"
        )
    else:
        if isinstance(calibration, tuple | list) and len(calibration) == 2 and all(
                isinstance(x, int | float) for x in calibration):
            a_s, b_s = float(calibration[0]), float(calibration[1])
            if not b_s > a_s:
                raise ParameterError(f"calibration window: expected start < end [s], got {calibration!r}")
            sel = (t_s >= a_s) & (t_s <= b_s)
            if np.count_nonzero(sel) < 10:
                raise DataError(
                    f"calibration window {a_s:g}..{b_s:g} s holds {int(np.count_nonzero(sel))} samples; the "
                    f"recording spans 0..{t_s[-1]:.3f} s; give a longer contact-free window"
                )
            thr = calibrate_thresholds(t_s[sel], r["tau"][sel], method=method, margin=margin,
                                       false_alarm_per_s=false_alarm_per_s,
                                       skip_s=0.2 if a_s <= t_s[0] + 1e-9 else 0.0)
            calib_desc = {"source": "window", "window_s": [a_s, b_s]}
        else:
            rc = _residuals(calibration, p, **kw)
            tc = (rc["t_ns"] - rc["t_ns"][0]).astype(np.float64) * 1e-9
            thr = calibrate_thresholds(tc, rc["tau"], method=method, margin=margin,
                                       false_alarm_per_s=false_alarm_per_s)
            calib_desc = {"source": "recording", "metadata_sha256": (calibration.metadata or {}).get("sha256")}
    if thr.n_segments != p.n_segments:
        raise ShapeError(
            f"thresholds are for {thr.n_segments} segments, the params describe {p.n_segments}; "
            "calibrate for this arm"
        )
    events: list[ContactEvent] = []
    n_t = t_s.size
    active = np.zeros(n_t, dtype=bool)
    segment = np.full(n_t, -1, dtype=np.int64)
    force = np.full((n_t, 2), np.nan)
    from sysid.model.planar import PlanarPCC

    model = PlanarPCC(p)
    for a, b in r["stretches"]:
        sl = slice(a, b)
        evs = detect_events(t_s[sl], r["q"][sl], r["tau"][sl], thr, p, **detect_options)
        for e in evs:
            idx = a + np.flatnonzero((t_s[sl] >= e.start_s) & (t_s[sl] <= e.end_s))
            active[idx] = True
            segment[idx] = e.segment
            force[idx] = estimate_forces(model, r["q"][idx], r["tau"][idx] - thr.offset, e.segment,
                                         e.arc_length_m, rcond=detect_options.get("rcond", RCOND))[0]
        events.extend(evs)
    ratio = np.abs(r["tau"] - thr.offset) / thr.values
    settings = {"observer": observer, "gain_per_s": np.asarray(r["gain"]).tolist(), "smoother": smoother,
                "commands": list(r["commands"]), "calibration": calib_desc, "method": thr.method,
                "detect": {k: v for k, v in detect_options.items()}, "actuation": p.actuation.kind,
                "params_name": p.name}
    return ContactReport(t_ns=r["t_ns"], t_ref_ns=t_ref, q=r["q"], qd=r["qd"], tau_ext=r["tau"],
                         effort=r["effort"], ratio=ratio, active=active, segment=segment, force=force,
                         thresholds=thr, events=tuple(events), stretches=r["stretches"], settings=settings)

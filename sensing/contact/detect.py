"""Contact detection, isolation and force estimation from observer residuals.

The observers of :mod:`sensing.contact.observer` give ``tau_hat (N, n)``: the generalised torque [N m] the
model cannot explain.  This module turns it into contact events and runs the whole path on a recording
(:func:`observe_recording`).

Two detectors
-------------
* **Chi-square with model-based isolation** (``method="chi2"``, the default): a whitened
  chi-square statistic against a threshold set for a false-alarm rate per second, with the
  estimation uncertainty of the calibration window (:mod:`sensing.contact.noise`); isolation by
  fitting a force at every candidate point and comparing likelihoods, with the runner-up
  segment, the margin and "undecidable" (:mod:`sensing.contact.isolation`); online and offline
  with the same numbers (:mod:`sensing.contact.online`).  :func:`detect_events` hands
  ``"chi2"`` thresholds to :func:`sensing.contact.online.detect_contacts`.  With the option
  ``change="cusum"`` events start when a CUSUM of the whitened innovations crosses its threshold
  for the same false-alarm rate (:mod:`sensing.contact.change`); the release is the same.
* **Per-segment thresholds** (``method="max"`` or ``"gaussian"`` of
  :func:`~sensing.contact.noise.calibrate_thresholds`), described below: the earlier rule, kept for
  thresholds files written with it.  On set-ups unlike the calibration (a short free window,
  other motion) it can miss contacts or take the wrong segment: the largest free deviation of a
  short window says little about the next minute, and the deepest segment over its threshold
  is often not the contact's (the tip's own residual is the weakest of all).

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

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sensing.contact.noise import (
    DEFAULT_FALSE_ALARM_PER_S,
    Thresholds,
    calibrate_thresholds,
    false_alarm_rate,
)
from sensing.contact.records import EVENT_COLUMNS, ContactEvent, ContactReport, events_json, events_table
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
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


# ============================================================================= events (per-segment threshold rules)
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


_RULE_DEFAULTS = {"min_duration_s": 0.05, "release": 0.5, "merge_gap_s": 0.05, "search": 0, "refine_segment": True,
                  "fit_tolerance": 4.0, "rcond": RCOND, "skip_s": 0.2, "peak_window_s": 0.1}


def detect_events(
    t: Any,
    q: Any,
    tau: Any,
    thresholds: Thresholds,
    params: ArmParams,
    *,
    min_duration_s: float | None = None,
    release: float | None = None,
    merge_gap_s: float | None = None,
    search: int | None = None,
    refine_segment: bool | None = None,
    fit_tolerance: float | None = None,
    rcond: float | None = None,
    skip_s: float | None = None,
    peak_window_s: float | None = None,
    **chi2_options: Any,
) -> list[ContactEvent]:
    """Contact events in a residual.

    ``"chi2"`` thresholds: :func:`sensing.contact.online.detect_contacts` (``rcond``, ``skip_s``,
    ``peak_window_s`` and ``**chi2_options`` go to :class:`~sensing.contact.online.ContactDetector`;
    the other options belong to the per-segment rule and are refused).

    Per-segment thresholds: a sample is *active* when some segment's ``|tau_hat_i - offset_i|`` exceeds its threshold; an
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

    given = {"min_duration_s": min_duration_s, "release": release, "merge_gap_s": merge_gap_s, "search": search,
             "refine_segment": refine_segment, "fit_tolerance": fit_tolerance, "rcond": rcond, "skip_s": skip_s,
             "peak_window_s": peak_window_s}
    if isinstance(thresholds, Thresholds) and thresholds.method == "chi2":
        from sensing.contact.online import detect_contacts

        rule_only = sorted(k for k, v in given.items() if v is not None and k not in ("rcond", "skip_s", "peak_window_s"))
        if rule_only:
            raise ParameterError(f"detect_events: {', '.join(rule_only)} belong to the per-segment threshold rule; "
                                 "chi-square thresholds take the ContactDetector settings (hold_s, decision_margin, ...)")
        opts = {k: v for k, v in given.items() if v is not None} | chi2_options
        return detect_contacts(t, q, tau, thresholds, params, **opts)[0]
    if chi2_options:
        raise ParameterError(f"detect_events: unknown options {sorted(chi2_options)} for per-segment thresholds")
    opt = {k: (_RULE_DEFAULTS[k] if v is None else v) for k, v in given.items()}
    min_duration_s, release, merge_gap_s, search = (opt["min_duration_s"], opt["release"], opt["merge_gap_s"],
                                                    opt["search"])
    refine_segment, fit_tolerance, rcond = opt["refine_segment"], opt["fit_tolerance"], opt["rcond"]
    skip_s, peak_window_s = opt["skip_s"], opt["peak_window_s"]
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


# ============================================================================= recordings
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


_FRAMES_Q = "observer/q_from_frames"
"""Name of the configuration channel computed from the frames (not one a manifest makes)."""


def _recorded_commands(recording: Any, params: ArmParams, commands: Sequence[str] | None
                       ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The command stamps ``(K,)`` [ns], values ``(K, m)`` and channel names the observer needs,
    checked against ``params``."""
    m = params.n_actuators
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
    return t_u_ns, u, cmd


def _states(recording: Any, params: ArmParams, *, smoother: str, commands: Sequence[str] | None,
            frames: Sequence[str] | None, configuration: str | None, min_duration_s: float
            ) -> tuple[list[Any], np.ndarray, np.ndarray, list[str]]:
    from sensing.mocap.estimate import experiment_from_recording

    n = params.n_segments
    t_u_ns, u, cmd = _recorded_commands(recording, params, commands)
    if configuration is None:
        fr = list(frames) if frames is not None else _numbered(recording, "frame/")
        if fr and len(fr) not in (n, n + 1):
            raise ShapeError(
                f"the recording has {len(fr)} frames (base and segment ends) but the params describe "
                f"{n} segments ({n + 1} frames); use the params identified for this arm"
            )
        frames_arg = fr or None
        if fr:  # mocap -> q with the manifest's [arm] plane, tangent_axis, straight_s and q_checks, as in the fit
            from sensing.mocap.conventions import manifest_conventions
            from sensing.mocap.frames import configuration_from_recording

            conf = configuration_from_recording(recording, fr, params.lengths, name=_FRAMES_Q,
                                                **manifest_conventions(recording, fr))
            recording = recording.with_channels(conf.channels(), conf.gaps)
            configuration, frames_arg = _FRAMES_Q, None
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
    raise ParameterError(f"observer: expected 'momentum', 'quasi-static' or 'dob-kf', got {kind!r}")


def _dob_residuals(recording: Any, params: ArmParams, *, commands: Sequence[str] | None,
                   frames: Sequence[str] | None, configuration: str | None, **dob: Any) -> dict[str, Any]:
    """Residuals of the disturbance-observer Kalman filter (:mod:`sensing.contact.dobkf`): one stretch,
    the measured configuration on an even grid (dropped frames: predictions only)."""
    from sensing.contact.dobkf import dob_filter
    from sensing.contact.observer import actuator_efforts

    n = params.n_segments
    t_u_ns, u, cmd = _recorded_commands(recording, params, commands)
    if configuration is None:
        fr = list(frames) if frames is not None else _numbered(recording, "frame/")
        if len(fr) not in (n, n + 1):
            raise ShapeError(
                f"the recording has {len(fr)} frames (base and segment ends) but the params describe "
                f"{n} segments ({n + 1} frames); use the params identified for this arm"
            )
        from sensing.mocap.conventions import manifest_conventions
        from sensing.mocap.frames import configuration_from_recording

        conf = configuration_from_recording(recording, fr, params.lengths, name=_FRAMES_Q,
                                            **manifest_conventions(recording, fr))
        recording = recording.with_channels(conf.channels(), conf.gaps)
        configuration = _FRAMES_Q
    ch = recording[configuration]
    if ch.width != n:
        raise ShapeError(f"configuration channel {configuration!r} has {ch.width} columns but the params describe "
                         f"{n} segments; use the params identified for this arm")
    t_ns = np.asarray(ch.t_ns, dtype=np.int64)
    z = np.asarray(ch.values, dtype=np.float64).reshape(t_ns.size, n)
    good = np.all(np.isfinite(z), axis=1)
    if good.sum() < 10:
        raise DataError(f"configuration {configuration!r}: {int(good.sum())} complete samples; need 10 or more")
    t_ns, z = t_ns[good], z[good]
    h_ns = int(np.median(np.diff(t_ns)))
    k = np.round((t_ns - t_ns[0]) / h_ns).astype(np.int64)
    grid_ns = t_ns[0] + np.arange(int(k[-1]) + 1, dtype=np.int64) * h_ns
    zg = np.full((grid_ns.size, n), np.nan)
    zg[k] = z
    t_s = (grid_ns - grid_ns[0]).astype(np.float64) * 1e-9
    effort = actuator_efforts(params, t_s, (t_u_ns - grid_ns[0]).astype(np.float64) * 1e-9, u)
    res = dob_filter(params, t_s, zg, effort, **dob)
    return {"t_ns": grid_ns, "q": res.q, "qd": res.qd, "tau": res.tau_ext, "effort": effort,
            "stretches": ((0, grid_ns.size),), "commands": cmd, "gain": np.full(n, np.nan), "dob": res}


def _residuals(recording: Any, params: ArmParams, *, observer: str, gain: Any, smoother: str,
               commands: Sequence[str] | None, frames: Sequence[str] | None, configuration: str | None,
               min_duration_s: float, uncertainty: Any = None, lag_correction: bool = False) -> dict[str, Any]:
    if observer in ("dob-kf", "dob_kf"):
        return _dob_residuals(recording, params, commands=commands, frames=frames, configuration=configuration)
    exps, t_u_ns, u, cmd = _states(recording, params, smoother=smoother, commands=commands, frames=frames,
                                   configuration=configuration, min_duration_s=min_duration_s)
    obs = _observer(params, observer, gain)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("t_ns", "q", "qd", "tau", "effort", "model_cov")}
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
        tau = res.tau_ext
        if lag_correction:  # the causal estimate's lag as the model predicts it (sensing.contact.lag)
            from sensing.contact.lag import lag_artefact

            qd0 = e.qd[0] if e.source.get("initial_state") == "measured" else np.zeros(e.q.shape[1])
            tau = tau - lag_artefact(params, e.t, t_u, u, e.q[0], qd0, gain=gain, observer=observer,
                                     measurement_var=e.source["measurement_var"],
                                     process_var=e.source["process_var"], model=e.source.get("model", "white_jerk"))
        for key, val in (("t_ns", t_ns), ("q", e.q), ("qd", e.qd), ("tau", tau), ("effort", res.effort)):
            parts[key].append(np.asarray(val))
        if uncertainty is not None:  # the state-dependent covariance (sensing.contact.uncertainty)
            from sensing.contact.uncertainty import model_covariance, residual_regressor

            phi = residual_regressor(params, uncertainty, e.t, e.q, e.qd, t_u, u, gain, observer=observer)
            parts["model_cov"].append(model_covariance(phi, uncertainty))
        stretches.append((k0, k0 + e.t.size))
        k0 += e.t.size
    out = {k: np.concatenate(v) for k, v in parts.items() if v}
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
    method: str = "chi2",
    margin: float = 1.5,
    false_alarm_per_s: float = DEFAULT_FALSE_ALARM_PER_S,
    smoother: str = "kalman",
    commands: Sequence[str] | None = None,
    frames: Sequence[str] | None = None,
    configuration: str | None = None,
    min_duration_s: float = 1.0,
    refine_force: bool = True,
    uncertainty: Any = None,
    lag_correction: bool | None = None,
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
        ``"momentum"`` (003), ``"quasi-static"`` (000) or ``"dob-kf"``: the disturbance-observer
        Kalman filter of :mod:`sensing.contact.dobkf`, which reads the configuration from the frames
        on an even grid (dropped frames predicted) and replaces both the state estimator and the
        observer (``gain`` and ``smoother`` are then not used; one stretch however long the gaps).
    gain
        Observer gain [1/s] (one or ``(n,)``).
    thresholds
        Use these (from a previous calibration) instead of calibrating.
    calibration
        A free-motion :class:`~sensing.io.recording.Recording` of the same arm (observed the same way),
        or ``(start_s, end_s)``: a contact-free window of this recording, seconds from its first
        sample.  Needed unless ``thresholds`` is given.
    method, margin, false_alarm_per_s
        Threshold rule (:func:`~sensing.contact.noise.calibrate_thresholds`; default ``"chi2"``, the
        chi-square detector of :mod:`sensing.contact.online`, whose thresholds keep learning from the
        free motion of the recording: :attr:`ContactReport.thresholds` are those at the end).
    smoother
        State estimator of :func:`~sensing.mocap.estimate.experiment_from_recording`: ``"kalman"``
        (default: causal, what an online observer has; its residual is close to Gaussian and short
        correlated, as the chi-square detector assumes), ``"rts"`` (offline smoother: four times less
        noise on 100-Hz mocap, but correlated over a few tenths of a second and heavy-tailed around
        command steps, which the chi-square thresholds do not model) or ``"savgol"``.
    commands, frames, configuration
        Channel names overriding the canonical ones.
    min_duration_s
        Shortest gap-free stretch observed [s].
    refine_force
        With the chi-square detector and a causal state estimate: once the record is observed,
        re-estimate each event's plateau and peak force from the residual of the offline state
        estimate (``"rts"``) over the event window (:mod:`sensing.contact.refine`); the events'
        times, segments and isolation stay causal, the online forces stay in ``extra``.
    uncertainty
        A :class:`~sensing.contact.uncertainty.ParameterCovariance` (the fit's parameter covariance,
        :func:`~sensing.contact.uncertainty.parameter_covariance` of ``params.toml``'s intervals):
        with the momentum or quasi-static observer and the chi-square detector, each sample's
        statistic is whitened by the free-motion covariance plus the residual covariance those
        parameters' uncertainty leaves at that state (:mod:`sensing.contact.uncertainty`); None: the
        free-motion covariance alone.
    lag_correction
        Subtract from the residual the lag artefact of the causal Kalman state estimate that the
        identified model predicts for the recorded commands (:func:`sensing.contact.lag.lag_artefact`)
        before calibrating and detecting.  None (the default): on with ``smoother="kalman"`` and the
        momentum or quasi-static observer, off otherwise; True there only.
    **detect_options
        Passed to :func:`detect_events` (``"chi2"``: to :class:`~sensing.contact.online.ContactDetector`).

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
    if lag_correction is None:
        lag_correction = smoother == "kalman" and observer in ("momentum", "quasi-static")
    if lag_correction and (smoother != "kalman" or observer not in ("momentum", "quasi-static")):
        raise ParameterError("lag_correction: needs the causal Kalman state estimate (smoother='kalman') and the "
                             f"momentum or quasi-static observer (got smoother={smoother!r}, observer={observer!r})")
    if uncertainty is not None and (observer not in ("momentum", "quasi-static") or method != "chi2"):
        raise ParameterError("uncertainty: the state-dependent covariance needs the momentum or quasi-static "
                             f"observer and the chi-square detector (got observer={observer!r}, method={method!r})")
    r = _residuals(recording, p, **kw, uncertainty=uncertainty, lag_correction=lag_correction)
    mcov = r.get("model_cov")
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
            for a_k, _ in r["stretches"][1:]:  # the observer restarts after a gap: leave its start-up out
                sel &= ~((t_s >= t_s[a_k]) & (t_s < t_s[a_k] + 0.2))
            if np.count_nonzero(sel) < 10:
                raise DataError(
                    f"calibration window {a_s:g}..{b_s:g} s holds {int(np.count_nonzero(sel))} samples; the "
                    f"recording spans 0..{t_s[-1]:.3f} s; give a longer contact-free window"
                )
            thr = calibrate_thresholds(t_s[sel], r["tau"][sel], method=method, margin=margin,
                                       false_alarm_per_s=false_alarm_per_s,
                                       skip_s=0.2 if a_s <= t_s[0] + 1e-9 else 0.0,
                                       cusum_reference=detect_options.get("cusum_reference"),
                                       model_covariance=None if mcov is None else mcov[sel])
            calib_desc = {"source": "window", "window_s": [a_s, b_s]}
        else:
            rc = _residuals(calibration, p, **kw, uncertainty=uncertainty, lag_correction=lag_correction)
            tc = (rc["t_ns"] - rc["t_ns"][0]).astype(np.float64) * 1e-9
            thr = calibrate_thresholds(tc, rc["tau"], method=method, margin=margin,
                                       false_alarm_per_s=false_alarm_per_s,
                                       cusum_reference=detect_options.get("cusum_reference"),
                                       model_covariance=rc.get("model_cov"))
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
    if thr.method == "chi2":
        rep = _observe_chi2(p, r, t_ref, t_s, thr, calib_desc, detect_options,
                            {"observer": observer, "smoother": smoother})
        import dataclasses

        rep = dataclasses.replace(rep, settings={**rep.settings, "lag_correction": bool(lag_correction)})
        if refine_force and rep.events and smoother != "rts" and observer in ("momentum", "quasi-static"):
            rep = _refined(rep, p, _residuals(recording, p, **{**kw, "smoother": "rts"}), t_ref)
        return rep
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


def _observe_chi2(p: ArmParams, r: dict[str, Any], t_ref: int, t_s: np.ndarray, thr: Thresholds,
                  calib_desc: dict[str, Any], options: dict[str, Any], how: dict[str, str]) -> ContactReport:
    """:func:`observe_recording` with the chi-square detector: one detector over every stretch."""
    from sensing.contact.isolation import force_track
    from sensing.contact.online import ContactDetector, detect_contacts

    n_t = t_s.size
    det = ContactDetector(p, thr, **options)
    stat = np.full((n_t, 3), np.nan)
    events: list[ContactEvent] = []
    mcov = r.get("model_cov")
    for a, b in r["stretches"]:
        evs, tr, det = detect_contacts(t_s[a:b], r["q"][a:b], r["tau"][a:b], thr, p, detector=det,
                                       model_covariance=None if mcov is None else mcov[a:b])
        stat[a:b] = np.stack([tr.statistic, tr.threshold, tr.release], axis=1)
        events.extend(evs)
    final = det.thresholds
    chol = np.linalg.cholesky(final.noise.covariance)
    active = np.zeros(n_t, dtype=bool)
    segment = np.full(n_t, -1, dtype=np.int64)
    force = np.full((n_t, 2), np.nan)
    for e in events:
        idx = np.flatnonzero((t_s >= e.start_s - 1e-9) & (t_s <= e.end_s + 1e-9))
        active[idx] = True
        segment[idx] = e.segment
        if idx.size:
            force[idx] = force_track(p, r["q"][idx], r["tau"][idx] - final.offset, chol, e.segment, e.arc_length_m,
                                     rcond=det.settings["rcond"]).force
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(r["tau"] - final.offset) / final.values
    settings = {"observer": how["observer"], "gain_per_s": np.asarray(r["gain"]).tolist(), "smoother": how["smoother"],
                "commands": list(r["commands"]), "calibration": calib_desc, "method": "chi2",
                "detect": dict(det.settings), "actuation": p.actuation.kind, "params_name": p.name,
                "state_dependent_covariance": mcov is not None,
                "thresholds_initial": {k: v for k, v in thr.to_dict().items() if k != "noise"},
                "thresholds_final": {k: v for k, v in final.to_dict().items() if k != "noise"}}
    return ContactReport(t_ns=r["t_ns"], t_ref_ns=t_ref, q=r["q"], qd=r["qd"], tau_ext=r["tau"],
                         effort=r["effort"], ratio=ratio, active=active, segment=segment, force=force,
                         thresholds=final, events=tuple(events), stretches=r["stretches"], settings=settings,
                         statistic=stat, initial_thresholds=thr)


def _refined(rep: ContactReport, p: ArmParams, r: dict[str, Any], t_ref: int) -> ContactReport:
    """``rep`` with its events' forces re-estimated from the offline residual ``r`` (module
    :mod:`sensing.contact.refine`); the observer's start-up after each restart is left out."""
    import dataclasses

    from sensing.contact.refine import refine_forces

    t2 = (r["t_ns"] - t_ref).astype(np.float64) * 1e-9
    tau2 = np.array(r["tau"], dtype=np.float64)
    for a, _ in r["stretches"]:
        tau2[(t2 >= t2[a]) & (t2 < t2[a] + 0.2)] = np.nan
    try:
        evs = refine_forces(p, rep.events, t2, r["q"], tau2, peak_window_s=rep.settings["detect"]["peak_window_s"],
                            rcond=rep.settings["detect"]["rcond"], source="offline state estimate (rts)")
    except DataError as err:  # too little free motion around the events: the online forces stay
        return dataclasses.replace(rep, settings={**rep.settings, "force_refined": f"no ({err})"})
    settings = {**rep.settings, "force_refined": "plateau and peak from the offline (rts) residual"}
    return dataclasses.replace(rep, events=tuple(evs), settings=settings)

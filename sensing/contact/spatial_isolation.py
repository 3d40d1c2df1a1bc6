"""Contact detection, isolation and force estimation on spatial PCC arms from momentum residuals.

The residual ``r (N, 3n)`` [N] of :class:`sensing.contact.spatial_observer.SpatialMomentumObserver`
is ``J_c(q)^T f`` low-passed, ``J_c = d point / d q`` ``(3, 3n)`` of the contact point ``c =
(segment j, arc fraction s)``, plus noise; ``J_c`` has zero columns beyond segment ``j``.  This
module follows the planar path (:mod:`sensing.contact.isolation`, :mod:`sensing.contact.online`)
with a 3D force per candidate, and reuses its dimension-free parts: the noise model and the
chi-square thresholds (:mod:`sensing.contact.noise`), the block sums
(:func:`sensing.contact.isolation.block_sums`) and the peak window (:func:`sensing.contact.refine.peak_window`).

Detection (:func:`event_spans`)
-------------------------------
``d_k = (r_k - mu)^T Sigma^-1 (r_k - mu)`` with ``mu, Sigma`` from a free stretch
(:class:`~sensing.contact.noise.ResidualNoise`); the start threshold ``h_on`` is set for a wanted
false-alarm rate per second (:func:`sensing.contact.noise.chi2_levels`: clumping of the low-passed
residual, Hotelling's law for the estimated ``mu, Sigma``), the release ``h_off`` below it.  An
event starts where ``d >= h_on`` and ends at the first sample of a stretch below ``h_off`` that lasts
``hold_s`` (hysteresis; a shorter dip does not split the event).  Events are intervals
``[start_s, end_s)``.

Isolation (:func:`isolate_spatial`)
-----------------------------------
Each candidate ``c`` on a grid (``K`` points a segment, ``s = k / K``) is tried with a free 3D force
per block of ``B`` samples (``block_s``).  The residual is whitened in time by the noise model's AR
filter (innovations ``e_k = x_k - sum phi_i x_{k-i}``, covariance ``s_e Sigma``, nearly independent)
and in space by ``Sigma = L L^T``: with ``y_b = L^-1 sum_{k in b} e_k / sqrt(B s_e)`` and
``A = L^-1 J_c(q_b)^T`` ``(3n, 3)``,

    ``D_c = sum_b (|y_b|^2 - |P_A y_b|^2)``    (the Mahalanobis misfit, ``-2 log`` likelihood),

``S_c = D_c + 2 r_c N_b`` (Akaike, ``r_c = rank J_c`` force components, ``N_b`` blocks).  The
segment is the best candidate's; the runner-up is the best candidate on another segment; the margin
``(S_runner - S_best) / max(1, D_best / ((3n - r) N_b))`` (``2 log`` likelihood ratio, deflated by
the quasi-likelihood dispersion where the best contact leaves more misfit than noise) below
``decision_margin`` (3, :data:`sensing.contact.isolation.DECISION_MARGIN`) is **undecidable**.

Force (:func:`spatial_force_track`)
-----------------------------------
At the chosen point the per-sample weighted least-squares force of ``x_k`` (offset removed) through
the SVD of ``A = U S V^T``; directions with ``s_i < rcond s_1`` (0.05) are dropped (reported 0):
``J_c^T`` has a null space where the point's Jacobian loses rank, and a nearly null one where a
direction is felt far more weakly than the others (on a straight arm a pull along the backbone
only stretches the segments, through the elongation coordinates alone: the weakest direction).
The observable directions (rows of ``V^T``, base frame), their per-sample noise ``1 / s_i`` [N],
the dropped (null) directions and ``cond(J_c)`` come with every event.  The plateau is the median of the force over the event's samples at least ``settle_s`` (default
``3 / K_O``) after its start.

Where the arc is not determined
~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~~
On the first segment of a nearly straight arm the arc and the force trade off exactly to first
order: a point at arc fraction ``s`` feels ``(s^2 L / 2d) f_lateral`` in its bending coordinates and
``s f_axial`` in its elongation, so every ``s`` explains the residual with a suitably scaled force
and the arc range spans the segment.  The force is then evaluated (``force_arc_fraction``) at the
candidate of the arc range whose plateau force is smallest: a lower bound of the force's size,
reported with ``arc_determined = False``, instead of the arbitrary (often 10x too large) force at
the best-scoring arc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensing.contact.isolation import DECISION_MARGIN, RCOND, block_sums
from sensing.contact.noise import Thresholds, statistic
from sensing.contact.refine import peak_window
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "spatial_candidates",
    "SpatialIsolation",
    "isolate_spatial",
    "SpatialForceTrack",
    "spatial_force_track",
    "SpatialContactEvent",
    "event_spans",
    "detect_spatial_contacts",
    "innovations",
    "ARCS_PER_SEGMENT",
    "HOLD_S",
    "BLOCK_S",
]

ARCS_PER_SEGMENT = 8
"""Default candidate points per segment."""

HOLD_S = 0.05
"""[s] Default time the statistic must stay below the release level for an event to end."""

BLOCK_S = 0.1
"""[s] Default length of a block with one free force in the isolation."""

_TINY = 1e-9  # relative singular value treated as zero in the misfit (rank deficiency, round-off)


def _model(params: Any) -> SpatialPCC:
    if isinstance(params, SpatialPCC):
        return params
    if isinstance(params, SpatialArmParams):
        return SpatialPCC(params)
    raise ParameterError(f"params: expected a SpatialArmParams or SpatialPCC, got {type(params).__name__}")


def spatial_candidates(params: SpatialArmParams | SpatialPCC, arcs_per_segment: int = ARCS_PER_SEGMENT) -> np.ndarray:
    """The candidate grid ``(G, 2)``: rows ``(segment (0-based), s)``, arc fraction ``s = k / K``, ``k = 1..K``."""
    model = _model(params)
    if not (isinstance(arcs_per_segment, int | np.integer) and 1 <= arcs_per_segment <= 64):
        raise ParameterError(f"arcs_per_segment: expected 1..64 points per segment, got {arcs_per_segment!r}")
    k = np.arange(1, int(arcs_per_segment) + 1) / float(arcs_per_segment)
    return np.asarray([(j, kk) for j in range(model.n) for kk in k], dtype=np.float64)


def innovations(x: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """AR innovations ``e_k = x_k - sum_i phi_i x_{k-i}`` of ``x (N, k)`` (the first ``p`` samples use
    the samples there are)."""
    e = np.array(x, dtype=np.float64, copy=True)
    for i, ph in enumerate(np.asarray(phi, dtype=np.float64), start=1):
        if i < x.shape[0]:
            e[i:] -= ph * x[:-i]
    return e


def _whitened_jacobians(model: SpatialPCC, q: np.ndarray, chol: np.ndarray, seg: int, s: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    jac = model.jacobian(q, seg, s)  # (N, 3, 3n)
    a = np.linalg.solve(chol, np.swapaxes(jac, -1, -2))  # (N, 3n, 3) = L^-1 J^T
    return jac, a


@dataclass(frozen=True, eq=False)
class SpatialIsolation:
    """Where a contact acts, from one event's samples (module notes).

    Attributes
    ----------
    best, runner_up : int
        Rows of the candidate grid: the best, and the best on another segment (-1: none).
    margin : float
        Deflated ``S_runner - S_best`` (``inf`` without a runner-up).
    decided : bool
        ``margin >= decision_margin``.
    arc_range : (float, float)
        Arc fractions of the chosen segment within the margin of the best.
    scores : (G,)
        ``S_c``.
    misfit_per_dof : float
        ``D_best / ((3n - r) N_b)``: about 1 when one contact explains the residual to its noise.
    n_blocks : int
        Blocks used.
    """

    best: int
    runner_up: int
    margin: float
    decided: bool
    arc_range: tuple[float, float]
    scores: np.ndarray
    misfit_per_dof: float
    n_blocks: int


def isolate_spatial(params: SpatialArmParams | SpatialPCC, q: Any, innov: Any, chol: Any, innovation_ratio: float,
                    candidates: Any, *, block: int = 1, decision_margin: float = DECISION_MARGIN) -> SpatialIsolation:
    """Isolate one event's contact.

    Parameters
    ----------
    params
        The arm.
    q : (N, 3n) [m]
        Configuration at the event's samples.
    innov : (N, 3n) [N]
        The residual's AR innovations (offset removed; :func:`innovations`).
    chol : (3n, 3n)
        Lower Cholesky factor of the free-motion covariance ``Sigma`` [N].
    innovation_ratio
        ``s_e``: innovation covariance / ``Sigma``.
    candidates : (G, 2)
        :func:`spatial_candidates`.
    block
        Samples per block with one free force.
    decision_margin
        Margin below which the segment is undecidable.

    Returns
    -------
    SpatialIsolation
    """
    model = _model(params)
    nq = model.nq
    q = np.asarray(as_array("q", q), dtype=np.float64)
    e = np.asarray(as_array("innovations", innov), dtype=np.float64)
    chol = np.asarray(chol, dtype=np.float64)
    cands = np.asarray(candidates, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != nq or e.shape != q.shape or q.shape[0] == 0:
        raise ShapeError(f"isolate_spatial: q and innovations must be (N >= 1, {nq}) alike, got {q.shape}, {e.shape}")
    if chol.shape != (nq, nq):
        raise ShapeError(f"isolate_spatial: chol must be ({nq}, {nq}), got {chol.shape}")
    if not (math.isfinite(innovation_ratio) and innovation_ratio > 0):
        raise ParameterError(f"innovation_ratio: expected > 0, got {innovation_ratio!r}")
    qb, eb, blen = block_sums(q, e, block)
    y = (np.linalg.solve(chol, eb.T) / np.sqrt(blen)).T  # (N_b, 3n), each block ~ blen s_e Sigma
    n_b = y.shape[0]
    yy = np.sum(y * y, axis=1)
    d = np.zeros(cands.shape[0])
    ranks = np.zeros(cands.shape[0], dtype=np.int64)
    for c, (seg, s) in enumerate(cands):
        _, a = _whitened_jacobians(model, qb, chol, int(seg), float(s))
        u, sv, _ = np.linalg.svd(a, full_matrices=False)  # (N_b, 3n, 3), (N_b, 3)
        keep = sv > _TINY * sv[:, :1]
        proj = np.einsum("nik,ni->nk", u, y) * keep
        d[c] = float(np.sum(np.maximum(yy - np.sum(proj * proj, axis=1), 0.0)))
        ranks[c] = int(np.max(np.sum(keep, axis=1)))
    d /= innovation_ratio
    scores = d + 2.0 * ranks * n_b
    best = int(np.argmin(scores))
    segs = cands[:, 0].astype(int)
    dof = max((nq - int(ranks[best])) * n_b, 1)
    disp = max(1.0, float(d[best]) / dof)
    other = segs != segs[best]
    runner = int(np.flatnonzero(other)[np.argmin(scores[other])]) if other.any() else -1
    margin = float(scores[runner] - scores[best]) / disp if runner >= 0 else math.inf
    on_seg = np.flatnonzero((segs == segs[best]) & (scores <= scores[best] + decision_margin * disp))
    arcs = cands[on_seg, 1]
    return SpatialIsolation(best=best, runner_up=runner, margin=margin, decided=bool(margin >= decision_margin),
                            arc_range=(float(arcs.min()), float(arcs.max())), scores=scores,
                            misfit_per_dof=float(d[best] / dof), n_blocks=int(n_b))


@dataclass(frozen=True, eq=False)
class SpatialForceTrack:
    """Force estimates at one contact point over samples (module notes).

    Attributes
    ----------
    force : (N, 3) [N]
        Base frame; unobservable components 0.
    singular : (N, 3)
        Singular values of the whitened ``A = L^-1 J_c^T`` [1/N].
    directions : (N, 3, 3)
        Right singular vectors (rows, base frame), strongest first.
    observable : (N, 3) bool
        Whether each direction is kept (``s_i >= rcond s_1``).
    condition : (N,)
        ``cond(J_c)`` (``inf`` where rank deficient).
    point : (N, 3) [m]
        The contact point, base frame.
    """

    force: np.ndarray
    singular: np.ndarray
    directions: np.ndarray
    observable: np.ndarray
    condition: np.ndarray
    point: np.ndarray


def spatial_force_track(params: SpatialArmParams | SpatialPCC, q: Any, x: Any, chol: Any, segment: int, s: float,
                        *, rcond: float = RCOND) -> SpatialForceTrack:
    """Weighted least-squares 3D force at ``(segment, s)`` for every sample.

    Parameters
    ----------
    params
        The arm.
    q : (N, 3n) [m]
        Configuration.
    x : (N, 3n) [N]
        Residual minus the free-motion offset.
    chol : (3n, 3n)
        Lower Cholesky factor of the free-motion covariance.
    segment, s
        Contact point (0-based segment, arc fraction).
    rcond
        Relative singular-value cut.

    Returns
    -------
    SpatialForceTrack
    """
    model = _model(params)
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if q.shape != x.shape or q.shape[1] != model.nq:
        raise ShapeError(f"spatial_force_track: q and x must be (N, {model.nq}) alike, got {q.shape}, {x.shape}")
    chol = np.asarray(chol, dtype=np.float64)
    jac, a = _whitened_jacobians(model, q, chol, int(segment), float(s))
    y = np.linalg.solve(chol, x.T).T
    u, sv, vt = np.linalg.svd(a, full_matrices=False)
    keep = sv >= max(float(rcond), 1e-12) * sv[:, :1]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    coef = np.einsum("nik,ni->nk", u, y) * inv
    force = np.einsum("nkj,nk->nj", vt, coef)
    svj = np.linalg.svd(jac, compute_uv=False)
    tiny = svj[:, -1] <= 1e-12 * svj[:, 0]
    cond = np.where(tiny, np.inf, svj[:, 0] / np.where(tiny, 1.0, svj[:, -1]))
    return SpatialForceTrack(force=force, singular=sv, directions=vt, observable=keep, condition=cond,
                             point=model.point(q, int(segment), float(s)))


@dataclass(frozen=True, eq=False)
class SpatialContactEvent:
    """One detected contact on a spatial arm.

    Attributes
    ----------
    start_s, end_s : float [s]
        The event's interval ``[start, end)`` (``end`` the first sample of the final quiet stretch,
        or the record's end for an event still open there).
    segment : int
        Contact segment (0-based).
    arc_fraction : float
        Contact point along it, fraction of its length.
    isolation : str
        ``"decided"`` or ``"undecidable"``.
    runner_up_segment : int
        Best candidate's segment on another segment (-1: none).
    runner_up_arc_fraction : float
    margin : float
        Deflated ``2 log`` likelihood ratio against the runner-up.
    arc_range : (float, float)
        Arc fractions within the margin.
    arc_determined : bool
        Whether the arc range holds only the best candidate and its grid neighbours.
    force_arc_fraction : float
        Where the force was evaluated (the best arc, or the smallest-force arc of the range).
    plateau_force_N : (3,) [N]
        Median force over the settled part of the event (base frame; unobservable parts 0).
    peak_force_N : (3,) [N]
        Largest window mean along the plateau's direction.
    peak_time_s : float
    observable_directions : tuple of (3,)
        Unit force directions the residual resolves at the peak (base frame).
    null_directions : tuple of (3,)
        Directions dropped there (``J_c^T`` nearly blind to them).
    force_sd_N : tuple of float
        Per-sample noise along each observable direction [N].
    condition : float
        ``cond(J_c)`` at the peak.
    whitened_condition : float
        ``s_1 / s_3`` of ``L^-1 J_c^T`` at the peak (how unevenly the noise lets the directions be seen).
    misfit_per_dof : float
    statistic_peak : float
    n_samples : int
        Samples in the event.
    extra : dict
    """

    start_s: float
    end_s: float
    segment: int
    arc_fraction: float
    isolation: str
    runner_up_segment: int
    runner_up_arc_fraction: float
    margin: float
    arc_range: tuple[float, float]
    arc_determined: bool
    force_arc_fraction: float
    plateau_force_N: tuple[float, float, float]
    peak_force_N: tuple[float, float, float]
    peak_time_s: float
    observable_directions: tuple[tuple[float, float, float], ...]
    null_directions: tuple[tuple[float, float, float], ...]
    force_sd_N: tuple[float, ...]
    condition: float
    whitened_condition: float
    misfit_per_dof: float
    statistic_peak: float
    n_samples: int
    extra: dict[str, Any] = field(default_factory=dict)


def event_spans(t: Any, d: Any, on: float, off: float, *, hold_s: float = HOLD_S, skip_s: float = 0.0
                ) -> list[tuple[int, int]]:
    """Event intervals of a statistic with hysteresis, as index spans ``[a, b)``.

    An event starts at a sample with ``d >= on`` (not within ``skip_s`` [s] of ``t[0]``) and ends at
    the first sample of a stretch of ``d < off`` lasting at least ``hold_s`` [s] (``b = N`` for an
    event still open at the end).
    """
    t = np.asarray(t, dtype=np.float64).ravel()
    d = np.asarray(d, dtype=np.float64).ravel()
    if t.shape != d.shape:
        raise ShapeError(f"event_spans: t and d must be (N,) alike, got {t.shape}, {d.shape}")
    if not (off <= on):
        raise ParameterError(f"event_spans: the release level {off} must not exceed the start level {on}")
    spans: list[tuple[int, int]] = []
    if not math.isfinite(on) or t.size == 0:
        return spans
    k, n_s = 0, t.size
    t0 = float(t[0])
    while k < n_s:
        if d[k] >= on and t[k] - t0 >= skip_s:
            a = k
            below = -1
            k += 1
            while k < n_s:
                if d[k] < off:
                    if below < 0:
                        below = k
                    if t[k] - t[below] >= hold_s:
                        break
                else:
                    below = -1
                k += 1
            b = below if (below >= 0 and k < n_s) else n_s
            spans.append((a, b))
            k = max(b, a + 1)
        else:
            k += 1
    return spans


def detect_spatial_contacts(params: SpatialArmParams | SpatialPCC, t: Any, q: Any, tau: Any, thresholds: Thresholds,
                            *, gain: float, arcs_per_segment: int = ARCS_PER_SEGMENT, hold_s: float = HOLD_S,
                            skip_s: float = 0.2, block_s: float = BLOCK_S, settle_s: float | None = None,
                            peak_window_s: float = 0.1, rcond: float = RCOND,
                            decision_margin: float = DECISION_MARGIN) -> list[SpatialContactEvent]:
    """Detect, isolate and estimate contacts over a record (module notes).

    Parameters
    ----------
    params
        The arm.
    t : (N,) [s]
        Sample times, increasing.
    q : (N, 3n) [m]
        Configuration (as given to the observer).
    tau : (N, 3n) [N]
        Observer residual.
    thresholds
        ``"chi2"`` thresholds of the free-motion residual (:func:`sensing.contact.noise.calibrate_thresholds`).
    gain
        The observer's ``K_O`` [1/s] (sets the default ``settle_s = 3 / K_O``).
    arcs_per_segment, hold_s, skip_s, block_s, peak_window_s, rcond, decision_margin
        See the module notes; ``skip_s`` is the observer's start-up left out [s].
    settle_s
        [s] Samples this soon after an event's start are left out of its plateau.

    Returns
    -------
    list of SpatialContactEvent
    """
    model = _model(params)
    nq = model.nq
    t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
    q = np.asarray(as_array("q", q), dtype=np.float64)
    r = np.asarray(as_array("tau", tau), dtype=np.float64)
    if q.shape != (t.size, nq) or r.shape != q.shape:
        raise ShapeError(f"detect_spatial_contacts: t (N,), q and tau (N, {nq}) must agree, got {t.shape}, "
                         f"{q.shape}, {r.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise DataError("detect_spatial_contacts: t must hold 2+ strictly increasing times [s]")
    if not isinstance(thresholds, Thresholds) or thresholds.method != "chi2" or thresholds.n_segments != nq:
        raise ParameterError(f"thresholds: expected 'chi2' thresholds of a {nq}-component residual "
                             "(sensing.contact.noise.calibrate_thresholds on a free stretch)")
    if not (math.isfinite(gain) and gain > 0):
        raise ParameterError(f"gain: expected the observer's K_O > 0 [1/s], got {gain!r}")
    settle = 3.0 / gain if settle_s is None else float(settle_s)
    noise = thresholds.noise
    chol = np.linalg.cholesky(noise.covariance)
    phi = noise.ar
    s_e = noise.innovation_ratio
    x = r - noise.mean
    e_all = innovations(x, phi)
    d = statistic(r, thresholds)
    dt = float(np.median(np.diff(t)))
    block = max(1, int(round(block_s / dt)))
    cands = spatial_candidates(model, arcs_per_segment)
    events = []
    for a, b in event_spans(t, d, thresholds.chi2_on, thresholds.chi2_off, hold_s=hold_s, skip_s=skip_s):
        sel = a + np.flatnonzero(d[a:b] >= thresholds.chi2_off)
        if sel.size == 0:
            sel = np.arange(a, max(b, a + 1))
        iso = isolate_spatial(model, q[sel], e_all[sel], chol, s_e, cands, block=block, decision_margin=decision_margin)
        seg, s_c = int(cands[iso.best, 0]), float(cands[iso.best, 1])
        settled = t[sel] - t[a] >= settle
        if settled.sum() < 3:
            settled[:] = True
        step = 1.0 / arcs_per_segment
        determined = iso.arc_range[1] - iso.arc_range[0] <= 2.0 * step * 1.001
        arcs = [s_c] if determined else [float(v) for v in cands[(cands[:, 0] == seg)
                                                               & (cands[:, 1] >= iso.arc_range[0] - 1e-12)
                                                               & (cands[:, 1] <= iso.arc_range[1] + 1e-12), 1]]
        best_norm = math.inf
        for s_try in arcs:
            ft_try = spatial_force_track(model, q[sel], x[sel], chol, seg, s_try, rcond=rcond)
            f_try = np.median(ft_try.force[settled], axis=0)
            if float(np.linalg.norm(f_try)) < best_norm:
                best_norm, ft, f_pl, s_f = float(np.linalg.norm(f_try)), ft_try, f_try, s_try
        w = int(min(max(1, round(peak_window_s / dt)), sel.size))
        u = f_pl / max(float(np.linalg.norm(f_pl)), 1e-300)
        f_pk, kp = peak_window(ft.force, u, w)
        keep = ft.observable[kp]
        dirs = tuple(tuple(float(v) for v in ft.directions[kp, i]) for i in range(3) if keep[i])
        null = tuple(tuple(float(v) for v in ft.directions[kp, i]) for i in range(3) if not keep[i])
        sv = ft.singular[kp]
        runner = iso.runner_up
        events.append(SpatialContactEvent(
            start_s=float(t[a]), end_s=float(t[b]) if b < t.size else float(t[-1]), segment=seg, arc_fraction=s_c,
            isolation="decided" if iso.decided else "undecidable",
            runner_up_segment=int(cands[runner, 0]) if runner >= 0 else -1,
            runner_up_arc_fraction=float(cands[runner, 1]) if runner >= 0 else math.nan, margin=float(iso.margin),
            arc_range=iso.arc_range, arc_determined=bool(determined), force_arc_fraction=float(s_f),
            plateau_force_N=tuple(float(v) for v in f_pl),  # type: ignore[arg-type]
            peak_force_N=tuple(float(v) for v in f_pk), peak_time_s=float(t[sel[kp]]),  # type: ignore[arg-type]
            observable_directions=dirs, null_directions=null,  # type: ignore[arg-type]
            force_sd_N=tuple(float(1.0 / sv[i]) for i in range(3) if keep[i]), condition=float(ft.condition[kp]),
            whitened_condition=float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
            misfit_per_dof=iso.misfit_per_dof, statistic_peak=float(d[a:b].max()), n_samples=int(b - a),
            extra={"open_at_end": bool(b >= t.size), "n_blocks": iso.n_blocks, "threshold": float(thresholds.chi2_on),
                   "release": float(thresholds.chi2_off)}))
    return events

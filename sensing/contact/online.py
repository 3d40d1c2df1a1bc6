"""Chi-square contact detection with model-based isolation, online and offline with the same numbers.

:class:`ContactDetector` takes one observer residual sample at a time (``update(t, q, tau)``, a few
microseconds, compiled) and reports contact events; :func:`detect_contacts` runs the same steps over
a whole record.

Per sample
----------
1. The whitened statistic ``d = (r - mu)^T Sigma^-1 (r - mu)`` (:mod:`sensing.contact.noise`).
2. An event starts when ``d >= h_on`` (after the observer's start-up, ``skip_s``), or with
   ``change="cusum"`` when the multivariate CUSUM of the whitened AR innovations crosses its
   threshold for the same false-alarm rate (:mod:`sensing.contact.change`: it sums the evidence
   of a change in mean over samples instead of waiting for one low-passed value; inside an event
   it is held at its threshold while it keeps alarming, counts as ``d >= h_off`` then, and
   restarts at 0 when the event ends), and lasts while
   ``d`` comes back above the release level ``h_off`` within ``hold_s``: a release is the end of
   the event, and a dip shorter than ``hold_s`` (a bounce, the transient after a release) does
   not start a new one.  The event's end is the first sample of the final stretch below ``h_off``.
3. Inside an event every sample above ``h_off`` adds its innovation to a block; each complete
   block (``block_s``) adds its misfit at every candidate contact point
   (:mod:`sensing.contact.isolation`, weighted by the free-motion covariance), and the best
   candidate so far and its force at this sample are output.
4. Outside events, samples that stay below ``h_off`` are free motion: after ``commit_lag_s`` more
   quiet samples (so that the onset of a contact not yet detected is never taken for noise) they
   join the noise statistics, and the thresholds are recomputed from time to time (``adapt``).  A
   detector calibrated on a short window, whose thresholds are high or not yet armed because the
   window held too few independent samples, so becomes as sensitive as a long calibration would
   have made it once it has seen that much free motion.

At the end of an event the isolation (best and runner-up segment, margin, two-contact test) and the
force (plateau, peak, observable directions) are computed from the event's stored samples
(:func:`sensing.contact.isolation.isolate`, :func:`~sensing.contact.isolation.force_track`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from sensing.contact.change import DEFAULT_REFERENCE, cusum_threshold, innovation_inflation
from sensing.contact.isolation import (
    ARCS_PER_SEGMENT,
    DECISION_MARGIN,
    PAIR_MARGIN,
    RCOND,
    candidate_ranks,
    chain_terms,
    contact_candidates,
    fit_force,
    force_track,
    forward_solve,
    isolate,
    point_jacobian,
    whiten_columns,
)
from sensing.contact.noise import TAIL_GUARD, ResidualNoise, Thresholds, json_float
from sensing.contact.records import ContactEvent
from sensing.contact.refine import peak_window
from sensing.contact.uncertainty import chol_with
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = ["ContactDetector", "DetectorTrace", "detect_contacts", "STARTED", "ENDED", "RECALIBRATE"]

STARTED, ENDED, RECALIBRATE, BAD_SAMPLE = 1, 2, 4, 8
"""Status bits of one update: an event started / ended at this sample; thresholds due; NaN input."""

_JIT = {"cache": True, "nogil": True}

# integer configuration / state slots
_C_P, _C_HOLD, _C_LAG, _C_L, _C_G, _C_CAP, _C_NEXT, _C_ADAPT, _C_BLOCK, _C_CHANGE, _C_MCOV = range(11)
_F_ON, _F_OFF, _F_SE, _F_SKIP, _F_RCOND, _F_CH, _F_CK, _F_CSC = range(8)
(_S_MODE, _S_BELOW, _S_QUIET, _S_SEEN, _S_COUNT, _S_CONTIG, _S_LASTC, _S_NACT, _S_START, _S_TRUNC,
 _S_BEST, _S_TOTAL, _S_BCOUNT, _S_NBLK) = range(14)
_T_RESET, _T_START, _T_DPEAK, _T_PEAK, _T_BELOW, _T_LAST = range(6)


@njit(**_JIT)
def _step(t, q, r, icfg, fcfg, ist, fst, mu, chol, phi, cands, ranks, lengths, shift, ring, ring_k,
          s1, s2, lp, la, lb, lc, cost, buf_t, buf_q, buf_x, buf_e, buf_d, wk, out, mcov,
          chol_t) -> int:  # pragma: no cover
    """One detector update (module notes); returns status bits.  ``out (7,)``: ``d``, in event
    (0/1), best candidate (-1 none), ``fx``, ``fy`` [N] of that candidate at this sample, ``h_on``,
    the CUSUM's ``|S|`` (0 with the chi-square start rule).  With ``icfg[_C_MCOV]`` set, ``d`` is
    whitened by ``chol chol^T + mcov`` (``mcov (n, n)``, the model-uncertainty covariance of this
    sample, :mod:`sensing.contact.uncertainty`; ``chol_t (n, n)`` scratch)."""
    n = q.shape[0]
    for i in range(n):
        if not (math.isfinite(q[i]) and math.isfinite(r[i])):
            return 8
    status = 0
    depth = ring.shape[0]
    k = ist[_S_SEEN]
    pos = k % depth
    for i in range(n):
        ring[pos, i] = r[i]
    ring_k[pos] = k
    x = wk[5]  # rows 0..4: chain_terms
    y = wk[6]
    e = wk[7]
    ye = wk[8]
    jac = wk[9:11]
    bsum = wk[11]
    cus = wk[12]
    for i in range(n):
        x[i] = r[i] - mu[i]
        e[i] = x[i]
    p = icfg[_C_P]
    for lag in range(1, p + 1):
        if k - lag < 0:
            break
        pp = (k - lag) % depth
        if ring_k[pp] != k - lag:
            break
        for i in range(n):
            e[i] -= phi[lag - 1] * (ring[pp, i] - mu[i])
    forward_solve(chol, x, y)
    d = 0.0
    if icfg[_C_MCOV] == 1:  # the state-dependent covariance: the statistic only (isolation keeps chol)
        chol_with(chol, mcov, chol_t)
        forward_solve(chol_t, x, ye)
        for i in range(n):
            d += ye[i] * ye[i]
    else:
        for i in range(n):
            d += y[i] * y[i]
    h_on = fcfg[_F_ON]
    h_off = fcfg[_F_OFF]
    started = t - fst[_T_RESET] >= fcfg[_F_SKIP]
    alarm = d >= h_on
    cs = 0.0
    if icfg[_C_CHANGE] == 1:  # CUSUM of the whitened innovations (sensing.contact.change)
        if started and fcfg[_F_CSC] > 0.0:
            forward_solve(chol, e, ye)
            c2 = 0.0
            for i in range(n):
                cus[i] += ye[i] * fcfg[_F_CSC]
                c2 += cus[i] * cus[i]
            c = math.sqrt(c2)
            shrink = 1.0 - fcfg[_F_CK] / c if c > fcfg[_F_CK] else 0.0
            cs = c * shrink
            if cs > fcfg[_F_CH]:  # held at the threshold while alarming: it falls soon after a release
                shrink *= fcfg[_F_CH] / cs
            for i in range(n):
                cus[i] *= shrink
        else:
            for i in range(n):
                cus[i] = 0.0
        alarm = cs > fcfg[_F_CH]
    a = np.empty((n, 2))
    fv = np.zeros(2)
    ev = np.zeros(6)
    out[2] = -1.0
    out[3] = np.nan
    out[4] = np.nan
    if ist[_S_MODE] == 0 and started and alarm:
        ist[_S_MODE] = 1
        ist[_S_BELOW] = 0
        ist[_S_NACT] = 0
        ist[_S_START] = k
        ist[_S_TRUNC] = 0
        ist[_S_TOTAL] = 0
        ist[_S_BEST] = -1
        ist[_S_BCOUNT] = 0
        ist[_S_NBLK] = 0
        for i in range(n):
            bsum[i] = 0.0
        fst[_T_START] = t
        fst[_T_DPEAK] = d
        fst[_T_PEAK] = t
        for c in range(cost.shape[0]):
            cost[c] = 0.0
        status |= 1
    if ist[_S_MODE] == 1:
        ist[_S_QUIET] = 0
        ist[_S_TOTAL] += 1
        if d >= h_off or alarm:
            ist[_S_BELOW] = 0
            na = ist[_S_NACT]
            if na < buf_t.shape[0]:
                buf_t[na] = t
                buf_d[na] = d
                for i in range(n):
                    buf_q[na, i] = q[i]
                    buf_x[na, i] = x[i]
                    buf_e[na, i] = e[i]
            else:
                ist[_S_TRUNC] = 1
            ist[_S_NACT] = na + 1
            if d > fst[_T_DPEAK]:
                fst[_T_DPEAK] = d
                fst[_T_PEAK] = t
            chain_terms(q, lengths, wk)
            for i in range(n):
                bsum[i] += e[i]
            ist[_S_BCOUNT] += 1
            if ist[_S_BCOUNT] >= icfg[_C_BLOCK]:  # a block of innovations complete: every candidate's misfit
                forward_solve(chol, bsum, ye)
                scale = 1.0 / (fcfg[_F_SE] * ist[_S_BCOUNT])
                nb = ist[_S_NBLK] + 1
                best = -1
                best_s = 0.0
                for c in range(cands.shape[0]):
                    point_jacobian(q, lengths, int(cands[c, 0]), cands[c, 1], wk, jac)
                    whiten_columns(chol, jac, a)
                    cost[c] += fit_force(a, ye, 0.0, fv, ev) * scale
                    sc = cost[c] + 2.0 * ranks[c] * nb
                    if best < 0 or sc < best_s:
                        best = c
                        best_s = sc
                ist[_S_BEST] = best
                ist[_S_NBLK] = nb
                ist[_S_BCOUNT] = 0
                for i in range(n):
                    bsum[i] = 0.0
            best = ist[_S_BEST]
            if best >= 0:
                point_jacobian(q, lengths, int(cands[best, 0]), cands[best, 1], wk, jac)
                whiten_columns(chol, jac, a)
                fit_force(a, y, fcfg[_F_RCOND], fv, ev)
                out[3] = fv[0]
                out[4] = fv[1]
            out[2] = best
        else:
            if ist[_S_BELOW] == 0:
                fst[_T_BELOW] = t
            ist[_S_BELOW] += 1
            out[2] = ist[_S_BEST]
            if ist[_S_BELOW] >= icfg[_C_HOLD]:
                ist[_S_MODE] = 0
                for i in range(n):  # the CUSUM restarts: the release's own transient starts nothing
                    cus[i] = 0.0
                status |= 2
    else:
        if started and d < h_off:
            ist[_S_QUIET] += 1
        else:
            ist[_S_QUIET] = 0
        lag_n = icfg[_C_LAG]
        if icfg[_C_ADAPT] == 1 and ist[_S_QUIET] > lag_n:
            kc = k - lag_n
            pc = kc % depth
            if ring_k[pc] == kc:
                if ist[_S_LASTC] == kc - 1:
                    ist[_S_CONTIG] += 1
                else:
                    ist[_S_CONTIG] = 1
                ist[_S_LASTC] = kc
                for i in range(n):
                    xi = ring[pc, i] - shift[i]
                    s1[i] += xi
                    for j in range(n):
                        s2[i, j] += xi * (ring[pc, j] - shift[j])
                for lag in range(1, min(icfg[_C_L], ist[_S_CONTIG] - 1) + 1):
                    pl = (kc - lag) % depth
                    for i in range(n):
                        xi = ring[pc, i] - shift[i]
                        xl = ring[pl, i] - shift[i]
                        lp[i, lag - 1] += xi * xl
                        la[i, lag - 1] += xi
                        lb[i, lag - 1] += xl
                    lc[lag - 1] += 1.0
                ist[_S_COUNT] += 1
                if ist[_S_COUNT] >= icfg[_C_NEXT]:
                    status |= 4
    ist[_S_SEEN] = k + 1
    fst[_T_LAST] = t
    out[0] = d
    out[1] = float(ist[_S_MODE])
    out[5] = h_on
    out[6] = cs
    return status


@njit(**_JIT)
def _run(k0, t, q, r, icfg, fcfg, ist, fst, mu, chol, phi, cands, ranks, lengths, shift, ring, ring_k,
         s1, s2, lp, la, lb, lc, cost, buf_t, buf_q, buf_x, buf_e, buf_d, wk, rows, mcov,
         chol_t) -> tuple[int, int]:  # pragma: no cover
    """:func:`_step` over samples ``k0..`` until one needs attention (an event ended, thresholds due,
    a bad sample); returns ``(next sample, status)``.  ``rows (N, 8)``: ``out`` and ``h_off``;
    ``mcov (N, n, n)`` the model covariances (used where ``icfg[_C_MCOV]`` is set, else ``(1, n, n)``)."""
    out = np.zeros(7)
    per_sample = icfg[_C_MCOV] == 1
    for k in range(k0, t.shape[0]):
        km = k if per_sample else 0
        st = _step(t[k], q[k], r[k], icfg, fcfg, ist, fst, mu, chol, phi, cands, ranks, lengths, shift, ring,
                   ring_k, s1, s2, lp, la, lb, lc, cost, buf_t, buf_q, buf_x, buf_e, buf_d, wk, out,
                   mcov[km], chol_t)
        for j in range(7):
            rows[k, j] = out[j]
        rows[k, 7] = fcfg[_F_OFF]
        if st & 14:
            return k + 1, st
    return t.shape[0], 0


# ============================================================================= the detector
@dataclass(frozen=True, eq=False)
class DetectorTrace:
    """Per-sample outputs of :func:`detect_contacts`.

    Attributes
    ----------
    statistic : (N,)
        ``d``.
    threshold, release : (N,)
        ``h_on``, ``h_off`` in force at each sample (they fall as free motion adds to the statistics).
    in_event : (N,) bool
    candidate : (N,) int
        Best candidate so far inside an event (row of :attr:`ContactDetector.candidates`), -1 elsewhere.
    force : (N, 2) [N]
        That candidate's force at each event sample above the release level (NaN elsewhere).
    cusum : (N,)
        ``|S|`` of the CUSUM start rule (``change="cusum"``; 0 with the chi-square rule).
    """

    statistic: np.ndarray
    threshold: np.ndarray
    release: np.ndarray
    in_event: np.ndarray
    candidate: np.ndarray
    force: np.ndarray
    cusum: np.ndarray


class ContactDetector:
    """Online contact detector (module notes).

    Parameters
    ----------
    params
        The identified arm (segment lengths for the contact Jacobians).
    thresholds
        ``"chi2"`` :class:`~sensing.contact.noise.Thresholds` (from
        :func:`~sensing.contact.noise.calibrate_thresholds` on free motion, or from an earlier run).
    arcs_per_segment
        Candidate points per segment.
    hold_s : [s]
        How long the statistic must stay below the release level to end an event.
    commit_lag_s : [s]
        Free samples join the noise statistics only after this much quiet time after them.
    adapt
        Add free motion to the noise statistics and recompute the thresholds (module notes).
    skip_s : [s]
        Observer start-up after each :meth:`reset`: no event starts and nothing is added.
    block_s : [s]
        Innovations summed per free force in the isolation (:mod:`sensing.contact.isolation`).
    decision_margin, pair_margin, rcond
        Isolation and force settings (:mod:`sensing.contact.isolation`).
    peak_window_s : [s]
        The peak force is the largest force averaged over this window.
    max_event_s : [s]
        Samples stored per event (longer events keep their first ``max_event_s``).
    change
        Start rule: ``"chi2"`` (``d >= h_on``) or ``"cusum"``: the multivariate CUSUM of the whitened
        AR innovations, its threshold set for the same false-alarm rate per second
        (:mod:`sensing.contact.change`) and floored, where the calibration window's innovations
        were heavier-tailed than Gaussian, at ``TAIL_GUARD`` x that window's largest CUSUM
        (:attr:`Thresholds.calibration_cusum_peak`, for the same ``cusum_reference``); the release is
        the chi-square one in both.
    cusum_reference
        ``k_ref`` of the CUSUM (innovation standard deviations; half the shift detected fastest).
    """

    def __init__(self, params: ArmParams, thresholds: Thresholds, *, arcs_per_segment: int = ARCS_PER_SEGMENT,
                 hold_s: float = 0.1, commit_lag_s: float = 0.2, adapt: bool = True, skip_s: float = 0.2,
                 block_s: float = 0.1,
                 decision_margin: float = DECISION_MARGIN, pair_margin: float = PAIR_MARGIN, rcond: float = RCOND,
                 peak_window_s: float = 0.1, max_event_s: float = 120.0, change: str = "chi2",
                 cusum_reference: float = DEFAULT_REFERENCE) -> None:
        if not isinstance(thresholds, Thresholds) or thresholds.method != "chi2":
            raise ParameterError("ContactDetector: needs chi-square thresholds (calibrate_thresholds(..., "
                                 "method='chi2')); the per-segment rules run through detect_events")
        n = params.n_segments
        if thresholds.n_segments != n:
            raise ShapeError(f"ContactDetector: thresholds for {thresholds.n_segments} segments, the arm has {n}; "
                             "calibrate for this arm")
        for name, v in (("hold_s", hold_s), ("commit_lag_s", commit_lag_s), ("skip_s", skip_s), ("block_s", block_s),
                        ("peak_window_s", peak_window_s), ("max_event_s", max_event_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name}: expected a finite value >= 0 s, got {v!r}")
        if not (math.isfinite(decision_margin) and decision_margin >= 0 and math.isfinite(pair_margin)
                and pair_margin >= 0 and 0 <= rcond < 1):
            raise ParameterError(f"decision_margin, pair_margin >= 0 and 0 <= rcond < 1 expected, got "
                                 f"{decision_margin}, {pair_margin}, {rcond}")
        if change not in ("chi2", "cusum"):
            raise ParameterError(f"change: expected 'chi2' or 'cusum', got {change!r}")
        if not (math.isfinite(cusum_reference) and cusum_reference > 0):
            raise ParameterError(f"cusum_reference: expected > 0 (innovation standard deviations), got {cusum_reference!r}")
        self.params = params
        self.n = n
        self.settings = {"arcs_per_segment": int(arcs_per_segment), "hold_s": float(hold_s),
                         "commit_lag_s": float(commit_lag_s), "adapt": bool(adapt), "skip_s": float(skip_s),
                         "block_s": float(block_s),
                         "decision_margin": float(decision_margin), "pair_margin": float(pair_margin),
                         "rcond": float(rcond), "peak_window_s": float(peak_window_s), "max_event_s": float(max_event_s),
                         "change": change, "cusum_reference": float(cusum_reference)}
        self.settings["block"] = max(1, int(round(block_s / thresholds.noise.dt_s)))
        self.candidates = contact_candidates(params, arcs_per_segment)
        self._ranks = candidate_ranks(self.candidates)
        self._lengths = np.ascontiguousarray(params.lengths, dtype=np.float64)
        noise = thresholds.noise
        dt = noise.dt_s
        self._dt = dt
        big_l = noise.max_lag
        hold_n = max(1, int(round(hold_s / dt)))
        lag_n = max(1, int(round(commit_lag_s / dt)))
        self._icfg = np.array([0, hold_n, lag_n, big_l, self.candidates.shape[0],
                               max(1, int(round(max_event_s / dt))), 0, int(bool(adapt)),
                               max(1, int(round(block_s / dt))), int(change == "cusum"), 0], dtype=np.int64)
        self._fcfg = np.array([math.inf, math.inf, 1.0, float(skip_s), float(rcond), math.inf,
                               float(cusum_reference), 0.0])
        self._ist = np.zeros(14, dtype=np.int64)
        self._fst = np.zeros(6)
        self._shift = np.ascontiguousarray(noise.shift, dtype=np.float64).copy()
        self._s1 = noise.s1.copy()
        self._s2 = noise.s2.copy()
        self._lp = noise.lag_prod.copy()
        self._la = noise.lag_lead.copy()
        self._lb = noise.lag_trail.copy()
        self._lc = noise.lag_count.copy()
        self._ist[_S_COUNT] = noise.count
        self._mu = np.zeros(n)
        self._chol = np.eye(n)
        self._phi = np.zeros(big_l)
        self._ring = np.zeros((lag_n + big_l + 4, n))
        self._ring_k = np.full(lag_n + big_l + 4, -1, dtype=np.int64)
        cap = int(self._icfg[_C_CAP])
        self._cost = np.zeros(self.candidates.shape[0])
        self._buf_t = np.zeros(cap)
        self._buf_d = np.zeros(cap)
        self._buf_q = np.zeros((cap, n))
        self._buf_x = np.zeros((cap, n))
        self._buf_e = np.zeros((cap, n))
        self._wk = np.zeros((13, n))
        self._chol_t = np.zeros((n, n))
        self._no_mcov = np.zeros((1, n, n))
        self._out = np.zeros(7)
        self._false_alarm = thresholds.false_alarm_per_s
        self._release_p = thresholds.release_p
        self.initial_thresholds = thresholds
        self._cusum_floor = float(thresholds.calibration_cusum_peak)
        self._cusum_floor_reference = float(thresholds.cusum_reference)
        self.events: list[ContactEvent] = []
        self._install(thresholds)
        self.reset(0.0)

    # ----------------------------------------------------------------- thresholds
    def _install(self, thr: Thresholds) -> None:
        noise = thr.noise
        self.thresholds = thr
        self._mu[:] = noise.mean
        self._chol[:] = np.linalg.cholesky(noise.covariance)
        phi = noise.ar
        self._phi[:] = 0.0
        self._phi[: phi.size] = phi
        self._icfg[_C_P] = phi.size
        self._fcfg[_F_ON] = thr.chi2_on
        self._fcfg[_F_OFF] = thr.chi2_off
        self._fcfg[_F_SE] = noise.innovation_ratio
        self._mean_factor = noise.mean_factor
        infl = innovation_inflation(self.n, noise.dof, noise.mean_count)
        if math.isfinite(thr.chi2_on) and math.isfinite(infl):
            k_ref = float(self._fcfg[_F_CK])
            floor = self._cusum_floor if abs(self._cusum_floor_reference - k_ref) <= 1e-12 * k_ref else math.nan
            self._fcfg[_F_CH] = cusum_threshold(self.n, k_ref, thr.false_alarm_per_s, noise.dt_s, floor, TAIL_GUARD)
            self._fcfg[_F_CSC] = 1.0 / math.sqrt(noise.innovation_ratio * infl)
        else:  # not armed
            self._fcfg[_F_CH] = math.inf
            self._fcfg[_F_CSC] = 0.0
        self.settings["cusum_threshold"] = json_float(self._fcfg[_F_CH])
        self.settings["cusum_floor"] = json_float(TAIL_GUARD * self._cusum_floor) if abs(
            self._cusum_floor_reference - float(self._fcfg[_F_CK])) <= 1e-12 * float(self._fcfg[_F_CK]) else None
        count = noise.count
        self._icfg[_C_NEXT] = count + max(50, min(int(0.5 * count), 3000))  # recompute after 1.5 x the data

    def _recalibrate(self) -> None:
        noise = ResidualNoise.from_sums(self._shift, int(self._ist[_S_COUNT]), self._s1, self._s2, self._lp,
                                        self._la, self._lb, self._lc, self._dt)
        try:
            thr = Thresholds.chi2(noise, self._false_alarm, self._release_p,
                                  calibration_peak=self.initial_thresholds.calibration_peak,
                                  calibration_quantile=self.initial_thresholds.calibration_quantile,
                                  calibration_cusum_peak=self._cusum_floor,
                                  cusum_reference=self._cusum_floor_reference)
        except DataError:  # a degenerate interim covariance: keep the current thresholds, try again later
            self._icfg[_C_NEXT] = int(self._ist[_S_COUNT]) + 50
            return
        self._install(thr)

    @property
    def noise(self) -> ResidualNoise:
        """The noise statistics now (the calibration plus the free motion added)."""
        return ResidualNoise.from_sums(self._shift, int(self._ist[_S_COUNT]), self._s1, self._s2, self._lp, self._la,
                                       self._lb, self._lc, self._dt)

    # ----------------------------------------------------------------- online
    def reset(self, t0: float) -> None:
        """Start a new stretch at ``t0`` [s] (the observer restarted): start-up skipped, history cleared.

        The noise statistics and thresholds are kept; an event still open is closed first.
        """
        if self._ist[_S_MODE] == 1:
            self._finish_event(open_end=True)
        self._ist[[_S_MODE, _S_BELOW, _S_QUIET, _S_SEEN, _S_CONTIG, _S_NACT]] = 0
        self._ist[_S_LASTC] = -(10 ** 9)
        self._ring_k[:] = -1
        self._wk[12] = 0.0
        self._fst[_T_RESET] = float(t0)
        self._fst[_T_LAST] = -math.inf

    def update(self, t: float, q: Any, tau: Any, model_covariance: Any = None) -> int:
        """One residual sample: ``t`` [s], ``q (n,)`` [rad], ``tau (n,)`` [N m]; returns status bits.

        ``model_covariance (n, n)`` [N^2 m^2], optional: this sample's residual covariance from the
        parameters' uncertainty (:func:`sensing.contact.uncertainty.model_covariance`), added to the
        free-motion covariance in the statistic.
        :data:`STARTED`: an event started here; :data:`ENDED`: one ended (it is now the last of
        :attr:`events`).  The outputs of this sample are :attr:`statistic`, :attr:`in_event`,
        :attr:`candidate` and :attr:`force`.
        """
        if not t > self._fst[_T_LAST]:
            raise DataError(f"ContactDetector: time must increase, got t={t} after {self._fst[_T_LAST]}")
        qa = np.asarray(q, dtype=np.float64)
        ra = np.asarray(tau, dtype=np.float64)
        if qa.shape != (self.n,) or ra.shape != (self.n,):
            raise ShapeError(f"ContactDetector.update: q and tau must be ({self.n},), got {qa.shape}, {ra.shape}")
        if model_covariance is None:
            self._icfg[_C_MCOV] = 0
            mc = self._no_mcov[0]
        else:
            mc = np.asarray(model_covariance, dtype=np.float64)
            if mc.shape != (self.n, self.n):
                raise ShapeError(f"ContactDetector.update: model_covariance must be ({self.n}, {self.n}), got {mc.shape}")
            self._icfg[_C_MCOV] = 1
        st = _step(float(t), qa, ra, self._icfg, self._fcfg, self._ist, self._fst, self._mu, self._chol, self._phi,
                   self.candidates, self._ranks, self._lengths, self._shift, self._ring, self._ring_k, self._s1,
                   self._s2, self._lp, self._la, self._lb, self._lc, self._cost, self._buf_t, self._buf_q,
                   self._buf_x, self._buf_e, self._buf_d, self._wk, self._out, mc, self._chol_t)
        if st:
            self._attend(st, float(t))
        return st

    def _attend(self, st: int, t: float) -> None:
        if st & BAD_SAMPLE:
            raise DataError(f"ContactDetector: sample at t={t} holds NaN/inf; skip it or bridge the gap")
        if st & ENDED:
            self._finish_event(open_end=False)
        if st & RECALIBRATE:
            self._recalibrate()

    def finish(self) -> None:
        """Close an event still open at the end of the data (its end is the last sample)."""
        if self._ist[_S_MODE] == 1:
            self._finish_event(open_end=True)
            self._ist[_S_MODE] = 0

    @property
    def statistic(self) -> float:
        """``d`` of the last sample."""
        return float(self._out[0])

    @property
    def in_event(self) -> bool:
        """Whether the last sample is inside an event."""
        return bool(self._out[1])

    @property
    def candidate(self) -> tuple[int, float] | None:
        """Best contact so far in the current event, ``(segment (0-based), s [m])``, or None."""
        c = int(self._out[2])
        return None if c < 0 else (int(self.candidates[c, 0]), float(self.candidates[c, 1]))

    @property
    def force(self) -> np.ndarray:
        """Its force at the last sample ``(2,)`` [N] (NaN outside events)."""
        return self._out[3:5].copy()

    @property
    def armed(self) -> bool:
        """Whether the thresholds are finite (enough free motion seen)."""
        return math.isfinite(self._fcfg[_F_ON])

    # ----------------------------------------------------------------- events
    def _finish_event(self, *, open_end: bool) -> None:
        n_act = int(min(self._ist[_S_NACT], self._buf_t.size))
        t_end = float(self._fst[_T_BELOW] if self._ist[_S_BELOW] > 0 else self._fst[_T_LAST])
        if n_act == 0:
            return
        ev = event_from_samples(
            self.params, self.thresholds, self.candidates, self._buf_t[:n_act], self._buf_q[:n_act],
            self._buf_x[:n_act], self._buf_e[:n_act], self._buf_d[:n_act], start_s=float(self._fst[_T_START]),
            end_s=t_end, chol=self._chol.copy(), innovation_ratio=float(self._fcfg[_F_SE]),
            mean_factor=self._mean_factor, settings=self.settings,
            truncated=bool(self._ist[_S_TRUNC]), open_end=open_end)
        self.events.append(ev)


def event_from_samples(params: ArmParams, thresholds: Thresholds, candidates: np.ndarray, t: np.ndarray,
                       q: np.ndarray, x: np.ndarray, e: np.ndarray, d: np.ndarray, *, start_s: float, end_s: float,
                       chol: np.ndarray, innovation_ratio: float, mean_factor: float, settings: dict[str, Any],
                       truncated: bool = False, open_end: bool = False) -> ContactEvent:
    """A :class:`ContactEvent` from an event's stored samples (above the release level).

    ``t (N,)`` [s], ``q (N, n)`` [rad], ``x (N, n)`` residual minus offset and ``e (N, n)`` its
    innovations [N m], ``d (N,)`` the statistic; ``chol`` the covariance's Cholesky factor in use.
    """
    iso = isolate(params, q, e, chol, innovation_ratio, candidates, block=int(settings["block"]),
                  decision_margin=settings["decision_margin"], pair_margin=settings["pair_margin"])
    seg, s_c = int(candidates[iso.best, 0]), float(candidates[iso.best, 1])
    rcond = settings["rcond"]
    n_s = t.size
    dt = float(np.median(np.diff(t))) if n_s > 1 else 1.0
    w = int(min(max(1, round(settings["peak_window_s"] / dt)), n_s))
    kernel = np.ones(w) / w
    second = (-1, math.nan, (math.nan, math.nan), (math.nan, math.nan))
    if iso.pair is not None:
        (s1_, a1), (s2_, a2) = ((int(candidates[c, 0]), float(candidates[c, 1])) for c in iso.pair)
        f1, f2 = _pair_forces(params, q, x, chol, (s1_, a1), (s2_, a2))
        strong_first = np.mean(np.hypot(*f1.T)) >= np.mean(np.hypot(*f2.T))
        (seg, s_c), (oseg, os_c), fo = ((s1_, a1), (s2_, a2), f2) if strong_first else ((s2_, a2), (s1_, a1), f1)
        mag_o = np.convolve(np.hypot(fo[:, 0], fo[:, 1]), kernel, mode="same")
        ko = int(np.argmax(mag_o))
        wo = slice(max(0, ko - w // 2), min(n_s, max(0, ko - w // 2) + w))
        second = (oseg, os_c, tuple(float(v) for v in fo.mean(axis=0)), tuple(float(v) for v in fo[wo].mean(axis=0)))
    ft = force_track(params, q, x, chol, seg, s_c, rcond=rcond)
    f = ft.force
    # the peak: the largest window mean of the force along the plateau's direction (the window
    # mean of |f| would rise with the noise across that direction)
    f_dir = f.mean(axis=0)
    u = f_dir / max(float(np.hypot(*f_dir)), 1e-300)
    f_peak, kp = peak_window(f, u, w)  # located on a 3x longer mean: the largest noisy window is biased
    f_mean = f.mean(axis=0)
    keep = ft.observable[kp]
    dirs = tuple((float(ft.directions[kp, i, 0]), float(ft.directions[kp, i, 1])) for i in range(2) if keep[i])
    sd = tuple(float(1.0 / ft.singular[kp, i]) for i in range(2) if keep[i])
    plateau_sd = tuple(s * math.sqrt(mean_factor / n_s) for s in sd)
    kd = int(np.argmax(d))
    over = np.max(np.abs(x) / thresholds.values, axis=0)
    above = np.flatnonzero(over > 1.0)
    seg_thr = int(above.max()) if above.size else int(np.argmax(over))
    runner = iso.runner_up
    if iso.pair is not None:
        label = "two contacts"
    else:
        label = "decided" if iso.decided else "undecidable"
    extra = {"truncated": truncated, "open_at_end": open_end, "pair_gain": iso.pair_gain,
             "p_sample": thresholds.levels.get("p_sample"), "dof": thresholds.levels.get("dof")}
    return ContactEvent(
        start_s=float(start_s), end_s=float(end_s), segment=seg, arc_length_m=s_c, peak_time_s=float(t[kp]),
        peak_force_N=(float(f_peak[0]), float(f_peak[1])), mean_force_N=(float(f_mean[0]), float(f_mean[1])),
        peak_force_norm_N=float(np.hypot(*f_peak)), point_m=(float(ft.point[kp, 0]), float(ft.point[kp, 1])),
        condition=float(ft.condition[kp]), peak_ratio=float(math.sqrt(d[kd] / thresholds.chi2_on)),
        peak_tau_Nm=tuple(float(v) for v in x[kd]), segment_by_threshold=seg_thr, isolation=label,
        runner_up_segment=int(candidates[runner, 0]) if runner >= 0 else -1,
        runner_up_arc_length_m=float(candidates[runner, 1]) if runner >= 0 else math.nan,
        margin=float(iso.margin), arc_range_m=iso.arc_range_m, observable_directions=dirs, force_sd_N=sd,
        plateau_sd_N=plateau_sd, second_segment=second[0], second_arc_length_m=second[1],
        second_mean_force_N=second[2], second_peak_force_N=second[3], misfit_per_dof=iso.misfit_per_dof,
        statistic_peak=float(d[kd]), threshold=float(thresholds.chi2_on), n_samples=int(n_s), extra=extra)


def _pair_forces(params: ArmParams, q: np.ndarray, x: np.ndarray, chol: np.ndarray, c1: tuple[int, float],
                 c2: tuple[int, float]) -> tuple[np.ndarray, np.ndarray]:
    """Joint weighted least-squares forces ``(N, 2)`` each at two contact points."""
    from sysid.model.planar import PlanarPCC

    model = PlanarPCC(params)
    jt = np.concatenate([np.swapaxes(model.jacobian(q, c[0], c[1]), -1, -2) for c in (c1, c2)], axis=-1)
    a = np.linalg.solve(chol, jt)  # (N, n, 4)
    y = np.linalg.solve(chol, x.T).T
    f = np.einsum("nij,nj->ni", np.linalg.pinv(a, rcond=RCOND), y)  # the single contact's cut
    return f[:, :2], f[:, 2:]


# ============================================================================= offline
def detect_contacts(
    t: Any,
    q: Any,
    tau: Any,
    thresholds: Thresholds,
    params: ArmParams,
    *,
    detector: ContactDetector | None = None,
    model_covariance: Any = None,
    **options: Any,
) -> tuple[list[ContactEvent], DetectorTrace, ContactDetector]:
    """Run :class:`ContactDetector` over a record (the online steps, compiled in one loop).

    Parameters
    ----------
    t : (N,) [s]
        Sample times, strictly increasing (one gap-free stretch: the observer starts at ``t[0]``).
    q : (N, n) [rad]
        Configuration.
    tau : (N, n) [N m]
        Observer residual.
    thresholds
        ``"chi2"`` thresholds (ignored when ``detector`` is given).
    params
        The arm.
    detector
        Continue with this detector (its statistics and thresholds; the next stretch of a recording).
    model_covariance : (N, n, n) [N^2 m^2], optional
        Each sample's residual covariance from the parameters' uncertainty
        (:mod:`sensing.contact.uncertainty`), added to the free-motion one in the statistic.
    **options
        :class:`ContactDetector` settings.

    Returns
    -------
    events : list of ContactEvent
        The events of this record, in time order.
    trace : DetectorTrace
    detector : ContactDetector
        The detector after the record (its thresholds include the free motion seen).
    """
    t = np.ascontiguousarray(np.ravel(as_array("t", t)), dtype=np.float64)
    n = params.n_segments
    q = np.ascontiguousarray(as_array("q", q), dtype=np.float64)
    r = np.ascontiguousarray(as_array("tau", tau), dtype=np.float64)
    if q.ndim != 2 or q.shape != r.shape or q.shape[0] != t.size or q.shape[1] != n:
        raise ShapeError(f"detect_contacts: t (N,), q and tau (N, {n}) must agree, got {t.shape}, {q.shape}, {r.shape}")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
        raise DataError("detect_contacts: t must be finite and strictly increasing [s]")
    det = detector if detector is not None else ContactDetector(params, thresholds, **options)
    if detector is not None and options:
        raise ParameterError("detect_contacts: give settings to the detector, not with detector=")
    first = len(det.events)
    if model_covariance is None:
        det._icfg[_C_MCOV] = 0
        mcov = det._no_mcov
    else:
        mcov = np.ascontiguousarray(model_covariance, dtype=np.float64)
        if mcov.shape != (t.size, n, n):
            raise ShapeError(f"detect_contacts: model_covariance must be (N={t.size}, {n}, {n}), got {mcov.shape}")
        det._icfg[_C_MCOV] = 1
    rows = np.full((t.size, 8), np.nan)
    if t.size:
        det.reset(float(t[0]))
    k = 0
    while k < t.size:
        k, st = _run(k, t, q, r, det._icfg, det._fcfg, det._ist, det._fst, det._mu, det._chol, det._phi,
                     det.candidates, det._ranks, det._lengths, det._shift, det._ring, det._ring_k, det._s1, det._s2,
                     det._lp, det._la, det._lb, det._lc, det._cost, det._buf_t, det._buf_q, det._buf_x,
                     det._buf_e, det._buf_d, det._wk, rows, mcov, det._chol_t)
        if st:
            det._attend(st, float(t[k - 1]))
    det.finish()
    trace = DetectorTrace(statistic=rows[:, 0], threshold=rows[:, 5], release=rows[:, 7],
                          in_event=rows[:, 1] == 1.0, candidate=np.where(np.isfinite(rows[:, 2]), rows[:, 2], -1).astype(np.int64),
                          force=rows[:, 3:5], cusum=rows[:, 6])
    return det.events[first:], trace, det

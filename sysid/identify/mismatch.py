"""Intervals that hold when residuals are coloured, and the diagnosis of model mismatch.

The classic output-error covariance ``sigma^2 (J^T J)^+`` (:func:`~sysid.identify.identifiability.output_error_analysis`)
assumes white residuals: measurement noise only, and a model that explains everything else.  When
the model lacks a term (a nonlinearity, a wrong mass, an unmodelled delay) the residual holds a
smooth model error, correlated over many samples; the classic intervals are then too narrow by
about the square root of that correlation time in samples, and nothing in them says so.

Sandwich (HAC) covariance
-------------------------
For a least-squares estimate with residuals ``r`` and Jacobian ``J`` the linearised estimation error
is ``(J^T J)^+ J^T e``, whose covariance is ``B M B`` with the *bread* ``B = (J^T J)^+`` and the
*meat* ``M = Cov(J^T e)``.  With the scores per time sample ``g_t = J_t^T r_t`` (``J_t``, ``r_t``:
the rows of every output at sample ``t``, so that correlation between outputs at one instant is
kept), records independent and samples within a record not,

    ``M = sum_records [G_0 + sum_{l >= 1} k(l / S) (G_l + G_l^T)]``,  ``G_l = sum_t g_t g_{t-l}^T``,

with the Bartlett kernel ``k(x) = 1 - |x|`` (``|x| < 1``; Newey & West 1987: positive
semi-definite for any data) and the bandwidth ``S`` [samples] from Andrews' (1991, eq. 6.4)
AR(1) plug-in rule for that kernel, ``S = 1.1447 (alpha T)^(1/3)``: ``T`` is the number of time
samples and ``alpha`` the mean over score components of ``4 rho^2 / ((1 - rho)^2 (1 + rho)^2)``,
``rho`` each component's lag-1 autocorrelation pooled over records (clipped to +-0.97).  The
components are weighted equally after normalising their long-run variances, so the rule does not
depend on the parameters' units.  ``S`` is at least 1 (lag 0 only) and at most the shortest
record.  A factor ``N / (N - p)`` matches the classic estimate's degrees of freedom.  With white
residuals ``rho ~ 0``, ``S`` stays near 1 and the sandwich is close to the classic covariance;
with coloured residuals it widens with their correlation time.  On a linear regression with AR(1)
noise (``rho = 0.5``) the classic 95 % intervals cover 74-83 % of the time and these 94-95 %
(``tests/sysid/identify/test_mismatch.py``).

Mismatch diagnosis
------------------
:func:`mismatch_diagnosis` sets ``model_mismatch`` and gives its reasons when any of these fails:

* **whiteness**: Ljung--Box on each output's residuals (:func:`sysid.identify.validation.whiteness`,
  :data:`WHITENESS_MAX_LAG` lags, records pooled); mismatch when a p-value is below
  :data:`WHITENESS_P_MIN`.  Mocap noise on ``q`` measured at each frame is white; a model error is
  not.
* **noise level**: the residual variance against the measurement noise variance each experiment
  carries in ``source["measurement_var"]`` (``(n,)`` [rad^2] or one value, as
  :mod:`sensing.mocap.estimate` records it); mismatch above :data:`NOISE_RATIO_MAX`.  Skipped when an
  experiment lacks it.
* **records that disagree**: one Gauss--Newton step from the joint estimate on each record alone
  moves the parameters by ``d_k``; under a right model with white noise,
  ``sum_k d_k^T (J_k^T J_k) d_k - d^T (J^T J) d`` over ``sigma^2`` (``d``: the joint step, zero at the
  optimum) is chi-squared with ``sum_k rank(J_k) - rank(J)`` degrees of freedom (the Chow test of
  the linearised problem: each record's parameters against their own intervals).  Mismatch when
  its p-value is below :data:`CONSISTENCY_P_MIN`.  No extra simulation: it uses the Jacobian of
  the intervals.
* **held-out error** (added by the caller, :func:`held_out_check`): the RMSE on data the fit never
  saw against the in-sample RMSE, per output; mismatch above :data:`HELD_OUT_RATIO_MAX`.

When ``model_mismatch`` is true, :func:`mark_untrusted` sets ``interval_check.reliable = false``
with the reason and appends ``"not to be trusted: model mismatch"`` to every interval's ``method``:
no covariance computed from the fit's own residuals can say how far a model that lacks a term is
from the truth.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import stats

from sysid.errors import ParameterError, ShapeError
from sysid.identify import identifiability as ident
from sysid.identify.experiment import Experiment
from sysid.identify.results import FitResult, Interval

__all__ = [
    "CONSISTENCY_P_MIN",
    "HELD_OUT_RATIO_MAX",
    "NOISE_RATIO_MAX",
    "UNTRUSTED",
    "WHITENESS_MAX_LAG",
    "WHITENESS_P_MIN",
    "andrews_bandwidth",
    "held_out_check",
    "mark_untrusted",
    "mismatch_diagnosis",
    "noise_variances",
    "output_error_analyses",
    "record_consistency",
    "sandwich_covariance",
    "score_series",
    "with_held_out",
]

#: Lags of the Ljung--Box whiteness test of the residuals (0.2 s at 100 Hz).
WHITENESS_MAX_LAG = 20
#: A Ljung--Box p-value below this in any output is mismatch.  White residuals fall below it with
#: probability 1e-3 per output (0.5 % for five segments): a rare false alarm.
WHITENESS_P_MIN = 1e-3
#: Residual variance above this many times the measurement noise variance is mismatch: a model
#: error with an RMS of 0.7 noise standard deviations.  The noise estimate from third
#: differences of one 4-s record at 100 Hz scatters by about 10 % (a 5-sd margin).
NOISE_RATIO_MAX = 1.5
#: A record-consistency (Chow) p-value below this is mismatch.
CONSISTENCY_P_MIN = 1e-3
#: Held-out RMSE above this many times the in-sample RMSE (in any output) is mismatch.  With a
#: right model both are the noise level; the RMSE of a held-out 4-s step at 100 Hz scatters by
#: about 3.5 % (1 / sqrt(2 N)), so 1.3 is a margin of more than 8 sd.
HELD_OUT_RATIO_MAX = 1.3
#: Appended to the ``method`` of every interval when the model does not fit the data.
UNTRUSTED = "not to be trusted: model mismatch"

_RHO_CLIP = 0.97  # Andrews' rule explodes as rho -> 1; the shortest record caps the bandwidth anyway
_ANDREWS_BARTLETT = 1.1447  # the constant of Andrews (1991) for the Bartlett kernel


# --------------------------------------------------------------------------- sandwich
def _check_blocks(jac: np.ndarray, resid: np.ndarray, blocks: Sequence[int], width: int) -> list[int]:
    if jac.ndim != 2 or resid.ndim != 1 or jac.shape[0] != resid.size:
        raise ShapeError(f"jac (N, p) and resid (N,) must agree; got {jac.shape} and {resid.shape}")
    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 1:
        raise ParameterError(f"width: expected the number of outputs per time sample (an integer >= 1), got {width!r}")
    b = [int(v) for v in blocks]
    if any(v < width or v % width for v in b) or sum(b) != resid.size:
        raise ShapeError(f"blocks: expected residuals per record, each a multiple of width={width}, summing to "
                         f"N={resid.size}; got {b}")
    return b


def score_series(jac: np.ndarray, resid: np.ndarray, blocks: Sequence[int], width: int = 1) -> list[np.ndarray]:
    """Scores ``g_t = J_t^T r_t`` per time sample, one ``(T_k, p)`` array per record.

    Parameters
    ----------
    jac : (N, p)
        Jacobian of the residuals, rows ordered record by record, time-major within a record
        (``width`` outputs per time sample, as ``q.ravel()`` of a ``(T_k, width)`` array).
    resid : (N,)
        Residuals in the same order.
    blocks
        Residuals per record (``T_k * width`` each, summing to ``N``).
    width
        Outputs per time sample (the segments).
    """
    jac = np.asarray(jac, dtype=np.float64)
    resid = np.asarray(resid, dtype=np.float64)
    b = _check_blocks(jac, resid, blocks, width)
    out, start = [], 0
    for size in b:
        j = jac[start:start + size].reshape(size // width, width, -1)
        r = resid[start:start + size].reshape(size // width, width)
        out.append(np.einsum("tkp,tk->tp", j, r))
        start += size
    return out


def andrews_bandwidth(scores: Sequence[np.ndarray]) -> float:
    """Bartlett-kernel bandwidth ``S`` [samples] by Andrews' AR(1) plug-in rule (see the module notes).

    Parameters
    ----------
    scores
        One ``(T_k, p)`` array per record (:func:`score_series`).

    Returns
    -------
    float
        ``S >= 1``, at most the shortest record's length.
    """
    g = [np.asarray(s, dtype=np.float64) for s in scores]
    num = sum(np.sum(s[1:] * s[:-1], axis=0) for s in g)
    den = sum(np.sum(s[:-1] ** 2, axis=0) for s in g)
    ok = den > 0
    if not np.any(ok):
        return 1.0
    rho = np.clip(num[ok] / den[ok], -_RHO_CLIP, _RHO_CLIP)
    alpha = float(np.mean(4.0 * rho**2 / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2)))
    t_total = sum(s.shape[0] for s in g)
    s_bw = _ANDREWS_BARTLETT * (alpha * t_total) ** (1.0 / 3.0)
    return float(min(max(s_bw, 1.0), min(s.shape[0] for s in g)))


def sandwich_covariance(
    jac: np.ndarray,
    resid: np.ndarray,
    blocks: Sequence[int] | None = None,
    *,
    width: int = 1,
    bandwidth: float | None = None,
    rank_tol: float = 1e-12,
) -> dict[str, Any]:
    """HAC (Newey--West) covariance of a least-squares estimate (see the module notes).

    Parameters
    ----------
    jac : (N, p)
        Jacobian of the residuals with respect to the parameters.
    resid : (N,)
        Residuals at the estimate.
    blocks
        Residuals per independent record (default: one record of all ``N``).
    width
        Outputs per time sample.
    bandwidth
        Bartlett bandwidth ``S`` [samples]: lag ``l`` gets the weight ``1 - l / S`` for ``l < S``
        (``S = L + 1`` is Newey--West's ``L`` lags); default: Andrews' rule.
    rank_tol
        Relative singular value of ``J`` below which a direction is dropped (as the classic
        covariance does).

    Returns
    -------
    dict
        ``cov`` ``(p, p)``, ``bandwidth`` (``S``), ``max_lag`` (the largest lag with a positive
        weight), ``gauss_newton`` (``J^T J``, ``(p, p)``).
    """
    jac = np.asarray(jac, dtype=np.float64)
    resid = np.asarray(resid, dtype=np.float64)
    b = [resid.size] if blocks is None else list(blocks)
    g = score_series(jac, resid, b, width)
    s_bw = andrews_bandwidth(g) if bandwidth is None else float(bandwidth)
    if not math.isfinite(s_bw) or s_bw < 1.0:
        raise ParameterError(f"bandwidth: expected S >= 1 [samples] (1: no lags), got {bandwidth!r}")
    max_lag = max(int(math.ceil(s_bw)) - 1, 0)
    p = jac.shape[1]
    meat = np.zeros((p, p))
    for s in g:
        meat += s.T @ s
        for lag in range(1, min(max_lag, s.shape[0] - 1) + 1):
            gl = s[lag:].T @ s[:-lag]
            meat += (1.0 - lag / s_bw) * (gl + gl.T)
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    keep = sv > sv[0] * rank_tol if sv.size and sv[0] > 0 else np.zeros(sv.size, bool)
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0) ** 2, 0.0)
    bread = (vt.T * inv) @ vt
    n_res = resid.size
    cov = bread @ meat @ bread * (n_res / max(n_res - int(keep.sum()), 1))
    return {"cov": 0.5 * (cov + cov.T), "bandwidth": s_bw, "max_lag": max_lag, "gauss_newton": jac.T @ jac}


def output_error_analyses(
    x: np.ndarray,
    jac: np.ndarray,
    resid: np.ndarray,
    names: Sequence[str],
    *,
    log_mask: Sequence[bool],
    blocks: Sequence[int],
    width: int,
    level: float = 0.95,
    scale_fixed: bool = False,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The classic and the sandwich analysis of an output-error estimate.

    Parameters are those of :func:`~sysid.identify.identifiability.output_error_analysis`, plus
    ``blocks`` (residuals per experiment) and ``width`` (outputs per sample).

    Returns
    -------
    (classic, sandwich)
        Both as :func:`~sysid.identify.identifiability.output_error_analysis` returns them; the
        sandwich one also carries ``gauss_newton`` (``J^T J``, for
        :func:`~sysid.identify.identifiability.interval_check`) and ``diagnostics["hac"]``
        (``bandwidth``, ``max_lag``, and how much wider its standard deviations are than the
        classic ones: ``std_ratio``, ``std_ratio_max``).
    """
    kw = {"log_mask": log_mask, "level": level, "scale_fixed": scale_fixed}
    classic = ident.output_error_analysis(x, jac, resid, names, **kw)
    hac = sandwich_covariance(jac, resid, blocks, width=width)
    robust = ident.output_error_analysis(x, jac, resid, names, covariance=hac["cov"], **kw)
    c0, c1 = np.diag(classic["cov"]), np.diag(robust["cov"])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(c0 > 0, np.sqrt(np.maximum(c1, 0.0) / np.where(c0 > 0, c0, 1.0)), np.nan)
    robust["gauss_newton"] = hac["gauss_newton"]
    robust["diagnostics"]["interval_method"] = (
        "output-error least squares, HAC sandwich covariance (Newey-West, Bartlett kernel, Andrews bandwidth "
        f"{hac['bandwidth']:.3g} samples)")
    robust["diagnostics"]["hac"] = {
        "bandwidth_samples": hac["bandwidth"], "max_lag": hac["max_lag"],
        "std_ratio": {nm: float(v) for nm, v in zip(names, ratio)},
        "std_ratio_max": float(np.nanmax(ratio)) if np.any(np.isfinite(ratio)) else math.nan,
    }
    return classic, robust


# --------------------------------------------------------------------------- diagnosis
def noise_variances(experiments: Sequence[Experiment]) -> list[np.ndarray] | None:
    """Each experiment's measurement noise variance ``(n,)`` [rad^2] from ``source["measurement_var"]``.

    Returns None when an experiment does not carry one (or carries a non-positive value).
    """
    out = []
    for e in experiments:
        v = e.source.get("measurement_var")
        if v is None:
            return None
        arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (e.n_segments,)).copy()
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            return None
        out.append(arr)
    return out


def record_consistency(jac: np.ndarray, resid: np.ndarray, blocks: Sequence[int], sigma2: float,
                       *, rank_tol: float = 1e-10) -> dict[str, Any] | None:
    """Do the records agree on the parameters?  The linearised Chow test (see the module notes).

    Parameters
    ----------
    jac : (N, p), resid : (N,)
        Jacobian and residuals at the joint estimate, record by record.
    blocks
        Residuals per record.
    sigma2
        Residual variance under the null (the classic ``sigma^2``).
    rank_tol
        Relative singular value below which a direction of one record's Jacobian is not counted.

    Returns
    -------
    dict or None
        ``statistic``, ``dof``, ``p_value`` and ``per_record`` (``statistic`` = that record's
        ``d_k^T J_k^T J_k d_k / sigma^2``, ``rank``); None with fewer than two records or no
        degree of freedom.
    """
    jac = np.asarray(jac, dtype=np.float64)
    resid = np.asarray(resid, dtype=np.float64)
    b = _check_blocks(jac, resid, blocks, 1)
    if len(b) < 2 or not sigma2 > 0:
        return None

    def projected(j: np.ndarray, r: np.ndarray) -> tuple[float, int]:
        u, s, _ = np.linalg.svd(j, full_matrices=False)
        keep = s > s[0] * rank_tol if s.size and s[0] > 0 else np.zeros(s.size, bool)
        return float(np.sum((u[:, keep].T @ r) ** 2)), int(keep.sum())

    per, start = [], 0
    for size in b:
        stat, rank = projected(jac[start:start + size], resid[start:start + size])
        per.append({"statistic": stat / sigma2, "rank": rank})
        start += size
    joint, rank_all = projected(jac, resid)
    dof = sum(d["rank"] for d in per) - rank_all
    if dof < 1:
        return None
    t_stat = max(sum(d["statistic"] for d in per) - joint / sigma2, 0.0)
    return {"statistic": t_stat, "dof": int(dof), "p_value": float(stats.chi2.sf(t_stat, dof)),
            "p_min_allowed": CONSISTENCY_P_MIN, "per_record": per}


def mismatch_diagnosis(
    jac: np.ndarray,
    resid: np.ndarray,
    blocks: Sequence[int],
    width: int,
    *,
    sigma2: float,
    noise_var: Sequence[np.ndarray] | None = None,
    names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Residual whiteness, noise level and record agreement of a fit (see the module notes).

    Parameters
    ----------
    jac : (N, p), resid : (N,)
        Jacobian and residuals of the output-error fit, record by record, time-major.
    blocks
        Residuals per record (``T_k * width``).
    width
        Outputs per time sample (segments).
    sigma2
        Classic residual variance.
    noise_var
        Per record, the measurement noise variance of each output ``(width,)``
        (:func:`noise_variances`); None: that check is skipped.
    names
        Record names (for the per-record figures).

    Returns
    -------
    dict
        ``model_mismatch`` (bool), ``model_mismatch_reasons`` (one line each) and ``mismatch``
        (the figures: ``whiteness``, ``noise_variance_ratio``, ``record_consistency``, thresholds).
    """
    from sysid.identify.validation import whiteness

    jac = np.asarray(jac, dtype=np.float64)
    resid = np.asarray(resid, dtype=np.float64)
    b = _check_blocks(jac, resid, blocks, width)
    per_rec = []
    start = 0
    for size in b:
        per_rec.append(resid[start:start + size].reshape(size // width, width))
        start += size
    reasons: list[str] = []
    fig: dict[str, Any] = {}
    usable = [r for r in per_rec if r.shape[0] >= 4]
    if usable:
        w = whiteness(usable, max_lag=WHITENESS_MAX_LAG)
        p_vals = np.asarray(w["p_value"], dtype=np.float64)
        fig["whiteness"] = {"ljung_box_q": w["ljung_box_q"], "dof": w["dof"], "p_value": w["p_value"],
                            "max_lag": w["max_lag"], "p_min_allowed": WHITENESS_P_MIN}
        bad = [i + 1 for i, p in enumerate(p_vals) if p < WHITENESS_P_MIN]
        if bad:
            reasons.append(f"the residuals of output(s) {bad} are not white (Ljung-Box p = "
                           f"{float(np.min(p_vals)):.2g} < {WHITENESS_P_MIN:g} over {w['max_lag']} lags): the model "
                           "leaves correlated structure that noise alone does not")
    if noise_var is not None:
        nv = [np.asarray(v, dtype=np.float64) for v in noise_var]
        if len(nv) != len(per_rec) or any(v.shape != (width,) for v in nv):
            raise ShapeError(f"noise_var: expected one ({width},) variance per record ({len(per_rec)}), got "
                             f"{[v.shape for v in nv]}")
        ss = sum(np.sum(r**2, axis=0) for r in per_rec)
        expect = sum(r.shape[0] * v for r, v in zip(per_rec, nv))
        ratio = ss / expect
        fig["noise_variance_ratio"] = ratio.tolist()
        fig["noise_variance_ratio_max_allowed"] = NOISE_RATIO_MAX
        bad = [i + 1 for i, v in enumerate(ratio) if v > NOISE_RATIO_MAX]
        if bad:
            reasons.append(f"the residual variance of output(s) {bad} is {float(np.max(ratio)):.3g} times the "
                           f"measurement noise variance (allowed {NOISE_RATIO_MAX:g}): the model misses motion "
                           "larger than the noise")
    cons = record_consistency(jac, resid, b, sigma2)
    if cons is not None:
        if names is not None and len(names) == len(b):
            for d, nm in zip(cons["per_record"], names):
                d["record"] = str(nm)
        fig["record_consistency"] = cons
        if cons["p_value"] < CONSISTENCY_P_MIN:
            worst = max(cons["per_record"], key=lambda d: d["statistic"] / max(d["rank"], 1))
            who = f" (most: {worst['record']})" if "record" in worst else ""
            reasons.append(f"the records disagree on the parameters beyond their intervals (chi-squared "
                           f"{cons['statistic']:.4g} on {cons['dof']} degrees of freedom, p = {cons['p_value']:.2g} < "
                           f"{CONSISTENCY_P_MIN:g}){who}")
    return {"model_mismatch": bool(reasons), "model_mismatch_reasons": reasons, "mismatch": fig}


def held_out_check(in_sample_rmse: Any, held_out_rmse: Any) -> dict[str, Any]:
    """Held-out against in-sample RMSE per output (both [rad]); ``ratio`` and whether it passes.

    Returns
    -------
    dict
        ``in_sample_rmse_rad``, ``held_out_rmse_rad``, ``ratio`` (per output), ``ratio_max_allowed``,
        ``passes`` (every ratio at most :data:`HELD_OUT_RATIO_MAX`).
    """
    a = np.atleast_1d(np.asarray(in_sample_rmse, dtype=np.float64))
    h = np.atleast_1d(np.asarray(held_out_rmse, dtype=np.float64))
    if a.shape != h.shape:
        raise ShapeError(f"in_sample_rmse and held_out_rmse: one value per output each; got {a.shape} and {h.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(a > 0, h / np.where(a > 0, a, 1.0), np.inf)
    return {"in_sample_rmse_rad": a.tolist(), "held_out_rmse_rad": h.tolist(), "ratio": ratio.tolist(),
            "ratio_max_allowed": HELD_OUT_RATIO_MAX, "passes": bool(np.all(ratio <= HELD_OUT_RATIO_MAX))}


def with_held_out(result: FitResult, check: Mapping[str, Any]) -> FitResult:
    """``result`` with the held-out comparison (:func:`held_out_check`) added to its diagnosis.

    A failed comparison sets ``model_mismatch`` (with its reason) and marks the intervals
    (:func:`mark_untrusted`).
    """
    diag = dict(result.diagnostics)
    fig = dict(diag.get("mismatch", {}))
    fig["held_out"] = dict(check)
    reasons = list(diag.get("model_mismatch_reasons", []))
    if not check["passes"]:
        worst = int(np.argmax(check["ratio"]))
        reasons.append(f"the held-out RMSE of output {worst + 1} is {check['ratio'][worst]:.3g} times the in-sample "
                       f"RMSE (allowed {HELD_OUT_RATIO_MAX:g}): the model does not carry over to data it was not "
                       "fitted on")
    diag.update(mismatch=fig, model_mismatch_reasons=reasons, model_mismatch=bool(reasons))
    return mark_untrusted(replace(result, diagnostics=diag))


def _untrusted(iv: Mapping[str, Interval]) -> dict[str, Interval]:
    return {k: v if UNTRUSTED in v.method else replace(v, method=f"{v.method}; {UNTRUSTED}") for k, v in iv.items()}


def mark_untrusted(result: FitResult) -> FitResult:
    """When ``result.diagnostics["model_mismatch"]`` is true: intervals marked, ``interval_check`` unreliable.

    ``interval_check.reliable`` becomes false with ``reason`` (the mismatch reasons) and
    ``linearisation_reliable`` (what the check of the interval ends alone said); every interval's
    ``method`` gets :data:`UNTRUSTED`.  A result without mismatch is returned unchanged.
    """
    diag = dict(result.diagnostics)
    if not diag.get("model_mismatch"):
        return result
    chk = dict(diag.get("interval_check", {}))
    chk.setdefault("linearisation_reliable", bool(chk.get("reliable", True)))
    chk["reliable"] = False
    chk["reason"] = "model mismatch: " + "; ".join(diag.get("model_mismatch_reasons", []))
    diag["interval_check"] = chk
    return replace(result, diagnostics=diag, intervals=_untrusted(result.intervals),
                   ratio_intervals=_untrusted(result.ratio_intervals),
                   classic_intervals=_untrusted(result.classic_intervals))

"""What the data determine: excitation checks, regressor conditioning, covariances and intervals.

Parameters that must be positive (stiffness, damping, gains, masses) are handled on a log scale:
their intervals are ``exp(log(est) +- z std)`` and ratios such as ``k/d`` or ``alpha_j/k`` are
differences of logs, whose variances follow exactly from the covariance (no further linearisation).

**The common scale.**  Multiplying stiffness, damping and every gain by the same factor ``c``
leaves the statics and the first-order part of the response unchanged; only the inertia (and
gravity, or a known external load) sees it.  On 001's arm (d/k ~ 0.19 s, small masses) a factor
1.25 changes the step responses by a few milliradians, about the mocap noise.  So ratios are sharp
while the scale is weak.  :func:`output_error_analysis` quantifies this along the direction
``v`` (+1 on every log-stiffness, log-damping, log-gain and log-mass): the *relative singular value*
``||J v|| / (||v|| sigma_max(J))`` (1 = as well determined as the best direction, 0 = invisible),
the standard deviation of the common log-scale (mean of those logs) and its 95 % half-width, the
linearised largest change of ``q`` that a factor 1.25 would cause, and the flag
``scale_weakly_identified``: the scale's interval is wider than +-1 % and at least 5 times wider
than the median ratio interval.  A :class:`ScaleReference` or
a static experiment with a known load removes the weakness.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats

from sysid.errors import NotIdentifiableError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.identify.results import Interval
from sysid.model.params import ArmParams

__all__ = [
    "bootstrap_intervals",
    "check_excitation",
    "family_intervals",
    "interval_check",
    "linear_analysis",
    "output_error_analysis",
    "ratio_intervals",
    "regressor_diagnostics",
    "SCALE_WEAK_FACTOR",
    "SCALE_WEAK_MIN_HALF_WIDTH",
]

#: The common scale counts as weakly identified when its 95 % interval is at least this many times
#: wider than the median ratio interval ...
SCALE_WEAK_FACTOR = 5.0
#: ... and wider than +-1 % (a scale known to 1 % is not weak, however sharp the ratios are).
SCALE_WEAK_MIN_HALF_WIDTH = 0.01


def z_value(level: float) -> float:
    """Two-sided standard-normal quantile for a confidence ``level`` (1.96 at 0.95)."""
    return float(stats.norm.ppf(0.5 + level / 2.0))


def _family(name: str) -> str:
    return name.split("[")[0]


def _is_scale(name: str) -> bool:
    return _family(name) in ("stiffness", "damping", "gain", "mass")


# --------------------------------------------------------------------------- excitation
def check_excitation(
    experiments: Sequence[Experiment],
    params: ArmParams,
    *,
    identify_masses: bool = False,
    scale_reference: Any = None,
) -> None:
    """Refuse data that cannot identify the requested parameters.

    Raises
    ------
    NotIdentifiableError
        * every command constant in every experiment and no external load (nothing moves the arm
          in a known way);
        * one actuator's command never changes (its gain and time constant are invisible);
        * masses identified without a known load or a scale reference (the equations are then
          homogeneous, gravity included: everything is defined up to a common factor).
    """
    m = params.n_actuators
    has_load = any(e.f_ext is not None and np.any(e.f_ext != 0) for e in experiments)
    changes = np.zeros(m, bool)
    nonzero = np.zeros(m, bool)
    for e in experiments:
        changes |= np.ptp(e.u, axis=0) > 0
        nonzero |= np.any(e.u != 0, axis=0)
    if not np.any(changes) and not has_load:
        raise NotIdentifiableError(
            "no excitation: every command is constant in every experiment and no external load is "
            "recorded, so stiffness, damping, gains and actuator time constants cannot be identified; "
            "record step responses on all actuators (001 used steps of 300, 600 and 900 units)"
        )
    missing = [j for j in range(m) if not changes[j]]
    if missing:
        names = ", ".join((f"gain[{j}], " if not nonzero[j] else "") + f"gamma[{j}]" for j in missing)
        raise NotIdentifiableError(
            f"actuator(s) {missing}: the command never changes in any experiment, so {names} cannot be "
            "identified; add an experiment with a step on each of these actuators"
        )
    if identify_masses and not has_load and scale_reference is None:
        raise NotIdentifiableError(
            "identify_masses without a known load or scale reference: every term of the equations of "
            "motion (gravity included) then scales with the unknowns, so masses, stiffness, damping and "
            "gains are only defined up to a common factor; pass scale_reference=ScaleReference(...) or add "
            "a static experiment with a known external load (Experiment.f_ext)"
        )


# --------------------------------------------------------------------------- regressor
def regressor_diagnostics(
    phi: np.ndarray,
    names: Sequence[str],
    *,
    theta: np.ndarray | None = None,
    scale_mask: Sequence[bool] | None = None,
    rank_tol: float = 1e-9,
) -> dict[str, Any]:
    """Singular values and conditioning of a least-squares regressor.

    Parameters
    ----------
    phi : (R, p)
        Regressor.
    names : (p,)
        Parameter names.
    theta : (p,), optional
        Estimate; when given, the regressor is also analysed in relative units ``phi diag(theta)``
        (sensitivity to relative changes).
    scale_mask : (p,) bool, optional
        Parameters that share the common scale (see the module notes).
    rank_tol
        Relative singular value below which a direction counts as unidentifiable.

    Returns
    -------
    dict
        ``singular_values`` (of the column-normalised regressor, descending), ``condition_number``,
        ``rank``, ``rank_message`` (names the parameters of the null direction when deficient),
        and with ``theta``: ``relative_singular_values`` and ``scale_relative_singular_value``.
    """
    phi = np.asarray(phi, dtype=np.float64)
    norms = np.linalg.norm(phi, axis=0)
    zero = norms == 0
    pn = phi / np.where(zero, 1.0, norms)
    _, s, vt = np.linalg.svd(pn, full_matrices=False)
    smax = s[0] if s.size and s[0] > 0 else 1.0
    rel = s / smax
    rank = int(np.sum(rel > rank_tol))
    out: dict[str, Any] = {
        "singular_values": s.tolist(),
        "condition_number": float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf"),
        "rank": rank,
        "n_parameters": int(phi.shape[1]),
        "rank_message": "",
    }
    if rank < phi.shape[1]:
        null = vt[rank:]  # every unidentifiable direction
        weight = np.max(np.abs(null), axis=0)
        order = np.argsort(-weight)
        involved = [names[i] for i in order if weight[i] > 0.1 * np.max(weight)]
        out["rank_message"] = (
            f"the regressor is rank deficient ({rank} of {phi.shape[1]}): the data cannot separate "
            f"{', '.join(involved)}; add experiments that excite them differently (separate steps per "
            "actuator, several amplitudes), share parameters (share_stiffness/share_damping), or fix the "
            "scale with ScaleReference / a known-load static experiment"
        )
    if theta is not None:
        th = np.asarray(theta, dtype=np.float64)
        pr = phi * np.where(th != 0, th, 1.0)
        _, sr, _ = np.linalg.svd(pr, full_matrices=False)
        out["relative_singular_values"] = (sr / (sr[0] if sr[0] > 0 else 1.0)).tolist()
        if scale_mask is not None and np.any(scale_mask):
            v = np.asarray(scale_mask, dtype=np.float64)
            v /= np.linalg.norm(v)
            out["scale_relative_singular_value"] = float(np.linalg.norm(pr @ v) / (sr[0] if sr[0] > 0 else 1.0))
    return out


# --------------------------------------------------------------------------- covariances
def _covariance(jac: np.ndarray, resid: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, int]:
    """``sigma^2 (J^T J)^+`` with ``sigma^2 = ||r||^2 / (N - p)``; returns (cov, sigma2, s, rank)."""
    n_res, p = jac.shape
    dof = max(n_res - p, 1)
    sigma2 = float(resid @ resid) / dof
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros(s.size, bool)
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    cov = (vt.T * inv) @ vt * sigma2
    return cov, sigma2, s, int(np.sum(keep))


def _scale_block(x: np.ndarray, jac: np.ndarray, cov: np.ndarray, names: Sequence[str], log_mask: Sequence[bool],
                 level: float, scale_fixed: bool) -> dict[str, Any]:
    """Identifiability of the common scale of the log-parameters (see the module notes)."""
    mask = np.array([_is_scale(nm) and lm for nm, lm in zip(names, log_mask)], dtype=bool)
    if scale_fixed:
        return {"scale_fixed_by_reference": True, "scale_weakly_identified": False}
    if not np.any(mask):
        return {"scale_fixed_by_reference": False, "scale_weakly_identified": False}
    v = mask.astype(np.float64)
    s_max = np.linalg.svd(jac, compute_uv=False)[0] if jac.size else 0.0
    jv = jac @ (v / np.linalg.norm(v))
    rel_sv = float(np.linalg.norm(jv) / s_max) if s_max > 0 else 0.0
    w = v / v.sum()
    sd = float(math.sqrt(max(w @ cov @ w, 0.0)))
    z = z_value(level)
    half = float(math.expm1(min(z * sd, 700.0)))
    # ratio sharpness: log-ratio of every scale parameter against the first one
    idx = np.flatnonzero(mask)
    ratio_hw = []
    for i in idx[1:]:
        d = np.zeros(x.size)
        d[i], d[idx[0]] = 1.0, -1.0
        ratio_hw.append(math.expm1(min(z * math.sqrt(max(float(d @ cov @ d), 0.0)), 700.0)))
    med = float(np.median(ratio_hw)) if ratio_hw else 0.0
    change = jac @ v * math.log(1.25)  # linearised change of the outputs for a common factor 1.25
    weak = half > SCALE_WEAK_MIN_HALF_WIDTH and half > SCALE_WEAK_FACTOR * med
    return {
        "scale_fixed_by_reference": False,
        "scale_relative_singular_value": rel_sv,
        "scale_std_log": sd,
        "scale_ci_relative_half_width": half,
        "ratio_ci_relative_half_width_median": med,
        "ratio_ci_relative_half_width_max": float(max(ratio_hw)) if ratio_hw else 0.0,
        "scale_change_1p25_max": float(np.max(np.abs(change))) if change.size else 0.0,
        "scale_change_1p25_rms": float(np.sqrt(np.mean(change**2))) if change.size else 0.0,
        "scale_weakly_identified": bool(weak),
    }


def output_error_analysis(
    x: np.ndarray,
    jac: np.ndarray,
    resid: np.ndarray,
    names: Sequence[str],
    *,
    log_mask: Sequence[bool],
    level: float = 0.95,
    scale_fixed: bool = False,
    covariance: np.ndarray | None = None,
) -> dict[str, Any]:
    """Covariance of an output-error (nonlinear least-squares) estimate.

    ``cov = sigma^2 (J^T J)^+`` with ``sigma^2`` the residual variance (dof-corrected), valid when
    the output residuals are white measurement noise (check with :func:`sysid.identify.validation.whiteness`),
    unless ``covariance`` gives another estimate (the sandwich of :mod:`sysid.identify.mismatch`).

    Parameters
    ----------
    x : (p,)
        Estimate in fit coordinates (log for positive families).
    jac : (N, p)
        Jacobian of the residuals at ``x``.
    resid : (N,)
        Residuals at ``x``.
    names : (p,)
        Parameter names.
    log_mask : (p,) bool
        Which coordinates are logs.
    level
        Confidence level.
    scale_fixed
        A scale reference fixed one parameter (the common scale is then not a free direction).
    covariance : (p, p), optional
        Use this covariance of ``x`` instead of ``sigma^2 (J^T J)^+`` (the intervals, ratios and
        the scale block follow it; ``sigma2`` stays the residual variance).

    Returns
    -------
    dict
        ``x``, ``cov``, ``names``, ``log_mask``, ``sigma2`` and ``diagnostics`` (relative singular
        values, condition number, rank and the scale block, see the module notes).
    """
    x = np.asarray(x, dtype=np.float64)
    jac = np.asarray(jac, dtype=np.float64)
    resid = np.asarray(resid, dtype=np.float64)
    cov, sigma2, s, rank = _covariance(jac, resid)
    if covariance is not None:
        cov = np.asarray(covariance, dtype=np.float64)
        if cov.shape != (x.size, x.size):
            raise ShapeError(f"covariance: expected ({x.size}, {x.size}) for {x.size} parameters, got {cov.shape}")
    diag = {
        "output_error": {
            "singular_values": s.tolist(),
            "relative_singular_values": (s / s[0]).tolist() if s.size and s[0] > 0 else [],
            "condition_number": float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf"),
            "rank": rank,
            "n_parameters": int(x.size),
            "n_residuals": int(resid.size),
            "sigma_rad": float(math.sqrt(sigma2)),
        },
        "interval_method": "output-error least squares (linearised; sigma^2 from residuals)",
    }
    diag.update(_scale_block(x, jac, cov, names, log_mask, level, scale_fixed))
    return {"x": x, "cov": cov, "names": list(names), "log_mask": list(log_mask), "sigma2": sigma2,
            "diagnostics": diag}


def linear_analysis(
    theta: np.ndarray,
    phi: np.ndarray,
    resid: np.ndarray,
    names: Sequence[str],
    *,
    level: float = 0.95,
    scale_fixed: bool = False,
) -> dict[str, Any]:
    """Covariance of a linear least-squares (equation-error) estimate, in log coordinates.

    The equation-error residuals of smoothed data are correlated and the regressor is noisy, so
    these intervals are optimistic; they are what :class:`~sysid.identify.arm.ArmIdentifier` reports
    only when ``refine=False``.
    """
    theta = np.asarray(theta, dtype=np.float64)
    cov_lin, sigma2, s, rank = _covariance(np.asarray(phi, dtype=np.float64), np.asarray(resid, dtype=np.float64))
    pos = theta > 0  # log coordinates where possible; a parameter at its bound 0 stays linear
    d = np.where(pos, 1.0 / np.where(pos, theta, 1.0), 1.0)
    cov = cov_lin * d[:, None] * d[None, :]
    x = np.where(pos, np.log(np.where(pos, theta, 1.0)), theta)
    diag = {
        "interval_method": "equation-error least squares (optimistic: residuals are correlated)",
        "output_error": {},
    }
    jac_rel = phi * np.where(pos, theta, 1.0)
    diag.update(_scale_block(x, jac_rel, cov, names, pos.tolist(), level, scale_fixed))
    return {"x": x, "cov": cov, "names": list(names), "log_mask": pos.tolist(), "sigma2": sigma2,
            "diagnostics": diag}


def interval_check(
    fun: Callable[[np.ndarray], np.ndarray],
    an: Mapping[str, Any],
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    level: float = 0.95,
    tolerance: float = 0.5,
    batch: Callable[[np.ndarray], np.ndarray] | None = None,
    max_log_step: float = math.log(100.0),
) -> dict[str, Any]:
    """Test the linearisation behind the intervals by evaluating the cost at their ends.

    For each parameter ``k`` the estimate is moved to the end of its interval along the
    conditional direction ``delta = z Sigma e_k / sqrt(Sigma_kk)`` (where the other parameters move
    with it as the covariance says).  A linear model predicts a cost increase of ``sigma^2 z^2``
    (``delta^T J^T J delta`` when ``an`` carries ``gauss_newton = J^T J``, as a sandwich covariance
    does, whose ends are not ``sigma^2 z^2`` away); the
    ratio of the actual to the predicted increase is reported for both ends.  A ratio well below 1
    means the valley is flatter than the linearisation thinks; well above 1 means the straight line
    leaves a curved (banana-shaped) valley.  Either way the Wald interval misdescribes the region
    of plausible values, which then extends elsewhere: such intervals are flagged.

    Parameters
    ----------
    fun
        Residual vector of the fit as a function of the coordinates.
    an
        :func:`output_error_analysis` result.
    bounds
        Coordinate bounds (ends are clipped to them).
    level
        Level of the intervals.
    tolerance
        Ratios below ``tolerance`` or above ``1 / tolerance`` flag the interval (``reliable = False``).
    batch
        Optional residuals of many coordinate vectors at once, ``(B, p) -> (B, N)`` (faster).
    max_log_step
        An interval whose end moves a log-scale coordinate by more than this (default: a factor
        100) is flagged without evaluating its ends (ratios NaN): it says the parameter is not
        determined, and its ends may lie where the model cannot even be simulated in reasonable
        time (a stiffness of 1e5 N m/rad makes the arm's equations extremely stiff).

    Returns
    -------
    dict
        ``ratio_low``, ``ratio_high`` per parameter name, ``unreliable`` (names) and ``reliable``.
    """
    x = np.asarray(an["x"], dtype=np.float64)
    cov = np.asarray(an["cov"], dtype=np.float64)
    sigma2 = float(an["sigma2"])
    z = z_value(level)
    r0 = fun(x)
    c0 = float(r0 @ r0)
    lo, hi = (np.full(x.size, -np.inf), np.full(x.size, np.inf)) if bounds is None else bounds
    log_mask = np.asarray(an.get("log_mask", [False] * x.size), dtype=bool)
    hess = an.get("gauss_newton")
    ends: list[np.ndarray] = []
    which: list[str] = []
    undetermined: list[str] = []
    predicted: list[float] = []
    for k, name in enumerate(an["names"]):
        sd = math.sqrt(max(cov[k, k], 0.0))
        if sd == 0 or not math.isfinite(sd):
            continue
        delta = z * cov[:, k] / sd
        if np.any(np.abs(delta[log_mask]) > max_log_step):
            undetermined.append(name)
            continue
        ends += [np.clip(x - delta, lo, hi), np.clip(x + delta, lo, hi)]
        which.append(name)
        pred = float(delta @ np.asarray(hess) @ delta) if hess is not None else sigma2 * z * z
        predicted += [pred, pred]
    if ends:
        res = batch(np.array(ends)) if batch is not None else np.array([fun(e) for e in ends])
        rise = (np.sum(res * res, axis=1) - c0) / np.maximum(np.array(predicted), np.finfo(float).tiny)
    else:
        rise = np.zeros(0)
    ratios = {name: [float(rise[2 * i]), float(rise[2 * i + 1])] for i, name in enumerate(which)}
    bad = [name for name, pair in ratios.items() if min(pair) < tolerance or max(pair) > 1.0 / tolerance]
    for name in undetermined:
        ratios[name] = [math.nan, math.nan]
        bad.append(name)
    return {
        "ratio_low": {k: v[0] for k, v in ratios.items()},
        "ratio_high": {k: v[1] for k, v in ratios.items()},
        "unreliable": bad,
        "reliable": not bad,
    }


# --------------------------------------------------------------------------- intervals
_FAMILIES = (
    ("stiffness", "stiffness_Nm_per_rad", "N m/rad", "n"),
    ("damping", "damping_Nms_per_rad", "N m s/rad", "n"),
    ("mass", "masses_kg", "kg", "n"),
    ("gain", None, None, "m"),
    ("gamma", "gamma_s", "s", "m"),
    ("dead_time", "dead_time_s", "s", "m"),
)


def _value_of(params: ArmParams, fam: str) -> np.ndarray:
    return {
        "stiffness": params.stiffness, "damping": params.damping, "mass": params.masses,
        "gain": params.actuation.gain, "gamma": params.actuation.gamma, "dead_time": params.actuation.dead_time,
    }[fam]


def _log_term(an: Mapping[str, Any], fixed: Mapping[str, float], fam: str, i: int, shared: bool
              ) -> tuple[float, np.ndarray] | None:
    """``(mean, gradient)`` of log(param) in the analysis coordinates; None if unknown."""
    names = an["names"]
    key = fam if shared else f"{fam}[{i}]"
    grad = np.zeros(len(names))
    if key in names:
        k = names.index(key)
        if not an["log_mask"][k]:
            return None
        grad[k] = 1.0
        return float(an["x"][k]), grad
    if key in fixed:
        return math.log(fixed[key]), grad
    if fam in names or fam in fixed:  # shared name given though per-element asked
        return _log_term(an, fixed, fam, i, True)
    return None


def family_intervals(
    an: Mapping[str, Any],
    params: ArmParams,
    *,
    layout_fixed: Mapping[str, float] | None = None,
    level: float = 0.95,
) -> dict[str, Interval]:
    """Intervals per parameter family, keyed like the ``[arm]`` TOML keys.

    A parameter fixed by a scale reference gets a zero-width interval; families not estimated
    (masses when known, dead times when not gridded) are left out.
    """
    fixed = dict(layout_fixed or {})
    z = z_value(level)
    names = an["names"]
    cov = an["cov"]
    n, m = params.n_segments, params.n_actuators
    gain_key = "gain_Nm_per_unit" if params.actuation.kind == "segment_torque" else "gain_N_per_unit"
    gain_unit = f"{'N m' if params.actuation.kind == 'segment_torque' else 'N'}/{params.actuation.command_unit}"
    out: dict[str, Interval] = {}
    for fam, key, unit, count in _FAMILIES:
        key = key or gain_key
        unit = unit or gain_unit
        k = n if count == "n" else m
        present = any(_family(nm) == fam for nm in names) or any(_family(f) == fam for f in fixed)
        if not present:
            continue
        est = np.asarray(_value_of(params, fam), dtype=np.float64)
        lo, hi, sd = est.copy(), est.copy(), np.zeros(k)
        is_log = fam in ("stiffness", "damping", "gain", "mass")
        for i in range(k):
            for cand in (f"{fam}[{i}]", fam):
                if cand in names:
                    c = names.index(cand)
                    s_ = math.sqrt(max(cov[c, c], 0.0))
                    sd[i] = s_
                    if is_log and an["log_mask"][c]:
                        lo[i], hi[i] = est[i] * math.exp(-min(z * s_, 700.0)), est[i] * math.exp(min(z * s_, 700.0))
                    else:
                        lo[i], hi[i] = est[i] - z * s_, est[i] + z * s_
                        if fam in ("gamma", "dead_time"):
                            lo[i] = max(lo[i], 0.0)
                    break
        out[key] = Interval(est, lo, hi, sd, unit=unit, log_scale=is_log, level=level,
                            method="least-squares")
    return out


def ratio_intervals(
    an: Mapping[str, Any],
    params: ArmParams,
    *,
    level: float = 0.95,
    share_stiffness: bool = True,
    fixed: Mapping[str, float] | None = None,
) -> dict[str, Interval]:
    """Intervals of ``k_i/d_i`` [1/s] and ``alpha_j / k`` [rad per unit] (exact in log coordinates).

    ``alpha_j / k`` uses the shared stiffness, or segment ``j``'s (segment torque), or the stiffness
    of the segment where tendon pair ``j`` ends (tendons) when stiffness is per segment.
    """
    fixed = dict(fixed or {})
    z = z_value(level)
    cov = an["cov"]
    n, m = params.n_segments, params.n_actuators
    names = an["names"]
    shared_k = "stiffness" in names or "stiffness" in fixed
    shared_d = "damping" in names or "damping" in fixed

    def interval(pairs: list[tuple[tuple[float, np.ndarray] | None, tuple[float, np.ndarray] | None]],
                 unit: str) -> Interval | None:
        est, lo, hi, sd = [], [], [], []
        for num, den in pairs:
            if num is None or den is None:
                return None
            mu = num[0] - den[0]
            g = num[1] - den[1]
            s_ = math.sqrt(max(float(g @ cov @ g), 0.0))
            est.append(math.exp(mu))
            lo.append(math.exp(max(mu - z * s_, -745.0)))
            hi.append(math.exp(min(mu + z * s_, 709.0)))
            sd.append(s_)
        return Interval(est, lo, hi, sd, unit=unit, log_scale=True, level=level, method="least-squares")

    out: dict[str, Interval] = {}
    kd = interval([(_log_term(an, fixed, "stiffness", i, shared_k), _log_term(an, fixed, "damping", i, shared_d))
                   for i in range(n)], "1/s")
    if kd is not None:
        out["stiffness_over_damping_per_s"] = kd
    act = params.actuation
    seg = [j if act.kind == "segment_torque" else (act.tendon_end_segment[j] - 1) for j in range(m)]
    ak = interval([(_log_term(an, fixed, "gain", j, False), _log_term(an, fixed, "stiffness", seg[j], shared_k))
                   for j in range(m)], f"rad/{act.command_unit}")
    if ak is not None:
        out["gain_over_stiffness_rad_per_unit"] = ak
    return out


def bootstrap_intervals(
    refit: Callable[[np.ndarray], ArmParams],
    n_experiments: int,
    n_resamples: int,
    estimate: ArmParams,
    *,
    seed: int | None,
    level: float = 0.95,
    families: Sequence[str] = ("stiffness", "damping", "gain", "gamma"),
) -> dict[str, Interval]:
    """Percentile intervals from refits on experiments resampled with replacement.

    Parameters
    ----------
    refit
        Maps an index array ``(n_experiments,)`` (with repeats) to the refitted arm.
    n_experiments
        Number of experiments.
    n_resamples
        Number of bootstrap resamples.
    estimate
        The full-data estimate (the intervals' point estimates).
    seed
        Seed of ``numpy.random.default_rng``.
    level
        Coverage.
    families
        Parameter families that the refits estimate (``"stiffness"``, ``"damping"``, ``"mass"``,
        ``"gain"``, ``"gamma"``, ``"dead_time"``).

    Returns
    -------
    dict[str, Interval]
        Keyed like :func:`family_intervals`, ``method="bootstrap"``; ``std`` is that of the log of
        positive families (of the value for gamma and dead time).
    """
    rng = np.random.default_rng(seed)
    fams = tuple(families)
    draws: dict[str, list[np.ndarray]] = {f: [] for f in fams}
    for _ in range(int(n_resamples)):
        idx = rng.integers(0, n_experiments, size=n_experiments)
        p = refit(idx)
        for f in fams:
            draws[f].append(np.asarray(_value_of(p, f), dtype=np.float64))
    gain_key = "gain_Nm_per_unit" if estimate.actuation.kind == "segment_torque" else "gain_N_per_unit"
    keys = {"stiffness": "stiffness_Nm_per_rad", "damping": "damping_Nms_per_rad", "mass": "masses_kg",
            "gain": gain_key, "gamma": "gamma_s", "dead_time": "dead_time_s"}
    a = 100 * (1 - level) / 2
    out: dict[str, Interval] = {}
    for f in fams:
        arr = np.array(draws[f])
        if arr.size == 0:
            continue
        est = np.asarray(_value_of(estimate, f), dtype=np.float64)
        is_log = f not in ("gamma", "dead_time")
        lo = np.percentile(arr, a, axis=0)
        hi = np.percentile(arr, 100 - a, axis=0)
        sd = np.std(np.log(np.maximum(arr, 1e-300)), axis=0) if is_log else np.std(arr, axis=0)
        out[keys[f]] = Interval(est, np.minimum(lo, est), np.maximum(hi, est), sd, log_scale=is_log,
                                level=level, method="bootstrap")
    return out

"""Actuator dynamics: the double-pole filter of 001, its identification, and step-response metrics.

001 (§IV-B) models each actuator as ``alpha / (gamma s + 1)^2`` driven by its command.  Here the
command ``u_j`` (native unit, zero-order held between its samples) is delayed by a dead time
``tau_j`` and filtered by ``1 / (gamma_j s + 1)^2``; the filter output ``x_j`` keeps the command's
unit and the actuator effort is ``e_j = alpha_j x_j``.

The response is exact: with the command held between its changes ``du_k`` at (delayed) times
``t_k``, the filter output is the superposition of shifted step responses,

.. math::  x(t) = v(t) - \\sum_{t_k \\le t} du_k \\left(1 + \\frac{t - t_k}{\\gamma}\\right)
           e^{-(t - t_k)/\\gamma},

with ``v`` the held command.  The sum is evaluated for all sample times at once by cumulative sums
of ``du_k e^{(t_k - c)/gamma}`` (and the same times ``(t_k - c)/gamma``), rebased every 200 time
constants to a block start ``c`` so that no exponential overflows; no per-sample Python loop.  A
dead time ``tau`` is the undelayed response read at ``t - tau``: on a uniform clock with dead times
on multiples of its step, the whole dead-time grid costs about one response per ``gamma``.  Before
its first sample the command is taken as held at ``u[0]`` with the filter at rest there
(experiments start at rest).

Step metrics follow 002 (§4.2): rise time from 10 % to 90 % of the way from the initial to the
steady-state value, settling time into a 2 % band around the final value, overshoot [%] and
steady-state error.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from sysid.checks import as_array, as_vector, check_finite, check_positive
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError

__all__ = [
    "DEFAULT_DEAD_TIME_GRID",
    "ActuatorFit",
    "StepMetrics",
    "double_pole_step",
    "filter_bank",
    "filter_commands",
    "fit_actuator_records",
    "fit_actuators",
    "step_metrics",
    "step_metrics_table",
]

_GAMMA_ZERO = 1e-12  # [s] below this the filter is a pass-through (no state to integrate)

DEFAULT_DEAD_TIME_GRID: np.ndarray = np.linspace(0.0, 1.0, 51)
"""Dead times searched by default [s]: 0 to 1 s in 20-ms steps (real servos lag 0.37-0.41 s)."""


# --------------------------------------------------------------------------- validation helpers
def _check_times(name: str, t: Any) -> np.ndarray:
    arr = np.ravel(as_array(name, t))
    if arr.size < 1:
        raise ShapeError(f"{name}: needs at least one sample time [s]")
    check_finite(name, arr)
    if np.any(np.diff(arr) <= 0):
        raise DataError(f"{name}: sample times must be strictly increasing [s]; sort and de-duplicate them")
    return arr


def _check_commands(t_u: np.ndarray, u: Any) -> np.ndarray:
    arr = as_array("u", u)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] != t_u.size:
        raise ShapeError(f"u: expected (N_u={t_u.size}, m) commands matching t_u, got {np.shape(u)}")
    if not np.all(np.isfinite(arr)):
        raise DataError("u: commands hold NaN/inf; fill or cut the gap before filtering")
    return arr


def double_pole_step(t: Any, gamma: float) -> np.ndarray:
    """Unit step response of ``1/(gamma s + 1)^2``: ``1 - (1 + t/gamma) exp(-t/gamma)``, 0 for t < 0.

    Parameters
    ----------
    t : (...,) [s]
        Time since the step.
    gamma : [s]
        Time constant; 0 gives the unit step itself.

    Returns
    -------
    (...,) [-]
    """
    t = np.asarray(t, dtype=np.float64)
    if gamma <= _GAMMA_ZERO:
        return (t >= 0).astype(np.float64)
    r = np.maximum(t, 0.0) / gamma
    return np.where(t >= 0, -np.expm1(-r) - r * np.exp(-r), 0.0)


# --------------------------------------------------------------------------- filtering
def filter_bank(
    t: Any,
    t_u: Any,
    u_j: Any,
    gammas: Any,
    dead_times: Any = (0.0,),
) -> np.ndarray:
    """Filter one actuator's command for a grid of time constants and dead times at once.

    Parameters
    ----------
    t : (N,) [s]
        Output sample times, strictly increasing.
    t_u : (N_u,) [s]
        Command sample times, strictly increasing; the command is zero-order held from each
        sample to the next (and at ``u_j[0]`` before the first).
    u_j : (N_u,) [unit]
        The command of one actuator.
    gammas : (G,) [s]
        Time constants of the double pole ``1/(gamma s + 1)^2`` (0 = no filter).
    dead_times : (T,) [s]
        Pure delays applied to the command before the filter.

    Returns
    -------
    (T, G, N) [unit]
        ``x[a, b, i]``: the command delayed by ``dead_times[a]`` and filtered with ``gammas[b]``,
        at ``t[i]``.
    """
    t = _check_times("t", t)
    t_u = _check_times("t_u", t_u)
    u = _check_commands(t_u, u_j)
    if u.shape[1] != 1:
        raise ShapeError(f"u_j: filter_bank takes one actuator's command (N_u,), got {np.shape(u_j)}")
    u = u[:, 0]
    g = np.atleast_1d(np.asarray(gammas, dtype=np.float64))
    tau = np.atleast_1d(np.asarray(dead_times, dtype=np.float64))
    if g.ndim != 1 or tau.ndim != 1 or g.size == 0 or tau.size == 0:
        raise ShapeError("gammas and dead_times: expected non-empty 1-D arrays [s]")
    check_positive("gammas", g, strict=False, unit="s")
    check_positive("dead_times", tau, strict=False, unit="s")
    jumps, du = _changes(u)
    out = np.empty((tau.size, g.size, t.size))
    q, inv = _query_times(t, t_u[jumps], tau)
    for b, gamma in enumerate(g):
        out[:, b, :] = _response(q, t_u[jumps], du, u[0], float(gamma))[inv]
    return out


def _changes(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices where the held command changes, and the change at each."""
    jumps = np.flatnonzero(np.diff(u) != 0.0) + 1
    return jumps, u[jumps] - u[jumps - 1]


def _query_times(t: np.ndarray, t_change: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times at which the undelayed response is needed for every dead time: ``t - tau``, deduplicated.

    Delaying the command by ``tau`` is evaluating the undelayed response at ``t - tau``; on a
    uniform clock with dead times on multiples of its step these times coincide, so the whole grid
    costs about one response.  Times are matched to 1 ns (the recordings' own resolution).

    Returns
    -------
    q : (Q,) [s]
        Sorted distinct query times.
    inv : (T, N) int
        ``q[inv[a, i]]`` is ``t[i] - tau[a]``.
    """
    shifted = t[None, :] - tau[:, None]
    if tau.size == 1:
        return shifted[0], np.arange(t.size)[None, :]
    origin = float(t[0])
    key = np.round((shifted - origin) * 1e9).astype(np.int64)
    uniq, first, inv = np.unique(key.ravel(), return_index=True, return_inverse=True)
    return shifted.ravel()[first], inv.reshape(key.shape)


# A block of queries spans at most this many time constants: the superposition below scales the
# exponentials by exp((t_k - c)/gamma) with c the block's start, so they stay below e^200 (no
# overflow, rounding ~ 200 eps of the command's change).  Changes older than _LOOKBACK time
# constants before a block contribute below (1 + 60) e^-60 ~ 1e-25 of their size and are left out.
_BLOCK = 200.0
_LOOKBACK = 60.0


def _response(q: np.ndarray, t_change: np.ndarray, du: np.ndarray, u0: float, gamma: float) -> np.ndarray:
    """Exact response of ``1/(gamma s + 1)^2`` to a held command, at sorted times ``q``.

    ``x(q) = v(q) - sum_{t_k <= q} du_k (1 + (q - t_k)/gamma) exp(-(q - t_k)/gamma)`` with ``v`` the
    held command (``u0`` before the first change): the superposition of the step responses,
    summed with cumulative sums in blocks of :data:`_BLOCK` time constants.

    Parameters
    ----------
    q : (Q,) [s]
        Query times, sorted ascending.
    t_change : (K,) [s]
        Times of the command's changes (already delayed), ascending.
    du : (K,) [unit]
        The changes.
    u0 : [unit]
        Held value before the first change (filter at rest there).
    gamma : [s]
        Time constant.

    Returns
    -------
    (Q,) [unit]
    """
    n_before = np.searchsorted(t_change, q, side="right")  # changes at or before each query
    held = np.concatenate([[u0], u0 + np.cumsum(du)])[n_before]
    if gamma <= _GAMMA_ZERO or t_change.size == 0:
        return held
    out = held.copy()
    span = _BLOCK * gamma
    n_q = q.size
    i = int(np.searchsorted(q, t_change[0], side="left"))  # queries before the first change: at rest
    while i < n_q:
        c = float(q[i])
        j = int(np.searchsorted(q, c + span, side="left"))
        j = max(j, i + 1)
        k0 = int(np.searchsorted(t_change, c - _LOOKBACK * gamma, side="left"))
        k1 = int(n_before[j - 1])
        if k1 > k0:
            s = (t_change[k0:k1] - c) / gamma
            w = du[k0:k1] * np.exp(s)
            a = np.cumsum(w)
            b = np.cumsum(w * s)
            idx = n_before[i:j] - 1 - k0  # last included change for each query (-1: none)
            ok = idx >= 0
            r = (q[i:j][ok] - c) / gamma
            ii = idx[ok]
            out[i:j][ok] -= np.exp(-r) * ((1.0 + r) * a[ii] - b[ii])
        i = j
    return out


def filter_commands(t: Any, t_u: Any, u: Any, gamma: Any, dead_time: Any = 0.0) -> np.ndarray:
    """Delay and filter every actuator's command by its own double pole.

    Parameters
    ----------
    t : (N,) [s]
        Output sample times.
    t_u : (N_u,) [s]
        Command sample times (zero-order hold).
    u : (N_u, m) [unit]
        Commands.
    gamma : (m,) or scalar [s]
        Time constants (0 = pass-through).
    dead_time : (m,) or scalar [s]
        Dead times.

    Returns
    -------
    (N, m) [unit]
        Filter outputs ``x`` at ``t``.
    """
    t_arr = _check_times("t", t)
    t_u_arr = _check_times("t_u", t_u)
    u_arr = _check_commands(t_u_arr, u)
    m = u_arr.shape[1]
    g = as_vector("gamma", gamma, m)
    tau = as_vector("dead_time", dead_time, m)
    x = np.empty((t_arr.size, m))
    for j in range(m):
        x[:, j] = filter_bank(t_arr, t_u_arr, u_arr[:, j], [g[j]], [tau[j]])[0, 0]
    return x


# --------------------------------------------------------------------------- actuator fits
@dataclass(frozen=True, eq=False)
class ActuatorFit:
    """Identified actuator models ``y_j = gain_j * x_j + offset_j`` (x: delayed, double-pole filtered u).

    Attributes
    ----------
    gain : (m,) [output unit per command unit]
    gamma : (m,) [s]
    dead_time : (m,) [s]
    offset : (m,) [output unit] (zeros unless fitted)
    rmse : (m,) [output unit]
        Root-mean-square residual of each channel.
    fit_percent : (m,) [%]
        ``100 (1 - ||y - y_hat|| / ||y - mean(y)||)``.
    cost_landscape : (m, T, G) [output unit^2]
        Sum of squared residuals over the (dead time, gamma) grid, gain (and offset) optimal.
    gamma_grid : (G,) [s]
    dead_time_grid : (T,) [s]
    gain_std, gamma_std, dead_time_std : (m,) or None
        Standard errors (linearised least squares, ``sigma^2`` from the residuals, white noise
        assumed); NaN for a value at a bound of the refinement (not free there).  95 % interval:
        ``value +- 1.96 std``.
    """

    gain: np.ndarray
    gamma: np.ndarray
    dead_time: np.ndarray
    offset: np.ndarray
    rmse: np.ndarray
    fit_percent: np.ndarray
    cost_landscape: np.ndarray
    gamma_grid: np.ndarray
    dead_time_grid: np.ndarray
    gain_std: np.ndarray | None = None
    gamma_std: np.ndarray | None = None
    dead_time_std: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, for TOML/JSON (NaN standard errors as None)."""
        out = {
            "gain": self.gain.tolist(),
            "gamma_s": self.gamma.tolist(),
            "dead_time_s": self.dead_time.tolist(),
            "offset": self.offset.tolist(),
            "rmse": self.rmse.tolist(),
            "fit_percent": self.fit_percent.tolist(),
        }
        for key, v in (("gain_std", self.gain_std), ("gamma_std_s", self.gamma_std),
                       ("dead_time_std_s", self.dead_time_std)):
            if v is not None:
                out[key] = [float(x) if np.isfinite(x) else None for x in v]
        return out


def fit_actuators(
    t: Any,
    y: Any,
    t_u: Any,
    u: Any,
    *,
    gamma_grid: Any = None,
    dead_time_grid: Any = None,
    offset: bool = False,
    refine: bool = True,
    gamma_bounds: tuple[float, float] | None = None,
    dead_time_bounds: tuple[float, float] | None = None,
) -> ActuatorFit:
    """Fit ``y_j = alpha_j x_j(gamma_j, tau_j) (+ b_j)`` from commands to recorded actuator outputs.

    For each actuator the (dead time, gamma) grid is searched exhaustively with the gain (and
    offset) solved by least squares at every point; the best point is then refined by
    :func:`scipy.optimize.least_squares` over (gain, gamma, dead time[, offset]) within bounds.
    Several records at once: :func:`fit_actuator_records`.

    Parameters
    ----------
    t : (N,) [s]
        Sample times of the recorded output.
    y : (N, m) [output unit]
        Recorded actuator outputs (chamber pressure, tendon force, servo position), one column per
        actuator, each driven by the same-numbered command.
    t_u : (N_u,) [s]
        Command times; ``u`` is zero-order held.
    u : (N_u, m) [command unit]
        Commands.
    gamma_grid : (G,) [s]
        Candidate time constants; default 41 values from 0 to 0.5 s.
    dead_time_grid : (T,) [s]
        Candidate dead times; default :data:`DEFAULT_DEAD_TIME_GRID` (0 to 1 s in 20-ms steps;
        real servos lag 0.37-0.41 s).  ``(0,)``: no dead time.  An optimum on the grid's largest
        dead time (or largest gamma) is warned about: the truth may lie beyond it.
    offset
        Also fit a constant output offset per channel.
    refine
        Polish the best grid point with a bounded nonlinear least-squares fit.
    gamma_bounds, dead_time_bounds : (low, high) [s]
        Bounds of the refinement; default ``[0, 1.5 max(grid)]`` (dead time: ``max + one grid step``).

    Returns
    -------
    ActuatorFit

    Raises
    ------
    NotIdentifiableError
        When a command never changes (no excitation): the gain and time constant of that
        actuator cannot be told apart from an offset.
    """
    y_arr = as_array("y", y)
    if not np.all(np.isfinite(y_arr)):
        raise DataError("y: outputs hold NaN/inf; drop those samples first")
    return fit_actuator_records([(t, y, t_u, u)], gamma_grid=gamma_grid, dead_time_grid=dead_time_grid,
                                offset=offset, refine=refine, gamma_bounds=gamma_bounds,
                                dead_time_bounds=dead_time_bounds)


def fit_actuator_records(
    records: Sequence[tuple[Any, Any, Any, Any]],
    *,
    gamma_grid: Any = None,
    dead_time_grid: Any = None,
    offset: bool = False,
    refine: bool = True,
    gamma_bounds: tuple[float, float] | None = None,
    dead_time_bounds: tuple[float, float] | None = None,
) -> ActuatorFit:
    """:func:`fit_actuators` over several records at once (one gain, gamma, dead time per actuator).

    Parameters
    ----------
    records
        ``(t (N_r,) [s], y (N_r, m) [output unit], t_u (N_u,) [s], u (N_u, m) [command unit])`` per
        record, each starting at rest (its filters at its first command).  NaN in ``y`` marks a
        sample (or a whole column: an actuator whose output this record lacks) that is not used.
    gamma_grid, dead_time_grid, offset, refine, gamma_bounds, dead_time_bounds
        As for :func:`fit_actuators`; with ``offset`` one offset per actuator, shared by the records.

    Returns
    -------
    ActuatorFit
        ``rmse`` and ``fit_percent`` over the used samples of all records.

    Raises
    ------
    NotIdentifiableError
        An actuator with no recorded output, or whose command never changes where its output is
        recorded.
    """
    if not records:
        raise ParameterError("records: give at least one (t, y, t_u, u) record")
    recs = []
    m = None
    for k, rec in enumerate(records):
        if len(rec) != 4:
            raise ParameterError(f"records[{k}]: expected (t, y, t_u, u), got {len(rec)} items")
        t_arr = _check_times("t", rec[0])
        t_u_arr = _check_times("t_u", rec[2])
        u_arr = _check_commands(t_u_arr, rec[3])
        y_arr = as_array("y", rec[1])
        if y_arr.ndim == 1:
            y_arr = y_arr[:, None]
        if y_arr.shape != (t_arr.size, u_arr.shape[1]):
            raise ShapeError(
                f"y of records[{k}]: expected (N={t_arr.size}, m={u_arr.shape[1]}) outputs, one per command, "
                f"got {np.shape(rec[1])}"
            )
        if m is not None and u_arr.shape[1] != m:
            raise ShapeError(f"records[{k}]: {u_arr.shape[1]} actuators, the first record has {m}")
        m = u_arr.shape[1]
        recs.append((t_arr, y_arr, t_u_arr, u_arr))
    g_grid = np.linspace(0.0, 0.5, 41) if gamma_grid is None else np.atleast_1d(np.asarray(gamma_grid, float))
    tau_grid = DEFAULT_DEAD_TIME_GRID.copy() if dead_time_grid is None else \
        np.atleast_1d(np.asarray(dead_time_grid, dtype=np.float64))
    check_positive("gamma_grid", g_grid, strict=False, unit="s")
    check_positive("dead_time_grid", tau_grid, strict=False, unit="s")
    g_lo, g_hi = gamma_bounds if gamma_bounds is not None else (0.0, 1.5 * float(g_grid.max()) + 1e-3)
    step = float(np.min(np.diff(np.unique(tau_grid)))) if np.unique(tau_grid).size > 1 else 0.02
    d_lo, d_hi = dead_time_bounds if dead_time_bounds is not None else (0.0, float(tau_grid.max()) + step)
    if not (0 <= g_lo < g_hi and 0 <= d_lo < d_hi):
        raise ParameterError("gamma_bounds/dead_time_bounds: expected 0 <= low < high [s]")

    res: dict[str, list] = {k: [] for k in ("gain", "gamma", "tau", "off", "rmse", "fit", "land", "std")}
    for j in range(int(m)):
        # the records with this actuator's output, each restricted to its measured samples
        parts = []
        for t_arr, y_arr, t_u_arr, u_arr in recs:
            ok = np.isfinite(y_arr[:, j])
            if ok.any():
                parts.append((t_arr[ok], y_arr[ok, j], t_u_arr, u_arr[:, j]))
        if not parts:
            raise NotIdentifiableError(
                f"actuator {j}: no record holds its output; record it ([actuator_output.{j}]) or leave "
                "the actuators to the arm fit"
            )
        if all(np.ptp(p[3]) == 0.0 for p in parts):
            raise NotIdentifiableError(
                f"actuator {j}: its command never changes, so gain, gamma and dead time are not "
                "identifiable; record a step or a random-step command on it"
            )
        # sufficient statistics of y ~ a x (+ b) summed over the records, on the whole grid
        # (with an offset, y is first shifted by its mean: the fit does not change, and the sum of
        # squares is not a small difference of large numbers, e.g. pressures near 100 kPa)
        shift = float(np.mean(np.concatenate([p[1] for p in parts]))) if offset else 0.0
        n_tot = 0
        sxx, sxy, sx = (np.zeros((tau_grid.size, g_grid.size)) for _ in range(3))
        sy, syy = 0.0, 0.0
        changes = []
        for tj, yj, tuj, uj in parts:
            jumps, du = _changes(uj)
            changes.append((tuj[jumps], du, float(uj[0])))
            q, inv = _query_times(tj, tuj[jumps], tau_grid)
            yc = yj - shift
            for b, gamma in enumerate(g_grid):  # the response for every dead time at once, then (T, N_r)
                xb = _response(q, tuj[jumps], du, float(uj[0]), float(gamma))[inv]
                sxx[:, b] += np.einsum("ai,ai->a", xb, xb)
                sxy[:, b] += xb @ yc
                sx[:, b] += xb.sum(-1)
            n_tot += yj.size
            sy += float(yc.sum())
            syy += float(yc @ yc)
        if offset:
            det = n_tot * sxx - sx * sx
            good = det > 1e-12 * max(n_tot * float(np.max(sxx)), 1e-300)
            det_s = np.where(good, det, 1.0)
            a_all = np.where(good, (n_tot * sxy - sx * sy) / det_s, 0.0)
            b_all = np.where(good, (sxx * sy - sx * sxy) / det_s, sy / n_tot)
            sse = syy - a_all * sxy - b_all * sy  # normal equations hold at the optimum
        else:
            safe = np.where(sxx > 0, sxx, 1.0)
            a_all = np.where(sxx > 0, sxy / safe, 0.0)
            b_all = np.zeros_like(a_all)
            sse = syy - a_all * sxy
        ia, ib = np.unravel_index(int(np.argmin(sse)), sse.shape)
        _warn_on_edge(j, float(tau_grid[ia]), tau_grid, "dead time", "dead_time_grid")
        _warn_on_edge(j, float(g_grid[ib]), g_grid, "gamma", "gamma_grid")
        gam, tau = float(g_grid[ib]), float(tau_grid[ia])
        gain, off = float(a_all[ia, ib]), float(b_all[ia, ib]) + shift
        y_all = np.concatenate([p[1] for p in parts])

        def predict(gain: float, gam: float, tau: float, off: float, parts: list = parts,
                    changes: list = changes) -> np.ndarray:
            return np.concatenate([gain * _response(p[0] - tau, tc, du, u0, max(gam, 0.0)) + off
                                   for p, (tc, du, u0) in zip(parts, changes)])

        if refine:
            def resid(p: np.ndarray, y_all: np.ndarray = y_all, predict: Any = predict) -> np.ndarray:
                return predict(p[0], p[1], p[2], p[3] if offset else 0.0) - y_all

            span = max(abs(gain), 1e-300)
            p0 = [gain, min(max(gam, g_lo), g_hi), min(max(tau, d_lo), d_hi)] + ([off] if offset else [])
            lo = [-np.inf, g_lo, d_lo] + ([-np.inf] if offset else [])
            hi = [np.inf, g_hi, d_hi] + ([np.inf] if offset else [])
            scale = [span, max(g_hi, 1e-3) * 0.1, max(d_hi, 1e-3) * 0.1] + ([1.0] if offset else [])
            sol = least_squares(resid, p0, bounds=(lo, hi), x_scale=scale, method="trf", xtol=1e-12,
                                ftol=1e-12, gtol=1e-12, max_nfev=400)
            if sol.cost * 2 <= sse[ia, ib]:
                gain, gam, tau = float(sol.x[0]), float(sol.x[1]), float(sol.x[2])
                off = float(sol.x[3]) if offset else 0.0
        r = y_all - predict(gain, gam, tau, off)
        res["std"].append(_standard_errors(predict, y_all, r, gain, gam, tau, off, offset,
                                           (g_lo, g_hi), (d_lo, d_hi)))
        res["gain"].append(gain)
        res["gamma"].append(gam)
        res["tau"].append(tau)
        res["off"].append(off)
        res["rmse"].append(float(np.sqrt(np.mean(r**2))))
        denom = np.linalg.norm(y_all - y_all.mean())
        res["fit"].append(float(100.0 * (1.0 - np.linalg.norm(r) / denom)) if denom > 0 else float("nan"))
        res["land"].append(sse)
    return ActuatorFit(
        gain=np.array(res["gain"]),
        gamma=np.array(res["gamma"]),
        dead_time=np.array(res["tau"]),
        offset=np.array(res["off"]),
        rmse=np.array(res["rmse"]),
        fit_percent=np.array(res["fit"]),
        cost_landscape=np.stack(res["land"]),
        gamma_grid=g_grid,
        dead_time_grid=tau_grid,
        gain_std=np.array([sd[0] for sd in res["std"]]),
        gamma_std=np.array([sd[1] for sd in res["std"]]),
        dead_time_std=np.array([sd[2] for sd in res["std"]]),
    )


def _warn_on_edge(j: int, best: float, grid: np.ndarray, what: str, option: str) -> None:
    """Warn when the grid optimum is the grid's largest value (the cost may fall further beyond it)."""
    if grid.size > 1 and best >= float(np.max(grid)) and best > 0:
        warnings.warn(f"actuator {j}: the best {what} {best:.4g} s is the largest of {option} "
                      f"(0-{float(np.max(grid)):.4g} s); the optimum may lie beyond it: widen {option}",
                      stacklevel=3)


def _standard_errors(predict: Any, y: np.ndarray, r: np.ndarray, gain: float, gam: float, tau: float, off: float,
                     offset: bool, g_bounds: tuple[float, float], d_bounds: tuple[float, float]) -> np.ndarray:
    """``(gain, gamma, dead time)`` standard errors from central differences of the prediction."""
    x0 = np.array([gain, gam, tau, off])
    free = [0]
    for i, (lo, hi) in ((1, g_bounds), (2, d_bounds)):
        h = 1e-5 * max(hi - lo, 1e-3)
        if lo + h < x0[i] < hi - h:  # a value at its bound is not a free parameter there
            free.append(i)
    if offset:
        free.append(3)
    steps = {0: 1e-6 * max(abs(gain), 1e-12), 1: 1e-5 * max(g_bounds[1], 1e-3), 2: 1e-5 * max(d_bounds[1], 1e-3),
             3: 1e-6 * max(abs(off), float(np.std(y)), 1e-12)}
    cols = []
    for i in free:
        xp, xm = x0.copy(), x0.copy()
        xp[i] += steps[i]
        xm[i] -= steps[i]
        cols.append((predict(*xp) - predict(*xm)) / (2 * steps[i]))
    jac = np.column_stack(cols)
    dof = y.size - jac.shape[1]
    out = np.full(3, np.nan)
    if dof <= 0:
        return out
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return out
    for k, i in enumerate(free):
        if i < 3:
            out[i] = math.sqrt(max(float(cov[k, k]), 0.0))
    return out


# --------------------------------------------------------------------------- step metrics
@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures of one channel (002, §4.2).

    Attributes
    ----------
    rise_time : [s]
        Time from the first crossing of 10 % to the first crossing of 90 % of the way from
        ``y0`` to the steady-state value ``y_ss`` (linear interpolation between samples).
    settling_time : [s]
        Time after the step after which the response stays within a band of 2 % of
        ``|y_ss - y0|`` around ``y_ss`` (the final rest position); ``nan`` if it never settles.
    overshoot_percent : [%]
        ``100 max(0, (peak - y_ss) / (y_ss - y0))`` with the peak taken in the step's direction.
    steady_state_error : [unit]
        ``|y_final_ref - y_ss|``.
    steady_state_error_percent : [%]
        ``100 |y_final_ref - y_ss| / |y_final_ref - y0|``.
    y_ss : [unit]
        Steady-state value: mean of the last ``tail_s`` seconds of the record.
    """

    rise_time: float
    settling_time: float
    overshoot_percent: float
    steady_state_error: float
    steady_state_error_percent: float
    y_ss: float
    extra: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, float]:
        """Plain floats keyed by name (units in the key)."""
        return {
            "rise_time_s": self.rise_time,
            "settling_time_s": self.settling_time,
            "overshoot_percent": self.overshoot_percent,
            "steady_state_error": self.steady_state_error,
            "steady_state_error_percent": self.steady_state_error_percent,
            "y_ss": self.y_ss,
        }


def _first_crossing(t: np.ndarray, s: np.ndarray, level: float) -> float:
    """First time the normalised response ``s`` reaches ``level`` (linear interpolation)."""
    idx = np.flatnonzero(s >= level)
    if idx.size == 0:
        return float("nan")
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    s0, s1 = s[i - 1], s[i]
    return float(t[i - 1] + (level - s0) / (s1 - s0) * (t[i] - t[i - 1]))


def step_metrics(
    t: Any,
    y: Any,
    t_step: float,
    y0: float,
    y_final_ref: float,
    *,
    tail_s: float | None = None,
    band: float = 0.02,
) -> StepMetrics:
    """Rise time (10–90 %), settling time (2 % band), overshoot and steady-state error of a step.

    Definitions (002, §4.2): the rise time is the time the response takes to rise from 10 % to 90 %
    of the way from the initial value ``y0`` to the steady-state value ``y_ss``; the settling time
    is measured from ``t_step`` to the moment after which the response stays within ``band``
    (2 %) of ``|y_ss - y0|`` around ``y_ss``; the overshoot is the peak beyond ``y_ss`` in percent
    of the step ``y_ss - y0``; the steady-state error is the remaining deviation of ``y_ss`` from the
    reference final value ``y_final_ref``, absolute and in percent of ``|y_final_ref - y0|``.

    Parameters
    ----------
    t : (N,) [s]
        Sample times.
    y : (N,) [unit]
        Response.
    t_step : [s]
        Time of the step.
    y0 : [unit]
        Value before the step.
    y_final_ref : [unit]
        The value the response should reach (the reference).
    tail_s : [s]
        Length of the final window averaged for ``y_ss``; default 5 % of the record after the step
        (at least one sample).
    band : [-]
        Settling band as a fraction of the step (0.02).

    Returns
    -------
    StepMetrics
    """
    t_arr = _check_times("t", t)
    y_arr = np.ravel(as_array("y", y))
    if y_arr.shape != t_arr.shape:
        raise ShapeError(f"y: expected ({t_arr.size},) like t, got {np.shape(y)}")
    check_finite("y", y_arr)
    after = t_arr >= t_step
    if np.count_nonzero(after) < 3:
        raise DataError(f"step_metrics: fewer than 3 samples after t_step={t_step} s; record longer")
    ta, ya = t_arr[after], y_arr[after]
    span = ta[-1] - ta[0]
    tail = 0.05 * span if tail_s is None else float(tail_s)
    in_tail = ta >= ta[-1] - tail
    y_ss = float(np.mean(ya[in_tail])) if np.any(in_tail) else float(ya[-1])
    step = y_ss - y0
    if step == 0.0:
        raise DataError("step_metrics: the response does not move (y_ss == y0); check the channel and t_step")
    s = (ya - y0) / step  # normalised: 0 before, 1 at steady state, rising in the step direction
    t10 = _first_crossing(ta, s, 0.1)
    t90 = _first_crossing(ta, s, 0.9)
    outside = np.flatnonzero(np.abs(s - 1.0) > band)
    if outside.size == 0:
        t_settle = 0.0
    elif outside[-1] == s.size - 1:
        t_settle = float("nan")
    else:
        i = int(outside[-1])
        # interpolate the exit through the band edge between samples i and i+1
        e0, e1 = abs(s[i] - 1.0) - band, abs(s[i + 1] - 1.0) - band
        frac = e0 / (e0 - e1) if e0 != e1 else 1.0
        t_settle = float(ta[i] + frac * (ta[i + 1] - ta[i]) - t_step)
    overshoot = float(100.0 * max(0.0, float(np.max(s)) - 1.0))
    sse_abs = abs(y_final_ref - y_ss)
    ref_step = abs(y_final_ref - y0)
    sse_pct = 100.0 * sse_abs / ref_step if ref_step > 0 else float("nan")
    return StepMetrics(
        rise_time=t90 - t10,
        settling_time=t_settle,
        overshoot_percent=overshoot,
        steady_state_error=float(sse_abs),
        steady_state_error_percent=float(sse_pct),
        y_ss=y_ss,
        extra={"t10_s": t10, "t90_s": t90},
    )


def step_metrics_table(t: Any, y: Any, t_step: float, y0: Sequence[float], y_final_ref: Sequence[float],
                       **kwargs: Any) -> list[StepMetrics]:
    """:func:`step_metrics` for each column of ``y`` ``(N, k)``."""
    y_arr = as_array("y", y)
    if y_arr.ndim != 2:
        raise ShapeError(f"y: expected (N, k), got {y_arr.shape}")
    return [step_metrics(t, y_arr[:, c], t_step, float(y0[c]), float(y_final_ref[c]), **kwargs)
            for c in range(y_arr.shape[1])]

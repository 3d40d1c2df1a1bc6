"""Nonlinear actuator candidates beside ``alpha/(gamma s + 1)^2``, fitted, scored held-out, and chosen.

Real valves fill and vent at different rates and saturate; servos slew at a limited speed, and a
multi-turn servo reads its position in absolute ticks that differ from run to run.  Each candidate
here is the linear model of :mod:`sysid.identify.actuator` (a dead time ``tau``, then the double
pole ``1/(gamma s + 1)^2``, then ``y = gain x + offset``) with one physical effect added:

``linear``
    the double pole with one ``gamma`` (refit only where the offset mode or the initial state
    differs from :func:`~sysid.identify.actuator.fit_actuator_records`).
``asymmetric``
    separate time constants for rising and falling: both stages use ``gamma_rise`` while the
    delayed command lies above the first stage's state (a valve filling) and ``gamma_fall``
    while it lies below (venting).  With a held command the first stage approaches it without
    crossing, so the switch happens only at command changes and the response stays exact.
``saturating``
    a rate limit ``rate`` [command unit/s] on the (delayed, range-clipped) command, then the
    double pole: the command is slewed at most at ``rate`` (a servo's profile velocity, a valve's
    flow limit), and clipped to ``[lower, upper]`` [command unit] (supply pressure, travel).
``hammerstein``
    a static monotone piecewise-linear map ``f(u)`` [output unit] (``segments`` pieces between
    quantiles of the command, straight beyond them) before the double pole:
    ``y = f(u) filtered + offset``.  The map's slopes are non-negative multiples of the linear
    gain's sign (non-negative least squares): it stays monotone.

All share one exact simulation (:func:`simulate_actuator`, compiled): between changes of the
command, and across a slewed command's ramp, each stage's ODE has a closed form (an exponential
plus the particular solution of a held or ramped input), so no integration error enters; with
the nonlinear terms off it equals :func:`~sysid.identify.actuator.filter_commands`.

Offsets.  ``increments=False``: one offset per actuator, shared by the records (as
:func:`~sysid.identify.actuator.fit_actuator_records`).  ``increments=True``: each record is
predicted as a change from its own first measured output, ``y = y_0 + gain (x - x(t_0)) + b``
with a small bias ``b`` shared by the records: the gain is never applied to absolute ticks, so a
fit carries to a run of a multi-turn servo whose readings start a turn (4096 ticks) away.
``initial="output"`` starts each record's actuator at rest at its first measured output read in
command units (a servo whose goal and position are both in ticks, powered up away from its first
goal); ``"command"`` (default) at rest at the first command.

Fitting (:func:`fit_actuator_models`): every candidate starts from the linear fit's time
constant and dead time; its few time constants (or the rate and range limits) are searched on a
small grid, the gain and offset solved by least squares at every point (variable projection),
and the best point is refined by a short bounded :func:`scipy.optimize.least_squares`.  Each
candidate is scored on the held-out samples (after each record's split); the chosen one is the
best held-out fit, a nonlinear one only where it beats the linear one by ``min_improvement``
percentage points (the linear model is what the arm fit uses, so it is kept unless the data
show more).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numba import njit
from scipy.optimize import least_squares, nnls

from sysid.checks import as_array
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError
from sysid.identify.actuator import ActuatorFit, fit_actuator_records

__all__ = [
    "MODEL_KINDS",
    "ActuatorCandidate",
    "ActuatorModel",
    "ActuatorModelSet",
    "fit_actuator_models",
    "fit_percent",
    "parse_model_kinds",
    "predict_actuator",
    "simulate_actuator",
]

MODEL_KINDS: tuple[str, ...] = ("linear", "asymmetric", "saturating", "hammerstein")
"""The candidates, simplest first."""

_JIT = {"cache": True, "nogil": True}
_TAU_ZERO = 1e-12  # [s] below this a stage passes its input through


# --------------------------------------------------------------------------- compiled simulation
@njit(inline="always", **_JIT)
def _piece(x1: float, x2: float, a: float, b: float, h: float, tau: float) -> tuple[float, float]:
    """Advance ``tau x1' = v - x1``, ``tau x2' = x1 - x2`` by ``h`` under the ramp ``v(s) = a + b s``.

    Particular solution ``x1p = a + b (s - tau)``, ``x2p = a + b (s - 2 tau)``; the rest decays as
    ``d1 e^{-s/tau}`` and ``(d2 + d1 s/tau) e^{-s/tau}``.
    """
    if tau <= _TAU_ZERO:
        v = a + b * h
        return v, v
    d1 = x1 - (a - b * tau)
    d2 = x2 - (a - 2.0 * b * tau)
    e = math.exp(-h / tau)
    return a + b * (h - tau) + d1 * e, a + b * (h - 2.0 * tau) + (d2 + d1 * h / tau) * e


@njit(inline="always", **_JIT)
def _advance(r: float, x1: float, x2: float, w: float, h: float, tau_up: float, tau_dn: float,
             rate: float) -> tuple[float, float, float]:
    """Advance the slewed reference ``r`` (towards ``w`` at ``rate``) and both stages by ``h``."""
    if h <= 0.0:
        return r, x1, x2
    if r != w and rate < math.inf:
        slope = rate if w > r else -rate
        t_end = abs(w - r) / rate
        tau = tau_up if slope > 0 else tau_dn
        if t_end >= h:
            x1, x2 = _piece(x1, x2, r, slope, h, tau)
            return r + slope * h, x1, x2
        x1, x2 = _piece(x1, x2, r, slope, t_end, tau)
        h = h - t_end
    tau = tau_up if w > x1 else tau_dn
    x1, x2 = _piece(x1, x2, w, 0.0, h, tau)
    return w, x1, x2


@njit(**_JIT)
def _simulate(q: np.ndarray, t_c: np.ndarray, v_c: np.ndarray, v_pre: float, tau_up: float, tau_dn: float,
              rate: float, out: np.ndarray) -> None:
    """Second stage ``x2`` at the sorted times ``q``; the command ``v_c`` is held from each ``t_c``."""
    r = v_pre
    x1 = v_pre
    x2 = v_pre
    now = t_c[0]
    w = v_pre
    k = 0
    n_c = t_c.size
    for i in range(q.size):
        qi = q[i]
        if qi < t_c[0]:
            out[i] = v_pre
            continue
        while k < n_c and t_c[k] <= qi:
            r, x1, x2 = _advance(r, x1, x2, w, t_c[k] - now, tau_up, tau_dn, rate)
            now = t_c[k]
            w = v_c[k]
            k += 1
        r, x1, x2 = _advance(r, x1, x2, w, qi - now, tau_up, tau_dn, rate)
        now = qi
        out[i] = x2


def _changes_only(t_u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first sample and every change of a held signal (the rest hold the same value)."""
    keep = np.concatenate([[True], np.diff(v) != 0.0])
    return np.ascontiguousarray(t_u[keep]), np.ascontiguousarray(v[keep])


def simulate_actuator(t: Any, t_u: Any, v: Any, *, gamma_rise: float, gamma_fall: float | None = None,
                      dead_time: float = 0.0, rate: float = math.inf, v_pre: float | None = None) -> np.ndarray:
    """Filter output ``x`` of one actuator: dead time, rate limit, double pole with rise/fall constants.

    Parameters
    ----------
    t : (N,) [s]
        Output times, strictly increasing.
    t_u : (N_u,) [s]
        Command times, strictly increasing; ``v`` is held from each to the next.
    v : (N_u,) [unit]
        The (already statically mapped) command.
    gamma_rise, gamma_fall : [s]
        Time constant of both stages while the command is above (below) the first stage's state;
        ``gamma_fall=None``: the same as ``gamma_rise`` (the linear double pole).
    dead_time : [s]
        Pure delay of the command.
    rate : [unit/s]
        Slew-rate limit of the command before the stages (``inf``: none).
    v_pre : [unit]
        Value held before ``t_u[0]`` (the state at rest there); default ``v[0]``.

    Returns
    -------
    (N,) [unit]
    """
    t_arr = np.ascontiguousarray(np.ravel(np.asarray(t, dtype=np.float64)))
    t_u_arr = np.ravel(np.asarray(t_u, dtype=np.float64))
    v_arr = np.ravel(np.asarray(v, dtype=np.float64))
    if v_arr.shape != t_u_arr.shape or t_u_arr.size < 1:
        raise ShapeError(f"v: expected ({t_u_arr.size},) like t_u, got {v_arr.shape}")
    if not (np.all(np.isfinite(v_arr)) and np.all(np.isfinite(t_arr)) and np.all(np.isfinite(t_u_arr))):
        raise DataError("simulate_actuator: t, t_u and v must be finite; cut gaps out first")
    if np.any(np.diff(t_arr) <= 0) or np.any(np.diff(t_u_arr) <= 0):
        raise DataError("simulate_actuator: t and t_u must be strictly increasing [s]; sort and de-duplicate them")
    g_dn = gamma_rise if gamma_fall is None else gamma_fall
    if not (gamma_rise >= 0 and g_dn >= 0 and dead_time >= 0 and rate > 0):
        raise ParameterError("simulate_actuator: expected gamma_rise, gamma_fall, dead_time >= 0 [s] and rate > 0")
    tc, vc = _changes_only(t_u_arr, v_arr)
    out = np.empty(t_arr.size)
    _simulate(t_arr - float(dead_time), tc, vc, float(vc[0] if v_pre is None else v_pre), float(gamma_rise),
              float(g_dn), float(rate), out)
    return out


# --------------------------------------------------------------------------- models
@dataclass(frozen=True, eq=False)
class ActuatorModel:
    """One actuator's model (any candidate kind); ``predict_actuator`` runs it on a record.

    Attributes
    ----------
    kind : str
        One of :data:`MODEL_KINDS`.
    gain : [output unit per command unit]
        Gain after the stages (hammerstein: the map's mean slope over its knots, for reporting;
        the map itself carries the gain).
    gamma_rise, gamma_fall : [s]
        Time constants (equal for all but ``asymmetric``).
    dead_time : [s]
    offset : [output unit]
        The shared offset (``increments=False``) or the shared bias ``b`` (``increments=True``).
    rate : [command unit/s]
        Slew-rate limit (``inf``: none).
    lower, upper : [command unit]
        Range of the command (``-inf``/``inf``: none).
    knots, values : (K+1,) [command unit], [output unit]
        Hammerstein map ``f`` through ``(knots, values)``, straight beyond the end knots; empty otherwise.
    increments : bool
        Predicted as a change from each record's first measured output.
    initial : str
        ``"command"`` or ``"output"``: where each record's actuator starts at rest.
    """

    kind: str
    gain: float
    gamma_rise: float
    gamma_fall: float
    dead_time: float
    offset: float
    rate: float = math.inf
    lower: float = -math.inf
    upper: float = math.inf
    knots: np.ndarray = field(default_factory=lambda: np.empty(0))
    values: np.ndarray = field(default_factory=lambda: np.empty(0))
    increments: bool = False
    initial: str = "command"

    @property
    def n_parameters(self) -> int:
        """Number of fitted parameters (gain or map, offset, time constants, dead time, limits)."""
        n = {"linear": 4, "asymmetric": 5}.get(self.kind, 0)
        if self.kind == "saturating":
            n = 4 + int(np.isfinite(self.rate)) + int(np.isfinite(self.lower)) + int(np.isfinite(self.upper))
        if self.kind == "hammerstein":
            n = 3 + self.knots.size - 1
        return n

    def map_command(self, u: np.ndarray) -> np.ndarray:
        """The static part: range clip, or the Hammerstein map ``f`` (without the gain) [command or output unit]."""
        if self.knots.size:
            return _pwl(u, self.knots, self.values)
        return np.clip(u, self.lower, self.upper)

    def to_dict(self) -> dict[str, Any]:
        """Plain values for TOML/JSON (an absent limit is left out)."""
        d: dict[str, Any] = {"kind": self.kind, "gain": self.gain, "gamma_rise_s": self.gamma_rise,
                             "gamma_fall_s": self.gamma_fall, "dead_time_s": self.dead_time,
                             "offset": self.offset, "increments": self.increments, "initial": self.initial}
        for key, v in (("rate_per_s", self.rate), ("lower", self.lower), ("upper", self.upper)):
            if np.isfinite(v):
                d[key] = float(v)
        if self.knots.size:
            d["knots"] = self.knots.tolist()
            d["values"] = self.values.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActuatorModel:
        """Inverse of :meth:`to_dict`."""
        kind = str(d.get("kind", ""))
        if kind not in MODEL_KINDS:
            raise ParameterError(f"actuator model kind {kind!r}: expected one of {', '.join(MODEL_KINDS)}")
        try:
            return cls(kind=kind, gain=float(d["gain"]), gamma_rise=float(d["gamma_rise_s"]),
                       gamma_fall=float(d["gamma_fall_s"]), dead_time=float(d["dead_time_s"]),
                       offset=float(d["offset"]), rate=float(d.get("rate_per_s", math.inf)),
                       lower=float(d.get("lower", -math.inf)), upper=float(d.get("upper", math.inf)),
                       knots=np.asarray(d.get("knots", []), dtype=np.float64),
                       values=np.asarray(d.get("values", []), dtype=np.float64),
                       increments=bool(d.get("increments", False)), initial=str(d.get("initial", "command")))
        except (KeyError, TypeError, ValueError) as err:
            raise ParameterError(f"actuator model {kind}: missing or bad value ({err}); write it with "
                                 "ActuatorModel.to_dict") from err


def _pwl(u: np.ndarray, knots: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise-linear through ``(knots, values)``, continued straight beyond the end knots."""
    out = np.interp(u, knots, values)
    lo_s = (values[1] - values[0]) / (knots[1] - knots[0])
    hi_s = (values[-1] - values[-2]) / (knots[-1] - knots[-2])
    out = np.where(u < knots[0], values[0] + lo_s * (u - knots[0]), out)
    return np.where(u > knots[-1], values[-1] + hi_s * (u - knots[-1]), out)


def _hinge_basis(u: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """``(N, K)`` columns ``psi_i(u)``: the part of ``u`` in piece ``i`` (the end pieces unbounded outward)."""
    k = knots.size - 1
    cols = np.empty((u.size, k))
    for i in range(k):
        lo = -np.inf if i == 0 else knots[i]
        hi = np.inf if i == k - 1 else knots[i + 1]
        cols[:, i] = np.clip(u, lo, hi) - knots[i]
    return cols


def predict_actuator(model: ActuatorModel, t: Any, t_u: Any, u: Any, y_first: float | None = None) -> np.ndarray:
    """A model's output over one record.

    Parameters
    ----------
    model
        From :func:`fit_actuator_models` (or :meth:`ActuatorModel.from_dict`).
    t : (N,) [s]
        Output times.
    t_u, u : (N_u,) [s], (N_u,) [command unit]
        The actuator's command, held between samples.
    y_first : [output unit]
        The record's first measured output (at ``t[0]``): needed with ``model.increments`` or
        ``model.initial == "output"``.

    Returns
    -------
    (N,) [output unit]
    """
    u_arr = np.ravel(np.asarray(u, dtype=np.float64))
    needs = model.increments or model.initial == "output"
    if needs and (y_first is None or not np.isfinite(y_first)):
        raise ParameterError(f"predict_actuator: a {model.kind} model fitted with increments or initial='output' "
                             "needs the record's first measured output (y_first)")
    v = model.map_command(u_arr)
    v_pre = None
    if model.initial == "output":
        v_pre = float(model.map_command(np.array([float(y_first)]))[0])  # type: ignore[arg-type]
    x = simulate_actuator(t, t_u, v, gamma_rise=model.gamma_rise, gamma_fall=model.gamma_fall,
                          dead_time=model.dead_time, rate=model.rate, v_pre=v_pre)
    scale = 1.0 if model.knots.size else model.gain
    if model.increments:
        return float(y_first) + scale * (x - x[0]) + model.offset  # type: ignore[arg-type]
    return scale * x + model.offset


# --------------------------------------------------------------------------- results
def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """``100 (1 - ||y - y_hat|| / ||y - mean y||)`` [%] (NaN with fewer than two samples or a flat ``y``)."""
    if y.size < 2:
        return float("nan")
    den = float(np.linalg.norm(y - y.mean()))
    return float(100.0 * (1.0 - np.linalg.norm(y - y_hat) / den)) if den > 0 else float("nan")


@dataclass(frozen=True, eq=False)
class ActuatorCandidate:
    """One candidate of one actuator, with its scores.

    Attributes
    ----------
    model : ActuatorModel
    in_sample_fit_percent, held_out_fit_percent : [%]
        Over the fitted samples (before each record's split) and the held-out ones (after it);
        NaN where there are none.
    in_sample_rmse, held_out_rmse : [output unit]
    seconds : [s]
        Wall time of this candidate's fit.
    """

    model: ActuatorModel
    in_sample_fit_percent: float
    held_out_fit_percent: float
    in_sample_rmse: float
    held_out_rmse: float
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """Parameters and labelled scores (a score without samples, NaN, as None)."""
        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {**self.model.to_dict(), "n_parameters": self.model.n_parameters,
                "in_sample_fit_percent": num(self.in_sample_fit_percent),
                "held_out_fit_percent": num(self.held_out_fit_percent), "in_sample_rmse": num(self.in_sample_rmse),
                "held_out_rmse": num(self.held_out_rmse), "fit_seconds": self.seconds}


@dataclass(frozen=True, eq=False)
class ActuatorModelSet:
    """Every candidate of every actuator, and the one chosen for each.

    Attributes
    ----------
    candidates : tuple (per actuator) of dict kind -> ActuatorCandidate
    chosen : tuple of str
        Per actuator, the kind chosen by held-out fit (``"linear"`` without a held-out part).
    linear : ActuatorFit
        The linear fit of :func:`~sysid.identify.actuator.fit_actuator_records` on the fitted part
        (shared offset, at rest at the first command): what ``softarm fit --actuators`` holds.
    splits : tuple of float
        Per record, the split time [s]: samples after it are held out.
    min_improvement : [percentage points]
    """

    candidates: tuple[dict[str, ActuatorCandidate], ...]
    chosen: tuple[str, ...]
    linear: ActuatorFit
    splits: tuple[float, ...]
    min_improvement: float

    def chosen_model(self, j: int) -> ActuatorModel:
        """The chosen model of actuator ``j`` (0-based among the fitted ones)."""
        return self.candidates[j][self.chosen[j]].model


def parse_model_kinds(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"linear,asymmetric"`` or ``"all"`` -> the kinds in :data:`MODEL_KINDS` order (linear always in)."""
    items = [s.strip().lower() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    if "all" in items:
        return MODEL_KINDS
    bad = [s for s in items if s not in MODEL_KINDS]
    if bad or not items:
        raise ParameterError(f"models {','.join(bad) or '(none)'}: expected a comma-separated list of "
                             f"{', '.join(MODEL_KINDS)}, or all")
    return tuple(k for k in MODEL_KINDS if k in items or k == "linear")


# --------------------------------------------------------------------------- fitting machinery
@dataclass(frozen=True, eq=False)
class _Part:
    """One record's samples of one actuator, prepared for repeated simulation."""

    t: np.ndarray  # (N,) output times [s]
    y: np.ndarray  # (N,) measured
    t_u: np.ndarray
    u: np.ndarray
    fit: np.ndarray  # (N,) bool: in the fitted part
    y_first: float
    t_c: np.ndarray  # the command's first sample and its changes (a static map changes nowhere else)
    u_c: np.ndarray


class _Problem:
    """Simulation and variable-projection solve of one actuator over its records.

    Only the fitted samples are simulated while fitting: they are a prefix of each record (the
    split is a time), and a record held out entire takes no part.
    """

    def __init__(self, parts: list[_Part], increments: bool, initial: str) -> None:
        self.parts = parts
        self.fit_parts = [p for p in parts if p.fit.any()]
        self.n_fit = [int(p.fit.sum()) for p in self.fit_parts]
        self.increments = increments
        self.initial = initial
        y_fit = np.concatenate([p.y[:n] for p, n in zip(self.fit_parts, self.n_fit)])
        y0 = np.concatenate([np.full(n, p.y_first) for p, n in zip(self.fit_parts, self.n_fit)])
        self.z = y_fit - y0 if increments else y_fit
        self.z_mean = float(self.z.mean())
        u_all = np.concatenate([p.u for p in parts])
        self.u_lo, self.u_hi = float(u_all.min()), float(u_all.max())

    def columns(self, model: ActuatorModel, knots: np.ndarray | None = None) -> list[np.ndarray]:
        """Per fitted record, ``(n_fit, p)`` simulated columns: ``x`` (one), or one per Hammerstein piece."""
        out = []
        for p, n in zip(self.fit_parts, self.n_fit):
            if knots is None:
                vs = np.clip(p.u_c, model.lower, model.upper)[None, :]
                pre = [float(np.clip(p.y_first, model.lower, model.upper))]
            else:
                vs = np.ascontiguousarray(_hinge_basis(p.u_c, knots).T)
                pre = list(_hinge_basis(np.array([p.y_first]), knots)[0])
            cols = np.empty((vs.shape[0], n))  # rows: contiguous for the compiled kernel
            q = p.t[:n] - model.dead_time
            for c in range(vs.shape[0]):
                v0 = pre[c] if self.initial == "output" else float(vs[c, 0])
                _simulate(q, p.t_c, vs[c], v0, model.gamma_rise, model.gamma_fall, model.rate, cols[c])
            out.append(cols.T)
        return out

    def design(self, cols: list[np.ndarray]) -> np.ndarray:
        """``x`` columns of ``z = x beta + b`` over the fitted samples (increments: from each record's first)."""
        x = np.concatenate([c - c[0] if self.increments else c for c in cols])
        return x

    def solve(self, cols: list[np.ndarray], sign: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares ``beta`` = (gains..., offset or bias) and the fitted-part residual.

        One column: the closed form on centred data.  ``sign != 0``: map slopes of that sign (NNLS).
        """
        x, z = self.design(cols), self.z
        if x.shape[1] == 1 and sign == 0.0:
            xs = x[:, 0]
            xm = float(xs.mean())
            xc = xs - xm
            den = float(xc @ xc)
            g = float(xc @ z) / den if den > 0 else 0.0
            b = self.z_mean - g * xm
            return np.array([g, b]), z - g * xs - b
        a = np.empty((x.shape[0], x.shape[1] + 1))
        a[:, :-1] = x
        a[:, -1] = 1.0
        k = a.shape[1] - 1
        scale = np.maximum(np.linalg.norm(a, axis=0), 1e-300)
        if sign == 0.0:
            beta = np.linalg.lstsq(a / scale, z, rcond=None)[0] / scale
        else:
            an = np.column_stack([sign * a[:, :k] / scale[:k], a[:, k:] / scale[k], -a[:, k:] / scale[k]])
            w = nnls(an, z, maxiter=50 * an.shape[1])[0]
            beta = np.concatenate([sign * w[:k] / scale[:k], [(w[k] - w[k + 1]) / scale[k]]])
        return beta, z - a @ beta


def _prepare(records: Sequence[tuple[Any, Any, Any, Any]], splits: Sequence[float] | None
             ) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], list[float]]:
    if not records:
        raise ParameterError("records: give at least one (t, y, t_u, u) record")
    recs, m = [], None
    for k, rec in enumerate(records):
        if len(rec) != 4:
            raise ParameterError(f"records[{k}]: expected (t, y, t_u, u), got {len(rec)} items")
        t = np.ravel(as_array("t", rec[0]))
        t_u = np.ravel(as_array("t_u", rec[2]))
        u = as_array("u", rec[3])
        y = as_array("y", rec[1])
        u = u[:, None] if u.ndim == 1 else u
        y = y[:, None] if y.ndim == 1 else y
        if u.shape[0] != t_u.size or y.shape != (t.size, u.shape[1]):
            raise ShapeError(f"records[{k}]: expected t (N,), y (N, m), t_u (N_u,), u (N_u, m); got "
                             f"{t.shape}, {y.shape}, {t_u.shape}, {u.shape}")
        if m is not None and u.shape[1] != m:
            raise ShapeError(f"records[{k}]: {u.shape[1]} actuators, the first record has {m}")
        if not np.all(np.isfinite(u)):
            raise DataError(f"records[{k}]: commands hold NaN/inf; fill or cut the gap before fitting")
        m = u.shape[1]
        recs.append((t, y, t_u, u))
    sp = [math.inf] * len(recs) if splits is None else [float(s) for s in splits]
    if len(sp) != len(recs):
        raise ParameterError(f"splits: {len(sp)} split times for {len(recs)} records; give one per record")
    return recs, sp


def _parts(recs: list, splits: list[float], j: int) -> list[_Part]:
    out = []
    for (t, y, t_u, u), s in zip(recs, splits):
        ok = np.isfinite(y[:, j])
        if ok.sum() < 2:
            continue
        tj, yj = np.ascontiguousarray(t[ok]), np.ascontiguousarray(y[ok, j])
        uj = np.ascontiguousarray(u[:, j])
        out.append(_Part(tj, yj, t_u, uj, tj <= s, float(yj[0]), *_changes_only(t_u, uj)))
    return out


def _score(prob: _Problem, model: ActuatorModel, t0: float) -> ActuatorCandidate:
    """In-sample and held-out fit of a model over the problem's records."""
    ins, ins_hat, ho, ho_hat = [], [], [], []
    for p in prob.parts:
        y_hat = predict_actuator(model, p.t, p.t_u, p.u, p.y_first)
        ins.append(p.y[p.fit])
        ins_hat.append(y_hat[p.fit])
        ho.append(p.y[~p.fit])
        ho_hat.append(y_hat[~p.fit])
    yi, yih, yo, yoh = (np.concatenate(a) for a in (ins, ins_hat, ho, ho_hat))
    rmse = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2))) if a.size else float("nan")  # noqa: E731
    return ActuatorCandidate(model, fit_percent(yi, yih), fit_percent(yo, yoh), rmse(yi, yih), rmse(yo, yoh),
                             time.perf_counter() - t0)


def _with_beta(model: ActuatorModel, beta: np.ndarray) -> ActuatorModel:
    return replace(model, gain=float(beta[0]), offset=float(beta[-1]))


def _refine(prob: _Problem, model: ActuatorModel, names: list[str], lo: list[float], hi: list[float],
            build: Any, max_nfev: int) -> ActuatorModel:
    """Short bounded least squares over the named nonlinear parameters (gain and offset projected out)."""
    x0 = np.clip([getattr(model, n) for n in names], lo, hi)
    x0 = np.where(x0 >= np.asarray(hi), np.asarray(hi) - 1e-9 * (np.asarray(hi) - np.asarray(lo)), x0)

    def resid(x: np.ndarray) -> np.ndarray:
        return build(replace(model, **dict(zip(names, map(float, x)))))[1]

    base = resid(x0)
    sol = least_squares(resid, x0, bounds=(lo, hi), method="trf", max_nfev=max_nfev, x_scale="jac",
                        diff_step=1e-4)
    if 2 * sol.cost <= float(base @ base):
        model = replace(model, **dict(zip(names, map(float, sol.x))))
    return model


def _linear_solver(prob: _Problem) -> Any:
    def build(model: ActuatorModel) -> tuple[ActuatorModel, np.ndarray]:
        beta, r = prob.solve(prob.columns(model))
        return _with_beta(model, beta), r
    return build


def _grid_best(build: Any, models: list[ActuatorModel]) -> ActuatorModel:
    best, cost = models[0], math.inf
    for mdl in models:
        fitted, r = build(mdl)
        c = float(r @ r)
        if c < cost:
            best, cost = fitted, c
    return best


def _fit_linear(prob: _Problem, lin: ActuatorModel, bounds: dict[str, tuple[float, float]],
                refit: bool) -> ActuatorModel:
    if not refit:
        return lin
    build = _linear_solver(prob)
    start = build(lin)[0]

    def sym(model: ActuatorModel) -> tuple[ActuatorModel, np.ndarray]:
        return build(replace(model, gamma_fall=model.gamma_rise))

    ref = _refine(prob, start, ["gamma_rise", "dead_time"], [bounds["gamma"][0], bounds["dead"][0]],
                  [bounds["gamma"][1], bounds["dead"][1]], sym, 40)
    return sym(ref)[0]


def _fit_asymmetric(prob: _Problem, lin: ActuatorModel, bounds: dict[str, tuple[float, float]]) -> ActuatorModel:
    build = _linear_solver(prob)
    g = max(lin.gamma_rise, 0.01)
    mult = np.array([0.3, 0.5, 0.7, 1.0, 1.4, 2.0, 3.0])
    grid = [replace(lin, kind="asymmetric", gamma_rise=float(a * g), gamma_fall=float(b * g))
            for a in mult for b in mult]
    best = _grid_best(build, grid)
    ref = _refine(prob, best, ["gamma_rise", "gamma_fall", "dead_time"],
                  [bounds["gamma"][0]] * 2 + [bounds["dead"][0]], [bounds["gamma"][1]] * 2 + [bounds["dead"][1]],
                  build, 40)
    return build(ref)[0]


def _fit_saturating(prob: _Problem, lin: ActuatorModel, bounds: dict[str, tuple[float, float]]) -> ActuatorModel:
    build = _linear_solver(prob)
    # rates: the largest command step slewed in 0.1 to 20 s; each with a few time constants up to the
    # linear one (a linear fit stretches its time constant to follow a slewed step)
    big = max(float(np.max(np.abs(np.diff(p.u_c)), initial=0.0)) for p in prob.parts) or 1.0
    g = max(lin.gamma_rise, 0.01)
    # range limits: the command at which the linear model reaches the measured extremes of the output
    y_all = np.concatenate([p.y for p in prob.parts])
    lim = []
    if lin.gain != 0 and not lin.increments:
        ends = sorted(((float(np.min(y_all)) - lin.offset) / lin.gain, (float(np.max(y_all)) - lin.offset) / lin.gain))
        lim = [(ends[0], math.inf), (-math.inf, ends[1]), (ends[0], ends[1])]
    elif lin.gain != 0:
        p0 = prob.parts[0]
        ends = sorted((p0.u[0] + (float(np.min(y_all)) - p0.y_first) / lin.gain,
                       p0.u[0] + (float(np.max(y_all)) - p0.y_first) / lin.gain))
        lim = [(ends[0], math.inf), (-math.inf, ends[1]), (ends[0], ends[1])]
    # the best slewed point is refined (log rate, gamma, dead time) even where an unslewed one is better on the
    # grid: a rate limit's cost is sharp in the rate.  A linear fit stretches its time constant and dead
    # time to follow slewed steps, so both are searched below the linear fit's
    grid = [replace(lin, kind="saturating", rate=float(big / s), gamma_rise=float(a * g), gamma_fall=float(a * g),
                    dead_time=float(d * lin.dead_time))
            for s in np.geomspace(0.1, 20.0, 10) for a in (0.03, 0.2, 1.0) for d in (0.4, 0.7, 1.0)]
    lo_r, hi_r = big / 100.0, big / 0.02
    slewed = _refine_log_rate(prob, _grid_best(build, grid), bounds, build, lo_r, hi_r)
    cands = [slewed, replace(lin, kind="saturating")]
    cands += [replace(c, lower=a, upper=b) for c in cands[:2] for a, b in lim if a < prob.u_hi and b > prob.u_lo]
    best = _grid_best(build, cands)
    names, lo, hi = ["gamma_rise", "dead_time"], [bounds["gamma"][0], bounds["dead"][0]], \
        [bounds["gamma"][1], bounds["dead"][1]]
    span = prob.u_hi - prob.u_lo
    for n in ("lower", "upper"):
        if np.isfinite(getattr(best, n)):
            names.append(n)
            lo.append(prob.u_lo - span)
            hi.append(prob.u_hi + span)

    def sym(model: ActuatorModel) -> tuple[ActuatorModel, np.ndarray]:
        return build(replace(model, gamma_fall=model.gamma_rise))

    ref = _refine(prob, best, names, lo, hi, sym, 40)
    return sym(ref)[0]


def _refine_log_rate(prob: _Problem, model: ActuatorModel, bounds: dict[str, tuple[float, float]], build: Any,
                     lo_r: float, hi_r: float) -> ActuatorModel:
    """Refine (gamma, dead time, log rate) together."""
    x0 = np.array([model.gamma_rise, model.dead_time, math.log(min(max(model.rate, lo_r), hi_r))])
    lo = [bounds["gamma"][0], bounds["dead"][0], math.log(lo_r)]
    hi = [bounds["gamma"][1], bounds["dead"][1], math.log(hi_r)]
    x0 = np.clip(x0, lo, np.asarray(hi) - 1e-9)

    def make(x: np.ndarray) -> ActuatorModel:
        return replace(model, gamma_rise=float(x[0]), gamma_fall=float(x[0]), dead_time=float(x[1]),
                       rate=float(math.exp(x[2])))

    def resid(x: np.ndarray) -> np.ndarray:
        return build(make(x))[1]

    base = resid(x0)
    sol = least_squares(resid, x0, bounds=(lo, hi), method="trf", max_nfev=40, x_scale="jac", diff_step=1e-4)
    return build(make(sol.x))[0] if 2 * sol.cost <= float(base @ base) else model


def _fit_hammerstein(prob: _Problem, lin: ActuatorModel, bounds: dict[str, tuple[float, float]],
                     segments: int) -> ActuatorModel:
    u_fit = np.concatenate([p.u for p in prob.parts])
    knots = np.unique(np.quantile(u_fit, np.linspace(0.0, 1.0, segments + 1)))
    if knots.size < 3:
        raise NotIdentifiableError("hammerstein: the command takes fewer than three distinct levels; a static map "
                                   "needs more; record steps to several levels")
    sign = 1.0 if lin.gain >= 0 else -1.0

    def build(model: ActuatorModel) -> tuple[ActuatorModel, np.ndarray]:
        beta, r = prob.solve(prob.columns(model, knots), sign)
        slopes = beta[:-1]
        values = np.concatenate([[0.0], np.cumsum(slopes * np.diff(knots))])
        gain = float((values[-1] - values[0]) / (knots[-1] - knots[0]))
        return replace(model, knots=knots.copy(), values=values, gain=gain, offset=float(beta[-1])), r

    g = max(lin.gamma_rise, 0.01)
    grid = [replace(lin, kind="hammerstein", gamma_rise=float(a * g), gamma_fall=float(a * g))
            for a in (0.5, 0.7, 1.0, 1.4, 2.0)]
    best = _grid_best(build, grid)

    def sym(model: ActuatorModel) -> tuple[ActuatorModel, np.ndarray]:
        return build(replace(model, gamma_fall=model.gamma_rise))

    ref = _refine(prob, best, ["gamma_rise", "dead_time"], [bounds["gamma"][0], bounds["dead"][0]],
                  [bounds["gamma"][1], bounds["dead"][1]], sym, 30)
    return sym(ref)[0]


def fit_actuator_models(
    records: Sequence[tuple[Any, Any, Any, Any]],
    *,
    models: Sequence[str] | str = MODEL_KINDS,
    splits: Sequence[float] | None = None,
    increments: bool = False,
    initial: str = "command",
    gamma_grid: Any = None,
    dead_time_grid: Any = None,
    linear: ActuatorFit | None = None,
    min_improvement: float = 0.5,
    segments: int = 4,
) -> ActuatorModelSet:
    """Fit every candidate to every actuator, score each held-out, and choose one per actuator.

    Parameters
    ----------
    records
        ``(t (N_r,) [s], y (N_r, m) [output unit], t_u (N_u,) [s], u (N_u, m) [command unit])`` per
        record, as for :func:`~sysid.identify.actuator.fit_actuator_records` (NaN in ``y``: no sample).
    models
        Kinds among :data:`MODEL_KINDS` (or ``"all"``); ``linear`` is always fitted.
    splits : (R,) [s]
        Per record, the split time: samples at or before it are fitted, later ones held out
        (``inf``: all fitted; ``-inf``: a whole record held out).  Default: all fitted.
    increments
        Predict each record as a change from its first measured output (a shared bias instead
        of a shared offset); see the module notes.
    initial
        ``"command"``: each record starts at rest at its first command; ``"output"``: at its
        first measured output, in command units (a servo).
    gamma_grid, dead_time_grid : (G,), (T,) [s]
        Grids of the linear fit (:func:`~sysid.identify.actuator.fit_actuator_records` defaults).
    linear
        That linear fit on the fitted part, when already done (its columns in actuator order).
    min_improvement : [percentage points]
        How much a nonlinear candidate's held-out fit must exceed the linear one's to be chosen.
    segments
        Pieces of the Hammerstein map.

    Returns
    -------
    ActuatorModelSet

    Raises
    ------
    NotIdentifiableError
        An actuator with no fitted sample or a constant command (from the linear fit).
    """
    kinds = parse_model_kinds(models) if isinstance(models, str) else parse_model_kinds(list(models))
    if initial not in ("command", "output"):
        raise ParameterError(f"initial {initial!r}: expected 'command' (at rest at the first command) or 'output' "
                             "(at rest at the first measured output, a servo)")
    if not 2 <= segments <= 12:
        raise ParameterError(f"segments: expected 2 to 12 pieces of the Hammerstein map, got {segments}")
    recs, sp = _prepare(records, splits)
    m = recs[0][3].shape[1]
    fit_recs = [(t[t <= s], y[t <= s], t_u, u) for (t, y, t_u, u), s in zip(recs, sp)]
    fit_recs = [r for r in fit_recs if r[0].size > 0]
    if not fit_recs:
        raise DataError("splits: every record is held out; keep at least one record's first part for fitting")
    _simulate(np.zeros(1), np.zeros(1), np.zeros(1), 0.0, 0.1, 0.1, math.inf, np.empty(1))  # load the kernel first
    t_lin = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the grid-edge warning is for the caller of the linear fit
        lin_fit = linear if linear is not None else fit_actuator_records(
            fit_recs, gamma_grid=gamma_grid, dead_time_grid=dead_time_grid, offset=True)
    t_lin = time.perf_counter() - t_lin
    if lin_fit.gain.size != m:
        raise ShapeError(f"linear: {lin_fit.gain.size} actuators, the records have {m}")
    g_hi = 1.5 * float(np.max(lin_fit.gamma_grid)) + 1e-3 if lin_fit.gamma_grid.size else 1.0
    d_hi = float(np.max(lin_fit.dead_time_grid)) + 0.05 if lin_fit.dead_time_grid.size else 1.0
    bounds = {"gamma": (0.0, max(g_hi, 3.0 * float(np.max(lin_fit.gamma)) + 1e-3)),
              "dead": (0.0, max(d_hi, float(np.max(lin_fit.dead_time)) + 0.05))}
    cands, chosen = [], []
    for j in range(m):
        parts = _parts(recs, sp, j)
        if not parts or not any(p.fit.any() for p in parts):
            raise NotIdentifiableError(f"actuator {j}: no fitted sample of its output; record it or move the split")
        prob = _Problem(parts, increments, initial)
        lin = ActuatorModel("linear", float(lin_fit.gain[j]), float(lin_fit.gamma[j]), float(lin_fit.gamma[j]),
                            float(lin_fit.dead_time[j]), float(lin_fit.offset[j]), increments=increments,
                            initial=initial)
        t0 = time.perf_counter() - t_lin / m
        lin = _fit_linear(prob, lin, bounds, refit=increments or initial != "command")
        out = {"linear": _score(prob, lin, t0)}
        for kind in kinds[1:]:
            t0 = time.perf_counter()
            if kind == "asymmetric":
                mdl = _fit_asymmetric(prob, lin, bounds)
            elif kind == "saturating":
                mdl = _fit_saturating(prob, lin, bounds)
            else:
                mdl = _fit_hammerstein(prob, lin, bounds, segments)
            out[kind] = _score(prob, mdl, t0)
        cands.append(out)
        chosen.append(_choose(out, min_improvement))
    return ActuatorModelSet(tuple(cands), tuple(chosen), lin_fit, tuple(sp), float(min_improvement))


def _choose(cands: dict[str, ActuatorCandidate], min_improvement: float) -> str:
    """The best held-out fit; a nonlinear kind only ``min_improvement`` points above the linear one."""
    base = cands["linear"].held_out_fit_percent
    if not np.isfinite(base):
        return "linear"
    best, score = "linear", base + min_improvement
    for kind, c in cands.items():
        if kind != "linear" and np.isfinite(c.held_out_fit_percent) and c.held_out_fit_percent > score:
            best, score = kind, c.held_out_fit_percent
    return best

"""Identification of a spatial PCC arm (000's ``q = (dx, dy, dL)`` per segment) from recorded motion.

The dynamics of :class:`~sysid.model.spatial.SpatialPCC` with chamber pressures (or bending
moments) ``e_j = gain_j x_j``,

    ``B(q) q'' + C(q, q') q' + G(q) + K q + D q' = sum_j gain_j A_j x_j + sum_l J_l(q)^T f_l``,

``K = diag(k_b/d^2, k_b/d^2, k_e)`` and ``D = diag(beta_b/d^2, beta_b/d^2, beta_e)`` per segment
(000, "full rank and linear impedance"), ``A_j`` the constant column of chamber ``j`` (pressure x
area along the elongation, x lever as bending) and ``x_j`` the command ``u_j`` delayed by a dead time
and filtered by ``1/(gamma_j s + 1)^2``, are *linear* in ``k_b, k_e, beta_b, beta_e`` (per segment)
and the gains once the ``gamma_j`` and the dead time are fixed (001 §IV-B does the same for the
planar arm).  :func:`identify_spatial_arm` follows the planar :class:`~sysid.identify.arm.ArmIdentifier`:

1. **Filtered equation error.**  Every term passes through ``H(s) = 1/(lambda s + 1)^2``
   (:class:`~sysid.identify.regression.EquationFilter`); the inertial terms go through the momentum
   ``p = B(q) q'``: ``H[B q'' + C q'] = (s H)[p] - H[c]``, ``c_l = 1/2 q'^T (dB/dq_l) q'`` (because
   ``dB/dt - 2 C`` is skew), and ``H[D q'] = D (s H)[q]``, so no ``q''`` is needed; ``q'`` comes
   from a Savitzky-Golay smoother (:class:`~sysid.identify.regression.SavitzkyGolay`) unless the
   experiment carries ``qd``.  With exact ``q, q'`` the filtered equations hold exactly (up to the
   first-order-hold discretisation of ``H``).  The target is the known part
   ``-(sH[p] - H[c] + H[G] - H[J^T f])``; the columns are ``H[q]`` and ``(sH)[q]`` (per segment,
   bending rows scaled by ``1/d^2``) and ``-A_j H[x_j]``.
2. **Grid.**  The actuator columns for every candidate ``gamma`` and dead time are built once
   (:func:`sysid.identify.actuator.filter_bank`) with one Gram matrix of all columns; a grid point's
   least-squares residual is then a small solve.  ``gamma_mode="segment"`` searches one gamma per
   segment exhaustively (``G^n`` points per dead time), ``"shared"`` one for all chambers,
   ``"chamber"`` (default) refines each chamber's own gamma from the best per-segment point by
   block sweeps (the chambers of one segment over every combination of their gammas, ``G^3``
   points, the other segments and the dead time held, segment by segment and then the dead
   time, until none moves: a segment's chambers share its rows and trade their gammas against
   each other and the damping, which single-chamber moves cannot follow), or exhaustively where
   ``G^m T`` stays within ``max_grid_points``.
3. **Positivity.**  Points are visited in increasing unconstrained cost; where the plain solution
   has a negative stiffness, damping or gain the non-negative problem is solved
   (:class:`~sysid.identify.regression.PositiveLS`, ``nnls``) until no unvisited point can beat
   the best constrained cost (branch and bound, as the planar path).  The gammas then leave the
   grid by variable projection of the equation error (:func:`refine_equation_error`).
4. **Output error.**  :func:`scipy.optimize.least_squares` (trf, bounded) fits the simulated ``q``
   (:func:`sysid.simulate.spatial.simulate_spatial`, each record from the model's own rest state
   under its first command and loads) to the measured one over the log stiffness, damping, gains and
   gammas and the dead time (when the grid has more than one).  Jacobian columns are forward
   differences; the runs that share the nominal rest state (damping, gamma and dead-time columns)
   go through :func:`~sysid.simulate.spatial.simulate_spatial_batch` together, the others on the
   same threads with their own rest state.  The simulations run at ``rtol = 1e-4`` by default:
   ``benchmarks/fit_spatial.py`` prints their ``q`` error against ``rtol = 1e-8`` (measured
   3-5e-7 m over 6 s, 0.002 of the mocap noise's standard deviation) and, with ``--rtol-check``,
   how far a refit at ``rtol = 1e-6`` moves the estimates (at most 0.3 of their standard errors).
   Residuals are weighted by ``1 / noise std`` per coordinate (``weighting="noise"``).
5. **Intervals** from the output-error Jacobian with the HAC sandwich covariance and the mismatch
   diagnosis (whiteness, noise level, record agreement) of :mod:`sysid.identify.mismatch`.

Absolute scale
--------------
Stiffness, damping and gains enter the equations together: multiplied by one factor they leave
``K q + D q' - sum gain_j A_j x_j`` scaled, which only the known terms (inertia, gravity, known
loads) break.  On a hanging arm (gravity along the straight arm) the known masses under gravity
fix it: the elongation rows carry the constant weight ``-m g`` that ``k_e dL`` must balance beside
the pressure force, and the bending rows the gravity stiffness ``~ m g L`` that adds to ``k_b``
with a known value.  It fails where gravity does no work along the motion, e.g. an arm moving in a
horizontal plane (supported, or bending about axes gravity does not load) without known loads:
only the inertial terms then fix the scale, weakly (their share of the generalised force is small
below the arm's resonances), and the fit drifts along the common scale (wide intervals, say it).
Give a known load (``loads``) or known masses in motion to fix it.

Scope: chamber and bending-moment actuation (a constant actuation matrix).  Geometry (lengths,
chamber distance, chamber radius, angle and area), masses, mass model and gravity come from the
prior and are not identified.  The output-error side (simulations, rest states, Jacobians) is in
:mod:`sysid.identify.spatial_output`.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.signal import lfilter, lfilter_zi

from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError
from sysid.identify import mismatch as mism
from sysid.identify.actuator import filter_bank
from sysid.identify.experiment import Experiment
from sysid.identify.identifiability import z_value
from sysid.identify.regression import EquationFilter, PositiveLS, Prepared, SavitzkyGolay, prepare
from sysid.identify.spatial_output import (
    SpatialLayout,
    SpatialOutputError,
    check_loads,
    loads_from_experiment,
)
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams
from sysid.simulate.spatial import KnownLoad

__all__ = [
    "DEFAULT_GAMMA_GRID",
    "SpatialFitResult",
    "SpatialFitSettings",
    "identify_spatial_arm",
    "spatial_fit_percent",
]

DEFAULT_GAMMA_GRID = tuple(float(v) for v in np.round(np.geomspace(0.02, 0.2, 19), 5))
"""Candidate double-pole time constants [s]: 19 values from 20 to 200 ms, 13.6 % apart (pneumatic
chambers); a coarser grid biases the equation error's start by several per cent."""

_MAX_SWEEPS = 6  # block sweeps over the segments' gammas (they stop when none moves: 2-3 on the tests)
_MAX_BB_VISITS = 200  # branch-and-bound visits of the positivity step
_CHUNK = 4096  # grid points per batched solve


# --------------------------------------------------------------------------- settings and result
@dataclass(frozen=True)
class SpatialFitSettings:
    """Options of :func:`identify_spatial_arm`.

    Parameters
    ----------
    gamma_grid : (G,) [s]
        Candidate time constants of the chambers' double pole (:data:`DEFAULT_GAMMA_GRID`).
    gamma_mode
        ``"chamber"`` (one gamma per chamber), ``"segment"`` (one per segment, shared by its
        chambers) or ``"shared"`` (one for all); fitted and refined the same way.
    dead_time_grid : (T,) [s]
        Candidate dead times, one common to all chambers; a single value is held (not refined).
    max_grid_points
        ``gamma_mode="chamber"`` searches exhaustively where ``G^m T`` is at most this, else by
        block sweeps over the segments from the best per-segment point.
    output_error
        Refine by output error (simulation) and take the intervals from it; without it the
        equation-error optimum is returned with its (equation-error) sandwich intervals.
    rtol, atol
        Tolerances of the output-error simulations (relative; absolute on ``q`` [m] and ``q'``
        [m/s]; ``atol=None``: ``1e-2 rtol`` m).
    max_nfev
        Least-squares iterations of the output-error refinement.
    stop_sigma
        The refinement stops once the Gauss-Newton step left is below this many (classic)
        standard errors in every coordinate.
    diff_step
        Forward-difference step of the Jacobian in the fit coordinates (log for the positive ones,
        seconds for the dead time).
    gamma_bounds : (low, high) [s]
        Refinement bounds of the gammas; default ``(1e-3, 2 max(gamma_grid))``.
    refine_gamma
        Move the gammas off the grid by variable projection of the equation error
        (:func:`refine_equation_error`) before the output error starts.
    weighting
        ``"noise"``: output-error residuals weighted by ``1 / noise std`` per coordinate (from
        ``source["measurement_var"]``, else from the start's residuals), so that bending and
        elongation coordinates with different mocap noise count by their information; ``"none"``.
    jacobian_every
        Accepted integrator steps between Jacobian refreshes of the simulations (see
        :func:`~sysid.simulate.spatial.simulate_spatial`; pays at the loose default ``rtol``).
    smoother
        Estimator of ``q'`` for experiments without ``qd`` (default ``SavitzkyGolay(0.15 s, 3)``).
    equation_filter
        The low-pass on the equation of motion (default ``EquationFilter(0.1 s)``).
    level
        Confidence level of the intervals (the result's ``interval95`` is at this level, 0.95 by
        default).
    n_workers
        Threads for the simulations (None: the CPU count).
    n_bootstrap
        Resamples over experiments (with replacement, each refitted by output error from the
        estimate) for bootstrap intervals in ``SpatialFitResult.bootstrap95``; 0: none.
    seed
        Seed of the bootstrap resampling.
    """

    gamma_grid: tuple[float, ...] = DEFAULT_GAMMA_GRID
    gamma_mode: Literal["chamber", "segment", "shared"] = "chamber"
    dead_time_grid: tuple[float, ...] = (0.0,)
    max_grid_points: int = 200_000
    output_error: bool = True
    rtol: float = 1e-4
    atol: float | None = None
    max_nfev: int = 15
    stop_sigma: float = 0.05
    diff_step: float = 1e-3
    gamma_bounds: tuple[float, float] | None = None
    refine_gamma: bool = True
    weighting: Literal["noise", "none"] = "noise"
    jacobian_every: int = 4
    smoother: SavitzkyGolay = field(default_factory=SavitzkyGolay)
    equation_filter: EquationFilter = field(default_factory=EquationFilter)
    level: float = 0.95
    n_workers: int | None = None
    n_bootstrap: int = 0
    seed: int | None = 0

    def __post_init__(self) -> None:
        g = np.atleast_1d(np.asarray(self.gamma_grid, dtype=np.float64))
        if g.ndim != 1 or g.size < 1 or not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ParameterError(f"gamma_grid: expected one or more finite time constants >= 0 [s], got "
                                 f"{self.gamma_grid!r}")
        tau = np.atleast_1d(np.asarray(self.dead_time_grid, dtype=np.float64))
        if tau.ndim != 1 or tau.size < 1 or not np.all(np.isfinite(tau)) or np.any(tau < 0):
            raise ParameterError(f"dead_time_grid: expected one or more finite dead times >= 0 [s], got "
                                 f"{self.dead_time_grid!r}")
        object.__setattr__(self, "gamma_grid", tuple(float(v) for v in g))
        object.__setattr__(self, "dead_time_grid", tuple(float(v) for v in tau))
        if self.gamma_mode not in ("chamber", "segment", "shared"):
            raise ParameterError(f"gamma_mode: expected 'chamber', 'segment' or 'shared', got {self.gamma_mode!r}")
        if not (math.isfinite(self.rtol) and 1e-12 <= self.rtol < 0.1):
            raise ParameterError(f"rtol: expected 1e-12 <= rtol < 0.1, got {self.rtol!r}")
        if self.atol is not None and not (math.isfinite(self.atol) and self.atol > 0):
            raise ParameterError(f"atol: expected None or > 0 [m], got {self.atol!r}")
        for name in ("max_nfev", "max_grid_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ParameterError(f"{name}: expected an integer >= 1, got {v!r}")
        if isinstance(self.n_bootstrap, bool) or not isinstance(self.n_bootstrap, (int, np.integer)) \
                or self.n_bootstrap < 0:
            raise ParameterError(f"n_bootstrap: expected an integer >= 0, got {self.n_bootstrap!r}")
        if not (math.isfinite(self.diff_step) and 0 < self.diff_step < 0.1):
            raise ParameterError(f"diff_step: expected 0 < diff_step < 0.1, got {self.diff_step!r}")
        if not (math.isfinite(self.stop_sigma) and self.stop_sigma >= 0):
            raise ParameterError(f"stop_sigma: expected >= 0 standard errors (0: scipy's own tests), got "
                                 f"{self.stop_sigma!r}")
        if not (0 < self.level < 1):
            raise ParameterError(f"level: expected a confidence level in (0, 1), got {self.level!r}")
        if self.weighting not in ("noise", "none"):
            raise ParameterError(f"weighting: expected 'noise' or 'none', got {self.weighting!r}")
        if isinstance(self.jacobian_every, bool) or not isinstance(self.jacobian_every, (int, np.integer)) \
                or self.jacobian_every < 1:
            raise ParameterError(f"jacobian_every: expected an integer >= 1, got {self.jacobian_every!r}")
        if self.gamma_bounds is not None:
            lo, hi = (float(v) for v in self.gamma_bounds)
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ParameterError(f"gamma_bounds: expected 0 < low < high [s], got {self.gamma_bounds!r}")
        if not isinstance(self.smoother, SavitzkyGolay) or not isinstance(self.equation_filter, EquationFilter):
            raise ParameterError("smoother, equation_filter: expected a SavitzkyGolay and an EquationFilter")

    @property
    def sim_atol(self) -> float:
        """Absolute tolerance of the simulations [m, m/s]."""
        return float(self.atol) if self.atol is not None else 1e-2 * float(self.rtol)


@dataclass(frozen=True, eq=False)
class SpatialFitResult:
    """What :func:`identify_spatial_arm` found.

    Attributes
    ----------
    params : SpatialArmParams
        The fitted arm (geometry, masses and gravity from the prior).
    free : tuple of str
        Names of the fitted entries: ``"bending_stiffness[i]"`` [N m/rad],
        ``"elongation_stiffness[i]"`` [N/m], ``"bending_damping[i]"`` [N m s/rad],
        ``"elongation_damping[i]"`` [N s/m], ``"gain[j]"`` [Pa (or N m) per command unit],
        ``"gamma[j]"`` [s] (``"gamma_segment[i]"`` / ``"gamma"`` for shared modes) and ``"dead_time"``
        [s] when it is fitted.
    estimate : (P,)
        Their values.
    interval95 : (P, 2)
        Lower and upper bounds at ``settings.level`` (HAC sandwich covariance; log scale for the
        positive entries).  NaN where not estimated (the grid's gammas without output error).
    fit_percent : (3n,)
        In-sample fit [%] per coordinate on the fitting experiments (a fresh simulation from rest,
        pooled over the experiments); NaN without output error unless computed.
    mismatch : bool
        The mismatch diagnosis (:func:`sysid.identify.mismatch.mismatch_diagnosis`): true when the
        residuals are not white, exceed the measurement noise or the records disagree.
    mismatch_reasons : tuple of str
        One line per failed check.
    equation_error_params : SpatialArmParams
        The grid's estimate (the start of the output error).
    grid : dict
        ``gamma_s`` (per chamber), ``dead_time_s``, ``cost``, ``points`` (evaluated), ``seconds``.
    diagnostics : dict
        Equation-error and output-error figures, the HAC bandwidth, the mismatch figures,
        ``output_rms_m``, ``simulations``.
    bootstrap95 : (P, 2) or None
        Percentile bootstrap intervals over experiments (``settings.n_bootstrap > 0``).
    settings : SpatialFitSettings
    """

    params: SpatialArmParams
    free: tuple[str, ...]
    estimate: np.ndarray
    interval95: np.ndarray
    fit_percent: np.ndarray
    mismatch: bool
    mismatch_reasons: tuple[str, ...]
    equation_error_params: SpatialArmParams | None = None
    grid: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    bootstrap95: np.ndarray | None = None
    settings: SpatialFitSettings | None = None

    def __post_init__(self) -> None:
        est = np.asarray(self.estimate, dtype=np.float64).copy()
        iv = np.asarray(self.interval95, dtype=np.float64).copy()
        if est.shape != (len(self.free),) or iv.shape != (len(self.free), 2):
            raise ShapeError(f"SpatialFitResult: estimate ({len(self.free)},) and interval95 ({len(self.free)}, 2) "
                             f"expected, got {est.shape} and {iv.shape}")
        for a in (est, iv):
            a.setflags(write=False)
        object.__setattr__(self, "estimate", est)
        object.__setattr__(self, "interval95", iv)
        fp = np.asarray(self.fit_percent, dtype=np.float64).copy()
        fp.setflags(write=False)
        object.__setattr__(self, "fit_percent", fp)
        object.__setattr__(self, "mismatch_reasons", tuple(str(r) for r in self.mismatch_reasons))

    def value(self, name: str) -> float:
        """The estimate of one entry by name (e.g. ``"gain[2]"``)."""
        try:
            return float(self.estimate[self.free.index(name)])
        except ValueError:
            raise ParameterError(f"{name!r} is not a fitted entry; choose one of {', '.join(self.free)}") from None

    def summary_lines(self) -> list[str]:
        """Human-readable lines: each entry with its interval, the fit per coordinate, the diagnosis."""
        level = 100 * (self.settings.level if self.settings is not None else 0.95)
        lines = [f"spatial arm {self.params.name!r}: {self.params.n_segments} segments, "
                 f"{self.params.n_actuators} actuators, {len(self.free)} fitted entries"]
        width = max(len(nm) for nm in self.free)
        for nm, v, (lo, hi) in zip(self.free, self.estimate, self.interval95):
            unit = _unit(nm, self.params)
            iv = "(not estimated)" if not (np.isfinite(lo) and np.isfinite(hi)) else f"[{lo:.5g}, {hi:.5g}]"
            lines.append(f"  {nm:<{width}} = {v:.5g} {unit}  {level:g} % {iv}")
        if np.any(np.isfinite(self.fit_percent)):
            fp = ", ".join(f"{v:.1f}" for v in self.fit_percent)
            lines.append(f"in-sample fit per coordinate (dx, dy, dL per segment) [%]: {fp}")
        if self.mismatch:
            lines.append("model mismatch: the intervals are not to be trusted")
            lines.extend(f"  - {r}" for r in self.mismatch_reasons)
        else:
            lines.append("no model mismatch found" + (f" ({'; '.join(self.mismatch_reasons)})"
                                                      if self.mismatch_reasons else ""))
        return lines


def _unit(name: str, params: SpatialArmParams) -> str:
    fam = name.split("[")[0]
    act = {"chamber": "Pa", "segment_torque": "N m", "tendon": "N"}[params.actuation.kind]
    return {"bending_stiffness": "N m/rad", "elongation_stiffness": "N/m", "bending_damping": "N m s/rad",
            "elongation_damping": "N s/m", "gain": f"{act}/{params.actuation.command_unit}",
            "gamma": "s", "gamma_segment": "s", "dead_time": "s"}.get(fam, "")


# --------------------------------------------------------------------------- input checks
def _check_prior(prior: Any) -> SpatialArmParams:
    if not isinstance(prior, SpatialArmParams):
        raise ParameterError(
            f"prior: expected a SpatialArmParams (a spatial arm, q = (dx, dy, dL) per segment), got "
            f"{type(prior).__name__}; planar ArmParams go to sysid.identify.arm.ArmIdentifier, or wrap them "
            "with SpatialArmParams.from_planar")
    if prior.actuation.kind == "tendon":
        raise ParameterError("prior: tendon actuation is not identified by the spatial fit (its actuation matrix "
                             "depends on q and slack tendons switch off); use chambers or segment_torque")
    if np.any(prior.masses <= 0):
        raise ParameterError("prior.masses: every segment needs a positive mass [kg] for the simulations "
                             "(B(q) must be invertible); give the segments' masses")
    return prior


def _check_experiments(experiments: Sequence[Experiment], prior: SpatialArmParams) -> list[Experiment]:
    exps = list(experiments) if not isinstance(experiments, Experiment) else [experiments]
    if not exps:
        raise DataError("experiments: none given; pass one or more Experiment records")
    nq, m = prior.n_q, prior.n_actuators
    for e in exps:
        if not isinstance(e, Experiment):
            raise ParameterError(f"experiments: expected Experiment objects, got {type(e).__name__}")
        if e.q.shape[1] != nq:
            raise ShapeError(f"experiment {e.name!r}: q has {e.q.shape[1]} columns, the {prior.n_segments}-segment "
                             f"spatial arm needs {nq} (dx, dy, dL per segment) [m]")
        if e.u.shape[1] != m:
            raise ShapeError(f"experiment {e.name!r}: u has {e.u.shape[1]} columns, the prior has {m} actuators; "
                             "pass one command column per chamber, in the prior's order")
    return exps


def _check_excitation(exps: Sequence[Experiment], prior: SpatialArmParams) -> None:
    m = prior.n_actuators
    n_samples = sum(e.n_samples for e in exps)
    p = 4 * prior.n_segments + 2 * m
    if n_samples * prior.n_q < 20 * p:
        raise NotIdentifiableError(
            f"too little data: {n_samples} samples x {prior.n_q} coordinates for {p} parameters; record longer "
            "(at least 20 equations per parameter)")
    moved = np.zeros(m, bool)
    for e in exps:
        moved |= np.ptp(e.u, axis=0) > 0
    if not np.all(moved):
        bad = [int(j) for j in np.flatnonzero(~moved)]
        raise NotIdentifiableError(
            f"too little excitation: the command of actuator(s) {bad} never changes in any experiment, so its gain "
            "and time constant cannot be separated from gravity and stiffness; add steps or random pressures on it")


# --------------------------------------------------------------------------- equation error
@functools.lru_cache(maxsize=64)
def _coefficients(equation_filter: EquationFilter, dt: float) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """``H`` and ``s H`` discretised for the step ``dt`` [s], computed once per filter and step."""
    return equation_filter.coefficients(dt)


def _hfilter(ba: tuple[np.ndarray, np.ndarray], x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Causal filtering along ``axis``, from steady state at the first sample (the experiment at rest)."""
    b, a = ba
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    zi = lfilter_zi(b, a).reshape((-1,) + (1,) * (x.ndim - 1)) * x[:1]
    y, _ = lfilter(b, a, x, axis=0, zi=zi)
    return np.moveaxis(y, 0, axis)


def linear_names(n_segments: int, n_actuators: int) -> list[str]:
    """Names of the linear parameters, in the order of the regressor's columns."""
    names = [f"{fam}[{i}]" for fam in ("bending_stiffness", "elongation_stiffness", "bending_damping",
                                       "elongation_damping") for i in range(n_segments)]
    return names + [f"gain[{j}]" for j in range(n_actuators)]


@dataclass(frozen=True, eq=False)
class SpatialRegressor:
    """The filtered equation-error problem ``min ||F th_f + X(gamma, tau) th_g - y||``.

    Attributes
    ----------
    F : (R, 4n)
        Stiffness and damping columns, rows time-major per record (``3n`` per sample) [m, m/s].
    X : (m, T, G, R)
        Chamber columns ``-A_j H[x_j]`` for every dead time and gamma [N per command unit].
    y : (R,)
        Known terms [N].
    blocks : list of int
        Rows per record.
    gammas : (G,) [s], dead_times : (T,) [s]
    """

    F: np.ndarray
    X: np.ndarray
    y: np.ndarray
    blocks: list[int]
    gammas: np.ndarray
    dead_times: np.ndarray


def _generalised_loads(model: SpatialPCC, q: np.ndarray, t: np.ndarray, loads: Sequence[KnownLoad]) -> np.ndarray:
    """``sum_l J_l(q)^T f_l(t)`` ``(M, 3n)`` [N], each load held from its samples."""
    out = np.zeros_like(q)
    for ld in loads:
        k = np.searchsorted(ld.t, t, side="right") - 1
        f = np.where((k >= 0)[:, None], ld.force[np.maximum(k, 0)], 0.0)
        out += model.external_force(q, f, ld.segment, ld.s)
    return out


def build_spatial_regressor(prior: SpatialArmParams, prepared: Sequence[Prepared],
                            loads: Sequence[Sequence[KnownLoad]], gammas: np.ndarray, dead_times: np.ndarray,
                            equation_filter: EquationFilter) -> SpatialRegressor:
    """Assemble the filtered equation error of every record for every grid option (module notes, step 1).

    Parameters
    ----------
    prior
        Geometry, masses, gravity, actuation layout.
    prepared
        Smoothed records (:func:`sysid.identify.regression.prepare`).
    loads
        Known loads per record.
    gammas : (G,) [s], dead_times : (T,) [s]
        The grid.
    equation_filter
        ``H``.

    Returns
    -------
    SpatialRegressor
    """
    model = SpatialPCC(prior)
    n, m, nq = prior.n_segments, prior.n_actuators, prior.n_q
    d2 = np.asarray(prior.chamber_distance) ** 2
    amat = model.actuation_matrix(np.zeros(nq))  # (3n, m), constant for chambers and moments
    f_rows, y_rows, blocks = [], [], []
    for p, lds in zip(prepared, loads):
        dt = float(p.t_eq[1] - p.t_eq[0])
        h, sh = _coefficients(equation_filter, dt)
        r = p.rows
        hq, shq = _hfilter(h, p.q_raw), _hfilter(sh, p.q_raw)
        cols = []
        for v in (hq, shq):  # stiffness, then damping
            for fam_rows in ("bend", "elong"):
                for i in range(n):
                    c = np.zeros_like(v)
                    if fam_rows == "bend":
                        c[:, 3 * i: 3 * i + 2] = v[:, 3 * i: 3 * i + 2] / d2[i]
                    else:
                        c[:, 3 * i + 2] = v[:, 3 * i + 2]
                    cols.append(c)
        qs, qd = p.q_s, p.qd_s
        mom = model.momentum(qs, qd)
        c_vel = 0.5 * np.einsum("nj,njkl,nk->nl", qd, model.inertia_derivative(qs), qd)
        known = _hfilter(sh, mom) + _hfilter(h, model.gravity(qs) - c_vel
                                             - _generalised_loads(model, qs, p.t_eq, lds))
        f_rows.append(np.stack([c[r].ravel() for c in cols], axis=1))
        y_rows.append(-known[r].ravel())
        blocks.append(int(r.sum()) * nq)
    xs = np.stack([actuator_columns(prepared, amat[:, j], j, gammas, dead_times, equation_filter)
                   for j in range(m)])
    return SpatialRegressor(F=np.concatenate(f_rows), X=xs, y=np.concatenate(y_rows),
                            blocks=blocks, gammas=np.asarray(gammas), dead_times=np.asarray(dead_times))


def actuator_columns(prepared: Sequence[Prepared], a_j: np.ndarray, j: int, gammas: np.ndarray,
                     dead_times: np.ndarray, equation_filter: EquationFilter) -> np.ndarray:
    """Equation-error columns ``-A_j H[x_j]`` of actuator ``j`` for every dead time and gamma.

    Parameters
    ----------
    prepared
        Smoothed records.
    a_j : (3n,)
        The actuator's column of the (constant) actuation matrix [N per unit effort].
    j
        Actuator index (its command column).
    gammas : (G,) [s], dead_times : (T,) [s]
        Options.
    equation_filter
        ``H``.

    Returns
    -------
    (T, G, R)
        Rows as in :class:`SpatialRegressor`.
    """
    out = []
    for p in prepared:
        h, _ = _coefficients(equation_filter, float(p.t_eq[1] - p.t_eq[0]))
        bank = _hfilter(h, filter_bank(p.t_eq, p.t_u, p.u[:, j], gammas, dead_times), 2)  # (T, G, M)
        out.append(-(bank[:, :, p.rows, None] * a_j).reshape(len(dead_times), len(gammas), -1))
    return np.concatenate(out, axis=-1)


def refine_equation_error(prior: SpatialArmParams, prepared: Sequence[Prepared], reg: SpatialRegressor,
                          gamma0: np.ndarray, tau0: float, mode: str, gamma_bounds: tuple[float, float],
                          equation_filter: EquationFilter) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Off-grid gammas by variable projection of the equation error from the grid's point.

    The linear parameters are eliminated (least squares at every ``gamma``), and
    :func:`scipy.optimize.least_squares` moves ``log gamma`` (per chamber, per segment or shared, as
    ``mode``) on the projected residual.  Each evaluation rebuilds the chamber columns for one
    gamma each (:func:`actuator_columns`): a few milliseconds.  The grid's spacing (13 % between
    neighbours by default) otherwise leaves a bias of several per cent in stiffness and gains.

    Returns
    -------
    gamma : (m,) [s], theta : (4n + m,), cost [N^2], phi : (R, 4n + m)
    """
    from scipy.optimize import least_squares

    model = SpatialPCC(prior)
    amat = model.actuation_matrix(np.zeros(prior.n_q))
    m = prior.n_actuators
    seg = np.asarray(prior.actuation.segment) - 1
    tau = np.array([tau0])

    def expand(z: np.ndarray) -> np.ndarray:
        g = np.exp(z)
        if mode == "chamber":
            return g
        if mode == "segment":
            return g[seg]
        return np.full(m, g[0])

    def design(z: np.ndarray) -> np.ndarray:
        g = expand(z)
        x = np.stack([actuator_columns(prepared, amat[:, j], j, g[j:j + 1], tau, equation_filter)[0, 0]
                      for j in range(m)], axis=1)
        return np.concatenate([reg.F, x], axis=1)

    def resid(z: np.ndarray) -> np.ndarray:
        phi = design(z)
        th, *_ = np.linalg.lstsq(phi, reg.y, rcond=None)
        return phi @ th - reg.y

    g0 = np.clip(np.asarray(gamma0, dtype=np.float64), *gamma_bounds)
    if mode == "chamber":
        z0 = np.log(g0)
    elif mode == "segment":
        z0 = np.log([np.exp(np.mean(np.log(g0[seg == i]))) for i in range(prior.n_segments)])
    else:
        z0 = np.array([np.mean(np.log(g0))])
    lo, hi = math.log(gamma_bounds[0]), math.log(gamma_bounds[1])
    sol = least_squares(resid, z0, bounds=(np.full(z0.size, lo), np.full(z0.size, hi)), method="trf",
                        diff_step=1e-4, x_scale=1.0, max_nfev=50, xtol=1e-10, ftol=1e-12)
    phi = design(sol.x)
    th, *_ = np.linalg.lstsq(phi, reg.y, rcond=None)
    if np.any(th < 0):
        th, cost = PositiveLS(phi.shape[1], method="nnls").solve(phi, reg.y)
    else:
        r = phi @ th - reg.y
        cost = float(r @ r)
    return expand(sol.x), th, cost, phi


class _Grid:
    """Least-squares residuals of grid points from one Gram matrix of unit-norm columns."""

    def __init__(self, reg: SpatialRegressor) -> None:
        self.reg = reg
        m, T, G, R = reg.X.shape
        self.m, self.T, self.G, self.nf = m, T, G, reg.F.shape[1]
        Z = np.concatenate([reg.F.T, reg.X.reshape(m * T * G, R)], axis=0)  # (C, R)
        nrm = np.linalg.norm(Z, axis=1)
        self.scale = np.where(nrm > 0, nrm, 1.0)
        Zn = Z / self.scale[:, None]
        self.gram = Zn @ Zn.T
        self.b = Zn @ reg.y
        self.yy = float(reg.y @ reg.y)
        self.points = 0

    def columns(self, a: np.ndarray, gidx: np.ndarray) -> np.ndarray:
        """Column indices ``(K, 4n + m)`` of points with dead-time index ``a`` ``(K,)`` and gammas ``(K, m)``."""
        j = np.arange(self.m)
        act = self.nf + (j[None, :] * self.T + a[:, None]) * self.G + gidx
        fixed = np.broadcast_to(np.arange(self.nf), (a.size, self.nf))
        return np.concatenate([fixed, act], axis=1)

    def costs(self, a: np.ndarray, gidx: np.ndarray) -> np.ndarray:
        """Unconstrained residual sums of squares ``(K,)`` [N^2] of the points."""
        a = np.asarray(a, dtype=int)
        gidx = np.atleast_2d(np.asarray(gidx, dtype=int))
        out = np.empty(a.size)
        for s in range(0, a.size, _CHUNK):
            cols = self.columns(a[s:s + _CHUNK], gidx[s:s + _CHUNK])
            g = self.gram[cols[:, :, None], cols[:, None, :]]
            b = self.b[cols]
            p = cols.shape[1]
            g = g + 1e-12 * np.eye(p)  # ridge at round-off level: dependent columns give the min-norm cost
            try:
                z = np.linalg.solve(g, b[..., None])[..., 0]
            except np.linalg.LinAlgError:
                z = np.stack([np.linalg.lstsq(gk, bk, rcond=None)[0] for gk, bk in zip(g, b)])
            out[s:s + _CHUNK] = self.yy - np.einsum("kp,kp->k", b, z)
        self.points += a.size
        return np.maximum(out, 0.0)

    def design(self, a: int, gidx: np.ndarray) -> np.ndarray:
        """The regressor ``(R, 4n + m)`` of one point."""
        x = np.stack([self.reg.X[j, a, gidx[j]] for j in range(self.m)], axis=1)
        return np.concatenate([self.reg.F, x], axis=1)


def _expand(mode: str, prior: SpatialArmParams, g_axes: np.ndarray) -> np.ndarray:
    """Per-chamber gamma indices ``(K, m)`` from the mode's axes ``(K, k)``."""
    if mode == "shared":
        return np.repeat(g_axes[:, :1], prior.n_actuators, axis=1)
    seg = np.asarray(prior.actuation.segment) - 1
    return g_axes[:, seg]


def grid_search(grid: _Grid, prior: SpatialArmParams, settings: SpatialFitSettings,
                say: Callable[[str], None]) -> list[tuple[float, int, np.ndarray]]:
    """Grid points ``(cost, dead-time index, gamma indices (m,))`` in increasing unconstrained cost.

    Returns every point of the final stage's landscape, sorted (the branch and bound walks it).
    """
    T, G, m, n = grid.T, grid.G, grid.m, prior.n_segments
    mode = settings.gamma_mode
    if mode == "chamber" and G ** m * T <= settings.max_grid_points:
        axes = np.array(list(itertools.product(range(G), repeat=m)), dtype=int).reshape(-1, m)
        a = np.repeat(np.arange(T), axes.shape[0])
        gidx = np.tile(axes, (T, 1))
        cost = grid.costs(a, gidx)
        say(f"grid: every gamma per chamber, {cost.size} points")
        order = np.argsort(cost)
        return [(float(cost[k]), int(a[k]), gidx[k]) for k in order]
    k = 1 if mode == "shared" else n
    axes = np.array(list(itertools.product(range(G), repeat=k)), dtype=int).reshape(-1, k)
    a = np.repeat(np.arange(T), axes.shape[0])
    gidx = _expand("shared" if mode == "shared" else "segment", prior, np.tile(axes, (T, 1)))
    cost = grid.costs(a, gidx)
    say(f"grid: {'one gamma' if k == 1 else 'one gamma per segment'} x {T} dead time(s), {cost.size} points")
    order = np.argsort(cost)
    ranked = [(float(cost[i]), int(a[i]), gidx[i]) for i in order]
    if mode != "chamber":
        return ranked
    # block sweeps from the best per-segment point: each segment's chambers over every combination
    # of their gammas (they share rows, so their gammas trade against each other), the others held
    best_c, best_a, best_g = ranked[0][0], ranked[0][1], ranked[0][2].copy()
    seen: dict[tuple[int, ...], float] = {(best_a, *best_g.tolist()): best_c}
    seg = np.asarray(prior.actuation.segment) - 1
    for sweep in range(_MAX_SWEEPS):
        moved = False
        for i in range(n):
            mine = np.flatnonzero(seg == i)
            if mine.size == 0:
                continue
            combos = np.array(list(itertools.product(range(G), repeat=mine.size)), dtype=int)
            cand = np.tile(best_g, (combos.shape[0], 1))
            cand[:, mine] = combos
            c = grid.costs(np.full(cand.shape[0], best_a), cand)
            for gi, ci in zip(cand, c):
                seen[(best_a, *gi.tolist())] = float(ci)
            k_best = int(np.argmin(c))
            if c[k_best] < best_c * (1 - 1e-12) and not np.array_equal(cand[k_best], best_g):
                best_c, best_g = float(c[k_best]), cand[k_best].copy()
                moved = True
        # the dead time with the chambers' gammas held
        if T > 1:
            c = grid.costs(np.arange(T), np.tile(best_g, (T, 1)))
            for ai, ci in enumerate(c):
                seen[(ai, *best_g.tolist())] = float(ci)
            if c.min() < best_c * (1 - 1e-12) and int(np.argmin(c)) != best_a:
                best_c, best_a, moved = float(c.min()), int(np.argmin(c)), True
        if not moved:
            say(f"grid: per-chamber gammas by block sweeps over the segments, stopped after sweep {sweep + 1}")
            break
    pts = sorted(seen.items(), key=lambda kv: kv[1])
    return [(c, key[0], np.array(key[1:], dtype=int)) for key, c in pts]


def positive_point(grid: _Grid, ranked: list[tuple[float, int, np.ndarray]]
                   ) -> tuple[float, int, np.ndarray, np.ndarray, bool]:
    """Branch and bound over the ranked points: the best non-negative solution.

    Returns
    -------
    cost, dead-time index, gamma indices (m,), theta (4n + m,), constrained (bool)
    """
    best: tuple[float, int, np.ndarray, np.ndarray, bool] | None = None
    pls = PositiveLS(grid.nf + grid.m, method="nnls")
    for visit, (c_lb, a, g) in enumerate(ranked):
        if best is not None and (c_lb >= best[0] or visit >= _MAX_BB_VISITS):
            break
        phi = grid.design(a, g)
        theta, *_ = np.linalg.lstsq(phi, grid.reg.y, rcond=None)
        constrained = bool(np.any(theta < 0))
        if constrained:
            theta, cost = pls.solve(phi, grid.reg.y)
        else:
            r = phi @ theta - grid.reg.y
            cost = float(r @ r)
        if best is None or cost < best[0]:
            best = (cost, a, g, theta, constrained)
    if best is None:
        raise NotIdentifiableError("grid: no grid point to evaluate; give at least one gamma and dead time")
    return best


def params_from_linear(prior: SpatialArmParams, theta: np.ndarray, gamma: np.ndarray, dead_time: float
                       ) -> SpatialArmParams:
    """The arm with the linear parameters ``theta`` (order of :func:`linear_names`), gammas and dead time."""
    n, m = prior.n_segments, prior.n_actuators
    th = np.asarray(theta, dtype=np.float64)
    kb, ke, bb, be, gain = th[:n], th[n:2 * n], th[2 * n:3 * n], th[3 * n:4 * n], th[4 * n:4 * n + m]
    # zero stiffness (a constrained optimum at the bound) is not a valid arm: a tiny positive floor
    floor = 1e-9
    return prior.replace(bending_stiffness=np.maximum(kb, floor), elongation_stiffness=np.maximum(ke, floor),
                         bending_damping=np.maximum(bb, 0.0), elongation_damping=np.maximum(be, 0.0),
                         actuation_gain=gain, actuation_gamma=np.asarray(gamma, dtype=np.float64),
                         actuation_dead_time=np.full(m, float(dead_time)))


def _rank_check(phi: np.ndarray, names: list[str]) -> dict[str, Any]:
    scale = np.linalg.norm(phi, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, s, vt = np.linalg.svd(phi / scale, full_matrices=False)
    rel = s / s[0] if s.size and s[0] > 0 else np.zeros_like(s)
    if rel.size and rel[-1] < 1e-9:
        worst = np.argsort(-np.abs(vt[-1]))[:3]
        raise NotIdentifiableError(
            "too little excitation: the equation error cannot separate " + ", ".join(names[i] for i in worst)
            + f" (relative singular value {rel[-1]:.1e}); excite every chamber with steps and random pressures "
            "over the arm's bandwidth, or record longer")
    return {"relative_singular_values": rel.tolist(), "condition_number": float(1.0 / rel[-1])}


# --------------------------------------------------------------------------- the estimator
def _per_experiment_loads(exps: Sequence[Experiment], prior: SpatialArmParams,
                          loads: Sequence[Sequence[KnownLoad]] | None) -> list[list[KnownLoad]]:
    if loads is None:
        return [loads_from_experiment(e, prior) for e in exps]
    return check_loads(loads, len(exps), prior)


def identify_spatial_arm(
    experiments: Sequence[Experiment],
    prior: SpatialArmParams,
    *,
    settings: SpatialFitSettings | None = None,
    loads: Sequence[Sequence[KnownLoad]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> SpatialFitResult:
    """Identify stiffness, damping, gains, time constants (and a dead time) of a spatial arm.

    Parameters
    ----------
    experiments
        Records with ``t`` (N,) [s], ``u`` (N, m) commands and ``q`` (N, 3n) [m] (``qd`` optional);
        each starts at rest under its first command (the output error simulates from there).
        Dropped samples may be removed (the equation error bridges them by a spline).
    prior
        Geometry, masses, gravity and actuation layout (its stiffness, damping, gains and gammas
        are not used: the grid gives the start).
    settings
        :class:`SpatialFitSettings` (default ``SpatialFitSettings()``).
    loads
        Known point loads per experiment (:class:`~sysid.simulate.spatial.KnownLoad`); default:
        from each experiment's ``f_ext`` (3 columns) at ``f_ext_point = (segment, arc length [m])``.
    progress
        Called with one line per stage.

    Returns
    -------
    SpatialFitResult

    Raises
    ------
    ParameterError
        A prior that is not a spatial arm, tendon actuation, a mass of zero.
    ShapeError
        ``q`` without ``3n`` columns, ``u`` without ``m``, loads not one list per experiment.
    NotIdentifiableError
        A chamber never commanded, too few samples, or a rank-deficient equation error.
    """
    s = settings if settings is not None else SpatialFitSettings()
    if not isinstance(s, SpatialFitSettings):
        raise ParameterError(f"settings: expected a SpatialFitSettings, got {type(s).__name__}")
    prior = _check_prior(prior)
    exps = _check_experiments(experiments, prior)
    lds = _per_experiment_loads(exps, prior, loads)
    _check_excitation(exps, prior)

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    t_start = time.perf_counter()
    prepared = prepare(exps, s.smoother)
    gammas = np.asarray(s.gamma_grid)
    taus = np.asarray(s.dead_time_grid)
    reg = build_spatial_regressor(prior, prepared, lds, gammas, taus, s.equation_filter)
    grid = _Grid(reg)
    ranked = grid_search(grid, prior, s, say)
    cost, a, g, theta, constrained = positive_point(grid, ranked)
    names_lin = linear_names(prior.n_segments, prior.n_actuators)
    phi = grid.design(a, g)
    rank = _rank_check(phi, names_lin)
    gamma_vec = gammas[g]
    tau = float(taus[a])
    g_bounds = s.gamma_bounds or (1e-3, 2.0 * max(float(gammas.max()), 0.01))
    grid_info = {"gamma_s": gamma_vec.tolist(), "dead_time_s": tau, "cost": float(cost), "points": grid.points,
                 "constrained": constrained, "seconds": time.perf_counter() - t_start}
    say(f"grid: cost {cost:.4g} N^2 at gamma {np.round(gamma_vec, 4).tolist()} s, dead time {tau:g} s"
        + (" (non-negative solution)" if constrained else ""))
    if s.refine_gamma:
        g_ref, th_ref, c_ref, phi_ref = refine_equation_error(prior, prepared, reg, gamma_vec, tau, s.gamma_mode,
                                                              g_bounds, s.equation_filter)
        if c_ref <= cost:
            gamma_vec, theta, cost, phi = g_ref, th_ref, c_ref, phi_ref
            say(f"equation error: gammas off the grid {np.round(gamma_vec, 4).tolist()} s, cost {cost:.4g} N^2")
        grid_info["refined_gamma_s"] = gamma_vec.tolist()
        grid_info["refined_cost"] = float(cost)
    eq_params = params_from_linear(prior, theta, gamma_vec, tau)
    diag: dict[str, Any] = {"equation_error": {**rank, "rms_N": math.sqrt(cost / max(reg.y.size, 1)),
                                               "target_rms_N": math.sqrt(grid.yy / max(reg.y.size, 1))}}
    layout = SpatialLayout.for_settings(prior, s.gamma_mode, fit_dead_time=taus.size > 1, gamma_bounds=g_bounds,
                                        dead_time_bounds=(0.0, float(taus.max()) + (float(np.diff(taus).max())
                                                                                   if taus.size > 1 else 0.0)))
    weights, w_source = _weights(exps, prior, eq_params, lds, s)
    diag["weights_per_m"] = weights.tolist()
    diag["weights_from"] = w_source
    oe = SpatialOutputError(layout, exps, lds, rtol=s.rtol, atol=s.sim_atol, workers=s.n_workers,
                            diff_step=s.diff_step, weights=weights, jacobian_every=s.jacobian_every, progress=say)
    if not s.output_error:
        return _equation_error_result(eq_params, layout, oe, phi, theta, reg, grid_info, diag, s, exps)
    fit = oe.solve(eq_params, max_nfev=s.max_nfev, stop_sigma=s.stop_sigma)
    final = layout.unpack(fit["x"])
    classic, robust = mism.output_error_analyses(
        fit["x"], fit["jacobian"], fit["residual"], layout.names, log_mask=layout.log_mask(), blocks=oe.blocks,
        width=prior.n_q, level=s.level)
    z = z_value(s.level)
    sd = np.sqrt(np.maximum(np.diag(robust["cov"]), 0.0))
    lo, hi = fit["x"] - z * sd, fit["x"] + z * sd
    est = layout.natural(fit["x"])
    interval = np.stack([layout.natural(lo, clip=True), layout.natural(hi, clip=True)], axis=1)
    mdiag = mism.mismatch_diagnosis(fit["jacobian"], fit["residual"], oe.blocks, prior.n_q,
                                    sigma2=classic["sigma2"], noise_var=_weighted_noise(exps, weights),
                                    names=[e.name for e in exps])
    res = fit["residual"]
    fitp = oe.fit_percent(res)
    diag.update({"output_error": {"rms_m": float(math.sqrt(np.mean(res**2))), "nfev": fit["nfev"],
                                  "status": fit["status"], "simulations": oe.n_simulated,
                                  "hac": robust["diagnostics"].get("hac", {}),
                                  "classic_std": np.sqrt(np.maximum(np.diag(classic["cov"]), 0.0)).tolist(),
                                  "sandwich_std": sd.tolist()},
                 "mismatch": mdiag["mismatch"], "seconds": time.perf_counter() - t_start})
    boot = None
    if s.n_bootstrap:
        boot = _bootstrap(layout, exps, lds, final, s, say, weights)
    say(f"done in {time.perf_counter() - t_start:.1f} s")
    return SpatialFitResult(params=final, free=tuple(layout.names), estimate=est, interval95=interval,
                            fit_percent=fitp, mismatch=bool(mdiag["model_mismatch"]),
                            mismatch_reasons=tuple(mdiag["model_mismatch_reasons"]), equation_error_params=eq_params,
                            grid=grid_info, diagnostics=diag, bootstrap95=boot, settings=s)


def _equation_error_result(eq_params: SpatialArmParams, layout: SpatialLayout, oe: SpatialOutputError,
                           phi: np.ndarray, theta: np.ndarray, reg: SpatialRegressor, grid_info: dict[str, Any],
                           diag: dict[str, Any], s: SpatialFitSettings, exps: list[Experiment]) -> SpatialFitResult:
    """The grid's estimate with sandwich intervals of the equation error (linear entries only).

    The mismatch diagnosis takes the output residuals of one simulation at the estimate (whiteness
    and noise level; the records' agreement needs the output-error Jacobian and is not tested).
    """
    r_eq = phi @ theta - reg.y
    hac = mism.sandwich_covariance(phi, r_eq, reg.blocks, width=eq_params.n_q)
    sd_lin = np.sqrt(np.maximum(np.diag(hac["cov"]), 0.0))
    z = z_value(s.level)
    lin = dict(zip(linear_names(eq_params.n_segments, eq_params.n_actuators), zip(theta, sd_lin)))
    x = layout.pack(eq_params)
    est = layout.natural(x)
    interval = np.full((len(layout.names), 2), np.nan)
    for k, nm in enumerate(layout.names):
        if nm in lin:
            v, sdv = lin[nm]
            interval[k] = (v - z * sdv, v + z * sdv)
    r = oe.residuals(eq_params)
    sigma2 = float(r @ r) / max(r.size - x.size, 1)
    mdiag = mism.mismatch_diagnosis(np.zeros((r.size, 0)), r, oe.blocks, eq_params.n_q, sigma2=sigma2,
                                    noise_var=_weighted_noise(exps, oe.weights), names=[e.name for e in exps])
    diag.update({"equation_error_hac_bandwidth": hac["bandwidth"], "mismatch": mdiag["mismatch"],
                 "output_rms_m": float(math.sqrt(np.mean(r**2)))})
    return SpatialFitResult(params=eq_params, free=tuple(layout.names), estimate=est, interval95=interval,
                            fit_percent=oe.fit_percent(r), mismatch=bool(mdiag["model_mismatch"]),
                            mismatch_reasons=tuple(mdiag["model_mismatch_reasons"]),
                            equation_error_params=eq_params, grid=grid_info, diagnostics=diag, settings=s)


def _weights(exps: Sequence[Experiment], prior: SpatialArmParams, start: SpatialArmParams,
             lds: Sequence[Sequence[KnownLoad]], s: SpatialFitSettings) -> tuple[np.ndarray, str]:
    """Output-error weights ``1 / noise std`` per coordinate [1/m] and where they came from.

    From the experiments' ``source["measurement_var"]`` (pooled over records) when all carry it;
    else (feasible generalised least squares) from the per-coordinate RMS of the start's simulated
    residuals, which on a good start is the noise; ``weighting="none"``: ones.
    """
    nq = prior.n_q
    if s.weighting == "none":
        return np.ones(nq), "none"
    nv = mism.noise_variances(exps)
    if nv is not None:
        var = np.sum([v * e.n_samples for v, e in zip(nv, exps)], axis=0) / sum(e.n_samples for e in exps)
        return 1.0 / np.sqrt(var), "measurement_var"
    oe = SpatialOutputError(None, exps, lds, rtol=s.rtol, atol=s.sim_atol, workers=s.n_workers,
                            diff_step=s.diff_step, jacobian_every=s.jacobian_every)
    r = oe.residuals(start).reshape(-1, nq)
    rms = np.sqrt(np.mean(r**2, axis=0))
    rms = np.maximum(rms, 1e-3 * max(float(rms.max()), 1e-300))
    return 1.0 / rms, "start residuals"


def _weighted_noise(exps: Sequence[Experiment], weights: np.ndarray) -> list[np.ndarray] | None:
    nv = mism.noise_variances(exps)
    return None if nv is None else [v * weights**2 for v in nv]


def _bootstrap(layout: SpatialLayout, exps: list[Experiment], lds: list[list[KnownLoad]], final: SpatialArmParams,
               s: SpatialFitSettings, say: Callable[[str], None], weights: np.ndarray) -> np.ndarray:
    """Percentile intervals from refits on experiments drawn with replacement (seeded)."""
    if len(exps) < 2:
        raise NotIdentifiableError("n_bootstrap: resampling over experiments needs at least 2 experiments")
    rng = np.random.default_rng(s.seed)
    draws = []
    for b in range(s.n_bootstrap):
        idx = rng.integers(0, len(exps), len(exps))
        say(f"bootstrap {b + 1}/{s.n_bootstrap}: records {idx.tolist()}")
        oe = SpatialOutputError(layout, [exps[i] for i in idx], [lds[i] for i in idx], rtol=s.rtol,
                                atol=s.sim_atol, workers=s.n_workers, diff_step=s.diff_step,
                                jacobian_every=s.jacobian_every, weights=weights)
        draws.append(layout.natural(oe.solve(final, max_nfev=s.max_nfev, stop_sigma=s.stop_sigma)["x"]))
    alpha = 100 * (1 - s.level) / 2
    return np.stack([np.percentile(draws, alpha, axis=0), np.percentile(draws, 100 - alpha, axis=0)], axis=1)


def spatial_fit_percent(params: SpatialArmParams, experiments: Sequence[Experiment], *,
                        loads: Sequence[Sequence[KnownLoad]] | None = None, rtol: float = 1e-6) -> np.ndarray:
    """Fit [%] per coordinate of a fresh simulation against measured records (for held-out scoring).

    ``100 (1 - ||y - yhat|| / ||y - mean y||)`` per coordinate, pooled over the experiments (one
    mean over all their samples), where ``yhat`` is :func:`~sysid.simulate.spatial.simulate_spatial`
    from the model's rest state under each record's first command and loads, at the record's
    sample times.

    Parameters
    ----------
    params
        The arm (e.g. ``SpatialFitResult.params``).
    experiments
        Records not used in the fit (or any).
    loads
        Known loads per experiment (default: from ``f_ext``).
    rtol
        Simulation tolerance (absolute ``1e-2 rtol`` [m]).

    Returns
    -------
    (3n,) [%]
        NaN for a coordinate that does not move.
    """
    prior = _check_prior(params)
    exps = _check_experiments(experiments, prior)
    lds = _per_experiment_loads(exps, prior, loads)
    oe = SpatialOutputError(None, exps, lds, rtol=rtol, atol=1e-2 * rtol, workers=1, diff_step=1e-3)
    return oe.fit_percent(oe.residuals(params))

"""Identification of a PCC arm: grid search over the actuator filters, least squares for the rest.

The dynamics (001 eq. 11) with actuator efforts ``e_j = alpha_j x_j``,

    ``B(q) q'' + C(q, q') q' + G(q) + K q + D q' = sum_j alpha_j a_j(q, x_j) + J^T f_ext``,

where ``x_j`` is command ``u_j`` (zero-order held, delayed by ``tau_j``) filtered by
``1/(gamma_j s + 1)^2`` (:mod:`sysid.identify.actuator`), are *linear* in the stiffness, damping, gains (and
masses) once ``gamma`` and ``tau`` are fixed.  001 (§IV-B) exploits this with a grid over the
nonlinear parameters and a pseudo-inverse for the linear ones; :class:`ArmIdentifier` does the same,
exhaustively and fast, then refines:

1. **Filtered equation error.**  Every term of the equation is passed through the same low-pass
   ``H(s) = 1/(lambda s + 1)^2`` (:class:`~sysid.identify.regression.EquationFilter`); the
   inertial terms go through the momentum ``p = B(q) q'`` so that no second derivative of measured
   ``q`` is needed (``q'`` comes from a Savitzky–Golay smoother,
   :class:`~sysid.identify.regression.SavitzkyGolay`, unless the experiment carries ``qd``).
   With exact data the filtered equations hold exactly; with noise they are far less biased than
   equations built from a differentiated ``q''``.
2. **Exhaustive grid.**  For every grid point (``gamma`` per actuator or shared, one common dead
   time) the linear parameters solve ``min ||Phi theta - y||^2``.  Column ``j`` of the
   actuator block depends only on actuator ``j``'s own ``(gamma_j, tau_j)``, so after projecting out
   the grid-independent columns (stiffness, damping, masses) once, every grid point's residual is
   ``c0 - ||z||^2`` of a small Cholesky factorisation of normalised Gram entries precomputed per
   actuator and option pair.  The factorisation is built actuator by actuator, so the ``P^(m-1)``
   partial factors are shared by all completions: 20^5 = 3.2 M points cost a few tens of
   elementwise numpy passes (``benchmarks/fit.py``).  The value is the exact least-squares residual
   of the full joint problem at every point.
   Dead times per actuator (``share_dead_time=False``, the default) are searched by coordinates
   from the best common one (``dead_time_search``; ``"auto"`` does so while it stays cheap): all
   dead times shifted together, then actuator ``j``'s over its whole grid with the others held,
   every gamma combination exhaustively at each step, until no move lowers the cost.  Each step
   costs one common-dead-time grid (``T G^m`` points), the search typically ``2 (m + 1)`` of them,
   against ``T^(m-1)`` for the full product (``dead_time_search="exhaustive"``).  The grid's
   landscape is then the one at the chosen dead times.
3. **Positivity.**  Grid points are visited in increasing unconstrained cost (a lower bound of the
   constrained cost); where the plain solution has a negative stiffness, damping, mass or gain the
   constrained problem is solved with cvxpy (CLARABEL, built once with Parameters), until no
   unvisited point can beat the best constrained cost found (branch and bound).
4. **Output error.**  The best few distinct grid points (not grid neighbours) start a bounded
   :func:`scipy.optimize.least_squares` fit of the simulated ``q`` (:mod:`sysid.simulate.integrator`) to the
   measured one over stiffness, damping, gains (log scale), gammas and dead times.  The equation
   error's remaining noise bias lies along the weakly identified common scale of stiffness,
   damping and gains (see :mod:`sysid.identify.identifiability`); the output error is consistent.  Each
   simulation starts at rest in the model's own equilibrium under the first command and load
   (``initial_state="rest"``), or from the smoothed measured state (``"measured"``).
5. **Intervals** from the output-error Jacobian with a sandwich (HAC) covariance that holds when
   the residuals are coloured (the classic ``sigma^2 (J^T J)^+`` ones are kept for comparison),
   a diagnosis of model mismatch that marks them untrusted (:mod:`sysid.identify.mismatch`), and
   optionally a seeded bootstrap over experiments (:mod:`sysid.identify.identifiability`).

Time constants known from elsewhere (fitted to the actuators' recorded outputs,
:func:`sysid.identify.actuator.fit_actuator_records`) are held with ``fix_gamma=True``, known dead
times with a one-value grid per actuator (``dead_time_grid`` of shape ``(m, 1)``); ``progress`` receives
a line per stage and, during each refinement, the simulation count and output RMS.

This module holds :class:`ArmIdentifier` and its helpers; the equation-error side (settings,
regressor, grid) is in :mod:`sysid.identify.regression`, the simulations and output-error residuals
in :mod:`sysid.identify.output_error`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares

from sysid.errors import NotIdentifiableError, ParameterError, ShapeError
from sysid.identify import identifiability as ident
from sysid.identify import mismatch as mism
from sysid.identify.experiment import Experiment
from sysid.identify.output_error import (
    BROYDEN_MIN_NFEV,
    BROYDEN_UPDATES,
    STOP_SIGMA,
    Layout,
    OutputErrorProblem,
    make_layout,
)
from sysid.identify.regression import (
    EquationFilter,
    GridProblem,
    PositiveLS,
    Prepared,
    Regressor,
    SavitzkyGolay,
    ScaleReference,
    build_regressor,
    per_actuator_grid,
    prepare,
)
from sysid.identify.results import FitResult, Interval, LandscapeSummary
from sysid.model.params import ArmParams

__all__ = [
    "COORDINATE_SEARCH_POINTS",
    "DEFAULT_JACOBIAN",
    "ArmIdentifier",
]

DEFAULT_JACOBIAN: Literal["replay", "independent"] = "replay"
"""The refinement's Jacobians where :class:`ArmIdentifier` is not told (``jacobian=None``):
``benchmarks/fit.py`` sets ``"independent"`` for its baseline, so that every fit a pipeline runs
(the swap check's included) takes the earlier path."""


# --------------------------------------------------------------------------- the estimator
class ArmIdentifier:
    """Identify stiffness, damping, actuator gains and time constants (and optionally masses).

    Parameters
    ----------
    params_guess
        The arm's geometry and everything that is not identified: lengths, masses (unless
        ``identify_masses``), gravity, actuation kind and tendon routing, command unit.  Its
        stiffness, damping, gains and gammas are not used as starting values (the grid gives them).
    gamma_grid : (G,) or (m, G) [s]
        Candidate time constants of the actuators' double pole (per actuator if 2-D).
        Default: 20 values from 0.025 to 0.5 s.
    dead_time_grid : (T,) or (m, T) [s]
        Candidate dead times, for all actuators or one row per actuator; default ``(0,)`` (no dead
        time; not refined).  A single value per actuator (``(m, 1)``, e.g. each actuator's dead
        time fitted to its recorded output) is held, not refined: a known delay per actuator.
    share_stiffness, share_damping
        One stiffness / damping for all segments (001) or one per segment.
    share_gamma
        One time constant for all actuators.
    share_dead_time
        One dead time for all actuators (valves or servos of one kind on one line).  Default
        False: one dead time per actuator, searched on the grid as ``dead_time_search`` says and
        refined per actuator by output error.
    dead_time_search
        How per-actuator dead times are searched on the grid: ``"coordinate"`` (from the best
        common dead time, all of them shifted together and each actuator's over its grid, with
        every gamma combination and the other dead times held, until none changes: typically
        ``2 (m + 1)`` times the common grid's cost), ``"common"`` (the grid holds one common dead
        time and the refinement separates them: the cheapest), ``"exhaustive"`` (every
        combination: ``T^(m-1)`` times the common grid, for small grids only) or ``"auto"``
        (default: ``"coordinate"`` while ``2 (m + 1)`` common grids stay within
        :data:`COORDINATE_SEARCH_POINTS`, else ``"common"``, said in the progress lines).  The
        coordinate search is a local one: it stops at a point that no single move improves (on
        noisy records the exhaustive grid's optimum); either way the output-error refinement then
        estimates each dead time off the grid.
    dead_time_std : (m,) [s], optional
        Standard errors of held dead times (a one-value grid per actuator, e.g.
        ``ActuatorFit.dead_time_std``): their intervals (``method = "held (given std)"``).
    identify_masses
        Also identify the segment masses (needs a static experiment with a known load or a scale
        reference: otherwise every term, gravity included, scales with the unknowns).
    fix_gamma
        Hold the actuator time constants at the grid's values (one per actuator: ``gamma_grid`` of
        shape ``(m, 1)`` or a single value) instead of refining them: for time constants known
        from elsewhere, e.g. fitted to the actuators' recorded outputs
        (:func:`sysid.identify.actuator.fit_actuator_records`).  Their intervals then have zero width, or
        come from ``gamma_std``.
    gamma_std : (m,) [s], optional
        Standard errors of the held time constants (``ActuatorFit.gamma_std``): their intervals
        (``method = "held (given std)"``).  The other intervals stay conditional on the held
        values (for clean actuator outputs their uncertainty is small against the arm's).
    refine
        Refine by output error (simulation).  Without it the equation-error optimum is returned and
        its intervals are the (optimistic) linear least-squares ones.
    n_refine
        Number of distinct best grid points that start an output-error refinement.
    scale_reference
        A known parameter value fixing the absolute scale (:class:`~sysid.identify.regression.ScaleReference`).
    initial_state
        How the output-error simulations start: ``"rest"`` (each experiment starts at rest, in the
        model's static equilibrium under its first command and load: step tests and static load
        tests) or ``"measured"`` (the smoothed ``q, q'`` at its first sample, for records that start
        in motion; noisier).
    smoother
        Estimator of ``q'`` (inside the inertial terms and the initial state) for experiments without
        ``qd``; default ``SavitzkyGolay(0.15 s, 3)``.
    equation_filter
        The low-pass applied to the equation of motion (default ``EquationFilter(0.1 s)``).
    gamma_bounds, dead_time_bounds : (low, high) [s]
        Bounds of the refinement; default ``[0, 1.5 max(grid)]`` and ``[0, max(grid) + step]``.
    max_nfev
        Iterations per refinement (least-squares function evaluations; each iteration also
        simulates one perturbed parameter set per coordinate for the Jacobian).
    n_workers
        Threads simulating the perturbed parameter sets of a Jacobian together.
    n_bootstrap
        Bootstrap resamples over experiments for extra intervals (0: none).
    level
        Confidence level of the intervals.
    random_state
        Seed of the bootstrap.
    keep_landscape
        Keep the full cost array in :attr:`cost_landscape_` (else only its summary).
    progress
        Called with one line of text at each stage (grid search, each refinement's start and end,
        the interval check, each bootstrap resample) and, during a refinement, at most every
        ``progress_every_s`` seconds with the number of simulations run and the current output RMS.
    progress_every_s
        Minimum time between two progress lines within one refinement [s].
    jacobian
        How the refinement's Jacobians are simulated (None: :data:`DEFAULT_JACOBIAN`, read at
        :meth:`fit`): ``"replay"`` replays each
        evaluation's step sequence for the perturbed parameter sets (derivatives of the discrete
        solution, at :data:`~sysid.identify.output_error.REPLAY_RTOL`) and stops a refinement once
        the Gauss-Newton step left is below :data:`~sysid.identify.output_error.STOP_SIGMA`
        standard errors; ``"independent"`` runs every perturbed set with its own step control at
        :data:`~sysid.identify.output_error.SIM_RTOL` and stops on scipy's tests alone (the
        earlier path: 3-7x slower end to end, ``benchmarks/fit.py --pipeline``).

    Attributes
    ----------
    params_ : ArmParams
        Identified arm.
    result_ : FitResult
        Everything, with intervals and diagnostics.
    cost_landscape_ : ndarray or None
        Equation-error residual sum of squares over the grid, axes :attr:`landscape_axes_`.
    landscape_axes_ : list[str]
    grid_point_ : dict
        The grid point chosen by equation error (``gamma_s``, ``dead_time_s`` per actuator, ``cost``).
    equation_error_params_ : ArmParams
        Linear least-squares parameters at that grid point.
    refinements_ : list[dict]
        Start and end of every output-error refinement.
    """

    def __init__(
        self,
        params_guess: ArmParams,
        gamma_grid: Any = None,
        dead_time_grid: Any = (0.0,),
        *,
        share_stiffness: bool = True,
        share_damping: bool = True,
        share_gamma: bool = False,
        share_dead_time: bool = False,
        dead_time_search: Literal["auto", "coordinate", "common", "exhaustive"] = "auto",
        dead_time_std: Any = None,
        identify_masses: bool = False,
        fix_gamma: bool = False,
        gamma_std: Any = None,
        refine: bool = True,
        n_refine: int = 5,
        scale_reference: ScaleReference | None = None,
        initial_state: Literal["rest", "measured"] = "rest",
        smoother: SavitzkyGolay | None = None,
        equation_filter: EquationFilter | None = None,
        gamma_bounds: tuple[float, float] | None = None,
        dead_time_bounds: tuple[float, float] | None = None,
        max_nfev: int = 30,
        n_workers: int = 1,
        n_bootstrap: int = 0,
        level: float = 0.95,
        random_state: int | None = None,
        keep_landscape: bool = True,
        progress: Callable[[str], None] | None = None,
        progress_every_s: float = 5.0,
        jacobian: Literal["replay", "independent"] | None = None,
    ) -> None:
        self.params_guess = params_guess
        self.gamma_grid = gamma_grid
        self.dead_time_grid = dead_time_grid
        self.share_stiffness = share_stiffness
        self.share_damping = share_damping
        self.share_gamma = share_gamma
        self.share_dead_time = share_dead_time
        self.dead_time_search = dead_time_search
        self.dead_time_std = dead_time_std
        self.identify_masses = identify_masses
        self.fix_gamma = fix_gamma
        self.gamma_std = gamma_std
        self.refine = refine
        self.n_refine = n_refine
        self.scale_reference = scale_reference
        self.initial_state = initial_state
        self.smoother = smoother
        self.equation_filter = equation_filter
        self.gamma_bounds = gamma_bounds
        self.dead_time_bounds = dead_time_bounds
        self.max_nfev = max_nfev
        self.n_workers = n_workers
        self.n_bootstrap = n_bootstrap
        self.level = level
        self.random_state = random_state
        self.keep_landscape = keep_landscape
        self.progress = progress
        self.progress_every_s = progress_every_s
        self.jacobian = jacobian

    # ------------------------------------------------------------------ settings
    def get_params(self) -> dict[str, Any]:
        """Hyperparameters (scikit-learn convention)."""
        keys = ("gamma_grid", "dead_time_grid", "share_stiffness", "share_damping", "share_gamma",
                "share_dead_time", "dead_time_search", "dead_time_std",
                "identify_masses", "fix_gamma", "gamma_std", "refine", "n_refine", "scale_reference", "initial_state", "smoother", "equation_filter",
                "gamma_bounds", "dead_time_bounds", "max_nfev", "n_workers", "n_bootstrap", "level", "random_state",
                "keep_landscape", "progress", "progress_every_s", "jacobian")
        return {"params_guess": self.params_guess} | {k: getattr(self, k) for k in keys}

    def _jacobian(self) -> str:
        return DEFAULT_JACOBIAN if self.jacobian is None else self.jacobian

    def _broyden_updates(self) -> int:
        """Broyden updates between difference Jacobians: none under a small iteration budget."""
        return BROYDEN_UPDATES if self.max_nfev is None or self.max_nfev >= BROYDEN_MIN_NFEV else 0

    def _say(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)

    def _monitor(self, oe: OutputErrorProblem, label: str) -> Callable[[], None] | None:
        """A rate-limited progress line for a refinement (None without ``progress``)."""
        if self.progress is None:
            return None
        last = [time.perf_counter()]

        def tick() -> None:
            now = time.perf_counter()
            if now - last[0] >= self.progress_every_s:
                last[0] = now
                self._say(f"{label}: {oe.n_simulated} simulations, output RMS {1e3 * oe.last_rms:.4f} mrad")

        return tick

    def _settings(self, gammas: np.ndarray, taus: np.ndarray) -> dict[str, Any]:
        s = {k: v for k, v in self.get_params().items()
             if k not in ("params_guess", "smoother", "equation_filter", "scale_reference", "progress",
                          "progress_every_s", "gamma_std", "dead_time_std")}
        for key in ("gamma_std", "dead_time_std"):
            if getattr(self, key) is not None:
                s[key] = np.asarray(getattr(self, key), dtype=np.float64).tolist()
        s["gamma_grid"] = gammas.tolist() if gammas.ndim == 1 or not np.allclose(gammas, gammas[0]) \
            else gammas[0].tolist()
        s["dead_time_grid"] = taus[0].tolist() if np.allclose(taus, taus[0]) else taus.tolist()
        s["smoother"] = self._smoother().to_dict()
        s["equation_filter"] = self._filter().to_dict()
        if self.scale_reference is not None:
            s["scale_reference"] = self.scale_reference.to_dict()
        return s

    def _smoother(self) -> SavitzkyGolay:
        return self.smoother if self.smoother is not None else SavitzkyGolay()

    def _filter(self) -> EquationFilter:
        return self.equation_filter if self.equation_filter is not None else EquationFilter()

    def _validate(self, experiments: Sequence[Experiment]) -> tuple[np.ndarray, np.ndarray]:
        p = self.params_guess
        if not isinstance(p, ArmParams):
            raise ParameterError(f"params_guess: expected ArmParams, got {type(p).__name__}")
        exps = list(experiments)
        if not exps or not all(isinstance(e, Experiment) for e in exps):
            raise ParameterError("experiments: pass a non-empty sequence of sysid.Experiment")
        n, m = p.n_segments, p.n_actuators
        for e in exps:
            if e.n_segments != n or e.n_actuators != m:
                raise ShapeError(
                    f"experiment {e.name!r}: q has {e.n_segments} columns and u {e.n_actuators}, but the "
                    f"arm has {n} segments and {m} actuators; check params_guess"
                )
        g = np.linspace(0.025, 0.5, 20) if self.gamma_grid is None else np.asarray(self.gamma_grid, float)
        if g.ndim == 1:
            g = np.tile(g, (m, 1))
        if g.ndim != 2 or g.shape[0] != m or g.shape[1] < 1:
            raise ParameterError(f"gamma_grid: expected (G,) or ({m}, G) values [s], got shape {g.shape}")
        if self.share_gamma and not np.allclose(g, g[0]):
            raise ParameterError("gamma_grid: share_gamma=True needs one grid for all actuators; pass (G,)")
        if not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ParameterError("gamma_grid: expected finite values >= 0 [s]")
        if self.fix_gamma and g.shape[1] != 1:
            raise ParameterError(f"gamma_grid: fix_gamma=True holds one known value per actuator; pass ({m}, 1) "
                                 f"values [s] (or one value), got {g.shape[1]} per actuator")
        taus = per_actuator_grid("dead_time_grid", self.dead_time_grid, m)
        if self.share_dead_time and taus.shape[1] > 1 and not np.allclose(taus, taus[0]):
            raise ParameterError("dead_time_grid: share_dead_time=True needs one grid for all actuators; pass (T,) "
                                 "values, or share_dead_time=False for one dead time per actuator")
        if self.dead_time_search not in ("auto", "coordinate", "exhaustive", "common"):
            raise ParameterError(f"dead_time_search: expected 'auto', 'coordinate', 'common' or 'exhaustive', got "
                                 f"{self.dead_time_search!r}")
        if self.dead_time_std is not None:
            sd = np.asarray(self.dead_time_std, dtype=np.float64)
            if taus.shape[1] != 1 or sd.shape != (m,):
                raise ParameterError(f"dead_time_std: standard errors of held dead times, ({m},) values [s] with "
                                     f"a one-value dead_time_grid per actuator; got shape {sd.shape} with "
                                     f"{taus.shape[1]} dead time(s) per actuator")
        if not isinstance(self.n_refine, int) or self.n_refine < 1:
            raise ParameterError(f"n_refine: expected an integer >= 1, got {self.n_refine!r}")
        if self.initial_state not in ("rest", "measured"):
            raise ParameterError(f"initial_state: expected 'rest' or 'measured', got {self.initial_state!r}")
        if self._jacobian() not in ("replay", "independent"):
            raise ParameterError(f"jacobian: expected 'replay', 'independent' or None, got {self.jacobian!r}")
        if isinstance(self.n_workers, bool) or not isinstance(self.n_workers, int) or self.n_workers < 1:
            raise ParameterError(f"n_workers: expected an integer >= 1, got {self.n_workers!r}")
        if not 0 < self.level < 1:
            raise ParameterError(f"level: expected a probability in (0, 1), got {self.level!r}")
        if self.scale_reference is not None and not isinstance(self.scale_reference, ScaleReference):
            raise ParameterError("scale_reference: expected a ScaleReference(parameter, value, index)")
        ident.check_excitation(exps, p, identify_masses=self.identify_masses,
                               scale_reference=self.scale_reference)
        return g, taus

    # ------------------------------------------------------------------ fit
    def fit(self, experiments: Sequence[Experiment],
            commands: Sequence[tuple[Any, Any] | None] | None = None) -> ArmIdentifier:
        """Identify the arm from ``experiments``; returns ``self``.

        Parameters
        ----------
        experiments
            Recorded experiments (``q`` required; ``qd``/``qdd`` optional, else smoothed).
        commands
            Optional exact command records, one ``(t_u (N_u,), u (N_u, m))`` pair (or None) per
            experiment: commands on their own clock (e.g. 66.7 Hz beside 100 Hz mocap), zero-order
            held.  Without them each experiment's ``u`` (held on its own sample times) is used, which
            delays every command change to the next sample.

        Raises
        ------
        NotIdentifiableError
            No excitation, an actuator never commanded, homogeneous equations (masses identified
            with nothing fixing the scale), or a rank-deficient regressor; the message names the
            parameters and the experiment that would fix it.
        """
        gammas, taus = self._validate(experiments)
        self._positive_ls: dict[tuple[int, str], PositiveLS] = {}
        exps = list(experiments)
        base = self.params_guess
        prepared = prepare(exps, self._smoother(), commands)
        ref = self.scale_reference
        reg = build_regressor(
            base, prepared, gammas, taus,
            share_stiffness=self.share_stiffness, share_damping=self.share_damping,
            identify_masses=self.identify_masses, scale_reference=ref, equation_filter=self._filter(),
        )
        gain_ref = None
        if ref is not None and ref.parameter == "gain":
            if ref.index >= base.n_actuators:
                raise ParameterError(
                    f"scale_reference: gain[{ref.index}] does not exist ({base.n_actuators} actuators)"
                )
            gain_ref = (ref.index, float(ref.value))
        if np.allclose(reg.y, 0.0) and gain_ref is None:
            raise NotIdentifiableError(
                "the equations are homogeneous (masses identified on a level plane, no known load): "
                "stiffness, damping, gains and masses are only defined up to a common factor; pass "
                "scale_reference=ScaleReference(...) or add a static experiment with a known load (Experiment.f_ext)"
            )
        t0 = time.perf_counter()
        problem, cost, deficient, search = self._grid(reg, gain_ref)
        grid_seconds = time.perf_counter() - t0
        starts = self._select(problem, cost, deficient)
        best = starts[0]
        a_best, b_best = problem.decode(best["flat"])
        n_points = int(search["points"])
        how = "" if search["method"] != "coordinate" else (
            f" (common dead time, then {search['steps']} coordinate step(s) over each actuator's dead time)")
        self._say(f"grid: {n_points:,} point{'s' if n_points != 1 else ''}{how} in {grid_seconds:.2f} s; best gamma = "
                  f"{np.round([gammas[j, b_best[j]] for j in range(base.n_actuators)], 4).tolist()} s"
                  + (f", dead time = {np.round([taus[j, a_best[j]] for j in range(base.n_actuators)], 4).tolist()} s"
                     if taus.shape[1] > 1 else "")
                  + f", equation-error RMS {math.sqrt(best['cost'] / max(reg.y.size, 1)):.3g} N m")
        eq_params = self._params_from_theta(problem, best["theta"], a_best, b_best)
        eq_diag = ident.regressor_diagnostics(
            best["phi"], best["names"], theta=best["theta"],
            scale_mask=None if ref is not None else [_is_scale(nm) for nm in best["names"]],
        )
        if eq_diag["rank"] < best["phi"].shape[1]:
            raise NotIdentifiableError(eq_diag["rank_message"])
        self.equation_error_params_ = eq_params
        self.grid_point_ = {
            "gamma_s": [float(gammas[j, b_best[j]]) for j in range(base.n_actuators)],
            "dead_time_s": [float(taus[j, a_best[j]]) for j in range(base.n_actuators)],
            "cost": float(best["cost"]),
        }
        layout = make_layout(
            base, share_stiffness=self.share_stiffness, share_damping=self.share_damping,
            share_gamma=self.share_gamma, share_dead_time=self.share_dead_time,
            identify_masses=self.identify_masses, fit_dead_time=taus.shape[1] > 1, scale_reference=ref,
            fixed_gamma=gammas[:, 0] if self.fix_gamma else None,
            fixed_dead_time=taus[:, 0] if taus.shape[1] == 1 else None,
        )
        g_hi_default = 1.5 * float(np.max(gammas)) + 1e-3
        g_lo, g_hi = self.gamma_bounds if self.gamma_bounds is not None else (0.0, g_hi_default)
        tstep = float(np.min(np.diff(np.unique(taus)))) if np.unique(taus).size > 1 else 0.0
        d_lo, d_hi = self.dead_time_bounds if self.dead_time_bounds is not None else (0.0, float(taus.max()) + tstep)
        self.refinements_: list[dict[str, Any]] = []
        if self.refine:
            final, oe = self._refine(layout, prepared, problem, starts, (g_lo, g_hi), (d_lo, d_hi))
        else:
            final, oe = eq_params, None
        self.params_ = final
        self._finish(final, layout, prepared, problem, cost, deficient, best, eq_diag, oe, gammas, taus,
                     grid_seconds, exps, search)
        return self

    # ------------------------------------------------------------------ grid
    def _grid(self, reg: Regressor, gain_ref: tuple[int, float] | None
              ) -> tuple[GridProblem, np.ndarray, np.ndarray, dict[str, Any]]:
        """The equation-error landscape, with per-actuator dead times searched as configured.

        Returns the problem whose landscape is kept (for a coordinate search: the one at the chosen
        dead times, a dead-time axis of length 1), its cost and rank-deficiency arrays, and a
        record of the search (``method``, ``points`` evaluated, ``steps``, the common start).
        """
        m, n_t = reg.X.shape[0], reg.X.shape[1]
        exhaustive = not self.share_dead_time and self.dead_time_search == "exhaustive" and n_t > 1
        problem = GridProblem(reg, share_gamma=self.share_gamma, share_dead_time=not exhaustive,
                              gain_reference=gain_ref)
        cost, deficient = problem.costs()
        search = self.dead_time_search
        if search == "auto" and not self.share_dead_time and n_t > 1:
            search = "coordinate" if 2 * (m + 1) * cost.size <= COORDINATE_SEARCH_POINTS else "common"
            if search == "common":
                self._say(f"grid: one common dead time on the grid ({cost.size:,} points; a coordinate search "
                          f"over each actuator's would take about {2 * (m + 1)} times that); each actuator's "
                          "own is refined by output error")
        if self.share_dead_time or exhaustive or n_t == 1 or search == "common":
            method = "none" if n_t == 1 else ("exhaustive" if exhaustive else "common")
            return problem, cost, deficient, {"method": method, "points": int(cost.size)}
        points = int(cost.size)
        ax = problem.axes.index("dead_time")
        best = self._select(problem, cost, deficient, 1, "nnls")[0]  # positivity-constrained, as the final choice
        a, cur = problem.decode(best["flat"])[0], float(best["cost"])
        start = [float(reg.dead_times[j, a[j]]) for j in range(m)]
        self._say(f"grid: {points:,} points with one common dead time ({start[0]:.4g} s best); "
                  "searching each actuator's own")
        # coordinate search, every gamma combination at each step: all dead times shifted together
        # along the grid (the valley where they trade against d/k), then each actuator's over its
        # grid with the others held; until a round of m + 1 steps changes nothing.  Each step's
        # best constrained point includes the current one, so the cost never rises.
        steps, settled, kinds = 0, 0, m + 1
        while settled < kinds and steps < _MAX_DEAD_TIME_SWEEPS * kinds:
            j = steps % kinds - 1  # -1: the common shift
            if j < 0:
                dmap = a[:, None] + np.arange(-int(a.min()), n_t - int(a.max()))[None, :]
            else:
                dmap = np.tile(a[:, None], (1, n_t))
                dmap[j] = np.arange(n_t)
            problem = problem.with_dead_time_map(dmap)
            cost, deficient = problem.costs()
            points += int(cost.size)
            steps += 1
            best = self._select(problem, cost, deficient, 1, "nnls")[0]
            new = problem.decode(best["flat"])[0]
            if np.any(new != a) and float(best["cost"]) < cur * (1.0 - 1e-12):
                a, cur = new, float(best["cost"])
                settled = 1  # this move is optimal given the rest; the others are to be checked again
            else:
                settled += 1
        # the last step's landscape at the chosen dead times (a column of its map) is the one kept
        keep = np.flatnonzero(np.all(problem.dead_time_map == a[:, None], axis=0))[:1]
        cost, deficient = np.take(cost, keep, axis=ax), np.take(deficient, keep, axis=ax)
        return problem.with_dead_time_map(a[:, None]), cost, deficient, {
            "method": "coordinate", "points": points, "steps": steps, "converged": settled >= kinds,
            "start_common_dead_time_s": start[0],
            "dead_time_s": [float(reg.dead_times[k, a[k]]) for k in range(m)],
        }

    # ------------------------------------------------------------------ selection
    def _select(self, problem: GridProblem, cost: np.ndarray, deficient: np.ndarray,
                n_best: int | None = None, method: Literal["cvxpy", "nnls"] = "cvxpy") -> list[dict[str, Any]]:
        """Best constrained grid points (``n_best``, default ``n_refine``), distinct (not grid
        neighbours), by branch and bound; ``method``: that of :class:`PositiveLS`."""
        n_best = self.n_refine if n_best is None else n_best
        flat = cost.ravel()
        ok = ~deficient.ravel()
        if not np.any(ok):
            raise NotIdentifiableError(
                "every grid point has a dependent actuator column: some actuator's effect cannot be "
                "separated from stiffness/damping; excite the actuators independently (separate steps)"
            )
        cand = np.flatnonzero(ok)
        k = min(cand.size, 4096)
        top = cand[np.argpartition(flat[cand], k - 1)[:k]] if k < cand.size else cand
        top = top[np.argsort(flat[top], kind="stable")]
        solvers = self._positive_ls  # built once per problem size, shared by every selection of the fit
        evaluated: list[dict[str, Any]] = []
        max_eval = 400
        for n_eval, fi in enumerate(top):
            lower = float(flat[fi])
            done = sorted(evaluated, key=lambda d: d["cost"])
            chosen = _distinct(problem, done, n_best)
            if len(chosen) >= n_best and chosen[-1]["cost"] <= lower:
                break
            if n_eval >= max_eval and chosen:
                break
            a, b = problem.decode(int(fi))
            phi, y, acts = problem.design(a, b)
            theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
            constrained = False
            if np.any(theta < 0):
                key = (phi.shape[1], method)
                if key not in solvers:
                    solvers[key] = PositiveLS(phi.shape[1], method)
                theta, c = solvers[key].solve(phi, y)
                constrained = True
            else:
                r = phi @ theta - y
                c = float(r @ r)
            names = list(problem.reg.fixed_names) + [f"gain[{j}]" for j in acts]
            evaluated.append({"flat": int(fi), "cost": c, "theta": theta, "phi": phi, "names": names,
                              "constrained": constrained, "lower": lower})
        done = sorted(evaluated, key=lambda d: d["cost"])
        return _distinct(problem, done, n_best)

    def _params_from_theta(self, problem: GridProblem, theta: np.ndarray, a: np.ndarray, b: np.ndarray) -> ArmParams:
        reg = problem.reg
        base = self.params_guess
        n, m = base.n_segments, base.n_actuators
        vals: dict[str, float] = {nm: float(v) for nm, v in zip(reg.fixed_names, theta)}
        acts = [j for j in range(m) if problem.gain_reference is None or j != problem.gain_reference[0]]
        for j, v in zip(acts, theta[len(reg.fixed_names):]):
            vals[f"gain[{j}]"] = float(v)
        ref = self.scale_reference
        if ref is not None:
            shared = (ref.parameter == "stiffness" and self.share_stiffness) or (
                ref.parameter == "damping" and self.share_damping)
            vals[ref.parameter if shared else f"{ref.parameter}[{ref.index}]"] = float(ref.value)
        for j in range(m):
            vals[f"gamma[{j}]"] = float(reg.gammas[j, b[j]])
            vals[f"dead_time[{j}]"] = float(reg.dead_times[j, a[j]])
        k = vals.get("stiffness")
        stiff = np.full(n, k) if k is not None else np.array([vals[f"stiffness[{i}]"] for i in range(n)])
        if np.any(stiff <= 0):
            raise NotIdentifiableError(
                "the equation error gives a non-positive stiffness: the response does not behave like a "
                "spring-loaded arm; check the signs of q and u (q > 0 must bend towards +y) and the units"
            )
        lay = Layout([], base, self.share_stiffness, self.share_damping, False, False, self.identify_masses, True)
        return lay.to_params(vals)

    # ------------------------------------------------------------------ refinement
    def _refine(
        self,
        layout: Layout,
        prepared: Sequence[Prepared],
        problem: GridProblem,
        starts: list[dict[str, Any]],
        g_bounds: tuple[float, float],
        d_bounds: tuple[float, float],
    ) -> tuple[ArmParams, dict[str, Any]]:
        lo, hi = [], []
        for nm in layout.names:
            f = nm.split("[")[0]
            if layout.is_log(nm):
                lo.append(-np.inf)
                hi.append(np.inf)
            elif f == "gamma":
                lo.append(g_bounds[0])
                hi.append(g_bounds[1])
            else:
                lo.append(d_bounds[0])
                hi.append(d_bounds[1])
        lo_a, hi_a = np.array(lo), np.array(hi)
        oe = OutputErrorProblem(layout, prepared, self.initial_state, self.n_workers, lo_a, hi_a,
                                jacobian=self._jacobian())
        oe.broyden_updates = self._broyden_updates()
        best: tuple[float, np.ndarray, np.ndarray | None] | None = None
        found: list[tuple[np.ndarray, np.ndarray]] = []  # converged optima and their standard errors
        for i, s in enumerate(starts, 1):
            a, b = problem.decode(s["flat"])
            p_start = self._params_from_theta(problem, s["theta"], a, b)
            x0 = np.clip(layout.pack(_floor_positive(p_start)), lo_a, hi_a)
            label = f"refine {i}/{len(starts)}"
            self._say(f"{label}: output error from the grid point of equation-error cost {s['cost']:.4g}, "
                      f"{len(layout.names)} parameters, at most {self.max_nfev} iterations")
            oe.monitor = self._monitor(oe, label)
            oe.new_run()
            n_before = oe.n_simulated
            joined: list[bool] = []
            sol = least_squares(oe.fun, x0, jac=oe.jac, bounds=(lo_a, hi_a), method="trf",
                                x_scale=_x_scale(layout, g_bounds), max_nfev=self.max_nfev, xtol=1e-10, ftol=1e-10,
                                callback=_stop_rule(oe, found, joined))
            oe.monitor = None
            self._say(f"{label}: output RMS {1e3 * math.sqrt(2 * sol.cost / max(sol.fun.size, 1)):.4f} mrad after "
                      f"{sol.nfev} iterations, {oe.n_simulated} simulations in all"
                      + (f" (stopped: within {JOIN_SIGMA:g} standard errors of an earlier refinement's optimum)"
                         if joined else ""))
            self.refinements_.append({
                "start_grid_cost": float(s["cost"]),
                "start": layout.unpack(x0).to_toml_dict()["arm"],
                "output_cost": float(2 * sol.cost),
                "nfev": int(sol.nfev),
                "njev": int(sol.njev) if sol.njev is not None else 0,
                "status": int(sol.status),
                "joined_earlier": bool(joined),
                "simulations": int(oe.n_simulated - n_before),
            })
            if not joined and oe.jacobian == "replay" and oe.has_jac(sol.x):
                found.append((np.array(sol.x), _classic_std(oe.covariance_jac(sol.x), sol.fun)))
            if best is None or 2 * sol.cost < best[0]:
                at_x = oe.covariance_jac(sol.x) if oe.jacobian == "replay" and oe.has_jac(sol.x) else None
                best = (2 * sol.cost, sol.x, at_x)
        x = best[1] if best is not None else layout.pack(_floor_positive(self.equation_error_params_))
        r = oe.fun(x)
        if best is not None and best[2] is not None:  # the refinement's own last Jacobian, at x
            self._say("intervals: the refinement's last Jacobian (replayed steps)")
            jac = best[2]
        else:
            self._say(f"intervals: central-difference Jacobian ({2 * x.size} simulations)")
            jac = oe.central_jac(x)
        return layout.unpack(x), {"x": x, "residual": r, "jacobian": jac, "names": list(layout.names),
                                  "n_per_exp": [p.exp.q.size for p in prepared], "fun": oe.fun,
                                  "batch": oe.batch, "bounds": (lo_a, hi_a), "model": oe}

    # ------------------------------------------------------------------ results
    def _finish(
        self,
        final: ArmParams,
        layout: Layout,
        prepared: Sequence[Prepared],
        problem: GridProblem,
        cost: np.ndarray,
        deficient: np.ndarray,
        best: dict[str, Any],
        eq_diag: dict[str, Any],
        oe: dict[str, Any] | None,
        gammas: np.ndarray,
        taus: np.ndarray,
        grid_seconds: float,
        exps: list[Experiment],
        search: dict[str, Any],
    ) -> None:
        m = final.n_actuators
        if oe is not None:  # reported: the sandwich (HAC) covariance; the classic one for comparison
            classic, an = mism.output_error_analyses(
                oe["x"], oe["jacobian"], oe["residual"], oe["names"],
                log_mask=[layout.is_log(nm) for nm in oe["names"]], level=self.level,
                scale_fixed=self.scale_reference is not None, blocks=oe["n_per_exp"], width=final.n_segments,
            )
        else:
            phi, names, theta = best["phi"], best["names"], best["theta"]
            y = problem.design(*problem.decode(best["flat"]))[1]
            an = ident.linear_analysis(theta, phi, phi @ theta - y, names, level=self.level,
                                       scale_fixed=self.scale_reference is not None)
        intervals = ident.family_intervals(an, final, layout_fixed=layout.fixed, level=self.level)
        if self.fix_gamma and self.gamma_std is not None:  # the held values' own uncertainty
            sd = np.asarray(self.gamma_std, dtype=np.float64)
            half = ident.z_value(self.level) * np.where(np.isfinite(sd), sd, 0.0)
            g = final.actuation.gamma
            intervals["gamma_s"] = Interval(estimate=g, low=np.maximum(g - half, 0.0), high=g + half, std=sd,
                                            unit="s", log_scale=False, level=self.level, method="held (given std)")
        if self.dead_time_std is not None:  # held per-actuator dead times with their own uncertainty
            sd = np.asarray(self.dead_time_std, dtype=np.float64)
            half = ident.z_value(self.level) * np.where(np.isfinite(sd), sd, 0.0)
            tau = final.actuation.dead_time
            intervals["dead_time_s"] = Interval(estimate=tau, low=np.maximum(tau - half, 0.0), high=tau + half,
                                                std=sd, unit="s", log_scale=False, level=self.level,
                                                method="held (given std)")
        ratios = ident.ratio_intervals(an, final, level=self.level, share_stiffness=self.share_stiffness,
                                       fixed=layout.fixed)
        classic_iv: dict[str, Interval] = {}
        if oe is not None:
            classic_iv = {**ident.family_intervals(classic, final, layout_fixed=layout.fixed, level=self.level),
                          **{k: v for k, v in intervals.items() if v.method.startswith("held")},
                          **ident.ratio_intervals(classic, final, level=self.level,
                                                  share_stiffness=self.share_stiffness, fixed=layout.fixed)}
        diag: dict[str, Any] = {
            "equation_error": {k: v for k, v in eq_diag.items() if k != "rank_message"},
            "grid_point_constrained": bool(best["constrained"]),
            "dead_time_search": search,
            "grid_deficient_fraction": float(np.mean(deficient)),
        }
        diag.update(an["diagnostics"])
        if oe is not None:
            self._say("intervals: checking the interval ends by simulation")
            oe["model"].monitor = self._monitor(oe["model"], "intervals")
            diag["interval_check"] = ident.interval_check(oe["fun"], an, oe["bounds"], level=self.level,
                                                          batch=oe["batch"])
            oe["model"].monitor = None
            diag.update(mism.mismatch_diagnosis(oe["jacobian"], oe["residual"], oe["n_per_exp"], final.n_segments,
                                                sigma2=an["sigma2"], noise_var=mism.noise_variances(exps),
                                                names=[e.name for e in exps]))
        metrics: dict[str, Any] = {
            "equation_error_sse": float(best["cost"]),
            "equation_error_rms_Nm": float(math.sqrt(best["cost"] / max(problem.reg.y.size, 1))),
            "equation_error_target_rms_Nm": float(math.sqrt(problem.yy / max(problem.reg.y.size, 1))),
        }
        if oe is not None:
            res = oe["residual"].reshape(-1, final.n_segments)
            rmse = np.sqrt(np.mean(res**2, axis=0))
            meas = np.concatenate([p.exp.q for p in prepared])
            denom = np.linalg.norm(meas - meas.mean(axis=0), axis=0)
            fit = 100.0 * (1.0 - np.linalg.norm(res, axis=0) / np.where(denom > 0, denom, np.nan))
            metrics.update({"output_rmse_rad": rmse.tolist(), "in_sample_fit_percent": fit.tolist(),
                            "output_rms_rad": float(math.sqrt(np.mean(res**2)))})
        marg = _marginals(problem, cost, m)
        a_best, b_best = problem.decode(best["flat"])
        land = LandscapeSummary(
            gamma_grid=gammas[0] if np.allclose(gammas, gammas[0]) else gammas,
            dead_time_grid=taus[0] if np.allclose(taus, taus[0]) else taus,
            marginal_min=marg,
            best_gamma=np.array([gammas[j, b_best[j]] for j in range(m)]),
            best_dead_time=np.array([taus[j, a_best[j]] for j in range(m)]),
            best_cost=float(best["cost"]),
            n_points=int(search["points"]),
            seconds=float(grid_seconds),
        )
        boot: dict[str, Interval] = {}
        if self.n_bootstrap and oe is not None:
            boot = self._bootstrap(layout, prepared, final, exps)
        self.cost_landscape_ = cost if self.keep_landscape else None
        self.cost_deficient_ = deficient if self.keep_landscape else None
        self.landscape_axes_ = list(problem.axes)
        self.intervals_ = intervals
        self.ratio_intervals_ = ratios
        self.bootstrap_intervals_ = boot
        self.result_ = mism.mark_untrusted(FitResult(
            params=final, intervals=intervals, ratio_intervals=ratios, diagnostics=diag, metrics=metrics,
            settings=self._settings(gammas, taus), landscape=land, bootstrap_intervals=boot,
            classic_intervals=classic_iv,
        ))

    def _bootstrap(self, layout: Layout, prepared: Sequence[Prepared], final: ArmParams,
                   exps: list[Experiment]) -> dict[str, Interval]:
        lo = np.array([-np.inf if layout.is_log(nm) else 0.0 for nm in layout.names])
        hi = np.full(lo.size, np.inf)

        count = [0]

        def refit(idx: np.ndarray) -> ArmParams:
            count[0] += 1
            self._say(f"bootstrap {count[0]}/{self.n_bootstrap}: refit on records {idx.tolist()}")
            oe = OutputErrorProblem(layout, [prepared[i] for i in idx], self.initial_state, self.n_workers, lo, hi,
                                    jacobian=self._jacobian())
            oe.broyden_updates = self._broyden_updates()
            sol = least_squares(oe.fun, layout.pack(final), jac=oe.jac, bounds=(lo, hi), method="trf",
                                max_nfev=self.max_nfev, xtol=1e-10, ftol=1e-10, callback=_stop_rule(oe, [], []))
            return layout.unpack(sol.x)

        fams = ["stiffness", "damping", "gain", "gamma"] + (["mass"] if self.identify_masses else []) + (
            ["dead_time"] if layout.fit_dead_time else [])
        return ident.bootstrap_intervals(refit, len(exps), self.n_bootstrap, final,
                                         seed=self.random_state, level=self.level, families=fams)


# --------------------------------------------------------------------------- helpers
COORDINATE_SEARCH_POINTS = 50_000_000
"""Most grid points ``dead_time_search="auto"`` spends on a coordinate search over per-actuator
dead times: about 3 s at the grid's 57 ns per point (``benchmarks/fit.py``)."""

_MAX_DEAD_TIME_SWEEPS = 4
"""Most sweeps over the actuators of the dead-time coordinate search (it stops when none changes:
on the synthetic arms of the tests after two)."""


JOIN_SIGMA = 2.0
"""A refinement (``jacobian="replay"``) that comes within this many standard errors of an earlier
one's optimum, in every coordinate, is stopped: it is in the same basin (the interval check tests
that the cost is quadratic out to the 95 % ends, 1.96 standard errors) and would end there."""


def _stop_rule(oe: OutputErrorProblem, found: list[tuple[np.ndarray, np.ndarray]],
               joined: list[bool]) -> Callable[[Any], None] | None:
    """least_squares callback: stop once the Gauss-Newton step left is below ``STOP_SIGMA`` standard
    errors, or (``joined``) within ``JOIN_SIGMA`` of an earlier refinement's optimum ``(x, std)``."""
    if oe.jacobian != "replay":
        return None

    def check(x: np.ndarray) -> None:  # called after each accepted step, with the new x
        x = np.asarray(x)
        if oe.gauss_newton_ratio(x) < STOP_SIGMA:
            raise StopIteration
        for xf, sd in found:
            if np.all(np.abs(x - xf) <= JOIN_SIGMA * sd):
                joined.append(True)
                raise StopIteration

    return check


def _classic_std(jac: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Classic standard errors ``sqrt(s^2 diag (J^T J)^+)`` of the coordinates (inf where undefined)."""
    n_res, p = jac.shape
    s2 = float(r @ r) / max(n_res - p, 1)
    var = s2 * np.diag(np.linalg.pinv(jac.T @ jac))
    return np.where(var > 0, np.sqrt(np.abs(var)), np.inf)


def _is_scale(name: str) -> bool:
    return name.split("[")[0] in ("stiffness", "damping", "gain", "mass")


def _distinct(problem: GridProblem, done: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """Greedy: the best points, skipping grid neighbours (Chebyshev distance 1) of chosen ones."""
    chosen: list[dict[str, Any]] = []
    coords: list[np.ndarray] = []
    for d in done:
        c = np.array(np.unravel_index(d["flat"], problem.shape)) if problem.shape else np.zeros(0)
        if any(np.max(np.abs(c - o), initial=0) <= 1 for o in coords):
            continue
        chosen.append(d)
        coords.append(c)
        if len(chosen) >= n:
            break
    return chosen


def _floor_positive(p: ArmParams) -> ArmParams:
    """Lift zero damping/gains (constrained at the bound) to a small positive start for log scale."""
    k = float(np.max(p.stiffness))
    g = np.asarray(p.actuation.gain)
    gmax = float(np.max(np.abs(g))) if g.size else 1.0
    return p.replace(
        damping=np.maximum(p.damping, 1e-4 * k),
        actuation_gain=np.maximum(g, 1e-4 * gmax if gmax > 0 else 1e-12),
        masses=np.maximum(p.masses, 1e-6 * max(float(np.max(p.masses)), 1e-9)),
    )


def _x_scale(layout: Layout, g_bounds: tuple[float, float]) -> np.ndarray:
    return np.array([1.0 if layout.is_log(nm) else max(0.1 * g_bounds[1], 1e-3) for nm in layout.names])


def _marginals(problem: GridProblem, cost: np.ndarray, m: int) -> np.ndarray:
    """Per actuator, the minimum cost over all other axes as a function of its gamma ``(m, G)``."""
    if problem.share_gamma:
        ax = problem.axes.index("gamma")
        other = tuple(i for i in range(cost.ndim) if i != ax)
        return np.min(cost, axis=other)[None, :]
    out = np.empty((m, problem.G))
    for j in range(m):
        name = f"gamma[{j}]"
        if name in problem.axes:
            ax = problem.axes.index(name)
            other = tuple(i for i in range(cost.ndim) if i != ax)
            out[j] = np.min(cost, axis=other)
        else:
            out[j] = np.nan
    return out


"""Identification of a PCC arm: grid search over the actuator filters, least squares for the rest.

The dynamics (001 eq. 11) with actuator efforts ``e_j = alpha_j x_j``,

    ``B(q) q'' + C(q, q') q' + G(q) + K q + D q' = sum_j alpha_j a_j(q, x_j) + J^T f_ext``,

where ``x_j`` is command ``u_j`` (zero-order held, delayed by ``tau_j``) filtered by
``1/(gamma_j s + 1)^2`` (:mod:`sysid.identify.actuator`), are *linear* in the stiffness, damping, gains (and
masses) once ``gamma`` and ``tau`` are fixed.  001 (§IV-B) exploits this with a grid over the
nonlinear parameters and a pseudo-inverse for the linear ones; :class:`ArmIdentifier` does the same,
exhaustively and fast, then refines:

1. **Filtered equation error.**  Every term of the equation is passed through the same low-pass
   ``H(s) = 1/(lambda s + 1)^2`` (:class:`EquationFilter`); the inertial terms go through the
   momentum ``p = B(q) q'`` so that no second derivative of measured ``q`` is needed (``q'`` comes
   from a Savitzky–Golay smoother, :class:`SavitzkyGolay`, unless the experiment carries ``qd``).
   With exact data the filtered equations hold exactly; with noise they are far less biased than
   equations built from a differentiated ``q''``.
2. **Exhaustive grid.**  For every grid point (``gamma`` per actuator or shared, dead times shared
   or per actuator) the linear parameters solve ``min ||Phi theta - y||^2``.  Column ``j`` of the
   actuator block depends only on actuator ``j``'s own ``(gamma_j, tau_j)``, so after projecting out
   the grid-independent columns (stiffness, damping, masses) once, every grid point's residual is
   ``c0 - ||z||^2`` of a small Cholesky factorisation of normalised Gram entries precomputed per
   actuator and option pair.  The factorisation is built actuator by actuator, so the ``P^(m-1)``
   partial factors are shared by all completions: 20^5 = 3.2 M points cost a few tens of
   elementwise numpy passes (``benchmarks/fit.py``).  The value is the exact least-squares residual
   of the full joint problem at every point.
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
5. **Intervals** from the output-error Jacobian with ``sigma^2`` from the residuals, optionally a
   seeded bootstrap over experiments (:mod:`sysid.identify.identifiability`).

Time constants known from elsewhere (fitted to the actuators' recorded outputs,
:func:`sysid.identify.actuator.fit_actuator_records`) are held with ``fix_gamma=True``; ``progress`` receives
a line per stage and, during each refinement, the simulation count and output RMS.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from sysid.identify import identifiability as ident
from sysid.identify.actuator import filter_bank
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.model.planar import PlanarPCC
from sysid.model.params import ArmParams
from sysid.identify.results import FitResult, Interval, LandscapeSummary

__all__ = [
    "ArmIdentifier",
    "EquationFilter",
    "GridProblem",
    "Regressor",
    "SavitzkyGolay",
    "ScaleReference",
    "build_regressor",
    "grid_costs",
    "rest_state",
    "simulate_experiments",
]

_RANK_TOL = 1e-10  # squared sine of the angle below which a column counts as dependent


# --------------------------------------------------------------------------- settings objects
@dataclass(frozen=True)
class ScaleReference:
    """A known value of one parameter, fixing the absolute scale of stiffness, damping and gains.

    Parameters
    ----------
    parameter
        ``"stiffness"`` [N m/rad], ``"damping"`` [N m s/rad], ``"gain"`` [N m (or N) per unit] or
        ``"mass"`` [kg].
    value
        The known value (> 0).
    index
        Segment (stiffness, damping, mass) or actuator (gain), 0-based; ignored for shared
        stiffness/damping.
    """

    parameter: Literal["stiffness", "damping", "gain", "mass"]
    value: float
    index: int = 0

    def __post_init__(self) -> None:
        if self.parameter not in ("stiffness", "damping", "gain", "mass"):
            raise ParameterError(
                f"ScaleReference.parameter: expected 'stiffness', 'damping', 'gain' or 'mass', got {self.parameter!r}"
            )
        if not (isinstance(self.value, (int, float)) and math.isfinite(self.value) and self.value > 0):
            raise ParameterError(f"ScaleReference.value: expected a finite number > 0, got {self.value!r}")
        if not isinstance(self.index, int) or self.index < 0:
            raise ParameterError(f"ScaleReference.index: expected a 0-based index >= 0, got {self.index!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain form for the settings table."""
        return {"parameter": self.parameter, "value": float(self.value), "index": self.index}


@dataclass(frozen=True)
class SavitzkyGolay:
    """Savitzky–Golay smoother and differentiator for uniformly sampled ``q``.

    A polynomial of degree ``polyorder`` is fitted by least squares in a sliding window of
    ``window_s`` seconds (rounded to an odd number of samples); its value and first two
    derivatives at the window centre are ``q``, ``q'`` and ``q''``.  The edges use the fit of the
    first/last full window (``mode="interp"``), which is less accurate: the equation error drops
    ``trim`` = half a window at each end.  Non-uniform times are first resampled onto a uniform grid
    of the median step by a cubic spline (and the results interpolated back).

    Parameters
    ----------
    window_s : [s]
        Window length.
    polyorder
        Polynomial degree (>= 2 for a second derivative).
    """

    window_s: float = 0.15
    polyorder: int = 3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ParameterError(f"SavitzkyGolay.window_s: expected > 0 [s], got {self.window_s!r}")
        if not isinstance(self.polyorder, int) or self.polyorder < 2:
            raise ParameterError(f"SavitzkyGolay.polyorder: expected an integer >= 2, got {self.polyorder!r}")

    def window_samples(self, dt: float, n_samples: int) -> int:
        """Odd window length in samples for step ``dt`` [s]."""
        w = int(round(self.window_s / dt)) | 1
        w = max(w, (self.polyorder + 2) | 1)
        if w > n_samples:
            raise DataError(
                f"smoother: {n_samples} samples are fewer than the {w}-sample window "
                f"({self.window_s} s); record longer or pass a shorter SavitzkyGolay(window_s=...)"
            )
        return w

    def __call__(self, t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Smooth ``q`` ``(N, n)`` sampled at ``t`` ``(N,)`` [s].

        Returns
        -------
        q, qd, qdd : (N, n)
            [rad], [rad/s], [rad/s^2].
        trim : int
            Samples at each end whose derivatives come from an edge fit.
        """
        dt_all = np.diff(t)
        dt = float(np.median(dt_all))
        uniform = np.max(np.abs(dt_all - dt)) <= 1e-6 * dt + 1e-12
        if uniform:
            tu, qu = t, q
        else:
            from scipy.interpolate import CubicSpline

            tu = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt)) + 1)
            qu = CubicSpline(t, q, axis=0)(tu)
        w = self.window_samples(dt, tu.size)
        out = [savgol_filter(qu, w, self.polyorder, deriv=d, delta=dt, axis=0, mode="interp") for d in (0, 1, 2)]
        if not uniform:
            from scipy.interpolate import CubicSpline

            out = [CubicSpline(tu, o, axis=0)(t) for o in out]
        return out[0], out[1], out[2], w // 2

    def to_dict(self) -> dict[str, Any]:
        """Plain form for the settings table."""
        return {"kind": "savitzky-golay", "window_s": self.window_s, "polyorder": self.polyorder}


# --------------------------------------------------------------------------- equation filter
@dataclass(frozen=True)
class EquationFilter:
    """The low-pass ``H(s) = 1/(lambda s + 1)^2`` applied to every term of the equation of motion.

    Filtering both sides of 001 eq. (11) by the same linear filter keeps it exact while removing
    the noise that a second derivative of measured ``q`` would carry.  The inertial terms are written
    through the generalised momentum ``p = B(q) q'``:

        ``B q'' + C q' = dp/dt - c(q, q')``,  ``c_l = 1/2 q'^T (dB/dq_l) q'``,

    so ``H[B q'' + C q'] = (s H)[p] - H[c]`` and ``H[D q'] = D (s H)[q]``: only ``q'`` (inside the
    small inertial terms) is taken from the smoother, never ``q''``.  Both filters are discretised
    exactly for inputs linear between samples (``scipy.signal.cont2discrete``, ``method="foh"``) and
    start in steady state at each term's first value (exact for experiments that start at rest).

    Parameters
    ----------
    time_constant_s : [s]
        ``lambda``; about half the fastest time constant of interest (0.1 s for 001's arm).
    """

    time_constant_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise ParameterError(
                f"EquationFilter.time_constant_s: expected > 0 [s], got {self.time_constant_s!r}"
            )

    def coefficients(self, dt: float) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """Discrete ``(b, a)`` of ``H`` and of ``s H`` for the sample step ``dt`` [s]."""
        from scipy.signal import cont2discrete

        lam = self.time_constant_s
        den = [lam * lam, 2.0 * lam, 1.0]
        out = []
        for num in ([1.0], [1.0, 0.0]):
            b, a, _ = cont2discrete((num, den), dt, method="foh")
            out.append((np.ravel(b), np.ravel(a)))
        return out[0], out[1]

    def to_dict(self) -> dict[str, Any]:
        """Plain form for the settings table."""
        return {"kind": "1/(lambda s + 1)^2", "time_constant_s": self.time_constant_s}


def _lfilter(ba: tuple[np.ndarray, np.ndarray], x: np.ndarray, axis: int) -> np.ndarray:
    """Causal filtering along ``axis`` from steady state at the first sample."""
    from scipy.signal import lfilter, lfilter_zi

    b, a = ba
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    zi = lfilter_zi(b, a).reshape((-1,) + (1,) * (x.ndim - 1)) * x[:1]
    y, _ = lfilter(b, a, x, axis=0, zi=zi)
    return np.moveaxis(y, 0, axis)


# --------------------------------------------------------------------------- prepared data
@dataclass(frozen=True, eq=False)
class _Prepared:
    """One experiment with smoothed states, on a uniform clock for the equation error."""

    exp: Experiment
    t_u: np.ndarray  # (N_u,) command times [s], t_u[0] == exp.t[0]
    u: np.ndarray  # (N_u, m) commands, zero-order held
    q0: np.ndarray  # (n,) smoothed initial state [rad]
    qd0: np.ndarray  # (n,) [rad/s]
    t_eq: np.ndarray  # (M,) uniform times of the equation error [s]
    q_raw: np.ndarray  # (M, n) measured q on t_eq (interpolated if the clock is not uniform)
    q_s: np.ndarray  # (M, n) smoothed q
    qd_s: np.ndarray  # (M, n) smoothed q'
    rows: np.ndarray  # (M,) bool: samples whose equations enter the fit
    f_ext: np.ndarray | None  # (M, 2) known force on t_eq [N]


def _command_clock(e: Experiment, cmd: tuple[Any, Any] | None) -> tuple[np.ndarray, np.ndarray]:
    """Commands on their own clock, starting at the experiment's first sample (held value there)."""
    if cmd is None:
        return e.t, e.u
    t_u = np.ravel(np.asarray(cmd[0], dtype=np.float64))
    u = np.asarray(cmd[1], dtype=np.float64)
    if u.ndim == 1:
        u = u[:, None]
    if u.shape != (t_u.size, e.n_actuators):
        raise ShapeError(
            f"commands for experiment {e.name!r}: expected t_u (N_u,) and u (N_u, {e.n_actuators}), "
            f"got {t_u.shape} and {u.shape}"
        )
    if not (np.all(np.isfinite(t_u)) and np.all(np.isfinite(u))) or np.any(np.diff(t_u) <= 0):
        raise DataError(f"commands for experiment {e.name!r}: times must increase strictly and values be finite")
    if t_u[0] > e.t[0]:
        raise DataError(
            f"commands for experiment {e.name!r} start at {t_u[0]} s, after the first sample at {e.t[0]} s; "
            "cut the experiment to start at or after the first command (Experiment.slice)"
        )
    k = int(np.searchsorted(t_u, e.t[0], side="right")) - 1  # command held at the first sample
    later = t_u > e.t[0]
    return np.concatenate([[e.t[0]], t_u[later]]), np.concatenate([u[k:k + 1], u[later]])


def _prepare(experiments: Sequence[Experiment], smoother: SavitzkyGolay,
             commands: Sequence[tuple[Any, Any] | None] | None = None) -> list[_Prepared]:
    out = []
    cmds = list(commands) if commands is not None else [None] * len(experiments)
    if len(cmds) != len(experiments):
        raise ParameterError(
            f"commands: expected one (t_u, u) pair (or None) per experiment ({len(experiments)}), got {len(cmds)}"
        )
    for e, c in zip(experiments, cmds):
        t_u, u = _command_clock(e, c)
        dt_all = np.diff(e.t)
        dt = float(np.median(dt_all))
        if np.max(np.abs(dt_all - dt)) <= 1e-6 * dt:
            t_eq, q_raw, f_ext = e.t, e.q, e.f_ext
            qd_given = e.qd
        else:
            from scipy.interpolate import CubicSpline

            t_eq = e.t[0] + dt * np.arange(int(np.floor((e.t[-1] - e.t[0]) / dt + 1e-9)) + 1)
            q_raw = CubicSpline(e.t, e.q, axis=0)(t_eq)
            idx = np.clip(np.searchsorted(e.t, t_eq, side="right") - 1, 0, e.n_samples - 1)
            f_ext = None if e.f_ext is None else e.f_ext[idx]
            qd_given = None if e.qd is None else CubicSpline(e.t, e.qd, axis=0)(t_eq)
        if qd_given is not None:
            q_s, qd_s, trim = q_raw, qd_given, 0
        else:
            q_s, qd_s, _, trim = smoother(t_eq, q_raw)
        rows = np.zeros(t_eq.size, bool)
        rows[trim: t_eq.size - trim] = True
        if e.qd is not None:
            q0, qd0 = e.q[0], e.qd[0]
        else:
            q0, qd0 = q_s[0], qd_s[0]
        out.append(_Prepared(e, t_u, u, np.asarray(q0), np.asarray(qd0), t_eq, np.asarray(q_raw),
                             np.asarray(q_s), np.asarray(qd_s), rows, f_ext))
    return out


# --------------------------------------------------------------------------- regressor
@dataclass(frozen=True, eq=False)
class Regressor:
    """The equation-error least-squares problem ``min ||F th_f + X(g, tau) th_a - y||``.

    Every row is one segment's filtered equation of motion (:class:`EquationFilter`) at one sample.

    Attributes
    ----------
    F : (R, p)
        Grid-independent columns (stiffness, damping, masses).
    y : (R,)
        Target [N m].
    X : (m, T, G, R)
        Actuator columns ``-H[a_j(q, x_j)]`` for every dead time and gamma of the grid.
    fixed_names : list[str]
        Names of the columns of ``F`` (``"stiffness"``, ``"stiffness[2]"``, ``"damping"``, ``"mass[0]"``).
    gammas : (m, G) [s]
    dead_times : (T,) [s]
    """

    F: np.ndarray
    y: np.ndarray
    X: np.ndarray
    fixed_names: list[str]
    gammas: np.ndarray
    dead_times: np.ndarray


def _actuator_columns(model: PlanarPCC, q: np.ndarray, j: int, x: np.ndarray) -> np.ndarray:
    """``a_j(q, x)`` for filter outputs ``x`` ``(T, G, N)`` at ``q`` ``(N, n)``: ``(T, G, N, n)`` [N m].

    Segment torques: ``x`` on row ``j``.  Tendons: the model's columns are positively homogeneous,
    so ``a_j(q, x) = |x| a_j(q, sign x)`` with the two unit-effort columns evaluated once.
    """
    if model.params.actuation.kind == "segment_torque":
        col = np.zeros(x.shape + (model.n,))
        col[..., j] = x
        return col
    unit = np.zeros((q.shape[0], model.m))
    unit[:, j] = 1.0
    a_plus = model.actuation_per_actuator(q, unit)[..., :, j]  # (N, n)
    a_minus = model.actuation_per_actuator(q, -unit)[..., :, j]
    return np.abs(x)[..., None] * np.where((x >= 0)[..., None], a_plus, a_minus)


def _inertial(model: PlanarPCC, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Momentum ``p = B q'`` and ``c_l = 1/2 q'^T dB/dq_l q'``, each ``(N, n)`` [kg m^2/s], [N m]."""
    p = (model.inertia(q) @ qd[..., None])[..., 0]
    c = 0.5 * np.einsum("nj,njkl,nk->nl", qd, model.inertia_derivative(q), qd)
    return p, c


def build_regressor(
    params: ArmParams,
    prepared: Sequence[_Prepared],
    gammas: np.ndarray,
    dead_times: np.ndarray,
    *,
    share_stiffness: bool,
    share_damping: bool,
    identify_masses: bool,
    scale_reference: ScaleReference | None = None,
    equation_filter: EquationFilter | None = None,
) -> Regressor:
    """Assemble the filtered equation-error problem for all experiments and every grid option.

    Parameters
    ----------
    params
        Geometry, masses (when known), gravity and actuation layout.
    prepared
        Smoothed experiments.
    gammas : (m, G) [s]
        Candidate time constants per actuator.
    dead_times : (T,) [s]
        Candidate dead times.
    share_stiffness, share_damping
        One value for all segments, or one per segment.
    identify_masses
        Treat the segment masses as unknowns (their columns join ``F``).
    scale_reference
        A stiffness, damping or mass of known value moves its column to the target (a known gain is
        handled by the grid, whose target then depends on that actuator's option).
    equation_filter
        The filter applied to every term (default ``EquationFilter()``).

    Returns
    -------
    Regressor
    """
    filt = equation_filter if equation_filter is not None else EquationFilter()
    model = PlanarPCC(params)
    n, m = params.n_segments, params.n_actuators
    eye = np.eye(n)
    unit_models = [PlanarPCC(params.replace(masses=eye[i])) for i in range(n)] if identify_masses else []
    f_blocks: list[np.ndarray] = []
    y_blocks: list[np.ndarray] = []
    x_blocks: list[np.ndarray] = []
    names: list[str] = []
    for p in prepared:
        h, sh = filt.coefficients(float(p.t_eq[1] - p.t_eq[0]))
        r = p.rows
        q_raw, qs, qd = p.q_raw, p.q_s, p.qd_s
        hq = _lfilter(h, q_raw, 0)
        shq = _lfilter(sh, q_raw, 0)
        cols: list[np.ndarray] = []  # each (M, n), filtered
        nm: list[str] = []
        for fam, v, shared in (("stiffness", hq, share_stiffness), ("damping", shq, share_damping)):
            if shared:
                cols.append(v)
                nm.append(fam)
            else:
                for i in range(n):
                    cols.append(v * eye[i])
                    nm.append(f"{fam}[{i}]")
        if p.f_ext is not None:
            seg, s = p.exp.f_ext_point
            y = _lfilter(h, model.external_torque(qs, p.f_ext, int(seg), float(s)), 0)
        else:
            y = np.zeros_like(q_raw)
        if identify_masses:
            for i, um in enumerate(unit_models):
                pm, cm = _inertial(um, qs, qd)
                cols.append(_lfilter(sh, pm, 0) + _lfilter(h, um.gravity(qs) - cm, 0))
                nm.append(f"mass[{i}]")
        else:
            pm, cm = _inertial(model, qs, qd)
            y = y - _lfilter(sh, pm, 0) - _lfilter(h, model.gravity(qs) - cm, 0)
        if scale_reference is not None and scale_reference.parameter != "gain":
            fam = scale_reference.parameter
            shared = (fam == "stiffness" and share_stiffness) or (fam == "damping" and share_damping)
            key = fam if shared else f"{fam}[{scale_reference.index}]"
            if key not in nm:
                raise ParameterError(
                    f"scale_reference: {key} is not a parameter of this fit (index out of range, or "
                    "masses are not identified); choose an existing parameter"
                )
            k = nm.index(key)
            y = y - scale_reference.value * cols.pop(k)
            nm.pop(k)
        f_blocks.append(np.stack([c[r].ravel() for c in cols], axis=1) if cols else np.zeros((int(r.sum()) * n, 0)))
        y_blocks.append(y[r].ravel())
        xs = np.empty((m, dead_times.size, gammas.shape[1], int(r.sum()) * n))
        for j in range(m):
            bank = filter_bank(p.t_eq, p.t_u, p.u[:, j], gammas[j], dead_times)  # (T, G, M)
            col = _lfilter(h, _actuator_columns(model, qs, j, bank), 2)  # (T, G, M, n)
            xs[j] = -col[:, :, r].reshape(dead_times.size, gammas.shape[1], -1)
        x_blocks.append(xs)
        names = nm
    return Regressor(
        F=np.concatenate(f_blocks, axis=0),
        y=np.concatenate(y_blocks),
        X=np.concatenate(x_blocks, axis=-1),
        fixed_names=names,
        gammas=gammas,
        dead_times=dead_times,
    )


# --------------------------------------------------------------------------- the grid
def _tree_costs(
    gram: np.ndarray,
    b: np.ndarray,
    sizes: Sequence[int],
    c0: float,
    chunk_elems: int = 1 << 17,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares residual for every combination of one option per block.

    ``gram`` ``(S, S)`` is the Gram matrix of unit-norm columns (already orthogonal to the fixed
    columns), grouped in consecutive blocks of ``sizes``; ``b`` ``(S,)`` their inner products with
    the (projected) target, ``c0`` its squared norm.  Choosing option ``o_k`` of every block ``k``
    gives the normal matrix ``S_o`` (unit diagonal) and the residual ``c0 - b_o^T S_o^-1 b_o``,
    computed here as ``c0 - ||z||^2`` with ``S_o = L L^T``, ``L z = b_o`` built block by block so that
    a prefix's factor is shared by all its completions.

    Returns
    -------
    cost : (prod(sizes),)
        Residuals in C order over ``(o_0, o_1, ...)``.
    deficient : (prod(sizes),) bool
        A chosen column was (numerically) dependent on the others; the residual is then the
        minimum-norm least-squares one (that column dropped).
    """
    m = len(sizes)
    off = np.concatenate([[0], np.cumsum(sizes)])
    if m == 0:
        return np.array([c0]), np.zeros(1, bool)

    def blk(i: int, k: int) -> np.ndarray:
        return gram[off[i]:off[i + 1], off[k]:off[k + 1]]

    M = 1
    Lrows: list[list[np.ndarray]] = []  # Lrows[i][r], r <= i, each (M,)
    z: list[np.ndarray] = []
    idx: list[np.ndarray] = []
    acc = np.zeros(1)
    bad_acc = np.zeros(1, bool)
    diag = np.diag(gram)  # 1 for unit columns, 0 for a column with nothing outside span(F)
    for k in range(m - 1):
        pk = sizes[k]
        bk = b[off[k]:off[k + 1]]
        lk: list[np.ndarray] = []
        d2 = np.broadcast_to(diag[off[k]:off[k + 1]], (M, pk)).copy()
        zk = np.broadcast_to(bk, (M, pk)).copy()
        for i in range(k):
            s = blk(i, k)[idx[i]]
            for r_ in range(i):
                s = s - Lrows[i][r_][:, None] * lk[r_]
            s = s / Lrows[i][i][:, None]
            lk.append(s)
            d2 -= s * s
            zk -= s * z[i][:, None]
        bad = d2 <= _RANK_TOL
        lam = np.sqrt(np.where(bad, 1.0, d2))
        zk = np.where(bad, 0.0, zk / lam)
        if np.any(bad):
            # a dependent column contributes nothing: zero its coupling so later rows ignore it
            lk = [np.where(bad, 0.0, s) for s in lk]
        Lrows = [[np.repeat(a, pk) for a in row] for row in Lrows]
        Lrows.append([s.ravel() for s in lk] + [lam.ravel()])
        z = [np.repeat(a, pk) for a in z] + [zk.ravel()]
        idx = [np.repeat(a, pk) for a in idx] + [np.tile(np.arange(pk), M)]
        acc = (acc[:, None] + zk * zk).ravel()
        bad_acc = (bad_acc[:, None] | bad).ravel()
        M *= pk
    k = m - 1
    pk = sizes[k]
    bk = b[off[k]:off[k + 1]]
    cost = np.empty(M * pk)
    deficient = np.empty(M * pk, bool)
    step = max(1, chunk_elems // pk)
    blocks_k = [blk(i, k) for i in range(k)]
    for a0 in range(0, M, step):
        sl = slice(a0, min(M, a0 + step))
        lk = []
        d2 = np.broadcast_to(diag[off[k]:off[k + 1]], (sl.stop - sl.start, pk)).copy()
        zk = np.broadcast_to(bk, d2.shape).copy()
        for i in range(k):
            s = blocks_k[i][idx[i][sl]]
            for r_ in range(i):
                s -= Lrows[i][r_][sl, None] * lk[r_]
            s /= Lrows[i][i][sl, None]
            lk.append(s)
            d2 -= s * s
            zk -= s * z[i][sl, None]
        bad = d2 <= _RANK_TOL * np.maximum(diag[off[k]:off[k + 1]], 1.0)
        gain = np.where(bad, 0.0, zk * zk / np.where(bad, 1.0, d2))
        cost[sl.start * pk: sl.stop * pk] = (c0 - acc[sl, None] - gain).ravel()
        deficient[sl.start * pk: sl.stop * pk] = (bad_acc[sl, None] | bad).ravel()
    np.maximum(cost, 0.0, out=cost)
    return cost, deficient


class GridProblem:
    """The equation-error problem prepared for exhaustive grid evaluation.

    Parameters
    ----------
    reg
        The assembled :class:`Regressor`.
    share_gamma
        One gamma for all actuators.
    share_dead_time
        One dead time for all actuators.
    gain_reference
        ``(actuator, value)`` of a known gain, or None.

    Notes
    -----
    Landscape axes (:attr:`axes`): ``"dead_time"`` if shared, ``"gamma"`` if shared, then for each
    actuator ``j`` its own ``"dead_time[j]"`` and ``"gamma[j]"`` (those not shared).
    """

    def __init__(
        self,
        reg: Regressor,
        *,
        share_gamma: bool = False,
        share_dead_time: bool = True,
        gain_reference: tuple[int, float] | None = None,
    ) -> None:
        self.reg = reg
        m, T, G, R = reg.X.shape
        self.m, self.T, self.G = m, T, G
        self.share_gamma = share_gamma
        self.share_dead_time = share_dead_time
        self.gain_reference = gain_reference
        F = reg.F
        if F.shape[1]:
            u, s, _ = np.linalg.svd(F, full_matrices=False)
            keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros(s.size, bool)
            self._U = u[:, keep]
        else:
            self._U = np.zeros((R, 0))
        self.fixed_rank = self._U.shape[1]
        U = self._U
        Xf = reg.X.reshape(m * T * G, R)
        Xt = Xf - (Xf @ U) @ U.T  # projected onto the complement of span(F)
        yt = reg.y - U @ (U.T @ reg.y)
        nu = np.linalg.norm(Xt, axis=1)
        scale = np.where(nu > 0, nu, 1.0)
        Xn = Xt / scale[:, None]
        self.nu = nu
        self.gram = Xn @ Xn.T
        self.b0 = Xn @ yt
        self.c0 = float(yt @ yt)
        self.yy = float(reg.y @ reg.y)
        self.zero_col = nu <= 1e-12 * max(float(np.max(nu)), 1e-300)
        # axes of the landscape
        axes: list[tuple[str, int]] = []
        if share_dead_time:
            axes.append(("dead_time", T))
        if share_gamma:
            axes.append(("gamma", G))
        for j in range(m):
            if not share_dead_time:
                axes.append((f"dead_time[{j}]", T))
            if not share_gamma:
                axes.append((f"gamma[{j}]", G))
        self.axes = [a for a, _ in axes]
        self.shape = tuple(s for _, s in axes)
        self.size = int(np.prod(self.shape)) if self.shape else 1

    # ------------------------------------------------------------------ indexing
    def col(self, j: int, a: int, b: int) -> int:
        """Flat column index of actuator ``j`` with dead-time index ``a`` and gamma index ``b``."""
        return (j * self.T + a) * self.G + b

    def decode(self, flat: int) -> tuple[np.ndarray, np.ndarray]:
        """Grid point -> (dead-time indices ``(m,)``, gamma indices ``(m,)``)."""
        coords = dict(zip(self.axes, np.unravel_index(int(flat), self.shape))) if self.shape else {}
        a = np.array([coords["dead_time"] if self.share_dead_time else coords[f"dead_time[{j}]"]
                      for j in range(self.m)], dtype=int)
        b = np.array([coords["gamma"] if self.share_gamma else coords[f"gamma[{j}]"]
                      for j in range(self.m)], dtype=int)
        return a, b

    def encode(self, a: Sequence[int], b: Sequence[int]) -> int:
        """Inverse of :meth:`decode`."""
        coords = []
        for name in self.axes:
            if name == "dead_time":
                coords.append(a[0])
            elif name == "gamma":
                coords.append(b[0])
            else:
                fam, j = name[:-1].split("[")
                coords.append(a[int(j)] if fam == "dead_time" else b[int(j)])
        return int(np.ravel_multi_index(coords, self.shape)) if coords else 0

    # ------------------------------------------------------------------ evaluation
    def costs(self) -> tuple[np.ndarray, np.ndarray]:
        """Equation-error residual sum of squares at every grid point.

        Returns
        -------
        cost : shape :attr:`shape` [N^2 m^2]
        deficient : same shape, bool
        """
        m, T, G = self.m, self.T, self.G
        ref = self.gain_reference
        inner = [j for j in range(m) if ref is None or j != ref[0]]
        own_t = 1 if self.share_dead_time else T
        own_g = 1 if self.share_gamma else G
        outer_dims: list[int] = []
        if self.share_dead_time:
            outer_dims.append(T)
        if self.share_gamma:
            outer_dims.append(G)
        if ref is not None:
            outer_dims += [own_t, own_g]
        inner_sizes = [own_t * own_g] * len(inner)
        n_inner = int(np.prod(inner_sizes)) if inner_sizes else 1
        out = np.empty((int(np.prod(outer_dims)) if outer_dims else 1, n_inner))
        bad = np.empty(out.shape, bool)
        for oi, oc in enumerate(itertools.product(*[range(d) for d in outer_dims])):
            oc = list(oc)
            sa = oc.pop(0) if self.share_dead_time else None
            sb = oc.pop(0) if self.share_gamma else None
            cols = []
            for _j in inner:
                ta = [sa] if sa is not None else range(T)
                tb = [sb] if sb is not None else range(G)
                cols.append([self.col(_j, a, b_) for a in ta for b_ in tb])
            allc = np.concatenate(cols) if cols else np.zeros(0, int)
            b = self.b0[allc].copy()
            c0 = self.c0
            if ref is not None:
                ra = sa if sa is not None else oc[0]
                rb = sb if sb is not None else oc[1]
                rc = self.col(ref[0], ra, rb)
                v = ref[1] * self.nu[rc]
                b -= v * self.gram[allc, rc]
                c0 = self.c0 - 2.0 * v * self.b0[rc] + v * v
            gram = self.gram[np.ix_(allc, allc)]
            cost, defi = _tree_costs(gram, b, inner_sizes, c0)
            out[oi] = cost
            bad[oi] = defi
        # reshape to outer + inner axes, then to the canonical axis order
        inner_axes: list[str] = []
        inner_shape: list[int] = []
        for j in inner:
            if not self.share_dead_time:
                inner_axes.append(f"dead_time[{j}]")
                inner_shape.append(T)
            if not self.share_gamma:
                inner_axes.append(f"gamma[{j}]")
                inner_shape.append(G)
        outer_axes: list[str] = []
        if self.share_dead_time:
            outer_axes.append("dead_time")
        if self.share_gamma:
            outer_axes.append("gamma")
        if ref is not None:
            if not self.share_dead_time:
                outer_axes.append(f"dead_time[{ref[0]}]")
            if not self.share_gamma:
                outer_axes.append(f"gamma[{ref[0]}]")
        full_axes = outer_axes + inner_axes
        full_shape = [self.shape[self.axes.index(a)] for a in full_axes]
        cost = out.reshape(full_shape) if full_shape else out.reshape(())
        defi = bad.reshape(full_shape) if full_shape else bad.reshape(())
        order = [full_axes.index(a) for a in self.axes]
        return np.transpose(cost, order), np.transpose(defi, order)

    def design(self, a: Sequence[int], b: Sequence[int]) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Full regressor at one grid point: ``(Phi (R, p + m'), target (R,), actuator order)``.

        The known-gain actuator (if any) is folded into the target and left out of ``Phi``.
        """
        ref = self.gain_reference
        acts = [j for j in range(self.m) if ref is None or j != ref[0]]
        X = np.stack([self.reg.X[j, a[j], b[j]] for j in acts], axis=1) if acts else np.zeros((self.reg.y.size, 0))
        y = self.reg.y
        if ref is not None:
            y = y - ref[1] * self.reg.X[ref[0], a[ref[0]], b[ref[0]]]
        return np.concatenate([self.reg.F, X], axis=1), y, acts

    def direct_cost(self, a: Sequence[int], b: Sequence[int]) -> float:
        """Residual sum of squares at one grid point by ``numpy.linalg.lstsq`` (for checks)."""
        phi, y, _ = self.design(a, b)
        theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
        r = phi @ theta - y
        return float(r @ r)


def grid_costs(problem: GridProblem) -> np.ndarray:
    """Equation-error residual over the whole grid (shape ``problem.shape``)."""
    return problem.costs()[0]


# --------------------------------------------------------------------------- constrained LS
class _PositiveLS:
    """``min ||R th - z||^2  s.t.  th >= 0`` with cvxpy, built once (Parameters, CLARABEL)."""

    def __init__(self, p: int) -> None:
        import cvxpy as cp

        self.p = p
        self._R = cp.Parameter((p, p))
        self._z = cp.Parameter(p)
        self._th = cp.Variable(p)
        self._prob = cp.Problem(cp.Minimize(cp.sum_squares(self._R @ self._th - self._z)), [self._th >= 0])
        self._cp = cp

    def solve(self, phi: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
        scale = np.linalg.norm(phi, axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        qm, rm = np.linalg.qr(phi / scale)
        z = qm.T @ y
        self._R.value = rm
        self._z.value = z
        try:
            self._prob.solve(solver="CLARABEL")
        except self._cp.error.SolverError:
            self._prob.solve(solver="SCS")
        th = np.maximum(np.asarray(self._th.value, dtype=np.float64), 0.0) / scale
        r = phi @ th - y
        return th, float(r @ r)


# --------------------------------------------------------------------------- output error
@dataclass(frozen=True, eq=False)
class _Layout:
    """Maps the output-error parameter vector to ArmParams (log scale for positive families)."""

    names: list[str]  # e.g. "stiffness", "damping[1]", "gain[0]", "gamma[0]", "dead_time"
    base: ArmParams
    share_stiffness: bool
    share_damping: bool
    share_gamma: bool
    share_dead_time: bool
    identify_masses: bool
    fit_dead_time: bool
    fixed: dict[str, float] = field(default_factory=dict)  # known values: zero-width intervals
    held: dict[str, float] = field(default_factory=dict)  # not identified at all (no interval)

    def is_log(self, name: str) -> bool:
        return name.split("[")[0] in ("stiffness", "damping", "gain", "mass")

    def unpack(self, p: np.ndarray) -> ArmParams:
        vals = {nm: (math.exp(v) if self.is_log(nm) else v) for nm, v in zip(self.names, p)}
        vals.update(self.held)
        vals.update(self.fixed)
        return self.to_params(vals)

    def to_params(self, vals: dict[str, float]) -> ArmParams:
        n, m = self.base.n_segments, self.base.n_actuators

        def fam(name: str, count: int, shared: bool, default: np.ndarray) -> np.ndarray:
            if shared and name in vals:
                return np.full(count, vals[name])
            return np.array([vals.get(f"{name}[{i}]", default[i]) for i in range(count)])

        act = self.base.actuation
        return self.base.replace(
            stiffness=fam("stiffness", n, self.share_stiffness, self.base.stiffness),
            damping=fam("damping", n, self.share_damping, self.base.damping),
            masses=fam("mass", n, False, self.base.masses),
            actuation_gain=fam("gain", m, False, act.gain),
            actuation_gamma=np.maximum(fam("gamma", m, self.share_gamma, act.gamma), 0.0),
            actuation_dead_time=np.maximum(fam("dead_time", m, self.share_dead_time, act.dead_time), 0.0),
        )

    def pack(self, params: ArmParams) -> np.ndarray:
        out = []
        for nm in self.names:
            f, i = (nm.split("[")[0], int(nm.split("[")[1][:-1])) if "[" in nm else (nm, 0)
            v = {
                "stiffness": params.stiffness, "damping": params.damping, "mass": params.masses,
                "gain": params.actuation.gain, "gamma": params.actuation.gamma,
                "dead_time": params.actuation.dead_time,
            }[f][i]
            out.append(math.log(max(float(v), 1e-300)) if self.is_log(nm) else float(v))
        return np.array(out)


def _make_layout(
    base: ArmParams,
    *,
    share_stiffness: bool,
    share_damping: bool,
    share_gamma: bool,
    share_dead_time: bool,
    identify_masses: bool,
    fit_dead_time: bool,
    scale_reference: ScaleReference | None,
    fixed_gamma: np.ndarray | None = None,
    fixed_dead_time: float | None = None,
) -> _Layout:
    n, m = base.n_segments, base.n_actuators
    names: list[str] = []
    names += ["stiffness"] if share_stiffness else [f"stiffness[{i}]" for i in range(n)]
    names += ["damping"] if share_damping else [f"damping[{i}]" for i in range(n)]
    if identify_masses:
        names += [f"mass[{i}]" for i in range(n)]
    names += [f"gain[{j}]" for j in range(m)]
    fixed: dict[str, float] = {}
    if fixed_gamma is None:
        names += ["gamma"] if share_gamma else [f"gamma[{j}]" for j in range(m)]
    else:  # held at known values (e.g. from the actuators' recorded outputs)
        fixed.update({f"gamma[{j}]": float(fixed_gamma[j]) for j in range(m)})
    if fit_dead_time:
        names += ["dead_time"] if share_dead_time else [f"dead_time[{j}]" for j in range(m)]
    held: dict[str, float] = {}
    if not fit_dead_time and fixed_dead_time is not None:  # the single value of the grid, not the guess's
        held.update({f"dead_time[{j}]": float(fixed_dead_time) for j in range(m)})
    if scale_reference is not None:
        fam = scale_reference.parameter
        shared = (fam == "stiffness" and share_stiffness) or (fam == "damping" and share_damping)
        key = fam if shared else f"{fam}[{scale_reference.index}]"
        if key not in names:
            raise ParameterError(
                f"scale_reference: {key} is not a parameter of this fit; check its index and identify_masses"
            )
        names.remove(key)
        fixed[key] = float(scale_reference.value)
    return _Layout(names, base, share_stiffness, share_damping, share_gamma, share_dead_time,
                   identify_masses, fit_dead_time, fixed, held)


#: Integration tolerances of the output-error simulations: tight enough that central differences
#: with a 1e-4 step are smooth (steps of 1e-4 and 2e-4 agree to ~5e-5 of the derivative on 001).
SIM_RTOL = 1e-7
SIM_ATOL = 1e-9
#: Step budget of one output-error simulation: ``OE_MAX_STEPS + OE_MAX_STEPS_PER_S * duration``.
#: Plausible parameters need a few hundred steps per record (a 4 s step: ~220; random steps every
#: 0.1 s: ~200 per second); a parameter set far outside (a stiffness of 1e5 N m/rad, reached by a
#: wide interval end or a long trust-region step) can need millions and minutes.  Past the budget
#: the run fails and gets the penalty residual, like any set that cannot be simulated.
OE_MAX_STEPS = 20_000
OE_MAX_STEPS_PER_S = 5_000


def _external_pulses(e: Experiment) -> tuple[Any, ...]:
    """A recorded point force as zero-order-held :class:`~sysid.simulate.contact.PointForcePulse` pieces.

    On the force's own clock (``Experiment.f_ext_record``) where there is one, else on ``t``.
    """
    if e.f_ext is None:
        return ()
    from sysid.simulate.contact import PointForcePulse

    seg, s = int(e.f_ext_point[0]), float(e.f_ext_point[1])
    t, f = (e.t, e.f_ext) if e.f_ext_record is None else e.f_ext_record
    change = np.flatnonzero(np.any(np.diff(f, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [f.shape[0]]])
    pulses = []
    for a, b in zip(starts, ends):
        if not np.any(f[a] != 0):
            continue
        t1 = math.inf if b >= f.shape[0] else float(t[b])
        pulses.append(PointForcePulse(segment=seg, s=s, t_start=float(t[a]), t_end=t1,
                                      force=(float(f[a, 0]), float(f[a, 1]))))
    return tuple(pulses)


def rest_state(params: ArmParams, u0: np.ndarray, f0: np.ndarray | None = None,
               f_point: tuple[int, float] | None = None, q_guess: np.ndarray | None = None) -> np.ndarray:
    """Static equilibrium ``K q + G(q) = A(q, gain * u0) + J(q)^T f0`` [rad] (001 eq. 11 at rest).

    Parameters
    ----------
    params
        The arm.
    u0 : (m,) [command unit]
        Held commands (the filters at rest there: ``x = u0``).
    f0 : (2,) [N], optional
        Constant external point force at ``f_point``.
    f_point : (segment, s)
    q_guess : (n,) [rad], optional
        Starting point of the Newton iteration (default: the linear solution without gravity).

    Returns
    -------
    (n,) [rad]

    Raises
    ------
    DataError
        When no equilibrium is found (e.g. a load larger than the arm can carry).
    """
    from scipy.optimize import root

    model = PlanarPCC(params)
    effort = params.actuation.gain * np.asarray(u0, dtype=np.float64)
    has_f = f0 is not None and np.any(np.asarray(f0) != 0)
    k = np.asarray(params.stiffness)
    if params.gravity is None and not has_f and params.actuation.kind == "segment_torque":
        return effort / k  # exact: level plane, torques only
    if not np.any(effort) and not has_f and params.gravity is None:
        return np.zeros(params.n_segments)

    def resid(q: np.ndarray) -> np.ndarray:
        r = k * q + model.gravity(q) - model.actuation(q, effort)
        if has_f:
            r = r - model.external_torque(q, np.asarray(f0, dtype=np.float64), int(f_point[0]), float(f_point[1]))
        return r / k

    q_start = np.zeros(params.n_segments) if q_guess is None else np.asarray(q_guess, dtype=np.float64)
    sol = root(resid, q_start, method="hybr", tol=1e-12)
    if not np.all(np.isfinite(sol.x)) or np.max(np.abs(resid(sol.x))) > 1e-9:  # [rad] equivalent
        raise DataError(
            f"no static equilibrium found for the initial command/load ({sol.message}); pass "
            "initial_state='measured' or check the load"
        )
    return sol.x


def _initial_state(params: ArmParams, p: _Prepared, mode: str) -> tuple[np.ndarray, np.ndarray]:
    if mode == "measured":
        return p.q0, p.qd0
    f0 = None if p.exp.f_ext is None else p.exp.f_ext[0]
    q0 = rest_state(params, p.u[0], f0, p.exp.f_ext_point, q_guess=p.q0)
    return q0, np.zeros_like(q0)


def _simulate_q(params: ArmParams, prepared: Sequence[_Prepared], initial_state: str = "rest") -> list[np.ndarray]:
    """Simulated ``q`` ``(N, n)`` at each experiment's sample times.

    ``initial_state="rest"``: each experiment starts at rest in the model's equilibrium under its
    first command and load; ``"measured"``: from the smoothed ``q, q'`` at its first sample.
    """
    from sysid.simulate.integrator import simulate

    out = []
    for p in prepared:
        e = p.exp
        q0, qd0 = _initial_state(params, p, initial_state)
        res = simulate(params, p.t_u, p.u, float(e.t[-1]), t_out=e.t, q0=q0, qd0=qd0,
                       external=_external_pulses(e), rtol=SIM_RTOL, atol=SIM_ATOL)
        out.append(np.asarray(res.q))
    return out


def simulate_experiments(
    params: ArmParams,
    experiments: Sequence[Experiment],
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    initial_state: Literal["rest", "measured"] = "rest",
) -> list[np.ndarray]:
    """The arm simulated on each experiment's commands and known load, as the output-error fit does.

    Parameters
    ----------
    params
        The arm.
    experiments
        Recorded experiments (their ``t``, commands and ``f_ext``/``f_ext_record``).
    commands
        Optional exact command records per experiment, as for :meth:`ArmIdentifier.fit`.
    initial_state
        ``"rest"``: each starts at rest in the model's equilibrium under its first command and
        load; ``"measured"``: from the smoothed ``q, q'`` at its first sample.

    Returns
    -------
    list of (N_i, n) [rad]
        Simulated ``q`` at each experiment's sample times.
    """
    if initial_state not in ("rest", "measured"):
        raise ParameterError(f"initial_state: expected 'rest' or 'measured', got {initial_state!r}")
    return _simulate_q(params, _prepare(list(experiments), SavitzkyGolay(), commands), initial_state)


class _OutputError:
    """Output-error residuals ``q_sim(x) - q_meas`` of a set of experiments, batched over ``x``.

    Perturbed parameter sets (finite-difference Jacobians) are simulated together with
    :func:`sysid.simulate.integrator.simulate_batch`, on ``n_workers`` threads.
    """

    _PENALTY = 1e3  # [rad] residual of a parameter set that cannot be simulated

    def __init__(self, layout: _Layout, prepared: Sequence[_Prepared], initial_state: str, n_workers: int,
                 lo: np.ndarray, hi: np.ndarray, step: float = 1e-4) -> None:
        self.layout = layout
        self.prepared = list(prepared)
        self.initial_state = initial_state
        self.n_workers = n_workers
        self.lo, self.hi = lo, hi
        self.step = step
        self.meas = np.concatenate([p.exp.q.ravel() for p in self.prepared])
        self._cache: tuple[bytes, np.ndarray] | None = None
        #: parameter sets simulated so far, and the output RMS [rad] at the latest :meth:`fun` point
        self.n_simulated = 0
        self.last_rms = math.nan
        #: called after every batch (progress reporting)
        self.monitor: Callable[[], None] | None = None

    def batch(self, xs: np.ndarray) -> np.ndarray:
        """Residuals ``(B, N_res)`` for coordinate vectors ``xs`` ``(B, p)``."""
        from sysid.simulate.integrator import simulate_batch

        xs = np.atleast_2d(xs)
        out = np.full((xs.shape[0], self.meas.size), self._PENALTY)
        params: list[ArmParams | None] = []
        for x in xs:
            try:
                params.append(self.layout.unpack(x))
            except ParameterError:
                params.append(None)
        offset = 0
        for pr in self.prepared:
            e = pr.exp
            size = e.q.size
            ok, q0s, qd0s = [], [], []
            for i, par in enumerate(params):
                if par is None:
                    continue
                try:
                    q0, qd0 = _initial_state(par, pr, self.initial_state)
                except DataError:
                    params[i] = None
                    continue
                ok.append(i)
                q0s.append(q0)
                qd0s.append(qd0)
            if ok:
                kw = {"t_out": e.t, "external": _external_pulses(e), "rtol": SIM_RTOL, "atol": SIM_ATOL,
                      "max_steps": int(OE_MAX_STEPS + OE_MAX_STEPS_PER_S * max(float(e.t[-1] - pr.t_u[0]), 0.0))}
                try:
                    res = simulate_batch([params[i] for i in ok], pr.t_u, pr.u, float(e.t[-1]), q0=np.array(q0s),
                                         qd0=np.array(qd0s), n_workers=self.n_workers, **kw)
                except (ParameterError, DataError):  # one run failed: run them one by one
                    res = []
                    for k, i in enumerate(ok):
                        try:
                            res.append(simulate_batch([params[i]], pr.t_u, pr.u, float(e.t[-1]), q0=q0s[k],
                                                      qd0=qd0s[k], **kw)[0])
                        except (ParameterError, DataError):
                            res.append(None)
                for i, r in zip(ok, res):
                    if r is not None:
                        out[i, offset:offset + size] = np.asarray(r.q).ravel() - e.q.ravel()
            offset += size
        self.n_simulated += xs.shape[0]
        if self.monitor is not None:
            self.monitor()
        return np.where(np.isfinite(out), out, self._PENALTY)

    def fun(self, x: np.ndarray) -> np.ndarray:
        """Residual at one ``x`` (cached for the Jacobian that follows)."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        r = self.batch(x[None, :])[0]
        self._cache = (key, r)
        self.last_rms = float(math.sqrt(np.mean(r**2))) if r.size else math.nan
        return r

    def jac(self, x: np.ndarray, *_: Any) -> np.ndarray:
        """Forward differences (step ``step`` in each coordinate, backwards at an upper bound)."""
        f0 = self.fun(x)
        h = np.where(x + self.step <= self.hi, self.step, -self.step)
        xs = x[None, :] + np.diag(h)
        return ((self.batch(xs) - f0[None, :]) / h[:, None]).T

    def central_jac(self, x: np.ndarray) -> np.ndarray:
        """Central differences (one-sided where a bound is in the way), for the covariance."""
        xp = np.minimum(x + self.step, self.hi)
        xm = np.maximum(x - self.step, self.lo)
        p = x.size
        xs = np.concatenate([np.tile(x, (p, 1)), np.tile(x, (p, 1))])
        xs[np.arange(p), np.arange(p)] = xp
        xs[p + np.arange(p), np.arange(p)] = xm
        r = self.batch(xs)
        den = xp - xm
        jac = (r[:p] - r[p:]) / np.where(den > 0, den, 1.0)[:, None]
        jac[den <= 0] = 0.0
        return jac.T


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
    dead_time_grid : (T,) [s]
        Candidate dead times; default ``(0,)`` (no dead time; not refined).
    share_stiffness, share_damping
        One stiffness / damping for all segments (001) or one per segment.
    share_gamma
        One time constant for all actuators.
    share_dead_time
        One dead time for all actuators.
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
        A known parameter value fixing the absolute scale (:class:`ScaleReference`).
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
        The grid point chosen by equation error (``gamma_s``, ``dead_time_s``, ``cost``).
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
        share_dead_time: bool = True,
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
    ) -> None:
        self.params_guess = params_guess
        self.gamma_grid = gamma_grid
        self.dead_time_grid = dead_time_grid
        self.share_stiffness = share_stiffness
        self.share_damping = share_damping
        self.share_gamma = share_gamma
        self.share_dead_time = share_dead_time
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

    # ------------------------------------------------------------------ settings
    def get_params(self) -> dict[str, Any]:
        """Hyperparameters (scikit-learn convention)."""
        keys = ("gamma_grid", "dead_time_grid", "share_stiffness", "share_damping", "share_gamma",
                "share_dead_time", "identify_masses", "fix_gamma", "gamma_std", "refine", "n_refine", "scale_reference", "initial_state", "smoother", "equation_filter",
                "gamma_bounds", "dead_time_bounds", "max_nfev", "n_workers", "n_bootstrap", "level", "random_state",
                "keep_landscape", "progress", "progress_every_s")
        return {"params_guess": self.params_guess} | {k: getattr(self, k) for k in keys}

    def _say(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)

    def _monitor(self, oe: _OutputError, label: str) -> Callable[[], None] | None:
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
                          "progress_every_s", "gamma_std")}
        if self.gamma_std is not None:
            s["gamma_std"] = np.asarray(self.gamma_std, dtype=np.float64).tolist()
        s["gamma_grid"] = gammas.tolist() if gammas.ndim == 1 or not np.allclose(gammas, gammas[0]) \
            else gammas[0].tolist()
        s["dead_time_grid"] = taus.tolist()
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
        taus = np.atleast_1d(np.asarray(self.dead_time_grid, dtype=np.float64))
        if taus.ndim != 1 or taus.size < 1 or not np.all(np.isfinite(taus)) or np.any(taus < 0):
            raise ParameterError("dead_time_grid: expected a non-empty 1-D array of values >= 0 [s]")
        if not isinstance(self.n_refine, int) or self.n_refine < 1:
            raise ParameterError(f"n_refine: expected an integer >= 1, got {self.n_refine!r}")
        if self.initial_state not in ("rest", "measured"):
            raise ParameterError(f"initial_state: expected 'rest' or 'measured', got {self.initial_state!r}")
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
        exps = list(experiments)
        base = self.params_guess
        prepared = _prepare(exps, self._smoother(), commands)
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
        problem = GridProblem(reg, share_gamma=self.share_gamma, share_dead_time=self.share_dead_time,
                              gain_reference=gain_ref)
        t0 = time.perf_counter()
        cost, deficient = problem.costs()
        grid_seconds = time.perf_counter() - t0
        starts = self._select(problem, cost, deficient)
        best = starts[0]
        a_best, b_best = problem.decode(best["flat"])
        self._say(f"grid: {cost.size:,} point{'s' if cost.size != 1 else ''} in {grid_seconds:.2f} s; best gamma = "
                  f"{np.round([gammas[j, b_best[j]] for j in range(base.n_actuators)], 4).tolist()} s, "
                  f"equation-error RMS {math.sqrt(best['cost'] / max(reg.y.size, 1)):.3g} N m")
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
            "dead_time_s": [float(taus[a_best[j]]) for j in range(base.n_actuators)],
            "cost": float(best["cost"]),
        }
        layout = _make_layout(
            base, share_stiffness=self.share_stiffness, share_damping=self.share_damping,
            share_gamma=self.share_gamma, share_dead_time=self.share_dead_time,
            identify_masses=self.identify_masses, fit_dead_time=taus.size > 1, scale_reference=ref,
            fixed_gamma=gammas[:, 0] if self.fix_gamma else None,
            fixed_dead_time=float(taus[0]) if taus.size == 1 else None,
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
                     grid_seconds, exps)
        return self

    # ------------------------------------------------------------------ selection
    def _select(self, problem: GridProblem, cost: np.ndarray, deficient: np.ndarray) -> list[dict[str, Any]]:
        """Best constrained grid points, distinct (not grid neighbours), by branch and bound."""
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
        solver: _PositiveLS | None = None
        evaluated: list[dict[str, Any]] = []
        max_eval = 400
        for n_eval, fi in enumerate(top):
            lower = float(flat[fi])
            done = sorted(evaluated, key=lambda d: d["cost"])
            chosen = _distinct(problem, done, self.n_refine)
            if len(chosen) >= self.n_refine and chosen[-1]["cost"] <= lower:
                break
            if n_eval >= max_eval and chosen:
                break
            a, b = problem.decode(int(fi))
            phi, y, acts = problem.design(a, b)
            theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
            constrained = False
            if np.any(theta < 0):
                if solver is None:
                    solver = _PositiveLS(phi.shape[1])
                theta, c = solver.solve(phi, y)
                constrained = True
            else:
                r = phi @ theta - y
                c = float(r @ r)
            names = list(problem.reg.fixed_names) + [f"gain[{j}]" for j in acts]
            evaluated.append({"flat": int(fi), "cost": c, "theta": theta, "phi": phi, "names": names,
                              "constrained": constrained, "lower": lower})
        done = sorted(evaluated, key=lambda d: d["cost"])
        return _distinct(problem, done, self.n_refine)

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
            vals[f"dead_time[{j}]"] = float(reg.dead_times[a[j]])
        k = vals.get("stiffness")
        stiff = np.full(n, k) if k is not None else np.array([vals[f"stiffness[{i}]"] for i in range(n)])
        if np.any(stiff <= 0):
            raise NotIdentifiableError(
                "the equation error gives a non-positive stiffness: the response does not behave like a "
                "spring-loaded arm; check the signs of q and u (q > 0 must bend towards +y) and the units"
            )
        lay = _Layout([], base, self.share_stiffness, self.share_damping, False, False, self.identify_masses, True)
        return lay.to_params(vals)

    # ------------------------------------------------------------------ refinement
    def _refine(
        self,
        layout: _Layout,
        prepared: Sequence[_Prepared],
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
        oe = _OutputError(layout, prepared, self.initial_state, self.n_workers, lo_a, hi_a)
        best: tuple[float, np.ndarray] | None = None
        for i, s in enumerate(starts, 1):
            a, b = problem.decode(s["flat"])
            p_start = self._params_from_theta(problem, s["theta"], a, b)
            x0 = np.clip(layout.pack(_floor_positive(p_start)), lo_a, hi_a)
            label = f"refine {i}/{len(starts)}"
            self._say(f"{label}: output error from the grid point of equation-error cost {s['cost']:.4g}, "
                      f"{len(layout.names)} parameters, at most {self.max_nfev} iterations")
            oe.monitor = self._monitor(oe, label)
            sol = least_squares(oe.fun, x0, jac=oe.jac, bounds=(lo_a, hi_a), method="trf",
                                x_scale=_x_scale(layout, g_bounds), max_nfev=self.max_nfev, xtol=1e-10, ftol=1e-10)
            oe.monitor = None
            self._say(f"{label}: output RMS {1e3 * math.sqrt(2 * sol.cost / max(sol.fun.size, 1)):.4f} mrad after "
                      f"{sol.nfev} iterations, {oe.n_simulated} simulations in all")
            self.refinements_.append({
                "start_grid_cost": float(s["cost"]),
                "start": layout.unpack(x0).to_toml_dict()["arm"],
                "output_cost": float(2 * sol.cost),
                "nfev": int(sol.nfev),
                "njev": int(sol.njev) if sol.njev is not None else 0,
                "status": int(sol.status),
            })
            if best is None or 2 * sol.cost < best[0]:
                best = (2 * sol.cost, sol.x)
        x = best[1] if best is not None else layout.pack(_floor_positive(self.equation_error_params_))
        r = oe.fun(x)
        self._say(f"intervals: central-difference Jacobian ({2 * x.size} simulations)")
        jac = oe.central_jac(x)
        return layout.unpack(x), {"x": x, "residual": r, "jacobian": jac, "names": list(layout.names),
                                  "n_per_exp": [p.exp.q.size for p in prepared], "fun": oe.fun,
                                  "batch": oe.batch, "bounds": (lo_a, hi_a), "model": oe}

    # ------------------------------------------------------------------ results
    def _finish(
        self,
        final: ArmParams,
        layout: _Layout,
        prepared: Sequence[_Prepared],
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
    ) -> None:
        m = final.n_actuators
        if oe is not None:
            an = ident.output_error_analysis(
                oe["x"], oe["jacobian"], oe["residual"], oe["names"],
                log_mask=[layout.is_log(nm) for nm in oe["names"]], level=self.level,
                scale_fixed=self.scale_reference is not None,
            )
        else:
            phi, names, theta = best["phi"], best["names"], best["theta"]
            y = problem.design(*problem.decode(best["flat"]))[1]
            an = ident.linear_analysis(theta, phi, phi @ theta - y, names, level=self.level,
                                       scale_fixed=self.scale_reference is not None)
        intervals = ident.family_intervals(an, final, layout_fixed=layout.fixed, level=self.level)
        if self.fix_gamma and self.gamma_std is not None:  # the held values' own uncertainty
            sd = np.asarray(self.gamma_std, dtype=np.float64)
            half = ident._z(self.level) * np.where(np.isfinite(sd), sd, 0.0)
            g = final.actuation.gamma
            intervals["gamma_s"] = Interval(estimate=g, low=np.maximum(g - half, 0.0), high=g + half, std=sd,
                                            unit="s", log_scale=False, level=self.level, method="held (given std)")
        ratios = ident.ratio_intervals(an, final, level=self.level, share_stiffness=self.share_stiffness,
                                       fixed=layout.fixed)
        diag: dict[str, Any] = {
            "equation_error": {k: v for k, v in eq_diag.items() if k != "rank_message"},
            "grid_point_constrained": bool(best["constrained"]),
            "grid_deficient_fraction": float(np.mean(deficient)),
        }
        diag.update(an["diagnostics"])
        if oe is not None:
            self._say("intervals: checking the interval ends by simulation")
            oe["model"].monitor = self._monitor(oe["model"], "intervals")
            diag["interval_check"] = ident.interval_check(oe["fun"], an, oe["bounds"], level=self.level,
                                                          batch=oe["batch"])
            oe["model"].monitor = None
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
            metrics.update({"output_rmse_rad": rmse.tolist(), "output_fit_percent": fit.tolist(),
                            "output_rms_rad": float(math.sqrt(np.mean(res**2)))})
        marg = _marginals(problem, cost, m)
        a_best, b_best = problem.decode(best["flat"])
        land = LandscapeSummary(
            gamma_grid=gammas[0] if np.allclose(gammas, gammas[0]) else gammas,
            dead_time_grid=taus,
            marginal_min=marg,
            best_gamma=np.array([gammas[j, b_best[j]] for j in range(m)]),
            best_dead_time=np.array([taus[a_best[j]] for j in range(m)]),
            best_cost=float(best["cost"]),
            n_points=int(cost.size),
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
        self.result_ = FitResult(
            params=final, intervals=intervals, ratio_intervals=ratios, diagnostics=diag, metrics=metrics,
            settings=self._settings(gammas, taus), landscape=land, bootstrap_intervals=boot,
        )

    def _bootstrap(self, layout: _Layout, prepared: Sequence[_Prepared], final: ArmParams,
                   exps: list[Experiment]) -> dict[str, Interval]:
        lo = np.array([-np.inf if layout.is_log(nm) else 0.0 for nm in layout.names])
        hi = np.full(lo.size, np.inf)

        count = [0]

        def refit(idx: np.ndarray) -> ArmParams:
            count[0] += 1
            self._say(f"bootstrap {count[0]}/{self.n_bootstrap}: refit on records {idx.tolist()}")
            oe = _OutputError(layout, [prepared[i] for i in idx], self.initial_state, self.n_workers, lo, hi)
            sol = least_squares(oe.fun, layout.pack(final), jac=oe.jac, bounds=(lo, hi), method="trf",
                                max_nfev=self.max_nfev, xtol=1e-10, ftol=1e-10)
            return layout.unpack(sol.x)

        fams = ["stiffness", "damping", "gain", "gamma"] + (["mass"] if self.identify_masses else []) + (
            ["dead_time"] if layout.fit_dead_time else [])
        return ident.bootstrap_intervals(refit, len(exps), self.n_bootstrap, final,
                                         seed=self.random_state, level=self.level, families=fams)


# --------------------------------------------------------------------------- helpers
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


def _x_scale(layout: _Layout, g_bounds: tuple[float, float]) -> np.ndarray:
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


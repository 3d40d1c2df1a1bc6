"""The equation-error side of the arm identification: settings, prepared data, regressor and grid.

:class:`ScaleReference`, :class:`SavitzkyGolay` and :class:`EquationFilter` (settings), the
prepared experiments (:class:`Prepared`, :func:`prepare`), the filtered equation-error
:class:`Regressor` (:func:`build_regressor`), the exhaustive grid (:class:`GridProblem`,
:func:`grid_costs`) and the positivity-constrained least squares (:class:`PositiveLS`) used by
:class:`~sysid.identify.arm.ArmIdentifier`.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.signal import savgol_filter

from sysid.errors import DataError, ParameterError, ShapeError
from sysid.identify.actuator import filter_bank
from sysid.identify.experiment import Experiment
from sysid.model.params import ArmParams
from sysid.model.planar import PlanarPCC

__all__ = [
    "EquationFilter",
    "GridProblem",
    "Regressor",
    "SavitzkyGolay",
    "ScaleReference",
    "build_regressor",
    "grid_costs",
    "per_actuator_grid",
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
class Prepared:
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


def prepare(experiments: Sequence[Experiment], smoother: SavitzkyGolay,
             commands: Sequence[tuple[Any, Any] | None] | None = None) -> list[Prepared]:
    """Each experiment smoothed and put on a uniform clock, with its commands on their own clock."""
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
        out.append(Prepared(e, t_u, u, np.asarray(q0), np.asarray(qd0), t_eq, np.asarray(q_raw),
                             np.asarray(q_s), np.asarray(qd_s), rows, f_ext))
    return out


# --------------------------------------------------------------------------- regressor
def per_actuator_grid(name: str, values: Any, m: int) -> np.ndarray:
    """A grid for all actuators ``(K,)`` or per actuator ``(m, K)`` as ``(m, K)`` [s].

    Raises
    ------
    ParameterError
        Another shape, no values, or a value that is negative or not finite.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 0:
        v = v[None]
    if v.ndim == 1:
        v = np.tile(v, (m, 1))
    if v.ndim != 2 or v.shape[0] != m or v.shape[1] < 1:
        raise ParameterError(f"{name}: expected (K,) values for all actuators or ({m}, K), one row per "
                             f"actuator [s]; got shape {np.shape(values)}")
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ParameterError(f"{name}: expected finite values >= 0 [s]; remove the negative or missing ones")
    return v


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
    dead_times : (m, T) [s]
        Candidate dead times per actuator (row ``j``: actuator ``j``'s; the same row for all
        actuators unless each has its own, e.g. one known value each).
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
    prepared: Sequence[Prepared],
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
    dead_times : (T,) or (m, T) [s]
        Candidate dead times, for all actuators or per actuator (row ``j``: actuator ``j``'s).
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
    dead_times = per_actuator_grid("dead_times", dead_times, m)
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
        n_t = dead_times.shape[1]
        xs = np.empty((m, n_t, gammas.shape[1], int(r.sum()) * n))
        for j in range(m):
            bank = filter_bank(p.t_eq, p.t_u, p.u[:, j], gammas[j], dead_times[j])  # (T, G, M)
            col = _lfilter(h, _actuator_columns(model, qs, j, bank), 2)  # (T, G, M, n)
            xs[j] = -col[:, :, r].reshape(n_t, gammas.shape[1], -1)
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
        One dead-time axis for all actuators (see ``dead_time_map``).
    gain_reference
        ``(actuator, value)`` of a known gain, or None.
    dead_time_map : (m, S) int, optional
        With ``share_dead_time``: index ``s`` of the one dead-time axis puts actuator ``j`` at its
        dead-time index ``dead_time_map[j, s]``.  Default: ``s`` for every actuator (one common dead
        time).  A map with actuator ``j``'s row ``0 .. T-1`` and the others constant is one step of
        a coordinate search over per-actuator dead times (:meth:`with_dead_time_map`); ``(m, 1)``
        holds each actuator at its own.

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
        dead_time_map: Any = None,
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
        self._set_axes(dead_time_map)

    def _set_axes(self, dead_time_map: Any) -> None:
        """The dead-time map and the axes of the landscape."""
        m, T, G = self.m, self.T, self.G
        if dead_time_map is None:
            dmap = np.tile(np.arange(T), (m, 1))
        else:
            if not self.share_dead_time:
                raise ParameterError("dead_time_map: only with share_dead_time=True (one dead-time axis to map)")
            dmap = np.asarray(dead_time_map)
            if dmap.ndim != 2 or dmap.shape[0] != m or dmap.shape[1] < 1 or dmap.dtype.kind not in "iu" \
                    or np.any(dmap < 0) or np.any(dmap >= T):
                raise ParameterError(f"dead_time_map: expected ({m}, S) integer indices into the {T} dead "
                                     f"times of the grid; got shape {dmap.shape}")
        self.dead_time_map = dmap.astype(int)
        axes: list[tuple[str, int]] = []
        if self.share_dead_time:
            axes.append(("dead_time", self.dead_time_map.shape[1]))
        if self.share_gamma:
            axes.append(("gamma", G))
        for j in range(m):
            if not self.share_dead_time:
                axes.append((f"dead_time[{j}]", T))
            if not self.share_gamma:
                axes.append((f"gamma[{j}]", G))
        self.axes = [a for a, _ in axes]
        self.shape = tuple(s for _, s in axes)
        self.size = int(np.prod(self.shape)) if self.shape else 1

    def with_dead_time_map(self, dead_time_map: Any) -> GridProblem:
        """The same problem (projections and Gram tables shared, not recomputed) with another
        ``dead_time_map`` ``(m, S)``; needs ``share_dead_time``."""
        out = copy.copy(self)
        out._set_axes(np.asarray(dead_time_map))
        return out

    # ------------------------------------------------------------------ indexing
    def col(self, j: int, a: int, b: int) -> int:
        """Flat column index of actuator ``j`` with dead-time index ``a`` and gamma index ``b``."""
        return (j * self.T + a) * self.G + b

    def decode(self, flat: int) -> tuple[np.ndarray, np.ndarray]:
        """Grid point -> (dead-time indices ``(m,)``, gamma indices ``(m,)``)."""
        coords = dict(zip(self.axes, np.unravel_index(int(flat), self.shape))) if self.shape else {}
        a = np.array([self.dead_time_map[j, coords["dead_time"]] if self.share_dead_time
                      else coords[f"dead_time[{j}]"] for j in range(self.m)], dtype=int)
        b = np.array([coords["gamma"] if self.share_gamma else coords[f"gamma[{j}]"]
                      for j in range(self.m)], dtype=int)
        return a, b

    def encode(self, a: Sequence[int], b: Sequence[int]) -> int:
        """Inverse of :meth:`decode`."""
        coords = []
        for name in self.axes:
            if name == "dead_time":
                hit = np.flatnonzero(np.all(self.dead_time_map == np.asarray(a, dtype=int)[:, None], axis=0))
                if hit.size == 0:
                    raise ParameterError(f"encode: dead-time indices {list(a)} are not on this problem's "
                                         "dead_time_map; pass indices from decode()")
                coords.append(int(hit[0]))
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
        dmap = self.dead_time_map
        own_t = 1 if self.share_dead_time else T
        own_g = 1 if self.share_gamma else G
        outer_dims: list[int] = []
        if self.share_dead_time:
            outer_dims.append(dmap.shape[1])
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
                ta = [dmap[_j, sa]] if sa is not None else range(T)
                tb = [sb] if sb is not None else range(G)
                cols.append([self.col(_j, a, b_) for a in ta for b_ in tb])
            allc = np.concatenate(cols) if cols else np.zeros(0, int)
            b = self.b0[allc].copy()
            c0 = self.c0
            if ref is not None:
                ra = dmap[ref[0], sa] if sa is not None else oc[0]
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
class PositiveLS:
    """``min ||Phi th - y||^2  s.t.  th >= 0`` through the ``(p, p)`` triangle of a QR factorisation.

    Parameters
    ----------
    p
        Number of columns (parameters).
    method
        ``"cvxpy"`` (default): a conic program built once with Parameters and solved with CLARABEL
        (SCS if it fails).  ``"nnls"``: :func:`scipy.optimize.nnls`, the active-set algorithm on the
        same triangle: the same optimum (to CLARABEL's ~1e-8), without cvxpy's per-solve set-up
        (tens of milliseconds): for the many solves of a dead-time coordinate search.
    """

    def __init__(self, p: int, method: Literal["cvxpy", "nnls"] = "cvxpy") -> None:
        if method not in ("cvxpy", "nnls"):
            raise ParameterError(f"method: expected 'cvxpy' or 'nnls', got {method!r}")
        self.p = p
        self.method = method
        if method == "nnls":
            return
        import cvxpy as cp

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
        if self.method == "nnls":
            from scipy.optimize import nnls

            th = nnls(rm, z)[0] / scale
            r = phi @ th - y
            return th, float(r @ r)
        self._R.value = rm
        self._z.value = z
        try:
            self._prob.solve(solver="CLARABEL")
        except self._cp.error.SolverError:
            self._prob.solve(solver="SCS")
        th = np.maximum(np.asarray(self._th.value, dtype=np.float64), 0.0) / scale
        r = phi @ th - y
        return th, float(r @ r)



"""001's controllers for spatial PCC arms (000's ``q = (dx, dy, dL)`` per segment), chambers allocated with bounds.

The planar laws of :mod:`sysid.control.controllers` carried to :class:`~sysid.model.spatial.SpatialPCC`,
``B q'' + (C + D) q' + G + K q = A(q) e + J^T f_ext``:

* :class:`SpatialCurvatureController` — 001 eq. (12) in ``q``:
  ``tau = K qr + D qr' + C(q, q') qr' + B(q) qr'' + G(q) + K_p (qr - q) + K_d (qr' - q') + I_q int (qr - q) dt``.
  With the model's parameters exact and ``K_p = K_d = 0`` the error obeys 001 eq. (13),
  ``B e'' + (C + D) e' + K e = -I_q int e``; ``K_p``, ``K_d`` add stiffness and damping to it,
  but through the sampled loop and the actuators' remaining lag: a light tip segment's elongation
  (about 140 rad/s on ``sopra_like(2)``) leaves room for little (``K_p = 0.5 K`` already goes
  unstable there at ``T = 0.01`` s; ``0.1 K`` with ``K_d = 0.5 D`` is stable).
* :class:`SpatialImpedanceController` — 001 eq. (14) at any backbone point (the tip by default):
  ``tau = J^T (K_c (x_d - x) - D_c J q') + C q' + G + K q + I_c J^T int (x_d - x) dt
  + N^T (K_n (q_n - q) - D_n q')`` with the null-space projector ``N^T = I - J^T Jbar^T``,
  ``Jbar = W^-1 J^T (J W^-1 J^T)^-1``, ``W = diag(K_n)``.  The point has 3 coordinates and the
  arm ``3 n``; without the null-space term the ``3 n - 3`` remaining directions would keep no
  stiffness (``K q`` is cancelled).  The stiffness weighting makes ``N^T K_n`` symmetric; the
  inertia-weighted (dynamically consistent) projector makes it circulatory, and the lightly
  damped arm then flutters (the linearised loop has eigenvalues with real parts up to +4.8 /s
  on ``sopra_like(2)``).  Since ``Jbar^T J^T = I`` and ``Jbar^T N^T = 0``, at rest ``Jbar^T`` of
  the statics gives ``K_c (x_d - x) + f = 0`` for a force ``f`` at the point: the commanded
  stiffness holds exactly whatever ``K_n`` (with exact parameters and no saturation).
  The task damping ``D_c`` acts through the sampled, lagged loop: keep it near the point's
  effective mass over the loop delay (about 1 N s/m for ``sopra_like``).
* :func:`allocate` — the generalised force ``tau (3n,)`` to commands through
  ``A(q) diag(gain)``: chambers push only (``e >= 0``) and have an upper limit, tendons pull only,
  so the commands are bounded; the exact solution when it is feasible, otherwise the bounded
  weighted least-squares one (``scipy.optimize.lsq_linear``, method ``bvls``), and the residual
  and a saturation flag are reported.
* :class:`ActuatorPrecompensator` — 001 eq. (16) for allocated commands:
  ``(gamma s + 1)^2 / (tau_f s + 1)^2`` per actuator (unit static gain, since the allocation
  already divides by the gain), Tustin at ``T``; it cancels the identified actuator filters
  ``1/(gamma s + 1)^2`` and leaves a double pole at ``tau_f`` (001: ``5 T``).  Its output is
  clipped to the command range; since ``1/(gamma s + 1)^2`` has a non-negative impulse response,
  a plant driven by commands inside ``[low, high]`` keeps its efforts inside
  ``gain * [low, high]``.

Every controller runs at the period ``T`` [s]; ``controller(t, q, qd)`` takes the measured state
``(3n,)`` [m], [m/s] and returns the ``(m,)`` commands [native unit] to hold for the next period.
The requested generalised force is kept in ``last_torque`` and its allocation in
``last_allocation``; while an allocation saturates or a command is clipped, the integral is not
advanced (conditional integration) and :attr:`n_saturated` counts such periods.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.checks import as_array, check_finite
from sysid.control.controllers import InputFilter
from sysid.errors import ParameterError, ShapeError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "ActuatorPrecompensator",
    "Allocation",
    "SpatialCurvatureController",
    "SpatialImpedanceController",
    "allocate",
    "blend_reference",
    "coning_reference",
    "default_command_limits",
    "model_terms",
    "tustin_biquad",
]

SpatialReference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""``f(t [s]) -> (qr (3n,) [m], qr' (3n,) [m/s], qr'' (3n,) [m/s^2])``."""

_FEASIBLE_RTOL = 1e-9
"""Relative residual ``|A u - tau| / (|tau| + |A| |u|)`` below which an allocation counts as exact."""


def _positive(name: str, value: Any, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: expected a number [{unit}], got {value!r}") from err
    if not (math.isfinite(v) and v > 0):
        raise ParameterError(f"{name}: expected a finite value > 0 [{unit}], got {value!r}")
    return v


def _diagonal(name: str, value: Any, n: int, unit: str) -> np.ndarray:
    """A gain given as a number or ``(n,)`` numbers, >= 0, as an ``(n,)`` diagonal."""
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: expected a number or {n} numbers [{unit}], got {value!r}") from err
    if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
        raise ParameterError(f"{name}: expected finite values >= 0 [{unit}], got {value!r}")
    return arr


def _matrix3(name: str, value: Any, unit: str) -> np.ndarray:
    """A task-space gain: a number, ``(3,)`` diagonal or a symmetric positive semi-definite ``(3, 3)``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape in ((), (3,)):
        return np.diag(_diagonal(name, arr, 3, unit))
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T):
        raise ParameterError(f"{name}: expected a number, 3 numbers or a symmetric 3x3 matrix [{unit}], got {value!r}")
    if np.linalg.eigvalsh(arr).min() < -1e-12 * max(np.abs(arr).max(), 1.0):
        raise ParameterError(f"{name}: the matrix must be positive semi-definite [{unit}]")
    return arr


def default_command_limits(params: SpatialArmParams) -> tuple[np.ndarray, np.ndarray]:
    """``(low (m,), high (m,))`` [native unit] an actuator kind allows: 0 to +inf for chambers (push only)
    and tendons (pull only), unbounded for bending moments."""
    m = params.n_actuators
    if params.actuation.kind == "segment_torque":
        return np.full(m, -np.inf), np.full(m, np.inf)
    return np.zeros(m), np.full(m, np.inf)


def _command_limits(params: SpatialArmParams, limits: Any) -> tuple[np.ndarray, np.ndarray]:
    m = params.n_actuators
    if limits is None:
        return default_command_limits(params)
    try:
        lo, hi = limits
        lo_a = np.broadcast_to(np.asarray(lo, dtype=np.float64), (m,)).copy()
        hi_a = np.broadcast_to(np.asarray(hi, dtype=np.float64), (m,)).copy()
    except (TypeError, ValueError) as err:
        raise ParameterError(
            f"command_limits: expected (low, high), each a number or {m} numbers, got {limits!r}") from err
    if np.any(np.isnan(lo_a)) or np.any(np.isnan(hi_a)) or not np.all(lo_a < hi_a):
        raise ParameterError(f"command_limits: expected low < high (e.g. (0, 2) bar for chambers), got {limits!r}")
    return lo_a, hi_a


# ----------------------------------------------------------------------------- allocation
@dataclass(frozen=True, eq=False)
class Allocation:
    """Commands that realise a generalised force, within bounds.

    Attributes
    ----------
    command : (m,) [native unit]
        The allocated commands (static: what the actuators must hold at steady state).
    residual : (3n,) [N]
        ``tau - A_u command``: the part of the request the bounded actuators cannot give.
    feasible : bool
        The request was met exactly (relative residual below ``1e-9``).
    at_bound : (m,) bool
        Commands sitting on their lower or upper limit.
    """

    command: np.ndarray
    residual: np.ndarray
    feasible: bool
    at_bound: np.ndarray

    @property
    def saturated(self) -> bool:
        """The bounds kept the request from being met."""
        return not self.feasible


def allocate(matrix: np.ndarray, tau: np.ndarray, low: np.ndarray, high: np.ndarray,
             weights: np.ndarray | None = None, regularisation: float = 1e-8) -> Allocation:
    """Bounded commands ``u`` with ``matrix @ u = tau``, or the bounded weighted least-squares fit.

    1. The minimum-norm solution; accepted when it is exact and inside the bounds (for 3 chambers
       per segment ``matrix`` is square and invertible, and this is the unique solution).
    2. Otherwise ``min |W (matrix u - tau)|^2 + r |u|^2`` over ``low <= u <= high`` by
       ``lsq_linear(method="bvls")``, ``r = regularisation * |W matrix|_2^2`` (which picks the
       smallest commands among equal fits, e.g. with 4 chambers per segment), then polished: the
       commands not at a bound are solved for exactly (minimum norm) given those at a bound,
       and the polished commands are kept when they stay inside the bounds.

    Parameters
    ----------
    matrix : (3n, m) [N per command unit]
        ``A(q) diag(gain)``.
    tau : (3n,) [N]
        Requested generalised force.
    low, high : (m,) [native unit]
        Command bounds (``+-inf`` allowed).
    weights : (3n,), optional
        Row weights ``W`` of the fit when the request is infeasible (e.g. ``1/K``, to weigh the
        residual as a static deflection [m]); default ones.
    regularisation : float
        Relative weight ``r`` of the command norm, >= 0.

    Returns
    -------
    Allocation
    """
    a = np.asarray(matrix, dtype=np.float64)
    if a.ndim != 2:
        raise ShapeError(f"matrix: expected a (3n, m) actuation matrix, got shape {a.shape}")
    nq, m = a.shape
    b = as_array("tau", tau, (nq,)).reshape(nq)
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (m,))
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (m,))
    check_finite("tau", b)
    w = np.ones(nq) if weights is None else as_array("weights", weights, (nq,)).reshape(nq)
    scale_a = float(np.linalg.norm(a, 2)) or 1.0

    def exact(u: np.ndarray) -> bool:
        r = np.linalg.norm(b - a @ u)
        return bool(r <= _FEASIBLE_RTOL * (np.linalg.norm(b) + scale_a * np.linalg.norm(u)) + 1e-300)

    def inside(u: np.ndarray) -> bool:
        return bool(np.all(u >= lo) and np.all(u <= hi))

    u = np.linalg.lstsq(a, b, rcond=None)[0]
    if not (exact(u) and inside(u)):
        from scipy.optimize import lsq_linear

        aw = a * w[:, None]
        reg = math.sqrt(max(float(regularisation), 0.0)) * (float(np.linalg.norm(aw, 2)) or 1.0)
        stacked = np.vstack([aw, reg * np.eye(m)])
        rhs = np.concatenate([b * w, np.zeros(m)])
        u = np.clip(lsq_linear(stacked, rhs, bounds=(lo, hi), method="bvls").x, lo, hi)
        span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        fixed = (u <= lo + 1e-9 * span) | (u >= hi - 1e-9 * span)
        free = ~fixed
        if np.any(free):
            cand = u.copy()
            cand[fixed] = np.where(u[fixed] <= lo[fixed] + 1e-9 * span[fixed], lo[fixed], hi[fixed])
            sub = np.linalg.lstsq(a[:, free] * w[:, None], (b - a[:, fixed] @ cand[fixed]) * w, rcond=None)[0]
            cand[free] = sub
            if inside(cand) and (np.linalg.norm(w * (b - a @ cand)) <= np.linalg.norm(w * (b - a @ u))):
                u = cand
    res = b - a @ u
    span = np.where(np.isfinite(hi - lo), hi - lo, np.maximum(np.abs(u), 1.0))
    at_bound = (u <= lo + 1e-9 * span) | (u >= hi - 1e-9 * span)
    u.setflags(write=False)
    return Allocation(command=u, residual=res, feasible=exact(u), at_bound=at_bound)


# ----------------------------------------------------------------------------- filter
def tustin_biquad(num: np.ndarray, den: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear transform ``s = (2/T)(1 - z^-1)/(1 + z^-1)`` of ``(n2 s^2 + n1 s + n0)/(d2 s^2 + d1 s + d0)``.

    Parameters
    ----------
    num, den : (3,)
        Coefficients, highest power first.
    T : [s]
        Sampling period.

    Returns
    -------
    b, a : (3,)
        Coefficients in ``z^-1`` with ``a[0] = 1``.
    """
    c = 2.0 / T

    def expand(p: np.ndarray) -> np.ndarray:
        p2, p1, p0 = (float(v) for v in p)
        return np.array([p2 * c * c + p1 * c + p0, 2.0 * (p0 - p2 * c * c), p2 * c * c - p1 * c + p0])

    b, a = expand(num), expand(den)
    return b / a[0], a / a[0]


class ActuatorPrecompensator(InputFilter):
    """001 eq. (16) for commands already divided by the gain: ``(gamma s + 1)^2 / (tau_f s + 1)^2``.

    Tustin (bilinear, :func:`tustin_biquad`) at ``T`` per actuator; the methods of
    :class:`~sysid.control.controllers.InputFilter` (``reset``, ``__call__``, ``dc_gain``,
    ``frequency_response``) apply, with commands in place of torques.

    Parameters
    ----------
    gamma : (m,) [s]
        Identified time constants of the actuators' double poles (0: no filter to cancel).
    T : [s]
        Control period.
    pole_s : [s], optional
        ``tau_f``, the double pole left in place of the actuators'; default ``5 T`` (001).
    """

    def __init__(self, gamma: np.ndarray, T: float, pole_s: float | None = None) -> None:
        g_all = np.atleast_1d(np.asarray(gamma, dtype=np.float64))
        if g_all.ndim != 1 or not np.all(np.isfinite(g_all)) or np.any(g_all < 0):
            raise ParameterError(f"gamma: expected (m,) time constants >= 0 [s], got {gamma!r}")
        self.T = _positive("T", T, "s")
        tf = 5.0 * self.T if pole_s is None else _positive("filter_pole_s", pole_s, "s")
        self.pole_s = tf
        den = np.array([tf * tf, 2.0 * tf, 1.0])
        pairs = [tustin_biquad(np.array([g * g, 2.0 * g, 1.0]), den, self.T) for g in g_all]
        b = np.array([pr[0] for pr in pairs]).reshape(g_all.size, 3)
        a = np.array([pr[1] for pr in pairs]).reshape(g_all.size, 3)
        b.setflags(write=False)
        a.setflags(write=False)
        self.b, self.a = b, a
        self.reset()


def model_terms(model: SpatialPCC, q: np.ndarray, qd: np.ndarray, v: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``B(q)`` ``(3n, 3n)`` [kg], ``C(q, q') v`` ``(3n,)`` [N] and ``G(q)`` ``(3n,)`` [N] from one
    evaluation of the mass elements' kinematics (what :meth:`SpatialPCC.inertia`,
    :meth:`SpatialPCC.coriolis` and :meth:`SpatialPCC.gravity` give one by one).

    Parameters
    ----------
    model
        The arm.
    q, qd : (3n,) [m], [m/s]
        State.
    v : (3n,) [m/s]
        The vector ``C`` multiplies (``q'`` for ``C q'``, ``qr'`` for eq. 12).
    """
    _, jac, hess = model.mass_kinematics(q, 2)
    mu = model.mass_elements
    b = np.einsum("e,eia,eib->ab", mu, jac, jac)
    acc = np.einsum("eiab,a,b->ei", hess, v, qd)  # dJ_e/dt v
    cv = np.einsum("e,eia,ei->a", mu, jac, acc)
    g = -np.einsum("e,eia,i->a", mu, jac, model.params.gravity_vector)
    return 0.5 * (b + b.T), cv, g


# ----------------------------------------------------------------------------- references
def coning_reference(params: SpatialArmParams, bend_rad: Any, period_s: float, elongation_m: Any,
                     phase_rad: Any = 0.0, turns: float = 1.0) -> SpatialReference:
    """Each segment bent by ``bend_rad`` about a direction turning at ``turns / period_s`` [1/s] (a cone).

    ``dx_i = bend_i d_i cos(w t + phase_i)``, ``dy_i = bend_i d_i sin(w t + phase_i)``,
    ``dL_i = elongation_i`` (constant), ``w = 2 pi turns / period_s``; ``turns = 0`` gives a
    constant reference.

    Parameters
    ----------
    params
        The arm (for ``n`` and ``d``).
    bend_rad : float or (n,)
        Bending angle ``theta_i`` [rad].
    period_s : [s]
        Period of the turn.
    elongation_m : float or (n,)
        ``dL_i`` [m]; chambers push only, so a bent chambered segment needs enough of it
        (see :func:`allocate`).
    phase_rad : float or (n,)
        Bending direction at ``t = 0`` [rad] (0: local +y).
    turns : float
        Turns per period (sign: direction).

    Returns
    -------
    callable
        ``f(t) -> (qr, qr', qr'')``, each ``(3n,)``.
    """
    if not isinstance(params, SpatialArmParams):
        raise ParameterError(f"params: expected a SpatialArmParams, got {type(params).__name__}")
    n = params.n_segments
    bend = np.broadcast_to(np.asarray(bend_rad, dtype=np.float64), (n,)).copy()
    dl = np.broadcast_to(np.asarray(elongation_m, dtype=np.float64), (n,)).copy()
    ph = np.broadcast_to(np.asarray(phase_rad, dtype=np.float64), (n,)).copy()
    for name, v in (("bend_rad", bend), ("elongation_m", dl), ("phase_rad", ph)):
        if not np.all(np.isfinite(v)):
            raise ParameterError(f"{name}: expected finite numbers, got {v!r}")
    w = 2.0 * math.pi * float(turns) / _positive("period_s", period_s, "s")
    amp = bend * params.chamber_distance

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ang = w * float(t) + ph
        c, s = np.cos(ang), np.sin(ang)
        q = np.stack([amp * c, amp * s, dl], axis=-1).reshape(-1)
        qd = np.stack([-amp * w * s, amp * w * c, np.zeros(n)], axis=-1).reshape(-1)
        qdd = np.stack([-amp * w * w * c, -amp * w * w * s, np.zeros(n)], axis=-1).reshape(-1)
        return q, qd, qdd

    return ref


def blend_reference(q_from: Any, q_to: Any, t_start: float, t_move: float) -> SpatialReference:
    """A minimum-jerk move from ``q_from`` to ``q_to`` over ``[t_start, t_start + t_move]``, held after.

    ``qr = q_from + (q_to - q_from) s(tau)``, ``s = 10 tau^3 - 15 tau^4 + 6 tau^5``,
    ``tau = (t - t_start) / t_move`` clipped to ``[0, 1]`` (rates and accelerations vanish at both ends).

    Parameters
    ----------
    q_from, q_to : (3n,) [m]
        Start and end configurations.
    t_start, t_move : [s]
        Start of the move and its duration (> 0).

    Returns
    -------
    callable
        ``f(t) -> (qr, qr', qr'')``, each ``(3n,)``.
    """
    a = np.asarray(q_from, dtype=np.float64).reshape(-1).copy()
    b = as_array("q_to", q_to, a.shape).reshape(-1).copy()
    check_finite("q_from", a)
    check_finite("q_to", b)
    dur = _positive("t_move", t_move, "s")
    t0 = float(t_start)
    delta = b - a

    def ref(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = min(max((float(t) - t0) / dur, 0.0), 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / dur
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / dur**2
        return a + delta * s, delta * ds, delta * dds

    return ref


# ----------------------------------------------------------------------------- controllers
class _SpatialController:
    """Shared plumbing: state checks, allocation, pre-compensation, clipping, conditional integration."""

    def __init__(self, params: SpatialArmParams, T: float, command_limits: Any, precompensate: bool,
                 filter_pole_s: float | None) -> None:
        if not isinstance(params, SpatialArmParams):
            raise ParameterError(f"params: expected a SpatialArmParams, got {type(params).__name__}")
        if np.any(params.actuation.gain == 0):
            j = int(np.flatnonzero(params.actuation.gain == 0)[0])
            raise ParameterError(f"actuation.gain[{j}] is 0: commands cannot be allocated; identify the arm first")
        self.params = params
        self.model = SpatialPCC(params)
        self.T = _positive("T", T, "s")
        self.command_limits = _command_limits(params, command_limits)
        self.precompensate = bool(precompensate)
        self.filter = ActuatorPrecompensator(params.actuation.gamma, self.T, filter_pole_s)
        self._weights = 1.0 / params.stiffness_diagonal()
        self._integral: np.ndarray = np.zeros(0)

    def _state(self, q: Any, qd: Any) -> tuple[np.ndarray, np.ndarray]:
        nq = self.params.n_q
        qq = as_array("q", q, (nq,)).reshape(nq)
        vv = as_array("qd", qd, (nq,)).reshape(nq)
        check_finite("q", qq)
        check_finite("qd", vv)
        return qq, vv

    def _reset_common(self, n_integral: int) -> None:
        self._integral = np.zeros(n_integral)
        self.filter.reset()
        self._started = False
        self.last_torque: np.ndarray | None = None
        self.last_allocation: Allocation | None = None
        self.n_saturated = 0
        self.n_calls = 0

    @property
    def integral(self) -> np.ndarray:
        """The running integral of the error (see the subclass)."""
        return self._integral.copy()

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise TypeError("subclasses define torque()")

    def command_matrix(self, q: np.ndarray) -> np.ndarray:
        """``(3n, m)`` ``A(q) diag(gain)`` [N per command unit] of the controller's model."""
        return self.model.actuation_matrix(q) * self.params.actuation.gain

    def __call__(self, t: float, q: Any, qd: Any) -> np.ndarray:
        """Commands ``(m,)`` [native unit] for the next period.

        The torque is allocated within ``command_limits``, then (``precompensate``) passed through
        :class:`ActuatorPrecompensator`, which starts at the steady state of the first allocation,
        and clipped to the limits again.
        """
        before = self._integral.copy()
        tau = self.torque(t, q, qd)
        qq = as_array("q", q, (self.params.n_q,)).reshape(-1)
        lo, hi = self.command_limits
        alloc = allocate(self.command_matrix(qq), tau, lo, hi, weights=self._weights)
        self.last_torque = tau
        self.last_allocation = alloc
        u = np.array(alloc.command)
        if self.precompensate:
            if not self._started:
                self.filter.reset(u)
            u = self.filter(u)
        self._started = True
        clipped = np.clip(u, lo, hi)
        self.n_calls += 1
        if alloc.saturated or np.any(clipped != u):
            self.n_saturated += 1
            self._integral = before
        return clipped


class SpatialCurvatureController(_SpatialController):
    """001 eq. (12) in 000's ``q`` with optional extra PD gains, allocated to bounded actuators.

    ``tau = K qr + D qr' + C(q, q') qr' + B(q) qr'' + G(q) + K_p (qr - q) + K_d (qr' - q')
    + I_q int (qr - q) dt`` (module notes); ``K, D, B, C, G`` are the controller's model's.

    Parameters
    ----------
    params
        The model the controller compensates (e.g. identified parameters).
    reference
        ``f(t) -> (qr, qr', qr'')`` each ``(3n,)`` [m, m/s, m/s^2], or a constant ``(3n,)``
        configuration [m] (rates zero).
    stiffness_gain, damping_gain
        ``K_p`` [N/m] and ``K_d`` [N s/m], a number or ``(3n,)`` (default 0: 001's law).
    integral_gain
        ``I_q`` [N/(m s)], a number or ``(3n,)``.
    T
        Control period [s].
    command_limits
        ``(low, high)`` [native unit], numbers or ``(m,)``; default :func:`default_command_limits`.
    precompensate
        Pass the allocated commands through :class:`ActuatorPrecompensator`.
    filter_pole_s
        Its remaining double pole [s] (default ``5 T``).
    """

    def __init__(self, params: SpatialArmParams, reference: SpatialReference | Any, *,
                 stiffness_gain: Any = 0.0, damping_gain: Any = 0.0, integral_gain: Any = 0.0,
                 T: float = 0.01, command_limits: Any = None, precompensate: bool = True,
                 filter_pole_s: float | None = None) -> None:
        super().__init__(params, T, command_limits, precompensate, filter_pole_s)
        nq = params.n_q
        if callable(reference):
            self.reference: SpatialReference = reference
        else:
            qc = as_array("reference", reference, (nq,)).reshape(nq).copy()
            check_finite("reference", qc)
            zero = np.zeros(nq)
            self.reference = lambda t: (qc, zero, zero)
        self.stiffness_gain = _diagonal("stiffness_gain", stiffness_gain, nq, "N/m")
        self.damping_gain = _diagonal("damping_gain", damping_gain, nq, "N s/m")
        self.integral_gain = _diagonal("integral_gain", integral_gain, nq, "N/(m s)")
        self.reset()

    def reset(self) -> None:
        """Clear the integral ``int (qr - q) dt`` [m s] and the pre-compensator."""
        self._reset_common(self.params.n_q)

    def reference_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(qr, qr', qr'')`` at ``t`` [s], each checked to be ``(3n,)`` and finite."""
        nq = self.params.n_q
        out = []
        for name, v in zip(("qr", "qr'", "qr''"), self.reference(float(t))):
            a = as_array(f"reference {name}", v, (nq,)).reshape(nq)
            check_finite(f"reference {name}", a)
            out.append(a)
        return out[0], out[1], out[2]

    def torque(self, t: float, q: Any, qd: Any) -> np.ndarray:
        """Eq. (12) generalised force ``(3n,)`` [N]; advances the integral by ``T (qr(t) - q)``."""
        q, qd = self._state(q, qd)
        qr, qdr, qddr = self.reference_at(t)
        p = self.params
        b, cv, g = model_terms(self.model, q, qd, qdr)
        tau = (p.stiffness_diagonal() * qr + p.damping_diagonal() * qdr + cv
               + b @ qddr + g + self.stiffness_gain * (qr - q)
               + self.damping_gain * (qdr - qd) + self.integral_gain * self._integral)
        self._integral = self._integral + self.T * (qr - q)
        return tau


class SpatialImpedanceController(_SpatialController):
    """001 eq. (14) at a backbone point with a null-space stiffness (module notes).

    Parameters
    ----------
    params
        The model the controller compensates.
    target
        ``x_d`` (3,) [m] in the base frame, or ``f(t) -> x_d``.
    point
        ``(segment, s)``: 0-based segment and arc fraction of the controlled point (default the tip).
    stiffness, damping
        ``K_c`` [N/m] and ``D_c`` [N s/m]: a number, ``(3,)`` or a symmetric ``(3, 3)``.
    integral_gain
        ``I_c`` [N/(m s)] on ``int (x_d - x) dt`` (default 0: pure impedance).
    nullspace_stiffness, nullspace_damping
        ``K_n`` [N/m] and ``D_n`` [N s/m], a number or ``(3n,)``; default ``K_n = K`` of the
        model (the arm keeps its own stiffness in the directions the point does not see) and 0.
    nullspace_reference
        ``q_n`` (3n,) [m]; default straight (zeros).
    T, command_limits, precompensate, filter_pole_s
        As :class:`SpatialCurvatureController`.
    """

    def __init__(self, params: SpatialArmParams, target: Any, *, point: tuple[int, float] | None = None,
                 stiffness: Any = 30.0, damping: Any = 1.0, integral_gain: Any = 0.0,
                 nullspace_stiffness: Any = None, nullspace_damping: Any = 0.0,
                 nullspace_reference: Any = None, T: float = 0.01, command_limits: Any = None,
                 precompensate: bool = True, filter_pole_s: float | None = None) -> None:
        super().__init__(params, T, command_limits, precompensate, filter_pole_s)
        nq = params.n_q
        if callable(target):
            self.target: Callable[[float], np.ndarray] = target
        else:
            xd = as_array("target", target, (3,)).reshape(3).copy()
            check_finite("target", xd)
            self.target = lambda t: xd
        seg, s = (params.n_segments - 1, 1.0) if point is None else point
        self.model.jacobian(np.zeros(nq), seg, s)  # validates the point
        self.point = (int(seg), float(s))
        self.Kc = _matrix3("stiffness", stiffness, "N/m")
        self.Dc = _matrix3("damping", damping, "N s/m")
        self.Ic = _matrix3("integral_gain", integral_gain, "N/(m s)")
        self.Kn = (params.stiffness_diagonal() if nullspace_stiffness is None
                   else _diagonal("nullspace_stiffness", nullspace_stiffness, nq, "N/m"))
        self.Dn = _diagonal("nullspace_damping", nullspace_damping, nq, "N s/m")
        self._projector_weight = self.Kn if np.all(self.Kn > 0) else params.stiffness_diagonal()
        if nullspace_reference is None:
            self.qn = np.zeros(nq)
        else:
            self.qn = as_array("nullspace_reference", nullspace_reference, (nq,)).reshape(nq).copy()
            check_finite("nullspace_reference", self.qn)
        self.reset()

    def reset(self) -> None:
        """Clear the integral ``int (x_d - x) dt`` [m s] and the pre-compensator."""
        self._reset_common(3)

    def position(self, q: np.ndarray) -> np.ndarray:
        """``(3,)`` [m] the controlled point of the model at ``q``."""
        return self.model.point(q, *self.point)

    def nullspace_projector(self, q: np.ndarray, jac: np.ndarray | None = None) -> np.ndarray:
        """``N^T = I - J^T Jbar^T`` ``(3n, 3n)`` at ``q`` [m], ``Jbar = W^-1 J^T (J W^-1 J^T)^-1``.

        ``W = diag(K_n)`` (the model's ``K`` where ``K_n`` has zeros), so that ``N^T K_n`` is
        symmetric: a non-symmetric (circulatory) stiffness, as the inertia-weighted projector
        gives, makes the lightly damped arm flutter.  ``jac`` (3, 3n) when already known.
        """
        jac = self.model.jacobian(q, *self.point) if jac is None else jac
        winv_jt = jac.T / self._projector_weight[:, None]  # (3n, 3)
        jbar = np.linalg.solve(jac @ winv_jt, winv_jt.T).T  # (3n, 3)
        return np.eye(self.params.n_q) - jac.T @ jbar.T

    def torque(self, t: float, q: Any, qd: Any) -> np.ndarray:
        """Eq. (14) generalised force ``(3n,)`` [N]; advances the integral by ``T (x_d - x)``."""
        q, qd = self._state(q, qd)
        xd = as_array("target", self.target(float(t)), (3,)).reshape(3)
        m, p = self.model, self.params
        jac = m.jacobian(q, *self.point)
        err = xd - m.point(q, *self.point)
        force = self.Kc @ err - self.Dc @ (jac @ qd) + self.Ic @ self._integral
        _, cq, g = model_terms(m, q, qd, qd)
        proj = self.nullspace_projector(q, jac)
        force = self.Kc @ err - self.Dc @ (jac @ qd) + self.Ic @ self._integral
        tau = (jac.T @ force + cq + g + p.stiffness_diagonal() * q
               + proj @ (self.Kn * (self.qn - q) - self.Dn * qd))
        self._integral = self._integral + self.T * err
        return tau

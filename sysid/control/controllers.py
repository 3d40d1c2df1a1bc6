"""Reference controllers of 001, parametrised by an identified :class:`~sysid.model.params.ArmParams`.

* :class:`CurvatureController` — 001 eq. (12): dynamic curvature tracking with integral action,
  ``tau = K qr + D qr' + C(q, q') qr' + B(q) qr'' + G(q) + I_q int (qr - q) dt``.
  The extracted eq. (12) reads ``C(q, q') qr''``; the closed loop eq. (13) that it leads to needs
  ``C(q, q') qr'``, which is what is implemented.
* :class:`CartesianImpedanceController` — 001 eq. (14) with the approach-and-slide logic of
  Algorithm 1: ``tau = J^T (K_c (x_d - x) - D_c J q') + C q' + G + K q
  + I_c J^T n_par int n_par^T (x_d - x) dt``.
* :class:`InputFilter` — 001 eq. (16): commands from torques through
  ``(1/alpha)(gamma s + 1)^2 / (5 T s + 1)^2``, which cancels the identified actuator dynamics
  ``alpha/(gamma s + 1)^2`` and leaves a double pole at ``5 T``; discretised at the control period
  ``T`` by the bilinear (Tustin) transform.

All controllers run at a fixed sampling period ``T`` [s] (001: 0.015 s) and keep their state
(integral, filter) inside; :meth:`reset` starts them again.  Each call ``controller(t, q, qd)``
takes the measured state and returns the commands ``(m,)`` to hold for the next period (native
command unit); the torque before the input filter is kept in ``last_torque``.  They need one
torque actuator per segment (``actuation.kind == "segment_torque"``), as in 001.

Frames
------
Positions are in the base frame of :mod:`sysid.model.kinematics` (the straight arm points along +x and
bends towards +y for ``q > 0``).  001 §IV-D gives its points in a world frame whose +y axis is the
straight arm's direction (the arm stands upright in 001's photographs) and +x points to the
right: ``x0 = [0.283, 0.135]`` m inside the environment and the target ``x_t = [0.220, 0.160]`` m
on its surface, a wall ``x = 0.22`` m whose outward normal is world -x.  In the base frame
(world = base rotated by +90°: ``x_base = y_world``, ``y_base = -x_world``) they are
``(0.135, -0.283)``, ``(0.160, -0.220)`` and the normal ``(0, 1)``; :class:`SurfaceTask`'s
defaults are these.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sysid.checks import as_array, check_finite
from sysid.errors import ParameterError
from sysid.model.params import ArmParams

__all__ = [
    "InputFilter",
    "CurvatureController",
    "CartesianImpedanceController",
    "reference_001",
    "SurfaceTask",
    "world_001_to_base",
]

Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""``f(t [s]) -> (qr (n,) [rad], qr' (n,) [rad/s], qr'' (n,) [rad/s^2])``."""


def _require_torque(params: ArmParams) -> None:
    if not isinstance(params, ArmParams):
        raise ParameterError(f"params: expected an ArmParams, got {type(params).__name__}")
    if params.actuation.kind != "segment_torque":
        raise ParameterError(
            "the 001 controllers map torques to commands one actuator per segment; these params use "
            f"actuation kind {params.actuation.kind!r} (use a segment_torque arm)"
        )
    if np.any(params.actuation.gain == 0):
        j = int(np.flatnonzero(params.actuation.gain == 0)[0])
        raise ParameterError(
            f"actuation.gain[{j}] is 0: the input filter divides by the gain; identify the arm first"
        )


def _limits(limits: tuple[float, float] | None, m: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(low (m,), high (m,))`` command limits [native unit], or None (no saturation)."""
    if limits is None:
        return None
    try:
        lo, hi = limits
        lo_a = np.broadcast_to(np.asarray(lo, dtype=np.float64), (m,)).copy()
        hi_a = np.broadcast_to(np.asarray(hi, dtype=np.float64), (m,)).copy()
    except (TypeError, ValueError) as err:
        raise ParameterError(f"command_limits: expected (low, high), each a number or {m} numbers, got {limits!r}"
                             ) from err
    if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a)) and np.all(lo_a < hi_a)):
        raise ParameterError(f"command_limits: expected finite low < high, got {limits!r} (001: (-1000, 1000) ticks)")
    return lo_a, hi_a


def _period(T: float) -> float:
    try:
        value = float(T)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"T: expected a control period in seconds, got {T!r}") from err
    if not (math.isfinite(value) and value > 0):
        raise ParameterError(f"T: the control period must be a finite number > 0 [s], got {T!r}")
    return value


def _gain(name: str, value: float, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: expected a number [{unit}], got {value!r}") from err
    if not (math.isfinite(v) and v >= 0):
        raise ParameterError(f"{name}: expected a finite value >= 0 [{unit}], got {value!r}")
    return v


def world_001_to_base(p_world: tuple[float, float] | np.ndarray) -> np.ndarray:
    """001's world coordinates (straight arm along +y) to the base frame (straight arm along +x).

    Parameters
    ----------
    p_world : (..., 2) [m] or unit vector
        Point or direction in 001's §IV-D frame.

    Returns
    -------
    (..., 2)
        ``(y_world, -x_world)``.
    """
    p = np.asarray(p_world, dtype=np.float64)
    return np.stack([p[..., 1], -p[..., 0]], axis=-1)


class InputFilter:
    """001 eq. (16): ``u = (1/alpha)(gamma s + 1)^2/(5 T s + 1)^2 tau`` per actuator, Tustin at ``T``.

    Parameters
    ----------
    params
        Identified arm (``alpha = actuation.gain`` [N m per unit], ``gamma = actuation.gamma`` [s]).
    T
        Control period [s]; the filter's own double pole sits at ``5 T``.

    Attributes
    ----------
    b, a : (m, 3)
        Numerator and denominator coefficients in ``z^-1`` (``a[:, 0] == 1``) of each actuator's
        discrete filter.
    """

    def __init__(self, params: ArmParams, T: float = 0.015) -> None:
        from scipy.signal import cont2discrete

        _require_torque(params)
        self.T = _period(T)
        m = params.n_actuators
        self.b = np.zeros((m, 3))
        self.a = np.zeros((m, 3))
        tf = 5.0 * self.T
        for j in range(m):
            g = float(params.actuation.gamma[j])
            alpha = float(params.actuation.gain[j])
            num = np.array([g * g, 2.0 * g, 1.0]) / alpha
            den = np.array([tf * tf, 2.0 * tf, 1.0])
            bd, ad, _ = cont2discrete((num, den), self.T, method="bilinear")
            ad = np.ravel(ad)
            self.b[j] = np.ravel(bd)[-3:] / ad[0]
            self.a[j] = ad / ad[0]
        self.b.setflags(write=False)
        self.a.setflags(write=False)
        self._z = np.zeros((m, 2))

    @property
    def n_actuators(self) -> int:
        """Number of actuators ``m``."""
        return int(self.b.shape[0])

    def dc_gain(self) -> np.ndarray:
        """``(m,)`` static gain [unit per N m]: ``1/alpha``."""
        return np.sum(self.b, axis=1) / np.sum(self.a, axis=1)

    def reset(self, tau0: np.ndarray | None = None) -> None:
        """Clear the filter; with ``tau0`` ``(m,)`` [N m] start at the steady state of that torque."""
        m = self.n_actuators
        self._z = np.zeros((m, 2))
        if tau0 is not None:
            x = as_array("tau0", tau0, (m,)).reshape(m)
            check_finite("tau0", x)
            y = x * self.dc_gain()
            # direct form II transposed at rest: z1 = b2 x - a2 y, z0 = b1 x - a1 y + z1
            z1 = self.b[:, 2] * x - self.a[:, 2] * y
            z0 = self.b[:, 1] * x - self.a[:, 1] * y + z1
            self._z = np.stack([z0, z1], axis=1)

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        """One sample: torques ``(m,)`` [N m] -> commands ``(m,)`` [native unit]."""
        x = as_array("tau", tau, (self.n_actuators,)).reshape(self.n_actuators)
        b, a, z = self.b, self.a, self._z
        y = b[:, 0] * x + z[:, 0]
        z0 = b[:, 1] * x - a[:, 1] * y + z[:, 1]
        z1 = b[:, 2] * x - a[:, 2] * y
        self._z = np.stack([z0, z1], axis=1)
        return y

    def frequency_response(self, omega: np.ndarray) -> np.ndarray:
        """``(K, m)`` complex response ``H(e^{j omega T})`` of the discrete filter at ``omega (K,)`` [rad/s]."""
        w = np.asarray(omega, dtype=np.float64).reshape(-1, 1)
        zi = np.exp(-1j * w * self.T)  # z^-1
        zz = np.stack([np.ones_like(zi), zi, zi * zi], axis=-1)  # (K, 1, 3)
        return np.sum(self.b * zz, axis=-1) / np.sum(self.a * zz, axis=-1)


def reference_001(t: np.ndarray | float, n: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """001 eq. (15): ``qr_i(t) = pi/20 - (pi/24) cos(2 pi t / 3)`` for every segment.

    Parameters
    ----------
    t : (...,) [s]
    n
        Number of segments.

    Returns
    -------
    q, qd, qdd : (..., n)
        [rad], [rad/s], [rad/s^2].
    """
    tt = np.asarray(t, dtype=np.float64)[..., None] * np.ones(n)
    w = 2.0 * np.pi / 3.0
    q = np.pi / 20 - np.pi / 24 * np.cos(w * tt)
    qd = np.pi / 24 * w * np.sin(w * tt)
    qdd = np.pi / 24 * w * w * np.cos(w * tt)
    return q, qd, qdd


class _Controller:
    """Shared plumbing: measured-state checks, the input filter and its start, command limits."""

    params: ArmParams
    filter: InputFilter
    T: float
    last_torque: np.ndarray | None
    command_limits: tuple[np.ndarray, np.ndarray] | None
    n_saturated: int
    _integral: np.ndarray | float
    _started: bool

    def _state(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.params.n_segments
        qq = as_array("q", q, (n,)).reshape(n)
        vv = as_array("qd", qd, (n,)).reshape(n)
        check_finite("q", qq)
        check_finite("qd", vv)
        return qq, vv

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise TypeError("subclasses define torque()")

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Commands ``(m,)`` [native unit] for the next period: the torque through eq. (16).

        The first call after :meth:`reset` starts the filter at the steady state of its torque, so
        the first command is ``tau / alpha`` (the plant's actuators at rest there).  With
        ``command_limits`` the commands are clipped to them; while any command is clipped the
        integral is not advanced (conditional integration, against wind-up), and
        :attr:`n_saturated` counts such periods.
        """
        before = np.copy(self._integral)
        tau = self.torque(t, q, qd)
        if not self._started:
            self.filter.reset(tau)
            self._started = True
        self.last_torque = tau
        u = self.filter(tau)
        if self.command_limits is not None:
            lo, hi = self.command_limits
            clipped = np.clip(u, lo, hi)
            if np.any(clipped != u):
                self.n_saturated += 1
                self._integral = before if np.ndim(before) else float(before)
            u = clipped
        return u


class CurvatureController(_Controller):
    """001 eq. (12): curvature tracking with integral action, commands through eq. (16).

    Parameters
    ----------
    params
        The identified arm (the model the controller compensates).
    integral_gain
        ``I_q`` [N m/(rad s)] (001 tried 0, 0.08 and 0.3).
    T
        Control period [s].
    reference
        ``f(t) -> (qr, qr', qr'')`` each ``(n,)``; default 001 eq. (15) (:func:`reference_001`).
    command_limits
        ``(low, high)`` [native unit] (numbers or ``(m,)``): the actuators' range, e.g. 001's
        ``(-1000, 1000)`` ticks; None: unlimited.
    """

    def __init__(
        self,
        params: ArmParams,
        integral_gain: float = 0.0,
        T: float = 0.015,
        reference: Reference | None = None,
        command_limits: tuple[float, float] | None = None,
    ) -> None:
        from sysid.model.planar import PlanarPCC

        _require_torque(params)
        self.params = params
        self.model = PlanarPCC(params)
        self.integral_gain = _gain("integral_gain", integral_gain, "N m/(rad s)")
        self.T = _period(T)
        n = params.n_segments
        self.reference: Reference = reference if reference is not None else (lambda t: reference_001(t, n))
        self.filter = InputFilter(params, self.T)
        self.command_limits = _limits(command_limits, params.n_actuators)
        self.reset()

    def reset(self) -> None:
        """Clear the integral and the input filter."""
        self._integral = np.zeros(self.params.n_segments)
        self.filter.reset()
        self._started = False
        self.last_torque = None
        self.n_saturated = 0

    @property
    def integral(self) -> np.ndarray:
        """``(n,)`` the running ``int (qr - q) dt`` [rad s]."""
        return self._integral.copy()

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Eq. (12) torque ``(n,)`` [N m] at ``t`` [s] for the measured state; advances the integral
        by ``T (qr(t) - q)`` (rectangle rule, causal: the current error enters the next period)."""
        q, qd = self._state(q, qd)
        qr, qdr, qddr = (np.asarray(a, dtype=np.float64).reshape(-1) for a in self.reference(float(t)))
        m = self.model
        p = self.params
        tau = (p.stiffness * qr + p.damping * qdr + m.coriolis(q, qd) @ qdr + m.inertia(q) @ qddr
               + m.gravity(q) + self.integral_gain * self._integral)
        self._integral = self._integral + self.T * (qr - q)
        return tau


@dataclass(frozen=True)
class SurfaceTask:
    """Algorithm 1 of 001: approach a wall, then slide along it to a target (base frame).

    Defaults are 001 §IV-D's values turned into the base frame (see the module notes).

    Attributes
    ----------
    x_inside : (2,) [m]
        ``x0``: a point inside the environment (the approach reference).
    x_target : (2,) [m]
        ``x_t``: the final target on the surface.
    normal : (2,)
        ``n_perp``: unit normal of the surface pointing out of the environment.
    delta : [m]
        How far inside the surface the sliding reference sits (keeps the contact).
    epsilon : [m]
        Algorithm 1 ends when the error along the surface is below this.
    """

    x_inside: tuple[float, float] = (0.135, -0.283)
    x_target: tuple[float, float] = (0.160, -0.220)
    normal: tuple[float, float] = (0.0, 1.0)
    delta: float = 0.05
    epsilon: float = 0.005

    def __post_init__(self) -> None:
        for name in ("x_inside", "x_target", "normal"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise ParameterError(f"SurfaceTask.{name}: expected two finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        nrm = math.hypot(*self.normal)
        if nrm < 1e-12:
            raise ParameterError("SurfaceTask.normal: must not be the zero vector")
        object.__setattr__(self, "normal", (self.normal[0] / nrm, self.normal[1] / nrm))
        for name in ("delta", "epsilon"):
            _gain(f"SurfaceTask.{name}", getattr(self, name), "m")

    @property
    def tangent(self) -> np.ndarray:
        """``(2,)`` ``n_par``: the surface direction, ``n_perp`` turned by +90°."""
        return np.array([-self.normal[1], self.normal[0]])

    def along_surface_error(self, x: np.ndarray) -> np.ndarray:
        """``(...,)`` [m]: ``n_par . (x - x_target)``, the error that Algorithm 1 drives to zero."""
        return (np.asarray(x, dtype=np.float64) - np.asarray(self.x_target)) @ self.tangent

    def penetration(self, x: np.ndarray) -> np.ndarray:
        """``(...,)`` [m]: depth of ``x`` behind the surface through ``x_target`` (negative: free side)."""
        return -(np.asarray(x, dtype=np.float64) - np.asarray(self.x_target)) @ np.asarray(self.normal)


class CartesianImpedanceController(_Controller):
    """001 eq. (14) Cartesian impedance at the tip with Algorithm 1's approach-and-slide logic.

    Parameters
    ----------
    params
        The identified arm.
    task
        :class:`SurfaceTask` (001 §IV-D values by default).
    stiffness, damping
        ``K_c`` [N/m] and ``D_c`` [N s/m], diagonal (001 eq. 17: 13 and 6).
    integral_gain
        ``I_c`` [N/(m s)] (001: 1.9).
    T
        Control period [s].
    in_contact
        ``f(t, q, qd) -> bool``: the contact signal (a force sensor, mocap or an observer);
        default: never in contact.
    command_limits
        ``(low, high)`` [native unit]: the actuators' range (001: ``(-1000, 1000)`` ticks); None:
        unlimited.

    Attributes
    ----------
    phase : str
        ``"approach"`` then ``"slide"`` (from the first contact on; Algorithm 1 never goes back).
    contact_time : float or None
        When the contact was first signalled [s].
    done : bool
        Algorithm 1's end condition ``|n_par . (x - x_d)| < epsilon`` has been met.
    """

    def __init__(
        self,
        params: ArmParams,
        task: SurfaceTask | None = None,
        stiffness: float = 13.0,
        damping: float = 6.0,
        integral_gain: float = 1.9,
        T: float = 0.015,
        in_contact: Callable[[float, np.ndarray, np.ndarray], bool] | None = None,
        command_limits: tuple[float, float] | None = None,
    ) -> None:
        from sysid.model.planar import PlanarPCC

        _require_torque(params)
        self.params = params
        self.model = PlanarPCC(params)
        self.task = task if task is not None else SurfaceTask()
        if not isinstance(self.task, SurfaceTask):
            raise ParameterError(f"task: expected a SurfaceTask, got {type(self.task).__name__}")
        self.Kc = _gain("stiffness", stiffness, "N/m") * np.eye(2)
        self.Dc = _gain("damping", damping, "N s/m") * np.eye(2)
        self.integral_gain = _gain("integral_gain", integral_gain, "N/(m s)")
        self.T = _period(T)
        self.in_contact = in_contact if in_contact is not None else (lambda t, q, qd: False)
        self.filter = InputFilter(params, self.T)
        self.command_limits = _limits(command_limits, params.n_actuators)
        self.reset()

    def reset(self) -> None:
        """Back to the approach phase; clear the integral and the filter."""
        self.phase = "approach"
        self.contact_time: float | None = None
        self.done = False
        self._integral = 0.0
        self.filter.reset()
        self._started = False
        self.last_torque = None
        self.n_saturated = 0

    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The current ``(x_d (2,) [m], n_par (2,))`` of Algorithm 1 (``n_par = 0`` while approaching)."""
        if self.phase == "approach":
            return np.asarray(self.task.x_inside, dtype=np.float64), np.zeros(2)
        n_perp = np.asarray(self.task.normal, dtype=np.float64)
        return np.asarray(self.task.x_target, dtype=np.float64) - n_perp * self.task.delta, self.task.tangent

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Eq. (14) torque ``(n,)`` [N m]; advances Algorithm 1 and the integral."""
        q, qd = self._state(q, qd)
        if self.phase == "approach" and self.in_contact(float(t), q, qd):
            self.phase = "slide"
            self.contact_time = float(t)
        xd, n_par = self.reference()
        m = self.model
        x = m.tip(q)
        jac = m.tip_jacobian(q)
        err = xd - x
        if self.phase == "slide" and abs(float(n_par @ err)) < self.task.epsilon:
            self.done = True
        tau = (jac.T @ (self.Kc @ err - self.Dc @ (jac @ qd)) + m.coriolis(q, qd) @ qd + m.gravity(q)
               + self.params.stiffness * q + self.integral_gain * (jac.T @ n_par) * self._integral)
        self._integral += self.T * float(n_par @ err)
        return tau

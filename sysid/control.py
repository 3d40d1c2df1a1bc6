"""Reference controllers of 001, parametrised by an identified :class:`~sysid.params.ArmParams`.

* :class:`CurvatureController` — 001 eq. (12): dynamic curvature tracking with integral action,
  τ = K q̄ + D q̄' + C(q, q̇) q̄' + B(q) q̄'' + G(q) + I_q ∫(q̄ − q) dt.
  (The extracted eq. (12) reads ``C(q, q̇) q̄''``; the closed loop eq. (13) it leads to requires
  ``C(q, q̇) q̄'``, which is what is implemented.)
* :class:`CartesianImpedanceController` — 001 eq. (14) with the approach-and-slide logic of
  Algorithm 1: τ = Jᵀ(K_c (x_d − x) − D_c J q̇) + C q̇ + G + K q + I_c Jᵀ n∥ ∫ n∥ᵀ (x_d − x) dt.
* :class:`InputFilter` — 001 eq. (16): commands from torques through
  (1/α̂)(γ̂ s + 1)²/(5 T s + 1)², which cancels the identified actuator dynamics α/(γ s + 1)² and
  replaces them by a double pole at 5T; discretised at the control period T by the bilinear
  (Tustin) transform.

All controllers run at a fixed sampling period ``T`` [s] (001: 0.015 s) and keep their state
(integrals, filter states) inside; :meth:`reset` starts them again.  They support arms with one
torque actuator per segment (``actuation.kind == "segment_torque"``), as in 001.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.signal import cont2discrete

from sysid.errors import ParameterError
from sysid.params import ArmParams

__all__ = [
    "InputFilter",
    "CurvatureController",
    "CartesianImpedanceController",
    "reference_001",
    "SurfaceTask",
]


def _require_torque(params: ArmParams) -> None:
    if params.actuation.kind != "segment_torque":
        raise ParameterError(
            "the 001 controllers map torques to commands one actuator per segment; these params use "
            f"actuation kind {params.actuation.kind!r}"
        )


class InputFilter:
    """001 eq. (16): u = (1/α̂)(γ̂ s + 1)²/(5 T s + 1)² τ, per actuator, discretised at ``T``.

    Parameters
    ----------
    params
        Identified arm (α̂ = ``actuation.gain``, γ̂ = ``actuation.gamma``).
    T
        Control period [s]; the filter's own double pole sits at 5T.
    """

    def __init__(self, params: ArmParams, T: float = 0.015) -> None:
        _require_torque(params)
        if not T > 0:
            raise ParameterError(f"T must be > 0 [s], got {T}")
        self.T = float(T)
        m = params.n_actuators
        self._b = np.zeros((m, 3))
        self._a = np.zeros((m, 3))
        for j in range(m):
            g = float(params.actuation.gamma[j])
            alpha = float(params.actuation.gain[j])
            tf = 5.0 * T
            num = np.array([g * g, 2 * g, 1.0]) / alpha
            den = np.array([tf * tf, 2 * tf, 1.0])
            bd, ad, _ = cont2discrete((num, den), T, method="bilinear")
            self._b[j] = np.ravel(bd)[-3:] / ad[0]
            self._a[j] = ad / ad[0]
        self.reset()

    def reset(self, tau0: np.ndarray | None = None) -> None:
        """Clear the filter; with ``tau0`` start at the steady state of a constant torque."""
        m = self._b.shape[0]
        # direct form II transposed states
        self._z = np.zeros((m, 2))
        if tau0 is not None:
            tau0 = np.asarray(tau0, float)
            u0 = tau0 * np.sum(self._b, axis=1) / np.sum(self._a, axis=1)
            # steady state: z1 = b2 x − a2 y ; z0 = b1 x − a1 y + z1
            z1 = self._b[:, 2] * tau0 - self._a[:, 2] * u0
            z0 = self._b[:, 1] * tau0 - self._a[:, 1] * u0 + z1
            self._z = np.stack([z0, z1], axis=1)

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        """One sample: torques ``(m,)`` [N m] → commands ``(m,)`` [native unit]."""
        x = np.asarray(tau, float)
        b, a, z = self._b, self._a, self._z
        y = b[:, 0] * x + z[:, 0]
        z0 = b[:, 1] * x - a[:, 1] * y + z[:, 1]
        z1 = b[:, 2] * x - a[:, 2] * y
        self._z = np.stack([z0, z1], axis=1)
        return y


def reference_001(t: np.ndarray | float, n: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """001 eq. (15): q̄_i(t) = π/20 − (π/24) cos(2π t / 3) for every segment, with derivatives.

    Returns
    -------
    q, qd, qdd
        ``(..., n)`` [rad], [rad/s], [rad/s²].
    """
    t = np.asarray(t, float)[..., None] * np.ones(n)
    w = 2.0 * np.pi / 3.0
    q = np.pi / 20 - np.pi / 24 * np.cos(w * t)
    qd = np.pi / 24 * w * np.sin(w * t)
    qdd = np.pi / 24 * w * w * np.cos(w * t)
    return q, qd, qdd


class CurvatureController:
    """001 eq. (12) curvature tracking with integral action, plus the eq. (16) input filter.

    Parameters
    ----------
    params
        The identified arm (the model the controller compensates).
    integral_gain
        I_q [N m/(rad s)] (001 tried 0, 0.08 and 0.3).
    T
        Control period [s].
    reference
        ``f(t) -> (q̄, q̄', q̄'')`` each ``(n,)``; default 001 eq. (15).
    """

    def __init__(
        self,
        params: ArmParams,
        integral_gain: float = 0.0,
        T: float = 0.015,
        reference: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        from sysid.model import PlanarPCC

        _require_torque(params)
        if integral_gain < 0:
            raise ParameterError(f"integral_gain I_q must be >= 0, got {integral_gain}")
        self.params = params
        self.model = PlanarPCC(params)
        self.integral_gain = float(integral_gain)
        self.T = float(T)
        self.reference = reference or (lambda t: tuple(a for a in reference_001(t, params.n_segments)))
        self.filter = InputFilter(params, T)
        self.reset()

    def reset(self) -> None:
        """Clear the integral and the input filter."""
        self._integral = np.zeros(self.params.n_segments)
        self.filter.reset()
        self._started = False

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Eq. (12) torque ``(n,)`` [N m] at time ``t`` [s] for the measured state (advances the integral)."""
        qr, qdr, qddr = self.reference(t)
        m = self.model
        B = m.inertia(q)
        C = m.coriolis(q, qd)
        tau = (self.params.stiffness * qr + self.params.damping * qdr + C @ qdr + B @ qddr
               + m.gravity(q) + self.integral_gain * self._integral)
        self._integral = self._integral + self.T * (qr - q)
        return tau

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Commands ``(m,)`` for this control period (torque through the eq. (16) filter)."""
        tau = self.torque(t, q, qd)
        if not self._started:
            self.filter.reset(tau)
            self._started = True
        return self.filter(tau)


@dataclass(frozen=True)
class SurfaceTask:
    """Algorithm 1 of 001: approach a wall, then slide along it to a target.

    Attributes
    ----------
    x_inside
        x₀ [m]: a point inside the environment (the approach reference).
    x_target
        x_t [m]: the final target on the surface.
    normal
        n⊥: unit normal of the surface pointing out of the environment.
    delta
        δ [m]: how far inside the surface the sliding reference sits (keeps contact).
    epsilon
        ε [m]: stop when the error along the surface is below this.
    """

    x_inside: tuple[float, float] = (0.283, 0.135)
    x_target: tuple[float, float] = (0.220, 0.160)
    normal: tuple[float, float] = (-1.0, 0.0)
    delta: float = 0.05
    epsilon: float = 0.005


class CartesianImpedanceController:
    """001 eq. (14) Cartesian impedance at the tip with Algorithm 1's approach-and-slide logic.

    Parameters
    ----------
    params
        The identified arm.
    task
        :class:`SurfaceTask` (001 §IV-D values by default).
    stiffness, damping
        K_c [N/m] and D_c [N s/m] (diagonal; 001 eq. 17: 13 and 6).
    integral_gain
        I_c (001: 1.9).
    T
        Control period [s].
    in_contact
        ``f(t, q, qd) -> bool``: the contact signal (from a sensor, mocap or the observer).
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
    ) -> None:
        from sysid.model import PlanarPCC

        _require_torque(params)
        self.params = params
        self.model = PlanarPCC(params)
        self.task = task or SurfaceTask()
        self.Kc = float(stiffness) * np.eye(2)
        self.Dc = float(damping) * np.eye(2)
        self.integral_gain = float(integral_gain)
        self.T = float(T)
        self.in_contact = in_contact or (lambda t, q, qd: False)
        self.filter = InputFilter(params, T)
        self.reset()

    def reset(self) -> None:
        """Back to the approach phase."""
        self.phase = "approach"
        self.contact_time: float | None = None
        self.done = False
        self._integral = 0.0
        self.filter.reset()
        self._started = False

    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (x_d, n∥) of Algorithm 1."""
        n_perp = np.asarray(self.task.normal, float)
        n_perp = n_perp / np.linalg.norm(n_perp)
        if self.phase == "approach":
            return np.asarray(self.task.x_inside, float), np.zeros(2)
        n_par = np.array([-n_perp[1], n_perp[0]])
        return np.asarray(self.task.x_target, float) - n_perp * self.task.delta, n_par

    def torque(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Eq. (14) torque ``(n,)`` [N m] (advances Algorithm 1 and the integral)."""
        if self.phase == "approach" and self.in_contact(t, q, qd):
            self.phase = "slide"
            self.contact_time = float(t)
        xd, n_par = self.reference()
        m = self.model
        x = m.tip(q)
        J = m.tip_jacobian(q)
        err = xd - x
        if self.phase == "slide" and abs(n_par @ (x - xd)) < self.task.epsilon:
            self.done = True
        tau = (J.T @ (self.Kc @ err - self.Dc @ (J @ qd)) + m.coriolis(q, qd) @ qd + m.gravity(q)
               + self.params.stiffness * q + self.integral_gain * (J.T @ n_par) * self._integral)
        self._integral += self.T * float(n_par @ err)
        return tau

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Commands ``(m,)`` for this control period."""
        tau = self.torque(t, q, qd)
        if not self._started:
            self.filter.reset(tau)
            self._started = True
        return self.filter(tau)

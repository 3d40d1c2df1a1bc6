"""Contact-force observers: generalised-momentum residual (003) and quasi-static observer (000).

Both observers estimate the generalised external torque τ_ext [N m] acting on a planar PCC arm
from the configuration q (and, for the momentum observer, q̇) and the actuator commands, using the
identified model of ``params.toml``.  Each runs online (one :meth:`step` per sample, for use in a
control loop) and offline (:meth:`run` over a whole recording); the two give the same numbers
(``run`` is a loop over ``step`` with the model evaluated in batch beforehand).

Momentum residual (De Luca, 003)
    With p = B(q) q̇ and Ḃ = C + Cᵀ, the dynamics B q̈ + (C + D) q̇ + G + K q = τ + τ_ext give
    ṗ = τ + Cᵀ q̇ − G − K q − D q̇ + τ_ext.  The residual
    r(t) = K_O [ p(t) − p(0) − ∫₀ᵗ (τ + Cᵀ q̇ − G − K q − D q̇ + r) ds ]
    obeys ṙ = K_O (τ_ext − r): a first-order low-pass of τ_ext with bandwidth K_O [1/s].
    Discretised at the recording's sample times with the trapezoidal rule for the model terms and
    an implicit (backward) term for r, which is unconditionally stable for any K_O·Δt.

Quasi-static observer (Della Santina, 000)
    For arms whose inertia is negligible, D q̇ = −K q − G + A u + τ_ext.  The observer integrates
    D q̂' = −K q − G + A u + τ̂_ext with τ̂_ext = γ_O D (q − q̂); the error obeys
    D ė = −γ_O D e − τ_ext, so τ̂_ext → τ_ext with time constant 1/γ_O [s] and needs no q̇.
    (000 writes the injection as γ D (q̂ − q) with the opposite sign convention for the error;
    the stable choice is the one above.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid._validation import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.params import ArmParams

__all__ = [
    "MomentumObserver",
    "QuasiStaticObserver",
    "ObserverOutput",
    "actuator_efforts",
]


def actuator_efforts(params: ArmParams, t_s: np.ndarray, t_u_s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Actuator efforts e(t) from commands through the identified actuator model.

    Parameters
    ----------
    params
        Identified arm (``actuation.gain`` α, ``gamma`` γ, ``dead_time``).
    t_s
        ``(N,)`` times at which efforts are wanted [s].
    t_u_s
        ``(M,)`` command sample times [s] (zero-order hold between them).
    u
        ``(M, m)`` commands in their native unit.

    Returns
    -------
    numpy.ndarray
        ``(N, m)`` efforts [N m] or [N]: ``α_j · (u_j delayed, filtered by 1/(γ_j s + 1)²)``.
    """
    from sysid.actuator import filter_commands

    u = as_array("commands", u, (None, params.n_actuators),
                 hint=f"the params describe {params.n_actuators} actuators")
    x = filter_commands(np.asarray(t_s, float), np.asarray(t_u_s, float), u,
                        params.actuation.gamma, params.actuation.dead_time)
    return x * params.actuation.gain[None, :]


@dataclass(frozen=True, eq=False)
class ObserverOutput:
    """Result of an offline observer run.

    Attributes
    ----------
    t
        ``(N,)`` [s].
    tau_ext
        ``(N, n)`` estimated generalised external torque [N m].
    extra
        Observer-specific internal signals (``momentum`` (N, n) for the momentum observer,
        ``q_hat`` (N, n) for the quasi-static observer).
    """

    t: np.ndarray
    tau_ext: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)


class _Base:
    def __init__(self, params: ArmParams) -> None:
        if not isinstance(params, ArmParams):
            raise ParameterError(
                f"observer needs ArmParams (load params.toml with ArmParams.load), got {type(params).__name__}"
            )
        from sysid.model import PlanarPCC

        self.params = params
        self.model = PlanarPCC(params)
        self.n = params.n_segments

    def _check(self, name: str, a: Any, width: int) -> np.ndarray:
        arr = as_array(name, a, (None, width) if np.ndim(a) == 2 else (width,))
        if not np.all(np.isfinite(arr)):
            raise DataError(f"observer: {name} holds NaN/inf; bridge gaps before observing")
        return arr

    def _check_shapes(self, t: np.ndarray, q: np.ndarray, effort: np.ndarray) -> None:
        n, m = self.n, self.params.n_actuators
        if q.ndim != 2 or q.shape[1] != n:
            raise ShapeError(
                f"observer: q must be (N, {n}) for these params ({n} segments), got {q.shape}; "
                "were the params fitted for another arm?"
            )
        if effort.ndim != 2 or effort.shape != (q.shape[0], m):
            raise ShapeError(f"observer: effort must be (N={q.shape[0]}, {m}), got {effort.shape}")
        if t.shape != (q.shape[0],) or np.any(np.diff(t) <= 0):
            raise DataError("observer: t must be (N,) strictly increasing [s]")


class MomentumObserver(_Base):
    """Generalised-momentum residual observer (003).

    Parameters
    ----------
    params
        Identified :class:`~sysid.params.ArmParams`.
    gain
        K_O [1/s], scalar or ``(n,)``; the residual follows τ_ext with time constant 1/K_O.

    Examples
    --------
    Offline: ``out = MomentumObserver(params, gain=50).run(t, q, qd, effort)``.
    Online: ``obs.reset(t0, q0, qd0)`` then ``r = obs.step(t, q, qd, effort)`` per sample.
    """

    def __init__(self, params: ArmParams, gain: float | np.ndarray = 50.0) -> None:
        super().__init__(params)
        g = np.broadcast_to(np.asarray(gain, dtype=float), (self.n,)).copy()
        if np.any(~np.isfinite(g)) or np.any(g <= 0):
            raise ParameterError(f"observer gain K_O must be > 0 [1/s], got {gain!r}")
        self.gain = g
        self._state: dict[str, Any] | None = None

    # model terms β = τ + Cᵀ q̇ − G − K q − D q̇ and momentum p = B q̇ for a batch of samples
    def _terms(self, q: np.ndarray, qd: np.ndarray, effort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        B = m.inertia(q)
        C = m.coriolis(q, qd)
        p = np.einsum("...ij,...j->...i", B, qd)
        beta = (m.actuation(q, effort) + np.einsum("...ji,...j->...i", C, qd) - m.gravity(q)
                - m.stiffness_torque(q) - m.damping_torque(qd))
        return p, beta

    def reset(self, t0: float, q0: np.ndarray, qd0: np.ndarray, effort0: np.ndarray) -> None:
        """Start the online observer at time ``t0`` [s] from state ``(q0, qd0)`` and effort ``effort0``."""
        q0 = self._check("q", q0, self.n)
        qd0 = self._check("qd", qd0, self.n)
        e0 = self._check("effort", effort0, self.params.n_actuators)
        p0, b0 = self._terms(q0, qd0, e0)
        self._state = {"t": float(t0), "p0": p0, "beta": b0, "integral": np.zeros(self.n),
                       "rsum": np.zeros(self.n)}

    def step(self, t: float, q: np.ndarray, qd: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Advance to time ``t`` [s] with the new sample; returns r ≈ τ_ext ``(n,)`` [N m]."""
        if self._state is None:
            raise DataError("observer: call reset(t0, q0, qd0, effort0) before step()")
        s = self._state
        dt = float(t) - s["t"]
        if dt <= 0:
            raise DataError(f"observer: time must increase, got t={t} after {s['t']}")
        p, beta = self._terms(self._check("q", q, self.n), self._check("qd", qd, self.n),
                              self._check("effort", effort, self.params.n_actuators))
        r = self._advance(s, dt, p, beta)
        s["t"] = float(t)
        return r

    def _advance(self, s: dict[str, Any], dt: float, p: np.ndarray, beta: np.ndarray) -> np.ndarray:
        # model terms by the trapezoidal rule; the r term implicitly (backward Euler):
        # r_k = K_O (p_k − p_0 − I_k − R_{k−1} − dt r_k)  ⇒  r_k = K_O (p_k − p_0 − I_k − R_{k−1}) / (1 + K_O dt)
        s["integral"] = s["integral"] + 0.5 * dt * (beta + s["beta"])
        r = self.gain * (p - s["p0"] - s["integral"] - s["rsum"]) / (1.0 + self.gain * dt)
        s["rsum"] = s["rsum"] + dt * r
        s["beta"] = beta
        return r

    def run(self, t: np.ndarray, q: np.ndarray, qd: np.ndarray, effort: np.ndarray) -> ObserverOutput:
        """Offline run over a whole recording.

        Parameters
        ----------
        t
            ``(N,)`` [s].
        q, qd
            ``(N, n)`` [rad], [rad/s].
        effort
            ``(N, m)`` actuator efforts (see :func:`actuator_efforts`).
        """
        t = np.asarray(t, dtype=float)
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        effort = np.asarray(effort, dtype=float)
        self._check_shapes(t, q, effort)
        if qd.shape != q.shape:
            raise ShapeError(f"observer: qd must have the shape of q {q.shape}, got {qd.shape}")
        for name, a in (("q", q), ("qd", qd), ("effort", effort)):
            if not np.all(np.isfinite(a)):
                raise DataError(f"observer: {name} holds NaN/inf; bridge gaps before observing")
        p, beta = self._terms(q, qd, effort)  # batch evaluation of the model
        s = {"t": t[0], "p0": p[0], "beta": beta[0], "integral": np.zeros(self.n), "rsum": np.zeros(self.n)}
        r = np.zeros_like(q)
        for k in range(1, t.size):
            r[k] = self._advance(s, t[k] - t[k - 1], p[k], beta[k])
        return ObserverOutput(t=t, tau_ext=r, extra={"momentum": p})


class QuasiStaticObserver(_Base):
    """Quasi-static external-torque observer of 000 (no velocity needed).

    Parameters
    ----------
    params
        Identified :class:`~sysid.params.ArmParams` (its damping must be > 0).
    gain
        γ_O [1/s]; τ̂_ext follows τ_ext with time constant 1/γ_O.
    """

    def __init__(self, params: ArmParams, gain: float = 20.0) -> None:
        super().__init__(params)
        if not np.isfinite(gain) or gain <= 0:
            raise ParameterError(f"observer gain γ_O must be > 0 [1/s], got {gain!r}")
        if np.any(params.damping <= 0):
            raise ParameterError("quasi-static observer needs damping > 0 on every segment; use the momentum observer")
        self.gain = float(gain)
        self._d = np.asarray(params.damping, dtype=float)
        self._state: dict[str, Any] | None = None

    def _known(self, q: np.ndarray, effort: np.ndarray) -> np.ndarray:
        m = self.model
        return -m.stiffness_torque(q) - m.gravity(q) + m.actuation(q, effort)

    def reset(self, t0: float, q0: np.ndarray, effort0: np.ndarray) -> None:
        """Start at ``t0`` [s] with q̂ = q0."""
        q0 = self._check("q", q0, self.n)
        e0 = self._check("effort", effort0, self.params.n_actuators)
        self._state = {"t": float(t0), "q_hat": q0.copy(), "known": self._known(q0, e0), "q": q0.copy()}

    def _advance(self, s: dict[str, Any], dt: float, q: np.ndarray, known: np.ndarray) -> np.ndarray:
        # D q̂' = known + γ D (q − q̂): exact update for the linear part over dt with the
        # model terms held at their mean over the step (trapezoid), q held at the new sample.
        a = np.exp(-self.gain * dt)
        forcing = 0.5 * (known + s["known"]) / self._d  # [rad/s]
        q_inf = q + forcing / self.gain                  # equilibrium of q̂ for this step
        q_hat = q_inf + (s["q_hat"] - q_inf) * a
        s["q_hat"], s["known"], s["q"] = q_hat, known, q
        return self.gain * self._d * (q - q_hat)

    def step(self, t: float, q: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Advance to ``t`` [s]; returns τ̂_ext ``(n,)`` [N m]."""
        if self._state is None:
            raise DataError("observer: call reset(t0, q0, effort0) before step()")
        s = self._state
        dt = float(t) - s["t"]
        if dt <= 0:
            raise DataError(f"observer: time must increase, got t={t} after {s['t']}")
        q = self._check("q", q, self.n)
        tau = self._advance(s, dt, q, self._known(q, self._check("effort", effort, self.params.n_actuators)))
        s["t"] = float(t)
        return tau

    def run(self, t: np.ndarray, q: np.ndarray, effort: np.ndarray) -> ObserverOutput:
        """Offline run; ``q`` (N, n) [rad], ``effort`` (N, m)."""
        t = np.asarray(t, dtype=float)
        q = np.asarray(q, dtype=float)
        effort = np.asarray(effort, dtype=float)
        self._check_shapes(t, q, effort)
        for name, a in (("q", q), ("effort", effort)):
            if not np.all(np.isfinite(a)):
                raise DataError(f"observer: {name} holds NaN/inf; bridge gaps before observing")
        known = self._known(q, effort)
        s = {"t": t[0], "q_hat": q[0].copy(), "known": known[0], "q": q[0].copy()}
        out = np.zeros_like(q)
        q_hat = np.zeros_like(q)
        q_hat[0] = q[0]
        for k in range(1, t.size):
            out[k] = self._advance(s, t[k] - t[k - 1], q[k], known[k])
            q_hat[k] = s["q_hat"]
        return ObserverOutput(t=t, tau_ext=out, extra={"q_hat": q_hat})

"""The 001 controllers in closed loop with a simulated plant, sampled at the control period ``T``.

:func:`simulate_closed_loop` runs a sampled-data loop: at every ``t_k = k T`` the controller reads
the plant's ``(q, q')`` (optionally with mocap-like noise), returns commands that are held for
``T``, and the plant (:func:`sysid.simulate.integrator.simulate`) integrates the arm, its actuator filters
``alpha/(gamma s + 1)^2`` (their state carries over from one period to the next through
``simulate(..., filter0=...)``), dead times and contact models over ``[t_k, t_k + T]``.  The
plant is normally *not* the controller's model: the controller holds identified parameters and
the plant the simulator's truth.

Two experiments of 001 are packaged:

* :func:`curvature_tracking` — eq. (12) with eq. (16) tracking eq. (15) for several integral
  gains ``I_q``; the figure of merit is :func:`tracking_l2`, the root mean square over time of the
  Euclidean norm of the curvature error vector,
  ``L2 = sqrt(mean_k ||qr(t_k) - q(t_k)||_2^2)`` [rad] (001 §IV-C reports an "L2-norm of the error"
  in rad without defining it further; a time integral would carry s^(1/2), so the RMS is the
  reading that matches its unit).
* :func:`surface_following` — eq. (14) with Algorithm 1 against a :class:`~sysid.simulate.contact.Wall`;
  the contact signal is a force threshold on the wall's force at the tip (a tip force sensor).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.checks import as_array, check_finite
from sysid.control.controllers import (
    CartesianImpedanceController,
    CurvatureController,
    SurfaceTask,
    reference_001,
)
from sysid.errors import ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = [
    "ClosedLoopResult",
    "ForceContactSensor",
    "SurfaceRun",
    "TrackingRun",
    "curvature_tracking",
    "loop_start",
    "simulate_closed_loop",
    "surface_following",
    "tracking_l2",
    "L2_001",
]

L2_001: dict[float, float] = {0.0: 0.1311, 0.08: 0.0965, 0.3: 0.0861}
"""001 §IV-C: the L2 tracking error [rad] of eq. (15) on the physical arm for each ``I_q`` [N m/(rad s)]."""

Controller = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """A sampled closed-loop run.

    Attributes
    ----------
    t : (K + 1,) [s]
        Sample times ``k T``, ``k = 0..K``.
    q, qd : (K + 1, n) [rad], [rad/s]
        The plant's true state at ``t``.
    q_measured, qd_measured : (K, n)
        What the controller read at ``t[:-1]`` (true state plus noise).
    u : (K, m) [command unit]
        Commands issued at ``t[:-1]``, each held for one period.
    tau : (K, n) [N m]
        The controller's torque before its input filter (NaN where the controller keeps none).
    effort : (K + 1, m)
        The plant's actuator efforts at ``t``.
    tip : (K + 1, 2) [m]
        Plant tip position.
    contact_force : (K + 1, 2) [N]
        Sum of the forces of the plant's contact models at ``t`` (base frame).
    plant : ArmParams
    T : float [s]
    stats : dict
        ``periods``, ``integrator_steps``, ``seconds``.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_measured: np.ndarray
    qd_measured: np.ndarray
    u: np.ndarray
    tau: np.ndarray
    effort: np.ndarray
    tip: np.ndarray
    contact_force: np.ndarray
    plant: ArmParams
    T: float
    stats: dict[str, Any] = field(default_factory=dict)


class ForceContactSensor:
    """``isInContact()`` of Algorithm 1 from a force measured at the tip.

    The closed loop calls :meth:`update` with the plant's contact force at each sample; calling the
    sensor as ``f(t, q, qd)`` says whether ``|f| > threshold_N``.

    Parameters
    ----------
    threshold_N
        Contact threshold [N], > 0.
    """

    def __init__(self, threshold_N: float = 0.02) -> None:
        v = float(threshold_N)
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(f"threshold_N: expected a force > 0 [N], got {threshold_N!r}")
        self.threshold_N = v
        self.force = np.zeros(2)

    def update(self, force: np.ndarray) -> None:
        """Store the latest measured force ``(2,)`` [N]."""
        self.force = np.asarray(force, dtype=np.float64).reshape(2)

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> bool:
        return bool(np.hypot(*self.force) > self.threshold_N)


def _delayed_schedule(t_hist: np.ndarray, u_hist: np.ndarray, dead: np.ndarray, a: float, b: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Commands as the actuators see them on ``[a, b)``: ``u_j(t - dead_j)``, zero-order held."""
    bps = [np.array([a])]
    for d in np.unique(dead):
        if d > 0:
            c = t_hist + d
            bps.append(c[(c > a) & (c < b)])
    bp = np.unique(np.concatenate(bps))
    vals = np.empty((bp.size, u_hist.shape[1]))
    for j, d in enumerate(dead):
        idx = np.clip(np.searchsorted(t_hist, bp - d + 1e-12, side="right") - 1, 0, t_hist.size - 1)
        vals[:, j] = u_hist[idx, j]
    return bp, vals


def loop_start(controller: Any, T: float | None, duration_s: float, q0: Any, qd0: Any, n_q: int, q_noise: float,
               qd_noise: float, seed: int | None, *, noise_names: str = "q_noise, qd_noise"
               ) -> tuple[float, float, np.ndarray, np.ndarray, np.random.Generator | None]:
    """Check and set up a sampled-data loop (shared by the planar and the spatial loops).

    Parameters
    ----------
    controller
        Its ``T`` [s] is the period when ``T`` is None.
    T, duration_s : [s]
        Control period and length of the run (at least one period).
    q0, qd0 : (n_q,)
        Initial state (default zeros).
    n_q
        Number of generalised coordinates.
    q_noise, qd_noise
        Standard deviations of the sampled state's noise (>= 0).
    seed
        Seed of the noise (required when a level is > 0).
    noise_names
        How the caller names the two noise arguments (in the error message).

    Returns
    -------
    period [s], duration [s], q (n_q,), qd (n_q,), the noise generator (None without noise)
    """
    period = float(getattr(controller, "T", math.nan) if T is None else T)
    if not (math.isfinite(period) and period > 0):
        raise ParameterError(f"T: give the control period [s] > 0 (the controller has none), got {T!r}")
    dur = float(duration_s)
    if not (math.isfinite(dur) and dur >= period):
        raise ParameterError(f"duration_s: expected at least one period ({period} s), got {duration_s!r}")
    q = np.zeros(n_q) if q0 is None else as_array("q0", q0, (n_q,)).reshape(n_q).copy()
    qd = np.zeros(n_q) if qd0 is None else as_array("qd0", qd0, (n_q,)).reshape(n_q).copy()
    check_finite("q0", q)
    check_finite("qd0", qd)
    if q_noise < 0 or qd_noise < 0:
        raise ParameterError(f"{noise_names}: noise levels must be >= 0")
    noisy = q_noise > 0 or qd_noise > 0
    if noisy and seed is None:
        raise ParameterError("seed: noise on the sampled state needs an explicit seed")
    return period, dur, q, qd, (np.random.default_rng(seed) if noisy else None)


def simulate_closed_loop(
    plant: ArmParams,
    controller: Controller,
    duration_s: float,
    *,
    T: float | None = None,
    q0: Any = None,
    qd0: Any = None,
    external: Sequence[Any] = (),
    q_noise_rad: float = 0.0,
    qd_noise_rad_s: float = 0.0,
    seed: int | None = None,
    contact_sensor: ForceContactSensor | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
) -> ClosedLoopResult:
    """Run ``controller`` against ``plant`` for ``duration_s`` at the sampling period ``T``.

    Parameters
    ----------
    plant
        The simulated arm (the truth).
    controller
        ``f(t [s], q (n,), qd (n,)) -> u (m,)``, called once per period (e.g. a
        :class:`~sysid.control.controllers.CurvatureController`); its ``last_torque`` is recorded if present.
    duration_s : [s]
        Length of the run; ``K = round(duration_s / T)`` periods.
    T : [s]
        Sampling period; default ``controller.T``.
    q0, qd0 : (n,) [rad], [rad/s]
        Initial plant state (default zeros).  The plant's actuator filters start at rest at the
        first command.
    external
        The plant's force models (:class:`~sysid.simulate.contact.Wall`, :class:`~sysid.simulate.contact.PointForcePulse`).
    q_noise_rad, qd_noise_rad_s
        Standard deviations of white noise added to the sampled state (mocap-like); 0: exact.
    seed
        Seed of the noise (required when a noise level is > 0).
    contact_sensor
        Updated with the plant's contact force before each controller call.
    rtol, atol
        Integrator tolerances (:func:`sysid.simulate.integrator.simulate`).

    Returns
    -------
    ClosedLoopResult
    """
    from sysid.simulate.integrator import simulate

    if not isinstance(plant, ArmParams):
        raise ParameterError(f"plant: expected an ArmParams, got {type(plant).__name__}")
    if not callable(controller):
        raise ParameterError("controller: expected a callable f(t, q, qd) -> commands")
    n, m = plant.n_segments, plant.n_actuators
    period, dur, q, qd, rng = loop_start(controller, T, duration_s, q0, qd0, n, q_noise_rad, qd_noise_rad_s, seed,
                                         noise_names="q_noise_rad, qd_noise_rad_s")
    n_per = int(round(dur / period))
    dead = np.asarray(plant.actuation.dead_time, dtype=np.float64)
    sim_plant = plant.replace(actuation_dead_time=0.0) if np.any(dead > 0) else plant

    t = np.arange(n_per + 1) * period
    qs = np.empty((n_per + 1, n))
    qds = np.empty((n_per + 1, n))
    qm = np.empty((n_per, n))
    qdm = np.empty((n_per, n))
    us = np.empty((n_per, m))
    taus = np.full((n_per, n), np.nan)
    eff = np.zeros((n_per + 1, m))
    cf = np.zeros((n_per + 1, 2))
    qs[0], qds[0] = q, qd
    filt: np.ndarray | None = None
    t_hist = np.empty(0)
    u_hist = np.empty((0, m))
    steps = 0
    clock = time.perf_counter()
    for k in range(n_per):
        tk, tk1 = float(t[k]), float(t[k + 1])
        q_read, qd_read = q.copy(), qd.copy()
        if rng is not None:
            q_read += rng.normal(scale=q_noise_rad, size=n)
            qd_read += rng.normal(scale=qd_noise_rad_s, size=n)
        qm[k], qdm[k] = q_read, qd_read
        if contact_sensor is not None:
            contact_sensor.update(cf[k])
        u = np.asarray(controller(tk, q_read, qd_read), dtype=np.float64).reshape(-1)
        if u.shape != (m,) or not np.all(np.isfinite(u)):
            raise ShapeError(f"controller: expected {m} finite commands at t={tk:.3f} s, got {u!r}")
        us[k] = u
        last = getattr(controller, "last_torque", None)
        if last is not None and np.shape(last) == (n,):
            taus[k] = last
        t_hist = np.append(t_hist, tk)
        u_hist = np.vstack([u_hist, u])
        bp, vals = _delayed_schedule(t_hist, u_hist, dead, tk, tk1)
        if filt is None:  # the actuators at rest at the first command they see
            filt = np.stack([vals[0], vals[0]], axis=1)
        res = simulate(sim_plant, bp, vals, tk1, t_out=[tk, tk1], q0=q, qd0=qd, filter0=filt,
                       external=external, rtol=rtol, atol=atol)
        if k == 0:
            eff[0] = res.effort[0]
            cf[0] = np.sum(res.contact_force[0], axis=0) if res.contact_force.shape[1] else 0.0
        q, qd = res.q[-1].copy(), res.qd[-1].copy()
        filt = res.filter_state[-1].copy()
        qs[k + 1], qds[k + 1] = q, qd
        eff[k + 1] = res.effort[-1]
        if res.contact_force.shape[1]:
            cf[k + 1] = np.sum(res.contact_force[-1], axis=0)
        steps += int(res.stats.get("steps", 0))
    from sysid.model.planar import PlanarPCC

    tip = PlanarPCC(plant).tip(qs)
    return ClosedLoopResult(
        t=t, q=qs, qd=qds, q_measured=qm, qd_measured=qdm, u=us, tau=taus, effort=eff, tip=tip,
        contact_force=cf, plant=plant, T=period,
        stats={"periods": n_per, "integrator_steps": steps, "seconds": time.perf_counter() - clock},
    )


# ----------------------------------------------------------------------------- curvature tracking
def tracking_l2(t: np.ndarray, q: np.ndarray, q_ref: np.ndarray, *, t_from: float = 0.0) -> float:
    """``sqrt(mean_k ||q_ref(t_k) - q(t_k)||_2^2)`` over uniform samples with ``t_k >= t_from`` [rad].

    Parameters
    ----------
    t : (K,) [s]
    q, q_ref : (K, n) [rad]
    t_from : [s]
        Start of the evaluation window.
    """
    tt = np.ravel(np.asarray(t, dtype=np.float64))
    a = np.asarray(q, dtype=np.float64)
    b = np.asarray(q_ref, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[0] != tt.size:
        raise ShapeError(f"q, q_ref: expected two (K={tt.size}, n) arrays, got {a.shape} and {b.shape}")
    sel = tt >= t_from
    if not sel.any():
        raise ParameterError(f"t_from: {t_from} s is after the last sample ({tt[-1]} s)")
    e = b[sel] - a[sel]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


@dataclass(frozen=True, eq=False)
class TrackingRun:
    """Eq. (15) tracked by eq. (12) with one integral gain.

    Attributes
    ----------
    integral_gain : float [N m/(rad s)]
    result : ClosedLoopResult
    reference : (K + 1, n) [rad]
        ``qr`` at ``result.t``.
    l2_error_rad : float
        :func:`tracking_l2` over the whole run.
    l2_error_after_first_period_rad : float
        The same from ``t = 3 s`` on (one period of eq. 15), without the start-up transient.
    rms_per_segment_rad : (n,)
    published_l2_rad : float or None
        001's figure for the same ``I_q`` (physical arm), where it reports one.
    saturated_fraction : float
        Share of the control periods in which a command was clipped to ``command_limits``.
    """

    integral_gain: float
    result: ClosedLoopResult
    reference: np.ndarray
    l2_error_rad: float
    l2_error_after_first_period_rad: float
    rms_per_segment_rad: np.ndarray
    published_l2_rad: float | None
    saturated_fraction: float = 0.0


def curvature_tracking(
    plant: ArmParams,
    model: ArmParams,
    integral_gains: Sequence[float] = (0.0, 0.08, 0.3),
    *,
    duration_s: float = 9.0,
    T: float = 0.015,
    q_noise_rad: float = 0.0,
    qd_noise_rad_s: float = 0.0,
    seed: int | None = None,
    command_limits: tuple[float, float] | None = None,
) -> list[TrackingRun]:
    """001 §IV-C: track eq. (15) with eq. (12) + eq. (16) for each ``I_q``.

    Parameters
    ----------
    plant
        The simulated arm (truth).
    model
        The parameters the controller uses (e.g. identified ones).
    integral_gains
        ``I_q`` values [N m/(rad s)].
    duration_s : [s]
        Run length (default three periods of eq. 15).
    T : [s]
        Control period (001: 0.015 s).
    q_noise_rad, qd_noise_rad_s, seed
        Noise on the sampled state (see :func:`simulate_closed_loop`); every run uses the same seed.
    command_limits
        ``(low, high)`` [native unit]: the actuators' range (001: ``(-1000, 1000)`` ticks).

    Returns
    -------
    list of TrackingRun
        One per gain, in order.  Every run starts at rest at ``qr(0)``.
    """
    n = plant.n_segments
    q0 = reference_001(0.0, n)[0]
    runs = []
    for gain in integral_gains:
        ctrl = CurvatureController(model, integral_gain=gain, T=T, command_limits=command_limits)
        res = simulate_closed_loop(plant, ctrl, duration_s, q0=q0, q_noise_rad=q_noise_rad,
                                   qd_noise_rad_s=qd_noise_rad_s, seed=seed)
        ref = reference_001(res.t, n)[0]
        e = ref - res.q
        published = next((v for k, v in L2_001.items() if abs(k - float(gain)) < 1e-12), None)
        runs.append(TrackingRun(
            integral_gain=float(gain), result=res, reference=ref,
            l2_error_rad=tracking_l2(res.t, res.q, ref),
            l2_error_after_first_period_rad=tracking_l2(res.t, res.q, ref, t_from=min(3.0, float(res.t[-1]))),
            rms_per_segment_rad=np.sqrt(np.mean(e * e, axis=0)),
            published_l2_rad=published,
            saturated_fraction=ctrl.n_saturated / max(len(res.t) - 1, 1),
        ))
    return runs


# ----------------------------------------------------------------------------- surface following
@dataclass(frozen=True, eq=False)
class SurfaceRun:
    """Eq. (14) + Algorithm 1 against a wall.

    Attributes
    ----------
    result : ClosedLoopResult
    task : SurfaceTask
    wall : sysid.simulate.contact.Wall
    contact_time_s : float or None
        When the controller switched to sliding (first contact signalled).
    done_time_s : float or None
        First sample at which Algorithm 1's end condition held.
    phase : (K,) str
        ``"approach"`` / ``"slide"`` at each controller call.
    final_tip : (2,) [m]
    final_along_error_m : float
        ``n_par . (x - x_t)`` at the end (the error Algorithm 1 regulates).
    final_penetration_m : float
        Depth of the tip behind the surface at the end (> 0: pressed into it).
    final_contact_force_N : float
        ``|f|`` at the end.
    saturated_fraction : float
        Share of the control periods in which a command was clipped to ``command_limits``.
    """

    result: ClosedLoopResult
    task: SurfaceTask
    wall: Any
    contact_time_s: float | None
    done_time_s: float | None
    phase: tuple[str, ...]
    final_tip: np.ndarray
    final_along_error_m: float
    final_penetration_m: float
    final_contact_force_N: float
    saturated_fraction: float = 0.0


class _Recorder:
    """Wraps a controller to log its phase and end condition at each call."""

    def __init__(self, ctrl: CartesianImpedanceController) -> None:
        self.ctrl = ctrl
        self.T = ctrl.T
        self.phases: list[str] = []
        self.done_time: float | None = None
        self.last_torque: np.ndarray | None = None

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        u = self.ctrl(t, q, qd)
        self.last_torque = self.ctrl.last_torque
        self.phases.append(self.ctrl.phase)
        if self.ctrl.done and self.done_time is None:
            self.done_time = float(t)
        return u


def surface_following(
    plant: ArmParams,
    model: ArmParams,
    task: SurfaceTask | None = None,
    *,
    duration_s: float = 12.0,
    T: float = 0.015,
    stiffness: float = 13.0,
    damping: float = 6.0,
    integral_gain: float = 1.9,
    wall_stiffness: float = 300.0,
    wall_damping: float = 0.5,
    wall_friction: float = 0.1,
    contact_threshold_N: float = 0.02,
    q0: Any = None,
    q_noise_rad: float = 0.0,
    qd_noise_rad_s: float = 0.0,
    seed: int | None = None,
    command_limits: tuple[float, float] | None = None,
) -> SurfaceRun:
    """001 §IV-D: approach a wall, then slide along it to the target (eq. 14 + Algorithm 1).

    Parameters
    ----------
    plant
        The simulated arm (truth).
    model
        The parameters the controller uses.
    task
        :class:`~sysid.control.controllers.SurfaceTask` (default: 001's values in the base frame); the wall's
        surface passes through ``task.x_target`` with normal ``task.normal``.
    duration_s, T : [s]
    stiffness, damping, integral_gain
        ``K_c`` [N/m], ``D_c`` [N s/m], ``I_c`` [N/(m s)] (001 eq. 17 and §IV-D: 13, 6, 1.9).
    wall_stiffness [N/m], wall_damping [N s/m], wall_friction [-]
        The plant's :class:`~sysid.simulate.contact.Wall` (a compliant surface).
    contact_threshold_N : [N]
        Force that counts as contact (:class:`ForceContactSensor`).
    q0 : (n,) [rad]
        Initial configuration at rest (default straight).
    q_noise_rad, qd_noise_rad_s, seed
        Noise on the sampled state.
    command_limits
        ``(low, high)`` [native unit]: the actuators' range (001: ``(-1000, 1000)`` ticks).

    Returns
    -------
    SurfaceRun
    """
    from sysid.simulate.contact import Wall

    task = task if task is not None else SurfaceTask()
    wall = Wall(point=task.x_target, normal=task.normal, stiffness=wall_stiffness, damping=wall_damping,
                friction=wall_friction)
    sensor = ForceContactSensor(contact_threshold_N)
    ctrl = CartesianImpedanceController(model, task, stiffness=stiffness, damping=damping,
                                        integral_gain=integral_gain, T=T, in_contact=sensor,
                                        command_limits=command_limits)
    rec = _Recorder(ctrl)
    res = simulate_closed_loop(plant, rec, duration_s, q0=q0, external=(wall,), q_noise_rad=q_noise_rad,
                               qd_noise_rad_s=qd_noise_rad_s, seed=seed, contact_sensor=sensor)
    tip = res.tip[-1]
    return SurfaceRun(
        result=res, task=task, wall=wall, contact_time_s=ctrl.contact_time, done_time_s=rec.done_time,
        phase=tuple(rec.phases), final_tip=tip,
        final_along_error_m=float(task.along_surface_error(tip)),
        final_penetration_m=float(task.penetration(tip)),
        final_contact_force_N=float(np.hypot(*res.contact_force[-1])),
        saturated_fraction=ctrl.n_saturated / max(len(rec.phases), 1),
    )

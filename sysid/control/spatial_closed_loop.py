"""The spatial controllers in a sampled-data loop with the 3D simulator, and two packaged experiments.

:func:`simulate_spatial_closed_loop` mirrors :func:`sysid.control.closed_loop.simulate_closed_loop`:
at every ``t_k = k T`` the controller reads the plant's ``(q, q')`` (optionally with mocap-like
noise) and returns commands held for ``T``; the plant (:func:`sysid.simulate.spatial.simulate_spatial`)
integrates the arm, its actuator filters ``gain/(gamma s + 1)^2`` (their state carried from one
period to the next through ``filter0``), its dead times and known loads over ``[t_k, t_k + T]``.
The plant holds the truth, the controller its own (e.g. identified) parameters.

Experiments:

* :func:`spatial_curvature_tracking` — :class:`~sysid.control.spatial_control.SpatialCurvatureController`
  tracking a 3D reference (default a cone, :func:`~sysid.control.spatial_control.coning_reference`)
  for several integral gains; figure of merit :func:`~sysid.control.closed_loop.tracking_l2` on ``q``
  [m] (and on the bending angles [rad]).
* :func:`impedance_stiffness` — :class:`~sysid.control.spatial_control.SpatialImpedanceController`
  holding a point while a known force steps on at it; the measured steady displacement against
  the commanded ``K_c^-1 f``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.checks import as_array, check_finite
from sysid.control.closed_loop import loop_start, tracking_l2
from sysid.control.spatial_control import (
    SpatialCurvatureController,
    SpatialImpedanceController,
    SpatialReference,
    coning_reference,
)
from sysid.errors import ParameterError, ShapeError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "ImpedanceRun",
    "SpatialClosedLoopResult",
    "SpatialTrackingRun",
    "bending_angles",
    "impedance_stiffness",
    "simulate_spatial_closed_loop",
    "spatial_curvature_tracking",
]

Controller = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class SpatialClosedLoopResult:
    """A sampled closed-loop run of a spatial arm.

    Attributes
    ----------
    t : (K + 1,) [s]
        Sample times ``k T``.
    q, qd : (K + 1, 3n) [m], [m/s]
        The plant's true state at ``t``.
    q_measured, qd_measured : (K, 3n)
        What the controller read at ``t[:-1]``.
    u : (K, m) [command unit]
        Commands issued at ``t[:-1]``, each held for one period.
    tau : (K, 3n) [N]
        The controller's requested generalised force (NaN where it keeps none).
    tau_residual : (K, 3n) [N]
        The part of ``tau`` its allocation could not give (NaN where it keeps none).
    saturated : (K,) bool
        The allocation was infeasible or a command was clipped.
    effort : (K + 1, m) [Pa, N or N m]
        The plant's actuator efforts at ``t``.
    filter_state : (K + 1, m, 2) [command unit]
        The plant's actuator filter states at ``t``.
    point : (K + 1, 3) [m]
        The plant's point ``point_at`` (default the tip) at ``t``.
    plant : SpatialArmParams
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
    tau_residual: np.ndarray
    saturated: np.ndarray
    effort: np.ndarray
    filter_state: np.ndarray
    point: np.ndarray
    plant: SpatialArmParams
    T: float
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def saturated_fraction(self) -> float:
        """Share of the periods with a saturated allocation or a clipped command."""
        return float(np.mean(self.saturated)) if self.saturated.size else 0.0


def _held_with_delay(t_hist: list[float], u_hist: list[np.ndarray], dead: np.ndarray, a: float, b: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Breaks in ``[a, b)`` and the commands ``u_j(t - dead_j)`` (zero-order held) from each break on."""
    if not np.any(dead > 0):
        return np.array([a]), np.asarray(u_hist[-1])[None, :]
    th = np.asarray(t_hist)
    uh = np.asarray(u_hist)
    shifted = [th + d for d in np.unique(dead) if d > 0]
    cand = np.concatenate([np.array([a])] + [c[(c > a) & (c < b)] for c in shifted])
    starts = np.unique(cand)
    vals = np.empty((starts.size, uh.shape[1]))
    for j in range(uh.shape[1]):
        idx = np.searchsorted(th + dead[j], starts, side="right") - 1
        vals[:, j] = uh[np.maximum(idx, 0), j]
    return starts, vals


def simulate_spatial_closed_loop(
    plant: SpatialArmParams,
    controller: Controller,
    duration_s: float,
    *,
    T: float | None = None,
    q0: Any = None,
    qd0: Any = None,
    loads: Sequence[Any] = (),
    q_noise_m: float = 0.0,
    qd_noise_m_s: float = 0.0,
    seed: int | None = None,
    point_at: tuple[int, float] | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-8,
) -> SpatialClosedLoopResult:
    """Run ``controller`` against ``plant`` for ``duration_s`` at the sampling period ``T``.

    Parameters
    ----------
    plant
        The simulated arm (the truth).
    controller
        ``f(t [s], q (3n,), qd (3n,)) -> u (m,)``, called once per period; its ``last_torque`` and
        ``last_allocation`` (see :mod:`sysid.control.spatial_control`) are recorded if present.
    duration_s : [s]
        Length; ``K = round(duration_s / T)`` periods.
    T : [s]
        Sampling period; default ``controller.T``.
    q0, qd0 : (3n,) [m], [m/s]
        Initial plant state (default straight, at rest).  The plant's actuator filters start at
        rest at the first command.
    loads
        :class:`~sysid.simulate.spatial.KnownLoad` forces on the plant (absolute times).
    q_noise_m, qd_noise_m_s
        Standard deviations of white noise on the sampled ``q`` [m] and ``q'`` [m/s].
    seed
        Seed of the noise (required when a noise level is > 0).
    point_at
        ``(segment, s)`` of the plant point recorded in ``point`` (default the tip).
    rtol, atol
        Integrator tolerances of :func:`~sysid.simulate.spatial.simulate_spatial`.

    Returns
    -------
    SpatialClosedLoopResult
    """
    from sysid.simulate.spatial import simulate_spatial

    if not isinstance(plant, SpatialArmParams):
        raise ParameterError(f"plant: expected a SpatialArmParams, got {type(plant).__name__}")
    if not callable(controller):
        raise ParameterError("controller: expected a callable f(t, q, qd) -> commands")
    nq, m = plant.n_q, plant.n_actuators
    period, dur, q, qd, rng = loop_start(controller, T, duration_s, q0, qd0, nq, q_noise_m, qd_noise_m_s, seed,
                                         noise_names="q_noise_m, qd_noise_m_s")
    n_per = int(round(dur / period))
    dead = np.asarray(plant.actuation.dead_time, dtype=np.float64)
    sim_plant = plant.replace(actuation_dead_time=0.0) if np.any(dead > 0) else plant

    t = np.arange(n_per + 1) * period
    qs, qds = np.empty((n_per + 1, nq)), np.empty((n_per + 1, nq))
    qm, qdm = np.empty((n_per, nq)), np.empty((n_per, nq))
    us = np.empty((n_per, m))
    taus = np.full((n_per, nq), np.nan)
    resid = np.full((n_per, nq), np.nan)
    sat = np.zeros(n_per, dtype=bool)
    eff = np.zeros((n_per + 1, m))
    fs = np.zeros((n_per + 1, m, 2))
    qs[0], qds[0] = q, qd
    filt: np.ndarray | None = None
    t_hist: list[float] = []
    u_hist: list[np.ndarray] = []
    steps = 0
    clock = time.perf_counter()
    for k in range(n_per):
        tk, tk1 = float(t[k]), float(t[k + 1])
        q_read, qd_read = q.copy(), qd.copy()
        if rng is not None:
            q_read += rng.normal(scale=q_noise_m, size=nq)
            qd_read += rng.normal(scale=qd_noise_m_s, size=nq)
        qm[k], qdm[k] = q_read, qd_read
        n_sat_before = getattr(controller, "n_saturated", None)
        u = np.asarray(controller(tk, q_read, qd_read), dtype=np.float64).reshape(-1)
        if u.shape != (m,) or not np.all(np.isfinite(u)):
            raise ShapeError(f"controller: expected {m} finite commands at t={tk:.3f} s, got {u!r}")
        us[k] = u
        last = getattr(controller, "last_torque", None)
        if last is not None and np.shape(last) == (nq,):
            taus[k] = last
        alloc = getattr(controller, "last_allocation", None)
        if alloc is not None:
            resid[k] = alloc.residual
        if n_sat_before is not None:
            sat[k] = getattr(controller, "n_saturated", n_sat_before) > n_sat_before
        t_hist.append(tk)
        u_hist.append(u)
        starts, vals = _held_with_delay(t_hist, u_hist, dead, tk, tk1)
        if filt is None:  # the actuators at rest at the first command they see
            filt = np.stack([vals[0], vals[0]], axis=1)
        res = simulate_spatial(sim_plant, starts, vals, tk1, t_out=[tk, tk1], q0=q, qd0=qd, filter0=filt,
                               loads=loads, rtol=rtol, atol=atol)
        if k == 0:
            eff[0], fs[0] = res.effort[0], res.filter_state[0]
        q, qd = res.q[-1].copy(), res.qd[-1].copy()
        filt = res.filter_state[-1].copy()
        qs[k + 1], qds[k + 1] = q, qd
        eff[k + 1], fs[k + 1] = res.effort[-1], filt
        steps += int(res.stats.get("steps", 0))
    arm = SpatialPCC(plant)
    seg, s = (plant.n_segments - 1, 1.0) if point_at is None else point_at
    return SpatialClosedLoopResult(
        t=t, q=qs, qd=qds, q_measured=qm, qd_measured=qdm, u=us, tau=taus, tau_residual=resid, saturated=sat,
        effort=eff, filter_state=fs, point=arm.point(qs, seg, s), plant=plant, T=period,
        stats={"periods": n_per, "integrator_steps": steps, "seconds": time.perf_counter() - clock},
    )


def bending_angles(params: SpatialArmParams, q: np.ndarray) -> np.ndarray:
    """``(..., n, 2)`` [rad]: ``(dx_i, dy_i) / d_i``, the bending vectors (``theta = |.|``).

    Parameters
    ----------
    params
        The arm (for ``d``).
    q : (..., 3n) [m]
    """
    qq = np.asarray(q, dtype=np.float64)
    q3 = qq.reshape(qq.shape[:-1] + (params.n_segments, 3))
    return q3[..., :2] / params.chamber_distance[:, None]


# ----------------------------------------------------------------------------- curvature tracking
@dataclass(frozen=True, eq=False)
class SpatialTrackingRun:
    """One integral gain tracking a 3D reference.

    Attributes
    ----------
    integral_gain : (3n,) [N/(m s)]
    result : SpatialClosedLoopResult
    reference : (K + 1, 3n) [m]
        ``qr`` at ``result.t``.
    l2_error_m : float
        :func:`~sysid.control.closed_loop.tracking_l2` of ``q`` over the whole run [m].
    l2_error_after_m : float
        The same from ``t_from`` on (without the start-up transient).
    l2_bending_after_rad : float
        The same on the bending vectors ``(dx, dy)/d`` [rad].
    l2_elongation_after_m : float
        The same on the elongations ``dL`` [m].
    saturated_fraction : float
    """

    integral_gain: np.ndarray
    result: SpatialClosedLoopResult
    reference: np.ndarray
    l2_error_m: float
    l2_error_after_m: float
    l2_bending_after_rad: float
    l2_elongation_after_m: float
    saturated_fraction: float


def spatial_curvature_tracking(
    plant: SpatialArmParams,
    model: SpatialArmParams,
    reference: SpatialReference | None = None,
    integral_gains: Sequence[Any] = (0.0, 1.0),
    *,
    duration_s: float = 4.0,
    t_from: float = 2.0,
    T: float = 0.01,
    stiffness_gain: Any = 0.0,
    damping_gain: Any = 0.0,
    relative_gains: bool = True,
    q_noise_m: float = 0.0,
    qd_noise_m_s: float = 0.0,
    seed: int | None = None,
    command_limits: Any = None,
    precompensate: bool = True,
    filter_pole_s: float | None = None,
) -> list[SpatialTrackingRun]:
    """Track a 3D reference with :class:`SpatialCurvatureController` for each integral gain.

    Parameters
    ----------
    plant, model
        The simulated arm (truth) and the parameters the controller uses.
    reference
        ``f(t) -> (qr, qr', qr'')``; default a cone, bends ``(0.15, 0.2, ...)`` rad, 2-s period,
        ``dL = 0.03`` m (chambers push only: the elongation keeps every chamber pressurised).
    integral_gains
        ``I_q`` per run: numbers or ``(3n,)``; with ``relative_gains`` in units of the model's
        ``K`` per second (``I_q = g K``, an error time constant of about ``1/g`` s).
    duration_s, t_from : [s]
        Run length and the start of the evaluation window.
    T : [s]
        Control period.
    stiffness_gain, damping_gain
        ``K_p``, ``K_d``; with ``relative_gains`` as multiples of the model's ``K`` and ``D``.
    relative_gains
        Read the gains as multiples of the model's diagonals (see above).
    q_noise_m, qd_noise_m_s, seed
        Noise on the sampled state (every run uses the same seed).
    command_limits, precompensate, filter_pole_s
        As :class:`SpatialCurvatureController`.

    Returns
    -------
    list of SpatialTrackingRun
        One per gain, each starting at rest at ``qr(0)``.
    """
    n = plant.n_segments
    ref = reference if reference is not None else coning_reference(
        plant, [0.15] + [0.2] * (n - 1), 2.0, 0.03, phase_rad=np.arange(n) * math.pi / 2)
    kd, dd = model.stiffness_diagonal(), model.damping_diagonal()
    scale_k = kd if relative_gains else 1.0
    scale_d = dd if relative_gains else 1.0
    runs = []
    for gain in integral_gains:
        ig = np.broadcast_to(np.asarray(gain, dtype=np.float64) * scale_k, (plant.n_q,)).copy()
        ctrl = SpatialCurvatureController(
            model, ref, stiffness_gain=np.asarray(stiffness_gain) * scale_k,
            damping_gain=np.asarray(damping_gain) * scale_d, integral_gain=ig, T=T,
            command_limits=command_limits, precompensate=precompensate, filter_pole_s=filter_pole_s)
        res = simulate_spatial_closed_loop(plant, ctrl, duration_s, q0=ref(0.0)[0], q_noise_m=q_noise_m,
                                           qd_noise_m_s=qd_noise_m_s, seed=seed)
        qr = np.stack([ref(float(tk))[0] for tk in res.t])
        tf = min(float(t_from), float(res.t[-1]))
        bend, bend_r = bending_angles(plant, res.q), bending_angles(plant, qr)
        runs.append(SpatialTrackingRun(
            integral_gain=ig, result=res, reference=qr,
            l2_error_m=tracking_l2(res.t, res.q, qr),
            l2_error_after_m=tracking_l2(res.t, res.q, qr, t_from=tf),
            l2_bending_after_rad=tracking_l2(res.t, bend.reshape(len(res.t), -1), bend_r.reshape(len(res.t), -1),
                                             t_from=tf),
            l2_elongation_after_m=tracking_l2(res.t, res.q[:, 2::3], qr[:, 2::3], t_from=tf),
            saturated_fraction=res.saturated_fraction,
        ))
    return runs


# ----------------------------------------------------------------------------- impedance
@dataclass(frozen=True, eq=False)
class ImpedanceRun:
    """A point held by :class:`SpatialImpedanceController` while a known force steps on at it.

    Attributes
    ----------
    result : SpatialClosedLoopResult
    force : (3,) [N]
        The applied force (from ``t_load`` on).
    stiffness : (3, 3) [N/m]
        The commanded ``K_c``.
    expected_displacement : (3,) [m]
        ``K_c^-1 f``.
    displacement : (3,) [m]
        Mean point position over the last ``window_s`` of the run minus that before ``t_load``.
    displacement_error : (3,) [m]
        ``displacement - expected_displacement``.
    relative_error : float
        ``|displacement_error| / |expected_displacement|``.
    stiffness_measured : (3,) [N/m]
        ``f_i / displacement_i`` per direction (NaN where ``f_i`` is 0).
    saturated_fraction : float
    """

    result: SpatialClosedLoopResult
    force: np.ndarray
    stiffness: np.ndarray
    expected_displacement: np.ndarray
    displacement: np.ndarray
    displacement_error: np.ndarray
    relative_error: float
    stiffness_measured: np.ndarray
    saturated_fraction: float


def impedance_stiffness(
    plant: SpatialArmParams,
    model: SpatialArmParams,
    q_hold: Any,
    force: Any,
    *,
    point: tuple[int, float] | None = None,
    stiffness: Any = 30.0,
    damping: Any = 1.0,
    nullspace_stiffness: Any = None,
    nullspace_damping: Any = 0.0,
    t_load: float = 1.5,
    duration_s: float = 3.5,
    window_s: float = 0.3,
    T: float = 0.01,
    q_noise_m: float = 0.0,
    qd_noise_m_s: float = 0.0,
    seed: int | None = None,
    command_limits: Any = None,
    precompensate: bool = True,
    filter_pole_s: float | None = None,
) -> ImpedanceRun:
    """Hold the point of configuration ``q_hold``, step a force on it, measure the displacement.

    The target is the model's point at ``q_hold`` and the null-space reference ``q_hold``; the
    plant starts at rest at ``q_hold``.

    Parameters
    ----------
    plant, model
        The simulated arm (truth) and the parameters the controller uses.
    q_hold : (3n,) [m]
        Configuration whose point is the target.
    force : (3,) [N]
        Applied in the base frame at the point from ``t_load`` on.
    point
        ``(segment, s)`` (default the tip).
    stiffness, damping, nullspace_stiffness, nullspace_damping
        As :class:`SpatialImpedanceController`.
    t_load, duration_s, window_s : [s]
        Load time, run length, averaging window at the end of each phase.
    T, q_noise_m, qd_noise_m_s, seed, command_limits, precompensate, filter_pole_s
        As :func:`simulate_spatial_closed_loop` and the controller.

    Returns
    -------
    ImpedanceRun
    """
    from sysid.simulate.spatial import KnownLoad

    nq = plant.n_q
    qh = as_array("q_hold", q_hold, (nq,)).reshape(nq)
    check_finite("q_hold", qh)
    f = as_array("force", force, (3,)).reshape(3)
    check_finite("force", f)
    if not np.any(f != 0):
        raise ParameterError("force: expected a non-zero force (3,) [N]; the displacement is measured against K_c^-1 f")
    if not (window_s > 0 and window_s < t_load < duration_s - window_s):
        raise ParameterError("t_load, duration_s, window_s: need window_s < t_load < duration_s - window_s [s]")
    seg, s = (plant.n_segments - 1, 1.0) if point is None else point
    xd = SpatialPCC(model).point(qh, seg, s)
    ctrl = SpatialImpedanceController(
        model, xd, point=(seg, s), stiffness=stiffness, damping=damping, nullspace_stiffness=nullspace_stiffness,
        nullspace_damping=nullspace_damping, nullspace_reference=qh, T=T, command_limits=command_limits,
        precompensate=precompensate, filter_pole_s=filter_pole_s)
    load = KnownLoad(segment=seg, s=s, t=np.array([t_load]), force=f[None, :])
    res = simulate_spatial_closed_loop(plant, ctrl, duration_s, q0=qh, loads=(load,), q_noise_m=q_noise_m,
                                       qd_noise_m_s=qd_noise_m_s, seed=seed, point_at=(seg, s))
    before = (res.t > t_load - window_s) & (res.t <= t_load)
    after = res.t > res.t[-1] - window_s
    disp = res.point[after].mean(axis=0) - res.point[before].mean(axis=0)
    expected = np.linalg.solve(ctrl.Kc, f)
    err = disp - expected
    with np.errstate(divide="ignore", invalid="ignore"):
        k_meas = np.where(f != 0, f / disp, np.nan)
    return ImpedanceRun(
        result=res, force=f, stiffness=ctrl.Kc, expected_displacement=expected, displacement=disp,
        displacement_error=err, relative_error=float(np.linalg.norm(err) / np.linalg.norm(expected)),
        stiffness_measured=k_meas, saturated_fraction=res.saturated_fraction,
    )

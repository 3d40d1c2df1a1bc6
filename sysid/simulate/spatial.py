"""Simulator of spatial PCC arms (000's ``(dx, dy, dL)``): compiled Rodas4, actuator filters, known loads.

:func:`simulate_spatial` integrates ``B q'' + (C + D) q' + G + K q = A(q, e) + sum J^T f`` of
:class:`sysid.model.spatial.SpatialPCC` with the efforts ``e = gain * x2`` of the double-pole filters
``gain / (gamma s + 1)^2`` driven by zero-order-held commands delayed by each actuator's dead time
(a ``gamma`` of 0 passes the command through), and known point loads (:class:`KnownLoad`: a force at a backbone point, zero-order held
over its own time samples).  The default integrator is the Rosenbrock-W method ROS34PW2 (Rang &
Angermann, 2005) of :mod:`sysid.simulate.spatial_rosw`, on a lean compiled model evaluation and with
a Jacobian kept over many steps (a W-method keeps its order with it); the earlier compiled Rodas4
(Hairer & Wanner, IV.7) of :mod:`sysid.simulate.spatial_kernels` stays selectable
(``method="rodas4"``).  Both are scalar implementations of the model (the tests compare them with
it) and land exactly on every command and load change.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from sysid.checks import as_array
from sysid.errors import DataError, ParameterError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams
from sysid.simulate import spatial_kernels as kern
from sysid.simulate import spatial_rosw as rosw

__all__ = ["DEFAULT_ATOL", "DEFAULT_RTOL", "METHODS", "W_JACOBIAN_EVERY", "KnownLoad",
           "SpatialSimResult", "pack_spatial", "simulate_spatial", "simulate_spatial_batch", "spatial_accelerations"]

_MAX_STEPS = 2_000_000
METHODS = ("ros34pw2", "ros34pw3", "rodas4")
"""Integrators of :func:`simulate_spatial`: two Rosenbrock-W methods and the earlier Rodas4."""
DEFAULT_RTOL, DEFAULT_ATOL = 5e-5, 1e-6
"""Default tolerances [-, m and m/s]: a ``q`` error under 1e-5 m over 10 s (see :func:`simulate_spatial`)."""
W_JACOBIAN_EVERY = 20
_FILTER_RTOL = 1e-7  # the filter states' tolerance relative to the largest command, at most
"""Accepted steps between Jacobians of the W-methods by default."""
_W_CONTROL = np.array([0.9, 5.0, 6.0, 0.0])
# step control of the W-methods: safety factor, largest decrease and increase, no Jacobian on a
# rejection (a rejection is for accuracy; a W-method's order does not depend on the Jacobian)
_TABLEAU = {name: rosw.transformed_tableau(name) for name in rosw.TABLEAUX}
_STATUS = {
    kern.TOO_MANY_STEPS: "too many steps; raise max_steps or loosen rtol",
    kern.STEP_UNDERFLOW: "the step size underflowed (a discontinuity or an unstable arm); check the parameters",
    kern.NOT_FINITE: "the state became non-finite or B(q) lost positive definiteness; check masses and stiffness",
}


@dataclass(frozen=True, eq=False)
class KnownLoad:
    """A known force at a backbone point, zero-order held between its samples.

    Parameters
    ----------
    segment : int
        0-based segment index.
    s : float
        Arc fraction in ``[0, 1]``.
    t : (K,) [s]
        Sample times, strictly increasing; before ``t[0]`` the force is zero.
    force : (K, 3) [N]
        Force in the base frame from each sample on.
    """

    segment: int
    s: float
    t: np.ndarray
    force: np.ndarray

    def __post_init__(self) -> None:
        t = np.atleast_1d(np.asarray(self.t, dtype=np.float64))
        f = as_array("load.force", self.force, (3,), hint="pass (K, 3) forces [N] in the base frame")
        f = np.atleast_2d(f)
        if t.ndim != 1 or f.shape != (t.size, 3) or not np.all(np.isfinite(t)) or not np.all(np.isfinite(f)):
            raise ParameterError(f"load: expected finite t (K,) and force (K, 3), got {t.shape} and {f.shape}")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            raise ParameterError("load.t: sample times must be strictly increasing")
        if not 0.0 <= float(self.s) <= 1.0:
            raise ParameterError(f"load.s: expected an arc fraction in [0, 1], got {self.s!r}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "force", f)
        object.__setattr__(self, "s", float(self.s))


@dataclass(frozen=True, eq=False)
class SpatialSimResult:
    """Sampled outputs of one spatial simulation.

    Attributes
    ----------
    t : (N,) [s]
        Output times.
    u : (N, m) [command unit]
        Commands as issued, zero-order held at ``t`` (before any dead time).
    q, qd : (N, 3n) [m], [m/s]
        ``(dx, dy, dL)`` per segment and their rates.
    effort : (N, m) [Pa, N or N m]
        ``gain * x2`` (tendons clipped at 0).
    filter_state : (N, m, 2) [command unit]
        The double-pole states ``(x1, x2)``.
    params : SpatialArmParams
        The arm simulated.
    stats : Mapping[str, int]
        Accepted ``steps``, ``rejected`` steps, ``rhs_evaluations``, ``jacobian_evaluations``,
        ``lu_decompositions``.
    """

    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    filter_state: np.ndarray
    params: SpatialArmParams
    stats: Mapping[str, int]

    def frames(self) -> np.ndarray:
        """``(N, n + 1, 4, 4)`` base and segment-end frames over time."""
        return SpatialPCC(self.params).frames(self.q)

    def point(self, segment: int, s: float) -> np.ndarray:
        """``(N, 3)`` [m] position of the backbone point ``(segment, s)`` over time."""
        return SpatialPCC(self.params).point(self.q, segment, s)


def pack_spatial(params: SpatialArmParams) -> dict[str, np.ndarray]:
    """The arm as the arrays the compiled kernels read (layout in :mod:`sysid.simulate.spatial_kernels`).

    Returns
    -------
    dict
        ``geo (n, 2)`` = ``(d, L0)``; ``kd (3n, 2)`` = stiffness and damping diagonals; ``glob (4,)`` =
        gravity and the kind (0 constant actuation matrix, 1 tendons); ``pts (P, 2)``, ``wmat (E, P)``,
        ``mu (E,)`` the mass points and elements; ``amat (3n, m)``; ``rho (m, 3)``, ``route (n, m)``
        (tendons); ``act (m, 2)`` = gain, gamma.
    """
    if not isinstance(params, SpatialArmParams):
        raise ParameterError(f"params: expected a SpatialArmParams, got {type(params).__name__}")
    arm = SpatialPCC(params)
    a = params.actuation
    m = a.n_actuators
    n = params.n_segments
    tendon = a.kind == "tendon"
    if tendon:
        ca, sa = np.cos(a.angle_rad), np.sin(a.angle_rad)
        rho = np.stack([np.zeros(m), a.radius_m * ca, a.radius_m * sa], axis=-1)
        route = (np.arange(n)[:, None] <= (np.asarray(a.segment) - 1)[None, :]).astype(np.float64)
        amat = np.zeros((3 * n, m))
    else:
        rho, route = np.zeros((m, 3)), np.zeros((n, m))
        amat = arm.actuation_matrix(np.zeros(3 * n))
    return {
        "geo": np.ascontiguousarray(np.stack([params.chamber_distance, params.lengths], axis=-1)),
        "kd": np.ascontiguousarray(np.stack([params.stiffness_diagonal(), params.damping_diagonal()], axis=-1)),
        "glob": np.concatenate([params.gravity_vector, [1.0 if tendon else 0.0]]),
        "pts": _points(arm),
        "wmat": np.ascontiguousarray(_weights(arm)),
        "mu": arm.mass_elements,
        "amat": np.ascontiguousarray(amat),
        "rho": np.ascontiguousarray(rho),
        "route": np.ascontiguousarray(route),
        "act": np.ascontiguousarray(np.stack([a.gain, a.gamma], axis=-1)),
    }


def _points(arm: SpatialPCC) -> np.ndarray:
    seg, s, _ = arm.mass_points()
    return np.ascontiguousarray(np.stack([seg.astype(np.float64), s], axis=-1))


def _weights(arm: SpatialPCC) -> np.ndarray:
    return arm.mass_points()[2]


_KERNEL_ORDER = ("geo", "kd", "glob", "pts", "wmat", "mu", "amat", "rho", "route")


def spatial_accelerations(params: SpatialArmParams, q: np.ndarray, qd: np.ndarray, effort: np.ndarray,
                          load: tuple[int, float, np.ndarray] | None = None) -> np.ndarray:
    """``q''`` ``(3n,)`` from the compiled kernels (for checks against :class:`SpatialPCC`).

    Parameters
    ----------
    params
        The arm.
    q, qd : (3n,) [m], [m/s]
        State.
    effort : (m,)
        Efforts (tendon tensions are clipped at 0 as in the simulation).
    load : (segment, s, force (3,)), optional
        One point force [N].
    """
    pk = pack_spatial(params)
    nq = 3 * params.n_segments
    q = np.ascontiguousarray(as_array("q", q, (nq,)), dtype=np.float64)
    qd = np.ascontiguousarray(as_array("qd", qd, (nq,)), dtype=np.float64)
    e = np.asarray(as_array("effort", effort, (params.n_actuators,)), dtype=np.float64).copy()
    if pk["glob"][3] != 0.0:
        e = np.maximum(e, 0.0)
    if load is None:
        lpts, fl = np.zeros((0, 2)), np.zeros((0, 3))
    else:
        lpts = np.array([[float(load[0]), float(load[1])]])
        fl = np.asarray(load[2], dtype=np.float64).reshape(1, 3)
    out = np.zeros(nq)
    ok = kern.accelerations(q, qd, e, fl, *(pk[k] for k in _KERNEL_ORDER), lpts, out)
    if not ok:
        raise ParameterError("masses: B(q) is not positive definite; give every segment a positive mass")
    return out


def _schedule(t_u: np.ndarray, u: np.ndarray, dead: np.ndarray, loads: Sequence[KnownLoad], t_end: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Breaks, the held (delayed) command and the held load forces of every interval.

    A break is placed where a command changes (after its actuator's dead time) and where a load
    changes; before ``t_u[0] + dead_time`` an actuator holds ``u[0]``.
    """
    t0 = float(t_u[0])
    parts = [np.array([t0, t_end])]
    for j in range(u.shape[1]):
        k = np.flatnonzero(np.diff(u[:, j]) != 0.0) + 1
        parts.append(t_u[k] + dead[j])
    for ld in loads:
        parts.append(ld.t)
    cand = np.concatenate(parts)
    brk = np.unique(cand[np.isfinite(cand) & (cand >= t0) & (cand <= t_end)])
    starts = brk[:-1]
    ucmd = np.empty((starts.size, u.shape[1]))
    for j in range(u.shape[1]):
        idx = np.searchsorted(t_u + dead[j], starts, side="right") - 1
        ucmd[:, j] = u[np.maximum(idx, 0), j]
    fl = np.zeros((starts.size, max(len(loads), 1), 3))
    for k, ld in enumerate(loads):
        j = np.searchsorted(ld.t, starts, side="right") - 1
        fl[:, k, :] = np.where((j >= 0)[:, None], ld.force[np.maximum(j, 0)], 0.0)
    return np.ascontiguousarray(brk), np.ascontiguousarray(ucmd), fl


def _filter_outputs(brk: np.ndarray, ucmd: np.ndarray, x0: np.ndarray, gamma: np.ndarray, tout: np.ndarray
                    ) -> np.ndarray:
    """Double-pole filter states ``(N, m, 2)`` at ``tout`` in closed form, from ``x0 (m, 2)`` at ``brk[0]``.

    Over an interval with held input ``u`` and ``tau = (t - t_b) / gamma``: ``x1 = u + a e^-tau``,
    ``x2 = u + (b + a tau) e^-tau`` with ``a = x1(t_b) - u``, ``b = x2(t_b) - u``; a pass-through
    actuator holds ``x1 = x2 = u``.  The integrator carries the same states to its tolerance; the
    outputs (and so the efforts) take the exact ones, which no interpolation between steps limits.
    """
    m = x0.shape[0]
    out = np.empty((tout.size, m, 2))
    live = gamma > kern.GAMMA_ZERO
    g = np.where(live, gamma, 1.0)
    x1, x2 = x0[:, 0].copy(), x0[:, 1].copy()
    n_br = brk.size - 1
    idx = np.clip(np.searchsorted(brk, tout, side="right") - 1, 0, n_br - 1)
    bounds = np.searchsorted(idx, np.arange(n_br + 1))
    for b in range(n_br):
        ub = ucmd[b]
        x1 = np.where(live, x1, ub)
        x2 = np.where(live, x2, ub)
        a, c = x1 - ub, x2 - ub
        lo, hi = bounds[b], bounds[b + 1]
        if hi > lo:
            tau = np.where(live, (tout[lo:hi, None] - brk[b]) / g, 0.0)
            e = np.exp(-tau)
            out[lo:hi, :, 0] = ub + a * e
            out[lo:hi, :, 1] = ub + (c + a * tau) * e
        tau_end = np.where(live, (brk[b + 1] - brk[b]) / g, 0.0)
        e = np.exp(-tau_end)
        x1, x2 = ub + a * e, ub + (c + a * tau_end) * e
    return out


def simulate_spatial(
    params: SpatialArmParams,
    t_u: Any,
    u: Any,
    t_end: float | None = None,
    *,
    output_rate_hz: float = 100.0,
    t_out: Any = None,
    q0: Any = None,
    qd0: Any = None,
    loads: Sequence[KnownLoad] = (),
    filter0: Any = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    max_steps: int = _MAX_STEPS,
    method: str = "ros34pw2",
    jacobian: str = "local",
    jacobian_every: int | None = None,
) -> SpatialSimResult:
    """Simulate a spatial arm from rest (or ``q0, qd0``) under held commands and known loads.

    Parameters
    ----------
    params
        The arm; every mass must be > 0.
    t_u : (N_u,) [s]
        Command sample times, strictly increasing; the simulation starts at ``t_u[0]``.
    u : (N_u, m) [command unit]
        Commands, zero-order held.
    t_end : [s]
        End time; default ``t_u[-1]``.
    output_rate_hz : [Hz]
        Output rate from ``t_u[0]`` (ignored when ``t_out`` is given).
    t_out : (N,) [s]
        Explicit output times inside ``[t_u[0], t_end]``.
    q0, qd0 : (3n,) [m], [m/s]
        Initial state; default zeros (straight, at rest).
    loads
        :class:`KnownLoad` point forces.
    filter0 : (m, 2) [command unit]
        Initial filter states; default at rest at ``u[0]``.
    rtol, atol
        Step-size control: relative, and absolute on ``q`` [m] and ``q'`` [m/s]; the filter states
        use ``min(rtol, 1e-7)`` times the largest command as their absolute tolerance (the linear
        filters cost no extra steps at that tolerance, and the efforts are outputs).  The defaults keep the
        ``q`` error of 10 s of a SoPrA-like 3-segment arm under random pressure steps below 1e-5 m
        (a tenth of mocap noise; ``benchmarks/simulate_spatial.py`` prints it against a tight run).
    max_steps
        Limit of attempted steps.
    method
        ``"ros34pw2"`` (default: Rosenbrock-W of order 3, L-stable, on the lean model evaluation of
        :mod:`sysid.simulate.spatial_rosw`), ``"ros34pw3"`` (Rosenbrock-W, order 4 with a fresh
        Jacobian, 3 with a kept one) or ``"rodas4"`` (the earlier compiled Rodas4 of
        :mod:`sysid.simulate.spatial_kernels`, kept as the baseline).  A W-method keeps its order
        with a kept Jacobian.
    jacobian
        ``"rodas4"`` only: how ``dq''/dq`` is differenced: ``"local"`` recomputes only the perturbed
        segment's local terms in each column; ``"fd"`` evaluates the whole model per column (the
        original path).  Both give the same Jacobian up to round-off.  The W-methods difference the
        lean model, one full evaluation per column.
    jacobian_every
        Accepted steps between Jacobian refreshes (>= 1).  Default 1 for ``"rodas4"`` (exact
        Rodas4; more makes it, not a W-method, lose order), which also refreshes it at every
        command or load change and before a rejected step is retried with an older one; default
        ``W_JACOBIAN_EVERY`` for the W-methods, which keep their order with any Jacobian and keep
        it across breaks and rejections.

    Returns
    -------
    SpatialSimResult
    """
    if not isinstance(params, SpatialArmParams):
        raise ParameterError(f"params: expected a SpatialArmParams, got {type(params).__name__}")
    m = params.n_actuators
    nq = params.n_q
    tu = np.atleast_1d(np.asarray(t_u, dtype=np.float64))
    ua = np.asarray(u, dtype=np.float64)
    if ua.ndim == 1 and m == 1:
        ua = ua[:, None]
    if tu.ndim != 1 or tu.size == 0 or ua.shape != (tu.size, m):
        raise DataError(f"u: expected shape ({tu.size}, {m}) matching t_u ({tu.size},), got {ua.shape}")
    if not (np.all(np.isfinite(tu)) and np.all(np.isfinite(ua))):
        raise DataError("t_u, u: commands and their times must be finite")
    if tu.size > 1 and not np.all(np.diff(tu) > 0):
        raise DataError("t_u: command times must be strictly increasing")
    t_stop = float(tu[-1] if t_end is None else t_end)
    if not t_stop > tu[0]:
        raise DataError(f"t_end: expected a time after t_u[0] = {tu[0]}, got {t_stop}")
    if not (math.isfinite(rtol) and 1e-13 <= rtol < 1 and math.isfinite(atol) and atol > 0):
        raise ParameterError(f"rtol, atol: expected 1e-13 <= rtol < 1 and atol > 0, got {rtol!r}, {atol!r}")
    if t_out is None:
        if not (math.isfinite(output_rate_hz) and output_rate_hz > 0):
            raise ParameterError(f"output_rate_hz: expected a rate > 0 [Hz], got {output_rate_hz!r}")
        n_out = int(math.floor((t_stop - tu[0]) * output_rate_hz + 1e-9)) + 1
        tout = tu[0] + np.arange(n_out) / output_rate_hz
    else:
        tout = np.atleast_1d(np.asarray(t_out, dtype=np.float64))
        if tout.ndim != 1 or np.any(np.diff(tout) <= 0) or tout[0] < tu[0] or tout[-1] > t_stop:
            raise DataError(f"t_out: expected increasing times inside [{tu[0]}, {t_stop}] s")
    if method not in METHODS:
        raise ParameterError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if jacobian not in ("local", "fd"):
        raise ParameterError(f"jacobian: expected 'local' or 'fd', got {jacobian!r}")
    if jacobian == "fd" and method != "rodas4":
        raise ParameterError("jacobian: 'fd' selects Rodas4's original differences; pass method='rodas4' with it")
    if jacobian_every is None:
        jacobian_every = 1 if method == "rodas4" else W_JACOBIAN_EVERY
    if isinstance(jacobian_every, bool) or not isinstance(jacobian_every, (int, np.integer)) or jacobian_every < 1:
        raise ParameterError(f"jacobian_every: expected an integer >= 1 (accepted steps), got {jacobian_every!r}")
    for ld in loads:
        if not isinstance(ld, KnownLoad):
            raise ParameterError(f"loads: expected KnownLoad objects, got {type(ld).__name__}")
        if not 0 <= ld.segment < params.n_segments:
            raise ParameterError(f"load.segment: expected 0..{params.n_segments - 1}, got {ld.segment}")
    y0 = np.zeros(2 * nq + 2 * m)
    if q0 is not None:
        y0[:nq] = as_array("q0", q0, (nq,))
    if qd0 is not None:
        y0[nq:2 * nq] = as_array("qd0", qd0, (nq,))
    if filter0 is None:
        y0[2 * nq:2 * nq + m] = ua[0]
        y0[2 * nq + m:] = ua[0]
    else:
        f0 = as_array("filter0", filter0, (m, 2))
        y0[2 * nq:2 * nq + m] = f0[:, 0]
        y0[2 * nq + m:] = f0[:, 1]
    brk, ucmd, fl = _schedule(tu, ua, params.actuation.dead_time, list(loads), t_stop)
    lpts = np.array([[float(ld.segment), ld.s] for ld in loads]) if loads else np.zeros((1, 2))
    pk = pack_spatial(params)
    at = np.concatenate([np.full(2 * nq, float(atol)),
                         np.full(2 * m, max(min(float(rtol), _FILTER_RTOL) * float(np.abs(ua).max(initial=0.0)),
                                             1e-300))])
    y_out = np.zeros((tout.size, y0.size))
    stats = np.zeros(5, dtype=np.int64)
    h0 = min(0.01, 0.1 * (t_stop - tu[0]))
    if method == "rodas4":
        status = kern.solve(*(pk[k] for k in _KERNEL_ORDER), lpts, pk["act"], brk, ucmd, fl, y0, tout,
                            float(rtol), at, h0, int(max_steps), int(jacobian_every), jacobian == "local", y_out,
                            stats)
    else:
        status = rosw.solve_w(*(pk[k] for k in _KERNEL_ORDER), lpts, pk["act"], brk, ucmd, fl, y0, tout,
                              float(rtol), at, h0, int(max_steps), int(jacobian_every), _TABLEAU[method],
                              _W_CONTROL, y_out, stats)
    if status != kern.OK:
        raise DataError(f"simulate_spatial: {_STATUS[status]}")
    idx = np.searchsorted(tu, tout, side="right") - 1
    u_out = ua[np.maximum(idx, 0)]
    dead = params.actuation.dead_time
    u_held = np.stack([ua[np.maximum(np.searchsorted(tu + dead[j], tout, side="right") - 1, 0), j]
                       for j in range(m)], axis=-1)
    filt = _filter_outputs(brk, ucmd, y0[2 * nq:].reshape(2, m).T, params.actuation.gamma, tout)
    passthrough = params.actuation.gamma <= kern.GAMMA_ZERO
    effort = params.actuation.gain * np.where(passthrough, u_held, filt[:, :, 1])
    if params.actuation.kind == "tendon":
        effort = np.maximum(effort, 0.0)
    names = ("steps", "rejected", "rhs_evaluations", "jacobian_evaluations", "lu_decompositions")
    return SpatialSimResult(
        t=tout, u=u_out, q=np.ascontiguousarray(y_out[:, :nq]), qd=np.ascontiguousarray(y_out[:, nq:2 * nq]),
        effort=effort, filter_state=filt, params=params,
        stats=MappingProxyType({k: int(v) for k, v in zip(names, stats)}),
    )


def simulate_spatial_batch(
    params: SpatialArmParams | Sequence[SpatialArmParams],
    t_u: Any,
    u: Any,
    t_end: float | None = None,
    *,
    workers: int | None = None,
    **options: Any,
) -> list[SpatialSimResult]:
    """Several spatial simulations at once, on threads (the compiled integrator releases the GIL).

    Parameters
    ----------
    params
        One arm for every run, or one per run.
    t_u : (N_u,) [s]
        Command times shared by every run.
    u : (B, N_u, m) or sequence of (N_u, m) [command unit]
        One command sequence per run (a single ``(N_u, m)`` array with a sequence of ``params``
        is shared by every run).
    t_end : [s]
        End time of every run; default ``t_u[-1]``.
    workers
        Threads; default the CPU count, at most the number of runs.
    **options
        Passed on to :func:`simulate_spatial` (``t_out``, ``loads``, ``rtol``, ``jacobian``, ...).

    Returns
    -------
    list of SpatialSimResult
        In the order of the runs.
    """
    arms = [params] if isinstance(params, SpatialArmParams) else list(params)
    ua = np.asarray(u, dtype=np.float64)
    if ua.ndim == 3:
        cmds = list(ua)
    elif ua.ndim == 2 and len(arms) > 1:
        cmds = [ua] * len(arms)
    else:
        raise DataError(f"u: expected (B, N_u, m) commands, one sequence per run, got shape {ua.shape}")
    if len(arms) == 1:
        arms = arms * len(cmds)
    if len(arms) != len(cmds) or not arms:
        raise DataError(f"params, u: expected as many arms as command sequences, got {len(arms)} and {len(cmds)}")
    n_work = min(len(arms), workers if workers is not None else (os.cpu_count() or 1))
    if n_work < 1:
        raise ParameterError(f"workers: expected an integer >= 1, got {workers!r}")

    def one(k: int) -> SpatialSimResult:
        return simulate_spatial(arms[k], t_u, cmds[k], t_end, **options)

    if n_work == 1:
        return [one(k) for k in range(len(arms))]
    with ThreadPoolExecutor(max_workers=n_work) as pool:
        return list(pool.map(one, range(len(arms))))

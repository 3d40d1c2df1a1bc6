"""Simulate a planar PCC arm driven by held actuator commands, with optional contact.

The arm follows 001 eq. (11), ``B q'' + (C + D) q' + G + K q = tau_act(q, e) + sum J^T f_ext``, and
every actuator ``j`` turns its command ``u_j`` (native unit, zero-order held from each sample to
the next, at its own rate) into an effort ``e_j = gain_j x2_j`` through a dead time and the double
pole ``1/(gamma_j s + 1)^2`` (states ``x1' = (u - x1)/gamma``, ``x2' = (x1 - x2)/gamma``; a zero
``gamma`` passes the command straight through).  Before its first sample a command is held at
``u[0]`` and the filter starts at rest there, as in :mod:`sysid.identify.actuator`.

Numerics: the arm of 001 is very stiff (linearised eigenvalues from about -5 to about -1e7 1/s),
so the default integrator is Rodas4, an L-stable adaptive Rosenbrock method compiled with numba
(:mod:`sysid.simulate.kernels`).  It lands exactly on every break (command changes after their dead
time, force-pulse edges), restarts its step size there, and fills the output times from its
continuous extension.  ``method="radau"`` integrates the same compiled right-hand side with
:func:`scipy.integrate.solve_ivp` (Radau IIA) instead; a Python callable among the external force
models needs it (it is chosen automatically).

Examples
--------
>>> from sysid.model.params import arm_001
>>> t_u, u = step_commands(600.0, t_step=0.5, duration=4.0)
>>> res = simulate(arm_001(), t_u, u)
>>> res.q.shape
(4001, 5)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from sysid.checks import as_array, check_finite
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.model import kinematics
from sysid.model.params import ArmParams
from sysid.simulate import kernels as kern
from sysid.simulate.contact import PackedExternal, pack_external

__all__ = [
    "SimResult",
    "pack_model",
    "random_steps",
    "simulate",
    "simulate_batch",
    "step_commands",
]

Method = Literal["auto", "rodas4", "radau"]

_H_RESTART = 1e-3  # [s] largest first step after every break (the error control grows it from there)
_MAX_STEPS = 2_000_000
_MAX_RECORDED = 200_000  # most step end times a recording run keeps (1.6 MB)


# ----------------------------------------------------------------------------- result
def _frozen(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only; only for arrays created for the result (nothing else holds them)."""
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SimResult:
    """Sampled outputs of one simulation.

    Attributes
    ----------
    t : (N,) [s]
        Output times.
    u : (N, m) [command unit]
        Commands as issued and zero-order held at ``t`` (before any dead time).
    q, qd, qdd : (N, n) [rad], [rad/s], [rad/s^2]
        Curvatures and their derivatives.
    effort : (N, m) [N m] or [N]
        Actuator efforts ``e = gain * x2`` (torques, or tendon forces).
    tau_act : (N, n) [N m]
        Generalised actuation ``tau_act(q, e)``.
    tau_ext : (N, n) [N m]
        Generalised external torque ``sum J^T f`` of all external models.
    contact_force : (N, n_contacts, 2) [N]
        Force of every pulse and wall contact point, base frame, in the order the models were given
        (see ``contact_labels``); ``(N, 0, 2)`` without any.  Callable models count only in
        ``tau_ext``.
    filter_state : (N, m, 2) [command unit]
        The double-pole states ``(x1, x2)``.
    params : ArmParams
        The arm simulated.
    stats : Mapping[str, Any]
        ``method``, accepted ``steps``, ``rejected`` steps (-1 where the method does not report
        them), ``rhs_evaluations`` (accelerations, those of the difference Jacobians included),
        ``jacobian_evaluations``, ``lu_decompositions``; ``step_times`` ``(S,)`` [s] (the end of
        every accepted step) where :func:`simulate_batch` was asked to record them, ``replayed``
        where it replayed given ones.
    contact_labels : tuple[str, ...]
        What each ``contact_force`` column is.
    """

    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    effort: np.ndarray
    tau_act: np.ndarray
    tau_ext: np.ndarray
    contact_force: np.ndarray
    filter_state: np.ndarray
    params: ArmParams
    stats: Mapping[str, Any]
    contact_labels: tuple[str, ...] = ()

    def frames(self) -> np.ndarray:
        """Homogeneous transforms of the frames ``S_0 .. S_n`` (base, then every segment's end).

        Returns
        -------
        (N, n+1, 3, 3)
            ``T[k, i]`` maps frame ``S_i`` to the base frame at ``t[k]`` (001 eq. 1 chained); see
            :func:`sysid.model.kinematics.frames`.
        """
        return kinematics.frames(self.q, self.params.lengths)

    def point(self, segment: int, s: float) -> np.ndarray:
        """Position of the backbone point ``(segment, s)`` over time.

        Parameters
        ----------
        segment
            0-based segment index.
        s
            Arc length from the segment's start [m].

        Returns
        -------
        (N, 2) [m]
            Base-frame position; see :func:`sysid.model.kinematics.backbone_point`.
        """
        return kinematics.backbone_point(self.q, self.params.lengths, segment, s)

    def to_experiment(self, name: str = "") -> Experiment:
        """The sampled ``t, u, q, qd, qdd`` as an :class:`~sysid.identify.experiment.Experiment`."""
        return Experiment(
            t=self.t, u=self.u, q=self.q, qd=self.qd, qdd=self.qdd,
            command_unit=self.params.actuation.command_unit,
            source={"simulated": True, "params": self.params.name, **{k: v for k, v in self.stats.items()}},
            name=name,
        )


# ----------------------------------------------------------------------------- packing
def pack_model(params: ArmParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arm as the arrays the compiled kernels read.

    Returns
    -------
    seg : (n, 4)
        Per segment ``(length [m], mass [kg], stiffness [N m/rad], damping [N m s/rad])``.
    act : (m, 4)
        Per actuator ``(gain, gamma [s], tendon offset [m], number of segments the tendon spans)``.
    glob : (3,)
        ``(g_x, g_y [m/s^2], kind)``, kind 0 for segment torques and 1 for tendons.
    """
    act = params.actuation
    m = act.n_actuators
    seg = np.stack([params.lengths, params.masses, params.stiffness, params.damping], axis=1)
    actp = np.zeros((m, 4))
    actp[:, 0] = act.gain
    actp[:, 1] = act.gamma
    if act.kind == "tendon":
        actp[:, 2] = act.tendon_offset
        actp[:, 3] = act.tendon_end_segment
    g = params.gravity_vector
    glob = np.array([g[0], g[1], 1.0 if act.kind == "tendon" else 0.0])
    return np.ascontiguousarray(seg, dtype=np.float64), actp, glob


@dataclass(frozen=True)
class _Problem:
    """Everything one run needs, validated and packed."""

    params: ArmParams
    model: tuple[np.ndarray, np.ndarray, np.ndarray]
    packed: PackedExternal
    t_u: np.ndarray
    u: np.ndarray
    brk: np.ndarray
    ucmd: np.ndarray
    pon: np.ndarray
    y0: np.ndarray
    t_out: np.ndarray
    rtol: float
    atol: np.ndarray
    method: str
    max_steps: int


def _check_params(params: Any) -> ArmParams:
    if not isinstance(params, ArmParams):
        raise ParameterError(f"params: expected an ArmParams, got {type(params).__name__}")
    if np.any(params.masses <= 0):
        i = int(np.flatnonzero(params.masses <= 0)[0])
        raise ParameterError(
            f"masses: segment {i} has mass {params.masses[i]} kg; simulation needs every mass > 0 "
            "(the inertia matrix must be invertible)"
        )
    return params


def _commands(t_u: Any, u: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    t_arr = np.ravel(as_array("t_u", t_u))
    if t_arr.size < 1:
        raise ShapeError("t_u: needs at least one command sample time [s]")
    if not np.all(np.isfinite(t_arr)) or np.any(np.diff(t_arr) <= 0):
        raise DataError("t_u: command times must be finite and strictly increasing [s]; sort and de-duplicate them")
    u_arr = as_array("u", u)
    if u_arr.ndim == 1 and m == 1:
        u_arr = u_arr[:, None]
    if u_arr.shape != (t_arr.size, m):
        raise ShapeError(
            f"u: expected (N_u={t_arr.size}, m={m}) commands, one column per actuator, got {u_arr.shape}"
        )
    if not np.all(np.isfinite(u_arr)):
        raise DataError("u: commands hold NaN/inf; fill or cut them before simulating")
    return t_arr, np.ascontiguousarray(u_arr)


def _schedule(params: ArmParams, t_u: np.ndarray, u: np.ndarray, t0: float, t_end: float,
              packed: PackedExternal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Break times, the held (delayed) command and the active pulses of every interval."""
    m = u.shape[1]
    dead = params.actuation.dead_time
    parts = [np.array([t0, t_end])]
    for j in range(m):
        k = np.flatnonzero(np.diff(u[:, j]) != 0.0) + 1
        parts.append(t_u[k] + dead[j])
    for p in packed.pulses:
        parts.append(np.array([p.t_start, p.t_end]))
    cand = np.concatenate(parts)
    cand = cand[np.isfinite(cand) & (cand >= t0) & (cand <= t_end)]
    brk = np.unique(cand)
    starts = brk[:-1]
    ucmd = np.empty((starts.size, m))
    for j in range(m):
        idx = np.searchsorted(t_u + dead[j], starts, side="right") - 1
        ucmd[:, j] = u[np.maximum(idx, 0), j]
    pon = np.zeros((starts.size, len(packed.pulses)))
    for k, p in enumerate(packed.pulses):
        pon[:, k] = (starts >= p.t_start) & (starts < p.t_end)
    return np.ascontiguousarray(brk), ucmd, pon


def _output_times(t0: float, t_stop: float, output_rate_hz: float, t_out: Any) -> np.ndarray:
    if t_out is None:
        rate = float(output_rate_hz)
        if not math.isfinite(rate) or rate <= 0:
            raise ParameterError(f"output_rate_hz: expected > 0 Hz, got {output_rate_hz!r}")
        n_out = int(math.floor((t_stop - t0) * rate + 1e-9)) + 1
        return np.minimum(t0 + np.arange(n_out) / rate, t_stop)
    times = np.ravel(as_array("t_out", t_out)).copy()
    if times.size < 1:
        raise ShapeError("t_out: needs at least one output time [s]")
    check_finite("t_out", times)
    if np.any(np.diff(times) <= 0):
        raise DataError("t_out: output times must be strictly increasing [s]")
    if times[0] < t0 or times[-1] > t_stop:
        raise DataError(
            f"t_out: output times must lie in [{t0}, {t_stop}] s (first command .. t_end), "
            f"got {times[0]} .. {times[-1]}"
        )
    return times


def _tolerances(params: ArmParams, rtol: float, atol: float) -> tuple[float, np.ndarray]:
    rt = float(rtol)
    at = float(atol)
    if not (math.isfinite(rt) and rt > 0 and math.isfinite(at) and at > 0):
        raise ParameterError(f"rtol, atol: expected finite values > 0, got rtol={rtol!r}, atol={atol!r}")
    if rt < 1e-13:
        raise ParameterError(f"rtol: {rt} is below what double precision can deliver; use rtol >= 1e-13")
    n = params.n_segments
    gain = np.abs(params.actuation.gain)
    # the filter states are in command units: their absolute tolerance is atol in effort units
    at_filter = at / np.where(gain > 0, gain, 1.0)
    return rt, np.concatenate([np.full(2 * n, at), at_filter, at_filter])


def _prepare(params: Any, t_u: Any, u: Any, t_end: float | None, output_rate_hz: float,
             t_out: Any, q0: Any, qd0: Any, external: Sequence[Any], rtol: float, atol: float,
             method: str, max_steps: int, filter0: Any = None, memo: dict[Any, Any] | None = None) -> _Problem:
    """Validate and pack one run; ``memo`` (a dict shared by the runs of one batch) keeps what
    depends only on the shared inputs, the dead times and the geometry (commands, output times,
    external models, break schedule) so that it is built once."""
    params = _check_params(params)
    n, m = params.n_segments, params.n_actuators
    memo = {} if memo is None else memo
    key_u = ("commands", id(u))
    if key_u not in memo:
        memo[key_u] = (_commands(t_u, u, m), u)  # u kept: its id stays unique while memo lives
    t_arr, u_arr = memo[key_u][0]
    t0 = float(t_arr[0])
    if t_end is None and t_arr.size < 2:
        raise ParameterError("t_end: give the end time [s]; one command sample does not define a duration")
    t_stop = float(t_arr[-1]) if t_end is None else float(t_end)
    if not math.isfinite(t_stop) or t_stop <= t0:
        raise ParameterError(f"t_end: must be a finite time after the first command ({t0} s), got {t_end!r}")
    key_t = ("times", id(u), t_stop)
    if key_t not in memo:
        memo[key_t] = _output_times(t0, t_stop, output_rate_hz, t_out)
    times = memo[key_t]
    key_p = ("external", params.lengths.tobytes(), params.n_segments)
    if key_p not in memo:
        memo[key_p] = pack_external(external, params)
    packed = memo[key_p]
    key_s = ("schedule", id(u), t_stop, key_p, np.asarray(params.actuation.dead_time, dtype=np.float64).tobytes())
    if key_s not in memo:
        memo[key_s] = _schedule(params, t_arr, u_arr, t0, t_stop, packed)
    brk, ucmd, pon = memo[key_s]
    init = []
    for name, value in (("q0", q0), ("qd0", qd0)):
        v = np.zeros(n) if value is None else as_array(name, value, (n,))
        if v.ndim != 1:
            raise ShapeError(f"{name}: expected a ({n},) vector, got shape {v.shape}")
        check_finite(name, v)
        init.append(v)
    if filter0 is None:
        x0 = np.stack([u_arr[0], u_arr[0]], axis=1)  # the filters at rest at the first command
    else:
        x0 = as_array("filter0", filter0, (m, 2), hint="pass (x1, x2) per actuator, e.g. a SimResult's filter_state[-1]")
        if x0.shape != (m, 2):
            raise ShapeError(f"filter0: expected ({m}, 2) filter states [command unit], got shape {x0.shape}")
        check_finite("filter0", x0)
    y0 = np.concatenate([init[0], init[1], x0[:, 0], x0[:, 1]])
    rt, atol_vec = _tolerances(params, rtol, atol)
    if method not in ("auto", "rodas4", "radau"):
        raise ParameterError(f"method: expected 'auto', 'rodas4' or 'radau', got {method!r}")
    if method == "auto":
        method = "radau" if packed.callables else "rodas4"
    if method == "rodas4" and packed.callables:
        raise ParameterError(
            "method: a Python callable in `external` cannot run in the compiled Rodas4 path; "
            "use method='radau' or 'auto'"
        )
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ParameterError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
    return _Problem(params, pack_model(params), packed, t_arr, u_arr, brk, ucmd, pon, y0,
                    np.ascontiguousarray(times), rt, atol_vec, method, int(max_steps))


# ----------------------------------------------------------------------------- running
_STATUS = {
    kern.TOO_MANY_STEPS: "more than max_steps steps were needed",
    kern.STEP_UNDERFLOW: "the step size fell below round-off",
    kern.NOT_FINITE: "the state became NaN/inf",
}


def _callable_forces(pr: _Problem, t: float, y: np.ndarray) -> np.ndarray:
    """Generalised force of the Python callables at one state."""
    n = pr.params.n_segments
    q = y[:n].copy()
    qd = y[n:2 * n].copy()
    tau = np.zeros(n)
    pos = np.empty(2)
    vel = np.empty(2)
    jac = np.empty((2, n))
    for fn in pr.packed.callables:
        for item in fn(float(t), q.copy(), qd.copy()):
            try:
                seg, s, f = item
            except (TypeError, ValueError) as err:
                raise ShapeError(
                    f"external callable: expected (segment, s, force) triples, got {item!r}"
                ) from err
            force = np.asarray(f, dtype=np.float64)
            if force.shape != (2,) or not np.all(np.isfinite(force)):
                raise ShapeError(f"external callable: force must be 2 finite numbers [N], got {f!r}")
            seg = int(seg)
            if not 0 <= seg < n or not 0 <= float(s) <= pr.params.lengths[seg] * (1 + 1e-12):
                raise ParameterError(
                    f"external callable: point (segment {seg}, s={s}) is not on the arm (segments 0..{n - 1})"
                )
            kern.point_state(q, qd, pr.model[0], seg, float(s), pos, vel, jac)
            tau += jac.T @ force
    return tau


def _run_rodas(pr: _Problem, record: bool = False, replay: np.ndarray | None = None
               ) -> tuple[np.ndarray, dict[str, Any]]:
    ny = pr.y0.size
    y_out = np.zeros((pr.t_out.size, ny))
    stats = np.zeros(kern.N_STATS, dtype=np.int64)
    if replay is not None:
        mode, tsteps = kern.STEP_REPLAY, np.array(replay, dtype=np.float64)  # writable: one compiled signature
        nsteps = np.array([tsteps.size], dtype=np.int64)
    else:
        mode = kern.STEP_RECORD if record else kern.STEP_ADAPTIVE
        tsteps = np.empty(min(pr.max_steps, _MAX_RECORDED) if record else 0)
        nsteps = np.zeros(1, dtype=np.int64)
    status = kern.solve(*pr.model, *pr.packed.arrays, pr.brk, pr.ucmd, pr.pon, pr.y0, pr.t_out, pr.rtol,
                        pr.atol, _H_RESTART, pr.max_steps, y_out, stats, mode, tsteps, nsteps)
    if record and nsteps[0] > tsteps.size:
        raise ParameterError(f"simulate: more than {tsteps.size} steps to record; lower max_steps or do not record")
    if status != kern.OK:
        raise ParameterError(
            f"simulate: integration failed ({_STATUS.get(status, status)}); check the parameters "
            "(stiffness, damping, gains, wall stiffness), loosen rtol/atol or raise max_steps"
        )
    return y_out, {
        "method": "rodas4",
        "steps": int(stats[kern.ST_STEPS]),
        "rejected": int(stats[kern.ST_REJECTED]),
        "rhs_evaluations": int(stats[kern.ST_RHS]),
        "jacobian_evaluations": int(stats[kern.ST_JAC]),
        "lu_decompositions": int(stats[kern.ST_LU]),
        **({"step_times": _frozen(tsteps[:int(nsteps[0])].copy())} if record else {}),
        **({"replayed": True} if replay is not None else {}),
    }


def _run_radau(pr: _Problem) -> tuple[np.ndarray, dict[str, Any]]:
    from scipy.integrate import solve_ivp

    ny = pr.y0.size
    n, m = pr.params.n_segments, pr.params.n_actuators
    gamma = pr.params.actuation.gamma
    y = pr.y0.copy()
    y_out = np.zeros((pr.t_out.size, ny))
    counts = {"steps": 0, "rhs_evaluations": 0, "jacobian_evaluations": 0, "lu_decompositions": 0}
    has_cb = bool(pr.packed.callables)
    n_br = pr.brk.size - 1
    io = 0
    for b in range(n_br):
        ta, tb = float(pr.brk[b]), float(pr.brk[b + 1])
        ucur = np.ascontiguousarray(pr.ucmd[b])
        pon = np.ascontiguousarray(pr.pon[b])
        through = gamma <= kern.GAMMA_ZERO
        y[2 * n:2 * n + m][through] = ucur[through]
        y[2 * n + m:][through] = ucur[through]
        last = b == n_br - 1
        sel_end = np.searchsorted(pr.t_out, tb, side="right" if last else "left")
        idx = np.arange(io, sel_end)
        zeros = np.zeros(n)

        def fun(t: float, yy: np.ndarray, ucur: np.ndarray = ucur, pon: np.ndarray = pon,
                zeros: np.ndarray = zeros) -> np.ndarray:
            dy = np.empty(ny)
            extra = _callable_forces(pr, t, yy) if has_cb else zeros
            kern.rhs_eval(np.ascontiguousarray(yy), *pr.model, *pr.packed.arrays, pon, ucur, extra, dy)
            return dy

        def jac(t: float, yy: np.ndarray, ucur: np.ndarray = ucur, pon: np.ndarray = pon,
                zeros: np.ndarray = zeros) -> np.ndarray:
            out = np.empty((ny, ny))
            kern.full_jacobian(np.ascontiguousarray(yy), *pr.model, *pr.packed.arrays, pon, ucur, zeros, out)
            return out

        sol = solve_ivp(fun, (ta, tb), y, method="Radau", rtol=pr.rtol, atol=pr.atol, dense_output=True,
                        jac=None if has_cb else jac)
        if sol.status != 0:
            raise ParameterError(
                f"simulate: Radau integration failed at t={ta} s ({sol.message}); check the parameters "
                "or loosen rtol/atol"
            )
        if idx.size:
            y_out[idx] = sol.sol(pr.t_out[idx]).T
            y_out[idx[pr.t_out[idx] == ta]] = y  # exact state at the break
        io = sel_end
        y = sol.y[:, -1].copy()
        counts["steps"] += sol.t.size - 1
        counts["rhs_evaluations"] += sol.nfev
        counts["jacobian_evaluations"] += sol.njev
        counts["lu_decompositions"] += sol.nlu
    if io < pr.t_out.size:
        y_out[io:] = y
    return y_out, {"method": "radau", "rejected": -1, **counts}


def _finish(pr: _Problem, y_out: np.ndarray, stats: dict[str, Any], derived: bool = True) -> SimResult:
    n, m = pr.params.n_segments, pr.params.n_actuators
    n_t = pr.t_out.size
    n_cf = pr.packed.order.size
    extra = np.zeros((n_t, n))
    if pr.packed.callables and derived:
        for k in range(n_t):
            extra[k] = _callable_forces(pr, float(pr.t_out[k]), y_out[k])
    qdd = np.empty((n_t, n))
    effort = np.empty((n_t, m))
    tau_act = np.empty((n_t, n))
    tau_ext = np.empty((n_t, n))
    cf = np.zeros((n_t, pr.packed.arrays[0].shape[0] + pr.packed.arrays[2].shape[0], 2))
    if derived:
        kern.outputs(*pr.model, *pr.packed.arrays, pr.brk, pr.pon, pr.t_out, y_out, extra,
                     qdd, effort, tau_act, tau_ext, cf)
    else:  # states only: the model is not evaluated at the output times
        for a in (qdd, effort, tau_act, tau_ext, cf):
            a.fill(np.nan)
    idx = np.searchsorted(pr.t_u, pr.t_out, side="right") - 1
    u_out = pr.u[np.maximum(idx, 0)]
    filt = np.empty((n_t, m, 2))
    filt[:, :, 0] = y_out[:, 2 * n:2 * n + m]
    filt[:, :, 1] = y_out[:, 2 * n + m:]
    return SimResult(
        t=_frozen(pr.t_out.copy()),
        u=_frozen(u_out),
        q=_frozen(np.ascontiguousarray(y_out[:, :n])),
        qd=_frozen(np.ascontiguousarray(y_out[:, n:2 * n])),
        qdd=_frozen(qdd),
        effort=_frozen(effort),
        tau_act=_frozen(tau_act),
        tau_ext=_frozen(tau_ext),
        contact_force=_frozen(np.ascontiguousarray(cf[:, pr.packed.order]) if n_cf else cf),
        filter_state=_frozen(filt),
        params=pr.params,
        stats=MappingProxyType(stats),
        contact_labels=pr.packed.labels,
    )


def _run(pr: _Problem, derived: bool = True, record: bool = False, replay: np.ndarray | None = None) -> SimResult:
    if (record or replay is not None) and pr.method != "rodas4":
        raise ParameterError("record_steps/replay_steps: only the compiled Rodas4 path records or replays steps; "
                             "use method='rodas4' (no Python callables among the external models)")
    y_out, stats = _run_rodas(pr, record, replay) if pr.method == "rodas4" else _run_radau(pr)
    return _finish(pr, y_out, stats, derived)


# ----------------------------------------------------------------------------- public API
def simulate(
    params: ArmParams,
    t_u: Any,
    u: Any,
    t_end: float | None = None,
    *,
    output_rate_hz: float = 1000.0,
    t_out: Any = None,
    q0: Any = None,
    qd0: Any = None,
    external: Sequence[Any] = (),
    rtol: float = 1e-6,
    atol: float = 1e-8,
    method: Method = "auto",
    max_steps: int = _MAX_STEPS,
    filter0: Any = None,
    derived: bool = True,
) -> SimResult:
    """Simulate the arm from rest (or ``q0, qd0``) under held commands.

    Parameters
    ----------
    params
        The arm; every mass must be > 0.
    t_u : (N_u,) [s]
        Command sample times, strictly increasing; the simulation starts at ``t_u[0]``.
    u : (N_u, m) [command unit]
        Commands, zero-order held from each sample to the next (``(N_u,)`` for one actuator).
    t_end : [s]
        End time; default ``t_u[-1]``.
    output_rate_hz : [Hz]
        Output sampling rate from ``t_u[0]`` (ignored when ``t_out`` is given).
    t_out : (N,) [s]
        Explicit output times inside ``[t_u[0], t_end]``, strictly increasing.
    q0, qd0 : (n,) [rad], [rad/s]
        Initial state; default zeros.
    filter0 : (m, 2) [command unit]
        Initial filter states ``(x1, x2)`` (for instance ``filter_state[-1]`` of a previous run, to
        continue it); default at rest at ``u[0]``.  Pass-through actuators (``gamma = 0``) ignore it.
    external
        Force models: :class:`~sysid.simulate.contact.PointForcePulse`, :class:`~sysid.simulate.contact.Wall`, or
        callables ``f(t, q, qd) -> [(segment, s, force (2,)), ...]`` (slower: scipy Radau).
    rtol, atol
        Tolerances of the step-size control on ``(q [rad], qd [rad/s], filter states)``; ``atol``
        is in effort units for the filter states (divided by ``|gain|`` in command units).
    method
        ``"rodas4"`` (compiled, default for compiled models), ``"radau"`` (scipy Radau on the
        compiled right-hand side) or ``"auto"`` (Rodas4 unless a callable needs Radau).
    max_steps
        Limit of attempted steps (Rodas4).
    derived
        Evaluate the model at every output time for ``qdd``, ``effort``, ``tau_act``, ``tau_ext``
        and ``contact_force`` (default).  ``False`` returns the states only (``q``, ``qd``,
        ``filter_state``; the others are NaN): at a 1 kHz output this output stage is more than
        half of a run's time, so parameter sweeps that only compare ``q`` should turn it off.

    Returns
    -------
    SimResult

    Raises
    ------
    ParameterError, ShapeError, DataError
        Invalid arm, commands, times or force models; or an integration that fails.
    """
    pr = _prepare(params, t_u, u, t_end, output_rate_hz, t_out, q0, qd0, external, rtol, atol,
                  method, max_steps, filter0)
    return _run(pr, bool(derived))


def simulate_batch(
    params_list: Sequence[ArmParams],
    t_u: Any,
    u: Any,
    t_end: float | None = None,
    *,
    output_rate_hz: float = 1000.0,
    t_out: Any = None,
    q0: Any = None,
    qd0: Any = None,
    external: Sequence[Any] = (),
    rtol: float = 1e-6,
    atol: float = 1e-8,
    method: Method = "auto",
    max_steps: int = _MAX_STEPS,
    filter0: Any = None,
    n_workers: int = 1,
    derived: bool = True,
    record_steps: bool = False,
    replay_steps: Any = None,
) -> list[SimResult]:
    """Simulate many parameter sets on the same command times (threads; the kernels drop the GIL).

    Parameters
    ----------
    params_list
        ``B`` arms with the same number of segments and actuators.
    t_u : (N_u,) [s]
        Shared command times.
    u : (N_u, m) or (B, N_u, m) [command unit]
        Commands shared by all runs, or one set per run.
    q0, qd0 : (n,) or (B, n)
        Shared or per-run initial state.
    filter0 : (m, 2) or (B, m, 2)
        Shared or per-run initial filter states.
    n_workers
        Threads running the compiled integrator in parallel (1 = in the calling thread).
    derived
        As for :func:`simulate`.
    record_steps
        Keep the end time of every accepted step in ``stats["step_times"]`` ``(S,)`` [s] (Rodas4).
    replay_steps : (S,) [s], optional
        Take exactly these steps (a recorded ``stats["step_times"]``; besides landing on each run's
        own breaks) and accept every one, without error control (Rodas4).  Runs that replay one
        step sequence are smooth functions of their parameters: differences of them are
        derivatives of the discrete solution (internal numerical differentiation), free of the
        jumps of the step-size control; they are as accurate as the recorded run where the
        parameters are close to its own.
    t_end, output_rate_hz, t_out, external, rtol, atol, method, max_steps
        As for :func:`simulate`.

    Returns
    -------
    list[SimResult]
        One result per parameter set, in order; equal to :func:`simulate` run one by one.
    """
    plist = list(params_list)
    if not plist:
        raise ParameterError("params_list: needs at least one ArmParams")
    for p in plist:
        _check_params(p)
    n, m = plist[0].n_segments, plist[0].n_actuators
    for i, p in enumerate(plist):
        if p.n_segments != n or p.n_actuators != m:
            raise ShapeError(
                f"params_list[{i}]: {p.n_segments} segments / {p.n_actuators} actuators, but "
                f"params_list[0] has {n} / {m}; batch only arms of one shape"
            )
    n_b = len(plist)
    u_arr = np.asarray(u, dtype=np.float64)
    per_run_u = u_arr.ndim == 3
    if per_run_u and u_arr.shape[0] != n_b:
        raise ShapeError(f"u: expected (B={n_b}, N_u, m) per-run commands or (N_u, m) shared, got {u_arr.shape}")

    def per_run(x: Any, name: str, shape: tuple[int, ...]) -> list[Any]:
        if x is None:
            return [None] * n_b
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim == len(shape) + 1:
            if arr.shape[0] != n_b:
                raise ShapeError(f"{name}: expected {shape} shared or (B={n_b}, ...) per run, got {arr.shape}")
            return list(arr)
        return [arr] * n_b

    q0s, qd0s = per_run(q0, "q0", (n,)), per_run(qd0, "qd0", (n,))
    filt0s = per_run(filter0, "filter0", (m, 2))
    if not isinstance(n_workers, (int, np.integer)) or isinstance(n_workers, bool) or n_workers < 1:
        raise ParameterError(f"n_workers: expected an integer >= 1, got {n_workers!r}")
    memo: dict[Any, Any] = {}
    problems = [
        _prepare(p, t_u, u_arr[i] if per_run_u else u_arr, t_end, output_rate_hz, t_out, q0s[i], qd0s[i],
                 external, rtol, atol, method, max_steps, filt0s[i], memo)
        for i, p in enumerate(plist)
    ]
    derived, record = bool(derived), bool(record_steps)
    replay = None
    if replay_steps is not None:
        replay = np.ravel(as_array("replay_steps", replay_steps))
        if record:
            raise ParameterError("record_steps, replay_steps: a run records its steps or replays given ones, not both")
        if not np.all(np.isfinite(replay)) or np.any(np.diff(replay) <= 0):
            raise DataError("replay_steps: step end times must be finite and increasing [s]; pass a recorded "
                            "stats['step_times']")
    if n_workers == 1 or n_b == 1:
        return [_run(pr, derived, record, replay) for pr in problems]
    with ThreadPoolExecutor(max_workers=int(n_workers)) as pool:
        return list(pool.map(lambda pr: _run(pr, derived, record, replay), problems))


# ----------------------------------------------------------------------------- command helpers
def step_commands(
    amplitudes: Any,
    t_step: float = 0.5,
    duration: float = 4.0,
    rate_hz: float = 66.7,
    m: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Step commands sampled at ``rate_hz``: zero, then ``amplitudes`` from ``t_step`` on.

    The step appears at the first command sample at or after ``t_step`` (commands are samples of a
    controller clock); the last sample is at ``duration``.

    Parameters
    ----------
    amplitudes : scalar or (m,) [command unit]
        Step height of every actuator.
    t_step, duration : [s]
        Step time and length of the record, ``0 <= t_step < duration``.
    rate_hz : [Hz]
        Command rate (001's controller: 66.7 Hz).
    m
        Number of actuators.

    Returns
    -------
    t_u : (N_u,) [s]
    u : (N_u, m) [command unit]
    """
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
        raise ParameterError(f"m: expected an integer >= 1 actuators, got {m!r}")
    amp = np.broadcast_to(np.asarray(amplitudes, dtype=np.float64), (m,)) if np.ndim(amplitudes) == 0 \
        else as_array("amplitudes", amplitudes, (m,))
    check_finite("amplitudes", amp)
    t_u = _clock(duration, rate_hz)
    if not 0 <= float(t_step) < float(duration):
        raise ParameterError(f"t_step: expected 0 <= t_step < duration={duration} s, got {t_step!r}")
    u = np.zeros((t_u.size, m))
    u[t_u >= float(t_step) - 1e-9 / float(rate_hz)] = amp
    return t_u, u


def random_steps(
    duration: float,
    rate_hz: float,
    hold_s: float,
    low: Any,
    high: Any,
    m: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Random piecewise-constant commands: a new uniform level in ``[low, high)`` every ``hold_s``.

    Parameters
    ----------
    duration : [s]
        Length of the record (the last sample is at ``duration``).
    rate_hz : [Hz]
        Command sampling rate.
    hold_s : [s]
        How long each level is held (all actuators change together).
    low, high : scalar or (m,) [command unit]
        Bounds of the levels.
    m
        Number of actuators.
    seed
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    t_u : (N_u,) [s]
    u : (N_u, m) [command unit]
    """
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
        raise ParameterError(f"m: expected an integer >= 1 actuators, got {m!r}")
    hold = float(hold_s)
    if not math.isfinite(hold) or hold <= 0:
        raise ParameterError(f"hold_s: expected > 0 s, got {hold_s!r}")
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (m,))
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (m,))
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise ParameterError("low, high: expected finite bounds with high >= low")
    t_u = _clock(duration, rate_hz)
    rng = np.random.default_rng(seed)
    n_levels = int(math.floor(t_u[-1] / hold + 1e-9)) + 1
    levels = lo + (hi - lo) * rng.random((n_levels, m))
    which = np.minimum(np.floor(t_u / hold + 1e-9).astype(np.int64), n_levels - 1)
    return t_u, levels[which]


def _clock(duration: float, rate_hz: float) -> np.ndarray:
    dur = float(duration)
    rate = float(rate_hz)
    if not math.isfinite(dur) or dur <= 0:
        raise ParameterError(f"duration: expected > 0 s, got {duration!r}")
    if not math.isfinite(rate) or rate <= 0:
        raise ParameterError(f"rate_hz: expected > 0 Hz, got {rate_hz!r}")
    n = int(math.floor(dur * rate + 1e-9)) + 1
    t_u = np.arange(n) / rate
    if dur - t_u[-1] > 1e-9 / rate:
        t_u = np.append(t_u, dur)
    return t_u

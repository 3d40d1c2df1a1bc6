"""The output-error side of the arm identification: simulating experiments and their residuals.

Integration tolerances and step budgets (:data:`SIM_RTOL`, :data:`SIM_ATOL`,
:data:`OE_MAX_STEPS`, :data:`OE_MAX_STEPS_PER_S`), the parameter layout (:class:`Layout`,
:func:`make_layout`), the static equilibrium :func:`rest_state`, :func:`simulate_experiments` and
the batched output-error residuals (:class:`OutputErrorProblem`) used by
:class:`~sysid.identify.arm.ArmIdentifier`, with Jacobians whose perturbed runs replay the recorded
steps of the nominal one (:data:`REPLAY_RTOL`, :data:`STOP_SIGMA`, :data:`BROYDEN_UPDATES`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sysid.errors import DataError, ParameterError
from sysid.identify.experiment import Experiment
from sysid.identify.regression import Prepared, SavitzkyGolay, ScaleReference, prepare
from sysid.model.params import ArmParams
from sysid.model.planar import PlanarPCC

__all__ = [
    "OE_MAX_STEPS",
    "OE_MAX_STEPS_PER_S",
    "REPLAY_ATOL",
    "REPLAY_RTOL",
    "SIM_ATOL",
    "SIM_RTOL",
    "BROYDEN_MIN_NFEV",
    "BROYDEN_UPDATES",
    "STOP_SIGMA",
    "rest_state",
    "simulate_experiments",
]


# --------------------------------------------------------------------------- output error
@dataclass(frozen=True, eq=False)
class Layout:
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


def make_layout(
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
    fixed_dead_time: Any = None,
) -> Layout:
    """The output-error parameter layout of a fit (held, fixed and free parameters by name).

    ``fixed_gamma`` ``(m,)`` [s]: time constants held at known values (zero-width intervals);
    ``fixed_dead_time`` (scalar or ``(m,)``) [s]: dead times held (not identified) when
    ``fit_dead_time`` is False, one value for all actuators or one each.
    """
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
    if not fit_dead_time and fixed_dead_time is not None:  # the grid's single value(s), not the guess's
        tau = np.broadcast_to(np.asarray(fixed_dead_time, dtype=np.float64), (m,))
        held.update({f"dead_time[{j}]": float(tau[j]) for j in range(m)})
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
    return Layout(names, base, share_stiffness, share_damping, share_gamma, share_dead_time,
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


def external_pulses(e: Experiment) -> tuple[Any, ...]:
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
    effort = params.actuation.gain * np.asarray(u0, dtype=np.float64)
    has_f = f0 is not None and np.any(np.asarray(f0) != 0)
    k = np.asarray(params.stiffness)
    if params.gravity is None and not has_f and params.actuation.kind == "segment_torque":
        return effort / k  # exact: level plane, torques only
    if not np.any(effort) and not has_f and params.gravity is None:
        return np.zeros(params.n_segments)
    q_start = np.zeros(params.n_segments) if q_guess is None else np.asarray(q_guess, dtype=np.float64)
    q = _compiled_rest(params, effort, f0 if has_f else None, f_point, q_start)
    if q is not None:
        return q
    return _scipy_rest(params, effort, f0 if has_f else None, f_point, q_start)


def _compiled_rest(params: ArmParams, effort: np.ndarray, f0: Any, f_point: Any,
                   q_start: np.ndarray) -> np.ndarray | None:
    """Newton's method on the compiled model (:func:`sysid.simulate.kernels.static_equilibrium`); None if it fails."""
    from sysid.simulate import kernels as kern
    from sysid.simulate.integrator import pack_model

    seg, act, glob = pack_model(params)
    if f0 is None:
        pulses, pon = np.zeros((0, 4)), np.zeros(0)
    else:
        f = np.asarray(f0, dtype=np.float64)
        pulses, pon = np.array([[float(f_point[0]), float(f_point[1]), f[0], f[1]]]), np.ones(1)
    q = np.array(q_start, dtype=np.float64)
    res = np.full(1, np.nan)
    kern.static_equilibrium(seg, act, glob, pulses, np.zeros((0, 8)), np.zeros((0, 3)), pon,
                            np.ascontiguousarray(effort, dtype=np.float64), q, 1e-13, 50, res)
    # [rad] equivalent: the acceptance of the scipy path below
    return q if np.all(np.isfinite(q)) and res[0] <= 1e-9 else None


def _scipy_rest(params: ArmParams, effort: np.ndarray, f0: Any, f_point: Any, q_start: np.ndarray) -> np.ndarray:
    from scipy.optimize import root

    model = PlanarPCC(params)
    k = np.asarray(params.stiffness)
    has_f = f0 is not None

    def resid(q: np.ndarray) -> np.ndarray:
        r = k * q + model.gravity(q) - model.actuation(q, effort)
        if has_f:
            r = r - model.external_torque(q, np.asarray(f0, dtype=np.float64), int(f_point[0]), float(f_point[1]))
        return r / k

    sol = root(resid, q_start, method="hybr", tol=1e-12)
    if not np.all(np.isfinite(sol.x)) or np.max(np.abs(resid(sol.x))) > 1e-9:  # [rad] equivalent
        raise DataError(
            f"no static equilibrium found for the initial command/load ({sol.message}); pass "
            "initial_state='measured' or check the load"
        )
    return sol.x


def _initial_state(params: ArmParams, p: Prepared, mode: str) -> tuple[np.ndarray, np.ndarray]:
    # a piece cut out of a longer record starts mid-motion: never from rest
    if mode == "measured" or p.exp.source.get("initial_state") == "measured":
        return p.q0, p.qd0
    f0 = None if p.exp.f_ext is None else p.exp.f_ext[0]
    q0 = rest_state(params, p.u[0], f0, p.exp.f_ext_point, q_guess=p.q0)
    return q0, np.zeros_like(q0)


def simulate_q(params: ArmParams, prepared: Sequence[Prepared], initial_state: str = "rest") -> list[np.ndarray]:
    """Simulated ``q`` ``(N, n)`` at each experiment's sample times.

    ``initial_state="rest"``: each experiment starts at rest in the model's equilibrium under its
    first command and load; ``"measured"``: from the smoothed ``q, q'`` at its first sample.  An
    experiment whose ``source["initial_state"]`` is ``"measured"`` (a piece that starts after a
    split, mid-motion) always starts from its measured state.
    """
    from sysid.simulate.integrator import simulate

    out = []
    for p in prepared:
        e = p.exp
        q0, qd0 = _initial_state(params, p, initial_state)
        res = simulate(params, p.t_u, p.u, float(e.t[-1]), t_out=e.t, q0=q0, qd0=qd0,
                       external=external_pulses(e), rtol=SIM_RTOL, atol=SIM_ATOL)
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
        Optional exact command records per experiment, as for :meth:`~sysid.identify.arm.ArmIdentifier.fit`.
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
    return simulate_q(params, prepare(list(experiments), SavitzkyGolay(), commands), initial_state)


#: Tolerances of the output-error simulations with replayed-step Jacobians (``jacobian="replay"``,
#: the default): the differences of replayed runs are derivatives of the discrete solution, free of
#: step-control noise, so the tolerance need not be tight for them; on 001's demo records the
#: simulated q moves by at most 4e-7 rad against ``SIM_RTOL`` (noise 5 mrad), 70 steps instead of 210.
REPLAY_RTOL = 1e-5
REPLAY_ATOL = 1e-7
#: A refinement stops once the Gauss-Newton step left is below this many (classic) standard
#: errors in every coordinate (``jacobian="replay"``; ``"independent"`` runs scipy's own tests only).
STOP_SIGMA = 0.01
#: Most rank-one (Broyden) updates of a refinement's Jacobian between two difference Jacobians
#: (``jacobian="replay"``): an update costs no simulation, a difference Jacobian one per parameter.
BROYDEN_UPDATES = 3
#: Iteration budgets (``max_nfev``) below this take difference Jacobians only: an update step gains
#: less than a difference step, which costs accuracy when the steps are few (measured: with 5
#: iterations a 2-segment fit's alpha/k came out 3.7 % off with updates, 0.07 % without).
BROYDEN_MIN_NFEV = 20


class OutputErrorProblem:
    """Output-error residuals ``q_sim(x) - q_meas`` of a set of experiments, batched over ``x``.

    Perturbed parameter sets (finite-difference Jacobians) are simulated together with
    :func:`sysid.simulate.integrator.simulate_batch`, on ``n_workers`` threads.

    ``jacobian="replay"`` (default): simulations at :data:`REPLAY_RTOL`; every :meth:`fun`
    evaluation records its step sequence per experiment and the perturbed runs of :meth:`jac` and
    :meth:`central_jac` replay it (internal numerical differentiation: the differences are
    derivatives of the discrete solution, smooth in the parameters), and :meth:`gauss_newton_ratio`
    gives the stopping rule :data:`STOP_SIGMA`.  ``"independent"``: every run with its own step
    control at :data:`SIM_RTOL` (the earlier path, kept as the reference of ``benchmarks/fit.py``).
    """

    _PENALTY = 1e3  # [rad] residual of a parameter set that cannot be simulated

    def __init__(self, layout: Layout, prepared: Sequence[Prepared], initial_state: str, n_workers: int,
                 lo: np.ndarray, hi: np.ndarray, step: float = 1e-4,
                 jacobian: Literal["replay", "independent"] = "replay") -> None:
        if jacobian not in ("replay", "independent"):
            raise ParameterError(f"jacobian: expected 'replay' or 'independent', got {jacobian!r}")
        self.layout = layout
        self.prepared = list(prepared)
        self.initial_state = initial_state
        self.n_workers = n_workers
        self.lo, self.hi = lo, hi
        self.step = step
        self.jacobian = jacobian
        #: most Broyden updates between difference Jacobians (see :data:`BROYDEN_MIN_NFEV`)
        self.broyden_updates = BROYDEN_UPDATES
        self.rtol, self.atol = (REPLAY_RTOL, REPLAY_ATOL) if jacobian == "replay" else (SIM_RTOL, SIM_ATOL)
        self.meas = np.concatenate([p.exp.q.ravel() for p in self.prepared])
        self._cache: tuple[bytes, np.ndarray, list[np.ndarray | None]] | None = None
        self._gn: tuple[bytes, float] | None = None
        self._last_jac: tuple[bytes, np.ndarray] | None = None
        self._broyden: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None
        #: parameter sets simulated so far, and the output RMS [rad] at the latest :meth:`fun` point
        self.n_simulated = 0
        self.last_rms = math.nan
        #: called after every batch (progress reporting)
        self.monitor: Callable[[], None] | None = None

    def batch(self, xs: np.ndarray) -> np.ndarray:
        """Residuals ``(B, N_res)`` for coordinate vectors ``xs`` ``(B, p)``."""
        return self._batch(xs)[0]

    def _batch(self, xs: np.ndarray, record: bool = False, replay: Sequence[np.ndarray | None] | None = None
               ) -> tuple[np.ndarray, list[np.ndarray | None]]:
        """Residuals ``(B, N_res)``; with ``record`` also each experiment's step times of the first
        set, with ``replay`` (one step sequence or None per experiment) the runs replay them."""
        from sysid.simulate.integrator import simulate_batch

        xs = np.atleast_2d(xs)
        out = np.full((xs.shape[0], self.meas.size), self._PENALTY)
        steps: list[np.ndarray | None] = []
        params: list[ArmParams | None] = []
        for x in xs:
            try:
                params.append(self.layout.unpack(x))
            except ParameterError:
                params.append(None)
        offset = 0
        for k_exp, pr in enumerate(self.prepared):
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
            rec = record and bool(ok) and ok[0] == 0
            seq = None if replay is None else replay[k_exp]
            got: np.ndarray | None = None
            if ok:
                kw = {"t_out": e.t, "external": external_pulses(e), "rtol": self.rtol, "atol": self.atol,
                      "max_steps": int(OE_MAX_STEPS + OE_MAX_STEPS_PER_S * max(float(e.t[-1] - pr.t_u[0]), 0.0)),
                      "derived": False, "record_steps": rec, "replay_steps": seq}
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
                if rec and res[0] is not None:
                    got = np.asarray(res[0].stats["step_times"])
            steps.append(got)
            offset += size
        self.n_simulated += xs.shape[0]
        if self.monitor is not None:
            self.monitor()
        return np.where(np.isfinite(out), out, self._PENALTY), steps

    def _point(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray | None] | None]:
        """Residual at ``x`` and (``"replay"``) its recorded step sequences, cached."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        if self._cache is None or self._cache[0] != key:
            r, steps = self._batch(x[None, :], record=self.jacobian == "replay")
            r = r[0]
            self._cache = (key, r, steps)
            self.last_rms = float(math.sqrt(np.mean(r**2))) if r.size else math.nan
        return self._cache[1], (self._cache[2] if self.jacobian == "replay" else None)

    def fun(self, x: np.ndarray) -> np.ndarray:
        """Residual at one ``x`` (cached for the Jacobian that follows)."""
        return self._point(x)[0]

    def jac(self, x: np.ndarray, *_: Any) -> np.ndarray:
        """Forward differences (step ``step`` in each coordinate, backwards at an upper bound).

        ``"replay"``: between two difference Jacobians, at most :data:`BROYDEN_UPDATES` rank-one
        (Broyden) updates along the steps taken, each while the previous step's actual cost
        reduction was at least half the predicted one; a difference Jacobian whenever the update
        predicts convergence (:data:`STOP_SIGMA`), so that the stopping rule and the covariance
        rest on one.
        """
        f0, steps = self._point(x)
        key = np.asarray(x, dtype=np.float64).tobytes()
        if self.jacobian == "replay" and self._broyden is not None:
            xp, rp, jp, age = self._broyden
            dx = np.asarray(x, dtype=np.float64) - xp
            pred = float(rp @ rp) - float(np.sum((rp + jp @ dx) ** 2))
            actual = float(rp @ rp) - float(f0 @ f0)
            if age < self.broyden_updates and float(dx @ dx) > 0 and pred > 0 and actual >= 0.5 * pred:
                jb = jp + np.outer(f0 - rp - jp @ dx, dx / float(dx @ dx))
                if self._step_ratio(x, jb, f0) >= STOP_SIGMA:
                    self._broyden = (np.array(x, dtype=np.float64), f0, jb, age + 1)
                    self._gn = None
                    return jb
        h = np.where(x + self.step <= self.hi, self.step, -self.step)
        xs = x[None, :] + np.diag(h)
        jac = ((self._batch(xs, replay=steps)[0] - f0[None, :]) / h[:, None]).T
        if self.jacobian == "replay":
            self._gn = (key, self._step_ratio(x, jac, f0))
            self._last_jac = (key, jac)
            self._broyden = (np.array(x, dtype=np.float64), f0, jac, 0)
        return jac

    def new_run(self) -> None:
        """Forget the Broyden state (before a refinement from another start)."""
        self._broyden = None

    def _step_ratio(self, x: np.ndarray, jac: np.ndarray, r: np.ndarray) -> float:
        """Largest ``|Gauss-Newton step| / standard error`` over the coordinates (bounds respected)."""
        n_res, p = jac.shape
        if n_res <= p or not np.all(np.isfinite(jac)) or np.any(np.abs(r) >= self._PENALTY):
            return math.inf
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        step = np.clip(x + step, self.lo, self.hi) - x
        s2 = float(r @ r) / (n_res - p)
        var = s2 * np.diag(np.linalg.pinv(jac.T @ jac))
        sd = np.sqrt(np.where(var > 0, var, np.nan))
        ratio = np.abs(step) / sd
        return float(np.max(ratio)) if np.all(np.isfinite(ratio)) else math.inf

    def gauss_newton_ratio(self, x: np.ndarray) -> float:
        """The step ratio of the latest :meth:`jac`, if it was at ``x`` (else inf)."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        return self._gn[1] if self._gn is not None and self._gn[0] == key else math.inf

    def covariance_jac(self, x: np.ndarray) -> np.ndarray:
        """The Jacobian for the covariance at ``x``: ``"replay"`` reuses the latest :meth:`jac` where it
        was at ``x`` (replayed forward differences are derivatives of a smooth function: their
        truncation error, ~1e-4 of the derivative with the 1e-4 step, is far below the intervals'
        own uncertainty), else :meth:`central_jac`."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        if self.jacobian == "replay" and self._last_jac is not None and self._last_jac[0] == key:
            return self._last_jac[1]
        return self.central_jac(x)

    def has_jac(self, x: np.ndarray) -> bool:
        """Whether the latest :meth:`jac` (``"replay"``) was at ``x``."""
        return self._last_jac is not None and self._last_jac[0] == np.asarray(x, dtype=np.float64).tobytes()

    def central_jac(self, x: np.ndarray) -> np.ndarray:
        """Central differences (one-sided where a bound is in the way), for the covariance."""
        steps = self._point(x)[1]
        xp = np.minimum(x + self.step, self.hi)
        xm = np.maximum(x - self.step, self.lo)
        p = x.size
        xs = np.concatenate([np.tile(x, (p, 1)), np.tile(x, (p, 1))])
        xs[np.arange(p), np.arange(p)] = xp
        xs[p + np.arange(p), np.arange(p)] = xm
        r = self._batch(xs, replay=steps)[0]
        den = xp - xm
        jac = (r[:p] - r[p:]) / np.where(den > 0, den, 1.0)[:, None]
        jac[den <= 0] = 0.0
        return jac.T

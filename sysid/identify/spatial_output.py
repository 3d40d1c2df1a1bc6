"""The output-error side of the spatial identification: loads, rest states, simulations, residuals.

Used by :mod:`sysid.identify.spatial_fit`: the known loads of a record (:func:`loads_from_experiment`,
:func:`check_loads`), the static equilibrium a record starts from (:func:`spatial_rest_state`), the
parameter vector of the fit (:class:`SpatialLayout`: log scale for stiffness, damping, gains and
time constants) and the output-error residuals with their forward-difference Jacobian
(:class:`SpatialOutputError`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from sysid.errors import DataError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams
from sysid.simulate.spatial import KnownLoad, simulate_spatial, simulate_spatial_batch

__all__ = [
    "SpatialLayout",
    "SpatialOutputError",
    "check_loads",
    "loads_from_experiment",
    "spatial_rest_state",
]

_REST_TOL = 1e-12  # [m] Newton step at which the rest state counts as converged
_REST_MAX_ITER = 60


# --------------------------------------------------------------------------- loads
def loads_from_experiment(e: Experiment, params: SpatialArmParams) -> list[KnownLoad]:
    """The known load of a record, from its ``f_ext`` ``(N, 3)`` [N] (or ``f_ext_record``).

    ``f_ext_point = (segment, arc length [m])`` becomes the arc fraction ``s = length / L0``.
    """
    if e.f_ext is None:
        return []
    if e.f_ext.shape[1] != 3:
        raise ShapeError(f"experiment {e.name!r}: f_ext has {e.f_ext.shape[1]} columns; a spatial arm needs "
                         "(N, 3) forces [N] in the base frame (or pass loads=[[KnownLoad(...)], ...])")
    seg, arc = int(e.f_ext_point[0]), float(e.f_ext_point[1])
    if not 0 <= seg < params.n_segments:
        raise ParameterError(f"experiment {e.name!r}: f_ext_point segment {seg} is not in 0..{params.n_segments - 1}")
    s = arc / float(params.lengths[seg])
    if not -1e-9 <= s <= 1 + 1e-9:
        raise ParameterError(f"experiment {e.name!r}: f_ext_point arc length {arc} m is outside segment {seg} "
                             f"(0..{float(params.lengths[seg])} m)")
    t, f = (e.t, e.f_ext) if e.f_ext_record is None else e.f_ext_record
    return [KnownLoad(segment=seg, s=min(max(s, 0.0), 1.0), t=t, force=f)]


def check_loads(loads: Sequence[Sequence[KnownLoad]], n_experiments: int,
                params: SpatialArmParams) -> list[list[KnownLoad]]:
    """One list of :class:`KnownLoad` per experiment, checked."""
    out = [list(ls) for ls in loads]
    if len(out) != n_experiments:
        raise ShapeError(f"loads: expected one list of KnownLoad per experiment ({n_experiments}), got {len(out)}; "
                         "use [] for a record without loads")
    for k, ls in enumerate(out):
        for ld in ls:
            if not isinstance(ld, KnownLoad):
                raise ParameterError(f"loads[{k}]: expected KnownLoad objects, got {type(ld).__name__}")
            if not 0 <= ld.segment < params.n_segments:
                raise ParameterError(f"loads[{k}]: segment {ld.segment} is not in 0..{params.n_segments - 1}")
    return out


def _forces_at(loads: Sequence[KnownLoad], t: float) -> list[np.ndarray]:
    out = []
    for ld in loads:
        k = int(np.searchsorted(ld.t, t, side="right")) - 1
        out.append(ld.force[k] if k >= 0 else np.zeros(3))
    return out


# --------------------------------------------------------------------------- rest state
def spatial_rest_state(params: SpatialArmParams, u0: Any, loads: Sequence[KnownLoad] = (), t0: float = 0.0,
                       q_guess: Any = None) -> np.ndarray:
    """Static equilibrium ``K q + G(q) = A gain u0 + sum J^T f(t0)`` (chambers or moments) by Newton.

    Parameters
    ----------
    params
        The arm (constant actuation matrix: chambers or bending moments).
    u0 : (m,)
        Held commands [command unit] (the filters at rest: effort ``gain * u0``).
    loads
        Known loads; their force at ``t0`` [s] acts.
    q_guess : (3n,) [m], optional
        Start of Newton's iteration (default straight).

    Returns
    -------
    (3n,) [m]

    Raises
    ------
    DataError
        No convergence (no equilibrium near the start: e.g. a buckling arm).
    """
    model = SpatialPCC(params)
    nq = params.n_q
    act = model.actuation(np.zeros(nq), np.asarray(params.actuation.gain) * np.asarray(u0, dtype=np.float64))
    k = params.stiffness_diagonal()
    forces = _forces_at(loads, t0)

    def ext(q: np.ndarray) -> np.ndarray:
        out = np.zeros(nq)
        for ld, f in zip(loads, forces):
            out += model.external_force(q, f, ld.segment, ld.s)
        return out

    def resid(q: np.ndarray) -> np.ndarray:
        return k * q + model.gravity(q) - act - ext(q)

    q = np.zeros(nq) if q_guess is None else np.array(q_guess, dtype=np.float64)
    r = resid(q)
    for _ in range(_REST_MAX_ITER):
        jac = np.diag(k) + model.gravity_jacobian(q)
        if loads:
            h = 1e-7
            e0 = ext(q)
            jac -= np.stack([(ext(q + h * np.eye(nq)[i]) - e0) / h for i in range(nq)], axis=1)
        dq = np.linalg.solve(jac, -r)
        step = 1.0
        while True:  # backtracking: accept the first step that lowers the residual
            q_new = q + step * dq
            r_new = resid(q_new)
            if np.linalg.norm(r_new) <= np.linalg.norm(r) or step < 1e-4:
                break
            step *= 0.5
        q, r = q_new, r_new
        if np.max(np.abs(step * dq)) < _REST_TOL:
            return q
    if np.linalg.norm(r) <= 1e-9 * max(float(np.linalg.norm(act)), 1.0):
        return q
    raise DataError(f"rest state: no static equilibrium found under commands {np.asarray(u0).tolist()} "
                    f"(residual {np.linalg.norm(r):.3g} N); check stiffness, gains and gravity")


# --------------------------------------------------------------------------- parameter layout
_STATIC = ("bending_stiffness", "elongation_stiffness", "gain")
_LINEAR = ("bending_stiffness", "elongation_stiffness", "bending_damping", "elongation_damping")


@dataclass(frozen=True, eq=False)
class SpatialLayout:
    """The fit coordinates: log stiffness, damping, gains and gammas, and the dead time [s].

    Attributes
    ----------
    base : SpatialArmParams
        Geometry, masses, gravity and actuation layout.
    names : list of str
        Entry names (see :class:`~sysid.identify.spatial_fit.SpatialFitResult`).
    gamma_mode : str
        ``"chamber"``, ``"segment"`` or ``"shared"``.
    fit_dead_time : bool
    gamma_bounds, dead_time_bounds : (low, high) [s]
    """

    base: SpatialArmParams
    names: list[str]
    gamma_mode: str
    fit_dead_time: bool
    gamma_bounds: tuple[float, float]
    dead_time_bounds: tuple[float, float]

    @classmethod
    def for_settings(cls, base: SpatialArmParams, gamma_mode: str, *, fit_dead_time: bool,
                     gamma_bounds: tuple[float, float], dead_time_bounds: tuple[float, float]) -> SpatialLayout:
        """The layout of an arm for one gamma mode."""
        n, m = base.n_segments, base.n_actuators
        names = [f"{fam}[{i}]" for fam in _LINEAR for i in range(n)] + [f"gain[{j}]" for j in range(m)]
        if gamma_mode == "chamber":
            names += [f"gamma[{j}]" for j in range(m)]
        elif gamma_mode == "segment":
            names += [f"gamma_segment[{i}]" for i in range(n)]
        elif gamma_mode == "shared":
            names.append("gamma")
        else:
            raise ParameterError(f"gamma_mode: expected 'chamber', 'segment' or 'shared', got {gamma_mode!r}")
        if fit_dead_time:
            names.append("dead_time")
        return cls(base=base, names=names, gamma_mode=gamma_mode, fit_dead_time=fit_dead_time,
                   gamma_bounds=(float(gamma_bounds[0]), float(gamma_bounds[1])),
                   dead_time_bounds=(float(dead_time_bounds[0]), float(dead_time_bounds[1])))

    def log_mask(self) -> list[bool]:
        """Which coordinates are logs (all but the dead time)."""
        return [nm != "dead_time" for nm in self.names]

    def static_mask(self) -> np.ndarray:
        """Coordinates that move the rest state (stiffness and gains)."""
        return np.array([nm.split("[")[0] in _STATIC for nm in self.names])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the coordinates."""
        lo = np.full(len(self.names), -np.inf)
        hi = np.full(len(self.names), np.inf)
        for k, nm in enumerate(self.names):
            if nm.startswith("gamma"):
                lo[k], hi[k] = math.log(self.gamma_bounds[0]), math.log(self.gamma_bounds[1])
            elif nm == "dead_time":
                lo[k], hi[k] = self.dead_time_bounds
        return lo, hi

    def x_scale(self) -> np.ndarray:
        """Typical step of each coordinate (1 in log; 10 ms for the dead time)."""
        return np.array([0.01 if nm == "dead_time" else 1.0 for nm in self.names])

    def pack(self, p: SpatialArmParams) -> np.ndarray:
        """The coordinates of an arm (zero damping lifted to a tiny positive value, gammas into bounds)."""
        n = p.n_segments
        kb, ke = np.asarray(p.bending_stiffness), np.asarray(p.elongation_stiffness)
        vals = [np.log(kb), np.log(ke), np.log(np.maximum(p.bending_damping, 1e-4 * kb)),
                np.log(np.maximum(p.elongation_damping, 1e-4 * ke))]
        gain = np.asarray(p.actuation.gain)
        gmax = float(np.max(np.abs(gain))) if gain.size else 1.0
        vals.append(np.log(np.maximum(gain, 1e-6 * max(gmax, 1e-300))))
        g = np.clip(np.asarray(p.actuation.gamma), *self.gamma_bounds)
        if self.gamma_mode == "chamber":
            vals.append(np.log(g))
        elif self.gamma_mode == "segment":
            seg = np.asarray(p.actuation.segment) - 1
            vals.append(np.log([np.exp(np.mean(np.log(g[seg == i]))) if np.any(seg == i) else g.mean()
                                for i in range(n)]))
        else:
            vals.append(np.array([np.mean(np.log(g))]))
        if self.fit_dead_time:
            vals.append(np.clip([float(np.mean(p.actuation.dead_time))], *self.dead_time_bounds))
        return np.concatenate([np.atleast_1d(v) for v in vals])

    def unpack(self, x: np.ndarray) -> SpatialArmParams:
        """The arm at coordinates ``x``."""
        n, m = self.base.n_segments, self.base.n_actuators
        x = np.asarray(x, dtype=np.float64)
        e = np.exp(x[:4 * n + m])
        if self.gamma_mode == "chamber":
            gamma = np.exp(x[4 * n + m: 4 * n + 2 * m])
            k = 4 * n + 2 * m
        elif self.gamma_mode == "segment":
            gamma = np.exp(x[4 * n + m: 5 * n + m])[np.asarray(self.base.actuation.segment) - 1]
            k = 5 * n + m
        else:
            gamma = np.full(m, math.exp(x[4 * n + m]))
            k = 4 * n + m + 1
        dead = np.full(m, max(float(x[k]), 0.0)) if self.fit_dead_time else self.base.actuation.dead_time
        return self.base.replace(bending_stiffness=e[:n], elongation_stiffness=e[n:2 * n],
                                 bending_damping=e[2 * n:3 * n], elongation_damping=e[3 * n:4 * n],
                                 actuation_gain=e[4 * n:4 * n + m], actuation_gamma=gamma,
                                 actuation_dead_time=dead)

    def natural(self, x: np.ndarray, clip: bool = False) -> np.ndarray:
        """Values in SI units (``exp`` of the logs; the dead time, clipped at 0 with ``clip``)."""
        x = np.asarray(x, dtype=np.float64)
        out = np.where(self.log_mask(), np.exp(np.where(self.log_mask(), x, 0.0)), x)
        if clip and self.fit_dead_time:
            out[-1] = max(out[-1], 0.0)
        return out


# --------------------------------------------------------------------------- output error
class SpatialOutputError:
    """Simulated minus measured ``q`` of every record, and its Jacobian in the layout's coordinates.

    Parameters
    ----------
    layout
        The coordinates (None: only :meth:`residuals` of given arms).
    experiments
        The records (``t``, ``u``, ``q``); simulated at their own sample times from rest under the
        first command.
    loads
        Known loads per record.
    rtol, atol
        Simulation tolerances.
    workers
        Threads (None: the CPU count).
    diff_step
        Forward-difference step in the coordinates (the dead time's is ``10 ms x diff_step``).
    weights : (3n,) [1/m], optional
        Residual weight per coordinate (``1 / noise std``: generalised least squares for mocap
        noise that differs between bending and elongation coordinates); default 1.
    jacobian_every
        Passed to :func:`~sysid.simulate.spatial.simulate_spatial`.
    progress
        Called with a line per evaluation of the refinement.

    Attributes
    ----------
    blocks : list of int
        Residuals per record (``N_k x 3n``).
    n_simulated : int
        Simulations run so far.
    """

    def __init__(self, layout: SpatialLayout | None, experiments: Sequence[Experiment],
                 loads: Sequence[Sequence[KnownLoad]], *, rtol: float, atol: float, workers: int | None,
                 diff_step: float, weights: np.ndarray | None = None, jacobian_every: int = 1,
                 progress: Callable[[str], None] | None = None) -> None:
        self.layout = layout
        self.exps = list(experiments)
        self.loads = [list(ls) for ls in loads]
        self.rtol, self.atol = float(rtol), float(atol)
        self.workers = workers
        self.diff_step = float(diff_step)
        self.jacobian_every = int(jacobian_every)
        self.progress = progress
        self.blocks = [e.q.size for e in self.exps]
        nq = self.exps[0].q.shape[1] if self.exps else 0
        self.weights = np.ones(nq) if weights is None else np.asarray(weights, dtype=np.float64).reshape(nq)
        if not np.all(np.isfinite(self.weights)) or np.any(self.weights <= 0):
            raise ParameterError(f"weights: expected ({nq},) finite positive weights per coordinate")
        self.n_simulated = 0
        self._rest_cache: dict[tuple[int, bytes], np.ndarray] = {}
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray | None]] = {}
        self._evals = 0

    # ------------------------------------------------------------------ simulations
    def _rest(self, k: int, p: SpatialArmParams, guess: np.ndarray | None = None) -> np.ndarray:
        e = self.exps[k]
        key = (k, np.concatenate([p.stiffness_diagonal(), p.actuation.gain]).tobytes())
        if key not in self._rest_cache:
            g = guess if guess is not None else (e.q[0] if e.q.shape[1] == p.n_q else None)
            try:
                q0 = spatial_rest_state(p, e.u[0], self.loads[k], float(e.t[0]), q_guess=g)
            except DataError:
                q0 = spatial_rest_state(p, e.u[0], self.loads[k], float(e.t[0]))
            if len(self._rest_cache) > 4096:
                self._rest_cache.clear()
            self._rest_cache[key] = q0
        return self._rest_cache[key]

    def _sim_options(self, k: int) -> dict[str, Any]:
        e = self.exps[k]
        return {"t_out": e.t, "loads": self.loads[k], "rtol": self.rtol, "atol": self.atol,
                "jacobian_every": self.jacobian_every}

    def simulate(self, arms: Sequence[SpatialArmParams], shares_rest: Sequence[bool]) -> list[list[np.ndarray]]:
        """``q`` ``(N_k, 3n)`` of every arm on every record: ``out[a][k]``.

        ``arms[0]`` is the nominal one; ``shares_rest[a]`` says that arm ``a`` has the nominal's rest
        state (its stiffness and gains are the nominal's), so that those runs go through one
        :func:`~sysid.simulate.spatial.simulate_spatial_batch` call with the nominal ``q0``; the others
        each start from their own rest state on the same threads.
        """
        n_arms = len(arms)
        out: list[list[np.ndarray]] = [[np.empty(0)] * len(self.exps) for _ in range(n_arms)]
        shared = [a for a in range(n_arms) if a == 0 or shares_rest[a]]
        own = [a for a in range(n_arms) if a != 0 and not shares_rest[a]]
        n_work = self.workers
        for k, e in enumerate(self.exps):
            q0 = self._rest(k, arms[0])
            opts = self._sim_options(k)
            cmds = np.broadcast_to(e.u, (len(shared),) + e.u.shape)
            try:
                res = simulate_spatial_batch([arms[a] for a in shared], e.t, cmds, float(e.t[-1]), workers=n_work,
                                             q0=q0, **opts)
            except DataError as err:
                raise DataError(f"experiment {e.name!r}: {err}") from err
            for a, r in zip(shared, res):
                out[a][k] = r.q
            if own:
                starts = [self._rest(k, arms[a], guess=q0) for a in own]

                def one(i: int, k: int = k, e: Experiment = e, starts: list[np.ndarray] = starts) -> np.ndarray:
                    return simulate_spatial(arms[own[i]], e.t, e.u, float(e.t[-1]), q0=starts[i],
                                            **self._sim_options(k)).q

                n_threads = max(1, min(len(own), n_work if n_work is not None else 4))
                if n_threads == 1:
                    qs = [one(i) for i in range(len(own))]
                else:
                    with ThreadPoolExecutor(max_workers=n_threads) as pool:
                        qs = list(pool.map(one, range(len(own))))
                for a, q in zip(own, qs):
                    out[a][k] = q
        self.n_simulated += n_arms * len(self.exps)
        return out

    def _stack(self, qs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([((q - e.q) * self.weights).ravel() for q, e in zip(qs, self.exps)])

    def residuals(self, params: SpatialArmParams) -> np.ndarray:
        """Weighted simulated minus measured ``q``, record by record, time-major ``(sum N_k 3n,)``."""
        return self._stack(self.simulate([params], [True])[0])

    # ------------------------------------------------------------------ in layout coordinates
    def _layout(self) -> SpatialLayout:
        if self.layout is None:
            raise ParameterError("SpatialOutputError: coordinates need a layout; pass a SpatialLayout")
        return self.layout

    def _steps(self) -> np.ndarray:
        return np.array([self.diff_step * (0.01 if nm == "dead_time" else 1.0) for nm in self._layout().names])

    def residual_and_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals at ``x`` and their forward-difference Jacobian ``(R, P)``."""
        if self.layout is None:
            raise ParameterError("SpatialOutputError: a Jacobian needs a layout")
        x = np.asarray(x, dtype=np.float64)
        lo, hi = self.layout.bounds()
        h = self._steps()
        h = np.where(x + h > hi, -h, h)  # step inwards at an upper bound
        static = self.layout.static_mask()
        arms = [self.layout.unpack(x)] + [self.layout.unpack(x + h[i] * np.eye(x.size)[i]) for i in range(x.size)]
        qs = self.simulate(arms, [True] + [not bool(s) for s in static])
        r0 = self._stack(qs[0])
        jac = np.stack([(self._stack(qs[i + 1]) - r0) / h[i] for i in range(x.size)], axis=1)
        self._cache = {x.tobytes(): (r0, jac)}
        return r0, jac

    def fun(self, x: np.ndarray) -> np.ndarray:
        """Residuals at ``x`` (cached for :meth:`jac`)."""
        x = np.asarray(x, dtype=np.float64)
        key = x.tobytes()
        if key not in self._cache:
            r = self.residuals(self._layout().unpack(x))
            self._cache = {key: (r, None)}
            self._evals += 1
            if self.progress is not None:
                raw = r.reshape(-1, self.weights.size) / self.weights
                self.progress(f"output error: evaluation {self._evals}, RMS {1e3 * math.sqrt(np.mean(raw**2)):.4f} mm "
                              f"({math.sqrt(np.mean(r**2)):.4g} weighted), {self.n_simulated} simulations")
        return self._cache[key][0]

    def jac(self, x: np.ndarray) -> np.ndarray:
        """Forward-difference Jacobian at ``x``."""
        x = np.asarray(x, dtype=np.float64)
        hit = self._cache.get(x.tobytes())
        if hit is not None and hit[1] is not None:
            return hit[1]
        return self.residual_and_jacobian(x)[1]

    def solve(self, start: SpatialArmParams, *, max_nfev: int, stop_sigma: float = 0.05) -> dict[str, Any]:
        """Bounded least squares (trf) from ``start``; the residuals and Jacobian at the optimum.

        Stops early once the Gauss-Newton step left is below ``stop_sigma`` standard errors.

        Returns
        -------
        dict
            ``x``, ``residual``, ``jacobian``, ``nfev``, ``status``.
        """
        if self.layout is None:
            raise ParameterError("SpatialOutputError: solve needs a layout")
        lo, hi = self.layout.bounds()
        x0 = np.clip(self.layout.pack(start), lo, hi)
        sol = least_squares(self.fun, x0, jac=self.jac, bounds=(lo, hi), method="trf", x_scale=self.layout.x_scale(),
                            max_nfev=max_nfev, xtol=1e-8, ftol=1e-10, gtol=1e-10,
                            callback=self._stop_rule(stop_sigma) if stop_sigma > 0 else None)
        hit = self._cache.get(np.asarray(sol.x, dtype=np.float64).tobytes())
        r, jac = hit if hit is not None and hit[1] is not None else self.residual_and_jacobian(sol.x)
        return {"x": np.asarray(sol.x), "residual": r, "jacobian": jac, "nfev": int(sol.nfev),
                "status": int(sol.status)}

    def _stop_rule(self, stop_sigma: float) -> Callable[..., None]:
        """least_squares callback: stop once the Gauss-Newton step left is below ``stop_sigma``
        standard errors in every coordinate (the remaining change is then far inside the intervals;
        scipy's own tests go on polishing the simulation error for many more Jacobians)."""
        last: dict[str, np.ndarray] = {}

        def check(*args: Any) -> None:
            x = np.asarray(getattr(args[0], "x", args[0]), dtype=np.float64)
            hit = self._cache.get(x.tobytes())
            if hit is None:
                return
            r, jac = hit
            if jac is None:
                jac = last.get("jac")
            else:
                last["jac"] = jac
            if jac is None:
                return
            step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
            s2 = float(r @ r) / max(r.size - x.size, 1)
            var = s2 * np.diag(np.linalg.pinv(jac.T @ jac))
            sd = np.sqrt(np.where(var > 0, var, np.inf))
            ratio = float(np.max(np.abs(step) / sd))
            if self.progress is not None:
                self.progress(f"output error: Gauss-Newton step left {ratio:.3g} standard errors")
            if ratio < stop_sigma:
                raise StopIteration

        return check

    # ------------------------------------------------------------------ scores
    def fit_percent(self, resid: np.ndarray) -> np.ndarray:
        """Fit [%] per coordinate, pooled over the records: ``100 (1 - ||r|| / ||y - mean y||)``.

        ``resid`` as :meth:`residuals` returns it (weighted; the weights are taken out here)."""
        nq = self.exps[0].q.shape[1]
        r = np.asarray(resid, dtype=np.float64).reshape(-1, nq) / self.weights
        y = np.concatenate([e.q for e in self.exps])
        if r.shape != y.shape:
            raise ShapeError(f"resid: expected {y.size} residuals (the records' q), got {np.size(resid)}")
        den = np.linalg.norm(y - y.mean(axis=0), axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den > 0, 100.0 * (1.0 - np.linalg.norm(r, axis=0) / np.where(den > 0, den, 1.0)), np.nan)

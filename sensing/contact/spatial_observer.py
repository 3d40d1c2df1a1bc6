"""Generalised-momentum residual observer for spatial PCC arms (000's ``(dx, dy, dL)`` per segment).

The spatial counterpart of :class:`sensing.contact.observer.MomentumObserver` (003), on the model of
:class:`sysid.model.spatial.SpatialPCC`:
``B(q) q'' + (C(q, q') + D) q' + G(q) + K q = A(q, e) + J(q)^T f_ext``.

Residual (De Luca, 003)
-----------------------
With ``p = B(q) q'`` and ``B' = C + C^T`` the dynamics give ``p' = A + C^T q' - G - K q - D q' + tau_ext``,
so the residual

    ``r(t) = K_O [p(t) - p(0) - int_0^t (A + C^T q' - G - K q - D q' + r) ds]``

obeys ``r' = K_O (tau_ext - r)``: per coordinate a first-order low-pass of ``tau_ext = J^T f_ext`` [N]
(the coordinates are lengths [m], so generalised forces are forces) with time constant ``1/K_O``
[s], without accelerations.  ``C^T q'`` is ``dT/dq`` (``T`` the kinetic energy), evaluated from the
mass elements' Jacobians and Hessians, ``sum_e mu_e (H_e q')^T (J_e q')``, never by forming ``C``.

Discretisation
--------------
As in the planar observer, the damping's integral is exact, ``int D q' = D (q(t) - q(0))``: with
``y = p + D q`` and ``beta = A(q, e) + C^T q' - G - K q`` the update at the samples ``t_k`` is

    ``r_k = a_k r_{k-1} + (1 - a_k) [(y_k - y_{k-1}) / h_k - (beta_k + beta_{k-1}) / 2]``,
    ``a_k = exp(-K_O h_k)``,

the exact response of ``r' = K_O (tau_ext - r)`` to the step average of ``tau_ext`` held over the
step (``y`` differenced exactly, ``beta`` by the trapezoidal rule); ``r_0 = 0``.  A force step at a
sample time therefore gives ``r_k = (1 - exp(-K_O (t_k - t_s))) J^T f`` at the samples, to the
trapezoidal error ``h^2 |beta''| / 12`` and the drift of ``J(q)`` during the rise.

Efforts
-------
Commands become efforts ``e = gain x_2`` through the actuators' dead time and double pole
``1/(gamma s + 1)^2`` with :func:`sensing.contact.observer.actuator_efforts` (it reads only the
actuation's ``gain``, ``gamma`` and ``dead_time``, which :class:`~sysid.model.spatial_params.SpatialActuation`
shares); the online path advances the same exact double-pole update command change by command
change.  Tendon tensions act only where positive (:meth:`SpatialPCC.actuation`).

States
------
The observer needs ``q'``.  With measured ``q`` only (mocap), :func:`smooth_states` fits local
quadratics (Savitzky-Golay) over a short window, causal (fit evaluated at the window's last sample,
for online use) or centred (offline).  :func:`mocap_noise_sd` converts a marker position noise [m]
into an equivalent per-coordinate noise of ``q``.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensing.contact.observer import actuator_efforts
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "SpatialMomentumObserver",
    "SpatialObserverResult",
    "spatial_terms",
    "smooth_states",
    "smoothing_latency_s",
    "mocap_noise_sd",
    "DEFAULT_GAIN",
]

DEFAULT_GAIN = 30.0
"""Default observer gain ``K_O`` [1/s] (33 ms time constant, as the planar observer)."""

_CHUNK = 2048  # samples per batch of the model terms (the Hessians take 3 (3n)^2 n_e floats a sample)
_GAMMA_ZERO = 1e-12  # [s] an actuator time constant at or below this is a pass-through


def _params(params: Any) -> SpatialArmParams:
    if not isinstance(params, SpatialArmParams):
        raise ParameterError(
            f"params: expected a SpatialArmParams (sysid.model.spatial_params), got {type(params).__name__}; "
            "planar arms use sensing.contact.observer.MomentumObserver"
        )
    return params


def spatial_terms(model: SpatialPCC, q: Any, qd: Any, effort: Any) -> tuple[np.ndarray, np.ndarray]:
    """The observer's model terms for a batch of samples.

    Parameters
    ----------
    model
        The arm.
    q, qd : (N, 3n) [m], [m/s]
        Configuration and rates.
    effort : (N, m)
        Actuator efforts [Pa, N or N m].

    Returns
    -------
    y : (N, 3n) [N s]
        ``B(q) q' + D q`` (momentum plus the damping's integral).
    beta : (N, 3n) [N]
        ``A(q, e) + C^T(q, q') q' - G(q) - K q``.
    """
    nq, m = model.nq, model.m
    q = np.ascontiguousarray(as_array("q", q, (None, nq)), dtype=np.float64)
    qd = np.ascontiguousarray(as_array("qd", qd, (None, nq)), dtype=np.float64)
    e = np.ascontiguousarray(as_array("effort", effort, (None, m)), dtype=np.float64)
    if not (q.ndim == 2 and q.shape == qd.shape and e.shape == (q.shape[0], m)):
        raise ShapeError(f"q, qd (N, {nq}) and effort (N, {m}) must share N; got {q.shape}, {qd.shape}, {e.shape}")
    mu = model.mass_elements
    g = model.params.gravity_vector
    kdiag = model.params.stiffness_diagonal()
    ddiag = model.params.damping_diagonal()
    y = np.empty_like(q)
    b = np.empty_like(q)
    for a in range(0, q.shape[0], _CHUNK):
        sl = slice(a, min(a + _CHUNK, q.shape[0]))
        qs, qds = q[sl], qd[sl]
        _, jac, hess = model.mass_kinematics(qs, 2)  # (N, E, 3, nq), (N, E, 3, nq, nq)
        v = np.einsum("neia,na->nei", jac, qds)  # element velocities [m/s]
        y[sl] = np.einsum("e,neia,nei->na", mu, jac, v) + ddiag * qs
        jd = np.einsum("neiab,nb->neia", hess, qds)
        ctq = np.einsum("e,nei,neia->na", mu, v, jd)  # dT/dq = C^T q'
        grav = -np.einsum("e,neia,i->na", mu, jac, g)
        b[sl] = model.actuation(qs, e[sl]) + ctq - grav - kdiag * qs
    return y, b


def mocap_noise_sd(params: SpatialArmParams, position_sd_m: float, q: Any = None) -> np.ndarray:
    """Per-coordinate noise of ``q`` [m] equivalent to a marker position noise [m].

    Coordinate ``a`` of segment ``i`` gets ``position_sd_m / |d x_i / d q_a|``, ``x_i`` the end
    point of segment ``i`` (the column norm of its Jacobian at ``q``, default straight): the noise a
    frame fitted to markers at the segment's end leaves in that coordinate.

    Parameters
    ----------
    params
        The arm.
    position_sd_m
        Marker position noise [m], > 0.
    q : (3n,) [m], optional
        Configuration of the Jacobians (default zeros).

    Returns
    -------
    (3n,) [m]
    """
    p = _params(params)
    if not (math.isfinite(position_sd_m) and position_sd_m > 0):
        raise ParameterError(f"position_sd_m: expected a noise > 0 [m], got {position_sd_m!r}")
    model = SpatialPCC(p)
    q0 = np.zeros(model.nq) if q is None else as_array("q", q, (model.nq,))
    out = np.empty(model.nq)
    for i in range(model.n):
        jac = model.jacobian(q0, i, 1.0)
        out[3 * i: 3 * i + 3] = position_sd_m / np.linalg.norm(jac[:, 3 * i: 3 * i + 3], axis=0)
    return out


def smooth_states(t: Any, q: Any, *, window_s: float = 0.06, polyorder: int = 2, causal: bool = True
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed configuration and rates from sampled ``q`` by local polynomial fits (Savitzky-Golay).

    Parameters
    ----------
    t : (N,) [s]
        Evenly spaced sample times (spacing within 1 % of the median).
    q : (N, k)
        Measured coordinates [m].
    window_s
        Fit window [s] (at least ``polyorder + 2`` samples).
    polyorder
        Polynomial degree (1..4).
    causal
        True: the fit over the last ``window`` samples, evaluated at the newest one (usable online
        without delay, but it passes about 4x more noise into ``q'``; the first samples are fitted
        with the first value held before them, an arm at rest).  False: centred windows of an odd
        ``w`` samples: offline, or online with the latency ``(w - 1) / 2`` samples
        (:func:`smoothing_latency_s`).

    Returns
    -------
    q_s : (N, k) [m]
    qd_s : (N, k) [m/s]
    """
    from scipy.signal import lfilter, savgol_coeffs, savgol_filter

    t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
    q = np.asarray(as_array("q", q), dtype=np.float64)
    if q.ndim != 2 or q.shape[0] != t.size:
        raise ShapeError(f"smooth_states: q must be (N={t.size}, k), got {q.shape}")
    if t.size < 3 or np.any(np.diff(t) <= 0):
        raise DataError("smooth_states: needs at least 3 samples at increasing times [s]")
    dt = float(np.median(np.diff(t)))
    if np.max(np.abs(np.diff(t) - dt)) > 0.01 * dt:
        raise DataError("smooth_states: samples must be evenly spaced; resample or split at gaps first")
    if not (isinstance(polyorder, int | np.integer) and 1 <= polyorder <= 4):
        raise ParameterError(f"polyorder: expected 1..4, got {polyorder!r}")
    w = _window(window_s, dt, polyorder, causal)
    if w > t.size:
        raise DataError(f"smooth_states: the window ({w} samples) is longer than the record ({t.size}); shorten window_s")
    if not causal:
        qs = savgol_filter(q, w, polyorder, deriv=0, axis=0, mode="interp")
        qds = savgol_filter(q, w, polyorder, deriv=1, delta=dt, axis=0, mode="interp")
        return qs, qds
    c0 = savgol_coeffs(w, polyorder, deriv=0, pos=w - 1, use="dot")
    c1 = savgol_coeffs(w, polyorder, deriv=1, delta=dt, pos=w - 1, use="dot")
    pad = np.concatenate([np.repeat(q[:1], w - 1, axis=0), q])
    qs = lfilter(c0[::-1], [1.0], pad, axis=0)[w - 1:]
    qds = lfilter(c1[::-1], [1.0], pad, axis=0)[w - 1:]
    return qs, qds


def _window(window_s: float, dt: float, polyorder: int, causal: bool) -> int:
    w = max(int(round(window_s / dt)), int(polyorder) + 2)
    return w if causal else w + 1 - w % 2


def smoothing_latency_s(window_s: float, dt: float, *, polyorder: int = 2, causal: bool = True) -> float:
    """[s] How long after a sample :func:`smooth_states` can give its smoothed value: 0 for causal
    fits, ``(w - 1) / 2`` samples for centred windows of ``w`` samples (``dt`` [s] the spacing)."""
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(window_s) and window_s > 0):
        raise ParameterError(f"smoothing_latency_s: window_s and dt must be > 0 [s], got {window_s!r}, {dt!r}")
    return 0.0 if causal else 0.5 * (_window(window_s, dt, polyorder, causal) - 1) * dt


@dataclass(frozen=True, eq=False)
class SpatialObserverResult:
    """An offline run of :class:`SpatialMomentumObserver`.

    Attributes
    ----------
    t : (N,) [s]
        Sample times.
    tau_ext : (N, 3n) [N]
        Estimated generalised external force (the residual ``r``), 0 at ``t[0]``.
    effort : (N, m)
        Efforts used [Pa, N or N m].
    y : (N, 3n) [N s]
        ``B q' + D q``.
    beta : (N, 3n) [N]
        ``A + C^T q' - G - K q``.
    gain : (3n,) [1/s]
        ``K_O`` per coordinate.
    settings : dict
        How the run was made.
    """

    t: np.ndarray
    tau_ext: np.ndarray
    effort: np.ndarray
    y: np.ndarray
    beta: np.ndarray
    gain: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)


def _residual(t: np.ndarray, y: np.ndarray, b: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """The residual recursion of the module notes over a record (``r[0] = 0``)."""
    h = np.diff(t)[:, None]
    a = np.exp(-gain[None, :] * h)
    c = -np.expm1(-gain[None, :] * h)
    w = c * (np.diff(y, axis=0) / h - 0.5 * (b[1:] + b[:-1]))
    r = np.zeros_like(y)
    for k in range(1, t.size):
        r[k] = a[k - 1] * r[k - 1] + w[k - 1]
    return r


class SpatialMomentumObserver:
    """Generalised-momentum residual observer of a spatial PCC arm (module notes).

    Parameters
    ----------
    params
        :class:`~sysid.model.spatial_params.SpatialArmParams` of the arm.
    gain
        ``K_O`` [1/s], one value or ``(3n,)``: the residual follows ``J^T f_ext`` with time
        constant ``1/K_O``.

    Examples
    --------
    >>> import numpy as np
    >>> from sysid.model.spatial_params import sopra_like
    >>> obs = SpatialMomentumObserver(sopra_like(2), gain=30.0)
    >>> t = np.arange(4) * 0.01
    >>> z = np.zeros((4, 6))
    >>> res = obs.run(t, z, z, effort=np.zeros((4, 6)))
    >>> res.tau_ext.shape
    (4, 6)
    """

    def __init__(self, params: SpatialArmParams, gain: float | Any = DEFAULT_GAIN) -> None:
        self.params = _params(params)
        self.model = SpatialPCC(self.params)
        self.nq = self.model.nq
        self.m = self.model.m
        try:
            g = np.broadcast_to(np.asarray(gain, dtype=np.float64), (self.nq,)).copy()
        except (TypeError, ValueError) as err:
            raise ParameterError(f"observer gain: expected one value or {self.nq} values [1/s], got {gain!r}") from err
        if not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ParameterError(f"observer gain: must be finite and > 0 [1/s], got {gain!r}")
        self.gain = g
        act = self.params.actuation
        self._act_gain = np.asarray(act.gain, dtype=np.float64)
        self._gamma = np.asarray(act.gamma, dtype=np.float64)
        self._dead = np.asarray(act.dead_time, dtype=np.float64)
        self._state: dict[str, Any] | None = None

    # ----------------------------------------------------------------- validation
    def _series(self, t: Any, q: Any, qd: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nq = self.nq
        t = np.ascontiguousarray(as_array("t", t), dtype=np.float64).ravel()
        q = np.ascontiguousarray(as_array("q", q), dtype=np.float64)
        qd = np.ascontiguousarray(as_array("qd", qd), dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != nq or qd.shape != q.shape:
            raise ShapeError(f"spatial observer: q and qd must be (N, {nq}) for this {nq // 3}-segment arm, "
                             f"got {q.shape} and {qd.shape}")
        if t.shape != (q.shape[0],):
            raise ShapeError(f"spatial observer: t must be ({q.shape[0]},) like q, got {t.shape}")
        if t.size < 2:
            raise DataError("spatial observer: needs at least 2 samples")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise DataError("spatial observer: t must be finite and strictly increasing [s]; sort and de-duplicate")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise DataError("spatial observer: q or qd holds NaN/inf; bridge or cut gaps before observing")
        return t, q, qd

    def _vec(self, name: str, a: Any, width: int) -> np.ndarray:
        arr = np.asarray(a, dtype=np.float64).ravel() if np.ndim(a) <= 1 else np.asarray(a, dtype=np.float64)
        if arr.shape != (width,):
            raise ShapeError(f"spatial observer: {name} must be ({width},) for this arm, got {np.shape(a)}")
        if not np.all(np.isfinite(arr)):
            raise DataError(f"spatial observer: {name} holds NaN/inf")
        return arr

    # ----------------------------------------------------------------- offline
    def run(self, t: Any, q: Any, qd: Any, t_u: Any = None, u: Any = None, *, effort: Any = None
            ) -> SpatialObserverResult:
        """Offline run over a whole record.

        Parameters
        ----------
        t : (N,) [s]
            Sample times, strictly increasing (uneven spacing allowed).
        q, qd : (N, 3n) [m], [m/s]
            Configuration and rates (measured or smoothed, :func:`smooth_states`).
        t_u : (M,) [s], u : (M, m) [command unit]
            Commands, zero-order held (held at ``u[0]`` before ``t_u[0]``, the actuators at rest there).
        effort : (N, m), optional
            Measured efforts instead of commands.

        Returns
        -------
        SpatialObserverResult
        """
        t, q, qd = self._series(t, q, qd)
        if effort is not None:
            if t_u is not None or u is not None:
                raise ParameterError("spatial observer: give either commands (t_u, u) or effort=, not both")
            e = np.asarray(as_array("effort", effort), dtype=np.float64)
            if e.shape != (t.size, self.m):
                raise ShapeError(f"spatial observer: effort must be (N={t.size}, {self.m}), got {e.shape}")
            source = "effort"
        else:
            if t_u is None or u is None:
                raise DataError("spatial observer: no actuator commands; pass t_u and u, or measured efforts with effort=")
            e = actuator_efforts(self.params, t, t_u, u)  # type: ignore[arg-type]  # reads the actuation only
            source = "commands"
        if not np.all(np.isfinite(e)):
            raise DataError("spatial observer: efforts hold NaN/inf; check the command channels for gaps")
        y, b = spatial_terms(self.model, q, qd, e)
        r = _residual(t, y, b, self.gain)
        return SpatialObserverResult(t=t, tau_ext=r, effort=e, y=y, beta=b, gain=self.gain.copy(),
                                     settings={"gain_per_s": self.gain.tolist(), "efforts_from": source})

    # ----------------------------------------------------------------- online
    def reset(self, t0: float, q0: Any, qd0: Any, u0: Any = None, *, effort0: Any = None) -> None:
        """Start the online observer at ``t0`` [s] from ``(q0, qd0)`` with the actuators at rest at ``u0``
        (or with measured efforts ``effort0``)."""
        q0 = self._vec("q0", q0, self.nq)
        qd0 = self._vec("qd0", qd0, self.nq)
        if not math.isfinite(float(t0)):
            raise DataError(f"spatial observer.reset: t0 must be finite, got {t0!r}")
        if effort0 is not None:
            if u0 is not None:
                raise ParameterError("spatial observer.reset: give either u0 or effort0, not both")
            e0 = self._vec("effort0", effort0, self.m)
            x0 = np.zeros(self.m)
        else:
            if u0 is None:
                raise DataError("spatial observer.reset: needs the command u0 held at t0 (or measured effort0)")
            x0 = self._vec("u0", u0, self.m)
            e0 = self._act_gain * x0
        y0, b0 = spatial_terms(self.model, q0[None], qd0[None], e0[None])
        self._state = {"t": float(t0), "y": y0[0], "b": b0[0], "r": np.zeros(self.nq), "x1": x0.copy(),
                       "x2": x0.copy(), "v": x0.copy(), "e": e0.copy(), "pending": [], "seq": 0,
                       "last_u": x0.copy(), "last_tu": float(t0)}

    def push_command(self, t_u: float, u: Any) -> None:
        """Queue a command issued at ``t_u`` [s] (held until the next), before the step that passes it."""
        st = self._need_state()
        tu = float(t_u)
        uu = self._vec("u", u, self.m)
        if not math.isfinite(tu) or tu < st["last_tu"]:
            raise DataError(f"spatial observer: commands must come in time order, got t_u={t_u!r} after {st['last_tu']}")
        for j in np.flatnonzero(uu != st["last_u"]):
            t_eff = tu + float(self._dead[j])
            if t_eff < st["t"]:
                raise DataError(f"spatial observer: command at t_u={tu} s takes effect at {t_eff} s, before the last "
                                f"step ({st['t']} s); push commands before the step that passes them")
            heapq.heappush(st["pending"], (t_eff, st["seq"], int(j), float(uu[j])))
            st["seq"] += 1
        st["last_u"] = uu.copy()
        st["last_tu"] = tu

    def _need_state(self) -> dict[str, Any]:
        if self._state is None:
            raise DataError("spatial observer: call reset(...) first")
        return self._state

    def _advance(self, st: dict[str, Any], h: float) -> None:
        """Exact double-pole update over ``h`` [s] with the inputs held (sysid.identify.actuator)."""
        if h <= 0.0:
            return
        g = self._gamma
        thru = g <= _GAMMA_ZERO
        rr = h / np.where(thru, 1.0, g)
        ex = np.exp(-rr)
        d1 = st["x1"] - st["v"]
        d2 = st["x2"] - st["v"]
        st["x1"] = np.where(thru, st["v"], st["v"] + ex * d1)
        st["x2"] = np.where(thru, st["v"], st["v"] + ex * (d2 + rr * d1))

    def step(self, t: float, q: Any, qd: Any, u: Any = None, *, effort: Any = None) -> np.ndarray:
        """Advance to ``t`` [s] with a new sample; returns the ``tau_ext`` estimate ``(3n,)`` [N].

        ``u`` (optional) is a command issued at ``t`` (shorthand for :meth:`push_command`);
        ``effort`` uses measured efforts for this sample instead of the actuator model.
        """
        st = self._need_state()
        t = float(t)
        if not t > st["t"]:
            raise DataError(f"spatial observer: time must increase, got t={t} after {st['t']}")
        if u is not None:
            self.push_command(t, u)
        q = self._vec("q", q, self.nq)
        qd = self._vec("qd", qd, self.nq)
        if effort is not None:
            e = self._vec("effort", effort, self.m)
        else:
            tc = st["t"]
            pend = st["pending"]
            while pend and pend[0][0] <= t:
                t_ev, _, j, val = heapq.heappop(pend)
                self._advance(st, t_ev - tc)
                tc = max(tc, t_ev)
                st["v"][j] = val
            self._advance(st, t - tc)
            e = self._act_gain * np.where(self._gamma <= _GAMMA_ZERO, st["v"], st["x2"])
        y1, b1 = spatial_terms(self.model, q[None], qd[None], e[None])
        h = t - st["t"]
        a = np.exp(-self.gain * h)
        c = -np.expm1(-self.gain * h)
        r = a * st["r"] + c * ((y1[0] - st["y"]) / h - 0.5 * (st["b"] + b1[0]))
        st.update(t=t, y=y1[0], b=b1[0], r=r, e=np.array(e, dtype=np.float64))
        return r.copy()

    @property
    def time(self) -> float:
        """Time of the last update [s] (NaN before :meth:`reset`)."""
        return math.nan if self._state is None else float(self._state["t"])

    @property
    def effort(self) -> np.ndarray:
        """Efforts used at the last update ``(m,)``."""
        return self._need_state()["e"].copy()

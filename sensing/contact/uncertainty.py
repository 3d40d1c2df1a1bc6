"""State-dependent residual covariance from the identified parameters' own uncertainty.

An observer run with slightly wrong parameters ``theta + dtheta`` leaves, in free motion, the
residual of the true ones plus (to first order)

    ``r(theta + dtheta) - r(theta) = Phibar(t) dtheta``,

``Phibar = dr/dtheta (N, n, p)``: the regressor of the observer's model terms in its parameters
(``dbeta/dtheta``, ``dy/dtheta``) passed through the observer's own low-pass (the residual is linear
in ``y`` and ``beta``: :mod:`sensing.contact.observer`).  With ``dtheta ~ N(0, Sigma_theta)`` (the
fit's parameter covariance) the residual's covariance at sample ``k`` is therefore

    ``Sigma(t_k) = Sigma_noise + Phibar_k Sigma_theta Phibar_k^T``:

small at rest and in slow motion, large in fast motion just after a command step, where a wrong
actuator time constant or damping leaves a transient that the constant ``Sigma_noise`` of the
calibration window does not cover.  The chi-square statistic of :mod:`sensing.contact.online`
whitened with ``Sigma(t)`` (``model_covariance=`` there) keeps such model error from looking like a
contact while leaving the test as sensitive as before where the model is certain.

Parameters are taken in log coordinates (every fitted parameter is positive; ``params.toml``'s
intervals are built on ``log(value)``): stiffness ``k_j``, damping ``d`` (one when shared, as the
fit shares it), actuator gains ``alpha_j`` and time constants ``gamma_j``.  ``Sigma_theta`` comes
from ``params.toml``'s ``[intervals]`` (per-family standard deviations) and ``[ratio_intervals]``:
``gain_over_stiffness`` and ``stiffness_over_damping`` are determined far more sharply than their
parts, which fixes the correlations ``cov(log a, log b) = (var a + var b - var log(a/b)) / 2``
(without them a gain and a stiffness error would be counted independent, and the covariance at
rest, where only their ratio matters, overstated).  The matrix is projected onto the positive
semi-definite cone.

``Phibar`` is computed by running the observer with each parameter perturbed (central differences
in ``log theta``, step :data:`LOG_STEP`): exact to rounding for ``k``, ``d``, ``alpha`` (the residual
is linear in them) and to ``O(step^2)`` for ``gamma``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from sysid.errors import ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = [
    "LOG_STEP",
    "ParameterCovariance",
    "parameter_covariance",
    "residual_regressor",
    "model_covariance",
    "chol_with",
]

LOG_STEP = 1e-3
"""Central-difference step in ``log theta`` of :func:`residual_regressor` (relative 0.1 %: the
linear parameters are exact to rounding at any step, ``gamma``'s curvature error is ~1e-7)."""

_FAMILIES = (("stiffness", "stiffness_Nm_per_rad"), ("damping", "damping_Nms_per_rad"),
             ("gain", ("gain_Nm_per_unit", "gain_N_per_unit")), ("gamma", "gamma_s"))
_JIT = {"cache": True, "nogil": True}


@dataclass(frozen=True, eq=False)
class ParameterCovariance:
    """Covariance of the identified parameters in log coordinates.

    Attributes
    ----------
    names : tuple of str, (p,)
        ``"stiffness"``, ``"damping"``, ``"gain"`` or ``"gamma"``, one per parameter.
    index : (p,) int
        The segment / actuator each one scales; -1 scales the whole (shared) family.
    covariance : (p, p) [-]
        Covariance of ``log theta`` (positive semi-definite).
    """

    names: tuple[str, ...]
    index: np.ndarray
    covariance: np.ndarray

    @property
    def size(self) -> int:
        """Number of parameters ``p``."""
        return len(self.names)

    def perturbed(self, params: ArmParams, i: int, step: float) -> ArmParams:
        """``params`` with parameter ``i`` multiplied by ``exp(step)``."""
        name, j = self.names[i], int(self.index[i])
        v = _field(params, name).copy()
        if j < 0:
            v *= math.exp(step)
        else:
            v[j] *= math.exp(step)
        key = {"stiffness": "stiffness", "damping": "damping", "gain": "actuation_gain", "gamma": "actuation_gamma"}
        return params.replace(**{key[name]: v})


def _field(params: ArmParams, fam: str) -> np.ndarray:
    return np.asarray({"stiffness": params.stiffness, "damping": params.damping, "gain": params.actuation.gain,
                       "gamma": params.actuation.gamma}[fam], dtype=np.float64)


def _std_log(iv: Any) -> np.ndarray:
    """Standard deviation of ``log(value)`` of an interval (an ``Interval`` or its dict form)."""
    get = iv.get if isinstance(iv, Mapping) else (lambda k, default=None: getattr(iv, k, default))
    std = np.atleast_1d(np.asarray(get("std"), dtype=np.float64))
    if bool(get("log_scale", True)):
        return std
    est = np.atleast_1d(np.asarray(get("estimate"), dtype=np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        return std / np.abs(est)


def _lookup(tables: Mapping[str, Any], key: str | tuple[str, ...]) -> Any:
    for k in (key,) if isinstance(key, str) else key:
        if k in tables:
            return tables[k]
    return None


def parameter_covariance(params: ArmParams, intervals: Mapping[str, Any],
                         ratio_intervals: Mapping[str, Any] | None = None, *, scale: float = 1.0
                         ) -> ParameterCovariance:
    """``Sigma_theta`` in log coordinates from ``params.toml``'s intervals (module notes).

    Parameters
    ----------
    params
        The identified arm.
    intervals
        ``[intervals]`` of ``params.toml`` (:func:`sysid.identify.results.read_params_toml`) or
        :attr:`sysid.identify.results.FitResult.intervals`: ``Interval`` objects or their dict form.
        Families with no finite, positive standard deviation (held, not fitted) are left out.
    ratio_intervals
        ``[ratio_intervals]`` (may hold the ratios too; they are looked up in both): the
        correlations of gains with stiffnesses and of stiffnesses with damping.
    scale
        Factor on every standard deviation (1: as the fit reports them).

    Returns
    -------
    ParameterCovariance

    Raises
    ------
    ParameterError
        No family holds a usable standard deviation, or ``scale`` is not finite and >= 0.
    """
    if not (math.isfinite(scale) and scale >= 0):
        raise ParameterError(f"scale: expected a finite factor >= 0 on the fit's standard deviations, got {scale!r}")
    tables = {**dict(intervals), **dict(ratio_intervals or {})}
    sizes = {"stiffness": params.n_segments, "damping": params.n_segments, "gain": params.n_actuators,
             "gamma": params.n_actuators}
    names: list[str] = []
    index: list[int] = []
    var: list[float] = []
    where: dict[tuple[str, int], int] = {}
    for fam, key in _FAMILIES:
        iv = _lookup(tables, key)
        if iv is None:
            continue
        sd = _std_log(iv)
        field = _field(params, fam)
        # one shared value (a single entry, or every entry and the arm's own values equal: a fit with
        # shared damping/stiffness writes the shared value per segment)
        shared = sizes[fam] > 1 and (sd.size == 1 or (sd.size == sizes[fam] and np.ptp(sd) == 0.0
                                                       and np.ptp(field) == 0.0))
        if shared:
            sd = sd[:1]
        if not shared and sd.size != sizes[fam]:
            raise ShapeError(f"intervals {key}: {sd.size} values for {sizes[fam]} {fam} parameters; "
                             "were they fitted for another arm?")
        for j, s in enumerate(sd):
            if math.isfinite(s) and s > 0:
                where[(fam, -1 if shared else j)] = len(names)
                names.append(fam)
                index.append(-1 if shared else j)
                var.append(float(s) ** 2)
    if not names:
        raise ParameterError("parameter covariance: the intervals hold no finite standard deviation; the fit's "
                             "[intervals] table is needed (refit with softarm fit)")
    cov = np.diag(var)

    def pos(fam: str, j: int) -> int | None:
        return where.get((fam, j), where.get((fam, -1)))

    for (a, b), keys in ((("gain", "stiffness"), ("gain_over_stiffness_rad_per_unit",)),
                         (("stiffness", "damping"), ("stiffness_over_damping_per_s",))):
        iv = _lookup(tables, keys)
        if iv is None:
            continue
        sr = _std_log(iv)
        for j in range(sr.size):  # one ratio per segment, or one for the whole arm (both shared)
            ia, ib = pos(a, -1 if sr.size == 1 else j), pos(b, -1 if sr.size == 1 else j)
            if ia is None or ib is None or ia == ib or not math.isfinite(sr[j]):
                continue
            cov[ia, ib] = cov[ib, ia] = 0.5 * (cov[ia, ia] + cov[ib, ib] - float(sr[j]) ** 2)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    cov = (v * np.maximum(w, 0.0)) @ v.T
    return ParameterCovariance(names=tuple(names), index=np.asarray(index, dtype=np.int64),
                               covariance=scale ** 2 * cov)


def residual_regressor(params: ArmParams, pcov: ParameterCovariance, t: Any, q: Any, qd: Any, t_u: Any, u: Any,
                       gain: Any, *, observer: str = "momentum", step: float = LOG_STEP) -> np.ndarray:
    """``Phibar = dr/dlog(theta) (N, n, p)`` [N m]: the observer's residual sensitivity (module notes).

    Parameters
    ----------
    params, pcov
        The arm and the parameters to differentiate in (:func:`parameter_covariance`).
    t : (N,) [s]
        Sample times of one gap-free stretch (the observer starts at ``t[0]``).
    q, qd : (N, n) [rad], [rad/s]
        The state estimate the observer sees.
    t_u : (M,) [s], u : (M, m) [command unit]
        Commands (seconds on the same clock as ``t``).
    gain
        Observer gain ``K_O`` [1/s].
    observer
        ``"momentum"`` or ``"quasi-static"`` (:mod:`sensing.contact.observer`).
    step
        Central-difference step in ``log theta``.
    """
    from sensing.contact.observer import MomentumObserver, QuasiStaticObserver

    if observer not in ("momentum", "quasi-static"):
        raise ParameterError(f"residual regressor: observer 'momentum' or 'quasi-static' expected, got {observer!r}")
    if not (math.isfinite(step) and 0 < step < 0.1):
        raise ParameterError(f"step: expected 0 < step < 0.1 (in log theta), got {step!r}")

    def run(p: ArmParams) -> np.ndarray:
        if observer == "momentum":
            return MomentumObserver(p, gain).run(t, q, qd, t_u, u).tau_ext
        return QuasiStaticObserver(p, gain).run(t, q, t_u, u).tau_ext

    n_t = np.asarray(t).size
    out = np.empty((n_t, params.n_segments, pcov.size))
    for i in range(pcov.size):
        out[:, :, i] = (run(pcov.perturbed(params, i, step)) - run(pcov.perturbed(params, i, -step))) / (2.0 * step)
    return out


def model_covariance(phi: np.ndarray, pcov: ParameterCovariance) -> np.ndarray:
    """``Phibar_k Sigma_theta Phibar_k^T (N, n, n)`` [N^2 m^2] from ``phi (N, n, p)``."""
    phi = np.asarray(phi, dtype=np.float64)
    if phi.ndim != 3 or phi.shape[2] != pcov.size:
        raise ShapeError(f"model_covariance: phi must be (N, n, {pcov.size}), got {phi.shape}")
    a = phi @ pcov.covariance
    out = a @ np.transpose(phi, (0, 2, 1))
    return np.ascontiguousarray(0.5 * (out + np.transpose(out, (0, 2, 1))))


@njit(**_JIT)
def chol_with(chol, extra, out) -> None:  # pragma: no cover - compiled
    """``out (n, n)``: the lower Cholesky factor of ``chol chol^T + extra`` (``extra`` PSD)."""
    n = chol.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = extra[i, j]
            for k in range(j + 1):
                acc += chol[i, k] * chol[j, k]
            for k in range(j):
                acc -= out[i, k] * out[j, k]
            if i == j:
                out[i, i] = math.sqrt(acc) if acc > 0.0 else chol[i, i]
            else:
                out[i, j] = acc / out[j, j]
        for j in range(i + 1, n):
            out[i, j] = 0.0

"""Output-error validation of identified parameters on held-out experiments.

The arm is simulated (:func:`sysid.simulate.integrator.simulate`) with each experiment's commands and compared
with its measured ``q``:

* **RMSE** [rad] per segment;
* **fit** [%] ``= 100 (1 - ||y - y_hat|| / ||y - mean(y)||)`` (MATLAB ``compare``; 100 is perfect,
  0 is no better than the mean, negative is worse).  Measurement noise bounds it: with noise ``sigma``
  on a signal of standard deviation ``s`` a perfect model scores about ``100 (1 - sigma / s)``;
* **VAF** [%] ``= 100 (1 - var(y - y_hat) / var(y))``;
* **max error** [rad];
* **residual whiteness**: the normalised autocorrelation ``r(k) = sum e_t e_{t+k} / sum e_t^2`` of
  the mean-removed residual for lags ``k = 1..L``; for white residuals ``r(k) ~ N(0, 1/N)``, so the
  95 % bound is ``+-1.96 / sqrt(N)`` and about 5 % of the lags may exceed it.  The Ljung–Box
  statistic ``Q = N (N + 2) sum r(k)^2 / (N - k)`` is chi-squared with ``L`` degrees of freedom
  (summed over experiments: ``L E``); ``white`` means its p-value is at least 0.01.  White residuals
  mean the model explains everything but the measurement noise (and make the least-squares
  intervals of :mod:`sysid.identify.identifiability` trustworthy).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import stats

from sysid.errors import ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.model.params import ArmParams

__all__ = ["ValidationReport", "autocorrelation", "fit_percent", "validate", "vaf_percent", "whiteness"]


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """``100 (1 - ||y - y_hat|| / ||y - mean(y)||)`` per column of ``(N, k)`` arrays [%]."""
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    num = np.linalg.norm(y - y_hat, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * (1.0 - num / den), np.nan)


def vaf_percent(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Variance accounted for, ``100 (1 - var(y - y_hat) / var(y))`` per column [%]."""
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    v = np.var(y, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v > 0, 100.0 * (1.0 - np.var(y - y_hat, axis=0) / v), np.nan)


def autocorrelation(e: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised autocorrelation ``r(1..max_lag)`` of the mean-removed columns of ``e`` ``(N, k)``.

    Returns
    -------
    (max_lag, k)
    """
    e = np.asarray(e, dtype=np.float64)
    if e.ndim == 1:
        e = e[:, None]
    n = e.shape[0]
    if not 1 <= max_lag < n:
        raise ParameterError(f"max_lag: expected 1 <= max_lag < N={n}, got {max_lag}")
    e = e - e.mean(axis=0)
    den = np.sum(e * e, axis=0)
    den = np.where(den > 0, den, 1.0)
    return np.stack([np.sum(e[:-k] * e[k:], axis=0) / den for k in range(1, max_lag + 1)])


def whiteness(residuals: Sequence[np.ndarray], max_lag: int = 20, alpha: float = 0.01) -> dict[str, Any]:
    """Autocorrelation whiteness test of residuals (one ``(N_e, k)`` array per experiment).

    Returns
    -------
    dict
        ``max_lag``, ``bound`` (the 95 % bound ``1.96/sqrt(N)`` of the shortest record), per column:
        ``max_abs_autocorrelation``, ``fraction_outside`` (lags beyond their record's bound),
        ``ljung_box_q``, ``dof``, ``p_value``, ``white`` (p >= ``alpha``).
    """
    res = [np.atleast_2d(np.asarray(r, dtype=np.float64).T).T for r in residuals]
    k = res[0].shape[1]
    q_stat = np.zeros(k)
    outside = np.zeros(k)
    total = 0
    max_abs = np.zeros(k)
    bounds = []
    for r in res:
        n = r.shape[0]
        lag = min(max_lag, n - 2)
        ac = autocorrelation(r, lag)
        b = 1.96 / np.sqrt(n)
        bounds.append(b)
        outside += np.sum(np.abs(ac) > b, axis=0)
        total += lag
        max_abs = np.maximum(max_abs, np.max(np.abs(ac), axis=0))
        q_stat += n * (n + 2) * np.sum(ac**2 / (n - np.arange(1, lag + 1))[:, None], axis=0)
    dof = total
    p = stats.chi2.sf(q_stat, dof)
    return {
        "max_lag": int(max_lag),
        "bound": float(max(bounds)),
        "max_abs_autocorrelation": max_abs.tolist(),
        "fraction_outside": (outside / max(total, 1)).tolist(),
        "ljung_box_q": q_stat.tolist(),
        "dof": int(dof),
        "p_value": p.tolist(),
        "white": (p >= alpha).tolist(),
    }


@dataclass(frozen=True, eq=False)
class ValidationReport:
    """Simulation-versus-measurement figures of held-out experiments.

    Attributes
    ----------
    rmse : (n,) [rad]
        Per segment, all experiments pooled.
    fit_percent : (n,) [%]
    vaf_percent : (n,) [%]
    max_error : (n,) [rad]
    per_experiment : list[dict]
        The same figures for each experiment (``name``, ``rmse``, ``fit_percent``, ...).
    whiteness : dict
        See :func:`whiteness`.
    n_samples : int
    predictions : tuple of (N_e, n) arrays
        Simulated ``q`` of each experiment (not in :meth:`to_dict`).
    """

    rmse: np.ndarray
    fit_percent: np.ndarray
    vaf_percent: np.ndarray
    max_error: np.ndarray
    per_experiment: list[dict[str, Any]]
    whiteness: dict[str, Any]
    n_samples: int
    predictions: tuple[np.ndarray, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and numbers, for TOML/JSON (predictions left out)."""
        return {
            "rmse_rad": self.rmse.tolist(),
            "fit_percent": self.fit_percent.tolist(),
            "vaf_percent": self.vaf_percent.tolist(),
            "max_error_rad": self.max_error.tolist(),
            "n_samples": self.n_samples,
            "whiteness": dict(self.whiteness),
            "per_experiment": [dict(d) for d in self.per_experiment],
        }


def validate(
    params: ArmParams,
    experiments: Sequence[Experiment],
    *,
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    initial_state: Literal["rest", "measured"] = "rest",
    max_lag: int = 20,
) -> ValidationReport:
    """Simulate ``params`` on ``experiments`` and compare with the measured ``q``.

    Parameters
    ----------
    params
        The identified arm.
    experiments
        Held-out experiments (not used in the fit).
    commands
        Optional exact command records per experiment, as for
        :meth:`sysid.identify.arm.ArmIdentifier.fit`.
    initial_state
        ``"rest"`` (model equilibrium under the first command and load) or ``"measured"``.
    max_lag
        Largest lag of the whiteness test.

    Returns
    -------
    ValidationReport
    """
    from sysid.identify.output_error import simulate_experiments

    if not isinstance(params, ArmParams):
        raise ParameterError(f"params: expected ArmParams, got {type(params).__name__}")
    exps = list(experiments)
    if not exps or not all(isinstance(e, Experiment) for e in exps):
        raise ParameterError("experiments: pass a non-empty sequence of sysid.Experiment")
    for e in exps:
        if e.n_segments != params.n_segments or e.n_actuators != params.n_actuators:
            raise ShapeError(
                f"experiment {e.name!r}: {e.n_segments} segments / {e.n_actuators} actuators, but the arm has "
                f"{params.n_segments} / {params.n_actuators}"
            )
    if initial_state not in ("rest", "measured"):
        raise ParameterError(f"initial_state: expected 'rest' or 'measured', got {initial_state!r}")
    sims = simulate_experiments(params, exps, commands, initial_state)
    per = []
    for e, s in zip(exps, sims):
        r = e.q - s
        per.append({
            "name": e.name,
            "rmse": np.sqrt(np.mean(r**2, axis=0)).tolist(),
            "fit_percent": fit_percent(e.q, s).tolist(),
            "vaf_percent": vaf_percent(e.q, s).tolist(),
            "max_error": np.max(np.abs(r), axis=0).tolist(),
        })
    y = np.concatenate([e.q for e in exps])
    yh = np.concatenate(sims)
    r = y - yh
    return ValidationReport(
        rmse=np.sqrt(np.mean(r**2, axis=0)),
        fit_percent=fit_percent(y, yh),
        vaf_percent=vaf_percent(y, yh),
        max_error=np.max(np.abs(r), axis=0),
        per_experiment=per,
        whiteness=whiteness([e.q - s for e, s in zip(exps, sims)], max_lag=max_lag),
        n_samples=int(y.shape[0]),
        predictions=tuple(sims),
    )

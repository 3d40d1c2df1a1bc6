"""``softarm fit`` and ``softarm validate`` for spatial arms: held-out part, identification, scores.

The spatial counterpart of :mod:`sensing.pipeline.fit`, for records loaded by
:func:`sensing.pipeline.spatial_load.load_spatial_experiments` (``q = (dx, dy, dL)`` per segment [m]):

1. **Held-out part** (:func:`sensing.pipeline.holdout.plan_holdout`, the planar rules): with three
   or more step records the least excited is held out whole; records of a kind with fewer keep
   their last 30 % out where a command changes there; ``holdout = FRACTION`` or ``"none"`` as for
   planar arms.
2. **Identification** (:func:`sysid.identify.spatial_fit.identify_spatial_arm`) on the in-sample
   part, fitted to the configuration *measured* at each mocap frame (dropped frames take the
   smoothed value), whose errors are independent from frame to frame as its intervals assume.
3. **Scores.**  The fitted arm is simulated over every whole record from its rest state under the
   first command (as the identification simulates) and compared per coordinate, pooled over the
   records, separately on the held-out and the in-sample samples:

   - ``fit_percent``: against the RTS-smoothed configuration, the best available picture of the
     true motion, as ``softarm validate`` scores (so the figure measures model error);
   - ``fit_percent_vs_measured_q``: against the measured configuration, whose noise caps it at
     ``noise_ceiling_fit_percent = 100 (1 - sigma / std(q))``.

   Every figure says which samples it covers: ``held_out`` or ``in_sample``.
4. **Mismatch.**  The identification's diagnosis (whiteness, noise level, record agreement), plus
   the held-out RMSE against the in-sample one (:func:`sysid.identify.mismatch.held_out_check`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensing.pipeline.holdout import HoldoutPlan, fit_part, plan_holdout
from sensing.pipeline.load import ExperimentSet
from sensing.pipeline.settings import Progress, say
from sysid.errors import DataError, ParameterError
from sysid.identify.experiment import Experiment
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "RecordTrace",
    "SpatialScore",
    "SpatialFit",
    "simulate_records",
    "score_traces",
    "fit_spatial",
    "validate_spatial",
    "coordinate_names",
]

SIM_RTOL = 1e-6
"""Tolerance of the scoring simulations (absolute ``1e-2 rtol`` [m]): far below the mocap noise."""


def coordinate_names(n_segments: int) -> list[str]:
    """``["dx1", "dy1", "dL1", "dx2", ...]``: the columns of ``q``."""
    return [f"{k}{i + 1}" for i in range(n_segments) for k in ("dx", "dy", "dL")]


@dataclass(frozen=True, eq=False)
class RecordTrace:
    """One record with the model's simulation, for scores and figures.

    Attributes
    ----------
    name : str
    t : (N,) [s]
    q_smoothed, q_measured, q_sim : (N, 3n) [m]
        The RTS estimate, the configuration measured at each frame (NaN where a frame was
        dropped) and the simulated one.
    held_out : (N,) bool
        Samples the fit did not see.
    measurement_var : (3n,) [m^2] or None
        The noise variance of ``q_measured`` (the smoother's estimate).
    """

    name: str
    t: np.ndarray
    q_smoothed: np.ndarray
    q_measured: np.ndarray
    q_sim: np.ndarray
    held_out: np.ndarray
    measurement_var: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SpatialScore:
    """How a simulated arm matches records, per coordinate ``(dx, dy, dL)`` of every segment.

    Attributes
    ----------
    basis : str
        ``"held-out"`` or ``"in-sample"`` (or ``"partly in-sample"`` for a validation).
    fit_percent : (3n,) [%]
        Against the smoothed ``q``, pooled over the records.
    fit_percent_vs_measured_q : (3n,) [%]
        Against the measured ``q`` (samples with a frame only).
    noise_ceiling_fit_percent : (3n,) [%] or None
        What a perfect model scores against the measured ``q``.
    rmse_m, rmse_vs_measured_m : (3n,) [m]
    n_samples : int
    per_record : list of dict
        ``record``, ``samples``, ``fit_percent``, ``rmse_m`` (against the smoothed ``q``).
    """

    basis: str
    fit_percent: np.ndarray
    fit_percent_vs_measured_q: np.ndarray
    noise_ceiling_fit_percent: np.ndarray | None
    rmse_m: np.ndarray
    rmse_vs_measured_m: np.ndarray
    n_samples: int
    per_record: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (``basis`` included)."""
        ceil = None if self.noise_ceiling_fit_percent is None else self.noise_ceiling_fit_percent.tolist()
        return {"basis": self.basis, "fit_percent": self.fit_percent.tolist(),
                "fit_percent_vs_measured_q": self.fit_percent_vs_measured_q.tolist(),
                "noise_ceiling_fit_percent": ceil, "rmse_m": self.rmse_m.tolist(),
                "rmse_vs_measured_m": self.rmse_vs_measured_m.tolist(), "samples": self.n_samples,
                "per_record": [dict(d) for d in self.per_record]}


def _fit_percent(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """``100 (1 - ||y - yhat|| / ||y - mean y||)`` per column over the rows where ``y`` is finite."""
    out = np.full(y.shape[1], np.nan)
    for j in range(y.shape[1]):
        ok = np.isfinite(y[:, j])
        if ok.sum() < 2:
            continue
        den = np.linalg.norm(y[ok, j] - y[ok, j].mean())
        if den > 0:
            out[j] = 100.0 * (1.0 - np.linalg.norm(y[ok, j] - yhat[ok, j]) / den)
    return out


def _rmse(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    r = y - yhat
    return np.sqrt(np.array([np.mean(r[np.isfinite(r[:, j]), j] ** 2) if np.isfinite(r[:, j]).any() else np.nan
                             for j in range(r.shape[1])]))


def simulate_records(params: SpatialArmParams, experiments: Sequence[Experiment], *,
                     rtol: float = SIM_RTOL) -> list[np.ndarray]:
    """``q`` ``(N, 3n)`` [m] of ``params`` on every record, from its rest state under the first command.

    As :func:`sysid.identify.spatial_fit.spatial_fit_percent` simulates: the commands ``u`` held
    between the samples ``t``, the static equilibrium under ``u[0]`` as the start
    (:func:`sysid.identify.spatial_output.spatial_rest_state`), output at ``t``.
    """
    from sysid.identify.spatial_output import spatial_rest_state
    from sysid.simulate.spatial import simulate_spatial

    out = []
    for e in experiments:
        if e.q.shape[1] != params.n_q or e.u.shape[1] != params.n_actuators:
            raise DataError(f"{e.name}: q has {e.q.shape[1]} columns and u {e.u.shape[1]}, the arm needs {params.n_q} "
                            f"and {params.n_actuators}; validate records of this arm with its manifest")
        q0 = spatial_rest_state(params, e.u[0], (), float(e.t[0]))
        sim = simulate_spatial(params, e.t, e.u, float(e.t[-1]), t_out=e.t, q0=q0, rtol=rtol, atol=1e-2 * rtol)
        out.append(sim.q)
    return out


def score_traces(traces: Sequence[RecordTrace], basis: str, *, held_out: bool | None = None) -> SpatialScore | None:
    """Pool the samples of ``traces`` (all, or only the held-out / in-sample ones) into a :class:`SpatialScore`.

    Parameters
    ----------
    traces
        Records with their simulations.
    basis
        The label of the score.
    held_out
        ``True``: only the held-out samples; ``False``: only the others; ``None``: every sample.

    Returns
    -------
    SpatialScore or None
        None when fewer than 2 samples qualify.
    """
    ys, ms, hs, per, var_w = [], [], [], [], []
    for tr in traces:
        mask = np.ones(tr.t.size, bool) if held_out is None else (tr.held_out if held_out else ~tr.held_out)
        if mask.sum() < 2:
            continue
        ys.append(tr.q_smoothed[mask])
        ms.append(tr.q_measured[mask])
        hs.append(tr.q_sim[mask])
        var_w.append(None if tr.measurement_var is None else (int(mask.sum()), tr.measurement_var))
        per.append({"record": tr.name, "samples": int(mask.sum()),
                    "from_s": float(tr.t[mask][0]) if held_out else None,
                    "fit_percent": _fit_percent(tr.q_smoothed[mask], tr.q_sim[mask]).tolist(),
                    "rmse_m": _rmse(tr.q_smoothed[mask], tr.q_sim[mask]).tolist()})
    if not ys:
        return None
    y, ym, yh = np.concatenate(ys), np.concatenate(ms), np.concatenate(hs)
    ceiling = None
    if all(v is not None for v in var_w):
        var = sum(k * v for k, v in var_w) / sum(k for k, _ in var_w)
        sd = np.nanstd(ym, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ceiling = np.where(sd > 0, 100.0 * (1.0 - np.sqrt(var) / np.where(sd > 0, sd, 1.0)), np.nan)
    return SpatialScore(basis=basis, fit_percent=_fit_percent(y, yh), fit_percent_vs_measured_q=_fit_percent(ym, yh),
                        noise_ceiling_fit_percent=ceiling, rmse_m=_rmse(y, yh), rmse_vs_measured_m=_rmse(ym, yh),
                        n_samples=int(y.shape[0]), per_record=per)


def _traces(params: SpatialArmParams, data: ExperimentSet, plan: HoldoutPlan | None) -> list[RecordTrace]:
    sims = simulate_records(params, data.experiments)
    out = []
    for i, (e, mq, qs) in enumerate(zip(data.experiments, data.measured_q, sims)):
        if plan is None:
            held = np.zeros(e.n_samples, bool)
        elif i in plan.whole:
            held = np.ones(e.n_samples, bool)
        elif plan.split_s[i] is not None:
            held = e.t >= plan.split_s[i]
        else:
            held = np.zeros(e.n_samples, bool)
        v = e.source.get("measurement_var")
        var = None if v is None else np.broadcast_to(np.asarray(v, dtype=np.float64), (e.q.shape[1],)).copy()
        out.append(RecordTrace(e.name, e.t, e.q, np.asarray(mq, dtype=np.float64), qs, held, var))
    return out


@dataclass(frozen=True, eq=False)
class SpatialFit:
    """What :func:`fit_spatial` found.

    Attributes
    ----------
    result : SpatialFitResult
        The identification (:mod:`sysid.identify.spatial_fit`) on the in-sample part.
    prior : SpatialArmParams
        The arm it started from (geometry, masses, gravity, chambers).
    plan : HoldoutPlan
        What was held out.
    in_sample, held_out : SpatialScore
        Scores of the fitted arm on the in-sample and the held-out samples (``held_out`` None when
        nothing was held out).
    traces : tuple of RecordTrace
        Every record with its simulation (for figures).
    model_mismatch : bool
        The identification's diagnosis or a held-out RMSE too far above the in-sample one.
    mismatch_reasons : tuple of str
    held_out_check : dict or None
        :func:`sysid.identify.mismatch.held_out_check` on the RMSE against the measured ``q``.
    seconds : float
        Wall time of the identification.
    """

    result: Any
    prior: SpatialArmParams
    plan: HoldoutPlan
    in_sample: SpatialScore
    held_out: SpatialScore | None
    traces: tuple[RecordTrace, ...]
    model_mismatch: bool
    mismatch_reasons: tuple[str, ...]
    held_out_check: dict[str, Any] | None = None
    seconds: float = 0.0

    @property
    def params(self) -> SpatialArmParams:
        """The fitted arm."""
        return self.result.params


def fit_spatial(data: ExperimentSet, prior: SpatialArmParams, *, holdout: Any = "auto", settings: Any = None,
                progress: Progress | None = None) -> SpatialFit:
    """Identify a spatial arm from loaded records, keeping a held-out part (see the module notes).

    Parameters
    ----------
    data
        From :func:`~sensing.pipeline.spatial_load.load_spatial_experiments`.
    prior
        From :func:`~sensing.pipeline.spatial_load.spatial_prior`.
    holdout
        ``"auto"``, ``"none"`` or a fraction (:func:`sensing.pipeline.settings.check_holdout_spec`).
    settings
        :class:`sysid.identify.spatial_fit.SpatialFitSettings` (default: its defaults).
    progress
        Called with one line per stage.

    Returns
    -------
    SpatialFit

    Raises
    ------
    ParameterError, NotIdentifiableError, DataError
        A prior of the wrong shape, too little excitation in the in-sample part, a held-out rule
        that finds nothing to hold out.
    """
    from sysid.identify.mismatch import held_out_check
    from sysid.identify.spatial_fit import identify_spatial_arm

    if data.settings.get("model") != "spatial":
        raise ParameterError("data: not loaded as a spatial arm; use load_spatial_experiments (manifest [arm] "
                             "model = \"spatial\")")
    mid = [e.name for e in data.experiments if e.source.get("initial_state") == "measured"]
    if mid:  # the spatial identification starts every record at rest under its first command
        say(progress, f"warning: {', '.join(mid)} start(s) after an occlusion split, mid-motion; the spatial fit "
                      "simulates every record from rest, so these pieces bias it: raise --max-bridge-s or drop them")
    plan = plan_holdout(data.experiments, data.commands, holdout)
    say(progress, f"fit: {plan.note}")
    fit_exps, _, _ = fit_part(data.with_measured_q(), data.commands, plan)
    t0 = time.perf_counter()
    res = identify_spatial_arm(fit_exps, prior, settings=settings, progress=lambda m: say(progress, f"fit: {m}"))
    seconds = time.perf_counter() - t0
    say(progress, "fit: scoring the fitted arm on every record (held-out and in-sample parts apart)")
    traces = _traces(res.params, data, plan)
    ins = score_traces(traces, "in-sample", held_out=False)
    if ins is None:
        raise DataError("the in-sample part has fewer than 2 samples; hold out less (--holdout) or give more records")
    out = score_traces(traces, "held-out", held_out=True) if not plan.empty else None
    reasons = list(res.mismatch_reasons) if res.mismatch else []
    check = None
    if out is not None:
        check = held_out_check(ins.rmse_vs_measured_m, out.rmse_vs_measured_m)
        if not check["passes"]:
            worst = int(np.nanargmax(check["ratio"]))
            reasons.append(f"the held-out RMSE of {coordinate_names(prior.n_segments)[worst]} is "
                           f"{check['ratio'][worst]:.2f} times the in-sample one (allowed "
                           f"{check['ratio_max_allowed']:g}): the model does not carry over to data it did not see")
        say(progress, f"fit: held-out fit {np.round(out.fit_percent, 2).tolist()} % per coordinate (in-sample "
                      f"{np.round(ins.fit_percent, 2).tolist()} %), against the smoothed q")
    return SpatialFit(result=res, prior=prior, plan=plan, in_sample=ins, held_out=out, traces=tuple(traces),
                      model_mismatch=bool(res.mismatch or (check is not None and not check["passes"])),
                      mismatch_reasons=tuple(reasons), held_out_check=check, seconds=seconds)


def validate_spatial(params: SpatialArmParams, data: ExperimentSet, basis: str = "held-out"
                     ) -> tuple[SpatialScore, list[RecordTrace]]:
    """Simulate ``params`` on every record of ``data`` and score it there (every sample).

    Parameters
    ----------
    params
        The arm (a spatial ``params.toml``).
    data
        Records loaded with :func:`~sensing.pipeline.spatial_load.load_spatial_experiments`.
    basis
        What the records are to the fit that made ``params`` (:func:`sensing.pipeline.holdout.validation_basis`):
        the score's label.

    Returns
    -------
    score : SpatialScore
    traces : list of RecordTrace
        Every sample marked as scored (``held_out`` true throughout: the figures label them with ``basis``).
    """
    if data.n_segments != params.n_q or data.n_actuators != params.n_actuators:
        raise DataError(f"the records have {data.n_segments} coordinates and {data.n_actuators} commands, the arm "
                        f"{params.n_q} and {params.n_actuators}; validate records of this arm with its manifest")
    traces = [RecordTrace(tr.name, tr.t, tr.q_smoothed, tr.q_measured, tr.q_sim, np.ones(tr.t.size, bool),
                          tr.measurement_var) for tr in _traces(params, data, None)]
    score = score_traces(traces, basis)
    if score is None:  # pragma: no cover - ExperimentSet has >= 2 samples per record
        raise DataError("no samples to validate on")
    if not math.isfinite(float(np.nanmax(score.fit_percent))):
        raise DataError("no coordinate moves in these records; validate on records with motion")
    return score, traces

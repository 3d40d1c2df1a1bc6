"""Identification of the arm from experiments: :func:`fit_arm` and its result :class:`ArmFit`.

Scale
-----
On a level plane step responses fix the ratios ``k/d`` and ``alpha/k`` sharply but the common
scale of stiffness, damping and gains only through the arm's small inertia
(:mod:`sysid.identify.identifiability`).  A recording with a known load (a ``[load.<name>]`` role in its
manifest: the force acts on ``segment`` at ``arc_length_m``) or a known stiffness
(``FitSettings.known_stiffness``) fixes it; with per-segment stiffness only a known load fixes
every segment's scale.  With a known load the result's diagnostics say
``scale_fixed_by_reference = true`` (``scale_reference`` names the load records) and the fit no
longer warns about the scale.  The load is simulated at its own channel's stamps
(``Experiment.f_ext_record``), so a load released between two frames is released when it was.

Actuator outputs
----------------
Where the manifest names every actuator's output (``[actuator_output.<j>]``: chamber pressure,
tendon force, servo position), :func:`fit_arm` fits each actuator's ``alpha/(gamma s + 1)^2`` from
command to output first and holds those ``gamma`` in the arm fit (``FitSettings.actuator_outputs``):
each segment's ``d/k`` then no longer trades off against its actuator's time constant.

The same models can come from an ``actuators.toml`` written by ``softarm fit-actuators``
(``fit_arm(..., actuators=read_actuators_toml(path, m))``, ``softarm fit --actuators FILE``): their
``gamma`` and each actuator's own dead time are held with their standard errors (intervals
``method = "held (given std)"``), however much the actuators' dead times differ.

Dead times
----------
Without held actuator models the dead times come from ``FitSettings.dead_time_grid``: one value
is a known delay for every actuator; more are searched, one dead time per actuator by default
(``share_dead_time = False``: a coordinate search on the grid from the best common dead time,
then each refined by output error) or one for all (``share_dead_time = True``).

Held-out part
-------------
By default (``FitSettings.holdout = "auto"``) a part of the records is kept out of the fit and
the model is scored there (:mod:`sensing.pipeline.holdout`): ``ArmFit.held_out`` and
``metrics.held_out_fit_percent`` beside the in-sample ``metrics.in_sample_fit_percent``.  A
held-out RMSE well above the in-sample one is one of the signs of model mismatch
(:mod:`sysid.identify.mismatch`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from sensing.pipeline.actuators import HeldActuators
from sensing.pipeline.holdout import add_held_out, fit_part, plan_holdout, score_held_out
from sensing.pipeline.load import ExperimentSet
from sensing.pipeline.settings import FitSettings, Progress, say
from sysid.errors import SoftarmError
from sysid.identify.experiment import Experiment
from sysid.model.params import ArmParams

if TYPE_CHECKING:  # pragma: no cover
    from sysid.identify.results import FitResult
    from sysid.identify.validation import ValidationReport

__all__ = [
    "ArmFit",
    "fit_arm",
]


@dataclass(frozen=True, eq=False)
class ArmFit:
    """An identification and what it is worth.

    Attributes
    ----------
    params : ArmParams
        The identified arm.
    result : FitResult
        Intervals, ratio intervals, diagnostics, metrics, landscape (:mod:`sysid.identify.results`).
    estimator : ArmIdentifier
        The fitted estimator (``cost_landscape_``, ``grid_point_``, ``refinements_``).
    fit_report : ValidationReport
        The identified model simulated on the in-sample part of the fit records (what the figures
        show; in-sample figures, not a validation: see ``held_out``).
    settings : FitSettings
    seconds : float
        Wall time of the fit [s].
    warnings : tuple of str
        Weakly identified scale, intervals whose linearisation failed, poorly determined ratios.
    actuators : ActuatorFit or None
        The fit from commands to the recorded actuator outputs, when it was made
        (``FitSettings.actuator_outputs``) or read from a file (``actuators_file``); its time
        constants are the arm's.
    actuators_file : HeldActuators or None
        The ``actuators.toml`` the time constants were held from (path and SHA-256), if any.
    held_out : HeldOutScore or None
        The model on the part of the records the fit did not see (``FitSettings.holdout``,
        :mod:`sensing.pipeline.holdout`): held-out fit % and RMSE; None when nothing was held out.
    fit_data : ExperimentSet or None
        The in-sample part of the records (what ``fit_report`` simulates), when the fit was given
        an :class:`~sensing.pipeline.load.ExperimentSet`.
    """

    params: ArmParams
    result: FitResult
    estimator: Any
    fit_report: ValidationReport
    settings: FitSettings
    seconds: float
    warnings: tuple[str, ...] = ()
    actuators: Any = None
    actuators_file: Any = None
    held_out: Any = None
    fit_data: Any = None


def _fit_warnings(result: FitResult, settings: FitSettings, data: ExperimentSet | None) -> list[str]:
    out = []
    d = result.diagnostics
    if d.get("scale_weakly_identified"):
        hw = d.get("scale_ci_relative_half_width")
        extra = f" (95 % interval about +-{100 * hw:.0f} %)" if isinstance(hw, (int, float)) and math.isfinite(hw) else ""
        out.append("the absolute scale of stiffness, damping and gains is weakly identified" + extra + "; the ratios "
                   "k/d and alpha/k are sharp; add a known-load recording or --known-stiffness to fix it")
    if not settings.share_stiffness and (data is None or data.n_known_load == 0) and settings.known_stiffness is None:
        out.append("per-segment stiffness without a known load: each segment's absolute scale rests on the inertia "
                   "alone; add a known-load recording")
    if d.get("model_mismatch"):
        out.append("model mismatch: " + "; ".join(d.get("model_mismatch_reasons", [])) + "; the intervals are not "
                   "to be trusted (interval_check.reliable = false): look for what the model lacks")
    chk = d.get("interval_check", {})
    bad = list(chk.get("unreliable", []) or [])
    if bad:
        out.append(f"the linearised intervals of {', '.join(bad[:8])}{' ...' if len(bad) > 8 else ''} do not "
                   "describe the cost well (curved or flat valley); treat them as rough or use --bootstrap")
    kd = result.ratio_intervals.get("stiffness_over_damping_per_s")
    if kd is not None:
        hw = np.asarray(kd.relative_half_width)
        wide = [i + 1 for i, h in enumerate(hw) if math.isfinite(h) and h > 0.10]
        if wide and not (settings.share_stiffness and settings.share_damping):
            out.append(f"k/d of segment(s) {wide} is poorly determined (95 % interval wider than +-10 %): each "
                       "segment's d/k trades off against its actuator time constant; add a known load held ~10 s "
                       "and then released (--known-load), a record with more command changes (random "
                       "steps), or --share-gamma for identical actuators")
    return out


def _swap_check(est: Any, guess: ArmParams, settings: FitSettings, exps: list[Experiment], cmds: Any,
                progress: Progress | None) -> tuple[Any, FitResult]:
    """Refine once more from the start with each segment's ``d/k`` and actuator ``gamma`` exchanged.

    Applies to one torque per segment (actuator ``j`` drives segment ``j``).  Returns the
    estimator and result with the lower output error; the result keeps the grid's landscape and
    records the check in ``diagnostics["swap_check"]``.
    """
    from sysid.identify.arm import ArmIdentifier

    p, res = est.params_, est.result_
    if p.actuation.kind != "segment_torque" or p.n_actuators != p.n_segments or "output_rms_rad" not in res.metrics:
        return est, res
    tau = np.asarray(p.damping / p.stiffness, dtype=np.float64)
    start = np.full(p.n_actuators, float(np.median(tau))) if settings.share_gamma else tau
    hi = 1.5 * max(float(np.max(settings.gamma_grid)), float(np.max(start))) + 1e-3
    say(progress, f"fit: swap check, refining from gamma = d/k = {np.round(start, 3).tolist()} s")
    alt = ArmIdentifier(
        guess, gamma_grid=start[:, None] if not settings.share_gamma else start[:1],
        dead_time_grid=np.asarray(settings.dead_time_grid), share_stiffness=settings.share_stiffness,
        share_damping=settings.share_damping, share_gamma=settings.share_gamma,
        share_dead_time=settings.share_dead_time, n_refine=1, scale_reference=settings.scale_reference(),
        initial_state=settings.initial_state, gamma_bounds=(0.0, hi), max_nfev=settings.max_nfev,
        n_workers=settings.n_workers, n_bootstrap=settings.n_bootstrap, level=settings.level,
        random_state=settings.seed, keep_landscape=False,
        progress=None if progress is None else (lambda msg: progress(f"fit: swap check: {msg}")),
    )
    try:
        alt.fit(exps, commands=cmds)
    except SoftarmError as err:  # e.g. a positivity failure at that start: keep the grid's answer
        info = {"start_gamma_s": start.tolist(), "kept": "grid", "failed": str(err)}
        return est, replace(res, diagnostics={**res.diagnostics, "swap_check": info})
    a, b = float(res.metrics["output_rms_rad"]), float(alt.result_.metrics["output_rms_rad"])
    better = b < a * (1.0 - 1e-9)
    info = {"start_gamma_s": start.tolist(), "output_rms_rad_grid_start": a, "output_rms_rad_swapped_start": b,
            "kept": "swapped" if better else "grid"}
    say(progress, f"fit: swap check: output RMS {1e3 * a:.4f} mrad (grid start) vs {1e3 * b:.4f} mrad (swapped): "
                   f"keeping the {'swapped' if better else 'grid'} start's result")
    if not better:
        return est, replace(res, diagnostics={**res.diagnostics, "swap_check": info})
    new = replace(alt.result_, landscape=res.landscape, settings=res.settings,
                  diagnostics={**alt.result_.diagnostics, "swap_check": info})
    alt.result_ = new
    alt.cost_landscape_, alt.landscape_axes_ = est.cost_landscape_, est.landscape_axes_
    alt.grid_point_ = est.grid_point_
    return alt, new


def fit_arm(
    data: ExperimentSet | Sequence[Experiment],
    guess: ArmParams,
    settings: FitSettings | None = None,
    *,
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    progress: Progress | None = None,
    actuators: Any = None,
) -> ArmFit:
    """Identify stiffness, damping, actuator gains and time constants from experiments.

    Parameters
    ----------
    data
        An :class:`~sensing.pipeline.load.ExperimentSet` (from :func:`~sensing.pipeline.load.load_experiments`) or plain experiments (then
        ``commands`` may give their command records).
    guess
        The non-identified part of the arm (:func:`~sensing.pipeline.load.arm_guess`).
    settings
        :class:`~sensing.pipeline.settings.FitSettings` (default: 001's procedure, shared stiffness and damping).
    progress
        Called with one line per stage (grid, each refinement, intervals, swap check) and, while a
        refinement runs, every 5 s with its simulation count and output RMS.
    actuators
        Actuator models known from elsewhere: a :class:`~sensing.pipeline.actuators.HeldActuators`
        (:func:`~sensing.pipeline.actuators.read_actuators_toml`) or an
        :class:`~sysid.identify.actuator.ActuatorFit`, one per actuator.  Their ``gamma`` and each
        actuator's own dead time are held (with their standard errors) instead of searched
        (``settings.dead_time_grid`` is then not used; a note says so when it has several values).
        The data's own actuator outputs are then not fitted.

    Returns
    -------
    ArmFit

    Raises
    ------
    NotIdentifiableError
        The data cannot identify the asked parameters (no excitation, an actuator never commanded,
        a segment that never moves, ...); one line saying what would fix it.
    """
    from sysid.identify.validation import validate

    settings = settings or FitSettings()
    if isinstance(data, ExperimentSet):
        exps = list(data.with_measured_q()) if settings.q_source == "measured" else list(data.experiments)
        cmds = list(data.commands)
        dset: ExperimentSet | None = data
    else:
        exps = list(data)
        cmds = list(commands) if commands is not None else None
        dset = None
    plan = plan_holdout(exps, cmds, settings.holdout)
    say(progress, f"fit: {plan.note}")
    all_exps, all_cmds = exps, cmds
    if not plan.empty:
        exps, cmds, dset = fit_part(exps, cmds, plan, dset)
    m = guess.n_actuators
    t0 = time.perf_counter()
    held_file = actuators if isinstance(actuators, HeldActuators) else None
    held_notes: list[str] = []
    dead: np.ndarray | None = None
    dead_std: np.ndarray | None = None
    if actuators is not None:
        act = held_file.fit if held_file is not None else actuators
        held_notes, dead, dead_std = _hold_actuators(act, held_file, guess, settings, progress)
    else:
        act = _actuator_fit(dset, settings, progress) if dset is not None else None
    est = settings.identifier(guess, progress=None if progress is None else (lambda msg: progress(f"fit: {msg}")),
                              fixed_gamma=None if act is None else act.gamma,
                              gamma_std=None if act is None else act.gamma_std,
                              fixed_dead_time=dead, dead_time_std=dead_std)
    dur = sum(e.duration for e in exps)
    if act is None:
        say(progress, f"fit: {len(exps)} experiment(s), {dur:.1f} s; grid of {settings.grid_points(m):,} actuator "
                       f"time-constant points, then output-error refinement from the best {settings.n_refine}")
    else:
        say(progress, f"fit: {len(exps)} experiment(s), {dur:.1f} s; time constants held at the actuator fit's, "
                       f"then output-error refinement")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        est.fit(exps, commands=cmds)
        res = est.result_
        say(progress, f"fit: grid search and refinement done in {time.perf_counter() - t0:.1f} s "
                       f"({res.landscape.n_points:,} grid points in {res.landscape.seconds:.2f} s, "
                       f"{sum(r['nfev'] for r in est.refinements_)} refinement steps)")
        if settings.swap_check and act is None:  # with gamma known there is nothing to swap
            est, res = _swap_check(est, guess, settings, exps, cmds, progress)
    res = _load_fixes_scale(res, dset)
    est.result_ = res
    seconds = time.perf_counter() - t0
    say(progress, f"fit: done in {seconds:.1f} s")
    rep = validate(est.params_, exps, commands=cmds, initial_state=settings.initial_state)
    held = score_held_out(est.params_, all_exps, all_cmds, plan, settings.initial_state)
    res = est.result_ = add_held_out(res, plan, held, rep, progress)
    warn = held_notes + _fit_warnings(res, settings, dset)
    for w in warn:
        say(progress, f"note: {w}")
    return ArmFit(params=est.params_, result=res, estimator=est, fit_report=rep, settings=settings,
                  seconds=seconds, warnings=tuple(warn), actuators=act, actuators_file=held_file, held_out=held,
                  fit_data=dset)


def _hold_actuators(act: Any, held_file: Any, guess: ArmParams, settings: FitSettings,
                    progress: Progress | None) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """Check actuator models given to :func:`fit_arm` against the arm.

    Returns
    -------
    notes : list of str
        What the report should say (a dead-time grid that is not searched).
    dead_time : (m,) [s]
        Each actuator's dead time, to hold.
    dead_time_std : (m,) [s] or None
        Their standard errors (NaN where unknown).
    """
    from sysid.errors import DataError

    where = f"actuators file {held_file.path}" if held_file is not None else "actuators"
    m = guess.n_actuators
    gamma = np.atleast_1d(np.asarray(act.gamma, dtype=np.float64))
    if gamma.shape != (m,):
        raise DataError(f"{where}: {gamma.size} actuator(s), the arm has {m}; give the actuator models of this "
                        "arm's actuators")
    dead = np.atleast_1d(np.asarray(act.dead_time, dtype=np.float64))
    if dead.shape != (m,) or not np.all(np.isfinite(dead)) or np.any(dead < 0):
        raise DataError(f"{where}: expected one dead time >= 0 [s] per actuator ({m}), got "
                        f"{np.round(dead, 4).tolist()}; refit the actuators with softarm fit-actuators")
    std = None if act.dead_time_std is None else np.asarray(act.dead_time_std, dtype=np.float64).reshape(m)
    say(progress, f"fit: time constants held at {where}'s: gamma = {np.round(gamma, 4).tolist()} s; each actuator's "
                   f"dead time too: {np.round(dead, 4).tolist()} s")
    notes = []
    if len(settings.dead_time_grid) > 1:
        notes.append(f"{where}: each actuator's dead time is held as given ({np.round(dead, 4).tolist()} s); "
                     f"dead_time_grid ({list(settings.dead_time_grid)} s) is not searched")
    return notes, dead, std


def _load_fixes_scale(res: FitResult, data: ExperimentSet | None) -> FitResult:
    """With a known load in the data, the load is the scale reference: record it so.

    A known force enters the equations as ``J^T f`` with no unknown factor, so it pins the common
    scale of stiffness, damping and gains the way a known stiffness does.  The scale's interval
    from the Jacobian stays in the diagnostics (``scale_ci_relative_half_width``); only the
    "weakly identified" flag, a comparison with the much sharper ratios, no longer applies.
    """
    if data is None or data.n_known_load == 0:
        return res
    names = sorted({str(e.source.get("load", "")) for e in data.experiments if e.f_ext is not None} - {""})
    diag = {**res.diagnostics, "scale_fixed_by_reference": True, "scale_weakly_identified": False,
            "scale_reference": f"known load ({data.n_known_load} record(s): {', '.join(names)})"}
    return replace(res, diagnostics=diag)


def _actuator_fit(data: ExperimentSet, settings: FitSettings, progress: Progress | None) -> Any:
    """The command-to-output fit of every actuator, when ``settings`` and the data allow it."""
    if settings.actuator_outputs == "off" or not data.actuator_outputs:
        return None
    from sysid.identify.actuator import fit_actuator_records

    have = data.actuators_with_outputs
    if len(have) < data.n_actuators:
        missing = sorted(set(range(data.n_actuators)) - set(have))
        say(progress, f"note: actuator outputs recorded for actuator(s) {[j + 1 for j in have]} only (not "
                       f"{[j + 1 for j in missing]}): the time constants are fitted with the arm instead")
        return None
    recs = data.actuator_records()
    act = fit_actuator_records(recs, dead_time_grid=np.asarray(settings.dead_time_grid), offset=True)
    say(progress, f"fit: actuators from their recorded outputs ({len(recs)} record(s)): gamma = "
                   f"{np.round(act.gamma, 4).tolist()} s, in-sample output fit {np.round(act.fit_percent, 2).tolist()} %")
    return act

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
``gamma`` are held with their standard errors, and so is the dead time where the file's agree
(the arm fit can hold one dead time for all actuators, not one each: :data:`DEAD_TIME_AGREE_S`).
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
    "DEAD_TIME_AGREE_S",
    "fit_arm",
]

DEAD_TIME_AGREE_S = 2e-3
"""[s] Held actuator dead times that differ by no more than this (or than twice their 95 % half-width)
are held in the arm fit as their mean: a fifth of a 100-Hz mocap frame, not visible in ``q``."""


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
        The identified model simulated on the fit records (what the figures show; not a
        validation: use held-out records for that).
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
        :class:`~sysid.identify.actuator.ActuatorFit`, one per actuator.  Their ``gamma`` are held
        (with their standard errors) instead of searched, and their dead time too where the
        actuators' agree within :data:`DEAD_TIME_AGREE_S` (or twice their 95 % half-width): the
        arm fit can hold one dead time for all actuators, not one each; otherwise a note says so and the dead
        times come from ``settings.dead_time_grid``.  The data's own actuator outputs are then not
        fitted.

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
    m = guess.n_actuators
    t0 = time.perf_counter()
    held_file = actuators if isinstance(actuators, HeldActuators) else None
    held_notes: list[str] = []
    if actuators is not None:
        act = held_file.fit if held_file is not None else actuators
        settings, held_notes = _hold_actuators(act, held_file, guess, settings, progress)
    else:
        act = _actuator_fit(dset, settings, progress) if dset is not None else None
    est = settings.identifier(guess, progress=None if progress is None else (lambda msg: progress(f"fit: {msg}")),
                              fixed_gamma=None if act is None else act.gamma,
                              gamma_std=None if act is None else act.gamma_std)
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
    warn = held_notes + _fit_warnings(res, settings, dset)
    for w in warn:
        say(progress, f"note: {w}")
    return ArmFit(params=est.params_, result=res, estimator=est, fit_report=rep, settings=settings,
                  seconds=seconds, warnings=tuple(warn), actuators=act, actuators_file=held_file)


def _hold_actuators(act: Any, held_file: Any, guess: ArmParams, settings: FitSettings,
                    progress: Progress | None) -> tuple[FitSettings, list[str]]:
    """Check actuator models given to :func:`fit_arm` against the arm; settings with their dead time held."""
    from sysid.errors import DataError

    where = f"actuators file {held_file.path}" if held_file is not None else "actuators"
    m = guess.n_actuators
    gamma = np.atleast_1d(np.asarray(act.gamma, dtype=np.float64))
    if gamma.shape != (m,):
        raise DataError(f"{where}: {gamma.size} actuator(s), the arm has {m}; give the actuator models of this "
                        "arm's actuators")
    dead = np.atleast_1d(np.asarray(act.dead_time, dtype=np.float64))
    std = np.asarray(act.dead_time_std if act.dead_time_std is not None else np.full(m, np.nan), dtype=np.float64)
    half = 1.96 * float(np.nanmax(std)) if np.isfinite(std).any() else 0.0
    spread = float(dead.max() - dead.min())
    say(progress, f"fit: time constants held at {where}'s: gamma = {np.round(gamma, 4).tolist()} s")
    if spread <= max(DEAD_TIME_AGREE_S, 2.0 * half):
        tau = float(dead.mean())
        say(progress, f"fit: dead time held at {tau:.4f} s (the mean of {np.round(dead, 4).tolist()} s)")
        return replace(settings, dead_time_grid=(tau,)), []
    note = (f"{where}: the actuators' dead times differ ({np.round(dead, 4).tolist()} s) and the arm fit holds one "
            f"for all actuators only; only gamma is held, the dead time comes from dead_time_grid "
            f"({list(settings.dead_time_grid)} s)")
    return settings, [note]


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
                   f"{np.round(act.gamma, 4).tolist()} s, output fit {np.round(act.fit_percent, 2).tolist()} %")
    return act

"""Held-out data for ``softarm fit``: what the fit does not see, and how the model scores there.

Every fit % that ``softarm fit`` reports is either *in-sample* (on the data the parameters were
fitted to: optimistic, it rewards fitting the noise) or *held-out* (on data the fit never saw).
By default (``FitSettings.holdout = "auto"``) the fit keeps a part of the records out:

* Records are grouped by kind: **known load** (a ``[load.<name>]`` role: never held out, it
  carries the absolute scale), **still** (constant commands, no load: nothing to predict, never
  held out), **step** (every command change at one instant) and **varied** (changes at several
  instants: random steps, staircases).
* In a kind with at least :data:`MIN_RECORDS_FOR_WHOLE` records, the one with the least excitation
  (the smallest sum of squared command ranges) is held out **whole**: a step's information grows
  with its amplitude squared, so holding out 001's 300-tick step keeps (600^2 + 900^2) /
  (300^2 + 600^2 + 900^2) = 93 % of what the three steps tell the fit, and the held-out record is a
  whole response the model must predict from rest.
* In a kind with fewer records, each record whose last :data:`TAIL_FRACTION` (30 %) holds a
  command change (in the first three quarters of that tail, so that the response to it is
  scored) keeps that tail out; the model is simulated over the whole record and scored on the
  tail.  A step record's tail is its settled part, with no dynamics to predict (its fit % there
  would compare noise with noise), so a single or a pair of step records is not cut.
* When nothing qualifies, nothing is held out and a note says so: the fit % are then in-sample
  only; validate on another record (``softarm validate``).

``holdout = FRACTION`` (``softarm fit --holdout 0.3``) holds out the last ``FRACTION`` of every
record with a command change there (no whole records), and is refused when no record has one;
``holdout = "none"`` (``--no-holdout``) fits everything.

The held-out score compares the simulation with the same ``q`` the fit uses
(``FitSettings.q_source``: the configuration measured at each frame by default), so that the
held-out and in-sample RMSE compare like with like (:func:`sysid.identify.mismatch.held_out_check`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sensing.pipeline.load import ExperimentSet
from sensing.pipeline.settings import Progress, check_holdout_spec, say
from sysid.errors import DataError
from sysid.identify.experiment import Experiment
from sysid.identify.results import FitResult
from sysid.model.params import ArmParams

__all__ = [
    "HeldOutScore",
    "HoldoutPlan",
    "MIN_RECORDS_FOR_WHOLE",
    "TAIL_FRACTION",
    "add_held_out",
    "fit_part",
    "plan_holdout",
    "record_kind",
    "score_held_out",
    "validation_basis",
]

#: Fraction of a record's duration held out at its end when no whole record is (``"auto"``).
TAIL_FRACTION = 0.3
#: Records of one kind needed before one of them is held out whole (two stay for the fit).
MIN_RECORDS_FOR_WHOLE = 3
_MIN_FIT_S = 1.0  # [s] a cut record keeps at least this much for the fit
_MIN_TAIL_SAMPLES = 10


def _change_times(e: Experiment, cmd: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Times [s] at which some command changes, inside the experiment's span."""
    t_u, u = cmd if cmd is not None else (e.t, e.u)
    t_u, u = np.asarray(t_u, dtype=np.float64), np.asarray(u, dtype=np.float64)
    idx = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1)) + 1
    t = t_u[idx]
    return np.unique(t[(t > e.t[0]) & (t < e.t[-1])])


def record_kind(e: Experiment, cmd: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """``"known load"``, ``"still"``, ``"step"`` (one change instant) or ``"varied"`` (see the module notes)."""
    if e.f_ext is not None and np.any(e.f_ext != 0):
        return "known load"
    n = _change_times(e, cmd).size
    return "still" if n == 0 else ("step" if n == 1 else "varied")


@dataclass(frozen=True)
class HoldoutPlan:
    """Which experiments are held out whole, and from when the others are held out.

    Attributes
    ----------
    whole : tuple of int
        Indices of the experiments held out whole.
    split_s : tuple of float or None
        Per experiment, the time [s, on its clock] from which it is held out; None: not cut.
    rule : str
        ``"auto"``, ``"none"`` or ``"fraction 0.3"``.
    note : str
        One line saying what was held out (or why nothing was).
    names : tuple of str
        The experiments' names.
    files : tuple of str
        The file each experiment came from (``source["file"]``; ``""`` when unknown).
    """

    whole: tuple[int, ...]
    split_s: tuple[float | None, ...]
    rule: str
    note: str
    names: tuple[str, ...] = ()
    files: tuple[str, ...] = ()

    @property
    def empty(self) -> bool:
        """Nothing held out."""
        return not self.whole and all(s is None for s in self.split_s)

    def to_dict(self) -> dict[str, Any]:
        """Plain values for params.toml and the report (``fitted_files``: files the fit saw a part of)."""
        def name(i: int) -> str:
            return self.names[i] if self.names else str(i)

        def file(i: int) -> dict[str, str]:
            return {"file": self.files[i]} if self.files and self.files[i] else {}

        parts = [{"record": name(i), "whole": True, **file(i)} for i in self.whole]
        parts += [{"record": name(i), "whole": False, "from_s": float(s), **file(i)}
                  for i, s in enumerate(self.split_s) if s is not None]
        fitted = sorted({self.files[i] for i in range(len(self.split_s)) if i not in self.whole and self.files
                         and self.files[i]})
        return {"rule": self.rule, "note": self.note, "parts": parts, "fitted_files": fitted}


def plan_holdout(experiments: Sequence[Experiment], commands: Sequence[Any] | None, spec: Any) -> HoldoutPlan:
    """Choose the held-out part of ``experiments`` by the rule ``spec`` (see the module notes).

    Parameters
    ----------
    experiments
        The records the fit was given.
    commands
        Their command records ``(t_u, u)`` (or None each / None: the experiments' own ``u``).
    spec
        ``"auto"``, ``"none"`` or a fraction (:func:`check_holdout_spec`).

    Raises
    ------
    DataError
        A fraction was asked for but no record has a command change in its held-out tail.
    """
    spec = check_holdout_spec(spec)
    exps = list(experiments)
    cmds = list(commands) if commands is not None else [None] * len(exps)
    names = tuple(e.name for e in exps)
    files = tuple(str(e.source.get("file", "") or "") for e in exps)
    none = (None,) * len(exps)
    if spec == "none":
        return HoldoutPlan((), none, "none", "nothing held out (holdout = none): every fit % is in-sample", names,
                           files)
    kinds = [record_kind(e, c) for e, c in zip(exps, cmds)]
    fraction = TAIL_FRACTION if spec == "auto" else float(spec)
    whole: list[int] = []
    tail_kinds = {"step", "varied"}
    if spec == "auto":
        tail_kinds = set()
        for kind in ("step", "varied"):
            idx = [i for i, k in enumerate(kinds) if k == kind]
            if len(idx) >= MIN_RECORDS_FOR_WHOLE:
                energy = [float(np.sum(np.ptp(exps[i].u, axis=0) ** 2)) for i in idx]
                whole.append(idx[int(np.argmin(energy))])
            elif idx:
                tail_kinds.add(kind)
    split: list[float | None] = []
    for i, (e, c, k) in enumerate(zip(exps, cmds, kinds)):
        s = None
        if i not in whole and k in tail_kinds:
            t_split = float(e.t[0] + (1.0 - fraction) * e.duration)
            changes = _change_times(e, c)
            scored = changes[(changes >= t_split) & (changes <= t_split + 0.75 * (e.t[-1] - t_split))]
            if scored.size and t_split - e.t[0] >= _MIN_FIT_S and np.sum(e.t >= t_split) >= _MIN_TAIL_SAMPLES:
                s = t_split
        split.append(s)
    parts = [f"{names[i]} (whole)" for i in whole] + [f"{names[i]} after {s:.2f} s" for i, s in enumerate(split)
                                                       if s is not None]
    rule = "auto" if spec == "auto" else f"fraction {fraction:g}"
    if parts:
        note = f"held out ({rule}): " + ", ".join(parts)
    elif spec == "auto":
        note = ("nothing held out: fewer than three step records of one kind and no record with a command change "
                f"in its last {100 * TAIL_FRACTION:.0f} %; every fit % is in-sample (validate on another record)")
    else:
        raise DataError(f"--holdout {fraction:g}: no record has a command change in its last {100 * fraction:.0f} % "
                        "(step records settle there, so a held-out tail would show no dynamics); give a larger "
                        "fraction, --holdout auto (a whole record with three or more step records) or --no-holdout")
    return HoldoutPlan(tuple(whole), tuple(split), rule, note, names, files)


def _cut_command(cmd: Any, t_end: float) -> Any:
    if cmd is None:
        return None
    t_u, u = np.asarray(cmd[0]), np.asarray(cmd[1])
    keep = t_u <= t_end + 1e-12
    keep[0] = True
    return t_u[keep], u[keep]


def fit_part(experiments: Sequence[Experiment], commands: Sequence[Any] | None, plan: HoldoutPlan,
             data: ExperimentSet | None = None) -> tuple[list[Experiment], list[Any] | None, ExperimentSet | None]:
    """The in-sample part: experiments, their commands and (when given) the :class:`ExperimentSet`.

    Whole held-out records are left out, cut ones end before their ``split_s``; the set's
    measured ``q``, commands and actuator outputs are cut alike (so that the actuator fit does not
    see the held-out part either).
    """
    exps = list(experiments)
    cmds = list(commands) if commands is not None else None
    keep = [i for i in range(len(exps)) if i not in plan.whole]
    out_e: list[Experiment] = []
    out_c: list[Any] = []
    for i in keep:
        s = plan.split_s[i]
        e = exps[i] if s is None else exps[i].slice(-math.inf, s)
        out_e.append(e)
        out_c.append(None if cmds is None else (cmds[i] if s is None else _cut_command(cmds[i], float(e.t[-1]))))
    sub = None
    if data is not None:
        sub_e, sub_c, sub_q, sub_a = [], [], [], []
        outs = list(data.actuator_outputs) or [None] * len(data)
        for i in keep:
            s, e = plan.split_s[i], data.experiments[i]
            if s is None:
                sub_e.append(e)
                sub_c.append(data.commands[i])
                sub_q.append(data.measured_q[i])
                sub_a.append(outs[i])
                continue
            m = e.t < s
            cut = e.slice(-math.inf, s)
            sub_e.append(cut)
            sub_c.append(_cut_command(data.commands[i], float(cut.t[-1])))
            sub_q.append(np.asarray(data.measured_q[i])[m])
            a = outs[i]
            sub_a.append(None if a is None else (a[0][a[0] <= cut.t[-1]], a[1][a[0] <= cut.t[-1]]))
        srcs = tuple(data.sources[i] for i in keep) if data.sources else ()
        sub = replace(data, experiments=tuple(sub_e), commands=tuple(sub_c), measured_q=tuple(sub_q),
                      sources=srcs, actuator_outputs=tuple(sub_a) if data.actuator_outputs else ())
    return out_e, (out_c if cmds is not None else None), sub


@dataclass(frozen=True, eq=False)
class HeldOutScore:
    """How the fitted model does on the held-out part.

    Attributes
    ----------
    rmse : (n,) [rad]
        Per segment, all held-out samples pooled.
    fit_percent : (n,) [%]
        ``100 (1 - ||y - y_hat|| / ||y - mean y||)`` over the held-out samples (held-out fit %).
    n_samples : int
    per_record : list of dict
        ``record``, ``whole``, ``from_s``, ``rmse_rad``, ``fit_percent`` per held-out part.
    plan : HoldoutPlan
    noise_ceiling_fit_percent : (n,) [%] or None
        The fit % a perfect model would score there, ``100 (1 - sigma / std(y))`` with ``sigma`` the
        measurement noise the records carry (``source["measurement_var"]``): measured ``q`` is
        noisy, so a fit % far below 100 can still be at this ceiling.
    parts : tuple of (Experiment, (N, n) array)
        Each held-out part and the model's ``q`` there (for figures; not in :meth:`to_dict`).
    """

    rmse: np.ndarray
    fit_percent: np.ndarray
    n_samples: int
    per_record: list[dict[str, Any]]
    plan: HoldoutPlan
    noise_ceiling_fit_percent: np.ndarray | None = None
    parts: tuple[tuple[Experiment, np.ndarray], ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (parts left out)."""
        ceil = None if self.noise_ceiling_fit_percent is None else self.noise_ceiling_fit_percent.tolist()
        return {"held_out_rmse_rad": self.rmse.tolist(), "held_out_fit_percent": self.fit_percent.tolist(),
                "held_out_noise_ceiling_fit_percent": ceil, "held_out_samples": self.n_samples,
                "per_record": [dict(d) for d in self.per_record], **self.plan.to_dict()}


def score_held_out(params: ArmParams, experiments: Sequence[Experiment], commands: Sequence[Any] | None,
                   plan: HoldoutPlan, initial_state: str = "rest") -> HeldOutScore | None:
    """Simulate ``params`` over every record with a held-out part and score it there (None: nothing held out).

    Cut records are simulated from their start (as the fit simulates them) and scored after
    ``split_s`` only; whole ones are scored entirely.  ``experiments`` carry the ``q`` the fit used.
    """
    from sysid.identify.output_error import simulate_experiments
    from sysid.identify.validation import fit_percent

    if plan.empty:
        return None
    exps = list(experiments)
    cmds = list(commands) if commands is not None else [None] * len(exps)
    idx = list(plan.whole) + [i for i, s in enumerate(plan.split_s) if s is not None]
    sims = simulate_experiments(params, [exps[i] for i in idx], [cmds[i] for i in idx], initial_state)
    parts, per = [], []
    for i, q_sim in zip(idx, sims):
        e = exps[i]
        s = plan.split_s[i] if i not in plan.whole else None
        m = np.ones(e.n_samples, bool) if s is None else e.t >= s
        part = e if s is None else e.slice(s, math.inf)
        pred = np.asarray(q_sim)[m]
        parts.append((part, pred))
        r = part.q - pred
        per.append({"record": e.name, "whole": s is None, "from_s": None if s is None else float(s),
                    "rmse_rad": np.sqrt(np.mean(r**2, axis=0)).tolist(),
                    "fit_percent": fit_percent(part.q, pred).tolist()})
    y = np.concatenate([p.q for p, _ in parts])
    yh = np.concatenate([q for _, q in parts])
    if y.shape[0] < 2:
        raise DataError("the held-out part has fewer than 2 samples; give a larger --holdout or --no-holdout")
    from sysid.identify.mismatch import noise_variances

    nv = noise_variances([p for p, _ in parts])
    ceiling = None
    if nv is not None:
        var = sum(p.n_samples * v for (p, _), v in zip(parts, nv)) / y.shape[0]
        sd = np.std(y, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ceiling = np.where(sd > 0, 100.0 * (1.0 - np.sqrt(var) / np.where(sd > 0, sd, 1.0)), np.nan)
    return HeldOutScore(rmse=np.sqrt(np.mean((y - yh) ** 2, axis=0)), fit_percent=fit_percent(y, yh),
                        n_samples=int(y.shape[0]), per_record=per, plan=plan, noise_ceiling_fit_percent=ceiling,
                        parts=tuple(parts))


def validation_basis(fit_extra: dict[str, Any], input_sha256: Sequence[str]) -> str:
    """Whether a validation on files with these SHA-256 is ``"held-out"``, ``"in-sample"`` or ``"partly in-sample"``.

    ``fit_extra`` is the ``extra`` of :func:`sysid.identify.results.read_params_toml`.  A file that
    was an input of the fit (``[provenance] input_sha256``) is in-sample unless it was held out
    whole and the fit saw no part of it (``[metrics.holdout]`` ``parts`` and ``fitted_files``);
    any other file is held-out.
    """
    prov = fit_extra.get("provenance", {}) or {}
    seen = dict(zip(prov.get("input_sha256", []), (str(Path(f)) for f in prov.get("input_files", []))))
    hold = (fit_extra.get("metrics", {}) or {}).get("holdout")
    hold = hold if isinstance(hold, dict) else {}
    parts = hold.get("parts", [])
    parts = list(parts.values()) if isinstance(parts, dict) else list(parts)  # TOML keeps lists of tables as "0", "1"

    def paths(names: Any) -> set[str]:  # a session "a.mcap+b.c3d" is its files
        return {str(Path(p)) for f in names for p in str(f).split("+") if p}

    fitted = paths(hold.get("fitted_files", []))
    whole = paths(p.get("file", "") for p in parts if isinstance(p, dict) and p.get("whole")) - fitted
    basis = set()
    for sha in input_sha256:
        f = seen.get(sha)
        basis.add("held-out" if f is None or f in whole else "in-sample")
    if basis <= {"held-out"}:
        return "held-out"
    return "in-sample" if basis == {"in-sample"} else "partly in-sample"


def add_held_out(result: FitResult, plan: HoldoutPlan, score: HeldOutScore | None, in_sample: Any,
                 progress: Progress | None = None) -> FitResult:
    """``result`` with what was held out, the held-out score and its comparison with the in-sample fit.

    ``metrics`` get ``holdout`` (the plan and the score per part) and, when something was held
    out, ``held_out_fit_percent``, ``held_out_rmse_rad`` and ``held_out_samples``; the diagnosis
    of model mismatch gets the held-out/in-sample RMSE ratio
    (:func:`sysid.identify.mismatch.with_held_out`).

    Parameters
    ----------
    result
        The fit's result.
    plan, score
        :func:`plan_holdout`, :func:`score_held_out`.
    in_sample
        The :class:`~sysid.identify.validation.ValidationReport` of the in-sample part (``rmse``
        and ``fit_percent`` per segment).
    progress
        Gets one line with the held-out and in-sample fit %.
    """
    from sysid.identify.mismatch import held_out_check, with_held_out

    metrics = dict(result.metrics)
    hold = plan.to_dict()
    if score is not None:
        hold["per_record"] = [dict(d) for d in score.per_record]
        metrics.update(held_out_fit_percent=score.fit_percent.tolist(), held_out_rmse_rad=score.rmse.tolist(),
                       held_out_samples=score.n_samples)
        if score.noise_ceiling_fit_percent is not None:
            metrics["held_out_noise_ceiling_fit_percent"] = score.noise_ceiling_fit_percent.tolist()
        ceil = "" if score.noise_ceiling_fit_percent is None else (
            f"; the noise caps it at {np.round(score.noise_ceiling_fit_percent, 2).tolist()} %")
        say(progress, f"fit: held-out fit {np.round(score.fit_percent, 2).tolist()} % per segment (in-sample "
                      f"{np.round(in_sample.fit_percent, 2).tolist()} %{ceil}), held-out RMSE "
                      f"{np.round(1e3 * score.rmse, 3).tolist()} mrad (in-sample "
                      f"{np.round(1e3 * in_sample.rmse, 3).tolist()} mrad)")
    metrics["holdout"] = hold
    out = replace(result, metrics=metrics)
    if score is not None:
        out = with_held_out(out, held_out_check(in_sample.rmse, score.rmse))
    return out

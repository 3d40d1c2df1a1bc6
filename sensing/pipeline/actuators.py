"""Actuator-only identification from recordings: commands -> recorded actuator outputs.

:func:`load_actuator_data` reads each recording through its manifest (``[command.<j>]`` and
``[actuator_output.<j>]`` roles; no frames, segment lengths or arm needed),
:func:`fit_actuators_held_out` fits each actuator's ``alpha_j / (gamma_j s + 1)^2`` with a dead
time and an offset (:func:`sysid.identify.actuator.fit_actuator_records`) on the first part of
every record and scores the model on the rest (held-out), and :func:`write_actuator_outputs`
writes ``actuators.toml`` and a report.  :func:`read_actuators_toml` reads that file back as the
:class:`~sysid.identify.actuator.ActuatorFit` whose time constants (and dead time)
``softarm fit --actuators`` holds in the arm fit.

Held-out split: in each record the output samples before ``t0 + (1 - holdout_fraction) T`` are
fitted (in-sample); the model is then simulated over the whole record (the filter state at the
split comes from the command history, as it would on the robot) and compared with the samples
after it (held-out).

Nonlinear candidates (``models=``, :mod:`sysid.identify.actuator_models`: separate rise/fall
time constants, rate and range saturation, a Hammerstein input map, offsets per record for a
multi-turn servo) are fitted on the same part and scored on the same held-out samples; the best
held-out one is chosen per actuator.  ``actuators.toml`` keeps the linear fit in each
``[actuator.<j>]`` table's top-level keys (``gain``, ``gamma_s``, ``dead_time_s``, ``offset``):
the arm fit models its actuators as ``alpha/(gamma s + 1)^2``, and the linear candidate is the
least-squares best model of that form on the recorded outputs, so ``softarm fit --actuators``
holds its ``gamma_s`` and ``dead_time_s`` whichever candidate is chosen.  ``chosen_model`` names
the chosen candidate, and ``[actuator.<j>.models.<kind>]`` holds every candidate's parameters
and its labelled in-sample and held-out fit (:func:`read_actuator_models` reads them back).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import DataError, FileFormatError, ParameterError
from sysid.identify.actuator import ActuatorFit, filter_commands, fit_actuator_records
from sysid.identify.actuator_models import ActuatorModel, ActuatorModelSet, fit_actuator_models

__all__ = [
    "ActuatorData",
    "ActuatorHeldOutFit",
    "fit_actuators_held_out",
    "HeldActuators",
    "load_actuator_data",
    "read_actuator_models",
    "read_actuators_toml",
    "write_actuator_outputs",
]


@dataclass(frozen=True, eq=False)
class ActuatorData:
    """Commands and recorded actuator outputs of some recordings.

    Attributes
    ----------
    records : tuple of (t (N,) [s], y (N, m) [output unit], t_u (N_u,) [s], u (N_u, m) [command unit])
        Per recording, seconds from its first command; NaN in ``y`` where an output has no sample.
    names : tuple of str
        One per record (file stem).
    inputs : tuple of Path
        The files read.
    command_units, output_units, quantities : tuple of str
        Per actuator, from the manifest.
    """

    records: tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], ...]
    names: tuple[str, ...]
    inputs: tuple[Path, ...]
    command_units: tuple[str, ...]
    output_units: tuple[str, ...]
    quantities: tuple[str, ...]

    @property
    def n_actuators(self) -> int:
        """Number of actuators ``m``."""
        return int(self.records[0][3].shape[1])


def _numbered(channels: Sequence[str], prefix: str) -> list[tuple[int, str]]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    return sorted((int(m.group(1)), n) for n in channels if (m := pat.match(n)))


def load_actuator_data(recordings: Sequence[str | Path], manifest: Any = None) -> ActuatorData:
    """Read the commands and actuator outputs of ``recordings`` through their manifests.

    Parameters
    ----------
    recordings
        Files or folders :func:`sensing.io.read_recording` reads.
    manifest
        One manifest path for all, one per recording, or None (``manifest.toml`` beside each).

    Returns
    -------
    ActuatorData

    Raises
    ------
    DataError
        A recording without commands or without any actuator output role, or different
        numbers of actuators across recordings.
    """
    from sensing.io import read_recording
    from sensing.io.manifest import Manifest

    recs = [Path(r) for r in recordings]
    if not recs:
        raise ParameterError("recordings: give at least one recording")
    if manifest is None:
        mans = []
        for r in recs:
            cand = r.parent / "manifest.toml"
            if not cand.is_file():
                raise DataError(f"{r}: no manifest; pass --manifest FILE (or put manifest.toml beside the recording)")
            mans.append(cand)
    elif isinstance(manifest, (str, Path)):
        mans = [Path(manifest)] * len(recs)
    else:
        mans = [Path(m) for m in manifest]
        if len(mans) == 1:
            mans = mans * len(recs)
        if len(mans) != len(recs):
            raise ParameterError(f"manifest: {len(mans)} manifests for {len(recs)} recordings; give one for all or "
                                 "one per recording")
    out, names = [], []
    m_all: int | None = None
    man0 = None
    for r, mp in zip(recs, mans):
        man = Manifest.load(mp)
        man0 = man0 or man
        rec = read_recording(r, manifest=man)
        cmds = _numbered(list(rec.channels), "command/")
        outs = dict(_numbered(list(rec.channels), "actuator_output/"))
        if not cmds:
            raise DataError(f"{r}: no command channels; name them in the manifest ([command.0], ...)")
        if not outs:
            raise DataError(f"{r}: no actuator outputs; name them in the manifest ([actuator_output.0], ...: "
                            "pressure, tendon force or servo position)")
        m = len(cmds)
        if m_all is not None and m != m_all:
            raise DataError(f"{r}: {m} commands, the first recording has {m_all}; fit recordings of one robot")
        m_all = m
        stamps = np.unique(np.concatenate([rec[n].t_ns for _, n in cmds]))
        u = np.concatenate([rec[n].resample(stamps) for _, n in cmds], axis=1)
        ok = np.all(np.isfinite(u), axis=1)  # from the first stamp every command has a sample
        stamps, u = stamps[ok], u[ok]
        if stamps.size < 2:
            raise DataError(f"{r}: fewer than two command samples; check the command channels")
        t0_ns = int(stamps[0])
        t_out = np.unique(np.concatenate([rec[n].t_ns for n in outs.values()]))
        t_out = t_out[t_out >= t0_ns]
        y = np.full((t_out.size, m), np.nan)
        for j, n in outs.items():
            if j >= m:
                raise DataError(f"{r}: [actuator_output.{j}] has no [command.{j}]; number outputs like commands")
            ch = rec[n]
            idx = np.clip(np.searchsorted(ch.t_ns, t_out), 0, ch.t_ns.size - 1)
            hit = ch.t_ns[idx] == t_out
            y[hit, j] = ch.values[idx[hit], 0]
        out.append(((t_out - t0_ns) * 1e-9, y, (stamps - t0_ns) * 1e-9, u))
        names.append(r.stem)
    assert man0 is not None and m_all is not None
    cu = {c.index: c.unit for c in man0.commands}
    ou = {o.index: o.unit for o in man0.actuator_outputs}
    qu = {o.index: o.quantity for o in man0.actuator_outputs}
    return ActuatorData(tuple(out), tuple(names), tuple(recs), tuple(cu.get(j, "") for j in range(m_all)),
                        tuple(ou.get(j, "") for j in range(m_all)), tuple(qu.get(j, "") for j in range(m_all)))


@dataclass(frozen=True, eq=False)
class ActuatorHeldOutFit:
    """An actuator fit on the first part of every record, scored on the rest.

    Attributes
    ----------
    fit : ActuatorFit
        Fitted on the in-sample part; its ``fit_percent`` is the in-sample fit [%].
    actuators : tuple of int
        The actuators (0-based) fitted: those with a recorded output.
    held_out_fit_percent : (k,) [%]
        ``100 (1 - ||y - y_hat|| / ||y - mean y||)`` over the held-out samples of all records
        (NaN with ``holdout_fraction = 0``).
    held_out_rmse : (k,) [output unit]
    splits : tuple of float
        Per record, the split time [s] (held-out after it).
    holdout_fraction : float
    predictions : tuple of (N, k) arrays
        The model over each whole record (for plots).
    """

    fit: ActuatorFit
    actuators: tuple[int, ...]
    held_out_fit_percent: np.ndarray
    held_out_rmse: np.ndarray
    splits: tuple[float, ...]
    holdout_fraction: float
    predictions: tuple[np.ndarray, ...]
    models: ActuatorModelSet | None = None


def fit_actuators_held_out(data: ActuatorData, *, holdout_fraction: float = 0.3,
                           dead_time_grid: Any = None, gamma_grid: Any = None, models: Sequence[str] | None = None,
                           increments: bool = False, initial: str = "command") -> ActuatorHeldOutFit:
    """Fit every actuator with a recorded output on the first ``1 - holdout_fraction`` of each record.

    Parameters
    ----------
    data
        From :func:`load_actuator_data`.
    holdout_fraction
        Fraction of each record's duration held out for validation, in ``[0, 0.9]``.
    dead_time_grid, gamma_grid : (T,), (G,) [s]
        As for :func:`~sysid.identify.actuator.fit_actuator_records` (default 0-1 s, 0-0.5 s).
    models
        Candidate kinds (:data:`~sysid.identify.actuator_models.MODEL_KINDS`) to fit beside the
        linear one and choose between by held-out fit; None: the linear fit alone.
    increments, initial
        Offsets per record (a change from each record's first output) and where each record
        starts at rest, for the candidates (:func:`~sysid.identify.actuator_models.fit_actuator_models`).

    Returns
    -------
    ActuatorHeldOutFit
    """
    if not 0.0 <= holdout_fraction <= 0.9:
        raise ParameterError(f"holdout_fraction: expected 0 to 0.9, got {holdout_fraction}; 0.3 holds out the last "
                             "30 % of each record")
    have = [j for j in range(data.n_actuators) if any(np.isfinite(r[1][:, j]).any() for r in data.records)]
    fit_recs, splits = [], []
    for t, y, t_u, u in data.records:
        split = float(t[0] + (1.0 - holdout_fraction) * (t[-1] - t[0]))
        keep = t <= split if holdout_fraction > 0 else np.ones(t.size, bool)
        fit_recs.append((t[keep], y[keep][:, have], t_u, u[:, have]))
        splits.append(split)
    fit = fit_actuator_records(fit_recs, gamma_grid=gamma_grid, dead_time_grid=dead_time_grid, offset=True)
    preds, res, dev = [], [], []
    for (t, y, t_u, u), split in zip(data.records, splits):
        x = filter_commands(t, t_u, u[:, have], fit.gamma, fit.dead_time)
        y_hat = fit.gain * x + fit.offset
        preds.append(y_hat)
        held = t > split
        res.append(y[held][:, have] - y_hat[held])
        dev.append(y[held][:, have])
    r_all, y_all = np.concatenate(res), np.concatenate(dev)
    k = len(have)
    ho_fit, ho_rmse = np.full(k, np.nan), np.full(k, np.nan)
    for c in range(k):
        ok = np.isfinite(y_all[:, c])
        if ok.sum() > 1:
            yc = y_all[ok, c]
            denom = np.linalg.norm(yc - yc.mean())
            ho_rmse[c] = float(np.sqrt(np.mean(r_all[ok, c] ** 2)))
            if denom > 0:
                ho_fit[c] = float(100.0 * (1.0 - np.linalg.norm(r_all[ok, c]) / denom))
    mset = None
    if models is not None:
        recs = [(t, y[:, have], t_u, u[:, have]) for t, y, t_u, u in data.records]
        sp = splits if holdout_fraction > 0 else [float("inf")] * len(splits)
        mset = fit_actuator_models(recs, models=list(models), splits=sp, increments=increments, initial=initial,
                                   gamma_grid=gamma_grid, dead_time_grid=dead_time_grid, linear=fit)
    return ActuatorHeldOutFit(fit, tuple(have), ho_fit, ho_rmse, tuple(splits), float(holdout_fraction),
                              tuple(preds), mset)


def actuators_toml_dict(res: ActuatorHeldOutFit, data: ActuatorData) -> dict[str, Any]:
    """The ``actuators.toml`` document: one ``[actuator.<j>]`` table per fitted actuator."""
    from sysid.identify.results import toml_safe

    d = res.fit.to_dict()
    doc: dict[str, Any] = {"model": "y = gain * (dead-time delayed u through 1/(gamma s + 1)^2) + offset",
                           "holdout_fraction": res.holdout_fraction, "actuator": {}}
    for c, j in enumerate(res.actuators):
        doc["actuator"][str(j)] = toml_safe({
            "gain": d["gain"][c], "gamma_s": d["gamma_s"][c], "dead_time_s": d["dead_time_s"][c],
            "offset": d["offset"][c], "gain_std": d["gain_std"][c], "gamma_std_s": d["gamma_std_s"][c],
            "dead_time_std_s": d["dead_time_std_s"][c],
            "in_sample_fit_percent": d["fit_percent"][c],
            # no held-out part (holdout_fraction = 0): no held-out score, left out (JSON has no NaN)
            "held_out_fit_percent": float(res.held_out_fit_percent[c]) if np.isfinite(res.held_out_fit_percent[c])
            else None,
            "held_out_rmse": float(res.held_out_rmse[c]) if np.isfinite(res.held_out_rmse[c]) else None,
            "command_unit": data.command_units[j], "output_unit": data.output_units[j],
            "quantity": data.quantities[j],
        })
        if res.models is not None:
            doc["actuator"][str(j)]["chosen_model"] = res.models.chosen[c]
            doc["actuator"][str(j)]["models"] = {k: toml_safe(cand.to_dict())
                                                 for k, cand in res.models.candidates[c].items()}
    if res.models is not None:
        doc["model_selection"] = (
            "chosen_model: the candidate with the best held-out fit (a nonlinear one only "
            f"{res.models.min_improvement:g} percentage points above the linear one); its parameters are in "
            "[actuator.<j>.models.<kind>]. The top-level gain, gamma_s, dead_time_s and offset are the linear "
            "alpha/(gamma s + 1)^2 fit, which softarm fit --actuators holds.")
    return doc


def _plot(res: ActuatorHeldOutFit, data: ActuatorData) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = len(res.actuators)
    fig = Figure(figsize=(8.0, 1.8 * k + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(k, 1, squeeze=False, sharex=True)[:, 0]
    t, y, _, _ = data.records[0]
    for c, j in enumerate(res.actuators):
        ax = axes[c]
        ok = np.isfinite(y[:, j])
        ax.plot(t[ok], y[ok, j], ".", ms=1.5, color="0.4", label="measured")
        ax.plot(t, res.predictions[0][:, c], lw=1.0, color="C0", label="model")
        if res.holdout_fraction > 0:
            ax.axvspan(res.splits[0], t[-1], color="C1", alpha=0.12, label="held-out")
        ax.set_ylabel(f"{j}: {data.quantities[j] or 'output'} [{data.output_units[j] or '-'}]", fontsize=8)
        ax.set_title(f"actuator {j}: in-sample fit {res.fit.fit_percent[c]:.2f} %, held-out fit "
                     f"{res.held_out_fit_percent[c]:.2f} %", fontsize=8)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel(f"t [s] ({data.names[0]})")
    return fig


def write_actuator_outputs(out_dir: str | Path, res: ActuatorHeldOutFit, data: ActuatorData, *,
                           force: bool = False, extra: dict[str, Any] | None = None,
                           figures: bool = True) -> dict[str, Path]:
    """Write ``actuators.toml`` and ``report/`` (``report.html``, ``metrics.json``, ``measured_vs_model.png``).

    The folder is built in a temporary sibling and moved into place when complete
    (:func:`sysid.fileio.atomic_dir`); an existing one is replaced only with ``force``.

    Returns
    -------
    dict
        ``{"toml": ..., "report": ...}`` final paths.
    """
    import json

    import sysid
    from sensing.pipeline.report import Report, figure_png
    from sysid.fileio import atomic_dir, sha256_file
    from sysid.identify.results import toml_safe
    from sysid.model.params import dumps_toml

    out = Path(out_dir)
    doc = actuators_toml_dict(res, data)
    doc["provenance"] = toml_safe({"softarm_version": sysid.__version__,
                                   "inputs": [str(p) for p in data.inputs],
                                   "sha256": [sha256_file(p) if p.is_file() else "" for p in data.inputs],
                                   **(extra or {})})
    with atomic_dir(out, force=force) as tmp:
        (tmp / "actuators.toml").write_text(dumps_toml(doc), encoding="utf-8")
        rep_dir = tmp / "report"
        rep_dir.mkdir()
        (rep_dir / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n",
                                              encoding="utf-8")
        rep = Report("Actuator identification",
                     "Each actuator: y = gain * u delayed by the dead time through 1/(gamma s + 1)^2, plus an offset. "
                     f"Fitted on the first {100 * (1 - res.holdout_fraction):.0f} % of each record (in-sample); "
                     f"scored on the last {100 * res.holdout_fraction:.0f} % (held-out).",
                     provenance={"inputs": ", ".join(str(p) for p in data.inputs)})
        f = res.fit
        rows = [[j, f"{f.gain[c]:.5g} ± {1.96 * f.gain_std[c]:.2g}", f"{f.gamma[c]:.4f} ± {1.96 * f.gamma_std[c]:.2g}",
                 f"{f.dead_time[c]:.4f} ± {1.96 * f.dead_time_std[c]:.2g}", f"{f.offset[c]:.5g}",
                 f"{f.fit_percent[c]:.2f}", f"{res.held_out_fit_percent[c]:.2f}"]
                for c, j in enumerate(res.actuators)]
        rep.section("Parameters").table(
            ["actuator", "gain", "gamma [s]", "dead time [s]", "offset", "in-sample fit [%]", "held-out fit [%]"],
            rows, caption="± : 95 % interval (1.96 standard errors, white noise assumed).")
        if res.models is not None:
            crow = [[j, kind + (" (chosen)" if kind == res.models.chosen[c] else ""), cand.model.n_parameters,
                     f"{cand.model.gamma_rise:.4f}", f"{cand.model.gamma_fall:.4f}", f"{cand.model.dead_time:.4f}",
                     f"{cand.model.rate:.4g}", f"{cand.in_sample_fit_percent:.2f}", f"{cand.held_out_fit_percent:.2f}",
                     f"{cand.seconds:.3f}"]
                    for c, j in enumerate(res.actuators) for kind, cand in res.models.candidates[c].items()]
            rep.section("Candidate models").table(
                ["actuator", "model", "parameters", "gamma rise [s]", "gamma fall [s]", "dead time [s]",
                 "rate [unit/s]", "in-sample fit [%]", "held-out fit [%]", "fit time [s]"],
                crow, caption="Chosen by held-out fit; the arm fit holds the linear model's gamma and dead time.")
        if figures:
            png = figure_png(_plot(res, data))
            (rep_dir / "measured_vs_model.png").write_bytes(png)
            rep.section("Measured vs model").figure(
                png, f"{data.names[0]}: measured output and model per actuator; the shaded part is held-out "
                     "(not fitted), the rest in-sample.")
        (rep_dir / "report.html").write_text(rep.to_html(), encoding="utf-8")
    return {"toml": out / "actuators.toml", "report": out / "report"}


@dataclass(frozen=True, eq=False)
class HeldActuators:
    """Actuator models read from an ``actuators.toml`` (:func:`read_actuators_toml`).

    Attributes
    ----------
    fit : ActuatorFit
        Gains, time constants, dead times, offsets and their standard errors (NaN where the file
        has none: a value at a bound of its refinement); ``fit_percent`` is the file's in-sample
        fit and ``rmse`` its held-out RMSE.
    path : Path
        The file read.
    sha256 : str
        SHA-256 of its bytes.
    """

    fit: ActuatorFit
    path: Path
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        """Where the held values came from (for ``[settings]`` of params.toml)."""
        return {"file": str(self.path), "sha256": self.sha256}


def read_actuators_toml(path: str | Path, n_actuators: int | None = None) -> HeldActuators:
    """Read the ``actuators.toml`` written by ``softarm fit-actuators`` (:func:`write_actuator_outputs`).

    Parameters
    ----------
    path
        The file: one ``[actuator.<j>]`` table (``gain``, ``gamma_s``, ``dead_time_s``, ``offset``
        and their ``*_std``) per actuator, ``j = 0 .. m-1``.
    n_actuators
        The arm's number of actuators ``m``; a file with another count is refused.

    Returns
    -------
    HeldActuators

    Raises
    ------
    FileFormatError
        Not readable, not TOML, or not an actuators file (no ``[actuator.<j>]`` tables with
        ``gamma_s``, gaps in the numbering, a value that is not a finite number >= 0).
    DataError
        The file describes another number of actuators than ``n_actuators``.
    """
    import math
    import tomllib

    from sysid.fileio import sha256_file

    p = Path(path)
    how = "write it with softarm fit-actuators RECORDINGS --out DIR (DIR/actuators.toml)"
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(f"actuators file {p}: cannot read it ({getattr(err, 'strerror', None) or err}); "
                              "check the path") from err
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise FileFormatError(f"actuators file {p}: not valid TOML ({err}); {how}") from err
    tables = doc.get("actuator")
    if not isinstance(tables, dict) or not tables or not all(
            isinstance(k, str) and k.isdigit() and isinstance(v, dict) and "gamma_s" in v for k, v in tables.items()):
        raise FileFormatError(f"actuators file {p}: not an actuators file (no [actuator.<j>] tables with gamma_s); "
                              f"{how}")
    idx = sorted(int(k) for k in tables)
    if idx != list(range(len(idx))):
        raise FileFormatError(f"actuators file {p}: actuators {idx} are not numbered 0..{len(idx) - 1} (every actuator "
                              "needs its recorded output to be fitted); fit every actuator's output with softarm "
                              "fit-actuators")
    if n_actuators is not None and len(idx) != n_actuators:
        raise DataError(f"actuators file {p}: {len(idx)} actuator(s), the arm has {n_actuators}; give the "
                        "actuators.toml of this arm's actuators")

    def col(key: str, required: bool, low: float | None = 0.0) -> np.ndarray:
        out = np.full(len(idx), np.nan)
        for j in idx:
            v = tables[str(j)].get(key)
            if v is None:
                if required:
                    raise FileFormatError(f"actuators file {p}: [actuator.{j}] has no {key}; {how}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or (low is not None and v < low):
                raise FileFormatError(f"actuators file {p}: [actuator.{j}] {key} = {v!r} is not a finite number"
                                      f"{'' if low is None else ' >= 0'}; {how}")
            out[j] = float(v)
        return out

    gamma, dead = col("gamma_s", True), col("dead_time_s", True)
    gain, offset = col("gain", False, None), col("offset", False, None)
    fit = ActuatorFit(
        gain=gain, gamma=gamma, dead_time=dead, offset=np.where(np.isfinite(offset), offset, 0.0),
        rmse=col("held_out_rmse", False), fit_percent=col("in_sample_fit_percent", False, None),
        cost_landscape=np.empty((len(idx), 0, 0)), gamma_grid=np.unique(gamma), dead_time_grid=np.unique(dead),
        gain_std=col("gain_std", False), gamma_std=col("gamma_std_s", False), dead_time_std=col("dead_time_std_s", False),
    )
    return HeldActuators(fit=fit, path=p, sha256=sha256_file(p))


def read_actuator_models(path: str | Path) -> tuple[dict[int, dict[str, ActuatorModel]], dict[int, str]]:
    """The candidate models of an ``actuators.toml`` written with ``models`` (``softarm fit-actuators --models``).

    Returns
    -------
    models : dict actuator -> dict kind -> ActuatorModel
    chosen : dict actuator -> kind
        Empty for a file written with the linear model alone.

    Raises
    ------
    FileFormatError
        Not an actuators file, or a candidate table that is not a model.
    """
    import tomllib

    from sysid.errors import SoftarmError

    p = Path(path)
    read_actuators_toml(p)  # the same checks as for the arm fit
    doc = tomllib.loads(p.read_text(encoding="utf-8"))
    out: dict[int, dict[str, ActuatorModel]] = {}
    chosen: dict[int, str] = {}
    for key, table in doc["actuator"].items():
        if "models" not in table:
            continue
        try:
            out[int(key)] = {k: ActuatorModel.from_dict(v) for k, v in table["models"].items()}
        except (SoftarmError, AttributeError) as err:
            raise FileFormatError(f"actuators file {p}: [actuator.{key}.models] is not a set of models ({err}); "
                                  "write it with softarm fit-actuators --models") from err
        chosen[int(key)] = str(table.get("chosen_model", "linear"))
    return out, chosen

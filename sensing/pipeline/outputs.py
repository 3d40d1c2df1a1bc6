"""Writing a fit's and a validation's outputs: ``params.toml``, metrics, summaries, reports, figures.

Also :func:`step_response_metrics`, the step metrics the fit report shows.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sensing.pipeline.fit import ArmFit
from sensing.pipeline.load import ExperimentSet
from sensing.pipeline.validation import measured_fit_percent
from sysid.errors import SoftarmError
from sysid.identify.experiment import Experiment
from sysid.model.params import ArmParams

if TYPE_CHECKING:  # pragma: no cover
    from sysid.identify.validation import ValidationReport

__all__ = [
    "FitOutputs",
    "ValidationOutputs",
    "prediction_recordings",
    "step_response_metrics",
    "write_fit_outputs",
    "write_validation_outputs",
    "jsonable",
    "fmt_number",
    "md_table",
]

def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values: mappings, sequences and arrays as dicts and lists, numpy scalars as
    Python ones, non-finite floats as None, paths and unknown objects as strings (``to_dict`` used)."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (int, str)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "to_dict"):
        return jsonable(x.to_dict())
    return str(x)


def _write_json(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


def fmt_number(x: Any, digits: int = 4) -> str:
    """``x`` to ``digits`` significant digits (``-`` where not finite; ``str(x)`` where not a number)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "-" if not math.isfinite(v) else f"{v:.{digits}g}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table of ``rows`` (each cell through ``str``) under ``header``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _parameter_rows(fit: ArmFit) -> list[list[str]]:
    p, res = fit.params, fit.result
    iv = res.intervals
    rows = []

    def add(label: str, key: str, values: np.ndarray, shared: bool) -> None:
        inter = iv.get(key)
        for i, v in enumerate(np.ravel(values)):
            if shared and i > 0:
                break
            ci = "-" if inter is None else f"{fmt_number(inter.low[i])} .. {fmt_number(inter.high[i])}"
            rows.append([label if shared or values.size == 1 else f"{label}[{i + 1}]", fmt_number(v, 5), ci])

    s = fit.settings
    gain_key = next((k for k in iv if k.startswith("gain_")), "gain_Nm_per_unit")
    add("stiffness k [N m/rad]", "stiffness_Nm_per_rad", p.stiffness, s.share_stiffness)
    add("damping d [N m s/rad]", "damping_Nms_per_rad", p.damping, s.share_damping)
    unit = "N" if p.actuation.kind == "tendon" else "N m"
    add(f"gain alpha [{unit}/{p.actuation.command_unit}]", gain_key, p.actuation.gain, False)
    add("time constant gamma [s]", "gamma_s", p.actuation.gamma, s.share_gamma)
    dead = np.asarray(p.actuation.dead_time, dtype=np.float64)
    if "dead_time_s" in iv or np.any(dead > 0):  # identified, or held (given): each actuator's own
        one = s.share_dead_time and bool(np.all(dead == dead[0]))
        n_rows = len(rows)
        add("dead time [s]", "dead_time_s", dead, one)
        if "dead_time_s" not in iv:  # given, not identified: no interval
            for r in rows[n_rows:]:
                r[2] = "held (given)"
    for key, label in (("stiffness_over_damping_per_s", "k/d [1/s]"),
                       ("gain_over_stiffness_rad_per_unit", f"alpha/k [rad/{p.actuation.command_unit}]")):
        r = res.ratio_intervals.get(key)
        if r is None:
            continue
        shared = key.startswith("stiffness") and s.share_stiffness and s.share_damping
        for i in range(r.estimate.size):
            if shared and i > 0:
                break
            rows.append([label if shared or r.estimate.size == 1 else f"{label}[{i + 1}]", fmt_number(r.estimate[i], 5),
                         f"{fmt_number(r.low[i])} .. {fmt_number(r.high[i])}"])
    return rows


def _interval_line(res: Any) -> str:
    """One line on how far to trust the intervals (model mismatch, linearisation)."""
    d = res.diagnostics
    if d.get("model_mismatch"):
        return ("Model mismatch: the intervals are NOT to be trusted (interval_check.reliable = false): "
                + "; ".join(d.get("model_mismatch_reasons", [])) + ".")
    chk = d.get("interval_check", {})
    if chk and not chk.get("reliable", True):
        return (f"No model mismatch found, but the linearised intervals of {', '.join(chk.get('unreliable', []))} do not "
                "describe the cost well: treat them as rough.")
    return ("No model mismatch found (residuals white and at the noise level, records agree, held-out error as "
            "in-sample where checked); the intervals' linearisation holds.")


def _held_out_rows(fit: ArmFit) -> tuple[list[list[str]], list[str], str]:
    """Held-out table rows (per segment, then per part), its header and a sentence on what was held out."""
    hold = fit.result.metrics.get("holdout", {}) or {}
    note = str(hold.get("note", "nothing held out: every fit % is in-sample"))
    h = fit.held_out
    if h is None:
        return [], [], note[:1].upper() + note[1:] + "."
    ceil = h.noise_ceiling_fit_percent
    header = ["segment / part", "held-out RMSE [mrad]", "held-out fit [%]"] + (
        [] if ceil is None else ["noise ceiling of the fit [%]"])
    rows = [[f"segment {i + 1}", fmt_number(1e3 * h.rmse[i], 3), fmt_number(h.fit_percent[i], 4)]
            + ([] if ceil is None else [fmt_number(ceil[i], 4)]) for i in range(h.rmse.size)]
    if len(h.per_record) > 1:
        for d in h.per_record:
            where = "whole record" if d["whole"] else f"after {d['from_s']:.2f} s"
            rows.append([f"{d['record']} ({where})", " / ".join(fmt_number(1e3 * v, 3) for v in d["rmse_rad"]),
                         " / ".join(fmt_number(v, 4) for v in d["fit_percent"])] + ([] if ceil is None else ["-"]))
    return rows, header, (f"{note[:1].upper() + note[1:]}; {h.n_samples} samples, scored against the q the fit uses "
                          "(measured at each frame by default: its noise caps the fit % at the ceiling shown).")


def step_response_metrics(params: ArmParams, data: ExperimentSet,
                          predictions: Sequence[np.ndarray]) -> list[dict[str, Any]]:
    """002's step metrics (§4.2) of every single-step record, measured and as the model predicts.

    A record counts as a step when all its command changes happen at one instant and it carries
    no known load.  Per segment: rise time (10-90 %), settling time (2 % band), overshoot of the
    smoothed measured ``q`` and of the simulated ``q``, and the measured steady-state error against
    the model's static equilibrium under the final command.

    Parameters
    ----------
    params
        The identified arm.
    data
        The records (smoothed ``q`` and their commands).
    predictions
        Simulated ``q`` per experiment ``(N_e, n)`` [rad], e.g. ``ArmFit.fit_report.predictions``.

    Returns
    -------
    list of dict
        ``{"name", "t_step_s", "segments": [{"measured": {...}, "model": {...}}, ...]}`` per step record.
    """
    from sysid.identify.actuator import step_metrics_table
    from sysid.identify.output_error import rest_state

    out = []
    for e, cmd, pred in zip(data.experiments, data.commands, predictions):
        if e.f_ext is not None and np.any(e.f_ext != 0):
            continue
        t_u, u = cmd if cmd is not None else (e.t, e.u)
        change = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1)) + 1
        if change.size != 1:
            continue
        t_step = float(t_u[change[0]])
        before = e.t < t_step
        if before.sum() < 3 or (e.t > t_step).sum() < 10:
            continue
        y0 = e.q[before].mean(axis=0)
        try:
            ref = rest_state(params, u[-1])
        except SoftarmError:
            continue
        meas = step_metrics_table(e.t, e.q, t_step, y0, ref)
        model = step_metrics_table(e.t, np.asarray(pred), t_step, np.asarray(pred)[before].mean(axis=0), ref)
        out.append({"name": e.name, "t_step_s": t_step,
                    "segments": [{"measured": a.to_dict(), "model": b.to_dict()} for a, b in zip(meas, model)]})
    return out


def _fit_figures(fit: ArmFit, exps: Sequence[Experiment], data: ExperimentSet | None = None) -> dict[str, Any]:
    from sensing.pipeline.report import plot_residuals
    from sysid.identify.plots import plot_cost_landscape, plot_intervals, plot_measured_vs_predicted

    figs: dict[str, Any] = {}
    preds = fit.fit_report.predictions
    figs["measured_vs_predicted"] = plot_measured_vs_predicted(
        exps, preds, title="in-sample (fitted data): measured q (dots), identified model (lines)")
    figs["residuals"] = plot_residuals(exps, preds, title="in-sample (fitted data): measured minus simulated q")
    if getattr(fit, "held_out", None) is not None:
        figs["held_out"] = plot_measured_vs_predicted(
            [p for p, _ in fit.held_out.parts], [q for _, q in fit.held_out.parts],
            title="held-out (not fitted): measured q (dots), identified model (lines)")
    est = fit.estimator
    m = fit.params.n_actuators
    pair = (0, 1) if (m >= 2 and not fit.settings.share_gamma and est.cost_landscape_ is not None
                      and fit.actuators is None) else None  # with gamma held there is no gamma grid to show
    figs["cost_landscape"] = plot_cost_landscape(fit.result.landscape, cost=est.cost_landscape_,
                                                 axes_names=est.landscape_axes_, pair=pair)
    figs["intervals"] = plot_intervals(fit.result)
    if fit.actuators is not None and data is not None and data.actuator_records():  # held from a file: maybe none
        from sysid.identify.plots import plot_actuator_fit

        names = [e.name for e, a in zip(data.experiments, data.actuator_outputs) if a is not None]
        figs["actuators"] = plot_actuator_fit(fit.actuators, data.actuator_records(), labels=names,
                                              title="actuator outputs: recorded (dots), alpha/(gamma s + 1)^2 fit (lines)")
    return figs


@dataclass(frozen=True)
class FitOutputs:
    """Where :func:`write_fit_outputs` put things: the folder, ``params.toml``, ``report/``, every file."""

    folder: Path
    params: Path
    report: Path
    files: Mapping[str, Path]


def write_fit_outputs(
    out_dir: str | Path,
    fit: ArmFit,
    data: ExperimentSet | None = None,
    *,
    force: bool = False,
    extra_settings: Mapping[str, Any] | None = None,
    figures: bool = True,
) -> FitOutputs:
    """Write the fit into a new folder, atomically: ``params.toml`` and ``report/``.

    ``out_dir/params.toml`` (:func:`sysid.identify.results.write_params_toml`: the arm, provenance with the
    SHA-256 of every input, settings, metrics, intervals, diagnostics) and ``out_dir/report/``:
    ``metrics.json`` (everything in machine-readable form), ``summary.md`` (tables),
    ``report.html`` (self-contained, figures embedded), the figures ``measured_vs_predicted.png``,
    ``residuals.png``, ``cost_landscape.png``, ``intervals.png`` and ``timings.json`` (the wall
    times of the fit and of its grid [s]).  ``timings.json`` is the only file that differs between
    two runs with the same inputs and settings: the others hold no durations, and their time
    stamps follow ``SOURCE_DATE_EPOCH`` when it is set (:func:`sysid.fileio.output_time`).

    Parameters
    ----------
    out_dir
        Folder to create; built in a temporary sibling and moved into place when complete.
    fit
        From :func:`~sensing.pipeline.fit.fit_arm`.
    data
        The experiments it was fitted on (inputs, per-record table).
    force
        Replace an existing folder (only once the new one is complete).
    extra_settings
        More settings to record (e.g. the command line).
    figures
        Draw the figures.

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    import sysid
    from sensing.pipeline.report import Report
    from sysid.fileio import atomic_dir, sha256_file
    from sysid.identify.plots import save_figure
    from sysid.identify.results import write_params_toml

    out = Path(out_dir)
    inputs = list(data.inputs) if data is not None else []
    fdata = data  # the in-sample part: the records less what the fit held out
    held = getattr(fit, "held_out", None)
    if data is not None and held is not None and len(data) == len(held.plan.split_s):
        from sensing.pipeline.holdout import fit_part

        fdata = fit_part(list(data.experiments), list(data.commands), held.plan, data)[2]
    exps = (list(fdata.with_measured_q()) if fit.settings.q_source == "measured" else list(fdata.experiments)) \
        if fdata is not None else []
    settings = {"fit": fit.settings.to_dict(), **({"estimation": dict(data.settings)} if data is not None else {}),
                **dict(extra_settings or {})}
    if fit.actuators is not None:  # where the time constants came from
        settings["actuator_fit"] = {**fit.actuators.to_dict(), "source": "recorded actuator outputs",
                                    "fit_percent_basis": "in-sample"}
        if fit.actuators_file is not None:  # fitted by softarm fit-actuators, held from its file
            settings["actuator_fit"].update(source="actuators file", **fit.actuators_file.to_dict())
    with atomic_dir(out, force=force) as tmp:
        write_params_toml(tmp / "params.toml", fit.result, inputs=inputs, settings=settings)
        rep_dir = tmp / "report"
        rep_dir.mkdir()
        files = {"params.toml": out / "params.toml"}
        res = fit.result
        steps = step_response_metrics(fit.params, fdata, fit.fit_report.predictions) if fdata is not None else []
        metrics = {
            "softarm_version": sysid.__version__,
            "params": fit.params.to_toml_dict(),
            "metrics": res.metrics,
            "intervals": {k: v.to_dict() for k, v in res.intervals.items()},
            "ratio_intervals": {k: v.to_dict() for k, v in res.ratio_intervals.items()},
            "bootstrap_intervals": {k: v.to_dict() for k, v in res.bootstrap_intervals.items()},
            "diagnostics": res.diagnostics,
            "landscape": res.landscape.to_dict() if res.landscape is not None else None,
            "grid_point": fit.estimator.grid_point_,
            "refinements": [{k: v for k, v in r.items() if k != "start"} for r in fit.estimator.refinements_],
            "in_sample_records": fit.fit_report.to_dict(),
            "held_out": fit.held_out.to_dict() if fit.held_out is not None else res.metrics.get("holdout"),
            "step_metrics": steps,
            "warnings": list(fit.warnings),
            "actuator_fit": fit.actuators.to_dict() if fit.actuators is not None else None,
            "settings": settings,
            "inputs": [{"file": str(p), "sha256": sha256_file(p)} for p in inputs],
            "experiments": [dict(zip(["name", "file", "duration_s", "samples", "bridged", "known_load"], r))
                            for r in (data.rows() if data is not None else [])],
            "notes": list(data.notes) if data is not None else [],
            "occlusions": [dict(ev) for ev in data.occlusions] if data is not None else [],
        }
        _write_json(rep_dir / "metrics.json", metrics)
        files["metrics.json"] = out / "report" / "metrics.json"
        _write_json(rep_dir / "timings.json", {
            "note": "wall-clock durations of this run [s]; they differ from run to run, unlike the other files",
            "fit_s": fit.seconds,
            "grid_s": res.landscape.seconds if res.landscape is not None else None,
        })
        files["timings.json"] = out / "report" / "timings.json"
        param_rows = _parameter_rows(fit)
        fr = fit.fit_report
        seg_rows = [[str(i + 1), fmt_number(1e3 * fr.rmse[i], 3), fmt_number(fr.fit_percent[i], 4)] for i in range(fr.rmse.size)]
        seg_header = ["segment", "in-sample RMSE [mrad]", "in-sample fit [%]"]
        held_rows, held_header, held_text = _held_out_rows(fit)
        lines = [f"# softarm fit ({sysid.__version__})", "",
                 f"{len(fit.estimator.refinements_)} output-error refinement(s) from the best grid point(s) "
                 "(wall times in timings.json).", "", "## Identified parameters (95 % intervals)", "",
                 md_table(["parameter", "value", "interval"], param_rows), "", _interval_line(res), "",
                 "## In-sample: simulated versus measured q on the data the fit saw", "",
                 md_table(seg_header, seg_rows), "", "## Held-out: simulated versus measured q on data the fit "
                 "did not see", "", held_text, ""]
        if held_rows:
            lines += [md_table(held_header, held_rows), ""]
        if fit.actuators is not None:
            a = fit.actuators
            act_rows = [[str(j + 1), fmt_number(a.gain[j], 5), fmt_number(a.offset[j], 5), fmt_number(a.gamma[j], 4),
                         fmt_number(a.dead_time[j], 3), fmt_number(a.fit_percent[j], 4)] for j in range(a.gain.size)]
            lines += ["## Actuators, from their recorded outputs (time constants held in the arm fit)", "",
                      md_table(["actuator", "gain [output/command]", "offset [output]", "gamma [s]",
                                 "dead time [s]", "in-sample fit [%]"], act_rows), ""]
        step_rows = [[st["name"], str(i + 1),
                      f"{fmt_number(g['measured']['rise_time_s'], 3)} / {fmt_number(g['model']['rise_time_s'], 3)}",
                      f"{fmt_number(g['measured']['settling_time_s'], 3)} / {fmt_number(g['model']['settling_time_s'], 3)}",
                      f"{fmt_number(g['measured']['overshoot_percent'], 2)} / {fmt_number(g['model']['overshoot_percent'], 2)}",
                      fmt_number(g["measured"]["steady_state_error_percent"], 2)]
                     for st in steps for i, g in enumerate(st["segments"])]
        if step_rows:
            lines += ["## Step responses, measured / model (002 §4.2)", "",
                      md_table(["record", "segment", "rise 10-90 % [s]", "settling 2 % [s]", "overshoot [%]",
                                 "steady-state error vs model [%]"], step_rows), "",
                      "Measured figures come from the smoothed q and carry its noise: where the noise is near 2 % "
                      "of the step, the settling time and the overshoot are inflated; the model's are noise-free.", ""]
        if data is not None:
            lines += ["## Experiments", "", md_table(["name", "file", "duration [s]", "samples", "bridged",
                                                        "known load"], data.rows()), ""]
        if data is not None and data.occlusions:
            lines += ["## Splits and dropped pieces", ""] + [f"- {w}" for w in data.occlusion_lines()] + [""]
        if fit.warnings:
            lines += ["## Warnings", ""] + [f"- {w}" for w in fit.warnings] + [""]
        lines += ["In-sample figures are not a validation; the held-out ones are, on the part kept out of the fit. "
                  "Another record: `softarm validate params.toml HELD_OUT...`.", ""]
        (rep_dir / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        files["summary.md"] = out / "report" / "summary.md"
        if figures and exps:
            html = Report("softarm fit", "Identification of a PCC arm from the recordings listed at the end: a grid "
                          "over the actuator time constants with least squares for stiffness, damping and gains, "
                          "refined by output error (simulation).",
                          provenance={"softarm version": sysid.__version__,
                                      **{f"input {i + 1}": f"{p} ({sha256_file(p)[:16]}...)" for i, p in enumerate(inputs)}})
            sec = html.section("Identified parameters")
            sec.table(["parameter", "value", "95 % interval"], param_rows,
                      caption="Intervals from the output-error Jacobian with a sandwich (HAC) covariance that allows "
                              "for correlated residuals (the classic ones are in params.toml, [classic_intervals]); "
                              "the ratios are sharper than the absolute values when the scale is weakly identified.")
            sec.status(_interval_line(res), "note" if res.diagnostics.get("model_mismatch") else "ok")
            if fit.warnings:
                for w in fit.warnings:
                    sec.status(w, "note")
            figs = _fit_figures(fit, exps, data)
            captions = {
                "measured_vs_predicted": "Measured q (dots) and the identified model simulated from rest (lines), "
                                         "on the data the fit saw (in-sample).",
                "held_out": "Held-out: measured q (dots) and the model's prediction (lines) where the fit saw no "
                            "data, simulated from the start of each record.",
                "residuals": "Measured minus simulated q on the data the fit saw (in-sample): noise without "
                             "structure means the "
                             "model explains the motion.",
                "cost_landscape": "Equation-error cost over each actuator's time constant (minimum over the "
                                  "others; dashed: the chosen grid point).",
                "intervals": "Each interval relative to its estimate.",
                "actuators": "Each actuator's recorded output and its fitted alpha/(gamma s + 1)^2 response to "
                             "the command; the arm fit holds these time constants.",
            }
            sec2 = html.section("Figures")
            for key, fig in figs.items():
                save_figure(fig, rep_dir / f"{key}.png", dpi=100)
                files[f"{key}.png"] = out / "report" / f"{key}.png"
                sec2.figure(fig, captions[key])
            if step_rows:
                sec.table(["record", "segment", "rise 10-90 % [s]", "settling 2 % [s]", "overshoot [%]",
                           "steady-state error vs model [%]"], step_rows,
                          caption="Step metrics of the smoothed measured q and of the model's q (002 §4.2); the "
                                  "steady-state error is against the model's equilibrium under the final command.")
            sec3 = html.section("Records")
            if data is not None:
                sec3.table(["name", "file", "duration [s]", "samples", "bridged", "known load"], data.rows())
            sec3.table(seg_header, seg_rows, caption="In-sample: the model versus the data the fit saw.")
            if held_rows:
                sec3.table(held_header, held_rows, caption="Held-out: the model versus data the fit did not see "
                                                           "(simulated from the start of each record).")
            else:
                sec3.paragraph(held_text)
            html.write(rep_dir / "report.html")
            files["report.html"] = out / "report" / "report.html"
    return FitOutputs(folder=out, params=out / "params.toml", report=out / "report", files=files)


def prediction_recordings(report: ValidationReport, data: ExperimentSet) -> dict[str, Any]:
    """Per record, the model's ``q`` beside the measured one, on the recording's own clock.

    Each :class:`~sensing.io.recording.Recording` holds ``/predicted/q`` (the simulation),
    ``/measured/q`` (``q`` at each mocap frame, NaN where a frame was dropped) and
    ``/smoothed/q`` (the RTS estimate the figures of merit compare with), fields ``q1 .. qn``
    [rad], stamped with the recording's own nanosecond clock: written as MCAP they overlay the
    recording's own topics in a viewer such as Foxglove.

    Returns
    -------
    dict
        File stem (the record's name, characters other than letters, digits, ``_ . -`` as ``_``)
        -> Recording, one per experiment.
    """
    import re

    from sensing.io.recording import Channel, Recording

    out: dict[str, Any] = {}
    for e, pred, mq in zip(data.experiments, report.predictions, data.measured_q):
        t_ns = int(e.source.get("t0_ns", 0)) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
        fields = tuple(f"q{i + 1}" for i in range(e.n_segments))
        chans = {name: Channel(t_ns, np.asarray(v, dtype=np.float64), unit="rad", fields=fields, kind="continuous",
                               source=name)
                 for name, v in (("/predicted/q", pred), ("/measured/q", mq), ("/smoothed/q", e.q))}
        stem = re.sub(r"[^A-Za-z0-9_.\-]+", "_", e.name).strip("_") or "record"
        base, k = stem, 2
        while stem in out:
            stem, k = f"{base}_{k}", k + 1
        out[stem] = Recording(chans, (), {"record": e.name, "file": str(e.source.get("file", ""))})
    return out


@dataclass(frozen=True)
class ValidationOutputs:
    """Where :func:`write_validation_outputs` put things."""

    folder: Path
    files: Mapping[str, Path]


def write_validation_outputs(
    out_dir: str | Path,
    report: ValidationReport,
    data: ExperimentSet,
    *,
    params_path: str | Path | None = None,
    force: bool = False,
    extra: Mapping[str, Any] | None = None,
    figures: bool = True,
    basis: str = "held-out",
) -> ValidationOutputs:
    """Write a validation into a new folder, atomically.

    ``basis`` (``"held-out"``, ``"in-sample"`` or ``"partly in-sample"``,
    :func:`sensing.pipeline.holdout.validation_basis`) labels every fit %: whether the fit saw these
    records.

    ``validation.json`` (per-segment RMSE, fit %, VAF, maximum error, residual whiteness, per
    record, the fit against the raw measurement, inputs with SHA-256, the params file),
    ``summary.md``, ``report.html``, the figures ``measured_vs_predicted.png``, ``residuals.png``,
    and per record ``predicted/<record>.mcap`` and ``predicted/<record>.csv``: the model's q beside
    the measured and smoothed q on the recording's clock (:func:`prediction_recordings`), to
    overlay on the recording in a viewer.

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    import sysid
    from sensing.pipeline.report import Report, plot_residuals
    from sysid.fileio import atomic_dir, sha256_file
    from sysid.identify.plots import plot_measured_vs_predicted, save_figure

    out = Path(out_dir)
    raw_fit = measured_fit_percent(report, data)
    exps = list(data.experiments)
    with atomic_dir(out, force=force) as tmp:
        files: dict[str, Path] = {}
        doc = {
            "softarm_version": sysid.__version__,
            "compared_with": "RTS-smoothed mocap q (Experiment.q)",
            "fit_basis": basis,
            **report.to_dict(),
            "fit_percent_vs_measured_q": raw_fit.tolist(),
            "params_file": None if params_path is None else {"file": str(params_path),
                                                             "sha256": sha256_file(params_path)},
            "inputs": [{"file": str(p), "sha256": sha256_file(p)} for p in data.inputs],
            "experiments": [dict(zip(["name", "file", "duration_s", "samples", "bridged", "known_load"], r))
                            for r in data.rows()],
            "estimation": dict(data.settings),
            "notes": list(data.notes),
            "occlusions": [dict(ev) for ev in data.occlusions],
            **dict(extra or {}),
        }
        _write_json(tmp / "validation.json", doc)
        files["validation.json"] = out / "validation.json"
        rows = [[str(i + 1), fmt_number(1e3 * report.rmse[i], 3), fmt_number(report.fit_percent[i], 4), fmt_number(raw_fit[i], 4),
                 fmt_number(report.vaf_percent[i], 4), fmt_number(1e3 * report.max_error[i], 3)] for i in range(report.rmse.size)]
        header = ["segment", "RMSE [mrad]", f"{basis} fit [%]", f"{basis} fit vs raw q [%]", "VAF [%]",
                  "max error [mrad]"]
        per = [[d["name"], *(fmt_number(v, 4) for v in d["fit_percent"])] for d in report.per_experiment]
        lines = [f"# softarm validate ({sysid.__version__})", "",
                 f"params: {params_path if params_path is not None else '(in memory)'}", "",
                 f"These records are {basis} for that fit "
                 + ("(the fit never saw them)." if basis == "held-out" else
                    "(the fit saw them: these figures are optimistic, not a validation)."), "",
                 "Simulated from rest with the recorded commands, compared with the smoothed mocap q "
                 "(fit = 100 (1 - |y - y_sim| / |y - mean y|)).", "", md_table(header, rows), "",
                 f"## Per record: {basis} fit [%] per segment", "",
                 md_table(["record", *[f"q{i + 1}" for i in range(report.rmse.size)]], per), ""]
        if data.occlusions:
            lines += ["## Splits and dropped pieces", ""] + [f"- {w}" for w in data.occlusion_lines()] + [""]
        (tmp / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        files["summary.md"] = out / "summary.md"
        from sensing.io.mcap_io import write_mcap
        from sensing.io.tables import write_csv

        (tmp / "predicted").mkdir()
        for stem, rec in prediction_recordings(report, data).items():
            for ext, writer in (("mcap", write_mcap), ("csv", write_csv)):
                writer(rec, tmp / "predicted" / f"{stem}.{ext}")
                files[f"predicted/{stem}.{ext}"] = out / "predicted" / f"{stem}.{ext}"
        if figures:
            html = Report("softarm validate", f"The identified arm simulated on {basis} records and compared "
                          "with the measured motion.",
                          provenance={"softarm version": sysid.__version__, "params": str(params_path),
                                      **{f"input {i + 1}": str(p) for i, p in enumerate(data.inputs)}})
            sec = html.section("Figures of merit")
            sec.table(header, rows, caption="Per segment, all records pooled.  'fit vs raw q' compares with the "
                                            "configuration measured at each frame, whose noise bounds it.")
            figs = {"measured_vs_predicted": plot_measured_vs_predicted(
                        exps, report.predictions, title="held-out records: measured q (dots), model (lines)"),
                    "residuals": plot_residuals(exps, report.predictions, title="held-out records: residuals")}
            for key, fig in figs.items():
                save_figure(fig, tmp / f"{key}.png", dpi=100)
                files[f"{key}.png"] = out / f"{key}.png"
                sec.figure(fig, {"measured_vs_predicted": "Measured (dots) and simulated (lines) q.",
                                 "residuals": "Measured minus simulated q."}[key])
            html.write(tmp / "report.html")
            files["report.html"] = out / "report.html"
    return ValidationOutputs(folder=out, files=files)

"""``softarm observe PARAMS RECORDING``: contact residuals, force estimates and events of a recording."""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.app import app, beside_manifests, check_output_path, err_console
from sysid.errors import FileFormatError, ParameterError
from sysid.fileio import atomic_dir, sha256_file

__all__ = ["observe", "parse_window"]

OUTPUT_FILES = ("residuals.mcap", "residuals.csv", "events.csv", "events.json", "thresholds.json")
"""What ``--out`` receives."""


def parse_window(text: str) -> tuple[float, float]:
    """``"START:END"`` [s] -> ``(start, end)``; a clear error otherwise."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError as err:
        raise ParameterError(f"--free {text!r}: expected START:END in seconds, e.g. --free 0:5") from err
    if not (math.isfinite(a) and math.isfinite(b) and b > a >= 0):
        raise ParameterError(f"--free {text!r}: expected 0 <= START < END [s]")
    return a, b


def _events_csv(events: Any) -> str:
    from sensing.contact.detect import EVENT_COLUMNS, events_table

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(EVENT_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in events_table(events):
        w.writerow({k: (repr(float(v)) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


def _fmt(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "-"
    return "inf" if not math.isfinite(x) else f"{x:.{digits}f}"


@app.command("observe")
def observe(
    params: Annotated[Path, typer.Argument(help="Identified arm: params.toml (from 'softarm fit').")],
    recording: Annotated[Path, typer.Argument(
        help="Recording with commands and frames (.mcap, .csv, ...; a session of several files: FILE1+FILE2).")],
    manifest: Annotated[Path | None, typer.Option(
        "--manifest", help="Manifest (TOML) naming the command and frame channels.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output folder (default: <recording stem>.observe in the current folder).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    observer: Annotated[str, typer.Option(
        "--observer", help="momentum (generalised momentum, 003), quasi-static (000) or dob-kf (a Kalman "
                           "filter with the arm as its model and the external torque as a state; "
                           "reads the frames directly, ignores --gain and --smoother).")] = "momentum",
    gain: Annotated[float, typer.Option("--gain", help="Observer gain K_O [1/s] (time constant 1/K_O).")] = 30.0,
    free: Annotated[str | None, typer.Option(
        "--free", help="Contact-free window START:END [s from the start] to calibrate thresholds on "
                       "(default 0:5 unless --calibration or --thresholds is given).")] = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="A free-motion recording of the same arm to calibrate thresholds on.")] = None,
    thresholds: Annotated[Path | None, typer.Option(
        "--thresholds", help="thresholds.json of an earlier run (no calibration).")] = None,
    method: Annotated[str | None, typer.Option(
        "--method", help="Detector: chi2 (whitened chi-square for --false-alarm-per-s, model-based isolation; "
                         "default) or the per-segment rules max / gaussian.")] = None,
    false_alarm_per_s: Annotated[float, typer.Option(
        "--false-alarm-per-s", help="chi2: wanted false events per second of free motion [1/s].")] = 1e-4,
    margin: Annotated[float | None, typer.Option(
        "--margin", help="max rule: threshold = margin x largest free-motion deviation (default 1.5; "
                         "giving it without --method selects max).")] = None,
    smoother: Annotated[str, typer.Option(
        "--smoother", help="State estimator: kalman (causal, the default: what the chi-square detector "
                           "is calibrated for; each event's plateau and peak force are then re-estimated "
                           "offline once it has ended), rts (offline) or savgol.")] = "kalman",
    configuration: Annotated[str | None, typer.Option(
        "--configuration", help="Use this channel as q [rad] instead of the frames.")] = None,
    change: Annotated[str, typer.Option(
        "--change", help="chi2: start rule of events: chi2 (the statistic over its threshold, the default) or "
                         "cusum (a CUSUM of the whitened innovations for the same false-alarm rate).")] = "chi2",
    lag_correction: Annotated[bool | None, typer.Option(
        "--lag-correction/--no-lag-correction",
        help="Take the causal state estimate's lag, as the fitted arm predicts it from the commands, out "
             "of the residual before calibrating and detecting (default: on with --smoother kalman and the "
             "momentum or quasi-static observer).")] = None,
) -> None:
    """Residuals, contact forces and contact events of RECORDING with the arm of PARAMS.

    Writes OUT/residuals.mcap and residuals.csv (observer/tau_ext, observer/ratio, contact/active,
    contact/segment, contact/force, contact/isolation, contact/statistic, contact/events, ...),
    events.csv, events.json (events with the chosen and runner-up segment and the margin,
    thresholds, settings, input checksums) and thresholds.json (the calibration's thresholds: with
    --thresholds they repeat this run; the chi2 detector keeps adding the free motion it sees, and
    events.json's settings hold its thresholds at the end), all at once (nothing is left
    half-written) and never over an existing folder without --force.
    """
    from sensing.contact.detect import Thresholds, events_json, observe_recording
    from sensing.contact.observer import load_params
    from sensing.io.mcap_io import write_mcap
    from sensing.io.sessions import read_recording_or_session, session_files
    from sensing.io.tables import write_csv

    files = session_files(recording)
    cal_files = session_files(calibration) if calibration is not None else []
    out_dir = out if out is not None else Path(f"{files[0].stem}.observe")
    check_output_path(out_dir, [params, *files, *cal_files, manifest, thresholds,
                                *beside_manifests([*files, *cal_files])], force=force)  # before reading
    given = [x for x in (free, calibration, thresholds) if x is not None]
    if len(given) > 1:
        raise ParameterError("give only one of --free, --calibration and --thresholds")
    arm = load_params(params)
    err_console.print(f"params {params}: {arm.name or 'arm'}, {arm.n_segments} segments", markup=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reader warnings are kept in the recording's metadata
        rec = read_recording_or_session(recording, manifest)
        cal = read_recording_or_session(calibration, manifest) if calibration is not None else None
    if method is None:
        method = "max" if margin is not None else "chi2"
    if method not in ("chi2", "max", "gaussian"):
        raise ParameterError(f"--method {method!r}: expected chi2, max or gaussian")
    if margin is not None and method != "max":
        raise ParameterError(f"--margin belongs to --method max, not {method}; leave it out or use --method max")
    if change not in ("chi2", "cusum"):
        raise ParameterError(f"--change {change!r}: expected chi2 or cusum")
    if change != "chi2" and method != "chi2":
        raise ParameterError(f"--change {change} belongs to the chi2 detector, not --method {method}; leave it out "
                             "or use --method chi2")
    kw: dict[str, Any] = {"observer": observer, "gain": gain, "method": method,
                          "margin": 1.5 if margin is None else margin, "false_alarm_per_s": false_alarm_per_s,
                          "smoother": smoother, "configuration": configuration, "lag_correction": lag_correction}
    if change != "chi2":
        kw["change"] = change
    if thresholds is not None:
        try:
            doc = json.loads(Path(thresholds).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise FileFormatError(f"{thresholds}: cannot read thresholds JSON ({err}); use a thresholds.json "
                                  "written by 'softarm observe'") from err
        kw["thresholds"] = Thresholds.from_dict(doc.get("thresholds", doc), source=str(thresholds))
        if lag_correction is None and isinstance(doc.get("lag_correction"), bool):
            # the residual the thresholds were calibrated on (files without the key: the default)
            kw["lag_correction"] = doc["lag_correction"] and smoother == "kalman" and observer in (
                "momentum", "quasi-static")
        calib_note = f"thresholds from {thresholds}"
    elif cal is not None:
        kw["calibration"] = cal
        calib_note = f"thresholds calibrated on {calibration}"
    else:
        window = parse_window(free if free is not None else "0:5")
        kw["calibration"] = window
        calib_note = f"thresholds calibrated on {window[0]:g}..{window[1]:g} s (assumed contact-free)"
    err_console.print(f"observing {recording} ({observer}, K_O = {gain:g} 1/s); {calib_note}", markup=False)
    report = observe_recording(arm, rec, **kw)
    inputs = [("params", params), ("recording", recording)] + [
        (k, p) for k, p in (("manifest", manifest), ("calibration", calibration), ("thresholds", thresholds))
        if p is not None]
    import sysid

    def described(p: Path) -> dict[str, Any]:
        entry: dict[str, Any] = {"path": str(p), "sha256": sha256_file(p) if Path(p).is_file() else None}
        parts = session_files(p)
        if parts != [Path(p)]:  # a session: every file with its checksum
            entry["files"] = [{"path": str(f), "sha256": sha256_file(f) if f.is_file() else None} for f in parts]
        return entry

    extra = {
        "provenance": {"softarm_version": sysid.__version__,
                       "inputs": {k: described(p) for k, p in inputs}},
        "settings": report.settings,
        "t_ref_ns": int(report.t_ref_ns),
    }
    res_rec = report.to_recording()
    with atomic_dir(out_dir, force=force) as tmp:
        write_mcap(res_rec, tmp / "residuals.mcap")
        write_csv(res_rec, tmp / "residuals.csv")
        (tmp / "events.csv").write_text(_events_csv(report.events), encoding="utf-8")
        # the calibration's thresholds (chi2: the detector then adds the free motion it sees, the end
        # state is in settings.thresholds_final): --thresholds with them repeats this run's events
        calibrated = report.initial_thresholds if report.initial_thresholds is not None else report.thresholds
        (tmp / "events.json").write_text(events_json(report.events, calibrated, extra), encoding="utf-8")
        (tmp / "thresholds.json").write_text(
            json.dumps({"format": "softarm.thresholds", "format_version": 1,
                        "lag_correction": bool(report.settings.get("lag_correction", False)),
                        "thresholds": calibrated.to_dict()}, indent=2) + "\n", encoding="utf-8")
    typer.echo(f"{len(report.events)} contact events")
    if report.events:
        from cli.inspect_cmd import format_table

        rows = [[_fmt(e.start_s), _fmt(e.end_s), str(e.segment + 1),
                 str(e.runner_up_segment + 1) if e.runner_up_segment >= 0 else "-", _fmt(e.margin, 1), e.isolation,
                 _fmt(e.mean_force_N[0]), _fmt(e.mean_force_N[1]), _fmt(e.peak_force_norm_N), _fmt(e.condition, 1)]
                for e in report.events]
        typer.echo(format_table(rows, ["start_s", "end_s", "segment", "runner_up", "margin", "isolation",
                                       "plateau_fx_N", "plateau_fy_N", "peak_N", "cond"]))
    err_console.print(f"wrote {out_dir}/ ({', '.join(OUTPUT_FILES)})", markup=False)

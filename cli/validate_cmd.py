"""``softarm validate PARAMS RECORDINGS...``: how well identified parameters predict held-out records.

Every recording goes through its manifest, mocap -> q and the RTS smoother (as for ``softarm
fit``); the arm of ``PARAMS`` (a params.toml) is simulated from rest with the recorded commands
and compared with the smoothed q: per-segment RMSE, fit %, VAF, maximum error and residual
whiteness, plus the fit against the q measured at each frame (whose noise bounds it).  A piece
after a split (an occlusion longer than ``--max-bridge-s``) starts from its measured state; every
split and dropped piece is a ``warning:`` line and listed in the outputs.  The output folder
(default: ``validation/`` beside PARAMS) holds ``validation.json``, ``summary.md``,
``report.html``, the figures and, per record, ``predicted/<record>.mcap`` and ``.csv``
(``/predicted/q`` beside ``/measured/q`` and ``/smoothed/q`` on the recording's clock, to overlay
in a viewer); it is built atomically and an existing one is replaced only with ``--force``.
Progress goes to stderr, a JSON summary to stdout.  Every fit % says whether it is held-out or
in-sample (``fit_basis``): a recording whose checksum is among the fit's inputs in PARAMS'
provenance is in-sample unless the fit held it out whole
(:func:`sensing.pipeline.holdout.validation_basis`).  A spatial params.toml (``[arm] model =
"spatial"``) is scored per coordinate ``(dx, dy, dL)`` of every segment (:mod:`cli.spatial_cmd`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, beside_manifests, check_output_path
from cli.fit_cmd import Stage, parse_straight

__all__ = ["validate"]


@app.command("validate")
def validate(
    params: Annotated[Path, typer.Argument(help="params.toml written by softarm fit.")],
    recordings: Annotated[list[Path], typer.Argument(help="Held-out recordings (not used in the fit).")],
    manifest: Annotated[list[Path] | None, typer.Option(
        "--manifest", help="Manifest TOML: once for all recordings or once per recording "
                           "(default: manifest.toml beside each).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output folder to create (default: validation/ beside PARAMS).")] = None,
    initial_state: Annotated[str, typer.Option(
        "--initial-state", help="rest (records start at rest, default) or measured.")] = "rest",
    smoother: Annotated[str, typer.Option("--smoother", help="rts (default), kalman or savgol.")] = "rts",
    max_bridge_s: Annotated[float, typer.Option(
        "--max-bridge-s", help="Longest mocap occlusion bridged \\[s]; longer ones split the record.")] = 0.2,
    min_duration_s: Annotated[float, typer.Option(
        "--min-duration-s", help="Pieces shorter than this \\[s] are dropped, with a warning.")] = 1.0,
    measurement_var: Annotated[float | None, typer.Option(
        "--measurement-var", metavar="RAD2", help="Noise variance of the measured q \\[rad^2] for the smoother "
                                                  "(default: estimated per record on its own stamps).")] = None,
    straight: Annotated[str | None, typer.Option(
        "--straight", help="T0:T1 \\[s from the start of each recording] where the arm is straight: calibrates "
                           "the bodies' axes (overrides \\[arm] straight_s).")] = None,
    q_checks: Annotated[bool, typer.Option(
        "--q-checks/--no-q-checks", help="Refuse a q that fails the mocap self-checks (default); "
                                         "--no-q-checks only warns.")] = True,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the report figures.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Simulate the arm of PARAMS on RECORDINGS and compare with the measured motion."""
    from sensing.pipeline import (
        load_experiments,
        measured_fit_percent,
        validate_arm,
        write_validation_outputs,
    )
    from sensing.pipeline.holdout import validation_basis
    from sysid.errors import ParameterError
    from sysid.fileio import sha256_file
    from sysid.identify.results import read_params_toml

    folder = out if out is not None else params.parent / "validation"
    check_output_path(folder, [params, *recordings, *(manifest or []), *beside_manifests(recordings)], force=force)
    if initial_state not in ("rest", "measured"):
        raise ParameterError(f"--initial-state: expected rest or measured, got {initial_state!r}")
    say = Stage()
    man = None if not manifest else (manifest[0] if len(manifest) == 1 else list(manifest))
    from cli.spatial_cmd import is_spatial_params, run_spatial_validate

    if is_spatial_params(params):  # [arm] model = "spatial": q = (dx, dy, dL) per segment
        if initial_state != "rest":
            raise ParameterError("--initial-state measured: a spatial arm is simulated from rest under each record's "
                                 "first command (as its fit simulates it); drop the option")
        run_spatial_validate(params, recordings, man, folder, figures=figures, force=force, say=say, load_options={
            "smoother": smoother, "max_bridge_s": max_bridge_s, "min_duration_s": min_duration_s,
            "measurement_var": measurement_var, "straight": parse_straight(straight),
            "q_checks": None if q_checks else "warn"})
        return
    arm, fit_extra = read_params_toml(params)
    data = load_experiments(recordings, man, smoother=smoother, max_bridge_s=max_bridge_s,
                            min_duration_s=min_duration_s, progress=say, straight=parse_straight(straight),
                            q_checks=None if q_checks else "warn", measurement_var=measurement_var)
    say(f"validate: simulating {arm.name or 'the arm'} on {len(data)} record(s)")
    report = validate_arm(arm, data, initial_state=initial_state)
    basis = validation_basis(fit_extra, [sha256_file(p) for p in data.inputs])  # did the fit see these records?
    say(f"validate: {basis} fit {[round(float(v), 2) for v in report.fit_percent]} % per segment"
        + ("" if basis == "held-out" else " (the fit saw these records: not a validation)"))
    paths = write_validation_outputs(folder, report, data, params_path=params, force=force, figures=figures,
                                     basis=basis,
                                     extra={"command": "softarm validate", "initial_state": initial_state,
                                            "smoother": smoother, "max_bridge_s": max_bridge_s,
                                            "min_duration_s": min_duration_s})
    say(f"wrote {paths.folder}/")
    typer.echo(json.dumps({
        "folder": str(paths.folder),
        "fit_basis": basis,
        "fit_percent": report.fit_percent.tolist(),
        "fit_percent_vs_measured_q": measured_fit_percent(report, data).tolist(),
        "rmse_rad": report.rmse.tolist(),
        "white": report.whiteness["white"],
        "occlusions": data.occlusion_lines(),
    }, indent=2))

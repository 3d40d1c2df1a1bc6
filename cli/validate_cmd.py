"""``softarm validate PARAMS RECORDINGS...``: how well identified parameters predict held-out records.

Every recording goes through its manifest, mocap -> q and the RTS smoother (as for ``softarm
fit``); the arm of ``PARAMS`` (a params.toml) is simulated from rest with the recorded commands
and compared with the smoothed q: per-segment RMSE, fit %, VAF, maximum error and residual
whiteness, plus the fit against the q measured at each frame (whose noise bounds it).  The
output folder (default: ``validation/`` beside PARAMS) holds ``validation.json``,
``summary.md``, ``report.html`` and the figures; it is built atomically and an existing one is
replaced only with ``--force``.  Progress goes to stderr, a JSON summary to stdout.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, beside_manifests, check_output_path
from cli.fit_cmd import Stage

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
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the report figures.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Simulate the arm of PARAMS on RECORDINGS and compare with the measured motion."""
    from sensing.pipeline.workflow import (
        load_experiments,
        measured_fit_percent,
        validate_arm,
        write_validation_outputs,
    )
    from sysid.errors import ParameterError
    from sysid.identify.results import read_params_toml

    folder = out if out is not None else params.parent / "validation"
    check_output_path(folder, [params, *recordings, *(manifest or []), *beside_manifests(recordings)], force=force)
    if initial_state not in ("rest", "measured"):
        raise ParameterError(f"--initial-state: expected rest or measured, got {initial_state!r}")
    say = Stage()
    arm, _ = read_params_toml(params)
    man = None if not manifest else (manifest[0] if len(manifest) == 1 else list(manifest))
    data = load_experiments(recordings, man, smoother=smoother, progress=say)
    say(f"validate: simulating {arm.name or 'the arm'} on {len(data)} record(s)")
    report = validate_arm(arm, data, initial_state=initial_state)
    paths = write_validation_outputs(folder, report, data, params_path=params, force=force, figures=figures,
                                     extra={"command": "softarm validate", "initial_state": initial_state,
                                            "smoother": smoother})
    say(f"wrote {paths.folder}/")
    typer.echo(json.dumps({
        "folder": str(paths.folder),
        "fit_percent": report.fit_percent.tolist(),
        "fit_percent_vs_measured_q": measured_fit_percent(report, data).tolist(),
        "rmse_rad": report.rmse.tolist(),
        "white": report.whiteness["white"],
    }, indent=2))

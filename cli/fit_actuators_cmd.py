"""``softarm fit-actuators RECORDINGS... --out DIR``: identify each actuator from command to output.

Each recording (any format ``softarm inspect`` reads) goes through its manifest (``--manifest``, or
``manifest.toml`` beside each): its ``[command.<j>]`` and ``[actuator_output.<j>]`` roles (chamber
pressure, tendon force, servo position).  No frames, segment lengths or arm are needed.  Each
actuator with an output gets ``alpha/(gamma s + 1)^2`` with a dead time and an offset, fitted on
the first ``1 - --holdout-fraction`` of every record (in-sample) and scored on the rest
(held-out).  ``DIR`` gets ``actuators.toml`` and ``report/`` (built in a temporary sibling and moved
into place; an existing ``DIR`` only with ``--force``, never over an input).  A JSON summary goes
to stdout.

``--models`` (default ``all``) also fits the nonlinear candidates of
:mod:`sysid.identify.actuator_models` (``asymmetric`` rise/fall time constants, ``saturating``
rate and range limits, ``hammerstein`` input map) on the same part, scores each on the held-out
part, and chooses one per actuator by held-out fit; every candidate is printed and written with
its labelled fits.  ``--increments`` predicts each record as a change from its first measured
output (a multi-turn servo), ``--initial output`` starts each record at rest at its first
measured output (a servo powered up away from its first goal).  The arm fit keeps holding the
linear model's gamma and dead time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, beside_manifests, check_output_path, err_console

__all__ = ["fit_actuators"]


def _grid(text: str | None) -> list[float] | None:
    """``"start:stop:count"`` or ``"a,b,c"`` [s]."""
    from sysid.errors import ParameterError

    if text is None:
        return None
    try:
        if ":" in text:
            a, b, n = text.split(":")
            import numpy as np

            return np.linspace(float(a), float(b), int(n)).tolist()
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as err:
        raise ParameterError(f"--dead-time-grid {text!r}: expected \"start:stop:count\" or \"a,b,c\" in seconds, "
                             'e.g. "0:1:51"') from err


@app.command("fit-actuators")
def fit_actuators(
    recordings: Annotated[list[Path], typer.Argument(help="Recordings with commands and actuator outputs.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder to create (actuators.toml + report/).")],
    manifest: Annotated[list[Path] | None, typer.Option(
        "--manifest", help="Manifest TOML: once for all recordings or once per recording "
                           "(default: manifest.toml beside each).")] = None,
    holdout_fraction: Annotated[float, typer.Option(
        "--holdout-fraction", help="Last fraction of each record held out for validation (default 0.3).")] = 0.3,
    dead_time_grid: Annotated[str | None, typer.Option(
        "--dead-time-grid", help='Dead times to search \\[s]: "start:stop:count" or "a,b,c" (default "0:1:51").')] = None,
    gamma_grid: Annotated[str | None, typer.Option(
        "--gamma-grid", help='Time constants to search \\[s] (default "0:0.5:41").')] = None,
    models: Annotated[str, typer.Option(
        "--models", help="Candidates to fit and choose between by held-out fit: comma-separated among linear, "
                         "asymmetric, saturating, hammerstein, or all (default all; linear alone is fastest).")] = "all",
    increments: Annotated[bool, typer.Option(
        "--increments/--shared-offset", help="Predict each record as a change from its first measured output, "
                                             "not with one offset for all (multi-turn servos).")] = False,
    initial: Annotated[str, typer.Option(
        "--initial", help="Where each record starts at rest: command (its first command) or output (its first "
                          "measured output, in command units: a servo).")] = "command",
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the report figure.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Identify each actuator's gain, time constant and dead time from its recorded output."""
    from sensing.pipeline.actuators import fit_actuators_held_out, load_actuator_data, write_actuator_outputs
    from sysid.identify.actuator_models import parse_model_kinds

    kinds = parse_model_kinds(models)

    check_output_path(out, [*recordings, *(manifest or []), *beside_manifests(recordings)], force=force)
    man = None if not manifest else (manifest[0] if len(manifest) == 1 else list(manifest))
    data = load_actuator_data(recordings, man)
    err_console.print(f"read {len(data.records)} record(s), {data.n_actuators} command(s)", markup=False)
    res = fit_actuators_held_out(data, holdout_fraction=holdout_fraction, dead_time_grid=_grid(dead_time_grid),
                                 gamma_grid=_grid(gamma_grid), models=kinds, increments=increments,
                                 initial=initial)
    f = res.fit
    for c, j in enumerate(res.actuators):
        err_console.print(
            f"actuator {j}: gain {f.gain[c]:.5g}, gamma {f.gamma[c]:.4f} s, dead time {f.dead_time[c]:.4f} s, "
            f"offset {f.offset[c]:.5g}; in-sample fit {f.fit_percent[c]:.2f} %, held-out fit "
            f"{res.held_out_fit_percent[c]:.2f} %", markup=False)
        for kind, cand in res.models.candidates[c].items():  # type: ignore[union-attr]
            mark = "  <- chosen" if kind == res.models.chosen[c] else ""  # type: ignore[union-attr]
            err_console.print(f"  candidate {kind}: in-sample fit {cand.in_sample_fit_percent:.2f} %, held-out fit "
                              f"{cand.held_out_fit_percent:.2f} % ({cand.model.n_parameters} parameters, "
                              f"{cand.seconds:.2f} s){mark}", markup=False)
    paths = write_actuator_outputs(out, res, data, force=force, figures=figures,
                                   extra={"command": "softarm fit-actuators", "holdout_fraction": holdout_fraction,
                                          "models": ",".join(kinds), "increments": increments, "initial": initial})
    err_console.print(f"wrote {paths['toml']} and {paths['report']}/", markup=False)
    typer.echo(json.dumps({
        "actuators_toml": str(paths["toml"]), "report": str(paths["report"]), "actuators": list(res.actuators),
        "gain": f.gain.tolist(), "gamma_s": f.gamma.tolist(), "dead_time_s": f.dead_time.tolist(),
        "offset": f.offset.tolist(), "in_sample_fit_percent": f.fit_percent.tolist(),
        "held_out_fit_percent": [None if x != x else float(x) for x in res.held_out_fit_percent],
        "holdout_fraction": res.holdout_fraction,
        "chosen_model": list(res.models.chosen),  # type: ignore[union-attr]
        "candidates": [{kind: {"in_sample_fit_percent": nan_none(cand.in_sample_fit_percent),
                               "held_out_fit_percent": nan_none(cand.held_out_fit_percent),
                               "n_parameters": cand.model.n_parameters, "fit_seconds": cand.seconds}
                        for kind, cand in per.items()} for per in res.models.candidates],  # type: ignore[union-attr]
    }, indent=2))


def nan_none(x: float) -> float | None:
    """NaN (no samples to score) as JSON null."""
    return None if x != x else float(x)

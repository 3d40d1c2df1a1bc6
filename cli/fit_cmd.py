"""``softarm fit RECORDINGS... --out DIR``: identify the arm; write ``params.toml`` and a report.

The recordings (any format ``softarm inspect`` reads) go through the manifest (``--manifest``, or
``manifest.toml`` beside each file), mocap -> q, the RTS smoother and into the identification of
:func:`sensing.pipeline.fit.fit_arm`.  Settings come from, in order: the defaults, ``--settings
FILE.toml`` (its ``[fit]`` table; keys as :class:`sensing.pipeline.settings.FitSettings`), then the options
given.  The absolute scale of stiffness, damping and gains needs a reference on a level plane:
``--known-load REC`` (a recording with a known load role in its manifest; ``--load-manifest``
once for all of them, each ``[load.<name>]`` keyed to its recording by ``file``, or once per
recording, in order) or ``--known-stiffness K``.  Occlusions up
to ``--max-bridge-s`` (default 0.2 s) are bridged; longer ones split a record, and pieces under
``--min-duration-s`` are dropped, each reported in a ``warning:`` line, the JSON summary and the
report.  Where the manifest names every actuator's output
(``[actuator_output.<j>]``: chamber pressure, tendon force, servo position), each actuator's
``alpha/(gamma s + 1)^2`` is first fitted from command to output and the arm fit holds those time
constants (``--actuator-outputs off`` to ignore them); ``--actuators FILE`` holds them (and
each actuator's own dead time) from the ``actuators.toml`` that ``softarm fit-actuators``
wrote instead, and params.toml records that file and its SHA-256.  Data that cannot identify what was asked (no excitation, an actuator
never commanded, ...) are refused with one line and exit code 2.

``DIR`` is built in a temporary sibling and moved into place when complete; an existing ``DIR``
is replaced only with ``--force``, and never when it is, holds or lies inside an input (checked
before anything is read).  The wall times go to ``report/timings.json`` only, so that with
``SOURCE_DATE_EPOCH`` set two runs write the same bytes everywhere else.  Progress goes to stderr,
a JSON summary to stdout.

A part of the records is held out of the fit by default and the model scored there
(:mod:`sensing.pipeline.holdout`: the least excited of three or more step records whole, else the
last 30 % of each record with a command change there; ``--holdout FRACTION``, ``--no-holdout``).
Every fit % says which it is: ``in_sample_fit_percent`` and ``held_out_fit_percent`` in the JSON
summary, the same keys in ``[metrics]`` of params.toml, labelled tables in the report.  When the
model does not fit the data (residuals not white, above the noise, records that disagree, held-out
error above the in-sample one: :mod:`sysid.identify.mismatch`) ``model_mismatch`` is true and
the intervals are marked as not to be trusted.

A manifest with ``[arm] model = "spatial"`` (a pneumatic trunk, ``q = (dx, dy, dL)`` per segment,
:mod:`sensing.io.manifest_spatial`) routes to the spatial fit (:mod:`cli.spatial_cmd`): masses from
``--mass-kg`` or ``--arm``, gravity from the manifest, the same held-out rules, ``params.toml`` a
spatial parameter file with intervals and the mismatch flag.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.app import app, beside_manifests, check_output_path, err_console

__all__ = ["fit", "Stage", "settings_from_options", "parse_straight"]


class Stage:
    """Progress lines with the elapsed time, on stderr."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        err_console.print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", markup=False, soft_wrap=True)


def settings_from_options(settings_file: Path | None, options: dict[str, Any]) -> Any:
    """:class:`~sensing.pipeline.settings.FitSettings`: defaults, then the file, then the options that were given."""
    from sensing.pipeline.settings import FitSettings

    base = FitSettings.load(settings_file) if settings_file is not None else FitSettings()
    return FitSettings.from_dict({k: v for k, v in options.items() if v is not None}, base=base)


def parse_straight(text: str | None) -> tuple[float, float] | None:
    """``"T0:T1"`` [s from the start of each recording] -> ``(t0, t1)``; ``None`` stays ``None``."""
    from sysid.errors import ParameterError

    if text is None:
        return None
    try:
        t0, t1 = (float(p) for p in text.split(":"))
    except ValueError:
        raise ParameterError(f"--straight {text!r}: expected T0:T1 in seconds from the start, e.g. 0:0.5") from None
    if not 0.0 <= t0 < t1:
        raise ParameterError(f"--straight {text!r}: expected 0 <= T0 < T1 [s], e.g. 0:0.5")
    return t0, t1


def _manifest_arg(manifest: list[Path] | None) -> Any:
    if not manifest:
        return None
    return manifest[0] if len(manifest) == 1 else list(manifest)


@app.command("fit")
def fit(
    recordings: Annotated[list[Path], typer.Argument(help="Step-response recordings (.mcap, .csv, ...).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder to create (params.toml + report/).")],
    manifest: Annotated[list[Path] | None, typer.Option(
        "--manifest", help="Manifest TOML: once for all recordings or once per recording "
                           "(default: manifest.toml beside each).")] = None,
    known_load: Annotated[list[Path] | None, typer.Option(
        "--known-load", help="Recording with a known load (its manifest has a \\[load.<name>] role); repeatable.")] = None,
    load_manifest: Annotated[list[Path] | None, typer.Option(
        "--load-manifest", help="Manifest of the --known-load recordings: once for all (its \\[load.<name>] "
                                "tables keyed to their recording with file = \"NAME.mcap\") or once per "
                                "--known-load, in the same order (default: manifest.toml beside each).")] = None,
    mass_kg: Annotated[list[float] | None, typer.Option(
        "--mass-kg", help="Segment mass \\[kg]: once for all segments or once per segment.")] = None,
    gravity: Annotated[tuple[float, float] | None, typer.Option(
        "--gravity", help="Gravity (gx, gy) in the base frame \\[m/s^2]; default: level plane.")] = None,
    arm: Annotated[Path | None, typer.Option(
        "--arm", help="params.toml with the geometry, masses, gravity and actuation (tendon routing).")] = None,
    settings_file: Annotated[Path | None, typer.Option(
        "--settings", help="TOML with a \\[fit] table of settings (see the docs); options override it.")] = None,
    gamma_grid: Annotated[str | None, typer.Option(
        "--gamma-grid", help='Actuator time constants to search \\[s]: "start:stop:count" or "a,b,c".')] = None,
    dead_time_grid: Annotated[str | None, typer.Option(
        "--dead-time-grid", help='Dead times to search \\[s] (default "0": none); more than one value: each '
                                 'actuator\'s own is identified.')] = None,
    share_dead_time: Annotated[bool | None, typer.Option(
        "--share-dead-time/--per-actuator-dead-time",
        help="One dead time for all actuators (default: one per actuator).")] = None,
    per_segment_stiffness: Annotated[bool | None, typer.Option(
        "--per-segment-stiffness/--shared-stiffness", help="One stiffness per segment (default: shared).")] = None,
    per_segment_damping: Annotated[bool | None, typer.Option(
        "--per-segment-damping/--shared-damping", help="One damping per segment (default: shared).")] = None,
    share_gamma: Annotated[bool | None, typer.Option(
        "--share-gamma/--per-actuator-gamma", help="One actuator time constant for all actuators.")] = None,
    gamma_mode: Annotated[str | None, typer.Option(
        "--gamma-mode", help="Spatial arms: chamber (default: one time constant per chamber), segment or shared.")
    ] = None,
    known_stiffness: Annotated[float | None, typer.Option(
        "--known-stiffness", help="Known stiffness \\[N m/rad] fixing the absolute scale.")] = None,
    known_damping: Annotated[float | None, typer.Option(
        "--known-damping", help="Known damping \\[N m s/rad] fixing the absolute scale.")] = None,
    known_segment: Annotated[int | None, typer.Option(
        "--known-segment", help="Segment (1-based) of the known value with per-segment parameters.")] = None,
    q_source: Annotated[str | None, typer.Option(
        "--q-source", help="measured (default: q at each mocap frame) or smoothed (the RTS estimate).")] = None,
    n_refine: Annotated[int | None, typer.Option(
        "--n-refine", help="Best grid points refined by output error (default 2).")] = None,
    max_nfev: Annotated[int | None, typer.Option("--max-nfev", help="Evaluations per refinement (default 60).")] = None,
    bootstrap: Annotated[int | None, typer.Option(
        "--bootstrap", help="Bootstrap refits over the records for extra intervals (default 0).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the bootstrap (default 0).")] = None,
    initial_state: Annotated[str | None, typer.Option(
        "--initial-state", help="rest (records start at rest, default) or measured.")] = None,
    swap_check: Annotated[bool | None, typer.Option(
        "--swap-check/--no-swap-check", help="Also refine from d/k and gamma exchanged (default: on).")] = None,
    actuator_outputs: Annotated[str | None, typer.Option(
        "--actuator-outputs", help="auto (default: fit gamma from the recorded actuator outputs, "
                                   "\\[actuator_output.j] roles, when every actuator has one) or off.")] = None,
    actuators_file: Annotated[Path | None, typer.Option(
        "--actuators", help="actuators.toml from softarm fit-actuators: hold its gamma and each "
                            "actuator's dead time in the arm fit.")] = None,
    max_bridge_s: Annotated[float | None, typer.Option(
        "--max-bridge-s", help="Longest mocap occlusion bridged \\[s] (default 0.2); longer ones split the record.")] = None,
    min_duration_s: Annotated[float | None, typer.Option(
        "--min-duration-s", help="Pieces shorter than this \\[s] are dropped, with a warning (default 1).")] = None,
    measurement_var: Annotated[float | None, typer.Option(
        "--measurement-var", metavar="RAD2", help="Noise variance of the measured q \\[rad^2] for the smoother "
                                                  "(default: estimated per record on its own stamps).")] = None,
    smoother: Annotated[str, typer.Option("--smoother", help="rts (default), kalman or savgol.")] = "rts",
    straight: Annotated[str | None, typer.Option(
        "--straight", help="T0:T1 \\[s from the start of each recording] where the arm is straight: calibrates "
                           "the bodies' axes (overrides \\[arm] straight_s).")] = None,
    q_checks: Annotated[bool, typer.Option(
        "--q-checks/--no-q-checks", help="Refuse a q that fails the mocap self-checks (default); "
                                         "--no-q-checks only warns.")] = True,
    holdout: Annotated[str | None, typer.Option(
        "--holdout", metavar="auto|FRACTION", help="What the fit keeps out to score the model on: auto (default: "
                                                   "the least excited of 3+ step records whole, else the last 30 % "
                                                   "of each record with a command change there) or FRACTION "
                                                   "(the last FRACTION of each such record).")] = None,
    no_holdout: Annotated[bool, typer.Option(
        "--no-holdout", help="Fit every record whole (every fit % is then in-sample).")] = False,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the report figures.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
) -> None:
    """Identify stiffness, damping, actuator gains and time constants from RECORDINGS."""
    from sensing.pipeline import arm_guess, fit_arm, load_experiments, write_fit_outputs
    from sensing.pipeline.actuators import read_actuators_toml
    from sysid.errors import DataError

    # refuse before reading anything: an output over or inside an input, of the wrong kind, or existing
    check_output_path(out, [*recordings, *(manifest or []), *(known_load or []), *(load_manifest or []), arm,
                            settings_file, actuators_file,
                            *beside_manifests([*recordings, *(known_load or [])])], force=force)
    held = read_actuators_toml(actuators_file) if actuators_file is not None else None  # its form, before the data
    if no_holdout and holdout is not None:
        raise DataError(f"--holdout {holdout} and --no-holdout: give one of them")
    from sensing.pipeline.spatial_load import is_spatial_manifest

    if is_spatial_manifest(_manifest_arg(manifest) if manifest else (beside_manifests(recordings[:1]) or None)):
        from cli.spatial_cmd import refuse_planar_options, run_spatial_fit

        refuse_planar_options({"--known-load": known_load, "--load-manifest": load_manifest, "--gravity": gravity,
                               "--settings": settings_file, "--share-dead-time": share_dead_time,
                               "--per-segment-stiffness": per_segment_stiffness,
                               "--per-segment-damping": per_segment_damping, "--share-gamma": share_gamma,
                               "--known-stiffness": known_stiffness, "--known-damping": known_damping,
                               "--known-segment": known_segment, "--q-source": q_source, "--n-refine": n_refine,
                               "--initial-state": initial_state, "--swap-check": swap_check,
                               "--actuator-outputs": actuator_outputs, "--actuators": actuators_file})
        run_spatial_fit(recordings, out, _manifest_arg(manifest), mass_kg=mass_kg, arm=arm,
                        holdout="none" if no_holdout else (holdout or "auto"), figures=figures, force=force,
                        load_options={"smoother": smoother, "max_bridge_s": max_bridge_s if max_bridge_s is not None
                                      else 0.2, "min_duration_s": min_duration_s if min_duration_s is not None else 1.0,
                                      "measurement_var": measurement_var, "straight": parse_straight(straight),
                                      "q_checks": None if q_checks else "warn"},
                        fit_options={"gamma_grid": gamma_grid, "dead_time_grid": dead_time_grid,
                                     "gamma_mode": gamma_mode, "max_nfev": max_nfev, "bootstrap": bootstrap,
                                     "seed": seed}, say=Stage())
        return
    if gamma_mode is not None:
        raise DataError("--gamma-mode: for spatial arms only (manifest [arm] model = \"spatial\"); planar arms take "
                        "--share-gamma/--per-actuator-gamma")
    say = Stage()
    settings = settings_from_options(settings_file, {
        "gamma_grid": gamma_grid, "dead_time_grid": dead_time_grid,
        "share_stiffness": None if per_segment_stiffness is None else not per_segment_stiffness,
        "share_damping": None if per_segment_damping is None else not per_segment_damping,
        "share_gamma": share_gamma, "share_dead_time": share_dead_time,
        "known_stiffness": known_stiffness, "known_damping": known_damping,
        "known_segment": known_segment, "q_source": q_source, "n_refine": n_refine, "max_nfev": max_nfev,
        "n_bootstrap": bootstrap, "seed": seed, "initial_state": initial_state, "swap_check": swap_check,
        "actuator_outputs": actuator_outputs, "max_bridge_s": max_bridge_s, "min_duration_s": min_duration_s,
        "measurement_var": measurement_var, "holdout": "none" if no_holdout else holdout,
    })
    estimation = {"smoother": smoother}
    gaps = {"max_bridge_s": settings.max_bridge_s, "min_duration_s": settings.min_duration_s,
            "q_checks": None if q_checks else "warn", "measurement_var": settings.measurement_var}
    data = load_experiments(recordings, _manifest_arg(manifest), smoother=smoother, progress=say,
                            straight=parse_straight(straight), **gaps)
    if load_manifest and not known_load:
        raise DataError("--load-manifest without --known-load: give the known-load recordings it describes")
    if known_load:
        loads = load_experiments(known_load, _manifest_arg(load_manifest), smoother=smoother, progress=say,
                                 check_load_files=recordings, **gaps)
        if loads.n_known_load < len(loads):
            bad = [e.name for e in loads.experiments if e.f_ext is None]
            raise DataError(f"--known-load {', '.join(bad)}: no load role; its manifest needs a [load.<name>] table "
                            "with channel, segment and arc_length_m (or give it as an ordinary recording)")
        data = data + loads
    guess = arm_guess(data, masses_kg=(mass_kg[0] if mass_kg and len(mass_kg) == 1 else mass_kg),
                      gravity=gravity, params=arm)
    # a file with another actuator count than the arm's is refused there
    result = fit_arm(data, guess, settings, progress=say, actuators=held)
    paths = write_fit_outputs(out, result, data, force=force, figures=figures, extra_settings={
        "command": "softarm fit", "estimation_options": estimation,
        "masses_from": str(arm) if arm is not None else "--mass-kg",
        **({"actuators_from": held.to_dict()} if held is not None else {}),
    })
    say(f"wrote {paths.params} and {paths.report}/")
    p = result.params
    typer.echo(json.dumps({
        "params": str(paths.params), "report": str(paths.report),
        "stiffness_Nm_per_rad": p.stiffness.tolist(), "damping_Nms_per_rad": p.damping.tolist(),
        "gain_per_unit": p.actuation.gain.tolist(), "gamma_s": p.actuation.gamma.tolist(),
        "scale_weakly_identified": result.result.scale_weakly_identified,
        "scale_fixed_by_reference": bool(result.result.diagnostics.get("scale_fixed_by_reference", False)),
        "occlusions": data.occlusion_lines(),
        "in_sample_fit_percent": result.fit_report.fit_percent.tolist(),
        "held_out_fit_percent": None if result.held_out is None else result.held_out.fit_percent.tolist(),
        "held_out_noise_ceiling_fit_percent": result.result.metrics.get("held_out_noise_ceiling_fit_percent"),
        "held_out": result.result.metrics.get("holdout", {}).get("note"),
        "model_mismatch": bool(result.result.diagnostics.get("model_mismatch", False)),
        "intervals_reliable": bool(result.result.diagnostics.get("interval_check", {}).get("reliable", False)),
        "gamma_from_actuator_outputs": result.actuators is not None and held is None,
        "gamma_from_file": str(actuators_file) if actuators_file is not None else None,
        "warnings": list(result.warnings), "seconds": result.seconds,
    }, indent=2))

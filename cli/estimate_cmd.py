"""``softarm estimate MODEL_DIR RECORDING``: the configuration estimated from raw sensors.

Runs the model folder written by ``softarm train-sensor`` over the recording's raw sensor
channel(s) (the card's, or ``--sensor-topic``; with ``--manifest`` the roles ``sensor/<k>``: only
the manifest's sensors are used, so a recording without the mocap the model was trained on will do) and
writes ``q̂(t)`` beside the input as ``<stem>.qhat.mcap`` (channel ``/estimate/q``; other targets
``/estimate/targets``, fields such as ``truth_tip_x``) and ``<stem>.qhat.csv`` (``--out FILE.mcap``
puts them elsewhere: the CSV beside it with the suffix ``.csv``).  RECORDING may be a session of
several files, ``s3.mcap+s3.c3d`` (:mod:`sensing.io.sessions`; ``manifest.toml`` beside the first
file when no ``--manifest`` is given): the outputs then go beside its first file, named after it,
on the session's clock (the first file's).  Existing outputs are replaced only with ``--force``,
never an input; the two paths are printed on stdout.

The estimates are stamped on the mocap clock (sensor stamp minus the clock offset) when the
offset is known: ``--clock-offset`` (declared; 0 for one clock), else the manifest's
``sensor_clock_offset_s``, else the offset estimated on the session's calibration stretch
(``--calibrate REC[:T0:T1]``, by the card's clock method unless ``--clock-method`` says otherwise,
or the one recorded in ``--calibrate FILE.json``), else the model
card's (the training recordings' offset, when they agreed); otherwise they stay on the sensor
clock, next to the raw topics.  The clock used is printed on stderr.

Sensor inputs far from the model's training inputs (another unit, another channel order, a
recalibrated sensor; see :func:`sensing.sensors.export.check_inputs`) give one warning naming the
columns; ``--strict`` refuses them instead (exit 2).

A model trained with ``--session-calibration`` needs the session's calibration
(:mod:`cli.calibration_opts`): ``--calibrate REC[:T0:T1]`` (a stretch with mocap, about 10 s),
``--calibrate FILE.json`` (saved earlier with ``--save-calibration``) or ``--calibrate-rest T0:T1``
(a straight pose held still: offsets only).  Without one, or where the calibration leaves
channels that disagree with the others beyond what the model saw in training
(:mod:`sensing.sensors.shift`), one warning names those channels (``--strict``: exit 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, beside_manifests, check_output_path, err_console

__all__ = ["estimate", "output_paths"]


def output_paths(recording: Path, out: Path | None = None) -> tuple[Path, Path]:
    """``<stem>.qhat.mcap`` and ``<stem>.qhat.csv`` beside the recording (a session ``a.mcap+b.c3d``:
    beside its first file, named after it), or ``out`` and ``out`` with ``.csv``."""
    from sensing.io.sessions import session_files

    if out is not None:
        return out, out.with_suffix(".csv")
    recording = session_files(recording)[0]
    stem = recording.name[: -len(recording.suffix)] if recording.suffix else recording.name
    return recording.with_name(f"{stem}.qhat.mcap"), recording.with_name(f"{stem}.qhat.csv")


@app.command("estimate")
def estimate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder written by softarm train-sensor.")],
    recording: Annotated[Path, typer.Argument(
        help="Recording with the raw sensor channel(s), or a session FILE1+FILE2.")],
    manifest: Annotated[Path | None, typer.Option("--manifest", help="Manifest TOML naming the roles.")] = None,
    sensor_topic: Annotated[list[str] | None, typer.Option(
        "--sensor-topic", help="Sensor channel(s) to use instead of the model card's (repeatable).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output MCAP file (default: <stem>.qhat.mcap beside RECORDING); the CSV goes beside it.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Refuse sensor inputs far from the training inputs instead of warning.")] = False,
    calibrate: Annotated[str | None, typer.Option(
        "--calibrate", help="REC[:T0:T1]: calibrate this session on a recording with mocap (T0..T1 [s] from its "
                            "start, about 10 s), or FILE.json saved by --save-calibration.")] = None,
    calibrate_rest: Annotated[str | None, typer.Option(
        "--calibrate-rest", help="T0:T1 [s] from the first sensor sample of RECORDING, the arm held straight and still: "
                                 "calibrates the offsets only.")] = None,
    save_calibration: Annotated[Path | None, typer.Option(
        "--save-calibration", help="Write the session's calibration as JSON (for --calibrate FILE.json).")] = None,
    clock_offset: Annotated[float | None, typer.Option(
        "--clock-offset", help="Sensor stamp minus mocap stamp [s] of RECORDING (0: one clock); default: the "
                               "manifest's sensor_clock_offset_s, else the model card's.")] = None,
    clock_method: Annotated[str | None, typer.Option(
        "--clock-method", help="How --calibrate REC estimates the clock offset: lag-model (the sensors' own lag "
                               "separated from it) or xcorr (cross-correlation alone: it includes that lag); "
                               "default: the model card's (how its training recordings were aligned).")] = None,
) -> None:
    """Estimate the configuration q̂(t) of RECORDING with the model in MODEL_DIR (MCAP + CSV outputs)."""
    from sensing.io.mcap_io import write_mcap
    from sensing.io.sessions import manifest_for, read_recording_or_session, session_files
    from sensing.io.tables import write_csv
    from sensing.sensors.export import estimate_recording, load_model

    mcap_out, csv_out = output_paths(recording, out)
    if out is not None and out.suffix.lower() != ".mcap":
        from sysid.errors import ParameterError

        raise ParameterError(f"--out {out}: expected a file name ending in .mcap (the CSV goes beside it)")
    files = session_files(recording)
    from sensing.sensors.dataset import CLOCK_METHODS

    if clock_method is not None and clock_method not in CLOCK_METHODS:
        from sysid.errors import ParameterError

        raise ParameterError(f"--clock-method: expected {' or '.join(CLOCK_METHODS)}, got {clock_method!r}")
    from cli.calibration_opts import parse_calibrate, session_map

    cal_inputs = session_files(parse_calibrate(calibrate)[0]) if calibrate else []
    for path in (mcap_out, csv_out, *([save_calibration] if save_calibration else [])):  # before reading anything
        check_output_path(path, [model_dir, *files, *cal_inputs, manifest, *beside_manifests(files)], force=force,
                          kind="file")
    loaded = load_model(model_dir)
    err_console.print(f"reading {recording}", markup=False, soft_wrap=True)
    # reader warnings (a damaged file) are shown once, as "warning: ..." lines (cli.main)
    man = manifest_for(recording, manifest)
    if man is not None:  # only the sensor roles: the frames, commands, ... need not be in RECORDING
        man = dataclasses.replace(man, commands=(), frames=(), actuator_outputs=(), loads=())
    rec = read_recording_or_session(recording, man)
    channels = list(sensor_topic) if sensor_topic else None
    if channels is None and "manifest" in rec.metadata:  # roles sensor/<k> (also a session's beside manifest)
        from sensing.sensors.dataset import find_sensors

        channels = find_sensors(rec)
    name = "+".join(f.name for f in files)
    calibration = session_map(loaded.card, rec, calibrate=calibrate, calibrate_rest=calibrate_rest,
                              manifest=manifest, sensor_channels=channels, name=name, clock_method=clock_method)
    if save_calibration is not None:
        if calibration is None:
            from sysid.errors import ParameterError

            raise ParameterError("--save-calibration: nothing to save; give --calibrate REC[:T0:T1] or --calibrate-rest")
        calibration.save(save_calibration)
        err_console.print(f"calibration written to {save_calibration}", markup=False, soft_wrap=True)
    if clock_offset is not None and not math.isfinite(clock_offset):
        from sysid.errors import ParameterError

        raise ParameterError(f"--clock-offset: expected a finite number of seconds, got {clock_offset}")
    from sensing.sensors.clock import output_clock_offset

    quality = getattr(calibration, "quality", None) or {}
    offset, offset_from = output_clock_offset(loaded.card, rec, clock_offset, calibrated=quality.get("clock_offset_s"))
    result = estimate_recording(loaded, rec, sensor_channels=channels, name=name, strict=strict,
                                calibration=calibration, clock_offset_s=offset)
    result.metadata["estimate"]["clock_offset_from"] = offset_from if offset is not None else None
    existed = csv_out.exists()
    write_csv(result, csv_out, force=force)
    try:
        write_mcap(result, mcap_out, force=force)
    except BaseException:
        if not existed:  # leave no half result behind
            with contextlib.suppress(FileNotFoundError):
                csv_out.unlink()
        raise
    ch = next(iter(result.channels.values()))
    n_ok = int(ch.valid.sum())
    err_console.print(f"estimated {ch.width} targets at {n_ok} of {ch.n_samples} samples "
                      f"(the first {loaded.window - 1} lack history)", markup=False)
    info = result.metadata["estimate"]
    err_console.print(
        f"stamped on the mocap clock: sensor stamps minus the clock offset {1e3 * info['clock_offset_s']:+.2f} ms "
        f"(from the {info['clock_offset_from']})" if info["clock"] == "reference" else
        "stamped on the sensor clock: no clock offset known (the training recordings' offsets differ); "
        "--clock-offset puts the estimates on the mocap clock", markup=False, soft_wrap=True)
    typer.echo(str(mcap_out))
    typer.echo(str(csv_out))

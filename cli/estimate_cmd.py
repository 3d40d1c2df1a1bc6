"""``softarm estimate MODEL_DIR RECORDING``: the configuration estimated from raw sensors.

Runs the model folder written by ``softarm train-sensor`` over the recording's raw sensor
channel(s) (the card's, or ``--sensor-topic``; with ``--manifest`` the roles ``sensor/<k>``) and
writes ``q̂(t)`` beside the input as ``<stem>.qhat.mcap`` (channel ``/estimate/q``, on the sensor
clock, so it can be viewed next to the raw topics) and ``<stem>.qhat.csv`` (``--out FILE.mcap``
puts them elsewhere: the CSV beside it with the suffix ``.csv``).  Existing outputs are replaced
only with ``--force``, never an input; the two paths are printed on stdout.

Sensor inputs far from the model's training inputs (another unit, another channel order, a
recalibrated sensor; see :func:`sensing.sensors.export.check_inputs`) give one warning naming the
columns; ``--strict`` refuses them instead (exit 2).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, check_output_path, err_console

__all__ = ["estimate", "output_paths"]


def output_paths(recording: Path, out: Path | None = None) -> tuple[Path, Path]:
    """``<stem>.qhat.mcap`` and ``<stem>.qhat.csv`` beside the recording, or ``out`` and ``out`` with ``.csv``."""
    if out is not None:
        return out, out.with_suffix(".csv")
    stem = recording.name[: -len(recording.suffix)] if recording.suffix else recording.name
    return recording.with_name(f"{stem}.qhat.mcap"), recording.with_name(f"{stem}.qhat.csv")


@app.command("estimate")
def estimate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder written by softarm train-sensor.")],
    recording: Annotated[Path, typer.Argument(help="Recording with the raw sensor channel(s).")],
    manifest: Annotated[Path | None, typer.Option("--manifest", help="Manifest TOML naming the roles.")] = None,
    sensor_topic: Annotated[list[str] | None, typer.Option(
        "--sensor-topic", help="Sensor channel(s) to use instead of the model card's (repeatable).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output MCAP file (default: <stem>.qhat.mcap beside RECORDING); the CSV goes beside it.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Refuse sensor inputs far from the training inputs instead of warning.")] = False,
) -> None:
    """Estimate the configuration q̂(t) of RECORDING with the model in MODEL_DIR (MCAP + CSV outputs)."""
    from sensing.io import read_recording
    from sensing.io.mcap_io import write_mcap
    from sensing.io.tables import write_csv
    from sensing.sensors.export import estimate_recording, load_model

    mcap_out, csv_out = output_paths(recording, out)
    if out is not None and out.suffix.lower() != ".mcap":
        from sysid.errors import ParameterError

        raise ParameterError(f"--out {out}: expected a file name ending in .mcap (the CSV goes beside it)")
    for path in (mcap_out, csv_out):  # before reading anything: never over an input, nor over a folder
        check_output_path(path, [model_dir, recording, manifest], force=force, kind="file")
    loaded = load_model(model_dir)
    err_console.print(f"reading {recording}", markup=False, soft_wrap=True)
    # reader warnings (a damaged file) are shown once, as "warning: ..." lines (cli.main)
    rec = read_recording(recording, manifest=manifest) if manifest is not None else read_recording(recording)
    channels = list(sensor_topic) if sensor_topic else None
    if channels is None and manifest is not None:
        from sensing.sensors.dataset import find_sensors

        channels = find_sensors(rec)
    result = estimate_recording(loaded, rec, sensor_channels=channels, name=recording.name, strict=strict)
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
    typer.echo(str(mcap_out))
    typer.echo(str(csv_out))

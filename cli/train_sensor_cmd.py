"""``softarm train-sensor RECORDINGS... --out MODEL_DIR``: learn a sensor-to-configuration regressor.

The recordings hold the raw soft-sensor channel(s) and the mocap frames of the segment ends; a
recording may be a session of several files, ``s1.mcap+s1.c3d`` (sensors in one, mocap in the
other: :mod:`sensing.io.sessions`, with the ``[[source]] offset_s`` of the manifest, or of
``manifest.toml`` beside the first file when no ``--manifest`` is given).
Which channels play which role comes from, in order:

1. explicit options: ``--sensor-topic`` (repeatable: columns concatenated in order), ``--frames``
   (segment ends, base to tip, repeatable), ``--base-frame``, ``--target`` (repeatable:
   ``configuration`` or a channel name such as a tip position or a load cell);
2. a manifest (``--manifest arm.toml``, see :mod:`sensing.io.manifest`): its ``sensors`` become
   ``sensor/<k>``, its frames ``frame/<j>`` (0 = base), its loads ``load/<name>``, and its
   ``[arm] lengths_m`` give the segment rest lengths; the channels it does not name stay
   available as targets under their own names, as recorded (``--target tip``);
3. the conventions ``/sensors/raw`` and ``/tf/seg<i>``.

The sensor clock's offset from the mocap clock is declared by ``--clock-offset`` (or the
manifest's ``sensor_clock_offset_s``; ``--max-offset 0`` for one clock), else estimated on each
recording's training blocks only (``--clock-method lag-model``, the default: fitted jointly with the
sensors' own lag, so the targets are aligned on the true clock; ``xcorr``: cross-correlation
alone, whose offset includes that lag; recorded in the card); a ``--holdout`` recording is never aligned with its own targets
but takes the training recordings' median (with a warning when they disagree), and that median
goes into the card when they agree, for ``softarm estimate`` to stamp its output on the mocap clock.

The configuration target needs the segment rest lengths (``--segment-length`` or the manifest)
and the distance of the sensors from the backbone (``--sensor-radius`` or the manifest's
``[arm] sensor_radius_m``, else a spatial arm's ``chamber_radius_m``, 000's ``d``).  The bodies' tangent axis and a stretch where the arm is straight
come from the manifest's ``[arm] tangent_axis`` and ``straight_s`` (``--straight T0:T1``
overrides the latter), as for ``softarm fit``.  The model folder
(written atomically; an existing one only with ``--force``) holds the weights, the TorchScript and
ONNX exports, ``card.json`` and ``report/`` with metrics and figures (``--no-figures``: none).
A JSON summary of the metrics goes to stdout.

``--session-calibration`` is for sensors that are remounted or re-zeroed between sessions: each
training recording is mapped into a common channel space by its own per-channel affine map (fitted
on its mocap), the model learns on those channels with random gains, offsets and drifts added, and
the card keeps what ``softarm estimate --calibrate`` / ``--calibrate-rest`` need
(:mod:`sensing.sensors.calibration`); each ``--holdout`` recording is calibrated on its first
``--calibration-s`` seconds and scored on the rest.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.app import app, beside_manifests, check_output_path, err_console
from sysid.errors import ParameterError

__all__ = ["train_sensor", "read_recordings"]


def read_recordings(paths: list[Path], manifest: Path | None, *, keep_unassigned: bool = False) -> dict[str, Any]:
    """Read recordings (with the manifest applied), named by file name (full path if names repeat).

    ``keep_unassigned`` keeps, beside the manifest's roles, the channels it does not name (they
    may be targets: a tip position, a force).

    A path may be a session of several files, ``a.mcap+b.c3d`` (:mod:`sensing.io.sessions`: its
    ``[[source]]`` offsets from the manifest, else from ``manifest.toml`` beside the first file);
    it is named by its files' names joined by ``+``.
    """
    from sensing.io.sessions import SESSION_SEPARATOR, read_recording_or_session, session_files

    def short(p: Path) -> str:
        return SESSION_SEPARATOR.join(f.name for f in session_files(p))

    names = [short(p) for p in paths]
    use_full = len(set(names)) != len(names)
    out = {}
    for p, name in zip(paths, names):
        err_console.print(f"reading {p}", markup=False, soft_wrap=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # reader warnings are kept in the recording's metadata
            rec = read_recording_or_session(p, manifest, keep_unassigned=keep_unassigned)
        key = str(p) if use_full else name
        if key in out:
            raise ParameterError(f"{p} is given twice; list each recording once")
        out[key] = rec
    return out


def _option_or_manifest(given: list[float] | None, manifest: Path | None, key: str,
                        recordings: dict[str, Any] | None = None) -> list[float] | None:
    """The option's values, else the manifest's ``[arm] <key>`` (``lengths_m``, ``sensor_radius_m``):
    the ``--manifest`` file's, else that of the manifest applied to the first recording (a
    session's ``manifest.toml`` beside its first file)."""
    if given:
        return [float(x) for x in given]
    if manifest is not None:
        from sensing.io.manifest import Manifest

        values = getattr(Manifest.load(manifest).arm, key)
        if values:
            return list(values)
    for rec in (recordings or {}).values():
        applied = rec.metadata.get("manifest")
        arm = applied.get("arm") if isinstance(applied, dict) else None
        values = arm.get(key) if isinstance(arm, dict) else None
        if values:
            return [float(x) for x in (values if isinstance(values, list) else [values])]
        break
    return None


def _one_or_many(v: list[float] | None) -> float | list[float] | None:
    if not v:
        return None
    return float(v[0]) if len(v) == 1 else [float(x) for x in v]


@app.command("train-sensor")
def train_sensor(
    recordings: Annotated[list[Path], typer.Argument(
        help="Training recordings (.mcap, .csv, ...; a session of several files: FILE1+FILE2).")],
    out: Annotated[Path, typer.Option("--out", help="Model folder to create.")],
    manifest: Annotated[Path | None, typer.Option("--manifest", help="Manifest TOML naming the roles.")] = None,
    model: Annotated[str, typer.Option(
        "--model", help="temporal (lagged inputs: a linear base plus a learned correction), mlp (static), "
                        "ridge or lagged-ridge (ridge over past samples and their squares).")] = "temporal",
    force: Annotated[bool, typer.Option("--force", help="Replace an existing model folder.")] = False,
    sensor_topic: Annotated[list[str] | None, typer.Option(
        "--sensor-topic", help="Raw sensor channel (repeatable; default sensor/<k> or /sensors/raw).")] = None,
    frames: Annotated[list[str] | None, typer.Option(
        "--frames", help="Segment-end pose channels, base to tip (repeatable; default frame/<j> or /tf/seg<i>).")] = None,
    base_frame: Annotated[str | None, typer.Option(
        "--base-frame", help="Pose channel of the arm's base (default frame/0, else the mocap world).")] = None,
    target: Annotated[list[str] | None, typer.Option(
        "--target", help="'configuration' (default) or a channel to predict (repeatable).")] = None,
    segment_length: Annotated[list[float] | None, typer.Option(
        "--segment-length", help="Rest length of each segment [m] (one value, or one per segment).")] = None,
    sensor_radius: Annotated[list[float] | None, typer.Option(
        "--sensor-radius", help="Distance of the sensors from the backbone [m] (one, or one per segment; "
                                "default: the manifest's [arm] sensor_radius_m).")] = None,
    holdout: Annotated[list[Path] | None, typer.Option(
        "--holdout", help="Held-out recordings: scored only, never trained on (repeatable).")] = None,
    straight: Annotated[str | None, typer.Option(
        "--straight", help="T0:T1 \\[s from the start of each recording] where the arm is straight: calibrates "
                           "the bodies' axes (overrides \\[arm] straight_s).")] = None,
    block_s: Annotated[float, typer.Option("--block-s", help="Length of the time blocks of the splits [s].")] = 10.0,
    clock_offset: Annotated[float | None, typer.Option(
        "--clock-offset", help="Sensor stamp minus mocap stamp [s] of every recording, declared (0: one clock); "
                               "default: the manifest's sensor_clock_offset_s, else estimated on each recording's "
                               "training blocks (held-out ones take the training recordings' median).")] = None,
    max_offset: Annotated[float, typer.Option(
        "--max-offset", help="Clock offsets are searched within +-this [s]; 0: the clocks are the same.")] = 0.5,
    clock_method: Annotated[str, typer.Option(
        "--clock-method", help="How an offset is estimated: lag-model (the sensors' own lag separated from "
                               "it) or xcorr (cross-correlation alone: the offset includes that lag).")] = "lag-model",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the splits and of the training.")] = 0,
    max_epochs: Annotated[int | None, typer.Option("--max-epochs", help="Training epochs at most.")] = None,
    groups: Annotated[str, typer.Option(
        "--groups", help="'auto' (one sub-network per segment for configuration targets) or a number.")] = "auto",
    no_onnx: Annotated[bool, typer.Option("--no-onnx", help="Skip the ONNX export.")] = False,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the report figures.")] = True,
    threads: Annotated[int, typer.Option(
        "--threads", help="torch CPU threads (1 is fastest for these small models on a busy machine).")] = 1,
    session_calibration: Annotated[bool, typer.Option(
        "--session-calibration", help="Learn on per-session calibrated channels (sensors remounted between "
                                      "sessions); softarm estimate then takes --calibrate or --calibrate-rest.")] = False,
    calibration_s: Annotated[float, typer.Option(
        "--calibration-s", help="With --session-calibration: the first seconds [s] of each --holdout recording "
                                "calibrate it (with its mocap) and are not scored.")] = 10.0,
) -> None:
    """Train a regressor from raw sensors to the configuration (or other targets) and save it."""
    import torch

    from cli.fit_cmd import parse_straight
    from sensing.sensors.export import save_trained, train_sensor_model

    if threads < 1:
        raise ParameterError(f"--threads: expected >= 1, got {threads}")
    torch.set_num_threads(int(threads))

    from sensing.io.sessions import session_files

    inputs = [f for p in [*recordings, *(holdout or [])] for f in session_files(p)]
    check_output_path(out, [*inputs, manifest, *beside_manifests(inputs)], force=force)  # before reading anything
    if model not in ("temporal", "mlp", "ridge", "lagged-ridge"):
        raise ParameterError(f"--model: expected temporal, mlp, ridge or lagged-ridge, got {model!r}")
    if not (math.isfinite(calibration_s) and calibration_s > 0):
        raise ParameterError(f"--calibration-s: expected > 0 s, got {calibration_s}")
    if groups != "auto" and not groups.isdigit():
        raise ParameterError(f"--groups: expected 'auto' or a positive integer, got {groups!r}")
    span = parse_straight(straight)
    if clock_offset is not None and not math.isfinite(clock_offset):
        raise ParameterError(f"--clock-offset: expected a finite number of seconds, got {clock_offset}")
    if not (math.isfinite(max_offset) and max_offset >= 0):
        raise ParameterError(f"--max-offset: expected >= 0 s (0: the clocks are the same), got {max_offset}")
    from sensing.sensors.dataset import CLOCK_METHODS

    if clock_method not in CLOCK_METHODS:
        raise ParameterError(f"--clock-method: expected {' or '.join(CLOCK_METHODS)}, got {clock_method!r}")
    recs = read_recordings(list(recordings), manifest, keep_unassigned=True)  # other channels may be targets
    held = read_recordings(list(holdout), manifest, keep_unassigned=True) if holdout else {}
    clash = set(recs) & set(held)
    if clash:
        raise ParameterError(f"{', '.join(sorted(clash))} given both as training and --holdout recording")
    params: dict[str, Any] = {}
    if max_epochs is not None and model in ("temporal", "mlp"):
        params["max_epochs"] = int(max_epochs)
    if model in ("temporal", "mlp"):
        params["seed"] = int(seed)
    options: dict[str, Any] = {
        "targets": list(target) if target else ["configuration"],
        "length_m": _one_or_many(_option_or_manifest(segment_length, manifest, "lengths_m", recs)),
        # a spatial arm's chamber distance is 000's d, the radius its q = (dx, dy, dL) is measured at
        "radius_m": _one_or_many(_option_or_manifest(sensor_radius, manifest, "sensor_radius_m", recs)
                                 or _option_or_manifest(None, manifest, "chamber_radius_m", recs)),
        "block_s": block_s, "seed": seed, "max_offset_s": float(max_offset), "clock_method": clock_method,
    }
    if clock_offset is not None:
        options["clock_offset_s"] = float(clock_offset)
    if sensor_topic:
        options["sensor_channel"] = list(sensor_topic)
    if frames:
        options["frames"] = list(frames)
    if base_frame:
        options["base_frame"] = base_frame
    if held:
        options["fractions"] = (0.8, 0.2, 0.0)
    if span is not None:  # else each recording's manifest [arm] straight_s, if any
        options["straight"] = span

    def progress(epoch: int, train_loss: float, val_loss: float) -> None:
        if epoch == 1 or epoch % 10 == 0:
            err_console.print(f"epoch {epoch}: train {train_loss:.4g}, validation {val_loss:.4g}", markup=False)

    err_console.print(f"training {model} on {len(recs)} recording(s)", markup=False)
    result = train_sensor_model(recs, kind=model, params=params, groups=groups if groups == "auto" else int(groups),
                                holdout=held, callback=progress, session_calibration=session_calibration,
                                calibration_s=float(calibration_s), **options)
    for name, off in result.dataset.clock_offsets.items():
        how = f"score {off.score:.3f}" if off.source == "estimated" else off.source
        if off.method == "lag model":  # the sensors' own delay, told apart from the clock offset
            how += f"; lag model, sensor lag {1e3 * off.sensor_lag_s:+.1f} ms taken out"
        elif off.method == "cross-correlation":
            how += "; cross-correlation: includes the sensors' own delay"
        err_console.print(f"clock offset {name}: {1e3 * off.offset_s:+.2f} ms ({how})", markup=False)
    new_off = result.dataset.clock_offset_s
    err_console.print("clock offset for new sessions (estimate): " + (
        f"{1e3 * new_off:+.2f} ms" if new_off is not None else
        "none, the training recordings' offsets differ (declare it: estimate --clock-offset)"), markup=False)
    extra = {"command": "train-sensor", "recordings": [str(p) for p in recordings],
             "holdout": [str(p) for p in holdout or []], "manifest": str(manifest) if manifest else None}
    save_trained(result, out, force=force, onnx=not no_onnx, extra=extra, figures=figures)
    m, b = result.metrics, result.baseline
    err_console.print(
        f"{model}: normalised RMSE {m.overall_nrmse:.4f} (ridge {b.overall_nrmse:.4f}), lag {1e3 * m.lag_s:+.1f} ms "
        f"on the {result.split} split; wrote {out}", markup=False, soft_wrap=True)
    typer.echo(json.dumps({
        "model_dir": str(out), "model": model, "split": result.split,
        "overall_nrmse": m.overall_nrmse, "ridge_overall_nrmse": b.overall_nrmse, "lag_s": m.lag_s,
        "rmse": dict(zip(m.names, map(float, m.rmse))), "training_s": result.training_s,
        "clock_offsets_s": {k: v.offset_s for k, v in result.dataset.clock_offsets.items()},
        "clock_offset_sources": {k: v.source for k, v in result.dataset.clock_offsets.items()},
        "clock_offset_s": new_off,
    }))

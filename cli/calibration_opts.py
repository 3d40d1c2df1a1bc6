"""The per-session calibration options of ``softarm estimate`` (``--calibrate``, ``--calibrate-rest``).

A model trained with ``softarm train-sensor --session-calibration`` takes calibrated channels
(:mod:`sensing.sensors.calibration`).  A new session is calibrated by one of:

* ``--calibrate REC[:T0:T1]``: a recording of the same session with mocap (it may be the recording
  being estimated), optionally only its stretch ``T0..T1`` [s from its first sample]; about 10 s
  in which every segment bends in a few directions gives offsets, gains and their signs, and the
  sensor clock's offset from the mocap clock, estimated as for the model's training recordings
  (the card's ``clock_method``; ``--clock-method lag-model`` separates the sensors' own delay from
  it, ``xcorr`` leaves it in: :func:`sensing.sensors.clock.estimate_clock_offset`), which stamps
  the session's estimates unless an offset is declared;
* ``--calibrate FILE.json``: a calibration written earlier by ``--save-calibration`` (the same
  sensor mounting: other recordings of that session);
* ``--calibrate-rest T0:T1``: a straight pose held still in the recording being estimated
  [s from its first sensor sample], no mocap needed; only the offsets can be recovered (the
  gains are the training sessions'), so the estimate is poor wherever a gain changed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cli.app import err_console
from sysid.errors import ParameterError

__all__ = ["parse_calibrate", "parse_span", "session_map"]


def parse_span(text: str, option: str) -> tuple[float, float]:
    """``"T0:T1"`` [s] -> ``(t0, t1)`` with ``0 <= t0 < t1``."""
    try:
        t0, t1 = (float(p) for p in text.split(":"))
    except ValueError:
        raise ParameterError(f"{option} {text!r}: expected T0:T1 in seconds from the start, e.g. 0:3") from None
    if not 0.0 <= t0 < t1:
        raise ParameterError(f"{option} {text!r}: expected 0 <= T0 < T1 [s], e.g. 0:3")
    return t0, t1


def parse_calibrate(spec: str) -> tuple[Path, tuple[float, float] | None]:
    """``"REC"``, ``"REC:T0:T1"`` or ``"FILE.json"`` -> ``(path, span or None)``."""
    parts = spec.rsplit(":", 2)
    if len(parts) == 3:
        try:
            float(parts[1]), float(parts[2])
        except ValueError:
            return Path(spec), None
        return Path(parts[0]), parse_span(f"{parts[1]}:{parts[2]}", "--calibrate")
    return Path(spec), None


def session_map(card: Any, recording: Any, *, calibrate: str | None, calibrate_rest: str | None,
                manifest: Path | None, sensor_channels: list[str] | None, name: str,
                clock_method: str | None = None) -> Any:
    """The session's :class:`~sensing.sensors.calibration.ChannelMap` from the options, or ``None``.

    Parameters
    ----------
    card
        The model card.
    recording
        The recording being estimated (for ``--calibrate-rest``).
    calibrate, calibrate_rest
        The option values (at most one).
    manifest
        ``--manifest`` (roles of the calibration recording's mocap).
    sensor_channels
        Sensor channels instead of the card's.
    name
        The recording's name for messages.
    clock_method
        ``--clock-method`` (``lag-model`` or ``xcorr``) for the calibration stretch's clock offset;
        None: the card's.
    """
    from sensing.sensors.calibration import ChannelMap
    from sensing.sensors.session_maps import calibration_from_recording, rest_calibration

    if calibrate and calibrate_rest:
        raise ParameterError("--calibrate and --calibrate-rest: give one (a stretch with mocap is the better one)")
    if calibrate_rest:
        span = parse_span(calibrate_rest, "--calibrate-rest")
        mp = rest_calibration(card, recording, span, sensor_channels=sensor_channels, name=name)
        err_console.print(f"calibrated the offsets on the straight pose {span[0]:g}-{span[1]:g} s of {name}; the "
                          "gains are the training sessions' (a still pose gives offsets only)", markup=False)
        return mp
    if not calibrate:
        return None
    path, span = parse_calibrate(calibrate)
    if path.suffix.lower() == ".json" and span is None:
        mp = ChannelMap.load(path)
        err_console.print(f"calibration read from {path} ({mp.method})", markup=False, soft_wrap=True)
        return mp
    from sensing.io.sessions import manifest_for, read_recording_or_session

    err_console.print(f"reading {path} (calibration)", markup=False, soft_wrap=True)
    rec = read_recording_or_session(path, manifest_for(path, manifest))
    mp = calibration_from_recording(card, rec, span=span, sensor_channels=sensor_channels, name=path.name,
                                    clock_method=clock_method)
    q = mp.quality
    where = f" {span[0]:g}-{span[1]:g} s" if span else ""
    err_console.print(f"calibrated on {path.name}{where} with mocap ({q.get('duration_s', 0.0):.1f} s, sensor clock offset "
                      f"{1e3 * q.get('clock_offset_s', 0.0):+.1f} ms by {q.get('clock_offset_method') or 'cross-correlation'}, lowest channel correlation "
                      f"{min(abs(c) for c in q['correlation']):.3f})", markup=False, soft_wrap=True)
    return mp

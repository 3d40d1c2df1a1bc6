"""Calibrating a new session from its recordings: a stretch with mocap, or a straight pose held still.

The per-session maps of :mod:`sensing.sensors.calibration` need aligned sensor and target samples
(a stretch with mocap) or still sensor samples (a straight pose).  Here they come from recordings,
with the targets derived and aligned exactly as the model's training recordings were (the settings
in its card):

* :func:`calibration_from_recording`: a stretch (``<= 10 s`` suffices) of a recording with mocap;
  its clock offset is estimated on the stretch itself, the way the model's training recordings'
  were (the card's ``clock_method``), so a logger with a clock of its own is fine
  (:func:`stretch_clock_offset` gives that offset alone);
* :func:`rest_calibration`: a straight pose held still, no mocap: offsets only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from sensing.io.recording import Recording
from sensing.sensors.calibration import (
    ChannelMap,
    contiguous_runs,
    fit_channel_map,
    rest_channel_map,
    session_calibration_of,
)
from sensing.sensors.clock import delayed_rows, map_delays
from sensing.sensors.dataset import SensorDataset, build_dataset, sensor_inputs
from sensing.sensors.lag_inverse import fit_lag_inverse
from sysid.errors import DataError, NotIdentifiableError, ParameterError

__all__ = ["calibration_from_recording", "rest_calibration", "stretch_clock_offset"]


def _stretch(recording: Recording, span: tuple[float, float] | None, name: str) -> Recording:
    """The recording cut to ``span`` (seconds from its first sample), its manifest's straight span moved along."""
    if span is None:
        return recording
    t0, t1 = (float(v) for v in span)
    if not (np.isfinite(t0) and np.isfinite(t1) and 0.0 <= t0 < t1):
        raise ParameterError(f"{name}: calibration stretch {t0}:{t1} s: expected 0 <= T0 < T1")
    start = recording.span_ns[0]
    cut = recording.slice_ns(start + int(round(t0 * 1e9)), start + int(round(t1 * 1e9)))
    meta = dict(cut.metadata)
    man = meta.get("manifest")
    if isinstance(man, Mapping) and isinstance(man.get("arm"), Mapping) and man["arm"].get("straight_s") is not None:
        arm = dict(man["arm"])
        a, b = (float(v) - t0 for v in arm["straight_s"])
        arm["straight_s"] = [a, b] if a >= 0 and b <= t1 - t0 else None
        meta["manifest"] = {**man, "arm": arm}
    return Recording(cut.channels, cut.gaps, meta)


def _stretch_dataset(recording: Recording, span: tuple[float, float] | None, name: str,
                     **options: Any) -> SensorDataset:
    """The stretch as one training block, aligned with its own mocap (offset estimated on it)."""
    rec = _stretch(recording, span, name)
    if span is not None:
        options["straight"] = None  # the training's straight span counts from another start
    try:
        return build_dataset({name: rec}, window=1, block_s=1e9, fractions=(1.0, 0.0, 0.0),
                             **{k: v for k, v in options.items() if v is not None})
    except NotIdentifiableError as err:
        raise NotIdentifiableError(f"{name}: calibration stretch: {err}") from err


def _card_options(card: Mapping[str, Any], sensor_channels: Sequence[str] | None) -> dict[str, Any]:
    """``build_dataset`` options that derive the card's targets the way the training did."""
    settings = card.get("training_data", {}).get("settings", {})
    opts: dict[str, Any] = {k: settings.get(k) for k in ("frames", "base_frame", "length_m", "radius_m",
                                                         "tangent_axis")}
    geometry = card.get("outputs", {}).get("geometry", {})
    for k in ("length_m", "radius_m"):
        if opts[k] is None and geometry.get(k) is not None:
            opts[k] = geometry[k]
    straight = settings.get("straight_s")
    opts.update(sensor_channel=list(sensor_channels) if sensor_channels else list(card["inputs"]["channels"]),
                targets=list(card.get("outputs", {}).get("targets") or ["configuration"]),
                rate_hz=float(card["inputs"]["rate_hz"]),
                max_offset_s=float(0.5 if settings.get("max_offset_s") is None else settings["max_offset_s"]),
                straight=tuple(straight) if straight else None)
    # cards from before the lag model was the default were aligned by cross-correlation
    opts["clock_method"] = str(settings.get("clock_method") or "xcorr")
    declared = settings.get("clock_offset_s")
    if isinstance(declared, (int, float)) and not isinstance(declared, bool):
        opts["clock_offset_s"] = float(declared)  # one offset declared for every recording holds for this one
    return opts


def stretch_clock_offset(recording: Recording, span: tuple[float, float] | None, *, name: str = "recording",
                         **dataset_options: Any) -> float:
    """The sensor clock's offset [s] estimated on a stretch of a recording with mocap.

    A new session's sensor logger may have a clock of its own: its calibration stretch, which
    has mocap, is where its offset is found (as for the training recordings: by default with the
    sensors' lag separated from it, ``clock_method="lag-model"``).  Declare it for the rest of the session
    (``build_dataset(..., clock_offset_s={name: offset})``).

    Parameters
    ----------
    recording
        The session's recording.
    span : (t0_s, t1_s) or None
        The stretch, seconds from the recording's first sample (None: all of it).
    name
        For messages.
    **dataset_options
        As for :func:`~sensing.sensors.dataset.build_dataset` (``sensor_channel``, ``targets``,
        ``frames``, ``length_m``, ``radius_m``, ``rate_hz``, ``max_offset_s``, ``clock_method``, ...).

    Returns
    -------
    float
        ``sensor stamp - mocap stamp`` [s].
    """
    ds = _stretch_dataset(recording, span, name, **dataset_options)
    return float(ds.clock_offsets[name].offset_s)


def calibration_from_recording(card: Mapping[str, Any], recording: Recording, *,
                               span: tuple[float, float] | None = None, sensor_channels: Sequence[str] | None = None,
                               name: str = "recording", clock_method: str | None = None) -> ChannelMap:
    """Calibrate a new session from a stretch of a recording with mocap (``<= 10 s`` suffices).

    The stretch is aligned with its mocap as the training recordings were (targets from the
    card's settings, the clock offset estimated on the stretch with the card's ``clock_method``), then
    :func:`fit_channel_map` fits each channel's offset and gain against the targets delayed by the
    sensors' lag that the offset left out (:func:`~sensing.sensors.clock.map_delays`), as the
    training sessions' maps were; for a model trained with lag normalisation, the session's own
    lag is fitted on the stretch and undone first (the map carries it), and the targets are not
    delayed.

    Parameters
    ----------
    card
        Model card of a model trained with session calibration.
    recording
        A recording of the new session with the sensors and the mocap (frames or target channels).
    span : (t0_s, t1_s), optional
        The stretch, seconds from the recording's first sample (default: all of it).
    sensor_channels
        Sensor channels instead of the card's.
    name
        For messages.
    clock_method
        ``"lag-model"`` or ``"xcorr"`` (:data:`~sensing.sensors.dataset.CLOCK_METHODS`) instead of the
        card's (the training recordings' method; ``"xcorr"`` for a card that records none).

    Returns
    -------
    ChannelMap
        ``method="mocap"``; ``quality`` records the stretch, the clock offset estimated on it (and
        how) and the fit.
    """
    cal = session_calibration_of(card)
    if cal is None:
        raise DataError(f"{name}: the model was trained on raw sensor channels, without session calibration; "
                        "retrain it with session calibration (softarm train-sensor --session-calibration)")
    opts = _card_options(card, sensor_channels)
    if clock_method is not None:
        opts["clock_method"] = clock_method
    ds = _stretch_dataset(recording, span, name, **opts)
    blocks = ds.blocks_of("train")
    where = f"{name}: calibration stretch" + (f" {span[0]:g}:{span[1]:g} s" if span else "")
    off = ds.clock_offsets[name]
    lag = None
    if cal.lag_normalise:
        # the session's own lag undone first, fitted on the stretch, as for the training sessions;
        # the sensors are then instantaneous, so the targets are not delayed
        lag = fit_lag_inverse([b.t_ns for b in blocks], [b.x for b in blocks], [b.y for b in blocks],
                              rate_hz=ds.rate_hz, name=f"{where}: lag normalisation")
        xs = []
        for run in contiguous_runs(blocks, ds.rate_hz):
            xs.append(lag.apply(np.concatenate([b.x for b in run])))
        ys = [np.concatenate([b.y for b in run]) for run in contiguous_runs(blocks, ds.rate_hz)]
        delay = 0.0
    else:
        # the targets delayed by the sensors' lag that the offset left out, as for the training maps
        delay = map_delays({name: off}, fallback=cal.map_delay_s)[name]
        xs = [b.x for b in blocks]
        ys = [delayed_rows(b.y, delay, ds.rate_hz) for b in blocks]
    mp = fit_channel_map(cal.reference, xs, ys, method="mocap", rate_hz=ds.rate_hz, name=where)
    quality = {**mp.quality, "source": name, "span_s": list(span) if span else None, "clock_offset_s": off.offset_s,
               "clock_offset_score": off.score, "clock_method": opts["clock_method"],
               "clock_offset_method": off.method, "target_delay_s": delay}
    return replace(mp, quality=quality, lag=lag)


def rest_calibration(card: Mapping[str, Any], recording: Recording, span: tuple[float, float], *,
                     sensor_channels: Sequence[str] | None = None, name: str = "recording") -> ChannelMap:
    """Calibrate a new session's offsets from a straight pose held still (no mocap needed).

    Parameters
    ----------
    card
        Model card of a model trained with session calibration on configuration targets.
    recording
        Holds the sensor channel(s).
    span : (t0_s, t1_s)
        Where the arm is straight and still, seconds from the first sensor sample.
    sensor_channels
        Sensor channels instead of the card's.
    name
        For messages.

    Returns
    -------
    ChannelMap
        ``method="rest"``: offsets from the pose, gains from the training sessions (see
        :func:`rest_channel_map`).
    """
    cal = session_calibration_of(card)
    if cal is None:
        raise DataError(f"{name}: the model was trained on raw sensor channels, without session calibration; "
                        "retrain it with session calibration (softarm train-sensor --session-calibration)")
    if cal.rest_pose is None:
        raise DataError(f"{name}: a straight-pose calibration needs a model of the configuration (the straight "
                        "pose is q = 0); this model predicts other targets: calibrate on a stretch with mocap")
    t0, t1 = (float(v) for v in span)
    if not (np.isfinite(t0) and np.isfinite(t1) and 0.0 <= t0 < t1):
        raise ParameterError(f"{name}: rest stretch {t0}:{t1} s: expected 0 <= T0 < T1")
    chans = list(sensor_channels) if sensor_channels else list(card["inputs"]["channels"])
    rate = float(card["inputs"]["rate_hz"])
    t_ns, x, _, _, _ = sensor_inputs(recording, chans, rate_hz=rate, name=name)
    ts = (t_ns - t_ns[0]) * 1e-9
    sel = (ts >= t0) & (ts < t1)
    mp = rest_channel_map(cal.reference, x[sel], cal.default, y_rest=cal.rest_pose, rate_hz=rate,
                          name=f"{name}: rest stretch {t0:g}:{t1:g} s")
    return replace(mp, quality={**mp.quality, "source": name, "span_s": [t0, t1]})

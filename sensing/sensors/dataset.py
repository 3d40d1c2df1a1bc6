"""Training data for the sensor regressors: raw sensors aligned with mocap-derived targets.

:func:`build_dataset` turns recordings into a :class:`SensorDataset`:

1. the raw sensor channel is put on a uniform clock at its own rate (a dropped sample is never
   bridged: it splits the stream);
2. the targets are derived: by default the configuration ``(dx_i, dy_i, dL_i)`` [m] from the
   segment-end frames (:func:`sensing.mocap.frames.configuration_from_recording`, ``model="3d"``), and/or
   any recorded channels asked for (a tip position, a load cell's force);
3. each recording is cut into time blocks; blocks are assigned to train / validation / test
   (seeded), with a gap of at least one window between consecutive blocks so that no input
   sample is shared by two blocks, and a model's window never straddles two blocks;
4. the clock offset between the sensor clock and the targets' clock is **declared**
   (``clock_offset_s``, the manifest's ``sensor_clock_offset_s``, or ``max_offset_s=0`` for
   clocks that are the same) or **estimated** per recording (:func:`estimate_clock_offset`) on
   that recording's *training* blocks only, and reported: by default with the sensors' own lag
   separated from the offset (``clock_method="lag-model"``), else by cross-correlation alone
   (``"xcorr"``, whose offset includes that lag);
5. the targets are resampled at the sensor samples' times on the targets' clock;
6. normalisation statistics are computed on the training blocks only.

Recordings given as ``holdout`` go entirely to the test split (held-out sessions).  A held-out
recording is never aligned with its own targets: without a declared offset it takes the
training recordings' offset (their median, with a warning when they disagree), as a model
deployed on a new session would (:attr:`SensorDataset.clock_offset_s`).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sensing.io.recording import Channel, Recording
from sensing.sensors.clock import (
    CLOCK_AGREEMENT_SAMPLES,
    ClockOffset,
    estimate_clock_offset,
    true_runs,
    uniform_grid,
)
from sysid.errors import DataError, ParameterError, ShapeError

__all__ = [
    "Block",
    "ClockOffset",
    "SensorDataset",
    "build_dataset",
    "estimate_clock_offset",
    "sensor_matrix",
    "check_sensor_columns",
    "input_statistics",
    "find_frames",
    "find_sensors",
    "sensor_inputs",
    "CONFIGURATION",
    "DEFAULT_SENSOR_CHANNEL",
    "CLOCK_AGREEMENT_SAMPLES",
    "CLOCK_METHODS",
    "output_fields",
]

CONFIGURATION = "configuration"
"""Target name meaning the 3D PCC configuration derived from the segment-end frames."""

Split = Literal["train", "validation", "test"]
SPLITS: tuple[Split, ...] = ("train", "validation", "test")

_FRAME_RES = (re.compile(r"^frame/(\d+)$"), re.compile(r"^/tf/seg(\d+)$"))
_SENSOR_RE = re.compile(r"^sensor/(\d+)$")
DEFAULT_SENSOR_CHANNEL = "/sensors/raw"

CLOCK_METHODS: tuple[str, ...] = ("lag-model", "xcorr")
"""Clock-offset estimators of :func:`build_dataset` (``clock_method``): the lag model fitted jointly
with the offset (:func:`~sensing.sensors.clock.fit_lag_and_offset`), or cross-correlation alone."""



# ============================================================================ records
@dataclass(frozen=True, eq=False)
class Block:
    """One contiguous stretch of aligned samples.

    Attributes
    ----------
    recording
        Name of the recording it came from.
    split
        ``"train"``, ``"validation"`` or ``"test"``.
    t_ns
        ``(N,)`` int64 sample times on the sensor clock [ns] (uniform).
    x
        ``(N, C)`` raw sensor values [sensor unit]; always finite.
    y
        ``(N, T)`` targets [target units] at the same instants; NaN where missing (masked).
    """

    recording: str
    split: str
    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray

    def __post_init__(self) -> None:
        for name in ("t_ns", "x", "y"):
            arr = np.array(getattr(self, name), copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_samples(self) -> int:
        """Number of samples ``N``."""
        return int(self.t_ns.size)


@dataclass(frozen=True, eq=False)
class SensorDataset:
    """Aligned, blocked sensor/target samples of several recordings.

    Attributes
    ----------
    blocks
        Every block, in recording and time order.
    window
        Samples of sensor history a model may use; the first ``window - 1`` samples of every
        block are inputs only, never targets.
    rate_hz
        Sample rate of every block [Hz].
    sensor_channel, sensor_fields, sensor_unit
        Where the inputs came from (channel names, ``C`` column names, unit).
    target_names, target_units
        ``T`` target column names and units.
    clock_offsets
        Recording name -> :class:`ClockOffset`.
    x_mean, x_scale, y_mean, y_scale
        ``(C,)`` and ``(T,)`` normalisation statistics of the training blocks.
    sources
        Recording name -> provenance (path, ``sha256``, ...) from the recording's metadata.
    settings
        The arguments :func:`build_dataset` was called with.
    """

    blocks: tuple[Block, ...]
    window: int
    rate_hz: float
    sensor_channel: tuple[str, ...]
    sensor_fields: tuple[str, ...]
    sensor_unit: str
    target_names: tuple[str, ...]
    target_units: tuple[str, ...]
    clock_offsets: Mapping[str, ClockOffset]
    x_mean: np.ndarray
    x_scale: np.ndarray
    y_mean: np.ndarray
    y_scale: np.ndarray
    sources: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)

    def blocks_of(self, split: str) -> list[Block]:
        """The blocks of one split (``"train"``, ``"validation"``, ``"test"``)."""
        if split not in SPLITS:
            raise ParameterError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
        return [b for b in self.blocks if b.split == split]

    def xy(self, split: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """``(xs, ys)``: per-block sensor and target arrays of one split."""
        blocks = self.blocks_of(split)
        return [b.x for b in blocks], [b.y for b in blocks]

    def input_statistics(self, split: str = "train") -> dict[str, Any]:
        """Per-column statistics of the raw sensor inputs of one split (see :func:`input_statistics`)."""
        xs, _ = self.xy(split)
        if not xs:
            raise DataError(f"no {split} blocks to take input statistics from")
        return input_statistics(xs, self.sensor_fields)

    def training_clock_offset(self) -> tuple[float, float]:
        """``(median, spread)`` [s] of the training recordings' own clock offsets (estimated or declared).

        The spread is the largest minus the smallest; recordings that took the training offset
        (held-out ones) do not count.
        """
        hold = set(self.settings.get("holdout", []))
        own = [o.offset_s for k, o in self.clock_offsets.items() if k not in hold and o.source != "training"]
        if not own:
            raise DataError("no training recording has a clock offset of its own")
        return float(np.median(own)), float(np.ptp(own))

    @property
    def clock_offset_s(self) -> float | None:
        """The sensor clock's offset [s] that holds for a new session recorded the same way, or None.

        The median of the training recordings' offsets when they agree within
        :data:`CLOCK_AGREEMENT_SAMPLES` sensor samples (clocks in a fixed relation); None when they
        do not (each session has a clock of its own: only a declared offset aligns a new one).
        """
        med, spread = self.training_clock_offset()
        return med if spread <= CLOCK_AGREEMENT_SAMPLES / self.rate_hz else None

    def n_targets_of(self, split: str) -> int:
        """Number of samples of a split that are targets (history excluded, finite targets)."""
        n = 0
        for b in self.blocks_of(split):
            n += int(np.sum(np.any(np.isfinite(b.y[self.window - 1:]), axis=1)))
        return n

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (no arrays of samples)."""
        per_split = {
            s: {"blocks": len(self.blocks_of(s)), "target_samples": self.n_targets_of(s),
                "duration_s": float(sum(b.n_samples for b in self.blocks_of(s)) / self.rate_hz)}
            for s in SPLITS
        }
        return {
            "window": self.window,
            "rate_hz": self.rate_hz,
            "sensor_channel": list(self.sensor_channel),
            "sensor_fields": list(self.sensor_fields),
            "sensor_unit": self.sensor_unit,
            "target_names": list(self.target_names),
            "target_units": list(self.target_units),
            "clock_offsets": {k: v.to_dict() for k, v in self.clock_offsets.items()},
            "splits": per_split,
            "blocks": [{"recording": b.recording, "split": b.split, "t0_ns": int(b.t_ns[0]),
                        "t1_ns": int(b.t_ns[-1]), "n_samples": b.n_samples} for b in self.blocks],
            "normalisation": {"x_mean": self.x_mean.tolist(), "x_scale": self.x_scale.tolist(),
                              "y_mean": self.y_mean.tolist(), "y_scale": self.y_scale.tolist()},
            "sources": {k: dict(v) for k, v in self.sources.items()},
            "settings": dict(self.settings),
        }


# ============================================================================ sensors
def sensor_matrix(recording: Recording, channel: str, *, rate_hz: float | None = None,
                  name: str = "recording") -> tuple[np.ndarray, np.ndarray, Channel]:
    """The raw sensor channel on a uniform clock of its own.

    Parameters
    ----------
    recording
        Holds the sensor channel.
    channel
        Its name (e.g. ``/sensors/raw``).
    rate_hz
        Rate of the grid [Hz]; default the channel's median rate.  A sample farther than 1.5
        grid steps from its neighbours (a drop) is not bridged: the grid there is NaN.
    name
        Recording name for messages.

    Returns
    -------
    t_ns : (N,) int64 [ns]
        Grid times on the sensor clock.
    x : (N, C)
        Values [channel unit]; NaN where samples were missing.
    source : Channel
        The channel itself.
    """
    if channel not in recording:
        raise DataError(
            f"{name}: no sensor channel {channel!r}; available: {', '.join(recording.names) or '(none)'}; "
            "name the sensor topic (--sensor-topic or a manifest sensor role)"
        )
    ch = recording[channel]
    if ch.n_samples < 2:
        raise DataError(f"{name}: sensor channel {channel!r} has {ch.n_samples} samples; need a stream")
    rate = ch.rate_hz if rate_hz is None else float(rate_hz)
    if not np.isfinite(rate) or rate <= 0:
        raise DataError(f"{name}: cannot tell the sample rate of {channel!r}; give rate_hz")
    t = uniform_grid(ch.t_ns, rate)
    step_ns = 1e9 / rate
    x = ch.resample(t, max_gap_ns=int(1.5 * step_ns))
    return t, x, ch


def sensor_inputs(recording: Recording, channels: str | Sequence[str] | None, *, rate_hz: float | None = None,
                  name: str = "recording") -> tuple[np.ndarray, np.ndarray, tuple[str, ...], str, list[str]]:
    """All sensor columns of a recording side by side on the first sensor channel's uniform clock.

    Parameters
    ----------
    recording
        Holds the sensor channel(s).
    channels
        One name, several (their columns are concatenated in order; the others are resampled
        on the first one's clock), or ``None`` for :func:`find_sensors`.
    rate_hz
        See :func:`sensor_matrix`.
    name
        Recording name for messages.

    Returns
    -------
    t_ns : (N,) int64 [ns]
    x : (N, C)
        NaN where samples were missing.
    fields : tuple of str
        ``C`` column names (prefixed by the channel when there are several).
    unit : str
        Unit of the first channel.
    channels : list of str
        The channels used.
    """
    chans = find_sensors(recording) if channels is None else ([channels] if isinstance(channels, str)
                                                             else list(channels))
    if not chans:
        raise ParameterError("sensor channels: give at least one channel name")
    t, x0, ch0 = sensor_matrix(recording, chans[0], rate_hz=rate_hz, name=name)
    rate = 1e9 / float(np.median(np.diff(t))) if t.size > 1 else float(rate_hz or ch0.rate_hz)
    xs = [x0]
    fields = [f"{chans[0]}:{f}" if len(chans) > 1 else f for f in ch0.fields]
    for c in chans[1:]:
        _, _, ch = sensor_matrix(recording, c, rate_hz=rate, name=name)
        xs.append(ch.resample(t, max_gap_ns=int(1.5e9 / rate)))
        fields += [f"{c}:{f}" for f in ch.fields]
    return t, np.concatenate(xs, axis=1), tuple(fields), ch0.unit, chans


def check_sensor_columns(x: np.ndarray, fields: Sequence[str], *, name: str, channel: str) -> None:
    """Raise :class:`DataError` for a sensor column that is all missing or constant.

    A dead or disconnected sensor reads a constant; no model can learn from it and a model that
    was trained with it working would silently mis-predict.
    """
    for j in range(x.shape[1]):
        col = x[:, j]
        col = col[np.isfinite(col)]
        label = fields[j] if j < len(fields) else f"c{j}"
        if col.size == 0:
            raise DataError(f"{name}: sensor column {j} ({label!r}) of {channel!r} has no valid sample; "
                            "check the wiring or the logger for that sensor")
        spread = float(np.max(col) - np.min(col))
        if spread <= 1e-9 * max(1.0, float(np.max(np.abs(col)))):
            raise DataError(f"{name}: sensor column {j} ({label!r}) of {channel!r} is constant "
                            f"({col[0]:.6g} throughout): a dead or disconnected sensor; repair it or "
                            "record again")


STATISTICS = ("min", "p01", "median", "p99", "max", "mean", "std", "noise_std")
"""Keys of the per-column lists returned by :func:`input_statistics`."""

_MAD_DIFF_TO_STD = 1.0 / (0.6744897501960817 * np.sqrt(2.0))
"""White noise of std s has sample-to-sample differences of std s*sqrt(2), whose median absolute
value is 0.6745 s*sqrt(2) (the normal distribution's quartile)."""


def input_statistics(x: np.ndarray | Sequence[np.ndarray], fields: Sequence[str] = ()) -> dict[str, Any]:
    """Per-column statistics of raw sensor samples (what a model card records of its training inputs).

    Parameters
    ----------
    x : (N, C) or a sequence of (N_i, C)
        Raw sensor values [sensor unit], oldest first; several arrays (blocks) are pooled, but
        sample-to-sample differences are taken within each; NaN where missing (ignored).
    fields
        ``C`` column names (recorded as they are).

    Returns
    -------
    dict
        JSON-ready: ``fields``, ``n_samples`` (finite samples per column) and one list of ``C``
        floats per key of :data:`STATISTICS` [sensor unit]: ``p01``/``p99`` are the 1st and 99th
        percentiles (robust to a few spikes), ``noise_std`` the white-noise level, estimated from
        the median absolute difference of consecutive samples (robust to the motion, which is
        slow at the sensor rate); NaN for a column without a finite sample.
    """
    blocks = [np.asarray(x, dtype=np.float64)] if isinstance(x, np.ndarray) else \
        [np.asarray(b, dtype=np.float64) for b in x]
    if not blocks or any(b.ndim != 2 or b.shape[1] != blocks[0].shape[1] for b in blocks):
        raise ShapeError(f"input_statistics: need (N, C) samples, got {[b.shape for b in blocks]}")
    pooled = np.concatenate(blocks)
    diffs = np.concatenate([np.abs(np.diff(b, axis=0)) for b in blocks])
    out: dict[str, Any] = {"fields": list(fields), "n_samples": []}
    out.update({k: [] for k in STATISTICS})
    for j in range(pooled.shape[1]):
        col = pooled[:, j][np.isfinite(pooled[:, j])]
        dif = diffs[:, j][np.isfinite(diffs[:, j])]
        out["n_samples"].append(int(col.size))
        if col.size == 0:  # no warning machinery for an empty column: NaN says it
            for k in STATISTICS:
                out[k].append(float("nan"))
            continue
        p01, med, p99 = np.percentile(col, [1.0, 50.0, 99.0])
        vals = {"min": col.min(), "p01": p01, "median": med, "p99": p99, "max": col.max(),
                "mean": col.mean(), "std": col.std(),
                "noise_std": np.median(dif) * _MAD_DIFF_TO_STD if dif.size else np.nan}
        for k in STATISTICS:
            out[k].append(float(vals[k]))
    return out


# ============================================================================ targets
def find_frames(recording: Recording) -> tuple[str | None, list[str]]:
    """The base and segment-end pose channels, by naming convention.

    Manifest roles ``frame/<j>`` (``frame/0`` the base, ``j = 1..n`` the segment ends) win over
    ``/tf/seg<i>`` (``i = 1..n``; the mocap world frame is then the base).

    Returns
    -------
    base : str or None
    ends : list of str
        Ordered from the base to the tip (empty if none is found).
    """
    for rx in _FRAME_RES:
        found = sorted((int(m.group(1)), nm) for nm in recording.names
                       if (m := rx.match(nm)) and recording[nm].kind == "pose")
        if found:
            base = next((nm for j, nm in found if j == 0), None)
            return base, [nm for j, nm in found if j > 0]
    return None, []


def find_sensors(recording: Recording) -> list[str]:
    """Sensor channels by convention: manifest roles ``sensor/<k>`` in order, else ``/sensors/raw``."""
    found = sorted((int(m.group(1)), nm) for nm in recording.names if (m := _SENSOR_RE.match(nm)))
    if found:
        return [nm for _, nm in found]
    return [DEFAULT_SENSOR_CHANNEL]


def _geometry(recording: Recording, n: int, length_m: Any, radius_m: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    geo = recording.metadata.get("geometry", {}) if isinstance(recording.metadata.get("geometry"), Mapping) else {}
    L = length_m if length_m is not None else geo.get("length_m")
    d = radius_m if radius_m is not None else geo.get("radius_m")
    if L is None or d is None:
        raise ParameterError(
            f"{name}: the configuration target needs the segment rest lengths and the sensor radius; "
            "pass length_m= and radius_m= [m] (--segment-length / --sensor-radius or the manifest)"
        )
    L = np.broadcast_to(np.asarray(L, dtype=np.float64), (n,)).copy() if np.ndim(L) == 0 else np.asarray(L, float)
    d = np.broadcast_to(np.asarray(d, dtype=np.float64), (n,)).copy() if np.ndim(d) == 0 else np.asarray(d, float)
    if L.shape != (n,) or d.shape != (n,):
        raise ParameterError(f"{name}: {n} frames need {n} segment lengths and radii, got {L.size} and {d.size}")
    return L, d


def _frame_conventions(recording: Recording, chain: Sequence[str], tangent_axis: str | None,
                       straight: tuple[float, float] | None) -> dict[str, Any]:
    """``tangent_axis`` and ``straight`` (on the recording's clock) for mocap -> q of one recording.

    Given values win; else the manifest's ``[arm] tangent_axis`` and ``straight_s`` (kept in
    ``metadata["manifest"]`` by :func:`sensing.io.read_recording`); else detection and no calibration.
    ``straight`` counts seconds from the first frame sample of the recording, as in ``softarm fit``.
    """
    man = recording.metadata.get("manifest")
    arm = man.get("arm") if isinstance(man, Mapping) else None
    arm = arm if isinstance(arm, Mapping) else {}
    out: dict[str, Any] = {"tangent_axis": tangent_axis or arm.get("tangent_axis") or "detect"}
    span = straight if straight is not None else arm.get("straight_s")
    if span is not None:
        t0, t1 = (float(v) for v in span)
        if not 0.0 <= t0 < t1:
            raise ParameterError(f"straight: expected 0 <= t0 < t1 [s from the start], got {list(span)}; e.g. (0, 0.5)")
        first = min(int(recording[c].t_ns[0]) for c in chain if recording[c].t_ns.size) * 1e-9
        out["straight"] = (first + t0, first + t1)
    return out


def _target_channels(recording: Recording, targets: Sequence[str], *, frames: Sequence[str] | None,
                     base_frame: str | None, length_m: Any, radius_m: Any,
                     name: str, tangent_axis: str | None = None,
                     straight: tuple[float, float] | None = None) -> list[tuple[Channel, tuple[str, ...]]]:
    from sensing.mocap.frames import configuration_from_recording

    out: list[tuple[Channel, tuple[str, ...]]] = []
    for tgt in targets:
        if tgt == CONFIGURATION:
            auto_base, auto_ends = find_frames(recording)
            fr = list(frames) if frames else auto_ends
            base_frame = base_frame if (frames or base_frame) else auto_base
            if not fr:
                raise DataError(
                    f"{name}: no target: no segment-end frames (/tf/seg<i> pose channels) found and none "
                    "named; pass frames= (--frames) or a recorded target channel (--target)"
                )
            missing = [f for f in fr if f not in recording]
            if missing:
                raise DataError(f"{name}: no target: frame channel(s) {', '.join(missing)} not in the recording; "
                                f"available: {', '.join(recording.names)}")
            L, d = _geometry(recording, len(fr), length_m, radius_m, name)
            chain = ([base_frame] if base_frame else []) + fr
            res = configuration_from_recording(recording, chain, L, model="3d", chamber_distance=d,
                                               **_frame_conventions(recording, chain, tangent_axis, straight))
            out.append((res.q, tuple(res.q.fields)))
        else:
            if tgt not in recording:
                raise DataError(f"{name}: no target channel {tgt!r}; available: {', '.join(recording.names)}; "
                                "check --target")
            ch = recording[tgt]
            out.append((ch, tuple(f"{tgt}:{f}" for f in ch.fields)))
    if not out:
        raise ParameterError("targets: ask for at least one target ('configuration' or a channel name)")
    return out


def output_fields(names: Sequence[str]) -> tuple[str, ...]:
    """Field names of an estimate channel, valid in every writer (MCAP, CSV, Parquet, ...).

    Each run of characters other than letters, digits and ``_`` becomes one ``_``, leading and
    trailing ones are dropped (``/truth/tip:x`` -> ``truth_tip_x``, ``load/tip:fx`` ->
    ``load_tip_fx``; ``dx1`` stays); a name that repeats an earlier one gets ``_2``, ``_3``, ...
    """
    out: list[str] = []
    for n in names:
        base = re.sub(r"[^A-Za-z0-9_]+", "_", str(n)).strip("_") or "target"
        f, k = base, 2
        while f in out:
            f, k = f"{base}_{k}", k + 1
        out.append(f)
    return tuple(out)


def _resample_targets(chans: list[tuple[Channel, tuple[str, ...]]], t_ns: np.ndarray) -> np.ndarray:
    cols = []
    for ch, _ in chans:
        rate = ch.rate_hz
        gap = int(1.5e9 / rate) if np.isfinite(rate) else None
        cols.append(ch.resample(t_ns, max_gap_ns=gap))
    return np.concatenate(cols, axis=1)


# ============================================================================ blocks
def _cut(start: int, stop: int, block_len: int, gap: int, min_len: int) -> list[tuple[int, int]]:
    n = stop - start
    if n < min_len:
        return []
    k = max(1, (n + gap) // (block_len + gap))
    size = (n - (k - 1) * gap) // k
    if size < min_len:
        k, size = 1, n
    return [(start + i * (size + gap), start + i * (size + gap) + size) for i in range(k)]


def _assign(n_blocks: int, fractions: Sequence[float], rng: np.random.Generator) -> list[str]:
    f = np.asarray(fractions, dtype=np.float64)
    need = f > 0
    if n_blocks < int(need.sum()):
        raise DataError(
            f"the recordings give only {n_blocks} time block(s) for {int(need.sum())} splits; record longer "
            "or pass a smaller block_s (--block-s)"
        )
    raw = f / f.sum() * n_blocks
    counts = np.floor(raw).astype(int)
    counts[need & (counts == 0)] = 1
    while counts.sum() > n_blocks:
        j = int(np.argmax(np.where(counts > 1, counts - raw, -np.inf)))
        counts[j] -= 1
    while counts.sum() < n_blocks:
        j = int(np.argmax(np.where(need, raw - counts, -np.inf)))
        counts[j] += 1
    labels = [s for s, c in zip(SPLITS, counts) for _ in range(c)]
    order = rng.permutation(n_blocks)
    return [labels[i] for i in np.argsort(order)]


def _train_each(labels: list[str], owners: Sequence[str], need: set[str]) -> None:
    """Swap split labels (in place) so that each recording in ``need`` has a training block.

    A recording whose clock offset is estimated needs a training block to estimate it on; it
    takes one from a recording that has more than one (the split counts stay the same).
    """
    for name in dict.fromkeys(owners):
        own = [i for i, o in enumerate(owners) if o == name]
        if name not in need or any(labels[i] == "train" for i in own):
            continue
        count: dict[str, int] = {}
        for o, lab in zip(owners, labels):
            count[o] = count.get(o, 0) + (lab == "train")
        donor = next((i for i, (o, lab) in enumerate(zip(owners, labels)) if lab == "train" and count[o] > 1), None)
        if donor is not None:
            labels[own[0]], labels[donor] = labels[donor], labels[own[0]]


def _named(recordings: Sequence[Recording] | Mapping[str, Recording], start: int = 0) -> list[tuple[str, Recording]]:
    if isinstance(recordings, Recording):
        recordings = [recordings]
    if isinstance(recordings, Mapping):
        return [(str(k), v) for k, v in recordings.items()]
    out = []
    for i, r in enumerate(recordings):
        meta = r.metadata
        src = meta.get("path") or meta.get("source")
        nm = meta.get("name") or (Path(str(src)).name if src else f"recording{start + i}")
        out.append((str(nm), r))
    return out


def build_dataset(
    recordings: Sequence[Recording] | Mapping[str, Recording],
    *,
    holdout: Sequence[Recording] | Mapping[str, Recording] = (),
    sensor_channel: str | Sequence[str] | None = None,
    frames: Sequence[str] | None = None,
    base_frame: str | None = None,
    targets: Sequence[str] = (CONFIGURATION,),
    length_m: float | Sequence[float] | None = None,
    radius_m: float | Sequence[float] | None = None,
    window: int = 64,
    rate_hz: float | None = None,
    block_s: float = 10.0,
    fractions: tuple[float, float, float] = (0.7, 0.15, 0.15),
    max_offset_s: float = 0.5,
    seed: int = 0,
    tangent_axis: str | None = None,
    straight: tuple[float, float] | None = None,
    clock_offset_s: float | Mapping[str, float] | None = None,
    clock_method: str = "lag-model",
) -> SensorDataset:
    """Align, block and split recordings of raw sensors and mocap into a :class:`SensorDataset`.

    Parameters
    ----------
    recordings
        Training sessions (a sequence, named by ``metadata["name"]`` or ``["path"]``, or a
        mapping name -> recording).  Their blocks are split by ``fractions``.
    holdout
        Held-out sessions: all their blocks go to the test split.
    sensor_channel
        Channel(s) of the raw sensors ``(N, C)`` (default: the manifest roles ``sensor/<k>``,
        else ``/sensors/raw``; see :func:`sensor_inputs`).
    frames
        Pose channels of the segment ends, base to tip (default: manifest roles ``frame/1..n``,
        else every ``/tf/seg<i>``; see :func:`find_frames`).
    base_frame
        Pose channel of the arm's base (default: ``frame/0`` if present, else the mocap world
        frame is the base).
    targets
        ``"configuration"`` (the 3D PCC configuration from the frames) and/or names of recorded
        channels to predict (tip position, a load cell's force), all on the reference clock.
    length_m, radius_m : float or (n,) [m]
        Segment rest lengths ``L_0`` and sensor radius ``d`` for the configuration (default:
        ``metadata["geometry"]`` of the recording).
    window
        Samples of history a model may use; also the minimum gap between blocks.
    rate_hz
        Sample rate [Hz] (default: the first recording's sensor rate).
    block_s
        Approximate block length [s].
    fractions
        Shares of train / validation / test blocks of ``recordings`` (zeros allowed).
    max_offset_s
        Clock offsets are searched within ``±max_offset_s`` [s]; 0 declares the clocks the same
        (offset 0, nothing searched) for every recording without a declared offset.
    seed
        Seed of the block assignment.
    tangent_axis
        The pose bodies' axis along the backbone (``"x"``, ``"z"``, ``"-y"``, ...; see
        :func:`~sensing.mocap.frames.configuration_from_recording`); default: each recording's
        manifest ``[arm] tangent_axis``, else detected.
    straight : (t0_s, t1_s)
        A stretch where the arm is straight, seconds from the first frame sample of each
        recording: the bodies' axes are calibrated there; default: each recording's manifest
        ``[arm] straight_s``, else none.
    clock_offset_s
        Declared ``sensor stamp - reference stamp`` [s]: one value for every recording (training
        and held out), or recording name -> value (the others as if not given).  Default: the
        recording's manifest ``sensor_clock_offset_s``, else estimated on the recording's
        training blocks (:func:`estimate_clock_offset` with ``within_ns``); a held-out recording,
        or one without a training block, takes the median of the training recordings' offsets.
    clock_method
        How an offset is estimated (one of :data:`CLOCK_METHODS`): ``"lag-model"`` (default) fits
        it jointly with each channel's lag (``separate_lag=True``), so the targets are aligned on
        the true clock and a model learns the sensors' lag; ``"xcorr"``: the cross-correlation's
        alignment, which includes the sensors' own delay (the targets are aligned with the
        lagged sensors).

    Returns
    -------
    SensorDataset

    Raises
    ------
    DataError
        A missing sensor channel, a constant or dead sensor column, sensor columns that differ
        between recordings, a missing target, or too little data.
    NotIdentifiableError
        If a clock offset cannot be found.

    Warns
    -----
    UserWarning
        A recording takes the training recordings' offset while those disagree by more than
        :data:`CLOCK_AGREEMENT_SAMPLES` samples (their clocks are not in a fixed relation).
    """
    if isinstance(window, bool) or int(window) != window or window < 1:
        raise ParameterError(f"window: expected an integer >= 1, got {window!r}")
    window = int(window)
    if not np.isfinite(block_s) or block_s <= 0:
        raise ParameterError(f"block_s: expected > 0 s, got {block_s!r}")
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.shape != (3,) or np.any(fr < 0) or fr.sum() <= 0 or fr[0] <= 0:
        raise ParameterError(f"fractions: expected (train > 0, validation >= 0, test >= 0), got {fractions!r}")
    if not np.isfinite(max_offset_s) or max_offset_s < 0:
        raise ParameterError(f"max_offset_s: expected >= 0 s (0: the clocks are the same), got {max_offset_s!r}")
    if clock_method not in CLOCK_METHODS:
        raise ParameterError(f"clock_method: expected one of {', '.join(CLOCK_METHODS)}, got {clock_method!r}")
    targets = [targets] if isinstance(targets, str) else list(targets)
    train_named = _named(recordings)
    hold_named = _named(holdout, start=len(train_named))
    if not train_named:
        raise DataError("no training recording given")
    names = [n for n, _ in train_named + hold_named]
    if len(set(names)) != len(names):
        raise DataError(f"recording names must be unique, got {names}; pass a mapping name -> recording")

    declared = _declared_offsets(clock_offset_s, train_named + hold_named, max_offset_s)
    rng = np.random.default_rng(seed)
    fields_ref: tuple[str, ...] | None = None
    unit_ref = ""
    chans_ref: list[str] = []
    tnames_ref: tuple[str, ...] | None = None
    tunits: tuple[str, ...] = ()
    offsets: dict[str, ClockOffset] = {}
    sources: dict[str, dict[str, Any]] = {}
    pieces: list[dict[str, Any]] = []
    rate = rate_hz
    hold_names = {n for n, _ in hold_named}
    for name, rec in train_named + hold_named:
        t_s, x, fields, unit, chans = sensor_inputs(rec, sensor_channel, rate_hz=rate, name=name)
        rate = 1e9 / float(np.median(np.diff(t_s))) if rate is None else rate
        check_sensor_columns(x, fields, name=name, channel=",".join(chans))
        if fields_ref is None:
            fields_ref, unit_ref, chans_ref = fields, unit, chans
        elif x.shape[1] != len(fields_ref):
            raise ShapeError(f"{name}: sensor channel(s) {', '.join(chans)} have {x.shape[1]} columns, the first "
                             f"recording {len(fields_ref)}; every recording must have the same sensors")
        tchans = _target_channels(rec, targets, frames=frames, base_frame=base_frame,
                                  length_m=length_m, radius_m=radius_m, name=name,
                                  tangent_axis=tangent_axis, straight=straight)
        tn = tuple(n for _, cols in tchans for n in cols)
        if tnames_ref is None:
            tnames_ref = tn
            tunits = tuple(ch_.unit for ch_, cols in tchans for _ in cols)
        elif tn != tnames_ref:
            raise DataError(f"{name}: targets {tn} differ from the first recording's {tnames_ref}")
        piece: dict[str, Any] = {"name": name, "hold": name in hold_names, "t": t_s, "x": x, "tchans": tchans,
                                 "y": None}
        off = declared[name]
        if off is not None:
            offsets[name] = ClockOffset(off, float("nan"), 1.0 / rate, (off, off), source="declared")
            piece["y"] = _resample_targets(tchans, t_s - int(round(off * 1e9)))
            if not np.isfinite(piece["y"]).any():
                raise DataError(f"{name}: no target sample at the sensor samples' times with the declared clock "
                                f"offset {off:+g} s; check the offset (sensor stamp minus mocap stamp) and the targets")
        pieces.append(piece)
        meta = rec.metadata
        # a session of several files lists each file with its checksum and clock offset under "sources"
        sources[name] = {k: meta[k] for k in ("path", "source", "sha256", "name", "seed", "sources") if k in meta}

    block_len = max(int(round(block_s * rate)), 2 * window)
    margin_ns = int(round(max_offset_s * 1e9))
    cut: list[tuple[str, bool, int, int, int]] = []  # (name, hold, piece index, start, stop)
    for pi, pc in enumerate(pieces):
        t, x, y = pc["t"], pc["x"], pc["y"]
        ok = np.all(np.isfinite(x), axis=1)
        if y is not None:
            has_y = np.any(np.isfinite(y), axis=1)
            if has_y.any():
                first, last = int(np.argmax(has_y)), len(has_y) - int(np.argmax(has_y[::-1]))
                ok[:first] = False
                ok[last:] = False
            else:
                ok[:] = False
        else:  # the offset is not known yet: keep the samples whose targets exist at every offset searched
            t0, t1 = _target_span(pc["tchans"], pc["name"])
            ok &= (t >= t0 + margin_ns) & (t <= t1 - margin_ns)
        for a, b in true_runs(ok):
            for s_, e in _cut(a, b, block_len, window, 2 * window):
                cut.append((pc["name"], pc["hold"], pi, s_, e))
    train_blocks = [c for c in cut if not c[1]]
    assigned = _assign(len(train_blocks), fr, rng)
    _train_each(assigned, [c[0] for c in train_blocks], {pc["name"] for pc in pieces if pc["y"] is None})
    labels = iter(assigned)
    splits = ["test" if hold else next(labels) for _, hold, _, _, _ in cut]

    # clock offsets of the training recordings, each on its own training blocks only
    for pi, pc in enumerate(pieces):
        if pc["y"] is not None or pc["hold"]:
            continue
        spans = [(int(pc["t"][s_]), int(pc["t"][e - 1])) for (_, _, i, s_, e), sp in zip(cut, splits)
                 if i == pi and sp == "train"]
        if not spans:
            continue
        t_ref = pc["tchans"][0][0].t_ns  # the targets share one (reference) clock: the first's stamps
        x_ok = np.all(np.isfinite(pc["x"]), axis=1)
        off_ = estimate_clock_offset(pc["t"][x_ok], pc["x"][x_ok], t_ref, _resample_targets(pc["tchans"], t_ref),
                                     rate_hz=rate, max_offset_s=max_offset_s, within_ns=spans,
                                     separate_lag=clock_method == "lag-model")
        offsets[pc["name"]] = off_
        pc["y"] = _resample_targets(pc["tchans"], pc["t"] - int(round(off_.offset_s * 1e9)))
    # held-out recordings (and any without a training block): the training recordings' offset
    rest = [pc for pc in pieces if pc["y"] is None]
    if rest:
        own = np.array([offsets[pc["name"]].offset_s for pc in pieces if pc["name"] in offsets and not pc["hold"]])
        med, spread = float(np.median(own)), float(np.ptp(own))
        if spread > CLOCK_AGREEMENT_SAMPLES / rate:
            warnings.warn(
                f"{', '.join(pc['name'] for pc in rest)}: aligned with the training recordings' median clock offset "
                f"{1e3 * med:+.1f} ms (never with their own targets), but the training offsets differ by "
                f"{1e3 * spread:.0f} ms: their clocks are not in a fixed relation, and these scores include up to "
                "that misalignment; declare the offsets (clock_offset_s, --clock-offset or the manifest's "
                "sensor_clock_offset_s)", UserWarning, stacklevel=2)
        for pc in rest:
            offsets[pc["name"]] = ClockOffset(med, float("nan"), 1.0 / rate, (med, med), source="training")
            pc["y"] = _resample_targets(pc["tchans"], pc["t"] - int(round(med * 1e9)))
    offsets = {pc["name"]: offsets[pc["name"]] for pc in pieces}  # in recording order
    blocks = [Block(recording=name, split=sp, t_ns=pieces[pi]["t"][s_:e], x=pieces[pi]["x"][s_:e],
                    y=pieces[pi]["y"][s_:e]) for (name, _, pi, s_, e), sp in zip(cut, splits)]
    tr = [b for b in blocks if b.split == "train"]
    X = np.concatenate([b.x for b in tr])
    Ytr = np.concatenate([b.y for b in tr])
    x_mean, x_scale = X.mean(axis=0), X.std(axis=0)
    if np.any(x_scale <= 0):
        j = int(np.flatnonzero(x_scale <= 0)[0])
        raise DataError(f"sensor column {j} is constant over the training blocks; it cannot be normalised")
    if not np.all(np.any(np.isfinite(Ytr), axis=0)):
        raise DataError("a target has no valid sample in the training blocks; check the targets")
    y_mean, y_scale = np.nanmean(Ytr, axis=0), np.nanstd(Ytr, axis=0)
    y_scale = np.where(y_scale > 0, y_scale, 1.0)
    settings = {
        "sensor_channel": list(chans_ref), "frames": list(frames) if frames else None, "base_frame": base_frame,
        "targets": list(targets), "length_m": _jsonable(length_m), "radius_m": _jsonable(radius_m),
        "window": window, "rate_hz": rate, "block_s": block_s, "fractions": fr.tolist(),
        "max_offset_s": max_offset_s, "clock_offset_s": _jsonable_offsets(clock_offset_s),
        "clock_method": clock_method,
        "seed": seed, "holdout": [n for n, _ in hold_named],
        "tangent_axis": tangent_axis, "straight_s": list(straight) if straight is not None else None,
    }
    return SensorDataset(
        blocks=tuple(blocks), window=window, rate_hz=float(rate), sensor_channel=tuple(chans_ref),
        sensor_fields=fields_ref or (), sensor_unit=unit_ref, target_names=tnames_ref or (),
        target_units=tunits, clock_offsets=offsets, x_mean=x_mean, x_scale=x_scale, y_mean=y_mean,
        y_scale=y_scale, sources=sources, settings=settings,
    )


def _jsonable(v: Any) -> Any:
    if v is None:
        return None
    arr = np.asarray(v, dtype=np.float64)
    return arr.tolist()


def _jsonable_offsets(v: float | Mapping[str, float] | None) -> Any:
    if isinstance(v, Mapping):
        return {str(k): float(x) for k, x in v.items()}
    return None if v is None else float(v)


def _declared_offsets(given: float | Mapping[str, float] | None, named: Sequence[tuple[str, Recording]],
                      max_offset_s: float) -> dict[str, float | None]:
    """Recording name -> declared clock offset [s]: the argument, else the manifest's, else 0 when nothing is searched."""
    if isinstance(given, Mapping):
        unknown = sorted(set(map(str, given)) - {n for n, _ in named})
        if unknown:
            raise ParameterError(f"clock_offset_s: no recording named {', '.join(unknown)}; the recordings are "
                                 f"{', '.join(n for n, _ in named)}")
    out: dict[str, float | None] = {}
    for name, rec in named:
        man = rec.metadata.get("manifest")
        v: Any = given.get(name) if isinstance(given, Mapping) else given
        where = "clock_offset_s"
        if v is None and isinstance(man, Mapping) and man.get("sensor_clock_offset_s") is not None:
            v, where = man["sensor_clock_offset_s"], "the manifest's sensor_clock_offset_s"
        if v is None and max_offset_s == 0:
            v = 0.0
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer))
                              or not np.isfinite(v)):
            raise ParameterError(f"{name}: {where}: expected a finite number of seconds, got {v!r}")
        out[name] = None if v is None else float(v)
    return out


def _target_span(tchans: list[tuple[Channel, tuple[str, ...]]], name: str) -> tuple[int, int]:
    """First and last stamp [ns] at which any target has a valid sample."""
    firsts, lasts = [], []
    for ch, _ in tchans:
        ok = np.any(np.isfinite(ch.values), axis=1)
        if ok.any():
            firsts.append(int(ch.t_ns[np.argmax(ok)]))
            lasts.append(int(ch.t_ns[len(ok) - 1 - np.argmax(ok[::-1])]))
    if not firsts:
        raise DataError(f"{name}: the targets have no valid sample; check the frames/target channels")
    return min(firsts), max(lasts)

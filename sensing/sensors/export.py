"""Saving, exporting and using trained sensor regressors.

A model folder holds:

* ``weights.npz``: hyperparameters' learned arrays (normalisation and weights), loaded without
  pickle; with ``card.json`` it rebuilds the estimator (:func:`load_model`);
* ``model.pt``: a TorchScript module ``(B, W, C) float32 raw sensor windows -> (B, T) targets``
  (normalisation inside; the prediction is for the last sample of each window);
* ``model.onnx``: the same module for onnxruntime (batch dimension dynamic);
* ``card.json``: the model card (:func:`model_card`): input channels and columns, window,
  rate, normalisation, per-column statistics of the training inputs, target names and units,
  metrics, export parity, the checksums of the training recordings and of every file in the
  folder;
* ``report/``: ``report.md``, ``metrics.json`` and figures (prediction against truth over time,
  scatter, training curves), written by :func:`save_trained`.

:func:`train_sensor_model` is the whole path from recordings to a trained model with its
metrics (the ``softarm train-sensor`` command is a thin wrapper around it and
:func:`save_trained`).

:func:`estimate_recording` runs a model over a recording's raw sensors and returns ``q̂(t)`` as
a :class:`~sensing.Recording` (channel ``/estimate/q``, or ``/estimate/targets`` for other targets; on the
mocap clock when the clock offset is known, else on the sensor clock).  It first
compares the inputs with the training inputs recorded in the card (:func:`check_inputs`): sensors
in another unit, in another order or recalibrated give numbers that look fine and are wrong, so
inputs far outside the training data are named in a :class:`SensorInputWarning` (or refused with
``strict=True``).

A model trained with ``session_calibration=True`` (:mod:`sensing.sensors.calibration`) takes
*calibrated* channels: its card keeps the training channel space, and :func:`estimate_recording`
maps a recording's raw channels with the session's calibration (a stretch with mocap, or a straight
pose) before the model runs; without one it uses the training sessions' median map and checks the
channels' agreement with each other (:mod:`sensing.sensors.shift`), naming the channels that
differ beyond what the model saw.  Its TorchScript and ONNX modules take calibrated channels too.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Recording
from sensing.sensors.regressors import REGRESSORS
from sysid.errors import DataError, FileFormatError, ShapeError
from sysid.fileio import atomic_dir, sha256_file, utc_timestamp

__all__ = [
    "CARD_FORMAT",
    "CARD_VERSION",
    "LoadedModel",
    "model_card",
    "write_model_files",
    "save_model",
    "load_model",
    "load_torchscript",
    "onnx_session",
    "export_parity",
    "sliding_windows",
    "estimate_recording",
    "ESTIMATE_CHANNEL",
    "InputCheck",
    "SensorInputWarning",
    "check_inputs",
    "SPAN_FACTOR",
    "TrainResult",
    "train_sensor_model",
    "save_trained",
    "auto_groups",
]

CARD_FORMAT = "softarm.sensor-model"
CARD_VERSION = 1
ESTIMATE_CHANNEL = "/estimate/q"
"""Name of the estimate channel written by :func:`estimate_recording` (configuration targets)."""

_WEIGHTS, _TS, _ONNX, _CARD = "weights.npz", "model.pt", "model.onnx", "card.json"

SPAN_FACTOR = 5.0
"""Limit of :func:`check_inputs` on a sensor column's spread, noise and level.

A column is implausible when its spread (1st to 99th percentile) is more than ``SPAN_FACTOR``
times the training inputs' spread, when its noise (:func:`~sensing.sensors.dataset.input_statistics`)
is less than ``1 / SPAN_FACTOR`` of the training's, or when its median lies more than
``SPAN_FACTOR`` training spreads from the training median.

Why these: a unit slip multiplies spread, noise and level by 1000 (V read as mV) or 1/1000 (mV
read as V), a recalibrated sensor by its gain ratio; motion does not.  In the bundled sessions a
session's spread is 0.26x to 1.2x the training's per column, and a still arm spreads each sensor
over its noise only (1/250 of the training spread), so a small spread is no evidence: it is the
noise floor that says the unit is too large (every 1.5 s window of the test session has 0.54x to
5.5x the training noise; moving windows are the noisy ones, so noise is not used the other way).
A factor 5 leaves room for a session that moves more than the training did and flags unit slips
by a wide margin.
"""


class SensorInputWarning(UserWarning):
    """The sensor inputs given to a trained model do not look like the data it was trained on."""


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A model read back from its folder.

    Attributes
    ----------
    estimator
        The fitted regressor (:mod:`sensing.sensors.regressors`).
    card
        The model card (``card.json``).
    folder
        Where it was read from.
    """

    estimator: Any
    card: Mapping[str, Any]
    folder: Path

    @property
    def window(self) -> int:
        """Samples of history per prediction."""
        return int(self.card["inputs"]["window_samples"])

    @property
    def target_names(self) -> tuple[str, ...]:
        """Names of the predicted columns."""
        return tuple(self.card["outputs"]["names"])


# ================================================================================== windows
def sliding_windows(x: np.ndarray, window: int) -> np.ndarray:
    """All windows of ``window`` consecutive samples, as the exported modules take them.

    Parameters
    ----------
    x : (N, C)
        Samples, oldest first.
    window
        ``W``.

    Returns
    -------
    numpy.ndarray
        ``(N - W + 1, W, C)`` float32 (a copy); window ``i`` ends at sample ``i + W - 1``.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] < window:
        raise ShapeError(f"sliding_windows: need (N >= {window}, C) samples, got {x.shape}")
    return np.array(np.lib.stride_tricks.sliding_window_view(x, (window, x.shape[1]))[:, 0], order="C", copy=True)


# ================================================================================== export
@contextlib.contextmanager
def _quiet_export() -> Iterator[None]:
    """Silence the deprecation notices of ``torch.jit`` and the exporter's chatter (not errors)."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _example(estimator: Any) -> Any:
    import torch

    W, C = estimator.window_, estimator.n_features_in_
    x = np.broadcast_to(estimator.x_mean_, (2, W, C)).copy()
    x += np.linspace(-1.0, 1.0, W)[None, :, None] * estimator.x_scale_
    return torch.as_tensor(x, dtype=torch.float32)


def _export_torchscript(module: Any, example: Any, path: Path) -> None:
    import torch

    with _quiet_export(), torch.no_grad():
        traced = torch.jit.trace(module, example)
        torch.jit.save(traced, str(path))
    _stable_serialization_id(path)


def _stable_serialization_id(path: Path) -> None:
    """Replace the random id a TorchScript archive carries by one derived from its content.

    ``torch.jit.save`` writes ``<archive>/.data/serialization_id``, a random 40-digit number, so
    two saves of the same model differ in those bytes (and in the entry's CRC-32).  The id only
    tells archives apart; derived from the SHA-256 of every other entry, it still does, and the
    same model gives the same bytes.  The entry is stored uncompressed, so the new digits (the same
    count) are written in place and its CRC-32 updated in the local header, the data descriptor
    and the central directory; the zip layout (and the alignment torch relies on) is unchanged.
    An archive without such an entry is left as it is.
    """
    import struct
    import zipfile
    import zlib

    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as z:
        infos = z.infolist()
        target = next((i for i in infos if i.filename.endswith(".data/serialization_id")), None)
        if target is None or target.compress_type != zipfile.ZIP_STORED:
            return
        digest = hashlib.sha256()
        for info in infos:
            if info is not target:
                digest.update(info.filename.encode("utf-8") + b"\0" + z.read(info))
    off = target.header_offset
    n_name, n_extra = struct.unpack_from("<HH", data, off + 26)
    start = off + 30 + n_name + n_extra
    end = start + target.file_size
    width = target.file_size
    new = f"{int(digest.hexdigest(), 16) % 10 ** width:0{width}d}".encode("ascii")
    data[start:end] = new
    crc = struct.pack("<I", zlib.crc32(new))
    if struct.unpack_from("<I", data, off + 14)[0]:
        data[off + 14:off + 18] = crc
    if target.flag_bits & 0x08:  # a data descriptor follows the data, with or without its signature
        at = end + 4 if data[end:end + 4] == b"PK\x07\x08" else end
        data[at:at + 4] = crc
    name = target.filename.encode("utf-8")
    pos = data.find(b"PK\x01\x02", end)
    while pos >= 0:
        (n,) = struct.unpack_from("<H", data, pos + 28)
        if data[pos + 46:pos + 46 + n] == name:
            data[pos + 16:pos + 20] = crc
            break
        pos = data.find(b"PK\x01\x02", pos + 4)
    path.write_bytes(bytes(data))


def _export_onnx(module: Any, example: Any, path: Path) -> None:
    import torch

    try:
        import onnxscript  # noqa: F401  (the exporter needs it)
    except ImportError as err:
        raise FileFormatError("ONNX export needs the onnxscript package; pip install onnxscript "
                              "(or pass onnx=False / --no-onnx)") from err
    with _quiet_export():
        torch.onnx.export(module, (example,), str(path), input_names=["sensors"], output_names=["targets"],
                          dynamic_shapes={"x": {0: torch.export.Dim.DYNAMIC}}, dynamo=True, verbose=False,
                          external_data=False)


def load_torchscript(folder: str | Path) -> Any:
    """The TorchScript module of a model folder (``(B, W, C)`` float32 -> ``(B, T)``)."""
    import torch

    p = Path(folder) / _TS
    if not p.is_file():
        raise FileFormatError(f"{p}: no TorchScript model in this folder; train again or check the path")
    with _quiet_export():
        mod = torch.jit.load(str(p))
    mod.eval()
    return mod


def onnx_session(folder: str | Path, *, threads: int = 1) -> Any:
    """An onnxruntime session of the model folder's ``model.onnx`` (CPU, ``threads`` threads).

    Input ``"sensors"`` ``(B, W, C)`` float32, output ``"targets"`` ``(B, T)``.
    """
    try:
        import onnxruntime as ort
    except ImportError as err:
        raise FileFormatError("running ONNX models needs onnxruntime; pip install onnxruntime") from err
    p = Path(folder) / _ONNX
    if not p.is_file():
        raise FileFormatError(f"{p}: no ONNX model in this folder; train without --no-onnx")
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])


def export_parity(estimator: Any, folder: str | Path, x: np.ndarray) -> dict[str, float]:
    """Largest differences between the eager model and its exports on the same windows.

    Parameters
    ----------
    estimator
        The fitted regressor.
    folder
        A folder with ``model.pt`` (and ``model.onnx`` if exported).
    x : (N, C)
        Raw sensor samples (all their windows are compared).

    Returns
    -------
    dict
        ``torchscript_max_abs``, ``onnx_max_abs`` (absent without ONNX) in units of the target
        scale ``y_scale`` [1] (so that targets in metres and in newtons count alike), and
        ``n_windows``.
    """
    import torch

    win = sliding_windows(x, estimator.window_)
    eager_mod = estimator.export_module()
    with torch.no_grad():
        eager = eager_mod(torch.as_tensor(win)).double().numpy()
        ts = load_torchscript(folder)(torch.as_tensor(win)).double().numpy()
    scale = np.asarray(estimator.y_scale_)
    out = {"torchscript_max_abs": float(np.max(np.abs(ts - eager) / scale)), "n_windows": int(win.shape[0])}
    if (Path(folder) / _ONNX).is_file():
        onx = onnx_session(folder).run(None, {"sensors": win})[0].astype(np.float64)
        out["onnx_max_abs"] = float(np.max(np.abs(onx - eager) / scale))
    return out


# ================================================================================== card
def _n_parameters(estimator: Any) -> int:
    """Learned weights (normalisation statistics not counted)."""
    return int(sum(np.asarray(v).size for k, v in estimator.state_arrays().items()
                   if k.startswith("net.") or k in ("coef_", "intercept_")))


def model_card(estimator: Any, dataset: Any, *, metrics: Mapping[str, Any] | None = None,
               geometry: Mapping[str, Any] | None = None, training_s: float | None = None,
               extra: Mapping[str, Any] | None = None, session_calibration: Any = None) -> dict[str, Any]:
    """The JSON model card of a trained regressor.

    Parameters
    ----------
    estimator
        The fitted regressor.
    dataset
        The :class:`~sensing.sensors.dataset.SensorDataset` it was trained on (channels, rate,
        normalisation, clock offsets, splits, recording checksums).
    metrics
        Evaluation results (e.g. ``{"test": RegressionMetrics.to_dict(), "baselines": ...}``).
    geometry
        Segment rest lengths and sensor radius used for the configuration targets [m].
    training_s
        Wall time of the fit [s]: not recorded in the card, which stays byte-identical between
        runs; :func:`save_trained` writes it to ``report/timings.json``.
    extra
        Anything else to record (settings of the command, ...).
    session_calibration
        The :class:`~sensing.sensors.calibration.SessionCalibration` of a model trained on
        calibrated channels (``dataset`` is then the calibrated one), recorded as
        ``session_calibration``.

    Returns
    -------
    dict
        JSON-ready; :func:`save_model` adds the file checksums.
    """
    import sysid

    summary = dataset.summary()
    params = estimator.get_params()
    training: dict[str, Any] = {}
    for k in ("n_epochs_", "best_epoch_", "best_val_loss_"):
        if hasattr(estimator, k):
            training[k.rstrip("_")] = getattr(estimator, k)
    channels = list(dataset.sensor_channel) if isinstance(dataset.sensor_channel, (list, tuple)) \
        else [dataset.sensor_channel]
    layout = ("(batch, window, columns) float32, oldest sample first, raw values in the input unit; "
              "the output is for the last sample of each window")
    if session_calibration is not None:
        layout = ("(batch, window, columns) float32, oldest sample first, calibrated channels z = (x - offset) / "
                  "gain of the session's calibration (session_calibration); the output is for the last sample of "
                  "each window")
    card = {
        "format": CARD_FORMAT,
        "format_version": CARD_VERSION,
        "softarm_version": sysid.__version__,
        "created_utc": utc_timestamp(),  # SOURCE_DATE_EPOCH when set
        "model": {"kind": estimator.kind, "class": type(estimator).__name__, "params": params,
                  "n_parameters": _n_parameters(estimator), "training": training},
        "inputs": {
            "channels": channels, "fields": list(dataset.sensor_fields), "unit": dataset.sensor_unit,
            "n_columns": int(estimator.n_features_in_), "rate_hz": float(dataset.rate_hz),
            "window_samples": int(estimator.window_), "window_s": float(estimator.window_ / dataset.rate_hz),
            "layout": layout,
            # sensor stamp - mocap stamp of a new session on the same clocks (None: each had its own)
            "clock_offset_s": dataset.clock_offset_s,
            "clock_offset_spread_s": dataset.training_clock_offset()[1],
        },
        "outputs": {"names": list(dataset.target_names), "units": list(dataset.target_units),
                    "targets": list(dataset.settings.get("targets", [])), "geometry": dict(geometry or {})},
        "normalisation": {"x_mean": estimator.x_mean_.tolist(), "x_scale": estimator.x_scale_.tolist(),
                          "y_mean": estimator.y_mean_.tolist(), "y_scale": estimator.y_scale_.tolist(),
                          "computed_on": "training blocks only"},
        "training_data": {
            "input_statistics": dataset.input_statistics("train"),
            "recordings": summary["sources"], "clock_offsets": summary["clock_offsets"],
            "splits": summary["splits"], "dataset_window": summary["window"], "settings": summary["settings"],
        },
        "metrics": dict(metrics or {}),
        "extra": dict(extra or {}),
    }
    if session_calibration is not None:
        card["session_calibration"] = session_calibration.to_dict()
    return card


def write_model_files(estimator: Any, folder: str | Path, card: Mapping[str, Any], *, onnx: bool = True,
                      parity_x: np.ndarray | None = None) -> dict[str, Any]:
    """Write weights, TorchScript, ONNX and the card into an existing folder.

    Parameters
    ----------
    estimator
        The fitted regressor.
    folder
        Target folder (a temporary one inside :func:`save_model`).
    card
        From :func:`model_card`; ``files`` (checksums) and ``parity`` are added.
    onnx
        Also write ``model.onnx``.
    parity_x : (N, C), optional
        Raw samples on which the exports are compared with the eager model.

    Returns
    -------
    dict
        The card as written.
    """
    folder = Path(folder)
    arrays = estimator.state_arrays()
    with open(folder / _WEIGHTS, "wb") as fh:
        np.savez(fh, **arrays)
    module = estimator.export_module()
    example = _example(estimator)
    _export_torchscript(module, example, folder / _TS)
    if onnx:
        _export_onnx(module, example, folder / _ONNX)
    card = dict(card)
    if parity_x is not None:
        card["parity"] = export_parity(estimator, folder, parity_x)
    card["files"] = {p.name: sha256_file(p) for p in sorted(folder.iterdir()) if p.is_file() and p.name != _CARD}
    (folder / _CARD).write_text(json.dumps(card, indent=2, sort_keys=False, default=_json_default) + "\n",
                                encoding="utf-8")
    return card


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_model(estimator: Any, folder: str | Path, card: Mapping[str, Any], *, force: bool = False,
               onnx: bool = True, parity_x: np.ndarray | None = None) -> Path:
    """Write a model folder atomically (built in a temporary sibling, then moved into place).

    Raises
    ------
    OutputExistsError
        If ``folder`` exists and ``force`` is false.
    """
    with atomic_dir(folder, force=force) as tmp:
        write_model_files(estimator, tmp, card, onnx=onnx, parity_x=parity_x)
    return Path(folder)


def load_model(folder: str | Path) -> LoadedModel:
    """Read a model folder back (card + weights -> the fitted estimator; no pickle).

    Raises
    ------
    FileFormatError
        Missing or unreadable files, or a card of another format/version, or files whose
        checksums do not match the card.
    """
    folder = Path(folder)
    card_p = folder / _CARD
    if not card_p.is_file():
        raise FileFormatError(f"{folder}: not a sensor model folder (no {_CARD}); give the folder written by "
                              "softarm train-sensor")
    try:
        card = json.loads(card_p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise FileFormatError(f"{card_p}: unreadable model card ({err}); train the model again") from err
    if card.get("format") != CARD_FORMAT or card.get("format_version") != CARD_VERSION:
        raise FileFormatError(f"{card_p}: format {card.get('format')!r} v{card.get('format_version')!r} is not "
                              f"{CARD_FORMAT} v{CARD_VERSION}; train the model again with this softarm")
    w = folder / _WEIGHTS
    want = card.get("files", {}).get(_WEIGHTS)
    if not w.is_file():
        raise FileFormatError(f"{w}: missing; the model folder is incomplete, train it again")
    if want is not None and sha256_file(w) != want:
        raise FileFormatError(f"{w}: checksum differs from the card; the folder was modified, train it again")
    kind = card["model"]["kind"]
    if kind not in REGRESSORS:
        raise FileFormatError(f"{card_p}: unknown model kind {kind!r}")
    with np.load(w, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    est = REGRESSORS[kind].from_state(dict(card["model"]["params"]), arrays)
    return LoadedModel(estimator=est, card=card, folder=folder)


# ================================================================================== use
def _sensor_inputs(recording: Recording, channels: Sequence[str], card: Mapping[str, Any],
                   name: str) -> tuple[np.ndarray, np.ndarray]:
    from sensing.sensors.dataset import check_sensor_columns, sensor_inputs

    rate = float(card["inputs"]["rate_hz"])
    rec_rate = recording[channels[0]].rate_hz if channels[0] in recording else float("nan")
    t0, x, fields, _, _ = sensor_inputs(recording, channels, rate_hz=rate, name=name)
    n_want = int(card["inputs"]["n_columns"])
    if x.shape[1] != n_want:
        raise ShapeError(
            f"{name}: the sensor channel(s) {', '.join(channels)} have {x.shape[1]} columns but the model was "
            f"trained on {n_want} ({', '.join(card['inputs']['fields'])}); use the recording's matching sensor "
            "topic (--sensor-topic) or a model trained on these sensors"
        )
    check_sensor_columns(x, fields, name=name, channel=",".join(channels))
    if np.isfinite(rec_rate) and abs(rec_rate - rate) > 0.02 * rate:
        raise DataError(f"{name}: sensors are sampled at {rec_rate:.1f} Hz but the model was trained at {rate:.1f} Hz; "
                        "its window would span another duration; record at the training rate or retrain")
    return t0, x


@dataclass(frozen=True, eq=False)
class InputCheck:
    """Sensor inputs compared column by column with a model's training inputs (:func:`check_inputs`).

    Attributes
    ----------
    fields
        ``C`` column names (the model's).
    span_ratio : (C,)
        Spread (1st to 99th percentile) of the inputs over the training inputs' spread [1].
    noise_ratio : (C,)
        Noise level of the inputs over the training inputs' [1] (NaN where either is zero:
        no verdict).
    shift : (C,)
        Median of the inputs minus the training median, in training spreads [1].
    flagged : (C,) bool
        Implausible columns: ``span_ratio > SPAN_FACTOR``, ``noise_ratio < 1 / SPAN_FACTOR`` or
        ``|shift| > SPAN_FACTOR`` (see :data:`SPAN_FACTOR`).
    unit
        Unit of the training inputs.
    """

    fields: tuple[str, ...]
    span_ratio: np.ndarray
    noise_ratio: np.ndarray
    shift: np.ndarray
    flagged: np.ndarray
    unit: str = ""

    @property
    def ok(self) -> bool:
        """No column is implausible."""
        return not bool(np.any(self.flagged))

    def message(self, name: str = "recording") -> str:
        """One line naming the implausible columns, their spread, noise and level, and what to check."""
        idx = np.flatnonzero(self.flagged)
        labels = [self.fields[j] if j < len(self.fields) else f"c{j}" for j in idx]

        def span(v: np.ndarray, fmt: str) -> str:
            v = v[np.isfinite(v)]
            if v.size == 0:
                return "-"
            lo, hi = f"{v.min():{fmt}}", f"{v.max():{fmt}}"
            return lo if lo == hi else f"{lo} to {hi}"

        unit = f" [{self.unit}]" if self.unit else ""
        return (f"{name}: sensor columns {', '.join(labels)} ({idx.size} of {self.flagged.size}) are far from the "
                f"model's training inputs{unit}: spread {span(self.span_ratio[idx], '.3g')}x the training's, "
                f"noise {span(self.noise_ratio[idx], '.3g')}x, median {span(self.shift[idx], '+.3g')} training "
                f"spreads off (plausible: spread up to {SPAN_FACTOR:g}x, noise over 1/{SPAN_FACTOR:g}x, median "
                f"within {SPAN_FACTOR:g} spreads); the estimate would extrapolate: check the unit (V or mV), the "
                "channel order and whether the sensors were recalibrated, or retrain on such data")


def check_inputs(model: LoadedModel | Mapping[str, Any], x: np.ndarray) -> InputCheck | None:
    """Compare sensor inputs with the training inputs recorded in the model card.

    Parameters
    ----------
    model
        A :class:`LoadedModel` or its card.
    x : (N, C)
        Raw sensor values in the model's column order, oldest first [sensor unit]; NaN where
        missing.

    Returns
    -------
    InputCheck or None
        ``None`` when the card has no training input statistics (a model saved by an older
        softarm); the rule is in :attr:`InputCheck.flagged` and :data:`SPAN_FACTOR`.

    Raises
    ------
    ShapeError
        ``x`` has another number of columns than the recorded statistics.
    """
    from sensing.sensors.dataset import input_statistics

    card = model.card if isinstance(model, LoadedModel) else model
    ref = card.get("training_data", {}).get("input_statistics")
    if not ref:
        return None
    lo_t, hi_t, mn_t, mx_t, med_t, noise_t = (np.asarray(ref[k], dtype=np.float64)
                                             for k in ("p01", "p99", "min", "max", "median", "noise_std"))
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != lo_t.size:
        raise ShapeError(f"check_inputs: need (N, {lo_t.size}) samples, got {x.shape}")
    new = input_statistics(x)
    lo, hi, med, noise = (np.asarray(new[k], dtype=np.float64) for k in ("p01", "p99", "median", "noise_std"))
    span_t = hi_t - lo_t
    # a column held at one value for 98 % of the training still has a minimum-to-maximum range
    span_t = np.where(span_t > 0, span_t, mx_t - mn_t)
    usable = np.isfinite(span_t) & (span_t > 0)  # a column without a range gives no verdict
    safe = np.where(usable, span_t, 1.0)
    ratio = np.where(usable, (hi - lo) / safe, np.nan)
    shift = np.where(usable, (med - med_t) / safe, np.nan)
    # quantised sensors can have zero noise (steps below one count): no verdict from noise then
    has_noise = np.isfinite(noise_t) & (noise_t > 0) & np.isfinite(noise) & (noise > 0)
    noise_ratio = np.where(has_noise, noise / np.where(has_noise, noise_t, 1.0), np.nan)
    with np.errstate(invalid="ignore"):  # NaN compares False: no verdict
        flagged = (ratio > SPAN_FACTOR) | (noise_ratio < 1.0 / SPAN_FACTOR) | (np.abs(shift) > SPAN_FACTOR)
    fields = tuple(card.get("inputs", {}).get("fields", ref.get("fields", ())))
    return InputCheck(fields=fields, span_ratio=ratio, noise_ratio=noise_ratio, shift=shift, flagged=flagged,
                      unit=str(card.get("inputs", {}).get("unit", "") or ""))


def estimate_recording(model: LoadedModel | str | Path, recording: Recording, *,
                       sensor_channels: Sequence[str] | None = None, name: str = "recording",
                       channel_name: str | None = None, strict: bool = False,
                       calibration: Any = None, clock_offset_s: float | None = None) -> Recording:
    """Run a trained model over a recording's raw sensors.

    Parameters
    ----------
    model
        A :class:`LoadedModel` or its folder.
    recording
        Holds the sensor channel(s) the model was trained on (or ``sensor_channels``).
    sensor_channels
        Sensor channel names to use instead of the card's.
    name
        Recording name for messages.
    channel_name
        Name of the output channel (default :data:`ESTIMATE_CHANNEL` for configuration targets,
        ``/estimate/targets`` otherwise).
    strict
        Refuse sensor inputs far outside the training inputs (:func:`check_inputs`), or
        channels that disagree with each other beyond what the model saw
        (:func:`sensing.sensors.shift.check_shift`, models trained with session calibration),
        instead of warning about them.
    calibration
        The session's :class:`~sensing.sensors.calibration.ChannelMap`
        (:func:`~sensing.sensors.calibration.calibration_from_recording`,
        :func:`~sensing.sensors.calibration.rest_calibration`), for a model trained with session
        calibration; ``None``: the training sessions' median map, checked channel by channel.
    clock_offset_s
        The recording's ``sensor stamp - reference stamp`` [s], declared; default: the
        recording's manifest ``sensor_clock_offset_s``, else the model card's
        (:func:`~sensing.sensors.clock.output_clock_offset`).

    Returns
    -------
    Recording
        One continuous channel with the target fields
        (:func:`~sensing.sensors.dataset.output_fields`) and units (NaN for
        the first ``window - 1`` samples of each stretch without gaps, which lack history),
        stamped on the reference (mocap) clock when a clock offset is known (each sample at its
        sensor stamp minus the offset), else on the sensor clock; ``metadata["estimate"]`` says
        which (``clock``, ``clock_offset_s``, ``clock_offset_from``),
        metadata names the model and the source recording (and the calibration used and the
        flagged channels, for a model trained with session calibration).

    Raises
    ------
    DataError
        The sensor channel is missing, has a constant (dead) column or another sample rate; or,
        with ``strict``, the inputs are far outside the training inputs; or a calibration is
        given for a model trained on raw channels.
    ShapeError
        The number of sensor columns differs from the model's.

    Warns
    -----
    SensorInputWarning
        The inputs are far outside the training inputs, or channels disagree beyond what the
        model saw (without ``strict``), or the card has no training input statistics to compare
        with (the check was skipped).
    """
    from sensing.sensors.calibration import calibrate_inputs

    loaded = model if isinstance(model, LoadedModel) else load_model(model)
    card = loaded.card
    channels = list(sensor_channels) if sensor_channels else list(card["inputs"]["channels"])
    t_ns, x = _sensor_inputs(recording, channels, card, name)
    x, used, shift = calibrate_inputs(card, x, calibration, name=name)
    if shift is not None and not shift.ok:
        if strict:
            raise DataError(shift.message(name, used.hint()))
        warnings.warn(shift.message(name, used.hint()), SensorInputWarning, stacklevel=2)
    check = check_inputs(loaded, x)
    if shift is not None and not shift.ok:
        pass  # the channels are already named; their spread would only repeat it
    elif check is None:
        warnings.warn(f"{loaded.folder}: the model card records no statistics of the training inputs (saved by an "
                      "older softarm); the check of the sensor inputs against them was skipped; train the model "
                      "again to enable it", SensorInputWarning, stacklevel=2)
    elif not check.ok:
        if strict:
            raise DataError(check.message(name))
        warnings.warn(check.message(name), SensorInputWarning, stacklevel=2)
    est = loaded.estimator
    out = np.full((x.shape[0], len(loaded.target_names)), np.nan)
    ok = np.all(np.isfinite(x), axis=1)
    d = np.diff(np.r_[0, ok.astype(np.int8), 0])
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
        if b - a >= est.window_:
            out[a:b] = est.predict(x[a:b])
    units = card["outputs"]["units"]
    unit = units[0] if len(set(units)) == 1 else "mixed"
    is_q = "configuration" in card["outputs"].get("targets", [])
    ch_name = channel_name or (ESTIMATE_CHANNEL if is_q else "/estimate/targets")
    from sensing.sensors.clock import output_clock_offset
    from sensing.sensors.dataset import output_fields

    fields = output_fields(loaded.target_names)
    offset, offset_from = output_clock_offset(card, recording, clock_offset_s)
    t_out = t_ns if offset is None else t_ns - int(round(offset * 1e9))
    ch = Channel(t_out, out, unit=unit, source=ch_name, fields=fields, kind="continuous")
    meta = {
        "name": f"{name} (estimate)",
        "estimate": {"model_folder": str(loaded.folder), "model_kind": card["model"]["kind"],
                     "model_files": card.get("files", {}), "sensor_channels": channels,
                     "source_sha256": recording.metadata.get("sha256"), "units": list(units),
                     "window_samples": loaded.window, "targets": list(loaded.target_names),
                     "clock": "sensor" if offset is None else "reference", "clock_offset_s": offset,
                     "clock_offset_from": offset_from},
    }
    if used is not None:
        meta["estimate"]["calibration"] = used.to_dict()
        meta["estimate"]["flagged_channels"] = list(shift.flagged_fields) if shift is not None else []
    return Recording({ch_name: ch}, (), meta)


# ================================================================================== training path
@dataclass(frozen=True, eq=False)
class TrainResult:
    """A trained regressor with everything needed to judge and save it.

    Attributes
    ----------
    estimator
        The fitted model.
    dataset
        The :class:`~sensing.sensors.dataset.SensorDataset` it was trained on.
    split
        The split the metrics are on (``"test"``, or ``"validation"`` when there is no test).
    metrics
        :class:`~sensing.sensors.metrics.RegressionMetrics` of the model on ``split``.
    baseline
        The same for the ridge baseline fitted on the same training blocks.
    predictions, baseline_predictions
        Per-block predictions on ``split``.
    training_s
        Wall time of the model's fit [s].
    geometry
        Segment rest lengths and sensor radius used for configuration targets [m].
    calibration
        The :class:`~sensing.sensors.calibration.SessionCalibration` when trained on calibrated
        channels (``dataset`` is then the calibrated one), else ``None``.
    """

    estimator: Any
    dataset: Any
    split: str
    metrics: Any
    baseline: Any
    predictions: list[np.ndarray]
    baseline_predictions: list[np.ndarray]
    training_s: float
    geometry: Mapping[str, Any]
    calibration: Any = None

    def card(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The model card (without file checksums and parity, added when saved)."""
        metrics = {"split": self.split, "model": self.metrics.to_dict(), "ridge_baseline": self.baseline.to_dict(),
                   "nrmse_ratio_to_ridge": float(self.metrics.overall_nrmse / self.baseline.overall_nrmse)}
        return model_card(self.estimator, self.dataset, metrics=metrics, geometry=self.geometry,
                          training_s=self.training_s, extra=extra, session_calibration=self.calibration)


def auto_groups(dataset: Any) -> int:
    """One group per segment for configuration targets with the same number of sensors per segment.

    Returns ``n`` when the targets are exactly the configuration (``3 n`` columns) and the
    sensor columns split into ``n`` equal groups (ordered segment by segment), else 1.
    """
    from sensing.sensors.calibration import segment_groups

    return segment_groups(dataset)


def _holdout_offsets(holdout: Any, calibration_s: float, options: Mapping[str, Any], start: int = 0) -> dict[
        str, float]:
    """Clock offsets of held-out sessions estimated on their calibration stretches (those not declared)."""
    from sensing.sensors.session_maps import stretch_clock_offset

    given = options.get("clock_offset_s")
    if given is not None and not isinstance(given, Mapping):
        return {}  # one value declared for every recording
    named = dict(holdout) if isinstance(holdout, Mapping) else {
        str(r.metadata.get("name") or Path(str(r.metadata.get("path") or r.metadata.get("source")
                                                  or f"recording{start + i}")).name): r
        for i, r in enumerate(holdout)}  # named as build_dataset names them
    out = {}
    keys = ("sensor_channel", "targets", "frames", "base_frame", "length_m", "radius_m", "tangent_axis",
            "max_offset_s", "rate_hz")
    for name, rec in named.items():
        man = rec.metadata.get("manifest")
        if (isinstance(given, Mapping) and name in given) or (isinstance(man, Mapping) and
                                                               man.get("sensor_clock_offset_s") is not None):
            continue
        out[name] = stretch_clock_offset(rec, (0.0, float(calibration_s)), name=name,
                                         **{k: options[k] for k in keys if options.get(k) is not None})
    return out


def train_sensor_model(
    recordings: Sequence[Recording] | Mapping[str, Recording],
    *,
    kind: str = "temporal",
    params: Mapping[str, Any] | None = None,
    groups: int | str = "auto",
    holdout: Sequence[Recording] | Mapping[str, Recording] = (),
    callback: Any = None,
    session_calibration: bool = False,
    calibration_s: float = 10.0,
    **dataset_options: Any,
) -> TrainResult:
    """Recordings of raw sensors and mocap -> a trained regressor, its metrics and a ridge baseline.

    Parameters
    ----------
    recordings, holdout
        Training sessions and held-out sessions (see :func:`~sensing.sensors.dataset.build_dataset`).
    kind
        ``"temporal"``, ``"mlp"``, ``"ridge"`` or ``"lagged-ridge"``.
    params
        Hyperparameters of the model (see :mod:`sensing.sensors.regressors`).
    groups
        ``"auto"`` (:func:`auto_groups`) or an integer; ignored by the ridge models.
    callback
        ``callback(epoch, train_loss, val_loss)`` during training.
    session_calibration
        Learn on calibrated channels (:func:`sensing.sensors.calibration.calibrate_dataset`):
        every training session is mapped into the training channel space by its own map, the
        MLP and the temporal model are trained with random gains, offsets and drifts
        (:data:`~sensing.sensors.calibration.AUGMENT_DEFAULTS` unless ``params`` sets them), and
        each held-out session is calibrated on its first ``calibration_s`` seconds with mocap
        (its clock offset estimated there, unless declared) and scored on the rest.
    calibration_s
        Length of a held-out session's calibration stretch [s].
    **dataset_options
        Passed to :func:`~sensing.sensors.dataset.build_dataset` (``sensor_channel``, ``frames``,
        ``targets``, ``length_m``, ``radius_m``, ``block_s``, ``fractions``, ``seed``, ...).

    Returns
    -------
    TrainResult
    """
    import time

    from sensing.sensors.dataset import build_dataset
    from sensing.sensors.metrics import evaluate
    from sensing.sensors.regressors import make_regressor

    est0 = make_regressor(kind, **dict(params or {}))
    window = max(int(dataset_options.pop("window", 64)), est0.window_)
    cal = None
    if session_calibration and holdout:
        declared = _holdout_offsets(holdout, calibration_s, dataset_options,
                                    start=0 if isinstance(recordings, Mapping) else
                                    1 if isinstance(recordings, Recording) else len(recordings))
        if declared:
            given = dataset_options.get("clock_offset_s")
            dataset_options["clock_offset_s"] = {**(dict(given) if isinstance(given, Mapping) else {}), **declared}
    ds = build_dataset(recordings, holdout=holdout, window=window, **dataset_options)
    p = dict(params or {})
    if session_calibration:
        from sensing.sensors.calibration import AUGMENT_DEFAULTS, calibrate_dataset

        aug = {k: float(p.get(k, v)) for k, v in AUGMENT_DEFAULTS.items()} if kind in ("mlp", "temporal") else {}
        p.update(aug)
        ds, cal = calibrate_dataset(ds, calibration_s=calibration_s, augmentation=aug)
    if kind in ("mlp", "temporal") and "groups" not in p:
        p["groups"] = auto_groups(ds) if groups == "auto" else int(groups)
    est = make_regressor(kind, **p)
    Xtr, ytr = ds.xy("train")
    Xv, yv = ds.xy("validation")
    val = (Xv, yv) if Xv else None
    t0 = time.perf_counter()
    est.fit(Xtr, ytr, validation=val, callback=callback)
    training_s = time.perf_counter() - t0
    split = "test" if ds.blocks_of("test") else "validation"
    Xe, ye = ds.xy(split)
    if not Xe:
        raise DataError("nothing to evaluate on: no test or validation blocks; give holdout recordings or "
                        "non-zero validation/test fractions")
    pred = est.predict(Xe)
    ridge = make_regressor("ridge").fit(Xtr, ytr)
    pred_r = ridge.predict(Xe)
    opts = {"rate_hz": ds.rate_hz, "names": ds.target_names, "units": ds.target_units, "skip": ds.window - 1}
    geometry = {k: ds.settings.get(k) for k in ("length_m", "radius_m")}
    return TrainResult(estimator=est, dataset=ds, split=split, metrics=evaluate(ye, pred, **opts),
                       baseline=evaluate(ye, pred_r, **opts), predictions=pred, baseline_predictions=pred_r,
                       training_s=training_s, geometry=geometry, calibration=cal)


def _fmt(v: Any, scale: float = 1.0, digits: int = 4) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v * scale:.{digits}g}"


def _report_md(result: TrainResult, card: Mapping[str, Any], figures: bool = True) -> str:
    m, b = result.metrics, result.baseline
    ds = result.dataset
    lines = [
        f"# Sensor model report: {result.estimator.kind}",
        "",
        f"Inputs: {', '.join(ds.sensor_channel)} ({len(ds.sensor_fields)} columns, {ds.sensor_unit}) at "
        f"{ds.rate_hz:g} Hz; window {result.estimator.window_} samples "
        f"({1e3 * result.estimator.window_ / ds.rate_hz:.0f} ms).",
        f"Targets: {', '.join(ds.target_names)}.",
        f"Metrics on the {result.split} split ({m.n_samples} samples; first {ds.window - 1} samples of each "
        "block skipped for every model).",
        "",
        "| | model | ridge baseline |",
        "|---|---|---|",
        f"| overall normalised RMSE | {_fmt(m.overall_nrmse)} | {_fmt(b.overall_nrmse)} |",
        f"| ... steady phases | {_fmt(m.overall_nrmse_steady)} | {_fmt(b.overall_nrmse_steady)} |",
        f"| ... moving phases ({100 * m.moving_fraction:.0f} % of samples) | {_fmt(m.overall_nrmse_moving)} | "
        f"{_fmt(b.overall_nrmse_moving)} |",
        f"| lag behind the truth [ms] | {_fmt(m.lag_s, 1e3, 3)} | {_fmt(b.lag_s, 1e3, 3)} |",
        "",
        "| target | unit | RMSE | R² | RMSE steady | RMSE moving | lag [ms] | ridge RMSE |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for j, n in enumerate(m.names):
        lines.append(f"| {n} | {m.units[j]} | {_fmt(m.rmse[j])} | {_fmt(m.r2[j])} | {_fmt(m.rmse_steady[j])} | "
                     f"{_fmt(m.rmse_moving[j])} | {_fmt(m.lag_per_target_s[j], 1e3, 3)} | {_fmt(b.rmse[j])} |")
    lines += ["", "Clock offsets (sensor stamp minus mocap stamp; estimated by cross-correlation on each recording's "
              "training blocks, declared, or the training recordings' median for held-out ones):", ""]
    for k, v in ds.clock_offsets.items():
        how = f"score {v.score:.3f}" if v.source == "estimated" else v.source
        lines.append(f"- {k}: {1e3 * v.offset_s:+.2f} ms ({how})")
    off = card.get("inputs", {}).get("clock_offset_s")
    lines.append(f"- for a new session (estimate): {1e3 * off:+.2f} ms" if off is not None else
                 "- for a new session (estimate): none (the training offsets differ: declare it)")
    par = card.get("parity", {})
    if par:
        lines += ["", "Export parity (max |export - eager| / target scale): "
                  + ", ".join(f"{k} {v:.2g}" for k, v in par.items() if k.endswith("max_abs"))]
    tr = card["model"]["training"]
    lines += ["", "Training: " + (f"{tr['n_epochs']} epochs (best {tr['best_epoch']})" if "n_epochs" in tr
                                  else "closed form") + "; wall time in timings.json", "",
              ("Figures: timeseries.png, scatter.png" + (", training.png" if "n_epochs" in tr else "")
               if figures else "Figures: not drawn")]
    return "\n".join(lines) + "\n"


def _write_report(result: TrainResult, card: Mapping[str, Any], folder: Path, figures: bool = True) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if not figures:
        _write_report_text(result, card, folder, figures=False)
        return
    from sensing.sensors.metrics import moving_mask, plot_prediction, plot_scatter, plot_training

    ds = result.dataset
    blocks = ds.blocks_of(result.split)
    b0 = max(range(len(blocks)), key=lambda i: blocks[i].n_samples)
    blk = blocks[b0]
    t = (blk.t_ns - blk.t_ns[0]) * 1e-9
    mv = moving_mask(blk.y, 1.0 / ds.rate_hz, scale=ds.y_scale)
    fig = plot_prediction(t, blk.y, {result.estimator.kind: result.predictions[b0],
                                     "ridge": result.baseline_predictions[b0]},
                          names=ds.target_names, units=ds.target_units, moving=mv,
                          title=f"{blk.recording}: prediction vs truth (grey: moving)")
    fig.savefig(folder / "timeseries.png", dpi=90)
    yt = np.concatenate([b.y[ds.window - 1:] for b in blocks])
    yp = np.concatenate([p[ds.window - 1:] for p in result.predictions])
    plot_scatter(yt, yp, names=ds.target_names, units=ds.target_units,
                 title=f"{result.estimator.kind} on the {result.split} split").savefig(folder / "scatter.png", dpi=90)
    hist = getattr(result.estimator, "history_", None)
    if hist:
        plot_training(hist, result.estimator.best_epoch_).savefig(folder / "training.png", dpi=90)
    _write_report_text(result, card, folder)


def _write_report_text(result: TrainResult, card: Mapping[str, Any], folder: Path, figures: bool = True) -> None:
    (folder / "metrics.json").write_text(json.dumps(card["metrics"], indent=2, default=_json_default) + "\n",
                                         encoding="utf-8")
    (folder / "report.md").write_text(_report_md(result, card, figures), encoding="utf-8")
    # wall times vary from run to run: kept out of the card and the report so that those are reproducible
    (folder / "timings.json").write_text(json.dumps({"training_s": result.training_s}, indent=2) + "\n",
                                         encoding="utf-8")


def save_trained(result: TrainResult, folder: str | Path, *, force: bool = False, onnx: bool = True,
                 extra: Mapping[str, Any] | None = None, figures: bool = True) -> Path:
    """Write the model folder and its report atomically (nothing is left behind on failure).

    Parameters
    ----------
    result
        From :func:`train_sensor_model`.
    folder
        The model folder to create.
    force
        Replace an existing folder (only once the new one is complete).
    onnx
        Also export ``model.onnx``.
    extra
        Recorded in the card (e.g. the command line).
    figures
        Draw the report figures (``timeseries.png``, ``scatter.png``, ``training.png``); without
        them the report holds ``metrics.json``, ``report.md`` and ``timings.json``.

    Returns
    -------
    pathlib.Path
    """
    card = result.card(extra)
    xs, _ = result.dataset.xy(result.split)
    parity_x = max(xs, key=len)[: max(512, result.estimator.window_ + 255)]
    with atomic_dir(folder, force=force) as tmp:
        card = write_model_files(result.estimator, tmp, card, onnx=onnx, parity_x=parity_x)
        _write_report(result, card, tmp / "report", figures=figures)
    return Path(folder)

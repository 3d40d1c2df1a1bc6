"""Model folders: TorchScript/ONNX parity with the eager model, the card, reload, and use."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.io.recording import Recording
from sensing.sensors.export import (
    ESTIMATE_CHANNEL,
    estimate_recording,
    export_parity,
    load_model,
    load_torchscript,
    onnx_session,
    save_model,
    save_trained,
    sliding_windows,
    train_sensor_model,
)
from sensing.sensors.sensorarm import simulate_sensor_arm
from sysid.errors import DataError, FileFormatError, OutputExistsError, ShapeError
from sysid.fileio import sha256_file

torch.set_num_threads(1)

SMALL = {"temporal": {"lags": 3, "stride": 7, "hidden": 8, "members": 2, "max_epochs": 3, "progress": False},
         "mlp": {"hidden_sizes": (8,), "max_epochs": 3, "progress": False},
         "ridge": {}}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two training sessions and a held-out one, written as MCAP by the project's writer."""
    d = tmp_path_factory.mktemp("rec")
    paths = []
    for i, seed in enumerate((1, 2, 3)):
        p = d / f"run{i}.mcap"
        write_mcap(simulate_sensor_arm(None, 20.0, seed=seed), p)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def trained(files, tmp_path_factory):
    recs = {p.name: read_recording(p) for p in files[:2]}
    held = {files[2].name: read_recording(files[2])}
    out = {}
    for kind, params in SMALL.items():
        res = train_sensor_model(recs, kind=kind, params=params, holdout=held, length_m=0.1, radius_m=0.01,
                                 block_s=5.0, fractions=(0.8, 0.2, 0.0))
        folder = tmp_path_factory.mktemp(kind) / "model"
        save_trained(res, folder)
        out[kind] = (res, folder)
    return out


@pytest.mark.parametrize("kind", ["temporal", "mlp", "ridge"])
def test_exports_match_the_eager_model(trained, kind):
    res, folder = trained[kind]
    x = res.dataset.blocks_of("test")[0].x[:400]
    par = export_parity(res.estimator, folder, x)
    # float32 graphs computing the same operations: differences at rounding level, far below the
    # 1e-5 (in units of each target's standard deviation) asked of an export
    assert par["torchscript_max_abs"] <= 1e-5
    assert par["onnx_max_abs"] <= 1e-5
    # and the exports agree with predict() on the same windows (eager float32 features of the
    # whole block versus windowed inference: same arithmetic, rounding-level differences)
    W = res.estimator.window_
    win = sliding_windows(x, W)
    onx = onnx_session(folder).run(None, {"sensors": win})[0]
    ref = res.estimator.predict(x)[W - 1:]
    assert np.max(np.abs(onx - ref) / res.estimator.y_scale_) <= 1e-5
    with torch.no_grad():
        ts = load_torchscript(folder)(torch.as_tensor(win[:1])).numpy()  # batch 1 works too
    np.testing.assert_allclose(ts[0], ref[0], atol=1e-5 * float(res.estimator.y_scale_.min()))


def test_card_records_what_a_user_needs(trained, files):
    res, folder = trained["temporal"]
    card = json.loads((folder / "card.json").read_text())
    inp, outp, norm = card["inputs"], card["outputs"], card["normalisation"]
    assert inp["channels"] == ["/sensors/raw"] and inp["n_columns"] == 12 and inp["unit"] == "V"
    assert inp["window_samples"] == res.estimator.window_ == 15 and inp["rate_hz"] == 200.0
    assert outp["names"][:3] == ["dx1", "dy1", "dL1"] and outp["units"] == ["m"] * 9
    np.testing.assert_allclose(norm["x_mean"], res.dataset.x_mean)
    assert card["model"]["params"]["groups"] == 3  # one sub-network per segment (auto)
    recs = card["training_data"]["recordings"]
    for p in files:  # checksums of the very files trained (and tested) on
        assert recs[p.name]["sha256"] == sha256_file(p)
    for name, digest in card["files"].items():
        assert sha256_file(folder / name) == digest
    assert set(card["files"]) == {"weights.npz", "model.pt", "model.onnx"}
    m = card["metrics"]
    assert m["split"] == "test" and set(m["model"]["rmse"]) == set(outp["names"])
    assert card["parity"]["onnx_max_abs"] <= 1e-5
    assert (folder / "report" / "report.md").read_text().startswith("# Sensor model report")
    for fig in ("timeseries.png", "scatter.png", "training.png"):
        assert (folder / "report" / fig).stat().st_size > 1000


def test_reloaded_model_predicts_identically(trained):
    for res, folder in trained.values():
        loaded = load_model(folder)
        x = res.dataset.blocks_of("test")[0].x
        np.testing.assert_array_equal(loaded.estimator.predict(x), res.estimator.predict(x))


def test_model_folders_are_not_clobbered_and_tampering_is_caught(trained, tmp_path):
    res, folder = trained["ridge"]
    with pytest.raises(OutputExistsError, match="--force"):
        save_trained(res, folder)
    copy = tmp_path / "m"
    save_model(res.estimator, copy, res.card(), onnx=False)
    assert not (copy / "model.onnx").exists()
    save_model(res.estimator, copy, res.card(), onnx=False, force=True)
    w = copy / "weights.npz"
    w.write_bytes(w.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(FileFormatError, match="checksum"):
        load_model(copy)
    with pytest.raises(FileFormatError, match="not a sensor model folder"):
        load_model(tmp_path)


def test_estimate_recording_on_the_sensor_clock(trained, files):
    res, folder = trained["temporal"]
    rec = read_recording(files[2])
    est = estimate_recording(folder, rec, name="run2")
    ch = est[ESTIMATE_CHANNEL]
    # the simulated sessions have clocks of their own: the card keeps no offset for a new session,
    # and with none declared the estimates stay on the sensor clock
    assert res.dataset.clock_offset_s is None and est.metadata["estimate"]["clock"] == "sensor"
    np.testing.assert_array_equal(ch.t_ns, rec["/sensors/raw"].t_ns)  # uniform 200 Hz stamps kept
    assert ch.fields[:3] == ("dx1", "dy1", "dL1") and ch.unit == "m"
    W = res.estimator.window_
    assert np.all(np.isnan(ch.values[: W - 1])) and np.all(np.isfinite(ch.values[W - 1:]))
    np.testing.assert_allclose(ch.values, res.estimator.predict(rec["/sensors/raw"].values), rtol=0, atol=0)


def test_estimate_rejects_bad_sensor_input(trained, files):
    _, folder = trained["temporal"]
    rec = read_recording(files[2])
    s = rec["/sensors/raw"]
    fewer = rec.with_channels({"/sensors/raw": replace(s, values=s.values[:, :8], fields=s.fields[:8])})
    with pytest.raises(ShapeError, match="8 columns but the model was trained on 12"):
        estimate_recording(folder, fewer)
    dead = s.values.copy()
    dead[:, 0] = 0.0
    with pytest.raises(DataError, match="constant"):
        estimate_recording(folder, rec.with_channels({"/sensors/raw": replace(s, values=dead)}))
    with pytest.raises(DataError, match="no sensor channel '/sensors/raw'"):
        estimate_recording(folder, Recording({"/tf/seg1": rec["/tf/seg1"]}))
    slow = replace(s, t_ns=s.t_ns[0] + (s.t_ns - s.t_ns[0]) * 2)
    with pytest.raises(DataError, match="trained at 200"):
        estimate_recording(folder, rec.with_channels({"/sensors/raw": slow}))

"""Training input statistics in the model card and the check of new sensor inputs against them."""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sensing.io import read_recording
from sensing.sensors.dataset import input_statistics
from sensing.sensors.export import (
    SPAN_FACTOR,
    SensorInputWarning,
    check_inputs,
    estimate_recording,
    load_model,
    save_trained,
    train_sensor_model,
)
from sensing.sensors.sensorarm import simulate_sensor_arm
from sysid.errors import DataError

torch.set_num_threads(1)

RATE = 100.0


def _session(seed: int, n: int = 20_000, sigma: float = 0.002) -> np.ndarray:
    """Three slow sensor signals (offsets 1.0, 1.5, 2.0 V) with white noise of std ``sigma`` [V]."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    slow = np.stack([np.sin(2 * np.pi * 0.05 * t + k) for k in range(3)], axis=1)
    return np.array([1.0, 1.5, 2.0]) + 0.5 * slow + sigma * rng.standard_normal((n, 3))


def _card(x: np.ndarray) -> dict:
    return {"training_data": {"input_statistics": input_statistics(x, ("a", "b", "c"))},
            "inputs": {"fields": ["a", "b", "c"], "unit": "V"}}


def test_input_statistics_match_closed_forms():
    n = 100_001
    ramp = np.linspace(0.0, 1.0, n)[:, None]  # uniform: percentile q is q / 100
    st = input_statistics(ramp, ("r",))
    assert st["fields"] == ["r"] and st["n_samples"] == [n]
    # linear interpolation between samples 1e-5 apart: exact up to rounding
    np.testing.assert_allclose([st[k][0] for k in ("min", "p01", "median", "p99", "max", "mean")],
                               [0.0, 0.01, 0.5, 0.99, 1.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(st["std"][0], 1 / np.sqrt(12), rtol=1e-4)  # uniform on [0, 1]
    sigma = 0.003
    noise = 1.2 + sigma * np.random.default_rng(0).standard_normal((40_000, 2))
    st = input_statistics([noise[:20_000], noise[20_000:]])  # pooled blocks, differences within each
    # the median-based estimate has a relative standard error of about 1.1 / sqrt(N) = 0.55 %: 4 %
    # is 7 of them
    np.testing.assert_allclose(st["noise_std"], sigma, rtol=0.04)
    gap = noise.copy()
    gap[100:200] = np.nan
    gap[:, 1] = np.nan  # a column without samples: NaN, and no numpy RuntimeWarning
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        st = input_statistics(gap)
    assert st["n_samples"] == [39_900, 0] and np.isnan(st["median"][1])
    np.testing.assert_allclose(st["noise_std"][0], sigma, rtol=0.04)


def test_sessions_like_the_training_pass_and_unit_slips_are_flagged():
    card = _card(_session(1))
    other = _session(2)
    assert check_inputs(card, other).ok  # another session of the same sensors
    still = np.array([1.3, 1.2, 2.4]) + 0.002 * np.random.default_rng(3).standard_normal((3000, 3))
    chk = check_inputs(card, still)  # the arm held still: spread ~1/100 of the training's, same noise
    assert chk.ok and np.all(chk.span_ratio < 0.05)
    np.testing.assert_allclose(chk.noise_ratio, 1.0, rtol=0.1)  # 3000 samples: 2 % standard error
    for factor in (1e3, 1e-3):  # V read as mV, mV read as V: spread, noise and level scale alike
        chk = check_inputs(card, other * factor)
        assert np.all(chk.flagged), factor
        np.testing.assert_allclose(chk.noise_ratio, factor, rtol=0.1)
    shifted = other.copy()
    shifted[:, 1] += 2 * SPAN_FACTOR * (card["training_data"]["input_statistics"]["p99"][1]
                                        - card["training_data"]["input_statistics"]["p01"][1])
    chk = check_inputs(card, shifted)  # one sensor recalibrated with a large offset
    assert chk.flagged.tolist() == [False, True, False]
    np.testing.assert_allclose(chk.shift[1], 2 * SPAN_FACTOR, atol=0.5)  # sessions' medians differ < 0.5 spread
    msg = chk.message("run")
    assert msg.startswith("run: sensor columns b (1 of 3)") and "unit (V or mV)" in msg and "\n" not in msg
    assert check_inputs({"training_data": {}}, other) is None  # an older card: nothing to compare with


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    recs = {f"s{seed}": simulate_sensor_arm(None, 20.0, seed=seed) for seed in (31, 32)}
    res = train_sensor_model(recs, kind="ridge", length_m=0.1, radius_m=0.01, block_s=5.0,
                             fractions=(0.8, 0.2, 0.0))
    folder = tmp_path_factory.mktemp("ridge") / "model"
    save_trained(res, folder, onnx=False)
    return folder


def test_the_card_records_the_training_inputs(model):
    card = json.loads((model / "card.json").read_text())
    st = card["training_data"]["input_statistics"]
    assert st["fields"] == card["inputs"]["fields"] and len(st["p99"]) == card["inputs"]["n_columns"] == 12
    # the normalisation of the model is the mean and std of the same training samples
    np.testing.assert_allclose(st["mean"], card["normalisation"]["x_mean"], rtol=1e-9)
    np.testing.assert_allclose(st["std"], card["normalisation"]["x_scale"], rtol=1e-9)
    assert all(lo < md < hi for lo, md, hi in zip(st["p01"], st["median"], st["p99"]))


def test_estimate_warns_or_refuses_on_sensors_in_another_unit(model, tmp_path):
    rec = simulate_sensor_arm(None, 10.0, seed=33)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SensorInputWarning)
        estimate_recording(model, rec)  # a new session of the same arm: no warning
    s = rec["/sensors/raw"]
    mv = rec.with_channels({"/sensors/raw": replace(s, values=s.values * 1000.0)})
    with pytest.warns(SensorInputWarning, match=r"\(12 of 12\) are far from the model's training inputs") as rec_w:
        estimate_recording(model, mv, name="mv")
    assert len(rec_w) == 1
    with pytest.raises(DataError, match=r"^mv: sensor columns .*unit \(V or mV\)"):
        estimate_recording(model, mv, name="mv", strict=True)
    old = tmp_path / "old"
    shutil.copytree(model, old)
    card = json.loads((old / "card.json").read_text())
    del card["training_data"]["input_statistics"]  # as written before the statistics were recorded
    (old / "card.json").write_text(json.dumps(card))
    with pytest.warns(SensorInputWarning, match="check of the sensor inputs against them was skipped"):
        est = estimate_recording(load_model(old), mv, strict=True)
    assert np.isfinite(next(iter(est.channels.values())).values).any()


def test_the_bundled_sessions_pass_the_check():
    """The bundled test session against statistics of the two training sessions (no model needed)."""
    from sensing.sensors.dataset import sensor_inputs

    def x_of(name):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec = read_recording(Path(__file__).resolve().parents[3] / "datasets" / "sensorarm" / f"{name}.mcap")
        return sensor_inputs(rec, "/sensors/raw")[1]

    card = {"training_data": {"input_statistics": input_statistics([x_of("train_a"), x_of("train_b")])}}
    test = x_of("test")
    assert check_inputs(card, test).ok
    for a in range(0, test.shape[0] - 150, 150):  # every 1.5 s piece, held still or moving
        assert check_inputs(card, test[a:a + 150]).ok, a

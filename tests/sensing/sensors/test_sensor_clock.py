"""Clock offsets of the sensor datasets: estimated on training blocks only, declared, or taken over by
held-out recordings from the training ones; the search range's limits."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from sensing.io.manifest import Manifest, apply_manifest
from sensing.io.recording import Channel, Recording
from sensing.sensors.clock import estimate_clock_offset
from sensing.sensors.dataset import build_dataset, output_fields
from sensing.sensors.sensorarm import SensorArmParams, simulate_sensor_arm
from sysid.errors import NotIdentifiableError, ParameterError

LINEAR = SensorArmParams(visco_fraction=(0.0, 0.0), play_strain=(0.0, 0.0), saturation_strain=(1e3, 1e3),
                         quadratic=(0.0, 0.0))
"""Instantaneous linear sensors: the estimated offset is the clock offset itself (no sensor delay in it)."""

OFFSET_S = 0.0831  # one clock relation for every session of a "logger": sensor stamp - mocap stamp [s]
STEP_NS = 5_000_000  # the simulated sensors' sample interval (200 Hz)


def on_one_clock(rec: Recording, offset_s: float) -> Recording:
    """``rec`` with its sensor stamps moved so that the sensor clock reads mocap time + ``offset_s``."""
    s = rec["/sensors/raw"]
    shift = int(round((offset_s - rec.metadata["truth"]["clock_offset_s"]) * 1e9))
    meta = {**rec.metadata, "truth": {**rec.metadata["truth"], "clock_offset_s": offset_s}}
    return Recording({**rec.channels, "/sensors/raw": replace(s, t_ns=s.t_ns + shift)}, rec.gaps, meta)


@pytest.fixture(scope="module")
def sessions() -> dict[str, Recording]:
    """Three 20-s sessions on one clock relation, and a fourth whose sensor clock is 60 ms off it."""
    out = {f"s{i}": on_one_clock(simulate_sensor_arm(LINEAR, 20.0, seed=40 + i), OFFSET_S) for i in range(3)}
    out["other"] = on_one_clock(simulate_sensor_arm(LINEAR, 20.0, seed=43), OFFSET_S - 0.060)
    return out


def build(recs, holdout=(), **kw):
    # a recorded target (no mocap -> q): the noiseless configuration, which linear sensors map linearly
    # (a tip position is no linear map of them, and biases any linear cross-correlation by milliseconds)
    kw = {"targets": ["/truth/q"], "window": 16, "block_s": 4.0, **kw}
    return build_dataset(recs, holdout=holdout, **kw)


def test_held_out_recordings_take_the_training_offset_never_their_own(sessions):
    train = {k: sessions[k] for k in ("s0", "s1")}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the training offsets agree: no warning
        ds = build(train, holdout={"s2": sessions["s2"], "other": sessions["other"]}, fractions=(0.8, 0.2, 0.0))
    offs = ds.clock_offsets
    assert {k: offs[k].source for k in offs} == {"s0": "estimated", "s1": "estimated", "s2": "training",
                                                 "other": "training"}
    # instantaneous sensors at 200 Hz: each training estimate within a tenth of a sample of the truth
    for k in ("s0", "s1"):
        assert offs[k].offset_s == pytest.approx(OFFSET_S, abs=0.1 * STEP_NS * 1e-9)
    median = float(np.median([offs["s0"].offset_s, offs["s1"].offset_s]))
    for k in ("s2", "other"):  # the training median, to rounding: nothing of their own data
        assert offs[k].offset_s == pytest.approx(median, abs=1e-12)
    assert ds.clock_offset_s == pytest.approx(median, abs=1e-12)  # what a model card keeps
    # "other" has a clock 60 ms off: aligned with the training offset its targets are 60 ms late,
    # which is what a model deployed on it would face (the held-out score shows it)
    blk = next(b for b in ds.blocks if b.recording == "other")
    true_q = sessions["other"]["/truth/q"].resample(blk.t_ns - round((OFFSET_S - 0.060) * 1e9))
    late_q = sessions["other"]["/truth/q"].resample(blk.t_ns - round(median * 1e9))
    np.testing.assert_allclose(blk.y, late_q, atol=1e-12)  # the same interpolation
    assert np.nanmax(np.abs(blk.y - true_q)) > 1e-4  # 60 ms of motion [m]: far more than interpolation error


def test_training_offsets_that_disagree_are_reported(sessions):
    train = {"s0": sessions["s0"], "other": sessions["other"]}
    with pytest.warns(UserWarning, match=r"s2: aligned with the training recordings' median clock offset .* differ "
                                         r"by (59|60|61) ms.*declare the offsets"):
        ds = build(train, holdout={"s2": sessions["s2"]}, fractions=(0.8, 0.2, 0.0))
    assert ds.clock_offset_s is None  # no offset holds for a new session: estimates stay on the sensor clock
    assert ds.training_clock_offset()[1] == pytest.approx(0.060, abs=0.2 * STEP_NS * 1e-9)


def test_the_offset_is_estimated_on_the_training_blocks_only(sessions):
    rec = sessions["s0"]
    ds = build({"s0": rec}, fractions=(0.5, 0.25, 0.25), seed=3)
    held = [b for b in ds.blocks if b.split != "train"]
    assert held and ds.clock_offsets["s0"].source == "estimated"
    # the targets of the validation and test blocks replaced by noise: the estimate does not move
    q = rec["/truth/q"]
    t_ref = q.t_ns + round(ds.clock_offsets["s0"].offset_s * 1e9)  # on the sensor clock
    inside = np.zeros(q.n_samples, dtype=bool)
    for b in ds.blocks_of("train"):
        inside |= (t_ref >= b.t_ns[0] - 10 * STEP_NS) & (t_ref <= b.t_ns[-1] + 10 * STEP_NS)
    noisy = q.values.copy()
    noisy[~inside] = np.random.default_rng(0).normal(0.0, 0.05, size=noisy[~inside].shape)
    spoilt = Recording({**rec.channels, "/truth/q": replace(q, values=noisy)}, rec.gaps, rec.metadata)
    ds2 = build({"s0": spoilt}, fractions=(0.5, 0.25, 0.25), seed=3)
    assert [b.split for b in ds2.blocks] == [b.split for b in ds.blocks]
    # the same arithmetic on the same training-block samples: equal to rounding
    assert ds2.clock_offsets["s0"].offset_s == pytest.approx(ds.clock_offsets["s0"].offset_s, abs=1e-12)
    # while the whole-recording estimate, which sees those targets, is thrown off or fails
    s = spoilt["/sensors/raw"]
    try:
        whole = estimate_clock_offset(s.t_ns, s.values, q.t_ns, noisy, rate_hz=200.0).offset_s
    except NotIdentifiableError:
        whole = np.nan
    assert not whole == pytest.approx(ds.clock_offsets["s0"].offset_s, abs=1e-6)


def test_declared_offsets_are_used_as_given(sessions):
    rec = sessions["s0"]
    ds = build({"s0": rec, "s1": sessions["s1"]}, clock_offset_s=0.05)
    assert {(o.offset_s, o.source) for o in ds.clock_offsets.values()} == {(0.05, "declared")}
    blk = ds.blocks_of("train")[0]
    np.testing.assert_allclose(blk.y, sessions[blk.recording]["/truth/q"].resample(blk.t_ns - 50_000_000),
                               atol=1e-12)  # the targets at the sensor stamps minus the declared offset
    one = build({"s0": rec, "s1": sessions["s1"]}, clock_offset_s={"s1": -0.02})
    assert (one.clock_offsets["s0"].source, one.clock_offsets["s1"].offset_s) == ("estimated", -0.02)
    same = build({"s0": rec}, max_offset_s=0.0)  # 0: the clocks are the same, nothing searched
    assert (same.clock_offsets["s0"].offset_s, same.clock_offsets["s0"].source) == (0.0, "declared")
    assert same.clock_offsets["s0"].to_dict()["score"] is None  # JSON-ready: no NaN
    man = Manifest.from_toml('version = 1\nsensors = ["/sensors/raw"]\nsensor_clock_offset_s = 0.0831\n')
    canon = apply_manifest(rec, man, keep_unassigned=True)  # /truth/q has no role: kept as recorded
    ds_m = build({"s0": canon})
    assert (ds_m.clock_offsets["s0"].offset_s, ds_m.clock_offsets["s0"].source) == (0.0831, "declared")
    with pytest.raises(ParameterError, match="no recording named s9"):
        build({"s0": rec}, clock_offset_s={"s9": 0.0})
    with pytest.raises(ParameterError, match="max_offset_s: expected >= 0 s"):
        build({"s0": rec}, max_offset_s=-0.1)
    with pytest.raises(ParameterError, match="expected a finite number of seconds"):
        build({"s0": rec}, clock_offset_s=float("nan"))


def _one_clock_stream(rate_hz: float, seconds: float = 60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps [ns], a smooth random target ``(N, 2)`` and 4 noisy linear sensors of it, on one clock."""
    rng = np.random.default_rng(7)
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    k = np.ones(int(rate_hz)) / int(rate_hz)  # 1-s moving average: motion slower than the sample rate
    y = np.column_stack([np.convolve(rng.normal(size=t.size), k, mode="same") for _ in range(2)])
    x = y @ rng.normal(size=(2, 4)) + 1e-3 * rng.normal(size=(t.size, 4))
    return np.round(t * 1e9).astype(np.int64), x, y


def test_the_search_range_is_checked_against_the_sample_interval():
    t, x, y = _one_clock_stream(30.0)
    # 0.05 s at 30 Hz covers 3 sample intervals: enough, and the offset of one clock is found as 0
    off = estimate_clock_offset(t, x, t, y, rate_hz=30.0, max_offset_s=0.05)
    assert off.offset_s == pytest.approx(0.0, abs=0.25 / 30.0)  # within a quarter sample
    with pytest.raises(NotIdentifiableError, match=r"spans fewer than 3 sensor sample intervals of 33.3 ms.*widen it "
                                                   r"to 0.05 s or more, or declare the offset"):
        estimate_clock_offset(t, x, t, y, rate_hz=30.0, max_offset_s=0.02)
    with pytest.raises(ParameterError, match=r"declare the offset instead \(clock_offset_s=0"):
        estimate_clock_offset(t, x, t, y, rate_hz=30.0, max_offset_s=0.0)


def test_output_field_names_suit_every_writer(tmp_path):
    from sensing.io import read_recording
    from sensing.io.mcap_io import write_mcap
    from sensing.io.tables import write_csv, write_parquet

    names = ("/truth/tip:x", "load/tip:fx", "dx1", "a.b,c", "a_b_c", "///")
    fields = output_fields(names)
    assert fields == ("truth_tip_x", "load_tip_fx", "dx1", "a_b_c", "a_b_c_2", "target")
    t = np.arange(5, dtype=np.int64) * 10_000_000
    rec = Recording({"/estimate/targets": Channel(t, np.arange(30.0).reshape(5, 6), unit="m",
                                                  source="/estimate/targets", fields=fields)}, (), {})
    for write, suffix in ((write_mcap, ".mcap"), (write_csv, ".csv"), (write_parquet, ".parquet")):
        p = write(rec, tmp_path / f"e{suffix}")
        back = read_recording(p)["/estimate/targets"]
        assert back.fields == fields
        np.testing.assert_array_equal(back.values, rec["/estimate/targets"].values)  # small integers: exact

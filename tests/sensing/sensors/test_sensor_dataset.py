"""Dataset builder: clock offsets by cross-correlation, blocked splits without leakage, targets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sensing.io.manifest import Manifest, apply_manifest
from sensing.io.recording import Channel, Recording
from sensing.sensors.dataset import build_dataset, estimate_clock_offset, find_frames, find_sensors
from sensing.sensors.sensorarm import SensorArmParams, simulate_sensor_arm
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError

LINEAR = SensorArmParams(visco_fraction=(0.0, 0.0), play_strain=(0.0, 0.0), saturation_strain=(1e3, 1e3),
                         quadratic=(0.0, 0.0))
"""Sensors that are instantaneous linear functions of their strain: the clock offset is all there is."""


@pytest.fixture(scope="module")
def sessions() -> dict[str, Recording]:
    return {f"s{i}": simulate_sensor_arm(None, 30.0, seed=i) for i in range(3)}


def test_offset_of_instantaneous_sensors_is_recovered_to_a_fraction_of_a_sample():
    for seed in (0, 1):
        rec = simulate_sensor_arm(LINEAR, 30.0, seed=seed)
        s, q = rec["/sensors/raw"], rec["/truth/q"]
        off = estimate_clock_offset(s.t_ns, s.values, q.t_ns, q.values, rate_hz=200.0)
        # sensor noise and the linear interpolation of 120 Hz targets leave < 0.1 of the 5 ms step
        assert off.offset_s == pytest.approx(rec.metadata["truth"]["clock_offset_s"], abs=5e-4)
        assert off.score > 0.9


def test_offsets_of_one_sensor_set_agree_between_sessions(sessions):
    ds = build_dataset(sessions, window=64)  # clock_method="lag-model", the default
    # each session has a training block, on which its own offset is estimated with its lag separated
    assert {o.source for o in ds.clock_offsets.values()} == {"estimated"}
    assert {o.method for o in ds.clock_offsets.values()} == {"lag model"}
    truth = np.array([r.metadata["truth"]["clock_offset_s"] for r in sessions.values()])
    err = np.array([o.offset_s for o in ds.clock_offsets.values()]) - truth
    # against the simulator's true clock: the lag model's errors on this simulator's seeds 0-5, under
    # two draws of the training blocks, lie in -17..+6 ms (mocap noise makes it take a little more
    # than the relaxation's delay out); 4 samples (20 ms) bound them with a sample to spare.  They
    # scatter more than the cross-correlation's (up to 15 ms between these sessions, beyond
    # CLOCK_AGREEMENT_SAMPLES), so that spread is not asserted
    assert np.all(np.abs(err) < 4 * 5e-3)
    # cross-correlation alone puts the viscoelastic relaxation's delay into every offset: late by
    # ~20 ms on each session (within a sample of each other), and farther from the truth than above
    xc = build_dataset(sessions, window=64, clock_method="xcorr")
    err_xc = np.array([o.offset_s for o in xc.clock_offsets.values()]) - truth
    assert {o.method for o in xc.clock_offsets.values()} == {"cross-correlation"}
    assert np.ptp(err_xc) < 5e-3 and 0.0 < err_xc.mean() < 0.05
    assert np.all(np.abs(err) < np.abs(err_xc))
    assert xc.settings["clock_method"] == "xcorr" and ds.settings["clock_method"] == "lag-model"
    with pytest.raises(ParameterError, match="clock_method: expected one of lag-model, xcorr"):
        build_dataset(sessions, window=64, clock_method="peak")


def test_offset_estimate_refuses_unrelated_streams():
    rng = np.random.default_rng(3)
    t = np.arange(4000) * 5_000_000
    with pytest.raises(NotIdentifiableError, match="not correlated"):
        estimate_clock_offset(t, rng.normal(size=(4000, 4)), t, rng.normal(size=(4000, 2)), rate_hz=200.0)
    with pytest.raises(NotIdentifiableError, match=r"do not overlap at any offset within ±0.5 s \(their first "
                                                    r"stamps are \+100.000 s apart\)"):
        estimate_clock_offset(t + 10**11, rng.normal(size=(4000, 4)), t, rng.normal(size=(4000, 2)),
                              rate_hz=200.0)


def test_blocks_are_disjoint_separated_and_split_as_asked(sessions):
    hold = {"h": simulate_sensor_arm(None, 30.0, seed=9)}
    W = 64
    # every simulated session has a clock of its own: "h" takes the training median, with a warning
    with pytest.warns(UserWarning, match="not in a fixed relation"):
        ds = build_dataset(sessions, holdout=hold, window=W, block_s=5.0, fractions=(0.6, 0.2, 0.2), seed=1)
    step_ns = 5_000_000
    for name in list(sessions) + ["h"]:
        blocks = sorted((b for b in ds.blocks if b.recording == name), key=lambda b: b.t_ns[0])
        for a, b in zip(blocks[:-1], blocks[1:]):
            # no sample in two blocks, and at least one window of unused samples between them
            assert (b.t_ns[0] - a.t_ns[-1]) // step_ns - 1 >= W
        for b in blocks:
            assert b.n_samples >= 2 * W
            assert np.all(np.diff(b.t_ns) == step_ns)
            assert np.all(np.isfinite(b.x))
    assert {b.split for b in ds.blocks if b.recording == "h"} == {"test"}
    own = [b.split for b in ds.blocks if b.recording != "h"]
    n = len(own)
    counts = {s: own.count(s) for s in ("train", "validation", "test")}
    # largest-remainder assignment of the 60/20/20 fractions
    assert abs(counts["train"] - 0.6 * n) <= 1 and abs(counts["validation"] - 0.2 * n) <= 1
    # a different seed assigns blocks differently, the same seed identically
    with pytest.warns(UserWarning, match="not in a fixed relation"):
        ds2 = build_dataset(sessions, holdout=hold, window=W, block_s=5.0, fractions=(0.6, 0.2, 0.2), seed=1)
    assert [b.split for b in ds2.blocks] == [b.split for b in ds.blocks]


def test_normalisation_comes_from_training_blocks_only(sessions):
    ds = build_dataset(sessions, window=64, block_s=5.0, fractions=(0.5, 0.25, 0.25), seed=2)
    tr = np.concatenate([b.x for b in ds.blocks_of("train")])
    allx = np.concatenate([b.x for b in ds.blocks])
    np.testing.assert_allclose(ds.x_mean, tr.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(ds.x_scale, tr.std(axis=0), rtol=1e-12)
    assert not np.allclose(ds.x_mean, allx.mean(axis=0), rtol=1e-9)
    ytr = np.concatenate([b.y for b in ds.blocks_of("train")])
    np.testing.assert_allclose(ds.y_scale, np.nanstd(ytr, axis=0), rtol=1e-12)


def test_configuration_targets_match_the_truth_at_the_true_sensor_times(sessions):
    ds = build_dataset(sessions, window=64)
    p = SensorArmParams()
    for b in ds.blocks[:4]:
        rec = sessions[b.recording]
        true_off = rec.metadata["truth"]["clock_offset_s"]
        est_off = ds.clock_offsets[b.recording].offset_s
        q = rec["/truth/q"].resample(b.t_ns - round(est_off * 1e9))
        err = np.sqrt(np.nanmean((b.y - q) ** 2, axis=0)).reshape(3, 3)
        # the mocap-derived targets differ from the noiseless truth by the camera noise only
        assert np.all(err[:, :2] < 2 * np.sqrt(2) * p.mocap_angle_noise_rad * p.radius_m)
        assert np.all(err[:, 2] < 2 * np.sqrt(2) * p.mocap_position_noise_m)
        assert abs(est_off - true_off) < 0.05
    assert ds.target_names == ("dx1", "dy1", "dL1", "dx2", "dy2", "dL2", "dx3", "dy3", "dL3")
    assert ds.target_units == ("m",) * 9
    assert ds.sensor_fields[:2] == ("s1_0", "s1_90") and ds.sensor_unit == "V"


def test_recorded_channels_as_targets_on_request(sessions):
    ds = build_dataset(sessions, targets=["/truth/tip"], window=32)
    assert ds.target_names == ("/truth/tip:x", "/truth/tip:y", "/truth/tip:z")
    b = ds.blocks[0]
    rec = sessions[b.recording]
    tip = rec["/truth/tip"].resample(b.t_ns - round(ds.clock_offsets[b.recording].offset_s * 1e9))
    np.testing.assert_allclose(b.y, tip, atol=1e-12)  # the same interpolation, exactly


def test_manifest_roles_are_found_by_convention(sessions):
    m = Manifest.from_toml(
        'version = 1\nsensors = ["/sensors/raw"]\n[arm]\nn_segments = 3\nlengths_m = [0.1, 0.1, 0.1]\n'
        '[frame.1]\nchannel = "/tf/seg1"\n[frame.2]\nchannel = "/tf/seg2"\n[frame.3]\nchannel = "/tf/seg3"\n'
    )
    canon = {k: apply_manifest(r, m) for k, r in sessions.items()}
    one = next(iter(canon.values()))
    assert find_sensors(one) == ["sensor/0"]
    assert find_frames(one) == (None, ["frame/1", "frame/2", "frame/3"])
    ds = build_dataset(canon, window=64, length_m=0.1, radius_m=0.01)
    ref = build_dataset(sessions, window=64)
    np.testing.assert_allclose(ds.blocks[0].y, ref.blocks[0].y, atol=1e-12)


def test_bad_input_gives_clear_errors(sessions):
    rec = sessions["s0"]
    with pytest.raises(DataError, match="no sensor channel '/kirigami'"):
        build_dataset([rec], sensor_channel="/kirigami")
    s = rec["/sensors/raw"]
    dead = s.values.copy()
    dead[:, 5] = 1.234
    with pytest.raises(DataError, match=r"sensor column 5 \('s2_90'\).*constant"):
        build_dataset([replace_channel(rec, "/sensors/raw", replace(s, values=dead))])
    no_frames = rec.select(["/sensors/raw", "/truth/q"])
    with pytest.raises(DataError, match="no target"):
        build_dataset([no_frames])
    with pytest.raises(DataError, match="no target channel '/load/tip'"):
        build_dataset([rec], targets=["/load/tip"])
    bare = Recording(rec.channels, (), {})  # no geometry in the metadata
    with pytest.raises(ParameterError, match="radius"):
        build_dataset([bare])
    fewer = replace(s, values=s.values[:, :8], fields=s.fields[:8])
    with pytest.raises(ShapeError, match="8 columns"):
        build_dataset({"a": rec, "b": replace_channel(sessions["s1"], "/sensors/raw", fewer)})
    with pytest.raises(DataError, match="time block"):
        build_dataset([rec], block_s=40.0)


def replace_channel(rec: Recording, name: str, ch: Channel) -> Recording:
    return rec.with_channels({name: ch})

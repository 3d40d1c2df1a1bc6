"""Recording and Channel: resampling rules, gap bookkeeping, alignment, Experiment conversion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from sensing.io.recording import Channel, Gap, Recording, slerp_quaternions
from sysid.errors import DataError, ShapeError


def test_linear_resample_matches_numpy_interp():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(5_000_000, 15_000_000, size=50)).astype(np.int64)
    v = rng.normal(size=(50, 3))
    ch = Channel(t, v, unit="rad")
    tq = np.linspace(t[0], t[-1], 333).astype(np.int64)
    got = ch.resample(tq)
    for k in range(3):
        # same arithmetic in float64 on ns stamps: agreement to rounding (1e-12)
        np.testing.assert_allclose(got[:, k], np.interp(tq, t, v[:, k]), rtol=0, atol=1e-12)


def test_outside_span_is_nan_not_extrapolated():
    ch = Channel(np.array([10, 20], dtype=np.int64), np.array([1.0, 2.0]))
    out = ch.resample(np.array([0, 10, 15, 20, 30], dtype=np.int64))[:, 0]
    assert np.isnan(out[0]) and np.isnan(out[4])
    np.testing.assert_array_equal(out[1:4], [1.0, 1.5, 2.0])


def test_command_channels_hold_the_last_value():
    ch = Channel(np.array([0, 100, 200], dtype=np.int64), np.array([0.0, 300.0, 600.0]), kind="command")
    out = ch.resample(np.array([-1, 0, 50, 99, 100, 150, 250], dtype=np.int64))[:, 0]
    assert np.isnan(out[0])  # before the first command nothing is known
    np.testing.assert_array_equal(out[1:], [0, 0, 0, 300, 300, 600])


def test_missing_samples_stay_missing():
    v = np.array([0.0, 1.0, np.nan, 3.0, 4.0])
    ch = Channel(np.arange(5, dtype=np.int64) * 10, v)
    out = ch.resample(np.array([0, 10, 15, 20, 25, 30], dtype=np.int64))[:, 0]
    # any interpolation touching the NaN sample is NaN: never silently filled
    assert out[0] == 0 and out[1] == 1 and np.isnan(out[2]) and np.isnan(out[3]) and np.isnan(out[4])
    assert out[5] == 3


def test_max_gap_keeps_exact_samples_and_blanks_long_holes():
    ch = Channel(np.array([0, 10, 30, 40], dtype=np.int64), np.array([0.0, 1.0, 3.0, 4.0]))
    out = ch.resample(np.array([0, 10, 20, 30, 40], dtype=np.int64), max_gap_ns=15)[:, 0]
    np.testing.assert_array_equal(np.isnan(out), [False, False, True, False, False])
    np.testing.assert_array_equal(out[[0, 1, 3, 4]], [0, 1, 3, 4])


def test_slerp_matches_scipy():
    rng = np.random.default_rng(1)
    r = Rotation.random(2, random_state=rng)
    qa, qb = r.as_quat()  # scipy order is [x, y, z, w], ours too
    w = np.linspace(0, 1, 11)
    got = slerp_quaternions(np.tile(qa, (11, 1)), np.tile(qb, (11, 1)), w)
    want = Slerp([0, 1], r)(w).as_quat()
    # compare rotations, not signs: angle between them below 1e-9 rad (float rounding)
    ang = (Rotation.from_quat(got).inv() * Rotation.from_quat(want)).magnitude()
    assert np.max(ang) < 1e-9


def test_pose_channel_interpolates_position_and_orientation():
    q0 = Rotation.from_euler("z", 0.0).as_quat()
    q1 = Rotation.from_euler("z", 1.0).as_quat()
    vals = np.array([[0, 0, 0, *q0], [2, 4, 0, *q1]])
    ch = Channel(np.array([0, 100], dtype=np.int64), vals, kind="pose",
                 fields=("x", "y", "z", "qx", "qy", "qz", "qw"))
    mid = ch.resample(np.array([50], dtype=np.int64))[0]
    np.testing.assert_allclose(mid[:3], [1, 2, 0], atol=1e-12)
    assert Rotation.from_quat(mid[3:]).as_euler("xyz")[2] == pytest.approx(0.5, abs=1e-12)


def test_unsorted_stamps_are_sorted_and_duplicates_keep_the_last():
    ch = Channel(np.array([20, 0, 10, 10], dtype=np.int64), np.array([2.0, 0.0, 1.0, 1.5]))
    assert list(ch.t_ns) == [0, 10, 10, 20]
    out = ch.resample(np.array([10], dtype=np.int64))[0, 0]
    assert out == 1.5


def test_channel_validation_messages():
    with pytest.raises(DataError, match="integer nanoseconds"):
        Channel(np.array([0.0, 1.0]), np.zeros(2))
    with pytest.raises(ShapeError, match="values must be"):
        Channel(np.array([0, 1]), np.zeros(3))
    with pytest.raises(ShapeError, match="field names"):
        Channel(np.array([0, 1]), np.zeros((2, 2)), fields=("a",))


def _rec():
    t_q = np.arange(0, 1_000_000_000, 10_000_000, dtype=np.int64)  # 100 Hz, 1 s
    q = np.stack([np.sin(t_q * 1e-9), np.cos(t_q * 1e-9)], axis=1)
    t_u = np.arange(0, 1_000_000_000, 15_000_000, dtype=np.int64)  # 66.7 Hz
    u = np.where(t_u >= 300_000_000, 600.0, 0.0)[:, None] * np.ones(2)
    return Recording(
        {"q": Channel(t_q, q, unit="rad"), "cmd": Channel(t_u, u, unit="tick", kind="command")},
        gaps=(Gap("q", 0, 0, 0, "none"),),
        metadata={"path": "x.mcap"},
    )


def test_align_on_reference_and_rate():
    rec = _rec()
    t, vals = rec.align(["q", "cmd"], reference="q")
    np.testing.assert_array_equal(t, rec["q"].t_ns)
    # commands held: every value at or after 0.3 s is 600 (first command sample at 0.3 s exactly)
    assert np.all(vals["cmd"][t >= 300_000_000] == 600)
    assert np.all(vals["cmd"][t < 300_000_000] == 0)
    t2, _ = rec.align(["q", "cmd"], rate_hz=50)
    assert np.all(np.diff(t2) == 20_000_000)
    with pytest.raises(DataError, match="exactly one"):
        rec.align(["q"], rate_hz=50, reference="q")


def test_missing_channel_error_lists_available():
    with pytest.raises(DataError, match="available: cmd, q"):
        _rec()["frames"]


def test_to_experiment_carries_units_and_times():
    exp = _rec().to_experiment(["cmd"], "q", name="s")
    assert exp.command_unit == "tick"
    assert exp.t[0] == 0.0 and exp.n_segments == 2 and exp.n_actuators == 2
    np.testing.assert_allclose(exp.q[:, 0], np.sin(exp.t), atol=1e-12)


def test_to_experiment_refuses_inner_gaps():
    rec = _rec()
    q = rec["q"].values.copy()
    q[40:45] = np.nan
    rec = rec.with_channels({"q": Channel(rec["q"].t_ns, q, unit="rad")})
    with pytest.raises(DataError, match="missing inside the run"):
        rec.to_experiment(["cmd"], "q")


def test_slicing():
    rec = _rec().slice_s(0.2, 0.5)
    assert rec["q"].t_ns[0] == 200_000_000 and rec["q"].t_ns[-1] == 490_000_000

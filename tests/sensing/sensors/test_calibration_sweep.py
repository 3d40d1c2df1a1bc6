"""The fixture's calibration sweep: stratified set points at a session's start, nothing else changed."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.sensors.sensorarm import EPOCH_NS, CalibrationSweep, SensorArmParams, simulate_sensor_arm
from sensing.sensors.synthetic_sessions import SessionParams, session_set
from sysid.errors import ParameterError

TWO_SEGMENTS = SensorArmParams(n_segments=2)
SWEEP = CalibrationSweep(duration_s=7.0, hold_s=0.7)


def _seconds(t_ns: np.ndarray) -> np.ndarray:
    return (np.asarray(t_ns) - EPOCH_NS) * 1e-9


def test_the_sweep_replaces_only_its_own_set_points_and_keeps_sensors_noise_and_the_rest():
    plain = simulate_sensor_arm(TWO_SEGMENTS, 16.0, seed=3)
    swept = simulate_sensor_arm(TWO_SEGMENTS, 16.0, seed=3, sweep=SWEEP)
    assert swept.metadata["truth"] == plain.metadata["truth"]  # same sensors, same clock offset
    assert swept.metadata["calibration_sweep"]["span_s"] == [3.0, 10.0]
    rp, rs = plain["/command/q_ref"], swept["/command/q_ref"]
    # the schedule: the still hold, ten 0.7-s sweep holds, then the arm's own holds resume at 10 s
    # (the one of 9-12 s cut short); stamps are whole nanoseconds, so 1 ns is the rounding
    expected = np.r_[0.0, 3.0 + 0.7 * np.arange(10), 10.0, 12.0, 15.0]
    np.testing.assert_allclose(_seconds(rs.t_ns), expected, atol=1e-9)
    np.testing.assert_array_equal(rs.values[0], rp.values[0])  # straight
    np.testing.assert_array_equal(rs.values[-3:], rp.values[-3:])  # the same draws after the sweep
    # before the sweep the recordings are the same samples (same draws, same state)
    q_p, q_s = plain["/truth/q"], swept["/truth/q"]
    before = _seconds(q_p.t_ns) < 3.0
    np.testing.assert_array_equal(q_s.values[before], q_p.values[before])
    sen_p, sen_s = plain["/sensors/raw"], swept["/sensors/raw"]
    t_sen = _seconds(sen_p.t_ns) - plain.metadata["truth"]["clock_offset_s"]
    np.testing.assert_array_equal(sen_s.t_ns, sen_p.t_ns)
    np.testing.assert_array_equal(sen_s.values[t_sen < 3.0 - 1e-9], sen_p.values[t_sen < 3.0 - 1e-9])
    # after it, with the same set points, the difference is the free response of the damped
    # dynamics (ζ ω_n >= 0.2 · 2π · 1.2 = 1.5 /s): 6 s after the sweep it has decayed by e^-9
    t_q = _seconds(q_p.t_ns)
    early = np.abs(q_s.values - q_p.values)[(t_q >= 10.0) & (t_q < 11.0)].max()
    late = np.abs(q_s.values - q_p.values)[t_q >= 15.0].max()
    assert early > 1e-4 and late < 1e-3 * early


def test_the_sweep_set_points_are_stratified_over_every_segments_range():
    rec = simulate_sensor_arm(TWO_SEGMENTS, 12.0, seed=8, sweep=SWEEP)
    ref = rec["/command/q_ref"]
    t = _seconds(ref.t_ns)
    pts = ref.values[(t >= 3.0 - 1e-9) & (t < 10.0 - 1e-9)].reshape(-1, 2, 3)  # (K, segment, dx dy dL)
    k = pts.shape[0]
    assert k == 10
    p = TWO_SEGMENTS
    theta = np.hypot(pts[..., 0], pts[..., 1]) / p.radius_m
    phi = np.arctan2(pts[..., 1], pts[..., 0])
    lo, hi = p.elongation_range_m
    for s in range(2):
        # one set point in each of the K equal strata of θ²/θ_max² and of the elongation range
        np.testing.assert_array_equal(np.sort(np.floor(k * (theta[:, s] / p.bend_max_rad) ** 2)), np.arange(k))
        np.testing.assert_array_equal(np.sort(np.floor(k * (pts[:, s, 2] - lo) / (hi - lo))), np.arange(k))
        # directions 2π/K apart (angles exact to float64 rounding of cos/sin and arctan2)
        gaps = np.diff(np.sort(np.mod(phi[:, s] - phi[0, s], 2 * np.pi)))
        np.testing.assert_allclose(gaps, 2 * np.pi / k, atol=1e-9)


def test_a_test_sweep_leaves_the_training_sessions_alone():
    p = SessionParams(arm=SensorArmParams(n_segments=1))
    plain = session_set(p, n_train=1, n_test=1, duration_s=12.0, seed=5)
    swept = session_set(p, n_train=1, n_test=1, duration_s=12.0, seed=5, test_sweep=SWEEP)
    np.testing.assert_array_equal(swept.train["train00"]["/sensors/raw"].values,
                                  plain.train["train00"]["/sensors/raw"].values)
    assert "calibration_sweep" in swept.test["test00"].metadata
    assert "calibration_sweep" not in plain.test["test00"].metadata
    assert swept.test["test00"].metadata["truth"] == plain.test["test00"].metadata["truth"]


@pytest.mark.parametrize("make, match", [
    (lambda: CalibrationSweep(hold_s=0.0), "hold_s"),
    (lambda: CalibrationSweep(duration_s=-1.0), "duration_s"),
    (lambda: simulate_sensor_arm(TWO_SEGMENTS, 8.0, seed=0, sweep=SWEEP), "after the recording"),
])
def test_bad_sweeps_are_refused_with_the_problem_named(make, match):
    with pytest.raises(ParameterError, match=match):
        make()

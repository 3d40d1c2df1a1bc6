"""The clock offset told apart from the sensors' own lag, against the simulator's known truth."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from sensing.io.recording import Recording
from sensing.sensors.clock import (
    ClockLagWarning,
    ClockOffset,
    delayed_rows,
    estimate_clock_offset,
    fit_lag_and_offset,
    map_delays,
)
from sensing.sensors.sensorarm import SensorArmParams, simulate_sensor_arm
from sensing.sensors.session_maps import stretch_clock_offset
from sysid.errors import ParameterError

RELAXING = SensorArmParams(n_segments=1, play_strain=(0.0, 0.0), saturation_strain=(1e3, 1e3), quadratic=(0.0, 0.0),
                           visco_fraction=(0.35, 0.45), visco_tau_s=(0.15, 0.3))
"""Linear sensors whose response relaxes (35-45 % of it with 0.15-0.3 s): late as a whole, never early."""


def _streams(rec: Recording, seconds: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The first ``seconds`` of the sensors and of the noiseless configuration (its own clock)."""
    s, q = rec["/sensors/raw"], rec["/truth/q"]
    start = rec.span_ns[0]
    ks, kq = s.t_ns < start + int(seconds * 1e9), q.t_ns < start + int(seconds * 1e9)
    return s.t_ns[ks], s.values[ks], q.t_ns[kq], q.values[kq]


@pytest.fixture(scope="module")
def relaxing() -> list[Recording]:
    return [simulate_sensor_arm(RELAXING, 12.0, seed=60 + i) for i in range(2)]


def test_the_lag_model_takes_the_relaxation_out_of_the_offset(relaxing):
    for rec in relaxing:
        truth = rec.metadata["truth"]["clock_offset_s"]
        args = _streams(rec)
        xcorr = estimate_clock_offset(*args, rate_hz=200.0, separate_lag=False)
        with warnings.catch_warnings():
            warnings.simplefilter("error", ClockLagWarning)  # separable here: no warning
            off = estimate_clock_offset(*args, rate_hz=200.0, separate_lag=True)
        # the relaxation makes the cross-correlation late by several ms (a 0.35-0.45 share relaxing
        # over 0.15-0.3 s gives 5-15 ms on this motion), never early
        assert xcorr.offset_s - truth > 4e-3
        # the lag model: within 1.5 ms of the truth (a third of a 5-ms sample; what is left is the
        # cubic interpolation of the 120-Hz targets and the sensor noise)
        assert off.offset_s == pytest.approx(truth, abs=1.5e-3)
        assert off.method == "lag model"
        assert off.sensor_lag_s == pytest.approx(xcorr.offset_s - off.offset_s, abs=1e-12)
        d = off.to_dict()
        assert d["method"] == "lag model" and d["sensor_lag_s"] > 0


def test_the_fitted_lag_is_the_sensors_relaxation(relaxing):
    rec = relaxing[0]
    truth = rec.metadata["truth"]
    t_s, x, t_q, q = _streams(rec)
    fit = fit_lag_and_offset(t_s, x, t_q, q, rate_hz=200.0, center_s=truth["clock_offset_s"] + 0.01)
    assert fit.separated() == (True, "")
    # instantaneous share: the sensors' 1 - a (0.55-0.65) to 0.1: the relaxations of 0.1-0.4 s stand
    # in for each sensor's single one of 0.15-0.3 s
    np.testing.assert_allclose(fit.instantaneous, 1.0 - np.asarray(truth["sensors"]["visco_fraction"]), atol=0.1)
    assert np.all(fit.weights >= 0) and np.allclose(fit.weights.sum(axis=1), 1.0)


def test_noisy_targets_do_not_make_the_offset_early():
    """Camera noise on the targets: least squares prefers the smoother relaxations, the split frames do not."""
    for seed in (61, 62):
        rec = simulate_sensor_arm(RELAXING, 16.0, seed=seed)
        truth = rec.metadata["truth"]["clock_offset_s"]
        t_s, x, t_q, q = _streams(rec, 15.0)
        # white noise on every frame, 5 % of each coordinate's spread (the benchmark's mocap gives its
        # elongations 3-10 %), the same draw for both fits
        noisy = q + np.random.default_rng(seed).normal(size=q.shape) * 0.05 * q.std(axis=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", ClockLagWarning)  # separable here: no warning
            off = estimate_clock_offset(t_s, x, t_q, noisy, rate_hz=200.0, separate_lag=True)
        plain = fit_lag_and_offset(t_s, x, t_q, noisy, rate_hz=200.0, center_s=off.offset_s + off.sensor_lag_s,
                                   smooth_hz=10.0, target_noise="none")
        # least squares on the noisy frames, smoothed as the default's: over 3 ms early (3.9 to 13 ms
        # on seeds 60-63), the bias the split removes
        assert plain.offset_s - truth < -3e-3
        # even and odd frames as each other's instruments: within 2 ms (issue 14's goal): 1.5 ms as
        # without noise (first test) plus the instruments' own scatter on this noise, about 1 ms
        # (-1.7..+0.7 ms on seeds 60-63)
        assert off.method == "lag model"
        assert off.offset_s == pytest.approx(truth, abs=2e-3)
    with pytest.raises(ParameterError, match="target_noise"):
        fit_lag_and_offset(t_s, x, t_q, q, rate_hz=200.0, center_s=truth, target_noise="tls")


def test_a_pure_delay_stays_in_the_offset():
    """A transport delay of the sensor and a clock offset change the data alike: both methods keep it."""
    instant = replace(RELAXING, visco_fraction=(0.0, 0.0))
    rec = simulate_sensor_arm(instant, 12.0, seed=63)
    t_s, x, t_q, q = _streams(rec)
    delay_ns = 30_000_000  # the sensor reads the strain 30 ms late
    truth = rec.metadata["truth"]["clock_offset_s"] + 0.030
    for separate in (False, True):
        off = estimate_clock_offset(t_s + delay_ns, x, t_q, q, rate_hz=200.0, separate_lag=separate)
        assert off.offset_s == pytest.approx(truth, abs=1e-3)  # a fifth of a sample: an instantaneous sensor


def test_where_the_lag_cannot_be_separated_a_warning_says_so(relaxing):
    rec = relaxing[0]
    t_s, x, t_q, q = _streams(rec)
    aligned = estimate_clock_offset(t_s, x, t_q, q, rate_hz=200.0, separate_lag=False).offset_s
    shift = int(round(aligned * 1e9))  # the cross-correlation's alignment moved to 0
    # searched within ±8 ms only: no room around the alignment to take a lag out
    with pytest.warns(ClockLagWarning, match=r"could not be told from the clock offset.*includes the sensors' own "
                                             r"delay.*record a tap or a step"):
        off = estimate_clock_offset(t_s - shift, x, t_q, q, rate_hz=200.0, max_offset_s=0.008, separate_lag=True)
    assert off.method == "cross-correlation" and "no room" in off.note and np.isnan(off.sensor_lag_s)


def test_the_lag_model_sees_only_the_targets_inside_the_spans(relaxing):
    """Targets outside the given spans (a session's held-out part) do not move the joint estimate."""
    rec = relaxing[1]
    s, q = rec["/sensors/raw"], rec["/truth/q"]
    span = (int(s.t_ns[0]), int(s.t_ns[0]) + 10_000_000_000)  # the first 10 s, on the sensor clock
    seen = (q.t_ns >= span[0] + 500_000_000) & (q.t_ns <= span[1] - 500_000_000)  # shrunk by max_offset_s
    noisy = q.values.copy()
    noisy[~seen] = np.random.default_rng(0).normal(0.0, 0.01, size=noisy[~seen].shape)
    kw = {"rate_hz": 200.0, "within_ns": [span], "separate_lag": True}
    a = estimate_clock_offset(s.t_ns, s.values, q.t_ns, q.values, **kw)
    b = estimate_clock_offset(s.t_ns, s.values, q.t_ns, noisy, **kw)
    assert a.method == b.method == "lag model"
    assert a.offset_s == pytest.approx(b.offset_s, abs=1e-12)  # the same arithmetic on the same samples
    assert a.offset_s == pytest.approx(rec.metadata["truth"]["clock_offset_s"], abs=1.5e-3)  # as in the first test


def test_a_calibration_stretch_never_sees_the_targets_after_it(relaxing):
    """The held-out part of a session (after its stretch) does not move the stretch's offset."""
    rec = relaxing[1]
    q = rec["/truth/q"]
    after = q.t_ns >= rec.span_ns[0] + 10_000_000_000
    noisy = q.values.copy()
    noisy[after] = np.random.default_rng(0).normal(0.0, 0.01, size=noisy[after].shape)
    spoilt = Recording({**rec.channels, "/truth/q": replace(q, values=noisy)}, rec.gaps, rec.metadata)
    opts = {"targets": ["/truth/q"], "rate_hz": 200.0}
    a = stretch_clock_offset(rec, (0.0, 10.0), name="r", **opts)
    b = stretch_clock_offset(spoilt, (0.0, 10.0), name="r", **opts)
    assert a == pytest.approx(b, abs=1e-12)  # the same arithmetic on the same samples


def test_delayed_rows_are_the_signal_taken_earlier():
    rate, f = 200.0, 1.5
    t = np.arange(400) / rate
    y = np.c_[np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)]
    out = delayed_rows(y, 0.0125, rate)  # 2.5 samples
    assert np.all(np.isnan(out[:3])) and np.all(np.isfinite(out[3:]))
    want = np.c_[np.sin(2 * np.pi * f * (t - 0.0125)), np.cos(2 * np.pi * f * (t - 0.0125))]
    # linear interpolation's error bound h^2/8 max|y''| = (5 ms)^2 / 8 (2 pi 1.5 Hz)^2 = 2.8e-4
    np.testing.assert_allclose(out[3:], want[3:], atol=2.8e-4)
    np.testing.assert_allclose(delayed_rows(y, 0.01, rate)[2:], y[:-2], atol=1e-12)  # whole samples: a shift


def test_map_delays_are_the_lag_the_offset_left_out():
    def off(method: str, lag: float = float("nan"), source: str = "estimated") -> ClockOffset:
        return ClockOffset(0.1, 0.9, 0.005, (0.0, 0.2), source=source, method=method, sensor_lag_s=lag)

    got = map_delays({"a": off("lag model", 0.02), "b": off("lag model", 0.03), "c": off("cross-correlation"),
                      "d": off("", source="declared"), "e": off("", source="training")}, fallback=0.5)
    # separated lags as they are; a cross-correlation offset holds the lag already; the others the median
    assert got == pytest.approx({"a": 0.02, "b": 0.03, "c": 0.0, "d": 0.025, "e": 0.025}, abs=1e-12)
    assert map_delays({"d": off("", source="declared")}, fallback=0.02) == {"d": 0.02}
    assert map_delays({"d": off("", source="declared")}) == {"d": 0.0}

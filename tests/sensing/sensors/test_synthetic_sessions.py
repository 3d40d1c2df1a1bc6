"""Synthetic recording sessions whose sensors are remounted: each draws its own calibration, clock and ADC."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.sensors.sensorarm import EPOCH_NS, SensorArmParams
from sensing.sensors.synthetic_sessions import SessionParams, session_set, simulate_session
from sysid.errors import ParameterError

ONE_SEGMENT = SensorArmParams(n_segments=1)


def test_the_still_start_reads_the_signed_offset_and_values_sit_on_the_adc_grid():
    p = SessionParams(arm=ONE_SEGMENT, flip_probability=0.5)
    rec = simulate_session(p, 8.0, seed=4)
    raw = rec["/sensors/raw"]
    truth = rec.metadata["truth"]
    sign = np.asarray(truth["sign"])
    assert set(sign.tolist()) <= {-1.0, 1.0} and sign.size == 4
    # the arm is straight and still for the first hold (strain 0, so g(0) = 0): the voltage is the
    # signed offset plus drift (<= 1e-3 V/s over 1 s), noise (<= 4 mV / sqrt(200) on the mean) and
    # rounding (an ADC step of 2.4 mV averages out): 5 mV covers them
    first = raw.values[: int(raw.rate_hz)]
    np.testing.assert_allclose(first.mean(axis=0), truth["sensors"]["offset_V"], atol=5e-3)
    steps = raw.values / truth["adc_lsb_V"]
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)  # whole ADC counts (float rounding only)
    # the sensor clock reads true time plus the drawn offset
    assert raw.t_ns[0] - EPOCH_NS == pytest.approx(truth["clock_offset_s"] * 1e9, abs=1.0)
    assert 0.02 <= abs(truth["clock_offset_s"]) <= 0.3


def test_every_session_draws_its_own_sensors_and_the_flip_probability_is_obeyed():
    p = SessionParams(arm=ONE_SEGMENT, flip_probability=0.0)
    sets = session_set(p, n_train=3, n_test=1, duration_s=6.0, seed=11)
    assert list(sets.train) == ["train00", "train01", "train02"] and list(sets.test) == ["test00"]
    gains = np.array([r.metadata["truth"]["sensors"]["gain_V"] for r in (*sets.train.values(), *sets.test.values())])
    assert np.all(gains > 0) and np.all((np.abs(gains) >= 6.0) & (np.abs(gains) <= 14.0))
    assert np.ptp(gains, axis=0).min() > 0.1  # no two sessions share a channel's gain
    quad = np.array([r.metadata["truth"]["sensors"]["quadratic"] for r in sets.train.values()])
    assert np.ptp(quad, axis=0).min() > 0.0
    flipped = simulate_session(SessionParams(arm=ONE_SEGMENT, flip_probability=1.0), 6.0, seed=2)
    assert flipped.metadata["truth"]["sign"] == [-1.0] * 4
    assert np.all(np.asarray(flipped.metadata["truth"]["sensors"]["gain_V"]) < 0)


@pytest.mark.parametrize("kwargs, match", [
    ({"flip_probability": 1.5}, "flip_probability"),
    ({"gain_V": (-1.0, 2.0)}, "gain_V"),
    ({"offset_V": (2.0, 1.0)}, "offset_V"),
    ({"visco_fraction": (0.2, 1.2)}, "visco_fraction"),
])
def test_bad_settings_are_refused_with_the_field_named(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        SessionParams(**kwargs)


def test_a_bad_session_count_is_refused():
    with pytest.raises(ParameterError, match="n_train"):
        session_set(n_train=0)

"""Per-session lag normalisation: the fitted relaxation of every channel, undone."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.sensors.calibration import ChannelMap, map_blocks
from sensing.sensors.clock import LAG_TAUS_S
from sensing.sensors.dataset import Block
from sensing.sensors.lag_inverse import LagInverse, fit_lag_inverse, median_lag_inverse, step_response
from sensing.sensors.sensorarm import EPOCH_NS, SensorArmParams, simulate_sensor_arm
from sysid.errors import DataError, ShapeError

RATE = 200.0


def _zoh(u: np.ndarray, tau: float, h: float) -> np.ndarray:
    """The relaxation written out sample by sample: x[0] = u[0], x[i] = d x[i-1] + (1 - d) u[i-1]."""
    d = np.exp(-h / tau)
    x = np.empty_like(u)
    x[0] = u[0]
    for i in range(1, u.size):
        x[i] = d * x[i - 1] + (1 - d) * u[i - 1]
    return x


def test_the_inverse_undoes_a_mixture_of_relaxations_written_out_sample_by_sample():
    rng = np.random.default_rng(0)
    w = np.r_[0.55, rng.dirichlet(np.ones(len(LAG_TAUS_S))) * 0.45]
    u = np.cumsum(rng.normal(size=600)) * 0.01
    lagged = w[0] * u + sum(wk * _zoh(u, tau, 1 / RATE) for wk, tau in zip(w[1:], LAG_TAUS_S))
    inv = LagInverse(weights=np.stack([w, w]), taus_s=LAG_TAUS_S, rate_hz=RATE)
    back = inv.apply(np.column_stack([lagged, 2.0 * lagged + 3.0]))
    np.testing.assert_allclose(back[:, 0], u, atol=1e-12)  # round trip: float64 rounding only
    np.testing.assert_allclose(back[:, 1], 2.0 * u + 3.0, atol=1e-11)  # unit DC gain: gains and offsets pass
    # the step response written out: w0 at once, then relaxing to 1
    ones = np.r_[0.0, np.ones(50)]
    step = (w[0] * ones + sum(wk * _zoh(ones, tau, 1 / RATE) for wk, tau in zip(w[1:], LAG_TAUS_S)))[1:]
    np.testing.assert_allclose(step_response(w, LAG_TAUS_S, RATE, 50), step, atol=1e-12)
    # white noise through the inverse stays bounded (a stable filter; high-frequency gain 1/w0)
    noise = rng.normal(size=(4000, 1))
    assert np.abs(inv.apply(np.repeat(noise, 2, axis=1))).max() < 10 * np.abs(noise).max() / w[0]


def test_a_nan_row_splits_the_stream_and_stays_nan():
    w = np.r_[0.6, 0.4, np.zeros(len(LAG_TAUS_S) - 1)]
    inv = LagInverse(weights=w[None], taus_s=LAG_TAUS_S, rate_hz=RATE)
    x = np.ones((50, 1))
    x[20] = np.nan
    z = inv.apply(x)
    assert np.isnan(z[20, 0]) and np.all(np.isfinite(np.delete(z, 20, axis=0)))
    np.testing.assert_allclose(np.delete(z, 20, axis=0), 1.0, atol=1e-12)  # a constant is at rest (rounding only)
    with pytest.raises(ShapeError, match="channels"):
        inv.apply(np.ones((5, 2)))
    with pytest.raises(DataError, match="weights"):
        LagInverse(weights=np.zeros((1, 1 + len(LAG_TAUS_S))), taus_s=LAG_TAUS_S, rate_hz=RATE)


def test_a_sensors_known_relaxation_is_recovered_and_undone():
    # linear sensors (no saturation, quadratic term or play) whose response relaxes by a = 0.4
    # with τ = 0.2 s (one of the lag model's time constants), no noise, one clock
    p = SensorArmParams(n_segments=1, saturation_strain=(1e6, 1e6), quadratic=(0.0, 0.0), play_strain=(0.0, 0.0),
                        visco_fraction=(0.4, 0.4), visco_tau_s=(0.2, 0.2), drift_V_per_s=(0.0, 0.0),
                        drift_walk_V=0.0, noise_V=0.0, mocap_position_noise_m=0.0, mocap_angle_noise_rad=0.0,
                        clock_offset_range_s=(0.0, 0.0))
    rec = simulate_sensor_arm(p, 9.0, seed=5)
    sen = rec["/sensors/raw"]
    y = rec["/truth/q"].resample(sen.t_ns)
    ok = np.all(np.isfinite(y), axis=1)
    t, x, y = sen.t_ns[ok], sen.values[ok], y[ok]
    inv = fit_lag_inverse(t, x, y, rate_hz=RATE)
    # the fitted step response against the true one, (1 - a) + a (1 - exp(-t/τ)), over 1 s
    k = np.arange(int(RATE))
    true_step = 0.6 + 0.4 * (1 - np.exp(-k / (RATE * 0.2)))
    for c in range(inv.n_channels):
        # the targets are sampled from the 120-Hz truth (linear interpolation) and the first
        # 0.5 s are left out of the fit: a few per cent of the step
        np.testing.assert_allclose(step_response(inv.weights[c], inv.taus_s, RATE, k.size), true_step, atol=0.05)
    # undone: what is left is the instantaneous, linear response, gain × strain + offset
    strain = (y[:, 2:3] - y[:, 0:1] * np.cos(np.radians([0, 90, 180, 270]))
              - y[:, 1:2] * np.sin(np.radians([0, 90, 180, 270]))) / p.length_m
    gain = np.asarray(rec.metadata["truth"]["sensors"]["gain_V"])
    offset = np.asarray(rec.metadata["truth"]["sensors"]["offset_V"])
    inst = offset + gain * strain
    spread = np.std(inst, axis=0)
    before = np.sqrt(np.mean((x - inst) ** 2, axis=0)) / spread
    after = np.sqrt(np.mean((inv.apply(x) - inst)[int(RATE):] ** 2, axis=0)) / spread
    assert np.all(before > 0.05)  # the lag is a large error on this motion (8-15 % of each channel's spread)
    assert np.all(after < 0.2 * before)  # and mostly gone


def test_maps_carry_the_inverse_through_json_and_map_contiguous_blocks_as_one_stream():
    rng = np.random.default_rng(3)
    W = np.column_stack([np.full(2, 0.6), rng.dirichlet(np.ones(len(LAG_TAUS_S)), size=2) * 0.4])
    inv = LagInverse(weights=W, taus_s=LAG_TAUS_S, rate_hz=RATE)
    mp = ChannelMap(fields=("a", "b"), gain=np.array([2.0, -1.0]), offset=np.array([0.5, 1.0]), method="mocap",
                    lag=inv)
    back = ChannelMap.from_dict(mp.to_dict())
    np.testing.assert_allclose(back.lag.weights, W, rtol=1e-15)
    x = np.cumsum(rng.normal(size=(300, 2)), axis=0)
    t = EPOCH_NS + np.arange(300) * 5_000_000
    blocks = [Block(recording="r", split="test", t_ns=t[a:b], x=x[a:b], y=np.zeros((b - a, 1)))
              for a, b in ((0, 120), (120, 300))]
    whole = back.apply(x)
    np.testing.assert_allclose(np.concatenate(map_blocks(back, blocks, RATE)), whole, atol=1e-12)
    assert np.abs(np.concatenate([back.apply(b.x) for b in blocks]) - whole).max() > 1e-3  # restarting differs
    med = median_lag_inverse([inv, LagInverse(weights=W[::-1], taus_s=LAG_TAUS_S, rate_hz=RATE)])
    np.testing.assert_allclose(med.weights.sum(axis=1), 1.0, atol=1e-12)

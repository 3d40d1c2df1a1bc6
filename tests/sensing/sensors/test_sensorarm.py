"""The synthetic sensorised arm: kinematics, dynamics, sensor physics, clocks, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sensing.mocap.frames import configuration_from_recording
from sensing.sensors.sensorarm import (
    EPOCH_NS,
    SENSOR_KEYS,
    SensorArmParams,
    fibre_strains,
    second_order_response,
    sensor_voltages,
    simulate_sensor_arm,
)
from sysid.errors import ParameterError


def _plain_sensors(m: int, **over: float) -> dict[str, np.ndarray]:
    """Unit gain, no offset, (practically) no saturation, no quadratic term, no play, no lag."""
    base = {"gain_V": 1.0, "offset_V": 0.0, "saturation_strain": 1e6, "quadratic": 0.0, "play_strain": 0.0,
            "visco_fraction": 0.0, "visco_tau_s": 1.0, "drift_V_per_s": 0.0}
    base.update(over)
    return {k: np.full(m, float(base[k])) for k in SENSOR_KEYS}


def test_fibre_strains_match_the_length_differences_of_seed_000():
    # 000: dx = (L2 - L1)/2 for the fibres at 0 and 180 degrees, dy = (L4 - L3)/2 at 90 and 270,
    # and the mean fibre length change is the elongation dL.
    rng = np.random.default_rng(0)
    L0 = 0.1
    q = rng.uniform(-0.01, 0.01, size=(50, 6))
    eps = fibre_strains(q, L0).reshape(50, 2, 4)
    lengths = L0 * (1.0 + eps)  # fibre lengths at 0, 90, 180, 270 degrees
    qs = q.reshape(50, 2, 3)
    # exact algebra in float64: 1e-15 m is a few ulps of 0.1 m
    np.testing.assert_allclose((lengths[..., 2] - lengths[..., 0]) / 2, qs[..., 0], atol=1e-15)
    np.testing.assert_allclose((lengths[..., 3] - lengths[..., 1]) / 2, qs[..., 1], atol=1e-15)
    np.testing.assert_allclose(lengths.mean(axis=-1) - L0, qs[..., 2], atol=1e-15)


def test_second_order_response_matches_numerical_integration():
    wn = np.array([2 * np.pi * 1.2, 2 * np.pi * 2.0])
    zeta = np.array([0.2, 0.3])
    q0, v0, r = np.array([0.003, -0.001]), np.array([0.02, 0.0]), np.array([-0.004, 0.002])
    s = np.linspace(0.0, 3.0, 301)

    def rhs(_t, z):
        q, v = z[:2], z[2:]
        return np.r_[v, -2 * zeta * wn * v - wn**2 * (q - r)]

    sol = solve_ivp(rhs, (0.0, 3.0), np.r_[q0, v0], t_eval=s, rtol=1e-11, atol=1e-14, method="DOP853")
    q, v = second_order_response(q0, v0, r, wn, zeta, s[:, None])
    # the integrator's tolerance (rtol 1e-11 on mm-sized states) bounds the difference far below 1e-10
    np.testing.assert_allclose(q, sol.y[:2].T, atol=1e-10)
    np.testing.assert_allclose(v, sol.y[2:].T, atol=1e-9)


def test_recorded_truth_follows_the_set_points_through_the_second_order_dynamics():
    p = SensorArmParams(n_segments=1)
    rec = simulate_sensor_arm(p, 9.0, seed=4)
    q = rec["/truth/q"]
    ref = rec["/command/q_ref"]
    # set points change every hold_s = 3 s
    np.testing.assert_array_equal(np.diff(ref.t_ns), int(3e9))
    wn = 2 * np.pi * np.array([1.2, 1.2, 2.0])
    zeta = np.array([0.2, 0.2, 0.3])
    t_ref = (ref.t_ns - EPOCH_NS) * 1e-9

    def rhs(t, z):
        r = ref.values[np.searchsorted(t_ref, t, side="right") - 1]
        return np.r_[z[3:], -2 * zeta * wn * z[3:] - wn**2 * (z[:3] - r)]

    t = (q.t_ns - EPOCH_NS) * 1e-9
    sol = solve_ivp(rhs, (0.0, t[-1]), np.zeros(6), t_eval=t, rtol=1e-10, atol=1e-13, max_step=0.01,
                    method="DOP853")
    # integration across the set-point jumps (max_step 10 ms) is accurate to ~1e-9 m on mm motions
    np.testing.assert_allclose(q.values, sol.y[:3].T, atol=1e-8)
    # "genuinely dynamic": each step overshoots (zeta = 0.2 gives about 50 % overshoot)
    assert np.ptp(q.values[:, 0]) > np.ptp(ref.values[:, 0])


def test_viscoelastic_step_relaxes_exponentially():
    m, dt = 3, 0.005
    a, tau = 0.4, 0.2
    sp = _plain_sensors(m, visco_fraction=a, visco_tau_s=tau)
    eps = np.zeros((200, m))
    eps[1:] = [0.01, -0.02, 0.03]
    v = sensor_voltages(eps, dt, sp)
    k = np.arange(1, 200)
    expected = eps[1] * ((1 - a) + a * (1 - np.exp(-(k - 1) * dt / tau)))[:, None]
    # saturation strain 1e6 makes tanh linear to 1e-15 relative; the rest is exact
    np.testing.assert_allclose(v[1:], expected, rtol=1e-12, atol=1e-15)


def test_play_operator_is_rate_independent_and_lags_on_reversal():
    m, dt = 1, 0.005
    sp = _plain_sensors(m, play_strain=0.002)
    t = np.linspace(0.0, 1.0, 201)
    eps = (0.01 * np.sin(2 * np.pi * t))[:, None]
    slow = np.repeat(eps, 2, axis=0)  # the same path traversed at half the speed
    v_fast = sensor_voltages(eps, dt, sp)
    v_slow = sensor_voltages(slow, dt, sp)
    # rate independence: the output depends on the path, not on its speed (exact)
    np.testing.assert_array_equal(v_slow[1::2], v_fast)
    # rising, the output trails the input by the half-width r; falling (once the input has come
    # back 2 r from its peak) it is r above it; in between it stays flat (exact arithmetic)
    up = (t > 0.05) & (t < 0.2)
    np.testing.assert_allclose(v_fast[up, 0], eps[up, 0] - 0.002, atol=1e-15)
    peak = int(np.argmax(eps[:, 0]))
    down = (t > t[peak]) & (t < 0.7) & (eps[:, 0] < eps[peak, 0] - 0.004)
    np.testing.assert_allclose(v_fast[down, 0], eps[down, 0] + 0.002, atol=1e-15)
    flat = (t >= t[peak]) & (eps[:, 0] > eps[peak, 0] - 0.004)
    assert np.all(v_fast[flat, 0] == v_fast[peak, 0])


def test_frames_give_back_the_true_configuration_through_the_mocap_module():
    p = SensorArmParams()
    rec = simulate_sensor_arm(p, 12.0, seed=2)
    frames = [f"/tf/seg{i + 1}" for i in range(p.n_segments)]
    res = configuration_from_recording(rec, frames, [p.length_m] * 3, model="3d", chamber_distance=p.radius_m)
    truth = rec["/truth/q"]
    np.testing.assert_array_equal(res.q.t_ns, truth.t_ns)
    err = np.sqrt(np.mean((res.q.values - truth.values) ** 2, axis=0)).reshape(3, 3)
    # relative pose of two noisy frames: bending from the rotation noise (sqrt(2) sigma_angle d),
    # elongation from the position noise (sqrt(2) sigma_position); allow twice those
    assert np.all(err[:, :2] < 2 * np.sqrt(2) * p.mocap_angle_noise_rad * p.radius_m)
    assert np.all(err[:, 2] < 2 * np.sqrt(2) * p.mocap_position_noise_m)


def test_clocks_rates_and_channels():
    p = SensorArmParams(n_segments=2)
    rec = simulate_sensor_arm(p, 10.0, seed=7)
    off = rec.metadata["truth"]["clock_offset_s"]
    lo, hi = p.clock_offset_range_s
    assert lo <= abs(off) <= hi
    sen, cam = rec["/sensors/raw"], rec["/tf/seg1"]
    # both clocks start at true time 0; the sensor stamps carry the offset
    assert sen.t_ns[0] - cam.t_ns[0] == round(off * 1e9)
    assert sen.rate_hz == pytest.approx(p.sensor_rate_hz, rel=1e-6)
    assert cam.rate_hz == pytest.approx(p.mocap_rate_hz, rel=1e-6)
    assert sen.width == 4 * p.n_segments and sen.unit == "V"
    assert rec["/truth/q"].fields == ("dx1", "dy1", "dL1", "dx2", "dy2", "dL2")
    assert cam.kind == "pose" and cam.fields[-1] == "qw"


def test_seeded_and_deterministic_with_the_same_sensors_in_every_session():
    a = simulate_sensor_arm(None, 8.0, seed=11)
    b = simulate_sensor_arm(None, 8.0, seed=11)
    c = simulate_sensor_arm(None, 8.0, seed=12)
    for name in a.channels:
        np.testing.assert_array_equal(a[name].values, b[name].values)
        np.testing.assert_array_equal(a[name].t_ns, b[name].t_ns)
    assert not np.array_equal(a["/truth/q"].values, c["/truth/q"].values)
    sa, sc = a.metadata["truth"]["sensors"], c.metadata["truth"]["sensors"]
    # the sensors belong to the arm: only their offsets move between sessions (5 mV by default)
    for k in SENSOR_KEYS:
        if k != "offset_V":
            assert sa[k] == sc[k]
    assert np.max(np.abs(np.subtract(sa["offset_V"], sc["offset_V"]))) < 0.05
    other = simulate_sensor_arm(SensorArmParams(sensor_seed=1), 8.0, seed=11)
    assert other.metadata["truth"]["sensors"]["gain_V"] != sa["gain_V"]


def test_bad_settings_raise_clear_errors():
    with pytest.raises(ParameterError, match="at least two holds"):
        simulate_sensor_arm(None, 4.0, seed=0)
    with pytest.raises(ParameterError, match="underdamped"):
        SensorArmParams(damping_ratio=(1.2, 0.3))
    with pytest.raises(ParameterError, match="n_segments"):
        SensorArmParams(n_segments=0)
    with pytest.raises(ParameterError, match="rng"):
        sensor_voltages(np.zeros((3, 1)), 0.005, _plain_sensors(1), noise_V=1e-3)

"""Per-session calibration into the training channel space, against sessions with known gains and offsets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sensing.sensors.calibration import (
    ChannelMap,
    calibrate_dataset,
    default_map,
    fit_channel_map,
    fit_reference,
    rest_channel_map,
)
from sensing.sensors.clock import delayed_rows
from sensing.sensors.dataset import build_dataset
from sensing.sensors.sensorarm import SensorArmParams
from sensing.sensors.session_maps import stretch_clock_offset
from sensing.sensors.synthetic_sessions import SessionParams, session_set
from sysid.errors import DataError, FileFormatError, NotIdentifiableError, ShapeError

FIELDS = ("a", "b", "c", "d")
TARGETS = ("y1", "y2", "y3")
DIRECTIONS = np.array([[1.0, 0.0, 0.5], [-1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, -1.0, 0.5]])
CURVATURE = np.array([0.2, -0.1, 0.15, 0.0])


def _reading(y: np.ndarray) -> np.ndarray:
    """What each sensor reads for targets ``y``: a quadratic of one direction (the same in every session)."""
    s = y @ DIRECTIONS.T
    return s + CURVATURE * s * s


def _targets(n: int, rng: np.random.Generator) -> np.ndarray:
    holds = np.repeat(rng.uniform(-1.0, 1.0, size=(n // 200 + 1, 3)), 200, axis=0)[:n]
    y = np.empty_like(holds)
    y[0] = holds[0]
    for k in range(1, n):  # a smooth approach to each pose, like an arm following set points
        y[k] = y[k - 1] + 0.05 * (holds[k] - y[k - 1])
    return y


def _session(rng: np.random.Generator, gain: np.ndarray, offset: np.ndarray, n: int = 3000,
             noise: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    y = _targets(n, rng)
    return gain * _reading(y) + offset + rng.normal(0.0, noise, size=(n, 4)), y


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    truth = {f"s{i}": (rng.uniform(2.0, 5.0, 4) * rng.choice([-1.0, 1.0], 4), rng.uniform(-1.0, 1.0, 4))
             for i in range(4)}
    sessions = {k: _session(rng, g, o) for k, (g, o) in truth.items()}
    ref, maps = fit_reference({k: ([x], [y]) for k, (x, y) in sessions.items()}, fields=FIELDS,
                              target_names=TARGETS)
    return ref, maps, truth, sessions


def test_the_training_space_is_normalised_and_shared_by_all_sessions(trained):
    ref, maps, truth, sessions = trained
    Z = np.concatenate([maps[k].apply(x) for k, (x, _) in sessions.items()])
    # normalised by construction (mean 0, std 1 pooled), to rounding
    np.testing.assert_allclose(Z.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(Z.std(axis=0), 1.0, rtol=1e-9)
    # every session's map is its true gain and offset up to one common affine map per channel:
    # gain_s / true_gain_s and the mapped zero reading are the same for all sessions (noise 1 % of
    # a unit reading over 3000 samples: 0.5 % of the gain, 0.01 of the zero)
    ratios = np.array([maps[k].gain / truth[k][0] for k in maps])
    np.testing.assert_allclose(ratios / ratios[0], 1.0, rtol=5e-3)
    zeros = np.array([maps[k].apply(truth[k][1][None])[0] for k in maps])
    np.testing.assert_allclose(zeros - zeros[0], 0.0, atol=1e-2)


def test_a_short_stretch_of_a_new_session_recovers_its_gains_signs_and_offsets(trained):
    ref, maps, truth, _ = trained
    rng = np.random.default_rng(5)
    g_new = np.array([-3.0, 4.5, 2.2, -5.0])  # two reversed signs relative to nothing in particular
    o_new = np.array([0.3, -0.8, 1.5, 0.0])
    x, y = _session(rng, g_new, o_new, n=1000)  # five poses: the "10 s" of the protocol
    mp = fit_channel_map(ref, x, y, rate_hz=100.0)
    assert mp.method == "mocap" and mp.quality["duration_s"] == pytest.approx(10.0)
    k0 = next(iter(maps))
    # the same common map as the training sessions: gain ratio to 2 % (five poses of a quadratic
    # reading, 1 % noise), the zero reading to 0.03 training std
    np.testing.assert_allclose((mp.gain / g_new) / (maps[k0].gain / truth[k0][0]), 1.0, rtol=0.02)
    np.testing.assert_allclose(mp.apply(o_new[None])[0], maps[k0].apply(truth[k0][1][None])[0], atol=0.03)
    # so the new session's calibrated channels read what the reference expects
    z = mp.apply(x)
    assert np.sqrt(np.mean((z - ref.channels(y)) ** 2)) < 0.05


def test_a_map_of_lagging_sensors_on_the_true_clock_is_fitted_against_the_delayed_targets(trained):
    ref = trained[0]
    rng = np.random.default_rng(5)
    gain, offset, lag, noise = np.array([3.0, -2.5, 4.0, 2.0]), np.array([0.5, -0.3, 0.1, 0.8]), 8, 0.01
    y = _targets(2000, rng)
    x = gain * _reading(y[:-lag]) + offset + rng.normal(0.0, noise, size=(2000 - lag, 4))  # 8 samples late
    y = y[lag:]  # the targets on the true clock
    ideal = fit_channel_map(ref, gain * _reading(y) + offset, y)  # the same sensors without their lag
    late = fit_channel_map(ref, x, y)
    fit = fit_channel_map(ref, x, delayed_rows(y, lag / 200.0, 200.0))
    # against the same targets the lag is misfit: residuals far above the noise, gains shrunk
    assert min(late.quality["residual_std"]) > 10 * noise
    assert np.all(late.gain / ideal.gain < 0.997)
    # against the targets delayed by the lag: residuals at the noise (10 %: its sampling spread on 2000
    # samples is 1.6 %) and the gains and offsets of the lag-free map (0.1 %: noise / 2000^0.5 / gain)
    np.testing.assert_allclose(fit.quality["residual_std"], noise, rtol=0.1)
    np.testing.assert_allclose(fit.gain, ideal.gain, rtol=1e-3)
    assert np.all(np.abs(fit.offset - ideal.offset) < 1e-3 * np.abs(ideal.gain))


def test_a_still_straight_pose_gives_the_offsets_but_keeps_the_prior_gains(trained):
    ref, maps, truth, _ = trained
    k0 = next(iter(maps))
    g0 = truth[k0][0]
    o_new = truth[k0][1] + np.array([0.5, -0.2, 0.0, 0.9])  # re-zeroed, same gains
    rng = np.random.default_rng(9)
    still = g0 * _reading(np.zeros((300, 3))) + o_new + rng.normal(0.0, 0.01, size=(300, 4))
    mp = rest_channel_map(ref, still, maps[k0])
    assert mp.method == "rest" and "offsets only" in mp.quality["note"]
    np.testing.assert_allclose(mp.gain, maps[k0].gain)
    # with the gains unchanged the rest map equals the session's true map: offsets to 3 noise/sqrt(N)
    np.testing.assert_allclose(mp.offset - o_new, maps[k0].offset - truth[k0][1], atol=3 * 0.01 / np.sqrt(300) * 4)
    moving = still + np.linspace(0.0, 2.0, 300)[:, None]
    with pytest.raises(DataError, match="move during the rest stretch"):
        rest_channel_map(ref, moving, maps[k0])


def test_the_default_map_keeps_the_majority_sign_and_the_median_size(trained):
    _, maps, _, _ = trained
    d = default_map(maps)
    G = np.stack([m.gain for m in maps.values()])
    assert d.method == "default"
    np.testing.assert_allclose(np.abs(d.gain), np.median(np.abs(G), axis=0))
    majority = np.sign(np.sum(np.sign(G), axis=0))
    assert np.all((np.sign(d.gain) == majority) | (majority == 0))


def test_a_stretch_without_motion_or_a_dead_channel_is_refused_by_name(trained):
    ref, _, _, _ = trained
    rng = np.random.default_rng(3)
    y = np.zeros((500, 3)) + rng.normal(0.0, 1e-3, size=(500, 3))
    x = _reading(y) + rng.normal(0.0, 0.01, size=(500, 4))
    with pytest.raises(NotIdentifiableError, match="hardly moves channels a, b, c, d"):
        fit_channel_map(ref, x, y)
    x, y = _session(rng, np.ones(4), np.zeros(4), n=1000)
    x[:, 2] = rng.normal(0.0, 1.0, size=1000)  # a loose sensor: noise only
    with pytest.raises(DataError, match="channels c hardly follow the mocap"):
        fit_channel_map(ref, x, y)
    with pytest.raises(ShapeError, match="4 sensor channels|training space has 4"):
        fit_channel_map(ref, x[:, :3], y)


def test_a_map_round_trips_through_its_file_and_a_foreign_file_is_refused(trained, tmp_path):
    _, maps, _, _ = trained
    mp = next(iter(maps.values()))
    path = mp.save(tmp_path / "cal.json")
    again = ChannelMap.load(path)
    np.testing.assert_allclose(again.gain, mp.gain, rtol=1e-15)
    np.testing.assert_allclose(again.offset, mp.offset, rtol=1e-15)
    assert again.fields == mp.fields and again.method == mp.method
    (tmp_path / "other.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(FileFormatError, match="not a softarm sensor calibration"):
        ChannelMap.load(tmp_path / "other.json")


def test_a_dataset_of_sessions_is_calibrated_session_by_session():
    p = SessionParams(arm=SensorArmParams(n_segments=1), flip_probability=0.5)
    sets = session_set(p, n_train=3, n_test=1, duration_s=24.0, seed=2)
    held = sets.test["test00"]
    offset = stretch_clock_offset(held, (0.0, 10.0), name="test00")  # a new session's clock: from its stretch
    ds = build_dataset(sets.train, holdout=sets.test, fractions=(0.8, 0.2, 0.0), block_s=6.0, window=32,
                       clock_offset_s={"test00": offset})
    cds, cal = calibrate_dataset(ds, calibration_s=10.0)
    assert set(cal.training_maps) == set(sets.train) and set(cal.holdout_maps) == {"test00"}
    cal_blocks = [b for b in cds.blocks if b.split == "calibration"]
    test_blocks = cds.blocks_of("test")
    assert sum(b.n_samples for b in cal_blocks) == 2000  # 10 s at 200 Hz
    assert min(b.t_ns[0] for b in test_blocks) > max(b.t_ns[-1] for b in cal_blocks)  # scored after it only
    # the signs are resolved: map gain over the simulator's signed gain has one sign per channel in
    # every session, and a size that varies only with each session's own nonlinearity (±35 %: the
    # sessions' saturation and quadratic terms change the mean slope)
    recs = {**sets.train, **sets.test}
    maps = {**cal.training_maps, **cal.holdout_maps}
    ratio = np.array([maps[k].gain / np.asarray(recs[k].metadata["truth"]["sensors"]["gain_V"]) for k in maps])
    assert np.all(np.sign(ratio) == np.sign(ratio[0]))
    np.testing.assert_allclose(np.abs(ratio) / np.median(np.abs(ratio), axis=0), 1.0, rtol=0.35)
    assert cds.sensor_unit == "1" and cal.raw_unit == "V"
    np.testing.assert_allclose(np.concatenate([b.x for b in cds.blocks_of("train")]).std(axis=0), 1.0, rtol=0.05)

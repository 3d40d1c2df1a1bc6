"""State estimation: Kalman/RTS vs filterpy, accuracy and consistency, gaps, clock offsets, experiments."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

import sensing.mocap as M
from sensing.io.recording import Channel, Recording
from sensing.mocap import estimate as E
from sensing.mocap.synthetic import mocap_recording
from sysid.errors import DataError


def white_jerk_truth(rng, n=3000, b=8, dt=0.01, s=50.0):
    """Sample paths of the white-jerk model itself (exact discretisation), b independent columns."""
    f = E.transition(dt)
    chol = np.linalg.cholesky(s * E.process_noise(dt))
    x = np.zeros((n, b, 3))
    x[0, :, 1] = rng.normal(0, 0.5, b)
    for k in range(1, n):
        x[k] = x[k - 1] @ f.T + rng.normal(size=(b, 3)) @ chol.T
    return np.arange(n) * dt, x


# ----------------------------------------------------------------- against filterpy
@pytest.mark.parametrize("model", ["white_jerk", "constant_acceleration"])
def test_kalman_and_rts_match_filterpy(model):
    rng = np.random.default_rng(0)
    t = np.sort(np.arange(0, 6, 0.01) + rng.uniform(0, 2e-3, 600))  # uneven spacing
    z = 0.8 * np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, 5e-3, t.size)
    z[100:112] = np.nan  # an occlusion: predict only
    r, s = 2.5e-5, 30.0
    ours = E.kalman_states(t, z, model=model, measurement_var=r, process_var=s)
    causal = E.kalman_states(t, z, model=model, measurement_var=r, process_var=s, smooth=False)
    x0, p0 = E._prior(z[:, None], t, np.array([r]))
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.x, kf.P = x0[0].copy(), p0[0].copy()
    kf.H, kf.R = np.array([[1.0, 0.0, 0.0]]), np.array([[r]])
    dts = np.r_[0.0, np.diff(t)]  # the first step keeps the prior (F = I, Q = 0)
    fs = [E.transition(d) for d in dts]
    if model == "white_jerk":
        qs = [s * E.process_noise(d, model) for d in dts]
    else:  # filterpy's own discrete white-noise model is the reference here
        qs = [Q_discrete_white_noise(dim=3, dt=d, var=s) for d in dts]
    zs = [None if np.isnan(v) else np.array([v]) for v in z]
    mu, cov, _, _ = kf.batch_filter(zs, Fs=fs, Qs=qs)
    xs, ps, _, _ = kf.rts_smoother(mu, cov, Fs=fs, Qs=qs)
    scale = np.abs(xs).max(0)
    # the first rows start from a deliberately diffuse prior (condition number ~1e13), where
    # filterpy's inv() and our solve() differ in the last digits; past them both formulations
    # agree to round-off (relative 1e-10 of each state's range)
    k = slice(10, None)
    np.testing.assert_allclose(causal.q[k, 0], mu[k, 0], atol=1e-10 * scale[0])
    np.testing.assert_allclose(causal.qdd_var[k, 0], cov[k, 2, 2], rtol=1e-9)
    np.testing.assert_allclose(ours.q[k, 0], xs[k, 0], atol=1e-10 * scale[0])
    np.testing.assert_allclose(ours.qd[k, 0], xs[k, 1], atol=1e-10 * scale[1])
    np.testing.assert_allclose(ours.qdd[k, 0], xs[k, 2], atol=1e-10 * scale[2])
    np.testing.assert_allclose(ours.q_var[k, 0], ps[k, 0, 0], rtol=1e-9)
    np.testing.assert_allclose(ours.qd_var[k, 0], ps[k, 1, 1], rtol=1e-9)


# ----------------------------------------------------------------- accuracy and consistency
def test_rts_derivative_far_better_than_finite_differences():
    rng = np.random.default_rng(1)
    t = np.arange(0, 10, 0.01)
    w = 2 * np.pi * np.array([0.3, 0.7, 1.1])
    q = 0.8 * np.sin(w * t[:, None])
    qd = 0.8 * w * np.cos(w * t[:, None])
    z = q + rng.normal(0, 3e-3, q.shape)  # mocap-like: 3 mrad at 100 Hz
    est = E.kalman_states(t, z)  # noise and process intensity estimated from the data
    fd = np.gradient(z, t, axis=0)
    inner = slice(20, -20)
    rms_rts = np.sqrt(np.mean((est.qd - qd)[inner] ** 2))
    rms_fd = np.sqrt(np.mean((fd - qd)[inner] ** 2))
    # central differences amplify the noise by 1/(sqrt(2) dt) = 71: 0.21 rad/s.  With the process
    # intensity chosen by maximum likelihood the smoother gets 0.024 rad/s (8.8x better; a pure
    # sinusoid is not white-jerk, so the likelihood prefers a faster model than the q̇-optimal
    # one); with a hand-tuned intensity 23x.  The bounds leave ~1.7x margin on each.
    assert rms_fd / rms_rts > 5
    tuned = E.kalman_states(t, z, measurement_var=9e-6, process_var=10.0)
    assert rms_fd / np.sqrt(np.mean((tuned.qd - qd)[inner] ** 2)) > 15
    np.testing.assert_allclose(est.measurement_var, 9e-6, rtol=0.15)  # 3 mrad recovered


def test_variances_are_consistent_with_actual_errors():
    rng = np.random.default_rng(2)
    t, x = white_jerk_truth(rng)
    r = 3e-3**2
    z = x[..., 0] + rng.normal(0, np.sqrt(r), x[..., 0].shape)
    inner = slice(20, -20)
    for kw in ({"measurement_var": r, "process_var": 50.0}, {}):  # true settings, then estimated
        est = E.kalman_states(t, z, **kw)
        nees_q = np.mean((est.q - x[..., 0])[inner] ** 2 / est.q_var[inner])
        nees_qd = np.mean((est.qd - x[..., 1])[inner] ** 2 / est.qd_var[inner])
        nees_qdd = np.mean((est.qdd - x[..., 2])[inner] ** 2 / est.qdd_var[inner])
        # normalised squared errors average 1 if the variances are right.  The smoother's errors
        # are correlated over ~10 samples (measured autocorrelation 0.56 at lag 5, 0 at lag 10), so
        # 8 columns x 2960 samples give ~2400 independent ones: sd of the mean sqrt(2/2400) = 0.03;
        # the band [0.85, 1.15] is 5 sd wide and also covers the estimated-noise case
        for nees in (nees_q, nees_qd, nees_qdd):
            assert 0.85 < nees < 1.15
    causal = E.kalman_states(t, z, measurement_var=r, process_var=50.0, smooth=False)
    assert 0.85 < np.mean((causal.qd - x[..., 1])[inner] ** 2 / causal.qd_var[inner]) < 1.15
    # the smoother is more certain than the causal filter (it also uses the future)
    assert np.all(est.q_var[inner] <= causal.q_var[inner] * (1 + 1e-9))


def test_missing_samples_are_predicted_with_growing_variance():
    rng = np.random.default_rng(3)
    t, x = white_jerk_truth(rng, n=800, b=4)
    z = x[..., 0] + rng.normal(0, 3e-3, (800, 4))
    z[400:430] = np.nan  # 0.3 s occlusion
    est = E.kalman_states(t, z, measurement_var=9e-6, process_var=50.0)
    var = est.q_var[:, 0]
    # inside the gap the smoothed variance rises towards the middle and exceeds the measured parts
    assert var[415] > var[405] > var[395] and var[415] > var[425] > var[435]
    assert var[415] > 5 * np.median(var[100:300])
    # and the errors there are consistent with it (4 columns x 30 samples, correlated: loose band)
    e2 = (est.q - x[..., 0])[400:430] ** 2 / est.q_var[400:430]
    assert e2.mean() < 3.0


def test_noise_variance_on_jittered_stamps_with_dropped_samples():
    rng = np.random.default_rng(4)
    n = 20000
    # 100 Hz mocap stamped on receipt (+-4 ms jitter), 10 % of the frames never logged (a sparse
    # CSV), and a 0.15 s occlusion (NaN) in the last column
    t = np.arange(n) * 0.01 + rng.uniform(-4e-3, 4e-3, n)
    t = t[rng.random(n) > 0.1]
    sigma = np.array([2e-3, 3e-3, 5e-3])
    f = 0.5 * np.sin(2 * np.pi * np.array([1.5, 0.7, 0.3]) * t[:, None])  # up to 4.7 rad/s
    z = f + rng.normal(size=f.shape) * sigma
    z[5000:5015, 2] = np.nan
    r = E.measurement_variance(t, z)
    # each of the ~18,000 overlapping runs gives e with E[e^2] = r; overlapping runs correlate
    # (lags 1-3: -0.75, 0.3, -0.05 for even spacing), so the mean of e^2 has a relative spread of
    # sqrt(2 (1 + 2 (0.75^2 + 0.3^2 + 0.05^2)) / N) = sqrt(4.6 / 18000) = 1.6 % (60 seeds of this
    # set-up: 1.5-1.6 %); 8 % is 5 of those, and the signal's own share (f''' h^3 / sqrt(20)) is below 1 %
    np.testing.assert_allclose(r, sigma**2, rtol=0.08)
    # what the spacing is worth: third differences by index (as if evenly spaced) see the stamp
    # errors and the dropped frames as noise, 3-26x too much on the moving columns
    naive = np.array([np.mean(np.diff(z[np.isfinite(z[:, j]), j], 3) ** 2) / 20 for j in range(3)])
    assert np.all(naive[:2] > 2.0 * sigma[:2] ** 2)


def test_noise_variance_on_even_stamps_is_the_classic_third_difference():
    rng = np.random.default_rng(5)
    t = 3.0 + np.arange(500) * 0.01
    z = np.sin(t)[:, None] + rng.normal(0, 1e-3, (500, 2))
    # evenly spaced: the divided-difference weights are (-1, 3, -3, 1) / sqrt(20); no outliers here,
    # so the trimmed mean is the plain one and the two agree to round-off
    classic = np.mean(np.diff(z, 3, axis=0) ** 2, axis=0) / 20.0
    np.testing.assert_allclose(E.measurement_variance(t, z), classic, rtol=1e-9)
    with pytest.raises(DataError, match="measurement_var"):
        E.measurement_variance(t[:12], z[:12])  # 9 runs of 4 samples


def test_savgol_exact_for_cubics_and_its_variance_by_monte_carlo():
    t = np.arange(0, 2, 0.01)
    q = (0.5 - 0.3 * t + 0.2 * t**2 - 0.1 * t**3)[:, None]
    est = E.savgol_states(t, q, window_s=0.15, polyorder=3, measurement_var=1e-6)
    # a cubic is reproduced exactly by a local cubic fit, edges included
    np.testing.assert_allclose(est.q[:, 0], q[:, 0], atol=1e-12)
    np.testing.assert_allclose(est.qd[:, 0], -0.3 + 0.4 * t - 0.3 * t**2, atol=1e-9)
    np.testing.assert_allclose(est.qdd[:, 0], 0.4 - 0.6 * t, atol=1e-7)
    # variance = r * sum(weights^2): compare with 400 noise realisations (relative sd of a
    # sample variance from 400 draws: sqrt(2/400) = 7 %; 25 % band)
    rng = np.random.default_rng(4)
    noise = rng.normal(0, 1e-3, (t.size, 400))
    mc = E.savgol_states(t, noise, window_s=0.15, polyorder=3, measurement_var=1e-6)
    np.testing.assert_allclose(mc.qd.var(axis=1), est.qd_var[:, 0], rtol=0.25)
    np.testing.assert_allclose(mc.q.var(axis=1), est.q_var[:, 0], rtol=0.25)
    with pytest.raises(DataError, match="bridge gaps first"):
        E.savgol_states(t, np.where(t[:, None] > 1, np.nan, q), window_s=0.15)


# ----------------------------------------------------------------- gaps
def _gappy_stream():
    t = np.arange(0, 10, 0.01)
    q = np.stack([np.sin(t), np.cos(2 * t)], 1)
    keep = np.ones(t.size, bool)
    keep[300:305] = False  # 5 absent samples: a hole of 0.06 s between valid ones
    q[500:508] = np.nan  # 8 NaN rows: 0.09 s
    keep[700:760] = False  # 60 absent: 0.61 s, longer than max_bridge_s
    return t[keep], q[keep], t, np.stack([np.sin(t), np.cos(2 * t)], 1)


def test_find_and_split_gaps():
    t, q, *_ = _gappy_stream()
    gaps = E.find_gaps(t, q)
    assert [(round(g.t_before_s, 2), round(g.t_after_s, 2), g.n_missing) for g in gaps] == [
        (2.99, 3.05, 5), (4.99, 5.08, 8), (6.99, 7.6, 60)]
    parts = E.split_at_gaps(t, q, max_bridge_s=0.1)
    assert [(round(p.start_s, 2), round(p.end_s, 2), p.n_bridged) for p in parts] == [(0.0, 6.99, 13), (7.6, 9.99, 0)]
    assert E.split_at_gaps(t, q, max_bridge_s=1.0)[0].n_bridged == 73
    assert E.split_at_gaps(t, q, max_bridge_s=0.1, min_duration_s=3.0) == parts[:1]


@pytest.mark.parametrize("method", ["linear", "rts"])
def test_bridge_short_gaps_only_and_flag_them(method):
    t, q, t_full, q_full = _gappy_stream()
    out = E.bridge_gaps(t, q, max_bridge_s=0.1, method=method, measurement_var=1e-8)
    # the 5 absent samples are inserted on the 10 ms grid, the 8 NaN rows filled: 13 flagged
    assert out.bridged.sum() == 13
    np.testing.assert_allclose(out.t_s[out.bridged], np.r_[t_full[300:305], t_full[500:508]], atol=1e-9)
    truth = np.stack([np.sin(out.t_s), np.cos(2 * out.t_s)], 1)
    # over <= 0.09 s a sine deviates from its chord by at most (0.09^2 / 8) * max|q''| = 4e-3
    assert np.abs(out.q[out.bridged] - truth[out.bridged]).max() < 4.1e-3
    measured = ~out.bridged & np.isfinite(out.q).all(1)
    np.testing.assert_allclose(out.q[measured], truth[measured], atol=1e-12)  # never altered
    assert not out.bridged[(out.t_s > 6.99) & (out.t_s < 7.6)].any()  # long gap left alone


# ----------------------------------------------------------------- clocks
def test_clock_offset_recovered_to_a_fraction_of_a_sample():
    rng = np.random.default_rng(5)
    freqs = rng.uniform(0.2, 2.0, 6)
    phases = rng.uniform(0, 2 * np.pi, 6)

    def signal(t):
        return np.sum(np.sin(2 * np.pi * freqs * t[:, None] + phases), axis=1)

    true = 0.0437  # s: 4.37 samples at 100 Hz
    t_a = np.arange(0, 30, 0.01)  # mocap at 100 Hz
    t_b = np.arange(0.003, 30, 1 / 66.7)  # logger at 66.7 Hz on a clock running `true` ahead
    a = signal(t_a) + rng.normal(0, 0.01, t_a.size)
    b = 2.0 * signal(t_b - true) + 1.0 + rng.normal(0, 0.02, t_b.size)  # other scale and offset
    res = E.clock_offset((t_a * 1e9).astype(np.int64), a, (t_b * 1e9).astype(np.int64), b, max_lag_s=0.3)
    # sub-sample: within 0.1 of the 10 ms grid step
    assert abs(res.offset_s - true) < 1e-3
    assert res.peak > 0.95
    # the sign convention: correcting b's stamps by the offset aligns the streams
    again = E.clock_offset((t_a * 1e9).astype(np.int64), a, ((t_b - res.offset_s) * 1e9).astype(np.int64),
                           b, max_lag_s=0.3)
    assert abs(again.offset_s) < 1e-3
    with pytest.raises(DataError, match="increase max_lag_s"):
        E.clock_offset((t_a * 1e9).astype(np.int64), a, (t_b * 1e9).astype(np.int64), b, max_lag_s=0.02)


# ----------------------------------------------------------------- experiments from a recording
LENGTHS = np.array([0.063, 0.063, 0.063])


def _lab_recording():
    t = np.arange(0.0, 14.0, 1e-3)
    q = np.stack([0.7 * np.sin(2 * np.pi * 0.4 * (i + 1) * t + i) for i in range(3)], axis=1)
    f = M.planar_frames(q, LENGTHS)
    planar = np.zeros(f.shape[:2] + (3, 3))
    planar[..., :2, :2], planar[..., :2, 2], planar[..., 2, 2] = f[..., :2, :2], f[..., :2, 3], 1.0
    t_u = t[::15]
    u = np.stack([np.sin(t_u), np.cos(t_u)], 1)
    rec = mocap_recording(t, planar, t_u, u, seed=7, frame_names=[str(j) for j in range(4)])
    ch = {f"frame/{j}": rec[f"/tf/{j}"] for j in range(4)}
    cmd = rec["/commands"]
    for i in range(2):
        ch[f"command/{i}"] = Channel(cmd.t_ns, cmd.values[:, i], unit="tick", kind="command")
    occ = ch["frame/2"]
    keep = (occ.t_s < 6.0) | (occ.t_s > 6.5)  # a 0.5 s occlusion of one body: splits
    ch["frame/2"] = Channel(occ.t_ns[keep], occ.values[keep], unit="m", fields=occ.fields, kind="pose")
    return Recording(ch, rec.gaps, rec.metadata), t, q


def test_experiment_from_recording_splits_bridges_and_estimates():
    rec, t, q = _lab_recording()
    exps = E.experiment_from_recording(rec, lengths=LENGTHS, name="run")
    assert [e.name for e in exps] == ["run#0", "run#1"]
    assert exps[0].duration == pytest.approx(6.0, abs=0.03) and exps[1].duration == pytest.approx(7.5, abs=0.05)
    qd_true = np.gradient(q, t, axis=0)
    for e in exps:
        assert e.u.shape[1] == 2 and e.q.shape[1] == 3 and e.qd is not None and e.q_var is not None
        assert e.command_unit == "tick"
        tt = e.t + e.source["t0_ns"] * 1e-9
        truth = np.stack([np.interp(tt, t, q[:, i]) for i in range(3)], 1)
        qdt = np.stack([np.interp(tt, t, qd_true[:, i]) for i in range(3)], 1)
        bridged = e.source["bridged"]
        # 1 % drops per body: a few percent of the samples are bridged, and flagged
        assert 0.005 < bridged.mean() < 0.08 and e.source["n_bridged"] == bridged.sum()
        # per-sample noise of q is 7.4 mrad (two frames' 0.3 deg); the smoother brings it to ~2.5
        assert np.sqrt(np.mean((e.q - truth) ** 2)) < 4e-3
        # finite differences of 7.4 mrad noise at 100 Hz would be ~0.5 rad/s; smoothed ~0.05
        assert np.sqrt(np.mean((e.qd - qdt) ** 2)) < 0.1
        # the reported variance explains the errors (per-coordinate model ignores the shared
        # frame noise between neighbours, so a generous band)
        assert 0.4 < np.mean((e.q - truth) ** 2 / e.q_var) < 2.0
        assert np.abs(e.q - truth)[bridged].max() < 0.03
    sg = E.experiment_from_recording(rec, lengths=LENGTHS, smoother="savgol", savgol_window_s=0.2)
    assert len(sg) == 2 and sg[0].source["smoother"] == "savgol"
    with pytest.raises(DataError, match="no command channels"):
        E.experiment_from_recording(rec.select(["frame/0", "frame/1", "frame/2", "frame/3"]), lengths=LENGTHS)
    one = E.experiment_from_recording(rec, lengths=LENGTHS, max_bridge_s=1.0)
    assert len(one) == 1 and one[0].source["n_bridged"] >= 50


def test_experiment_on_another_clock_and_causal_filter():
    rec, t, q = _lab_recording()
    exps = E.experiment_from_recording(rec, lengths=LENGTHS, rate_hz=40.0)
    causal = E.experiment_from_recording(rec, lengths=LENGTHS, smoother="kalman")
    for e in exps:
        assert e.dt == pytest.approx(0.025, abs=1e-9)
        tt = e.t + e.source["t0_ns"] * 1e-9
        truth = np.stack([np.interp(tt, t, q[:, i]) for i in range(3)], 1)
        # states at output times between measurements come from the same smoother (as above)
        assert np.sqrt(np.mean((e.q - truth) ** 2)) < 4e-3
    # the causal filter is noisier than the smoother but still well below the 7.4 mrad raw noise
    for e in causal:
        tt = e.t + e.source["t0_ns"] * 1e-9
        truth = np.stack([np.interp(tt, t, q[:, i]) for i in range(3)], 1)
        assert np.sqrt(np.mean((e.q - truth) ** 2)) < 7e-3

"""Synthetic mocap recordings: channel layout, dropped frames, and recovery of the known q."""

from __future__ import annotations

import numpy as np
import pytest

import sensing.mocap as M
from sensing.mocap.synthetic import mocap_recording
from sysid.errors import ParameterError, ShapeError

LENGTHS = np.array([0.063, 0.063, 0.063])
NAMES = ["/tf/base", "/tf/end1", "/tf/end2", "/tf/end3"]


def planar_run(duration_s: float = 6.0, rate_hz: float = 1000.0):
    """q(t) sinusoids composed through 001 eq. (1) at the 'simulator' rate, as planar 3x3 frames."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    q = np.stack([0.7 * np.sin(2 * np.pi * 0.4 * (i + 1) * t + i) for i in range(3)], axis=1)
    frames = np.zeros((t.size, 4, 3, 3))
    frames[:, 0] = np.eye(3)
    for k in range(t.size):
        acc = np.eye(3)
        for i in range(3):
            c, s, qi, ell = np.cos(q[k, i]), np.sin(q[k, i]), q[k, i], LENGTHS[i]
            px, py = (ell * s / qi, ell * (1 - c) / qi) if abs(qi) > 1e-9 else (ell, 0.5 * ell * qi)
            acc = acc @ np.array([[c, -s, px], [s, c, py], [0, 0, 1]])
            frames[k, i + 1] = acc
    t_u = t[::10]
    u = np.round(300 * np.sign(np.sin(2 * np.pi * 0.5 * t_u)))[:, None] * np.array([1.0, 2.0])
    return t, q, frames, t_u, u


RUN = planar_run()


def test_channels_look_like_tf_and_commands():
    t, q, frames, t_u, u = RUN
    rec = mocap_recording(t, frames, t_u, u, seed=1, command_unit="tick")
    assert set(rec.names) == set(NAMES) | {"/commands"}
    for name in NAMES:
        ch = rec[name]
        assert ch.kind == "pose" and ch.fields == M.POSE_FIELDS and ch.unit == "m"
        assert ch.rate_hz == pytest.approx(100.0, rel=1e-6)
        # the arm lies in the x-y plane: z is the position noise only (0.3 mm sd; 6 sd bound)
        assert np.abs(ch.column("z")).max() < 6 * 3e-4
        np.testing.assert_allclose(np.linalg.norm(ch.values[:, 3:], axis=1), 1.0, atol=1e-12)
    cmd = rec["/commands"]
    assert cmd.kind == "command" and cmd.unit == "tick" and cmd.fields == ("u1", "u2")
    assert cmd.rate_hz == pytest.approx(66.7, rel=1e-3)
    # zero-order hold: every logged command is the last given command at or before its time
    idx = np.searchsorted(t_u, cmd.t_s + 1e-9, side="right") - 1
    np.testing.assert_array_equal(cmd.values, u[idx])


def test_dropped_frames_are_absent_and_listed_as_gaps():
    t, q, frames, t_u, u = RUN
    rec = mocap_recording(t, frames, t_u, u, seed=2, drop_fraction=0.05)
    n_clock = int(np.floor((t[-1] - t[0]) * 100)) + 1
    for name in NAMES:
        ch = rec[name]
        assert np.isfinite(ch.values).all()  # absent, not NaN
        gaps = rec.gaps_of(name)
        assert all(g.reason == "dropped" for g in gaps)
        assert sum(g.n_missing for g in gaps) == n_clock - ch.n_samples
        # each gap is bounded by kept samples and the hole between them matches its count
        for g in gaps:
            if g.start_ns in ch.t_ns and g.end_ns in ch.t_ns:
                assert round((g.end_ns - g.start_ns) / 1e7) - 1 == g.n_missing
    # 4 bodies x 600 samples x 5 %: expected 120 drops, binomial sd 11; 5 sd bounds
    total = sum(g.n_missing for g in rec.gaps)
    assert 65 < total < 175


def test_noise_free_recording_reproduces_q_exactly():
    t, q, frames, t_u, u = RUN
    rec = mocap_recording(t, frames, t_u, u, seed=3, pos_noise_m=0.0, rot_noise_deg=0.0, drop_fraction=0.0)
    res = M.configuration_from_recording(rec, NAMES, LENGTHS)
    truth = np.stack([np.interp(res.q.t_s, t, q[:, i]) for i in range(3)], 1)
    # cubic interpolation of a 1 kHz run onto 100 Hz: error ~ h^4 q'''' ~ 1e-12 * (2 pi 1.2)^4 * 0.7
    # and the test's own linear interpolation of the truth: h^2/8 q'' ~ 1.3e-7 * 30 = 4e-6 rad
    np.testing.assert_allclose(res.q.values, truth, atol=1e-5)
    assert res.consistency.max_m.max() < 1e-8


@pytest.mark.parametrize("z_up", [True, False])
def test_frames_to_q_recovers_the_simulated_q_within_the_noise(z_up):
    t, q, frames, t_u, u = RUN
    rot_deg = 0.3
    rec = mocap_recording(t, frames, t_u, u, seed=4, rot_noise_deg=rot_deg, z_up=z_up)
    if not z_up:
        pos = np.stack([rec[n].values[:, :3] for n in NAMES[1:2]])
        assert np.abs(pos[..., 1]).max() < 6 * 3e-4  # arm in the x-z plane, y = 0
        assert rec.metadata["plane_normal"] == [0.0, 1.0, 0.0]
    res = M.configuration_from_recording(rec, NAMES, LENGTHS)  # plane = base frame's z
    truth = np.stack([np.interp(res.q.t_s, t, q[:, i]) for i in range(3)], 1)
    err = res.q.values - truth
    ok = np.isfinite(err).all(1)
    # 1 % drops per body: a q_i is missing when either of its two frames is -> about 2 %
    assert 0.9 < ok.mean() < 1.0
    # q_i is the twist between two frames, each with an independent N(0, sigma^2) rotation about
    # the plane normal: sd sqrt(2) sigma = 7.4e-3 rad.  With ~580 samples per segment the sample
    # sd has a relative sd of 3 %; 12 % band.  The mean error is zero within 4 sd/sqrt(N).
    sigma_q = np.sqrt(2) * np.deg2rad(rot_deg)
    sd = err[ok].std(axis=0)
    np.testing.assert_allclose(sd, sigma_q, rtol=0.12)
    assert np.all(np.abs(err[ok].mean(axis=0)) < 4 * sigma_q / np.sqrt(ok.sum()))
    # constant curvature holds in the data: the chained prediction error is the noise level
    # (0.3 mm positions and 0.3 deg over 63 mm segments: about 1 mm per segment)
    assert res.consistency.median_m.max() < 2e-3


def test_seed_reproducibility_and_validation():
    t, q, frames, t_u, u = RUN
    a = mocap_recording(t[:500], frames[:500], t_u, u, seed=5)
    b = mocap_recording(t[:500], frames[:500], t_u, u, seed=5)
    c = mocap_recording(t[:500], frames[:500], t_u, u, seed=6)
    np.testing.assert_array_equal(a["/tf/end2"].values, b["/tf/end2"].values)
    assert not np.array_equal(a["/tf/end2"].values[:10], c["/tf/end2"].values[:10])
    with pytest.raises(ShapeError, match="frames"):
        mocap_recording(t, frames[:, :, :2], t_u, u, seed=1)
    with pytest.raises(ParameterError, match="drop_fraction"):
        mocap_recording(t, frames, t_u, u, seed=1, drop_fraction=1.5)
    with pytest.raises(ParameterError, match="frame_names"):
        mocap_recording(t, frames, t_u, u, seed=1, frame_names=["a", "b"])


def test_simulated_step_response_through_the_whole_sensing_path():
    """arm_001 simulated under step commands -> lab-like mocap -> q, q̇ by the RTS smoother."""
    from sensing.mocap.estimate import experiment_from_recording
    from sysid import arm_001
    from sysid.model import kinematics
    from sysid.simulate.integrator import simulate

    params = arm_001()
    t_u = np.arange(0.0, 4.0, 1 / 66.7)
    u = np.zeros((t_u.size, 5))
    u[t_u >= 0.5] = 600.0
    u[t_u >= 2.5, ::2] = -300.0
    sim = simulate(params, t_u, u, output_rate_hz=1000.0)
    rec = mocap_recording(sim.t, kinematics.frames(sim.q, params.lengths), t_u, u, seed=8, command_unit="tick")
    names = rec.metadata["frames"]
    (exp,) = experiment_from_recording(rec, lengths=params.lengths, frames=names, commands=["/commands"])
    tt = exp.t + exp.source["t0_ns"] * 1e-9
    q_true = np.stack([np.interp(tt, sim.t, sim.q[:, i]) for i in range(5)], 1)
    qd_true = np.stack([np.interp(tt, sim.t, sim.qd[:, i]) for i in range(5)], 1)
    # commands: the logged 66.7 Hz stream, held onto the 100 Hz mocap clock
    assert exp.command_unit == "tick" and set(np.unique(exp.u)) <= {-300.0, 0.0, 600.0}
    # raw q has 7.4 mrad noise (two frames' 0.3 deg); smoothed: measured 1.6-1.9 mrad
    assert np.sqrt(np.mean((exp.q - q_true) ** 2)) < 3e-3
    # finite differences of the raw q would be ~0.5 rad/s off (measured 0.52); smoothed 0.02
    assert np.sqrt(np.mean((exp.qd - qd_true) ** 2)) < 0.05

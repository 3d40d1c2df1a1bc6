"""Disturbance-observer Kalman filter: the external torque against the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.contact.dobkf import dob_filter, dob_smooth, measurement_covariance
from sensing.contact.observer import actuator_efforts
from sysid.errors import DataError, ShapeError
from sysid.model.params import arm_001
from sysid.simulate.contact import PointForcePulse
from sysid.simulate.integrator import random_steps, simulate


@pytest.fixture(scope="module")
def pulse_run():
    # masses 1e-4 of 001's: the quasi-static process model is then the simulated arm itself
    params = arm_001().replace(masses=0.034e-4)
    t_u, u = random_steps(4.0, 66.7, 0.5, -500, 500, 5, seed=7)
    u[t_u < 0.3] = 0.0
    pulse = PointForcePulse(3, 0.063, 1.5, 3.0, (0.1, -0.3))
    t = np.arange(0.0, 4.0, 0.01)
    sim = simulate(params, t_u, u, 4.0, t_out=t, external=[pulse], rtol=1e-9, atol=1e-11)
    return params, t, actuator_efforts(params, t, t_u, u), sim


def test_noise_free_frames_give_the_true_torque_on_a_held_force(pulse_run):
    params, t, e, sim = pulse_run
    res = dob_filter(params, t, sim.q, e, measurement_cov=np.full(5, 1e-8))
    late = (t > 2.5) & (t < 3.0)  # 1 s into the held force: the random-walk state has converged
    err = np.abs(res.tau_ext[late] - sim.tau_ext[late]).max()
    peak = np.abs(sim.tau_ext).max()
    # exponential-Euler discretisation of the efforts over 10-ms steps and the filter's tracking of
    # the command steps: a few per cent of the pulse's largest torque
    assert err < 0.03 * peak, (err, peak)
    free = (t > 0.8) & (t < 1.4)
    assert np.abs(res.tau_ext[free]).max() < 0.03 * peak  # no force, no torque (to the same bound)


def test_smoother_beats_the_filter_on_noisy_frames_and_dropped_samples(pulse_run):
    params, t, e, sim = pulse_run
    rng = np.random.default_rng(3)
    sd = 5e-3  # [rad] about what 0.3 deg / 0.3 mm mocap gives per curvature
    z = sim.q + rng.normal(0.0, sd, sim.q.shape)
    z[rng.random(t.size) < 0.02] = np.nan  # 2 % dropped frames: predictions only
    res = dob_filter(params, t, z, e)
    ws = dob_smooth(res)
    held = (t > 1.8) & (t < 2.9)
    rms_f = np.sqrt(np.mean((res.tau_ext[held] - sim.tau_ext[held]) ** 2))
    rms_s = np.sqrt(np.mean((ws[held] - sim.tau_ext[held]) ** 2))
    assert rms_s < rms_f  # the fixed-interval smoother uses the later frames too
    # the plateau (mean over the held force) is within 10 % of the true one's norm: 110 samples of
    # noise sd * K ~ 3 mN m, correlated over the filter's time constant, against ~0.1 N m
    plateau = ws[held].mean(axis=0)
    true = sim.tau_ext[held].mean(axis=0)
    assert np.linalg.norm(plateau - true) < 0.1 * np.linalg.norm(true)
    assert np.all(np.isnan(res.innovation[np.isnan(z[:, 0])]))


def test_measurement_covariance_of_white_noise_on_a_smooth_signal():
    rng = np.random.default_rng(1)
    cov = np.array([[4.0, -1.5], [-1.5, 2.0]]) * 1e-6
    t = np.arange(4000) * 0.01
    smooth = np.stack([0.3 * np.sin(2 * t), 0.1 * t ** 2 / 40], axis=1)
    z = smooth + rng.multivariate_normal(np.zeros(2), cov, t.size)
    z[rng.random(t.size) < 0.01] = np.nan
    est = measurement_covariance(z)
    # ~3900 runs, correlated over 3 lags (the third differences overlap): ~5 % sampling error;
    # the outlier trim removes the far tails (~1e-6 of the runs at 5 MADs) and shrinks nothing visibly
    assert np.allclose(est, cov, rtol=0.15, atol=0.15 * 1e-6)


def test_bad_input_is_refused_with_a_message(pulse_run):
    params, t, e, sim = pulse_run
    with pytest.raises(ShapeError, match="must agree"):
        dob_filter(params, t, sim.q[:, :4], e)
    with pytest.raises(DataError, match="runs of four"):
        measurement_covariance(np.full((10, 5), np.nan))


def test_observe_recording_with_the_filter_finds_the_wall_contact():
    from sensing.contact.detect import observe_recording
    from sensing.contact.scenario import (
        scenario_manifest,
        scenario_recording,
        simulate_scenario,
        wall_and_pulses,
    )
    from sensing.io.manifest_apply import apply_manifest
    from sensing.io.manifest_roles import Manifest

    params = arm_001()
    run = simulate_scenario(wall_and_pulses(params, duration_s=11.0, period_s=6.0, pulse_force=(0.5, 0.8), seed=3))
    rec = apply_manifest(scenario_recording(run, seed=3), Manifest.from_toml(scenario_manifest(params)))
    rep = observe_recording(params, rec, observer="dob-kf", calibration=(0.5, 5.0))
    assert rep.settings["observer"] == "dob-kf"
    t_ref = rep.t_ref_ns * 1e-9
    walls = [c for c in run.truth if c.kind == "wall" and c.end_s - c.start_s > 0.3]
    assert walls  # the scenario pushes the tip into the wall after the free 5 s
    for c in walls:
        hit = [e for e in rep.events if c.start_s - 0.05 <= e.start_s + t_ref <= c.end_s]
        # found within the contact, on the tip segment (the wall contact of this scenario)
        assert hit and hit[0].segment == c.segment, (c, rep.events)

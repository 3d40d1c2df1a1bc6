"""Spatial momentum observer, detection and isolation against the 3D simulator's known truth."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.contact.noise import calibrate_thresholds
from sensing.contact.spatial_isolation import (
    detect_spatial_contacts,
    event_spans,
    innovations,
    isolate_spatial,
    spatial_candidates,
    spatial_force_track,
)
from sensing.contact.spatial_observer import (
    SpatialMomentumObserver,
    mocap_noise_sd,
    smooth_states,
    smoothing_latency_s,
    spatial_terms,
)
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.params import arm_001
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import sopra_like
from sysid.simulate.spatial import KnownLoad, simulate_spatial

PARAMS = sopra_like(2)  # two-segment hanging trunk, 3 chambers a segment
MODEL = SpatialPCC(PARAMS)
GAIN = 30.0  # [1/s] observer gain
RATE = 200.0  # [Hz] output rate
FORCE = np.array([0.0, 0.3, -0.2])  # [N] pulse force, base frame
PULSE = (1.0, 2.0)  # [s] on, off
WINDOW = 0.08  # [s] centred smoothing window
FALSE_ALARM = 1e-3  # [1/s] wanted false events


def _pressure_steps(seed: int, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, t_end, 0.5)
    u = rng.uniform(0.0, 0.6, (t_u.size, PARAMS.n_actuators))  # [bar]
    u[0] = 0.0
    return t_u, u


def _pulse(segment: int, s: float, force: np.ndarray) -> KnownLoad:
    return KnownLoad(segment, s, np.array(PULSE), np.array([force, np.zeros(3)]))


@pytest.fixture(scope="module")
def free_run():
    t_u, u = _pressure_steps(1, 6.0)
    return t_u, u, simulate_spatial(PARAMS, t_u, u, 6.0, output_rate_hz=RATE)


@pytest.fixture(scope="module")
def pulse_run():
    return simulate_spatial(PARAMS, [0.0], np.zeros((1, 6)), 3.0, output_rate_hz=RATE, loads=[_pulse(1, 0.5, FORCE)])


def _noisy_states(sim, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    qn = sim.q + rng.normal(size=sim.q.shape) * mocap_noise_sd(PARAMS, 3e-4)  # 0.3 mm at the segment ends
    return smooth_states(sim.t, qn, window_s=WINDOW, causal=False)


def _observe(sim, seed: int, t_u, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual from noisy, smoothed states; the last half window (not yet smoothed online, where
    the centred fit turns one-sided) is left out."""
    qs, qds = _noisy_states(sim, seed)
    res = SpatialMomentumObserver(PARAMS, GAIN).run(sim.t, qs, qds, t_u, u)
    keep = sim.t.size - int(round(smoothing_latency_s(WINDOW, 1.0 / RATE, causal=False) * RATE))
    return res.t[:keep], qs[:keep], res.tau_ext[:keep]


@pytest.fixture(scope="module")
def thresholds():
    t_u, u = _pressure_steps(2, 6.0)
    sim = simulate_spatial(PARAMS, t_u, u, 6.0, output_rate_hz=RATE)
    t, _, tau = _observe(sim, 10, t_u, u)
    return calibrate_thresholds(t, tau, false_alarm_per_s=FALSE_ALARM)


def _lowpass_reference(t: np.ndarray, tau_on: np.ndarray, on: np.ndarray) -> np.ndarray:
    """Exact response of ``r' = K (tau - r)`` to a force held from each sample on (``on[k]``: the force
    acts over ``(t_k, t_{k+1})``), with ``J(q)^T f`` linear in time between samples."""
    ref = np.zeros_like(tau_on)
    for k in range(1, t.size):
        h = t[k] - t[k - 1]
        a = np.exp(-GAIN * h)
        u0, u1 = (tau_on[k - 1], tau_on[k]) if on[k - 1] else (0.0 * tau_on[k], 0.0 * tau_on[k])
        # particular solution of a ramp: r = u - slope / K
        ref[k] = a * ref[k - 1] + u1 - a * u0 - (1.0 - a) * (u1 - u0) / (GAIN * h)
    return ref


def test_terms_equal_the_model_matrices():
    rng = np.random.default_rng(0)
    q = rng.normal(scale=[3e-3, 3e-3, 2e-3] * 2, size=(5, 6))
    qd = rng.normal(scale=0.05, size=(5, 6))
    e = rng.uniform(0, 5e4, (5, 6))
    y, b = spatial_terms(MODEL, q, qd, e)
    c = MODEL.coriolis(q, qd)
    ctq = np.einsum("nab,na->nb", c, qd)  # C^T q' from the matrix
    ref_b = MODEL.actuation(q, e) + ctq - MODEL.gravity(q) - MODEL.stiffness_force(q)
    ref_y = MODEL.momentum(q, qd) + MODEL.damping_force(q)
    # the same closed forms contracted in another order: round-off of terms up to ~1e2 N
    np.testing.assert_allclose(b, ref_b, rtol=0, atol=1e-10)
    np.testing.assert_allclose(y, ref_y, rtol=0, atol=1e-12)
    # C^T q' = dT/dq (Lagrange): central differences of the kinetic energy, step 1e-6 m
    h = 1e-6
    for a in range(6):
        dq = np.zeros(6)
        dq[a] = h
        dt = (MODEL.energy(q + dq, qd)[0] - MODEL.energy(q - dq, qd)[0]) / (2 * h)
        np.testing.assert_allclose(ctq[:, a], dt, rtol=1e-6, atol=1e-10)  # O(h^2) truncation, 1e-16 / h round-off


def test_pulse_residual_is_the_low_passed_generalised_force(pulse_run):
    sim = pulse_run
    res = SpatialMomentumObserver(PARAMS, GAIN).run(sim.t, sim.q, sim.qd, [0.0], np.zeros((1, 6)))
    tau_on = np.einsum("nai,a->ni", MODEL.jacobian(sim.q, 1, 0.5), FORCE)  # J(q(t))^T f
    on = (sim.t >= PULSE[0]) & (sim.t < PULSE[1])
    ref = _lowpass_reference(sim.t, tau_on, on)
    err = np.abs(res.tau_ext - ref).max(axis=0)
    # The observer integrates beta by the trapezoidal rule: per step its average errs by
    # h^2 |beta''| / 12 and the low-pass (unit DC gain) passes at most that.  The record's second
    # differences give h^2 beta'' at the samples; 2x covers the peak between samples and the
    # reference's own linear interpolation of J^T f (of the same order).  The simulator's error
    # (rtol 1e-6) differenced over h adds < 1e-6 N.
    bound = 2.0 * np.abs(np.diff(res.beta, 2, axis=0)).max(axis=0) / 12.0 + 1e-6
    assert np.all(err <= bound), (err, bound)
    # and that bound is small against the signal at 200 Hz: < 0.5 % of the largest component (the
    # elongation coordinates' error comes from their 11-Hz ringing after the force step)
    assert err.max() <= 0.005 * np.abs(tau_on[on]).max()
    # the plateau reaches J^T f: 1 s is 30 time constants
    k = int(np.searchsorted(sim.t, PULSE[1])) - 1
    np.testing.assert_allclose(res.tau_ext[k], tau_on[k], rtol=0, atol=0.01 * float(np.abs(tau_on[k]).max()))


def test_online_steps_equal_the_batch_run(free_run):
    t_u, u, sim = free_run
    k_end = 140  # 0.7 s, two command changes
    obs = SpatialMomentumObserver(PARAMS, GAIN)
    batch = obs.run(sim.t[:k_end], sim.q[:k_end], sim.qd[:k_end], t_u, u)
    obs.reset(sim.t[0], sim.q[0], sim.qd[0], u0=u[0])
    out = [np.zeros(6)]
    j = 1
    for k in range(1, k_end):
        while j < t_u.size and t_u[j] <= sim.t[k]:
            obs.push_command(t_u[j], u[j])
            j += 1
        out.append(obs.step(sim.t[k], sim.q[k], sim.qd[k]))
    # the same recursion; efforts from two implementations of the exact double-pole update
    np.testing.assert_allclose(np.array(out), batch.tau_ext, rtol=0, atol=1e-9)
    np.testing.assert_allclose(obs.effort, batch.effort[-1], rtol=1e-12)
    # and the batch efforts are the simulator's, whose filter states are integrated to rtol 1e-6
    np.testing.assert_allclose(batch.effort, sim.effort[:k_end], rtol=1e-5, atol=1e-3)


def test_free_motion_conserves_energy_and_leaves_no_residual(free_run):
    t_u, u, sim = free_run
    res = SpatialMomentumObserver(PARAMS, GAIN).run(sim.t, sim.q, sim.qd, t_u, u)
    kin, el, grav = MODEL.energy(sim.q, sim.qd)
    energy = kin + el + grav
    power = np.einsum("na,na->n", sim.qd, MODEL.actuation(sim.q, sim.effort) - MODEL.damping_force(sim.qd))
    dt = np.diff(sim.t)
    work = np.r_[0.0, np.cumsum(0.5 * (power[1:] + power[:-1]) * dt)]
    injected = float(np.sum(0.5 * (np.abs(power[1:]) + np.abs(power[:-1])) * dt))
    # power balance dE/dt = q'^T (A - D q'): trapezoidal error O(h^2) of a 6 s record
    assert np.abs(energy - energy[0] - work).max() <= 0.02 * injected
    # the observer attributes (almost) no work to an external agent
    ext_work = float(np.sum(0.5 * (np.einsum("na,na->n", res.tau_ext, sim.qd)[1:]
                                   + np.einsum("na,na->n", res.tau_ext, sim.qd)[:-1]) * dt))
    assert abs(ext_work) <= 0.02 * injected
    # and its residual stays far below the pulse's generalised force (discretisation error only;
    # the bound of the pulse test, h^2 |beta''| / 6, is met here as well)
    bound = 2.0 * np.abs(np.diff(res.beta, 2, axis=0)).max(axis=0) / 12.0 + 1e-6
    assert np.all(np.abs(res.tau_ext).max(axis=0) <= bound)


def test_pulse_is_detected_isolated_and_its_plateau_estimated(pulse_run, thresholds):
    t, qs, tau = _observe(pulse_run, 11, [0.0], np.zeros((1, 6)))
    events = detect_spatial_contacts(PARAMS, t, qs, tau, thresholds, gain=GAIN)
    assert len(events) == 1
    ev = events[0]
    lat = smoothing_latency_s(WINDOW, 1.0 / RATE, causal=False)
    assert PULSE[0] < ev.start_s < PULSE[0] + 0.1  # detected within 3 time constants of the onset
    assert PULSE[1] < ev.end_s < PULSE[1] + 0.3 and lat < 0.05
    assert ev.segment == 1 and ev.isolation == "decided" and ev.runner_up_segment == 0
    assert ev.arc_range[0] <= 0.5 <= ev.arc_range[1]
    # The plateau is the median of ~200 samples whose noise is correlated over a = N / mean_count
    # samples: its standard error per observable direction is se = 1.25 sd sqrt(a / N) (1.25: the
    # median's efficiency).  The pooled noise model understates the weakest direction's correlation
    # (over 5 noise seeds its error reached 3.7 se), so the tolerance is 5 se, plus 5 mN for the
    # observer's discretisation error (the pulse test's bound, a few mN on these coordinates).
    noise = thresholds.noise
    a = noise.count / noise.mean_count
    err = np.asarray(ev.plateau_force_N) - FORCE
    for direction, sd in zip(ev.observable_directions, ev.force_sd_N):
        se = 1.25 * sd * np.sqrt(a / ev.n_samples)
        assert abs(float(np.dot(err, direction))) <= 5.0 * se + 0.005, (direction, err, se)
    assert len(ev.null_directions) == 0  # at this pose every direction is seen
    assert np.isfinite(ev.condition) and ev.condition > 1.0


def test_a_contact_on_the_first_segment_is_not_decided_on_the_second(thresholds):
    sim = simulate_spatial(PARAMS, [0.0], np.zeros((1, 6)), 3.0, output_rate_hz=RATE,
                           loads=[_pulse(0, 0.5, 5.0 * FORCE)])
    t, qs, tau = _observe(sim, 12, [0.0], np.zeros((1, 6)))
    events = detect_spatial_contacts(PARAMS, t, qs, tau, thresholds, gain=GAIN)
    assert len(events) == 1
    ev = events[0]
    # A 3D force on segment 0 sets its three residual components freely, and so does a smaller one
    # just past the joint on segment 1, whose own components it barely moves (lever s^2 L / 2d):
    # only segment 1's noise-level residual tells them apart.  The isolation must then either be
    # right or say it cannot decide, with the true segment as the runner-up.
    assert ev.segment == 0 or (ev.isolation == "undecidable" and ev.runner_up_segment == 0)


def test_free_motion_under_pressure_steps_raises_no_event(free_run, thresholds):
    t_u, u, sim = free_run  # other pressure steps and noise than the calibration's
    t, qs, tau = _observe(sim, 13, t_u, u)
    assert thresholds.armed
    # 6 s at 1e-3 false events per second: 0.6 % expected, seed fixed
    assert detect_spatial_contacts(PARAMS, t, qs, tau, thresholds, gain=GAIN) == []


def test_the_backbone_direction_is_the_null_direction_of_a_straight_arm():
    q = np.zeros((1, 6))
    jac = MODEL.jacobian(q, 1, 1.0)[0]
    sv = np.linalg.svd(jac, compute_uv=False)
    # straight arm: a tip force along the backbone (+x) only stretches the segments (dL columns = 1
    # each: sqrt(2)), sideways it bends them with the lever L/(2d) and more
    np.testing.assert_allclose(sv[-1], np.sqrt(2.0), rtol=1e-12)
    assert sv[1] > 4.0 * sv[-1]
    x = np.einsum("ai,a->i", jac, np.array([0.5, 0.2, -0.1]))[None]
    ft = spatial_force_track(PARAMS, q, x, np.eye(6), 1, 1.0, rcond=0.2)
    assert ft.observable[0].tolist() == [True, True, False]
    np.testing.assert_allclose(np.abs(ft.directions[0, 2]), [1.0, 0.0, 0.0], atol=1e-12)  # the null direction: +-x
    np.testing.assert_allclose(ft.force[0], [0.0, 0.2, -0.1], atol=1e-12)  # the seen part exactly, the axial one 0
    ft_all = spatial_force_track(PARAMS, q, x, np.eye(6), 1, 1.0, rcond=0.01)
    np.testing.assert_allclose(ft_all.force[0], [0.5, 0.2, -0.1], atol=1e-12)  # all directions kept: exact
    np.testing.assert_allclose(ft.condition[0], sv[0] / sv[-1], rtol=1e-12)


def test_isolation_tells_the_segments_apart_and_gives_up_where_it_cannot():
    rng = np.random.default_rng(3)
    q = np.zeros((40, 6))
    chol = np.diag([0.2, 0.2, 0.05, 0.07, 0.07, 0.05])
    cands = spatial_candidates(PARAMS, 4)
    tau = np.einsum("ai,a->i", MODEL.jacobian(q[0], 1, 0.75), FORCE)
    x = tau + (chol @ rng.normal(size=(6, 40))).T  # white noise: the innovations are the samples
    iso = isolate_spatial(PARAMS, q, x, chol, 1.0, cands)
    assert cands[iso.best].tolist() == [1.0, 0.75] and iso.decided and cands[iso.runner_up, 0] == 0
    assert 0.5 < iso.misfit_per_dof < 1.6  # chi-square / dof of 40 x 3 dof: 1 +- 0.13 (sd)
    weak = 1e-3 * tau + (chol @ rng.normal(size=(6, 40))).T  # a force buried in the noise
    assert not isolate_spatial(PARAMS, q, weak, chol, 1.0, cands).decided


def test_event_spans_follow_the_hysteresis():
    t = np.arange(100) * 0.01
    d = np.zeros(100)
    d[20:30] = 10.0  # above on
    d[30:32] = 1.0  # a dip below off shorter than the hold (3 samples) ...
    d[32:40] = 5.0  # ... between on and off: the event goes on
    d[60] = 10.0  # a one-sample event, then quiet
    d[95:] = 10.0  # open at the end
    spans = event_spans(t, d, on=8.0, off=2.0, hold_s=0.03, skip_s=0.0)
    assert spans == [(20, 40), (60, 61), (95, 100)]
    assert event_spans(t, d, on=8.0, off=2.0, hold_s=0.03, skip_s=0.5) == [(60, 61), (95, 100)]
    e = innovations(np.arange(5.0)[:, None], np.array([1.0]))
    np.testing.assert_allclose(e[:, 0], [0.0, 1.0, 1.0, 1.0, 1.0])  # first differences of a ramp


def test_smoothing_recovers_a_quadratic_and_its_rate():
    t = np.arange(200) * 0.005
    q = np.stack([0.3 * t ** 2 - t, 2.0 * t], axis=1)
    for causal in (True, False):
        qs, qds = smooth_states(t, q, window_s=0.05, causal=causal)
        sl = slice(20, 180)  # causal fits start from a held first value
        # quadratic fits are exact for quadratics: round-off only
        np.testing.assert_allclose(qs[sl], q[sl], atol=1e-10)
        np.testing.assert_allclose(qds[sl, 0], 0.6 * t[sl] - 1.0, atol=1e-8)
    assert smoothing_latency_s(0.05, 0.005, causal=False) == pytest.approx(0.025)


def test_bad_input_is_refused_with_a_fix():
    with pytest.raises(ParameterError, match="SpatialArmParams"):
        SpatialMomentumObserver(arm_001())
    obs = SpatialMomentumObserver(PARAMS)
    with pytest.raises(ShapeError, match=r"\(N, 6\)"):
        obs.run(np.arange(3.0), np.zeros((3, 5)), np.zeros((3, 5)), effort=np.zeros((3, 6)))
    with pytest.raises(DataError, match="commands"):
        obs.run(np.arange(3.0), np.zeros((3, 6)), np.zeros((3, 6)))
    with pytest.raises(DataError, match="reset"):
        obs.step(0.1, np.zeros(6), np.zeros(6))
    with pytest.raises(ParameterError, match="gain"):
        SpatialMomentumObserver(PARAMS, gain=-1.0)
    with pytest.raises(DataError, match="evenly"):
        smooth_states(np.r_[0.0, 0.1, 0.3, 0.4, 0.5], np.zeros((5, 1)), window_s=0.2)

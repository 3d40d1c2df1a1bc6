"""Thresholds, isolation, force estimation and events; acceptance on fitted parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from scipy.stats import norm

from sensing.contact.detect import (
    Thresholds,
    calibrate_thresholds,
    detect_events,
    estimate_force,
    estimate_forces,
    events_json,
    events_table,
    false_alarm_rate,
    observe_recording,
)
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError
from sysid.model.params import Actuation, ArmParams, arm_001
from sysid.model.planar import PlanarPCC


# ------------------------------------------------------------------------------------------- thresholds
def test_max_thresholds_are_margin_times_the_largest_deviation():
    rng = np.random.default_rng(0)
    t = np.arange(2000) * 0.005
    r = rng.normal(scale=[1e-3, 2e-3, 3e-3], size=(2000, 3)) + [0.01, 0.0, -0.02]
    thr = calibrate_thresholds(t, r, method="max", margin=1.5, skip_s=0.0)
    np.testing.assert_allclose(thr.offset, r.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(thr.values, 1.5 * np.abs(r - r.mean(axis=0)).max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(thr.spread, r.std(axis=0, ddof=1), rtol=1e-12)
    frac, per_s = false_alarm_rate(t, r, thr)
    assert frac == 0.0 and per_s == 0.0  # margin > 1: the calibration data raise no alarm


def test_gaussian_thresholds_meet_their_false_alarm_rate_on_white_noise():
    rng = np.random.default_rng(1)
    dt = 0.01
    rate = 2.0  # [1/s] wanted: per-sample p = 2 * 0.01 / 4 = 5e-3 per segment
    t = np.arange(200_000) * dt
    r = rng.normal(size=(t.size, 4))
    thr = calibrate_thresholds(t, r, method="gaussian", false_alarm_per_s=rate, skip_s=0.0)
    np.testing.assert_allclose(thr.values, norm.isf(rate * dt / 4 / 2) * r.std(axis=0, ddof=1), rtol=1e-12)
    fresh = rng.normal(size=r.shape)
    frac, _ = false_alarm_rate(t, fresh, thr)
    # any of 4 independent segments: 1 - (1 - p)^4 = 0.01995; binomial sd over 2e5 samples 3e-4,
    # plus the spread of the estimated thresholds (sd of s ~ 0.16 %, moving p by ~1.5 %): 5 sd
    expected = 1 - (1 - rate * dt / 4) ** 4
    assert frac == pytest.approx(expected, abs=5 * math.sqrt(expected / t.size) + 0.03 * expected)


def test_thresholds_round_trip_and_validate():
    thr = Thresholds(values=[1.0, 2.0], offset=[0.1, -0.1], spread=[0.2, 0.3], method="max", margin=1.5,
                     false_alarm_per_s=float("nan"), calibration_s=10.0, n_samples=1000)
    back = Thresholds.from_dict(thr.to_dict())
    for name in ("values", "offset", "spread"):
        np.testing.assert_array_equal(getattr(back, name), getattr(thr, name))
    assert back.method == "max" and back.margin == 1.5 and math.isnan(back.false_alarm_per_s)
    with pytest.raises(FileFormatError, match="values_Nm"):
        Thresholds.from_dict({"method": "max"})
    with pytest.raises(ParameterError, match="> 0"):
        Thresholds(values=[0.0], offset=[0.0], spread=[1.0], method="max", margin=1.5,
                   false_alarm_per_s=1.0, calibration_s=1.0, n_samples=1)
    t = np.arange(100) * 0.01
    with pytest.raises(ParameterError, match="margin"):
        calibrate_thresholds(t, np.zeros((100, 2)), method="max", margin=1.0)
    with pytest.raises(ParameterError, match="method"):
        calibrate_thresholds(t, np.zeros((100, 2)), method="median")
    with pytest.raises(DataError, match="longer contact-free"):
        calibrate_thresholds(t[:20], np.zeros((20, 2)), skip_s=0.15)
    with pytest.raises(ShapeError, match="tau_free"):
        calibrate_thresholds(t, np.zeros((99, 2)))


# ------------------------------------------------------------------------------------------- forces
MODEL = PlanarPCC(arm_001())
Q_BENT = np.array([0.5, 0.6, 0.7, 0.5, 0.6])


def test_force_from_its_generalised_torque_is_recovered():
    f = np.array([0.13, -0.27])
    for seg in (1, 2, 3, 4):
        tau = MODEL.external_torque(Q_BENT, f, seg, 0.063)  # J^T f: the model's own mapping
        f_hat, s, cond = estimate_force(MODEL, Q_BENT, tau, seg, rcond=1e-6)
        np.testing.assert_allclose(f_hat, f, rtol=0, atol=1e-10 * cond)  # exact up to cond x eps
        assert s == 0.063 and 1 < cond < math.inf
    # a contact on the first segment: only the moment is determined (rank 1, minimum norm)
    tau0 = MODEL.external_torque(Q_BENT, f, 0, 0.063)
    f0, _, cond0 = estimate_force(MODEL, Q_BENT, tau0, 0)
    assert cond0 == math.inf
    np.testing.assert_allclose(MODEL.external_torque(Q_BENT, f0, 0, 0.063), tau0, rtol=1e-10)
    jac = MODEL.jacobian(Q_BENT, 0, 0.063)[:, 0]
    cross = f0[0] * jac[1] - f0[1] * jac[0]
    assert abs(cross) < 1e-12 * np.linalg.norm(f0) * np.linalg.norm(jac)  # f0 along J's only column


def test_truncation_keeps_the_observable_force_component():
    q = np.full(5, 0.1)  # nearly straight: pushing towards the base barely bends the arm
    jac = MODEL.jacobian(q, 2, 0.063)
    u, sv, _ = np.linalg.svd(jac)
    assert sv[0] / sv[1] > 1 / 0.05  # the default cut applies here
    f = 0.3 * u[:, 0] + 0.1 * u[:, 1]
    tau = jac.T @ f
    f_hat, _, cond = estimate_force(MODEL, q, tau, 2)
    np.testing.assert_allclose(f_hat, 0.3 * u[:, 0], rtol=0, atol=1e-12)  # the weak part dropped
    f_all, _, _ = estimate_force(MODEL, q, tau, 2, rcond=1e-9)
    np.testing.assert_allclose(f_all, f, rtol=0, atol=1e-10 * cond)
    # the batch form gives the same numbers
    fb, cb = estimate_forces(MODEL, np.stack([q, Q_BENT]), np.stack([tau, tau]), 2, 0.063)
    np.testing.assert_allclose(fb[0], f_hat, rtol=0, atol=1e-13)
    assert cb[0] == pytest.approx(cond, rel=1e-10)


def test_contact_point_search_finds_the_arc_length():
    f = np.array([0.2, 0.1])
    tau = MODEL.external_torque(Q_BENT, f, 3, 0.0315)
    f_hat, s, _ = estimate_force(MODEL, Q_BENT, tau, 3, search=8, rcond=1e-9)
    assert s == pytest.approx(0.0315, abs=1e-12)  # 0.063 / 8 * 4 is on the search grid
    np.testing.assert_allclose(f_hat, f, rtol=1e-8)


# ------------------------------------------------------------------------------------------- events
NOISE = 2e-4  # [N m] white noise on the synthetic residual


def synthetic_residual(seed: int = 2):
    """tau = lowpass(J^T f(t)) + white noise, with known pulses on segments 1..4 (the truth)."""
    rng = np.random.default_rng(seed)
    dt = 0.005
    t = np.arange(0, 12.0, dt)
    q = np.tile(Q_BENT, (t.size, 1)) + 0.05 * np.sin(np.outer(t, [0.5, 0.7, 0.9, 1.1, 1.3]))
    pulses = [(1, 1.0, 1.8, (0.05, -0.4)), (2, 3.0, 3.6, (-0.1, 0.35)), (3, 5.0, 5.9, (0.2, 0.3)),
              (4, 7.0, 7.5, (-0.3, -0.2)), (4, 9.0, 10.0, (0.25, -0.25))]
    tau = np.zeros_like(q)
    for seg, a, b, f in pulses:
        on = (t >= a) & (t < b)
        tau[on] += MODEL.external_torque(q[on], np.array(f), seg, 0.063)
    sys = signal.StateSpace([[-40.0]], [[40.0]], [[1.0]], [[0.0]])
    tau_lp = np.stack([signal.lsim(sys, tau[:, i], t, interp=False)[1] for i in range(5)], axis=1)
    noise = rng.normal(scale=NOISE, size=tau.shape)
    return t, q, tau_lp + noise, noise, pulses


def test_events_have_the_true_times_segments_and_forces():
    t, q, tau, noise, pulses = synthetic_residual()
    thr = calibrate_thresholds(t, noise, method="max")  # free motion: the noise alone (the per-segment rule)
    events = detect_events(t, q, tau, thr, arm_001())
    assert len(events) == len(pulses)
    for e, (seg, a, b, f) in zip(events, pulses):
        assert e.segment == seg
        # onset: the low-pass (40 1/s) crosses a threshold of ~5 noise sd within a few samples
        assert a <= e.start_s <= a + 0.03
        # the end: the residual decays (40 1/s) from its peak ratio to the release level 0.5 (about
        # 3.4 noise sd); a few samples of noise above that level may hold it a little longer
        assert b <= e.end_s <= b + math.log(e.peak_ratio / 0.5) / 40.0 + 0.03
        # the estimate keeps the force's observable part: its projection on the singular
        # directions of J_c with sv >= 0.05 sv_max (all of it where cond(J_c) <= 20)
        k = int(round(e.peak_time_s / 0.005))
        u, sv, _ = np.linalg.svd(MODEL.jacobian(q[k], seg, 0.063))
        keep = u[:, sv >= 0.05 * sv[0]]
        f_obs = keep @ (keep.T @ np.asarray(f))
        # the peak force averages 0.1 s = 20 samples of white noise through pinv(J_c^T), whose
        # gain is 1 / (smallest kept singular value): 4 sd of that, plus 2 % for q moving
        bound = 4 * NOISE / math.sqrt(20) / sv[sv >= 0.05 * sv[0]].min() + 0.02 * np.linalg.norm(f)
        assert np.linalg.norm(np.subtract(e.peak_force_N, f_obs)) < bound
        assert bound < 0.15 * np.linalg.norm(f)  # and the check is not vacuous
        assert e.condition == pytest.approx(sv[0] / sv[1], rel=0.2)  # at the peak, q moves slowly
        np.testing.assert_allclose(e.point_m, MODEL.point(q[k], seg, 0.063), atol=1e-12)
    rows = events_table(events)
    assert [r["segment"] for r in rows] == [p[0] + 1 for p in pulses]  # 1-based for users
    assert '"events"' in events_json(events, thr)


def test_threshold_rule_alone_and_the_fit_refinement():
    # a force at segment 4's end shows weakest on segment 4 itself; the deepest-threshold rule
    # may stop short, the fit comparison must not pick a segment shallower than the truth
    t, q, tau, noise, pulses = synthetic_residual(seed=3)
    thr = calibrate_thresholds(t, noise, method="max")
    plain = detect_events(t, q, tau, thr, arm_001(), refine_segment=False)
    refined = detect_events(t, q, tau, thr, arm_001())
    for p, r, (seg, *_) in zip(plain, refined, pulses):
        assert p.segment == p.segment_by_threshold <= seg  # residuals beyond the contact are noise
        assert r.segment == seg


def test_detect_events_checks_its_inputs():
    t, q, tau, noise, _ = synthetic_residual()
    thr = calibrate_thresholds(t, noise, method="max")
    with pytest.raises(ShapeError, match="must agree"):
        detect_events(t[:-1], q, tau, thr, arm_001())
    three = calibrate_thresholds(t, noise[:, :3], method="max")
    with pytest.raises(ShapeError, match="calibrated for this arm"):
        detect_events(t, q, tau, three, arm_001())
    with pytest.raises(ParameterError, match="release"):
        detect_events(t, q, tau, thr, arm_001(), release=1.5)


def test_start_up_transient_and_short_blips_are_not_events():
    t, q, _, noise, _ = synthetic_residual()
    thr = calibrate_thresholds(t, noise, method="max")
    tau = noise.copy()
    tau[:10, 0] += 1.0  # the first 50 ms: inside skip_s
    tau[1000:1003, 1] += 1.0  # 15 ms: shorter than min_duration_s
    assert detect_events(t, q, tau, thr, arm_001()) == []


# ------------------------------------------------------------------------------------------- recordings
def test_recording_errors_name_the_problem():
    from sensing.io.recording import Channel, Recording

    t_ns = np.arange(300) * 10_000_000
    rng = np.random.default_rng(4)
    q = Channel(t_ns, rng.normal(scale=1e-3, size=(300, 5)), unit="rad", fields=tuple(f"q{i}" for i in range(5)))
    cmd = Channel(t_ns, np.zeros((300, 1)), unit="tick", kind="command")
    no_cmd = Recording({"q": q})
    with pytest.raises(DataError, match="no actuator commands"):
        observe_recording(arm_001(), no_cmd, configuration="q", calibration=(0.0, 1.0))
    three = ArmParams(n_segments=3, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1,
                      actuation=Actuation(kind="segment_torque", gain=[1e-4] * 3, gamma=[0.1] * 3))
    rec = Recording({"q": q, **{f"command/{j}": cmd for j in range(3)}})
    with pytest.raises(ShapeError, match="params describe 3 segments"):
        observe_recording(three, rec, configuration="q", calibration=(0.0, 1.0))
    rec5 = Recording({"q": q, **{f"command/{j}": cmd for j in range(5)}})
    with pytest.raises(ShapeError, match="5 command columns but the params describe 3"):
        observe_recording(three, rec5, configuration="q", calibration=(0.0, 1.0))
    with pytest.raises(FileFormatError, match="no such params file"):
        observe_recording("missing/params.toml", rec5, configuration="q", calibration=(0.0, 1.0))
    with pytest.raises(ParameterError, match="no thresholds"):
        observe_recording(arm_001(), rec5, configuration="q")


# ------------------------------------------------------------------------------------------- acceptance
SIGMA_Q = 5e-4  # [rad] curvature noise per sample
RATE_HZ = 200.0  # [Hz] configuration rate
GAIN = 30.0  # [1/s] observer gain


def _truth_arm():
    base = arm_001()
    return base.replace(stiffness=0.56 * np.array([1.06, 0.95, 1.03, 0.97, 1.0]),
                        damping=0.1066 * np.array([0.95, 1.05, 1.0, 1.02, 0.97]))


def _measure(sim, rng, rate_hz=None, sigma=None):
    """Configuration samples at ``rate_hz`` with white noise of ``sigma`` [rad] (module settings)."""
    rate_hz = RATE_HZ if rate_hz is None else rate_hz
    sigma = SIGMA_Q if sigma is None else sigma
    step = int(round(1.0 / (rate_hz * float(np.median(np.diff(sim.t))))))
    idx = np.arange(0, sim.t.size, step)
    return sim.t[idx], sim.q[idx] + rng.normal(scale=sigma, size=sim.q[idx].shape)


@pytest.fixture(scope="module")
def fitted():
    """The arm identified by ArmIdentifier from noisy simulated step tests and one known load."""
    from sysid.identify.arm import ArmIdentifier
    from sysid.identify.experiment import Experiment
    from sysid.simulate.contact import PointForcePulse
    from sysid.simulate.integrator import simulate, step_commands

    truth = _truth_arm()
    rng = np.random.default_rng(10)
    exps, cmds = [], []
    for amp in (300.0, 600.0, 900.0):  # 001's step heights [ticks]
        t_u, u = step_commands(amp, 0.5, 4.0)
        sim = simulate(truth, t_u, u)
        t, q = _measure(sim, rng, 100.0, 1.5e-3)
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q, command_unit="tick",
                               name=f"step {amp:g}"))
        cmds.append((t_u, u))
    # a known tip load (0.3 N) fixes the absolute scale that step responses leave open
    t_u, u = step_commands(0.0, 0.5, 4.0)
    sim = simulate(truth, t_u, u, external=[PointForcePulse(4, 0.063, 0.5, math.inf, (0.0, 0.3))])
    t, q = _measure(sim, rng, 100.0, 1.5e-3)
    f = np.where((t >= 0.5)[:, None], [0.0, 0.3], 0.0)
    exps.append(Experiment(t=t, u=np.zeros((t.size, 5)), q=q, command_unit="tick", name="tip load",
                           f_ext=f, f_ext_point=(4, 0.063)))
    cmds.append((t_u, u))
    guess = arm_001().replace(stiffness=1.0, damping=0.2, actuation_gain=[1e-3] * 5, actuation_gamma=[0.2] * 5)
    ident = ArmIdentifier(guess, refine=False, share_stiffness=False, share_damping=False)
    return truth, ident.fit(exps, commands=cmds).params_


def _observe(params, sim, t_u, u, rng):
    from sensing.contact.observer import MomentumObserver
    from sensing.mocap.estimate import kalman_states

    t, q_meas = _measure(sim, rng)
    est = kalman_states(t, q_meas, smooth=False)  # causal: what an online observer has
    res = MomentumObserver(params, gain=GAIN).run(t, est.q, est.qd, t_u, u)
    return t, est.q, res.tau_ext


def acceptance_figures(truth, params, seed: int = 20, duration_s: float = 25.0) -> dict:
    """The acceptance run: a wall-and-pulses scenario observed through a causal state estimate,
    thresholds from its own contact-free lead-in (5 s, as ``softarm observe --free 0:5``), events
    against its truth; false events are those away from every true contact."""
    from sensing.contact.scenario import simulate_scenario, wall_and_pulses

    rng = np.random.default_rng(seed)
    run = simulate_scenario(wall_and_pulses(truth, duration_s=duration_s, seed=seed + 3))
    sc = run.scenario
    t, q, tau = _observe(params, run.sim, sc.t_u, sc.u, rng)
    thr = calibrate_thresholds(t[t < 5.0], tau[t < 5.0])
    events = detect_events(t, q, tau, thr, params)
    lp = signal.StateSpace([[-GAIN]], [[GAIN]], [[1.0]], [[0.0]])
    rows = []
    for c in run.truth:
        match = [e for e in events if e.start_s <= c.end_s + 0.1 and e.end_s >= c.start_s - 0.05]
        if not match:
            rows.append({"kind": c.kind, "found": False})
            continue
        e = match[0]
        # the true force through the observer's bandwidth (the residual is that low-pass), averaged as
        # the estimate is: over the event for the plateau
        f_true = run.sim.contact_force[:, c.contact]
        f_lp = np.stack([signal.lsim(lp, f_true[:, i], run.sim.t, interp=False)[1] for i in range(2)], axis=1)
        ref = f_lp[(run.sim.t >= e.start_s) & (run.sim.t <= e.end_s)].mean(axis=0)
        d = np.array(e.observable_directions)
        err = np.linalg.norm(d @ (np.subtract(e.mean_force_N, ref))) / np.linalg.norm(d @ ref)
        rows.append({"kind": c.kind, "found": True, "right": e.segment == c.segment, "isolation": e.isolation,
                     "pair": {e.segment, e.runner_up_segment, e.second_segment}, "segment": c.segment,
                     "delay": e.start_s - c.start_s, "err": err})
    unmatched = [e for e in events if not any(e.start_s <= c.end_s + 0.1 and e.end_s >= c.start_s - 0.05
                                              for c in run.truth)]
    return {"n_true": len(run.truth), "rows": rows, "unmatched": unmatched, "thresholds": thr}


@pytest.mark.slow
def test_acceptance_on_fitted_parameters(fitted):
    truth, params = fitted
    assert not np.allclose(params.stiffness, truth.stiffness, rtol=1e-6, atol=0)  # fitted, not the truth
    fig = acceptance_figures(truth, params)
    rows, n_true = fig["rows"], fig["n_true"]
    assert n_true >= 8
    assert all(r["found"] for r in rows)
    decided = [r for r in rows if r["isolation"] != "undecidable"]
    assert len(decided) >= n_true // 2
    assert sum(r["right"] for r in decided) >= 0.9 * len(decided)  # segment right in >= 90 % of decidable events
    # the scenario pushes at segment ends, the joints: an undecidable event names the joint's two segments
    assert all(r["segment"] in r["pair"] for r in rows if r["isolation"] == "undecidable")
    delays = [r["delay"] for r in rows]
    assert max(delays) <= 0.080  # q at 200 Hz with 5e-4 rad noise through a causal Kalman filter
    assert min(delays) >= -1e-9  # a causal observer cannot see a contact before it happens
    assert np.median([r["err"] for r in decided if r["right"]]) <= 0.20
    # no false event away from the contacts (the scenario's free motion between them included)
    assert not fig["unmatched"], [(e.start_s, e.duration_s, e.segment, e.peak_ratio) for e in fig["unmatched"]]

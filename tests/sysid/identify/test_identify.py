"""Grid-search identification against synthetic truth from the simulator, and the exact grid algebra."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls

from sysid.errors import NotIdentifiableError, ParameterError
from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.output_error import rest_state
from sysid.identify.regression import (
    EquationFilter,
    GridProblem,
    PositiveLS,
    SavitzkyGolay,
    ScaleReference,
    build_regressor,
    prepare,
)
from sysid.identify.validation import validate
from sysid.model.params import arm_001, arm_002
from sysid.simulate.integrator import random_steps, simulate, step_commands

NOISE = 0.005  # [rad] mocap-like noise on q (001's motion capture)


def steps_001(truth, amps=(300.0, 600.0, 900.0), seed=0, noise=NOISE, duration=4.0, exact=False):
    """001's identification protocol: all-actuator steps, commands at 66.7 Hz, q at 100 Hz."""
    rng = np.random.default_rng(seed)
    exps, cmds = [], []
    for amp in amps:
        t_u, u = step_commands(amp, t_step=0.3, duration=duration, rate_hz=66.7, m=truth.n_actuators)
        t = np.arange(0.0, duration + 1e-9, 0.01)
        r = simulate(truth, t_u, u, t_out=t, rtol=1e-9, atol=1e-11)
        held = u[np.searchsorted(t_u, t, side="right") - 1]
        q = r.q + rng.normal(scale=noise, size=r.q.shape)
        exps.append(Experiment(t=t, u=held, q=q, qd=r.qd if exact else None, qdd=r.qdd if exact else None,
                               name=f"step_{amp:.0f}"))
        cmds.append((t_u, u))
    return exps, cmds


def regressor_for(truth, exps, cmds, gammas, taus, **kw):
    prep = prepare(exps, SavitzkyGolay(), cmds)
    return build_regressor(truth, prep, gammas, taus, share_stiffness=kw.pop("share_stiffness", True),
                           share_damping=kw.pop("share_damping", True),
                           identify_masses=kw.pop("identify_masses", False), **kw)


# --------------------------------------------------------------------------- exact grid algebra
@pytest.fixture(scope="module")
def data_small():
    truth = arm_001()
    exps, cmds = steps_001(truth, amps=(300.0, 900.0), duration=2.5, seed=11)
    return truth, exps, cmds


@pytest.mark.parametrize(
    "case",
    [
        {"taus": [0.0]},
        {"taus": [0.0, 0.02, 0.04]},
        {"taus": [0.0, 0.03], "share_dead_time": False},
        {"taus": [0.0, 0.03], "share_gamma": True},
        {"taus": [0.0], "gain_reference": (2, 2e-4)},
        {"taus": [0.0, 0.03], "share_dead_time": False, "gain_reference": (0, 1.6e-4)},
        {"taus": [0.0], "per_segment": True},
        {"taus": [0.0], "scale_reference": ScaleReference("stiffness", 0.56)},
    ],
)
def test_grid_cost_equals_direct_lstsq(data_small, case):
    truth, exps, cmds = data_small
    g = np.tile(np.linspace(0.04, 0.32, 6), (5, 1))
    per = case.get("per_segment", False)
    reg = regressor_for(truth, exps, cmds, g, np.array(case["taus"]), share_stiffness=not per,
                        share_damping=not per, scale_reference=case.get("scale_reference"))
    pb = GridProblem(reg, share_gamma=case.get("share_gamma", False),
                     share_dead_time=case.get("share_dead_time", True), gain_reference=case.get("gain_reference"))
    cost, deficient = pb.costs()
    assert cost.shape == pb.shape and not deficient.any()
    rng = np.random.default_rng(5)
    for flat in rng.integers(0, cost.size, 25):
        a, b = pb.decode(int(flat))
        assert pb.encode(a, b) == flat
        direct = pb.direct_cost(a, b)  # numpy.linalg.lstsq on the explicitly assembled regressor
        # the grid value is the same least-squares residual computed through Schur complements;
        # both are backward stable, the residual is ~25 % of |y|^2: agreement to ~1e-13
        assert cost.ravel()[flat] == pytest.approx(direct, rel=1e-9)


def test_equation_error_exact_for_exact_data():
    """With noise-free q and q' (simulator truth) the filtered equations hold: LS returns the truth."""
    truth = arm_001()
    exps, cmds = steps_001(truth, noise=0.0, exact=True, amps=(300.0, 900.0), duration=2.0)
    est = ArmIdentifier(truth, gamma_grid=[0.1, 0.25], refine=False).fit(exps, commands=cmds)
    p = est.equation_error_params_
    # left: the FOH discretisation of the filters (q between 10 ms samples taken as linear), ~1e-5
    assert p.stiffness[0] == pytest.approx(0.56, rel=1e-4)
    assert p.damping[0] == pytest.approx(0.1066, rel=1e-4)
    np.testing.assert_allclose(p.actuation.gain, truth.actuation.gain, rtol=1e-4)
    np.testing.assert_array_equal(p.actuation.gamma, truth.actuation.gamma)  # the true grid point wins


def test_positive_ls_matches_scipy_nnls():
    rng = np.random.default_rng(2)
    phi = rng.normal(size=(200, 6)) * np.array([1.0, 10.0, 0.1, 1.0, 3.0, 1e-3])
    y = phi @ np.array([1.0, -0.5, 2.0, -1.0, 0.3, 50.0]) + rng.normal(scale=0.1, size=200)
    th, cost = PositiveLS(6).solve(phi, y)
    ref, rnorm = nnls(phi, y)  # active-set NNLS, an independent algorithm
    # interior-point (CLARABEL) vs active set: equal optimum to the solver tolerance (~1e-8)
    assert cost == pytest.approx(rnorm**2, rel=1e-6)
    np.testing.assert_allclose(th, ref, atol=1e-5 * np.max(np.abs(ref)))


def test_selection_honours_positivity():
    """A dead actuator (true gain 0) must come out with a gain >= 0, at the best constrained grid point."""
    truth = arm_001().replace(actuation_gain=[1.6e-4, 2.4e-4, 0.0, 2.5e-4, 2.3e-4])
    exps, cmds = steps_001(truth, amps=(300.0, 900.0), duration=2.5, seed=4)
    g = np.array([0.05, 0.1, 0.2, 0.3])
    est = ArmIdentifier(truth, gamma_grid=g, refine=False, n_refine=1).fit(exps, commands=cmds)
    assert np.all(est.equation_error_params_.actuation.gain >= 0)
    # independent check: scipy nnls at every grid point; the selected point has the smallest cost
    reg = regressor_for(truth, exps, cmds, np.tile(g, (5, 1)), np.array([0.0]))
    pb = GridProblem(reg)
    best = np.inf
    for flat in range(pb.size):
        phi, y, _ = pb.design(*pb.decode(flat))
        best = min(best, nnls(phi, y)[1] ** 2)
    # CLARABEL's optimum vs scipy's NNLS: same minimum to the solver tolerance
    assert est.grid_point_["cost"] == pytest.approx(best, rel=1e-6)


# --------------------------------------------------------------------------- refusals
def test_zero_commands_not_identifiable():
    truth = arm_001()
    t = np.arange(0.0, 2.0, 0.01)
    q = np.random.default_rng(0).normal(scale=NOISE, size=(t.size, 5))
    exp = Experiment(t=t, u=np.zeros((t.size, 5)), q=q)
    with pytest.raises(NotIdentifiableError, match="no excitation.*record step responses"):
        ArmIdentifier(truth).fit([exp])


def test_one_actuator_never_commanded():
    truth = arm_001()
    exps, cmds = steps_001(truth, amps=(300.0,), duration=1.0)
    u = exps[0].u.copy()
    u[:, 3] = 0.0
    bad = Experiment(t=exps[0].t, u=u, q=exps[0].q)
    with pytest.raises(NotIdentifiableError, match=r"actuator\(s\) \[3\].*gain\[3\], gamma\[3\].*step"):
        ArmIdentifier(truth).fit([bad])


def test_masses_without_scale_not_identifiable():
    truth = arm_001()
    exps, _ = steps_001(truth, amps=(300.0,), duration=1.0)
    with pytest.raises(NotIdentifiableError, match="common factor.*ScaleReference"):
        ArmIdentifier(truth, identify_masses=True).fit(exps)


def test_bad_settings_rejected():
    truth = arm_001()
    exps, _ = steps_001(truth, amps=(300.0,), duration=1.0)
    with pytest.raises(ParameterError, match="gamma_grid"):
        ArmIdentifier(truth, gamma_grid=np.ones((2, 3))).fit(exps)
    with pytest.raises(ParameterError, match="initial_state"):
        ArmIdentifier(truth, initial_state="moving").fit(exps)
    with pytest.raises(ParameterError, match="time_constant_s"):
        EquationFilter(-1.0)


def test_rest_state_closed_form_and_load():
    truth = arm_001()
    np.testing.assert_allclose(rest_state(truth, np.full(5, 600.0)), truth.actuation.gain * 600.0 / 0.56)
    # a tip force f perpendicular to a nearly straight arm: K q = J^T f, checked by the residual
    from sysid.model.planar import PlanarPCC

    f = np.array([0.0, 0.2])
    q = rest_state(truth, np.zeros(5), f, (4, 0.063))
    tau = PlanarPCC(truth).external_torque(q, f, 4, 0.063)
    np.testing.assert_allclose(0.56 * q, tau, atol=1e-12)


# --------------------------------------------------------------------------- acceptance on 001's arm
@pytest.fixture(scope="module")
def fit_001():
    truth = arm_001()
    exps, cmds = steps_001(truth, seed=21)
    est = ArmIdentifier(truth, gamma_grid=np.linspace(0.02, 0.4, 20), n_refine=1).fit(exps, commands=cmds)
    return truth, est


@pytest.mark.slow
def test_001_ratios_and_gammas(fit_001):
    truth, est = fit_001
    p = est.params_
    kd_true = 0.56 / 0.1066
    # 3 steps x 400 samples x 5 segments at 5 mrad noise: k/d has a ~1.5 % (1 sigma) interval, the
    # gain ratios ~0.1 %; the acceptance bounds are the (3 %, 10 %)
    assert p.stiffness[0] / p.damping[0] == pytest.approx(kd_true, rel=0.03)
    np.testing.assert_allclose(p.actuation.gain / p.stiffness[0], truth.actuation.gain / 0.56, rtol=0.03)
    np.testing.assert_allclose(p.actuation.gamma, truth.actuation.gamma, rtol=0.10)
    # the fit says that the absolute scale is weak while the ratios are sharp
    d = est.result_.diagnostics
    assert d["scale_weakly_identified"] is True
    assert d["scale_relative_singular_value"] < 0.05
    assert d["scale_change_1p25_max"] < 0.02  # a 25 % common change moves q by ~ a few noise samples
    r = est.result_.ratio_intervals
    assert r["stiffness_over_damping_per_s"].contains(kd_true).all()
    assert est.cost_landscape_.shape == (1,) + (20,) * 5
    assert est.result_.landscape.n_points == 20**5


@pytest.mark.slow
def test_001_validation_on_held_out_random_steps(fit_001):
    truth, est = fit_001
    # held-out record: levels held 1 s, alternating in sign with random magnitudes of 600-1000 ticks
    # (within 001's +-1000 range) and random per-actuator phase: it excites every segment strongly
    t_u, mag = random_steps(6.0, 66.7, 1.0, 600.0, 1000.0, 5, seed=99)
    phase = np.random.default_rng(98).integers(0, 2, 5)
    u = mag * (-1.0) ** (np.floor(t_u / 1.0 + 1e-9)[:, None] + phase)
    t = np.arange(0.0, 6.0 + 1e-9, 0.01)
    r = simulate(truth, t_u, u, t_out=t, q0=rest_state(truth, u[0]))
    q = r.q + np.random.default_rng(7).normal(scale=NOISE, size=r.q.shape)
    held = u[np.searchsorted(t_u, t, side="right") - 1]
    rep = validate(est.params_, [Experiment(t=t, u=held, q=q, name="random")], commands=[(t_u, u)])
    # even a perfect model scores only 100 (1 - noise / std(q)) on noisy data; this record's floor
    # is >= 96.5 % on every segment, so 95 % leaves room for a small model error only
    floor = 100.0 * (1.0 - NOISE / np.std(r.q, axis=0))
    assert np.all(floor >= 96.5)
    assert np.all(rep.fit_percent >= 95.0)
    assert np.all(rep.fit_percent >= floor - 1.0)
    # residual = noise (5 mrad) + model error in quadrature: a model error of ~1-2 mrad keeps the
    # RMSE within 20 % of the noise
    assert np.all(rep.rmse < 1.2 * NOISE)


@pytest.mark.slow
def test_001_static_load_fixes_the_scale():
    truth = arm_001()
    exps, cmds = steps_001(truth, seed=31)
    f = np.array([0.0, 0.2])  # [N] known tip load, arm at rest with zero commands
    q_static = rest_state(truth, np.zeros(5), f, (4, 0.063))
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    q = q_static + np.random.default_rng(32).normal(scale=NOISE, size=(t.size, 5))
    exps.append(Experiment(t=t, u=np.zeros((t.size, 5)), q=q, f_ext=np.tile(f, (t.size, 1)),
                           f_ext_point=(4, 0.063), name="static_load"))
    cmds.append(None)
    est = ArmIdentifier(truth, gamma_grid=np.linspace(0.02, 0.4, 20), n_refine=1).fit(exps, commands=cmds)
    p = est.params_
    # 200 static samples fix k to ~0.3 %; d then follows from the sharp k/d (~1.5 %): 5 % bounds
    assert p.stiffness[0] == pytest.approx(0.56, rel=0.05)
    assert p.damping[0] == pytest.approx(0.1066, rel=0.05)
    assert est.result_.diagnostics["scale_weakly_identified"] is False
    assert est.result_.intervals["stiffness_Nm_per_rad"].contains(0.56).all()


def test_load_on_its_own_clock_is_simulated_at_its_own_times():
    """A tip load released between two frames: the output-error simulation releases it then."""
    from sysid.identify.output_error import external_pulses
    from sysid.simulate.contact import PointForcePulse

    truth = arm_001()
    f, t_rel = np.array([0.0, 0.3]), 0.504  # [N], [s]: a load-cell stamp between the frames at 0.50 and 0.51 s
    t = np.arange(0.0, 1.5 + 1e-9, 0.01)
    t_f = np.arange(0.0, 1.5 + 1e-9, 0.001)
    f_cell = np.where((t_f < t_rel - 1e-9)[:, None], f, 0.0)
    q0 = rest_state(truth, np.zeros(5), f, (4, 0.063))
    exact = simulate(truth, [0.0], np.zeros((1, 5)), 1.5, t_out=t, q0=q0, rtol=1e-9, atol=1e-11,
                     external=(PointForcePulse(segment=4, s=0.063, t_start=0.0, t_end=t_rel, force=tuple(f)),)).q
    on_frames = np.where((t < t_rel)[:, None], f, 0.0)
    kw = {"t": t, "u": np.zeros((t.size, 5)), "q": exact, "f_ext": on_frames, "f_ext_point": (4, 0.063)}
    own = Experiment(**kw, f_ext_record=(t_f, f_cell))
    pulses = external_pulses(own)
    assert len(pulses) == 1 and pulses[0].t_end == pytest.approx(0.504, abs=1e-12)
    assert external_pulses(Experiment(**kw))[0].t_end == pytest.approx(0.51, abs=1e-12)  # the next frame
    from sysid.identify.output_error import simulate_q

    prep = prepare([own, Experiment(**kw)], SavitzkyGolay(), None)
    q_own, q_frames = simulate_q(truth, prep)
    # on its own clock: the same simulation to the integrators' tolerances (rtol 1e-7 on ~0.2 rad,
    # bounded with margin at 1e-5 rad); on the frame clock released 6 ms late, at q' ~ 0.9 rad/s
    # just after the release: ~5e-3 rad off
    assert np.max(np.abs(q_own - exact)) < 1e-5
    assert np.max(np.abs(q_frames - exact)) > 2e-3


@pytest.mark.slow
def test_001_scale_reference():
    truth = arm_001()
    exps, cmds = steps_001(truth, seed=41, amps=(300.0, 900.0))
    est = ArmIdentifier(truth, gamma_grid=np.linspace(0.02, 0.4, 12), n_refine=2,
                        scale_reference=ScaleReference("stiffness", 0.56)).fit(exps, commands=cmds)
    p = est.params_
    assert np.all(p.stiffness == 0.56)
    assert p.damping[0] == pytest.approx(0.1066, rel=0.03)  # the sharp k/d ratio with k known
    np.testing.assert_allclose(p.actuation.gain, truth.actuation.gain, rtol=0.03)
    assert est.result_.diagnostics["scale_fixed_by_reference"] is True
    assert len(est.refinements_) == 2


@pytest.mark.slow
def test_tendon_arm_under_gravity():
    """002's tendon arm (3 pairs, 6 segments) hanging under gravity: gravity fixes the scale."""
    truth = arm_002().replace(actuation_gamma=[0.05, 0.08, 0.1])
    q0 = rest_state(truth, np.zeros(3))
    rng = np.random.default_rng(8)
    exps, cmds = [], []
    for amp in ([60.0, 30.0, 20.0], [-40.0, 50.0, 30.0], [20.0, -30.0, 40.0]):  # tendon forces [N]
        t_u, u = step_commands(amp, t_step=0.3, duration=2.0, rate_hz=66.7, m=3)
        t = np.arange(0.0, 2.0 + 1e-9, 0.01)
        q = simulate(truth, t_u, u, t_out=t, q0=q0).q + rng.normal(scale=0.002, size=(t.size, 6))
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q))
        cmds.append((t_u, u))
    est = ArmIdentifier(truth, gamma_grid=np.linspace(0.02, 0.2, 10), n_refine=1).fit(exps, commands=cmds)
    p = est.params_
    # responses of 0.01-0.08 rad at 2 mrad noise: k to ~0.1 %, d and gains to ~1-2 %
    assert p.stiffness[0] == pytest.approx(truth.stiffness[0], rel=0.02)
    assert p.damping[0] == pytest.approx(truth.damping[0], rel=0.05)
    np.testing.assert_allclose(p.actuation.gain, 1.0, rtol=0.03)
    np.testing.assert_allclose(p.actuation.gamma, truth.actuation.gamma, rtol=0.10)
    assert est.result_.diagnostics["scale_weakly_identified"] is False


@pytest.mark.slow
def test_dead_time_and_bootstrap():
    truth = arm_001().replace(actuation_dead_time=0.03)
    exps, cmds = steps_001(truth, seed=51, amps=(300.0, 900.0), duration=3.0)
    lines: list[str] = []
    # one dead time for all five actuators (the truth's): the common grid, one refined dead time
    est = ArmIdentifier(truth, gamma_grid=np.linspace(0.02, 0.4, 12), dead_time_grid=[0.0, 0.02, 0.04, 0.06],
                        share_dead_time=True, n_refine=1, n_bootstrap=3, random_state=0, progress=lines.append,
                        progress_every_s=0.0).fit(exps, commands=cmds)
    p = est.params_
    # a 30 ms delay against gamma = 0.1 s and d/k = 0.19 s: resolved to a few ms by the refinement
    np.testing.assert_allclose(p.actuation.dead_time, 0.03, atol=0.005)
    assert est.result_.intervals["dead_time_s"].contains(p.actuation.dead_time).all()
    boot = est.bootstrap_intervals_
    assert set(boot) == {"stiffness_Nm_per_rad", "damping_Nms_per_rad", "gain_Nm_per_unit", "gamma_s", "dead_time_s"}
    assert all(iv.method == "bootstrap" and np.all(iv.low <= iv.estimate) for iv in boot.values())
    assert est.result_.bootstrap_intervals["gamma_s"] is boot["gamma_s"]
    # progress: every stage in order, and (rate limit 0) a line per simulated batch inside the refinement
    stages = [ln.split(":")[0] for ln in lines]
    assert stages[0] == "grid" and f"{12**5 * 4**1:,} points" in lines[0]
    order = [stages.index(s) for s in ("grid", "refine 1/1", "intervals", "bootstrap 1/3", "bootstrap 3/3")]
    assert order == sorted(order)
    counts = [int(ln.split(": ")[1].split()[0]) for ln in lines if ln.startswith("refine 1/1: ") and "simulations," in ln]
    assert len(counts) >= 2 and counts == sorted(counts)
    assert f"{counts[-1]} simulations in all" in next(ln for ln in lines if "after" in ln)


def test_a_single_dead_time_is_the_one_simulated():
    """A one-value dead-time grid is a known delay: the refinement simulates it, not the guess's 0."""
    truth = arm_001().replace(actuation_dead_time=0.03)
    exps, cmds = steps_001(truth, seed=52, amps=(300.0, 900.0), duration=2.5)
    guess = truth.replace(actuation_dead_time=0.0)
    est = ArmIdentifier(guess, gamma_grid=np.linspace(0.02, 0.4, 12), dead_time_grid=[0.03], n_refine=1,
                        max_nfev=20).fit(exps, commands=cmds)
    np.testing.assert_array_equal(est.params_.actuation.dead_time, 0.03)
    assert "dead_time_s" not in est.result_.intervals  # given, not identified
    # with the right delay the output error is the noise (5 mrad), not a 30 ms lag on the steps
    assert est.result_.metrics["output_rms_rad"] < 1.1 * NOISE


def test_rank_deficient_fit_names_the_parameters():
    """A segment that never bends (clamped) leaves its own stiffness and damping undetermined."""
    truth = arm_001()
    exps, cmds = steps_001(truth, amps=(300.0,), duration=1.5)
    q = exps[0].q.copy()
    q[:, 2] = 0.0
    clamped = Experiment(t=exps[0].t, u=exps[0].u, q=q)
    with pytest.raises(NotIdentifiableError, match=r"rank deficient.*stiffness\[2\].*damping\[2\]|"
                                                   r"rank deficient.*damping\[2\].*stiffness\[2\]"):
        ArmIdentifier(truth, gamma_grid=[0.1, 0.2], share_stiffness=False, share_damping=False,
                      refine=False).fit([clamped], commands=cmds)

"""One dead time per actuator in the arm identification, against synthetic truth from the simulator.

The arm: three segments of 001's arm (k = 0.56 N m/rad, d = 0.1066 N m s/rad, one torque per
segment) whose actuators lag by different dead times, 20, 50 and 90 ms (valves or servos that
differ), with time constants 0.1, 0.2 and 0.1 s.  Records: 001's protocol shortened, all-actuator
steps of 300, 600 and 900 ticks, commands at 66.7 Hz, q at 100 Hz (a sample every 10 ms).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls

from sysid.errors import ParameterError
from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.regression import GridProblem, PositiveLS, SavitzkyGolay, build_regressor, prepare
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import simulate, step_commands

DEAD = np.array([0.02, 0.05, 0.09])  # [s] each actuator's own dead time
GAMMA = np.array([0.1, 0.2, 0.1])  # [s]
TRUTH = ArmParams(n_segments=3, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation(kind="segment_torque", gain=1e-3 * np.array([0.16, 0.24, 0.2]), gamma=GAMMA,
                                      dead_time=DEAD, command_unit="tick"),
                  gravity=None, name="three segments, three dead times")
SAMPLE_S = 0.01  # [s] the q sample period
DEAD_GRID = np.arange(0.0, 0.12 + 1e-9, SAMPLE_S)  # 13 dead times on the sample clock
GAMMA_GRID = np.linspace(0.04, 0.32, 8)  # the truth's 0.1 s lies between two grid values


def steps(noise: float, seed: int, amps=(300.0, 600.0, 900.0), duration: float = 2.0, exact: bool = False):
    """All-actuator steps at 0.3 s; q (+ Gaussian noise [rad]) at 100 Hz, commands at 66.7 Hz."""
    rng = np.random.default_rng(seed)
    exps, cmds = [], []
    for amp in amps:
        t_u, u = step_commands(amp, t_step=0.3, duration=duration, rate_hz=66.7, m=3)
        t = np.arange(0.0, duration + 1e-9, SAMPLE_S)
        r = simulate(TRUTH, t_u, u, t_out=t, rtol=1e-9, atol=1e-11)
        held = u[np.searchsorted(t_u, t, side="right") - 1]
        exps.append(Experiment(t=t, u=held, q=r.q + rng.normal(scale=noise, size=r.q.shape),
                               qd=r.qd if exact else None, qdd=r.qdd if exact else None, name=f"step_{amp:.0f}"))
        cmds.append((t_u, u))
    return exps, cmds


@pytest.fixture(scope="module")
def noisy():
    return steps(noise=1e-3, seed=0)


def test_each_actuators_dead_time_is_identified(noisy):
    """Grid (coordinate search over each actuator's dead time) and output-error refinement."""
    exps, cmds = noisy
    lines: list[str] = []
    est = ArmIdentifier(TRUTH.replace(actuation_dead_time=0.0), gamma_grid=GAMMA_GRID, dead_time_grid=DEAD_GRID,
                        n_refine=1, max_nfev=12, progress=lines.append).fit(exps, commands=cmds)
    p = est.params_
    # 1 mrad on 3 x 200 samples x 3 segments: the dead times' 95 % intervals are +-2..4 ms
    # (measured); one sample period (10 ms) is 2.5 to 5 of those half-widths
    np.testing.assert_allclose(p.actuation.dead_time, DEAD, atol=SAMPLE_S)
    assert est.result_.intervals["dead_time_s"].contains(DEAD).all()
    # the tolerances of the identification tests on 001's arm (3 % on the ratios, 10 % on gamma);
    # measured here: k/d within 0.6 %, alpha/k within 0.1 %, gamma within 1 %
    assert p.stiffness[0] / p.damping[0] == pytest.approx(0.56 / 0.1066, rel=0.03)
    np.testing.assert_allclose(p.actuation.gain / p.stiffness[0], TRUTH.actuation.gain / 0.56, rtol=0.03)
    np.testing.assert_allclose(p.actuation.gamma, GAMMA, rtol=0.10)
    # the model explains the records down to their noise (1 mrad; the residual's own spread over
    # 1,800 values is ~2 %)
    assert est.result_.metrics["output_rms_rad"] < 1.05e-3
    search = est.result_.diagnostics["dead_time_search"]
    assert search["method"] == "coordinate" and search["converged"]
    assert f"{search['points']:,} points (common dead time, then {search['steps']} coordinate" in lines[1]
    assert est.result_.settings["share_dead_time"] is False
    assert est.landscape_axes_[0] == "dead_time" and est.cost_landscape_.shape == (1, 8, 8, 8)


def test_coordinate_search_is_never_worse_than_one_common_dead_time(noisy):
    """The grid's per-actuator dead times against scipy's NNLS on explicitly assembled regressors.

    Time constants held at the truth's, so that each grid point is one regression: the point the
    search returns is a coordinate-wise minimum of the positivity-constrained cost (no single
    actuator's dead time does better) and no worse than the best common dead time.
    """
    exps, cmds = noisy
    est = ArmIdentifier(TRUTH, gamma_grid=GAMMA[:, None], fix_gamma=True, dead_time_grid=DEAD_GRID,
                        refine=False).fit(exps, commands=cmds)
    got = np.rint(np.array(est.grid_point_["dead_time_s"]) / SAMPLE_S).astype(int)
    reg = build_regressor(TRUTH, prepare(exps, SavitzkyGolay(), cmds), GAMMA[:, None], DEAD_GRID,
                          share_stiffness=True, share_damping=True, identify_masses=False)
    pb = GridProblem(reg, share_dead_time=False)

    def cost(a) -> float:
        phi, y, _ = pb.design(list(a), [0, 0, 0])
        return float(nnls(phi, y)[1] ** 2)  # active-set NNLS: k, d, gains >= 0

    c_got = cost(got)
    # CLARABEL vs active-set NNLS on the same regression: equal to the solver tolerance (~1e-8)
    assert est.grid_point_["cost"] == pytest.approx(c_got, rel=1e-6)
    assert c_got <= min(cost([s] * 3) for s in range(DEAD_GRID.size)) * (1 + 1e-9)
    for j in range(3):
        for s in range(DEAD_GRID.size):
            a = got.copy()
            a[j] = s
            assert c_got <= cost(a) * (1 + 1e-9), (j, s)
    # different dead times found, not one common value
    assert np.unique(got).size > 1


def test_auto_search_keeps_a_common_grid_when_the_coordinate_search_would_cost_too_much(noisy, monkeypatch):
    import sysid.identify.arm as arm

    exps, cmds = noisy
    monkeypatch.setattr(arm, "COORDINATE_SEARCH_POINTS", 1000)  # below 2 (m + 1) x 6,656 points
    lines: list[str] = []
    est = ArmIdentifier(TRUTH, gamma_grid=GAMMA_GRID, dead_time_grid=DEAD_GRID, refine=False,
                        progress=lines.append).fit(exps, commands=cmds)
    assert est.result_.diagnostics["dead_time_search"] == {"method": "common", "points": 13 * 8**3}
    assert "one common dead time on the grid" in lines[0] and "refined by output error" in lines[0]
    assert np.unique(est.grid_point_["dead_time_s"]).size == 1


def test_held_dead_times_per_actuator_enter_the_regression():
    """A one-value grid per actuator holds each actuator's dead time: with exact q, q' and the true
    time constants the equation error returns the truth; one common dead time cannot."""
    exps, cmds = steps(noise=0.0, seed=0, amps=(300.0, 900.0), exact=True)
    std = np.array([1e-3, 2e-3, 1.5e-3])
    est = ArmIdentifier(TRUTH, gamma_grid=GAMMA[:, None], fix_gamma=True, dead_time_grid=DEAD[:, None],
                        dead_time_std=std, refine=False).fit(exps, commands=cmds)
    p = est.equation_error_params_
    # left: the first-order-hold discretisation of the filters between 10-ms samples (measured 9e-6)
    assert p.stiffness[0] == pytest.approx(0.56, rel=1e-4)
    assert p.damping[0] == pytest.approx(0.1066, rel=1e-4)
    np.testing.assert_allclose(p.actuation.gain, TRUTH.actuation.gain, rtol=1e-4)
    np.testing.assert_array_equal(est.params_.actuation.dead_time, DEAD)
    iv = est.result_.intervals["dead_time_s"]
    assert iv.method.startswith("held (given std)")
    np.testing.assert_allclose(iv.high - iv.low, 2 * 1.959964 * std, rtol=1e-6)  # 95 %: z = 1.959964
    assert est.result_.settings["dead_time_grid"] == [[0.02], [0.05], [0.09]]
    # the mean dead time held for all, 10 to 40 ms off: no consistent regression is left (measured:
    # a residual 3e8 times larger, the scale of k, d and the gains collapsed to 0.3 %)
    common = ArmIdentifier(TRUTH, gamma_grid=GAMMA[:, None], fix_gamma=True, dead_time_grid=[DEAD.mean()],
                           refine=False).fit(exps, commands=cmds)
    assert common.grid_point_["cost"] > 1e3 * est.grid_point_["cost"]


def test_dead_time_map_costs_equal_direct_lstsq():
    """A map from one dead-time axis to each actuator's own dead time: every grid value is the
    least-squares residual of the regression assembled at the decoded point."""
    exps, cmds = steps(noise=1e-3, seed=3, amps=(300.0, 900.0), duration=1.5)
    g = np.tile(np.linspace(0.05, 0.3, 4), (3, 1))
    reg = build_regressor(TRUTH, prepare(exps, SavitzkyGolay(), cmds), g, DEAD_GRID[:6],
                          share_stiffness=True, share_damping=True, identify_masses=False)
    dmap = np.array([[0, 1, 2, 5], [3, 3, 3, 3], [5, 4, 0, 1]])
    for ref in (None, (1, 2.4e-4)):
        pb = GridProblem(reg, gain_reference=ref).with_dead_time_map(dmap)
        cost, deficient = pb.costs()
        assert cost.shape == (4, 4, 4, 4) and not deficient.any()
        for flat in np.random.default_rng(1).integers(0, cost.size, 12):
            a, b = pb.decode(int(flat))
            np.testing.assert_array_equal(a, dmap[:, np.unravel_index(int(flat), cost.shape)[0]])
            assert pb.encode(a, b) == flat
            # Schur-complement residual vs numpy.linalg.lstsq: both backward stable, ~1e-13 apart
            assert cost.ravel()[flat] == pytest.approx(pb.direct_cost(a, b), rel=1e-9)


def test_positive_ls_active_set_matches_the_conic_solver():
    """The coordinate search's NNLS path and the final selection's CLARABEL: one problem, two algorithms."""
    rng = np.random.default_rng(4)
    phi = rng.normal(size=(300, 5)) * np.array([1.0, 10.0, 0.1, 1.0, 1e-3])
    y = phi @ np.array([1.0, -0.5, 2.0, -1.0, 50.0]) + rng.normal(scale=0.1, size=300)
    th_a, c_a = PositiveLS(5, "nnls").solve(phi, y)
    th_c, c_c = PositiveLS(5).solve(phi, y)
    assert np.all(th_a >= 0) and th_a[1] == 0 and th_a[3] == 0  # the negative truths end on the bound
    # optimality (KKT) in the unit-norm columns: zero gradient where th > 0, >= 0 on the bound; the
    # active set solves the small triangle to rounding (~1e-12 of |Phi^T y|)
    norms = np.linalg.norm(phi, axis=0)
    grad = (phi / norms).T @ (phi @ th_a - y)
    tol = 1e-9 * np.max(np.abs((phi / norms).T @ y))
    assert np.all(np.abs(grad[th_a > 0]) < tol) and np.all(grad[th_a == 0] > -tol)
    # interior point (CLARABEL) vs active set: the same minimum to the conic solver's tolerance
    # (~1e-8; the coefficients differ more along the flat direction of the two small columns)
    assert c_a <= c_c * (1 + 1e-9) and c_a == pytest.approx(c_c, rel=1e-6)
    with pytest.raises(ParameterError, match="method: expected 'cvxpy' or 'nnls'"):
        PositiveLS(5, "lbfgs")


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"dead_time_grid": np.zeros((2, 3))}, r"dead_time_grid: expected \(K,\) values for all actuators or \(3, K\)"),
    ({"dead_time_grid": [0.0, -0.01]}, r"dead_time_grid: expected finite values >= 0"),
    ({"dead_time_grid": [[0.0, 0.01], [0.0, 0.02], [0.0, 0.01]], "share_dead_time": True},
     r"share_dead_time=True needs one grid for all actuators"),
    ({"dead_time_search": "random"}, r"dead_time_search: expected 'auto', 'coordinate', 'common'"),
    ({"dead_time_grid": [0.0, 0.01], "dead_time_std": [1e-3] * 3}, r"dead_time_std: standard errors of held"),
])
def test_bad_dead_time_settings_are_refused(kwargs, match):
    exps, cmds = steps(noise=1e-3, seed=0, amps=(300.0,), duration=1.0)
    with pytest.raises(ParameterError, match=match):
        ArmIdentifier(TRUTH, refine=False, **kwargs).fit(exps, commands=cmds)

"""The output-error refinement with replayed-step Jacobians against the earlier path.

References: central differences of independently step-controlled simulations at the tight
tolerance (the earlier Jacobian), the earlier refinement's estimates and standard errors on the
same data (``jacobian="independent"``), and synthetic truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import ParameterError
from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.output_error import OutputErrorProblem, make_layout, rest_state
from sysid.identify.regression import SavitzkyGolay, prepare
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import simulate, step_commands

NOISE = 0.005  # [rad] mocap-like noise on q


def _arm() -> ArmParams:
    """Two segments of 001's arm (its L, mu, k, d; two of its gains and time constants)."""
    return ArmParams(
        n_segments=2, lengths=[0.063, 0.063], masses=[0.034, 0.034], stiffness=0.56, damping=0.1066,
        actuation=Actuation(kind="segment_torque", gain=[0.16e-3, 0.24e-3], gamma=[0.1, 0.25],
                            command_unit="tick"),
    )


def _steps(truth: ArmParams, seed: int = 3) -> tuple[list[Experiment], list[tuple[np.ndarray, np.ndarray]]]:
    rng = np.random.default_rng(seed)
    exps, cmds = [], []
    for amp in (300.0, 900.0):
        t_u, u = step_commands(amp, t_step=0.3, duration=2.5, rate_hz=66.7, m=2)
        u = u * np.array([1.0, 0.6])  # the two actuators at different levels
        t = np.arange(0.0, 2.5 + 1e-9, 0.01)
        q = simulate(truth, t_u, u, t_out=t, rtol=1e-9, atol=1e-11).q + rng.normal(scale=NOISE, size=(t.size, 2))
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q, name=f"step_{amp:.0f}"))
        cmds.append((t_u, u))
    # a static known load at the tip fixes the common scale of k, d and gains (as in the demo)
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    f, point = np.array([0.02, 0.1]), (1, 0.063)
    q = rest_state(truth, np.zeros(2), f, point)[None, :] + rng.normal(scale=NOISE, size=(t.size, 2))
    exps.append(Experiment(t=t, u=np.zeros((t.size, 2)), q=q, f_ext=np.tile(f, (t.size, 1)), f_ext_point=point,
                           name="load"))
    cmds.append(None)
    return exps, cmds


def test_replayed_jacobian_matches_independent_central_differences() -> None:
    truth = _arm()
    exps, cmds = _steps(truth)
    prep = prepare(exps, SavitzkyGolay(), cmds)
    lay = make_layout(truth, share_stiffness=True, share_damping=True, share_gamma=False, share_dead_time=False,
                      identify_masses=False, fit_dead_time=False, scale_reference=None)
    lo, hi = np.full(len(lay.names), -np.inf), np.full(len(lay.names), np.inf)
    x = lay.pack(truth.replace(stiffness=truth.stiffness * 1.05))
    fast = OutputErrorProblem(lay, prep, "rest", 1, lo, hi, jacobian="replay").jac(x)
    ref = OutputErrorProblem(lay, prep, "rest", 1, lo, hi, jacobian="independent").central_jac(x)
    # forward differences of the discrete solution at rtol 1e-5 against central differences at
    # 1e-7: per column within 1 % of the column's largest entry (the covariance needs far less)
    scale = np.max(np.abs(ref), axis=0)
    assert np.all(np.max(np.abs(fast - ref), axis=0) <= 1e-2 * scale)


@pytest.fixture(scope="module")
def fits() -> dict[str, ArmIdentifier]:
    truth = _arm()
    exps, cmds = _steps(truth)
    out = {}
    for mode in ("independent", "replay"):
        out[mode] = ArmIdentifier(truth, gamma_grid=np.linspace(0.05, 0.4, 8), n_refine=2, max_nfev=40,
                                  jacobian=mode).fit(exps, commands=cmds)
    return out


def test_replayed_refinement_lands_where_the_earlier_one_did(fits) -> None:
    ref, new = fits["independent"].result_, fits["replay"].result_
    for key in ("stiffness_Nm_per_rad", "damping_Nms_per_rad", "gain_Nm_per_unit", "gamma_s"):
        a, b = ref.intervals[key], new.intervals[key]
        est_a, est_b, sd = np.atleast_1d(a.estimate), np.atleast_1d(b.estimate), np.atleast_1d(a.std)
        change = np.abs(np.log(est_b / est_a)) if a.log_scale else np.abs(est_b - est_a)
        # the stopping rule leaves at most 0.01 standard errors of Gauss-Newton step; 0.05 allows
        # for the discrete solution at the looser tolerance and the forward-difference covariance
        assert np.all(change <= 0.05 * sd), key
        np.testing.assert_allclose(np.atleast_1d(b.std), sd, rtol=0.02)  # same covariance to 2 %
    # and both near the truth: the ratios k/d within 5 standard errors' worth of 3 %
    p = fits["replay"].params_
    assert abs(p.stiffness[0] / p.damping[0] / (0.56 / 0.1066) - 1) < 0.15


def test_replayed_refinement_simulates_less(fits) -> None:
    ref = sum(r["simulations"] for r in fits["independent"].refinements_)
    new = sum(r["simulations"] for r in fits["replay"].refinements_)
    assert 0 < new < ref  # simulated parameter sets (each costs the same at most; fewer steps at 1e-5)


def test_unknown_jacobian_refused() -> None:
    truth = _arm()
    exps, cmds = _steps(truth)
    with pytest.raises(ParameterError, match="jacobian"):
        ArmIdentifier(truth, jacobian="analytic").fit(exps, commands=cmds)

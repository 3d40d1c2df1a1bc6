"""Recorded and replayed step sequences of the compiled integrator, and its static equilibrium.

References: the adaptive run itself (a replay of its own steps is the same computation), central
differences of tightly integrated adaptive runs (the derivative of the true solution), and the
numpy model :class:`sysid.model.planar.PlanarPCC` (a separate formulation of the statics).
"""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import DataError, ParameterError
from sysid.identify.output_error import rest_state
from sysid.model.params import arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.simulate.integrator import simulate, simulate_batch, step_commands


def _protocol(duration: float = 1.5):
    t_u, u = step_commands(600.0, t_step=0.2, duration=duration, rate_hz=66.7)
    return t_u, u, np.arange(0.0, duration + 1e-9, 0.01)


def test_replaying_its_own_steps_reproduces_the_run() -> None:
    truth = arm_001()
    t_u, u, t = _protocol()
    rec = simulate_batch([truth], t_u, u, float(t[-1]), t_out=t, rtol=1e-5, atol=1e-7, derived=False,
                         record_steps=True)[0]
    steps = rec.stats["step_times"]
    assert steps.size == rec.stats["steps"] and np.all(np.diff(steps) > 0)
    rep = simulate_batch([truth], t_u, u, float(t[-1]), t_out=t, rtol=1e-5, atol=1e-7, derived=False,
                         replay_steps=steps)[0]
    assert rep.stats["replayed"] and rep.stats["steps"] == steps.size
    # the same steps: the step sizes come back from the recorded end times to round-off, which the
    # stiff arm (eigenvalues to -1e7 1/s) carries to ~1e-10 rad, 1e-4 of the tolerance's scale
    np.testing.assert_allclose(rep.q, rec.q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("which", ["stiffness", "gamma", "dead_time"])
def test_replayed_differences_are_the_true_derivative(which: str) -> None:
    truth = arm_001().replace(actuation_dead_time=np.full(5, 0.05))
    t_u, u, t = _protocol()

    def moved(eps: float):
        if which == "stiffness":
            return truth.replace(stiffness=truth.stiffness * (1 + eps))
        if which == "gamma":
            return truth.replace(actuation_gamma=truth.actuation.gamma + 0.2 * eps)
        return truth.replace(actuation_dead_time=truth.actuation.dead_time + 0.1 * eps)

    h = 1e-4  # the output-error Jacobian's step
    rec = simulate_batch([truth], t_u, u, float(t[-1]), t_out=t, rtol=1e-5, atol=1e-7, derived=False,
                         record_steps=True)[0]
    rep = simulate_batch([moved(h)], t_u, u, float(t[-1]), t_out=t, rtol=1e-5, atol=1e-7, derived=False,
                         replay_steps=rec.stats["step_times"])[0]
    replayed = (rep.q - rec.q) / h
    # reference: central differences of adaptive runs at a tolerance 1e5 times tighter
    hi, lo = (simulate(moved(s * h), t_u, u, float(t[-1]), t_out=t, rtol=1e-10, atol=1e-12, derived=False).q
              for s in (1, -1))
    exact = (hi - lo) / (2 * h)
    # a derivative of the discrete solution at rtol 1e-5 plus the forward difference's O(h)
    # truncation: within 1 % of the derivative's largest value (step-control noise would be ~10x that)
    assert np.max(np.abs(replayed - exact)) <= 1e-2 * np.max(np.abs(exact))


def test_replay_and_record_are_refused_together_and_checked() -> None:
    truth = arm_001()
    t_u, u, t = _protocol(0.5)
    with pytest.raises(ParameterError, match="not both"):
        simulate_batch([truth], t_u, u, float(t[-1]), t_out=t, record_steps=True, replay_steps=[0.1, 0.2])
    with pytest.raises(DataError, match="increasing"):
        simulate_batch([truth], t_u, u, float(t[-1]), t_out=t, replay_steps=[0.2, 0.1])


@pytest.mark.parametrize("params, u0, f, point", [
    (arm_001(), np.zeros(5), np.array([0.05, 0.2]), (4, 0.063)),
    (arm_001(), np.full(5, 600.0), np.array([-0.1, 0.15]), (2, 0.03)),
    (arm_002(gravity=None), np.array([2.0, 0.0, 1.0]), None, None),
    (arm_002(gravity=(4.0, -9.81)), np.array([1.0, 0.5, 2.0]), np.array([0.0, 0.3]), (4, 0.05)),
], ids=["001-tip-load", "001-commanded-mid-load", "002-tendon", "002-tendon-gravity-load"])
def test_compiled_rest_state_solves_the_numpy_statics(params, u0, f, point) -> None:
    q = rest_state(params, u0, f, point)
    model = PlanarPCC(params)
    effort = params.actuation.gain * u0
    r = params.stiffness * q + model.gravity(q) - model.actuation(q, effort)
    if f is not None:
        r = r - model.external_torque(q, f, point[0], point[1])
    # the numpy model's static residual, in rad (divided by k): the acceptance bound of rest_state
    # is 1e-9; Newton on the compiled formulation lands at round-off of the other one
    assert np.max(np.abs(r / params.stiffness)) <= 1e-11

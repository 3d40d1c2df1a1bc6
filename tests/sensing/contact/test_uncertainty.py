"""State-dependent residual covariance (parameter uncertainty) and the model-predicted estimator lag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensing.contact.lag import lag_artefact
from sensing.contact.noise import calibrate_thresholds
from sensing.contact.observer import MomentumObserver
from sensing.contact.online import ContactDetector
from sensing.contact.uncertainty import model_covariance, parameter_covariance, residual_regressor
from sensing.mocap.estimate import kalman_states
from sysid.errors import ParameterError
from sysid.model.params import arm_001
from sysid.simulate.integrator import simulate

PARAMS = arm_001()
GAIN = 30.0  # [1/s] observer gain
N = PARAMS.n_segments
# per-family log standard deviations (a fit's [intervals]) and two sharper ratios (its [ratio_intervals])
INTERVALS = {
    "stiffness_Nm_per_rad": {"std": (0.02 * (1.0 + 0.1 * np.arange(N))).tolist(), "estimate": PARAMS.stiffness.tolist(),
                             "log_scale": True},
    "damping_Nms_per_rad": {"std": [0.03], "estimate": [float(PARAMS.damping[0])], "log_scale": True},
    "gain_Nm_per_unit": {"std": [0.025] * N, "estimate": PARAMS.actuation.gain.tolist(), "log_scale": True},
    # held on an absolute scale, as the fit writes gamma: 4 % of each value
    "gamma_s": {"std": (0.04 * PARAMS.actuation.gamma).tolist(), "estimate": PARAMS.actuation.gamma.tolist(),
                "log_scale": False},
}
RATIOS = {"gain_over_stiffness_rad_per_unit": {"std": [0.01] * N, "log_scale": True},
          "stiffness_over_damping_per_s": {"std": [0.03] * N, "log_scale": True}}


def free_motion(duration: float = 2.0):
    """Exact states of the arm at 100 Hz under two command steps (a fast free motion), and its commands."""
    rate = 66.7
    t_u = np.arange(int(duration * rate) + 1) / rate
    u = np.zeros((t_u.size, N))
    u[t_u >= 0.3] = 400.0 * np.array([1.0, -0.5, 0.8, -1.0, 0.6])
    u[t_u >= 1.1] = -300.0 * np.array([0.6, 1.0, -0.4, 0.9, -1.0])
    t = np.arange(0.0, duration, 0.01)
    sim = simulate(PARAMS, t_u, u, duration, t_out=t)
    return t, sim.q, sim.qd, t_u, u


def test_parameter_covariance_has_the_ratio_correlations():
    # gains and stiffnesses only correlated here: each (k_j, alpha_j) block is then PSD as given
    pc = parameter_covariance(PARAMS, INTERVALS, {"gain_over_stiffness_rad_per_unit": RATIOS[
        "gain_over_stiffness_rad_per_unit"]})
    # damping is shared: one parameter; every family fitted
    assert pc.names.count("damping") == 1 and pc.size == 3 * N + 1
    sd = np.sqrt(np.diag(pc.covariance))
    k = [i for i, nm in enumerate(pc.names) if nm == "stiffness"]
    a = [i for i, nm in enumerate(pc.names) if nm == "gain"]
    d = pc.names.index("damping")
    g = [i for i, nm in enumerate(pc.names) if nm == "gamma"]
    c = pc.covariance
    # closed form: var(log a - log k) is the ratio's variance (0.01^2), var(log k - log d) 0.03^2,
    # the families' own standard deviations kept (1e-9: the PSD projection of an already PSD matrix,
    # rounding only)
    for j in range(N):
        assert c[a[j], a[j]] + c[k[j], k[j]] - 2 * c[a[j], k[j]] == pytest.approx(0.01**2, rel=1e-9)
    assert np.allclose(sd[k], 0.02 * (1.0 + 0.1 * np.arange(N)), rtol=1e-9) and np.allclose(sd[g], 0.04, rtol=1e-9)
    assert sd[d] == pytest.approx(0.03, rel=1e-9)
    assert np.linalg.eigvalsh(c).min() >= -1e-15  # positive semi-definite
    # inconsistent ratios (here with the stiffness/damping one, not PSD as given) are projected: PSD
    proj = parameter_covariance(PARAMS, INTERVALS, RATIOS).covariance
    assert np.linalg.eigvalsh(proj).min() >= -1e-15
    with pytest.raises(ParameterError, match="no finite standard deviation"):
        parameter_covariance(PARAMS, {"gamma_s": {"std": [0.0] * N, "estimate": [1.0] * N, "log_scale": False}})


def test_regressor_is_exact_for_the_linear_parameters():
    """The residual is linear in k, d and alpha: r(theta e^delta) - r(theta) = Phibar (e^delta - 1)."""
    t, q, qd, t_u, u = free_motion()
    pc = parameter_covariance(PARAMS, INTERVALS, RATIOS)
    phi = residual_regressor(PARAMS, pc, t, q, qd, t_u, u, GAIN)
    base = MomentumObserver(PARAMS, GAIN).run(t, q, qd, t_u, u).tau_ext
    rng = np.random.default_rng(3)
    lin = np.array([nm != "gamma" for nm in pc.names])
    for _ in range(3):
        delta = np.where(lin, rng.normal(0.0, 0.05, pc.size), 0.0)
        p = PARAMS
        for i in np.flatnonzero(lin):
            p = pc.perturbed(p, int(i), float(delta[i]))
        diff = MomentumObserver(p, GAIN).run(t, q, qd, t_u, u).tau_ext - base
        pred = phi @ np.expm1(delta)
        # the central difference's sinh(eps)/eps = 1 + eps^2/6 ~ 2e-7 relative, rounding ~1e-12:
        # 1e-5 of the largest change
        assert np.max(np.abs(diff - pred)) <= 1e-5 * np.max(np.abs(diff))


def test_covariance_matches_monte_carlo_of_perturbed_observers():
    """Residuals of observers with parameters drawn from Sigma_theta have Phibar Sigma_theta Phibar^T."""
    t, q, qd, t_u, u = free_motion()
    pc = parameter_covariance(PARAMS, INTERVALS, RATIOS)
    phi = residual_regressor(PARAMS, pc, t, q, qd, t_u, u, GAIN)
    cov = model_covariance(phi, pc)
    base = MomentumObserver(PARAMS, GAIN).run(t, q, qd, t_u, u).tau_ext
    rng = np.random.default_rng(11)
    m = 160
    draws = rng.multivariate_normal(np.zeros(pc.size), pc.covariance, size=m)
    ks = np.flatnonzero(t >= 0.35)[::10]  # every 0.1 s after the observer's start and the first step
    acc = np.zeros(ks.size)
    for delta in draws:
        p = PARAMS
        for i in range(pc.size):
            p = pc.perturbed(p, i, float(delta[i]))
        dr = (MomentumObserver(p, GAIN).run(t, q, qd, t_u, u).tau_ext - base)[ks]
        acc += np.einsum("ki,ki->k", dr, np.linalg.solve(cov[ks], dr[:, :, None])[:, :, 0])
    ratio = acc / (m * N)
    # linear-Gaussian: m n ratio ~ chi2(m n) at each time, relative sd sqrt(2 / (m n)) = 0.05; the
    # exponential map and gamma's curvature add O(sigma^2) ~ 0.2 %.  Each time within 5 sd (0.25);
    # their mean (times correlated, ~5 independent) within 0.1 (4.5 sd of a mean of 5)
    assert np.all(np.abs(ratio - 1.0) < 0.25), ratio
    assert abs(ratio.mean() - 1.0) < 0.1
    # and it is state dependent: the fast motion after the steps carries more than the rest before them
    tr = np.trace(cov, axis1=1, axis2=2)
    assert tr[(t > 0.35) & (t < 0.6)].max() > 3.0 * tr[(t > 0.05) & (t < 0.25)].max()


def test_detector_statistic_uses_the_sample_covariance():
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 3.0, 0.01)
    q = np.tile([0.5, 0.6, 0.7, 0.5, 0.6], (t.size, 1))
    tau = rng.normal(0.0, 5e-3, (t.size, N))
    thr = calibrate_thresholds(t[:200], tau[:200])
    a = rng.normal(size=(t.size, N, N)) * 3e-3
    extra = a @ np.transpose(a, (0, 2, 1))
    det = ContactDetector(PARAMS, thr, adapt=False)
    det0 = ContactDetector(PARAMS, thr, adapt=False)
    det.reset(0.0)
    det0.reset(0.0)
    cov = thr.noise.covariance
    for k in range(t.size):
        det.update(t[k], q[k], tau[k], extra[k])
        det0.update(t[k], q[k], tau[k], np.zeros((N, N)))
        x = tau[k] - thr.noise.mean
        # numpy's solve as the independent reference; 1e-9 relative: Cholesky vs LU rounding
        assert det.statistic == pytest.approx(float(x @ np.linalg.solve(cov + extra[k], x)), rel=1e-9)
        assert det0.statistic == pytest.approx(float(x @ np.linalg.solve(cov, x)), rel=1e-9)


def test_lag_artefact_removes_the_filters_lag_on_the_models_own_motion():
    """Noise-free motion of the model itself: the residual of the causal estimate is its lag only."""
    t, q, qd, t_u, u = free_motion()
    r_var, s_var = np.full(N, 5e-5), np.full(N, 10.0)  # [rad^2], [rad^2/s^5]: mocap-like settings
    est = kalman_states(t, q, smooth=False, measurement_var=r_var, process_var=s_var)
    r = MomentumObserver(PARAMS, GAIN).run(t, est.q, est.qd, t_u, u).tau_ext
    art = lag_artefact(PARAMS, t, t_u, u, q[0], np.zeros(N), gain=GAIN, measurement_var=r_var, process_var=s_var)
    late = t >= 0.2
    big = np.max(np.abs(r[late]))
    assert big > 1e-3  # the lag leaves a visible residual (> 1 mN m) after the steps
    # the prediction starts from the same state as the simulation: what is left is the simulators'
    # tolerance (rtol 1e-6 on q) through the filter, well under 1 % of the lag's residual
    assert np.max(np.abs((r - art)[late])) < 0.01 * big
    assert math.isfinite(float(np.abs(art).sum()))

"""Frequency-domain identification (:mod:`sysid.identify.frf`) against closed forms and known truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import cont2discrete, dlsim

from sysid.errors import NotIdentifiableError, ParameterError
from sysid.identify.frf import (
    equilibrium,
    estimate_frf,
    fit_modes,
    linearised_frf,
    linearised_modes,
    multisine,
)
from sysid.model.params import arm_001
from sysid.model.planar import PlanarPCC

RATE = 100.0  # [Hz]


def _modal_system(f_hz, zeta, phi):
    """Continuous state space of ``H(s) = sum_r phi_r phi_r^T / (s^2 + 2 zeta_r w_r s + w_r^2)``
    (inputs = outputs = ``phi``'s rows), and that closed form as a function."""
    w = 2 * np.pi * np.asarray(f_hz)
    z = np.asarray(zeta)
    n = w.size
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -np.diag(w ** 2)
    a[n:, n:] = -np.diag(2 * z * w)
    b = np.vstack((np.zeros((n, phi.shape[0])), phi.T))
    c = np.hstack((phi, np.zeros((phi.shape[0], n))))

    def closed(f):
        s = 2j * np.pi * np.asarray(f)[:, None]
        den = s ** 2 + 2 * z * w * s + w ** 2  # (F, n)
        return np.einsum("ir,fr,jr->fij", phi, 1.0 / den, phi)

    return a, b, c, closed


def _simulate(a, b, c, u):
    """Exact response to zero-order-held samples (ZOH discretisation) and the discrete FRF."""
    ad, bd, cd, dd, dt = cont2discrete((a, b, c, np.zeros((c.shape[0], b.shape[1]))), 1 / RATE, method="zoh")
    _, y, _ = dlsim((ad, bd, cd, dd, dt), u)

    def discrete(f):
        z = np.exp(2j * np.pi * np.asarray(f) / RATE)
        eye = np.eye(ad.shape[0])
        return np.stack([cd @ np.linalg.solve(zk * eye - ad, bd) for zk in z])

    return np.asarray(y), discrete


def test_multisine_is_periodic_zippered_and_scaled():
    t, u = multisine(5.0, RATE, 0.2, 10.0, n_inputs=3, rms=[1.0, 2.0, 3.0], n_periods=2, lead_in_s=1.0, seed=4)
    n = int(5.0 * RATE)
    assert u.shape == (int(11.0 * RATE), 3) and t[1] - t[0] == pytest.approx(0.01)
    np.testing.assert_allclose(u[100:100 + n], u[100 + n:], atol=1e-12)  # periodic after the lead-in
    np.testing.assert_allclose(u[:100], u[n:n + 100], atol=1e-12)  # the lead-in is the period's end
    np.testing.assert_allclose(np.sqrt(np.mean(u[100:] ** 2, axis=0)), [1.0, 2.0, 3.0], rtol=1e-12)
    spec = np.abs(np.fft.rfft(u[100:100 + n], axis=0)) > 1e-6 * n
    assert not np.any(spec.sum(axis=1) > 1)  # zippered: no line shared by two inputs
    lines = np.flatnonzero(spec.any(axis=1))
    assert lines.min() == 1 and lines.max() == 50  # 0.2 Hz and 10 Hz on the 1/5 s grid
    with pytest.raises(ParameterError, match="whole number of samples"):
        multisine(5.005, RATE, 0.2, 10.0)


def test_single_mass_spring_damper_frf_coherence_and_mode():
    f0, z0, k = 2.0, 0.03, 4.0  # x'' + 2 z w x' + w^2 x = w^2 / k * u: static gain 1/k
    a, b, c, closed = _modal_system([f0], [z0], np.array([[2.0 * np.pi * f0 / np.sqrt(k)]]))
    # a 40 s lead-in: the transient (1 / (zeta w) = 2.7 s) decays to 3e-7 before the blocks
    t, u = multisine(10.0, RATE, 0.1, 10.0, n_periods=6, lead_in_s=40.0, seed=1)
    y, discrete = _simulate(a, b, c, u)
    est = estimate_frf((u, y), RATE, block_s=10.0, window="boxcar", skip_s=40.0)
    ex = np.isfinite(est.H[:, 0, 0])
    assert ex.sum() == 100 and est.n_blocks == 6  # lines 0.1, 0.2, ..., 10 Hz
    # periodic steady state, whole periods, no noise: H1 is the sampled system's FRF (what is left of
    # the transient: 3e-7)
    np.testing.assert_allclose(est.H[ex, 0, 0], discrete(est.f_hz[ex])[:, 0, 0], rtol=1e-5)
    # ... and the continuous closed form up to the zero-order hold, (1 - e^{-sT}) / (sT) = e^{-sT/2} sinc
    s = 2j * np.pi * est.f_hz[ex]
    hold = (1 - np.exp(-s / RATE)) / (s / RATE)
    np.testing.assert_allclose(est.H[ex, 0, 0], closed(est.f_hz[ex])[:, 0, 0] * hold, rtol=2e-3)  # aliasing < 0.2 %
    np.testing.assert_allclose(est.coherence[ex, 0, 0], 1.0, atol=1e-9)
    mode = fit_modes(est).modes[0]
    # exact data: only the local model's approximation of the background is left (well under 0.1 %)
    assert mode.f_hz == pytest.approx(f0, rel=1e-4)
    assert mode.zeta == pytest.approx(z0, rel=1e-3)


def test_coherence_drops_with_noise_as_the_closed_form_says():
    f0, z0 = 2.0, 0.05
    a, b, c, _ = _modal_system([f0], [z0], np.array([[2.0 * np.pi * f0]]))
    t, u = multisine(5.0, RATE, 0.2, 10.0, n_periods=24, lead_in_s=10.0, seed=2)
    y, discrete = _simulate(a, b, c, u)
    rng = np.random.default_rng(3)
    sigma = 0.05
    est = estimate_frf((u, y + sigma * rng.standard_normal(y.shape)), RATE, block_s=5.0, window="boxcar", skip_s=10.0)
    ex = np.isfinite(est.H[:, 0, 0])
    n = int(5.0 * RATE)
    line = np.abs(np.fft.rfft(u[1000:1000 + n, 0]))[1:][: est.f_hz.size][ex]  # |U_k| per block
    signal = np.abs(discrete(est.f_hz[ex])[:, 0, 0] * line) ** 2
    expect = signal / (signal + n * sigma ** 2)  # white noise: n sigma^2 per DFT bin
    got = est.coherence[ex, 0, 0]
    assert 0.2 < expect.min() < 0.9  # the noise matters at some lines
    # 24 blocks: each estimate scatters by ~(1 - gamma^2) sqrt(2 / 24); the mean over 50 lines to 3 %
    assert np.mean(got - expect) == pytest.approx(0.0, abs=0.03)
    assert np.all(got < 1.0) and np.corrcoef(got, expect)[0, 1] > 0.9


def test_frf_scatter_and_modal_intervals_are_honest():
    """Monte Carlo: z-scores of H have unit RMS; 95 % intervals of f and zeta cover the truth."""
    f0, z0 = 3.0, 0.04
    a, b, c, _ = _modal_system([f0], [z0], np.array([[2.0 * np.pi * f0]]))
    t, u = multisine(5.0, RATE, 0.2, 12.0, n_periods=8, lead_in_s=10.0, seed=5)
    y, discrete = _simulate(a, b, c, u)
    rng = np.random.default_rng(6)
    err2, var, cover_f, cover_z = [], [], 0, 0
    trials = 30
    for _ in range(trials):
        est = estimate_frf((u, y + 0.2 * rng.standard_normal(y.shape)), RATE, block_s=5.0, window="boxcar",
                           skip_s=10.0)
        ex = np.isfinite(est.H[:, 0, 0])
        err = est.H[ex, 0, 0] - discrete(est.f_hz[ex])[:, 0, 0]
        err2.append(np.abs(err) ** 2)
        var.append(est.variance[ex, 0, 0])
        md = fit_modes(est).modes[0]
        cover_f += md.f_interval_hz[0] <= f0 <= md.f_interval_hz[1]
        cover_z += md.zeta_interval[0] <= z0 <= md.zeta_interval[1]
    # the variance formula is unbiased: mean squared error over mean estimated variance is 1 (30 x 60
    # errors, each |err|^2 exponential: the ratio scatters by about 3 %)
    assert np.mean(np.concatenate(err2)) / np.mean(np.concatenate(var)) == pytest.approx(1.0, abs=0.1)
    # 95 % intervals: at least 25 of 30 (a binomial(30, 0.95) falls below 25 with probability 0.2 %)
    assert cover_f >= 25 and cover_z >= 25


def test_two_dof_modal_system_with_two_inputs_at_once():
    f_true, z_true = np.array([1.5, 4.0]), np.array([0.04, 0.05])
    phi = np.array([[1.0, 0.8], [0.6, -1.1]]) * 2 * np.pi * 2.0  # mode shapes (rows: coordinates)
    a, b, c, closed = _modal_system(f_true, z_true, phi)
    # a 30 s lead-in: the slowest transient (1 / (zeta w) = 2.7 s) decays to 1e-5 before the blocks
    t, u = multisine(20.0, RATE, 0.1, 8.0, n_inputs=2, n_periods=2, lead_in_s=30.0, seed=7)
    y, discrete = _simulate(a, b, c, u)
    est = estimate_frf((u, y), RATE, block_s=20.0, window="boxcar", skip_s=30.0)
    # each input has its own lines; there, both of its FRFs equal the closed form of the sampled system
    for j in range(2):
        ex = np.isfinite(est.H[:, 0, j])
        assert 70 <= ex.sum() <= 90
        np.testing.assert_allclose(est.H[ex, :, j], discrete(est.f_hz[ex])[:, :, j], rtol=1e-4)
    assert not np.any(np.isfinite(est.H[:, :, 0]) & np.isfinite(est.H[:, :, 1]))  # no line estimated twice
    modes = fit_modes(est, n_modes=2).modes
    np.testing.assert_allclose([m.f_hz for m in modes], f_true, rtol=1e-3)  # exact data: background model only
    np.testing.assert_allclose([m.zeta for m in modes], z_true, rtol=1e-2)


def test_independent_random_inputs_are_separated_and_identical_ones_refused():
    a, b, c, _ = _modal_system([2.0], [0.1], np.array([[10.0], [6.0]]))  # 2 inputs, 2 outputs, one mode
    rng = np.random.default_rng(8)
    u = rng.standard_normal((12000, 2))
    y, discrete = _simulate(a, b, c, u)
    est = estimate_frf((u, y), RATE, block_s=10.0, window="hann")
    sel = (est.f_hz > 0.5) & (est.f_hz < 8.0)
    truth = discrete(est.f_hz[sel])
    # noise-free but random: leakage (Hann, blocks of a non-periodic signal) is the only error, which
    # averages like noise over the 23 blocks: under 1 % typically, under 10 % at the worst 5 %
    rel = np.abs(est.H[sel] - truth) / np.abs(truth)
    assert np.median(rel) < 0.01 and np.quantile(rel, 0.95) < 0.1
    with pytest.raises(NotIdentifiableError, match="told apart"):
        estimate_frf((np.column_stack((u[:, 0], u[:, 0])), y), RATE, block_s=10.0)


def test_linearised_frf_is_the_state_space_frf_about_the_equilibrium():
    p = arm_001().replace(gravity=(9.81, 3.0), damping=0.02, actuation_dead_time=0.01)
    u0 = np.array([200.0, -100.0, 300.0, 0.0, 150.0])
    q0 = equilibrium(p, u0)
    model = PlanarPCC(p)
    e0 = p.actuation.gain * u0
    # an equilibrium: 001 eq. (11) at rest
    np.testing.assert_allclose(p.stiffness * q0 + model.gravity(q0), model.actuation(q0, e0), atol=1e-12)
    a, b = model.linearize(q0, e0)  # another path: the full state-space Jacobians
    f = np.array([0.3, 1.0, 2.5, 7.0])
    s = 2j * np.pi * f
    act = p.actuation
    filt = act.gain * np.exp(-s[:, None] * act.dead_time) / (act.gamma * s[:, None] + 1) ** 2
    ss = np.stack([np.linalg.solve(sk * np.eye(10) - a, b)[:5] for sk in s]) * filt[:, None, :]
    scale = np.abs(ss).max()
    np.testing.assert_allclose(linearised_frf(p, f, u0), ss, rtol=1e-7, atol=1e-9 * scale)  # round-off of solves
    hold = linearised_frf(p, f, u0, hold_s=0.015) / linearised_frf(p, f, u0)
    np.testing.assert_allclose(hold, np.broadcast_to(((1 - np.exp(-0.015 * s)) / (0.015 * s))[:, None, None],
                                                     hold.shape), rtol=1e-9)
    lam = np.linalg.eigvals(a)
    lam = np.sort_complex(lam[lam.imag > 0])
    modes = linearised_modes(p, u0)
    np.testing.assert_allclose(sorted(md["f_hz"] for md in modes), np.sort(np.abs(lam)) / (2 * np.pi), rtol=1e-9)


def test_hanging_underdamped_arm_first_mode_within_target():
    """001's arm hanging (gravity along the straight arm), damping / 10: f1 within 1 %, zeta1 within 10 %."""
    from sysid.simulate.integrator import simulate

    p = arm_001().replace(gravity=(9.81, 0.0), damping=0.01066)
    truth = linearised_modes(p)[0]  # eigenvalues of the linearised true model
    assert truth["zeta"] < 0.1  # lightly damped
    t_u, u = multisine(20.0, RATE, 0.1, 8.0, n_inputs=5, rms=150.0, n_periods=3, lead_in_s=8.0, seed=3)
    u = np.round(u)  # whole encoder ticks
    q = simulate(p, t_u, u, t_out=t_u, derived=False).q
    rng = np.random.default_rng(11)
    q_meas = q + 0.007 * rng.standard_normal(q.shape)  # about what 0.3 deg mocap noise gives per segment
    est = estimate_frf((u, q_meas), RATE, block_s=20.0, window="boxcar", skip_s=8.0)
    mode = fit_modes(est).modes[0]
    assert mode.f_hz == pytest.approx(truth["f_hz"], rel=0.01)
    assert mode.zeta == pytest.approx(truth["zeta"], rel=0.10)
    # the mode's 95 % interval holds the truth (intervals are checked for coverage above)
    assert mode.f_interval_hz[0] <= truth["f_hz"] <= mode.f_interval_hz[1]
    assert mode.zeta_interval[0] <= truth["zeta"] <= mode.zeta_interval[1]

"""The temporal model's pieces: lagged features, the calibration-error penalty, the validated correction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sensing.sensors.features import calibration_penalty, lagged_features, penalised_ridge
from sensing.sensors.regressors import LaggedRidgeRegressor, TemporalRegressor
from sysid.errors import DataError

torch.set_num_threads(1)


def _ar_inputs(n: int, c: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(n, c))
    x = np.empty_like(e)
    x[0] = e[0]
    for k in range(1, n):  # smooth, correlated in time like sensor signals
        x[k] = 0.9 * x[k - 1] + e[k]
    return x / x.std(axis=0)


def test_lagged_features_are_the_delayed_samples_newest_first():
    z = np.arange(20.0)[:, None] * [1.0, 10.0]
    f = lagged_features(z, [0, 2, 5], squares=True)
    assert f.shape == (15, 12)
    k = 7  # row k is sample k + 5; columns: delay 0 (both channels), delay 2, delay 5, then the squares
    np.testing.assert_array_equal(f[k, :6], [12.0, 120.0, 10.0, 100.0, 7.0, 70.0])
    np.testing.assert_array_equal(f[k, 6:], f[k, :6] ** 2)


@pytest.mark.parametrize("squares", [False, True])
def test_the_calibration_penalty_is_the_mean_squared_change_under_small_calibration_errors(squares):
    delays, C = [0, 3, 6], 3
    z = _ar_inputs(600, C, seed=1)
    F0 = lagged_features(z, delays, squares=squares)
    fm, fs = F0.mean(axis=0), F0.std(axis=0)
    w = np.random.default_rng(2).normal(size=F0.shape[1])
    lin = lagged_features(z, delays, squares=False)
    for gain, offset in ((1e-4, 0.0), (0.0, 1e-4)):
        P = calibration_penalty(lin, len(delays), squares=squares, f_scale=fs, gain=gain, offset=offset, drift=0.0)
        # independent computation: perturb one channel at a time by +- one standard deviation of
        # its gain (or offset) error and average the squared change of the linear estimate
        total = 0.0
        for c in range(C):
            for sgn in (-1.0, 1.0):
                zp = z.copy()
                zp[:, c] = zp[:, c] * (1.0 + sgn * gain) + sgn * offset
                d = ((lagged_features(zp, delays, squares=squares) - fm) / fs - (F0 - fm) / fs) @ w
                total += 0.5 * np.mean(d * d)
        # the penalty is the first-order term; the second-order remainder is ~1e-4 relative
        assert w @ P @ w == pytest.approx(total, rel=1e-3)
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > -1e-12


def test_penalised_ridge_solves_its_normal_equations_and_picks_the_best_penalty():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(400, 5))
    Y = A @ rng.normal(size=(5, 2)) + rng.normal(0.0, 0.5, size=(400, 2)) + [1.0, -2.0]
    M = rng.normal(size=(5, 5))
    P = 0.1 * M @ M.T
    Av, Yv = A[:100] + rng.normal(0.0, 0.1, size=(100, 5)), Y[:100]
    alphas = (1e-6, 1e-2, 1.0)
    w, b, best, mse = penalised_ridge(A, Y, alphas, penalty=P, validation=(Av, Yv))
    Ac = A - A.mean(axis=0)
    # an independent solve of (AcᵀAc/n + alpha I + P) w = Acᵀ(Y - Ȳ)/n: agreement to rounding
    ref = np.linalg.solve(Ac.T @ Ac / 400 + alphas[best] * np.eye(5) + P, Ac.T @ (Y - Y.mean(axis=0)) / 400)
    np.testing.assert_allclose(w, ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b, Y.mean(axis=0) - A.mean(axis=0) @ w, rtol=1e-12)
    assert best == int(np.argmin(mse)) and mse[best] == pytest.approx(np.mean((Av @ w + b - Yv) ** 2), rel=1e-12)


def _plant(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two targets seen by four lagged, saturating sensors (two per target)."""
    y = np.cumsum(np.random.default_rng(seed).normal(0.0, 0.03, size=(n, 2)), axis=0)
    y = np.tanh(y - y.mean(axis=0))
    lag = np.empty_like(y)
    lag[0] = y[0]
    for k in range(1, n):  # a relaxing half with a time constant of 8 samples
        lag[k] = lag[k - 1] + (y[k] - lag[k - 1]) / 8.0
    s = 0.5 * y + 0.5 * lag
    x = np.c_[np.tanh(1.5 * s[:, 0]), -s[:, 0], np.tanh(1.5 * s[:, 1]), -s[:, 1]]
    return x + np.random.default_rng(seed + 1).normal(0.0, 0.01, size=x.shape), y


def test_the_correction_is_weighted_so_that_validation_never_gets_worse_than_the_base():
    x, y = _plant(2000, 0)
    xv, yv = _plant(1000, 10)
    m = TemporalRegressor(lags=6, stride=3, hidden=8, members=2, groups=2, max_epochs=4, batch_size=256,
                          progress=False)
    m.fit(x, y, validation=(xv, yv))
    assert np.all((m.beta_ >= 0.0) & (m.beta_ <= 1.0))
    # beta = 0 is among the weights tried: the model's validation error is at most the base's
    # (float32 forward pass: 1e-6 relative)
    assert m.val_mse_ <= m.base_val_mse_ * (1.0 + 1e-6)
    z = (m.predict(xv) - m.y_mean_) / m.y_scale_ - (yv - m.y_mean_) / m.y_scale_
    assert np.nanmean(z ** 2) == pytest.approx(m.val_mse_, rel=1e-4)  # predict() is the validated model
    # and it is at least as good as the lagged ridge on the same features on unseen data
    # (4 % slack: a different penalty grid and held-out noise)
    xt, yt = _plant(1500, 20)
    lr = LaggedRidgeRegressor(lags=6, stride=3).fit(x, y)
    W = m.window_
    e_t = np.sqrt(np.nanmean((m.predict(xt) - yt)[W:] ** 2))
    e_l = np.sqrt(np.nanmean((lr.predict(xt) - yt)[W:] ** 2))
    assert e_t <= 1.04 * e_l


def test_the_calibration_penalty_makes_the_model_robust_to_gain_errors():
    x, y = _plant(3000, 1)
    xv, yv = _plant(1500, 11)
    xt, yt = _plant(1500, 21)
    gains = np.array([1.1, 0.92, 0.9, 1.08])  # a new session's residual calibration errors (~9 %)
    # the penalty's effect at fixed features (a cubic term of its own undoes much of the tanh's
    # saturation, and with it most of what these gain errors cost)
    kw = {"lags": 6, "stride": 3, "members": 1, "hidden": 4, "max_epochs": 1, "progress": False, "degree": 2}
    errs = {}
    for sg in (0.0, 0.1):
        m = TemporalRegressor(**kw, augment_gain=sg).fit(x, y, validation=(xv, yv))
        base = m.module_
        with torch.no_grad():
            base.beta.zero_()  # compare the linear bases alone
        p = m.predict(xt * gains)
        errs[sg] = float(np.sqrt(np.nanmean((p - yt)[m.window_:] ** 2)))
    # the penalised base passes less of the gain errors on (this plant and these gains: 13 % less)
    assert errs[0.1] < 0.92 * errs[0.0]


def test_a_saved_model_of_the_old_layout_is_refused_with_a_reason():
    x, y = _plant(600, 2)
    m = TemporalRegressor(lags=3, stride=2, hidden=4, members=1, max_epochs=1, progress=False).fit(x, y)
    arrays = {k: v for k, v in m.state_arrays().items() if k not in ("net.coef", "net.beta")}
    with pytest.raises(DataError, match="train it again"):
        TemporalRegressor.from_state(m.get_params(), arrays)

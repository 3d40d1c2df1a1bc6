"""The lagged-input ridge baseline: a linear filter over past samples and their squares, penalty on the end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sensing.sensors.export import sliding_windows
from sensing.sensors.regressors import REGRESSORS, LaggedRidgeRegressor, RidgeRegressor, make_regressor
from sysid.errors import DataError, ParameterError

torch.set_num_threads(1)


def _lagged_system(n: int = 4000, seed: int = 0, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Two targets that are exact lagged (and squared) combinations of three correlated inputs."""
    rng = np.random.default_rng(seed)
    e = rng.normal(0.0, 1.0, size=(n, 3))
    x = np.empty_like(e)
    x[0] = e[0]
    for k in range(1, n):  # AR(1) with coefficient 0.8: samples 8 apart correlate by 0.17 only
        x[k] = 0.8 * x[k - 1] + e[k]
    y = np.full((n, 2), np.nan)
    # delays 0, 4 and 8 samples (stride 4): inside a window of lags=3
    y[8:, 0] = 1.0 * x[8:, 0] - 0.5 * x[4:-4, 1] + 0.25 * x[:-8, 2]
    y[8:, 1] = 0.3 * x[8:, 2] ** 2 - 0.7 * x[:-8, 0]
    return x + rng.normal(0.0, noise, size=x.shape), y


def test_it_is_registered_as_a_model_kind():
    assert REGRESSORS["lagged-ridge"] is LaggedRidgeRegressor
    m = make_regressor("lagged-ridge", lags=3, stride=4)
    assert m.window_ == 9 and m.delays == [0, 4, 8]


def test_a_lagged_quadratic_system_is_recovered_and_plain_ridge_cannot():
    x, y = _lagged_system()
    m = LaggedRidgeRegressor(lags=3, stride=4).fit(x, y)
    pred = m.predict(x)
    assert np.all(np.isnan(pred[: m.window_ - 1]))
    err = pred[m.window_ - 1:] - y[m.window_ - 1:]
    # the system is in the model's feature set and noiseless: only the chosen penalty biases it,
    # below 1 % of each target's spread
    assert np.all(np.sqrt(np.nanmean(err ** 2, axis=0)) < 0.01 * np.nanstd(y, axis=0))
    ridge = RidgeRegressor().fit(x, y)
    err_r = ridge.predict(x) - y
    assert np.all(np.sqrt(np.nanmean(err_r ** 2, axis=0)) > 0.1 * np.nanstd(y, axis=0))


def test_the_penalty_is_the_best_one_on_the_last_fifth_of_the_training_data():
    x, y = _lagged_system(n=1500, noise=0.3, seed=3)
    alphas = (1e-6, 1e-3, 1e-1, 10.0)
    m = LaggedRidgeRegressor(lags=3, stride=4, alphas=alphas, degree=2).fit(x, y)  # the squares only
    assert m.validation_mse_.shape == (1, len(alphas))  # one row per candidate degree
    assert float(m.alpha_) == alphas[int(np.argmin(m.validation_mse_[0]))]
    # recomputed independently: plain least squares on standardised features of the first 80 %
    # of the complete rows, scored on the last 20 %, for the chosen penalty
    z = (x - m.x_mean_) / m.x_scale_
    W, N = m.window_, x.shape[0]
    lin = np.concatenate([z[W - 1 - d:N - d] for d in (0, 4, 8)], axis=1)  # newest first, as documented
    F = np.concatenate([lin, lin ** 2], axis=1)
    Y = ((y - m.y_mean_) / m.y_scale_)[W - 1:]
    ok = np.all(np.isfinite(Y), axis=1)
    F, Y = F[ok], Y[ok]
    n_fit = int(round(0.8 * F.shape[0]))
    A = (F - m.f_mean_) / m.f_scale_
    a, b = A[:n_fit], Y[:n_fit]
    am, bm = a.mean(axis=0), b.mean(axis=0)
    w = np.linalg.solve((a - am).T @ (a - am) + float(m.alpha_) * n_fit * np.eye(a.shape[1]), (a - am).T @ (b - bm))
    mse = float(np.mean((A[n_fit:] @ w + (bm - am @ w) - Y[n_fit:]) ** 2))
    # two solutions of the same normal equations (eigendecomposition vs direct solve)
    assert mse == pytest.approx(m.validation_mse_.min(), rel=1e-6)


def test_the_exported_module_and_a_reload_give_the_same_predictions():
    x, y = _lagged_system(n=1200, noise=0.01)
    m = LaggedRidgeRegressor(lags=3, stride=4).fit([x[:600], x[600:]], [y[:600], y[600:]])
    with torch.no_grad():
        out = m.export_module()(torch.as_tensor(sliding_windows(x[:200], m.window_))).double().numpy()
    # float32 module against the float64 model: agreement to 1e-5 of the target scale
    np.testing.assert_allclose(out, m.predict(x[:200])[m.window_ - 1:], atol=1e-5 * float(m.y_scale_.max()))
    again = LaggedRidgeRegressor.from_state(m.get_params(), m.state_arrays())
    np.testing.assert_allclose(again.predict(x), m.predict(x), rtol=1e-12, equal_nan=True)


def test_bad_settings_and_too_little_data_are_refused():
    x, y = _lagged_system(n=300)
    with pytest.raises(ParameterError, match="lags"):
        LaggedRidgeRegressor(lags=0).fit(x, y)
    with pytest.raises(ParameterError, match="holdout_fraction"):
        LaggedRidgeRegressor(holdout_fraction=1.0).fit(x, y)
    with pytest.raises(DataError, match="shorter than the model's window"):
        LaggedRidgeRegressor(lags=8, stride=50).fit(x, y)
    with pytest.raises(DataError, match="need at least"):
        LaggedRidgeRegressor(lags=16, stride=1).fit(x[:60], y[:60])

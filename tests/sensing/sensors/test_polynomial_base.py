"""The linear bases' per-channel polynomial: degree chosen on validation, closed form, saved and exported."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sensing.sensors.features import degree_ridge, lagged_features, penalised_ridge, power_features
from sensing.sensors.regressors import LaggedRidgeRegressor, TemporalRegressor
from sysid.errors import ParameterError

torch.set_num_threads(1)

NOISE = 0.01  # target noise [target unit]
C3 = 0.5  # cubic coefficient of the target in the reading


def _cubic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A reading ``x ~ U(-1, 1)`` and a target that is a known cubic of it, plus white noise."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, 1))
    y = 0.3 + 0.8 * x - 0.4 * x ** 2 + C3 * x ** 3 + rng.normal(0.0, NOISE, size=(n, 1))
    return x, y


def test_power_features_are_the_powers_and_lower_degrees_lead():
    lin = np.array([[2.0, -1.0], [0.5, 3.0]])
    f = power_features(lin, 3)
    np.testing.assert_allclose(f, np.c_[lin, lin ** 2, lin ** 3], rtol=1e-15)
    z = np.arange(12.0).reshape(6, 2)
    f4 = lagged_features(z, [0, 2], degree=4)
    np.testing.assert_allclose(f4[:, :8], lagged_features(z, [0, 2], squares=True), rtol=1e-15)


def test_a_cubic_reading_is_inverted_to_the_noise_by_degree_3_but_not_by_degree_2():
    x, y = _cubic(4000, 0)
    xt, yt = _cubic(4000, 1)
    rmse = {}
    for d in (2, 3):
        m = LaggedRidgeRegressor(lags=1, degree=d).fit(x, y)
        rmse[d] = float(np.sqrt(np.mean((m.predict(xt) - yt) ** 2)))
    # degree 3 holds the truth: only the noise is left (4 coefficients from 3,200 samples add
    # ~0.1 % to it; 5 % covers the test set's sampling of the noise)
    assert rmse[3] == pytest.approx(NOISE, rel=0.05)
    # a quadratic misses the Legendre P3 part of C3 x³ on U(-1, 1): C3 (2/5) / sqrt(7) in RMS,
    # on top of the noise (10 %: the finite-sample fit and the test set's sampling)
    miss = C3 * 0.4 / np.sqrt(7.0)
    assert rmse[2] == pytest.approx(np.hypot(miss, NOISE), rel=0.1)
    # chosen on the held-back end of the training data, the degree is one that holds the cubic
    auto = LaggedRidgeRegressor(lags=1).fit(x, y)
    assert auto.degree_ >= 3 and auto.validation_mse_.shape == (4, len(auto.alphas))  # candidates 1-4


def test_degree_ridge_equals_a_direct_penalised_ridge_at_every_degree():
    rng = np.random.default_rng(4)
    lin = rng.normal(size=(500, 6))
    Y = np.tanh(lin[:, :2]) + 0.1 * rng.normal(size=(500, 2))
    lv, Yv = lin[400:], Y[400:]
    alphas = [1e-6, 1e-3, 1e-1]
    fit = degree_ridge(lin[:400], Y[:400], (lv, Yv), n_lags=2, degrees=(1, 2, 3), alphas=alphas, gain=0.05,
                       offset=0.02)
    for i, d in enumerate((1, 2, 3)):
        # the leading block of the highest degree's Gram matrix against features built at this degree
        A = power_features(lin[:400], d)
        fm, fs = A.mean(axis=0), A.std(axis=0)
        k = A.shape[1]
        P = _penalty(lin[:400], d, fs)
        _, _, _, mse = penalised_ridge((A - fm) / fs, Y[:400], alphas, penalty=P,
                                       validation=((power_features(lv, d) - fm) / fs, Yv))
        np.testing.assert_allclose(fit.val_mse[i], mse, rtol=1e-8)  # the same solves, to rounding
        if d == fit.degree:
            assert A.shape[1] == k and np.allclose(fit.penalty, P, rtol=1e-10, atol=1e-14)
    assert fit.val_mse.min() == pytest.approx(fit.val_mse[(1, 2, 3).index(fit.degree)].min(), rel=1e-12)


def _penalty(lin: np.ndarray, degree: int, f_scale: np.ndarray) -> np.ndarray:
    from sensing.sensors.features import calibration_penalty

    return calibration_penalty(lin, 2, squares=True, f_scale=f_scale, gain=0.05, offset=0.02, drift=0.0,
                               degree=degree)


def test_a_degree_4_temporal_model_survives_saving_and_export():
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.normal(0.0, 0.05, size=(800, 2)), axis=0)
    x = np.tanh(x - x.mean(axis=0))
    y = np.c_[x[:, 0] + x[:, 1] ** 3, x[:, 1]] + 0.01 * rng.normal(size=(800, 2))
    m = TemporalRegressor(lags=3, stride=2, hidden=4, members=1, max_epochs=1, progress=False, degree=4,
                          augment_gain=0.02).fit(x, y)
    assert m.degree_ == 4 and m.get_params()["degree"] == 4
    again = TemporalRegressor.from_state(m.get_params(), m.state_arrays())
    p = m.predict(x)
    np.testing.assert_allclose(again.predict(x), p, rtol=1e-6, atol=1e-6)  # the same float32 net
    W = m.window_
    win = torch.as_tensor(np.stack([x[k - W + 1:k + 1] for k in range(W - 1, 200)]), dtype=torch.float32)
    with torch.no_grad():
        out = m.export_module()(win).double().numpy()
    # the export's dense products against the eager net: float32 rounding of O(1) values
    np.testing.assert_allclose(out, p[W - 1:200], rtol=1e-4, atol=1e-4)


def test_a_bad_degree_is_refused_with_a_reason():
    x, y = _cubic(300, 2)
    with pytest.raises(ParameterError, match="degree"):
        LaggedRidgeRegressor(lags=1, degree=0).fit(x, y)
    with pytest.raises(ParameterError, match="squares=True"):
        LaggedRidgeRegressor(lags=1, squares=False, degree=3).fit(x, y)

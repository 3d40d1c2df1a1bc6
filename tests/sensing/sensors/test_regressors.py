"""Sensor regressors (ridge, static MLP, temporal model), the metrics, and the acceptance ratios."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from sensing.sensors.dataset import build_dataset
from sensing.sensors.features import lagged_features
from sensing.sensors.metrics import evaluate, moving_mask, plot_prediction, prediction_lag, r2_score, rmse
from sensing.sensors.regressors import (
    LaggedRidgeRegressor,
    MLPRegressor,
    RidgeRegressor,
    TemporalRegressor,
    make_regressor,
)
from sensing.sensors.sensorarm import simulate_sensor_arm
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError

torch.set_num_threads(1)


def _lagged_problem(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Targets seen through a sensor with a first-order lag on part of its response."""
    rng = np.random.default_rng(seed)
    steps = np.repeat(rng.uniform(-1, 1, size=(n // 100 + 1, 2)), 100, axis=0)[:n]
    y = np.empty_like(steps)
    y[0] = 0.0
    for k in range(1, n):  # a smooth approach to each step
        y[k] = y[k - 1] + 0.08 * (steps[k] - y[k - 1])
    lag = np.empty_like(y)
    lag[0] = y[0]
    for k in range(1, n):  # the sensor's relaxing part, time constant 10 samples
        lag[k] = lag[k - 1] + 0.1 * (y[k] - lag[k - 1])
    s = 0.5 * y + 0.5 * lag
    # two sensors per target, in groups: columns 0, 1 see target 0; columns 2, 3 target 1
    x = np.c_[s[:, 0], np.tanh(-s[:, 0]), s[:, 1], np.tanh(-s[:, 1])] + rng.normal(0.0, 1e-3, (n, 4))
    return x, y


# ------------------------------------------------------------------ ridge
def test_ridge_is_the_least_squares_solution_when_unpenalised():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(500, 4)) * [1.0, 2.0, 0.5, 3.0] + [1.0, -2.0, 0.0, 5.0]
    y = X @ rng.normal(size=(4, 2)) + rng.normal(0, 0.1, (500, 2)) + [0.3, -0.7]
    m = RidgeRegressor(alpha=0.0).fit(X, y)
    A = np.c_[X, np.ones(500)]
    ref = A @ np.linalg.lstsq(A, y, rcond=None)[0]
    # the same normal equations solved two ways: agreement to rounding (1e-10 on unit values)
    np.testing.assert_allclose(m.predict(X), ref, atol=1e-10)
    assert m.coef_.shape == (4, 2) and m.window_ == 1


def test_ridge_skips_missing_targets_per_column():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(400, 3))
    y = X @ np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    y_gappy = y.copy()
    y_gappy[::3, 0] = np.nan
    m = RidgeRegressor(alpha=0.0).fit(X, y_gappy)
    np.testing.assert_allclose(m.predict(X), y, atol=1e-10)  # noiseless: exact from the rows left


# ------------------------------------------------------------------ estimator conventions
@pytest.mark.parametrize("cls", [RidgeRegressor, MLPRegressor, TemporalRegressor])
def test_sklearn_conventions_and_input_checks(cls):
    x, y = _lagged_problem(600)
    small = {} if cls is RidgeRegressor else {"max_epochs": 2, "progress": False}
    if cls is TemporalRegressor:
        small.update(lags=3, stride=4, hidden=8, members=2)
    est = cls(**small)
    assert est.get_params()["max_epochs" if small else "alpha"] == (2 if small else 1e-4)
    with pytest.raises(NotIdentifiableError, match="not fitted"):
        est.predict(x)
    assert est.fit(x, y) is est
    assert not hasattr(cls(**small), "x_mean_")  # nothing learned in __init__
    with pytest.raises(ShapeError, match="trained on 4"):
        est.predict(x[:, :2])
    bad = x.copy()
    bad[10, 1] = np.nan
    with pytest.raises(DataError, match="finite"):
        cls(**small).fit(bad, y)
    const = x.copy()
    const[:, 2] = 0.5
    with pytest.raises(DataError, match="constant"):
        cls(**small).fit(const, y)
    rebuilt = cls.from_state(est.get_params(), est.state_arrays())
    np.testing.assert_array_equal(rebuilt.predict(x), est.predict(x))


def test_bad_hyperparameters_are_reported_at_fit():
    x, y = _lagged_problem(300)
    with pytest.raises(ParameterError, match="learning_rate"):
        MLPRegressor(learning_rate=-1.0).fit(x, y)
    with pytest.raises(ParameterError, match="groups=3"):
        TemporalRegressor(groups=3, max_epochs=1).fit(x, y)
    with pytest.raises(ParameterError, match="members"):
        TemporalRegressor(members=0).fit(x, y)
    with pytest.raises(ParameterError, match="unknown"):
        make_regressor("gru")


def test_torch_models_are_deterministic_and_report_progress():
    x, y = _lagged_problem(800)
    seen = []
    tiny = {"lags": 3, "stride": 4, "hidden": 8, "members": 2, "max_epochs": 3, "patience": 5, "progress": False}
    a = TemporalRegressor(**tiny, seed=5).fit(x, y, validation=(x, y),
                                               callback=lambda e, tr, vl: seen.append((e, tr, vl)))
    b = TemporalRegressor(**tiny, seed=5).fit(x, y, validation=(x, y))
    np.testing.assert_array_equal(a.predict(x), b.predict(x))
    assert [s[0] for s in seen] == [1, 2, 3]
    assert a.history_ == [tuple(s) for s in seen]
    c = TemporalRegressor(**tiny, seed=6).fit(x, y, validation=(x, y))
    assert not np.array_equal(a.predict(x), c.predict(x))


def test_early_stopping_keeps_the_best_validation_weights():
    x, y = _lagged_problem(1500)
    xv, yv = _lagged_problem(800, seed=1)
    m = MLPRegressor(hidden_sizes=(16,), max_epochs=40, patience=3, learning_rate=3e-2, progress=False)
    m.fit(x, y, validation=(xv, yv))
    val = [h[2] for h in m.history_]
    assert m.best_val_loss_ == min(val) and m.history_[m.best_epoch_ - 1][2] == min(val)
    assert m.n_epochs_ <= m.best_epoch_ + 3
    z = (m.predict(xv) - m.y_mean_) / m.y_scale_ - (yv - m.y_mean_) / m.y_scale_
    # the kept weights reproduce the best validation loss (float32 forward pass)
    assert np.mean(z**2) == pytest.approx(m.best_val_loss_, rel=1e-4)


def test_temporal_model_is_causal_and_groups_are_independent():
    X, Y = _lagged_problem(700)  # 4 columns -> 2 groups of 2, one target each
    m = TemporalRegressor(lags=4, stride=5, hidden=8, members=2, groups=2, max_epochs=2, progress=False).fit(X, Y)
    W = m.window_
    assert W == 1 + 3 * 5 and m.delays == [0, 5, 10, 15]
    p = m.predict(X)
    assert np.all(np.isnan(p[: W - 1])) and np.all(np.isfinite(p[W - 1:]))
    k = 400
    X2 = X.copy()
    X2[k:, :] += 1.0
    p2 = m.predict(X2)
    np.testing.assert_array_equal(p2[:k], p[:k])  # the future does not change the past
    assert not np.allclose(p2[k:], p[k:])
    X3 = X.copy()
    X3[:, 2:] += 1.0  # only group 2's inputs change: group 1's correction stays, the shared base moves
    with torch.no_grad():
        c, c3 = (m.module_.correction(torch.as_tensor(lagged_features((a - m.x_mean_) / m.x_scale_, m.delays,
                                                                      squares=False), dtype=torch.float32)).numpy()
                 for a in (X, X3))
    np.testing.assert_array_equal(c3[:, :, 0], c[:, :, 0])
    assert not np.allclose(c3[:, :, 1], c[:, :, 1])


def test_temporal_model_undoes_a_sensor_lag_that_static_models_cannot():
    x, y = _lagged_problem(4000)
    xv, yv = _lagged_problem(2000, seed=1)
    xt, yt = _lagged_problem(2000, seed=2)
    r = RidgeRegressor().fit(x, y)
    t = TemporalRegressor(lags=8, stride=4, max_epochs=20, progress=False).fit(x, y, validation=(xv, yv))
    skip = t.window_ - 1
    e_r = rmse(yt[skip:], r.predict(xt)[skip:]).mean()
    e_t = rmse(yt[skip:], t.predict(xt)[skip:]).mean()
    # the static map of a half-lagged sensor is wrong by half the relaxation's deficit during every
    # transition; the causal window (29 samples, 3 time constants) can invert it (this seed: >10x)
    assert e_t < e_r / 2.5


# ------------------------------------------------------------------ metrics
def test_lag_of_a_delayed_copy_is_its_delay_to_a_small_fraction_of_a_sample():
    t = np.arange(0.0, 20.0, 0.005)
    y = np.c_[np.sin(2 * np.pi * 0.7 * t) + 0.3 * np.sin(2 * np.pi * 1.9 * t), np.cos(2 * np.pi * 1.3 * t)]
    for delay in (0.0, 0.0123, -0.0071):
        tt = t - delay
        p = np.c_[np.sin(2 * np.pi * 0.7 * tt) + 0.3 * np.sin(2 * np.pi * 1.9 * tt), np.cos(2 * np.pi * 1.3 * tt)]
        pooled, per = prediction_lag(y, p, 0.005)
        # parabolic refinement of a smooth peak: error well below 0.1 of the 5 ms step
        assert pooled == pytest.approx(delay, abs=2e-4)
        np.testing.assert_allclose(per, delay, atol=2e-4)


def test_rmse_r2_and_moving_phases_on_known_signals():
    rng = np.random.default_rng(4)
    y = rng.normal(size=(1000, 2))
    e = rng.normal(0, 0.1, (1000, 2))
    np.testing.assert_allclose(rmse(y, y + e), np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)
    sst = np.sum((y - y.mean(axis=0)) ** 2, axis=0)
    np.testing.assert_allclose(r2_score(y, y + e), 1 - np.sum(e**2, axis=0) / sst, rtol=1e-12)
    # a ramp (moving at 2 sigma per second) then a hold
    t = np.arange(0, 4, 0.01)
    r = np.where(t < 2, t, 2.0)[:, None]
    mov = moving_mask(r, 0.01, threshold=0.5, scale=np.array([1.0]))
    assert mov[20:180].all() and not mov[220:].any()


def test_evaluate_and_plot_on_blocks():
    t = np.arange(0, 10, 0.005)
    y = np.c_[np.sin(t), np.cos(2 * t)]
    p = y + 0.01
    m = evaluate([y, y], [p, p], rate_hz=200.0, names=["a", "b"], units=["m", "N"], skip=10)
    np.testing.assert_allclose(m.rmse, 0.01, rtol=1e-9)
    assert m.n_samples == 2 * (len(t) - 10) and abs(m.lag_s) < 1e-4
    d = m.to_dict()
    assert d["units"] == {"a": "m", "b": "N"} and set(d["rmse"]) == {"a", "b"}
    fig = plot_prediction(t, y, {"model": p}, names=["a", "b"], units=["m", "N"])
    assert len(fig.axes) == 2


# ------------------------------------------------------------------ acceptance
@pytest.mark.slow
def test_acceptance_on_held_out_sessions_of_the_sensorised_arm():
    """Reduced version of the benchmark (4 x 40 s of training data instead of 8 x 60 s).

    The sessions share one clock relation (the sensor logger 80 ms ahead of the mocap in every
    session): the held-out session is aligned with the training sessions' offset, never its own.
    """
    def one_clock(rec):
        s = rec["/sensors/raw"]
        shift = round((0.080 - rec.metadata["truth"]["clock_offset_s"]) * 1e9)
        return rec.with_channels({"/sensors/raw": replace(s, t_ns=s.t_ns + shift)})

    train = {f"r{i}": one_clock(simulate_sensor_arm(None, 40.0, seed=i)) for i in range(4)}
    held = {"h": one_clock(simulate_sensor_arm(None, 40.0, seed=100))}
    ds = build_dataset(train, holdout=held, fractions=(0.8, 0.2, 0.0))
    assert ds.clock_offsets["h"].source == "training" and ds.clock_offset_s is not None
    (xs, ys), val, (xt, yt) = ds.xy("train"), ds.xy("validation"), ds.xy("test")
    opts = {"rate_hz": ds.rate_hz, "skip": ds.window - 1}
    ridge = evaluate(yt, RidgeRegressor().fit(xs, ys).predict(xt), **opts)
    lagged = evaluate(yt, LaggedRidgeRegressor().fit(xs, ys).predict(xt), **opts)
    mlp = evaluate(yt, MLPRegressor(groups=3, progress=False).fit(xs, ys, validation=val).predict(xt), **opts)
    tcn_model = TemporalRegressor(groups=3, max_epochs=60, progress=False).fit(xs, ys, validation=val)
    tcn = evaluate(yt, tcn_model.predict(xt), **opts)
    # the order the models must keep on every benchmark: temporal (at most) the lagged ridge, both
    # below ridge and MLP.  The temporal base is the lagged ridge's polynomial base, and its
    # correction is weighted on the validation blocks, so that it is never worse there; held out, on
    # this half-size data set, it can lose a little of what it gains there (measured: 0.5 %), so 2 %
    assert tcn.overall_nrmse <= 1.02 * lagged.overall_nrmse
    assert lagged.overall_nrmse < min(ridge.overall_nrmse, mlp.overall_nrmse)
    # with half the benchmark's data the temporal model reaches 0.56x ridge (0.35x on 8 x 60 s,
    # benchmarks/sensor.py); 0.6 leaves room for platform rounding only
    assert tcn.overall_nrmse <= 0.6 * ridge.overall_nrmse
    assert abs(tcn.lag_s) <= 0.010
    # the gain is largest where the static maps fail: while the arm moves (this data: 0.75x)
    assert tcn.overall_nrmse_moving <= 0.8 * mlp.overall_nrmse_moving

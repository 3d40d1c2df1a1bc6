"""Sandwich (HAC) intervals and the mismatch diagnosis, against closed forms and Monte Carlo truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from sysid.errors import ParameterError, ShapeError
from sysid.identify import mismatch
from sysid.identify.mismatch import (
    andrews_bandwidth,
    held_out_check,
    mismatch_diagnosis,
    record_consistency,
    sandwich_covariance,
    score_series,
)


def ar1(rng: np.random.Generator, shape: tuple[int, int], rho: float) -> np.ndarray:
    """Stationary AR(1) rows with unit innovations (closed-form variance 1 / (1 - rho^2))."""
    e = rng.standard_normal(shape)
    e[:, 0] /= math.sqrt(1.0 - rho**2)
    return lfilter([1.0], [1.0, -rho], e, axis=1)


def test_sandwich_is_the_kernel_weighted_sum_of_score_products():
    """Against the definition written out term by term: per record, lags weighted 1 - l/S."""
    rng = np.random.default_rng(0)
    n_t, width = (7, 5), 2
    jac = rng.standard_normal((2 * sum(n_t), 3))
    r = rng.standard_normal(2 * sum(n_t))
    blocks = [2 * n for n in n_t]
    s_bw = 3.5  # lags 1, 2, 3 with weights 1 - l/3.5
    out = sandwich_covariance(jac, r, blocks, width=width, bandwidth=s_bw)
    meat = np.zeros((3, 3))
    start = 0
    for n in n_t:
        g = [sum(jac[start + 2 * t + k] * r[start + 2 * t + k] for k in range(width)) for t in range(n)]
        for t in range(n):
            for u in range(n):
                lag = abs(t - u)
                if lag < s_bw:
                    meat += (1.0 - lag / s_bw) * np.outer(g[t], g[u])
        start += 2 * n
    bread = np.linalg.inv(jac.T @ jac)
    expect = bread @ meat @ bread * r.size / (r.size - 3)
    np.testing.assert_allclose(out["cov"], expect, rtol=1e-12)  # the same sums in another order
    assert out["max_lag"] == 3
    # scores per time sample: outputs of one instant summed (their correlation kept)
    g = score_series(jac, r, blocks, width)
    assert [a.shape for a in g] == [(7, 3), (5, 3)]
    with pytest.raises(ShapeError, match="blocks"):
        sandwich_covariance(jac, r, [10, 10], width=width)
    with pytest.raises(ParameterError, match="bandwidth"):
        sandwich_covariance(jac, r, blocks, width=width, bandwidth=0.5)


def test_andrews_bandwidth_follows_the_closed_form_for_ar1_scores():
    """S = 1.1447 (alpha T)^(1/3) with alpha = 4 rho^2 / ((1 - rho)^2 (1 + rho)^2) (Andrews 1991)."""
    rng = np.random.default_rng(1)
    rho, n = 0.5, 20_000
    g = ar1(rng, (2, n), rho).T  # two components with the same rho
    alpha = 4 * rho**2 / ((1 - rho) ** 2 * (1 + rho) ** 2)
    expect = 1.1447 * (alpha * n) ** (1 / 3)
    # rho is estimated to ~1/sqrt(n) = 0.007; S moves by (2/3) d(log alpha)/d(rho) ~ 2.3 per unit rho: ~2 %
    assert andrews_bandwidth([g]) == pytest.approx(expect, rel=0.05)
    # white scores: rho ~ 0, S at its floor of 1 (no lag) to a few samples
    assert 1.0 <= andrews_bandwidth([rng.standard_normal((n, 2))]) < 3.0
    # capped at the shortest record
    assert andrews_bandwidth([ar1(rng, (1, 50), 0.97).T, ar1(rng, (1, 20), 0.97).T]) <= 20


def test_hac_intervals_cover_under_ar1_noise_where_the_classic_ones_do_not():
    """Monte Carlo: y = b0 + b1 x + e with AR(1) x and e (rho 0.5 each), N = 2000, 800 replications.

    The classic intervals' coverage follows from the closed-form variance inflation of OLS under
    AR(1) errors: (1 + rho_e) / (1 - rho_e) = 3 for the intercept, (1 + rho_x rho_e) / (1 - rho_x rho_e)
    = 5/3 for the slope, so 2 Phi(1.96 / sqrt(3)) - 1 = 74.2 % and 2 Phi(1.96 / sqrt(5/3)) - 1 = 87.1 %.
    The sandwich intervals should cover 95 %.
    """
    rng = np.random.default_rng(1)
    n, reps, rho = 2000, 800, 0.5
    xs, es = ar1(rng, (reps, n), rho), ar1(rng, (reps, n), rho)
    truth = np.array([1.0, 2.0])
    hit_classic = np.zeros(2)
    hit_hac = np.zeros(2)
    for x, e in zip(xs, es):
        jac = np.column_stack([np.ones(n), x])
        b, *_ = np.linalg.lstsq(jac, jac @ truth + e, rcond=None)
        r = jac @ b - (jac @ truth + e)
        classic = (r @ r) / (n - 2) * np.linalg.inv(jac.T @ jac)
        hac = sandwich_covariance(jac, r)["cov"]
        hit_classic += np.abs(b - truth) <= 1.96 * np.sqrt(np.diag(classic))
        hit_hac += np.abs(b - truth) <= 1.96 * np.sqrt(np.diag(hac))
    cov_classic, cov_hac = hit_classic / reps, hit_hac / reps
    # binomial spread of a coverage estimate over 800 replications: sqrt(p (1 - p) / 800) = 0.77 % at
    # p = 0.95, 1.2-1.6 % at p = 0.87-0.74; tolerances are 3 of those.  (Newey-West intervals are
    # known to cover slightly less than nominal at finite N; here that bias is ~1 %, inside the band.)
    sd95 = math.sqrt(0.95 * 0.05 / reps)
    assert np.all(np.abs(cov_hac - 0.95) <= 3 * sd95), cov_hac
    expect_classic = 2 * stats.norm.cdf(1.96 / np.sqrt([3.0, 5.0 / 3.0])) - 1
    sd_c = np.sqrt(expect_classic * (1 - expect_classic) / reps)
    np.testing.assert_array_less(np.abs(cov_classic - expect_classic), 3 * sd_c + 0.01)  # +1 %: finite-N terms
    assert np.all(cov_classic < 0.95 - 3 * sd95)  # the classic ones under-cover


def test_record_consistency_is_chi_squared_when_records_agree_and_flags_when_one_differs():
    """Three records of a linear regression: E[statistic] = dof = 3 x 2 - 2 = 4 under the null."""
    rng = np.random.default_rng(2)
    sizes, reps = [60, 80, 100], 400
    x = [np.column_stack([np.ones(s), rng.standard_normal(s)]) for s in sizes]
    jac = np.vstack(x)
    stats_null, p_null = [], []
    for _ in range(reps):
        y = jac @ [1.0, 2.0] + rng.standard_normal(jac.shape[0])
        b, *_ = np.linalg.lstsq(jac, y, rcond=None)
        r = jac @ b - y
        out = record_consistency(jac, r, sizes, float(r @ r) / (r.size - 2))
        stats_null.append(out["statistic"])
        p_null.append(out["p_value"])
    assert out["dof"] == 4
    # chi-squared(4) has sd sqrt(8): the mean of 400 is within 3 x sqrt(8 / 400) = 0.42 of 4 (the
    # estimated sigma^2 adds ~1 % of spread)
    assert np.mean(stats_null) == pytest.approx(4.0, abs=0.45)
    assert np.mean(np.array(p_null) < 0.05) == pytest.approx(0.05, abs=3 * math.sqrt(0.05 * 0.95 / reps))
    # one record with a slope of 3 instead of 2 (7.7 of its standard errors, 1/sqrt(60)): rejected
    y = jac @ [1.0, 2.0] + rng.standard_normal(jac.shape[0])
    y[:60] += 1.0 * x[0][:, 1]
    b, *_ = np.linalg.lstsq(jac, y, rcond=None)
    r = jac @ b - y
    assert record_consistency(jac, r, sizes, float(r @ r) / (r.size - 2))["p_value"] < 1e-6
    assert record_consistency(jac, r, [r.size], 1.0) is None  # one record: nothing to compare


def test_diagnosis_of_white_noise_and_of_a_smooth_model_error():
    """Residuals = noise (no flag) against residuals = noise + a slow sine the model lacks (flagged)."""
    rng = np.random.default_rng(3)
    n, width, sigma = 400, 2, 2e-3
    t = np.arange(n) / 100.0
    jac = np.column_stack([np.ones(n * width), np.repeat(t, width)])
    noise = sigma * rng.standard_normal(2 * n * width)
    nv = [np.full(width, sigma**2)] * 2
    jj = np.vstack([jac, jac])
    ok = mismatch_diagnosis(jj, noise, [n * width] * 2, width, sigma2=float(noise @ noise) / noise.size,
                            noise_var=nv, names=["a", "b"])
    assert not ok["model_mismatch"] and ok["model_mismatch_reasons"] == []
    # the noise variance ratio of white noise: 1 within its spread sqrt(2 / 800) = 5 % (x 3)
    np.testing.assert_allclose(ok["mismatch"]["noise_variance_ratio"], 1.0, atol=0.15)
    bad_r = noise + np.tile(np.repeat(3 * sigma * np.sin(2 * np.pi * 0.7 * t), width), 2)
    bad = mismatch_diagnosis(jj, bad_r, [n * width] * 2, width, sigma2=float(bad_r @ bad_r) / bad_r.size,
                             noise_var=nv)
    assert bad["model_mismatch"]
    assert any("not white" in x for x in bad["model_mismatch_reasons"])
    assert any("measurement noise variance" in x for x in bad["model_mismatch_reasons"])
    # the sandwich widens where the residuals are coloured: the std of the slope by several times
    hac = sandwich_covariance(jj, bad_r, [n * width] * 2, width=width)
    classic = float(bad_r @ bad_r) / (bad_r.size - 2) * np.linalg.inv(jj.T @ jj)
    assert math.sqrt(hac["cov"][1, 1] / classic[1, 1]) > 3.0


def test_held_out_check_compares_rmse_per_output():
    assert held_out_check([1e-3, 2e-3], [1.1e-3, 2.2e-3])["passes"]
    out = held_out_check([1e-3, 2e-3], [1.1e-3, 3e-3])
    assert not out["passes"] and out["ratio"][1] == pytest.approx(1.5)
    assert mismatch.HELD_OUT_RATIO_MAX == pytest.approx(1.3)
    with pytest.raises(ShapeError, match="one value per output"):
        held_out_check([1e-3], [1e-3, 2e-3])

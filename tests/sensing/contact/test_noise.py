"""The residual noise model and the chi-square thresholds, against closed forms and simulated noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special
from scipy.signal import lfilter
from scipy.stats import f as f_dist

from sensing.contact.noise import ResidualNoise, Thresholds, calibrate_thresholds, chi2_levels, statistic
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError

DT = 0.01  # [s] sample spacing of the simulated residuals


def ar1_noise(rng: np.random.Generator, n_samples: int, rho: float, chol: np.ndarray) -> np.ndarray:
    """``x_k = rho x_{k-1} + sqrt(1 - rho^2) w_k`` per component (stationary, unit variance), mixed by ``chol``."""
    w = rng.normal(size=(n_samples, chol.shape[0]))
    c = math.sqrt(1.0 - rho * rho)
    # started from the stationary distribution: x_0 = w_0, then the recursion (scipy's lfilter)
    x = lfilter([c], [1.0, -rho], w, axis=0, zi=w[:1] * (1.0 - c))
    return x[0] @ chol.T


CHOL = np.array([[2.0, 0.0, 0.0], [0.5, 1.0, 0.0], [-0.3, 0.2, 0.5]]) * 1e-3  # [N m] a correlated covariance


def test_ar1_noise_gives_its_closed_form_statistics():
    rng = np.random.default_rng(0)
    rho = 0.8
    r = ar1_noise(rng, 60_000, rho, CHOL) + [0.01, -0.02, 0.003]
    t = np.arange(r.shape[0]) * DT
    nz = ResidualNoise.from_residual(t, r)
    # sampling errors over 60 000 samples: sd(rho_hat) ~ sqrt((1 - rho^2) / (3 N)) = 1.4e-3 (three
    # components pooled); the derived sums amplify it by at most ~10, so 2 % on b and a, 0.01 on rho
    assert nz.acf[0] == pytest.approx(rho, abs=0.01)
    assert nz.ar.size >= 1 and nz.ar[0] == pytest.approx(rho, abs=0.02)
    assert nz.bartlett == pytest.approx((1 + rho**2) / (1 - rho**2), rel=0.03)  # 1 + 2 sum rho^2l
    assert nz.mean_factor == pytest.approx((1 + rho) / (1 - rho), rel=0.05)  # 1 + 2 sum rho^l
    assert nz.innovation_ratio == pytest.approx(1 - rho**2, rel=0.03)
    # the covariance: relative sd of a variance estimate sqrt(2 b / N) = 1.5 %: 6 % on each entry
    np.testing.assert_allclose(nz.covariance, CHOL @ CHOL.T, rtol=0, atol=0.06 * np.abs(CHOL @ CHOL.T).max())
    assert nz.dof == pytest.approx(nz.count / nz.bartlett - 1, rel=1e-12)


def test_statistics_of_pieces_add_up_and_round_trip():
    rng = np.random.default_rng(1)
    r = ar1_noise(rng, 3000, 0.6, CHOL)
    t = np.arange(3000) * DT
    t[1500:] += 1.0  # a gap: no lag product may span it
    whole = ResidualNoise.from_residual(t, r)
    a = ResidualNoise.from_residual(t[:1500], r[:1500])
    b = ResidualNoise.from_residual(t[1500:], r[1500:])
    # sums about a common shift: sum(x) over the pieces = N (mean - shift); lag pairs never cross the gap
    assert whole.count == a.count + b.count
    assert np.array_equal(whole.lag_count, a.lag_count + b.lag_count)
    np.testing.assert_allclose(whole.mean, (a.count * a.mean + b.count * b.mean) / whole.count, rtol=1e-12)
    back = ResidualNoise.from_dict(whole.to_dict())
    np.testing.assert_array_equal(back.covariance, whole.covariance)
    assert back.dof == whole.dof
    with pytest.raises(FileFormatError, match="residual-noise"):
        ResidualNoise.from_dict({"count": 3})
    with pytest.raises(ShapeError, match="tau must be"):
        ResidualNoise.from_residual(t, r[:10])


def test_thresholds_approach_the_chi_square_quantile_with_data_and_wait_without():
    rng = np.random.default_rng(2)
    r = ar1_noise(rng, 200_000, 0.5, CHOL)
    t = np.arange(r.shape[0]) * DT
    long = Thresholds.chi2(ResidualNoise.from_residual(t, r), false_alarm_per_s=1e-3)
    lev = long.levels
    # with nu ~ 1.2e5 the Hotelling quantile is the chi-square one to a few parts in 1e4
    assert long.chi2_on == pytest.approx(special.chdtri(3, lev["p_sample"]), rel=2e-3)
    assert 1.0 <= lev["clump"] < 2.0 and lev["p_sample"] == pytest.approx(1e-3 * DT * lev["clump"], rel=1e-9)
    # per-segment values: the deviation of one component alone that reaches the threshold
    prec = np.diag(np.linalg.inv(long.noise.covariance))
    np.testing.assert_allclose(long.values, np.sqrt(long.chi2_on / prec), rtol=1e-12)
    short = Thresholds.chi2(ResidualNoise.from_residual(t[:200], r[:200]), false_alarm_per_s=1e-3)
    # 2 s: Hotelling's quantile with the closed-form degrees of freedom of AR(1) noise,
    # nu = N (1 - rho^2) / (1 + rho^2) - 1 and m = N (1 - rho) / (1 + rho); the estimated
    # autocorrelation of 200 samples is off by ~0.05, which moves the threshold by a few per cent
    nu, m, p = 200 * 0.75 / 1.25 - 1, 200 * 0.5 / 1.5, short.levels["p_sample"]
    closed = (1 + 1 / m) * nu * 3 / (nu - 2) * f_dist.isf(p, 3, nu - 2)
    assert short.armed and short.chi2_on == pytest.approx(closed, rel=0.1)
    assert short.chi2_on > 1.1 * long.chi2_on  # inflated for its uncertainty
    # four samples cannot fix a 3 x 3 covariance: nu - n + 1 < 2 even if they were independent
    tiny = Thresholds.chi2(ResidualNoise.from_residual(t[:4], r[:4]))
    assert not tiny.armed and math.isinf(tiny.chi2_on) and np.all(np.isinf(tiny.values))
    back = Thresholds.from_dict(short.to_dict())
    assert back.chi2_on == pytest.approx(short.chi2_on, rel=1e-12) and back.method == "chi2"


def test_hotelling_thresholds_keep_their_exceedance_probability_after_short_calibrations():
    # many independent 3-s calibrations of white noise (rho = 0), each followed by fresh samples:
    # the predictive (Hotelling) threshold is exceeded with the target probability; the plain
    # chi-square quantile with the estimated covariance is exceeded far more often
    rng = np.random.default_rng(3)
    n_rep, n_cal, n_new = 400, 300, 200
    p_target = 0.01
    hits_h = hits_c = 0
    for _ in range(n_rep):
        r = rng.normal(size=(n_cal + n_new, 3)) @ CHOL.T
        t = np.arange(r.shape[0]) * DT
        # the Gaussian-Hotelling law alone (calibrate_thresholds would add the window's tail floor)
        thr = Thresholds.chi2(ResidualNoise.from_residual(t[:n_cal], r[:n_cal]), p_target / DT, 0.2)
        d = statistic(r[n_cal:], thr)
        hits_h += int(np.count_nonzero(d >= thr.chi2_on))
        hits_c += int(np.count_nonzero(d >= special.chdtri(3, thr.levels["p_sample"])))
    frac_h = hits_h / (n_rep * n_new)
    frac_c = hits_c / (n_rep * n_new)
    p = thr.levels["p_sample"]  # = p_target (white noise: clump factor ~1)
    assert p == pytest.approx(p_target, rel=0.05)
    # the exceedances of one calibration are correlated through its estimate: the effective count
    # is about n_rep; 4 sd of a binomial over n_rep with the spread of p between calibrations
    # (about 0.6 p at nu ~ 300) gives a bound of ~0.25 p
    assert frac_h == pytest.approx(p, rel=0.3)
    assert frac_c > frac_h  # the plain quantile is optimistic


def test_up_crossings_meet_the_wanted_rate_on_correlated_noise():
    # a strongly low-passed residual (rho = 0.9): exceeding samples come in clumps; the threshold is
    # set so that up-crossings (event starts), not samples, meet the rate
    rng = np.random.default_rng(4)
    rho, rate = 0.9, 2.0  # [1/s] wanted up-crossings: a high rate keeps the count large and the test cheap
    r = ar1_noise(rng, 400_000, rho, CHOL)
    t = np.arange(r.shape[0]) * DT
    thr = Thresholds.chi2(ResidualNoise.from_residual(t, r), false_alarm_per_s=rate)
    above = statistic(r, thr) >= thr.chi2_on
    ups = int(np.count_nonzero(above[1:] & ~above[:-1]))
    expected = rate * (t[-1] - t[0])
    assert thr.levels["clump"] > 1.5  # the clumps are real at this correlation
    # Poisson sd sqrt(8000) ~ 1.1 %; the threshold's own estimate (nu ~ 4e4) moves the rate by ~2 %: 8 %
    assert ups == pytest.approx(expected, rel=0.08)


def test_bad_inputs_say_what_is_wrong():
    t = np.arange(100) * DT
    with pytest.raises(ParameterError, match="method"):
        calibrate_thresholds(t, np.zeros((100, 2)), method="median")
    with pytest.raises(DataError, match="covariance is singular"):
        calibrate_thresholds(t, np.zeros((100, 2)))
    nz = ResidualNoise.from_residual(t, np.random.default_rng(5).normal(size=(100, 2)))
    with pytest.raises(ParameterError, match="false_alarm_per_s"):
        chi2_levels(nz, 0.0)
    with pytest.raises(ParameterError, match="release_p"):
        chi2_levels(nz, 1e-3, release_p=0.9)

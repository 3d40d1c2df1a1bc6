"""Offline re-estimate of an event's plateau and peak force from a residual with known force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from sensing.contact.records import ContactEvent
from sensing.contact.refine import refine_forces, window_covariance
from sysid.errors import DataError
from sysid.model.params import arm_001
from sysid.model.planar import PlanarPCC


def _event(seg: int, arc: float, a: float, b: float) -> ContactEvent:
    return ContactEvent(start_s=a, end_s=b, segment=seg, arc_length_m=arc, peak_time_s=a, peak_force_N=(0.0, 0.0),
                        mean_force_N=(0.0, 0.0), peak_force_norm_N=0.0, point_m=(0.0, 0.0), condition=1.0,
                        peak_ratio=1.0, peak_tau_Nm=(0.0,) * 5, segment_by_threshold=seg, isolation="decided")


def test_plateau_and_peak_of_a_known_force_through_the_contact_jacobian():
    params = arm_001()
    model = PlanarPCC(params)
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 6.0, 0.01)
    q = 0.3 * np.sin(np.outer(t, [0.5, 0.7, 0.9, 1.1, 1.3]))
    seg, arc = 4, 0.05
    # a trapezoid: 0.2 s ramps, 1 s at (0.2, -0.4) N, then zero
    shape = np.clip(np.minimum((t - 2.0) / 0.2, (3.4 - t) / 0.2), 0.0, 1.0)
    force = shape[:, None] * np.array([0.2, -0.4])
    tau = np.einsum("nij,ni->nj", model.jacobian(q, seg, arc), force)
    offset = np.array([1e-3, -2e-3, 0.5e-3, 0.0, 1e-3])
    noisy = tau + offset + rng.normal(0.0, 0.5e-3, tau.shape)
    ev = refine_forces(params, [_event(seg, arc, 2.0, 3.4)], t, q, noisy, rcond=0.0, source="test")[0]
    true_mean = force[(t >= 2.0) & (t <= 3.4)].mean(axis=0)
    # 141 samples of 0.5 mN m noise through J (levers ~0.05-0.3 m, cond(J) ~15 at the tip): the
    # mean's error is a few mN; the free-motion offset is taken out from the samples outside the event
    assert np.allclose(ev.mean_force_N, true_mean, atol=0.02)
    # a 0.1-s mean on the flat top: 10 samples, ~0.01 N sd across the strong direction at this noise
    assert np.allclose(ev.peak_force_N, [0.2, -0.4], atol=0.03)
    assert ev.extra["force_source"] == "test"
    assert ev.extra["online_mean_force_N"] == [0.0, 0.0]
    assert ev.segment == seg and ev.start_s == 2.0  # where and when stay the detector's


def test_without_free_samples_the_offset_is_refused():
    params = arm_001()
    t = np.arange(0.0, 1.0, 0.01)
    q = np.zeros((t.size, 5)) + 0.2
    with pytest.raises(DataError, match="free samples"):
        refine_forces(params, [_event(4, 0.05, 0.0, 1.0)], t, q, np.zeros_like(q))


def test_window_covariance_of_ar1_noise_is_the_closed_form():
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 400.0, 0.01)
    rho, w, sd = 0.7, 10, 1e-3
    x = lfilter([1.0], [1.0, -rho], rng.normal(0.0, 1.0, (t.size + 500, 5)), axis=0)[500:]
    x = x / x.std(axis=0) * sd
    free = np.ones(t.size, dtype=bool)
    free[10_000:10_300] = False  # a gap: no window spans it
    cov = window_covariance(t, x, free, w)
    # variance of a w-sample mean of AR(1): sd^2 / w (1 + 2 sum_{l<w} (1 - l/w) rho^l)
    lags = np.arange(1, w)
    expected = sd ** 2 / w * (1.0 + 2.0 * np.sum((1.0 - lags / w) * rho ** lags))
    # 40 000 samples hold ~700 independent looks at a window mean (AR time ~6 samples): ~6 % sd
    # on each variance; 20 % is 3 sd
    np.testing.assert_allclose(np.diag(cov), expected, rtol=0.2)
    assert window_covariance(t[:150], x[:150], free[:150], w) is None  # 15 windows' worth: too few


def test_slow_model_error_counts_in_full_over_a_peak_window():
    params = arm_001()
    model = PlanarPCC(params)
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 12.0, 0.01)
    q = 0.3 * np.sin(np.outer(t, [0.5, 0.7, 0.9, 1.1, 1.3]))
    seg, arc = 4, 0.05
    shape = np.clip(np.minimum((t - 5.0) / 0.2, (6.4 - t) / 0.2), 0.0, 1.0)
    force = shape[:, None] * np.array([0.2, -0.4])
    tau = np.einsum("nij,ni->nj", model.jacobian(q, seg, arc), force)
    rho = 0.995  # a slowly varying error, as a parameter error gives along the motion (time ~2 s)
    slow = lfilter([1.0], [1.0, -rho], np.random.default_rng(3).normal(0.0, 1.0, (t.size + 2000, 5)), axis=0)[2000:]
    x = tau + 4.5e-3 * slow / slow.std(axis=0) + rng.normal(0.0, 0.5e-4, tau.shape)
    ev_old = refine_forces(params, [_event(seg, arc, 5.0, 6.4)], t, q, x, rcond=0.0, window_error=False)[0]
    ev = refine_forces(params, [_event(seg, arc, 5.0, 6.4)], t, q, x, rcond=0.0)[0]
    # the per-sample rule scales the noise by sqrt(CORR_SAMPLES / w) = sqrt(3 / 10); a slow error's
    # 10-sample mean keeps a fraction c = (1 + 2 sum_{l<10} (1 - l/10) rho^l) / 10 = 0.978 of its
    # variance, so the window rule reports sqrt(c / 0.3) = 1.81 x more; 10 % covers the estimate of
    # the window covariance from ~10 s of free samples
    lags = np.arange(1, 10)
    c = (1.0 + 2.0 * np.sum((1.0 - lags / 10) * rho ** lags)) / 10
    ratio = ev.extra["weak_direction_sd_N"] / ev_old.extra["weak_direction_sd_N"]
    assert ratio == pytest.approx(math.sqrt(c / 0.3), rel=0.1)
    assert ev.extra["window_error"].startswith("window means")
    # here the weak direction's estimate is mostly error (the 2-D plateau is off by more than half
    # the force): the window rule leaves it out, and the strong direction alone matches the truth
    true_mean = force[(t >= 5.0) & (t <= 6.4)].mean(axis=0)
    assert np.linalg.norm(np.subtract(ev_old.mean_force_N, true_mean)) > 0.5 * np.linalg.norm(true_mean)
    assert not ev_old.extra["weak_direction_dropped"] and ev.extra["weak_direction_dropped"]
    (d0,) = (np.array(d) for d in ev.observable_directions)
    # the strong direction's error: the slow error through 1 / sv_strong (~0.2 of the weak one's)
    assert np.linalg.norm(np.subtract(ev.mean_force_N, (true_mean @ d0) * d0)) < 0.1 * np.linalg.norm(true_mean)

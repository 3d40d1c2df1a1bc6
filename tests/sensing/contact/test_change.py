"""CUSUM start rule: its run-length law against simulation and closed forms, its false-alarm rate and
its detection delay through the detector, on synthetic residuals with known truth."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from sensing.contact.change import (
    innovation_inflation,
    mcusum_arl,
    mcusum_path,
    mcusum_threshold,
    siegmund_arl,
)
from sensing.contact.noise import TAIL_GUARD, Thresholds, calibrate_thresholds
from sensing.contact.online import ContactDetector, detect_contacts
from sysid.errors import ParameterError
from sysid.model.params import arm_001

PARAMS = arm_001()
N = PARAMS.n_segments
DT = 0.01  # [s] a 100-Hz residual
Q0 = np.full(N, 0.5)  # [rad] any configuration: the start rule does not look at q
SD = np.array([6e-3, 5e-3, 4e-3, 3e-3, 3e-3])  # [N m]
MIX = np.linalg.cholesky(0.6 * np.eye(N) + 0.4)  # correlated components: the whitening must undo it


def crosier_run_lengths(rng: np.random.Generator, n: int, k_ref: float, h: float, shift: float, chains: int
                        ) -> np.ndarray:
    """Samples to the first alarm of Crosier's recursion on N(shift e_1, I_n), from S = 0 (plain numpy)."""
    s = np.zeros((chains, n))
    out = np.zeros(chains)
    done = np.zeros(chains, dtype=bool)
    mean = np.zeros(n)
    mean[0] = shift
    k = 0
    while not done.all():
        k += 1
        v = s + mean + rng.standard_normal(s.shape)
        c = np.linalg.norm(v, axis=1)
        s = np.where((c > k_ref)[:, None], v * (1.0 - k_ref / np.maximum(c, 1e-300))[:, None], 0.0)
        hit = (np.linalg.norm(s, axis=1) > h) & ~done
        out[hit] = k
        done |= hit
    return out


def ar_noise(rng: np.random.Generator, n_samples: int, phi: tuple[float, ...]) -> np.ndarray:
    """Separable AR noise: i.i.d. correlated innovations through ``1 / (1 - sum phi_i z^-i)``, scaled by ``SD``."""
    w = rng.standard_normal((n_samples + 500, N)) @ MIX.T
    x = lfilter([1.0], np.r_[1.0, -np.asarray(phi)], w, axis=0)[500:]  # 500 samples of burn-in
    return x / x.std(axis=0) * SD


def starts(in_event: np.ndarray) -> int:
    return int(np.count_nonzero(in_event[1:] & ~in_event[:-1]) + int(in_event[0]))


def test_markov_chain_arl_matches_simulation() -> None:
    rng = np.random.default_rng(3)
    n, k_ref = 3, 0.75
    h = mcusum_threshold(n, k_ref, 200.0)
    assert mcusum_arl(h, k_ref, n) == pytest.approx(200.0, rel=1e-3)  # the bisection's own tolerance
    runs = crosier_run_lengths(rng, n, k_ref, h, 0.0, 2000)
    se = runs.std() / math.sqrt(runs.size)  # about 2 % of the mean (run lengths are near geometric)
    # 4 standard errors of the simulation plus 1 % for the chain's discretisation (160 cells)
    assert runs.mean() == pytest.approx(200.0, abs=4 * se + 2.0)


def test_threshold_rises_with_arl_and_falls_with_reference() -> None:
    h1, h2 = mcusum_threshold(N, 1.0, 1e3), mcusum_threshold(N, 1.0, 1e5)
    assert h2 > h1 > 0
    assert mcusum_threshold(N, 2.0, 1e5) < h2
    # a CUSUM's ARL grows about exponentially in h (Siegmund at zero drift: (h + 1.166)^2 only for
    # k_ref = 0; with k_ref > 0 log ARL is close to linear in h): equal steps in log ARL, near-equal steps in h
    h3 = mcusum_threshold(N, 1.0, 1e7)
    assert (h3 - h2) == pytest.approx(h2 - h1, rel=0.15)  # curvature of log ARL(h) at these h (computed: 8 %)
    with pytest.raises(ParameterError):
        mcusum_threshold(N, 0.0, 1e3)


def test_siegmund_matches_scalar_cusum_simulation() -> None:
    rng = np.random.default_rng(4)
    h = 4.0
    runs = crosier_run_lengths(rng, 1, 0.5, h, 1.5, 4000)  # n = 1: |S| grows like a one-sided CUSUM
    # Siegmund's correction (b = h + 1.166) is accurate to a few % at these drifts (Siegmund 1985, table)
    assert runs.mean() == pytest.approx(siegmund_arl(1.0, h), rel=0.08)


def test_inflation_is_hotelling_mean() -> None:
    # E[d] of Hotelling's law with nu dof and m looks: (1 + 1/m) nu n / (nu - n - 1); over n
    assert innovation_inflation(5, 50.0, 20.0) == pytest.approx((1 + 1 / 20) * 50 / 44)
    assert innovation_inflation(5, 6.0, 20.0) == math.inf  # no finite mean: not armed
    assert innovation_inflation(5, 1e9, 1e9) == pytest.approx(1.0, abs=1e-6)


def test_false_alarm_rate_on_long_ar_noise() -> None:
    rng = np.random.default_rng(11)
    rate = 0.05  # [1/s] high enough to count ~200 alarms in the test's 4000 s
    x = ar_noise(rng, 460_000, (1.2, -0.35))  # a low-passed residual's AR(2)
    t = np.arange(x.shape[0]) * DT
    cal = 60_000  # 600 s: the estimation uncertainty of mu and Sigma is then below 1 % (inflation ~1.0003)
    thr = calibrate_thresholds(t[:cal], x[:cal], false_alarm_per_s=rate, skip_s=0.0)
    q = np.broadcast_to(Q0, x.shape)
    _, tr, det = detect_contacts(t[cal:], q[cal:], x[cal:], thr, PARAMS, adapt=False, skip_s=0.0, change="cusum",
                                arcs_per_segment=1)  # one candidate per segment: cheap isolation of ~200 events
    dur = t[-1] - t[cal]
    expected = rate * dur
    got = starts(tr.in_event)
    # run lengths are near geometric: the count is about Poisson, sd sqrt(200) = 14; 4 sd = 28 %, which
    # also covers the AR fit's own error on the calibration (it leaves the innovations slightly
    # correlated; this seed counts 230)
    assert got == pytest.approx(expected, rel=0.28)
    assert det.settings["cusum_threshold"] == pytest.approx(mcusum_threshold(N, 1.0, 1.0 / (rate * DT)))


def test_delay_of_a_step_against_siegmund() -> None:
    rng = np.random.default_rng(12)
    x = ar_noise(rng, 100_000, ())  # white: the innovations are the residual itself
    t = np.arange(x.shape[0]) * DT
    thr = calibrate_thresholds(t, x, false_alarm_per_s=0.05, skip_s=0.0)
    det = ContactDetector(PARAMS, thr, adapt=False, skip_s=0.0, change="cusum", arcs_per_segment=1)
    chol = np.linalg.cholesky(thr.noise.covariance)
    scale = math.sqrt(thr.noise.innovation_ratio * innovation_inflation(N, thr.noise.dof, thr.noise.mean_count))
    shift = 3.0  # [innovation sd] the step's size in whitened units
    direction = rng.standard_normal(N)
    step = chol @ (shift * scale * direction / np.linalg.norm(direction))  # [N m]
    delays = []
    pieces = ar_noise(rng, 400 * 40, ()).reshape(400, 40, N) + thr.noise.mean + step
    for trial, piece in enumerate(pieces):  # the step from each piece's first sample: S starts at 0
        tt = 1000.0 * trial + np.arange(40) * DT
        _, tr, det = detect_contacts(tt, np.broadcast_to(Q0, piece.shape), piece, thr, PARAMS, detector=det)
        assert tr.in_event.any()
        delays.append(int(np.argmax(tr.in_event)) + 1)  # samples, the step's own sample counted
    h = det.settings["cusum_threshold"]
    mean = float(np.mean(delays))
    # Siegmund's one-dimensional approximation with drift shift - k_ref; in 5 dimensions the noise
    # across the shift adds to |S| and shortens the delay by about 5 % at this shift (simulated
    # recursion: 3.69 against 3.90 samples); 12 % covers that, the 400 trials' 2 % standard error and
    # the calibration's estimation error of Sigma
    assert mean == pytest.approx(siegmund_arl(shift - 1.0, h), rel=0.12)
    assert mean <= siegmund_arl(shift - 1.0, h) * 1.03  # never slower than the scalar CUSUM (+ 1.5 se)


def test_release_ends_event_and_chi2_rule_unchanged() -> None:
    rng = np.random.default_rng(13)
    x = ar_noise(rng, 20_000, (0.6,))
    t = np.arange(x.shape[0]) * DT
    thr = calibrate_thresholds(t[:10_000], x[:10_000], skip_s=0.0)
    pulse = x[10_000:].copy()
    pulse[500:800] += 8.0 * SD  # a 3-s plateau of 8 sd on every segment
    tt, qq = t[10_000:], np.broadcast_to(Q0, pulse.shape)
    ev_c, tr_c, _ = detect_contacts(tt, qq, pulse, thr, PARAMS, adapt=False, change="cusum")
    ev_x, tr_x, _ = detect_contacts(tt, qq, pulse, thr, PARAMS, adapt=False)
    assert len(ev_c) == len(ev_x) == 1  # the release ends the event and raises none
    assert ev_c[0].start_s <= ev_x[0].start_s + 1e-9  # the CUSUM is never later on the same data
    assert ev_c[0].end_s == pytest.approx(ev_x[0].end_s, abs=2 * DT)  # same release rule
    assert np.all(tr_x.cusum == 0.0)
    with pytest.raises(ParameterError):
        ContactDetector(PARAMS, thr, change="glr")


def test_offline_cusum_path_has_the_chain_run_length() -> None:
    rng = np.random.default_rng(21)
    n, k_ref = 3, 0.75
    h = mcusum_threshold(n, k_ref, 50.0)
    pieces, length = 2000, 500
    w = rng.standard_normal((pieces * length, n))
    bounds = [(length * i, length * (i + 1)) for i in range(pieces)]
    path = mcusum_path(w, k_ref, pieces=bounds).reshape(pieces, length)
    over = path > h
    assert over.any(axis=1).all()  # 500 samples = 10 ARLs: every piece alarms
    runs = np.argmax(over, axis=1) + 1.0
    # the Markov chain (160 cells) against the recursion run offline: 4 standard errors of 2000 near
    # geometric run lengths (~2.2 % of the mean) plus 1 % for the discretisation
    assert runs.mean() == pytest.approx(50.0, abs=4 * runs.std() / math.sqrt(pieces) + 0.5)
    # the recursion agrees with the plain-numpy one of the tests on the same draws
    ref = np.zeros(n)
    for k in range(length):
        v = ref + w[k]
        c = float(np.linalg.norm(v))
        ref = v * (1 - k_ref / c) if c > k_ref else 0.0 * v
        assert path[0, k] == pytest.approx(float(np.linalg.norm(ref)), abs=1e-12)


def heavy_noise(rng: np.random.Generator, n_samples: int) -> np.ndarray:
    """AR(1) noise whose innovations are Student-t with 2.5 dof (heavy tails, as model error gives)."""
    w = rng.standard_t(2.5, (n_samples + 500, N)) @ MIX.T
    x = lfilter([1.0], [1.0, -0.6], w, axis=0)[500:]
    return x / x.std(axis=0) * SD


def test_heavy_tailed_calibration_floors_the_cusum_threshold() -> None:
    rng = np.random.default_rng(22)
    x = heavy_noise(rng, 50_000)
    t = np.arange(x.shape[0]) * DT
    cal = 3000  # 30 s of free motion
    rate = 1e-3  # [1/s]
    thr = calibrate_thresholds(t[:cal], x[:cal], false_alarm_per_s=rate, skip_s=0.0)
    chain = mcusum_threshold(N, 1.0, 1.0 / (rate * DT))
    # t(2.5) innovations: the window's CUSUM outgrows what Gaussian ones reach in 3000 samples
    assert math.isfinite(thr.calibration_cusum_peak) and thr.cusum_reference == 1.0
    bare = dataclasses.replace(thr, calibration_cusum_peak=math.nan)
    q = np.broadcast_to(Q0, x.shape)
    counts = {}
    for name, th in (("floor", thr), ("chain", bare)):
        _, tr, det = detect_contacts(t[cal:], q[cal:], x[cal:], th, PARAMS, adapt=False, skip_s=0.0,
                                     change="cusum", arcs_per_segment=1)
        counts[name] = starts(tr.in_event)
        if name == "floor":  # the floor is the calibration peak x the chi-square rule's guard factor
            assert det.settings["cusum_threshold"] == pytest.approx(max(chain, TAIL_GUARD * thr.calibration_cusum_peak))
            assert det.settings["cusum_threshold"] > chain
    # 470 s of heavy-tailed free motion: the Gaussian chain's threshold alarms far above the wanted
    # 0.47 events, the floored one at least halves that (computed on this seed: see the counts)
    assert counts["chain"] >= 5
    assert counts["floor"] <= counts["chain"] / 2


def test_gaussian_calibration_sets_no_cusum_floor() -> None:
    rng = np.random.default_rng(23)
    x = ar_noise(rng, 3000, (0.6,))
    t = np.arange(x.shape[0]) * DT
    thr = calibrate_thresholds(t, x, skip_s=0.0)
    # Gaussian innovations reach past the 5 % level of the window's own maximum in 5 % of windows:
    # this seed's does not, so there is no floor and the chain's threshold stands (the JSON round trip keeps it)
    assert math.isnan(thr.calibration_cusum_peak)
    again = Thresholds.from_dict(json.loads(json.dumps(thr.to_dict())))
    assert math.isnan(again.calibration_cusum_peak) and again.cusum_reference == 1.0
    heavy = calibrate_thresholds(t, heavy_noise(rng, 3000), skip_s=0.0)
    back = Thresholds.from_dict(json.loads(json.dumps(heavy.to_dict())))
    assert back.calibration_cusum_peak == pytest.approx(heavy.calibration_cusum_peak, rel=1e-12)

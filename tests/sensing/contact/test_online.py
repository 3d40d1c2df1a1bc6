"""The chi-square contact detector: online equals offline, events against a synthetic truth, adaptation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from sensing.contact.noise import ResidualNoise, Thresholds, calibrate_thresholds
from sensing.contact.online import ENDED, STARTED, ContactDetector, detect_contacts
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.params import arm_001
from sysid.model.planar import PlanarPCC

PARAMS = arm_001()
MODEL = PlanarPCC(PARAMS)
DT = 0.01  # [s] 100-Hz residual, as from mocap
GAIN = 30.0  # [1/s] the observer's low-pass of the true torque
Q0 = np.array([0.5, 0.6, 0.7, 0.5, 0.6])
SD = np.array([6e-3, 5e-3, 4e-3, 3e-3, 3e-3])  # [N m] residual noise per segment
RHO = 0.6  # lag-1 correlation of the noise (a causal state estimate's residual, about)


def noise(rng: np.random.Generator, n_samples: int) -> np.ndarray:
    """AR(1) noise with correlation ``RHO`` and standard deviations ``SD`` (stationary from the start)."""
    w = rng.normal(size=(n_samples, 5))
    c = math.sqrt(1 - RHO**2)
    return lfilter([c], [1.0, -RHO], w, axis=0, zi=w[:1] * (1.0 - c))[0] * SD


def _pushed(seg: int, s: float, magnitude: float) -> tuple[float, float]:
    """A force of ``magnitude`` [N] along the direction the curvatures feel most at ``Q0``."""
    lead = np.linalg.svd(MODEL.jacobian(Q0, seg, s))[0][:, 0]
    return tuple(float(v) for v in magnitude * lead)


PULSES = [(2, 0.0315, 4.0, 4.6, _pushed(2, 0.0315, 0.7)), (3, 0.047, 6.0, 6.8, _pushed(3, 0.047, 0.45)),
          (4, 0.063, 8.0, 8.5, _pushed(4, 0.063, 0.4))]
"""(segment, arc [m], start [s], end [s], force [N]): interior points, away from the joints."""


def synthetic(seed: int, duration: float = 10.0, pulses=PULSES):
    """Residual = low-pass(J^T f) + noise on a slowly bending arm; the first 3 s are free."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, DT)
    q = Q0 + 0.05 * np.sin(np.outer(t, [0.5, 0.7, 0.9, 1.1, 1.3]))
    tau = np.zeros_like(q)
    for seg, s, a, b, f in pulses:
        on = (t >= a) & (t < b)
        tau[on] += MODEL.external_torque(q[on], np.array(f), seg, s)
    a = math.exp(-GAIN * DT)
    tau_lp = lfilter([1 - a], [1.0, -a], tau, axis=0)
    return t, q, tau_lp + noise(rng, t.size), tau_lp


def test_events_have_the_true_times_segments_and_forces():
    t, q, tau, tau_lp = synthetic(0)
    thr = calibrate_thresholds(t[t < 3.0], tau[t < 3.0])
    events, trace, det = detect_contacts(t, q, tau, thr, PARAMS)
    assert len(events) == len(PULSES)
    for e, (seg, s, a, b, f) in zip(events, PULSES):
        assert e.segment == seg and e.isolation == "decided" and e.margin >= 10
        assert e.arc_range_m[0] <= s <= e.arc_range_m[1]
        # onset: the low-pass reaches the threshold (about 6 noise sd in the whitened norm) within
        # a few of its 33-ms time constants for these forces
        assert a <= e.start_s <= a + 0.06
        # end: the residual decays below the release level within a few time constants of the end
        assert b <= e.end_s <= b + 0.15
        # the plateau force: the mean of the low-passed force over the event (a little below f from
        # the rise and fall at the edges); 15 % covers those edges and the noise through cond(J_c)
        k = (t >= e.start_s) & (t <= e.end_s)
        f_lp = lfilter([1 - math.exp(-GAIN * DT)], [1.0, -math.exp(-GAIN * DT)],
                       np.where(((t >= a) & (t < b))[:, None], f, 0.0), axis=0)[k].mean(axis=0)
        dirs = np.array(e.observable_directions)
        err = np.linalg.norm(dirs @ (np.asarray(e.mean_force_N) - f_lp)) / np.linalg.norm(dirs @ f_lp)
        assert err < 0.15, (seg, err)
        assert len(e.force_sd_N) == len(e.observable_directions) >= 1
    assert not trace.in_event[t < 3.9].any()  # free motion: no false event
    assert np.all(trace.threshold[t > 3.2] < thr.chi2_on + 1e-9)  # thresholds only fall as free data adds up


def test_online_updates_give_the_offline_events():
    t, q, tau, _ = synthetic(1)
    thr = calibrate_thresholds(t[t < 1.0], tau[t < 1.0])
    events, trace, _ = detect_contacts(t, q, tau, thr, PARAMS)
    det = ContactDetector(PARAMS, thr)
    det.reset(float(t[0]))
    stat = np.empty(t.size)
    codes = []
    for k in range(t.size):
        codes.append(det.update(t[k], q[k], tau[k]))
        stat[k] = det.statistic
    det.finish()
    # the same compiled step and the same finalisation: equal to round-off
    np.testing.assert_allclose(stat, trace.statistic, rtol=1e-12, atol=0)
    assert len(det.events) == len(events) == 3
    for a, b in zip(det.events, events):
        assert (a.segment, a.isolation) == (b.segment, b.isolation)
        assert a.start_s == pytest.approx(b.start_s, abs=1e-12) and a.end_s == pytest.approx(b.end_s, abs=1e-12)
        np.testing.assert_allclose(a.mean_force_N, b.mean_force_N, rtol=1e-10, atol=1e-12)
    assert sum(c & STARTED != 0 for c in codes) == 3 and sum(c & ENDED != 0 for c in codes) == 3


def test_a_short_window_waits_then_learns_the_noise():
    t, q, tau, _ = synthetic(2, duration=12.0, pulses=[(4, 0.063, 10.0, 10.6, (0.3, -0.25))])
    short = calibrate_thresholds(t[:30], tau[:30], skip_s=0.0)  # 0.3 s: a handful of independent looks
    events, trace, det = detect_contacts(t, q, tau, short, PARAMS)
    full = Thresholds.chi2(ResidualNoise.from_residual(t[t < 9.5], tau[t < 9.5]))
    # the statistics of everything free seen (minus the commit lag and start-up): thresholds close to a
    # long calibration's (they differ by the last samples and by the estimate's own spread, ~2 %)
    assert det.thresholds.chi2_on == pytest.approx(full.chi2_on, rel=0.05)
    assert trace.threshold[5] > 2 * trace.threshold[900]  # high (or not armed) at first
    assert len(events) == 1 and events[0].segment == 4 and 10.0 <= events[0].start_s <= 10.06


def test_a_release_ends_the_event_and_a_short_dip_does_not():
    # two pulses at the tip 50 ms apart merge (the dip is shorter than hold_s); 0.6 s apart they do not
    close = [(4, 0.063, 4.0, 4.5, (0.4, -0.3)), (4, 0.063, 4.55, 5.0, (0.4, -0.3))]
    apart = [(4, 0.063, 4.0, 4.5, (0.4, -0.3)), (4, 0.063, 5.1, 5.6, (0.4, -0.3))]
    for pulses, n_ev in ((close, 1), (apart, 2)):
        t, q, tau, _ = synthetic(3, duration=7.0, pulses=pulses)
        thr = calibrate_thresholds(t[t < 3.0], tau[t < 3.0])
        events, _, _ = detect_contacts(t, q, tau, thr, PARAMS, hold_s=0.1)
        assert len(events) == n_ev


def test_detector_checks_its_inputs():
    t, q, tau, _ = synthetic(4, duration=4.0, pulses=[])
    thr = calibrate_thresholds(t, tau)
    with pytest.raises(ParameterError, match="chi-square thresholds"):
        ContactDetector(PARAMS, calibrate_thresholds(t, tau, method="max"))
    det = ContactDetector(PARAMS, thr)
    det.update(0.0, q[0], tau[0])
    with pytest.raises(DataError, match="time must increase"):
        det.update(0.0, q[0], tau[0])
    with pytest.raises(ShapeError, match=r"\(5,\)"):
        det.update(0.01, q[0, :3], tau[0])
    with pytest.raises(DataError, match="NaN"):
        det.update(0.02, np.full(5, np.nan), tau[0])
    with pytest.raises(ParameterError, match="hold_s"):
        ContactDetector(PARAMS, thr, hold_s=-1.0)

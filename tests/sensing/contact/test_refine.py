"""Offline re-estimate of an event's plateau and peak force from a residual with known force."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.contact.records import ContactEvent
from sensing.contact.refine import refine_forces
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

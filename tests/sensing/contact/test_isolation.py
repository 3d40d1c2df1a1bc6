"""Model-based isolation and force estimation against the model's own mapping and known truths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensing.contact.isolation import (
    candidate_jacobians,
    candidate_ranks,
    contact_candidates,
    force_track,
    isolate,
)
from sysid.errors import ParameterError, ShapeError
from sysid.model.params import arm_001
from sysid.model.planar import PlanarPCC

PARAMS = arm_001()
MODEL = PlanarPCC(PARAMS)
CANDS = contact_candidates(PARAMS)
SIGMA = np.diag([4e-3, 3e-3, 3e-3, 2e-3, 2e-3]) ** 2  # [N^2 m^2] residual covariance
CHOL = np.linalg.cholesky(SIGMA)


def test_compiled_jacobians_equal_the_model_everywhere_on_the_grid():
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.2, 1.2, (6, 5))
    q[0] = 0.0  # the straight arm (series branch)
    q[1, 3] = 1e-9
    jac = candidate_jacobians(PARAMS, q, CANDS)
    for g, (seg, s) in enumerate(CANDS):
        ref = MODEL.jacobian(q, int(seg), float(s))
        # two implementations of the same closed form in double precision
        np.testing.assert_allclose(jac[:, g], ref, rtol=0, atol=1e-14)
    assert CANDS.shape == (40, 2) and np.allclose(CANDS[7::8, 1], 0.063)  # 8 points per segment, ends included
    assert list(candidate_ranks(CANDS)[::8]) == [1, 2, 2, 2, 2]
    with pytest.raises(ParameterError, match="arcs_per_segment"):
        contact_candidates(PARAMS, 0)


def _event(seg: int, s: float, force: np.ndarray, n_s: int, noise_scale: float, seed: int):
    """Whitened-noise innovations of a contact at (seg, s) on a slowly bending arm."""
    rng = np.random.default_rng(seed)
    q = np.array([0.5, 0.6, 0.7, 0.5, 0.6]) + 0.05 * np.sin(np.outer(np.arange(n_s) * 0.01, [3, 4, 5, 6, 7]))
    tau = MODEL.external_torque(q, force, seg, s)
    e = tau + noise_scale * rng.normal(size=tau.shape) @ CHOL.T
    return q, e, tau


@pytest.mark.parametrize("seg, k", [(2, 3), (3, 2), (3, 5), (4, 7)])  # away from joints (the tip has none beyond)
def test_the_true_candidate_wins_with_a_clear_margin(seg, k):
    s = float(CANDS[8 * seg + k, 1])
    # 0.4 N along the direction the curvatures feel most (a push along the backbone is not observable)
    lead = np.linalg.svd(MODEL.jacobian(np.array([0.5, 0.6, 0.7, 0.5, 0.6]), seg, s))[0][:, 0]
    q, e, _ = _event(seg, s, 0.4 * lead, 60, 1.0, seed=seg)
    iso = isolate(PARAMS, q, e, CHOL, 1.0, CANDS, block=10)  # one free force per 10 samples, as the detector
    assert int(CANDS[iso.best, 0]) == seg and iso.decided and iso.margin > 10
    assert int(CANDS[iso.runner_up, 0]) != seg and iso.pair is None
    assert iso.arc_range_m[0] <= s <= iso.arc_range_m[1]
    # white noise of the assumed covariance at the true point: misfit/dof ~ chi2(3 N_b)/(3 N_b) with
    # N_b = 6 blocks, sd sqrt(2 / 18) = 0.33 (q moves within a block: a little more) -> 0.1 .. 2.2
    assert 0.1 < iso.misfit_per_dof < 2.2


def test_margin_is_the_runner_up_misfit_computed_independently():
    seg, s = 3, float(CANDS[8 * 3 + 7, 1])
    q, e, _ = _event(seg, s, np.array([0.2, 0.1]), 30, 1e-6, seed=9)  # almost noise-free
    iso = isolate(PARAMS, q, e, CHOL, 1.0, CANDS)
    r_seg, r_s = CANDS[iso.runner_up]
    # the runner-up's misfit by plain least squares per sample, whitened with the same covariance
    mis = 0.0
    for k in range(q.shape[0]):
        a = np.linalg.solve(CHOL, MODEL.jacobian(q[k], int(r_seg), float(r_s)).T)
        y = np.linalg.solve(CHOL, e[k])
        f, *_ = np.linalg.lstsq(a, y, rcond=None)
        mis += float(np.sum((y - a @ f) ** 2))
    # equal ranks: the penalties cancel; the true candidate's misfit is noise only (~1e-9 relative)
    assert iso.margin == pytest.approx(mis, rel=1e-6)


def test_the_second_segment_cannot_be_told_from_the_start_of_the_third():
    # two residual components, two force components: a force anywhere just past joint 2 fits them
    # as well, and its torque on segment 3 (lever ~ s^2 / 2L = 0.5 mm) is far below the noise
    q, e, _ = _event(1, 0.0315, np.array([0.25, -0.3]), 60, 1.0, seed=1)
    iso = isolate(PARAMS, q, e, CHOL, 1.0, CANDS, block=10)
    assert not iso.decided
    assert {int(CANDS[iso.best, 0]), int(CANDS[iso.runner_up, 0])} == {1, 2}


def test_weak_evidence_is_undecidable():
    # a contact at segment 3's end: the same point as segment 4's start, so the nearest candidate of
    # segment 4 (at L/8) differs only by a sliver of arc; with noise the two cannot be told apart
    seg, s = 3, 0.063
    q, e, _ = _event(seg, s, np.array([0.02, -0.02]), 20, 1.0, seed=11)
    iso = isolate(PARAMS, q, e, CHOL, 1.0, CANDS, block=10)
    assert not iso.decided and iso.margin < 10
    assert {int(CANDS[iso.best, 0]), int(CANDS[iso.runner_up, 0])} <= {2, 3, 4}


def test_two_simultaneous_contacts_are_flagged_with_both_points():
    q, e1, _ = _event(4, 0.063, np.array([0.3, -0.2]), 60, 1.0, seed=12)
    tau2 = MODEL.external_torque(q, np.array([-0.2, 0.35]), 2, float(CANDS[16 + 3, 1]))
    iso = isolate(PARAMS, q, e1 + tau2, CHOL, 1.0, CANDS, block=10)
    assert iso.pair is not None
    segs = sorted(int(CANDS[c, 0]) for c in iso.pair)
    assert segs == [2, 4]
    assert iso.misfit_per_dof > 2  # one contact cannot explain it


def test_force_track_recovers_the_force_and_drops_the_unobservable_part():
    q = np.tile([0.5, 0.6, 0.7, 0.5, 0.6], (5, 1))
    f = np.array([0.13, -0.27])
    tau = MODEL.external_torque(q, f, 3, 0.04)
    ft = force_track(PARAMS, q, tau, CHOL, 3, 0.04, rcond=1e-9)
    np.testing.assert_allclose(ft.force, np.tile(f, (5, 1)), rtol=0, atol=1e-10)  # exact up to cond x eps
    assert np.all(ft.observable) and np.all(ft.condition > 1)
    np.testing.assert_allclose(ft.point, MODEL.point(q, 3, 0.04), atol=1e-15)
    # nearly straight: a push along the backbone barely bends the arm; the cut drops it
    qs = np.full((1, 5), 0.05)
    a = np.linalg.solve(CHOL, MODEL.jacobian(qs[0], 2, 0.063).T)
    _, sv, vt = np.linalg.svd(a)
    assert sv[1] / sv[0] < 0.05
    f2 = 0.3 * vt[0] + 0.2 * vt[1]
    ft2 = force_track(PARAMS, qs, MODEL.external_torque(qs, f2, 2, 0.063), CHOL, 2, 0.063)
    np.testing.assert_allclose(ft2.force[0], 0.3 * vt[0], rtol=0, atol=1e-12)
    assert list(ft2.observable[0]) == [True, False]


def test_isolate_checks_its_inputs():
    q, e, _ = _event(2, 0.063, np.array([0.1, 0.1]), 5, 1.0, seed=1)
    with pytest.raises(ShapeError, match="isolate"):
        isolate(PARAMS, q, e[:, :3], CHOL, 1.0, CANDS)
    assert math.isfinite(isolate(PARAMS, q, e, CHOL, 1.0, CANDS).margin)

"""Tendon actuation of 002's arm: hand moment balances, 002's force form (eqs. 12-18), virtual work."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from sysid.model.params import arm_002
from sysid.model.planar import PlanarPCC

PARAMS = arm_002()
MODEL = PlanarPCC(PARAMS)
L = PARAMS.lengths[0]  # 0.5 m / 6
R_T = 0.025  # tendon offset [m], 002 Table 2
ENDS = (2, 4, 6)  # disks where the pairs end (1-based)


def routing_points(q: np.ndarray, r: float) -> np.ndarray:
    """``(n + 1, 2, 2)``: upper (+normal) and lower routing points of disks 0..n, 002 eqs. (12)-(15).

    Disk ``i`` is the frame at the end of segment ``i`` (disk 0 the base); its local routing offsets
    are ``+-r`` along the frame's normal (the y column of the rotation).
    """
    f = MODEL.frames(q)
    centre, normal = f[:, :2, 2], f[:, :2, 1]
    return np.stack((centre + r * normal, centre - r * normal), axis=1)


def force_form_torque(q: np.ndarray, effort: np.ndarray) -> np.ndarray:
    """Generalised force of the tendon pairs from 002's disk forces and torques (eqs. 16-18).

    Each pair is summed separately.  Disk ``i`` gets ``f_i = sum_q F_q (c_{q,i} - c_{q,i+1})`` at its
    routing point (``c_{q,k+1} = 0`` at the end disk ``k``), ``c_{q,i}`` the unit vector from disk ``i``'s
    routing point towards disk ``i-1``'s (eq. 16).  The torque about the disk centre is the moment of
    that force at the routing point, ``(R_i r_local) x f_i`` (eq. 18; the printed ``i = k`` line has a
    minus sign that contradicts eq. 17 and would bend the arm away from the pulled tendon, see the
    straight-arm test below).  Forces and torques are mapped to q by the disks' Jacobians:
    ``tau = sum_i J_p,i^T f_i + J_theta,i^T l_i`` with ``J_theta,i = [1, ..., 1, 0, ...]`` (i ones).
    """
    n = MODEL.n
    tau = np.zeros(n)
    for j, k in enumerate(ENDS):
        forces = (max(effort[j], 0.0), max(-effort[j], 0.0))  # upper, lower: one is slack
        pts = routing_points(q, R_T)
        frames = MODEL.frames(q)
        for side in (0, 1):
            c = np.zeros((n + 2, 2))  # c[i] for i = 1..k, c[k+1] = 0
            for i in range(1, k + 1):
                d = pts[i - 1, side] - pts[i, side]
                c[i] = d / np.linalg.norm(d)
            for i in range(1, k + 1):
                f = forces[side] * (c[i] - c[i + 1])
                lever = pts[i, side] - frames[i, :2, 2]  # R_i r_{i,q,local}
                moment = lever[0] * f[1] - lever[1] * f[0]  # planar cross product
                jp = MODEL.jacobian(q, i - 1, PARAMS.lengths[i - 1])
                jt = (np.arange(n) < i).astype(float)
                tau += jp.T @ f + jt * moment
    return tau


def tendon_length(q: np.ndarray, k: int, side: int) -> float:
    """Length of the upper (0) or lower (1) tendon from the base to disk ``k``: straight chords."""
    pts = routing_points(q, R_T)[: k + 1, side]
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=-1)))


# ---------------------------------------------------------------------- hand moment balances
@pytest.mark.parametrize("pair", [0, 1, 2])
@pytest.mark.parametrize("force", [7.5, -3.0])
def test_straight_arm_each_pair_gives_F_r_up_to_its_end_disk(pair, force):
    # straight arm: the tendon pulls its end disk with F along -x at height +-r, a moment +-F r about
    # the backbone; every segment up to the end disk sees that moment, the ones beyond see nothing
    effort = np.zeros(3)
    effort[pair] = force
    tau = MODEL.actuation(np.zeros(6), effort)
    want = np.where(np.arange(6) < ENDS[pair], R_T * force, 0.0)
    np.testing.assert_allclose(tau, want, rtol=1e-15, atol=0)
    np.testing.assert_allclose(force_form_torque(np.zeros(6), effort), want, rtol=1e-12, atol=1e-15)


def test_straight_arm_pairs_superpose():
    effort = np.array([4.0, -2.0, 1.5])
    want = R_T * np.array([3.5, 3.5, -0.5, -0.5, 1.5, 1.5])
    np.testing.assert_allclose(MODEL.actuation(np.zeros(6), effort), want, rtol=1e-14)


@pytest.mark.parametrize("force", [10.0, -10.0])
def test_bent_segment_by_hand_from_chord_geometry(force):
    # segment 1 bent by q = pi/2 (radius rho = L/q), the rest straight; pair 1 ends at disk 2.
    # Upper routing points: (0, r) at the base, (rho - r, rho) at disk 1 (normal (-1, 0)), so the chord is
    # sqrt(2) (rho - r) = 2 sin(q/2) (L/q - r).  In general ell_+- = 2 sin(q/2) (L/q -+ r), so
    # d ell_+-/dq = cos(q/2) (L/q -+ r) - 2 sin(q/2) L / q^2, at pi/2:
    #   sqrt(2)/2 (2L/pi -+ r) - 4 sqrt(2) L / pi^2,  and tau = -F d ell/dq.
    # Segment 2 is straight: its chord changes by -+r dq, tau = +-F r.
    q = np.array([np.pi / 2, 0, 0, 0, 0, 0])
    s2 = np.sqrt(2.0)
    pull, sign = abs(force), np.sign(force)
    tau0 = -pull * (s2 / 2 * (2 * L / np.pi - sign * R_T) - 4 * s2 * L / np.pi**2)
    want = np.array([tau0, sign * pull * R_T, 0, 0, 0, 0])
    np.testing.assert_allclose(MODEL.actuation(q, [force, 0, 0]), want, rtol=1e-13, atol=1e-16)
    # the chord length itself, from the routing points, against the hand value
    assert tendon_length(q, 1, 0) == pytest.approx(s2 * (L / (np.pi / 2) - R_T), rel=1e-14)


def test_level_arm_statics_against_scalar_moment_balance():
    # no gravity, pair 3 pulled with F: every segment is in balance when k q = tau(q), and tau_i
    # depends on q_i alone (the chord of segment i between perpendicular disks).  Solve the hand
    # expression per segment with a bracketing root finder and check the model is at rest there.
    params = arm_002(gravity=None)
    model = PlanarPCC(params)
    k = params.stiffness[0]
    pull = 60.0

    def balance(q):
        c = L * (q * np.cos(q / 2) - 2 * np.sin(q / 2)) / q**2
        return R_T * np.cos(q / 2) * pull - c * pull - k * q

    q_star = brentq(balance, 1e-6, 1.0, xtol=1e-15, rtol=1e-15)
    q = np.full(6, q_star)
    acc = model.forward_dynamics(q, np.zeros(6), [0.0, 0.0, pull])
    # residual torque is rounding of k q ~ 1 N m (1e-15) over B: accelerations ~1e-10 vs ~1e4 scale
    np.testing.assert_allclose(acc, 0.0, atol=1e-7)
    assert q_star == pytest.approx(R_T * pull / k, rel=0.05)  # small-angle estimate q ~ F r / k
    # pair 1 alone: the two proximal segments bend, the distal four stay straight and at rest
    q1 = np.array([q_star, q_star, 0, 0, 0, 0])
    np.testing.assert_allclose(model.forward_dynamics(q1, np.zeros(6), [pull, 0, 0]), 0.0, atol=1e-7)


# ---------------------------------------------------------------------- two formulations
def test_force_form_of_002_equals_virtual_work_closed_form():
    rng = np.random.default_rng(17)
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5, 6)
        q[rng.integers(0, 6)] = 0.0  # a straight segment among bent ones
        effort = rng.uniform(-30, 30, 3)
        got = MODEL.actuation(q, effort)
        want = force_form_torque(q, effort)
        # two exact formulations, rounding of sums of ~1 N m terms
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_closed_form_equals_finite_differences_of_routed_tendon_length():
    rng = np.random.default_rng(18)
    q = rng.uniform(-1.2, 1.2, 6)
    h = 1e-6
    for pair, k in enumerate(ENDS):
        for side, force in ((0, 12.0), (1, -12.0)):
            grad = np.zeros(6)
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = h
                grad[i] = (tendon_length(q + dq, k, side) - tendon_length(q - dq, k, side)) / (2 * h)
            effort = np.zeros(3)
            effort[pair] = force
            # tau = -F d ell/dq; FD of lengths ~0.5 m: rounding eps*0.5/h ~ 1e-10 m/rad, times F = 12 N
            np.testing.assert_allclose(MODEL.actuation(q, effort), -abs(force) * grad, atol=1e-8)


# ---------------------------------------------------------------------- API properties
def test_per_actuator_columns_sum_and_scale_with_positive_gains():
    rng = np.random.default_rng(19)
    q = rng.uniform(-1, 1, (5, 6))
    x = rng.uniform(-20, 20, (5, 3))
    cols = MODEL.actuation_per_actuator(q, x)
    assert cols.shape == (5, 6, 3)
    np.testing.assert_allclose(cols.sum(axis=-1), MODEL.actuation(q, x), rtol=1e-14, atol=1e-15)
    alpha = np.array([0.5, 2.0, 1.3])
    # positive homogeneity: identification scales efforts by gains alpha > 0
    np.testing.assert_allclose(cols @ alpha, MODEL.actuation(q, alpha * x), rtol=1e-13, atol=1e-14)
    # but not linear: reversing a pull is not the negative torque on a bent arm (|e| term)
    flipped = MODEL.actuation(q, -x)
    assert not np.allclose(flipped, -MODEL.actuation(q, x))


def test_actuation_jacobians_match_finite_differences():
    rng = np.random.default_rng(20)
    q = rng.uniform(-1, 1, 6)
    e = np.array([5.0, -8.0, 3.0])  # away from the kink at e = 0
    d_dq, d_de = MODEL.actuation_jacobians(q, e)
    h = 1e-6
    fd_q = np.stack([(MODEL.actuation(q + h * v, e) - MODEL.actuation(q - h * v, e)) / (2 * h) for v in np.eye(6)], -1)
    fd_e = np.stack([(MODEL.actuation(q, e + h * v) - MODEL.actuation(q, e - h * v)) / (2 * h) for v in np.eye(3)], -1)
    # torques ~0.5 N m: FD rounding ~1e-10, truncation ~h^2
    np.testing.assert_allclose(d_dq, fd_q, atol=1e-8)
    np.testing.assert_allclose(d_de, fd_e, atol=1e-8)

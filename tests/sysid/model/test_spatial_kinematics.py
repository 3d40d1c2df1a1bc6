"""Spatial PCC kinematics against high-precision arithmetic, the mocap frames <-> q conversion,
geometry and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.mocap.frames import curvatures_3d, frames_3d, segment_transform_3d
from sysid.errors import ParameterError
from sysid.model.spatial_kinematics import (
    SPATIAL_SERIES_THRESHOLD,
    bend_terms,
    spatial_backbone_curve,
    spatial_frames,
    spatial_point,
    spatial_point_hessian,
    spatial_point_jacobian,
    spatial_segment_transform,
)

D = np.array([0.012, 0.010, 0.015])
L0 = np.array([0.10, 0.08, 0.12])


def random_q(rng: np.random.Generator, n: int = 3, scale: float = 1.0) -> np.ndarray:
    """Bending angles up to ~2 rad per segment and elongations of a few mm."""
    q = np.empty((n, 3))
    q[:, :2] = rng.normal(size=(n, 2)) * D[:n, None] * scale
    q[:, 2] = rng.normal(size=n) * 0.005
    return q.reshape(-1)


def central(fun, q: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for k in range(q.size):
        dq = np.zeros_like(q)
        dq[k] = h
        cols.append((fun(q + dq) - fun(q - dq)) / (2 * h))
    return np.stack(cols, axis=-1)


# ---------------------------------------------------------------------- series vs mpmath
def test_bend_terms_match_high_precision_reference():
    mpmath = pytest.importorskip("mpmath")
    us = [0.0, 1e-300, 1e-18, 1e-9, 1e-4, 0.3, 1.0, SPATIAL_SERIES_THRESHOLD * (1 - 1e-15),
          SPATIAL_SERIES_THRESHOLD, 4.2, 9.0, 30.0]
    mpmath.mp.dps = 60
    for u in us:
        if u == 0.0:
            ref = [1, -mpmath.mpf(1) / 6, mpmath.mpf(2) / 120, mpmath.mpf(1) / 2, -mpmath.mpf(1) / 24,
                   mpmath.mpf(2) / 720]
        else:
            um = mpmath.mpf(u)
            a = lambda x: mpmath.sinc(mpmath.sqrt(x))  # noqa: E731
            b = lambda x: mpmath.sinc(mpmath.sqrt(x) / 2) ** 2 / 2  # noqa: E731  (1 - cos t)/t^2
            # one-sided (u >= 0) high-precision numerical derivatives of mpmath's own sinc
            ref = [a(um), mpmath.diff(a, um, 1, direction=1), mpmath.diff(a, um, 2, direction=1), b(um),
                   mpmath.diff(b, um, 1, direction=1), mpmath.diff(b, um, 2, direction=1)]
        got = bend_terms(u)
        for g, r in zip(got, ref):
            # 1e-13 relative: both the series and the closed forms are ~10 eps accurate (module notes)
            assert abs(float(g) - float(r)) <= 1e-13 * max(abs(float(r)), 1e-3), (u, float(g), float(r))


def test_bend_terms_vectorised_equals_scalar_path_and_is_continuous_at_threshold():
    edge = np.array([np.nextafter(SPATIAL_SERIES_THRESHOLD, 0.0), SPATIAL_SERIES_THRESHOLD])
    u = np.concatenate([np.linspace(0, 10, 37), edge])
    vec = np.stack(bend_terms(u))
    sca = np.stack([np.stack(bend_terms(x)) for x in u], axis=-1)
    np.testing.assert_allclose(vec, sca, rtol=1e-14, atol=1e-17)  # the same formulas, two code paths
    # one ulp apart the series (left) and the closed forms (right) agree to ~10 eps of each value
    jump = np.abs(vec[:, -1] - vec[:, -2])
    assert np.all(jump <= 1e-14 * np.abs(vec[:, -1]))


def test_point_matches_high_precision_rodrigues_near_and_at_straight():
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 50
    d, ell0 = 0.012, 0.1
    for dx, dy, dl in [(0.0, 0.0, 0.0), (1e-12, -3e-13, 1e-3), (2e-6, 1e-6, -2e-3), (0.004, -0.002, 0.0),
                       (0.024, 0.0, 0.001), (0.015, 0.02, 0.0)]:
        for s in (0.37, 1.0):
            got = spatial_segment_transform([dx, dy, dl], d, ell0, s)
            vx, vy = mpmath.mpf(s) * dx / d, mpmath.mpf(s) * dy / d
            th = mpmath.sqrt(vx**2 + vy**2)
            ell = mpmath.mpf(s) * (ell0 + dl)
            if th == 0:
                a, b = mpmath.mpf(1), mpmath.mpf(1) / 2
            else:
                a, b = mpmath.sin(th) / th, (1 - mpmath.cos(th)) / th**2
            kmat = mpmath.matrix([[0, -vx, -vy], [vx, 0, 0], [vy, 0, 0]])
            rot = mpmath.eye(3) + a * kmat + b * kmat * kmat
            pos = [ell * a, ell * b * vx, ell * b * vy]
            for r in range(3):
                for c in range(3):
                    assert abs(got[r, c] - float(rot[r, c])) <= 2e-16 * 4  # a few eps of entries <= 1
                assert abs(got[r, 3] - float(pos[r])) <= 4e-16 * ell0  # a few eps of the length


# ---------------------------------------------------------------------- the mocap convention
def test_frames_agree_with_the_mocap_conversion_and_round_trip_to_q():
    rng = np.random.default_rng(7)
    qs = np.stack([random_q(rng) for _ in range(20)] + [np.zeros(9)])
    fr = spatial_frames(qs, D, L0)
    ref = frames_3d(qs.reshape(-1, 3, 3), D, L0)  # sensing's own (independent) implementation
    np.testing.assert_allclose(fr, ref, rtol=0, atol=1e-14)  # both exact: a few eps of 0.3 m
    back, torsion = curvatures_3d(fr, D, L0)
    # frames -> q through softarm's mocap path gives back q (1e-12 m: the rotation log's accuracy)
    np.testing.assert_allclose(back.reshape(qs.shape), qs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(torsion, 0.0, atol=1e-12)  # PCC segments have no torsion


def test_partial_segment_is_the_segment_of_scaled_configuration():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q3 = random_q(rng, 1)
        s = float(rng.uniform(0, 1))
        got = spatial_segment_transform(q3, D[0], L0[0], s)
        # the first s of a PCC segment bends by s theta over s L: (s dx, s dy, s dL) with rest length s L0
        ref = segment_transform_3d((s * q3)[None], D[:1], s * L0[:1])[0]
        np.testing.assert_allclose(got, ref, atol=1e-15)


def test_planar_bending_is_the_001_arc_and_dy_bends_towards_z():
    d, ell0, theta = 0.01, 0.1, 0.9
    t = spatial_segment_transform([theta * d, 0.0, 0.0], d, ell0)
    # 001 eq. (1): (L sin q / q, L (1 - cos q)/q, 0) and a rotation by q about z
    np.testing.assert_allclose(t[:3, 3], [ell0 * np.sin(theta) / theta, ell0 * (1 - np.cos(theta)) / theta, 0],
                               atol=1e-16)
    np.testing.assert_allclose(t[:2, :2], [[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]],
                               atol=1e-16)
    tz = spatial_segment_transform([0.0, theta * d, 0.0], d, ell0)
    np.testing.assert_allclose(tz[:3, 3], [ell0 * np.sin(theta) / theta, 0, ell0 * (1 - np.cos(theta)) / theta],
                               atol=1e-16)


def test_backbone_is_arc_length_parametrised_and_tangent_is_the_frame_x_axis():
    rng = np.random.default_rng(11)
    q = random_q(rng)
    curve = spatial_backbone_curve(q, D, L0, points_per_segment=4000)
    seg_len = np.linalg.norm(np.diff(curve, axis=0), axis=1).reshape(3, -1).sum(axis=1)
    ell = L0 + q[2::3]
    # dense chords of an arc: relative shortfall (theta/P)^2/24 per segment < 1e-8
    np.testing.assert_allclose(seg_len, ell, rtol=1e-8)
    for i in range(3):
        h = 1e-6
        tangent = (spatial_point(q, D, L0, i, 0.5 + h)[:3, 3] - spatial_point(q, D, L0, i, 0.5 - h)[:3, 3]) / (2 * h)
        # dx/ds = L x_axis; the central difference has error ~ h^2 L theta^2 ~ 1e-13
        np.testing.assert_allclose(tangent, ell[i] * spatial_point(q, D, L0, i, 0.5)[:3, 0], atol=1e-9)


# ---------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("straight", [False, True])
def test_point_jacobian_and_hessian_match_finite_differences(straight):
    rng = np.random.default_rng(5)
    q = np.zeros(9) if straight else random_q(rng)
    for seg, s in [(0, 0.0), (0, 0.6), (1, 1.0), (2, 0.25), (2, 1.0)]:
        jac = spatial_point_jacobian(q, D, L0, seg, s)
        fd = central(lambda x, seg=seg, s=s: spatial_point(x, D, L0, seg, s)[:3, 3], q, 1e-7)
        # central differences of positions ~0.3 m with h = 1e-7 m: truncation ~h^2 |x'''| ~ 1e-8
        np.testing.assert_allclose(jac, fd, atol=1e-7)
        hess = spatial_point_hessian(q, D, L0, seg, s)
        fd2 = central(lambda x, seg=seg, s=s: spatial_point_jacobian(x, D, L0, seg, s), q, 1e-7)
        scale = max(np.abs(hess).max(), 1.0)
        np.testing.assert_allclose(hess, fd2, atol=1e-6 * scale)  # same argument, one order up
        np.testing.assert_allclose(hess, np.swapaxes(hess, -1, -2), atol=1e-12 * scale)  # symmetric


def test_angular_jacobian_matches_finite_differences_of_the_rotation():
    rng = np.random.default_rng(9)
    q = random_q(rng)
    for seg, s in [(0, 0.5), (2, 1.0)]:
        w = spatial_point_jacobian(q, D, L0, seg, s, angular=True)[3:]
        rot = spatial_point(q, D, L0, seg, s)[:3, :3]
        drot = central(lambda x, seg=seg, s=s: spatial_point(x, D, L0, seg, s)[:3, :3], q, 1e-7)  # (3, 3, 9)
        omega = np.einsum("ikn,jk->ijn", drot, rot)  # dR R^T, skew
        vee = np.stack([omega[2, 1], omega[0, 2], omega[1, 0]])
        np.testing.assert_allclose(w, vee, atol=1e-6 * np.abs(w).max())  # O(h^2) truncation


def test_full_rank_at_straight_configuration():
    # 000: the tip Jacobian of a segment is full rank at dx = dy = 0 (unlike the (phi, theta) chart)
    jac = spatial_point_jacobian(np.zeros(3), D[:1], L0[:1], 0, 1.0)
    half = L0[0] / (2 * D[0])  # d(tip_y)/d(dx) = L b(0) / d = L / (2 d)
    np.testing.assert_allclose(jac, [[0, 0, 1], [half, 0, 0], [0, half, 0]], atol=1e-15)
    assert np.linalg.matrix_rank(jac) == 3


def test_batches_broadcast():
    rng = np.random.default_rng(1)
    qs = np.stack([random_q(rng) for _ in range(6)]).reshape(2, 3, 9)
    jac = spatial_point_jacobian(qs, D, L0, 1, 0.3)
    assert jac.shape == (2, 3, 3, 9)
    np.testing.assert_allclose(jac[1, 2], spatial_point_jacobian(qs[1, 2], D, L0, 1, 0.3), atol=1e-15)
    assert spatial_point_hessian(qs, D, L0, 2, 1.0).shape == (2, 3, 3, 9, 9)
    assert spatial_backbone_curve(qs, D, L0, 5).shape == (2, 3, 16, 3)


def test_bad_input_raises_one_line_errors():
    with pytest.raises(ParameterError, match="3 n"):
        spatial_frames(np.zeros(4), D, L0)
    with pytest.raises(ParameterError, match="arc fraction"):
        spatial_point(np.zeros(9), D, L0, 0, 1.5)
    with pytest.raises(ParameterError, match="segment index"):
        spatial_point(np.zeros(9), D, L0, 3, 0.5)
    with pytest.raises(ParameterError, match="chamber_distance"):
        spatial_frames(np.zeros(9), -D, L0)

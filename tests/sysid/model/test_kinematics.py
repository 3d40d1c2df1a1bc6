"""Planar PCC kinematics against 001 eq. (1) written out by hand, geometry and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sysid.errors import ParameterError, ShapeError
from sysid.model.kinematics import (
    SERIES_THRESHOLD,
    backbone_curve,
    backbone_jacobian,
    backbone_point,
    chord_midpoint_jacobians,
    chord_midpoints,
    frames,
    segment_transform,
    sinc_terms,
)

LENGTHS = np.array([0.063, 0.08, 0.05, 0.07])

# curvatures drawn around the interesting places: exactly 0, tiny, the series threshold, large
curvature = st.one_of(
    st.just(0.0),
    st.floats(-1e-7, 1e-7),
    st.floats(2 * SERIES_THRESHOLD - 1e-6, 2 * SERIES_THRESHOLD + 1e-6),
    st.floats(-3.0, 3.0),
)
configs = st.lists(curvature, min_size=4, max_size=4).map(np.array)


def eq1(q: float, length: float) -> np.ndarray:
    """001 eq. (1) typed in literally (valid for q != 0)."""
    return np.array(
        [
            [np.cos(q), -np.sin(q), length * np.sin(q) / q],
            [np.sin(q), np.cos(q), length * (1 - np.cos(q)) / q],
            [0.0, 0.0, 1.0],
        ]
    )


def central_difference(fun, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """``(..., n)`` derivative of ``fun`` along every coordinate of ``q`` (last axis)."""
    cols = []
    for j in range(q.shape[-1]):
        dq = np.zeros_like(q)
        dq[j] = h
        cols.append((fun(q + dq) - fun(q - dq)) / (2 * h))
    return np.stack(cols, axis=-1)


# ---------------------------------------------------------------------- sinc and its series
def test_sinc_terms_match_high_precision_reference():
    mpmath = pytest.importorskip("mpmath")
    xs = [1e-300, 1e-9, 1e-4, 0.05, 0.2, SERIES_THRESHOLD * (1 - 1e-15), SERIES_THRESHOLD, 0.26, 0.7, 2.0, 3.1]
    xs = xs + [-x for x in xs]
    got = np.array(sinc_terms(np.array(xs)))  # vectorised path
    np.testing.assert_allclose(np.array([sinc_terms(x) for x in xs]).T, got, rtol=1e-14, atol=1e-300)  # scalar path
    for k, x in enumerate(xs):
        # the closed forms cancel ~2 log10(1/|x|) digits: carry 40 more than that
        mpmath.mp.dps = 40 + int(2 * max(0.0, -np.log10(abs(x))))
        t = mpmath.mpf(x)
        s, c = mpmath.sin(t), mpmath.cos(t)
        ref = [s / t, (t * c - s) / t**2, ((2 - t**2) * s - 2 * t * c) / t**3]
        # 1e-13 relative: the closed forms lose at most 6 eps/x^2 ~ 1e-14 just above the threshold,
        # the series is truncated below 1e-20; 1e-300 is the absolute floor for f1 ~ -x/3 at x = 1e-300
        np.testing.assert_allclose(got[:, k], [float(r) for r in ref], rtol=1e-13, atol=1e-300)
    f0, f1, f2 = sinc_terms(0.0)
    assert (float(f0), float(f1)) == (1.0, 0.0)
    assert float(f2) == pytest.approx(-1.0 / 3.0, rel=1e-15)  # series constant, exact to rounding


@pytest.mark.parametrize("size", [1, 64])  # one configuration (scalar maths) and a batch (vectorised)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_sinc_terms_continuous_across_series_threshold(sign, size):
    below = np.full(size, sign * np.nextafter(SERIES_THRESHOLD, 0.0))  # series branch
    at = np.full(size, sign * SERIES_THRESHOLD)  # closed-form branch
    lo, hi = np.array(sinc_terms(below)), np.array(sinc_terms(at))
    # values (f0) and first derivatives (f1 of f0, f2 of f1) agree to 1e-12 relative; the true
    # functions change by only ~|f'| * 3e-17 over one ulp, far below that
    np.testing.assert_allclose(lo, hi, rtol=1e-12, atol=0)


def test_sinc_terms_scalar_and_vectorised_paths_agree():
    rng = np.random.default_rng(0)
    x = np.concatenate([[0.0, -0.0, 1e-300, SERIES_THRESHOLD, -SERIES_THRESHOLD], rng.uniform(-4, 4, 59)])
    batch = np.array(sinc_terms(x))
    single = np.array([sinc_terms(v) for v in x]).T
    # same series and closed forms; math.sin vs np.sin and Horner vs powers differ by a few ulps
    np.testing.assert_allclose(single, batch, rtol=1e-14, atol=1e-300)


@pytest.mark.parametrize("x0", [0.0, 0.1, SERIES_THRESHOLD, 0.4, 1.7])
def test_sinc_derivatives_agree_with_finite_differences(x0):
    h = 1e-5
    f = [np.array(sinc_terms(np.array([x0 - h, x0 + h]))[k]) for k in range(3)]
    mid = np.array(sinc_terms(x0))
    # central differences: truncation h^2 |f'''|/6 < 1e-11, rounding eps/h ~ 1e-11
    np.testing.assert_allclose((f[0][1] - f[0][0]) / (2 * h), mid[1], atol=1e-9)
    np.testing.assert_allclose((f[1][1] - f[1][0]) / (2 * h), mid[2], atol=1e-9)


# ---------------------------------------------------------------------- transforms and frames
def test_segment_transform_is_001_eq1():
    rng = np.random.default_rng(1)
    q = rng.uniform(-3, 3, 50)
    length = rng.uniform(0.01, 0.2, 50)
    got = segment_transform(q, length)
    want = np.stack([eq1(a, b) for a, b in zip(q, length)])
    # same trigonometry, translation rearranged as L sinc(q/2) (cos, sin)(q/2): rounding only
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-16)


def test_segment_transform_straight_and_near_straight():
    np.testing.assert_array_equal(segment_transform(0.0, 0.1), [[1, 0, 0.1], [0, 1, 0], [0, 0, 1]])
    q = 1e-9
    t = segment_transform(q, 0.1)
    # Taylor: L sin q / q = L (1 - q^2/6), L (1 - cos q)/q = L q/2 (1 - q^2/12); q^2 terms ~1e-19
    assert t[0, 2] == pytest.approx(0.1, rel=1e-16)
    assert t[1, 2] == pytest.approx(0.1 * q / 2, rel=1e-15)


def test_frames_compose_eq1_by_hand():
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = rng.uniform(-2, 2, 4)
        got = frames(q, LENGTHS)
        t = np.eye(3)
        np.testing.assert_array_equal(got[0], np.eye(3))
        for i in range(4):
            t = t @ eq1(q[i], LENGTHS[i])
            # products of four transforms: a few ulps of the 0.3 m reach
            np.testing.assert_allclose(got[i + 1], t, rtol=1e-12, atol=1e-15)


def test_frames_of_straight_arm_are_exact():
    f = frames(np.zeros(4), LENGTHS)
    np.testing.assert_array_equal(f[:, :2, :2], np.broadcast_to(np.eye(2), (5, 2, 2)))
    np.testing.assert_allclose(f[:, 0, 2], np.concatenate(([0.0], np.cumsum(LENGTHS))), rtol=1e-15)
    np.testing.assert_array_equal(f[:, 1, 2], 0.0)


# ---------------------------------------------------------------------- backbone
@pytest.mark.parametrize("segment", [0, 2, 3])
def test_backbone_point_hits_the_frames_at_segment_ends(segment):
    q = np.array([0.4, -0.9, 1.3, 0.0])
    f = frames(q, LENGTHS)
    np.testing.assert_allclose(backbone_point(q, LENGTHS, segment, 0.0), f[segment, :2, 2], rtol=0, atol=1e-16)
    np.testing.assert_allclose(
        backbone_point(q, LENGTHS, segment, LENGTHS[segment]), f[segment + 1, :2, 2], rtol=0, atol=1e-16
    )


@pytest.mark.parametrize("segment", [0, 1, 3])
def test_backbone_is_unit_speed_with_linear_heading(segment):
    q = np.array([0.4, -0.9, 1.3, 1e-12])
    s = np.linspace(0.1, 0.9, 5) * LENGTHS[segment]
    h = 1e-6
    tangent = (backbone_point(q, LENGTHS, segment, s + h) - backbone_point(q, LENGTHS, segment, s - h)) / (2 * h)
    heading = q[:segment].sum() + q[segment] * s / LENGTHS[segment]
    # central difference: truncation h^2 kappa^2 / 6 ~ 1e-9 for kappa ~ 25 1/m, rounding ~1e-10
    np.testing.assert_allclose(tangent, np.stack((np.cos(heading), np.sin(heading)), -1), atol=1e-8)


def test_backbone_lies_on_circle_of_radius_L_over_q():
    q = np.array([0.4, -0.9, 1.3, 2.5])
    f = frames(q, LENGTHS)
    for i in range(4):
        radius = LENGTHS[i] / q[i]
        normal = f[i, :2, 1]
        centre = f[i, :2, 2] + radius * normal
        pts = backbone_point(q, LENGTHS, i, np.linspace(0, LENGTHS[i], 7))
        # distances of order 0.1 m computed from sums of chords: rounding ~1e-16 m
        np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=-1), abs(radius), rtol=1e-13)


@settings(max_examples=40, deadline=None)
@given(q=configs, segment=st.integers(0, 3), frac=st.floats(0.0, 1.0))
def test_backbone_jacobian_matches_finite_differences(q, segment, frac):
    s = frac * LENGTHS[segment]
    jac = backbone_jacobian(q, LENGTHS, segment, s)
    fd = central_difference(lambda x: backbone_point(x, LENGTHS, segment, s), q)
    # central differences with h = 1e-6: truncation h^2 |d3p/dq3| ~ 1e-13 m, rounding eps*0.3/h ~ 1e-10 m
    np.testing.assert_allclose(jac, fd, atol=1e-9)
    assert np.all(jac[:, segment + 1:] == 0.0)


def test_chord_midpoints_are_means_of_segment_ends():
    rng = np.random.default_rng(3)
    q = rng.uniform(-2, 2, (6, 4))
    ends = frames(q, LENGTHS)[..., :2, 2]
    np.testing.assert_allclose(chord_midpoints(q, LENGTHS), 0.5 * (ends[..., :-1, :] + ends[..., 1:, :]), atol=1e-16)


@settings(max_examples=40, deadline=None)
@given(q=configs)
def test_chord_midpoint_jacobians_match_finite_differences(q):
    jac = chord_midpoint_jacobians(q, LENGTHS)
    fd = central_difference(lambda x: chord_midpoints(x, LENGTHS), q)
    # as for the backbone Jacobian: FD error below 1e-10 m/rad
    np.testing.assert_allclose(jac, fd, atol=1e-9)
    assert np.all(np.triu(jac[:, 0, :], 1) == 0) and np.all(np.triu(jac[:, 1, :], 1) == 0)


def test_positions_and_jacobians_continuous_across_series_threshold():
    # the chain evaluates sinc at q/2: the switch is at q = 2 * SERIES_THRESHOLD
    q_at = np.array([0.3, 2 * SERIES_THRESHOLD, -0.7, 2 * SERIES_THRESHOLD])
    q_below = q_at.copy()
    q_below[[1, 3]] = np.nextafter(2 * SERIES_THRESHOLD, 0.0)
    for fun in (chord_midpoints, chord_midpoint_jacobians, lambda q, L: backbone_jacobian(q, L, 3, 0.03)):
        a, b = fun(q_below, LENGTHS), fun(q_at, LENGTHS)
        # one ulp of q moves these by ~1e-17; the two branches agree to ~1e-14 relative
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def test_straight_arm_jacobian_is_lever_arm_about_segment_middles():
    # at q = 0, bending segment j moves a point at x by (x - x_mid_j) dq_j sideways (hand derivation:
    # the end of segment j moves L_j q_j / 2, everything beyond rotates by q_j about that end); a point
    # at arc s on the bending segment itself moves (1 - cos(q s/L))/(q/L) ~ q s^2 / (2 L)
    jac = backbone_jacobian(np.zeros(4), LENGTHS, 2, 0.02)
    x = LENGTHS[:2].sum() + 0.02
    mids = np.cumsum(LENGTHS) - LENGTHS / 2
    want_y = np.array([x - mids[0], x - mids[1], 0.02**2 / (2 * LENGTHS[2]), 0.0])
    np.testing.assert_allclose(jac[1], want_y, rtol=1e-14)
    np.testing.assert_array_equal(jac[0], 0.0)


# ---------------------------------------------------------------------- curves, batches, errors
def test_backbone_curve_samples_the_backbone():
    q = np.array([0.4, -0.9, 1.3, 0.0])
    curve = backbone_curve(q, LENGTHS, points_per_segment=8)
    assert curve.shape == (4 * 8 + 1, 2)
    np.testing.assert_array_equal(curve[0], [0.0, 0.0])
    ends = frames(q, LENGTHS)[1:, :2, 2]
    np.testing.assert_allclose(curve[8::8], ends, atol=1e-16)
    np.testing.assert_allclose(curve[3], backbone_point(q, LENGTHS, 0, 3 / 8 * LENGTHS[0]), atol=1e-16)
    steps = np.linalg.norm(np.diff(curve, axis=0), axis=-1)
    arc = np.repeat(LENGTHS / 8, 8)
    kappa = np.repeat(q / LENGTHS, 8)
    # a chord is never longer than its arc, and shorter by at most kappa^2 ds^3 / 24 (Taylor of
    # 2 sin(kappa ds/2)/kappa); 1e-14 relative leaves room for rounding
    assert np.all(steps <= arc * (1 + 1e-14))
    assert np.all(steps >= arc - kappa**2 * arc**3 / 24 - 1e-14 * arc)


def test_batches_match_per_sample_results():
    rng = np.random.default_rng(4)
    q = rng.uniform(-2, 2, (3, 2, 4))
    s = rng.uniform(0, LENGTHS[1], (3, 2))
    flat = q.reshape(-1, 4)
    for fun in (
        lambda x: frames(x, LENGTHS),
        lambda x: chord_midpoints(x, LENGTHS),
        lambda x: chord_midpoint_jacobians(x, LENGTHS),
        lambda x: backbone_curve(x, LENGTHS, 5),
    ):
        got = fun(q)
        want = np.stack([fun(x) for x in flat]).reshape(got.shape)
        # vectorised and one-at-a-time evaluations may take different SIMD paths: a few ulps
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-17)
    got = backbone_jacobian(q, LENGTHS, 1, s)
    want = np.stack([backbone_jacobian(x, LENGTHS, 1, si) for x, si in zip(flat, s.ravel())])
    np.testing.assert_allclose(got, want.reshape(got.shape), rtol=1e-14, atol=1e-17)
    # s broadcast against one configuration: many points along a segment at once
    pts = backbone_point(flat[0], LENGTHS, 1, np.array([0.0, 0.01, 0.02]))
    assert pts.shape == (3, 2)


def test_bad_arguments_are_rejected_with_the_field_named():
    q = np.zeros(4)
    with pytest.raises(ParameterError, match="segment"):
        backbone_point(q, LENGTHS, 4, 0.0)
    with pytest.raises(ParameterError, match="s: arc length"):
        backbone_point(q, LENGTHS, 0, 0.1)
    with pytest.raises(ParameterError, match="lengths"):
        frames(q, LENGTHS[:3])
    with pytest.raises(ShapeError, match="q"):
        frames("abc", LENGTHS)
    with pytest.raises(ParameterError, match="points_per_segment"):
        backbone_curve(q, LENGTHS, 0)

"""Channel agreement through the reference model: a reversed, rescaled or shifted channel is named."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.sensors.shift import (
    GAIN_MARGIN,
    ChannelConsistency,
    ShiftCheck,
    check_shift,
    consistency_fit,
    consistency_reference,
    monomials,
)
from sysid.errors import DataError, ShapeError

FIELDS = ("c0", "c1", "c2", "c3", "c4")
MONS = monomials(2, 2)  # 1, u0, u1, u0², u0 u1, u1²
# five sensors reading two coordinates: a linear direction each plus a small curvature
COEF = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [1.0, -1.0, 0.0, 0.0, 0.7],
    [0.0, 0.0, 1.0, -1.0, 0.7],
    [0.1, 0.05, 0.0, 0.0, 0.05],
    [0.0, 0.0, 0.0, 0.0, 0.1],
    [0.0, 0.0, -0.1, 0.05, 0.0],
])


def _reading(u: np.ndarray) -> np.ndarray:
    """The reference model itself, written out: sum of coefficient times monomial."""
    F = np.stack([np.ones(len(u)), u[:, 0], u[:, 1], u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2], axis=1)
    return F @ COEF


def _session(seed: int, n: int = 1000, low: float = -1.5, high: float = 1.5) -> np.ndarray:
    """Poses held for 50 samples each, 1 % noise on every channel."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(low, high, size=(n // 50, 2)), 50, axis=0)
    return _reading(u) + rng.normal(0.0, 0.01, size=(len(u), 5))


@pytest.fixture(scope="module")
def reference() -> ChannelConsistency:
    return consistency_reference({f"s{i}": _session(i) for i in range(5)}, FIELDS, coef=COEF, degree=2,
                                 groups=1, n_targets=2)


def test_a_clean_session_agrees_even_when_it_moves_differently(reference):
    assert MONS[3] == (0, 0)  # the documented monomial order the coefficients above follow
    # the training saw poses all over [-1.5, 1.5]²; this session stays in one corner
    chk = check_shift(reference, _session(10, low=0.2, high=1.2))
    assert isinstance(chk, ShiftCheck) and chk.ok and chk.flagged_fields == ()
    # exact model, 1 % noise: gains within 5 % and offsets within 0.05 of what the others imply
    np.testing.assert_allclose(chk.gain, 1.0, atol=0.05)
    np.testing.assert_allclose(chk.offset, 0.0, atol=0.05)


def test_a_reversed_a_rescaled_and_a_shifted_channel_are_named(reference):
    for j, change, what in ((1, lambda z: -z, "sign reversed"), (2, lambda z: 1.6 * z, "gain x1.6"),
                            (3, lambda z: z + 1.0, "offset +1.0")):
        z = _session(11).copy()
        z[:, j] = change(z[:, j])
        chk = check_shift(reference, z)
        assert chk.flagged[j] and what in chk.describe(j), (j, chk.describe(j))
        # its neighbours are predicted partly from it: they may be named too, but none stands out more
        # (c0 and c1 read opposite directions, so a reversed c1 makes c0 look reversed as well)
        dev = np.maximum(np.abs(chk.gain - 1.0) / chk.gain_tolerance, np.abs(chk.offset) / chk.offset_tolerance)
        dev[chk.gain <= 0] = np.inf
        assert dev[j] == dev.max()
        msg = chk.message("s9", "calibrate it")
        assert f"c{j} (" in msg and msg.endswith("calibrate it") and "\n" not in msg


def test_the_tolerance_is_what_training_showed_or_three_augmentation_deviations(reference):
    # exact sessions: the training deviations are noise-sized, so the margin dominates
    assert np.all(reference.seen_gain < 0.05) and np.all(reference.verifiable)
    z = _session(12).copy()
    z[:, 4] = 1.2 * z[:, 4]  # +20 %: beyond 3 rms + margin, within 3 x 5 % + margin
    assert check_shift(reference, z).flagged[4]
    chk = check_shift(reference, z, augment_gain=0.05)
    assert not chk.flagged[4] and chk.gain_tolerance[4] == pytest.approx(0.15 + GAIN_MARGIN)


def test_too_few_channels_give_no_verdict_and_bad_input_is_refused(reference):
    two = consistency_reference({"s": _session(0)[:, :2]}, ("a", "b"), coef=COEF[:, :2], degree=2, groups=1,
                                n_targets=2)
    assert not two.verifiable.any() and check_shift(two, _session(1)[:, :2] * -1.0).ok  # nothing to judge by
    again = ChannelConsistency.from_dict(reference.to_dict())
    s0, b0 = consistency_fit(reference, _session(13))
    s1, b1 = consistency_fit(again, _session(13))
    np.testing.assert_allclose(s1, s0, rtol=1e-12)
    with pytest.raises(ShapeError, match="channels"):
        check_shift(reference, np.zeros((100, 3)))
    with pytest.raises(DataError, match="at least 10"):
        check_shift(reference, np.zeros((5, 5)))
    with pytest.raises(DataError, match="incomplete"):
        ChannelConsistency.from_dict({"fields": []})

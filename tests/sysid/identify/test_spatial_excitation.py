"""The common-pressure record and the predicted (Cramer-Rao) standard errors of the spatial fit.

One short record of a 1-segment SoPrA-like arm keeps the simulations cheap (11 per record); the
checks are closed forms of the commands and of the Cramer-Rao bound (it scales with the noise,
information adds over records) and the physics of the excitation (a common pressure drives the
elongation with three times a chamber's force).
"""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import ParameterError
from sysid.identify.experiment import Experiment
from sysid.identify.spatial_excitation import common_pressure_squares, predicted_standard_errors
from sysid.model.spatial_params import SpatialArmParams, sopra_like

NOISE = 3e-4  # mocap position noise [m]


def _planned(p: SpatialArmParams, u: np.ndarray, t: np.ndarray, name: str) -> Experiment:
    """A planned record: commands only (q is not used by the bound)."""
    return Experiment(t=t, u=u, q=np.zeros((t.size, p.n_q)), command_unit="bar", name=name)


def _noise_std(p: SpatialArmParams) -> np.ndarray:
    d, length = np.repeat(p.chamber_distance, 3), np.repeat(p.lengths, 3)
    return np.where(np.arange(p.n_q) % 3 == 2, NOISE, 2 * d * NOISE / length)


def test_common_pressure_squares_are_each_segments_chambers_together() -> None:
    p = sopra_like(3)
    t = np.arange(0.0, 6.0, 0.01)
    u = common_pressure_squares(p, t, 2.5)
    assert u.shape == (t.size, 9)
    seg = np.asarray(p.actuation.segment) - 1
    for i in range(3):
        cols = u[:, seg == i]
        assert np.all(cols == cols[:, :1])  # one common pressure per segment (exact copies)
        assert set(np.unique(cols)) <= {0.0, 2.5}
        # holds of 0.1 s at the tip, 50 ms longer per segment towards the base: floor(6 / hold) switches
        hold = 0.1 + 0.05 * (2 - i)
        assert np.count_nonzero(np.diff(cols[:, 0])) == int(np.floor(6.0 / hold - 1e-9))
    assert np.all(u[0] == 0.0)
    with pytest.raises(ParameterError, match="pmax"):
        common_pressure_squares(p, t, -1.0)


def _rotating(p: SpatialArmParams, t: np.ndarray, shift: int) -> Experiment:
    """One chamber at a time: 0.1-s holds between 0 and 2.5 bar, the next chamber every other hold."""
    k = np.floor(t / 0.1 + 1e-9).astype(int)
    u = np.zeros((t.size, 3))
    u[np.arange(t.size), (k // 2 + shift) % 3] = 2.5 * (k % 2)
    return _planned(p, u, t, f"rotating {shift}")


def test_predicted_errors_scale_with_noise_and_see_the_common_pressure() -> None:
    p = sopra_like(1).replace(actuation_gamma=[0.045, 0.05, 0.055])
    t = np.arange(0.0, 1.2, 0.01)  # 12 switches of the tip's square wave; rtol 1e-4 as the fit's simulations
    common = _planned(p, common_pressure_squares(p, t, 2.5), t, "common")
    sd = _noise_std(p)
    one = predicted_standard_errors(p, [common], noise_std=sd, rtol=1e-4)
    assert set(one) == {"bending_stiffness[0]", "elongation_stiffness[0]", "bending_damping[0]",
                        "elongation_damping[0]", "gain[0]", "gain[1]", "gain[2]", "gamma[0]", "gamma[1]", "gamma[2]"}
    # Cramer-Rao: the covariance scales with the noise variance, so every standard error doubles with
    # the noise (the same simulations, only the weights change: round-off level)
    twice = predicted_standard_errors(p, [common], noise_std=2 * sd, rtol=1e-4)
    np.testing.assert_allclose([twice[k] for k in one], [2 * one[k] for k in one], rtol=1e-8)
    # beside a record of one chamber at a time, a common-pressure record (three chambers' force on dL,
    # no bending) determines the elongation damping better than a second one-at-a-time record: its
    # information there is ~9x a one-chamber record's; measured 1.75x smaller error; > 1.4 leaves room
    # for the bending's share
    with_common = predicted_standard_errors(p, [_rotating(p, t, 0), common], noise_std=sd, rtol=1e-4)
    without = predicted_standard_errors(p, [_rotating(p, t, 0), _rotating(p, t, 1)], noise_std=sd, rtol=1e-4)
    assert without["elongation_damping[0]"] > 1.4 * with_common["elongation_damping[0]"], (without, with_common)


def test_predicted_errors_need_the_noise() -> None:
    p = sopra_like(1)
    t = np.arange(0.0, 1.0, 0.01)
    rec = _planned(p, common_pressure_squares(p, t, 2.5), t, "planned")
    with pytest.raises(ParameterError, match="noise_std"):
        predicted_standard_errors(p, [rec])
    with pytest.raises(ParameterError, match="noise_std"):
        predicted_standard_errors(p, [rec], noise_std=np.zeros(3))

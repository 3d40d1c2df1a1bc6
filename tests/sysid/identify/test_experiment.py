"""Experiment validation."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import DataError, ShapeError
from sysid.identify.experiment import Experiment


def _exp(**kw):
    t = np.linspace(0, 1, 11)
    base = dict(t=t, u=np.zeros((11, 2)), q=np.zeros((11, 2)))
    base.update(kw)
    return Experiment(**base)


def test_basic_properties_and_read_only():
    e = _exp(name="x")
    assert e.n_samples == 11 and e.n_segments == 2 and e.n_actuators == 2
    assert e.dt == pytest.approx(0.1) and e.duration == pytest.approx(1.0)
    with pytest.raises(ValueError):
        e.q[0, 0] = 1.0  # arrays are frozen with the dataclass


def test_rejects_bad_time_and_shapes():
    with pytest.raises(DataError, match="strictly increasing"):
        _exp(t=np.r_[0.0, 0.0, np.linspace(0.2, 1, 9)])
    with pytest.raises(ShapeError, match="qd must have 2 columns"):
        _exp(qd=np.zeros((11, 3)))
    with pytest.raises(ShapeError, match=r"u must be \(N=11"):
        _exp(u=np.zeros((10, 2)))
    with pytest.raises(DataError, match="NaN"):
        _exp(q=np.full((11, 2), np.nan))
    with pytest.raises(DataError, match="f_ext_point"):
        _exp(f_ext=np.zeros((11, 2)))


def test_slice_keeps_times():
    e = _exp().slice(0.25, 0.75)
    np.testing.assert_allclose(e.t, [0.3, 0.4, 0.5, 0.6, 0.7])

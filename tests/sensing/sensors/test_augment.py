"""Training augmentation of the MLP and the temporal model: random per-channel gains, offsets and drifts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sensing.sensors.regressors import MLPRegressor, TemporalRegressor
from sysid.errors import ParameterError

torch.set_num_threads(1)

TINY = {"TemporalRegressor": {"lags": 3, "stride": 4, "hidden": 8, "members": 2, "batch_size": 64,
                              "max_epochs": 3},
        "MLPRegressor": {"hidden_sizes": (8,), "batch_size": 128, "max_epochs": 3}}


def _data(n: int = 600) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(0.0, 0.05, size=(n, 2)), axis=0)
    x = np.c_[y, -y, y[:, :1] * y[:, 1:]] + rng.normal(0.0, 0.01, size=(n, 5))
    return x, y


@pytest.mark.parametrize("cls", [TemporalRegressor, MLPRegressor])
def test_augmentation_changes_the_training_and_stays_seeded(cls):
    x, y = _data()
    kw = TINY[cls.__name__]
    plain = cls(**kw, seed=1, progress=False).fit(x, y)
    aug = {"augment_gain": 0.1, "augment_offset": 0.1, "augment_drift": 0.1}
    a = cls(**kw, seed=1, progress=False, **aug).fit(x, y)
    b = cls(**kw, seed=1, progress=False, **aug).fit(x, y)
    pa, pb, pp = a.predict(x), b.predict(x), plain.predict(x)
    # the same seed draws the same augmentation: the same weights up to float32 rounding
    np.testing.assert_allclose(pa, pb, rtol=1e-6, atol=1e-9, equal_nan=True)
    assert np.nanmax(np.abs(pa - pp)) > 1e-4  # and the draws did change what was learned
    assert a.get_params()["augment_gain"] == 0.1


@pytest.mark.parametrize("cls", [TemporalRegressor, MLPRegressor])
def test_a_negative_augmentation_is_refused_and_old_settings_still_load(cls):
    x, y = _data(300)
    with pytest.raises(ParameterError, match="augment_offset"):
        cls(**TINY[cls.__name__], augment_offset=-0.1, progress=False).fit(x, y)
    m = cls(**TINY[cls.__name__], progress=False).fit(x, y)
    old = {k: v for k, v in m.get_params().items() if not k.startswith("augment_")}  # a card from before
    again = cls.from_state(old, m.state_arrays())
    assert again.augment_gain == 0.0
    np.testing.assert_allclose(again.predict(x), m.predict(x), rtol=1e-6, equal_nan=True)

"""Learned maps from raw sensor samples to the configuration (or any recorded target).

Four estimators with scikit-learn conventions (hyperparameters stored untouched in
``__init__``, validated in :meth:`fit`, learned values in attributes ending in ``_``, ``fit``
returns ``self``):

* :class:`RidgeRegressor`: closed-form ridge regression on the current sample (the baseline);
* :class:`MLPRegressor`: a static multilayer perceptron on the current sample;
* :class:`TemporalRegressor`: over a window of past samples, a linear base (lagged samples and
  their powers, ridge with a calibration-error penalty) plus a small ensemble of MLP
  corrections weighted on validation (:mod:`sensing.sensors.features`), which undoes the
  sensors' lag and anticipates it;
* :class:`LaggedRidgeRegressor`: closed-form ridge over the current sample, a few past samples
  and their powers (the strong linear baseline for the temporal model), its penalty and degree
  chosen on the last 20 % of the training data.

The MLP and the temporal model can be trained with random per-channel gains, offsets and drifts added to
their inputs (``augment_gain``, ``augment_offset``, ``augment_drift``; off by default), so that
they do not rely on a perfect per-session calibration (:mod:`sensing.sensors.calibration`).

Data are time series: ``X`` is ``(N, C)`` raw sensor samples on a uniform clock and ``y`` is
``(N, T)`` targets (NaN = missing, masked out of the loss), or lists of such arrays (one per
contiguous block; no window ever crosses from one block into another).  A model with window
``W`` predicts from samples ``k - W + 1 .. k``; :meth:`predict` returns NaN for the first
``W - 1`` rows of each block, which lack history.  Inputs and targets are normalised with
statistics of the training data; the statistics are kept with the model and applied inside
:meth:`export_module`, so that deployments feed raw sensor values.

The torch models train deterministically on the CPU for a given ``seed`` (the global torch RNG
is left untouched), stop early on the validation blocks and report progress through ``tqdm``
(quiet when not on a terminal) or a ``callback(epoch, train_loss, val_loss)``.  Set
``torch.set_num_threads`` yourself (1 in tests: small models get much slower when the
threads fight over busy cores).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sensing.sensors.features import (
    DRIFT_CROP,
    degree_candidates,
    degree_ridge,
    degree_setting,
    lagged_features,
    temporal_modules,
    torch_powers,
)
from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError

__all__ = ["RidgeRegressor", "LaggedRidgeRegressor", "MLPRegressor", "TemporalRegressor", "make_regressor",
           "REGRESSORS"]

Callback = Callable[[int, float, float], None]


# =============================================================================== data helpers
def _blocks(X: Any, y: Any = None, *, name: str = "X") -> tuple[list[np.ndarray], list[np.ndarray] | None, bool]:
    """Normalise the ``X``/``y`` arguments to lists of 2-D float arrays; also say if X was a list."""
    is_list = isinstance(X, (list, tuple))
    xs = [np.asarray(a, dtype=np.float64) for a in (X if is_list else [X])]
    for i, a in enumerate(xs):
        if a.ndim != 2:
            raise ShapeError(f"{name}[{i}]: expected (n_samples, n_sensors), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DataError(f"{name}[{i}]: sensor values must be finite; split the data at missing samples "
                            "(sensing.sensors.dataset.build_dataset does this)")
    if not xs:
        raise DataError(f"{name}: no data")
    widths = {a.shape[1] for a in xs}
    if len(widths) != 1:
        raise ShapeError(f"{name}: blocks have different numbers of sensor columns {sorted(widths)}")
    if y is None:
        return xs, None, is_list
    ys_in = y if isinstance(y, (list, tuple)) else [y]
    ys = []
    for a in ys_in:
        a = np.asarray(a, dtype=np.float64)
        a = a[:, None] if a.ndim == 1 else a
        ys.append(a)
    if len(ys) != len(xs) or any(a.shape[0] != b.shape[0] for a, b in zip(xs, ys)):
        raise ShapeError(f"y: expected one (n_samples, n_targets) array per block of {name} with the same lengths, "
                         f"got {[a.shape for a in ys]} for {[a.shape for a in xs]}")
    if len({a.shape[1] for a in ys}) != 1:
        raise ShapeError("y: blocks have different numbers of targets")
    return xs, ys, is_list


def _stats(xs: list[np.ndarray], ys: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    X = np.concatenate(xs)
    Y = np.concatenate(ys)
    xm, xsd = X.mean(axis=0), X.std(axis=0)
    if np.any(xsd <= 0):
        j = int(np.flatnonzero(xsd <= 0)[0])
        raise DataError(f"sensor column {j} is constant in the training data: a dead or disconnected sensor; "
                        "repair it or drop the column")
    finite = np.isfinite(Y)
    if not np.all(finite.any(axis=0)):
        j = int(np.flatnonzero(~finite.any(axis=0))[0])
        raise DataError(f"target column {j} has no valid sample in the training data")
    ym, ysd = np.nanmean(Y, axis=0), np.nanstd(Y, axis=0)
    return xm, xsd, ym, np.where(ysd > 0, ysd, 1.0)


def _check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ParameterError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_positive_float(name: str, value: Any, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: expected a number, got {value!r}") from err
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ParameterError(f"{name}: expected {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _check_groups(groups: Any, n_in: int, n_out: int) -> int:
    g = _check_positive_int("groups", groups)
    if n_in % g or n_out % g:
        raise ParameterError(
            f"groups={g}: {n_in} sensor columns and {n_out} targets must both split into {g} equal groups "
            "(e.g. 4 sensors and 3 coordinates per segment); use groups=1"
        )
    return g


def _augment(z: Any, params: Any, rng: np.random.Generator) -> Any:
    """Random per-channel gain, offset and linear drift on standardised inputs (a training batch).

    ``z`` is ``(B, C)`` (one sample each) or ``(B, C, L)`` (crops; the drift runs linearly from
    ``-d/2`` to ``+d/2`` over the crop).  Gains act about the training mean (``z = 0``): ``z' =
    (1 + g) z + o + drift`` with ``g``, ``o``, ``d`` normal with standard deviations
    ``augment_gain`` [1], ``augment_offset`` and ``augment_drift`` [training std].
    """
    import torch

    sg, so, sd = float(params.augment_gain), float(params.augment_offset), float(params.augment_drift)
    if sg == 0.0 and so == 0.0 and (sd == 0.0 or z.ndim == 2):
        return z
    shape = (z.shape[0], z.shape[1]) + ((1,) if z.ndim == 3 else ())
    g = torch.as_tensor(rng.normal(0.0, 1.0, size=shape) * sg, dtype=z.dtype)
    o = torch.as_tensor(rng.normal(0.0, 1.0, size=shape) * so, dtype=z.dtype)
    out = z * (1.0 + g) + o
    if z.ndim == 3 and sd > 0.0:
        d = torch.as_tensor(rng.normal(0.0, 1.0, size=shape) * sd, dtype=z.dtype)
        out = out + d * torch.linspace(-0.5, 0.5, z.shape[2], dtype=z.dtype)
    return out


def _check_augment(est: Any) -> None:
    for k in ("augment_gain", "augment_offset", "augment_drift"):
        _check_positive_float(k, getattr(est, k), allow_zero=True)


class _Base:
    """What every regressor shares: input checks, prediction over blocks, persistence."""

    kind: str = ""
    _learned = ("x_mean_", "x_scale_", "y_mean_", "y_scale_")

    # ------------------------------------------------------------------ sklearn plumbing
    def get_params(self) -> dict[str, Any]:
        """Hyperparameters, as given to ``__init__``."""
        return {k: getattr(self, k) for k in self._param_names}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def _check_fitted(self) -> None:
        if not hasattr(self, "x_mean_"):
            raise NotIdentifiableError(f"{type(self).__name__} is not fitted; call fit(X, y) first")

    def _check_X(self, xs: list[np.ndarray]) -> None:
        if xs[0].shape[1] != self.n_features_in_:
            raise ShapeError(
                f"X has {xs[0].shape[1]} sensor columns but the model was trained on {self.n_features_in_}; "
                "use the sensor channel (and column order) the model was trained with"
            )

    # ------------------------------------------------------------------ prediction
    def predict(self, X: np.ndarray | Sequence[np.ndarray]) -> np.ndarray | list[np.ndarray]:
        """Predict the targets.

        Parameters
        ----------
        X : (N, C) or list of (N_b, C)
            Raw sensor samples [sensor unit] on a uniform clock (one array per contiguous block).

        Returns
        -------
        numpy.ndarray or list
            ``(N, T)`` predictions [target units] (a list for a list input); the first
            ``window_ - 1`` rows of each block are NaN (not enough history).
        """
        self._check_fitted()
        xs, _, is_list = _blocks(X)
        self._check_X(xs)
        out = [self._predict_block(x) for x in xs]
        return out if is_list else out[0]

    def _predict_block(self, x: np.ndarray) -> np.ndarray:  # overridden
        raise TypeError(f"{type(self).__name__} cannot predict")

    # ------------------------------------------------------------------ persistence
    def state_arrays(self) -> dict[str, np.ndarray]:
        """Learned arrays by name (normalisation and weights), for saving with :func:`numpy.savez`."""
        self._check_fitted()
        out = {k: np.asarray(getattr(self, k)) for k in self._learned}
        out.update(self._weights())
        return out

    def _weights(self) -> dict[str, np.ndarray]:
        return {}

    @classmethod
    def from_state(cls, params: dict[str, Any], arrays: dict[str, np.ndarray]) -> _Base:
        """Rebuild a fitted model from :meth:`get_params` and :meth:`state_arrays`."""
        est = cls(**params)
        for k in cls._learned:
            if k not in arrays:
                raise DataError(f"saved {cls.__name__} lacks {k!r}; the model folder is incomplete, train it again")
            setattr(est, k, np.asarray(arrays[k], dtype=np.float64))
        est.n_features_in_ = int(est.x_mean_.size)
        est.n_outputs_ = int(est.y_mean_.size)
        est._load_weights(arrays)
        return est

    def _load_weights(self, arrays: dict[str, np.ndarray]) -> None:
        pass

    def export_module(self) -> Any:
        """A float32 ``torch.nn.Module``: raw windows ``(B, window_, C)`` -> targets ``(B, T)``.

        Normalisation is inside, so the module is fed raw sensor values [sensor unit] and
        returns targets [target units]; the prediction is for the last sample of each window.
        """
        raise TypeError(f"{type(self).__name__} cannot be exported")


# =============================================================================== ridge
class RidgeRegressor(_Base):
    """Ridge regression from the current sensor sample to the targets (closed form).

    Parameters
    ----------
    alpha
        Ridge penalty [1] on the standardised inputs, relative to the number of samples:
        ``(XᵀX + alpha N I) w = Xᵀ y``.

    Attributes
    ----------
    coef_ : (C, T)
        Weights on the standardised inputs, in standardised target units.
    intercept_ : (T,)
    x_mean_, x_scale_, y_mean_, y_scale_
        Normalisation statistics of the training data.
    window_
        1 (the current sample only).
    """

    kind = "ridge"
    _param_names = ("alpha",)
    _learned = _Base._learned + ("coef_", "intercept_")

    def __init__(self, alpha: float = 1e-4) -> None:
        self.alpha = alpha

    @property
    def window_(self) -> int:
        return 1

    def fit(self, X: Any, y: Any, *, validation: tuple[Any, Any] | None = None,
            callback: Callback | None = None) -> RidgeRegressor:
        """Fit by solving the normal equations (``validation``/``callback`` accepted, unused)."""
        alpha = _check_positive_float("alpha", self.alpha, allow_zero=True)
        xs, ys, _ = _blocks(X, y)
        self.x_mean_, self.x_scale_, self.y_mean_, self.y_scale_ = _stats(xs, ys)
        Z = (np.concatenate(xs) - self.x_mean_) / self.x_scale_
        Y = (np.concatenate(ys) - self.y_mean_) / self.y_scale_
        C, T = Z.shape[1], Y.shape[1]
        coef = np.empty((C, T))
        icpt = np.empty(T)
        for j in range(T):  # each target on its own finite rows
            ok = np.isfinite(Y[:, j])
            A = np.c_[Z[ok], np.ones(int(ok.sum()))]
            G = A.T @ A
            reg = alpha * ok.sum() * np.eye(C + 1)
            reg[-1, -1] = 0.0  # the intercept is not penalised
            sol = np.linalg.solve(G + reg, A.T @ Y[ok, j])
            coef[:, j], icpt[j] = sol[:-1], sol[-1]
        self.coef_, self.intercept_ = coef, icpt
        self.n_features_in_, self.n_outputs_ = C, T
        return self

    def _predict_block(self, x: np.ndarray) -> np.ndarray:
        z = (x - self.x_mean_) / self.x_scale_
        return (z @ self.coef_ + self.intercept_) * self.y_scale_ + self.y_mean_

    def export_module(self) -> Any:
        import torch

        lin = torch.nn.Linear(self.n_features_in_, self.n_outputs_)
        with torch.no_grad():
            lin.weight.copy_(torch.as_tensor(self.coef_.T, dtype=torch.float32))
            lin.bias.copy_(torch.as_tensor(self.intercept_, dtype=torch.float32))
        return _WindowModule(_LastSample(lin), self, 1)


# =============================================================================== lagged ridge
class LaggedRidgeRegressor(_Base):
    """Ridge regression over the current sample, ``lags - 1`` past samples and their powers.

    The features of sample ``k`` are the standardised channels at ``k, k - stride, ...,
    k - (lags - 1) stride`` and (with ``squares``) their powers up to ``degree_``, each feature
    standardised; a ridge penalty ``alpha`` and the degree are chosen by the error on the last
    ``holdout_fraction`` of the training samples (in the order given: with blocks of several
    sessions in turn, the last session's), fitting on the rest; the model is then fitted on all
    of them with that penalty.  A linear filter over the history undoes a linear lag; the squares
    a quadratic sensor nonlinearity.

    Parameters
    ----------
    lags
        Samples of history used, ``N >= 1`` (the current one included).
    stride
        Spacing of those samples [samples]; the window is ``1 + (N - 1) stride``.
    squares, degree
        Also use the squares (with ``degree``: every power up to it) of the lagged channels; the
        degree is an int or candidates chosen with the penalty (None: ``(1, 2, 3, 4)``).
    alphas
        Candidate penalties [1] (relative to the number of samples, as for :class:`RidgeRegressor`).
    holdout_fraction
        Share of the training samples, at the end, on which the penalty is chosen.

    Attributes
    ----------
    coef_ : (F, T)
        Weights on the standardised features, in standardised target units.
    intercept_ : (T,)
    f_mean_, f_scale_ : (F,)
        Standardisation of the features.
    alpha_, degree_
        The penalty and the degree chosen.
    validation_mse_ : (len(degrees), len(alphas))
        Mean squared error of the standardised targets on the held-back samples, per candidate.
    x_mean_, x_scale_, y_mean_, y_scale_
        Normalisation statistics of the training data.
    window_
        ``1 + (lags - 1) stride``.
    """

    kind = "lagged-ridge"
    _param_names = ("lags", "stride", "squares", "alphas", "holdout_fraction", "degree")
    _learned = _Base._learned + ("coef_", "intercept_", "f_mean_", "f_scale_", "alpha_")

    def __init__(self, lags: int = 8, stride: int = 8, squares: bool = True,
                 alphas: Sequence[float] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1),
                 holdout_fraction: float = 0.2, degree: int | Sequence[int] | None = None) -> None:
        self.lags = lags
        self.stride = stride
        self.squares = squares
        self.degree = degree
        self.alphas = alphas
        self.holdout_fraction = holdout_fraction

    @property
    def window_(self) -> int:
        return 1 + (int(self.lags) - 1) * int(self.stride)

    def get_params(self) -> dict[str, Any]:
        p = super().get_params()
        p["alphas"] = [float(a) for a in p["alphas"]]
        p["squares"], p["degree"] = bool(p["squares"]), degree_setting(p["degree"])
        return p

    @property
    def delays(self) -> list[int]:
        """Delays of the lagged samples [samples], newest first."""
        return [i * int(self.stride) for i in range(int(self.lags))]

    def _features(self, x: np.ndarray, degree: int | None = None) -> np.ndarray:
        """``(N - W + 1, F)`` raw features of the samples that have a full window (``degree``: of the fit)."""
        z = (x - self.x_mean_) / self.x_scale_
        return lagged_features(z, self.delays, degree=self.degree_ if degree is None else degree)

    def _weights(self) -> dict[str, np.ndarray]:
        return {"degree_": np.asarray(self.degree_)}

    def _load_weights(self, arrays: dict[str, np.ndarray]) -> None:  # older folders: the squares only
        self.degree_ = int(arrays.get("degree_", 2 if self.squares else 1))

    def fit(self, X: Any, y: Any, *, validation: tuple[Any, Any] | None = None,
            callback: Callback | None = None) -> LaggedRidgeRegressor:
        """Fit in closed form, the penalty chosen on the end of the training data (``validation`` unused)."""
        _check_positive_int("lags", self.lags)
        _check_positive_int("stride", self.stride)
        frac = _check_positive_float("holdout_fraction", self.holdout_fraction)
        if not frac < 1.0:
            raise ParameterError(f"holdout_fraction: expected a share in (0, 1), got {self.holdout_fraction!r}")
        alphas = np.asarray([_check_positive_float("alphas[i]", a, allow_zero=True) for a in self.alphas])
        if alphas.size == 0:
            raise ParameterError("alphas: give at least one candidate penalty")
        degrees = degree_candidates(self.degree, bool(self.squares))
        xs, ys, _ = _blocks(X, y)
        self.x_mean_, self.x_scale_, self.y_mean_, self.y_scale_ = _stats(xs, ys)
        self.n_features_in_, self.n_outputs_ = xs[0].shape[1], ys[0].shape[1]
        W = self.window_
        use = [i for i, a in enumerate(xs) if a.shape[0] >= W]
        if not use:
            raise DataError(f"every training block is shorter than the model's window ({W} samples); use longer "
                            "blocks or fewer lags")
        lin = np.concatenate([self._features(xs[i], 1) for i in use])
        Y = np.concatenate([(ys[i][W - 1:] - self.y_mean_) / self.y_scale_ for i in use])
        ok = np.all(np.isfinite(Y), axis=1)
        lin, Y = lin[ok], Y[ok]
        n, nf = lin.shape[0], lin.shape[1] * degrees[-1]
        n_fit = int(round((1.0 - frac) * n))
        if n_fit < 2 * nf or n - n_fit < 10:
            raise DataError(f"lagged ridge: {n} complete training samples for {nf} features; need at least "
                            f"{2 * nf} to fit and 10 to choose the penalty (record longer, use fewer lags or a "
                            "lower degree)")
        fit = degree_ridge(lin[:n_fit], Y[:n_fit], (lin[n_fit:], Y[n_fit:]), n_lags=int(self.lags), degrees=degrees,
                           alphas=[float(a) for a in alphas], refit=(lin, Y))
        self.degree_, self.alpha_, self.validation_mse_ = fit.degree, np.asarray(fit.alpha), fit.val_mse
        self.coef_, self.intercept_, self.f_mean_, self.f_scale_ = fit.coef, fit.intercept, fit.f_mean, fit.f_scale
        return self

    def _predict_block(self, x: np.ndarray) -> np.ndarray:
        out = np.full((x.shape[0], self.n_outputs_), np.nan)
        W = self.window_
        if x.shape[0] < W:
            return out
        A = (self._features(x) - self.f_mean_) / self.f_scale_
        out[W - 1:] = (A @ self.coef_ + self.intercept_) * self.y_scale_ + self.y_mean_
        return out

    def export_module(self) -> Any:
        import torch

        lin = torch.nn.Linear(self.coef_.shape[0], self.n_outputs_)
        with torch.no_grad():
            lin.weight.copy_(torch.as_tensor(self.coef_.T, dtype=torch.float32))
            lin.bias.copy_(torch.as_tensor(self.intercept_, dtype=torch.float32))
        net = _torch_modules()["LaggedFeatures"](lin, self.window_, self.delays, self.degree_, self.f_mean_,
                                                 self.f_scale_)
        return _WindowModule(net, self, self.window_)


# =============================================================================== torch pieces
def _torch_modules() -> Any:
    """Module classes, defined on first use so that importing this file does not import torch."""
    global _TORCH_CACHE
    if _TORCH_CACHE is not None:
        return _TORCH_CACHE
    import torch
    from torch import nn

    class GroupLinear(nn.Module):
        """``(B, G, I) -> (B, G, O)``: an independent affine map per group."""

        def __init__(self, groups: int, n_in: int, n_out: int) -> None:
            super().__init__()
            bound = 1.0 / np.sqrt(n_in)  # the default initialisation of nn.Linear
            self.weight = nn.Parameter(torch.empty(groups, n_in, n_out).uniform_(-bound, bound))
            self.bias = nn.Parameter(torch.empty(groups, n_out).uniform_(-bound, bound))

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            return torch.einsum("bgi,gio->bgo", z, self.weight) + self.bias

    class MLP(nn.Module):
        """``(B, C) -> (B, T)`` on standardised values; ``groups`` independent sub-networks.

        Group ``g`` maps input columns ``g C/G .. (g+1) C/G - 1`` to output columns
        ``g T/G .. (g+1) T/G - 1`` only.
        """

        def __init__(self, n_in: int, n_out: int, hidden: Sequence[int], groups: int = 1) -> None:
            super().__init__()
            self.groups = groups
            layers: list[nn.Module] = []
            width = n_in // groups
            for h in hidden:
                layers += [GroupLinear(groups, width, h), nn.GELU()]
                width = h
            self.body = nn.Sequential(*layers)
            self.head = GroupLinear(groups, width, n_out // groups)
            self.skip = GroupLinear(groups, n_in // groups, n_out // groups)

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            zg = z.reshape(z.shape[0], self.groups, -1)
            out = self.head(self.body(zg)) + self.skip(zg)
            return out.reshape(z.shape[0], -1)

    class LastSample(nn.Module):
        """Apply a per-sample map to the last sample of a ``(B, C, W)`` window."""

        def __init__(self, inner: nn.Module) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            return self.inner(z[:, :, -1]).unsqueeze(-1)

    class LaggedFeatures(nn.Module):
        """``(B, C, W)`` standardised windows -> ``(B, T, 1)``: lagged samples, their powers, a linear map."""

        def __init__(self, inner: nn.Module, window: int, delays: Sequence[int], degree: int,
                     f_mean: np.ndarray, f_scale: np.ndarray) -> None:
            super().__init__()
            self.inner = inner
            self.register_buffer("index", torch.as_tensor([window - 1 - d for d in delays], dtype=torch.long))
            self.degree = int(degree)
            self.register_buffer("f_mean", torch.as_tensor(f_mean, dtype=torch.float32))
            self.register_buffer("f_inv_scale", torch.as_tensor(1.0 / f_scale, dtype=torch.float32))

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            lin = z.index_select(2, self.index).transpose(1, 2).reshape(z.shape[0], -1)  # delay-major
            f = torch_powers(lin, self.degree)
            return self.inner((f - self.f_mean) * self.f_inv_scale).unsqueeze(-1)

    class WindowModule(nn.Module):
        """Raw ``(B, W, C)`` windows -> ``(B, T)`` targets, normalisation included."""

        def __init__(self, net: nn.Module, x_mean: np.ndarray, x_scale: np.ndarray, y_mean: np.ndarray,
                     y_scale: np.ndarray, window: int) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("x_mean", torch.as_tensor(x_mean, dtype=torch.float32))
            self.register_buffer("x_inv_scale", torch.as_tensor(1.0 / x_scale, dtype=torch.float32))
            self.register_buffer("y_mean", torch.as_tensor(y_mean, dtype=torch.float32))
            self.register_buffer("y_scale", torch.as_tensor(y_scale, dtype=torch.float32))
            self.window = window

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            z = ((x - self.x_mean) * self.x_inv_scale).transpose(1, 2)
            out = self.net(z)[:, :, -1]
            return out * self.y_scale + self.y_mean

    _TORCH_CACHE = {"MLP": MLP, "LastSample": LastSample, "LaggedFeatures": LaggedFeatures,
                    "WindowModule": WindowModule}
    return _TORCH_CACHE


_TORCH_CACHE: dict[str, Any] | None = None


def _LastSample(inner: Any) -> Any:
    return _torch_modules()["LastSample"](inner)


def _WindowModule(net: Any, est: _Base, window: int) -> Any:
    mod = _torch_modules()["WindowModule"](net, est.x_mean_, est.x_scale_, est.y_mean_, est.y_scale_, window)
    mod.eval()
    return mod


def _masked_mse(pred: Any, target: Any, mask: Any) -> Any:
    n = mask.sum().clamp_min(1)
    return (((pred - target) ** 2) * mask).sum() / n


class _TorchBase(_Base):
    """Training loop shared by the MLP and the temporal model."""

    _learned = _Base._learned

    def _common_checks(self) -> None:
        _check_positive_float("learning_rate", self.learning_rate)
        _check_positive_float("weight_decay", self.weight_decay, allow_zero=True)
        _check_positive_int("batch_size", self.batch_size)
        _check_positive_int("max_epochs", self.max_epochs)
        _check_positive_int("patience", self.patience)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ParameterError(f"seed: expected an integer, got {self.seed!r}")

    def _train(self, module: Any, step_batches: Callable[[np.random.Generator], Any],
               val_loss: Callable[[], float] | None, callback: Callback | None) -> None:
        import torch
        from tqdm.auto import tqdm

        opt = torch.optim.Adam(module.parameters(), lr=float(self.learning_rate),
                               weight_decay=float(self.weight_decay))
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, self.patience // 3))
        rng = np.random.default_rng(self.seed)
        best = (np.inf, 0, copy.deepcopy(module.state_dict()))
        history: list[tuple[int, float, float]] = []
        bar = tqdm(range(1, int(self.max_epochs) + 1), desc=f"train {self.kind}", unit="epoch",
                   disable=None if self.progress is None else not self.progress, leave=False)
        for epoch in bar:
            module.train()
            total, count = 0.0, 0
            for inputs, target, mask in step_batches(rng):
                opt.zero_grad(set_to_none=True)
                loss = _masked_mse(module(inputs), target, mask)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * int(mask.sum())
                count += int(mask.sum())
            train_loss = total / max(count, 1)
            module.eval()
            with torch.no_grad():
                vl = val_loss() if val_loss is not None else train_loss
            history.append((epoch, train_loss, vl))
            sched.step(vl)
            if callback is not None:
                callback(epoch, train_loss, vl)
            bar.set_postfix(train=f"{train_loss:.4f}", val=f"{vl:.4f}")
            if vl < best[0] - 1e-7:
                best = (vl, epoch, copy.deepcopy(module.state_dict()))
            elif epoch - best[1] >= self.patience:
                break
        bar.close()
        module.load_state_dict(best[2])
        module.eval()
        self.history_ = history
        self.best_epoch_ = int(best[1])
        self.best_val_loss_ = float(best[0])
        self.n_epochs_ = len(history)

    def _weights(self) -> dict[str, np.ndarray]:
        return {f"net.{k}": v.detach().cpu().numpy() for k, v in self.module_.state_dict().items()}

    def _load_weights(self, arrays: dict[str, np.ndarray]) -> None:
        import torch

        self.module_ = self._build(self.n_features_in_, self.n_outputs_)
        state = {k[4:]: torch.as_tensor(v) for k, v in arrays.items() if k.startswith("net.")}
        try:
            self.module_.load_state_dict(state)
        except RuntimeError as err:
            raise DataError(f"saved weights do not fit a {type(self).__name__} with {self.get_params()}: "
                            f"{str(err).splitlines()[0]}; the model folder is inconsistent, train it again") from err
        self.module_.eval()

    def _build(self, n_in: int, n_out: int) -> Any:  # overridden
        raise TypeError(type(self).__name__)

    def _fresh_module(self, n_in: int, n_out: int) -> Any:
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self.seed))
            return self._build(n_in, n_out)


# =============================================================================== MLP
class MLPRegressor(_TorchBase):
    """Static multilayer perceptron from the current sensor sample to the targets.

    Parameters
    ----------
    hidden_sizes
        Widths of the hidden layers (GELU, per group), plus a linear skip path.
    groups
        Independent sub-networks: group ``g`` sees only input columns ``g C/G ..`` and predicts
        only output columns ``g T/G ..`` (e.g. one group per segment: its four sensors and its
        three coordinates).  1 = one network for everything.
    learning_rate, weight_decay
        Adam settings.
    batch_size
        Samples per step.
    max_epochs, patience
        At most this many passes; stop after ``patience`` passes without a better validation
        loss (the best weights are kept).
    seed
        Seed of the initial weights and the shuffling.
    progress
        ``None``: a progress bar on a terminal only; ``True``/``False``: always / never.
    augment_gain, augment_offset
        Standard deviations of a random gain [1] and offset [training std] drawn per sample and
        channel during training (0: none).
    augment_drift
        Unused by the static model (accepted for a common interface).

    Attributes
    ----------
    module_
        The trained ``torch.nn.Module`` (standardised values in and out).
    history_
        ``(epoch, train_loss, val_loss)`` per epoch (losses: MSE of standardised targets).
    best_epoch_, best_val_loss_, n_epochs_
    x_mean_, x_scale_, y_mean_, y_scale_
    window_
        1.
    """

    kind = "mlp"
    _param_names = ("hidden_sizes", "groups", "learning_rate", "weight_decay", "batch_size", "max_epochs",
                    "patience", "seed", "progress", "augment_gain", "augment_offset", "augment_drift")

    def __init__(self, hidden_sizes: Sequence[int] = (64, 64), groups: int = 1, learning_rate: float = 3e-3,
                 weight_decay: float = 0.0, batch_size: int = 512, max_epochs: int = 150, patience: int = 15,
                 seed: int = 0, progress: bool | None = None, augment_gain: float = 0.0,
                 augment_offset: float = 0.0, augment_drift: float = 0.0) -> None:
        self.hidden_sizes = hidden_sizes
        self.groups = groups
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.seed = seed
        self.progress = progress
        self.augment_gain = augment_gain
        self.augment_offset = augment_offset
        self.augment_drift = augment_drift

    @property
    def window_(self) -> int:
        return 1

    def get_params(self) -> dict[str, Any]:
        p = super().get_params()
        p["hidden_sizes"] = [int(h) for h in p["hidden_sizes"]]
        return p

    def _build(self, n_in: int, n_out: int) -> Any:
        return _torch_modules()["MLP"](n_in, n_out, [int(h) for h in self.hidden_sizes], int(self.groups))

    def fit(self, X: Any, y: Any, *, validation: tuple[Any, Any] | None = None,
            callback: Callback | None = None) -> MLPRegressor:
        """Train on ``(X, y)``; stop early on ``validation = (X_val, y_val)`` when given."""
        import torch

        self._common_checks()
        _check_augment(self)
        if not self.hidden_sizes or any(_check_positive_int("hidden_sizes[i]", h) < 1 for h in self.hidden_sizes):
            raise ParameterError(f"hidden_sizes: expected positive layer widths, got {self.hidden_sizes!r}")
        xs, ys, _ = _blocks(X, y)
        _check_groups(self.groups, xs[0].shape[1], ys[0].shape[1])
        self.x_mean_, self.x_scale_, self.y_mean_, self.y_scale_ = _stats(xs, ys)
        self.n_features_in_, self.n_outputs_ = xs[0].shape[1], ys[0].shape[1]
        Z = torch.as_tensor((np.concatenate(xs) - self.x_mean_) / self.x_scale_, dtype=torch.float32)
        Yn = (np.concatenate(ys) - self.y_mean_) / self.y_scale_
        keep = np.flatnonzero(np.any(np.isfinite(Yn), axis=1))
        M = torch.as_tensor(np.isfinite(Yn), dtype=torch.float32)
        Y = torch.as_tensor(np.nan_to_num(Yn), dtype=torch.float32)
        bs = int(self.batch_size)

        def batches(rng: np.random.Generator) -> Any:
            order = keep[rng.permutation(keep.size)]
            for i in range(0, order.size, bs):
                idx = torch.as_tensor(order[i:i + bs])
                yield _augment(Z[idx], self, rng), Y[idx], M[idx]

        val_fn = None
        if validation is not None:
            vx, vy, _ = _blocks(validation[0], validation[1], name="validation X")
            self._check_X(vx)
            Zv = torch.as_tensor((np.concatenate(vx) - self.x_mean_) / self.x_scale_, dtype=torch.float32)
            Yv = (np.concatenate(vy) - self.y_mean_) / self.y_scale_
            Mv = torch.as_tensor(np.isfinite(Yv), dtype=torch.float32)
            Yv_t = torch.as_tensor(np.nan_to_num(Yv), dtype=torch.float32)

            def val_fn() -> float:
                return float(_masked_mse(self.module_(Zv), Yv_t, Mv))

        self.module_ = self._fresh_module(self.n_features_in_, self.n_outputs_)
        self._train(self.module_, batches, val_fn, callback)
        return self

    def _predict_block(self, x: np.ndarray) -> np.ndarray:
        import torch

        z = torch.as_tensor((x - self.x_mean_) / self.x_scale_, dtype=torch.float32)
        with torch.no_grad():
            out = self.module_(z).double().numpy()
        return out * self.y_scale_ + self.y_mean_

    def export_module(self) -> Any:
        return _WindowModule(_LastSample(copy.deepcopy(self.module_)), self, 1)


# =============================================================================== temporal
class TemporalRegressor(_TorchBase):
    """Lagged-feature model: a linear base over the recent past plus a small learned correction.

    The features of sample ``k`` are the standardised channels at ``k, k - stride, ...,
    k - (lags - 1) stride`` and their powers up to ``degree_`` (the base's) or 2 (the
    correction's; :func:`sensing.sensors.features.lagged_features`), as :class:`LaggedRidgeRegressor`'s.
    The model is, in standardised units,

        ŷ = A w + b + beta * mean_m MLP_m(features),

    * ``w, b``: ridge regression in closed form whose penalty, besides ``alpha`` (chosen with the
      degree from ``alphas`` and ``degree`` on the validation data), holds what the training augmentation's random
      per-channel gain, offset and drift errors would cost the estimate
      (:func:`~sensing.sensors.features.calibration_penalty`): a calibrated session's residual
      calibration errors then pass less into the estimate;
    * ``MLP_m``: ``members`` small MLPs (one hidden layer of ``hidden`` GELU units per group)
      trained together on the base's residual, on augmented inputs, stopped early on the
      validation loss of their mean; averaging them keeps the result steady across seeds;
    * ``beta``: per target in ``[0, 1]``, the least-squares weight of the mean correction on the
      validation residual, so that the model is never worse there than its linear base.

    Why this and not an LSTM or a temporal convolutional network: a linear filter over a window
    inverts the sensors' linear lag (anticipating it from the signal's history, so that the
    estimate is on time), and is fitted exactly and identically for every seed; what a sensor
    adds beyond it (saturation, a quadratic term, the play hysteresis' dependence on the
    direction of motion, which is in the differences of the lagged samples) is small and smooth,
    and a small network over the same features learns it from little data.  A recurrent or
    convolutional network has to find the linear filter by gradient descent, from a random start,
    and varied by seed (on a real actuator the earlier TCN scored 2.27 to 3.75 mm with the seed
    where a lagged ridge reached 1.10 mm).

    Without ``validation`` in :meth:`fit`, the last ``holdout_fraction`` of the training samples
    choose the penalty, the stopping epoch and ``beta`` (the base is then refitted on all).

    Parameters
    ----------
    lags, stride
        Samples of history used and their spacing [samples]; the window is ``1 + (lags - 1) stride``.
    squares, degree
        Also use the squares of the lagged channels; the base also their powers up to ``degree``
        (an int, or candidates chosen on validation; None: ``(2, 3, 4)``).
    alphas
        Candidate ridge penalties [1] (relative to the number of samples).
    hidden, members
        Width of the correction's hidden layer (per group) and number of averaged networks.
    groups
        Independent corrections: group ``g`` sees only the features of input columns ``g C/G ..``
        and corrects only output columns ``g T/G ..`` (the base uses every column).
    learning_rate, weight_decay, batch_size, max_epochs, patience
        Training of the correction (Adam; samples per step; epochs over all training samples).
    seed
        Seed of the initial weights, the shuffling and the augmentation.
    progress
        ``None``: a progress bar on a terminal only; ``True``/``False``: always / never.
    augment_gain, augment_offset, augment_drift
        Standard deviations of a random gain [1], offset [training std] and linear drift over
        :data:`~sensing.sensors.features.DRIFT_CROP` samples [training std], per sample and
        channel, in the correction's training and, in closed form, in the base's penalty.
    holdout_fraction
        Share of the training samples that stand in for validation data when none is given.

    Attributes
    ----------
    module_
        The trained ``torch.nn.Module`` (standardised lagged features in, standardised targets out).
    alpha_, degree_, beta_
        The base's penalty and degree and the correction's weight per target.
    base_val_mse_, val_mse_
        Validation mean squared error (standardised targets) of the base alone and of the model.
    history_, best_epoch_, best_val_loss_, n_epochs_
        As for :class:`MLPRegressor` (the loss of the mean correction, before ``beta``).
    x_mean_, x_scale_, y_mean_, y_scale_
        Normalisation statistics of the training data.
    window_
        ``1 + (lags - 1) stride``.
    """

    kind = "temporal"
    _param_names = ("lags", "stride", "squares", "alphas", "hidden", "members", "groups", "learning_rate",
                    "weight_decay", "batch_size", "max_epochs", "patience", "seed", "progress", "augment_gain",
                    "augment_offset", "augment_drift", "holdout_fraction", "degree")
    _learned = _Base._learned + ("alpha_", "beta_")

    def __init__(self, lags: int = 8, stride: int = 8, squares: bool = True,
                 alphas: Sequence[float] = (1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2), hidden: int = 32, members: int = 4,
                 groups: int = 1, learning_rate: float = 3e-3, weight_decay: float = 0.0, batch_size: int = 512,
                 max_epochs: int = 40, patience: int = 6, seed: int = 0, progress: bool | None = None,
                 augment_gain: float = 0.0, augment_offset: float = 0.0, augment_drift: float = 0.0,
                 holdout_fraction: float = 0.2, degree: int | Sequence[int] | None = None) -> None:
        self.degree = degree
        self.lags = lags
        self.stride = stride
        self.squares = squares
        self.alphas = alphas
        self.hidden = hidden
        self.members = members
        self.groups = groups
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.seed = seed
        self.progress = progress
        self.augment_gain = augment_gain
        self.augment_offset = augment_offset
        self.augment_drift = augment_drift
        self.holdout_fraction = holdout_fraction

    @property
    def window_(self) -> int:
        return 1 + (int(self.lags) - 1) * int(self.stride)

    @property
    def delays(self) -> list[int]:
        """Delays of the lagged samples [samples], newest first."""
        return [i * int(self.stride) for i in range(int(self.lags))]

    def get_params(self) -> dict[str, Any]:
        p = super().get_params()
        p["alphas"] = [float(a) for a in p["alphas"]]
        p["squares"], p["degree"] = bool(p["squares"]), degree_setting(p["degree"])
        return p

    def _build(self, n_in: int, n_out: int) -> Any:
        return temporal_modules()["TemporalNet"](n_in, n_out, self.delays, bool(self.squares), int(self.hidden),
                                                 int(self.groups), int(self.members), int(self.degree_))

    def _lin(self, x: np.ndarray) -> np.ndarray:
        return lagged_features((x - self.x_mean_) / self.x_scale_, self.delays, squares=False)

    def fit(self, X: Any, y: Any, *, validation: tuple[Any, Any] | None = None,
            callback: Callback | None = None) -> TemporalRegressor:
        """Fit the base in closed form and train the correction; ``validation = (X_val, y_val)`` tunes both."""
        import torch

        self._common_checks()
        _check_augment(self)
        for k in ("lags", "stride", "hidden", "members"):
            _check_positive_int(k, getattr(self, k))
        frac = _check_positive_float("holdout_fraction", self.holdout_fraction)
        if not frac < 1.0:
            raise ParameterError(f"holdout_fraction: expected a share in (0, 1), got {self.holdout_fraction!r}")
        alphas = [_check_positive_float("alphas[i]", a, allow_zero=True) for a in self.alphas]
        if not alphas:
            raise ParameterError("alphas: give at least one candidate penalty")
        degrees = degree_candidates(self.degree, bool(self.squares))
        W = self.window_
        xs, ys, _ = _blocks(X, y)
        _check_groups(self.groups, xs[0].shape[1], ys[0].shape[1])
        self.x_mean_, self.x_scale_, self.y_mean_, self.y_scale_ = _stats(xs, ys)
        C = self.n_features_in_ = xs[0].shape[1]
        T = self.n_outputs_ = ys[0].shape[1]

        def rows(xl: list[np.ndarray], yl: list[np.ndarray], what: str) -> tuple[np.ndarray, np.ndarray]:
            use = [i for i, a in enumerate(xl) if a.shape[0] >= W]
            if not use:
                raise DataError(f"every {what} block is shorter than the model's window ({W} samples); use longer "
                                "blocks or fewer lags")
            lin = np.concatenate([self._lin(xl[i]) for i in use])
            Yn = np.concatenate([(yl[i][W - 1:] - self.y_mean_) / self.y_scale_ for i in use])
            ok = np.all(np.isfinite(Yn), axis=1)  # complete rows only
            return lin[ok], Yn[ok]

        lin, Y = rows(xs, ys, "training")
        if validation is not None:
            vx, vy, _ = _blocks(validation[0], validation[1], name="validation X")
            self._check_X(vx)
            lin_v, Y_v = rows(vx, vy, "validation")
            n_fit = lin.shape[0]
        else:
            n_fit = int(round((1.0 - frac) * lin.shape[0]))
            lin_v, Y_v = lin[n_fit:], Y[n_fit:]
        F = lin.shape[1] * max(degrees[-1], 2 if self.squares else 1)
        if n_fit < 2 * F or lin_v.shape[0] < 10:
            raise DataError(f"temporal model: {n_fit} complete training samples for {F} features; need at least "
                            f"{2 * F} to fit and 10 to validate (record longer or use fewer lags)")

        fit = degree_ridge(lin[:n_fit], Y[:n_fit], (lin_v, Y_v), n_lags=int(self.lags), degrees=degrees, alphas=alphas,
                           gain=float(self.augment_gain), offset=float(self.augment_offset),
                           drift=float(self.augment_drift), refit=None if validation is not None else (lin, Y))
        self.alpha_, self.degree_, self.base_val_mses_ = np.asarray(fit.alpha), fit.degree, fit.val_mse
        net = self._fresh_module(C, T)
        with torch.no_grad():
            for k, v in (("f_mean", fit.f_mean), ("f_inv_scale", 1.0 / fit.f_scale), ("coef", fit.coef),
                         ("intercept", fit.intercept)):
                getattr(net, k).copy_(torch.as_tensor(v, dtype=torch.float32))
        self.module_ = net
        K, L = int(self.members), int(self.lags)
        Lt = torch.as_tensor(lin[:n_fit], dtype=torch.float32).reshape(-1, L, C)
        Yt = torch.as_tensor(Y[:n_fit], dtype=torch.float32)
        ones = torch.ones(1, K, T)
        ramp = torch.as_tensor(-np.asarray(self.delays, dtype=np.float64) / DRIFT_CROP, dtype=torch.float32)
        bs = int(self.batch_size)
        sg, so, sd = float(self.augment_gain), float(self.augment_offset), float(self.augment_drift)

        def batches(rng: np.random.Generator) -> Any:
            order = rng.permutation(n_fit)
            for i in range(0, n_fit, bs):
                idx = torch.as_tensor(order[i:i + bs])
                z = Lt[idx]  # (B, L, C)
                if sg or so or sd:
                    shape = (z.shape[0], 1, C)
                    g = torch.as_tensor(rng.normal(0.0, sg, size=shape), dtype=torch.float32)
                    o = torch.as_tensor(rng.normal(0.0, so, size=shape), dtype=torch.float32)
                    d = torch.as_tensor(rng.normal(0.0, sd, size=shape), dtype=torch.float32)
                    z = z * (1.0 + g) + o + d * ramp[None, :, None]
                yield z.reshape(z.shape[0], -1), Yt[idx].unsqueeze(1) * ones, ones.expand(z.shape[0], K, T)

        Lv = torch.as_tensor(lin_v, dtype=torch.float32)
        Yv = torch.as_tensor(Y_v, dtype=torch.float32)
        with torch.no_grad():
            base_v = net.base(Lv)
        self.base_val_mse_ = float(((base_v - Yv) ** 2).mean())

        def val_fn() -> float:
            return float(((base_v + net.correction(Lv).mean(dim=1) - Yv) ** 2).mean())

        self._train(net, batches, val_fn, callback)
        with torch.no_grad():  # the correction's weight per target, on the validation residual
            c = net.correction(Lv).mean(dim=1).double().numpy()
            r = (Yv - base_v).double().numpy()
            beta = np.clip(np.sum(c * r, axis=0) / np.maximum(np.sum(c * c, axis=0), 1e-300), 0.0, 1.0)
            net.beta.copy_(torch.as_tensor(beta, dtype=torch.float32))
            self.val_mse_ = float(((net(Lv) - Yv) ** 2).mean())
        self.beta_ = beta
        return self

    def _weights(self) -> dict[str, np.ndarray]:
        return {**super()._weights(), "degree_": np.asarray(self.degree_)}

    def _load_weights(self, arrays: dict[str, np.ndarray]) -> None:
        self.degree_ = int(arrays.get("degree_", 2 if self.squares else 1))  # older folders: the squares only
        super()._load_weights(arrays)
        if not all(k in arrays for k in ("net.coef", "net.beta")):
            raise DataError("saved temporal model lacks its linear base (net.coef, net.beta): it is from an older "
                            "version of the model; train it again")

    def _predict_block(self, x: np.ndarray, chunk: int = 1 << 15) -> np.ndarray:
        import torch

        W = self.window_
        out = np.full((x.shape[0], self.n_outputs_), np.nan)
        if x.shape[0] < W:
            return out
        lin = self._lin(x)
        with torch.no_grad():
            for a in range(0, lin.shape[0], chunk):
                seg = torch.as_tensor(lin[a:a + chunk], dtype=torch.float32)
                out[W - 1 + a:W - 1 + a + seg.shape[0]] = self.module_(seg).double().numpy()
        return out * self.y_scale_ + self.y_mean_

    def export_module(self) -> Any:
        mods = temporal_modules()
        feat = mods["WindowFeatures"](copy.deepcopy(self.module_), self.window_, self.delays)
        fused = mods["FusedWindow"](feat, self.x_mean_, self.x_scale_, self.y_mean_, self.y_scale_, self.window_)
        return fused.eval()


REGRESSORS: dict[str, type[_Base]] = {"ridge": RidgeRegressor, "lagged-ridge": LaggedRidgeRegressor,
                                      "mlp": MLPRegressor, "temporal": TemporalRegressor}
"""Model kinds by name."""


def make_regressor(kind: str, **params: Any) -> _Base:
    """A regressor by kind (``"ridge"``, ``"lagged-ridge"``, ``"mlp"``, ``"temporal"``) and hyperparameters."""
    try:
        cls = REGRESSORS[kind]
    except KeyError as err:
        raise ParameterError(f"model kind {kind!r} unknown; choose one of {', '.join(REGRESSORS)}") from err
    try:
        return cls(**params)
    except TypeError as err:
        raise ParameterError(f"{kind}: {err}; valid settings are {', '.join(cls._param_names)}") from err

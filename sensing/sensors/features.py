"""Lagged-sample features and the pieces of the temporal sensor model.

The temporal model of :mod:`sensing.sensors.regressors` is a strong linear base plus a small
learned nonlinear correction:

* **features** (:func:`lagged_features`): each standardised channel at delays ``0, s, 2 s, ...``
  samples and its powers up to ``degree`` (2: the squares).  A linear filter over the past can
  undo a linear sensor lag (the viscoelastic relaxation) and so anticipate it; the powers take a
  per-channel polynomial nonlinearity (saturation, a quadratic or cubic term), the degree chosen
  with the penalty on validation data (:func:`degree_ridge`); the direction of the recent motion,
  which decides which branch of a play (backlash) hysteresis the sensor is on, is in the
  differences of the lagged samples;
* **base** (:func:`penalised_ridge`): ridge regression over those features whose penalty adds,
  in closed form, what random per-channel gain, offset and drift errors of a per-session
  calibration would cost (:func:`calibration_penalty`): the first-order effect of training on
  infinitely many augmented copies.  A channel is weighted less where it would pass its
  calibration error on to the estimate;
* **correction** (:func:`temporal_modules`): an ensemble of small per-segment MLPs over the same
  features, trained on the base's residual with augmented inputs and averaged; its weight
  ``beta`` in ``[0, 1]`` per target is chosen on validation data, so the model is never worse
  there than its linear base.

Features are *delay-major*: column ``l C + c`` of the linear part is channel ``c`` at delay
``delays[l]``; the squares, cubes, ... follow in the same order (power ``p`` in columns
``(p - 1) L C ..``), so the features of a lower degree are the leading columns of a higher one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.errors import ParameterError

__all__ = ["lagged_features", "power_features", "calibration_penalty", "penalised_ridge", "degree_ridge",
           "degree_candidates", "degree_setting", "torch_powers", "temporal_modules", "DRIFT_CROP", "DEFAULT_DEGREES"]

DRIFT_CROP = 256
"""Samples over which an augmented drift runs from ``-d/2`` to ``+d/2`` [samples] (1.28 s at 200 Hz)."""

DEFAULT_DEGREES = (1, 2, 3, 4)
"""Candidate highest powers of the linear bases' per-channel polynomial, chosen on validation."""


def degree_candidates(degree: Any, squares: bool) -> list[int]:
    """The candidate polynomial degrees of a ``degree`` setting (None: :data:`DEFAULT_DEGREES`).

    ``squares=False`` means a linear base: ``degree`` must then be None or 1.
    """
    if not squares:
        if degree not in (None, 1):
            raise ParameterError(f"degree={degree!r} with squares=False: a linear base has degree 1; set "
                                 "squares=True for powers of the channels")
        return [1]
    cands = list(DEFAULT_DEGREES) if degree is None else [degree] if np.ndim(degree) == 0 else list(degree)
    for d in cands:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 1 <= d <= 6:
            raise ParameterError(f"degree: expected an integer from 1 to 6 or a list of them, got {degree!r}")
    if not cands:
        raise ParameterError("degree: give at least one candidate degree (or None for the default)")
    return sorted({int(d) for d in cands})


def degree_setting(degree: Any) -> int | list[int] | None:
    """A ``degree`` setting as plain JSON values (None, an int or a list of ints)."""
    return None if degree is None else int(degree) if np.ndim(degree) == 0 else [int(d) for d in degree]


def power_features(lin: np.ndarray, degree: int) -> np.ndarray:
    """``[lin, lin², ..., lin^degree]`` ``(n, degree F)`` of lagged samples ``lin`` ``(n, F)``."""
    parts, pw = [lin], lin
    for _ in range(int(degree) - 1):
        pw = pw * lin
        parts.append(pw)
    return np.concatenate(parts, axis=1)


def lagged_features(z: np.ndarray, delays: Sequence[int], squares: bool = True,
                    degree: int | None = None) -> np.ndarray:
    """Lagged samples (and their squares or higher powers) of every sample that has a full window.

    Parameters
    ----------
    z : (N, C)
        Standardised sensor samples [1] on a uniform clock.
    delays
        Delays [samples], newest first; the window is ``max(delays) + 1``.
    squares
        Append the squares of the lagged samples.
    degree
        Append every power up to this one instead (overrides ``squares``; 1: the samples only).

    Returns
    -------
    numpy.ndarray
        ``(N - W + 1, F)`` with ``F = degree len(delays) C``, delay-major within each power.
    """
    W, N = max(delays) + 1, z.shape[0]
    lin = np.concatenate([z[W - 1 - d:N - d] for d in delays], axis=1)
    return power_features(lin, (2 if squares else 1) if degree is None else degree)


def calibration_penalty(lin: np.ndarray, n_lags: int, *, squares: bool, f_scale: np.ndarray, gain: float,
                        offset: float, drift: float, degree: int | None = None) -> np.ndarray:
    """Quadratic penalty ``P`` of a linear map ``w`` over standardised features for calibration errors.

    If channel ``c`` is read as ``(1 + g_c) z_c + o_c`` with independent ``g_c ~ N(0, gain²)``
    and ``o_c ~ N(0, offset² + drift²/12)`` (a drift over a crop is on average an offset of
    that variance), a feature ``f`` moves by ``g_c ∂f/∂g + o_c ∂f/∂o`` to first order (linear
    feature: ``z`` and ``1``; power ``p``: ``p z^p`` and ``p z^(p-1)``), and the mean squared change of the
    estimate ``wᵀ A`` is ``wᵀ P w`` with ``P = Σ_c gain² E[a_c a_cᵀ] + offset_eff² E[b_c b_cᵀ]``.

    Parameters
    ----------
    lin : (n, L C)
        The linear part of the features of the training samples (delay-major).
    n_lags
        ``L``.
    squares
        Whether the features include the squares.
    degree
        The features' highest power (overrides ``squares``).
    f_scale : (F,)
        Standard deviations the features are divided by.
    gain, offset, drift
        Standard deviations of the errors [1], [training std], [training std].

    Returns
    -------
    numpy.ndarray
        ``(F, F)``, symmetric positive semi-definite, block-diagonal by channel.
    """
    n, LC = lin.shape
    C = LC // n_lags
    F = f_scale.size
    deg = (2 if squares else 1) if degree is None else int(degree)
    P = np.zeros((F, F))
    o2 = offset * offset + drift * drift / 12.0
    if gain == 0.0 and o2 == 0.0:
        return P
    for c in range(C):
        cols = [lv * C + c for lv in range(n_lags)]
        zc = lin[:, cols]
        idx = [(p - 1) * LC + j for p in range(1, deg + 1) for j in cols]
        ag = np.concatenate([p * zc ** p for p in range(1, deg + 1)], axis=1)
        ao = np.concatenate([p * zc ** (p - 1) for p in range(1, deg + 1)], axis=1)
        s = f_scale[idx]
        ag, ao = ag / s, ao / s
        P[np.ix_(idx, idx)] = (gain * gain * (ag.T @ ag) + o2 * (ao.T @ ao)) / n
    return P


def penalised_ridge(A: np.ndarray, Y: np.ndarray, alphas: Sequence[float], *, penalty: np.ndarray | None = None,
                    validation: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, int,
                                                                                          np.ndarray]:
    """Ridge regression ``min |A w + b - Y|²/n + wᵀ (alpha I + P) w``, the penalty chosen on validation.

    Parameters
    ----------
    A : (n, F)
        Standardised features of the fitting samples.
    Y : (n, T)
        Standardised targets (finite).
    alphas
        Candidate penalties [1].
    penalty : (F, F) or None
        ``P`` (:func:`calibration_penalty`; None: 0).
    validation : (A_v, Y_v) or None
        Samples on which the penalty is chosen (None: the first candidate).

    Returns
    -------
    coef : (F, T)
    intercept : (T,)
    best : int
        Index of the chosen penalty.
    val_mse : (len(alphas),)
        Validation mean squared error per candidate (NaN without validation).
    """
    n = A.shape[0]
    am, ym = A.mean(axis=0), Y.mean(axis=0)
    Ac = A - am
    G = Ac.T @ Ac / n
    if penalty is not None:
        G = G + penalty
    rhs = Ac.T @ (Y - ym) / n
    lam, V = np.linalg.eigh(G)  # one decomposition serves every alpha
    proj = V.T @ rhs
    sols = []
    for al in alphas:
        w = V @ (proj / (np.maximum(lam, 0.0) + float(al))[:, None])
        sols.append((w, ym - am @ w))
    if validation is None:
        return sols[0][0], sols[0][1], 0, np.full(len(sols), np.nan)
    Av, Yv = validation
    mse = np.array([float(np.mean((Av @ w + b - Yv) ** 2)) for w, b in sols])
    best = int(np.argmin(mse))
    return sols[best][0], sols[best][1], best, mse


@dataclass(frozen=True)
class DegreeFit:
    """A linear base chosen by :func:`degree_ridge`.

    Attributes
    ----------
    degree, alpha
        The chosen highest power and penalty.
    coef : (F, T)
        Weights on the standardised features ``(power_features(lin, degree) - f_mean) / f_scale``.
    intercept : (T,)
    f_mean, f_scale : (F,)
        Standardisation of the features (statistics of the fitting samples).
    penalty : (F, F)
        The calibration-error penalty ``P`` at the chosen degree.
    val_mse : (len(degrees), len(alphas))
        Validation mean squared error (standardised targets) of every candidate.
    """

    degree: int
    alpha: float
    coef: np.ndarray
    intercept: np.ndarray
    f_mean: np.ndarray
    f_scale: np.ndarray
    penalty: np.ndarray
    val_mse: np.ndarray


def degree_ridge(lin: np.ndarray, Y: np.ndarray, validation: tuple[np.ndarray, np.ndarray], *, n_lags: int,
                 degrees: Sequence[int], alphas: Sequence[float], gain: float = 0.0, offset: float = 0.0,
                 drift: float = 0.0, refit: tuple[np.ndarray, np.ndarray] | None = None) -> DegreeFit:
    """Penalised ridge over the powers of lagged samples, the degree and the penalty chosen on validation.

    The features of the highest candidate degree hold those of every lower one as their leading
    columns (:func:`power_features`), and so do their centred Gram matrix and calibration penalty
    (:func:`calibration_penalty`, block-diagonal by channel): both are computed once, and each
    degree solves its leading block for every penalty (one eigendecomposition per degree).

    Parameters
    ----------
    lin : (n, L C)
        Lagged standardised samples of the fitting rows (delay-major, :func:`lagged_features`
        with ``degree=1``).
    Y : (n, T)
        Standardised targets (finite).
    validation : (lin_v, Y_v)
        The same of the rows on which degree and penalty are chosen.
    n_lags
        ``L``.
    degrees, alphas
        Candidate highest powers (>= 1) and penalties [1].
    gain, offset, drift
        Calibration-error standard deviations of the penalty (see :func:`calibration_penalty`).
    refit : (lin_r, Y_r) or None
        Refit the chosen candidate on these rows (e.g. fitting and validation rows together),
        with the same feature standardisation and penalty.

    Returns
    -------
    DegreeFit
    """
    degs = sorted({int(d) for d in degrees})
    D, LC = degs[-1], lin.shape[1]
    A = power_features(lin, D)
    f_mean, f_scale = A.mean(axis=0), A.std(axis=0)
    f_scale = np.where(f_scale > 0, f_scale, 1.0)
    A -= f_mean
    A /= f_scale
    P = calibration_penalty(lin, n_lags, squares=True, f_scale=f_scale, gain=gain, offset=offset, drift=drift,
                            degree=D)
    n = A.shape[0]
    ym = Y.mean(axis=0)
    G = A.T @ A / n + P  # A is centred: its columns have mean 0
    rhs = A.T @ (Y - ym) / n
    Av = (power_features(validation[0], D) - f_mean) / f_scale
    Yv = validation[1]
    mse = np.full((len(degs), len(alphas)), np.inf)
    best: tuple[float, int, int, np.ndarray] = (np.inf, 0, 0, np.zeros((0, Y.shape[1])))
    for i, d in enumerate(degs):
        k = d * LC
        lam, V = np.linalg.eigh(G[:k, :k])
        proj = V.T @ rhs[:k]
        for j, al in enumerate(alphas):
            w = V @ (proj / (np.maximum(lam, 0.0) + float(al))[:, None])
            mse[i, j] = float(np.mean((Av[:, :k] @ w + ym - Yv) ** 2))
            if mse[i, j] < best[0]:
                best = (mse[i, j], i, j, w)
    _, i, j, w = best
    k = degs[i] * LC
    fm, fs, Pk = f_mean[:k], f_scale[:k], P[:k, :k]
    b = ym.copy()  # the fitting features are centred
    if refit is not None:
        w, b, _, _ = penalised_ridge((power_features(refit[0], degs[i]) - fm) / fs, refit[1], [alphas[j]], penalty=Pk)
    return DegreeFit(degree=degs[i], alpha=float(alphas[j]), coef=w, intercept=b, f_mean=fm, f_scale=fs, penalty=Pk,
                     val_mse=mse)


# =============================================================================== torch pieces
_CACHE: dict[str, Any] = {}


def torch_powers(lin: Any, degree: int) -> Any:
    """:func:`power_features` of a ``(B, F)`` tensor (traceable for TorchScript and ONNX)."""
    import torch

    parts, pw = [lin], lin
    for _ in range(int(degree) - 1):
        pw = pw * lin
        parts.append(pw)
    return torch.cat(parts, dim=1) if len(parts) > 1 else lin


def temporal_modules() -> dict[str, Any]:
    """The torch classes of the temporal model, defined on first use (importing this file needs no torch).

    * ``TemporalNet(n_channels, n_targets, delays, squares, hidden, groups, members, degree)``:
      lagged features ``(B, L C)`` (standardised channels, delay-major) -> standardised targets
      ``(B, T)``: the linear base over the powers up to ``degree`` (None: 2 with ``squares``,
      else 1; buffers, not trained) plus ``beta`` times the mean of
      ``members`` grouped MLP corrections (on the samples and, with ``squares``, their squares); in training mode it returns every member's estimate
      ``(B, members, T)`` instead, so that each member learns on its own;
    * ``WindowFeatures(net, window, delays)``: the same as dense products, on standardised windows
      ``(B, C, W)`` -> ``(B, T, 1)``;
    * ``FusedWindow(features, x_mean, x_scale, y_mean, y_scale, window)``: a ``WindowFeatures`` on raw
      windows ``(B, W, C)`` -> targets ``(B, T)`` with the normalisation folded in (what is exported).
    """
    if _CACHE:
        return _CACHE
    import torch
    from torch import nn

    class GroupMLP(nn.Module):
        """``(B, G, I) -> (B, G, O)``: an independent one-hidden-layer MLP per group."""

        def __init__(self, groups: int, n_in: int, hidden: int, n_out: int) -> None:
            super().__init__()
            b1, b2 = 1.0 / np.sqrt(n_in), 1.0 / np.sqrt(hidden)  # nn.Linear's default initialisation
            self.w1 = nn.Parameter(torch.empty(groups, n_in, hidden).uniform_(-b1, b1))
            self.b1 = nn.Parameter(torch.empty(groups, hidden).uniform_(-b1, b1))
            self.w2 = nn.Parameter(torch.empty(groups, hidden, n_out).uniform_(-b2, b2) * 0.1)
            self.b2 = nn.Parameter(torch.zeros(groups, n_out))
            self.act = nn.GELU()

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            h = self.act(torch.einsum("bgi,gih->bgh", z, self.w1) + self.b1)
            return torch.einsum("bgh,gho->bgo", h, self.w2) + self.b2

    class TemporalNet(nn.Module):
        def __init__(self, n_channels: int, n_targets: int, delays: Sequence[int], squares: bool, hidden: int,
                     groups: int, members: int, degree: int | None = None) -> None:
            super().__init__()
            L, C, T = len(delays), n_channels, n_targets
            self.degree = (2 if squares else 1) if degree is None else int(degree)
            F = L * C * self.degree
            self.n_lags, self.n_channels, self.n_targets = L, C, T
            self.groups, self.members, self.squares = groups, members, squares
            self.register_buffer("f_mean", torch.zeros(F))
            self.register_buffer("f_inv_scale", torch.ones(F))
            self.register_buffer("coef", torch.zeros(F, T))
            self.register_buffer("intercept", torch.zeros(T))
            self.register_buffer("beta", torch.ones(T))
            n_in = L * (C // groups) * (2 if squares else 1)
            self.corr = GroupMLP(members * groups, n_in, hidden, T // groups)

        def base(self, lin: torch.Tensor) -> torch.Tensor:
            f = torch_powers(lin, self.degree)
            return ((f - self.f_mean) * self.f_inv_scale) @ self.coef + self.intercept

        def correction(self, lin: torch.Tensor) -> torch.Tensor:
            """Every member's correction, ``(B, members, T)``."""
            B, G, K = lin.shape[0], self.groups, self.members
            zg = lin.reshape(B, self.n_lags, G, self.n_channels // G).permute(0, 2, 1, 3).reshape(B, G, -1)
            if self.squares:
                zg = torch.cat([zg, zg * zg], dim=2)
            out = self.corr(zg.repeat(1, K, 1))  # (B, K G, T/G), member-major
            return out.reshape(B, K, self.n_targets)

        def forward(self, lin: torch.Tensor) -> torch.Tensor:
            c = self.correction(lin)
            if self.training:
                return self.base(lin).unsqueeze(1) + c
            return self.base(lin) + self.beta * c.mean(dim=1)

    class WindowFeatures(nn.Module):
        """A trained ``TemporalNet`` as three dense products (fast at batch 1), on windows.

        The base is ``(f - f_mean) f_inv_scale coef + intercept``; every member's and group's
        first layer reads only its group's features, so the members' first layers are one
        ``(F, members G hidden)`` matrix with zeros elsewhere, and their mean output, weighted by
        ``beta``, one ``(members G hidden, T)`` matrix.
        """

        def __init__(self, net: nn.Module, window: int, delays: Sequence[int]) -> None:
            super().__init__()
            L, C, T, G, K = net.n_lags, net.n_channels, net.n_targets, net.groups, net.members
            Cg, Tg = C // G, T // G
            w1, b1, w2, b2 = (p.detach().double() for p in (net.corr.w1, net.corr.b1, net.corr.w2, net.corr.b2))
            H = w1.shape[2]
            F = L * C * (2 if net.squares else 1)  # the correction's features: the first F of the base's
            W1 = torch.zeros(F, K * G * H, dtype=torch.float64)
            W2 = torch.zeros(K * G * H, T, dtype=torch.float64)
            beta = net.beta.double()
            for k in range(K):
                for g in range(G):
                    m = k * G + g
                    cols = [lv * C + g * Cg + c for lv in range(L) for c in range(Cg)]  # the group's features
                    if net.squares:
                        cols = cols + [L * C + j for j in cols]
                    W1[cols, m * H:(m + 1) * H] = w1[m]
                    W2[m * H:(m + 1) * H, g * Tg:(g + 1) * Tg] = w2[m] * beta[g * Tg:(g + 1) * Tg] / K
            inv = net.f_inv_scale.double()
            coef = inv[:, None] * net.coef.double()
            bias = net.intercept.double() - net.f_mean.double() @ coef
            bias = bias + beta * b2.reshape(K, T).mean(dim=0)
            self.register_buffer("index", torch.as_tensor([window - 1 - d for d in delays], dtype=torch.long))
            if net.degree > (2 if net.squares else 1):  # the correction reads none of the higher powers
                W1 = torch.cat([W1, torch.zeros(L * C * net.degree - F, K * G * H, dtype=torch.float64)])
            self.degree = int(max(net.degree, 2 if net.squares else 1))
            if net.degree < self.degree:  # a linear base under a correction that reads the squares
                coef = torch.cat([coef, torch.zeros(F - coef.shape[0], T, dtype=torch.float64)])
            self.register_buffer("w_base", coef.float())
            self.register_buffer("bias", bias.float())
            self.register_buffer("w1", W1.float())
            self.register_buffer("b1", b1.reshape(-1).float())
            self.register_buffer("w2", W2.float())
            self.squares = bool(net.squares)
            self.act = nn.GELU()

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            lin = z.index_select(2, self.index).transpose(1, 2).reshape(z.shape[0], -1)  # delay-major
            f = torch_powers(lin, self.degree)
            h = self.act(torch.addmm(self.b1, f, self.w1))
            return torch.addmm(torch.addmm(self.bias, f, self.w_base), h, self.w2).unsqueeze(-1)

    class FusedWindow(nn.Module):
        """A :class:`WindowFeatures` with its window's normalisation, in the fewest operations (for export).

        Raw windows ``(B, W, C)`` [sensor units] -> targets ``(B, T)`` [target units], equal to
        ``WindowModule(WindowFeatures(...))``: the lagged samples are gathered first and
        standardised in one fused multiply-add; the base's and the members' first layers are one
        matrix ``[w_base | w1]``, and the targets' scale and mean are folded into ``w_base``,
        ``w2`` and the bias.  At batch 1 the cost is the number of operator dispatches (about 10
        here against 17), not the arithmetic.
        """

        def __init__(self, feat: nn.Module, x_mean: np.ndarray, x_scale: np.ndarray, y_mean: np.ndarray,
                     y_scale: np.ndarray, window: int) -> None:
            super().__init__()
            ys = torch.as_tensor(np.asarray(y_scale, dtype=np.float64))
            ym = torch.as_tensor(np.asarray(y_mean, dtype=np.float64))
            inv = 1.0 / torch.as_tensor(np.asarray(x_scale, dtype=np.float64))
            self.register_buffer("index", feat.index.clone())
            self.register_buffer("inv", inv.float())
            self.register_buffer("shift", (-torch.as_tensor(np.asarray(x_mean, dtype=np.float64)) * inv).float())
            w_base = feat.w_base.double() * ys
            bias = feat.bias.double() * ys + ym
            self.n_targets = int(w_base.shape[1])
            self.register_buffer("w_all", torch.cat([w_base, feat.w1.double()], dim=1).float())
            self.register_buffer("b_all", torch.cat([bias, feat.b1.double()]).float())
            self.register_buffer("w2", (feat.w2.double() * ys).float())
            self.degree = int(feat.degree)
            self.window = int(window)
            self.act = nn.GELU()

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            z = torch.addcmul(self.shift, x.index_select(1, self.index), self.inv)  # (B, L, C) standardised
            f = torch_powers(z.reshape(x.shape[0], -1), self.degree)  # delay-major, as WindowFeatures
            a = torch.addmm(self.b_all, f, self.w_all)
            h = self.act(a[:, self.n_targets:])
            return torch.addmm(a[:, :self.n_targets], h, self.w2)

    _CACHE.update({"TemporalNet": TemporalNet, "WindowFeatures": WindowFeatures, "GroupMLP": GroupMLP,
                   "FusedWindow": FusedWindow})
    return _CACHE

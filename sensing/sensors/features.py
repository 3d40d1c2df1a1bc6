"""Lagged-sample features and the pieces of the temporal sensor model.

The temporal model of :mod:`sensing.sensors.regressors` is a strong linear base plus a small
learned nonlinear correction:

* **features** (:func:`lagged_features`): each standardised channel at delays ``0, s, 2 s, ...``
  samples and their squares.  A linear filter over the past can undo a linear sensor lag (the
  viscoelastic relaxation) and so anticipate it; the squares take a quadratic nonlinearity; the
  direction of the recent motion, which decides which branch of a play (backlash) hysteresis the
  sensor is on, is in the differences of the lagged samples;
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
``delays[l]``; the squares follow in the same order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["lagged_features", "calibration_penalty", "penalised_ridge", "temporal_modules", "DRIFT_CROP"]

DRIFT_CROP = 256
"""Samples over which an augmented drift runs from ``-d/2`` to ``+d/2`` [samples] (1.28 s at 200 Hz)."""


def lagged_features(z: np.ndarray, delays: Sequence[int], squares: bool = True) -> np.ndarray:
    """Lagged samples (and their squares) of every sample that has a full window.

    Parameters
    ----------
    z : (N, C)
        Standardised sensor samples [1] on a uniform clock.
    delays
        Delays [samples], newest first; the window is ``max(delays) + 1``.
    squares
        Append the squares of the lagged samples.

    Returns
    -------
    numpy.ndarray
        ``(N - W + 1, F)`` with ``F = len(delays) C`` (twice that with squares), delay-major.
    """
    W, N = max(delays) + 1, z.shape[0]
    lin = np.concatenate([z[W - 1 - d:N - d] for d in delays], axis=1)
    return np.concatenate([lin, lin * lin], axis=1) if squares else lin


def calibration_penalty(lin: np.ndarray, n_lags: int, *, squares: bool, f_scale: np.ndarray, gain: float,
                        offset: float, drift: float) -> np.ndarray:
    """Quadratic penalty ``P`` of a linear map ``w`` over standardised features for calibration errors.

    If channel ``c`` is read as ``(1 + g_c) z_c + o_c`` with independent ``g_c ~ N(0, gain²)``
    and ``o_c ~ N(0, offset² + drift²/12)`` (a drift over a crop is on average an offset of
    that variance), a feature ``f`` moves by ``g_c ∂f/∂g + o_c ∂f/∂o`` to first order (linear
    feature: ``z`` and ``1``; square: ``2 z²`` and ``2 z``), and the mean squared change of the
    estimate ``wᵀ A`` is ``wᵀ P w`` with ``P = Σ_c gain² E[a_c a_cᵀ] + offset_eff² E[b_c b_cᵀ]``.

    Parameters
    ----------
    lin : (n, L C)
        The linear part of the features of the training samples (delay-major).
    n_lags
        ``L``.
    squares
        Whether the features include the squares.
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
    P = np.zeros((F, F))
    o2 = offset * offset + drift * drift / 12.0
    if gain == 0.0 and o2 == 0.0:
        return P
    for c in range(C):
        cols = [lv * C + c for lv in range(n_lags)]
        zc = lin[:, cols]
        if squares:
            idx = cols + [LC + j for j in cols]
            ag, ao = np.c_[zc, 2.0 * zc * zc], np.c_[np.ones_like(zc), 2.0 * zc]
        else:
            idx, ag, ao = cols, zc, np.ones_like(zc)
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


# =============================================================================== torch pieces
_CACHE: dict[str, Any] = {}


def temporal_modules() -> dict[str, Any]:
    """The torch classes of the temporal model, defined on first use (importing this file needs no torch).

    * ``TemporalNet(n_channels, n_targets, delays, squares, hidden, groups, members)``: lagged
      features ``(B, L C)`` (standardised channels, delay-major) -> standardised targets
      ``(B, T)``: the linear base (buffers, not trained) plus ``beta`` times the mean of
      ``members`` grouped MLP corrections; in training mode it returns every member's estimate
      ``(B, members, T)`` instead, so that each member learns on its own;
    * ``WindowFeatures(net, window, delays)``: the same as dense products, on standardised windows
      ``(B, C, W)`` -> ``(B, T, 1)`` (for export).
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
                     groups: int, members: int) -> None:
            super().__init__()
            L, C, T = len(delays), n_channels, n_targets
            F = L * C * (2 if squares else 1)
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
            f = torch.cat([lin, lin * lin], dim=1) if self.squares else lin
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
            F = L * C * (2 if net.squares else 1)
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
            self.register_buffer("w_base", coef.float())
            self.register_buffer("bias", bias.float())
            self.register_buffer("w1", W1.float())
            self.register_buffer("b1", b1.reshape(-1).float())
            self.register_buffer("w2", W2.float())
            self.squares = bool(net.squares)
            self.act = nn.GELU()

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            lin = z.index_select(2, self.index).transpose(1, 2).reshape(z.shape[0], -1)  # delay-major
            f = torch.cat([lin, lin * lin], dim=1) if self.squares else lin
            h = self.act(torch.addmm(self.b1, f, self.w1))
            return torch.addmm(torch.addmm(self.bias, f, self.w_base), h, self.w2).unsqueeze(-1)

    _CACHE.update({"TemporalNet": TemporalNet, "WindowFeatures": WindowFeatures, "GroupMLP": GroupMLP})
    return _CACHE

"""CUSUM change detection on the whitened innovations of the observer residual.

A contact is an abrupt change in the mean of the residual ``r_k (n,)``.  The residual of free motion
is low-passed and autocorrelated; :class:`sensing.contact.noise.ResidualNoise` models it as a
separable AR(p) process, whose innovations ``e_k = (r_k - mu) - sum_i phi_i (r_{k-i} - mu)`` have
covariance ``s_e Sigma`` and are nearly independent from sample to sample.  Whitened,
``w_k = L^-1 e_k / sqrt(s_e c)`` (``L L^T = Sigma``, ``c`` below) is close to i.i.d. ``N(0, I_n)``
in free motion, and a change in the mean of ``r`` by ``delta`` shifts the mean of ``w`` (by
``L^-1 delta / sqrt(s_e c)`` at the step, by ``(1 - sum phi) L^-1 delta / sqrt(s_e c)`` once
the AR memory has filled).

Multivariate CUSUM (Crosier 1988)
---------------------------------
``C_k = |S_{k-1} + w_k|``; ``S_k = 0`` if ``C_k <= k_ref``, else ``S_k = (S_{k-1} + w_k)(1 - k_ref / C_k)``.
An alarm is raised when ``|S_k| > h``.  The reference value ``k_ref`` is half the shift (in
innovation standard deviations) detected fastest (default :data:`DEFAULT_REFERENCE` = 0.5).

False-alarm rate
~~~~~~~~~~~~~~~~
With ``w_k`` i.i.d. ``N(0, I_n)`` the law of ``w_k`` is invariant under rotations, so ``|S_k|``
alone is a Markov chain: given ``|S_{k-1}| = s``, ``C_k^2`` is non-central chi-square with ``n``
degrees of freedom and non-centrality ``s^2``.  The in-control average run length (ARL,
samples to a false alarm) is the solution of the chain's first-passage equations
(:func:`mcusum_arl`, Brook-Evans discretisation of ``[0, h]``; the atom at 0 kept exact).  After an
alarm the statistic restarts at 0, so alarms form a renewal process and the false alarms per
second are ``1 / (ARL dt)``: :func:`mcusum_threshold` finds ``h`` for the wanted rate.

Estimation uncertainty
~~~~~~~~~~~~~~~~~~~~~~
``mu`` and ``Sigma`` come from a free window with ``m`` independent looks at the mean and ``nu``
degrees of freedom of the covariance (:mod:`sensing.contact.noise`).  A new whitened sample then has
``E|w|^2 = n (1 + 1/m) nu / (nu - n - 1)`` (the Hotelling law's mean), and the innovations are
divided by ``sqrt(c)``, ``c = (1 + 1/m) nu / (nu - n - 1)``, so that their second moment is the
one the threshold assumes (:func:`innovation_inflation`; ``inf`` until ``nu > n + 1``: not armed).

Heavy tails
~~~~~~~~~~~
Where model error, not sensor noise, dominates the free residual, its innovations are heavier-tailed
than Gaussian and the chain's threshold is too low.  As with the chi-square statistic
(:data:`sensing.contact.noise.TAIL_GUARD`), the largest ``|S|`` the CUSUM reaches over the calibration
window (:func:`mcusum_path`, the detector's own recursion run offline) x ``TAIL_GUARD`` is a floor of
``h`` (:func:`cusum_threshold`) where that peak is one Gaussian innovations would reach with less
than 5 % probability over the window (:func:`sensing.contact.noise.cusum_tail_peak`); with
noise-dominated residuals there is no floor and the chain's threshold stands.

Detection delay
~~~~~~~~~~~~~~~
For a shift of size ``delta`` (in whitened units) the statistic drifts at ``delta - k_ref`` along the
shift; for ``n = 1`` the mean delay of a one-sided CUSUM started at 0 follows Siegmund's
approximation (:func:`siegmund_arl`), and for ``n > 1`` the orthogonal noise adds to ``|S|``
so the delay is somewhat shorter.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.stats import ncx2

from sysid.errors import ParameterError

__all__ = ["DEFAULT_REFERENCE", "mcusum_arl", "mcusum_threshold", "siegmund_arl", "innovation_inflation",
           "mcusum_path", "cusum_threshold"]

DEFAULT_REFERENCE = 1.0
"""Default reference value ``k_ref`` of the CUSUM (innovation standard deviations)."""

_CELLS = 160  # cells of the Brook-Evans discretisation of [0, h]


def mcusum_arl(h: float, k_ref: float, n: int, *, cells: int = _CELLS) -> float:
    """In-control average run length [samples] of Crosier's multivariate CUSUM (module notes).

    Parameters
    ----------
    h
        Alarm threshold on ``|S|`` (> 0).
    k_ref
        Reference value (> 0).
    n
        Dimension of the whitened innovations.
    cells
        Cells of ``(0, h]`` in the Markov-chain approximation (the atom at 0 is kept exact).

    Returns
    -------
    float
        Expected samples from ``S = 0`` to the first ``|S| > h`` under i.i.d. ``N(0, I_n)``.
    """
    if not (h > 0 and k_ref > 0 and n >= 1 and cells >= 4):
        raise ParameterError(f"mcusum_arl: expected h > 0, k_ref > 0, n >= 1, cells >= 4, got {h}, {k_ref}, {n}, "
                             f"{cells}")
    w = h / cells
    states = np.r_[0.0, (np.arange(cells) + 0.5) * w]  # the atom, then the cell midpoints
    edges = (k_ref + np.arange(cells + 1) * w) ** 2  # C^2 bounds of the atom and of each cell
    cdf = ncx2.cdf(edges[None, :], n, np.maximum(states[:, None] ** 2, 1e-300))  # (M+1, M+1)
    trans = np.empty((cells + 1, cells + 1))
    trans[:, 0] = cdf[:, 0]
    trans[:, 1:] = np.diff(cdf, axis=1)
    arl = np.linalg.solve(np.eye(cells + 1) - trans, np.ones(cells + 1))
    return float(arl[0])


@lru_cache(maxsize=64)
def mcusum_threshold(n: int, k_ref: float, arl: float, *, cells: int = _CELLS) -> float:
    """Threshold ``h`` whose in-control ARL (:func:`mcusum_arl`) is ``arl`` samples (bisection)."""
    if not (arl > 1 and k_ref > 0 and n >= 1):
        raise ParameterError(f"mcusum_threshold: expected arl > 1 sample, k_ref > 0, n >= 1, got {arl}, {k_ref}, {n}")
    lo, hi = 1e-3, 1.0
    while mcusum_arl(hi, k_ref, n, cells=cells) < arl:
        lo, hi = hi, 2.0 * hi
        if hi > 1e4:
            raise ParameterError(f"mcusum_threshold: ARL {arl:g} samples out of reach for k_ref={k_ref}")
    target = math.log(arl)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if math.log(mcusum_arl(mid, k_ref, n, cells=cells)) < target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-4 * hi:
            break
    return 0.5 * (lo + hi)


def siegmund_arl(drift: float, h: float) -> float:
    """Siegmund's approximation of a one-sided CUSUM's ARL [samples] for unit-variance increments.

    ``drift`` is the mean increment minus the reference value (``delta - k_ref``), ``h`` the
    threshold: ``ARL = (exp(-2 drift b) + 2 drift b - 1) / (2 drift^2)`` with ``b = h + 1.166``
    (``b^2`` at zero drift).
    """
    b = float(h) + 1.166
    dr = float(drift)
    if abs(dr) < 1e-9:
        return b * b
    return (math.exp(-2.0 * dr * b) + 2.0 * dr * b - 1.0) / (2.0 * dr * dr)


def innovation_inflation(n: int, dof: float, mean_count: float) -> float:
    """``c = (1 + 1/m) nu / (nu - n - 1)``: the second moment of a whitened new sample over ``n``
    with ``mu`` and ``Sigma`` estimated (module notes); ``inf`` while ``nu <= n + 1``."""
    if not (dof > n + 1 and mean_count > 0):
        return math.inf
    return (1.0 + 1.0 / mean_count) * dof / (dof - n - 1.0)


def mcusum_path(w: np.ndarray, k_ref: float, *, pieces: list[tuple[int, int]] | None = None) -> np.ndarray:
    """``|S_k|`` of Crosier's CUSUM over whitened innovations ``w (N, n)`` (module notes), ``(N,)``.

    The statistic starts at 0 at the start of each ``[a, b)`` of ``pieces`` (default: one piece),
    and is the shrunk one the alarm compares with ``h`` (:class:`sensing.contact.online.ContactDetector`
    runs the same recursion online).
    """
    w = np.ascontiguousarray(np.atleast_2d(np.asarray(w, dtype=np.float64)))
    if not (math.isfinite(k_ref) and k_ref > 0):
        raise ParameterError(f"mcusum_path: expected k_ref > 0, got {k_ref!r}")
    bounds = np.asarray(pieces if pieces is not None else [(0, w.shape[0])], dtype=np.int64).reshape(-1, 2)
    out = np.zeros(w.shape[0])
    _crosier(w, float(k_ref), bounds, out)
    return out


@njit(cache=True, nogil=True)
def _crosier(w, k_ref, bounds, out) -> None:  # pragma: no cover - compiled
    n = w.shape[1]
    acc = np.zeros(n)
    for p in range(bounds.shape[0]):
        acc[:] = 0.0
        for k in range(bounds[p, 0], bounds[p, 1]):
            c2 = 0.0
            for i in range(n):
                acc[i] += w[k, i]
                c2 += acc[i] * acc[i]
            c = math.sqrt(c2)
            if c > k_ref:
                shrink = 1.0 - k_ref / c
                for i in range(n):
                    acc[i] *= shrink
                out[k] = c - k_ref
            else:
                acc[:] = 0.0


def cusum_threshold(n: int, k_ref: float, rate_per_s: float, dt_s: float, calibration_peak: float = math.nan,
                    tail_guard: float = 1.2) -> float:
    """CUSUM alarm threshold ``h``: the chain's one for ``rate_per_s`` false alarms per second at a
    sample spacing ``dt_s`` [s] (:func:`mcusum_threshold`), floored at ``tail_guard`` x the
    calibration window's largest ``|S|`` (module notes; NaN: no floor)."""
    h = mcusum_threshold(int(n), float(k_ref), 1.0 / (float(rate_per_s) * float(dt_s)))
    if math.isfinite(calibration_peak):
        h = max(h, float(tail_guard) * float(calibration_peak))
    return h

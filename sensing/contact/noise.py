"""The observer residual's noise in free motion, and the detection thresholds it gives.

In free motion the residual ``tau_hat (N, n)`` [N m] of :mod:`sensing.contact.observer` is noise:
measurement noise of ``q`` passed through the state estimator and the observer, plus the part of the
dynamics the identified model gets wrong.  This module describes it and turns it into thresholds.

Noise model (:class:`ResidualNoise`)
------------------------------------
The residual is modelled as stationary Gaussian with mean ``mu`` (a model bias) and covariance
``Sigma`` ``(n, n)``, and with one normalised autocorrelation ``rho(l)`` shared by all components
(a separable space-time covariance: ``Cov(r_k, r_{k+l}) = rho(l) Sigma``).  ``rho`` is the pooled
sample autocorrelation of the standardised components at lags ``1..max_lag`` (40 samples), continued
by the autoregressive model AR(p) of its first lags (Levinson-Durbin; ``p <= 8`` by BIC).  The AR model is also
the temporal whitening filter of the isolation (:mod:`sensing.contact.isolation`): the innovations
``e_k = (r_k - mu) - sum_i phi_i (r_{k-i} - mu)`` have covariance ``s_e Sigma`` with
``s_e = 1 - sum_i phi_i rho(i)``, and are nearly independent from sample to sample.

Everything is computed from sufficient statistics (sums of ``r``, ``r r^T`` and per-component lagged
products over contiguous stretches), so that statistics of several stretches add up and an online
detector can keep adding free-motion samples (:meth:`ResidualNoise.from_sums`).

Estimation uncertainty
~~~~~~~~~~~~~~~~~~~~~~
A low-passed residual carries little information per sample: the sample covariance of ``N``
correlated samples has the spread of a Wishart matrix with ``nu = N / b - 1`` degrees of freedom,
``b = 1 + 2 sum_l rho(l)^2`` (Bartlett), and the mean that of ``m = N / a`` independent samples,
``a = 1 + 2 sum_l rho(l)`` (at least 1).  On a 100-Hz mocap residual ``b`` is about 10, so 0.5 s
of free motion holds about 5 independent looks at a 5 x 5 covariance: too few to set a
threshold (see below), and the detector waits until it has seen enough free motion.

Thresholds (:func:`chi2_levels`, ``method="chi2"`` of :func:`calibrate_thresholds`)
--------------------------------------------------------------------------------------
The statistic is the whitened chi-square ``d_k = (r_k - mu)^T Sigma^-1 (r_k - mu)``.

* **False alarms per second.**  An event starts where ``d`` crosses the threshold ``h`` upwards.
  With ``rho_1 = rho(1)`` the pair ``(z_{k-1}, z_k)`` of whitened samples is jointly normal, and
  ``P(d_{k-1} < h <= d_k) = P(d_k >= h) - P(d_{k-1} >= h, d_k >= h)``; the second term is
  ``int_h^inf f_chi2_n(x) P(ncx2(n, rho_1^2 x / (1 - rho_1^2)) >= h / (1 - rho_1^2)) dx``
  (given ``z_{k-1}``, ``z_k / sqrt(1 - rho_1^2)`` is normal with that non-centrality).  The
  per-sample exceedance ``p`` is chosen so that up-crossings per second, ``P(up) / dt``, equal the
  wanted rate: ``p = rate dt kappa`` with the clump factor ``kappa = P(d >= h) / P(up) >= 1``
  (iterated; samples of a low-passed residual exceed in clumps, so each sample may exceed more
  often than ``rate dt``).
* **Estimation uncertainty.**  With ``mu`` and ``Sigma`` estimated, a new free sample obeys
  Hotelling's law: ``d / (1 + 1/m) ~ nu n / (nu - n + 1) F(n, nu - n + 1)``.  The threshold is its
  upper ``p`` quantile, which for few degrees of freedom lies far above the chi-square one (0.5 s
  of a 100-Hz residual: not finite; 5 s: about 2 x).  Until ``nu - n + 1 >= 2`` the threshold is
  infinite: the detector is not armed (:attr:`Thresholds.armed`).
* **Release.**  The release level ``h_off`` is the same law's upper ``release_p`` quantile
  (default 1 %): an event ends when ``d`` has stayed below it for the hold time.

* **Heavier tails.**  Where model error, not sensor noise, dominates the free residual (strong
  motion, a well-measured arm), its excursions outgrow the Gaussian law.  The calibration window's
  own largest statistic x ``TAIL_GUARD`` (1.2) and its upper ``release_p`` quantile are floors of
  the two thresholds; with noise-dominated residuals they lie below the Gaussian ones.  The CUSUM
  start rule's threshold has the same kind of floor, from the calibration window's largest CUSUM
  where Gaussian innovations would not reach it (:func:`cusum_tail_peak`).

The older rules remain: ``method="max"`` (``margin`` x the largest free deviation per segment) and
``method="gaussian"`` (per-segment normal quantiles); see :func:`calibrate_thresholds`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from scipy import special
from scipy.stats import chi2, ncx2, norm

from sensing.contact.change import DEFAULT_REFERENCE, innovation_inflation, mcusum_path, mcusum_threshold
from sysid.checks import as_array
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError

__all__ = [
    "ResidualNoise",
    "Thresholds",
    "calibrate_thresholds",
    "chi2_levels",
    "false_alarm_rate",
    "statistic",
    "contiguous_pieces",
    "whitened_innovations",
    "json_float",
    "DEFAULT_FALSE_ALARM_PER_S",
    "DEFAULT_RELEASE_P",
    "TAIL_GUARD",
    "CUSUM_TAIL_P",
    "cusum_tail_peak",
    "MAX_LAG",
]

DEFAULT_FALSE_ALARM_PER_S = 1e-4
"""Default wanted false events per second of free motion (one in about 2.8 h)."""

DEFAULT_RELEASE_P = 0.01
"""Default per-sample exceedance probability of the release level."""

TAIL_GUARD = 1.2
"""The start threshold is at least this x the largest statistic of the calibration window."""

CUSUM_TAIL_P = 0.05
"""A calibration window's CUSUM peak floors the CUSUM threshold only where Gaussian innovations would
reach it with less than this probability over the window (:func:`cusum_tail_peak`)."""

MAX_LAG = 40
"""Lags [samples] of the pooled autocorrelation kept in the sufficient statistics."""

AR_MAX = 8
"""Highest order of the autoregressive noise model."""

_GAP_FACTOR = 1.5  # a sample spacing above this x the median splits a stretch (a dropped stretch)
_ACF_TAIL = 1e-7  # the implied autocorrelation is continued until it falls below this
_ACF_MAX = 200_000  # ... or for this many lags at most


def json_float(x: Any) -> float | None:
    """``x`` as a JSON number, ``None`` for NaN/inf."""
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _float(x: Any) -> float:
    return float("nan") if x is None else float(x)


def contiguous_pieces(t: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[a, b)`` of ``t (N,)`` [s] between spacings above 1.5 x the median one."""
    if t.size < 2:
        return [(0, int(t.size))]
    dt = np.diff(t)
    cut = np.flatnonzero(dt > _GAP_FACTOR * float(np.median(dt))) + 1
    edges = [0, *cut.tolist(), int(t.size)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


# ============================================================================= noise model
@dataclass(frozen=True, eq=False)
class ResidualNoise:
    """Sufficient statistics of free-motion residuals and the noise model they give (module notes).

    All sums are of ``r - shift`` (a fixed reference, the first data's mean, against round-off).

    Attributes
    ----------
    shift : (n,) [N m]
    count : int
        Samples ``N``.
    s1 : (n,) [N m]
        ``sum (r - shift)``.
    s2 : (n, n) [N^2 m^2]
        ``sum (r - shift)(r - shift)^T``.
    lag_prod, lag_lead, lag_trail : (n, L)
        Per component ``i`` and lag ``l = 1..L``: ``sum x_{k,i} x_{k-l,i}``, ``sum x_{k,i}`` and
        ``sum x_{k-l,i}`` over the pairs inside one contiguous stretch (``x = r - shift``).
    lag_count : (L,)
        Pairs per lag.
    dt_s : float [s]
        Sample spacing (median).
    duration_s : float [s]
        Time covered.
    """

    shift: np.ndarray
    count: int
    s1: np.ndarray
    s2: np.ndarray
    lag_prod: np.ndarray
    lag_lead: np.ndarray
    lag_trail: np.ndarray
    lag_count: np.ndarray
    dt_s: float
    duration_s: float

    def __post_init__(self) -> None:
        for name in ("shift", "s1", "s2", "lag_prod", "lag_lead", "lag_trail", "lag_count"):
            a = np.array(getattr(self, name), dtype=np.float64)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        n = self.shift.size
        if (self.s1.shape != (n,) or self.s2.shape != (n, n) or self.lag_prod.ndim != 2
                or self.lag_prod.shape[0] != n or self.lag_lead.shape != self.lag_prod.shape
                or self.lag_trail.shape != self.lag_prod.shape or self.lag_count.shape != (self.lag_prod.shape[1],)):
            raise ShapeError("ResidualNoise: shift, s1 (n,), s2 (n, n), lag sums (n, L) and lag_count (L,) must agree")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ParameterError(f"ResidualNoise: dt_s must be > 0 s, got {self.dt_s}")

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_residual(cls, t: Any, tau: Any, *, max_lag: int = MAX_LAG) -> ResidualNoise:
        """Statistics of a free-motion residual.

        Parameters
        ----------
        t : (N,) [s]
            Sample times, increasing; a spacing above 1.5 x the median splits the data (lag
            products never span a gap).
        tau : (N, n) [N m]
            Residual (no contact).
        max_lag
            Lags of the autocorrelation kept [samples].
        """
        t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
        r = np.asarray(as_array("tau_free", tau), dtype=np.float64)
        if r.ndim != 2 or r.shape[0] != t.size:
            raise ShapeError(f"residual noise: tau must be (N={t.size}, n), got {r.shape}")
        if t.size < 3 or np.any(np.diff(t) <= 0):
            raise DataError("residual noise: needs at least 3 samples at increasing times [s]")
        if not np.all(np.isfinite(r)):
            raise DataError("residual noise: residuals hold NaN/inf; bridge gaps first")
        if not (isinstance(max_lag, int | np.integer) and 1 <= max_lag <= 200):
            raise ParameterError(f"max_lag: expected 1..200 samples, got {max_lag!r}")
        n = r.shape[1]
        shift = r.mean(axis=0)
        x = r - shift
        lp = np.zeros((n, max_lag))
        la = np.zeros((n, max_lag))
        lb = np.zeros((n, max_lag))
        lc = np.zeros(max_lag)
        pieces = contiguous_pieces(t)
        dur = 0.0
        for a, b in pieces:
            xs = x[a:b]
            dur += float(t[b - 1] - t[a]) if b - a > 1 else 0.0
            for lag in range(1, max_lag + 1):
                if xs.shape[0] <= lag:
                    continue
                lead, trail = xs[lag:], xs[:-lag]
                lp[:, lag - 1] += np.sum(lead * trail, axis=0)
                la[:, lag - 1] += lead.sum(axis=0)
                lb[:, lag - 1] += trail.sum(axis=0)
                lc[lag - 1] += lead.shape[0]
        dt = float(np.median(np.diff(t)))
        return cls(shift=shift, count=int(t.size), s1=x.sum(axis=0), s2=x.T @ x, lag_prod=lp, lag_lead=la,
                   lag_trail=lb, lag_count=lc, dt_s=dt, duration_s=dur + dt * len(pieces))

    @classmethod
    def from_sums(cls, shift: Any, count: int, s1: Any, s2: Any, lag_prod: Any, lag_lead: Any, lag_trail: Any,
                  lag_count: Any, dt_s: float) -> ResidualNoise:
        """From accumulated sums (an online detector's); ``duration_s = count dt_s``."""
        return cls(shift=shift, count=int(count), s1=s1, s2=s2, lag_prod=lag_prod, lag_lead=lag_lead,
                   lag_trail=lag_trail, lag_count=lag_count, dt_s=float(dt_s), duration_s=float(count) * float(dt_s))

    @property
    def n_segments(self) -> int:
        """Residual components ``n``."""
        return int(self.shift.size)

    @property
    def max_lag(self) -> int:
        """Lags kept ``L``."""
        return int(self.lag_count.size)

    # ----------------------------------------------------------------- moments
    @cached_property
    def mean(self) -> np.ndarray:
        """``mu (n,)`` [N m]."""
        return self.shift + self.s1 / self.count

    @cached_property
    def covariance(self) -> np.ndarray:
        """``Sigma (n, n)`` [N^2 m^2] (unbiased)."""
        d = self.s1 / self.count
        c = (self.s2 - self.count * np.outer(d, d)) / max(self.count - 1, 1)
        return 0.5 * (c + c.T)

    @cached_property
    def acf(self) -> np.ndarray:
        """Pooled sample autocorrelation ``rho(1..L)`` of the standardised components."""
        d = self.s1 / self.count
        var = np.diag(self.s2) / self.count - d * d
        with np.errstate(invalid="ignore", divide="ignore"):
            gam = (self.lag_prod - d[:, None] * (self.lag_lead + self.lag_trail)
                   + self.lag_count[None, :] * (d * d)[:, None]) / np.maximum(self.lag_count, 1)[None, :]
            rho = gam / var[:, None]
        ok = np.isfinite(rho).all(axis=1) & (var > 0)
        out = rho[ok].mean(axis=0) if ok.any() else np.zeros(self.max_lag)
        out[self.lag_count < 2] = 0.0
        return np.clip(out, -0.999, 0.999)

    @cached_property
    def ar(self) -> np.ndarray:
        """Coefficients ``phi (p,)`` of the pooled AR(p) (Levinson-Durbin on :attr:`acf`; ``p`` by BIC)."""
        rho = np.r_[1.0, self.acf]
        n_eff = max(self.count * self.n_segments, 2)
        best_bic, best = 0.0, np.zeros(0)
        phi = np.zeros(0)
        v = 1.0
        for p in range(1, min(self.max_lag, AR_MAX) + 1):
            num = rho[p] - float(np.dot(phi, rho[p - 1:0:-1])) if p > 1 else rho[1]
            kappa = num / v
            if not abs(kappa) < 0.999:
                break
            phi = np.r_[phi - kappa * phi[::-1], kappa] if p > 1 else np.array([kappa])
            v *= 1.0 - kappa * kappa
            bic = n_eff * math.log(v) + p * math.log(n_eff)
            if bic < best_bic:
                best_bic, best = bic, phi.copy()
        best.setflags(write=False)
        return best

    @cached_property
    def implied_acf(self) -> np.ndarray:
        """``rho(1..)`` of the model: the sample values to lag ``p``, then the AR recursion until negligible."""
        from scipy.signal import lfilter, lfiltic

        phi = self.ar
        p = phi.size
        if p == 0:
            return np.zeros(0)
        head = np.asarray(self.acf[:p], dtype=np.float64)
        den = np.r_[1.0, -phi]
        past = np.r_[head[::-1], 1.0][:p]  # rho(p), rho(p-1), ..., the outputs before lag p + 1
        length = 4096
        while True:
            tail, _ = lfilter([1.0], den, np.zeros(length), zi=lfiltic([1.0], den, past))
            full = np.r_[head, tail]
            if np.max(np.abs(full[-p:])) < _ACF_TAIL or length >= _ACF_MAX:
                break
            length *= 4
        keep = np.flatnonzero(np.abs(full) >= _ACF_TAIL)
        return full[: int(keep[-1]) + 1] if keep.size else full[:p]

    @cached_property
    def innovation_ratio(self) -> float:
        """``s_e = 1 - sum phi_i rho(i)``: innovation covariance / ``Sigma``."""
        phi = self.ar
        return float(max(1.0 - np.dot(phi, self.acf[:phi.size]), 1e-6)) if phi.size else 1.0

    @cached_property
    def long_acf(self) -> np.ndarray:
        """``rho(1..)`` for the degrees of freedom: the sample values up to lag ``min(L, N / 4)``, then
        the AR model's continuation, scaled down where the sample autocorrelation has decayed
        faster than the AR model says (an AR model of a few lags extrapolates a band-limited
        residual's slow decay too far)."""
        ar = self.implied_acf
        big_l = int(min(self.max_lag, max(self.count // 4, 1)))
        head = self.acf[:big_l]
        if ar.size <= big_l:
            return head.copy()
        ref = ar[big_l - 1]
        scale = min(1.0, abs(head[-1] / ref)) if abs(ref) > 1e-12 else 0.0
        return np.r_[head, scale * ar[big_l:]]

    @cached_property
    def bartlett(self) -> float:
        """``b = 1 + 2 sum rho(l)^2``: samples per independent look at the covariance."""
        return float(1.0 + 2.0 * np.sum(self.long_acf ** 2))

    @cached_property
    def mean_factor(self) -> float:
        """``a = max(1, 1 + 2 sum rho(l))``: samples per independent look at the mean."""
        return float(max(1.0, 1.0 + 2.0 * np.sum(self.long_acf)))

    @property
    def dof(self) -> float:
        """``nu = N / b - 1``: Wishart degrees of freedom of :attr:`covariance`."""
        return self.count / self.bartlett - 1.0

    @property
    def mean_count(self) -> float:
        """``m = N / a``: independent samples behind :attr:`mean`."""
        return self.count / self.mean_factor

    # ----------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the sums; everything else is derived)."""
        return {"shift_Nm": self.shift.tolist(), "count": int(self.count), "s1_Nm": self.s1.tolist(),
                "s2_Nm2": self.s2.tolist(), "lag_prod_Nm2": self.lag_prod.tolist(),
                "lag_lead_Nm": self.lag_lead.tolist(), "lag_trail_Nm": self.lag_trail.tolist(),
                "lag_count": self.lag_count.tolist(), "dt_s": float(self.dt_s), "duration_s": float(self.duration_s)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "noise") -> ResidualNoise:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(shift=d["shift_Nm"], count=int(d["count"]), s1=d["s1_Nm"], s2=d["s2_Nm2"],
                       lag_prod=d["lag_prod_Nm2"], lag_lead=d["lag_lead_Nm"], lag_trail=d["lag_trail_Nm"],
                       lag_count=d["lag_count"], dt_s=float(d["dt_s"]), duration_s=float(d["duration_s"]))
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(f"{source}: not a residual-noise table (needs shift_Nm, count, s1_Nm, s2_Nm2, "
                                  f"lag_* and dt_s): {err}") from err


@lru_cache(maxsize=4096)
def _clump(n: int, rho: float, h: float) -> float:
    """Clump factor ``kappa = P(d_k >= h) / P(d_{k-1} < h <= d_k)`` (module notes), >= 1.

    ``rho`` (lag-1 correlation of the whitened samples) and ``h`` come rounded (to 0.005 and 0.5):
    ``kappa`` changes by well under 1 % over those steps, and the cache then serves the repeated
    recalibrations of an online detector.
    """
    sf = float(special.chdtrc(n, h))
    c = 1.0 - rho * rho
    if sf <= 0.0 or c <= 1e-9:
        return 1.0
    x = h + np.linspace(0.0, 60.0 + 4.0 * n, 81)  # the chi-square density beyond h decays as exp(-x/2)
    both = float(np.trapezoid(chi2.pdf(x, n) * ncx2.sf(h / c, n, rho * rho * x / c), x))
    up = sf - both
    return max(1.0, sf / up) if up > 0 else 1.0


def chi2_levels(noise: ResidualNoise, false_alarm_per_s: float = DEFAULT_FALSE_ALARM_PER_S,
                release_p: float = DEFAULT_RELEASE_P) -> dict[str, float]:
    """Start and release thresholds of the whitened chi-square statistic (module notes).

    Parameters
    ----------
    noise
        The free-motion statistics.
    false_alarm_per_s : [1/s]
        Wanted false events per second of free motion, > 0.
    release_p
        Per-sample exceedance probability of the release level, in (0, 0.5].

    Returns
    -------
    dict
        ``on``, ``off`` (thresholds on ``d``; ``inf`` while not armed), ``p_sample`` (per-sample
        exceedance of ``on``), ``clump`` (``kappa``), ``dof`` (``nu``), ``mean_count`` (``m``) and
        ``chi2_on`` (the threshold with ``mu`` and ``Sigma`` known, for comparison).
    """
    if not (math.isfinite(false_alarm_per_s) and false_alarm_per_s > 0):
        raise ParameterError(f"false_alarm_per_s: expected > 0 [1/s], got {false_alarm_per_s}")
    if not 0 < release_p <= 0.5:
        raise ParameterError(f"release_p: expected 0 < p <= 0.5, got {release_p}")
    n = noise.n_segments
    dt = noise.dt_s
    rho1 = float(noise.acf[0]) if noise.max_lag else 0.0
    p = min(0.5, false_alarm_per_s * dt)
    kappa = 1.0
    for _ in range(2):  # kappa depends weakly on h: two rounds settle it
        h = float(special.chdtri(n, p))
        kappa = _clump(n, round(max(rho1, 0.0) * 200.0) / 200.0, round(2.0 * h) / 2.0)
        p = min(0.5, false_alarm_per_s * dt * kappa)
    nu, m = noise.dof, noise.mean_count
    d2 = nu - n + 1.0
    out = {"p_sample": p, "clump": kappa, "dof": nu, "mean_count": m, "chi2_on": float(special.chdtri(n, p))}
    if d2 < 2.0:
        out.update(on=math.inf, off=math.inf)
        return out
    scale = (1.0 + 1.0 / m) * nu * n / d2
    # F quantiles through the inverse CDF: upper-tail p >= 1e-12 keeps 1 - p exact enough
    on = float(scale * special.fdtri(n, d2, 1.0 - p))
    out.update(on=on, off=min(on, float(scale * special.fdtri(n, d2, 1.0 - release_p))))
    return out


# ============================================================================= thresholds
@dataclass(frozen=True, eq=False)
class Thresholds:
    """Detection thresholds and how they were set.

    Attributes
    ----------
    values : (n,) [N m]
        Per segment: ``"max"``/``"gaussian"``: ``h_i``, a sample is active when
        ``|tau_hat_i - offset_i| > h_i`` for some ``i``.  ``"chi2"``: the deviation of segment
        ``i`` alone that reaches the chi-square threshold, ``sqrt(on / (Sigma^-1)_ii)`` (for plots;
        ``inf`` while not armed).
    offset : (n,) [N m]
        Mean free-motion residual (model bias), subtracted before comparing and estimating forces.
    spread : (n,) [N m]
        Standard deviation of the free-motion residual.
    method : str
        ``"chi2"``, ``"max"`` or ``"gaussian"``.
    margin : float
        Safety factor of ``"max"`` (NaN otherwise).
    false_alarm_per_s : float
        Target rate of ``"chi2"`` and ``"gaussian"`` [1/s] (NaN for ``"max"``).
    calibration_s : float
        Length of the free-motion data used [s].
    n_samples : int
        Samples used.
    noise : ResidualNoise or None
        ``"chi2"``: the noise statistics (everything the detector needs, and what it adds to).
    chi2_on, chi2_off : float
        ``"chi2"``: start and release thresholds on the statistic ``d`` (``inf``: not armed).
    release_p : float
        ``"chi2"``: per-sample exceedance of the release level.
    levels : dict
        ``"chi2"``: :func:`chi2_levels`'s details (clump factor, degrees of freedom, ...).
    calibration_peak, calibration_quantile : float
        ``"chi2"``: the largest statistic of the calibration window and its upper ``release_p``
        quantile.  They are floors of the start (``TAIL_GUARD`` x the peak) and release thresholds:
        where model error makes the free residual heavier-tailed than Gaussian, the excursions the
        window showed must not read as contacts (NaN: no floor).
    calibration_cusum_peak, cusum_reference : float
        ``"chi2"``: the largest ``|S|`` of the CUSUM start rule over the calibration window, where
        Gaussian innovations would reach it with less than :data:`CUSUM_TAIL_P` probability
        (:func:`cusum_tail_peak`; NaN otherwise: no floor), and the reference value ``k_ref`` it was
        run with (:func:`sensing.contact.change.mcusum_path`): x ``TAIL_GUARD`` a floor of the CUSUM
        threshold of a detector with the same ``k_ref``.
    """

    values: np.ndarray
    offset: np.ndarray
    spread: np.ndarray
    method: str
    margin: float
    false_alarm_per_s: float
    calibration_s: float
    n_samples: int
    noise: ResidualNoise | None = None
    chi2_on: float = math.nan
    chi2_off: float = math.nan
    release_p: float = math.nan
    levels: dict[str, float] = field(default_factory=dict)
    calibration_peak: float = math.nan
    calibration_quantile: float = math.nan
    calibration_cusum_peak: float = math.nan
    cusum_reference: float = math.nan

    def __post_init__(self) -> None:
        for name in ("values", "offset", "spread"):
            a = np.asarray(getattr(self, name), dtype=np.float64).ravel().copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if not (self.values.size == self.offset.size == self.spread.size) or self.values.size == 0:
            raise ShapeError("Thresholds: values, offset and spread must be (n,) alike")
        finite_ok = self.method == "chi2"  # inf: the chi-square detector is not armed yet
        if np.any(np.isnan(self.values)) or np.any(self.values <= 0) or (
                not finite_ok and not np.all(np.isfinite(self.values))):
            raise ParameterError("Thresholds: values must be finite and > 0 [N m]")
        if self.method == "chi2":
            if self.noise is None or self.noise.n_segments != self.values.size:
                raise ParameterError("Thresholds: method 'chi2' needs the noise statistics of the same segments")
            if not (self.chi2_off <= self.chi2_on):
                raise ParameterError("Thresholds: chi2_off must not exceed chi2_on")

    @classmethod
    def chi2(cls, noise: ResidualNoise, false_alarm_per_s: float = DEFAULT_FALSE_ALARM_PER_S,
             release_p: float = DEFAULT_RELEASE_P, *, calibration_peak: float = math.nan,
             calibration_quantile: float = math.nan, calibration_cusum_peak: float = math.nan,
             cusum_reference: float = math.nan) -> Thresholds:
        """Chi-square thresholds from noise statistics (:func:`chi2_levels`), with the floors of a
        calibration window (see the attributes)."""
        lev = chi2_levels(noise, false_alarm_per_s, release_p)
        if math.isfinite(lev["on"]) and math.isfinite(calibration_peak):
            lev["on"] = max(lev["on"], TAIL_GUARD * float(calibration_peak))
        if math.isfinite(lev["off"]) and math.isfinite(calibration_quantile):
            lev["off"] = min(lev["on"], max(lev["off"], float(calibration_quantile)))
        cov = noise.covariance
        try:
            prec = np.diag(np.linalg.inv(cov)) if np.all(np.isfinite(cov)) else np.full(noise.n_segments, np.nan)
        except np.linalg.LinAlgError:
            prec = np.full(noise.n_segments, np.nan)
        if not np.all(np.isfinite(prec)) or np.any(prec <= 0) or np.linalg.cond(cov) > 1e12:
            raise DataError(
                "the free-motion residual's covariance is singular (a residual component never varies); "
                "check that every segment's configuration is measured, or give a longer free stretch"
            )
        values = np.sqrt(lev["on"] / prec) if math.isfinite(lev["on"]) else np.full(noise.n_segments, math.inf)
        return cls(values=values, offset=noise.mean, spread=np.sqrt(np.diag(cov)), method="chi2", margin=math.nan,
                   false_alarm_per_s=float(false_alarm_per_s), calibration_s=float(noise.duration_s),
                   n_samples=int(noise.count), noise=noise, chi2_on=float(lev["on"]), chi2_off=float(lev["off"]),
                   release_p=float(release_p), levels={k: float(v) for k, v in lev.items()},
                   calibration_peak=float(calibration_peak), calibration_quantile=float(calibration_quantile),
                   calibration_cusum_peak=float(calibration_cusum_peak), cusum_reference=float(cusum_reference))

    @property
    def n_segments(self) -> int:
        """Number of segments."""
        return int(self.values.size)

    @property
    def armed(self) -> bool:
        """Whether these thresholds can detect anything (``"chi2"`` with too little free data cannot)."""
        return self.method != "chi2" or math.isfinite(self.chi2_on)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (units in the keys)."""
        d = {"values_Nm": [json_float(v) for v in self.values], "offset_Nm": self.offset.tolist(),
             "spread_Nm": self.spread.tolist(), "method": self.method,
             "margin": json_float(self.margin), "false_alarm_per_s": json_float(self.false_alarm_per_s),
             "calibration_s": json_float(self.calibration_s), "n_samples": int(self.n_samples)}
        if self.method == "chi2":
            d.update(chi2_on=json_float(self.chi2_on), chi2_off=json_float(self.chi2_off),
                     release_p=json_float(self.release_p), armed=self.armed,
                     calibration_peak=json_float(self.calibration_peak),
                     calibration_quantile=json_float(self.calibration_quantile),
                     calibration_cusum_peak=json_float(self.calibration_cusum_peak),
                     cusum_reference=json_float(self.cusum_reference),
                     levels={k: json_float(v) for k, v in self.levels.items()}, noise=self.noise.to_dict())
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "thresholds") -> Thresholds:
        """Inverse of :meth:`to_dict` (a ``"chi2"`` table is rebuilt from its noise statistics)."""
        try:
            method = str(d["method"])
            if method == "chi2":
                noise = ResidualNoise.from_dict(d["noise"], source=source)
                return cls.chi2(noise, _float(d.get("false_alarm_per_s")), _float(d.get("release_p")),
                                calibration_peak=_float(d.get("calibration_peak")),
                                calibration_quantile=_float(d.get("calibration_quantile")),
                                calibration_cusum_peak=_float(d.get("calibration_cusum_peak")),
                                cusum_reference=_float(d.get("cusum_reference")))
            return cls(values=d["values_Nm"], offset=d["offset_Nm"], spread=d["spread_Nm"],
                       method=method, margin=_float(d.get("margin")),
                       false_alarm_per_s=_float(d.get("false_alarm_per_s")),
                       calibration_s=_float(d.get("calibration_s")), n_samples=int(d.get("n_samples", 0)))
        except (KeyError, TypeError, ValueError) as err:
            raise FileFormatError(
                f"{source}: not a thresholds table (needs values_Nm, offset_Nm, spread_Nm, method; "
                f"'chi2' also noise): {err}"
            ) from err


def calibrate_thresholds(
    t: Any,
    tau_free: Any,
    *,
    method: str = "chi2",
    margin: float = 1.5,
    false_alarm_per_s: float = DEFAULT_FALSE_ALARM_PER_S,
    release_p: float = DEFAULT_RELEASE_P,
    skip_s: float = 0.2,
    cusum_reference: float | None = None,
    model_covariance: Any = None,
) -> Thresholds:
    """Thresholds from the residual of free motion (see the module notes).

    Parameters
    ----------
    t : (N,) [s]
        Sample times.
    tau_free : (N, n) [N m]
        Observer residual during free motion (no contact).
    method
        ``"chi2"`` (default: whitened chi-square for ``false_alarm_per_s``, with the estimation
        uncertainty of the window), ``"max"`` (per segment ``margin`` x the largest deviation) or
        ``"gaussian"`` (per segment ``z`` x the standard deviation, ``z`` the two-sided normal
        quantile for a per-sample probability ``rate dt / n``: right for white noise, optimistic for
        a low-passed residual).
    margin
        Safety factor of ``"max"``, > 1.
    false_alarm_per_s
        Wanted false alarms per second for ``"chi2"`` and ``"gaussian"`` [1/s], > 0.
    release_p
        ``"chi2"``: per-sample exceedance probability of the release level.
    skip_s
        The observer's start-up transient to leave out [s] (the residual starts at 0).
    cusum_reference
        ``"chi2"``: ``k_ref`` of the CUSUM start rule whose calibration peak is recorded (the floor
        of its threshold; default :data:`sensing.contact.change.DEFAULT_REFERENCE`).
    model_covariance : (N, n, n) [N^2 m^2], optional
        ``"chi2"``: each sample's covariance from the parameters' uncertainty
        (:mod:`sensing.contact.uncertainty`); the calibration's largest statistic and its release
        quantile (the floors) are then those of the statistic the detector runs with it.

    Returns
    -------
    Thresholds
        With ``"chi2"`` and little data, :attr:`Thresholds.armed` may be False (a detector then
        waits for more free motion; :class:`sensing.contact.online.ContactDetector`).
    """
    t = np.asarray(as_array("t", t), dtype=np.float64).ravel()
    r = np.asarray(as_array("tau_free", tau_free), dtype=np.float64)
    if r.ndim != 2 or r.shape[0] != t.size:
        raise ShapeError(f"calibrate_thresholds: tau_free must be (N={t.size}, n), got {r.shape}")
    keep = t - t[0] >= float(skip_s) if t.size else np.zeros(0, bool)
    r, tk = r[keep], t[keep]
    mcov = None
    if model_covariance is not None:
        mcov = np.asarray(model_covariance, dtype=np.float64)
        if mcov.shape != (t.size, r.shape[1], r.shape[1]):
            raise ShapeError(f"calibrate_thresholds: model_covariance must be (N={t.size}, {r.shape[1]}, "
                             f"{r.shape[1]}), got {mcov.shape}")
        mcov = mcov[keep]
    if r.shape[0] < 10:
        raise DataError(
            f"calibrate_thresholds: only {r.shape[0]} free-motion samples after skipping {skip_s} s; "
            "give a longer contact-free stretch (several seconds of the usual motion)"
        )
    if not np.all(np.isfinite(r)):
        raise DataError("calibrate_thresholds: residuals hold NaN/inf; bridge gaps first")
    if method == "chi2":
        noise = ResidualNoise.from_residual(tk, r)
        plain = Thresholds.chi2(noise, false_alarm_per_s, release_p)
        d = statistic(r, plain, mcov)
        k_ref = DEFAULT_REFERENCE if cusum_reference is None else float(cusum_reference)
        w = whitened_innovations(tk, r, noise)
        c_peak = cusum_tail_peak(mcusum_path(w, k_ref, pieces=contiguous_pieces(tk)), k_ref, noise.n_segments)
        return Thresholds.chi2(noise, false_alarm_per_s, release_p, calibration_peak=float(d.max()),
                               calibration_quantile=float(np.quantile(d, 1.0 - release_p)),
                               calibration_cusum_peak=c_peak, cusum_reference=k_ref)
    offset = r.mean(axis=0)
    dev = r - offset
    spread = dev.std(axis=0, ddof=1)
    if method == "max":
        if not margin > 1:
            raise ParameterError(f"margin: must be > 1 (a factor on the largest free-motion deviation), got {margin}")
        values = margin * np.max(np.abs(dev), axis=0)
        fa = float("nan")
    elif method == "gaussian":
        if not false_alarm_per_s > 0:
            raise ParameterError(f"false_alarm_per_s: must be > 0 [1/s], got {false_alarm_per_s}")
        dt = float(np.median(np.diff(tk)))
        p = min(0.5, false_alarm_per_s * dt / r.shape[1])
        values = norm.isf(p / 2) * spread
        margin = float("nan")
        fa = float(false_alarm_per_s)
    else:
        raise ParameterError(f"method: expected 'chi2', 'max' or 'gaussian', got {method!r}")
    floor = 1e-12 * max(1.0, float(np.max(np.abs(r))))
    values = np.maximum(values, floor)  # an exactly zero free residual (a noise-free model) still needs h > 0
    return Thresholds(values=values, offset=offset, spread=np.maximum(spread, floor), method=method,
                      margin=float(margin), false_alarm_per_s=fa, calibration_s=float(tk[-1] - tk[0]),
                      n_samples=int(r.shape[0]))


def statistic(tau: np.ndarray, thresholds: Thresholds, model_covariance: np.ndarray | None = None) -> np.ndarray:
    """The whitened chi-square ``d (N,)`` of ``tau (N, n)`` under ``"chi2"`` thresholds' noise.

    With ``model_covariance (N, n, n)`` each sample is whitened by the noise covariance plus its
    own (:mod:`sensing.contact.uncertainty`).
    """
    noise = thresholds.noise
    x = np.asarray(tau, dtype=np.float64) - noise.mean
    if model_covariance is not None:
        cov = noise.covariance[None] + np.asarray(model_covariance, dtype=np.float64)
        return np.einsum("ki,ki->k", x, np.linalg.solve(cov, x[:, :, None])[:, :, 0])
    chol = np.linalg.cholesky(noise.covariance)
    y = np.linalg.solve(chol, x.T)
    return np.sum(y * y, axis=0)


def cusum_tail_peak(path: np.ndarray, k_ref: float, n: int, p_gauss: float = CUSUM_TAIL_P) -> float:
    """The largest ``|S|`` of a calibration window's CUSUM ``path (N,)`` where Gaussian innovations
    would exceed it with probability below ``p_gauss`` over the window's ``N`` samples, else NaN.

    With i.i.d. ``N(0, I_n)`` innovations the first passage over ``h`` is near geometric with the
    chain's ARL(h) (:func:`sensing.contact.change.mcusum_arl`), so ``P(max > h) = 1 - exp(-N / ARL(h))``:
    the peak counts as heavy-tailed where it exceeds ``h`` with ``ARL(h) = N / -log(1 - p_gauss)``.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.size == 0 or not np.all(np.isfinite(path)):
        return math.nan
    peak = float(path.max())
    arl = path.size / -math.log1p(-p_gauss)
    arl = 2.0 ** (math.ceil(4.0 * math.log2(max(arl, 2.0))) / 4.0)  # rounded up to 2^(1/4) steps (cached)
    return peak if peak > mcusum_threshold(int(n), float(k_ref), arl) else math.nan


def whitened_innovations(t: Any, tau: Any, noise: ResidualNoise) -> np.ndarray:
    """The CUSUM's input ``w (N, n)`` for a residual ``tau (N, n)`` [N m] at times ``t (N,)`` [s].

    ``e_k = x_k - sum_i phi_i x_{k-i}`` (``x = tau - mu``; the lags restart after a gap, as the
    online detector's do), ``w_k = L^-1 e_k / sqrt(s_e c)`` with ``c`` the estimation inflation
    (:func:`sensing.contact.change.innovation_inflation`); all NaN while that is not finite.
    """
    t = np.asarray(t, dtype=np.float64).ravel()
    x = np.asarray(tau, dtype=np.float64) - noise.mean
    n = noise.n_segments
    infl = innovation_inflation(n, noise.dof, noise.mean_count)
    if not math.isfinite(infl):
        return np.full(x.shape, np.nan)
    phi = noise.ar
    e = x.copy()
    for a, b in contiguous_pieces(t):
        for lag in range(1, phi.size + 1):
            if b - a > lag:
                e[a + lag:b] -= phi[lag - 1] * x[a:b - lag]
    chol = np.linalg.cholesky(noise.covariance)
    y = np.linalg.solve(chol, e.T).T
    return y / math.sqrt(noise.innovation_ratio * infl)


def false_alarm_rate(t: Any, tau: Any, thresholds: Thresholds) -> tuple[float, float]:
    """Alarms on a (free-motion) residual, with the thresholds as they are (no adaptation).

    Returns
    -------
    fraction : float
        Fraction of samples that would be active.
    per_s : float
        Onsets (inactive -> active transitions, an event's start) per second [1/s].
    """
    t = np.asarray(t, dtype=np.float64).ravel()
    r = np.asarray(tau, dtype=np.float64)
    if r.ndim != 2 or r.shape != (t.size, thresholds.n_segments):
        raise ShapeError(f"false_alarm_rate: tau must be (N={t.size}, {thresholds.n_segments}), got {r.shape}")
    if thresholds.method == "chi2":
        above = statistic(r, thresholds) >= thresholds.chi2_on
    else:
        above = np.any(np.abs(r - thresholds.offset) > thresholds.values, axis=1)
    onsets = int(np.count_nonzero(above[1:] & ~above[:-1]) + int(above[0]))
    dur = float(t[-1] - t[0]) if t.size > 1 else float("nan")
    return float(above.mean()), onsets / dur

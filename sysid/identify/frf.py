"""Frequency-domain identification: FRF estimates, coherence, modal parameters, the model's FRF.

Estimator
---------
:func:`estimate_frf` is the H1 estimator with Welch averaging.  Every record is cut into blocks
(a window, an overlap); for each block and frequency the discrete Fourier transforms ``U`` (inputs,
``m``) and ``Y`` (outputs, ``p``) give the cross-spectra, summed over every block of every record:
``G_uu = sum U U^H`` ``(m, m)``, ``G_yu = sum Y U^H`` ``(p, m)``, ``G_yy = sum |Y|^2``.  Then

* ``H = G_yu G_uu^-1`` (``H1``: unbiased under output noise; several inputs excited at once are
  separated as long as their commands are not coherent with one another at that frequency);
* the ordinary coherence ``|G_yu,ij|^2 / (G_uu,jj G_yy,ii)`` and the multiple coherence of each
  output, ``gamma_i^2 = (G_yu H^H)_ii / G_yy,ii``;
* the variance of each estimate from the residual (noise) power ``G_nn = (1 - gamma^2) G_yy``:
  ``Var H_ij = G_nn,i [G_uu^-1]_jj / (K - m_f) * K / K_eff`` (a linear regression over the ``K``
  blocks with ``m_f`` inputs at that frequency; ``K_eff`` corrects for the overlap of windowed
  blocks, Welch 1967).  For one input this is the textbook ``(1 - gamma^2) |H|^2 / (gamma^2 n)``.

At a frequency where an input carries (almost) no power, e.g. a line of a zippered multisine that
belongs to another actuator, that input's column is NaN there and the others are solved without
it.  Periodic excitation (:func:`multisine`) measured over whole periods with ``window="boxcar"``
has no leakage at all; random or swept excitation (:func:`chirp`) wants ``window="hann"``.

Modal fit
---------
:func:`fit_modes` finds the resonances (peaks of a mode indicator), and fits each in a band
around it by weighted least squares on every FRF at once: ``H_ij(s) = N_ij(s) / D(s)`` with one
shared ``D(s) = s^2 + 2 zeta w_n s + w_n^2`` and a real polynomial ``N_ij`` per FRF (it absorbs the
mode's residue, the other modes and the smooth actuator filter across the band).  The weights are
the inverse standard deviations above; the numerators are eliminated (variable projection), so the
search is over ``(f_n, zeta)`` only.  Intervals: from the Jacobian of all parameters at the
optimum, scaled up by the reduced chi-square when the model fits worse than the noise says.

Model
-----
:func:`linearised_frf` is the FRF of the planar PCC model about its static equilibrium under the
held commands ``u0``, from command to ``q``:
``H(s) = (M s^2 + D s + K_eff)^-1 dA/de diag(gain_j e^{-s tau_j} / (gamma_j s + 1)^2)`` with
``M = B(q0)``, ``K_eff = K + dG/dq - dA/dq`` at ``q0``; :func:`linearised_modes` its modes (the
eigenvalues of the state matrix).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError
from sysid.model.params import ArmParams
from sysid.model.planar import PlanarPCC

__all__ = [
    "FRFEstimate",
    "Mode",
    "ModalFit",
    "chirp",
    "equilibrium",
    "estimate_frf",
    "fit_modes",
    "linearised_frf",
    "linearised_modes",
    "mode_indicator",
    "mode_table",
    "multisine",
    "SIGMA_FLOOR",
    "welch_effective_averages",
]

Window = Literal["hann", "boxcar"]

SIGMA_FLOOR = 1e-3
"""Smallest standard deviation the modal fit gives an FRF value, relative to that FRF's largest value in the band."""


# ============================================================================ excitation signals
def multisine(
    period_s: float,
    rate_hz: float,
    f_min_hz: float,
    f_max_hz: float,
    *,
    n_inputs: int = 1,
    rms: float | Sequence[float] = 1.0,
    n_periods: int = 1,
    lead_in_s: float = 0.0,
    zipper: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Periodic random-phase multisine commands, one column per input.

    The lines are the multiples ``k / period_s`` [Hz] in ``[f_min_hz, f_max_hz]``, all with one
    amplitude and random phases.  With ``zipper`` and several inputs, input ``j`` gets every
    ``n_inputs``-th line starting at the ``j``-th, so that the inputs share no line and one record
    identifies every input's FRF (at its own lines); otherwise every input gets every line with its
    own phases (then separate records, or non-periodic excitation, are needed to tell them apart).

    Parameters
    ----------
    period_s : [s]
        Period; ``period_s * rate_hz`` must be a whole number of samples.
    rate_hz : [Hz]
        Command sampling rate.
    f_min_hz, f_max_hz : [Hz]
        Band of the lines, ``0 < f_min_hz <= f_max_hz < rate_hz / 2``.
    n_inputs
        Number of inputs (columns).
    rms : scalar or (n_inputs,) [command unit]
        RMS of each column.
    n_periods
        Periods after the lead-in.
    lead_in_s : [s]
        Extra signal before the first measured period (the end of a period, repeated), for the
        transient to decay; measure from ``t = lead_in_s`` on.
    zipper
        Give each input its own lines (see above).
    seed
        Seed of :func:`numpy.random.default_rng` for the phases.

    Returns
    -------
    t_u : (N_u,) [s]
        ``0, 1/rate_hz, ...``, up to but excluding ``lead_in_s + n_periods * period_s``.
    u : (N_u, n_inputs) [command unit]
    """
    rate, period = _positive("rate_hz", rate_hz, "Hz"), _positive("period_s", period_s, "s")
    n_per = period * rate
    if abs(n_per - round(n_per)) > 1e-6 * max(1.0, n_per):
        raise ParameterError(f"period_s: {period_s} s at {rate_hz} Hz is {n_per:.4f} samples; choose a period of "
                             "a whole number of samples")
    n_per = int(round(n_per))
    m = _count("n_inputs", n_inputs)
    n_rep = _count("n_periods", n_periods)
    if not 0 < f_min_hz <= f_max_hz < rate / 2:
        raise ParameterError(f"f_min_hz, f_max_hz: expected 0 < f_min <= f_max < {rate / 2:g} Hz (half the rate), "
                             f"got {f_min_hz}, {f_max_hz}")
    k = np.arange(int(math.ceil(f_min_hz * period - 1e-9)), int(math.floor(f_max_hz * period + 1e-9)) + 1)
    if k.size < (m if zipper else 1):
        raise ParameterError(f"f_min_hz..f_max_hz holds {k.size} lines of 1/{period:g} Hz; widen the band or "
                             "lengthen the period")
    lead = int(round(float(lead_in_s) * rate))
    if lead < 0:
        raise ParameterError(f"lead_in_s: expected >= 0 s, got {lead_in_s!r}")
    rms_v = np.broadcast_to(np.asarray(rms, dtype=np.float64), (m,))
    rng = np.random.default_rng(seed)
    u1 = np.zeros((n_per, m))
    for j in range(m):
        kj = k[j::m] if zipper else k
        spec = np.zeros(n_per // 2 + 1, dtype=np.complex128)
        spec[kj] = np.exp(2j * np.pi * rng.random(kj.size))
        col = np.fft.irfft(spec, n=n_per)
        u1[:, j] = col * rms_v[j] / np.sqrt(np.mean(col ** 2))
    reps = int(math.ceil(lead / n_per)) + n_rep
    u = np.tile(u1, (reps, 1))[reps * n_per - lead - n_rep * n_per:]
    return (np.arange(u.shape[0]) / rate), u


def chirp(
    duration_s: float,
    rate_hz: float,
    f0_hz: float,
    f1_hz: float,
    *,
    amplitude: float = 1.0,
    method: Literal["logarithmic", "linear"] = "logarithmic",
) -> tuple[np.ndarray, np.ndarray]:
    """A swept sine ``amplitude * sin(phase(t))`` from ``f0_hz`` to ``f1_hz`` over ``duration_s``.

    Parameters
    ----------
    duration_s : [s]
    rate_hz : [Hz]
        Sampling rate.
    f0_hz, f1_hz : [Hz]
        Start and end frequency, both in ``(0, rate_hz / 2)``.
    amplitude : [command unit]
    method
        ``"logarithmic"`` (equal time per octave) or ``"linear"``.

    Returns
    -------
    t_u : (N_u,) [s]
    u : (N_u, 1) [command unit]
    """
    from scipy.signal import chirp as sp_chirp

    rate, dur = _positive("rate_hz", rate_hz, "Hz"), _positive("duration_s", duration_s, "s")
    for name, f in (("f0_hz", f0_hz), ("f1_hz", f1_hz)):
        if not 0 < f < rate / 2:
            raise ParameterError(f"{name}: expected 0 < f < {rate / 2:g} Hz (half the rate), got {f!r}")
    if method not in ("logarithmic", "linear"):
        raise ParameterError(f"method: expected 'logarithmic' or 'linear', got {method!r}")
    t = np.arange(int(math.floor(dur * rate)) + 1) / rate
    u = float(amplitude) * sp_chirp(t, f0=f0_hz, t1=t[-1], f1=f1_hz, method=method, phi=-90.0)
    return t, u[:, None]


# ============================================================================ FRF estimate
@dataclass(frozen=True, eq=False)
class FRFEstimate:
    """FRFs from every input to every output, with coherence and variance.

    Attributes
    ----------
    f_hz : (F,) [Hz]
        Frequencies (DC left out).
    H : (F, p, m) complex [output unit per input unit]
        ``H[f, i, j]``: from input ``j`` to output ``i``; NaN where input ``j`` was not excited.
    coherence : (F, p, m)
        Ordinary coherence of input ``j`` and output ``i`` (NaN where not excited).
    multiple_coherence : (F, p)
        Share of output ``i``'s power explained by all excited inputs.
    variance : (F, p, m)
        ``E|H_hat - H|^2`` (both parts together), from the residual power; NaN where not estimable.
    n_blocks : int
        Blocks averaged (all records).
    n_effective : float
        Equivalent number of independent blocks (Welch's overlap correction).
    window, block_s, overlap, rate_hz
        The settings used.
    input_names, output_names : tuple of str
    """

    f_hz: np.ndarray
    H: np.ndarray
    coherence: np.ndarray
    multiple_coherence: np.ndarray
    variance: np.ndarray
    n_blocks: int
    n_effective: float
    window: str
    block_s: float
    overlap: float
    rate_hz: float
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``m``."""
        return int(self.H.shape[2])

    @property
    def n_outputs(self) -> int:
        """Number of outputs ``p``."""
        return int(self.H.shape[1])

    @property
    def std(self) -> np.ndarray:
        """``(F, p, m)`` standard deviation of each complex estimate (``sqrt(variance)``)."""
        return np.sqrt(self.variance)

    @property
    def excited(self) -> np.ndarray:
        """``(F, m)`` bool: whether each input's FRFs are estimated at each frequency."""
        return np.any(np.isfinite(self.H), axis=1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (complex values as ``re``/``im`` lists; NaN as None)."""
        return {
            "format": "softarm.frf", "format_version": 1,
            "f_hz": self.f_hz.tolist(), "shape": "[frequency][output][input]",
            "inputs": list(self.input_names), "outputs": list(self.output_names),
            "H_re": _nan_none(self.H.real), "H_im": _nan_none(self.H.imag),
            "H_std": _nan_none(self.std), "coherence": _nan_none(self.coherence),
            "multiple_coherence": _nan_none(self.multiple_coherence),
            "n_blocks": self.n_blocks, "n_effective": self.n_effective, "window": self.window,
            "block_s": self.block_s, "overlap": self.overlap, "rate_hz": self.rate_hz,
        }


def welch_effective_averages(window: np.ndarray, step: int, n_blocks: int) -> float:
    """Equivalent number of independent blocks of a Welch average (Welch 1967, eq. for overlap).

    ``K / (1 + 2 sum_{l=1}^{K-1} (1 - l/K) rho_l^2)`` with ``rho_l`` the window's overlap
    correlation at a shift of ``l * step`` samples (white noise assumed).

    Parameters
    ----------
    window : (L,)
        The window samples.
    step
        Samples between block starts.
    n_blocks
        Blocks ``K``.

    Returns
    -------
    float
        Between 1 and ``K``; ``K`` without overlap.
    """
    w = np.asarray(window, dtype=np.float64)
    if n_blocks <= 1:
        return float(max(n_blocks, 0))
    e = float(np.sum(w * w))
    tot = 0.0
    for lag in range(1, n_blocks):
        shift = lag * int(step)
        if shift >= w.size:
            break
        rho = float(np.sum(w[:-shift] * w[shift:])) / e
        tot += (1.0 - lag / n_blocks) * rho * rho
    return n_blocks / (1.0 + 2.0 * tot)


def _as_records(records: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    if isinstance(records, tuple) and len(records) == 2 and not isinstance(records[0], tuple):
        records = [records]
    out = []
    for k, rec in enumerate(records):
        try:
            u, y = rec
        except (TypeError, ValueError) as err:
            raise ShapeError(f"records[{k}]: expected a pair (u (N, m), y (N, p))") from err
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        u = u[:, None] if u.ndim == 1 else u
        y = y[:, None] if y.ndim == 1 else y
        if u.ndim != 2 or y.ndim != 2 or u.shape[0] != y.shape[0]:
            raise ShapeError(f"records[{k}]: u {u.shape} and y {y.shape} need the same number of samples "
                             "(time first: (N, m) and (N, p))")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise DataError(f"records[{k}]: u or y holds NaN or inf; fill or cut the gaps before the FRF")
        out.append((u, y))
    if not out:
        raise ParameterError("records: give at least one (u, y) record")
    shapes = {(u.shape[1], y.shape[1]) for u, y in out}
    if len(shapes) != 1:
        raise ShapeError(f"records: the records disagree on (inputs, outputs): {sorted(shapes)}")
    return out


def _window(kind: str, n: int) -> np.ndarray:
    if kind == "hann":
        return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)  # periodic Hann
    if kind == "boxcar":
        return np.ones(n)
    raise ParameterError(f"window: expected 'hann' or 'boxcar', got {kind!r}")


def estimate_frf(
    records: Any,
    rate_hz: float,
    *,
    block_s: float | None = None,
    window: Window = "hann",
    overlap: float | None = None,
    detrend: Literal["mean", "none"] = "mean",
    skip_s: float = 0.0,
    f_min_hz: float = 0.0,
    f_max_hz: float | None = None,
    excitation_floor: float = 1e-4,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
) -> FRFEstimate:
    """H1 FRF estimate with Welch averaging over the blocks of one or more records.

    Parameters
    ----------
    records
        One pair ``(u, y)`` or a sequence of them: ``u`` ``(N, m)`` inputs [command unit] and ``y``
        ``(N, p)`` outputs (e.g. ``q`` [rad]), uniformly sampled at ``rate_hz``, time first.
        Every block of every record is averaged (records of one actuator each combine into the
        multi-input estimate).
    rate_hz : [Hz]
        Sampling rate.
    block_s : [s]
        Block length (frequency resolution ``1 / block_s``); default: an eighth of the shortest
        record for ``"hann"``, the shortest record for ``"boxcar"``.  For a periodic excitation give
        its period (or a multiple) with ``window="boxcar"``.
    window
        ``"hann"`` (random or swept excitation) or ``"boxcar"`` (periodic excitation, whole periods).
    overlap
        Fraction of a block shared with the next, ``[0, 0.9]``; default 0.5 for ``"hann"``, 0 for
        ``"boxcar"``.
    detrend
        ``"mean"``: remove each block's mean (the operating point); ``"none"``.
    skip_s : [s]
        Leave out the start of every record (the transient before a periodic steady state).
    f_min_hz, f_max_hz : [Hz]
        Frequencies kept (default: all above DC, up to half the rate).
    excitation_floor
        An input counts as excited at a frequency where its power exceeds this fraction of its
        largest power over the kept frequencies.
    input_names, output_names
        Labels (default ``u0..``, ``y0..``).

    Returns
    -------
    FRFEstimate

    Raises
    ------
    DataError
        Records shorter than one block, NaN in the data.
    NotIdentifiableError
        No frequency where the excited inputs can be told apart (e.g. the same command on every
        actuator): excite them with independent signals, or one at a time.
    """
    recs = _as_records(records)
    rate = _positive("rate_hz", rate_hz, "Hz")
    m, p = recs[0][0].shape[1], recs[0][1].shape[1]
    skip = int(round(max(float(skip_s), 0.0) * rate))
    shortest = min(u.shape[0] for u, _ in recs) - skip
    if window not in ("hann", "boxcar"):
        raise ParameterError(f"window: expected 'hann' or 'boxcar', got {window!r}")
    if block_s is None:
        nb = shortest // 8 if window == "hann" else shortest
    else:
        nb = int(round(_positive("block_s", block_s, "s") * rate))
    if nb < 8 or nb > shortest:
        raise DataError(f"block of {nb} samples for records of {shortest} samples (after skip_s): the records must "
                        f"hold at least one block; shorten block_s or give longer records")
    ov = (0.5 if window == "hann" else 0.0) if overlap is None else float(overlap)
    if not 0.0 <= ov <= 0.9:
        raise ParameterError(f"overlap: expected a fraction in [0, 0.9], got {overlap!r}")
    if detrend not in ("mean", "none"):
        raise ParameterError(f"detrend: expected 'mean' or 'none', got {detrend!r}")
    step = max(1, nb - int(round(ov * nb)))
    w = _window(window, nb)
    f_all = np.fft.rfftfreq(nb, 1.0 / rate)
    f_hi = rate / 2 if f_max_hz is None else float(f_max_hz)
    keep = (f_all > 0) & (f_all >= float(f_min_hz)) & (f_all <= f_hi + 1e-12)
    if not keep.any():
        raise ParameterError(f"f_min_hz, f_max_hz: no frequency of the 1/{nb / rate:g} Hz grid in "
                             f"[{f_min_hz}, {f_hi}] Hz")
    f = f_all[keep]
    nf = f.size
    guu = np.zeros((nf, m, m), dtype=np.complex128)
    gyu = np.zeros((nf, p, m), dtype=np.complex128)
    gyy = np.zeros((nf, p))
    n_blocks, n_eff = 0, 0.0
    for u, y in recs:
        u, y = u[skip:], y[skip:]
        starts = np.arange(0, u.shape[0] - nb + 1, step)
        for s0 in starts:
            ub, yb = u[s0:s0 + nb], y[s0:s0 + nb]
            if detrend == "mean":
                ub, yb = ub - ub.mean(axis=0), yb - yb.mean(axis=0)
            uf = np.fft.rfft(ub * w[:, None], axis=0)[keep]
            yf = np.fft.rfft(yb * w[:, None], axis=0)[keep]
            guu += uf[:, :, None] * np.conj(uf[:, None, :])
            gyu += yf[:, :, None] * np.conj(uf[:, None, :])
            gyy += np.abs(yf) ** 2
        n_blocks += starts.size
        n_eff += welch_effective_averages(w, step, starts.size)
    h, coh, mcoh, var = _solve_h1(guu, gyu, gyy, n_blocks, n_eff, excitation_floor)
    if not np.any(np.isfinite(h)):
        raise NotIdentifiableError(
            "no frequency where the inputs can be told apart: their commands are the same (or coherent) at "
            "every excited frequency; excite the actuators with independent signals or one at a time")
    return FRFEstimate(
        f_hz=f, H=h, coherence=coh, multiple_coherence=mcoh, variance=var, n_blocks=int(n_blocks),
        n_effective=float(n_eff), window=window, block_s=nb / rate, overlap=ov, rate_hz=rate,
        input_names=tuple(input_names) if input_names is not None else tuple(f"u{j}" for j in range(m)),
        output_names=tuple(output_names) if output_names is not None else tuple(f"y{i}" for i in range(p)))


def _solve_h1(guu: np.ndarray, gyu: np.ndarray, gyy: np.ndarray, k: int, k_eff: float,
              floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """H1, coherences and variances from the summed spectra, frequency by frequency (grouped by
    which inputs are excited)."""
    nf, p, m = gyu.shape
    puu = np.real(np.einsum("fjj->fj", guu))
    peak = np.max(puu, axis=0)
    excited = puu > float(floor) * np.where(peak > 0, peak, np.inf)
    h = np.full((nf, p, m), np.nan + 0j)
    var = np.full((nf, p, m), np.nan)
    mcoh = np.full((nf, p), np.nan)
    patterns = {tuple(row) for row in excited}
    for pat in patterns:
        cols = np.flatnonzero(pat)
        if cols.size == 0:
            continue
        fi = np.flatnonzero(np.all(excited == np.asarray(pat), axis=1))
        g = guu[np.ix_(fi, cols, cols)]
        scale = np.sqrt(puu[np.ix_(fi, cols)])
        corr = g / (scale[:, :, None] * scale[:, None, :])
        lam_min = np.linalg.eigvalsh(corr)[:, 0]
        ok = lam_min > 1e-8  # inputs told apart at this frequency
        if cols.size > k:
            ok[:] = False  # fewer blocks than inputs: G_uu is singular
        fi, g = fi[ok], g[ok]
        if fi.size == 0:
            continue
        b = gyu[np.ix_(fi, np.arange(p), cols)]
        hs = np.swapaxes(np.linalg.solve(np.swapaxes(g, 1, 2), np.swapaxes(b, 1, 2)), 1, 2)  # H G = G_yu
        explained = np.real(np.einsum("fij,fij->fi", b, np.conj(hs)))
        total = gyy[fi]
        gnn = np.clip(total - explained, 0.0, None)
        ginv_diag = np.real(np.einsum("fjj->fj", np.linalg.inv(g)))
        dof = max(k - cols.size, 1)
        v = (gnn / dof)[:, :, None] * ginv_diag[:, None, :] * (k / max(k_eff, 1e-12))
        h[np.ix_(fi, np.arange(p), cols)] = hs
        var[np.ix_(fi, np.arange(p), cols)] = v
        mcoh[fi] = np.where(total > 0, explained / np.where(total > 0, total, 1.0), np.nan)
    denom = puu[:, None, :] * gyy[:, :, None]
    coh = np.where(denom > 0, np.abs(gyu) ** 2 / np.where(denom > 0, denom, 1.0), np.nan)
    coh = np.where(np.isfinite(h), coh, np.nan)
    return h, coh, mcoh, var


# ============================================================================ modal fit
@dataclass(frozen=True)
class Mode:
    """One fitted resonance.

    Attributes
    ----------
    f_hz : [Hz]
        Undamped natural frequency ``w_n / (2 pi)`` (the modulus of the pole over ``2 pi``).
    zeta
        Damping ratio ``-Re(pole) / |pole|``.
    f_std_hz, zeta_std
        Standard errors (scaled by the reduced chi-square where it exceeds 1).
    f_interval_hz, zeta_interval : (lo, hi)
        Intervals at :attr:`ModalFit.level`.
    band_hz : (lo, hi)
        Frequencies fitted.
    n_points
        Complex FRF values fitted (all FRFs together).
    chi2_reduced
        Weighted residual sum of squares per degree of freedom (about 1 when the local model fits
        as well as the noise allows).
    """

    f_hz: float
    zeta: float
    f_std_hz: float
    zeta_std: float
    f_interval_hz: tuple[float, float]
    zeta_interval: tuple[float, float]
    band_hz: tuple[float, float]
    n_points: int
    chi2_reduced: float

    @property
    def damped_f_hz(self) -> float:
        """Damped natural frequency ``f_n sqrt(1 - zeta^2)`` [Hz]."""
        return self.f_hz * math.sqrt(max(1.0 - self.zeta ** 2, 0.0))

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping (TOML/JSON)."""
        return {"f_hz": self.f_hz, "zeta": self.zeta, "f_std_hz": self.f_std_hz, "zeta_std": self.zeta_std,
                "f_interval_hz": list(self.f_interval_hz), "zeta_interval": list(self.zeta_interval),
                "damped_f_hz": self.damped_f_hz, "band_hz": list(self.band_hz), "n_points": self.n_points,
                "chi2_reduced": self.chi2_reduced}


@dataclass(frozen=True)
class ModalFit:
    """The modes :func:`fit_modes` found, lowest frequency first.

    Attributes
    ----------
    modes : tuple of Mode
    level
        Level of the intervals (0.95).
    residual_degree
        Degree of each FRF's local residual polynomial.
    notes : tuple of str
        Remarks (a mode at a band edge, a poor fit).
    """

    modes: tuple[Mode, ...]
    level: float = 0.95
    residual_degree: int = 1
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping (TOML/JSON)."""
        return {"level": self.level, "residual_degree": self.residual_degree,
                "modes": [md.to_dict() for md in self.modes], "notes": list(self.notes)}


def mode_indicator(frf: FRFEstimate) -> np.ndarray:
    """``(F,)`` mean over the estimated FRFs of ``log10(|H| / median |H|)`` (NaN where none).

    Each FRF is scaled by its own median, so that inputs excited at alternate lines (a zippered
    multisine) and outputs of different size count alike; resonances are its peaks.
    """
    mag = np.abs(frf.H)
    med = np.nanmedian(np.where(mag > 0, mag, np.nan), axis=0)
    rel = np.log10(np.where(mag > 0, mag, np.nan) / med[None])
    with np.errstate(invalid="ignore"):
        cnt = np.sum(np.isfinite(rel), axis=(1, 2))
        out = np.nansum(rel, axis=(1, 2)) / np.where(cnt > 0, cnt, 1)
    return np.where(cnt > 0, out, np.nan)


def _peaks(frf: FRFEstimate, n_modes: int) -> list[float]:
    from scipy.signal import find_peaks

    ind = mode_indicator(frf)
    ok = np.isfinite(ind)
    f, v = frf.f_hz[ok], ind[ok]
    if f.size < 5:
        raise NotIdentifiableError(f"only {f.size} frequencies with an FRF estimate; a modal fit needs a band of "
                                   "lines around each resonance (longer blocks or a wider excitation band)")
    # a light running mean over 3 lines (alternate inputs at alternate lines make it jagged)
    vs = np.convolve(np.pad(v, 1, mode="edge"), np.ones(3) / 3.0, mode="valid")
    idx, props = find_peaks(vs, prominence=0.0)
    if idx.size == 0:
        raise NotIdentifiableError("no resonance peak in the FRFs' band; widen the excitation band around the mode, "
                                   "or give the band to fit (f_bands)")
    order = np.argsort(props["prominences"])[::-1][:n_modes]
    return sorted(float(f[idx[i]]) for i in order)


def fit_modes(
    frf: FRFEstimate,
    *,
    n_modes: int = 1,
    bands_hz: Sequence[tuple[float, float]] | None = None,
    residual_degree: int = 1,
    band_halfwidth: float = 6.0,
    min_coherence: float = 0.0,
    level: float = 0.95,
) -> ModalFit:
    """Natural frequencies and damping ratios, with intervals, from FRF estimates.

    Parameters
    ----------
    frf
        The estimate (all its FRFs share the poles).
    n_modes
        How many resonances to fit when ``bands_hz`` is not given: the most prominent peaks of
        :func:`mode_indicator`, fitted lowest first.
    bands_hz : sequence of (lo, hi) [Hz], optional
        One band per mode, instead of finding them.
    residual_degree
        Degree of each FRF's complex residual polynomial in ``s`` across the band (1: a constant
        and a slope, for the other modes and the actuator filter).
    band_halfwidth
        After a first fit on a wide band (a quarter of the frequency either side, or half-way to the
        next peak), the band is narrowed to ``f_n (1 +- band_halfwidth zeta)`` (at least 4 frequency
        lines either side): the part of the FRF the mode shapes.
    min_coherence
        FRF values with a lower ordinary coherence are left out.
    level
        Interval level (normal quantiles), in ``(0, 1)``.

    Returns
    -------
    ModalFit

    Raises
    ------
    NotIdentifiableError
        Too few FRF values in a band, no peak.
    """
    from scipy.stats import norm

    n_modes = _count("n_modes", n_modes)
    deg = int(residual_degree)
    if deg < 0 or deg > 3:
        raise ParameterError(f"residual_degree: expected 0..3, got {residual_degree!r}")
    if not 0 < level < 1:
        raise ParameterError(f"level: expected a probability in (0, 1), got {level!r}")
    z = float(norm.ppf(0.5 + level / 2))
    df = float(np.median(np.diff(frf.f_hz))) if frf.f_hz.size > 1 else 1.0
    notes: list[str] = []
    if bands_hz is not None:
        bands = [(float(a), float(b)) for a, b in bands_hz]
        for a, b in bands:
            if not 0 <= a < b:
                raise ParameterError(f"bands_hz: expected (lo, hi) with 0 <= lo < hi [Hz], got ({a}, {b})")
        guesses = [None] * len(bands)
    else:
        peaks = _peaks(frf, n_modes)
        bands, guesses = [], []
        for i, fp in enumerate(peaks):
            lo = 0.75 * fp if i == 0 else max(0.75 * fp, 0.5 * (peaks[i - 1] + fp))
            hi = 1.25 * fp if i == len(peaks) - 1 else min(1.25 * fp, 0.5 * (peaks[i + 1] + fp))
            bands.append((lo, hi))
            guesses.append(fp)
    modes = []
    for (lo, hi), guess in zip(bands, guesses):
        fn, zeta, _ = _fit_band(frf, lo, hi, deg, guess, min_coherence)
        if bands_hz is None:  # narrow the band to what the mode shapes
            half = max(band_halfwidth * zeta * fn, 4.0 * df)
            lo2, hi2 = max(lo, fn - half), min(hi, fn + half)
            if _n_values(frf, lo2, hi2, min_coherence) >= 2 * (deg + 1) + 3:
                lo, hi = lo2, hi2
                fn, zeta, _ = _fit_band(frf, lo, hi, deg, fn, min_coherence, zeta)
        fn, zeta, cov, n_pts, chi2 = _fit_band(frf, lo, hi, deg, fn, min_coherence, zeta, covariance=True)
        sf, sz = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
        if not lo < fn < hi or fn - 2 * sf < lo or fn + 2 * sf > hi:
            notes.append(f"mode at {fn:.4g} Hz: at the edge of its band {lo:.4g}-{hi:.4g} Hz; give bands_hz around it")
        if chi2 > 4.0:
            notes.append(f"mode at {fn:.4g} Hz: the local model fits {chi2:.3g}x worse than the noise (reduced "
                         "chi-square); its intervals are widened by that")
        modes.append(Mode(f_hz=fn, zeta=zeta, f_std_hz=sf, zeta_std=sz,
                          f_interval_hz=(fn - z * sf, fn + z * sf),
                          zeta_interval=(max(zeta - z * sz, 0.0), zeta + z * sz),
                          band_hz=(lo, hi), n_points=n_pts, chi2_reduced=chi2))
    modes.sort(key=lambda md: md.f_hz)
    return ModalFit(modes=tuple(modes), level=float(level), residual_degree=deg, notes=tuple(notes))


def _band_data(frf: FRFEstimate, lo: float, hi: float, min_coh: float
               ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per FRF ``(w [rad/s], H, sigma per real component)`` of its usable values in ``[lo, hi]``."""
    sel = (frf.f_hz >= lo) & (frf.f_hz <= hi)
    out = []
    w_all = 2 * np.pi * frf.f_hz[sel]
    for i in range(frf.n_outputs):
        for j in range(frf.n_inputs):
            h = frf.H[sel, i, j]
            v = frf.variance[sel, i, j]
            c = frf.coherence[sel, i, j]
            ok = np.isfinite(h) & np.isfinite(v) & (np.nan_to_num(c, nan=0.0) >= min_coh)
            if ok.sum() < 1:
                continue
            hmax = float(np.max(np.abs(h[ok])))
            if hmax == 0:
                continue
            # a floor on sigma: 0.1 % of the FRF's largest value in the band.  Without it, (nearly)
            # noise-free data would weight each value by the inverse of a vanishing, meaningless variance.
            sig = np.sqrt(np.maximum(v[ok] / 2.0, (SIGMA_FLOOR * hmax) ** 2))
            out.append((w_all[ok], h[ok], sig))
    return out


def _n_values(frf: FRFEstimate, lo: float, hi: float, min_coh: float) -> int:
    return sum(d[0].size for d in _band_data(frf, lo, hi, min_coh))


def _design(w: np.ndarray, wc: float, fn: float, zeta: float, deg: int) -> np.ndarray:
    """``(len(w), 2 (deg + 2))`` real design of the local model (scaled ``s = j w / wc``).

    Complex columns ``1 / (s - lambda)`` and ``(s - j)^k``, ``k = 0..deg`` (the residual of the other
    modes and of the smooth actuator filter across the band), each with a complex coefficient
    ``a + i b``: rows ``[Re; Im]``, columns ``[a..., b...]``.
    """
    s = 1j * w / wc
    wn = 2 * np.pi * fn / wc
    lam = wn * (-zeta + 1j * math.sqrt(max(1.0 - zeta * zeta, 0.0)))
    cols = np.concatenate(((1.0 / (s - lam))[:, None], (s - 1j)[:, None] ** np.arange(deg + 1)[None, :]), axis=1)
    return np.block([[cols.real, -cols.imag], [cols.imag, cols.real]])


def _residuals(theta: np.ndarray, data: list[tuple[np.ndarray, np.ndarray, np.ndarray]], wc: float, deg: int,
               coefs: list[np.ndarray] | None = None) -> np.ndarray:
    fn, zeta = float(theta[0]), float(theta[1])
    res = []
    for k, (w, h, sig) in enumerate(data):
        sig2 = np.concatenate((sig, sig))
        ar = _design(w, wc, fn, zeta, deg) / sig2[:, None]
        br = np.concatenate((h.real, h.imag)) / sig2
        c = np.linalg.lstsq(ar, br, rcond=None)[0] if coefs is None else coefs[k]
        res.append(br - ar @ c)
    return np.concatenate(res)


def _coefs(theta: np.ndarray, data: list[tuple[np.ndarray, np.ndarray, np.ndarray]], wc: float, deg: int
           ) -> list[np.ndarray]:
    out = []
    for w, h, sig in data:
        sig2 = np.concatenate((sig, sig))
        ar = _design(w, wc, float(theta[0]), float(theta[1]), deg) / sig2[:, None]
        out.append(np.linalg.lstsq(ar, np.concatenate((h.real, h.imag)) / sig2, rcond=None)[0])
    return out


def _fit_band(frf: FRFEstimate, lo: float, hi: float, deg: int, f_guess: float | None, min_coh: float,
              zeta_guess: float | None = None, covariance: bool = False) -> Any:
    """Fit one mode in ``[lo, hi]``: ``(f_n, zeta, chi2)`` or, with ``covariance``,
    ``(f_n, zeta, cov (2, 2), n_points, chi2_reduced)``."""
    from scipy.optimize import least_squares

    data = _band_data(frf, lo, hi, min_coh)
    n_pts = sum(d[0].size for d in data)
    n_par = 2 + len(data) * 2 * (deg + 2)
    if 2 * n_pts <= n_par:
        raise NotIdentifiableError(
            f"band {lo:.4g}-{hi:.4g} Hz: {n_pts} FRF values for {n_par} parameters; use longer blocks (finer "
            "frequency lines), a wider band or a lower residual degree")
    wc = 2 * np.pi * 0.5 * (lo + hi)
    f0 = float(f_guess) if f_guess is not None else 0.5 * (lo + hi)
    if zeta_guess is None:  # a coarse grid over zeta first: the cost is far from convex in it
        grid = np.geomspace(0.003, 0.6, 25)
        costs = [float(np.sum(_residuals(np.array([f0, zg]), data, wc, deg) ** 2)) for zg in grid]
        z0 = float(grid[int(np.argmin(costs))])
    else:
        z0 = float(min(max(zeta_guess, 2e-4), 0.95))
    sol = least_squares(_residuals, x0=np.array([min(max(f0, lo * 1.0001), hi * 0.9999), z0]),
                        bounds=([lo, 1e-4], [hi, 0.99]), args=(data, wc, deg), x_scale=np.array([0.01 * f0, z0]),
                        method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    fn, zeta = float(sol.x[0]), float(sol.x[1])
    rss = float(np.sum(sol.fun ** 2))
    dof = max(2 * n_pts - n_par, 1)
    chi2 = rss / dof
    if not covariance:
        return fn, zeta, chi2
    coefs = _coefs(sol.x, data, wc, deg)
    # full Jacobian: d r / d(f_n, zeta) with the numerators held (central differences), and d r / d c
    cols = []
    for k, hstep in enumerate((1e-6 * fn, 1e-6 * max(zeta, 1e-3))):
        dx = np.zeros(2)
        dx[k] = hstep
        cols.append((_residuals(sol.x + dx, data, wc, deg, coefs) - _residuals(sol.x - dx, data, wc, deg, coefs))
                    / (2 * hstep))
    j_theta = np.stack(cols, axis=1)
    blocks = []
    for w, _, sig in data:
        blocks.append(-_design(w, wc, fn, zeta, deg) / np.concatenate((sig, sig))[:, None])
    from scipy.linalg import block_diag

    jac = np.hstack((j_theta, block_diag(*blocks)))
    info = jac.T @ jac
    try:
        cov_full = np.linalg.solve(info, np.eye(info.shape[0])[:, :2])
    except np.linalg.LinAlgError as err:
        raise NotIdentifiableError(f"band {lo:.4g}-{hi:.4g} Hz: the mode's parameters are not determined "
                                   "(singular information matrix); use a wider band or more lines") from err
    cov = cov_full[:2, :2] * max(1.0, chi2)
    return fn, zeta, cov, n_pts, chi2


# ============================================================================ the model's FRF
def equilibrium(params: ArmParams, u0: Any = None, *, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
    """Static equilibrium ``K q + G(q) = A(q, gain * u0)`` [rad] by Newton's method from ``q = 0``.

    Parameters
    ----------
    params
        The arm.
    u0 : (m,) [command unit], optional
        Held commands (zeros when omitted).
    tol, max_iter
        Convergence on ``|dq|`` [rad] and the iteration limit.

    Returns
    -------
    (n,) [rad]

    Raises
    ------
    DataError
        No convergence (an arm that cannot hold itself up under these commands).
    """
    model = PlanarPCC(params)
    e0 = params.actuation.gain * _commands0(params, u0)
    k = np.asarray(params.stiffness)
    q = np.zeros(params.n_segments)
    for _ in range(int(max_iter)):
        r = k * q + model.gravity(q) - model.actuation(q, e0)
        da_dq, _ = model.actuation_jacobians(q, e0)
        jac = np.diag(k) + model.gravity_jacobian(q) - da_dq
        dq = np.linalg.solve(jac, -r)
        q = q + dq
        if float(np.max(np.abs(dq))) < tol:
            return q
    raise DataError(f"no static equilibrium found for the commands {np.round(e0 / params.actuation.gain, 6).tolist()}"
                    "; check the arm's stiffness and gravity (it may not hold itself up)")


def _commands0(params: ArmParams, u0: Any) -> np.ndarray:
    m = params.n_actuators
    if u0 is None:
        return np.zeros(m)
    u = np.asarray(u0, dtype=np.float64)
    if u.shape != (m,) or not np.all(np.isfinite(u)):
        raise ShapeError(f"u0: expected {m} finite held commands (one per actuator), got shape {u.shape}")
    return u


def _second_order(params: ArmParams, u0: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M, D, K_eff`` ``(n, n)`` and ``dA/de`` ``(n, m)`` at the equilibrium under ``u0``."""
    model = PlanarPCC(params)
    q0 = equilibrium(params, u0)
    e0 = params.actuation.gain * _commands0(params, u0)
    da_dq, da_de = model.actuation_jacobians(q0, e0)
    k_eff = params.K() + model.gravity_jacobian(q0) - da_dq
    return model.inertia(q0), params.D(), k_eff, da_de


def linearised_frf(params: ArmParams, f_hz: Any, u0: Any = None, *, hold_s: float = 0.0) -> np.ndarray:
    """FRF of the linearised PCC model from each command to each ``q`` at the frequencies ``f_hz``.

    ``H(j w) = (-w^2 M + j w D + K_eff)^-1 dA/de diag(gain_j e^{-j w tau_j} / (j w gamma_j + 1)^2)``
    about the static equilibrium under the held commands ``u0`` (see the module notes).

    Parameters
    ----------
    params
        The arm (a fitted params.toml, or the truth).
    f_hz : (F,) [Hz]
        Frequencies.
    u0 : (m,) [command unit], optional
        Commands held at the operating point (zeros when omitted).
    hold_s : [s]
        Period of the commands' zero-order hold (the controller's clock), 0 for none: multiplies by
        ``(1 - e^{-s T}) / (s T)``, as an FRF from the command samples sees it.

    Returns
    -------
    (F, n, m) complex [rad per command unit]
    """
    f = np.atleast_1d(np.asarray(f_hz, dtype=np.float64))
    if f.ndim != 1 or not np.all(np.isfinite(f)):
        raise ShapeError(f"f_hz: expected a finite vector of frequencies [Hz], got shape {f.shape}")
    mass, damp, k_eff, da_de = _second_order(params, u0)
    act = params.actuation
    s = 2j * np.pi * f
    dyn = s[:, None, None] ** 2 * mass + s[:, None, None] * damp + k_eff  # (F, n, n)
    g = np.linalg.solve(dyn, np.broadcast_to(da_de.astype(np.complex128), (f.size,) + da_de.shape))
    filt = act.gain[None, :] * np.exp(-s[:, None] * act.dead_time[None, :]) / (act.gamma[None, :] * s[:, None] + 1) ** 2
    hold = float(hold_s)
    if not math.isfinite(hold) or hold < 0:
        raise ParameterError(f"hold_s: expected a hold period >= 0 [s], got {hold_s!r}")
    if hold > 0:
        st = s * hold
        filt = filt * np.where(np.abs(st) > 0, (1 - np.exp(-st)) / np.where(np.abs(st) > 0, st, 1.0), 1.0)[:, None]
    return g * filt[:, None, :]


def linearised_modes(params: ArmParams, u0: Any = None) -> list[dict[str, float]]:
    """The oscillatory modes of the linearised arm (actuator filters excluded), lowest first.

    Parameters
    ----------
    params
        The arm.
    u0 : (m,) [command unit], optional
        Held commands of the operating point.

    Returns
    -------
    list of dict
        ``{"f_hz": |lambda| / (2 pi), "zeta": -Re(lambda) / |lambda|, "damped_f_hz": Im(lambda) / (2 pi)}``
        for every eigenvalue pair ``lambda`` of ``[[0, I], [-M^-1 K_eff, -M^-1 D]]`` with
        ``Im(lambda) > 0``.
    """
    mass, damp, k_eff, _ = _second_order(params, u0)
    n = mass.shape[0]
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -np.linalg.solve(mass, k_eff)
    a[n:, n:] = -np.linalg.solve(mass, damp)
    lam = np.linalg.eigvals(a)
    lam = lam[lam.imag > 1e-9 * np.maximum(np.abs(lam), 1.0)]
    lam = lam[np.argsort(np.abs(lam))]
    return [{"f_hz": float(abs(x) / (2 * np.pi)), "zeta": float(-x.real / abs(x)),
             "damped_f_hz": float(x.imag / (2 * np.pi))} for x in lam]


# ============================================================================ helpers
def _positive(name: str, value: Any, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}: expected a number > 0 [{unit}], got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ParameterError(f"{name}: expected a number > 0 [{unit}], got {value!r}")
    return v


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ParameterError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def _nan_none(a: np.ndarray) -> Any:
    arr = np.asarray(a, dtype=np.float64)
    return np.where(np.isfinite(arr), arr, None).tolist()


def mode_table(fit: ModalFit, truth: Sequence[Mapping[str, float]] | None = None) -> list[list[str]]:
    """Rows ``mode, f [Hz], interval, zeta, interval, [model f, model zeta]`` for reports."""
    rows = []
    for k, md in enumerate(fit.modes):
        row = [str(k + 1), f"{md.f_hz:.5g}", f"{md.f_interval_hz[0]:.5g} .. {md.f_interval_hz[1]:.5g}",
               f"{md.zeta:.4g}", f"{md.zeta_interval[0]:.4g} .. {md.zeta_interval[1]:.4g}", f"{md.chi2_reduced:.3g}"]
        if truth is not None:
            near = min(truth, key=lambda t: abs(t["f_hz"] - md.f_hz)) if truth else None
            row += ([f"{near['f_hz']:.5g}", f"{near['zeta']:.4g}"] if near is not None else ["-", "-"])
        rows.append(row)
    return rows

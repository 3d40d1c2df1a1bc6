"""Per-session calibration of soft sensors: every session's raw channels into one training channel space.

Soft sensors are remounted and re-zeroed between lab sessions: each channel's offset, gain (and
its sign) change.  A model trained on the raw values of a few sessions then reads a new session
wrongly.  Here every channel ``j`` of every session gets a per-channel **affine** map into a
shared *training channel space*,

    z_j = (x_j - offset_j) / gain_j,

where the space is defined by what each channel reads as a function of the targets: a
:class:`ChannelReference` ``h_j(y)`` (a polynomial of degree 2 in the standardised targets,
fitted on all training sessions together), so that ``x_j ≈ gain_j h_j(y) + offset_j`` in every
session.  The maps are fitted by least squares of each raw channel on ``h_j`` of the mocap
targets (:func:`fit_channel_map`): two numbers per channel, in closed form, with the sign
included and no local minimum; the same fit serves the training sessions and a new session's
calibration stretch, so both see the same map.  The model then learns on ``z``.

Why affine and not monotone: a short stretch (<= 10 s) pins down two numbers per channel well,
not a curve; the sensor's own nonlinearity is left to the model, which sees it vary between the
training sessions.  Why a regression of the channel on the targets and not a fit through the
model: it is closed form, does not depend on the model kind (ridge, MLP or temporal share the
map), and regressing the channel (not the targets) keeps the mocap noise and the sensor's lag out
of the gain estimate's bias.

The training space is found by alternating least squares (:func:`fit_reference`): a linear ``h``
that the channels of all sessions follow best, the maps of every session against ``h``, ``h`` again
from all sessions mapped, normalised to zero mean and unit variance over the training sessions.

A new session is calibrated from

* a stretch with mocap (:func:`fit_channel_map`; from a recording:
  :func:`sensing.sensors.session_maps.calibration_from_recording`): offsets and gains, signs
  included;
* a straight pose held still, without mocap (:func:`rest_channel_map`): only the **offsets**;
  the gains are the training sessions' median ones (:func:`default_map`), so a gain that changed
  (or a reversed sign) stays wrong: :mod:`sensing.sensors.shift` names such channels.

:func:`calibrate_dataset` turns a :class:`~sensing.sensors.dataset.SensorDataset` of raw
sessions into one in the training channel space and returns the :class:`SessionCalibration` that
the model card keeps; :func:`calibrate_inputs` applies a session's map before a model runs.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sensing.sensors.clock import delayed_rows, map_delays
from sensing.sensors.dataset import Block, SensorDataset
from sensing.sensors.lag_inverse import LagInverse, fit_lag_inverse, median_lag_inverse
from sensing.sensors.shift import (
    ChannelConsistency,
    ShiftCheck,
    check_shift,
    consistency_reference,
    monomials,
)
from sysid.errors import DataError, FileFormatError, NotIdentifiableError, ParameterError, ShapeError

__all__ = [
    "ChannelReference",
    "ChannelMap",
    "SessionCalibration",
    "fit_reference",
    "fit_channel_map",
    "rest_channel_map",
    "default_map",
    "calibrate_dataset",
    "session_calibration_of",
    "calibrate_inputs",
    "segment_groups",
    "CALIBRATION_S",
    "AUGMENT_DEFAULTS",
    "CALIBRATION_FORMAT",
    "split_calibration",
    "contiguous_runs",
    "map_blocks",
]

CALIBRATION_S = 10.0
"""Default length of a held-out session's calibration stretch with mocap [s]."""

AUGMENT_DEFAULTS: dict[str, float] = {"augment_gain": 0.07, "augment_offset": 0.05, "augment_drift": 0.05}
"""Training augmentation of the calibrated channels (standard deviations): a random gain error
[1], offset [training std] and linear drift over a training crop [training std].  They are the
errors a 10-s calibration leaves: on the synthetic sessions (``benchmarks/sensor_sessions.py``,
training sessions calibrated on their first 10 s against their whole-session maps) gains are off
by 5-6 % rms (up to 19 %) and offsets by 0.04-0.05 std rms (up to 0.1), mostly because a short
stretch sees only part of a sensor's nonlinear range."""

CALIBRATION_FORMAT = "softarm.sensor-calibration"

MIN_CORRELATION = 0.5
"""A channel whose raw values correlate less than this with its expected reading on the stretch
is refused: a loose or broken sensor, or another channel order."""

MIN_EXCITATION = 0.1
"""A stretch must move each channel's expected reading by at least this [training std]."""

MAX_REST_MOTION = 0.1
"""A rest stretch may not spread a channel over more than this [training std]."""


# ============================================================================ reference
@dataclass(frozen=True, eq=False)
class ChannelReference:
    """What each channel reads in the training channel space, as a function of the targets.

    The channels and the targets split into ``groups`` equal, ordered groups (one per segment
    for configuration targets: its 4 sensors and its 3 coordinates); a channel's reading is a
    polynomial in its group's standardised targets only.  Polynomials in all targets at once
    (55 monomials for 3 segments) fit the few tens of poses of a session too closely and then
    extrapolate badly to the next session's poses.

    Attributes
    ----------
    fields
        ``C`` channel names.
    target_names
        ``T`` target names.
    y_mean, y_scale : (T,)
        Standardisation of the targets [target units].
    degree
        Degree of the polynomial.
    groups
        Number of groups ``G`` (``C`` and ``T`` divisible by it).
    coef : (F, C)
        Coefficients of the ``F`` monomials of the ``T/G`` targets of each channel's group
        (degree 0 first, in ``itertools.combinations_with_replacement`` order) [training channel
        units].
    """

    fields: tuple[str, ...]
    target_names: tuple[str, ...]
    y_mean: np.ndarray
    y_scale: np.ndarray
    degree: int
    groups: int
    coef: np.ndarray

    def __post_init__(self) -> None:
        C, T, G = len(self.fields), self.y_mean.size, int(self.groups)
        if G < 1 or C % G or T % G:
            raise ParameterError(f"groups={G}: {C} channels and {T} targets must both split into {G} equal groups; "
                                 "use groups=1")

    def _columns(self, g: int) -> tuple[slice, slice]:
        c, t = len(self.fields) // self.groups, self.y_mean.size // self.groups
        return slice(g * c, (g + 1) * c), slice(g * t, (g + 1) * t)

    def features(self, y: np.ndarray, group: int = 0, degree: int | None = None) -> np.ndarray:
        """``(N, F)`` monomials of one group's standardised targets (``y`` is ``(N, T)``)."""
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != self.y_mean.size:
            raise ShapeError(f"targets: expected (N, {self.y_mean.size}), got {y.shape}")
        _, tc = self._columns(group)
        u = ((y - self.y_mean) / self.y_scale)[:, tc]
        cols = [np.prod(u[:, list(m)], axis=1) if m else np.ones(u.shape[0]) for m in
                monomials(u.shape[1], self.degree if degree is None else degree)]
        return np.stack(cols, axis=1)

    def channels(self, y: np.ndarray) -> np.ndarray:
        """``(N, C)`` expected readings in the training channel space for targets ``y`` ``(N, T)``."""
        out = np.empty((np.shape(y)[0], len(self.fields)))
        for g in range(self.groups):
            cc, _ = self._columns(g)
            out[:, cc] = self.features(y, g) @ self.coef[:, cc]
        return out

    def fitted(self, y: np.ndarray, z: np.ndarray, degree: int | None = None) -> ChannelReference:
        """The reference refitted by least squares so that ``channels(y) ≈ z`` ``(N, C)``."""
        d = self.degree if degree is None else int(degree)
        F_full = len(monomials(self.y_mean.size // self.groups, self.degree))
        coef = np.zeros((F_full, len(self.fields)))
        for g in range(self.groups):
            cc, _ = self._columns(g)
            sol = _fit_coef(self.features(y, g, d), z[:, cc])
            coef[: sol.shape[0], cc] = sol  # a lower degree's monomials come first
        return replace(self, coef=coef)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"fields": list(self.fields), "target_names": list(self.target_names), "y_mean": self.y_mean.tolist(),
                "y_scale": self.y_scale.tolist(), "degree": int(self.degree), "groups": int(self.groups),
                "coef": self.coef.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ChannelReference:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(fields=tuple(d["fields"]), target_names=tuple(d["target_names"]),
                       y_mean=np.asarray(d["y_mean"], dtype=np.float64),
                       y_scale=np.asarray(d["y_scale"], dtype=np.float64), degree=int(d["degree"]),
                       groups=int(d.get("groups", 1)), coef=np.asarray(d["coef"], dtype=np.float64))
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"channel reference record is incomplete ({err}); train the model again") from err


def _fit_coef(F: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Least squares ``F coef ≈ Z`` with a tiny ridge (1e-8 per sample) against collinear monomials."""
    G = F.T @ F
    reg = 1e-8 * F.shape[0] * np.eye(G.shape[0])
    reg[0, 0] = 0.0
    return np.linalg.solve(G + reg, F.T @ Z)


# ============================================================================ maps
@dataclass(frozen=True, eq=False)
class ChannelMap:
    """A per-channel affine map of one session's raw values into the training channel space.

    ``z = (x - offset) / gain`` column by column, after the session's lag normalisation
    (``lag``: each channel's fitted relaxation undone, :mod:`sensing.sensors.lag_inverse`)
    where the model was trained with one.

    Attributes
    ----------
    fields
        ``C`` channel names.
    gain : (C,)
        [raw unit per training-space unit]; negative for a channel whose sign is reversed.
    offset : (C,)
        [raw unit].
    method
        ``"mocap"`` (stretch with mocap), ``"rest"`` (straight pose, offsets only),
        ``"training"`` (a training session's own map) or ``"default"`` (no calibration: the
        training sessions' median map).
    quality
        JSON-ready details: ``correlation`` per channel, ``n_samples``, ``duration_s``,
        ``source``, ...
    lag
        The session's :class:`~sensing.sensors.lag_inverse.LagInverse`, or ``None`` (no lag
        normalisation).
    """

    fields: tuple[str, ...]
    gain: np.ndarray
    offset: np.ndarray
    method: str
    quality: Mapping[str, Any] = field(default_factory=dict)
    lag: LagInverse | None = None

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``(N, C)`` raw values -> ``(N, C)`` training-space values (NaN stays NaN).

        With a ``lag``, ``x`` must be consecutive samples of one stream at the lag's rate (the
        lag normalisation is a filter in time, at rest at the first sample): map a whole
        recording, or contiguous blocks with :func:`map_blocks`.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.gain.size:
            raise ShapeError(f"calibration: the map has {self.gain.size} channels, the samples have shape {x.shape}; "
                             "use the calibration made for these sensors")
        return self.affine(self.lag.apply(x) if self.lag is not None else x)

    def affine(self, x: np.ndarray) -> np.ndarray:
        """The affine part alone: ``(x - offset) / gain`` of ``(N, C)`` (lag-normalised) values."""
        return (np.asarray(x, dtype=np.float64) - self.offset) / self.gain

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (also the calibration file, with ``format``)."""
        out = {"format": CALIBRATION_FORMAT, "fields": list(self.fields), "gain": self.gain.tolist(),
               "offset": self.offset.tolist(), "method": self.method, "quality": dict(self.quality)}
        if self.lag is not None:
            out["lag"] = self.lag.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ChannelMap:
        """Inverse of :meth:`to_dict`."""
        try:
            out = cls(fields=tuple(d["fields"]), gain=np.asarray(d["gain"], dtype=np.float64),
                      offset=np.asarray(d["offset"], dtype=np.float64), method=str(d["method"]),
                      quality=dict(d.get("quality", {})),
                      lag=None if d.get("lag") is None else LagInverse.from_dict(d["lag"]))
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"calibration record is incomplete ({err}); calibrate again") from err
        if out.gain.shape != out.offset.shape or out.gain.ndim != 1 or np.any(out.gain == 0) \
                or not np.all(np.isfinite(out.gain)) or not np.all(np.isfinite(out.offset)):
            raise DataError("calibration record: gains and offsets must be finite, non-zero gains, one per channel; "
                            "calibrate again")
        if out.lag is not None and out.lag.n_channels != out.gain.size:
            raise DataError(f"calibration record: its lag normalisation has {out.lag.n_channels} channels, the map "
                            f"{out.gain.size}; calibrate again")
        return out

    def hint(self) -> str:
        """What to do when channels mapped with this map disagree (for messages)."""
        if self.method == "default":
            return ("this session is not calibrated: calibrate it on a stretch with mocap (softarm estimate "
                    "--calibrate REC:T0:T1) or at least on a straight pose held still (--calibrate-rest T0:T1)")
        if self.method == "rest":
            return ("a straight pose gives the offsets only, so a changed gain or a reversed sign stays wrong: "
                    "calibrate on a stretch with mocap (--calibrate REC:T0:T1) for accurate estimates")
        return "the calibration does not fit this recording: calibrate again on this session, with mocap"

    def save(self, path: str | Path) -> Path:
        """Write the map as JSON (``softarm estimate --calibrate FILE.json`` reads it back)."""
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        return p

    @classmethod
    def load(cls, path: str | Path) -> ChannelMap:
        """Read a map written by :meth:`save`."""
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise FileFormatError(f"{p}: unreadable calibration file ({err}); calibrate again") from err
        if not isinstance(d, Mapping) or d.get("format") != CALIBRATION_FORMAT:
            raise FileFormatError(f"{p}: not a softarm sensor calibration (format {CALIBRATION_FORMAT!r} expected)")
        return cls.from_dict(d)


def _pooled(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    X = np.concatenate([np.asarray(a, dtype=np.float64) for a in xs])
    Y = np.concatenate([np.asarray(a, dtype=np.float64) for a in ys])
    if X.shape[0] != Y.shape[0]:
        raise ShapeError(f"calibration: {X.shape[0]} sensor samples but {Y.shape[0]} target samples")
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1)
    return X[ok], Y[ok]


def _as_blocks(a: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    return [a] if isinstance(a, np.ndarray) else list(a)


def fit_channel_map(reference: ChannelReference, x: np.ndarray | Sequence[np.ndarray],
                    y: np.ndarray | Sequence[np.ndarray], *, method: str = "mocap", rate_hz: float | None = None,
                    name: str = "calibration stretch") -> ChannelMap:
    """Least-squares offsets and gains of one session's channels against their expected readings.

    Each raw channel is regressed on ``h_j(y)``: ``x_j ≈ gain_j h_j(y) + offset_j``.

    Parameters
    ----------
    reference
        The training channel space.
    x : (N, C) or blocks
        Raw sensor values of the session [raw unit], aligned with ``y``.
    y : (N, T) or blocks
        Targets (mocap) at the same instants [target units]; rows with a NaN are left out.
    method
        Recorded in the map.
    rate_hz
        Sample rate [Hz], to record the stretch's duration.
    name
        For messages.

    Returns
    -------
    ChannelMap

    Raises
    ------
    NotIdentifiableError
        The stretch hardly moves some channel (its expected reading varies by less than
        :data:`MIN_EXCITATION` training std), or it has fewer than 50 complete samples.
    DataError
        A channel hardly follows its expected reading (correlation below
        :data:`MIN_CORRELATION`).
    """
    X, Y = _pooled(_as_blocks(x), _as_blocks(y))
    if X.shape[1] != len(reference.fields):
        raise ShapeError(f"{name}: {X.shape[1]} sensor channels, the model's training space has "
                         f"{len(reference.fields)}; use the sensor channels the model was trained on")
    if X.shape[0] < 50:
        raise NotIdentifiableError(f"{name}: {X.shape[0]} samples with both sensors and mocap; need at least 50 "
                                   "(a longer stretch)")
    H = reference.channels(Y)
    hc = H - H.mean(axis=0)
    xc = X - X.mean(axis=0)
    var_h = np.mean(hc * hc, axis=0)
    labels = reference.fields
    weak = np.flatnonzero(np.sqrt(var_h) < MIN_EXCITATION)
    if weak.size:
        raise NotIdentifiableError(
            f"{name}: the motion hardly moves channels {', '.join(labels[j] for j in weak)} (their expected reading "
            f"varies by {np.sqrt(var_h[weak]).max():.3f} training std, need {MIN_EXCITATION}); calibrate on a "
            "stretch that bends every segment in several directions")
    cov = np.mean(hc * xc, axis=0)
    gain = cov / var_h
    offset = X.mean(axis=0) - gain * H.mean(axis=0)
    var_x = np.mean(xc * xc, axis=0)
    corr = np.where(var_x > 0, cov / np.sqrt(var_h * np.maximum(var_x, 1e-300)), 0.0)
    bad = np.flatnonzero(np.abs(corr) < MIN_CORRELATION)
    if bad.size:
        raise DataError(
            f"{name}: channels {', '.join(labels[j] for j in bad)} hardly follow the mocap (correlation "
            f"{', '.join(f'{corr[j]:+.2f}' for j in bad)}, need |r| >= {MIN_CORRELATION}); check for a loose or "
            "broken sensor, the channel order, and that sensors and mocap are from the same session")
    resid = X - (gain * H + offset)
    quality = {"correlation": corr.tolist(), "residual_std": np.sqrt(np.mean(resid * resid, axis=0)).tolist(),
               "n_samples": int(X.shape[0])}
    if rate_hz:
        quality["duration_s"] = float(X.shape[0] / rate_hz)
    return ChannelMap(fields=tuple(labels), gain=gain, offset=offset, method=method, quality=quality)


def _normalise(reference: ChannelReference, maps: dict[str, ChannelMap], Z: np.ndarray) -> tuple[
        ChannelReference, dict[str, ChannelMap]]:
    """Shift and scale the space so that the pooled mapped channels ``Z`` have mean 0 and std 1."""
    m, s = Z.mean(axis=0), Z.std(axis=0)
    s = np.where(s > 0, s, 1.0)
    coef = reference.coef / s
    coef[0] -= m / s
    ref = replace(reference, coef=coef)
    out = {k: replace(v, gain=v.gain * s, offset=v.offset + v.gain * m) for k, v in maps.items()}
    return ref, out


def _linear_start(ref: ChannelReference, pooled: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> ChannelReference:
    """The starting space: each channel a linear function ``β_j · u`` of its group's standardised targets.

    ``β_j`` is the direction that the channel follows best in all sessions together: it maximises
    ``Σ_s cov(x_sj, β·u_s)² / var(x_sj)`` for unit pooled variance of ``β·u`` (a generalised
    eigenproblem, like a canonical correlation pooled over sessions), so a session that hardly
    moves in some direction counts little there; its sign follows the first session.
    """
    G = ref.groups
    T_g = ref.y_mean.size // G
    C_g = len(ref.fields) // G
    coef = np.zeros_like(ref.coef)
    first = next(iter(pooled))
    for g in range(G):
        tc = slice(g * T_g, (g + 1) * T_g)
        U_all = []
        M = np.zeros((C_g, T_g, T_g))
        cov_first = np.zeros((C_g, T_g))
        for k, (X, Y) in pooled.items():
            u = ((Y - ref.y_mean) / ref.y_scale)[:, tc]
            u = u - u.mean(axis=0)
            x = X[:, g * C_g:(g + 1) * C_g]
            x = x - x.mean(axis=0)
            var_x = np.mean(x * x, axis=0)
            if np.any(var_x <= 0):
                raise DataError(f"calibration: a sensor channel of training session {k} is constant; repair the sensor")
            c = (u.T @ x) / u.shape[0]  # (T_g, C_g)
            M += np.einsum("tc,sc->cts", c, c) / var_x[:, None, None]
            U_all.append(u)
            if k == first:
                cov_first = c.T
        U = np.concatenate(U_all)
        Su = U.T @ U / U.shape[0] + 1e-9 * np.eye(T_g)
        L = np.linalg.cholesky(Su)
        Li = np.linalg.inv(L)
        for j in range(C_g):
            w, V = np.linalg.eigh(Li @ M[j] @ Li.T)
            beta = Li.T @ V[:, -1]  # unit pooled variance: beta' Su beta = 1
            if float(cov_first[j] @ beta) < 0:
                beta = -beta
            col = g * C_g + j
            coef[1:1 + T_g, col] = beta  # the degree-1 monomials follow the constant
            coef[0, col] = 0.0
    return replace(ref, coef=coef)


def fit_reference(sessions: Mapping[str, tuple[Sequence[np.ndarray], Sequence[np.ndarray]]], *,
                  fields: Sequence[str], target_names: Sequence[str], degree: int = 2, groups: int = 1,
                  n_iter: int = 3, rate_hz: float | None = None) -> tuple[ChannelReference, dict[str, ChannelMap]]:
    """The training channel space and every training session's map into it (alternating least squares).

    Parameters
    ----------
    sessions
        Session name -> ``(x blocks (N_b, C) [raw unit], y blocks (N_b, T) [target units])``, aligned.
    fields, target_names
        ``C`` channel and ``T`` target names.
    degree
        Degree of :class:`ChannelReference`'s polynomial (2: gains, offsets and the quadratic
        term of a bending sensor).
    groups
        Channel/target groups of :class:`ChannelReference` (one per segment for the configuration).
    n_iter
        Rounds of alternation (the space hardly moves after the second), starting from the
        linear space that all sessions follow best (:func:`_linear_start`); the first session
        sets the signs.
    rate_hz
        Sample rate [Hz], recorded in the maps.

    Returns
    -------
    reference : ChannelReference
        Normalised: the mapped training channels have mean 0 and standard deviation 1.
    maps : dict
        Session name -> its :class:`ChannelMap` (``method="training"``).
    """
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or not 1 <= degree <= 3:
        raise ParameterError(f"degree: expected 1, 2 or 3, got {degree!r}")
    if not sessions:
        raise DataError("calibration: no training session to define the training channel space")
    pooled = {k: _pooled(list(xs), list(ys)) for k, (xs, ys) in sessions.items()}
    for k, (X, _) in pooled.items():
        if X.shape[0] < 50:
            raise DataError(f"calibration: training session {k} has {X.shape[0]} samples with sensors and targets; "
                            "need at least 50")
    Yall = np.concatenate([Y for _, Y in pooled.values()])
    y_mean, y_scale = Yall.mean(axis=0), Yall.std(axis=0)
    y_scale = np.where(y_scale > 0, y_scale, 1.0)
    G = int(groups)
    n_f = len(monomials(Yall.shape[1] // G, degree)) if G >= 1 and Yall.shape[1] % G == 0 else 1
    ref = ChannelReference(fields=tuple(fields), target_names=tuple(target_names), y_mean=y_mean, y_scale=y_scale,
                           degree=int(degree), groups=G, coef=np.zeros((n_f, len(fields))))
    ref = _linear_start(ref, pooled)
    maps: dict[str, ChannelMap] = {}
    Yp = np.concatenate([Y for _, Y in pooled.values()])
    for _ in range(max(1, int(n_iter))):
        maps = {k: fit_channel_map(ref, X, Y, method="training", rate_hz=rate_hz, name=f"training session {k}")
                for k, (X, Y) in pooled.items()}
        ref = ref.fitted(Yp, np.concatenate([maps[k].apply(X) for k, (X, _) in pooled.items()]))
    maps = {k: fit_channel_map(ref, X, Y, method="training", rate_hz=rate_hz, name=f"training session {k}")
            for k, (X, Y) in pooled.items()}
    Z = np.concatenate([maps[k].apply(X) for k, (X, _) in pooled.items()])
    return _normalise(ref, maps, Z)


def default_map(maps: Mapping[str, ChannelMap]) -> ChannelMap:
    """The map used without calibration: per channel the median gain and offset of the training sessions."""
    if not maps:
        raise DataError("calibration: no training maps to take a default from")
    first = next(iter(maps.values()))
    G = np.stack([m.gain for m in maps.values()])
    O = np.stack([m.offset for m in maps.values()])
    # a median of gains of both signs can sit near zero: keep the majority sign and the median magnitude
    sign = np.where(np.sum(np.sign(G), axis=0) >= 0, 1.0, -1.0)
    gain = sign * np.median(np.abs(G), axis=0)
    lags = [m.lag for m in maps.values() if m.lag is not None]
    return ChannelMap(fields=first.fields, gain=gain, offset=np.median(O, axis=0), method="default",
                      quality={"from_sessions": list(maps)},
                      lag=median_lag_inverse(lags) if len(lags) == len(maps) else None)


def rest_channel_map(reference: ChannelReference, x_rest: np.ndarray, prior: ChannelMap, *,
                     y_rest: np.ndarray | None = None, rate_hz: float | None = None,
                     name: str = "rest stretch") -> ChannelMap:
    """Offsets from a straight pose held still, without mocap; gains from ``prior``.

    Only the offsets can be recovered from a still pose: the gains (and their signs) are those
    of ``prior`` (the training sessions' median, :func:`default_map`), so a channel whose gain
    changed since training keeps that error.

    Parameters
    ----------
    reference
        The training channel space.
    x_rest : (N, C)
        Raw sensor values [raw unit] while the arm is held in the pose.
    prior
        Gains to use.
    y_rest : (T,), optional
        Targets of the pose [target units] (default all zero: the straight configuration).
    rate_hz
        Sample rate [Hz], to record the stretch's duration.
    name
        For messages.

    Returns
    -------
    ChannelMap
        ``method="rest"``.

    Raises
    ------
    DataError
        The arm is not still (a channel spreads over more than :data:`MAX_REST_MOTION` training
        std), or fewer than 20 samples.
    """
    X = np.asarray(x_rest, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != prior.gain.size:
        raise ShapeError(f"{name}: expected (N, {prior.gain.size}) sensor samples, got {X.shape}")
    X = X[np.all(np.isfinite(X), axis=1)]
    if X.shape[0] < 20:
        raise DataError(f"{name}: {X.shape[0]} complete sensor samples; hold the pose longer (a few seconds)")
    y0 = np.zeros(reference.y_mean.size) if y_rest is None else np.asarray(y_rest, dtype=np.float64)
    if y0.shape != reference.y_mean.shape:
        raise ShapeError(f"{name}: the pose needs {reference.y_mean.size} target values, got {y0.shape}")
    spread = (np.percentile(X, 99, axis=0) - np.percentile(X, 1, axis=0)) / np.abs(prior.gain)
    moving = np.flatnonzero(spread > MAX_REST_MOTION)
    if moving.size:
        raise DataError(
            f"{name}: channels {', '.join(reference.fields[j] for j in moving)} move during the rest stretch (spread "
            f"up to {spread[moving].max():.2f} training std, at most {MAX_REST_MOTION}); hold the arm straight and "
            "still, or give a stretch where it is")
    h0 = reference.channels(y0[None])[0]
    offset = np.median(X, axis=0) - prior.gain * h0
    quality: dict[str, Any] = {"n_samples": int(X.shape[0]), "gain_from": prior.method,
                               "note": "offsets only: the gains are the training sessions' median"}
    if rate_hz:
        quality["duration_s"] = float(X.shape[0] / rate_hz)
    return ChannelMap(fields=prior.fields, gain=prior.gain.copy(), offset=offset, method="rest", quality=quality,
                      lag=prior.lag)


# ============================================================================ the card's record
@dataclass(frozen=True, eq=False)
class SessionCalibration:
    """Everything a model trained on calibrated channels needs at estimate time (kept in its card).

    Attributes
    ----------
    reference
        The training channel space.
    training_maps
        Training session name -> its map.
    default
        The map used without calibration (:func:`default_map`), also the gains of a rest calibration.
    consistency
        How the training channels agree (:mod:`sensing.sensors.shift`).
    raw_unit
        Unit of the raw sensor values.
    augmentation
        ``augment_gain``, ``augment_offset``, ``augment_drift`` the model was trained with.
    calibration_s
        Length of the held-out sessions' calibration stretch [s].
    holdout_maps
        Held-out session name -> the map fitted on its calibration stretch.
    rest_pose
        ``(T,)`` targets of the straight pose (zeros for configuration targets) or ``None``
        when the targets are not the configuration (no rest calibration then).
    map_delay_s
        Median over the training sessions of the delay [s] by which the maps' targets were
        taken earlier (:func:`~sensing.sensors.clock.map_delays`: the sensors' own lag where the
        clock offset left it out, 0 for cross-correlation offsets); a new session whose offset is
        declared is calibrated with it.
    lag_normalise
        Every session's own fitted lag is undone before its map (:mod:`sensing.sensors.lag_inverse`;
        the maps carry it): a new session is calibrated the same way.
    """

    reference: ChannelReference
    training_maps: Mapping[str, ChannelMap]
    default: ChannelMap
    consistency: ChannelConsistency
    raw_unit: str = ""
    augmentation: Mapping[str, float] = field(default_factory=dict)
    calibration_s: float = CALIBRATION_S
    holdout_maps: Mapping[str, ChannelMap] = field(default_factory=dict)
    rest_pose: np.ndarray | None = None
    map_delay_s: float = 0.0
    lag_normalise: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the card's ``session_calibration``)."""
        return {
            "method": "per-channel affine map z = (x - offset) / gain into the training channel space, fitted by "
                      "least squares of each raw channel on its expected reading h_j(targets)",
            "raw_unit": self.raw_unit, "reference": self.reference.to_dict(),
            "training_maps": {k: v.to_dict() for k, v in self.training_maps.items()},
            "default_map": self.default.to_dict(), "consistency": self.consistency.to_dict(),
            "augmentation": dict(self.augmentation), "calibration_s": float(self.calibration_s),
            "holdout_maps": {k: v.to_dict() for k, v in self.holdout_maps.items()},
            "rest_pose": None if self.rest_pose is None else np.asarray(self.rest_pose).tolist(),
            "map_delay_s": float(self.map_delay_s), "lag_normalise": bool(self.lag_normalise),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SessionCalibration:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(reference=ChannelReference.from_dict(d["reference"]),
                       training_maps={k: ChannelMap.from_dict(v) for k, v in d["training_maps"].items()},
                       default=ChannelMap.from_dict(d["default_map"]),
                       consistency=ChannelConsistency.from_dict(d["consistency"]), raw_unit=str(d.get("raw_unit", "")),
                       augmentation=dict(d.get("augmentation", {})),
                       calibration_s=float(d.get("calibration_s", CALIBRATION_S)),
                       holdout_maps={k: ChannelMap.from_dict(v) for k, v in d.get("holdout_maps", {}).items()},
                       rest_pose=None if d.get("rest_pose") is None else np.asarray(d["rest_pose"], dtype=np.float64),
                       map_delay_s=float(d.get("map_delay_s", 0.0)),
                       lag_normalise=bool(d.get("lag_normalise", False)))
        except (KeyError, TypeError, AttributeError) as err:
            raise DataError(f"the model card's session calibration is incomplete ({err}); train the model again") from err


def session_calibration_of(card: Mapping[str, Any]) -> SessionCalibration | None:
    """The :class:`SessionCalibration` of a model card, or ``None`` for a model trained on raw channels."""
    d = card.get("session_calibration")
    return None if not d else SessionCalibration.from_dict(d)


def calibrate_inputs(card: Mapping[str, Any], x: np.ndarray, calibration: ChannelMap | None, *,
                     name: str = "recording") -> tuple[np.ndarray, ChannelMap | None, ShiftCheck | None]:
    """A recording's raw channels as the model takes them, and how they agree with each other.

    Parameters
    ----------
    card
        Model card.
    x : (N, C)
        Raw sensor values [raw unit] in the model's column order.
    calibration
        The session's map, or ``None`` (a model trained with session calibration then uses the
        training sessions' median map, :func:`default_map`).
    name
        For messages.

    Returns
    -------
    z : (N, C)
        ``x`` unchanged for a model trained on raw channels, else calibrated.
    used : ChannelMap or None
        The map applied (``None`` for a raw-channel model).
    shift : ShiftCheck or None
        :func:`~sensing.sensors.shift.check_shift` of ``z`` (``None`` for a raw-channel model).

    Raises
    ------
    DataError
        A calibration is given for a model trained on raw channels, or it is for other channels.
    """
    cal = session_calibration_of(card)
    if cal is None:
        if calibration is not None:
            raise DataError(f"{name}: the model was trained on raw sensor channels, without session calibration, so "
                            "a calibration cannot be applied; retrain with session calibration "
                            "(softarm train-sensor --session-calibration) or estimate without one")
        return x, None, None
    used = cal.default if calibration is None else calibration
    if tuple(used.fields) != tuple(cal.reference.fields):
        raise DataError(f"{name}: the calibration is for channels {', '.join(used.fields)}, the model takes "
                        f"{', '.join(cal.reference.fields)}; calibrate these sensors again")
    z = used.apply(x)
    aug = cal.augmentation
    shift = check_shift(cal.consistency, z, augment_gain=float(aug.get("augment_gain", 0.0)),
                        augment_offset=float(aug.get("augment_offset", 0.0)))
    return z, used, shift


# ============================================================================ datasets
def _session_blocks(ds: SensorDataset) -> dict[str, list[Block]]:
    out: dict[str, list[Block]] = {}
    for b in ds.blocks:
        out.setdefault(b.recording, []).append(b)
    return out


def split_calibration(blocks: list[Block], n_cal: int) -> tuple[list[Block], list[Block]]:
    """The first ``n_cal`` samples of a session's blocks (in time order, split ``"calibration"``) and the rest."""
    cal, rest, left = [], [], n_cal
    for b in sorted(blocks, key=lambda b: int(b.t_ns[0])):
        if left <= 0:
            rest.append(b)
            continue
        k = min(left, b.n_samples)
        cal.append(Block(recording=b.recording, split="calibration", t_ns=b.t_ns[:k], x=b.x[:k], y=b.y[:k]))
        left -= k
        if k < b.n_samples:
            rest.append(Block(recording=b.recording, split=b.split, t_ns=b.t_ns[k:], x=b.x[k:], y=b.y[k:]))
    return cal, rest


def segment_groups(ds: SensorDataset) -> int:
    """One group per segment for configuration targets with the same number of sensors per segment.

    ``n`` when the targets are exactly the configuration (``3 n`` columns) and the sensor
    columns split into ``n`` equal groups (ordered segment by segment), else 1.
    """
    targets = list(ds.settings.get("targets", []))
    T, C = len(ds.target_names), len(ds.sensor_fields)
    if targets == ["configuration"] and T % 3 == 0:
        n = T // 3
        if n > 1 and C % n == 0:
            return n
    return 1


def contiguous_runs(blocks: Sequence[Block], rate_hz: float) -> list[list[Block]]:
    """Blocks grouped into runs of consecutive samples (each run in time order, one recording each).

    Two blocks of a recording are consecutive when the second starts one sample interval
    (at ``rate_hz``, within half a sample) after the first ends.
    """
    step = 1e9 / float(rate_hz)
    runs: list[list[Block]] = []
    for b in sorted(blocks, key=lambda b: (b.recording, int(b.t_ns[0]) if b.n_samples else 0)):
        last = runs[-1][-1] if runs else None
        if last is not None and last.recording == b.recording and b.n_samples and last.n_samples \
                and abs(int(b.t_ns[0]) - int(last.t_ns[-1]) - step) <= 0.5 * step:
            runs[-1].append(b)
        else:
            runs.append([b])
    return runs


def map_blocks(mp: ChannelMap, blocks: Sequence[Block], rate_hz: float) -> list[np.ndarray]:
    """``mp.apply`` of every block's ``x``, consecutive blocks mapped as one stream (in the blocks' order).

    A map with a lag normalisation filters in time; mapping each block on its own would start
    the filter at rest at every block.
    """
    out: dict[int, np.ndarray] = {}
    index = {id(b): i for i, b in enumerate(blocks)}
    for run in contiguous_runs(blocks, rate_hz):
        z = mp.apply(np.concatenate([b.x for b in run]))
        i = 0
        for b in run:
            out[index[id(b)]] = z[i:i + b.n_samples]
            i += b.n_samples
    return [out[i] for i in range(len(blocks))]


def _lag_normalised(per: Mapping[str, list[Block]], n_cal: int, rate_hz: float) -> tuple[
        dict[str, list[Block]], dict[str, LagInverse]]:
    """Every session's blocks with its own fitted lag undone (training blocks / calibration stretch fit it)."""
    out, inverses = {}, {}
    for k, bl in per.items():
        fit = [b for b in bl if b.split == "train"] or split_calibration(bl, n_cal)[0]
        inv = fit_lag_inverse([b.t_ns for b in fit], [b.x for b in fit], [b.y for b in fit], rate_hz=rate_hz,
                              name=f"{k}: lag normalisation")
        inverses[k] = inv
        filtered: list[Block] = []
        for run in contiguous_runs(bl, rate_hz):
            z = inv.apply(np.concatenate([b.x for b in run]))
            i = 0
            for b in run:
                filtered.append(_with_x(b, z[i:i + b.n_samples]))
                i += b.n_samples
        out[k] = sorted(filtered, key=lambda b: int(b.t_ns[0]))
    return out, inverses


def calibrate_dataset(ds: SensorDataset, *, calibration_s: float = CALIBRATION_S, degree: int = 2,
                      groups: int | str = "auto", augmentation: Mapping[str, float] | None = None,
                      lag_normalise: bool = False) -> tuple[SensorDataset, SessionCalibration]:
    """A raw-channel dataset mapped into the training channel space, session by session.

    Sessions with training blocks get their own map fitted on those blocks
    (:func:`fit_reference`); every other session (held out) is calibrated as a new session is:
    on its first ``calibration_s`` seconds with mocap (those samples become blocks of split
    ``"calibration"``, scored by nobody), and the rest of it is mapped with that calibration.

    Parameters
    ----------
    ds
        From :func:`~sensing.sensors.dataset.build_dataset`.
    calibration_s
        Length of a held-out session's calibration stretch [s].
    degree
        See :func:`fit_reference`.
    groups
        ``"auto"`` (:func:`segment_groups`) or the number of channel/target groups of the
        reference (see :class:`ChannelReference`).
    augmentation
        Recorded in the :class:`SessionCalibration` (default :data:`AUGMENT_DEFAULTS`).
    lag_normalise
        First undo every session's own fitted lag (:mod:`sensing.sensors.lag_inverse`), fitted
        on the same samples as its map (a training session's training blocks, a held-out
        session's calibration stretch); the maps then see instantaneous sensors (their targets
        are not delayed) and carry the session's inverse (``ChannelMap.lag``).

    Returns
    -------
    dataset : SensorDataset
        The same blocks (held-out ones cut as above) with calibrated ``x``; normalisation
        statistics recomputed on the training blocks; ``sensor_unit`` ``"1"``.
    calibration : SessionCalibration
    """
    if not np.isfinite(calibration_s) or calibration_s <= 0:
        raise ParameterError(f"calibration_s: expected > 0 s, got {calibration_s!r}")
    per = _session_blocks(ds)
    n_cal = int(round(calibration_s * ds.rate_hz))
    # the maps (and the reference) are fitted on the targets delayed by the sensors' own lag where
    # the clock offset left it out (the lag model's true clock), so that they see that lag as a
    # delay, not as misfit; the blocks keep their targets on the true clock.  With the lag undone
    # the sensors are instantaneous: no delay.
    inverses: dict[str, LagInverse] = {}
    if lag_normalise:
        per, inverses = _lag_normalised(per, n_cal, ds.rate_hz)
        delays = {k: 0.0 for k in per}
    else:
        delays = map_delays(ds.clock_offsets)
    fit_per = {k: [_with_y(b, delayed_rows(b.y, delays.get(k, 0.0), ds.rate_hz)) for b in v] for k, v in per.items()}
    train_sessions = {k: ([b.x for b in v if b.split == "train"], [b.y for b in v if b.split == "train"])
                      for k, v in fit_per.items() if any(b.split == "train" for b in v)}
    G = segment_groups(ds) if groups == "auto" else groups
    if isinstance(G, bool) or not isinstance(G, (int, np.integer)) or G < 1:
        raise ParameterError(f"groups: expected 'auto' or an integer >= 1, got {groups!r}")
    ref, maps = fit_reference(train_sessions, fields=ds.sensor_fields, target_names=ds.target_names,
                              degree=degree, groups=int(G), rate_hz=ds.rate_hz)
    blocks: list[Block] = []
    held: dict[str, ChannelMap] = {}
    for name, bl in per.items():
        if name in maps:
            mp, rest = maps[name], bl
        else:
            cal, rest = split_calibration(bl, n_cal)
            fit_cal, _ = split_calibration(fit_per[name], n_cal)
            mp = fit_channel_map(ref, [b.x for b in fit_cal], [b.y for b in fit_cal], method="mocap",
                                 rate_hz=ds.rate_hz, name=f"{name}: calibration stretch")
            mp = replace(mp, quality={**mp.quality, "target_delay_s": delays.get(name, 0.0)})
            held[name] = mp
            blocks += [_with_x(b, mp.affine(b.x)) for b in cal]
        blocks += [_with_x(b, mp.affine(b.x)) for b in rest if b.n_samples >= 2 * ds.window]
    tr = np.concatenate([b.x for b in blocks if b.split == "train"])
    x_mean, x_scale = tr.mean(axis=0), tr.std(axis=0)
    consistency = consistency_reference(_stretch_calibrated(ref, fit_per, maps, n_cal, ds.rate_hz), ds.sensor_fields,
                                        coef=ref.coef, degree=ref.degree, groups=ref.groups,
                                        n_targets=len(ds.target_names))
    targets = list(ds.settings.get("targets", []))
    rest_pose = np.zeros(len(ds.target_names)) if targets == ["configuration"] else None
    if inverses:  # the maps as a new session applies them to its raw stream: the lag undone first
        maps = {k: replace(m, lag=inverses[k]) for k, m in maps.items()}
        held = {k: replace(m, lag=inverses[k]) for k, m in held.items()}
    cal = SessionCalibration(reference=ref, training_maps=maps, default=default_map(maps), consistency=consistency,
                             raw_unit=ds.sensor_unit, augmentation=dict(AUGMENT_DEFAULTS if augmentation is None
                                                                        else augmentation),
                             calibration_s=float(calibration_s), holdout_maps=held, rest_pose=rest_pose,
                             map_delay_s=float(np.median([delays.get(k, 0.0) for k in maps])),
                             lag_normalise=bool(lag_normalise))
    settings = dict(ds.settings)
    settings["session_calibration"] = {"calibration_s": float(calibration_s), "degree": int(degree),
                                       "groups": int(G), "lag_normalise": bool(lag_normalise)}
    out = replace(ds, blocks=tuple(blocks), x_mean=x_mean, x_scale=x_scale, sensor_unit="1", settings=settings)
    return out, cal


def _stretch_calibrated(ref: ChannelReference, per: Mapping[str, list[Block]], maps: Mapping[str, ChannelMap],
                        n_cal: int, rate_hz: float) -> dict[str, list[np.ndarray]]:
    """Each training session's training blocks calibrated as a new session would be, without the stretch.

    The map is fitted on the session's first ``n_cal`` training samples and applied to the rest,
    so that the agreement measured on them includes a short calibration's own errors; a session
    whose stretch cannot be calibrated (too little motion) keeps its whole-session map.
    """
    out = {}
    for k in maps:
        train = [b for b in per[k] if b.split == "train"]
        cal, rest = split_calibration(train, n_cal)
        try:
            mp = fit_channel_map(ref, [b.x for b in cal], [b.y for b in cal], rate_hz=rate_hz)
        except (NotIdentifiableError, DataError):
            mp, rest = maps[k], train
        zs = [mp.apply(b.x) for b in rest]
        out[k] = zs if zs else [maps[k].apply(b.x) for b in train]
    return out


def _with_y(block: Block, y: np.ndarray) -> Block:
    """The same block with other targets ``y`` ``(N, T)``."""
    return Block(recording=block.recording, split=block.split, t_ns=block.t_ns, x=block.x, y=y)


def _with_x(block: Block, x: np.ndarray) -> Block:
    """The same block with other sensor values ``x`` ``(N, C)``."""
    return Block(recording=block.recording, split=block.split, t_ns=block.t_ns, x=x, y=block.y)

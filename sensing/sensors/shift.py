"""Is a session's sensor data like the training's?  Channel-by-channel agreement through the reference model.

A soft sensor that was remounted, re-zeroed or re-wired still reads plausible numbers; what
changes is how it agrees with its neighbours.  The training channel space of
:mod:`sensing.sensors.calibration` says what every calibrated channel reads for given targets,
``z_k ≈ h_k(u)`` (``u``: the standardised targets of the channel's group, e.g. a segment's
``(dx, dy, dL)``).  With more channels than targets in a group (4 sensors for 3 coordinates per
segment), the other channels of the group pin ``u`` down at every sample (least squares,
Gauss-Newton) and so predict channel ``j``: ``ẑ_j = h_j(û_{-j})``.  Each channel of a session is
then fitted as ``z_j ≈ b_j + s_j ẑ_j`` (in training standard deviations, about the session mean):

* ``s_j`` is the channel's gain relative to what the others imply (negative: its sign is
  reversed);
* ``b_j`` is its offset from what the others imply.

The prediction goes through the sensors' shared geometry, not through how the arm happened to
move, so it holds for a short session or an unusual motion (a prediction from the channels'
training covariance did not: it also learns the poses the training visited).  A channel's
neighbours are predicted partly from it, so one bad channel disturbs its group: every channel
beyond the tolerances is named, and the one with the largest deviation is usually the culprit.

The tolerances are "what the model has seen": three root-mean-square ``s - 1`` and ``b`` of the
training sessions calibrated the way a new session is (on a short stretch, then judged on the
rest of the session; pooled over sessions and channels, since the largest of a handful of
sessions underestimates the next one), or three standard deviations of the training
augmentation if larger, plus a margin (:data:`GAIN_MARGIN`, :data:`OFFSET_MARGIN`).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.errors import DataError, ShapeError

__all__ = ["ChannelConsistency", "ShiftCheck", "consistency_fit", "consistency_reference", "check_shift",
           "monomials", "GAIN_MARGIN", "OFFSET_MARGIN", "SEEN_FACTOR", "MAX_SAMPLES"]

GAIN_MARGIN = 0.1
"""Margin added to the largest relative gain error ``|s - 1|`` seen in training [1]."""

OFFSET_MARGIN = 0.1
"""Margin added to the largest offset error ``|b|`` seen in training [training std]."""

MIN_MOTION = 0.05
"""Below this variance of ``ẑ_j`` [training std²] a session does not move the channel enough to
measure its gain: only its offset is judged (with ``s = 1``)."""

SEEN_FACTOR = 3.0
"""What the training sessions show is taken as this many root-mean-square deviations [1]."""

MAX_SAMPLES = 4000
"""A session is judged on at most this many samples, evenly spaced (the fits are averages)."""


def monomials(n: int, degree: int) -> list[tuple[int, ...]]:
    """Monomials of ``n`` variables up to ``degree``, degree 0 first, as index tuples (with repeats)."""
    return [c for d in range(degree + 1) for c in itertools.combinations_with_replacement(range(n), d)]


def _features(u: np.ndarray, mons: Sequence[tuple[int, ...]]) -> np.ndarray:
    return np.stack([np.prod(u[:, list(m)], axis=1) if m else np.ones(u.shape[0]) for m in mons], axis=1)


def _jacobian(u: np.ndarray, mons: Sequence[tuple[int, ...]]) -> np.ndarray:
    """``(N, F, T)`` derivatives of the monomials."""
    J = np.zeros((u.shape[0], len(mons), u.shape[1]))
    for f, m in enumerate(mons):
        for i, t in enumerate(m):
            rest = list(m[:i] + m[i + 1:])
            J[:, f, t] += np.prod(u[:, rest], axis=1) if rest else 1.0
    return J


@dataclass(frozen=True, eq=False)
class ChannelConsistency:
    """The reference model of the channels and how well training sessions agree with it.

    Attributes
    ----------
    fields
        ``C`` channel names.
    coef : (F, C)
        The training channel space's polynomial (:class:`~sensing.sensors.calibration.ChannelReference`).
    degree, groups, n_targets
        Its degree, number of groups and total number of targets ``T``.
    seen_gain, seen_offset : (C,)
        :data:`SEEN_FACTOR` times the root-mean-square ``s_j - 1`` [1] and ``b_j`` [training
        std] of the training sessions (pooled over sessions and channels).
    """

    fields: tuple[str, ...]
    coef: np.ndarray
    degree: int
    groups: int
    n_targets: int
    seen_gain: np.ndarray
    seen_offset: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"fields": list(self.fields), "coef": self.coef.tolist(), "degree": int(self.degree),
                "groups": int(self.groups), "n_targets": int(self.n_targets), "seen_gain": self.seen_gain.tolist(),
                "seen_offset": self.seen_offset.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ChannelConsistency:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(fields=tuple(d["fields"]), coef=np.asarray(d["coef"], dtype=np.float64),
                       degree=int(d["degree"]), groups=int(d["groups"]), n_targets=int(d["n_targets"]),
                       seen_gain=np.asarray(d["seen_gain"], dtype=np.float64),
                       seen_offset=np.asarray(d["seen_offset"], dtype=np.float64))
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"channel consistency record is incomplete ({err}); train the model again") from err

    @property
    def verifiable(self) -> np.ndarray:
        """``(C,)`` channels whose group has more channels than targets (the others predict them)."""
        C = len(self.fields)
        c_g, t_g = C // self.groups, self.n_targets // self.groups
        return np.full(C, c_g - 1 >= t_g)


def _solve(z: np.ndarray, coef: np.ndarray, mons: Sequence[tuple[int, ...]], t_g: int, iters: int = 8) -> np.ndarray:
    """Targets ``u`` ``(N, t_g)`` that make ``features(u) @ coef`` closest to ``z`` ``(N, a)`` (Gauss-Newton)."""
    H = coef[1:1 + t_g].T  # linear part (a, t_g): the starting point
    u = np.linalg.lstsq(H, (z - coef[0]).T, rcond=None)[0].T
    eye = 1e-6 * np.eye(t_g)
    for _ in range(iters):
        r = z - _features(u, mons) @ coef
        JT = np.matmul(_jacobian(u, mons).transpose(0, 2, 1), coef)  # (N, t_g, a): transposed Jacobians
        step = np.linalg.solve(JT @ JT.transpose(0, 2, 1) + eye, JT @ r[..., None])
        u = u + np.clip(step[..., 0], -1.0, 1.0)  # at most one training std per step: no wild jumps
    return u


def consistency_fit(reference: ChannelConsistency, z: np.ndarray | Sequence[np.ndarray]) -> tuple[
        np.ndarray, np.ndarray]:
    """``(s, b)``: every channel's gain and offset against its prediction from the others (module docstring).

    Parameters
    ----------
    reference
        The reference model.
    z : (N, C) or blocks
        Calibrated channels of one session; rows with a NaN are left out.

    Returns
    -------
    s : (C,)
        Gains [1] (1 where the session hardly moves the channel or it cannot be verified).
    b : (C,)
        Offsets [training std] (0 where it cannot be verified).
    """
    Z = _finite_rows(z)
    C = len(reference.fields)
    if Z.shape[1] != C:
        raise ShapeError(f"check_shift: the session has {Z.shape[1]} channels, the training {C}")
    if Z.shape[0] < 10:
        raise DataError(f"check_shift: {Z.shape[0]} complete samples; need at least 10 to judge the channels")
    if Z.shape[0] > MAX_SAMPLES:
        Z = Z[np.linspace(0, Z.shape[0] - 1, MAX_SAMPLES).round().astype(int)]
    c_g, t_g = C // reference.groups, reference.n_targets // reference.groups
    mons = monomials(t_g, reference.degree)
    s, b = np.ones(C), np.zeros(C)
    for j in np.flatnonzero(reference.verifiable):
        g = j // c_g
        others = [k for k in range(g * c_g, (g + 1) * c_g) if k != j]
        pred = _features(_solve(Z[:, others], reference.coef[:, others], mons, t_g), mons) @ reference.coef[:, j]
        dz = pred - pred.mean()
        var = float(np.mean(dz * dz))
        s[j] = float(np.mean(dz * (Z[:, j] - Z[:, j].mean())) / var) if var >= MIN_MOTION else 1.0
        b[j] = float(np.mean(Z[:, j] - pred))
    return s, b


def _finite_rows(z: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    arr = np.concatenate([np.asarray(b, dtype=np.float64) for b in z]) if not isinstance(z, np.ndarray) \
        else np.asarray(z, dtype=np.float64)
    if arr.ndim != 2:
        raise ShapeError(f"expected (N, C) channel samples, got shape {arr.shape}")
    return arr[np.all(np.isfinite(arr), axis=1)]


def consistency_reference(sessions: Mapping[str, np.ndarray | Sequence[np.ndarray]], fields: Sequence[str], *,
                          coef: np.ndarray, degree: int, groups: int, n_targets: int) -> ChannelConsistency:
    """The reference model and the largest deviations the training sessions show from it.

    Parameters
    ----------
    sessions
        Session name -> its calibrated samples ``(N, C)`` (or blocks of them), mapped the way a
        new session is (a short calibration stretch), so that the deviations include a
        calibration's own errors.
    fields
        ``C`` channel names.
    coef, degree, groups, n_targets
        The training channel space's polynomial (see :class:`ChannelConsistency`).

    Returns
    -------
    ChannelConsistency
    """
    C = len(fields)
    coef = np.asarray(coef, dtype=np.float64)
    if coef.ndim != 2 or coef.shape[1] != C or C % groups or n_targets % groups:
        raise ShapeError(f"consistency: coef of shape {coef.shape} does not fit {C} channels and {n_targets} "
                         f"targets in {groups} groups")
    ref = ChannelConsistency(fields=tuple(fields), coef=coef, degree=int(degree), groups=int(groups),
                             n_targets=int(n_targets), seen_gain=np.zeros(C), seen_offset=np.zeros(C))
    if not sessions:
        raise DataError("channel consistency: no training session to measure the agreement on")
    gains, offs = [], []
    for z in sessions.values():
        s, b = consistency_fit(ref, z)
        gains.append(np.abs(s - 1.0))
        offs.append(np.abs(b))
    # three root-mean-square deviations, pooled over sessions and the verifiable channels: the
    # largest of a handful of sessions would underestimate what the next session shows
    ok = ref.verifiable
    g = SEEN_FACTOR * float(np.sqrt(np.mean(np.square(np.asarray(gains)[:, ok])))) if ok.any() else 0.0
    o = SEEN_FACTOR * float(np.sqrt(np.mean(np.square(np.asarray(offs)[:, ok])))) if ok.any() else 0.0
    return ChannelConsistency(fields=ref.fields, coef=coef, degree=ref.degree, groups=ref.groups,
                              n_targets=ref.n_targets, seen_gain=np.full(C, g), seen_offset=np.full(C, o))


@dataclass(frozen=True, eq=False)
class ShiftCheck:
    """A session's channels judged against the training sessions (:func:`check_shift`).

    Attributes
    ----------
    fields
        ``C`` channel names.
    gain : (C,)
        ``s_j``: the channel's gain relative to what its group's other channels imply [1].
    offset : (C,)
        ``b_j``: its offset from what they imply [training std].
    gain_tolerance, offset_tolerance : (C,)
        Largest ``|s - 1|`` [1] and ``|b|`` [training std] the model has seen (plus margins).
    flagged : (C,) bool
        Beyond a tolerance, or with a reversed sign.
    no_verdict : (C,) bool
        Channels that the others cannot predict (a group without more channels than targets).
    """

    fields: tuple[str, ...]
    gain: np.ndarray
    offset: np.ndarray
    gain_tolerance: np.ndarray
    offset_tolerance: np.ndarray
    flagged: np.ndarray
    no_verdict: np.ndarray

    @property
    def ok(self) -> bool:
        """No channel is flagged."""
        return not bool(np.any(self.flagged))

    @property
    def flagged_fields(self) -> tuple[str, ...]:
        """Names of the flagged channels."""
        return tuple(self.fields[j] for j in np.flatnonzero(self.flagged))

    def describe(self, j: int) -> str:
        """What is wrong with channel ``j`` (e.g. ``"s2_90 (sign reversed)"``)."""
        parts = []
        if self.gain[j] <= 0:
            parts.append("sign reversed")
        elif abs(self.gain[j] - 1.0) > self.gain_tolerance[j]:
            parts.append(f"gain x{self.gain[j]:.2f}")
        if abs(self.offset[j]) > self.offset_tolerance[j]:
            parts.append(f"offset {self.offset[j]:+.2f} std")
        return f"{self.fields[j]} ({', '.join(parts) or 'inconsistent'})"

    def message(self, name: str = "recording", hint: str = "") -> str:
        """One line naming the flagged channels and what differs."""
        idx = np.flatnonzero(self.flagged)
        listed = ", ".join(self.describe(int(j)) for j in idx)
        tg, tb = float(self.gain_tolerance.max()), float(self.offset_tolerance.max())
        return (f"{name}: sensor channels {listed} ({idx.size} of {self.flagged.size}) disagree with the other "
                f"channels beyond what the model saw in training (gain within x{max(0.0, 1 - tg):.2f}..x{1 + tg:.2f}, "
                f"offset within {tb:.2f} std)" + (f"; {hint}" if hint else ""))


def check_shift(reference: ChannelConsistency, z: np.ndarray | Sequence[np.ndarray], *,
                augment_gain: float = 0.0, augment_offset: float = 0.0) -> ShiftCheck:
    """Judge each channel of a session by how it agrees with the other channels (module docstring).

    Parameters
    ----------
    reference
        From :func:`consistency_reference` (kept in the model card).
    z : (N, C) or blocks of (N_b, C)
        The session's samples in the model's input space (calibrated channels); rows with a NaN
        are left out.
    augment_gain, augment_offset
        Standard deviations of the random gains [1] and offsets [training std] the model was
        trained with: the tolerance is at least three of them (plus the margin).

    Returns
    -------
    ShiftCheck
    """
    s, b = consistency_fit(reference, z)
    tol_g = np.maximum(reference.seen_gain, 3.0 * float(augment_gain)) + GAIN_MARGIN
    tol_b = np.maximum(reference.seen_offset, 3.0 * float(augment_offset)) + OFFSET_MARGIN
    no_verdict = ~reference.verifiable
    flagged = ~no_verdict & ((s <= 0) | (np.abs(s - 1.0) > tol_g) | (np.abs(b) > tol_b))
    return ShiftCheck(fields=reference.fields, gain=s, offset=b, gain_tolerance=tol_g, offset_tolerance=tol_b,
                      flagged=flagged, no_verdict=no_verdict)

"""Axis conventions of mocap frames, detected or declared, and the self-checks of mocap -> q.

A lab's rigid bodies rarely follow the PCC convention (body x along the backbone tangent, body z
along the normal of a planar arm's plane, frames listed base -> tip).  This module holds what
:func:`sensing.mocap.frames.configuration_from_recording` uses to find or apply the convention and
to refuse a ``q`` that cannot be right:

* :func:`tangent_rotation` / :func:`detect_tangent_axis`: which body axis is the backbone tangent.
  The chord of a PCC segment leaves its start at half the bending angle and arrives at its end at
  minus half of it, so the sum of the chord directions seen in the start and in the end body is
  along the tangent for any bending angle; summed over the recording, the body axis best aligned
  with it is the tangent axis.
* :func:`orient_normal`: the sign of a detected plane normal, fixed by the base frame (the README's
  right-handed convention: the normal is the base's +z, ``q > 0`` bends towards the base's +y).
* :func:`check_frame_order`: the base barely moves and the distance from it grows along the chain.
* :func:`pcc_residual_failures`: per segment, the median and 95th percentile of the distance
  between each measured segment end and the one its measured start and recovered ``q`` predict,
  against the segment's length.
* :func:`step_signs` / :func:`step_sign_failure`: with one actuator per segment and positive gains,
  a positive command step bends its segment towards ``q > 0``; a segment whose settled ``q``
  clearly moves against its own command's steps (:data:`STEP_SIGN_Z`, :data:`STEP_SIGN_AGREE`)
  points at a flipped plane normal or up axis, reversed frames, or an actuator wired with the
  opposite sign.  On the bundled 001 records the correct signs give ``z`` = 37-171 (one step per
  record), 8-37 (12 s of random steps) and 5-17 (the contact run); negated commands give the
  same with the sign flipped, so ``z <= -5`` keeps the correct records 9.8 or more in ``z`` from
  the limit and refuses all but one segment (``z = -4.8``) of the negated ones.

Thresholds (fractions of the segment length)
--------------------------------------------
:data:`PCC_MEDIAN_LIMIT` = 0.10 and :data:`PCC_P95_LIMIT` = 0.25.  Mocap noise of 0.3 mm / 0.3 deg
gives a local residual with a median of 1.0-1.4 % and a 95th percentile of 1.9-2.4 % of the
length on 55-70 mm segments (0.6-0.9 mm and 1.2-1.6 mm; six seeded
:func:`sensing.mocap.synthetic.mocap_recording` runs with random base rotations), so the limits
leave a factor of 7-10 for noise and for the few millimetres by which real soft segments deviate
from constant curvature.  Each convention mistake puts the residual at
a large fraction of the length (a frame order reversed or a tangent axis wrong: about twice the
length; a swapped quaternion order: of the order of the length).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sysid.checks import as_array, as_vector
from sysid.errors import DataError, ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from sensing.io.recording import Recording

__all__ = [
    "TANGENT_AXES",
    "PCC_MEDIAN_LIMIT",
    "PCC_P95_LIMIT",
    "PLANE_ANGLE_LIMIT_DEG",
    "Q_CHECKS",
    "TangentAxis",
    "tangent_rotation",
    "detect_tangent_axis",
    "orient_normal",
    "check_frame_order",
    "check_position_units",
    "pcc_residual_failures",
    "plane_angle_deg",
    "manifest_conventions",
    "STEP_SIGN_Z",
    "STEP_SIGN_AGREE",
    "StepSign",
    "step_signs",
    "step_sign_failure",
]

PCC_MEDIAN_LIMIT = 0.10
"""Largest median local PCC residual per segment, as a fraction of its length (see the module notes)."""
PCC_P95_LIMIT = 0.25
"""Largest 95th percentile of the local PCC residual per segment, as a fraction of its length."""
Q_CHECKS = ("error", "warn", "off")
"""What a failed check does: raise :class:`~sysid.errors.DataError`, warn, or nothing."""
PLANE_ANGLE_LIMIT_DEG = 25.0
"""Largest angle between the normal used for planar ``q`` and the plane the positions lie in."""

_AXES = {"x": 0, "y": 1, "z": 2}
TANGENT_AXES = ("x", "-x", "y", "-y", "z", "-z")
"""Body axes that can be declared as the backbone tangent (``[arm] tangent_axis``)."""
_ALIGNMENT_MIN = 0.9  # a detected axis is used only if the summed chords are within 26 deg of it


def tangent_rotation(axis: str) -> np.ndarray:
    """``(3, 3)`` rotation ``P`` with ``R_pcc = R_body @ P`` for bodies whose tangent is ``axis``.

    The PCC axes (x tangent, then y, z) are taken from the body axes by the cyclic order: tangent
    ``y`` gives PCC ``(x, y, z) = body (y, z, x)``, tangent ``z`` gives ``body (z, x, y)`` (000's
    convention: ``dx`` bends towards body x, ``dy`` towards body y).  A negative axis flips the
    tangent and the PCC z (``-z`` gives ``(-z, x, -y)``), which keeps ``P`` a proper rotation.

    Parameters
    ----------
    axis
        One of :data:`TANGENT_AXES`.

    Returns
    -------
    numpy.ndarray
        ``(3, 3)``: columns are the body coordinates of the PCC x, y, z axes.
    """
    if axis not in TANGENT_AXES:
        raise ParameterError(f"tangent_axis {axis!r} is not one of {', '.join(TANGENT_AXES)}; write e.g. "
                             'tangent_axis = "z"')
    sign = -1.0 if axis.startswith("-") else 1.0
    k = _AXES[axis[-1]]
    eye = np.eye(3)
    x, y = sign * eye[k], eye[(k + 1) % 3]
    return np.stack([x, y, np.cross(x, y)], axis=1)


@dataclass(frozen=True)
class TangentAxis:
    """A detected tangent axis.

    Attributes
    ----------
    axis : str
        One of :data:`TANGENT_AXES`.
    alignment : float
        Cosine of the angle between that axis and the summed chord directions (1: exact).
    usable : bool
        Whether the alignment is clear enough (>= 0.9) to use the axis.
    """

    axis: str
    alignment: float
    usable: bool


def detect_tangent_axis(frames: np.ndarray, *, base_measured: bool = True) -> TangentAxis:
    """The body axis best aligned with the segments' chords over a recording.

    Parameters
    ----------
    frames : (N, n+1, 4, 4)
        World frames, base first (NaN samples ignored).
    base_measured
        False when frame 0 is the world frame put in place of an unmeasured base (its axes then
        say nothing about the bodies' convention and it does not vote).

    Returns
    -------
    TangentAxis

    Raises
    ------
    DataError
        If no sample has two consecutive frames with distinct positions.
    """
    t = np.asarray(frames, dtype=np.float64)
    chord = t[:, 1:, :3, 3] - t[:, :-1, :3, 3]  # (N, n, 3)
    norm = np.linalg.norm(chord, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = chord / norm
    start = np.einsum("nkji,nkj->nki", t[:, :-1, :3, :3], u)  # chord in the start body
    end = np.einsum("nkji,nkj->nki", t[:, 1:, :3, :3], u)  # chord in the end body
    if not base_measured:
        start[:, 0] = np.nan
    votes = np.concatenate([start, end], axis=1).reshape(-1, 3)
    votes = votes[np.all(np.isfinite(votes), axis=1)]
    if votes.shape[0] == 0:
        raise DataError("cannot detect the tangent axis: no sample has two consecutive frames; declare "
                        '[arm] tangent_axis = "x" (or y, z, -x, ...)')
    v = votes.sum(0)
    k = int(np.argmax(np.abs(v)))
    align = float(abs(v[k]) / max(np.linalg.norm(v), 1e-300))
    axis = ("-" if v[k] < 0 else "") + "xyz"[k]
    # every body must agree on its own (bodies with different conventions need a straight
    # calibration): its mean chord within 45 deg of the axis; a tip body sees only its incoming
    # chord, at minus half the bending angle, so this holds up to 90 deg of mean bending
    s0 = np.nansum(np.nan_to_num(start, nan=0.0), axis=0)  # (n, 3): body k as a segment start
    s1 = np.nansum(np.nan_to_num(end, nan=0.0), axis=0)  # body k+1 as a segment end
    per_body = np.zeros((t.shape[1], 3))
    per_body[:-1] += s0
    per_body[1:] += s1
    first = 0 if base_measured else 1
    pb = per_body[first:]
    nb = np.linalg.norm(pb, axis=1)
    agree = bool(np.all(np.sign(v[k]) * pb[nb > 0, k] / nb[nb > 0] >= 0.7))
    return TangentAxis(axis, align, align >= _ALIGNMENT_MIN and agree)


def orient_normal(normal: np.ndarray, base_z: np.ndarray) -> tuple[np.ndarray, float]:
    """A plane normal's sign fixed by the base frame: the one on the side of the base's +z.

    Parameters
    ----------
    normal : (3,)
        Unit normal, either sign.
    base_z : (N, 3) or (3,)
        The base frame's z axis in the world (per sample; NaN rows ignored).

    Returns
    -------
    normal : numpy.ndarray
        ``(3,)``, ``normal . median(base_z) >= 0``.
    cosine : float
        ``|normal . median(base_z)|``: near 1 when the base follows the convention, near 0 when its
        z lies in the plane (the sign is then not set by the base).
    """
    z = np.atleast_2d(np.asarray(base_z, dtype=np.float64))
    z = z[np.all(np.isfinite(z), axis=1)]
    if z.shape[0] == 0:
        return np.asarray(normal, dtype=np.float64), 0.0
    zm = np.median(z, axis=0)
    zm = zm / max(np.linalg.norm(zm), 1e-300)
    c = float(np.asarray(normal) @ zm)
    return (np.asarray(normal, dtype=np.float64) * (-1.0 if c < 0 else 1.0)), abs(c)


def check_frame_order(positions: np.ndarray, lengths: np.ndarray, *, base_measured: bool = True) -> str | None:
    """Whether the frames are listed base -> tip: what is wrong, or ``None``.

    Two signs of a wrong order: the first frame moves more than the last one (a base is fixed, a
    tip moves most), or the median distance from the base drops along the chain by more than half
    a segment (a PCC arm curled that far back is rare; the escape hatch is ``q_checks = "warn"``).

    Parameters
    ----------
    positions : (N, F, 3)
        Frame positions [m] (NaN where missing), frame 0 the base (the world origin when not
        measured).
    lengths : (n,)
        Segment lengths [m].
    base_measured
        False when frame 0 is the world origin (the distances from it are then not checked and
        the motion is compared between the first and the last segment end).

    Returns
    -------
    str or None
        A one-line description with the numbers measured.
    """
    p = np.asarray(positions, dtype=np.float64)
    ell = np.asarray(lengths, dtype=np.float64)
    first = 0 if base_measured else 1
    if p.shape[1] - first < 2:
        return None
    spread = np.array([_spread(p[:, j]) for j in range(p.shape[1])])
    s0, s1 = spread[first], spread[-1]
    # the first frame moving 3x more than the last, and by more than 5 % of the arm, is a tip
    # listed first: noise (0.3 mm) alone cannot reach 5 % of a 60 mm arm (3 mm).
    if np.isfinite(s0) and np.isfinite(s1) and s0 > 3.0 * s1 and s0 > 0.05 * ell.sum():
        return (f"frame {first} moves {1e3 * s0:.1f} mm (RMS) but the last frame only {1e3 * s1:.1f} mm: the frames "
                "look listed tip -> base; list [frame.0] (base) to the tip")
    if not base_measured:
        return None
    d = np.array([np.nanmedian(np.linalg.norm(p[:, j] - p[:, 0], axis=-1)) if np.isfinite(p[:, j]).any()
                  else np.nan for j in range(p.shape[1])])
    for j in range(2, p.shape[1]):
        if np.isfinite(d[j]) and np.isfinite(d[j - 1]) and d[j] < d[j - 1] - 0.5 * ell[j - 1]:
            return (f"frame {j} is {1e3 * d[j]:.0f} mm from the base but frame {j - 1} {1e3 * d[j - 1]:.0f} mm "
                    "(median): the distance from the base must grow along the chain; check the frame order")
    return None


def _spread(p: np.ndarray) -> float:
    ok = np.all(np.isfinite(p), axis=1)
    if ok.sum() < 2:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((p[ok] - p[ok].mean(0)) ** 2, axis=1))))


def pcc_residual_failures(local_error_m: np.ndarray, lengths: np.ndarray) -> list[tuple[int, float, float, float]]:
    """Segments whose local PCC residual is beyond the limits.

    Parameters
    ----------
    local_error_m : (N, n)
        :attr:`~sensing.mocap.frames.PCCConsistency.local_error_m` [m] (NaN where missing).
    lengths : (n,)
        Segment lengths [m].

    Returns
    -------
    list of (segment, median_m, p95_m, length_m)
        1-based segment numbers whose median exceeds :data:`PCC_MEDIAN_LIMIT` or 95th percentile
        :data:`PCC_P95_LIMIT` of the length, worst first.
    """
    e = np.asarray(local_error_m, dtype=np.float64)
    ell = np.asarray(lengths, dtype=np.float64)
    out = []
    for i in range(e.shape[1]):
        x = e[:, i][np.isfinite(e[:, i])]
        if x.size == 0:
            continue
        med, p95 = float(np.median(x)), float(np.percentile(x, 95))
        if med > PCC_MEDIAN_LIMIT * ell[i] or p95 > PCC_P95_LIMIT * ell[i]:
            out.append((i + 1, med, p95, float(ell[i])))
    return sorted(out, key=lambda r: -r[1] / r[3])


def plane_angle_deg(normal: np.ndarray, positions: np.ndarray) -> tuple[float, np.ndarray] | None:
    """Angle [deg] between ``normal`` and the plane the positions lie in, when they define one.

    Parameters
    ----------
    normal : (3,)
        Unit normal used for planar ``q``.
    positions : (M, 3)
        Frame positions over the recording [m].

    Returns
    -------
    (angle_deg, detected) or None
        ``None`` when the positions are (nearly) collinear or not planar (then nothing can be
        said); else the angle in [0, 90] and the detected ``(3,)`` normal.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < 3:
        return None
    _, s, vt = np.linalg.svd(p - p.mean(0), full_matrices=False)
    # the arm must bend visibly (second spread >= 5 % of the first) and stay in a plane (third
    # spread <= 20 % of the second); mocap noise gives a third spread of ~0.3 mm
    if s.size < 3 or s[1] < 0.05 * s[0] or s[2] > 0.2 * s[1]:
        return None
    c = float(abs(vt[2] @ np.asarray(normal, dtype=np.float64)))
    return float(np.degrees(np.arccos(min(c, 1.0)))), vt[2]


# ============================================================ units
def check_position_units(positions: np.ndarray, lengths: np.ndarray, *, position_unit: str = "m",
                         base_measured: bool = True) -> float:
    """Compare the distances between consecutive frames with the declared segment lengths.

    A PCC segment's chord is at most its length and, for ``|q| <= pi``, at least ``2/pi`` of it,
    so the median ratio is near 1 for consistent units.

    Parameters
    ----------
    positions : (N, F, 3)
        Frame positions, already converted to metres with ``position_unit``.
    lengths : (n,)
        Declared segment lengths [m].
    position_unit
        The unit that was declared (for the message).
    base_measured
        False when frame 0 is not a measured base (its chord is then skipped).

    Returns
    -------
    float
        The median chord/length ratio.

    Raises
    ------
    DataError
        If the ratio says the positions are in another unit (about 1000x, 100x or 1/1000x) or
        otherwise do not match the lengths.
    """
    p = as_array("positions", positions, (None, 3))
    chords = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    ell = as_vector("lengths", lengths, chords.shape[1])
    ratio = chords / ell
    if not base_measured:
        ratio = ratio[:, 1:]
    ratio = ratio[np.isfinite(ratio)]
    if ratio.size == 0:
        return float("nan")
    r = float(np.median(ratio))
    if 0.3 <= r <= 1.5:
        return r
    declared = position_unit
    if 300 <= r <= 3000 and declared == "m":
        raise DataError(f"positions look like mm; declare position_unit = 'mm' (frame spacing is {r:.0f}x "
                        "the segment lengths)")
    if 30 <= r < 300 and declared == "m":
        raise DataError(f"positions look like cm; declare position_unit = 'cm' (frame spacing is {r:.0f}x "
                        "the segment lengths)")
    if 3e-4 <= r <= 3e-3 and declared == "mm":
        raise DataError(f"positions look like metres; declare position_unit = 'm' (read as mm, the frame "
                        f"spacing is {r:.4f}x the segment lengths)")
    raise DataError(f"frame spacing is {r:.3g}x the declared segment lengths (expected 0.64-1 for a "
                    f"PCC arm); check lengths [m], position_unit ({declared!r}) and the frame order")


def manifest_conventions(recording: Recording, frames: Sequence[str], *, planar: bool = True) -> dict[str, Any]:
    """The mocap -> q options that the manifest applied to ``recording`` declares.

    :func:`~sensing.io.manifest.apply_manifest` keeps the manifest in ``metadata["manifest"]``;
    its ``[arm]`` table gives, for :func:`sensing.mocap.frames.configuration_from_recording`:
    ``plane`` (planar only; absent: ``"base"``, ``"detect"``: ``"auto"``, a normal: that vector),
    ``tangent_axis`` (absent: ``"detect"``), ``straight_s`` (seconds from the first sample of
    ``frames``, turned to the recording's clock; a planar plane by the base's axes then becomes
    ``"auto"``, since calibrating the bodies by the base's own axes would be circular) and
    ``q_checks`` (absent: ``"error"``).  A recording without a manifest gets those defaults.

    Parameters
    ----------
    recording
        The recording whose frames are turned into ``q``.
    frames
        The pose channels used (base first, if any).
    planar
        Whether ``q`` is planar (001) and so takes a plane; ``False`` for the 3D model.

    Returns
    -------
    dict
        Keyword arguments: ``tangent_axis``, ``check``, and where they apply ``plane`` and ``straight``.

    Raises
    ------
    ParameterError
        A malformed ``straight_s`` (not ``0 <= t0 < t1``).
    """
    man = recording.metadata.get("manifest")
    arm = man.get("arm") if isinstance(man, Mapping) else None
    arm = arm if isinstance(arm, Mapping) else {}
    out: dict[str, Any] = {"tangent_axis": arm.get("tangent_axis") or "detect",
                           "check": arm.get("q_checks") or "error"}
    if planar:
        plane = arm.get("plane")
        out["plane"] = "base" if plane is None else ("auto" if isinstance(plane, str)
                                                     else tuple(float(x) for x in plane))
    span = arm.get("straight_s")
    if span is not None:
        t0, t1 = (float(v) for v in span)
        if not 0.0 <= t0 < t1:
            raise ParameterError(f"[arm] straight_s: expected 0 <= t0 < t1 [s from the start], got {list(span)}; "
                                 "e.g. [0.0, 0.5]")
        first = min(int(recording[f].t_ns[0]) for f in frames if recording[f].t_ns.size) * 1e-9
        out["straight"] = (first + t0, first + t1)
        if planar and out["plane"] == "base":
            out["plane"] = "auto"
    return out


# ============================================================ step-response signs
STEP_SIGN_Z = 5.0
"""A segment's pooled step-response slope counts as clearly negative at ``z <= -STEP_SIGN_Z``."""
STEP_SIGN_AGREE = 0.75
"""Share of the steps (weighted by their command change) that must move ``q`` against the command too."""
_STEP_MIN_FRACTION = 0.01  # command changes below 1 % of the command's range are not steps
_STEP_MERGE_S = 0.1  # changes closer together than this [s] are one step


@dataclass(frozen=True)
class StepSign:
    """How one segment responded to its own actuator's command steps over a record.

    Attributes
    ----------
    segment : int
        1-based segment number; its actuator is command ``segment - 1``.
    slope : float
        Least-squares slope (through zero) of the settled change of ``q`` against the command change
        over the steps [rad per command unit].
    z : float
        ``slope`` over its standard error: the noise of the settled levels plus the scatter of the
        steps about the slope.
    n_steps, n_opposite : int
        Steps found, and those after which ``q`` moved against the command.
    opposite_share : float
        Share of the steps moving against the command, weighted by ``|command change|``.
    example : (du, dq)
        The largest step: its command change [command unit] and the change of ``q`` [rad].
    """

    segment: int
    slope: float
    z: float
    n_steps: int
    n_opposite: int
    opposite_share: float
    example: tuple[float, float]

    @property
    def opposite(self) -> bool:
        """Clearly against the model's sign: ``z <= -STEP_SIGN_Z`` and most steps agree."""
        return self.z <= -STEP_SIGN_Z and self.opposite_share >= STEP_SIGN_AGREE


def _step_levels(t: np.ndarray, u: np.ndarray, q: np.ndarray, r: float) -> list[tuple[float, float, float]]:
    """``(du, dq, var(dq))`` of every step of one command in one piece (settled levels, see :func:`step_signs`)."""
    finite = np.isfinite(u)
    span = float(np.ptp(u[finite])) if finite.any() else 0.0
    if span <= 0.0:
        return []
    jump = np.flatnonzero(np.abs(np.diff(u)) > _STEP_MIN_FRACTION * span) + 1
    if jump.size == 0:
        return []
    starts = [int(jump[0])]
    for prev, k in zip(jump[:-1], jump[1:]):  # a change within 0.1 s of the previous one belongs to its step
        if t[k] - t[prev] >= _STEP_MERGE_S:
            starts.append(int(k))
    bounds = [0, *starts, t.size]
    levels = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        tail = q[b - max(1, (b - a) // 4):b]
        tail = tail[np.isfinite(tail)]
        levels.append((float(u[b - 1]), float(tail.mean()) if tail.size else np.nan, r / max(tail.size, 1)))
    return [(u1 - u0, q1 - q0, v0 + v1) for (u0, q0, v0), (u1, q1, v1) in zip(levels[:-1], levels[1:])
            if np.isfinite(q0 - q1) and np.isfinite(u1 - u0) and u1 != u0]


def step_signs(pieces: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> list[StepSign]:
    """Each segment's response to its own actuator's command steps, pooled over a record's pieces.

    With one actuator per segment and positive gains, a positive command step bends its segment
    positively (``q`` grows; the README's convention: ``q > 0`` bends towards the base's +y).  A
    command's steps are its changes by more than 1 % of its range (changes within 0.1 s are one
    step); the holds between them have a settled level of ``q``, the mean of its last quarter, and
    each step gives the change of the command and of that level.  The slope of the level changes
    against the command changes and its standard error (the levels' noise, ``r`` over the samples
    averaged, plus the steps' scatter about the slope) give ``z``.  A record without steps of a
    command says nothing about its segment.

    Parameters
    ----------
    pieces : sequence of (t (N,) [s], u (N, m), q (N, n) [rad], r (n,) [rad^2])
        The record's gap-free pieces: sample times, commands held at them, ``q`` measured at them
        (NaN where not measured) and its measurement-noise variance.

    Returns
    -------
    list of StepSign
        One per segment with at least one step (empty unless every piece has ``m == n``).
    """
    per: dict[int, list[tuple[float, float, float]]] = {}
    for t, u, q, r in pieces:
        u, q = np.asarray(u, dtype=np.float64), np.asarray(q, dtype=np.float64)
        if u.ndim != 2 or q.ndim != 2 or u.shape[1] != q.shape[1]:
            return []
        rv = np.broadcast_to(np.asarray(r, dtype=np.float64), (q.shape[1],))
        for i in range(q.shape[1]):
            per.setdefault(i, []).extend(_step_levels(np.asarray(t, dtype=np.float64), u[:, i], q[:, i],
                                                      float(rv[i])))
    out = []
    for i, steps in sorted(per.items()):
        if not steps:
            continue
        du, dq, var = (np.array(c) for c in zip(*steps))
        suu = float(du @ du)
        slope = float(du @ dq) / suu
        se2 = float((du * du) @ var) / suu**2
        if du.size > 1:
            se2 += float((du * du) @ (dq - slope * du) ** 2) / suu**2 * du.size / (du.size - 1)
        z = slope / math.sqrt(se2) if se2 > 0 else math.copysign(math.inf, slope) if slope else 0.0
        against = np.sign(dq) == -np.sign(du)
        k = int(np.argmax(np.abs(du)))
        out.append(StepSign(i + 1, slope, z, int(du.size), int(against.sum()),
                            float(np.abs(du[against]).sum() / np.abs(du).sum()), (float(du[k]), float(dq[k]))))
    return out


def step_sign_failure(signs: Sequence[StepSign], command_unit: str = "unit") -> str | None:
    """What the step-response sign check finds (:func:`step_signs`): one line with the numbers
    and the likely causes, or ``None`` when no segment clearly bends against its command."""
    bad = [s for s in signs if s.opposite]
    if not bad:
        return None
    unit = command_unit or "unit"
    what = "; ".join(f"segment {s.segment}: a {s.example[0]:+.4g} {unit} step moved q{s.segment} by "
                     f"{s.example[1]:+.4g} rad, slope {s.slope:.3g} rad/{unit} over {s.n_steps} step(s), "
                     f"{s.n_opposite} against, z = {s.z:.1f}" for s in bad)
    cmds = ", ".join(f"[command.{s.segment - 1}]" for s in bad)
    if len(bad) == len(signs):
        cause = ("every segment bends against its command, so the plane normal or the up axis is likely flipped "
                 "(check [arm] plane and [units] up_axis), or the frames are listed in reverse (base -> tip), "
                 f"or every actuator acts with the opposite sign (declare {cmds} scale = -1)")
    else:
        cause = (f"the actuator is likely wired with the opposite sign or has a negative gain (declare {cmds} "
                 "scale = -1), or the frames are listed in the wrong order, or the plane normal / up axis is "
                 "flipped (check [arm] plane and [units] up_axis)")
    return (f"mocap -> q: the step responses have the wrong sign ({what}; a positive command must bend its segment "
            f"towards q > 0): {cause}")

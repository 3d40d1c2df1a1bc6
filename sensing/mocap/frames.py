"""Motion capture to configuration: marker clusters to SE(3), frames to PCC curvatures.

The path is ``markers -> rigid-body poses (SE(3)) -> relative poses -> q``:

* :func:`sensing.mocap.markers.fit_rigid` fits a cluster's known marker layout to the measured
  markers of every frame (:mod:`sensing.mocap.markers`; rotations and poses are in
  :mod:`sensing.mocap.rotations`).
* :func:`planar_curvatures` turns a chain of frames (base + one frame at the end of every segment)
  into the planar degrees of curvature ``q_i`` [rad] of 001 eq. (1): the relative rotation
  between consecutive frames about the normal of the arm's plane, unwrapped over time.
* :func:`curvatures_3d` turns the same chain into the improved 3D parametrisation of 000,
  ``q_i = (dx_i, dy_i, dL_i)`` [m], and :func:`segment_transform_3d` is its inverse.
* :func:`pcc_consistency` says how far the measured segment ends are from where the recovered
  ``q`` puts them, so users see when constant curvature does not hold.
* :func:`configuration_from_recording` does all of it on a :class:`~sensing.io.recording.Recording`.

Frame conventions
-----------------
A frame is a ``(4, 4)`` homogeneous transform from the body to the world (mocap) frame; a pose row
is ``(x, y, z, qx, qy, qz, qw)`` (position, then a unit quaternion, scalar last).  Frame 0 is the
arm's base, frame ``i`` sits at the end of segment ``i`` on the backbone.  The PCC convention
(001 eq. 1) is that every frame's local x axis is the backbone tangent and, for a planar arm, its
local z axis the normal of the arm's plane: the straight arm leaves the base along +x and bends
towards +y for ``q > 0``.  Rigid bodies defined in a mocap program rarely follow this; pass
``straight=(t0_s, t1_s)`` (a stretch where the arm is straight) to
:func:`configuration_from_recording`, or call :func:`straight_calibration`, and constant
body-to-PCC rotations are estimated and applied.  A body origin off the backbone is not corrected.

3D parametrisation (000; Della Santina, Bicchi and Rus, "On an improved state parametrization for
soft robots with piecewise constant curvature")
    A segment with rest length ``L0``, arc length ``L = L0 + dL``, bending angle ``theta`` in a
    bending plane at angle ``phi`` and chambers (or tendons) at distance ``d`` from the backbone
    has ``dx = theta d cos(phi)``, ``dy = theta d sin(phi)``.  Here the bending direction at angle
    ``phi`` is ``cos(phi) y + sin(phi) z`` of the segment's base frame, so ``phi = 0`` is the
    planar arm of 001 and ``q_planar = dx / d``.  The relative pose is
    ``R = exp([w]x)`` with ``w = (0, -dy, dx) / d`` and
    ``p = L (sinc(theta) x + (1 - cos theta)/theta^2 (0, dx, dy)/d)``, smooth through
    ``theta = 0``.

Positions only
--------------
Without orientations (markers too few to fit a body) ``q`` is computed from the chords between
consecutive segment ends: a PCC segment's chord leaves its start at half the bending angle, so
``q_i = 2 (alpha_i - theta_{i-1})`` with ``alpha_i`` the chord direction and ``theta_{i-1}`` the
heading at the segment's start.  This needs the base heading (the base frame's orientation, or a
direction you give); without it the solution is not unique: a heading error ``e`` changes
``q_1`` by ``-2e``, ``q_2`` by ``+2e`` and so on, and chord lengths pin it only to second order
near the straight arm.  Errors of the chord directions also propagate along the chain with
alternating sign, so orientations should be preferred when available.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sensing.mocap.conventions import (
    PCC_MEDIAN_LIMIT,
    PCC_P95_LIMIT,
    PLANE_ANGLE_LIMIT_DEG,
    Q_CHECKS,
    TANGENT_AXES,
    check_frame_order,
    check_position_units,
    detect_tangent_axis,
    orient_normal,
    pcc_residual_failures,
    plane_angle_deg,
    tangent_rotation,
)
from sensing.mocap.markers import UNIT_SCALE, common_clock, gaps_from_mask, scale_of
from sensing.mocap.rotations import (
    matrix_to_quat,
    poses_to_matrices,
    quat_to_matrix,
    rodrigues,
    rotation_log,
    twist_angle,
    wrap_angle,
)
from sysid.checks import as_array, as_vector, check_positive
from sysid.errors import DataError, ParameterError, ShapeError

__all__ = [
    "PCCConsistency",
    "ConfigurationResult",
    "detect_plane",
    "planar_curvatures",
    "planar_curvatures_from_positions",
    "planar_frames",
    "segment_transform_3d",
    "segment_params_3d",
    "curvatures_3d",
    "frames_3d",
    "pcc_consistency",
    "straight_calibration",
    "check_position_units",
    "configuration_from_recording",
]


def _unwrap_columns(q: np.ndarray) -> np.ndarray:
    """``np.unwrap`` along axis 0 of ``(N, k)``, skipping NaN (continuity assumed across gaps)."""
    out = np.array(q, dtype=np.float64, copy=True)
    for j in range(out.shape[1]):
        ok = np.isfinite(out[:, j])
        if ok.sum() > 1:
            out[ok, j] = np.unwrap(out[ok, j])
    return out


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n[np.isfinite(n)] < 1e-12):
        raise ParameterError(f"{name}: a zero vector has no direction; give a non-zero {name}")
    return v / n


# ============================================================ planar arm
def detect_plane(frames: np.ndarray) -> np.ndarray:
    """Normal of the arm's plane from a chain of frames, by SVD.

    The positions of all frames and samples are fitted by a plane (the normal is the direction of
    least spread); if they are (nearly) collinear, as for an arm that never bends, the axes of the
    relative rotations between consecutive frames are used instead (their dominant direction).

    Parameters
    ----------
    frames : (N, F, 4, 4)
        World-frame transforms.

    Returns
    -------
    numpy.ndarray
        ``(3,)`` unit normal.  Its sign is not observable from positions: it is the one on the side
        of the base frame's (frame 0's) +z, the PCC convention, for any base rotation in the world
        (level, vertical, hanging, tilted); only when the base's z lies within 11.5 deg of the plane
        (it does not follow the convention) is the sign chosen so that the normal's largest world
        component is positive, and the normal should then be given explicitly.

    Raises
    ------
    DataError
        If neither positions nor rotations determine a plane.
    """
    t = as_array("frames", frames, (None, 4, 4))
    p = t[..., :3, 3].reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    normal = None
    if p.shape[0] >= 3:
        _, s, vt = np.linalg.svd(p - p.mean(0), full_matrices=False)
        if s.size == 3 and s[1] > 1e-3 * s[0] and s[2] < 0.2 * s[1]:
            normal = vt[2]
    if normal is None and t.ndim == 4 and t.shape[1] > 1:
        r = t[..., :3, :3]
        rel = np.swapaxes(r[:, :-1], -1, -2) @ r[:, 1:]
        # axis in world coordinates: R_{i-1} w_local
        w = np.einsum("nfij,nfj->nfi", r[:, :-1], rotation_log(rel)).reshape(-1, 3)
        w = w[np.all(np.isfinite(w), axis=1)]
        w = w[np.linalg.norm(w, axis=1) > 1e-3]
        if w.shape[0] >= 1:
            _, s, vt = np.linalg.svd(w, full_matrices=False)
            normal = vt[0]
    if normal is None:
        raise DataError("cannot detect the arm's plane: positions are collinear and segments never "
                        "bend; give the plane normal explicitly (plane=(nx, ny, nz))")
    base_z = t[:, 0, :3, 2] if t.ndim == 4 else t[0, :3, 2]
    oriented, cosine = orient_normal(normal, base_z)
    if cosine >= 0.2:
        return oriented
    i = int(np.argmax(np.abs(normal)))
    return normal * np.sign(normal[i])


def _chain_start(base: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Frame at the base whose z is ``normal`` and x the base's x projected into the plane."""
    x = base[..., :3, 0]
    x = x - np.sum(x * normal, axis=-1, keepdims=True) * normal
    x = _unit(x, "base x axis (it is parallel to the plane normal)")
    y = np.cross(normal, x)
    out = np.zeros(base.shape)
    out[..., :3, 0], out[..., :3, 1], out[..., :3, 2] = x, y, normal
    out[..., :3, 3] = base[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def _resolve_normal(frames: np.ndarray, plane: object) -> np.ndarray:
    """``(N, 3)`` unit normal per sample: ``"base"`` (frame 0's z), ``"auto"``, or a 3-vector."""
    if isinstance(plane, str):
        if plane == "base":
            return frames[:, 0, :3, 2]
        if plane == "auto":
            return np.broadcast_to(detect_plane(frames), (frames.shape[0], 3))
        raise ParameterError(f"plane: expected 'base', 'auto' or a normal (nx, ny, nz), got {plane!r}")
    n = _unit(as_array("plane", plane, (3,)), "plane normal")
    return np.broadcast_to(n, (frames.shape[0], 3))


def planar_curvatures(
    frames: np.ndarray,
    *,
    plane: object = "base",
    unwrap: bool = True,
) -> np.ndarray:
    """Planar degrees of curvature from a chain of frames (001 eq. 1).

    ``q_i`` is the twist of the relative rotation between frames ``i-1`` and ``i`` about the arm
    plane's normal (rotation out of the plane is ignored; see :func:`pcc_consistency`).

    Parameters
    ----------
    frames : (N, n+1, 4, 4)
        World transforms of the base and the ``n`` segment ends.
    plane
        ``"base"`` (the base frame's local z axis, per sample: the PCC convention), ``"auto"``
        (:func:`detect_plane`), or a world normal ``(3,)``; its sign sets the sign of ``q``.
    unwrap
        Remove 2 pi jumps over time (for segments bending past +-pi).

    Returns
    -------
    numpy.ndarray
        ``(N, n)`` curvatures [rad]; NaN where either frame is missing.
    """
    t = as_array("frames", frames, (None, 4, 4))
    if t.ndim != 4 or t.shape[1] < 2:
        raise ShapeError(f"frames: expected (N, n+1, 4, 4) with a base and >= 1 segment end, got {t.shape}")
    normal = _unit(_resolve_normal(t, plane), "plane normal")
    r = t[..., :3, :3]
    rel_world = r[:, 1:] @ np.swapaxes(r[:, :-1], -1, -2)  # R_i R_{i-1}^T
    q = twist_angle(rel_world, normal[:, None, :])
    return _unwrap_columns(q) if unwrap else q


def planar_curvatures_from_positions(
    positions: np.ndarray,
    *,
    normal: np.ndarray,
    heading: np.ndarray,
    unwrap: bool = True,
) -> np.ndarray:
    """Planar curvatures from positions only (chords), given the base heading.

    Parameters
    ----------
    positions : (N, n+1, 3)
        Base and segment-end positions [m].
    normal : (3,) or (N, 3)
        World normal of the arm's plane (sets the sign of ``q``).
    heading : (3,) or (N, 3)
        Direction of the backbone tangent at the base (the straight arm's direction).

    Returns
    -------
    numpy.ndarray
        ``(N, n)`` curvatures [rad].  See the module notes: without the heading the answer is not
        unique, and chord-direction errors propagate along the chain with alternating sign.
    """
    p = as_array("positions", positions, (None, 3))
    if p.ndim != 3 or p.shape[1] < 2:
        raise ShapeError(f"positions: expected (N, n+1, 3), got {p.shape}")
    n = _unit(np.broadcast_to(as_array("normal", normal, (3,)), (p.shape[0], 3)), "normal")
    h = np.broadcast_to(as_array("heading", heading, (3,)), (p.shape[0], 3))
    h = h - np.sum(h * n, axis=1, keepdims=True) * n
    h = _unit(h, "heading (it is parallel to the normal)")
    chords = np.diff(p, axis=1)  # (N, n, 3)
    alpha = np.arctan2(np.einsum("nkj,nj->nk", np.cross(h[:, None, :], chords), n),
                       np.einsum("nkj,nj->nk", chords, h))
    q = np.empty(alpha.shape)
    theta = np.zeros(p.shape[0])
    for i in range(alpha.shape[1]):
        q[:, i] = wrap_angle(2.0 * (alpha[:, i] - theta))
        theta = theta + q[:, i]
    return _unwrap_columns(q) if unwrap else q


def _planar_segment(q: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Eq. (1) of 001 embedded in 3D: ``(..., n)`` -> ``(..., n, 4, 4)``."""
    c, s = np.cos(q), np.sin(q)
    t = np.zeros(q.shape + (4, 4))
    t[..., 0, 0], t[..., 0, 1], t[..., 1, 0], t[..., 1, 1] = c, -s, s, c
    t[..., 2, 2] = t[..., 3, 3] = 1.0
    t[..., 0, 3] = length * np.sinc(q / np.pi)  # L sin q / q
    t[..., 1, 3] = length * 0.5 * q * np.sinc(q / (2 * np.pi)) ** 2  # L (1 - cos q)/q
    return t


def planar_frames(q: np.ndarray, lengths: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """Chain 001 eq. (1): the frames of the base and every segment end.

    Parameters
    ----------
    q : (..., n)
        Curvatures [rad].
    lengths : (n,)
        Segment lengths [m].
    base : (..., 4, 4), optional
        Base frame in the world (default identity); the arm lies in its x-y plane.

    Returns
    -------
    numpy.ndarray
        ``(..., n+1, 4, 4)``.
    """
    q = np.asarray(q, dtype=np.float64)
    ell = as_vector("lengths", lengths, q.shape[-1])
    seg = _planar_segment(q, ell)
    return _chain(seg, base)


def _chain(seg: np.ndarray, base: np.ndarray | None) -> np.ndarray:
    lead = seg.shape[:-3]
    n = seg.shape[-3]
    out = np.empty(lead + (n + 1, 4, 4))
    out[..., 0, :, :] = np.eye(4) if base is None else base
    for i in range(n):
        out[..., i + 1, :, :] = out[..., i, :, :] @ seg[..., i, :, :]
    return out


# ============================================================ 3D parametrisation
def segment_transform_3d(q3: np.ndarray, chamber_distance: np.ndarray, rest_length: np.ndarray) -> np.ndarray:
    """Relative pose of a segment in the improved 3D parametrisation of 000.

    Parameters
    ----------
    q3 : (..., n, 3)
        ``(dx, dy, dL)`` per segment [m].
    chamber_distance : (n,)
        ``d`` [m]: distance of the chambers (tendons) from the backbone.
    rest_length : (n,)
        ``L0`` [m].

    Returns
    -------
    numpy.ndarray
        ``(..., n, 4, 4)`` transforms from segment start to segment end (see the module notes).
    """
    q3 = as_array("q3", q3, (None, 3))
    n = q3.shape[-2]
    d = as_vector("chamber_distance", chamber_distance, n)
    ell0 = as_vector("rest_length", rest_length, n)
    dx, dy, dl = q3[..., 0], q3[..., 1], q3[..., 2]
    w = np.stack([np.zeros_like(dx), -dy / d, dx / d], axis=-1)
    th = np.linalg.norm(w, axis=-1)
    t = np.zeros(q3.shape[:-1] + (4, 4))
    t[..., :3, :3] = rodrigues(w)
    ell = ell0 + dl
    b = 0.5 * np.sinc(th / (2 * np.pi)) ** 2  # (1 - cos th)/th^2
    t[..., 0, 3] = ell * np.sinc(th / np.pi)
    t[..., 1, 3] = ell * b * (dx / d)
    t[..., 2, 3] = ell * b * (dy / d)
    t[..., 3, 3] = 1.0
    return t


def segment_params_3d(
    relative: np.ndarray, chamber_distance: np.ndarray, rest_length: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`segment_transform_3d`: ``(dx, dy, dL)`` from relative poses.

    ``(dx, dy)`` come from the relative rotation, ``dL`` from the chord length
    ``|p| = L sin(theta/2)/(theta/2)``.  Valid for bending angles ``theta < pi`` per segment (a
    rotation's angle is only defined modulo 2 pi).  Torsion about the backbone (not a PCC motion) is returned
    separately and ignored.

    Parameters
    ----------
    relative : (..., n, 4, 4)
        Segment-start to segment-end transforms.
    chamber_distance, rest_length : (n,)
        ``d`` and ``L0`` [m].

    Returns
    -------
    q3 : numpy.ndarray
        ``(..., n, 3)`` ``(dx, dy, dL)`` [m].
    torsion : numpy.ndarray
        ``(..., n)`` rotation about the backbone [rad] (0 for a PCC segment).
    """
    t = as_array("relative", relative, (None, 4, 4))
    n = t.shape[-3]
    d = as_vector("chamber_distance", chamber_distance, n)
    ell0 = as_vector("rest_length", rest_length, n)
    w = rotation_log(t[..., :3, :3])
    dx, dy = d * w[..., 2], -d * w[..., 1]
    th = np.hypot(w[..., 1], w[..., 2])
    chord = np.linalg.norm(t[..., :3, 3], axis=-1)
    ell = chord / np.sinc(th / (2 * np.pi))
    return np.stack([dx, dy, ell - ell0], axis=-1), w[..., 0]


def curvatures_3d(
    frames: np.ndarray, chamber_distance: np.ndarray, rest_length: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The 3D parametrisation ``(dx_i, dy_i, dL_i)`` from a chain of frames.

    Parameters
    ----------
    frames : (N, n+1, 4, 4)
        World transforms of the base and the segment ends (PCC convention: local x tangent).
    chamber_distance, rest_length : (n,)
        ``d`` and ``L0`` [m].

    Returns
    -------
    q3 : numpy.ndarray
        ``(N, n, 3)`` [m].
    torsion : numpy.ndarray
        ``(N, n)`` [rad].
    """
    t = as_array("frames", frames, (None, 4, 4))
    if t.ndim != 4 or t.shape[1] < 2:
        raise ShapeError(f"frames: expected (N, n+1, 4, 4), got {t.shape}")
    rel = _relative(t)
    return segment_params_3d(rel, chamber_distance, rest_length)


def frames_3d(q3: np.ndarray, chamber_distance: np.ndarray, rest_length: np.ndarray,
              base: np.ndarray | None = None) -> np.ndarray:
    """Chain :func:`segment_transform_3d`: ``(..., n, 3)`` -> frames ``(..., n+1, 4, 4)``."""
    return _chain(segment_transform_3d(q3, chamber_distance, rest_length), base)


def _relative(t: np.ndarray) -> np.ndarray:
    """``T_{i-1}^{-1} T_i`` for a chain ``(N, n+1, 4, 4)`` -> ``(N, n, 4, 4)``."""
    r0 = t[:, :-1, :3, :3]
    rt = np.swapaxes(r0, -1, -2)
    out = np.zeros(t[:, 1:].shape)
    out[..., :3, :3] = rt @ t[:, 1:, :3, :3]
    out[..., :3, 3] = np.einsum("nkij,nkj->nki", rt, t[:, 1:, :3, 3] - t[:, :-1, :3, 3])
    out[..., 3, 3] = 1.0
    return out


# ============================================================ consistency
@dataclass(frozen=True, eq=False)
class PCCConsistency:
    """How well constant curvature explains the measured frames.

    Attributes
    ----------
    error_m : (N, n)
        Distance [m] between each measured segment end and the one predicted by chaining the
        recovered ``q`` from the measured base (errors accumulate along the arm).
    local_error_m : (N, n)
        Distance [m] between each measured segment end and the one predicted from the measured
        start of that segment and its own ``q`` (tests each segment alone).
    median_m, p95_m, max_m : (n,)
        Summaries of ``error_m`` per segment over the valid samples [m].
    local_median_m, local_p95_m, local_max_m : (n,)
        The same for ``local_error_m``.
    """

    error_m: np.ndarray
    local_error_m: np.ndarray
    median_m: np.ndarray = field(init=False)
    p95_m: np.ndarray = field(init=False)
    max_m: np.ndarray = field(init=False)
    local_median_m: np.ndarray = field(init=False)
    local_p95_m: np.ndarray = field(init=False)
    local_max_m: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        for prefix, arr in (("", self.error_m), ("local_", self.local_error_m)):
            stats = _summary(arr)
            for key, val in zip(("median_m", "p95_m", "max_m"), stats):
                object.__setattr__(self, prefix + key, val)

    def table(self) -> str:
        """A small text table [mm] for reports."""
        rows = ["segment  median_mm  p95_mm  max_mm  local_median_mm  local_p95_mm  local_max_mm"]
        for i in range(self.median_m.size):
            rows.append(f"{i + 1:7d}  {1e3 * self.median_m[i]:9.2f}  {1e3 * self.p95_m[i]:6.2f}  "
                        f"{1e3 * self.max_m[i]:6.2f}  {1e3 * self.local_median_m[i]:15.2f}  "
                        f"{1e3 * self.local_p95_m[i]:12.2f}  {1e3 * self.local_max_m[i]:12.2f}")
        return "\n".join(rows)


def _summary(err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = err.shape[1]
    med, p95, mx = (np.full(n, np.nan) for _ in range(3))
    for i in range(n):
        e = err[:, i][np.isfinite(err[:, i])]
        if e.size:
            med[i], p95[i], mx[i] = np.median(e), np.percentile(e, 95), e.max()
    return med, p95, mx


def pcc_consistency(
    frames: np.ndarray,
    q: np.ndarray,
    lengths: np.ndarray,
    *,
    plane: object = "base",
) -> PCCConsistency:
    """Distances between measured segment ends and those the recovered planar ``q`` predicts.

    Parameters
    ----------
    frames : (N, n+1, 4, 4)
        Measured world frames (base first).
    q : (N, n)
        Curvatures [rad] (e.g. from :func:`planar_curvatures`).
    lengths : (n,)
        Segment lengths [m].
    plane
        As in :func:`planar_curvatures`.

    Returns
    -------
    PCCConsistency
    """
    t = as_array("frames", frames, (None, 4, 4))
    q = as_array("q", q, (t.shape[1] - 1,))
    ell = as_vector("lengths", lengths, q.shape[1])
    normal = _unit(_resolve_normal(t, plane), "plane normal")
    start = _chain_start(t[:, 0], normal)
    chained = planar_frames(q, ell, start)
    err = np.linalg.norm(chained[:, 1:, :3, 3] - t[:, 1:, :3, 3], axis=-1)
    local_start = _chain_start(t[:, :-1], normal[:, None, :])
    seg = _planar_segment(q, ell)
    pred = local_start[..., :3, 3] + np.einsum("nkij,nkj->nki", local_start[..., :3, :3], seg[..., :3, 3])
    local = np.linalg.norm(pred - t[:, 1:, :3, 3], axis=-1)
    return PCCConsistency(error_m=err, local_error_m=local)


def straight_calibration(frames: np.ndarray, *, plane: object = "auto", model: str = "planar") -> np.ndarray:
    """Constant body-to-PCC rotations from samples where the arm is straight.

    For every frame ``j`` a rotation ``C_j`` is found such that ``R_j C_j`` has its x axis along
    the straight arm (base to last frame) and, for the planar model, its z axis along the plane
    normal; for the 3D model the y, z axes follow the base body's (turned minimally).  Apply with
    ``frames[..., :3, :3] @ C``.

    Parameters
    ----------
    frames : (N, F, 4, 4)
        Samples of the straight arm (NaN samples ignored).
    plane
        Normal for the planar model (``"auto"`` needs bending data elsewhere, so prefer the
        normal here; ``"base"`` is not meaningful before calibration).
    model
        ``"planar"`` or ``"3d"``.

    Returns
    -------
    numpy.ndarray
        ``(F, 3, 3)`` rotations.
    """
    t = as_array("frames", frames, (None, 4, 4))
    ok = np.all(np.isfinite(t.reshape(t.shape[0], -1)), axis=1)
    if not ok.any():
        raise DataError("straight calibration: no sample has every frame; choose a stretch where all "
                        "bodies are seen")
    t = t[ok]
    p = t[..., :3, 3].mean(0)
    tangent = _unit(p[-1] - p[0], "straight direction (first and last frame coincide)")
    q = matrix_to_quat(t[..., :3, :3])
    q = q * np.sign(np.sum(q * q[:1], axis=-1, keepdims=True))
    r_mean = quat_to_matrix(q.mean(0))  # (F, 3, 3) chordal mean of each body's rotation
    if model == "planar":
        if isinstance(plane, str):
            raise ParameterError("straight calibration: give the plane normal as (nx, ny, nz); it "
                                 "cannot be detected from a straight arm")
        n = _unit(as_array("plane", plane, (3,)), "plane normal")
        x = _unit(tangent - (tangent @ n) * n, "straight direction (parallel to the normal)")
        target = np.stack([x, np.cross(n, x), n], axis=1)
    elif model == "3d":
        rb = r_mean[0]
        x0 = rb[:, 0]
        axis = np.cross(x0, tangent)
        ang = np.arctan2(np.linalg.norm(axis), x0 @ tangent)
        w = _unit(axis, "axis") * ang if np.linalg.norm(axis) > 1e-12 else np.zeros(3)
        target = rodrigues(w) @ rb
    else:
        raise ParameterError(f"model: expected 'planar' or '3d', got {model!r}")
    return np.swapaxes(r_mean, -1, -2) @ target


# ============================================================ recording level
@dataclass(frozen=True, eq=False)
class ConfigurationResult:
    """Configuration recovered from mocap frames.

    Attributes
    ----------
    q : Channel
        ``"continuous"``; planar: ``(N, n)`` [rad], fields ``q1..qn``; 3D: ``(N, 3n)`` [m],
        fields ``dx1, dy1, dL1, ...``.  NaN where a frame was missing.
    pcc_error : Channel
        ``(N, n)`` [m]: :attr:`PCCConsistency.error_m` (planar) or the distance between the
        measured segment end and the one predicted from its start (3D).
    torsion : Channel or None
        3D only: rotation about the backbone [rad] (0 for PCC).
    consistency : PCCConsistency
        The summaries.
    gaps : tuple of Gap
        Where ``q`` is missing and why.
    calibration : (F, 3, 3) or None
        Body-to-PCC rotations applied (from ``straight``).
    plane_normal : (3,) or None
        World normal used (planar, when not per-sample ``"base"``).
    chord_ratio : float
        Median chord/length ratio found by the unit check.
    tangent_axis : str
        The body axis taken as the backbone tangent (declared or detected;
        :func:`sensing.mocap.conventions.tangent_rotation`); ``"x"`` after a straight calibration.
    """

    q: Channel
    pcc_error: Channel
    torsion: Channel | None
    consistency: PCCConsistency
    gaps: tuple[Gap, ...]
    calibration: np.ndarray | None
    plane_normal: np.ndarray | None
    chord_ratio: float
    name: str = "q"
    tangent_axis: str = "x"

    def channels(self) -> dict[str, Channel]:
        """Channels to add to a recording: ``name``, ``name/pcc_error`` (and ``name/torsion``)."""
        out = {self.name: self.q, f"{self.name}/pcc_error": self.pcc_error}
        if self.torsion is not None:
            out[f"{self.name}/torsion"] = self.torsion
        return out


def _fail(message: str, mode: str) -> None:
    """Raise or warn, as the check mode says (``"error"`` / ``"warn"``)."""
    if mode == "error":
        raise DataError(message)
    warnings.warn(message, stacklevel=3)


def _with_tangent(tf: np.ndarray, axis: str, base_measured: bool) -> np.ndarray:
    """Frames with the bodies turned so that their PCC x is the body's ``axis`` (world base kept)."""
    out = tf.copy()
    first = 0 if base_measured else 1
    out[:, first:, :3, :3] = out[:, first:, :3, :3] @ tangent_rotation(axis)
    return out


def _q_core(tf: np.ndarray, ell: np.ndarray, plane: object, model: str, d: np.ndarray | None,
            positions_only: bool) -> tuple[np.ndarray, PCCConsistency, np.ndarray | None, np.ndarray | None]:
    """``q`` ``(N, n)`` or ``(N, 3n)``, its consistency, the world normal used (planar, or None) and torsion (3D)."""
    n = ell.size
    if model == "planar":
        normal_out = None if isinstance(plane, str) else _unit(np.asarray(plane, dtype=np.float64), "plane normal")
        if positions_only:
            normal_vec = tf[:, 0, :3, 2] if normal_out is None else normal_out
            q = np.full((tf.shape[0], n), np.nan)
            ok = np.all(np.isfinite(tf[:, 0, :3, :3].reshape(-1, 9)), axis=1)
            if ok.any():
                nv = normal_vec[ok] if normal_out is None else normal_out
                q[ok] = planar_curvatures_from_positions(tf[ok][..., :3, 3], normal=nv,
                                                         heading=tf[ok, 0, :3, 0], unwrap=False)
            q = _unwrap_columns(q)
        else:
            q = planar_curvatures(tf, plane=plane if normal_out is None else normal_out)
        cons = pcc_consistency(tf, q, ell, plane=plane if normal_out is None else normal_out)
        return q, cons, normal_out, None
    assert d is not None
    q3, tors = curvatures_3d(tf, d, ell)
    pred = frames_3d(q3, d, ell, tf[:, 0])
    err = np.linalg.norm(pred[:, 1:, :3, 3] - tf[:, 1:, :3, 3], axis=-1)
    rel_pred = segment_transform_3d(q3, d, ell)
    rel = _relative(tf)
    local = np.linalg.norm(
        np.einsum("nkij,nkj->nki", tf[:, :-1, :3, :3], rel_pred[..., :3, 3] - rel[..., :3, 3]), axis=-1)
    return q3.reshape(q3.shape[0], 3 * n), PCCConsistency(error_m=err, local_error_m=local), None, tors


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in np.asarray(v) + 0.0) + ")"


def _problems(tf: np.ndarray, ell: np.ndarray, cons: PCCConsistency, normal_out: np.ndarray | None,
              model: str, base_measured: bool) -> list[tuple[str, str]]:
    """What the plane check (planar) and the local PCC residual find: ``(measured, default cause)``."""
    generic = ("the frames do not follow constant curvature with these axes; check [units] up_axis, the "
               "quaternion order, or give [arm] straight_s (a stretch where the arm is straight)")
    out = []
    if model == "planar":
        if normal_out is not None:
            nrm = normal_out
        else:
            z = tf[:, 0, :3, 2]
            z = z[np.all(np.isfinite(z), axis=1)]
            nrm = _unit(np.median(z, axis=0), "base z") if z.size else None
        first = 0 if base_measured else 1
        pa = None if nrm is None else plane_angle_deg(nrm, tf[:, first:, :3, 3])
        if pa is not None and pa[0] > PLANE_ANGLE_LIMIT_DEG:
            head = (f"the plane normal used {_vec(nrm)} is {pa[0]:.0f} deg from the plane the frames lie in "
                    f"(normal {_vec(pa[1])}, limit {PLANE_ANGLE_LIMIT_DEG:.0f} deg)")
            if normal_out is not None:
                out.append((head, 'check [units] up_axis and [arm] plane (plane = "detect" finds it)'))
            else:
                out.append((head, "the base body's z is not the plane normal; declare [arm] tangent_axis, "
                                  'plane = "detect", or give [arm] straight_s (a stretch where the arm is straight)'))
    fails = pcc_residual_failures(cons.local_error_m, ell)
    if fails and not out:
        seg, med, p95, length = fails[0]
        out.append((f"segment {seg}: PCC residual median {1e3 * med:.1f} mm ({100 * med / length:.0f} % of its "
                    f"{1e3 * length:.0f} mm length, limit {100 * PCC_MEDIAN_LIMIT:.0f} %), 95th percentile "
                    f"{1e3 * p95:.1f} mm (limit {100 * PCC_P95_LIMIT:.0f} %)", generic))
    return out


def _self_check(tf_raw: np.ndarray, tf: np.ndarray, ell: np.ndarray, cons: PCCConsistency, plane: object,
                normal_out: np.ndarray | None, model: str, d: np.ndarray | None, positions_only: bool,
                base_measured: bool, mode: str, tangent_used: str, calibrated: bool) -> None:
    """The plane (planar arms) and the local PCC residual; raise or warn with the likely cause."""
    found = _problems(tf, ell, cons, normal_out, model, base_measured)
    if not found:
        return
    head, cause = found[0]
    if calibrated:
        cause += "; the straight_s stretch must be one where the arm is straight"
    else:
        cause = _diagnose(tf_raw, ell, plane, model, d, positions_only, base_measured, tangent_used) or cause
    _fail(f"mocap -> q: {head}: {cause}; [arm] q_checks = \"warn\" (or --no-q-checks) goes on regardless", mode)


def _diagnose(tf_raw: np.ndarray, ell: np.ndarray, plane: object, model: str, d: np.ndarray | None,
              positions_only: bool, base_measured: bool, tangent_used: str) -> str | None:
    """The likely cause of a failed check: the first convention change after which every check passes."""
    from sysid.errors import SoftarmError

    raw = tf_raw[np.unique(np.linspace(0, tf_raw.shape[0] - 1, min(tf_raw.shape[0], 1000)).astype(int))]
    first = 0 if base_measured else 1

    def passes(tfx: np.ndarray) -> bool:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pl = detect_plane(tfx) if isinstance(plane, str) and plane == "auto" else plane
                _, c, nrm, _ = _q_core(tfx, ell, pl, model, d, positions_only)
        except SoftarmError:
            return False
        ok = np.isfinite(c.local_error_m).any(axis=0)
        return bool(ok.all()) and not _problems(tfx, ell, c, nrm, model, base_measured)

    for shift, order in ((-1, "wxyz"), (1, "xyzw")):
        tfx = raw.copy()
        quat = np.roll(matrix_to_quat(raw[:, first:, :3, :3]), shift, axis=-1)
        tfx[:, first:, :3, :3] = quat_to_matrix(quat)
        if passes(tfx):
            return (f"the quaternions read in another order fit constant curvature; set [units] quaternion_order "
                    f'= "{order}" (or name the quaternion columns)')
    for axis in TANGENT_AXES:
        if axis != tangent_used and passes(_with_tangent(raw, axis, base_measured)):
            return f'the bodies\' tangent is their {axis} axis, not {tangent_used}; declare [arm] tangent_axis = "{axis}"'
    rev = raw.copy()
    rev[:, first:] = raw[:, first:][:, ::-1]
    if any(passes(_with_tangent(rev, a, base_measured)) for a in ("x", "-x")):
        return "the frames look listed tip -> base; list [frame.0] (base) to the tip"
    return None


def configuration_from_recording(
    recording: Recording,
    frames: Sequence[str],
    lengths: Sequence[float] | np.ndarray,
    *,
    plane: object = "base",
    model: Literal["planar", "3d"] = "planar",
    chamber_distance: Sequence[float] | float | None = None,
    positions_only: bool = False,
    position_unit: str | None = None,
    straight: tuple[float, float] | None = None,
    max_gap_s: float | None = None,
    name: str = "q",
    tangent_axis: str = "detect",
    check: str = "error",
) -> ConfigurationResult:
    """Configuration channel(s) from the pose channels of a recording.

    Parameters
    ----------
    recording
        Holds one pose channel (kind ``"pose"``, fields :data:`~sensing.mocap.rotations.POSE_FIELDS`) per frame.
    frames
        Channel names: the base then every segment end (``n + 1`` names), or only the ``n``
        segment ends (the base is then the world frame, identity).
    lengths : (n,)
        Segment (rest) lengths [m].
    plane
        Planar model: ``"base"`` (the base's local z; with an identity base, world z), ``"auto"``
        or a world normal ``(3,)``.
    model
        ``"planar"`` (001) or ``"3d"`` (000, needs ``chamber_distance``).
    chamber_distance : (n,) or float
        ``d`` [m] for the 3D model.
    positions_only
        Planar: use only positions (chords) and the base heading (see the module notes).
    position_unit
        ``"m"``, ``"mm"`` or ``"cm"``; default: the channels' unit (else metres).
    straight
        ``(t0_s, t1_s)`` [s] on the recording's clock (as in ``Channel.t_s``) where the arm is
        straight: constant body-to-PCC rotations are estimated there and applied throughout.
    max_gap_s
        A pose farther than this [s] from a stamp of the common clock is not used there (default:
        0.4 of the median interval, :func:`~sensing.mocap.markers.common_clock`); frames missing at a stamp make the
        affected ``q`` NaN there, never interpolated.
    name
        Name of the configuration channel.
    tangent_axis
        The bodies' axis along the backbone tangent: one of
        :data:`~sensing.mocap.conventions.TANGENT_AXES` (the other axes follow by
        :func:`~sensing.mocap.conventions.tangent_rotation`), or ``"detect"``: the body axis best
        aligned with the segments' chords (:func:`~sensing.mocap.conventions.detect_tangent_axis`),
        used with a warning when it is not x.  Not used with ``straight`` (the calibration sets it).
    check
        What a failed self-check does (frame order, the plane of a planar arm, the local PCC
        residual against :data:`~sensing.mocap.conventions.PCC_MEDIAN_LIMIT` and
        :data:`~sensing.mocap.conventions.PCC_P95_LIMIT`): ``"error"`` raises
        :class:`~sysid.errors.DataError` naming the likely cause, ``"warn"`` warns, ``"off"``.

    Returns
    -------
    ConfigurationResult

    Raises
    ------
    DataError
        With ``check="error"``: units, frame order, plane or PCC residual do not fit (one line with
        the numbers and the likely cause: up axis, quaternion order, frame order, tangent axis,
        missing straight calibration).
    """
    names = list(frames)
    ell = np.asarray(lengths, dtype=np.float64).ravel()
    check_positive("lengths", ell, unit="m")
    n = ell.size
    if len(names) == n + 1:
        base_measured = True
    elif len(names) == n:
        base_measured = False
    else:
        raise ParameterError(f"frames: got {len(names)} names for {n} segment lengths; give the base "
                             f"and {n} segment ends ({n + 1} names) or only the {n} ends")
    chans = [recording[c] for c in names]
    for c, cname in zip(chans, names):
        if c.kind != "pose" or c.width < 7:
            raise DataError(f"channel {cname!r} is not a pose channel (kind {c.kind!r}, {c.width} "
                            "columns); fit marker clusters first (sensing.mocap.markers.cluster_poses)")
    t_ns, poses = common_clock(chans, max_gap_s)
    poses = poses[..., :7]
    unit = position_unit or (chans[0].unit if chans[0].unit in UNIT_SCALE else "m")
    poses[..., :3] *= scale_of(unit)
    tf = poses_to_matrices(poses)
    if not base_measured:
        base = np.broadcast_to(np.eye(4), (tf.shape[0], 1, 4, 4))
        tf = np.concatenate([base, tf], axis=1)
    ratio = check_position_units(tf[..., :3, 3], ell, position_unit=unit, base_measured=base_measured)
    if check not in Q_CHECKS:
        raise ParameterError(f"check: expected one of {', '.join(Q_CHECKS)}, got {check!r}")
    if model not in ("planar", "3d"):
        raise ParameterError(f"model: expected 'planar' or '3d', got {model!r}")
    d = None
    if model == "3d":
        if chamber_distance is None:
            raise ParameterError("model='3d' needs chamber_distance=d [m] (distance of the chambers or "
                                 "tendons from the backbone), one value or one per segment")
        d = as_vector("chamber_distance", chamber_distance, n)
        check_positive("chamber_distance", d, unit="m")
    if check != "off":
        order = check_frame_order(tf[..., :3, 3], ell, base_measured=base_measured)
        if order is not None:
            _fail(f"mocap -> q: {order}", check)
    tf_raw = tf.copy()
    tangent_used = "x"
    if tangent_axis != "detect":
        tangent_used = tangent_axis
        tf = _with_tangent(tf, tangent_axis, base_measured)
    elif straight is None:
        found = detect_tangent_axis(tf, base_measured=base_measured)
        if found.usable and found.axis != "x":
            tangent_used = found.axis
            tf = _with_tangent(tf, found.axis, base_measured)
            also = " (or the frames are listed tip -> base)" if found.axis == "-x" else ""
            warnings.warn(f"mocap -> q: the bodies' backbone tangent is their {found.axis} axis (chords within "
                          f"{np.degrees(np.arccos(min(found.alignment, 1.0))):.0f} deg of it){also}; using it: "
                          f'declare [arm] tangent_axis = "{found.axis}" to confirm', stacklevel=2)
    calib = None
    if straight is not None:
        m = (t_ns >= round(straight[0] * 1e9)) & (t_ns <= round(straight[1] * 1e9))
        if not m.any():
            raise DataError(f"straight={straight}: no frame sample in that time range [s]; the "
                            f"recording spans {t_ns[0] * 1e-9:.3f}..{t_ns[-1] * 1e-9:.3f} s")
        calib_plane = plane if not isinstance(plane, str) else None
        if model == "planar" and calib_plane is None:
            if plane == "auto":
                calib_plane = detect_plane(tf)
                if base_measured and orient_normal(calib_plane, tf[:, 0, :3, 2])[1] < 0.2:
                    warnings.warn(f"mocap -> q: the base body's z lies in the arm's plane, so it does not set the "
                                  f"sign of q; using the normal {_vec(calib_plane)}: give [arm] plane = [nx, ny, nz] "
                                  "(q > 0 bends counter-clockwise about it)", stacklevel=2)
            elif not base_measured:
                calib_plane = np.array([0.0, 0.0, 1.0])
            else:
                raise ParameterError("straight calibration with plane='base' is circular; give the "
                                     "plane normal (nx, ny, nz) or plane='auto'")
        calib = straight_calibration(tf[m], plane=calib_plane, model=model)
        if not base_measured:
            calib[0] = np.eye(3)
        tf[..., :3, :3] = tf[..., :3, :3] @ calib
        if model == "planar":
            plane = calib_plane
        tangent_used = "x"
    src = "mocap:" + ",".join(names)
    missing = ~np.all(np.isfinite(tf.reshape(tf.shape[0], -1)), axis=1)
    if model == "planar" and isinstance(plane, str) and plane == "auto":
        plane = detect_plane(tf)
    if not base_measured and isinstance(plane, str) and plane == "base":
        plane = np.array([0.0, 0.0, 1.0])
    q, cons, normal_out, tors = _q_core(tf, ell, plane, model, d, positions_only)
    if check != "off":
        _self_check(tf_raw, tf, ell, cons, plane, normal_out, model, d, positions_only, base_measured,
                    check, tangent_used, straight is not None)
    torsion_ch = None
    if model == "planar":
        fields = tuple(f"q{i + 1}" for i in range(n))
        q_ch = Channel(t_ns, q, unit="rad", source=src, fields=fields, kind="continuous")
    else:
        fields = tuple(f"{k}{i + 1}" for i in range(n) for k in ("dx", "dy", "dL"))
        q_ch = Channel(t_ns, q, unit="m", source=src, fields=fields, kind="continuous")
        torsion_ch = Channel(t_ns, tors, unit="rad", source=src,
                             fields=tuple(f"torsion{i + 1}" for i in range(n)), kind="continuous")
    err = cons.error_m
    err_ch = Channel(t_ns, err, unit="m", source=src, fields=tuple(f"e{i + 1}" for i in range(n)),
                     kind="continuous")
    q_missing = ~np.all(np.isfinite(q_ch.values), axis=1)
    gaps = tuple(gaps_from_mask(name, t_ns, q_missing | missing, "frame missing"))
    return ConfigurationResult(q=q_ch, pcc_error=err_ch, torsion=torsion_ch, consistency=cons,
                               gaps=gaps, calibration=calib, plane_normal=normal_out,
                               chord_ratio=ratio, name=name, tangent_axis=tangent_used)

"""Motion capture to configuration: marker clusters to SE(3), frames to PCC curvatures.

The path is ``markers -> rigid-body poses (SE(3)) -> relative poses -> q``:

* :func:`fit_rigid` fits a cluster's known marker layout to the measured markers of every frame
  (Kabsch/Umeyama least squares with a reflection guard, vectorised over frames) and reports the
  RMS residual; frames with fewer than 3 markers, collinear markers or a residual above a
  threshold become missing (NaN), with the reason recorded.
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

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sysid._validation import as_array, as_vector, check_positive
from sysid.errors import DataError, ParameterError, ShapeError

__all__ = [
    "RigidFit",
    "homogeneous",
    "MarkerCluster",
    "MarkerPoses",
    "PCCConsistency",
    "ConfigurationResult",
    "quat_to_matrix",
    "matrix_to_quat",
    "poses_to_matrices",
    "matrices_to_poses",
    "rotation_log",
    "twist_angle",
    "fit_rigid",
    "cluster_poses",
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
    "gaps_from_mask",
    "common_clock",
    "POSE_FIELDS",
]

POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
_UNIT_SCALE = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}


# ============================================================ rotations and poses
def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions ``[qx, qy, qz, qw]``.

    Parameters
    ----------
    quat : (..., 4)
        Quaternions, scalar last; normalised here (NaN stays NaN).

    Returns
    -------
    numpy.ndarray
        ``(..., 3, 3)`` rotation matrices.
    """
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Quaternions ``[qx, qy, qz, qw]`` (``qw >= 0``) from rotation matrices.

    Shepperd's method: the largest of the four squared components is computed from the diagonal
    and the others from off-diagonal sums, so the result is accurate for every rotation.

    Parameters
    ----------
    rot : (..., 3, 3)
        Rotation matrices (NaN rows give NaN quaternions).

    Returns
    -------
    numpy.ndarray
        ``(..., 4)`` unit quaternions.
    """
    r = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([m00, m11, m22, tr], axis=-1)
    k = np.argmax(np.nan_to_num(cand, nan=-np.inf), axis=-1)
    out = np.empty(r.shape[:-2] + (4,))
    with np.errstate(invalid="ignore", divide="ignore"):
        # k = 3: w largest
        s = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2.0
        qw = np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s, (r[..., 0, 2] - r[..., 2, 0]) / s,
                       (r[..., 1, 0] - r[..., 0, 1]) / s, 0.25 * s], axis=-1)
        s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2.0
        qx = np.stack([0.25 * s, (r[..., 0, 1] + r[..., 1, 0]) / s, (r[..., 0, 2] + r[..., 2, 0]) / s,
                       (r[..., 2, 1] - r[..., 1, 2]) / s], axis=-1)
        s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 0.0)) * 2.0
        qy = np.stack([(r[..., 0, 1] + r[..., 1, 0]) / s, 0.25 * s, (r[..., 1, 2] + r[..., 2, 1]) / s,
                       (r[..., 0, 2] - r[..., 2, 0]) / s], axis=-1)
        s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 0.0)) * 2.0
        qz = np.stack([(r[..., 0, 2] + r[..., 2, 0]) / s, (r[..., 1, 2] + r[..., 2, 1]) / s, 0.25 * s,
                       (r[..., 1, 0] - r[..., 0, 1]) / s], axis=-1)
    out[:] = np.where((k == 0)[..., None], qx, np.where((k == 1)[..., None], qy,
                                                         np.where((k == 2)[..., None], qz, qw)))
    out = np.where(out[..., 3:4] < 0, -out, out)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def homogeneous(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` homogeneous transforms from rotations ``(..., 3, 3)`` and positions ``(..., 3)`` [m]."""
    t = np.zeros(np.shape(position)[:-1] + (4, 4))
    t[..., :3, :3] = rotation
    t[..., :3, 3] = position
    t[..., 3, 3] = 1.0
    return t


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """Homogeneous transforms from pose rows ``(x, y, z, qx, qy, qz, qw)``.

    Parameters
    ----------
    poses : (..., 7)
        Position [m] and quaternion (scalar last).

    Returns
    -------
    numpy.ndarray
        ``(..., 4, 4)``; NaN where the pose is NaN.
    """
    p = as_array("poses", poses, (7,), hint="rows are (x, y, z, qx, qy, qz, qw)")
    return homogeneous(quat_to_matrix(p[..., 3:7]), p[..., :3])


def matrices_to_poses(frames: np.ndarray) -> np.ndarray:
    """Pose rows ``(x, y, z, qx, qy, qz, qw)`` from homogeneous transforms ``(..., 4, 4)``."""
    t = as_array("frames", frames, (4, 4))
    return np.concatenate([t[..., :3, 3], matrix_to_quat(t[..., :3, :3])], axis=-1)


def rotation_log(rot: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis times angle [rad], angle in [0, pi]) of rotation matrices.

    Parameters
    ----------
    rot : (..., 3, 3)

    Returns
    -------
    numpy.ndarray
        ``(..., 3)``; exact and smooth through the identity (no 0/0).
    """
    q = matrix_to_quat(rot)
    v, w = q[..., :3], q[..., 3]
    nv = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(nv, w)
    # angle / |v| -> 2 / w as |v| -> 0 (w >= 0 from matrix_to_quat)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(nv > 1e-12, angle / np.where(nv > 1e-12, nv, 1.0), 2.0 / np.maximum(w, 1e-300))
    return v * scale[..., None]


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """``exp([w]x)`` for rotation vectors ``w`` ``(..., 3)`` -> ``(..., 3, 3)``, smooth at 0."""
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    a = np.sinc(th / np.pi)  # sin(th)/th
    b = 0.5 * np.sinc(th / (2 * np.pi)) ** 2  # (1 - cos th)/th^2
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2] = -w[..., 2], w[..., 1]
    k[..., 1, 0], k[..., 1, 2] = w[..., 2], -w[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -w[..., 1], w[..., 0]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def twist_angle(rot: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle [rad] of the twist of ``rot`` about ``axis`` (swing-twist decomposition).

    For a rotation about ``axis`` this is its angle; for a general rotation it is the angle of
    the closest rotation about ``axis`` (the part a planar model can represent).

    Parameters
    ----------
    rot : (..., 3, 3)
        Rotation matrices.
    axis : (..., 3)
        Unit axes (broadcast against ``rot``'s leading dimensions).

    Returns
    -------
    numpy.ndarray
        ``(...)`` angles in (-pi, pi].
    """
    q = matrix_to_quat(rot)
    proj = np.sum(q[..., :3] * np.asarray(axis, dtype=np.float64), axis=-1)
    return _wrap(2.0 * np.arctan2(proj, q[..., 3]))


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a)))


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


# ============================================================ markers -> SE(3)
@dataclass(frozen=True, eq=False)
class RigidFit:
    """Per-frame least-squares rigid fit of a marker cluster.

    Attributes
    ----------
    rotation : (N, 3, 3)
        Body-to-world rotation (NaN where missing).
    position : (N, 3)
        Body origin in the world [m] (NaN where missing).
    rms_m : (N,)
        RMS distance [m] between the measured markers and the fitted layout (NaN where fewer
        than 3 markers).
    n_markers : (N,)
        Number of markers used.
    valid : (N,)
        True where the pose is usable.
    reason : (N,)
        ``""`` where valid, else why the frame is missing (``"fewer than 3 markers"``,
        ``"collinear markers"``, ``"residual above max_rms_m"``).
    """

    rotation: np.ndarray
    position: np.ndarray
    rms_m: np.ndarray
    n_markers: np.ndarray
    valid: np.ndarray
    reason: np.ndarray

    @property
    def frames(self) -> np.ndarray:
        """``(N, 4, 4)`` homogeneous transforms (NaN where missing)."""
        return homogeneous(self.rotation, self.position)

    @property
    def missing(self) -> dict[str, np.ndarray]:
        """Reason -> indices of the frames missing for that reason."""
        out: dict[str, np.ndarray] = {}
        for r in np.unique(self.reason[~self.valid]):
            out[str(r)] = np.flatnonzero(self.reason == r)
        return out


def fit_rigid(
    model: np.ndarray,
    measured: np.ndarray,
    *,
    max_rms_m: float | None = None,
) -> RigidFit:
    """Fit a marker layout to measured markers, frame by frame (Kabsch/Umeyama, no scale).

    Minimises ``sum_k |R a_k + p - b_k|^2`` over the valid markers of each frame; the reflection
    guard (``diag(1, 1, sign det)``) keeps ``R`` a proper rotation.

    Parameters
    ----------
    model : (k, 3)
        Marker positions in the body frame [m] (the cluster's known layout).
    measured : (N, k, 3)
        Measured marker positions in the world [m]; NaN marks an occluded marker.
    max_rms_m
        Frames whose RMS residual exceeds this [m] become missing (a swapped or ghost marker).

    Returns
    -------
    RigidFit
    """
    a = as_array("model", model, (None, 3), hint="one row (x, y, z) [m] per marker")
    if a.ndim != 2:
        raise ShapeError(f"model: expected (k, 3), got {a.shape}")
    k = a.shape[0]
    b = as_array("measured", measured, (k, 3), hint=f"expected (N, {k}, 3): frames x markers x xyz")
    if b.ndim == 2:
        b = b[None]
    if b.ndim != 3:
        raise ShapeError(f"measured: expected (N, {k}, 3), got {b.shape}")
    if k < 3:
        raise ParameterError(f"model: a rigid body needs at least 3 markers, got {k}")
    sv = np.linalg.svd(a - a.mean(0), compute_uv=False)
    if sv[1] < 1e-9 * max(sv[0], 1e-300):
        raise ParameterError("model: the markers are collinear, so rotation about their line is "
                             "undetermined; use at least 3 non-collinear markers")
    w = np.all(np.isfinite(b), axis=2).astype(np.float64)  # (N, k)
    n = w.sum(1)
    bz = np.where(w[..., None] > 0, b, 0.0)
    safe_n = np.maximum(n, 1.0)[:, None]
    ca = (w @ a) / safe_n  # (N, 3)
    cb = np.einsum("nk,nki->ni", w, bz) / safe_n
    a0 = a[None] - ca[:, None, :]
    b0 = (bz - cb[:, None, :]) * w[..., None]
    h = np.einsum("nki,nkj->nij", a0 * w[..., None], b0)  # sum a b^T
    u, s, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    d = np.sign(np.linalg.det(v @ ut))
    d = np.where(d == 0, 1.0, d)
    dm = np.zeros_like(h)
    dm[:, 0, 0] = 1.0
    dm[:, 1, 1] = 1.0
    dm[:, 2, 2] = d
    rot = v @ dm @ ut
    pos = cb - np.einsum("nij,nj->ni", rot, ca)
    pred = np.einsum("nij,kj->nki", rot, a) + pos[:, None, :]
    res2 = np.sum(((pred - bz) ** 2) * w[..., None], axis=(1, 2))
    rms = np.sqrt(res2 / safe_n[:, 0])
    # collinear subsets: the model points actually used have a rank-1 spread
    spread = np.einsum("nki,nkj->nij", a0 * w[..., None], a0)
    ev = np.linalg.eigvalsh(spread)  # ascending
    collinear = ev[:, 1] < 1e-9 * np.maximum(ev[:, 2], 1e-300)
    reason = np.full(b.shape[0], "", dtype=object)
    few = n < 3
    reason[collinear & ~few] = "collinear markers"
    reason[few] = "fewer than 3 markers"
    if max_rms_m is not None:
        reason[(reason == "") & (rms > max_rms_m)] = "residual above max_rms_m"
    valid = reason == ""
    rot[~valid] = np.nan
    pos[~valid] = np.nan
    rms[few] = np.nan
    return RigidFit(rotation=rot, position=pos, rms_m=rms, n_markers=n.astype(np.int64),
                    valid=valid, reason=reason)


@dataclass(frozen=True, eq=False)
class MarkerCluster:
    """A rigid body defined by its markers.

    Parameters
    ----------
    name
        Name of the body (becomes the pose channel's name).
    markers
        Channel names of the markers in a recording, each with fields (x, y, z).
    positions : (k, 3)
        Marker positions in the body frame [m].
    """

    name: str
    markers: tuple[str, ...]
    positions: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "markers", tuple(self.markers))
        pos = as_array(f"cluster {self.name!r} positions", self.positions, (len(self.markers), 3),
                       hint="one body-frame position [m] per marker name")
        if pos.ndim != 2:
            raise ShapeError(f"cluster {self.name!r}: positions must be (k, 3), got {pos.shape}")
        pos = np.array(pos, copy=True)
        pos.setflags(write=False)
        object.__setattr__(self, "positions", pos)

    @classmethod
    def from_reference(
        cls, name: str, markers: Sequence[str], measured: np.ndarray,
        rotation: np.ndarray | None = None,
    ) -> MarkerCluster:
        """Define the body frame from one reference sample of the markers.

        The origin is the markers' centroid; the axes are the world axes (or those of
        ``rotation``, a body-to-world rotation ``(3, 3)``) at that moment.

        Parameters
        ----------
        measured : (k, 3) or (N, k, 3)
            Marker positions [m]; several samples are averaged (NaN ignored).
        """
        m = as_array("measured", measured, (len(markers), 3))
        if m.ndim == 3:
            m = np.nanmean(m, axis=0)
        if not np.all(np.isfinite(m)):
            raise DataError(f"cluster {name!r}: a marker is missing in every reference sample; "
                            "choose reference samples where all markers are seen")
        rel = m - m.mean(0)
        if rotation is not None:
            rel = rel @ np.asarray(rotation, dtype=np.float64)  # R^T (m - c)
        return cls(name=name, markers=tuple(markers), positions=rel)


@dataclass(frozen=True, eq=False)
class MarkerPoses:
    """Poses of one marker cluster from a recording.

    Attributes
    ----------
    pose : Channel
        Kind ``"pose"``, fields :data:`POSE_FIELDS`, unit ``"m"``; NaN where missing.
    rms : Channel
        RMS marker residual [m].
    gaps : tuple of Gap
        Where the pose is missing, with the reason.
    fit : RigidFit
        The per-frame fit.
    """

    pose: Channel
    rms: Channel
    gaps: tuple[Gap, ...]
    fit: RigidFit


def cluster_poses(
    recording: Recording,
    cluster: MarkerCluster,
    *,
    position_unit: str | None = None,
    max_rms_m: float | None = 0.005,
    max_gap_s: float | None = None,
) -> MarkerPoses:
    """Fit a marker cluster in every frame of a recording.

    The markers are put on one clock (the union of their timestamps; a marker without a sample at
    a stamp counts as occluded there).

    Parameters
    ----------
    recording
        Holds one channel per marker (fields x, y, z).
    cluster
        Marker channel names and body-frame layout [m].
    position_unit
        Unit of the marker positions (``"m"``, ``"mm"``, ``"cm"``); default: the channels' unit,
        else metres.
    max_rms_m
        Residual [m] above which a frame is rejected (``None``: never).
    max_gap_s
        A marker sample farther than this [s] from a stamp of the common clock is not used there
        (default: 0.4 of the median sample interval; see :func:`common_clock`).

    Returns
    -------
    MarkerPoses
    """
    chans = [recording[m] for m in cluster.markers]
    unit = position_unit or (chans[0].unit or "m")
    scale = _scale_of(unit)
    t_ns, meas = common_clock(chans, max_gap_s)
    meas = meas[..., :3] * scale
    fit = fit_rigid(cluster.positions, meas, max_rms_m=max_rms_m)
    poses = np.concatenate([fit.position, matrix_to_quat(fit.rotation)], axis=1)
    src = f"markers:{','.join(cluster.markers)}"
    pose = Channel(t_ns, poses, unit="m", source=src, fields=POSE_FIELDS, kind="pose")
    rms = Channel(t_ns, fit.rms_m[:, None], unit="m", source=src, fields=("rms",), kind="continuous")
    gaps: list[Gap] = []
    for r in np.unique(fit.reason[~fit.valid]):
        gaps += gaps_from_mask(cluster.name, t_ns, fit.reason == r, str(r))
    gaps.sort(key=lambda g: g.start_ns)
    return MarkerPoses(pose=pose, rms=rms, gaps=tuple(gaps), fit=fit)


def gaps_from_mask(channel: str, t_ns: np.ndarray, missing: np.ndarray, reason: str) -> list[Gap]:
    """One :class:`~sensing.io.recording.Gap` per run of ``missing`` samples.

    Parameters
    ----------
    channel
        Channel name recorded in the gaps.
    t_ns : (N,)
        Sample times [ns].
    missing : (N,)
        True where a sample is missing.
    reason
        Why.
    """
    m = np.asarray(missing, dtype=bool)
    if not m.any():
        return []
    d = np.diff(np.r_[0, m.astype(np.int8), 0])
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [Gap(channel, int(t_ns[s]), int(t_ns[e - 1]), int(e - s), reason) for s, e in zip(starts, stops)]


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
        ``(3,)`` unit normal.  Its sign is not observable from positions: it is chosen so that its
        largest-magnitude world component is positive; give the normal explicitly to fix the sign
        of ``q``.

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
        q[:, i] = _wrap(2.0 * (alpha[:, i] - theta))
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
    t[..., :3, :3] = _rodrigues(w)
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
        target = _rodrigues(w) @ rb
    else:
        raise ParameterError(f"model: expected 'planar' or '3d', got {model!r}")
    return np.swapaxes(r_mean, -1, -2) @ target


# ============================================================ units
def _scale_of(unit: str) -> float:
    try:
        return _UNIT_SCALE[unit]
    except KeyError as err:
        raise ParameterError(f"position_unit: expected one of {', '.join(_UNIT_SCALE)}, got {unit!r}") from err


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

    def channels(self) -> dict[str, Channel]:
        """Channels to add to a recording: ``name``, ``name/pcc_error`` (and ``name/torsion``)."""
        out = {self.name: self.q, f"{self.name}/pcc_error": self.pcc_error}
        if self.torsion is not None:
            out[f"{self.name}/torsion"] = self.torsion
        return out


def common_clock(channels: Sequence[Channel], tolerance_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Put channels sampled by one system on one clock, sample by sample (no interpolation).

    The clock is the union of the channels' stamps, with stamps closer than the tolerance merged
    (the first kept); each channel contributes its nearest sample within the tolerance, or NaN
    where it has none (a dropped or occluded frame).

    Parameters
    ----------
    channels
        The channels.
    tolerance_s
        Largest distance [s] between a clock stamp and a channel's sample (default: 0.4 of the
        median sample interval).

    Returns
    -------
    t_ns : numpy.ndarray
        ``(M,)`` int64 clock [ns].
    values : numpy.ndarray
        ``(M, C, k)`` values (``k`` the smallest channel width).
    """
    chans = list(channels)
    t_all = np.unique(np.concatenate([c.t_ns for c in chans]))
    if t_all.size == 0:
        raise DataError("the channels have no samples")
    if tolerance_s is None:
        d = np.diff(t_all)
        d = d[d > 0]
        med = np.median(np.concatenate([np.diff(c.t_ns) for c in chans if c.n_samples > 1] or [d]))
        tol = int(0.4 * med) if np.isfinite(med) else 0
    else:
        tol = int(round(tolerance_s * 1e9))
    if tol > 0 and t_all.size > 1 and np.any(np.diff(t_all) <= tol):
        # merge near-duplicate stamps: one within tol of the previous kept stamp is dropped
        kept = [int(t_all[0])]
        for ts in t_all[1:]:
            if ts - kept[-1] > tol:
                kept.append(int(ts))
        t_all = np.asarray(kept, dtype=np.int64)
    width = min(c.width for c in chans)
    out = np.full((t_all.size, len(chans), width), np.nan)
    for j, c in enumerate(chans):
        if c.n_samples == 0:
            continue
        i = np.clip(np.searchsorted(c.t_ns, t_all), 1, max(c.n_samples - 1, 1))
        lo = np.clip(i - 1, 0, c.n_samples - 1)
        hi = np.clip(i, 0, c.n_samples - 1)
        nearest = np.where(np.abs(c.t_ns[hi] - t_all) < np.abs(c.t_ns[lo] - t_all), hi, lo)
        ok = np.abs(c.t_ns[nearest] - t_all) <= tol
        out[ok, j] = c.values[nearest[ok], :width]
    return t_all, out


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
) -> ConfigurationResult:
    """Configuration channel(s) from the pose channels of a recording.

    Parameters
    ----------
    recording
        Holds one pose channel (kind ``"pose"``, fields :data:`POSE_FIELDS`) per frame.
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
        0.4 of the median interval, :func:`common_clock`); frames missing at a stamp make the
        affected ``q`` NaN there, never interpolated.
    name
        Name of the configuration channel.

    Returns
    -------
    ConfigurationResult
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
                            "columns); fit marker clusters first (sensing.mocap.frames.cluster_poses)")
    t_ns, poses = common_clock(chans, max_gap_s)
    poses = poses[..., :7]
    unit = position_unit or (chans[0].unit if chans[0].unit in _UNIT_SCALE else "m")
    poses[..., :3] *= _scale_of(unit)
    tf = poses_to_matrices(poses)
    if not base_measured:
        base = np.broadcast_to(np.eye(4), (tf.shape[0], 1, 4, 4))
        tf = np.concatenate([base, tf], axis=1)
    ratio = check_position_units(tf[..., :3, 3], ell, position_unit=unit, base_measured=base_measured)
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
    src = "mocap:" + ",".join(names)
    missing = ~np.all(np.isfinite(tf.reshape(tf.shape[0], -1)), axis=1)
    normal_out = None
    torsion_ch = None
    if model == "planar":
        if isinstance(plane, str) and plane == "auto":
            plane = detect_plane(tf)
        if not base_measured and isinstance(plane, str) and plane == "base":
            plane = np.array([0.0, 0.0, 1.0])
        if not isinstance(plane, str):
            normal_out = _unit(np.asarray(plane, dtype=np.float64), "plane normal")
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
        fields = tuple(f"q{i + 1}" for i in range(n))
        q_ch = Channel(t_ns, q, unit="rad", source=src, fields=fields, kind="continuous")
        err = cons.error_m
    elif model == "3d":
        if chamber_distance is None:
            raise ParameterError("model='3d' needs chamber_distance=d [m] (distance of the chambers or "
                                 "tendons from the backbone), one value or one per segment")
        d = as_vector("chamber_distance", chamber_distance, n)
        check_positive("chamber_distance", d, unit="m")
        q3, tors = curvatures_3d(tf, d, ell)
        pred = frames_3d(q3, d, ell, tf[:, 0])
        err = np.linalg.norm(pred[:, 1:, :3, 3] - tf[:, 1:, :3, 3], axis=-1)
        rel_pred = segment_transform_3d(q3, d, ell)
        rel = _relative(tf)
        local = np.linalg.norm(
            np.einsum("nkij,nkj->nki", tf[:, :-1, :3, :3], rel_pred[..., :3, 3] - rel[..., :3, 3]), axis=-1)
        cons = PCCConsistency(error_m=err, local_error_m=local)
        fields = tuple(f"{k}{i + 1}" for i in range(n) for k in ("dx", "dy", "dL"))
        q_ch = Channel(t_ns, q3.reshape(q3.shape[0], 3 * n), unit="m", source=src, fields=fields,
                       kind="continuous")
        torsion_ch = Channel(t_ns, tors, unit="rad", source=src,
                             fields=tuple(f"torsion{i + 1}" for i in range(n)), kind="continuous")
    else:
        raise ParameterError(f"model: expected 'planar' or '3d', got {model!r}")
    err_ch = Channel(t_ns, err, unit="m", source=src, fields=tuple(f"e{i + 1}" for i in range(n)),
                     kind="continuous")
    q_missing = ~np.all(np.isfinite(q_ch.values), axis=1)
    gaps = tuple(gaps_from_mask(name, t_ns, q_missing | missing, "frame missing"))
    return ConfigurationResult(q=q_ch, pcc_error=err_ch, torsion=torsion_ch, consistency=cons,
                               gaps=gaps, calibration=calib, plane_normal=normal_out,
                               chord_ratio=ratio, name=name)

"""Rotations and poses: quaternions and matrices, homogeneous frames, rotation log, Rodrigues, twist.

A frame is a ``(4, 4)`` homogeneous transform from the body to the world (mocap) frame; a pose row
is ``(x, y, z, qx, qy, qz, qw)`` (position, then a unit quaternion, scalar last, :data:`POSE_FIELDS`).
"""

from __future__ import annotations

import numpy as np

from sysid.checks import as_array

__all__ = [
    "POSE_FIELDS",
    "homogeneous",
    "quat_to_matrix",
    "matrix_to_quat",
    "poses_to_matrices",
    "matrices_to_poses",
    "rotation_log",
    "rodrigues",
    "twist_angle",
    "wrap_angle",
]

POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")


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


def rodrigues(w: np.ndarray) -> np.ndarray:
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
    return wrap_angle(2.0 * np.arctan2(proj, q[..., 3]))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles ``a`` wrapped into (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a)))

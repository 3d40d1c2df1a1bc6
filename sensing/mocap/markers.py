"""Marker clusters to rigid-body poses (SE(3)), and the common clock of one capture system.

* :func:`fit_rigid` fits a cluster's known marker layout to the measured markers of every frame
  (Kabsch/Umeyama least squares with a reflection guard, vectorised over frames) and reports the
  RMS residual; frames with fewer than 3 markers, collinear markers or a residual above a
  threshold become missing (NaN), with the reason recorded.
* :func:`cluster_poses` does it on the marker channels of a recording, :func:`gaps_from_mask`
  records where poses are missing and :func:`common_clock` puts channels of one capture system on
  one clock, sample by sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sensing.mocap.rotations import POSE_FIELDS, homogeneous, matrix_to_quat
from sysid.checks import as_array
from sysid.errors import DataError, ParameterError, ShapeError

__all__ = [
    "RigidFit",
    "MarkerCluster",
    "MarkerPoses",
    "UNIT_SCALE",
    "fit_rigid",
    "cluster_poses",
    "gaps_from_mask",
    "common_clock",
    "scale_of",
]

UNIT_SCALE = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
"""Position unit -> metres per unit."""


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
        Kind ``"pose"``, fields :data:`~sensing.mocap.rotations.POSE_FIELDS`, unit ``"m"``; NaN where missing.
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
    scale = scale_of(unit)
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


def scale_of(unit: str) -> float:
    """Metres per ``unit`` (``"m"``, ``"mm"`` or ``"cm"``; anything else raises ParameterError)."""
    try:
        return UNIT_SCALE[unit]
    except KeyError as err:
        raise ParameterError(f"position_unit: expected one of {', '.join(UNIT_SCALE)}, got {unit!r}") from err

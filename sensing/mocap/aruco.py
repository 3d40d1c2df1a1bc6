"""Video as a motion-capture source: ArUco markers on the segment-end frames.

Glue one ArUco marker on the base and on the end of every segment, film the arm with a calibrated
camera, and :func:`track_markers` gives the pose of every marker in every image (camera frame,
metres) with its reprojection error.  :meth:`MarkerTrack.channels` turns them into pose channels
(kind ``"pose"``) that feed the same frames -> ``q`` path as motion capture
(:func:`sensing.mocap.frames.configuration_from_recording`); :func:`recording_from_video` does both.

The marker's own frame (OpenCV's convention) has x to the right of the printed marker, y up and z
out of its face.  Glue the markers flat on the arm with x along the backbone and the face towards
the camera: their z is then the arm plane's normal and the PCC frame convention of
:mod:`sensing.mocap.frames` holds (otherwise calibrate with ``straight=``).

A marker is missing (never wrong) in an image where it is not detected, where a corner lies within
``border_px`` of the image edge (partly out of view: the detector can snap to the image border),
where its id is seen twice, or where the reprojection error exceeds ``max_reprojection_px``.

Uses OpenCV >= 4.7 (``cv2.aruco.ArucoDetector``; the older free functions are gone in OpenCV 5)
and ``cv2.solvePnP(..., flags=cv2.SOLVEPNP_IPPE_SQUARE)``; OpenCV is imported only here.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sensing.mocap.markers import gaps_from_mask
from sensing.mocap.rotations import POSE_FIELDS, homogeneous, matrix_to_quat
from sysid.checks import as_array, check_positive
from sysid.errors import DataError, FileFormatError, ParameterError

__all__ = ["MarkerTrack", "marker_object_points", "iter_images", "track_markers", "recording_from_video"]

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - depends on the installation
        raise DataError("video tracking needs OpenCV: pip install 'softarm[vision]'") from err
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "ArucoDetector"):  # pragma: no cover
        raise DataError("this OpenCV has no cv2.aruco.ArucoDetector; install opencv-python-headless >= 4.7")
    return cv2


def marker_object_points(marker_length_m: float) -> np.ndarray:
    """Marker corners in the marker frame [m], in ArUco's corner order.

    Top-left, top-right, bottom-right, bottom-left of the printed marker, z = 0: the order
    ``SOLVEPNP_IPPE_SQUARE`` requires.

    Returns
    -------
    numpy.ndarray
        ``(4, 3)``.
    """
    h = 0.5 * float(marker_length_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, eq=False)
class MarkerTrack:
    """Marker poses over a video.

    Attributes
    ----------
    t_ns : (N,)
        Image times [ns].
    ids : tuple of int
        Marker ids, in the order of the second axis.
    names : tuple of str
        Channel names for the markers.
    rotation : (N, M, 3, 3)
        Marker-to-camera rotations (NaN where missing).
    position : (N, M, 3)
        Marker centres in the camera frame [m] (NaN where missing).
    reprojection_px : (N, M)
        RMS distance [px] between detected and reprojected corners (NaN where not detected).
    reason : (N, M)
        ``""`` where valid, else why missing.
    image_size : (width, height)
    """

    t_ns: np.ndarray
    ids: tuple[int, ...]
    names: tuple[str, ...]
    rotation: np.ndarray
    position: np.ndarray
    reprojection_px: np.ndarray
    reason: np.ndarray
    image_size: tuple[int, int]

    @property
    def valid(self) -> np.ndarray:
        """``(N, M)`` True where the marker's pose is usable."""
        return self.reason == ""

    @property
    def frames(self) -> np.ndarray:
        """``(N, M, 4, 4)`` marker-to-camera transforms."""
        return homogeneous(self.rotation, self.position)

    def channels(self) -> dict[str, Channel]:
        """Pose channels (kind ``"pose"``, unit m, camera frame) and ``<name>/reprojection_px``."""
        out: dict[str, Channel] = {}
        quat = matrix_to_quat(self.rotation)
        for j, (mid, name) in enumerate(zip(self.ids, self.names)):
            poses = np.concatenate([self.position[:, j], quat[:, j]], axis=1)
            src = f"aruco:{mid}"
            out[name] = Channel(self.t_ns, poses, unit="m", source=src, fields=POSE_FIELDS, kind="pose")
            out[f"{name}/reprojection_px"] = Channel(self.t_ns, self.reprojection_px[:, j], unit="px",
                                                     source=src, fields=("rms",), kind="continuous")
        return out

    def gaps(self) -> list[Gap]:
        """Where each marker is missing, with the reason."""
        out: list[Gap] = []
        for j, name in enumerate(self.names):
            col = self.reason[:, j]
            for r in np.unique(col[col != ""]):
                out += gaps_from_mask(name, self.t_ns, col == r, str(r))
        return sorted(out, key=lambda g: (g.start_ns, g.channel))


def iter_images(
    source: str | PathLike[str] | Iterable[Any],
    *,
    t_ns: Sequence[int] | np.ndarray | None = None,
    fps: float | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(t_ns, grey image)`` from a video file, an image folder, image paths or arrays.

    Parameters
    ----------
    source
        A video file (anything ``cv2.VideoCapture`` opens), a folder of images (sorted by name),
        or a sequence of image paths or of ``(H, W)`` / ``(H, W, 3)`` uint8 arrays.
    t_ns
        Image times [ns]; default: the video's own timestamps, else ``index / fps``.
    fps
        Frame rate [Hz] when no timestamps are given (image sequences need one of the two).
    """
    cv2 = _cv2()
    given = None if t_ns is None else np.asarray(t_ns, dtype=np.int64)
    if fps is not None:
        check_positive("fps", fps, unit="Hz")

    def stamp(i: int, own_ms: float | None) -> int:
        if given is not None:
            if i >= given.size:
                raise DataError(f"t_ns has {given.size} stamps but the source has more images; give one "
                                "stamp per image")
            return int(given[i])
        if own_ms is not None:
            return int(round(own_ms * 1e6))
        if fps is None:
            raise ParameterError("image sequences need t_ns (one stamp per image [ns]) or fps [Hz]")
        return int(round(i * 1e9 / fps))

    def grey(img: np.ndarray) -> np.ndarray:
        img = np.asarray(img)
        if img.ndim == 3:
            return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.ndim != 2:
            raise DataError(f"an image must be (H, W) or (H, W, 3), got shape {img.shape}")
        return img

    if isinstance(source, (str, PathLike)):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
            if not files:
                raise FileFormatError(f"{path}: no image files ({', '.join(sorted(_IMAGE_SUFFIXES))})")
            yield from iter_images(files, t_ns=t_ns, fps=fps)
            return
        if not path.is_file():
            raise FileFormatError(f"{path}: no such video file or image folder")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise FileFormatError(f"{path}: OpenCV cannot open this video; convert it (e.g. to MJPG .avi "
                                  "or H.264 .mp4) or pass the images")
        try:
            own_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            last = None
            i = 0
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                if given is not None or fps is not None:
                    ts = stamp(i, None)
                else:
                    # the container's timestamps when they increase, else index / its frame rate
                    ts = int(round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6))
                    if last is not None and ts <= last:
                        if own_fps <= 0:
                            raise FileFormatError(f"{path}: the video has no usable timestamps or frame "
                                                  "rate; pass fps= or t_ns=")
                        ts = int(round(i * 1e9 / own_fps))
                last = ts
                yield ts, grey(img)
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise FileFormatError(f"{path}: the video holds no readable frame")
        return
    for i, item in enumerate(source):
        if isinstance(item, (str, PathLike)):
            img = cv2.imread(str(item), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise FileFormatError(f"{item}: not a readable image")
        else:
            img = grey(item)
        yield stamp(i, None), img


def track_markers(
    source: str | PathLike[str] | Iterable[Any],
    *,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray | None,
    marker_length_m: float,
    marker_ids: Sequence[int] | Mapping[int, str],
    dictionary: str = "DICT_4X4_50",
    t_ns: Sequence[int] | np.ndarray | None = None,
    fps: float | None = None,
    max_reprojection_px: float = 2.0,
    border_px: float = 2.0,
) -> MarkerTrack:
    """Pose of each ArUco marker in each image.

    Parameters
    ----------
    source, t_ns, fps
        See :func:`iter_images`.
    camera_matrix : (3, 3)
        Intrinsics ``K`` [px].
    dist_coeffs : (k,) or None
        OpenCV distortion coefficients (``None``: no distortion).
    marker_length_m
        Side of the black square of a marker [m].
    marker_ids
        Ids to track, base first then every segment end; a mapping id -> channel name, or a
        sequence (named ``frame/0``, ``frame/1``, ... in that order).
    dictionary
        Name of a predefined dictionary of ``cv2.aruco`` (``"DICT_4X4_50"``, ...).
    max_reprojection_px
        Poses with a larger RMS reprojection error [px] are rejected.
    border_px
        Markers with a corner this close [px] to the image edge are rejected (partly out of view).

    Returns
    -------
    MarkerTrack
    """
    cv2 = _cv2()
    k = as_array("camera_matrix", camera_matrix, (3, 3))
    dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64).ravel()
    check_positive("marker_length_m", marker_length_m, unit="m")
    if isinstance(marker_ids, Mapping):
        ids = tuple(int(i) for i in marker_ids)
        names = tuple(str(marker_ids[i]) for i in marker_ids)
    else:
        ids = tuple(int(i) for i in marker_ids)
        names = tuple(f"frame/{j}" for j in range(len(ids)))
    if not ids or len(set(ids)) != len(ids):
        raise ParameterError(f"marker_ids: expected distinct ids, got {ids!r}")
    try:
        dict_id = getattr(cv2.aruco, dictionary)
    except AttributeError as err:
        raise ParameterError(f"dictionary: cv2.aruco has no {dictionary!r}; use e.g. 'DICT_4X4_50'") from err
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dict_id), params)
    obj = marker_object_points(marker_length_m)
    col = {mid: j for j, mid in enumerate(ids)}
    stamps: list[int] = []
    rots: list[np.ndarray] = []
    poss: list[np.ndarray] = []
    errs: list[np.ndarray] = []
    reasons: list[np.ndarray] = []
    size = (0, 0)
    for ts, img in iter_images(source, t_ns=t_ns, fps=fps):
        h, w = img.shape[:2]
        size = (int(w), int(h))
        rot = np.full((len(ids), 3, 3), np.nan)
        pos = np.full((len(ids), 3), np.nan)
        err = np.full(len(ids), np.nan)
        why = np.full(len(ids), "not detected", dtype=object)
        corners, found, _ = detector.detectMarkers(img)
        found = [] if found is None else [int(i) for i in np.ravel(found)]
        counts = {i: found.count(i) for i in set(found)}
        for c, mid in zip(corners, found):
            if mid not in col:
                continue
            j = col[mid]
            if counts[mid] > 1:
                why[j] = "id seen more than once"
                continue
            pts = np.asarray(c, dtype=np.float64).reshape(4, 2)
            if (pts.min(0) < border_px).any() or (pts[:, 0] > w - 1 - border_px).any() or \
                    (pts[:, 1] > h - 1 - border_px).any():
                why[j] = "partly out of view"
                continue
            ok, rvec, tvec = cv2.solvePnP(obj, pts, k, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                why[j] = "pose not solvable"
                continue
            proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
            e = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - pts) ** 2, axis=1))))
            err[j] = e
            if e > max_reprojection_px:
                why[j] = "reprojection above max_reprojection_px"
                continue
            rot[j] = cv2.Rodrigues(rvec)[0]
            pos[j] = np.ravel(tvec)
            why[j] = ""
        stamps.append(ts)
        rots.append(rot)
        poss.append(pos)
        errs.append(err)
        reasons.append(why)
    if not stamps:
        raise DataError("the source holds no image")
    t_arr = np.asarray(stamps, dtype=np.int64)
    if np.any(np.diff(t_arr) <= 0):
        raise DataError("image times are not strictly increasing; give t_ns or fps explicitly")
    return MarkerTrack(t_ns=t_arr, ids=ids, names=names, rotation=np.stack(rots), position=np.stack(poss),
                       reprojection_px=np.stack(errs), reason=np.stack(reasons), image_size=size)


def recording_from_video(
    source: str | PathLike[str] | Iterable[Any],
    *,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray | None,
    marker_length_m: float,
    marker_ids: Sequence[int] | Mapping[int, str],
    extra_channels: Mapping[str, Channel] | None = None,
    **kwargs: Any,
) -> Recording:
    """A :class:`~sensing.io.recording.Recording` of marker pose channels from a video.

    Parameters are those of :func:`track_markers`; ``extra_channels`` (e.g. the commands logged
    alongside) are added.  Missing marker poses are NaN and listed as gaps.
    """
    track = track_markers(source, camera_matrix=camera_matrix, dist_coeffs=dist_coeffs,
                          marker_length_m=marker_length_m, marker_ids=marker_ids, **kwargs)
    chans = track.channels()
    for k, ch in (extra_channels or {}).items():
        if k in chans:
            raise ParameterError(f"extra_channels: {k!r} clashes with a marker channel; rename it")
        chans[k] = ch
    meta = {"reader": "sensing.mocap.aruco.track_markers", "source": str(source) if isinstance(source, (str, PathLike))
            else "images", "marker_length_m": float(marker_length_m), "ids": list(track.ids),
            "image_size": list(track.image_size), "frame": "camera"}
    return Recording(chans, tuple(track.gaps()), meta)

"""ArUco tracking on rendered images with known poses, partial views, a video round trip, and q."""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

import sensing.mocap as M  # noqa: E402
from sensing.mocap import aruco as A  # noqa: E402
from sysid.errors import FileFormatError, ParameterError  # noqa: E402

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def render(poses, ids, length_m, rng=None, noise=2.0, ss=4, marker_px=96):
    """A grey image of square markers at known marker-to-camera poses (independent of the tracker).

    Each marker image from ``generateImageMarker`` is mapped into the camera by the plane
    homography ``K [r1 r2 t] A`` (``A``: marker pixel centres -> marker-plane metres), rendered at
    ``ss`` times the resolution and averaged down (anti-aliasing), plus Gaussian sensor noise.
    """
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    w, h = SIZE
    up = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]]) @ K
    canvas = np.full((h * ss, w * ss), 255, np.uint8)
    n = marker_px
    a = np.array([[length_m / n, 0, -length_m / 2 + length_m / (2 * n)],
                  [0, -length_m / n, length_m / 2 - length_m / (2 * n)], [0, 0, 1.0]])
    for t, mid in zip(poses, ids):
        hom = up @ np.column_stack([t[:3, 0], t[:3, 1], t[:3, 3]]) @ a
        warped = cv2.warpPerspective(cv2.aruco.generateImageMarker(dic, mid, n), hom, (w * ss, h * ss),
                                     flags=cv2.INTER_LINEAR, borderValue=255)
        canvas = np.minimum(canvas, warped)
    img = cv2.resize(canvas, SIZE, interpolation=cv2.INTER_AREA).astype(float)
    if rng is not None:
        img += rng.normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def pose(rvec, t):
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    out[:3, 3] = t
    return out


def errors(est: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error [mm] and rotation angle error [deg]."""
    pos = 1e3 * np.linalg.norm(est[..., :3, 3] - true[..., :3, 3], axis=-1)
    rel = np.swapaxes(est[..., :3, :3], -1, -2) @ true[..., :3, :3]
    return pos, np.degrees(np.linalg.norm(M.rotation_log(rel), axis=-1))


# tilted markers 0.45-0.55 m away (face towards the camera: marker z ~ -camera z)
SCENE = [pose([np.pi + 0.4, 0.1, 0.2], [-0.12, 0.02, 0.5]), pose([np.pi - 0.3, 0.5, -0.3], [0.0, -0.05, 0.55]),
         pose([np.pi, -0.45, 1.0], [0.13, 0.05, 0.45])]
LENGTH = 0.05


def test_poses_of_rendered_markers():
    rng = np.random.default_rng(0)
    images = [render(SCENE, [1, 2, 3], LENGTH, rng) for _ in range(3)]
    track = A.track_markers(images, camera_matrix=K, dist_coeffs=None, marker_length_m=LENGTH,
                            marker_ids={1: "a", 2: "b", 3: "c"}, fps=30.0)
    assert track.valid.all() and track.names == ("a", "b", "c")
    np.testing.assert_array_equal(track.t_ns, [0, 33_333_333, 66_666_667])
    true = np.broadcast_to(np.stack(SCENE), track.frames.shape)
    pos_mm, ang_deg = errors(track.frames, true)
    # the detector's sub-pixel corners sit ~0.2-0.3 px inside the true ones (measured on these
    # renders; the render itself is exact to the pixel-area convention), which for a 60-75 px
    # marker is a 0.4 % scale error: ~2 mm in depth at 0.5 m.  Bounds: 4 mm and 2 deg.
    assert pos_mm.max() < 4.0
    assert ang_deg.max() < 2.0
    assert np.nanmax(track.reprojection_px) < 0.5
    chans = track.channels()
    assert chans["a"].kind == "pose" and chans["a"].fields == M.POSE_FIELDS and chans["a"].unit == "m"
    assert chans["a/reprojection_px"].unit == "px"


def test_marker_partly_out_of_view_is_missing_not_wrong():
    rng = np.random.default_rng(1)
    half_out = pose([np.pi, 0.0, 0.3], [0.25, 0.0, 0.5])  # centre 18 px from the right edge
    img = render([SCENE[0], half_out], [1, 4], LENGTH, rng)
    gone = render([SCENE[0]], [1], LENGTH, rng)
    track = A.track_markers([img, gone], camera_matrix=K, dist_coeffs=np.zeros(5), marker_length_m=LENGTH,
                            marker_ids=[1, 4], t_ns=[0, 10_000_000])
    assert track.names == ("frame/0", "frame/1")
    assert track.valid[:, 0].all()
    assert not track.valid[:, 1].any()
    assert track.reason[0, 1] in ("partly out of view", "not detected")
    assert track.reason[1, 1] == "not detected"
    assert np.isnan(track.position[:, 1]).all()
    pos_mm, _ = errors(track.frames[:, 0], np.stack([SCENE[0]] * 2))
    assert pos_mm.max() < 4.0  # as above
    gaps = track.gaps()
    assert [(g.channel, g.n_missing) for g in gaps] == [("frame/1", 1), ("frame/1", 1)] or \
        [(g.channel, g.n_missing) for g in gaps] == [("frame/1", 2)]


def _arm_scene(q_rows, lengths, marker_len):
    """Marker poses in the camera frame for a planar arm on a table filmed from above at ~30 deg."""
    cam = np.array([0.15, -0.2, 0.45])
    z = np.array([0.15, 0.05, 0.0]) - cam
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    cam_to_world[:3, 3] = cam
    world_to_cam = np.linalg.inv(cam_to_world)
    frames = M.planar_frames(np.asarray(q_rows), lengths)  # marker x along the backbone, z up
    return world_to_cam @ frames


def test_video_round_trip_gives_the_arm_configuration(tmp_path):
    rng = np.random.default_rng(2)
    lengths = np.array([0.1, 0.1, 0.1])
    q = np.array([[0.0, 0.0, 0.0], [0.4, -0.3, 0.5], [-0.5, 0.6, 0.2], [0.3, 0.3, -0.6]])
    cams = _arm_scene(q, lengths, 0.035)
    images = [render(list(c), [0, 1, 2, 3], 0.035, rng) for c in cams]
    path = tmp_path / "arm.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, SIZE, False)
    for img in images:
        writer.write(img)
    writer.release()
    rec = A.recording_from_video(path, camera_matrix=K, dist_coeffs=None, marker_length_m=0.035,
                                 marker_ids=[0, 1, 2, 3])
    assert rec.metadata["frame"] == "camera" and len(rec.gaps) == 0
    assert rec["frame/0"].n_samples == 4
    np.testing.assert_allclose(rec["frame/0"].t_s, np.arange(4) / 30.0, atol=1e-6)  # the video's stamps
    res = M.configuration_from_recording(rec, [f"frame/{j}" for j in range(4)], lengths)
    # in-plane angle of one marker is good to ~0.4 deg after JPEG; q is a difference of two: bound
    # 1.5 deg (0.026 rad)
    np.testing.assert_allclose(res.q.values, q, atol=0.026)
    # the same images straight from memory, and with the plane found from the data
    direct = A.recording_from_video(images, camera_matrix=K, dist_coeffs=None, marker_length_m=0.035,
                                    marker_ids=[0, 1, 2, 3], fps=30.0)
    res2 = M.configuration_from_recording(direct, [f"frame/{j}" for j in range(4)], lengths, plane="auto")
    assert abs(abs(res2.plane_normal @ cams[0, 0, :3, 2]) - 1) < 1e-3
    np.testing.assert_allclose(np.abs(res2.q.values), np.abs(q), atol=0.026)


def test_image_folder_and_input_errors(tmp_path):
    rng = np.random.default_rng(3)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"img_{i:03d}.png"), render(SCENE[:1], [1], LENGTH, rng))
    track = A.track_markers(tmp_path, camera_matrix=K, dist_coeffs=None, marker_length_m=LENGTH,
                            marker_ids=[1], fps=10.0)
    assert track.valid.all() and list(track.t_ns) == [0, 100_000_000]
    with pytest.raises(ParameterError, match="t_ns .* or fps"):
        A.track_markers(tmp_path, camera_matrix=K, dist_coeffs=None, marker_length_m=LENGTH, marker_ids=[1])
    with pytest.raises(FileFormatError, match="no such video file"):
        A.track_markers(tmp_path / "missing.avi", camera_matrix=K, dist_coeffs=None, marker_length_m=LENGTH,
                        marker_ids=[1])
    with pytest.raises(ParameterError, match="dictionary"):
        A.track_markers(tmp_path, camera_matrix=K, dist_coeffs=None, marker_length_m=LENGTH, marker_ids=[1],
                        fps=10.0, dictionary="DICT_NOPE")

"""Marker clusters -> SE(3), frames -> PCC curvatures (planar and 3D), consistency, unit checks."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sensing.mocap as M
from sensing.io.recording import Channel, Recording
from sysid.errors import DataError, ParameterError

# ----------------------------------------------------------------- independent references


def eq1(q: float, length: float) -> np.ndarray:
    """001 eq. (1) written out as a planar homogeneous matrix (test's own composition)."""
    if abs(q) < 1e-12:
        return np.array([[1.0, 0.0, length], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(q), np.sin(q)
    return np.array([[c, -s, length * s / q], [s, c, length * (1 - c) / q], [0.0, 0.0, 1.0]])


def chain_world(q: np.ndarray, lengths: np.ndarray, base: np.ndarray) -> np.ndarray:
    """World frames (n+1, 4, 4) of a planar arm lying in the x-y plane of a 3D base frame."""
    out = [base]
    planar = np.eye(3)
    for qi, li in zip(q, lengths):
        planar = planar @ eq1(qi, li)
        local = np.eye(4)
        local[:2, :2] = planar[:2, :2]
        local[:2, 3] = planar[:2, 2]
        out.append(base @ local)
    return np.stack(out)


def random_base(rng: np.random.Generator) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t[:3, 3] = rng.normal(size=3)
    return t


LENGTHS = np.array([0.063, 0.07, 0.055, 0.063])


# ----------------------------------------------------------------- rotations
def test_quaternion_conversions_match_scipy():
    rng = np.random.default_rng(0)
    rot = Rotation.random(500, random_state=1)
    mats = rot.as_matrix()
    # scipy is an independent implementation with the same [x, y, z, w] order
    np.testing.assert_allclose(M.quat_to_matrix(rot.as_quat()), mats, atol=1e-12)
    ours = M.matrix_to_quat(mats)
    ref = rot.as_quat()
    ref = ref * np.sign(ref[:, 3:4])
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    w = rng.normal(size=(500, 3))
    w *= (rng.uniform(0, np.pi - 1e-3, 500) / np.linalg.norm(w, axis=1))[:, None]
    np.testing.assert_allclose(M.rotation_log(Rotation.from_rotvec(w).as_matrix()), w, atol=1e-10)
    # near the identity: no 0/0
    tiny = np.array([[1e-14, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(M.rotation_log(Rotation.from_rotvec(tiny).as_matrix()), tiny, atol=1e-15)


# ----------------------------------------------------------------- rigid fit
def _cluster_data(rng, n_frames=200, k=5, noise=0.0):
    model = rng.normal(scale=0.03, size=(k, 3))
    rot = Rotation.random(n_frames, random_state=7).as_matrix()
    pos = rng.normal(scale=0.5, size=(n_frames, 3))
    meas = np.einsum("nij,kj->nki", rot, model) + pos[:, None, :]
    meas = meas + rng.normal(scale=noise, size=meas.shape)
    return model, rot, pos, meas


def test_rigid_fit_recovers_exact_poses():
    rng = np.random.default_rng(1)
    model, rot, pos, meas = _cluster_data(rng)
    fit = M.fit_rigid(model, meas)
    assert fit.valid.all()
    # noise-free: exact up to round-off of the SVD
    np.testing.assert_allclose(fit.rotation, rot, atol=1e-10)
    np.testing.assert_allclose(fit.position, pos, atol=1e-10)
    assert np.nanmax(fit.rms_m) < 1e-10


def test_rigid_fit_residual_matches_noise_theory():
    rng = np.random.default_rng(2)
    k, sigma = 5, 2e-4
    model, rot, pos, meas = _cluster_data(rng, n_frames=4000, k=k, noise=sigma)
    fit = M.fit_rigid(model, meas)
    # a least-squares fit of 6 parameters to 3k coordinates leaves E[sum r^2] = (3k - 6) sigma^2
    expected = (3 * k - 6) / k * sigma**2
    # 4000 frames x 9 degrees of freedom: the mean of a chi^2 has relative sd sqrt(2/36000) = 0.7 %,
    # so 5 % is a wide band
    assert np.mean(fit.rms_m**2) == pytest.approx(expected, rel=0.05)
    ang = np.linalg.norm(M.rotation_log(np.swapaxes(fit.rotation, -1, -2) @ rot), axis=-1)
    # the rotation error of a 3 cm cluster with 0.2 mm noise is about sigma / radius ~ 0.5 deg at most
    assert np.degrees(np.median(ang)) < 0.5


def test_rigid_fit_reflection_guard():
    # a mirrored measurement is fitted best by a reflection; the guard must give a proper rotation
    model = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.02]])
    mirrored = model * np.array([1.0, 1.0, -1.0])
    fit = M.fit_rigid(model, mirrored[None])
    assert np.linalg.det(fit.rotation[0]) == pytest.approx(1.0, abs=1e-12)
    assert fit.rms_m[0] > 1e-3  # a rotation cannot explain a mirror image


def test_rigid_fit_missing_markers_and_ghosts():
    rng = np.random.default_rng(3)
    model, rot, pos, meas = _cluster_data(rng, n_frames=6, k=4, noise=1e-4)
    meas[0, :2] = np.nan  # 2 markers left
    meas[1, 0] = np.nan  # 3 left: still a pose
    meas[2, 1] += 0.05  # a ghost/swapped marker 5 cm off
    fit = M.fit_rigid(model, meas, max_rms_m=0.002)
    assert list(fit.valid) == [False, True, False, True, True, True]
    assert fit.reason[0] == "fewer than 3 markers"
    assert fit.reason[2] == "residual above max_rms_m"
    assert np.isnan(fit.position[0]).all() and np.isnan(fit.rotation[2]).all()
    np.testing.assert_allclose(fit.position[1], pos[1], atol=1e-3)  # 3 markers with 0.1 mm noise
    assert set(fit.missing) == {"fewer than 3 markers", "residual above max_rms_m"}
    with pytest.raises(ParameterError, match="collinear"):
        M.fit_rigid(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), meas[:, :3])


def test_cluster_poses_from_recording_reports_gaps():
    rng = np.random.default_rng(4)
    model, rot, pos, meas = _cluster_data(rng, n_frames=50, k=3, noise=0.0)
    t_ns = np.arange(50, dtype=np.int64) * 10_000_000
    meas_mm = meas * 1000.0
    meas_mm[10:13, 2] = np.nan  # marker 3 occluded for 3 frames -> only 2 markers there
    chans = {f"m{i}": Channel(t_ns, meas_mm[:, i], unit="mm", fields=("x", "y", "z")) for i in range(3)}
    rec = Recording(chans)
    cluster = M.MarkerCluster.from_reference("body", ["m0", "m1", "m2"], meas[0],
                                             rotation=rot[0])
    out = M.cluster_poses(rec, cluster)
    assert out.pose.kind == "pose" and out.pose.fields == M.POSE_FIELDS
    assert [(g.start_ns, g.end_ns, g.n_missing, g.reason) for g in out.gaps] == [
        (int(t_ns[10]), int(t_ns[12]), 3, "fewer than 3 markers")]
    ok = out.fit.valid
    # the body frame was defined at sample 0 with the true rotation, origin at the centroid
    centroid = meas.mean(1)
    np.testing.assert_allclose(out.pose.values[ok, :3], centroid[ok], atol=1e-9)
    np.testing.assert_allclose(M.quat_to_matrix(out.pose.values[ok, 3:]), rot[ok], atol=1e-9)


def test_rigid_fit_agrees_with_motive_on_real_capture(realdata):
    """A real OptiTrack Motive export: our fit of the measured markers vs Motive's own pose."""
    path = realdata / "fmt-optitrack-motive-csv" / "sample_optitrack_take_v1.21.csv"
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    names, data = rows[3], rows[7:]

    def col(i):
        return np.array([float(r[i]) if r[i] else np.nan for r in data])

    quat = np.stack([col(i) for i in range(2, 6)], 1)  # rigid body: qx qy qz qw
    pos = np.stack([col(i) for i in range(6, 9)], 1)
    layout_world = np.stack([np.stack([col(i) for i in range(s, s + 3)], 1) for s in (10, 14, 18)], 1)
    first = names.index("Rigid Body 1:Marker1")
    meas = np.stack([np.stack([col(i) for i in range(s, s + 3)], 1) for s in (first, first + 3, first + 6)], 1)
    rot = M.quat_to_matrix(quat)
    layout = np.einsum("ji,kj->ki", rot[0], layout_world[0] - pos[0])  # body frame, from frame 0
    fit = M.fit_rigid(layout, meas)
    assert fit.valid.all()
    # the file rounds to 1 um; Motive's solver and ours agree to well under 0.1 mm and 0.05 deg
    assert np.max(np.linalg.norm(fit.position - pos, axis=1)) < 1e-4
    ang = np.linalg.norm(M.rotation_log(np.swapaxes(fit.rotation, -1, -2) @ rot), axis=-1)
    assert np.degrees(ang.max()) < 0.05
    # Motive's "mean error per marker" tracks our RMS residual frame by frame
    assert np.corrcoef(fit.rms_m, col(9))[0, 1] > 0.9


# ----------------------------------------------------------------- planar curvatures
def test_planar_curvatures_invert_eq1_with_any_base():
    rng = np.random.default_rng(5)
    q = rng.uniform(-3.0, 3.0, size=(40, 4))
    base = random_base(rng)
    frames = np.stack([chain_world(qq, LENGTHS, base) for qq in q])
    np.testing.assert_allclose(M.planar_curvatures(frames, unwrap=False), q, atol=1e-10)
    # the library's own chain agrees with the test's composition
    np.testing.assert_allclose(M.planar_frames(q, LENGTHS, base), frames, atol=1e-12)
    # an explicit world normal (the base's z) gives the same; the opposite normal flips the sign
    np.testing.assert_allclose(M.planar_curvatures(frames, plane=base[:3, 2], unwrap=False), q, atol=1e-10)
    np.testing.assert_allclose(M.planar_curvatures(frames, plane=-base[:3, 2], unwrap=False), -q, atol=1e-10)


def test_planar_curvature_unwraps_past_pi():
    t = np.linspace(0, 1, 200)
    q = np.stack([4.5 * t, -4.0 * t], axis=1)  # segments bend beyond +-pi
    frames = np.stack([chain_world(qq, LENGTHS[:2], np.eye(4)) for qq in q])
    np.testing.assert_allclose(M.planar_curvatures(frames), q, atol=1e-10)


def test_plane_detection_by_svd():
    rng = np.random.default_rng(6)
    base = random_base(rng)
    q = rng.uniform(-1, 1, size=(30, 4))
    frames = np.stack([chain_world(qq, LENGTHS, base) for qq in q])
    normal = M.detect_plane(frames)
    assert abs(normal @ base[:3, 2]) == pytest.approx(1.0, abs=1e-9)
    # straight arm at every sample: positions collinear, rotations identity -> not detectable
    straight = np.stack([chain_world(np.zeros(4), LENGTHS, base)] * 5)
    with pytest.raises(DataError, match="give the plane normal"):
        M.detect_plane(straight)


def test_positions_only_needs_the_heading():
    rng = np.random.default_rng(7)
    q = rng.uniform(-1.5, 1.5, size=(25, 4))
    frames = np.stack([chain_world(qq, LENGTHS, np.eye(4)) for qq in q])
    p = frames[..., :3, 3]
    got = M.planar_curvatures_from_positions(p, normal=[0, 0, 1], heading=[1, 0, 0], unwrap=False)
    np.testing.assert_allclose(got, q, atol=1e-10)
    # a heading error e shifts q by (-2e, +2e, -2e, +2e): the non-uniqueness the docs describe
    e = 0.05
    off = M.planar_curvatures_from_positions(p, normal=[0, 0, 1], heading=[np.cos(e), np.sin(e), 0],
                                             unwrap=False)
    np.testing.assert_allclose(off - q, np.broadcast_to([-2 * e, 2 * e, -2 * e, 2 * e], q.shape), atol=1e-10)


# ----------------------------------------------------------------- 3D parametrisation
def test_3d_parametrisation_round_trip_and_planar_limit():
    rng = np.random.default_rng(8)
    d = np.array([0.01, 0.012, 0.01, 0.008])
    # bending angles theta = |(dx, dy)| / d stay below pi (up to 2.7 rad), where the inverse is unique
    q3 = np.concatenate([rng.uniform(-0.015, 0.015, (50, 4, 2)), rng.uniform(-0.01, 0.01, (50, 4, 1))], -1)
    rel = M.segment_transform_3d(q3, d, LENGTHS)
    back, torsion = M.segment_params_3d(rel, d, LENGTHS)
    np.testing.assert_allclose(back, q3, atol=1e-12)
    np.testing.assert_allclose(torsion, 0.0, atol=1e-12)
    frames = M.frames_3d(q3, d, LENGTHS)
    got, _ = M.curvatures_3d(frames, d, LENGTHS)
    np.testing.assert_allclose(got, q3, atol=1e-11)
    # phi = 0 (dy = 0) and no elongation is the planar arm of 001 with q = dx / d
    qp = rng.uniform(-2, 2, size=(10, 4))
    planar = np.stack([qp * d, np.zeros_like(qp), np.zeros_like(qp)], -1)
    ref = np.stack([chain_world(qq, LENGTHS, np.eye(4)) for qq in qp])
    np.testing.assert_allclose(M.frames_3d(planar, d, LENGTHS), ref, atol=1e-12)


def test_3d_closed_form_out_of_plane_bend_and_full_rank_at_straight():
    d, ell = 0.01, 0.1
    theta = np.pi / 2
    # bending towards +z (phi = pi/2): tip at L/theta (sin, 0, 1 - cos), tangent along +z
    t = M.segment_transform_3d(np.array([[0.0, theta * d, 0.0]]), [d], [ell])[0]
    np.testing.assert_allclose(t[:3, 3], [2 * ell / np.pi, 0.0, 2 * ell / np.pi], atol=1e-14)
    np.testing.assert_allclose(t[:3, 0], [0.0, 0.0, 1.0], atol=1e-14)
    # 000's point: the map (dx, dy, dL) -> tip position has a full-rank Jacobian at the straight
    # configuration (central differences, step 1e-6)
    h = 1e-6
    jac = np.empty((3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = M.segment_transform_3d(e[None], [d], [ell])[0, :3, 3]
        minus = M.segment_transform_3d(-e[None], [d], [ell])[0, :3, 3]
        jac[:, k] = (plus - minus) / (2 * h)
    # expected: d p / d dx = (0, L/(2d), 0), d p / d dy = (0, 0, L/(2d)), d p / d dL = (1, 0, 0)
    np.testing.assert_allclose(jac, [[0, 0, 1], [ell / (2 * d), 0, 0], [0, ell / (2 * d), 0]], atol=1e-8)


# ----------------------------------------------------------------- consistency
def test_pcc_consistency_zero_for_pcc_and_large_for_two_arcs():
    rng = np.random.default_rng(9)
    q = rng.uniform(-1, 1, size=(20, 4))
    base = random_base(rng)
    frames = np.stack([chain_world(qq, LENGTHS, base) for qq in q])
    cons = M.pcc_consistency(frames, M.planar_curvatures(frames, unwrap=False), LENGTHS)
    assert cons.max_m.max() < 1e-12 and cons.local_max_m.max() < 1e-12
    # segment 2 made of two half-length arcs of curvature 0.2 and 1.0 rad: not constant curvature
    ell = LENGTHS[1]
    two = eq1(0.2, ell / 2) @ eq1(1.0, ell / 2)
    planar = np.eye(3)
    frames2 = [np.eye(4)]
    for piece in (eq1(0.3, LENGTHS[0]), two, eq1(-0.4, LENGTHS[2])):
        planar = planar @ piece
        f = np.eye(4)
        f[:2, :2], f[:2, 3] = planar[:2, :2], planar[:2, 2]
        frames2.append(f)
    frames2 = np.stack(frames2)[None]
    qrec = M.planar_curvatures(frames2)
    np.testing.assert_allclose(qrec, [[0.3, 1.2, -0.4]], atol=1e-12)  # rotations still add up
    cons2 = M.pcc_consistency(frames2, qrec, LENGTHS[:3])
    # predicted end of segment 2 with its total q = 1.2, from its measured start (independent)
    expected = np.linalg.norm(eq1(1.2, ell)[:2, 2] - two[:2, 2])
    assert cons2.local_error_m[0, 1] == pytest.approx(expected, rel=1e-9)
    assert expected > 1e-3  # a visible millimetre-scale violation
    assert cons2.local_error_m[0, 0] < 1e-12 and cons2.local_error_m[0, 2] < 1e-12
    assert "median_mm" in cons2.table()


# ----------------------------------------------------------------- recording level
def _pose_recording(frames: np.ndarray, scale: float = 1.0, unit: str = "m", names=None) -> Recording:
    t_ns = np.arange(frames.shape[0], dtype=np.int64) * 10_000_000
    poses = M.matrices_to_poses(frames)
    poses[..., :3] *= scale
    names = names or [f"frame/{j}" for j in range(frames.shape[1])]
    return Recording({n: Channel(t_ns, poses[:, j], unit=unit, fields=M.POSE_FIELDS, kind="pose")
                      for j, n in enumerate(names)})


def test_configuration_from_recording_units_and_missing_frames():
    rng = np.random.default_rng(10)
    q = 0.8 * np.sin(np.linspace(0, 6, 120))[:, None] * np.array([1.0, -0.5, 0.7, 0.3])
    base = random_base(rng)
    frames = np.stack([chain_world(qq, LENGTHS, base) for qq in q])
    frames[30, 2] = np.nan  # frame 2 missing at sample 30 -> q2 and q3 missing there
    rec = _pose_recording(frames)
    names = [f"frame/{j}" for j in range(5)]
    res = M.configuration_from_recording(rec, names, LENGTHS)
    assert res.q.unit == "rad" and res.q.kind == "continuous" and res.q.fields == ("q1", "q2", "q3", "q4")
    ok = np.ones(120, bool)
    ok[30] = False
    np.testing.assert_allclose(res.q.values[ok], q[ok], atol=1e-10)
    assert np.isnan(res.q.values[30, 1:3]).all() and np.isfinite(res.q.values[30, [0, 3]]).all()
    assert [(g.start_ns, g.n_missing) for g in res.gaps] == [(300_000_000, 1)]
    assert set(res.channels()) == {"q", "q/pcc_error"}
    assert res.chord_ratio == pytest.approx(1.0, abs=0.05)
    # positions only, with the base frame's heading: the same q (exact data)
    pos_only = M.configuration_from_recording(rec, names, LENGTHS, positions_only=True)
    np.testing.assert_allclose(pos_only.q.values[ok], q[ok], atol=1e-10)
    # the same positions written in mm: detected unless declared
    rec_mm = _pose_recording(frames, 1000.0, unit="")
    with pytest.raises(DataError, match="positions look like mm; declare position_unit = 'mm'"):
        M.configuration_from_recording(rec_mm, names, LENGTHS)
    res_mm = M.configuration_from_recording(rec_mm, names, LENGTHS, position_unit="mm")
    np.testing.assert_allclose(res_mm.q.values[ok], q[ok], atol=1e-10)
    with pytest.raises(DataError, match="positions look like metres"):
        M.configuration_from_recording(rec, names, LENGTHS, position_unit="mm")
    with pytest.raises(ParameterError, match="5 names for 3 segment lengths"):
        M.configuration_from_recording(rec, names, LENGTHS[:3])


def test_configuration_with_straight_calibration_of_misaligned_bodies():
    rng = np.random.default_rng(11)
    n_s = 150
    q = np.zeros((n_s, 4))
    q[50:] = 0.9 * np.sin(np.linspace(0, 5, 100))[:, None] * np.array([1.0, 0.6, -0.8, 0.4])
    base = random_base(rng)
    frames = np.stack([chain_world(qq, LENGTHS, base) for qq in q])
    # rigid bodies defined with arbitrary axes: world pose = PCC frame @ constant offset
    offsets = Rotation.random(5, random_state=3).as_matrix()
    bodies = frames.copy()
    bodies[..., :3, :3] = frames[..., :3, :3] @ offsets
    rec = _pose_recording(bodies)
    names = [f"frame/{j}" for j in range(5)]
    res = M.configuration_from_recording(rec, names, LENGTHS, plane=base[:3, 2], straight=(0.0, 0.45))
    np.testing.assert_allclose(res.q.values, q, atol=1e-9)
    assert res.consistency.max_m.max() < 1e-9
    # without calibration the twist of misaligned bodies is not the curvature
    # (and the self-check says so: refused by default, a warning with check="warn")
    with pytest.raises(DataError, match="straight_s"):
        M.configuration_from_recording(rec, names, LENGTHS, plane=base[:3, 2])
    with pytest.warns(UserWarning, match="PCC residual"):
        raw = M.configuration_from_recording(rec, names, LENGTHS, plane=base[:3, 2], check="warn")
    assert np.abs(raw.q.values - q).max() > 0.1


def test_configuration_3d_model_and_identity_base():
    rng = np.random.default_rng(12)
    d = 0.01
    q3 = np.concatenate([rng.uniform(-0.01, 0.01, (40, 4, 2)), rng.uniform(-0.003, 0.003, (40, 4, 1))], -1)
    frames = M.frames_3d(q3, d, LENGTHS)
    names = [f"frame/{j}" for j in range(1, 5)]
    rec = _pose_recording(frames[:, 1:], names=names)  # base not measured: world frame
    res = M.configuration_from_recording(rec, names, LENGTHS, model="3d", chamber_distance=d)
    assert res.q.unit == "m" and res.q.fields[:3] == ("dx1", "dy1", "dL1")
    np.testing.assert_allclose(res.q.values.reshape(40, 4, 3), q3, atol=1e-11)
    assert res.torsion is not None and np.abs(res.torsion.values).max() < 1e-12
    assert res.consistency.max_m.max() < 1e-12
    with pytest.raises(ParameterError, match="chamber_distance"):
        M.configuration_from_recording(rec, names, LENGTHS, model="3d")

"""Axis conventions of mocap frames (detected or declared) and the self-checks of mocap -> q.

Every case is a lab-like recording (:func:`sensing.mocap.synthetic.mocap_recording`: 100 Hz, 0.3 mm
and 0.3 deg noise, dropped frames) of an arm with known q, composed here from 001 eq. (1) written
out independently of the code under test.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sensing.mocap as M
from sensing.io.manifest import Manifest, apply_manifest
from sensing.io.recording import Channel, Recording
from sensing.mocap.conventions import PCC_MEDIAN_LIMIT, PCC_P95_LIMIT, tangent_rotation
from sensing.mocap.synthetic import mocap_recording
from sysid.errors import DataError

LENGTHS = np.array([0.063, 0.07, 0.055])
NAMES = ["/tf/base", "/tf/end1", "/tf/end2", "/tf/end3"]
# q error of mocap noise: 0.3 deg per axis on both frames of a segment gives a twist error of
# sqrt(2) * 0.3 deg = 7.4 mrad sd; an RMS bound of 15 mrad is twice that (and a sign flip or a
# wrong axis gives hundreds of mrad)
Q_RMS_TOL = 0.015


def planar_run_from(q: np.ndarray) -> np.ndarray:
    """Planar frames (N, 4, 3, 3) of 001 eq. (1) for a given q (N, 3)."""
    n = q.shape[0]
    frames = np.zeros((n, 4, 3, 3))
    frames[:, 0] = np.eye(3)
    acc = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for i in range(3):
        c, s, qi, ell = np.cos(q[:, i]), np.sin(q[:, i]), q[:, i], LENGTHS[i]
        small = np.abs(qi) < 1e-6
        safe = np.where(small, 1.0, qi)
        seg = np.zeros((n, 3, 3))
        seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1], seg[:, 2, 2] = c, -s, s, c, 1.0
        seg[:, 0, 2] = np.where(small, ell * (1 - qi ** 2 / 6), ell * s / safe)
        seg[:, 1, 2] = np.where(small, ell * qi / 2, ell * (1 - c) / safe)
        acc = acc @ seg
        frames[:, i + 1] = acc
    return frames


def planar_run(duration_s: float = 3.0, rate_hz: float = 500.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, q (N, 3) and planar 3x3 frames (N, 4, 3, 3) of 001 eq. (1), composed here."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    q = np.stack([0.7 * np.sin(2 * np.pi * 0.5 * (i + 1) * t + i) for i in range(3)], axis=1)
    return t, q, planar_run_from(q)


RUN = planar_run()


def record(seed: int, **kw: object) -> Recording:
    t, _, frames = RUN
    return mocap_recording(t, frames, t[::10], np.zeros((t[::10].size, 1)), seed=seed, **kw)


def truth_on(res: M.ConfigurationResult) -> np.ndarray:
    t, q, _ = RUN
    return np.stack([np.interp(res.q.t_s, t, q[:, i]) for i in range(3)], axis=1)


def q_rms(res: M.ConfigurationResult) -> float:
    e = res.q.values - truth_on(res)
    return float(np.sqrt(np.nanmean(e ** 2)))


# world-from-plane rotations (columns: images of the planar x, y and of the normal)
HANGING = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # x down, y = world x, normal -y
VERTICAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # x level, y up, normal -y
TILTED = Rotation.from_rotvec([0.4, -0.9, 0.2]).as_matrix()


@pytest.mark.parametrize("world", [np.eye(3), VERTICAL, HANGING, TILTED,
                                   *Rotation.random(3, random_state=7).as_matrix()],
                         ids=["level", "vertical", "hanging", "tilted", "random0", "random1", "random2"])
def test_detected_plane_is_oriented_by_the_base_for_any_base_rotation(world):
    rec = record(1, world_from_plane=world, origin_m=(0.3, -1.2, 0.8))
    for plane in ("auto", "base"):
        res = M.configuration_from_recording(rec, NAMES, LENGTHS, plane=plane)
        assert q_rms(res) < Q_RMS_TOL, plane
    # the detected normal is the base's +z (the README's convention), never its opposite
    assert res.plane_normal is None
    auto = M.configuration_from_recording(rec, NAMES, LENGTHS, plane="auto")
    assert auto.plane_normal @ world[:, 2] > 0.999


def test_detect_plane_keeps_the_base_sign_on_exact_frames():
    # hanging arm, exact frames: the old rule (largest world component positive) flipped it
    _, q, frames = RUN
    local = np.zeros(frames.shape[:2] + (3, 3))
    local[..., :2, :2] = frames[..., :2, :2]
    local[..., 2, 2] = 1.0
    f4 = np.zeros(frames.shape[:2] + (4, 4))
    f4[..., :3, :3] = HANGING @ local
    f4[..., :3, 3] = np.einsum("ij,nfj->nfi", HANGING[:, :2], frames[..., :2, 2])
    f4[..., 3, 3] = 1.0
    n = M.detect_plane(f4)
    np.testing.assert_allclose(n, HANGING[:, 2], atol=1e-9)
    np.testing.assert_allclose(M.planar_curvatures(f4, plane="auto"), q, atol=1e-9)


# body_rotation B (recorded orientation = R_pcc @ B) written out from the documented convention:
# tangent y: PCC (x, y, z) = body (y, z, x); z: body (z, x, y); -y: (-y, z, -x); -z: (-z, x, -y).
# Column k of B is the PCC-frame coordinate of body axis k.
BODY = {
    "y": np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float),
    "z": np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float),
    "-y": np.array([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], float),
    "-z": np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], float),
}


@pytest.mark.parametrize("axis", ["y", "z", "-y", "-z"])
def test_body_tangent_axis_detected_or_declared_planar(axis):
    b = BODY[axis]
    # the hand-written bodies: body axis `axis` is the PCC tangent (PCC x)
    k = "xyz".index(axis[-1])
    assert b[0, k] == (-1.0 if axis.startswith("-") else 1.0)
    np.testing.assert_allclose(b @ tangent_rotation(axis), np.eye(3), atol=1e-12)
    rec = record(2, world_from_plane=TILTED, body_rotation=b)
    with pytest.warns(UserWarning, match=f'tangent_axis = "{axis}"'):
        found = M.configuration_from_recording(rec, NAMES, LENGTHS, plane="base")
    assert found.tangent_axis == axis and q_rms(found) < Q_RMS_TOL
    declared = M.configuration_from_recording(rec, NAMES, LENGTHS, plane="base", tangent_axis=axis)
    assert q_rms(declared) < Q_RMS_TOL
    # declared wrong: refused, naming the right axis
    with pytest.raises(DataError, match=f'tangent_axis = "{axis}"'):
        M.configuration_from_recording(rec, NAMES, LENGTHS, plane="base", tangent_axis="x")


def _pose_rec(frames: np.ndarray, rng: np.random.Generator, names: list[str]) -> Recording:
    """Pose channels at 100 Hz with 0.3 mm / 0.3 deg noise (as a mocap program writes them)."""
    n_s, n_f = frames.shape[:2]
    t_ns = np.arange(n_s, dtype=np.int64) * 10_000_000
    noise = Rotation.from_rotvec(rng.normal(scale=np.deg2rad(0.3), size=(n_s * n_f, 3))).as_matrix()
    rot = frames[..., :3, :3] @ noise.reshape(n_s, n_f, 3, 3)
    pos = frames[..., :3, 3] + rng.normal(scale=3e-4, size=(n_s, n_f, 3))
    poses = np.concatenate([pos, M.matrix_to_quat(rot)], axis=-1)
    return Recording({n: Channel(t_ns, poses[:, j], unit="m", fields=M.POSE_FIELDS, kind="pose")
                      for j, n in enumerate(names)})


def test_3d_frames_with_a_z_tangent():
    # 000's parametrisation with bodies whose z is the tangent (many rigid-body exports)
    rng = np.random.default_rng(3)
    d = 0.01
    t = np.linspace(0, 3, 300)
    q3 = np.stack([0.006 * np.sin(2 * np.pi * 0.5 * t[:, None] + np.arange(3)),
                   0.005 * np.cos(2 * np.pi * 0.7 * t[:, None] + np.arange(3)),
                   0.002 * np.sin(2 * np.pi * 0.3 * t[:, None])[:, [0, 0, 0]]], axis=-1)
    base = np.eye(4)
    base[:3, :3] = TILTED
    frames = M.frames_3d(q3, d, LENGTHS, base)
    bodies = frames.copy()
    bodies[..., :3, :3] = frames[..., :3, :3] @ BODY["z"]
    names = [f"frame/{j}" for j in range(4)]
    rec = _pose_rec(bodies, rng, names)
    with pytest.warns(UserWarning, match='tangent_axis = "z"'):
        res = M.configuration_from_recording(rec, names, LENGTHS, model="3d", chamber_distance=d)
    # (dx, dy) error of 0.3 deg rotation noise: d * sqrt(2) * 5.2 mrad = 0.07 mm sd; dL from 0.3 mm
    # position noise on the chord: ~0.5 mm sd.  Bounds: 0.2 mm and 1.2 mm RMS.
    err = res.q.values.reshape(-1, 3, 3) - q3
    assert np.sqrt(np.mean(err[..., :2] ** 2)) < 2e-4
    assert np.sqrt(np.mean(err[..., 2] ** 2)) < 1.2e-3
    assert np.abs(q3[..., 0]).max() > 5e-3  # dx is not trivially zero in the truth
    with pytest.raises(DataError, match='tangent_axis = "z"'):
        M.configuration_from_recording(rec, names, LENGTHS, model="3d", chamber_distance=d, tangent_axis="x")
    # bodies with unrelated axes (a straight calibration is needed): refused, naming straight_s
    odd = frames.copy()
    odd[..., :3, :3] = frames[..., :3, :3] @ Rotation.random(4, random_state=5).as_matrix()
    with pytest.raises(DataError, match="straight_s"):
        M.configuration_from_recording(_pose_rec(odd, rng, names), names, LENGTHS, model="3d", chamber_distance=d)


def test_noise_only_recordings_pass_with_margin():
    # the thresholds are fractions of the segment length: mocap noise must stay far below them
    worst_med, worst_p95 = 0.0, 0.0
    for seed in range(4):
        rec = record(10 + seed, world_from_plane=Rotation.random(random_state=seed).as_matrix())
        res = M.configuration_from_recording(rec, NAMES, LENGTHS)
        worst_med = max(worst_med, float(np.max(res.consistency.local_median_m / LENGTHS)))
        worst_p95 = max(worst_p95, float(np.max(res.consistency.local_p95_m / LENGTHS)))
    # a factor of 4 below the limits at least (measured: about 1.5 % and 2.5 %)
    assert worst_med < PCC_MEDIAN_LIMIT / 4 and worst_p95 < PCC_P95_LIMIT / 4


def test_frames_listed_tip_to_base_are_refused():
    rec = record(4, world_from_plane=HANGING)
    with pytest.raises(DataError, match="tip -> base"):
        M.configuration_from_recording(rec, NAMES[::-1], LENGTHS[::-1])
    # ends only (base = world frame), reversed: the same
    with pytest.raises(DataError, match="tip -> base"):
        M.configuration_from_recording(rec, NAMES[1:][::-1], LENGTHS[::-1])
    # warn mode goes on with a warning; off is silent
    with pytest.warns(UserWarning, match="tip -> base"):
        M.configuration_from_recording(rec, NAMES[::-1], LENGTHS[::-1], check="warn")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning would fail here
        M.configuration_from_recording(rec, NAMES[::-1], LENGTHS[::-1], check="off", tangent_axis="x")


MANIFEST = """
version = 1
[arm]
n_segments = 3
lengths_m = [0.063, 0.07, 0.055]
{arm}
[units]
position = "m"
{units}
[command.0]
channel = "/commands"
field = 0
[frame.0]
channel = "/tf/base"
[frame.1]
channel = "/tf/end1"
[frame.2]
channel = "/tf/end2"
[frame.3]
channel = "/tf/end3"
"""


def _through_manifest(rec: Recording, arm: str = "", units: str = "") -> tuple[Recording, Manifest]:
    man = Manifest.from_toml(MANIFEST.format(arm=arm, units=units))
    return apply_manifest(rec, man), man


def test_wrong_up_axis_with_a_declared_plane_is_refused():
    rec = record(5)  # z-up world, arm in the x-y plane
    frames = [f"frame/{j}" for j in range(4)]
    good, _ = _through_manifest(rec, 'plane = [0.0, 0.0, 1.0]', 'up_axis = "z"')
    assert q_rms(M.configuration_from_recording(good, frames, LENGTHS, plane=(0.0, 0.0, 1.0))) < Q_RMS_TOL
    bad, _ = _through_manifest(rec, 'plane = [0.0, 0.0, 1.0]', 'up_axis = "y"')
    with pytest.raises(DataError, match=r"90 deg from the plane.*up_axis"):
        M.configuration_from_recording(bad, frames, LENGTHS, plane=(0.0, 0.0, 1.0))


def test_swapped_quaternion_order_of_unnamed_columns_is_refused():
    rec = record(6, world_from_plane=TILTED)
    # a table export without names, quaternion scalar first (w, x, y, z)
    chans = {}
    for n in NAMES:
        v = rec[n].values
        chans[n] = Channel(rec[n].t_ns, np.concatenate([v[:, :3], v[:, [6, 3, 4, 5]]], axis=1), unit="m",
                           fields=("c0", "c1", "c2", "c3", "c4", "c5", "c6"), kind="pose")
    chans["/commands"] = rec["/commands"]
    raw = Recording(chans)
    frames = [f"frame/{j}" for j in range(4)]
    ok, _ = _through_manifest(raw, units='quaternion_order = "wxyz"')
    assert q_rms(M.configuration_from_recording(ok, frames, LENGTHS)) < Q_RMS_TOL
    wrong, _ = _through_manifest(raw)  # default xyzw: misread
    with pytest.raises(DataError, match='quaternion_order = "wxyz"'):
        M.configuration_from_recording(wrong, frames, LENGTHS)


def test_manifest_keys_round_trip():
    man = Manifest.from_toml(MANIFEST.format(arm='tangent_axis = "-z"\nstraight_s = [0.5, 1.5]\nq_checks = "warn"',
                                             units=""))
    assert man.arm.tangent_axis == "-z" and man.arm.straight_s == (0.5, 1.5) and man.arm.q_checks == "warn"
    again = Manifest.from_toml(man.to_toml())
    assert again.arm == man.arm
    with pytest.raises(Exception, match="tangent_axis"):
        Manifest.from_toml(MANIFEST.format(arm='tangent_axis = "w"', units=""))
    with pytest.raises(Exception, match="straight_s"):
        Manifest.from_toml(MANIFEST.format(arm="straight_s = [2.0, 1.0]", units=""))
    with pytest.raises(Exception, match="q_checks"):
        Manifest.from_toml(MANIFEST.format(arm='q_checks = "maybe"', units=""))


def test_real_hsa_poses_have_a_z_tangent(realdata):
    # a real handed-shearing-auxetic run (Z-up poses of the base and the platform): the bodies' z is
    # the backbone; read with x as the tangent, constant curvature misses by more than the length
    from sensing.io.hsa import read_hsa

    rec = read_hsa(realdata / "hsa-kinematic-model-tudelft" / "experiments" / "20221011_174514")
    names = ["rigid_body/base", "rigid_body/platform"]
    gap = rec["rigid_body/platform"].values[:, :3] - rec["rigid_body/base"].values[:, :3]
    ell = [float(np.median(np.linalg.norm(gap, axis=1)))]  # about 0.13 m
    with pytest.warns(UserWarning, match='tangent_axis = "z"'):
        res = M.configuration_from_recording(rec, names, ell, model="3d", chamber_distance=0.02)
    # measured: 3.9 mm median (3 % of the length), against 183 mm with x as the tangent
    assert res.tangent_axis == "z" and res.consistency.local_median_m[0] < 0.05 * ell[0]
    with pytest.raises(DataError, match=r'PCC residual median [\d.]+ mm.*tangent_axis = "z"'):
        M.configuration_from_recording(rec, names, ell, model="3d", chamber_distance=0.02, tangent_axis="x")


def test_straight_s_in_the_manifest_calibrates_arbitrary_bodies():
    from sensing.pipeline import load_experiments

    # the arm is straight for its first 0.6 s, then bends; the mocap program's bodies have random axes
    t, q, _ = RUN
    q_st = q * np.clip((t - 0.6) / 0.2, 0.0, 1.0)[:, None]
    run = planar_run_from(q_st)
    rec = mocap_recording(t, run, t[::10], np.zeros((t[::10].size, 1)), seed=8, world_from_plane=TILTED,
                          body_rotation=Rotation.random(4, random_state=9).as_matrix())
    plane = "plane = [{:.6f}, {:.6f}, {:.6f}]".format(*TILTED[:, 2])
    with pytest.raises(DataError, match="straight_s"):
        load_experiments(rec, Manifest.from_toml(MANIFEST.format(arm=plane, units="")), min_duration_s=0.5)
    man = Manifest.from_toml(MANIFEST.format(arm=plane + "\nstraight_s = [0.0, 0.5]", units=""))
    data = load_experiments(rec, man, min_duration_s=0.5)
    for e, meas in zip(data.experiments, data.measured_q):
        q_true = np.stack([np.interp(e.t + (int(e.source["t0_ns"]) - int(rec["/tf/base"].t_ns[0])) * 1e-9, t,
                                     q_st[:, i]) for i in range(3)], axis=1)
        assert np.sqrt(np.nanmean((meas - q_true) ** 2)) < Q_RMS_TOL



# ----------------------------------------------------------------- step-response signs
def _lagged_steps(gains, sigma=3e-3, seed=0):
    """100 Hz samples of q_i = g_i * (u_i through a first-order lag, tau = 0.1 s), the exact
    zero-order-hold recursion, plus white noise; two actuators stepped at different times."""
    rng = np.random.default_rng(seed)
    t = np.arange(400) * 0.01
    u = np.zeros((t.size, 2))
    u[t >= 0.5, 0], u[t >= 2.0, 0] = 300.0, 100.0
    u[t >= 1.0, 1], u[t >= 3.0, 1] = 250.0, 500.0
    a = np.exp(-0.01 / 0.1)
    x = np.zeros_like(u)
    for k in range(1, t.size):
        x[k] = a * x[k - 1] + (1 - a) * u[k - 1]
    return t, u, x * np.asarray(gains) + rng.normal(0, sigma, u.shape), np.full(2, sigma**2)


def test_step_signs_recover_the_static_gain_and_flag_a_negated_segment():
    from sensing.mocap.conventions import step_sign_failure, step_signs

    gains = np.array([3e-4, -2e-4])  # rad/tick: actuator 2 acts against the model's sign
    t, u, q, r = _lagged_steps(gains)
    signs = step_signs([(t, u, q, r)])
    assert [s.segment for s in signs] == [1, 2] and [s.n_steps for s in signs] == [2, 2]
    # every hold lasts >= 1 s = 10 tau, so the settled levels are the static gain times the command
    # (to e^-7.5 = 6e-4); each level is the mean of 25 noisy samples (0.6 mrad), a level change of
    # 0.03-0.08 rad is then known to 1-3 %: 6 % is about 3 of those
    np.testing.assert_allclose([s.slope for s in signs], gains, rtol=0.06)
    assert signs[0].z > 20 and not signs[0].opposite
    assert signs[1].z < -20 and signs[1].opposite and signs[1].n_opposite == 2
    msg = step_sign_failure(signs, "tick")
    assert msg is not None and "segment 2:" in msg and "segment 1:" not in msg
    assert "[command.1] scale = -1" in msg and "+250 tick step moved q2 by -0.0" in msg  # about -0.05 rad
    # the commands of both actuators negated: every segment bends against its command
    both = step_sign_failure(step_signs([(t, -u, q * [1, -1], r)]), "tick")
    assert both is not None and "every segment" in both and "[arm] plane" in both


def test_step_signs_say_nothing_without_clear_excitation():
    from sensing.mocap.conventions import step_sign_failure, step_signs

    # a response of 0.1-0.3 mrad, below the 0.85 mrad noise of a level change: unclear, not refused
    t, u, q, r = _lagged_steps([1e-6, -1e-6])
    signs = step_signs([(t, u, q, r)])
    assert all(abs(s.z) < 5 for s in signs) and step_sign_failure(signs) is None
    # no command steps at all (a static hold), or one command for two segments: nothing to say
    assert step_signs([(t, np.zeros_like(u), q, r)]) == []
    assert step_signs([(t, u[:, :1], q, r)]) == []

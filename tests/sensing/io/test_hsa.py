"""TU Delft HSA dataset reader: a folder written by hand in the dataset's layout, and the real runs
(counts, rates and durations from PROVENANCE.md; poses against the authors' own processed poses)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensing.io import read_recording
from sensing.io.hsa import Y_UP_TO_Z_UP, _z_up, read_hsa
from sensing.io.recording import Gap
from sysid.errors import FileFormatError

RUNS = ["20221011_174514", "20221011_182754", "20221011_184131", "20221012_101903", "20221012_103309",
        "20221012_140717", "20221012_153814"]


def _write_run(folder, n=5):
    folder.mkdir()
    t0 = 1665510316.702
    (folder / "time_history.csv").write_text("".join(f"{t0 + 0.108 * i:.3f}\n" for i in range(n)))
    (folder / "experiment_time_history.csv").write_text("".join(f"{1.0 + 0.108 * i}\n" for i in range(n)))
    (folder / "setpoint_time_history.csv").write_text("".join(f"{0.108 * i}\n" for i in range(n)))
    (folder / "goal_positions_history.csv").write_text("".join(f"{10 + i},3575,-88,3999\n" for i in range(n)))
    pres = ["0,0,0,0"] + [f"{10 + i},3576,-87,3999" for i in range(1, n)]
    (folder / "present_positions_history.csv").write_text("\n".join(pres) + "\n")
    (folder / "present_velocities_history.csv").write_text("0,0,0,0\n" * n)
    (folder / "present_loads_history.csv").write_text("0,0,0,0\n" + "0,0,-3,-1\n" * (n - 1))
    s = math.sin(math.pi / 4)
    rows = []
    for f in range(1, n + 1):
        if f == 3:
            continue  # frame 3 lost for every body
        rows.append(f"{f},2,0,0,0,-1,0.38,0.046,0.127")  # base, quaternion [qx,qy,qz,qw] then x,y,z
        rows.append(f"{f},3,0,{s},0,{s},1.0,2.0,3.0" if f != 4 else f"{f},3,0,0,0,1,0,0,0")
    (folder / "mocap_frame_data_history.csv").write_text("\n".join(rows) + "\n")


def test_handwritten_run(tmp_path):
    folder = tmp_path / "20240101_000000"
    _write_run(folder)
    rec = read_recording(folder)  # dispatched: a folder in the HSA layout
    goal = rec["servo/goal_position"]
    assert goal.kind == "command" and goal.unit == "tick" and goal.fields == ("motor0", "motor1", "motor2", "motor3")
    # Unix seconds with 3 decimals are read exactly as nanoseconds
    assert goal.t_ns[0] == 1_665_510_316_702_000_000 and goal.t_ns[1] == 1_665_510_316_810_000_000
    pres = rec["servo/present_position"]
    assert np.isnan(pres.values[0]).all() and pres.values[1, 0] == 11
    assert Gap("servo/present_position", int(pres.t_ns[0]), int(pres.t_ns[0]), 1, "zero first row") in rec.gaps
    assert Gap("servo/present_load", int(pres.t_ns[0]), int(pres.t_ns[0]), 1, "zero first row") in rec.gaps
    plat = rec["rigid_body/platform"]
    assert plat.kind == "pose" and plat.n_samples == 5
    # Y-up (1, 2, 3) -> Z-up (x, -z, y) = (1, -3, 2); 90 deg about world Y (up) -> 90 deg about Z
    np.testing.assert_allclose(plat.values[0, :3], [1.0, -3.0, 2.0], rtol=0, atol=1e-15)
    s = math.sin(math.pi / 4)
    np.testing.assert_allclose(plat.values[0, 3:], [0.0, 0.0, s, s], rtol=0, atol=1e-15)
    # frame k (1-based) belongs to step k - 1: frame 3 missing, frame 4 all zeros
    assert np.isnan(plat.values[2]).all() and np.isnan(plat.values[3]).all()
    t = plat.t_ns
    assert Gap("rigid_body/platform", int(t[2]), int(t[2]), 1, "missing frame") in rec.gaps
    assert Gap("rigid_body/platform", int(t[3]), int(t[3]), 1, "zeros-as-missing") in rec.gaps
    yup = read_hsa(folder, z_up=False)["rigid_body/platform"]
    np.testing.assert_allclose(yup.values[0, :3], [1.0, 2.0, 3.0], rtol=0, atol=1e-15)


def test_z_up_orientation_matches_conjugated_rotation():
    rng = np.random.default_rng(3)
    q = Rotation.random(20, random_state=rng).as_quat()  # scalar last
    pose = np.column_stack([rng.normal(size=(20, 3)), q])
    out = _z_up(pose)
    want = Y_UP_TO_Z_UP @ Rotation.from_quat(q).as_matrix() @ Y_UP_TO_Z_UP.T
    got = Rotation.from_quat(out[:, 3:]).as_matrix()
    np.testing.assert_allclose(got, want, atol=1e-12)  # two formulations, float64 rounding
    assert np.linalg.det(Y_UP_TO_Z_UP) == pytest.approx(1.0)  # a proper rotation
    np.testing.assert_allclose(Y_UP_TO_Z_UP @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])  # world up becomes +z


def test_not_an_hsa_folder(tmp_path):
    with pytest.raises(FileFormatError, match="time_history.csv"):
        read_hsa(tmp_path)


def test_real_run_counts_rates_and_units(realdata):
    folder = realdata / "hsa-kinematic-model-tudelft" / "experiments" / "20221011_174514"
    rec = read_hsa(folder)
    n = 2371  # rows of every per-step file; 7113 mocap rows = 3 bodies x 2371 frames
    for name in ("servo/goal_position", "servo/present_position", "rigid_body/base", "rigid_body/platform",
                 "rigid_body/ring"):
        assert rec[name].n_samples == n
    goal = rec["servo/goal_position"]
    # PROVENANCE: median step 0.108 s (about 9.3 Hz); the logged steps are 0.108000040 s in float
    assert goal.rate_hz == pytest.approx(1 / 0.108, rel=1e-6)
    # the Unix clock spans what the experiment clock (a separate file) spans, to its 1 ms resolution
    exp = rec["clock/experiment_time"].values[:, 0]
    assert (goal.t_ns[-1] - goal.t_ns[0]) * 1e-9 == pytest.approx(exp[-1] - exp[0], abs=2e-3)
    assert len(rec.metadata["files"]) == 8 and len(rec.metadata["sha256"]) == 64  # provenance of every file
    assert rec.gaps_of("servo/present_position") == [
        Gap("servo/present_position", int(goal.t_ns[0]), int(goal.t_ns[0]), 1, "zero first row")]
    base, plat = rec["rigid_body/base"].values, rec["rigid_body/platform"].values
    np.testing.assert_allclose(np.linalg.norm(plat[:, 3:], axis=1), 1.0, atol=1e-5)  # float32-logged quaternions
    # Z up: the platform is about 12 cm above the base and nearly centred over it
    rel = np.median(plat[:, :3] - base[:, :3], axis=0)
    assert 0.05 < rel[2] < 0.2 and np.hypot(rel[0], rel[1]) < 0.02


@pytest.mark.parametrize(
    ("run", "npz"),
    [("20221011_174514", "inverse_kinematics_results_spcs_n_S-1.npz"),
     ("20221012_103309", "inverse_kinematics_results_spcs_n_S-2.npz")],
)
def test_real_poses_match_the_authors_processed_poses(realdata, run, npz):
    """The authors' tip pose of rod 23 (``T_ss[..., 2]``), rebuilt from our Z-up poses with their script's
    offsets: base markers 3.5 mm above the plate, rod 23 at (24, 24) mm, 25 mm proximal and
    20 + 7 + 7.5 mm distal rigid parts, x-y tip calibration at the first sample."""
    folder = realdata / "hsa-kinematic-model-tudelft" / "experiments" / run
    rec = read_hsa(folder)
    ref = np.load(folder / npz)
    idx = ref["sample_idx_ss"].astype(int)
    base, plat = rec["rigid_body/base"].values, rec["rigid_body/platform"].values
    # Their script read each headerless file with a header row: the first line of every file was
    # lost, so their sample j is our step j + 1 for the clocks, frame j + 2 for the base (the very
    # first mocap row, a base row, was lost) and frame j + 1 for the platform.
    np.testing.assert_allclose(ref["time_ss"], rec["clock/experiment_time"].values[idx + 1, 0], atol=1e-4)
    b, p = base[1:], plat[:-1]
    rel = p[:, :3] - (b[:, :3] - [0.0, 0.0, 3.5e-3])
    r_p = Rotation.from_quat(p[:, 3:]).as_matrix()
    d2 = np.array([24e-3 + rel[0, 0], 24e-3 + rel[0, 1], (20 + 7 + 7.5) * 1e-3])
    tip = np.array([24e-3, 24e-3, -25e-3]) + rel - r_p @ d2
    # their arrays are float32: positions < 0.1 m to ~1e-8 m, rotation entries to ~1e-7
    np.testing.assert_allclose(tip[idx], ref["T_ss"][:, :3, 3, 2], atol=1e-6)
    np.testing.assert_allclose(r_p[idx], ref["T_ss"][:, :3, :3, 2], atol=1e-6)


def test_all_real_runs(realdata):
    """PROVENANCE: durations 272-2233 s (experiment clock); 20221012_140717 has motors only."""
    for run in RUNS:
        rec = read_hsa(realdata / "hsa-kinematic-model-tudelft" / "experiments" / run)
        exp = rec["clock/experiment_time"].values[:, 0]
        assert 270 < exp[-1] < 2240
        has_mocap = any(n.startswith("rigid_body/") for n in rec.names)
        assert has_mocap == (run != "20221012_140717")
        assert rec["servo/goal_position"].rate_hz == pytest.approx(1 / 0.108, rel=1e-3)

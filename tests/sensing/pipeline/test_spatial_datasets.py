"""The spatial manifest keys, the bundled ``sopra_sim`` dataset, and its loading into experiments.

Checked against things the code under test does not compute: hand-written manifests and their
expected one-line errors, the planar manifests bundled before the spatial keys existed (unchanged
byte for byte), the simulator's noiseless ``/truth/q`` stored beside the mocap, the closed-form
noise of ``(dx, dy, dL)`` computed from frames with the dataset's mocap noise, and the gravity
turned by the mount rotation written in ``truth.toml``.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sensing.io.manifest import Manifest
from sensing.pipeline.datasets import (
    CARD_NAME,
    compare_regenerated,
    dataset_folder,
    quantise_recording,
    read_dataset_recording,
    verify_dataset,
)
from sensing.pipeline.spatial_datasets import (
    POS_NOISE_M,
    ROT_NOISE_DEG,
    SOPRA_RECORDS,
    rest_configuration,
    sopra_record,
    sopra_truth,
)
from sensing.pipeline.spatial_load import is_spatial_manifest, load_spatial_experiments, spatial_prior
from sysid.errors import DataError, ParameterError
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams

ROOT = Path(__file__).resolve().parents[3] / "datasets"
SOPRA = ROOT / "sopra_sim"

SPATIAL_ARM = """version = 1
[arm]
model = "spatial"
n_segments = 2
lengths_m = [0.1, 0.1]
chambers_per_segment = 3
chamber_first_angle_deg = 15.0
chamber_radius_m = [0.012, 0.011]
chamber_area_m2 = 5e-5
gravity_m_s2 = [0.0, -9.81, 0.0]
[units]
up_axis = "y"
"""


# ------------------------------------------------------------------ manifest keys
def test_spatial_keys_parse_and_round_trip_through_the_writer():
    man = Manifest.from_toml(SPATIAL_ARM)
    a = man.arm
    assert (a.model, a.chambers_per_segment, a.chamber_first_angle_deg) == ("spatial", 3, 15.0)
    assert a.chamber_radius_m == (0.012, 0.011) and a.chamber_area_m2 == (5e-5,)
    assert a.gravity_m_s2 == (0.0, -9.81, 0.0)
    assert Manifest.from_toml(man.to_toml()) == man
    assert is_spatial_manifest(man) and not is_spatial_manifest(Manifest.from_toml("[arm]\nn_segments = 2\n"))
    listed = Manifest.from_toml(SPATIAL_ARM.replace("chamber_first_angle_deg = 15.0",
                                                    "chamber_angles_deg = [0.0, 100.0, 250.0]"))
    assert listed.arm.chamber_angles_deg == (0.0, 100.0, 250.0)
    assert Manifest.from_toml(listed.to_toml()) == listed


def test_the_documented_spatial_example_parses():
    import textwrap

    import sensing.io.manifest as doc_mod

    doc = doc_mod.__doc__
    start = doc.index("Spatial arms")
    block = textwrap.dedent(doc[doc.index("::", start) + 2:doc.index("Reader options")])
    arm = Manifest.from_toml(block).arm
    assert (arm.model, arm.chambers_per_segment, arm.gravity_m_s2) == ("spatial", 3, (0.0, 0.0, -9.81))


def test_every_bundled_planar_manifest_reads_and_writes_as_before():
    # written by the manifest writer before the spatial keys existed: the same bytes come back
    for folder in sorted(p for p in ROOT.iterdir() if p.is_dir() and p.name != "sopra_sim"):
        text = (folder / "manifest.toml").read_text(encoding="utf-8")
        man = Manifest.from_toml(text)
        assert man.arm.model is None and not is_spatial_manifest(man), folder.name
        assert man.to_toml() == text, folder.name


@pytest.mark.parametrize("edit, key, fix", [
    (("chambers_per_segment = 3\n", ""), "chambers_per_segment", "write chambers_per_segment = 3"),
    (("chamber_radius_m = [0.012, 0.011]\n", ""), "chamber_radius_m", "write chamber_radius_m"),
    (("chamber_area_m2 = 5e-5\n", ""), "chamber_area_m2", "write chamber_area_m2"),
    (("gravity_m_s2 = [0.0, -9.81, 0.0]\n", ""), "gravity_m_s2", "[0.0, 0.0, -9.81]"),
    (('model = "spatial"', 'model = "3d"'), "model", 'model = "spatial"'),
    (('model = "spatial"\n', ""), "chambers_per_segment", 'add model = "spatial"'),
    (("chambers_per_segment = 3", "chambers_per_segment = 2"), "chambers_per_segment", "3 or more"),
    (("chambers_per_segment = 3", "chambers_per_segment = 3.0"), "chambers_per_segment", "whole number"),
    (("chamber_first_angle_deg = 15.0", "chamber_first_angle_deg = 15.0\nchamber_angles_deg = [0.0, 120.0, 240.0]"),
     "chamber_angles_deg", "not both"),
    (("chamber_first_angle_deg = 15.0", "chamber_angles_deg = [0.0, 180.0]"), "chamber_angles_deg",
     "one angle in degrees per chamber"),
    (("[0.012, 0.011]", "[0.012, 0.011, 0.01]"), "chamber_radius_m", "one value for all segments or one per segment"),
    (("chamber_area_m2 = 5e-5", "chamber_area_m2 = -5e-5"), "chamber_area_m2", "> 0"),
    (("[0.0, -9.81, 0.0]", "[0.0, -9.81]"), "gravity_m_s2", "expected 3 numbers"),
    (("[0.0, -9.81, 0.0]", '"down"'), "gravity_m_s2", "expected 3 numbers"),
])
def test_wrong_or_missing_spatial_keys_give_one_line_naming_key_and_fix(edit, key, fix):
    with pytest.raises(ParameterError) as err:
        Manifest.from_toml(SPATIAL_ARM.replace(*edit))
    msg = str(err.value)
    assert "\n" not in msg and f"[arm] {key}" in msg and fix in msg, msg


# ------------------------------------------------------------------ the bundled dataset
def test_sopra_sim_is_bundled_small_with_its_truth_and_manifest():
    folder = dataset_folder("sopra_sim")
    assert folder == SOPRA and verify_dataset(folder) == []
    assert sum(p.stat().st_size for p in folder.iterdir()) <= 2e6  # [bytes] the dataset's budget
    assert "softarm simulate sopra_sim --out datasets/sopra_sim" in (folder / CARD_NAME).read_text(encoding="utf-8")
    assert sorted(p.stem for p in folder.glob("*.mcap")) == sorted(SOPRA_RECORDS)
    truth = SpatialArmParams.load(folder / "truth.toml")
    assert truth == sopra_truth()
    doc = tomllib.loads((folder / "truth.toml").read_text(encoding="utf-8"))["dataset"]
    rot = np.asarray(doc["world_from_base"])
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-11)  # a rotation, stored to 12 decimals
    # gravity in the base frame is the world's down turned by the mount: R_wb^T (0, 0, -9.81)
    np.testing.assert_allclose(truth.gravity_vector, rot.T @ np.asarray(doc["gravity_world_m_per_s2"]), atol=1e-10)
    assert truth.gravity_vector[0] > 9.7  # hanging: gravity along the straight arm, up to the mount's tilt
    man = Manifest.load(folder / "manifest.toml")
    assert man.arm.model == "spatial" and man.arm.chambers_per_segment == 3 and man.arm.tangent_axis == "x"
    assert [c.unit for c in man.commands] == ["bar"] * 6 and len(man.frames) == 3


def test_a_regenerated_record_matches_the_bundled_one(tmp_path):
    # the whole folder is regenerated by tests/sensing/pipeline/test_datasets.py; here one record, checked
    # with the same portable rule (decoded values within one rounding step)
    from sensing.io.mcap_io import write_mcap

    (tmp_path / "made").mkdir()
    (tmp_path / "bundled").mkdir()
    write_mcap(quantise_recording(sopra_record("step_1")), tmp_path / "made" / "step_1.mcap", compression="none",
               layout={"/truth/q": "Float32MultiArray"}, chunk_duration_s=None)
    shutil.copy(SOPRA / "step_1.mcap", tmp_path / "bundled" / "step_1.mcap")
    assert compare_regenerated(tmp_path / "made", tmp_path / "bundled") == []


def test_each_record_starts_at_rest_under_its_first_pressures():
    truth = sopra_truth()
    raw = read_dataset_recording(SOPRA, "random_1.mcap", manifest=False)
    q_true = raw["/truth/q"].values
    u0 = raw["/pressure/command"].values[0]
    q0 = rest_configuration(truth, u0)
    from sysid.model.spatial import SpatialPCC

    arm = SpatialPCC(truth)
    # the static balance K q + G(q) = A gain u0 holds to round-off at the start (Newton to 1e-13 m)
    resid = truth.stiffness_diagonal() * q0 + arm.gravity(q0) - arm.actuation(q0, truth.actuation.gain * u0)
    assert np.max(np.abs(resid)) < 1e-8  # [N] against forces of ~1 N
    # and the recorded truth begins there (stored rounded to 1e-6 m, half a step off at most); the first
    # command holds for 0.5 s, so the arm is still there at 0.4 s
    np.testing.assert_allclose(q_true[0], q0, atol=5.1e-7)
    np.testing.assert_allclose(q_true[40], q0, atol=5.1e-7)


@pytest.fixture(scope="module")
def loaded():
    names = ["random_2", "step_1", "step_3"]  # steps (settled stretches) and random pressures: ~1,500 samples
    return load_spatial_experiments([SOPRA / f"{n}.mcap" for n in names], SOPRA / "manifest.toml")


def test_frames_to_q_recover_the_simulator_within_the_closed_form_noise(loaded):
    truth = sopra_truth()
    d = truth.chamber_distance[0]
    errs_m, errs_s = [], []
    for e, mq in zip(loaded.experiments, loaded.measured_q):
        raw = read_dataset_recording(SOPRA, f"{e.name}.mcap", manifest=False)
        q_true = raw["/truth/q"].resample(int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64))
        errs_m.append(mq - q_true)
        errs_s.append(e.q - q_true)
    em, es = np.concatenate(errs_m), np.concatenate(errs_s)
    rms_m = np.sqrt(np.nanmean(em**2, axis=0)).reshape(2, 3)
    # (dx, dy) = d (w_z, -w_y) of the relative rotation of two frames, each turned by independent
    # 0.3 deg noise per axis: sigma = d sigma_rot sqrt(2) = 0.089 mm.  dL follows the chord between two
    # positions with 0.3 mm noise per axis: sigma = sigma_pos sqrt(2) = 0.42 mm (rotation leaves it).
    # ~1,500 pooled samples pin an RMS to ~2 %; 8 % leaves room for the small-angle approximations.
    want_bend = d * np.radians(ROT_NOISE_DEG) * np.sqrt(2.0)
    want_len = POS_NOISE_M * np.sqrt(2.0)
    np.testing.assert_allclose(rms_m[:, :2], want_bend, rtol=0.08)
    np.testing.assert_allclose(rms_m[:, 2], want_len, rtol=0.08)
    assert np.mean(np.isnan(em[:, 0])) < 0.04  # ~1 % dropped per body, three bodies: ~3 % of the samples
    # the RTS smoother averages the noise down (and bridges the dropped frames)
    rms_s = np.sqrt(np.mean(es**2, axis=0)).reshape(2, 3)
    assert np.all(rms_s < 0.6 * rms_m)


def test_gravity_and_static_stiffness_come_out_of_the_records(loaded):
    truth = sopra_truth()
    g = np.asarray(loaded.settings["gravity_base_m_s2"])
    # the mean base orientation over ~300-600 frames of 0.3 deg noise is good to ~0.02 deg; 0.1 deg is 5 sigma
    angle = np.degrees(np.arccos(g @ truth.gravity_vector / (np.linalg.norm(g) * 9.81)))
    assert angle < 0.1
    # the mean of the records' vectors (each 9.81 m/s^2 long, ~0.01 deg apart) is shorter by ~(angle)^2 ~ 1e-7
    assert np.linalg.norm(g) == pytest.approx(9.81, rel=1e-6)
    prior = spatial_prior(loaded, SOPRA / "manifest.toml", masses_kg=0.12)
    assert prior.actuation == SpatialActuation.chambers(2, 3, radius_m=0.012, area_m2=5e-5, gain=1e5, gamma=0.05,
                                                        command_unit="bar")
    # the settled samples give K q = A gain u - G(q); the bar's 1e5 Pa is the prior gain, the truth's
    # too, so the stiffnesses come out at the noise level of hundreds of averaged samples (< 1 %)
    np.testing.assert_allclose(prior.bending_stiffness, truth.bending_stiffness, rtol=0.01)
    np.testing.assert_allclose(prior.elongation_stiffness, truth.elongation_stiffness, rtol=0.01)
    # --arm PARAMS.toml instead: its geometry and actuation kept, gravity from the records, masses from --mass-kg
    given = spatial_prior(loaded, SOPRA / "manifest.toml", masses_kg=[0.1, 0.11], params=SOPRA / "truth.toml")
    assert given.actuation == truth.actuation and given.masses.tolist() == [0.1, 0.11]
    np.testing.assert_allclose(given.gravity_vector, g, rtol=1e-12)


def test_loading_refuses_a_planar_manifest_and_a_wrong_command_count(tmp_path):
    planar = ROOT / "arm001-steps" / "manifest.toml"
    with pytest.raises(ParameterError, match='model = "spatial"'):
        load_spatial_experiments([SOPRA / "step_1.mcap"], planar)
    text = (SOPRA / "manifest.toml").read_text(encoding="utf-8").replace("chambers_per_segment = 3",
                                                                         "chambers_per_segment = 4")
    (tmp_path / "m.toml").write_text(text, encoding="utf-8")
    with pytest.raises(DataError, match=r"6 commands for 2 segments x 4 chambers"):
        load_spatial_experiments([SOPRA / "step_1.mcap"], tmp_path / "m.toml")
    with pytest.raises(ParameterError, match="--mass-kg"):
        spatial_prior(load_spatial_experiments([SOPRA / "step_1.mcap"], SOPRA / "manifest.toml"),
                      SOPRA / "manifest.toml")

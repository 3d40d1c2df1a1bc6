"""The bundled datasets: portable regeneration, their cards, and their content against the truth."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sensing.io.recording import Channel, Recording
from sensing.pipeline.datasets import (
    CARD_NAME,
    DATASETS,
    arm_experiments,
    bundled_root,
    card_checksums,
    compare_regenerated,
    dataset_folder,
    generate_dataset,
    quantise_recording,
    read_dataset_recording,
    verify_dataset,
)
from sysid.errors import DataError, OutputExistsError, ParameterError
from sysid.fileio import sha256_file
from sysid.model.params import ArmParams, arm_001

ROOT = Path(__file__).resolve().parents[3] / "datasets"


def test_every_dataset_is_bundled_with_a_matching_card():
    assert bundled_root() == ROOT
    index = (ROOT / "README.md").read_text(encoding="utf-8")
    total = 0
    for name in DATASETS:
        folder = dataset_folder(name)
        assert verify_dataset(folder) == [], name
        assert f"softarm simulate {name} --out datasets/{name}" in (folder / CARD_NAME).read_text(encoding="utf-8")
        assert f"`{name}`" in index
        total += sum(p.stat().st_size for p in folder.iterdir())
    assert total < 8e6  # [bytes] the bundle's budget
    assert sorted(p.name for p in ROOT.iterdir() if p.is_dir()) == sorted(DATASETS)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DATASETS))
def test_regeneration_reproduces_the_bundled_data_on_any_cpu(name, tmp_path):
    # Portable by construction: text files byte for byte, recorded values within one rounding step
    # (a CPU whose simulator differs in the last bits may round a boundary value the other way).
    generate_dataset(name, tmp_path / name)
    problems = compare_regenerated(tmp_path / name, ROOT / name)
    assert problems == [], (
        f"regenerated {name} differs from the bundled data: {problems[:5]}; if a generator changed on purpose, "
        f"regenerate with 'softarm simulate {name} --out datasets/{name} --force'")


def _tiny_recording(shift_steps: float = 0.0) -> Recording:
    t = np.arange(5, dtype=np.int64) * 10_000_000
    q = np.linspace(0.1, 0.2, 10).reshape(5, 2)
    q[2, 1] += shift_steps * 1e-7  # the rad channel's rounding step is 1e-7
    pose = np.tile([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0], (5, 1))
    return Recording({"/q": Channel(t, q, unit="rad", fields=("q1", "q2")),
                      "/tf/a": Channel(t, pose, unit="m", kind="pose", fields=("x", "y", "z", "qx", "qy", "qz", "qw"))})


def _tiny_folder(folder: Path, shift_steps: float = 0.0, manifest: str = "[reader]\n") -> Path:
    from sensing.io.mcap_io import write_mcap

    folder.mkdir()
    write_mcap(quantise_recording(_tiny_recording(shift_steps)), folder / "r.mcap", compression="none")
    (folder / "manifest.toml").write_text(manifest, encoding="utf-8")
    (folder / "truth.json").write_text(json.dumps({"k": 0.5 + shift_steps * 1e-7, "n": 3}), encoding="utf-8")
    return folder


def test_regeneration_check_allows_one_rounding_step_and_nothing_more(tmp_path):
    ref = _tiny_folder(tmp_path / "ref")
    assert compare_regenerated(_tiny_folder(tmp_path / "same"), ref) == []
    # one step: what two CPUs may produce for a value on a rounding boundary
    assert compare_regenerated(_tiny_folder(tmp_path / "one", 1.0), ref) == []
    # three steps is a real change of the generator, in the recording and in the JSON truth
    far = compare_regenerated(_tiny_folder(tmp_path / "far", 3.0), ref)
    assert any(p.startswith("r.mcap: /q: q2 differs") for p in far), far
    assert any(p.startswith("truth.json: /k") for p in far), far
    # a text file with no computed number must be identical
    edited = compare_regenerated(_tiny_folder(tmp_path / "text", manifest="[reader]\n# edited\n"), ref)
    assert edited == ["manifest.toml: bytes differ (a text file with no computed value must be identical)"]


def test_regeneration_gives_the_same_bytes_on_one_machine(tmp_path):
    # Bit-exactness holds on one machine (same CPU, same libraries): two generations in one process.
    a = generate_dataset("arm001-known-load", tmp_path / "a")
    b = generate_dataset("arm001-known-load", tmp_path / "b")
    assert a.files == b.files
    assert (tmp_path / "a" / CARD_NAME).read_bytes() == (tmp_path / "b" / CARD_NAME).read_bytes()


def test_generation_never_clobbers(tmp_path):
    out = tmp_path / "load"
    generate_dataset("arm001-known-load", out)
    before = sha256_file(out / "known_load.mcap")
    with pytest.raises(OutputExistsError, match="--force"):
        generate_dataset("arm001-known-load", out)
    generate_dataset("arm001-known-load", out, force=True)
    assert sha256_file(out / "known_load.mcap") == before
    with pytest.raises(ParameterError, match="unknown dataset"):
        generate_dataset("no-such-set", tmp_path / "x")


def test_card_checksums_and_verification_catch_changes(tmp_path):
    out = tmp_path / "load"
    generate_dataset("arm001-known-load", out)
    sums = card_checksums(out / CARD_NAME)
    assert set(sums) == {"known_load.mcap", "manifest.toml", "truth.toml"}
    assert all(re.fullmatch(r"[0-9a-f]{64}", v) for v in sums.values())
    with open(out / "truth.toml", "a", encoding="utf-8") as fh:
        fh.write("# edited\n")
    (out / "extra.txt").write_text("x", encoding="utf-8")
    problems = verify_dataset(out)
    assert any("truth.toml" in p and "differs" in p for p in problems)
    assert any("extra.txt" in p for p in problems)


def test_missing_dataset_folder_says_how_to_make_it(tmp_path):
    with pytest.raises(DataError, match="softarm simulate arm001-steps"):
        dataset_folder("arm001-steps", tmp_path)


def test_quantisation_resolution():
    t = np.arange(3, dtype=np.int64)
    pose = Channel(t, [[0.1234567891, 0, 0, 0.123456789123, 0, 0, 0.99]] * 3, unit="m", kind="pose",
                   fields=("x", "y", "z", "qx", "qy", "qz", "qw"))
    q = Channel(t, [[0.12345678912]] * 3, unit="rad")
    u = Channel(t, [[599.6]] * 3, unit="tick", kind="command")
    out = quantise_recording(Recording({"p": pose, "q": q, "u": u}))
    assert out["p"].values[0, 0] == 0.123457  # 1 um
    assert out["p"].values[0, 3] == 0.12345679  # 1e-8
    assert out["q"].values[0, 0] == 0.1234568  # 1e-7 rad
    assert out["u"].values[0, 0] == 600.0  # whole ticks


# ------------------------------------------------------------------ content against the truth
@pytest.fixture(scope="module")
def steps():
    return arm_experiments(dataset_folder("arm001-steps"))


def test_step_experiments_follow_the_truth(steps):
    exps, cmds = steps
    assert [e.name for e in exps] == ["step_300", "step_600", "step_900"]
    truth = ArmParams.load(ROOT / "arm001-steps" / "truth.toml")
    assert truth == arm_001()
    for e, (t_u, u), amp in zip(exps, cmds, (300.0, 600.0, 900.0)):
        assert e.t[-1] == pytest.approx(4.0, abs=0.011)  # 4 s at 100 Hz
        assert 1.0 / np.median(np.diff(t_u)) == pytest.approx(66.7, rel=1e-3)  # the command clock
        np.testing.assert_array_equal(np.unique(u), [0.0, amp])
        # the mocap pipeline's q against the simulator's noiseless q: 0.3 mm / 0.3 deg mocap noise
        # gives ~1.6 mrad after the RTS smoother; 4 mrad bounds the RMS with margin
        raw = read_dataset_recording(ROOT / "arm001-steps", f"{e.name}.mcap", manifest=False)
        q_true = raw["/truth/q"].resample(int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64))
        err = e.q - q_true
        assert np.sqrt(np.nanmean(err**2)) < 4e-3
        # the static end of the step: K q = alpha u (level plane).  The smoother makes the last 0.5 s one
        # slowly varying estimate (sample-to-sample changes ~1e-4 rad), so its mean carries about one
        # sample's noise, ~1.6 mrad: 5 mrad is 3 sigma
        np.testing.assert_allclose(e.q[-50:].mean(axis=0), truth.actuation.gain * amp / truth.stiffness, atol=5e-3)


def test_known_load_experiment_carries_the_force_and_its_point():
    exps, cmds = arm_experiments(dataset_folder("arm001-known-load"))
    (e,) = exps
    # the load is recorded in the world frame and turned into the base frame with the measured base
    # pose (0.3 deg noise per frame, averaged over ~300 frames: ~0.02 deg); 1e-3 rad of heading error
    # on 0.2 N is 2e-4 N
    np.testing.assert_allclose(e.f_ext, np.tile([0.0, 0.2], (e.t.size, 1)), atol=2e-4)
    assert e.f_ext_point == (4, 0.063)  # the manifest's 1-based segment 5, at its tip
    np.testing.assert_array_equal(cmds[0][1], 0.0)
    # at rest under the load the arm holds the static curvatures of truth.toml
    import tomllib

    q_static = tomllib.loads((ROOT / "arm001-known-load" / "truth.toml").read_text())["dataset"]["q_static_rad"]
    np.testing.assert_allclose(e.q.mean(axis=0), q_static, atol=1e-3)  # 300 samples at ~2 mrad noise


def test_contact_and_sensor_sets_hold_their_truth():
    import json

    truth = json.loads((ROOT / "arm001-contact" / "truth.json").read_text())
    kinds = {ev["kind"] for ev in truth["events"]}
    assert kinds == {"pulse", "wall"}  # every 4 s period holds a wall push and a pulse
    starts = [ev["start_s"] for ev in truth["events"]]
    assert starts == sorted(starts) and 0 < starts[0] and starts[-1] < 13.0
    rec = read_dataset_recording(ROOT / "arm001-contact", "contact.mcap", manifest=False)
    assert {"/truth/q", "/truth/tau_ext"} <= set(rec.channels)
    sens = read_dataset_recording(ROOT / "sensorarm", "test.mcap")
    assert sens["sensor/0"].width == 12 and sens["sensor/0"].rate_hz == pytest.approx(100.0, rel=1e-6)
    assert sorted(n for n in sens.channels if n.startswith("frame/")) == ["frame/1", "frame/2", "frame/3"]

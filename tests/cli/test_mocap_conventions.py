"""``softarm fit`` on a lab whose arm hangs in a vertical plane from a rotated base, with ``plane = "detect"``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli.main import main
from sensing.io import read_recording
from sensing.io.manifest import Manifest
from sensing.io.mcap_io import write_mcap
from sensing.io.recording import Channel, Recording
from sensing.pipeline import load_experiments

DATASETS = Path(__file__).resolve().parents[2] / "datasets"

# world-from-old rotation: the planar arm's x (the straight arm) points down, its plane is vertical,
# and the base is turned 35 deg about the vertical, so that the normal (0.57, -0.82, 0) has its
# largest component negative: the old sign rule (largest component positive) flipped q.
HANG = Rotation.from_euler("z", 35, degrees=True).as_matrix() @ np.array(
    [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def _hanging_copy(tmp_path: Path) -> tuple[Path, Path, Recording]:
    """step_300 of the bundled 001 steps with every pose turned by HANG and moved, as MCAP + manifest."""
    src = DATASETS / "arm001-steps"
    raw = read_recording(src / "step_300.mcap")
    w = Rotation.from_matrix(HANG)
    chans = {}
    for name in raw.names:
        ch = raw[name]
        if name.startswith("/tf/"):
            v = ch.values.copy()
            v[:, :3] = v[:, :3] @ HANG.T + np.array([0.4, 1.1, 1.6])  # a base 1.6 m up, off the origin
            v[:, 3:7] = (w * Rotation.from_quat(v[:, 3:7])).as_quat()
            ch = Channel(ch.t_ns, v, unit=ch.unit, source=ch.source, fields=ch.fields, kind=ch.kind)
        chans[name] = ch
    rec = Recording(chans, raw.gaps, dict(raw.metadata))
    folder = tmp_path / "hanging"
    folder.mkdir()
    write_mcap(rec, folder / "step_300.mcap")
    man = Manifest.load(src / "manifest.toml")
    (folder / "manifest.toml").write_text(replace(man, arm=replace(man.arm, plane="detect")).to_toml())
    return folder / "step_300.mcap", folder / "manifest.toml", raw


def test_hanging_arm_in_a_vertical_plane_through_softarm_fit(tmp_path, capsys):
    path, manifest, raw = _hanging_copy(tmp_path)
    # q at every mocap frame, against the simulator's truth recorded beside it
    data = load_experiments([path], manifest)
    truth = raw["/truth/q"]
    for e, meas in zip(data.experiments, data.measured_q):
        stamps = int(e.source["t0_ns"]) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
        q_true = np.stack([np.interp(stamps, truth.t_ns, truth.values[:, i]) for i in range(5)], axis=1)
        err = meas - q_true
        # 0.3 deg rotation noise on both frames of a segment: 7.4 mrad sd per segment; the RMS bound
        # of 12 mrad is 1.6x that (a sign flip gives an error of twice q, up to 0.5 rad here)
        assert np.sqrt(np.nanmean(err ** 2)) < 0.012
        assert np.nanmax(np.abs(q_true)) > 0.1  # the record does bend
    # softarm fit with quick settings (tests/cli/test_output_safety.py): exit 0 and the truth's stiffness
    out = tmp_path / "fit"
    assert main(["fit", str(path), "--manifest", str(manifest), "--mass-kg", "0.034", "--gamma-grid",
                 "0.04:0.4:3", "--n-refine", "1", "--max-nfev", "5", "--no-swap-check", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    k = np.asarray(summary["stiffness_Nm_per_rad"])
    alpha = np.asarray(summary["gain_per_unit"])
    truth_alpha = np.array([0.00016, 0.00024, 0.0002, 0.00025, 0.00023])  # datasets/arm001-steps/truth.toml
    # the ratios alpha_i / k are what one step record identifies sharply (README "The common scale");
    # with these settings the upright record gives them within 0.8 % of the truth (and this one the
    # same to 1e-5); 3 % leaves room for BLAS differences.  A sign-flipped q gives negative gains.
    np.testing.assert_allclose(alpha / k, truth_alpha / 0.56, rtol=0.03)


def test_frames_listed_tip_to_base_stop_softarm_fit_with_one_line(tmp_path, capsys):
    path, manifest, _ = _hanging_copy(tmp_path)
    man = Manifest.load(manifest)
    frames = tuple(replace(f, index=len(man.frames) - 1 - f.index) for f in man.frames)
    bad = tmp_path / "reversed.toml"
    bad.write_text(replace(man, frames=frames).to_toml())
    code = main(["fit", str(path), "--manifest", str(bad), "--mass-kg", "0.034", "--out", str(tmp_path / "fit")])
    err = capsys.readouterr().err
    assert code == 2 and "tip -> base" in err
    assert not (tmp_path / "fit").exists()


@pytest.mark.parametrize("text", ["0.5", "1:0.5", "a:b"])
def test_straight_option_is_checked(tmp_path, capsys, text):
    path = DATASETS / "arm001-steps" / "step_300.mcap"  # refused before anything is read
    code = main(["fit", str(path), "--straight", text, "--out", str(tmp_path / "f")])
    assert code == 2 and "--straight" in capsys.readouterr().err


def test_a_segment_bending_against_its_command_stops_softarm_fit(tmp_path, capsys):
    src = DATASETS / "arm001-steps"
    man = Manifest.load(src / "manifest.toml")
    # actuator 2's command read with the opposite sign (as a wiring mistake would give)
    cmds = tuple(replace(c, scale=-1.0) if c.index == 1 else c for c in man.commands)
    bad = tmp_path / "negated.toml"
    bad.write_text(replace(man, commands=cmds).to_toml())
    code = main(["fit", str(src / "step_300.mcap"), "--manifest", str(bad), "--mass-kg", "0.034",
                 "--out", str(tmp_path / "fit")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    # one line: the segment, the numbers measured (a -300 tick step moved q2 by about +0.13 rad)
    # and the causes to check; refused before the fit, nothing written
    assert code == 2 and len(err) == 1 and not (tmp_path / "fit").exists()
    assert "segment 2: a -300 tick step moved q2 by +0.1" in err[0] and "segment 1:" not in err[0]
    assert "[command.1] scale = -1" in err[0] and "q_checks" in err[0]


def test_step_sign_check_passes_a_correct_record_and_only_warns_when_asked(tmp_path):
    import warnings

    src = DATASETS / "arm001-steps"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_experiments([src / "step_300.mcap"], src / "manifest.toml")
    assert not [w for w in caught if "wrong sign" in str(w.message)]
    # the plane normal declared upside down flips every q; with q_checks = "warn" the fit goes on
    man = Manifest.load(src / "manifest.toml")
    flipped = tmp_path / "flipped.toml"
    flipped.write_text(replace(man, arm=replace(man.arm, plane=(0.0, 0.0, -1.0), q_checks="warn")).to_toml())
    with pytest.warns(UserWarning, match="wrong sign .*every segment bends against its command"):
        data = load_experiments([src / "step_300.mcap"], flipped)
    assert np.nanmax(data.measured_q[0][-50:]) < -0.05  # the q it goes on with is the flipped one

"""``softarm train-sensor`` on 3D frames whose bodies do not follow the PCC axes (tangent along body z,
or clusters at arbitrary fixed angles calibrated over a straight stretch).

The synthetic sensorised arm (:mod:`sensing.sensors.sensorarm`) writes its segment-end frames with
the backbone tangent along body x.  The same sessions are rewritten with every body turned (only
the orientations change; the sensors, positions and noise are the same samples), trained on with
ridge through the command line, and the models' estimates on one more session are compared with
those of the model trained on the x-tangent frames: equal targets give equal models.  Targets that
missed the convention (``dx = 0`` throughout, or a failed self-check) would not.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main
from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.mocap.conventions import tangent_rotation
from sensing.mocap.rotations import matrix_to_quat, quat_to_matrix
from sensing.sensors.export import ESTIMATE_CHANNEL, estimate_recording
from sensing.sensors.sensorarm import simulate_sensor_arm

SEEDS = (31, 32)  # the training sessions
STRAIGHT = (0.0, 2.5)  # [s] the sensorised arm holds q = 0 for its first 3 s
MANIFEST = ('version = 1\nsensors = ["/sensors/raw"]\n[arm]\nn_segments = 3\nlengths_m = [0.1, 0.1, 0.1]\n'
            'sensor_radius_m = 0.01\n{extra}'
            + "".join(f'[frame.{i}]\nchannel = "/tf/seg{i}"\n' for i in (1, 2, 3)))


def turned(rec, rot):
    """``rec`` with each body ``i`` of ``/tf/seg<i>`` turned: ``R_written = R @ rot[i]``."""
    chans = {}
    for i, r in enumerate(rot):
        ch = rec[f"/tf/seg{i + 1}"]
        v = ch.values.copy()
        v[:, 3:7] = matrix_to_quat(quat_to_matrix(v[:, 3:7]) @ r)
        chans[f"/tf/seg{i + 1}"] = type(ch)(ch.t_ns, v, unit=ch.unit, source=ch.source, fields=ch.fields,
                                            kind=ch.kind)
    return rec.with_channels(chans)


def random_rotation(rng) -> np.ndarray:
    """A rotation of 30-60 deg about a random axis (a marker cluster glued on at an angle)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(rng.uniform(30.0, 60.0))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Folders x/, z/ and glued/ with the same two sessions; one more x-tangent session to estimate on."""
    d = tmp_path_factory.mktemp("bodies")
    z_body = tangent_rotation("z").T  # R_pcc = R_body @ P: the body's z is the tangent
    glued = [random_rotation(np.random.default_rng(9 + i)) for i in range(3)]
    out = {k: [] for k in ("x", "z", "glued")}
    for seed in SEEDS:
        rec = simulate_sensor_arm(None, 20.0, seed=seed)
        for kind, r in (("x", None), ("z", [z_body] * 3), ("glued", glued)):
            (d / kind).mkdir(exist_ok=True)
            out[kind].append(write_mcap(rec if r is None else turned(rec, r), d / kind / f"s{seed}.mcap"))
    test = write_mcap(simulate_sensor_arm(None, 20.0, seed=33), d / "test.mcap")
    return d, out, test


def train(d, logs, name, extra="", options=()):
    man = d / f"{name}.toml"
    man.write_text(MANIFEST.format(extra=extra), encoding="utf-8")
    out = d / f"model_{name}"
    code = main(["train-sensor", *map(str, logs), "--manifest", str(man), "--out", str(out), "--model", "ridge",
                 "--block-s", "5", "--no-onnx", *options])
    return code, out, man


def estimate(model, man, test):
    return estimate_recording(model, read_recording(test, manifest=man))[ESTIMATE_CHANNEL].values


@pytest.fixture(scope="module")
def reference(sessions):
    d, logs, test = sessions
    code, model, man = train(d, logs["x"], "x")
    assert code == 0
    return estimate(model, man, test)


def test_z_tangent_declared_or_detected_gives_the_x_tangent_targets(sessions, reference, capsys):
    d, logs, test = sessions
    truth = read_recording(test)["/truth/q"].values
    capsys.readouterr()
    code, model, man = train(d, logs["z"], "z_declared", 'tangent_axis = "z"\n')
    err = capsys.readouterr().err
    assert code == 0, err
    assert "tangent" not in err  # declared: no detection warning
    declared = estimate(model, man, test)
    code, model, man = train(d, logs["z"], "z_detected")
    err = capsys.readouterr().err
    assert code == 0, err
    assert "backbone tangent is their z axis" in err and 'tangent_axis = "z"' in err  # detected, said so
    detected = estimate(model, man, test)
    # the z recordings differ from the x ones only by the rounding of the turned quaternions
    # (~1e-16): the targets, hence the closed-form ridge models and their estimates, agree far
    # inside the sensors' noise (measured: 1.2e-15 m); 1e-6 m leaves room for other BLAS and
    # the sub-sample clock offset estimate
    for est in (declared, detected):
        assert np.nanmax(np.abs(est - reference)) < 1e-6
    # and they are the configuration, not dx = 0: the bending columns follow the truth
    dx = slice(0, 9, 3)
    assert np.all(np.nanstd(declared[:, dx], axis=0) > 0.5 * np.std(truth[:, dx], axis=0))


def test_straight_calibration_from_option_or_manifest(sessions, reference, capsys):
    d, logs, test = sessions
    capsys.readouterr()
    # clusters at arbitrary angles and no calibration: no axis convention explains them
    code, _, _ = train(d, logs["glued"], "glued_none")
    assert code == 2 and "error:" in capsys.readouterr().err
    span = f"{STRAIGHT[0]}:{STRAIGHT[1]}"
    for name, extra, options in (("glued_manifest", f"straight_s = [{STRAIGHT[0]}, {STRAIGHT[1]}]\n", []),
                                 ("glued_option", "", ["--straight", span])):
        code, model, man = train(d, logs["glued"], name, extra, options)
        err = capsys.readouterr().err
        assert code == 0, err
        card = json.loads((model / "card.json").read_text())
        assert card["model"]["kind"] == "ridge"
        est = estimate(model, man, test)
        # the calibration is estimated from 300 noisy frames per body (0.5 mrad each): its error,
        # ~3e-5 rad, moves the targets slightly (measured: estimates within 4.2e-6 m of the
        # x-tangent model's, against dx swings of ~1e-2 m); 2e-5 m is about 5x that
        assert np.nanmax(np.abs(est - reference)) < 2e-5, name

"""Every documented frame source through ``softarm train-sensor``, ``estimate`` and ``observe``.

The same simulated recordings are written in each lab layout: pose channels as ROS 2
``PoseStamped`` and as ``TFMessage``, marker clusters with a given layout and with the layout
estimated over ``[arm] straight_s``, and sessions of two files (mocap in a C3D, Motive or Vicon
export, the soft sensors in an MCAP or a plain CSV log, joined ``FILE1+FILE2`` with the clock
offset in ``[[source]] offset_s``).  The mocap starts :data:`MOCAP_START` camera frames after
the sensor log (in every layout, so that all see the same data), so a dropped offset shows.

* ``train-sensor`` + ``estimate`` run on the synthetic sensorised arm
  (:mod:`sensing.sensors.sensorarm`, whose true configuration is known).  Each layout is
  checked against the ``PoseStamped`` reference and the truth: the estimated sensor clock
  offsets agree with the reference's, and the estimates on a third session follow the truth as
  well as the reference's do.
* ``observe`` runs on the bundled contact record (``datasets/arm001-contact``: its true arm and
  true contact events) with marker clusters in an MCAP and in a C3D + MCAP session: each wall
  push is found on its segment at its time on the session's clock, and nothing is found in the
  free motion before the first contact.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cli.main import main
from sensing.io import read_recording
from sensing.io.manifest import SourceRole, up_axis_rotation
from sensing.io.mcap_io import write_mcap
from sensing.io.recording import Channel, Recording
from sensing.sensors.export import ESTIMATE_CHANNEL
from sensing.sensors.sensorarm import simulate_sensor_arm

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sensing" / "io"))
from test_sessions import LAYOUT, c3d_mcap_session, marker_channels, marker_manifest  # noqa: E402

torch.set_num_threads(1)

SEEDS = (21, 22, 23)  # two training sessions, then the one estimated on
DURATION_S = 20.0
N_SEG = 3  # the sensorised arm: 3 segments of 0.1 m, sensors 0.01 m from the backbone
MOCAP_START = 30  # camera frames (0.25 s at 120 Hz) between the sensor log's start and the mocap export's
MARKER_NOISE_M = 1e-4
CENTRED = LAYOUT - LAYOUT.mean(axis=0)  # markers around the body origin (the segment end)
STRAIGHT_S = (0.0, 2.5)  # the sensorised arm holds q = 0 for its first 3 s
TRAIN = ["--model", "ridge", "--block-s", "5", "--no-onnx", "--no-figures"]  # the cheapest model and outputs
CONTACT = Path(__file__).resolve().parents[2] / "datasets" / "arm001-contact"


# ----------------------------------------------------------------------------- writers
def _markers(rec: Recording, layout: np.ndarray, *, seed: int, prefix: str = "markers/") -> dict[str, Channel]:
    """``<prefix>seg<i>_<a..d>`` [m]: the layout carried by each noisy segment-end pose, plus noise."""
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(1, N_SEG + 1):
        pose = rec[f"/tf/seg{i}"]
        rot = Rotation.from_quat(pose.values[:, 3:7])
        for k, xyz0 in enumerate(layout):
            xyz = rot.apply(xyz0) + pose.values[:, :3] + rng.normal(0.0, MARKER_NOISE_M, (pose.n_samples, 3))
            out[f"{prefix}seg{i}_{'abcd'[k]}"] = Channel(pose.t_ns, xyz, unit="m", source="sim", fields=("x", "y", "z"))
    return out


def _c3d(path: Path, chans: dict[str, Channel]) -> Path:
    """The markers from camera frame :data:`MOCAP_START` on, in mm, as a 120 Hz C3D written by ezc3d."""
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d (softarm[mocap]) is needed to write C3D files")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(n.split("/", 1)[1] for n in chans)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    xyz = np.stack([ch.values[MOCAP_START:] for ch in chans.values()], axis=1) * 1e3  # (N, k, 3) mm
    pts = np.ones((4, len(chans), xyz.shape[0]))
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    c["data"]["points"] = pts
    c.write(str(path))
    return path


def _motive(path: Path, rec: Recording) -> Path:
    """The segment-end poses as Motive 1.23 rigid bodies ``seg<i>``: Y up, mm, from :data:`MOCAP_START`.

    Positions are ``C^T p`` and orientations ``C^T R C`` (``C``: Y-up world -> Z-up world): bodies
    whose axes follow the Y-up convention as the world's do (a Motive rigid body is created
    aligned with the world), which :func:`~sensing.io.manifest.apply_manifest` turns back.
    """
    C = up_axis_rotation("y")
    poses = []
    for i in range(1, N_SEG + 1):
        v = rec[f"/tf/seg{i}"].values[MOCAP_START:]
        quat = Rotation.from_matrix(C.T @ Rotation.from_quat(v[:, 3:7]).as_matrix() @ C).as_quat()
        poses.append(np.column_stack([quat, v[:, :3] @ C * 1e3]))  # X, Y, Z, W, then position [mm]
    n = poses[0].shape[0]
    head = (f"Format Version,1.23,Take Name,arm,Capture Frame Rate,120.000000,Export Frame Rate,120.000000,"
            f"Capture Start Time,2024-01-01 10.00.00.000 AM,Total Frames in Take,{n},Total Exported Frames,{n},"
            "Rotation Type,Quaternion,Length Units,Millimeters,Coordinate Space,Global")
    cols = range(N_SEG)
    lines = [head, "", ",Type," + ",".join("Rigid Body" for _ in cols for _ in range(7)),
             ",Name," + ",".join(f"seg{i + 1}" for i in cols for _ in range(7)),
             ",ID," + ",".join(str(i + 1) for i in cols for _ in range(7)),
             ",," + ",".join(",".join(["Rotation"] * 4 + ["Position"] * 3) for _ in cols),
             "Frame,Time (Seconds)," + ",".join("X,Y,Z,W,X,Y,Z" for _ in cols)]
    for j in range(n):
        lines.append(f"{j},{j / 120:.6f}," + ",".join(f"{x:.8f}" for p in poses for x in p[j]))
    path.write_text("\r\n".join(lines) + "\r\n", encoding="utf-8")
    return path


def _vicon(path: Path, chans: dict[str, Channel]) -> Path:
    """Markers as a Vicon Nexus ``Trajectories`` export (subject ``arm``, mm, 120 Hz) from :data:`MOCAP_START`."""
    labels = [n.split("/", 1)[1] for n in chans]
    xyz = np.stack([ch.values[MOCAP_START:] for ch in chans.values()], axis=1) * 1e3  # (N, k, 3) mm
    pad = ",,"
    lines = ["Trajectories" + pad, "120" + pad, ",," + ",".join(f"{lb},," for lb in labels) + pad,
             "Frame,Sub Frame," + ",".join("X,Y,Z" for _ in labels) + pad,
             ",," + ",".join("mm,mm,mm" for _ in labels) + pad]
    for j in range(xyz.shape[0]):
        lines.append(f"{j + 1},0," + ",".join(f"{x:.6f}" for x in xyz[j].ravel()) + pad)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _sensor_csv(path: Path, sensors: Channel) -> Path:
    """The sensor voltages as a logger's CSV: ``time`` [s from its start], ``kirigami.<field>`` [V]."""
    t = (sensors.t_ns - sensors.t_ns[0]) * 1e-9
    lines = ["time," + ",".join(f"kirigami.{f}" for f in sensors.fields)]
    lines += [f"{t[j]:.9f}," + ",".join(repr(float(x)) for x in sensors.values[j]) for j in range(t.size)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _offset_s(rec: Recording) -> float:
    """Seconds from the sensor log's first sample to the mocap export's (its frame MOCAP_START)."""
    return float(rec["/tf/seg1"].t_ns[MOCAP_START] - rec["/sensors/raw"].t_ns[0]) * 1e-9


def _manifest(sensors: str, frames: list[str], *, arm: str = "", extra: str = "") -> str:
    """Manifest text: one sensor role, ``[arm]`` geometry and ``[frame.1..3]`` (TOML bodies)."""
    return (f'version = 1\nsensors = ["{sensors}"]\n[arm]\nn_segments = 3\nlengths_m = [0.1, 0.1, 0.1]\n'
            f"sensor_radius_m = 0.01\n{arm}" + "".join(f"[frame.{i + 1}]\n{f}" for i, f in enumerate(frames)) + extra)


def _cluster(i: int, prefix: str = "markers/", layout: np.ndarray | None = LAYOUT) -> str:
    names = ", ".join(f'"{prefix}seg{i}_{x}"' for x in "abcd")
    pos = "" if layout is None else f"marker_positions_m = {json.dumps(layout.tolist())}\n"
    return f"markers = [{names}]\n{pos}"


def _sources(pairs: list[tuple[str, str, float]]) -> str:
    return "".join(f'[[source]]\npath = "{a}"\n[[source]]\npath = "{b}"\noffset_s = {off!r}\n' for a, b, off in pairs)


# ----------------------------------------------------------------------------- the sensorised arm
@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """The three simulated sessions, and the layouts they are written in.

    Returns ``(sessions, layouts)``: ``layouts[name] = (inputs, manifest or None)``, ``inputs``
    the three recording arguments (files or ``FILE1+FILE2`` sessions) in :data:`SEEDS` order.
    """
    root = tmp_path_factory.mktemp("frame_sources")
    recs = [simulate_sensor_arm(None, DURATION_S, seed=s) for s in SEEDS]
    # the single files hold the same mocap span as the sessions' exports (from frame MOCAP_START on)
    late = [Recording({**r.channels, **{f"/tf/seg{i}": replace(r[f"/tf/seg{i}"], t_ns=r[f"/tf/seg{i}"].t_ns[MOCAP_START:],
                                                                values=r[f"/tf/seg{i}"].values[MOCAP_START:])
                                        for i in range(1, N_SEG + 1)}}) for r in recs]
    names = [f"s{s}" for s in SEEDS]
    layouts: dict[str, tuple[list[str], Path | None]] = {}

    def folder(name: str) -> Path:
        (root / name).mkdir()
        return root / name

    def manifest(d: Path, text: str, name: str = "arm.toml") -> Path:
        (d / name).write_text(text, encoding="utf-8")
        return d / name

    sensors = {n: Recording({"/sensors/raw": r["/sensors/raw"]}) for n, r in zip(names, recs)}
    # PoseStamped (the sensorised arm's own /tf/seg<i> channels: a source that is not a TF topic)
    d = folder("posestamped")
    layouts["posestamped"] = ([str(write_mcap(r, d / f"{n}.mcap")) for n, r in zip(names, late)],
                              manifest(d, _manifest("/sensors/raw", [f'channel = "/tf/seg{i}"\n' for i in (1, 2, 3)])))
    # TFMessage on /tf with children seg<i>: read back as the same channel names /tf/seg<i>
    d = folder("tf")
    tf = [Recording({"/sensors/raw": r["/sensors/raw"], **{
        f"/tf/seg{i}": replace(r[f"/tf/seg{i}"], source="/tf") for i in (1, 2, 3)}}) for r in late]
    layouts["tf"] = ([str(write_mcap(r, d / f"{n}.mcap")) for n, r in zip(names, tf)],
                     manifest(d, _manifest("/sensors/raw", [f'channel = "/tf/seg{i}"\n' for i in (1, 2, 3)])))
    # marker clusters in the MCAP: a given layout, and a layout estimated where the arm is straight
    for name, layout in (("markers", LAYOUT), ("markers_straight", CENTRED)):
        d = folder(name)
        paths = [str(write_mcap(Recording({"/sensors/raw": r["/sensors/raw"], **_markers(r, layout, seed=s)}),
                                d / f"{n}.mcap")) for n, r, s in zip(names, late, SEEDS)]
        arm_keys = "" if name == "markers" else f"straight_s = {list(STRAIGHT_S)}\n"
        text = _manifest("/sensors/raw", [_cluster(i, layout=LAYOUT if name == "markers" else None)
                                          for i in (1, 2, 3)], arm=arm_keys)
        layouts[name] = (paths, manifest(d, text))
    # C3D markers + MCAP sensors; manifest.toml beside the files (no --manifest)
    d = folder("c3d")
    for n, r, s in zip(names, recs, SEEDS):
        write_mcap(sensors[n], d / f"{n}.mcap")
        _c3d(d / f"{n}.c3d", _markers(r, LAYOUT, seed=s))
    offsets = [(f"{n}.mcap", f"{n}.c3d", _offset_s(r)) for n, r in zip(names, recs)]
    manifest(d, _manifest("/sensors/raw", [_cluster(i) for i in (1, 2, 3)], extra=_sources(offsets)),
             "manifest.toml")
    layouts["c3d"] = ([f"{d / n}.mcap+{n}.c3d" for n in names], None)
    # Motive rigid bodies (Y up, mm) + the sensors in a logger's CSV
    d = folder("motive")
    for n, r in zip(names, recs):
        _sensor_csv(d / f"{n}_sensors.csv", r["/sensors/raw"])
        _motive(d / f"{n}_motive.csv", r)
    offsets = [(f"{n}_sensors.csv", f"{n}_motive.csv", _offset_s(r)) for n, r in zip(names, recs)]
    text = _manifest("kirigami", [f'channel = "rigid_body/seg{i}"\n' for i in (1, 2, 3)],
                     extra='[reader]\ntime_column = "time"\ntime_unit = "s"\n' + _sources(offsets))
    layouts["motive"] = ([f"{d / n}_sensors.csv+{d / n}_motive.csv" for n in names], manifest(d, text))
    # Vicon Nexus markers + MCAP sensors
    d = folder("vicon")
    for n, r, s in zip(names, recs, SEEDS):
        write_mcap(sensors[n], d / f"{n}.mcap")
        _vicon(d / f"{n}_vicon.csv", _markers(r, LAYOUT, seed=s, prefix="markers/arm:"))
    offsets = [(f"{n}.mcap", f"{n}_vicon.csv", _offset_s(r)) for n, r in zip(names, recs)]
    text = _manifest("/sensors/raw", [_cluster(i, "markers/arm:") for i in (1, 2, 3)], extra=_sources(offsets))
    layouts["vicon"] = ([f"{d / n}.mcap+{n}_vicon.csv" for n in names], manifest(d, text))
    return recs, layouts


def _train_and_estimate(layouts, name: str, estimate_on: str | None = None):
    """``train-sensor`` on the first two sessions of a layout, ``estimate`` on the third (or ``estimate_on``).

    Returns the model card, the estimated clock offsets [s] of the two training sessions (in
    order) and the estimate ``(N, 9)`` [m] at the third session's sensor samples.
    """
    inputs, man = layouts[name]
    opt = ["--manifest", str(man)] if man is not None else []
    out = Path(inputs[0].split("+")[0]).parent / "model"
    assert main(["train-sensor", *inputs[:2], *opt, "--out", str(out), *TRAIN]) == 0
    card = json.loads((out / "card.json").read_text(encoding="utf-8"))
    offsets = [v["offset_s"] for v in card["training_data"]["clock_offsets"].values()]
    est = out.parent / "estimate.mcap"
    assert main(["estimate", str(out), estimate_on or inputs[2], *opt, "--out", str(est)]) == 0
    return card, offsets, read_recording(est)[ESTIMATE_CHANNEL].values


def _truth_at_sensor_samples(rec: Recording) -> np.ndarray:
    """The true configuration ``(N, 9)`` [m] at the true times of the sensor samples (200 Hz from 0)."""
    q = rec["/truth/q"]
    t_cam = (q.t_ns - q.t_ns[0]) * 1e-9
    t_sen = np.arange(rec["/sensors/raw"].n_samples) / 200.0
    return np.column_stack([np.interp(t_sen, t_cam, q.values[:, j]) for j in range(q.width)])


def _nrmse(est: np.ndarray, truth: np.ndarray) -> float:
    """Mean over the targets of RMSE / standard deviation of the truth (samples with an estimate)."""
    ok = np.all(np.isfinite(est), axis=1)
    return float(np.mean(np.sqrt(np.mean((est[ok] - truth[ok]) ** 2, axis=0)) / np.std(truth[ok], axis=0)))


@pytest.fixture(scope="module")
def reference(arm):
    """The PoseStamped layout: what every other layout must reproduce; and the truth it is scored on."""
    recs, layouts = arm
    _, offsets, est = _train_and_estimate(layouts, "posestamped")
    return offsets, est, _truth_at_sensor_samples(recs[2])


@pytest.mark.parametrize("name", ["tf", "markers", "markers_straight", "c3d", "motive", "vicon"])
def test_train_sensor_and_estimate_on_every_frame_source(arm, reference, name):
    recs, layouts = arm
    ref_offsets, ref_est, truth = reference
    card, offsets, est = _train_and_estimate(layouts, name)
    # the sensor clock offsets are estimated from the data (cross-correlation, sub-sample) in every
    # layout: the marker noise moves them by under 1 ms (measured 0.85 ms at most); a session offset
    # dropped or applied twice would move them by MOCAP_START / 120 Hz = 250 ms
    np.testing.assert_allclose(offsets, ref_offsets, atol=0.005)
    # the targets are the same configuration: the closed-form ridge models differ only by the target
    # noise, so on the third session the estimates follow the truth as the reference's do (the
    # reference: nRMSE 0.60, the ridge baseline on 2 x 20 s; the layouts: within 0.001 of it); a
    # mirrored, turned or swapped frame moves the targets by their own size and the score by far more
    score, ref_score = _nrmse(est, truth), _nrmse(ref_est, truth)
    assert ref_score < 0.7
    assert abs(score - ref_score) < 0.02, (score, ref_score)
    # and sample by sample: the markers' 0.1 mm noise over 1-2 cm levers (~5 mrad per body) moves the
    # estimates by up to 4 % of each target's spread (measured; the pose layouts by 1e-8), 8 % is twice that
    dev = np.nanmax(np.abs(est - ref_est), axis=0) / np.std(truth, axis=0)
    assert np.all(dev < 0.08), dev
    if "+" in layouts[name][0][0]:  # a session: every file with its checksum in the card
        files = card["training_data"]["recordings"]
        first = next(iter(files.values()))
        assert len(first["sources"]) == 2 and all(len(s["sha256"]) == 64 for s in first["sources"])


# ----------------------------------------------------------------------------- the contact observer
LOG_T0_S = 1000.0  # the session's command log starts its clock here
C3D_START = 80  # the C3D export starts 0.8 s (80 frames at 100 Hz) after the log


@pytest.fixture(scope="module")
def contact(tmp_path_factory):
    """The bundled contact record with its poses replaced by marker clusters (test_sessions' layout).

    Returns ``(root, true events, cases)``; ``cases[name] = (recording arguments, clock zero [s])``,
    the clock zero being where the simulation's t = 0 lies on the recording's clock.
    """
    root = tmp_path_factory.mktemp("observe_sources")
    raw = read_recording(CONTACT / "contact.mcap")
    truth = json.loads((CONTACT / "truth.json").read_text(encoding="utf-8"))["events"]
    man = marker_manifest(LAYOUT)  # the 001 commands and one 4-marker cluster per frame
    mk = write_mcap(Recording({"/commands": raw["/commands"], **marker_channels(raw, LAYOUT)}), root / "markers.mcap")
    (root / "markers.toml").write_text(man.to_toml(), encoding="utf-8")
    mcap, c3d, offset = c3d_mcap_session(root / "session", raw, start=C3D_START, log_t0_s=LOG_T0_S)
    session = replace(man, sources=(SourceRole(mcap.name), SourceRole(c3d.name, offset_s=offset)))
    (root / "session" / "manifest.toml").write_text(session.to_toml(), encoding="utf-8")  # found beside the files
    cases = {"markers": ([str(mk), "--manifest", str(root / "markers.toml")], 0.0),
             "c3d": ([f"{mcap}+{c3d.name}"], LOG_T0_S)}
    return root, truth, cases


@pytest.mark.parametrize("name", ["markers", "c3d"])
def test_observe_on_marker_clusters_and_a_c3d_session(contact, name):
    root, truth, cases = contact
    args, zero_s = cases[name]
    out = root / f"observed_{name}"
    assert main(["observe", str(CONTACT / "truth.toml"), *args, "--free", "0:5", "--out", str(out)]) == 0
    doc = json.loads((out / "events.json").read_text(encoding="utf-8"))
    # event times count from the first observed sample (t_ref_ns, on the recording's clock); in the
    # simulation's time they are compared with the true contacts
    t_ref = doc["t_ref_ns"] * 1e-9 - zero_s
    found = [(e["start_s"] + t_ref, e["segment"]) for e in doc["events"]]
    assert found
    # no false alarm in the free motion after the calibration window, before the first contact (the
    # marker clusters add ~5 mrad of q noise, below the thresholds' margin); 0.25 s: the offline
    # smoother sees both sides of an onset, so an event may start a little before its contact
    assert min(a for a, _ in found) > min(c["start_s"] for c in truth) - 0.25, found
    # each wall push (the largest contacts; the short pulses' detection depends on the thresholds'
    # margin, tests/cli/test_observe.py) is found on its segment at its onset, as on the pose path;
    # a dropped C3D offset would put it 0.8 s off, wrong frames on the wrong segment or nowhere
    for c in (c for c in truth if c["kind"] == "wall"):
        assert [seg for a, seg in found if abs(a - c["start_s"]) < 0.25] == [c["segment"]], (c, found)
    if name == "c3d":  # both files of the session, with their checksums, in the provenance
        files = doc["provenance"]["inputs"]["recording"]["files"]
        assert [Path(f["path"]).name for f in files] == ["run.mcap", "run.c3d"]
        assert all(len(f["sha256"]) == 64 for f in files)


@pytest.mark.parametrize("command", ["fit", "validate", "train-sensor", "observe"])
def test_an_output_over_a_file_of_a_session_is_refused(tmp_path, capsys, command):
    # the session's files lie in two folders; an --out that holds the second one would delete it
    (tmp_path / "log").mkdir()
    (tmp_path / "mocap").mkdir()
    log, mocap = tmp_path / "log" / "run.mcap", tmp_path / "mocap" / "run.c3d"
    log.write_bytes(b"not read")
    mocap.write_bytes(b"not read")
    session, out = f"{log}+{mocap}", str(tmp_path / "mocap")
    args = {"fit": ["fit", session], "validate": ["validate", str(tmp_path / "params.toml"), session],
            "train-sensor": ["train-sensor", session], "observe": ["observe", str(tmp_path / "params.toml"), session]}
    assert main([*args[command], "--out", out, "--force"]) == 2
    err = capsys.readouterr().err
    assert f"holds the input {mocap}" in err, err
    assert mocap.read_bytes() == b"not read"  # refused before anything was read or replaced


def test_inspect_drafts_frames_from_plotjuggler_pose_columns(tmp_path):
    # a PlotJuggler / Foxglove wide export names a pose's fields /tf/<body>/x ... /tf/<body>/qw
    rec = simulate_sensor_arm(None, 6.0, seed=5)
    bodies = [f"/tf/seg{i}" for i in (1, 2, 3)]
    t = rec[bodies[0]].t_ns[:50]
    cols = {f"{b}/{f}": rec[b].values[:50, k] for b in bodies for k, f in enumerate(("x", "y", "z", "qx", "qy", "qz",
                                                                                          "qw"))}
    lines = [",".join(["__time", *cols])] + [
        ",".join([f"{(t[j] - t[0]) * 1e-9:.6f}", *(repr(float(v[j])) for v in cols.values())]) for j in range(t.size)]
    log = tmp_path / "wide.csv"
    log.write_text("\n".join(lines) + "\n", encoding="utf-8")
    draft = tmp_path / "draft.toml"
    assert main(["inspect", str(log), "--manifest-out", str(draft)]) == 0
    from sensing.io.manifest import Manifest

    man = Manifest.load(draft)
    assert [f.columns for f in man.frames] == [tuple(f"{b}/{x}" for x in ("x", "y", "z", "qx", "qy", "qz", "qw"))
                                               for b in bodies]
    # the drafted frames read back as the poses written (17 significant digits round-trip a float64;
    # the manifest's unit and up-axis maps are identities here, so 1e-12 m is far above any rounding)
    got = read_recording(log, manifest=man)
    for j, b in enumerate(bodies):
        np.testing.assert_allclose(got[f"frame/{j}"].values, rec[b].values[:50], rtol=0, atol=1e-12)

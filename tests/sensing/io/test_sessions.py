"""Marker clusters as frames, and sessions read from several files (C3D mocap + MCAP commands).

The data are the bundled simulated step record ``datasets/arm001-steps/step_300.mcap`` (its
simulator's ``/truth/q`` recorded beside it): markers are put on its segment-end poses at a known
layout with 0.1 mm noise and written through real writers (MCAP, C3D).
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensing.io import read_recording
from sensing.io.manifest import FrameRole, Manifest, SourceRole
from sensing.io.mcap_io import write_mcap
from sensing.io.recording import Channel, Recording
from sensing.io.sessions import read_session, session_parts
from sensing.pipeline import load_experiments
from sysid.errors import DataError, ParameterError

DATASETS = Path(__file__).resolve().parents[3] / "datasets"
STEPS = DATASETS / "arm001-steps"
# four markers per body, 1-2 cm from its origin (a known geometry, not symmetric: a mirror fit shows)
LAYOUT = np.array([[0.0, 0.02, 0.0], [0.015, -0.01, 0.01], [-0.012, -0.01, -0.012], [0.004, 0.003, 0.018]])
BODIES = ["base"] + [f"seg{j}" for j in range(1, 6)]
MARKER_NOISE_M = 1e-4


def marker_channels(raw: Recording, layout: np.ndarray, *, seed: int = 3) -> dict[str, Channel]:
    """``markers/<body>_<a..d>`` [m] on the 100 Hz grid: the layout carried by each recorded pose,
    NaN where the pose was dropped."""
    rng = np.random.default_rng(seed)
    grid = raw["/truth/q"].t_ns
    out = {}
    for j, body in enumerate(BODIES):
        pose = raw["/tf/base" if j == 0 else f"/tf/end{j}"]
        full = np.full((grid.size, 7), np.nan)
        full[np.searchsorted(grid, pose.t_ns)] = pose.values
        ok = np.isfinite(full[:, 0])
        rot = Rotation.from_quat(np.where(ok[:, None], full[:, 3:7], [0.0, 0.0, 0.0, 1.0]))
        for k in range(layout.shape[0]):
            xyz = rot.apply(layout[k]) + full[:, :3] + rng.normal(0.0, MARKER_NOISE_M, (grid.size, 3))
            xyz[~ok] = np.nan
            out[f"markers/{body}_{'abcd'[k]}"] = Channel(grid, xyz, unit="m", source="sim", fields=("x", "y", "z"))
    return out


def marker_manifest(layout: np.ndarray | None, **arm: object) -> Manifest:
    base = Manifest.load(STEPS / "manifest.toml")
    pos = () if layout is None else tuple(map(tuple, layout))
    frames = tuple(FrameRole(index=j, markers=tuple(f"markers/{b}_{x}" for x in "abcd"), marker_positions_m=pos)
                   for j, b in enumerate(BODIES))
    return replace(base, frames=frames, arm=replace(base.arm, **arm))


def q_errors(data, raw, reference) -> tuple[float, float]:
    """RMS of the measured q against the simulator's truth and against ``reference`` (pose path) [rad]."""
    truth = raw["/truth/q"]
    err_t, err_r = [], []
    for e, meas, ref in zip(data.experiments, data.measured_q, reference.measured_q):
        stamps = int(e.source["t0_ns"]) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
        q_true = np.stack([np.interp(stamps, truth.t_ns, truth.values[:, i]) for i in range(5)], axis=1)
        err_t.append(meas - q_true)
        err_r.append(meas - ref)
    return (float(np.sqrt(np.nanmean(np.concatenate(err_t) ** 2))),
            float(np.sqrt(np.nanmean(np.concatenate(err_r) ** 2))))


@pytest.fixture(scope="module")
def raw() -> Recording:
    return read_recording(STEPS / "step_300.mcap")


@pytest.fixture(scope="module")
def pose_path(raw):
    return load_experiments([STEPS / "step_300.mcap"], STEPS / "manifest.toml")


def test_marker_clusters_are_frames_in_load_experiments(tmp_path, raw, pose_path):
    path = write_mcap(Recording({"/commands": raw["/commands"], **marker_channels(raw, LAYOUT)}),
                      tmp_path / "markers.mcap")
    data = load_experiments([path], marker_manifest(LAYOUT))  # the old code: "0 frame channels for 5 segments"
    vs_truth, vs_poses = q_errors(data, raw, pose_path)
    # the poses carry 0.3 deg noise (7.4 mrad sd per segment, test_mocap_conventions' bound 12 mrad);
    # the markers add 0.1 mm over 1-2 cm levers: ~3.5 mrad per body, ~5 mrad per segment, so 8 mrad
    # against the pose path (a wrong or mirrored layout gives tens of mrad)
    assert vs_truth < 0.012 and vs_poses < 0.008
    assert data.n_segments == 5 and data.experiments[0].n_samples > 350


def test_marker_layout_estimated_over_the_straight_stretch(tmp_path, raw, pose_path):
    centred = LAYOUT - LAYOUT.mean(0)  # markers around the backbone: their centroid is the segment end
    path = write_mcap(Recording({"/commands": raw["/commands"], **marker_channels(raw, centred)}),
                      tmp_path / "markers.mcap")
    man = marker_manifest(None, straight_s=(0.0, 0.4))  # the step comes at 0.51 s
    assert Manifest.from_toml(man.to_toml()) == man  # no marker_positions_m written
    data = load_experiments([path], man)
    vs_truth, vs_poses = q_errors(data, raw, pose_path)
    # as above, plus the layout's own error (mean of 40 noisy samples, and the straight calibration)
    assert vs_truth < 0.012 and vs_poses < 0.008
    with pytest.raises(ParameterError, match=r"straight_s"):
        marker_manifest(None)


def _c3d(path: Path, chans: dict[str, Channel], start: int) -> Path:
    """The markers from sample ``start`` on, in mm, as a 100 Hz C3D written by ezc3d."""
    ezc3d = pytest.importorskip("ezc3d", reason="ezc3d (softarm[mocap]) is needed to write C3D files")
    c = ezc3d.c3d()
    labels = [n.split("/", 1)[1] for n in chans]
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    xyz = np.stack([ch.values[start:] for ch in chans.values()], axis=1) * 1e3  # (N, k, 3) mm
    pts = np.ones((4, len(labels), xyz.shape[0]))
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    c["data"]["points"] = pts
    c.write(str(path))
    return path


def c3d_mcap_session(folder: Path, raw: Recording, *, start: int = 30, log_t0_s: float = 1000.0
                     ) -> tuple[Path, Path, float]:
    """Markers in a C3D whose first frame is sample ``start`` of the run (its clock starts at 0 there),
    commands in an MCAP whose clock starts at ``log_t0_s``; returns both paths and the true offset."""
    folder.mkdir(exist_ok=True)
    cmd = raw["/commands"]
    shift = int(log_t0_s * 1e9)
    log = Recording({"/commands": Channel(cmd.t_ns + shift, cmd.values, unit=cmd.unit, source=cmd.source,
                                          fields=cmd.fields, kind=cmd.kind)})
    mcap = write_mcap(log, folder / "run.mcap")
    c3d = _c3d(folder / "run.c3d", marker_channels(raw, LAYOUT), start)
    offset = (raw["/truth/q"].t_ns[start] - cmd.t_ns[0]) * 1e-9  # C3D's first frame after the log's first sample
    return mcap, c3d, float(offset)


def test_session_keeps_each_clock_and_records_checksums(tmp_path, raw):
    mcap, c3d, offset = c3d_mcap_session(tmp_path / "s", raw)
    man = replace(marker_manifest(LAYOUT), sources=(SourceRole("run.mcap"), SourceRole("run.c3d", offset_s=offset)))
    assert Manifest.from_toml(man.to_toml()) == man
    for m in (None, replace(man, sources=())):  # offsets are declared, never guessed
        with pytest.raises(DataError, match=r"no clock offset for run.c3d.*offset_s"):
            read_session([mcap, c3d], m)
    merged = read_session([mcap, c3d], offsets_s={"run.c3d": offset})
    # each channel on its own stamps: the commands as logged, the markers at 100 Hz from the offset on
    cmd = read_recording(mcap)["/commands"]
    np.testing.assert_array_equal(merged["/commands"].t_ns, cmd.t_ns)
    mk = merged["markers/seg1_a"]
    assert mk.t_ns[0] == cmd.t_ns[0] + round(offset * 1e9) and np.all(np.diff(mk.t_ns) == 10_000_000)
    sums = {Path(s["path"]).name: s["sha256"] for s in merged.metadata["sources"]}
    assert sums == {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (mcap, c3d)}
    # the session argument, and the same q as the single-file pose path through load_experiments
    assert session_parts(f"{mcap}+run.c3d") == [mcap, c3d]
    assert session_parts(mcap) is None
    data = load_experiments([f"{mcap}+{c3d}"], man)
    assert list(data.inputs) == [mcap, c3d]
    e = data.experiments[0]
    assert e.source["t0_ns"] >= cmd.t_ns[0] + round(offset * 1e9)  # the experiment starts with the mocap
    with pytest.raises(DataError, match=r"in both run.mcap and"):
        read_session([mcap, mcap.parent / "run.mcap"], offsets_s={"run.mcap": 0.0})

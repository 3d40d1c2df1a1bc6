"""The manifest: TOML parsing and validation, canonical roles with unit/axis conversions checked
against independent computations, the frame-distance plausibility check, and drafts."""

from __future__ import annotations

import re
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sensing.io.manifest as manifest_mod
from sensing.io import read_recording
from sensing.io.manifest import Manifest, apply_manifest, draft_manifest, up_axis_rotation
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, ParameterError

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")


def _doc_example() -> str:
    doc = manifest_mod.__doc__
    block = doc[doc.index("Complete example::") + len("Complete example::"):doc.index("Unit and axis conversions")]
    return textwrap.dedent(block)


def test_documented_complete_example_loads_and_round_trips():
    m = Manifest.from_toml(_doc_example())
    assert [c.channel for c in m.commands] == ["/arm/command", "/arm/command"]
    assert m.commands[1].field == 1 and m.commands[0].unit == "tick"
    assert m.frames[1].markers == ("markers/s1_a", "markers/s1_b", "markers/s1_c")
    assert m.frames[1].marker_positions_m[1] == (0.01, -0.005, 0.0)
    assert m.loads[0].name == "tip" and m.loads[0].arc_length_m == 0.063
    assert m.units.position == "mm" and m.units.up_axis == "y"
    assert m.arm.sensor_radius_m == (0.01,)
    assert m.reader_options() == {"time_column": "t", "time_unit": "ms"}
    assert Manifest.from_toml(m.to_toml()) == m
    per_segment = Manifest.from_toml("[arm]\nn_segments = 2\nsensor_radius_m = [0.01, 0.012]")
    assert per_segment.arm.sensor_radius_m == (0.01, 0.012) and Manifest.from_toml(per_segment.to_toml()) == per_segment


def test_load_from_file_and_syntax_errors(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(_doc_example())
    assert Manifest.load(p) == Manifest.from_toml(_doc_example())
    p.write_text("[command.0\nchannel = 1\n")
    with pytest.raises(FileFormatError, match="not valid TOML.*line 1"):
        Manifest.load(p)
    with pytest.raises(FileFormatError, match="cannot read"):
        Manifest.load(tmp_path / "absent.toml")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("colour = 1", r"\(top level\): unknown key\(s\) colour; allowed keys are"),
        ('[command.0]\nchannel = "u"\nfeild = 0', r"\[command.0\]: unknown key\(s\) feild"),
        ('[command.0]\nchannel = "u"\nfield = 1.5', r"\[command.0\] field: .*write field = 0"),
        ('[command.1]\nchannel = "u"', r"indices \[1\] must be 0, 1"),
        ('[command.a]\nchannel = "u"', r"name it \[command.0\]"),
        ("[arm]\nn_segments = 2\nlengths_m = [0.1]", r"\[arm\] lengths_m: 1 lengths for n_segments = 2"),
        ("[arm]\nlengths_m = [0.1, -0.2]", r"\[arm\] lengths_m: must be > 0"),
        ('[units]\nup_axis = "up"', r"up_axis 'up' is not one of"),
        ('[units]\nposition = "inch"', r'\[units\] position: .*write position = "m" or "mm"'),
        ('[frame.0]\nchannel = "a"\nmarkers = ["b"]\nmarker_positions_m = [[0, 0, 0]]', "needs one of channel"),
        ('[frame.0]\nmarkers = ["a", "b"]\nmarker_positions_m = [[0, 0, 0]]', "1 positions for 2 markers"),
        ('[frame.0]\nmarkers = ["a"]\nmarker_positions_m = [[0, 0]]', "one \\[x, y, z\\] per marker"),
        ('[arm]\nn_segments = 1\n[frame.2]\nchannel = "a"', "index above n_segments = 1"),
        ('[arm]\nlengths_m = [0.1]\n[load.tip]\nchannel = "f"\nsegment = 1\narc_length_m = 0.5',
         "outside segment 1"),
        ('[arm]\nplane = "flat"', r'write plane = "detect"'),
        ("[arm]\nn_segments = 3\nsensor_radius_m = [0.01, 0.01]", r"2 radii for n_segments = 3.*one per segment"),
        ("[arm]\nsensor_radius_m = -0.01", r"\[arm\] sensor_radius_m: must be > 0"),
        ('[arm]\nsensor_radius_m = "1 cm"', r"sensor_radius_m: expected a distance in metres"),
        ('[reader]\ntime_unit = "hours"', r"\[reader\] time_unit"),
    ],
)
def test_validation_names_the_key_and_the_fix(text, message):
    with pytest.raises(ParameterError, match=message):
        Manifest.from_toml(text)


# ------------------------------------------------------------------------------------------ apply


def _recording(scale_mm: bool = False) -> Recording:
    """Base at the origin, one segment end 0.1 m above it (Y up, as OptiTrack), tip 0.2 m above."""
    rng = np.random.default_rng(5)
    t = np.arange(50) * 10_000_000
    k = 1000.0 if scale_mm else 1.0
    q = Rotation.random(50, random_state=rng).as_quat()
    base = np.column_stack([np.zeros((50, 3)), q])
    mid = np.column_stack([np.tile([0.0, 0.1 * k, 0.0], (50, 1)), q])
    tip_m = [np.tile(np.array([0.0, 0.2, 0.0]) * k + d, (50, 1)) for d in ([0.01, 0, 0], [-0.01, 0, 0], [0, 0, 0.01])]
    cmd = rng.integers(0, 4096, size=(50, 2)).astype(float)
    chans = {
        "/tf/base": Channel(t, base, unit="", fields=POSE, kind="pose"),
        "/tf/mid": Channel(t, mid, unit="", fields=POSE, kind="pose"),
        "/arm/command": Channel(t, cmd, unit="tick", fields=("u0", "u1"), kind="command"),
        "kirigami/raw": Channel(t, rng.normal(size=(50, 4)), unit="V", fields=("a", "b", "c", "d")),
        "/ft/wrench": Channel(t, rng.normal(size=(50, 6)), unit="N", fields=("fx", "fy", "fz", "tx", "ty", "tz")),
        "/pressure": Channel(t, rng.normal(size=(50, 1)) + 1e5, unit="Pa", fields=("p",)),
    }
    for i, v in enumerate(tip_m):
        chans[f"markers/tip{i}"] = Channel(t, v, unit="", fields=("x", "y", "z"))
    gaps = (Gap("/arm/command", int(t[3]), int(t[4]), 2, "dropped"),)
    return Recording(chans, gaps, {"up_axis": "y"})


def _manifest(position: str | None = None, lengths=(0.1, 0.1), quaternion_order="xyzw") -> Manifest:
    units = f'position = "{position}"\n' if position else ""
    return Manifest.from_toml(f"""
sensors = ["kirigami/raw"]
[arm]
n_segments = 2
lengths_m = [{", ".join(map(str, lengths))}]
[units]
{units}up_axis = "y"
quaternion_order = "{quaternion_order}"
[command.0]
channel = "/arm/command"
field = "u1"
unit = "tick"
scale = 2.0
[command.1]
channel = "/arm/command"
field = 0
[frame.0]
channel = "/tf/base"
[frame.1]
channel = "/tf/mid"
[frame.2]
markers = ["markers/tip0", "markers/tip1", "markers/tip2"]
marker_positions_m = [[0.01, 0, 0], [-0.01, 0, 0], [0, 0, 0.01]]
[actuator_output.0]
channel = "/pressure"
quantity = "pressure"
[load.tip]
channel = "/ft/wrench"
fields = ["fx", "fy", "fz"]
segment = 2
arc_length_m = 0.1
""")


def test_apply_renames_converts_and_keeps_gaps():
    rec = _recording()
    out = apply_manifest(rec, _manifest())
    assert out.names == ["actuator_output/0", "command/0", "command/1", "frame/0", "frame/1", "frame/2",
                         "frame/2/marker/0", "frame/2/marker/1", "frame/2/marker/2", "load/tip", "sensor/0"]
    c0 = out["command/0"]
    assert c0.kind == "command" and c0.unit == "tick"
    np.testing.assert_array_equal(c0.values[:, 0], 2.0 * rec["/arm/command"].values[:, 1])
    np.testing.assert_array_equal(out["command/1"].values[:, 0], rec["/arm/command"].values[:, 0])
    assert Gap("command/0", 30_000_000, 40_000_000, 2, "dropped") in out.gaps
    # Y up -> Z up: the segment end 0.1 m up the world's y is 0.1 m up z
    mid = out["frame/1"]
    assert mid.kind == "pose" and mid.unit == "m"
    np.testing.assert_allclose(mid.values[:, :3], np.tile([0.0, 0.0, 0.1], (50, 1)), atol=1e-15)
    c = up_axis_rotation("y")
    want = c @ Rotation.from_quat(rec["/tf/mid"].values[:, 3:]).as_matrix() @ c.T
    np.testing.assert_allclose(Rotation.from_quat(mid.values[:, 3:]).as_matrix(), want, atol=1e-12)
    np.testing.assert_allclose(out["frame/2/marker/2"].values[0], [0.0, -0.01, 0.2], atol=1e-15)
    # the cluster is a pose: its layout (x, -x, z) lies along x, -x and -y of the Z-up world (the
    # y-up world turned by C), so the body sits at the markers' centre 0.2 m up with rotation C
    tip = out["frame/2"]
    assert tip.kind == "pose" and tip.fields == POSE
    np.testing.assert_allclose(tip.values[:, :3], np.tile([0.0, 0.0, 0.2], (50, 1)), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(tip.values[:, 3:]).as_matrix(), np.broadcast_to(c, (50, 3, 3)),
                               atol=1e-9)
    np.testing.assert_allclose(out["load/tip"].values, rec["/ft/wrench"].values[:, :3] @ c.T, atol=1e-15)  # a world vector
    assert out["sensor/0"].values is rec["kirigami/raw"].values
    assert out.metadata["roles"]["frame/1"] == "/tf/mid"
    assert out.metadata["manifest"]["frame"]["2"]["marker_positions_m"][0] == [0.01, 0, 0]


def test_scalar_first_quaternion_columns_are_reordered():
    rec = _recording()
    unnamed = {}
    for n in ("/tf/base", "/tf/mid"):
        v = rec[n].values
        wxyz = np.column_stack([v[:, :3], v[:, [6, 3, 4, 5]]])  # w first
        unnamed[n] = Channel(rec[n].t_ns, wxyz, fields=("px", "py", "pz", "a", "b", "c", "d"))
    out = apply_manifest(rec.with_channels(unnamed), _manifest(quaternion_order="wxyz"))
    ref = apply_manifest(rec, _manifest())
    np.testing.assert_array_equal(out["frame/1"].values, ref["frame/1"].values)  # a pure reordering
    with pytest.raises(DataError, match='quaternion_order = "wxyz"; remove it'):
        apply_manifest(rec, _manifest(quaternion_order="wxyz"))  # named qx..qw fields contradict it


def test_up_axis_rotations_are_proper_and_lift_the_axis():
    for axis in ("x", "y", "z", "-x", "-y", "-z"):
        c = up_axis_rotation(axis)
        np.testing.assert_allclose(c @ c.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(c) == pytest.approx(1.0)
        e = np.zeros(3)
        e["xyz".index(axis[-1])] = -1.0 if axis.startswith("-") else 1.0
        np.testing.assert_allclose(c @ e, [0.0, 0.0, 1.0], atol=1e-15)


def test_absent_channel_lists_the_available_ones():
    rec = _recording()
    m = Manifest.from_toml('[command.0]\nchannel = "/arm/cmd"\nfield = 0')
    with pytest.raises(DataError, match=r"channel '/arm/cmd' is not in the recording; available: .*/arm/command"):
        apply_manifest(rec, m)
    m = Manifest.from_toml('[command.0]\nchannel = "/arm/command"\nfield = 7')
    with pytest.raises(DataError, match=r"field 7 is out of range.*0..1 \(u0, u1\)"):
        apply_manifest(rec, m)


def test_millimetres_declared_as_metres_are_caught():
    rec = _recording(scale_mm=True)  # positions recorded in mm
    with pytest.raises(DataError, match=r"100 m apart .* millimetres read as m; set \[units\] position = \"mm\""):
        apply_manifest(rec, _manifest(position="m"))
    out = apply_manifest(rec, _manifest(position="mm"))
    np.testing.assert_allclose(out["frame/1"].values[:, 2], 0.1, rtol=1e-12)  # 100 mm


def test_metres_declared_as_millimetres_are_caught():
    with pytest.raises(DataError, match=r"metres read as mm; set \[units\] position = \"m\""):
        apply_manifest(_recording(), _manifest(position="mm"))


def test_lengths_far_from_the_data_are_caught_even_with_the_right_unit():
    with pytest.raises(DataError, match="check \\[arm\\] lengths_m"):
        apply_manifest(_recording(), _manifest(lengths=(5.0, 5.0)))


# ------------------------------------------------------------------------------------------ drafts


def test_draft_guesses_roles_and_loads():
    rec = _recording()
    rec = rec.with_channels({"/tf/tip": Channel(rec["/tf/mid"].t_ns, rec["/tf/mid"].values * [1, 2, 1, 1, 1, 1, 1],
                                                fields=POSE, kind="pose")})
    text = draft_manifest(rec)
    m = Manifest.from_toml(text)
    assert [f.channel for f in m.frames] == ["/tf/base", "/tf/mid", "/tf/tip"]  # base first, tip last
    assert [(c.channel, c.field) for c in m.commands] == [("/arm/command", 0), ("/arm/command", 1)]
    assert m.sensors == ("kirigami/raw",)
    assert [o.channel for o in m.actuator_outputs] == ["/pressure"]
    assert [ld.channel for ld in m.loads] == ["/ft/wrench"]
    assert m.arm.n_segments == 2 and m.units.up_axis == "y"
    # the measured chords are offered, commented out, for the user to replace by the rest lengths
    assert re.search(r"# lengths_m = \[0\.1, 0\.1\]", text)
    apply_manifest(rec, m)  # the draft is usable as it is


def test_draft_groups_markers_by_label_prefix_into_frames():
    t = np.arange(5) * 10_000_000
    chans = {f"markers/{c}{sep}{k}": Channel(t, np.ones((5, 3)), unit="m", fields=("x", "y", "z"))
             for c, sep in (("seg10", "_"), ("base", ":"), ("seg2", "_"), ("seg1", "_")) for k in ("a", "b", "c")}
    chans["markers/stray"] = Channel(t, np.ones((5, 3)), unit="m", fields=("x", "y", "z"))
    text = draft_manifest(Recording(chans))
    m = Manifest.from_toml(text)  # loads as it is: the layouts are estimated over straight_s
    assert [f.markers for f in m.frames] == [tuple(f"markers/{c}{sep}{k}" for k in "abc") for c, sep in
                                             (("base", ":"), ("seg1", "_"), ("seg2", "_"), ("seg10", "_"))]
    assert m.arm.n_segments == 3 and m.arm.straight_s == (0.0, 0.5)
    assert "#   markers/stray" in text  # a lone marker is no cluster


def test_draft_takes_pose_columns_of_a_table(tmp_path):
    csv = tmp_path / "run.csv"
    bodies = {"base": 0.0, "tip": 0.2, "mid": 0.1}  # height [m]; listed out of order on purpose
    cols = [f"{b}_{s}" for b in bodies for s in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    lines = ["t," + ",".join(cols) + ",cmd"]
    for i in range(5):
        vals = [v for z in bodies.values() for v in (0.0, 0.0, z, 0.0, 0.0, 0.0, 1.0)]
        lines.append(",".join(map(str, [0.01 * i, *vals, i])))
    csv.write_text("\n".join(lines) + "\n")
    m = Manifest.from_toml(draft_manifest(read_recording(csv)))
    assert [f.columns for f in m.frames] == [tuple(f"{b}_{s}" for s in ("x", "y", "z", "qx", "qy", "qz", "qw"))
                                             for b in ("base", "mid", "tip")]
    assert m.arm.n_segments == 2


def test_read_recording_applies_a_manifest_file_with_reader_options(tmp_path):
    csv = tmp_path / "run.csv"
    csv.write_text("clock,u.a,u.b\n0,1,2\n5,3,4\n10,5,6\n")
    man = tmp_path / "m.toml"
    man.write_text('[reader]\ntime_column = "clock"\ntime_unit = "ms"\n[command.0]\nchannel = "u"\nfield = "b"\n')
    rec = read_recording(csv, manifest=man)
    assert rec.names == ["command/0"]
    assert rec["command/0"].t_ns.tolist() == [0, 5_000_000, 10_000_000]
    assert rec["command/0"].values[:, 0].tolist() == [2.0, 4.0, 6.0]
    # explicit options win over the manifest's
    assert read_recording(csv, manifest=man, time_unit="s")["command/0"].t_ns[1] == 5_000_000_000


def test_manifest_groups_plain_table_columns_into_a_frame_and_a_load(tmp_path):
    csv = tmp_path / "run.csv"
    rows = ["t,bx,by,bz,bqx,bqy,bqz,bqw,fx,fy,fz"]
    rows += [f"{0.01 * i:.2f},0,{0.1 * i},0,0,0,0,1,1,2,{i}" for i in range(5)]
    csv.write_text("\n".join(rows) + "\n")
    man = Manifest.from_toml("""
[units]
up_axis = "y"
[frame.0]
columns = ["bx", "by", "bz", "bqx", "bqy", "bqz", "bqw"]
[load.push]
columns = ["fx", "fy", "fz"]
segment = 1
arc_length_m = 0.0
""")
    rec = read_recording(csv, manifest=man)
    base = rec["frame/0"]
    assert base.kind == "pose"
    np.testing.assert_allclose(base.values[:, 2], 0.1 * np.arange(5), atol=1e-15)  # world y is up -> z
    # the force turns with the world: its world-y column (2 N) is the new z; its z column is now -y
    np.testing.assert_allclose(rec["load/push"].values, np.column_stack([np.ones(5), -np.arange(5.0), np.full(5, 2.0)]),
                               atol=1e-15)
    with pytest.raises(ParameterError, match="needs one of channel"):
        Manifest.from_toml('[frame.0]\nchannel = "a"\ncolumns = ["x", "y", "z"]')

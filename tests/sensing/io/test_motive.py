"""OptiTrack Motive CSV reader: hand-written exports in the real 1.21 and 1.23 layouts, and the real
1.21 sample (counts, rate and units from its PROVENANCE.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensing.io import read_recording
from sensing.io.motive import read_motive_csv
from sensing.io.recording import Gap
from sensing.io.tables import ReaderWarning
from sysid.errors import FileFormatError

S45 = math.sqrt(0.5)


def _export(rows: list[list[str]], *, version: str = "1.21", units: str = "Millimeters", rotation: str = "Quaternion",
            rate: float = 100.0) -> str:
    """A Motive export with one rigid body "arm_tip" (+ error column) and two markers, as Motive lays it out."""
    n = len(rows)
    head = (f"Format Version,{version},Take Name,Take 2024-01-01,Capture Frame Rate,{rate:.6f},Export Frame Rate,"
            f"{rate:.6f},Capture Start Time,2024-01-01 10.00.00.000 AM,Total Frames in Take,{n},"
            f"Total Exported Frames,{n},Rotation Type,{rotation},Length Units,{units},Coordinate Space,Global")
    types = ["Rigid Body"] * 8 + ["Marker"] * 6
    names = ["arm_tip"] * 8 + ["arm_tip:Marker1"] * 3 + ["Unlabeled:1000"] * 3
    ids = ['"ABCDEF0123456789ABCDEF0123456789"'] * 8 + ['"1A2B3C"'] * 3 + ['"1A2B3D"'] * 3
    comp = ["Rotation"] * 4 + ["Position"] * 3 + ["Error Per Marker"] + ["Position"] * 6
    axes = ["X", "Y", "Z", "W", "X", "Y", "Z", ""] + ["X", "Y", "Z"] * 2
    if version >= "1.23":
        lines = [head, "", ",Type," + ",".join(types), ",Name," + ",".join(names), ",ID," + ",".join(ids),
                 ",,"  + ",".join(comp), "Frame,Time (Seconds)," + ",".join(axes)]
    else:
        lines = [head, "", ",," + ",".join(types), ",," + ",".join(names), ",," + ",".join(ids),
                 ",," + ",".join(comp), "Frame,Time," + ",".join(axes)]
    lines += [",".join(r) for r in rows]
    return "\r\n".join(lines) + "\r\n"


def _rows() -> list[list[str]]:
    rows = []
    for i in range(6):
        t = f"{i / 100:.6f}"
        quat = ["0.000000", f"{S45:.6f}", "0.000000", f"{S45:.6f}"]  # 90 deg about Y, order X, Y, Z, W
        pos = [f"{10.0 + i:.6f}", "20.000000", "30.000000"]  # mm
        err = "0.000120"
        m1 = [f"{11.0 + i:.6f}", "21.000000", "31.000000"] if i != 3 else ["", "", ""]  # gap
        m2 = ["0.000000", "0.000000", "0.000000"] if i == 4 else ["-5.000000", "1.000000", "2.000000"]
        rows.append([str(i), t, *quat, *pos, err, *m1, *m2])
    return rows


@pytest.mark.parametrize("version", ["1.21", "1.23"])
def test_handwritten_export(tmp_path, version):
    path = tmp_path / "take.csv"
    path.write_bytes(_export(_rows(), version=version).encode())
    rec = read_recording(path)  # dispatched by its header
    body = rec["rigid_body/arm_tip"]
    assert body.kind == "pose" and body.fields == ("x", "y", "z", "qx", "qy", "qz", "qw") and body.unit == "m"
    np.testing.assert_array_equal(body.t_ns, np.arange(6) * 10_000_000)
    # mm -> m (x 1e-3, exact to float rounding) and Motive's X, Y, Z, W order kept scalar-last
    np.testing.assert_allclose(body.values[2], [0.012, 0.020, 0.030, 0.0, S45, 0.0, S45], rtol=1e-6, atol=1e-12)
    err = rec["rigid_body/arm_tip/marker_error"]
    np.testing.assert_allclose(err.values[:, 0], 0.12e-6, rtol=1e-12)  # 0.00012 mm, in metres
    m1 = rec["markers/arm_tip:Marker1"]
    assert np.isnan(m1.values[3]).all()
    m2 = rec["markers/Unlabeled:1000"]
    assert np.isnan(m2.values[4]).all()
    assert set(rec.gaps) == {Gap("markers/arm_tip:Marker1", 30_000_000, 30_000_000, 1, "nan"),
                             Gap("markers/Unlabeled:1000", 40_000_000, 40_000_000, 1, "zeros-as-missing")}
    assert rec.metadata["up_axis"] == "y" and rec.metadata["format_version"] == version


def test_meters_dropped_frames_and_truncated_tail(tmp_path):
    rows = _rows()
    del rows[2]  # frame 2 never exported
    text = _export(rows, units="Meters")
    text = text.rstrip("\r\n")[:-12]  # the export was cut mid-row
    path = tmp_path / "take.csv"
    path.write_text(text)
    with pytest.warns(ReaderWarning, match="truncated last line"):
        rec = read_motive_csv(path)
    body = rec["rigid_body/arm_tip"]
    assert body.t_ns.tolist() == [0, 10_000_000, 30_000_000, 40_000_000]
    assert body.values[0, 0] == pytest.approx(10.0)  # metres: no scaling
    assert Gap("rigid_body/arm_tip", 10_000_000, 30_000_000, 1, "dropped") in rec.gaps


def test_euler_rotations_are_refused(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(_export(_rows(), rotation="XYZ"))
    with pytest.raises(FileFormatError, match="Rotation Type = Quaternion"):
        read_motive_csv(path)


def test_not_a_motive_file(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("Format Version,1.21\n\nno header rows here\n")
    with pytest.raises(FileFormatError, match="Frame,Time"):
        read_motive_csv(path)


def test_real_motive_sample(realdata):
    rec = read_motive_csv(realdata / "fmt-optitrack-motive-csv" / "sample_optitrack_take_v1.21.csv")
    body = rec["rigid_body/Rigid Body 1"]
    # PROVENANCE: 250 frames at 120 Hz, metres
    assert body.n_samples == 250 and body.rate_hz == pytest.approx(120.0, rel=1e-6)  # ns rounding of 1/120 s
    assert body.t_ns[-1] == round(249 / 120 * 1e9)
    # quaternions written with 6 decimals: unit norm to 4 rounding errors of 5e-7
    np.testing.assert_allclose(np.linalg.norm(body.values[:, 3:7], axis=1), 1.0, atol=4e-6)
    rb_markers = [n for n in rec.names if n.startswith("rigid_body_marker/") and not n.endswith("/quality")]
    assert len(rb_markers) == 3
    # a body's modelled markers sit where the labelled markers were seen: within 1 mm
    for k in (1, 2, 3):
        model = rec[f"rigid_body_marker/Rigid Body 1_{k}"].values
        seen = rec[f"markers/Rigid Body 1:Marker{k}"].values
        assert np.nanmax(np.abs(model - seen)) < 1e-3
    # three unlabelled markers are empty columns throughout
    for lab in ("Unlabeled:105", "Unlabeled:106", "Unlabeled:107"):
        assert rec.gaps_of(f"markers/{lab}") == [Gap(f"markers/{lab}", 0, body.t_ns[-1], 250, "nan")]

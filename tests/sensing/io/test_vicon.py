"""Vicon Nexus CSV reader: a hand-written export in the real layout and the real abridged export."""

from __future__ import annotations

import numpy as np
import pytest

from sensing.io import read_recording
from sensing.io.recording import Gap
from sensing.io.vicon import read_vicon_csv
from sysid.errors import FileFormatError

PAD = ",,,,"  # Nexus pads every row with trailing commas


def _export() -> str:
    dev = [
        "Devices" + PAD,
        "200" + PAD,
        ",,Plate #1 - Force,,,Plate #1 - Moment,,,Sensor - Voltage" + PAD,
        "Frame,Sub Frame,Fx,Fy,Fz,Mx,My,Mz,V1" + PAD,
        ",,N,N,N,N.mm,N.mm,N.mm,V" + PAD,
    ]
    for f in (1, 2, 3):
        for s in (0, 1):
            k = 2 * (f - 1) + s
            dev.append(f"{f},{s},{k},0,-{10 * k},1000,0,0,{0.5 * k}" + PAD)
    traj = [
        "" + PAD,
        "Trajectories" + PAD,
        "100" + PAD,
        ",,arm:tip,,,arm:base,," + PAD,
        "Frame,Sub Frame,X,Y,Z,X,Y,Z" + PAD,
        ",,mm,mm,mm,mm,mm,mm" + PAD,
        "1,0,100,200,300,1,2,3" + PAD,
        "2,0,,,,1,2,3" + PAD,
        "3,0,102,202,302,0,0,0" + PAD,
    ]
    return "\n".join(dev + traj) + "\n"


def test_handwritten_export(tmp_path):
    path = tmp_path / "trial.csv"
    path.write_text(_export())
    rec = read_recording(path)  # dispatched by its first line
    force = rec["analog/Plate #1 - Force"]
    assert force.fields == ("Fx", "Fy", "Fz") and force.unit == "N"
    # devices at 200 Hz, 2 sub-frames per 100 Hz frame: t = (frame - 1) / 100 + sub / 200
    np.testing.assert_array_equal(force.t_ns, np.arange(6) * 5_000_000)
    np.testing.assert_array_equal(force.values[:, 2], -10.0 * np.arange(6))
    moment = rec["analog/Plate #1 - Moment"]
    assert moment.unit == "N m"
    np.testing.assert_allclose(moment.values[:, 0], 1.0, rtol=1e-15)  # 1000 N mm
    assert rec["analog/Sensor - Voltage"].unit == "V"
    tip, base = rec["markers/arm:tip"], rec["markers/arm:base"]
    assert tip.fields == ("x", "y", "z") and tip.unit == "m"
    np.testing.assert_array_equal(tip.t_ns, [0, 10_000_000, 20_000_000])
    np.testing.assert_allclose(tip.values[0], [0.1, 0.2, 0.3], rtol=1e-15)  # mm * 1e-3
    assert np.isnan(tip.values[1]).all() and np.isnan(base.values[2]).all()
    assert set(rec.gaps) == {Gap("markers/arm:tip", 10_000_000, 10_000_000, 1, "nan"),
                             Gap("markers/arm:base", 20_000_000, 20_000_000, 1, "zeros-as-missing")}
    assert rec.metadata["rates_hz"] == {"Devices": 200.0, "Trajectories": 100.0}


def test_missing_unit_row_is_refused(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("Trajectories\nfast\n,,a:b,,\nFrame,Sub Frame,X,Y,Z\n")
    with pytest.raises(FileFormatError, match="rate"):
        read_vicon_csv(path)


def test_real_abridged_export(realdata):
    rec = read_vicon_csv(realdata / "fmt-vicon-nexus-csv" / "abridged_data.csv")
    # PROVENANCE: devices at 300 Hz with sub frames 0-2 (3x the 100 Hz trajectories), 2 frames kept
    emg = rec["analog/EMG2000 - Voltage"]
    assert emg.fields == ("VL", "RF", "GMED", "TFL", "GMAXS", "GMAXI", "BF", "ST") and emg.unit == "V"
    assert emg.n_samples == 6 and emg.rate_hz == pytest.approx(300.0, rel=1e-6)
    np.testing.assert_allclose(emg.values[0, :2], [0.0037236, 0.00722359], rtol=1e-15)
    cop = rec["analog/Imported AMTI OR6 Series Force Plate #1 - CoP"]
    np.testing.assert_allclose(cop.values[0], [0.232, 0.254, 0.0], rtol=1e-15)  # 232, 254 mm
    markers = [n for n in rec.names if n.startswith("markers/")]
    assert sorted(markers) == ["markers/Angelica:CL_E", "markers/Angelica:CM_E", "markers/Angelica:ELAST_DP",
                               "markers/Angelica:HV"]
    hv = rec["markers/Angelica:HV"]
    np.testing.assert_allclose(hv.values[0], [0.209331, 1.21974, 1.78067], rtol=1e-15)
    assert hv.t_ns.tolist() == [0, 10_000_000]
    assert np.isnan(rec["markers/Angelica:CM_E"].values).all()  # empty columns in the file

"""C3D reader: files written by ezc3d and by the c3d package, and real Qualisys / Vicon / Optotrak
captures (counts and rates from their PROVENANCE.md)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sensing.io.c3d_io import inspect_c3d, read_c3d
from sensing.io.tables import ReaderWarning
from sysid.errors import FileFormatError

ezc3d = pytest.importorskip("ezc3d", reason="ezc3d (softarm[mocap]) is needed to write test files")
c3d = pytest.importorskip("c3d", reason="the c3d package (softarm[mocap]) is needed to write test files")

# float32 storage: coordinates below 1e3 mm keep ~7 significant digits, so 1e-6 relative
F32 = 1e-6


def _ezc3d_file(path, *, unit="mm"):
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("tip", "base")
    c["parameters"]["POINT"]["UNITS"]["value"] = [unit]
    pts = np.ones((4, 2, 10))
    pts[0, 0] = 100.0 + np.arange(10)  # tip x = 100 + i mm
    pts[1, 0] = 200.0
    pts[2, 0] = 300.0
    pts[:3, 1] = np.array([5.0, 6.0, 7.0])[:, None]
    pts[:3, 0, 4] = np.nan  # occluded
    pts[:3, 1, 7] = 0.0  # an exporter's "lost marker"
    c["data"]["points"] = pts
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = ("fz", "mz")
    c["parameters"]["ANALOG"]["UNITS"]["value"] = ["N", "Nmm"]
    c["data"]["analogs"] = np.stack([np.arange(100.0), np.full(100, 2000.0)])[None]
    c.write(str(path))


def _c3d_package_file(path, *, scales: bool):
    w = c3d.Writer(point_rate=50.0, analog_rate=200.0)
    w.set_point_labels(["a", "b"])
    w.set_analog_labels(["v1"])
    if scales:
        w.set_analog_scales([1.0])
        w.set_analog_offsets([0])
        w.set_analog_general_scale(1.0)
    frames = []
    for i in range(6):
        p = np.zeros((2, 5), np.float32)
        p[0, :3] = [10 * i, 20, 30]
        p[0, 3] = 1.0
        p[1, :3] = [1, 2, 3]
        p[1, 3] = -1.0 if i == 2 else 1.0  # residual -1: invalid sample
        frames.append((p, np.full((1, 4), float(i), np.float32)))
    w.add_frames(frames)
    with warnings.catch_warnings(), open(path, "wb") as fh:
        warnings.simplefilter("ignore")
        w.write(fh)


def test_ezc3d_written_file(tmp_path):
    path = tmp_path / "e.c3d"
    _ezc3d_file(path)
    rec = read_c3d(path)
    assert rec.metadata["backend"] == "ezc3d"
    tip = rec["markers/tip"]
    assert tip.unit == "m" and tip.fields == ("x", "y", "z") and tip.n_samples == 10
    np.testing.assert_array_equal(tip.t_ns, np.arange(10) * 10_000_000)
    expect = np.column_stack([100.0 + np.arange(10), np.full(10, 200.0), np.full(10, 300.0)]) * 1e-3
    expect[4] = np.nan
    np.testing.assert_allclose(tip.values, expect, rtol=F32)
    assert np.isnan(rec["markers/base"].values[7]).all()
    reasons = {(g.channel, g.reason, g.start_ns) for g in rec.gaps}
    assert reasons == {("markers/tip", "nan", 40_000_000), ("markers/base", "zeros-as-missing", 70_000_000)}
    fz, mz = rec["analog/fz"], rec["analog/mz"]
    assert fz.n_samples == 100 and fz.rate_hz == pytest.approx(1000.0)
    np.testing.assert_allclose(fz.values[:, 0], np.arange(100.0), rtol=F32)
    assert mz.unit == "N m"
    np.testing.assert_allclose(mz.values[:, 0], 2.0, rtol=F32)  # 2000 N mm = 2 N m


def test_metre_units_are_not_scaled(tmp_path):
    path = tmp_path / "m.c3d"
    _ezc3d_file(path, unit="m")
    np.testing.assert_allclose(read_c3d(path)["markers/tip"].values[0], [100.0, 200.0, 300.0], rtol=F32)


def test_c3d_package_file_without_analog_scales_avoids_ezc3d(tmp_path):
    path = tmp_path / "c.c3d"
    _c3d_package_file(path, scales=False)
    layout = inspect_c3d(path)
    assert not layout.ezc3d_safe and "ANALOG:SCALE" in layout.ezc3d_reason
    rec = read_c3d(path)  # would crash the process inside ezc3d
    assert rec.metadata["backend"] == "c3d"
    a = rec["markers/a"]
    np.testing.assert_allclose(a.values[1], [0.010, 0.020, 0.030], rtol=F32)
    assert np.isnan(rec["markers/b"].values[2]).all()
    np.testing.assert_array_equal(rec["analog/v1"].values[:, 0], np.repeat(np.arange(6.0), 4))
    assert rec["analog/v1"].rate_hz == pytest.approx(200.0)
    with pytest.raises(FileFormatError, match="backend='c3d'"):
        read_c3d(path, backend="ezc3d")


def test_both_backends_agree_on_a_safe_c3d_package_file(tmp_path):
    path = tmp_path / "c2.c3d"
    _c3d_package_file(path, scales=True)
    a, b = read_c3d(path, backend="ezc3d"), read_c3d(path, backend="c3d")
    for n in a.channels:
        np.testing.assert_array_equal(a[n].t_ns, b[n].t_ns)
        np.testing.assert_allclose(a[n].values, b[n].values, rtol=F32)
    assert a.gaps == b.gaps


@pytest.mark.parametrize(
    ("name", "rate", "frames", "points", "analog_rate", "analogs", "nan_frac", "volts"),
    [
        ("ezc3d_Optotrak.c3d", 30.0, 29, 54, 0.0, 0, 0.04, ""),
        ("ezc3d_Qualisys.c3d", 200.0, 340, 55, 2000.0, 69, 0.0, "analog/FP1_FX"),
        ("ezc3d_markers_analogs.c3d", 100.0, 580, 51, 2000.0, 38, 0.01, "analog/Voltage.1"),
    ],
)
def test_real_c3d_files(realdata, name, rate, frames, points, analog_rate, analogs, nan_frac, volts):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReaderWarning)  # Optotrak declares more frames than it holds
        rec = read_c3d(realdata / "fmt-c3d" / name)
    markers = [n for n in rec.names if n.startswith("markers/")]
    assert len(markers) == points
    m0 = rec[markers[0]]
    assert m0.n_samples == frames and m0.rate_hz == pytest.approx(rate, rel=1e-6)
    allv = np.concatenate([rec[n].values for n in markers])
    # PROVENANCE: ~4 % and ~1 % NaN (occlusions); the files' own rounding gives 3.8 % and 1.03 %
    assert np.isnan(allv).mean() == pytest.approx(nan_frac, abs=0.005)
    # human-lab captures in millimetres become metres: every coordinate within a 5 m room
    assert np.nanmax(np.abs(allv)) < 5.0 and np.nanmax(np.abs(allv)) > 0.2
    an = [n for n in rec.names if n.startswith("analog/")]
    assert len(an) == analogs
    if analogs:
        a0 = rec[volts]  # PROVENANCE: FP1_FX ... in V; Voltage.1-6
        assert a0.unit == "V" and a0.rate_hz == pytest.approx(analog_rate)
        assert a0.n_samples == frames * int(analog_rate / rate)
    assert rec.metadata["sha256"]


def test_real_file_declaring_more_frames_than_it_holds(realdata):
    with pytest.warns(ReaderWarning, match="declares 1149 frames but holds data for 29"):
        read_c3d(realdata / "fmt-c3d" / "ezc3d_Optotrak.c3d")


def test_real_vicon_c3d_same_through_both_backends(realdata):
    path = realdata / "fmt-c3d" / "ezc3d_markers_analogs.c3d"
    a, b = read_c3d(path, backend="ezc3d"), read_c3d(path, backend="c3d")
    assert a.names == b.names
    for n in ("markers/boite:gauche_ext", "analog/Voltage.1"):
        np.testing.assert_allclose(a[n].values, b[n].values, rtol=F32, atol=1e-9)  # float32 data, both libraries


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: b[:100], "shorter than the 512-byte header"),
        (lambda b: b[:1] + b"\x00" + b[2:], "0x50"),
        (lambda b: b[:515] + b"\x07" + b[516:], "processor type 7"),
    ],
)
def test_malformed_headers_are_refused_before_any_library(tmp_path, mutate, message):
    src = tmp_path / "ok.c3d"
    _ezc3d_file(src)
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(mutate(src.read_bytes()))
    with pytest.raises(FileFormatError, match=message):
        read_c3d(bad)

"""CSV / Parquet readers and writers, and the reader facade, checked against files written by pandas,
pyarrow, numpy and by hand, and by round trips."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sensing.io import describe, detect_format, read_recording
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.tables import (
    ReaderWarning,
    decimal_to_ns,
    detect_time_unit,
    read_csv,
    read_parquet,
    write_csv,
    write_parquet,
)
from sysid.errors import DataError, FileFormatError, OutputExistsError, ParameterError


def _multirate_recording() -> Recording:
    rng = np.random.default_rng(7)
    t_pose = np.arange(0, 200) * 10_000_000  # 100 Hz
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.column_stack([rng.normal(size=(200, 3)), q])
    pose[50:53] = np.nan
    t_cmd = np.arange(0, 20) * 100_000_000 + 3  # 10 Hz, offset clock
    cmd = rng.integers(0, 4096, size=(20, 2)).astype(float)
    t_s = np.arange(0, 1000) * 2_000_000  # 500 Hz
    sens = rng.normal(size=(1000, 3))
    sens[10, 1] = np.nan
    chans = {
        "/tf/tip": Channel(t_pose, pose, unit="m", source="/tf", fields=("x", "y", "z", "qx", "qy", "qz", "qw"),
                           kind="pose"),
        "/arm/command": Channel(t_cmd, cmd, unit="tick", source="/arm/command", fields=("u0", "u1"), kind="command"),
        "kirigami/raw": Channel(t_s, sens, unit="V", source="adc", fields=("a", "b", "c")),
    }
    gaps = (Gap("/tf/tip", int(t_pose[50]), int(t_pose[52]), 3, "nan"),
            Gap("kirigami/raw", int(t_s[10]), int(t_s[10]), 1, "nan"),
            Gap("/arm/command", int(t_cmd[4]), int(t_cmd[5]), 2, "dropped"))
    return Recording(chans, gaps, {"reader": "test"})


def _assert_same(a: Recording, b: Recording) -> None:
    assert sorted(a.channels) == sorted(b.channels)
    for n in a.channels:
        ca, cb = a[n], b[n]
        np.testing.assert_array_equal(ca.t_ns, cb.t_ns)
        # exact: floats are written with repr (shortest exact round trip) / as float64 Parquet
        np.testing.assert_array_equal(ca.values, cb.values)
        assert (ca.kind, ca.unit, ca.fields, ca.source) == (cb.kind, cb.unit, cb.fields, cb.source)
    assert sorted(a.gaps, key=repr) == sorted(b.gaps, key=repr)


# ------------------------------------------------------------------------------------------ round trips


def test_csv_round_trip_multirate_is_exact(tmp_path):
    rec = _multirate_recording()
    path = write_csv(rec, tmp_path / "rec.csv")
    _assert_same(rec, read_csv(path))


def test_parquet_round_trip_multirate_is_exact(tmp_path):
    rec = _multirate_recording()
    path = write_parquet(rec, tmp_path / "rec.parquet")
    _assert_same(rec, read_parquet(path))
    # the file is plain Parquet: pyarrow sees t_ns and name.field columns, nulls where not sampled
    tab = pq.read_table(path)
    assert tab.column_names[0] == "t_ns"
    assert "/tf/tip.qw" in tab.column_names
    assert tab.column("/arm/command.u0").null_count == tab.num_rows - 20


def test_written_csv_is_readable_by_pandas(tmp_path):
    rec = _multirate_recording()
    path = write_csv(rec, tmp_path / "rec.csv")
    df = pd.read_csv(path, comment="#")
    assert df["t_ns"].dtype == np.int64
    cmd = df.dropna(subset=["/arm/command.u0"])
    np.testing.assert_array_equal(cmd["t_ns"].to_numpy(), rec["/arm/command"].t_ns)


def test_write_refuses_to_clobber(tmp_path):
    rec = _multirate_recording()
    path = write_csv(rec, tmp_path / "rec.csv")
    with pytest.raises(OutputExistsError, match="--force"):
        write_csv(rec, path)
    write_csv(rec, path, force=True)
    with pytest.raises(OutputExistsError):
        write_parquet(rec, path)


# ------------------------------------------------------------------------------------------ pandas / pyarrow files


def test_pandas_csv_with_nans_and_prefix_groups(tmp_path):
    rng = np.random.default_rng(1)
    t = np.arange(50) * 0.01
    df = pd.DataFrame({"time": t, "arm.x": rng.normal(size=50), "arm.y": rng.normal(size=50),
                       "u": rng.normal(size=50)})
    df.loc[[5, 6], "arm.y"] = np.nan
    df.loc[20, "u"] = np.nan
    path = tmp_path / "p.csv"
    df.to_csv(path, index=False)  # NaN written as empty cells
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReaderWarning)  # a clean file raises no reader warning
        rec = read_csv(path)
    assert rec.names == ["arm", "u"]
    assert rec["arm"].fields == ("x", "y")
    # exact: pandas writes floats with repr precision and stamps are parsed as decimals
    np.testing.assert_array_equal(rec["arm"].t_ns, np.round(t * 1e9).astype(np.int64))
    np.testing.assert_array_equal(rec["arm"].values, df[["arm.x", "arm.y"]].to_numpy())
    assert rec.gaps_of("arm") == [Gap("arm", 50_000_000, 60_000_000, 2, "nan")]
    assert rec.gaps_of("u") == [Gap("u", 200_000_000, 200_000_000, 1, "nan")]
    assert rec.metadata["time_unit"] == "s"


def test_nan_spellings_are_gaps(tmp_path):
    path = tmp_path / "n.csv"
    path.write_text("t_ms,a\n0,1.0\n10,-nan\n20,nan\n30,\n40,NaN\n50,2.5\n")
    rec = read_csv(path)
    assert rec["a"].t_ns.tolist() == [0, 10_000_000, 20_000_000, 30_000_000, 40_000_000, 50_000_000]
    assert np.isnan(rec["a"].values[1:5, 0]).all()
    assert rec.gaps == (Gap("a", 10_000_000, 40_000_000, 4, "nan"),)


def test_pyarrow_parquet_with_timestamps_and_nulls(tmp_path):
    t_us = np.arange(10, dtype=np.int64) * 1000 + 1_700_000_000_000_000  # 1 kHz, Unix epoch
    x = pa.array([0.5 * i if i != 3 else None for i in range(10)], type=pa.float64())
    tab = pa.table({"stamp": pa.array(t_us, type=pa.timestamp("us")), "x": x,
                    "label": pa.array(["a"] * 10)})
    path = tmp_path / "a.parquet"
    pq.write_table(tab, path)
    with pytest.warns(ReaderWarning, match="non-numeric columns: label"):
        rec = read_parquet(path)
    np.testing.assert_array_equal(rec["x"].t_ns, t_us * 1000)
    assert np.isnan(rec["x"].values[3, 0]) and rec["x"].values[4, 0] == 2.0
    assert rec.gaps == (Gap("x", int(t_us[3]) * 1000, int(t_us[3]) * 1000, 1, "nan"),)


def test_headerless_numpy_file(tmp_path):
    t = np.arange(20) * 0.05
    data = np.column_stack([t, np.sin(t), np.cos(t)])
    path = tmp_path / "h.csv"
    np.savetxt(path, data, delimiter=",", fmt="%.17g")
    rec = read_csv(path)
    assert rec.names == ["col1", "col2"]
    np.testing.assert_array_equal(rec["col1"].values[:, 0], data[:, 1])  # %.17g is an exact round trip
    np.testing.assert_array_equal(rec["col1"].t_ns, np.round(t * 1e9).astype(np.int64))


def test_semicolon_delimiter_and_bracket_units(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("time [ms];tip.x [mm];tip.y [mm];p [kPa]\n0;10;20;1.5\n5;11;21;1.6\n")
    rec = read_csv(path)
    assert rec["tip"].unit == "m" and rec["p"].unit == "Pa"
    np.testing.assert_allclose(rec["tip"].values, [[0.010, 0.020], [0.011, 0.021]], rtol=1e-15)  # x*1e-3 rounding
    np.testing.assert_allclose(rec["p"].values[:, 0], [1500.0, 1600.0], rtol=1e-15)
    assert rec["tip"].t_ns.tolist() == [0, 5_000_000]


def test_int64_nanosecond_stamps_are_exact(tmp_path):
    t = 1_700_000_000_123_456_789 + np.arange(5, dtype=np.int64) * 3_333_333
    path = tmp_path / "ns.csv"
    path.write_text("t_ns,v\n" + "".join(f"{a},{i}\n" for i, a in enumerate(t)))
    # float64 cannot hold these (ulp 256 ns); they must be parsed as integers
    np.testing.assert_array_equal(read_csv(path)["v"].t_ns, t)


def test_decimal_parse_is_exact_where_float_is_not():
    assert decimal_to_ns(["1665510316.702"], "s")[0] == 1_665_510_316_702_000_000
    assert int(round(1665510316.702 * 1e9)) != 1_665_510_316_702_000_000  # the float path would be off
    assert decimal_to_ns(["1e3"], "s") is None


# ------------------------------------------------------------------------------------------ time units


@pytest.mark.parametrize(
    ("stamps", "unit"),
    [
        (1_700_000_000_000_000_000 + np.arange(10) * 10_000_000, "ns"),  # Unix ns, 100 Hz
        (1_700_000_000.0 + np.arange(10) * 0.01, "s"),  # Unix s
        (1_700_000_000_000 + np.arange(10) * 10, "ms"),  # Unix ms
        (np.arange(10) * 10, "ms"),  # relative ms at 100 Hz
        (np.arange(10) * 1000, "us"),  # relative us at 1 kHz
        (np.arange(10) * 500_000, "ns"),  # relative ns at 2 kHz
        (np.arange(10) * 0.008333, "s"),  # fractional seconds at 120 Hz
        (np.arange(10) * 8.333, "ms"),  # fractional milliseconds at 120 Hz
        (np.arange(10), "ms"),  # documented ambiguity: integer steps of 1 are read as ms
    ],
)
def test_detect_time_unit_rule(stamps, unit):
    assert detect_time_unit(np.asarray(stamps, dtype=np.float64))[0] == unit


def test_time_unit_from_name_or_declared(tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("stamp_us,a\n0,1\n1000,2\n")
    assert read_csv(path)["a"].t_ns.tolist() == [0, 1_000_000]
    assert read_csv(path, time_unit="ms")["a"].t_ns.tolist() == [0, 1_000_000_000]
    with pytest.raises(ParameterError, match="time unit"):
        read_csv(path, time_unit="fortnight")


# ------------------------------------------------------------------------------------------ bad rows


def test_malformed_rows_and_truncated_tail_are_skipped_and_counted(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_bytes(b"t,a,b\n0.0,1,2\n0.1,x,2\n0.2,1,2,3\n0.3,1\n0.4,5,6\n0.5,7")  # no final newline
    with pytest.warns(ReaderWarning) as rec_w:
        rec = read_csv(path)
    msgs = " | ".join(str(w.message) for w in rec_w)
    assert "skipped 3 malformed rows" in msgs and "truncated last line" in msgs
    assert rec["a"].t_ns.tolist() == [0, 400_000_000]
    assert rec.metadata["rows_skipped"] == 4


def test_unsorted_stamps_sorted_and_reported_or_refused(tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("t,a\n0.0,0\n0.2,2\n0.1,1\n0.3,3\n")
    with pytest.warns(ReaderWarning, match="backwards 1 times"):
        rec = read_csv(path)
    assert rec["a"].values[:, 0].tolist() == [0, 1, 2, 3]
    with pytest.raises(DataError, match="on_unsorted='sort'"):
        read_csv(path, on_unsorted="error")


def test_duplicate_stamps_keep_last_and_report(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("t,a\n0.0,0\n0.1,1\n0.1,9\n0.2,2\n")
    with pytest.warns(ReaderWarning, match="repeat the stamp"):
        rec = read_csv(path)
    assert rec["a"].values[:, 0].tolist() == [0, 9, 2]
    assert rec.gaps == (Gap("a", 100_000_000, 100_000_000, 1, "duplicate stamp"),)


def test_no_time_column_says_how_to_declare_one(tmp_path):
    path = tmp_path / "nt.csv"
    path.write_text("a,b\n1,2\n3,4\n5,6\n")
    with pytest.raises(DataError, match=r"time_column=.*rate_hz="):
        read_csv(path)
    rec = read_csv(path, rate_hz=50.0)
    assert rec["a"].t_ns.tolist() == [0, 20_000_000, 40_000_000]
    assert read_csv(path, time_column="a")["b"].t_ns.tolist() == [1_000_000, 3_000_000, 5_000_000]


def test_zeros_as_missing_for_marker_channels(tmp_path):
    path = tmp_path / "z.csv"
    path.write_text("t,markers/m1.x,markers/m1.y,markers/m1.z,f.x,f.y,f.z\n"
                    "0.0,1,2,3,0,0,0\n0.1,0,0,0,0,0,0\n0.2,1,2,3,1,1,1\n")
    rec = read_csv(path)
    assert np.isnan(rec["markers/m1"].values[1]).all()
    assert rec.gaps == (Gap("markers/m1", 100_000_000, 100_000_000, 1, "zeros-as-missing"),)
    assert not np.isnan(rec["f"].values).any()  # a force of zero is a measurement, not a lost marker
    assert not np.isnan(read_csv(path, zeros_as_missing=False)["markers/m1"].values).any()


def test_binary_file_is_refused(tmp_path):
    path = tmp_path / "b.csv"
    path.write_bytes(b"\x00\x01\x02" * 100)
    with pytest.raises(FileFormatError, match="NUL bytes"):
        read_csv(path)


# ------------------------------------------------------------------------------------------ facade


def test_facade_dispatches_by_suffix_and_header(tmp_path, realdata):
    rec = _multirate_recording()
    write_csv(rec, tmp_path / "r.csv")
    write_parquet(rec, tmp_path / "r.parquet")
    assert detect_format(tmp_path / "r.csv") == "csv"
    assert detect_format(tmp_path / "r.parquet") == "parquet"
    assert detect_format(realdata / "fmt-optitrack-motive-csv" / "sample_optitrack_take_v1.21.csv") == "motive"
    assert detect_format(realdata / "fmt-vicon-nexus-csv" / "abridged_data.csv") == "vicon"
    assert detect_format(realdata / "fmt-c3d" / "ezc3d_Optotrak.c3d") == "c3d"
    assert detect_format(realdata / "hsa-kinematic-model-tudelft" / "experiments" / "20221011_174514") == "hsa"
    _assert_same(rec, read_recording(tmp_path / "r.parquet"))
    infos = {i.name: i for i in describe(tmp_path / "r.csv")}
    assert infos["/arm/command"].count == 20 and infos["/arm/command"].kind == "command"
    assert infos["/tf/tip"].n_missing == 3 and infos["/tf/tip"].rate_hz == pytest.approx(100.0)


def test_facade_unknown_suffix_and_bad_option(tmp_path):
    (tmp_path / "x.xyz").write_text("1")
    with pytest.raises(FileFormatError, match=r"unknown file type '\.xyz'.*\.mcap.*\.c3d"):
        read_recording(tmp_path / "x.xyz")
    write_csv(_multirate_recording(), tmp_path / "r.csv")
    with pytest.raises(ParameterError, match="topics.*accepted: time_column"):
        read_recording(tmp_path / "r.csv", topics=["/a"])


def _write_mcap_with_official_library(path):
    """A ROS 2 TF topic (mcap_ros2 writer) and a JSON command topic (base writer) in one file."""
    import json

    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    sep = "=" * 80
    tf_def = "\n".join([
        "geometry_msgs/TransformStamped[] transforms", sep, "MSG: geometry_msgs/TransformStamped",
        "std_msgs/Header header", "string child_frame_id", "Transform transform", sep, "MSG: std_msgs/Header",
        "builtin_interfaces/Time stamp", "string frame_id", sep, "MSG: builtin_interfaces/Time", "int32 sec",
        "uint32 nanosec", sep, "MSG: geometry_msgs/Transform", "Vector3 translation", "Quaternion rotation", sep,
        "MSG: geometry_msgs/Vector3", "float64 x", "float64 y", "float64 z", sep, "MSG: geometry_msgs/Quaternion",
        "float64 x", "float64 y", "float64 z", "float64 w",
    ])
    encode = serialize_dynamic("tf2_msgs/msg/TFMessage", tf_def)["tf2_msgs/msg/TFMessage"]
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start("ros2", "test")
        tf_schema = w.register_schema("tf2_msgs/msg/TFMessage", "ros2msg", tf_def.encode())
        tf_chan = w.register_channel("/tf", "cdr", tf_schema)
        js_schema = w.register_schema("cmd", "jsonschema", json.dumps({"type": "object"}).encode())
        js_chan = w.register_channel("/arm/command", "json", js_schema)
        for i in range(20):
            t = 1_000_000_000 + i * 10_000_000
            tfs = [{"header": {"stamp": {"sec": 1, "nanosec": i * 10_000_000}, "frame_id": "world"},
                    "child_frame_id": child,
                    "transform": {"translation": {"x": 0.0, "y": 0.0, "z": z + 0.001 * i},
                                  "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
                   for child, z in (("base", 0.0), ("tip", 0.1))]
            w.add_message(tf_chan, log_time=t, publish_time=t, data=encode({"transforms": tfs}))
            if i % 2 == 0:
                w.add_message(js_chan, log_time=t, publish_time=t,
                              data=json.dumps({"u0": float(i), "u1": 2.0 * i}).encode())
        w.finish()


def test_facade_reads_mcap_written_by_the_official_library(tmp_path):
    try:
        import sensing.io.mcap_io  # noqa: F401
    except ImportError:
        pytest.skip("sensing.io.mcap_io is not available in this checkout")
    pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is needed to write the test file")
    path = tmp_path / "arm.mcap"
    _write_mcap_with_official_library(path)
    assert detect_format(path) == "mcap"
    rec = read_recording(path)
    tip = rec["/tf/tip"]
    assert tip.kind == "pose" and tip.n_samples == 20
    # header stamps: sec 1 + i * 10 ms; z written as 0.1 + 0.001 i
    assert tip.t_ns[3] == 1_030_000_000
    np.testing.assert_allclose(tip.values[:, 2], 0.1 + 0.001 * np.arange(20), rtol=0, atol=1e-15)
    cmd = rec["/arm/command"]
    assert cmd.n_samples == 10
    np.testing.assert_array_equal(cmd.values[:, list(cmd.fields).index("u1")], 2.0 * np.arange(0, 20, 2))


# ------------------------------------------------------------------------------- sparse wide tables


def _wide_sparse(tmp_path, time_name="t"):
    """A PlotJuggler-style table by hand: one row per stamp of any signal, empty cells elsewhere.

    Mocap ``tip`` at 100 Hz from t = 0; a command at 10 Hz on its own clock (offset 3 ms), so no
    row holds both; ``tip`` misses the stamps 0.20-0.22 s (a dropout: those rows are absent).
    """
    t_m = np.arange(100) * 0.01
    keep = ~((t_m > 0.195) & (t_m < 0.225))
    t_m = t_m[keep]
    t_c = 0.003 + np.arange(10) * 0.1
    u = np.arange(10) * 100.0 + 50.0
    rows = sorted([(t, "m") for t in t_m] + [(t, "c") for t in t_c])
    lines = [f"{time_name},tip.x,tip.y,cmd.u0"]
    for t, kind in rows:
        if kind == "m":
            lines.append(f"{t:.3f},{np.sin(t):.6f},{np.cos(t):.6f},")
        else:
            lines.append(f"{t:.3f},,,{u[int(round((t - 0.003) / 0.1))]:.1f}")
    path = tmp_path / "wide.csv"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    ns = lambda s: np.round(s * 1e6).astype(np.int64) * 1000  # noqa: E731  (stamps written to 1 ms)
    return path, ns(t_m), ns(t_c), u


def test_sparse_wide_csv_channels_keep_their_own_rows(tmp_path):
    path, t_m, t_c, u = _wide_sparse(tmp_path)
    rec = read_csv(path, time_unit="s")
    assert rec.metadata["layout"] == "sparse"
    assert any("sparse table" in w for w in rec.metadata["warnings"])
    # each channel holds exactly its own samples: no NaN rows, no gaps for the other signal's rows
    np.testing.assert_array_equal(rec["cmd"].t_ns, t_c)
    np.testing.assert_array_equal(rec["cmd"].values[:, 0], u)
    np.testing.assert_array_equal(rec["tip"].t_ns, t_m)
    assert np.all(np.isfinite(rec["tip"].values)) and not rec.gaps
    # as a command the channel holds its value between its own samples (zero-order hold), so the
    # mocap clock sees no missing command after the first one
    from sensing.io.manifest import CommandRole, Manifest, apply_manifest

    cmd = apply_manifest(rec, Manifest(commands=(CommandRole(index=0, channel="cmd", field="u0"),)))["command/0"]
    assert cmd.kind == "command"
    after = t_m[t_m >= t_c[0]]
    held = u[np.searchsorted(t_c, after, side="right") - 1]  # the last command at or before each stamp
    np.testing.assert_array_equal(cmd.resample(after)[:, 0], held)
    # declared dense, the empty cells are missing samples again (gaps), as in a table with dropouts
    dense = read_csv(path, time_unit="s", layout="dense")
    assert dense.metadata["layout"] == "dense"
    assert dense["cmd"].n_samples == t_m.size + t_c.size
    assert {g.channel for g in dense.gaps} == {"tip", "cmd"}
    with pytest.raises(ParameterError, match="layout"):
        read_csv(path, layout="wide")


def test_sparse_parquet_nulls_are_no_samples(tmp_path):
    path, t_m, t_c, u = _wide_sparse(tmp_path)
    df = pd.read_csv(path)  # empty cells -> NaN; written back as nulls by pyarrow
    table = pa.Table.from_pandas(df, preserve_index=False)
    pq.write_table(table, tmp_path / "wide.parquet")
    rec = read_parquet(tmp_path / "wide.parquet", time_unit="s")
    assert rec.metadata["layout"] == "sparse"
    np.testing.assert_array_equal(rec["cmd"].t_ns, t_c)
    np.testing.assert_array_equal(rec["tip"].t_ns, t_m)


def test_dense_table_with_dropouts_stays_dense(tmp_path):
    # 5 of 100 rows lose one channel: a dropout (gap), not a sparse layout
    t = np.arange(100) * 0.01
    a = np.sin(t)
    lines = ["t,a,b"] + [f"{x:.2f},{'' if 40 <= i < 45 else f'{y:.5f}'},{i}" for i, (x, y) in enumerate(zip(t, a))]
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    rec = read_csv(tmp_path / "d.csv", time_unit="s")
    assert rec.metadata["layout"] == "dense"
    assert rec["a"].n_samples == 100
    assert [(g.channel, g.n_missing, g.reason) for g in rec.gaps] == [("a", 5, "nan")]


def test_plotjuggler_time_and_bracketed_indices(tmp_path):
    lines = ["__time,p_des[0],p_des[1],q[0] [deg],x [mm],y (mm),v (V),M[1][2]",
             "1700000000.000,1,2,90,5,6,7,8", "1700000000.010,3,4,180,5,6,7,8", "1700000000.020,5,6,45,5,6,7,8"]
    (tmp_path / "pj.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    rec = read_csv(tmp_path / "pj.csv")
    assert rec.metadata["time_column"] == "__time"
    assert rec["p_des"].t_ns[0] == 1_700_000_000 * 10**9  # Unix seconds, exact
    # a bracket with a whole number is an index: channel p_des with fields 0 and 1, no unit
    assert rec["p_des"].fields == ("0", "1") and rec["p_des"].unit == ""
    np.testing.assert_array_equal(rec["p_des"].values, [[1, 2], [3, 4], [5, 6]])
    # an index and a unit together; units in their usual forms are still units
    assert rec["q"].fields == ("0",) and rec["q"].unit == "rad"
    np.testing.assert_allclose(rec["q"].values[:, 0], np.deg2rad([90, 180, 45]), rtol=1e-15)
    assert (rec["x"].unit, rec["y"].unit, rec["v"].unit) == ("m", "m", "V")
    np.testing.assert_allclose(rec["x"].values[:, 0], 0.005, rtol=1e-15)
    assert rec["M"].fields == ("1_2",)


def test_header_false_and_explicit_column_names(tmp_path):
    # a file whose first row is data but which read_csv would take as a header ("nan" is text)
    (tmp_path / "h.csv").write_text("0,1,nan,5\n1,3,4,6\n2,5,6,7\n", encoding="utf-8")
    rec = read_csv(tmp_path / "h.csv", header=False, columns=["t", "arm.x", "arm.y", "u"], time_unit="s")
    assert rec["arm"].fields == ("x", "y") and rec["arm"].n_samples == 3
    np.testing.assert_array_equal(rec["u"].values[:, 0], [5, 6, 7])
    # a wrong header replaced by columns=
    (tmp_path / "w.csv").write_text("time,a\n0,1,2\n1,3,4\n", encoding="utf-8")
    rec = read_csv(tmp_path / "w.csv", columns=["t", "a", "b"], time_unit="s")
    np.testing.assert_array_equal(rec["b"].values[:, 0], [2, 4])
    with pytest.raises(ParameterError, match="repeated a"):
        read_csv(tmp_path / "w.csv", columns=["t", "a", "a"])
    # the same through a manifest's [reader] table
    from sensing.io.manifest import Manifest

    man = Manifest.from_toml('version = 1\nsensors = ["u"]\n[reader]\nheader = false\n'
                             'columns = ["t", "arm.x", "arm.y", "u"]\ntime_unit = "s"\n')
    assert man.reader.header is False and man.reader.columns == ("t", "arm.x", "arm.y", "u")
    assert Manifest.from_toml(man.to_toml()) == man
    rec = read_recording(tmp_path / "h.csv", manifest=man)
    np.testing.assert_array_equal(rec["sensor/0"].values[:, 0], [5, 6, 7])
    with pytest.raises(ParameterError, match=r"\[reader\] header"):
        Manifest.from_toml('version = 1\n[reader]\nheader = "no"\n')


def test_header_row_count_mismatch_has_its_own_message(tmp_path):
    # 19 names in the header, 23 values in every row (a header line from another export)
    header = ",".join(["t"] + [f"c{i}" for i in range(18)])
    rows = "\n".join(",".join([str(i)] + ["1.5"] * 22) for i in range(5))
    (tmp_path / "m.csv").write_text(header + "\n" + rows + "\n", encoding="utf-8")
    with pytest.warns(ReaderWarning), pytest.raises(
            DataError, match=r"the header names 19 columns but rows have 23 values \(first at line 2\); "
                             r"check the header line or give \[reader\] columns") as info:
        read_csv(tmp_path / "m.csv")
    assert "delimiter" not in str(info.value)
    # a wrong delimiter is still reported as such
    (tmp_path / "d.csv").write_text("t;a;b\n0|1|2\n1|3|4\n", encoding="utf-8")
    with pytest.warns(ReaderWarning), pytest.raises(DataError, match="check the delimiter"):
        read_csv(tmp_path / "d.csv")

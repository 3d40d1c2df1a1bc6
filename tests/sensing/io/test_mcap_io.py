"""MCAP reading and writing: decoders checked against the official mcap_ros2 decoder, round trips
through the official writers, channel naming, stamps, gaps and bad input."""

from __future__ import annotations

import io
import json
import math
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from sensing.io import ros2_schemas
from sensing.io.mcap_io import (
    POSE_FIELDS,
    JsonDecoderFactory,
    McapRecordingWriter,
    RecordingReadWarning,
    mcap_summary,
    read_mcap,
    write_mcap,
)
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError, OutputExistsError, ParameterError

T0 = 1_700_000_000_000_000_000  # a 2023 epoch [ns]


# ----------------------------------------------------------------------------------- helpers
def stamp(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nsec}


def write_official(path: Path, messages, chunk_size: int = 1 << 20) -> Path:
    """Write ``(topic, type, message dict, log_time)`` with mcap_ros2's own writer and encoder."""
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size)
        schemas = {}
        for topic, typ, msg, log in messages:
            if typ not in schemas:
                schemas[typ] = w.register_msgdef(typ, ros2_schemas.schema_text(typ))
            w.write_message(topic, schemas[typ], msg, log_time=log, publish_time=log)
        w.finish()
    return path


def decode_official(path: Path):
    """Every message decoded by mcap_ros2 (and JSON) through the plain mcap reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        return [(m.channel.topic, m.message.log_time, m.decoded_message) for m in reader.iter_decoded_messages()]


def to_ns(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def pose_of(p) -> list[float]:
    return [p.position.x, p.position.y, p.position.z,
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]


def tf_of(tr) -> list[float]:
    t = tr.transform
    return [t.translation.x, t.translation.y, t.translation.z, t.rotation.x, t.rotation.y, t.rotation.z,
            t.rotation.w]


def sorted_expect(exp: dict[str, list[tuple[int, list[float]]]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name, rows in exp.items():
        rows = sorted(rows, key=lambda r: r[0])
        out[name] = (np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], float))
    return out


def assert_channels(rec: Recording, expected: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    assert set(rec.channels) == set(expected)
    for name, (t, v) in expected.items():
        ch = rec[name]
        np.testing.assert_array_equal(ch.t_ns, t, err_msg=name)
        # exact: both sides hold the same IEEE doubles (inf is read as NaN by design)
        np.testing.assert_array_equal(ch.values, np.where(np.isinf(v), np.nan, v), err_msg=name)


def quiet_read(path, **kw) -> Recording:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingReadWarning)
        return read_mcap(path, **kw)


def random_pose(rng, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.normal(size=(n, 3)), q], axis=1)


# ----------------------------------------------------------------------------------- schemas
def test_schema_texts_parse_and_time_is_signed(tmp_path):
    for typ in sorted(ros2_schemas.KNOWN_TYPES):
        text = ros2_schemas.schema_text(typ)
        assert ros2_schemas.definition_matches(typ, text)
        assert DecoderFactory().decoder_for("cdr", Schema(id=1, name=typ, encoding="ros2msg",
                                                          data=text.encode())) is not None
    # a negative second count survives only if builtin_interfaces/Time is int32 in the schema
    msg = {"header": {"stamp": {"sec": -3, "nanosec": 5}, "frame_id": "w"},
           "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": {"w": 1.0}}}
    p = write_official(tmp_path / "neg.mcap", [("/p", "geometry_msgs/msg/PoseStamped", msg, 10)])
    assert decode_official(p)[0][2].header.stamp.sec == -3
    rec = read_mcap(p)
    assert rec["/p"].t_ns.tolist() == [-3 * 1_000_000_000 + 5]


def test_definition_mismatch_is_detected():
    text = ros2_schemas.schema_text("geometry_msgs/msg/PoseStamped").replace("Pose pose", "Point pose")
    assert not ros2_schemas.definition_matches("geometry_msgs/msg/PoseStamped", text)
    with pytest.raises(DataError, match="no built-in definition"):
        ros2_schemas.schema_text("foo_msgs/msg/Bar")


# ----------------------------------------------------------------------------------- fast decoders
def test_fast_decoders_match_mcap_ros2(tmp_path):
    """Random messages of every natively decoded type, encoded by mcap_ros2: same values and stamps."""
    rng = np.random.default_rng(7)
    msgs = []
    pool = ["base", "seg1", "seg2", "tip", "marker_ö", ""]
    for i in range(300):
        log = T0 + i * 1_000_000
        # TFMessage: 1..4 transforms of a random subset -> many layouts within one chunk
        kids = rng.choice(len(pool), size=int(rng.integers(1, 5)), replace=False)
        tfs = []
        for k in kids:
            v = random_pose(rng, 1)[0]
            tfs.append({"header": {"stamp": stamp(log + int(k)), "frame_id": pool[(k + 1) % len(pool)]},
                        "child_frame_id": pool[k],
                        "transform": {"translation": dict(zip("xyz", v[:3])),
                                      "rotation": dict(zip("xyzw", v[3:]))}})
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", {"transforms": tfs}, log))
        v = random_pose(rng, 1)[0]
        frame = "f" * int(rng.integers(0, 4))
        msgs.append(("/pose", "geometry_msgs/msg/PoseStamped",
                     {"header": {"stamp": stamp(log + 7), "frame_id": frame},
                      "pose": {"position": dict(zip("xyz", v[:3])), "orientation": dict(zip("xyzw", v[3:]))}},
                     log))
        poses = random_pose(rng, int(rng.integers(0, 3)))
        msgs.append(("/poses", "geometry_msgs/msg/PoseArray",
                     {"header": {"stamp": stamp(log + 3), "frame_id": "cam"},
                      "poses": [{"position": dict(zip("xyz", p[:3])), "orientation": dict(zip("xyzw", p[3:]))}
                                for p in poses]}, log))
        v = random_pose(rng, 1)[0]
        msgs.append(("/ts", "geometry_msgs/msg/TransformStamped",
                     {"header": {"stamp": stamp(log + 1), "frame_id": "world"}, "child_frame_id": "tool",
                      "transform": {"translation": dict(zip("xyz", v[:3])), "rotation": dict(zip("xyzw", v[3:]))}},
                     log))
        w6 = rng.normal(size=6)
        msgs.append(("/wrench", "geometry_msgs/msg/WrenchStamped",
                     {"header": {"stamp": stamp(log + 2), "frame_id": "ft"},
                      "wrench": {"force": dict(zip("xyz", w6[:3])), "torque": dict(zip("xyz", w6[3:]))}}, log))
        k = int(rng.integers(0, 4))
        msgs.append(("/f64", "std_msgs/msg/Float64MultiArray",
                     {"layout": {"dim": [{"label": "a,b,c", "size": 3, "stride": 3}] if k == 3 else [],
                                 "data_offset": 0}, "data": rng.normal(size=k).tolist()}, log))
        msgs.append(("/f32", "std_msgs/msg/Float32MultiArray",
                     {"layout": {"dim": [], "data_offset": 0},
                      "data": rng.normal(size=2).astype(np.float32).tolist()}, log))
        n_j = 2
        msgs.append(("/joints", "sensor_msgs/msg/JointState",
                     {"header": {"stamp": stamp(log + 4), "frame_id": ""}, "name": ["j1", "j2"],
                      "position": rng.normal(size=n_j).tolist(),
                      "velocity": rng.normal(size=n_j).tolist() if i % 2 else [], "effort": []}, log))
    path = write_official(tmp_path / "all.mcap", msgs, chunk_size=20000)

    exp: dict[str, list] = {}
    parents = {}
    f64_rows: list[tuple[int, dict[str, float]]] = []
    for topic, log, m in decode_official(path):
        if topic == "/tf":
            for tr in m.transforms:
                name = f"/tf/{tr.child_frame_id}"
                exp.setdefault(name, []).append((to_ns(tr.header.stamp), tf_of(tr)))
                parents[name] = tr.header.frame_id
        elif topic == "/ts":
            exp.setdefault(f"/ts/{m.child_frame_id}", []).append((to_ns(m.header.stamp), tf_of(m)))
        elif topic == "/pose":
            exp.setdefault("/pose", []).append((to_ns(m.header.stamp), pose_of(m.pose)))
        elif topic == "/poses":
            for j, p in enumerate(m.poses):
                exp.setdefault(f"/poses/{j}", []).append((to_ns(m.header.stamp), pose_of(p)))
        elif topic == "/wrench":
            f, q = m.wrench.force, m.wrench.torque
            exp.setdefault("/wrench", []).append((to_ns(m.header.stamp), [f.x, f.y, f.z, q.x, q.y, q.z]))
        elif topic == "/f32":
            exp.setdefault("/f32", []).append((log, list(m.data)))
        elif topic == "/f64":
            labels = m.layout.dim[0].label.split(",") if m.layout.dim else [f"c{j}" for j in range(len(m.data))]
            f64_rows.append((log, dict(zip(labels, m.data))))
        elif topic == "/joints":
            exp.setdefault("/joints/position", []).append((to_ns(m.header.stamp), list(m.position)))
            if m.velocity:
                exp.setdefault("/joints/velocity", []).append((to_ns(m.header.stamp), list(m.velocity)))
    rec = quiet_read(path)
    f64 = rec["/f64"]  # widths 0..3 vary: merged over the union of fields, NaN where absent
    assert set(f64.fields) == {"c0", "c1", "a", "b", "c"}
    assert f64.t_ns.tolist() == [t for t, _ in f64_rows]
    for row, (_, want) in zip(f64.values, f64_rows):
        assert {f: x for f, x in zip(f64.fields, row) if not np.isnan(x)} == want
    assert any(g.reason == "field absent" for g in rec.gaps_of("/f64"))
    expected = sorted_expect(exp)
    assert_channels(rec.select(expected), expected)
    assert {k: rec.metadata["tf_parents"][k] for k in parents} == parents
    assert rec["/wrench"].fields == ("fx", "fy", "fz", "tx", "ty", "tz")
    assert rec["/joints/position"].fields == ("j1", "j2")
    assert rec["/pose"].kind == "pose" and rec["/pose"].fields == POSE_FIELDS
    # every message accounted for
    topics = rec.metadata["topics"]
    assert all(info["messages"] == info["decoded"] == 300 for info in topics.values())


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    children=st.lists(st.text(min_size=0, max_size=6), min_size=1, max_size=4, unique=True),
    values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=28, max_size=28),
    sec=st.integers(min_value=0, max_value=2**31 - 1),
    nsec=st.integers(min_value=0, max_value=999_999_999),
)
def test_tf_property_matches_mcap_ros2(tmp_path, children, values, sec, nsec):
    tfs = []
    for j, child in enumerate(children):
        v = values[7 * j:7 * j + 7]
        tfs.append({"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "p"}, "child_frame_id": child,
                    "transform": {"translation": dict(zip("xyz", v[:3])), "rotation": dict(zip("xyzw", v[3:]))}})
    path = write_official(tmp_path / "h.mcap", [("/tf", "tf2_msgs/msg/TFMessage", {"transforms": tfs}, 5)])
    rec = quiet_read(path)
    (_, _, m), = decode_official(path)
    for tr in m.transforms:
        ch = rec[f"/tf/{tr.child_frame_id}"]
        header_ns = sec * 1_000_000_000 + nsec
        assert ch.t_ns.tolist() == [header_ns or 5]  # all-zero header stamps fall back to the log time
        want = np.array(tf_of(tr))
        np.testing.assert_array_equal(ch.values[0], np.where(np.isinf(want), np.nan, want))


def test_big_endian_cdr_matches_mcap_ros2(tmp_path):
    """A big-endian PoseStamped packed by hand (CDR rules) decodes like mcap_ros2 decodes it."""
    frame = b"map\x00"
    body = struct.pack(">iI", 12, 345) + struct.pack(">I", len(frame)) + frame
    body += b"\x00" * ((-len(body)) % 8)  # align the doubles to 8 relative to the body start
    vals = [0.5, -1.0, 2.0, 0.0, 0.0, 0.6, 0.8]
    data = b"\x00\x00\x00\x00" + body + struct.pack(">7d", *vals)
    text = ros2_schemas.schema_text("geometry_msgs/msg/PoseStamped")
    ref = DecoderFactory().decoder_for(
        "cdr", Schema(id=1, name="geometry_msgs/msg/PoseStamped", encoding="ros2msg", data=text.encode()))(data)
    path = tmp_path / "be.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("geometry_msgs/msg/PoseStamped", "ros2msg", text.encode())
        cid = w.register_channel("/be", "cdr", sid)
        w.add_message(cid, log_time=1, data=data, publish_time=1)
        w.finish()
    rec = read_mcap(path)
    assert pose_of(ref.pose) == vals
    np.testing.assert_array_equal(rec["/be"].values[0], vals)
    assert rec["/be"].t_ns.tolist() == [12 * 1_000_000_000 + 345]
    assert rec.metadata["frame_ids"]["/be"] == "map"


# ----------------------------------------------------------------------------------- writing
def full_recording(rng) -> Recording:
    t = T0 + np.arange(60) * 8_333_333
    ts = T0 + np.arange(45) * 10_000_000
    tf_a, tf_b = random_pose(rng, t.size), random_pose(rng, 30)
    tf_a[10, 2] = np.nan  # one missing marker sample
    sens = rng.normal(size=(ts.size, 3))
    sens[5:8, 1] = np.nan
    chans = {
        "/tf/base": Channel(t, tf_a, unit="m", source="/tf", fields=POSE_FIELDS, kind="pose"),
        "/tf/tip": Channel(t[::2], tf_b, unit="m", source="/tf", fields=POSE_FIELDS, kind="pose"),
        "/mocap/rigid": Channel(t, random_pose(rng, t.size), unit="m", source="/mocap/rigid", fields=POSE_FIELDS,
                                kind="pose"),
        "/sensors/kiri": Channel(ts, sens, unit="ohm", source="logger", fields=("r0", "r1", "r2")),
        "/cmd": Channel(ts[::3], rng.uniform(0, 50, size=(15, 2)), unit="kPa", source="/cmd",
                        fields=("p0", "p1"), kind="command"),
        "/js/position": Channel(t, rng.normal(size=(t.size, 2)), unit="rad", source="/js", fields=("j1", "j2")),
        "/js/velocity": Channel(t[:20], rng.normal(size=(20, 2)), unit="rad/s", source="/js", fields=("j1", "j2")),
        "/ft": Channel(ts, rng.normal(size=(ts.size, 6)), unit="N, N m", source="/ft",
                       fields=("fx", "fy", "fz", "tx", "ty", "tz")),
        "/f32": Channel(ts, rng.normal(size=(ts.size, 2)).astype(np.float32), unit="V", source="/f32",
                        fields=("u", "v")),
        "/json": Channel(ts, rng.normal(size=(ts.size, 2)), unit="", source="/json", fields=("a", "b.c")),
        "/empty": Channel(np.zeros(0, np.int64), np.zeros((0, 2)), unit="V", source="/empty", fields=("x", "y")),
    }
    gaps = (Gap("/cmd", int(ts[3]), int(ts[6]), 2, "dropped"),)
    return Recording(chans, gaps, {"tf_parents": {"/tf/base": "world", "/tf/tip": "seg3"},
                                   "frame_ids": {"/mocap/rigid": "optitrack"}})


LAYOUT = {"/js/position": "JointState", "/js/velocity": "JointState", "/ft": "WrenchStamped",
          "/f32": "Float32MultiArray", "/json": "json"}


def test_write_round_trip_exact(tmp_path):
    rng = np.random.default_rng(3)
    rec = full_recording(rng)
    path = write_mcap(rec, tmp_path / "rt.mcap", layout=LAYOUT)
    back = read_mcap(path)
    assert set(back.channels) == set(rec.channels)
    for name, ch in rec.channels.items():
        got = back[name]
        np.testing.assert_array_equal(got.t_ns, ch.t_ns, err_msg=name)
        np.testing.assert_array_equal(got.values, ch.values, err_msg=name)  # NaN positions equal too
        assert (got.unit, got.kind, got.fields, got.source) == (ch.unit, ch.kind, ch.fields, ch.source), name
    assert back.metadata["tf_parents"] == {"/tf/base": "world", "/tf/tip": "seg3"}
    assert back.metadata["frame_ids"]["/mocap/rigid"] == "optitrack"
    assert Gap("/cmd", rec.gaps[0].start_ns, rec.gaps[0].end_ns, 2, "dropped") in back.gaps
    nan_gaps = {(g.channel, g.start_ns, g.end_ns, g.n_missing) for g in back.gaps if g.reason == "nan"}
    t = rec["/tf/base"].t_ns
    ts = rec["/sensors/kiri"].t_ns
    assert nan_gaps == {("/tf/base", int(t[10]), int(t[10]), 1), ("/sensors/kiri", int(ts[5]), int(ts[7]), 3)}


def test_written_file_decodes_with_official_reader(tmp_path):
    """The bytes softarm writes are what mcap_ros2 decodes: message types, stamps, values, TF grouping."""
    rng = np.random.default_rng(4)
    rec = full_recording(rng)
    path = write_mcap(rec, tmp_path / "w.mcap", layout=LAYOUT)
    msgs = decode_official(path)
    by_topic: dict[str, list] = {}
    for topic, log, m in msgs:
        by_topic.setdefault(topic, []).append((log, m))
    # TF: one message per stamp holding every child sampled at that stamp
    tf = by_topic["/tf"]
    assert len(tf) == rec["/tf/base"].n_samples
    assert [len(m.transforms) for _, m in tf][:4] == [2, 1, 2, 1]
    got = np.array([tf_of(tr) for _, m in tf for tr in m.transforms if tr.child_frame_id == "tip"])
    np.testing.assert_array_equal(got, rec["/tf/tip"].values)
    assert {tr.header.frame_id for _, m in tf for tr in m.transforms if tr.child_frame_id == "tip"} == {"seg3"}
    assert [to_ns(m.transforms[0].header.stamp) for _, m in tf] == rec["/tf/base"].t_ns.tolist()
    # PoseStamped / Float64MultiArray (labels) / WrenchStamped / JointState / JSON
    pose = np.array([pose_of(m.pose) for _, m in by_topic["/mocap/rigid"]])
    np.testing.assert_array_equal(pose, rec["/mocap/rigid"].values)
    kiri = by_topic["/sensors/kiri"]
    assert kiri[0][1].layout.dim[0].label == "r0,r1,r2"
    np.testing.assert_array_equal(np.array([m.data for _, m in kiri]), rec["/sensors/kiri"].values)
    assert [log for log, _ in kiri] == rec["/sensors/kiri"].t_ns.tolist()
    js = by_topic["/js"]
    assert js[0][1].name == ["j1", "j2"] and len(js) == 60
    assert sum(1 for _, m in js if m.velocity) == 20
    j = by_topic["/json"]
    first = j[0][1]
    assert set(first) == {"a", "b.c"} and first["a"] == rec["/json"].values[0, 0]
    assert "/empty" not in by_topic  # declared, no messages


def test_official_writer_mixed_ros2_and_json(tmp_path):
    """A file written with mcap's base Writer (CDR from mcap_ros2's encoder plus a JSON channel)."""
    from mcap_ros2._dynamic import serialize_dynamic

    text = ros2_schemas.schema_text("std_msgs/msg/Float64MultiArray")
    enc = serialize_dynamic("std_msgs/msg/Float64MultiArray", text)["std_msgs/msg/Float64MultiArray"]
    path = tmp_path / "mixed.mcap"
    rng = np.random.default_rng(5)
    vals = rng.normal(size=(20, 2))
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema("std_msgs/msg/Float64MultiArray", "ros2msg", text.encode())
        c1 = w.register_channel("/arr", "cdr", sid)
        jid = w.register_schema("Sample", "jsonschema", json.dumps({"type": "object"}).encode())
        c2 = w.register_channel("/j", "json", jid)
        for i in range(20):
            t = T0 + i * 5_000_000
            w.add_message(c1, log_time=t, publish_time=t,
                          data=enc({"layout": {"dim": [], "data_offset": 0}, "data": vals[i].tolist()}))
            obj = {"p": vals[i, 0], "nested": {"q": vals[i, 1], "s": "txt"}, "flag": i % 2 == 0, "none": None}
            w.add_message(c2, log_time=t + 1, publish_time=t + 1, data=json.dumps(obj).encode())
        w.finish()
    rec = read_mcap(path)
    ts = T0 + np.arange(20) * 5_000_000
    np.testing.assert_array_equal(rec["/arr"].values, vals)
    assert rec["/arr"].fields == ("c0", "c1")
    j = rec["/j"]
    assert j.fields == ("p", "nested.q", "flag", "none")
    np.testing.assert_array_equal(j.t_ns, ts + 1)
    np.testing.assert_array_equal(j.values[:, :2], vals)
    np.testing.assert_array_equal(j.values[:, 2], (np.arange(20) % 2 == 0).astype(float))
    assert np.isnan(j.values[:, 3]).all()
    assert rec.metadata["text"]["/j"]["values"][0] == {"nested.s": "txt"}


def test_write_never_clobbers_and_leaves_nothing_on_failure(tmp_path):
    rng = np.random.default_rng(6)
    rec = full_recording(rng)
    path = write_mcap(rec, tmp_path / "a.mcap")
    with pytest.raises(OutputExistsError, match="exists"):
        write_mcap(rec, path)
    write_mcap(rec, path, force=True)
    bad = Recording({"/p": Channel([1, 2], np.zeros((2, 3)), kind="pose")})
    with pytest.raises(DataError, match="needs 7"):
        write_mcap(bad, tmp_path / "b.mcap")
    with pytest.raises(DataError, match="does not have"):
        write_mcap(rec, tmp_path / "c.mcap", layout={"/nope": "json"})
    with pytest.raises(ParameterError, match="not one of"):
        write_mcap(rec, tmp_path / "d.mcap", layout={"/cmd": "Protobuf"})
    neg = Recording({"/x": Channel([-5, 3], np.zeros((2, 1)))})
    with pytest.raises(DataError, match="non-negative"):
        write_mcap(neg, tmp_path / "e.mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap"]


def test_streaming_writer_appends_and_discards_on_error(tmp_path):
    rng = np.random.default_rng(8)
    v = rng.normal(size=(30, 2))
    t = T0 + np.arange(30) * 1_000_000
    with McapRecordingWriter(tmp_path / "s.mcap") as w:
        w.write_samples("/q", t[:10], v[:10], fields=("q0", "q1"), unit="rad")
        w.write_samples("/q", t[10:], v[10:], fields=("q0", "q1"), unit="rad")
        w.write_transforms("/tf", {"tip": Channel(t, random_pose(rng, 30), kind="pose")}, parents={"tip": "base"})
    rec = read_mcap(tmp_path / "s.mcap")
    np.testing.assert_array_equal(rec["/q"].values, v)
    assert rec["/q"].unit == "rad" and rec.metadata["tf_parents"]["/tf/tip"] == "base"
    with pytest.raises(RuntimeError, match="boom"), McapRecordingWriter(tmp_path / "x.mcap") as w:
        w.write_samples("/q", t, v)
        raise RuntimeError("boom")
    assert not (tmp_path / "x.mcap").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]


# ----------------------------------------------------------------------------------- reading details
def pose_msg(t_ns: int, x: float) -> dict:
    return {"header": {"stamp": stamp(t_ns), "frame_id": "w"},
            "pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": {"w": 1.0}}}


def test_stamps_header_or_log(tmp_path):
    msgs = [("/p", "geometry_msgs/msg/PoseStamped", pose_msg(T0 + i * 10 - 3, float(i)), T0 + i * 10)
            for i in range(5)]
    msgs += [("/a", "std_msgs/msg/Float64MultiArray", {"layout": {"dim": [], "data_offset": 0}, "data": [1.0]},
              T0 + 7)]
    path = write_official(tmp_path / "s.mcap", msgs)
    hdr = read_mcap(path)
    log = read_mcap(path, stamps="log")
    assert hdr["/p"].t_ns.tolist() == [T0 + i * 10 - 3 for i in range(5)]
    assert log["/p"].t_ns.tolist() == [T0 + i * 10 for i in range(5)]
    assert hdr["/a"].t_ns.tolist() == log["/a"].t_ns.tolist() == [T0 + 7]  # no header: log time
    with pytest.raises(ParameterError, match="stamps"):
        read_mcap(path, stamps="publish")


def test_nan_inf_duplicates_and_unsorted_stamps(tmp_path):
    xs = [0.0, math.nan, math.inf, 3.0, -math.inf, 5.0, 6.0]
    order = [0, 1, 2, 3, 4, 6, 5]  # header stamps of the last two swapped
    msgs = [("/p", "geometry_msgs/msg/PoseStamped", pose_msg(T0 + order[i] * 10, xs[i]), T0 + i * 10)
            for i in range(7)]
    msgs.append(("/p", "geometry_msgs/msg/PoseStamped", pose_msg(T0 + 30, 9.0), T0 + 80))  # duplicate stamp
    path = write_official(tmp_path / "n.mcap", msgs)
    with pytest.warns(RecordingReadWarning) as record:
        rec = read_mcap(path)
    text = " ".join(str(w.message) for w in record)
    assert "went back in time" in text and "repeat an earlier stamp" in text
    ch = rec["/p"]
    assert ch.t_ns.tolist() == [T0 + k * 10 for k in (0, 1, 2, 3, 3, 4, 5, 6)]
    x = ch.column("x")
    np.testing.assert_array_equal(x, [0.0, np.nan, np.nan, 3.0, 9.0, np.nan, 6.0, 5.0])
    gaps = {(g.start_ns, g.end_ns, g.n_missing, g.reason) for g in rec.gaps_of("/p")}
    assert gaps == {(T0 + 10, T0 + 20, 2, "nan"), (T0 + 40, T0 + 40, 1, "nan"), (T0 + 30, T0 + 30, 1,
                                                                                    "duplicate stamp")}
    assert rec.metadata["warnings"]


def test_unknown_encoding_and_missing_schema_are_skipped(tmp_path):
    text = ros2_schemas.schema_text("std_msgs/msg/Float64")
    path = tmp_path / "u.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("std_msgs/msg/Float64", "ros2msg", text.encode())
        good = w.register_channel("/good", "cdr", sid)
        proto = w.register_channel("/proto", "protobuf", 0)
        noschema = w.register_channel("/noschema", "cdr", 0)
        badsid = w.register_schema("pkg/msg/Broken", "ros2msg", b"this is not a msg definition ###")
        broken = w.register_channel("/broken", "cdr", badsid)
        for i in range(4):
            w.add_message(good, log_time=i, publish_time=i, data=b"\x00\x01\x00\x00" + struct.pack("<d", i * 1.5))
            for cid in (proto, noschema, broken):
                w.add_message(cid, log_time=i, publish_time=i, data=b"\x00\x01\x00\x00\x01\x02\x03\x04")
        w.finish()
    with pytest.warns(RecordingReadWarning) as record:
        rec = read_mcap(path)
    text = " ".join(str(w.message) for w in record)
    assert "'/proto'" in text and "protobuf" in text and "'/noschema'" in text and "no schema" in text
    assert "'/broken'" in text
    np.testing.assert_array_equal(rec["/good"].values[:, 0], [0.0, 1.5, 3.0, 4.5])
    skipped = rec.metadata["skipped_topics"]
    assert set(skipped) == {"/proto", "/noschema", "/broken"}
    assert all(s["messages"] == 4 for s in skipped.values())
    assert rec.metadata["message_count"] == 16
    with pytest.raises(FileFormatError, match="protobuf"):
        read_mcap(path, on_error="raise")


def test_generic_types_become_numeric_channels_and_text(tmp_path):
    custom = "int32 count\nfloat64[] data\nstring label\nbool ok\n"
    path = tmp_path / "g.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s1 = w.register_msgdef("my_pkg/msg/Custom", custom)
        s2 = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(3):
            w.write_message("/c", s1, {"count": i, "data": [0.5 * i, 1.0], "label": f"L{i}", "ok": i == 1},
                            log_time=100 + i)
            w.write_message("/s", s2, {"data": f"hello {i}"}, log_time=200 + i)
        w.finish()
    rec = read_mcap(path)
    c = rec["/c"]
    assert c.fields == ("count", "data.0", "data.1", "ok")
    np.testing.assert_array_equal(c.values, [[0, 0, 1, 0], [1, 0.5, 1, 1], [2, 1.0, 1, 0]])
    assert "/s" not in rec
    assert [r["data"] for r in rec.metadata["text"]["/s"]["values"]] == ["hello 0", "hello 1", "hello 2"]
    assert rec.metadata["text"]["/c"]["t_ns"] == [100, 101, 102]
    assert rec.metadata["topics"]["/s"]["decoded"] == 3


@pytest.mark.parametrize("head, what", [
    (b"SQLite format 3\x00" + b"\x00" * 90, "SQLite database"),
    (b"t,x,y\n0.0,1.0,2.0\n", "CSV"),
    (b'{"a": 1}\n', "JSON"),
    (b"", "empty file"),
    (b"#ROSBAG V2.0\n" + b"\x00" * 20, "ROS 1 bag"),
    (bytes(range(200, 256)) * 3, "binary data starting c8 c9"),
    (b"\x89MCAP1\r\n" + b"\x00" * 20, "unsupported format version"),
])
def test_not_an_mcap_file_is_named(tmp_path, head, what):
    p = tmp_path / "thing.mcap"
    p.write_bytes(head)
    with pytest.raises(FileFormatError, match=rf"thing\.mcap is not an MCAP file: .*{what}"):
        read_mcap(p)


def test_missing_path_and_folder(tmp_path):
    with pytest.raises(FileFormatError, match="does not exist"):
        read_mcap(tmp_path / "none.mcap")
    with pytest.raises(FileFormatError, match="is a folder"):
        read_mcap(tmp_path)


def test_topics_filter_and_summary(tmp_path):
    msgs = []
    rates = {"/fast": 100.0, "/slow": 10.0}
    for topic, rate in rates.items():
        n = int(2 * rate)
        for i in range(n):
            if topic == "/fast" and 50 <= i < 60:
                continue  # a 0.11 s hole
            t = T0 + int(round(i * 1e9 / rate))
            msgs.append((topic, "std_msgs/msg/Float64MultiArray",
                         {"layout": {"dim": [], "data_offset": 0}, "data": [float(i)]}, t))
    msgs.sort(key=lambda m: m[3])
    path = write_official(tmp_path / "f.mcap", msgs)
    rec = read_mcap(path, topics=["/slow"])
    assert rec.names == ["/slow"]
    assert rec.metadata["topics"]["/fast"]["messages"] == 190  # counted, not decoded
    with pytest.raises(DataError, match="not in the recording"):
        read_mcap(path, topics=["/missing"])
    info = {i.topic: i for i in mcap_summary(path)}
    fast, slow = info["/fast"], info["/slow"]
    assert (fast.count, slow.count) == (190, 20)
    assert fast.message_type == "std_msgs/msg/Float64MultiArray" and fast.encoding == "cdr"
    # closed forms from the generated stamps: spans, mean rates and the largest hole
    assert slow.duration_s == pytest.approx(1.9, abs=1e-9)  # 1e-9 s: stamps rounded to whole ns
    assert fast.duration_s == pytest.approx(1.99, abs=1e-9)
    assert fast.rate_hz == pytest.approx(189 / 1.99, rel=1e-9)
    assert fast.largest_gap_s == pytest.approx(0.11, abs=1e-9)
    assert slow.largest_gap_s == pytest.approx(0.1, abs=1e-9)
    assert fast.first_stamp_ns == T0 and slow.last_stamp_ns == T0 + 1_900_000_000


def test_json_decoder_factory_with_plain_reader(tmp_path):
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    cid = w.register_channel("/j", "json", 0)
    w.add_message(cid, log_time=1, publish_time=1, data=b'{"x": 2.5}')
    w.finish()
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[JsonDecoderFactory()])
    assert [m.decoded_message for m in reader.iter_decoded_messages()] == [{"x": 2.5}]
    assert JsonDecoderFactory().decoder_for("cdr", None) is None


# ----------------------------------------------------------------------------------- rosbag2 SQLite
def make_db3(path: Path, rows: list[tuple[str, str, int, bytes]], compress: bool = False) -> None:
    """A rosbag2 SQLite file (the tables rosbag2 creates) holding ``(topic, type, t_ns, cdr)``."""
    import sqlite3

    import zstandard

    con = sqlite3.connect(path)
    con.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
                "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL)")
    con.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, "
                "timestamp INTEGER NOT NULL, data BLOB NOT NULL)")
    ids: dict[str, int] = {}
    for topic, typ, _, _ in rows:
        if topic not in ids:
            ids[topic] = 10 - len(ids)  # ids in reverse order of appearance, as real bags may have
            con.execute("INSERT INTO topics VALUES (?, ?, ?, 'cdr', '')", (ids[topic], topic, typ))
    for topic, _, t, data in rows:
        blob = zstandard.ZstdCompressor().compress(data) if compress else data
        con.execute("INSERT INTO messages(topic_id, timestamp, data) VALUES (?, ?, ?)", (ids[topic], t, blob))
    con.commit()
    con.close()


def test_db3_known_types_use_builtin_definitions(tmp_path):
    from sensing.io.db3 import read_db3, read_rosbag2

    rng = np.random.default_rng(9)
    rec = full_recording(rng)
    mcap_path = write_mcap(rec, tmp_path / "src.mcap", layout=LAYOUT)
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        schemas = {c.id: reader.get_summary().schemas[c.schema_id].name
                   for c in reader.get_summary().channels.values()}
        raw = [(c.topic, schemas[c.id], m.log_time, m.data) for _s, c, m in reader.iter_messages()
               if c.message_encoding == "cdr"]
    raw += [("/other", "vendor_msgs/msg/Secret", T0 + i, b"\x00\x01\x00\x00" + bytes(8)) for i in range(3)]
    make_db3(tmp_path / "bag.db3", raw)
    want = read_mcap(mcap_path)
    with pytest.warns(RecordingReadWarning, match="'/other'.*unknown message type"):
        got = read_db3(tmp_path / "bag.db3")
    for name in want.names:
        if name in ("/json", "/empty"):
            continue  # JSON is not a rosbag2 serialization; the empty channel has no messages
        np.testing.assert_array_equal(got[name].t_ns, want[name].t_ns, err_msg=name)
        np.testing.assert_array_equal(got[name].values, want[name].values, err_msg=name)
        assert got[name].fields == want[name].fields
    assert got.metadata["skipped_topics"]["/other"]["messages"] == 3
    assert got.metadata["tf_parents"] == {"/tf/base": "world", "/tf/tip": "seg3"}

    # a bag folder split in two files, message-compressed, with a metadata.yaml that lists them
    folder = tmp_path / "bag"
    folder.mkdir()
    half = len(raw) // 2
    make_db3(folder / "bag_0.db3", raw[:half], compress=True)
    make_db3(folder / "bag_1.db3", raw[half:], compress=True)
    counts: dict[str, int] = {}
    for topic, *_ in raw:
        counts[topic] = counts.get(topic, 0) + 1
    counts["/tf"] += 1  # a wrong count is reported
    topics_yaml = "".join(f"    - topic_metadata:\n        name: {t}\n        type: x/msg/Y\n"
                          f"        serialization_format: cdr\n      message_count: {n}\n" for t, n in counts.items())
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: sqlite3\n"
        "  relative_file_paths:\n    - bag_0.db3\n    - bag_1.db3\n"
        f"  message_count: {len(raw)}\n  topics_with_message_count:\n{topics_yaml}"
        "  compression_format: zstd\n  compression_mode: MESSAGE\n")
    with pytest.warns(RecordingReadWarning) as caught:
        merged = read_rosbag2(folder)
    assert any("lists" in str(w.message) and "'/tf'" in str(w.message) for w in caught)
    for name in got.names:
        np.testing.assert_array_equal(merged[name].values, got[name].values, err_msg=name)
    assert len(merged.metadata["files"]) == 2


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_round_trip(tmp_path, compression):
    rng = np.random.default_rng(10)
    rec = full_recording(rng)
    back = read_mcap(write_mcap(rec, tmp_path / "c.mcap", layout=LAYOUT, compression=compression))
    for name, ch in rec.channels.items():
        np.testing.assert_array_equal(back[name].values, ch.values, err_msg=name)
    with pytest.raises(ParameterError, match="compression"):
        write_mcap(rec, tmp_path / "d.mcap", compression="gzip")


def test_zstd_chunks_without_content_size(tmp_path):
    """Some writers omit the zstd frame content size; such chunks decompress through a stream."""
    import zstandard

    from sensing.io.mcap_io.read import McapPass

    raw = bytes(range(256)) * 40
    frame = zstandard.ZstdCompressor(write_content_size=False).compress(raw)
    assert zstandard.frame_content_size(frame) == -1
    assert McapPass._zstd(memoryview(frame), len(raw)) == raw

"""Real rosbag2 bags (MCAP and SQLite, from the rosbag2 test resources) read completely.

Expected topics, types and message counts come from each bag's ``metadata.yaml``, parsed here with
regular expressions (independently of the reader), or from the mcap library's own summary
statistics for bags without one.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from sensing.io import ros2_schemas
from sensing.io.db3 import read_db3, read_rosbag2
from sensing.io.mcap_io import RecordingReadWarning, mcap_summary, read_mcap

FOLDERS = ["mcap/talker", "mcap/wbag", "mcap/convert_b", "mcap/cdr_test",
           "mcap/bag_with_topics_and_service_events", "sqlite3/talker", "sqlite3/cdr_test"]


@pytest.fixture(scope="module")
def bags(realdata) -> Path:
    root = realdata / "fmt-rosbag2-mcap-db3"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    return root


def yaml_topics(folder: Path) -> dict[str, tuple[str, int]]:
    """topic -> (type, message_count) as metadata.yaml states them (regex parse)."""
    text = (folder / "metadata.yaml").read_text()
    section = text.split("topics_with_message_count:", 1)[1]
    section = re.split(r"^\s{2}[a-z_]+:\s", section, maxsplit=1, flags=re.MULTILINE)[0]
    items = re.split(r"^\s*- (?=topic_metadata:|message_count:)", section, flags=re.MULTILINE)[1:]
    out = {}
    for item in items:
        name = re.search(r"^\s+name:\s*(\S+)\s*$", item, re.MULTILINE).group(1)
        typ = re.search(r"^\s+type:\s*(\S+)\s*$", item, re.MULTILINE).group(1)
        count = int(re.search(r"^\s*message_count:\s*(\d+)\s*$", item, re.MULTILINE).group(1))
        out[name] = (typ, count)
    return out


def read_quietly(fn, path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = fn(path)
    return rec, [str(w.message) for w in caught if issubclass(w.category, RecordingReadWarning)]


@pytest.mark.parametrize("folder", FOLDERS)
def test_bag_folders_read_completely(bags, folder):
    path = bags / folder
    stated = yaml_topics(path)
    assert stated, "metadata.yaml parse found no topics"
    rec, caught = read_quietly(read_rosbag2, path)
    assert caught == []
    topics = rec.metadata["topics"]
    assert {t: (i["type"], i["messages"]) for t, i in topics.items()} == stated
    # every message decoded (nothing skipped or failed), and the total matches
    assert all(i["decoded"] == i["messages"] and i["failed"] == 0 for i in topics.values())
    assert rec.metadata["skipped_topics"] == {}
    assert rec.metadata["message_count"] == sum(c for _, c in stated.values())
    summary = {i.topic: (i.message_type, i.count) for i in mcap_summary(path)}
    assert summary == stated


@pytest.mark.parametrize("name", ["only_topics.mcap", "only_services.mcap", "topics_and_services.mcap"])
def test_bags_without_metadata_match_mcap_statistics(bags, name):
    path = bags / "rosbag2_cpp_bags" / name
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    want = {c.topic: summary.statistics.channel_message_counts.get(cid, 0) for cid, c in summary.channels.items()}
    rec, caught = read_quietly(read_mcap, path)
    assert caught == []
    assert {t: i["messages"] for t, i in rec.metadata["topics"].items()} == want
    assert all(i["decoded"] == i["messages"] for i in rec.metadata["topics"].values())


def test_service_events_decode_to_consistent_sums(bags):
    """AddTwoInts service events: every response's sum equals its request's a + b."""
    rec = read_mcap(bags / "rosbag2_cpp_bags" / "only_services.mcap")
    ch = rec["/add_two_ints/_service_event"]
    seq, kind = ch.column("info.sequence_number"), ch.column("info.event_type")
    requests = {}
    sums = {}
    for i in range(ch.n_samples):
        if kind[i] in (0, 1):  # REQUEST_SENT / REQUEST_RECEIVED
            requests[seq[i]] = ch.column("request.0.a")[i] + ch.column("request.0.b")[i]
        else:
            sums[seq[i]] = ch.column("response.0.sum")[i]
    assert len(sums) == 6 and sums == {k: requests[k] for k in sums}


def test_db3_and_mcap_copies_of_a_bag_agree(bags):
    """The same cdr_test recording stored as SQLite and as MCAP gives identical channels."""
    a = read_rosbag2(bags / "sqlite3" / "cdr_test")
    b = read_rosbag2(bags / "mcap" / "cdr_test")
    assert a.names == b.names == ["/array_topic", "/test_topic"]
    for name in a.names:
        assert a[name].fields == b[name].fields
        np.testing.assert_array_equal(a[name].t_ns, b[name].t_ns)
        np.testing.assert_array_equal(a[name].values, b[name].values)
    # the text fields agree too, and the numbers match mcap_ros2's decoding of the MCAP copy
    assert a.metadata["text"]["/array_topic"]["values"] == b.metadata["text"]["/array_topic"]["values"]
    with open(bags / "mcap" / "cdr_test" / "cdr_test_0.mcap", "rb") as f:
        ref = [m.decoded_message for m in make_reader(f, decoder_factories=[DecoderFactory()])
               .iter_decoded_messages() if m.channel.topic == "/test_topic"]
    np.testing.assert_array_equal(b["/test_topic"].column("float64_value"), [m.float64_value for m in ref])
    np.testing.assert_array_equal(b["/test_topic"].column("int32_value"), [m.int32_value for m in ref])


def test_talker_text_and_log_match_the_official_decoder(bags):
    """Strings are listed, /rosout numbers become a channel; db3 (topic ids reordered) agrees."""
    path = bags / "mcap" / "talker" / "talker.mcap"
    with open(path, "rb") as f:
        ref = [(m.channel.topic, m.decoded_message) for m in make_reader(f, decoder_factories=[DecoderFactory()])
               .iter_decoded_messages()]
    rec = read_mcap(path)
    db = read_db3(bags / "sqlite3" / "talker" / "talker.db3")
    strings = [m.data for t, m in ref if t == "/topic"]
    assert strings == [f"Hello, world! {i}" for i in range(10)]
    for r in (rec, db):
        assert [row["data"] for row in r.metadata["text"]["/topic"]["values"]] == strings
        assert [row["msg"] for row in r.metadata["text"]["/rosout"]["values"]] == [
            m.msg for t, m in ref if t == "/rosout"]
        np.testing.assert_array_equal(r["/rosout"].column("level"), [m.level for t, m in ref if t == "/rosout"])
        # /rosout carries a stamp field: used as the channel's time
        np.testing.assert_array_equal(
            r["/rosout"].t_ns, [m.stamp.sec * 1_000_000_000 + m.stamp.nanosec for t, m in ref if t == "/rosout"])


def test_real_schemas_equal_the_built_in_definitions(bags):
    with open(bags / "mcap" / "talker" / "talker.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    texts = {s.name: s.data.decode() for s in summary.schemas.values()}
    assert ros2_schemas.definition_matches("rcl_interfaces/msg/Log", texts["rcl_interfaces/msg/Log"])
    assert ros2_schemas.definition_matches("std_msgs/msg/String", texts["std_msgs/msg/String"])


def test_split_bag_merges_files(bags):
    folder = bags / "mcap" / "wbag"
    files = sorted(folder.glob("wbag_*.mcap"))
    per_file = [read_mcap(f).metadata["topics"] for f in files]
    merged = read_rosbag2(folder)
    assert len(merged.metadata["files"]) == 5
    for topic, info in merged.metadata["topics"].items():
        assert info["messages"] == sum(t[topic]["messages"] for t in per_file)
    text = merged.metadata["text"]["AAA"]
    assert len(text["t_ns"]) + text["omitted"] == merged.metadata["topics"]["AAA"]["messages"]

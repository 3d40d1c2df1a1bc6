"""Topic summaries of ROS recordings: counts, rates, spans and largest gaps (log times; no decoding)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from sensing.io.mcap_io.read import TopicInfo, count_mcap, topic_info
from sensing.io.ros2_decode import RecordingReadWarning


def mcap_summary(path: str | Path) -> list[TopicInfo]:
    """Topics of a recording with counts, rates, spans and largest gaps (log times; no decoding).

    Parameters
    ----------
    path
        An ``.mcap`` file, a rosbag2 ``.db3`` file, or a rosbag2 bag folder.

    Returns
    -------
    list of TopicInfo
        One per topic, sorted by topic name (topics without messages included).  Damaged files
        are read as far as possible, with a :class:`RecordingReadWarning` saying what was lost.
    """
    path = Path(path)
    if path.is_dir() or path.suffix == ".db3":
        from sensing.io.db3 import rosbag2_summary

        return rosbag2_summary(path)
    sink = count_mcap(path)
    for msg in sink.problems:
        warnings.warn(msg, RecordingReadWarning, stacklevel=2)
    out = []
    for topic in sorted(sink.info):
        parts = sink.logs[topic]
        logs = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        out.append(topic_info(topic, *sink.info[topic], logs))
    return out

"""ROS 2 and JSON MCAP recordings: read into a :class:`~sensing.io.recording.Recording`, write from one.

Reading (:func:`read_mcap`)
---------------------------
One linear (non-seeking) pass over the file decodes every chunk; messages are decoded per chunk and
channel in vectorised batches and assembled once at the end.  Channel names follow one fixed
convention:

- ``tf2_msgs/msg/TFMessage``, ``geometry_msgs/msg/TransformStamped``: one channel per child frame,
  ``{topic}/{child_frame_id}``, kind ``pose``, fields ``x y z qx qy qz qw``, unit ``m``;
- ``geometry_msgs/msg/PoseStamped``: ``{topic}``, kind ``pose`` (same fields);
- ``geometry_msgs/msg/PoseArray``: ``{topic}/{i}`` per array index, kind ``pose``;
- ``std_msgs/msg/Float64MultiArray`` / ``Float32MultiArray``: ``{topic}``, kind ``continuous``,
  fields ``c0 .. ck`` or the layout's labels (one dimension labelled ``"a,b,c"``, or one
  size-1 dimension per value);
- ``std_msgs/msg/Float64`` / ``Float32``: ``{topic}``, field ``data``;
- ``sensor_msgs/msg/JointState``: ``{topic}/position``, ``/velocity``, ``/effort`` (non-empty
  arrays only), fields = joint names;
- ``geometry_msgs/msg/WrenchStamped``: ``{topic}``, fields ``fx fy fz tx ty tz``, unit ``N, N m``;
- JSON channels (``message_encoding="json"``): ``{topic}``, its numeric fields, nested keys joined
  with ``.``;
- any other ROS 2 type (decoded with its embedded schema): ``{topic}`` with its numeric fields
  flattened the same way; service events ``pkg/srv/Type_Event`` included.

Transform parents are in ``recording.metadata["tf_parents"][name]``, header frames of stamped types
in ``metadata["frame_ids"][name]``.  Timestamps are int64 ns: the header stamp where a message has
one (``stamps="header"``, the default; each transform's own header for TFMessage), else the MCAP
log time; ``stamps="log"`` uses log times throughout.  String fields are listed in
``metadata["text"][topic]``; every message is accounted for in ``metadata["topics"]`` (messages,
decoded, failed) and ``metadata["skipped_topics"]`` (topics that cannot be decoded, with why).

Damaged files: every message of every complete chunk is recovered (also chunks after a damaged
one, through the summary index or by scanning for chunk records), and from a cut or damaged chunk
every record before the damage: an uncompressed chunk record by record, a cut compressed one as
far as its decoder yields, checked against the chunk's message index where the file has it.  A
damaged compressed chunk, or a CRC mismatch that cannot be located, drops the whole chunk rather
than keep a wrong value.  What was lost (topics, message count and log time span, as far as the
file's index and statistics know them) or that nothing was lost (only the index or summary cut)
is said in a :class:`RecordingReadWarning` and in ``metadata["warnings"]``.  Only a file from which
nothing can be recovered raises :class:`~sysid.errors.FileFormatError`.  NaN and inf values become NaN and
are listed as :class:`~sensing.io.recording.Gap` (reason ``"nan"``); out-of-order stamps are sorted
and duplicated stamps reported (reason ``"duplicate stamp"``).

Writing (:func:`write_mcap`, :class:`McapRecordingWriter`)
-----------------------------------------------------------
Pose channels named ``{topic}/{child}`` whose source is a ``/tf``-like topic become one
``TFMessage`` per stamp on that topic; other pose channels ``PoseStamped``; everything else
``Float64MultiArray`` (field names in the layout's dimension label).  ``layout`` overrides per
channel: ``"TFMessage"``, ``"PoseStamped"``, ``"Float64MultiArray"``, ``"Float32MultiArray"``,
``"JointState"``, ``"WrenchStamped"``, ``"json"``.  Units, kinds, field names, sources, frames and
non-NaN gaps travel in an MCAP metadata record (``softarm.recording``), so a file written here
reads back to the same recording.  Chunks are closed at 1 s of log time or 1 MiB, whichever comes
first (``chunk_duration_s``, ``chunk_size``), so a file cut short loses about 1 s at most.
"""

from __future__ import annotations

from sensing.io.mcap_io.read import JsonDecoderFactory, TopicInfo, read_mcap
from sensing.io.mcap_io.summary import mcap_summary
from sensing.io.mcap_io.write import JSON_SCHEMA_NAME, LAYOUTS, McapRecordingWriter, write_mcap
from sensing.io.ros2_decode import METADATA_RECORD, POSE_FIELDS, WRENCH_FIELDS, RecordingReadWarning

__all__ = [
    "read_mcap",
    "write_mcap",
    "mcap_summary",
    "TopicInfo",
    "McapRecordingWriter",
    "JsonDecoderFactory",
    "RecordingReadWarning",
    "LAYOUTS",
    "POSE_FIELDS",
    "WRENCH_FIELDS",
    "METADATA_RECORD",
    "JSON_SCHEMA_NAME",
]

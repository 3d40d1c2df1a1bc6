"""ROS 2 message definitions (``.msg`` texts) of the types softarm reads and writes.

MCAP files carry their schemas, but rosbag2 SQLite (``.db3``) bags do not (or carry empty ones),
and writers must embed a complete schema.  This module holds the standard definitions of the types
softarm decodes natively, plus their dependencies, and assembles them in the ``ros2msg`` schema
format: the type's own text, then every dependency, each after a line of 80 ``=`` and a line
``MSG: pkg/Type``.

``builtin_interfaces/Time`` is spelled out (``int32 sec``, ``uint32 nanosec``): the fallback of the
``mcap_ros2`` library makes ``sec`` unsigned.

Type names are accepted as ``pkg/msg/Type`` or ``pkg/Type``; :func:`canonical_name` converts.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping

from sysid.errors import DataError

__all__ = [
    "MSG_DEFINITIONS",
    "KNOWN_TYPES",
    "SEPARATOR",
    "canonical_name",
    "short_name",
    "is_known",
    "dependencies",
    "schema_text",
    "field_lists",
    "definition_matches",
    "service_event_schema",
]

SEPARATOR = "=" * 80
"""Line between the sections of a concatenated ``ros2msg`` schema."""

PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string wstring".split()
)

MSG_DEFINITIONS: Mapping[str, str] = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/msg/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String": "string data\n",
    "std_msgs/msg/Float64": "float64 data\n",
    "std_msgs/msg/Float32": "float32 data\n",
    "std_msgs/msg/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/msg/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/msg/Float64MultiArray": "MultiArrayLayout layout\nfloat64[] data\n",
    "std_msgs/msg/Float32MultiArray": "MultiArrayLayout layout\nfloat32[] data\n",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "geometry_msgs/msg/PoseArray": "std_msgs/Header header\nPose[] poses\n",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "geometry_msgs/msg/Wrench": "Vector3 force\nVector3 torque\n",
    "geometry_msgs/msg/WrenchStamped": "std_msgs/Header header\nWrench wrench\n",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    ),
    "rcl_interfaces/msg/Log": (
        "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\n"
        "builtin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\n"
        "string function\nuint32 line\n"
    ),
    "service_msgs/msg/ServiceEventInfo": (
        "uint8 REQUEST_SENT = 0\nuint8 REQUEST_RECEIVED = 1\nuint8 RESPONSE_SENT = 2\n"
        "uint8 RESPONSE_RECEIVED = 3\nuint8 event_type\nbuiltin_interfaces/Time stamp\n"
        "char[16] client_gid\nint64 sequence_number\n"
    ),
}
"""``pkg/msg/Type`` -> the type's own ``.msg`` text (fields and constants, no dependencies)."""

KNOWN_TYPES = frozenset(MSG_DEFINITIONS)
"""Every type this module can give a complete schema for."""

_SECTION_SPLIT = re.compile(r"^\s*={3,}\s*$", re.MULTILINE)
_MSG_LINE = re.compile(r"^\s*MSG:\s*(\S+)\s*$", re.MULTILINE)


def canonical_name(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (``srv``/``action`` kept)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


def short_name(name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type``."""
    parts = name.strip().split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) >= 2 else name.strip()


def is_known(name: str) -> bool:
    """Whether :data:`MSG_DEFINITIONS` holds ``name`` (either spelling)."""
    return canonical_name(name) in MSG_DEFINITIONS


def _field_lines(text: str) -> Iterator[tuple[str, str, bool]]:
    """(type token, name token, is_constant) of every field or constant line of one section."""
    for raw in text.splitlines():
        line = raw.replace("\t", " ").strip()
        if not line or line.startswith("#") or line.startswith("MSG:"):
            continue
        tokens = line.split()
        if len(tokens) < 2:
            continue
        type_tok, rest = tokens[0], line[len(tokens[0]):].strip()
        name_part = re.split(r"[\s=]", rest, maxsplit=1)[0]
        after = rest[len(name_part):].lstrip()
        is_const = after.startswith("=")
        yield type_tok, name_part, is_const


def _resolve(type_tok: str, package: str) -> tuple[str, str]:
    """Split ``Pose[<=3]`` -> (``geometry_msgs/msg/Pose``, ``[<=3]``); primitives stay bare."""
    m = re.match(r"^([^\[]+)(\[.*\])?$", type_tok)
    base, suffix = (m.group(1), m.group(2) or "") if m else (type_tok, "")
    if "<=" in base:  # bounded string: string<=22
        base = base.split("<=")[0]
    if base in PRIMITIVES:
        return base, suffix
    if base == "Header":
        return "std_msgs/msg/Header", suffix
    if "/" in base:
        return canonical_name(base), suffix
    return f"{package}/msg/{base}", suffix


def dependencies(name: str) -> list[str]:
    """Every type ``name`` depends on (transitively), depth-first, each once, itself excluded.

    Raises
    ------
    DataError
        If ``name`` or a dependency is not in :data:`MSG_DEFINITIONS`.
    """
    root = canonical_name(name)
    order: list[str] = []

    def visit(t: str) -> None:
        text = MSG_DEFINITIONS.get(t)
        if text is None:
            raise DataError(
                f"no built-in definition of ROS 2 type {t!r}; known types: {', '.join(sorted(KNOWN_TYPES))}"
            )
        pkg = t.split("/")[0]
        for type_tok, _name, is_const in _field_lines(text):
            if is_const:
                continue
            dep, _ = _resolve(type_tok, pkg)
            if dep in PRIMITIVES or dep == root or dep in order:
                continue
            order.append(dep)
            visit(dep)

    visit(root)
    return order


def schema_text(name: str) -> str:
    """The complete ``ros2msg`` schema of ``name``: its text, then every dependency.

    Parameters
    ----------
    name
        ``pkg/msg/Type`` or ``pkg/Type``; must be in :data:`KNOWN_TYPES`.

    Returns
    -------
    str
        Text for an MCAP Schema record with encoding ``ros2msg``.
    """
    root = canonical_name(name)
    if root not in MSG_DEFINITIONS:
        raise DataError(
            f"no built-in definition of ROS 2 type {name!r}; known types: {', '.join(sorted(KNOWN_TYPES))}"
        )
    parts = [MSG_DEFINITIONS[root].rstrip("\n") + "\n"]
    for dep in dependencies(root):
        parts.append(f"{SEPARATOR}\nMSG: {short_name(dep)}\n{MSG_DEFINITIONS[dep].rstrip(chr(10))}\n")
    return "".join(parts)


def field_lists(name: str, text: str) -> dict[str, list[tuple[str, str]]]:
    """Parse a concatenated schema into ``pkg/msg/Type -> [(field type, field name), ...]``.

    Comments, constants and default values are dropped; types are resolved to ``pkg/msg/Type``
    (array suffixes kept, bounded strings reduced to ``string``).
    """
    out: dict[str, list[tuple[str, str]]] = {}
    sections = _SECTION_SPLIT.split(text)
    current = canonical_name(name)
    for i, sec in enumerate(sections):
        m = _MSG_LINE.search(sec)
        if m:
            current = canonical_name(m.group(1))
        elif i > 0:
            continue  # a section without a MSG line cannot be attributed
        pkg = current.split("/")[0]
        fields = []
        for type_tok, fname, is_const in _field_lines(sec):
            if is_const:
                continue
            base, suffix = _resolve(type_tok, pkg)
            fields.append((base + suffix, fname))
        out.setdefault(current, fields)
    return out


def definition_matches(name: str, text: str) -> bool:
    """Whether a schema text found in a file defines ``name`` exactly as :data:`MSG_DEFINITIONS`.

    Every section present in ``text`` that belongs to ``name`` or one of its dependencies must list
    the same fields (types and names, in order).  Missing dependency sections are accepted
    (decoders fall back to the standard definitions).
    """
    root = canonical_name(name)
    if root not in MSG_DEFINITIONS:
        return False
    try:
        theirs = field_lists(root, text)
    except (ValueError, IndexError):
        return False
    if root not in theirs:
        return False
    for t in [root, *dependencies(root)]:
        if t not in theirs:
            continue
        mine = field_lists(t, MSG_DEFINITIONS[t])[t]
        if theirs[t] != mine:
            return False
    return True


def service_event_schema(name: str, srv_text: str) -> tuple[str, str]:
    """Message schema of a ROS 2 service event topic from the ``.srv`` text rosbag2 stores.

    rosbag2 records ``/<service>/_service_event`` topics with the schema name
    ``pkg/srv/Type_Event`` but the service's request/response text (``---`` between them).  The
    event message is ``service_msgs/ServiceEventInfo info``, ``Type_Request[<=1] request``,
    ``Type_Response[<=1] response``.

    Parameters
    ----------
    name
        ``pkg/srv/Type_Event``.
    srv_text
        The stored text: request fields, a ``---`` line, response fields, then optionally
        dependency sections.

    Returns
    -------
    type_name : str
        ``pkg/msg/TypeEvent``: the name to decode the schema under (ROS message names may not
        hold underscores, so ``_Event``/``_Request``/``_Response`` lose theirs).
    text : str
        A ``ros2msg`` schema of the event message that standard decoders accept.
    """
    parts = name.strip().split("/")
    if len(parts) != 3 or parts[1] != "srv" or not parts[2].endswith("_Event"):
        raise DataError(f"{name!r} is not a service event type (expected pkg/srv/Type_Event)")
    pkg, base = parts[0], parts[2][: -len("_Event")]
    sections = _SECTION_SPLIT.split(srv_text)
    main, deps = sections[0], sections[1:]
    halves = re.split(r"^\s*---\s*$", main, maxsplit=1, flags=re.MULTILINE)
    request = halves[0].strip("\n")
    response = halves[1].strip("\n") if len(halves) > 1 else ""
    out = [
        "service_msgs/ServiceEventInfo info\n"
        f"{pkg}/{base}Request[<=1] request\n"
        f"{pkg}/{base}Response[<=1] response\n",
        f"{SEPARATOR}\nMSG: service_msgs/ServiceEventInfo\n"
        + MSG_DEFINITIONS["service_msgs/msg/ServiceEventInfo"],
        f"{SEPARATOR}\nMSG: builtin_interfaces/Time\n" + MSG_DEFINITIONS["builtin_interfaces/msg/Time"],
        f"{SEPARATOR}\nMSG: {pkg}/{base}Request\n{request}\n",
        f"{SEPARATOR}\nMSG: {pkg}/{base}Response\n{response}\n",
    ]
    for sec in deps:
        if sec.strip():
            out.append(f"{SEPARATOR}\n{sec.strip(chr(10))}\n")
    return f"{pkg}/msg/{base}Event", "".join(out)

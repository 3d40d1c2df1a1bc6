"""rosbag2 bags: SQLite (``.db3``) files and bag folders (``metadata.yaml`` + split files).

A ``.db3`` file is read with the standard library's :mod:`sqlite3`.  It stores each topic's type
name but no usable schema (newer bags have a ``message_definitions`` table, often with
empty entries), so the known types are decoded from the definitions in
:mod:`sensing.io.ros2_schemas`; other types are decoded from the bag's own definitions where those
parse, and otherwise reported in ``metadata["skipped_topics"]`` with their message counts.

A bag folder is read file by file (``.db3`` through SQLite, ``.mcap`` through
:mod:`sensing.io.mcap_io`) in the order ``metadata.yaml`` lists them, and the splits are merged
into one :class:`~sensing.io.recording.Recording` with the same channel naming as
:func:`~sensing.io.mcap_io.read_mcap`.  rosbag2 file compression (``*.zstd`` files) and message
compression (``compression_mode: MESSAGE``) are undone on the fly.  Message counts stated in
``metadata.yaml`` are checked against what the files hold.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sensing.io import ros2_schemas
from sensing.io.mcap_io.read import TopicInfo, count_mcap, feed_mcap, feed_mcap_bytes, topic_info
from sensing.io.mcap_io.records import describe_head
from sensing.io.recording import Recording
from sensing.io.ros2_decode import (
    FAST_TEMPLATES,
    Assembler,
    Decoder,
    GenericDecoder,
    RecordingReadWarning,
    TemplateDecoder,
    ros2_generic_decoder,
)
from sysid.errors import FileFormatError
from sysid.fileio import sha256_file

__all__ = ["read_rosbag2", "read_db3", "rosbag2_summary", "bag_metadata"]

_SQLITE_MAGIC = b"SQLite format 3\x00"
_ROWS = 20000  # messages fetched per query batch


# ----------------------------------------------------------------------------------- metadata.yaml
def bag_metadata(folder: str | Path) -> dict[str, Any]:
    """The parts of a bag folder's ``metadata.yaml`` the reader uses.

    Returns
    -------
    dict
        ``files`` (relative paths in order), ``storage`` (``sqlite3``/``mcap``/``""``),
        ``compression_format``, ``compression_mode``, ``message_count`` (or None) and ``topics``
        (topic -> {``type``, ``message_count``}); empty values where the file is absent.
    """
    path = Path(folder) / "metadata.yaml"
    out: dict[str, Any] = {"files": [], "storage": "", "compression_format": "", "compression_mode": "",
                           "message_count": None, "topics": {}}
    if not path.is_file():
        return out
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()

    def scalar(key: str) -> str:
        m = re.search(rf"^\s*{key}:\s*(.*?)\s*$", text, re.MULTILINE)
        return m.group(1).strip("'\"") if m else ""

    out["storage"] = scalar("storage_identifier")
    out["compression_format"] = scalar("compression_format")
    out["compression_mode"] = scalar("compression_mode")
    for i, line in enumerate(lines):
        if re.match(r"^\s*relative_file_paths:\s*$", line):
            for item in lines[i + 1:]:
                m = re.match(r"^\s*-\s*(.+?)\s*$", item)
                if not m:
                    break
                out["files"].append(m.group(1).strip("'\""))
            break
    top = re.search(r"^  message_count:\s*(\d+)\s*$", text, re.MULTILINE)
    out["message_count"] = int(top.group(1)) if top else None
    # topics_with_message_count: a list of items, each with topic_metadata {name, type} and a count
    start = next((i for i, ln in enumerate(lines) if re.match(r"^\s*topics_with_message_count:", ln)), None)
    if start is not None:
        base = len(lines[start]) - len(lines[start].lstrip())
        items: list[list[str]] = []
        for ln in lines[start + 1:]:
            if ln.strip() and (len(ln) - len(ln.lstrip())) <= base and not ln.lstrip().startswith("-"):
                break
            if re.match(r"^\s*-\s", ln) and (len(ln) - len(ln.lstrip())) <= base + 4 and (
                    "topic_metadata" in ln or "message_count" in ln):
                items.append([])
            if items:
                items[-1].append(ln)
        for item in items:
            block = "\n".join(item)
            name = re.search(r"^\s*(?:-\s*)?name:\s*(.+?)\s*$", block, re.MULTILINE)
            typ = re.search(r"^\s*(?:-\s*)?type:\s*(.+?)\s*$", block, re.MULTILINE)
            cnt = re.search(r"^\s*(?:-\s*)?message_count:\s*(\d+)\s*$", block, re.MULTILINE)
            if name:
                out["topics"][name.group(1).strip("'\"")] = {
                    "type": typ.group(1).strip("'\"") if typ else "",
                    "message_count": int(cnt.group(1)) if cnt else None,
                }
    return out


# ----------------------------------------------------------------------------------- db3
def _connect(path: Path, data: bytes | None) -> sqlite3.Connection:
    if data is not None:
        con = sqlite3.connect(":memory:")
        con.deserialize(data)
        return con
    return sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)


def _check_sqlite(path: Path, head: bytes) -> None:
    if not head.startswith(_SQLITE_MAGIC):
        raise FileFormatError(
            f"{path} is not a rosbag2 SQLite bag: it looks like {describe_head(head)}; a .db3 file "
            "starts with 'SQLite format 3'"
        )


def _definitions(con: sqlite3.Connection) -> dict[str, tuple[str, str]]:
    """Type -> (encoding, text) from the bag's ``message_definitions`` table, if it has one."""
    try:
        rows = con.execute("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
        return {str(t): (str(e), str(d)) for t, e, d in rows}
    except sqlite3.DatabaseError:
        return {}


def _db3_decoder(topic: str, type_name: str, fmt: str, defs: dict[str, tuple[str, str]],
                 asm: Assembler) -> Decoder | None:
    canon = ros2_schemas.canonical_name(type_name)
    asm.topic(topic, type_name, fmt)
    if fmt != "cdr":
        asm.skip(topic, type_name, fmt, f"serialization format {fmt!r} is not supported (softarm reads 'cdr')")
        return None
    if canon in FAST_TEMPLATES:
        return TemplateDecoder(topic, canon, asm, FAST_TEMPLATES[canon])
    if canon in ros2_schemas.KNOWN_TYPES:
        return GenericDecoder(topic, canon, asm, ros2_generic_decoder(canon, ros2_schemas.schema_text(canon)))
    enc, text = defs.get(type_name, defs.get(canon, ("", "")))
    if enc != "ros2msg" or not text.strip():
        asm.skip(topic, type_name, fmt, "unknown message type: no built-in definition and none stored in "
                 "the bag; convert the bag to MCAP (which embeds schemas) to decode it")
        return None
    name = canon
    parts = canon.split("/")
    try:
        if len(parts) == 3 and parts[1] == "srv" and parts[2].endswith("_Event"):
            name, text = ros2_schemas.service_event_schema(canon, text)
        fn = ros2_generic_decoder(name, text)
    except Exception as err:  # noqa: BLE001 - DataError from either step; keep the reason
        asm.skip(topic, type_name, fmt, f"the definition stored in the bag does not parse ({err})")
        return None
    asm.topics[topic]["definition"] = "from the bag's message_definitions table"
    return GenericDecoder(topic, canon, asm, fn)


def _decompressor(compression: str) -> Any:
    if compression != "zstd":
        return None
    import zstandard

    return zstandard.ZstdDecompressor()


def _feed_db3(path: Path, asm: Assembler, *, data: bytes | None = None,
              message_compression: str = "") -> dict[str, Any]:
    """Decode one ``.db3`` file (or its decompressed bytes) into ``asm``."""
    if data is None:
        if not path.is_file():
            raise FileFormatError(f"{path} does not exist; check the path")
        with open(path, "rb") as fh:
            head = fh.read(64)
    else:
        head = data[:64]
    _check_sqlite(path, head)
    dctx = _decompressor(message_compression)
    try:
        con = _connect(path, data)
    except sqlite3.Error as err:
        raise FileFormatError(f"{path}: SQLite cannot open it ({err}); check the file") from err
    read = 0
    try:
        try:
            topics = con.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
        except sqlite3.DatabaseError as err:
            raise FileFormatError(f"{path}: no rosbag2 'topics' table ({err}); is this a rosbag2 bag?") from err
        defs = _definitions(con)
        decoders: dict[int, Decoder | None] = {}
        names: dict[int, str] = {}
        for tid, name, type_name, fmt in topics:
            names[int(tid)] = str(name)
            if not asm.selected(str(name)):
                asm.topic(str(name), str(type_name), str(fmt))
                decoders[int(tid)] = None
                continue
            decoders[int(tid)] = _db3_decoder(str(name), str(type_name), str(fmt), defs, asm)
        unknown = 0
        try:
            cur = con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id")
            while True:
                rows = cur.fetchmany(_ROWS)
                if not rows:
                    break
                read += len(rows)
                by_topic: dict[int, list[tuple[int, bytes]]] = {}
                for tid, ts, blob in rows:
                    by_topic.setdefault(int(tid), []).append((int(ts), blob))
                for tid, items in by_topic.items():
                    if tid not in names:
                        unknown += len(items)
                        continue
                    asm.count(names[tid], len(items))
                    dec = decoders[tid]
                    if dec is None:
                        continue
                    blobs = [bytes(b) for _, b in items]
                    if dctx is not None:
                        blobs = [_unzstd(dctx, b) for b in blobs]
                    lens = np.fromiter((len(b) for b in blobs), np.int64, len(blobs))
                    starts = np.concatenate(([0], np.cumsum(lens)[:-1])).astype(np.int64)
                    buf = b"".join(blobs)
                    logs = np.fromiter((t for t, _ in items), np.int64, len(items))
                    dec.decode(buf, np.frombuffer(buf, np.uint8), starts, lens, logs)
        except sqlite3.DatabaseError as err:
            asm.problem(f"{path}: the messages table is damaged after {read} messages ({err}); the rest "
                        "are lost")
            if read == 0:
                raise FileFormatError(f"{path}: no message could be read ({err}); the bag is damaged") from err
        if unknown:
            asm.problem(f"{path}: {unknown} messages name topic ids that the topics table does not list; "
                        "they cannot be decoded")
    finally:
        con.close()
    return {"path": str(path), "sha256": sha256_file(path) if path.is_file() else "", "format": "db3",
            "messages": read}


def _unzstd(dctx: Any, blob: bytes) -> bytes:
    try:
        return dctx.decompress(blob)
    except Exception:  # noqa: BLE001 - a damaged message stays as is; its decoding then fails
        return blob


def read_db3(
    path: str | Path,
    *,
    stamps: Literal["header", "log"] = "header",
    topics: Iterable[str] | None = None,
    on_error: Literal["warn", "raise", "ignore"] = "warn",
) -> Recording:
    """Read one rosbag2 SQLite file (see :func:`read_rosbag2` for folders and the arguments)."""
    path = Path(path)
    asm = Assembler(stamps, on_error, topics)
    info = _feed_db3(path, asm)
    meta: dict[str, Any] = {"reader": "sensing.io.db3.read_db3", "format": "rosbag2-sqlite3",
                            "source": str(path), "sha256": info["sha256"], "files": [info]}
    return asm.finish(meta)


def _bag_files(folder: Path, meta: dict[str, Any]) -> list[Path]:
    if meta["files"]:
        files = [folder / f for f in meta["files"]]
        for f in files:
            alt = f.with_name(f.name + ".zstd")
            if not f.exists() and not alt.exists():
                raise FileFormatError(f"{folder}: metadata.yaml lists {f.name}, which is missing; copy the "
                                      "whole bag folder")
        return [f if f.exists() else f.with_name(f.name + ".zstd") for f in files]

    def key(p: Path) -> tuple[str, int]:
        m = re.search(r"_(\d+)\.(?:db3|mcap)(?:\.zstd)?$", p.name)
        return (p.name[: m.start()] if m else p.name, int(m.group(1)) if m else -1)

    files = [p for p in folder.iterdir() if re.search(r"\.(db3|mcap)(\.zstd)?$", p.name)]
    if not files:
        raise FileFormatError(f"{folder} holds no .db3 or .mcap files and no metadata.yaml; is it a rosbag2 bag?")
    return sorted(files, key=key)


def _feed_file(f: Path, asm: Assembler, message_compression: str) -> dict[str, Any]:
    name = f.name
    if name.endswith(".zstd"):
        import zstandard

        try:
            data = zstandard.ZstdDecompressor().stream_reader(f.read_bytes()).read()
        except zstandard.ZstdError as err:
            raise FileFormatError(f"{f}: the zstd file does not decompress ({err})") from err
        inner = Path(name[: -len(".zstd")])
        if inner.suffix == ".db3":
            info = _feed_db3(f, asm, data=data, message_compression=message_compression)
        else:
            info = feed_mcap_bytes(f, data, asm)
        info["sha256"] = sha256_file(f)
        return info
    if f.suffix == ".db3":
        return _feed_db3(f, asm, message_compression=message_compression)
    return feed_mcap(f, asm)


def read_rosbag2(
    path: str | Path,
    *,
    stamps: Literal["header", "log"] = "header",
    topics: Iterable[str] | None = None,
    on_error: Literal["warn", "raise", "ignore"] = "warn",
) -> Recording:
    """Read a rosbag2 bag: a folder (split files merged), a ``.db3`` file or an ``.mcap`` file.

    Parameters
    ----------
    path
        Bag folder (with or without ``metadata.yaml``), or one ``.db3`` / ``.mcap`` file.
    stamps, topics, on_error
        As in :func:`sensing.io.mcap_io.read_mcap`.

    Returns
    -------
    Recording
        All files' messages merged per channel (sorted by stamp); ``metadata["files"]`` lists each
        file with its checksum; ``metadata["bag"]`` holds what ``metadata.yaml`` states.

    Raises
    ------
    FileFormatError
        The path does not exist, a listed file is missing, or a file is not a bag file.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path} does not exist; check the path")
    asm = Assembler(stamps, on_error, topics)
    if path.is_dir():
        meta_yaml = bag_metadata(path)
        files = _bag_files(path, meta_yaml)
    else:
        meta_yaml = bag_metadata(path.parent)
        files = [path]
    compression = meta_yaml["compression_format"] if meta_yaml["compression_mode"].upper() == "MESSAGE" else ""
    infos = [_feed_file(f, asm, compression) for f in files]
    if path.is_dir():
        for topic, stated in meta_yaml["topics"].items():
            n = stated.get("message_count")
            got = asm.topics.get(topic, {}).get("messages", 0)
            if n is not None and got != n and asm.selected(topic):
                asm.problem(f"{path}: metadata.yaml lists {n} messages on {topic!r} but the files hold {got}")
    meta: dict[str, Any] = {"reader": "sensing.io.db3.read_rosbag2", "format": "rosbag2",
                            "source": str(path), "files": infos, "bag": meta_yaml}
    if len(infos) == 1:
        meta["sha256"] = infos[0].get("sha256", "")
    return asm.finish(meta)


# ----------------------------------------------------------------------------------- summary
def _db3_log_times(path: Path) -> dict[str, tuple[str, str, np.ndarray]]:
    with open(path, "rb") as fh:
        _check_sqlite(path, fh.read(64))
    con = _connect(path, None)
    try:
        topics = con.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
        out: dict[str, tuple[str, str, list[int]]] = {str(n): (str(t), str(f), []) for _, n, t, f in topics}
        names = {int(i): str(n) for i, n, _, _ in topics}
        for tid, ts in con.execute("SELECT topic_id, timestamp FROM messages"):
            name = names.get(int(tid))
            if name is not None:
                out[name][2].append(int(ts))
    except sqlite3.DatabaseError as err:
        raise FileFormatError(f"{path}: not a readable rosbag2 SQLite bag ({err})") from err
    finally:
        con.close()
    return {k: (t, f, np.asarray(v, dtype=np.int64)) for k, (t, f, v) in out.items()}


def rosbag2_summary(path: str | Path) -> list[TopicInfo]:
    """Per-topic counts, rates and gaps of a ``.db3`` file or a bag folder (log times)."""
    import warnings

    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path} does not exist; check the path")
    files = _bag_files(path, bag_metadata(path)) if path.is_dir() else [path]
    merged: dict[str, tuple[str, str, list[np.ndarray]]] = {}
    for f in files:
        if f.suffix == ".db3":
            for topic, (t, enc, logs) in _db3_log_times(f).items():
                merged.setdefault(topic, (t, enc, []))[2].append(logs)
        elif f.suffix == ".mcap":
            sink = count_mcap(f)
            for msg in sink.problems:
                warnings.warn(msg, RecordingReadWarning, stacklevel=2)
            for topic, (t, enc) in sink.info.items():
                merged.setdefault(topic, (t, enc, []))[2].extend(sink.logs[topic])
        else:
            raise FileFormatError(f"{f}: summaries of compressed bag files are not supported; decompress first")
    return [topic_info(topic, t, enc, np.concatenate(parts) if parts else np.zeros(0, np.int64))
            for topic, (t, enc, parts) in sorted(merged.items())]

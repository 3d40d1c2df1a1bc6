"""MCAP framing: opcodes, a bounded little-endian reader, schema and channel records, file sniffing.

What the reading pass (:mod:`sensing.io.mcap_io.read`) and its recovery
(:mod:`sensing.io.mcap_io.recovery`) share; nothing here decodes messages.
"""

from __future__ import annotations

import contextlib
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensing.io.ros2_decode import CorruptData
from sysid.errors import FileFormatError

MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes an MCAP file starts and ends with."""

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 0x07, 0x08
OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x0B, 0x0C, 0x0F
FOOTER_LEN = 1 + 8 + 20
"""Bytes of the footer record (opcode, length, summary start, summary offset start, CRC)."""


# errors third-party decompressors raise on damaged input
def decompress_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [ValueError, RuntimeError, OverflowError, MemoryError]
    with contextlib.suppress(ImportError):
        import zstandard

        errs.append(zstandard.ZstdError)
    return tuple(errs)


# ----------------------------------------------------------------------------------- bounded reader
class BoundedReader:
    """Little-endian reader over ``buf[pos:end]`` that raises :class:`CorruptData` past the end."""

    __slots__ = ("b", "p", "e")

    def __init__(self, b: Any, p: int, e: int) -> None:
        self.b, self.p, self.e = b, p, e

    def take(self, n: int) -> int:
        if n < 0 or self.p + n > self.e:
            raise CorruptData(f"a field of {n} bytes runs past the end of its record")
        p = self.p
        self.p = p + n
        return p

    def u16(self) -> int:
        return struct.unpack_from("<H", self.b, self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.b, self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack_from("<Q", self.b, self.take(8))[0]

    def string(self) -> str:
        n = self.u32()
        p = self.take(n)
        try:
            return bytes(self.b[p:p + n]).decode("utf-8")
        except UnicodeDecodeError as err:
            raise CorruptData("a string is not valid UTF-8") from err

    def blob32(self) -> tuple[int, int]:
        n = self.u32()
        return self.take(n), n

    def blob64(self) -> tuple[int, int]:
        n = self.u64()
        return self.take(n), n

    def str_map(self) -> dict[str, str]:
        p, n = self.blob32()
        inner = BoundedReader(self.b, p, p + n)
        out: dict[str, str] = {}
        while inner.p < inner.e:
            k = inner.string()
            out[k] = inner.string()
        return out

    def u16_u64_map(self) -> dict[int, int]:
        p, n = self.blob32()
        inner = BoundedReader(self.b, p, p + n)
        out: dict[int, int] = {}
        while inner.p < inner.e:
            k = inner.u16()
            out[k] = inner.u64()
        return out


@dataclass(frozen=True)
class McapSchema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class McapChannel:
    id: int
    schema_id: int
    topic: str
    encoding: str


# ----------------------------------------------------------------------------------- file sniffing
def describe_head(head: bytes) -> str:
    """What a file that is not an MCAP looks like, from its first bytes."""
    if not head:
        return "an empty file"
    known = [
        (b"SQLite format 3\x00", "a SQLite database (a rosbag2 .db3 bag? read it with sensing.io.db3.read_rosbag2)"),
        (b"#ROSBAG", "a ROS 1 bag; convert it to MCAP first (e.g. `mcap convert in.bag out.mcap`)"),
        (b"\x28\xb5\x2f\xfd", "zstd-compressed data; decompress it first"),
        (b"\x1f\x8b", "gzip-compressed data; decompress it first"),
        (b"PK\x03\x04", "a zip archive; extract it first"),
        (b"PAR1", "a Parquet table; read it with the table readers"),
        (b"\x89HDF", "an HDF5 file"),
        (b"%PDF", "a PDF document"),
        (b"\x89PNG", "a PNG image"),
        (b"\x89MCAP", "an MCAP file of an unsupported format version"),
    ]
    for prefix, what in known:
        if head.startswith(prefix):
            return what
    if len(head) >= 2 and head[1] == 0x50 and 1 <= head[0] <= 64:
        return "a C3D motion-capture file; read it with the C3D reader"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(ch.isprintable() or ch in "\r\n\t" for ch in text):
        first = text.splitlines()[0][:40] if text.splitlines() else ""
        if text.lstrip().startswith(("{", "[")):
            return f"JSON text ({first!r})"
        if "," in text or ";" in text or "\t" in text:
            return f"text, probably CSV ({first!r}); read it with the table readers"
        return f"a text file ({first!r})"
    return "binary data starting " + head[:8].hex(" ")


def not_mcap_error(path: Path, head: bytes) -> FileFormatError:
    return FileFormatError(
        f"{path} is not an MCAP file: it looks like {describe_head(head)}; an MCAP file starts with the "
        "bytes 89 4D 43 41 50 30 0D 0A"
    )


def seconds_text(t_ns: int) -> str:
    """A log time [ns] as seconds, for messages."""
    return f"{t_ns * 1e-9:.3f} s"

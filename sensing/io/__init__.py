"""Readers and writers of recording files; every reader returns a :class:`~sensing.io.recording.Recording`.

One entry point chooses the backend from the file:

- ``*.mcap``: :func:`sensing.io.mcap_io.read_mcap`
- ``*.db3``, or a folder with ``metadata.yaml`` (rosbag2): :func:`sensing.io.db3.read_rosbag2`
- ``*.csv`` whose first line starts ``Format Version,`` (OptiTrack Motive):
  :func:`sensing.io.motive.read_motive_csv`
- ``*.csv`` whose first line is a Nexus section (``Devices``, ``Trajectories``, ...):
  :func:`sensing.io.vicon.read_vicon_csv`
- any other ``*.csv`` (also ``.tsv``, ``.txt``): :func:`sensing.io.tables.read_csv`
- ``*.parquet``, ``*.pq``: :func:`sensing.io.tables.read_parquet`
- ``*.c3d``: :func:`sensing.io.c3d_io.read_c3d`
- a folder with ``time_history.csv`` and ``goal_positions_history.csv`` (TU Delft HSA dataset):
  :func:`sensing.io.hsa.read_hsa`

>>> rec = read_recording("run.csv", time_unit="ms")           # doctest: +SKIP
>>> rec = read_recording("run.mcap", manifest="arm.toml")     # doctest: +SKIP

``describe`` lists what a file holds (used by ``softarm inspect``).  Backends are imported only
when a file of their kind is read.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sensing.io.recording import Recording
from sysid.errors import FileFormatError, ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from sensing.io.manifest_roles import Manifest

__all__ = [
    "read_recording",
    "describe",
    "describe_recording",
    "detect_format",
    "ChannelInfo",
    "SUPPORTED",
]

SUPPORTED: tuple[str, ...] = (
    ".mcap", ".db3", "rosbag2 folder (metadata.yaml)", ".csv (generic, OptiTrack Motive, Vicon Nexus)",
    ".parquet", ".c3d", "HSA dataset folder (time_history.csv)",
)
"""What :func:`read_recording` accepts, for messages."""

# format -> (module, function names tried in order)
_BACKENDS: dict[str, tuple[tuple[str, str], ...]] = {
    "mcap": (("sensing.io.mcap_io", "read_mcap"),),
    "rosbag2": (("sensing.io.db3", "read_rosbag2"), ("sensing.io.mcap_io", "read_rosbag2")),
    "csv": (("sensing.io.tables", "read_csv"),),
    "motive": (("sensing.io.motive", "read_motive_csv"),),
    "vicon": (("sensing.io.vicon", "read_vicon_csv"),),
    "parquet": (("sensing.io.tables", "read_parquet"),),
    "c3d": (("sensing.io.c3d_io", "read_c3d"),),
    "hsa": (("sensing.io.hsa", "read_hsa"),),
}


def detect_format(path: str | Path) -> str:
    """The backend for ``path``: ``"mcap"``, ``"rosbag2"``, ``"csv"``, ``"motive"``, ``"vicon"``,
    ``"parquet"``, ``"c3d"`` or ``"hsa"``.

    Raises
    ------
    FileFormatError
        If the path does not exist or its kind is not supported (the message lists what is).
    """
    p = Path(path)
    if not p.exists():
        raise FileFormatError(f"{p}: no such file or folder; check the path")
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return "rosbag2"
        from sensing.io.hsa import is_hsa_folder

        if is_hsa_folder(p):
            return "hsa"
        raise FileFormatError(
            f"{p}: a folder that is neither a rosbag2 bag (metadata.yaml) nor an HSA experiment; "
            f"supported: {', '.join(SUPPORTED)}"
        )
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".db3":
        return "rosbag2"
    if suffix in (".parquet", ".pq"):
        return "parquet"
    if suffix == ".c3d":
        return "c3d"
    if suffix in (".csv", ".tsv", ".txt"):
        from sensing.io.motive import is_motive_csv
        from sensing.io.vicon import is_vicon_csv

        with open(p, "rb") as fh:
            head = fh.read(4096).decode("utf-8", errors="replace")
        first = head.splitlines()[0] if head else ""
        if is_motive_csv(first):
            return "motive"
        if is_vicon_csv(first):
            return "vicon"
        return "csv"
    raise FileFormatError(
        f"{p}: unknown file type {p.suffix or '(no suffix)'!r}; supported: {', '.join(SUPPORTED)}"
    )


def _backend(fmt: str) -> Callable[..., Recording]:
    errors = []
    for mod_name, fn_name in _BACKENDS[fmt]:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError as err:
            errors.append(f"{mod_name}: {err}")
            continue
        fn = getattr(mod, fn_name, None)
        if fn is not None:
            return fn
        errors.append(f"{mod_name} has no {fn_name}")
    raise FileFormatError(f"no reader for {fmt} files is available ({'; '.join(errors)}); install softarm fully")


def _check_options(fn: Callable[..., Any], options: dict[str, Any], fmt: str) -> dict[str, Any]:
    params = inspect.signature(fn).parameters
    accepted = [n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = [k for k in options if k not in accepted]
    if unknown:
        raise ParameterError(
            f"option(s) {', '.join(map(repr, unknown))} do not apply to {fmt} files; "
            f"accepted: {', '.join(accepted) or '(none)'}"
        )
    return options


def read_recording(
    path: str | Path, *, manifest: Manifest | str | Path | None = None, keep_unassigned: bool = False,
    **options: Any
) -> Recording:
    """Read any supported recording (backend chosen by :func:`detect_format`).

    Parameters
    ----------
    path
        File or folder.
    manifest
        A :class:`~sensing.io.manifest.Manifest` (or the path of its TOML file): its ``[reader]``
        options are used (explicit ``options`` win) and :func:`~sensing.io.manifest.apply_manifest`
        turns the channels into the canonical roles (``command/0``, ``frame/1``, ...); a
        ``[load.<name>]`` keyed to another ``file`` is left out.
    keep_unassigned
        With a manifest, also keep the channels it does not refer to, as recorded (see
        :func:`~sensing.io.manifest.apply_manifest`).
    **options
        Passed to the backend (e.g. ``time_column=``, ``time_unit=`` for CSV, ``topics=`` for
        MCAP); an option the backend does not take raises :class:`ParameterError` listing the
        accepted ones.

    Returns
    -------
    Recording

    Raises
    ------
    FileFormatError
        Unknown suffix (the message lists the supported ones) or an unreadable file.
    """
    fmt = detect_format(path)
    fn = _backend(fmt)
    man = None
    if manifest is not None:
        from sensing.io.manifest_roles import Manifest

        man = manifest if isinstance(manifest, Manifest) else Manifest.load(manifest)
        accepted = {n for n, p in inspect.signature(fn).parameters.items()
                    if p.kind is inspect.Parameter.KEYWORD_ONLY}
        options = {k: v for k, v in man.reader_options().items() if k in accepted} | options
    rec = fn(Path(path), **_check_options(fn, options, fmt))
    if man is not None:
        from sensing.io.manifest_apply import apply_manifest

        rec = apply_manifest(rec, man.for_files([path]),  # loads keyed to other files left out
                             keep_unassigned=keep_unassigned)
    return rec


@dataclass(frozen=True)
class ChannelInfo:
    """One line of :func:`describe`.

    Attributes
    ----------
    name
        Channel name (what a manifest refers to).
    type
        Where it came from: message type (``tf2_msgs/msg/TFMessage``), ``table column``,
        ``c3d point``, ``Motive Rigid Body``, ...
    kind
        Resampling kind (``continuous``, ``command``, ``pose``, ...).
    unit
        Unit of the values.
    fields
        Column names.
    count
        Number of samples.
    rate_hz
        Median sample rate [Hz] (NaN below 2 samples).
    duration_s
        Last minus first stamp [s].
    n_gaps
        Gaps recorded for the channel.
    n_missing
        Samples missing (NaN or dropped) over all its gaps.
    largest_gap_s
        Longest interval without a valid sample between two valid ones [s] (NaN below 2 valid).
    source
        Topic, column or file part.
    """

    name: str
    type: str
    kind: str
    unit: str
    fields: tuple[str, ...]
    count: int
    rate_hz: float
    duration_s: float
    n_gaps: int
    n_missing: int
    largest_gap_s: float
    source: str


def describe_recording(recording: Recording) -> list[ChannelInfo]:
    """One :class:`ChannelInfo` per channel of a recording, sorted by name."""
    types = dict(recording.metadata.get("channel_types", {}) or {})
    msg_types = dict(recording.metadata.get("message_types", {}) or {})
    out = []
    for name in recording.names:
        ch = recording.channels[name]
        gaps = recording.gaps_of(name)
        valid_t = ch.t_ns[ch.valid]
        largest = float(np.max(np.diff(valid_t)) * 1e-9) if valid_t.size > 1 else float("nan")
        dur = float((ch.t_ns[-1] - ch.t_ns[0]) * 1e-9) if ch.n_samples else float("nan")
        typ = types.get(name) or msg_types.get(ch.source) or msg_types.get(name) or ""
        out.append(ChannelInfo(
            name=name, type=str(typ), kind=ch.kind, unit=ch.unit, fields=ch.fields, count=ch.n_samples,
            rate_hz=ch.rate_hz, duration_s=dur, n_gaps=len(gaps), n_missing=sum(g.n_missing for g in gaps),
            largest_gap_s=largest, source=ch.source,
        ))
    return out


def describe(path: str | Path, **options: Any) -> list[ChannelInfo]:
    """What a recording file holds, channel by channel (reads the file with :func:`read_recording`).

    For ROS recordings the message type of each channel's topic is filled in from the file's
    summary when the MCAP backend offers one.
    """
    rec = read_recording(path, **options)
    infos = describe_recording(rec)
    if detect_format(path) in ("mcap", "rosbag2"):
        try:
            summary = importlib.import_module("sensing.io.mcap_io").mcap_summary(path)
        except (ImportError, AttributeError, FileFormatError):
            summary = []
        by_topic = {getattr(t, "topic", ""): getattr(t, "message_type", "") for t in summary}
        fixed = []
        for info in infos:
            typ = info.type
            if not typ:
                topic = max((t for t in by_topic if t and (info.source == t or info.name.startswith(t))),
                            key=len, default="")
                typ = by_topic.get(topic, "")
            fixed.append(ChannelInfo(**{**info.__dict__, "type": typ}))
        infos = fixed
    return infos

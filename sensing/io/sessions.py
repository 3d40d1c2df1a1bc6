"""Sessions recorded in several files: mocap from one (C3D, Motive, Vicon), commands or sensors from another.

A session is written ``run1.c3d+run1.mcap`` wherever a recording is expected (``softarm fit``,
``softarm validate``, :func:`sensing.pipeline.load_experiments`), or read with
:func:`read_session`.  Each file is read on its own; its channels are moved onto the clock of the
first file and merged into one :class:`~sensing.io.recording.Recording`, each channel keeping its
own stamps (nothing is resampled).  The manifest's ``[[source]]`` tables say how::

    [[source]]
    path = "run1.mcap"            # the first file: its clock is the session's
    channels = ["/arm/command"]   # optional: only these channels from this file

    [[source]]
    path = "run1.c3d"
    offset_s = 0.25               # this file's first sample is 0.25 s after the first file's

``offset_s`` is seconds from the first sample (over all channels) of the session's first file to
the first sample of this file.  Every file after the first needs one: offsets are not estimated,
because the lag between a command and the motion it causes mixes the clock offset with the arm's
own response (actuator lag, dynamics), which is what the fit identifies.  A hardware trigger or a
sync pulse recorded in both files gives the offset.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sensing.io.manifest_roles import Manifest, SourceRole
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError, FileFormatError

__all__ = ["SESSION_SEPARATOR", "MANIFEST_BESIDE", "session_parts", "session_files", "read_session",
           "read_recording_or_session", "manifest_for"]

SESSION_SEPARATOR = "+"
"""Joins the files of one session in a recording argument: ``run1.c3d+run1.mcap``."""

MANIFEST_BESIDE = "manifest.toml"
"""The manifest looked up beside a session's first file when none is given."""


def session_parts(path: str | Path) -> list[Path] | None:
    """The files of a session argument ``a.c3d+b.mcap``, or ``None`` when ``path`` is one recording.

    A path that exists is one recording (even with ``+`` in its name).  A part that does not exist
    as given is looked up in the folder of the first part.

    Raises
    ------
    FileFormatError
        A part of the session is not found.
    """
    p = Path(path)
    text = str(path)
    if p.exists() or SESSION_SEPARATOR not in text:
        return None
    parts = text.split(SESSION_SEPARATOR)
    if len(parts) < 2 or not all(parts):
        return None
    first = Path(parts[0])
    out = []
    for x in parts:
        q = Path(x)
        if not q.exists() and not q.is_absolute() and (first.parent / q).exists():
            q = first.parent / q
        if not q.exists():
            raise FileFormatError(f"session {text}: {x}: no such file or folder; join the files of one session "
                                  f"with {SESSION_SEPARATOR!r} (a.c3d{SESSION_SEPARATOR}b.mcap) and check each path")
        out.append(q)
    return out


def _sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _role_for(path: Path, roles: Sequence[SourceRole]) -> SourceRole | None:
    hits = [r for r in roles if Path(r.path).name == path.name]
    if len(hits) > 1:
        raise DataError(f"manifest [[source]]: {len(hits)} tables for {path.name}; give each file one [[source]]")
    return hits[0] if hits else None


def _first_ns(rec: Recording, path: Path) -> int:
    starts = [int(ch.t_ns[0]) for ch in rec.channels.values() if ch.n_samples]
    if not starts:
        raise DataError(f"session: {path.name} holds no samples; check the file")
    return min(starts)


def read_session(
    paths: Sequence[str | Path],
    manifest: Manifest | str | Path | None = None,
    *,
    offsets_s: Mapping[str, float] | None = None,
    keep_unassigned: bool = False,
) -> Recording:
    """Read the files of one session and merge them onto the first file's clock.

    Parameters
    ----------
    paths
        Two or more recordings (any format :func:`~sensing.io.read_recording` reads); the first
        one's clock is the session's.
    manifest
        Its ``[[source]]`` tables give each file's ``offset_s`` and ``channels`` (matched by file
        name); its ``[reader]`` options go to table files (CSV, Parquet); then it is applied to the
        merged recording (:func:`~sensing.io.manifest.apply_manifest`).  ``None``: the raw merge.
    offsets_s
        File name -> offset [s] (seconds from the first file's first sample to this file's first
        sample); wins over ``[[source]]``.
    keep_unassigned
        With a manifest, also keep the channels it does not refer to, as recorded (see
        :func:`~sensing.io.manifest.apply_manifest`).

    Returns
    -------
    Recording
        The channels of every file, each on its own stamps moved by its file's offset;
        ``metadata["sources"]`` lists every file with its ``sha256``, format, ``offset_s`` and
        channels, ``metadata["files"]`` the files' own metadata entries.

    Raises
    ------
    DataError
        A file after the first has no declared offset, a listed channel is not in its file, two
        files hold a channel of the same name, or the files disagree on the up axis.
    """
    from sensing.io import detect_format, read_recording

    files = [Path(p) for p in paths]
    if len(files) < 2:
        raise DataError("session: give at least two files (a.c3d+b.mcap); read one file with read_recording")
    man = manifest if (manifest is None or isinstance(manifest, Manifest)) else Manifest.load(manifest)
    roles = man.sources if man is not None else ()
    offsets = dict(offsets_s or {})
    chans: dict[str, Channel] = {}
    origin: dict[str, str] = {}
    gaps: list[Gap] = []
    sources: list[dict[str, Any]] = []
    file_meta: list[Any] = []
    warns: list[str] = []
    up_axes: dict[str, str] = {}
    ref_ns = 0
    for k, path in enumerate(files):
        fmt = detect_format(path)
        opts = man.reader_options() if man is not None and fmt in ("csv", "parquet") else {}
        rec = read_recording(path, **opts)
        role = _role_for(path, roles)
        first = _first_ns(rec, path)
        if k == 0:
            ref_ns = first
            off = offsets.get(path.name, role.offset_s if role is not None else None) or 0.0
            if off != 0.0:
                raise DataError(f"session: {path.name} is the first file, whose clock is the session's, but has "
                                f"offset_s = {off}; list the files so that the first has offset 0")
        else:
            off = offsets.get(path.name, role.offset_s if role is not None else None)
            if off is None:
                raise DataError(f"session: no clock offset for {path.name}; add [[source]] path = \"{path.name}\" "
                                "offset_s = <s from the first file's first sample to this file's> to the manifest "
                                "(offsets are not estimated: a command-to-motion lag mixes the clock offset with the "
                                "arm's response)")
        shift = ref_ns + int(round(float(off) * 1e9)) - first
        names = list(role.channels) if role is not None and role.channels else rec.names
        missing = [n for n in names if n not in rec.channels]
        if missing:
            avail = ", ".join(rec.names[:20]) + (" ..." if len(rec.names) > 20 else "")
            raise DataError(f"session: [[source]] {path.name} channels: {', '.join(missing)} not in the file; "
                            f"available: {avail}")
        for n in names:
            if n in chans:
                raise DataError(f"session: channel {n!r} is in both {origin[n]} and {path.name}; list the channels "
                                "to take from each file with [[source]] channels = [...]")
            ch = rec[n]
            chans[n] = Channel(ch.t_ns + shift, ch.values, unit=ch.unit, source=ch.source, fields=ch.fields,
                               kind=ch.kind)
            origin[n] = path.name
        keep = set(names)
        gaps += [Gap(g.channel, g.start_ns + shift, g.end_ns + shift, g.n_missing, g.reason)
                 for g in rec.gaps if g.channel in keep]
        meta = rec.metadata
        if "up_axis" in meta:
            up_axes[path.name] = str(meta["up_axis"])
        warns += [f"{path.name}: {w}" for w in meta.get("warnings", [])]
        file_meta += list(meta.get("files", [])) or [{"path": str(path), "sha256": meta.get("sha256")}]
        sources.append({"path": str(path), "sha256": meta.get("sha256") or _sha256(path), "format": fmt,
                        "offset_s": float(off), "channels": names})
    if len(set(up_axes.values())) > 1:
        listed = ", ".join(f"{f}: {a}" for f, a in up_axes.items())
        raise DataError(f"session: the files disagree on the up axis ({listed}); declare [units] up_axis in the "
                        "manifest (and put every file in one world)")
    meta_out: dict[str, Any] = {"format": "session", "source": SESSION_SEPARATOR.join(map(str, files)),
                                "sources": sources, "files": file_meta, "warnings": warns}
    if up_axes:
        meta_out["up_axis"] = next(iter(up_axes.values()))
    merged = Recording(chans, tuple(gaps), meta_out)
    if man is None:
        return merged
    from sensing.io.manifest_apply import apply_manifest

    return apply_manifest(merged, man.for_files(files),  # loads keyed to other files left out
                          keep_unassigned=keep_unassigned)


def session_files(path: str | Path) -> list[Path]:
    """The files a recording argument names: the parts of a session ``a.c3d+b.mcap``, else ``[path]``.

    Used to protect every input from being overwritten (an output path is checked against each).
    """
    parts = session_parts(path)
    return parts if parts is not None else [Path(path)]


def read_recording_or_session(
    path: str | Path, manifest: Manifest | str | Path | None = None, *, keep_unassigned: bool = False
) -> Recording:
    """One recording argument read as the commands read it: a file, or a session ``a.c3d+b.mcap``.

    Parameters
    ----------
    path
        A recording (any format :func:`~sensing.io.read_recording` reads) or the files of one
        session joined by :data:`SESSION_SEPARATOR` (see :func:`session_parts`).
    manifest
        Applied to the recording (:func:`~sensing.io.manifest.apply_manifest`); for a session its
        ``[[source]]`` tables also give each file's ``offset_s`` and ``channels``.  ``None``: a
        single file is read raw; a session uses :data:`MANIFEST_BESIDE` beside its first file
        when there is one (without a manifest no file after the first has a declared offset, and
        :func:`read_session` refuses it, saying so).
    keep_unassigned
        With a manifest, also keep the channels it does not refer to, as recorded (see
        :func:`~sensing.io.manifest.apply_manifest`).

    Returns
    -------
    Recording

    Raises
    ------
    DataError, FileFormatError
        As :func:`read_session` and :func:`~sensing.io.read_recording`.
    """
    from sensing.io import read_recording

    man = manifest_for(path, manifest)
    parts = session_parts(path)
    if parts is None:
        return (read_recording(path, manifest=man, keep_unassigned=keep_unassigned) if man is not None
                else read_recording(path))
    return read_session(parts, man, keep_unassigned=keep_unassigned)


def manifest_for(path: str | Path, manifest: Manifest | str | Path | None = None) -> Manifest | None:
    """The manifest :func:`read_recording_or_session` applies to ``path``: ``manifest`` (loaded),
    else for a session :data:`MANIFEST_BESIDE` beside its first file if there is one, else ``None``."""
    if manifest is not None:
        return manifest if isinstance(manifest, Manifest) else Manifest.load(manifest)
    parts = session_parts(path)
    if parts is not None and (parts[0].parent / MANIFEST_BESIDE).is_file():
        return Manifest.load(parts[0].parent / MANIFEST_BESIDE)
    return None

"""Drafting a manifest: a commented TOML guess of the roles from a recording's channel names and kinds
(``softarm inspect LOG --manifest-out draft.toml``; the format is in :mod:`sensing.io.manifest`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from sensing.io.manifest_roles import MANIFEST_VERSION
from sensing.io.recording import Recording

_CMD_RE = re.compile(r"(^|[/_.\-:])(cmd|cmds|command|commands|u|goal|goals|setpoint|setpoints|target|targets|"
                     r"input|inputs|ref|reference)($|[/_.\-:\d])", re.IGNORECASE)
_OUT_RE = re.compile(r"(pressure|tendon|tension|(present|measured|actual|feedback)[/_.\-]?pos(ition)?)", re.IGNORECASE)
_CLOCK_RE = re.compile(r"(time|clock|stamp)", re.IGNORECASE)
_SENSOR_RE = re.compile(r"(sensor|kirigami|strain|flex|resist|capacit|stretch|bend|emg|voltage|raw|imu)",
                        re.IGNORECASE)
_FORCE_RE = re.compile(r"(wrench|force|ft_|/ft|load_cell|loadcell)", re.IGNORECASE)
_BASE_RE = re.compile(r"(base|world|origin|root|ground)", re.IGNORECASE)
_TIP_RE = re.compile(r"(tip|end|platform|ee|effector)", re.IGNORECASE)


_POSE_SUFFIXES = ("x", "y", "z", "qx", "qy", "qz", "qw")
_MARKER_RE = re.compile(r"^(?P<key>.+?)[_:.\-](?P<mk>[^_:.\-]+)$")


def _natural(s: str) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _frame_order(name: str) -> tuple[int, list[object]]:
    """Base-like names first, tip-like last, the rest in natural order (seg2 before seg10)."""
    return 0 if _BASE_RE.search(name) else 2 if _TIP_RE.search(name) else 1, _natural(name)


def _column_poses(rec: Recording, names: list[str]) -> dict[str, list[str]]:
    """Table columns ``<name>_x ... <name>_qw`` (or ``x, y, z`` only; also ``<name>/x``, as PlotJuggler and
    Foxglove name them) sharing stamps: prefix -> columns."""
    groups: dict[str, dict[str, str]] = {}
    for n in names:
        m = re.fullmatch(r"(?P<p>.+?)[_./](?P<s>qx|qy|qz|qw|x|y|z)", n, flags=re.IGNORECASE)
        if m and rec.channels[n].width == 1:
            groups.setdefault(m.group("p"), {})[m.group("s").lower()] = n
    out = {}
    for prefix, cols in groups.items():
        want = _POSE_SUFFIXES if all(k in cols for k in _POSE_SUFFIXES) else _POSE_SUFFIXES[:3]
        if all(k in cols for k in want) and all(
                np.array_equal(rec.channels[cols[k]].t_ns, rec.channels[cols["x"]].t_ns) for k in want):
            out[prefix] = [cols[k] for k in want]
    return out


def _marker_clusters(markers: list[str]) -> dict[str, list[str]]:
    """``markers/seg1_a, markers/seg1_b, ...`` (or ``seg1:a``) grouped by label prefix: ``seg1`` -> markers."""
    clusters: dict[str, list[str]] = {}
    for n in markers:
        label = n[len("markers/"):]
        m = _MARKER_RE.match(label)
        clusters.setdefault(m.group("key") if m else "markers", []).append(n)
    return clusters


def _q(s: str) -> str:
    import json

    return json.dumps(s, ensure_ascii=False)


def draft_manifest(recording_or_path: Recording | str | Path) -> str:
    """A commented TOML draft guessing the roles from channel names and kinds.

    Pose channels become frames (names with base/world first, tip/end/platform last); channels of
    kind ``command`` or named like ``cmd``, ``command``, ``u``, ``goal``, ``setpoint`` become
    commands (one per field); pressures, tendon forces and measured (present/actual) positions
    become actuator outputs; force/wrench channels loads; sensor-like names sensors.  One-field table
    columns ``<name>_x ... <name>_qw`` (or ``_x, _y, _z``; ``<name>/x ...`` too) become a frame each (``columns``);
    without pose channels, marker channels are grouped by label prefix (``seg1_a, seg1_b, seg1_c``
    or ``seg1:a`` -> cluster ``seg1``; 3 markers or more) into frames whose layout is estimated over
    ``[arm] straight_s``.  ``n_segments`` is the number of frames found less one.
    The draft loads as it is (:meth:`Manifest.from_toml`); the user checks and edits it.
    """
    if isinstance(recording_or_path, Recording):
        rec = recording_or_path
        origin = str(rec.metadata.get("path", "recording"))
    else:
        from sensing.io import read_recording

        rec = read_recording(recording_or_path)
        origin = str(recording_or_path)
    names = rec.names
    used: set[str] = set()
    poses = [n for n in names if rec.channels[n].kind == "pose"]
    poses.sort(key=_frame_order)
    used |= set(poses)
    col_poses = _column_poses(rec, [n for n in names if n not in used])
    used |= {c for cols in col_poses.values() for c in cols}
    all_markers = [n for n in names if n.startswith("markers/") and n not in used]
    clusters = {k: v for k, v in _marker_clusters(all_markers).items() if len(v) >= 3} if not poses else {}
    used |= {c for ms in clusters.values() for c in ms}
    # every frame found, base to tip: pose channels, pose columns, then marker clusters
    frames: list[tuple[str, str, list[str]]] = [(n, "channel", [n]) for n in poses]
    frames += sorted(((p, "columns", cols) for p, cols in col_poses.items()), key=lambda f: _frame_order(f[0]))
    frames += sorted(((k, "markers", ms) for k, ms in clusters.items()), key=lambda f: _frame_order(f[0]))
    commands = [n for n in names if n not in used and (rec.channels[n].kind == "command"
                                                       or (_CMD_RE.search(n) and not _CLOCK_RE.search(n)))]
    used |= set(commands)
    def wrench(n: str) -> bool:  # a WrenchStamped (fx fy fz tx ty tz) or a force channel in newtons
        ch = rec.channels[n]
        if ch.width < 3:
            return False
        return tuple(ch.fields[:3]) == ("fx", "fy", "fz") or (
            _FORCE_RE.search(n) is not None and (ch.unit in ("N", "") or ch.unit.startswith("N,")))

    loads = [n for n in names if n not in used and wrench(n)]
    used |= set(loads)
    outputs = [n for n in names if n not in used and _OUT_RE.search(n)]
    used |= set(outputs)
    sensors = [n for n in names if n not in used and _SENSOR_RE.search(n) and not n.startswith("markers/")]
    used |= set(sensors)
    markers = [n for n in names if n.startswith("markers/") and n not in used]
    others = [n for n in names if n not in used]

    lines = [
        "# softarm manifest draft: check every role below, then use it, e.g. in Python with",
        "#   sensing.io.read_recording(LOG, manifest=\"this.toml\")",
        f"# Drafted from {origin} ({len(names)} channels).",
        "# Frame 0 is the arm's base, frame j the end of segment j; commands are numbered in actuator order.",
        "",
        f"version = {MANIFEST_VERSION}",
    ]
    lines.append(f"sensors = [{', '.join(_q(s) for s in sensors)}]"
                 + ("  # soft-sensor channels, in order" if sensors else "  # add soft-sensor channels here"))
    lines.append("")
    # geometry
    pos_ch = [_frame_positions(rec, kind, chans) for _, kind, chans in frames]
    chords = []
    for a, b in zip(pos_ch[:-1], pos_ch[1:]):
        d = np.linalg.norm(b[1][np.clip(np.searchsorted(b[0], a[0]), 0, b[0].size - 1)] - a[1], axis=1)
        d = d[np.isfinite(d)]
        if d.size:
            chords.append(float(np.median(d)))
    lines.append("[arm]")
    if len(frames) >= 2:
        lines.append(f"n_segments = {len(frames) - 1}  # one segment between consecutive frames")
    else:
        lines.append("# n_segments = 1")
    if chords:
        lines.append(f"# lengths_m = [{', '.join(f'{c:.4g}' for c in chords)}]  # median distances between the"
                     " frames in the recording's unit; write the segments' rest lengths [m] to enable the check")
    else:
        lines.append("# lengths_m = [0.063]  # rest length of each segment [m]")
    lines.append('plane = "detect"  # or the normal of the bending plane, e.g. [0.0, 1.0, 0.0]')
    if clusters:
        lines.append("straight_s = [0.0, 0.5]  # CHECK: a stretch [s] where the arm is straight; it sets the marker "
                     "layouts (or give marker_positions_m per frame)")
    if sensors:
        lines.append("# sensor_radius_m = 0.01  # the soft sensors' distance from the backbone [m] "
                     "(softarm train-sensor)")
    lines.append("")
    units = {rec.channels[n].unit for n in poses + markers} - {""}
    lines.append("[units]")
    if units == {"m"}:
        lines.append('position = "m"  # as recorded (the reader already converted to metres)')
    elif chords and max(chords) > 5:
        lines.append('position = "mm"  # guessed: frames are more than 5 units apart')
    else:
        lines.append('position = "m"  # unit of positions as recorded: "m", "mm" or "cm"')
    up = str(rec.metadata.get("up_axis", "z"))
    lines.append(f'up_axis = "{up}"  # world axis pointing up in the recording')
    lines.append('quaternion_order = "xyzw"  # or "wxyz" for unnamed scalar-first columns')
    lines.append("")
    tcol = rec.metadata.get("time_column")
    tunit = rec.metadata.get("time_unit")
    if tcol is not None or tunit is not None:
        lines.append("[reader]")
        if isinstance(tcol, str):
            lines.append(f"time_column = {_q(tcol)}")
        if tunit:
            lines.append(f'time_unit = "{tunit}"  # detected; correct it if wrong')
        lines.append("")
    k = 0
    for n in commands:
        ch = rec.channels[n]
        for j, fld in enumerate(ch.fields):
            lines.append(f"[command.{k}]")
            lines.append(f"channel = {_q(n)}")
            if ch.width > 1:
                lines.append(f"field = {j}  # {fld}")
            lines.append(f"unit = {_q(ch.unit or 'tick')}  # native unit of the command")
            lines.append("")
            k += 1
    if not commands:
        lines += ["# [command.0]", '# channel = "..."  # the actuator command channel', "# field = 0", ""]
    if frames and not poses:
        lines.append("# Frames found (pose columns, marker clusters by label prefix), base to tip by name: check the order.")
    for j, (key, kind, chans) in enumerate(frames):
        if kind == "channel":
            lines += [f"[frame.{j}]", f"channel = {_q(key)}", ""]
        elif kind == "columns":
            lines += [f"[frame.{j}]  # columns {key}{chans[0][len(key)]}*", f"columns = [{', '.join(_q(c) for c in chans)}]", ""]
        else:
            lines += [f"[frame.{j}]  # marker cluster {key!r}", f"markers = [{', '.join(_q(c) for c in chans)}]",
                      f"# marker_positions_m = [{', '.join('[0.0, 0.0, 0.0]' for _ in chans)}]  # each marker in "
                      "the frame [m]; without it, estimated over [arm] straight_s", ""]
    k = 0
    for n in outputs:
        ch = rec.channels[n]
        low = n.lower()
        q = next((qq for key, qq in (("pressure", "pressure"), ("tendon", "tendon_force"), ("tension", "tendon_force"))
                  if key in low), "position")
        for j, fld in enumerate(ch.fields):
            lines.append(f"[actuator_output.{k}]")
            lines.append(f"channel = {_q(n)}")
            if ch.width > 1:
                lines.append(f"field = {j}  # {fld}")
            lines.append(f'quantity = "{q}"')
            if ch.unit:
                lines.append(f"unit = {_q(ch.unit)}")
            lines.append("")
            k += 1
    for n in loads:
        safe = re.sub(r"[^A-Za-z0-9_\-]+", "_", n).strip("_") or "load"
        fid = dict(rec.metadata.get("frame_ids", {}) or {}).get(n)
        lines += [f"[load.{safe}]", f"channel = {_q(n)}"]
        if tuple(rec.channels[n].fields[:3]) == ("fx", "fy", "fz"):
            lines.append('fields = ["fx", "fy", "fz"]  # force [N]; the torques are not used')
        lines += ["segment = 1  # where the force acts", "arc_length_m = 0.0  # arc length on that segment [m]",
                  'frame = "world"  # axes of the force: "world" (the mocap\'s), "base" or "message"'
                  + (f" (header.frame_id {fid!r})" if fid else ""), ""]
    if others:
        lines.append("# Channels without a guessed role:")
        for n in others:
            ch = rec.channels[n]
            lines.append(f"#   {n}  ({ch.kind}, {ch.width} fields, {ch.unit or 'no unit'})")
    return "\n".join(lines).rstrip() + "\n"


def _frame_positions(rec: Recording, kind: str, chans: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(t_ns (N,), xyz (N, 3))`` of a drafted frame: a pose's position, its columns, or its markers' centroid."""
    if kind == "channel":
        ch = rec.channels[chans[0]]
        return ch.t_ns, ch.values[:, :3]
    ref = rec.channels[chans[0]]
    if kind == "columns":
        return ref.t_ns, np.column_stack([rec.channels[c].values[:, 0] for c in chans[:3]])
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # every marker lost at some samples
        xyz = np.nanmean(np.stack([rec.channels[c].resample(ref.t_ns)[:, :3] for c in chans]), axis=0)
    return ref.t_ns, xyz

"""Applying a manifest: a recording's channels renamed to the canonical roles and converted to
metres, Z up and xyzw quaternions, with the unit check against the segment lengths (rules in
:mod:`sensing.io.manifest`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np

from sensing.io.manifest_roles import POSITION_UNITS, QUATERNION_FIELDS, FrameRole, Manifest, up_axis_rotation
from sensing.io.recording import Channel, Gap, Recording
from sysid.errors import DataError


def _channel(rec: Recording, name: str, where: str) -> Channel:
    if name not in rec.channels:
        avail = ", ".join(rec.names[:40]) + (" ..." if len(rec.names) > 40 else "")
        raise DataError(f"manifest {where}: channel {name!r} is not in the recording; available: {avail}")
    return rec.channels[name]


def _column(ch: Channel, fld: int | str | None, name: str, where: str) -> int:
    if fld is None:
        if ch.width != 1:
            raise DataError(f"manifest {where}: channel {name!r} has {ch.width} fields ({', '.join(ch.fields)}); "
                            "add field = <index or name>")
        return 0
    if isinstance(fld, int):
        if fld >= ch.width:
            raise DataError(f"manifest {where}: field {fld} is out of range; {name!r} has fields "
                            f"0..{ch.width - 1} ({', '.join(ch.fields)})")
        return fld
    if fld not in ch.fields:
        raise DataError(f"manifest {where}: {name!r} has no field {fld!r}; its fields are {', '.join(ch.fields)}")
    return ch.fields.index(fld)


def _combined(rec: Recording, cols: tuple[str, ...], where: str) -> tuple[Channel, list[Gap]]:
    """One channel from one-field channels sampled at the same stamps (table columns)."""
    chans = [_channel(rec, c, f"{where} columns") for c in cols]
    for c, ch in zip(cols, chans):
        if ch.width != 1:
            raise DataError(f"manifest {where} columns: {c!r} has {ch.width} fields; list one-field channels")
        if not np.array_equal(ch.t_ns, chans[0].t_ns):
            raise DataError(f"manifest {where} columns: {c!r} is not sampled with {cols[0]!r}; "
                            "columns of one frame must share their stamps")
    ch = Channel(chans[0].t_ns, np.column_stack([c.values[:, 0] for c in chans]), unit=chans[0].unit,
                 source=",".join(cols), fields=tuple(cols))
    return ch, [g for c in cols for g in rec.gaps_of(c)]


def _renamed_gaps(rec: Recording, src: str, dst: str) -> list[Gap]:
    return [Gap(dst, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in rec.gaps_of(src)]


def _position_scale(m: Manifest, ch: Channel) -> float:
    if m.units.position is not None:
        return POSITION_UNITS[m.units.position]
    return POSITION_UNITS.get(ch.unit, 1.0)


def _frame_values(m: Manifest, ch: Channel, f: FrameRole, name: str, C: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(N, 7)`` pose or ``(N, 3)`` position in m, Z up; second value: whether it is a pose."""
    where = f"[frame.{f.index}]"
    if f.fields:
        cols = [_column(ch, x, name, where) for x in f.fields]
    elif ch.width >= 7 and all(n in ch.fields for n in ("x", "y", "z", *QUATERNION_FIELDS)):
        cols = [ch.fields.index(n) for n in ("x", "y", "z", *QUATERNION_FIELDS)]
    elif ch.width in (3, 7):
        cols = list(range(ch.width))
    elif ch.width > 7:
        cols = list(range(7))
    else:
        raise DataError(f"manifest {where}: channel {name!r} has {ch.width} fields ({', '.join(ch.fields)}); "
                        "a frame needs x, y, z (and a quaternion); list them with fields = [...]")
    v = ch.values[:, cols].copy()
    v[:, :3] *= _position_scale(m, ch)
    pose = v.shape[1] == 7
    if pose:
        q = v[:, 3:7]
        named = [ch.fields[c] for c in cols[3:7]]
        if m.units.quaternion_order == "wxyz":
            if tuple(named) == QUATERNION_FIELDS:
                raise DataError(f"manifest {where}: channel {name!r} has fields qx, qy, qz, qw (scalar last) but "
                                '[units] quaternion_order = "wxyz"; remove it or set "xyzw"')
            q = q[:, [1, 2, 3, 0]]
        v[:, 3:7] = q
        v[:, 3:6] = v[:, 3:6] @ C.T
    v[:, :3] = v[:, :3] @ C.T
    return v, pose


def apply_manifest(recording: Recording, manifest: Manifest, *, keep_unassigned: bool = False) -> Recording:
    """The recording's channels renamed to canonical roles and converted (see :mod:`sensing.io.manifest`).

    Parameters
    ----------
    recording
        As read from the file.
    manifest
        The roles.
    keep_unassigned
        Also keep every channel the manifest does not refer to, under its own name and as
        recorded (no unit or axis conversion), unless a canonical channel has that name: what a
        sensor model may take as a target (a tip position, a force).

    Returns
    -------
    Recording
        Only the canonical channels (see ``keep_unassigned``); ``metadata["manifest"]`` holds the manifest as a dict and
        ``metadata["roles"]`` maps each canonical channel to its source channel.  Every load of
        ``manifest`` is applied: the readers, which know the file, first drop the loads keyed to
        another file (:meth:`~sensing.io.manifest.Manifest.for_files`).

    Raises
    ------
    DataError
        A channel named by the manifest is absent (the message lists the available ones), a field
        is out of range, or frame distances do not fit the segment lengths (unit mix-up).
    """
    m = manifest
    C = up_axis_rotation(m.units.up_axis or str(recording.metadata.get("up_axis", "z")))
    out: dict[str, Channel] = {}
    gaps: list[Gap] = []
    roles: dict[str, str] = {}
    for c in m.commands:
        where = f"[command.{c.index}]"
        ch = _channel(recording, c.channel, where)
        j = _column(ch, c.field, c.channel, where)
        name = f"command/{c.index}"
        out[name] = Channel(ch.t_ns, ch.values[:, j] * c.scale, unit=c.unit or ch.unit,
                            source=f"{c.channel}[{ch.fields[j]}]", fields=("value",), kind="command")
        gaps += _renamed_gaps(recording, c.channel, name)
        roles[name] = c.channel
    positions: dict[int, Channel] = {}
    for f in m.frames:
        where = f"[frame.{f.index}]"
        base = f"frame/{f.index}"
        if f.channel or f.columns:
            if f.channel:
                ch = _channel(recording, f.channel, where)
                src_gaps = recording.gaps_of(f.channel)
                src = f.channel
            else:
                ch, src_gaps = _combined(recording, f.columns, where)
                src = ch.source
            v, pose = _frame_values(m, ch, f, src, C)
            fields = ("x", "y", "z", *QUATERNION_FIELDS) if pose else ("x", "y", "z")
            out[base] = Channel(ch.t_ns, v, unit="m", source=src, fields=fields,
                                kind="pose" if pose else "continuous")
            gaps += [Gap(base, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in src_gaps]
            roles[base] = src
            positions[f.index] = Channel(ch.t_ns, v[:, :3], unit="m")
        else:
            cluster = []
            for k, mk in enumerate(f.markers):
                ch = _channel(recording, mk, f"{where} markers")
                if ch.width < 3:
                    raise DataError(f"manifest {where}: marker channel {mk!r} has {ch.width} fields; need x, y, z")
                cols = [ch.fields.index(n) for n in "xyz"] if all(n in ch.fields for n in "xyz") else [0, 1, 2]
                v = ch.values[:, cols] * _position_scale(m, ch) @ C.T
                name = f"{base}/marker/{k}"
                out[name] = Channel(ch.t_ns, v, unit="m", source=mk, fields=("x", "y", "z"))
                gaps += _renamed_gaps(recording, mk, name)
                roles[name] = mk
                cluster.append(out[name])
            pose, pose_gaps = _cluster_pose(m, f, base, cluster)
            out[base] = pose
            gaps += pose_gaps
            roles[base] = pose.source
            positions[f.index] = Channel(pose.t_ns, pose.values[:, :3], unit="m")
    for k, s in enumerate(m.sensors):
        ch = _channel(recording, s, f"sensors[{k}]")
        name = f"sensor/{k}"
        out[name] = ch
        gaps += _renamed_gaps(recording, s, name)
        roles[name] = s
    for o in m.actuator_outputs:
        where = f"[actuator_output.{o.index}]"
        ch = _channel(recording, o.channel, where)
        j = _column(ch, o.field, o.channel, where)
        name = f"actuator_output/{o.index}"
        out[name] = Channel(ch.t_ns, ch.values[:, j] * o.scale, unit=o.unit or ch.unit,
                            source=f"{o.channel}[{ch.fields[j]}]", fields=("value",))
        gaps += _renamed_gaps(recording, o.channel, name)
        roles[name] = o.channel
    for ld in m.loads:
        where = f"[load.{ld.name}]"
        if ld.channel:
            ch = _channel(recording, ld.channel, where)
            src_gaps = recording.gaps_of(ld.channel)
        else:
            ch, src_gaps = _combined(recording, ld.columns, where)
        src = ch.source if not ld.channel else ld.channel
        if ld.fields:
            cols = [_column(ch, x, src, where) for x in ld.fields]
        elif ch.width >= 3:
            cols = [0, 1, 2]
        else:
            raise DataError(f"manifest {where}: channel {src!r} has {ch.width} fields; a force needs 3")
        name = f"load/{ld.name}"
        # a force in the recording's world, turned to Z up with the poses (base frame: sensing.pipeline.load)
        out[name] = Channel(ch.t_ns, ch.values[:, cols] * ld.scale @ C.T, unit="N", source=src,
                            fields=("fx", "fy", "fz"))
        gaps += [Gap(name, g.start_ns, g.end_ns, g.n_missing, g.reason) for g in src_gaps]
        roles[name] = src
    _check_lengths(m, positions)
    if keep_unassigned:
        used = set(m.channels())
        for name, ch in recording.channels.items():
            if name not in used and name not in out:
                out[name] = ch
                gaps += list(recording.gaps_of(name))
    meta = dict(recording.metadata)
    meta["manifest"] = m.to_dict()
    meta["roles"] = roles
    meta["up_axis"] = "z"
    return Recording(out, tuple(gaps), meta)


def _cluster_pose(m: Manifest, f: FrameRole, name: str, markers: list[Channel]) -> tuple[Channel, list[Gap]]:
    """The pose channel of a marker cluster (m, Z up): its layout fitted to the markers in every frame.

    The layout is ``marker_positions_m``; without it, the markers' mean positions over ``[arm]
    straight_s`` (seconds from the cluster's first sample) define it, with the origin at their
    centroid and the axes those of the world then (the straight stretch calibrates them to PCC).
    """
    from sensing.mocap.markers import MarkerCluster, cluster_poses, common_clock

    where = f"[frame.{f.index}]"
    labels = tuple(f"{name}/marker/{k}" for k in range(len(markers)))
    if len(labels) < 3:
        raise DataError(f"manifest {where}: {len(labels)} markers; a frame needs at least 3 non-collinear markers")
    rec = Recording(dict(zip(labels, markers)))
    if f.marker_positions_m:
        cluster = MarkerCluster(name, labels, np.asarray(f.marker_positions_m, dtype=np.float64))
    else:
        span = m.arm.straight_s
        if span is None:
            raise DataError(f"manifest {where}: markers without marker_positions_m; give the markers' positions "
                            "in the frame [m] or [arm] straight_s (a stretch where the arm is straight) to estimate them")
        t_ns, meas = common_clock(markers)
        t = (t_ns - t_ns[0]) * 1e-9
        inside = (t >= span[0]) & (t <= span[1])
        seen = inside & np.all(np.isfinite(meas[..., :3]), axis=(1, 2))
        if seen.sum() < 1:
            raise DataError(f"manifest {where}: no sample in [arm] straight_s = {list(span)} s sees every marker; "
                            "choose a stretch where all markers are seen or give marker_positions_m")
        cluster = MarkerCluster.from_reference(name, labels, meas[seen][..., :3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames where every marker is lost
        fitted = cluster_poses(rec, cluster, position_unit="m")
    pose = fitted.pose
    src = ",".join(ch.source for ch in markers)
    pose = Channel(pose.t_ns, pose.values, unit="m", source=src, fields=pose.fields, kind="pose")
    return pose, list(fitted.gaps)


def _check_lengths(m: Manifest, positions: Mapping[int, Channel]) -> None:
    """Median inter-frame distances against segment lengths: catches mm/m mix-ups (factor 20)."""
    lengths = m.arm.lengths_m
    if not lengths or len(positions) < 2:
        return
    idx = sorted(positions)
    for a, b in zip(idx[:-1], idx[1:]):
        pa, pb = positions[a], positions[b]
        if b > len(lengths):
            continue
        seg = float(sum(lengths[a:b]))
        pb_at_a = pb.resample(pa.t_ns)
        d = np.linalg.norm(pb_at_a - pa.values, axis=1)
        d = d[np.isfinite(d)]
        if d.size == 0:
            continue
        dist = float(np.median(d))
        ratio = dist / seg
        unit = m.units.position or "the channel's unit"
        head = (f"manifest: frames {a} and {b} are {dist:.4g} m apart (median) but segments {a + 1}..{b} are "
                f"{seg:.4g} m long ({ratio:.3g} times)")
        if ratio > 20:
            raise DataError(f"{head}: positions look like millimetres read as {unit}; set [units] position = "
                            '"mm" (or check [arm] lengths_m, in metres)')
        if ratio < 1 / 20:
            raise DataError(f"{head}: positions look like metres read as {unit}; set [units] position = "
                            '"m" (or check [arm] lengths_m, in metres)')

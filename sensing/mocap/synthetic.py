"""Lab-like recordings made from simulated (or analytic) planar arm runs, with known truth.

:func:`mocap_recording` turns the frames of a simulated planar arm (base and segment ends, given
at the simulator's rate) into what a motion-capture system and a command logger would have
written: 3D poses on a mocap clock with position and orientation noise and dropped frames, and
commands on their own clock.  Channel names follow what the MCAP reader produces for TF
(``"/tf/<child>"``, kind ``"pose"``) and a command topic (``"/commands"``, kind ``"command"``), so
the whole sensing path can be tested against the simulation's ``q``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from sensing.io.recording import Channel, Gap, Recording
from sensing.mocap.rotations import POSE_FIELDS, matrix_to_quat, rodrigues
from sysid.checks import as_array, check_positive
from sysid.errors import DataError, ParameterError, ShapeError

__all__ = ["mocap_recording", "EMBED_Y_UP"]

EMBED_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Columns: world images of the planar x, y and normal z axes for a y-up world (``z_up=False``):
the arm lies in the world x-z plane at y = 0 and its normal is world +y (up)."""


def _to_ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


def mocap_recording(
    t_s: np.ndarray,
    frames: np.ndarray,
    t_u: np.ndarray,
    u: np.ndarray,
    *,
    mocap_rate_hz: float = 100.0,
    command_rate_hz: float | None = 66.7,
    pos_noise_m: float = 3e-4,
    rot_noise_deg: float = 0.3,
    drop_fraction: float = 0.01,
    seed: int,
    frame_names: Sequence[str] | None = None,
    z_up: bool = True,
    extra_channels: Mapping[str, Channel] | None = None,
    command_unit: str = "unit",
    world_from_plane: np.ndarray | None = None,
    origin_m: Sequence[float] = (0.0, 0.0, 0.0),
    body_rotation: np.ndarray | None = None,
) -> Recording:
    """A motion-capture + command recording of a simulated planar arm.

    Parameters
    ----------
    t_s : (N,)
        Simulation output times [s], strictly increasing (a higher rate than the mocap's).
    frames : (N, n+1, 3, 3)
        Planar homogeneous transforms (base, then every segment end) in the arm's plane [m].
    t_u : (M,)
        Command times [s].
    u : (M, m)
        Commands (native unit), zero-order held between ``t_u``.
    mocap_rate_hz
        Mocap frame rate [Hz]; the clock starts at ``t_s[0]``.
    command_rate_hz
        Rate [Hz] at which the logger sampled the commands (zero-order hold of ``u``); ``None``
        keeps ``t_u``.
    pos_noise_m
        Standard deviation of the position noise per axis [m].
    rot_noise_deg
        Standard deviation of the orientation noise per axis [deg] (a random body-frame rotation,
        so it also tilts the frames slightly out of the plane, as real mocap does).
    drop_fraction
        Probability that a body is absent from a mocap frame (independently per body); dropped
        samples are absent from the channel (not NaN) and listed as gaps (reason ``"dropped"``).
    seed
        Seed of ``numpy.random.default_rng``.
    frame_names
        Child frame names (default ``base, end1, ..., endn``); channels are ``"/tf/<name>"``.
    z_up
        True: the arm lies in the world x-y plane (z = 0), normal +z.  False: a y-up world (as
        OptiTrack's), the arm in the x-z plane (y = 0) with normal +y (:data:`EMBED_Y_UP`).
    extra_channels
        More channels to include (e.g. sensor logs).
    command_unit
        Unit recorded for the commands.
    world_from_plane : (3, 3), optional
        Proper rotation whose columns are the world images of the planar x, y axes and of the
        plane normal (overrides ``z_up``): any base rotation, e.g. an arm hanging in a vertical
        plane.
    origin_m : (3,)
        World position of the planar origin [m].
    body_rotation : (3, 3) or (n+1, 3, 3), optional
        Constant rotation(s) ``B`` of the rigid bodies as the mocap program defines them: each
        recorded orientation is ``R_pcc @ B`` (default identity, the PCC convention); e.g. for
        bodies whose z axis is the tangent, ``B`` has rows x, y, z = PCC ``(y, z, x)``.

    Returns
    -------
    Recording
        Channels ``"/tf/<name>"`` (kind ``"pose"``, unit m, quaternions xyzw, body x along the
        backbone tangent and z along the plane normal) and ``"/commands"`` (kind ``"command"``).
    """
    from scipy.interpolate import CubicSpline

    t = as_array("t_s", t_s, (None,)).ravel()
    fr = as_array("frames", frames, (None, 3, 3), hint="planar homogeneous (N, n+1, 3, 3)")
    if fr.ndim != 4 or fr.shape[0] != t.size or fr.shape[1] < 2:
        raise ShapeError(f"frames: expected (N={t.size}, n+1, 3, 3) with n >= 1, got {fr.shape}")
    if t.size < 4 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
        raise DataError("t_s: needs at least 4 finite, strictly increasing times [s]")
    if not np.all(np.isfinite(fr)):
        raise DataError("frames: hold NaN/inf; give the simulator's complete output")
    tu = as_array("t_u", t_u, (None,)).ravel()
    uu = as_array("u", u)
    if uu.ndim == 1:
        uu = uu[:, None]
    if uu.ndim != 2 or uu.shape[0] != tu.size or tu.size == 0:
        raise ShapeError(f"u: expected (M={tu.size}, m) commands, got {np.shape(u)}")
    check_positive("mocap_rate_hz", mocap_rate_hz, unit="Hz")
    check_positive("pos_noise_m", pos_noise_m, strict=False, unit="m")
    check_positive("rot_noise_deg", rot_noise_deg, strict=False, unit="deg")
    if not 0.0 <= drop_fraction < 1.0:
        raise ParameterError(f"drop_fraction: expected 0 <= value < 1, got {drop_fraction!r}")
    n_frames = fr.shape[1]
    names = list(frame_names) if frame_names is not None else ["base"] + [f"end{i}" for i in range(1, n_frames)]
    if len(names) != n_frames or len(set(names)) != n_frames:
        raise ParameterError(f"frame_names: expected {n_frames} distinct names, got {names!r}")
    rng = np.random.default_rng(seed)

    # ---- interpolate onto the mocap clock (cubic: the simulator's output is smooth)
    theta = np.unwrap(np.arctan2(fr[..., 1, 0], fr[..., 0, 0]), axis=0)  # (N, F)
    data = np.concatenate([fr[..., 0, 2], fr[..., 1, 2], theta], axis=1)  # (N, 3F)
    t_m = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * mocap_rate_hz + 1e-9)) + 1) / mocap_rate_hz
    vals = CubicSpline(t, data, axis=0)(t_m)
    x, y, th = vals[:, :n_frames], vals[:, n_frames:2 * n_frames], vals[:, 2 * n_frames:]
    m_count = t_m.size
    pos = np.stack([x, y, np.zeros_like(x)], axis=-1)  # (Nm, F, 3)
    c, s = np.cos(th), np.sin(th)
    rot = np.zeros((m_count, n_frames, 3, 3))
    rot[..., 0, 0], rot[..., 0, 1], rot[..., 1, 0], rot[..., 1, 1] = c, -s, s, c
    rot[..., 2, 2] = 1.0
    embed = np.eye(3) if z_up else EMBED_Y_UP
    if world_from_plane is not None:
        embed = as_array("world_from_plane", world_from_plane, (3, 3))
        if not np.allclose(embed.T @ embed, np.eye(3), atol=1e-9) or np.linalg.det(embed) < 0:
            raise ParameterError("world_from_plane: expected a proper rotation matrix (orthonormal, det +1)")
    pos = pos @ embed.T + as_array("origin_m", origin_m, (3,))
    rot = embed @ rot
    if body_rotation is not None:
        rot = rot @ as_array("body_rotation", body_rotation, (3, 3))
    # ---- noise
    pos = pos + rng.normal(scale=pos_noise_m, size=pos.shape)
    eps = rng.normal(scale=np.deg2rad(rot_noise_deg), size=(m_count, n_frames, 3))
    rot = rot @ rodrigues(eps)
    quat = matrix_to_quat(rot)
    t_m_ns = _to_ns(t_m)

    channels: dict[str, Channel] = {}
    gaps: list[Gap] = []
    for j, name in enumerate(names):
        chan = f"/tf/{name}"
        keep = rng.random(m_count) >= drop_fraction
        poses = np.concatenate([pos[:, j], quat[:, j]], axis=1)
        channels[chan] = Channel(t_m_ns[keep], poses[keep], unit="m", source="/tf", fields=POSE_FIELDS,
                                 kind="pose")
        gaps += _dropped_gaps(chan, t_m_ns, ~keep)

    # ---- commands
    if command_rate_hz is not None:
        check_positive("command_rate_hz", command_rate_hz, unit="Hz")
        t_c = tu[0] + np.arange(int(np.floor((tu[-1] - tu[0]) * command_rate_hz + 1e-9)) + 1) / command_rate_hz
        idx = np.clip(np.searchsorted(tu, t_c + 1e-12, side="right") - 1, 0, tu.size - 1)
        u_c = uu[idx]
    else:
        t_c, u_c = tu, uu
    channels["/commands"] = Channel(_to_ns(t_c), u_c, unit=command_unit, source="/commands",
                                    fields=tuple(f"u{i + 1}" for i in range(u_c.shape[1])), kind="command")
    for k, ch in (extra_channels or {}).items():
        if k in channels:
            raise ParameterError(f"extra_channels: {k!r} clashes with a generated channel; rename it")
        channels[k] = ch
    gaps.sort(key=lambda g: (g.start_ns, g.channel))
    meta = {
        "reader": "sensing.mocap.synthetic.mocap_recording", "seed": int(seed), "mocap_rate_hz": float(mocap_rate_hz),
        "command_rate_hz": None if command_rate_hz is None else float(command_rate_hz),
        "pos_noise_m": float(pos_noise_m), "rot_noise_deg": float(rot_noise_deg),
        "drop_fraction": float(drop_fraction), "up_axis": "z" if z_up else "y",
        "plane_normal": list(map(float, embed[:, 2])), "frames": [f"/tf/{n}" for n in names],
    }
    return Recording(channels, tuple(gaps), meta)


def _dropped_gaps(chan: str, t_ns: np.ndarray, dropped: np.ndarray) -> list[Gap]:
    """Gaps for runs of dropped samples, bounded by the neighbouring kept sample times."""
    if not dropped.any():
        return []
    d = np.diff(np.r_[0, dropped.astype(np.int8), 0])
    out = []
    for s, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
        start = int(t_ns[s - 1]) if s > 0 else int(t_ns[s])
        end = int(t_ns[e]) if e < t_ns.size else int(t_ns[e - 1])
        out.append(Gap(chan, start, end, int(e - s), "dropped"))
    return out

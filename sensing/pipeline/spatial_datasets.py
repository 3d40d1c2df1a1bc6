"""The bundled spatial dataset ``sopra_sim``: a simulated SoPrA-like hanging trunk recorded as a lab would.

A two-segment pneumatic trunk with three chambers per segment
(:func:`sysid.model.spatial_params.sopra_like`) hangs from a mount whose base is turned arbitrarily
in the motion-capture world.  Its chambers get pressure steps and random pressure levels; the
simulator (:func:`sysid.simulate.spatial.simulate_spatial`) gives the poses of the base and of every
segment end, and :func:`spatial_mocap_recording` turns them into what a mocap system and a pressure
logger write: poses at 100 Hz on the mocap clock with 0.3 mm / 0.3 deg noise and 1 % dropped
frames, and the chamber pressure commands on their own 50 Hz clock.  The dataset registry
(:mod:`sensing.pipeline.datasets`) calls :func:`build_sopra_sim`, which writes the MCAP recordings,
the manifest (``[arm] model = "spatial"``, :mod:`sensing.io.manifest_spatial`), the truth
``truth.toml`` (a :class:`~sysid.model.spatial_params.SpatialArmParams` file) and returns what the
card says.

Every record starts at rest in the static equilibrium of its first command
(:func:`rest_configuration`): the arm hangs under gravity with its first pressures applied, as a lab
would start a record after the arm settled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Channel, Recording
from sensing.mocap.markers import gaps_from_mask
from sensing.mocap.rotations import POSE_FIELDS, matrix_to_quat, rodrigues
from sysid.checks import as_array, check_positive
from sysid.errors import DataError, ParameterError, ShapeError
from sysid.model.spatial_params import SpatialArmParams

__all__ = [
    "SOPRA_RECORDS",
    "SOPRA_WORLD_FROM_BASE",
    "SOPRA_ORIGIN_M",
    "rest_configuration",
    "spatial_mocap_recording",
    "sopra_truth",
    "sopra_record",
    "sopra_manifest",
    "build_sopra_sim",
]

MOCAP_RATE_HZ = 100.0
COMMAND_RATE_HZ = 50.0
POS_NOISE_M = 3e-4
ROT_NOISE_DEG = 0.3
DROP_FRACTION = 0.01
_SIM_RTOL, _SIM_ATOL = 1e-8, 1e-10
_SIM_METHOD = "rodas4"  # the truth is integrated tightly and pinned, so a new default never changes the bundled bytes
_COMMAND_DECIMALS = 3  # a pressure regulator's set point resolution, 1 mbar
_PRESSURE_MAX_BAR = 2.0


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == "y":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_HANGING = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # base x -> world -z, y -> x, z -> -y
SOPRA_WORLD_FROM_BASE = _rot("z", 35.0) @ _rot("x", 4.0) @ _rot("y", -2.5) @ _HANGING
"""``(3, 3)`` the base's orientation in the mocap world (z up): hanging (the backbone tangent, base
+x, points down) on a mount turned 35 deg about the vertical and tilted by 4 and 2.5 deg."""
SOPRA_ORIGIN_M = np.array([0.412, -0.173, 1.350])
"""``(3,)`` [m] the base's position in the mocap world."""
GRAVITY_WORLD = (0.0, 0.0, -9.81)
"""Gravity in the mocap world [m/s^2] (z up)."""

SOPRA_RECORDS: dict[str, dict[str, Any]] = {
    "step_1": {"kind": "step", "levels_bar": [1.2, 0.6, 0.0], "duration_s": 3.0, "seed": 5001},
    "step_2": {"kind": "step", "levels_bar": [0.0, 1.6, 0.8], "duration_s": 3.0, "seed": 5002},
    "step_3": {"kind": "step", "levels_bar": [2.0, 0.0, 1.0], "duration_s": 3.0, "seed": 5003},
    "random_1": {"kind": "random", "hold_s": 0.5, "duration_s": 6.0, "seed": 5101},
    "random_2": {"kind": "random", "hold_s": 0.5, "duration_s": 6.0, "seed": 5102},
}
"""The records of ``sopra_sim``: pressure steps at 0.5 s to ``levels_bar`` on the three chambers of
each segment (two chambers at a time, so that every step bends each segment in both dx and dy), and
random pressure levels in ``[0, 2]`` bar on all six chambers, new every ``hold_s``; ``seed`` seeds the
levels (``seed``) and the mocap noise (``seed + 50``)."""


# ============================================================================ truth and rest
def sopra_truth() -> SpatialArmParams:
    """The truth arm: :func:`~sysid.model.spatial_params.sopra_like` (2 segments) with gravity in its
    base frame, ``R_wb^T g_world`` for the turned mount :data:`SOPRA_WORLD_FROM_BASE`."""
    from sysid.model.spatial_params import sopra_like

    g = SOPRA_WORLD_FROM_BASE.T @ np.asarray(GRAVITY_WORLD)
    return sopra_like(2).replace(gravity=tuple(float(x) for x in np.round(g, 12)),
                                 name="SoPrA-like 2-segment trunk (sopra_sim truth)")


def rest_configuration(params: SpatialArmParams, u: Sequence[float], *, tol_m: float = 1e-13,
                       max_iter: int = 50) -> np.ndarray:
    """The static equilibrium ``G(q) + K q = A(q, gain u)`` of a spatial arm under held commands (Newton).

    Parameters
    ----------
    params
        The arm.
    u : (m,) [command unit]
        The held commands (the actuator filters have settled: effort = ``gain * u``).
    tol_m
        Stop when a Newton step is below this [m].
    max_iter
        Iterations before giving up.

    Returns
    -------
    numpy.ndarray
        ``(3n,)`` [m] the configuration at rest.

    Raises
    ------
    DataError
        Newton did not converge (an arm that buckles under its load, e.g. too soft for its weight).
    """
    from sysid.model.spatial import SpatialPCC

    arm = SpatialPCC(params)
    e = params.actuation.gain * np.asarray(as_array("u", u, (params.n_actuators,)), dtype=np.float64)
    q = np.zeros(params.n_q)
    k = params.stiffness_diagonal()
    for _ in range(max_iter):
        f = arm.gravity(q) + k * q - arm.actuation(q, e)
        jac = arm.gravity_jacobian(q) + np.diag(k) - arm.actuation_jacobians(q, e)[0]
        step = np.linalg.solve(jac, f)
        q = q - step
        if float(np.max(np.abs(step))) < tol_m:
            return q
    raise DataError(f"rest_configuration: no static equilibrium found in {max_iter} Newton steps; check the "
                    "stiffness against the weight and the commands")


# ============================================================================ mocap
def spatial_mocap_recording(
    t_s: np.ndarray,
    frames: np.ndarray,
    t_u: np.ndarray,
    u: np.ndarray,
    *,
    seed: int,
    world_from_base: np.ndarray | None = None,
    origin_m: Sequence[float] = (0.0, 0.0, 0.0),
    pos_noise_m: float = POS_NOISE_M,
    rot_noise_deg: float = ROT_NOISE_DEG,
    drop_fraction: float = DROP_FRACTION,
    command_channel: str = "/pressure/command",
    command_unit: str = "bar",
    frame_names: Sequence[str] | None = None,
    extra_channels: Mapping[str, Channel] | None = None,
) -> Recording:
    """A motion-capture + command recording of a simulated spatial arm, sampled at the frames' times.

    Parameters
    ----------
    t_s : (N,) [s]
        The mocap times (the simulator's output times), strictly increasing.
    frames : (N, n+1, 4, 4)
        Base and segment-end transforms in the arm's base frame (PCC convention: local x tangent).
    t_u : (M,) [s]
        Command sample times (the logger's clock).
    u : (M, m) [command unit]
        The commands, as logged.
    seed
        Seed of :func:`numpy.random.default_rng` (noise and dropped frames).
    world_from_base : (3, 3), optional
        The base's proper rotation in the mocap world (default identity).
    origin_m : (3,) [m]
        The base's position in the mocap world.
    pos_noise_m : [m]
        Position noise per axis (1 sigma).
    rot_noise_deg : [deg]
        Orientation noise per axis (1 sigma; a random body-frame rotation).
    drop_fraction
        Probability that a body is missing from a frame (independently per body): the sample is
        absent and listed as a gap (reason ``"dropped"``).
    command_channel, command_unit
        Name and unit of the command channel (one field per actuator).
    frame_names
        Child frame names (default ``base, end1, ..., endn``); channels ``"/tf/<name>"``, all
        written as one TF message per stamp.
    extra_channels
        More channels (e.g. the true configuration).

    Returns
    -------
    Recording
    """
    t = as_array("t_s", t_s, (None,)).ravel()
    fr = as_array("frames", frames, (None, 4, 4), hint="(N, n+1, 4, 4) homogeneous transforms")
    if fr.ndim != 4 or fr.shape[0] != t.size or fr.shape[1] < 2:
        raise ShapeError(f"frames: expected (N={t.size}, n+1, 4, 4) with n >= 1, got {fr.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(fr)):
        raise DataError("t_s, frames: need increasing times and finite frames (the simulator's complete output)")
    tu = as_array("t_u", t_u, (None,)).ravel()
    uu = np.asarray(u, dtype=np.float64)
    if uu.ndim != 2 or uu.shape[0] != tu.size:
        raise ShapeError(f"u: expected (M={tu.size}, m) commands, got {uu.shape}")
    check_positive("pos_noise_m", pos_noise_m, strict=False, unit="m")
    check_positive("rot_noise_deg", rot_noise_deg, strict=False, unit="deg")
    if not 0.0 <= drop_fraction < 1.0:
        raise ParameterError(f"drop_fraction: expected 0 <= value < 1, got {drop_fraction!r}")
    rot_wb = np.eye(3) if world_from_base is None else as_array("world_from_base", world_from_base, (3, 3))
    if not np.allclose(rot_wb.T @ rot_wb, np.eye(3), atol=1e-9) or np.linalg.det(rot_wb) < 0:
        raise ParameterError("world_from_base: expected a proper rotation matrix (orthonormal, det +1)")
    n_frames = fr.shape[1]
    names = list(frame_names) if frame_names is not None else ["base"] + [f"end{i}" for i in range(1, n_frames)]
    if len(names) != n_frames or len(set(names)) != n_frames:
        raise ParameterError(f"frame_names: expected {n_frames} distinct names, got {names!r}")
    rng = np.random.default_rng(seed)
    pos = fr[..., :3, 3] @ rot_wb.T + np.asarray(origin_m, dtype=np.float64)
    rot = rot_wb @ fr[..., :3, :3]
    pos = pos + rng.normal(scale=pos_noise_m, size=pos.shape)
    rot = rot @ rodrigues(rng.normal(scale=math.radians(rot_noise_deg), size=pos.shape))
    quat = matrix_to_quat(rot)
    t_ns = np.round(t * 1e9).astype(np.int64)
    channels: dict[str, Channel] = {}
    gaps = []
    for j, name in enumerate(names):
        chan = f"/tf/{name}"
        keep = rng.random(t.size) >= drop_fraction
        poses = np.concatenate([pos[:, j], quat[:, j]], axis=1)
        channels[chan] = Channel(t_ns[keep], poses[keep], unit="m", source="/tf", fields=POSE_FIELDS, kind="pose")
        gaps += gaps_from_mask(chan, t_ns, ~keep, "dropped")
    channels[command_channel] = Channel(np.round(tu * 1e9).astype(np.int64), uu, unit=command_unit,
                                        source=command_channel, fields=tuple(f"p{i + 1}" for i in range(uu.shape[1])),
                                        kind="command")
    for k, ch in (extra_channels or {}).items():
        if k in channels:
            raise ParameterError(f"extra_channels: {k!r} clashes with a generated channel; rename it")
        channels[k] = ch
    gaps.sort(key=lambda g: (g.start_ns, g.channel))
    meta = {"reader": "sensing.pipeline.spatial_datasets.spatial_mocap_recording", "seed": int(seed),
            "pos_noise_m": float(pos_noise_m), "rot_noise_deg": float(rot_noise_deg),
            "drop_fraction": float(drop_fraction), "up_axis": "z", "frames": [f"/tf/{n}" for n in names]}
    return Recording(channels, tuple(gaps), meta)


# ============================================================================ records
def _commands(spec: Mapping[str, Any], m: int) -> tuple[np.ndarray, np.ndarray]:
    from sysid.simulate.integrator import random_steps, step_commands

    if spec["kind"] == "step":
        amp = np.tile(np.asarray(spec["levels_bar"], dtype=np.float64), m // 3)  # the same in every segment
        t_u, u = step_commands(amp, t_step=0.5, duration=spec["duration_s"], rate_hz=COMMAND_RATE_HZ, m=m)
    else:
        t_u, u = random_steps(spec["duration_s"], COMMAND_RATE_HZ, spec["hold_s"], 0.0, _PRESSURE_MAX_BAR, m,
                              seed=spec["seed"])
    return t_u, np.round(u, _COMMAND_DECIMALS)


def sopra_record(name: str, truth: SpatialArmParams | None = None) -> Recording:
    """One record of ``sopra_sim`` (see :data:`SOPRA_RECORDS`), not yet rounded for storage.

    Parameters
    ----------
    name
        A key of :data:`SOPRA_RECORDS`.
    truth
        The arm (default :func:`sopra_truth`).

    Returns
    -------
    Recording
        ``/tf/base``, ``/tf/end1``, ``/tf/end2`` (poses), ``/pressure/command`` [bar] and
        ``/truth/q`` (the simulator's ``(dx, dy, dL)`` [m] at the mocap times).
    """
    from sysid.simulate.spatial import simulate_spatial

    if name not in SOPRA_RECORDS:
        raise ParameterError(f"record {name!r}: not one of {', '.join(SOPRA_RECORDS)}")
    spec = SOPRA_RECORDS[name]
    p = truth if truth is not None else sopra_truth()
    t_u, u = _commands(spec, p.n_actuators)
    q0 = rest_configuration(p, u[0])
    sim = simulate_spatial(p, t_u, u, spec["duration_s"], output_rate_hz=MOCAP_RATE_HZ, q0=q0,
                           rtol=_SIM_RTOL, atol=_SIM_ATOL, method=_SIM_METHOD)
    t_ns = np.round(sim.t * 1e9).astype(np.int64)
    fields = tuple(f"{k}{i + 1}" for i in range(p.n_segments) for k in ("dx", "dy", "dL"))
    truth_q = Channel(t_ns, sim.q, unit="m", source="simulator", fields=fields)
    return spatial_mocap_recording(sim.t, sim.frames(), t_u, u, seed=int(spec["seed"]) + 50,
                                   world_from_base=SOPRA_WORLD_FROM_BASE, origin_m=SOPRA_ORIGIN_M,
                                   extra_channels={"/truth/q": truth_q})


def sopra_manifest(truth: SpatialArmParams | None = None) -> str:
    """The manifest TOML of ``sopra_sim``: six pressure commands, three frames, the spatial ``[arm]``."""
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units

    p = truth if truth is not None else sopra_truth()
    a = p.actuation
    man = Manifest(
        commands=tuple(CommandRole(index=j, channel="/pressure/command", field=j, unit="bar")
                       for j in range(p.n_actuators)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}")
                     for j in range(p.n_segments + 1)),
        units=Units(position="m", up_axis="z"),
        arm=ArmGeometry(n_segments=p.n_segments, lengths_m=tuple(float(x) for x in p.lengths), tangent_axis="x",
                        model="spatial", chambers_per_segment=3,
                        chamber_first_angle_deg=float(np.degrees(a.angle_rad[0])),
                        chamber_radius_m=(float(a.radius_m[0]),), chamber_area_m2=(float(a.area_m2[0]),),
                        gravity_m_s2=GRAVITY_WORLD),
    )
    return man.to_toml()


def build_sopra_sim(out: Path, write_mcap: Callable[..., None]) -> dict[str, Any]:
    """Write the ``sopra_sim`` records, manifest and truth into ``out``; return the card's content.

    Parameters
    ----------
    out
        An empty folder.
    write_mcap
        ``(recording, path, layout=...)``: writes a recording as the bundled datasets store them
        (rounded to their fixed resolution, uncompressed MCAP; ``layout`` maps a channel to its
        message type, here ``/truth/q`` to ``Float32MultiArray``, which keeps the set small).

    Returns
    -------
    dict
        ``what``, ``how``, ``noise``, ``truth``, ``use`` (lists of lines) and ``roles`` (file ->
        what it is) for the dataset card.
    """
    truth = sopra_truth()
    roles = {}
    for name, spec in SOPRA_RECORDS.items():
        write_mcap(sopra_record(name, truth), out / f"{name}.mcap", layout={"/truth/q": "Float32MultiArray"})
        if spec["kind"] == "step":
            roles[f"{name}.mcap"] = (f"{spec['duration_s']:g} s: the chambers of both segments step to "
                                     f"{spec['levels_bar']} bar at t = 0.5 s")
        else:
            roles[f"{name}.mcap"] = (f"{spec['duration_s']:g} s: random pressures in [0, {_PRESSURE_MAX_BAR:g}] bar on "
                                     f"all chambers, new every {spec['hold_s']:g} s (seed {spec['seed']})")
    (out / "manifest.toml").write_text(sopra_manifest(truth), encoding="utf-8")
    extra = {"dataset": {"name": "sopra_sim", "records": {k: dict(v) for k, v in SOPRA_RECORDS.items()},
                         "world_from_base": SOPRA_WORLD_FROM_BASE.round(12).tolist(),
                         "base_origin_m": SOPRA_ORIGIN_M.tolist(), "gravity_world_m_per_s2": list(GRAVITY_WORLD),
                         "mocap_rate_hz": MOCAP_RATE_HZ, "command_rate_hz": COMMAND_RATE_HZ,
                         "position_noise_m": POS_NOISE_M, "rotation_noise_deg": ROT_NOISE_DEG,
                         "drop_fraction": DROP_FRACTION}}
    (out / "truth.toml").write_text(truth.to_toml(extra=extra), encoding="utf-8")
    roles["manifest.toml"] = ('manifest: `/pressure/command` fields 0-5 -> command/0-5 [bar], `/tf/base`, '
                              '`/tf/end1..2` -> frame/0-2, `[arm] model = "spatial"` with the chambers and gravity')
    roles["truth.toml"] = "the truth arm (a spatial params.toml) and the generation settings"
    g = truth.gravity_vector
    a = truth.actuation
    return {
        "what": ("A SoPrA-like pneumatic trunk, simulated: two 0.1 m segments with three chambers each, hanging from "
                 "a mount turned arbitrarily in the motion-capture world, driven by pressure steps on two chambers "
                 "of each segment and by random pressures on all six.  For identifying a spatial arm "
                 "(`softarm fit` with `[arm] model = \"spatial\"`) and validating it."),
        "how": ["`sysid.model.spatial_params.sopra_like(2)` with gravity turned into the base frame "
                "(`sensing.pipeline.spatial_datasets.sopra_truth`)",
                f"commands at {COMMAND_RATE_HZ:g} Hz, rounded to 1 mbar: `sysid.simulate.integrator.step_commands` "
                "(steps at 0.5 s) and `random_steps` (seeds 5101, 5102)",
                "each record starts at rest in the static equilibrium of its first command "
                "(`sensing.pipeline.spatial_datasets.rest_configuration`)",
                f"`sysid.simulate.spatial.simulate_spatial` (rtol {_SIM_RTOL:g}) with output at the mocap times",
                "`sensing.pipeline.spatial_datasets.spatial_mocap_recording` (seed = record seed + 50) turns the "
                "base and segment-end frames into noisy TF poses in the mocap world",
                "`sensing.io.write_mcap(..., compression='none')`"],
        "noise": [f"motion capture at {MOCAP_RATE_HZ:g} Hz: position noise {POS_NOISE_M * 1e3:g} mm (1 sigma per "
                  f"axis), orientation noise {ROT_NOISE_DEG:g}° (1 sigma per axis, a random body rotation), "
                  f"{100 * DROP_FRACTION:g} % of the frames of every body dropped at random (absent messages)",
                  f"pressure commands at {COMMAND_RATE_HZ:g} Hz in bar (exact, 1 mbar steps)",
                  "`/truth/q`: the simulator's noiseless (dx, dy, dL) [m] at the mocap times, as float32 (for "
                  "checks, not for fitting)"],
        "truth": [f"`truth.toml`: 2 segments, L0 = 0.1 m, d = {truth.chamber_distance[0]:g} m, 0.12 kg each at the "
                  "chord midpoint, bending stiffness 0.3 N m/rad, elongation stiffness 600 N/m, bending damping "
                  "0.01 N m s/rad, elongation damping 2 N s/m; chambers at 0, 120 and 240 deg, radius "
                  f"{a.radius_m[0]:g} m, area {a.area_m2[0]:g} m^2, gain {a.gain[0]:g} Pa/bar, gamma "
                  f"{a.gamma[0]:g} s, no dead time",
                  f"gravity in the base frame: ({g[0]:.4f}, {g[1]:.4f}, {g[2]:.4f}) m/s^2 (the world's "
                  f"{GRAVITY_WORLD} turned by the mount); the base frame in the world is in truth.toml "
                  "(`[dataset] world_from_base`, `base_origin_m`)",
                  "the bodies follow the PCC convention (local x along the backbone tangent)"],
        "use": ["fit: `softarm fit step_*.mcap random_*.mcap --manifest manifest.toml --mass-kg 0.12 --out fit/`",
                "validate: `softarm validate fit/params.toml random_2.mcap --manifest manifest.toml`",
                "Python: `sensing.pipeline.spatial_load.load_spatial_experiments([...], manifest)`"],
        "roles": roles,
    }

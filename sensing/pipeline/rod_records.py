"""Lab-like recordings of a simulated elastic rod (:class:`sysid.simulate.rod.RodArm`) hanging in a vertical plane.

:func:`write_rod_session` simulates the rod under each record's commands, records the base and every
segment's end as a motion-capture system would (:func:`sensing.mocap.synthetic.mocap_recording`:
100 Hz, 0.3 mm / 0.3 deg noise, 1 % dropped frames), writes each record as a ROS 2 MCAP file
(:func:`sensing.io.mcap_io.write_mcap`, stored at the bundled datasets' resolution), a manifest
and ``truth.toml`` (the PCC model with the rod's parameters, :meth:`RodArm.pcc_params`, with the
rod's own parameters beside it).  ``softarm fit`` and ``softarm validate`` read the folder as any
lab's.

Geometry
--------
The mocap world is z up.  The rod hangs in the world x-z plane from a base turned by
``base_angle_rad`` from straight down (positive towards world +x); its base frame is the mocap
frame ``/tf/base``, and gravity in that frame is ``9.81 (cos b, -sin b)`` [m/s^2]
(:func:`base_gravity`), which is what the fit needs as ``--gravity``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import ParameterError

__all__ = ["RodRecord", "RodSession", "base_gravity", "rod_manifest", "world_from_rod_plane", "write_rod_session"]

STANDARD_GRAVITY = 9.81
"""[m/s^2]"""


@dataclass(frozen=True)
class RodRecord:
    """One record to simulate: commands and length.

    Attributes
    ----------
    t_u : (M,) [s]
        Command times from 0.
    u : (M, n) [command unit]
        Commands, zero-order held.
    duration : float [s]
    seed : int
        Seed of the mocap noise and dropped frames.
    """

    t_u: np.ndarray
    u: np.ndarray
    duration: float
    seed: int


@dataclass(frozen=True)
class RodSession:
    """What :func:`write_rod_session` wrote.

    Attributes
    ----------
    folder : Path
    files : dict[str, Path]
        Record name -> its MCAP file.
    manifest : Path
    truth : Path
        ``truth.toml``: the PCC model with the rod's parameters and the rod's own.
    gravity : (2,) [m/s^2]
        Gravity in the base frame.
    true_q : dict[str, (t (T,) [s], q (T, n) [rad])]
        Each record's true segment bending angles at the simulator's output rate.
    """

    folder: Path
    files: dict[str, Path]
    manifest: Path
    truth: Path
    gravity: tuple[float, float]
    true_q: dict[str, tuple[np.ndarray, np.ndarray]]


def base_gravity(base_angle_rad: float) -> tuple[float, float]:
    """Gravity [m/s^2] in the base frame of a rod hanging from a base turned by ``base_angle_rad`` from down."""
    b = float(base_angle_rad)
    if not math.isfinite(b) or abs(b) >= math.pi / 2:
        raise ParameterError(f"base_angle_rad: expected |angle| < pi/2 (a hanging rod), got {base_angle_rad!r}")
    return STANDARD_GRAVITY * math.cos(b), -STANDARD_GRAVITY * math.sin(b)


def world_from_rod_plane(base_angle_rad: float) -> np.ndarray:
    """``(3, 3)`` columns: world images (z up) of the base frame's x, y and the plane normal."""
    b = float(base_angle_rad)
    x = np.array([math.sin(b), 0.0, -math.cos(b)])
    y = np.array([math.cos(b), 0.0, math.sin(b)])
    return np.stack([x, y, np.cross(x, y)], axis=1)


def rod_manifest(n_segments: int, lengths_m: Any, command_unit: str) -> str:
    """The manifest text of a rod session: ``/commands`` fields -> commands, ``/tf/base``, ``/tf/end<i>`` -> frames."""
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units

    man = Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit=command_unit) for j in range(n_segments)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(n_segments + 1)),
        units=Units(position="m", up_axis="z"),
        arm=ArmGeometry(n_segments=n_segments, lengths_m=tuple(float(v) for v in lengths_m)),
    )
    return man.to_toml()


def write_rod_session(
    rod: Any,
    out_dir: str | Path,
    records: Mapping[str, RodRecord],
    *,
    base_angle_rad: float = 0.0,
    output_rate_hz: float = 1000.0,
    rtol: float = 1e-8,
    force: bool = False,
) -> RodSession:
    """Simulate ``rod`` for every record and write the recordings, manifest and truth into ``out_dir``.

    Parameters
    ----------
    rod : RodArm
        The plant; its ``gravity`` is replaced by :func:`base_gravity` of ``base_angle_rad``.
    out_dir
        Output folder (written atomically; an existing one only with ``force``).
    records
        Record name (file stem) -> :class:`RodRecord`.
    base_angle_rad : [rad]
        Base rotation from straight down, ``|b| < pi/2``.
    output_rate_hz : [Hz]
        Simulator output rate (the mocap resamples it to 100 Hz).
    rtol
        Integrator tolerance.
    force
        Replace an existing ``out_dir``.

    Returns
    -------
    RodSession
    """
    from dataclasses import replace

    from sensing.io.mcap_io import write_mcap
    from sensing.mocap.synthetic import mocap_recording
    from sensing.pipeline.datasets import quantise_recording
    from sysid.fileio import atomic_dir
    from sysid.simulate.rod import simulate_rod

    if not records:
        raise ParameterError("records: give at least one record to simulate")
    g = base_gravity(base_angle_rad)
    rod = replace(rod, gravity=g)
    embed = world_from_rod_plane(base_angle_rad)
    out = Path(out_dir)
    files: dict[str, Path] = {}
    true_q: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    with atomic_dir(out, force=force) as tmp:
        for name, rec in records.items():
            sim = simulate_rod(rod, rec.t_u, rec.u, rec.duration, output_rate_hz=output_rate_hz, rtol=rtol)
            recording = mocap_recording(sim.t, sim.frames(), rec.t_u, rec.u, command_rate_hz=None,
                                        seed=int(rec.seed), world_from_plane=embed, command_unit=rod.command_unit)
            write_mcap(quantise_recording(recording), tmp / f"{name}.mcap", compression="none",
                       chunk_duration_s=None)
            files[name] = out / f"{name}.mcap"
            true_q[name] = (sim.t, sim.segment_angles())
        (tmp / "manifest.toml").write_text(rod_manifest(rod.n_segments, rod.lengths, rod.command_unit),
                                           encoding="utf-8")
        extra = {"rod": {
            "bending_stiffness_Nm2": rod.bending_stiffness.tolist(),
            "linear_density_kg_per_m": rod.linear_density.tolist(),
            "damping_time_s": rod.damping_time.tolist(), "links_per_segment": rod.links_per_segment,
            "base_angle_rad": float(base_angle_rad),
            "map": "k = EI/L, d = eta EI/L, mu = rho L (sysid.simulate.rod.RodArm.pcc_params)"}}
        (tmp / "truth.toml").write_text(rod.pcc_params(name="rod with its true parameters as PCC").to_toml(extra=extra),
                                        encoding="utf-8")
    return RodSession(folder=out, files=files, manifest=out / "manifest.toml", truth=out / "truth.toml",
                      gravity=g, true_q=true_q)

"""From recordings of a spatial arm to experiments: :func:`load_spatial_experiments`, :func:`spatial_prior`.

The spatial counterpart of :mod:`sensing.pipeline.load`, for manifests with ``[arm] model =
"spatial"`` (:mod:`sensing.io.manifest_spatial`).  Each recording is read through its manifest, the
frames of the base and the segment ends are turned into 000's ``q = (dx, dy, dL)`` per segment
(:func:`sensing.mocap.frames.configuration_from_recording` with ``model="3d"`` and ``d`` = the
chamber radius) and ``q`` into experiments with the RTS smoother
(:func:`sensing.mocap.estimate.experiment_from_recording`), exactly as the planar path does for its
curvatures.  The result is an :class:`~sensing.pipeline.load.ExperimentSet` whose ``q`` columns are
``dx1, dy1, dL1, dx2, ...`` [m]; its ``settings`` also hold the gravity in the arm's base frame:

Gravity
-------
The manifest gives gravity in the mocap world's axes as recorded (``[arm] gravity_m_s2``).  It is
turned like the positions by the ``[units] up_axis`` rotation ``C`` and into the base frame with the
base's measured orientation (``[frame.0]``, the mean rotation over each record, in the PCC
convention after the tangent axis or straight calibration): ``g_base = R_wb^T C g``.  The records of
one fit must agree on it within :data:`GRAVITY_AGREEMENT_DEG` (one mount); the fit uses their mean.
Without a ``[frame.0]`` the base is the mocap world itself.
"""

from __future__ import annotations

import math
import re
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sensing.io.recording import Recording
from sensing.mocap.estimate import DEFAULT_MAX_BRIDGE_S
from sensing.pipeline.load import MANIFEST_NAME, ExperimentSet
from sensing.pipeline.settings import Progress, say
from sysid.errors import DataError, FileFormatError, ParameterError
from sysid.identify.experiment import Experiment
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams

__all__ = [
    "GRAVITY_AGREEMENT_DEG",
    "PRESSURE_UNITS_PA",
    "is_spatial_manifest",
    "load_spatial_experiments",
    "spatial_prior",
    "spatial_actuation",
]

GRAVITY_AGREEMENT_DEG = 2.0
"""Largest angle [deg] between the base-frame gravity of two records of one fit."""

PRESSURE_UNITS_PA = {"Pa": 1.0, "hPa": 100.0, "kPa": 1e3, "MPa": 1e6, "mbar": 100.0, "bar": 1e5,
                     "psi": 6894.757293168}
"""Pascal per command unit for commands recorded as pressures; the prior gain (the fit identifies it)."""


def _manifest(m: Any) -> Any:
    from sensing.io.manifest import Manifest

    return m if isinstance(m, Manifest) else Manifest.load(m)


def _manifests(recordings: Sequence[Any], manifest: Any) -> list[Any]:
    """One manifest per recording: the one given, one per recording, or ``manifest.toml`` beside each."""
    for r in recordings:
        if not isinstance(r, Recording) and not Path(r).exists():
            raise FileFormatError(f"{r}: no such file; check the path")
    if manifest is None:
        out = []
        for r in recordings:
            cand = Path(r).parent / MANIFEST_NAME if not isinstance(r, Recording) else None
            if cand is None or not cand.is_file():
                raise DataError(f"{r}: no manifest; pass --manifest FILE (or put {MANIFEST_NAME} beside the recording)")
            out.append(_manifest(cand))
        return out
    if isinstance(manifest, (str, Path)) or not isinstance(manifest, Sequence):
        return [_manifest(manifest)] * len(recordings)
    ms = list(manifest)
    if len(ms) == 1:
        return [_manifest(ms[0])] * len(recordings)
    if len(ms) != len(recordings):
        raise ParameterError(f"manifest: {len(ms)} manifests for {len(recordings)} recordings; give one for all "
                             "or one per recording, in the same order")
    return [_manifest(m) for m in ms]


def is_spatial_manifest(manifest: Any) -> bool:
    """Whether a manifest (path, :class:`~sensing.io.manifest.Manifest`, or a list of them: the first)
    describes a spatial arm (``[arm] model = "spatial"``); ``None`` (no manifest given) is not."""
    if manifest is None:
        return False
    if isinstance(manifest, Sequence) and not isinstance(manifest, (str, Path)):
        if not manifest:
            return False
        manifest = manifest[0]
    return _manifest(manifest).arm.model == "spatial"


def _numbered(rec: Recording, prefix: str) -> list[str]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    found = sorted((int(m.group(1)), n) for n in rec.channels if (m := pat.match(n)))
    return [n for _, n in found]


def _per_segment(values: Sequence[float], n: int, key: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 1:
        return np.full(n, float(v[0]))
    if v.size != n:
        raise ParameterError(f"manifest [arm] {key}: {v.size} values for {n} segments; give one value or one per segment")
    return v


def spatial_actuation(arm: Any, n_segments: int, *, command_unit: str, gain: float | None = None,
                      gamma: float = 0.05) -> SpatialActuation:
    """The chambers of a manifest's spatial ``[arm]`` as a :class:`~sysid.model.spatial_params.SpatialActuation`.

    Parameters
    ----------
    arm
        The manifest's :class:`~sensing.io.manifest_roles.ArmGeometry` (``model = "spatial"``).
    n_segments
        Number of segments.
    command_unit
        The commands' unit.
    gain : [Pa per command unit]
        Every chamber's gain (default: :data:`PRESSURE_UNITS_PA` of the unit, else 1).
    gamma : [s]
        Every chamber's filter time constant.

    Returns
    -------
    SpatialActuation
        Command ``j`` drives chamber ``j % k`` of segment ``j // k + 1``.
    """
    k = int(arm.chambers_per_segment)
    if arm.chamber_angles_deg:
        ang = np.radians(np.asarray(arm.chamber_angles_deg, dtype=np.float64))
    else:
        first = math.radians(arm.chamber_first_angle_deg or 0.0)
        ang = first + 2.0 * math.pi * np.arange(k) / k
    radius = _per_segment(arm.chamber_radius_m, n_segments, "chamber_radius_m")
    area = _per_segment(arm.chamber_area_m2, n_segments, "chamber_area_m2")
    g = PRESSURE_UNITS_PA.get(command_unit, 1.0) if gain is None else float(gain)
    return SpatialActuation(kind="chamber", segment=tuple(int(i) for i in np.repeat(np.arange(1, n_segments + 1), k)),
                            angle_rad=np.tile(ang, n_segments), gain=g, gamma=gamma,
                            radius_m=np.repeat(radius, k), area_m2=np.repeat(area, k),
                            command_unit=command_unit or "unit")


def _commands_on_clock(rec: Recording, names: Sequence[str], t0_ns: int, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """The command channels on the union of their own stamps (seconds from ``t0_ns``), zero-order held."""
    stamps = np.unique(np.concatenate([rec[n].t_ns for n in names]))
    u = np.concatenate([rec[n].resample(stamps) for n in names], axis=1)
    t = (stamps - t0_ns) * 1e-9
    k0 = max(int(np.searchsorted(t, 1e-12, side="right")) - 1, 0)
    keep = np.arange(k0, int(np.searchsorted(t, t_end + 1e-12, side="right")))
    t, u = t[keep], u[keep]
    ok = np.all(np.isfinite(u), axis=1)
    t, u = t[ok], u[ok]
    if t.size == 0 or t[0] > 1e-9:
        raise DataError("commands do not cover the start of the experiment; check the command channels")
    t = t.copy()
    t[0] = min(t[0], 0.0)
    return t, u


def _exact(ch: Any, stamps_ns: np.ndarray) -> np.ndarray:
    out = np.full((stamps_ns.size, ch.values.shape[1]), np.nan)
    idx = np.clip(np.searchsorted(ch.t_ns, stamps_ns), 0, ch.t_ns.size - 1)
    hit = ch.t_ns[idx] == stamps_ns
    out[hit] = ch.values[idx[hit]]
    return out


def _base_pcc_rotation(rec: Recording, base: str, conf: Any, declared: str | None) -> np.ndarray | None:
    """``(3, 3)`` the mean world-from-base rotation in the PCC convention (None without a base pose)."""
    from scipy.spatial.transform import Rotation

    from sensing.mocap.conventions import tangent_rotation

    quat = rec[base].values[:, 3:7]
    quat = quat[np.all(np.isfinite(quat), axis=1)]
    if quat.shape[0] == 0:
        return None
    r_body = Rotation.from_quat(quat).mean().as_matrix()
    if conf.calibration is not None:
        pre = tangent_rotation(declared) if declared not in (None, "detect") else np.eye(3)
        return r_body @ pre @ conf.calibration[0]
    return r_body @ tangent_rotation(conf.tangent_axis)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0 if na == nb else 180.0
    return math.degrees(math.acos(float(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def load_spatial_experiments(
    recordings: str | Path | Recording | Sequence[str | Path | Recording],
    manifest: Any = None,
    *,
    smoother: str = "rts",
    max_bridge_s: float = DEFAULT_MAX_BRIDGE_S,
    min_duration_s: float = 1.0,
    names: Sequence[str] | None = None,
    progress: Progress | None = None,
    straight: tuple[float, float] | None = None,
    q_checks: str | None = None,
    measurement_var: float | Sequence[float] | None = None,
) -> ExperimentSet:
    """Read recordings of a spatial arm and turn them into experiments (see the module notes).

    Parameters
    ----------
    recordings
        Files (any format :func:`~sensing.io.read_recording` reads) or :class:`Recording` objects
        already holding the canonical channels (``command/<i>``, ``frame/<j>``).
    manifest
        One manifest (path or :class:`~sensing.io.manifest.Manifest`) for all, one per recording,
        or ``None``: ``manifest.toml`` beside each file.  ``[arm] model = "spatial"`` is required.
    smoother, max_bridge_s, min_duration_s, measurement_var
        As :func:`sensing.pipeline.load.load_experiments` (``measurement_var`` in [m^2]).
    names
        Experiment names per recording (default: the file stem).
    progress
        Called with one line per recording.
    straight : (t0_s, t1_s), optional
        A straight stretch [s from the first frame sample] for the body-to-PCC calibration
        (default: the manifest's ``[arm] straight_s``).
    q_checks
        ``"error"``, ``"warn"`` or ``"off"`` for the mocap -> q self-checks (default: the
        manifest's ``[arm] q_checks``, else ``"error"``).

    Returns
    -------
    ExperimentSet
        ``q`` (N, 3n) [m]; ``settings`` hold ``model = "spatial"``, ``gravity_base_m_s2`` (3,),
        ``gravity_per_record`` and ``chamber_distance_m`` (n,).

    Raises
    ------
    DataError, FileFormatError, ParameterError
        Unreadable files, a planar manifest, missing roles, records whose gravity disagrees.
    """
    from sensing.io import read_recording
    from sensing.io.manifest import up_axis_rotation
    from sensing.mocap.estimate import experiment_from_recording
    from sensing.mocap.frames import configuration_from_recording

    recs = [recordings] if isinstance(recordings, (str, Path, Recording)) else list(recordings)
    if not recs:
        raise ParameterError("recordings: give at least one recording")
    mans = _manifests(recs, manifest)
    labels = list(names) if names is not None else [
        Path(r).stem if not isinstance(r, Recording) else f"recording{k}" for k, r in enumerate(recs)]
    if len(labels) != len(recs):
        raise ParameterError(f"names: {len(labels)} names for {len(recs)} recordings")
    exps: list[Experiment] = []
    cmds: list[tuple[np.ndarray, np.ndarray]] = []
    meas: list[np.ndarray] = []
    srcs: list[str] = []
    inputs: list[Path] = []
    notes: list[str] = []
    occl: list[dict[str, Any]] = []
    gravity: dict[str, list[float]] = {}
    ell_all: tuple[float, ...] = ()
    d_all: np.ndarray | None = None
    for r, man, label in zip(recs, mans, labels):
        t0 = time.perf_counter()
        arm = man.arm
        if arm.model != "spatial":
            raise ParameterError(f"{label}: the manifest describes a planar arm; add [arm] model = \"spatial\" with "
                                 "its chambers (chambers_per_segment, chamber_radius_m, chamber_area_m2) and "
                                 "gravity_m_s2 for a spatial fit")
        ell = tuple(float(x) for x in arm.lengths_m)
        if not ell:
            raise ParameterError(f"{label}: manifest [arm] lengths_m missing; write lengths_m = [0.1, 0.1] (rest "
                                 "length of each segment in metres)")
        if ell_all and (len(ell) != len(ell_all) or not np.allclose(ell, ell_all)):
            raise DataError(f"{label}: segment lengths {list(ell)} differ from the other recordings' {list(ell_all)}; "
                            "fit recordings of one arm")
        ell_all = ell
        n = len(ell)
        d = _per_segment(arm.chamber_radius_m, n, "chamber_radius_m")
        if d_all is not None and not np.allclose(d, d_all):
            raise DataError(f"{label}: chamber radii differ from the other recordings'; fit recordings of one arm")
        d_all = d
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if isinstance(r, Recording):
                rec, src = r, label
            else:
                rec, src = read_recording(r, manifest=man), str(r)
                inputs.append(Path(r))
        notes += [f"{label}: {w.message}" for w in caught]
        frames = _numbered(rec, "frame/")
        cmd_names = _numbered(rec, "command/")
        if not cmd_names:
            raise DataError(f"{label}: no command channels; name them in the manifest ([command.0], ...)")
        m_want = n * int(arm.chambers_per_segment)
        if len(cmd_names) != m_want:
            raise DataError(f"{label}: {len(cmd_names)} commands for {n} segments x {arm.chambers_per_segment} chambers; "
                            f"the manifest needs [command.0] to [command.{m_want - 1}], chamber by chamber, segment "
                            "by segment")
        if len(frames) not in (n, n + 1):
            raise DataError(f"{label}: {len(frames)} frame channels for {n} segments; the manifest needs [frame.0] "
                            f"(base) to [frame.{n}] (tip)")
        span = straight if straight is not None else arm.straight_s
        conv: dict[str, Any] = {"tangent_axis": arm.tangent_axis or "detect",
                                "check": q_checks or arm.q_checks or "error"}
        if span:
            first = min(int(rec[f].t_ns[0]) for f in frames if rec[f].t_ns.size) * 1e-9
            conv["straight"] = (first + float(span[0]), first + float(span[1]))
        conf = configuration_from_recording(rec, frames, list(ell), model="3d", chamber_distance=d, **conv)
        rot = _base_pcc_rotation(rec, frames[0], conf, arm.tangent_axis) if len(frames) == n + 1 else np.eye(3)
        if rot is None:
            raise DataError(f"{label}: the base frame ({frames[0]}) has no valid orientation; gravity cannot be "
                            "turned into the base frame")
        g_world = up_axis_rotation(man.units.up_axis or "z") @ np.asarray(arm.gravity_m_s2, dtype=np.float64)
        gravity[label] = (rot.T @ g_world).tolist()
        rec_q = rec.with_channels(conf.channels(), conf.gaps)
        stretch = experiment_from_recording(rec_q, configuration="q", commands=cmd_names, smoother=smoother,
                                            max_bridge_s=max_bridge_s, min_duration_s=min_duration_s, name=label,
                                            measurement_var=measurement_var)
        med = np.round(1e3 * np.asarray(conf.consistency.median_m), 2).tolist()
        for e in stretch:
            e = Experiment(t=e.t, u=e.u, q=e.q, qd=e.qd, qdd=e.qdd, q_var=e.q_var, command_unit=e.command_unit,
                           source={**e.source, "file": src, "pcc_consistency_median_mm": med}, name=e.name)
            exps.append(e)
            cmds.append(_commands_on_clock(rec, cmd_names, int(e.source["t0_ns"]), float(e.t[-1])))
            grid = int(e.source["t0_ns"]) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
            meas.append(_exact(conf.q, grid))
            srcs.append(src)
        occl += [{"record": label, **ev} for ev in (stretch[0].source.get("occlusions") or [])]
        say(progress, f"read {label}: {len(stretch)} experiment(s), {sum(e.duration for e in stretch):.1f} s, "
                       f"gravity in the base frame {np.round(gravity[label], 3).tolist()} m/s^2 "
                       f"({time.perf_counter() - t0:.1f} s)")
    g_all = np.array(list(gravity.values()))
    g_mean = g_all.mean(axis=0)
    worst = max(_angle_deg(g, g_mean) for g in g_all)
    if worst > GRAVITY_AGREEMENT_DEG:
        bad = max(gravity, key=lambda k: _angle_deg(np.asarray(gravity[k]), g_mean))
        raise DataError(f"{bad}: gravity in the base frame is {worst:.1f} deg from the other records' (limit "
                        f"{GRAVITY_AGREEMENT_DEG:g} deg); fit records of one mount, or check [frame.0] and [units] "
                        "up_axis")
    settings = {"smoother": smoother, "max_bridge_s": max_bridge_s, "min_duration_s": min_duration_s,
                "lengths_m": list(ell_all), "model": "spatial", "gravity_base_m_s2": g_mean.tolist(),
                "gravity_per_record": gravity, "chamber_distance_m": np.asarray(d_all).tolist()}
    if measurement_var is not None:
        settings["measurement_var"] = np.atleast_1d(np.asarray(measurement_var, dtype=np.float64)).tolist()
    return ExperimentSet(tuple(exps), tuple(cmds), tuple(meas), tuple(inputs), tuple(srcs), ell_all, settings,
                         tuple(notes), (), tuple(occl))


def _static_stiffness(data: ExperimentSet, prior: SpatialArmParams) -> tuple[np.ndarray, np.ndarray] | None:
    """Bending and elongation stiffness per segment from the settled samples (``K q = A e - G(q)``).

    Samples where every rate is small (the arm at rest, its filters settled: effort = gain x command)
    give ``K q = A(gain u) - G(q)`` with the prior's gain; per segment the bending coordinates give
    ``k_b / d^2`` and ``dL`` gives ``k_e`` by least squares.  None when too few samples settle.
    """
    from sysid.model.spatial import SpatialPCC

    arm = SpatialPCC(prior)
    n, d = prior.n_segments, prior.chamber_distance
    qs, rhs = [], []
    for e, (t_u, u) in zip(data.experiments, data.commands):
        if e.qd is None:
            continue
        speed = np.max(np.abs(e.qd), axis=1)
        held = u[np.clip(np.searchsorted(t_u, e.t - 0.5, side="right") - 1, 0, len(t_u) - 1)]
        now = u[np.clip(np.searchsorted(t_u, e.t, side="right") - 1, 0, len(t_u) - 1)]
        quiet = (speed < np.quantile(speed, 0.3)) & np.all(held == now, axis=1)  # 0.5 s after the last change
        if quiet.sum() < 5:
            continue
        q = e.q[quiet]
        qs.append(q)
        rhs.append(arm.actuation(q, now[quiet] * prior.actuation.gain) - arm.gravity(q))
    if not qs:
        return None
    q, b = np.concatenate(qs), np.concatenate(rhs)
    kb, ke = np.empty(n), np.empty(n)
    for i in range(n):
        x, y = q[:, 3 * i:3 * i + 2].ravel(), b[:, 3 * i:3 * i + 2].ravel()
        kb[i] = float(x @ y / max(x @ x, 1e-300)) * d[i] ** 2
        x, y = q[:, 3 * i + 2], b[:, 3 * i + 2]
        ke[i] = float(x @ y / max(x @ x, 1e-300))
    if not (np.all(np.isfinite(kb)) and np.all(kb > 0) and np.all(np.isfinite(ke)) and np.all(ke > 0)):
        return None
    return kb, ke


def spatial_prior(
    data: ExperimentSet,
    manifest: Any,
    *,
    masses_kg: float | Sequence[float] | None = None,
    params: SpatialArmParams | str | Path | None = None,
    mass_model: str = "chord_midpoint",
    name: str = "identified by softarm fit",
) -> SpatialArmParams:
    """The arm the spatial fit starts from: geometry, masses, gravity and chambers known; the rest a first guess.

    Parameters
    ----------
    data
        From :func:`load_spatial_experiments` (lengths, gravity in the base frame, command unit).
    manifest
        The manifest (path or object) of the records: its chambers.
    masses_kg : [kg]
        Every segment's mass (one value or one per segment).
    params
        Instead: a spatial params.toml (or :class:`SpatialArmParams`) with geometry, masses and
        actuation; its lengths and actuator count must match.  Its gravity is replaced by the
        records' unless it has none and the manifest says none.
    mass_model
        Where each segment's mass sits (:data:`sysid.model.spatial_params.MASS_MODELS`).
    name
        The arm's name.

    Returns
    -------
    SpatialArmParams
        The stiffnesses are a static least-squares estimate from the settled samples (with the
        gain of the command unit, :data:`PRESSURE_UNITS_PA`), else 1 N m/rad and 1000 N/m; the
        damping gives a damping ratio of about 0.1; the filter time constant is 0.05 s.
    """
    n, m = data.n_segments // 3, data.n_actuators
    g = np.asarray(data.settings.get("gravity_base_m_s2", (0.0, 0.0, 0.0)), dtype=np.float64)
    grav = None if not np.any(g) else tuple(float(x) for x in g)
    if params is not None:
        p = params if isinstance(params, SpatialArmParams) else SpatialArmParams.load(params)
        if p.n_segments != n or p.n_actuators != m:
            raise ParameterError(f"arm: {p.n_segments} segments / {p.n_actuators} actuators, but the recordings have "
                                 f"{n} / {m}; use the arm's own params file")
        if data.lengths_m and not np.allclose(p.lengths, data.lengths_m, rtol=1e-6):
            raise ParameterError(f"arm: lengths {p.lengths.tolist()} m differ from the manifest's {list(data.lengths_m)} "
                                 "m; make them agree")
        p = p.replace(gravity=grav)
        if masses_kg is not None:
            p = p.replace(masses=np.broadcast_to(np.asarray(masses_kg, dtype=np.float64), (n,)).copy())
        return p
    if masses_kg is None:
        raise ParameterError("masses: the fit needs every segment's mass [kg] (it sets the arm's inertia and weight); "
                             "pass --mass-kg (one value or one per segment) or --arm PARAMS.toml")
    man = _manifest(manifest) if not hasattr(manifest, "arm") else manifest
    unit = data.command_unit if data.command_unit not in ("", "mixed") else "unit"
    act = spatial_actuation(man.arm, n, command_unit=unit)
    if act.n_actuators != m:
        raise ParameterError(f"the manifest's chambers ({act.n_actuators}) differ from the recorded commands ({m})")
    masses = np.broadcast_to(np.asarray(masses_kg, dtype=np.float64), (n,)).copy()
    d = np.asarray(data.settings.get("chamber_distance_m", act.radius_m[::max(m // n, 1)]), dtype=np.float64)
    p = SpatialArmParams(n_segments=n, lengths=np.asarray(data.lengths_m), chamber_distance=d, masses=masses,
                         bending_stiffness=1.0, elongation_stiffness=1000.0, bending_damping=0.01,
                         elongation_damping=1.0, actuation=act, gravity=grav, mass_model=mass_model, name=name)
    found = _static_stiffness(data, p)
    if found is not None:
        kb, ke = found
        lengths = np.asarray(data.lengths_m)
        # damping ratio ~0.1 of a segment's own mode (its mass at the chord middle, lever L/2)
        p = p.replace(bending_stiffness=kb, elongation_stiffness=ke,
                      bending_damping=0.2 * np.sqrt(kb * masses * (lengths / 2) ** 2),
                      elongation_damping=0.2 * np.sqrt(ke * masses))
    return p


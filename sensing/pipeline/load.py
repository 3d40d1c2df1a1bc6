"""From recordings to experiments: :func:`load_experiments`, :class:`ExperimentSet`, :func:`arm_guess`.

Loading is the first stage of ``softarm fit`` and ``softarm validate`` (see :mod:`sensing.pipeline`).

Measured versus smoothed configuration
--------------------------------------
Every experiment carries two versions of ``q``: the RTS-smoothed estimate
(:func:`sensing.mocap.estimate.experiment_from_recording`, ``Experiment.q``) and the configuration as
measured at each mocap frame (:attr:`ExperimentSet.measured_q`, NaN where a frame was dropped).
The fit uses the measured one by default (``FitSettings.q_source = "measured"``; dropped frames
take the smoothed value): its errors are independent from frame to frame, which the least-squares
intervals assume.  The smoothed estimate has errors correlated over the smoother's window; fitted
to it, the intervals came out about five times too narrow (95 % intervals of the gain ratios
missed the truth in most trials), while the estimates were about as good.  Validation compares
the model with the smoothed estimate (the best available picture of the true motion, so the fit %
measures model error) and also reports the fit against the raw measurement, whose noise floor is
``100 (1 - sigma / std(q))``.
"""

from __future__ import annotations

import math
import re
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sensing.io.recording import Recording
from sensing.mocap.estimate import DEFAULT_MAX_BRIDGE_S
from sensing.pipeline.settings import Progress, say
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.model.params import Actuation, ArmParams

__all__ = [
    "ExperimentSet",
    "arm_guess",
    "load_experiments",
    "piecewise_constant",
]

MANIFEST_NAME = "manifest.toml"
"""Manifest looked up beside a recording when none is given."""


@dataclass(frozen=True, eq=False)
class ExperimentSet:
    """Experiments read from recordings, with what the fit needs beside them.

    Attributes
    ----------
    experiments : tuple of Experiment
        One per gap-free stretch of every recording; ``q`` is the RTS estimate, ``qd``/``qdd``
        from the smoother, ``f_ext`` the known load (base frame [N]) where the manifest names one.
    commands : tuple of (t_u (N_u,) [s], u (N_u, m))
        Each experiment's commands on their own clock (seconds from the experiment's first
        sample), zero-order held; for :meth:`sysid.identify.arm.ArmIdentifier.fit`.
    measured_q : tuple of (N, n) arrays [rad]
        The configuration measured at each experiment sample (NaN where no frame was measured
        exactly then: dropped frames, or a clock that differs from the mocap's).
    inputs : tuple of Path
        Files read (for provenance and checksums).
    sources : tuple of str
        For every experiment, the input it came from.
    lengths_m : tuple of float
        Segment lengths [m] used to compute ``q``.
    settings : dict
        How the experiments were made (smoother, bridging, ...).
    notes : tuple of str
        Reader warnings and other remarks worth showing.
    actuator_outputs : tuple of (t (K,) [s], y (K, m)) or None
        Per experiment, the actuators' recorded outputs (manifest roles ``[actuator_output.<j>]``:
        chamber pressure, tendon force, servo position) on their own stamps, seconds on the
        experiment's clock; NaN in the column of an actuator whose output is not recorded.
        Empty: none anywhere.
    occlusions : tuple of dict
        Every split (an occlusion longer than ``max_bridge_s``) and every dropped piece (shorter
        than ``min_duration_s``) of every recording: ``record``, ``kind`` (``"split"`` or
        ``"dropped"``), ``start_s``, ``end_s`` [s from the recording's first mocap sample],
        ``duration_s`` and ``reason``.  The piece after a split starts from its measured state
        (``Experiment.source["initial_state"]``).
    """

    experiments: tuple[Experiment, ...]
    commands: tuple[tuple[np.ndarray, np.ndarray] | None, ...]
    measured_q: tuple[np.ndarray, ...]
    inputs: tuple[Path, ...] = ()
    sources: tuple[str, ...] = ()
    lengths_m: tuple[float, ...] = ()
    settings: Mapping[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    actuator_outputs: tuple[tuple[np.ndarray, np.ndarray] | None, ...] = ()
    occlusions: tuple[Mapping[str, Any], ...] = ()

    def __post_init__(self) -> None:
        n = len(self.experiments)
        if n == 0:
            raise DataError("no experiments: give at least one recording with commands and frames")
        if len(self.commands) != n or len(self.measured_q) != n:
            raise ParameterError("ExperimentSet: commands and measured_q need one entry per experiment")
        if self.sources and len(self.sources) != n:
            raise ParameterError("ExperimentSet: sources needs one entry per experiment")
        if self.actuator_outputs and len(self.actuator_outputs) != n:
            raise ParameterError("ExperimentSet: actuator_outputs needs one entry (or None) per experiment")
        if self.actuator_outputs and all(a is None for a in self.actuator_outputs):
            object.__setattr__(self, "actuator_outputs", ())
        shapes = {(e.n_segments, e.n_actuators) for e in self.experiments}
        if len(shapes) != 1:
            raise DataError(f"experiments disagree on (segments, actuators): {sorted(shapes)}; "
                            "fit recordings of one arm with the same manifest roles")
        for e, mq in zip(self.experiments, self.measured_q):
            if np.shape(mq) != e.q.shape:
                raise ShapeError(f"measured_q of {e.name!r}: expected {e.q.shape}, got {np.shape(mq)}")
        object.__setattr__(self, "settings", dict(self.settings))

    def __len__(self) -> int:
        return len(self.experiments)

    def __add__(self, other: ExperimentSet) -> ExperimentSet:
        if not isinstance(other, ExperimentSet):
            return NotImplemented
        if self.lengths_m and other.lengths_m and not np.allclose(self.lengths_m, other.lengths_m):
            raise DataError(f"the two sets use different segment lengths ({list(self.lengths_m)} vs "
                            f"{list(other.lengths_m)}); use one manifest [arm] for one arm")
        return ExperimentSet(
            experiments=self.experiments + other.experiments, commands=self.commands + other.commands,
            measured_q=self.measured_q + other.measured_q,
            inputs=tuple(dict.fromkeys(self.inputs + other.inputs)),
            sources=(self.sources or ("",) * len(self)) + (other.sources or ("",) * len(other)),
            lengths_m=self.lengths_m or other.lengths_m, settings={**other.settings, **self.settings},
            notes=self.notes + other.notes,
            actuator_outputs=(self.actuator_outputs or (None,) * len(self))
            + (other.actuator_outputs or (None,) * len(other)),
            occlusions=self.occlusions + other.occlusions,
        )

    @property
    def n_segments(self) -> int:
        """Number of segments ``n``."""
        return self.experiments[0].n_segments

    @property
    def actuators_with_outputs(self) -> list[int]:
        """Actuators (0-based) whose output is recorded in at least one experiment."""
        have = np.zeros(self.n_actuators, dtype=bool)
        for a in self.actuator_outputs:
            if a is not None:
                have |= np.any(np.isfinite(a[1]), axis=0)
        return np.flatnonzero(have).tolist()

    def actuator_records(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(t, y, t_u, u)`` of every experiment with recorded actuator outputs, for
        :func:`sysid.identify.actuator.fit_actuator_records`."""
        out = []
        for e, cmd, a in zip(self.experiments, self.commands, self.actuator_outputs or (None,) * len(self)):
            if a is None:
                continue
            t_u, u = cmd if cmd is not None else (e.t, e.u)
            out.append((a[0], a[1], t_u, u))
        return out

    @property
    def n_actuators(self) -> int:
        """Number of actuators ``m``."""
        return self.experiments[0].n_actuators

    @property
    def command_unit(self) -> str:
        """Unit of the commands (``"mixed"`` if the experiments disagree)."""
        units = {e.command_unit for e in self.experiments}
        return units.pop() if len(units) == 1 else "mixed"

    @property
    def n_known_load(self) -> int:
        """Experiments with a known external load."""
        return sum(1 for e in self.experiments if e.f_ext is not None and np.any(e.f_ext != 0))

    def with_measured_q(self) -> tuple[Experiment, ...]:
        """The experiments with ``q`` replaced by the measured configuration where there is one.

        Samples without a measurement (dropped frames) keep the smoothed value; their share is
        ``source["n_smoothed_q"]``.
        """
        out = []
        for e, mq in zip(self.experiments, self.measured_q):
            have = np.all(np.isfinite(mq), axis=1)
            q = np.where(have[:, None], mq, e.q)
            out.append(replace(e, q=q, source={**e.source, "q_source": "measured",
                                               "n_smoothed_q": int((~have).sum())}))
        return tuple(out)

    def occlusion_lines(self) -> list[str]:
        """One line per split or dropped piece (``occlusions``), for reports and messages."""
        from sensing.mocap.estimate import describe_occlusion

        return [f"{ev['record']}: {describe_occlusion(ev)}" for ev in self.occlusions]

    def rows(self) -> list[list[str]]:
        """One row per experiment: name, input, duration [s], samples, bridged samples, known load."""
        out = []
        srcs = self.sources or ("",) * len(self)
        for e, src in zip(self.experiments, srcs):
            load = "-"
            if e.f_ext is not None and np.any(e.f_ext != 0):
                f = np.median(e.f_ext, axis=0)
                load = f"({f[0]:.4g}, {f[1]:.4g}) N at segment {e.f_ext_point[0] + 1}, s = {e.f_ext_point[1]:.4g} m"
            out.append([e.name, Path(src).name if src else "-", f"{e.duration:.2f}", str(e.n_samples),
                        str(int(e.source.get("n_bridged", 0))), load])
        return out


def _manifests_for(recordings: Sequence[Any], manifest: Any) -> list[Any]:
    from sensing.io.manifest import Manifest
    from sensing.io.sessions import session_parts

    def load(m: Any) -> Any:
        return m if (m is None or isinstance(m, Manifest)) else Manifest.load(m)

    for r in recordings:
        if not isinstance(r, Recording) and not Path(r).exists() and session_parts(r) is None:
            raise FileFormatError(f"{r}: no such file or folder; check the path")
    if manifest is None:
        out = []
        for r in recordings:
            if isinstance(r, Recording):
                out.append(None)
                continue
            cand = (session_parts(r) or [Path(r)])[0].parent / MANIFEST_NAME
            if not cand.is_file():
                raise DataError(f"{r}: no manifest; pass --manifest FILE (or put {MANIFEST_NAME} beside the "
                                "recording); 'softarm inspect FILE --manifest-out draft.toml' writes a draft")
            out.append(Manifest.load(cand))
        return out
    if isinstance(manifest, (str, Path, Manifest)):
        m = load(manifest)
        return [m] * len(recordings)
    ms = list(manifest)
    if len(ms) == 1:
        return [load(ms[0])] * len(recordings)
    if len(ms) != len(recordings):
        raise ParameterError(f"manifest: {len(ms)} manifests for {len(recordings)} recordings; give one for all "
                             "or one per recording, in the same order")
    return [load(m) for m in ms]


def _numbered(rec: Recording, prefix: str) -> list[str]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    found = sorted((int(m.group(1)), n) for n in rec.channels if (m := pat.match(n)))
    return [n for _, n in found]


def _plane(man: Any) -> object:
    plane = None if man is None else man.arm.plane
    if plane is None:
        return "base"
    if isinstance(plane, str):
        return "auto"  # "detect"
    return tuple(float(x) for x in plane)


def _commands_on_clock(rec: Recording, names: Sequence[str], t0_ns: int, t_end: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The command channels on the union of their own stamps, seconds from ``t0_ns``, zero-order held."""
    stamps = np.unique(np.concatenate([rec[n].t_ns for n in names]))
    u = np.concatenate([rec[n].resample(stamps) for n in names], axis=1)
    t = (stamps - t0_ns) * 1e-9
    k0 = max(int(np.searchsorted(t, 1e-12, side="right")) - 1, 0)  # the command held at the first sample
    keep = np.arange(k0, int(np.searchsorted(t, t_end + 1e-12, side="right")))
    t, u = t[keep], u[keep]
    ok = np.all(np.isfinite(u), axis=1)
    if not ok.all():  # before every channel has its first sample
        t, u = t[ok], u[ok]
    if t.size == 0 or t[0] > 1e-9:
        raise DataError("commands do not cover the start of the experiment; check the command channels")
    t = t.copy()
    t[0] = min(t[0], 0.0)
    return t, u


def _base_rotation(rec: Recording, t_ns: np.ndarray) -> np.ndarray | None:
    """``(3, 3)`` world-from-base rotation (median over the experiment) or None without a base frame."""
    if "frame/0" not in rec.channels or rec["frame/0"].kind != "pose":
        return None
    from scipy.spatial.transform import Rotation

    quat = rec["frame/0"].resample(t_ns)[:, 3:7]
    quat = quat[np.all(np.isfinite(quat), axis=1)]
    if quat.shape[0] == 0:
        return None
    return Rotation.from_quat(quat).mean().as_matrix()


def piecewise_constant(t: np.ndarray, f: np.ndarray, *, rel_tol: float = 0.01,
                       noise_factor: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """A load cell's samples as a few held values: its noise merged, its steps kept.

    A new piece starts where two consecutive samples both differ from the running mean of the
    current piece by more than the tolerance in some component; each piece holds the mean of its
    samples.  The tolerance is the larger of ``noise_factor`` times the sample noise (estimated
    from the first differences, robustly: the median absolute deviation) and ``rel_tol`` times
    the largest force.  A held weight and its release become two pieces however noisy the cell;
    a ramp becomes a staircase with steps of about the tolerance.  (Each piece is one
    discontinuity for the simulations of the output-error fit: a noisy 1 kHz cell taken sample by
    sample would make every sample one.)

    Parameters
    ----------
    t : (K,) [s]
        Sample times, increasing.
    f : (K, c) [N]
        Force samples.
    rel_tol, noise_factor
        See above.

    Returns
    -------
    t_pieces : (P,) [s]
        Start of each piece (the first is ``t[0]``).
    f_pieces : (P, c) [N]
        The value held from each start to the next.
    """
    t = np.asarray(t, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)
    if f.shape[0] < 3:
        return t.copy(), f.copy()
    d = np.diff(f, axis=0)
    sigma = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / math.sqrt(2.0)
    tol = np.maximum(noise_factor * sigma, rel_tol * float(np.max(np.abs(f))))
    tol = np.where(tol > 0, tol, np.inf)
    starts, means = [0], []
    total, count = f[0].copy(), 1
    last = f.shape[0] - 1
    for k in range(1, f.shape[0]):
        mean = total / count
        if np.any(np.abs(f[k] - mean) > tol) and (k == last or np.any(np.abs(f[k + 1] - mean) > tol)):
            starts.append(k)
            means.append(mean)
            total, count = f[k].copy(), 1
        else:
            total += f[k]
            count += 1
    means.append(total / count)
    return t[np.array(starts)].copy(), np.array(means)


def _known_load(rec: Recording, man: Any, e: Experiment, notes: list[str]) -> Experiment:
    names = [n for n in rec.channels if n.startswith("load/")]
    if not names:
        return e
    if len(names) > 1:
        raise DataError(f"{e.name}: {len(names)} loads ({', '.join(names)}); one known point load per "
                        "recording is supported")
    name = names[0]
    role = None
    if man is not None:
        role = next((ld for ld in man.loads if f"load/{ld.name}" == name), None)
    if role is None:
        raise DataError(f"{name}: the manifest does not say where the load acts; add segment and "
                        "arc_length_m to its [load.<name>] table")
    t_ns = int(e.source["t0_ns"]) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
    f = rec[name].resample(t_ns)
    if not np.all(np.isfinite(f)):
        bad = float(e.t[np.flatnonzero(~np.all(np.isfinite(f), axis=1))[0]])
        raise DataError(f"{e.name}: {name} has no value at t = {bad:.3f} s of the experiment; record the load "
                        "over the whole run (or cut the recording to where it is known)")
    ch = rec[name]
    frame, segment, arc = _load_frame(rec, man, role, len(_numbered(rec, "frame/")) - 1)
    to_base = _load_to_base(rec, frame, t_ns, e.name)
    f = to_base(f, t_ns)
    # the same force on the load channel's own stamps (held from each to the next): a load released
    # between two frames is simulated as released then, not at the next frame
    t_f = e.t[0] + (ch.t_ns - t_ns[0]) * 1e-9
    f_own = to_base(ch.values, ch.t_ns)  # (fx, fy, fz): apply_manifest's load channels
    k0 = max(int(np.searchsorted(t_f, e.t[0], side="right")) - 1, 0)  # the value held at the first frame
    keep = np.arange(k0, int(np.searchsorted(t_f, e.t[-1], side="right")))
    keep = keep[np.all(np.isfinite(f_own[keep]), axis=1)]
    record = None
    if keep.size:
        t_rec, f_rec = piecewise_constant(t_f[keep], f_own[keep, :2])
        t_rec[0] = min(t_rec[0], e.t[0])
        record = (t_rec, f_rec)
    out_of_plane = float(np.max(np.abs(f[:, 2]))) if f.shape[1] > 2 else 0.0
    in_plane = float(np.max(np.linalg.norm(f[:, :2], axis=1)))
    if out_of_plane > 0.05 * max(in_plane, 1e-12):
        notes.append(f"{e.name}: the load has an out-of-plane component of up to {out_of_plane:.3g} N "
                     f"({100 * out_of_plane / max(in_plane, 1e-12):.0f} % of the in-plane force); only the "
                     "in-plane part acts on the planar model")
    return Experiment(t=e.t, u=e.u, q=e.q, qd=e.qd, qdd=e.qdd, q_var=e.q_var, command_unit=e.command_unit,
                      f_ext=f[:, :2], f_ext_point=(segment - 1, arc),
                      f_ext_record=record, source={**e.source, "load": name, "load_frame": frame}, name=e.name)


def _load_frame(rec: Recording, man: Any, role: Any, n_seg: int) -> tuple[str, int, float]:
    """``(axes, segment (1-based), arc length [m])`` of a load role; ``axes``: ``"world"``, ``"base"``
    or ``"frame/<j>"`` (the manifest frame named by the messages' ``header.frame_id``)."""
    kind = getattr(role, "frame", "world")
    if kind != "message":
        return kind, int(role.segment), float(role.arc_length_m)
    where = f"[load.{role.name}] frame = \"message\""
    fid = dict(rec.metadata.get("frame_ids", {}) or {}).get(role.channel or "")
    if not fid:
        raise DataError(f"{where}: the recording keeps no header.frame_id for {role.channel!r}; write frame = "
                        "\"world\" or \"base\" (the axes the force is given in)")
    for fr in man.frames:
        ch = fr.channel or ""
        if ch == fid or ch.endswith("/" + fid):
            j = int(fr.index)
            if not role.point_from_message:
                return f"frame/{j}", int(role.segment), float(role.arc_length_m)
            if j == 0:
                raise DataError(f"{where}: header.frame_id {fid!r} is the base, where no load can act; give "
                                "segment and arc_length_m")
            return f"frame/{j}", j, float(man.arm.lengths_m[j - 1]) if man.arm.lengths_m else 0.0
    names = ", ".join(fr.channel for fr in man.frames if fr.channel) or "none"
    raise DataError(f"{where}: header.frame_id {fid!r} names none of the manifest's frames ({names}); map it to "
                    "one of them or write frame = \"world\" or \"base\"")


def _load_to_base(rec: Recording, frame: str, t_ns: np.ndarray, label: str) -> Any:
    """A function ``(values (K, 3), stamps (K,) [ns]) -> (K, 3)``: the force turned into the base frame."""
    if frame == "base":
        return lambda v, _t: np.asarray(v, dtype=np.float64)
    rot = _base_rotation(rec, t_ns)  # median over the experiment
    if frame == "world":
        return lambda v, _t: np.asarray(v, dtype=np.float64) if rot is None else np.asarray(v) @ rot
    from scipy.spatial.transform import Rotation

    body = rec[frame]
    good = np.all(np.isfinite(body.values[:, 3:7]), axis=1)
    t_b, quat_b = body.t_ns[good], body.values[good, 3:7]
    if t_b.size == 0:
        raise DataError(f"{label}: the load's frame {frame} has no valid orientation; record it or write "
                        "frame = \"world\" or \"base\"")
    h_b = float(np.median(np.diff(t_b))) if t_b.size > 1 else 0.0

    def turn(v: np.ndarray, stamps: np.ndarray) -> np.ndarray:
        # the orientation of the nearest valid frame (a dropped frame takes its neighbour's: the
        # orientation changes little in one frame interval); NaN outside the frame's span
        st = np.asarray(stamps, dtype=np.int64)
        j = np.searchsorted(t_b, st)
        lo, hi = np.clip(j - 1, 0, t_b.size - 1), np.clip(j, 0, t_b.size - 1)
        i = np.where(np.abs(t_b[lo] - st) <= np.abs(t_b[hi] - st), lo, hi)
        ok = (st >= t_b[0] - h_b) & (st <= t_b[-1] + h_b)
        out = np.full(np.shape(v), np.nan)
        if ok.any():  # world = R_body f; base = R_base^T world
            w = Rotation.from_quat(quat_b[i[ok]]).apply(np.asarray(v, dtype=np.float64)[ok])
            out[ok] = w if rot is None else w @ rot
        return out

    if not np.all(np.isfinite(turn(np.zeros((t_ns.size, 3)), t_ns))):
        raise DataError(f"{label}: the load's frame {frame} is not measured over the whole run; record it or write "
                        "frame = \"world\" or \"base\"")
    return turn


def _actuator_outputs_on_clock(rec: Recording, m: int, e: Experiment) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``actuator_output/<j>`` channels on the union of their stamps within the experiment
    (seconds on its clock), NaN for actuators without one; None when there is none."""
    names = {j: f"actuator_output/{j}" for j in range(m) if f"actuator_output/{j}" in rec.channels}
    if not names:
        return None
    t0_ns = int(e.source["t0_ns"])
    t1_ns = t0_ns + int(round((e.t[-1] - e.t[0]) * 1e9))
    stamps = np.unique(np.concatenate([rec[n].t_ns for n in names.values()]))
    stamps = stamps[(stamps >= t0_ns) & (stamps <= t1_ns)]
    if stamps.size < 2:
        return None
    y = np.full((stamps.size, m), np.nan)
    for j, n in names.items():  # each channel at its own stamps only (no interpolation across clocks)
        y[:, j] = _exact_samples(rec[n], stamps)[:, 0]
    return e.t[0] + (stamps - t0_ns) * 1e-9, y


def _exact_samples(ch: Any, stamps_ns: np.ndarray) -> np.ndarray:
    """``(K, width)`` the channel's values at ``stamps_ns`` where it has a sample exactly then, else NaN."""
    out = np.full((stamps_ns.size, ch.values.shape[1]), np.nan)
    idx = np.clip(np.searchsorted(ch.t_ns, stamps_ns), 0, ch.t_ns.size - 1)
    hit = ch.t_ns[idx] == stamps_ns
    out[hit] = ch.values[idx[hit]]
    return out


def _measured_on_clock(q_ch: Any, e: Experiment) -> np.ndarray:
    grid_ns = int(e.source["t0_ns"]) + np.round((e.t - e.t[0]) * 1e9).astype(np.int64)
    return _exact_samples(q_ch, grid_ns)


def _convention_options(rec: Recording, frames: Sequence[str], man: Any, straight: tuple[float, float] | None,
                        q_checks: str | None) -> dict[str, Any]:
    """Plane, tangent axis, straight stretch (on the recording's clock) and check mode for mocap -> q."""
    arm = None if man is None else man.arm
    out: dict[str, Any] = {"plane": _plane(man), "tangent_axis": (arm.tangent_axis if arm is not None else None) or "detect",
                           "check": q_checks or (arm.q_checks if arm is not None else None) or "error"}
    span = straight if straight is not None else (arm.straight_s if arm is not None else None)
    if span:
        t0 = min(int(rec[f].t_ns[0]) for f in frames if rec[f].t_ns.size) * 1e-9
        out["straight"] = (t0 + float(span[0]), t0 + float(span[1]))
        if out["plane"] == "base":  # a calibration by the base's own axes would be circular
            out["plane"] = "auto"
    return out


def _input_paths(r: Any) -> list[str]:
    """The file(s) a recording argument names: a path, a session ``a+b``, or a Recording's own."""
    from sensing.io.sessions import session_parts

    if isinstance(r, Recording):  # what its reader recorded: a session's sources, the files, the path
        meta = r.metadata
        listed = [*(meta.get("sources") or []), *(meta.get("files") or [])]
        paths = [str(s["path"]) for s in listed if isinstance(s, Mapping) and s.get("path")]
        paths += [str(meta[k]) for k in ("path", "source") if isinstance(meta.get(k), str) and meta[k]]
        return list(dict.fromkeys(paths))
    return [str(p) for p in (session_parts(r) or [Path(r)])]


def _check_load_keys(mans: Sequence[Any], given: Sequence[Any]) -> None:
    """Every ``[load.<name>] file`` key of the manifests names one of the ``given`` recordings."""
    from sensing.io.manifest_roles import file_key_matches

    paths = [p for r in given for p in _input_paths(r)]
    for man in {id(m): m for m in mans if m is not None}.values():
        for ld in man.loads:
            if ld.file is not None and not any(file_key_matches(ld.file, p) for p in paths):
                names = ", ".join(dict.fromkeys(Path(p).name for p in paths)) or "none"
                raise DataError(f"manifest [load.{ld.name}] file = {ld.file!r} names none of the recordings given "
                                f"({names}); correct the file name or give that recording (--known-load FILE)")


def _check_step_signs(label: str, pieces: list[tuple[Any, Any, Any, Any]], mode: str, unit: str) -> None:
    """Raise (``mode="error"``) or warn when a segment clearly bends against its actuator's command
    steps (:func:`sensing.mocap.conventions.step_signs`); nothing when the steps are unclear."""
    from sensing.mocap.conventions import step_sign_failure, step_signs

    msg = step_sign_failure(step_signs(pieces), unit)
    if msg is None:
        return
    msg = f"{label}: {msg}; [arm] q_checks = \"warn\" (or --no-q-checks) goes on regardless"
    if mode == "error":
        raise DataError(msg)
    warnings.warn(msg, UserWarning, stacklevel=3)


def load_experiments(
    recordings: str | Path | Recording | Sequence[str | Path | Recording],
    manifest: Any = None,
    *,
    lengths: Sequence[float] | None = None,
    smoother: Literal["rts", "kalman", "savgol"] = "rts",
    max_bridge_s: float = DEFAULT_MAX_BRIDGE_S,
    min_duration_s: float = 1.0,
    names: Sequence[str] | None = None,
    progress: Progress | None = None,
    straight: tuple[float, float] | None = None,
    q_checks: str | None = None,
    measurement_var: float | Sequence[float] | None = None,
    check_load_files: Sequence[str | Path | Recording] | None = None,
) -> ExperimentSet:
    """Read recordings and turn them into experiments (the whole sensing path).

    Each recording is read (:func:`sensing.io.read_recording`), its manifest applied
    (:func:`sensing.io.manifest.apply_manifest`: roles ``command/<i>``, ``frame/<j>``,
    ``load/<name>``), the frames turned into ``q``
    (:func:`sensing.mocap.frames.configuration_from_recording`) and ``q`` into experiments with
    derivatives (:func:`sensing.mocap.estimate.experiment_from_recording`, one per gap-free stretch).
    A known load becomes ``Experiment.f_ext`` in the base frame, at the manifest's segment and
    arc length.

    Parameters
    ----------
    recordings
        Files (any format :func:`~sensing.io.read_recording` reads) or :class:`Recording` objects
        (raw with a manifest, or already holding the canonical channels).
    manifest
        One manifest (path or :class:`~sensing.io.manifest.Manifest`) for all recordings, one per
        recording, or ``None``: ``manifest.toml`` beside each file.
    lengths : (n,) [m]
        Segment lengths (default: the manifest's ``[arm] lengths_m``).
    smoother, max_bridge_s, min_duration_s
        Passed to :func:`~sensing.mocap.estimate.experiment_from_recording`: occlusions up to
        ``max_bridge_s`` [s] are bridged, longer ones split the record, pieces shorter than
        ``min_duration_s`` [s] are dropped; each split and dropped piece warns once and is listed
        in :attr:`ExperimentSet.occlusions`.
    names
        Experiment names per recording (default: the file stem).
    progress
        Called with one line per recording.
    straight : (t0_s, t1_s), optional
        A stretch where the arm is straight, seconds from the first frame sample of each recording
        (default: the manifest's ``[arm] straight_s``): body-to-PCC rotations are calibrated there.
    q_checks
        ``"error"``, ``"warn"`` or ``"off"``: what a failed mocap -> q self-check does (default:
        the manifest's ``[arm] q_checks``, else ``"error"``).  The manifest's ``[arm] tangent_axis``
        (default ``"detect"``) is passed on too.  Besides the checks of
        :func:`~sensing.mocap.frames.configuration_from_recording`, each record's segments must
        not clearly bend against their own actuator's command steps
        (:func:`~sensing.mocap.conventions.step_signs`; one actuator per segment, positive gains).
    measurement_var : [rad^2], one value or (n,)
        Noise variance of the measured ``q`` for the smoother (default: estimated per record by
        :func:`~sensing.mocap.estimate.measurement_variance`, on the actual stamps).
    check_load_files
        Other recordings that a manifest's ``[load.<name>] file`` key may name (e.g. the other
        records of a fit).  When given, a key naming none of them nor of ``recordings`` is refused
        (a misspelt name would leave its record without its load); ``None``: keys are not checked.
        A load keyed to a file is applied only to the recording read from it.

    Returns
    -------
    ExperimentSet

    Raises
    ------
    DataError, FileFormatError, ParameterError
        Unreadable files, missing roles or channels, unit mix-ups (one line, with the fix).
    """
    from sensing.io import read_recording
    from sensing.io.manifest import apply_manifest
    from sensing.io.sessions import read_session, session_parts
    from sensing.mocap.estimate import experiment_from_recording
    from sensing.mocap.frames import configuration_from_recording

    recs = [recordings] if isinstance(recordings, (str, Path, Recording)) else list(recordings)
    if not recs:
        raise ParameterError("recordings: give at least one recording")
    mans = _manifests_for(recs, manifest)
    if any(m is not None and m.arm.model == "spatial" for m in mans):
        raise ParameterError("the manifest describes a spatial arm ([arm] model = \"spatial\"), this path a planar one; "
                             "fit it with softarm fit (which routes it) and validate a spatial params.toml")
    if check_load_files is not None:
        _check_load_keys(mans, [*recs, *check_load_files])
    labels = list(names) if names is not None else [
        (Path(r).stem if not isinstance(r, Recording) else f"recording{k}") for k, r in enumerate(recs)]
    if len(labels) != len(recs):
        raise ParameterError(f"names: {len(labels)} names for {len(recs)} recordings")
    exps: list[Experiment] = []
    cmds: list[tuple[np.ndarray, np.ndarray]] = []
    meas: list[np.ndarray] = []
    outs: list[tuple[np.ndarray, np.ndarray] | None] = []
    srcs: list[str] = []
    inputs: list[Path] = []
    notes: list[str] = []
    ell_all: tuple[float, ...] = ()
    occl: list[dict[str, Any]] = []
    for r, man, label in zip(recs, mans, labels):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if isinstance(r, Recording):
                rec = apply_manifest(r, man.for_files(_input_paths(r))) if man is not None else r
                src = label
            else:
                parts = session_parts(r)  # a session of several files: a.c3d+b.mcap
                if parts is not None:
                    rec = read_session(parts, man)
                    inputs += parts
                else:
                    rec = read_recording(r, manifest=man) if man is not None else read_recording(r)
                    inputs.append(Path(r))
                src = str(r)
        notes += [f"{label}: {w.message}" for w in caught]
        ell = tuple(float(x) for x in lengths) if lengths is not None else (
            tuple(man.arm.lengths_m) if man is not None else ())
        if not ell:
            raise ParameterError(f"{label}: segment lengths unknown; add [arm] lengths_m to the manifest or pass "
                                 "lengths")
        if ell_all and (len(ell) != len(ell_all) or not np.allclose(ell, ell_all)):
            raise DataError(f"{label}: segment lengths {list(ell)} differ from the other recordings' "
                            f"{list(ell_all)}; fit recordings of one arm")
        ell_all = ell
        frames = _numbered(rec, "frame/")
        cmd_names = _numbered(rec, "command/")
        if not cmd_names:
            raise DataError(f"{label}: no command channels; name them in the manifest ([command.0], ...)")
        if len(frames) not in (len(ell), len(ell) + 1):
            raise DataError(f"{label}: {len(frames)} frame channels for {len(ell)} segments; the manifest needs "
                            f"[frame.0] (base) to [frame.{len(ell)}] (tip), or the segment ends only")
        conv = _convention_options(rec, frames, man, straight, q_checks)
        conf = configuration_from_recording(rec, frames, list(ell), **conv)
        med = np.round(1e3 * np.asarray(conf.consistency.median_m), 2).tolist()
        rec_q = rec.with_channels(conf.channels(), conf.gaps)
        stretch = experiment_from_recording(rec_q, configuration="q", commands=cmd_names, smoother=smoother,
                                            max_bridge_s=max_bridge_s, min_duration_s=min_duration_s, name=label,
                                            measurement_var=measurement_var)
        for e in stretch:
            e = Experiment(t=e.t, u=e.u, q=e.q, qd=e.qd, qdd=e.qdd, q_var=e.q_var, command_unit=e.command_unit,
                           source={**e.source, "file": src, "pcc_consistency_median_mm": med}, name=e.name)
            e = _known_load(rec, man, e, notes)
            exps.append(e)
            cmds.append(_commands_on_clock(rec, cmd_names, int(e.source["t0_ns"]), float(e.t[-1])))
            outs.append(_actuator_outputs_on_clock(rec, len(cmd_names), e))
            meas.append(_measured_on_clock(conf.q, e))
            srcs.append(src)
        if conv["check"] != "off":  # before the fit: does each segment follow its own command's steps?
            _check_step_signs(label, [(e.t, e.u, np.where(np.isfinite(mq), mq, e.q),  # smoothed where unmeasured
                                       e.source.get("measurement_var", np.nan))
                                      for e, mq in zip(exps[-len(stretch):], meas[-len(stretch):])],
                              conv["check"], stretch[0].command_unit)
        occl += [{"record": label, **ev} for ev in (stretch[0].source.get("occlusions") or [])]
        total = sum(e.duration for e in stretch)
        load = " with a known load" if stretch and stretch[-1].f_ext is not None else ""
        say(progress, f"read {label}: {len(stretch)} experiment(s), {total:.1f} s{load} "
                       f"({time.perf_counter() - t0:.1f} s)")
    settings = {"smoother": smoother, "max_bridge_s": max_bridge_s, "min_duration_s": min_duration_s,
                "lengths_m": list(ell_all)}
    if measurement_var is not None:
        settings["measurement_var"] = np.atleast_1d(np.asarray(measurement_var, dtype=np.float64)).tolist()
    return ExperimentSet(tuple(exps), tuple(cmds), tuple(meas), tuple(inputs), tuple(srcs), ell_all, settings,
                         tuple(notes), tuple(outs), tuple(occl))


def arm_guess(
    data: ExperimentSet,
    *,
    masses_kg: float | Sequence[float] | None = None,
    gravity: tuple[float, float] | None = None,
    params: ArmParams | str | Path | None = None,
    name: str = "identified by softarm fit",
) -> ArmParams:
    """The arm the fit starts from: everything that is *not* identified.

    Parameters
    ----------
    data
        The experiments (segment count, lengths, actuator count and command unit).
    masses_kg : [kg]
        Mass of every segment (one value or one per segment).  On a level plane without a known
        load the inertia these masses give is what fixes the absolute scale of stiffness,
        damping and gains, so a wrong mass shifts that (weak) scale.
    gravity : (gx, gy) [m/s^2]
        Gravity in the base frame (``None``: a level plane).
    params
        Instead: an :class:`ArmParams` (or its TOML file) with the geometry, masses, gravity and
        actuation layout (tendon routing); its lengths must match the experiments'.

    Returns
    -------
    ArmParams
        Its stiffness, damping, gains and time constants are not used by the fit (the grid
        search finds its own starting values); they are 1 N m/rad, 1 N m s/rad, 1e-4 per unit
        and 0.1 s only because ``ArmParams`` needs values.
    """
    n, m = data.n_segments, data.n_actuators
    if params is not None:
        p = params if isinstance(params, ArmParams) else ArmParams.load(params)
        if p.n_segments != n or p.n_actuators != m:
            raise ParameterError(f"arm: {p.n_segments} segments / {p.n_actuators} actuators, but the recordings "
                                 f"have {n} / {m}; use the arm's own params file")
        if data.lengths_m and not np.allclose(p.lengths, data.lengths_m, rtol=1e-6):
            raise ParameterError(f"arm: lengths {p.lengths.tolist()} m differ from the manifest's "
                                 f"{list(data.lengths_m)} m; make them agree")
        if masses_kg is not None:
            p = p.replace(masses=np.broadcast_to(np.asarray(masses_kg, dtype=np.float64), (n,)).copy())
        if gravity is not None:
            p = p.replace(gravity=tuple(float(g) for g in gravity))
        return p
    if masses_kg is None:
        raise ParameterError("masses: the fit needs every segment's mass [kg] (it sets the arm's inertia); pass "
                             "--mass-kg (one value or one per segment) or --arm PARAMS.toml")
    if m != n:
        raise ParameterError(f"{m} commands for {n} segments: the actuation is not one torque per segment; pass "
                             "--arm PARAMS.toml describing it (e.g. the tendon routing)")
    unit = data.command_unit if data.command_unit not in ("", "mixed") else "unit"
    masses = np.broadcast_to(np.asarray(masses_kg, dtype=np.float64), (n,)).copy()
    return ArmParams(n_segments=n, lengths=list(data.lengths_m), masses=masses, stiffness=1.0, damping=1.0,
                     actuation=Actuation(kind="segment_torque", gain=np.full(m, 1e-4), gamma=np.full(m, 0.1),
                                         command_unit=unit),
                     gravity=None if gravity is None else tuple(float(g) for g in gravity), name=name)

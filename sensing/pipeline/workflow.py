"""From recordings to identified arm parameters, and from parameters back to validation figures.

The library side of ``softarm fit`` and ``softarm validate`` (and of the fit stage of
``softarm demo``)::

    recordings + manifest ──load_experiments──► ExperimentSet ──fit_arm──► ArmFit ──write_fit_outputs──► out/
      (read_recording, apply_manifest,           (experiments,      (ArmIdentifier)     params.toml
       mocap → q, RTS smoother,                   commands on their                     report/{metrics.json,
       known loads → f_ext)                       own clock, raw q)                            summary.md,
                                                                                               report.html, *.png}
    params.toml + held-out recordings ──load_experiments──► validate_arm ──write_validation_outputs──► out/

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

Scale
-----
On a level plane step responses fix the ratios ``k/d`` and ``alpha/k`` sharply but the common
scale of stiffness, damping and gains only through the arm's small inertia
(:mod:`sysid.identify.identifiability`).  A recording with a known load (a ``[load.<name>]`` role in its
manifest: the force acts on ``segment`` at ``arc_length_m``) or a known stiffness
(``FitSettings.known_stiffness``) fixes it; with per-segment stiffness only a known load fixes
every segment's scale.  The load is simulated at its own channel's stamps
(``Experiment.f_ext_record``), so a load released between two frames is released when it was.

Actuator outputs
----------------
Where the manifest names every actuator's output (``[actuator_output.<j>]``: chamber pressure,
tendon force, servo position), :func:`fit_arm` fits each actuator's ``alpha/(gamma s + 1)^2`` from
command to output first and holds those ``gamma`` in the arm fit (``FitSettings.actuator_outputs``):
each segment's ``d/k`` then no longer trades off against its actuator's time constant.
"""

from __future__ import annotations

import json
import math
import re
import time
import tomllib
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sensing.io.recording import Recording
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError, SoftarmError
from sysid.identify.experiment import Experiment
from sysid.model.params import Actuation, ArmParams

if TYPE_CHECKING:  # pragma: no cover
    from sysid.identify.arm import ArmIdentifier
    from sysid.identify.results import FitResult
    from sysid.identify.validation import ValidationReport

__all__ = [
    "ArmFit",
    "ExperimentSet",
    "FitOutputs",
    "FitSettings",
    "ValidationOutputs",
    "arm_guess",
    "fit_arm",
    "grid_from_spec",
    "load_experiments",
    "measured_fit_percent",
    "piecewise_constant",
    "step_response_metrics",
    "validate_arm",
    "write_fit_outputs",
    "write_validation_outputs",
]

Progress = Callable[[str], None]
"""A function receiving one line per stage of long work (the CLI prints it on stderr)."""

MANIFEST_NAME = "manifest.toml"
"""Manifest looked up beside a recording when none is given."""


def _say(progress: Progress | None, msg: str) -> None:
    if progress is not None:
        progress(msg)


# ============================================================================ settings
def grid_from_spec(spec: Any, name: str = "grid") -> tuple[float, ...]:
    """Grid values [s] from a list, a number, ``"start:stop:count"``, ``"a,b,c"`` or ``{start, stop, count}``.

    Parameters
    ----------
    spec
        ``[0.05, 0.1, 0.2]``, ``0.1``, ``"0.02:0.4:20"`` (``count`` values evenly spaced from
        ``start`` to ``stop``, both included), ``"0.05,0.1"`` or a table
        ``{start = 0.02, stop = 0.4, count = 20}``.
    name
        Setting name for messages.

    Returns
    -------
    tuple of float
        Sorted, distinct, finite values >= 0.

    Raises
    ------
    ParameterError
        Anything else, with the accepted forms in the message.
    """
    forms = f'write {name} = [0.05, 0.1, 0.2], "0.02:0.4:20" (start:stop:count) or "0.05,0.1,0.2"'
    vals: list[float]
    try:
        if isinstance(spec, Mapping):
            extra = set(spec) - {"start", "stop", "count"}
            if extra or not {"start", "stop", "count"} <= set(spec):
                raise ParameterError(f"{name}: a table needs exactly start, stop and count; {forms}")
            vals = _linspace(spec["start"], spec["stop"], spec["count"], name, forms)
        elif isinstance(spec, str):
            text = spec.strip()
            if ":" in text:
                parts = text.split(":")
                if len(parts) != 3:
                    raise ParameterError(f"{name}: {spec!r} is not start:stop:count; {forms}")
                vals = _linspace(float(parts[0]), float(parts[1]), int(parts[2]), name, forms)
            else:
                vals = [float(x) for x in text.split(",") if x.strip()]
        elif isinstance(spec, (int, float)) and not isinstance(spec, bool):
            vals = [float(spec)]
        else:
            vals = [float(x) for x in spec]
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: cannot read {spec!r} ({err}); {forms}") from err
    if not vals or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ParameterError(f"{name}: expected one or more finite values >= 0 [s], got {spec!r}; {forms}")
    return tuple(sorted(set(vals)))


def _linspace(start: Any, stop: Any, count: Any, name: str, forms: str) -> list[float]:
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ParameterError(f"{name}: count must be an integer >= 1, got {count!r}; {forms}")
    return [float(v) for v in np.linspace(float(start), float(stop), int(count))]


_DEFAULT_GAMMA = tuple(float(v) for v in np.linspace(0.02, 0.4, 20))


@dataclass(frozen=True)
class FitSettings:
    """How :func:`fit_arm` identifies the arm (every field has a ``softarm fit`` option).

    Attributes
    ----------
    gamma_grid : [s]
        Candidate actuator time constants of the grid search (``--gamma-grid``).
    dead_time_grid : [s]
        Candidate dead times (``(0,)``: none; ``--dead-time-grid``).
    share_stiffness, share_damping
        One stiffness / damping for all segments (001's model) or one per segment
        (``--per-segment-stiffness``, ``--per-segment-damping``).
    share_gamma
        One actuator time constant for all actuators (identical actuators; ``--share-gamma``).
    share_dead_time
        One dead time for all actuators.
    known_stiffness : [N m/rad]
        A known stiffness (of segment ``known_segment``) fixing the absolute scale
        (``--known-stiffness``); ``None``: not known.
    known_damping : [N m s/rad]
        The same for the damping (``--known-damping``); at most one of the two.
    known_segment
        Segment (1-based) whose value is known, when stiffness/damping are per segment.
    q_source
        ``"measured"`` (fit the configuration measured at each frame; default) or ``"smoothed"``
        (fit the RTS estimate; its intervals are too narrow, see the module doc).
    n_refine
        Distinct best grid points refined by output error (``--n-refine``).
    max_nfev
        Function evaluations per refinement (``--max-nfev``).
    n_workers
        Threads for the simulations of a Jacobian.
    n_bootstrap
        Bootstrap refits over experiments for extra intervals (0: none).
    level
        Confidence level of the intervals.
    seed
        Seed of the bootstrap.
    initial_state
        ``"rest"`` (every record starts at rest) or ``"measured"``.
    swap_check
        Also refine from the "swapped" start and keep it if it fits better (``--no-swap-check``
        to skip).  With one torque per segment, each segment's response is close to
        ``1 / ((tau s + 1)(gamma s + 1)^2)`` with ``tau = d/k``: the step response fixes the sum
        ``tau + 2 gamma`` much better than which pole is the single one, and the cost has a second
        valley with ``tau`` and ``gamma`` exchanged.  For one of 13 random arms (per-segment
        stiffness) every grid start sat in the wrong valley (k/d off by +370 % to +560 %); the
        restart from ``gamma' = d/k``, ``d' = k gamma`` finds the other valley and the lower output
        error picks the right one.  Costs one more refinement.
    actuator_outputs
        ``"auto"``: where every actuator's output is recorded (``[actuator_output.<j>]`` roles),
        fit ``alpha_j / (gamma_j s + 1)^2`` from command to that output first
        (:func:`sysid.identify.actuator.fit_actuator_records`) and hold the arm fit's ``gamma_j`` at those
        values: the step responses then no longer have to tell ``d/k`` from ``gamma``.
        ``"off"``: ignore recorded outputs (``--actuator-outputs off``).
    """

    gamma_grid: tuple[float, ...] = _DEFAULT_GAMMA
    dead_time_grid: tuple[float, ...] = (0.0,)
    share_stiffness: bool = True
    share_damping: bool = True
    share_gamma: bool = False
    share_dead_time: bool = True
    known_stiffness: float | None = None
    known_damping: float | None = None
    known_segment: int = 1
    q_source: Literal["measured", "smoothed"] = "measured"
    n_refine: int = 2
    max_nfev: int = 60
    n_workers: int = 1
    n_bootstrap: int = 0
    level: float = 0.95
    seed: int = 0
    initial_state: Literal["rest", "measured"] = "rest"
    swap_check: bool = True
    actuator_outputs: Literal["auto", "off"] = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma_grid", grid_from_spec(self.gamma_grid, "gamma_grid"))
        object.__setattr__(self, "dead_time_grid", grid_from_spec(self.dead_time_grid, "dead_time_grid"))
        for name in ("share_stiffness", "share_damping", "share_gamma", "share_dead_time", "swap_check"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        for name in ("known_stiffness", "known_damping"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v) or v <= 0):
                raise ParameterError(f"{name}: expected a finite value > 0, got {v!r}")
        if self.known_stiffness is not None and self.known_damping is not None:
            raise ParameterError("known_stiffness and known_damping: give one scale reference, not both "
                                 "(the other follows from the sharp stiffness/damping ratio)")
        for name, low in (("known_segment", 1), ("n_refine", 1), ("max_nfev", 1), ("n_workers", 1),
                          ("n_bootstrap", 0), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ParameterError(f"{name}: expected an integer >= {low}, got {v!r}")
        if not (isinstance(self.level, (int, float)) and 0 < self.level < 1):
            raise ParameterError(f"level: expected a probability between 0 and 1, got {self.level!r}")
        if self.q_source not in ("measured", "smoothed"):
            raise ParameterError(f"q_source: expected 'measured' or 'smoothed', got {self.q_source!r}")
        if self.initial_state not in ("rest", "measured"):
            raise ParameterError(f"initial_state: expected 'rest' or 'measured', got {self.initial_state!r}")
        if self.actuator_outputs not in ("auto", "off"):
            raise ParameterError(f"actuator_outputs: expected 'auto' or 'off', got {self.actuator_outputs!r}")

    # ------------------------------------------------------------------ conversions
    @classmethod
    def keys(cls) -> list[str]:
        """The setting names (the keys of a settings file)."""
        return [f.name for f in fields(cls)]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: FitSettings | None = None) -> FitSettings:
        """Settings from a table (unknown keys refused); missing keys from ``base`` (or the defaults)."""
        if not isinstance(data, Mapping):
            raise ParameterError(f"fit settings: expected a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(cls.keys()))
        if unknown:
            raise ParameterError(f"fit settings: unknown key(s) {', '.join(unknown)}; "
                                 f"allowed: {', '.join(cls.keys())}")
        return replace(base if base is not None else cls(), **dict(data))

    @classmethod
    def load(cls, path: str | Path, *, base: FitSettings | None = None) -> FitSettings:
        """Settings from a TOML file: its ``[fit]`` table, or its top-level keys when it has none."""
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except OSError as err:
            raise FileFormatError(f"settings {p}: cannot read it ({err.strerror}); check the path") from err
        except tomllib.TOMLDecodeError as err:
            raise FileFormatError(f"settings {p}: not valid TOML ({err}); fix the line it names") from err
        table = doc.get("fit", doc)
        return cls.from_dict(table, base=base)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (for ``[settings]`` of params.toml and the report); ``None`` left out."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def scale_reference(self) -> Any:
        """The :class:`~sysid.identify.arm.ScaleReference` for the known value (or None)."""
        from sysid.identify.arm import ScaleReference

        if self.known_stiffness is not None:
            return ScaleReference("stiffness", float(self.known_stiffness), self.known_segment - 1)
        if self.known_damping is not None:
            return ScaleReference("damping", float(self.known_damping), self.known_segment - 1)
        return None

    def identifier(self, guess: ArmParams, progress: Progress | None = None,
                   fixed_gamma: np.ndarray | None = None, gamma_std: np.ndarray | None = None) -> ArmIdentifier:
        """The configured (unfitted) :class:`~sysid.identify.arm.ArmIdentifier` (``progress``: its stage
        lines; ``fixed_gamma`` (m,) [s]: actuator time constants held at known values)."""
        from sysid.identify.arm import ArmIdentifier

        if self.known_segment > guess.n_segments:
            raise ParameterError(f"known_segment: {self.known_segment} > {guess.n_segments} segments; use 1..n")
        fixed = fixed_gamma is not None
        return ArmIdentifier(
            guess, gamma_grid=np.asarray(fixed_gamma, dtype=np.float64)[:, None] if fixed else np.asarray(self.gamma_grid),
            dead_time_grid=np.asarray(self.dead_time_grid), fix_gamma=fixed, gamma_std=gamma_std if fixed else None,
            share_stiffness=self.share_stiffness, share_damping=self.share_damping,
            share_gamma=self.share_gamma and not fixed,
            share_dead_time=self.share_dead_time, n_refine=self.n_refine, scale_reference=self.scale_reference(),
            initial_state=self.initial_state, max_nfev=self.max_nfev, n_workers=self.n_workers,
            n_bootstrap=self.n_bootstrap, level=self.level, random_state=self.seed, keep_landscape=True,
            progress=progress,
        )

    def grid_points(self, n_actuators: int) -> int:
        """Number of grid points the search evaluates for ``n_actuators`` actuators."""
        g = len(self.gamma_grid) if self.share_gamma else len(self.gamma_grid) ** n_actuators
        t = len(self.dead_time_grid) if self.share_dead_time else len(self.dead_time_grid) ** n_actuators
        return g * t


# ============================================================================ experiments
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


    def load(m: Any) -> Any:
        return m if (m is None or isinstance(m, Manifest)) else Manifest.load(m)

    for r in recordings:
        if not isinstance(r, Recording) and not Path(r).exists():
            raise FileFormatError(f"{r}: no such file or folder; check the path")
    if manifest is None:
        out = []
        for r in recordings:
            if isinstance(r, Recording):
                out.append(None)
                continue
            cand = Path(r).parent / MANIFEST_NAME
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
    rot = _base_rotation(rec, t_ns)
    if rot is not None:
        f = f @ rot  # rows: R^T f, the force in the base frame
    # the same force on the load channel's own stamps (held from each to the next): a load released
    # between two frames is simulated as released then, not at the next frame
    ch = rec[name]
    t_f = e.t[0] + (ch.t_ns - t_ns[0]) * 1e-9
    f_own = ch.values  # (fx, fy, fz): apply_manifest's load channels
    if rot is not None:
        f_own = f_own @ rot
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
                      f_ext=f[:, :2], f_ext_point=(role.segment - 1, float(role.arc_length_m)),
                      f_ext_record=record, source={**e.source, "load": name}, name=e.name)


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


def load_experiments(
    recordings: str | Path | Recording | Sequence[str | Path | Recording],
    manifest: Any = None,
    *,
    lengths: Sequence[float] | None = None,
    smoother: Literal["rts", "kalman", "savgol"] = "rts",
    max_bridge_s: float = 0.1,
    min_duration_s: float = 1.0,
    names: Sequence[str] | None = None,
    progress: Progress | None = None,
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
        Passed to :func:`~sensing.mocap.estimate.experiment_from_recording`.
    names
        Experiment names per recording (default: the file stem).
    progress
        Called with one line per recording.

    Returns
    -------
    ExperimentSet

    Raises
    ------
    DataError, FileFormatError, ParameterError
        Unreadable files, missing roles or channels, unit mix-ups (one line, with the fix).
    """
    from sensing.mocap.estimate import experiment_from_recording
    from sensing.io import read_recording
    from sensing.io.manifest import apply_manifest
    from sensing.mocap.frames import configuration_from_recording

    recs = [recordings] if isinstance(recordings, (str, Path, Recording)) else list(recordings)
    if not recs:
        raise ParameterError("recordings: give at least one recording")
    mans = _manifests_for(recs, manifest)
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
    for r, man, label in zip(recs, mans, labels):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if isinstance(r, Recording):
                rec = apply_manifest(r, man) if man is not None else r
                src = label
            else:
                rec = read_recording(r, manifest=man) if man is not None else read_recording(r)
                src = str(r)
                inputs.append(Path(r))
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
        conf = configuration_from_recording(rec, frames, list(ell), plane=_plane(man))
        med = np.round(1e3 * np.asarray(conf.consistency.median_m), 2).tolist()
        rec_q = rec.with_channels(conf.channels(), conf.gaps)
        stretch = experiment_from_recording(rec_q, configuration="q", commands=cmd_names, smoother=smoother,
                                            max_bridge_s=max_bridge_s, min_duration_s=min_duration_s, name=label)
        for e in stretch:
            e = Experiment(t=e.t, u=e.u, q=e.q, qd=e.qd, qdd=e.qdd, q_var=e.q_var, command_unit=e.command_unit,
                           source={**e.source, "file": src, "pcc_consistency_median_mm": med}, name=e.name)
            e = _known_load(rec, man, e, notes)
            exps.append(e)
            cmds.append(_commands_on_clock(rec, cmd_names, int(e.source["t0_ns"]), float(e.t[-1])))
            outs.append(_actuator_outputs_on_clock(rec, len(cmd_names), e))
            meas.append(_measured_on_clock(conf.q, e))
            srcs.append(src)
        total = sum(e.duration for e in stretch)
        load = " with a known load" if stretch and stretch[-1].f_ext is not None else ""
        _say(progress, f"read {label}: {len(stretch)} experiment(s), {total:.1f} s{load} "
                       f"({time.perf_counter() - t0:.1f} s)")
    settings = {"smoother": smoother, "max_bridge_s": max_bridge_s, "min_duration_s": min_duration_s,
                "lengths_m": list(ell_all)}
    return ExperimentSet(tuple(exps), tuple(cmds), tuple(meas), tuple(inputs), tuple(srcs), ell_all, settings,
                         tuple(notes), tuple(outs))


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


# ============================================================================ fit
@dataclass(frozen=True, eq=False)
class ArmFit:
    """An identification and what it is worth.

    Attributes
    ----------
    params : ArmParams
        The identified arm.
    result : FitResult
        Intervals, ratio intervals, diagnostics, metrics, landscape (:mod:`sysid.identify.results`).
    estimator : ArmIdentifier
        The fitted estimator (``cost_landscape_``, ``grid_point_``, ``refinements_``).
    fit_report : ValidationReport
        The identified model simulated on the fit records (what the figures show; not a
        validation: use held-out records for that).
    settings : FitSettings
    seconds : float
        Wall time of the fit [s].
    warnings : tuple of str
        Weakly identified scale, intervals whose linearisation failed, poorly determined ratios.
    actuators : ActuatorFit or None
        The fit from commands to the recorded actuator outputs, when it was made
        (``FitSettings.actuator_outputs``); its time constants are the arm's.
    """

    params: ArmParams
    result: FitResult
    estimator: Any
    fit_report: ValidationReport
    settings: FitSettings
    seconds: float
    warnings: tuple[str, ...] = ()
    actuators: Any = None


def _fit_warnings(result: FitResult, settings: FitSettings, data: ExperimentSet | None) -> list[str]:
    out = []
    d = result.diagnostics
    if d.get("scale_weakly_identified"):
        hw = d.get("scale_ci_relative_half_width")
        extra = f" (95 % interval about +-{100 * hw:.0f} %)" if isinstance(hw, (int, float)) and math.isfinite(hw) else ""
        out.append("the absolute scale of stiffness, damping and gains is weakly identified" + extra + "; the ratios "
                   "k/d and alpha/k are sharp; add a known-load recording or --known-stiffness to fix it")
    if not settings.share_stiffness and (data is None or data.n_known_load == 0) and settings.known_stiffness is None:
        out.append("per-segment stiffness without a known load: each segment's absolute scale rests on the inertia "
                   "alone; add a known-load recording")
    chk = d.get("interval_check", {})
    bad = list(chk.get("unreliable", []) or [])
    if bad:
        out.append(f"the linearised intervals of {', '.join(bad[:8])}{' ...' if len(bad) > 8 else ''} do not "
                   "describe the cost well (curved or flat valley); treat them as rough or use --bootstrap")
    kd = result.ratio_intervals.get("stiffness_over_damping_per_s")
    if kd is not None:
        hw = np.asarray(kd.relative_half_width)
        wide = [i + 1 for i, h in enumerate(hw) if math.isfinite(h) and h > 0.10]
        if wide and not (settings.share_stiffness and settings.share_damping):
            out.append(f"k/d of segment(s) {wide} is poorly determined (95 % interval wider than +-10 %): each "
                       "segment's d/k trades off against its actuator time constant; add a known load held ~10 s "
                       "and then released (--known-load), a record with more command changes (random "
                       "steps), or --share-gamma for identical actuators")
    return out


def _swap_check(est: Any, guess: ArmParams, settings: FitSettings, exps: list[Experiment], cmds: Any,
                progress: Progress | None) -> tuple[Any, FitResult]:
    """Refine once more from the start with each segment's ``d/k`` and actuator ``gamma`` exchanged.

    Applies to one torque per segment (actuator ``j`` drives segment ``j``).  Returns the
    estimator and result with the lower output error; the result keeps the grid's landscape and
    records the check in ``diagnostics["swap_check"]``.
    """
    from sysid.identify.arm import ArmIdentifier

    p, res = est.params_, est.result_
    if p.actuation.kind != "segment_torque" or p.n_actuators != p.n_segments or "output_rms_rad" not in res.metrics:
        return est, res
    tau = np.asarray(p.damping / p.stiffness, dtype=np.float64)
    start = np.full(p.n_actuators, float(np.median(tau))) if settings.share_gamma else tau
    hi = 1.5 * max(float(np.max(settings.gamma_grid)), float(np.max(start))) + 1e-3
    _say(progress, f"fit: swap check, refining from gamma = d/k = {np.round(start, 3).tolist()} s")
    alt = ArmIdentifier(
        guess, gamma_grid=start[:, None] if not settings.share_gamma else start[:1],
        dead_time_grid=np.asarray(settings.dead_time_grid), share_stiffness=settings.share_stiffness,
        share_damping=settings.share_damping, share_gamma=settings.share_gamma,
        share_dead_time=settings.share_dead_time, n_refine=1, scale_reference=settings.scale_reference(),
        initial_state=settings.initial_state, gamma_bounds=(0.0, hi), max_nfev=settings.max_nfev,
        n_workers=settings.n_workers, n_bootstrap=settings.n_bootstrap, level=settings.level,
        random_state=settings.seed, keep_landscape=False,
        progress=None if progress is None else (lambda msg: progress(f"fit: swap check: {msg}")),
    )
    try:
        alt.fit(exps, commands=cmds)
    except SoftarmError as err:  # e.g. a positivity failure at that start: keep the grid's answer
        info = {"start_gamma_s": start.tolist(), "kept": "grid", "failed": str(err)}
        return est, replace(res, diagnostics={**res.diagnostics, "swap_check": info})
    a, b = float(res.metrics["output_rms_rad"]), float(alt.result_.metrics["output_rms_rad"])
    better = b < a * (1.0 - 1e-9)
    info = {"start_gamma_s": start.tolist(), "output_rms_rad_grid_start": a, "output_rms_rad_swapped_start": b,
            "kept": "swapped" if better else "grid"}
    _say(progress, f"fit: swap check: output RMS {1e3 * a:.4f} mrad (grid start) vs {1e3 * b:.4f} mrad (swapped): "
                   f"keeping the {'swapped' if better else 'grid'} start's result")
    if not better:
        return est, replace(res, diagnostics={**res.diagnostics, "swap_check": info})
    new = replace(alt.result_, landscape=res.landscape, settings=res.settings,
                  diagnostics={**alt.result_.diagnostics, "swap_check": info})
    alt.result_ = new
    alt.cost_landscape_, alt.landscape_axes_ = est.cost_landscape_, est.landscape_axes_
    alt.grid_point_ = est.grid_point_
    return alt, new


def fit_arm(
    data: ExperimentSet | Sequence[Experiment],
    guess: ArmParams,
    settings: FitSettings | None = None,
    *,
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    progress: Progress | None = None,
) -> ArmFit:
    """Identify stiffness, damping, actuator gains and time constants from experiments.

    Parameters
    ----------
    data
        An :class:`ExperimentSet` (from :func:`load_experiments`) or plain experiments (then
        ``commands`` may give their command records).
    guess
        The non-identified part of the arm (:func:`arm_guess`).
    settings
        :class:`FitSettings` (default: 001's procedure, shared stiffness and damping).
    progress
        Called with one line per stage (grid, each refinement, intervals, swap check) and, while a
        refinement runs, every 5 s with its simulation count and output RMS.

    Returns
    -------
    ArmFit

    Raises
    ------
    NotIdentifiableError
        The data cannot identify the asked parameters (no excitation, an actuator never commanded,
        a segment that never moves, ...); one line saying what would fix it.
    """
    from sysid.identify.validation import validate

    settings = settings or FitSettings()
    if isinstance(data, ExperimentSet):
        exps = list(data.with_measured_q()) if settings.q_source == "measured" else list(data.experiments)
        cmds = list(data.commands)
        dset: ExperimentSet | None = data
    else:
        exps = list(data)
        cmds = list(commands) if commands is not None else None
        dset = None
    m = guess.n_actuators
    t0 = time.perf_counter()
    act = _actuator_fit(dset, settings, progress) if dset is not None else None
    est = settings.identifier(guess, progress=None if progress is None else (lambda msg: progress(f"fit: {msg}")),
                              fixed_gamma=None if act is None else act.gamma,
                              gamma_std=None if act is None else act.gamma_std)
    dur = sum(e.duration for e in exps)
    if act is None:
        _say(progress, f"fit: {len(exps)} experiment(s), {dur:.1f} s; grid of {settings.grid_points(m):,} actuator "
                       f"time-constant points, then output-error refinement from the best {settings.n_refine}")
    else:
        _say(progress, f"fit: {len(exps)} experiment(s), {dur:.1f} s; time constants held at the actuator fit's, "
                       f"then output-error refinement")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        est.fit(exps, commands=cmds)
        res = est.result_
        _say(progress, f"fit: grid search and refinement done in {time.perf_counter() - t0:.1f} s "
                       f"({res.landscape.n_points:,} grid points in {res.landscape.seconds:.2f} s, "
                       f"{sum(r['nfev'] for r in est.refinements_)} refinement steps)")
        if settings.swap_check and act is None:  # with gamma known there is nothing to swap
            est, res = _swap_check(est, guess, settings, exps, cmds, progress)
    seconds = time.perf_counter() - t0
    _say(progress, f"fit: done in {seconds:.1f} s")
    rep = validate(est.params_, exps, commands=cmds, initial_state=settings.initial_state)
    warn = _fit_warnings(res, settings, dset)
    for w in warn:
        _say(progress, f"note: {w}")
    return ArmFit(params=est.params_, result=res, estimator=est, fit_report=rep, settings=settings,
                  seconds=seconds, warnings=tuple(warn), actuators=act)


def _actuator_fit(data: ExperimentSet, settings: FitSettings, progress: Progress | None) -> Any:
    """The command-to-output fit of every actuator, when ``settings`` and the data allow it."""
    if settings.actuator_outputs == "off" or not data.actuator_outputs:
        return None
    from sysid.identify.actuator import fit_actuator_records

    have = data.actuators_with_outputs
    if len(have) < data.n_actuators:
        missing = sorted(set(range(data.n_actuators)) - set(have))
        _say(progress, f"note: actuator outputs recorded for actuator(s) {[j + 1 for j in have]} only (not "
                       f"{[j + 1 for j in missing]}): the time constants are fitted with the arm instead")
        return None
    recs = data.actuator_records()
    act = fit_actuator_records(recs, dead_time_grid=np.asarray(settings.dead_time_grid), offset=True)
    _say(progress, f"fit: actuators from their recorded outputs ({len(recs)} record(s)): gamma = "
                   f"{np.round(act.gamma, 4).tolist()} s, output fit {np.round(act.fit_percent, 2).tolist()} %")
    return act


# ============================================================================ outputs
def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (int, str)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "to_dict"):
        return _jsonable(x.to_dict())
    return str(x)


def _write_json(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


def _fmt(x: Any, digits: int = 4) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "-" if not math.isfinite(v) else f"{v:.{digits}g}"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _parameter_rows(fit: ArmFit) -> list[list[str]]:
    p, res = fit.params, fit.result
    iv = res.intervals
    rows = []

    def add(label: str, key: str, values: np.ndarray, shared: bool) -> None:
        inter = iv.get(key)
        for i, v in enumerate(np.ravel(values)):
            if shared and i > 0:
                break
            ci = "-" if inter is None else f"{_fmt(inter.low[i])} .. {_fmt(inter.high[i])}"
            rows.append([label if shared or values.size == 1 else f"{label}[{i + 1}]", _fmt(v, 5), ci])

    s = fit.settings
    gain_key = next((k for k in iv if k.startswith("gain_")), "gain_Nm_per_unit")
    add("stiffness k [N m/rad]", "stiffness_Nm_per_rad", p.stiffness, s.share_stiffness)
    add("damping d [N m s/rad]", "damping_Nms_per_rad", p.damping, s.share_damping)
    unit = "N" if p.actuation.kind == "tendon" else "N m"
    add(f"gain alpha [{unit}/{p.actuation.command_unit}]", gain_key, p.actuation.gain, False)
    add("time constant gamma [s]", "gamma_s", p.actuation.gamma, s.share_gamma)
    if "dead_time_s" in iv:
        add("dead time [s]", "dead_time_s", p.actuation.dead_time, s.share_dead_time)
    for key, label in (("stiffness_over_damping_per_s", "k/d [1/s]"),
                       ("gain_over_stiffness_rad_per_unit", f"alpha/k [rad/{p.actuation.command_unit}]")):
        r = res.ratio_intervals.get(key)
        if r is None:
            continue
        shared = key.startswith("stiffness") and s.share_stiffness and s.share_damping
        for i in range(r.estimate.size):
            if shared and i > 0:
                break
            rows.append([label if shared or r.estimate.size == 1 else f"{label}[{i + 1}]", _fmt(r.estimate[i], 5),
                         f"{_fmt(r.low[i])} .. {_fmt(r.high[i])}"])
    return rows


def step_response_metrics(params: ArmParams, data: ExperimentSet,
                          predictions: Sequence[np.ndarray]) -> list[dict[str, Any]]:
    """002's step metrics (§4.2) of every single-step record, measured and as the model predicts.

    A record counts as a step when all its command changes happen at one instant and it carries
    no known load.  Per segment: rise time (10-90 %), settling time (2 % band), overshoot of the
    smoothed measured ``q`` and of the simulated ``q``, and the measured steady-state error against
    the model's static equilibrium under the final command.

    Parameters
    ----------
    params
        The identified arm.
    data
        The records (smoothed ``q`` and their commands).
    predictions
        Simulated ``q`` per experiment ``(N_e, n)`` [rad], e.g. ``ArmFit.fit_report.predictions``.

    Returns
    -------
    list of dict
        ``{"name", "t_step_s", "segments": [{"measured": {...}, "model": {...}}, ...]}`` per step record.
    """
    from sysid.identify.actuator import step_metrics_table
    from sysid.identify.arm import rest_state

    out = []
    for e, cmd, pred in zip(data.experiments, data.commands, predictions):
        if e.f_ext is not None and np.any(e.f_ext != 0):
            continue
        t_u, u = cmd if cmd is not None else (e.t, e.u)
        change = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1)) + 1
        if change.size != 1:
            continue
        t_step = float(t_u[change[0]])
        before = e.t < t_step
        if before.sum() < 3 or (e.t > t_step).sum() < 10:
            continue
        y0 = e.q[before].mean(axis=0)
        try:
            ref = rest_state(params, u[-1])
        except SoftarmError:
            continue
        meas = step_metrics_table(e.t, e.q, t_step, y0, ref)
        model = step_metrics_table(e.t, np.asarray(pred), t_step, np.asarray(pred)[before].mean(axis=0), ref)
        out.append({"name": e.name, "t_step_s": t_step,
                    "segments": [{"measured": a.to_dict(), "model": b.to_dict()} for a, b in zip(meas, model)]})
    return out


def _fit_figures(fit: ArmFit, exps: Sequence[Experiment], data: ExperimentSet | None = None) -> dict[str, Any]:
    from sensing.pipeline.report import plot_residuals
    from sysid.identify.plots import plot_cost_landscape, plot_intervals, plot_measured_vs_predicted

    figs: dict[str, Any] = {}
    preds = fit.fit_report.predictions
    figs["measured_vs_predicted"] = plot_measured_vs_predicted(
        exps, preds, title="fit records: measured q (dots), identified model (lines)")
    figs["residuals"] = plot_residuals(exps, preds, title="fit records: measured minus simulated q")
    est = fit.estimator
    m = fit.params.n_actuators
    pair = (0, 1) if (m >= 2 and not fit.settings.share_gamma and est.cost_landscape_ is not None
                      and fit.actuators is None) else None  # with gamma held there is no gamma grid to show
    figs["cost_landscape"] = plot_cost_landscape(fit.result.landscape, cost=est.cost_landscape_,
                                                 axes_names=est.landscape_axes_, pair=pair)
    figs["intervals"] = plot_intervals(fit.result)
    if fit.actuators is not None and data is not None:
        from sysid.identify.plots import plot_actuator_fit

        names = [e.name for e, a in zip(data.experiments, data.actuator_outputs) if a is not None]
        figs["actuators"] = plot_actuator_fit(fit.actuators, data.actuator_records(), labels=names,
                                              title="actuator outputs: recorded (dots), alpha/(gamma s + 1)^2 fit (lines)")
    return figs


@dataclass(frozen=True)
class FitOutputs:
    """Where :func:`write_fit_outputs` put things: the folder, ``params.toml``, ``report/``, every file."""

    folder: Path
    params: Path
    report: Path
    files: Mapping[str, Path]


def write_fit_outputs(
    out_dir: str | Path,
    fit: ArmFit,
    data: ExperimentSet | None = None,
    *,
    force: bool = False,
    extra_settings: Mapping[str, Any] | None = None,
    figures: bool = True,
) -> FitOutputs:
    """Write the fit into a new folder, atomically: ``params.toml`` and ``report/``.

    ``out_dir/params.toml`` (:func:`sysid.identify.results.write_params_toml`: the arm, provenance with the
    SHA-256 of every input, settings, metrics, intervals, diagnostics) and ``out_dir/report/``:
    ``metrics.json`` (everything in machine-readable form), ``summary.md`` (tables),
    ``report.html`` (self-contained, figures embedded), the figures ``measured_vs_predicted.png``,
    ``residuals.png``, ``cost_landscape.png``, ``intervals.png`` and ``timings.json`` (the wall
    times of the fit and of its grid [s]).  ``timings.json`` is the only file that differs between
    two runs with the same inputs and settings: the others hold no durations, and their time
    stamps follow ``SOURCE_DATE_EPOCH`` when it is set (:func:`sysid.fileio.output_time`).

    Parameters
    ----------
    out_dir
        Folder to create; built in a temporary sibling and moved into place when complete.
    fit
        From :func:`fit_arm`.
    data
        The experiments it was fitted on (inputs, per-record table).
    force
        Replace an existing folder (only once the new one is complete).
    extra_settings
        More settings to record (e.g. the command line).
    figures
        Draw the figures.

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    import sysid
    from sensing.pipeline.report import Report
    from sysid.fileio import atomic_dir, sha256_file
    from sysid.identify.plots import save_figure
    from sysid.identify.results import write_params_toml

    out = Path(out_dir)
    inputs = list(data.inputs) if data is not None else []
    exps = (list(data.with_measured_q()) if fit.settings.q_source == "measured" else list(data.experiments)) \
        if data is not None else []
    settings = {"fit": fit.settings.to_dict(), **({"estimation": dict(data.settings)} if data is not None else {}),
                **dict(extra_settings or {})}
    if fit.actuators is not None:  # where the time constants came from
        settings["actuator_fit"] = {**fit.actuators.to_dict(), "source": "recorded actuator outputs"}
    with atomic_dir(out, force=force) as tmp:
        write_params_toml(tmp / "params.toml", fit.result, inputs=inputs, settings=settings)
        rep_dir = tmp / "report"
        rep_dir.mkdir()
        files = {"params.toml": out / "params.toml"}
        res = fit.result
        steps = step_response_metrics(fit.params, data, fit.fit_report.predictions) if data is not None else []
        metrics = {
            "softarm_version": sysid.__version__,
            "params": fit.params.to_toml_dict(),
            "metrics": res.metrics,
            "intervals": {k: v.to_dict() for k, v in res.intervals.items()},
            "ratio_intervals": {k: v.to_dict() for k, v in res.ratio_intervals.items()},
            "bootstrap_intervals": {k: v.to_dict() for k, v in res.bootstrap_intervals.items()},
            "diagnostics": res.diagnostics,
            "landscape": res.landscape.to_dict() if res.landscape is not None else None,
            "grid_point": fit.estimator.grid_point_,
            "refinements": [{k: v for k, v in r.items() if k != "start"} for r in fit.estimator.refinements_],
            "fit_records": fit.fit_report.to_dict(),
            "step_metrics": steps,
            "warnings": list(fit.warnings),
            "actuator_fit": fit.actuators.to_dict() if fit.actuators is not None else None,
            "settings": settings,
            "inputs": [{"file": str(p), "sha256": sha256_file(p)} for p in inputs],
            "experiments": [dict(zip(["name", "file", "duration_s", "samples", "bridged", "known_load"], r))
                            for r in (data.rows() if data is not None else [])],
            "notes": list(data.notes) if data is not None else [],
        }
        _write_json(rep_dir / "metrics.json", metrics)
        files["metrics.json"] = out / "report" / "metrics.json"
        _write_json(rep_dir / "timings.json", {
            "note": "wall-clock durations of this run [s]; they differ from run to run, unlike the other files",
            "fit_s": fit.seconds,
            "grid_s": res.landscape.seconds if res.landscape is not None else None,
        })
        files["timings.json"] = out / "report" / "timings.json"
        param_rows = _parameter_rows(fit)
        fr = fit.fit_report
        seg_rows = [[str(i + 1), _fmt(1e3 * fr.rmse[i], 3), _fmt(fr.fit_percent[i], 4)] for i in range(fr.rmse.size)]
        lines = [f"# softarm fit ({sysid.__version__})", "",
                 f"{len(fit.estimator.refinements_)} output-error refinement(s) from the best grid point(s) "
                 "(wall times in timings.json).", "", "## Identified parameters (95 % intervals)", "",
                 _md_table(["parameter", "value", "interval"], param_rows), "",
                 "## Fit records: simulated versus measured q", "",
                 _md_table(["segment", "RMSE [mrad]", "fit [%]"], seg_rows), ""]
        if fit.actuators is not None:
            a = fit.actuators
            act_rows = [[str(j + 1), _fmt(a.gain[j], 5), _fmt(a.offset[j], 5), _fmt(a.gamma[j], 4),
                         _fmt(a.dead_time[j], 3), _fmt(a.fit_percent[j], 4)] for j in range(a.gain.size)]
            lines += ["## Actuators, from their recorded outputs (time constants held in the arm fit)", "",
                      _md_table(["actuator", "gain [output/command]", "offset [output]", "gamma [s]",
                                 "dead time [s]", "fit [%]"], act_rows), ""]
        step_rows = [[st["name"], str(i + 1),
                      f"{_fmt(g['measured']['rise_time_s'], 3)} / {_fmt(g['model']['rise_time_s'], 3)}",
                      f"{_fmt(g['measured']['settling_time_s'], 3)} / {_fmt(g['model']['settling_time_s'], 3)}",
                      f"{_fmt(g['measured']['overshoot_percent'], 2)} / {_fmt(g['model']['overshoot_percent'], 2)}",
                      _fmt(g["measured"]["steady_state_error_percent"], 2)]
                     for st in steps for i, g in enumerate(st["segments"])]
        if step_rows:
            lines += ["## Step responses, measured / model (002 §4.2)", "",
                      _md_table(["record", "segment", "rise 10-90 % [s]", "settling 2 % [s]", "overshoot [%]",
                                 "steady-state error vs model [%]"], step_rows), "",
                      "Measured figures come from the smoothed q and carry its noise: where the noise is near 2 % "
                      "of the step, the settling time and the overshoot are inflated; the model's are noise-free.", ""]
        if data is not None:
            lines += ["## Experiments", "", _md_table(["name", "file", "duration [s]", "samples", "bridged",
                                                        "known load"], data.rows()), ""]
        if fit.warnings:
            lines += ["## Warnings", ""] + [f"- {w}" for w in fit.warnings] + [""]
        lines += ["The fit records are not a validation: run `softarm validate params.toml HELD_OUT...`.", ""]
        (rep_dir / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        files["summary.md"] = out / "report" / "summary.md"
        if figures and exps:
            html = Report("softarm fit", "Identification of a PCC arm from the recordings listed at the end: a grid "
                          "over the actuator time constants with least squares for stiffness, damping and gains, "
                          "refined by output error (simulation).",
                          provenance={"softarm version": sysid.__version__,
                                      **{f"input {i + 1}": f"{p} ({sha256_file(p)[:16]}...)" for i, p in enumerate(inputs)}})
            sec = html.section("Identified parameters")
            sec.table(["parameter", "value", "95 % interval"], param_rows,
                      caption="Intervals from the output-error Jacobian (sigma from the residuals); the ratios are "
                              "sharper than the absolute values when the scale is weakly identified.")
            if fit.warnings:
                for w in fit.warnings:
                    sec.status(w, "note")
            figs = _fit_figures(fit, exps, data)
            captions = {
                "measured_vs_predicted": "Measured q (dots) and the identified model simulated from rest (lines), "
                                         "on the fit records.",
                "residuals": "Measured minus simulated q on the fit records: noise without structure means the "
                             "model explains the motion.",
                "cost_landscape": "Equation-error cost over each actuator's time constant (minimum over the "
                                  "others; dashed: the chosen grid point).",
                "intervals": "Each interval relative to its estimate.",
                "actuators": "Each actuator's recorded output and its fitted alpha/(gamma s + 1)^2 response to "
                             "the command; the arm fit holds these time constants.",
            }
            sec2 = html.section("Figures")
            for key, fig in figs.items():
                save_figure(fig, rep_dir / f"{key}.png", dpi=100)
                files[f"{key}.png"] = out / "report" / f"{key}.png"
                sec2.figure(fig, captions[key])
            if step_rows:
                sec.table(["record", "segment", "rise 10-90 % [s]", "settling 2 % [s]", "overshoot [%]",
                           "steady-state error vs model [%]"], step_rows,
                          caption="Step metrics of the smoothed measured q and of the model's q (002 §4.2); the "
                                  "steady-state error is against the model's equilibrium under the final command.")
            sec3 = html.section("Records")
            if data is not None:
                sec3.table(["name", "file", "duration [s]", "samples", "bridged", "known load"], data.rows())
            sec3.table(["segment", "RMSE [mrad]", "fit [%]"], seg_rows, caption="Model versus the fit records.")
            html.write(rep_dir / "report.html")
            files["report.html"] = out / "report" / "report.html"
    return FitOutputs(folder=out, params=out / "params.toml", report=out / "report", files=files)


# ============================================================================ validation
def validate_arm(
    params: ArmParams | str | Path,
    data: ExperimentSet | Sequence[Experiment],
    *,
    commands: Sequence[tuple[Any, Any] | None] | None = None,
    initial_state: Literal["rest", "measured"] = "rest",
    max_lag: int = 20,
) -> ValidationReport:
    """Simulate ``params`` on held-out experiments and compare with the smoothed measured ``q``.

    Parameters
    ----------
    params
        The identified arm or its ``params.toml``.
    data
        Held-out experiments (never the fit records).
    commands
        Command records for plain experiments (an :class:`ExperimentSet` brings its own).
    initial_state
        ``"rest"`` (each record starts at rest) or ``"measured"``.
    max_lag
        Largest lag of the residual whiteness test.

    Returns
    -------
    ValidationReport
        :func:`sysid.identify.validation.validate`'s report against ``Experiment.q`` (the RTS estimate); the
        fit against the raw measurement is in :func:`measured_fit_percent`.
    """
    from sysid.identify.results import read_params_toml
    from sysid.identify.validation import validate

    p = params if isinstance(params, ArmParams) else read_params_toml(params)[0]
    if isinstance(data, ExperimentSet):
        if p.n_segments != data.n_segments or p.n_actuators != data.n_actuators:
            raise DataError(f"params: {p.n_segments} segments / {p.n_actuators} actuators, but the recordings have "
                            f"{data.n_segments} / {data.n_actuators}; validate with the arm's own recordings")
        return validate(p, list(data.experiments), commands=list(data.commands), initial_state=initial_state,
                        max_lag=max_lag)
    return validate(p, list(data), commands=commands, initial_state=initial_state, max_lag=max_lag)


def measured_fit_percent(report: ValidationReport, data: ExperimentSet) -> np.ndarray:
    """Per-segment fit [%] of the report's predictions against the raw measured ``q`` (frames only).

    Its ceiling is ``100 (1 - sigma / std(q))`` with ``sigma`` the mocap noise on ``q``.
    """
    from sysid.identify.validation import fit_percent

    y = np.concatenate(list(data.measured_q))
    yh = np.concatenate(list(report.predictions))
    ok = np.all(np.isfinite(y), axis=1)
    return fit_percent(y[ok], yh[ok])


@dataclass(frozen=True)
class ValidationOutputs:
    """Where :func:`write_validation_outputs` put things."""

    folder: Path
    files: Mapping[str, Path]


def write_validation_outputs(
    out_dir: str | Path,
    report: ValidationReport,
    data: ExperimentSet,
    *,
    params_path: str | Path | None = None,
    force: bool = False,
    extra: Mapping[str, Any] | None = None,
    figures: bool = True,
) -> ValidationOutputs:
    """Write a validation into a new folder, atomically.

    ``validation.json`` (per-segment RMSE, fit %, VAF, maximum error, residual whiteness, per
    record, the fit against the raw measurement, inputs with SHA-256, the params file),
    ``summary.md``, ``report.html`` and the figures ``measured_vs_predicted.png``, ``residuals.png``.

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    import sysid
    from sensing.pipeline.report import Report, plot_residuals
    from sysid.fileio import atomic_dir, sha256_file
    from sysid.identify.plots import plot_measured_vs_predicted, save_figure

    out = Path(out_dir)
    raw_fit = measured_fit_percent(report, data)
    exps = list(data.experiments)
    with atomic_dir(out, force=force) as tmp:
        files: dict[str, Path] = {}
        doc = {
            "softarm_version": sysid.__version__,
            "compared_with": "RTS-smoothed mocap q (Experiment.q)",
            **report.to_dict(),
            "fit_percent_vs_measured_q": raw_fit.tolist(),
            "params_file": None if params_path is None else {"file": str(params_path),
                                                             "sha256": sha256_file(params_path)},
            "inputs": [{"file": str(p), "sha256": sha256_file(p)} for p in data.inputs],
            "experiments": [dict(zip(["name", "file", "duration_s", "samples", "bridged", "known_load"], r))
                            for r in data.rows()],
            "estimation": dict(data.settings),
            "notes": list(data.notes),
            **dict(extra or {}),
        }
        _write_json(tmp / "validation.json", doc)
        files["validation.json"] = out / "validation.json"
        rows = [[str(i + 1), _fmt(1e3 * report.rmse[i], 3), _fmt(report.fit_percent[i], 4), _fmt(raw_fit[i], 4),
                 _fmt(report.vaf_percent[i], 4), _fmt(1e3 * report.max_error[i], 3)] for i in range(report.rmse.size)]
        header = ["segment", "RMSE [mrad]", "fit [%]", "fit vs raw q [%]", "VAF [%]", "max error [mrad]"]
        per = [[d["name"], *(_fmt(v, 4) for v in d["fit_percent"])] for d in report.per_experiment]
        lines = [f"# softarm validate ({sysid.__version__})", "",
                 f"params: {params_path if params_path is not None else '(in memory)'}", "",
                 "Simulated from rest with the recorded commands, compared with the smoothed mocap q "
                 "(fit = 100 (1 - |y - y_sim| / |y - mean y|)).", "", _md_table(header, rows), "",
                 "## Per record: fit [%] per segment", "",
                 _md_table(["record", *[f"q{i + 1}" for i in range(report.rmse.size)]], per), ""]
        (tmp / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        files["summary.md"] = out / "summary.md"
        if figures:
            html = Report("softarm validate", "The identified arm simulated on held-out records and compared with "
                          "the measured motion.",
                          provenance={"softarm version": sysid.__version__, "params": str(params_path),
                                      **{f"input {i + 1}": str(p) for i, p in enumerate(data.inputs)}})
            sec = html.section("Figures of merit")
            sec.table(header, rows, caption="Per segment, all records pooled.  'fit vs raw q' compares with the "
                                            "configuration measured at each frame, whose noise bounds it.")
            figs = {"measured_vs_predicted": plot_measured_vs_predicted(
                        exps, report.predictions, title="held-out records: measured q (dots), model (lines)"),
                    "residuals": plot_residuals(exps, report.predictions, title="held-out records: residuals")}
            for key, fig in figs.items():
                save_figure(fig, tmp / f"{key}.png", dpi=100)
                files[f"{key}.png"] = out / f"{key}.png"
                sec.figure(fig, {"measured_vs_predicted": "Measured (dots) and simulated (lines) q.",
                                 "residuals": "Measured minus simulated q."}[key])
            html.write(tmp / "report.html")
            files["report.html"] = out / "report.html"
    return ValidationOutputs(folder=out, files=files)

"""Settings of the fit: :class:`FitSettings` and the grid specifications it reads.

Also :data:`Progress`, the progress callback the loading and fitting stages take, and :func:`say`,
which calls it.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sensing.mocap.estimate import DEFAULT_MAX_BRIDGE_S
from sysid.errors import FileFormatError, ParameterError
from sysid.model.params import ArmParams

if TYPE_CHECKING:  # pragma: no cover
    from sysid.identify.arm import ArmIdentifier

__all__ = [
    "FitSettings",
    "Progress",
    "check_holdout_spec",
    "grid_from_spec",
    "say",
]

Progress = Callable[[str], None]
"""A function receiving one line per stage of long work (the CLI prints it on stderr)."""


def say(progress: Progress | None, msg: str) -> None:
    """Pass ``msg`` to ``progress`` unless it is None."""
    if progress is not None:
        progress(msg)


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


def check_holdout_spec(spec: Any) -> str | float:
    """The held-out rule of the fit (:mod:`sensing.pipeline.holdout`): ``"auto"``, ``"none"`` or a fraction.

    A fraction lies in ``(0, 0.9]`` (it may come as text, ``"0.3"``; 0 is ``"none"``).

    Raises
    ------
    ParameterError
        Anything else, with the accepted forms.
    """
    forms = 'write holdout = "auto" (default), "none", or a fraction of each record such as 0.3'
    if isinstance(spec, str) and spec.strip().lower() in ("auto", "none"):
        return spec.strip().lower()
    if isinstance(spec, bool):
        raise ParameterError(f"holdout: got {spec!r}; {forms}")
    try:
        f = float(spec)
    except (TypeError, ValueError):
        raise ParameterError(f"holdout: cannot read {spec!r}; {forms}") from None
    if f == 0.0:
        return "none"
    if not (math.isfinite(f) and 0.0 < f <= 0.9):
        raise ParameterError(f"holdout: a fraction must lie in (0, 0.9], got {spec!r}; {forms}")
    return f


def _linspace(start: Any, stop: Any, count: Any, name: str, forms: str) -> list[float]:
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ParameterError(f"{name}: count must be an integer >= 1, got {count!r}; {forms}")
    return [float(v) for v in np.linspace(float(start), float(stop), int(count))]


_DEFAULT_GAMMA = tuple(float(v) for v in np.linspace(0.02, 0.4, 20))


@dataclass(frozen=True)
class FitSettings:
    """How :func:`~sensing.pipeline.fit.fit_arm` identifies the arm (every field has a ``softarm fit`` option).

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
        One dead time for all actuators (``--share-dead-time``).  Default false: with more than one
        value in ``dead_time_grid`` each actuator's own dead time is searched on the grid (a
        coordinate search from the best common one, :class:`~sysid.identify.arm.ArmIdentifier`)
        and refined by output error.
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
    max_bridge_s : [s]
        Longest occlusion (time between the valid mocap samples on either side) bridged by the
        smoother (``--max-bridge-s``; default 0.2 s: the dropouts of optical mocap, up to about
        150 ms at 100 Hz).  Longer ones split the record; every split is reported.
    min_duration_s : [s]
        Pieces shorter than this are dropped, each reported with its span (``--min-duration-s``).
    measurement_var : [rad^2]
        Variance of the noise of the measured ``q`` (m^2 for elongations), one value for every
        coordinate or one per coordinate (``--measurement-var``); ``None`` (default): estimated
        per record from third divided differences on the actual stamps, jittered or with dropped
        samples (:func:`sensing.mocap.estimate.measurement_variance`).  Give it where the noise is
        known better, or where a record has fewer than 10 runs of 4 close samples.
    holdout
        What the fit keeps out to score the model on (:mod:`sensing.pipeline.holdout`):
        ``"auto"`` (default: the least excited of three or more step records of one kind whole,
        else the last 30 % of each record with a command change there), ``"none"`` (fit
        everything; ``--no-holdout``) or a fraction ``f`` in (0, 0.9] (the last ``f`` of each
        record with a command change there; ``--holdout f``).
    """

    gamma_grid: tuple[float, ...] = _DEFAULT_GAMMA
    dead_time_grid: tuple[float, ...] = (0.0,)
    share_stiffness: bool = True
    share_damping: bool = True
    share_gamma: bool = False
    share_dead_time: bool = False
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
    max_bridge_s: float = DEFAULT_MAX_BRIDGE_S
    min_duration_s: float = 1.0
    measurement_var: float | tuple[float, ...] | None = None
    holdout: str | float = "auto"

    def __post_init__(self) -> None:
        r = self.measurement_var
        if r is not None:
            many = isinstance(r, (list, tuple, np.ndarray))
            vals = list(r) if many else [r]
            if not vals or not all(isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
                                   and math.isfinite(v) and v > 0 for v in vals):
                raise ParameterError(f"measurement_var: expected a variance > 0 [rad^2] or a list of them (one per "
                                     f"q coordinate), got {r!r}; e.g. measurement_var = 1e-6")
            object.__setattr__(self, "measurement_var",
                               tuple(float(v) for v in vals) if many else float(vals[0]))
        object.__setattr__(self, "gamma_grid", grid_from_spec(self.gamma_grid, "gamma_grid"))
        object.__setattr__(self, "dead_time_grid", grid_from_spec(self.dead_time_grid, "dead_time_grid"))
        object.__setattr__(self, "holdout", check_holdout_spec(self.holdout))
        for name in ("share_stiffness", "share_damping", "share_gamma", "share_dead_time", "swap_check"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        for name in ("known_stiffness", "known_damping"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v) or v <= 0):
                raise ParameterError(f"{name}: expected a finite value > 0, got {v!r}")
        for name in ("max_bridge_s", "min_duration_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ParameterError(f"{name}: expected a finite value >= 0 [s], got {v!r}")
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
        """The :class:`~sysid.identify.regression.ScaleReference` for the known value (or None)."""
        from sysid.identify.regression import ScaleReference

        if self.known_stiffness is not None:
            return ScaleReference("stiffness", float(self.known_stiffness), self.known_segment - 1)
        if self.known_damping is not None:
            return ScaleReference("damping", float(self.known_damping), self.known_segment - 1)
        return None

    def identifier(self, guess: ArmParams, progress: Progress | None = None,
                   fixed_gamma: np.ndarray | None = None, gamma_std: np.ndarray | None = None,
                   fixed_dead_time: np.ndarray | None = None,
                   dead_time_std: np.ndarray | None = None) -> ArmIdentifier:
        """The configured (unfitted) :class:`~sysid.identify.arm.ArmIdentifier` (``progress``: its stage
        lines; ``fixed_gamma`` (m,) [s]: actuator time constants held at known values, ``gamma_std``
        their standard errors; ``fixed_dead_time`` (m,) [s]: each actuator's dead time held at a known
        value instead of searched on ``dead_time_grid``, ``dead_time_std`` their standard errors)."""
        from sysid.identify.arm import ArmIdentifier

        if self.known_segment > guess.n_segments:
            raise ParameterError(f"known_segment: {self.known_segment} > {guess.n_segments} segments; use 1..n")
        fixed = fixed_gamma is not None
        return ArmIdentifier(
            guess, gamma_grid=np.asarray(fixed_gamma, dtype=np.float64)[:, None] if fixed else np.asarray(self.gamma_grid),
            dead_time_grid=np.asarray(self.dead_time_grid) if fixed_dead_time is None
            else np.asarray(fixed_dead_time, dtype=np.float64).reshape(-1, 1),
            dead_time_std=dead_time_std if fixed_dead_time is not None else None,
            fix_gamma=fixed, gamma_std=gamma_std if fixed else None,
            share_stiffness=self.share_stiffness, share_damping=self.share_damping,
            share_gamma=self.share_gamma and not fixed,
            share_dead_time=self.share_dead_time, n_refine=self.n_refine, scale_reference=self.scale_reference(),
            initial_state=self.initial_state, max_nfev=self.max_nfev, n_workers=self.n_workers,
            n_bootstrap=self.n_bootstrap, level=self.level, random_state=self.seed, keep_landscape=True,
            progress=progress,
        )

    def grid_points(self, n_actuators: int) -> int:
        """Number of points of the grid over the actuator time constants and one common dead time for
        ``n_actuators`` actuators; the per-actuator dead-time search (``share_dead_time`` false, more
        than one dead time) evaluates that grid a few more times."""
        g = len(self.gamma_grid) if self.share_gamma else len(self.gamma_grid) ** n_actuators
        return g * len(self.dead_time_grid)

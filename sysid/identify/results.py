"""The outcome of an identification (:class:`FitResult`) and its ``params.toml`` form with provenance.

A ``params.toml`` written here is an ordinary ``ArmParams`` file (tables ``format``,
``format_version`` and ``[arm]``, readable by :meth:`sysid.model.params.ArmParams.load`) followed by
tables that say where the numbers came from and how good they are:

``[provenance]``
    ``softarm_version``, ``created_utc`` (ISO 8601; ``SOURCE_DATE_EPOCH`` when set, see
    :func:`sysid.fileio.output_time`), ``method``, ``input_files`` and ``input_sha256`` (parallel
    lists: the files the fit read and their SHA-256).
``[settings]``
    The identifier's hyperparameters as given (grids, sharing, smoother, scale reference).
``[metrics]``
    Equation-error and output-error figures, per-segment RMSE [rad] and fit [%].
``[intervals.<family>]``
    ``estimate``, ``low``, ``high`` (95 % unless ``level`` says otherwise) and ``std`` for each
    parameter family; families carry units as the ``[arm]`` keys do (``stiffness_Nm_per_rad``).
``[ratio_intervals.<ratio>]``
    The same for ratios that the data determine sharply even when the absolute scale is weak
    (``stiffness_over_damping_per_s``, ``gain_over_stiffness_rad_per_unit``).
``[classic_intervals.<family or ratio>]``
    The same intervals from the classic covariance ``sigma^2 (J^T J)^+`` (white residuals
    assumed), beside the reported sandwich (HAC) ones for comparison (:mod:`sysid.identify.mismatch`).
``[diagnostics]``
    Conditioning and identifiability figures (see :mod:`sysid.identify.identifiability`), including
    ``scale_weakly_identified`` and ``scale_relative_singular_value``; ``model_mismatch`` with its
    ``model_mismatch_reasons`` and ``[diagnostics.mismatch]`` (:mod:`sysid.identify.mismatch`).

No wall-clock durations are written (they differ from run to run): with the same inputs,
settings and ``SOURCE_DATE_EPOCH`` the file is the same, byte for byte.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import FileFormatError, ParameterError
from sysid.fileio import atomic_write_text, check_writable, sha256_file, utc_timestamp
from sysid.model.params import ArmParams

__all__ = [
    "FitResult",
    "Interval",
    "LandscapeSummary",
    "read_params_toml",
    "write_params_toml",
    "toml_safe",
]


@dataclass(frozen=True, eq=False)
class Interval:
    """A confidence interval of one parameter family (vector-valued).

    Attributes
    ----------
    estimate, low, high : (k,) [unit]
        Point estimate and interval bounds.
    std : (k,) [-] or [unit]
        Standard deviation in the coordinates the interval was built in: of ``log(value)``
        (``log_scale=True``, dimensionless) or of the value itself.
    unit : str
        Unit of ``estimate``/``low``/``high``.
    log_scale : bool
        Interval built on ``log(value)`` (positive parameters): ``exp(log(est) +- z std)``.
    level : float
        Coverage, e.g. 0.95.
    method : str
        ``"least-squares"`` (linearised, sigma^2 from residuals) or ``"bootstrap"``.
    """

    estimate: np.ndarray
    low: np.ndarray
    high: np.ndarray
    std: np.ndarray
    unit: str = ""
    log_scale: bool = True
    level: float = 0.95
    method: str = "least-squares"

    def __post_init__(self) -> None:
        for name in ("estimate", "low", "high", "std"):
            arr = np.atleast_1d(np.asarray(getattr(self, name), dtype=np.float64)).copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not (self.estimate.shape == self.low.shape == self.high.shape == self.std.shape):
            raise ParameterError("Interval: estimate, low, high and std must have the same shape")

    @property
    def relative_half_width(self) -> np.ndarray:
        """``(high - low) / (2 |estimate|)`` [-]."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return (self.high - self.low) / (2.0 * np.abs(self.estimate))

    def contains(self, value: Any) -> np.ndarray:
        """``(k,)`` bool: whether ``low <= value <= high`` elementwise."""
        v = np.broadcast_to(np.asarray(value, dtype=np.float64), self.estimate.shape)
        return (self.low <= v) & (v <= self.high)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists and strings, for TOML/JSON."""
        return {
            "estimate": self.estimate.tolist(),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "std": self.std.tolist(),
            "unit": self.unit,
            "log_scale": self.log_scale,
            "level": self.level,
            "method": self.method,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Interval:
        """Inverse of :meth:`to_dict`."""
        return cls(
            estimate=d["estimate"], low=d["low"], high=d["high"], std=d["std"], unit=d.get("unit", ""),
            log_scale=bool(d.get("log_scale", True)), level=float(d.get("level", 0.95)),
            method=str(d.get("method", "least-squares")),
        )


@dataclass(frozen=True, eq=False)
class LandscapeSummary:
    """What the grid search saw, small enough to store and plot.

    Attributes
    ----------
    gamma_grid : (G,) [s]
    dead_time_grid : (T,) [s]
    marginal_min : (m, G) [cost unit]
        For each actuator and each candidate gamma, the smallest equation-error cost over all
        other grid coordinates (``(1, G)`` when gamma is shared).
    best_gamma : (m,) [s]
        Gamma of the chosen grid point.
    best_dead_time : (m,) [s]
    best_cost : float
        Equation-error sum of squares at the chosen point [N^2 m^2].
    n_points : int
        Number of grid points evaluated.
    seconds : float
        Wall time of the grid evaluation [s] (not in :meth:`to_dict`: it differs from run to run).
    """

    gamma_grid: np.ndarray
    dead_time_grid: np.ndarray
    marginal_min: np.ndarray
    best_gamma: np.ndarray
    best_dead_time: np.ndarray
    best_cost: float
    n_points: int
    seconds: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, for TOML/JSON (without the wall time, so that reruns write the same bytes)."""
        return {
            "gamma_grid_s": np.asarray(self.gamma_grid).tolist(),
            "dead_time_grid_s": np.asarray(self.dead_time_grid).tolist(),
            "best_gamma_s": np.asarray(self.best_gamma).tolist(),
            "best_dead_time_s": np.asarray(self.best_dead_time).tolist(),
            "best_cost": float(self.best_cost),
            "n_points": int(self.n_points),
        }


@dataclass(frozen=True, eq=False)
class FitResult:
    """Everything an identification produced.

    Attributes
    ----------
    params : ArmParams
        The identified arm.
    intervals : dict[str, Interval]
        Per parameter family, keyed like the ``[arm]`` TOML keys (``stiffness_Nm_per_rad``,
        ``damping_Nms_per_rad``, ``gain_Nm_per_unit``, ``gamma_s``, ``dead_time_s``, ``masses_kg``).
    ratio_intervals : dict[str, Interval]
        ``stiffness_over_damping_per_s`` and ``gain_over_stiffness_rad_per_unit`` (and their
        per-segment forms).
    diagnostics : dict
        Identifiability figures (condition numbers, singular values, scale diagnostic, warnings).
    metrics : dict
        Fit quality (equation and output error, per-segment RMSE and fit %).
    settings : dict
        The hyperparameters the fit ran with.
    landscape : LandscapeSummary or None
        Grid-search summary.
    bootstrap_intervals : dict[str, Interval]
        Percentile intervals from refits on experiments resampled with replacement (empty unless
        requested).
    classic_intervals : dict[str, Interval]
        The intervals (families and ratios) from the classic covariance ``sigma^2 (J^T J)^+``, for
        comparison with ``intervals`` when those come from a sandwich covariance (empty otherwise).
    """

    params: ArmParams
    intervals: Mapping[str, Interval] = field(default_factory=dict)
    ratio_intervals: Mapping[str, Interval] = field(default_factory=dict)
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    landscape: LandscapeSummary | None = None
    bootstrap_intervals: Mapping[str, Interval] = field(default_factory=dict)
    classic_intervals: Mapping[str, Interval] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.params, ArmParams):
            raise ParameterError(f"FitResult.params: expected ArmParams, got {type(self.params).__name__}")
        for name in ("intervals", "ratio_intervals", "diagnostics", "metrics", "settings", "bootstrap_intervals",
                     "classic_intervals"):
            object.__setattr__(self, name, dict(getattr(self, name)))

    @property
    def scale_weakly_identified(self) -> bool:
        """True when the common scale of stiffness, damping and gains is poorly determined."""
        return bool(self.diagnostics.get("scale_weakly_identified", False))

    def provenance_tables(self) -> dict[str, Any]:
        """The tables written after ``[arm]`` (without ``[provenance]``)."""
        out: dict[str, Any] = {
            "metrics": toml_safe(self.metrics),
            "intervals": {k: v.to_dict() for k, v in self.intervals.items()},
            "ratio_intervals": {k: v.to_dict() for k, v in self.ratio_intervals.items()},
            "bootstrap_intervals": {k: v.to_dict() for k, v in self.bootstrap_intervals.items()},
            "classic_intervals": {k: v.to_dict() for k, v in self.classic_intervals.items()},
            "diagnostics": toml_safe(self.diagnostics),
        }
        if self.landscape is not None:
            out["landscape"] = self.landscape.to_dict()
        return out


# --------------------------------------------------------------------------- TOML
def toml_safe(value: Any) -> Any:
    """Convert ``value`` to what the TOML writer takes: None dropped, arrays/tuples to lists,
    paths to strings, numpy scalars to Python numbers, non-finite floats kept (TOML has nan/inf).

    Lists of mappings are not representable by the writer; they become tables keyed ``"0"``,
    ``"1"``, ...
    """
    if isinstance(value, Mapping):
        return {str(k): toml_safe(v) for k, v in value.items() if v is not None}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray):
        return toml_safe(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, (list, tuple)):
        items = [toml_safe(v) for v in value if v is not None]
        if any(isinstance(v, Mapping) for v in items):
            return {str(i): v for i, v in enumerate(items)}
        return items
    if isinstance(value, (int, float, str)):
        return value
    if hasattr(value, "to_dict"):
        return toml_safe(value.to_dict())
    return str(value)


def write_params_toml(
    path: str | Path,
    result: FitResult,
    *,
    inputs: Sequence[str | Path] = (),
    settings: Mapping[str, Any] | None = None,
    force: bool = False,
    method: str = "grid equation error + output-error refinement",
) -> Path:
    """Write ``params.toml``: the identified arm plus provenance, atomically, never clobbering.

    Parameters
    ----------
    path
        Output file.
    result
        The fit to write.
    inputs
        Files the fit read; each is checksummed (SHA-256).
    settings
        Settings to record (the CLI's options); merged over ``result.settings``.
    force
        Replace an existing file.
    method
        One line naming the procedure.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    OutputError
        The operating system refused the write (nothing is left behind, an old file stays).
    FileFormatError
        An input file cannot be read for its checksum.
    """
    path = check_writable(path, force)
    files: list[str] = []
    sums: list[str] = []
    for p in inputs:
        p = Path(p)
        try:
            sums.append(sha256_file(p))
        except OSError as err:
            raise FileFormatError(f"{p}: cannot read input for its checksum ({err.strerror}); check the path") from err
        files.append(str(p))
    import sysid

    all_settings = dict(result.settings)
    all_settings.update(settings or {})
    extra: dict[str, Any] = {
        "provenance": {
            "softarm_version": sysid.__version__,
            "created_utc": utc_timestamp(),
            "method": method,
            "input_files": files,
            "input_sha256": sums,
        },
        "settings": toml_safe(all_settings),
    }
    extra.update(result.provenance_tables())
    text = result.params.to_toml(extra=extra)
    tomllib.loads(text)  # the writer must produce valid TOML; fail before touching the disk
    return atomic_write_text(path, text, force=force)


def read_params_toml(path: str | Path) -> tuple[ArmParams, dict[str, Any]]:
    """Read a ``params.toml``: the arm and every other table (provenance, settings, intervals, ...).

    Returns
    -------
    (ArmParams, dict)
        The dict holds the top-level tables other than ``format``, ``format_version`` and ``arm``;
        ``intervals`` and ``ratio_intervals`` entries are :class:`Interval` objects.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such params file; run 'softarm fit' to make one")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise FileFormatError(f"{path}: not valid TOML ({err}); was it written by softarm?") from err
    params = ArmParams.from_toml_dict(doc, source=str(path))
    rest = {k: v for k, v in doc.items() if k not in ("format", "format_version", "arm")}
    for key in ("intervals", "ratio_intervals", "bootstrap_intervals", "classic_intervals"):
        if key in rest:
            try:
                rest[key] = {k: Interval.from_dict(v) for k, v in rest[key].items()}
            except (KeyError, TypeError, ParameterError) as err:
                raise FileFormatError(f"{path}: malformed [{key}] table ({err})") from err
    return params, rest


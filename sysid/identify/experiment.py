"""The arrays identification consumes: one experiment on one clock.

An :class:`Experiment` is what :mod:`sysid` works on; it is deliberately plain (numpy arrays with
units fixed by convention) so that a user with their own data can build one directly, without any
of the readers in :mod:`sensing`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.errors import DataError, ShapeError

__all__ = ["Experiment"]


def _ro(a: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return None
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Experiment:
    """One experiment sampled on one clock.

    Parameters
    ----------
    t
        ``(N,)`` sample times [s], strictly increasing.
    u
        ``(N, m)`` actuator commands in their native unit (``command_unit``), zero-order held
        between samples.
    q
        ``(N, n)`` degrees of curvature [rad] (or [m] for elongations).
    qd, qdd
        Optional ``(N, n)`` first and second derivatives [rad/s], [rad/s^2] (from a smoother).
    q_var
        Optional ``(N, n)`` variance of ``q`` [rad^2] (from the estimator).
    command_unit
        The unit of ``u`` (kept for the record).
    f_ext
        Optional ``(N, 2)`` known external point force [N] in the base frame (``(N, 3)`` for a
        spatial arm, whose base frame is 3D).
    f_ext_point
        ``(segment, s)``: where ``f_ext`` acts (0-based segment index, arc length [m] along it).
    f_ext_record
        Optional ``(t_f (K,) [s], f (K, 2 or 3) [N])``: the same force on its own clock (a load cell's
        samples, each held until the next, on the clock of ``t``).  The output-error simulations
        then apply it at its own change times instead of at the samples of ``t`` (a load released
        between two mocap frames is released when it was); ``f_ext`` still serves the equations.
    source
        Provenance: file name, checksum, topics, any free-form metadata.
    name
        A short label (``"step_600"``).
    """

    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    qd: np.ndarray | None = None
    qdd: np.ndarray | None = None
    q_var: np.ndarray | None = None
    command_unit: str = "unit"
    f_ext: np.ndarray | None = None
    f_ext_point: tuple[int, float] | None = None
    f_ext_record: tuple[np.ndarray, np.ndarray] | None = None
    source: Mapping[str, Any] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        t = _ro(np.ravel(self.t))
        if t.size < 2:
            raise DataError(f"experiment {self.name!r}: needs at least 2 samples, got {t.size}")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise DataError(
                f"experiment {self.name!r}: time must be finite and strictly increasing; "
                "sort and de-duplicate the samples (sensing.Recording does this)"
            )
        object.__setattr__(self, "t", t)
        n_t = t.size
        for fname, width in (("u", None), ("q", None), ("qd", "q"), ("qdd", "q"), ("q_var", "q"), ("f_ext", (2, 3))):
            val = getattr(self, fname)
            if val is None:
                continue
            arr = _ro(val)
            if arr.ndim == 1:
                arr = _ro(arr[:, None])
            if arr.ndim != 2 or arr.shape[0] != n_t:
                raise ShapeError(
                    f"experiment {self.name!r}: {fname} must be (N={n_t}, k), got {np.shape(val)}"
                )
            want = self.q.shape[1] if width == "q" else width
            if isinstance(want, int) and arr.shape[1] != want:
                raise ShapeError(
                    f"experiment {self.name!r}: {fname} must have {want} columns, got {arr.shape[1]}"
                )
            if isinstance(want, tuple) and arr.shape[1] not in want:
                raise ShapeError(
                    f"experiment {self.name!r}: {fname} must have 2 columns (planar) or 3 (spatial), "
                    f"got {arr.shape[1]}"
                )
            object.__setattr__(self, fname, arr)
        for fname in ("u", "q"):
            if not np.all(np.isfinite(getattr(self, fname))):
                raise DataError(
                    f"experiment {self.name!r}: {fname} holds NaN/inf; bridge or split gaps first "
                    "(sensing.mocap.estimate does this)"
                )
        if self.f_ext is not None and self.f_ext_point is None:
            raise DataError(
                f"experiment {self.name!r}: f_ext given without f_ext_point=(segment, arc length [m])"
            )
        if self.f_ext_record is not None:
            if self.f_ext is None:
                raise DataError(f"experiment {self.name!r}: f_ext_record given without f_ext (the force on t)")
            t_f, f = (_ro(np.ravel(self.f_ext_record[0])), _ro(self.f_ext_record[1]))
            if f.ndim != 2 or f.shape != (t_f.size, self.f_ext.shape[1]):
                raise ShapeError(
                    f"experiment {self.name!r}: f_ext_record must be (t_f (K,), f (K, {self.f_ext.shape[1]})) "
                    "like f_ext, got "
                    f"{np.shape(self.f_ext_record[0])} and {np.shape(self.f_ext_record[1])}"
                )
            if t_f.size < 1 or not np.all(np.isfinite(t_f)) or np.any(np.diff(t_f) <= 0) or not np.all(np.isfinite(f)):
                raise DataError(
                    f"experiment {self.name!r}: f_ext_record needs finite forces at strictly increasing times"
                )
            object.__setattr__(self, "f_ext_record", (t_f, f))
        object.__setattr__(self, "source", dict(self.source))

    @property
    def n_samples(self) -> int:
        """Number of samples ``N``."""
        return int(self.t.size)

    @property
    def n_segments(self) -> int:
        """Number of configuration columns ``n``."""
        return int(self.q.shape[1])

    @property
    def n_actuators(self) -> int:
        """Number of command columns ``m``."""
        return int(self.u.shape[1])

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def dt(self) -> float:
        """Median sample interval [s]."""
        return float(np.median(np.diff(self.t)))

    def slice(self, t0: float, t1: float) -> Experiment:
        """The samples with ``t0 <= t < t1`` [s] (times kept as they are)."""
        m = (self.t >= t0) & (self.t < t1)
        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[m]
        return Experiment(
            t=self.t[m], u=self.u[m], q=self.q[m], qd=pick(self.qd), qdd=pick(self.qdd),
            q_var=pick(self.q_var), command_unit=self.command_unit, f_ext=pick(self.f_ext),
            f_ext_point=self.f_ext_point, f_ext_record=self.f_ext_record, source=self.source, name=self.name,
        )

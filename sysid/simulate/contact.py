"""External force models for the simulator: known force pulses and penalty walls.

A force model acts on points of the backbone, each named by ``(segment, s)``: the 0-based segment
index and the arc length ``s`` [m] from that segment's start (``s = L_i`` is its tip).  A force
``f (2,)`` [N] in the base frame at such a point enters the dynamics as ``tau_ext = J(q)^T f``
(001 eq. 11), with ``J`` the Jacobian of the point.

* :class:`PointForcePulse` — a known constant force on ``[t_start, t_end)``; its edges are step
  breaks of the integrator.
* :class:`Wall` — a half-plane ``normal . (p - point) < 0`` that pushes back on the listed contact
  points when they penetrate it: normal force ``max(0, k d - c v_n)`` (``d`` the penetration depth
  [m], ``v_n`` the normal velocity [m/s]) and a regularised Coulomb friction
  ``-mu f_n tanh(v_t / v_s)`` along the wall.
* A plain Python callable ``f(t, q, qd) -> [(segment, s, force (2,)), ...]`` for anything else.
  It cannot be compiled, so the simulator then integrates with scipy's Radau method (the slower
  path, see :func:`sysid.simulate.integrator.simulate`).

The models are frozen, validated dataclasses; :func:`pack_external` turns a sequence of them into
the arrays the compiled kernels read.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sysid.errors import ParameterError, ShapeError
from sysid.model.params import ArmParams

__all__ = [
    "ExternalModel",
    "ForceCallable",
    "PackedExternal",
    "PointForcePulse",
    "Wall",
    "pack_external",
]

ForceCallable = Callable[[float, np.ndarray, np.ndarray], Sequence[tuple[int, float, Any]]]
"""``f(t [s], q (n,) [rad], qd (n,) [rad/s]) -> [(segment, s [m], force (2,) [N]), ...]``."""


def _finite_float(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"{name}: expected a number, got {value!r}") from err
    if not math.isfinite(v):
        raise ParameterError(f"{name}: must be finite, got {v}")
    return v


def _vec2(name: str, value: Any, unit: str) -> tuple[float, float]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ShapeError(f"{name}: expected two numbers {unit}, got {value!r}") from err
    if arr.shape != (2,):
        raise ShapeError(f"{name}: expected two numbers (x, y) {unit}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name}: must be finite, got {value!r}")
    return float(arr[0]), float(arr[1])


def _segment_index(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise ParameterError(f"{name}: expected a 0-based segment index (int >= 0), got {value!r}")
    return int(value)


@dataclass(frozen=True)
class PointForcePulse:
    """A known force ``force`` [N] (base frame) at a backbone point while ``t_start <= t < t_end``.

    Parameters
    ----------
    segment
        0-based segment index.
    s
        Arc length from the segment's start [m], ``0 <= s <= L_segment``.
    t_start, t_end
        When the force acts [s], ``t_end > t_start`` (``math.inf`` for a force that stays).
    force
        ``(f_x, f_y)`` [N] in the base frame.
    """

    segment: int
    s: float
    t_start: float
    t_end: float
    force: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "segment", _segment_index("PointForcePulse.segment", self.segment))
        s = _finite_float("PointForcePulse.s", self.s)
        if s < 0:
            raise ParameterError(f"PointForcePulse.s: arc length must be >= 0 m, got {s}")
        object.__setattr__(self, "s", s)
        t0 = float(self.t_start)
        t1 = float(self.t_end)
        if math.isnan(t0) or math.isnan(t1) or not t1 > t0 or math.isinf(t0) and t0 > 0:
            raise ParameterError(
                f"PointForcePulse: needs t_start < t_end [s], got t_start={self.t_start!r}, t_end={self.t_end!r}"
            )
        object.__setattr__(self, "t_start", t0)
        object.__setattr__(self, "t_end", t1)
        object.__setattr__(self, "force", _vec2("PointForcePulse.force", self.force, "[N]"))


@dataclass(frozen=True)
class Wall:
    """A rigid half-plane felt through a penalty spring-damper with regularised friction.

    The free side is where ``normal . (p - point) >= 0``; a contact point ``p`` with penetration
    depth ``d = -normal . (p - point) > 0`` receives the force ``f_n normal + f_t tangent`` with
    ``f_n = max(0, stiffness d - damping v_n)`` and ``f_t = -friction f_n tanh(v_t / slip_velocity)``,
    ``tangent = (-normal_y, normal_x)``, ``v_n``, ``v_t`` the point's velocity components.

    Parameters
    ----------
    point
        ``(x, y)`` [m] any point on the wall surface, base frame.
    normal
        ``(n_x, n_y)`` direction out of the wall into free space (normalised here).
    stiffness
        Penalty stiffness [N/m], > 0.
    damping
        Normal damping while in contact [N s/m], >= 0.
    friction
        Coulomb coefficient [-], >= 0.
    slip_velocity
        Regularisation velocity of ``tanh`` friction [m/s], > 0.
    contacts
        Backbone points ``((segment, s), ...)`` checked against the wall; empty means the tip of the
        last segment.
    """

    point: tuple[float, float]
    normal: tuple[float, float]
    stiffness: float
    damping: float = 0.0
    friction: float = 0.0
    slip_velocity: float = 1e-3
    contacts: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _vec2("Wall.point", self.point, "[m]"))
        nx, ny = _vec2("Wall.normal", self.normal, "[-]")
        norm = math.hypot(nx, ny)
        if norm == 0.0:
            raise ParameterError("Wall.normal: must not be the zero vector; give the outward direction")
        object.__setattr__(self, "normal", (nx / norm, ny / norm))
        k = _finite_float("Wall.stiffness", self.stiffness)
        if k <= 0:
            raise ParameterError(f"Wall.stiffness: expected > 0 N/m, got {k}")
        object.__setattr__(self, "stiffness", k)
        for fname, unit in (("damping", "N s/m"), ("friction", "-")):
            v = _finite_float(f"Wall.{fname}", getattr(self, fname))
            if v < 0:
                raise ParameterError(f"Wall.{fname}: expected >= 0 {unit}, got {v}")
            object.__setattr__(self, fname, v)
        vs = _finite_float("Wall.slip_velocity", self.slip_velocity)
        if vs <= 0:
            raise ParameterError(f"Wall.slip_velocity: expected > 0 m/s, got {vs}")
        object.__setattr__(self, "slip_velocity", vs)
        pts = []
        for c in self.contacts:
            try:
                seg, s = c
            except (TypeError, ValueError) as err:
                raise ShapeError(f"Wall.contacts: expected (segment, s) pairs, got {c!r}") from err
            seg = _segment_index("Wall.contacts segment", seg)
            s = _finite_float("Wall.contacts s", s)
            if s < 0:
                raise ParameterError(f"Wall.contacts: arc length must be >= 0 m, got {s}")
            pts.append((seg, s))
        object.__setattr__(self, "contacts", tuple(pts))

    def penetration(self, p: Any) -> np.ndarray:
        """Penetration depth [m] of points ``p (..., 2)``: positive inside the wall, negative outside."""
        p = np.asarray(p, dtype=np.float64)
        return -((p[..., 0] - self.point[0]) * self.normal[0] + (p[..., 1] - self.point[1]) * self.normal[1])


ExternalModel = PointForcePulse | Wall | ForceCallable


class PackedExternal(NamedTuple):
    """External force models as arrays for the compiled kernels.

    ``arrays`` is ``(pulses (n_p, 4), walls (n_w, 8), contacts (n_c, 3))`` with rows
    ``(segment, s, f_x, f_y)``, ``(x, y, n_x, n_y, stiffness, damping, friction, slip_velocity)`` and
    ``(segment, s, wall index)``.  ``order[k]`` is the kernel column (pulses first, then wall contacts) of the
    ``k``-th contact in the order the models were given; ``labels`` name them.
    """

    arrays: tuple[np.ndarray, ...]
    pulses: tuple[PointForcePulse, ...]
    callables: tuple[ForceCallable, ...]
    order: np.ndarray
    labels: tuple[str, ...]


def _check_point(what: str, seg: int, s: float, params: ArmParams) -> None:
    n = params.n_segments
    if seg >= n:
        raise ParameterError(f"{what}: segment {seg} does not exist; the arm has segments 0..{n - 1}")
    length = float(params.lengths[seg])
    if s > length * (1 + 1e-12):
        raise ParameterError(
            f"{what}: arc length {s} m is beyond the end of segment {seg} ({length} m); use 0 <= s <= L"
        )


def pack_external(external: Sequence[Any], params: ArmParams) -> PackedExternal:
    """Validate ``external`` against the arm and pack it for the kernels.

    Parameters
    ----------
    external
        :class:`PointForcePulse`, :class:`Wall` and callables ``f(t, q, qd)``, in any order.
    params
        The arm (segment count and lengths bound the contact points).

    Returns
    -------
    PackedExternal
    """
    if isinstance(external, (PointForcePulse, Wall)) or callable(external):
        external = (external,)
    pulses: list[PointForcePulse] = []
    walls: list[Wall] = []
    callables: list[ForceCallable] = []
    user_order: list[tuple[str, int]] = []  # ("p", pulse index) or ("c", contact index)
    labels: list[str] = []
    n_contacts = 0
    contact_rows: list[tuple[int, float, int]] = []
    for item in external:
        if isinstance(item, PointForcePulse):
            _check_point("PointForcePulse", item.segment, item.s, params)
            user_order.append(("p", len(pulses)))
            labels.append(f"pulse {len(pulses)} at segment {item.segment}, s={item.s:g} m")
            pulses.append(item)
        elif isinstance(item, Wall):
            pts = item.contacts or ((params.n_segments - 1, float(params.lengths[-1])),)
            for seg, s in pts:
                _check_point("Wall.contacts", seg, s, params)
                contact_rows.append((seg, s, len(walls)))
                user_order.append(("c", n_contacts))
                labels.append(f"wall {len(walls)} contact at segment {seg}, s={s:g} m")
                n_contacts += 1
            walls.append(item)
        elif callable(item):
            callables.append(item)
        else:
            raise ParameterError(
                f"external: expected PointForcePulse, Wall or a callable f(t, q, qd), got {type(item).__name__}"
            )
    n_p = len(pulses)
    order = np.array([i if kind == "p" else n_p + i for kind, i in user_order], dtype=np.int64)
    arrays = (
        np.array([(p.segment, p.s, *p.force) for p in pulses], dtype=np.float64).reshape(n_p, 4),
        np.array(
            [(*w.point, *w.normal, w.stiffness, w.damping, w.friction, w.slip_velocity) for w in walls],
            dtype=np.float64,
        ).reshape(len(walls), 8),
        np.array(contact_rows, dtype=np.float64).reshape(len(contact_rows), 3),
    )
    return PackedExternal(arrays, tuple(pulses), tuple(callables), order, tuple(labels))

"""Multi-rate recordings: named channels with int64 nanosecond timestamps.

Every reader in :mod:`sensing.io` returns a :class:`Recording`.  A recording never fills what was
missing silently: samples that were absent or invalid are NaN in the values and listed in
:attr:`Recording.gaps`, and alignment onto one clock keeps them NaN.

Timestamps are ``t_ns`` (int64 nanoseconds) here and in files; the maths uses float64 seconds
(:attr:`Channel.t_s`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from sysid.errors import DataError, ShapeError
from sysid.identify.experiment import Experiment

__all__ = ["Channel", "Gap", "Recording", "ChannelKind", "slerp_quaternions"]

ChannelKind = Literal["continuous", "command", "orientation", "pose", "event"]
"""How a channel is resampled: ``continuous`` linear interpolation; ``command`` zero-order hold;
``orientation`` quaternions ``[qx, qy, qz, qw]`` by SLERP; ``pose`` ``[x, y, z, qx, qy, qz, qw]``
(position linear, orientation SLERP); ``event`` not resampled (nearest previous)."""


@dataclass(frozen=True)
class Gap:
    """A stretch where a channel had no valid data.

    Attributes
    ----------
    channel
        Channel name.
    start_ns, end_ns
        First and last missing sample time [ns] (inclusive); for a hole between two samples,
        the neighbouring valid sample times.
    n_missing
        Number of samples missing (NaN) or dropped.
    reason
        Why (``"nan"``, ``"zeros-as-missing"``, ``"dropped"``, ``"duplicate stamp"``, ...).
    """

    channel: str
    start_ns: int
    end_ns: int
    n_missing: int
    reason: str

    @property
    def duration_s(self) -> float:
        """Length of the gap [s]."""
        return (self.end_ns - self.start_ns) * 1e-9


@dataclass(frozen=True, eq=False)
class Channel:
    """One signal: ``values[i]`` was sampled at ``t_ns[i]``.

    Parameters
    ----------
    t_ns
        ``(N,)`` int64 timestamps [ns], non-decreasing after construction (sorted if needed).
    values
        ``(N, k)`` float64 values; NaN marks a missing sample.
    unit
        Unit of the values (``"m"``, ``"rad"``, ``"tick"``, ``"V"``, ...).
    source
        Where it came from (topic, column, file).
    fields
        ``k`` column names (``("x", "y", "z", "qx", "qy", "qz", "qw")``).
    kind
        How it is resampled (see :data:`ChannelKind`).
    """

    t_ns: np.ndarray
    values: np.ndarray
    unit: str = ""
    source: str = ""
    fields: tuple[str, ...] = ()
    kind: ChannelKind = "continuous"

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        if t.ndim != 1:
            raise ShapeError(f"channel {self.source!r}: t_ns must be 1-D, got shape {t.shape}")
        if t.size and not np.issubdtype(t.dtype, np.integer):
            raise DataError(
                f"channel {self.source!r}: t_ns must be integer nanoseconds, got {t.dtype}; "
                "convert seconds with (t_s * 1e9).round().astype('int64')"
            )
        t = t.astype(np.int64, copy=True)
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] != t.size:
            raise ShapeError(
                f"channel {self.source!r}: values must be (N={t.size}, k), got {np.shape(self.values)}"
            )
        v = np.array(v, copy=True)
        if t.size > 1 and np.any(np.diff(t) < 0):
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
        t.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "values", v)
        flds = tuple(self.fields) if self.fields else tuple(f"c{i}" for i in range(v.shape[1]))
        if len(flds) != v.shape[1]:
            raise ShapeError(
                f"channel {self.source!r}: {len(flds)} field names for {v.shape[1]} columns"
            )
        object.__setattr__(self, "fields", flds)

    @property
    def t_s(self) -> np.ndarray:
        """``(N,)`` timestamps [s] as float64."""
        return self.t_ns.astype(np.float64) * 1e-9

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.t_ns.size)

    @property
    def width(self) -> int:
        """Number of columns ``k``."""
        return int(self.values.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """``(N,)`` True where every column is finite."""
        return np.all(np.isfinite(self.values), axis=1)

    @property
    def rate_hz(self) -> float:
        """Median sample rate [Hz] (NaN for fewer than 2 samples)."""
        if self.t_ns.size < 2:
            return float("nan")
        d = np.diff(self.t_ns)
        d = d[d > 0]
        return float(1e9 / np.median(d)) if d.size else float("nan")

    def column(self, name: str) -> np.ndarray:
        """``(N,)`` one column by field name."""
        try:
            return self.values[:, self.fields.index(name)]
        except ValueError as err:
            raise DataError(
                f"channel {self.source!r} has no field {name!r}; fields are {', '.join(self.fields)}"
            ) from err

    def slice_ns(self, t0_ns: int, t1_ns: int) -> Channel:
        """Samples with ``t0_ns <= t < t1_ns``."""
        m = (self.t_ns >= t0_ns) & (self.t_ns < t1_ns)
        return replace(self, t_ns=self.t_ns[m], values=self.values[m])

    def resample(self, t_ns: np.ndarray, *, max_gap_ns: int | None = None) -> np.ndarray:
        """Values at ``t_ns`` by the channel's :attr:`kind` rule.

        Parameters
        ----------
        t_ns
            ``(M,)`` int64 target times [ns].
        max_gap_ns
            If given: for interpolating kinds, a target whose two bracketing samples are more than
            this apart becomes NaN (a hole is not interpolated across; a target exactly on a sample
            keeps it); for held kinds, a target more than this after the last sample becomes NaN.
            Choose it above the channel's normal sample spacing (e.g. 1.5 intervals).

        Returns
        -------
        numpy.ndarray
            ``(M, k)``; NaN outside the channel's span and wherever a neighbour sample is missing.
        """
        t_ns = np.asarray(t_ns, dtype=np.int64)
        out = np.full((t_ns.size, self.width), np.nan)
        if self.n_samples == 0:
            return out
        # de-duplicate stamps: keep the last sample of a run of equal stamps
        tt, vv = self.t_ns, self.values
        if tt.size > 1 and np.any(np.diff(tt) == 0):
            keep = np.r_[np.diff(tt) != 0, True]
            tt, vv = tt[keep], vv[keep]
        kind = self.kind
        if kind in ("command", "event"):
            idx = np.searchsorted(tt, t_ns, side="right") - 1
            ok = idx >= 0
            out[ok] = vv[idx[ok]]
            if max_gap_ns is not None:
                far = ok & ((t_ns - tt[np.clip(idx, 0, None)]) > max_gap_ns)
                out[far] = np.nan
            return out
        # interpolating kinds
        j = np.searchsorted(tt, t_ns, side="right")
        inside = (j > 0) & (j < tt.size) | (t_ns == tt[-1])
        j = np.clip(j, 1, tt.size - 1) if tt.size > 1 else np.zeros_like(j)
        if tt.size == 1:
            exact = t_ns == tt[0]
            out[exact] = vv[0]
            return out
        i0 = j - 1
        t0, t1 = tt[i0], tt[j]
        w = np.where(t1 > t0, (t_ns - t0) / np.maximum(t1 - t0, 1), 0.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        a, b = vv[i0], vv[j]
        if kind == "continuous":
            res = a + w * (b - a)
        elif kind == "orientation":
            res = slerp_quaternions(a, b, w[:, 0])
        elif kind == "pose":
            res = np.empty_like(a)
            res[:, :3] = a[:, :3] + w * (b[:, :3] - a[:, :3])
            res[:, 3:7] = slerp_quaternions(a[:, 3:7], b[:, 3:7], w[:, 0])
            if a.shape[1] > 7:
                res[:, 7:] = a[:, 7:] + w * (b[:, 7:] - a[:, 7:])
        else:  # pragma: no cover - guarded by Literal
            raise DataError(f"unknown channel kind {kind!r}")
        # a NaN neighbour propagates (never filled); res already NaN there except w==0/1 exact hits
        bad = ~(np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1))
        exact_a = (w[:, 0] == 0.0) & np.all(np.isfinite(a), axis=1)
        exact_b = (w[:, 0] == 1.0) & np.all(np.isfinite(b), axis=1)
        res[bad] = np.nan
        if max_gap_ns is not None:
            res[(t1 - t0) > max_gap_ns] = np.nan
        # a target on a valid sample is that sample, whatever its neighbours
        res[exact_a] = a[exact_a]
        res[exact_b] = b[exact_b]
        res[~inside] = np.nan
        out[:] = res
        return out


def slerp_quaternions(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (any component order).

    Parameters
    ----------
    a, b
        ``(M, 4)`` quaternions; the shorter arc is taken (``b`` is flipped where ``a.b < 0``).
    w
        ``(M,)`` fractions in [0, 1].

    Returns
    -------
    numpy.ndarray
        ``(M, 4)`` unit quaternions.
    """
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    dot = np.sum(a * b, axis=1)
    b = np.where(dot[:, None] < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    wa = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, sin_t))
    wb = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, sin_t))
    out = wa[:, None] * a + wb[:, None] * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class Recording:
    """Named, multi-rate channels from one session, plus what was missing.

    Parameters
    ----------
    channels
        Name -> :class:`Channel`.
    gaps
        Every stretch of missing data found while reading (never silently filled).
    metadata
        Free-form provenance: file path, checksum (``sha256``), reader, warnings.
    """

    channels: Mapping[str, Channel]
    gaps: tuple[Gap, ...] = ()
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", dict(self.channels))
        object.__setattr__(self, "gaps", tuple(self.gaps))
        object.__setattr__(self, "metadata", dict(self.metadata))

    # -------------------------------------------------------------- access
    def __getitem__(self, name: str) -> Channel:
        try:
            return self.channels[name]
        except KeyError as err:
            raise DataError(
                f"recording has no channel {name!r}; available: {', '.join(sorted(self.channels)) or '(none)'}"
            ) from err

    def __contains__(self, name: object) -> bool:
        return name in self.channels

    def __iter__(self) -> Iterator[str]:
        return iter(self.channels)

    def __len__(self) -> int:
        return len(self.channels)

    @property
    def names(self) -> list[str]:
        """Channel names, sorted."""
        return sorted(self.channels)

    @property
    def span_ns(self) -> tuple[int, int]:
        """(first, last) timestamp over all channels [ns]."""
        starts = [c.t_ns[0] for c in self.channels.values() if c.n_samples]
        ends = [c.t_ns[-1] for c in self.channels.values() if c.n_samples]
        if not starts:
            raise DataError("recording is empty: no channel has samples")
        return int(min(starts)), int(max(ends))

    def gaps_of(self, name: str) -> list[Gap]:
        """Gaps recorded for one channel."""
        return [g for g in self.gaps if g.channel == name]

    # -------------------------------------------------------------- building
    def select(self, names: Iterable[str]) -> Recording:
        """A recording with only ``names`` (error listing the available ones if one is absent)."""
        names = list(names)
        chans = {n: self[n] for n in names}
        return Recording(chans, tuple(g for g in self.gaps if g.channel in chans), self.metadata)

    def with_channels(self, extra: Mapping[str, Channel], gaps: Sequence[Gap] = ()) -> Recording:
        """A recording with channels added or replaced."""
        chans = dict(self.channels)
        chans.update(extra)
        return Recording(chans, self.gaps + tuple(gaps), self.metadata)

    def slice_ns(self, t0_ns: int, t1_ns: int) -> Recording:
        """Every channel restricted to ``t0_ns <= t < t1_ns``."""
        chans = {n: c.slice_ns(t0_ns, t1_ns) for n, c in self.channels.items()}
        gaps = tuple(g for g in self.gaps if g.end_ns >= t0_ns and g.start_ns < t1_ns)
        return Recording(chans, gaps, self.metadata)

    def slice_s(self, t0_s: float, t1_s: float) -> Recording:
        """Every channel restricted to ``t0_s <= t < t1_s`` [s]."""
        return self.slice_ns(int(round(t0_s * 1e9)), int(round(t1_s * 1e9)))

    def align(
        self,
        names: Sequence[str] | None = None,
        *,
        rate_hz: float | None = None,
        t_ns: np.ndarray | None = None,
        reference: str | None = None,
        max_gap_s: float | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Resample channels onto one clock.

        Give exactly one of ``rate_hz`` (a uniform clock over the channels' common span),
        ``t_ns`` (explicit times) or ``reference`` (the timestamps of that channel).

        Parameters
        ----------
        names
            Channels to align (default: all).
        max_gap_s
            Targets more than this from valid data become NaN (see :meth:`Channel.resample`).

        Returns
        -------
        t_ns : numpy.ndarray
            ``(M,)`` int64 common times [ns].
        values : dict
            Name -> ``(M, k)`` resampled values (NaN where data were missing).
        """
        names = list(self.channels) if names is None else list(names)
        chans = [self[n] for n in names]
        given = sum(x is not None for x in (rate_hz, t_ns, reference))
        if given != 1:
            raise DataError("align: give exactly one of rate_hz, t_ns or reference")
        if t_ns is None:
            if reference is not None:
                t_ns = self[reference].t_ns
            else:
                if not rate_hz or rate_hz <= 0:
                    raise DataError(f"align: rate_hz must be > 0, got {rate_hz!r}")
                nonempty = [c for c in chans if c.n_samples]
                if not nonempty:
                    raise DataError("align: the selected channels have no samples")
                t0 = max(int(c.t_ns[0]) for c in nonempty)
                t1 = min(int(c.t_ns[-1]) for c in nonempty)
                if t1 <= t0:
                    raise DataError(
                        "align: the channels do not overlap in time; check clocks (estimate the "
                        "offset with sensing.mocap.estimate.clock_offset)"
                    )
                step = 1e9 / rate_hz
                count = int(np.floor((t1 - t0) / step)) + 1
                t_ns = t0 + np.round(np.arange(count) * step).astype(np.int64)
        t_ns = np.asarray(t_ns, dtype=np.int64)
        gap_ns = None if max_gap_s is None else int(round(max_gap_s * 1e9))
        return t_ns, {n: c.resample(t_ns, max_gap_ns=gap_ns) for n, c in zip(names, chans)}

    def to_experiment(
        self,
        commands: Sequence[str],
        configuration: str,
        *,
        rate_hz: float | None = None,
        reference: str | None = None,
        configuration_derivatives: tuple[str, str] | None = None,
        name: str = "",
    ) -> Experiment:
        """Build the :class:`~sysid.identify.experiment.Experiment` that identification consumes.

        Parameters
        ----------
        commands
            Channel names whose columns, in order, are the actuator commands (zero-order hold).
        configuration
            Channel of degrees of curvature ``q`` [rad] (from :mod:`sensing.mocap.frames`).
        rate_hz, reference
            The common clock (default: the configuration channel's own timestamps).
        configuration_derivatives
            Optional channel names of ``qd`` and ``qdd`` (from :mod:`sensing.mocap.estimate`).

        Raises
        ------
        DataError
            If the aligned data hold NaN (gaps must be bridged or the experiment split first).
        """
        if rate_hz is None and reference is None:
            reference = configuration
        names = list(commands) + [configuration] + list(configuration_derivatives or ())
        t_ns, vals = self.align(names, rate_hz=rate_hz, reference=reference)
        u = np.concatenate([vals[c] for c in commands], axis=1)
        q = vals[configuration]
        keep = np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(q), axis=1)
        # leading samples before the first command are not a gap: commands start later
        first = int(np.argmax(keep)) if keep.any() else 0
        last = len(keep) - int(np.argmax(keep[::-1])) if keep.any() else 0
        inner = keep[first:last]
        if not keep.any():
            raise DataError(
                f"{name or 'experiment'}: no sample has both commands and configuration; check the "
                "topics and clocks"
            )
        if not inner.all():
            raise DataError(
                f"{name or 'experiment'}: {int((~inner).sum())} samples of "
                f"{configuration!r}/commands are missing inside the run; bridge short gaps or split "
                "the experiment (sensing.mocap.estimate.bridge_gaps / split_at_gaps)"
            )
        sl = slice(first, last)
        qd = qdd = None
        if configuration_derivatives:
            qd = vals[configuration_derivatives[0]][sl]
            qdd = vals[configuration_derivatives[1]][sl]
        units = {c: self[c].unit for c in commands}
        unit = next(iter(units.values())) if len(set(units.values())) == 1 else "mixed"
        return Experiment(
            t=(t_ns[sl] - t_ns[first]).astype(np.float64) * 1e-9,
            u=u[sl], q=q[sl], qd=qd, qdd=qdd, command_unit=unit,
            source={"recording": dict(self.metadata), "commands": list(commands),
                    "configuration": configuration, "t0_ns": int(t_ns[first])},
            name=name,
        )

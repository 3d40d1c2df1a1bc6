"""What the contact detector reports: events, their tables and JSON, and the per-sample report.

Segments are 0-based in code and 1-based (1 = the segment at the base) in everything a user reads:
:meth:`ContactEvent.to_dict`, ``events.json``, ``events.csv``, the ``contact/...`` channels.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sensing.contact.noise import Thresholds, json_float

__all__ = ["ContactEvent", "ContactReport", "EVENT_COLUMNS", "events_table", "events_json"]

_NAN2 = (math.nan, math.nan)


@dataclass(frozen=True)
class ContactEvent:
    """One detected contact.

    Attributes
    ----------
    start_s, end_s : float [s]
        Start (the chi-square detector: the sample where the statistic crossed the threshold, known
        online at that sample); end (the first sample of the final stretch below the release level).
    segment : int
        Contact segment, 0-based in code; every output a user reads (:meth:`to_dict`,
        ``events.json``, ``events.csv``, the ``contact/segment`` channel, the CLI table) numbers
        segments from 1 (1 = the segment at the base), like ``--known-segment`` and the manifest.
    arc_length_m : float [m]
        Contact point along that segment.
    peak_time_s : float [s]
        Where the force estimate (averaged over a short window) is largest.
    peak_force_N : (float, float) [N]
        The force there, base frame.
    mean_force_N : (float, float) [N]
        The plateau force: mean estimate over the event's samples above the release level.
    peak_force_norm_N : float [N]
        ``|peak_force_N|``.
    point_m : (float, float) [m]
        Contact point at the peak, base frame.
    condition : float
        ``cond(J_c)`` at the peak (``inf``: only the moment of the force is determined).
    peak_ratio : float
        How far the event rose above its threshold: chi-square detector ``sqrt(d_peak / h_on)``;
        threshold rules the largest ``|tau_hat_i - offset_i| / h_i``.
    peak_tau_Nm : tuple of float [N m]
        ``tau_hat - offset`` where the statistic peaked, ``(n,)``.
    segment_by_threshold : int
        The deepest segment whose own residual crossed its (per-segment) threshold.
    isolation : str
        ``"decided"``, ``"undecidable"`` (the runner-up segment explains the data about as well,
        see ``margin``), ``"two contacts"`` (a pair of contacts explains it clearly better;
        ``second_*``) or ``"threshold rule"`` (the older per-segment detector).
    runner_up_segment : int
        Best candidate on another segment (0-based; -1 if none).
    runner_up_arc_length_m : float [m]
    margin : float
        ``2 log`` likelihood ratio of the chosen segment over the runner-up (NaN for the threshold rule).
    arc_range_m : (float, float) [m]
        Arcs of the chosen segment that fit within the decision margin.
    observable_directions : tuple of (float, float)
        Unit force directions (base frame) the residual determines at the peak; a missing one is
        not observable there and its force component is reported as 0.
    force_sd_N : tuple of float [N]
        Standard deviation of one sample's force estimate along each observable direction.
    plateau_sd_N : tuple of float [N]
        The same for ``mean_force_N`` (the samples are correlated: the noise model's mean factor).
    second_segment : int
        ``"two contacts"``: the other contact's segment (0-based; -1 otherwise).
    second_arc_length_m : float [m]
    second_mean_force_N, second_peak_force_N : (float, float) [N]
    misfit_per_dof : float
        Misfit of the chosen single contact per degree of freedom (about 1: explained to the noise).
    statistic_peak : float
        Largest chi-square statistic in the event.
    threshold : float
        The start threshold in force when the event started.
    n_samples : int
        Samples above the release level (those fitted).
    """

    start_s: float
    end_s: float
    segment: int
    arc_length_m: float
    peak_time_s: float
    peak_force_N: tuple[float, float]
    mean_force_N: tuple[float, float]
    peak_force_norm_N: float
    point_m: tuple[float, float]
    condition: float
    peak_ratio: float
    peak_tau_Nm: tuple[float, ...]
    segment_by_threshold: int
    isolation: str = "threshold rule"
    runner_up_segment: int = -1
    runner_up_arc_length_m: float = math.nan
    margin: float = math.nan
    arc_range_m: tuple[float, float] = _NAN2
    observable_directions: tuple[tuple[float, float], ...] = ()
    force_sd_N: tuple[float, ...] = ()
    plateau_sd_N: tuple[float, ...] = ()
    second_segment: int = -1
    second_arc_length_m: float = math.nan
    second_mean_force_N: tuple[float, float] = _NAN2
    second_peak_force_N: tuple[float, float] = _NAN2
    misfit_per_dof: float = math.nan
    statistic_peak: float = math.nan
    threshold: float = math.nan
    n_samples: int = 0
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def duration_s(self) -> float:
        """``end_s - start_s`` [s]."""
        return self.end_s - self.start_s

    @property
    def decided(self) -> bool:
        """Whether the segment was told apart from the runner-up."""
        return self.isolation in ("decided", "two contacts", "threshold rule")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (non-finite numbers become ``None``; segments 1-based, absent ones ``None``)."""
        d = asdict(self)
        d.pop("extra")
        d["segment"] = self.segment + 1
        d["segment_by_threshold"] = self.segment_by_threshold + 1
        for k in ("runner_up_segment", "second_segment"):
            d[k] = getattr(self, k) + 1 if getattr(self, k) >= 0 else None
        for k, v in list(d.items()):
            if isinstance(v, float):
                d[k] = json_float(v)
            elif isinstance(v, tuple | list):
                d[k] = [[json_float(a) for a in x] if isinstance(x, tuple | list) else
                        (json_float(x) if isinstance(x, float) else x) for x in v]
        d["duration_s"] = self.duration_s
        return d


EVENT_COLUMNS: tuple[str, ...] = (
    "start_s", "end_s", "duration_s", "segment", "arc_length_m", "peak_time_s", "peak_fx_N", "peak_fy_N",
    "peak_force_norm_N", "mean_fx_N", "mean_fy_N", "point_x_m", "point_y_m", "condition", "peak_ratio",
    "segment_by_threshold", "isolation", "runner_up_segment", "runner_up_arc_length_m", "margin", "arc_min_m",
    "arc_max_m", "dir1_x", "dir1_y", "dir2_x", "dir2_y", "force_sd1_N", "force_sd2_N", "second_segment",
    "second_arc_length_m", "second_mean_fx_N", "second_mean_fy_N", "misfit_per_dof",
)
"""Columns of :func:`events_table` (``events.csv``); missing values are empty (segments) or NaN."""


def events_table(events: Sequence[ContactEvent]) -> list[dict[str, Any]]:
    """Events as flat rows (keys :data:`EVENT_COLUMNS`) for CSV; segments 1-based (absent: empty)."""
    rows = []
    for e in events:
        dirs = list(e.observable_directions) + [_NAN2] * (2 - len(e.observable_directions))
        sds = list(e.force_sd_N) + [math.nan] * (2 - len(e.force_sd_N))
        rows.append({
            "start_s": e.start_s, "end_s": e.end_s, "duration_s": e.duration_s, "segment": e.segment + 1,
            "arc_length_m": e.arc_length_m, "peak_time_s": e.peak_time_s,
            "peak_fx_N": e.peak_force_N[0], "peak_fy_N": e.peak_force_N[1],
            "peak_force_norm_N": e.peak_force_norm_N, "mean_fx_N": e.mean_force_N[0],
            "mean_fy_N": e.mean_force_N[1], "point_x_m": e.point_m[0], "point_y_m": e.point_m[1],
            "condition": e.condition, "peak_ratio": e.peak_ratio, "segment_by_threshold": e.segment_by_threshold + 1,
            "isolation": e.isolation, "runner_up_segment": e.runner_up_segment + 1 if e.runner_up_segment >= 0 else "",
            "runner_up_arc_length_m": e.runner_up_arc_length_m, "margin": e.margin,
            "arc_min_m": e.arc_range_m[0], "arc_max_m": e.arc_range_m[1],
            "dir1_x": dirs[0][0], "dir1_y": dirs[0][1], "dir2_x": dirs[1][0], "dir2_y": dirs[1][1],
            "force_sd1_N": sds[0], "force_sd2_N": sds[1],
            "second_segment": e.second_segment + 1 if e.second_segment >= 0 else "",
            "second_arc_length_m": e.second_arc_length_m, "second_mean_fx_N": e.second_mean_force_N[0],
            "second_mean_fy_N": e.second_mean_force_N[1], "misfit_per_dof": e.misfit_per_dof,
        })
    return rows


def events_json(events: Sequence[ContactEvent], thresholds: Thresholds, extra: dict[str, Any] | None = None) -> str:
    """The JSON document of ``events.json``: events, thresholds and ``extra`` (settings, provenance)."""
    doc: dict[str, Any] = {"format": "softarm.contact_events", "format_version": 2,
                           "segment_numbering": "1-based: segment 1 is at the base",
                           "events": [e.to_dict() for e in events], "thresholds": thresholds.to_dict()}
    doc.update(extra or {})
    return json.dumps(doc, indent=2, allow_nan=False, default=_json_default) + "\n"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return [_json_default(x) if isinstance(x, np.ndarray) else json_float(x) for x in o]
    if isinstance(o, np.floating):
        return json_float(o)
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ============================================================================= per-sample report
@dataclass(frozen=True, eq=False)
class ContactReport:
    """Everything :func:`sensing.contact.detect.observe_recording` found, on the recording's clock.

    Attributes
    ----------
    t_ns : (N,) int64 [ns]
        Sample stamps (the state estimator's clock, gap-free stretches concatenated).
    t_ref_ns : int [ns]
        Stamp of ``t_s = 0``: the first sample.
    q, qd : (N, n) [rad], [rad/s]
        Configuration and rates used (from the state estimator).
    tau_ext : (N, n) [N m]
        Observer residual (restarts at 0 at the start of every stretch).
    effort : (N, m) [N m] or [N]
        Actuator efforts from the commands.
    ratio : (N, n)
        ``|tau_ext - offset| / threshold`` (per-segment thresholds; for ``"chi2"`` the marginal ones
        of the calibration).
    active : (N,) bool
        Inside a detected event.
    segment : (N,) int
        Contact segment inside events, -1 elsewhere.
    force : (N, 2) [N]
        Force estimate at the event's contact point inside events, NaN elsewhere.
    thresholds : Thresholds
        The thresholds at the end (``"chi2"``: after adding the free motion seen).
    events : tuple of ContactEvent
        Times in seconds from ``t_ref_ns``.
    stretches : tuple of (int, int)
        Sample index ranges ``[a, b)`` of the gap-free stretches.
    settings : dict
        Observer, gain, smoother, calibration and detection settings.
    statistic : (N, 3) or None
        ``"chi2"``: the statistic ``d``, the start and the release thresholds at each sample.
    initial_thresholds : Thresholds or None
        ``"chi2"``: the calibration's thresholds, before adding free motion.
    """

    t_ns: np.ndarray
    t_ref_ns: int
    q: np.ndarray
    qd: np.ndarray
    tau_ext: np.ndarray
    effort: np.ndarray
    ratio: np.ndarray
    active: np.ndarray
    segment: np.ndarray
    force: np.ndarray
    thresholds: Thresholds
    events: tuple[ContactEvent, ...]
    stretches: tuple[tuple[int, int], ...]
    settings: dict[str, Any]
    statistic: np.ndarray | None = None
    initial_thresholds: Thresholds | None = None

    @property
    def t_s(self) -> np.ndarray:
        """``(N,)`` seconds from ``t_ref_ns``."""
        return (self.t_ns - self.t_ref_ns).astype(np.float64) * 1e-9

    def to_recording(self) -> Any:
        """The per-sample results as a :class:`~sensing.io.recording.Recording` (for MCAP/CSV).

        Channels: ``observer/tau_ext`` [N m], ``observer/ratio`` [-], ``observer/effort``,
        ``observer/q`` [rad], ``observer/qd`` [rad/s], ``contact/active`` [-] (0/1),
        ``contact/segment`` [-] (1-based contact segment; 0 outside events), ``contact/force`` [N]
        (fx, fy; NaN outside), ``contact/isolation`` (per sample inside events: ``runner_up_segment``
        (1-based, 0 none), ``margin``, ``decided`` (0/1), ``arc_length_m``; NaN outside),
        ``contact/statistic`` (``d``, ``on``, ``off``; chi-square detector) and ``contact/events``
        (one sample per event, stamped at its start: ``segment``, ``runner_up_segment``, ``margin``,
        ``decided``, ``duration_s``, plateau and peak force, ``condition``, ``second_segment``).
        All on the recording's clock, to open next to the raw topics.
        """
        from sensing.io.recording import Channel, Recording

        n = self.tau_ext.shape[1]
        m = self.effort.shape[1]
        t = self.t_ns
        seg_f = tuple(f"s{i}" for i in range(n))
        ch = {
            "observer/tau_ext": Channel(t, self.tau_ext, unit="N m", source="observer", fields=seg_f),
            "observer/ratio": Channel(t, self.ratio, unit="1", source="observer", fields=seg_f),
            "observer/effort": Channel(t, self.effort, unit="N m" if self.settings.get("actuation") != "tendon" else "N",
                                       source="observer", fields=tuple(f"e{j}" for j in range(m))),
            "observer/q": Channel(t, self.q, unit="rad", source="state estimate", fields=seg_f),
            "observer/qd": Channel(t, self.qd, unit="rad/s", source="state estimate", fields=seg_f),
            "contact/active": Channel(t, self.active.astype(np.float64), unit="1", source="detector",
                                      fields=("active",)),
            "contact/segment": Channel(t, self.segment.astype(np.float64) + 1.0, unit="1", source="detector",
                                       fields=("segment",)),
            "contact/force": Channel(t, self.force, unit="N", source="detector", fields=("fx", "fy")),
        }
        iso = np.full((t.size, 4), np.nan)
        t_s = self.t_s
        rows = []
        for e in self.events:
            sel = (t_s >= e.start_s - 1e-9) & (t_s <= e.end_s + 1e-9)
            iso[sel] = (e.runner_up_segment + 1, e.margin, float(e.decided), e.arc_length_m)
            rows.append((e.segment + 1, e.runner_up_segment + 1, e.margin, float(e.decided), e.duration_s,
                         *e.mean_force_N, *e.peak_force_N, e.condition, e.second_segment + 1))
        ch["contact/isolation"] = Channel(t, iso, unit="1", source="detector",
                                          fields=("runner_up_segment", "margin", "decided", "arc_length_m"))
        if self.statistic is not None:
            ch["contact/statistic"] = Channel(t, np.asarray(self.statistic, dtype=np.float64), unit="1",
                                              source="detector", fields=("d", "on", "off"))
        at = np.clip(np.searchsorted(t_s, [e.start_s - 1e-9 for e in self.events]), 0, max(t.size - 1, 0))
        ev_t = np.asarray(t[at] if t.size else [], dtype=np.int64).reshape(len(self.events))  # the samples' stamps
        ev_v = np.asarray(rows, dtype=np.float64).reshape(len(rows), 11)
        ch["contact/events"] = Channel(ev_t, ev_v, unit="1", source="detector", fields=(
            "segment", "runner_up_segment", "margin", "decided", "duration_s", "mean_fx_N", "mean_fy_N",
            "peak_fx_N", "peak_fy_N", "condition", "second_segment"))
        return Recording(ch, (), {"reader": "sensing.contact.detect.observe_recording",
                                  "t_ref_ns": int(self.t_ref_ns)})

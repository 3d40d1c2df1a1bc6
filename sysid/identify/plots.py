"""Figures of an identification: measured vs predicted, the grid's cost landscape, the intervals.

Every function returns a :class:`matplotlib.figure.Figure` drawn on an Agg canvas (no pyplot, no
global state, no display); :func:`save_figure` writes one atomically (format from the suffix), with
the date in PDF and SVG metadata fixed by :func:`sysid.fileio.output_time` (``SOURCE_DATE_EPOCH``)
so that the same figure gives the same bytes.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import ParameterError, ShapeError
from sysid.fileio import atomic_write_bytes, check_writable, output_time
from sysid.identify.experiment import Experiment
from sysid.identify.results import FitResult, Interval, LandscapeSummary

__all__ = ["figure_metadata", "plot_actuator_fit", "plot_cost_landscape", "plot_intervals",
           "plot_measured_vs_predicted", "save_figure"]


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_actuator_fit(
    fit: Any,
    records: Sequence[tuple[Any, Any, Any, Any]],
    *,
    labels: Sequence[str] | None = None,
    title: str = "",
) -> Any:
    """One panel per actuator: recorded output (points) and ``alpha x + b`` of the fit (lines).

    Parameters
    ----------
    fit
        :class:`sysid.identify.actuator.ActuatorFit`.
    records
        The ``(t (N,) [s], y (N, m), t_u (N_u,) [s], u (N_u, m))`` records it was fitted on.
    labels
        Legend entries per record.
    title
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from sysid.identify.actuator import filter_commands

    recs = list(records)
    if not recs:
        raise ParameterError("records: expected at least one (t, y, t_u, u) record")
    m = int(np.size(fit.gain))
    fig = _figure(7.5, 1.8 * m + 0.6)
    axes = fig.subplots(m, 1, sharex=True, squeeze=False)[:, 0]
    for k, (t, y, t_u, u) in enumerate(recs):
        t = np.asarray(t, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64).reshape(t.size, -1)
        x = filter_commands(t, t_u, u, fit.gamma, fit.dead_time)
        label = labels[k] if labels is not None else f"record {k + 1}"
        for j, ax in enumerate(axes):
            ok = np.isfinite(y[:, j])
            if not ok.any():
                continue
            line = ax.plot(t[ok], fit.gain[j] * x[ok, j] + fit.offset[j], lw=1.2, label=label)[0]
            ax.plot(t[ok][::max(1, ok.sum() // 400)], y[ok, j][::max(1, ok.sum() // 400)], ".", ms=2,
                    color=line.get_color(), alpha=0.5)
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"actuator {j + 1}")
        ax.set_title(f"gamma {fit.gamma[j]:.4g} s, dead time {fit.dead_time[j]:.3g} s, fit {fit.fit_percent[j]:.1f} %",
                     fontsize=8, loc="right")
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_measured_vs_predicted(
    experiments: Sequence[Experiment],
    predictions: Sequence[np.ndarray],
    *,
    labels: Sequence[str] | None = None,
    title: str = "",
) -> Any:
    """One panel per segment: measured ``q`` (points) and predicted ``q`` (lines) of every experiment.

    Parameters
    ----------
    experiments
        Experiments with their measured ``q`` ``(N_e, n)`` [rad].
    predictions
        Simulated ``q`` per experiment, same shapes (e.g. :attr:`ValidationReport.predictions`).
    labels
        Legend entries per experiment (default: the experiment names).
    title
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    exps = list(experiments)
    preds = [np.asarray(p, dtype=np.float64) for p in predictions]
    if len(exps) != len(preds) or not exps:
        raise ParameterError("experiments and predictions: expected the same non-zero number of each")
    for e, p in zip(exps, preds):
        if p.shape != e.q.shape:
            raise ShapeError(f"prediction for {e.name!r}: expected shape {e.q.shape}, got {p.shape}")
    n = exps[0].n_segments
    names = list(labels) if labels is not None else [e.name or f"experiment {i}" for i, e in enumerate(exps)]
    fig = _figure(8.0, 1.6 * n + 0.8)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    colors = [f"C{i % 10}" for i in range(len(exps))]
    for i, ax in enumerate(axes):
        for e, p, c, name in zip(exps, preds, colors, names):
            ax.plot(e.t, e.q[:, i], ".", ms=2, color=c, alpha=0.5, label=f"{name} measured" if i == 0 else None)
            ax.plot(e.t, p[:, i], "-", lw=1.2, color=c, label=f"{name} predicted" if i == 0 else None)
        ax.set_ylabel(f"q[{i}] [rad]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="best", fontsize="x-small", ncol=2)
    if title:
        fig.suptitle(title)
    return fig


def plot_cost_landscape(
    landscape: LandscapeSummary,
    *,
    cost: np.ndarray | None = None,
    axes_names: Sequence[str] | None = None,
    pair: tuple[int, int] | None = None,
) -> Any:
    """The equation-error cost as a function of each actuator's gamma (minimum over the rest).

    Parameters
    ----------
    landscape
        :attr:`FitResult.landscape`.
    cost, axes_names
        The full cost array and its axis names (``ArmIdentifier.cost_landscape_`` and
        ``landscape_axes_``), needed for ``pair``.
    pair
        Two actuators whose gammas span an extra panel: the cost over both, the other grid
        coordinates at the chosen point.

    Returns
    -------
    matplotlib.figure.Figure
    """
    marg = np.asarray(landscape.marginal_min, dtype=np.float64)
    g = np.asarray(landscape.gamma_grid, dtype=np.float64)
    g2 = np.tile(g, (marg.shape[0], 1)) if g.ndim == 1 else g
    extra = pair is not None
    fig = _figure(9.0 if extra else 6.0, 4.0)
    panels = fig.subplots(1, 2 if extra else 1, squeeze=False)[0]
    ax = panels[0]
    for j in range(marg.shape[0]):
        ax.semilogy(g2[j], marg[j], "-o", ms=3, label=f"gamma[{j}]" if marg.shape[0] > 1 else "gamma")
        ax.axvline(float(landscape.best_gamma[j]), color=f"C{j % 10}", lw=0.8, ls="--")
    ax.set_xlabel("gamma [s]")
    ax.set_ylabel("equation-error SSE (min over the others) [N^2 m^2]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="x-small")
    if extra:
        if cost is None or axes_names is None:
            raise ParameterError("pair: pass cost= and axes_names= (ArmIdentifier.cost_landscape_, landscape_axes_)")
        a, b = pair
        names = list(axes_names)
        try:
            ia, ib = names.index(f"gamma[{a}]"), names.index(f"gamma[{b}]")
        except ValueError as err:
            raise ParameterError(f"pair: gamma[{a}] and gamma[{b}] must be axes of the landscape ({names})") from err
        best = np.unravel_index(int(np.argmin(cost)), cost.shape)
        idx = [slice(None) if k in (ia, ib) else best[k] for k in range(cost.ndim)]
        sl = cost[tuple(idx)]
        if ia > ib:
            sl = sl.T
        im = panels[1].pcolormesh(g2[b], g2[a], np.log10(np.maximum(sl, 1e-300)), shading="nearest")
        panels[1].plot([landscape.best_gamma[b]], [landscape.best_gamma[a]], "r+", ms=12)
        panels[1].set_xlabel(f"gamma[{b}] [s]")
        panels[1].set_ylabel(f"gamma[{a}] [s]")
        fig.colorbar(im, ax=panels[1], label="log10 SSE")
    return fig


def plot_intervals(
    result: FitResult,
    *,
    truth: Mapping[str, Any] | None = None,
    ratios: bool = True,
) -> Any:
    """Each parameter's interval relative to its estimate (``low/est - 1`` .. ``high/est - 1``).

    Parameters
    ----------
    result
        A fit.
    truth
        Optional known values keyed like the intervals (``stiffness_Nm_per_rad``: array), drawn as
        crosses (synthetic checks).
    ratios
        Also draw the ratio intervals (sharp) beside the absolute ones (scale weak on 001's arm).

    Returns
    -------
    matplotlib.figure.Figure
    """
    items: list[tuple[str, Interval]] = list(result.intervals.items())
    if ratios:
        items += list(result.ratio_intervals.items())
    labels: list[str] = []
    lo: list[float] = []
    hi: list[float] = []
    tr: list[float] = []
    st = result.settings
    shared = {
        "stiffness_Nm_per_rad": bool(st.get("share_stiffness", False)),
        "damping_Nms_per_rad": bool(st.get("share_damping", False)),
        "stiffness_over_damping_per_s": bool(st.get("share_stiffness", False) and st.get("share_damping", False)),
        "gamma_s": bool(st.get("share_gamma", False)),
        "dead_time_s": bool(st.get("share_dead_time", False)),
    }
    for key, iv in items:
        for i in range(iv.estimate.size):
            est = float(iv.estimate[i])
            if est == 0 or (shared.get(key, False) and i > 0):  # a shared parameter is drawn once
                continue
            labels.append(f"{key}[{i}]")
            lo.append(float(iv.low[i]) / est - 1.0)
            hi.append(float(iv.high[i]) / est - 1.0)
            t = np.nan
            if truth is not None and key in truth:
                t = float(np.ravel(truth[key])[i]) / est - 1.0
            tr.append(t)
    fig = _figure(7.0, 0.25 * len(labels) + 1.2)
    ax = fig.subplots()
    y = np.arange(len(labels))
    ax.hlines(y, 100 * np.array(lo), 100 * np.array(hi), lw=3, color="C0")
    ax.plot(np.zeros(len(labels)), y, "k|", ms=8)
    if truth is not None:
        ax.plot(100 * np.array(tr), y, "rx", label="truth")
        ax.legend(fontsize="x-small")
    ax.set_yticks(y, labels, fontsize="x-small")
    ax.invert_yaxis()
    lev = next((iv.level for _, iv in items), 0.95)
    ax.set_xlabel(f"{100 * lev:.0f} % interval relative to the estimate [%]")
    ax.grid(True, axis="x", alpha=0.3)
    if result.scale_weakly_identified:
        ax.set_title("scale weakly identified: ratios sharp, absolute values less so", fontsize="small")
    return fig


def figure_metadata(fmt: str) -> dict[str, Any] | None:
    """``savefig(metadata=...)`` for format ``fmt`` that makes the file depend only on the figure.

    PNG carries no date (matplotlib writes only its version); PDF and SVG get the creation date of
    :func:`sysid.fileio.output_time` (``SOURCE_DATE_EPOCH`` when set) instead of the clock.  Other
    formats: None (matplotlib's defaults).  :func:`save_figure` also fixes the salt of SVG ids.
    """
    if fmt == "pdf":
        return {"CreationDate": output_time()}
    if fmt == "svg":
        return {"Date": output_time().strftime("%Y-%m-%dT%H:%M:%S")}
    return None


def save_figure(fig: Any, path: str | Path, *, force: bool = False, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` atomically (format from the suffix: .png, .pdf, .svg); never clobbers
    an existing file unless ``force``; the PDF/SVG date is :func:`figure_metadata`'s."""
    import matplotlib

    path = check_writable(path, force)
    fmt = path.suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    try:
        # SVG element ids are hashed with a random salt unless one is given
        with matplotlib.rc_context({"svg.hashsalt": "softarm"}):
            fig.savefig(buf, format=fmt, dpi=dpi, metadata=figure_metadata(fmt))
    except ValueError as err:
        raise ParameterError(f"{path}: cannot save a figure as {fmt!r} ({err}); use .png, .pdf or .svg") from err
    return atomic_write_bytes(path, buf.getvalue(), force=force)

"""A self-contained HTML report: sections of text, tables and PNG figures embedded as base64.

:class:`Report` collects sections; :meth:`Report.to_html` gives one HTML file that needs nothing
else (no scripts, no external style sheets or images), so it can be mailed, archived next to the
results it describes, or opened from a read-only share.  Figures are matplotlib figures (drawn on
an Agg canvas, no display needed) or PNG bytes.

The figure helpers below draw what the end-to-end run reports and no other module draws:
residuals of a validation, closed-loop tracking and surface following, observer residuals with
contact events.

>>> rep = Report("fit of arm 3")                                   # doctest: +SKIP
>>> sec = rep.section("Parameters", "What the fit found.")         # doctest: +SKIP
>>> sec.table(["parameter", "value"], [["k [N m/rad]", "0.56"]])   # doctest: +SKIP
>>> rep.write("report.html")                                       # doctest: +SKIP
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import ParameterError
from sysid.fileio import atomic_write_text, utc_timestamp

__all__ = [
    "Report",
    "Section",
    "figure_png",
    "plot_residuals",
    "plot_tracking",
    "plot_surface",
    "plot_observer",
]

_CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1100px;
       color: #1b1b1b; line-height: 1.45; padding: 0 1em; }
h1 { border-bottom: 2px solid #345; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: .8em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #eef1f5; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .caption { font-size: .9em; color: #444; }
.status { padding: .4em .8em; border-radius: 4px; margin: .6em 0; }
.ok { background: #e6f4ea; border: 1px solid #9cc9a8; }
.missing { background: #fdecea; border: 1px solid #e3a29b; }
.note { background: #fff8e1; border: 1px solid #e6d28a; }
code { background: #f3f3f3; padding: 0 .2em; }
nav ol { columns: 2; }
"""


def figure_png(fig: Any, *, dpi: int = 100) -> bytes:
    """PNG bytes of a matplotlib figure (or ``fig`` itself when it already is PNG bytes)."""
    if isinstance(fig, (bytes, bytearray)):
        data = bytes(fig)
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ParameterError("figure: bytes given that are not a PNG image")
        return data
    if not hasattr(fig, "savefig"):
        raise ParameterError(f"figure: expected a matplotlib Figure or PNG bytes, got {type(fig).__name__}")
    if getattr(fig, "canvas", None) is None or type(fig.canvas).__name__ == "FigureCanvasBase":
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _is_number(x: Any) -> bool:
    if isinstance(x, (bool, np.bool_)):
        return False
    if isinstance(x, (int, float, np.integer, np.floating)):
        return True
    try:
        float(str(x).replace("%", "").replace("+", "", 1))
    except ValueError:
        return False
    return True


@dataclass
class Section:
    """One titled part of a report; add blocks in reading order."""

    title: str
    blocks: list[str] = field(default_factory=list)

    def paragraph(self, text: str) -> Section:
        """Add a paragraph of plain text (escaped)."""
        self.blocks.append(f"<p>{_esc(text)}</p>")
        return self

    def items(self, lines: Sequence[str]) -> Section:
        """Add a bulleted list of plain-text lines."""
        self.blocks.append("<ul>" + "".join(f"<li>{_esc(x)}</li>" for x in lines) + "</ul>")
        return self

    def status(self, text: str, kind: str = "ok") -> Section:
        """Add a highlighted line: ``kind`` ``"ok"``, ``"missing"`` (a stage that did not run) or ``"note"``."""
        if kind not in ("ok", "missing", "note"):
            raise ParameterError(f"status kind: expected 'ok', 'missing' or 'note', got {kind!r}")
        self.blocks.append(f'<div class="status {kind}">{_esc(text)}</div>')
        return self

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str = "") -> Section:
        """Add a table; numeric cells are right-aligned.  ``caption`` says what the numbers mean."""
        width = len(header)
        for r in rows:
            if len(r) != width:
                raise ParameterError(f"table {self.title!r}: a row has {len(r)} cells for {width} columns")
        head = "".join(f"<th>{_esc(h)}</th>" for h in header)
        body = "".join(
            "<tr>" + "".join(f'<td class="num">{_esc(c)}</td>' if _is_number(c) else f"<td>{_esc(c)}</td>"
                             for c in r) + "</tr>" for r in rows)
        cap = f'<div class="caption">{_esc(caption)}</div>' if caption else ""
        self.blocks.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>{cap}")
        return self

    def figure(self, fig: Any, caption: str, *, dpi: int = 100, alt: str = "") -> Section:
        """Add a figure (matplotlib Figure or PNG bytes), embedded as a base64 PNG, with its caption."""
        data = base64.b64encode(figure_png(fig, dpi=dpi)).decode("ascii")
        self.blocks.append(
            f'<figure><img alt="{_esc(alt or caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_esc(caption)}</figcaption></figure>")
        return self

    def preformatted(self, text: str) -> Section:
        """Add monospaced text (commands, file listings)."""
        self.blocks.append(f"<pre>{_esc(text)}</pre>")
        return self


class Report:
    """A self-contained HTML report.

    Parameters
    ----------
    title
        The page title.
    intro
        A paragraph under the title.
    provenance
        Key -> value lines shown in a table at the end (inputs, checksums, versions, settings).
    """

    def __init__(self, title: str, intro: str = "", provenance: Mapping[str, Any] | None = None) -> None:
        self.title = str(title)
        self.intro = str(intro)
        self.provenance: dict[str, Any] = dict(provenance or {})
        self.sections: list[Section] = []

    def section(self, title: str, text: str = "") -> Section:
        """Start a new section (``text``: its first paragraph)."""
        sec = Section(str(title))
        if text:
            sec.paragraph(text)
        self.sections.append(sec)
        return sec

    def to_html(self) -> str:
        """The whole report as one HTML document."""
        toc = "".join(f'<li><a href="#s{i}">{_esc(s.title)}</a></li>' for i, s in enumerate(self.sections))
        parts = [
            "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{_esc(self.title)}</title><style>{_CSS}</style></head><body>",
            f"<h1>{_esc(self.title)}</h1>",
        ]
        if self.intro:
            parts.append(f"<p>{_esc(self.intro)}</p>")
        if len(self.sections) > 1:
            parts.append(f"<nav><ol>{toc}</ol></nav>")
        for i, s in enumerate(self.sections):
            parts.append(f'<section id="s{i}"><h2>{_esc(s.title)}</h2>')
            parts.extend(s.blocks)
            parts.append("</section>")
        prov = dict(self.provenance)
        # SOURCE_DATE_EPOCH when set: the same report gives the same bytes
        prov.setdefault("report written (UTC)", utc_timestamp("%Y-%m-%d %H:%M:%S"))
        rows = "".join(f"<tr><th>{_esc(k)}</th><td><code>{_esc(v)}</code></td></tr>" for k, v in prov.items())
        parts.append(f'<section id="provenance"><h2>Provenance</h2><table>{rows}</table></section>')
        parts.append("</body></html>")
        return "\n".join(parts) + "\n"

    def write(self, path: str | Path, *, force: bool = False) -> Path:
        """Write the report atomically; an existing file only with ``force``."""
        return atomic_write_text(path, self.to_html(), force=force)


# ============================================================================ figures
def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_residuals(experiments: Sequence[Any], predictions: Sequence[np.ndarray], *, title: str = "") -> Any:
    """Measured minus predicted ``q`` [rad] over time, one panel per segment, one colour per experiment.

    Parameters
    ----------
    experiments
        :class:`~sysid.identify.experiment.Experiment` objects (their ``t`` [s] and ``q`` ``(N, n)`` [rad]).
    predictions
        Simulated ``q`` ``(N, n)`` per experiment.
    """
    exps, preds = list(experiments), [np.asarray(p) for p in predictions]
    if not exps or len(exps) != len(preds):
        raise ParameterError("experiments and predictions: expected the same non-zero number of each")
    n = exps[0].q.shape[1]
    fig = _figure(8.0, 1.3 * n + 0.8)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        for k, (e, p) in enumerate(zip(exps, preds)):
            ax.plot(e.t, 1e3 * (e.q[:, i] - p[:, i]), lw=0.8, color=f"C{k % 10}",
                    label=(e.name or f"experiment {k}") if i == 0 else None)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"q[{i}] res. [mrad]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(fontsize="x-small", ncol=4, loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def plot_tracking(runs: Sequence[Any], *, segment: int = 0, title: str = "") -> Any:
    """Closed-loop tracking of eq. (15): one segment's ``q`` against ``qr`` and the error norm, per ``I_q``.

    Parameters
    ----------
    runs
        :class:`~sysid.control.closed_loop.TrackingRun` objects.
    segment
        0-based segment drawn in the upper panel.
    """
    runs = list(runs)
    if not runs:
        raise ParameterError("runs: expected at least one tracking run")
    fig = _figure(8.0, 5.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    r0 = runs[0]
    ax1.plot(r0.result.t, r0.reference[:, segment], "k--", lw=1.2, label="reference eq. (15)")
    for k, r in enumerate(runs):
        res = r.result
        ax1.plot(res.t, res.q[:, segment], color=f"C{k}", lw=1.0, label=f"I_q = {r.integral_gain:g}")
        err = np.linalg.norm(r.reference - res.q, axis=1)
        ax2.plot(res.t, err, color=f"C{k}", lw=1.0,
                 label=f"I_q = {r.integral_gain:g}: L2 {r.l2_error_rad:.4f} rad")
    ax1.set_ylabel(f"q[{segment}] [rad]")
    ax1.legend(fontsize="x-small", ncol=2)
    ax1.grid(True, alpha=0.3)
    ax2.set_ylabel("||qr - q||_2 [rad]")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize="x-small")
    ax2.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return fig


def plot_surface(run: Any, *, title: str = "") -> Any:
    """Surface following: the tip's path with the wall and Algorithm 1's points; errors and force over time.

    Parameters
    ----------
    run
        A :class:`~sysid.control.closed_loop.SurfaceRun`.
    """
    res, task = run.result, run.task
    fig = _figure(10.0, 4.2)
    ax1, ax2 = fig.subplots(1, 2)
    tip = res.tip
    nrm = np.asarray(task.normal)
    tan = task.tangent
    xt = np.asarray(task.x_target)
    span = np.linspace(-0.15, 0.15, 2)
    wall = xt[None, :] + span[:, None] * tan[None, :]
    ax1.plot(wall[:, 0], wall[:, 1], "k-", lw=2, label="wall surface")
    ax1.fill([wall[0, 0], wall[1, 0], wall[1, 0] - 0.03 * nrm[0], wall[0, 0] - 0.03 * nrm[0]],
             [wall[0, 1], wall[1, 1], wall[1, 1] - 0.03 * nrm[1], wall[0, 1] - 0.03 * nrm[1]],
             color="0.85", lw=0)
    ax1.plot(tip[:, 0], tip[:, 1], "C0-", lw=1.0, label="tip path")
    ax1.plot(*task.x_inside, "rx", ms=9, label="x0 (approach)")
    xd = xt - nrm * task.delta
    ax1.plot(*xd, "r+", ms=11, label="x_t - delta n (slide)")
    ax1.plot(*xt, "go", ms=6, label="x_t (target)")
    ax1.plot(*tip[0], "ks", ms=4, label="start")
    ax1.set_aspect("equal")
    ax1.set_xlabel("x [m]")
    ax1.set_ylabel("y [m]")
    ax1.legend(fontsize="x-small")
    ax1.grid(True, alpha=0.3)
    along = 1e3 * task.along_surface_error(tip)
    depth = 1e3 * task.penetration(tip)
    ax2.plot(res.t, along, "C0", lw=1.0, label="error along the surface [mm]")
    ax2.plot(res.t, depth, "C1", lw=1.0, label="depth behind the surface [mm]")
    after = res.t >= (run.contact_time_s if run.contact_time_s is not None else 0.0) + 0.5
    if np.any(after):  # scale to the sliding phase; the approach from far away would flatten it
        lo = float(min(along[after].min(), depth[after].min(), -task.epsilon * 1e3))
        hi = float(max(along[after].max(), depth[after].max(), task.epsilon * 1e3))
        pad = 0.2 * (hi - lo)
        ax2.set_ylim(lo - pad, hi + pad)
    ax2.axhspan(-1e3 * task.epsilon, 1e3 * task.epsilon, color="C0", alpha=0.08, lw=0)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("[mm] (band: +-epsilon)")
    ax2.grid(True, alpha=0.3)
    if run.contact_time_s is not None:
        ax2.axvline(run.contact_time_s, color="r", lw=0.8, ls="--", label="contact detected")
    ax3 = ax2.twinx()
    ax3.plot(res.t, np.hypot(res.contact_force[:, 0], res.contact_force[:, 1]), "C2", lw=0.8)
    ax3.set_ylabel("|contact force| [N] (green)")
    ax2.legend(fontsize="x-small", loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def plot_observer(t: np.ndarray, tau_hat: np.ndarray, tau_true: np.ndarray | None = None, *,
                  thresholds: Any = None, events: Sequence[Any] = (), true_events: Sequence[Mapping[str, Any]] = (),
                  title: str = "") -> Any:
    """Observer residual per segment with the thresholds, detected events (shaded) and true contacts.

    Parameters
    ----------
    t : (N,) [s]
    tau_hat : (N, n) [N m]
        Estimated external torque.
    tau_true : (N, n) [N m], optional
        The true external torque (simulated data).
    thresholds
        :class:`~sensing.contact.detect.Thresholds` (``offset``, ``values``), drawn as bands.
    events
        Detected :class:`~sensing.contact.detect.ContactEvent` objects (``start_s``, ``end_s``).
    true_events
        True contacts as mappings with ``start_s``, ``end_s`` (and ``kind``), drawn as bars on top.
    """
    t = np.asarray(t, dtype=np.float64)
    tau_hat = np.asarray(tau_hat, dtype=np.float64)
    n = tau_hat.shape[1]
    fig = _figure(9.0, 1.25 * n + 1.2)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        for ev in events:
            ax.axvspan(ev.start_s, ev.end_s, color="C3", alpha=0.15, lw=0)
        if tau_true is not None:
            ax.plot(t, 1e3 * np.asarray(tau_true)[:, i], "k-", lw=1.0, label="true" if i == 0 else None)
        ax.plot(t, 1e3 * tau_hat[:, i], "C0-", lw=0.9, label="observer" if i == 0 else None)
        if thresholds is not None:
            o, h = float(thresholds.offset[i]), float(thresholds.values[i])
            ax.axhline(1e3 * (o + h), color="C3", lw=0.6, ls=":")
            ax.axhline(1e3 * (o - h), color="C3", lw=0.6, ls=":")
        ax.set_ylabel(f"tau[{i}] [mN m]")
        ax.grid(True, alpha=0.3)
    top = axes[0]
    for k, ev in enumerate(true_events):
        top.axvspan(float(ev["start_s"]), float(ev["end_s"]), ymin=0.92, ymax=1.0,
                    color="k" if ev.get("kind") == "wall" else "C2", lw=0,
                    label=("true contact (black: wall, green: pulse)" if k == 0 else None))
    axes[-1].set_xlabel("t [s]")
    top.legend(fontsize="x-small", loc="upper right", ncol=3)
    if title:
        fig.suptitle(title)
    return fig

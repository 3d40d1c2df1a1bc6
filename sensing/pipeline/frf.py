"""The library side of ``softarm frf``: recordings to FRFs, modes, Bode plots and a report.

::

    recordings + manifest ──load_frf_data──► FRFData ──analyse_frf──► FRFAnalysis ──write_frf_outputs──► out/
      (load_experiments: the path of              (u, q per record,    (H1 + coherence,        frf.json, frf.csv,
       softarm fit; q as measured at               uniform clock)       modal fit, the          modes.toml,
       each mocap frame)                                                 model's linearised      report/{report.html,
                                                                         FRF when params given)          bode_u<j>.svg/.png}

The outputs ``q`` are the configurations measured at every mocap frame (the smoothed estimate
only where a frame was dropped): a smoother would filter the response and bias the FRF at the
higher frequencies.  The inputs are the commands as recorded, zero-order held on the mocap clock.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sensing.pipeline.settings import Progress, say
from sysid.errors import DataError, ParameterError
from sysid.identify.frf import (
    FRFEstimate,
    ModalFit,
    estimate_frf,
    fit_modes,
    linearised_frf,
    linearised_modes,
    mode_table,
)
from sysid.model.params import ArmParams

__all__ = ["FRFAnalysis", "FRFData", "analyse_frf", "load_frf_data", "plot_bode", "write_frf_outputs"]

STEP_SIGN_TEXT = "step responses have the wrong sign"
"""Part of the message of ``softarm fit``'s step-sign check (:func:`sensing.mocap.conventions.step_sign_failure`)."""


@dataclass(frozen=True, eq=False)
class FRFData:
    """Uniformly sampled records for the FRF estimate.

    Attributes
    ----------
    records : tuple of (u (N, m) [command unit], q (N, n) [rad])
        One per gap-free experiment of every recording.
    rate_hz : [Hz]
        The common sampling rate (the mocap clock).
    command_hold_s : [s]
        Median interval between command samples (their zero-order hold).
    u0 : (m,) [command unit]
        Mean command over all records (the operating point of the model's linearisation).
    names : tuple of str
        Experiment names.
    inputs : tuple of Path
        Files read.
    command_unit : str
    notes : tuple of str
        Reader remarks and occlusions.
    """

    records: tuple[tuple[np.ndarray, np.ndarray], ...]
    rate_hz: float
    command_hold_s: float
    u0: np.ndarray
    names: tuple[str, ...]
    inputs: tuple[Path, ...] = ()
    command_unit: str = "unit"
    notes: tuple[str, ...] = ()

    @property
    def n_actuators(self) -> int:
        """Number of commands ``m``."""
        return int(self.records[0][0].shape[1])

    @property
    def n_segments(self) -> int:
        """Number of curvatures ``n``."""
        return int(self.records[0][1].shape[1])

    @property
    def duration_s(self) -> float:
        """Total duration of all records [s]."""
        return float(sum(u.shape[0] for u, _ in self.records) / self.rate_hz)


def load_frf_data(recordings: Sequence[str | Path], manifest: Any = None, *, progress: Progress | None = None,
                  **load_options: Any) -> FRFData:
    """Read recordings the way ``softarm fit`` does and keep what the FRF needs.

    Parameters
    ----------
    recordings
        Files (any format ``softarm inspect`` reads) or sessions.
    manifest
        One manifest for all, one per recording, or None (``manifest.toml`` beside each).
    progress
        Called with one line per recording.
    **load_options
        Passed to :func:`sensing.pipeline.load.load_experiments` (``max_bridge_s``,
        ``min_duration_s``, ``straight``, ``q_checks``, ...).

    Returns
    -------
    FRFData

    Raises
    ------
    DataError
        Experiments on different clocks, or not uniformly sampled.
    """
    import warnings

    from sensing.pipeline.load import load_experiments

    extra_notes: list[str] = []
    try:
        data = load_experiments(list(recordings), manifest, progress=progress, **load_options)
    except DataError as err:
        # the step-sign check of softarm fit reads every command change as a step; a chirp or a
        # multisine changes at every sample and its response lags, so the check does not apply here
        # (a flipped sign shows as 180 degrees of phase against the model; f and zeta do not change)
        if STEP_SIGN_TEXT not in str(err) or load_options.get("q_checks") not in (None, "error"):
            raise
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=f".*{STEP_SIGN_TEXT}")
            data = load_experiments(list(recordings), manifest, progress=progress,
                                    **{**load_options, "q_checks": "warn"})
        extra_notes.append("the step-sign check (for step records) was skipped: it does not apply to a chirp or "
                           "multisine; the mocap self-checks only warned")
    exps = data.with_measured_q()
    records, rates, holds, names = [], [], [], []
    for e, cmd in zip(exps, data.commands):
        dt = np.diff(e.t)
        h = float(np.median(dt))
        if h <= 0 or float(np.max(np.abs(dt - h))) > 1e-3 * h:
            raise DataError(f"{e.name}: samples are not evenly spaced (median {h:.6g} s); the FRF needs one clock")
        rates.append(1.0 / h)
        records.append((np.asarray(e.u, dtype=np.float64), np.asarray(e.q, dtype=np.float64)))
        if cmd is not None and cmd[0].size > 1:
            holds.append(float(np.median(np.diff(cmd[0]))))
        names.append(e.name)
    rate = float(np.median(rates))
    if max(abs(r - rate) for r in rates) > 1e-6 * rate:
        raise DataError(f"the records are sampled at different rates ({sorted(set(np.round(rates, 6)))} Hz); "
                        "give recordings of one mocap rate")
    u_all = np.concatenate([u for u, _ in records])
    return FRFData(records=tuple(records), rate_hz=rate, command_hold_s=float(np.median(holds)) if holds else 0.0,
                   u0=u_all.mean(axis=0), names=tuple(names), inputs=tuple(data.inputs),
                   command_unit=data.command_unit,
                   notes=tuple(data.notes) + tuple(data.occlusion_lines()) + tuple(extra_notes))


@dataclass(frozen=True, eq=False)
class FRFAnalysis:
    """What ``softarm frf`` computes.

    Attributes
    ----------
    estimate : FRFEstimate
        From every command to every ``q``.
    modal : ModalFit
        The resonances with intervals.
    params : ArmParams or None
        The time-domain model overlaid.
    model_H : (F, n, m) complex or None
        Its linearised FRF at the estimate's frequencies (zero-order hold of the commands included).
    model_modes : list of dict or None
        Its modes (:func:`sysid.identify.frf.linearised_modes`).
    settings : dict
        The options used.
    """

    estimate: FRFEstimate
    modal: ModalFit
    params: ArmParams | None = None
    model_H: np.ndarray | None = None
    model_modes: list[dict[str, float]] | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)


def analyse_frf(data: FRFData, *, block_s: float | None = None, window: str = "hann", overlap: float | None = None,
                skip_s: float = 0.0, f_min_hz: float = 0.0, f_max_hz: float | None = None, n_modes: int = 1,
                bands_hz: Sequence[tuple[float, float]] | None = None, params: ArmParams | None = None,
                progress: Progress | None = None) -> FRFAnalysis:
    """FRF estimate, modal fit and (with ``params``) the model's linearised FRF.

    Parameters
    ----------
    data
        From :func:`load_frf_data`.
    block_s, window, overlap, skip_s, f_min_hz, f_max_hz
        See :func:`sysid.identify.frf.estimate_frf`.
    n_modes, bands_hz
        See :func:`sysid.identify.frf.fit_modes`.
    params
        A time-domain model (e.g. ``softarm fit``'s params.toml) to overlay; its segments and
        actuators must match the recordings'.
    progress
        Called with progress lines.

    Returns
    -------
    FRFAnalysis
    """
    m, n = data.n_actuators, data.n_segments
    if params is not None and (params.n_segments != n or params.n_actuators != m):
        raise ParameterError(f"params: {params.n_segments} segments / {params.n_actuators} actuators, but the "
                             f"recordings have {n} / {m}; give the params.toml of this arm")
    est = estimate_frf(list(data.records), data.rate_hz, block_s=block_s, window=window, overlap=overlap,  # type: ignore[arg-type]
                       skip_s=skip_s, f_min_hz=f_min_hz, f_max_hz=f_max_hz,
                       input_names=[f"u{j}" for j in range(m)], output_names=[f"q{i}" for i in range(n)])
    say(progress, f"FRF: {est.n_blocks} block(s) of {est.block_s:.4g} s ({est.window} window), "
                  f"{est.f_hz.size} frequencies, {int(np.isfinite(est.H[:, 0, :]).sum())} input lines")
    modal = fit_modes(est, n_modes=n_modes, bands_hz=bands_hz)
    for k, md in enumerate(modal.modes):
        say(progress, f"mode {k + 1}: f = {md.f_hz:.5g} Hz ({md.f_interval_hz[0]:.5g}..{md.f_interval_hz[1]:.5g}), "
                      f"zeta = {md.zeta:.4g} ({md.zeta_interval[0]:.4g}..{md.zeta_interval[1]:.4g})")
    model_h = model_modes = None
    if params is not None:
        model_h = linearised_frf(params, est.f_hz, data.u0, hold_s=data.command_hold_s)
        model_modes = linearised_modes(params, data.u0)
    settings = {"block_s": est.block_s, "window": est.window, "overlap": est.overlap, "skip_s": float(skip_s),
                "f_min_hz": float(f_min_hz), "f_max_hz": f_max_hz, "n_modes": int(n_modes),
                "bands_hz": [list(b) for b in bands_hz] if bands_hz is not None else None,
                "rate_hz": data.rate_hz, "command_hold_s": data.command_hold_s, "u0": data.u0.tolist()}
    return FRFAnalysis(est, modal, params, model_h, model_modes, settings)


# ============================================================================ figures
def plot_bode(analysis: FRFAnalysis, input_index: int) -> Any:
    """Bode plot (magnitude, phase, coherence) from one command to every ``q``, with the model's FRF dashed.

    Parameters
    ----------
    analysis
        The analysis.
    input_index
        0-based actuator.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    est = analysis.estimate
    j = int(input_index)
    fig = Figure(figsize=(8.0, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_m, ax_p, ax_c = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.2]})
    ok = np.isfinite(est.H[:, 0, j])
    f = est.f_hz[ok]
    # the model over the excited band only (a little beyond): far outside it the plot says nothing
    span = (est.f_hz >= 0.8 * f.min()) & (est.f_hz <= 1.25 * f.max()) if f.size else np.zeros(est.f_hz.size, bool)
    for i in range(est.n_outputs):
        h = est.H[ok, i, j]
        col = f"C{i % 10}"
        ax_m.loglog(f, np.abs(h), ".-", ms=3, lw=0.8, color=col, label=f"q{i}")
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(h))), ".-", ms=3, lw=0.8, color=col)
        ax_c.semilogx(f, est.coherence[ok, i, j], ".-", ms=3, lw=0.8, color=col)
        if analysis.model_H is not None:
            hm = analysis.model_H[span, i, j]
            ax_m.loglog(est.f_hz[span], np.abs(hm), "--", lw=1.0, color=col)
            ax_p.semilogx(est.f_hz[span], np.degrees(np.unwrap(np.angle(hm))), "--", lw=1.0, color=col)
    for md in analysis.modal.modes:
        for ax in (ax_m, ax_p, ax_c):
            ax.axvline(md.f_hz, color="0.3", lw=0.7, ls=":")
    ax_m.set_ylabel("|H| [rad per command unit]")
    ax_p.set_ylabel("phase [deg]")
    ax_c.set_ylabel("coherence")
    ax_c.set_ylim(0.0, 1.05)
    if f.size:
        ax_c.set_xlim(0.8 * f.min(), 1.25 * f.max())
    ax_c.set_xlabel("f [Hz]")
    for ax in (ax_m, ax_p, ax_c):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize="x-small", ncol=min(est.n_outputs, 6), loc="lower left")
    title = f"from command u{j}: estimate (dots)"
    if analysis.model_H is not None:
        title += ", linearised model (dashed)"
    ax_m.set_title(title + "; dotted: fitted modes", fontsize="small")
    return fig


# ============================================================================ outputs
def _csv_text(analysis: FRFAnalysis) -> str:
    est = analysis.estimate
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["f_hz", "input", "output", "re", "im", "magnitude", "phase_deg", "std", "coherence",
                "multiple_coherence", "model_re", "model_im"])
    for k, f in enumerate(est.f_hz):
        for j in range(est.n_inputs):
            if not np.isfinite(est.H[k, 0, j]):
                continue
            for i in range(est.n_outputs):
                h = est.H[k, i, j]
                mh = analysis.model_H[k, i, j] if analysis.model_H is not None else None
                w.writerow([repr(float(f)), est.input_names[j], est.output_names[i], repr(float(h.real)),
                            repr(float(h.imag)), repr(float(abs(h))), repr(float(np.degrees(np.angle(h)))),
                            _num(math.sqrt(est.variance[k, i, j])), _num(est.coherence[k, i, j]),
                            _num(est.multiple_coherence[k, i]),
                            "" if mh is None else repr(float(mh.real)), "" if mh is None else repr(float(mh.imag))])
    return buf.getvalue()


def _num(x: float) -> str:
    return repr(float(x)) if math.isfinite(float(x)) else ""


def _modes_doc(analysis: FRFAnalysis, data: FRFData, extra: Mapping[str, Any]) -> dict[str, Any]:
    import sysid
    from sysid.fileio import sha256_file
    from sysid.identify.results import toml_safe

    doc: dict[str, Any] = {"format": "softarm.modes", "format_version": 1,
                           "note": "natural frequency f_hz = |pole| / (2 pi), damping ratio zeta = -Re(pole) / |pole|; "
                                   f"intervals at {100 * analysis.modal.level:.0f} %, from the FRF variance the "
                                   "coherence implies (widened by the reduced chi-square where above 1)",
                           "mode": {str(k + 1): md.to_dict() for k, md in enumerate(analysis.modal.modes)}}
    if analysis.model_modes is not None:
        doc["model_mode"] = {str(k + 1): md for k, md in enumerate(analysis.model_modes)}
        doc["model_name"] = analysis.params.name if analysis.params is not None else ""
    if analysis.modal.notes:
        doc["notes"] = list(analysis.modal.notes)
    doc["settings"] = dict(analysis.settings)
    doc["provenance"] = {"softarm_version": sysid.__version__, "inputs": [str(p) for p in data.inputs],
                         "sha256": [sha256_file(p) if p.is_file() else "" for p in data.inputs], **dict(extra)}
    return toml_safe(doc)


def write_frf_outputs(out_dir: str | Path, analysis: FRFAnalysis, data: FRFData, *, force: bool = False,
                      figures: bool = True, extra: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write ``frf.json``, ``frf.csv``, ``modes.toml`` and ``report/`` (HTML, Bode SVG and PNG per command).

    The folder is built in a temporary sibling and moved into place when complete
    (:func:`sysid.fileio.atomic_dir`); an existing one is replaced only with ``force``.

    Returns
    -------
    dict
        Final paths: ``frf_json``, ``frf_csv``, ``modes``, ``report``.
    """
    from sensing.pipeline.report import Report, figure_png
    from sysid.fileio import atomic_dir
    from sysid.identify.plots import save_figure
    from sysid.model.params import dumps_toml

    out = Path(out_dir)
    est = analysis.estimate
    doc = _modes_doc(analysis, data, extra or {})
    frf_doc = est.to_dict()
    if analysis.model_H is not None:
        frf_doc["model_H_re"] = analysis.model_H.real.tolist()
        frf_doc["model_H_im"] = analysis.model_H.imag.tolist()
    with atomic_dir(out, force=force) as tmp:
        (tmp / "frf.json").write_text(json.dumps(frf_doc, allow_nan=False) + "\n", encoding="utf-8")
        (tmp / "frf.csv").write_text(_csv_text(analysis), encoding="utf-8")
        (tmp / "modes.toml").write_text(dumps_toml(doc), encoding="utf-8")
        rep_dir = tmp / "report"
        rep_dir.mkdir()
        rep = Report("Frequency responses and modes",
                     f"H1 estimates (Welch averaging, {est.window} window, blocks of {est.block_s:.4g} s, "
                     f"{est.n_blocks} block(s), {est.n_effective:.3g} effective) from each command to each measured "
                     f"curvature q, over {data.duration_s:.1f} s in {len(data.records)} record(s) at "
                     f"{data.rate_hz:.4g} Hz.  Natural frequencies and damping ratios from a shared-pole fit of all "
                     "FRFs around each resonance.",
                     provenance={"inputs": ", ".join(str(p) for p in data.inputs),
                                 **{k: str(v) for k, v in (extra or {}).items()}})
        header = ["mode", "f [Hz]", f"{100 * analysis.modal.level:.0f} % interval", "zeta",
                  f"{100 * analysis.modal.level:.0f} % interval", "reduced chi2"]
        if analysis.model_modes is not None:
            header += ["model f [Hz]", "model zeta"]
        sec = rep.section("Modes", "Estimated from the FRFs (in-sample: the records that gave the FRFs).")
        sec.table(header, mode_table(analysis.modal, analysis.model_modes),
                  caption="f: undamped natural frequency |pole|/(2 pi); zeta: -Re(pole)/|pole|.  Intervals from the "
                          "FRF variance that the coherence implies.  Model columns: the nearest mode of the "
                          "linearised time-domain model.")
        for note in analysis.modal.notes:
            sec.status(note, "note")
        if analysis.model_modes is not None:
            rep.section("Model modes", f"All oscillatory modes of the linearised model "
                                       f"({analysis.params.name if analysis.params is not None else ''}) about "
                                       "its equilibrium under the mean command.").table(
                ["mode", "f [Hz]", "zeta", "damped f [Hz]"],
                [[k + 1, f"{md['f_hz']:.5g}", f"{md['zeta']:.4g}", f"{md['damped_f_hz']:.5g}"]
                 for k, md in enumerate(analysis.model_modes)])
        coh = rep.section("Coherence", "Median ordinary coherence of each command with each q over the "
                                       "frequencies where the command is excited (1: the q follows the command "
                                       "linearly, without noise).")
        coh.table(["command"] + list(est.output_names),
                  [[est.input_names[j]] + [f"{np.nanmedian(est.coherence[:, i, j]):.3f}" for i in range(est.n_outputs)]
                   for j in range(est.n_inputs)])
        if figures:
            bode = rep.section("Bode plots")
            for j in range(est.n_inputs):
                fig = plot_bode(analysis, j)
                save_figure(fig, rep_dir / f"bode_u{j}.svg")
                png = figure_png(fig)
                (rep_dir / f"bode_u{j}.png").write_bytes(png)
                bode.figure(png, f"Command u{j} to every q: magnitude, phase and coherence"
                                 + ("; dashed: the linearised model" if analysis.model_H is not None else ""))
        if data.notes:
            rep.section("Notes").items(list(data.notes))
        (rep_dir / "report.html").write_text(rep.to_html(), encoding="utf-8")
    return {"frf_json": out / "frf.json", "frf_csv": out / "frf.csv", "modes": out / "modes.toml",
            "report": out / "report"}

"""What ``softarm fit`` and ``softarm validate`` write for a spatial arm: params.toml, report, figures.

:func:`write_spatial_fit_outputs` builds ``DIR`` atomically (a temporary sibling moved into place;
an existing ``DIR`` only with ``force``):

``params.toml``
    A :class:`~sysid.model.spatial_params.SpatialArmParams` file (``[arm] model = "spatial"``,
    readable by ``SpatialArmParams.load``) followed by ``[provenance]`` (version, time, method, the
    inputs and their SHA-256), ``[settings]``, ``[metrics]`` (``in_sample_*`` and ``held_out_*``
    fit % and RMSE per coordinate, and ``[metrics.holdout]``, what was held out),
    ``[intervals.<family>]`` (``estimate``, ``low``, ``high`` at ``level``, ``unit``, ``names``)
    and ``[diagnostics]`` (``model_mismatch``, its reasons, ``intervals_reliable``).
``report/``
    ``summary.md``, ``report.html`` (self-contained), ``metrics.json``, ``timings.json`` (the only
    file with wall times) and the figures: ``q_<record>.png`` (measured, smoothed and simulated
    ``q`` over time, the held-out stretch shaded and labelled) and ``measured_vs_simulated.png``
    (simulated against smoothed ``q``, held-out and in-sample samples in their own colours).

:func:`write_spatial_validation_outputs` writes ``validation.json``, ``summary.md``,
``report.html`` and the same figures for ``softarm validate``, every figure labelled with the
validation's basis (held-out or in-sample).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sensing.pipeline.load import ExperimentSet
from sensing.pipeline.outputs import fmt_number, jsonable, md_table
from sensing.pipeline.spatial_fit import RecordTrace, SpatialFit, SpatialScore, coordinate_names

__all__ = ["SpatialOutputs", "write_spatial_fit_outputs", "write_spatial_validation_outputs", "plot_record",
           "plot_measured_vs_simulated", "interval_tables"]

_FAMILY_UNITS = {"bending_stiffness": "N m/rad", "elongation_stiffness": "N/m", "bending_damping": "N m s/rad",
                 "elongation_damping": "N s/m", "gamma": "s", "gamma_segment": "s", "dead_time": "s"}
_HELD_COLOUR, _IN_COLOUR = "C3", "C0"


@dataclass(frozen=True)
class SpatialOutputs:
    """Where the writers put things: the folder, ``params.toml`` (fit only), the report folder, every file."""

    folder: Path
    params: Path | None
    report: Path
    files: Mapping[str, Path]


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(jsonable(obj), indent=2, sort_keys=True) + "\n", encoding="utf-8")


def interval_tables(result: Any) -> dict[str, dict[str, Any]]:
    """``[intervals.<family>]`` of params.toml: the fitted entries grouped by family (``gain``, ...).

    Each table holds ``names`` (the entries, e.g. ``gain[2]``), ``estimate``, ``low``, ``high``,
    ``unit`` and ``level``.
    """
    act_unit = {"chamber": "Pa", "segment_torque": "N m", "tendon": "N"}[result.params.actuation.kind]
    level = float(result.settings.level) if result.settings is not None else 0.95
    out: dict[str, dict[str, Any]] = {}
    for name, est, (lo, hi) in zip(result.free, result.estimate, result.interval95):
        fam = name.split("[")[0]
        t = out.setdefault(fam, {"names": [], "estimate": [], "low": [], "high": [], "level": level,
                                 "unit": _FAMILY_UNITS.get(fam, f"{act_unit}/{result.params.actuation.command_unit}")})
        t["names"].append(name)
        t["estimate"].append(float(est))
        t["low"].append(float(lo))
        t["high"].append(float(hi))
    return out


def _score_metrics(prefix: str, s: SpatialScore | None) -> dict[str, Any]:
    if s is None:
        return {}
    out = {f"{prefix}_fit_percent": s.fit_percent.tolist(),
           f"{prefix}_fit_percent_vs_measured_q": s.fit_percent_vs_measured_q.tolist(),
           f"{prefix}_rmse_m": s.rmse_m.tolist(), f"{prefix}_rmse_vs_measured_m": s.rmse_vs_measured_m.tolist(),
           f"{prefix}_samples": s.n_samples}
    if s.noise_ceiling_fit_percent is not None:
        out[f"{prefix}_noise_ceiling_fit_percent"] = s.noise_ceiling_fit_percent.tolist()
    return out


# ============================================================================ figures
def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))  # fixed margins: a constrained layout costs about 1.5x the drawing
    FigureCanvasAgg(fig)
    return fig


def plot_record(tr: RecordTrace, *, held_label: str = "held-out", in_label: str = "in-sample",
                title: str = "") -> Any:
    """``q`` of one record over time: measured (dots), smoothed and simulated, one panel per coordinate [mm].

    The samples where ``tr.held_out`` is true are shaded and named ``held_label`` in the legend,
    the others ``in_label``; the title says how much of the record each covers.
    """
    nq = tr.q_sim.shape[1]
    names = coordinate_names(nq // 3)
    fig = _figure(9.0, 1.15 * nq + 1.0)
    axes = fig.subplots(nq, 1, sharex=True, squeeze=False)[:, 0]
    held = np.asarray(tr.held_out, bool)
    spans = []
    if held.any():
        d = np.diff(np.r_[0, held.astype(np.int8), 0])
        spans = [(tr.t[a], tr.t[b - 1]) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]
    for i, ax in enumerate(axes):
        for k, (a, b) in enumerate(spans):
            ax.axvspan(a, b, color=_HELD_COLOUR, alpha=0.08, lw=0, label=f"{held_label} part" if i == 0 and k == 0 else None)
        ax.plot(tr.t, 1e3 * tr.q_measured[:, i], ".", ms=1.5, color="0.6", label="measured" if i == 0 else None)
        ax.plot(tr.t, 1e3 * tr.q_smoothed[:, i], lw=0.8, color="k", label="smoothed" if i == 0 else None)
        for part, colour, label in ((~held, _IN_COLOUR, in_label), (held, _HELD_COLOUR, held_label)):
            if part.any():  # a part with no sample gets no line and no legend entry
                ax.plot(tr.t, 1e3 * np.where(part, tr.q_sim[:, i], np.nan), lw=1.1, color=colour,
                        label=f"simulated ({label})" if i == 0 else None)
        ax.set_ylabel(f"{names[i]} [mm]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(fontsize="x-small", ncol=5, loc="upper right")
    share = ", ".join(f"{100 * f:.0f} % {lab}" for f, lab in ((held.mean(), held_label), (1 - held.mean(), in_label))
                      if f > 0)
    fig.suptitle(f"{title or tr.name}: {share}")
    fig.subplots_adjust(left=0.09, right=0.98, top=1 - 0.5 / fig.get_figheight(), bottom=0.45 / fig.get_figheight(),
                        hspace=0.12)
    return fig


def plot_measured_vs_simulated(traces: Sequence[RecordTrace], *, held_label: str = "held-out",
                               in_label: str = "in-sample") -> Any:
    """Simulated against smoothed ``q`` [mm], one panel per coordinate, held-out and in-sample apart."""
    nq = traces[0].q_sim.shape[1]
    names = coordinate_names(nq // 3)
    cols = 3
    rows = int(math.ceil(nq / cols))
    fig = _figure(9.0, 2.8 * rows)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for i in range(nq):
        ax = axes[i]
        lo, hi = np.inf, -np.inf
        for which, colour, label in ((False, _IN_COLOUR, in_label), (True, _HELD_COLOUR, held_label)):
            ys = [tr.q_smoothed[tr.held_out == which, i] for tr in traces]
            hs = [tr.q_sim[tr.held_out == which, i] for tr in traces]
            y, h = 1e3 * np.concatenate(ys), 1e3 * np.concatenate(hs)
            if y.size == 0:
                continue
            ax.plot(y, h, ".", ms=1.5, color=colour, alpha=0.6, label=label if i == 0 else None)
            lo, hi = min(lo, y.min(), h.min()), max(hi, y.max(), h.max())
        if math.isfinite(lo):
            ax.plot([lo, hi], [lo, hi], color="k", lw=0.6)
        ax.set_title(names[i], fontsize="small")
        ax.set_xlabel("smoothed [mm]", fontsize="x-small")
        ax.set_ylabel("simulated [mm]", fontsize="x-small")
        ax.grid(True, alpha=0.3)
    for ax in axes[nq:]:
        ax.set_visible(False)
    axes[0].legend(fontsize="x-small", markerscale=4)
    fig.suptitle(f"simulated versus smoothed q ({held_label} and {in_label} samples)")
    fig.subplots_adjust(left=0.08, right=0.98, top=0.9, bottom=0.1, hspace=0.45, wspace=0.35)
    return fig


def _figures(tmp: Path, rel: str, traces: Sequence[RecordTrace], held_label: str, in_label: str,
             notes: Mapping[str, str]) -> list[tuple[str, Any, str]]:
    """Draw the figures and save them under ``tmp/rel`` as PNG; ``(file, PNG bytes, caption)`` for the HTML report."""
    from sensing.pipeline.report import figure_png
    from sysid.fileio import atomic_write_bytes

    out = []
    for tr in traces:
        fig = plot_record(tr, held_label=held_label, in_label=in_label, title=f"{tr.name} {notes.get(tr.name, '')}")
        out.append((f"q_{tr.name.replace('#', '_')}.png", figure_png(fig, dpi=90),
                    f"{tr.name}: measured, smoothed and simulated q; shaded: {held_label}"))
    fig = plot_measured_vs_simulated(traces, held_label=held_label, in_label=in_label)
    out.append(("measured_vs_simulated.png", figure_png(fig, dpi=90),
                f"simulated against smoothed q: {held_label} (red) and {in_label} (blue) samples"))
    for name, png, _ in out:  # drawn once: the same bytes go to the file and into the HTML report
        atomic_write_bytes(tmp / rel / name, png)
    return out


def _score_rows(names: Sequence[str], s: SpatialScore) -> list[list[str]]:
    ceil = s.noise_ceiling_fit_percent
    return [[n, fmt_number(s.fit_percent[i], 4), fmt_number(1e3 * s.rmse_m[i], 3), fmt_number(s.fit_percent_vs_measured_q[i], 4),
             fmt_number(ceil[i], 4) if ceil is not None else "-"] for i, n in enumerate(names)]


_SCORE_HEADER = ["coordinate", "fit [%] (vs smoothed q)", "RMSE [mm]", "fit [%] vs measured q",
                 "noise ceiling vs measured [%]"]


def _inputs(data: ExperimentSet) -> tuple[list[str], list[str]]:
    from sysid.fileio import sha256_file

    files = [str(p) for p in data.inputs]
    return files, [sha256_file(p) for p in data.inputs]


# ============================================================================ fit
def write_spatial_fit_outputs(out_dir: str | Path, fit: SpatialFit, data: ExperimentSet, *, force: bool = False,
                              figures: bool = True, extra_settings: Mapping[str, Any] | None = None) -> SpatialOutputs:
    """Write a spatial fit into a new folder, atomically (see the module notes).

    Parameters
    ----------
    out_dir
        Folder to create.
    fit
        From :func:`sensing.pipeline.spatial_fit.fit_spatial`.
    data
        The records it was given (inputs and their checksums, the loading settings).
    force
        Replace an existing folder (only once the new one is complete).
    figures
        Draw the figures.
    extra_settings
        More settings to record (the command line).

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and ``force`` is false.
    """
    import tomllib

    import sysid
    from sensing.pipeline.report import Report
    from sysid.fileio import atomic_dir, utc_timestamp
    from sysid.identify.results import toml_safe

    out = Path(out_dir)
    res = fit.result
    files_in, sums = _inputs(data)
    names = coordinate_names(fit.params.n_segments)
    hold = fit.plan.to_dict()
    if fit.held_out is not None:
        hold["per_record"] = fit.held_out.per_record
    s = res.settings
    settings = {"fit": {"gamma_grid_s": list(s.gamma_grid), "gamma_mode": s.gamma_mode,
                        "dead_time_grid_s": list(s.dead_time_grid), "rtol": s.rtol, "max_nfev": s.max_nfev,
                        "n_bootstrap": s.n_bootstrap, "q_source": "measured"},
                "estimation": dict(data.settings), "prior": fit.prior.to_toml_dict()["arm"],
                **dict(extra_settings or {})}
    metrics = {"coordinates": names, "fit_percent_basis": "against the RTS-smoothed q; *_vs_measured_q against "
               "the q measured at each frame", **_score_metrics("in_sample", fit.in_sample),
               **_score_metrics("held_out", fit.held_out),
               "identifier_in_sample_fit_percent_vs_measured_q": np.asarray(res.fit_percent).tolist(),
               "holdout": hold}
    diagnostics = {"model_mismatch": fit.model_mismatch, "model_mismatch_reasons": list(fit.mismatch_reasons),
                   "intervals_reliable": not fit.model_mismatch, "identification": res.diagnostics,
                   "grid": res.grid, **({"held_out": fit.held_out_check} if fit.held_out_check else {})}
    extra = {"provenance": {"softarm_version": sysid.__version__, "created_utc": utc_timestamp(),
                            "method": "spatial: filtered equation-error grid + output-error refinement "
                                      "(sysid.identify.spatial_fit.identify_spatial_arm)",
                            "input_files": files_in, "input_sha256": sums},
             "settings": toml_safe(settings), "metrics": toml_safe(metrics),
             "intervals": toml_safe(interval_tables(res)), "diagnostics": toml_safe(diagnostics)}
    text = fit.params.to_toml(extra=extra)
    tomllib.loads(text)  # valid TOML before touching the disk
    with atomic_dir(out, force=force) as tmp:
        (tmp / "params.toml").write_text(text, encoding="utf-8")
        rep = tmp / "report"
        rep.mkdir()
        files = {"params.toml": out / "params.toml"}
        notes = {fit.plan.names[i]: "(held out whole)" for i in fit.plan.whole}
        notes.update({fit.plan.names[i]: f"(held out after {sp:.2f} s)" for i, sp in enumerate(fit.plan.split_s)
                      if sp is not None})
        drawn = _figures(tmp, "report", fit.traces, "held-out", "in-sample", notes) if figures else []
        files.update({f: out / "report" / f for f, _, _ in drawn})
        summary = {"params": fit.params.to_toml_dict(), "metrics": metrics, "diagnostics": diagnostics,
                   "intervals": interval_tables(res), "settings": settings,
                   "inputs": [{"file": f, "sha256": h} for f, h in zip(files_in, sums)],
                   "notes": list(data.notes), "occlusions": [dict(o) for o in data.occlusions]}
        _write_json(rep / "metrics.json", summary)
        _write_json(rep / "timings.json", {"note": "wall-clock durations of this run [s]; they differ from run to "
                                                   "run, unlike the other files", "fit_s": fit.seconds,
                                           "grid_s": res.grid.get("seconds")})
        rows = [[nm, fmt_number(v, 5), f"[{fmt_number(lo, 5)}, {fmt_number(hi, 5)}]"]
                for nm, v, (lo, hi) in zip(res.free, res.estimate, res.interval95)]
        held_text = fit.plan.note
        lines = [f"# softarm fit: spatial arm ({sysid.__version__})", "",
                 f"{fit.params.n_segments} segments, {fit.params.n_actuators} chambers; {len(data)} record(s).", "",
                 "## Identified parameters (95 % intervals)", "", md_table(["entry", "value", "interval"], rows), "",
                 ("**Model mismatch**: the intervals are not to be trusted: " + "; ".join(fit.mismatch_reasons))
                 if fit.model_mismatch else "No model mismatch found.", "",
                 "## Held-out: simulated versus measured q on data the fit did not see", "", held_text, ""]
        if fit.held_out is not None:
            lines += [md_table(["held-out " + h for h in _SCORE_HEADER], _score_rows(names, fit.held_out)), ""]
        lines += ["## In-sample: simulated versus measured q on the data the fit saw", "",
                  md_table(["in-sample " + h for h in _SCORE_HEADER], _score_rows(names, fit.in_sample)), ""]
        lines += ["Figures: " + ", ".join(f"`{f}`" for f, _, _ in drawn), ""] if drawn else []
        (rep / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        report = Report("softarm fit: spatial arm", f"{fit.params.n_segments} segments, {fit.params.n_actuators} "
                        f"chambers, {len(data)} record(s). {held_text}.",
                        provenance={"softarm": sysid.__version__, **{f"input {f}": h for f, h in zip(files_in, sums)}})
        sec = report.section("Identified parameters")
        sec.table(["entry", "value", "95 % interval"], rows)
        sec.status("; ".join(fit.mismatch_reasons) if fit.model_mismatch else "no model mismatch found",
                   "note" if fit.model_mismatch else "ok")
        if fit.held_out is not None:
            report.section("Held-out fit", held_text).table(_SCORE_HEADER, _score_rows(names, fit.held_out),
                                                            "held-out samples only")
        report.section("In-sample fit").table(_SCORE_HEADER, _score_rows(names, fit.in_sample),
                                              "in-sample samples only (optimistic)")
        if drawn:
            fsec = report.section("Figures", "Shaded and red: held-out; blue: in-sample.")
            for _, fig, cap in drawn:
                fsec.figure(fig, cap)
        report.write(rep / "report.html")
        files.update({k: out / "report" / k for k in ("summary.md", "report.html", "metrics.json", "timings.json")})
    return SpatialOutputs(folder=out, params=out / "params.toml", report=out / "report", files=files)


# ============================================================================ validation
def write_spatial_validation_outputs(folder: str | Path, score: SpatialScore, traces: Sequence[RecordTrace],
                                     data: ExperimentSet, *, params_path: Path, basis: str, force: bool = False,
                                     figures: bool = True, extra: Mapping[str, Any] | None = None) -> SpatialOutputs:
    """Write a spatial validation into a new folder, atomically: ``validation.json``, ``summary.md``,
    ``report.html`` and the figures (labelled with ``basis``)."""
    import sysid
    from sensing.pipeline.report import Report
    from sysid.fileio import atomic_dir, sha256_file

    out = Path(folder)
    files_in, sums = _inputs(data)
    names = coordinate_names(traces[0].q_sim.shape[1] // 3)
    with atomic_dir(out, force=force) as tmp:
        drawn = _figures(tmp, ".", traces, basis, "not scored", {}) if figures else []
        files = {f: out / f for f, _, _ in drawn}
        _write_json(tmp / "validation.json", {
            "params": str(params_path), "params_sha256": sha256_file(params_path), "coordinates": names,
            **score.to_dict(), "inputs": [{"file": f, "sha256": h} for f, h in zip(files_in, sums)],
            "occlusions": [dict(o) for o in data.occlusions], **dict(extra or {})})
        lines = [f"# softarm validate: spatial arm ({sysid.__version__})", "", f"`{params_path}` on {len(data)} "
                 f"record(s); every fit % here is **{basis}**.", "",
                 md_table([f"{basis} " + h for h in _SCORE_HEADER], _score_rows(names, score)), ""]
        (tmp / "summary.md").write_text("\n".join(lines), encoding="utf-8")
        report = Report("softarm validate: spatial arm", f"{params_path} on {len(data)} record(s); fit % {basis}.",
                        provenance={"softarm": sysid.__version__, **{f"input {f}": h for f, h in zip(files_in, sums)}})
        report.section(f"Fit ({basis})").table(_SCORE_HEADER, _score_rows(names, score))
        if drawn:
            fsec = report.section("Figures")
            for _, fig, cap in drawn:
                fsec.figure(fig, cap)
        report.write(tmp / "report.html")
        files.update({k: out / k for k in ("validation.json", "summary.md", "report.html")})
    return SpatialOutputs(folder=out, params=None, report=out, files=files)

"""The spatial (3D) stage of ``softarm demo``: fit ``sopra_sim`` and validate it on a record it never saw.

The same library calls as ``softarm fit`` / ``softarm validate`` on a spatial manifest
(:mod:`cli.spatial_cmd`):
:func:`~sensing.pipeline.spatial_load.load_spatial_experiments` (mocap -> ``(dx, dy, dL)`` per segment,
RTS smoother) -> :func:`~sensing.pipeline.spatial_load.spatial_prior` ->
:func:`~sensing.pipeline.spatial_fit.fit_spatial` -> :func:`~sensing.pipeline.spatial_outputs.write_spatial_fit_outputs`,
then :func:`~sensing.pipeline.spatial_fit.validate_spatial` on the held-out record, its basis read back
from the written params file's provenance (:func:`sensing.pipeline.holdout.validation_basis`).

Settings that keep the stage to seconds (:data:`FIT_RECORDS`, :data:`HELD_OUT_RECORD`,
:data:`DEMO_FIT_SETTINGS`): one 6-s random-pressure record fitted whole, one shared time constant and
six least-squares evaluations; the other random record is held out whole.  The step records are not
used by the demo.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FIT_RECORDS", "HELD_OUT_RECORD", "DEMO_FIT_SETTINGS", "SEGMENT_MASS_KG", "stage_spatial",
           "truth_values"]

FIT_RECORDS = ("random_1",)
"""The ``sopra_sim`` records the demo fits (whole: nothing of them is held out)."""

HELD_OUT_RECORD = "random_2"
"""The ``sopra_sim`` record the demo validates on (the fit never sees it)."""

DEMO_FIT_SETTINGS = {"gamma_mode": "shared", "max_nfev": 6}
""":class:`~sysid.identify.spatial_fit.SpatialFitSettings` of the demo: one time constant for all six
chambers and six least-squares evaluations (the fit of ``random_1`` has converged by then: its RMS
no longer changes in the fourth digit)."""

SEGMENT_MASS_KG = 0.12
"""Segment mass the fit assumes [kg] (the dataset's manifest names no mass; in a lab, weighed)."""


def _fmt(x: Any, digits: int = 4) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{float(x):.{digits}g}"


def truth_values(truth: Any) -> dict[str, float]:
    """The free parameters of the spatial fit (``bending_stiffness[0]``, ..., ``gain[5]``, ``gamma``)
    read off a :class:`~sysid.model.spatial_params.SpatialArmParams` (the dataset's truth)."""
    vals: dict[str, float] = {}
    for fam in ("bending_stiffness", "elongation_stiffness", "bending_damping", "elongation_damping"):
        vals.update({f"{fam}[{i}]": float(v) for i, v in enumerate(getattr(truth, fam))})
    vals.update({f"gain[{j}]": float(v) for j, v in enumerate(truth.actuation.gain)})
    vals.update({f"gamma[{j}]": float(v) for j, v in enumerate(truth.actuation.gamma)})  # per-chamber fits
    vals["gamma"] = float(truth.actuation.gamma[0])
    return vals


_UNITS = {"bending_stiffness": "N m/rad", "elongation_stiffness": "N/m", "bending_damping": "N m s/rad",
          "elongation_damping": "N s/m", "gain": "Pa/bar", "gamma": "s"}


def _plot_intervals(names: list[str], est: np.ndarray, ci: np.ndarray, truth: np.ndarray) -> Any:
    """Each parameter's 95 % interval and the truth, relative to the estimate [%]."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 0.28 * len(names) + 1.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    y = np.arange(len(names))[::-1]
    lo, hi = 100.0 * (ci[:, 0] / est - 1.0), 100.0 * (ci[:, 1] / est - 1.0)
    ax.hlines(y, lo, hi, color="tab:blue", lw=4, alpha=0.6, label="95 % interval")
    ax.plot(np.zeros_like(y), y, "|", color="tab:blue", ms=10, label="estimate")
    ax.plot(100.0 * (truth / est - 1.0), y, "x", color="k", label="truth (truth.toml)")
    ax.axvline(0.0, color="0.5", lw=0.6)
    ax.set_yticks(y, names, fontsize="small")
    ax.set_xlabel("relative to the estimate [%]")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(fontsize="x-small", loc="lower right")
    ax.set_title("sopra_sim fit: 95 % intervals and the truth", fontsize="small")
    fig.subplots_adjust(left=0.25, right=0.97, top=1 - 0.4 / fig.get_figheight(), bottom=0.5 / fig.get_figheight())
    return fig


def stage_spatial(root: Path, out: Path, report: Any, quick: bool, say: Any, ctx: dict[str, Any]) -> None:
    """Fit ``sopra_sim`` (:data:`FIT_RECORDS`), validate on :data:`HELD_OUT_RECORD`, report it.

    Parameters
    ----------
    root
        The datasets folder (holding ``sopra_sim/``).
    out
        The demo's output folder under construction: ``spatial_fit/`` (params.toml with intervals,
        no figures), ``spatial_validation.json`` and ``figures/spatial_*.png`` go there.
    report
        The demo's :class:`~sensing.pipeline.report.Report`; one section is added.
    quick
        Unused: the stage's settings are already the quick ones (the same in both modes).
    say
        Progress lines (stderr, with the elapsed time).
    ctx
        The demo's shared state: ``ctx["summary"]["spatial"]`` and ``ctx["timings"]`` are filled.
    """
    from sensing.pipeline.datasets import dataset_folder
    from sensing.pipeline.holdout import validation_basis
    from sensing.pipeline.report import figure_png
    from sensing.pipeline.spatial_datasets import sopra_truth
    from sensing.pipeline.spatial_fit import coordinate_names, fit_spatial, validate_spatial
    from sensing.pipeline.spatial_load import load_spatial_experiments, spatial_prior
    from sensing.pipeline.spatial_outputs import plot_record, write_spatial_fit_outputs
    from sysid.fileio import atomic_write_bytes, atomic_write_text, sha256_file
    from sysid.identify.spatial_fit import SpatialFitSettings
    from sysid.model.spatial_params import SpatialArmParams

    folder = dataset_folder("sopra_sim", root)
    manifest = folder / "manifest.toml"
    inputs = [folder / f"{n}.mcap" for n in FIT_RECORDS]
    t_stage, cpu_stage = time.perf_counter(), time.process_time()
    say(f"3d arm: reading {', '.join(FIT_RECORDS)} of {folder.name} (mocap -> (dx, dy, dL), RTS smoother)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = load_spatial_experiments(inputs, manifest)
        prior = spatial_prior(data, manifest, masses_kg=SEGMENT_MASS_KG)
        settings = SpatialFitSettings(**DEMO_FIT_SETTINGS)
        say(f"3d arm: fitting stiffness, damping, gains and one shared gamma (max_nfev = {settings.max_nfev}); "
            f"{HELD_OUT_RECORD} held out whole")
        fit = fit_spatial(data, prior, holdout="none", settings=settings)
    say(f"3d arm: identification took {fit.seconds:.1f} s wall; stage so far {time.perf_counter() - t_stage:.1f} s "
        f"wall, {time.process_time() - cpu_stage:.1f} s CPU")
    paths = write_spatial_fit_outputs(out / "spatial_fit", fit, data, figures=False, extra_settings={
        "command": "softarm demo", "model": "spatial", "dataset": "sopra_sim", "masses_from": "demo (0.12 kg)"})
    extra = tomllib.loads(paths.params.read_text(encoding="utf-8"))  # what softarm validate reads back

    t_val = time.perf_counter()
    say(f"3d arm: simulating {paths.params.parent.name}/params.toml on {HELD_OUT_RECORD}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vdata = load_spatial_experiments([folder / f"{HELD_OUT_RECORD}.mcap"], manifest)
        basis = validation_basis(extra, [sha256_file(p) for p in vdata.inputs])
        score, traces = validate_spatial(SpatialArmParams.load(paths.params), vdata, basis)  # as written
    val_s = time.perf_counter() - t_val
    names = coordinate_names(fit.params.n_segments)
    say(f"3d arm: {basis} fit {np.round(score.fit_percent, 2).tolist()} % per coordinate ({val_s:.1f} s)")
    atomic_write_text(out / "spatial_validation.json", json.dumps(
        {"record": HELD_OUT_RECORD, "coordinates": names, **score.to_dict()}, indent=2) + "\n")

    # ------------------------------------------------------------------ report section
    truth = sopra_truth()
    tv = truth_values(truth)
    res = fit.result
    sec = report.section(
        "6. Spatial arm (3D): fit and held-out validation",
        "The bundled sopra_sim dataset: a SoPrA-like hanging trunk, two segments with three pressure chambers "
        "each, simulated in 3D and recorded as noisy mocap poses.  Its configuration q = (dx, dy, dL) per segment "
        "[m] comes from the mocap pipeline; the spatial identification (the call behind softarm fit on a spatial "
        f"manifest) fits the bending and elongation stiffness and damping per segment, the six chamber gains and "
        f"one shared time constant, with {SEGMENT_MASS_KG} kg per segment assumed.  Fitted: "
        f"{', '.join(FIT_RECORDS)} (6 s of random pressures, whole).  Held out: {HELD_OUT_RECORD} (another 6 s "
        "of random pressures, never seen by the fit).  The step records are not used here.")
    rows = []
    for i, nm in enumerate(names):
        ceil = score.noise_ceiling_fit_percent
        rows.append([nm, _fmt(fit.in_sample.fit_percent[i], 4), _fmt(score.fit_percent[i], 4),
                     _fmt(score.fit_percent_vs_measured_q[i], 4), "-" if ceil is None else _fmt(ceil[i], 4),
                     _fmt(1e3 * score.rmse_m[i], 3)])
    sec.table(["coordinate", f"in-sample fit [%] ({', '.join(FIT_RECORDS)})",
               f"{basis} fit [%] ({HELD_OUT_RECORD})", f"{basis} fit vs measured q [%]",
               "noise ceiling vs measured q [%]", f"{basis} RMSE [mm]"], rows,
              caption="fit = 100 (1 - |y - y_hat| / |y - mean y|) per coordinate, the simulation from rest "
                      "against the RTS-smoothed q (the smoother's residual noise keeps even the true arm at about "
                      "97 %); against the raw measured q the mocap noise caps it at the noise ceiling.  The "
                      f"in-sample column is the fitted record, the {basis} columns the record the fit never saw.")
    est = np.asarray(res.estimate, dtype=np.float64)
    ci = np.asarray(res.interval95, dtype=np.float64)
    true = np.array([tv[n] for n in res.free])
    prow = []
    for n, e, (lo, hi), t in zip(res.free, est, ci, true):
        prow.append([n, _UNITS.get(n.split("[")[0], ""), _fmt(e, 5), f"{_fmt(lo, 5)} .. {_fmt(hi, 5)}", _fmt(t, 5),
                     f"{100 * (e / t - 1):+.2f}", "yes" if lo <= t <= hi else "no"])
    inside = int(sum(lo <= t <= hi for (lo, hi), t in zip(ci, true)))
    sec.table(["parameter", "unit", "fitted", "95 % interval", "truth (truth.toml)", "error [%]", "truth inside"],
              prow, caption="Fitted parameters with their 95 % intervals (from the output-error residuals) against "
                            "the truth the dataset was simulated from.  Error = fitted / truth - 1.  With 15 "
                            "intervals at 95 %, about one may miss the truth by chance.")
    sec.paragraph(f"The truth lies inside {inside} of {len(true)} intervals.  (The stage's wall and CPU times are "
                  "in the progress output and timings.json.)")
    fig = _plot_intervals(list(res.free), est, ci, true)
    png = figure_png(fig, dpi=100)
    atomic_write_bytes(out / "figures" / "spatial_intervals.png", png)
    sec.figure(png, "Each fitted parameter's 95 % interval (bar) relative to the estimate, with the truth (cross).")
    fig = plot_record(traces[0], held_label=basis, in_label="in-sample",
                      title=f"{HELD_OUT_RECORD} ({basis}): measured vs simulated q")
    png = figure_png(fig, dpi=100)
    atomic_write_bytes(out / "figures" / "spatial_heldout_q.png", png)
    sec.figure(png, f"The {basis} record {HELD_OUT_RECORD}: measured q (dots), RTS-smoothed (black) and the fitted "
                    "arm's simulation from rest (coloured), per coordinate [mm].")
    stage_s, stage_cpu_s = time.perf_counter() - t_stage, time.process_time() - cpu_stage
    ctx["timings"]["spatial_fit_s"] = float(fit.seconds)
    ctx["timings"]["spatial_validate_s"] = float(val_s)
    ctx["summary"]["spatial"] = {
        "dataset": "sopra_sim", "fit_records": list(FIT_RECORDS), "held_out_record": HELD_OUT_RECORD,
        "settings": dict(DEMO_FIT_SETTINGS), "masses_kg": SEGMENT_MASS_KG, "coordinates": names,
        "in_sample_fit_percent": fit.in_sample.fit_percent.tolist(),
        "held_out_basis": basis, "held_out_fit_percent": score.fit_percent.tolist(),
        "held_out_fit_percent_vs_measured_q": score.fit_percent_vs_measured_q.tolist(),
        "fitted": {n: [float(e), float(lo), float(hi), tv[n]] for n, e, (lo, hi) in zip(res.free, est, ci)},
        "truth_inside_95_percent": inside, "parameters": len(true), "model_mismatch": fit.model_mismatch,
    }
    ctx["timings"]["spatial_stage_cpu_s"] = float(stage_cpu_s)
    say(f"3d arm: done in {stage_s:.1f} s wall, {stage_cpu_s:.1f} s CPU (this process)")

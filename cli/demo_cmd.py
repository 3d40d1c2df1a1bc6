"""``softarm demo [--out DIR]``: the whole pipeline on the bundled datasets, into one folder.

Stages, each a call of the same library functions the single commands use:

1. **fit** — the step records and the known-load record (``arm001-steps``, ``arm001-known-load``)
   -> :func:`sensing.pipeline.load.load_experiments` -> :func:`sensing.pipeline.fit.fit_arm` (what
   ``softarm fit`` runs) -> ``params.toml`` (:func:`sysid.identify.results.write_params_toml`);
2. **validate** — the held-out random-step record -> :func:`sysid.identify.validation.validate`;
3. **train-sensor** — the sensorised-arm sessions -> :func:`sensing.sensors.export.train_sensor_model`
   -> ``sensor_model/`` (:func:`sensing.sensors.export.save_trained`);
4. **estimate** — the held-out sensor session -> :func:`sensing.sensors.export.estimate_recording`;
5. **observe** — the contact record -> :func:`sensing.contact.detect.observe_recording` (momentum
   observer with the fitted parameters, thresholds from the record's contact-free lead-in, events)
   compared with the truth;
6. **controller check** — 001's controllers with the fitted parameters on the simulator's truth
   arm (:mod:`sysid.control.closed_loop`).
7. **3d arm** — the spatial dataset ``sopra_sim``: one record fitted by the spatial identification
   (what ``softarm fit`` runs on a spatial manifest), another validated as held out
   (:mod:`cli.demo_spatial`) -> ``spatial_fit/``, ``spatial_validation.json``.

The output folder is built in a temporary sibling and moved into place when complete
(:func:`sysid.fileio.atomic_dir`); an existing folder is replaced only with ``--force``.  It holds
``params.toml``, ``validation.json``, ``sensor_model/``, ``estimates/*.mcap`` (estimates on the
clocks of the raw recordings, to open next to them), ``events.json``, ``closed_loop.json``,
``figures/*.png``, ``summary.json``, ``report.html`` (self-contained, figures embedded) and
``timings.json`` (wall times of the stages [s], the one file that differs from run to run; the
report's time stamp follows ``SOURCE_DATE_EPOCH`` when set).  The output folder may not be, hold
or lie inside the datasets folder, even with ``--force``.  Progress goes to stderr, the summary
(JSON) to stdout.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from cli.app import app, check_output_path, err_console
from cli.demo_spatial import stage_spatial

__all__ = ["demo", "run_demo", "GUESS_MASS_KG"]

GUESS_MASS_KG = 0.034
"""Segment mass the fit assumes [kg]: 001 measured it (§IV-B); masses are not identified on a level plane."""

_AGED = {"stiffness": 1.25, "damping": 1.25, "gain": 0.85}
"""The mismatched plant of the controller check: stiffness and damping +25 %, actuator gains -15 %."""


class _Progress:
    """Stage lines with the elapsed time, on stderr."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        err_console.print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", markup=False, soft_wrap=True)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def _quiet(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` with library warnings silenced (they are summarised in the report instead)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def _save_fig(fig: Any, folder: Path, name: str) -> bytes:
    """Render ``fig`` once: write ``folder/name.png`` and return the PNG bytes (embedded in the report)."""
    from sensing.pipeline.report import figure_png
    from sysid.fileio import atomic_write_bytes

    data = figure_png(fig, dpi=100)
    atomic_write_bytes(folder / f"{name}.png", data)
    return data


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{float(x):.{digits}g}"


# ============================================================================ stages
def _stage_fit(root: Path, out: Path, report: Any, quick: bool, say: _Progress, ctx: dict[str, Any]) -> None:
    from sensing.pipeline import FitSettings, arm_guess, fit_arm, load_experiments
    from sensing.pipeline.datasets import dataset_folder
    from sysid.identify.plots import plot_cost_landscape, plot_intervals, plot_measured_vs_predicted
    from sysid.identify.results import write_params_toml
    from sysid.identify.validation import validate
    from sysid.model.params import arm_001

    steps, load = dataset_folder("arm001-steps", root), dataset_folder("arm001-known-load", root)
    say(f"fit: reading {steps.name} and {load.name} (mocap -> q, RTS smoother)")
    inputs = sorted(steps.glob("*.mcap")) + sorted(load.glob("*.mcap"))
    data = _quiet(load_experiments, inputs)  # each folder's manifest.toml; the known load becomes f_ext
    exps, cmds = list(data.experiments), list(data.commands)
    guess = arm_guess(data, masses_kg=GUESS_MASS_KG)
    grid = np.linspace(0.02, 0.4, 8 if quick else 20)
    say(f"fit: grid of {grid.size}^5 = {grid.size ** 5:,} actuator time constants, then output-error refinement")
    # the demo's held-out part is a whole record of its own (arm001-validation, the next stage), so
    # the fit keeps all three steps
    settings = FitSettings(gamma_grid=tuple(grid), n_refine=1 if quick else 2, max_nfev=30 if quick else 60,
                           holdout="none")
    fit = _quiet(fit_arm, data, guess, settings)
    est = fit.estimator
    write_params_toml(out / "params.toml", fit.result, inputs=inputs,
                      settings={"command": "softarm demo", "datasets": ["arm001-steps", "arm001-known-load"],
                                "fit": settings.to_dict()})
    p = fit.params
    truth = arm_001()
    ctx.update(params=p, truth=truth, fit_experiments=exps, fit_commands=cmds)
    say(f"fit: k = {p.stiffness[0]:.4f} N m/rad, d = {p.damping[0]:.4f} N m s/rad -> params.toml")

    sec = report.section("1. Fit (identification)",
                         "The three step records of 001 §IV-B and the known-load record, turned into q(t) by the "
                         "mocap pipeline, identify stiffness and damping (shared by the segments), the actuator "
                         "gains alpha and time constants gamma: a grid over the gammas with least squares for the "
                         "rest (001's procedure), then an output-error refinement.  The masses are 001's "
                         f"measured {GUESS_MASS_KG} kg.  The truth column is the simulator's arm (001's values).")
    iv = fit.result.intervals
    rows = []

    def row(label: str, key: str, value: float, true: float, i: int = 0) -> None:
        inter = iv.get(key)
        ci = f"{_fmt(inter.low[i])} .. {_fmt(inter.high[i])}" if inter is not None else "-"
        rows.append([label, _fmt(value, 5), ci, _fmt(true, 5), f"{100 * (value / true - 1):+.2f}"])

    row("stiffness k [N m/rad]", "stiffness_Nm_per_rad", p.stiffness[0], truth.stiffness[0])
    row("damping d [N m s/rad]", "damping_Nms_per_rad", p.damping[0], truth.damping[0])
    for j in range(p.n_actuators):
        row(f"gain alpha[{j}] [N m/tick]", "gain_Nm_per_unit", p.actuation.gain[j], truth.actuation.gain[j], j)
    for j in range(p.n_actuators):
        row(f"time constant gamma[{j}] [s]", "gamma_s", p.actuation.gamma[j], truth.actuation.gamma[j], j)
    sec.table(["parameter", "identified", "95 % interval", "truth", "error [%]"], rows,
              caption="Identified parameters with their linearised 95 % intervals (from the output-error "
                      "Jacobian) against the simulator's truth.  Error = identified / truth - 1.")
    d = fit.result.diagnostics
    sec.items([
        f"grid point chosen by the equation error: gamma = {np.round(est.grid_point_['gamma_s'], 3).tolist()} s",
        f"absolute scale weakly identified: {bool(d.get('scale_weakly_identified', False))} (the known load fixes "
        "it; without it only the ratios k/d and alpha/k would be sharp)",
        f"grid evaluation: {fit.result.landscape.n_points:,} points",
    ])
    ctx["timings"]["fit_grid_s"] = float(fit.result.landscape.seconds)
    fit_rep = _quiet(validate, p, exps, commands=cmds)
    fig = plot_measured_vs_predicted(exps, fit_rep.predictions,
                                     title="fit records (in-sample): measured q (dots), model (lines)")
    sec.figure(_save_fig(fig, out / "figures", "fit_measured_vs_predicted"),
               "Measured (dots) and simulated (lines) curvature of each segment on the four fit records, with "
               "the identified parameters.")
    fig = plot_cost_landscape(fit.result.landscape, cost=est.cost_landscape_, axes_names=est.landscape_axes_,
                              pair=(0, 1))
    sec.figure(_save_fig(fig, out / "figures", "fit_cost_landscape"),
               "Grid-search landscape: the equation-error cost as a function of each actuator's gamma (minimum "
               "over the other gammas; dashed: chosen point), and over gamma[0] x gamma[1] at the chosen point.")
    truth_map = {"stiffness_Nm_per_rad": truth.stiffness, "damping_Nms_per_rad": truth.damping,
                 "gain_Nm_per_unit": truth.actuation.gain, "gamma_s": truth.actuation.gamma}
    fig = plot_intervals(fit.result, truth=truth_map)
    sec.figure(_save_fig(fig, out / "figures", "fit_intervals"),
               "95 % intervals relative to each estimate (bars) with the truth (crosses): a cross inside its bar "
               "is a parameter recovered within its stated uncertainty.")
    ctx["summary"]["fit"] = {"stiffness_Nm_per_rad": float(p.stiffness[0]), "damping_Nms_per_rad": float(p.damping[0]),
                             "gain_Nm_per_tick": p.actuation.gain.tolist(), "gamma_s": p.actuation.gamma.tolist()}


def _stage_validate(root: Path, out: Path, report: Any, quick: bool, say: _Progress, ctx: dict[str, Any]) -> None:
    from sensing.io.mcap_io import write_mcap
    from sensing.io.recording import Channel, Recording
    from sensing.pipeline.datasets import arm_experiments, dataset_folder
    from sensing.pipeline.report import plot_residuals
    from sysid.identify.plots import plot_measured_vs_predicted
    from sysid.identify.validation import validate

    folder = dataset_folder("arm001-validation", root)
    say("validate: simulating the fitted arm on the held-out random-step record")
    exps, cmds = _quiet(arm_experiments, folder)
    rep = _quiet(validate, ctx["params"], exps, commands=cmds)
    ctx.update(validation_experiments=exps, validation_commands=cmds)
    (out / "validation.json").write_text(json.dumps(rep.to_dict(), indent=2) + "\n", encoding="utf-8")
    chans = {}
    for e, pred in zip(exps, rep.predictions):
        t_ns = int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64)
        chans["/prediction/q"] = Channel(t_ns, pred, unit="rad", source="softarm demo: simulated with params.toml",
                                         fields=tuple(f"q{i + 1}" for i in range(pred.shape[1])))
        chans["/estimate/q"] = Channel(t_ns, e.q, unit="rad", source="mocap -> q, RTS smoother",
                                       fields=tuple(f"q{i + 1}" for i in range(pred.shape[1])))
    write_mcap(Recording(chans, (), {}), out / "estimates" / "random_steps.predicted.mcap")
    sec = report.section("2. Validation on a held-out record",
                         "The fitted arm is simulated with the commands of a 12 s random-step record that the fit "
                         "never saw, and compared with the q measured there.")
    rows = [[f"q[{i}]", _fmt(1e3 * rep.rmse[i], 3), _fmt(rep.fit_percent[i], 4), _fmt(rep.vaf_percent[i], 4),
             _fmt(1e3 * rep.max_error[i], 3)] for i in range(rep.rmse.size)]
    sec.table(["segment", "RMSE [mrad]", "held-out fit [%]", "VAF [%]", "max error [mrad]"], rows,
              caption="fit = 100 (1 - |y - y_hat| / |y - mean y|) (100: perfect, 0: no better than the mean); "
                      "VAF = variance accounted for.  The measurement noise of q (about 1-2 mrad after the mocap "
                      "pipeline) bounds both below 100.")
    w = rep.whiteness
    white = ", ".join("yes" if x else "no" for x in w.get("white", []))
    sec.paragraph(f"Residual whiteness (Ljung-Box, 1 % level), per segment: {white}.  Residuals that are not "
                  "white mean that something the model does not explain is left: here the state estimator's "
                  "smoothing correlates the measurement noise over neighbouring samples, and any model error adds.")
    fig = plot_measured_vs_predicted(exps, rep.predictions, title="held-out record: measured (dots) vs predicted")
    sec.figure(_save_fig(fig, out / "figures", "validation_measured_vs_predicted"),
               "Held-out record: measured curvature (dots) and the fitted model's simulation (lines).")
    fig = plot_residuals(exps, rep.predictions, title="validation residuals (measured - predicted)")
    sec.figure(_save_fig(fig, out / "figures", "validation_residuals"),
               "Residuals measured - predicted per segment [mrad].")
    ctx["summary"]["validate"] = {"rmse_rad": rep.rmse.tolist(), "fit_percent": rep.fit_percent.tolist(),
                                  "fit_basis": "held-out"}


def _stage_sensor(root: Path, out: Path, report: Any, quick: bool, say: _Progress, ctx: dict[str, Any]) -> None:
    import torch

    from sensing.io.mcap_io import write_mcap
    from sensing.pipeline.datasets import dataset_folder, read_dataset_recording
    from sensing.sensors.export import estimate_recording, load_model, save_trained, train_sensor_model
    from sensing.sensors.metrics import plot_prediction

    torch.set_num_threads(1)
    folder = dataset_folder("sensorarm", root)
    recs = {n: _quiet(read_dataset_recording, folder, f"{n}.mcap") for n in ("train_a", "train_b")}
    test = _quiet(read_dataset_recording, folder, "test.mcap")
    truth = json.loads((folder / "truth.json").read_text(encoding="utf-8"))
    geo = truth["params"]
    kind, epochs = "temporal", (15 if quick else 120)
    say(f"train-sensor: {kind} regressor on train_a + train_b ({epochs} epochs at most), test session held out")

    def progress(epoch: int, train_loss: float, val_loss: float) -> None:
        if epoch % 20 == 0:
            say(f"train-sensor: epoch {epoch}: train {train_loss:.4g}, validation {val_loss:.4g}")

    # each bundled session has a sensor clock of its own: the held-out one is never aligned with its own
    # targets, so its offset is declared (the simulator's, in truth.json; in a lab, a sync event)
    held_off = {"test": float(truth["sessions"]["test"]["clock_offset_s"])}
    result = train_sensor_model(recs, kind=kind, params={"max_epochs": epochs, "seed": 0}, holdout={"test": test},
                                callback=progress, length_m=geo["length_m"], radius_m=geo["radius_m"],
                                fractions=(0.8, 0.2, 0.0), seed=0, clock_offset_s=held_off)
    save_trained(result, out / "sensor_model", onnx=not quick,
                 extra={"command": "softarm demo", "dataset": "sensorarm"})
    say("estimate: running the saved model over the held-out session")
    loaded = load_model(out / "sensor_model")
    est = estimate_recording(loaded, test, name="test")
    write_mcap(est, out / "estimates" / "sensorarm_test.qhat.mcap")
    m, b = result.metrics, result.baseline
    sec = report.section("3. Sensor model (train-sensor, estimate)",
                         "A causal temporal convolutional network maps the 12 raw sensor voltages of the "
                         "sensorised arm to its 3D PCC configuration (dx, dy, dL per segment), trained on two "
                         "sessions against mocap-derived targets; the clock offset between sensors and mocap is "
                         "estimated by cross-correlation on the training blocks.  Scores are on the held-out test "
                         "session, whose offset is declared (it is never aligned with its own targets), so they "
                         "include the sensors' own delay that the training offsets absorb.")
    offs = result.dataset.clock_offsets
    true_off = {k: v["clock_offset_s"] for k, v in truth["sessions"].items()}
    sec.table(["session", "clock offset [ms]", "how", "true offset [ms]"],
              [[k, _fmt(1e3 * v.offset_s, 4), v.source, _fmt(1e3 * true_off.get(k, math.nan), 4)]
               for k, v in offs.items()],
              caption="The sensor clock's offset from the mocap clock, estimated by cross-correlating sensor "
                      "and target rates; a constant difference from the truth is the sensors' own lag "
                      "(viscoelasticity), which the correlation cannot tell from a clock offset.")
    rows = [[nm, unit, _fmt(1e3 * r, 3), _fmt(1e3 * rb, 3)]
            for nm, unit, r, rb in zip(m.names, m.units, m.rmse, b.rmse)]
    sec.table(["target", "unit", "RMSE temporal [1e-3 unit]", "RMSE ridge [1e-3 unit]"], rows,
              caption=f"Held-out RMSE per target; overall normalised RMSE {m.overall_nrmse:.3f} for the network and "
                      f"{b.overall_nrmse:.3f} for the ridge baseline (RMSE / standard deviation of the target, "
                      f"averaged); prediction lag {1e3 * m.lag_s:+.1f} ms.")
    # predictions vs the simulator's truth on the held-out session
    raw = _quiet(read_dataset_recording, folder, "test.mcap", manifest=False)
    q_true = raw["/truth/q"] if "/truth/q" in raw else None
    ch = est.channels[next(iter(est.channels))]
    if q_true is not None:
        t0 = int(ch.t_ns[0])
        mask = np.isfinite(ch.values).all(axis=1)
        # the estimate is on the sensor clock: shift it by the estimated offset onto the mocap clock
        off_ns = int(round(offs["test"].offset_s * 1e9)) if "test" in offs else 0
        t_est = ch.t_ns[mask] - off_ns
        yt = q_true.resample(t_est)
        yp = ch.values[mask]
        ok = np.isfinite(yt).all(axis=1)
        fig = plot_prediction((t_est[ok] - t0) * 1e-9, yt[ok][:, :6], yp[ok][:, :6], names=list(m.names)[:6],
                              units=list(m.units)[:6], title="held-out session: estimate vs truth (segments 1-2)")
        sec.figure(_save_fig(fig, out / "figures", "sensor_vs_truth"),
                   "Held-out session: the network's estimate (colour) against the simulator's true configuration "
                   "(black), segments 1 and 2; the estimate is shifted by the estimated clock offset.")
        err = yp[ok] - yt[ok]
        sec.paragraph("RMSE against the simulator's truth (not the noisy mocap): "
                      + ", ".join(f"{nm} {1e3 * v:.2f} mm" for nm, v in zip(m.names, np.sqrt(np.mean(err ** 2, axis=0)))))
    ctx["summary"]["sensor"] = {"overall_nrmse": float(m.overall_nrmse), "ridge_overall_nrmse": float(b.overall_nrmse),
                                "lag_s": float(m.lag_s)}
    ctx["timings"]["sensor_training_s"] = float(result.training_s)


def _stage_observe(root: Path, out: Path, report: Any, quick: bool, say: _Progress, ctx: dict[str, Any]) -> None:
    import tomllib

    from sensing.contact.detect import events_json, observe_recording
    from sensing.io.mcap_io import write_mcap
    from sensing.pipeline.datasets import dataset_folder, read_dataset_recording
    from sensing.pipeline.report import plot_observer

    params = ctx["params"]
    folder = dataset_folder("arm001-contact", root)
    setup = tomllib.loads((folder / "truth.toml").read_text(encoding="utf-8")).get("dataset", {})
    free_s = float(setup.get("contact_free_s", 5.0))
    gain = 30.0
    say(f"observe: momentum observer over the contact record, thresholds from its first {free_s:g} s")
    rec = _quiet(read_dataset_recording, folder, "contact.mcap")
    res = observe_recording(params, rec, observer="momentum", gain=gain, calibration=(0.0, free_s))
    write_mcap(res.to_recording(), out / "estimates" / "contact.observer.mcap")
    (out / "events.json").write_text(events_json(res.events, res.thresholds, {
        "recording": "arm001-contact/contact.mcap", "t_ref_ns": int(res.t_ref_ns), "settings": res.settings}),
        encoding="utf-8")
    raw = _quiet(read_dataset_recording, folder, "contact.mcap", manifest=False)
    tau_true = raw["/truth/tau_ext"].resample(res.t_ns) if "/truth/tau_ext" in raw else None
    truth = json.loads((folder / "truth.json").read_text(encoding="utf-8"))
    # the scenario's truth counts from the simulation's t = 0, the stamps' zero; the events from t_ref_ns
    t_ref = res.t_ref_ns * 1e-9
    true_events = [dict(x, start_s=x["start_s"] - t_ref, end_s=x["end_s"] - t_ref) for x in truth["events"]]
    events = list(res.events)
    matched = _match_events(events, true_events)
    sec = report.section("4. Contact observer (observe)",
                         f"The generalised-momentum observer (K_O = {gain:g} 1/s) with the fitted parameters "
                         "estimates the external torque from q, q' (causal Kalman estimate) and the commands; a "
                         "whitened chi-square statistic is compared with a threshold set for 1e-4 false events per "
                         f"second from the record's contact-free first {free_s:g} s (and the free motion after it); "
                         "each event is isolated by fitting a force at every candidate point and comparing "
                         "likelihoods, with the runner-up segment and the margin "
                         "(sensing.contact.detect.observe_recording, as softarm observe).")
    rows = []
    for tev, dev, note in matched:
        rows.append([tev["kind"], str(tev["segment"]), _fmt(tev["start_s"], 4), _fmt(tev["end_s"], 4),
                     _fmt(tev["peak_force_norm_N"], 3), note,
                     "-" if dev is None else f"{dev.start_s:.2f} .. {dev.end_s:.2f}",
                     "-" if dev is None else str(dev.segment + 1),
                     "-" if dev is None or dev.runner_up_segment < 0 else str(dev.runner_up_segment + 1),
                     "-" if dev is None else f"{_fmt(dev.margin, 3)} ({dev.isolation})",
                     "-" if dev is None else _fmt(dev.peak_force_norm_N, 3)])
    sec.table(["true contact", "segment", "start [s]", "end [s]", "|f| peak [N]", "detection", "detected [s]",
               "detected segment", "runner-up", "margin", "estimated |f| [N]"], rows,
              caption="Each true contact with the detected event that overlaps it most (one detection per contact; "
                      "segments numbered from 1; seconds from the first sample).  The margin is 2 log of the "
                      "likelihood ratio of the detected segment over the runner-up (below 10: undecidable; a push "
                      "at a segment's end acts on a joint).  The estimated force is the band-limited one the "
                      "observer sees, at its peak.")
    found = sum(1 for _, d, _ in matched if d is not None)
    n_false = sum(1 for x in events if not any(d is x for _, d, _ in matched)
                  and not any(_overlap(x.start_s, x.end_s, t["start_s"], t["end_s"]) > 0 for t in true_events))
    on_segment = sum(1 for t, d, _ in matched if d is not None and d.segment + 1 == t["segment"])
    merged = sum(1 for _, _, note in matched if note.startswith("merged"))
    sec.paragraph(f"{len(events)} events detected for {len(true_events)} true contacts: {found} found ({on_segment} "
                  f"on the right segment), {merged} merged into a neighbour's event, {n_false} detections without "
                  "a true contact.")
    fig = plot_observer(res.t_s, res.tau_ext, tau_true, thresholds=res.thresholds, events=events,
                        true_events=true_events,
                        title="observer residual (blue), true external torque (black), detections (red)")
    sec.figure(_save_fig(fig, out / "figures", "observer_residuals"),
               "Observer residual per segment with the detection thresholds (dotted), detected events (red "
               "bands) and the true contacts (bars on top: black wall, green pulse).")
    ctx["summary"]["observe"] = {"events_detected": len(events), "true_contacts": len(true_events),
                                 "found": found, "found_on_segment": on_segment, "merged": merged,
                                 "false_detections": n_false}


def _overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


def _match_events(events: list[Any], true_events: list[dict[str, Any]]) -> list[tuple[dict[str, Any], Any, str]]:
    """One-to-one matching: each detection goes to the true contact it overlaps most.

    Returns, per true contact, ``(truth, detection or None, note)``; the note says ``"merged"`` when the
    contact lies inside a detection that was given to another contact (two contacts seen as one event).
    """
    owner: dict[int, int] = {}
    for k, ev in enumerate(events):
        ov = [_overlap(ev.start_s, ev.end_s, t["start_s"], t["end_s"]) for t in true_events]
        if ov and max(ov) > 0:
            owner[k] = int(np.argmax(ov))
    out = []
    for i, t in enumerate(true_events):
        mine = [k for k, o in owner.items() if o == i]
        if mine:
            k = max(mine, key=lambda kk: _overlap(events[kk].start_s, events[kk].end_s, t["start_s"], t["end_s"]))
            out.append((t, events[k], "found"))
        elif any(_overlap(e.start_s, e.end_s, t["start_s"], t["end_s"]) > 0 for e in events):
            out.append((t, None, "merged into a neighbouring contact's event"))
        else:
            out.append((t, None, "missed"))
    return out


_RANGE_001 = (-1000.0, 1000.0)  # [tick] 001 §IV-B: piston placements range from -1000 to 1000 ticks


def _stage_control(root: Path, out: Path, report: Any, quick: bool, say: _Progress, ctx: dict[str, Any]) -> None:
    from sensing.pipeline.report import plot_surface, plot_tracking
    from sysid.control.closed_loop import curvature_tracking, surface_following

    fitted, truth = ctx["params"], ctx["truth"]
    aged = truth.replace(stiffness=truth.stiffness * _AGED["stiffness"], damping=truth.damping * _AGED["damping"],
                         actuation_gain=truth.actuation.gain * _AGED["gain"])
    dur = 6.0 if quick else 9.0
    say("controller check: eq. (12) tracking eq. (15) at T = 15 ms on the truth arm and on a mismatched arm")
    runs_truth = curvature_tracking(truth, fitted, duration_s=dur)
    runs_aged = curvature_tracking(aged, fitted, duration_s=dur)
    runs_limited = curvature_tracking(aged, fitted, duration_s=dur, command_limits=_RANGE_001)
    say("controller check: eq. (14) + Algorithm 1 against a wall")
    surf = surface_following(truth, fitted, duration_s=8.0 if quick else 12.0, damping=2.0)
    surf_001 = surface_following(truth, fitted, duration_s=8.0 if quick else 12.0, damping=6.0)
    sec = report.section("5. Controller check (closed loop)",
                         "001's controllers run at T = 0.015 s with the fitted parameters against the simulator: "
                         "the arm that made the data (truth) and a mismatched arm (stiffness and damping +25 %, "
                         "actuator gains -15 %, standing in for an arm that changed since it was identified).  The "
                         "controller reads q and q' of the plant at every period; its commands are held for T; "
                         "the actuator filters' states carry over from period to period.")
    rows = []
    for rt, ra, rl in zip(runs_truth, runs_aged, runs_limited):
        rows.append([_fmt(rt.integral_gain, 3), _fmt(rt.l2_error_rad, 4), _fmt(ra.l2_error_rad, 4),
                     _fmt(ra.l2_error_after_first_period_rad, 4),
                     f"{_fmt(rl.l2_error_rad, 4)} ({100 * rl.saturated_fraction:.0f} %)",
                     "-" if rt.published_l2_rad is None else _fmt(rt.published_l2_rad, 4)])
    sec.table(["I_q [N m/(rad s)]", "L2 truth arm [rad]", "L2 mismatched arm [rad]",
               "L2 mismatched, after 3 s [rad]", "L2 mismatched, commands within +-1000 tick (periods clipped)",
               "001 (physical arm) [rad]"], rows,
              caption=f"L2 = sqrt(mean over the run of ||qr(t) - q(t)||_2^2), the RMS over time of the 5-vector "
                      f"error norm, over {dur:g} s from rest at qr(0).  001 reports the 'L2-norm of the error' on "
                      "its physical arm without defining it; its numbers are a different plant and are shown for "
                      "orientation only.")
    fig = plot_tracking(runs_aged, title="mismatched arm: eq. (12) + eq. (16) tracking eq. (15)")
    sec.figure(_save_fig(fig, out / "figures", "tracking_mismatched"),
               "Tracking of eq. (15) on the mismatched arm for each integral gain: segment 1 (top) and the error "
               "norm (bottom).  The integral action removes the offset the model mismatch leaves.")
    fig = plot_tracking(runs_truth, title="truth arm: eq. (12) + eq. (16) tracking eq. (15)")
    sec.figure(_save_fig(fig, out / "figures", "tracking_truth"),
               "The same on the arm the fit was made from: the error left is mostly the lag of the input filter "
               "(double pole at 5T = 75 ms), which integral action cannot remove.")
    def last_second_max(r: Any) -> float:
        """Largest |command| [tick] over the run's last second (what holding the end pose takes)."""
        return float(np.max(np.abs(r.result.u[-int(round(1.0 / r.result.T)):])))

    def surf_rows(r: Any) -> list[str]:
        return [_fmt(r.contact_time_s, 4), _fmt(r.done_time_s, 4), _fmt(1e3 * r.final_along_error_m, 3),
                _fmt(1e3 * r.final_penetration_m, 3), _fmt(r.final_contact_force_N, 3),
                _fmt(float(np.max(np.abs(r.result.u))), 4), _fmt(last_second_max(r), 4)]

    sec.table(["D_c [N s/m]", "contact at [s]", "end condition met at [s]", "final error along surface [mm]",
               "final depth behind surface [mm]", "final force [N]", "largest |u| [tick]", "largest |u|, last 1 s"],
              [["2 (used)"] + surf_rows(surf), ["6 (001)"] + surf_rows(surf_001)],
              caption="Surface following (eq. 14 + Algorithm 1, K_c = 13 N/m, I_c = 1.9) with 001's x0, x_t and "
                      "delta = 0.05 m in the base frame; the wall is compliant (300 N/m, friction 0.1), the contact "
                      "signal a 0.02 N force threshold at the tip.  With 001's D_c = 6 N s/m the damping feedback, "
                      "delayed by the sampling and the 5T input filter, excites the fast modes of this simulated "
                      "arm: it does not settle (second row), so the figure uses D_c = 2 N s/m.  Neither run is "
                      "limited to 001's command range (+-1000 tick): holding the tip at 001's target takes up to "
                      "the last column's commands on this simulated arm, beyond that range, so with the limit the "
                      "tip does not reach the wall.")
    fig = plot_surface(surf, title="eq. (14) + Algorithm 1: approach, contact, slide to the target")
    sec.figure(_save_fig(fig, out / "figures", "surface_following"),
               "Left: the tip's path, the wall, x0 (approach reference), x_t - delta n (slide reference) and x_t. "
               "Right: the error along the surface and the depth behind it [mm], with the contact force.")
    summary = {
        "tracking_truth_l2_rad": {str(r.integral_gain): r.l2_error_rad for r in runs_truth},
        "tracking_mismatched_l2_rad": {str(r.integral_gain): r.l2_error_rad for r in runs_aged},
        "tracking_mismatched_limited_l2_rad": {str(r.integral_gain): r.l2_error_rad for r in runs_limited},
        "tracking_mismatched_limited_saturated_fraction": {str(r.integral_gain): r.saturated_fraction
                                                           for r in runs_limited},
        "command_range_tick": list(_RANGE_001),
        "published_001_l2_rad": {str(r.integral_gain): r.published_l2_rad for r in runs_truth},
        "surface": {"damping_Ns_per_m": 2.0, "contact_time_s": surf.contact_time_s, "done_time_s": surf.done_time_s,
                    "final_along_error_m": surf.final_along_error_m,
                    "final_penetration_m": surf.final_penetration_m,
                    "max_abs_command_last_1s_tick": last_second_max(surf)},
        "surface_001_damping": {"damping_Ns_per_m": 6.0, "contact_time_s": surf_001.contact_time_s,
                                "final_along_error_m": surf_001.final_along_error_m,
                                "max_abs_command_tick": float(np.max(np.abs(surf_001.result.u)))},
        "l2_definition": "sqrt(mean_k ||qr(t_k) - q(t_k)||_2^2) over the run",
        "mismatched_plant": dict(_AGED),
    }
    (out / "closed_loop.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    ctx["summary"]["controller_check"] = summary


_STAGES: tuple[tuple[str, Callable[..., None], tuple[str, ...]], ...] = (
    ("fit", _stage_fit, ()),
    ("validate", _stage_validate, ("fit",)),
    ("train-sensor + estimate", _stage_sensor, ()),
    ("observe", _stage_observe, ("fit",)),
    ("controller check", _stage_control, ("fit",)),
    ("3d arm", stage_spatial, ()),
)


def _data_root(data: Path | None, tmp: Path, say: _Progress) -> tuple[Path, str]:
    from sensing.pipeline.datasets import bundled_root, dataset_names, generate_dataset

    if data is not None:
        return data, f"given: {data}"
    root = bundled_root()
    if root is not None:
        return root, f"bundled: {root}"
    say("the bundled datasets folder is not beside the package; regenerating the datasets")
    for name in dataset_names():
        say(f"simulating dataset {name}")
        generate_dataset(name, tmp / "data" / name)
    return tmp / "data", "regenerated into data/ (softarm simulate)"


def run_demo(out: Path, *, force: bool = False, data: Path | None = None, quick: bool = False) -> dict[str, Any]:
    """Run every stage into the folder ``out`` (atomically); return the summary and the wall time (``seconds``)."""
    import sysid
    from sensing.pipeline.datasets import bundled_root
    from sysid.fileio import atomic_dir

    check_output_path(out, [data if data is not None else bundled_root()], force=force)  # before reading
    from sensing.pipeline.report import Report

    say = _Progress()
    summary: dict[str, Any] = {"stages": {}}
    timings: dict[str, Any] = {"note": "wall-clock durations of this run [s]; they differ from run to run, "
                                       "unlike the other files", "stages_s": {}}
    ctx: dict[str, Any] = {"summary": summary, "timings": timings}
    with atomic_dir(out, force=force) as tmp:
        (tmp / "figures").mkdir()
        (tmp / "estimates").mkdir()
        root, origin = _data_root(data, tmp, say)
        report = Report(
            "softarm demo: from recordings to controller numbers",
            "Every number below was computed from the bundled datasets (recordings made by softarm's simulator "
            "in the formats a lab records: ROS 2 MCAP with a manifest), by the same library functions the "
            "single softarm commands call.  Because the data are simulated, the truth is known and shown beside "
            "each result.",
            provenance={"softarm version": sysid.__version__, "datasets": origin, "quick": quick},
        )
        status = report.section("Stages")
        done: set[str] = set()
        for name, fn, needs in _STAGES:
            missing = [x for x in needs if x not in done]
            if missing:
                msg = f"{name}: not run, it needs the stage(s) {', '.join(missing)}"
                say(msg)
                status.status(msg, "missing")
                summary["stages"][name] = "not run: needs " + ", ".join(missing)
                continue
            t0 = time.perf_counter()
            try:
                fn(root, tmp, report, quick, say, ctx)
            except ImportError as err:
                msg = f"{name}: not available in this installation ({type(err).__name__}: {err})"
                say(msg)
                status.status(msg, "missing")
                summary["stages"][name] = f"not available: {err}"
                continue
            done.add(name)
            timings["stages_s"][name] = time.perf_counter() - t0
            status.status(f"{name}: done", "ok")
            summary["stages"][name] = "done"
        timings["total_s"] = say.elapsed
        report.write(tmp / "report.html")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n", encoding="utf-8")
        (tmp / "timings.json").write_text(json.dumps(timings, indent=2) + "\n", encoding="utf-8")
    say(f"wrote {out} (open {out / 'report.html'})")
    return {**summary, "seconds": timings["total_s"]}


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder to create.")] = Path("softarm-demo"),
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    data: Annotated[Path | None, typer.Option(
        "--data", help="Folder holding the datasets (default: the bundled datasets/).")] = None,
    quick: Annotated[bool, typer.Option(
        "--quick", help="Coarser grid, fewer epochs, shorter runs: a smoke test, not the reference numbers.")] = False,
) -> None:
    """Run fit -> validate -> train-sensor -> estimate -> observe -> controller check -> 3D arm on the bundled data."""
    summary = run_demo(out, force=force, data=data, quick=quick)
    typer.echo(json.dumps(summary, indent=2, default=float))

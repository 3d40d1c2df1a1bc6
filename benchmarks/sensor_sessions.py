"""Sensor regressors on remounted sensors: held-out sessions with fresh calibrations.

Data: :mod:`sensing.sensors.synthetic_sessions` (the 3-segment arm of
:mod:`sensing.sensors.sensorarm`, 3D targets ``(dx, dy, dL)`` per segment, 12 sensors at 200 Hz,
mocap at 120 Hz), where every session draws its own per-channel gain (sign reversed with
probability 0.15), offset, saturation and quadratic term, lag, play-operator hysteresis, drift,
noise level and sensor-clock offset, and the voltages are quantised by a 12-bit ADC: 8 training
sessions of 60 s (80 % / 20 % train / validation time blocks) and 3 held-out sessions of 60 s,
all from ``--seed``.

The held-out sessions' calibration stretch is recorded as the lab protocol says (``--protocol
sweep``, the default): the arm straight and still for ``--rest-s``, then a sweep of set points
every ``--sweep-hold-s`` seconds that bends every segment over its range in several directions
(:class:`sensing.sensors.sensorarm.CalibrationSweep`, drawn under the seed), up to the end of the
stretch; after it the session goes on exactly as without the sweep (the same set points, sensors
and noise).  ``--protocol steps``: the arm's ordinary 3-s set points from the start (the first
still).  By default every session's own sensor lag is fitted (on its training blocks, or on a
held-out session's calibration stretch) and undone before its map
(:mod:`sensing.sensors.lag_inverse`); ``--no-lag-normalise`` keeps it.

Every figure printed is **held out**: the held-out sessions are never trained on; each one's
first ``--calibration-s`` seconds (with mocap) serve only to calibrate it (and to estimate its
sensor clock's offset, which also aligns its mocap for scoring), and every model and every
calibration is scored on the rest of the session (the same samples for all).  Calibrations:

* ``raw``: models trained on the raw channels of all training sessions (no calibration at all);
* ``none``: models trained on calibrated channels, the new session mapped with the training
  sessions' median map (what a lab gets without calibrating);
* ``rest``: offsets from the straight, still pose at the start (``--rest-s``), gains the
  training's (no mocap);
* ``mocap``: offsets and gains from the calibration stretch with mocap;
* ``oracle``: each held-out session mapped with a map (and a lag normalisation) fitted on all of it
  with its mocap: not something a lab can do, it shows what the calibration stretch costs.

Also: the channels the shift check names in each case (and, for ``rest``, the channels whose
gain is really off: by more than 25 % against the oracle map, or reversed), and the temporal
model against the simulator's noiseless truth at the true sensor times.  Then, all held out:

* an error budget: the mocap targets against the noiseless truth (a floor of every score), and
  per model the oracle against the 10-s map and how far apart the two maps' estimates are (what
  the short calibration alone costs);
* the temporal model's error for ``--seeds`` training seeds (mean, spread);
* ridge, lagged ridge and temporal model retrained with every session's true clock offset
  declared, against the noiseless truth: the models' own lag, without the clock estimate's;
* batch-1 inference of the exported (TorchScript) temporal model and lagged ridge.

Nothing is asserted.  Run: ``python benchmarks/sensor_sessions.py [--threads 1] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from typing import Any

import numpy as np


def raw_like(raw_blocks: list[Any], block: Any, values: list[np.ndarray] | None = None) -> np.ndarray:
    """The raw sensor values (or ``values[i]`` of ``raw_blocks[i]``) of the samples of a calibrated ``block``."""
    for i, rb in enumerate(raw_blocks):
        if rb.recording == block.recording and rb.t_ns[0] <= block.t_ns[0] <= rb.t_ns[-1]:
            i0 = int(np.searchsorted(rb.t_ns, block.t_ns[0]))
            return (rb.x if values is None else values[i])[i0:i0 + block.n_samples]
    raise LookupError(f"no raw block holds {block.recording} at {block.t_ns[0]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--quick", action="store_true", help="4 x 40 s of training, 2 held-out sessions, 30 epochs")
    ap.add_argument("--seed", type=int, default=0, help="seed of the session set")
    ap.add_argument("--calibration-s", type=float, default=10.0, help="calibration stretch with mocap [s]")
    ap.add_argument("--rest-s", type=float, default=3.0, help="the straight pose at the start [s]")
    ap.add_argument("--seeds", type=int, default=5, help="training seeds of the temporal model (spread)")
    ap.add_argument("--repeat", type=int, default=2000, help="calls per latency measurement")
    ap.add_argument("--protocol", choices=("sweep", "steps"), default="sweep",
                    help="how the held-out sessions' calibration stretch is recorded: the lab protocol's sweep "
                         "(after the still start, set points every --sweep-hold-s until the stretch ends) or the "
                         "arm's ordinary 3-s steps")
    ap.add_argument("--sweep-hold-s", type=float, default=0.7, help="set-point interval of the sweep [s]")
    ap.add_argument("--no-lag-normalise", dest="lag_normalise", action="store_false",
                    help="keep each session's own sensor lag (default: undo it, fitted per session)")
    args = ap.parse_args()

    import torch

    from sensing.sensors.calibration import (
        AUGMENT_DEFAULTS,
        calibrate_dataset,
        contiguous_runs,
        fit_channel_map,
        map_blocks,
        rest_channel_map,
    )
    from sensing.sensors.dataset import build_dataset, sensor_inputs
    from sensing.sensors.export import check_inputs
    from sensing.sensors.lag_inverse import fit_lag_inverse
    from sensing.sensors.metrics import evaluate
    from sensing.sensors.regressors import make_regressor
    from sensing.sensors.sensorarm import CalibrationSweep
    from sensing.sensors.session_maps import stretch_clock_offset
    from sensing.sensors.shift import check_shift
    from sensing.sensors.synthetic_sessions import session_set

    torch.set_num_threads(args.threads)
    n_train, dur, n_test, epochs = (4, 40.0, 2, 30) if args.quick else (8, 60.0, 3, 150)
    t0 = time.perf_counter()
    sweep = None
    if args.protocol == "sweep":
        sweep = CalibrationSweep(duration_s=args.calibration_s - args.rest_s, hold_s=args.sweep_hold_s,
                                 start_s=args.rest_s)
    sets = session_set(n_train=n_train, n_test=n_test, duration_s=dur, seed=args.seed, test_sweep=sweep)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    offsets = {k: stretch_clock_offset(r, (0.0, args.calibration_s), name=k) for k, r in sets.test.items()}
    ds = build_dataset(sets.train, holdout=sets.test, fractions=(0.8, 0.2, 0.0), clock_offset_s=offsets)
    t_ds = time.perf_counter() - t0
    t0 = time.perf_counter()
    cds, cal = calibrate_dataset(ds, calibration_s=args.calibration_s, lag_normalise=args.lag_normalise)
    t_cal = time.perf_counter() - t0
    signs = {k: int(np.sum(np.asarray(r.metadata["truth"]["sign"]) < 0)) for k, r in sets.test.items()}
    print(f"data: {n_train} x {dur:.0f} s training, {n_test} x {dur:.0f} s held out (reversed channels per held-out "
          f"session: {signs}); simulated in {t_sim:.1f} s, dataset in {t_ds:.1f} s, calibration in {t_cal:.1f} s")
    print(f"calibration stretch of the held-out sessions: first {args.calibration_s:g} s, "
          + (f"the first {args.rest_s:g} s still, then a sweep of set points every {args.sweep_hold_s:g} s "
             "(stratified over every segment's range and directions)" if sweep else
             "the arm's ordinary set points held 3 s each (the first still)")
          + "; lag normalisation " + ("on (each session's fitted lag undone)" if args.lag_normalise else "off"))
    err = [1e3 * (offsets[k] - sets.test[k].metadata["truth"]["clock_offset_s"]) for k in sets.test]
    own = [1e3 * (ds.clock_offsets[k].offset_s - sets.train[k].metadata["truth"]["clock_offset_s"]) for k in sets.train]
    print(f"clock offset estimate - truth: training sessions {min(own):+.1f}..{max(own):+.1f} ms (whole sessions), "
          f"held-out {min(err):+.1f}..{max(err):+.1f} ms ({args.calibration_s:g}-s stretch); the sensors' own lag "
          "is part of both")

    # ------------------------------------------------------------------ the held-out samples, five ways
    test = cds.blocks_of("test")
    y_test = [b.y for b in test]
    raw_test = [raw_like(list(ds.blocks), b) for b in test]
    ref = cal.reference
    oracle = {}
    for k in sets.test:
        bl = [b for b in ds.blocks if b.recording == k]
        lag = fit_lag_inverse([b.t_ns for b in bl], [b.x for b in bl], [b.y for b in bl], rate_hz=ds.rate_hz,
                              name=k) if args.lag_normalise else None
        xs = [lag.apply(np.concatenate([b.x for b in run])) if lag else np.concatenate([b.x for b in run])
              for run in contiguous_runs(bl, ds.rate_hz)]
        ys = [np.concatenate([b.y for b in run]) for run in contiguous_runs(bl, ds.rate_hz)]
        oracle[k] = replace(fit_channel_map(ref, xs, ys, method="oracle"), lag=lag)
    rest = {}
    for k, rec in sets.test.items():
        t_ns, x, _, _, _ = sensor_inputs(rec, "/sensors/raw", rate_hz=ds.rate_hz, name=k)
        ts = (t_ns - t_ns[0]) * 1e-9
        sel = (ts >= 0.2) & (ts < args.rest_s - 0.2)  # the arm is held straight for the first hold
        rest[k] = rest_channel_map(ref, x[sel], cal.default, y_rest=cal.rest_pose, rate_hz=ds.rate_hz)
    maps = {"none": {k: cal.default for k in sets.test}, "rest": rest, "mocap": dict(cal.holdout_maps),
            "oracle": oracle}
    inputs = {"raw": raw_test}
    raw_blocks = list(ds.blocks)
    for c, m in maps.items():  # each session's raw stream mapped as one (a lag normalisation filters in time)
        mapped = [None] * len(raw_blocks)
        for k in sets.test:
            idx = [i for i, b in enumerate(raw_blocks) if b.recording == k]
            for i, z in zip(idx, map_blocks(m[k], [raw_blocks[i] for i in idx], ds.rate_hz)):
                mapped[i] = z
        inputs[c] = [raw_like(raw_blocks, b, mapped) for b in test]
    g_err = {k: float(np.abs(cal.holdout_maps[k].gain / oracle[k].gain - 1.0).max()) for k in sets.test}
    print("largest gain error of the mocap calibration against the whole-session map: "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in g_err.items()))

    # ------------------------------------------------------------------ shift check
    aug = cal.augmentation
    print(f"\nshift check (channels named, of 12; augmentation {dict(aug)}):")
    for c in ("none", "rest", "mocap", "oracle"):
        parts = []
        for k in sets.test:
            z = [x for b, x in zip(test, inputs[c]) if b.recording == k]
            chk = check_shift(cal.consistency, z, augment_gain=aug.get("augment_gain", 0.0),
                              augment_offset=aug.get("augment_offset", 0.0))
            note = ""
            if c == "rest":
                ratio = rest[k].gain / oracle[k].gain
                bad = (ratio <= 0) | (np.abs(ratio - 1.0) > 0.25)
                note = (f" [gain really off on {int(bad.sum())}: named {int((bad & chk.flagged).sum())} of them, "
                        f"{int((~bad & chk.flagged).sum())} others]")
            parts.append(f"{k} {int(chk.flagged.sum())}{note}")
        print(f"  {c:7s} " + "; ".join(parts))
    card = {"training_data": {"input_statistics": ds.input_statistics("train")},
            "inputs": {"fields": list(ds.sensor_fields), "unit": ds.sensor_unit}}
    per_rec = {k: np.concatenate([x for b, x in zip(test, raw_test) if b.recording == k]) for k in sets.test}
    plaus = {k: int(np.sum(check_inputs(card, x).flagged)) for k, x in per_rec.items()}
    print(f"  (raw model, its plausibility check against the pooled training inputs: {plaus} columns flagged)")

    # ------------------------------------------------------------------ models
    kinds = {"ridge": {}, "lagged-ridge": {}, "mlp": {"groups": 3, "progress": False, "max_epochs": epochs},
             "temporal": {"groups": 3, "progress": False, "max_epochs": epochs}}
    cases = ("raw", "none", "rest", "mocap", "oracle")
    res: dict[str, dict[str, float]] = {}
    skip = cds.window - 1
    print(f"\nheld-out nRMSE (3 targets x 3 segments; {sum(b.n_samples - skip for b in test)} samples after the "
          "calibration stretch):")
    print(f"{'model':13s} {'train s':>8s} {'cpu s':>7s} " + " ".join(f"{c:>8s}" for c in cases)
          + f" {'lag ms':>7s}")
    preds, preds_oracle, models = {}, {}, {}
    for kind, params in kinds.items():
        row: dict[str, float] = {}
        times = []
        for space in ("raw", "calibrated"):
            p = dict(params)
            if space == "calibrated" and kind in ("mlp", "temporal"):
                p.update(AUGMENT_DEFAULTS)
            m = make_regressor(kind, **p)
            d = ds if space == "raw" else cds
            xs, ys = d.xy("train")
            t0, c0 = time.perf_counter(), time.process_time()
            m.fit(xs, ys, validation=d.xy("validation"))
            times.append((time.perf_counter() - t0, time.process_time() - c0))
            for c in (("raw",) if space == "raw" else cases[1:]):
                pred = m.predict(inputs[c])
                met = evaluate(y_test, pred, rate_hz=cds.rate_hz, skip=skip)
                row[c] = met.overall_nrmse
                if c == "mocap":
                    row["lag"] = met.lag_s
                    preds[kind] = pred
                    models[kind] = m
                if c == "oracle":
                    preds_oracle[kind] = pred
        res[kind] = row
        tr = times[1]
        print(f"{kind:13s} {tr[0]:8.1f} {tr[1]:7.1f} " + " ".join(f"{row[c]:8.4f}" for c in cases)
              + f" {1e3 * row['lag']:7.1f}")
    t, r, lr = res["temporal"], res["ridge"], res["lagged-ridge"]
    print(f"\nwith the {args.calibration_s:g}-s mocap calibration: temporal {t['mocap']:.4f} (target <= 0.15), "
          f"temporal/ridge {t['mocap'] / r['mocap']:.3f} (target <= 0.5), temporal/lagged-ridge "
          f"{t['mocap'] / lr['mocap']:.3f} (target < 1), lagged-ridge/ridge {lr['mocap'] / r['mocap']:.3f}, "
          f"lagged-ridge/mlp {lr['mocap'] / res['mlp']['mocap']:.3f} (targets < 1); straight pose only: temporal "
          f"{t['rest']:.4f}, ridge {r['rest']:.4f}; no calibration: temporal {t['none']:.4f} (raw-trained "
          f"{t['raw']:.4f})")
    truth = []
    for b in test:
        rec = sets.test[b.recording]
        truth.append(rec["/truth/q"].resample(b.t_ns - round(rec.metadata["truth"]["clock_offset_s"] * 1e9)))
    tru = evaluate(truth, preds["temporal"], rate_hz=cds.rate_hz, skip=skip)
    print(f"temporal (mocap calibration) against the noiseless truth at the true sensor times: nRMSE "
          f"{tru.overall_nrmse:.4f}, lag {1e3 * tru.lag_s:+.1f} ms")

    # ------------------------------------------------------------------ where the error comes from
    def nr(pred: list[np.ndarray], ref: list[np.ndarray] = y_test) -> float:
        return evaluate(ref, pred, rate_hz=cds.rate_hz, skip=skip).overall_nrmse

    floor = nr(y_test, truth)
    print(f"\nerror budget (held out, nRMSE against the mocap targets unless said): mocap targets against the "
          f"noiseless truth {floor:.4f} (camera noise plus the clock alignment: a floor of every score)")
    for kind in ("ridge", "lagged-ridge", "temporal"):
        d_cal = nr([a - b + y for a, b, y in zip(preds[kind], preds_oracle[kind], y_test)])
        print(f"  {kind:13s} oracle map {res[kind]['oracle']:.4f} -> {args.calibration_s:g}-s map "
              f"{res[kind]['mocap']:.4f}; the two maps' estimates differ by {d_cal:.4f} "
              f"(sqrt(oracle^2 + diff^2) = {np.hypot(res[kind]['oracle'], d_cal):.4f})")
    print(f"  0.5 x ridge = {0.5 * r['mocap']:.4f}: below what the {args.calibration_s:g}-s calibration alone "
          f"costs the temporal model, whatever the model, if that difference stays")

    # ------------------------------------------------------------------ seeds
    seeds = [0] + list(range(1, args.seeds))
    scores = [t["mocap"]]
    p = dict(kinds["temporal"], **AUGMENT_DEFAULTS)
    xs, ys = cds.xy("train")
    for sd in seeds[1:]:
        m = make_regressor("temporal", **p, seed=sd).fit(xs, ys, validation=cds.xy("validation"))
        scores.append(evaluate(y_test, m.predict(inputs["mocap"]), rate_hz=cds.rate_hz, skip=skip).overall_nrmse)
    sc = np.array(scores)
    print(f"\ntemporal, mocap calibration, {sc.size} training seeds: " + ", ".join(f"{v:.4f}" for v in sc)
          + f"; mean {sc.mean():.4f}, spread (max - min) {100 * np.ptp(sc) / sc.mean():.1f} % of the mean "
          f"(target <= 10 %), std {100 * sc.std() / sc.mean():.1f} %")

    # ------------------------------------------------------------------ the model's own lag, clock known
    true_off = {k: r_.metadata["truth"]["clock_offset_s"] for k, r_ in {**sets.train, **sets.test}.items()}
    ds_t = build_dataset(sets.train, holdout=sets.test, fractions=(0.8, 0.2, 0.0), clock_offset_s=true_off)
    cds_t, _ = calibrate_dataset(ds_t, calibration_s=args.calibration_s, lag_normalise=args.lag_normalise)
    test_t = cds_t.blocks_of("test")
    truth_t = []
    for b in test_t:
        rec = sets.test[b.recording]
        truth_t.append(rec["/truth/q"].resample(b.t_ns - round(true_off[b.recording] * 1e9)))
    parts = []
    for kind in ("ridge", "lagged-ridge", "temporal"):
        p = dict(kinds[kind], **(AUGMENT_DEFAULTS if kind == "temporal" else {}))
        m = make_regressor(kind, **p).fit(*cds_t.xy("train"), validation=cds_t.xy("validation"))
        met = evaluate(truth_t, m.predict([b.x for b in test_t]), rate_hz=cds.rate_hz, skip=skip)
        parts.append(f"{kind} {met.overall_nrmse:.4f} / {1e3 * met.lag_s:+.1f} ms")
    print("with every session's true clock offset declared (training and held out), against the noiseless truth "
          "(nRMSE / lag; the lag target is <= 10 ms): " + "; ".join(parts))

    # ------------------------------------------------------------------ inference at batch 1
    from sensing.sensors.export import sliding_windows

    torch.set_num_threads(1)
    lat = {}
    for kind in ("lagged-ridge", "temporal"):
        mod = models[kind].export_module()
        win = torch.as_tensor(sliding_windows(inputs["mocap"][0][:models[kind].window_], models[kind].window_))
        with torch.no_grad():
            ts = torch.jit.trace(mod, win)
            for _ in range(200):
                ts(win)
            dt = []
            c0 = time.process_time()
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                ts(win)
                dt.append(time.perf_counter() - t0)
        lat[kind] = (float(np.median(dt)), (time.process_time() - c0) / args.repeat)
    (tw, tc), (lw, lc) = lat["temporal"], lat["lagged-ridge"]
    print(f"inference at batch 1 (TorchScript, 1 thread, {args.repeat} calls; wall median / process CPU per call; "
          f"on a shared machine the wall time is an upper bound): temporal {1e6 * tw:.1f} / {1e6 * tc:.1f} us per "
          f"sample (target <= 100 us), lagged ridge {1e6 * lw:.1f} / {1e6 * lc:.1f} us (ratio {tw / lw:.2f})")

if __name__ == "__main__":
    main()

"""Sensor regressors on remounted sensors: held-out sessions with fresh calibrations.

Data: :mod:`sensing.sensors.synthetic_sessions` (the 3-segment arm of
:mod:`sensing.sensors.sensorarm`, 3D targets ``(dx, dy, dL)`` per segment, 12 sensors at 200 Hz,
mocap at 120 Hz), where every session draws its own per-channel gain (sign reversed with
probability 0.15), offset, saturation and quadratic term, lag, play-operator hysteresis, drift,
noise level and sensor-clock offset, and the voltages are quantised by a 12-bit ADC: 8 training
sessions of 60 s (80 % / 20 % train / validation time blocks) and 3 held-out sessions of 60 s,
all from ``--seed``.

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
* ``oracle``: each held-out session mapped with a map fitted on all of it with its mocap: not
  something a lab can do, it shows what the calibration stretch costs.

Also: the channels the shift check names in each case (and, for ``rest``, the channels whose
gain is really off: by more than 25 % against the oracle map, or reversed), and the temporal
model against the simulator's noiseless truth at the true sensor times.  Nothing is asserted.
Run: ``python benchmarks/sensor_sessions.py [--threads 1] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def raw_like(raw_blocks: list[Any], block: Any) -> np.ndarray:
    """The raw sensor values of the samples of a calibrated ``block`` (same recording, same stamps)."""
    for rb in raw_blocks:
        if rb.recording == block.recording and rb.t_ns[0] <= block.t_ns[0] <= rb.t_ns[-1]:
            i0 = int(np.searchsorted(rb.t_ns, block.t_ns[0]))
            return rb.x[i0:i0 + block.n_samples]
    raise LookupError(f"no raw block holds {block.recording} at {block.t_ns[0]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--quick", action="store_true", help="4 x 40 s of training, 2 held-out sessions, 30 epochs")
    ap.add_argument("--seed", type=int, default=0, help="seed of the session set")
    ap.add_argument("--calibration-s", type=float, default=10.0, help="calibration stretch with mocap [s]")
    ap.add_argument("--rest-s", type=float, default=3.0, help="the straight pose at the start [s]")
    args = ap.parse_args()

    import torch

    from sensing.sensors.calibration import (
        AUGMENT_DEFAULTS,
        calibrate_dataset,
        fit_channel_map,
        rest_channel_map,
    )
    from sensing.sensors.dataset import build_dataset, sensor_inputs
    from sensing.sensors.export import check_inputs
    from sensing.sensors.metrics import evaluate
    from sensing.sensors.regressors import make_regressor
    from sensing.sensors.session_maps import stretch_clock_offset
    from sensing.sensors.shift import check_shift
    from sensing.sensors.synthetic_sessions import session_set

    torch.set_num_threads(args.threads)
    n_train, dur, n_test, epochs = (4, 40.0, 2, 30) if args.quick else (8, 60.0, 3, 150)
    t0 = time.perf_counter()
    sets = session_set(n_train=n_train, n_test=n_test, duration_s=dur, seed=args.seed)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    offsets = {k: stretch_clock_offset(r, (0.0, args.calibration_s), name=k) for k, r in sets.test.items()}
    ds = build_dataset(sets.train, holdout=sets.test, fractions=(0.8, 0.2, 0.0), clock_offset_s=offsets)
    t_ds = time.perf_counter() - t0
    t0 = time.perf_counter()
    cds, cal = calibrate_dataset(ds, calibration_s=args.calibration_s)
    t_cal = time.perf_counter() - t0
    signs = {k: int(np.sum(np.asarray(r.metadata["truth"]["sign"]) < 0)) for k, r in sets.test.items()}
    print(f"data: {n_train} x {dur:.0f} s training, {n_test} x {dur:.0f} s held out (reversed channels per held-out "
          f"session: {signs}); simulated in {t_sim:.1f} s, dataset in {t_ds:.1f} s, calibration in {t_cal:.1f} s")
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
    oracle = {k: fit_channel_map(ref, [b.x for b in ds.blocks if b.recording == k],
                                 [b.y for b in ds.blocks if b.recording == k], method="oracle") for k in sets.test}
    rest = {}
    for k, rec in sets.test.items():
        t_ns, x, _, _, _ = sensor_inputs(rec, "/sensors/raw", rate_hz=ds.rate_hz, name=k)
        ts = (t_ns - t_ns[0]) * 1e-9
        sel = (ts >= 0.2) & (ts < args.rest_s - 0.2)  # the arm is held straight for the first hold
        rest[k] = rest_channel_map(ref, x[sel], cal.default, y_rest=cal.rest_pose, rate_hz=ds.rate_hz)
    maps = {"none": {k: cal.default for k in sets.test}, "rest": rest, "mocap": dict(cal.holdout_maps),
            "oracle": oracle}
    inputs = {"raw": raw_test}
    inputs.update({c: [m[b.recording].apply(x) for b, x in zip(test, raw_test)] for c, m in maps.items()})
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
    preds = {}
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
        res[kind] = row
        tr = times[1]
        print(f"{kind:13s} {tr[0]:8.1f} {tr[1]:7.1f} " + " ".join(f"{row[c]:8.4f}" for c in cases)
              + f" {1e3 * row['lag']:7.1f}")
    t, r, lr = res["temporal"], res["ridge"], res["lagged-ridge"]
    print(f"\nwith the {args.calibration_s:g}-s mocap calibration: temporal {t['mocap']:.4f} (target <= 0.15), "
          f"temporal/ridge {t['mocap'] / r['mocap']:.3f} (target <= 0.5), temporal/lagged-ridge "
          f"{t['mocap'] / lr['mocap']:.3f}; straight pose only: temporal {t['rest']:.4f}, ridge {r['rest']:.4f}; "
          f"no calibration: temporal {t['none']:.4f} (raw-trained {t['raw']:.4f})")
    truth = []
    for b in test:
        rec = sets.test[b.recording]
        truth.append(rec["/truth/q"].resample(b.t_ns - round(rec.metadata["truth"]["clock_offset_s"] * 1e9)))
    tru = evaluate(truth, preds["temporal"], rate_hz=cds.rate_hz, skip=skip)
    print(f"temporal (mocap calibration) against the noiseless truth at the true sensor times: nRMSE "
          f"{tru.overall_nrmse:.4f}, lag {1e3 * tru.lag_s:+.1f} ms")


if __name__ == "__main__":
    main()

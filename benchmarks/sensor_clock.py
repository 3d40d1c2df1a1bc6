"""Sensor clock offsets with known truth: the lag model against cross-correlation alone.

Data: :mod:`sensing.sensors.synthetic_sessions` (3-segment arm, 12 sensors at 200 Hz, mocap at
120 Hz; every session draws its own sensor calibration, lag, play-operator hysteresis, drift,
noise and sensor-clock offset of 20-300 ms with a random sign), for several seeds.  Per seed:
``--train`` training sessions and ``--test`` held-out sessions of ``--duration`` seconds.

Printed, for both estimators (``build_dataset(..., clock_method="lag-model" | "xcorr")``, i.e.
:func:`sensing.sensors.clock.estimate_clock_offset` with and without ``separate_lag``), run in the
same process:

* **held out**: the offset estimated on each held-out session's first ``--calibration-s``
  seconds with mocap (what ``estimate --calibrate REC:0:10`` does), minus the simulator's true
  offset [ms];
* **in-sample**: the same on the training sessions' training blocks (what ``train-sensor`` does);
* **lag of the estimate** against the simulator's noiseless configuration on the *true* clock,
  for ridge and lagged-input ridge models trained with session calibration on the training
  sessions as aligned by that estimator, on the held-out sessions after their calibration
  stretch (held out; ``--temporal`` adds the temporal model, minutes of CPU);
* the wall time of one stretch's estimate and its ratio to cross-correlation alone (under the
  load of the machine it runs on).

Nothing is asserted.  Run: ``python benchmarks/sensor_clock.py [--seeds 0 1 2] [--quick]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds of the session sets")
    ap.add_argument("--train", type=int, default=6, help="training sessions per seed")
    ap.add_argument("--test", type=int, default=3, help="held-out sessions per seed")
    ap.add_argument("--duration", type=float, default=40.0, help="length of every session [s]")
    ap.add_argument("--calibration-s", type=float, default=10.0, help="calibration stretch with mocap [s]")
    ap.add_argument("--temporal", action="store_true", help="also train the temporal model (slow)")
    ap.add_argument("--quick", action="store_true", help="one seed, 3 training and 2 held-out sessions of 24 s")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.train, args.test, args.duration = args.seeds[:1], 3, 2, 24.0

    from sensing.sensors.calibration import calibrate_dataset
    from sensing.sensors.dataset import build_dataset
    from sensing.sensors.metrics import evaluate
    from sensing.sensors.regressors import make_regressor
    from sensing.sensors.session_maps import stretch_clock_offset
    from sensing.sensors.synthetic_sessions import session_set

    methods = {"lag model": "lag-model", "cross-correlation": "xcorr"}  # build_dataset's clock_method
    kinds = {"ridge": {}, "lagged-ridge": {}}
    if args.temporal:
        import torch

        torch.set_num_threads(1)
        kinds["temporal"] = {"groups": 3, "progress": False, "max_epochs": 60}
    held: dict[str, list[float]] = {m: [] for m in methods}
    own: dict[str, list[float]] = {m: [] for m in methods}
    lags: dict[str, dict[str, list[float]]] = {m: {k: [] for k in kinds} for m in methods}
    wall: dict[str, float] = {m: 0.0 for m in methods}
    print(f"{len(args.seeds)} seed(s) {args.seeds}: {args.train} training + {args.test} held-out sessions of "
          f"{args.duration:g} s each; held-out offsets from a {args.calibration_s:g}-s stretch")
    for seed in args.seeds:
        sets = session_set(n_train=args.train, n_test=args.test, duration_s=args.duration, seed=seed)
        truth = {k: r.metadata["truth"]["clock_offset_s"] for k, r in {**sets.train, **sets.test}.items()}
        for mname, method in methods.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the training offsets differ (one clock each): expected here
                t0 = time.perf_counter()
                offs = {k: stretch_clock_offset(r, (0.0, args.calibration_s), name=k, clock_method=method)
                        for k, r in sets.test.items()}
                wall[mname] += time.perf_counter() - t0
                ds = build_dataset(sets.train, holdout=sets.test, fractions=(0.8, 0.2, 0.0), clock_offset_s=offs,
                                   seed=seed, clock_method=method)
            held[mname] += [1e3 * (offs[k] - truth[k]) for k in sets.test]
            own[mname] += [1e3 * (ds.clock_offsets[k].offset_s - truth[k]) for k in sets.train]
            cds, _ = calibrate_dataset(ds, calibration_s=args.calibration_s)
            test = cds.blocks_of("test")
            true_q = [sets.test[b.recording]["/truth/q"].resample(b.t_ns - round(truth[b.recording] * 1e9))
                      for b in test]
            for kind, params in kinds.items():
                m = make_regressor(kind, **params)
                m.fit(*cds.xy("train"), validation=cds.xy("validation"))
                met = evaluate(true_q, m.predict([b.x for b in test]), rate_hz=cds.rate_hz, skip=cds.window - 1)
                lags[mname][kind].append(1e3 * met.lag_s)
            line = ", ".join(f"{k} {v:+.1f}" for k, v in zip(sets.test, held[mname][-len(sets.test):]))
            print(f"  seed {seed}, {mname:17s}: held-out offset error [ms] {line}", flush=True)

    def span(v: list[float]) -> str:
        a = np.asarray(v)
        return f"{a.min():+6.1f}..{a.max():+6.1f} (mean {a.mean():+5.1f}, rms {np.sqrt(np.mean(a * a)):4.1f})"

    n_stretch = len(args.seeds) * args.test
    print("\nclock offset estimate - truth [ms]:")
    for mname in methods:
        print(f"  {mname:17s} held out ({n_stretch} stretches of {args.calibration_s:g} s): {span(held[mname])}; "
              f"in-sample (training blocks): {span(own[mname])}")
    print("\nlag of the held-out estimate behind the truth on the true clock [ms] (mean over seeds):")
    for mname in methods:
        print(f"  {mname:17s} " + ", ".join(f"{k} {np.mean(v):+.1f} ({min(v):+.1f}..{max(v):+.1f})"
                                           for k, v in lags[mname].items()))
    ratio = wall["lag model"] / max(wall["cross-correlation"], 1e-12)
    print(f"\nwall time per calibration stretch: lag model {wall['lag model'] / n_stretch:.2f} s, cross-correlation "
          f"{wall['cross-correlation'] / n_stretch:.2f} s (ratio {ratio:.1f}x; under load)")


if __name__ == "__main__":
    main()

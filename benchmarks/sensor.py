"""Learned sensor regressors: training time, acceptance metrics and inference speed.

Data: the synthetic sensorised arm (:mod:`sensing.sensors.sensorarm`, 3 segments, 12 sensors at 200 Hz,
mocap at 120 Hz): 8 training sessions of 60 s (seeds 0..7; 80 % / 20 % train / validation time
blocks) and 2 held-out sessions of 60 s (seeds 100, 101), every session with the sensor clock 80 ms
ahead of the mocap clock (one logger: the held-out sessions take the training sessions' offset,
never their own).

Measured, all in this process:

* dataset building (clock offsets by cross-correlation, blocks) and the estimated offsets
  against the simulator's true ones;
* training time of ridge, the lagged-input ridge, the static MLP and the temporal model (one
  correction sub-network per segment)
  with ``--threads`` torch threads (default 1, fastest for these small models when the other
  core is busy; the 2-core target: temporal <= 3 min), wall clock and process CPU time (on a busy
  shared machine the CPU time is what an idle one would take, with one thread);
* on the held-out sessions: overall normalised RMSE, steady / moving split, lag behind the
  truth, and the ratios temporal / ridge (target <= 0.5), temporal / MLP (target <= 0.7),
  temporal / lagged ridge and lagged ridge / ridge and / MLP (targets < 1), temporal lag
  (target <= 10 ms); also the same against the simulator's noiseless truth at the true sensor
  times, which shows what the cross-correlation alignment absorbs;
* inference of the trained temporal model: latency per sample at batch 1 (one window of raw samples in,
  one configuration out) and throughput at batch 1024, for the eager module, TorchScript and
  onnxruntime (1 thread each), with the ratio to eager (target: <= 100 us per sample at
  batch 1 for an export).

Nothing is asserted.  Run: ``python benchmarks/sensor.py [--threads 1] [--quick]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _latency(fn, x, repeat: int) -> tuple[float, float]:
    """Median wall time and mean process CPU time per call [s]."""
    for _ in range(min(50, repeat)):
        fn(x)
    times = []
    c0 = time.process_time()
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), (time.process_time() - c0) / repeat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--quick", action="store_true", help="4 x 40 s of training data, 1 held-out session")
    ap.add_argument("--repeat", type=int, default=2000, help="calls per latency measurement")
    ap.add_argument("--inference-only", action="store_true",
                    help="only the inference figures (a temporal model of the same size trained 2 epochs on 2 x 20 s)")
    args = ap.parse_args()

    import torch

    from sensing.sensors.dataset import build_dataset
    from sensing.sensors.export import onnx_session, save_model, sliding_windows
    from sensing.sensors.metrics import evaluate
    from sensing.sensors.regressors import (
        LaggedRidgeRegressor,
        MLPRegressor,
        RidgeRegressor,
        TemporalRegressor,
    )
    from sensing.sensors.sensorarm import simulate_sensor_arm

    torch.set_num_threads(args.threads)
    n_train, dur, n_hold = (2, 20.0, 1) if args.inference_only else (4, 40.0, 1) if args.quick else (8, 60.0, 2)
    t0 = time.perf_counter()
    def one_clock(rec, offset_s=0.080):  # the session as recorded by one logger: sensor clock = mocap + 80 ms
        from dataclasses import replace

        s = rec["/sensors/raw"]
        shift = round((offset_s - rec.metadata["truth"]["clock_offset_s"]) * 1e9)
        meta = {**rec.metadata, "truth": {**rec.metadata["truth"], "clock_offset_s": offset_s}}
        return type(rec)({**rec.channels, "/sensors/raw": replace(s, t_ns=s.t_ns + shift)}, rec.gaps, meta)

    train = {f"train{i}": one_clock(simulate_sensor_arm(None, dur, seed=i)) for i in range(n_train)}
    held = {f"held{i}": one_clock(simulate_sensor_arm(None, dur, seed=100 + i)) for i in range(n_hold)}
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = build_dataset(train, holdout=held, fractions=(0.8, 0.2, 0.0),
                       **({"clock_offset_s": 0.080} if args.inference_only else {}))
    t_ds = time.perf_counter() - t0
    print(f"data: {n_train} x {dur:.0f} s training, {n_hold} x {dur:.0f} s held out; simulated in {t_sim:.1f} s, "
          f"dataset built in {t_ds:.1f} s")
    errs = []
    for name, rec in {**train, **held}.items():
        errs.append(ds.clock_offsets[name].offset_s - rec.metadata["truth"]["clock_offset_s"])
    errs = np.array(errs) * 1e3
    scores = [o.score for o in ds.clock_offsets.values() if o.source == "estimated"] or [float("nan")]
    print(f"clock offset estimate - truth: mean {errs.mean():+.1f} ms, spread (max - min) {np.ptp(errs):.1f} ms "
          f"(held-out sessions: the training median), scores {min(scores):.3f}..{max(scores):.3f}")

    xs, ys = ds.xy("train")
    val = ds.xy("validation")
    xt, yt = ds.xy("test")
    truth = []
    for b in ds.blocks_of("test"):
        rec = held[b.recording]
        truth.append(rec["/truth/q"].resample(b.t_ns - round(rec.metadata["truth"]["clock_offset_s"] * 1e9)))
    models = {"ridge": RidgeRegressor(), "lagged-ridge": LaggedRidgeRegressor(),
              "mlp": MLPRegressor(groups=3, progress=False), "temporal": TemporalRegressor(groups=3, progress=False)}
    if args.inference_only:
        models = {"temporal": TemporalRegressor(groups=3, max_epochs=2, progress=False)}
    res = {}
    print(f"\n{'model':12s} {'train s':>8s} {'cpu s':>7s} {'epochs':>7s} {'nRMSE':>7s} {'steady':>7s} {'moving':>7s} "
          f"{'lag ms':>7s} | vs noiseless truth at true times: {'nRMSE':>7s} {'lag ms':>7s}")
    for name, m in models.items():
        t0, c0 = time.perf_counter(), time.process_time()
        m.fit(xs, ys, validation=val)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        pred = m.predict(xt)
        met = evaluate(yt, pred, rate_hz=ds.rate_hz, skip=ds.window - 1)
        tru = evaluate(truth, pred, rate_hz=ds.rate_hz, skip=ds.window - 1)
        res[name] = (met, dt)
        ep = f"{m.n_epochs_}/{m.best_epoch_}" if hasattr(m, "n_epochs_") else "-"
        print(f"{name:12s} {dt:8.1f} {dc:7.1f} {ep:>7s} {met.overall_nrmse:7.4f} {met.overall_nrmse_steady:7.4f} "
              f"{met.overall_nrmse_moving:7.4f} {1e3 * met.lag_s:7.1f} | {'':34s}{tru.overall_nrmse:7.4f} "
              f"{1e3 * tru.lag_s:7.1f}")
    if args.inference_only:
        print("(inference only: the figures above are not the benchmark's)")
    else:
        t, r, p, lr = res["temporal"][0], res["ridge"][0], res["mlp"][0], res["lagged-ridge"][0]
        print(f"\nratios: temporal/ridge {t.overall_nrmse / r.overall_nrmse:.3f} (target <= 0.5), temporal/mlp "
              f"{t.overall_nrmse / p.overall_nrmse:.3f} (target <= 0.7), temporal/lagged-ridge "
              f"{t.overall_nrmse / lr.overall_nrmse:.3f}, lagged-ridge/ridge {lr.overall_nrmse / r.overall_nrmse:.3f}, "
              f"lagged-ridge/mlp {lr.overall_nrmse / p.overall_nrmse:.3f} (targets < 1); temporal lag {1e3 * t.lag_s:+.1f} ms "
              f"(target |lag| <= 10 ms); temporal training {res['temporal'][1]:.0f} s with {args.threads} thread(s) "
              "(target <= 180 s)")

    # ------------------------------------------------------------------ inference
    torch.set_num_threads(1)
    tcn = models["temporal"]
    W, C = tcn.window_, tcn.n_features_in_
    x = xt[0]
    win1 = sliding_windows(x[:W], W)
    win_b = sliding_windows(x[: W + 1023], W)
    eager = tcn.export_module()
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "model"
        from sensing.sensors.export import model_card

        save_model(tcn, folder, model_card(tcn, ds))
        from sensing.sensors.export import load_torchscript

        ts = load_torchscript(folder)
        sess = onnx_session(folder, threads=1)

        def run_eager(a):
            with torch.no_grad():
                return eager(torch.from_numpy(a))

        def run_ts(a):
            with torch.no_grad():
                return ts(torch.from_numpy(a))

        def run_onnx(a):
            return sess.run(None, {"sensors": a})

        print(f"\ninference of the temporal model (window {W} x {C}, 1 thread), median of {args.repeat} calls:")
        print(f"{'':12s} {'batch 1 [us/sample]':>20s} {'(CPU us)':>9s} {'batch 1024 [samples/s]':>24s} "
              f"{'vs eager (b1)':>14s}")
        base = None
        from sensing.sensors.features import temporal_modules

        class Unfused(torch.nn.Module):
            """The export before the fused module: normalisation, base and first layers as separate operators."""

            def __init__(self) -> None:
                super().__init__()
                self.feat = temporal_modules()["WindowFeatures"](tcn.module_, W, tcn.delays)
                for name, v in (("xm", tcn.x_mean_), ("xs", 1.0 / tcn.x_scale_), ("ym", tcn.y_mean_),
                                ("ys", tcn.y_scale_)):
                    self.register_buffer(name, torch.as_tensor(v, dtype=torch.float32))

            def forward(self, a: torch.Tensor) -> torch.Tensor:
                return self.feat(((a - self.xm) * self.xs).transpose(1, 2))[:, :, -1] * self.ys + self.ym

        with torch.no_grad():
            old_ts = torch.jit.trace(Unfused().eval(), torch.from_numpy(win1))
            gap = float(np.max(np.abs(old_ts(torch.from_numpy(win_b)).numpy() - ts(torch.from_numpy(win_b)).numpy())))
        print(f"fused export against the unfused one: max |difference| {gap:.2e} (target units, float32)")

        def run_old_ts(a):
            with torch.no_grad():
                return old_ts(torch.from_numpy(a))

        for label, fn in (("eager", run_eager), ("TorchScript", run_ts), ("onnxruntime", run_onnx),
                          ("unfused TS", run_old_ts)):
            l1, c1 = _latency(fn, win1, args.repeat)
            lb, _ = _latency(fn, win_b, max(20, args.repeat // 50))
            base = l1 if base is None else base
            print(f"{label:12s} {1e6 * l1:20.1f} {1e6 * c1:9.1f} {1024 / lb:24.0f} {base / l1:13.2f}x")
    print("target: <= 100 us per sample at batch 1 (exported model, CPU); on a shared machine the wall time is an "
          "upper bound and the process CPU time what an idle core would take")


if __name__ == "__main__":
    main()

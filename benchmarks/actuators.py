"""Actuator-only identification speed: one 81-s, 6-channel, 100 Hz record through ``fit_actuators``.

The problem: six actuators ``alpha_j / (gamma_j s + 1)^2`` with dead times 0.37-0.41 s (like real
servos), random-step commands at 50 Hz (a new level every 0.2-1.5 s), outputs at 100 Hz with 1 %
white noise; the default grids (41 time constants 0-0.5 s, 51 dead times 0-1 s), offset fitted,
refinement and standard errors included: what ``softarm fit-actuators`` runs.

Measured, in this process: the fit (best of ``--repeat``), and the same fit through the code this
module replaced (the event-by-event recursion of the filter, one pass per dead time), loaded from
the last git revision that still had it; their ratio, and the largest difference of their
estimates in units of the fit's own standard errors.  With ``--profile`` the new fit runs under
cProfile and its top entries are printed.  Target on the 2-core machine: <= 2 s.  Nothing is asserted.

Candidates (:mod:`sysid.identify.actuator_models`), in the same process: every candidate fitted on
the first 70 % of the same record and scored on the last 30 %, with its fit time summed over the
six channels and its ratio to the linear model's (target: a few seconds for all).  Then a second
record drawn under the seed with what real valves and servos vary: per channel, fill and vent
constants 1-5x apart, a slew limit, a falling pressure gain (Hammerstein) or none of them, each
with 1 % noise; its table gives each candidate's in-sample and held-out fit % and the chosen one.

Real servos (``--hsa FOLDER``, the TU Delft HSA experiments folder): goal -> measured position of
four Dynamixel servos, each candidate's held-out fit on the last 30 % of one run, and carried to
the whole of another run (held out entire) with a shared offset and with increments from each
run's first output.

Run: ``python benchmarks/actuators.py [--repeat 3] [--profile] [--no-baseline] [--no-candidates] [--hsa DIR]``.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import pstats
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np

from sysid.identify import actuator

ROOT = Path(__file__).resolve().parents[1]
MODULE = "sysid/identify/actuator.py"


def synthetic_record(seed: int = 0, duration: float = 81.0, m: int = 6
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``(t, y, t_u, u, truth)``: random-step commands through the actuator model plus 1 % noise."""
    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    u = np.empty((t_u.size, m))
    for j in range(m):
        edges = np.cumsum(rng.uniform(0.2, 1.5, 200))
        levels = rng.uniform(-1.0, 1.0, edges.size + 1) * 800.0
        u[:, j] = levels[np.searchsorted(edges, t_u)]
    truth = {"gain": rng.uniform(0.8, 1.2, m), "gamma": rng.uniform(0.05, 0.2, m),
             "dead_time": rng.uniform(0.37, 0.41, m), "offset": rng.uniform(-5, 5, m)}
    t = np.arange(0.0, duration, 0.01)
    x = actuator.filter_commands(t, t_u, u, truth["gamma"], truth["dead_time"])
    y = truth["gain"] * x + truth["offset"]
    y = y + rng.normal(size=y.shape) * 0.01 * np.std(y, axis=0)
    return t, y, t_u, u, truth


def baseline_module() -> ModuleType | None:
    """The replaced implementation, from the newest git revision whose module lacks ``_query_times``."""
    try:
        revs = subprocess.run(["git", "log", "--format=%H", "--", MODULE], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.split()
        for rev in revs:
            src = subprocess.run(["git", "show", f"{rev}:{MODULE}"], cwd=ROOT, capture_output=True, text=True,
                                 check=True).stdout
            if "_query_times" not in src and "_recurse" in src:
                break
        else:
            return None
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "actuator_baseline.py"
    # the helpers it imports have since moved: sysid._validation is now sysid.checks
    path.write_text(src.replace("sysid._validation", "sysid.checks"), encoding="utf-8")
    spec = importlib.util.spec_from_file_location("actuator_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules["actuator_baseline"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def run(fit_fn, rec) -> tuple[float, object]:
    t, y, t_u, u, _ = rec
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_fn(t, y, t_u, u, gamma_grid=np.linspace(0.0, 0.5, 41),
                     dead_time_grid=np.linspace(0.0, 1.0, 51), offset=True)
    return time.perf_counter() - t0, fit


def nonlinear_record(seed: int = 1, duration: float = 81.0, m: int = 6
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """``(t, y, t_u, u, effects)``: per channel, one effect drawn at random, simulated exactly, 1 % noise."""
    from sysid.identify.actuator_models import simulate_actuator

    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    t = np.arange(0.0, duration, 0.01)
    u = np.empty((t_u.size, m))
    y = np.empty((t.size, m))
    effects = []
    for j in range(m):
        edges = np.cumsum(rng.uniform(0.2, 1.5, 200))
        u[:, j] = rng.uniform(0.0, 900.0, edges.size + 1)[np.searchsorted(edges, t_u)]
        g, dead = rng.uniform(0.05, 0.2), rng.uniform(0.02, 0.4)
        kind = ("none", "asymmetric", "slew", "hammerstein")[j % 4]
        kw = {"gamma_rise": g, "dead_time": dead}
        v = u[:, j]
        if kind == "asymmetric":
            kw["gamma_fall"] = g * rng.uniform(1.0, 5.0)
        elif kind == "slew":
            kw["rate"] = rng.uniform(300.0, 1500.0)
        elif kind == "hammerstein":
            v = 900.0 * (1.0 - np.exp(-v / rng.uniform(300.0, 900.0)))
        x = simulate_actuator(t, t_u, v, **kw)
        y[:, j] = rng.uniform(0.8, 1.2) * x + rng.uniform(-5, 5)
        y[:, j] += rng.normal(size=t.size) * 0.01 * np.std(y[:, j])
        effects.append(kind + "".join(f" {k}={v:.3g}" for k, v in kw.items()))
    return t, y, t_u, u, effects


def candidates(rec, label: str) -> None:
    """Fit every candidate on the first 70 %, score on the last 30 %; print times, ratios and fits."""
    from sysid.identify.actuator_models import MODEL_KINDS, fit_actuator_models

    t, y, t_u, u = rec[:4]
    split = float(t[0] + 0.7 * (t[-1] - t[0]))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit_actuator_models([(t, y, t_u, u)], splits=[split])
    total = time.perf_counter() - t0
    secs = {k: sum(c[k].seconds for c in res.candidates) for k in MODEL_KINDS}
    print(f"{label}: all candidates {total:.2f} s in all; per candidate (6 channels):")
    for k in MODEL_KINDS:
        print(f"  {k:12s} {secs[k]:.2f} s, ratio to linear {secs[k] / secs['linear']:.2f}")
    print("  fit % per channel, in-sample / held-out (last 30 %):")
    for j, c in enumerate(res.candidates):
        row = ", ".join(f"{k} {c[k].in_sample_fit_percent:.2f}/{c[k].held_out_fit_percent:.2f}" for k in MODEL_KINDS)
        print(f"  channel {j}: {row}; chosen {res.chosen[j]}")


def hsa(folder: Path) -> None:
    """Real servos: held-out fit of every candidate within a run and carried to another run."""
    from sensing.io.hsa import read_hsa
    from sysid.identify.actuator_models import MODEL_KINDS, fit_actuator_models

    def load(name: str):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec = read_hsa(folder / name)
        g, p = rec["servo/goal_position"], rec["servo/present_position"]
        t = (g.t_ns - g.t_ns[0]) * 1e-9
        return t, p.values, t, g.values

    kw = {"gamma_grid": np.linspace(0.0, 0.3, 16), "dead_time_grid": np.arange(0.0, 0.8, 0.04)}
    cases = [("20221012_103309 (twisting), last 30 % held out", ["20221012_103309"], None),
             ("20221011_174514 -> all of 20221012_101903 held out", ["20221011_174514", "20221012_101903"],
              [np.inf, -np.inf]),
             ("20221012_101903 -> all of 20221012_153814 held out", ["20221012_101903", "20221012_153814"],
              [np.inf, -np.inf])]
    for label, names, splits in cases:
        recs = [load(n) for n in names]
        sp = splits or [float(0.7 * recs[0][0][-1])]
        for inc in (False, True):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = fit_actuator_models(recs, splits=sp, increments=inc, initial="output" if inc else "command", **kw)
            mode = "increments, at rest at the first output" if inc else "shared offset"
            print(f"HSA servos, {label}, {mode} ({time.perf_counter() - t0:.1f} s): held-out fit % per motor")
            for k in MODEL_KINDS:
                ho = [c[k].held_out_fit_percent for c in res.candidates]
                ins = [c[k].in_sample_fit_percent for c in res.candidates]
                print(f"  {k:12s} held-out {np.round(ho, 2).tolist()}  (in-sample {np.round(ins, 2).tolist()})")
            print(f"  chosen {list(res.chosen)}; saturating rate "
                  f"{[round(c['saturating'].model.rate, 1) for c in res.candidates]} tick/s")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--no-candidates", action="store_true")
    ap.add_argument("--hsa", type=Path, default=None, help="TU Delft HSA experiments folder (real servos)")
    args = ap.parse_args(argv)
    rec = synthetic_record()
    truth = rec[4]
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        run(actuator.fit_actuators, rec)
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(18)
    best, fit = min((run(actuator.fit_actuators, rec) for _ in range(max(args.repeat, 1))), key=lambda r: r[0])
    print(f"fit_actuators, 6 channels x 81 s at 100 Hz, 41 x 51 grid + refinement: {best:.2f} s (best of "
          f"{args.repeat})")
    for key in ("gain", "gamma", "dead_time"):
        z = (getattr(fit, key) - truth[key]) / getattr(fit, f"{key}_std")
        print(f"  {key}: |estimate - truth| / std = {np.round(np.abs(z), 2).tolist()}")
    print(f"  in-sample fit % = {np.round(fit.fit_percent, 2).tolist()}")
    if not args.no_candidates:
        candidates(rec, "candidates on the same record (linear truth)")
        nl = nonlinear_record()
        print("nonlinear record (seed 1): " + "; ".join(f"{j}: {e}" for j, e in enumerate(nl[4])))
        candidates(nl, "candidates on the nonlinear record")
    if args.hsa is not None:
        hsa(args.hsa)
    if args.no_baseline:
        return 0
    old = baseline_module()
    if old is None:
        print("baseline: no git revision with the replaced implementation found; skipped")
        return 0
    t_old, fit_old = run(old.fit_actuators, rec)
    print(f"replaced implementation (event-by-event recursion), same record and grids: {t_old:.2f} s; "
          f"ratio {t_old / best:.0f}x")
    for key in ("gain", "gamma", "dead_time"):
        d = np.abs(getattr(fit, key) - getattr(fit_old, key)) / getattr(fit, f"{key}_std")
        print(f"  {key}: largest |new - replaced| / std = {float(np.max(d)):.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

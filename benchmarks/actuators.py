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

Run: ``python benchmarks/actuators.py [--repeat 3] [--profile] [--no-baseline]``.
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


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--no-baseline", action="store_true")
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

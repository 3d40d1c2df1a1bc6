"""Simulator speed and accuracy: softarm's compiled Rodas4 against scipy Radau on a numpy model.

The problem: 001's five-segment arm (``arm_001()``), 10 s, a 600-tick step on all actuators at
0.5 s (commands at 66.7 Hz, zero-order held), output at 1 kHz.

Measured, all in this process unless said otherwise:

* numba compile time of the kernels from scratch and the first-call time with the on-disk cache
  (each in a fresh subprocess with its own cache folder, so this run's cache is untouched);
* one simulation (best and median of ``--repeat`` warm runs): wall time, simulated seconds per
  wall second, integrator statistics;
* a batch of ``--batch`` parameter sets (stiffness, damping, gains and time constants each scaled
  by an independent uniform factor in [0.7, 1.3], seed 0) with 1 and 2 worker threads: wall time
  and aggregate simulated seconds per wall second;
* the baseline: :func:`scipy.integrate.solve_ivp` (``method="Radau"``, same rtol/atol) on a
  straightforward per-call numpy right-hand side (:class:`sysid.model.planar.PlanarPCC` forward dynamics
  plus the filter states), restarted at the command change; the time ratio baseline / softarm;
* accuracy of both against a tight reference (the same scipy Radau baseline at rtol 1e-10,
  atol 1e-12);
* the same single-run comparison for random steps (a new level in [0, 900] ticks every 0.1 s,
  100 command changes in 10 s, seed 1), where every change is a break for both integrators.

softarm's times include the outputs at all 10,001 samples (accelerations, efforts, generalised
forces); the baseline only interpolates its states there.

Targets on the 2-core machine: one 10-s simulation <= 0.1 s; a batch of 256 >= 1,000 simulated
seconds per wall second.  Nothing is asserted.

Run: ``python benchmarks/simulate.py [--batch 256] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from sysid.model.params import ArmParams, arm_001
from sysid.model.planar import PlanarPCC
from sysid.simulate.integrator import random_steps, simulate, simulate_batch, step_commands

REPO = Path(__file__).resolve().parents[1]
DURATION = 10.0
RTOL, ATOL = 1e-6, 1e-8

_FIRST_CALL = """
import time
t0 = time.perf_counter()
from sysid.model.params import arm_001
from sysid.simulate.integrator import simulate, step_commands
t1 = time.perf_counter()
t_u, u = step_commands(600.0, t_step=0.5, duration=1.0)
simulate(arm_001(), t_u, u)
print(f"{t1 - t0:.3f} {time.perf_counter() - t1:.3f}")
"""


def first_call_times() -> tuple[float, float, float]:
    """(import time, first call with an empty cache, first call with a warm cache) [s]."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(REPO)}
        out = []
        for _ in range(2):
            res = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True, text=True,
                                 check=True, cwd=REPO)
            out.append([float(x) for x in res.stdout.split()])
    return out[1][0], out[0][1], out[1][1]


def numpy_baseline(params: ArmParams, t_u: np.ndarray, u: np.ndarray, t_out: np.ndarray, rtol: float,
                   atol: float) -> tuple[np.ndarray, int]:
    """scipy Radau on a per-call numpy right-hand side, restarted at every command change."""
    model = PlanarPCC(params)
    n, m = params.n_segments, params.n_actuators
    gain, gamma = params.actuation.gain, params.actuation.gamma

    def rhs(t: float, y: np.ndarray, uc: np.ndarray) -> np.ndarray:
        q, qd, x1, x2 = y[:n], y[n:2 * n], y[2 * n:2 * n + m], y[2 * n + m:]
        return np.concatenate([qd, model.forward_dynamics(q, qd, gain * x2), (uc - x1) / gamma, (x1 - x2) / gamma])

    change = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], change])
    edges = np.concatenate([t_u[starts], [t_out[-1]]])
    y = np.concatenate([np.zeros(2 * n), u[0], u[0]])
    out = np.empty((t_out.size, y.size))
    nfev = 0
    for k, i0 in enumerate(starts):
        ta, tb = edges[k], edges[k + 1]
        sel = (t_out >= ta) & ((t_out < tb) | (k == starts.size - 1))
        sol = solve_ivp(rhs, (ta, tb), y, method="Radau", rtol=rtol, atol=atol, dense_output=True, args=(u[i0],))
        out[sel] = sol.sol(t_out[sel]).T
        y = sol.y[:, -1]
        nfev += sol.nfev
    return out, nfev


def perturbed(base: ArmParams, count: int, seed: int = 0) -> list[ArmParams]:
    """``count`` copies of ``base`` with each parameter scaled by U(0.7, 1.3)."""
    rng = np.random.default_rng(seed)
    m = base.n_actuators
    return [
        base.replace(
            stiffness=base.stiffness * rng.uniform(0.7, 1.3),
            damping=base.damping * rng.uniform(0.7, 1.3),
            actuation_gain=base.actuation.gain * rng.uniform(0.7, 1.3, m),
            actuation_gamma=base.actuation.gamma * rng.uniform(0.7, 1.3, m),
        )
        for _ in range(count)
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256, help="parameter sets in the batch run")
    ap.add_argument("--repeat", type=int, default=5, help="timed repetitions of the single run")
    args = ap.parse_args(argv)

    print(f"softarm simulator benchmark: 001 arm, {DURATION:g} s, 600-tick step at 0.5 s, 1 kHz output, "
          f"rtol={RTOL:g}, atol={ATOL:g}; {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}")
    t_import, t_cold, t_warm = first_call_times()
    print(f"numba: first call with an empty cache {t_cold:.2f} s (compile), with the on-disk cache "
          f"{t_warm:.2f} s (import of sysid.simulate.integrator {t_import:.2f} s)")

    params = arm_001()
    t_u, u = step_commands(600.0, t_step=0.5, duration=DURATION)
    t_compile = time.perf_counter()
    res = simulate(params, t_u, u, rtol=RTOL, atol=ATOL)  # warm-up (loads or compiles the kernels)
    t_compile = time.perf_counter() - t_compile
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = simulate(params, t_u, u, rtol=RTOL, atol=ATOL)
        times.append(time.perf_counter() - t0)
    best, med = min(times), float(np.median(times))
    print(f"\nwarm-up call in this process: {t_compile:.2f} s")
    print(f"single run: best {best * 1e3:.1f} ms, median {med * 1e3:.1f} ms  ->  {DURATION / best:.0f} simulated s "
          f"per wall s (target: <= 100 ms)")
    print(f"  stats: {dict(res.stats)}")

    plist = perturbed(params, args.batch)
    simulate_batch(plist[:2], t_u, u, n_workers=2)  # warm the thread path
    for derived, label in ((True, "all outputs"), (False, "states only (derived=False)")):
        for workers in (1, 2):
            t0 = time.perf_counter()
            simulate_batch(plist, t_u, u, rtol=RTOL, atol=ATOL, n_workers=workers, derived=derived)
            wall = time.perf_counter() - t0
            print(f"batch of {args.batch}, {workers} worker(s), {label}: {wall:.2f} s  ->  "
                  f"{args.batch * DURATION / wall:.0f} simulated s per wall s (target: >= 1000)")

    t_out = res.t
    t0 = time.perf_counter()
    base_y, base_nfev = numpy_baseline(params, t_u, u, t_out, RTOL, ATOL)
    t_base = time.perf_counter() - t0
    print(f"\nbaseline scipy Radau + numpy model, same tolerances: {t_base:.2f} s ({base_nfev} right-hand "
          f"sides)  ->  softarm is {t_base / best:.0f}x faster")
    t0 = time.perf_counter()
    ref, ref_nfev = numpy_baseline(params, t_u, u, t_out, 1e-10, 1e-12)
    t_ref = time.perf_counter() - t0
    n = params.n_segments
    q_scale = float(np.max(np.abs(ref[:, :n])))
    err_soft = float(np.max(np.abs(res.q - ref[:, :n])))
    err_base = float(np.max(np.abs(base_y[:, :n] - ref[:, :n])))
    tight = simulate(params, t_u, u, rtol=1e-10, atol=1e-12)
    err_tight = float(np.max(np.abs(tight.q - ref[:, :n])))
    print(f"accuracy vs scipy Radau at rtol 1e-10 ({t_ref:.1f} s, {ref_nfev} right-hand sides), max |q error| "
          f"over 10 s (|q| <= {q_scale:.3f} rad):")
    print(f"  softarm Rodas4 rtol {RTOL:g}: {err_soft:.2e} rad   scipy Radau rtol {RTOL:g}: {err_base:.2e} rad   "
          f"softarm Rodas4 rtol 1e-10: {err_tight:.2e} rad ({tight.stats['steps']} steps)")

    t_u, u = random_steps(DURATION, 66.7, 0.1, 0.0, 900.0, params.n_actuators, seed=1)
    res = simulate(params, t_u, u, rtol=RTOL, atol=ATOL)
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = simulate(params, t_u, u, rtol=RTOL, atol=ATOL)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    base_y, base_nfev = numpy_baseline(params, t_u, u, res.t, RTOL, ATOL)
    t_base = time.perf_counter() - t0
    ref, _ = numpy_baseline(params, t_u, u, res.t, 1e-10, 1e-12)
    print(f"\nrandom steps every 0.1 s: softarm best {min(times) * 1e3:.1f} ms ({res.stats['steps']} steps), "
          f"baseline {t_base:.2f} s ({base_nfev} right-hand sides)  ->  softarm is {t_base / min(times):.0f}x faster")
    print(f"  max |q error| vs rtol 1e-10 reference: softarm {np.max(np.abs(res.q - ref[:, :n])):.2e} rad, "
          f"baseline {np.max(np.abs(base_y[:, :n] - ref[:, :n])):.2e} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Spatial simulator speed and accuracy: compiled Rosenbrock-W against the earlier Rodas4 and scipy Radau.

The problem: a SoPrA-like hanging trunk, 3 segments with 3 chambers each (9 commands, 9 generalised
coordinates, 36 states), 10 s of random pressure steps (a new level in [0, 0.5] bar on every chamber
every 0.5 s), output at 100 Hz.  What a real set-up varies is drawn at random under the seed: segment
lengths, masses, bending and elongation stiffness and damping each scaled by an independent uniform
factor in [0.8, 1.2], the chamber filter time constant in [0.02, 0.08] s.

Measured, all in this process:

* first call (numba compile, or load from the on-disk cache) of each integrator;
* per drawn arm, interleaved over ``--repeat`` warm runs (best wall and CPU time): the default
  (ROS34PW2 with a kept Jacobian on the lean model, the default tolerances) and the baseline (the
  earlier path: Rodas4, a fresh difference Jacobian every step, rtol 1e-6, atol 1e-8), their time
  ratio, and each one's largest ``q`` error over the 10 s against a tight run (Rodas4, rtol 1e-10);
* the same arm with one change at a time from the default: a fresh Jacobian every step, ROS34PW3,
  Rodas4 at the default tolerances, a looser tolerance (``--loose``: rtol, atol) -- time ratio to
  the default and ``q`` error;
* a batch of ``--batch`` runs (the drawn arms under fresh random commands) through
  :func:`sysid.simulate.spatial.simulate_spatial_batch` on all cores and on one: simulated seconds
  per wall second (the one-core figure is the per-core throughput);
* the scipy baseline: :func:`scipy.integrate.solve_ivp` (``method="Radau"``, rtol 1e-6) on a
  per-call numpy right-hand side over the first ``--baseline-s`` simulated seconds: time ratio per
  simulated second, and the largest ``q`` difference from the default run against the motion.

Nothing here is fitted, so there is no held-out/in-sample split; every figure is for the drawn arms.
Targets: 10 s of a 3-segment 3D arm <= 0.1 s on one core; a batch >= 1,000 simulated s per wall s;
a ``q`` error <= 1e-5 m over 10 s at the default tolerances.  Nothing is asserted.

Run: ``python benchmarks/simulate_spatial.py [--arms 3] [--repeat 3] [--seed 0] [--batch 8]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.integrate import solve_ivp

from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams, sopra_like
from sysid.simulate.spatial import DEFAULT_ATOL, DEFAULT_RTOL, simulate_spatial, simulate_spatial_batch

DURATION = 10.0
RTOL, ATOL = 1e-6, 1e-8  # the baseline's tolerances (the earlier defaults) and the scipy baseline's
BASELINE = {"method": "rodas4", "rtol": RTOL, "atol": ATOL}


def draw_arm(rng: np.random.Generator) -> SpatialArmParams:
    """A SoPrA-like 3-segment arm with its physical parameters scaled at random."""
    base = sopra_like(3)

    def f() -> np.ndarray:
        return rng.uniform(0.8, 1.2, size=3)

    return base.replace(
        lengths=base.lengths * f(), masses=base.masses * f(), bending_stiffness=base.bending_stiffness * f(),
        elongation_stiffness=base.elongation_stiffness * f(), bending_damping=base.bending_damping * f(),
        elongation_damping=base.elongation_damping * f(),
        actuation_gamma=np.full(9, rng.uniform(0.02, 0.08)),
    )


def commands(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    t_u = np.arange(0.0, DURATION, 0.5)
    return t_u, rng.uniform(0.0, 0.5, size=(t_u.size, 9))


def baseline(p: SpatialArmParams, t_u: np.ndarray, u: np.ndarray, t_stop: float, t_out: np.ndarray) -> np.ndarray:
    """scipy Radau on the numpy model, restarted at every command change; ``q`` at ``t_out``."""
    model = SpatialPCC(p)
    nq, m = p.n_q, p.n_actuators
    gain, gamma = p.actuation.gain, p.actuation.gamma
    y = np.zeros(2 * nq + 2 * m)
    y[2 * nq:] = np.tile(u[0], 2)
    brk = np.append(t_u[t_u < t_stop], t_stop)
    out = []
    for k, (a, b) in enumerate(zip(brk[:-1], brk[1:])):
        uc = u[k]

        def rhs(_t: float, x: np.ndarray, uc: np.ndarray = uc) -> np.ndarray:
            qdd = model.forward_dynamics(x[:nq], x[nq:2 * nq], gain * x[2 * nq + m:])
            x1, x2 = x[2 * nq:2 * nq + m], x[2 * nq + m:]
            return np.concatenate([x[nq:2 * nq], qdd, (uc - x1) / gamma, (x1 - x2) / gamma])

        sol = solve_ivp(rhs, (a, b), y, method="Radau", rtol=RTOL, atol=ATOL, dense_output=True)
        sel = t_out[(t_out >= a) & ((t_out < b) | (b == t_stop))]
        out.append(sol.sol(sel).T[:, :nq])
        y = sol.y[:, -1]
    return np.concatenate(out)


def timed(p: SpatialArmParams, t_u: np.ndarray, u: np.ndarray, **kw: object) -> tuple[float, float, object]:
    """Wall and CPU seconds of one 10-s run, and the run."""
    t1, c1 = time.perf_counter(), time.process_time()
    res = simulate_spatial(p, t_u, u, DURATION, **kw)
    return time.perf_counter() - t1, time.process_time() - c1, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=3, help="arms drawn at random")
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per arm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-s", type=float, default=0.5, help="simulated seconds of the scipy baseline")
    ap.add_argument("--loose", type=float, nargs=2, default=(1e-4, 1e-5), help="a looser rtol, atol compared")
    ap.add_argument("--batch", type=int, default=8, help="runs in the batch measurement")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    arms = [draw_arm(rng) for _ in range(args.arms)]
    cmds = [commands(rng) for _ in range(args.arms)]
    for label, kw in (("default (ros34pw2)", {}), ("baseline (rodas4)", BASELINE)):
        t0 = time.perf_counter()
        simulate_spatial(arms[0], *cmds[0], 1.0, **kw)
        print(f"first call, {label} (compile or cache load + 1 s simulated): {time.perf_counter() - t0:.2f} s")
    print(f"seed {args.seed}; 3 segments x 3 chambers; {DURATION:g} s; output 100 Hz; default rtol "
          f"{DEFAULT_RTOL:g}, atol {DEFAULT_ATOL:g}; baseline rodas4 rtol {RTOL:g}, atol {ATOL:g}")
    variants = {
        "jacobian_every=1": {"jacobian_every": 1},
        "ros34pw3": {"method": "ros34pw3"},
        "rodas4, default tolerances": {"method": "rodas4"},
        f"rtol {args.loose[0]:g}, atol {args.loose[1]:g}": {"rtol": args.loose[0], "atol": args.loose[1]},
    }
    worst = 0.0
    for k, (p, (t_u, u)) in enumerate(zip(arms, cmds)):
        tight = simulate_spatial(p, t_u, u, DURATION, method="rodas4", rtol=1e-10, atol=1e-12).q
        size = np.abs(tight).max()
        wall: dict[str, list[float]] = {"default": [], "baseline": []}
        cpu: dict[str, list[float]] = {"default": [], "baseline": []}
        runs = {}
        for _ in range(args.repeat):
            for mode, kw in (("default", {}), ("baseline", BASELINE)):
                w, c, runs[mode] = timed(p, t_u, u, **kw)
                wall[mode].append(w)
                cpu[mode].append(c)
        res = runs["default"]
        best = min(wall["default"])
        err = np.abs(res.q - tight).max()
        worst = max(worst, err)
        st = dict(res.stats)
        print(f"arm {k}: default 10 s in best {best * 1e3:.1f} ms wall, {min(cpu['default']) * 1e3:.1f} ms CPU "
              f"({DURATION / best:.0f} simulated s per wall s); steps {st['steps']}, rejected {st['rejected']}, "
              f"rhs {st['rhs_evaluations']}, jacobians {st['jacobian_evaluations']}; "
              f"max |q - q_tight| = {err:.1e} m (motion {size:.2e} m)")
        sb = runs["baseline"].stats
        print(f"        baseline rodas4 rtol {RTOL:g}: best {min(wall['baseline']) * 1e3:.1f} ms wall, "
              f"{min(cpu['baseline']) * 1e3:.1f} ms CPU -> ratio baseline/default wall "
              f"{min(wall['baseline']) / best:.1f}x, CPU {min(cpu['baseline']) / min(cpu['default']):.1f}x; steps "
              f"{sb['steps']}, rhs {sb['rhs_evaluations']}; max |q - q_tight| = "
              f"{np.abs(runs['baseline'].q - tight).max():.1e} m")
        for label, kw in variants.items():
            times = []
            for _ in range(args.repeat):
                _, c, run = timed(p, t_u, u, **kw)
                times.append(c)
            print(f"        {label}: best {min(times) * 1e3:.1f} ms CPU ({min(times) / min(cpu['default']):.2f}x "
                  f"the default), steps {run.stats['steps']}, jacobians {run.stats['jacobian_evaluations']}, "
                  f"max |q - q_tight| = {np.abs(run.q - tight).max():.1e} m")
        t_out = res.t[res.t <= args.baseline_s + 1e-12]
        t1 = time.perf_counter()
        ref = baseline(p, t_u, u, args.baseline_s, t_out)
        t_base = time.perf_counter() - t1
        per_s_ours = best / DURATION
        per_s_base = t_base / args.baseline_s
        dev = np.abs(res.q[: t_out.size] - ref).max()
        print(f"        scipy Radau + numpy model: {per_s_base:.2f} wall s per simulated s -> ratio "
              f"scipy/default {per_s_base / per_s_ours:.0f}x; max |q - q_scipy| over {args.baseline_s:g} s = "
              f"{dev:.2e} m (motion {np.abs(ref).max():.2e} m; scipy's own error at rtol {RTOL:g} included)")
    print(f"largest default q error over the arms: {worst:.1e} m (target <= 1e-5 m)")
    if args.batch > 0:
        b_arms = [arms[i % len(arms)] for i in range(args.batch)]
        b_u = np.stack([commands(rng)[1] for _ in range(args.batch)])
        t_u = cmds[0][0]
        sim = args.batch * DURATION
        for label, kw in (("default", {}), ("baseline", BASELINE)):
            t1 = time.perf_counter()
            simulate_spatial_batch(b_arms, t_u, b_u, DURATION, workers=1, **kw)
            serial = time.perf_counter() - t1
            t1 = time.perf_counter()
            simulate_spatial_batch(b_arms, t_u, b_u, DURATION, **kw)
            par = time.perf_counter() - t1
            print(f"batch of {args.batch} x 10 s, {label}: {sim / par:.1f} simulated s per wall s on "
                  f"{os.cpu_count()} cores, {sim / serial:.1f} on one (ratio {serial / par:.2f}x)")


if __name__ == "__main__":
    main()

"""Spatial simulator speed and accuracy: compiled Rodas4 against scipy Radau on the numpy model.

The problem: a SoPrA-like hanging trunk, 3 segments with 3 chambers each (9 commands, 9 generalised
coordinates, 36 states), 10 s of random pressure steps (a new level in [0, 0.5] bar on every chamber
every 0.5 s), output at 100 Hz, rtol 1e-6, atol 1e-8 (m, m/s).  What a real set-up varies is drawn at random under the
seed: segment lengths, masses, bending and elongation stiffness and damping each scaled by an
independent uniform factor in [0.8, 1.2], the chamber filter time constant in [0.02, 0.08] s.

Measured, all in this process:

* first call (numba compile, or load from the on-disk cache) of the compiled path;
* one 10-s simulation per drawn arm (best and median of ``--repeat`` warm runs, wall and CPU time)
  with the default Jacobian (``jacobian="local"``: each difference column recomputes only the
  perturbed segment's local terms) and with the original path (``jacobian="fd"``: a full model
  evaluation per column), interleaved, their time ratio and the largest ``q`` difference between them;
* looser tolerance (``--loose-rtol``, atol 1e-2 of it) with a fresh Jacobian every step and with
  one kept over 4 steps (``jacobian_every=4``): time, ratio to the default run, and the largest
  ``q`` error over the 10 s against a tight run (rtol 1e-10) of the same code, beside the default
  run's error against it;
* a batch of ``--batch`` runs (the drawn arms, each under fresh random commands) through
  :func:`sysid.simulate.spatial.simulate_spatial_batch` on all cores: simulated seconds per wall
  second, and its ratio to the same runs one after another;
* the baseline: :func:`scipy.integrate.solve_ivp` (``method="Radau"``, same rtol) on a per-call
  numpy right-hand side (:meth:`sysid.model.spatial.SpatialPCC.forward_dynamics` plus the filter
  states) over the first ``--baseline-s`` simulated seconds, and the time ratio per simulated second;
* accuracy: the largest difference of ``q`` between the two over that stretch, against the size of
  the motion.

Nothing here is fitted, so there is no held-out/in-sample split; every figure is for the drawn arms.
Targets: 10 s of a 3-segment 3D arm <= 0.1 s on one core; a batch >= 1,000 simulated s per wall s.
Nothing is asserted.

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
from sysid.simulate.spatial import simulate_spatial, simulate_spatial_batch

DURATION = 10.0
RTOL, ATOL = 1e-6, 1e-8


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=3, help="arms drawn at random")
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per arm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-s", type=float, default=0.5, help="simulated seconds of the scipy baseline")
    ap.add_argument("--loose-rtol", type=float, default=1e-4, help="the looser tolerance compared")
    ap.add_argument("--batch", type=int, default=8, help="runs in the batch measurement")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    arms = [draw_arm(rng) for _ in range(args.arms)]
    cmds = [commands(rng) for _ in range(args.arms)]
    t0 = time.perf_counter()
    simulate_spatial(arms[0], *cmds[0], 1.0)
    print(f"first call (compile or cache load + 1 s simulated): {time.perf_counter() - t0:.2f} s")
    print(f"seed {args.seed}; 3 segments x 3 chambers; {DURATION:g} s; rtol {RTOL:g}; output 100 Hz")
    for k, (p, (t_u, u)) in enumerate(zip(arms, cmds)):
        wall: dict[str, list[float]] = {"local": [], "fd": []}
        cpu: dict[str, list[float]] = {"local": [], "fd": []}
        runs = {}
        for _ in range(args.repeat):
            for mode in wall:
                t1, c1 = time.perf_counter(), time.process_time()
                runs[mode] = simulate_spatial(p, t_u, u, DURATION, rtol=RTOL, atol=ATOL, jacobian=mode)
                wall[mode].append(time.perf_counter() - t1)
                cpu[mode].append(time.process_time() - c1)
        res = runs["local"]
        best, med = min(wall["local"]), float(np.median(wall["local"]))
        st = dict(res.stats)
        print(f"arm {k}: 10 s in best {best * 1e3:.1f} ms, median {med * 1e3:.1f} ms, CPU best "
              f"{min(cpu['local']) * 1e3:.1f} ms ({DURATION / best:.0f} simulated s per wall s); steps "
              f"{st['steps']}, rejected {st['rejected']}, rhs {st['rhs_evaluations']}, "
              f"jacobians {st['jacobian_evaluations']}")
        print(f"        original path jacobian='fd': best {min(wall['fd']) * 1e3:.1f} ms, median "
              f"{np.median(wall['fd']) * 1e3:.1f} ms, CPU best {min(cpu['fd']) * 1e3:.1f} ms -> ratio fd/local "
              f"wall {min(wall['fd']) / best:.2f}x, CPU {min(cpu['fd']) / min(cpu['local']):.2f}x; "
              f"max |q_local - q_fd| = {np.abs(res.q - runs['fd'].q).max():.1e} m")
        tight = simulate_spatial(p, t_u, u, DURATION, rtol=1e-10, atol=1e-12).q
        size = np.abs(tight).max()
        print(f"        rtol {RTOL:g}: max |q - q_tight| over 10 s = {np.abs(res.q - tight).max():.1e} m "
              f"(motion {size:.2e} m)")
        for every in (1, 4):
            lt = []
            for _ in range(args.repeat):
                t1 = time.perf_counter()
                loose = simulate_spatial(p, t_u, u, DURATION, rtol=args.loose_rtol, atol=1e-2 * args.loose_rtol,
                                         jacobian_every=every)
                lt.append(time.perf_counter() - t1)
            print(f"        rtol {args.loose_rtol:g}, jacobian_every {every}: best {min(lt) * 1e3:.1f} ms "
                  f"({best / min(lt):.2f}x faster than rtol {RTOL:g}), steps {loose.stats['steps']}, "
                  f"max |q - q_tight| = {np.abs(loose.q - tight).max():.1e} m")
        t_out = res.t[res.t <= args.baseline_s + 1e-12]
        t1 = time.perf_counter()
        ref = baseline(p, t_u, u, args.baseline_s, t_out)
        t_base = time.perf_counter() - t1
        per_s_ours = best / DURATION
        per_s_base = t_base / args.baseline_s
        err = np.abs(res.q[: t_out.size] - ref).max()
        print(f"        baseline scipy Radau + numpy model: {per_s_base:.2f} wall s per simulated s "
              f"-> ratio baseline/compiled {per_s_base / per_s_ours:.0f}x; "
              f"max |q - q_baseline| over {args.baseline_s:g} s = {err:.2e} m (motion {np.abs(ref).max():.2e} m)")
    if args.batch > 0:
        b_arms = [arms[i % len(arms)] for i in range(args.batch)]
        b_u = np.stack([commands(rng)[1] for _ in range(args.batch)])
        t_u = cmds[0][0]
        t1 = time.perf_counter()
        simulate_spatial_batch(b_arms, t_u, b_u, DURATION, rtol=RTOL, atol=ATOL, workers=1)
        serial = time.perf_counter() - t1
        t1 = time.perf_counter()
        simulate_spatial_batch(b_arms, t_u, b_u, DURATION, rtol=RTOL, atol=ATOL)
        par = time.perf_counter() - t1
        sim = args.batch * DURATION
        print(f"batch of {args.batch} x 10 s on {os.cpu_count()} cores: {sim / par:.1f} simulated s per wall s "
              f"(one after another: {sim / serial:.1f}; ratio {serial / par:.2f}x)")

if __name__ == "__main__":
    main()

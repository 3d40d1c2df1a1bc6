"""Grid-search speed: the 20^5 = 3.2 M-point equation-error grid against one lstsq per grid point.

The problem: 001's five-segment arm (``arm_001()``), its identification protocol (three 4-s
all-actuator steps of 300/600/900 ticks, commands at 66.7 Hz, ``q`` at 100 Hz with 5 mrad noise),
20 candidate gammas per actuator (0.02 .. 0.4 s), shared stiffness and damping, no dead time:
7 linear parameters, 6,000 equation rows, 20^5 = 3,200,000 grid points.

Measured, all in this process:

* building the regressor (smoothing, filtered equation terms, the filter bank of every actuator
  and gamma) and preparing the grid (projection and Gram tables);
* evaluating the exact least-squares residual at all 3.2 M points
  (:meth:`sysid.identify.regression.GridProblem.costs`), best of ``--repeat`` runs;
* the baseline: a straightforward loop that assembles the regressor at a grid point and calls
  :func:`numpy.linalg.lstsq`, timed on ``--sample`` random grid points and extrapolated to the
  whole grid; the ratio baseline / softarm (grid evaluation alone, and including preparation);
* agreement of the two at the sampled points (largest relative difference);
* with ``--full``: the complete :class:`sysid.identify.arm.ArmIdentifier` fit (grid, selection,
  output-error refinement from 1 and from 5 starts, intervals) with 1 and 2 worker threads, and the
  errors of its ratios against the truth.

Targets on the 2-core machine: the whole grid <= 10 s; ratio >= 100x.  Nothing is asserted.

Run: ``python benchmarks/fit.py [--repeat 3] [--sample 400] [--full]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.regression import GridProblem, SavitzkyGolay, build_regressor, prepare
from sysid.model.params import arm_001
from sysid.simulate.integrator import simulate, step_commands

N_GAMMA = 20


def make_data(seed: int = 0) -> tuple[list[Experiment], list[tuple[np.ndarray, np.ndarray]]]:
    """001's protocol on the simulator (truth ``arm_001()``), 5 mrad noise on q."""
    truth = arm_001()
    rng = np.random.default_rng(seed)
    exps, cmds = [], []
    for amp in (300.0, 600.0, 900.0):
        t_u, u = step_commands(amp, t_step=0.3, duration=4.0, rate_hz=66.7)
        t = np.arange(0.0, 4.0 + 1e-9, 0.01)
        q = simulate(truth, t_u, u, t_out=t).q + rng.normal(scale=0.005, size=(t.size, 5))
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q, name=f"step_{amp:.0f}"))
        cmds.append((t_u, u))
    return exps, cmds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions of the grid evaluation")
    ap.add_argument("--sample", type=int, default=400, help="grid points timed for the lstsq baseline")
    ap.add_argument("--full", action="store_true", help="also time complete fits (output-error refinement)")
    args = ap.parse_args()

    truth = arm_001()
    exps, cmds = make_data()
    gammas = np.tile(np.linspace(0.02, 0.4, N_GAMMA), (5, 1))
    taus = np.array([0.0])

    t0 = time.perf_counter()
    prep = prepare(exps, SavitzkyGolay(), cmds)
    reg = build_regressor(truth, prep, gammas, taus, share_stiffness=True, share_damping=True, identify_masses=False)
    t1 = time.perf_counter()
    problem = GridProblem(reg)
    t2 = time.perf_counter()
    best = np.inf
    cost = None
    for _ in range(max(1, args.repeat)):
        a = time.perf_counter()
        cost, _ = problem.costs()
        best = min(best, time.perf_counter() - a)
    n_points = cost.size

    rng = np.random.default_rng(1)
    sample = rng.integers(0, n_points, args.sample)
    a = time.perf_counter()
    direct = []
    for flat in sample:
        ia, ib = problem.decode(int(flat))
        phi, y, _ = problem.design(ia, ib)
        theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
        r = phi @ theta - y
        direct.append(float(r @ r))
    per_point = (time.perf_counter() - a) / args.sample
    baseline = per_point * n_points
    rel = np.max(np.abs(cost.ravel()[sample] - np.array(direct)) / np.array(direct))

    prep_s = (t1 - t0) + (t2 - t1)
    print(f"machine: {os.cpu_count()} logical CPUs; numpy {np.__version__}")
    print(f"problem: {reg.y.size} equation rows, {reg.F.shape[1]} fixed + 5 actuator columns, "
          f"{n_points:,} grid points ({N_GAMMA} gammas x 5 actuators)")
    print(f"regressor build (smoothing, filters, filter bank): {t1 - t0:8.3f} s")
    print(f"grid preparation (projection, Gram tables):        {t2 - t1:8.3f} s")
    print(f"grid evaluation, all points (best of {args.repeat}):        {best:8.3f} s "
          f"({best / n_points * 1e9:.0f} ns per point)")
    print(f"total softarm:                                     {prep_s + best:8.3f} s   (target <= 10 s)")
    print(f"baseline lstsq loop: {per_point * 1e6:.1f} us per point on {args.sample} points -> "
          f"{baseline:,.0f} s extrapolated")
    print(f"ratio baseline / grid evaluation: {baseline / best:,.0f}x;  "
          f"baseline / (preparation + evaluation): {baseline / (prep_s + best):,.0f}x   (target >= 100x)")
    print(f"largest relative difference at the sampled points: {rel:.2e}")
    ib = np.unravel_index(int(np.argmin(cost)), cost.shape)
    print(f"best grid point: gamma = {[round(float(gammas[0, i]), 3) for i in ib[1:]]} s "
          f"(truth {truth.actuation.gamma.tolist()})")
    if args.full:
        full_fits(truth, exps, cmds)


def full_fits(truth, exps, cmds) -> None:
    """Complete identifications on the same data: wall time and errors against the truth."""
    grid = np.linspace(0.02, 0.4, N_GAMMA)
    for n_refine, workers in ((1, 1), (1, 2), (5, 1)):
        a = time.perf_counter()
        est = ArmIdentifier(truth, gamma_grid=grid, n_refine=n_refine, n_workers=workers).fit(exps, commands=cmds)
        wall = time.perf_counter() - a
        p = est.params_
        kd = p.stiffness[0] / p.damping[0] / (truth.stiffness[0] / truth.damping[0]) - 1
        ak = np.max(np.abs(p.actuation.gain / p.stiffness[0] / (truth.actuation.gain / truth.stiffness[0]) - 1))
        g = np.max(np.abs(p.actuation.gamma / truth.actuation.gamma - 1))
        n_sim = sum(r["nfev"] + r["njev"] * 12 for r in est.refinements_)
        print(f"full fit, n_refine={n_refine}, n_workers={workers}: {wall:6.2f} s "
              f"(~{n_sim} simulated parameter sets in the refinement); k/d error {100 * kd:+.2f} %, "
              f"max alpha/k error {100 * ak:.2f} %, max gamma error {100 * g:.2f} %, "
              f"k error {100 * (p.stiffness[0] / truth.stiffness[0] - 1):+.1f} % "
              f"(scale weakly identified: {est.result_.diagnostics['scale_weakly_identified']})")


if __name__ == "__main__":
    main()

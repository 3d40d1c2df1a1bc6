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
  errors of its ratios against the truth;
* with ``--pipeline``: the end-to-end fits of issue 16 (what ``softarm demo`` / ``softarm fit`` run,
  :func:`sensing.pipeline.fit.fit_arm`, swap check included), each timed with the refinement's
  replayed-step Jacobians (``jacobian="replay"``, the default) and with the earlier path
  (``"independent"``: one adaptive simulation per perturbed parameter at the tight tolerance, no
  stopping rule, set through :data:`sysid.identify.arm.DEFAULT_JACOBIAN`), alternately in this
  process, best of ``--pipeline-repeat``, then the new path with ``n_workers = 2`` (a Jacobian's
  perturbed runs on both cores; the settings' default is 1); and the largest change of k, d, gains, gammas (and dead
  times) between the two in units of the baseline's standard errors.  The fits:

  - **demo**: the bundled ``arm001-steps`` (three steps) and ``arm001-known-load`` records with the
    demo's settings (20 gammas, 2 refinements of at most 60 iterations, nothing held out);
  - **3 steps + 3 loads**: three 4-s steps of random amplitudes (300-900 ticks) and three 3-s static
    records under random known forces (0.1-0.3 N, random direction within 30 degrees of +y, at a
    random segment's end), simulated on 001's arm with 5 mrad noise (``--seed``), the default fit
    settings with the held-out part kept (``holdout="auto"``).

  These fits are in-sample (their parameters are compared, not scored on held-out data).

Targets on the 2-core machine: the whole grid <= 10 s; ratio >= 100x; the demo's fit <= 5 s and
3 steps + 3 loads <= 10 s end to end.  Nothing is asserted.

Run: ``python benchmarks/fit.py [--repeat 3] [--sample 400] [--full] [--pipeline] [--seed 16]``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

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
    ap.add_argument("--pipeline", action="store_true",
                    help="also time the end-to-end fits of issue 16 against the earlier refinement path")
    ap.add_argument("--pipeline-only", action="store_true", help="only the --pipeline fits")
    ap.add_argument("--pipeline-repeat", type=int, default=2, help="timed repetitions of each --pipeline fit")
    ap.add_argument("--seed", type=int, default=16, help="seed of the synthetic 3 steps + 3 loads")
    args = ap.parse_args()
    if args.pipeline_only:
        pipeline_fits(args.pipeline_repeat, args.seed)
        return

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
    if args.pipeline:
        pipeline_fits(args.pipeline_repeat, args.seed)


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



# --------------------------------------------------------------------------- issue 16: end-to-end fits
def demo_data() -> tuple[Any, Any, Any]:
    """The demo's fit input: bundled steps + known load, its guess and settings."""
    from cli.demo_cmd import GUESS_MASS_KG
    from sensing.pipeline import FitSettings, arm_guess, load_experiments

    root = Path(__file__).resolve().parents[1] / "datasets"
    inputs = sorted((root / "arm001-steps").glob("*.mcap")) + sorted((root / "arm001-known-load").glob("*.mcap"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = load_experiments(inputs)
    settings = FitSettings(gamma_grid=tuple(np.linspace(0.02, 0.4, 20)), n_refine=2, max_nfev=60, holdout="none")
    return data, arm_guess(data, masses_kg=GUESS_MASS_KG), settings


def loads_data(seed: int) -> tuple[list[Experiment], list[Any], Any]:
    """Three random steps and three random static known loads on 001's arm (5 mrad noise on q)."""
    from sysid.identify.output_error import rest_state

    truth = arm_001()
    rng = np.random.default_rng(seed)
    exps: list[Experiment] = []
    cmds: list[Any] = []
    for amp in np.sort(rng.uniform(300.0, 900.0, 3)):
        t_u, u = step_commands(float(amp), t_step=float(rng.uniform(0.2, 0.5)), duration=4.0, rate_hz=66.7)
        t = np.arange(0.0, 4.0 + 1e-9, 0.01)
        q = simulate(truth, t_u, u, t_out=t).q + rng.normal(scale=0.005, size=(t.size, 5))
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q, name=f"step_{amp:.0f}",
                               command_unit="tick"))
        cmds.append((t_u, u))
    for k in range(3):
        mag, ang = rng.uniform(0.1, 0.3), math.radians(90.0 + rng.uniform(-30.0, 30.0))
        force = np.array([mag * math.cos(ang), mag * math.sin(ang)])
        seg = int(rng.integers(2, 5))
        point = (seg, float(truth.lengths[seg]))
        t = np.arange(0.0, 3.0 + 1e-9, 0.01)
        u = np.zeros((t.size, 5))
        q_rest = rest_state(truth, u[0], force, point)
        q = q_rest[None, :] + rng.normal(scale=0.005, size=(t.size, 5))
        exps.append(Experiment(t=t, u=u, q=q, f_ext=np.tile(force, (t.size, 1)), f_ext_point=point,
                               name=f"load_{k}", command_unit="tick", source={"initial_state": "rest"}))
        cmds.append(None)
    from sensing.pipeline import FitSettings

    return exps, cmds, FitSettings()


def _one_fit(case: str, data: Any, guess: Any, settings: Any, cmds: Any, mode: str) -> tuple[float, Any]:
    import sysid.identify.arm as arm_mod
    from sensing.pipeline import fit_arm

    old = arm_mod.DEFAULT_JACOBIAN
    arm_mod.DEFAULT_JACOBIAN = mode
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = time.perf_counter()
            fit = fit_arm(data, guess, settings, commands=cmds)
            return time.perf_counter() - a, fit
    finally:
        arm_mod.DEFAULT_JACOBIAN = old


def _sigma_change(new: Any, ref: Any) -> tuple[float, str]:
    """Largest |new - ref| / std(ref) over k, d, gains, gammas and dead times (reported intervals)."""
    worst, where = 0.0, "-"
    for key in ("stiffness_Nm_per_rad", "damping_Nms_per_rad", "gain_Nm_per_unit", "gamma_s", "dead_time_s"):
        iv_r, iv_n = ref.result.intervals.get(key), new.result.intervals.get(key)
        if iv_r is None or iv_n is None or iv_r.std is None:
            continue
        est_r, est_n = np.atleast_1d(iv_r.estimate), np.atleast_1d(iv_n.estimate)
        sd = np.atleast_1d(iv_r.std)
        if iv_r.log_scale:  # std of the log: compare logs
            d = np.abs(np.log(est_n) - np.log(est_r)) / sd
        else:
            d = np.abs(est_n - est_r) / sd
        d = np.where(np.isfinite(d) & (sd > 0), d, 0.0)
        if d.size and float(np.max(d)) > worst:
            worst, where = float(np.max(d)), f"{key}[{int(np.argmax(d))}]"
    return worst, where


def pipeline_fits(repeat: int, seed: int) -> None:
    """The demo's fit and 3 steps + 3 loads, end to end, replayed-step Jacobians against the earlier path."""
    print(f"machine: {os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.1f} (shared: times under load)")
    d_data, d_guess, d_settings = demo_data()
    l_exps, l_cmds, l_settings = loads_data(seed)
    cases = [("demo fit (3 steps + 1 load, bundled)", d_data, d_guess, d_settings, None, 5.0),
             (f"3 steps + 3 loads (synthetic, seed {seed})", l_exps, arm_001().replace(name="guess"), l_settings,
              l_cmds, 10.0)]
    _one_fit("warm-up", l_exps[:1] + l_exps[3:4], arm_001(), l_settings.__class__(max_nfev=2, n_refine=1,
             swap_check=False, holdout="none"), [l_cmds[0], None], "replay")  # compiled kernels loaded
    for name, data, guess, settings, cmds, target in cases:
        best = {"replay": math.inf, "independent": math.inf}
        fits: dict[str, Any] = {}
        for _ in range(max(1, repeat)):
            for mode in ("independent", "replay"):
                wall, fit = _one_fit(name, data, guess, settings, cmds, mode)
                best[mode] = min(best[mode], wall)
                fits[mode] = fit
        two = replace(settings, n_workers=2)  # the perturbed runs of a Jacobian on both cores
        wall2 = min(_one_fit(name, data, guess, two, cmds, "replay")[0] for _ in range(max(1, repeat)))
        worst, where = _sigma_change(fits["replay"], fits["independent"])
        sims = {m: sum(r.get("simulations", 0) for r in f.estimator.refinements_) for m, f in fits.items()}
        print(f"{name}: {best['replay']:6.2f} s (target <= {target:g} s); earlier path {best['independent']:6.2f} s; "
              f"ratio {best['independent'] / best['replay']:.2f}x; refinement simulations {sims['replay']} vs "
              f"{sims['independent']} (kept estimator, swap check not counted); largest parameter change "
              f"{worst:.4f} sigma ({where}); "
              f"output RMS {1e3 * fits['replay'].result.metrics['output_rms_rad']:.4f} vs "
              f"{1e3 * fits['independent'].result.metrics['output_rms_rad']:.4f} mrad (in-sample); "
              f"with n_workers = 2: {wall2:6.2f} s")


if __name__ == "__main__":
    main()

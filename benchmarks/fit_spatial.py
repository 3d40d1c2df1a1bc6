"""Identification of simulated SoPrA-like spatial arms: parameter errors, interval coverage, fit, time.

Each arm is drawn at random under the seed, as ``benchmarks/simulate_spatial.py`` does: a
SoPrA-like hanging trunk (:func:`sysid.model.spatial_params.sopra_like`, gravity along the
straight arm) with ``--segments`` segments of 3 chambers, segment lengths, masses, bending and
elongation stiffness and damping each scaled by an independent U[0.8, 1.2] factor, every chamber's
time constant 0.05 s and gain 1e5 Pa/bar each scaled by their own U[0.8, 1.2].  The records, also
drawn: 100 Hz mocap of ``q``, each record starting at rest (a ``--preroll`` s pre-roll from the
straight arm under its first command: 10 s by default; after 3 s the slowest bending mode of a
3-segment arm is still ~15 um from rest, which the fit, simulating from rest, cannot follow),
pressures up to ``--pmax`` bar held for 0.4 s:

* fitting: one step record (one chamber up at a time, another at 60 %), one of random bending
  directions and sizes per segment, one of independent uniform pressures, and one of common
  pressures (:func:`sysid.identify.spatial_excitation.common_pressure_squares`: each segment's three
  chambers together between 0 and ``pmax``, held 0.1 s at the tip and 50 ms longer per segment
  towards the base).  Without that record (``--no-common-step``, the earlier protocol) the
  elongation damping is the weakest entry by far: a single chamber's pressure bends the segment
  and gives a third of the common force on ``dL``, and held 0.4 s it hardly rings the elongation
  modes (7-18 Hz) through the chambers' ~50-ms lag: its predicted (Cramer-Rao) standard error at
  the truth was 3.1-11 % on the seed-0 2-segment arms and 1.1-5.1 % on the seed-1 3-segment arm;
  with the record the fit's standard errors are 0.6-2.4 % and 0.5-1.3 %.  It is drawn from its own
  generator, so the arm and the other records are the same with or without it;
* held-out: one of random directions and one of uniform pressures, drawn separately, never seen by
  the fit.

Mocap noise: ``--noise-mm`` (0.3 mm) of position noise, as ``q`` noise of that size on ``dL`` and
``2 d sigma / L`` on ``dx, dy`` (the bending that moves a segment's end by ``sigma``), white and
Gaussian; ~1 % of the frames dropped and bridged by linear interpolation (as the mocap estimator
does).  The noise variance is recorded in each record's ``source["measurement_var"]`` (the fit
weights by it).

Printed per arm: the error of every fitted entry against the truth [%], its standard error (HAC
sandwich, relative), whether its 95 % interval covers the truth, the mismatch flag, the
**in-sample** fit per coordinate (the fitting records) and the **held-out** fit (the held-out
records: against the noisy measurement, and against the noise-free truth), the truth's own
held-out fit on the noisy records (the ceiling the noise leaves), wall time (under whatever load
the machine carries); then the largest ``q`` error of the fit's simulations (``rtol`` 1e-4)
against rtol 1e-8 on the held-out commands beside
the noise.  ``--rtol-check`` refits the first arm (same procedure) at ``rtol`` 1e-6 and prints how
far each estimate moves, in its own standard errors.  The summary: the largest errors per family,
the coverage over all entries, the smallest held-out fit.  Nothing is asserted.

Acceptance (the issue): bending and elongation stiffness and damping within 5 %, chamber gains
within 3 %, held-out fit >= 95 %.

Run: ``python benchmarks/fit_spatial.py [--arms 2] [--segments 2] [--seed 0] [--duration 6]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sysid.identify.experiment import Experiment
from sysid.identify.spatial_excitation import common_pressure_squares
from sysid.identify.spatial_fit import SpatialFitSettings, identify_spatial_arm, spatial_fit_percent
from sysid.model.spatial_params import SpatialArmParams, sopra_like
from sysid.simulate.spatial import simulate_spatial

FS = 100.0
HOLD = 0.4


def draw_arm(rng: np.random.Generator, n: int) -> SpatialArmParams:
    """A SoPrA-like arm with its physical parameters scaled at random."""
    base = sopra_like(n)
    m = base.n_actuators

    def f(k: int = n) -> np.ndarray:
        return rng.uniform(0.8, 1.2, size=k)

    return base.replace(
        lengths=base.lengths * f(), masses=base.masses * f(), bending_stiffness=base.bending_stiffness * f(),
        elongation_stiffness=base.elongation_stiffness * f(), bending_damping=base.bending_damping * f(),
        elongation_damping=base.elongation_damping * f(), actuation_gamma=0.05 * f(m), actuation_gain=1e5 * f(m),
        name="drawn SoPrA-like arm",
    )


def commands(rng: np.random.Generator, t: np.ndarray, m: int, kind: str, pmax: float) -> np.ndarray:
    """Held pressures [bar] ``(N, m)`` on the sample times ``t``."""
    tk = np.arange(0.0, t[-1] + 1e-9, HOLD)
    n = m // 3
    if kind == "steps":
        lev = np.zeros((tk.size, m))
        for i in range(tk.size):
            lev[i, i % m] = pmax if i % 2 == 0 else 0.0
            lev[i, (i // 2) % m] = 0.6 * pmax
    elif kind == "direction":
        phi = np.tile(2 * np.pi * np.arange(3) / 3, n)
        psi = np.repeat(rng.uniform(0, 2 * np.pi, (tk.size, n)), 3, axis=1)
        amp = np.repeat(rng.uniform(0, pmax, (tk.size, n)), 3, axis=1)
        mean = np.repeat(rng.uniform(0, pmax / 2, (tk.size, n)), 3, axis=1)
        lev = np.clip(mean + amp * np.cos(psi - phi), 0.0, pmax)
    else:
        lev = rng.uniform(0.0, pmax, (tk.size, m))
    lev[0] = rng.uniform(0.0, 0.3 * pmax, m)
    return lev[np.searchsorted(tk, t, side="right") - 1]


def record(p: SpatialArmParams, rng: np.random.Generator, kind: str, duration: float, pmax: float, noise: float,
           name: str, preroll: float = 10.0) -> tuple[Experiment, np.ndarray]:
    """One mocap record of the arm (noisy, ~1 % frames dropped and bridged) and its noise-free ``q``."""
    t = np.arange(0.0, duration, 1.0 / FS)
    u = common_pressure_squares(p, t, pmax) if kind == "common" else commands(rng, t, p.n_actuators, kind, pmax)
    sim = simulate_spatial(p, np.concatenate([[-preroll], t]), np.concatenate([u[:1], u]), float(t[-1]), t_out=t,
                           rtol=1e-8, atol=1e-10)
    d, length = np.repeat(p.chamber_distance, 3), np.repeat(p.lengths, 3)
    sd = np.where(np.arange(p.n_q) % 3 == 2, noise, 2 * d * noise / length)
    q = sim.q + rng.normal(size=sim.q.shape) * sd
    drop = rng.random(t.size) < 0.01
    drop[[0, -1]] = False
    for c in range(p.n_q):
        q[drop, c] = np.interp(t[drop], t[~drop], q[~drop, c])
    return Experiment(t=t, u=u, q=q, command_unit="bar", source={"measurement_var": sd**2}, name=name), sim.q


def truth_values(p: SpatialArmParams, names: tuple[str, ...]) -> np.ndarray:
    table: dict[str, float] = {}
    for fam in ("bending_stiffness", "elongation_stiffness", "bending_damping", "elongation_damping"):
        for i, v in enumerate(getattr(p, fam)):
            table[f"{fam}[{i}]"] = float(v)
    for j, (g, gam) in enumerate(zip(p.actuation.gain, p.actuation.gamma)):
        table[f"gain[{j}]"], table[f"gamma[{j}]"] = float(g), float(gam)
    table["dead_time"] = float(p.actuation.dead_time[0])
    return np.array([table[nm] for nm in names])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=2)
    ap.add_argument("--segments", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=6.0, help="seconds per record")
    ap.add_argument("--pmax", type=float, default=2.5, help="largest chamber pressure [bar]")
    ap.add_argument("--noise-mm", type=float, default=0.3, help="mocap position noise [mm]")
    ap.add_argument("--max-nfev", type=int, default=8)
    ap.add_argument("--preroll", type=float, default=10.0, help="settling before each record [s]")
    ap.add_argument("--rtol-check", action="store_true", help="refit the first arm at rtol 1e-6")
    ap.add_argument("--no-common-step", action="store_true",
                    help="the earlier protocol: no common-pressure step record among the fitting records")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    noise = 1e-3 * args.noise_mm
    settings = SpatialFitSettings(max_nfev=args.max_nfev)
    print(f"seed {args.seed}; {args.arms} arms of {args.segments} segments x 3 chambers; records of {args.duration:g} s "
          f"at {FS:g} Hz, pressures up to {args.pmax:g} bar; noise {args.noise_mm:g} mm, ~1 % frames dropped; "
          f"simulations rtol {settings.rtol:g}")
    fams = {"bending_stiffness": [], "elongation_stiffness": [], "bending_damping": [], "elongation_damping": [],
            "gain": [], "gamma": []}
    covered: list[bool] = []
    held_min = np.inf
    for a in range(args.arms):
        p = draw_arm(rng, args.segments)
        fit_recs = [record(p, rng, k, args.duration, args.pmax, noise, f"{k}", args.preroll)
                    for k in ("steps", "direction", "random")]
        held_recs = [record(p, rng, k, args.duration, args.pmax, noise, f"held-{k}", args.preroll)
                     for k in ("direction", "random")]
        if not args.no_common_step:  # its own generator: the arm and the other records stay as without it
            fit_recs.append(record(p, np.random.default_rng([args.seed, a]), "common", args.duration, args.pmax,
                                   noise, "common", args.preroll))
        prior = p.replace(bending_stiffness=0.3, elongation_stiffness=600.0, bending_damping=0.01,
                          elongation_damping=2.0, actuation_gain=1e5, actuation_gamma=0.05)
        t0 = time.perf_counter()
        res = identify_spatial_arm([e for e, _ in fit_recs], prior, settings=settings)
        wall = time.perf_counter() - t0
        truth = truth_values(p, res.free)
        err = 100 * (res.estimate / truth - 1)
        cov = (res.interval95[:, 0] <= truth) & (truth <= res.interval95[:, 1])
        sdv = np.asarray(res.diagnostics["output_error"]["sandwich_std"])  # log scale: relative
        print(f"\narm {a}: fit in {wall:.1f} s wall (under load), {res.diagnostics['output_error']['simulations']} "
              f"simulations, {res.diagnostics['output_error']['nfev']} evaluations; mismatch {res.mismatch}"
              + (f" ({'; '.join(res.mismatch_reasons)})" if res.mismatch else ""))
        for nm, e, c, tv, sv in zip(res.free, err, cov, truth, sdv):
            se = f"{1e3 * sv:5.2f} ms" if nm == "dead_time" else f"{100 * sv:5.2f} %"  # the dead time: not a log
            print(f"    {nm:<25} truth {tv:11.5g}  error {e:+7.2f} %  std error {se}  "
                  f"95 % interval covers: {'yes' if c else 'NO'}")
            fams[nm.split("[")[0]].append(abs(e))
        covered.extend(bool(c) for c in cov)
        held = [e for e, _ in held_recs]
        clean = [Experiment(t=e.t, u=e.u, q=q, command_unit="bar", name=e.name) for e, q in held_recs]
        ho = spatial_fit_percent(res.params, held)
        ho_clean = spatial_fit_percent(res.params, clean)
        ceiling = spatial_fit_percent(p, held)
        held_min = min(held_min, float(ho.min()))
        fmt = ", ".join
        print(f"    in-sample fit [%] (fitting records, noisy): {fmt(f'{v:.2f}' for v in res.fit_percent)}")
        print(f"    held-out fit [%] (held-out records, noisy):  {fmt(f'{v:.2f}' for v in ho)}")
        print(f"    held-out fit [%] vs the noise-free truth:    {fmt(f'{v:.2f}' for v in ho_clean)}")
        print(f"    the truth's own held-out fit (noise ceiling): {fmt(f'{v:.2f}' for v in ceiling)}")
        e_h = held[0]
        loose = simulate_spatial(res.params, e_h.t, e_h.u, float(e_h.t[-1]), t_out=e_h.t, rtol=settings.rtol,
                                 atol=settings.sim_atol, jacobian_every=settings.jacobian_every).q
        tight = simulate_spatial(res.params, e_h.t, e_h.u, float(e_h.t[-1]), t_out=e_h.t, rtol=1e-8, atol=1e-10).q
        sd = np.sqrt(e_h.source["measurement_var"])
        print(f"    simulation error at rtol {settings.rtol:g} (jacobian_every {settings.jacobian_every}) vs 1e-8 over "
              f"{args.duration:g} s: max |dq| = {np.abs(loose - tight).max():.2e} m, largest ratio to the noise std "
              f"{np.max(np.abs(loose - tight).max(axis=0) / sd):.3f}")
        if args.rtol_check and a == 0:
            t1 = time.perf_counter()
            tight_s = SpatialFitSettings(rtol=1e-6, max_nfev=args.max_nfev, refine_gamma=False, jacobian_every=1)
            res2 = identify_spatial_arm([e for e, _ in fit_recs], res.params, settings=tight_s)
            moved = np.abs(np.log(res2.estimate / res.estimate)) / np.where(sdv > 0, sdv, np.inf)
            print(f"    refit at rtol 1e-6 ({time.perf_counter() - t1:.1f} s): estimates move by at most "
                  f"{moved.max():.2f} standard errors (median {np.median(moved):.2f})")
    print("\nsummary over all arms (acceptance: stiffness and damping within 5 %, gains within 3 %, held-out fit >= 95 %):")
    for fam, v in fams.items():
        if v:
            print(f"    {fam:<21} largest |error| {max(v):6.2f} %, median {np.median(v):6.2f} %")
    print(f"    95 % intervals covering the truth: {sum(covered)}/{len(covered)} ({100 * np.mean(covered):.0f} %)")
    print(f"    smallest held-out fit over coordinates and arms (noisy records): {held_min:.2f} %")


if __name__ == "__main__":
    main()

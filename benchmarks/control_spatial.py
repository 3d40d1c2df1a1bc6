"""Spatial controllers in closed loop on the 3D simulator: curvature tracking and tip impedance.

The plant: a SoPrA-like hanging trunk, 2 segments with 3 chambers each (``sopra_like(2)``), whose
bending and elongation stiffness, damping, masses and chamber filter time constants are each
scaled by an independent uniform factor in [0.8, 1.2], drawn under the seed.  The controller
holds "identified-like" parameters: every one of those, and the chamber gains, scaled again by
U[0.9, 1.1].  The loop runs at T = 0.01 s with mocap-like noise on the sampled state (``q``:
``--q-noise`` m, 1e-5 m being about 1 mrad of bending, what 0.1-mm marker noise over a 0.1-m
segment gives; ``q'``: ``--qd-noise`` m/s, a filtered rate estimate), chambers bounded to [0, 3]
bar.  The pre-compensator leaves a 0.01-s double pole for tracking and a 0.02-s one for the
impedance, whose ``K q`` and ``D_c J^T J q'`` terms feed the noise straight through the lead
filter (at 0.01 s and this noise 40 % of its periods saturate; see the noise-free row).

Printed per drawn arm:

* curvature tracking (:func:`sysid.control.spatial_closed_loop.spatial_curvature_tracking`) of a
  cone (bends 0.15 / 0.2 rad, 2-s period) over ``--duration`` s, L2 from t = 2 s on, of
  ``q`` [m], of the bending vectors [rad] and of the elongations [m], for I_q = 0 and 3 K/s, and
  the same with the plant's exact parameters (what the loop's lag alone leaves);
* tip impedance (:func:`sysid.control.spatial_closed_loop.impedance_stiffness`), K_c = diag(300,
  30, 30) N/m, D_c = 1 N s/m, a tip force (0.3, 0.06, -0.05) N stepped on at 1.5 s: measured
  stiffness per direction and the relative error of the displacement against K_c^-1 f, with the
  identified-like and with the exact parameters, and with the exact ones without noise;
* the share of periods with a saturated allocation.  Chambers push only, so a bent segment needs
  elongation: the reference's and the held configuration's ``dL`` are chosen on the controller's
  model (as an operator would), the smallest of 30, 35, ... 60 mm whose static pressures keep
  0.25 bar above zero;
* speed: wall seconds per simulated second of the closed loop, and the ratio to one open-loop
  :func:`sysid.simulate.spatial.simulate_spatial` call replaying the same commands (same process).

Nothing is fitted here; the gains were chosen on the nominal arm, so every figure is held out
from that choice.  Nothing is asserted.

Run: ``python benchmarks/control_spatial.py [--arms 3] [--seed 0] [--duration 4]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from sysid.control.spatial_closed_loop import impedance_stiffness, spatial_curvature_tracking
from sysid.control.spatial_control import coning_reference
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialArmParams, sopra_like
from sysid.simulate.spatial import simulate_spatial

T = 0.01
LIMITS = (0.0, 3.0)
POLE = 0.01
IMPEDANCE_POLE = 0.02
KC = np.diag([300.0, 30.0, 30.0])
FORCE = np.array([0.3, 0.06, -0.05])
D = 0.012
BENDS, PHASES = [0.15, 0.2], [0.0, np.pi / 2]


def q_hold(dl: float) -> np.ndarray:
    """The held 3D configuration with elongation ``dl`` [m] in both segments."""
    return np.array([0.12 * D, 0.08 * D, dl, -0.1 * D, 0.15 * D, dl])


def scaled(p: SpatialArmParams, rng: np.random.Generator, lo: float, hi: float, gain: bool) -> SpatialArmParams:
    """``p`` with stiffness, damping, masses, gamma (and the gains) scaled by independent U[lo, hi]."""
    n, m = p.n_segments, p.n_actuators

    def f(k: int) -> np.ndarray:
        return rng.uniform(lo, hi, size=k)

    changes = dict(bending_stiffness=p.bending_stiffness * f(n), elongation_stiffness=p.elongation_stiffness * f(n),
                   bending_damping=p.bending_damping * f(n), elongation_damping=p.elongation_damping * f(n),
                   masses=p.masses * f(n), actuation_gamma=p.actuation.gamma * f(m))
    if gain:
        changes["actuation_gain"] = p.actuation.gain * f(m)
    return p.replace(**changes)


def cone_points(model: SpatialArmParams, dl: float) -> list[np.ndarray]:
    """The cone reference's configurations over one period (41 samples) with elongation ``dl`` [m]."""
    ref = coning_reference(model, BENDS, 2.0, dl, PHASES)
    return [ref(t)[0] for t in np.linspace(0.0, 2.0, 41)]


def design_elongation(model: SpatialArmParams, q_of: Callable[[float], list[np.ndarray]], margin: float = 0.25) -> float:
    """Smallest ``dL`` [m] in 30, 35, ..., 60 mm whose static pressures on ``model`` stay above ``margin`` bar."""
    arm = SpatialPCC(model)
    a = arm.actuation_matrix(np.zeros(model.n_q)) * model.actuation.gain
    for dl in np.arange(0.030, 0.0601, 0.005):
        us = [np.linalg.solve(a, model.stiffness_diagonal() * q + arm.gravity(q)) for q in q_of(float(dl))]
        if min(float(np.min(u)) for u in us) >= margin:
            return float(dl)
    return 0.06


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--q-noise", type=float, default=1e-5, help="std of the sampled q [m]")
    ap.add_argument("--qd-noise", type=float, default=5e-4, help="std of the sampled q' [m/s]")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    noise = dict(q_noise_m=args.q_noise, qd_noise_m_s=args.qd_noise)
    rows = []
    for a in range(args.arms):
        plant = scaled(sopra_like(2), rng, 0.8, 1.2, gain=False)
        model = scaled(plant, rng, 0.9, 1.1, gain=True)
        seed = args.seed * 1000 + a
        print(f"arm {a}: k_b {np.round(plant.bending_stiffness, 3)} N m/rad, k_e {np.round(plant.elongation_stiffness, 0)}"
              f" N/m, masses {np.round(plant.masses, 3)} kg, gamma {np.round(plant.actuation.gamma[[0, 3]], 3)} s")
        dl_ref = design_elongation(model, lambda dl, mdl=model: cone_points(mdl, dl))
        dl_hold = design_elongation(model, lambda dl: [q_hold(dl)])
        print(f"  designed on the model: reference dL {dl_ref * 1e3:.0f} mm, held dL {dl_hold * 1e3:.0f} mm")
        ref = coning_reference(plant, BENDS, 2.0, dl_ref, PHASES)
        t0 = time.perf_counter()
        runs = spatial_curvature_tracking(plant, model, ref, integral_gains=(0.0, 3.0), duration_s=args.duration,
                                          T=T, command_limits=LIMITS, filter_pole_s=POLE, seed=seed, **noise)
        wall = time.perf_counter() - t0
        exact = spatial_curvature_tracking(plant, plant, ref, integral_gains=(0.0,), duration_s=args.duration, T=T,
                                           command_limits=LIMITS, filter_pole_s=POLE, seed=seed, **noise)[0]
        for label, r in (("I_q = 0  ", runs[0]), ("I_q = 3K ", runs[1]), ("exact, 0 ", exact)):
            print(f"  tracking {label}: L2 q {r.l2_error_after_m * 1e3:.3f} mm, bending {r.l2_bending_after_rad:.4f} rad,"
                  f" elongation {r.l2_elongation_after_m * 1e3:.3f} mm, saturated {r.saturated_fraction:.1%}")
        res = runs[0].result
        t1 = time.perf_counter()
        simulate_spatial(plant, res.t[:-1], res.u, float(res.t[-1]), t_out=res.t, q0=res.q[0])
        open_loop = time.perf_counter() - t1
        per_s = wall / 2 / args.duration
        print(f"  speed: {per_s:.2f} wall s per simulated s in closed loop; {per_s / (open_loop / args.duration):.1f}x "
              f"one open-loop run of the same commands")
        imp = {}
        for label, mdl, nz in (("identified-like", model, noise), ("exact", plant, noise),
                               ("exact, no noise", plant, {})):
            run = impedance_stiffness(plant, mdl, q_hold(dl_hold), FORCE, stiffness=KC, damping=1.0, t_load=1.5, duration_s=3.5,
                                      window_s=0.3, T=T, command_limits=LIMITS, filter_pole_s=IMPEDANCE_POLE,
                                      seed=seed if nz else None, **nz)
            imp[label] = run
            print(f"  impedance {label}: K measured {np.round(run.stiffness_measured, 1)} N/m against"
                  f" {np.diag(KC)}, |dx - K_c^-1 f| / |K_c^-1 f| = {run.relative_error:.1%},"
                  f" saturated {run.saturated_fraction:.1%}")
        rows.append((runs[0].l2_bending_after_rad, runs[1].l2_bending_after_rad, exact.l2_bending_after_rad,
                     imp["identified-like"].relative_error, imp["exact"].relative_error,
                     imp["exact, no noise"].relative_error))
    arr = np.array(rows)
    print(f"\nover {args.arms} arms (seed {args.seed}), held out: median bending L2 I_q=0 {np.median(arr[:, 0]):.4f} rad, "
          f"I_q=3K {np.median(arr[:, 1]):.4f} rad, exact model {np.median(arr[:, 2]):.4f} rad; impedance displacement "
          f"error median {np.median(arr[:, 3]):.1%} (exact model {np.median(arr[:, 4]):.1%}, without noise "
          f"{np.median(arr[:, 5]):.2%})")


if __name__ == "__main__":
    main()

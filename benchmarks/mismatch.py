"""A mismatched benchmark: softarm's PCC fit of an elastic rod it was not designed for.

The plant is :class:`sysid.simulate.rod.RodArm`: each segment an Euler--Bernoulli rod of rigid links
(20 per segment for 2 segments, 14 for 3: 40-42 per arm) with springs ``EI/ds`` and Kelvin--Voigt
dampers, distributed mass, hanging under gravity from a turned base, a lightly damped first mode (zeta_1 < 0.1), moment-actuated per
segment through ``alpha/(gamma s + 1)^2``.  Curvature varies along each segment and the mass is
distributed: the PCC model's assumptions do not hold.

Per set-up (random under its seed: segment count 2-3, lengths, EI per segment, masses, damping
ratio of the first mode, actuator gains and time constants, base rotation), the rod is recorded as a
lab would (:func:`sensing.pipeline.rod_records.write_rod_session`: MCAP at 100 Hz, 0.3 mm / 0.3 deg
noise, 1 % dropped frames, a manifest) doing three all-actuator steps (the fit's records) and one
12-s random-step run (held out, never seen by the fit).  softarm's public path reads the files
(:func:`sensing.pipeline.load.load_experiments`), fits (:func:`sensing.pipeline.fit.fit_arm`,
per-segment stiffness and damping, gravity and masses as a lab knows them) and validates on the
held-out run (:func:`sysid.identify.validation.validate`).

Printed per set-up, all **held-out** (the random-step runs): the RMS of ``q`` [mrad] of the
fitted model and of the PCC model with the rod's true parameters (``k = EI/L``, ``d = eta EI/L``,
``mu = rho L``), their ratio (target <= 1.1), each segment's k error against ``EI/L``, whether the
95 % interval of k covers ``EI/L``, and the fit's ``model_mismatch`` flag (with its reasons).
The RMS is given against the measured ``q`` (what a lab sees, mocap noise included) and against the
rod's noise-free segment angles (the model error alone).  Overall: the interval coverage and whether
the flag was raised on every set-up whose intervals miss.

Diagnosis (not what softarm reports): the PCC model's point masses at the chord middles give it a
higher first frequency than the rod's distributed mass, so a fit with the masses as weighed trades
stiffness against inertia.  Each set-up also scores the true-parameter PCC model with its inertia
scaled to the rod's first frequency (weights unchanged: masses ``c mu``, gravity ``g / c``) and
fits again from that arm; and it prints what the k intervals would cover if widened by the
record-consistency test's ``sqrt(chi^2 / dof)``.

Usage: ``python benchmarks/mismatch.py [n_setups] [first_seed]`` (default 3 set-ups from seed 0; each takes
3-5 min on 2 loaded cores: 24 simulated rod seconds and two fits).
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

STEPS = (300.0, 600.0, 900.0)
"""Step heights [tick] of the fit's three records (001's procedure)."""
HELD_OUT_RUNS = 1
"""Held-out 12-s random-step runs per set-up."""
FULL_SCALE_RAD = 0.5
"""Bending [rad] a 900-tick command gives a segment without gravity (sets alpha)."""


def random_rod(seed: int) -> tuple[object, float]:
    """A random rod and base angle [rad] (what real set-ups vary)."""
    from sysid.simulate.rod import RodArm, rod_modes

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    lengths = rng.uniform(0.07, 0.14, n)
    k = rng.uniform(0.15, 0.6, n)  # EI / L [N m/rad]
    masses = rng.uniform(0.015, 0.05, n)
    gamma = rng.uniform(0.03, 0.12, n)
    alpha = FULL_SCALE_RAD * k / 900.0
    base = float(rng.uniform(-0.5, 0.5))
    zeta1 = float(rng.uniform(0.03, 0.09))
    g = (9.81 * math.cos(base), -9.81 * math.sin(base))
    proto = RodArm(lengths, k * lengths, masses / lengths, 1.0, alpha, gamma, gravity=g, links_per_segment=math.ceil(40 / n),
                   command_unit="tick")
    _, zeta = rod_modes(proto)
    from dataclasses import replace

    return replace(proto, damping_time=zeta1 / zeta[0]), base


def inertia_scale(truth: object, rod: object) -> float:
    """Factor ``c`` on the PCC model's inertia that gives it the rod's first natural frequency.

    Linearised about the rest shape at zero command: ``B c`` against ``K + dG/dq``.  In
    ``ArmParams`` one mass sets both inertia and weight, so the scaled model is written with masses
    ``c mu`` and gravity ``g / c`` (the weight torques unchanged).
    """
    from scipy.linalg import eigh

    from sysid.identify.output_error import rest_state
    from sysid.model.planar import PlanarPCC
    from sysid.simulate.rod import rod_modes

    arm = PlanarPCC(truth)
    q0 = np.asarray(rest_state(truth, np.zeros(truth.n_actuators)))[:truth.n_segments]
    lam = eigh(np.diag(truth.stiffness) + arm.gravity_jacobian(q0), arm.inertia(q0), eigvals_only=True)
    f_pcc = math.sqrt(lam[0]) / (2 * math.pi)
    return (f_pcc / float(rod_modes(rod)[0][0])) ** 2


def _scaled(p: object, c: float) -> object:
    return p.replace(masses=np.asarray(p.masses) * c, gravity=tuple(float(v) / c for v in p.gravity))


def _rms(params: object, exps: list, cmds: list, truth_q: list) -> tuple[float, float]:
    """Held-out RMS [rad] against the measured q and against the rod's noise-free q."""
    from sysid.identify.validation import validate

    rep = validate(params, exps, commands=cmds)
    meas = float(np.sqrt(np.mean(np.square(rep.rmse))))
    err = []
    for pred, e, (t, q) in zip(rep.predictions, exps, truth_q):
        t_rec = e.t - e.t[0] + 1e-9 * float(e.source.get("t0_ns", 0))  # the recording's clock = the simulator's
        err.append(pred - np.stack([np.interp(t_rec, t, q[:, i]) for i in range(q.shape[1])], axis=1))
    return meas, float(np.sqrt(np.mean(np.concatenate(err) ** 2)))


def _k_figures(fit: object, k_true: np.ndarray) -> dict:
    iv = fit.result.intervals["stiffness_Nm_per_rad"]
    diag = fit.result.diagnostics
    covers = (np.asarray(iv.low) <= k_true) & (k_true <= np.asarray(iv.high))
    # diagnosis only (not what softarm reports): the intervals widened by the record-disagreement
    # scale factor S = sqrt(chi^2 / dof) of the consistency test (as when inconsistent measurements are combined)
    cons = diag.get("mismatch", {}).get("record_consistency") or {}
    scale = math.sqrt(max(1.0, cons["statistic"] / cons["dof"])) if cons.get("dof") else 1.0
    est = np.asarray(iv.estimate)
    half = np.log(np.asarray(iv.high) / est) * scale
    covers_wide = (est * np.exp(-half) <= k_true) & (k_true <= est * np.exp(half))
    return {"k_fit": np.asarray(fit.params.stiffness), "k_err_pct": 100 * (fit.params.stiffness / k_true - 1),
            "k_low": np.asarray(iv.low), "k_high": np.asarray(iv.high), "covers": covers, "scale": scale,
            "covers_wide": covers_wide, "mismatch": bool(diag.get("model_mismatch")),
            "reasons": list(diag.get("model_mismatch_reasons", []))}


def run_setup(seed: int, root: Path) -> dict:
    """Record, fit and score one set-up; returns its figures."""
    from dataclasses import replace

    from sensing.pipeline.fit import fit_arm
    from sensing.pipeline.load import arm_guess, load_experiments
    from sensing.pipeline.rod_records import RodRecord, write_rod_session
    from sensing.pipeline.settings import FitSettings
    from sysid.simulate.integrator import random_steps, step_commands
    from sysid.simulate.rod import rod_modes

    rod, base = random_rod(seed)
    n = rod.n_segments
    f1, z1 = rod_modes(rod)
    recs = {}
    for i, amp in enumerate(STEPS):
        t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=66.7, m=n)
        recs[f"step_{int(amp)}"] = RodRecord(t_u, u, 4.0, seed=100 * seed + i)
    for i in range(HELD_OUT_RUNS):
        t_u, u = random_steps(12.0, 66.7, 0.75, -900.0, 900.0, n, seed=100 * seed + 10 + i)
        recs[f"random_{i}"] = RodRecord(t_u, np.round(u), 12.0, seed=100 * seed + 20 + i)
    t0 = time.perf_counter()
    sess = write_rod_session(rod, root / f"setup{seed}", recs, base_angle_rad=base)
    t_sim = time.perf_counter() - t0
    fit_files = [sess.files[k] for k in recs if k.startswith("step")]
    held_files = [sess.files[k] for k in recs if k.startswith("random")]
    data = load_experiments(fit_files, sess.manifest)
    held = load_experiments(held_files, sess.manifest)
    guess = arm_guess(data, masses_kg=list(rod.segment_masses), gravity=sess.gravity)
    settings = FitSettings(share_stiffness=False, share_damping=False)
    t0 = time.perf_counter()
    fit = fit_arm(data, guess, settings)
    t_fit = time.perf_counter() - t0
    truth = replace(rod, gravity=sess.gravity).pcc_params()
    exps, cmds = list(held.with_measured_q()), list(held.commands)
    truth_q = [sess.true_q[k] for k in recs if k.startswith("random")]
    rms_fit, clean_fit = _rms(fit.params, exps, cmds, truth_q)
    rms_true, clean_true = _rms(truth, exps, cmds, truth_q)
    k_true = truth.stiffness
    # diagnosis: the PCC's point masses misplace the rod's inertia; the same model with the inertia
    # scaled to the rod's first frequency (weights unchanged), as given and as the fit's starting arm
    c = inertia_scale(truth, replace(rod, gravity=sess.gravity))
    rms_match, clean_match = _rms(_scaled(truth, c), exps, cmds, truth_q)
    t0 = time.perf_counter()
    fit_c = fit_arm(data, _scaled(guess, c), settings)
    t_fit_c = time.perf_counter() - t0
    rms_fit_c, clean_fit_c = _rms(fit_c.params, exps, cmds, truth_q)
    return {
        "seed": seed, "n": n, "base_deg": math.degrees(base), "f1_hz": float(f1[0]), "zeta1": float(z1[0]),
        "rms_fit_mrad": 1e3 * rms_fit, "rms_true_mrad": 1e3 * rms_true, "ratio": rms_fit / rms_true,
        "clean_fit_mrad": 1e3 * clean_fit, "clean_true_mrad": 1e3 * clean_true, "clean_ratio": clean_fit / clean_true,
        "k_true": k_true, **_k_figures(fit, k_true), "t_sim": t_sim, "t_fit": t_fit,
        "inertia_scale": c, "rms_match_mrad": 1e3 * rms_match, "clean_match_mrad": 1e3 * clean_match,
        "c_fit": _k_figures(fit_c, k_true), "c_rms_mrad": 1e3 * rms_fit_c, "c_clean_mrad": 1e3 * clean_fit_c,
        "t_fit_c": t_fit_c,
    }


def main(argv: list[str]) -> int:
    n_setups = int(argv[0]) if argv else 3
    first = int(argv[1]) if len(argv) > 1 else 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(first, first + n_setups):
            r = run_setup(seed, Path(tmp))
            rows.append(r)
            print(f"set-up seed {seed}: {r['n']} segments, base {r['base_deg']:+.1f} deg, f1 {r['f1_hz']:.2f} Hz, "
                  f"zeta1 {r['zeta1']:.3f}", flush=True)
            print(f"  held-out RMS: fitted {r['rms_fit_mrad']:.3f} mrad, true-parameter PCC {r['rms_true_mrad']:.3f} "
                  f"mrad, ratio {r['ratio']:.3f} (target <= 1.1)", flush=True)
            print(f"  against the rod's noise-free q: fitted {r['clean_fit_mrad']:.3f} mrad, true-parameter PCC "
                  f"{r['clean_true_mrad']:.3f} mrad, ratio {r['clean_ratio']:.3f}", flush=True)
            print(f"  k true {np.round(r['k_true'], 4).tolist()} N m/rad, fitted {np.round(r['k_fit'], 4).tolist()}, "
                  f"error {np.round(r['k_err_pct'], 2).tolist()} %, 95 % interval "
                  f"{[f'{lo:.4f}-{hi:.4f}' for lo, hi in zip(r['k_low'], r['k_high'])]} covers: {r['covers'].tolist()}",
                  flush=True)
            print(f"  diagnosis: intervals widened by S = sqrt(chi2/dof) = {r['scale']:.2f} of the record-consistency "
                  f"test cover: {r['covers_wide'].tolist()}", flush=True)
            print(f"  model_mismatch = {r['mismatch']}" + (f" ({'; '.join(r['reasons'])})" if r["reasons"] else ""),
                  flush=True)
            cf = r["c_fit"]
            print(f"  diagnosis, inertia x {r['inertia_scale']:.3f} (the rod's f1, weights unchanged): true-parameter "
                  f"PCC {r['rms_match_mrad']:.3f} mrad ({r['clean_match_mrad']:.3f} noise-free); fitted from it "
                  f"{r['c_rms_mrad']:.3f} mrad ({r['c_clean_mrad']:.3f}), k error {np.round(cf['k_err_pct'], 2).tolist()} "
                  f"%, covers {cf['covers'].tolist()}, model_mismatch = {cf['mismatch']}", flush=True)
            print(f"  simulate + record {r['t_sim']:.0f} s, fit {r['t_fit']:.0f} s + {r['t_fit_c']:.0f} s (under load)", flush=True)
    covers = np.concatenate([r["covers"] for r in rows])
    missed = [r for r in rows if not r["covers"].all()]
    flagged = sum(r["mismatch"] for r in missed)
    print(f"\ncoverage of the rods' k by the 95 % intervals: {covers.sum()}/{covers.size} = "
          f"{100 * covers.mean():.0f} % (target >= 80 %), held-out; set-ups with a miss flagged: {flagged}/{len(missed)}")
    wide = np.concatenate([r["covers_wide"] for r in rows])
    print(f"diagnosis: coverage with the intervals widened by each fit's S: {wide.sum()}/{wide.size} = "
          f"{100 * wide.mean():.0f} %")
    cov_c = np.concatenate([r["c_fit"]["covers"] for r in rows])
    print(f"diagnosis: coverage of the fits from the inertia-matched arm: {cov_c.sum()}/{cov_c.size} = "
          f"{100 * cov_c.mean():.0f} %")
    ratios = np.array([r["ratio"] for r in rows])
    print(f"held-out RMS ratio fitted / true-parameter PCC: median {np.median(ratios):.3f}, max {ratios.max():.3f}, "
          f"{np.sum(ratios <= 1.1)}/{ratios.size} within 1.1")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Randomised benchmark of the spatial momentum observer: detection, isolation and force on 3D arms.

Each *set-up* (seeded) draws a two-segment SoPrA-like hanging trunk
(:func:`sysid.model.spatial_params.sopra_like`) with every segment's bending and elongation stiffness,
bending and elongation damping, mass and every chamber's time constant ``gamma`` scaled by its own
``U[0.8, 1.2]`` factor.  The observer uses the drawn (true) parameters.  Configuration samples get
mocap-like noise: 0.3 mm at each segment's end, converted to each coordinate of ``q``
(:func:`sensing.contact.spatial_observer.mocap_noise_sd`), at 200 Hz; ``q`` and ``q'`` come from a
centred quadratic fit over 80 ms (:func:`~sensing.contact.spatial_observer.smooth_states`), which an
online observer has 40 ms late: that latency is added to every detection delay (``--causal``: fits
ending at the newest sample, no latency, about 4x the noise).

Records of one set-up:

* calibration: 6 s of random pressure steps (every 0.5 s, 0-0.6 bar per chamber); its residual sets
  the chi-square thresholds for ``--false-alarm`` events per second;
* free motion: 20 s of other random pressure steps (false events per minute; held out from the
  calibration);
* contacts: 16 s, the first 8 s at rest (pressures held at a random level), the last 8 s under
  pressure steps; two force pulses in each half, 0.4-0.8 s long, on a random segment at a random arc
  fraction ``U[0.2, 1]``, in a random direction, ``U[0.2, 1]`` N on the tip segment and ``U[0.6, 3]`` N on
  the first (whose residual has about 1/8 of the lever).

Figures, over all set-ups (every one held out: nothing here is fitted to these records; the
decision margin 3 is the planar path's, and the margin table is in-sample):
contacts detected; the segment right in % of decided events and the number undecidable; the arc
within its reported range; false events per minute of free motion (and, apart, events in the
contact records that match no pulse); detection delay (event start + latency - pulse start) median
and 95th percentile, at rest and in motion; plateau force error ``|f_hat - f| / |f|`` median (all
detected, and where the segment is right) and the error in the observable directions only; the
condition numbers and null directions reported; the online step's time against the batch run's per
sample in the same process.

Run: ``python benchmarks/observer_spatial.py [--seed 0] [--setups 12] [--false-alarm 1e-3] [--causal]``;
prints, asserts nothing.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from sensing.contact.noise import calibrate_thresholds
from sensing.contact.spatial_isolation import detect_spatial_contacts, spatial_force_track
from sensing.contact.spatial_observer import (
    SpatialMomentumObserver,
    mocap_noise_sd,
    smooth_states,
    smoothing_latency_s,
)
from sysid.model.spatial_params import SpatialArmParams, sopra_like
from sysid.simulate.spatial import KnownLoad, simulate_spatial

RATE = 200.0  # [Hz]
GAIN = 30.0  # [1/s]
WINDOW = 0.08  # [s]
NOISE_M = 3e-4  # [m] at the segment ends
MARGINS = (1.0, 3.0, 6.0, 10.0, 20.0)


def random_arm(rng: np.random.Generator) -> SpatialArmParams:
    """A 2-segment trunk with stiffness, damping, masses and gamma each scaled by ``U[0.8, 1.2]``."""
    p = sopra_like(2)

    def sc(x: np.ndarray) -> np.ndarray:
        return np.asarray(x) * rng.uniform(0.8, 1.2, np.shape(x))

    return p.replace(bending_stiffness=sc(p.bending_stiffness), elongation_stiffness=sc(p.elongation_stiffness),
                     bending_damping=sc(p.bending_damping), elongation_damping=sc(p.elongation_damping),
                     masses=sc(p.masses), actuation_gamma=sc(p.actuation.gamma))


def steps(rng: np.random.Generator, t0: float, t1: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    t_u = np.arange(t0, t1, 0.5)
    return t_u, rng.uniform(0.0, 0.6, (t_u.size, m))


def observe(p: SpatialArmParams, sim: Any, rng: np.random.Generator, t_u: np.ndarray, u: np.ndarray,
            causal: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qn = sim.q + rng.normal(size=sim.q.shape) * mocap_noise_sd(p, NOISE_M)
    qs, qds = smooth_states(sim.t, qn, window_s=WINDOW, causal=causal)
    res = SpatialMomentumObserver(p, GAIN).run(sim.t, qs, qds, t_u, u)
    keep = sim.t.size - int(round(smoothing_latency_s(WINDOW, 1.0 / RATE, causal=causal) * RATE))
    return res.t[:keep], qs[:keep], res.tau_ext[:keep]


def pulses(rng: np.random.Generator) -> list[dict[str, Any]]:
    out = []
    for k, t_on in enumerate((1.5, 5.0, 9.5, 13.0)):
        t_on += rng.uniform(0.0, 1.0)
        seg = int(rng.integers(0, 2))
        d = rng.normal(size=3)
        mag = rng.uniform(0.2, 1.0) if seg == 1 else rng.uniform(0.6, 3.0)
        out.append({"t_on": t_on, "t_off": t_on + rng.uniform(0.4, 0.8), "segment": seg,
                    "s": float(rng.uniform(0.2, 1.0)), "force": mag * d / np.linalg.norm(d), "moving": k >= 2})
    return out


def setup(seed: int, false_alarm: float, causal: bool) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    p = random_arm(rng)
    m = p.n_actuators
    lat = smoothing_latency_s(WINDOW, 1.0 / RATE, causal=causal)
    # calibration
    t_u, u = steps(rng, 0.0, 6.0, m)
    u[0] = 0.0
    sim = simulate_spatial(p, t_u, u, 6.0, output_rate_hz=RATE)
    t, q, tau = observe(p, sim, rng, t_u, u, causal)
    thr = calibrate_thresholds(t, tau, false_alarm_per_s=false_alarm)
    # free motion, held out
    t_u, u = steps(rng, 0.0, 20.0, m)
    u[0] = 0.0
    sim = simulate_spatial(p, t_u, u, 20.0, output_rate_hz=RATE)
    t, q, tau = observe(p, sim, rng, t_u, u, causal)
    free_events = detect_spatial_contacts(p, t, q, tau, thr, gain=GAIN)
    free_min = (t[-1] - t[0] - 0.2) / 60.0
    # contacts: rest, then motion
    rest = rng.uniform(0.0, 0.6, (1, m))
    t_m, u_m = steps(rng, 8.0, 16.0, m)
    t_u, u = np.r_[0.0, t_m], np.r_[rest, u_m]
    pls = pulses(rng)
    loads = [KnownLoad(pl["segment"], pl["s"], np.array([pl["t_on"], pl["t_off"]]), np.array([pl["force"], np.zeros(3)]))
             for pl in pls]
    q0 = simulate_spatial(p, [0.0], rest, 4.0, output_rate_hz=10.0)  # settle at the rest pressures first
    sim = simulate_spatial(p, t_u, u, 16.0, output_rate_hz=RATE, loads=loads, q0=q0.q[-1], qd0=q0.qd[-1],
                           filter0=q0.filter_state[-1])
    t, q, tau = observe(p, sim, rng, t_u, u, causal)
    events = detect_spatial_contacts(p, t, q, tau, thr, gain=GAIN)
    chol = np.linalg.cholesky(thr.noise.covariance)
    rows, used = [], set()
    for pl in pls:
        match = [i for i, ev in enumerate(events) if pl["t_on"] - 0.05 <= ev.start_s <= pl["t_off"] + 0.2 and i not in used]
        if not match:
            rows.append({**pl, "found": False})
            continue
        used.add(match[0])
        ev = events[match[0]]
        f_hat = np.asarray(ev.plateau_force_N)
        f = pl["force"]
        basis = np.asarray(ev.observable_directions).reshape(-1, 3)
        err_obs = float(np.linalg.norm(basis @ (f_hat - f)) / max(np.linalg.norm(basis @ f), 1e-12))
        sel = (t >= ev.start_s + 3.0 / GAIN) & (t < ev.end_s)  # the plateau samples, at the true point
        ft = spatial_force_track(p, q[sel], tau[sel] - thr.noise.mean, chol, pl["segment"], pl["s"])
        err_pt = float(np.linalg.norm(np.median(ft.force, axis=0) - f) / np.linalg.norm(f))
        rows.append({**pl, "found": True, "event": ev, "delay": ev.start_s + lat - pl["t_on"], "err_pt": err_pt,
                     "err": float(np.linalg.norm(f_hat - f) / np.linalg.norm(f)), "err_obs": err_obs,
                     "seg_ok": ev.segment == pl["segment"],
                     "arc_ok": ev.segment == pl["segment"] and ev.arc_range[0] - 0.0626 <= pl["s"] <= ev.arc_range[1] + 0.0626})
    unmatched = len(events) - len(used)
    return {"rows": rows, "free_events": len(free_events), "free_min": free_min, "unmatched": unmatched,
            "armed": thr.armed, "on": thr.chi2_on, "params": p}


def timing(p: SpatialArmParams) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    n = 200
    t = np.arange(n) / RATE
    q = rng.normal(scale=1e-4, size=(n, 6))
    qd = rng.normal(scale=1e-3, size=(n, 6))
    obs = SpatialMomentumObserver(p, GAIN)
    t0 = time.perf_counter()
    obs.run(t, q, qd, [0.0], np.zeros((1, 6)))
    batch = (time.perf_counter() - t0) / n
    obs.reset(t[0], q[0], qd[0], u0=np.zeros(6))
    t0 = time.perf_counter()
    for k in range(1, n):
        obs.step(t[k], q[k], qd[k])
    online = (time.perf_counter() - t0) / (n - 1)
    return online, batch


def pct(a: list[float], x: float) -> float:
    return float(np.percentile(a, x)) if a else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="first set-up seed (set-up k uses seed*1000 + k)")
    ap.add_argument("--setups", type=int, default=12, help="number of random set-ups")
    ap.add_argument("--false-alarm", type=float, default=1e-3, help="wanted false events per second")
    ap.add_argument("--causal", action="store_true", help="end-point smoothing fits (no latency, more noise)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    results = [setup(args.seed * 1000 + k, args.false_alarm, args.causal) for k in range(args.setups)]
    rows = [r for res in results for r in res["rows"]]
    found = [r for r in rows if r["found"]]
    print(f"spatial observer benchmark: seed {args.seed}, {args.setups} set-ups, {len(rows)} pulses, "
          f"K_O {GAIN:g} 1/s, {RATE:g} Hz, noise {NOISE_M * 1e3:g} mm, smoothing {'causal' if args.causal else 'centred'} "
          f"{WINDOW * 1e3:g} ms (latency {smoothing_latency_s(WINDOW, 1 / RATE, causal=args.causal) * 1e3:g} ms), "
          f"false-alarm target {args.false_alarm:g}/s  [all figures held out]")
    for seg in (0, 1):
        rs = [r for r in rows if r["segment"] == seg]
        print(f"  segment {seg}: detected {sum(r['found'] for r in rs)}/{len(rs)}")
    dec = [r for r in found if r["event"].isolation == "decided"]
    print(f"contacts detected: {len(found)}/{len(rows)}")
    print(f"segment right where decided: {sum(r['seg_ok'] for r in dec)}/{len(dec)} "
          f"({100 * sum(r['seg_ok'] for r in dec) / max(len(dec), 1):.1f} %); undecidable {len(found) - len(dec)}; "
          f"segment right overall {sum(r['seg_ok'] for r in found)}/{len(found)}")
    und = [r for r in found if r["event"].isolation != "decided"]
    print(f"  undecidable with the true segment as best or runner-up: "
          f"{sum(r['seg_ok'] or r['event'].runner_up_segment == r['segment'] for r in und)}/{len(und)}")
    print(f"arc within the reported range (segment right): {sum(r['arc_ok'] for r in found)}/{sum(r['seg_ok'] for r in found)}")
    for seg in (0, 1):
        rs = [r for r in found if r["event"].segment == seg]
        print(f"  arc determined on segment {seg}: {sum(r['event'].arc_determined for r in rs)}/{len(rs)}")
    print("decision margin table (in-sample): margin, decided, right")
    for mg in MARGINS:
        d = [r for r in found if r["event"].margin >= mg]
        print(f"  {mg:5.1f}  {len(d):4d}  {sum(r['seg_ok'] for r in d):4d} ({100 * sum(r['seg_ok'] for r in d) / max(len(d), 1):.1f} %)")
    free_ev = sum(res["free_events"] for res in results)
    free_min = sum(res["free_min"] for res in results)
    print(f"false events in free motion: {free_ev} in {free_min:.1f} min = {free_ev / free_min:.3f}/min "
          f"(target {args.false_alarm * 60:.3f}/min); unmatched events in the contact records: "
          f"{sum(res['unmatched'] for res in results)}; armed {sum(res['armed'] for res in results)}/{len(results)}")
    for label, sel in (("all", found), ("at rest", [r for r in found if not r["moving"]]),
                       ("in motion", [r for r in found if r["moving"]])):
        dl = [1e3 * r["delay"] for r in sel]
        print(f"delay {label:9s}: median {pct(dl, 50):.0f} ms, p95 {pct(dl, 95):.0f} ms (n={len(dl)})")
    for label, sel in (("all detected", found), ("segment right", [r for r in found if r["seg_ok"]]),
                       ("segment right, tip segment", [r for r in found if r["seg_ok"] and r["segment"] == 1]),
                       ("segment right, first segment", [r for r in found if r["seg_ok"] and r["segment"] == 0])):
        e = [100 * r["err"] for r in sel]
        eo = [100 * r["err_obs"] for r in sel]
        ep = [100 * r["err_pt"] for r in sel]
        print(f"plateau error {label:28s}: median {pct(e, 50):.1f} % (p90 {pct(e, 90):.1f} %), "
              f"observable directions median {pct(eo, 50):.1f} %, at the true point median {pct(ep, 50):.1f} % "
              f"(n={len(e)})")
    und_arc = [100 * r["err"] for r in found if r["seg_ok"] and not r["event"].arc_determined]
    low = [float(np.linalg.norm(r["event"].plateau_force_N) <= 1.05 * np.linalg.norm(r["force"]))
           for r in found if r["seg_ok"] and not r["event"].arc_determined]
    print(f"  arc not determined (force at the smallest-force arc): median error {pct(und_arc, 50):.1f} %, "
          f"reported |f| <= 1.05 |f_true| in {sum(low):.0f}/{len(low)} (a lower bound)")
    cond = [r["event"].condition for r in found]
    wcond = [r["event"].whitened_condition for r in found]
    nulls = sum(len(r["event"].null_directions) > 0 for r in found)
    print(f"cond(J_c) median {pct(cond, 50):.1f} (max {max(cond, default=math.nan):.1f}); whitened condition median "
          f"{pct(wcond, 50):.1f} (max {max(wcond, default=math.nan):.1f}); events with a null direction {nulls}/{len(found)}")
    online, batch = timing(results[0]["params"])
    print(f"online step {online * 1e6:.0f} us against {batch * 1e6:.0f} us a sample in the batch run "
          f"({online / batch:.1f}x; same process, under load)")
    print(f"wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()

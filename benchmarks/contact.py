"""Randomised contact benchmark: detection, isolation and force on set-ups the tests never saw.

Each *arm* is a random truth around 001's values (per-segment stiffness, shared damping, per-actuator
gain and time constant, each uniform within +-50 %).  softarm identifies it from what a lab would
record (the three step responses of 001 at 300/600/900 ticks and two hold-and-release records with a
known +-0.5 N tip load, written as mocap recordings and read back through the manifest; the
protocol of the identification acceptance tests), with a small time-constant grid (8 points):
fitting takes about a minute per arm on 2 cores, so each fitted arm serves several set-ups.  The
detector only ever sees the fitted parameters.

Each *set-up* (seeded) mounts the arm's base at an arbitrary 3-D rotation and position in the mocap
world and records 100-Hz mocap with 0.3 mm / 0.3 deg noise and 1 % dropped frames, commands at
66.7 Hz:

* a free window of random-step motion, 0.5 to 5 s (the calibration), then 1-3 s more free motion;
* a wall pushed into by the tip, and one by an intermediate segment (at a random arc), each at a
  random distance and angle (+-40 deg from the direction of push), random stiffness 200-800 N/m
  and friction 0-0.5;
* a force pulse at rest (commands held) and one during a command step, each on a random segment
  and arc (0.2-1 of the segment), 0.3-0.8 s long, directed within +-45 deg of the direction the
  curvatures feel most, magnitude 0.5-1 x the tip force the actuators balance;
* free motion between them (2-2.5 s).

A wall is redrawn (further out) when the simulated arm touches it outside its push.  The recording
goes through :func:`sensing.contact.detect.observe_recording` with the causal Kalman state estimate
(what an online observer has; the delays are then real) and the chi-square detector calibrated on
the free window.

Figures, over all set-ups: false events per minute of free motion (after the calibration window,
away from contacts); contacts detected; the segment right in % of decidable events (undecidable
counted apart); detection delay (event start - true start) median and 95th percentile; plateau and
peak force errors against the true force low-passed at the observer's bandwidth (``K_O``),
compared in the directions the estimate reports observable; the online update time of
:class:`sensing.contact.online.ContactDetector` (compiled) against a numpy implementation of the same
update, run in the same process.

By default the causal pipeline reports each event's plateau and peak force as re-estimated after the
event from the offline state estimate (:mod:`sensing.contact.refine`); ``kalman-online`` keeps the
online forces, ``dob-kf`` runs the disturbance-observer Kalman filter, ``kalman-unc`` whitens the
statistic with the state-dependent covariance of the fit's parameter uncertainty
(:mod:`sensing.contact.uncertainty`, ``--uncertainty-scale`` on the fit's standard deviations),
``kalman-lag`` takes the causal estimate's model-predicted lag out of the residual
(:mod:`sensing.contact.lag`), ``kalman-lag-unc`` does both; ``--true-params`` observes
with the true parameters (how much of the error the fit explains).  The cache keeps each fitted arm
with its ``[intervals]``/``[ratio_intervals]`` (an older cache file without them serves every
pipeline but ``kalman-unc``, for which the arm is fitted again).  The decision-margin table
(how many events are decidable at each margin and how many of those are right) is in-sample; the
default margin (3) was chosen on set-up 0 of each arm at ``--seed 0``, so ``--seed 1`` is the wholly
held-out run (the README's figures).

Run: ``python benchmarks/contact.py [--arms 10] [--setups 5] [--cache DIR] [--quick]
[--smoothers kalman,kalman-nolag,kalman-online,dob-kf,kalman-unc,kalman-lag] [--true-params] [--first-arm K --save PART] [--merge PART ...]``;
prints, asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import math
import pickle
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from sensing.contact.detect import observe_recording
from sensing.contact.noise import calibrate_thresholds
from sensing.contact.online import ContactDetector
from sensing.contact.scenario import ContactScenario, scenario_manifest, scenario_recording, simulate_scenario
from sensing.contact.uncertainty import parameter_covariance
from sensing.io.manifest_apply import apply_manifest
from sensing.io.manifest_roles import Manifest
from sysid.identify.output_error import rest_state
from sysid.model.params import ArmParams, arm_001
from sysid.model.planar import PlanarPCC
from sysid.simulate.contact import PointForcePulse, Wall
from sysid.simulate.integrator import simulate

RATE_HZ = 66.7  # [Hz] command clock
GAIN = 30.0  # [1/s] observer gain K_O
GAMMA_GRID = tuple(float(v) for v in np.linspace(0.02, 0.6, 8))  # [s] the small grid of the fits


# ============================================================================= arms
def random_truth(seed: int) -> ArmParams:
    """001 with per-segment stiffness, damping, gains and time constants each within +-50 %."""
    rng = np.random.default_rng(seed)
    base = arm_001()

    def draw(x: Any, n: int) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) * rng.uniform(0.5, 1.5, n)

    return base.replace(stiffness=draw(0.56, 5), damping=float(draw(0.1066, 1)[0]),
                        actuation_gain=draw(base.actuation.gain, 5), actuation_gamma=draw(base.actuation.gamma, 5))


def _lab_record(truth: ArmParams, t_u: np.ndarray, u: np.ndarray, duration: float, seed: int, *,
                q0: np.ndarray | None = None, external: tuple = (), extra: dict | None = None) -> Any:
    from sensing.mocap.synthetic import mocap_recording

    sim = simulate(truth, t_u, u, duration, output_rate_hz=1000.0, q0=q0, external=external)
    return mocap_recording(sim.t, sim.frames(), t_u, u, mocap_rate_hz=100.0, command_rate_hz=None,
                           pos_noise_m=3e-4, rot_noise_deg=0.3, drop_fraction=0.01, seed=seed,
                           extra_channels=extra, command_unit="tick")


def fit_arm_like_a_lab(truth: ArmParams, seed: int) -> tuple[ArmParams, float, dict[str, Any]]:
    """softarm's fit of ``truth`` from three steps and two known-load records.

    Returns ``(params, seconds, intervals)``; ``intervals`` maps each fitted family and ratio to
    :meth:`sysid.identify.results.Interval.to_dict` (the ``[intervals]`` and ``[ratio_intervals]`` of
    ``params.toml``, which the state-dependent residual covariance of :mod:`sensing.contact.uncertainty`
    reads).
    """
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Units
    from sensing.io.recording import Channel
    from sensing.pipeline import FitSettings, arm_guess, fit_arm, load_experiments
    from sysid.simulate.integrator import step_commands

    def manifest(load: bool) -> Manifest:
        return Manifest(
            commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(5)),
            frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(6)),
            loads=(LoadRole(name="tip", channel="/load/tip", fields=("fx", "fy", "fz"), segment=5,
                            arc_length_m=0.063),) if load else (),
            units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=5, lengths_m=(0.063,) * 5))

    def hold_and_release(fy: float, rec_seed: int, hold: float = 10.0, decay: float = 4.0) -> Any:
        duration = hold + decay
        t_rel = hold + 0.0037
        t_u = np.arange(int(math.floor(duration * RATE_HZ + 1e-9)) + 1) / RATE_HZ
        u = np.zeros((t_u.size, 5))
        f = np.array([0.0, fy])
        q0 = rest_state(truth, u[0], f, (4, 0.063))
        pulse = PointForcePulse(segment=4, s=0.063, t_start=0.0, t_end=t_rel, force=tuple(f))
        t_cell = np.arange(int(round(duration * 1000.0)) + 1) / 1000.0
        f_cell = np.where((t_cell < t_rel)[:, None], [f[0], f[1], 0.0], 0.0)
        load = Channel(np.round(t_cell * 1e9).astype(np.int64), f_cell, unit="N", source="/load/tip",
                       fields=("fx", "fy", "fz"))
        return _lab_record(truth, t_u, u, duration, rec_seed, q0=q0, external=(pulse,), extra={"/load/tip": load})

    steps = {}
    for k, amp in enumerate((300.0, 600.0, 900.0)):
        t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=RATE_HZ, m=5)
        steps[f"step_{amp:.0f}"] = _lab_record(truth, t_u, u, 4.0, 10 * seed + k)
    loads = {"load_pos": hold_and_release(0.5, 10 * seed + 5), "load_neg": hold_and_release(-0.5, 10 * seed + 6)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = load_experiments(list(steps.values()), manifest(False), names=list(steps)) + load_experiments(
            list(loads.values()), manifest(True), names=list(loads))
        t0 = time.perf_counter()
        fit = fit_arm(data, arm_guess(data, masses_kg=0.034),
                      FitSettings(share_stiffness=False, share_damping=True, n_refine=1, swap_check=True,
                                  gamma_grid=GAMMA_GRID))
    sec = time.perf_counter() - t0
    return fit.params, sec, {k: v.to_dict() for k, v in (*fit.result.intervals.items(), *fit.result.ratio_intervals.items())}


# ============================================================================= set-ups
def _levels(rng: np.random.Generator, amp: np.ndarray, lo: float = -0.6, hi: float = 0.6) -> np.ndarray:
    return amp * rng.uniform(lo, hi, amp.size)


def build_setup(truth: ArmParams, rng: np.random.Generator) -> tuple[ContactScenario, tuple[float, float], list]:
    """A random set-up (module notes): scenario, calibration window [s] and the planned contacts."""
    n = truth.n_segments
    model = PlanarPCC(truth)
    amp = 0.25 * truth.stiffness / np.abs(truth.actuation.gain)
    f_scale = float(np.mean(amp * np.abs(truth.actuation.gain))) / float(np.sum(truth.lengths))
    pieces: list[tuple[float, float, np.ndarray]] = []

    def free(t: float, dur: float) -> float:
        end = t + dur
        while t < end - 1e-9:
            h = min(rng.uniform(0.3, 0.8), end - t)
            pieces.append((t, t + h, _levels(rng, amp)))
            t += h
        return t

    t_cal = float(rng.uniform(0.5, 5.0))
    t = free(0.0, 0.3 + t_cal)
    cal = (0.3, 0.3 + t_cal)
    t = free(t, float(rng.uniform(1.0, 3.0)))
    plan: list[dict[str, Any]] = []
    kinds = ["wall_tip", "pulse_rest", "wall_mid", "pulse_step"]
    rng.shuffle(kinds)
    wall_sign = 1.0 if rng.random() < 0.5 else -1.0  # the two walls stand on opposite sides: neither blocks the other
    for kind in kinds:
        if kind.startswith("wall"):
            seg = n - 1 if kind == "wall_tip" else int(rng.integers(1, n - 1))
            s = float(truth.lengths[seg]) * (1.0 if kind == "wall_tip" else float(rng.uniform(0.3, 1.0)))
            u_free = pieces[-1][2]
            sign = wall_sign
            wall_sign = -wall_sign
            u_push = sign * amp * rng.uniform(0.85, 1.0, n)
            ramp, hold = float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.8, 1.5))
            for i in range(8):
                pieces.append((t + i * ramp / 8, t + (i + 1) * ramp / 8, u_free + (i + 1) / 8 * (u_push - u_free)))
            pieces.append((t + ramp, t + ramp + hold, u_push))
            plan.append({"kind": "wall", "segment": seg, "s": s, "t0": t, "t1": t + ramp + hold, "sign": sign,
                         "u_push": u_push, "angle": float(rng.uniform(-1.0, 1.0) * math.radians(40)),
                         "frac": float(rng.uniform(0.1, 0.5)), "k": float(rng.uniform(200, 800)),
                         "mu": float(rng.uniform(0.0, 0.5))})
            t = free(t + ramp + hold, float(rng.uniform(2.0, 2.5)))
        else:
            seg = int(rng.integers(0, n))
            s = float(truth.lengths[seg]) * float(rng.uniform(0.2, 1.0))
            dur = float(rng.uniform(0.3, 0.8))
            if kind == "pulse_rest":
                lvl = pieces[-1][2]
                pieces.append((t, t + 2.0 + dur, lvl))
                ts = t + 1.0
                t = t + 2.0 + dur
            else:
                ts = t + 0.5
                pieces.append((t, t + 0.6, pieces[-1][2]))
                pieces.append((t + 0.6, t + 1.5 + dur, _levels(rng, amp)))  # a step 0.1 s into the pulse
                t = t + 1.5 + dur
            ang = float(rng.uniform(-1.0, 1.0) * math.radians(45)) + (0.0 if rng.random() < 0.5 else math.pi)
            plan.append({"kind": "pulse", "segment": seg, "s": s, "t0": ts, "t1": ts + dur,
                         "mag": float(rng.uniform(0.5, 1.0) * f_scale), "angle": ang})
            t = free(t, float(rng.uniform(2.0, 2.5)))
    duration = t
    t_u = np.arange(int(math.floor(duration * RATE_HZ)) + 1) / RATE_HZ
    u = np.zeros((t_u.size, n))
    for a, b, lvl in pieces:
        u[(t_u >= a - 1e-9) & (t_u < b - 1e-9)] = lvl
    q0 = rest_state(truth, u[0])
    # walls: between the point's rest position at the edge of the free range and under the push
    extremes = {}
    for p in plan:
        if p["kind"] == "wall":
            edge = rest_state(truth, p["sign"] * 0.6 * amp)
            p0 = model.point(edge, p["segment"], p["s"])
            p1 = model.point(rest_state(truth, p["u_push"]), p["segment"], p["s"])
            extremes[id(p)] = (p0, p1)
    walls: list[Wall] = []
    for attempt in range(6):
        walls = []
        for p in plan:
            if p["kind"] != "wall":
                continue
            p0, p1 = extremes[id(p)]
            d = p1 - p0
            dn = -d / max(np.hypot(*d), 1e-9)
            c, sn = math.cos(p["angle"]), math.sin(p["angle"])
            normal = (c * dn[0] - sn * dn[1], sn * dn[0] + c * dn[1])
            frac = p["frac"] + attempt * 0.06 * (1.0 - p["frac"])  # redrawn further out
            walls.append(Wall(point=tuple(p0 + frac * d), normal=normal, stiffness=p["k"], damping=0.2,
                              friction=p["mu"], slip_velocity=1e-3, contacts=((p["segment"], p["s"]),)))
        pulses_probe = simulate(truth, t_u, u, duration, t_out=[p["t0"] for p in plan if p["kind"] == "pulse"],
                                q0=q0, external=tuple(walls))
        pulses = []
        for p, qk in zip([p for p in plan if p["kind"] == "pulse"], pulses_probe.q):
            lead = np.linalg.svd(model.jacobian(qk, p["segment"], p["s"]))[0][:, 0]
            c, sn = math.cos(p["angle"]), math.sin(p["angle"])
            dvec = np.array([c * lead[0] - sn * lead[1], sn * lead[0] + c * lead[1]])
            pulses.append(PointForcePulse(segment=p["segment"], s=p["s"], t_start=p["t0"], t_end=p["t1"],
                                          force=tuple(p["mag"] * dvec)))
        sc = ContactScenario(params=truth, t_u=t_u, u=u, external=(*pulses, *walls), duration_s=float(duration),
                             q0=q0, name="random contact set-up")
        run = simulate_scenario(sc)
        if _walls_as_planned(run, plan):
            return sc, cal, plan
    return sc, cal, plan  # the last draw: unplanned touches stay (they count as true contacts)


def _walls_as_planned(run: Any, plan: list[dict[str, Any]]) -> bool:
    walls = [p for p in plan if p["kind"] == "wall"]
    k0 = sum(1 for c in run.contacts if c[0] == "pulse")
    for i, p in enumerate(walls):
        f = np.hypot(*run.sim.contact_force[:, k0 + i].T)
        on = f > 0
        outside = on & ((run.sim.t < p["t0"]) | (run.sim.t > p["t1"] + 1.0))
        if outside.any() or not on.any():
            return False
    return True


# ============================================================================= scoring
def _lowpass(t: np.ndarray, x: np.ndarray, gain: float) -> np.ndarray:
    """``y' = K (x - y)`` with ``x`` held over each step (the observer's bandwidth), ``(N, k)``."""
    y = np.zeros_like(x)
    a = np.exp(-gain * np.diff(t))
    for k in range(1, t.size):
        y[k] = a[k - 1] * y[k - 1] + (1.0 - a[k - 1]) * x[k - 1]
    return y


def _project(f: np.ndarray, dirs: tuple) -> np.ndarray:
    """``f`` restricted to the observable directions (all of it when both are)."""
    if len(dirs) >= 2 or not dirs:
        return np.asarray(f, dtype=np.float64)
    d = np.asarray(dirs[0])
    return float(np.dot(f, d)) * d


def score_setup(run: Any, report: Any, cal: tuple[float, float], window_s: float = 0.1) -> dict[str, Any]:
    """Match events to true contacts and measure them (module notes)."""
    t_sim = run.sim.t
    t_ref = report.t_ref_ns * 1e-9
    truth = [c for c in run.truth if c.end_s - c.start_s >= 0.02]
    events = [e for e in report.events]
    ev_t0 = [e.start_s + t_ref for e in events]
    used = set()
    rows = []
    f_lp = _lowpass(t_sim, run.sim.contact_force.reshape(t_sim.size, -1), GAIN).reshape(run.sim.contact_force.shape)
    w = max(1, int(round(window_s / float(np.median(np.diff(t_sim))))))
    for c in truth:
        cand = [i for i, t0 in enumerate(ev_t0) if c.start_s - 0.05 <= t0 <= c.end_s + 0.3 and i not in used]
        if not cand:
            rows.append({"kind": c.kind, "found": False, "segment": c.segment})
            continue
        i = min(cand, key=lambda k: ev_t0[k])
        used.add(i)
        e = events[i]
        a, b = e.start_s + t_ref, e.end_s + t_ref
        sel = (t_sim >= a) & (t_sim <= b)
        f_true = f_lp[:, c.contact]
        plateau_true = f_true[sel].mean(axis=0) if sel.any() else np.full(2, np.nan)
        u_true = plateau_true / max(float(np.hypot(*plateau_true)), 1e-300)
        mag = np.convolve(f_true @ u_true, np.ones(w) / w, mode="same")  # as the estimate: along the plateau
        span = np.flatnonzero((t_sim >= c.start_s) & (t_sim <= c.end_s + 0.2))
        kp = span[int(np.argmax(mag[span]))]
        peak_true = f_true[max(0, kp - w // 2): kp - w // 2 + w].mean(axis=0)
        dirs = e.observable_directions
        pt, pk = _project(plateau_true, dirs), _project(peak_true, dirs)
        rows.append({
            "kind": c.kind, "found": True, "segment": c.segment, "est_segment": e.segment,
            "isolation": e.isolation, "margin": e.margin, "delay_s": ev_t0[i] - c.start_s,
            "plateau_err": float(np.linalg.norm(np.subtract(e.mean_force_N, pt)) / max(np.linalg.norm(pt), 1e-12)),
            "peak_err": float(np.linalg.norm(np.subtract(e.peak_force_N, pk)) / max(np.linalg.norm(pk), 1e-12)),
            "plateau_true_N": float(np.linalg.norm(pt)), "condition": e.condition, "n_dirs": len(dirs),
            "plateau_err_online": float(np.linalg.norm(np.subtract(e.extra.get("online_mean_force_N", e.mean_force_N),
                                                                   pt)) / max(np.linalg.norm(pt), 1e-12)),
            "peak_err_online": float(np.linalg.norm(np.subtract(e.extra.get("online_peak_force_N", e.peak_force_N),
                                                                pk)) / max(np.linalg.norm(pk), 1e-12)),
            "second": e.second_segment,
        })
    # free motion: after the calibration window, away from every true contact (its decay included)
    t_end = report.t_s[-1] + t_ref
    busy = [(c.start_s - 0.1, c.end_s + 1.0) for c in run.truth]
    grid = np.arange(cal[1], t_end, 0.01)
    free = np.ones(grid.size, dtype=bool)
    for a, b in busy:
        free &= ~((grid >= a) & (grid <= b))
    false = [e for i, e in enumerate(events) if i not in used
             and not any(a <= ev_t0[i] <= b for a, b in busy) and ev_t0[i] >= cal[1]]
    extra = [e for i, e in enumerate(events) if i not in used and any(a <= ev_t0[i] <= b for a, b in busy)]
    return {"rows": rows, "false": len(false), "extra": len(extra), "free_s": float(free.sum() * 0.01)}


# ============================================================================= timing
def numpy_update(model: PlanarPCC, cands: np.ndarray, chol: np.ndarray, mu: np.ndarray, q: np.ndarray,
                 r: np.ndarray, cost: np.ndarray) -> tuple[float, int, np.ndarray]:
    """The detector's per-sample work in numpy: statistic, every candidate's misfit, the best's force."""
    x = r - mu
    y = np.linalg.solve(chol, x)
    d = float(y @ y)
    best, best_s, best_a = -1, math.inf, None
    for c, (seg, s) in enumerate(cands):
        a = np.linalg.solve(chol, model.jacobian(q, int(seg), float(s)).T)
        f, *_ = np.linalg.lstsq(a, y, rcond=None)
        cost[c] += float(np.sum((y - a @ f) ** 2))
        if cost[c] < best_s:
            best, best_s, best_a = c, cost[c], a
    f, *_ = np.linalg.lstsq(best_a, y, rcond=0.05)
    return d, best, f


def _best_of(fn: Any, repeat: int = 3) -> float:
    out = []
    for _ in range(repeat):
        gc.collect()
        out.append(fn())
    return min(out)


def time_updates(params: ArmParams, report: Any, cal: tuple[float, float]) -> dict[str, float]:
    """Online update times [us] of ContactDetector against a numpy version of the same work.

    ``us_all``: mean over a whole record (free motion, events, their isolation at the end and the
    threshold updates included); ``us_event``: one update inside an event (a large tip force added
    to the residual keeps every sample in one); ``us_numpy``: numpy doing that event update
    (statistic, every candidate's whitened least-squares misfit, the best one's force);
    ``us_observer``: the momentum observer's own online step.  Best of three runs each.
    """
    from sensing.contact.observer import MomentumObserver

    t, q, tau = report.t_s, report.q, report.tau_ext
    sel = (t >= cal[0]) & (t <= cal[1])
    thr = calibrate_thresholds(t[sel], tau[sel], skip_s=0.0)
    model = PlanarPCC(params)
    m = min(300, t.size)
    counts = {"in": 0}

    # a per-sample model covariance for timing the state-dependent statistic (its values do not change the work)
    mcov = (0.1 * (1.0 + np.sin(t))[:, None, None] ** 2) * thr.noise.covariance[None]

    def record(change: str = "chi2", with_cov: bool = False) -> float:
        det = ContactDetector(params, thr, change=change)
        det.reset(float(t[0]))
        t0 = time.perf_counter()
        n_ev = 0
        for k in range(t.size):
            det.update(t[k], q[k], tau[k], mcov[k] if with_cov else None)
            n_ev += det.in_event
        det.finish()
        counts["in"] = n_ev
        return (time.perf_counter() - t0) / t.size

    push = model.external_torque(q[:m], np.array([0.0, 2.0]), params.n_segments - 1, float(params.lengths[-1]))

    def in_event(change: str = "chi2") -> float:
        det = ContactDetector(params, thr, skip_s=0.0, adapt=False, change=change)
        det.reset(float(t[0]))
        t0 = time.perf_counter()
        for k in range(m):
            det.update(t[k], q[k], tau[k] + push[k])
        return (time.perf_counter() - t0) / m

    noise = thr.noise
    chol = np.linalg.cholesky(noise.covariance)
    cands = ContactDetector(params, thr).candidates

    def numpy_event() -> float:
        cost = np.zeros(cands.shape[0])
        t0 = time.perf_counter()
        for k in range(60):
            numpy_update(model, cands, chol, noise.mean, q[k], tau[k] + push[k], cost)
        return (time.perf_counter() - t0) / 60

    obs = MomentumObserver(params, GAIN)
    qd, eff = report.qd, report.effort

    def observer() -> float:
        obs.reset(float(t[0]), q[0], qd[0], effort0=eff[0])
        t0 = time.perf_counter()
        for k in range(1, m):
            obs.step(t[k], q[k], qd[k], effort=eff[k])
        return (time.perf_counter() - t0) / (m - 1)

    for fn in (record, in_event, numpy_event, observer):  # warm-up: compiled code loaded, caches filled
        fn()
    out = {"us_all": 1e6 * _best_of(record), "us_event": 1e6 * _best_of(in_event),
           "us_numpy": 1e6 * _best_of(numpy_event), "us_observer": 1e6 * _best_of(observer)}
    out["event_fraction"] = counts["in"] / t.size
    record(with_cov=True)
    out["us_all_cov"] = 1e6 * _best_of(lambda: record(with_cov=True))
    for fn in (record, in_event):  # the CUSUM start rule (change="cusum"), same process
        fn("cusum")
    out["us_all_cusum"] = 1e6 * _best_of(lambda: record("cusum"))
    out["us_event_cusum"] = 1e6 * _best_of(lambda: in_event("cusum"))
    return out


# ============================================================================= main
def _fitted(arm: int, cache: Path | None, *, need_intervals: bool = False
            ) -> tuple[ArmParams, ArmParams, float, dict[str, Any] | None]:
    """``(truth, fitted params, fit seconds, intervals)`` of one arm, from ``cache`` when it holds them.

    A cached arm written before the intervals were kept (three items) serves unless
    ``need_intervals``; then the arm is fitted again and its cache file replaced.
    """
    truth = random_truth(1000 + arm)
    path = cache / f"arm{arm}.pkl" if cache is not None else None
    if path is not None and path.is_file():
        with open(path, "rb") as fh:
            stored = pickle.load(fh)
        t_stored, p, sec = stored[:3]
        intervals = stored[3] if len(stored) > 3 else None
        if np.allclose(t_stored.stiffness, truth.stiffness) and (intervals is not None or not need_intervals):
            return truth, p, sec, intervals
    p, sec, intervals = fit_arm_like_a_lab(truth, 1000 + arm)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as fh:
            pickle.dump((truth, p, sec, intervals), fh)
        tmp.replace(path)
    return truth, p, sec, intervals


def _pct(x: list[float], q: float) -> float:
    return float(np.percentile(x, q)) if x else math.nan


def summarise(label: str, rows: list[dict[str, Any]], false: int, extra: int, free_s: float) -> dict[str, float]:
    """Print one pipeline's figures; returns them."""
    found = [r for r in rows if r["found"]]
    decidable = [r for r in found if r["isolation"] != "undecidable"]
    right = [r for r in decidable if r["est_segment"] == r["segment"]]
    undec = [r for r in found if r["isolation"] == "undecidable"]
    undec_right = [r for r in undec if r["est_segment"] == r["segment"]]
    delays = [1e3 * r["delay_s"] for r in found]
    plat = [100 * r["plateau_err"] for r in found]
    peak = [100 * r["peak_err"] for r in found]
    print(f"\n--- {label}")
    print(f"false events per minute of free motion : {60 * false / max(free_s, 1e-9):.3f}  "
          f"({false} in {free_s / 60:.1f} min; target 0)")
    print(f"contacts detected                      : {len(found)} of {len(rows)} "
          f"(walls {sum(r['kind'] == 'wall' for r in found)}/{sum(r['kind'] == 'wall' for r in rows)}, "
          f"pulses {sum(r['kind'] == 'pulse' for r in found)}/{sum(r['kind'] == 'pulse' for r in rows)}); "
          f"{extra} extra events during contacts")
    print(f"segment right in decidable events      : {100 * len(right) / max(len(decidable), 1):.1f} % "
          f"({len(right)}/{len(decidable)}; target >= 90 %); undecidable {len(undec)} "
          f"(the best guess right in {len(undec_right)}); flagged as two contacts "
          f"{sum(r['isolation'] == 'two contacts' for r in found)}")
    print(f"detection delay                        : median {_pct(delays, 50):.0f} ms, p95 {_pct(delays, 95):.0f} ms "
          f"(targets <= 50 / <= 100 ms)")
    for lo, hi in ((0.5, 1.5), (1.5, 3.0), (3.0, 5.01)):
        sub = [1e3 * r["delay_s"] for r in found if lo <= r["window_s"] < hi]
        n_all = sum(1 for r in rows if lo <= r["window_s"] < hi)
        print(f"   free window {lo:.1f}-{hi:.1f} s: found {len(sub)}/{n_all}, delay median {_pct(sub, 50):.0f} ms, "
              f"p95 {_pct(sub, 95):.0f} ms")
    print(f"plateau force error                    : median {_pct(plat, 50):.1f} %, p95 {_pct(plat, 95):.1f} %, "
          f"within 10 %: {sum(p <= 10 for p in plat)}/{len(plat)} (target <= 10 %)")
    print(f"peak force error                       : median {_pct(peak, 50):.1f} %, p95 {_pct(peak, 95):.1f} %, "
          f"within 20 %: {sum(p <= 20 for p in peak)}/{len(peak)} (target <= 20 %)")
    po = [100 * r["plateau_err_online"] for r in found]
    ko = [100 * r["peak_err_online"] for r in found]
    print(f"   the same events' forces as output online: plateau median {_pct(po, 50):.1f} %, peak median "
          f"{_pct(ko, 50):.1f} %")
    good = [r for r in found if r["isolation"] == "decided" and r["est_segment"] == r["segment"]]
    gp = [100 * r["plateau_err"] for r in good]
    gk = [100 * r["peak_err"] for r in good]
    print(f"   force errors where the segment was decided right ({len(good)}): plateau median "
          f"{_pct(gp, 50):.1f} %, p95 {_pct(gp, 95):.1f} %; peak median {_pct(gk, 50):.1f} %, p95 {_pct(gk, 95):.1f} %")
    print("decision margin (in-sample): threshold -> decidable events, % right among them")
    for thr in (0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0):
        dec = [r for r in found if r["margin"] >= thr and r["isolation"] != "two contacts"]
        ok = sum(r["est_segment"] == r["segment"] for r in dec)
        print(f"   margin >= {thr:4.1f}: {len(dec):3d} decidable, {100 * ok / max(len(dec), 1):5.1f} % right")
    conds = np.array([r["condition"] for r in found], dtype=float)
    for nd in (1, 2):
        sub = [r for r in found if r["n_dirs"] == nd]
        if sub:
            print(f"   {nd} observable force direction(s): {len(sub)} events, cond(J_c) median "
                  f"{_pct([r['condition'] for r in sub], 50):.1f}; plateau error median "
                  f"{_pct([100 * r['plateau_err'] for r in sub], 50):.1f} %, peak {_pct([100 * r['peak_err'] for r in sub], 50):.1f} %")
    if conds.size:
        print(f"   cond(J_c) over all events: median {np.median(conds):.1f}, p95 {np.percentile(conds, 95):.1f}")
    right_seg = [r for r in found if r["est_segment"] == r["segment"]]
    print(f"   force errors where the segment is right ({len(right_seg)}, decided or not): plateau median "
          f"{_pct([100 * r['plateau_err'] for r in right_seg], 50):.1f} %, peak median "
          f"{_pct([100 * r['peak_err'] for r in right_seg], 50):.1f} %")
    return {"false_per_min": 60 * false / max(free_s, 1e-9), "found": len(found), "n": len(rows),
            "right_pct": 100 * len(right) / max(len(decidable), 1), "undecidable": len(undec),
            "delay_median_ms": _pct(delays, 50), "delay_p95_ms": _pct(delays, 95),
            "plateau_median_pct": _pct(plat, 50), "peak_median_pct": _pct(peak, 50)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=10, help="random arms, each fitted once")
    ap.add_argument("--setups", type=int, default=5, help="set-ups per arm")
    ap.add_argument("--seed", type=int, default=0, help="seed of the set-ups")
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep fitted arms in between runs")
    ap.add_argument("--smoothers", default="kalman",
                    help="pipelines, comma-separated: kalman (momentum observer on the causal state estimate, "
                         "forces re-estimated offline after each event), kalman-online (the same, forces as "
                         "output online), rts (offline state estimate), dob-kf (disturbance-observer Kalman filter), "
                         "kalman-cusum, kalman-cusum-k0.5 (events started by the CUSUM of the whitened innovations)")
    ap.add_argument("--true-params", action="store_true",
                    help="observe with the true parameters instead of softarm's fit (isolates the fit's share of the errors)")
    ap.add_argument("--uncertainty-scale", type=float, default=1.0,
                    help="kalman-unc: factor on the fit's standard deviations in the parameter covariance")
    ap.add_argument("--quick", action="store_true", help="3 arms x 2 set-ups (while iterating)")
    ap.add_argument("--first-arm", type=int, default=0, help="start at this arm (to split a run over processes)")
    ap.add_argument("--save", type=Path, default=None, help="also pickle the scored rows here (for --merge)")
    ap.add_argument("--merge", type=Path, nargs="*", default=None, help="summarise rows saved by earlier --save runs")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.merge)
    if args.quick:
        args.arms, args.setups = 3, 2
    from scipy.spatial.transform import Rotation

    smoothers = [x.strip() for x in args.smoothers.split(",") if x.strip()]
    need_intervals = any(PIPELINES.get(sm, {}).get("uncertainty") for sm in smoothers)
    acc = {sm: {"rows": [], "false": 0, "extra": 0, "free_s": 0.0} for sm in smoothers}
    fit_s = []
    timing = None
    t_start = time.perf_counter()
    for arm in range(args.first_arm, args.first_arm + args.arms):
        truth, params, sec, intervals = _fitted(arm, args.cache, need_intervals=need_intervals)
        fit_s.append(sec)
        k_err = np.abs(params.stiffness / truth.stiffness - 1).max()
        print(f"arm {arm}: fitted in {sec:.0f} s (largest stiffness error {100 * k_err:.2f} %)", flush=True)
        for j in range(args.setups):
            seed = 100_000 + 1000 * args.seed + 10 * arm + j
            rng = np.random.default_rng(seed)
            sc, cal, _ = build_setup(truth, rng)
            run = simulate_scenario(sc)
            rot = Rotation.random(random_state=seed).as_matrix()
            rec = scenario_recording(run, drop_fraction=0.01, seed=seed, world_from_plane=rot,
                                     origin_m=tuple(rng.uniform(-1.0, 1.0, 3)))
            line = f"  set-up {j}: window {cal[1] - cal[0]:.1f} s, {len(run.truth)} contacts;"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rec = apply_manifest(rec, Manifest.from_toml(scenario_manifest(truth)))
                for sm in smoothers:
                    opts = dict(PIPELINES[sm])
                    if opts.get("uncertainty"):  # the fit's parameter covariance (sensing.contact.uncertainty)
                        opts["uncertainty"] = parameter_covariance(params, intervals, scale=args.uncertainty_scale)
                    report = observe_recording(truth if args.true_params else params, rec, gain=GAIN,
                                               calibration=cal, **opts)
                    sc_out = score_setup(run, report, cal)
                    for r in sc_out["rows"]:
                        r["window_s"] = cal[1] - cal[0]
                    a = acc[sm]
                    a["rows"] += sc_out["rows"]
                    a["false"] += sc_out["false"]
                    a["extra"] += sc_out["extra"]
                    a["free_s"] += sc_out["free_s"]
                    found = [r for r in sc_out["rows"] if r["found"]]
                    line += (f" {sm}: {len(found)} found, {sum(r['est_segment'] == r['segment'] for r in found)} on "
                             f"their segment, {sc_out['false']} false;")
                    if timing is None and sm == smoothers[0]:
                        timing = time_updates(params, report, cal)
            print(line, flush=True)
    n_setups = args.arms * args.setups
    print(f"\n{n_setups} set-ups ({args.arms} random arms fitted by softarm, {args.setups} set-ups each), "
          f"{len(acc[smoothers[0]]['rows'])} true contacts, {time.perf_counter() - t_start:.0f} s")
    names = {"kalman": "causal state estimate (Kalman filter): online detection and isolation, forces re-estimated "
                       "offline over each event, the lag correction on (the default of softarm observe)",
             "kalman-nolag": "as kalman without the lag correction (lag_correction=False; the default before it)",
             "kalman-online": "causal state estimate (Kalman filter), forces as the online detector outputs them",
             "rts": "offline state estimate (RTS smoother, softarm observe --smoother rts): delays may be negative",
             "dob-kf": "disturbance-observer Kalman filter (softarm observe --observer dob-kf)",
             "kalman-cusum": "as kalman, events started by the CUSUM of the whitened innovations (change='cusum')",
             "kalman-cusum-k0.5": "as kalman-cusum with the CUSUM reference value 0.5 instead of 1",
             "kalman-unc": "as kalman-nolag, the statistic whitened by the state-dependent covariance of the fit's parameter "
                           "uncertainty (uncertainty=, sensing.contact.uncertainty)",
             "kalman-lag": "the causal estimate's lag predicted by the fitted model taken out of the residual "
                           "(lag_correction=True, sensing.contact.lag; the same as kalman now)",
             "kalman-lag-unc": "as kalman-lag with the state-dependent covariance of kalman-unc"}
    held = ("held-out: every figure (the default decision margin was chosen on set-up 0 of each arm at "
            "--seed 0; no setting was tuned on this seed)" if args.seed != 0 else
            "partly in-sample: the default decision margin was chosen on set-up 0 of each arm at this seed "
            "(--seed 0); the other figures are held-out (use --seed 1 for a wholly held-out run)")
    print(held + "; the decision-margin table below is in-sample by construction"
          + ("; TRUE parameters (diagnosis)" if args.true_params else "; parameters fitted by softarm"))
    figures = {sm: summarise(names.get(sm, sm), **acc[sm]) for sm in smoothers}
    if timing is not None:
        print("\n--- online update (the causal pipeline's first set-up)")
        print(f"ContactDetector.update                 : {timing['us_all']:.1f} us per sample over a record "
              f"({100 * timing['event_fraction']:.0f} % of samples in events); {timing['us_event']:.1f} us inside an "
              f"event (target <= 50 us)")
        print(f"with change='cusum'                    : {timing['us_all_cusum']:.1f} us per sample over the record, "
              f"{timing['us_event_cusum']:.1f} us inside an event (ratio to the chi-square start rule "
              f"{timing['us_all_cusum'] / timing['us_all']:.2f}, {timing['us_event_cusum'] / timing['us_event']:.2f})")
        print(f"with a model covariance per sample     : {timing['us_all_cov']:.1f} us per sample over the record "
              f"(ratio to without {timing['us_all_cov'] / timing['us_all']:.2f}; uncertainty=, the regressor "
              f"computed beside the observer)")
        print(f"baseline: numpy doing the event update : {timing['us_numpy']:.0f} us; ratio "
              f"{timing['us_event'] / timing['us_numpy']:.4f}; the momentum observer's own step "
              f"{timing['us_observer']:.1f} us")
    print(f"fits: {np.mean(fit_s):.0f} s per arm (gamma grid of {len(GAMMA_GRID)} points)")
    if args.save is not None:
        with open(args.save, "wb") as fh:
            pickle.dump({"acc": acc, "names": {sm: names.get(sm, sm) for sm in smoothers}, "timing": timing,
                         "setups": n_setups, "true_params": bool(args.true_params)}, fh)
    first = figures[smoothers[0]]
    if timing is not None:
        first["us_event"] = timing["us_event"]
        first["us_all"] = timing["us_all"]
    acceptance(names.get(smoothers[0], smoothers[0]), first)
    return {"figures": figures, "timing": timing, "acc": acc}


PIPELINES: dict[str, dict[str, Any]] = {
    "kalman": {"smoother": "kalman"},  # the default: the lag correction on
    "kalman-nolag": {"smoother": "kalman", "lag_correction": False},  # the default before the lag correction
    "kalman-online": {"smoother": "kalman", "refine_force": False},
    "rts": {"smoother": "rts"},
    "dob-kf": {"observer": "dob-kf"},
    "kalman-cusum": {"smoother": "kalman", "change": "cusum"},
    "kalman-cusum-k0.5": {"smoother": "kalman", "change": "cusum", "cusum_reference": 0.5},
    "kalman-unc": {"smoother": "kalman", "lag_correction": False, "uncertainty": True},
    "kalman-lag": {"smoother": "kalman", "lag_correction": True},
    "kalman-lag-unc": {"smoother": "kalman", "lag_correction": True, "uncertainty": True},
}
"""Benchmark pipeline name -> :func:`sensing.contact.detect.observe_recording` options."""


def merge(paths: list[Path]) -> dict[str, Any]:
    """Summarise the rows of several ``--save`` runs as one (the timing of the first)."""
    parts = []
    for path in paths:
        with open(path, "rb") as fh:
            parts.append(pickle.load(fh))
    names = parts[0]["names"]
    timing = next((p["timing"] for p in parts if p["timing"] is not None), None)
    acc = {sm: {"rows": [r for p in parts for r in p["acc"][sm]["rows"]],
                **{k: sum(p["acc"][sm][k] for p in parts) for k in ("false", "extra", "free_s")}} for sm in names}
    n = sum(p["setups"] for p in parts)
    print(f"{n} set-ups merged from {len(parts)} runs, {len(acc[next(iter(names))]['rows'])} true contacts; "
          f"{'TRUE' if parts[0]['true_params'] else 'fitted'} parameters")
    figures = {sm: summarise(names[sm], **acc[sm]) for sm in names}
    first = figures[next(iter(names))]
    if timing is not None:
        first["us_event"], first["us_all"] = timing["us_event"], timing["us_all"]
        print(f"\nonline update: {timing['us_all']:.1f} us per sample over a record, {timing['us_event']:.1f} us in an "
              f"event; numpy baseline {timing['us_numpy']:.0f} us (ratio {timing['us_event'] / timing['us_numpy']:.4f})")
    acceptance(names[next(iter(names))], first)
    return {"figures": figures, "timing": timing, "acc": acc}


def acceptance(label: str, fig: dict[str, float]) -> None:
    """Print the issue's acceptance figures for one pipeline with met / not met."""
    def mark(ok: bool) -> str:
        return "met" if ok else "NOT met"

    print(f"\n=== acceptance ({label})")
    print(f"0 false events per minute            : {fig['false_per_min']:.3f}/min  {mark(fig['false_per_min'] == 0)}")
    print(f"segment right >= 90 % where decidable : {fig['right_pct']:.1f} % ({fig['undecidable']} undecidable "
          f"reported as such)  {mark(fig['right_pct'] >= 90)}")
    print(f"median delay <= 50 ms                 : {fig['delay_median_ms']:.0f} ms  {mark(fig['delay_median_ms'] <= 50)}")
    print(f"p95 delay <= 100 ms                   : {fig['delay_p95_ms']:.0f} ms  {mark(fig['delay_p95_ms'] <= 100)}")
    print(f"plateau force error <= 10 % (median)  : {fig['plateau_median_pct']:.1f} %  "
          f"{mark(fig['plateau_median_pct'] <= 10)}")
    print(f"peak force within 20 % (median)       : {fig['peak_median_pct']:.1f} %  {mark(fig['peak_median_pct'] <= 20)}")
    if "us_event" in fig:
        worst = max(fig["us_event"], fig["us_all"])
        print(f"online update <= 50 us                : {worst:.1f} us (under load)  {mark(worst <= 50)}")


if __name__ == "__main__":
    main()
